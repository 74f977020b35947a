"""How one step of an attempt runs: timed, scored, recorded, and its receipt taken from the chain.

This module owns the machinery every step table (:mod:`.tables`) is built on. A
:class:`NamedStep` pairs a :class:`~services.orchestrator.sequence.Step` with the function that
does it; :func:`run_table` runs a table in order, and for each step alone sets the current step,
starts its clock, records its score and outcome (with the plans and executions it traced) and asks
the chain for the receipt the next step needs; a step that scores 0 ends the attempt with the
step's name in the reason. The two helpers a step function is written with are
:func:`planned_step` (build the guarded plan request, plan, execute) and :func:`gripper_step`
(send a gripper command and score what the board reports). Steps share an :class:`AttemptContext`.

A step may leave its check running (:class:`PendingCheck`, the optimistic pipeline): the chain
lets the next step start on the step's own score, and the check's verdict is read as soon as that
next step's function returns, before anything after it. Only then is the step recorded, so its
single record carries the verdict; a verdict that refutes it fails the attempt at that step (the
next step is recorded as it ran, its sub-task left unscored). Whatever ends the attempt, the
check is stopped and joined and the step still recorded.
"""

from __future__ import annotations

import concurrent.futures
import threading
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from schemas import GripperCommand, GripperResult, Header, PlanRequest, TargetPose, TargetSet
from services.common.bus import QueryFailed
from services.orchestrator.calls import ABORT_POLL_S, PLANNING_FAILED, GuardedCalls, check
from services.orchestrator.models import Attempt, Run, RunAborted, RunCancelled
from services.orchestrator.recorder import OUTCOME_OF_SCORE, Recorder
from services.orchestrator.sequence import STEP_SUBTASKS, Step, StepReceipt, TargetChain
from services.orchestrator.settings import OrchestratorSettings


#: How the reasons of motion steps whose query got no usable answer begin (see calls.GuardedCalls).
UNANSWERED_PREFIXES = (PLANNING_FAILED, "execute failed")


@dataclass
class StepKit:
    """What a step function may use: the guarded calls, the recorder, the settings."""

    calls: GuardedCalls
    recorder: Recorder
    settings: OrchestratorSettings

    def header(self) -> Header:
        return self.calls.header()


@dataclass
class AttemptContext:
    """One attempt's shared state: the run, the chain, the attempt record, the target and the
    frame it came from, the item length (m), the grasp pose the next motion goes to (4x4, base
    frame, m; re-centre may move it), the receipt of the step before, and when SELECT began (ns).
    ``approached`` is the grasp pose the executed approach ended aligned to (4x4, m; tilted from
    the target's by ``deviation_rad`` rad when the aligned approach did not plan), None before."""

    run: Run
    chain: TargetChain
    att: Attempt
    target: TargetPose
    frame: TargetSet
    item_length_m: float
    started_ns: int
    goal: np.ndarray = field(init=False)
    receipt: StepReceipt | None = None
    approached: np.ndarray | None = None
    deviation_rad: float = 0.0
    #: The step that scored 0 and ended the attempt (None while none has).
    failed_step: Step | None = None
    #: Why a peer gave no answer to this attempt's command ("" when every query was answered): a
    #: failure of the cell, not of the item, which a retry would not mend.
    unanswered: str = ""

    def __post_init__(self) -> None:
        self.goal = np.array(self.target.T_base_approach, dtype=float) if self.target.T_base_approach is not None \
            else np.eye(4)


#: What a check left running returns: the step's final score (2, 1, 0), why, and data for its record.
Verdict = tuple[int, str, dict]

#: Checks running at once in this process (one per active run; several orchestrators in a test).
CHECK_WORKERS = 8
#: The threads checks run in, started once and kept: starting a thread waits until the new thread
#: has run, which on a loaded machine held the step that leaves its check running for milliseconds.
#: A worker carries its check's name (``orch-check-<name>``) only while the check runs.
_CHECK_POOL = concurrent.futures.ThreadPoolExecutor(max_workers=CHECK_WORKERS, thread_name_prefix="orch-idle")


