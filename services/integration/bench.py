"""``harvest bench``: the thesis's task-based protocol (Table 8.1 grid), trial by trial.

The loop is independent of what runs a trial: it calls ``run_trial(cell, trial) -> TrialResult``
for each trial, records both views of the scores (trial runs of kind ``trial`` grouped under one
benchmark id), shows progress, and formats the table beside the thesis's figures.

Wiring a runner: a ``module:factory`` (``bench.trial_runner`` in the orchestrator config or
``--runner``) where ``factory(settings) -> TrialRunner``; the runner may have a ``close()``. For
the twin, :func:`orchestrator_trial_runner` turns an :class:`Orchestrator` and a
``place(cell, trial)`` function (put the item at the cell in the scene) into a runner.
"""

from __future__ import annotations

import importlib
import math
import random
import statistics
import sys
import time
import uuid
from pathlib import Path
from dataclasses import dataclass, field
from typing import Callable, Mapping, Protocol, Sequence, TextIO

from services.orchestrator.records import RunStore
from services.orchestrator.report import rate_of
from services.orchestrator.scoring import (THESIS_GRID, THESIS_TABLE_8_1, ScoreTable, Trial, cell_label, graded_tables,
                                           tables_by_cell, trial_succeeded)
from services.orchestrator.sequence import subtasks_for
from services.orchestrator.service import GridCell, Orchestrator, RunOptions, RunRequest

GRIDS: dict[str, tuple[tuple[float, float], ...]] = {"thesis": THESIS_GRID}


@dataclass
class TrialResult:
    """One trial's sub-task scores: the pipeline's own view and (when a grader ran) the graded
    view; ``run_id`` of the orchestrator run behind it, if any."""

    pipeline: Mapping[str, int | None]
    graded: Mapping[str, int | None] | None = None
    run_id: str = ""
    detail: str = ""


TrialRunner = Callable[[GridCell, int], TrialResult]


class ClosableRunner(Protocol):
    def __call__(self, cell: GridCell, trial: int) -> TrialResult: ...
    def close(self) -> None: ...


def profile_env(name_or_path: str):
    """The cell environment that puts the twin on an error profile, and the profile (read here
    so that a bad file fails before any process starts)."""
    from services.twin.errors import load_profile

    profile = load_profile(name_or_path)
    return {"HARVEST_ERROR_PROFILE": str(Path(profile.path).resolve())}, profile


def grid_cells(name: str) -> list[GridCell]:
    """The cells of a named grid: heights in metres, tilts in radians (the flower grid, species x
    position x tilt, is :func:`services.integration.flower_bench.flower_cells`)."""
    try:
        grid = GRIDS[name]
    except KeyError:
        raise ValueError(f"unknown grid {name!r} (known: {', '.join(GRIDS)})") from None
    return [GridCell(z_m=z_mm / 1000.0, alpha_rad=a) for z_mm, a in grid]


def bench_cell_label(cell) -> str:
    """A benchmark cell's name: its own ``label`` (a flower cell) or the grid cell's height and tilt."""
    label = getattr(cell, "label", None)
    return label if isinstance(label, str) else cell_label(cell.z_m, cell.alpha_rad)


def as_grid_cell(cell) -> GridCell:
    """The cell as a run's options hold it: a :class:`GridCell`, or a richer cell's ``grid_cell``."""
    return cell if isinstance(cell, GridCell) else cell.grid_cell


def allocate(trials: int, cells: int) -> list[int]:
    """Trials per cell, as even as possible (the first cells take the remainder)."""
    base, extra = divmod(trials, cells)
    return [base + (1 if i < extra else 0) for i in range(cells)]


