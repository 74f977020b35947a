"""Guarded bus calls: every query the orchestrator makes, with a timeout and an abort check.

This module owns how a run talks to its peers. :meth:`GuardedCalls.call` sends a query from a small
thread pool and waits in short slices, so the moment a run is flagged aborted (an e-stop, a
required service gone) the call in flight is abandoned, and a motion is stopped by an e-stop; a
query that got no reply waits a moment for a liveliness loss to explain it. On it sit the typed
calls of a step: plan (the chain validates the answer), execute (only a validated plan), the
gripper, the targets of a camera; each returns a score and a reason, or raises only what ends a
run. Plans and executions are appended to the run's trace, which the recorder keeps with the step.
"""

from __future__ import annotations

import concurrent.futures
import time
from typing import Callable

from schemas import (ExecuteResult, GripperCommand, GripperResult, Header, Message, PlanRequest, PlanResult,
                     TargetSet, TargetsRequest)
from services.common.bus import NoReply, QueryFailed, RemoteError
from services.orchestrator import decisions
from services.orchestrator.models import Run, RunAborted, RunCancelled
from services.orchestrator.sequence import SequenceViolation, Step, TargetChain, ValidatedPlan, execute_request
from services.orchestrator.settings import OrchestratorSettings

#: How often (s) a thread waiting on a reply checks for an abort.
ABORT_POLL_S = 0.02
#: How long (s) a query that got no reply waits for a liveliness loss to explain it: a service
#: that has just died answers nothing a moment before its token's deletion arrives, and the run
#: must then abort rather than carry on (e.g. go home through a motion service that is gone).
NO_REPLY_GRACE_S = 0.1
#: Pause (s) between target queries that wait for a newer frame: one frame period of the vision
#: service's rate cap (deploy/config/vision.yaml ``max_rate_hz: 30``), since no new frame can come
#: sooner; the 0.1 s refusal pause used before left up to two frames unseen on every wait.
FRAME_POLL_S = 1.0 / 30.0
#: Pause (s) between target queries the pose service refused (no frame processed yet, as at a run
#: started with the cell): its first frame can come no sooner than a frame period, and a longer
#: pause (0.1 s before) only held the first pick up to two frames after that frame was in.
TARGETS_RETRY_S = FRAME_POLL_S
#: The reason prefix of a plan query that got no usable answer (as opposed to a refusal).
PLANNING_FAILED = "planning failed"
#: Queries in flight at once: one per step, plus a check left running behind it (the detach's
#: camera check during the discard), the palm camera's and a safety release.
CALL_WORKERS = 4


def check(run: Run) -> None:
    """Raise what ends the run now: an abort flagged by a callback, or a cancel between steps."""
    if run.abort_reason:
        raise RunAborted(run.abort_reason)
    if run.cancel:
        raise RunCancelled()


def trace_plan(run: Run, req: PlanRequest, result: PlanResult) -> None:
    """Keep a plan (request and answer) with the step in progress."""
    run.trace.setdefault("plans", []).append({
        "kind": req.kind, "plan_id": result.plan_id, "ok": result.ok, "reason": result.reason,
        "failed_checkpoint": result.failed_checkpoint, "T_base_goal": req.T_base_goal,
        "approach_plan_id": req.approach_plan_id, "waypoints_rad": result.waypoints,
        "planning_ms": result.planning_ms})


def trace_execute(run: Run, result: ExecuteResult) -> None:
    """Keep an execution's outcome with the step in progress."""
    run.trace.setdefault("executions", []).append({
        "plan_id": result.plan_id, "ok": result.ok, "reason": result.reason, "reached": result.reached,
        "total": result.total, "q_final_rad": result.q_final, "duration_s": result.duration_s})


