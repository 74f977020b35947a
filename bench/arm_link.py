"""Arm serial link benchmark: what one angle read costs through the MyCobot driver.

Over the twin's pseudo-terminal: the pty round trip itself (a GET_ANGLES frame written and its
17-byte answer read back with raw os calls, the floor), the driver's ``read_joints`` with the twin
answering at once (the driver's own cost; target < 3 ms), and with the cell twin's default reply
latency (wire time at 115200 baud plus the assumed 2 ms controller latency), and an acknowledged
``send_joints``. Each read row says how far it is beyond what the twin models (the answer's wire
time plus its reply latency): the driver's and the line's own cost. ``--before REV`` also serves
the reads with the twin's pty server as it was at git revision REV, interleaved in blocks with
today's in the same run, so the two are compared on the same load. ``--port`` measures a real
arm instead (reads only; nothing moves).

Run: ``python bench/arm_link.py [--n 1000] [--before REV] [--port /dev/ttyUSB0]``; writes
``bench/results/arm_link.md``.
"""

from __future__ import annotations

import argparse
import os
import select
import subprocess
import sys
import time
import types
from pathlib import Path

import numpy as np


from services.integration.tables import machine, write_section
from services.motion import load_robot
from services.motion import protocol as P
from services.motion.drivers import DriverTiming, MyCobotDriver
from services.motion.sim_arm import BITS_PER_BYTE, SimArmConfig, SimulatedArm

ROOT = Path(__file__).resolve().parents[1]
ROBOT = ROOT / "deploy" / "robots" / "mycobot_pro_320.yaml"
SIM_ARM = "services/motion/sim_arm.py"
#: Blocks the reads of each case are split into, run in turn across the cases, so a change in the
#: machine's load during the run falls on every case alike.
BLOCKS = 10
#: Target of issue 16: an angle read over the twin's pty under 3 ms.
TARGET_MS = 3.0


def row(name: str, values_s: list[float], note: str = "") -> str:
    ms = np.asarray(values_s) * 1000.0
    return f"| {name} | {len(ms)} | {np.median(ms):.3f} | {np.percentile(ms, 95):.3f} | {note} |"


def sim_arm_at(rev: str) -> types.ModuleType:
    """``services.motion.sim_arm`` as it was at git revision ``rev`` (for the before/after rows)."""
    src = subprocess.run(["git", "show", f"{rev}:{SIM_ARM}"], cwd=ROOT, capture_output=True, text=True,
                         check=True).stdout
    name = f"sim_arm_at_{rev}"
    mod = types.ModuleType(name)
    sys.modules[name] = mod  # dataclasses look their module up by name
    exec(compile(src, f"{rev}:{SIM_ARM}", "exec"), mod.__dict__)
    return mod


def modelled_s(cfg) -> float:
    """What the twin models for one angle read (s): the request's and the 17-byte answer's wire
    time plus latency (:func:`services.motion.sim_arm.answer_delay_s`; a twin of an earlier
    revision without it modelled the answer's wire time only)."""
    request = len(P.encode_frame(P.Command.GET_ANGLES))
    answer = len(P.encode_frame(P.Command.GET_ANGLES, bytes(12)))
    delay = getattr(sys.modules.get(type(cfg).__module__), "answer_delay_s", None)
    if delay is None:
        return cfg.reply_latency_s + answer * BITS_PER_BYTE / cfg.baud
    return delay(cfg, request, answer)


def read_row(name: str, values_s: list[float], cfg) -> str:
    ms = np.asarray(values_s) * 1000.0
    model = modelled_s(cfg) * 1000.0
    target = f"; target < {TARGET_MS:g} ms: {'met' if np.median(ms) < TARGET_MS else 'NOT met'}"
    return (f"| {name} | {len(ms)} | {np.median(ms):.3f} | {np.percentile(ms, 95):.3f} | "
            f"{model:.3f} | {np.median(ms) - model:.3f} | {cfg.reply_latency_s * 1e3:g} ms latency{target} |")


def timed(fn, n: int) -> list[float]:
    fn()  # warm
    out = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def raw_pty_round_trip(n: int) -> list[float]:
    """The floor: one request and a 17-byte answer through a pty, raw os calls, no driver."""
    master, slave = os.openpty()
    import tty

    tty.setraw(slave)
    request = P.encode_frame(P.Command.GET_ANGLES)
    answer = P.encode_frame(P.Command.GET_ANGLES, bytes(12))
    out = []
    try:
        for _ in range(n + 1):
            t0 = time.perf_counter()
            os.write(slave, request)
            got = b""
            while len(got) < len(request):
                select.select([master], [], [], 1.0)
                got += os.read(master, 64)
            os.write(master, answer)
            got = b""
            while len(got) < len(answer):
                select.select([slave], [], [], 1.0)
                got += os.read(slave, 64)
            out.append(time.perf_counter() - t0)
    finally:
        os.close(master)
        os.close(slave)
    return out[1:]


