"""A step's check left running beside the next step starts no thread of its own (issue 16's
per-pick overhead): starting one waits until the new thread has run, which a loaded machine made
milliseconds on the detach. Checks run in workers kept between them, each named after its check
only while it runs, and a check in flight never waits behind another."""

from __future__ import annotations

import threading
import time
from types import SimpleNamespace

from services.orchestrator.steps import PendingCheck

#: Bound (s) on how long a check that is told to stop may take to end: a few abort polls.
NOTICE_S = 1.0


def a_run():
    return SimpleNamespace(abort_reason="", cancel=False)


def test_successive_checks_reuse_a_worker_and_carry_their_name_only_while_they_run():
    seen: list[tuple[int, str]] = []

    def body(stop, trace):
        me = threading.current_thread()
        seen.append((me.ident, me.name))
        return 2, "", {}

    for i in range(5):
        check = PendingCheck(a_run(), f"pool{i}", body)
        assert check.verdict() == (2, "", {})
        time.sleep(0.05)  # checks come seconds apart in a run: the worker is idle again by the next
    assert [name for _, name in seen] == [f"orch-check-pool{i}" for i in range(5)]
    assert len({ident for ident, _ in seen}) == 1  # one worker served them all, one after the other
    assert not [t for t in threading.enumerate() if t.name.startswith("orch-check")]


def test_checks_in_flight_at_once_each_get_a_worker():
    release = threading.Event()
    started: list[str] = []

    def body(stop, trace):
        started.append(threading.current_thread().name)
        release.wait(5.0)
        return 2, "", {}

    checks = [PendingCheck(a_run(), f"both{i}", body) for i in range(2)]
    deadline = time.monotonic() + NOTICE_S
    while len(started) < 2 and time.monotonic() < deadline:
        time.sleep(0.005)
    assert sorted(started) == ["orch-check-both0", "orch-check-both1"]  # the second did not wait behind the first
    release.set()
    assert [c.verdict() for c in checks] == [(2, "", {}), (2, "", {})]
