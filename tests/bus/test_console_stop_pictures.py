"""While the arm is stopping (the e-stop latched, motion has not yet seen it at rest) the console's
push channel sends no picture, so the arm's "stopped" never waits behind a picture's render, send,
decode or paint; the pictures come back once it stopped, or after ``STOP_PICTURE_PAUSE_S`` for an
arm that does not come to rest (services.orchestrator.console.live)."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from schemas import CameraFrame, CameraIntrinsics, DetectionSet, Header, ImagePlane, JointState
from services.common.fakebus import FakeBus
from services.orchestrator.console.live import STOP_PICTURE_PAUSE_S
from tests.support.console_bus import FakeCamera, console_app

#: The fake camera's rate (fps), the twin camera's: pictures are due every 40 ms.
CAMERA_FPS = 25.0
#: How long (s) the arm is held "stopping" before motion says "stopped" in the first test: several
#: camera periods, well inside the pause.
STOPPING_FOR_S = 0.3
#: The second test watches the pictures for this long (s) after the pause ...
RESUMED_FOR_S = 1.0
#: ... and wants at least this many in it: a quarter of the camera's 25, for a loaded machine.
RESUMED_AT_LEAST = 6
#: Pictures due this close (s) to the pause's end may go out a little early (timer slack).
PAUSE_SLACK_S = 0.05
#: Picture size (px): small, the test is about timing, not pixels.
W, H = 160, 120
INTRINSICS = CameraIntrinsics(width=W, height=H, fx=150, fy=150, cx=W / 2, cy=H / 2)


def grey_frame(seq: int) -> tuple[CameraFrame, DetectionSet]:
    """Frame ``seq``: a flat grey picture without detections."""
    fid = f"d415-{seq}"
    frame = CameraFrame(header=Header(seq=seq, frame_id=fid, source="vision"), camera_id="d415", intrinsics=INTRINSICS,
                        rgb=ImagePlane.from_array(np.full((H, W, 3), seq % 255, np.uint8), "jpeg", 90))
    return frame, DetectionSet(header=Header(seq=seq, frame_id=fid), camera_id="d415", image_width=W, image_height=H,
                               intrinsics=INTRINSICS, detections=[])


@pytest.fixture
def channel(tmp_path):
    """(a publisher of motion's joint states, the live WebSocket) on a console whose camera runs
    at ``CAMERA_FPS``."""
    with console_app(tmp_path) as (net, client), FakeCamera(net, grey_frame, CAMERA_FPS):
        motion = FakeBus(net, "test", "motion-pub")
        joints = motion.publisher(motion.keys.joint_states(), JointState)
        ticket = client.post("/console/api/live-ticket").json()["ticket"]
        with client.websocket_connect(f"/console/api/live?ticket={ticket}") as ws:
            yield joints, ws


def joint_state(moving: bool, estopped: bool) -> JointState:
    return JointState(header=Header(source="motion"), names=[f"j{i}" for i in range(1, 7)], positions=np.zeros(6),
                      moving=moving, estopped=estopped)


class Stream:
    """The channel's messages as (arrival s monotonic, kind): "frame" or the arm's motion."""

    def __init__(self, ws):
        self.ws = ws

    def until(self, kind: str, timeout_s: float) -> list[tuple[float, str]]:
        """Messages up to and including the first of ``kind``, each picture acked as a page does."""
        seen = self.during(timeout_s, kind)
        if seen and seen[-1][1] == kind:
            return seen
        raise AssertionError(f"no {kind!r} message within {timeout_s} s: {seen[-10:]}")

    def during(self, seconds: float, kind: str | None = None) -> list[tuple[float, str]]:
        """Messages for ``seconds`` (or up to the first of ``kind``), pictures acked."""
        seen, deadline = [], time.monotonic() + seconds
        while time.monotonic() < deadline:
            m = self.ws.receive()
            text = m.get("text")
            if not text:
                continue  # a picture's bytes, after its facts
            msg = json.loads(text)
            if msg["type"] == "frame":
                self.ws.send_text(json.dumps({"ack": msg["frame_id"]}))
                seen.append((time.monotonic(), "frame"))
            elif msg["type"] == "arm" and msg["arm"] is not None:
                seen.append((time.monotonic(), msg["arm"]["motion"]))
            if kind is not None and seen and seen[-1][1] == kind:
                break
        return seen


def test_no_picture_goes_out_while_the_arm_is_stopping_and_they_resume_once_it_stopped(channel):
    joints, ws = channel
    stream = Stream(ws)
    joints.put(joint_state(moving=True, estopped=False))
    stream.until("frame", 5.0)  # the camera is on the page
    stream.until("frame", 5.0)
    joints.put(joint_state(moving=True, estopped=True))  # the e-stop latched: stopping
    stream.until("stopping", 2.0)
    time.sleep(STOPPING_FOR_S)
    joints.put(joint_state(moving=False, estopped=True))  # motion saw the arm at rest
    during = stream.until("stopped", 2.0)
    frames_during = [k for _, k in during if k == "frame"]
    # At most the one picture already rendered when "stopping" came in may slip through.
    assert len(frames_during) <= 1, during
    after = stream.until("frame", 1.0)  # and the pictures are back at once
    assert after[-1][0] - during[-1][0] < 4 / CAMERA_FPS, (during[-1], after)


def test_an_arm_that_never_comes_to_rest_gets_its_pictures_back_after_the_pause(channel):
    joints, ws = channel
    stream = Stream(ws)
    stream.until("frame", 5.0)
    joints.put(joint_state(moving=True, estopped=True))
    stopping_at = stream.until("stopping", 2.0)[-1][0]
    frames = [t - stopping_at for t, k in stream.during(STOP_PICTURE_PAUSE_S + RESUMED_FOR_S) if k == "frame"]
    held = [t for t in frames if t < STOP_PICTURE_PAUSE_S - PAUSE_SLACK_S]
    resumed = [t for t in frames if t >= STOP_PICTURE_PAUSE_S]
    # Held for the pause (bar the one picture already rendered), then the live view runs again,
    # the arm still "stopping".
    assert len(held) <= 1, frames
    assert len(resumed) >= RESUMED_AT_LEAST, frames
