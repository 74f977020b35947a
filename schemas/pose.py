"""Segmented point clouds and 6-DoF target poses."""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from schemas.base import MAX_STAMP_NS, Header, Message, Transform, Vec3, ndarray, register


@register("harvest.PointCloud", 1)
class PointCloud(Message):
    """An (N, 3) float32 cloud in metres in ``frame`` ("camera" or "base"); optional (N, 3) uint8 RGB."""

    header: Header
    camera_id: str = ""
    detection_id: str = ""
    frame: Literal["camera", "base"] = "camera"
    points: ndarray(np.float32, (None, 3))
    colors: ndarray(np.uint8, (None, 3)) | None = None


class TargetPose(BaseModel):
    """The pose of one harvest target, as estimated from one detection.

    Camera-frame geometry (metres): ``center``, ``axis`` (unit growth axis from the stem end to
    the free end), ``rotation`` (3x3, columns = target x, y, z axes; z is ``axis``),
    ``plucking_point``. ``T_camera_target`` / ``T_base_target`` are 4x4 transforms of the target
    frame; ``T_base_approach`` is the approach pose T and ``T_base_detach`` the detach pose T'
    (T moved along the picking axis by the crop's item length). ``confidence`` in 0..1; below the
    crop's threshold the orchestrator skips the target. ``extent_m`` holds fitted semi-axes
    (a, b) for an ellipsoid, or the flower diameter (d,).
    """

    model_config = ConfigDict(extra="forbid", arbitrary_types_allowed=True)

    target_id: str = Field(min_length=1, max_length=128)
    detection_id: str = ""
    crop: str = Field(min_length=1, max_length=64)
    center: Vec3
    axis: Vec3
    rotation: ndarray(np.float64, (3, 3), finite=True)
    plucking_point: Vec3
    confidence: float = Field(ge=0.0, le=1.0)
    T_camera_target: Transform
    T_base_target: Transform | None = None
    T_base_approach: Transform | None = None
    T_base_detach: Transform | None = None
    item_length_m: float = Field(0.0, ge=0.0, le=1.0)
    extent_m: list[float] = Field(default_factory=list, max_length=3)
    n_points: int = Field(0, ge=0)
    method: str = ""
    notes: list[str] = Field(default_factory=list, max_length=32)


@register("harvest.TargetSet", 1)
class TargetSet(Message):
    """Target poses estimated from one frame's detections, ordered best first."""

    header: Header
    camera_id: str = ""
    targets: list[TargetPose] = Field(default_factory=list, max_length=1000)
    timings_ms: dict[str, float] = Field(default_factory=dict)
    #: When the image these targets come from was captured (ns, wall clock; its DetectionSet's
    #: ``frame_stamp_ns``); 0 unknown. The header's stamp is when the targets were estimated.
    frame_stamp_ns: int = Field(0, ge=0, le=MAX_STAMP_NS)


@register("harvest.TargetsRequest", 1)
class TargetsRequest(Message):
    """Ask the pose service for the targets of a frame; an empty ``frame_id`` means the latest."""

    camera_id: str = Field(min_length=1, max_length=64)
    frame_id: str = ""
