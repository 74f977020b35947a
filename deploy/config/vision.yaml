# harvest vision: cameras -> detections with instance masks and the depth under each box.
# Every field can be overridden from the environment, e.g. HARVEST_DETECTOR__CONF=0.4.
robot: cell1
log_level: INFO
cameras:
  - id: d415            # the fixed RGB-D camera at the bush (the twin renders it by default)
    driver: sim         # sim | realsense | zed | opencv | files | replay
    width: 1280
    height: 720
    fps: 30
    # T_base_camera: [[...], [...], [...], [0, 0, 0, 1]]   # hand-eye extrinsic of a real camera (m)
  - id: zed2            # the fixed ZED2 above the flower bench (the twin's "flowers" scene)
    driver: sim         # on real hardware: zed
    width: 1280
    height: 720
    fps: 30
  # A sim camera the twin's current scene lacks (zed2 at the bush, d415 over the flowers) is
  # refused by the twin; its loop logs that once and retries every camera_retry_s, so loading
  # the other scene brings it up without a restart.
  - id: palm            # the in-palm endoscope, read only when asked (re-centring)
    driver: sim
    width: 471
    height: 345
    on_demand: true
detector:
  # model: path/to/berr-yolo.onnx   # default: the demo model shipped in services/vision/models/
  conf: 0.25
  iou: 0.45
  max_det: 100
  threads: 2
  providers: auto       # or [TensorrtExecutionProvider, CUDAExecutionProvider, CPUExecutionProvider]
  mask_mode: retina     # Ultralytics' retina_masks=True: masks resampled once to camera pixels, where the
                        # pose stage reads depth; "input" (its predict default) steps edges by frame/input px
# Camera id -> a model of its own (every other detector setting above is shared); each id must be a
# camera above and each file must exist. Default: the in-palm camera runs the shipped palm model
# (services/vision/models/berry-palm-demo.onnx, trained on the twin's close-up palm views at the
# pre-grasp point: the main model fragments that view). An empty mapping runs every camera on `model`.
# camera_models:
#   palm: path/to/palm-model.onnx
segmenter:
  kind: auto            # seg models bring their masks; detect-only models use SAM if given, else classical
  # sam_encoder: models/sam_vit_b_encoder.onnx
  # sam_decoder: models/sam_vit_b_decoder.onnx
mask_encoding: bitpacked
depth_encoding: raw     # png across Wi-Fi
depth_margin_px: 64    # the pose stage looks for the stem just outside the mask
max_rate_hz: 30
frame_publish_hz: 2
frame_publish_encoding: jpeg
