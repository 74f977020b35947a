"""Pure decisions of the harvest sequence: which target next, and how each step scores itself.

These are the pipeline's own view of the task-based scores (2 Complete, 1 Partial,
0 Unsatisfactory), decided only from what the services reported; the graded view comes from
ground truth after the fact (see :class:`services.orchestrator.orchestrator.Orchestrator`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from schemas import CameraIntrinsics, Detection, DetectionSet, ExecuteResult, GripperResult, TargetPose
from services.orchestrator.settings import CropSequence


def target_position_base(target: TargetPose) -> np.ndarray | None:
    """The target centre in the base frame (metres), or None when the pose has no base frame."""
    for T in (target.T_base_target, target.T_base_approach):
        if T is not None:
            return np.asarray(T[:3, 3], dtype=float)
    return None


def score_pose(target: TargetPose, profile: CropSequence) -> tuple[int, str]:
    """Complete at or above ``full_confidence``, Partial above ``min_confidence``, otherwise
    Unsatisfactory (the target is skipped). A pose without an approach pose is Unsatisfactory."""
    if target.T_base_approach is None:
        return 0, "no approach pose (no base-frame transform)"
    if target.confidence < profile.min_confidence:
        return 0, f"low confidence {target.confidence:.2f} < {profile.min_confidence:.2f}"
    if target.confidence < profile.full_confidence:
        return 1, f"confidence {target.confidence:.2f} below {profile.full_confidence:.2f}"
    return 2, ""


@dataclass
class Selection:
    """The target to attempt next (None when none is left) and the targets passed over."""

    target: TargetPose | None
    already_attempted: list[str] = field(default_factory=list)


def select_target(targets: list[TargetPose], attempted: list[np.ndarray], profile: CropSequence,
                  crop: str) -> Selection:
    """The first target (the pose service orders them best first) of this crop that is not
    within ``same_target_radius_m`` (m) of an item already attempted in this run."""
    passed: list[str] = []
    for t in targets:
        if t.crop != crop:
            passed.append(t.target_id)
            continue
        p = target_position_base(t)
        if p is not None and any(np.linalg.norm(p - a) <= profile.same_target_radius_m for a in attempted):
            passed.append(t.target_id)
            continue
        return Selection(t, passed)
    return Selection(None, passed)


def score_motion(result: ExecuteResult) -> tuple[int, str]:
    """An executed motion is Complete when every waypoint was confirmed reached; the arm has no
    feedback during motion, so anything less leaves the tool in an unknown place: Unsatisfactory."""
    if result.ok and result.reached >= result.total:
        return 2, ""
    return 0, result.reason or f"reached {result.reached} of {result.total} waypoints"


def score_grab(result: GripperResult, profile: CropSequence, target_kpa: float | None = None) -> tuple[int, str]:
    """Complete when the board reports the target pressure (kPa) within tolerance; Partial when
    it held at least ``grab_partial_kpa`` (a soft gripper still grips); else Unsatisfactory."""
    want = profile.inflate_kpa if target_kpa is None else target_kpa
    if not result.ok:
        return 0, f"{result.fault or 'failed'}: {result.reason}".strip()
    if result.pressure_kpa >= want - profile.pressure_tolerance_kpa:
        return 2, ""
    if result.pressure_kpa >= profile.grab_partial_kpa:
        return 1, f"pressure {result.pressure_kpa:.1f} kPa below {want:.1f} kPa"
    return 0, f"pressure {result.pressure_kpa:.1f} kPa below {profile.grab_partial_kpa:.1f} kPa"


def score_release(result: GripperResult) -> tuple[int, str]:
    """A release is Complete when the board confirms it; anything else is Unsatisfactory."""
    if result.ok:
        return 2, ""
    return 0, f"{result.fault or 'failed'}: {result.reason}".strip()


@dataclass
class RecentreDecision:
    """What the in-palm camera said: the re-centre detection score, the corrected approach pose
    (None when no motion is needed or the correction is not trusted), its size (m) and why."""

    detection_score: int
    goal: np.ndarray | None
    offset_m: float
    score_if_no_motion: int
    reason: str = ""


def decide_recentre(current_goal: np.ndarray, palm_targets: list[TargetPose], profile: CropSequence) -> RecentreDecision:
    """Pick the palm-camera target nearest the current approach pose and decide the correction.

    No palm detection: both sub-tasks Partial, since the ingestion can still go on open loop
    with the first pose (Unsatisfactory is kept for what stops the pipeline). A
    correction under ``recentre_tolerance_m`` needs no motion (Complete); one over
    ``recentre_max_m`` is not trusted (Partial, keep the first pose)."""
    candidates = [(t, t.T_base_approach) for t in palm_targets if t.T_base_approach is not None]
    if not candidates:
        return RecentreDecision(1, None, 0.0, 1, "no target seen by the palm camera")
    here = np.asarray(current_goal[:3, 3])
    best, goal = min(candidates, key=lambda c: float(np.linalg.norm(c[1][:3, 3] - here)))
    offset = float(np.linalg.norm(goal[:3, 3] - here))
    det = 2 if best.confidence >= profile.full_confidence else 1
    if offset <= profile.recentre_tolerance_m:
        return RecentreDecision(det, None, offset, 2, "already centred")
    if offset > profile.recentre_max_m:
        return RecentreDecision(det, None, offset, 1, f"correction {offset * 1000:.1f} mm too large to trust")
    return RecentreDecision(det, np.array(goal, dtype=float), offset, 2)


#: The in-palm camera of the default gripper sits this far (m) behind the tool origin, on the
#: tool z axis, its image axes along the tool's x and y: the depth of the grasped item's centre
#: when the palm frame carries no camera pose.
PALM_CAMERA_SETBACK_M = 0.04
#: A berry centre closer than this (m) to the palm camera, along its axis, is not a sighting to
#: correct from (a pose that puts the item behind the lens).
MIN_PALM_DEPTH_M = 0.005
#: A palm detection whose box is narrower (its smaller side) than this fraction of the berry's
#: expected width at that depth is a fragment or another object, not the berry in the tube's path.
MIN_APPARENT_WIDTH_FRACTION = 0.5


@dataclass(frozen=True)
class PalmSighting:
    """The berry the in-palm camera sees: its detection and its image position (pixels, full
    frame: the mask centroid, or the box centre without a mask)."""

    detection: Detection
    u_px: float
    v_px: float


def detection_centroid_px(det: Detection) -> tuple[float, float]:
    """The centroid (u, v) in pixels of a detection's mask, or of its box when it has no mask."""
    if det.mask is not None and det.mask.width and det.mask.height:
        ys, xs = np.nonzero(det.mask.window())
        if xs.size:
            return float(det.mask.x0 + xs.mean()), float(det.mask.y0 + ys.mean())
    x0, y0, x1, y1 = (float(c) for c in det.box_xyxy)
    return (x0 + x1) / 2.0, (y0 + y1) / 2.0


