"""Joint states and commands, plan and execute requests for the arm."""

from __future__ import annotations

from typing import Annotated, Literal

import numpy as np
from pydantic import AfterValidator, Field

from schemas.base import Header, Message, Transform, ndarray, register

#: The motions the orchestrator may ask for. ``approach`` follows the cubic path to T;
#: ``ingestion`` and ``detach`` are straight lines; ``discard`` and ``home`` go to named poses.
PlanKind = Literal["approach", "recentre", "ingestion", "detach", "discard", "home"]

JointVector = ndarray(np.float64, (None,), finite=True)

#: Most joints a joint state names (``JointState.names``' bound).
MAX_JOINTS = 32
#: Most link cylinders an arm's drawn geometry holds: two per joint of the longest chain a joint
#: state may name (headroom: the myCobot Pro 320's description has 7 cylinders for 6 joints).
MAX_LINKS = 2 * MAX_JOINTS


def _rows_at_most(limit: int, what: str) -> AfterValidator:
    """Refuse an array with more than ``limit`` rows (its first axis): ``what`` names them."""

    def check(arr: np.ndarray) -> np.ndarray:
        if arr.shape[0] > limit:
            raise ValueError(f"{arr.shape[0]} {what} exceed the {limit} a joint state may carry")
        return arr

    return AfterValidator(check)


#: Joint values (radians) of one arm: at most :data:`MAX_JOINTS`.
BoundedJointVector = Annotated[JointVector, _rows_at_most(MAX_JOINTS, "joint values")]
#: Each link's cylinder axis as its two end points (L, 2, 3), metres, base frame, z up.
LinkSegments = Annotated[ndarray(np.float64, (None, 2, 3), finite=True), _rows_at_most(MAX_LINKS, "links")]
#: Each link cylinder's radius (L,), metres.
LinkRadii = Annotated[ndarray(np.float64, (None,), finite=True), _rows_at_most(MAX_LINKS, "link radii")]


@register("harvest.JointState", 1)
class JointState(Message):
    """Joint positions in radians as last read from (or commanded to) the arm. ``moving`` is true
    while a commanded motion has not been confirmed complete. ``estopped`` is the e-stop as the
    motion service has latched it. ``link_ok`` is false while the arm's serial link is down, with
    the driver's reason in ``link_error``.

    The arm's geometry, from the robot description the motion service loaded, comes with it so a
    viewer (the operator console's 3D view) needs no description of its own: the link cylinders
    and the tool pose at ``positions``, and at ``goal_positions``, the joint target of the motion
    in flight (the last waypoint of the plan executing; absent when none). Every geometry field
    is absent (None) in a state from a publisher that does not compute it."""

    header: Header
    names: list[str] = Field(default_factory=list, max_length=MAX_JOINTS)
    positions: JointVector
    moving: bool = False
    estopped: bool = False
    link_ok: bool = True
    link_error: str = Field("", max_length=512)
    #: Times the motion service has reopened the arm's port since it started.
    link_reconnects: int = Field(0, ge=0, le=2**31 - 1)
    #: The target whose approach this service executed and that the arm still serves ("" when
    #: none): the gripper inflates only for it (approach-before-grab, held by both services).
    approached_target: str = Field("", max_length=128)
    #: Why execution is refused right now ("" when it is accepted): the e-stop, no or several
    #: commanders (``alive/orchestrator`` sessions), the arm link. ``/health`` shows it.
    refusal: str = Field("", max_length=512)
    #: Link cylinder axes (L, 2, 3) at ``positions``: metres, base frame, z up.
    link_segments: LinkSegments | None = None
    #: Tool pose (4x4, metres, base frame) at ``positions``.
    tool_pose: Transform | None = None
    #: Radius (metres) of each link cylinder, in ``link_segments`` order.
    link_radii: LinkRadii | None = None
    #: The joint target (radians) of the motion in flight: the last waypoint of the executing plan.
    goal_positions: BoundedJointVector | None = None
    #: Link cylinder axes (L, 2, 3) and tool pose (4x4), metres, base frame, at ``goal_positions``.
    goal_link_segments: LinkSegments | None = None
    goal_tool_pose: Transform | None = None


@register("harvest.JointCommand", 1)
class JointCommand(Message):
    """A joint-position command in radians; ``speed_fraction`` of the arm's maximum speed (0..1]."""

    header: Header
    positions: JointVector
    speed_fraction: float = Field(0.5, gt=0.0, le=1.0)


