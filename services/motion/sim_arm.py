"""A byte-level emulator of a MyCobot Pro 320 controller, and a pseudo-terminal that serves it.

:class:`SimulatedArm` answers MyCobot protocol frames the way the 320's firmware does, as far as
pymycobot 4.0.7's ``MyCobot320`` uses it: it powers on and off, acknowledges every set command
with the command byte and a status byte (1 done, 0 refused), takes joint-angle commands
(SEND_ANGLES, SEND_ANGLE; refusing ones beyond its limits), reports angles, coordinates (forward
kinematics of the robot description's flange), speed, power, pause/resume/stop, in-position,
moving and its versions. Every joint moves at a finite speed so all arrive together; in fresh
mode (1, the driver's choice) a new command replaces the current one at once, in queue mode (0)
it waits its turn. Now and then a move lands a little off target, as the real arm was measured to
(random 1-4 mm deviations in 7 of 10 sets of 25 repetitions). It keeps the exact joint values
for the twin (:meth:`true_joints`, :meth:`true_tool_pose`).

:func:`serve_arm_pty` puts it behind a pseudo-terminal, with the line's behaviour: each answer
leaves after the request's and its own wire time at the baud rate plus the controller's reply
latency, in order (a pseudo-terminal delivers the request at once; a serial line does not); some
answers come late, some never, angle reads come back empty now and then, and the line may echo
what the host sent (all configurable in :class:`SimArmConfig`). The real
:class:`~services.motion.drivers.MyCobotDriver` and pymycobot itself drive it unchanged.
Degrees on the wire, radians in the Python API, seconds for time.
"""

from __future__ import annotations

import collections
import ctypes
import logging
import os
import select
import sys
import threading
import time
import tty
from dataclasses import dataclass
from typing import Callable

import numpy as np
from scipy.spatial.transform import Rotation

from services.motion import protocol as P

log = logging.getLogger("harvest.motion.sim_arm")

#: Bits per byte on the wire at 8N1 (start, 8 data, stop).
BITS_PER_BYTE = 10


@dataclass
class SimArmConfig:
    """Behaviour of the simulated controller and its line. Probabilities are per answer."""

    #: Chance that a completed move lands off target (the thesis saw it in 7 of 10 sets of 25
    #: repetitions, so roughly once in 35 moves).
    deviation_probability: float = 0.03
    #: Tool offset of such a deviation, metres (the thesis measured 1-4 mm).
    deviation_range_m: tuple[float, float] = (0.001, 0.004)
    #: Chance that a GET_ANGLES read goes unanswered (the real arm's reads are unreliable).
    read_failure_probability: float = 0.0
    #: Chance that a GET_ANGLES read is answered with no angles (an empty frame, the "empty read"
    #: pymycobot users report). Off in the cell's twin, on in the emulator tests.
    empty_read_probability: float = 0.0
    #: Chance that any answer is lost on the line.
    drop_reply_probability: float = 0.0
    #: Seconds the controller takes to answer, on top of the wire time at the baud rate. An
    #: assumption of the order of a USB full-speed frame (1 ms) each way: no 320 figure is
    #: published; ``python bench/arm_link.py --port /dev/ttyUSB0`` measures a real arm.
    reply_latency_s: float = 0.002
    #: Chance that an answer comes late, and how late (seconds): users of pymycobot report answers
    #: "over a second late"; 0.5-1.5 s is that range. Off in the cell's twin.
    late_reply_probability: float = 0.0
    late_reply_range_s: tuple[float, float] = (0.5, 1.5)
    #: The line echoes every frame the host sends before the controller answers it.
    echo: bool = False
    #: Baud rate of the emulated line (the 320's USB serial runs at 115200), for the wire time.
    baud: int = 115200
    #: Top joint speed at 100 % (rad/s); None takes the description's per-joint speeds.
    max_speed_rad_s: float | None = None
    #: Versions the controller reports, as pymycobot decodes them (byte / 10). The twin's own
    #: numbers; a client only checks that an answer comes.
    system_version: float = 2.2
    basic_version: float = 1.1


