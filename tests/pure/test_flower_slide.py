"""Choosing the side of a flower's stem the cutter comes from, knowing its slide plans: the
approach given the slide's goal (``plan_approach(..., T_slide=...)``) ends only where the slide
onto the stem plans clear of singularities, the Jacobian measure that judges "clear", and the
motion service's own conversion of the cutter frame's poses into its planning tool's goals."""

from __future__ import annotations

import types
from pathlib import Path

import numpy as np
import pytest

from services.integration.flower_bench import flower_cells, trial_scene
from services.motion import commands as C
from services.motion import load_robot, planning
from services.motion.robot import with_fixed_roll
from services.orchestrator.cutter_steps import CUTTER_FRAME, SIDES_DEG, cutter_goals

ROOT = Path(__file__).resolve().parents[2]
#: The flower crops' pre-grasp offset (deploy/crops/<flower>.yaml item_length_m), m.
ITEM_M = 0.03


@pytest.fixture(scope="module")
def robot():
    return load_robot(ROOT / "deploy" / "robots" / "mycobot_pro_320.yaml")


def bench_flower(species: str, position: str, tilt_deg: float, seed: int):
    """A target (base frame = camera frame) at the true plucking point of one bench trial's flower."""
    (cell,) = [c for c in flower_cells([species])
               if c.position == position and round(np.degrees(c.tilt_rad)) == tilt_deg]
    f = trial_scene(cell, seed).flowers[0]
    T = f.T_base_target()
    return types.SimpleNamespace(T_base_target=T, T_camera_target=T, plucking_point=f.cut_point)


def tool_goals(robot, target, side_deg):
    return C.frame_goals(robot.model, CUTTER_FRAME, *cutter_goals(target, side_deg))


def test_the_first_side_whose_approach_plans_may_have_a_slide_that_does_not(robot):
    # The case the bench met (27 of 150 flowers): side 0 of this marigold plans its approach, but
    # the slide from where it ends crosses a singularity. Without the slide's goal nothing says so.
    held = with_fixed_roll(robot)
    pre, cut = tool_goals(robot, bench_flower("marigold", "near-left", 0, 0), 0.0)
    blind = planning.plan_approach(held, pre, ITEM_M, robot.home)
    assert blind.ok, blind.reason
    slide = planning.plan_line(held, planning.pre_grasp_pose(pre, ITEM_M), cut, blind.end, kind="ingestion")
    assert not slide.ok and "singularity" in slide.reason


def test_an_approach_given_its_slide_is_refused_on_that_side_and_the_side_it_picks_slides(robot):
    held = with_fixed_roll(robot)
    target = bench_flower("marigold", "near-left", 0, 0)
    pre, cut = tool_goals(robot, target, 0.0)
    refused = planning.plan_approach(held, pre, ITEM_M, robot.home, T_slide=cut)
    assert not refused.ok and "from the pre-grasp" in refused.reason
    for side in SIDES_DEG[1:]:
        pre, cut = tool_goals(robot, target, side)
        path = planning.plan_approach(held, pre, ITEM_M, robot.home, T_slide=cut)
        if path.ok:
            break
    assert path.ok, path.reason
    # From where the approach ends, the slide the ingestion will plan does plan, clear of singularities.
    slide = planning.plan_line(held, planning.pre_grasp_pose(pre, ITEM_M), cut, path.end, kind="ingestion")
    assert slide.ok, slide.reason
    assert planning.singular_margin(held, slide.waypoints).min() >= planning.SLIDE_MIN_SINGULAR_M_PER_RAD
    np.testing.assert_allclose(held.fk(slide.end)[:3, 3], cut[:3, 3], atol=1e-3)


def test_the_singular_margin_is_zero_where_the_wrist_axes_align_and_a_slide_there_is_refused(robot):
    held = with_fixed_roll(robot)
    wrist = robot.home.copy()
    wrist[4] = 0.0  # joint 5 at zero lines up the axes of joints 4 and 6: a wrist singularity
    margin = planning.singular_margin(held, np.stack([robot.home, wrist]))
    assert margin[0] > planning.SLIDE_MIN_SINGULAR_M_PER_RAD > 1e-9 > margin[1]
    path = planning.JointPath("ingestion", np.stack([robot.home, wrist]), held.fk(np.stack([robot.home, wrist])))
    refused = planning.singular_refusal(held, path)
    assert refused is not None and refused.checkpoint == 1 and "near a singularity" in refused.reason
    at_home = planning.JointPath("ingestion", robot.home[None], held.fk(robot.home)[None])
    assert planning.singular_refusal(held, at_home) is None


def test_a_tilted_slide_keeps_the_tilt_the_approach_arrived_with():
    from scipy.spatial.transform import Rotation

    T_req, T_slide = np.eye(4), np.eye(4)
    T_slide[:3, 3] = (0.2, 0.0, 0.1)
    T_tilt = np.eye(4)
    T_tilt[:3, :3] = Rotation.from_rotvec([0.0, 0.2, 0.0]).as_matrix()
    out = planning.tilted_slide(T_slide, T_req, T_tilt)
    np.testing.assert_allclose(out[:3, 3], T_slide[:3, 3])
    np.testing.assert_allclose(out[:3, :3], T_tilt[:3, :3], atol=1e-12)


def test_motion_turns_a_named_frames_poses_into_its_tools_goals_and_back(robot):
    T = np.eye(4)
    T[:3, 3] = (0.22, 0.05, 0.0)
    goal, none = C.frame_goals(robot.model, "cutter", T, None)
    assert none is None
    np.testing.assert_allclose(goal @ robot.model.T_tool_frame("cutter"), T, atol=1e-12)
    np.testing.assert_allclose(C.in_frame(robot.model, "cutter", goal), T, atol=1e-12)
    assert C.frame_goals(robot.model, "", T)[0] is T and C.in_frame(robot.model, "", goal) is goal
    assert "laser" in C.frame_goals(robot.model, "laser", T)
