"""The RealSense driver against a librealsense recording of a synthetic device.

A ``rs.software_device`` with a depth and a colour sensor (known intrinsics, distortion model,
depth units and pixel values per frame) is recorded with ``rs.recorder`` and played back through
``driver: realsense`` with ``path:``; no camera is needed, only the pyrealsense2 wheel.
"""

from __future__ import annotations

import numpy as np
import pytest

from services.vision.camera import CameraError, CameraSettings, open_camera, realsense_intrinsics

rs = pytest.importorskip("pyrealsense2", reason="pyrealsense2 (the RealSense SDK wheel) is not installed; "
                         "pip install pyrealsense2 to run the RealSense playback tests")

WIDTH_PX, HEIGHT_PX, FPS = 64, 48, 30
#: Depth units of the synthetic device (metres per unit), the D415's default.
DEPTH_UNITS_M = 0.001
N_FRAMES = 8
#: Colour distortion as a D400 colour sensor may report it (inverse Brown-Conrady, 5 coefficients).
COLOR_COEFFS = [0.1, -0.05, 0.001, 0.002, 0.01]
COLOR_FX_PX = 60.0
DEPTH_FX_PX = 50.0
#: Seconds the driver waits for a frame. The end of a recording shows within the driver's 50 ms
#: poll of the playback status whatever this is, so this only bounds a stall; it is generous
#: because on a loaded machine (a parallel run beside the cell tests) the first frame after the
#: loop's restart of the playback can take longer than the 1 s this once was.
GRAB_TIMEOUT_S = 10.0


def _intrinsics(fx: float, model, coeffs: list[float]):
    i = rs.intrinsics()
    i.width, i.height, i.ppx, i.ppy, i.fx, i.fy = WIDTH_PX, HEIGHT_PX, 31.5, 23.5, fx, fx
    i.model, i.coeffs = model, coeffs
    return i


def _stream(kind, fmt, bpp: int, intr, uid: int):
    v = rs.video_stream()
    v.type, v.fmt, v.bpp, v.intrinsics, v.index, v.uid = kind, fmt, bpp, intr, 0, uid
    v.width, v.height, v.fps = WIDTH_PX, HEIGHT_PX, FPS
    return v


def depth_of(n: int) -> np.ndarray:
    return np.full((HEIGHT_PX, WIDTH_PX), 500 + n, np.uint16)


def colour_of(n: int) -> np.ndarray:
    c = np.zeros((HEIGHT_PX, WIDTH_PX, 3), np.uint8)
    c[..., 0], c[..., 2] = n, 200
    return c


def record_synthetic(path, color_model=None) -> None:
    """Record N_FRAMES of a software device to ``path`` (.db3): depth 500+n units, colour red = n."""
    dev = rs.software_device()
    depth_sensor, color_sensor = dev.add_sensor("Depth"), dev.add_sensor("Color")
    depth_profile = depth_sensor.add_video_stream(
        _stream(rs.stream.depth, rs.format.z16, 2, _intrinsics(DEPTH_FX_PX, rs.distortion.brown_conrady, [0.0] * 5), 1))
    color_profile = color_sensor.add_video_stream(
        _stream(rs.stream.color, rs.format.rgb8, 3,
                _intrinsics(COLOR_FX_PX, color_model or rs.distortion.inverse_brown_conrady, COLOR_COEFFS), 2))
    depth_sensor.add_read_only_option(rs.option.depth_units, DEPTH_UNITS_M)
    dev.create_matcher(rs.matchers.default)
    recorder = rs.recorder(str(path), dev)
    for sensor, profile in ((depth_sensor, depth_profile), (color_sensor, color_profile)):
        sensor.open(profile)
        sensor.start(lambda f: None)
    for n in range(N_FRAMES):
        for sensor, profile, pixels, bpp in ((depth_sensor, depth_profile, depth_of(n), 2),
                                             (color_sensor, color_profile, colour_of(n), 3)):
            f = rs.software_video_frame()
            f.pixels, f.bpp, f.stride = pixels, bpp, WIDTH_PX * bpp
            f.timestamp, f.frame_number = n * 1000.0 / FPS, n
            f.domain = rs.timestamp_domain.hardware_clock
            f.profile = profile.as_video_stream_profile()
            if sensor is depth_sensor:
                f.depth_units = DEPTH_UNITS_M
            sensor.on_video_frame(f)
    for sensor in (depth_sensor, color_sensor):
        sensor.stop()
        sensor.close()
    del recorder  # the recorder writes the file when it is released


