"""The orchestrator's run loop on the fake bus against scripted peers."""

from __future__ import annotations

import time

import numpy as np
import pytest
from hypothesis import HealthCheck, given
from hypothesis import settings as hsettings
from hypothesis import strategies as st

from schemas import EStop, ExecuteRequest, GripperCommand, PlanRequest, RunEvent, TargetsRequest, decode
from services.orchestrator.scoring import NOT_PERFORMED
from services.common.fakebus import FakeBus, FakeNetwork
from services.integration.scripted import Executed, Script, ScriptedPeers, make_target
from services.orchestrator.service import Orchestrator, RunRefused, RunRequest
from services.orchestrator.settings import OrchestratorSettings
from tests.support.crops import crops_with

BLACKBERRY_ORDER = [("motion", "plan:approach"), ("motion", "execute"), ("motion", "plan:ingestion"),
                    ("motion", "execute"), ("gripper", "inflate"), ("motion", "plan:detach"), ("motion", "execute"),
                    ("motion", "plan:discard"), ("motion", "execute"), ("gripper", "release")]


def kinds(peers, target_id=None):
    """The peers' command log as (service, what) pairs, optionally for one target."""
    out = []
    for service, msg in peers.log:
        if isinstance(msg, PlanRequest):
            if target_id is None or msg.target_id == target_id:
                out.append((service, f"plan:{msg.kind}"))
        elif isinstance(msg, ExecuteRequest):
            plan = peers.plans.get(msg.plan_id)
            if target_id is None or (plan is not None and plan.target_id == target_id):
                out.append((service, "execute"))
        elif isinstance(msg, GripperCommand):
            if target_id is None or msg.target_id in (target_id, ""):
                out.append((service, msg.action))
    return out


class Cell:
    """An orchestrator on a fake network with scripted peers."""

    def __init__(self, tmp_path, script: Script, *, palm: str | None = None, grader=None, **settings):
        self.net = FakeNetwork()
        self.script = script
        self.peers = ScriptedPeers(self.net, script, palm_camera=palm)
        self.settings = OrchestratorSettings(robot="test", data_dir=tmp_path, palm_camera=palm, **settings)
        self.orch = Orchestrator(FakeBus(self.net, "test", "orchestrator"), self.settings, grader=grader).start()

    def run(self, crop="blackberry", n=1, **options):
        return self.orch.run_sync(RunRequest(crop=crop, max_targets=n, options=options))

    def sent(self, schema, key_part):
        return [decode(p, schema) for k, p in self.net.sent if key_part in k]


def test_picks_each_berry_in_order_and_records_every_step(tmp_path):
    cell = Cell(tmp_path, Script(targets=[make_target("b1", [0.2, 0, 0.3]), make_target("b2", [0.25, 0.1, 0.3])]))
    summary = cell.run(n=5)
    assert summary.state == "finished" and summary.reason == "no more targets"
    assert [a.outcome for a in summary.attempts] == ["picked", "picked"]
    # Without a palm camera nothing is re-centred: those two are not performed, never Complete.
    scores = summary.attempts[0].scores
    assert scores.pop("recentre_detection") == scores.pop("recentre") == NOT_PERFORMED
    assert all(v == 2 for v in scores.values())
    assert kinds(cell.peers, "b1") == BLACKBERRY_ORDER
    assert kinds(cell.peers, "b2") == BLACKBERRY_ORDER
    # Ingestion and detach continue the executed approach plan.
    approach_id = summary.attempts[0].plans["approach"]
    continued = [m for _, m in cell.peers.log if isinstance(m, PlanRequest) and m.target_id == "b1"
                 and m.kind in ("ingestion", "detach", "discard")]
    assert continued and all(m.approach_plan_id == approach_id for m in continued)
    status = cell.orch.status(summary.run_id)
    assert status["state"] == "finished" and [t["outcome"] for t in status["targets"]] == ["picked", "picked"]
    steps = cell.orch.store.steps(summary.run_id)
    assert {"select", "approach", "recentre", "ingestion", "inflation", "detach", "discard", "release"} <= {
        s["step"] for s in steps}
    # The poses and plans used are part of the record.
    select = next(s for s in steps if s["step"] == "select" and s["target_id"] == "b1")
    np.testing.assert_allclose(np.array(select["data"]["T_base_approach"])[:3, 3], [0.2, 0, 0.3])
    approach = next(s for s in steps if s["step"] == "approach" and s["target_id"] == "b1")
    assert approach["data"]["plans"][0]["plan_id"] == approach_id
    assert len(approach["data"]["plans"][0]["waypoints_rad"]) == 8
    assert approach["data"]["executions"][0]["reached"] == 8 and approach["duration_s"] >= 0
    events = cell.sent(RunEvent, "orchestrator/events")
    assert events[0].step == "run" and events[0].outcome == "started"
    assert any(e.step == "inflation" and e.score == 2 for e in events)
    # The step log says so too: the re-centre step's record and event are "not performed", unscored.
    recentre = [s for s in steps if s["step"] == "recentre"]
    assert recentre and all(s["outcome"] == "not_performed" and s["score"] == NOT_PERFORMED for s in recentre)
    assert [(e.outcome, e.score) for e in events if e.step == "recentre"] == [("not_performed", None)] * 2


