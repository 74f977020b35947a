"""Every schema round-trips bit-exactly; garbage never escapes a decoder or a subscriber."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

import schemas
from schemas import (
    CameraFrame,
    CameraIntrinsics,
    CodecError,
    EStop,
    Header,
    ImagePlane,
    InstanceMask,
    InvalidMessage,
    MalformedMessage,
    PointCloud,
    SchemaMismatch,
    SchemaVersionError,
    TargetPose,
    decode,
    encode,
    registry,
    same_message,
)
from schemas.codec import MAGIC
from tests.support.fuzz import examples
from tests.support.schema_strategies import model

ALL_SCHEMAS = sorted(registry().items())


#: Random messages of each schema round-tripped (the heaviest schemas draw about 30 ms each).
ROUND_TRIPS = examples(fast=10, full=25)


@pytest.mark.parametrize("name,cls", ALL_SCHEMAS, ids=[n for n, _ in ALL_SCHEMAS])
def test_every_schema_round_trips(name, cls):
    @settings(max_examples=ROUND_TRIPS, deadline=None, suppress_health_check=list(HealthCheck))
    @given(model(cls))
    def check(msg):
        data = encode(msg)
        back = decode(bytes(data), cls)
        assert type(back) is cls
        assert bytes(encode(back)) == bytes(data)

    check()


def _frame() -> CameraFrame:
    rng = np.random.default_rng(0)
    return CameraFrame(
        header=Header(seq=3, frame_id="d415-3", source="vision"),
        camera_id="d415",
        intrinsics=CameraIntrinsics(width=1280, height=720, fx=910.0, fy=910.0, cx=640.0, cy=360.0),
        rgb=ImagePlane.from_array(rng.integers(0, 256, (720, 1280, 3), dtype=np.uint8)),
        depth=ImagePlane.from_array(rng.integers(0, 65535, (720, 1280), dtype=np.uint16)),
    )


def test_frame_arrays_keep_dtype_shape_and_bytes():
    frame = _frame()
    back = decode(encode(frame), CameraFrame)
    assert back.rgb.data.dtype == np.uint8 and back.rgb.data.shape == (720, 1280, 3)
    assert back.depth.data.dtype == np.uint16
    assert np.array_equal(back.rgb.data, frame.rgb.data)
    assert np.array_equal(back.depth.data, frame.depth.data)
    assert same_message(back, frame)


def test_decoded_arrays_are_read_only_views():
    back = decode(encode(_frame()), CameraFrame)
    with pytest.raises(ValueError):
        back.depth.data[0, 0] = 1


def test_non_contiguous_and_big_endian_arrays_round_trip():
    pts = np.arange(30, dtype=">f4").reshape(10, 3)
    cloud = PointCloud(header=Header(), points=np.asfortranarray(pts.astype(np.float32)))
    back = decode(encode(cloud), PointCloud)
    assert np.array_equal(back.points, pts.astype(np.float32))


def test_compressed_planes_decode_to_the_image():
    depth = (np.arange(64 * 48, dtype=np.uint16).reshape(48, 64) * 7)
    plane = ImagePlane.from_array(depth, "png")
    back = decode(encode(CameraFrame(header=Header(), camera_id="c", rgb=ImagePlane.from_array(np.zeros((48, 64, 3), np.uint8), "jpeg"),
                                     depth=plane, intrinsics=CameraIntrinsics(width=64, height=48, fx=50, fy=50, cx=32, cy=24))), CameraFrame)
    assert np.array_equal(back.depth.to_array(), depth)
    assert back.rgb.to_array().shape == (48, 64, 3)


def test_masks_round_trip_both_encodings():
    rng = np.random.default_rng(1)
    full = rng.random((40, 50)) > 0.6
    for enc in ("bitpacked", "rle"):
        m = InstanceMask.from_full(full, enc)
        assert np.array_equal(m.to_full(40, 50), full)


def test_wrong_schema_is_a_typed_error():
    data = encode(EStop(header=Header(), engaged=True))
    with pytest.raises(SchemaMismatch):
        decode(data, CameraFrame)


def test_newer_version_is_refused():
    data = bytearray(encode(EStop(header=Header(), engaged=True)))
    import msgpack, struct

    hlen = struct.unpack_from("<I", data, 4)[0]
    name, version, body = msgpack.unpackb(bytes(data[8 : 8 + hlen]))
    header = msgpack.packb([name, version + 1, body])
    forged = MAGIC + struct.pack("<I", len(header)) + header
    with pytest.raises(SchemaVersionError):
        decode(forged, EStop)


def test_nan_pose_is_invalid():
    T = np.eye(4)
    T[0, 3] = np.nan
    with pytest.raises(ValueError):
        TargetPose(target_id="t", crop="blackberry", center=np.zeros(3), axis=np.array([0, 0, 1.0]), rotation=np.eye(3),
                   plucking_point=np.zeros(3), confidence=0.5, T_camera_target=T)


def test_array_table_cannot_point_outside_the_buffer():
    data = bytearray(encode(PointCloud(header=Header(), points=np.zeros((4, 3), np.float32))))
    truncated = bytes(data[:-20])
    with pytest.raises(MalformedMessage):
        decode(truncated, PointCloud)


def test_object_dtype_is_refused():
    import msgpack, struct

    ext = msgpack.ExtType(1, msgpack.packb(["|O", [1], 0, 8]))
    header = msgpack.packb(["harvest.PointCloud", 1, {"header": {}, "points": ext}])
    blob = MAGIC + struct.pack("<I", len(header)) + header
    blob += bytes((-len(blob)) % 64) + bytes(8)
    with pytest.raises(MalformedMessage):
        decode(blob, PointCloud)


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=256))
def test_garbage_raises_only_codec_errors(blob):
    for cls in (CameraFrame, EStop, PointCloud):
        try:
            decode(blob, cls)
        except CodecError:
            pass
        try:
            decode(MAGIC + blob, cls)
        except CodecError:
            pass


def test_garbage_with_valid_prefix_and_msgpack_bodies():
    """Well-formed envelopes with wrong or extra fields, and truncations of real messages."""
    import msgpack, struct

    bodies = [{"header": {}, "engaged": "perhaps"}, {"header": {}, "engaged": True, "extra": 1}, [1, 2], {"header": 5}]
    for body in bodies:
        h = msgpack.packb(["harvest.EStop", 1, body])
        with pytest.raises(CodecError):
            decode(MAGIC + struct.pack("<I", len(h)) + h, EStop)
    real = bytes(encode(_frame()))
    for cut in (0, 3, 8, 40, 100, len(real) // 2, len(real) - 1):
        with pytest.raises(CodecError):
            decode(real[:cut], CameraFrame)


def test_invalid_field_names_the_field():
    import msgpack, struct

    h = msgpack.packb(["harvest.EStop", 1, {"header": {"seq": -1}, "engaged": True}])
    with pytest.raises(InvalidMessage, match="seq"):
        decode(MAGIC + struct.pack("<I", len(h)) + h, EStop)


def test_registry_names_are_unique_and_exported():
    names = [c.SCHEMA_NAME for c in registry().values()]
    assert len(names) == len(set(names))
    for cls in registry().values():
        assert cls.SCHEMA_VERSION >= 1
        assert getattr(schemas, cls.__name__, cls) is cls
