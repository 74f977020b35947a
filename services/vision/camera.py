"""Camera drivers behind one interface, and the factory that picks one by configuration.

Every driver returns :class:`schemas.camera.CameraFrame` (RGB uint8, depth uint16 aligned to the
RGB image in ``intrinsics.depth_scale`` metres per unit, or no depth). Drivers:

- ``sim``: asks the digital twin for a render over the bus (``twin_camera`` queryable).
- ``realsense``: Intel RealSense via ``pyrealsense2`` (extra ``realsense``); depth aligned to
  colour; intrinsics, distortion model and depth scale from the device, or from a recording
  (``path``: a ``.bag``/``.db3`` file) played back through librealsense.
- ``zed``: Stereolabs ZED via ``pyzed`` (the ZED SDK); depth in the left image's geometry.
- ``opencv``: a USB camera (e.g. the in-palm endoscope); RGB only, intrinsics from configuration.
- ``files``: a folder of ``NAME_rgb.png``/``.jpg`` and 16-bit ``NAME_depth.png`` plus ``intrinsics.yaml``.
- ``replay``: a folder of recorded frames (``*.msgpack``, one encoded CameraFrame each).
"""

from __future__ import annotations

import logging
import math
import time
from pathlib import Path
from typing import Literal, Protocol, runtime_checkable

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, field_validator

from schemas.base import Header
from schemas.camera import CameraFrame, CameraIntrinsics, FrameRequest, ImagePlane, PlaneEncoding

log = logging.getLogger(__name__)

DriverName = Literal["sim", "realsense", "zed", "opencv", "files", "replay"]
#: Horizontal field of view (degrees) assumed for a USB camera configured without intrinsics.
DEFAULT_USB_HFOV_DEG = 70.0


class CameraError(Exception):
    """A camera could not be opened or stopped delivering frames."""


class MissingExtra(CameraError):
    """An optional package a driver needs is not installed."""

    def __init__(self, driver: str, module: str, hint: str):
        super().__init__(f"camera driver '{driver}' needs the Python package '{module}', which is not installed; "
                         f"{hint}")


class CameraSettings(BaseModel):
    """One camera. ``device`` is a serial number (realsense, zed) or a device index/path (opencv);
    ``path`` a folder (files, replay) or a recording file (realsense: ``.bag``/``.db3``); ``loop``
    starts a folder or recording again at its end; ``real_time`` plays a realsense recording at the
    recorded rate (False: as fast as frames are read, none dropped); ``T_base_camera`` the hand-eye
    extrinsic of a fixed camera (4x4, metres); ``on_demand`` marks a camera read only when asked
    (the in-palm camera)."""

    model_config = ConfigDict(extra="forbid")

    id: str = Field("d415", min_length=1, max_length=64)
    driver: DriverName = "sim"
    width: int = Field(1280, gt=0, le=8192)
    height: int = Field(720, gt=0, le=8192)
    fps: int = Field(30, gt=0, le=240)
    device: str = ""
    path: Path | None = None
    loop: bool = True
    real_time: bool = True
    intrinsics: CameraIntrinsics | None = None
    hfov_deg: float = Field(DEFAULT_USB_HFOV_DEG, gt=1.0, lt=179.0)
    T_base_camera: list[list[float]] | None = None
    #: Seconds to wait for a frame before reporting a timeout.
    timeout_s: float = Field(2.0, gt=0, le=60)
    #: Plane encoding asked of the twin (raw on one machine; png/jpeg across a network).
    encoding: PlaneEncoding = "raw"
    on_demand: bool = False

    @field_validator("T_base_camera")
    @classmethod
    def _homogeneous(cls, v):
        if v is not None:
            a = np.asarray(v, float)
            if a.shape != (4, 4) or not np.allclose(a[3], [0, 0, 0, 1]) or not np.isfinite(a).all():
                raise ValueError("T_base_camera must be a finite 4x4 homogeneous transform")
        return v

    def extrinsic(self) -> np.ndarray | None:
        return None if self.T_base_camera is None else np.asarray(self.T_base_camera, np.float64)


