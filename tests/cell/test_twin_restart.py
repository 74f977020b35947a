"""Device links that recover without a restart by hand (issue 15, item 3): the whole simulated cell
as processes through the one cell launcher, one run picks, the twin (which serves the arm's and the
gripper board's pseudo-terminals) is SIGKILLed while the cell is idle, and while the links are down
``POST /runs`` is refused with 409 and the reason. The launcher then restarts the twin, which
rewrites the stable links under ``<data_dir>/run/twin``; motion reopens its arm port with backoff and
the gripper driver reconnects to the board, ``/health`` turns ok by itself and the next run picks.

The time from the twin's restart to ``/health`` ok is printed (and recorded as a fault figure when
``HARVEST_FAULT_FIGURES`` is set). The bounds are generous (a loaded 2-core machine), but the test
fails when the links never come back. The cell is the benchmark's accelerated one (arm at top
speed, board clock 4x): what is tested is the links' return, not how fast a pick moves. A recorded
figure comes from the board's own clock instead (its 1 s boot is part of the recovery)."""

from __future__ import annotations

import json
import os
import signal
import time
from pathlib import Path

import httpx
import pytest

from services.common.bus import Bus
from services.common.cell import CellProcesses
from services.integration.demo import _free_port, demo_env
from tests.support.cells import ACCELERATED, FULL_SPEED

REPO = Path(__file__).resolve().parents[2]
SIM_CELL = REPO / "deploy" / "cell" / "sim.yaml"
FIGURES = os.environ.get("HARVEST_FAULT_FIGURES", "")
#: The cell's environment: the accelerated cell, unless the recovery time is recorded as a figure.
CELL_ENV = FULL_SPEED if FIGURES else ACCELERATED

pytestmark = pytest.mark.timeout(240)
#: Cell start on a loaded 2-core machine (s): every service's token and the orchestrator's /health ok.
START_TIMEOUT_S = 90.0
#: One run of one target to its end (s): a blackberry pick is ~10 s of simulated motion and inflation.
RUN_TIMEOUT_S = 90.0
#: The killed twin's links must show as down within this (s): motion reads joints at 5 Hz and the
#: orchestrator counts a report older than 3 s as a link down (services/orchestrator/devices.py).
DOWN_TIMEOUT_S = 20.0
#: Twin restart -> /health ok (s): the twin's start (scene, renderer) plus motion's reopen backoff,
#: capped at 5 s (services/motion/drivers.py DriverTiming.reconnect_max_s), and the gripper's.
RECOVERY_TIMEOUT_S = 60.0
CROP = "blackberry"


def _health(http: httpx.Client) -> dict | None:
    try:
        return http.get("/health").json()
    except (httpx.TransportError, json.JSONDecodeError):
        return None


def _wait_health_ok(http: httpx.Client, procs: CellProcesses, timeout_s: float) -> float:
    """Seconds until /health is ok, polling the launcher meanwhile (it restarts crashed children)."""
    t0 = time.monotonic()
    last = None
    while time.monotonic() - t0 < timeout_s:
        procs.poll()
        last = _health(http)
        if last is not None and last["ok"]:
            return time.monotonic() - t0
        time.sleep(0.1)
    raise AssertionError(f"/health not ok {timeout_s:.0f} s on: {last}")


def _run_to_end(http: httpx.Client, procs: CellProcesses) -> dict:
    r = http.post("/runs", json={"crop": CROP, "max_targets": 1})
    assert r.status_code == 201, f"POST /runs: {r.status_code} {r.text}"
    run_id = r.json()["run_id"]
    deadline = time.monotonic() + RUN_TIMEOUT_S
    while time.monotonic() < deadline:
        procs.poll()
        status = http.get(f"/runs/{run_id}").json()
        if status["state"] not in ("running", "pending"):
            return status
        time.sleep(0.2)
    raise AssertionError(f"run {run_id} did not end in {RUN_TIMEOUT_S:.0f} s: {http.get(f'/runs/{run_id}').json()}")


def _picked(status: dict) -> list[str]:
    return [t["target_id"] for t in status["targets"] if t["outcome"] == "picked"]


