"""Task-based reports from run records: the thesis-style table (per position and orientation
cell, relative percentages, overall success with 95 % Wilson intervals), a side-by-side of the
pipeline's own view and the graded view, and a PNG bar chart of absolute and relative scores."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

from services.orchestrator.records import RunStore
from services.orchestrator.scoring import (NOT_PERFORMED_TEXT, OVERALL_RULE, SUBTASK_HEADS, THESIS_TABLE_8_1, Rate,
                                           ScoreTable, SubtaskRow, Trial, graded_tables, subtasks_of, tables_by_cell)
from services.orchestrator.sequence import subtasks_for


@dataclass
class ReportData:
    """Trials of the selected runs in one view, and the sub-tasks they were scored on."""

    view: str
    trials: list[Trial]
    subtasks: list[str]
    run_ids: list[str]


def resolve_runs(store: RunStore, ids: Sequence[str]) -> list[str]:
    """Run ids from run ids or benchmark group ids (a group stands for all its trials)."""
    out: list[str] = []
    for i in ids:
        group = store.group_runs(i)
        if group:
            out.extend(group)
        elif store.run(i) is not None:
            out.append(i)
        else:
            raise KeyError(f"no run or benchmark {i!r} in {store.path}")
    return out


def load_trials(store: RunStore, run_ids: Sequence[str], view: str = "pipeline") -> ReportData:
    """Every target attempt of the runs as a trial (cell and scores), with the sub-tasks in the
    order of the sequences that ran, then any other sub-task a grader scored."""
    trials: list[Trial] = []
    order: list[str] = []
    for rid in run_ids:
        row = store.run(rid)
        if row is not None:
            order += [s for s in subtasks_for(row.sequence) if s not in order]
        scores = store.scores(rid, view)
        trials.extend(Trial(t.cell, scores.get(t.target_id, {})) for t in store.targets(rid))
    extra = [s for s in subtasks_of([t.scores for t in trials], order) if s not in order]
    return ReportData(view, trials, order + extra, list(run_ids))


def _pct(x: float) -> str:
    return "-" if math.isnan(x) else f"{100 * x:.1f}"


def _ci(low: float, high: float) -> str:
    return "-" if math.isnan(low) else f"[{100 * low:.1f}-{100 * high:.1f}]"


def rate_of(table: ScoreTable | None, subtask: str, absolute: bool = False) -> "Rate | str | None":
    """The sub-task's relative (or absolute) rate in ``table``, ``n/p`` when no trial performed it,
    None when the table does not score it; ``overall`` is the overall success rate."""
    if table is None or table.trials == 0:
        return None
    if subtask == "overall":
        return table.overall
    row: SubtaskRow | None = next((r for r in table.rows if r.subtask == subtask), None)
    if row is None:
        return None
    if not row.performed:
        return NOT_PERFORMED_TEXT
    return row.absolute if absolute else row.relative


def _rate_pct(rate: "Rate | str | None") -> str:
    return "-" if rate is None else rate if isinstance(rate, str) else _pct(rate.value)


def _rate_ci(rate: "Rate | str | None") -> str:
    return "-" if rate is None or isinstance(rate, str) else _ci(rate.low, rate.high)


def _rate_text(rate: "Rate | str | None") -> str:
    """``pct [low-high]``, ``n/p`` or "-"."""
    return "-" if rate is None else rate if isinstance(rate, str) else f"{_rate_pct(rate)} {_rate_ci(rate)}"


def _counts(row: SubtaskRow) -> str:
    """Complete/Partial/Unsatisfactory/stopped, and how many trials did not perform it."""
    text = f"{row.complete}/{row.partial}/{row.unsatisfactory}/{row.stopped}"
    return text + (f" +{row.not_performed} {NOT_PERFORMED_TEXT}" if row.not_performed else "")


#: The legend every report carries: how each view is judged and how overall success is counted.
LEGEND = ("Relative %: a sub-task's Complete + Partial over the previous performed sub-task's; counts are "
          "complete/partial/unsatisfactory/stopped (stopped: let through by the previous sub-task but aborted "
          "before scoring this one, counted as a failure). n/p: not performed (no in-palm camera: nothing "
          "re-centred). The graded view judges each sub-task from the twin's ground truth as it stood when that "
          "phase ended (detection, pose and approach against the berry on its stem; ingestion, grab, detach, "
          "dispose, release from the berry's state history); with an in-palm camera, re-centre detection and "
          "re-centre keep the pipeline's scores. " + OVERALL_RULE[0].upper() + OVERALL_RULE[1:] + ".")


def format_table(cells: list[ScoreTable], overall: ScoreTable, subtasks: Sequence[str], *, title: str = "",
                 reference: dict[str, tuple[float, float, float]] | None = None) -> str:
    """Thesis-style fixed-width table: relative % per cell and sub-task, OSR; then the overall
    relative %, absolute %, 95 % Wilson intervals and, if given, a reference row."""
    heads = ["cell", "n"] + [SUBTASK_HEADS.get(s, s) for s in subtasks] + ["OSR"]
    rows: list[list[str]] = []
    for t in cells:
        rows.append([t.cell, str(t.trials)] + [_rate_pct(rate_of(t, s)) for s in subtasks]
                    + [_pct(t.overall.value)])
    rows.append(["overall (relative %)", str(overall.trials)] + [_rate_pct(rate_of(overall, s)) for s in subtasks]
                + [_pct(overall.overall.value)])
    rows.append(["95% Wilson interval", ""] + [_rate_ci(rate_of(overall, s)) for s in subtasks]
                + [_ci(overall.overall.low, overall.overall.high)])
    rows.append(["absolute %", ""] + [_rate_pct(rate_of(overall, s, absolute=True)) for s in subtasks]
                + [_pct(overall.overall.value)])
    rows.append(["complete/partial/unsat/stopped", ""] + [_counts(overall.row(s)) for s in subtasks] + [""])
    if reference:
        rows.append(["thesis Table 8.1", "250"] + [f"{reference[s][0]:.1f}" if s in reference else "-"
                                                   for s in subtasks] + [f"{reference['overall'][0]:.1f}"])
        rows.append(["thesis 95% interval", ""] + [f"[{reference[s][1]:.1f}-{reference[s][2]:.1f}]"
                                                   if s in reference else "-" for s in subtasks]
                    + [f"[{reference['overall'][1]:.1f}-{reference['overall'][2]:.1f}]"])
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(heads)]
    line = "  ".join(h.ljust(w) if i == 0 else h.rjust(w) for i, (h, w) in enumerate(zip(heads, widths)))
    out = ([title] if title else []) + [line, "-" * len(line)]
    for r in rows:
        out.append("  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(r, widths))))
    return "\n".join(out)


def format_views(pipeline: ScoreTable, graded: ScoreTable | None, subtasks: Sequence[str],
                 reference: dict[str, tuple[float, float, float]] | None = None) -> str:
    """Overall relative % per sub-task: the pipeline's view beside the graded view (and the
    reference), each with its Wilson interval."""
    heads = ["sub-task", "pipeline %", "95% CI", "graded %", "95% CI"] + (["thesis %", "95% CI"] if reference else [])
    rows = []
    for s in list(subtasks) + ["overall"]:
        p, g = rate_of(pipeline, s), rate_of(graded, s)
        row = [s, _rate_pct(p), _rate_ci(p), _rate_pct(g), _rate_ci(g)]
        if reference:
            ref = reference.get(s)
            row += [f"{ref[0]:.1f}", f"[{ref[1]:.1f}-{ref[2]:.1f}]"] if ref else ["-", "-"]
        rows.append(row)
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(heads)]
    out = ["  ".join(h.ljust(w) for h, w in zip(heads, widths))]
    out.append("-" * len(out[0]))
    out += ["  ".join(c.ljust(w) for c, w in zip(r, widths)) for r in rows]
    return "\n".join(out)


def markdown_views(pipeline: ScoreTable, graded: ScoreTable | None, subtasks: Sequence[str],
                   reference: dict[str, tuple[float, float, float]] | None = THESIS_TABLE_8_1) -> str:
    """The same comparison as a Markdown table (for BENCHMARKS.md)."""
    heads = ["sub-task", "graded % [95% CI]", "pipeline % [95% CI]", "thesis Table 8.1 % [95% CI]"]
    lines = ["| " + " | ".join(heads) + " |", "|" + "---|" * len(heads)]
    for s in list(subtasks) + ["overall"]:
        p, g = rate_of(pipeline, s), rate_of(graded, s)
        ref = (reference or {}).get(s)
        cells = [f"**{s}**" if s == "overall" else s,
                 _rate_text(g), _rate_text(p),
                 f"{ref[0]:.1f} [{ref[1]:.1f}-{ref[2]:.1f}]" if ref else "-"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _chart_labels(source: ScoreTable, subtasks: Sequence[str]) -> tuple[dict[str, SubtaskRow], list[str]]:
    """The rows a chart draws (performed sub-tasks) and the x labels: a sub-task the grader cannot
    judge, or that was not performed, gets no bar and says so, rather than a zero or a full bar."""
    scored = {r.subtask: r for r in source.rows if r.performed}
    skipped = {r.subtask for r in source.rows if not r.performed}
    labels = [SUBTASK_HEADS.get(s, s) for s in subtasks]
    return scored, [lab if s in scored else f"{lab}\n({NOT_PERFORMED_TEXT})" if s in skipped else f"{lab}\n(not graded)"
                    for s, lab in zip(subtasks, labels)]


def _absolute_bars(ax, x, scored: dict[str, SubtaskRow], subtasks: Sequence[str]) -> None:
    """Stacked Complete / Partial / Unsatisfactory / stopped counts per sub-task."""
    import numpy as np

    bottom = np.zeros(len(subtasks))
    for field_name, label, colour in (("complete", "Complete (2)", "#2a9d8f"), ("partial", "Partial (1)", "#e9c46a"),
                                      ("unsatisfactory", "Unsatisfactory (0)", "#e76f51"),
                                      ("stopped", "stopped (aborted)", "#8d99ae")):
        counts = [getattr(scored[s], field_name) if s in scored else 0 for s in subtasks]
        ax.bar(x, counts, bottom=bottom, label=label, color=colour)
        bottom = bottom + np.asarray(counts, float)


def _relative_bars(ax, table: ScoreTable, subtasks: Sequence[str], offset: float, width: float, label: str,
                   colour: str) -> None:
    """Relative % bars of the sub-tasks ``table`` performed, shifted by ``offset``."""
    import numpy as np

    xs = [i for i, s in enumerate(subtasks) if not isinstance(rate_of(table, s), (str, type(None)))]
    values = [100 * np.nan_to_num(rate_of(table, subtasks[i]).value) for i in xs]
    ax.bar(np.asarray(xs, dtype=float) + offset, values, width, label=label, color=colour)


def write_chart(path: str | Path, pipeline: ScoreTable, graded: ScoreTable | None, subtasks: Sequence[str],
                title: str = "") -> Path:
    """PNG with (a) absolute counts Complete/Partial/Unsatisfactory per sub-task and (b) relative
    percentages, pipeline beside graded."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    x = np.arange(len(subtasks))
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(10, 7), constrained_layout=True)
    has_graded = graded is not None and graded.trials > 0
    source = graded if has_graded else pipeline
    scored, labels = _chart_labels(source, subtasks)
    _absolute_bars(ax1, x, scored, subtasks)
    ax1.set_xticks(x, labels)
    ax1.set_ylabel(f"trials (of {source.trials})")
    ax1.set_title(f"(a) absolute scores, {'graded' if has_graded else 'pipeline'} view")
    ax1.legend(loc="upper right", fontsize=8)
    width = 0.38
    _relative_bars(ax2, pipeline, subtasks, -width / 2, width, "pipeline view", "#264653")
    if has_graded:
        _relative_bars(ax2, graded, subtasks, width / 2, width, "graded view", "#f4a261")
    ax2.set_xticks(x, labels)
    ax2.set_ylim(0, 105)
    ax2.set_ylabel("% of previous step's complete + partial")
    ax2.set_title("(b) relative scores")
    ax2.legend(loc="lower left", fontsize=8)
    if title:
        fig.suptitle(title)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def build_report(store: RunStore, ids: Sequence[str], chart: str | Path | None = None,
                 reference: dict[str, tuple[float, float, float]] | None = None) -> str:
    """The full text report for runs or benchmark groups; writes the chart when a path is given."""
    run_ids = resolve_runs(store, ids)
    pipe = load_trials(store, run_ids, "pipeline")
    grad = load_trials(store, run_ids, "graded")
    subtasks = pipe.subtasks
    cells, overall = tables_by_cell(pipe.trials, subtasks)
    g_cells, g_overall = graded_tables(grad.trials, subtasks) or ([], None)
    flowers = "cut" in subtasks  # the flower sequence: its own reference, never Table 8.1
    ref = reference if reference is not None else (THESIS_TABLE_8_1 if "ingestion" in subtasks and not flowers else None)
    parts = [f"{len(run_ids)} run(s), {len(pipe.trials)} trial(s)", "",
             format_table(cells, overall, subtasks, title="Pipeline's own view (relative %)", reference=ref)]
    if g_overall is not None:
        parts += ["", format_table(g_cells, g_overall, [r.subtask for r in g_overall.rows], title="Graded view, from ground truth (relative %)",
                                   reference=ref)]
    else:
        parts += ["", "Graded view: no grades recorded (no grader was wired for these runs)."]
    parts += ["", "Side by side (overall, relative %):", format_views(overall, g_overall, subtasks, ref), "",
              LEGEND]
    if flowers:
        from services.orchestrator.flower_reference import GRADED_LEGEND, format_reference

        parts += ["", format_reference(subtasks), "", GRADED_LEGEND]
    if chart is not None:
        parts += ["", f"chart: {write_chart(chart, overall, g_overall, subtasks, ', '.join(ids)[:80])}"]
    return "\n".join(parts)
