"""Scores, Wilson intervals, run records, the thesis-style report, the bench loop and the CLI."""

from __future__ import annotations

import math
import sqlite3

import pytest

from services.cli import main
from services.integration.bench import (TrialResult, allocate, bench_markdown, grid_cells, orchestrator_trial_runner,
                                         run_benchmark)
from services.orchestrator.records import RunStore
from services.orchestrator.report import build_report, format_table, write_chart
from services.orchestrator.scoring import (BLACKBERRY_SUBTASKS, THESIS_GRID, Trial, cell_label, score_table,
                                           tables_by_cell, wilson_interval)
from tests.support.crops import crops_with


def wilson_by_formula(k: int, n: int, z: float = 1.959963984540054):
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return centre - half, centre + half


@pytest.mark.parametrize("k, n", [(39, 250), (246, 250), (0, 10), (10, 10), (1, 3)])
def test_wilson_interval_matches_the_formula(k, n):
    low, high = wilson_interval(k, n)
    want = wilson_by_formula(k, n)
    assert low == pytest.approx(want[0], abs=1e-9) and high == pytest.approx(want[1], abs=1e-9)
    assert 0.0 <= low <= k / n <= high <= 1.0


def test_wilson_without_trials_is_nan():
    assert all(math.isnan(x) for x in wilson_interval(0, 0))


def test_relative_rates_use_the_previous_steps_complete_plus_partial():
    subtasks = ("detection", "pose", "approach")
    trials = [Trial("c", {"detection": 2, "pose": 2, "approach": 2}),
              Trial("c", {"detection": 2, "pose": 1, "approach": 0}),
              Trial("c", {"detection": 2, "pose": 0, "approach": None}),
              Trial("c", {"detection": 0, "pose": None, "approach": None})]
    t = score_table(trials, subtasks)
    det, pose, appr = (t.row(s) for s in subtasks)
    assert (det.complete, det.partial, det.unsatisfactory) == (3, 0, 1)
    assert det.relative.value == pytest.approx(3 / 4) and det.absolute.value == pytest.approx(3 / 4)
    assert pose.relative.value == pytest.approx(2 / 3) and pose.absolute.value == pytest.approx(2 / 4)
    assert appr.relative.value == pytest.approx(1 / 2) and appr.not_reached == 2
    assert t.overall.successes == 1 and t.overall.trials == 4


def test_tables_by_cell_keep_cells_apart():
    trials = [Trial("a", {"detection": 2}), Trial("b", {"detection": 0}), Trial("a", {"detection": 1})]
    cells, overall = tables_by_cell(trials, ["detection"])
    assert [c.cell for c in cells] == ["a", "b"]
    assert cells[0].overall.value == 1.0 and cells[1].overall.value == 0.0 and overall.trials == 3


def test_thesis_grid_and_cell_labels():
    assert len(THESIS_GRID) == 10
    assert cell_label(0.56, math.pi / 4) == "z=560 mm a=pi/4"
    assert cell_label(0.22, 3 * math.pi / 4) == "z=220 mm a=3pi/4"
    assert cell_label(None, None) == "all"
    assert allocate(250, 10) == [25] * 10 and sum(allocate(7, 3)) == 7


def _fill(store: RunStore, run_id: str, trials: list[tuple[str, dict, dict]]):
    store.create_run(run_id, "blackberry", "blackberry", len(trials))
    for i, (cell, pipe, graded) in enumerate(trials):
        tid = f"t{i}"
        store.start_target(run_id, tid, i, cell)
        for s, v in pipe.items():
            store.put_score(run_id, tid, s, v, "pipeline")
        for s, v in graded.items():
            store.put_score(run_id, tid, s, v, "graded")
        store.finish_target(run_id, tid, "picked")
    store.finish_run(run_id, "finished")


