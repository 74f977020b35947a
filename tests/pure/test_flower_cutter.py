"""The flower cutter without the bus: the cut and pre-cut poses for the arm's cutter frame, the
twin's flower cutting (which stem is in the jaws, where a closure severs it, where the flower
falls) and the flower judges' thresholds."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from schemas.twin import FlowerTruth
from services.gripper.board_twin import CutEvent
from services.integration.flower_grading import POSE_COMPLETE_M, calyx_band, grade_cut_depth, plucking_lines
from services.motion import load_robot
from services.motion.robot import with_fixed_roll
from services.common.tool_frames import tool_goal_for
from services.orchestrator.cutter_steps import PRECUT_STANDOFF_M, cut_pose, precut_pose
from services.twin.flower_cutting import CutterModel, FlowerCutting, in_jaws
from services.twin.scene import FLOWER_STEM_RADIUS_M, FlowerSpec, PunnetSpec, Scene

ROOT = Path(__file__).resolve().parents[2]
DESCRIPTION = ROOT / "deploy" / "robots" / "mycobot_pro_320.yaml"


def test_the_cut_pose_puts_the_cutter_frame_at_the_plucking_point_across_the_stem():
    p, axis = np.array([0.2, 0.1, 0.0]), np.array([0.0, 0.0, 1.0])
    T = cut_pose(p, axis)
    assert np.allclose(T[:3, 3], p)
    assert np.allclose(T[:3, 0], -axis)  # the jaws close across the stem: x down it
    assert abs(T[:3, 2] @ axis) < 1e-12 and T[:3, 2] @ np.array([0.2, 0.1, 0.0]) > 0  # away from the base
    assert np.allclose(T[:3, :3].T @ T[:3, :3], np.eye(3)) and np.isclose(np.linalg.det(T[:3, :3]), 1.0)
    pre = precut_pose(T)
    assert np.isclose(np.linalg.norm(pre[:3, 3] - p), PRECUT_STANDOFF_M)
    assert cut_pose(np.array([0.0, 0.0, 0.1]), axis) is None  # straight above the base: no side


def test_the_planning_tool_goal_puts_the_description_cutter_frame_where_asked():
    robot = load_robot(DESCRIPTION)
    T_tool_cutter = robot.model.T_tool_frame("cutter")
    T_cut = cut_pose(np.array([0.22, 0.05, 0.0]), np.array([0.0, 0.0, 1.0]))
    goal = tool_goal_for(T_cut, T_tool_cutter)
    assert np.allclose(goal @ T_tool_cutter, T_cut)
    assert goal[:3, 2] @ np.array([0.0, 0.0, -1.0]) > 0.999  # the tube points down beside the flower
    free = robot.ik(goal, q_start=robot.home)  # the tube's roll is free: the jaws land anywhere on a circle
    held = with_fixed_roll(robot)
    res = held.ik(goal, q_start=robot.home)
    assert res.ok, res.reason
    assert np.allclose(held.fk(res.q) @ T_tool_cutter, T_cut, atol=2e-3)
    assert robot.tool_axisymmetric and not held.tool_axisymmetric and free.ok
    with pytest.raises(KeyError):
        robot.model.T_tool_frame("laser")


class Board:
    """The board twin's truth as the flower cutting reads it, and the loads it is told."""

    def __init__(self):
        self.jaw, self.cuts, self.loads = 0.0, [], []

    def true_state(self):
        return self

    def set_cutter_load(self, d: float) -> None:
        self.loads.append(d)


class World:
    def __init__(self, flowers):
        self.scene = Scene(name="t", kind="flowers", seed=0, flowers=flowers, bench_z_m=-0.05, ground_z_m=-0.05,
                           punnet=PunnetSpec(centre=(0.0, 0.26, -0.05)))


def flower(**kw) -> FlowerSpec:
    return FlowerSpec(id="f0", species="marigold", apex=(0.22, 0.05, 0.06), diameter_m=0.05, stem_length_m=0.1, **kw)


def jaws_at(point) -> np.ndarray:
    """A tool pose whose cutter frame is at ``point`` (identity cutter offset for the test)."""
    T = np.eye(4)
    T[:3, 3] = point
    return T