def _tail(procs: CellProcesses, name: str, lines: int = 20) -> str:
    """The last link-related, warning and error lines of a service's log (a failure's evidence,
    without the waypoint chatter)."""
    try:
        text = (procs.log_dir / f"{name}.log").read_text(errors="replace")
    except OSError:
        return "(no log)"
    keep = [ln for ln in text.splitlines() if "link" in ln or "board" in ln or "WARNING" in ln or "ERROR" in ln]
    return "\n".join(keep[-lines:])


def test_twin_restarted_while_idle_the_links_return_and_the_next_run_picks(tmp_path):
    port = _free_port()
    procs = CellProcesses(SIM_CELL, env={**demo_env(CROP, port, tmp_path / "data"), **CELL_ENV},
                          log_dir=tmp_path / "logs")
    procs.start()
    bus = Bus.open(procs.bus_settings, robot=procs.robot, service="twinrestarttest")
    http = httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=10.0)
    try:
        monitor = bus.watch_alive()
        assert procs.wait_alive(monitor, START_TIMEOUT_S), "the cell did not come up"
        _wait_health_ok(http, procs, START_TIMEOUT_S)

        first = _run_to_end(http, procs)
        assert first["state"] == "finished" and _picked(first), f"the first run did not pick: {first}"

        pids = procs.sup.pids()
        twin_pid = pids["twin"]
        os.kill(twin_pid, signal.SIGKILL)
        # The launcher is not polled until the refusal is seen: the twin stays down meanwhile.
        deadline = time.monotonic() + DOWN_TIMEOUT_S
        health = _health(http)
        while time.monotonic() < deadline:
            health = _health(http)
            down = health["links_down"] if health else []
            if any(d.startswith("motion") for d in down) and any(d.startswith("gripper") for d in down):
                break
            time.sleep(0.1)
        else:
            raise AssertionError(f"the twin is dead but /health reports no link down for both devices: {health}")
        assert not health["ok"], health
        assert health["devices"]["motion"]["link_ok"] is False and health["devices"]["gripper"]["link_ok"] is False
        refused = http.post("/runs", json={"crop": CROP, "max_targets": 1})
        assert refused.status_code == 409, f"a run was not refused with a link down: {refused.status_code} {refused.text}"
        assert "device link down" in refused.text and "motion" in refused.text, refused.text

        # The launcher restarts the crashed twin (after its backoff); nothing else is touched.
        t_restart = None
        deadline = time.monotonic() + RECOVERY_TIMEOUT_S
        while t_restart is None and time.monotonic() < deadline:
            procs.poll()
            if procs.sup.pids()["twin"] not in (None, twin_pid):
                t_restart = time.monotonic()
            time.sleep(0.05)
        assert t_restart is not None, f"the launcher did not restart the twin:\n{_tail(procs, 'twin')}"
        try:
            recovery_s = _wait_health_ok(http, procs, RECOVERY_TIMEOUT_S)
        except AssertionError as exc:
            raise AssertionError(f"{exc}\n--- motion ---\n{_tail(procs, 'motion')}\n--- gripper ---\n"
                                 f"{_tail(procs, 'gripper')}") from None
        print(f"twin restart -> /health ok in {recovery_s:.2f} s ({'board clock 1x' if FIGURES else 'board clock 4x'})")
        if FIGURES:
            with open(FIGURES, "a") as f:
                f.write(json.dumps({"name": "twin_restart_to_health_ok", "value": recovery_s, "unit": "s",
                                    "note": "twin SIGKILLed while idle, restarted by the launcher -> /health ok"})
                        + "\n")

        after = procs.sup.pids()
        assert {k: v for k, v in after.items() if k != "twin"} == {k: v for k, v in pids.items() if k != "twin"}, \
            f"a service other than the twin was restarted: {pids} -> {after}"
        health = _health(http)
        assert health["links_down"] == [] and health["devices"]["motion"]["link_ok"], health

        second = _run_to_end(http, procs)
        assert second["state"] == "finished" and _picked(second), \
            f"the run after the twin's restart did not pick: {second}\n--- motion ---\n{_tail(procs, 'motion')}"
        assert procs.sup.pids() == after, "a service was restarted during the run after the twin's restart"
    finally:
        http.close()
        bus.close()
        procs.close()
