"""Verified steps: what the cell's evidence says about a step's outcome before the next one starts.

Pure: readings in, (score, why) out (2 Complete, 1 Partial, 0 Unsatisfactory). The pipeline's own
view of a step is the lower of its command's score and its check's, so a step that reported
success but whose evidence contradicts it does not let the next step start (the detach's: the
release, see below).

Checks performed with the evidence this cell has:

* inflation: the pressure curve of the board's reply (:func:`check_inflation`): the rise to the
  target pressure (its time within the crop's inflation timeout), the plateau it ended on and the
  largest fall on the way up (a fall means a leak or the item slipping out);
* detach: the main camera after the pull (:func:`check_detached`): a fresh frame, taken after the
  motion ended, must show no item of the crop near where the berry hung (still there: on its stem).
  This one check runs while the discard is planned and driven and is read before the release (the
  step tables' optimistic pipeline, :class:`~services.orchestrator.steps.PendingCheck`): a refuted
  detach fails the attempt at the detach before anything is let go over the punnet;
* release: the pressure the board reports after the release (:func:`check_released`).

Checks of the palm view that are NOT performed (:data:`NEEDS_PALM_CAMERA`), and why. The cell
has the in-palm camera and a palm-view detector, but that detector is trained on the view at the
pre-grasp point, where the berry is about 85 mm ahead of the lens and 90 px across. Inside the
tube its centre is the palm's set-back (40 mm) ahead and its near end under 20 mm: it fills the
middle of the image (220 px across), and the detector finds no berry there (none in 18
twin renders of the tube on the berry over nine grid cells, 18 of 18 at the pre-grasp point,
:mod:`tests.pure.test_orchestrator_verify_palm`). The endoscope has no depth, so depth over the
tube's inner disc is no evidence either; the twin draws no tube wall for the palm camera, and
inflating does not change its view of the berry. The berry in the tube after the ingestion, still
in it after the inflation, and the punnet view after the release stay unchecked: an ingestion is
scored from its motion alone and a release from its pressure alone. A palm detector trained on
in-tube views as well would make the first two checkable from the berry's box (its width against
the one at the set-back depth, its centre against the tube axis).
"""

from __future__ import annotations

import numpy as np

from schemas import GripperResult, TargetPose
from services.orchestrator.decisions import target_position_base
from services.orchestrator.settings import CropSequence

#: The palm-view checks this module does not make: the shipped palm detector, trained at the
#: pre-grasp point, sees no berry inside the tube (see the module docstring).
NEEDS_PALM_CAMERA: tuple[str, ...] = (
    "ingestion: the berry seen inside the tube (palm view; needs a detector trained on in-tube views)",
    "inflation: the berry still seen inside the tube once inflated (palm view; the same detector)",
    "release: the berry seen in the punnet (punnet view from the palm camera)",
)

#: The largest fall (kPa) along the rise that is still noise: the board flags a leak while
#: holding at a 2 kPa fall (services/gripper/protocol.py LEAK_DROP_KPA); a fall half that size on
#: the way up already means air escaping faster than the pumps fill (tube not sealed on the item).
RISE_FALL_MAX_KPA = 1.0
#: The plateau is the median of the curve's last this many readings: the inflate reply ends at
#: the reading where the board reported it holds, and a median of three rejects one noisy
#: reading while staying within one poll (20 ms, services/gripper/settings.py) of the end.
PLATEAU_SAMPLES = 3
#: A chamber at or below this pressure (kPa) has let go: the gripper driver's own release bound
#: (services/gripper/driver.py RELEASE_OK_KPA), far below any pressure that holds a berry.
RELEASED_KPA = 1.0


def rise_time_s(curve: np.ndarray, level_kpa: float) -> float | None:
    """Seconds from the command until the curve ((K, 2): s, kPa) first reaches ``level_kpa``, or
    None when it never does."""
    hit = np.nonzero(curve[:, 1] >= level_kpa)[0]
    return float(curve[hit[0], 0]) if len(hit) else None


def plateau_kpa(curve: np.ndarray) -> float:
    """The pressure the curve ended on (kPa): the median of its last :data:`PLATEAU_SAMPLES`."""
    return float(np.median(curve[-PLATEAU_SAMPLES:, 1]))