class SimulatedArm:
    """The arm's controller and mechanics, stepped by wall-clock time (or an injected clock).

    Thread-safe: the pty server thread feeds frames while the twin reads ground truth."""

    def __init__(self, robot, config: SimArmConfig | None = None, seed: int = 0,
                 q0: np.ndarray | None = None, clock: Callable[[], float] = time.monotonic, powered: bool = False):
        self.robot = robot
        self.config = config or SimArmConfig()
        self.seed = seed
        self.rng = np.random.default_rng(seed)
        self.clock = clock
        self.n = robot.n_joints
        self.limits_deg = np.degrees(robot.joint_limits)
        speeds = np.full(self.n, self.config.max_speed_rad_s) if self.config.max_speed_rad_s else robot.max_speed
        self.max_speed_deg_s = np.degrees(np.asarray(speeds, dtype=np.float64))
        q = robot.home if q0 is None else np.asarray(q0, dtype=np.float64)
        self._lock = threading.RLock()
        self._q = np.degrees(q).astype(np.float64)  # exact joint angles, degrees
        self._from = self._q.copy()
        self._goal = self._q.copy()
        self._t0 = self.clock()
        self._duration = 0.0
        self._landing = np.zeros(self.n)  # deviation applied when the current move completes
        self._queue: collections.deque[tuple[np.ndarray, int]] = collections.deque()
        self.powered = powered
        self.paused = False
        #: 1: a new joint command replaces the current one at once; 0: it waits in a queue.
        self.fresh_mode = 1
        #: The speed (percent) GET_SPEED reports: the last commanded, or SET_SPEED's.
        self.speed_percent = 50
        self.commands_received = 0
        self.commands_rejected = 0
        self.deviations = 0
        self.last_command: P.Frame | None = None
        self._elapsed_at_pause = 0.0
        self._handlers: dict[int, Callable[[bytes], bytes | None]] = {
            P.Command.POWER_ON: self._on_power_on,
            P.Command.POWER_OFF: self._on_power_off,
            P.Command.RELEASE_ALL_SERVOS: self._on_power_off,
            P.Command.IS_POWER_ON: lambda data: self._flag(P.Command.IS_POWER_ON, self.powered),
            P.Command.IS_CONTROLLER_CONNECTED: lambda data: self._flag(P.Command.IS_CONTROLLER_CONNECTED, True),
            P.Command.SOFTWARE_VERSION: lambda data: self._version(P.Command.SOFTWARE_VERSION, self.config.system_version),
            P.Command.GET_BASIC_VERSION: lambda data: self._version(P.Command.GET_BASIC_VERSION, self.config.basic_version),
            P.Command.SET_FRESH_MODE: self._on_set_fresh_mode,
            P.Command.GET_FRESH_MODE: lambda data: P.encode_frame(P.Command.GET_FRESH_MODE, bytes([self.fresh_mode])),
            P.Command.GET_ANGLES: self._on_get_angles,
            P.Command.GET_COORDS: self._on_get_coords,
            P.Command.SEND_ANGLES: self._on_send_angles,
            P.Command.SEND_ANGLE: self._on_send_angle,
            P.Command.STOP: self._on_stop,
            P.Command.PAUSE: self._on_pause,
            P.Command.RESUME: self._on_resume,
            P.Command.IS_PAUSED: lambda data: self._flag(P.Command.IS_PAUSED, self.paused),
            P.Command.IS_MOVING: lambda data: self._flag(P.Command.IS_MOVING, self._duration > 0),
            P.Command.IS_IN_POSITION: self._on_is_in_position,
            P.Command.GET_SPEED: lambda data: P.encode_frame(P.Command.GET_SPEED, bytes([self.speed_percent])),
            P.Command.SET_SPEED: self._on_set_speed,
        }

    # -- mechanics ---------------------------------------------------------------------------
    def _advance(self) -> None:
        now = self.clock()
        if self._duration <= 0.0:
            return
        if self.paused:
            self._t0 = now - self._elapsed_at_pause
            return
        s = min(1.0, (now - self._t0) / self._duration)
        self._q = self._from + s * (self._goal + self._landing - self._from)
        if s >= 1.0:
            ended = self._t0 + self._duration
            self._q = self._goal + self._landing
            self._goal = self._q.copy()
            self._duration = 0.0
            if self._queue:  # queue mode: the next command starts when this one ended
                goal, speed = self._queue.popleft()
                self._start_move(goal, speed, started=ended)
                self._advance()

    def _start_move(self, goal_deg: np.ndarray, speed_percent: int, started: float | None = None) -> None:
        self._advance()
        self._from = self._q.copy()
        self._goal = goal_deg.astype(np.float64)
        speed = self.max_speed_deg_s * (speed_percent / 100.0)
        self._duration = float(np.max(np.abs(self._goal - self._from) / speed))
        self._t0 = self.clock() if started is None else started
        self._landing = self._draw_deviation(self._goal)
        if self._duration <= 0.0:
            self._q = self._goal + self._landing
            self._goal = self._q.copy()

    def _draw_deviation(self, goal_deg: np.ndarray) -> np.ndarray:
        """Joint offset (degrees) that moves the tool 1-4 mm in a random direction, now and then."""
        cfg = self.config
        if cfg.deviation_probability <= 0 or self.rng.random() >= cfg.deviation_probability:
            return np.zeros(self.n)
        q = np.radians(goal_deg)
        J = self.robot.space_jacobian(q)
        T = self.robot.fk(q)
        direction = self.rng.normal(size=3)
        direction /= np.linalg.norm(direction)
        dp = direction * self.rng.uniform(*cfg.deviation_range_m)
        # Linear velocity of the tool point from a space twist (w, v) is v + w x p.
        Jp = J[3:] - np.cross(T[:3, 3], J[:3].T).T
        dq = np.linalg.pinv(Jp) @ dp
        offset = np.degrees(dq)
        lo, hi = self.limits_deg[:, 0], self.limits_deg[:, 1]
        if np.any(goal_deg + offset < lo) or np.any(goal_deg + offset > hi):
            return np.zeros(self.n)
        self.deviations += 1
        return offset

    # -- ground truth (for the twin; the pipeline never sees it) ------------------------------
    def true_joints(self) -> np.ndarray:
        """The exact joint angles now, radians."""
        with self._lock:
            self._advance()
            return np.radians(self._q)

    def true_flange_pose(self) -> np.ndarray:
        """The exact flange pose now (4x4, metres, base frame): what GET_COORDS reports."""
        return self.robot.flange_fk(self.true_joints())

    def true_tool_pose(self) -> np.ndarray:
        """The exact tool pose now (4x4, metres, base frame)."""
        return self.robot.fk(self.true_joints())

    def is_moving(self) -> bool:
        with self._lock:
            self._advance()
            return self._duration > 0.0

    def set_joints(self, q: np.ndarray) -> None:
        """Teleport (scene set-up only): put the arm at ``q`` radians, at rest."""
        with self._lock:
            self._q = np.degrees(np.asarray(q, dtype=np.float64))
            self._goal = self._q.copy()
            self._duration = 0.0

    # -- protocol ----------------------------------------------------------------------------
    def _reported_deg(self) -> list[float]:
        return [P.quantise_deg(a) for a in self._q]

    def handle(self, frame: P.Frame) -> bytes | None:
        """Answer one frame as the controller would; None when it sends nothing back."""
        with self._lock:
            self._advance()
            self.commands_received += 1
            self.last_command = frame
            handler = self._handlers.get(frame.command)
            if handler is None:
                self.commands_rejected += 1
                return None
            return handler(frame.data)

    def _ack(self, command: int, done: bool) -> bytes:
        if not done:
            self.commands_rejected += 1
        return P.ack_frame(command, P.ACK_DONE if done else P.ACK_REFUSED)

    @staticmethod
    def _flag(command: int, value: bool) -> bytes:
        return P.encode_frame(command, bytes([1 if value else 0]))

    @staticmethod
    def _version(command: int, version: float) -> bytes:
        return P.encode_frame(command, bytes([int(round(version * 10)) & 0xFF]))

    def _on_power_on(self, data: bytes) -> bytes:
        self.powered = True
        return self._ack(P.Command.POWER_ON, True)

    def _on_power_off(self, data: bytes) -> bytes:
        self._halt()
        self.powered = False
        return self._ack(P.Command.POWER_OFF, True)

    def _on_set_fresh_mode(self, data: bytes) -> bytes:
        ok = len(data) == 1 and data[0] in (0, 1)
        if ok:
            self.fresh_mode = data[0]
        return self._ack(P.Command.SET_FRESH_MODE, ok)

    def _on_get_angles(self, data: bytes) -> bytes | None:
        cfg = self.config
        if cfg.read_failure_probability > 0 and self.rng.random() < cfg.read_failure_probability:
            return None
        if cfg.empty_read_probability > 0 and self.rng.random() < cfg.empty_read_probability:
            return P.encode_frame(P.Command.GET_ANGLES, b"")
        return P.encode_frame(P.Command.GET_ANGLES, P.encode_angles(self._reported_deg()))

    def _on_get_coords(self, data: bytes) -> bytes:
        """Flange position (mm) and orientation as fixed-axis x-y-z angles (R = Rz Ry Rx, deg): the
        convention of myCobot's rx, ry, rz as the twin reads it (an assumption to check on a 320)."""
        T = self.robot.flange_fk(np.radians(self._q))
        rxyz = Rotation.from_matrix(T[:3, :3]).as_euler("xyz", degrees=True)
        return P.encode_frame(P.Command.GET_COORDS, P.encode_coords(T[:3, 3] * 1000.0, rxyz))

    def _accept_goal(self, goal: np.ndarray, speed: int) -> bool:
        lo, hi = self.limits_deg[:, 0], self.limits_deg[:, 1]
        if not self.powered or not (P.SPEED_MIN <= speed <= P.SPEED_MAX) or np.any(goal < lo - 1e-9) or np.any(goal > hi + 1e-9):
            return False
        self.speed_percent = speed
        self.paused = False
        if self.fresh_mode == 0 and self._duration > 0:
            self._queue.append((goal, speed))
        else:
            self._queue.clear()
            self._start_move(goal, speed)
        return True

    def _on_send_angles(self, data: bytes) -> bytes:
        if len(data) != 2 * self.n + 1:
            return self._ack(P.Command.SEND_ANGLES, False)
        goal = np.array(P.decode_angles(data[:-1]))
        return self._ack(P.Command.SEND_ANGLES, self._accept_goal(goal, data[-1]))

    def _on_send_angle(self, data: bytes) -> bytes:
        """SEND_ANGLE: joint id (1-based), int16 angle, speed: that joint moves, the rest hold."""
        if len(data) != 4 or not 1 <= data[0] <= self.n:
            return self._ack(P.Command.SEND_ANGLE, False)
        goal = (self._goal if self._duration > 0 else self._q).copy()
        goal[data[0] - 1] = P.decode_angles(data[1:3])[0]
        return self._ack(P.Command.SEND_ANGLE, self._accept_goal(goal, data[3]))

    def _on_stop(self, data: bytes) -> bytes:
        self._halt()
        return self._ack(P.Command.STOP, True)

    def _on_pause(self, data: bytes) -> bytes:
        if not self.paused and self._duration > 0:
            self._elapsed_at_pause = self.clock() - self._t0
            self.paused = True
        return self._ack(P.Command.PAUSE, True)

    def _on_resume(self, data: bytes) -> bytes:
        self.paused = False
        return self._ack(P.Command.RESUME, True)

    def _on_is_in_position(self, data: bytes) -> bytes:
        """IS_IN_POSITION for angles (trailing 0) within 0.1 deg and at rest; coordinates (1)
        within 1 mm and 0.1 deg. 0xFF for a malformed request."""
        if len(data) != 2 * self.n + 1 or data[-1] not in (0, 1):
            return P.encode_frame(P.Command.IS_IN_POSITION, b"\xff")
        if data[-1] == 0:
            there = np.all(np.abs(np.array(P.decode_angles(data[:-1])) - self._q) < IN_POSITION_DEG)
        else:
            xyz_mm, rxyz = P.decode_coords(data[:-1])
            T = self.robot.flange_fk(np.radians(self._q))
            now = Rotation.from_matrix(T[:3, :3]).as_euler("xyz", degrees=True)
            there = (np.all(np.abs(np.array(xyz_mm) - T[:3, 3] * 1000.0) < IN_POSITION_MM)
                     and np.all(np.abs((np.array(rxyz) - now + 180.0) % 360.0 - 180.0) < IN_POSITION_DEG))
        return self._flag(P.Command.IS_IN_POSITION, bool(there) and self._duration <= 0)

    def _on_set_speed(self, data: bytes) -> bytes:
        ok = len(data) == 1 and P.SPEED_MIN <= data[0] <= P.SPEED_MAX
        if ok:
            self.speed_percent = data[0]
        return self._ack(P.Command.SET_SPEED, ok)

    def _halt(self) -> None:
        self._goal = self._q.copy()
        self._landing = np.zeros(self.n)
        self._duration = 0.0
        self._queue.clear()
        self.paused = False


