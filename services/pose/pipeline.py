"""One detection (mask + depth window) to one target pose: the pure step the service runs per
detection. No bus here; the service only wires messages to :func:`estimate_detection`."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from schemas.camera import CameraIntrinsics
from schemas.pose import TargetPose
from schemas.vision import Detection
from services.pose.cloud import extract_cloud
from services.pose.crops import CropProfile
from services.pose.estimate import estimate_pose
from services.pose.solidity import FLAT_CLOUD, check_solid


@dataclass
class DetectionOutcome:
    """The pose of one detection, or why there is none (``ok`` False, ``reason``; ``rejection``
    names the refusal the service counts apart, e.g. ``flat_cloud``, else empty); ``points`` is
    the filtered cloud (metres, camera frame) and ``counts`` what each filter step kept."""

    ok: bool
    reason: str = ""
    pose: TargetPose | None = None
    points: np.ndarray | None = None
    counts: dict[str, int] = field(default_factory=dict)
    rejection: str = ""


def mask_on_depth_window(det: Detection) -> tuple[np.ndarray, np.ndarray, tuple[int, int]] | None:
    """The detection's depth window (depth units), its mask pasted onto the same pixels, and the
    window's origin (x0, y0) in the full image; None when either is missing."""
    if det.mask is None or det.depth is None:
        return None
    depth = det.depth.to_array()
    if depth.ndim != 2:
        raise ValueError(f"depth window must be HxW, got {depth.shape}")
    h, w = depth.shape
    win = det.mask.window()
    mask = np.zeros((h, w), bool)
    # Offsets of the mask window inside the depth window; the overlap is what both cover.
    dx, dy = det.mask.x0 - det.depth_x0, det.mask.y0 - det.depth_y0
    x0, y0 = max(dx, 0), max(dy, 0)
    x1, y1 = min(dx + det.mask.width, w), min(dy + det.mask.height, h)
    if x1 > x0 and y1 > y0:
        mask[y0:y1, x0:x1] = win[y0 - dy : y1 - dy, x0 - dx : x1 - dx]
    return depth, mask, (det.depth_x0, det.depth_y0)


def estimate_detection(
    det: Detection,
    intrinsics: CameraIntrinsics,
    crop: CropProfile,
    *,
    T_base_camera: np.ndarray | None = None,
    target_id: str | None = None,
) -> DetectionOutcome:
    """Mask + depth of one detection -> filtered cloud -> solidity gate (the crop's
    ``min_flatness``) -> :func:`estimate_pose`."""
    try:
        windows = mask_on_depth_window(det)
    except ValueError as exc:
        return DetectionOutcome(False, f"bad depth or mask: {exc}")
    if windows is None:
        return DetectionOutcome(False, "detection carries no mask or no depth window")
    depth, mask, origin = windows
    if not mask.any():
        return DetectionOutcome(False, "mask does not overlap the depth window")
    cloud = extract_cloud(depth, mask, intrinsics, crop.cloud, origin=origin)
    if not cloud.ok:
        return DetectionOutcome(False, cloud.reason, points=cloud.points, counts=cloud.counts)
    flat = check_solid(cloud.points, crop.min_flatness)
    if flat is not None:
        return DetectionOutcome(False, flat.reason, points=cloud.points, counts=cloud.counts, rejection=FLAT_CLOUD)
    pose = estimate_pose(cloud.points, crop, mask=mask, intrinsics=intrinsics, depth=depth, origin=origin,
                         T_base_camera=T_base_camera, target_id=target_id or det.detection_id,
                         detection_id=det.detection_id)
    if pose.method == "failed":
        return DetectionOutcome(False, "; ".join(pose.notes), pose=None, points=cloud.points, counts=cloud.counts)
    return DetectionOutcome(True, "", pose, cloud.points, cloud.counts)
