"""`harvest dataset`: YOLO-seg labels that match the masks, true poses, reproducible files."""

from __future__ import annotations

import hashlib
import json

import numpy as np

from services.cli import main
from services.twin.dataset import training_samples


def digest(root):
    return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def test_dataset_command_writes_labels_poses_and_is_reproducible(tmp_path):
    import cv2

    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    # Two frames (one train, one val) per dataset: each is a full 1280x720 render of the bush.
    assert main(["dataset", str(a), "--scene", "bush", "--n", "2", "--seed", "7", "--val-fraction", "0.5"]) == 0
    assert main(["dataset", str(b), "--scene", "bush", "--n", "2", "--seed", "7", "--val-fraction", "0.5"]) == 0
    assert main(["dataset", str(c), "--scene", "bush", "--n", "2", "--seed", "8", "--val-fraction", "0.5"]) == 0
    assert digest(a) == digest(b)
    assert digest(a).keys() == digest(c).keys() and digest(a) != digest(c)
    meta = json.loads((a / "poses.json").read_text())
    assert meta["summary"]["train"] == 1 and meta["summary"]["val"] == 1
    assert "names:\n  0: blackberry" in (a / "data.yaml").read_text()
    for rec in meta["frames"]:
        rgb = cv2.imread(str(a / rec["image"]))
        depth = cv2.imread(str(a / rec["depth"]), cv2.IMREAD_UNCHANGED)
        inst_map = cv2.imread(str(a / rec["mask"]), cv2.IMREAD_UNCHANGED)
        assert rgb.shape == (720, 1280, 3) and depth.dtype == np.uint16 and inst_map.dtype == np.uint16
        lines = (a / rec["label"]).read_text().splitlines()
        labelled = [i for i in rec["instances"] if i["labelled"]]
        assert len(lines) == len(labelled) > 0
        for line, inst in zip(lines, labelled):
            vals = line.split()
            assert int(vals[0]) == inst["class_id"] == 0
            poly = np.array(vals[1:], float).reshape(-1, 2)
            assert len(poly) >= 3 and np.all((poly >= 0) & (poly <= 1))
            # The polygon lies on the instance's mask and within its box.
            px = poly * [1280, 720]
            x0, y0, x1, y1 = inst["box_xyxy"]
            assert px[:, 0].min() >= x0 - 1 and px[:, 0].max() <= x1 and px[:, 1].min() >= y0 - 1 and px[:, 1].max() <= y1
            filled = np.zeros((720, 1280), np.uint8)
            cv2.fillPoly(filled, [np.round(px).astype(np.int32)], 1)
            on_mask = inst_map == inst["mask_value"]
            # The label outlines the mask's largest connected part (a leaf may split a berry).
            n, parts = cv2.connectedComponents(on_mask.astype(np.uint8))
            largest = parts == 1 + int(np.argmax(np.bincount(parts.ravel())[1:]))
            assert (filled.astype(bool) & largest).sum() > 0.8 * largest.sum()
            # Poses: the camera-frame tip is the base-frame tip seen through T_base_camera.
            T_bc = np.array(rec["T_base_camera"])
            tip_cam = np.linalg.inv(T_bc) @ np.r_[inst["tip_base_m"], 1.0]
            assert np.allclose(tip_cam[:3], inst["tip_camera_m"])
            T_ct = np.array(inst["T_camera_target"])
            assert np.allclose(T_bc @ T_ct, np.array(inst["T_base_target"]))


def test_training_samples_masks_boxes_and_classes_agree():
    for s in training_samples("flowers", n=2, seed=3):
        assert s.masks.shape[0] == len(s.boxes) == len(s.class_ids) > 0
        for m, box in zip(s.masks, s.boxes):
            ys, xs = np.nonzero(m)
            assert tuple(box) == (xs.min(), ys.min(), xs.max() + 1, ys.max() + 1)
        assert set(s.class_ids.tolist()) <= {1, 2, 3}
