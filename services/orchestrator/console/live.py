"""The console's push channel: one WebSocket per page at ``/console/api/live``.

The server pushes, as they happen:

- ``{"type": "frame", camera, frame_id, stamp_ns, age_s, detections, target_id}`` (text) followed
  by the picture's JPEG (binary), once per frame the vision service processed: the feed wakes on
  each detection set (vision publishes one per frame, just before that frame is its latest) and
  asks for the latest frame, so the page follows the camera at vision's own rate;
  no picture goes out while the arm is stopping (the e-stop latched, motion has not yet seen it
  at rest), for at most ``STOP_PICTURE_PAUSE_S`` a stop, so the arm's "stopped" never waits
  behind a picture;
- ``{"type": "no-frame", camera, reason}`` when vision has no picture (sent when the reason changes);
- ``{"type": "arm", arm, gripper, view, sent_ns}`` (``sent_ns``: wall-clock ns when it left, so
  the page can tell the arm state's age on arrival; ``arm.received_ns``: when the console got the
  joint state) on every joint state (at most every
  ``STATE_MIN_INTERVAL_S``, except one that changes the arm's motion: that goes at once; built
  and stamped once the socket is free, so it is the newest state when it leaves), so the
  page shows the arm stopped as soon as the motion service says so, and on gripper states alone
  at most every ``GRIPPER_PUSH_S``.

The page may send ``{"camera": "<id>"}`` to switch cameras, and ``{"ack": "<frame id>"}`` once it
has taken each picture: from its first ack on, a page has at most ``FRAMES_IN_FLIGHT`` pictures
unacknowledged (the next waits for an ack, at most ``FRAME_ACK_WAIT_S``, and is the newest picture
when it goes), so on a page slower than the camera pictures never queue up on the socket ahead of
an arm state, and the page shows the newest picture rather than a backlog. Browsers cannot put a bearer token on
a WebSocket, so the page first gets a one-use ticket from ``POST /console/api/live-ticket`` (an
ordinary API call, behind the trigger's token) and connects with ``?ticket=``.
"""

from __future__ import annotations

import asyncio
import json
import logging
import secrets
import threading
import time

from starlette.concurrency import run_in_threadpool
from starlette.websockets import WebSocket, WebSocketDisconnect

from services.orchestrator.console.feed import ConsoleFeed, FrameUnavailable
from services.orchestrator.console.status import arm_motion

log = logging.getLogger("harvest.orchestrator.console")

#: A ticket is good for this long (s) after it was issued, and for one connection.
TICKET_TTL_S = 30.0
#: Tickets outstanding at most (older ones are dropped): a page asks for one per connection.
TICKETS_KEPT = 64
#: A picture rendered this recently (s) is shared by every page watching the same camera.
LIVE_CACHE_S = 0.01
#: Without a detection set to wake it, the frame loop still asks for the latest frame this often (s),
#: so a camera whose frames carry no detections is shown too.
FRAME_FALLBACK_S = 0.5
#: When vision answered with the frame before the one just announced (it publishes a frame's
#: detections a moment before that frame becomes its latest), ask again after this (s) ...
FRAME_RETRY_S = 0.01
#: ... this many times at most (50 ms in all, far above that moment even on a loaded machine).
FRAME_RETRIES = 5
#: A page that acknowledges pictures gets the next one after its ack of the last, or after this
#: long (s) without it (a stalled page still sees the camera, at 2 fps).
FRAME_ACK_WAIT_S = 0.5
#: Pictures a page may have unacknowledged: one being drawn and one on its way, so a page whose
#: round trip is up to two frame periods still gets the camera's rate, and never more backlog.
FRAMES_IN_FLIGHT = 2
#: Fastest state push (s): 50 Hz, above the board's publish rate and the motion service's while the
#: arm moves under a plan (one per 0.05 s poll); while it comes to rest motion reads it every
#: 0.01 s, and a state that changes the arm's motion (the stop) skips this wait.
STATE_MIN_INTERVAL_S = 0.02
#: A state message woken by gripper states alone goes out at most this often (s): the board
#: publishes at up to 50 Hz, and a page on a slow machine would spend its time redrawing them
#: (the pressure plot has its own history); a joint state cuts the wait short.
GRIPPER_PUSH_S = 0.1
#: A state message goes out at least this often (s), so the page can tell a live link from a dead one.
STATE_HEARTBEAT_S = 0.5
#: While the arm is stopping (the e-stop latched, motion has not yet seen it at rest) the channel
#: sends no picture, for at most this long (s) per stop: motion's rest verdict takes a 25-50 ms
#: window and two reads (40-100 ms in the simulated cell, BENCHMARKS.md), and the page's
#: "stopped" must not wait behind a picture's render (decode, overlays, encode: the console's
#: own CPU and GIL), its send, or its decode and paint on the page. Half the page's 1 s stale
#: limit, so a stop alone never greys the picture; an arm that does not come to rest (its link
#: down) gets its pictures back after it.
STOP_PICTURE_PAUSE_S = 0.5
#: WebSocket close code for a missing or spent ticket (policy violation, RFC 6455 7.4.1).
CLOSE_POLICY = 1008