@register("harvest.PlanRequest", 1)
class PlanRequest(Message):
    """Ask the motion service for a plan to ``T_base_goal`` (metres, base frame).

    ``item_length_m`` is the offset of the approach curve's middle point before the target (the
    item's length); ``approach_plan_id`` names the executed approach that an ingestion or detach
    plan continues; ``q_start`` (radians) overrides the arm's current joints as the start."""

    header: Header
    target_id: str = Field(min_length=1, max_length=128)
    kind: PlanKind
    T_base_goal: Transform | None = None
    item_length_m: float = Field(0.045, ge=0.0, le=0.5)
    approach_plan_id: str = ""
    q_start: JointVector | None = None
    #: An approach that cannot end along T's tool z may end tilted up to this angle from it (rad)
    #: and, for a tool that is not axisymmetric, rolled up to ``approach_roll_rad`` (rad) about
    #: it: the crop's alignment tolerance (0: only the aligned approach).
    approach_cone_rad: float = Field(0.0, ge=0.0, le=1.5707963267948966)
    approach_roll_rad: float = Field(0.0, ge=0.0, le=3.141592653589793)
    #: The goal's roll about the tool z axis matters even for an axisymmetric tool: the goal puts
    #: a further tool frame off that axis (the flower cutter beside the tube) where it is meant.
    fixed_roll: bool = False
    #: The tool frame ``T_base_goal`` and ``T_base_slide`` are poses of: "" the planning tool; else
    #: a further frame of the arm's description (its ``tools:``, e.g. ``cutter``), which the motion
    #: service, which loaded the description, turns into the planning tool's goal (no other
    #: service reads the frame's offset). The reply's ``T_base_grasp`` is then that frame's pose too.
    tool_frame: str = Field("", max_length=64)
    #: For an approach: the goal (metres, base frame) of the ingestion that will follow it, when
    #: that is not ``T_base_goal`` itself (the flower cutter slides from its pre-cut pose onto the
    #: stem): the approach then ends only where that slide plans, clear of singularities, so a goal
    #: whose slide cannot be planned is refused before the arm moves. Nothing is executed or kept.
    T_base_slide: Transform | None = None


@register("harvest.PlanResult", 1)
class PlanResult(Message):
    """A plan: ``waypoints`` (K, n) radians, or ``ok=False`` with the reason, and for an
    unreachable path the index of the checkpoint that failed (-1 when not path-related)."""

    header: Header
    plan_id: str = ""
    target_id: str = ""
    kind: PlanKind
    ok: bool
    reason: str = ""
    failed_checkpoint: int = -1
    waypoints: ndarray(np.float64, (None, None), finite=True) | None = None
    planning_ms: float = 0.0
    #: For an approach: the angle (rad) between the tool z it ends with and the requested T's
    #: (0 when aligned), and the grasp pose T (metres, base frame; of the request's ``tool_frame``)
    #: it ends aligned to, which the ingestion and the detach then keep.
    approach_deviation_rad: float = Field(0.0, ge=0.0, le=3.141592653589793)
    T_base_grasp: Transform | None = None


@register("harvest.ExecuteRequest", 1)
class ExecuteRequest(Message):
    """Execute a plan the motion service produced, by id."""

    header: Header
    plan_id: str = Field(min_length=1, max_length=128)


@register("harvest.ExecuteResult", 1)
class ExecuteResult(Message):
    """The outcome of executing a plan: ``ok`` only when every waypoint was confirmed reached;
    ``reached`` is how many were; ``q_final`` the last joint reading (radians)."""

    header: Header
    plan_id: str
    ok: bool
    reason: str = ""
    reached: int = 0
    total: int = 0
    q_final: JointVector | None = None
    duration_s: float = 0.0


#: Most characters of a robot's URDF on the wire. The exporter writes about 1 kB per joint
#: without meshes (the myCobot Pro 320's 6 joints, its tool and cutter frames: 5.8 kB), so
#: :data:`MAX_JOINTS` joints stay under 64 kB; four times that is headroom for longer names.
MAX_URDF_CHARS = 262_144


@register("harvest.DescriptionRequest", 1)
class DescriptionRequest(Message):
    """Ask the motion service for the robot description it loaded (as a URDF)."""

    header: Header


@register("harvest.RobotDescription", 1)
class RobotDescription(Message):
    """The robot description the motion service loaded, for viewers that draw the arm but do not
    drive it (the operator console's 3D view): its URDF text (lengths in metres, angles in
    radians), the robot's name, its joints in the order of every joint state's ``positions``, and
    the description's hash (hex; "" when the model carries none) so a viewer can tell that the arm
    it drew is the one still loaded."""

    header: Header
    robot_name: str = Field(min_length=1, max_length=128)
    joint_names: list[str] = Field(default_factory=list, max_length=MAX_JOINTS)
    description_hash: str = Field("", max_length=128)
    urdf: str = Field(min_length=1, max_length=MAX_URDF_CHARS)
