"""Grading a flower attempt from the twin's truth, one judge per sub-task (detection, pose,
approach, ingestion, cut, dispose, release), each against what the twin's flower cutting
(:mod:`services.twin.flower_cutting`) recorded. Thresholds (all in :data:`LEGEND`):

* detection: the target lies within ``DETECTION_RADIUS_M`` of a true flower's apex;
* pose: Unsatisfactory when the plucking point lies above the flower's true calyx base (too
  shallow: the research's own failure, "underestimation", in 4 of its 60 test flowers); else
  within ``POSE_COMPLETE_M`` (Complete) / ``POSE_PARTIAL_M`` (Partial) of the twin's true cut point
  (the research's upper line at the true diameter);
* approach: the pre-cut pose the approach went to (commanded; the twin keeps no rest of the arm
  beside a flower) puts the jaws' centre beside the true stem: its distance from the stem's axis
  within ``capture_radius_m`` of the stand-off, at a depth between the calyx base and the cut band's
  end (Complete), on the stem below it (Partial), else Unsatisfactory;
* ingestion: the stem lay between the jaws when they closed (the flower severed: Complete; the
  jaws closed beside it: Unsatisfactory);
* cut: severed between the calyx base and ``cut band`` below it (Complete), deeper (a long stem:
  Partial), above the calyx base (the head damaged) or not at all (a miss): Unsatisfactory. The
  calyx base is the flower's true calyx height: the research's mean at the true diameter (Table
  6.1's regression line) plus the flower's own offset from it (``FlowerTruth.calyx_offset_m``, the
  twin profile's calyx scatter; 0 in ``ideal``); the cut band is the research's own safety offset
  (its upper 85 % line's distance below that regression line) plus ``POSE_COMPLETE_M``;
* dispose: the jaws opened over the punnet (the flower disposed: Complete; dropped elsewhere:
  Unsatisfactory); release: the flower left the jaws (disposed or dropped: Complete; still held:
  Unsatisfactory).

A sub-task the pipeline never tried is None (not reached), and nothing after an Unsatisfactory
sub-task is judged. Without the calyx scatter (the ``ideal`` profile) every calyx lies on the
mean line and the judges measure the pipeline's diameter, pose and arm errors only.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from schemas.twin import FlowerTruth, TwinTruth
from services.common.crops import CROPS_DIR
from services.common.config import read_yaml
from services.orchestrator.flower_reference import GRADED_LEGEND
from services.orchestrator.cutter_steps import PRECUT_STANDOFF_M, cutter_goals, plucking_point_base
from services.twin.flower_cutting import CutterModel

#: Sub-tasks of the flower sequence, in order.
FLOWER_ORDER = ("detection", "pose", "approach", "ingestion", "cut", "dispose", "release")
#: A target within this distance (m) of a true apex is a detection of that flower (twice the
#: berries' 30 mm: a flower head is up to 70 mm across).
DETECTION_RADIUS_M = 0.06
#: Plucking point against the true cut point (m): the berries' pose thresholds.
POSE_COMPLETE_M, POSE_PARTIAL_M = 0.010, 0.020
#: The cutter's reach as the twin judges it.
CUTTER = CutterModel()

#: The thresholds as the report's legend states them (services.orchestrator.flower_reference).
LEGEND = GRADED_LEGEND


@lru_cache(maxsize=8)
def plucking_lines(species: str) -> tuple[float, float, float]:
    """(slope, regression intercept mm, upper-line intercept mm) of Table 6.1 from the species'
    crop profile (``deploy/crops/<species>.yaml``, ``plucking:``)."""
    data = read_yaml(CROPS_DIR / f"{species}.yaml")["plucking"]
    return float(data["slope"]), float(data["regression_intercept_mm"]), float(data["intercept_mm"])


def calyx_band(flower: FlowerTruth) -> tuple[float, float]:
    """(calyx base depth below the apex m, end of the Complete cut band m) for a true flower: its
    calyx base on the research's regression line plus its own offset from it, never above the apex."""
    slope, regression, upper = plucking_lines(flower.species)
    d_mm = flower.diameter_m * 1000.0
    calyx = max(0.0, (slope * d_mm + regression) / 1000.0 + flower.calyx_offset_m)
    return calyx, calyx + (upper - regression) / 1000.0 + POSE_COMPLETE_M


