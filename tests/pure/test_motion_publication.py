"""The joint-state publication rule (services.motion.publication): a state on every reading while
the arm moves, the stop published at once and never before the readings show the arm at rest."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.motion.drivers import DriverTiming
from services.motion.publication import (EXECUTING_CHECK_S, Look, RestRule, Watch, at_rest, moving_now, next_look_s,
                                         observe, travel_bound_rad)
from services.motion.protocol import quantise_deg

#: The driver's own rest rule (0.02 deg over one 0.05 s poll, the report's 0.01 deg step) and the
#: service's default idle rate (5 Hz).
T = DriverTiming()
RULE = RestRule(T.settle_rad, T.poll_interval_s, T.reading_resolution_rad)
SETTLE_RAD, SETTLE_S = RULE.settle_rad, RULE.settle_s
IDLE_S = 0.2
KW = dict(rule=RULE, idle_period_s=IDLE_S)
#: How long readings must stay on one step of the report, away from zero (s).
SAME_STEP_S = RULE.window_s(np.full(6, math.radians(0.5)), np.full(6, math.radians(0.5)))
#: A moment (s) added where a sum of decimal times would fall a rounding error short.
EPS_S = 1e-9


def q(deg: float) -> np.ndarray:
    """Every joint at ``deg`` as the arm reports it (truncated to 0.01 deg), in radians."""
    return np.full(6, math.radians(quantise_deg(deg)))


def run(looks: list[Look], watch: Watch | None = None) -> tuple[Watch, list[str]]:
    watch = watch or Watch()
    reasons = []
    for look in looks:
        watch, reason = observe(watch, look, **KW)
        reasons.append(reason)
    return watch, reasons


def test_the_rule_is_the_drivers_rest_speed_read_at_the_reports_step():
    assert RULE.speed_rad_s == pytest.approx(math.radians(0.4))  # 0.02 deg over 0.05 s
    step = RULE.resolution_rad
    # Two identical readings away from zero bound the motion to one 0.01 deg step; one step apart, two.
    assert travel_bound_rad(q(10), q(10), step) == pytest.approx(step)
    assert travel_bound_rad(q(10), q(10.01), step) == pytest.approx(2 * step)
    assert travel_bound_rad(-q(10), -q(10.01), step) == pytest.approx(2 * step)
    # Truncation toward zero: a reading of 0 stands for (-0.01, 0.01) deg, a step twice as wide.
    assert travel_bound_rad(q(0), q(0), step) == pytest.approx(2 * step)
    assert travel_bound_rad(q(0), q(0.01), step) == pytest.approx(3 * step)
    # So 25 ms on one step show a joint slower than 0.4 deg/s, 50 ms one step apart or at zero.
    assert SAME_STEP_S == pytest.approx(0.025)
    assert RULE.window_s(q(10), q(10.01)) == pytest.approx(0.05)
    assert RULE.window_s(np.array([0.0, 1, 1, 1, 1, 1]), np.array([0.0, 1, 1, 1, 1, 1])) == pytest.approx(0.05)


def test_at_rest_needs_two_readings_a_settle_time_apart():
    w = Watch()
    verdict, w = at_rest(w, q(10), 0.0, RULE)
    assert verdict is None  # one reading says nothing
    verdict, w2 = at_rest(w, q(10.01), SETTLE_S / 2, RULE)
    assert verdict is None and np.array_equal(w2.rest_q, q(10))  # too soon; the window stays open where it began
    verdict, _ = at_rest(w2, q(10.01), SETTLE_S, RULE)
    assert verdict is True  # one step apart (the motion bound 0.02 deg) for one settle time
    verdict, w3 = at_rest(w, q(10.5), SETTLE_S, RULE)
    assert verdict is False and np.array_equal(w3.rest_q, q(10.5)) and w3.rest_s == SETTLE_S  # reopened


def test_readings_on_one_step_show_rest_sooner_and_a_crossed_step_restarts_them():
    w = Watch()
    _, w = at_rest(w, q(10), 0.0, RULE)
    verdict, w = at_rest(w, q(10), SAME_STEP_S * 0.9, RULE)
    assert verdict is None
    verdict, _ = at_rest(w, q(10), SAME_STEP_S, RULE)
    assert verdict is True  # 25 ms on one step: slower than 0.4 deg/s
    # A joint that crossed a step (0.01 deg) in between is not known to be that slow yet.
    _, w = at_rest(Watch(), q(10), 0.0, RULE)
    verdict, w = at_rest(w, q(10.01), 0.01, RULE)
    assert verdict is None and w.same_s == 0.01
    verdict, w = at_rest(w, q(10.01), SAME_STEP_S, RULE)
    assert verdict is None  # only 15 ms on the new step, 25 ms within the two-reading rule's 0.02 deg
    verdict, _ = at_rest(w, q(10.01), 0.01 + SAME_STEP_S, RULE)
    assert verdict is True


def test_a_window_is_timed_from_its_first_answer_to_its_last_request():
    """A reading's moment lies somewhere between its request and its answer: the window counts
    only the time that surely passed between the two readings."""
    read_s = 0.004
    _, w = at_rest(Watch(), q(3), read_s, RULE, begun_s=0.0)
    # Requested 25 ms after the first was asked, but only 21 ms after its answer: too soon.
    verdict, w = at_rest(w, q(3), SAME_STEP_S + read_s, RULE, begun_s=SAME_STEP_S)
    assert verdict is None
    verdict, _ = at_rest(w, q(3), SAME_STEP_S + 2 * read_s, RULE, begun_s=SAME_STEP_S + read_s + EPS_S)
    assert verdict is True


def test_every_reading_goes_out_while_a_plan_executes():
    looks = [Look(q(0), True, 0.0, False, False)]
    looks += [Look(q(k), True, 0.05 * k, True, False) for k in range(1, 6)]
    looks.append(Look(q(5), False, 0.26, True, False))  # no new reading: nothing to send
    watch, reasons = run(looks)
    assert reasons == ["first", "started", "reading", "reading", "reading", "reading", ""]
    assert watch.moving


def test_an_estop_goes_out_at_once_and_the_stop_only_once_the_arm_is_seen_at_rest():
    watch, _ = run([Look(q(0.5), True, 0.0, False, False), Look(q(1), True, 0.05, True, False)])
    # The e-stop latches while the plan still runs; the arm halted at 2.3 deg: the first fresh
    # read goes out at once, still moving (it differs from the last reading under way).
    watch, reason = observe(watch, Look(q(2.3), True, 0.07, True, True), **KW)
    assert reason == "estop" and watch.moving
    # The next look is due when the run of readings on that step is one step's time long, not before.
    assert next_look_s(watch, True, True, 0.07, **KW) == pytest.approx(SAME_STEP_S)
    assert next_look_s(watch, True, True, 0.07 + SAME_STEP_S - 0.002, **KW) == pytest.approx(0.002)
    # A read too soon to judge (another reader's, say): moving; it goes out only at the executor's
    # pace (one a poll).
    watch, reason = observe(watch, Look(q(2.3), True, 0.08, True, True), **KW)
    assert reason == "" and watch.moving
    # One step's time at the rest speed after the halt, the same reading: stopped, at once, though
    # the executor has not wound down yet (under the e-stop it commands nothing more).
    watch, reason = observe(watch, Look(q(2.3), True, 0.07 + SAME_STEP_S + EPS_S, True, True), **KW)
    assert reason == "stopped" and not watch.moving
    assert not moving_now(watch, executing=True, estopped=True)
    assert next_look_s(watch, False, True, 0.2, **KW) == IDLE_S
    # Without the e-stop an executing plan always counts as moving.
    assert moving_now(watch, executing=True, estopped=False)


def test_a_creeping_arm_is_not_called_stopped():
    """An arm still moving after its plan, faster than the rest speed (0.4 deg/s) yet slow enough
    that its reading often stays on one step between reads, stays moving however often it is
    read; the publisher reads it whenever a rest window is due, and its states go out at the
    executor's pace, one a settle time, not at the read rate."""
    for creep_deg_s in (0.45, 0.5, 1.0, 5.0):
        watch, _ = run([Look(q(10), True, 0.0, True, False)])
        t, waits, sent = 0.0, [], []
        while t < 3.0:
            wait = next_look_s(watch, False, False, t, **KW)
            waits.append(wait)
            t += wait + EPS_S  # a look takes time; the sum must pass the due moment
            watch, reason = observe(watch, Look(q(10 + creep_deg_s * t), True, t, False, False), **KW)
            assert watch.moving and reason in ("reading", ""), (creep_deg_s, t)
            if reason:
                sent.append(t)
        assert max(waits) <= SETTLE_S + EPS_S
        assert np.min(np.diff(sent)) >= SETTLE_S, creep_deg_s
    assert next_look_s(watch, True, False, t, **KW) == EXECUTING_CHECK_S