@pytest.fixture
def recording(tmp_path):
    path = tmp_path / "synthetic.db3"
    record_synthetic(path)
    return path


def _settings(path, loop: bool) -> CameraSettings:
    return CameraSettings(id="d415", driver="realsense", path=path, loop=loop, real_time=False,
                          timeout_s=GRAB_TIMEOUT_S)


def test_recording_plays_through_the_driver_with_its_intrinsics_and_distortion(recording):
    cam = open_camera(_settings(recording, loop=False))
    try:
        k = cam.intrinsics
        assert (k.width, k.height, k.fx, k.cx, k.cy) == (WIDTH_PX, HEIGHT_PX, COLOR_FX_PX, 31.5, 23.5)
        assert k.model == "inverse_brown_conrady"
        assert k.distortion == pytest.approx(COLOR_COEFFS, abs=1e-7)
        assert k.depth_scale == pytest.approx(DEPTH_UNITS_M, rel=1e-6)
        frames = [cam.grab() for _ in range(N_FRAMES)]
        with pytest.raises(CameraError, match="end of recording"):
            cam.grab()
    finally:
        cam.close()
    assert [f.header.seq for f in frames] == list(range(N_FRAMES))
    for n, f in enumerate(frames):
        rgb, depth = f.rgb.to_array(), f.depth.to_array()
        assert rgb.shape == (HEIGHT_PX, WIDTH_PX, 3) and depth.shape == (HEIGHT_PX, WIDTH_PX)
        assert rgb[0, 0].tolist() == colour_of(n)[0, 0].tolist()
        # depth aligned to colour: the centre keeps the synthetic value (uniform depth plane)
        assert depth[HEIGHT_PX // 2, WIDTH_PX // 2] == 500 + n


def test_loop_starts_the_recording_again(recording):
    cam = open_camera(_settings(recording, loop=True))
    try:
        reds = [int(cam.grab().rgb.to_array()[0, 0, 0]) for _ in range(2 * N_FRAMES + 2)]
    finally:
        cam.close()
    # the driver restarts the recording at its end, so no frame is dropped or repeated at the wrap
    assert reds == list(range(N_FRAMES)) * 2 + [0, 1], reds


def test_missing_recording_is_a_clear_error(tmp_path):
    with pytest.raises(CameraError, match="does not exist"):
        open_camera(_settings(tmp_path / "none.db3", loop=False))


def test_no_device_connected_is_refused_at_once_with_what_is_missing():
    """With no recording named and no device on the bus, the driver refuses at once (librealsense's
    pipeline would first look for a device for about 15 s)."""
    if len(rs.context().query_devices()):
        pytest.skip("a RealSense device is connected here")
    import time

    t0 = time.monotonic()
    with pytest.raises(CameraError, match="no RealSense device is connected"):
        open_camera(CameraSettings(id="d415", driver="realsense"))
    assert time.monotonic() - t0 < 5.0  # generous: the device query itself takes ~0.1 s


@pytest.mark.parametrize("name,model,n", [("none", "pinhole", 0), ("brown_conrady", "brown_conrady", 5),
                                          ("kannala_brandt4", "kannala_brandt4", 4), ("ftheta", "ftheta", 1)])
def test_distortion_models_map_to_ours(name, model, n):
    k = realsense_intrinsics(640, 480, 600.0, 600.0, 320.0, 240.0, name, [0.1, 0.2, 0.3, 0.4, 0.5], 0.001)
    assert k.model == model and k.distortion == pytest.approx([0.1, 0.2, 0.3, 0.4, 0.5][:n])


def test_zero_coefficients_are_pinhole():
    k = realsense_intrinsics(640, 480, 600.0, 600.0, 320.0, 240.0, "inverse_brown_conrady", [0.0] * 5, 0.001)
    assert k.model == "pinhole" and k.distortion == []
    with pytest.raises(CameraError, match="not one of"):
        realsense_intrinsics(640, 480, 600.0, 600.0, 320.0, 240.0, "tangent", [], 0.001)
