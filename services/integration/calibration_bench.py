"""Hand-eye calibration accuracy in the twin: OpenCV's five AX = XB and two AX = ZB solvers side by side on the
same rendered views, at three levels of arm error about its FK pose, and (``--profile NAME|FILE``) with the
arm error of a twin error profile beside ``ideal``'s.

Each trial samples arm poses through the robot description's FK, renders the ChArUco board into
the twin's D415 where the (perturbed) arm really puts it, detects it, and solves eye-to-hand with
every method from the commanded (FK) flange poses; the error is the distance between the solved and
the twin's true T_base_camera. With a profile, the arm's true flange is off its FK pose by the twin's
own arm error model (:class:`services.twin.errors.ArmError`: a fresh per-motion offset per view,
read from the profile by :func:`services.twin.errors.load_profile`, as ``harvest bench`` reads it).
Run: ``python bench/calibration.py [--trials 8] [--views 15] [--profile field]``.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

from services.integration.result_parts import applied_parameters, beside_ideal, profile_label, write_part
from services.integration.tables import machine
from services.common.paths import shipped
from services.motion import DEFAULT_ROBOT, load_robot
from services.operator.calibration import METHODS, ROBOT_WORLD_METHODS, solve_hand_eye, transform_error
from services.integration.calibration_twin import (
    ARM_ROTATION_ERROR_RAD,
    EYE_TO_HAND_MIN_DISTANCE_M,
    board_on_flange,
    render_views,
    sample_arm_views,
    twin_truth,
)
from services.operator.charuco import board_pose, load_board
from services.twin.errors import ArmError, ErrorProfile, ProfileError

#: Arm position errors (m, standard deviation per axis): exact FK, the MyCobot's stated
#: repeatability, and the deviations the thesis measured on the real arm.
ARM_ERRORS_M = (0.0, 0.0005, 0.002)
#: The section's heading and the first seed of the trials' generators.
HEADING = "## Hand-eye calibration (twin)"
FIRST_SEED = 1000
#: The profile parameters this evaluation applies (the arm's absolute error).
ARM_PARAMETERS = ("arm_repeatability_m", "arm_sporadic_rate", "arm_sporadic_min_m", "arm_sporadic_max_m")


def run_trials(robot, spec, trials: int, views: int, *, arm_error_m: float = 0.0,
               profile: ErrorProfile | None = None) -> dict[str, tuple[list[float], list[float]]]:
    """Per method, the (translation mm, rotation deg) errors of ``trials`` eye-to-hand solves from
    ``views`` views each: the arm off its FK pose by ``arm_error_m`` (Gaussian per axis, with
    :data:`ARM_ROTATION_ERROR_RAD`) or by ``profile``'s arm error model. A trial's poses and
    images come from the same seed whatever the error, so errors compare on the same views."""
    T_true, K, size = twin_truth("d415")
    Y = board_on_flange(spec)
    errors = {m: ([], []) for m in [*METHODS, *ROBOT_WORLD_METHODS]}
    for trial in range(trials):
        rng = np.random.default_rng(FIRST_SEED + trial)
        arm = None if profile is None else ArmError(profile, seed=FIRST_SEED + trial)
        arm_views = sample_arm_views(robot, spec, K, size, "eye_to_hand", T_true, Y, views, rng,
                                     min_distance_m=EYE_TO_HAND_MIN_DISTANCE_M, arm_error_m=arm_error_m,
                                     arm_error_rad=ARM_ROTATION_ERROR_RAD if arm_error_m else 0.0, arm=arm)
        seen = [(v, b) for v, b in zip(arm_views, (board_pose(spec, im, K) for im in
                                                    render_views(spec, K, size, arm_views, rng))) if b.ok]
        F = [v.T_base_flange for v, _ in seen]
        C = [b.T_camera_board for _, b in seen]
        for m in errors:
            r = solve_hand_eye(F, C, "eye_to_hand", m)
            if r.ok:
                dt, dr = transform_error(r.X, T_true)
                errors[m][0].append(dt * 1000)
                errors[m][1].append(float(np.degrees(dr)))
    return errors


def p95(values) -> float:
    v = np.asarray(values, float)
    return float(np.percentile(v, 95)) if v.size else float("nan")


def arm_error_table(robot, spec, trials: int, views: int) -> str:
    """The solvers at the three Gaussian arm errors of :data:`ARM_ERRORS_M`."""
    rows = []
    t_start = time.perf_counter()
    for err in ARM_ERRORS_M:
        for m, (dts, drs) in run_trials(robot, spec, trials, views, arm_error_m=err).items():
            rows.append((err * 1000, m, len(dts), np.median(dts), p95(dts), np.median(drs), p95(drs)))
        print(f"arm error {err * 1000:.1f} mm done", flush=True)
    lines = [
        f"Eye-to-hand, the twin's D415 (1280x720) and the 6x5x20 mm ChArUco board on the flange; "
        f"{views} FK-sampled arm poses per trial, the same rendered views for every solver; error = "
        "solved vs the twin's true T_base_camera. Acceptance bound: 2 mm, 0.5 degree.",
        "",
        "| arm error sd (mm) | method | n trials | translation median (mm) | p95 (mm) | rotation median (deg) | p95 (deg) |",
        "|---|---|---|---|---|---|---|",
    ]
    for err, m, n, tm, tp, rm, rp in rows:
        lines.append(f"| {err:.1f} | {m} | {n} | {tm:.3f} | {tp:.3f} | {rm:.4f} | {rp:.4f} |")
    lines += ["", f"Machine: {machine()}; {time.perf_counter() - t_start:.0f} s wall. "
              "Run: `python bench/calibration.py`."]
    return "\n".join(lines)


def profile_table(robot, spec, trials: int, views: int, profiles: list[ErrorProfile]) -> str:
    """The solvers with each profile's arm error, side by side on the same views."""
    t_start = time.perf_counter()
    results = [run_trials(robot, spec, trials, views, profile=p) for p in profiles]
    other = profiles[-1]
    names = " beside ".join(f"`{p.name}`" for p in profiles[::-1])
    cols = " | ".join(f"{p.name}: translation median / p95 (mm) | rotation median / p95 (deg)" for p in profiles)
    lines = [
        f"### Twin profile {names} (`python bench/calibration.py --profile {other.name}`)",
        "",
        f"The same solvers on the same commanded poses and images ({views} views per trial, trials seeded from "
        f"{FIRST_SEED}), the arm's true flange off its FK pose by the twin's arm error model under each profile "
        "(a fresh per-motion offset per view; the model perturbs position only); the calibration is solved "
        "from the commanded poses, as a real controller reports them. Profiles: "
        + ", ".join(profile_label(p) for p in profiles)
        + f". The board image noise (2 grey levels) is the same on every profile: no profile sets an image "
        f"noise. Machine: {machine()}; load average {os.getloadavg()[0]:.1f} at the end; "
        f"{time.perf_counter() - t_start:.0f} s wall.",
        "",
        f"| method | n trials | {cols} |",
        "|---|---|" + "---|---|" * len(profiles),
    ]
    for m in results[0]:
        cells = []
        for res in results:
            dts, drs = res[m]
            cells.append(f"{np.median(dts):.3f} / {p95(dts):.3f} | {np.median(drs):.4f} / {p95(drs):.4f}")
        lines.append(f"| {m} | {'/'.join(str(len(r[m][0])) for r in results)} | " + " | ".join(cells) + " |")
    lines += ["", applied_parameters(other, ARM_PARAMETERS)]
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--trials", type=int, default=8)
    ap.add_argument("--views", type=int, default=15)
    ap.add_argument("--profile", help="twin error profile (a name under deploy/twin/profiles/ or a YAML file): "
                                      "its arm error beside ideal's, instead of the Gaussian arm-error table")
    ap.add_argument("--no-write", action="store_true", help="print only")
    args = ap.parse_args(argv)
    robot = load_robot(shipped(DEFAULT_ROBOT))
    spec = load_board("hand-eye")
    if args.profile:
        try:
            profiles = beside_ideal(args.profile)
        except ProfileError as exc:
            print(f"calibration bench: {exc}", file=sys.stderr)
            return 2
        part, text = f"profile-{profiles[-1].name}", profile_table(robot, spec, args.trials, args.views, profiles)
    else:
        part, text = "arm", arm_error_table(robot, spec, args.trials, args.views)
    print(text)
    if not args.no_write:
        write_part("calibration", HEADING, part, text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