def test_an_arm_slower_than_the_rest_speed_is_called_stopped():
    """The other side of the rule: a joint drifting at 0.3 deg/s (below the 0.4 deg/s rest speed)
    counts as at rest once the readings show it."""
    watch, _ = run([Look(q(10), True, 0.0, True, False)])
    t = 0.0
    while watch.moving and t < 1.0:
        t += next_look_s(watch, False, False, t, **KW) + EPS_S
        watch, _ = observe(watch, Look(q(10 + 0.3 * t), True, t, False, False), **KW)
    assert not watch.moving and t < 2 * SETTLE_S, t


def test_at_rest_states_go_out_at_the_idle_rate_and_a_clear_at_once():
    watch, reasons = run([Look(q(0), True, 0.0, False, True), Look(q(0), True, 0.1, False, True),
                          Look(q(0), True, IDLE_S, False, True), Look(q(0), True, IDLE_S + 0.01, False, False)])
    assert reasons == ["first", "", "period", "estop"] and not watch.moving and not watch.estopped


def test_an_arm_moved_without_a_plan_counts_as_moving_until_it_rests():
    watch, reasons = run([Look(q(0), True, 0.0, False, False), Look(q(0), True, 0.1, False, False),
                          Look(q(3), True, 0.15, False, False),
                          Look(q(3), True, 0.15 + SAME_STEP_S + EPS_S, False, False)])
    assert reasons == ["first", "", "started", "stopped"]


def test_nothing_goes_out_without_a_reading():
    watch, reason = observe(Watch(), Look(None, False, 0.0, False, True), **KW)
    assert reason == "" and watch.published_s is None