class Progress:
    """A one-line progress bar on a terminal; a line every 10 % otherwise."""

    def __init__(self, total: int, stream: TextIO = sys.stderr, width: int = 30):
        self.total, self.stream, self.width = total, stream, width
        self.t0 = time.monotonic()
        self._last_decile = -1
        self.tty = hasattr(stream, "isatty") and stream.isatty()

    def update(self, done: int, note: str = "") -> None:
        elapsed = time.monotonic() - self.t0
        eta = elapsed / done * (self.total - done) if done else 0.0
        filled = int(self.width * done / max(self.total, 1))
        text = (f"[{'#' * filled}{'.' * (self.width - filled)}] {done}/{self.total} "
                f"{elapsed:5.0f} s elapsed, eta {eta:4.0f} s {note}")
        if self.tty:
            self.stream.write("\r" + text[:160].ljust(160))
            if done >= self.total:
                self.stream.write("\n")
        else:
            decile = int(10 * done / max(self.total, 1))
            if decile != self._last_decile:
                self._last_decile = decile
                self.stream.write(text + "\n")
        self.stream.flush()


@dataclass
class BenchResult:
    bench_id: str
    crop: str
    trials: int
    wall_s: float
    subtasks: list[str]
    pipeline: tuple[list[ScoreTable], ScoreTable]
    graded: tuple[list[ScoreTable], ScoreTable] | None
    runner: str = ""
    failures: list[str] = field(default_factory=list)
    #: Wall time of each trial (seconds), placing the item included.
    trial_s: list[float] = field(default_factory=list)
    #: Each trial's pipeline and graded scores (None: no grader ran) and outcome, in trial order.
    pipeline_scores: list[dict] = field(default_factory=list)
    graded_scores: list[dict | None] = field(default_factory=list)
    details: list[str] = field(default_factory=list)
    #: Each trial's orchestrator run ("" where none ran).
    run_ids: list[str] = field(default_factory=list)


def run_benchmark(run_trial: TrialRunner, cells: Sequence, trials: int, store: RunStore, *,
                  crop: str = "blackberry", sequence: str = "blackberry", runner_name: str = "",
                  progress: Progress | None = None) -> BenchResult:
    """Run ``trials`` trials spread evenly over ``cells`` (cell by cell, as on a real bench) and
    record each as it ends. A trial whose runner raises scores nothing reached and is noted.
    ``cells``: :class:`GridCell` or any cell with a ``label`` and a ``grid_cell`` (a flower cell)."""
    bench_id = "bench" + uuid.uuid4().hex[:10]
    subtasks = list(subtasks_for(sequence))
    t0 = time.monotonic()
    done = 0
    failures: list[str] = []
    trial_s: list[float] = []
    pipe_trials: list[Trial] = []
    graded_trials: list[Trial] = []
    per_trial: list[TrialResult] = []
    for cell, count in zip(cells, allocate(trials, len(cells))):
        label = bench_cell_label(cell)
        for _ in range(count):
            t_trial = time.monotonic()
            try:
                result = run_trial(cell, done)
            except Exception as exc:  # noqa: BLE001 - one broken trial is recorded, the bench goes on
                result = TrialResult({}, None, detail=f"trial failed: {type(exc).__name__}: {exc}")
                failures.append(f"trial {done} ({label}): {type(exc).__name__}: {exc}")
            trial_s.append(time.monotonic() - t_trial)
            _record_trial(store, bench_id, done, crop, sequence, cell, label, result, runner_name)
            per_trial.append(result)
            pipe_trials.append(Trial(label, dict(result.pipeline)))
            if result.graded is not None:
                graded_trials.append(Trial(label, dict(result.graded)))
            done += 1
            if progress:
                progress.update(done, label)
    wall = time.monotonic() - t0
    return BenchResult(bench_id, crop, done, wall, subtasks, tables_by_cell(pipe_trials, subtasks),
                       graded_tables(graded_trials, subtasks), runner_name, failures,
                       trial_s, [dict(r.pipeline) for r in per_trial],
                       [None if r.graded is None else dict(r.graded) for r in per_trial],
                       [r.detail for r in per_trial], [r.run_id for r in per_trial])