@runtime_checkable
class Camera(Protocol):
    """A source of RGB-D frames."""

    camera_id: str

    def grab(self, T_base_camera: np.ndarray | None = None) -> CameraFrame:
        """The next frame; raises CameraError on timeout or failure. ``T_base_camera`` is a pose
        hint only the twin uses (to render an in-palm camera where the arm is)."""
        ...

    def close(self) -> None: ...


class _Framer:
    """Numbers frames and builds CameraFrame messages for drivers that read raw arrays."""

    def __init__(self, camera_id: str, source: str):
        self.camera_id, self.source, self.seq = camera_id, source, 0

    def frame(self, rgb: np.ndarray, depth: np.ndarray | None, intr: CameraIntrinsics,
              T_base_camera: np.ndarray | None) -> CameraFrame:
        seq = self.seq
        self.seq += 1
        return CameraFrame(header=Header(seq=seq, frame_id=f"{self.camera_id}-{seq}", source=self.source),
                           camera_id=self.camera_id, intrinsics=intr, rgb=ImagePlane.from_array(rgb),
                           depth=None if depth is None else ImagePlane.from_array(depth), T_base_camera=T_base_camera)


class SimCamera:
    """The twin's camera over the bus: a ``FrameRequest`` query on ``twin_camera(id)``."""

    def __init__(self, settings: CameraSettings, bus):
        if bus is None:
            raise CameraError("the sim camera needs a bus to reach the twin")
        self.camera_id, self.settings, self.bus = settings.id, settings, bus
        self.key = bus.keys.twin_camera(settings.id)

    def grab(self, T_base_camera: np.ndarray | None = None) -> CameraFrame:
        from services.common.bus import QueryFailed

        req = FrameRequest(camera_id=self.camera_id, encoding=self.settings.encoding, T_base_camera=T_base_camera)
        try:
            return self.bus.query(self.key, req, CameraFrame, timeout=self.settings.timeout_s)
        except QueryFailed as exc:
            raise CameraError(f"twin camera {self.camera_id}: {exc}") from exc

    def close(self) -> None:
        pass


#: librealsense distortion models (``rs.distortion`` member names) -> ``CameraIntrinsics.model``, and
#: how many of the stream's five coefficients the model uses. ``brown_conrady`` is OpenCV's
#: (k1, k2, p1, p2, k3) model, the one the pose stage and the orchestrator undistort with; the
#: others keep the device's coefficients under the device's name, so a consumer can tell them
#: apart (librealsense rs_types.h, "rs2_distortion").
REALSENSE_DISTORTION_MODELS: dict[str, tuple[str, int]] = {
    "none": ("pinhole", 0),
    "brown_conrady": ("brown_conrady", 5),
    "modified_brown_conrady": ("modified_brown_conrady", 5),
    "inverse_brown_conrady": ("inverse_brown_conrady", 5),
    "kannala_brandt4": ("kannala_brandt4", 4),
    "ftheta": ("ftheta", 1),
}


def realsense_intrinsics(width: int, height: int, fx: float, fy: float, ppx: float, ppy: float,
                         distortion: str, coeffs: list[float], depth_scale_m: float) -> CameraIntrinsics:
    """CameraIntrinsics (pixels; ``depth_scale_m`` metres per depth unit) from a RealSense stream's
    intrinsics; ``distortion`` is the ``rs.distortion`` member name. A model with all-zero
    coefficients distorts nothing and is reported as ``pinhole`` with no coefficients."""
    if distortion not in REALSENSE_DISTORTION_MODELS:
        raise CameraError(f"RealSense distortion model {distortion!r} is not one of "
                          f"{sorted(REALSENSE_DISTORTION_MODELS)}")
    model, n_coeffs = REALSENSE_DISTORTION_MODELS[distortion]
    used = [float(c) for c in list(coeffs)[:n_coeffs]]
    if not any(used):
        model, used = "pinhole", []
    return CameraIntrinsics(width=width, height=height, fx=fx, fy=fy, cx=ppx, cy=ppy, depth_scale=float(depth_scale_m),
                            distortion=used, model=model)


#: Milliseconds one wait for a RealSense frame set lasts before the driver checks whether a
#: recording has ended (so the end shows within this, not after the whole timeout).
REALSENSE_POLL_MS = 50