def test_store_is_wal_and_appends_survive_reopening(tmp_path):
    store = RunStore(tmp_path)
    store.create_run("r1", "blackberry", "blackberry", 1, {"label": "x"})
    store.append_step("r1", "b1", "approach", "complete", 2, 1, 0.5, "ok", {"T": [[1.0, 0.0], [0.0, 1.0]]})
    store.put_score("r1", "b1", "approach", 2)
    with pytest.raises(ValueError):
        store.put_score("r1", "b1", "approach", 3)
    with pytest.raises(ValueError):
        store.put_score("r1", "b1", "approach", 2, view="guess")
    # Another connection sees every committed append at once (nothing waits for a close).
    other = sqlite3.connect(store.path)
    assert other.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    assert other.execute("SELECT count(*) FROM steps").fetchone()[0] == 1
    other.close()
    again = RunStore(tmp_path)
    assert again.steps("r1")[0]["data"] == {"T": [[1.0, 0.0], [0.0, 1.0]]}
    assert again.recover_interrupted() == ["r1"]


def test_report_prints_both_views_beside_the_thesis_and_writes_a_png(tmp_path):
    store = RunStore(tmp_path)
    full = {s: 2 for s in BLACKBERRY_SUBTASKS}
    fail = {"detection": 2, "pose": 2, "approach": 0}
    _fill(store, "r1", [("z=560 mm a=0", full, full), ("z=560 mm a=0", fail, {**fail, "approach": 1}),
                        ("z=440 mm a=pi/2", full, {**full, "release": 0})])
    chart = tmp_path / "chart.png"
    text = build_report(store, ["r1"], chart=chart)
    assert "Pipeline's own view" in text and "Graded view" in text
    assert "z=560 mm a=0" in text and "z=440 mm a=pi/2" in text
    assert "thesis Table 8.1" in text and "15.7" in text and "[11.0-19.8]" in text
    pipe_overall = next(line for line in text.splitlines() if line.startswith("overall (relative %)"))
    assert pipe_overall.split()[-1] == "66.7"  # 2 of 3 picks
    assert chart.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(KeyError):
        build_report(store, ["nope"])


def test_format_table_marks_unreached_cells_with_a_dash():
    cells, overall = tables_by_cell([Trial("a", {"detection": 0, "pose": None})], ["detection", "pose"])
    text = format_table(cells, overall, ["detection", "pose"])
    assert " - " in text or text.rstrip().endswith("-")


def test_benchmark_loop_records_every_trial_and_formats_beside_table_8_1(tmp_path):
    store = RunStore(tmp_path)
    seen = []

    def run_trial(cell, trial):
        seen.append((cell.z_m, cell.alpha_rad, trial))
        if trial % 5 == 4:
            raise RuntimeError("twin hiccup")
        ok = trial % 2 == 0
        pipe = {s: 2 for s in BLACKBERRY_SUBTASKS} if ok else {"detection": 2, "pose": 2, "approach": 0}
        return TrialResult(pipe, {**pipe, "pose": 1})

    result = run_benchmark(run_trial, grid_cells("thesis"), 20, store)
    assert len(seen) == 20 and [s[2] for s in seen] == list(range(20))
    assert {(round(z, 3), round(a, 3)) for z, a, _ in seen} == {(z / 1000, round(a, 3)) for z, a in THESIS_GRID}
    assert len(store.group_runs(result.bench_id)) == 20 and len(result.failures) == 4
    _, overall = result.pipeline
    assert overall.trials == 20 and overall.overall.successes == 8  # even trials minus the raised ones
    md = bench_markdown(result, "test machine", "harvest bench --grid thesis --trials 20")
    assert "| **overall** |" in md and "15.7 [11.0-19.8]" in md and "98.4 [96.8-99.4]" in md
    assert "test machine" in md
    assert "Graded view" in build_report(store, [result.bench_id])