#: Longest the serving thread sleeps with nothing due (s): how soon it sees ``close()``.
IDLE_POLL_S = 0.05
#: Timer slack of the serving thread (ns): Linux adds up to 50 us (the default slack) to every
#: timed sleep so that wake-ups can be batched; an answer due at a time should leave then.
TIMER_SLACK_NS = 1000
#: prctl(2) option that sets the calling thread's timer slack (linux/prctl.h).
PR_SET_TIMERSLACK = 29


def tighten_timer_slack(slack_ns: int = TIMER_SLACK_NS) -> bool:
    """Set the calling thread's timer slack (ns) on Linux; False elsewhere or when refused."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl(PR_SET_TIMERSLACK, ctypes.c_ulong(slack_ns), 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


#: In-position tolerances of the twin's IS_IN_POSITION (degrees, millimetres).
IN_POSITION_DEG = 0.1
IN_POSITION_MM = 1.0


def answer_delay_s(cfg: SimArmConfig, request_bytes: int, answer_bytes: int) -> float:
    """Seconds from the host's write to the answer's last byte on a line at ``cfg.baud``: the
    request's and the answer's wire time (8N1) plus the controller's reply latency."""
    return cfg.reply_latency_s + (request_bytes + answer_bytes) * BITS_PER_BYTE / cfg.baud


