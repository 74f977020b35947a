"""When the motion service publishes a joint state, and whether that state says the arm moves
(pure: no bus, no arm, no clock of its own).

A viewer (the operator console) must learn that the arm has stopped within a fraction of a second
of it stopping, and never before. So:

- ``moving`` is true while a plan executes, and after it (an arrival, an e-stop, an abort) until
  the arm's own readings show it at rest. Under the e-stop the executor commands nothing more
  (the driver refuses every command), so from the moment it latches the readings alone decide,
  without waiting for the executor to wind down. At rest means no joint faster than the driver's
  rest speed (:class:`RestRule`: 0.02 deg over one 0.05 s poll, 0.4 deg/s,
  :class:`services.motion.drivers.DriverTiming`), read from the angles at the arm's 0.01 deg
  reporting step: the most a joint can have moved between two readings (one step for identical
  ones, two for one step apart) over the time that surely passed between them. So 25 ms of
  identical readings show rest, 50 ms one step apart; a joint reading 0 doubles both (its step is
  twice as wide). The arm's "is moving" answer is not used: pymycobot's users report it answering
  1 at rest (pymycobot issue 2, mycobot_ros issue 6), while the angles are the arm's own encoders.
  An arm that moves while no plan executes (moved by hand, another program) counts as moving the
  same way.
- After a commanded motion ends (the e-stop latched, the plan done) the arm is read at once, then
  each time a rest window is due (25 ms after a reading that crossed a step, sooner while one
  holds), until it is at rest. Reads in between would only take the link when the closing read
  is due: each is a round trip to the controller (2-4 ms over the twin's pseudo-terminal, more
  when its host is busy), and the window cannot close before its due time anyway.
- A state goes out on every new reading while a plan executes (one per driver poll), on the
  publisher's own reads while the arm comes to rest at most once per ``settle_s`` (the same pace:
  viewers need not redraw at the read rate), at once when the e-stop latches or clears and when
  moving turns to still (or back), and otherwise every ``idle_period_s``.

:func:`observe` applies both rules to one look at the arm; :func:`next_look_s` says when to look
again. Times are seconds on one monotonic clock, joints radians. A reading's time is bracketed:
its request went out after ``begun_s`` and its answer was in by ``at_s``; a rest window is timed
from the answer of the reading that opened it to the request of the one that closes it, so it is
never counted longer than it was.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

#: While a plan executes the driver reads the arm itself; the publisher checks this often (s)
#: for a new reading (no traffic to the arm: it only looks at the driver's last reading), so a
#: reading goes out within this of being taken.
EXECUTING_CHECK_S = 0.01


@dataclass(frozen=True)
class RestRule:
    """At rest: no joint faster than ``settle_rad / settle_s`` (rad/s). Readings are steps of
    ``resolution_rad`` (rad), so two readings bound the true motion between them
    (:func:`travel_bound_rad`); they show the arm at rest when that bound, spread over the time
    that surely passed between them, stays under the speed (:meth:`window_s`). A reading further
    than ``settle_rad`` (rad) from the one that opened the window means the arm moves."""

    settle_rad: float
    settle_s: float
    resolution_rad: float

    @property
    def speed_rad_s(self) -> float:
        """The fastest joint speed (rad/s) that counts as at rest."""
        return self.settle_rad / self.settle_s

    def window_s(self, a: np.ndarray, b: np.ndarray) -> float:
        """How long (s) readings ``a`` then ``b`` (rad) must be apart to show every joint slower
        than :attr:`speed_rad_s`: 25 ms for two on the same 0.01 deg step, 50 ms for one step
        apart, twice as long where a joint reads 0 (see :func:`travel_bound_rad`)."""
        return travel_bound_rad(a, b, self.resolution_rad) / self.speed_rad_s


def travel_bound_rad(a: np.ndarray, b: np.ndarray, step_rad: float) -> float:
    """The most any joint can have moved (rad) between readings ``a`` and ``b`` (rad) that the
    arm truncated toward zero to ``step_rad`` (pymycobot's ``int(angle * 100)``; the twin does
    the same): a reading r > 0 stands for [r, r + step), r < 0 for (r - step, r], and 0 for
    (-step, step), a step twice as wide. Two identical readings away from zero: one step."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)

    def bin_of(r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        zero = np.abs(r) < step_rad / 2
        lo = np.where(zero, -step_rad, np.where(r > 0, r, r - step_rad))
        hi = np.where(zero, step_rad, np.where(r > 0, r + step_rad, r))
        return lo, hi

    (lo_a, hi_a), (lo_b, hi_b) = bin_of(a), bin_of(b)
    return float(np.max(np.maximum(hi_b - lo_a, hi_a - lo_b)))


@dataclass(frozen=True)
class Watch:
    """What the publisher has seen of the arm: the reading that opened the current rest window
    (``rest_q`` radians, answered by ``rest_s``) and the one that began the current run of
    identical readings (``same_q``, ``same_s``); whether the arm counts as moving, the e-stop as
    last published and when (s) a state last went out (None before the first)."""

    rest_q: np.ndarray | None = None
    rest_s: float = 0.0
    same_q: np.ndarray | None = None
    same_s: float = 0.0
    moving: bool = False
    estopped: bool = False
    published_s: float | None = None


@dataclass(frozen=True)
class Look:
    """One look at the arm: ``q`` the reading (radians; None when none could be had), ``new``
    whether it was taken since the last look, its answer in by ``at_s`` and its request sent
    after ``begun_s`` (None: at ``at_s``, an instant reading); ``executing`` whether a plan runs
    and ``estopped`` whether the e-stop is latched."""

    q: np.ndarray | None
    new: bool
    at_s: float
    executing: bool
    estopped: bool
    begun_s: float | None = None


#: Why a state goes out (the value :func:`observe` returns; "" when none does).
REASONS = ("first", "estop", "stopped", "started", "reading", "period")


def at_rest(watch: Watch, q: np.ndarray, at_s: float, rule: RestRule,
            begun_s: float | None = None) -> tuple[bool | None, Watch]:
    """Whether reading ``q`` (radians, requested after ``begun_s`` and answered by ``at_s``, s;
    ``begun_s`` None: at ``at_s``) shows the arm at rest under ``rule``: True when, against the
    reading that opened the rest window or the first of the current run on the same step, the
    time since that reading's answer is at least :meth:`RestRule.window_s`; False when ``q`` is
    further than ``settle_rad`` from the window's first reading (both reopen at ``q``); None when
    too little time has passed to tell. Returns the verdict and the new watch."""
    q = np.asarray(q, dtype=np.float64)
    begun_s = at_s if begun_s is None else begun_s
    if watch.rest_q is None or watch.rest_q.shape != q.shape:
        return None, replace(watch, rest_q=q, rest_s=at_s, same_q=q, same_s=at_s)
    if float(np.max(np.abs(q - watch.rest_q))) > rule.settle_rad:
        return False, replace(watch, rest_q=q, rest_s=at_s, same_q=q, same_s=at_s)
    if watch.same_q is None or float(np.max(np.abs(q - watch.same_q))) > rule.resolution_rad / 2:
        watch = replace(watch, same_q=q, same_s=at_s)  # a step crossed: the identical run restarts
    for first_q, first_s in ((watch.rest_q, watch.rest_s), (watch.same_q, watch.same_s)):
        if begun_s - first_s >= rule.window_s(first_q, q):
            return True, watch
    return None, watch


def observe(watch: Watch, look: Look, *, rule: RestRule, idle_period_s: float) -> tuple[Watch, str]:
    """The watch after ``look`` and why a state goes out now (one of :data:`REASONS`), or "" when
    none does. ``rule`` is the rest rule, ``idle_period_s`` (s) the longest gap between states."""
    moving = watch.moving
    if look.q is not None and look.new:
        verdict, watch = at_rest(watch, look.q, look.at_s, rule, look.begun_s)
        if verdict is not None:
            moving = not verdict
    if commanding(look.executing, look.estopped):
        moving = True  # a commanded motion is under way until it ends and the arm is seen at rest
    reason = ""
    if watch.published_s is None:
        reason = "first"
    elif look.estopped != watch.estopped:
        reason = "estop"
    elif moving != watch.moving:
        reason = "started" if moving else "stopped"
    elif moving and look.new and look.q is not None and (
            commanding(look.executing, look.estopped) or look.at_s - watch.published_s >= rule.settle_s):
        reason = "reading"  # the publisher's own fast reads go out at the executor's pace (one a poll)
    elif look.at_s - watch.published_s >= idle_period_s:
        reason = "period"
    if reason and look.q is None:
        reason = ""  # nothing to publish without a reading; the next look tries again
    watch = replace(watch, moving=moving)
    if reason:
        watch = replace(watch, estopped=look.estopped, published_s=look.at_s)
    return watch, reason


def commanding(executing: bool, estopped: bool) -> bool:
    """Whether the executor may still command the arm: a plan runs and the e-stop is clear."""
    return executing and not estopped


def moving_now(watch: Watch, executing: bool, estopped: bool) -> bool:
    """Whether a state published now says the arm moves (the executor's own states included)."""
    return commanding(executing, estopped) or watch.moving


def next_look_s(watch: Watch, executing: bool, estopped: bool, now_s: float, *, rule: RestRule,
                idle_period_s: float) -> float:
    """How long (s) until the next look: :data:`EXECUTING_CHECK_S` while the executor commands the
    arm (it reads the arm; the publisher only picks its readings up); while the arm moves without
    it, until the sooner of its two rest windows is long enough (the publisher reads the arm
    itself until it is at rest); ``idle_period_s`` at rest. ``now_s`` on the looks' clock."""
    if commanding(executing, estopped):
        return EXECUTING_CHECK_S
    if not watch.moving:
        return idle_period_s
    due_s = watch.rest_s + rule.settle_s
    if watch.same_q is not None:  # the newest reading is on the same step as same_q
        due_s = min(watch.rest_s + rule.window_s(watch.rest_q, watch.same_q),
                    watch.same_s + rule.window_s(watch.same_q, watch.same_q))
    return max(0.0, due_s - now_s)
