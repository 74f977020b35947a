"""Retries with a budget (issue 18.3) and the camera-verified detach (18.2), at bus depth: the
real orchestrator on the fake bus against scripted peers."""

from __future__ import annotations

import time

from schemas import ExecuteRequest, GripperCommand, PlanRequest
from services.orchestrator.scoring import NOT_PERFORMED
from services.common.fakebus import FakeBus, FakeNetwork
from services.integration.scripted import Script, ScriptedPeers, make_target
from services.orchestrator.service import Orchestrator, RunRequest
from services.orchestrator.settings import OrchestratorSettings
from tests.support.crops import crops_with

#: The pause before a retry (s) in the test that times it; the other tests pause none: what a run
#: commands does not depend on it, and the shipped 0.5 s only costs wall time.
RETRY_BACKOFF_S = 0.1


class Cell:
    """An orchestrator with scripted peers; ``fail_first(kind, n)`` stops the first ``n``
    executions of plan ``kind`` short of their last waypoint."""

    def __init__(self, tmp_path, script: Script, closed_loop: bool = True, retry_backoff_s: float = 0.0):
        self.net = FakeNetwork()
        self.script = script
        self.peers = ScriptedPeers(self.net, script)
        crops = crops_with(tmp_path / "crops", retry_backoff_s=retry_backoff_s)
        self.settings = OrchestratorSettings(robot="test", data_dir=tmp_path, palm_camera=None, closed_loop=closed_loop,
                                             crops_dir=crops)
        self.orch = Orchestrator(FakeBus(self.net, "test", "orchestrator"), self.settings).start()

    def fail_first(self, kind: str, n: int, reached: int = 3) -> None:
        calls = {"n": 0}
        self.script.execute_short[kind] = reached

        def hook() -> None:  # runs as the execution starts, before the script is read
            calls["n"] += 1
            if calls["n"] > n:
                self.script.execute_short.pop(kind, None)

        self.script.hooks[f"execute:{kind}"] = hook

    def run(self, n: int = 1):
        """One run of ``n`` targets; the orchestrator is closed afterwards whatever happens."""
        try:
            return self.orch.run_sync(RunRequest(crop="blackberry", max_targets=n))
        finally:
            self.orch.close()

    def commands(self) -> list[tuple[str, str]]:
        """(what, plan id or action) in the order the peers received them."""
        out = []
        for _, msg in self.peers.log:
            if isinstance(msg, PlanRequest):
                out.append((f"plan:{msg.kind}", msg.approach_plan_id))
            elif isinstance(msg, ExecuteRequest):
                plan = self.peers.plans.get(msg.plan_id)
                out.append((f"execute:{plan.kind if plan else '?'}", msg.plan_id))
            elif isinstance(msg, GripperCommand):
                out.append((f"gripper:{msg.action}", msg.target_id))
        return out


def test_a_failed_ingestion_is_retried_from_a_new_approach_and_the_berry_picked(tmp_path):
    cell = Cell(tmp_path, Script(targets=[make_target("b1", [0.2, 0.0, 0.3])]))
    cell.fail_first("ingestion", 1)
    summary = cell.run()
    assert summary.state == "finished"
    outcomes = [(a.target_id, a.outcome) for a in summary.attempts]
    assert outcomes == [("b1", "failed"), ("b1-retry1", "picked")]
    first, second = summary.attempts
    assert first.reason.startswith("ingestion") and first.scores["ingestion"] == 0
    assert first.scores["grab"] is None  # nothing after the failed step was scored
    # The retry is scored as a trial of its own; with no palm camera re-centre is not performed.
    assert all(v == 2 for k, v in second.scores.items() if not k.startswith("recentre"))
    assert second.scores["recentre"] == NOT_PERFORMED
    cmds = [c for c, _ in cell.commands()]
    # The failed attempt backs off (home; nothing was inflated, so nothing to release), then the
    # retry re-approaches before any grab.
    i_fail = cmds.index("execute:ingestion")
    assert cmds[i_fail + 1:i_fail + 5] == ["plan:home", "execute:home", "plan:approach", "execute:approach"]
    assert cmds.count("plan:approach") == 2 and cmds.count("gripper:inflate") == 1
    assert cmds.index("gripper:inflate") > cmds.index("plan:approach", i_fail)
    # Attempt 2's continuations name attempt 2's own executed approach, not the first one.
    assert first.plans["approach"] != second.plans["approach"]
    continued = [m for _, m in cell.peers.log if isinstance(m, PlanRequest) and m.kind in ("ingestion", "detach")]
    assert [m.approach_plan_id for m in continued] == [first.plans["approach"], second.plans["approach"],
                                                       second.plans["approach"]]
    status = cell.orch.status(summary.run_id)
    assert [t["outcome"] for t in status["targets"]] == ["failed", "picked"]