def test_low_confidence_and_unreachable_targets_are_skipped_with_a_reason(tmp_path):
    script = Script(targets=[make_target("low", [0.2, 0, 0.3], confidence=0.2),
                             make_target("far", [0.6, 0, 0.3]), make_target("ok", [0.2, 0.1, 0.3])],
                    plan_refusals={"approach:far": "checkpoint 5: no IK solution within joint limits"})
    cell = Cell(tmp_path, script)
    summary = cell.run(n=5)
    outcomes = {a.target_id: (a.outcome, a.reason) for a in summary.attempts}
    assert outcomes["low"][0] == "skipped" and "low confidence" in outcomes["low"][1]
    assert outcomes["far"] == ("skipped", "unreachable: plan refused: checkpoint 5: no IK solution within joint "
                                          "limits (checkpoint 3)")
    assert outcomes["ok"][0] == "picked"
    # Nothing moved for the skipped ones.
    executed_targets = {t for t, _, _ in cell.peers.executed_ok}
    assert executed_targets == {"ok", "home"}  # home: the end of the run
    assert not [m for _, m in cell.peers.log if isinstance(m, PlanRequest) and m.target_id == "low"]
    scores = {a.target_id: a.scores for a in summary.attempts}
    assert scores["low"]["pose"] == 0 and scores["low"]["approach"] is None
    assert scores["far"]["approach"] == 0 and scores["far"]["ingestion"] is None


def test_query_answered_by_nobody_is_a_failure_and_the_gripper_is_released(tmp_path):
    cell = Cell(tmp_path, Script(targets=[make_target("b1", [0.2, 0, 0.3])], silent={"gripper:inflate"}))
    summary = cell.run()
    (att,) = summary.attempts
    assert att.outcome == "failed" and att.scores["grab"] == 0 and "NoReply" in att.reason
    assert att.scores["detach"] is None
    after = kinds(cell.peers)
    # After the silent inflate: a safety release and a validated way home, nothing else.
    i = after.index(("gripper", "inflate"))
    assert after[i + 1:] == [("gripper", "release"), ("motion", "plan:home"), ("motion", "execute")]


def test_silent_motion_planner_is_a_failure_not_an_unreachable_target(tmp_path):
    cell = Cell(tmp_path, Script(targets=[make_target("b1", [0.2, 0, 0.3])], silent={"plan:approach"}))
    (att,) = cell.run().attempts
    assert att.outcome == "failed" and "NoReply" in att.reason and att.scores["approach"] == 0
    assert not [m for _, m in cell.peers.log if isinstance(m, ExecuteRequest)]


def test_pose_service_silent_at_start_aborts_with_detection_unsatisfactory(tmp_path):
    cell = Cell(tmp_path, Script(targets=[make_target("b1", [0.2, 0, 0.3])], silent={"targets"}))
    summary = cell.run()
    assert summary.state == "aborted" and "pose service did not answer" in summary.reason
    assert summary.attempts[0].scores["detection"] == 0
    assert not [m for _, m in cell.peers.log if isinstance(m, (PlanRequest, ExecuteRequest))]


def test_targets_refused_at_start_up_are_retried(tmp_path):
    script = Script(targets=[make_target("b1", [0.2, 0, 0.3])])
    cell = Cell(tmp_path, script)
    calls = {"n": 0}

    def not_ready_twice():
        calls["n"] += 1
        if calls["n"] <= 2:
            raise RuntimeError("no targets for camera d415 yet")  # the peers answer an ErrorReply

    script.hooks["targets"] = not_ready_twice
    summary = cell.run()
    assert summary.attempts[0].outcome == "picked" and calls["n"] >= 3
    # A pose service that keeps refusing ends the run with its reason, not as silence.
    cell2 = Cell(tmp_path / "b", Script(), timeouts={"targets_s": 0.3})
    cell2.script.hooks["targets"] = lambda: (_ for _ in ()).throw(RuntimeError("no targets yet"))
    s2 = cell2.run()
    assert s2.state == "aborted" and "gave no targets" in s2.reason


