"""The twin service on the fake bus: camera frames, ground truth, a whole harvest cycle from the
arm simulator's true joints and the board twin's true pressure, scene and board control."""

from __future__ import annotations

import numpy as np
import pytest

from schemas import CameraFrame, FrameRequest, Header
from schemas.twin import BoardControl, SceneControl, SceneReply, TruthRequest, TwinTruth
from services.common.bus import RemoteError
from services.gripper import protocol as GP
from services.gripper.board_twin import BoardParams, BoardTwin
from services.motion import load_robot
from services.motion.sim_arm import SimArmConfig, SimulatedArm
from services.twin.scene import scene_from_name
from services.twin.scene_control import place_punnet_below
from services.twin.service import TwinService
from services.twin.settings import TwinSettings
from services.twin.world import TwinWorld

ROBOT = load_robot("deploy/robots/mycobot_pro_320.yaml")


class Clock:
    """A hand-driven clock (seconds) shared by the arm simulator and the physics."""

    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


@pytest.fixture
def rig(fake_bus):
    clock = Clock()
    scene = scene_from_name("grid:3", seed=2)  # 440 mm, hanging straight down
    discard = ROBOT.fk(ROBOT.discard_q)
    scene = place_punnet_below(scene, discard, 0.12)
    arm = SimulatedArm(ROBOT, SimArmConfig(deviation_probability=0.0), clock=clock, powered=True)
    board = BoardTwin(BoardParams(reset_delay_s=0.1), seed=0)
    board.reset(clock.t)
    clock.t += 1.5
    board.advance(clock.t)  # booted and deflated
    svc = TwinService(fake_bus("twin"), TwinSettings(), TwinWorld(scene), fk=ROBOT.fk, arm=arm, board=board,
                      home_q=ROBOT.home, discard_tool=discard, clock=clock).start()
    client = fake_bus("tests")
    return svc, client, arm, board, clock


def truth(client) -> TwinTruth:
    return client.query(client.keys.twin("truth"), TruthRequest(), TwinTruth)


def test_fixed_camera_frame_carries_its_extrinsic_and_rgbd(rig):
    svc, client, *_ = rig
    frame = client.query(client.keys.twin_camera("d415"), FrameRequest(camera_id="d415"), CameraFrame)
    cam = svc.world.scene.camera("d415")
    assert np.allclose(frame.T_base_camera, cam.T_base_camera())
    assert frame.rgb.to_array().shape == (720, 1280, 3)
    assert frame.depth.to_array().dtype == np.uint16 and frame.intrinsics.depth_scale == 0.001
    assert frame.frame_id == "d415-1" and frame.header.source == "twin"
    jpeg = client.query(client.keys.twin_camera("d415"), FrameRequest(camera_id="d415", encoding="jpeg"), CameraFrame)
    assert jpeg.rgb.encoding == "jpeg" and jpeg.depth.encoding == "png" and jpeg.frame_id == "d415-2"
    depth = jpeg.depth.to_array()
    assert depth.dtype == np.uint16 and depth.shape == (720, 1280) and depth.max() > 0


def test_palm_camera_renders_from_the_arms_true_pose(rig):
    svc, client, arm, *_ = rig
    q = np.radians([10, -20, 30, 10, -15, 5])
    arm.set_joints(q)
    frame = client.query(client.keys.twin_camera("palm"), FrameRequest(camera_id="palm"), CameraFrame)
    expected = ROBOT.fk(q) @ svc.world.scene.camera("palm").tool_camera()
    assert np.allclose(frame.T_base_camera, expected)
    assert frame.rgb.to_array().shape == (345, 471, 3) and frame.depth is None


def test_unknown_camera_is_refused(rig):
    _, client, *_ = rig
    with pytest.raises(RemoteError, match="no camera"):
        client.query(client.keys.twin_camera("zed9"), FrameRequest(camera_id="zed9"), CameraFrame)


