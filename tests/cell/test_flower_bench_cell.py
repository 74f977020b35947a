"""``harvest bench --grid flowers`` end to end: the cell's services as processes, one trial on
the twin's flower bench, graded from its truth (the 150-trial figures are BENCHMARKS.md's)."""

from __future__ import annotations

import os
import re
import subprocess
import sys

import pytest

from tests.support.paths import ROOT


@pytest.mark.timeout(120)
def test_a_short_flower_bench_attempts_and_cuts_every_flower(tmp_path):
    env = {**os.environ, "HARVEST_DATA_DIR": str(tmp_path / "data"), "HARVEST_RESULTS_DIR": str(tmp_path / "results")}
    done = subprocess.run([sys.executable, "-m", "services.cli", "bench", "--grid", "flowers", "--trials", "1",
                           "--no-write"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=110)
    assert done.returncode == 0, done.stderr[-2000:]
    out = done.stdout
    # The flower research's figures stand beside the results, not the blackberry table.
    assert "Flower research's own figures" in out and "Table 8.1" not in out.split("Flower research")[0]
    cut = re.search(r"cut Complete or Partial in (\d+)/(\d+) attempted flowers; 1 trials", out)
    assert cut, out[-2000:]
    # The ideal twin: the marigold is attempted and cut (on failure, the bench's own report says why).
    assert cut.group(1) == cut.group(2) == "1", out[-3000:]
    assert not (tmp_path / "results").exists()  # --no-write