def test_a_closure_on_the_stem_severs_it_at_the_jaws_depth_and_the_flower_falls_into_the_punnet():
    f = flower()
    world, board = World([f]), Board()
    cutting = FlowerCutting(np.eye(4))
    at_cut = f.cut_point + np.array([0.004, 0.0, 0.0])  # 4 mm off the axis: within the 9 mm jaws
    cutting.step(world, board, jaws_at(at_cut), 0.0)
    assert board.loads[-1] == pytest.approx(2 * FLOWER_STEM_RADIUS_M)  # the board works against it
    board.jaw, board.cuts = 1.0, [CutEvent(1.0, 2 * FLOWER_STEM_RADIUS_M)]
    cutting.step(world, board, jaws_at(at_cut), 1.0)
    cut = cutting.flowers["f0"]
    assert cut.state == "held" and cut.severed_depth_m == pytest.approx(f.cut_depth_m)
    assert cut.severed_radial_m == pytest.approx(0.004) and not world.scene.flowers  # no longer drawn
    cutting.step(world, board, jaws_at((0.0, 0.26, 0.15)), 2.0)  # carried over the punnet, still closed
    assert cut.state == "held"
    board.jaw = 0.0
    cutting.step(world, board, jaws_at((0.0, 0.26, 0.15)), 3.0)
    assert cut.state == "disposed"
    cutting.restore(world)
    assert [x.id for x in world.scene.flowers] == ["f0"] and not cutting.flowers


def test_a_closure_beside_the_stem_is_a_miss_and_opening_elsewhere_drops_the_flower():
    f = flower()
    world, board = World([f]), Board()
    cutting = FlowerCutting(np.eye(4))
    beside = f.cut_point + np.array([0.02, 0.0, 0.0])  # 20 mm off: outside the jaws
    assert not in_jaws(jaws_at(beside), f, CutterModel())[0]
    cutting.step(world, board, jaws_at(beside), 0.0)
    assert board.loads[-1] == 0.0
    board.jaw, board.cuts = 1.0, [CutEvent(0.5, 0.0)]
    cutting.step(world, board, jaws_at(beside), 0.5)
    assert cutting.flowers["f0"].state == "on_bench" and cutting.flowers["f0"].near_misses_m == [pytest.approx(0.02)]
    board.jaw = 0.0
    cutting.step(world, board, jaws_at(f.cut_point), 1.0)
    board.jaw, board.cuts = 1.0, board.cuts + [CutEvent(1.5, 0.004)]
    cutting.step(world, board, jaws_at(f.cut_point), 1.5)
    board.jaw = 0.0
    cutting.step(world, board, jaws_at((0.3, -0.2, 0.1)), 2.0)  # opened away from the punnet
    assert cutting.flowers["f0"].state == "dropped"


def _truth(depth_m: float | None) -> FlowerTruth:
    f = flower()
    return FlowerTruth(id=f.id, species=f.species, T_base_target=f.T_base_target(), apex=np.asarray(f.apex),
                       cut_point=f.cut_point, diameter_m=f.diameter_m, cut_depth_m=float(f.cut_depth_m),
                       state="held" if depth_m is not None else "on_bench", severed_depth_m=depth_m)


def test_the_cut_judge_uses_the_researchs_calyx_line_and_its_own_safety_offset():
    slope, regression, upper = plucking_lines("marigold")
    assert (slope, regression, upper) == (0.66, 7.10, 37.91)  # Table 6.1
    calyx, band = calyx_band(_truth(None))
    assert calyx == pytest.approx((0.66 * 50 + 7.10) / 1000)
    assert band - calyx == pytest.approx((37.91 - 7.10) / 1000 + POSE_COMPLETE_M)
    assert grade_cut_depth(_truth(None))[0] == 0  # a miss
    assert grade_cut_depth(_truth(calyx - 0.001))[0] == 0  # above the calyx base: the head damaged
    assert grade_cut_depth(_truth(flower().cut_depth_m))[0] == 2  # at the research's upper line
    assert grade_cut_depth(_truth(band + 0.001)) == (1, pytest.approx(grade_cut_depth(_truth(band + 0.001))[1]))
    assert "long stem" in grade_cut_depth(_truth(band + 0.001))[1]


def test_the_reports_legend_states_the_graders_thresholds():
    from services.integration import flower_grading as G

    text = G.LEGEND
    for value_mm in (G.DETECTION_RADIUS_M, G.POSE_COMPLETE_M, G.POSE_PARTIAL_M, PRECUT_STANDOFF_M,
                     G.CUTTER.capture_radius_m):
        assert f"{value_mm * 1000:.0f} mm" in text
    assert "regression line" in text and "upper-85 %" in text


def test_the_flower_reference_is_the_researchs_own_and_says_where_it_has_no_figure():
    from services.orchestrator.flower_reference import plucking_figure, reference_rows

    pct, lo, hi, k, n = plucking_figure()
    assert (k, n) == (56, 60) and lo < pct < hi  # 1 snapdragon, 1 pansy, 2 marigolds underestimated
    rows = dict((s, fig) for s, fig, _ in reference_rows(("detection", "pose", "cut", "release")))
    assert rows["cut"] == rows["release"] == "no figure" and "68" in rows["detection"]
    assert plucking_figure(["marigold"])[3:] == (18, 20)