def test_no_target_detected_scores_detection_zero(tmp_path):
    cell = Cell(tmp_path, Script(targets=[]))
    summary = cell.run()
    assert summary.state == "finished" and summary.reason == "no target detected"
    assert summary.attempts[0].scores["detection"] == 0


def test_dead_service_aborts_safely_with_no_further_motion(tmp_path):
    script = Script(targets=[make_target("b1", [0.2, 0, 0.3]), make_target("b2", [0.3, 0, 0.3])])
    cell = Cell(tmp_path, script)
    script.hooks["execute:ingestion"] = lambda: cell.peers.kill("pose")
    summary = cell.run(n=2)
    assert summary.state == "aborted" and "pose is gone" in summary.reason
    after = kinds(cell.peers)
    i = after.index(("motion", "plan:ingestion"))
    # The ingestion in flight finishes (no half-executed motion); then only the gripper release.
    assert after[i + 1:] == [("motion", "execute"), ("gripper", "release")]
    assert summary.attempts[-1].outcome == "aborted"
    assert cell.orch.store.run(summary.run_id).state == "aborted"


def test_dead_service_mid_motion_estops_and_releases(tmp_path):
    script = Script(targets=[make_target("b1", [0.2, 0, 0.3])])
    cell = Cell(tmp_path, script)

    def die_during_motion():
        cell.peers.kill("motion")
        time.sleep(0.3)  # the motion is still "running" when the orchestrator notices

    script.hooks["execute:approach"] = die_during_motion
    summary = cell.run()
    assert summary.state == "aborted" and "motion is gone" in summary.reason
    estops = cell.sent(EStop, "/estop")
    assert estops and estops[-1].engaged and "aborted mid-motion" in estops[-1].reason
    assert kinds(cell.peers)[-1] == ("gripper", "release")
    with pytest.raises(RunRefused) as exc:  # the e-stop latches until cleared
        cell.run()
    assert exc.value.code in (409, 503)


def test_a_run_refuses_to_start_without_required_services(tmp_path):
    cell = Cell(tmp_path, Script(targets=[make_target("b1", [0.2, 0, 0.3])]))
    cell.peers.kill("gripper")
    with pytest.raises(RunRefused) as exc:
        cell.run()
    assert exc.value.code == 503 and "gripper" in str(exc.value)


def test_palm_camera_recentre_corrects_the_ingestion_goal(tmp_path):
    berry = make_target("b1", [0.2, 0, 0.3])
    seen = make_target("p1", [0.205, 0, 0.3])  # 5 mm off: worth a correction
    cell = Cell(tmp_path, Script(targets=[berry], palm_targets=[seen]), palm="palm")
    summary = cell.run()
    assert summary.attempts[0].outcome == "picked"
    plans = [m for _, m in cell.peers.log if isinstance(m, PlanRequest)]
    recentre = next(m for m in plans if m.kind == "recentre")
    ingestion = next(m for m in plans if m.kind == "ingestion")
    np.testing.assert_allclose(recentre.T_base_goal[:3, 3], [0.205, 0, 0.3])
    np.testing.assert_allclose(ingestion.T_base_goal[:3, 3], [0.205, 0, 0.3])
    assert any(isinstance(m, TargetsRequest) and m.camera_id == "palm" for _, m in cell.peers.log)


def test_palm_camera_small_offset_needs_no_motion_and_missing_detection_is_partial(tmp_path):
    cell = Cell(tmp_path, Script(targets=[make_target("b1", [0.2, 0, 0.3])],
                                 palm_targets=[make_target("p1", [0.2005, 0, 0.3])]), palm="palm")
    summary = cell.run()
    assert not [m for _, m in cell.peers.log if isinstance(m, PlanRequest) and m.kind == "recentre"]
    assert summary.attempts[0].scores["recentre"] == 2
    cell2 = Cell(tmp_path / "b", Script(targets=[make_target("b1", [0.2, 0, 0.3])], palm_targets=[]), palm="palm")
    s2 = cell2.run()
    assert s2.attempts[0].scores["recentre_detection"] == 1 and s2.attempts[0].outcome == "picked"


