"""Synthetic calibration data: arm poses driven through the robot's forward kinematics, the board
rendered where those poses put it, so the whole procedure runs (and is tested) without hardware.

The truth (camera pose, board mount) comes in as arguments; :func:`twin_truth` reads the twin's
own camera so the recovered transform can be checked against the simulated world's.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from services.operator.calibration import HandEyeMode, invert, rotation_angle
from services.operator.charuco import BoardSpec, board_in_view, render_board

#: Distance of the board face from the flange when it is clamped to the gripper (m).
BOARD_STANDOFF_M = 0.03
#: Candidate joint vectors drawn per batch while looking for poses that show the board.
SAMPLE_BATCH = 4000
#: Nearest board distance (m) accepted for a fixed camera (a D415 resolves depth from 0.3 m) and
#: for a camera on the arm (which looks at the table from close by).
EYE_TO_HAND_MIN_DISTANCE_M = 0.25
EYE_IN_HAND_MIN_DISTANCE_M = 0.12
#: Standard deviation of the arm's true orientation about its FK pose (radians): with the
#: default 0.5 mm position error, what a MyCobot's repeatability amounts to at the flange.
ARM_ROTATION_ERROR_RAD = np.radians(0.05)
#: Smallest rotation (radians) between two chosen arm poses, so the set spans orientations.
MIN_POSE_SEPARATION_RAD = np.radians(8.0)


@dataclass(frozen=True)
class ArmView:
    """One calibration pose: joints ``q`` (radians), the flange pose from FK and the board's true
    pose in the camera (metres)."""

    q: np.ndarray
    T_base_flange: np.ndarray
    T_camera_board: np.ndarray


def board_on_flange(spec: BoardSpec, standoff_m: float = BOARD_STANDOFF_M) -> np.ndarray:
    """T_flange_board of a board clamped square to the flange, centred on its axis, printed face
    looking out along flange z (the board's own z points back at the flange)."""
    bw, bh = spec.size_m
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = np.array([0.0, 0.0, standoff_m]) - T[:3, :3] @ np.array([bw / 2, bh / 2, 0.0])
    return T


def board_on_table(spec: BoardSpec, centre_base_m=(0.20, 0.0, 0.0)) -> np.ndarray:
    """T_base_board of a board lying flat, face up, centred at ``centre_base_m``."""
    bw, bh = spec.size_m
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = np.asarray(centre_base_m, float) - T[:3, :3] @ np.array([bw / 2, bh / 2, 0.0])
    return T


def camera_on_flange(offset_m=(0.0, 0.06, 0.0), tilt_rad: float = np.radians(10.0)) -> np.ndarray:
    """T_flange_camera of a camera beside the gripper looking along flange z, tilted toward the axis."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec([tilt_rad, 0.0, 0.0]).as_matrix()
    T[:3, 3] = offset_m
    return T


def sample_arm_views(robot, spec: BoardSpec, K: np.ndarray, image_size: tuple[int, int], mode: HandEyeMode,
                     X_true: np.ndarray, Y_true: np.ndarray, n_views: int, rng: np.random.Generator, *,
                     min_distance_m: float = 0.25, max_batches: int = 25, arm_error_m: float = 0.0,
                     arm_error_rad: float = 0.0, arm=None) -> list[ArmView]:
    """Joint vectors within the limits, free of self-collision, whose FK puts the whole board in
    the camera's view; poses at least ``MIN_POSE_SEPARATION_RAD`` apart in orientation.

    ``X_true``/``Y_true``: T_base_camera / T_flange_board (eye-to-hand) or T_flange_camera /
    T_base_board (eye-in-hand). ``arm_error_m`` / ``arm_error_rad``: standard deviation of the
    arm's true flange pose about its FK (repeatability): the board is placed where the arm really
    is, while the view reports the FK pose, as a real controller would.

    ``arm``: the twin's own arm error model instead (:class:`services.twin.errors.ArmError`, from an
    error profile): each view is a new motion (``motion_started``) and the flange truly ends where
    ``arm.apply`` puts it. That model offsets the tool's position only (the thesis reports
    positions only), and a rigid offset moves the flange as it moves the tool."""
    lo, hi = robot.joint_limits[:, 0], robot.joint_limits[:, 1]
    chosen: list[ArmView] = []
    for _ in range(max_batches):
        qs = rng.uniform(lo, hi, size=(SAMPLE_BATCH, robot.n_joints))
        flanges = robot.flange_fk(qs)
        for q, F in zip(qs, flanges):
            C = invert(X_true) @ F @ Y_true if mode == "eye_to_hand" else invert(F @ X_true) @ Y_true
            if not board_in_view(spec, K, image_size, C, min_distance_m=min_distance_m):
                continue
            if any(rotation_angle(v.T_base_flange[:3, :3].T @ F[:3, :3]) < MIN_POSE_SEPARATION_RAD for v in chosen):
                continue
            if robot.self_collides(q):
                continue
            if arm is not None:
                arm.motion_started()
                F_true = arm.apply(F)
                C = invert(X_true) @ F_true @ Y_true if mode == "eye_to_hand" else invert(F_true @ X_true) @ Y_true
            elif arm_error_m or arm_error_rad:
                E = np.eye(4)
                E[:3, :3] = Rotation.from_rotvec(rng.normal(0.0, arm_error_rad, 3)).as_matrix()
                E[:3, 3] = rng.normal(0.0, arm_error_m, 3)
                F_true = F @ E
                C = invert(X_true) @ F_true @ Y_true if mode == "eye_to_hand" else invert(F_true @ X_true) @ Y_true
            chosen.append(ArmView(q=q, T_base_flange=F, T_camera_board=C))
            if len(chosen) == n_views:
                return chosen
    return chosen


def render_views(spec: BoardSpec, K: np.ndarray, image_size: tuple[int, int], views: list[ArmView],
                 rng: np.random.Generator, noise_grey: float = 2.0) -> list[np.ndarray]:
    """The camera image of each view (8-bit grey)."""
    return [render_board(spec, K, image_size, v.T_camera_board, rng, noise_grey=noise_grey) for v in views]


def intrinsics_board_poses(spec: BoardSpec, K: np.ndarray, image_size: tuple[int, int], n_views: int,
                           rng: np.random.Generator, distance_m=(0.5, 1.0), max_tilt_rad: float = np.radians(40)
                           ) -> list[np.ndarray]:
    """Board poses (T_camera_board, metres) spread over the image at several distances and
    tilts, as a person waving the board in front of the camera would give."""
    out: list[np.ndarray] = []
    bw, bh = spec.size_m
    w, h = image_size
    for _ in range(200 * n_views):
        z = rng.uniform(*distance_m)
        u, v = rng.uniform(0.15 * w, 0.85 * w), rng.uniform(0.15 * h, 0.85 * h)
        centre = np.linalg.inv(K) @ np.array([u, v, 1.0]) * z
        tilt = Rotation.from_rotvec(np.r_[rng.uniform(-1, 1, 2), 0.0] * max_tilt_rad)
        spin = Rotation.from_rotvec([0.0, 0.0, rng.uniform(-0.4, 0.4)])
        T = np.eye(4)
        T[:3, :3] = (tilt * spin).as_matrix()
        T[:3, 3] = centre - T[:3, :3] @ np.array([bw / 2, bh / 2, 0.0])
        if board_in_view(spec, K, image_size, T, margin_px=10, min_distance_m=0.2, max_distance_m=2.0):
            out.append(T)
            if len(out) == n_views:
                break
    return out


def twin_truth(camera_id: str = "d415"):
    """(T_base_camera, K, (width, height)) of the twin's fixed camera ``camera_id`` as the
    default scene places it."""
    from services.twin.render import PROFILES
    from services.twin.scene import CameraSpec

    spec = CameraSpec(id=camera_id, profile=camera_id if camera_id in PROFILES else "d415")
    prof = PROFILES[spec.profile]
    K = np.array([[prof.fx, 0.0, prof.cx], [0.0, prof.fy, prof.cy], [0.0, 0.0, 1.0]])
    return spec.T_base_camera(), K, (prof.width, prof.height)