def interleaved_reads(cases: dict[str, object], n: int) -> dict[str, list[float]]:
    """``n`` timed calls of each case's read, in :data:`BLOCKS` blocks taken in turn."""
    out: dict[str, list[float]] = {name: [] for name in cases}
    for name, fn in cases.items():
        fn()  # warm
    per_block = max(1, n // BLOCKS)
    for _ in range(BLOCKS):
        for name, fn in cases.items():
            for _ in range(per_block):
                t0 = time.perf_counter()
                fn()
                out[name].append(time.perf_counter() - t0)
    return out


class LoopbackPort:
    """An in-memory port whose controller answers every write at once with a GET_ANGLES reply:
    the driver's own Python per read, with no system call and no thread wake-up."""

    REPLY = P.encode_frame(P.Command.GET_ANGLES, bytes(12))

    def __init__(self, *args, **kwargs):
        self.buf, self.rts = b"", True

    def open(self) -> None: ...
    def close(self) -> None: ...
    def flush(self) -> None: ...

    def reset_input_buffer(self) -> None:
        self.buf = b""

    def write(self, frame: bytes) -> int:
        self.buf += self.REPLY
        return len(frame)

    @property
    def in_waiting(self) -> int:
        return len(self.buf)

    def read(self, n: int) -> bytes:
        out, self.buf = self.buf[:n], self.buf[n:]
        return out


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=1000, help="reads per case")
    ap.add_argument("--before", default="", help="git revision whose twin pty server to compare with")
    ap.add_argument("--port", default="", help="a real arm's serial port: measure its reads instead")
    args = ap.parse_args()
    robot = load_robot(ROBOT)
    timing = DriverTiming()
    rows = []
    if args.port:
        driver = MyCobotDriver(args.port, robot.joint_limits, timing=timing)
        rows.append(row(f"read_joints on {args.port}", timed(driver.read_joints, args.n)))
        driver.close()
        table = ["| measurement | n | median ms | p95 ms | note |", "|---|---|---|---|---|", *rows]
    else:
        floor = row("raw pty round trip, one thread (os.write/os.read, no driver, no thread switch)",
                    raw_pty_round_trip(args.n), "floor")
        loop = MyCobotDriver("loopback", robot.joint_limits, timing=timing, open_port=LoopbackPort)
        own = row("driver read_joints on an in-memory loopback port (the driver's own Python)",
                  timed(loop.read_joints, args.n), "no system call, no wake-up")
        twins = [("today", sys.modules[SimulatedArm.__module__])]
        if args.before:
            rev = subprocess.run(["git", "rev-parse", "--short", args.before], cwd=ROOT, capture_output=True,
                                 text=True, check=True).stdout.strip()
            twins.insert(0, (f"at {rev} (before)", sim_arm_at(rev)))
        servers, drivers, cases, cfgs = [], [], {}, {}
        for latency, label in ((0.0, "twin answering at once"), (None, "cell twin default latency")):
            for tag, mod in twins:
                cfg = mod.SimArmConfig() if latency is None else mod.SimArmConfig(reply_latency_s=latency)
                server = mod.serve_arm_pty(mod.SimulatedArm(robot, cfg, powered=True))
                driver = MyCobotDriver(server.port_path, robot.joint_limits, timing=timing)
                servers.append(server)
                drivers.append(driver)
                name = f"driver read_joints, {label}, pty server {tag}"
                cases[name], cfgs[name] = driver.read_joints, cfg
        try:
            costs = interleaved_reads(cases, args.n)
            read_rows = [read_row(name, costs[name], cfgs[name]) for name in cases]
            q = robot.home.copy()
            send = row("driver send_joints (acknowledged), twin at once, pty server today",
                       timed(lambda: drivers[len(twins) - 1].send_joints(q, 0.3), min(args.n, 300)))
        finally:
            for d in drivers:
                d.close()
            for s_ in servers:
                s_.close()
        table = ["| measurement | n | median ms | p95 ms | twin models ms | beyond model ms | note |",
                 "|---|---|---|---|---|---|---|", *read_rows,
                 "", "| measurement | n | median ms | p95 ms | note |", "|---|---|---|---|---|", floor, own, send]
    md = "\n".join([
        "## Arm serial link (`bench/arm_link.py`)",
        "",
        f"Machine: {machine()}. Date: {time.strftime('%Y-%m-%d')}. Command: `python bench/arm_link.py "
        f"--n {args.n}{' --before ' + args.before if args.before else ''}`. The MyCobot driver "
        "(`services/motion/drivers.py`) over the arm twin's pseudo-terminal, default `DriverTiming`. "
        "\"Twin models\" is the request's and the answer's wire time (5 B and 17 B at 115200 baud, 8N1; "
        "a pseudo-terminal delivers both at once, so the twin waits them out) plus the twin's reply "
        "latency; \"beyond model\" is the median minus that: the driver's and the pty line's own cost. "
        f"The twin's default {SimArmConfig().reply_latency_s * 1e3:g} ms reply latency is an assumption (no "
        f"320 figure is published); with it the model alone ({modelled_s(SimArmConfig()) * 1e3:.2f} ms) is "
        f"{'above' if modelled_s(SimArmConfig()) * 1e3 >= TARGET_MS else 'below'} the {TARGET_MS:g} ms target. "
        "Beyond the model go thread wake-ups (the twin's, to send an answer when due, and the driver's, "
        "when it arrives) and the port's system calls; the driver's own Python is the loopback row. Since the "
        "\"before\" revision the twin serves its line from one thread that sleeps in `select` until the "
        "next byte or the next answer's due time (with 1 us timer slack), instead of handing each "
        "answer to a writer thread.",
        "",
        *table,
    ])
    print(md)
    write_section("arm_link", md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
