"""The detach's camera check as an optimistic pipeline (issue 16), at bus depth: the real
orchestrator on the fake bus against scripted peers. The check starts when the pull ends and runs
while the discard is planned and driven; its verdict is read before the release; a berry still on
its stem fails the detach (one record, the check's reason) and the retry rules apply; open loop
makes no check; an e-stop during the discard still stops everything and leaves a complete record
and no check thread behind."""

from __future__ import annotations

import threading
import time

from schemas import EStop, ExecuteRequest, GripperCommand, PlanRequest, TargetsRequest, decode
from services.common.fakebus import FakeBus, FakeNetwork
from services.integration.scripted import Executed, Script, ScriptedPeers, make_target
from services.orchestrator.service import Orchestrator, RunRequest
from services.orchestrator.settings import OrchestratorSettings
from tests.support.crops import crops_with

#: How long (s) the pose service takes to answer a targets query once the pull has ended: longer
#: than the scripted discard (which does not sleep), so a check that ran serially would delay the
#: discard's plan request by at least this much.
SLOW_FRAME_S = 0.3


class Cell:
    """An orchestrator with scripted peers whose frames come slowly after the pull; ``times``
    holds (what, monotonic s) as the peers saw each event."""

    def __init__(self, tmp_path, script: Script, closed_loop: bool = True):
        self.net, self.script = FakeNetwork(), script
        self.peers = ScriptedPeers(self.net, script)
        # No pause before a retry: the order of the commands does not depend on it (it is timed in
        # test_orchestrator_retries.py); the shipped 0.5 s would only cost wall time.
        crops = crops_with(tmp_path / "crops", retry_backoff_s=0.0)
        settings = OrchestratorSettings(robot="test", data_dir=tmp_path, palm_camera=None, closed_loop=closed_loop,
                                        crops_dir=crops)
        self.orch = Orchestrator(FakeBus(self.net, "test", "orchestrator"), settings).start()
        self.times: list[tuple[str, float]] = []
        self.pulled = False
        self.lock = threading.Lock()

        def mark(what: str) -> None:
            with self.lock:
                self.times.append((what, time.monotonic()))

        def detach_starts() -> None:
            self.pulled = True
            mark("execute:detach")

        def slow_targets() -> None:  # the check's frame after the pull: the vision and pose latency
            if self.pulled:
                self.pulled = False  # later queries (the next target, a retry's look) come at once
                mark("targets:asked")
                time.sleep(SLOW_FRAME_S)
                mark("targets:answered")

        script.hooks.update({"execute:detach": detach_starts, "targets": slow_targets,
                             "plan:discard": lambda: mark("plan:discard"),
                             "gripper:release": lambda: mark("gripper:release")})

    def run(self, n: int = 1):
        try:
            return self.orch.run_sync(RunRequest(crop="blackberry", max_targets=n))
        finally:
            self.orch.close()

    def first(self, what: str) -> float:
        return next(t for w, t in self.times if w == what)

    def steps(self, run_id: str, step: str) -> list[dict]:
        return [s for s in self.orch.store.steps(run_id) if s["step"] == step]


def check_threads() -> list[threading.Thread]:
    return [t for t in threading.enumerate() if t.name.startswith("orch-check")]


def commands(peers) -> list[str]:
    """What the peers were asked, in order: plan:<kind>, execute:<kind>, gripper:<action>, targets."""
    out = []
    for _, msg in peers.log:
        if isinstance(msg, PlanRequest):
            out.append(f"plan:{msg.kind}")
        elif isinstance(msg, ExecuteRequest):
            plan = peers.plans.get(msg.plan_id)
            out.append(f"execute:{plan.kind if plan else '?'}")
        elif isinstance(msg, GripperCommand):
            out.append(f"gripper:{msg.action}")
        elif isinstance(msg, TargetsRequest):
            out.append("targets")
        elif isinstance(msg, Executed):
            out.append(f"done:{msg.kind}")
    return out


