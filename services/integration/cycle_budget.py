"""The time budget of a pick, phase by phase, beside the physical bound of the same path.

Read from a run's records: for every picked target, each step's wall time split into what the
peers report spending in it (the arm's motion, the planning, the board's own time: see
:func:`services.orchestrator.overheads.step_peer_time`) and the rest (the bus, the confirmation
reads the arm's replies cost beyond the motion, the orchestrator's sequencing). Beside it the
physical bound of what was done:

- a motion: the executed path's joint distance over the arm's joint speeds at the speed fraction
  the motion service commands, segment by segment (the slowest joint of a segment sets its time;
  no acceleration, so this is a lower bound the arm cannot beat);
- inflation, a cut, release: the board's own time, a pneumatic process the stack does not speed up;
- target selection and the checks: no bound (perception; nothing physical has to happen).

A *chained* pick starts where the pick before it in the same run ended (the discard pose): the
cycle a harvester repeats. The first pick of a run starts from wherever the arm was (home).
Pure: records in, numbers out (seconds).
"""

from __future__ import annotations

import statistics
from dataclasses import dataclass

import numpy as np

from services.orchestrator.records import RunStore
from services.orchestrator.overheads import BOARD_STEPS, picked_attempts, step_peer_time


def path_bound_s(waypoints_rad, max_speed_rad_s, speed_fraction: float) -> float:
    """Least time (s) to sweep a joint-space path: the sum over its segments of the slowest
    joint's |delta q| (rad) over its speed, ``max_speed_rad_s`` (rad/s per joint) scaled by
    ``speed_fraction`` (0..1]. Hand-written: a sum of maxima, not a trajectory optimiser."""
    W = np.asarray(waypoints_rad, dtype=float)
    if len(W) < 2:
        return 0.0
    speed = np.asarray(max_speed_rad_s, dtype=float) * float(speed_fraction)
    return float(np.sum(np.max(np.abs(np.diff(W, axis=0)) / speed, axis=1)))


@dataclass(frozen=True)
class PhaseBudget:
    """One step of a pick (seconds): its wall time, the peers' reported parts, and the bound."""

    phase: str
    wall_s: float
    motion_s: float
    planning_s: float
    board_s: float
    bound_s: float
    perception_s: float = 0.0

    @property
    def other_s(self) -> float:
        """Wall time beyond the peers' reported time (bus, confirmations, sequencing)."""
        return self.wall_s - self.motion_s - self.planning_s - self.board_s - self.perception_s


@dataclass(frozen=True)
class PickBudget:
    """One picked target: ``wall_s`` from the target query that found it to its release."""

    target_id: str
    chained: bool
    wall_s: float
    phases: tuple[PhaseBudget, ...]

    @property
    def bound_s(self) -> float:
        return sum(p.bound_s for p in self.phases)


def executed_bound_s(step: dict, max_speed_rad_s, speed_fraction: float) -> float:
    """Physical bound (s) of one step record: its executed paths (up to the waypoint each
    execution reached) or, for a board step, the board's own time."""
    data = step["data"]
    if step["step"] in BOARD_STEPS:
        return float(data.get("duration_s") or 0.0)
    plans = {p.get("plan_id"): p for p in data.get("plans", [])}
    total = 0.0
    for e in data.get("executions", []):
        plan = plans.get(e.get("plan_id"))
        if plan is None or not plan.get("waypoints_rad"):
            continue
        reached = int(e.get("reached") or 0)
        total += path_bound_s(plan["waypoints_rad"][:reached + 1], max_speed_rad_s, speed_fraction)
    return total


def pick_budgets(store: RunStore, run_id: str, max_speed_rad_s, speed_fraction: float) -> list[PickBudget]:
    """:class:`PickBudget` of every picked target of a run, in pick order."""
    ordinal_picked = {t.ordinal: t.outcome == "picked" for t in store.targets(run_id)}
    out = []
    for target, steps, wall_s in picked_attempts(store, run_id):
        phases = []
        for s in steps:
            if s["step"] in ("target", "run"):
                continue
            peer = step_peer_time(s)
            phases.append(PhaseBudget(s["step"], float(s["duration_s"]), peer.motion_s, peer.planning_s,
                                      peer.board_s, executed_bound_s(s, max_speed_rad_s, speed_fraction),
                                      peer.perception_s))
        out.append(PickBudget(target.target_id, ordinal_picked.get(target.ordinal - 1, False), wall_s,
                              tuple(phases)))
    return out


def _median(xs) -> float:
    return statistics.median(xs) if xs else float("nan")


def _p95(xs) -> float:
    return float(np.percentile(xs, 95)) if xs else float("nan")


def budget_table(picks: list[PickBudget]) -> str:
    """Markdown: per phase the mean wall time and its parts (ms; means, so that the parts add up
    to the wall time)."""
    rows = ["| phase | wall ms | arm motion ms | planning ms | board ms | vision ms | other ms | bound ms | n |",
            "|---|---|---|---|---|---|---|---|---|"]
    order: list[str] = []
    for p in picks:
        order += [ph.phase for ph in p.phases if ph.phase not in order]
    for phase in order:
        ph = [x for p in picks for x in p.phases if x.phase == phase]
        cols = [statistics.fmean([1000 * getattr(x, a) for x in ph])
                for a in ("wall_s", "motion_s", "planning_s", "board_s", "perception_s", "other_s", "bound_s")]
        rows.append(f"| {phase} | " + " | ".join(f"{c:.0f}" for c in cols) + f" | {len(ph)} |")
    return "\n".join(rows)


@dataclass(frozen=True)
class ChainedSummary:
    """Chained picks (s): median and p95 wall time, median bound, median of wall/bound."""

    n: int
    median_s: float
    p95_s: float
    bound_median_s: float
    ratio_median: float


def chained_summary(picks: list[PickBudget]) -> ChainedSummary:
    chained = [p for p in picks if p.chained]
    walls = [p.wall_s for p in chained]
    return ChainedSummary(len(chained), _median(walls), _p95(walls), _median([p.bound_s for p in chained]),
                          _median([p.wall_s / p.bound_s for p in chained if p.bound_s > 0]))
