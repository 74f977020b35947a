"""The guarded harvest state machine: order by construction, validated plans only."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import settings as hsettings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, invariant, rule

from schemas import Header, PlanResult
from services.orchestrator import sequence as seq
from services.integration.scripted import make_target
from services.orchestrator.chain import NOT_PERFORMED
from services.orchestrator.sequence import SEQUENCES, SequenceViolation, Step, TargetChain

from tests.support.fuzz import examples
from tests.support.sequence_driver import H, T, ChainMachine, command, finish_step, ok_plan, run_motion  # noqa: F401


@pytest.mark.parametrize("sequence", list(SEQUENCES))
def test_every_out_of_order_command_is_refused(sequence):
    """At every stage of an attempt, every command but the next one — and the next one with any
    receipt but the latest of this attempt — is refused, and nothing changes."""
    target = make_target("b1", [0.2, 0.0, 0.3])
    other_target = make_target("b2", [0.3, 0.0, 0.3])
    chain = TargetChain("run1", "b1", sequence)
    other = TargetChain("run1", "b2", sequence)  # a second attempt, advanced in step
    receipts: list = [None]
    other_receipts: list = [None]
    steps = SEQUENCES[sequence]
    for k, step in enumerate(steps):
        candidates = receipts + other_receipts
        for wrong_step in steps:
            for r in candidates:
                if wrong_step == step and r is receipts[-1]:
                    continue
                before = (chain.next_step, chain.approach_plan_id)
                with pytest.raises(SequenceViolation):
                    command(chain, wrong_step, r, target)
                assert (chain.next_step, chain.approach_plan_id) == before
        # A copy with the same fields is not the receipt the chain issued.
        if receipts[-1] is not None:
            r = receipts[-1]
            forged = seq.StepReceipt(r.run_id, r.target_id, r.step, r.score, r.approach_plan_id, r.plan_id, r.serial)
            with pytest.raises(SequenceViolation):
                command(chain, step, forged, target)
        issued = command(chain, step, receipts[-1], target)
        receipts.append(finish_step(chain, step, issued, k))
        other_issued = command(other, step, other_receipts[-1], other_target)
        other_receipts.append(finish_step(other, step, other_issued, k))
    assert chain.finished and chain.next_step is None
    for step in steps:  # nothing more once finished, not even a repeat
        with pytest.raises(SequenceViolation):
            command(chain, step, receipts[-1], target)


def test_a_receipt_of_another_approach_plan_is_refused():
    target = make_target("b1", [0.2, 0.0, 0.3])
    first = TargetChain("run1", "b1")
    first.begin(Step.SELECT, None)
    r = first.complete(Step.SELECT, 2)
    req = seq.approach_request(first, r, target, H, 0.045)
    run_motion(first, Step.APPROACH, req, "approach-A")
    r_first = first.complete(Step.APPROACH, 2, "approach-A")
    first.begin(Step.RECENTRE, r_first)
    r_first = first.complete(Step.RECENTRE, 2)
    # A retry of the same target plans a new approach; the first attempt's receipt is worthless there.
    retry = TargetChain("run1", "b1")
    retry.begin(Step.SELECT, None)
    r2 = retry.complete(Step.SELECT, 2)
    req2 = seq.approach_request(retry, r2, target, H, 0.045)
    run_motion(retry, Step.APPROACH, req2, "approach-B")
    r2 = retry.complete(Step.APPROACH, 2, "approach-B")
    retry.begin(Step.RECENTRE, r2)
    retry.complete(Step.RECENTRE, 2)
    with pytest.raises(SequenceViolation, match="plan"):
        seq.ingestion_request(retry, r_first, T, H, 0.045)


def test_only_an_optional_step_may_be_not_performed_and_the_chain_goes_on_after_it():
    """Re-centre without an in-palm camera is not performed: the chain lets ingestion follow from
    the approach; no other step may claim it, so nothing else is skipped that way."""
    target = make_target("b1", [0.2, 0.0, 0.3])
    chain = TargetChain("run1", "b1")
    chain.begin(Step.SELECT, None)
    with pytest.raises(ValueError, match="0, 1 or 2"):
        chain.complete(Step.SELECT, NOT_PERFORMED)
    r = chain.complete(Step.SELECT, 2)
    req = seq.approach_request(chain, r, target, H, 0.045)
    run_motion(chain, Step.APPROACH, req, "approach-A")
    r = chain.complete(Step.APPROACH, 2, "approach-A")
    chain.begin(Step.RECENTRE, r)
    r = chain.complete(Step.RECENTRE, NOT_PERFORMED)
    assert r is not None and r.score == NOT_PERFORMED and not chain.closed
    req = seq.ingestion_request(chain, r, T, H, 0.045)
    run_motion(chain, Step.INGESTION, req, "ingestion-A")
    with pytest.raises(ValueError, match="0, 1 or 2"):
        chain.complete(Step.INGESTION, NOT_PERFORMED, "ingestion-A")


def test_unsatisfactory_step_closes_the_attempt():
    target = make_target("b1", [0.2, 0.0, 0.3])
    chain = TargetChain("run1", "b1")
    chain.begin(Step.SELECT, None)
    r = chain.complete(Step.SELECT, 2)
    req = seq.approach_request(chain, r, target, H, 0.045)
    run_motion(chain, Step.APPROACH, req, "p1")
    assert chain.complete(Step.APPROACH, 0, "p1") is None
    assert chain.closed and chain.next_step is None
    with pytest.raises(SequenceViolation):
        seq.inflate_command(chain, r, H, 16.0, 2.5)


def test_partial_lets_the_next_step_run():
    chain = TargetChain("run1", "b1")
    chain.begin(Step.SELECT, None)
    r = chain.complete(Step.SELECT, 1)
    assert r is not None and r.score == 1
    seq.approach_request(chain, r, make_target("b1", [0.2, 0, 0.3]), H, 0.045)


def _approached():
    target = make_target("b1", [0.2, 0.0, 0.3])
    chain = TargetChain("run1", "b1")
    chain.begin(Step.SELECT, None)
    r = chain.complete(Step.SELECT, 2)
    req = seq.approach_request(chain, r, target, H, 0.045)
    return chain, req


@pytest.mark.parametrize("bad", [
    dict(ok=False, reason="unreachable: checkpoint 3 has no IK solution"),
    dict(waypoints=np.zeros((0, 6))),
    dict(waypoints=None),
    dict(kind="discard"),
    dict(target_id="b9"),
    dict(plan_id=""),
])
def test_no_motion_without_a_validated_plan(bad):
    chain, req = _approached()
    fields = dict(header=H, plan_id="p1", target_id=req.target_id, kind=req.kind, ok=True, waypoints=np.zeros((8, 6)))
    fields.update(bad)
    with pytest.raises(SequenceViolation):
        chain.accept_plan(Step.APPROACH, PlanResult(**fields))


def test_execute_needs_this_attempts_current_plan_once():
    chain, req = _approached()
    other, other_req = _approached()
    foreign = other.accept_plan(Step.APPROACH, ok_plan(other_req, "p-other"))
    with pytest.raises(SequenceViolation):
        seq.execute_request(chain, foreign, H)
    forged = seq.ValidatedPlan("b1", Step.APPROACH, "approach", "p1", 8, 0)
    with pytest.raises(SequenceViolation):
        seq.execute_request(chain, forged, H)
    plan = chain.accept_plan(Step.APPROACH, ok_plan(req, "p1"))
    assert seq.execute_request(chain, plan, H).plan_id == "p1"
    with pytest.raises(SequenceViolation, match="already"):
        seq.execute_request(chain, plan, H)
    home_req = seq.PlanRequest(header=H, target_id="home", kind="home")
    home = seq.validate_recovery_plan(home_req, ok_plan(home_req, "h1"))
    with pytest.raises(SequenceViolation):
        seq.execute_request(chain, home, H)
    assert seq.recovery_execute_request(home, H).plan_id == "h1"
    with pytest.raises(SequenceViolation):
        seq.recovery_execute_request(plan, H)


def test_subtasks_follow_spec_order():
    assert seq.subtasks_for("blackberry") == ("detection", "pose", "approach", "recentre_detection", "recentre",
                                              "ingestion", "grab", "detach", "dispose", "release")
    assert seq.subtasks_for("flower") == ("detection", "pose", "approach", "ingestion", "cut", "dispose", "release")


ChainMachine.TestCase.settings = hsettings(max_examples=examples(fast=30, full=60), stateful_step_count=40,
                                           deadline=None)
TestChainProperty = ChainMachine.TestCase