def _record_trial(store: RunStore, bench_id: str, i: int, crop: str, sequence: str, cell, label: str,
                  result: TrialResult, runner: str) -> None:
    run_id = f"{bench_id}-{i:04d}"
    options = {"cell": cell.model_dump(), "trial": i, "runner": runner, "source_run": result.run_id,
               "detail": result.detail}
    store.create_run(run_id, crop, sequence, 1, options, kind="trial", group_id=bench_id)
    target = f"trial-{i:04d}"
    store.start_target(run_id, target, 1, label)
    for subtask, score in result.pipeline.items():
        store.put_score(run_id, target, subtask, score, "pipeline")
    for subtask, score in (result.graded or {}).items():
        store.put_score(run_id, target, subtask, score, "graded")
    ok = trial_succeeded(result.pipeline, subtasks_for(sequence))
    store.finish_target(run_id, target, "picked" if ok else "failed", result.detail)
    store.finish_run(run_id, "finished", result.detail)


def bench_markdown(result: BenchResult, machine: str, command: str, notes: str = "",
                   profile_name: str = "ideal") -> str:
    """The ``harvest`` section of BENCHMARKS.md: per-sub-task relative rates with Wilson
    intervals, graded and pipeline views, beside the thesis's Table 8.1."""
    from services.orchestrator.report import LEGEND, markdown_views

    _, pipe = result.pipeline
    graded = result.graded[1] if result.graded else None
    lines = [
        "## Task-based benchmark (thesis Table 8.1 protocol)",
        "",
        f"`{command}` — {result.trials} trials over {len(result.pipeline[0])} cells, runner `{result.runner}`, "
        f"{result.wall_s:.0f} s wall, benchmark id `{result.bench_id}`. Machine: {machine}.",
        "",
        (trial_timing_line(result.trial_s) + (" " + notes if notes else "")),
        "",
        LEGEND + " 95 % Wilson intervals. The pipeline view is what the orchestrator concluded itself.",
        "",
        markdown_views(pipe, graded, result.subtasks, THESIS_TABLE_8_1),
        "",
        "Per cell (graded view when present, relative %):",
        "",
    ]
    cells = (result.graded or result.pipeline)[0]
    heads = ["cell", "n"] + result.subtasks + ["OSR"]
    lines += ["| " + " | ".join(heads) + " |", "|" + "---|" * len(heads)]
    for t in cells:
        vals = [cell_pct(t, s) for s in result.subtasks] + [cell_pct(t, "overall")]
        lines.append("| " + " | ".join([t.cell, str(t.trials)] + vals) + " |")
    if result.failures:
        lines += ["", f"{len(result.failures)} trial(s) raised: " + "; ".join(result.failures[:5])]
    if profile_name != "ideal":
        lines += not_modelled_lines(graded or pipe, result.subtasks)
    return "\n".join(lines)


def not_modelled_lines(overall: ScoreTable, subtasks: list[str]) -> list[str]:
    """For each sub-task still at 100 % (relative) on an error profile, the physical effect the
    twin lacks that would fail it (:data:`services.twin.errors.NOT_MODELLED`), as report lines."""
    from services.twin.errors import NOT_MODELLED

    out = []
    for s in subtasks:
        rate = overall.relative(s)
        if rate is not None and rate.trials and rate.successes == rate.trials:
            why = NOT_MODELLED.get(s)
            out.append(f"- {s} at 100 %: " + (f"the twin does not model {why}." if why else
                                              "no missing effect that would fail it is known."))
    return ["", "Sub-tasks this profile leaves at 100 %, and what the twin lacks that would fail them:", ""] + out \
        if out else []


def cell_pct(table: ScoreTable, subtask: str) -> str:
    """A cell's relative % of a sub-task as a whole number, ``n/p`` or "-" (not scored)."""
    rate = rate_of(table, subtask)
    if rate is None or isinstance(rate, str):
        return rate or "-"
    return "-" if math.isnan(rate.value) else f"{100 * rate.value:.0f}"


