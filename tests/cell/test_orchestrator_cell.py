"""The cell as the demo and the benchmark start it, and the figures they report: private twin
device links per cell, the real-cell overhead per pick from the run records, per-trial timing."""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from services.integration.bench import trial_timing_line
from services.common.cell import CellProcesses
from services.orchestrator.records import RunStore
from services.orchestrator.overheads import pick_overhead_breakdown, pick_overheads_ms

ROOT = Path(__file__).resolve().parents[2]


def test_each_cell_gets_its_own_twin_device_links(tmp_path):
    """Two cells started from one checkout must not share run/twin/arm: the second twin would
    replace the links and two motion services would drive one simulated arm."""
    a = CellProcesses(ROOT / "deploy" / "cell" / "sim.yaml", log_dir=tmp_path / "a")
    b = CellProcesses(ROOT / "deploy" / "cell" / "sim.yaml", log_dir=tmp_path / "b")
    envs_a = {s.name: a._private_ports(s) for s in a.services}
    envs_b = {s.name: b._private_ports(s) for s in b.services}
    ports_a = (tmp_path / "a" / "data" / "run" / "twin").resolve()
    assert envs_a["twin"]["HARVEST_RUN_DIR"] == str(ports_a)
    assert envs_a["motion"]["HARVEST_PORT"] == str(ports_a / "arm")
    assert envs_a["gripper"]["HARVEST_DRIVER__PORT"] == str(ports_a / "board")
    assert envs_b["motion"]["HARVEST_PORT"] != envs_a["motion"]["HARVEST_PORT"]
    assert "HARVEST_RUN_DIR" not in envs_a["motion"]


def _step(store, run, target, step, data):
    store.append_step(run, target, step, "complete", 2, time.time_ns(), 0.0, "", data)


def test_pick_overhead_is_wall_time_minus_what_the_peers_report(tmp_path):
    store = RunStore(tmp_path)
    store.create_run("r1", "blackberry", "blackberry", 2)
    store.start_target("r1", "b1", 1)
    _step(store, "r1", "b1", "approach", {"plans": [{"planning_ms": 200.0}], "executions": [{"duration_s": 3.0}],
                                           "query_s": 3.25})
    _step(store, "r1", "b1", "recentre", {"perception_s": 0.15, "query_s": 0.16})  # the palm frame
    _step(store, "r1", "b1", "inflation", {"duration_s": 2.0})
    _step(store, "r1", "b1", "release", {"duration_s": 0.5})
    store.finish_target("r1", "b1", "picked")
    store.start_target("r1", "b2", 2)
    store.finish_target("r1", "b2", "failed", "unreachable")
    rows = {t.target_id: t for t in store.targets("r1")}
    wall_s = (rows["b1"].ended_ns - rows["b1"].started_ns) / 1e9
    got = pick_overheads_ms(store, "r1")
    assert len(got) == 1  # only picks count
    assert got[0] == pytest.approx(1000 * (wall_s - 5.85), abs=1e-6)
    split = pick_overhead_breakdown(store, "r1")[0]
    assert split.total_ms == pytest.approx(got[0]) and split.perception_ms == pytest.approx(150.0)
    assert split.orchestrator_ms == pytest.approx(1000 * (wall_s - 3.41), abs=1e-6)
    assert split.in_queries_ms == pytest.approx(split.total_ms - split.orchestrator_ms)


def test_trial_timing_line_reports_median_p95_and_n():
    line = trial_timing_line([float(x) for x in range(1, 21)])
    assert "median 10.5 s" in line and "p95 19.0 s" in line and "n = 20" in line
    assert "no trials" in trial_timing_line([])


def test_a_cell_files_own_device_links_are_left_alone(tmp_path):
    import yaml

    cell = yaml.safe_load((ROOT / "deploy" / "cell" / "sim.yaml").read_text())
    for svc in cell["services"]:
        if svc["name"] == "twin":
            svc["env"] = {"HARVEST_RUN_DIR": str(tmp_path / "mine")}
        elif svc["name"] == "motion":
            svc["env"] = {"HARVEST_PORT": str(tmp_path / "mine" / "arm")}
    path = tmp_path / "cell.yaml"
    path.write_text(yaml.safe_dump(cell))
    c = CellProcesses(path, log_dir=tmp_path / "logs")
    envs = {s.name: c._private_ports(s) for s in c.services}
    assert envs["twin"]["HARVEST_RUN_DIR"] == str(tmp_path / "mine")
    assert envs["motion"]["HARVEST_PORT"] == str(tmp_path / "mine" / "arm")