def inflate(board: BoardTwin, clock: Clock, seconds: float) -> None:
    """Send the board an INFLATE frame, byte for byte, and let ``seconds`` pass."""
    board.receive(GP.encode_frame(GP.MsgType.INFLATE, 7, GP.pack_inflate(16.0, 2.5)), clock.t)
    clock.t += seconds
    board.advance(clock.t)


def tool_moved(q: np.ndarray, dp: np.ndarray) -> np.ndarray:
    """Joints that move the tool by ``dp`` (m, base frame): a few Gauss-Newton steps on the
    position part of the space Jacobian (deterministic, independent of the IK seed database)."""
    target = ROBOT.fk(q)[:3, 3] + dp
    for _ in range(6):
        T = ROBOT.fk(q)
        J = ROBOT.space_jacobian(q)
        Jp = J[3:] - np.cross(T[:3, 3], J[:3].T).T  # tool-point velocity from a space twist
        q = q + np.linalg.pinv(Jp) @ (target - T[:3, 3])
    return q


def hang_berry_at_the_tube(svc):
    """Hang the berry exactly where the tube is at a chosen arm pose, so a cycle does not depend
    on the IK's seeds: tool origin at its centre, tool z = -growth axis. Returns the grasp and the
    pull joints (rad)."""
    q_grasp = np.radians([5.0, -25.0, -70.0, 5.0, 60.0, 0.0])
    T = ROBOT.fk(q_grasp)
    berry = svc.world.scene.berries[0].model_copy(update={"centre": tuple(T[:3, 3]), "axis": tuple(-T[:3, 2])})
    svc.world.reset(svc.world.scene.model_copy(update={"berries": [berry]}))
    q_pull = tool_moved(q_grasp, 0.012 * berry.growth_axis)
    assert np.linalg.norm(ROBOT.fk(q_pull)[:3, 3] - (T[:3, 3] + 0.012 * berry.growth_axis)) < 1e-4
    return q_grasp, q_pull


def test_a_frame_shows_the_world_as_it_is_when_taken_not_as_the_last_physics_step_left_it(rig):
    """The physics loop is not running here (on a loaded machine it may be late): the frame
    request itself steps the world, so a berry pulled off its stem a moment ago is not drawn on it."""
    svc, client, arm, board, clock = rig
    q_grasp, q_pull = hang_berry_at_the_tube(svc)
    svc.step()
    arm.set_joints(q_grasp)
    svc.step()
    inflate(board, clock, 2.4)
    svc.step()
    assert truth(client).berries[0].state == "grabbed"
    arm.set_joints(q_pull)
    clock.t += 0.1
    steps = svc.steps
    client.query(client.keys.twin_camera("d415"), FrameRequest(camera_id="d415"), CameraFrame)
    assert svc.steps == steps + 1
    assert truth(client).berries[0].state == "detached"


def test_a_harvest_cycle_graded_by_the_twin(rig):
    svc, client, arm, board, clock = rig
    grasp_q, q_pull = hang_berry_at_the_tube(svc)

    svc.step()
    assert truth(client).berries[0].state == "on_bush"
    arm.set_joints(grasp_q)
    svc.step()
    t = truth(client)
    assert t.berries[0].state == "ingested" and t.berries[0].ingestion == "complete"
    assert np.allclose(t.q_true, grasp_q) and np.allclose(t.T_base_tool, ROBOT.fk(grasp_q))

    inflate(board, clock, 2.4)
    svc.step()
    t = truth(client)
    assert t.pressure_kpa > 15.0 and t.berries[0].state == "grabbed"

    arm.set_joints(q_pull)
    clock.t += 0.1
    svc.step()
    assert truth(client).berries[0].state == "detached"

    arm.set_joints(ROBOT.discard_q)
    svc.step()
    board.receive(GP.encode_frame(GP.MsgType.RELEASE, 8), clock.t)
    clock.t += 1.5
    board.advance(clock.t)
    svc.step()
    t = truth(client)
    b = t.berries[0]
    assert b.state == "disposed", b.history
    assert [h.state for h in b.history] == ["ingested", "grabbed", "detached", "disposed"]
    assert svc.world.scene.punnet.contains_xy(b.centre)


