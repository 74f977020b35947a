"""The flower steps of a crop whose end effector is the cutter (``harvest.cut.gripper_action:
cut``): the cutter's jaws, not the tube, are brought to the stem at the plucking point the pose
stage computed, and the board's CUT severs it and holds the flower until the release.

Geometry (metres, base frame). The cut pose C puts the cutter frame (the arm description's
``tools.cutter``: jaws advancing along its z, closing across a stem along its x) at the plucking
point P with x down the flower's growth axis and z horizontal, pointing away from the arm's base
(the jaws reach past the stem from the arm's side). The pre-cut pose is C moved back along its z
by :data:`PRECUT_STANDOFF_M`, so the jaws come down beside the stem, clear of it, and the
ingestion slides them onto it. Both are poses of the cutter frame: every plan request names the
frame (``PlanRequest.tool_frame``) and the motion service, which loaded the arm's description,
turns them into its planning tool's goals; this service reads no description. Each approach
request carries the slide's goal too (``T_base_slide``), so a side of the stem whose slide cannot
be planned is refused before the arm moves. Pure helpers first, then the step functions the
flower table uses through :func:`or_cutter` (other flower crops keep their steps).
"""

from __future__ import annotations

import dataclasses
import collections
import logging

import numpy as np

from scipy.spatial.transform import Rotation

from services.orchestrator.calls import PLANNING_FAILED
from services.orchestrator.sequence import Step, cut_command, tilted_like
from services.orchestrator.steps import AttemptContext, StepKit, StepOutcome, gripper_step

log = logging.getLogger("harvest.orchestrator")

#: The pre-cut point stands this far (m) back from the stem along the jaws' advance: the
#: jaws' opening (about 18 mm deep, docs/gripper-protocol.md) plus margin for the pose's error.
PRECUT_STANDOFF_M = 0.04
#: The arm description's frame the cut and pre-cut poses are for (its ``tools:``).
CUTTER_FRAME = "cutter"
#: The board counts the jaws closed at 980 permille (services.gripper.protocol.JAW_CLOSED_PERMILLE).
JAWS_CLOSED = 0.98


def uses_cutter(profile) -> bool:
    """Whether a crop profile's cut is the cutter's (not an inflate-and-pull)."""
    return profile.cut is not None and profile.cut.gripper_action == "cut"


def plucking_point_base(target) -> np.ndarray | None:
    """The pose stage's plucking point (camera frame) in the base frame (m), through the target's
    own T_base_target and T_camera_target; None without a base-frame pose."""
    if target.T_base_target is None:
        return None
    T_base_camera = np.asarray(target.T_base_target, float) @ np.linalg.inv(np.asarray(target.T_camera_target, float))
    return T_base_camera[:3, :3] @ np.asarray(target.plucking_point, float) + T_base_camera[:3, 3]


def cut_pose(plucking_point: np.ndarray, growth_axis: np.ndarray) -> np.ndarray | None:
    """The cutter frame's pose at the stem (4x4, m): origin at ``plucking_point``, x down the
    growth axis, z horizontal away from the base's z axis; None for a stem straight above the
    base (no direction to come from)."""
    x = -np.asarray(growth_axis, float)
    x /= np.linalg.norm(x)
    out = np.array([plucking_point[0], plucking_point[1], 0.0])
    z = out - (out @ x) * x
    if np.linalg.norm(z) < 1e-6:
        return None
    z /= np.linalg.norm(z)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([x, np.cross(z, x), z])
    T[:3, 3] = plucking_point
    return T


def precut_pose(T_cut: np.ndarray, standoff_m: float = PRECUT_STANDOFF_M) -> np.ndarray:
    """The cut pose moved back along its z (the jaws' advance) by ``standoff_m`` (m)."""
    T = np.array(T_cut, dtype=float, copy=True)
    T[:3, 3] -= standoff_m * T[:3, 2]
    return T


