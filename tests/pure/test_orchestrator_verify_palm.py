"""Why the palm-view checks after the ingestion and the inflation are not performed
(services.orchestrator.verify.NEEDS_PALM_CAMERA): the twin renders the berry inside the tube, close
to the lens and filling the middle of the palm view, and the shipped palm detector, trained at the
pre-grasp point, finds no berry there while it finds it at the pre-grasp point. Should a palm
model learn the in-tube view, this test fails: the checks can then be made (see verify.py)."""

from __future__ import annotations

import numpy as np
import pytest

from services.orchestrator import verify

#: The grid cells rendered (height mm, alpha rad) and the scene seeds: the thesis grid's heights
#: and tilts.
CELLS = [(h, a) for h in (320, 440, 560) for a in (0.0, np.pi / 4, np.pi / 2)]
SEEDS = (1, 2)
#: The vision service's operating point (tests/pure/test_vision_palm.py, bench/detector.py).
CONF = 0.25


@pytest.fixture(scope="module")
def views():
    """(in-tube, pre-grasp) palm views of the aimed-at berry for every cell and seed: each the
    berry's true box width (px) and the best palm-model score for the berry class (0: none)."""
    from services.twin.scene import frame_from_z, grid_scene
    from services.twin.world import TwinWorld
    from services.vision.detector import OnnxDetector
    from services.vision.pipeline import detect_frame
    from services.vision.settings import PALM_MODEL

    det = OnnxDetector(PALM_MODEL, threads=1)
    out = []
    for (height, alpha) in CELLS:
        for seed in SEEDS:
            scene = grid_scene(height, alpha, seed=seed)
            berry = scene.berries[0]
            world = TwinWorld(scene)
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = frame_from_z(-berry.growth_axis), berry.centre
            pair = []
            for back_m in (0.0, 2 * berry.semi_major_m):  # the tube on the berry; the pre-grasp point
                Tt = T.copy()
                Tt[:3, 3] -= back_m * T[:3, 2]
                box = world.render("palm", T_base_tool=Tt, noise=False).instance(berry.id).box_xyxy
                frame = world.camera_frame("palm", 1, T_base_tool=Tt)
                found = detect_frame(frame, det, None, 1, PALM_MODEL.name, det.info.names)
                score = max((d.score for d in found.detections if d.class_name == "blackberry"), default=0.0)
                pair.append((box[2] - box[0], score))
            out.append(pair)
    return out


def test_the_berry_inside_the_tube_looks_more_than_twice_as_wide_as_at_the_pre_grasp_point(views):
    for (in_tube_px, _), (pre_px, _) in views:
        assert in_tube_px >= 2.0 * pre_px  # 222 px against 90 px: out of the palm model's training views


def test_the_palm_detector_sees_the_berry_before_the_tube_but_not_inside_it(views):
    in_tube = [s for (_, s), _ in views]
    pre = [s for _, (_, s) in views]
    assert all(s >= CONF for s in pre), pre
    assert not any(s >= CONF for s in in_tube), in_tube  # so the check stays undone, and says so
    assert any("in-tube views" in why for why in verify.NEEDS_PALM_CAMERA)