def test_retries_stop_at_the_configured_count_each_after_the_pause(tmp_path):
    cell = Cell(tmp_path, Script(targets=[make_target("b1", [0.2, 0.0, 0.3])],
                                 gripper_faults={"inflate": "no_pressure_rise"}), retry_backoff_s=RETRY_BACKOFF_S)
    seen: list[tuple[str, float]] = []
    for what in ("execute:home", "targets"):
        cell.script.hooks[what] = lambda what=what: seen.append((what, time.monotonic()))
    summary = cell.run()
    assert [a.target_id for a in summary.attempts] == ["b1", "b1-retry1", "b1-retry2"]  # 2 retries (profile)
    retries = [s for s in cell.orch.store.steps(summary.run_id) if s["step"] == "retry"]
    assert len(retries) == 3 and "no retry left" in retries[-1]["detail"]
    assert all(a.outcome == "failed" and a.reason.startswith("grab") for a in summary.attempts)
    # Each retry looks at the target afresh only after the profile's pause behind the arm's home.
    gaps = [t - seen[i - 1][1] for i, (what, t) in enumerate(seen) if what == "targets" and i
            and seen[i - 1][0] == "execute:home"]
    assert len(gaps) == 2 and min(gaps) >= RETRY_BACKOFF_S, gaps


def test_a_failed_approach_is_not_retried(tmp_path):
    cell = Cell(tmp_path, Script(targets=[make_target("b1", [0.2, 0.0, 0.3])]))
    cell.fail_first("approach", 5)
    summary = cell.run()
    assert [a.outcome for a in summary.attempts] == ["failed"]
    assert [c for c, _ in cell.commands()].count("plan:approach") == 1


def test_a_berry_the_camera_still_sees_on_its_stem_fails_the_detach(tmp_path):
    """The scripted bush keeps the berry where it hung (``remove_picked`` off): after each pull a
    fresh frame still shows it there, so the detach scores 0 and is retried until the count runs out."""
    cell = Cell(tmp_path, Script(targets=[make_target("b1", [0.2, 0.0, 0.3])], remove_picked=False))
    summary = cell.run()
    assert len(summary.attempts) == 3
    for a in summary.attempts:
        assert a.outcome == "failed" and a.scores["detach"] == 0 and "still sees" in a.reason
        assert a.scores["grab"] == 2 and a.scores["dispose"] is None


def test_a_berry_gone_from_view_after_a_failure_is_not_retried(tmp_path):
    script = Script(targets=[make_target("b1", [0.2, 0.0, 0.3])])
    cell = Cell(tmp_path, script)
    cell.fail_first("ingestion", 1)

    def gone() -> None:  # the berry falls while the failed attempt's arm goes home
        script.targets = []

    script.hooks["execute:home"] = gone
    summary = cell.run()
    assert [a.outcome for a in summary.attempts] == ["failed"]
    retries = [s for s in cell.orch.store.steps(summary.run_id) if s["step"] == "retry"]
    assert len(retries) == 1 and "no longer seen" in retries[0]["detail"]


def test_open_loop_does_not_retry(tmp_path):
    """``harvest bench --open-loop`` (closed_loop False): a failed ingestion ends the item."""
    cell = Cell(tmp_path, Script(targets=[make_target("b1", [0.2, 0.0, 0.3])]), closed_loop=False)
    cell.fail_first("ingestion", 1)
    summary = cell.run()
    assert [(a.target_id, a.outcome) for a in summary.attempts] == [("b1", "failed")]
    assert [c for c, _ in cell.commands()].count("plan:approach") == 1