def find_palm_berry(palm: DetectionSet, crop: str, min_width_px: float = 0.0) -> PalmSighting | None:
    """The detection of class ``crop`` (case-insensitive) whose centroid is nearest the principal
    point: the tube is already roughly below its berry, so that is the one being grasped.
    Detections whose box's smaller side is under ``min_width_px`` (pixels) are passed over."""
    cx, cy = palm.intrinsics.cx, palm.intrinsics.cy
    want = crop.strip().lower()
    best: PalmSighting | None = None
    for det in palm.detections:
        if det.class_name.strip().lower() != want:
            continue
        x0, y0, x1, y1 = (float(c) for c in det.box_xyxy)
        if min(x1 - x0, y1 - y0) < min_width_px:
            continue
        u, v = detection_centroid_px(det)
        if best is None or np.hypot(u - cx, v - cy) < np.hypot(best.u_px - cx, best.v_px - cy):
            best = PalmSighting(det, u, v)
    return best


def pixel_to_lateral_offset_m(u_px: float, v_px: float, intrinsics: CameraIntrinsics, depth_m: float) -> np.ndarray:
    """The lateral offset (x, y) in metres, in the camera frame (x right, y down), of a point seen
    at pixel (u, v) at ``depth_m`` (m) along the optical axis, from the axis: the pinhole
    ``((u - cx) Z / fx, (v - cy) Z / fy)``, lens distortion removed first when the intrinsics give any."""
    if intrinsics.distortion:
        xy = cv2.undistortPoints(np.array([[[u_px, v_px]]], np.float64), intrinsics.matrix(),
                                 np.asarray(intrinsics.distortion, np.float64)).reshape(2)
    else:
        xy = np.array([(u_px - intrinsics.cx) / intrinsics.fx, (v_px - intrinsics.cy) / intrinsics.fy])
    return xy * depth_m


