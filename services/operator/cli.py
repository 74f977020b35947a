"""``harvest record``, ``harvest replay``, ``harvest view`` and ``harvest calibrate {intrinsics,hand-eye}``.

Heavy imports (mcap, foxglove, OpenCV, zenoh) stay inside the command functions so
``harvest --help`` stays fast.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path
from services.common.paths import shipped

log = logging.getLogger("harvest.operator")


def _bus_settings(args):
    from services.common.config import ServiceSettings, load_settings

    return load_settings(ServiceSettings, args.config)


# -- harvest record ------------------------------------------------------------------------------
def cmd_record(args) -> int:
    from services.common.runtime import ServiceRuntime
    from services.operator.recorder import Recorder, open_writer
    from services.operator.recording import foxglove_available

    settings = _bus_settings(args)
    if not args.no_foxglove and not foxglove_available():
        print("harvest record: foxglove-sdk is not installed; writing the harvest channels only", file=sys.stderr)
    try:
        writer = open_writer(args.output, chunk_bytes=args.chunk_bytes, flush_period_s=args.flush_period,
                             compression=args.compression, foxglove=not args.no_foxglove, fsync=args.fsync)
    except OSError as exc:
        print(f"harvest record: cannot write {args.output}: {exc.strerror}", file=sys.stderr)
        return 2
    with ServiceRuntime(args.name, settings) as rt:
        recorder = Recorder(rt.bus.session, args.keyexpr, writer)
        recorder.start()
        rt.ready()
        log.info("recording %s into %s", " ".join(args.keyexpr), args.output)
        deadline = time.monotonic() + args.duration if args.duration else None
        while rt.running() and (deadline is None or time.monotonic() < deadline):
            rt.watchdog()
            rt.wait(0.1)
        recorder.stop()
        counts = dict(writer.counts, received=recorder.received, dropped=recorder.dropped,
                      write_errors=recorder.write_errors)
        log.info("recording closed: %s", counts)
        print(json.dumps({"output": str(args.output), **counts}), flush=True)
    return 0


# -- harvest replay ------------------------------------------------------------------------------
def cmd_replay(args) -> int:
    import zenoh

    from services.common.runtime import ServiceRuntime
    from services.operator.recorder import replay
    from services.operator.recording import RecordingError, read_recording, summarize

    try:
        messages, report = read_recording(args.recording)
    except RecordingError as exc:
        print(f"harvest replay: {exc}", file=sys.stderr)
        return 2
    if args.only:
        wanted = [zenoh.KeyExpr(k) for k in args.only]
        messages = [m for m in messages if any(w.intersects(zenoh.KeyExpr(m.key)) for w in wanted)]
    if not report.complete:
        print(f"harvest replay: {args.recording} has no footer (recorder stopped abruptly); "
              f"replaying the {len(messages)} messages of its complete chunks ({report.reason})", file=sys.stderr)
    if args.info:
        s = summarize(messages, report)
        print(json.dumps({"complete": report.complete, "messages": len(messages), "duration_s": s.duration_s,
                          "keys": {k: {"count": n, "schema": s.schemas[k]} for k, n in s.per_key.items()}}, indent=2))
        return 0
    if args.loop < 1 or (not args.fast and args.rate <= 0):
        print("harvest replay: --loop must be >= 1 and --rate > 0", file=sys.stderr)
        return 2
    settings = _bus_settings(args)
    with ServiceRuntime(args.name, settings) as rt:
        if args.wait_for:
            mon = rt.bus.watch_alive()
            if not mon.wait_for(args.wait_for, timeout=args.wait_timeout):
                print(f"harvest replay: {sorted(set(args.wait_for) - mon.alive)} not alive after "
                      f"{args.wait_timeout:.0f} s", file=sys.stderr)
                return 3
        rt.ready()
        if args.delay:
            rt.wait(args.delay)
        result = None
        for _ in range(args.loop):
            result = replay(rt.bus.session, messages, rate=None if args.fast else args.rate, wait=rt.wait)
            if not rt.running():
                break
        print(json.dumps({"put": result.put, "keys": result.keys, "duration_s": round(result.duration_s, 3),
                          "max_lag_s": round(result.max_lag_s, 4)}), flush=True)
    return 0


# -- harvest view -------------------------------------------------------------------------------
def cmd_view(args) -> int:
    from services.common.runtime import ServiceRuntime
    from services.operator.view import LiveView

    settings = _bus_settings(args)
    robot = None
    if not args.no_robot:
        from services.motion import load_robot

        robot = load_robot(args.robot or shipped("deploy/robots/mycobot_pro_320.yaml"))
    with ServiceRuntime(args.name, settings) as rt:
        keys = args.keyexpr or [f"harvest/{settings.robot}/**"]
        view = LiveView(rt.bus.session, keys, host=args.host, port=args.port, robot=robot)
        view.start()
        rt.ready()
        print(f"Foxglove live view: open Foxglove and connect to ws://{args.host}:{view.port}", flush=True)
        while rt.running():
            rt.watchdog()
            rt.wait(0.2)
        view.stop()
    return 0


# -- harvest calibrate ---------------------------------------------------------------------------
def cmd_calibrate_intrinsics(args) -> int:
    from services.operator.calibrate_cli import run_intrinsics

    return run_intrinsics(args)


def cmd_calibrate_hand_eye(args) -> int:
    from services.operator.calibrate_cli import run_hand_eye

    return run_hand_eye(args)


def cmd_calibrate_capture(args) -> int:
    from services.common.runtime import ServiceRuntime
    from services.operator.capture import ViewCapturer

    settings = _bus_settings(args)
    with ServiceRuntime(args.name, settings, install_signals=False) as rt:
        capturer = ViewCapturer(rt.bus, args.camera_id, args.output)
        print(f"Jog the arm so the camera sees the board; Enter captures a view, q then Enter ends "
              f"({len(capturer.views)} views in {args.output} so far).", flush=True)
        for line in sys.stdin:
            if line.strip().lower() in ("q", "quit", "exit"):
                break
            r = capturer.capture()
            print(f"view {r.image}: q = {[round(v, 4) for v in r.q]}" if r.ok else f"not captured: {r.reason}",
                  flush=True)
    print(f"{len(capturer.views)} views in {args.output}; next: harvest calibrate hand-eye --captures {args.output}")
    return 0


def _board_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--board", type=Path, help="ChArUco board YAML (default deploy/calibration/boards/<kind>.yaml)")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("record", help="record bus traffic into an MCAP file (opens in Foxglove)")
    p.add_argument("keyexpr", nargs="+", help="key expressions to record, e.g. 'harvest/cell1/**'")
    p.add_argument("-o", "--output", type=Path, required=True, help="MCAP file to write")
    p.add_argument("--duration", type=float, default=0.0, help="stop after this many seconds (0: until Ctrl-C)")
    p.add_argument("--chunk-bytes", type=int, default=4 * 1024 * 1024, help="MCAP chunk size (bytes)")
    p.add_argument("--flush-period", type=float, default=1.0,
                   help="longest time a message waits before reaching the file (s); a crash loses at most this")
    p.add_argument("--compression", choices=["zstd", "lz4", "none"], default="zstd")
    p.add_argument("--no-foxglove", action="store_true", help="do not write the Foxglove well-known channels")
    p.add_argument("--fsync", action="store_true", help="fsync after every flushed chunk (survives power loss)")
    p.add_argument("--name", default="recorder", help="service name of the liveliness token")
    p.add_argument("--config", type=Path, help="settings YAML for the bus (HARVEST_* env vars override it)")
    p.set_defaults(func=cmd_record)

    p = sub.add_parser("replay", help="put a recording's messages back on the bus at the recorded pace")
    p.add_argument("recording", type=Path)
    speed = p.add_mutually_exclusive_group()
    speed.add_argument("--rate", type=float, default=1.0, help="speed factor (2.0 = twice as fast)")
    speed.add_argument("--fast", action="store_true", help="as fast as the bus takes them")
    p.add_argument("--only", nargs="+", help="replay only keys matching these key expressions")
    p.add_argument("--wait-for", nargs="+", help="wait until these services are alive before starting")
    p.add_argument("--wait-timeout", type=float, default=30.0)
    p.add_argument("--delay", type=float, default=0.0, help="seconds to wait after connecting before the first put")
    p.add_argument("--loop", type=int, default=1, help="replay this many times")
    p.add_argument("--info", action="store_true", help="print what the recording holds and exit")
    p.add_argument("--name", default="replay", help="service name of the liveliness token")
    p.add_argument("--config", type=Path, help="settings YAML for the bus (HARVEST_* env vars override it)")
    p.set_defaults(func=cmd_replay)

    p = sub.add_parser("view", help="live view of the bus in Foxglove (WebSocket server)")
    p.add_argument("keyexpr", nargs="*", help="key expressions to show (default harvest/<robot>/**)")
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (loopback unless you need more)")
    p.add_argument("--port", type=int, default=8765)
    p.add_argument("--robot", type=Path, help="robot description YAML for the tool pose and path")
    p.add_argument("--no-robot", action="store_true", help="do not compute the tool pose from joint states")
    p.add_argument("--name", default="view", help="service name of the liveliness token")
    p.add_argument("--config", type=Path, help="settings YAML for the bus (HARVEST_* env vars override it)")
    p.set_defaults(func=cmd_view)

    cal = sub.add_parser("calibrate", help="camera intrinsics and hand-eye calibration (ChArUco)")
    csub = cal.add_subparsers(dest="calibration", required=True, metavar="KIND")

    p = csub.add_parser("intrinsics", help="pinhole intrinsics and distortion from ChArUco views")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--images", type=Path, help="folder of board images (png/jpg)")
    src.add_argument("--twin", action="store_true", help="render the board in a simulated camera (self-test)")
    p.add_argument("--camera-id", default="d415")
    p.add_argument("--views", type=int, default=16, help="twin: number of rendered views")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("-o", "--output", type=Path, help="calibration file (default deploy/calibration/<camera>-intrinsics.yaml)")
    _board_args(p)
    p.set_defaults(func=cmd_calibrate_intrinsics)

    p = csub.add_parser("capture", help="collect hand-eye views over the bus while you jog the arm")
    p.add_argument("-o", "--output", type=Path, required=True, help="captures folder (created; appended to)")
    p.add_argument("--camera-id", default="d415")
    p.add_argument("--name", default="calibrate", help="service name of the liveliness token")
    p.add_argument("--config", type=Path, help="settings YAML for the bus (HARVEST_* env vars override it)")
    p.set_defaults(func=cmd_calibrate_capture)

    p = csub.add_parser("hand-eye", help="camera-to-base (eye-to-hand) or camera-to-flange (eye-in-hand)")
    mode = p.add_mutually_exclusive_group(required=True)
    mode.add_argument("--eye-to-hand", dest="mode", action="store_const", const="eye_to_hand",
                      help="fixed camera, board on the gripper: solves T_base_camera")
    mode.add_argument("--eye-in-hand", dest="mode", action="store_const", const="eye_in_hand",
                      help="camera on the arm, board fixed: solves T_flange_camera")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--captures", type=Path,
                     help="folder with captures.yaml (per view: image file, joint angles in radians)")
    src.add_argument("--twin", action="store_true", help="render the board at FK-driven arm poses (self-test)")
    p.add_argument("--camera-id", default="d415")
    p.add_argument("--intrinsics", type=Path, help="intrinsics calibration file (default: the twin's D415 profile)")
    p.add_argument("--robot", type=Path, help="robot description YAML (default deploy/robots/mycobot_pro_320.yaml)")
    p.add_argument("--views", type=int, default=15, help="twin: number of arm poses")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--arm-error-mm", type=float, default=0.5,
                   help="twin: standard deviation of the arm's true pose about its FK (mm; MyCobot repeatability)")
    p.add_argument("--profile", metavar="NAME|FILE",
                   help="twin: the arm error of a twin error profile (e.g. field) instead of --arm-error-mm")
    p.add_argument("--method", default="park", choices=["tsai", "park", "horaud", "andreff", "daniilidis", "shah", "li"],
                   help="AX = XB solver (calibrateHandEye) or, shah/li, AX = ZB (calibrateRobotWorldHandEye)")
    p.add_argument("-o", "--output", type=Path, help="calibration file (default deploy/calibration/<camera>-hand-eye.yaml)")
    _board_args(p)
    p.set_defaults(func=cmd_calibrate_hand_eye)
