"""Detections with instance masks, and the depth the pose stage needs downstream."""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationInfo, model_validator

from schemas.base import MAX_STAMP_NS, Header, Message, NDArray, Transform, ndarray, register
from schemas.camera import CameraIntrinsics, ImagePlane
from schemas.limits import limits_from

MaskEncoding = Literal["bitpacked", "rle"]


class InstanceMask(BaseModel):
    """A binary mask stored within its box: ``x0, y0`` is the top-left pixel of a ``width`` x
    ``height`` window of the full image.

    ``bitpacked``: ``numpy.packbits`` of the row-major window. ``rle``: uint32 run lengths of the
    row-major window, starting with a run of zeros (COCO-style, but row-major).

    The window's size is held to :class:`~schemas.limits.WireLimits` before anything is unpacked:
    a few runs may not declare a window of hundreds of megabytes.
    """

    model_config = ConfigDict(extra="forbid", arbitrary_types_allowed=True)

    x0: int = Field(ge=0)
    y0: int = Field(ge=0)
    width: int = Field(ge=0, le=16384)
    height: int = Field(ge=0, le=16384)
    encoding: MaskEncoding = "bitpacked"
    data: NDArray

    @model_validator(mode="after")
    def _check(self, info: ValidationInfo) -> "InstanceMask":
        refusal = limits_from(info.context).image_refusal(self.width, self.height, "mask window")
        if refusal:
            raise ValueError(refusal)
        n = self.width * self.height
        if self.encoding == "bitpacked":
            if self.data.dtype != np.uint8 or self.data.size != (n + 7) // 8:
                raise ValueError(f"bitpacked mask needs {(n + 7) // 8} uint8 bytes, has {self.data.size}")
        else:
            if self.data.dtype.kind not in "ui" or self.data.ndim != 1:
                raise ValueError("rle mask runs must be a 1-D integer array")
            # Each run within 0..n first, so the sum below cannot wrap around int64.
            if self.data.size and (int(self.data.min()) < 0 or int(self.data.max()) > n):
                raise ValueError(f"rle mask runs must each be 0..{n} pixels")
            if int(self.data.sum(dtype=np.int64)) != n:
                raise ValueError(f"rle mask runs must sum to {n} pixels")
        return self

    @classmethod
    def from_window(cls, window: np.ndarray, x0: int, y0: int, encoding: MaskEncoding = "bitpacked") -> "InstanceMask":
        """Pack a boolean ``height x width`` window whose top-left pixel is (x0, y0)."""
        window = np.asarray(window, dtype=bool)
        h, w = window.shape
        flat = window.reshape(-1)
        if encoding == "bitpacked":
            data = np.packbits(flat)
        else:
            change = np.flatnonzero(np.diff(flat.astype(np.int8))) + 1
            edges = np.concatenate([[0], change, [flat.size]])
            runs = np.diff(edges).astype(np.uint32)
            if flat.size and flat[0]:
                runs = np.concatenate([[0], runs]).astype(np.uint32)
            data = runs
        return cls(x0=x0, y0=y0, width=w, height=h, encoding=encoding, data=data)

    @classmethod
    def from_full(cls, mask: np.ndarray, encoding: MaskEncoding = "bitpacked") -> "InstanceMask":
        """Pack a full-image boolean mask, keeping only its bounding window."""
        ys, xs = np.nonzero(mask)
        if ys.size == 0:
            return cls.from_window(np.zeros((0, 0), bool), 0, 0, encoding)
        y0, y1, x0, x1 = ys.min(), ys.max() + 1, xs.min(), xs.max() + 1
        return cls.from_window(mask[y0:y1, x0:x1], int(x0), int(y0), encoding)

    def window(self) -> np.ndarray:
        """The boolean ``height x width`` window."""
        n = self.width * self.height
        if self.encoding == "bitpacked":
            flat = np.unpackbits(self.data, count=n).astype(bool)
        else:
            values = np.arange(self.data.size) % 2 == 1
            flat = np.repeat(values, self.data.astype(np.int64))
        return flat.reshape(self.height, self.width)

    def to_full(self, height: int, width: int) -> np.ndarray:
        """The mask pasted into a boolean ``height x width`` image (clipped at the borders)."""
        full = np.zeros((height, width), bool)
        win = self.window()
        y1, x1 = min(self.y0 + self.height, height), min(self.x0 + self.width, width)
        if y1 > self.y0 and x1 > self.x0:
            full[self.y0 : y1, self.x0 : x1] = win[: y1 - self.y0, : x1 - self.x0]
        return full


