"""Each stage keeps the capture time of the image it works from: the twin stamps a frame when it
sampled the world (as a camera stamps its exposure, not when the render finished), vision's
DetectionSet and pose's TargetSet carry that stamp beside their own. What a step checks against
"after the pull" relies on it (``targets_after``)."""

from __future__ import annotations

import time

import numpy as np

from services.common.fakebus import FakeBus, FakeNetwork
from services.pose.service import PoseService
from services.pose.settings import PoseSettings
from services.twin.scene import scene_from_name
from services.twin.world import TwinWorld
from services.vision.detector import OnnxDetector
from services.vision.pipeline import detect_frame
from services.vision.settings import DEMO_MODEL

#: A pause between sampling the world and finishing its frame (s): longer than the clock's noise.
RENDER_DELAY_S = 0.05


def test_a_frame_is_stamped_when_the_world_was_sampled_and_the_stamp_travels_to_the_targets():
    world = TwinWorld(scene_from_name("grid:0", seed=0))
    before = time.time_ns()
    job = world.prepare_render("d415")
    sampled = time.time_ns()
    time.sleep(RENDER_DELAY_S)  # the render's own time: the world may change meanwhile
    frame = job.frame(1)
    assert before <= frame.header.stamp_ns <= sampled

    ds = detect_frame(frame, OnnxDetector(DEMO_MODEL, threads=1), None, 1, "demo", {0: "blackberry"})
    assert ds.frame_stamp_ns == frame.header.stamp_ns
    assert ds.header.stamp_ns - ds.frame_stamp_ns >= RENDER_DELAY_S * 1e9  # its own stamp: when detected

    pose = PoseService(FakeBus(FakeNetwork(), "test", "pose"), PoseSettings(robot="test", cameras=["d415"]),
                       extrinsics={"d415": np.eye(4)})
    pose.start()
    targets = pose.process(ds)
    assert targets.frame_stamp_ns == frame.header.stamp_ns and targets.header.stamp_ns > targets.frame_stamp_ns
    pose.stop()
