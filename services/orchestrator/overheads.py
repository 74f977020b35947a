"""The overhead of a pick from its run records: wall time minus what the peers report.

Owns the split of a picked attempt's wall time into the peers' reported work (the arm's motion,
the motion service's planning, the board's own inflation/cut/release time, vision's capture and
detection for a frame the step asked for) and the rest: the orchestrator's sequencing, guards,
records and events, and the bus round trips. Read by ``harvest demo``, the flower benchmark,
the cycle budget and ``bench/orchestrator.py``.
"""

from __future__ import annotations

from dataclasses import dataclass

from services.orchestrator.records import RunStore, TargetRow


#: Steps whose data carries the peers' own time: executions (arm motion), the gripper's
#: commands (inflation, release) and the motion service's planning.
def pick_overheads_ms(store: RunStore, run_id: str) -> list[float]:
    """Orchestrator + bus overhead (milliseconds) of every picked target of a run: the attempt's
    wall time minus what the peers report spending inside their handlers (arm motion from each
    ExecuteResult, inflation, a flower's cut and release from each GripperResult, planning from
    each PlanResult, the in-palm camera's capture and detection from its DetectionSet).
    What remains is sequencing, guards, records, events and the bus round trips."""
    return [b.total_ms for b in pick_overhead_breakdown(store, run_id)]


@dataclass(frozen=True)
class PickOverhead:
    """One pick's overhead (milliseconds): ``total_ms`` = wall time minus the peers' reported
    time; ``orchestrator_ms`` = wall time minus the time spent waiting in queries (the
    orchestrator's own sequencing, guards, records, events); ``in_queries_ms`` = the rest (bus
    round trips and whatever the peers do beyond the time their replies report);
    ``perception_ms``: of the peers' time, vision's for the frames the pick asked for (the
    in-palm camera's capture and detection)."""

    total_ms: float
    orchestrator_ms: float
    in_queries_ms: float
    perception_ms: float = 0.0


@dataclass(frozen=True)
class PeerTime:
    """What the peers report spending inside their handlers for one step (seconds): the arm's
    motion (each ExecuteResult), the motion service's planning (each PlanResult), the board's
    own time (a GripperResult: inflation, a flower's cut, release) and vision's for a frame the
    step asked for (the in-palm camera's capture and detection, from the DetectionSet's
    ``timings_ms``); ``query_s`` is the step's whole time inside queries (those plus the bus
    round trips)."""

    motion_s: float
    planning_s: float
    board_s: float
    query_s: float
    perception_s: float = 0.0

    @property
    def total_s(self) -> float:
        return self.motion_s + self.planning_s + self.board_s + self.perception_s


#: Steps whose GripperResult duration is the board's own time.
BOARD_STEPS = ("inflation", "cut", "release")


def step_peer_time(step: dict) -> PeerTime:
    """:class:`PeerTime` of one step record (a row of :meth:`RunStore.steps`)."""
    data = step["data"]
    motion = sum(float(e.get("duration_s") or 0.0) for e in data.get("executions", []))
    planning = sum(float(p.get("planning_ms") or 0.0) for p in data.get("plans", [])) / 1000.0
    board = float(data.get("duration_s") or 0.0) if step["step"] in BOARD_STEPS else 0.0
    return PeerTime(motion, planning, board, float(data.get("query_s") or 0.0), float(data.get("perception_s") or 0.0))


def picked_attempts(store: RunStore, run_id: str) -> list[tuple[TargetRow, list[dict], float]]:
    """Every picked target of a run with its step records and its wall time (s): from the target
    query that found it (the select step starts there) to its release."""
    steps_by_target: dict[str, list[dict]] = {}
    for s in store.steps(run_id):
        steps_by_target.setdefault(s["target_id"], []).append(s)
    out = []
    for t in store.targets(run_id):
        if t.outcome != "picked" or not t.ended_ns:
            continue
        steps = steps_by_target.get(t.target_id, [])
        start_ns = min([t.started_ns] + [int(s["started_ns"]) for s in steps])
        out.append((t, steps, (t.ended_ns - start_ns) / 1e9))
    return out


def pick_overhead_breakdown(store: RunStore, run_id: str) -> list[PickOverhead]:
    """:func:`pick_overheads_ms` split into the orchestrator's own time and the queries' (from
    the ``query_s`` each step records)."""
    out: list[PickOverhead] = []
    for _, steps, wall_s in picked_attempts(store, run_id):
        times = [step_peer_time(s) for s in steps]
        peer_s, query_s = sum(p.total_s for p in times), sum(p.query_s for p in times)
        total = 1000.0 * (wall_s - peer_s)
        own = 1000.0 * (wall_s - query_s) if query_s > 0 else float("nan")
        out.append(PickOverhead(total, own, total - own if query_s > 0 else float("nan"),
                                1000.0 * sum(p.perception_s for p in times)))
    return out