def trial_timing_line(trial_s: Sequence[float]) -> str:
    """Per-trial wall time (seconds): median, p95 and n, as one Markdown sentence."""
    if not trial_s:
        return "Per-trial wall time: no trials."
    xs = sorted(trial_s)
    median = statistics.median(xs)
    p95 = xs[min(len(xs) - 1, math.ceil(0.95 * len(xs)) - 1)]
    return (f"Per-trial wall time (placing the berry and the whole run): median {median:.1f} s, "
            f"p95 {p95:.1f} s, n = {len(xs)}.")


def load_runner(spec: str, settings) -> TrialRunner:
    """Import ``module:factory`` and build the runner: ``factory(settings) -> TrialRunner``."""
    module, _, name = spec.partition(":")
    if not module or not name:
        raise ValueError(f"trial runner {spec!r} must look like 'package.module:factory'")
    return getattr(importlib.import_module(module), name)(settings)


def orchestrator_trial_runner(orch: Orchestrator, place: Callable[[GridCell, int], None],
                              crop: str | Callable[[object], str] = "blackberry",
                              *, run_kind: str = "bench-run", home_at_end: bool | None = None) -> TrialRunner:
    """A runner that puts the item at the cell (``place``), runs one single-target harvest run
    synchronously, and returns the last attempt's pipeline scores and the grader's scores (the item's fate
    after any retries).
    ``home_at_end`` overrides the orchestrator's setting for these runs (False: a trial after a
    pick starts where the discard left the arm, as the next pick of a harvest does; a failed
    attempt still sends the arm home). ``crop``: a crop name, or the crop of a cell (a flower
    cell's species)."""

    def run_trial(cell, trial: int) -> TrialResult:
        place(cell, trial)
        summary = orch.run_sync(RunRequest(crop=crop(cell) if callable(crop) else crop, max_targets=1,
                                           options=RunOptions(cell=as_grid_cell(cell), label=f"trial {trial}",
                                                              home_at_end=home_at_end)), kind=run_kind)
        if not summary.attempts:
            return TrialResult({}, None, summary.run_id, f"{summary.state}: {summary.reason}")
        # A trial is one item: with retries, the item's fate is its last attempt's (each attempt is
        # still in the run's record, scored on its own); the outcome says how many there were.
        last = summary.attempts[-1]
        graded = orch.store.scores(summary.run_id, "graded").get(last.target_id)
        tries = f" (attempt {len(summary.attempts)})" if len(summary.attempts) > 1 else ""
        return TrialResult(last.scores, graded if orch.grader is not None else None, summary.run_id,
                           (f"{last.outcome}: {last.reason}" if last.reason else last.outcome) + tries)

    return run_trial


def scripted_runner(settings, *, failure_rate: float = 0.05, seed: int = 0) -> ClosableRunner:
    """A dry run of the benchmark plumbing: the real :class:`Orchestrator` on the in-memory bus
    against :mod:`scripted peers <services.integration.scripted>` that refuse a plan, stop an
    execution short or fault the gripper at random (``failure_rate`` per query). It exercises
    the loop, the records and the table; it measures nothing about harvesting."""
    import tempfile

    from services.common.fakebus import FakeBus, FakeNetwork
    from services.integration.scripted import Script, ScriptedPeers, make_target

    rng = random.Random(seed)
    net = FakeNetwork()
    script = Script()
    ScriptedPeers(net, script, robot=settings.robot, camera=settings.camera)
    tmp = tempfile.TemporaryDirectory(prefix="harvest-dry-")
    orch = Orchestrator(FakeBus(net, settings.robot, "orchestrator"),
                        settings.model_copy(update={"data_dir": tmp.name, "palm_camera": None})).start()

    def place(cell: GridCell, trial: int) -> None:
        fail = lambda: rng.random() < failure_rate  # noqa: E731
        script.targets = [make_target(f"t{trial}", [0.25, 0.0, cell.z_m - 0.2],
                                      confidence=0.3 if fail() else 0.95)]
        script.plan_refusals = {k: "scripted refusal" for k in ("approach", "ingestion", "detach") if fail()}
        script.execute_short = {k: 3 for k in ("approach", "ingestion", "discard") if fail()}
        script.gripper_faults = {"inflate": "no_pressure_rise"} if fail() else {}

    runner = orchestrator_trial_runner(orch, place)

    class _Runner:
        def __call__(self, cell: GridCell, trial: int) -> TrialResult:
            return runner(cell, trial)

        def close(self) -> None:
            orch.close()
            orch.store.close()
            tmp.cleanup()

    return _Runner()