class ArmPtyServer:
    """A pseudo-terminal whose far end is a :class:`SimulatedArm`. ``port_path`` is the device a
    driver opens (``/dev/pts/N``); ``close()`` hangs it up, as a pulled USB cable would.

    One thread serves the line: it hands each frame to the arm as it arrives (the controller
    samples its state then) and writes the answers in order, each when its wire time plus latency
    has passed (late ones later, holding back those behind them), as one serial line does. It
    sleeps in ``select`` until the next byte or the next answer's due time, whichever comes first,
    so an answer leaves when due without a hand-over to a second thread (a wake-up that no real
    line has; ``bench/arm_link.py`` measures what remains beyond the modelled wire time and latency)."""

    def __init__(self, arm: SimulatedArm, link: str | os.PathLike | None = None):
        self.arm = arm
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)  # no echo, no line editing: bytes pass as they are
        self.port_path = os.ttyname(self._slave)
        # A stable name for the changing /dev/pts/N, so a config can say where the arm is.
        self.link = None
        if link is not None:
            self.link = os.fspath(link)
            if os.path.islink(self.link):
                os.unlink(self.link)
            os.symlink(self.port_path, self.link)
        self.parser = P.FrameParser()
        self.received = bytearray()  # every byte the driver wrote, for byte-exact tests
        self.rng = np.random.default_rng(arm.seed + 1)
        self.stats = {"answers": 0, "late": 0, "dropped": 0, "echoed": 0}
        self._out: collections.deque[tuple[float, bytes]] = collections.deque()  # (due, bytes), serving thread only
        self._last_due = 0.0
        self._hold_next_s = 0.0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, name="sim-arm-pty", daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        tighten_timer_slack()
        while not self._stop.is_set():
            wait = IDLE_POLL_S if not self._out else max(0.0, min(IDLE_POLL_S, self._out[0][0] - time.monotonic()))
            try:
                ready, _, _ = select.select([self._master], [], [], wait)
                chunk = os.read(self._master, 4096) if ready else None
            except OSError:
                break
            if chunk == b"":
                break
            if chunk:
                self._take(chunk)
            if not self._send_due():
                break

    def _take(self, chunk: bytes) -> None:
        self.received.extend(chunk)
        for frame in self.parser.feed(chunk):
            now = time.monotonic()
            if self.arm.config.echo:
                self.stats["echoed"] += 1
                self._enqueue(now, frame.encode())
            reply = self.arm.handle(frame)
            if reply is not None:
                self._answer(now, reply, len(frame.encode()))

    def _send_due(self) -> bool:
        """Write every answer whose time has come; False when the line is gone."""
        now = time.monotonic()
        while self._out and self._out[0][0] <= now:
            _, data = self._out.popleft()
            try:
                os.write(self._master, data)
            except OSError:
                return False
        return True

    def _answer(self, now: float, reply: bytes, request_bytes: int) -> None:
        cfg = self.arm.config
        if cfg.drop_reply_probability > 0 and self.rng.random() < cfg.drop_reply_probability:
            self.stats["dropped"] += 1
            return
        delay = answer_delay_s(cfg, request_bytes, len(reply))
        if self._hold_next_s > 0:
            self.stats["late"] += 1
            delay, self._hold_next_s = self._hold_next_s, 0.0
        elif cfg.late_reply_probability > 0 and self.rng.random() < cfg.late_reply_probability:
            self.stats["late"] += 1
            delay = float(self.rng.uniform(*cfg.late_reply_range_s))
        self.stats["answers"] += 1
        self._enqueue(now + delay, reply)

    def _enqueue(self, due: float, data: bytes) -> None:
        self._last_due = max(self._last_due, due)  # one line: nothing overtakes a late answer
        self._out.append((self._last_due, data))

    def hold_next_answer(self, delay_s: float) -> None:
        """Send the next answer ``delay_s`` seconds late (for tests of one slow reply)."""
        self._hold_next_s = delay_s

    def inject(self, data: bytes) -> None:
        """Write raw bytes to the driver's side (noise, stray frames) for tests."""
        os.write(self._master, data)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)
        if self.link and os.path.islink(self.link) and os.readlink(self.link) == self.port_path:
            os.unlink(self.link)
        for fd in (self._master, self._slave):
            try:
                os.close(fd)
            except OSError:
                pass

    def __enter__(self) -> "ArmPtyServer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def serve_arm_pty(arm: SimulatedArm, link: str | os.PathLike | None = None) -> ArmPtyServer:
    """Serve ``arm`` on a new pseudo-terminal; open ``server.port_path`` (or the symlink ``link``,
    when given) with the MyCobot driver."""
    return ArmPtyServer(arm, link)
