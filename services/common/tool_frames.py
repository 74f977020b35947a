"""Further tool frames on the arm's flange (a robot description's ``tools:`` block, e.g. the flower
cutter beside the tube): the planning tool's goal that puts such a frame where it is wanted. The
frames' offsets are read by the motion service alone, from the description it loaded
(``KinematicModel.T_tool_frame``); other services name a frame in their plan requests. Pure."""

from __future__ import annotations

import numpy as np


def tool_goal_for(T_base_frame: np.ndarray, T_tool_frame: np.ndarray) -> np.ndarray:
    """The planning tool's pose (4x4, m) that puts a further tool frame at ``T_base_frame``, given
    that frame in the tool's frame: T_base_tool = T_base_frame inv(T_tool_frame)."""
    return np.asarray(T_base_frame, float) @ np.linalg.inv(np.asarray(T_tool_frame, float))