class PendingCheck:
    """A step's check running in a worker thread (kept between checks) while the next step runs.

    ``body(stop, trace)`` computes the :data:`Verdict`; it must return soon after ``stop`` is set
    or the run is aborted (its queries go through :class:`GuardedCalls`, which abandon on an
    abort), and it adds its queries' time to ``trace`` (not the run's: the next step's queries
    run meanwhile). ``waited_s``: how long (s) the attempt waited for the verdict. ``note_key``:
    the key of the record's data that says what the check found (or why it has no verdict)."""

    def __init__(self, run: Run, name: str, body: Callable[[threading.Event, dict], Verdict], *,
                 note_key: str = "check"):
        self._run, self._body, self.note_key = run, body, note_key
        self._stop = threading.Event()
        self.trace: dict = {}
        self._result: Verdict | None = None
        self._error: BaseException | None = None
        self.started = time.perf_counter()
        self.took_s = 0.0
        self.waited_s = 0.0
        self._name = f"orch-check-{name}"
        self._future = _CHECK_POOL.submit(self._work)

    def _work(self) -> None:
        me = threading.current_thread()
        idle_name, me.name = me.name, self._name
        try:
            self._result = self._body(self._stop, self.trace)
        except BaseException as exc:  # noqa: BLE001 - re-raised in the attempt's thread by verdict()
            self._error = exc
        finally:
            self.took_s = time.perf_counter() - self.started
            me.name = idle_name

    def _join(self, timeout_s: float | None) -> bool:
        """Wait up to ``timeout_s`` (s; None: until it ends) for the check; True once it ended."""
        done, _ = concurrent.futures.wait([self._future], timeout=timeout_s)
        return bool(done)

    def verdict(self) -> Verdict:
        """Wait for the check and return its verdict; re-raises what ended it (an abort, a cancel,
        a bug); an abort or a cancel meanwhile ends the wait."""
        t0 = time.perf_counter()
        while not self._join(ABORT_POLL_S):
            check(self._run)
        self.waited_s = time.perf_counter() - t0
        if self._error is not None:
            raise self._error
        assert self._result is not None
        return self._result

    def stop(self) -> Verdict | None:
        """End the check now and wait for it to end (its query in flight ends within its timeout,
        at once when the run is aborted); the verdict if it came before, else None."""
        self._stop.set()
        self._join(None)
        return self._result


@dataclass
class StepOutcome:
    """What a step function concluded: its score (2, 1, 0), why, data kept with the record, the
    plan it executed ("" for none), and ``end`` = (outcome, reason) when the attempt stops here
    without completing the step (the chain is closed instead: an approach that could not be planned).
    ``pending``: the step's check, still running (see the module docstring)."""

    score: int
    why: str = ""
    data: dict = field(default_factory=dict)
    plan_id: str = ""
    end: tuple[str, str] | None = None
    pending: PendingCheck | None = None


StepFunction = Callable[[StepKit, AttemptContext], StepOutcome]


@dataclass(frozen=True)
class NamedStep:
    """One row of a step table. ``on_fail``: the attempt's outcome when the step scores 0
    ("skipped": nothing was tried on the item; "failed"). ``scores_itself``: the function records
    its own sub-task scores (steps scored on more than one); otherwise the step's sub-task is."""

    step: Step
    run: StepFunction
    on_fail: str = "failed"
    scores_itself: bool = False

    @property
    def label(self) -> str:
        """The name a failure reason starts with: the step's last scored sub-task."""
        return STEP_SUBTASKS[self.step][-1]


@dataclass
class _Deferred:
    """A step whose check still runs: its outcome, its clock and its trace as the step ended."""

    named: NamedStep
    out: StepOutcome
    started_ns: int
    duration_s: float
    data: dict


def _settle(kit: StepKit, ctx: AttemptContext, d: _Deferred, verdict: Verdict | None,
            unread: str = "") -> tuple[int, str]:
    """Record the deferred step (its sub-task score unless it scores itself, and its one step
    record) with its check's verdict, or, ``verdict`` None, with the step's own score and why the
    verdict was not read (``unread``); returns the score and why recorded."""
    pending = d.out.pending
    score, why, data = verdict if verdict is not None else (d.out.score, d.out.why, {pending.note_key: unread})
    data = {**d.data, **data, "check_ms": 1000 * pending.took_s, "check_waited_ms": 1000 * pending.waited_s,
            # Its queries ran beside the next step's: kept apart from the step's own query_s.
            "check_query_s": pending.trace.get("query_s", 0.0)}
    if not d.named.scores_itself:
        kit.recorder.score(ctx.run, ctx.att, STEP_SUBTASKS[d.named.step][0], score, why)
    kit.recorder.event(ctx.run, ctx.att.target_id, d.named.step.value, OUTCOME_OF_SCORE[score], score, why, data,
                       d.started_ns, d.duration_s)
    return score, why


def _unread(ctx: AttemptContext) -> str:
    """Why a deferred check's verdict was not read: the attempt ended before."""
    return "not read: " + (ctx.run.abort_reason or ("cancelled" if ctx.run.cancel else "the attempt ended first"))


def _refuted(ctx: AttemptContext, d: _Deferred, why: str) -> tuple[str, str]:
    """End the attempt at the deferred step its check refuted (a failure of that step, so the
    run loop's retry rules see it as one)."""
    ctx.chain.close(f"{d.named.step.value} unsatisfactory")
    ctx.failed_step = d.named.step
    return "failed", f"{d.named.label}: {why}"


