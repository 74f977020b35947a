"""Not performed is never Complete: scoring, tables, the console's rows and the twin grader's judges."""

from __future__ import annotations

import numpy as np

from schemas import Header
from schemas.twin import BerryTruth, StateChange, TubeRest, TwinTruth
from services.integration.grading import JUDGES, grade_from_truth
from services.integration.scripted import make_target
from services.orchestrator.report import format_table, format_views, markdown_views
from services.orchestrator.scoring import (NOT_PERFORMED, BLACKBERRY_SUBTASKS, Trial, score_table, trial_succeeded)
from services.orchestrator.service import AttemptRecord

NO_PALM = {"detection": 2, "pose": 2, "approach": 2, "recentre_detection": NOT_PERFORMED, "recentre": NOT_PERFORMED,
           "ingestion": 2, "grab": 2, "detach": 2, "dispose": 2, "release": 2}


def test_not_performed_is_neither_success_nor_failure_and_passes_the_chain_on():
    failed_ingestion = {**NO_PALM, "ingestion": 0, "grab": None, "detach": None, "dispose": None, "release": None}
    table = score_table([Trial("c", NO_PALM), Trial("c", failed_ingestion)], BLACKBERRY_SUBTASKS)
    rec = table.row("recentre")
    assert not rec.performed and rec.not_performed == 2 and rec.complete == 0
    ing = table.row("ingestion")
    assert ing.performed and (ing.relative.successes, ing.relative.trials) == (1, 2)  # relative to approach
    assert table.overall.successes == 1
    assert trial_succeeded(NO_PALM, BLACKBERRY_SUBTASKS)
    assert not trial_succeeded({s: NOT_PERFORMED for s in BLACKBERRY_SUBTASKS}, BLACKBERRY_SUBTASKS)


def test_every_table_prints_n_p_for_a_sub_task_not_performed():
    table = score_table([Trial("c", NO_PALM)], BLACKBERRY_SUBTASKS)
    grid = format_table([table], table, BLACKBERRY_SUBTASKS).splitlines()
    overall = next(ln for ln in grid if ln.startswith("overall (")).split()
    assert overall.count("n/p") == 2 and overall.count("100.0") == 9  # 8 sub-tasks and the OSR
    for text in (format_views(table, table, BLACKBERRY_SUBTASKS), markdown_views(table, table, BLACKBERRY_SUBTASKS)):
        rows = {ln.strip("| ").split()[0]: ln for ln in text.splitlines()[2:]}
        assert "n/p" in rows["recentre"] and "100.0" not in rows["recentre"]
        assert "n/p" not in rows["ingestion"] and "100.0" in rows["ingestion"]


def test_an_aborted_attempt_is_counted_as_stopped_in_counts_and_rates():
    aborted = {"detection": 2, "pose": 2, "approach": 2, "recentre_detection": NOT_PERFORMED,
               "recentre": NOT_PERFORMED}  # e-stop before ingestion was scored
    table = score_table([Trial("c", NO_PALM), Trial("c", aborted)], BLACKBERRY_SUBTASKS)
    ing = table.row("ingestion")
    assert ing.stopped == 1 and ing.complete == 1
    assert ing.relative.trials == ing.complete + ing.partial + ing.unsatisfactory + ing.stopped
    assert "1/0/0/1" in format_table([table], table, BLACKBERRY_SUBTASKS)


def _berry(state="on_bush", history=(), rests=()) -> BerryTruth:
    t = make_target("b1", [0.2, 0.0, 0.3])
    c = np.array([0.2, 0.0, 0.3])
    return BerryTruth(id="b1", state=state, T_base_target=t.T_base_target, centre=c, tip=c, stem_end=c,
                      axis=np.asarray(t.T_base_target)[:3, 2], ingestion="complete" if history else "",
                      history=[StateChange(t_s=float(i), state=s) for i, s in enumerate(history)],
                      tube_rests=[TubeRest(t_s=1.0, radial_m=r, axial_m=0.045, angle_rad=0.0) for r in rests])


def _grade(after: BerryTruth, palm: bool = False):
    target = make_target("t", [0.2, 0.0, 0.3])
    scores = {s: 2 for s in BLACKBERRY_SUBTASKS}
    record = AttemptRecord("r", "t", "blackberry", "blackberry", "all", target, "picked", "", scores, {}, 0, 0)
    truth = TwinTruth(header=Header(), scene_name="g", scene_kind="bush", scene_seed=0, trial=0, sim_time_s=1.0,
                      berries=[after])
    return grade_from_truth(record, {"b1": _berry()}, truth, palm)


def test_the_grader_judges_approach_from_where_the_tube_truly_stood():
    # The command was perfect, but the arm truly stopped 20 mm off the berry's axis: approach fails.
    assert _grade(_berry(rests=[0.02]))["approach"] == 0
    assert _grade(_berry(rests=[0.03, 0.004]))["approach"] == 2  # the pre-grasp rest, not the start pose
    grades = _grade(_berry("disposed", ["ingested", "grabbed", "detached", "disposed"], rests=[0.004]))
    assert grades["recentre"] == NOT_PERFORMED and grades["recentre_detection"] == NOT_PERFORMED
    assert grades["release"] == 2
    with_palm = _grade(_berry("disposed", ["ingested", "grabbed", "detached", "disposed"], rests=[0.01, 0.004]),
                       palm=True)
    assert with_palm["recentre"] == 2 and with_palm["recentre_detection"] == 2
    assert [name for name, _ in JUDGES][0] == "pose"


def test_a_field_report_names_what_the_twin_lacks_beside_each_sub_task_left_at_100_percent():
    from services.integration.bench import not_modelled_lines

    failed_grab = {**NO_PALM, "grab": 0, "detach": None, "dispose": None, "release": None}
    table = score_table([Trial("c", NO_PALM), Trial("c", failed_grab)], BLACKBERRY_SUBTASKS)
    lines = not_modelled_lines(table, list(BLACKBERRY_SUBTASKS))
    named = {ln.split()[1] for ln in lines if ln.startswith("- ")}
    assert "ingestion" in named and "approach" in named  # both at 100 % here
    assert "grab" not in named and "recentre" not in named  # failed once; not performed
    assert any("compliant pedicel" in ln for ln in lines if ln.startswith("- ingestion"))
    everything_failed = score_table([Trial("c", {**NO_PALM, "detection": 0, "pose": None, "approach": None,
                                                 "ingestion": None, "grab": None, "detach": None, "dispose": None,
                                                 "release": None})], BLACKBERRY_SUBTASKS)
    assert not_modelled_lines(everything_failed, list(BLACKBERRY_SUBTASKS)) == []