class Tickets:
    """One-use, short-lived tickets for the WebSocket (thread-safe)."""

    def __init__(self, ttl_s: float = TICKET_TTL_S):
        self.ttl_s = ttl_s
        self._issued: dict[str, float] = {}
        self._lock = threading.Lock()

    def issue(self) -> str:
        ticket = secrets.token_urlsafe(24)
        now = time.monotonic()
        with self._lock:
            self._issued = {t: at for t, at in self._issued.items() if now - at < self.ttl_s}
            while len(self._issued) >= TICKETS_KEPT:
                self._issued.pop(next(iter(self._issued)))
            self._issued[ticket] = now
        return ticket

    def redeem(self, ticket: str) -> bool:
        with self._lock:
            at = self._issued.pop(ticket, None)
        return at is not None and time.monotonic() - at < self.ttl_s


class LiveChannel:
    """Serves the WebSocket for one feed; ``state_view()`` gives the arm message's extra fields,
    ``on_problem(camera, reason)`` hears why a camera has no picture ("" once it has one)."""

    def __init__(self, feed: ConsoleFeed, tickets: Tickets, state_view, on_problem=lambda camera, reason: None):
        self.feed, self.tickets, self.state_view, self.on_problem = feed, tickets, state_view, on_problem

    async def __call__(self, ws: WebSocket) -> None:
        if not self.tickets.redeem(ws.query_params.get("ticket", "")):
            await ws.close(code=CLOSE_POLICY, reason="no valid ticket (POST /console/api/live-ticket)")
            return
        camera = ws.query_params.get("camera", "") or (self.feed.cameras[0] if self.feed.cameras else "")
        if camera not in self.feed.cameras:
            await ws.close(code=CLOSE_POLICY, reason=f"camera {camera!r} is not one of {self.feed.cameras}")
            return
        await ws.accept()
        self.feed.ensure_started()
        session = _Session(ws, self.feed, camera, self.state_view, asyncio.get_running_loop(), self.on_problem)
        await session.serve()