def test_scene_control_resets_and_loads(rig):
    svc, client, arm, *_ = rig
    key = client.keys.twin("scene")
    r = client.query(key, SceneControl(header=Header(), action="load", scene="grid:9", seed=4), SceneReply)
    assert r.ok and r.scene_name == "grid-220-3pi4" and r.scene_seed == 4 and r.trial == 1
    assert r.target_ids == ["b0"]
    arm.set_joints(np.radians([20, 10, 0, 0, 0, 0]))
    r = client.query(key, SceneControl(header=Header(), action="reset", home_arm=True), SceneReply)
    assert r.ok and r.trial == 2 and r.scene_name == "grid-220-3pi4"
    assert np.allclose(arm.true_joints(), ROBOT.home)
    bad = client.query(key, SceneControl(header=Header(), action="load", scene="orchard"), SceneReply)
    assert not bad.ok and "unknown scene" in bad.reason and bad.trial == 2
    yaml_text = scene_from_name("two-berries").to_yaml()
    r = client.query(key, SceneControl(header=Header(), action="load", scene_yaml=yaml_text), SceneReply)
    assert r.ok and r.target_ids == ["b0", "b1"]
    t = client.query(client.keys.twin("truth"), TruthRequest(include_scene=True), TwinTruth)
    assert t.scene_name == "two-berries" and "berries" in t.scene_yaml
    # A newly loaded scene's punnet goes under the discard pose.
    assert svc.world.scene.punnet.contains_xy(ROBOT.fk(ROBOT.discard_q)[:3, 3])


def test_board_faults_are_injected_through_the_twin(rig):
    svc, client, _, board, _ = rig
    key = client.keys.twin("board")
    assert client.query(key, BoardControl(header=Header(), action="inject", fault="pump"), SceneReply).ok
    assert truth(client).board_faults == ["pump"]
    bad = client.query(key, BoardControl(header=Header(), action="inject", fault="gremlins"), SceneReply)
    assert not bad.ok and "unknown fault" in bad.reason
    assert client.query(key, BoardControl(header=Header(), action="clear"), SceneReply).ok
    assert truth(client).board_faults == []
    no_pty = client.query(key, BoardControl(header=Header(), action="unplug"), SceneReply)
    assert not no_pty.ok


def test_a_run_is_reproducible_from_its_seed(fake_bus):
    def frames(bus_name):
        world = TwinWorld(scene_from_name("bush", seed=9))
        return [world.camera_frame("d415", i) for i in (1, 2)]

    a, b = frames("a"), frames("b")
    for fa, fb in zip(a, b):
        assert np.array_equal(fa.rgb.to_array(), fb.rgb.to_array())
        assert np.array_equal(fa.depth.to_array(), fb.depth.to_array())
    assert not np.array_equal(a[0].rgb.to_array(), a[1].rgb.to_array())  # frames differ in noise


def test_bad_scene_yaml_is_refused_and_the_scene_kept(rig):
    svc, client, *_ = rig
    key = client.keys.twin("scene")
    before = svc.world.scene.name
    for text in ("- just\n- a list\n", "berries: [{id: b0}]\n", "kind: orchard\n", "{{{"):
        r = client.query(key, SceneControl(header=Header(), action="load", scene_yaml=text), SceneReply)
        assert not r.ok and "not a valid scene" in r.reason
    assert svc.world.scene.name == before and svc.world.trial == 0
    # A YAML scene without cameras gets the default D415 and palm camera.
    r = client.query(key, SceneControl(header=Header(), action="load",
                                       scene_yaml="name: one\nberries: [{id: b7, centre: [0.12, 0, 0.2]}]\n"),
                     SceneReply)
    assert r.ok and [c.id for c in svc.world.scene.cameras] == ["d415", "palm"]