def run_table(kit: StepKit, ctx: AttemptContext, table: tuple[NamedStep, ...]) -> tuple[str, str]:
    """Run every step of ``table`` in order; returns the attempt's (outcome, reason)."""
    rec = kit.recorder
    deferred: _Deferred | None = None
    try:
        for named in table:
            if named.step is Step.SELECT:
                started = ctx.started_ns  # selection began when the run loop asked for targets
            else:
                rec.set_step(ctx.run, named.step.value)
                started = time.time_ns()
            out = named.run(kit, ctx)
            if deferred is not None:  # the step before left its check running: its verdict, now
                try:
                    verdict = deferred.out.pending.verdict()
                except (RunAborted, RunCancelled):
                    # Ended while waiting: both steps ran, so both are recorded, then the end.
                    _settle(kit, ctx, deferred, deferred.out.pending.stop(), _unread(ctx))
                    deferred = None
                    rec.step_done(ctx.run, ctx.att, named.step, out.score, started, out.why, out.data)
                    raise
                before, deferred = deferred, None
                score, why = _settle(kit, ctx, before, verdict)
                if score == 0:
                    # This step ran on a step its check then refuted: recorded as it ran, not scored.
                    if out.pending is not None:
                        out.pending.stop()
                    note = f"not scored: the {before.named.step.value} before it failed its check"
                    rec.step_done(ctx.run, ctx.att, named.step, out.score, started,
                                  f"{out.why}; {note}" if out.why else note, out.data)
                    return _refuted(ctx, before, why)
            if out.pending is not None and out.end is None and out.score:
                # The next step starts on this step's own score; its record waits for the verdict.
                ctx.receipt = ctx.chain.complete(named.step, out.score, out.plan_id)
                data = {**out.data, **ctx.run.trace}
                ctx.run.trace = {}
                deferred = _Deferred(named, out, started, (time.time_ns() - started) / 1e9, data)
                continue
            if out.pending is not None:  # the step failed anyway: its check has nothing to add
                out.pending.stop()
            if not named.scores_itself:
                rec.score(ctx.run, ctx.att, STEP_SUBTASKS[named.step][0], out.score, out.why)
            rec.step_done(ctx.run, ctx.att, named.step, out.score, started, out.why, out.data)
            if out.end is not None:
                ctx.chain.close(out.why)
                return out.end
            receipt = ctx.chain.complete(named.step, out.score, out.plan_id)
            if receipt is None:
                ctx.failed_step = named.step
                return ("skipped", out.why) if named.on_fail == "skipped" else ("failed", f"{named.label}: {out.why}")
            ctx.receipt = receipt
        if deferred is not None:  # the last step's check: nothing ran beside it
            verdict = deferred.out.pending.verdict()
            before, deferred = deferred, None
            score, why = _settle(kit, ctx, before, verdict)
            if score == 0:
                return _refuted(ctx, before, why)
        return "picked", ""
    finally:
        if deferred is not None:  # the attempt ended (abort, cancel, bug) before the verdict was read
            _settle(kit, ctx, deferred, deferred.out.pending.stop(), _unread(ctx))


def planned_step(kit: StepKit, ctx: AttemptContext, step: Step, make_request: Callable[[], PlanRequest]) -> StepOutcome:
    """One planned motion step: build its guarded request (which checks the receipt), plan,
    execute; the plan executed is the step's and is kept with its record."""
    score, why = kit.calls.plan_and_execute(ctx.run, ctx.chain, ctx.att.plans, step, make_request())
    if not score and why.startswith(UNANSWERED_PREFIXES):
        ctx.unanswered = why
    plan_id = ctx.att.plans.get(step.value, "")
    return StepOutcome(score, why, {"plan_id": plan_id}, plan_id)


def gripper_data(result: GripperResult) -> dict:
    """What a gripper reply leaves in the step's record."""
    return {"pressure_kpa": result.pressure_kpa, "fault": result.fault, "duration_s": result.duration_s}


def gripper_step(kit: StepKit, ctx: AttemptContext, cmd: GripperCommand, timeout_s: float,
                 score: Callable[[GripperResult], tuple[int, str]], *, releases: bool = False) -> StepOutcome:
    """One gripper step: send ``cmd`` and wait ``timeout_s`` (s) for the board; ``score`` turns
    its reply into the step's score. A command that may pressurise marks the gripper engaged from
    the moment it may reach the board, so any end releases it; a confirmed release clears that."""
    if not releases:
        ctx.run.gripper_engaged = True
    try:
        result = kit.calls.gripper(ctx.run, cmd, timeout_s)
    except QueryFailed as exc:
        ctx.unanswered = f"{type(exc).__name__}: {exc}"
        return StepOutcome(0, ctx.unanswered)
    points, why = score(result)
    if releases and points:
        ctx.run.gripper_engaged = False
    return StepOutcome(points, why, gripper_data(result))