class _Session:
    def __init__(self, ws: WebSocket, feed: ConsoleFeed, camera: str, state_view, loop, on_problem):
        self.ws, self.feed, self.camera, self.state_view, self.loop = ws, feed, camera, state_view, loop
        self.on_problem = on_problem
        self.send_lock = asyncio.Lock()
        self.frame_wake = asyncio.Event()
        self.state_wake = asyncio.Event()
        self.joint_wake = asyncio.Event()
        self.motion_wake = asyncio.Event()
        self.acks = False  # the page acknowledges pictures (from its first ack on)
        self.unacked = 0  # pictures sent since the page's last ack
        self.frame_acked = asyncio.Event()
        self.frame_motion_wake = asyncio.Event()  # the arm's motion changed (the frame loop's own)
        self.stop_paused = False  # this stop's pause of the pictures has been served

    def _set(self, event: asyncio.Event) -> None:
        try:
            self.loop.call_soon_threadsafe(event.set)
        except RuntimeError:  # the loop is closing: nobody to wake
            pass

    def _on_detections(self, camera: str) -> None:
        if camera == self.camera:
            self._set(self.frame_wake)

    def _on_state(self) -> None:
        self._set(self.state_wake)

    def _on_joint_state(self) -> None:
        self._set(self.joint_wake)

    def _on_motion_change(self) -> None:
        self._set(self.motion_wake)
        self._set(self.frame_motion_wake)

    def _arm_stopping(self) -> bool:
        state = self.feed.last_joint_state()
        return state is not None and arm_motion(state.moving, state.estopped) == "stopping"

    async def _wait_out_a_stop(self) -> bool:
        """While the arm is stopping, hold the pictures until motion says it stopped (or anything
        else), at most ``STOP_PICTURE_PAUSE_S`` per stop. True when it held them."""
        if not self._arm_stopping():
            self.stop_paused = False
            return False
        if self.stop_paused:
            return False  # this stop's pause is spent: the pictures flow again
        self.stop_paused = True
        deadline = time.monotonic() + STOP_PICTURE_PAUSE_S
        while self._arm_stopping() and (left := deadline - time.monotonic()) > 0:
            self.frame_motion_wake.clear()  # no await since the check: a change cannot slip by
            try:
                await asyncio.wait_for(self.frame_motion_wake.wait(), left)
            except asyncio.TimeoutError:
                break
        if not self._arm_stopping():
            self.stop_paused = False
        return True

    async def serve(self) -> None:
        self.feed.detection_listeners.append(self._on_detections)
        self.feed.listeners.append(self._on_state)
        self.feed.joint_listeners.append(self._on_joint_state)
        self.feed.motion_listeners.append(self._on_motion_change)
        tasks = [asyncio.create_task(c) for c in (self._frames(), self._states(), self._receive())]
        try:
            done, _ = await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
            for t in done:
                if t.exception() is not None and not isinstance(t.exception(), (WebSocketDisconnect, RuntimeError)):
                    log.warning("console live channel ended: %s", t.exception())
        finally:
            for t in tasks:
                t.cancel()
            self.feed.detection_listeners.remove(self._on_detections)
            self.feed.listeners.remove(self._on_state)
            self.feed.joint_listeners.remove(self._on_joint_state)
            self.feed.motion_listeners.remove(self._on_motion_change)

    async def _send(self, text: str, blob: bytes | None = None) -> None:
        async with self.send_lock:
            await self.ws.send_text(text)
            if blob is not None:
                await self.ws.send_bytes(blob)

    async def _receive(self) -> None:
        while True:
            msg = await self.ws.receive_text()
            try:
                asked = json.loads(msg)
                want, ack = asked.get("camera", ""), asked.get("ack")
            except (ValueError, AttributeError):
                continue  # not an object: ignored, as is anything but a camera switch or an ack
            if ack is not None:
                self.acks = True
                self.unacked = max(0, self.unacked - 1)
                self.frame_acked.set()
            if isinstance(want, str) and want in self.feed.cameras:
                self.camera = want
                self.frame_wake.set()

    async def _frames(self) -> None:
        last_id, last_reason = "", ""
        while True:
            if self.acks:  # room for a picture first, so the one chosen below is the newest
                await self._room_for_a_picture()
            try:
                await asyncio.wait_for(self.frame_wake.wait(), FRAME_FALLBACK_S)
                announced = True
            except asyncio.TimeoutError:
                announced = False  # the fallback poll: nothing announced, so no retry either
            self.frame_wake.clear()
            if await self._wait_out_a_stop():
                self.frame_wake.set()  # the newest picture now, without waiting for the next one
                continue
            camera = self.camera
            try:
                pic = await run_in_threadpool(self.feed.picture, camera, LIVE_CACHE_S)
                for _ in range(FRAME_RETRIES if announced else 0):
                    if pic.frame_id != last_id or self.frame_wake.is_set():
                        break
                    # Vision announced a frame and still answers with the one before: again.
                    await asyncio.sleep(FRAME_RETRY_S)
                    pic = await run_in_threadpool(self.feed.picture, camera, 0.0)
            except FrameUnavailable as exc:
                if str(exc) != last_reason:
                    last_reason, last_id = str(exc), ""
                    self.on_problem(camera, str(exc))
                    await self._send(json.dumps({"type": "no-frame", "camera": camera, "reason": str(exc)}))
                continue
            if last_reason:
                last_reason = ""
                self.on_problem(camera, "")
            if pic.frame_id == last_id:
                continue
            if self._arm_stopping() and not self.stop_paused:
                self.frame_wake.set()  # the arm began stopping during the render: its state goes first
                continue
            last_id = pic.frame_id
            age_s = (time.time_ns() - pic.stamp_ns) / 1e9 if pic.stamp_ns else None
            meta = {"type": "frame", "camera": pic.camera_id, "frame_id": pic.frame_id, "stamp_ns": pic.stamp_ns,
                    "age_s": None if age_s is None else round(age_s, 3), "detections": pic.detections,
                    "detections_frame_id": pic.detections_frame_id, "target_id": pic.target_id}
            self.unacked += 1
            await self._send(json.dumps(meta), pic.jpeg)

    async def _room_for_a_picture(self) -> None:
        """Until fewer than ``FRAMES_IN_FLIGHT`` pictures are unacknowledged; after
        ``FRAME_ACK_WAIT_S`` without an ack the oldest counts as lost (a stalled page still sees
        the camera, slowly)."""
        while self.unacked >= FRAMES_IN_FLIGHT:
            self.frame_acked.clear()  # no await since the check: an ack cannot have slipped in
            try:
                await asyncio.wait_for(self.frame_acked.wait(), FRAME_ACK_WAIT_S)
            except asyncio.TimeoutError:
                self.unacked = FRAMES_IN_FLIGHT - 1

    async def _states(self) -> None:
        while True:
            try:
                await asyncio.wait_for(self.state_wake.wait(), STATE_HEARTBEAT_S)
            except asyncio.TimeoutError:
                pass
            self.state_wake.clear()
            self.joint_wake.clear()
            self.motion_wake.clear()
            async with self.send_lock:  # built once the socket is free: the newest state, stamped as it leaves
                msg = {"type": "arm", "arm": self.feed.arm(), "gripper": self.feed.gripper(), **self.state_view(),
                       "sent_ns": time.time_ns()}
                await self.ws.send_text(json.dumps(msg))
            try:  # paced, but the arm's change of motion (its stop) goes at once
                await asyncio.wait_for(self.motion_wake.wait(), STATE_MIN_INTERVAL_S)
            except asyncio.TimeoutError:
                pass
            if not self.joint_wake.is_set():  # gripper states alone wait; a joint state goes at once
                try:
                    await asyncio.wait_for(self.joint_wake.wait(), GRIPPER_PUSH_S - STATE_MIN_INTERVAL_S)
                except asyncio.TimeoutError:
                    pass
