"""The pick's time budget: each phase's wall time split into the peers' reported parts, beside the
physical bound of the path the arm really executed."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.integration.cycle_budget import (budget_table, chained_summary, path_bound_s, pick_budgets)
from services.orchestrator.records import RunStore

SPEED_RAD_S = np.full(6, math.radians(180.0))  # the shipped MyCobot 320 description's joint speeds


def test_a_path_bound_is_the_slowest_joint_of_each_segment_at_the_speed_fraction():
    W = np.zeros((3, 6))
    W[1, 0] = math.radians(90.0)                       # segment 1: joint 1 sweeps 90 deg
    W[2] = W[1]
    W[2, 1], W[2, 2] = math.radians(18.0), math.radians(-36.0)  # segment 2: joint 3 is the slowest
    # At 30 % of 180 deg/s = 54 deg/s: 90/54 s + 36/54 s.
    assert path_bound_s(W, SPEED_RAD_S, 0.3) == pytest.approx(90 / 54 + 36 / 54)
    assert path_bound_s(W, SPEED_RAD_S, 1.0) == pytest.approx((90 + 36) / 180)
    assert path_bound_s(W[:1], SPEED_RAD_S, 0.3) == 0.0


def _step(store, run, target, step, t0_ns, duration_s, data):
    store.append_step(run, target, step, "complete", 2, t0_ns, duration_s, "", data)


def _pick(store, run, target, ordinal, t0_ns, partial_reach: bool = False):
    """One recorded pick: an approach of two segments (only the first reached when
    ``partial_reach``), an inflation, a release."""
    store.start_target(run, target, ordinal)
    W = [[0.0] * 6, [math.radians(54.0)] + [0.0] * 5, [math.radians(54.0), math.radians(108.0)] + [0.0] * 4]
    _step(store, run, target, "select", t0_ns, 0.05, {"query_s": 0.04})
    _step(store, run, target, "approach", t0_ns + 50_000_000, 3.5,
          {"query_s": 3.45, "plans": [{"plan_id": f"a-{target}", "waypoints_rad": W, "planning_ms": 200.0}],
           "executions": [{"plan_id": f"a-{target}", "reached": 1 if partial_reach else 2, "duration_s": 3.2}]})
    _step(store, run, target, "inflation", t0_ns + 3_600_000_000, 2.1, {"duration_s": 2.0, "query_s": 2.05})
    _step(store, run, target, "release", t0_ns + 5_700_000_000, 0.8, {"duration_s": 0.7, "query_s": 0.75})
    store.finish_target(run, target, "picked")


def test_pick_budgets_split_each_phase_and_bound_the_executed_path(tmp_path):
    store = RunStore(tmp_path)
    try:
        store.create_run("r1", "blackberry", "blackberry", 3)
        _pick(store, "r1", "b1", 1, 1_000_000_000)
        _pick(store, "r1", "b2", 2, 9_000_000_000, partial_reach=True)
        store.start_target("r1", "b3", 3)
        store.finish_target("r1", "b3", "failed", "grab")
        picks = pick_budgets(store, "r1", SPEED_RAD_S, 0.3)
    finally:
        store.close()
    assert [(p.target_id, p.chained) for p in picks] == [("b1", False), ("b2", True)]  # b3 was not picked
    approach = next(ph for ph in picks[0].phases if ph.phase == "approach")
    assert (approach.motion_s, approach.planning_s, approach.board_s) == (3.2, 0.2, 0.0)
    assert approach.other_s == pytest.approx(0.1)
    assert approach.bound_s == pytest.approx(54 / 54 + 108 / 54)  # two segments at 54 deg/s
    # Only what was executed counts: b2's execution reached the first waypoint.
    assert next(ph for ph in picks[1].phases if ph.phase == "approach").bound_s == pytest.approx(1.0)
    inflation = next(ph for ph in picks[0].phases if ph.phase == "inflation")
    assert inflation.bound_s == inflation.board_s == 2.0  # the board's own time is its bound
    assert picks[0].bound_s == pytest.approx(3.0 + 2.0 + 0.7)
    summary = chained_summary(picks)
    assert summary.n == 1 and summary.bound_median_s == pytest.approx(1.0 + 2.0 + 0.7)
    assert summary.ratio_median == pytest.approx(picks[1].wall_s / picks[1].bound_s)
    rows = {ln.split("|")[1].strip(): ln for ln in budget_table(picks).splitlines()[2:]}
    assert list(rows) == ["select", "approach", "inflation", "release"]
    assert rows["approach"].split("|")[2:5] == [" 3500 ", " 3200 ", " 200 "]