def largest_fall_kpa(curve: np.ndarray) -> float:
    """The largest drop (kPa) from a running maximum of the curve to a later reading."""
    p = curve[:, 1]
    return float(np.max(np.maximum.accumulate(p) - p)) if len(p) else 0.0


def check_inflation(result: GripperResult, profile: CropSequence, target_kpa: float | None = None
                    ) -> tuple[int, str, dict]:
    """The grab's evidence in its pressure curve: Complete when the curve reached the target
    (``target_kpa`` or the crop's ``inflate_kpa``, within ``pressure_tolerance_kpa``) within
    ``inflate_timeout_s``, ended on a plateau there and never fell more than
    :data:`RISE_FALL_MAX_KPA`; Partial when it ended at ``grab_partial_kpa`` or more; otherwise
    Unsatisfactory. A reply without a curve cannot be verified: Partial at best. Returns the
    score, why, and the measured rise time (s), plateau (kPa) and fall (kPa)."""
    want = profile.inflate_kpa if target_kpa is None else target_kpa
    curve = result.pressure_curve
    if curve is None or len(curve) < 2:
        return 1, "no pressure curve in the board's reply: the grab is not verified", {}
    curve = np.asarray(curve, dtype=float)
    level = want - profile.pressure_tolerance_kpa
    rise, plateau, fall = rise_time_s(curve, level), plateau_kpa(curve), largest_fall_kpa(curve)
    data = {"rise_time_s": rise, "plateau_kpa": plateau, "fall_kpa": fall}
    if plateau < profile.grab_partial_kpa:
        return 0, f"pressure curve ended at {plateau:.1f} kPa, below {profile.grab_partial_kpa:.1f} kPa", data
    if rise is None or rise > profile.inflate_timeout_s:
        return 1, f"pressure curve never reached {level:.1f} kPa within {profile.inflate_timeout_s:.1f} s", data
    if plateau < level:
        return 1, f"pressure curve fell back to {plateau:.1f} kPa after reaching {level:.1f} kPa", data
    if fall > RISE_FALL_MAX_KPA:
        return 1, f"pressure fell {fall:.1f} kPa on the way up (leak or slip)", data
    return 2, "", data


def check_released(result: GripperResult) -> tuple[int, str]:
    """The release's evidence: the pressure the board reports afterwards at or below
    :data:`RELEASED_KPA` (Complete); anything higher may still hold the berry (Unsatisfactory)."""
    if not result.ok:
        return reply_only(result)
    if result.pressure_kpa > RELEASED_KPA:
        return 0, f"still {result.pressure_kpa:.1f} kPa after the release (above {RELEASED_KPA:.1f} kPa)"
    return 2, ""


def reply_only(result: GripperResult) -> tuple[int, str]:
    """The open-loop score of a board action: its own reply, no evidence checked (Complete when
    the board says it did it)."""
    if not result.ok:
        return 0, f"{result.fault or 'failed'}: {result.reason}".strip()
    return 2, ""


def item_near(targets: list[TargetPose], crop: str, position_m: np.ndarray, radius_m: float) -> TargetPose | None:
    """The item of ``crop`` among ``targets`` nearest ``position_m`` (m, base frame) within
    ``radius_m`` (m), or None."""
    best: tuple[float, TargetPose] | None = None
    for t in targets:
        p = target_position_base(t) if t.crop == crop else None
        d = float(np.linalg.norm(p - position_m)) if p is not None else float("inf")
        if d <= radius_m and (best is None or d < best[0]):
            best = (d, t)
    return best[1] if best is not None else None


def check_detached(fresh: list[TargetPose] | None, crop: str, position_m: np.ndarray | None,
                   radius_m: float) -> tuple[int, str]:
    """The detach's evidence from the main camera: a frame taken after the pull (``fresh``; None
    when none came) showing no item of ``crop`` within ``radius_m`` (m, the crop's
    ``same_target_radius_m``) of where the berry hung. An item still there: on its stem
    (Unsatisfactory). No fresh frame: not verified (Partial). The check can refute a detach but
    not prove one: a berry hidden by the arm is not seen either."""
    if position_m is None:
        return 1, "no base-frame position for the berry: the detach is not verified"
    if fresh is None:
        return 1, "no camera frame after the pull: the detach is not verified"
    seen = item_near(fresh, crop, position_m, radius_m)
    if seen is not None:
        return 0, f"the camera still sees {seen.target_id} on its stem after the pull"
    return 2, ""
