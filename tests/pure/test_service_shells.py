"""The size rules of docs/architecture.md on the source: a service's ``service.py`` is wiring only
(about 150 lines at most), and no module of the orchestrator package grows past about 300 lines
(each owns one thing a newcomer reads top-down)."""

from __future__ import annotations

import pytest

from tests.support.paths import ROOT

#: Most lines a ``services/<name>/service.py`` may have: the bus to pure functions, nothing else.
SERVICE_SHELL_MAX_LINES = 150
#: Most lines an orchestrator module may have ("no file over ~300 lines": 10 % of slack for the
#: docstring a module carries).
ORCHESTRATOR_MODULE_MAX_LINES = 330


def _lines(path) -> int:
    return len(path.read_text(encoding="utf-8").splitlines())


@pytest.mark.parametrize("shell", sorted(p.relative_to(ROOT).as_posix() for p in ROOT.glob("services/*/service.py")))
def test_each_service_shell_is_wiring_sized(shell):
    assert _lines(ROOT / shell) <= SERVICE_SHELL_MAX_LINES, f"{shell}: move logic out to a pure module"


def test_no_orchestrator_module_outgrows_a_top_down_read():
    sizes = {p.name: _lines(p) for p in (ROOT / "services" / "orchestrator").glob("*.py")}
    assert len(sizes) > 10
    too_long = {name: n for name, n in sizes.items() if n > ORCHESTRATOR_MODULE_MAX_LINES}
    assert not too_long, f"split these along what they own: {too_long}"