class GuardedCalls:
    """The run's queries. ``on_motion_abandoned(run)`` is called when an abort cuts a motion
    query short (the façade publishes an e-stop so the arm stops by itself)."""

    def __init__(self, bus, settings: OrchestratorSettings, on_motion_abandoned: Callable[[Run], None]):
        self.bus, self.settings = bus, settings
        self._on_motion_abandoned = on_motion_abandoned
        self._pool = concurrent.futures.ThreadPoolExecutor(max_workers=CALL_WORKERS, thread_name_prefix="orch-call")

    def shutdown(self) -> None:
        self._pool.shutdown(wait=False, cancel_futures=True)

    def header(self) -> Header:
        return Header(source=self.bus.service)

    def call(self, run: Run, key: str, request: Message, reply: type, timeout_s: float, *, motion: bool = False,
             trace: dict | None = None):
        """Query with a timeout; abandon it (and e-stop a motion) the moment the run aborts. The
        time waited (s) is added to ``trace["query_s"]`` (default: the run's trace, i.e. the step in
        progress; a check running beside a step keeps its own, or the step's would count it twice)."""
        trace = run.trace if trace is None else trace
        check(run)
        t_query = time.perf_counter()
        future = self._pool.submit(self.bus.query, key, request, reply, timeout_s)
        while True:
            try:
                result = future.result(timeout=ABORT_POLL_S)
                # Time spent waiting on peers, recorded with the step (the overhead figures split
                # the orchestrator's own time from the queries').
                trace["query_s"] = trace.get("query_s", 0.0) + (time.perf_counter() - t_query)
                return result
            except concurrent.futures.TimeoutError:
                if run.abort_reason:
                    self._abandon(run, motion)
            except NoReply:
                deadline = time.monotonic() + NO_REPLY_GRACE_S
                while not run.abort_reason and time.monotonic() < deadline:
                    time.sleep(ABORT_POLL_S / 2)
                if run.abort_reason:
                    self._abandon(run, motion)
                raise

    def _abandon(self, run: Run, motion: bool) -> None:
        """Give up the call in flight because the run aborted (e-stop a motion that may still run)."""
        if motion:
            self._on_motion_abandoned(run)
        raise RunAborted(run.abort_reason) from None

    # -- typed calls -------------------------------------------------------------------------------
    def plan(self, run: Run, chain: TargetChain, step: Step, req: PlanRequest) -> tuple[ValidatedPlan | None, str]:
        """Ask for a plan and have the chain validate it; (None, why) when there is none to run."""
        try:
            result = self.call(run, self.bus.keys.motion_plan(), req, PlanResult, self.settings.timeouts.plan_s)
        except QueryFailed as exc:
            return None, f"{PLANNING_FAILED}: {type(exc).__name__}: {exc}"
        trace_plan(run, req, result)
        try:
            return chain.accept_plan(step, result), ""
        except SequenceViolation as exc:
            where = f" (checkpoint {result.failed_checkpoint})" if result.failed_checkpoint >= 0 else ""
            return None, f"{exc}{where}"

    def execute(self, run: Run, chain: TargetChain, plan: ValidatedPlan) -> tuple[int, str]:
        """Execute a validated plan; its score (2 only when every waypoint was reached) and why."""
        req = execute_request(chain, plan, self.header())
        run.arm_away = True  # from here on the arm may have moved
        try:
            result = self.call(run, self.bus.keys.motion_execute(), req, ExecuteResult,
                               self.settings.timeouts.execute_s, motion=True)
        except QueryFailed as exc:
            return 0, f"execute failed: {type(exc).__name__}: {exc}"
        trace_execute(run, result)
        if result.plan_id != plan.plan_id:
            return 0, f"execute answered for plan {result.plan_id}, not {plan.plan_id}"
        return decisions.score_motion(result)

    def plan_and_execute(self, run: Run, chain: TargetChain, plans: dict[str, str], step: Step, req: PlanRequest,
                         plan_key: str | None = None) -> tuple[int, str]:
        """Plan then execute; the executed plan's id is kept in ``plans`` under ``plan_key``."""
        plan, why = self.plan(run, chain, step, req)
        if plan is None:
            return 0, why
        plans[plan_key or step.value] = plan.plan_id
        return self.execute(run, chain, plan)

    def gripper(self, run: Run, cmd: GripperCommand, timeout_s: float) -> GripperResult:
        """Send a gripper command, waiting ``timeout_s`` (s) for it to act. Raises QueryFailed."""
        return self.call(run, self.bus.keys.gripper_command(), cmd, GripperResult, timeout_s)

    def targets(self, run: Run, camera: str, trace: dict | None = None) -> TargetSet:
        """The latest targets of ``camera``. A refusal (no frame processed yet, e.g. just after
        start-up) is retried until ``timeouts.targets_s``; no reply fails at once. ``trace``: as
        :meth:`call`'s."""
        deadline = time.monotonic() + self.settings.timeouts.targets_s
        while True:
            remaining = max(deadline - time.monotonic(), TARGETS_RETRY_S)
            try:
                return self.call(run, self.bus.keys.targets_query(camera), TargetsRequest(camera_id=camera),
                                 TargetSet, remaining, trace=trace)
            except RemoteError:
                if time.monotonic() + TARGETS_RETRY_S >= deadline:
                    raise
            time.sleep(TARGETS_RETRY_S)
