"""The pose service: DetectionSet in, TargetSet (and throttled debug clouds) out, and
"targets for frame N" answered from a small cache. Only wiring: the work is
:func:`services.pose.targets.estimate_targets` (over :func:`services.pose.pipeline.estimate_detection`),
the cache and the cloud throttle are in :mod:`services.pose.targets`."""

from __future__ import annotations

import collections
import logging
import threading
import time

import numpy as np

from schemas import DetectionSet, ErrorReply, PointCloud, TargetSet, TargetsRequest
from services.common.bus import PreEncoded
from services.pose.crops import CropProfile, load_crop
from services.pose.frames import load_extrinsic
from services.pose.settings import PoseSettings
from services.pose.targets import CloudThrottle, TargetCache, estimate_targets

log = logging.getLogger("harvest.pose")
SERVICE = "pose"


class PoseService:
    """Wires one bus (real or fake) to the pose pipeline for the configured cameras.

    ``crops`` and ``extrinsics`` default to what ``settings`` names; pass them to inject test
    profiles. Call :meth:`start`, then :meth:`step` from a loop (or :meth:`process` directly).
    """

    def __init__(self, bus, settings: PoseSettings, *, crops: dict[str, CropProfile] | None = None,
                 extrinsics: dict[str, np.ndarray] | None = None):
        self.bus, self.settings = bus, settings
        self.crops = crops if crops is not None else {
            n: load_crop(n, settings.crops_dir) for n in settings.crops
        }
        self.extrinsics = extrinsics if extrinsics is not None else {
            cam: load_extrinsic(path) for cam, path in settings.extrinsics.items()
        }
        self.cache = TargetCache(settings.cameras, settings.cache_frames)
        self._cache: dict[str, collections.OrderedDict[str, PreEncoded[TargetSet]]] = self.cache.frames
        self._clouds = CloudThrottle(settings.cloud_period_s)
        self.counters: collections.Counter = collections.Counter()
        self._inboxes, self._targets_pub, self._clouds_pub, self._servers = {}, {}, {}, []
        self._active: str | None = settings.cameras[0]  # the camera step() blocks on

    def start(self) -> None:
        for cam in self.settings.cameras:
            self._inboxes[cam] = self.bus.inbox(self.bus.keys.detections(cam), DetectionSet, kind="ring", capacity=1)
            self._targets_pub[cam] = self.bus.publisher(self.bus.keys.targets(cam), TargetSet)
            self._clouds_pub[cam] = self.bus.publisher(self.bus.keys.clouds(cam), PointCloud)
            self._servers.append(self.bus.serve(self.bus.keys.targets_query(cam), TargetsRequest,
                                                self._answer, inline=True))

    def stop(self) -> None:
        for s in self._servers:
            s.undeclare()
        for box in self._inboxes.values():
            box.undeclare()

    # -- loop ----------------------------------------------------------------------------------
    def step(self, timeout: float = 0.1) -> int:
        """Process the newest DetectionSet of each camera that has one; returns how many."""
        done = 0
        # Block only on the camera that delivered last (one streams per scene) and look at the
        # others without waiting: splitting the timeout across cameras would hold every frame of
        # the streaming camera up to timeout/len(cameras) behind an idle one.
        cams = sorted(self._inboxes, key=lambda c: c != self._active)
        for i, cam in enumerate(cams):
            box = self._inboxes[cam]
            msg = box.get(timeout=timeout if i == 0 else 0.0)
            if msg is None:
                continue
            self._active = cam
            if msg.camera_id != cam:
                self.counters["wrong_camera"] += 1
                log.warning("detections on %s claim camera %s; dropped", cam, msg.camera_id)
                continue
            try:
                self.process(msg)
            except Exception:  # noqa: BLE001 - one bad frame must not end the service; it is counted
                self.counters["errors"] += 1
                log.exception("frame %s of %s failed", msg.header.frame_id, cam)
                continue
            done += 1
        return done

    def process(self, ds: DetectionSet) -> TargetSet:
        """Estimate every detection's pose, publish the TargetSet (and clouds when due), cache it."""
        t0 = time.perf_counter()
        cam = ds.camera_id
        T_base_camera = ds.T_base_camera if ds.T_base_camera is not None else self.extrinsics.get(cam)
        found = estimate_targets(ds, self.crops, T_base_camera, self._clouds.due(cam, time.monotonic()))
        for detection_id, points in found.clouds:
            self._clouds_pub[cam].put(PointCloud(header=self._clouds_pub[cam].header(ds.header.frame_id), camera_id=cam,
                                                 detection_id=detection_id, frame="camera", points=points))
        self.counters.update(found.skipped)
        self.counters["frames"] += 1
        self.counters["targets"] += len(found.targets)
        pub = self._targets_pub[cam]
        timings = {"pose": 1e3 * (time.perf_counter() - t0),
                   **{f"skipped_{k}": float(v) for k, v in found.skipped.items()}}
        out = TargetSet(header=pub.header(ds.header.frame_id), camera_id=cam, targets=found.targets, timings_ms=timings,
                        frame_stamp_ns=ds.frame_stamp_ns)
        self.cache.add(cam, ds.header.frame_id, pub.publish(out))  # encoded once: queries reuse the bytes
        return out

    # -- queries ---------------------------------------------------------------------------------
    def _answer(self, req: TargetsRequest) -> PreEncoded[TargetSet] | ErrorReply:
        found, why = self.cache.find(req)
        return found if found is not None else ErrorReply(code="refused", message=why)


def run(settings: PoseSettings) -> int:
    """Run the pose service until SIGTERM/SIGINT."""
    from services.common.runtime import ServiceRuntime, Wired

    def wire(rt: ServiceRuntime) -> Wired:
        service = PoseService(rt.bus, settings)
        service.start()

        def work(stop: threading.Event) -> None:
            while not stop.is_set():
                service.step(settings.poll_s)

        return Wired(close=service.stop, workers={"pose": work})

    return ServiceRuntime(SERVICE, settings).serve(wire)