class RealSenseCamera:
    """Intel RealSense (D415/D435...): colour RGB8 and Z16 depth aligned to colour, from a device or,
    when ``path`` names a librealsense recording (``.db3``; ``.bag`` from older versions), from
    that file: its streams as recorded (``width``/``height``/``fps`` are not applied), played at
    the recorded rate when ``real_time`` and as fast as read otherwise, and from the start again at
    the end when ``loop``."""

    def __init__(self, settings: CameraSettings):
        try:
            import pyrealsense2 as rs
        except ImportError as exc:
            raise MissingExtra("realsense", "pyrealsense2", "install the extra: pip install 'harvest-services[realsense]'"
                               " (or pip install pyrealsense2)") from exc
        self.rs, self.settings, self.camera_id = rs, settings, settings.id
        self.pipeline = rs.pipeline()
        self.playback = None
        profile = self._start()
        self.align = rs.align(rs.stream.color)
        depth_scale = profile.get_device().first_depth_sensor().get_depth_scale()
        ci = profile.get_stream(rs.stream.color).as_video_stream_profile().get_intrinsics()
        self.intrinsics = realsense_intrinsics(ci.width, ci.height, ci.fx, ci.fy, ci.ppx, ci.ppy, ci.model.name,
                                               ci.coeffs, depth_scale)
        self.framer = _Framer(settings.id, "vision/realsense")

    def _config(self, settings: CameraSettings):
        rs = self.rs
        cfg = rs.config()
        if settings.path is not None:
            if not Path(settings.path).is_file():
                raise CameraError(f"RealSense {settings.id}: recording {settings.path} does not exist")
            # The driver loops itself (restarting at the end): librealsense's own repeat restarts the
            # pipeline with a new playback device that has lost the real-time setting.
            cfg.enable_device_from_file(str(settings.path), repeat_playback=False)
            # A recording holds the streams it holds: ask for the formats, any size and rate.
            cfg.enable_stream(rs.stream.color, -1, 0, 0, rs.format.rgb8, 0)
            cfg.enable_stream(rs.stream.depth, -1, 0, 0, rs.format.z16, 0)
            return cfg
        # No device attached: say so at once (the pipeline would look for one for ~15 s first).
        serials = [d.get_info(rs.camera_info.serial_number) for d in rs.context().query_devices()]
        if not serials:
            raise CameraError(f"RealSense {settings.id}: no RealSense device is connected")
        if settings.device and settings.device not in serials:
            raise CameraError(f"RealSense {settings.id}: device {settings.device} is not connected "
                              f"(connected: {', '.join(serials)})")
        if settings.device:
            cfg.enable_device(settings.device)
        cfg.enable_stream(rs.stream.color, settings.width, settings.height, rs.format.rgb8, settings.fps)
        cfg.enable_stream(rs.stream.depth, settings.width, settings.height, rs.format.z16, settings.fps)
        return cfg

    def _start(self):
        """Start the pipeline. A recording's playback device is set up before it starts (the
        config resolves to the device the pipeline then uses), so no frame plays before the
        real-time choice applies."""
        s = self.settings
        cfg = self._config(s)
        try:
            if s.path is not None:
                resolved = cfg.resolve(self.rs.pipeline_wrapper(self.pipeline))
                self.playback = resolved.get_device().as_playback()
                self.playback.set_real_time(s.real_time)
            return self.pipeline.start(cfg)
        except RuntimeError as exc:
            what = (f"recording {s.path} (needs an rgb8 colour and a z16 depth stream)" if s.path is not None
                    else s.device or "(first)")
            raise CameraError(f"RealSense {what} did not start: {exc}") from exc

    def _next_frameset(self):
        """The next frame set within ``timeout_s``; at the end of a recording, the recording again
        from its start (``loop``) or CameraError."""
        deadline = time.monotonic() + self.settings.timeout_s
        while True:
            ok, frames = self.pipeline.try_wait_for_frames(REALSENSE_POLL_MS)
            if ok:
                return frames
            if self._ended():
                if not self.settings.loop:
                    raise CameraError(f"RealSense {self.camera_id}: end of recording {self.settings.path}")
                self.pipeline.stop()
                self._start()
                deadline = time.monotonic() + self.settings.timeout_s
            elif time.monotonic() > deadline:
                raise CameraError(f"RealSense {self.camera_id}: no frame within {self.settings.timeout_s} s")

    def _ended(self) -> bool:
        """A recording played to its end (and not looping)."""
        return self.playback is not None and self.playback.current_status() == self.rs.playback_status.stopped

    def grab(self, T_base_camera: np.ndarray | None = None) -> CameraFrame:
        frames = self._next_frameset()
        frames = self.align.process(frames)
        color, depth = frames.get_color_frame(), frames.get_depth_frame()
        if not color or not depth:
            raise CameraError(f"RealSense {self.camera_id}: frame set without colour or depth")
        return self.framer.frame(np.asanyarray(color.get_data()).copy(), np.asanyarray(depth.get_data()).copy(),
                                 self.intrinsics, self.settings.extrinsic())

    def close(self) -> None:
        self.pipeline.stop()