#: The sides the jaws may come at a stem from, tried in this order: turns (deg) about the stem of
#: the side facing away from the arm's base (a stem can be cut from any side; the arm reaches
#: some sides only, and the slide onto the stem plans from some only).
SIDES_DEG = (0.0, -45.0, 45.0, -90.0, 90.0, -135.0, 135.0, 180.0)


def turned_about_axis(T: np.ndarray, axis: np.ndarray, angle_rad: float) -> np.ndarray:
    """``T`` (4x4) turned by ``angle_rad`` (rad) about ``axis`` (unit) through its own origin."""
    out = np.array(T, dtype=float, copy=True)
    out[:3, :3] = Rotation.from_rotvec(np.asarray(axis, float) * angle_rad).as_matrix() @ out[:3, :3]
    return out


def cutter_goals(target, side_deg: float = 0.0) -> tuple[np.ndarray, np.ndarray] | str:
    """(pre-cut, cut) poses of the cutter frame (4x4, m, base frame) for a flower target with the
    jaws coming from side ``side_deg`` (deg, :data:`SIDES_DEG`), or why there are none."""
    p = plucking_point_base(target)
    if p is None:
        return "target has no base-frame pose for its plucking point"
    axis = np.asarray(target.T_base_target, float)[:3, 2]
    T_cut = cut_pose(p, axis)
    if T_cut is None:
        return "plucking point straight above the arm's base: no side to cut from"
    T_cut = turned_about_axis(T_cut, axis, np.radians(side_deg))
    return precut_pose(T_cut), T_cut


# -- steps ------------------------------------------------------------------------------------------
class FixedRollCalls:
    """The guarded calls with every plan asked for the cutter frame (:data:`CUTTER_FRAME`) and
    with ``fixed_roll``: the tube is axisymmetric, the cutter beside it is not, so the roll the
    planner would leave free decides where the jaws go. ``goals``: (goal, slide goal) pairs to ask
    for in order, the next when the motion service finds no plan to one (the jaws may come at a
    stem from any side, and the approach to a side is refused when the slide onto the stem from it
    would not plan); ``chosen`` is the index that planned. Everything else is the wrapped calls'."""

    def __init__(self, calls, goals: list[tuple[np.ndarray, np.ndarray]] | None = None):
        self._calls = calls
        self.goals = list(goals or [])
        self.chosen = 0

    def __getattr__(self, name):
        return getattr(self._calls, name)

    def plan(self, run, chain, step: Step, req):
        plan, why = None, "no goal"
        held = {"fixed_roll": True, "tool_frame": CUTTER_FRAME}
        for i, (goal, slide) in enumerate(self.goals or [(req.T_base_goal, None)]):
            update = held if not self.goals else {**held, "T_base_goal": goal, "T_base_slide": slide}
            plan, why = self._calls.plan(run, chain, step, chain.request_plan(step, req.model_copy(update=update)))
            if plan is not None or why.startswith(PLANNING_FAILED):
                self.chosen = i
                return plan, why
        return plan, why

    def plan_and_execute(self, run, chain, plans: dict, step: Step, req, plan_key: str | None = None):
        plan, why = self.plan(run, chain, step, req)
        if plan is None:
            return 0, why
        plans[plan_key or step.value] = plan.plan_id
        return self._calls.execute(run, chain, plan)


def fixed_roll(kit: StepKit, goals: list[tuple[np.ndarray, np.ndarray]] | None = None) -> StepKit:
    """``kit`` whose plans are for the cutter frame and hold the tool's roll (:class:`FixedRollCalls`)."""
    return dataclasses.replace(kit, calls=FixedRollCalls(kit.calls, goals))


def ingestion(kit: StepKit, ctx: AttemptContext, default) -> StepOutcome:
    """The table's ingestion (a straight slide to ``ctx.goal``: the jaws onto the stem), its roll held."""
    return default(fixed_roll(kit), ctx)


