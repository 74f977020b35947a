"""The rule by which a plan starts from the arm's newest reading instead of reading the arm again
(services.motion.commands.settled_reading_holds): each condition alone refuses it."""

from __future__ import annotations

import math

from services.motion.commands import settled_reading_holds

#: A settled case (s, monotonic): command sent at 1.0, its arrival confirmed by a read begun at 2.0,
#: the newest reading begun at 2.1, asked at 2.2 with a 0.4 s bound.
OK = dict(reading_at=2.1, arrived_at=2.0, last_command_at=1.0, now=2.2, max_age_s=0.4, busy=False)


def holds(**changes) -> bool:
    return settled_reading_holds(**{**OK, **changes})


def test_a_reading_after_a_confirmed_arrival_with_nothing_sent_since_holds():
    assert holds()
    assert holds(reading_at=2.0)  # the confirming reading itself


def test_each_condition_alone_refuses_it():
    assert not holds(busy=True)  # a motion executes, or the e-stop is latched
    assert not holds(arrived_at=None)  # the last execution did not arrive (or none ran)
    assert not holds(last_command_at=2.05)  # a frame that may move the arm went out after the confirmation
    assert not holds(reading_at=1.9)  # the reading is older than the confirmation (a reopened link: -inf)
    assert not holds(reading_at=-math.inf)
    assert not holds(now=2.6)  # older than the bound