def test_orchestrator_trial_runner_runs_one_target_per_trial(tmp_path):
    from services.common.fakebus import FakeBus, FakeNetwork
    from services.integration.scripted import Script, ScriptedPeers, make_target
    from services.orchestrator.service import Orchestrator
    from services.orchestrator.settings import OrchestratorSettings

    net = FakeNetwork()
    script = Script()
    ScriptedPeers(net, script)
    placed = []

    def place(cell, trial):
        placed.append(trial)
        script.targets = [make_target(f"t{trial}", [0.25, 0, cell.z_m - 0.2]),
                          make_target(f"x{trial}", [0.3, 0.1, cell.z_m - 0.2])]

    orch = Orchestrator(FakeBus(net, "test", "orchestrator"), OrchestratorSettings(robot="test", data_dir=tmp_path),
                        grader=lambda rec: {"detection": 2, "pose": 2}).start()
    runner = orchestrator_trial_runner(orch, place)
    result = run_benchmark(runner, grid_cells("thesis")[:2], 4, orch.store)
    assert placed == [0, 1, 2, 3] and result.trials == 4
    assert result.pipeline[1].overall.successes == 4
    assert result.graded is not None and result.graded[1].row("detection").complete == 4
    runs = orch.store.runs(kind="bench-run")
    assert len(runs) == 4 and all(len(orch.store.targets(r.run_id)) == 1 for r in runs)


def test_chart_without_graded_view(tmp_path):
    cells, overall = tables_by_cell([Trial("a", {"detection": 2, "pose": 1})], ["detection", "pose"])
    assert write_chart(tmp_path / "c.png", overall, None, ["detection", "pose"]).stat().st_size > 1000


def test_cli_bench_dry_run_then_runs_and_report(tmp_path, capsys, monkeypatch):
    # The shipped settings, with crop profiles that do not pause before a retry: the scripted
    # trials retry four times, and the 0.5 s pauses only cost wall time here.
    monkeypatch.setenv("HARVEST_CROPS_DIR", str(crops_with(tmp_path / "crops", retry_backoff_s=0.0)))
    assert main(["bench", "--runner", "scripted", "--trials", "20", "--data-dir", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "dry run on scripted peers" in out and "thesis Table 8.1" in out
    bench_id = out.split("harvest report ")[1].split(")")[0]
    assert main(["runs", "--data-dir", str(tmp_path), "--kind", "trial", "--limit", "5"]) == 0
    assert "bench" in capsys.readouterr().out
    assert main(["report", bench_id, "--data-dir", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "20 trial(s)" in out and "chart:" in out
    assert main(["report", "nothing-here", "--data-dir", str(tmp_path)]) == 2
    cfg = tmp_path / "o.yaml"
    cfg.write_text("bench: {trial_runner: ''}\n")
    assert main(["bench", "--trials", "2", "--config", str(cfg), "--data-dir", str(tmp_path)]) == 2  # no runner
    cfg.write_text("bench: {cell: no/such/cell.yaml,"
                   " trial_runner: 'services.integration.grading:make_trial_runner'}\n")
    assert main(["bench", "--trials", "2", "--config", str(cfg), "--data-dir", str(tmp_path)]) == 2
    assert "cell file" in capsys.readouterr().err


def test_subtasks_the_grader_cannot_judge_are_left_out_not_failed(tmp_path):
    """Flowers: the twin grades detection, pose and approach but not the cut; the graded view
    must show the cut as not graded, and the overall from what was graded."""
    from services.orchestrator.report import format_views, write_chart
    from services.orchestrator.scoring import Trial, graded_tables, tables_by_cell

    subtasks = ["detection", "pose", "approach", "ingestion", "cut"]
    pipeline = [Trial("all", {s: 2 for s in subtasks}) for _ in range(3)]
    graded = [Trial("all", {"detection": 2, "pose": 2, "approach": 1}) for _ in range(3)]
    _, p_overall = tables_by_cell(pipeline, subtasks)
    g_cells, g_overall = graded_tables(graded, subtasks)
    assert [r.subtask for r in g_overall.rows] == ["detection", "pose", "approach"]
    assert g_overall.overall.value == 1.0
    text = format_views(p_overall, g_overall, subtasks)
    cut_line = next(line for line in text.splitlines() if line.startswith("cut"))
    assert cut_line.split()[3] == "-"
    assert write_chart(tmp_path / "c.png", p_overall, g_overall, subtasks).stat().st_size > 1000
    # "not reached" (None) is a judgement: an aborted attempt still fails the graded overall
    aborted = [Trial("all", {"detection": 2, "pose": 2, "approach": 2, "ingestion": None, "cut": None})]
    _, a_overall = graded_tables(aborted, subtasks)
    assert [r.subtask for r in a_overall.rows] == subtasks and a_overall.overall.value == 0.0
