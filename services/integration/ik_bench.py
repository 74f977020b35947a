"""IK benchmark: our seeded, batched DLS solver against modern_robotics.IKinSpace (and
roboticstoolbox-python's compiled ik_LM when it is installed), in one process, on the same
targets and seeds. Also the seed database's build and cache-load times.

Targets: tool poses of random collision-free joint configurations within the limits of the
MyCobot Pro 320 description (so every target is reachable). Success: position < 1 mm and
orientation < 1 degree, within the joint limits. The references start from one seed, the one
our database ranks nearest (and, for modern_robotics, also the home configuration); ours tries
its 10 nearest at once (and 150 more for the few it misses). BLAS runs one thread for all.

With ``--profile NAME|FILE`` (a twin error profile, read by :func:`services.twin.errors.load_profile`
as ``harvest bench`` reads it) it measures instead where the tool lands on each profile beside
``ideal``: the nominal model's IK solution goes over the wire (0.01 degree, as the driver sends it)
and the arm puts the tool where the twin's arm error model (:class:`services.twin.errors.ArmError`,
a fresh per-motion offset per target) moves the nominal FK pose of those joints.

Run: ``python bench/ik.py [--n 1000] [--profile field]``; writes ``bench/results/ik.md``.
"""

from __future__ import annotations

import os

# One BLAS thread for every solver: numpy's small solves and SVDs otherwise spin threads that, on a
# shared machine, cost more than the arithmetic, and unevenly between the solvers compared.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import math
import sys
import tempfile
import time

import numpy as np

from services.integration.result_parts import applied_parameters, beside_ideal, profile_label, write_part
from services.integration.tables import machine
from services.common.paths import shipped
from services.motion import DEFAULT_ROBOT, load_robot
from services.motion import protocol as wire
from services.motion.drivers import DEGREE_DIGITS
from services.motion.ik import SeedDatabase
from services.twin.errors import ArmError, ErrorProfile, ProfileError


POS_TOL_M = 1e-3
ORI_TOL_RAD = math.radians(1.0)
HEADING = "## IK (motion)"
#: The profile parameters the landing error applies (the arm's absolute error).
ARM_PARAMETERS = ("arm_repeatability_m", "arm_sporadic_rate", "arm_sporadic_min_m", "arm_sporadic_max_m")


def pose_error(T: np.ndarray, T_goal: np.ndarray) -> tuple[float, float]:
    pos = float(np.linalg.norm(T[:3, 3] - T_goal[:3, 3]))
    ang = float(math.acos(np.clip((np.trace(T[:3, :3].T @ T_goal[:3, :3]) - 1) / 2, -1, 1)))
    return pos, ang


def summarise(name: str, times: list[float], ok: list[bool], cpu: list[float]) -> dict:
    t = np.array(times) * 1e3
    return {"name": name, "n": len(t), "median_ms": float(np.median(t)), "p95_ms": float(np.percentile(t, 95)),
            "cpu_median_ms": float(np.median(cpu)) * 1e3, "success": float(np.mean(ok))}


def make_targets(robot, n: int, seed: int):
    rng = np.random.default_rng(seed)
    Q = rng.uniform(robot.joint_limits[:, 0], robot.joint_limits[:, 1], size=(3 * n, robot.n_joints))
    Q = Q[~robot.self_collides(Q)][:n]
    return robot.fk(Q)


def bench_ours(robot, targets):
    times, ok, cpu = [], [], []
    for T in targets:
        c0, t0 = time.process_time(), time.perf_counter()
        res = robot.ik(T, free_roll=False)
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
        good = res.ok
        if good:
            pe, oe = pose_error(robot.fk(res.q), T)
            good = pe < POS_TOL_M and oe < ORI_TOL_RAD and robot.within_limits(res.q) and not robot.self_collides(res.q)
        ok.append(bool(good))
    return summarise("ours: seeded batched DLS (10 seeds at once, limits, self-collision)", times, ok, cpu)


def bench_modern_robotics(robot, targets, seeds, label="1 seed: our nearest"):
    import modern_robotics as mr

    S = robot.model.screws.T
    times, ok, ok_limits, cpu = [], [], [], []
    for T, q0 in zip(targets, seeds):
        c0, t0 = time.process_time(), time.perf_counter()
        q, success = mr.IKinSpace(S, robot.M, T, q0, 1e-3, 1e-4)
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
        pe, oe = pose_error(robot.fk(q), T)
        good = bool(success) and pe < POS_TOL_M and oe < ORI_TOL_RAD
        ok.append(good)
        # IKinSpace ignores limits and wraps nothing: count the solutions a real arm could take.
        q_wrapped = (np.asarray(q) + math.pi) % (2 * math.pi) - math.pi
        ok_limits.append(good and bool(robot.within_limits(q_wrapped)))
    out = summarise(f"modern_robotics.IKinSpace ({label})", times, ok, cpu)
    out["success_within_limits"] = float(np.mean(ok_limits))
    return out


