"""The orchestrator's record survives the process dying mid-run: the orchestrator runs in a
process of its own (on an in-memory bus inside it, against scripted peers) and is killed with
SIGKILL during the detach; the run store then holds every step up to it and recovers the run as
interrupted. Cell depth: it starts and kills a separate process."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

from services.orchestrator.records import RunStore

ROOT = Path(__file__).resolve().parents[2]


def test_record_survives_a_killed_orchestrator(tmp_path):
    code = textwrap.dedent(f"""
        from services.common.fakebus import FakeBus, FakeNetwork
        from services.integration.scripted import Executed, Script, ScriptedPeers, make_target
        from services.orchestrator.service import Orchestrator, RunRequest
        from services.orchestrator.settings import OrchestratorSettings
        net = FakeNetwork()
        script = Script(targets=[make_target("b1", [0.2, 0, 0.3])], motion_wait_s={{"detach": 60}})
        script.hooks["execute:detach"] = lambda: print("DETACHING", flush=True)
        ScriptedPeers(net, script)
        orch = Orchestrator(FakeBus(net, "test", "orchestrator"),
                            OrchestratorSettings(robot="test", data_dir={str(tmp_path)!r})).start()
        orch.run_sync(RunRequest(crop="blackberry"))
    """)
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        line = proc.stdout.readline()
        assert line.strip() == "DETACHING"
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(10)
    store = RunStore(tmp_path)
    (run,) = store.runs()
    assert run.state == "running"
    scores = store.scores(run.run_id)["b1"]
    assert scores["approach"] == 2 and scores["ingestion"] == 2 and scores["grab"] == 2
    assert "detach" not in scores
    assert store.recover_interrupted() == [run.run_id]
    assert store.run(run.run_id).state == "interrupted"
    assert store.targets(run.run_id)[0].outcome == "interrupted"
