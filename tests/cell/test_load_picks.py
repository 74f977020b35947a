"""Pick cycles in the twin (services/integration/soak.py --picks, with a few cycles): the whole cell as
processes, one run per cycle; every record is complete and every grab follows its own approach
and ingestion; no service restarts."""

from __future__ import annotations

import os

import pytest

from services.integration.soak import format_picks, run_pick_cycles
from tests.support.cells import ACCELERATED

#: Two cycles: the second shows nothing of the first (scene, arm, gripper, record) leaks into it.
CYCLES = int(os.environ.get("HARVEST_PICK_CYCLES", "2"))


@pytest.mark.timeout(300)
def test_pick_cycles_leave_complete_ordered_records(capsys, monkeypatch):
    # The benchmark's accelerated cell: records and ordering are checked, not the pick's pace.
    for name, value in ACCELERATED.items():  # the cell's processes inherit this environment
        monkeypatch.setenv(name, value)
    r = run_pick_cycles(CYCLES)
    with capsys.disabled():
        print("\n" + format_picks(r, "this machine"))
    assert r["runs"] == CYCLES, r
    assert r["problems"] == [], r["problems"]
    assert set(r["states"]) <= {"finished"}, r["states"]  # no abort: the cell stays whole
    assert not r["restarted"], r["restarted"]