def bench_rtb(robot, targets, seeds):
    """roboticstoolbox-python's compiled ik_LM on the same chain (built from the same MDH rows)."""
    try:
        import roboticstoolbox as rtb
        from spatialmath import SE3
    except Exception as exc:  # noqa: BLE001 - any import failure means "not available here"
        return None, f"roboticstoolbox-python not importable: {type(exc).__name__}: {exc}"
    import yaml

    raw = yaml.safe_load((shipped(DEFAULT_ROBOT)).read_text())
    links = [
        rtb.RevoluteMDH(d=r["d_m"], a=r["a_m"], alpha=r["alpha_rad"], offset=r["offset_rad"], qlim=lim)
        for r, lim in zip(raw["kinematics"]["dh"], robot.joint_limits)
    ]
    arm = rtb.DHRobot(links, name="mycobot_pro_320", tool=SE3(*raw["tool"]["xyz_m"]))
    ets = arm.ets()
    # Same chain: check before timing anything.
    qs = np.random.default_rng(0).uniform(-1, 1, size=(5, robot.n_joints))
    err = max(float(np.abs(np.asarray(ets.fkine(q)) - robot.fk(q)).max()) for q in qs)
    if err > 1e-9:
        return None, f"roboticstoolbox model disagrees with ours by {err:.2e}; not benchmarked"
    times, ok, cpu = [], [], []
    for T, q0 in zip(targets, seeds):
        c0, t0 = time.process_time(), time.perf_counter()
        sol = ets.ik_LM(T, q0=q0, ilimit=30, slimit=1, tol=1e-8, joint_limits=True)
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
        if hasattr(sol, "success"):  # an IKSolution object (newer releases)
            q, success = np.asarray(sol.q), bool(sol.success)
        else:  # the compiled tuple (q, success, iterations, searches, residual)
            q, success = np.asarray(sol[0]), bool(sol[1])
        pe, oe = pose_error(robot.fk(q), T)
        ok.append(bool(success) and pe < POS_TOL_M and oe < ORI_TOL_RAD and bool(robot.within_limits(q)))
    return summarise("roboticstoolbox ets.ik_LM (compiled, 1 seed: our nearest, limits)", times, ok, cpu), ""


def wire_joints(q) -> np.ndarray:
    """The joints (rad) the arm is sent for ``q`` (rad): degrees rounded to 1e-6 and truncated to
    the wire's 0.01 degree, as :meth:`services.motion.drivers.MyCobotDriver.send_joints` sends them."""
    return np.radians([wire.quantise_deg(round(math.degrees(float(v)), DEGREE_DIGITS)) for v in q])


def landing_errors(robot, targets, profile: ErrorProfile, seed: int) -> dict:
    """Where the tool lands for each target: the nominal model's IK solution, sent over the wire,
    its nominal FK pose moved by the twin's arm error under ``profile`` (one motion per target,
    generator seeded by ``seed``). Position errors in mm, orientation errors in degrees."""
    arm = ArmError(profile, seed=seed)
    pos, ang, unsolved = [], [], 0
    for T in targets:
        res = robot.ik(T, free_roll=False)
        if not res.ok:
            unsolved += 1
            continue
        arm.motion_started()
        pe, oe = pose_error(arm.apply(robot.fk(wire_joints(res.q))), T)
        pos.append(1e3 * pe)
        ang.append(math.degrees(oe))
    return {"n": len(targets), "unsolved": unsolved, "pos_mm": np.array(pos), "ang_deg": np.array(ang)}


def landing_table(robot, targets, profiles: list[ErrorProfile], seed: int) -> str:
    """The landing-error distributions of each profile side by side on the same targets."""
    t0 = time.perf_counter()
    rows = [landing_errors(robot, targets, p, seed) for p in profiles]
    other = profiles[-1]
    names = " beside ".join(f"`{p.name}`" for p in profiles[::-1])

    def row(label, cell):
        return f"| {label} | " + " | ".join(cell(r) for r in rows) + " |"

    def pct(v, q):
        return float(np.percentile(v, q)) if v.size else float("nan")

    lines = [
        f"### Where the tool lands, twin profile {names} (`python bench/ik.py --profile {other.name}`)",
        "",
        f"The same {len(targets)} targets as above (seed {seed}): our IK on the nominal model, the joints sent "
        "over the wire (0.01 deg), the tool where the twin's arm error model under each profile moves the nominal "
        "FK pose of those joints (one motion per target). Profiles: " + ", ".join(profile_label(p) for p in profiles)
        + f". Machine: {machine()}; load average {os.getloadavg()[0]:.1f} at the end; "
        f"{time.perf_counter() - t0:.0f} s wall.",
        "",
        "| figure | " + " | ".join(f"`{p.name}`" for p in profiles) + " |",
        "|---|" + "---|" * len(profiles),
        row("targets (IK unsolved)", lambda r: f"{r['n']} ({r['unsolved']})"),
        row("**position error: median / p95 / max (mm)**",
            lambda r: f"**{pct(r['pos_mm'], 50):.3f} / {pct(r['pos_mm'], 95):.3f} / {pct(r['pos_mm'], 100):.3f}**"),
        row("landed within 1 mm", lambda r: f"{100 * float(np.mean(r['pos_mm'] < 1.0)):.1f} %"),
        row("orientation error: median / p95 (deg)",
            lambda r: f"{pct(r['ang_deg'], 50):.4f} / {pct(r['ang_deg'], 95):.4f}"),
        "",
        applied_parameters(other, ARM_PARAMETERS) + " No profile sets kinematic parameter errors (joint zero offsets, link "
        "lengths), encoder resolution beyond the wire's or backlash: Elephant publishes the repeatability only "
        "(services/twin/README.md), so the twin's arm error is task-space and perturbs position only; the "
        "orientation error is the solver's and the wire's on every profile.",
    ]
    return "\n".join(lines)