class ZedCamera:
    """Stereolabs ZED / ZED2 via the ZED SDK: left image and depth (metres -> uint16 mm) aligned to it."""

    DEPTH_SCALE_M = 0.001

    def __init__(self, settings: CameraSettings):
        try:
            import pyzed.sl as sl
        except ImportError as exc:
            raise MissingExtra("zed", "pyzed", "install the Stereolabs ZED SDK, then its Python API "
                               "(python get_python_api.py from the SDK)") from exc
        self.sl, self.settings, self.camera_id = sl, settings, settings.id
        init = sl.InitParameters()
        init.camera_resolution = sl.RESOLUTION.HD1080 if settings.height >= 1080 else sl.RESOLUTION.HD720
        init.camera_fps = settings.fps
        init.depth_mode = sl.DEPTH_MODE.ULTRA
        init.coordinate_units = sl.UNIT.METER
        if settings.device:
            init.set_from_serial_number(int(settings.device))
        self.cam = sl.Camera()
        status = self.cam.open(init)
        if status != sl.ERROR_CODE.SUCCESS:
            raise CameraError(f"ZED {settings.device or '(first)'} did not open: {status}")
        calib = self.cam.get_camera_information().camera_configuration.calibration_parameters.left_cam
        res = self.cam.get_camera_information().camera_configuration.resolution
        self.intrinsics = CameraIntrinsics(width=res.width, height=res.height, fx=calib.fx, fy=calib.fy, cx=calib.cx,
                                           cy=calib.cy, depth_scale=self.DEPTH_SCALE_M,
                                           distortion=[float(d) for d in list(calib.disto)[:5]])
        self.image, self.depth, self.runtime = sl.Mat(), sl.Mat(), sl.RuntimeParameters()
        self.framer = _Framer(settings.id, "vision/zed")

    def grab(self, T_base_camera: np.ndarray | None = None) -> CameraFrame:
        sl = self.sl
        if self.cam.grab(self.runtime) != sl.ERROR_CODE.SUCCESS:
            raise CameraError(f"ZED {self.camera_id}: grab failed")
        self.cam.retrieve_image(self.image, sl.VIEW.LEFT)
        self.cam.retrieve_measure(self.depth, sl.MEASURE.DEPTH)
        rgb = self.image.get_data()[:, :, 2::-1].copy()  # BGRA -> RGB
        return self.framer.frame(rgb, depth_m_to_units(self.depth.get_data(), self.DEPTH_SCALE_M), self.intrinsics,
                                 self.settings.extrinsic())

    def point_cloud(self) -> np.ndarray:
        """The organised point cloud of the last grab: HxWx3 float32 metres in the left camera's
        frame (NaN where the SDK has no depth), pixel-aligned with the RGB image."""
        cloud = self.sl.Mat()
        self.cam.retrieve_measure(cloud, self.sl.MEASURE.XYZ)
        return np.asarray(cloud.get_data()[:, :, :3], np.float32).copy()

    def close(self) -> None:
        self.cam.close()


def depth_m_to_units(depth_m: np.ndarray, depth_scale_m: float) -> np.ndarray:
    """Float metres (NaN/inf where unknown) -> uint16 units of ``depth_scale_m``, 0 for no depth."""
    d = np.nan_to_num(np.asarray(depth_m, np.float32), nan=0.0, posinf=0.0, neginf=0.0) / depth_scale_m
    return np.clip(np.rint(d), 0, 65535).astype(np.uint16)


