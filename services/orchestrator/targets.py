"""Target selection over the bus: the next item of a run, from the pose service's latest frames.

This module owns how a run finds what to attempt next. It asks the pose service for the harvest
camera's latest targets and lets :func:`~services.orchestrator.decisions.select_target` pick the
best one of the run's crop that is not an item already attempted. One frame can miss a berry
(sensor noise, a detector score just under its threshold), so a frame with nothing selectable is
looked past: up to :data:`EMPTY_FRAME_LOOKS` newer frames are queried before concluding there is
none. Query failures of the first look propagate (the run loop decides what they mean).

The order a frame's targets are tried in (:func:`pick_order`): front-first, then nearest-first. A
berry with another in front of it (nearer the camera by more than an item length, within
:data:`BLOCK_RADIUS_M` sideways) waits until that one is picked, since the tube would reach past it
and could knock it off or drag a leaf over it; among the unblocked, the one nearest the arm's base
goes first (the shortest reach, so the arm sweeps the least of the bush on its way).
"""

from __future__ import annotations

import threading
import time

import numpy as np

from schemas import TargetPose, TargetSet
from services.common.bus import QueryFailed
from services.orchestrator import decisions
from services.orchestrator.calls import FRAME_POLL_S, GuardedCalls, check
from services.orchestrator.models import Run
from services.orchestrator.verify import item_near

#: Further frames looked at when a frame shows no selectable target, before concluding none is there.
EMPTY_FRAME_LOOKS = 2
#: Sideways distance (m, across the camera's view) within which a berry in front of another is in
#: the way of the tube reaching the one behind: the tube's inlet radius (21 mm, the twin's gripper
#: model, thesis 4.3.4 42 mm inlet) plus a berry's width (24 mm, the blackberry profile), rounded up.
BLOCK_RADIUS_M = 0.05
#: Depth layer (m) used when a target carries no item length: the blackberry's length.
DEFAULT_LAYER_M = 0.045


def _in_front(a: TargetPose, b: TargetPose) -> bool:
    """True when ``a`` stands in front of ``b`` as the camera sees them: nearer by more than
    ``b``'s length (m) and within :data:`BLOCK_RADIUS_M` across the view."""
    ca, cb = np.asarray(a.center, float), np.asarray(b.center, float)
    layer = b.item_length_m or DEFAULT_LAYER_M
    return bool(cb[2] - ca[2] > layer and np.linalg.norm(ca[:2] - cb[:2]) <= BLOCK_RADIUS_M)


def pick_order(targets: list[TargetPose]) -> list[TargetPose]:
    """``targets`` in the order they should be picked: repeatedly the one nearest the arm's base
    (base-frame distance, m; targets without a base-frame position last) among those no other
    remaining target stands in front of (:func:`_in_front`). "In front" is a strict order along
    the camera's depth, so some target is always unblocked. Pure."""
    def reach(t: TargetPose) -> float:
        p = decisions.target_position_base(t)
        return float(np.linalg.norm(p)) if p is not None else float("inf")

    remaining = sorted(targets, key=reach)
    out: list[TargetPose] = []
    while remaining:
        pick = next(t for t in remaining if not any(_in_front(o, t) for o in remaining if o is not t))
        out.append(pick)
        remaining.remove(pick)
    return out


def newer_targets(calls: GuardedCalls, run: Run, camera: str, seen: TargetSet) -> TargetSet | None:
    """The targets of the first frame after ``seen``'s, or None if none comes within
    ``timeouts.targets_s`` (or the pose service stops answering)."""
    deadline = time.monotonic() + calls.settings.timeouts.targets_s
    while time.monotonic() < deadline:
        check(run)
        time.sleep(FRAME_POLL_S)
        try:
            ts = calls.targets(run, camera)
        except QueryFailed:
            return None
        if ts.header.frame_id != seen.header.frame_id or ts.header.stamp_ns != seen.header.stamp_ns:
            return ts
    return None


def next_target(calls: GuardedCalls, run: Run, camera: str,
                attempted: list[np.ndarray]) -> tuple[TargetPose | None, TargetSet]:
    """The next target of ``run``'s crop seen by ``camera`` (None when none is left) and the frame
    it came from; ``attempted`` holds the base-frame positions (m) of the items already tried.
    Raises QueryFailed when the first query fails."""
    ts = calls.targets(run, camera)
    selection = decisions.select_target(pick_order(list(ts.targets)), attempted, run.profile, run.request.crop)
    for _ in range(EMPTY_FRAME_LOOKS if selection.target is None else 0):
        newer = newer_targets(calls, run, camera, ts)
        if newer is None:
            break
        ts = newer
        selection = decisions.select_target(pick_order(list(ts.targets)), attempted, run.profile, run.request.crop)
        if selection.target is not None:
            break
    return selection.target, ts


def targets_after(calls: GuardedCalls, run: Run, camera: str, after_ns: int, *, trace: dict | None = None,
                  stop: threading.Event | None = None) -> TargetSet | None:
    """The first target set of ``camera`` whose image was captured at or after ``after_ns`` (wall
    clock, ns), or None if none comes within ``timeouts.targets_s``, the service stops answering
    or ``stop`` is set. Judged by the image's capture stamp (``frame_stamp_ns``), not the set's
    own: a frame captured before ``after_ns`` and estimated after it shows the world before it.
    A set without a capture stamp is judged by its own (an upper bound on its image's age).
    ``trace``: where the queries' time goes (:meth:`GuardedCalls.call`)."""
    deadline = time.monotonic() + calls.settings.timeouts.targets_s
    stop = stop or threading.Event()
    while not stop.is_set():
        check(run)
        try:
            ts = calls.targets(run, camera, trace)
        except QueryFailed:
            return None
        if (ts.frame_stamp_ns or ts.header.stamp_ns) >= after_ns:
            return ts
        if time.monotonic() + FRAME_POLL_S > deadline:
            return None
        stop.wait(FRAME_POLL_S)
    return None


def find_again(calls: GuardedCalls, run: Run, camera: str, target: TargetPose) -> TargetPose | None:
    """``target`` as a fresh frame shows it now: the item of its crop nearest where it was, within
    the crop's ``same_target_radius_m`` (m), looked for in the latest frame and up to
    :data:`EMPTY_FRAME_LOOKS` newer ones (one frame can miss a berry); None when it is not seen."""
    where = decisions.target_position_base(target)
    if where is None:
        return None
    try:
        ts = calls.targets(run, camera)
    except QueryFailed:
        return None
    for look in range(EMPTY_FRAME_LOOKS + 1):
        seen = item_near(list(ts.targets), target.crop, where, run.profile.same_target_radius_m)
        if seen is not None:
            return seen
        if look < EMPTY_FRAME_LOOKS:
            newer = newer_targets(calls, run, camera, ts)
            if newer is None:
                return None
            ts = newer
    return None