def test_flower_sequence_runs_the_profile_cut_action(tmp_path):
    cell = Cell(tmp_path, Script(targets=[make_target("m1", [0.2, 0, 0.1], crop="marigold", item_length_m=0.03)]))
    summary = cell.run(crop="marigold")
    (att,) = summary.attempts
    assert att.outcome == "picked", att.reason
    assert set(att.scores) == {"detection", "pose", "approach", "ingestion", "cut", "dispose", "release"}
    # the cutter: the approach to the pre-cut pose beside the stem, the slide onto it (ingestion),
    # the board's CUT (no pull: the jaws sever and hold), then discard and release
    assert kinds(cell.peers, "m1") == [("motion", "plan:approach"), ("motion", "execute"),
                                       ("motion", "plan:ingestion"), ("motion", "execute"), ("gripper", "cut"),
                                       ("motion", "plan:discard"), ("motion", "execute"), ("gripper", "release")]
    plans = [m for _, m in cell.peers.log if isinstance(m, PlanRequest) and m.kind in ("approach", "ingestion")]
    assert all(p.fixed_roll for p in plans)  # the cutter beside the tube: its roll is not free
    # The slide ends with the cutter's jaws at the pose stage's plucking point: the request names
    # the description's cutter frame and motion (which loaded the description) turns it into the
    # planning tool's goal; the orchestrator reads no robot description.
    assert all(p.tool_frame == "cutter" for p in plans)
    jaws = np.asarray(plans[-1].T_base_goal)
    np.testing.assert_allclose(jaws[:3, 3], [0.2, 0, 0.1], atol=1e-9)  # make_target's plucking point
    np.testing.assert_allclose(jaws[:3, 0], [0, 0, 1], atol=1e-9)  # across the stem: x down the growth axis (-axis)


def test_grader_scores_are_stored_beside_the_pipeline_view(tmp_path):
    calls = []

    def grader(record):
        calls.append(record)
        return {"detection": 2, "pose": 1, "approach": 2, "ingestion": 0}

    cell = Cell(tmp_path, Script(targets=[make_target("b1", [0.2, 0, 0.3])]), grader=grader)
    summary = cell.run()
    assert calls and calls[0].target_id == "b1" and calls[0].plans["approach"]
    status = cell.orch.status(summary.run_id)
    assert status["targets"][0]["graded"] == {"detection": 2, "pose": 1, "approach": 2, "ingestion": 0}
    assert status["targets"][0]["scores"]["ingestion"] == 2


def test_grader_failure_does_not_break_the_run(tmp_path):
    def grader(record):
        raise RuntimeError("twin unreachable")

    cell = Cell(tmp_path, Script(targets=[make_target("b1", [0.2, 0, 0.3])]), grader=grader)
    summary = cell.run()
    assert summary.state == "finished" and summary.attempts[0].outcome == "picked"


def test_cancel_stops_between_steps_and_releases(tmp_path):
    script = Script(targets=[make_target(f"b{i}", [0.2, 0.03 * i, 0.3]) for i in range(3)],
                    motion_wait_s={"ingestion": 0.2})
    cell = Cell(tmp_path, script)
    run_id = cell.orch.submit(RunRequest(crop="blackberry", max_targets=3))
    with pytest.raises(RunRefused) as exc:
        cell.orch.submit(RunRequest(crop="blackberry"))
    assert exc.value.code == 409 and exc.value.run_id == run_id
    time.sleep(0.1)
    assert cell.orch.cancel(run_id)
    assert cell.orch.wait(run_id, 10)
    status = cell.orch.status(run_id)
    assert status["state"] == "cancelled"
    after = kinds(cell.peers)
    assert after[-1] == ("gripper", "release")
    assert ("motion", "execute") == after[after.index(("motion", "plan:ingestion")) + 1]  # not cut in half


def test_estop_aborts_the_run_and_latches(tmp_path):
    script = Script(targets=[make_target("b1", [0.2, 0, 0.3])], motion_wait_s={"approach": 0.3})
    cell = Cell(tmp_path, script)
    run_id = cell.orch.submit(RunRequest(crop="blackberry"))
    time.sleep(0.1)
    cell.orch.engage_estop("operator")
    assert cell.orch.wait(run_id, 10)
    assert cell.orch.status(run_id)["state"] == "aborted"
    assert cell.sent(EStop, "/estop")[0].engaged
    with pytest.raises(RunRefused):
        cell.run()
    cell.orch.clear_estop()
    assert not cell.sent(EStop, "/estop")[-1].engaged
    assert cell.run().state == "finished"


