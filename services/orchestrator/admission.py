"""Admission: whether a run may start now, and the bookkeeping of runs held in memory.

This module owns the rules a run request passes before anything is recorded or sent, in the order
a client can act on them: a crop this orchestrator loaded and a target count within the limit
(422), no e-stop commanded or latched by any device (409), every required service alive (503),
no device link still starting (503: a start-up, retry), every device link up as the devices
report it (409), no other run active (409). They are pure
functions of what the façade knows at that moment, so they can be read and tested apart from the
bus. It also makes the :class:`~services.orchestrator.models.Run` of an admitted request and
prunes ended runs from memory (older ones are read back from the store).
"""

from __future__ import annotations

import uuid
from typing import Iterable

from services.orchestrator.models import Run, RunRefused, RunRequest
from services.orchestrator.scoring import cell_label
from services.orchestrator.settings import OrchestratorSettings

#: Ended runs kept in memory for wait()/status(); older ones are read from the store.
KEEP_ENDED_RUNS = 16
#: Characters of a run id (hex of a random UUID): unique enough among one cell's runs.
RUN_ID_CHARS = 12


def check_admission(request: RunRequest, settings: OrchestratorSettings, *, estop_refusal: str | None,
                    missing: Iterable[str], links_down: Iterable[str], active: Run | None,
                    links_starting: Iterable[str] = ()) -> None:
    """Raise :class:`RunRefused` (with the HTTP-like code and the reason) when ``request`` may not
    start now; return quietly when it may. ``links_starting``: those of ``links_down`` that are
    down only because their device has not reported its first status yet."""
    crops = settings.crops
    if request.crop not in crops:
        raise RunRefused(f"unknown crop {request.crop!r} (known: {', '.join(sorted(crops))})", 422)
    if request.max_targets > settings.max_targets_limit:
        raise RunRefused(f"max_targets {request.max_targets} exceeds the limit {settings.max_targets_limit}", 422)
    if estop_refusal:
        raise RunRefused(estop_refusal, 409)
    missing = list(missing)
    if missing:
        raise RunRefused(f"required services not alive: {', '.join(missing)}", 503)
    links_down, starting = list(links_down), set(links_starting)
    if links_down and starting.issuperset(links_down):
        raise RunRefused(f"device link still starting: {'; '.join(links_down)}; retry in a moment", 503)
    if links_down:
        raise RunRefused(f"device link down: {'; '.join(links_down)}", 409)
    if active is not None:
        raise RunRefused(f"run {active.run_id} is active", 409, active.run_id)


def new_run(request: RunRequest, settings: OrchestratorSettings) -> Run:
    """The in-memory run of an admitted request (its grid cell labelled as the benchmark's)."""
    cell = request.options.cell
    return Run(uuid.uuid4().hex[:RUN_ID_CHARS], request, settings.crops[request.crop],
               cell_label(cell.z_m, cell.alpha_rad) if cell else "all")


def prune_ended(runs: dict[str, Run], keep: int) -> None:
    """Drop all but the newest ``keep`` ended runs from ``runs`` (insertion order is age), so a
    cell that runs for weeks, or a 250-trial bench, does not grow without bound."""
    ended = [rid for rid, r in runs.items() if r.done.is_set()]
    for rid in ended[: max(0, len(ended) - keep)]:
        del runs[rid]