def test_the_demo_summary_names_every_flower_of_the_crop_attempted_or_why_not():
    from services.integration.flower_summary import flower_lines
    from services.orchestrator.records import TargetRow

    picked = _truth(0.07).model_copy(update={"state": "disposed"})
    unseen = _truth(None).model_copy(update={"id": "f9", "apex": np.array([0.0, -0.2, 0.06])})
    other = _truth(None).model_copy(update={"id": "f7", "species": "pansy"})
    T = np.eye(4)
    T[:3, 3] = flower().head_centre
    steps = [{"step": "select", "target_id": "t1", "data": {"T_base_approach": T.tolist()}},
             {"step": "select", "target_id": "t1-retry1", "data": {"T_base_approach": T.tolist()}}]
    targets = [TargetRow("r", "t1", 1, "all", "failed", "ingestion: plan refused", 0, 1),
               TargetRow("r", "t1-retry1", 2, "all", "picked", "", 1, 2)]
    lines = flower_lines([picked, unseen, other], "marigold", targets, steps)
    assert lines[0] == "bench: 2 marigold flower(s) (and 1 of other species)"
    assert "  f0: attempted - t1: picked after 1 retry; severed 70.0 mm below its apex, disposed" in lines
    assert any(line.startswith("  f9: not attempted: not detected") for line in lines)


def test_the_field_twin_scatters_each_calyx_about_the_research_line_and_the_ideal_does_not():
    from services.twin.errors import CALYX_RESIDUAL_PARAMETERS, TrialFaults, load_profile

    field, ideal = load_profile("field"), load_profile("ideal")
    faults = TrialFaults(field, seed=5, trial=3)
    assert faults.calyx_offset_m("f0", "marigold") == faults.calyx_offset_m("f0", "marigold")  # one flower, one draw
    assert TrialFaults(ideal, seed=5, trial=3).calyx_offset_m("f0", "marigold") == 0.0
    assert faults.calyx_offset_m("f0", "rose") == 0.0  # no spread given: on the line
    # Derived from Table 6.1: the upper line stands 1.4395 sigma above the regression line.
    for species, name in CALYX_RESIDUAL_PARAMETERS.items():
        slope, regression, upper = plucking_lines(species)
        assert field.value(name) == pytest.approx((upper - regression) / 1000 / 1.4395, abs=1e-4)
        draws = np.array([TrialFaults(field, seed=1, trial=t).calyx_offset_m("f0", species) for t in range(400)])
        assert abs(draws.mean()) < 0.25 * field.value(name) and draws.std() == pytest.approx(field.value(name), rel=0.15)
        # About 7.5 % of flowers have their calyx below the research's upper line (4 of 60 in its test set).
        assert 0.03 < np.mean(draws > (upper - regression) / 1000) < 0.13


def test_a_calyx_below_the_research_line_makes_the_plucking_point_too_shallow():
    from services.integration.flower_grading import grade_pose

    deep = _truth(None).model_copy(update={"calyx_offset_m": 0.035})  # beyond the 30.8 mm safety offset
    calyx, band = calyx_band(deep)
    assert calyx == pytest.approx((0.66 * 50 + 7.10) / 1000 + 0.035)
    assert band - calyx == pytest.approx((37.91 - 7.10) / 1000 + POSE_COMPLETE_M)
    at_rule = np.asarray(deep.cut_point)  # the research's upper line at the true diameter
    assert grade_pose(at_rule, _truth(None))[0] == 2
    score, why = grade_pose(at_rule, deep)
    assert score == 0 and "too shallow" in why
    assert grade_cut_depth(deep.model_copy(update={"severed_depth_m": float(deep.cut_depth_m)}))[0] == 0
    shallow = _truth(None).model_copy(update={"calyx_offset_m": -0.025})  # the calyx 25 mm above the line
    assert grade_cut_depth(shallow.model_copy(update={"severed_depth_m": float(shallow.cut_depth_m)}))[0] == 1


def test_a_severed_flower_keeps_its_drawn_calyx_offset_in_the_truth():
    from services.twin.errors import TrialFaults, load_profile

    f = flower()
    world, board = World([f]), Board()
    world.faults = TrialFaults(load_profile("field"), seed=2, trial=1)
    cutting = FlowerCutting(np.eye(4))
    cutting.step(world, board, jaws_at(f.cut_point), 0.0)
    board.jaw, board.cuts = 1.0, [CutEvent(1.0, 2 * FLOWER_STEM_RADIUS_M)]
    cutting.step(world, board, jaws_at(f.cut_point), 1.0)
    assert not world.scene.flowers  # severed: no longer on the bench
    truth = cutting.annotate(types_truth([]))
    (msg,) = truth.flowers
    assert msg.calyx_offset_m == world.faults.calyx_offset_m("f0", "marigold") != 0.0


def types_truth(flowers):
    """A truth message holding only ``flowers`` (what the cutting annotates)."""
    from schemas.base import Header
    from schemas.twin import TwinTruth

    return TwinTruth(header=Header(source="twin"), scene_name="t", scene_kind="flowers", scene_seed=0, trial=1,
                     sim_time_s=0.0, flowers=flowers)
