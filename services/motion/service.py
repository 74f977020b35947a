"""The motion service: answers ``plan``, ``execute`` and ``description`` (the arm's URDF)
queries, publishes joint states (arm link, approached target, why it refuses; on every reading
while the arm moves, at once when it stops or the e-stop changes: :mod:`services.motion.publication`),
honours the e-stop and the one-commander rule. Wiring only: the answers are in
:mod:`services.motion.handlers`, their rules in :mod:`services.motion.commands` (plans, target
context, the approach-before-grab interlock) and :mod:`services.common.commander`.

An execution needs: a plan this service produced, not yet run nor expired; the e-stop clear;
exactly one live orchestrator session, the one that sent the request; the arm where the plan
starts; and for a continuation the executed approach of the same target.
"""

from __future__ import annotations

import logging
import threading

from schemas.control import EStop, ErrorReply
from schemas.motion import DescriptionRequest, ExecuteRequest, ExecuteResult, PlanRequest, PlanResult
from services.common.commander import CommanderWatch
from services.common.estop import EStopLatch
from services.motion.drivers import ArmDriver, ArmError
from services.motion.handlers import SERVICE, MotionHandlers
from services.motion.joint_states import JointStates
from services.motion.settings import MotionSettings
from services.motion.urdf_export import DescriptionAnswer

log = logging.getLogger("harvest.motion")

__all__ = ["SERVICE", "MotionService", "open_driver_with_retry", "run"]


class MotionService:
    """Wires a bus (real or fake), a robot model and an arm driver; ``start()`` declares the
    queryables, the e-stop inbox, the commander watch and the joint-state thread."""

    def __init__(self, bus, settings: MotionSettings, robot, driver: ArmDriver):
        self.bus, self.settings, self.robot, self.driver = bus, settings, robot, driver
        self.handlers = MotionHandlers(settings, robot, driver, self.commander_refusal)
        self.counters = self.handlers.counters
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._commander: CommanderWatch | None = None
        self.joints: JointStates | None = None
        self.estop = EStopLatch(self._engage, self._clear)

    def start(self) -> None:
        keys, h = self.bus.keys, self.handlers
        self.joints = h.joints = JointStates(self.bus, self.driver, self.robot, self.settings.joint_state_rate_hz,
                                             h.executing, h.state_context, lambda: h.goal)
        self._estop_box = self.bus.inbox(keys.estop(), EStop, kind="fifo", capacity=16)
        self._commander = CommanderWatch(self.bus, self.settings.orchestrator_service, h.on_commanders)
        self.bus.serve(keys.motion_plan(), PlanRequest, self.handle_plan)
        self.bus.serve(keys.motion_execute(), ExecuteRequest, self.handle_execute, with_source=True)
        self.bus.serve(keys.motion_description(), DescriptionRequest, DescriptionAnswer(self.robot.model, SERVICE))
        t = threading.Thread(target=self._estop_loop, name="motion-estop", daemon=True)
        t.start()
        self._threads.append(t)
        self.joints.start()

    def stop(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=2.0)
        if self.joints is not None:
            self.joints.stop()

    def handle_plan(self, req: PlanRequest) -> PlanResult | ErrorReply:
        return self.handlers.plan(req)

    def handle_execute(self, req: ExecuteRequest, source: str = "") -> ExecuteResult | ErrorReply:
        return self.handlers.execute(req, source)

    def refusal(self) -> str:
        """Why an execution would be refused now ("" when it would not), for the joint state."""
        return self.handlers.refusal()

    # -- e-stop and the commander --------------------------------------------------------------
    def _estop_loop(self) -> None:
        while not self._stop.is_set():
            msg = self._estop_box.get(timeout=0.1)
            if msg is not None:
                self.apply_estop(msg)

    def apply_estop(self, msg: EStop) -> None:
        self.estop.apply(msg)
        self.counters.update(estops=self.estop.engages, estop_clears_refused=self.estop.clears_refused)
        if self.joints is not None:
            self.joints.wake()  # the latched (or cleared) e-stop goes out now, not at the next look

    def _engage(self, reason: str) -> None:
        try:
            self.driver.engage_estop(reason)
        except ArmError as exc:
            log.error("e-stop: could not command STOP: %s", exc)

    def _clear(self) -> None:
        self.driver.clear_estop()
        log.info("e-stop cleared")

    def commander_refusal(self, source: str | None = None) -> str:
        """Why a command from ``source`` is refused by the one-commander rule ("" when not)."""
        if not self.settings.require_orchestrator:
            return ""
        return self._commander.refusal(source) if self._commander is not None else "not started"


def open_driver_with_retry(settings: MotionSettings, robot, running, wait):
    """Open the arm's port, retrying while it is absent (the twin may start later); None when
    the process is asked to stop first."""
    from services.motion.drivers import ArmPortGone, make_arm_driver

    while running():
        try:
            return make_arm_driver(settings, robot)
        except ArmPortGone as exc:
            log.warning("%s; retrying in %.1f s", exc, settings.reconnect_interval_s)
            wait(settings.reconnect_interval_s)
    return None


def run(settings: MotionSettings) -> int:
    """The ``harvest motion`` process."""
    from services.common.runtime import ServiceRuntime, Wired
    from services.motion.robot import load_robot

    robot = load_robot(settings.description_path())
    robot.solver  # build or load the seed database before answering anything

    def wire(rt: ServiceRuntime) -> Wired | None:
        driver = open_driver_with_retry(settings, robot, rt.running, rt.wait)
        if driver is None:
            return None
        if settings.power_on_at_start:
            driver.power_on()
        svc = MotionService(rt.bus, settings, robot, driver)
        svc.start()
        log.info("motion ready: %s on %s", robot.name, getattr(driver, "port_name", "?"))

        def close() -> None:
            svc.stop()
            try:
                driver.stop()
            except ArmError:
                pass
            driver.close()

        return Wired(close=close)

    return ServiceRuntime(SERVICE, settings).serve(wire)