def grade_cut_depth(flower: FlowerTruth) -> tuple[int, str]:
    """The cut from where the jaws severed the flower."""
    if flower.severed_depth_m is None:
        return 0, "missed: not severed"
    calyx, band = calyx_band(flower)
    d = flower.severed_depth_m
    if d < calyx:
        return 0, f"too shallow: {d * 1000:.1f} mm below the apex, calyx base at {calyx * 1000:.1f} mm (head damaged)"
    if d <= band:
        return 2, ""
    return 1, f"long stem: cut {d * 1000:.1f} mm below the apex, band ends at {band * 1000:.1f} mm"


def _stem_depth_grade(T_jaws: np.ndarray, flower: FlowerTruth, standoff_m: float) -> int:
    apex, axis = np.asarray(flower.apex, float), np.asarray(flower.T_base_target, float)[:3, 2]
    p = T_jaws[:3, 3]
    depth = float((apex - p) @ axis)
    radial = float(np.linalg.norm(p - (apex - depth * axis)))
    if abs(radial - standoff_m) > CUTTER.capture_radius_m:
        return 0
    calyx, band = calyx_band(flower)
    if calyx <= depth <= band:
        return 2
    return 1 if depth > band else 0


def match_flower(target, flowers: list[FlowerTruth]) -> FlowerTruth | None:
    if target is None or target.T_base_target is None or not flowers:
        return None
    p = np.asarray(target.T_base_target)[:3, 3]
    best = min(flowers, key=lambda f: float(np.linalg.norm(np.asarray(f.apex) - p)))
    return best if float(np.linalg.norm(np.asarray(best.apex) - p)) <= DETECTION_RADIUS_M else None


def grade_pose(pluck: np.ndarray, flower: FlowerTruth) -> tuple[int, str]:
    """The plucking point (m, base) against the true flower: too shallow (above its calyx base,
    along its true axis) is Unsatisfactory whatever the distance; else by its distance from the
    true cut point."""
    apex, axis = np.asarray(flower.apex, float), np.asarray(flower.T_base_target, float)[:3, 2]
    depth = float((apex - np.asarray(pluck, float)) @ axis)
    calyx, _ = calyx_band(flower)
    if depth < calyx:
        return 0, f"too shallow: {depth * 1000:.1f} mm below the apex, calyx base at {calyx * 1000:.1f} mm"
    err = float(np.linalg.norm(np.asarray(pluck, float) - np.asarray(flower.cut_point)))
    if err <= POSE_COMPLETE_M:
        return 2, ""
    return (1 if err <= POSE_PARTIAL_M else 0), f"{err * 1000:.1f} mm from the true cut point"


def grade_flower_from_truth(record, after: TwinTruth) -> dict[str, int | None]:
    """Grade one flower attempt against the twin's truth once it ended."""
    grades: dict[str, int | None] = {s: None for s in FLOWER_ORDER}
    flowers = list(after.flowers)
    target = record.target
    flower = match_flower(target, flowers)
    if flower is None:
        grades["detection"] = 0 if flowers else None
        return grades
    grades["detection"] = 2

    def tried(name: str) -> bool:
        return record.scores.get(name) is not None

    judged = {"pose": grade_pose(plucking_point_base(target), flower)[0]}
    goals = cutter_goals(target)  # the cutter frame's (pre-cut, cut) poses
    executed = (record.scores.get("approach") or 0) >= 1  # an approach that never moved stood nowhere
    judged["approach"] = 0 if isinstance(goals, str) or not executed else \
        _stem_depth_grade(goals[0], flower, PRECUT_STANDOFF_M)
    judged["ingestion"] = 2 if flower.severed_depth_m is not None else 0
    judged["cut"] = grade_cut_depth(flower)[0]
    judged["dispose"] = 2 if flower.state == "disposed" else 0
    judged["release"] = 2 if flower.state in ("disposed", "dropped") else 0
    for name in FLOWER_ORDER[1:]:
        if not tried(name):
            continue
        grades[name] = judged[name]
        if grades[name] == 0:
            break
    return grades
