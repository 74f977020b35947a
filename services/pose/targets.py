"""What the pose service makes of one DetectionSet, and the frames it remembers (no bus).

:func:`estimate_targets` estimates every detection's pose with its crop's profile and says why
each one it drops was dropped (``unknown_class``, ``bad_detection``: a payload that validates but
cannot be used, ``flat_cloud``: refused by the crop's solidity gate, ``no_pose``);
:class:`TargetCache` keeps each camera's last target sets by frame id for "targets for frame N"
queries; :class:`CloudThrottle` says when a camera's debug clouds are
due. Times are monotonic seconds.
"""

from __future__ import annotations

import collections
import logging
import threading
from dataclasses import dataclass, field

import numpy as np

from schemas import DetectionSet, TargetsRequest
from services.pose.crops import CropError, CropProfile, crop_for_class
from services.pose.frames import ExtrinsicError
from services.pose.pipeline import estimate_detection

log = logging.getLogger("harvest.pose")


@dataclass
class FrameTargets:
    """One frame's poses, most confident first; the count of each reason a detection was dropped;
    and (detection id, camera-frame points (N, 3) float32 m) for the debug clouds asked for."""

    targets: list = field(default_factory=list)
    skipped: collections.Counter = field(default_factory=collections.Counter)
    clouds: list[tuple[str, np.ndarray]] = field(default_factory=list)


def estimate_targets(ds: DetectionSet, crops: dict[str, CropProfile], T_base_camera: np.ndarray | None,
                     want_clouds: bool = False) -> FrameTargets:
    """The poses of ``ds``'s detections (``T_base_camera`` 4x4 m, or None for camera-frame poses);
    a detection that cannot be used is counted, logged and dropped, never raised."""
    out = FrameTargets()
    for det in ds.detections:
        crop = crop_for_class(det.class_name, crops)
        if crop is None:
            out.skipped["unknown_class"] += 1
            continue
        try:
            outcome = estimate_detection(det, ds.intrinsics, crop, T_base_camera=T_base_camera,
                                         target_id=f"{ds.header.frame_id or ds.camera_id}/{det.detection_id}")
        except (ValueError, CropError, ExtrinsicError) as exc:
            # A payload that validates but cannot be used (e.g. a png blob of the wrong size).
            out.skipped["bad_detection"] += 1
            log.warning("detection %s of %s unusable: %s", det.detection_id, ds.header.frame_id, exc)
            continue
        if not outcome.ok:
            out.skipped[outcome.rejection or "no_pose"] += 1
            log.debug("detection %s: %s", det.detection_id, outcome.reason)
            continue
        out.targets.append(outcome.pose)
        if want_clouds and outcome.points is not None:
            out.clouds.append((det.detection_id, outcome.points.astype(np.float32)))
    out.targets.sort(key=lambda p: p.confidence, reverse=True)
    return out


class CloudThrottle:
    """Debug clouds once per ``period_s`` (s) per camera; never for a period <= 0."""

    def __init__(self, period_s: float):
        self.period_s = period_s
        self._last: dict[str, float] = {}

    def due(self, cam: str, now_s: float) -> bool:
        """Whether ``cam``'s clouds are due at ``now_s``; a True starts the next period."""
        if self.period_s <= 0:
            return False
        if now_s - self._last.get(cam, -np.inf) < self.period_s:
            return False
        self._last[cam] = now_s
        return True


class TargetCache:
    """Each camera's last ``size`` target sets (as published: encoded once) by frame id; thread-safe."""

    def __init__(self, cameras, size: int):
        self.size = size
        self.frames: dict[str, collections.OrderedDict] = {c: collections.OrderedDict() for c in cameras}
        self._lock = threading.Lock()

    def add(self, cam: str, frame_id: str, published) -> None:
        """Keep ``published`` as ``cam``'s newest frame; beyond ``size`` the oldest is forgotten."""
        with self._lock:
            cache = self.frames.setdefault(cam, collections.OrderedDict())
            cache[frame_id] = published
            cache.move_to_end(frame_id)
            while len(cache) > self.size:
                cache.popitem(last=False)

    def find(self, req: TargetsRequest):
        """The target set ``req`` asks for (its frame, else the newest), or (None, why not)."""
        with self._lock:
            cache = self.frames.get(req.camera_id)
            if cache is None:
                return None, f"this pose service does not serve camera {req.camera_id!r}"
            if not cache:
                return None, f"no targets for camera {req.camera_id} yet"
            if not req.frame_id:
                return next(reversed(cache.values())), ""
            found = cache.get(req.frame_id)
        if found is None:
            return None, f"frame {req.frame_id!r} is not among the last {self.size} frames"
        return found, ""
