"""The re-centre servo's decision (decisions.next_recentre_action): from the looks so far to the
next action: correct again, stop centred, or give up with a reason, keeping the best pose."""

from __future__ import annotations

import numpy as np
import pytest
from pydantic import ValidationError

from services.orchestrator.decisions import RecentreDecision, measured_offset_m, next_recentre_action
from services.orchestrator.settings import CropSequence

PROFILE = CropSequence(recentre_tolerance_m=0.002, recentre_max_m=0.03, recentre_max_corrections=3)


def seen(offset_mm: float) -> RecentreDecision:
    """A look that saw the berry ``offset_mm`` off the axis, decided as decide_image_recentre does."""
    m = offset_mm / 1000
    if m <= PROFILE.recentre_tolerance_m:
        return RecentreDecision(2, None, m, 2, "already centred")
    if m > PROFILE.recentre_max_m:
        return RecentreDecision(2, None, m, 1, "too large to trust")
    goal = np.eye(4)
    goal[0, 3] = m
    return RecentreDecision(2, goal, m, 2, f"{offset_mm} mm off")


NOT_SEEN = RecentreDecision(0, None, 0.0, 1, "no blackberry seen by the palm camera")


def test_a_first_look_within_tolerance_needs_no_correction():
    a = next_recentre_action([seen(1.5)], PROFILE)
    assert not a.correct and a.score == 2 and a.keep == 0 and "already centred" in a.reason


def test_a_first_look_off_the_axis_corrects_to_its_goal():
    first = seen(6.0)
    a = next_recentre_action([first], PROFILE)
    assert a.correct and a.goal is first.goal and a.offset_m == pytest.approx(0.006)


@pytest.mark.parametrize("first, score", [(NOT_SEEN, 1), (seen(40.0), 1)])
def test_a_first_look_that_cannot_be_corrected_from_keeps_the_approach_pose(first, score):
    a = next_recentre_action([first], PROFILE)
    assert not a.correct and a.keep == 0 and a.score == score and a.reason == first.reason


def test_centred_after_corrections_is_complete_and_keeps_the_last_pose():
    a = next_recentre_action([seen(8.0), seen(3.5), seen(1.0)], PROFILE)
    assert not a.correct and a.score == 2 and a.keep == 2 and "centred after 2 correction(s)" in a.reason
    assert a.offset_m == pytest.approx(0.001)


def test_a_shrinking_offset_is_corrected_again_until_the_budget_is_spent():
    assert next_recentre_action([seen(8.0), seen(5.0)], PROFILE).correct
    assert next_recentre_action([seen(8.0), seen(5.0), seen(3.5)], PROFILE).correct
    a = next_recentre_action([seen(8.0), seen(5.0), seen(3.5), seen(2.5)], PROFILE)
    assert not a.correct and a.score == 1 and a.keep == 3 and "after 3 correction(s)" in a.reason
    tight = PROFILE.model_copy(update={"recentre_max_corrections": 1})
    assert not next_recentre_action([seen(8.0), seen(5.0)], tight).correct


@pytest.mark.parametrize("offsets", [(6.0, 6.0), (6.0, 9.0), (8.0, 3.0, 3.5), (6.0, 45.0)])
def test_a_correction_that_does_not_shrink_the_offset_gives_up_on_the_best_pose(offsets):
    looks = [seen(o) for o in offsets]
    a = next_recentre_action(looks, PROFILE)
    best = int(np.argmin(offsets))
    assert not a.correct and a.score == 1 and a.keep == best and a.reason.startswith("diverging")
    assert a.offset_m == pytest.approx(offsets[best] / 1000)
    assert f"kept the pose of look {best}" in a.reason


def test_a_berry_lost_after_a_correction_gives_up_on_the_best_pose():
    a = next_recentre_action([seen(9.0), seen(4.0), NOT_SEEN], PROFILE)
    assert not a.correct and a.score == 1 and a.keep == 1 and a.reason.startswith("berry lost after correction 2")


def test_the_looks_measured_offsets():
    assert measured_offset_m(seen(6.0)) == pytest.approx(0.006)
    assert measured_offset_m(seen(40.0)) == pytest.approx(0.040)  # measured, not trusted
    assert measured_offset_m(seen(0.0)) == 0.0  # centred exactly
    assert measured_offset_m(NOT_SEEN) is None
    with pytest.raises(ValueError):
        next_recentre_action([], PROFILE)


def test_the_correction_budget_is_validated_at_load():
    for bad in (0, 11, 2.5):
        with pytest.raises(ValidationError, match="recentre_max_corrections"):
            CropSequence(recentre_max_corrections=bad)