class Detection(BaseModel):
    """One detected instance. ``box_xyxy`` in pixels of the full frame; ``score`` in 0..1.

    ``depth`` is the depth window under the box (same origin as ``depth_x0``, ``depth_y0``) so the
    pose stage needs nothing else from the frame."""

    model_config = ConfigDict(extra="forbid", arbitrary_types_allowed=True)

    detection_id: str = Field(min_length=1, max_length=96)
    class_id: int = Field(ge=0)
    class_name: str = ""
    score: float = Field(ge=0.0, le=1.0)
    box_xyxy: ndarray(np.float32, (4,), finite=True)
    mask: InstanceMask | None = None
    depth: ImagePlane | None = None
    depth_x0: int = Field(0, ge=0)
    depth_y0: int = Field(0, ge=0)


@register("harvest.DetectionSet", 1)
class DetectionSet(Message):
    """All detections in one frame, with what the pose stage needs: intrinsics (depth scale
    included) and the camera pose in the base frame when known. ``timings_ms`` holds per-stage
    wall times in milliseconds (e.g. ``preprocess``, ``inference``, ``postprocess``)."""

    header: Header
    camera_id: str = Field(min_length=1, max_length=64)
    image_width: int = Field(gt=0)
    image_height: int = Field(gt=0)
    intrinsics: CameraIntrinsics
    T_base_camera: Transform | None = None
    detections: list[Detection] = Field(default_factory=list, max_length=1000)
    model_name: str = ""
    timings_ms: dict[str, float] = Field(default_factory=dict)
    #: When the frame's image was captured (ns, wall clock: its CameraFrame's stamp); 0 unknown.
    #: The header's stamp is when the detections were made, up to a pipeline latency later.
    frame_stamp_ns: int = Field(0, ge=0, le=MAX_STAMP_NS)

    @model_validator(mode="after")
    def _bounded(self, info: ValidationInfo) -> "DetectionSet":
        """Refuse a set whose declared sizes would cost more than its image: the image itself, a
        mask or depth window outside it, or masks (or depth windows) covering together more than
        ``max_cover_factor`` times its area. Runs before any consumer unpacks a window."""
        limits = limits_from(info.context)
        refusal = limits.image_refusal(self.image_width, self.image_height, "detection image")
        if refusal:
            raise ValueError(refusal)
        budget = limits.max_cover_factor * self.image_width * self.image_height
        mask_px = depth_px = 0
        for det in self.detections:
            if det.mask is not None:
                m = det.mask
                if m.x0 + m.width > self.image_width or m.y0 + m.height > self.image_height:
                    raise ValueError(f"{det.detection_id}: mask window {m.width} x {m.height} at ({m.x0}, {m.y0}) "
                                     f"leaves the {self.image_width} x {self.image_height} image")
                mask_px += m.width * m.height
            if det.depth is not None:
                h, w = det.depth.shape[0], det.depth.shape[1]
                if det.depth_x0 + w > self.image_width or det.depth_y0 + h > self.image_height:
                    raise ValueError(f"{det.detection_id}: depth window {w} x {h} at ({det.depth_x0}, {det.depth_y0}) "
                                     f"leaves the {self.image_width} x {self.image_height} image")
                depth_px += w * h
        if mask_px > budget or depth_px > budget:
            raise ValueError(f"masks cover {mask_px} px and depth windows {depth_px} px, over "
                             f"{limits.max_cover_factor} x the {self.image_width * self.image_height} px image")
        return self
