"""A device link that is still starting (its port open, the board's first status not in yet) is a
moment to wait, not a fault: a run asked for then is refused 503 (retry), like a service not yet
alive, while a faulted or lost link stays a 409 with its reason. A client that retries on 503
(`harvest demo`, the benchmark) then starts its run instead of failing at the cell's start-up."""

from __future__ import annotations

import pytest

from schemas import GripperState, Header
from services.orchestrator.admission import check_admission
from services.orchestrator.devices import DeviceReport, DeviceReports, report_from_gripper_state
from services.orchestrator.models import RunRefused, RunRequest
from services.orchestrator.settings import OrchestratorSettings

SETTINGS = OrchestratorSettings(robot="test", required_services=[])


def _gripper(**kw) -> GripperState:
    return GripperState(header=Header(source="gripper", seq=1, stamp_ns=1), **kw)


def _reports(state: GripperState) -> DeviceReports:
    reports = DeviceReports(stale_after_s=3.0, clock_s=lambda: 10.0)
    reports.note("motion", DeviceReport(True, "", False, 10.0))
    reports.note("gripper", report_from_gripper_state(state, 10.0))
    return reports


def _admit(reports: DeviceReports) -> None:
    check_admission(RunRequest(crop="blackberry"), SETTINGS, estop_refusal=None, missing=[],
                    links_down=reports.links_down(), links_starting=reports.links_starting(), active=None)


def test_a_board_whose_first_status_is_not_in_yet_is_a_retry_not_a_fault():
    reports = _reports(_gripper(connected=False, state="connecting"))
    assert reports.links_down() == ["gripper: board link down (connecting)"]
    assert reports.links_starting() == reports.links_down()
    with pytest.raises(RunRefused, match="still starting") as refused:
        _admit(reports)
    assert refused.value.code == 503


@pytest.mark.parametrize("state", [dict(connected=False, fault="board_gone", state="disconnected"),
                                   dict(connected=False, state="disconnected")])
def test_a_lost_board_is_still_a_conflict_with_its_reason(state):
    reports = _reports(_gripper(**state))
    assert reports.links_starting() == []
    with pytest.raises(RunRefused, match="device link down") as refused:
        _admit(reports)
    assert refused.value.code == 409


def test_a_starting_board_beside_a_lost_arm_is_the_arms_conflict():
    reports = _reports(_gripper(connected=False, state="connecting"))
    reports.note("motion", DeviceReport(False, "ArmPortGone: closed", False, 10.0))
    with pytest.raises(RunRefused, match="ArmPortGone") as refused:
        _admit(reports)
    assert refused.value.code == 409


def test_an_up_board_admits():
    _admit(_reports(_gripper(connected=True, state="idle")))
