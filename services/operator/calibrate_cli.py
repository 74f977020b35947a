"""The shell of ``harvest calibrate``: gather views (rendered twin views, an image folder, or a
captures folder of images with joint angles), call the pure solvers, write the calibration file."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import cv2
import numpy as np
import yaml

from services.operator.calibration import calibrate_intrinsics, solve_hand_eye, transform_error
from services.operator.calibration_file import (
    CALIBRATION_DIR,
    CalibrationFileError,
    HandEyeCalibration,
    HandEyeResiduals,
    IntrinsicsCalibration,
    RobotRef,
    load_intrinsics,
    matrix,
    save_calibration,
)
from services.operator.charuco import BoardSpec, board_pose, detect_corners, load_board, pattern_hints
from schemas.camera import CameraIntrinsics
from services.common.paths import shipped

DEFAULT_ROBOT = shipped("deploy/robots/mycobot_pro_320.yaml")
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


class CaptureError(Exception):
    """A captures folder or image set is missing, unreadable or inconsistent."""


def _board(args, kind: str) -> BoardSpec:
    return load_board(args.board) if args.board else load_board(kind)


def _intrinsics_model(K: np.ndarray, size: tuple[int, int], dist=None) -> CameraIntrinsics:
    return CameraIntrinsics(width=int(size[0]), height=int(size[1]), fx=float(K[0, 0]), fy=float(K[1, 1]),
                            cx=float(K[0, 2]), cy=float(K[1, 2]),
                            distortion=[float(d) for d in (dist if dist is not None else [])])


def read_images(folder: Path) -> list[tuple[Path, np.ndarray]]:
    """Every image in ``folder`` (sorted by name) as 8-bit grey."""
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES) if folder.is_dir() else []
    if not files:
        raise CaptureError(f"no images in {folder}")
    out = []
    for f in files:
        img = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise CaptureError(f"cannot read image {f}")
        out.append((f, img))
    sizes = {img.shape for _, img in out}
    if len(sizes) != 1:
        raise CaptureError(f"images in {folder} differ in size: {sorted(sizes)}")
    return out


def read_captures(folder: Path) -> tuple[dict, list[tuple[np.ndarray, np.ndarray]]]:
    """``captures.yaml`` (``views: [{image: FILE, q: [radians...]}]``) and the (grey image, q) pairs."""
    index = folder / "captures.yaml"
    try:
        doc = yaml.safe_load(index.read_text()) or {}
    except OSError as exc:
        raise CaptureError(f"cannot read {index}: {exc.strerror}") from None
    views = doc.get("views") if isinstance(doc, dict) else None
    if not isinstance(views, list) or not views:
        raise CaptureError(f"{index}: needs a non-empty 'views' list")
    pairs = []
    for i, v in enumerate(views):
        try:
            img = cv2.imread(str(folder / v["image"]), cv2.IMREAD_GRAYSCALE)
            q = np.asarray(v["q"], dtype=np.float64)
        except (KeyError, TypeError, ValueError) as exc:
            raise CaptureError(f"{index}: view {i}: {exc}") from None
        if img is None:
            raise CaptureError(f"{index}: view {i}: cannot read {v['image']}")
        pairs.append((img, q))
    return doc, pairs


def run_intrinsics(args) -> int:
    spec = _board(args, "intrinsics")
    rng = np.random.default_rng(args.seed)
    truth = None
    if args.twin:
        from services.integration.calibration_twin import intrinsics_board_poses, twin_truth
        from services.operator.charuco import render_board

        _, K_true, size = twin_truth(args.camera_id)
        truth = K_true
        images = [render_board(spec, K_true, size, T, rng) for T in intrinsics_board_poses(spec, K_true, size, args.views, rng)]
        source = "twin"
    else:
        try:
            named = read_images(args.images)
        except CaptureError as exc:
            print(f"harvest calibrate intrinsics: {exc}", file=sys.stderr)
            return 2
        images = [img for _, img in named]
        size = (images[0].shape[1], images[0].shape[0])
        source = f"images:{args.images}"
    views = [detect_corners(spec, img) for img in images]
    result = calibrate_intrinsics(views, size)
    if not result.ok:
        print(f"harvest calibrate intrinsics: {result.reason}", file=sys.stderr)
        return 1
    cal = IntrinsicsCalibration(camera_id=args.camera_id, source=source, board=spec, views=result.n_views,
                                intrinsics=_intrinsics_model(result.K, size, result.distortion),
                                reprojection_rms_px=result.rms_px, per_view_rms_px=result.per_view_rms_px)
    out = save_calibration(cal, args.output or CALIBRATION_DIR / f"{args.camera_id}-intrinsics.yaml")
    report = {"output": str(out), "views": result.n_views, "detected": sum(v.ok for v in views),
              "rms_px": round(result.rms_px, 4), "fx": result.K[0, 0], "fy": result.K[1, 1],
              "cx": result.K[0, 2], "cy": result.K[1, 2]}
    if truth is not None:
        report["fx_error_px"] = float(result.K[0, 0] - truth[0, 0])
        report["cx_error_px"] = float(result.K[0, 2] - truth[0, 2])
    print(json.dumps(report))
    return 0


def _located_views(spec: BoardSpec, robot, images, qs, K, dist):
    """Each image's board pose by PnP; for those that show the board, the flange pose (FK of its
    joints), the board pose and the reprojection RMS (pixels); and every view, for its hints."""
    flanges, boards, rms, views = [], [], [], []
    for img, q in zip(images, qs):
        view = board_pose(spec, img, K, dist)
        views.append(view)
        if view.ok:
            flanges.append(robot.flange_fk(q))
            boards.append(view.T_camera_board)
            rms.append(view.reprojection_rms_px)
    return flanges, boards, rms, views


def _profile_arm_error(args):
    """``--profile``'s arm error model (the twin's :class:`~services.twin.errors.ArmError`, seeded by
    ``--seed``) in place of ``--arm-error-mm``; None without a profile, 2 (printed) for a bad one."""
    if not getattr(args, "profile", None):
        return None
    from services.twin.errors import ArmError, ProfileError, load_profile

    try:
        return ArmError(load_profile(args.profile), seed=args.seed)
    except ProfileError as exc:
        print(f"harvest calibrate hand-eye: --profile: {exc}", file=sys.stderr)
        return 2


def run_hand_eye(args) -> int:
    from services.motion import load_robot

    spec = _board(args, "hand-eye")
    robot = load_robot(args.robot or DEFAULT_ROBOT)
    rng = np.random.default_rng(args.seed)
    mode = args.mode
    truth = None
    intrinsics = None
    if args.intrinsics:
        try:
            intrinsics = load_intrinsics(args.intrinsics)
        except CalibrationFileError as exc:
            print(f"harvest calibrate hand-eye: {exc}", file=sys.stderr)
            return 2
    if args.twin:
        from services.integration.calibration_twin import (
            ARM_ROTATION_ERROR_RAD,
            EYE_IN_HAND_MIN_DISTANCE_M,
            EYE_TO_HAND_MIN_DISTANCE_M,
            board_on_flange,
            board_on_table,
            camera_on_flange,
            render_views,
            sample_arm_views,
            twin_truth,
        )

        T_base_camera, K_twin, size = twin_truth(args.camera_id)
        K = intrinsics.matrix() if intrinsics is not None else K_twin
        dist = np.asarray(intrinsics.distortion) if intrinsics is not None and intrinsics.distortion else None
        X_true = T_base_camera if mode == "eye_to_hand" else camera_on_flange()
        Y_true = board_on_flange(spec) if mode == "eye_to_hand" else board_on_table(spec)
        arm = _profile_arm_error(args)
        if isinstance(arm, int):
            return arm
        arm_views = sample_arm_views(robot, spec, K_twin, size, mode, X_true, Y_true, args.views, rng,
                                     min_distance_m=EYE_TO_HAND_MIN_DISTANCE_M if mode == "eye_to_hand"
                                     else EYE_IN_HAND_MIN_DISTANCE_M,
                                     arm_error_m=args.arm_error_mm / 1000.0, arm_error_rad=ARM_ROTATION_ERROR_RAD,
                                     arm=arm)
        images = render_views(spec, K_twin, size, arm_views, rng)
        qs = [v.q for v in arm_views]
        truth = X_true
        source = "twin" if arm is None else f"twin:{args.profile}"
        if intrinsics is None:
            intrinsics = _intrinsics_model(K_twin, size)
    else:
        try:
            _, pairs = read_captures(args.captures)
        except CaptureError as exc:
            print(f"harvest calibrate hand-eye: {exc}", file=sys.stderr)
            return 2
        if intrinsics is None:
            print("harvest calibrate hand-eye: --intrinsics FILE is needed with --captures "
                  "(run `harvest calibrate intrinsics` first)", file=sys.stderr)
            return 2
        K = intrinsics.matrix()
        dist = np.asarray(intrinsics.distortion) if intrinsics.distortion else None
        images = [img for img, _ in pairs]
        qs = [q for _, q in pairs]
        source = f"captures:{args.captures}"
    flanges, boards, rms, views = _located_views(spec, robot, images, qs, K, dist)
    result = solve_hand_eye(flanges, boards, mode, args.method)
    if not result.ok:
        print(f"harvest calibrate hand-eye: {result.reason} ({len(boards)} of {len(images)} views showed the board)"
              + "".join(f"; {hint}" for hint in pattern_hints(views)), file=sys.stderr)
        return 1
    residuals = HandEyeResiduals(
        translation_rms_m=result.translation_rms_m, translation_max_m=max(result.translation_residuals_m),
        rotation_rms_rad=result.rotation_rms_rad, rotation_max_rad=max(result.rotation_residuals_rad),
        board_reprojection_rms_px=float(np.mean(rms)))
    fields = ({"T_base_camera": matrix(result.X), "T_flange_board": matrix(result.Y)} if mode == "eye_to_hand"
              else {"T_flange_camera": matrix(result.X), "T_base_board": matrix(result.Y)})
    cal = HandEyeCalibration(camera_id=args.camera_id, source=source, board=spec, views=result.n_views, mode=mode,
                             method=args.method, residuals=residuals, intrinsics=intrinsics,
                             robot=RobotRef(name=robot.name, description_hash=robot.description_hash), **fields)
    out = save_calibration(cal, args.output or CALIBRATION_DIR / f"{args.camera_id}-hand-eye.yaml")
    report = {"output": str(out), "mode": mode, "views": result.n_views, "of": len(images),
              "translation_rms_mm": round(result.translation_rms_m * 1000, 3),
              "rotation_rms_deg": round(float(np.degrees(result.rotation_rms_rad)), 4)}
    if truth is not None:
        dt, dr = transform_error(result.X, truth)
        report["error_vs_twin_mm"] = round(dt * 1000, 3)
        report["error_vs_twin_deg"] = round(float(np.degrees(dr)), 4)
    print(json.dumps(report))
    return 0
