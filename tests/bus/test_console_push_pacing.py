"""The console's push channel paces what it sends without delaying what matters: a joint state
that changes the arm's motion (its stop) skips the channel's 50 Hz pacing, and a page that
acknowledges pictures has at most one in flight, so an arm state never queues behind a backlog
of pictures (services.orchestrator.console.live)."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from schemas import CameraFrame, CameraIntrinsics, Detection, DetectionSet, Header, ImagePlane, JointState
from services.common.fakebus import FakeBus
from services.orchestrator.console.live import FRAME_ACK_WAIT_S, FRAMES_IN_FLIGHT, STATE_MIN_INTERVAL_S
from tests.support.console_bus import FakeCamera, console_app

#: Stops timed: the median of their push delays is judged (one alone is at the machine's mercy).
N_STOPS = 9
#: The fake camera's rate (fps), the twin camera's.
CAMERA_FPS = 25.0
#: How long (s) the page acks, withholds its acks, then acks again, in the flow-control test: a
#: few FRAME_ACK_WAIT_S, so silent it gets about 3 + 2 pictures against the camera's 40, and the
#: acking phases stay well clear of twice that on a loaded machine (1.0 s failed there).
SILENT_S = 1.6
W, H = 160, 120


@pytest.fixture
def console(tmp_path):
    with console_app(tmp_path) as app:
        yield app


def joint_state(moving: bool, estopped: bool) -> JointState:
    return JointState(header=Header(source="motion"), names=[f"j{i}" for i in range(1, 7)], positions=np.zeros(6),
                      moving=moving, estopped=estopped)


def next_arm(ws) -> dict:
    while True:
        m = ws.receive_json()
        if m["type"] == "arm" and m["arm"] is not None:
            return m


def test_the_stop_is_pushed_without_waiting_out_the_pacing(console):
    """A stopped state published right after a pushed one goes out at once: without the skip it
    waits out the rest of the ``STATE_MIN_INTERVAL_S`` the channel keeps after every push."""
    net, client = console
    motion = FakeBus(net, "test", "motion-pub")
    joints = motion.publisher(motion.keys.joint_states(), JointState)
    ticket = client.post("/console/api/live-ticket").json()["ticket"]
    delays = []
    with client.websocket_connect(f"/console/api/live?ticket={ticket}") as ws:
        for _ in range(N_STOPS):
            joints.put(joint_state(moving=True, estopped=True))
            while next_arm(ws)["arm"]["motion"] != "stopping":
                pass
            pushed = time.monotonic()  # the channel has just sent "stopping" and paces from here
            joints.put(joint_state(moving=False, estopped=True))
            while next_arm(ws)["arm"]["motion"] != "stopped":
                pass
            delays.append(time.monotonic() - pushed)
    print(f"stop pushed after the push before it (ms): {[round(1e3 * d, 1) for d in delays]}")
    assert float(np.median(delays)) < STATE_MIN_INTERVAL_S / 2, delays


def frame(seq: int) -> tuple[CameraFrame, DetectionSet]:
    intr = CameraIntrinsics(width=W, height=H, fx=150, fy=150, cx=W / 2, cy=H / 2)
    fid = f"d415-{seq}"
    f = CameraFrame(header=Header(seq=seq, frame_id=fid, source="vision"), camera_id="d415", intrinsics=intr,
                    rgb=ImagePlane.from_array(np.full((H, W, 3), seq % 255, np.uint8), "jpeg", 90))
    det = Detection(detection_id=f"{fid}-0", class_id=0, class_name="ripe", score=0.9,
                    box_xyxy=np.array([10, 10, 50, 50], np.float32))
    return f, DetectionSet(header=Header(seq=seq, frame_id=fid), camera_id="d415", image_width=W, image_height=H,
                           intrinsics=intr, detections=[det])


def test_a_page_that_acks_has_at_most_two_pictures_in_flight(console):
    """Once the page has acked a picture, it has at most ``FRAMES_IN_FLIGHT`` unacknowledged (the
    next waits for an ack, or ``FRAME_ACK_WAIT_S`` without one): a page that stops taking pictures
    is sent about one per ``FRAME_ACK_WAIT_S``, not the camera's 25 fps; acking again, it gets the
    camera's rate back."""
    net, client = console
    ticket = client.post("/console/api/live-ticket").json()["ticket"]
    with client.websocket_connect(f"/console/api/live?ticket={ticket}") as ws, FakeCamera(net, frame, CAMERA_FPS):

        def pictures_for(seconds: float, ack: bool) -> int:
            n, end = 0, time.monotonic() + seconds
            while time.monotonic() < end:
                m = ws.receive()
                if m.get("text") and m["text"].startswith('{"type": "frame"'):
                    fid = json.loads(m["text"])["frame_id"]
                    n += 1
                    if ack:
                        ws.send_text(json.dumps({"ack": fid}))
            return n

        acked = pictures_for(SILENT_S, ack=True)
        silent = pictures_for(SILENT_S, ack=False)
        again = pictures_for(SILENT_S, ack=True)
    print(f"pictures in {SILENT_S} s: acking {acked}, silent {silent}, acking again {again}")
    # Silent, at most one a FRAME_ACK_WAIT_S (and the window in flight when the acks stopped).
    assert silent <= SILENT_S / FRAME_ACK_WAIT_S + FRAMES_IN_FLIGHT + 1, silent
    # Acking, far more: the camera's rate less what a loaded machine loses.
    assert acked > 2 * silent and again > 2 * silent, (acked, silent, again)
