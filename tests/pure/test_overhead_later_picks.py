"""The overhead of the picks after a run's first (services.integration.flower_bench): a run started
with the cell waits in its first select for the pose service's first frame, so the figure of the
later picks is given beside the one over all picks, never instead of it."""

from __future__ import annotations

import time

from services.integration.flower_bench import later_pick_overheads_ms, later_picks_sentence, pick_overhead_markdown
from services.orchestrator.records import RunStore


def _pick(store: RunStore, run_id: str, target: str, ordinal: int, select_s: float, motion_s: float) -> None:
    """One picked target: a select of ``select_s`` (s, all overhead) and an approach whose
    execution reports ``motion_s`` (s) of its 0.01 s longer step."""
    t0 = time.time_ns()
    store.start_target(run_id, target, ordinal)
    store.append_step(run_id, target, "select", "complete", 2, t0, select_s)
    t1 = t0 + int(select_s * 1e9)
    store.append_step(run_id, target, "approach", "complete", 2, t1, motion_s + 0.01,
                      data={"executions": [{"duration_s": motion_s}], "query_s": motion_s + 0.005})
    store.finish_target(run_id, target, "picked")


def test_only_the_picks_after_the_first_are_in_the_later_figure(tmp_path):
    store = RunStore(tmp_path)
    store.create_run("r1", "marigold", "flower", 3)
    _pick(store, "r1", "f1", 1, select_s=0.2, motion_s=0.01)
    _pick(store, "r1", "f2", 2, select_s=0.0, motion_s=0.01)
    later = later_pick_overheads_ms(store, "r1")
    assert len(later) == 1
    assert later[0] < 100.0  # the second pick's overhead, without the first's 200 ms select
    text = pick_overhead_markdown(store, ["r1"])
    assert "n = 2 picks" in text and "after their run's first" in text and "n = 1." in text


def test_no_later_figure_when_every_pick_was_its_runs_first(tmp_path):
    store = RunStore(tmp_path)
    for rid in ("r1", "r2"):
        store.create_run(rid, "marigold", "flower", 1)
        _pick(store, rid, "f1", 1, select_s=0.05, motion_s=0.01)
    assert later_picks_sentence(store, ["r1", "r2"]) == ""
    assert "n = 2 picks" in pick_overhead_markdown(store, ["r1", "r2"])
