"""The harvest sequence's state machine: one :class:`TargetChain` per target attempt.

This module owns the order of the steps and the proofs that let the next one start. Pure: no bus,
no clock, no I/O. A step completes with a task-based score (2 Complete, 1 Partial, 0
Unsatisfactory, or -1 not performed for a step the cell may lack the means for); 1 or 2 (or -1)
yields a :class:`StepReceipt`, a 0 closes the chain. The chain authorises
a step only with the receipt of the step before it, issued by this very chain for this target and
approach plan and not used before, and turns a :class:`~schemas.PlanResult` into a
:class:`ValidatedPlan` only when it is ``ok``, has waypoints and answers the plan request this
step registered. The command builders that use it are in :mod:`.sequence`.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from enum import Enum

import numpy as np

from schemas import PlanRequest, PlanResult


class Step(str, Enum):
    """A step of a harvest sequence (what the orchestrator does, not how it is scored)."""

    SELECT = "select"
    APPROACH = "approach"
    RECENTRE = "recentre"
    INGESTION = "ingestion"
    INFLATION = "inflation"
    CUT = "cut"
    DETACH = "detach"
    DISCARD = "discard"
    RELEASE = "release"


#: Step order per sequence kind. Blackberry follows SPEC §4; a flower is reached the same way
#: (approach to the pre-grasp point, straight ingestion onto the head) and then cut by an
#: end-effector action named in its crop profile instead of being inflated on and pulled.
SEQUENCES: dict[str, tuple[Step, ...]] = {
    "blackberry": (Step.SELECT, Step.APPROACH, Step.RECENTRE, Step.INGESTION, Step.INFLATION,
                   Step.DETACH, Step.DISCARD, Step.RELEASE),
    "flower": (Step.SELECT, Step.APPROACH, Step.INGESTION, Step.CUT, Step.DISCARD, Step.RELEASE),
}

#: The task-based sub-tasks (SPEC §6) each step is scored on, in pipeline order.
STEP_SUBTASKS: dict[Step, tuple[str, ...]] = {
    Step.SELECT: ("detection", "pose"),
    Step.APPROACH: ("approach",),
    Step.RECENTRE: ("recentre_detection", "recentre"),
    Step.INGESTION: ("ingestion",),
    Step.INFLATION: ("grab",),
    Step.CUT: ("cut",),
    Step.DETACH: ("detach",),
    Step.DISCARD: ("dispose",),
    Step.RELEASE: ("release",),
}

#: The plan kind each motion step asks the motion service for.
STEP_PLAN_KIND: dict[Step, str] = {
    Step.APPROACH: "approach",
    Step.RECENTRE: "recentre",
    Step.INGESTION: "ingestion",
    Step.DETACH: "detach",
    Step.CUT: "detach",
    Step.DISCARD: "discard",
}


#: Steps that succeed only by executing a validated plan (re-centre and cut may need no motion).
MOTION_STEPS = frozenset({Step.APPROACH, Step.INGESTION, Step.DETACH, Step.DISCARD})


#: A step scored this was not performed: the cell lacks the means (re-centre with no in-palm
#: camera). It neither passes nor fails its sub-tasks; the next step goes on from where the step
#: before it left the tool. The scores use the same value for the sub-tasks it leaves unscored.
NOT_PERFORMED = -1

#: Steps a cell may not perform at all; every other step must be performed to go on.
OPTIONAL_STEPS = frozenset({Step.RECENTRE})

#: Steps whose failure a new attempt on the same target may mend (SPEC: ingestion, grab, detach):
#: the item is still there to be tried again. A failed approach or discard is not retried.
RETRYABLE_STEPS = frozenset({Step.INGESTION, Step.INFLATION, Step.DETACH})


def retry_refusal(failed_step: Step | None, attempts_made: int, elapsed_s: float, max_retries: int,
                  budget_s: float) -> str:
    """Why no further attempt on a target may start ("" when one may): only after a failed
    :data:`RETRYABLE_STEPS` step, at most ``max_retries`` more than the first attempt, and not
    later than ``budget_s`` (s) after the first attempt began (``elapsed_s``, s). A retry is a new
    :class:`TargetChain`: it needs its own approach before any grab."""
    if failed_step not in RETRYABLE_STEPS:
        what = failed_step.value if failed_step is not None else "nothing"
        return f"{what} failed: not retried"
    if attempts_made > max_retries:
        return f"{attempts_made} attempt(s) made: no retry left (at most {max_retries})"
    if elapsed_s >= budget_s:
        return f"{elapsed_s:.1f} s spent on this target: past the retry budget ({budget_s:.1f} s)"
    return ""


def subtasks_for(sequence: str) -> tuple[str, ...]:
    """The scored sub-tasks of a sequence kind, in order."""
    return tuple(s for step in SEQUENCES[sequence] for s in STEP_SUBTASKS[step])


class SequenceViolation(Exception):
    """A command was asked for out of order, for another target or plan, or without a validated
    plan. Nothing was sent."""


@dataclass(frozen=True, eq=False)
class StepReceipt:
    """Proof that ``step`` of ``target_id`` finished Complete (2) or Partial (1).

    ``approach_plan_id`` is the executed approach plan this attempt continues ("" before the
    approach); ``plan_id`` the plan the step itself executed ("" for non-motion steps). Only a
    :class:`TargetChain` makes receipts that it will accept; compared by identity, so a copy with
    the same fields is refused."""

    run_id: str
    target_id: str
    step: Step
    score: int
    approach_plan_id: str
    plan_id: str
    serial: int


@dataclass(frozen=True, eq=False)
class ValidatedPlan:
    """A plan result that the chain checked: ok, non-empty waypoints, for this target, of the kind
    and step it authorised. The only thing :func:`execute_request` accepts."""

    target_id: str
    step: Step
    kind: str
    plan_id: str
    waypoints: int
    serial: int
    #: An approach's deviation from the requested tool axis (rad) and the grasp pose it ends
    #: aligned to (4x4, m; None when the motion service did not say: the requested one).
    deviation_rad: float = 0.0
    T_base_grasp: np.ndarray | None = None


_serials = itertools.count(1)


def next_serial() -> int:
    """A number no receipt or validated plan of this process has had (identity, not order)."""
    return next(_serials)


@dataclass
class TargetChain:
    """The state of one target attempt; see the module docstring for the rules it enforces."""

    run_id: str
    target_id: str
    sequence: str = "blackberry"
    steps: tuple[Step, ...] = field(init=False)
    approach_plan_id: str = field(default="", init=False)
    closed: str = field(default="", init=False)  # why no further step may run ("" while open)
    _next: int = field(default=0, init=False)
    _in_progress: Step | None = field(default=None, init=False)
    _last_receipt: StepReceipt | None = field(default=None, init=False)
    _pending_plan: tuple[Step, PlanRequest] | None = field(default=None, init=False)
    _validated: ValidatedPlan | None = field(default=None, init=False)
    _executed: set[int] = field(default_factory=set, init=False)
    _step_executed: str = field(default="", init=False)

    def __post_init__(self) -> None:
        if self.sequence not in SEQUENCES:
            raise ValueError(f"unknown sequence {self.sequence!r} (known: {', '.join(SEQUENCES)})")
        self.steps = SEQUENCES[self.sequence]

    # -- state -----------------------------------------------------------------------------
    @property
    def next_step(self) -> Step | None:
        """The step that may start now, or None when the chain is finished or closed."""
        if self.closed or self._next >= len(self.steps):
            return None
        return self.steps[self._next]

    @property
    def finished(self) -> bool:
        """True when every step of the sequence completed with a score of 1 or 2."""
        return not self.closed and self._next >= len(self.steps)

    def predecessor(self, step: Step) -> Step | None:
        i = self.steps.index(step)
        return self.steps[i - 1] if i > 0 else None

    def close(self, reason: str) -> None:
        """End the attempt: no further step may be authorised."""
        if not self.closed:
            self.closed = reason or "closed"
        self._in_progress = None
        self._pending_plan = None
        self._validated = None
        self._step_executed = ""

    # -- permission ------------------------------------------------------------------------
    def begin(self, step: Step, receipt: StepReceipt | None) -> None:
        """Authorise ``step`` to start, given the receipt of the step before it (None only for
        the first step). Raises :class:`SequenceViolation` and changes nothing when refused."""
        if self.closed:
            raise SequenceViolation(f"{step.value} refused: attempt on {self.target_id} is closed ({self.closed})")
        if step not in self.steps:
            raise SequenceViolation(f"{step.value} is not a step of the {self.sequence} sequence")
        if self._in_progress is not None:
            raise SequenceViolation(f"{step.value} refused: {self._in_progress.value} is still in progress")
        if step != self.next_step:
            want = self.next_step.value if self.next_step else "nothing"
            raise SequenceViolation(f"{step.value} refused: the next step of {self.target_id} is {want}")
        before = self.predecessor(step)
        if before is None:
            if receipt is not None:
                raise SequenceViolation(f"{step.value} is the first step and takes no receipt")
        else:
            self._check_receipt(step, before, receipt)
        self._in_progress = step

    def _check_receipt(self, step: Step, before: Step, receipt: StepReceipt | None) -> None:
        if receipt is None:
            raise SequenceViolation(f"{step.value} refused: needs the receipt of {before.value}")
        if receipt.target_id != self.target_id or receipt.run_id != self.run_id:
            raise SequenceViolation(
                f"{step.value} refused: receipt is for target {receipt.target_id}, not {self.target_id}")
        if receipt.approach_plan_id != self.approach_plan_id:
            raise SequenceViolation(
                f"{step.value} refused: receipt continues plan {receipt.approach_plan_id or '-'}, "
                f"not {self.approach_plan_id or '-'}")
        if receipt.step != before:
            raise SequenceViolation(
                f"{step.value} refused: needs {before.value} Complete or Partial, got a {receipt.step.value} receipt")
        if receipt is not self._last_receipt:
            raise SequenceViolation(f"{step.value} refused: receipt was not issued by this attempt or is stale")
        if receipt.score not in (1, 2) and not (receipt.score == NOT_PERFORMED and before in OPTIONAL_STEPS):
            raise SequenceViolation(f"{step.value} refused: {before.value} scored {receipt.score}")

    def _require_in_progress(self, step: Step) -> None:
        if self.closed:
            raise SequenceViolation(f"{step.value} refused: attempt is closed ({self.closed})")
        if self._in_progress != step:
            raise SequenceViolation(f"{step.value} is not in progress (begin it with its predecessor's receipt)")

    def complete(self, step: Step, score: int, plan_id: str = "") -> StepReceipt | None:
        """Record the outcome of the step in progress. A score of 1 or 2 returns the receipt the
        next step needs; 0 closes the attempt and returns None; ``NOT_PERFORMED`` (an optional
        step only) returns a receipt that lets the next step go on. A motion step (approach,
        ingestion, detach, discard) succeeds only with ``plan_id`` = the plan it executed; the
        approach's is the plan every later step continues."""
        self._require_in_progress(step)
        if score not in (0, 1, 2) and not (score == NOT_PERFORMED and step in OPTIONAL_STEPS):
            allowed = "0, 1 or 2" + (f" or {NOT_PERFORMED} (not performed)" if step in OPTIONAL_STEPS else "")
            raise ValueError(f"{step.value}: score must be {allowed}, got {score!r}")
        if score and step in MOTION_STEPS and (not self._step_executed or plan_id != self._step_executed):
            raise SequenceViolation(
                f"{step.value} can only succeed with the plan it executed ({self._step_executed or 'none executed'})")
        self._in_progress = None
        self._pending_plan = None
        self._validated = None
        self._step_executed = ""
        if score == 0:
            self.close(f"{step.value} unsatisfactory")
            return None
        if step == Step.APPROACH:
            self.approach_plan_id = plan_id
        self._next += 1
        receipt = StepReceipt(self.run_id, self.target_id, step, score, self.approach_plan_id, plan_id,
                              next_serial())
        self._last_receipt = receipt
        return receipt

    # -- plans -----------------------------------------------------------------------------
    def request_plan(self, step: Step, request: PlanRequest) -> PlanRequest:
        """Register the plan request of the motion step in progress; returns it unchanged."""
        self._require_in_progress(step)
        kind = STEP_PLAN_KIND.get(step)
        if kind is None or request.kind != kind:
            raise SequenceViolation(f"{step.value} does not plan a {request.kind} motion")
        if request.target_id != self.target_id:
            raise SequenceViolation(f"plan request is for {request.target_id}, not {self.target_id}")
        if step != Step.APPROACH and request.approach_plan_id != self.approach_plan_id:
            raise SequenceViolation("plan request does not continue this attempt's approach plan")
        self._pending_plan = (step, request)
        self._validated = None
        return request

    def accept_plan(self, step: Step, result: PlanResult) -> ValidatedPlan:
        """Validate a plan result against the request this step registered. Raises
        :class:`SequenceViolation` with the reason when the plan may not be executed."""
        self._require_in_progress(step)
        if self._pending_plan is None or self._pending_plan[0] != step:
            raise SequenceViolation(f"{step.value}: no plan was requested")
        request = self._pending_plan[1]
        if not result.ok:
            raise SequenceViolation(f"plan refused: {result.reason or 'no reason given'}")
        if result.kind != request.kind:
            raise SequenceViolation(f"plan is a {result.kind} plan, {request.kind} was asked for")
        if result.target_id != request.target_id:
            raise SequenceViolation(f"plan is for {result.target_id}, not {request.target_id}")
        if not result.plan_id:
            raise SequenceViolation("plan has no id")
        if result.waypoints is None or result.waypoints.ndim != 2 or result.waypoints.shape[0] == 0:
            raise SequenceViolation("plan has no waypoints")
        plan = ValidatedPlan(self.target_id, step, result.kind, result.plan_id, int(result.waypoints.shape[0]),
                             next_serial(), float(result.approach_deviation_rad), result.T_base_grasp)
        self._validated = plan
        return plan

    def authorise_execute(self, plan: ValidatedPlan) -> None:
        self._require_in_progress(plan.step)
        if plan is not self._validated:
            raise SequenceViolation("execute refused: plan was not validated by this attempt for this step")
        if plan.serial in self._executed:
            raise SequenceViolation("execute refused: plan already executed")
        self._executed.add(plan.serial)
        self._step_executed = plan.plan_id