def test_the_check_runs_beside_the_discard_and_its_verdict_comes_before_the_release(tmp_path):
    cell = Cell(tmp_path, Script(targets=[make_target("b1", [0.2, 0.0, 0.3]), make_target("b2", [0.25, 0.1, 0.3])]))
    summary = cell.run(n=2)
    assert [a.outcome for a in summary.attempts] == ["picked", "picked"]
    # The discard was planned while the camera check still waited for its frame ...
    assert cell.first("plan:discard") < cell.first("targets:answered")
    assert cell.first("plan:discard") - cell.first("execute:detach") < SLOW_FRAME_S
    # ... and the release waited for the verdict.
    assert cell.first("gripper:release") >= cell.first("targets:answered")
    detaches = cell.steps(summary.run_id, "detach")
    assert len(detaches) == 2  # the check ran on every pick, one record each
    for d in detaches:
        assert d["outcome"] == "complete" and d["data"]["camera_check"] == "the berry is gone from its stem"
        assert d["data"]["check_query_s"] > 0 and "executions" in d["data"]
        # The step's duration is the pull's; the check's time is kept beside it.
        assert d["duration_s"] < SLOW_FRAME_S <= d["data"]["check_ms"] / 1000
    # Records stay in step order: detach, then discard, then release.
    order = [s["step"] for s in cell.orch.store.steps(summary.run_id) if s["target_id"] == "b1"]
    assert order.index("detach") < order.index("discard") < order.index("release")
    assert not check_threads()


def test_a_berry_still_on_its_stem_fails_the_detach_after_the_discard_and_is_retried(tmp_path):
    cell = Cell(tmp_path, Script(targets=[make_target("b1", [0.2, 0.0, 0.3])], remove_picked=False))
    summary = cell.run()
    assert len(summary.attempts) == 3  # the first try and the profile's two retries
    for a in summary.attempts:
        assert a.outcome == "failed" and a.reason.startswith("detach") and "still sees" in a.reason
        assert a.scores["grab"] == 2 and a.scores["detach"] == 0 and a.scores["dispose"] is None
        assert a.scores["release"] is None
    rows = cell.orch.store.steps(summary.run_id)
    for a in summary.attempts:
        mine = [s for s in rows if s["target_id"] == a.target_id]
        detach = [s for s in mine if s["step"] == "detach"]
        assert len(detach) == 1 and detach[0]["outcome"] == "failed" and "still sees" in detach[0]["detail"]
        assert "still sees" in detach[0]["data"]["camera_check"]
        discard = [s for s in mine if s["step"] == "discard"]
        assert len(discard) == 1 and "not scored" in discard[0]["detail"]
        assert not [s for s in mine if s["step"] == "release"]  # the release step never ran
    # Each failed attempt: the discard moved, then the safety release and home, then the retry's
    # approach (the check's own frame query runs beside these, wherever the scheduler puts it).
    cmds = [c for c in commands(cell.peers) if c != "targets"]
    i = cmds.index("done:discard")
    assert cmds[i + 1:i + 4] == ["gripper:release", "plan:home", "execute:home"]
    assert "plan:approach" in cmds[i + 4:]
    assert not check_threads()


def test_open_loop_makes_no_check(tmp_path):
    cell = Cell(tmp_path, Script(targets=[make_target("b1", [0.2, 0.0, 0.3])]), closed_loop=False)
    summary = cell.run()
    assert [a.outcome for a in summary.attempts] == ["picked"]
    cmds = commands(cell.peers)
    assert "targets" not in cmds[cmds.index("execute:detach"):]
    detach = cell.steps(summary.run_id, "detach")[0]
    assert "camera_check" not in detach["data"] and "check_ms" not in detach["data"]


def test_an_estop_during_the_discard_stops_everything_and_keeps_a_complete_record(tmp_path):
    script = Script(targets=[make_target("b1", [0.2, 0.0, 0.3])], motion_wait_s={"discard": 0.6})
    cell = Cell(tmp_path, script)
    estop = threading.Timer(0.1, cell.orch.engage_estop, args=("operator",))
    script.hooks["execute:discard"] = estop.start  # 0.1 s into the discard move, the check still waiting
    summary = cell.run()
    estop.join()
    assert summary.state == "aborted"
    assert [a.outcome for a in summary.attempts] == ["aborted"]
    engaged = [decode(p, EStop) for k, p in cell.net.sent if "/estop" in k]
    assert engaged and engaged[0].engaged
    # The pull ended before the e-stop: its record is there, with why its check has no verdict.
    detach = cell.steps(summary.run_id, "detach")
    assert len(detach) == 1 and detach[0]["outcome"] == "complete"
    assert detach[0]["data"]["camera_check"].startswith("not read")
    cmds = commands(cell.peers)
    after = cmds[cmds.index("execute:discard") + 1:]
    assert "gripper:release" in after and not [c for c in after if c.startswith(("plan:", "execute:"))]
    assert cell.orch.store.run(summary.run_id).state == "aborted"
    assert not check_threads()