# -- the stack in a cell, open loop, and robustness sweeps ------------------------------------------
#: What ``--open-loop`` switches off: the stack as the thesis's cell ran it.
OPEN_LOOP_FEATURES = ("re-centre correction (palm camera)", "retries", "step verification")

#: The scales of a sweep: 0 to 2x the field value in 5 steps.
SWEEP_SCALES: tuple[float, ...] = (0.0, 0.5, 1.0, 1.5, 2.0)


def open_loop_settings(settings):
    """The orchestrator settings with every closed-loop feature off (:data:`OPEN_LOOP_FEATURES`)."""
    return settings.model_copy(update={"palm_camera": None, "closed_loop": False})


def scaled_profile_file(profile, parameter: str, factor: float, directory: Path) -> Path:
    """Write ``profile`` with ``parameter`` scaled by ``factor`` as a profile file under
    ``directory`` (the twin reads its profile from a file when it starts); returns its path."""
    import yaml

    scaled = profile.scaled(parameter, factor)
    data = {"name": scaled.name, "parameters": {
        p.name: {"value": p.value, "unit": p.unit, "source": p.source} for p in scaled.parameters.values()}}
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / f"{profile.name}-{parameter}-x{factor:g}.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def run_in_cell(settings, spec: str, cell_file: str, env: Mapping[str, str], cells: Sequence[GridCell], trials: int,
                store: RunStore, *, crop: str, sequence: str, dry: bool = False,
                dry_failure_rate: float = 0.05) -> BenchResult:
    """Start the cell's services (all but the orchestrator) with ``env`` when ``cell_file`` is
    given, build the trial runner ``spec`` and run the benchmark; the cell stops afterwards."""
    from services.common.cell import CellProcesses
    from services.common.paths import resolve_path

    cell = None
    try:
        if cell_file:
            cell = CellProcesses(resolve_path(cell_file), data_dir=settings.data_dir, exclude=("orchestrator",),
                                 env=dict(env),
                                 log_dir=settings.data_dir / "logs" / f"bench-{time.strftime('%Y%m%d-%H%M%S')}")
            print(f"starting {', '.join(cell.names)} from {cell.path} (router {cell.endpoint})", file=sys.stderr)
            cell.start()
            settings = settings.model_copy(update={"robot": cell.robot, "bus": cell.bus_settings})
        runner = scripted_runner(settings, failure_rate=dry_failure_rate) if dry else load_runner(spec, settings)
        try:
            return run_benchmark(runner, cells, trials, store, crop=crop, sequence=sequence, runner_name=spec,
                                 progress=Progress(trials))
        finally:
            close = getattr(runner, "close", None)
            if close:
                close()
    finally:
        if cell is not None:
            cell.close()


def view_rates(result: BenchResult) -> dict[str, float]:
    """Relative rate (0..1, nan when not performed or not reached) of each sub-task and
    ``overall`` in the result's graded view (the pipeline view when no grader ran)."""
    _, overall = result.graded or result.pipeline
    out: dict[str, float] = {}
    for name in list(result.subtasks) + ["overall"]:
        rate = rate_of(overall, name)
        out[name] = math.nan if rate is None or isinstance(rate, str) else rate.value
    return out


