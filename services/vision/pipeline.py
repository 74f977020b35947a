"""One vision step: a camera frame in, a DetectionSet out (detections, masks, depth under each box).

Pure apart from the detector's onnxruntime session: no bus, no camera. The service calls
:func:`detect_frame` for every frame it grabs and for on-demand requests.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from schemas.base import Header
from schemas.camera import CameraFrame, ImagePlane, PlaneEncoding
from schemas.vision import Detection, DetectionSet, InstanceMask, MaskEncoding
from services.vision.decode import MaskWindow, box_window
from services.vision.detector import DetectorResult


class Detector(Protocol):
    def detect(self, rgb: np.ndarray, with_masks: bool = True) -> DetectorResult: ...


class Segmenter(Protocol):
    def segment(self, rgb: np.ndarray, depth_m: np.ndarray | None, boxes: np.ndarray) -> list[MaskWindow]: ...


@dataclass(frozen=True)
class CameraDetector:
    """What one camera's frames go through: its ``detector``, the ``segmenter`` that replaces the
    detector's masks (None: its own seg head's, or none), and the model's file name and class
    names (id -> name) that go out with each DetectionSet."""

    detector: Detector
    segmenter: Segmenter | None
    model_name: str
    class_names: dict[int, str]


@dataclass(frozen=True)
class StepOptions:
    """How detections are packed: mask and depth-window encodings, and the pixel margin of the depth
    window around each box (so the pose stage can erode and still see the edge)."""

    mask_encoding: MaskEncoding = "bitpacked"
    depth_encoding: PlaneEncoding = "raw"
    depth_margin_px: int = 4
    source: str = "vision"


def depth_in_metres(frame: CameraFrame) -> tuple[np.ndarray | None, np.ndarray | None]:
    """(depth units uint16, depth metres float32) of a frame, or (None, None) without depth."""
    if frame.depth is None:
        return None, None
    d = frame.depth.to_array()
    return d, d.astype(np.float32) * np.float32(frame.intrinsics.depth_scale)


def detect_frame(frame: CameraFrame, detector: Detector, segmenter: Segmenter | None, seq: int,
                 model_name: str, class_names: dict[int, str], opts: StepOptions = StepOptions()) -> DetectionSet:
    """Detect and segment one frame. Masks come from ``segmenter`` (SAM or the classical fallback)
    when one is given, else from the detector's seg head, else the detections carry no mask."""
    t0 = time.perf_counter()
    rgb = frame.rgb.to_array()
    # Depth in metres (a full-frame float copy) only for a segmenter; packing reads the raw units.
    if segmenter is not None:
        depth_units, depth_m = depth_in_metres(frame)
    else:
        depth_units, depth_m = (None if frame.depth is None else frame.depth.to_array()), None
    t_decode = time.perf_counter()
    res = detector.detect(rgb, with_masks=segmenter is None)
    timings = {"decode_frame": (t_decode - t0) * 1e3, **res.timings_ms}
    masks = res.masks
    if segmenter is not None and len(res):
        t = time.perf_counter()
        masks = segmenter.segment(rgb, depth_m, res.boxes)
        timings["segment"] = (time.perf_counter() - t) * 1e3
    t = time.perf_counter()
    h, w = rgb.shape[:2]
    detections = []
    for i in range(len(res)):
        box = res.boxes[i]
        cls = int(res.class_ids[i])
        mask = None
        if masks is not None:
            mw = masks[i]
            mask = InstanceMask.from_window(mw.window, mw.x0, mw.y0, opts.mask_encoding)
        depth_plane, dx0, dy0 = None, 0, 0
        if depth_units is not None:
            x0, y0, x1, y1 = box_window(box, w, h)
            m = opts.depth_margin_px
            dx0, dy0, dx1, dy1 = max(x0 - m, 0), max(y0 - m, 0), min(x1 + m, w), min(y1 + m, h)
            if dx1 > dx0 and dy1 > dy0:
                depth_plane = ImagePlane.from_array(np.ascontiguousarray(depth_units[dy0:dy1, dx0:dx1]),
                                                    opts.depth_encoding if opts.depth_encoding != "jpeg" else "png")
        detections.append(Detection(
            detection_id=f"{frame.frame_id}-{i}", class_id=cls, class_name=class_names.get(cls, str(cls)),
            score=float(np.clip(res.scores[i], 0.0, 1.0)), box_xyxy=box.astype(np.float32), mask=mask,
            depth=depth_plane, depth_x0=dx0, depth_y0=dy0))
    timings["pack"] = (time.perf_counter() - t) * 1e3
    timings["total"] = (time.perf_counter() - t0) * 1e3
    return DetectionSet(header=Header(seq=seq, frame_id=frame.frame_id,
                                      source=opts.source),
                        camera_id=frame.camera_id, image_width=w, image_height=h, intrinsics=frame.intrinsics,
                        T_base_camera=frame.T_base_camera, detections=detections, model_name=model_name,
                        timings_ms={k: round(v, 3) for k, v in timings.items()}, frame_stamp_ns=frame.header.stamp_ns)
