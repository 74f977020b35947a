"""The detector and the segmenter the vision settings name, built once at start (a bad model
fails here, before the service joins the bus). The ONNX and SAM sessions are imported only when
built, so importing this module loads no inference runtime."""

from __future__ import annotations

from services.vision.pipeline import CameraDetector, Segmenter
from services.vision.settings import VisionSettings


def build_detector(settings: VisionSettings):
    """The ONNX detector of ``settings.detector``."""
    from services.vision.detector import OnnxDetector

    d = settings.detector
    return OnnxDetector(d.model, conf=d.conf, iou=d.iou, max_det=d.max_det, threads=d.threads,
                        providers=d.providers, agnostic=d.agnostic, classes=d.classes, imgsz=d.imgsz,
                        mask_mode=d.mask_mode)


def build_segmenter(settings: VisionSettings, detector) -> Segmenter | None:
    """None when the config says ``none``, or ``auto`` with a seg model (its own masks win). An
    explicit ``sam`` or ``classical`` replaces even a seg head's masks."""
    s = settings.segmenter
    if s.kind == "none" or (detector.info.num_masks and s.kind == "auto"):
        return None
    from services.vision.segment import ClassicalSegmenter, SamSegmenter

    if s.kind == "sam" or (s.kind == "auto" and s.sam_encoder and s.sam_decoder):
        return SamSegmenter(s.sam_encoder, s.sam_decoder, threads=settings.detector.threads,
                            providers=settings.detector.providers)
    return ClassicalSegmenter(depth_band_m=s.depth_band_m)


def build_camera_detectors(settings: VisionSettings) -> dict[str, CameraDetector]:
    """The detectors of the cameras with a model of their own (``settings.camera_models``), each
    file loaded once, with the shared detector settings."""
    by_file: dict = {}
    out = {}
    for cid, path in settings.camera_models.items():
        if path not in by_file:
            s = settings.model_copy(update={"detector": settings.detector.model_copy(update={"model": path})})
            det = build_detector(s)
            by_file[path] = CameraDetector(det, build_segmenter(s, det), det.info.name, det.info.names)
        out[cid] = by_file[path]
    return out
