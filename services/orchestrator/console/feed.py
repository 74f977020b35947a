"""What the console shows from the bus besides the orchestrator's own state: the arm's joints,
the gripper board, and the latest frame with its detections.

Subscriptions start on the first request (an orchestrator nobody watches pays nothing) and their
callbacks only store the newest message, as zenoh callbacks must not block. The frame itself is
fetched on demand from the vision service's ``frame_latest`` query and paired with the detection
set of the same frame id when one was seen.
"""

from __future__ import annotations

import collections
import logging
import math
import threading
import time
from dataclasses import dataclass

import numpy as np

from schemas import CameraFrame, DetectionSet, FrameRequest, GripperState, JointState
from services.common.bus import NoReply, QueryFailed, RemoteError
from services.orchestrator.console.overlay import draw_overlays, encode_jpeg, frame_rgb
from services.orchestrator.console.status import arm_motion

log = logging.getLogger("harvest.orchestrator.console")

#: Joint samples kept to judge the joint speed (the motion service publishes on every reading
#: while the arm moves, ~20 Hz, and 5 Hz at rest).
JOINT_HISTORY = 32  # over SPEED_WINDOW_S at the ~20 Hz of a moving arm
#: Window (s) over which the joint speed is measured.
SPEED_WINDOW_S = 1.0
#: Below this joint speed (rad/s) for every joint the arm counts as still.
STILL_RAD_S = math.radians(0.5)
#: Detection sets remembered per camera, to find the one of the frame the vision service returns
#: (it publishes a frame's detections just before that frame becomes its latest; each set holds
#: depth windows, so few are kept).
DETECTION_HISTORY = 8
#: How long (s) the console waits for the vision service's latest frame.
FRAME_TIMEOUT_S = 1.5
#: A rendered picture is reused for this long (s), however many browsers poll.
FRAME_CACHE_S = 0.3
#: The frame encoding asked of the vision service (compressed, so a remote link copes).
FRAME_ENCODING = "jpeg"
#: How far back (s) the gripper pressure plot reaches.
PRESSURE_WINDOW_S = 60.0
#: Gripper states kept for that plot: the board publishes at up to 50 Hz (``poll_period_s`` 0.02 s),
#: so 60 s of them, at most.
PRESSURE_HISTORY = int(PRESSURE_WINDOW_S * 50)
#: Pressure samples sent to the page per plot (the plot is at most a few hundred px wide).
PRESSURE_PLOT_POINTS = 300
#: Detection boxes remembered by detection id, to find the target being picked in later frames
#: (a target id names the detection it came from; a few runs' worth, 4 floats each).
TARGET_BOXES = 512
#: Least intersection over union for a box of the current frame to be the target's detection.
TARGET_MIN_IOU = 0.3


class FrameUnavailable(Exception):
    """No picture to show: the vision service did not answer or has no frame yet."""


@dataclass(frozen=True)
class Picture:
    """A rendered console picture: JPEG bytes, the frame it shows and how many detections."""

    jpeg: bytes
    camera_id: str
    frame_id: str
    stamp_ns: int
    detections: int
    detections_frame_id: str
    #: The target being picked when it is outlined in this picture ("" otherwise).
    target_id: str = ""


def box_iou(a: tuple[float, float, float, float], b: tuple[float, float, float, float]) -> float:
    """Intersection over union (0..1) of two (x0, y0, x1, y1) boxes in pixels."""
    iw = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    ih = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = iw * ih
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


def arm_summary(samples: list[tuple[float, JointState]], now_s: float) -> dict | None:
    """The arm as the console shows it, from (receive time s, JointState) samples, oldest first:
    joint angles in degrees, the fastest joint's speed (deg/s) over the last ``SPEED_WINDOW_S``,
    whether it is still, the motion service's own ``moving``/``estopped`` flags and the age (s)
    of the newest sample. None without samples."""
    if not samples:
        return None
    t_last, last = samples[-1]
    q_last = np.asarray(last.positions, dtype=float)
    speed = 0.0
    window = [(t, s) for t, s in samples if t_last - t <= SPEED_WINDOW_S and len(s.positions) == len(q_last)]
    if len(window) >= 2 and window[-1][0] > window[0][0]:
        t0, first = window[0]
        speed = float(np.max(np.abs(q_last - np.asarray(first.positions, float))) / (t_last - t0))
    return {"names": list(last.names), "positions_deg": [round(math.degrees(v), 2) for v in q_last],
            "speed_deg_s": round(math.degrees(speed), 3), "still": speed < STILL_RAD_S and not last.moving,
            "moving": last.moving, "estopped": last.estopped, "age_s": round(now_s - t_last, 3),
            "samples": len(samples), "motion": arm_motion(last.moving, last.estopped), "stamp_ns": last.header.stamp_ns,
            "refusal": last.refusal, "link_ok": last.link_ok, "approached_target": last.approached_target}


