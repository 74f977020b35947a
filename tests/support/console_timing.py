"""Page-versus-truth timing for the console's browser tests: when did the arm really stop (the
twin's truth, asked back to back from a thread) and when did the page say so.

The truth is a query, so the instant the arm stopped is known only to lie between two answers:
the last that said it moved and the first after it that said it was still (their stamps are the
twin's wall clock when it answered; the browser's ``Date.now()`` is the same machine's clock).
:class:`TruthWatch` keeps every answer; :func:`stop_bracket` finds that pair.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

import numpy as np

from services.common.bus import QueryFailed


#: Least time (s) between two truth queries: the resolution stays near the query's own round trip
#: (a few ms to tens of ms on a loaded machine) without the watch hammering the twin.
TRUTH_PERIOD_S = 0.005


class TruthWatch:
    """Asks the twin's truth (``truth()``, returning a TwinTruth) every ``TRUTH_PERIOD_S`` or as
    fast as it answers, from a thread, keeping (stamp s, arm_moving) of every answer, while used
    as a context manager."""

    def __init__(self, truth):
        self._truth = truth
        self.samples: list[tuple[float, bool]] = []
        self.failures = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="truth-watch", daemon=True)

    def _loop(self) -> None:
        while not self._stop.wait(TRUTH_PERIOD_S):
            try:
                t = self._truth()
            except QueryFailed:
                self.failures += 1
                continue
            self.samples.append((t.header.stamp_ns / 1e9, bool(t.arm_moving)))

    def __enter__(self) -> "TruthWatch":
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)


class JointStateLog:
    """Every joint state the motion service publishes, as (its stamp s, moving), from a
    subscription on ``bus``: where motion's own "stopped" falls between the truth and the page."""

    def __init__(self, bus):
        from schemas import JointState

        self.states: list[tuple[float, bool]] = []
        bus.subscribe(bus.keys.joint_states(), JointState,
                      lambda m: self.states.append((m.header.stamp_ns / 1e9, bool(m.moving))))

    def first_still_after(self, after_s: float) -> float | None:
        """The stamp (s) of the first state after ``after_s`` that says the arm is still."""
        return next((t for t, moving in list(self.states) if t > after_s and not moving), None)


@dataclass(frozen=True)
class StopBracket:
    """The arm's stop between ``moving_s`` (the last answer saying it moved) and ``still_s`` (the
    first answer after it saying it was still), wall-clock seconds."""

    moving_s: float
    still_s: float


def stop_bracket(samples: list[tuple[float, bool]], after_s: float) -> StopBracket | str:
    """The last moving-to-still change among ``samples`` (stamp s, moving), if the arm moved after
    ``after_s`` (s) and was still at the end; else why there is none."""
    ordered = sorted(samples)
    if not ordered or ordered[-1][1]:
        return "the arm had not stopped by the last answer"
    moving = [i for i, (t, m) in enumerate(ordered) if m]
    if not moving or ordered[moving[-1]][0] <= after_s:
        return "the truth never saw the arm move after the e-stop was pressed"
    i = moving[-1]
    return StopBracket(ordered[i][0], ordered[i + 1][0])


def summary(values_s: list[float]) -> dict:
    """median, p95 and max (ms) and n of latencies given in seconds."""
    v = np.asarray(values_s, dtype=float) * 1e3
    return {"median_ms": float(np.median(v)), "p95_ms": float(np.percentile(v, 95)), "max_ms": float(v.max()),
            "n": int(v.size)}


#: The legs of a stop's way from the arm to the page, in order: (name, from, to), where from and
#: to name instants (wall-clock s) of :func:`stop_legs`'s ``instants``.
LEGS = (
    ("truth still -> motion publishes its still state (stamp)", "truth_still", "published"),
    ("published -> the console receives it", "published", "received"),
    ("console receives -> pushed on the WebSocket", "received", "sent"),
    ("pushed -> the page's handler runs", "sent", "arrived"),
    ("handler -> DOM attribute set (the test's 'stopped')", "arrived", "dom"),
    ("DOM set -> next animation frame (painted)", "dom", "painted"),
    ("total: truth still -> page 'stopped'", "truth_still", "dom"),
)


def page_instants(stamps: dict) -> dict[str, float]:
    """The page's record of the state that said "stopped" (``stamp_ns`` motion's header,
    ``received_ns`` the console's receipt, ``sent_ns`` its push, ``arrived_ms`` the page's handler,
    ``dom_ms`` the attribute change, ``painted_ms`` the next animation frame; strings or numbers,
    missing ones empty) as wall-clock seconds by instant name (those present only)."""
    scale = {"stamp_ns": ("published", 1e-9), "received_ns": ("received", 1e-9), "sent_ns": ("sent", 1e-9),
             "arrived_ms": ("arrived", 1e-3), "dom_ms": ("dom", 1e-3), "painted_ms": ("painted", 1e-3)}
    out = {}
    for key, (name, unit_s) in scale.items():
        value = (stamps or {}).get(key)
        if value not in (None, ""):
            out[name] = float(value) * unit_s
    return out


def stop_legs(instants: dict[str, float]) -> dict[str, float]:
    """Each leg of :data:`LEGS` (s) whose two instants (wall-clock s by name) are known."""
    return {name: instants[b] - instants[a] for name, a, b in LEGS if a in instants and b in instants}


def leg_table(stops: list[dict[str, float]]) -> str:
    """A markdown table, one row per leg of :data:`LEGS`: median, p95 and max (ms) and n over
    ``stops`` (each :func:`stop_legs`'s result)."""
    rows = ["| leg | median ms | p95 ms | max ms | n |", "|---|---|---|---|---|"]
    for name, _, _ in LEGS:
        values = [s[name] for s in stops if name in s]
        if values:
            s = summary(values)
            rows.append(f"| {name} | {s['median_ms']:.0f} | {s['p95_ms']:.0f} | {s['max_ms']:.0f} | {s['n']} |")
    return "\n".join(rows)
