"""What cell tests share about how the simulated cell is run."""

from __future__ import annotations

import yaml

from tests.support.paths import ROOT

#: Environment for a cell whose arm runs at its top speed (motion's ``speed_fraction`` 1.0) where a
#: test is about records, recovery or restarts and not about the speed fraction: every pick takes
#: some 40 % less wall time. The shipped 30 % is what the demo and the console tests run.
FULL_SPEED = {"HARVEST_SPEED_FRACTION": "1.0"}

#: The benchmark's accelerated cell (``bench.cell_env`` in deploy/config/orchestrator.yaml, read
#: from there so the two never drift): the arm at its top speed, its arrival polled every 10 ms,
#: and the board twin's clock 4x faster (pressure rises in ~0.5 s instead of ~2 s). For tests about
#: records, recovery and restarts, where neither the arm's speed nor the board's timing is what
#: is checked; the twin's outcomes do not depend on either (the 250-trial benchmark runs so).
ACCELERATED: dict[str, str] = {
    str(k): str(v)
    for k, v in yaml.safe_load((ROOT / "deploy" / "config" / "orchestrator.yaml").read_text())["bench"]["cell_env"].items()
}