def palm_depth_m(current_goal: np.ndarray, T_base_camera: np.ndarray | None, item_length_m: float,
                 setback_m: float = PALM_CAMERA_SETBACK_M) -> float:
    """How far (m) the berry centre lies in front of the palm camera along its optical axis.

    With the camera pose of the frame: the depth of the grasp pose's origin (the estimated berry
    centre) in that camera. Without it: at the pre-grasp point the tool origin is ``item_length_m``
    short of the centre and the camera ``setback_m`` behind the tool origin."""
    if T_base_camera is None:
        return float(item_length_m + setback_m)
    T = np.asarray(T_base_camera, float)
    return float((np.asarray(current_goal, float)[:3, 3] - T[:3, 3]) @ T[:3, 2])


def decide_image_recentre(current_goal: np.ndarray, palm: DetectionSet | None, crop: str, item_length_m: float,
                          profile: CropSequence, item_width_m: float | None = None,
                          setback_m: float = PALM_CAMERA_SETBACK_M) -> RecentreDecision:
    """Re-centre from the in-palm image (an RGB camera on the tool axis, looking along tool z).

    Once the tube is below its berry the berry sits at the principal point; its centroid's
    pixel offset, scaled by the depth of the berry centre (:func:`palm_depth_m`), is the lateral
    error in metres, which moves the grasp pose ``current_goal`` (4x4, base frame, m) through
    the camera's rotation (the frame's ``T_base_camera``; without one the tool's own, which
    the default mount shares). Not seen: detection Unsatisfactory and the first pose kept
    (the ingestion goes on open loop: Partial). A correction under ``recentre_tolerance_m``
    needs no motion; one over ``recentre_max_m`` is not trusted (Partial). ``item_width_m`` (m,
    the item's diameter across its axis, when the pose fitted one) rejects detections much
    narrower than the berry would look from there (:data:`MIN_APPARENT_WIDTH_FRACTION`)."""
    if palm is None:
        return RecentreDecision(0, None, 0.0, 1, "no palm camera frame")
    goal = np.asarray(current_goal, float)
    T_cam = None if palm.T_base_camera is None else np.asarray(palm.T_base_camera, float)
    depth = palm_depth_m(goal, T_cam, item_length_m, setback_m)
    if depth < MIN_PALM_DEPTH_M:
        return RecentreDecision(0, None, 0.0, 1, f"berry centre {depth * 1000:.1f} mm from the palm camera")
    min_width_px = (MIN_APPARENT_WIDTH_FRACTION * palm.intrinsics.fx * item_width_m / depth) if item_width_m else 0.0
    seen = find_palm_berry(palm, crop, min_width_px)
    if seen is None:
        return RecentreDecision(0, None, 0.0, 1, f"no {crop} seen by the palm camera"
                                + (f" at least {min_width_px:.0f} px wide" if min_width_px else ""))
    dx, dy = pixel_to_lateral_offset_m(seen.u_px, seen.v_px, palm.intrinsics, depth)
    R_base_cam = T_cam[:3, :3] if T_cam is not None else goal[:3, :3]
    shift = R_base_cam @ np.array([dx, dy, 0.0])
    offset = float(np.hypot(dx, dy))
    where = f"berry at ({seen.u_px:.0f}, {seen.v_px:.0f}) px, {offset * 1000:.1f} mm off the tube axis"
    if offset <= profile.recentre_tolerance_m:
        return RecentreDecision(2, None, offset, 2, f"already centred: {where}")
    if offset > profile.recentre_max_m:
        return RecentreDecision(2, None, offset, 1, f"correction {offset * 1000:.1f} mm too large to trust")
    corrected = goal.copy()
    corrected[:3, 3] += shift
    return RecentreDecision(2, corrected, offset, 2, where)