def intrinsics_from_hfov(width: int, height: int, hfov_deg: float) -> CameraIntrinsics:
    """Pinhole intrinsics of an uncalibrated camera from its horizontal field of view (degrees)."""
    f = (width / 2) / math.tan(math.radians(hfov_deg) / 2)
    return CameraIntrinsics(width=width, height=height, fx=f, fy=f, cx=width / 2, cy=height / 2)


class OpenCvCamera:
    """A USB camera through OpenCV (the in-palm endoscope): RGB only."""

    def __init__(self, settings: CameraSettings):
        import cv2

        self.cv2, self.settings, self.camera_id = cv2, settings, settings.id
        src = int(settings.device) if settings.device.isdigit() or not settings.device else settings.device
        self.cap = cv2.VideoCapture(src if settings.device else 0)
        if not self.cap.isOpened():
            raise CameraError(f"OpenCV could not open camera {settings.device or 0!r}")
        self.cap.set(cv2.CAP_PROP_FRAME_WIDTH, settings.width)
        self.cap.set(cv2.CAP_PROP_FRAME_HEIGHT, settings.height)
        self.intrinsics = settings.intrinsics
        if self.intrinsics is None:
            log.warning("camera %s has no calibrated intrinsics; assuming a %.0f deg horizontal field of view",
                        settings.id, settings.hfov_deg)
        self.framer = _Framer(settings.id, "vision/opencv")

    def grab(self, T_base_camera: np.ndarray | None = None) -> CameraFrame:
        ok, bgr = self.cap.read()
        if not ok or bgr is None:
            raise CameraError(f"OpenCV camera {self.camera_id}: no frame")
        h, w = bgr.shape[:2]
        intr = self.intrinsics
        if intr is None or (intr.width, intr.height) != (w, h):
            intr = intrinsics_from_hfov(w, h, self.settings.hfov_deg)
        return self.framer.frame(self.cv2.cvtColor(bgr, self.cv2.COLOR_BGR2RGB), None, intr,
                                 T_base_camera if T_base_camera is not None else self.settings.extrinsic())

    def close(self) -> None:
        self.cap.release()


def load_intrinsics_file(path: Path) -> tuple[CameraIntrinsics, np.ndarray | None]:
    """``intrinsics.yaml``/``.json``: CameraIntrinsics fields, optionally ``T_base_camera`` (4x4, m)."""
    try:
        data = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise CameraError(f"cannot read intrinsics file {path}: {exc}") from exc
    if not isinstance(data, dict):
        raise CameraError(f"intrinsics file {path} must hold a mapping of CameraIntrinsics fields")
    T = data.pop("T_base_camera", None)
    try:
        intr = CameraIntrinsics(**data)
    except ValueError as exc:
        raise CameraError(f"intrinsics file {path}: {exc}") from exc
    return intr, None if T is None else CameraSettings(T_base_camera=T).extrinsic()


class FilesCamera:
    """A folder of ``NAME_rgb.png`` (or ``.jpg``) + ``NAME_depth.png`` (uint16) + ``intrinsics.yaml``."""

    def __init__(self, settings: CameraSettings):
        import cv2

        self.cv2, self.settings, self.camera_id = cv2, settings, settings.id
        folder = settings.path
        if folder is None or not Path(folder).is_dir():
            raise CameraError(f"files camera {settings.id}: folder {folder} does not exist")
        folder = Path(folder)
        cand = [folder / n for n in ("intrinsics.yaml", "intrinsics.yml", "intrinsics.json")]
        found = [p for p in cand if p.is_file()]
        if not found:
            raise CameraError(f"files camera {settings.id}: no intrinsics.yaml in {folder}")
        self.intrinsics, T = load_intrinsics_file(found[0])
        self.T = T if T is not None else settings.extrinsic()
        self.items = sorted(p for p in folder.iterdir() if p.stem.endswith("_rgb") and p.suffix.lower() in
                            (".png", ".jpg", ".jpeg"))
        if not self.items:
            raise CameraError(f"files camera {settings.id}: no NAME_rgb.png images in {folder}")
        self.index = 0
        self.framer = _Framer(settings.id, "vision/files")

    def grab(self, T_base_camera: np.ndarray | None = None) -> CameraFrame:
        cv2 = self.cv2
        if self.index >= len(self.items):
            if not self.settings.loop:
                raise CameraError(f"files camera {self.camera_id}: end of {len(self.items)} images")
            self.index = 0
        rgb_path = self.items[self.index]
        self.index += 1
        bgr = cv2.imread(str(rgb_path), cv2.IMREAD_COLOR)
        if bgr is None:
            raise CameraError(f"cannot read image {rgb_path}")
        depth_path = rgb_path.with_name(rgb_path.stem[: -len("_rgb")] + "_depth.png")
        depth = None
        if depth_path.is_file():
            depth = cv2.imread(str(depth_path), cv2.IMREAD_UNCHANGED)
            if depth is None or depth.dtype != np.uint16 or depth.shape != bgr.shape[:2]:
                raise CameraError(f"{depth_path} must be a 16-bit single-channel PNG the size of {rgb_path.name}")
        return self.framer.frame(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), depth, self.intrinsics, self.T)

    def close(self) -> None:
        pass


