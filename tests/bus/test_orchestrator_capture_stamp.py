"""The detach's camera check judges a frame by when its image was captured, not when its targets
were estimated: with a camera and vision pipeline that answer with images taken some time earlier
(every real one does), a target set estimated after the pull from an image taken before it shows
the berry still on its stem, and must not fail a detach that worked. Real orchestrator on the fake
bus against scripted peers whose images lag their answers."""

from __future__ import annotations

from services.common.fakebus import FakeBus, FakeNetwork
from services.integration.scripted import Script, ScriptedPeers, make_target
from services.orchestrator.service import Orchestrator, RunRequest
from services.orchestrator.settings import OrchestratorSettings

#: The images' age when their targets are answered (s): a few frames of a 30 fps camera plus
#: detection and pose, as the cell's own timings show (vision ~100 ms, pose ~20 ms).
IMAGE_LATENCY_S = 0.25


def _run(tmp_path, latency_s: float):
    net = FakeNetwork()
    script = Script(targets=[make_target("b1", [0.2, 0.0, 0.3])], image_latency_s=latency_s)
    ScriptedPeers(net, script)
    orch = Orchestrator(FakeBus(net, "test", "orchestrator"),
                        OrchestratorSettings(robot="test", data_dir=tmp_path, palm_camera=None)).start()
    try:
        summary = orch.run_sync(RunRequest(crop="blackberry", max_targets=1))
        detach = [s for s in orch.store.steps(summary.run_id) if s["step"] == "detach"]
    finally:
        orch.close()
    return summary, detach


def test_a_set_estimated_after_the_pull_from_an_older_image_does_not_refute_the_detach(tmp_path):
    summary, detach = _run(tmp_path, IMAGE_LATENCY_S)
    assert summary.attempts[0].outcome == "picked", summary.attempts[0].reason
    assert detach[0]["data"]["camera_check"] == "the berry is gone from its stem"
    # It waited for an image taken after the pull: at least the images' latency.
    assert detach[0]["data"]["check_ms"] >= 1000 * IMAGE_LATENCY_S * 0.9


def test_a_berry_seen_in_an_image_taken_after_the_pull_still_fails_it(tmp_path):
    net = FakeNetwork()
    script = Script(targets=[make_target("b1", [0.2, 0.0, 0.3])], remove_picked=False, image_latency_s=IMAGE_LATENCY_S)
    ScriptedPeers(net, script)
    orch = Orchestrator(FakeBus(net, "test", "orchestrator"),
                        OrchestratorSettings(robot="test", data_dir=tmp_path, palm_camera=None)).start()
    try:
        summary = orch.run_sync(RunRequest(crop="blackberry", max_targets=1))
    finally:
        orch.close()
    assert all(a.outcome == "failed" and "still sees" in a.reason for a in summary.attempts)