def bench_database(robot, reps: int = 3):
    with tempfile.TemporaryDirectory() as tmp:
        old = os.environ.get("HARVEST_CACHE_DIR")
        os.environ["HARVEST_CACHE_DIR"] = tmp
        try:
            build = []
            for _ in range(reps):
                t0 = time.perf_counter()
                SeedDatabase.build(robot)
                build.append(time.perf_counter() - t0)
            SeedDatabase.load_or_build(robot)  # writes the cache
            load = []
            for _ in range(5):
                t0 = time.perf_counter()
                db = SeedDatabase.load_or_build(robot)
                load.append(time.perf_counter() - t0)
                assert db.from_cache
        finally:
            if old is None:
                os.environ.pop("HARVEST_CACHE_DIR", None)
            else:
                os.environ["HARVEST_CACHE_DIR"] = old
    return float(np.median(build)), float(np.median(load))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--n", type=int, default=1000, help="targets")
    ap.add_argument("--seed", type=int, default=2024)
    ap.add_argument("--no-write", action="store_true", help="print only")
    ap.add_argument("--profile", help="twin error profile (a name under deploy/twin/profiles/ or a YAML file): "
                                      "where the tool lands on it beside ideal, instead of the solver comparison")
    args = ap.parse_args(argv)

    robot = load_robot(shipped(DEFAULT_ROBOT))
    if args.profile:
        try:
            profiles = beside_ideal(args.profile)
        except ProfileError as exc:
            print(f"ik bench: {exc}", file=sys.stderr)
            return 2
        text = landing_table(robot, make_targets(robot, args.n, args.seed), profiles, args.seed)
        print(text)
        if not args.no_write:
            write_part("ik", HEADING, f"profile-{profiles[-1].name}", text)
        return 0
    build_s, load_s = bench_database(robot)
    robot.solver  # load the cached database outside the timed loop
    targets = make_targets(robot, args.n, args.seed)
    seeds = np.array([robot.solver.db.q[robot.solver.db.nearest(T, 1)[0]] for T in targets])
    for T in targets[:20]:  # warm up caches and lazy imports
        robot.ik(T)
    rows = [bench_ours(robot, targets), bench_modern_robotics(robot, targets, seeds),
            bench_modern_robotics(robot, targets, np.tile(robot.home, (len(targets), 1)), "1 seed: home")]
    rtb_row, rtb_note = bench_rtb(robot, targets, seeds)
    if rtb_row:
        rows.append(rtb_row)
    ours, ref = rows[0], rows[1]
    speedup = ref["median_ms"] / ours["median_ms"]
    speedup_home = rows[2]["median_ms"] / ours["median_ms"]
    lines = [
        f"Machine: {machine()}. {args.n} targets: tool poses of random collision-free configurations",
        "of the MyCobot Pro 320 description (all reachable). Success = position < 1 mm and orientation",
        "< 1 deg (ours also within limits and collision-free, checked). One process, same targets; the",
        "references start from one seed: the one our database ranks nearest, or (second IKinSpace row)",
        "the home configuration. Times are per target: wall clock (median, p95) and this process's",
        "CPU time (median), since the machine was shared (load average",
        f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} cores at the end of the run).",
        "",
        "| solver | n | median ms | p95 ms | median CPU ms | success |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        extra = f" ({r['success_within_limits'] * 100:.1f} % within limits)" if "success_within_limits" in r else ""
        lines.append(f"| {r['name']} | {r['n']} | {r['median_ms']:.3f} | {r['p95_ms']:.3f} | "
                     f"{r['cpu_median_ms']:.3f} | {r['success'] * 100:.1f} %{extra} |")
    lines += [
        "",
        f"Median speed-up over modern_robotics, wall clock: {speedup:.1f}x from the same nearest seed, "
        f"{speedup_home:.1f}x against it starting from home; in CPU time (steadier on a shared machine): "
        f"{ref['cpu_median_ms'] / ours['cpu_median_ms']:.1f}x and {rows[2]['cpu_median_ms'] / ours['cpu_median_ms']:.1f}x.",
        f"Seed database (6000 collision-free configurations): build {build_s * 1e3:.0f} ms (median of 3),"
        f" load from the on-disk cache {load_s * 1e3:.1f} ms (median of 5).",
    ]
    if rtb_note:
        lines += ["", f"roboticstoolbox-python ik_LM: {rtb_note}"]
    text = "\n".join(lines)
    print(text)
    if not args.no_write:
        write_part("ik", HEADING, "bench", text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
