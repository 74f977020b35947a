"""Settings of the vision service (``deploy/config/vision.yaml``)."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from schemas.camera import PlaneEncoding
from schemas.vision import MaskEncoding
from services.common.config import ServiceSettings
from services.vision.camera import CameraSettings
from services.vision.decode import MaskMode

#: The demo detector the project trains on twin renders and ships.
DEMO_MODEL = Path(__file__).resolve().parent / "models" / "berry-seg-demo.onnx"
#: The in-palm camera's detector, trained on the twin's palm views at the pre-grasp point
#: (``python -m tools.train_detector --view palm``): the main model fragments that close-up.
PALM_MODEL = Path(__file__).resolve().parent / "models" / "berry-palm-demo.onnx"
#: The camera id the palm model is the default for.
PALM_CAMERA_ID = "palm"


class DetectorSettings(BaseModel):
    """The detector: an Ultralytics YOLO ONNX export. ``threads`` are onnxruntime intra-op threads
    (0 = let it choose); ``providers`` "auto" uses TensorRT/CUDA where installed, else CPU."""

    model_config = ConfigDict(extra="forbid")

    model: Path = DEMO_MODEL
    conf: float = Field(0.25, gt=0.0, lt=1.0)
    iou: float = Field(0.45, gt=0.0, lt=1.0)
    max_det: int = Field(100, gt=0, le=1000)
    threads: int = Field(2, ge=0, le=64)
    providers: list[str] | Literal["auto"] = "auto"
    classes: list[int] | None = None
    agnostic: bool = False
    #: (height, width) for models with dynamic input and no imgsz metadata.
    imgsz: tuple[int, int] | None = None
    #: How a seg model's masks are made, both exactly as Ultralytics makes them: ``retina``
    #: (``retina_masks=True``: prototypes resampled once to frame pixels, then thresholded) or
    #: ``input`` (its default: thresholded at the network input size, then scaled to the frame, so
    #: edges step by frame/input pixels, 2-4 px for 1280x720 from a 320-640 input). The service uses
    #: ``retina``: the pose stage reads depth under the mask at camera resolution.
    mask_mode: MaskMode = "retina"


class SegmenterSettings(BaseModel):
    """Where masks come from: ``auto`` (a seg model's own masks; for a detect-only model SAM when
    both files are given, else classical), ``sam`` (an ONNX encoder/decoder pair), ``classical``
    (depth + colour inside the box, no weights), ``none``. ``sam`` and ``classical`` replace even a
    seg model's masks."""

    model_config = ConfigDict(extra="forbid")

    kind: Literal["auto", "sam", "classical", "none"] = "auto"
    sam_encoder: Path | None = None
    sam_decoder: Path | None = None
    depth_band_m: float = Field(0.03, gt=0.0, le=1.0)

    @model_validator(mode="after")
    def _sam_files(self) -> "SegmenterSettings":
        if self.kind == "sam" and (self.sam_encoder is None or self.sam_decoder is None):
            raise ValueError("segmenter kind 'sam' needs sam_encoder and sam_decoder")
        return self


def _default_cameras() -> list[CameraSettings]:
    return [CameraSettings(id="d415", driver="sim"),
            CameraSettings(id="palm", driver="sim", width=471, height=345, on_demand=True)]


class VisionSettings(ServiceSettings):
    """Cameras, detector, segmenter and what goes out with each DetectionSet."""

    cameras: list[CameraSettings] = Field(default_factory=_default_cameras, min_length=1)
    detector: DetectorSettings = Field(default_factory=DetectorSettings)
    #: Camera id -> the model file that camera's frames go through instead of ``detector.model``
    #: (every other detector setting is shared). Each id must be a configured camera and each file
    #: must exist. By default the in-palm camera, when configured, uses :data:`PALM_MODEL`.
    camera_models: dict[str, Path] = Field(default_factory=lambda: {PALM_CAMERA_ID: PALM_MODEL})
    segmenter: SegmenterSettings = Field(default_factory=SegmenterSettings)
    mask_encoding: MaskEncoding = "bitpacked"
    #: Encoding of the depth window under each box (raw on one machine; png across Wi-Fi).
    depth_encoding: Literal["raw", "png"] = "raw"
    depth_margin_px: int = Field(4, ge=0, le=256)
    #: Most detection steps per second per streaming camera (0 = as fast as the camera delivers).
    max_rate_hz: float = Field(30.0, ge=0.0, le=1000.0)
    #: Frames per second published on the throttled debug stream (0 = never).
    frame_publish_hz: float = Field(2.0, ge=0.0, le=120.0)
    frame_publish_encoding: PlaneEncoding = "jpeg"
    #: Seconds to wait after a camera error before trying again.
    camera_retry_s: float = Field(1.0, gt=0.0, le=60.0)

    @model_validator(mode="after")
    def _unique_cameras(self) -> "VisionSettings":
        ids = [c.id for c in self.cameras]
        if len(ids) != len(set(ids)):
            raise ValueError(f"camera ids must be unique, got {ids}")
        return self

    @model_validator(mode="after")
    def _camera_models(self) -> "VisionSettings":
        ids = {c.id for c in self.cameras}
        if "camera_models" not in self.model_fields_set:
            # the default names the palm camera: it applies only where one is configured
            self.camera_models = {k: v for k, v in self.camera_models.items() if k in ids}
        unknown = sorted(set(self.camera_models) - ids)
        if unknown:
            raise ValueError(f"camera_models names cameras that are not configured: {unknown} (cameras: {sorted(ids)})")
        missing = [f"{k}: {v}" for k, v in self.camera_models.items() if not Path(v).is_file()]
        if missing:
            raise ValueError(f"camera_models: no such model file: {', '.join(missing)}")
        return self

    def model_for(self, camera_id: str) -> Path:
        """The model file camera ``camera_id``'s frames go through."""
        return self.camera_models.get(camera_id, self.detector.model)
