"""Ground truth and scene control of the digital twin, on ``harvest/<robot>/twin/**`` only.

The pipeline never reads these keys: tests and benchmarks grade sub-tasks with them.

* ``twin/truth``  — :class:`TruthRequest` -> :class:`TwinTruth` (berry states and true poses,
  flowers' true cut points, the arm's true joints and tool pose, the board's true pressure).
* ``twin/scene``  — :class:`SceneControl` -> :class:`SceneReply` (reset the trial, load another
  scene or seed).
* ``twin/board``  — :class:`BoardControl` -> :class:`SceneReply` (inject or clear a board fault,
  unplug or replug the board's USB cable).
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from schemas.base import Header, Message, Transform, Vec3, ndarray, register
from schemas.camera import CameraIntrinsics

BerryStateName = Literal["on_bush", "ingested", "grabbed", "detached", "disposed", "dropped"]


class StateChange(BaseModel):
    """One transition of a berry: simulated time (s since the trial began) and the new state."""

    model_config = ConfigDict(extra="forbid")

    t_s: float
    state: BerryStateName
    detail: str = Field("", max_length=512)


class TubeRest(BaseModel):
    """Where the tube stood relative to a berry still on its stem when the arm came to rest in
    front of it (simulated s since the trial began; metres, radians): ``radial_m`` from the tube
    axis to the berry centre, ``axial_m`` of the centre ahead of the tool origin, ``angle_rad``
    between the tube axis and the berry's growth axis (reversed). The grader judges approach and
    re-centre from these, as the truth stood when those phases ended."""

    model_config = ConfigDict(extra="forbid")

    t_s: float
    radial_m: float
    axial_m: float
    angle_rad: float


class BerryTruth(BaseModel):
    """A berry's true condition. Poses in metres, base frame; target frame z = growth axis.
    ``ingestion`` is "complete"/"partial" while or since it sat in the tube at grab time;
    ``leaf_caught`` marks a grab that took a leaf with it (a Partial grab)."""

    model_config = ConfigDict(extra="forbid", arbitrary_types_allowed=True)

    id: str
    state: BerryStateName
    T_base_target: Transform
    centre: Vec3
    tip: Vec3
    stem_end: Vec3
    axis: Vec3
    semi_axes_m: list[float] = Field(default_factory=list, max_length=2)
    ingestion: Literal["", "complete", "partial"] = ""
    leaf_caught: bool = False
    history: list[StateChange] = Field(default_factory=list, max_length=256)
    tube_rests: list[TubeRest] = Field(default_factory=list, max_length=64)


class FlowerTruth(BaseModel):
    """A flower's true geometry: apex, true cut point ``cut_depth_m`` below it, diameter (m)."""

    model_config = ConfigDict(extra="forbid", arbitrary_types_allowed=True)

    id: str
    species: str
    T_base_target: Transform
    apex: Vec3
    cut_point: Vec3
    diameter_m: float
    cut_depth_m: float
    #: How far (m) its true calyx base lies below the research's regression line of calyx height
    #: on diameter (Table 6.1) at its diameter (negative: above it); 0 in a twin without the
    #: per-flower calyx scatter (the ``ideal`` profile).
    calyx_offset_m: float = 0.0
    #: What the cutter did to it (services.twin.flower_cutting): ``on_bench``; ``held`` in the
    #: closed jaws after a cut; then ``disposed`` in the punnet or ``dropped`` elsewhere.
    state: Literal["on_bench", "held", "disposed", "dropped"] = "on_bench"
    #: Where the jaws severed it: depth below the apex along its axis (m), the jaws' centre's
    #: distance from its axis (m), and when (s since the trial began); None while uncut.
    severed_depth_m: float | None = None
    severed_radial_m: float | None = None
    severed_t_s: float | None = None
    #: Every time the jaws closed fully within reach of this flower's axis but on nothing it
    #: could sever, or beside it: the jaws' centre's distance from its axis (m), newest last.
    near_misses_m: list[float] = Field(default_factory=list, max_length=64)


class CameraTruth(BaseModel):
    """A twin camera: its true pose now (the in-palm one moves with the arm) and intrinsics."""

    model_config = ConfigDict(extra="forbid", arbitrary_types_allowed=True)

    id: str
    profile: str
    mount: Literal["fixed", "palm"]
    T_base_camera: Transform
    intrinsics: CameraIntrinsics


@register("harvest.TruthRequest", 1)
class TruthRequest(Message):
    """Ask the twin for its ground truth; ``include_scene`` adds the scene as YAML."""

    include_scene: bool = False


@register("harvest.TwinTruth", 1)
class TwinTruth(Message):
    """The twin's ground truth at ``sim_time_s`` (seconds since the trial began).

    ``q_true`` is the arm's true joint vector (radians) and ``T_base_tool`` its true tool pose
    (metres), both None when no arm is hosted; ``pressure_kpa`` the chambers' true pressure."""

    header: Header
    scene_name: str
    scene_kind: str
    scene_seed: int
    trial: int = Field(ge=0)
    sim_time_s: float
    berries: list[BerryTruth] = Field(default_factory=list, max_length=1000)
    flowers: list[FlowerTruth] = Field(default_factory=list, max_length=1000)
    cameras: list[CameraTruth] = Field(default_factory=list, max_length=16)
    q_true: ndarray(np.float64, (None,), finite=True) | None = None
    T_base_tool: Transform | None = None
    arm_moving: bool = False
    pressure_kpa: float = 0.0
    board_phase: str = ""
    board_faults: list[str] = Field(default_factory=list, max_length=16)
    ports: dict[str, str] = Field(default_factory=dict)
    scene_yaml: str = Field("", max_length=1_000_000)


@register("harvest.SceneControl", 1)
class SceneControl(Message):
    """Reset the twin for the next trial. ``reset`` puts every berry back on the bush (same
    scene); ``load`` builds ``scene`` (a name the twin resolves: ``bush``, ``flowers``,
    ``grid:<i>``, a deploy/scenes name) from ``seed``, or takes ``scene_yaml`` verbatim.
    ``home_arm`` puts the simulated arm back at its home joints, at rest (between trials only)."""

    header: Header
    action: Literal["reset", "load"]
    scene: str = Field("", max_length=256)
    seed: int | None = None
    scene_yaml: str = Field("", max_length=1_000_000)
    home_arm: bool = False


@register("harvest.BoardControl", 1)
class BoardControl(Message):
    """Fault injection on the gripper board twin: ``inject``/``clear`` a fault (``pump``,
    ``leak``, ``sensor_stuck``, ``relay_welded``, ``sensor_unplugged``; clear with an empty
    fault clears all), or ``unplug``/``replug`` its USB cable."""

    header: Header
    action: Literal["inject", "clear", "unplug", "replug"]
    fault: str = Field("", max_length=64)


@register("harvest.SceneReply", 1)
class SceneReply(Message):
    """The outcome of a twin control request."""

    header: Header
    ok: bool
    reason: str = Field("", max_length=4096)
    scene_name: str = ""
    scene_seed: int = 0
    trial: int = 0
    target_ids: list[str] = Field(default_factory=list, max_length=1000)
