"""What the devices say about themselves: the arm's and the gripper board's links and latched e-stops.

This module owns the orchestrator's view of the two device services, read from the state streams
they publish (motion's :class:`~schemas.JointState`: ``estopped``, ``link_ok``, ``link_error``;
the gripper's :class:`~schemas.GripperState`: ``connected``, ``fault``, ``estopped``), never from
the orchestrator's own belief. A process can be alive while its device link is down, and a
device can hold an e-stop the orchestrator thinks it cleared (a clear refused as replayed): both
must stop a run from starting. :class:`DeviceReports` keeps the newest report of each and says,
as values, which links are down and which devices hold an e-stop. A device not heard from yet is
``unknown`` (liveliness covers its presence); once heard, a report older than
``stale_after_s`` counts as a link that is down, since both services publish at several hertz.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from typing import Any, Callable

from schemas import GripperState, JointState

#: A device state report older than this (s) means its service stopped reporting: motion
#: publishes joint states at 5 Hz and the gripper its state at 10 Hz (deploy/config), so 3 s is
#: fifteen missed joint states, well past bus jitter and a slow serial read.
STALE_AFTER_S = 3.0

#: The devices the orchestrator watches, by the service that reports them.
DEVICES = ("motion", "gripper")


@dataclass(frozen=True)
class DeviceReport:
    """One device's last word: its link (up, and why not), its latched e-stop, when it came (s,
    monotonic clock of this process)."""

    link_ok: bool
    link_error: str
    estopped: bool
    received_s: float
    #: The link is open but the device has not sent its first status yet: a start-up, not a fault.
    starting: bool = False


def report_from_joint_state(msg: JointState, received_s: float) -> DeviceReport:
    """Motion's report: the arm's serial link and the e-stop motion latched."""
    return DeviceReport(bool(msg.link_ok), msg.link_error if not msg.link_ok else "", bool(msg.estopped), received_s)


def report_from_gripper_state(msg: GripperState, received_s: float) -> DeviceReport:
    """The gripper's report: the board link (``connected``) and the e-stop the gripper latched."""
    why = "" if msg.connected else (f"board link down ({msg.fault or msg.state or 'disconnected'})")
    starting = not msg.connected and msg.state == "connecting" and not msg.fault
    return DeviceReport(bool(msg.connected), why, bool(msg.estopped), received_s, starting)


class DeviceReports:
    """The newest report of each device. Callbacks only store (zenoh callbacks must not block);
    ``on_estop`` is told, outside the lock, when a device reports a latched e-stop."""

    def __init__(self, stale_after_s: float = STALE_AFTER_S, clock_s: Callable[[], float] = time.monotonic,
                 on_estop: Callable[[str], None] | None = None):
        self.stale_after_s = stale_after_s
        self._clock_s = clock_s
        self._on_estop = on_estop
        self._lock = threading.Lock()
        self._last: dict[str, DeviceReport] = {}

    def subscribe(self, bus) -> list:
        """Subscribe to motion's joint states and the gripper's state; returns the declarations."""
        keys = bus.keys
        return [bus.subscribe(keys.joint_states(), JointState,
                              lambda m: self.note("motion", report_from_joint_state(m, self._clock_s()))),
                bus.subscribe(keys.gripper_state(), GripperState,
                              lambda m: self.note("gripper", report_from_gripper_state(m, self._clock_s())))]

    def note(self, device: str, report: DeviceReport) -> None:
        with self._lock:
            self._last[device] = report
        if report.estopped and self._on_estop is not None:
            self._on_estop(device)

    def _fresh(self, device: str, now_s: float) -> DeviceReport | None | str:
        """The report, None when never heard, or the reason it is stale."""
        with self._lock:
            report = self._last.get(device)
        if report is None:
            return None
        age = now_s - report.received_s
        if age > self.stale_after_s:
            return f"no state from {device} for {age:.1f} s"
        return report

    def links_down(self) -> list[str]:
        """Why each heard-from device's link is down (or its reports stopped); [] when all are up."""
        return self.links()[0]

    def links_starting(self) -> list[str]:
        """Of :meth:`links_down`, those down only because the device is still starting (its link
        open, its first status not in yet): worth a retry in a moment, unlike a fault."""
        return self.links()[1]

    def links(self) -> tuple[list[str], list[str]]:
        """:meth:`links_down` and :meth:`links_starting` from one look at the reports."""
        down = self._down(self._clock_s())
        return [why for why, _ in down], [why for why, starting in down if starting]

    def _down(self, now: float) -> list[tuple[str, bool]]:
        out = []
        for device in DEVICES:
            r = self._fresh(device, now)
            if isinstance(r, str):
                out.append((r, False))
            elif r is not None and not r.link_ok:
                out.append((f"{device}: {r.link_error or 'device link down'}", r.starting))
        return out

    def latched(self) -> list[str]:
        """The devices whose latest report holds an e-stop (a stale report still counts: the
        device said so last)."""
        with self._lock:
            return [d for d in DEVICES if d in self._last and self._last[d].estopped]

    def view(self) -> dict[str, Any]:
        """Per device, for ``/health``: link state, latched e-stop and the report's age (s)."""
        now = self._clock_s()
        out: dict[str, Any] = {}
        for device in DEVICES:
            r = self._fresh(device, now)
            with self._lock:
                last = self._last.get(device)
            if last is None:
                out[device] = {"reported": False, "link_ok": None, "link_error": "", "estopped": None, "age_s": None}
                continue
            stale = r if isinstance(r, str) else ""
            out[device] = {"reported": True, "link_ok": last.link_ok and not stale,
                           "link_error": stale or last.link_error, "estopped": last.estopped,
                           "age_s": round(now - last.received_s, 3)}
        return out