def approach(kit: StepKit, ctx: AttemptContext, default) -> StepOutcome:
    """The table's approach, to the pre-cut pose instead of onto the head, from the first side of
    the stem the motion service plans both the approach and the slide onto the stem from; the
    ingestion that follows slides the jaws onto the stem (``ctx.goal``: the cut pose, tilted as
    the approach was)."""
    first = _sides_tried(ctx)
    sides = [SIDES_DEG[(first + k) % len(SIDES_DEG)] for k in range(len(SIDES_DEG))]
    candidates = [cutter_goals(ctx.target, side) for side in sides]
    if isinstance(candidates[0], str):
        ctx.chain.begin(Step.APPROACH, ctx.receipt)
        return StepOutcome(0, candidates[0], end=("skipped", f"unreachable: {candidates[0]}"))
    original = ctx.target
    ctx.target = original.model_copy(update={"T_base_approach": candidates[0][0]})
    kit_held = fixed_roll(kit, candidates)
    try:
        out = default(kit_held, ctx)
    finally:
        ctx.target = original
    chosen = kit_held.calls.chosen
    _note_side(ctx, first + chosen + 1)  # a retry of this flower comes from the next side
    precut, cut = candidates[chosen]
    out.data["cut_side_deg"] = sides[chosen]
    # A tilted approach (within the crop's cone) keeps its tilt for the slide onto the stem.
    ctx.goal = cut if ctx.approached is None else tilted_like(cut, precut, ctx.approached)
    out.data.update({"T_base_precut": precut, "T_base_cut": ctx.goal})
    return out


#: The sides tried per flower in each run, so that a retry after a failed slide comes from the
#: next side: run id -> list of (plucking point m, next side index); the newest runs only.
_SIDES: "collections.OrderedDict[str, list]" = collections.OrderedDict()
#: Runs whose sides are remembered (a run is one at a time; a few cover overlapping tests).
_SIDES_RUNS = 8


def _sides_tried(ctx: AttemptContext) -> int:
    p = plucking_point_base(ctx.target)
    for q, n in _SIDES.get(ctx.run.run_id, []):
        if p is not None and float(np.linalg.norm(q - p)) <= ctx.run.profile.same_target_radius_m:
            return n
    return 0


def _note_side(ctx: AttemptContext, n: int) -> None:
    p = plucking_point_base(ctx.target)
    if p is None:
        return
    radius = ctx.run.profile.same_target_radius_m
    seen = [(q, m) for q, m in _SIDES.get(ctx.run.run_id, []) if float(np.linalg.norm(q - p)) > radius]
    _SIDES[ctx.run.run_id] = seen + [(p, n)]
    _SIDES.move_to_end(ctx.run.run_id)
    while len(_SIDES) > _SIDES_RUNS:
        _SIDES.popitem(last=False)


def score_cut(result) -> tuple[int, str]:
    """The pipeline's own score of a cut from the board's reply: Complete when the jaws closed
    (severed and holding), Unsatisfactory with the board's reason otherwise (a jam: a stem the
    cutter cannot sever)."""
    if result.ok and result.jaw_position >= JAWS_CLOSED:
        return 2, ""
    if result.ok:
        return 0, f"jaws at {result.jaw_position:.2f}, not closed"
    return 0, f"{result.fault or 'failed'}: {result.reason}"


def cut(kit: StepKit, ctx: AttemptContext, default) -> StepOutcome:
    """CUT on the board: the jaws close on the stem and keep hold of the flower (no pull)."""
    action = ctx.run.profile.cut
    cmd = cut_command(ctx.chain, ctx.receipt, kit.header(), "cut", action.target_kpa, action.timeout_s)
    return gripper_step(kit, ctx, cmd, action.timeout_s + kit.settings.timeouts.gripper_margin_s, score_cut)


def or_cutter(default, cutter_step):
    """A table step: ``cutter_step`` for a crop cut by the cutter, ``default`` otherwise."""
    def step(kit: StepKit, ctx: AttemptContext) -> StepOutcome:
        if uses_cutter(ctx.run.profile):
            return cutter_step(kit, ctx, default)
        return default(kit, ctx)
    step.__name__ = getattr(cutter_step, "__name__", "step")
    step.__doc__ = cutter_step.__doc__
    return step
