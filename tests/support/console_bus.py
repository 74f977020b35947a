"""What the console's tests on the in-memory bus share: an orchestrator with its HTTP app (scripted
peers for the rest of the cell), and a camera that plays vision's part in the live view."""

from __future__ import annotations

import threading
import time
from contextlib import contextmanager
from typing import Callable, Iterator

from fastapi.testclient import TestClient

from schemas import CameraFrame, DetectionSet, ErrorReply, FrameRequest
from services.common.fakebus import FakeBus, FakeNetwork
from services.integration.scripted import Script, ScriptedPeers, make_target
from services.orchestrator.http import create_app
from services.orchestrator.service import Orchestrator
from services.orchestrator.settings import HttpSettings, OrchestratorSettings


@contextmanager
def console_app(data_dir) -> Iterator[tuple[FakeNetwork, TestClient]]:
    """(the in-memory network, a client of the orchestrator's HTTP app) with one scripted target;
    the orchestrator keeps its data under ``data_dir`` and is closed on exit."""
    net = FakeNetwork()
    ScriptedPeers(net, Script(targets=[make_target("b0", [0.2, 0.0, 0.3])]))
    orch = Orchestrator(FakeBus(net, "test", "orchestrator"), OrchestratorSettings(robot="test", data_dir=data_dir))
    orch.start()
    try:
        yield net, TestClient(create_app(orch, HttpSettings()))
    finally:
        orch.close()


class FakeCamera:
    """Vision's side of the live view on ``net``, from a thread while used as a context manager:
    every ``1 / fps`` s, ``make(seq)`` gives (CameraFrame, DetectionSet) of frame ``seq`` (1, 2,
    ...); the detection set is published, then the frame becomes the one ``frame_latest`` answers
    with (vision's own order; before the first, "busy" as vision answers). ``published`` lists the
    frame ids."""

    def __init__(self, net: FakeNetwork, make: Callable[[int], tuple[CameraFrame, DetectionSet]], fps: float,
                 camera: str = "d415"):
        self.make, self.fps = make, fps
        self.published: list[str] = []
        self._latest: CameraFrame | None = None
        self._stop = threading.Event()
        bus = FakeBus(net, "test", "vision")
        bus.serve(bus.keys.frame_latest(camera), FrameRequest,
                  lambda req: self._latest or ErrorReply(code="busy", message="no frame yet"))
        self._pub = bus.publisher(bus.keys.detections(camera), DetectionSet)
        self._thread = threading.Thread(target=self._run, name="fake-camera", daemon=True)

    def _run(self) -> None:
        seq, next_t = 0, time.monotonic()
        while not self._stop.is_set():
            seq += 1
            frame, detections = self.make(seq)
            self._pub.put(detections)
            self._latest = frame
            self.published.append(frame.frame_id)
            next_t += 1.0 / self.fps
            time.sleep(max(0.0, next_t - time.monotonic()))

    def __enter__(self) -> "FakeCamera":
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