def gripper_summary(state: GripperState | None, received_s: float, now_s: float) -> dict | None:
    """The gripper board as the console shows it: pressure (kPa), pumps, valves, fault, age (s)."""
    if state is None:
        return None
    return {"connected": state.connected, "pressure_kpa": round(state.pressure_kpa, 2), "pumps_on": state.pumps_on,
            "valves_open": state.valves_open, "fault": state.fault, "state": state.state,
            "age_s": round(now_s - received_s, 3)}


class ConsoleFeed:
    """Bus-side state for the console of one orchestrator (``bus``: a Bus or a FakeBus)."""

    def __init__(self, bus, cameras: list[str]):
        self.bus = bus
        self.cameras = list(dict.fromkeys(c for c in cameras if c))
        self._lock = threading.Lock()
        self._started = False
        self._joints: collections.deque[tuple[float, JointState]] = collections.deque(maxlen=JOINT_HISTORY)
        self._joint_received_ns = 0  # wall clock (ns) when the newest joint state arrived
        self._gripper: tuple[float, GripperState] | None = None
        self._detections: dict[str, collections.OrderedDict[str, DetectionSet]] = {c: collections.OrderedDict()
                                                                                   for c in self.cameras}
        self._pictures: dict[str, tuple[float, Picture]] = {}
        self._render_locks = {c: threading.Lock() for c in self.cameras}
        self._pressure: collections.deque[tuple[float, float]] = collections.deque(maxlen=PRESSURE_HISTORY)
        self._boxes: collections.OrderedDict[str, tuple[float, float, float, float]] = collections.OrderedDict()
        #: Called (no arguments, from the bus's thread; must not block) on every joint or gripper
        #: state: the live channel wakes on them, so the page learns the arm stopped at once.
        self.listeners: list = []
        #: Called (no arguments, same rules) on every joint state only: the arm's state goes out at
        #: once, the gripper's at a rate of the channel's choosing.
        self.joint_listeners: list = []
        #: Called (no arguments, same rules) on a joint state whose arm motion ("moving",
        #: "stopping", "stopped") differs from the one before: the channel sends it without pacing.
        self.motion_listeners: list = []
        #: Called with the camera id (from the bus's thread; must not block) on every detection
        #: set: vision publishes one per processed frame, just before that frame is its latest.
        self.detection_listeners: list = []
        #: The target being picked (a target id, "" for none): set by the console's router.
        self.current_target = lambda: ""

    def ensure_started(self) -> "ConsoleFeed":
        with self._lock:
            if self._started:
                return self
            self._started = True
        keys = self.bus.keys
        self.bus.subscribe(keys.joint_states(), JointState, self._on_joints)
        self.bus.subscribe(keys.gripper_state(), GripperState, self._on_gripper)
        for cam in self.cameras:
            self.bus.subscribe(keys.detections(cam), DetectionSet, lambda m, c=cam: self._on_detections(c, m))
        return self

    # -- callbacks (store only) ------------------------------------------------------------------
    def _on_joints(self, msg: JointState) -> None:
        before = self._joints[-1][1] if self._joints else None
        self._joint_received_ns = time.time_ns()
        self._joints.append((time.monotonic(), msg))
        changed = before is None or arm_motion(before.moving, before.estopped) != arm_motion(msg.moving, msg.estopped)
        for listener in list(self.motion_listeners) if changed else []:
            listener()
        for listener in list(self.joint_listeners):
            listener()
        self._notify()

    def _on_gripper(self, msg: GripperState) -> None:
        now = time.monotonic()
        self._gripper = (now, msg)
        self._pressure.append((now, float(msg.pressure_kpa)))
        self._notify()

    def _notify(self) -> None:
        for listener in list(self.listeners):
            listener()

    def _on_detections(self, camera: str, msg: DetectionSet) -> None:
        recent = self._detections[camera]
        with self._lock:
            recent[msg.header.frame_id] = msg
            while len(recent) > DETECTION_HISTORY:
                recent.popitem(last=False)
            for det in msg.detections:
                self._boxes[det.detection_id] = tuple(float(v) for v in det.box_xyxy)
            while len(self._boxes) > TARGET_BOXES:
                self._boxes.popitem(last=False)
        for listener in list(self.detection_listeners):
            listener(camera)

    # -- views -----------------------------------------------------------------------------------
    def arm(self) -> dict | None:
        """The arm's summary (:func:`arm_summary`) with ``received_ns``: the wall clock (ns) when
        the newest joint state reached the console (a viewer can tell the bus's share of its age)."""
        received_ns = self._joint_received_ns
        summary = arm_summary(list(self._joints), time.monotonic())
        if summary is not None:
            summary["received_ns"] = received_ns
        return summary

    def last_joint_state(self) -> JointState | None:
        """The newest joint state the motion service published (None before the first)."""
        joints = list(self._joints)
        return joints[-1][1] if joints else None

    def gripper(self) -> dict | None:
        g = self._gripper
        return None if g is None else gripper_summary(g[1], g[0], time.monotonic())

    def pressure_history(self) -> dict:
        """The gripper pressure over the last ``PRESSURE_WINDOW_S``: ``t_s`` (seconds before now,
        negative) and ``kpa``, thinned to at most ``PRESSURE_PLOT_POINTS`` samples."""
        now = time.monotonic()
        samples = [(t, p) for t, p in list(self._pressure) if now - t <= PRESSURE_WINDOW_S]
        step = max(1, math.ceil(len(samples) / PRESSURE_PLOT_POINTS))
        kept = samples[::step]
        if samples and kept[-1] is not samples[-1]:
            kept.append(samples[-1])
        return {"window_s": PRESSURE_WINDOW_S, "t_s": [round(t - now, 3) for t, _ in kept],
                "kpa": [round(p, 2) for _, p in kept]}

    def target_detection(self, detections: DetectionSet | None, target_id: str) -> str:
        """The detection of ``detections`` that is the target ``target_id`` (its own detection, or
        the one whose box overlaps that detection's box most, IoU >= ``TARGET_MIN_IOU``), or ""."""
        if detections is None or not target_id:
            return ""
        det_id = target_id.rsplit("/", 1)[-1]
        with self._lock:
            box = self._boxes.get(det_id)
        best, best_iou = "", TARGET_MIN_IOU
        for det in detections.detections:
            if det.detection_id == det_id:
                return det_id
            if box is not None:
                iou = box_iou(box, tuple(float(v) for v in det.box_xyxy))
                if iou >= best_iou:
                    best, best_iou = det.detection_id, iou
        return best

    def detections_for(self, camera: str, frame_id: str) -> DetectionSet | None:
        """The detection set of ``frame_id``, else the newest one seen for ``camera`` (or None)."""
        with self._lock:
            recent = self._detections.get(camera) or {}
            if frame_id in recent:
                return recent[frame_id]
            return next(reversed(recent.values()), None) if recent else None

    def picture(self, camera: str, max_age_s: float = FRAME_CACHE_S) -> Picture:
        """The latest frame of ``camera`` with its detections drawn in, as JPEG. Raises
        :class:`FrameUnavailable` with the reason when there is none, KeyError for an unknown camera.
        A picture rendered less than ``max_age_s`` ago is reused (the live channel asks for fresher
        ones than the polled still)."""
        if camera not in self.cameras:
            raise KeyError(camera)
        self.ensure_started()
        with self._render_locks[camera]:
            cached = self._pictures.get(camera)
            if cached is not None and time.monotonic() - cached[0] < max_age_s:
                return cached[1]
            try:
                frame = self.bus.query(self.bus.keys.frame_latest(camera),
                                       FrameRequest(camera_id=camera, encoding=FRAME_ENCODING), CameraFrame,
                                       FRAME_TIMEOUT_S)
            except RemoteError as exc:
                raise FrameUnavailable(f"vision has no frame of {camera}: {exc}") from None
            except NoReply:
                raise FrameUnavailable(f"vision did not answer for camera {camera}") from None
            except QueryFailed as exc:
                raise FrameUnavailable(f"frame query for {camera} failed: {exc}") from None
            try:
                rgb = frame_rgb(frame)
            except ValueError as exc:
                raise FrameUnavailable(str(exc)) from None
            dets = self.detections_for(camera, frame.frame_id)
            n = len(dets.detections) if dets is not None else 0
            caption = f"{camera} {frame.frame_id}: {n} detection(s)"
            if dets is not None and dets.header.frame_id != frame.frame_id:
                caption += f" of {dets.header.frame_id}"
            target = self.current_target()
            highlight = self.target_detection(dets, target)
            jpeg = encode_jpeg(draw_overlays(rgb, dets, caption, highlight_id=highlight))
            pic = Picture(jpeg, camera, frame.frame_id, frame.header.stamp_ns, n,
                          dets.header.frame_id if dets is not None else "", target if highlight else "")
            self._pictures[camera] = (time.monotonic(), pic)
            return pic


def latest_classes(feed: ConsoleFeed) -> dict[str, list[str]]:
    """The class names in the newest detection set of every camera that has reported one."""
    with feed._lock:
        newest = {cam: next(reversed(sets.values())) for cam, sets in feed._detections.items() if sets}
    return {cam: [d.class_name or str(d.class_id) for d in ds.detections] for cam, ds in newest.items()}