@dataclass(frozen=True)
class ServoAction:
    """What the re-centre servo does after its latest look (:func:`next_recentre_action`).

    ``correct``: move to ``goal`` (4x4, base frame, m) and look again. Otherwise the servo stops:
    ``keep`` is the index of the look whose grasp pose the ingestion goes to (the one that saw the
    berry nearest the tube axis), ``offset_m`` (m) that look's offset, ``score`` the re-centre's
    task-based score from it, ``reason`` why it stopped."""

    correct: bool
    reason: str
    score: int = 2
    keep: int = 0
    offset_m: float = 0.0
    goal: np.ndarray | None = None


def measured_offset_m(d: RecentreDecision) -> float | None:
    """The berry's offset from the tube axis (m) a look measured, trusted or not; None when it
    measured none (nothing seen, or a sighting it could not place)."""
    seen = d.detection_score > 0 and (d.goal is not None or d.offset_m > 0.0 or d.score_if_no_motion == 2)
    return d.offset_m if seen else None


def _measured(d: RecentreDecision) -> bool:
    return measured_offset_m(d) is not None


def _trusted(d: RecentreDecision) -> bool:
    """A look whose offset may be corrected from (measured, and not over ``recentre_max_m``)."""
    return _measured(d) and (d.goal is not None or d.score_if_no_motion == 2)


def next_recentre_action(looks: list[RecentreDecision], profile: CropSequence) -> ServoAction:
    """The re-centre servo's next action from its looks so far (``looks[k]``: what the palm view
    said at the pose the ``k``-th correction left the tube at, ``looks[0]`` at the approach's).

    Stops Complete when the latest look finds the berry within ``recentre_tolerance_m`` of the
    tube axis. A first look that saw nothing, or an offset over ``recentre_max_m``, keeps the
    approach's pose with that look's own score (the ingestion goes on open loop: Partial). Later
    it gives up Partial, keeping the pose of the look that saw the berry nearest the axis, when a
    look loses the berry, when a correction did not shrink the offset (diverging: the arm's
    motion and the palm view's measurement disagree, so more corrections would not converge) or
    once ``recentre_max_corrections`` corrections have been made. Otherwise it corrects to the latest look's goal."""
    if not looks:
        raise ValueError("the re-centre servo needs at least one look")
    last, k = looks[-1], len(looks) - 1
    tol_mm = profile.recentre_tolerance_m * 1000
    if _trusted(last) and last.goal is None:  # within tolerance: no motion needed
        what = "already centred" if k == 0 else f"centred after {k} correction(s)"
        return ServoAction(False, f"{what}: {last.offset_m * 1000:.1f} mm off the tube axis (tolerance "
                                  f"{tol_mm:.1f} mm)", 2, k, last.offset_m)
    if k == 0:
        if not _trusted(last):
            return ServoAction(False, last.reason, last.score_if_no_motion, 0, last.offset_m)
        return ServoAction(True, last.reason, goal=last.goal, offset_m=last.offset_m)
    best = min((i for i, d in enumerate(looks) if _trusted(d)), key=lambda i: looks[i].offset_m)
    kept = f"kept the pose of look {best} ({looks[best].offset_m * 1000:.1f} mm off the axis)"
    if not _measured(last):
        why = f"berry lost after correction {k} ({last.reason})"
    elif last.offset_m >= looks[k - 1].offset_m:
        why = (f"diverging: correction {k} left {last.offset_m * 1000:.1f} mm, not less than the "
               f"{looks[k - 1].offset_m * 1000:.1f} mm before it")
    elif k >= profile.recentre_max_corrections:
        why = (f"still {last.offset_m * 1000:.1f} mm off the axis after {k} correction(s) (tolerance "
               f"{tol_mm:.1f} mm, at most {profile.recentre_max_corrections})")
    else:
        return ServoAction(True, last.reason, goal=last.goal, offset_m=last.offset_m)
    return ServoAction(False, f"{why}: {kept}", 1, best, looks[best].offset_m)
