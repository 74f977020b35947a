"""The overhead profile's join (services/integration/query_profile.py): an orchestrator query and the peer's answer,
matched by session and sequence number, split into transport, the handler's named spans and the rest
beyond what the peer reports, with the parts adding up to the query's wall time."""

from __future__ import annotations

import pytest

from services.integration.query_profile import TRANSPORT, query_parts, query_rows

MS = 1_000_000  # ns


def events(planning_ms: float, read_ms: float):
    """A plan query sent at 0 ms, answered by a handler from 2 to 2 + read + planning + 1 ms."""
    h0 = 2 * MS
    h1 = h0 + int((read_ms + planning_ms + 1.0) * MS)
    q = {"kind": "q", "svc": "orchestrator", "zid": "z1", "key": "harvest/c/motion/plan", "sn": 7, "t0": 0,
         "t1": h1 + 3 * MS, "enc": [[0, MS // 10]], "dec": [[h1 + 2 * MS, h1 + 3 * MS]],
         "rep": {"type": "PlanResult", "planning_ms": planning_ms}}
    s = {"kind": "s", "svc": "motion", "key": "harvest/c/motion/plan", "src": "z1", "sn": 7, "t_arr": MS,
         "t0": MS + MS // 2, "t1": h1 + MS, "dec": [[MS + MS // 2, h0]], "h": [[h0, h1]], "enc": [[h1, h1 + MS // 2]],
         "spans": [["plan: start read", h0, h0 + int(read_ms * MS), None, "serve"]]}
    other = dict(s, src="z2")  # another session's query with the same number: not this one's answer
    return [other, q, s]


def test_a_query_is_joined_to_its_answer_and_its_parts_add_up_to_its_wall_time():
    (row,) = query_rows(events(planning_ms=5.0, read_ms=4.0))
    assert row["matched"] and row["key"] == "motion/plan"
    parts = query_parts(row)
    assert parts["plan start read"] == pytest.approx(4.0)
    assert parts["handler, rest"] == pytest.approx(1.0)
    assert parts["reported"] == pytest.approx(5.0)
    total = parts["transport"] + parts["plan start read"] + parts["handler, rest"] + parts["reported"]
    assert total == pytest.approx(row["wall"])
    assert sum(row[p] for p in TRANSPORT) == pytest.approx(parts["transport"])


def test_a_read_inside_the_reported_planning_time_is_not_counted_twice():
    """A peer whose ``planning_ms`` still covers its start read (as before it was timed from the
    start): the read shows in its column and the rest leaves it out."""
    ev = events(planning_ms=5.0, read_ms=4.0)
    ev[1]["rep"]["planning_ms"] = 9.0
    (row,) = query_rows(ev)
    parts = query_parts(row)
    assert parts["handler, rest"] == pytest.approx(1.0)
    assert parts["transport"] + parts["handler, rest"] + parts["reported"] == pytest.approx(row["wall"])
