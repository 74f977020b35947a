"""The orchestrator against hostile inputs: random event sequences through its guarded state
machine (a thousand with ``HARVEST_FUZZ_EXAMPLES=full``), and peers whose every reply is garbage,
truncated, of another schema or a plan with NaN or no waypoints. No grab precedes its approach,
no motion runs without a plan the motion service produced and okayed, the run ends recorded,
nothing crashes."""

from __future__ import annotations

import time

import numpy as np
import pytest
from hypothesis import settings as hsettings
from hypothesis.stateful import run_state_machine_as_test

from schemas import (ExecuteRequest, ExecuteResult, GripperCommand, GripperResult, Header, PlanRequest, PlanResult,
                     TargetSet, TargetsRequest, decode, encode)
from services.common.fakebus import FakeBus, FakeNetwork
from services.integration.scripted import PEER_SERVICES, make_target
from services.orchestrator.service import Orchestrator, RunRequest
from services.orchestrator.settings import OrchestratorSettings, StepTimeouts
from tests.support.fuzz import examples
from tests.support.payloads import malformed, nan_arrays
from tests.support.sequence_driver import ChainMachine

#: Random command sequences the guarded chain is driven through (30 steps each, about 5 ms a
#: sequence): 150 in the fast loop (tests/pure/test_orchestrator_sequence.py drives the same machine
#: further); ``HARVEST_FUZZ_EXAMPLES=full`` runs the thousand the issue asks for.
SEQUENCES = examples(fast=150, full=1000)


def test_random_sequences_never_grab_before_approach_or_move_without_a_plan():
    run_state_machine_as_test(ChainMachine, settings=hsettings(max_examples=SEQUENCES, stateful_step_count=30,
                                                               deadline=None, derandomize=True))


class HostilePeers:
    """Pose, motion and gripper that answer with what the test says, logging every request."""

    def __init__(self, net: FakeNetwork, robot: str, replies: dict[str, bytes | None]):
        self.log: list[tuple[str, object]] = []
        self.ok_plans: set[str] = set()
        self.replies = replies
        self.buses = {n: FakeBus(net, robot, n) for n in PEER_SERVICES}
        keys = self.buses["pose"].keys
        self._raw(net, keys.targets_query("d415"), "targets", TargetsRequest)
        self._raw(net, keys.motion_plan(), "plan", PlanRequest)
        self._raw(net, keys.motion_execute(), "execute", ExecuteRequest)
        self._raw(net, keys.gripper_command(), "gripper", GripperCommand)
        for b in self.buses.values():
            b.declare_alive()

    def _raw(self, net: FakeNetwork, key: str, name: str, schema) -> None:
        def answer(raw: bytes, source: str = ""):  # the fake bus names the sending session
            req = decode(raw, schema)
            self.log.append((name, req))
            payload = self.replies.get(name)
            if payload is None:
                return None  # silence
            if name == "plan" and payload == b"ok-plan":
                pid = f"plan-{len(self.log)}"
                self.ok_plans.add(pid)
                return True, bytes(encode(PlanResult(header=Header(), plan_id=pid, target_id=req.target_id,
                                                     kind=req.kind, ok=True, waypoints=np.zeros((8, 6)))))
            return True, payload
        with net.lock:
            net.servers.append((key, answer))


def _valid_replies() -> dict[str, object]:
    return {"targets": TargetSet(header=Header(frame_id="d415-1"), camera_id="d415",
                                 targets=[make_target("b1", [0.2, 0.0, 0.3])]),
            "plan": PlanResult(header=Header(), plan_id="p1", target_id="b1", kind="approach", ok=True,
                               waypoints=np.zeros((8, 6))),
            "execute": ExecuteResult(header=Header(), plan_id="p1", ok=True, reached=8, total=8),
            "gripper": GripperResult(header=Header(), action="inflate", ok=True, pressure_kpa=16.0)}


def _hostile_cases():
    cases = []
    valid = _valid_replies()
    for name in ("targets", "plan", "execute", "gripper"):
        for label, payload in list(malformed(valid[name]))[::3]:
            cases.append((name, label, payload))
    cases.append(("plan", "NaN waypoints", nan_arrays(bytes(encode(valid["plan"])))))
    cases.append(("plan", "no waypoints", bytes(encode(valid["plan"].model_copy(update={"waypoints": np.zeros((0, 6))})))))
    cases.append(("plan", "a plan for another target", bytes(encode(valid["plan"].model_copy(update={"target_id": "zz"})))))
    cases.append(("plan", "a plan of another kind", bytes(encode(valid["plan"].model_copy(update={"kind": "discard"})))))
    cases.append(("execute", "another plan's result", bytes(encode(valid["execute"].model_copy(update={"plan_id": "x"})))))
    return cases


@pytest.mark.parametrize("name,label,payload", _hostile_cases(), ids=lambda v: v if isinstance(v, str) else "")
def test_hostile_replies_end_the_run_recorded_with_no_unplanned_motion(tmp_path, name, label, payload):
    net = FakeNetwork()
    replies = {k: bytes(encode(v)) for k, v in _valid_replies().items()}
    replies["plan"] = b"ok-plan"  # unless it is the one under attack: plans the peer itself okayed
    replies[name] = payload
    peers = HostilePeers(net, "test", replies)
    settings = OrchestratorSettings(robot="test", data_dir=tmp_path, home_at_end=False,
                                    timeouts=StepTimeouts(targets_s=0.3, plan_s=0.5, execute_s=0.5, release_s=0.5,
                                                          gripper_margin_s=0.5))
    orch = Orchestrator(FakeBus(net, "test", "orchestrator"), settings).start()
    try:
        t0 = time.monotonic()
        summary = orch.run_sync(RunRequest(crop="blackberry", max_targets=1))
        assert time.monotonic() - t0 < 10
        assert summary.state in ("finished", "aborted"), (summary.state, summary.reason)
        row = orch.store.run(summary.run_id)
        assert row.state == summary.state and row.ended_ns
        for t in orch.store.targets(summary.run_id):
            assert t.outcome not in ("", "running"), t
        # No motion without a plan the motion peer okayed; no grab before an executed approach.
        approach_executed = False
        for svc, msg in peers.log:
            if isinstance(msg, ExecuteRequest):
                assert msg.plan_id in peers.ok_plans, (label, msg)
                approach_executed = True
            if isinstance(msg, GripperCommand) and msg.action == "inflate":
                assert approach_executed, label
        if name == "plan":
            assert not any(isinstance(m, ExecuteRequest) for _, m in peers.log), label
    finally:
        orch.close()
