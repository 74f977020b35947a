"""The worst moment for the motion service to die: SIGKILLed in the middle of a move. Nothing is
left to send STOP, so the arm stops by design: it was never commanded more than the horizon
(0.25 s of motion) ahead of where it was. Measured on the twin's truth, median of 5 kills; then
``harvest motion stop-arm``, as the launcher and systemd's ExecStopPost= run it, stops a moving arm."""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from schemas.base import Header
from schemas.motion import ExecuteRequest, ExecuteResult, PlanRequest, PlanResult
from services.common.bus import NoReply
from services.motion import load_robot
from services.motion.sim_arm import SimArmConfig, SimulatedArm, serve_arm_pty
from tests.support.waiting import wait_until

ROOT = Path(__file__).resolve().parents[2]
CONFIG = ROOT / "deploy" / "config" / "motion.yaml"
#: Issue 15's acceptance: the arm stops within 300 ms of the kill (median of 5).
STOP_WITHIN_S = 0.3
KILLS = 5
#: How often the arm's motion is polled (s): the run-on after the kill is measured to this.
ARM_POLL_S = 0.002


def start_motion(env, log):
    return subprocess.Popen([sys.executable, "-m", "services.cli", "motion", "--config", str(CONFIG)], cwd=ROOT,
                            env=env, stdout=log, stderr=subprocess.STDOUT)


def test_motion_killed_mid_move_leaves_the_arm_stopped_within_the_horizon(router_endpoint, make_bus, tmp_path):
    robot = load_robot(ROOT / "deploy" / "robots" / "mycobot_pro_320.yaml")
    arm = SimulatedArm(robot, SimArmConfig(deviation_probability=0.0))  # the description's 180 deg/s joints
    link = tmp_path / "arm"
    server = serve_arm_pty(arm, link=link)
    env = dict(os.environ, HARVEST_PORT=str(link), HARVEST_ROBOT="test",
               HARVEST_BUS__CONNECT=f'["{router_endpoint}"]', HARVEST_CACHE_DIR=str(tmp_path / "cache"))
    orch = make_bus("orchestrator")
    orch.declare_alive()
    # One presence monitor for the whole test: a fresh one per poll would add a subscriber each
    # time and could answer before its history (the token still there) has arrived.
    presence = orch.watch_alive()
    run_on, travel = [], []
    log = open(tmp_path / "motion.log", "ab")
    try:
        for i in range(KILLS):
            proc = start_motion(env, log)
            try:
                assert presence.wait_for(["motion"], timeout=90), "motion did not come up"
                kind = "discard" if i % 2 == 0 else "home"
                plan = orch.query(orch.keys.motion_plan(), PlanRequest(header=Header(), target_id="t", kind=kind),
                                  PlanResult, timeout=20)
                assert plan.ok, plan.reason
                def execute(plan_id=plan.plan_id):
                    try:
                        orch.query(orch.keys.motion_execute(), ExecuteRequest(header=Header(), plan_id=plan_id),
                                   ExecuteResult, timeout=15)
                    except NoReply:
                        pass  # the service was killed before it could answer: expected

                threading.Thread(target=execute, daemon=True).start()
                assert wait_until(arm.is_moving, 10.0, ARM_POLL_S), "the arm never started"
                time.sleep(0.4)  # well into the move (home <-> discard takes about 1.6 s at 30 %)
                assert arm.is_moving()
                q_kill = arm.true_joints()
                proc.send_signal(signal.SIGKILL)
                t_kill = time.monotonic()
                assert wait_until(lambda: not arm.is_moving(), 5.0, ARM_POLL_S)
                run_on.append(time.monotonic() - t_kill)
                travel.append(math.degrees(float(np.abs(arm.true_joints() - q_kill).max())))
                proc.wait(timeout=10)
                wait_until(lambda: not presence.is_alive("motion"), 10.0, 0.05)
            finally:
                if proc.poll() is None:
                    proc.kill()
                    proc.wait(timeout=10)
    finally:
        log.close()
        server.close()
    print(f"run-on after SIGKILL: {[round(t * 1e3) for t in run_on]} ms, joint travel {[round(d, 1) for d in travel]} deg")
    assert float(np.median(run_on)) <= STOP_WITHIN_S, (run_on, (tmp_path / "motion.log").read_text()[-3000:])
    # 0.25 s at 30 % of 180 deg/s is 13.5 deg: the arm never went further than its horizon.
    assert max(travel) <= 0.25 * 0.3 * 180 + 1.0, travel


def test_stop_arm_as_the_launcher_calls_it_stops_a_moving_arm(tmp_path):
    robot = load_robot(ROOT / "deploy" / "robots" / "mycobot_pro_320.yaml")
    arm = SimulatedArm(robot, SimArmConfig(deviation_probability=0.0), powered=True)
    link = tmp_path / "arm"
    with serve_arm_pty(arm, link=link):
        from services.motion import protocol as P

        arm.handle(P.Frame(P.Command.SEND_ANGLES, P.encode_angles(np.degrees(robot.discard_q)) + bytes([5])))
        assert arm.is_moving()
        env = dict(os.environ, HARVEST_PORT=str(link))
        done = subprocess.run([sys.executable, "-m", "services.cli", "motion", "stop-arm", "--config", str(CONFIG)],
                              cwd=ROOT, env=env, capture_output=True, text=True, timeout=60)
        assert done.returncode == 0, done.stderr
        assert "acknowledged" in done.stdout
        assert not arm.is_moving()
    # No arm there: a clear error and exit 2, for the unit's log.
    env = dict(os.environ, HARVEST_PORT=str(tmp_path / "absent"))
    done = subprocess.run([sys.executable, "-m", "services.cli", "motion", "stop-arm", "--config", str(CONFIG)],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and "cannot open arm port" in done.stderr