def record_frame(frame: CameraFrame, folder: str | Path) -> Path:
    """Append one frame to a replay folder (``<seq:08d>.msgpack``)."""
    from schemas.codec import encode

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    out = folder / f"{frame.header.seq:08d}.msgpack"
    out.write_bytes(bytes(encode(frame)))
    return out


class ReplayCamera:
    """Recorded frames (``*.msgpack`` files written by :func:`record_frame`), in name order,
    renumbered and restamped as they are replayed; pacing is ``fps``."""

    def __init__(self, settings: CameraSettings):
        self.settings, self.camera_id = settings, settings.id
        if settings.path is None or not Path(settings.path).is_dir():
            raise CameraError(f"replay camera {settings.id}: folder {settings.path} does not exist")
        self.items = sorted(Path(settings.path).glob("*.msgpack"))
        if not self.items:
            raise CameraError(f"replay camera {settings.id}: no *.msgpack frames in {settings.path}")
        self.index, self.seq, self.next_t = 0, 0, 0.0

    def grab(self, T_base_camera: np.ndarray | None = None) -> CameraFrame:
        from schemas.codec import CodecError, decode

        if self.index >= len(self.items):
            if not self.settings.loop:
                raise CameraError(f"replay camera {self.camera_id}: end of recording")
            self.index = 0
        path = self.items[self.index]
        self.index += 1
        try:
            frame = decode(path.read_bytes(), CameraFrame)
        except CodecError as exc:
            raise CameraError(f"recorded frame {path} is not a CameraFrame: {exc}") from exc
        self.next_t = self._pace(self.next_t, 1.0 / self.settings.fps)
        seq = self.seq
        self.seq += 1
        header = Header(seq=seq, frame_id=f"{self.camera_id}-{seq}", source="vision/replay")
        return frame.model_copy(update={"header": header, "camera_id": self.camera_id})

    @staticmethod
    def _pace(due_s: float, period_s: float) -> float:
        """Sleep until ``due_s`` (monotonic s); return when the next frame is due. The schedule is
        fixed (due + period), so sleep overshoot does not add up and the stream keeps ``fps`` on
        average; a consumer more than a period late restarts the schedule rather than get a burst."""
        wait = due_s - time.monotonic()
        if wait > 0:
            time.sleep(wait)
        now = time.monotonic()
        return due_s + period_s if now - due_s < period_s else now + period_s

    def close(self) -> None:
        pass


def open_camera(settings: CameraSettings, bus=None) -> Camera:
    """The driver ``settings.driver`` names. The sim camera needs ``bus`` (real or fake)."""
    if settings.driver == "sim":
        return SimCamera(settings, bus)
    if settings.driver == "realsense":
        return RealSenseCamera(settings)
    if settings.driver == "zed":
        return ZedCamera(settings)
    if settings.driver == "opencv":
        return OpenCvCamera(settings)
    if settings.driver == "files":
        return FilesCamera(settings)
    if settings.driver == "replay":
        return ReplayCamera(settings)
    raise CameraError(f"unknown camera driver {settings.driver!r}")
