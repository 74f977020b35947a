"""The gripper's own safety rules on the fake bus, with the board twin behind the real driver
code (in process): no inflate without exactly one live commander that sent it, none before
motion reports the target's approach complete, a dead-man on the commander's session, and the
board's watchdog as the last line when the service loses track."""

from __future__ import annotations

import time

import pytest

from schemas.gripper import GripperResult
from services.common.bus import RemoteError
from services.gripper import protocol as P
from services.gripper.interlock import APPROACH_STALE_S
from tests.support.gripper_cell import GripperCell
from tests.support.waiting import wait_until

#: Board clock speed (the 2 s inflation takes 0.4 s; the 3 s watchdog 0.6 s).
SCALE = 5.0
#: The board clock in the test that outlasts the board's watchdog while held: 0.3 s of wall time
#: is the watchdog's 3 s, and the driver's 0.05 s keepalives are still six to a watchdog period.
HOLD_SCALE = 10.0


class Cell(GripperCell):
    """The shared gripper cell at ``scale`` (default SCALE), with the inflate these tests send."""

    def __init__(self, scale: float = SCALE):
        super().__init__(time_scale=scale)
        self.scale = scale

    def inflate(self, sender=None, target: str = "b1") -> GripperResult:
        return self.command("inflate", sender=sender, target=target, target_kpa=16.0, timeout_s=2.5)

    def never_pumped(self) -> bool:
        t = self.board.true_state()
        return t.pumps_running == 0 and t.pressure_kpa < 0.5 and t.phase == "idle"


@pytest.fixture
def cell(request):
    c = Cell(getattr(request, "param", SCALE))
    yield c
    c.close()


def test_an_inflate_arriving_after_the_orchestrators_session_closed_is_refused(cell):
    late = cell.orch  # the orchestrator's session closes; its inflate is still on the way
    late.withdraw_alive()
    with pytest.raises(RemoteError, match="not alive"):
        cell.inflate(late)
    assert cell.never_pumped()
    assert wait_until(lambda: "not alive" in cell.states[-1].refusal, 1.0)


def test_a_second_orchestrator_session_makes_the_gripper_refuse_and_say_why(cell):
    second = cell.bus("orchestrator")
    second.declare_alive()
    with pytest.raises(RemoteError, match="2 orchestrator sessions are alive"):
        cell.inflate()
    with pytest.raises(RemoteError, match="one commander per cell"):
        cell.inflate(second)
    assert cell.never_pumped()
    assert wait_until(lambda: "one commander per cell" in cell.states[-1].refusal, 1.0)
    second.withdraw_alive()
    assert wait_until(lambda: cell.states[-1].refusal == "", 1.0)
    assert cell.inflate().ok


def test_an_inflate_from_a_session_that_is_not_the_commander_is_refused(cell):
    with pytest.raises(RemoteError, match="not from the live orchestrator"):
        cell.inflate(cell.bus("vision"))
    assert cell.never_pumped()


def test_no_inflate_before_motion_reports_the_approach_of_that_target(cell):
    with pytest.raises(RemoteError, match="approach for target 'b2' has not completed"):
        cell.inflate(target="b2")
    cell.motion.set("")  # the arm went home: it serves no target
    with pytest.raises(RemoteError, match="has not completed"):
        cell.inflate()
    with pytest.raises(RemoteError, match="names no target"):
        cell.inflate(target="")
    assert cell.never_pumped()
    cell.motion.set("b1")
    assert cell.inflate().ok


def test_no_inflate_once_motion_has_gone_quiet(cell):
    # Motion's state has reached the gripper and vouches for the approach ...
    assert wait_until(lambda: cell.svc.handlers.approach.refusal("b1", wait_s=0.0) == "", 2.0)
    cell.motion.close()  # ... then motion stopped publishing: its last word no longer vouches for it
    time.sleep(APPROACH_STALE_S + 0.2)
    with pytest.raises(RemoteError, match="old: no approach is known"):
        cell.inflate()
    assert cell.never_pumped()


def test_a_second_session_joining_while_inflated_releases(cell):
    assert cell.inflate().ok and cell.board.true_state().pressure_kpa > 15.0
    cell.bus("orchestrator").declare_alive()
    assert wait_until(lambda: cell.board.true_state().pressure_kpa < 1.0, 3.0)
    assert cell.svc.safety_actions == 1


def test_the_board_watchdog_vents_when_the_commander_goes_and_the_services_release_is_lost(cell):
    """The service's own dead-man release fails to happen (a hung thread, a lost frame): since the
    inflation is no longer legitimate the driver stops feeding the board's watchdog, which vents
    by itself within its 3 s."""
    assert cell.inflate().ok and cell.board.true_state().phase == "holding"
    cell.svc._safe_release = lambda reason: setattr(cell.svc, "_holder", None)  # the release is lost
    t_gone = cell.board.true_state().time_s
    cell.orch.withdraw_alive()
    assert wait_until(lambda: cell.board.true_state().phase in ("releasing", "idle"), 2 * P.HOST_WATCHDOG_S / SCALE)
    truth = cell.board.true_state()
    assert truth.board_faults & P.Fault.WATCHDOG
    assert truth.time_s - t_gone <= P.HOST_WATCHDOG_S + 0.5
    assert cell.driver.stats["keepalives_withheld"] > 0


@pytest.mark.parametrize("cell", [HOLD_SCALE], indirect=True)
def test_while_legitimately_held_keepalives_keep_the_board_holding(cell):
    assert cell.inflate().ok
    time.sleep(1.5 * P.HOST_WATCHDOG_S / cell.scale)  # longer than the board's watchdog
    assert cell.board.true_state().phase == "holding" and cell.board.true_state().pressure_kpa > 15.0
    assert not cell.board.true_state().board_faults & P.Fault.WATCHDOG