def test_unknown_crop_and_too_many_targets_are_refused(tmp_path):
    cell = Cell(tmp_path, Script())
    with pytest.raises(RunRefused) as exc:
        cell.run(crop="durian")
    assert exc.value.code == 422
    with pytest.raises(RunRefused):
        cell.run(n=10_000)


# -- property: whatever the peers answer, no grab precedes its approach ----------------------
@pytest.fixture(scope="module")
def no_backoff_crops(tmp_path_factory):
    """The shipped crops, their retries without the 0.5 s pause before each: the property is about
    the order of the commands, which the pause does not change (on the fake bus every reply is
    synchronous); it only cost about 0.2 s an example."""
    return crops_with(tmp_path_factory.mktemp("crops"), retry_backoff_s=0.0)


@hsettings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    refusals=st.sets(st.sampled_from(["approach", "ingestion", "detach", "discard", "home"])),
    short=st.sets(st.sampled_from(["approach", "ingestion", "detach", "discard"])),
    silent=st.sets(st.sampled_from(["plan:ingestion", "execute:detach", "gripper:inflate", "gripper:release"])),
    fault=st.booleans(), kpa=st.floats(0, 20), confidence=st.floats(0, 1), n=st.integers(1, 3),
)
def test_property_no_grab_before_approach_and_no_motion_without_a_plan(tmp_path_factory, no_backoff_crops, refusals,
                                                                       short, silent, fault, kpa, confidence, n):
    script = Script(targets=[make_target(f"b{i}", [0.2, 0.03 * i, 0.3], confidence=confidence if i == 0 else 0.9)
                             for i in range(n)],
                    plan_refusals={k: "refused" for k in refusals}, execute_short={k: 2 for k in short},
                    silent=set(silent), grab_kpa=kpa, gripper_faults={"inflate": "leak"} if fault else {})
    cell = Cell(tmp_path_factory.mktemp("p"), script, crops_dir=no_backoff_crops)
    summary = cell.run(n=n)
    assert summary.state in ("finished", "aborted")
    executed_ok: dict[str, set[str]] = {}
    for service, msg in cell.peers.log:
        if isinstance(msg, Executed):
            executed_ok.setdefault(msg.target_id, set()).add(msg.kind)
        elif isinstance(msg, ExecuteRequest):
            # No motion without a plan the motion service produced and reported ok.
            assert msg.plan_id in cell.peers.ok_plans
        elif isinstance(msg, GripperCommand) and msg.action == "inflate":
            done = executed_ok.get(msg.target_id, set())
            assert {"approach", "ingestion"} <= done, f"inflate before approach+ingestion: {done}"
        elif isinstance(msg, PlanRequest) and msg.kind in ("ingestion", "detach", "discard"):
            done = executed_ok.get(msg.target_id, set())
            need = {"ingestion": "approach", "detach": "ingestion", "discard": "detach"}[msg.kind]
            assert "approach" in done and need in done, f"{msg.kind} planned before {need} succeeded"
    for a in summary.attempts:
        values = [a.scores[s] for s in a.scores if a.scores[s] is not None]
        # Scores stop at the first Unsatisfactory: nothing after it is scored.
        assert 0 not in values[:-1], a.scores


def test_a_berry_missed_in_one_frame_is_found_in_the_next(tmp_path):
    """An empty frame is not yet "no target": the orchestrator looks at the next frames first."""
    script = Script(targets=[])
    cell = Cell(tmp_path, script)
    looks = {"n": 0}

    def appears_in_the_second_frame():
        looks["n"] += 1
        if looks["n"] == 2:
            script.targets = [make_target("b1", [0.2, 0, 0.3])]

    script.hooks["targets"] = appears_in_the_second_frame
    summary = cell.run()
    assert summary.attempts[0].outcome == "picked" and looks["n"] >= 2
    assert summary.attempts[0].scores["detection"] == 2


def test_ended_runs_are_not_kept_in_memory_forever(tmp_path, monkeypatch):
    """A long-lived orchestrator keeps only the newest ended runs in memory; older ones are still
    answered from the record."""
    import services.orchestrator.admission as admission

    monkeypatch.setattr(admission, "KEEP_ENDED_RUNS", 2)
    cell = Cell(tmp_path, Script(targets=[]))
    ids = [cell.run(n=1).run_id for _ in range(5)]
    assert len(cell.orch._runs) <= 3
    first = cell.orch.status(ids[0])
    assert first is not None and first["state"] == "finished"
    assert cell.orch.wait(ids[0], timeout_s=0)