def sweep_chart(path: Path, parameter: str, unit: str, field_value: float,
                points: Sequence[tuple[float, BenchResult]]) -> Path:
    """A PNG of overall success and each sub-task's relative rate (%) against the scale of one
    error source (0..2x its field value); a sub-task not performed leaves a gap."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scales = [s for s, _ in points]
    rates = [view_rates(r) for _, r in points]
    fig, ax = plt.subplots(figsize=(8, 5))
    for name in list(points[0][1].subtasks) + ["overall"]:
        ys = [100 * r[name] for r in rates]
        ax.plot(scales, ys, marker="o", label=name, linewidth=3 if name == "overall" else 1.2,
                color="black" if name == "overall" else None)
    ax.set_xlabel(f"{parameter} scale (1 = field value {field_value:g} {unit})")
    ax.set_ylabel("relative success %")
    ax.set_ylim(-2, 102)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=2, loc="lower left")
    ax.set_title(f"Robustness to {parameter} ({points[0][1].trials} trials per point)")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def sweep_markdown(parameter: str, unit: str, field_value: float, points: Sequence[tuple[float, BenchResult]],
                   chart: Path | None, machine: str, command: str, profile_note: str) -> str:
    """The sweep's section: one row per scale, relative % per sub-task (``n/p`` not performed)."""
    subtasks = list(points[0][1].subtasks)
    heads = ["scale", f"{parameter} ({unit})", "n"] + subtasks + ["overall"]
    lines = [f"## Robustness sweep: {parameter}", "",
             f"`{command}` — {len(points)} points, {points[0][1].trials} trials each. Machine: {machine}. "
             f"{profile_note}", ""]
    if chart is not None:
        lines += [f"![{parameter} sweep]({chart.as_posix()})", ""]
    lines += ["| " + " | ".join(heads) + " |", "|" + "---|" * len(heads)]
    for scale, result in points:
        _, overall = result.graded or result.pipeline
        vals = [cell_pct(overall, s) for s in subtasks + ["overall"]]
        lines.append("| " + " | ".join([f"{scale:g}", f"{scale * field_value:.3g}", str(result.trials)] + vals) + " |")
    return "\n".join(lines)


def side_by_side_markdown(store: RunStore, columns: Sequence[tuple[str, str]],
                          reference: Mapping[str, tuple[float, float, float]] | None = THESIS_TABLE_8_1) -> str:
    """One table of benchmarks side by side: per sub-task the graded view's relative % and 95 %
    Wilson interval of each ``(label, benchmark id)`` (pipeline view where nothing was graded),
    ``n/p`` where not performed, and the thesis's Table 8.1 figure."""
    from services.orchestrator.report import _rate_text, load_trials, resolve_runs

    tables, subtasks = [], []
    for _, bench_id in columns:
        runs = resolve_runs(store, [bench_id])
        data = load_trials(store, runs, "graded")
        if not any(t.scores for t in data.trials):
            data = load_trials(store, runs, "pipeline")
        subtasks = subtasks or list(data.subtasks)
        tables.append(tables_by_cell(data.trials, subtasks)[1])
    heads = ["sub-task"] + [f"{label} % [95% CI]" for label, _ in columns] + (["thesis % [95% CI]"] if reference else [])
    lines = ["| " + " | ".join(heads) + " |", "|" + "---|" * len(heads)]
    for name in subtasks + ["overall"]:
        row = [f"**{name}**" if name == "overall" else name] + [_rate_text(rate_of(t, name)) for t in tables]
        if reference:
            ref = reference.get(name)
            row.append(f"{ref[0]:.1f} [{ref[1]:.1f}-{ref[2]:.1f}]" if ref else "-")
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines)
