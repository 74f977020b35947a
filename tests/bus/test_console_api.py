"""The operator console's page and endpoints on the in-memory bus: the static page ships and is
self-contained, the state reflects the cell, the picture carries the detections drawn in, the
step log and the report follow a run, and the API keeps the trigger's token."""

from __future__ import annotations

import json
import math
import threading
import re
import time

import cv2
import numpy as np
import pytest
from fastapi.testclient import TestClient

from schemas import (CameraFrame, CameraIntrinsics, Detection, DetectionSet, FrameRequest, GripperState, Header,
                     ImagePlane, InstanceMask, JointState)
from schemas.control import ErrorReply
from services.common.fakebus import FakeBus
from services.orchestrator.console.feed import STILL_RAD_S, arm_summary
from services.orchestrator.console.overlay import PALETTE_RGB, draw_overlays
from services.orchestrator.console.router import STATIC_DIR
from services.orchestrator.http import create_app
from services.integration.scripted import Script, ScriptedPeers, make_target
from services.orchestrator.service import Orchestrator
from services.orchestrator.settings import HttpSettings, OrchestratorSettings
from tests.support.console_bus import FakeCamera

W, H = 320, 240
BOX = (100.0, 60.0, 180.0, 160.0)  # x0, y0, x1, y1 in pixels
TOKEN = "a-long-enough-bearer-token"


def grey_frame(seq: int, camera: str = "d415") -> CameraFrame:
    rgb = np.full((H, W, 3), 90, np.uint8)
    return CameraFrame(header=Header(seq=seq, frame_id=f"{camera}-{seq}", source="test"), camera_id=camera,
                       intrinsics=CameraIntrinsics(width=W, height=H, fx=300, fy=300, cx=W / 2, cy=H / 2),
                       rgb=ImagePlane.from_array(rgb, "jpeg", 95))


def detections_of(frame: CameraFrame) -> DetectionSet:
    x0, y0, x1, y1 = (int(v) for v in BOX)
    full = np.zeros((H, W), bool)
    full[y0 + 10:y1 - 10, x0 + 10:x1 - 10] = True
    det = Detection(detection_id=f"{frame.frame_id}-0", class_id=0, class_name="ripe", score=0.91,
                    box_xyxy=np.array(BOX, np.float32), mask=InstanceMask.from_full(full))
    return DetectionSet(header=Header(seq=frame.header.seq, frame_id=frame.frame_id), camera_id=frame.camera_id,
                        image_width=W, image_height=H, intrinsics=frame.intrinsics, detections=[det])


@pytest.fixture
def cell(tmp_path):
    from services.common.fakebus import FakeNetwork

    net = FakeNetwork()
    script = Script(targets=[make_target(f"b{i}", [0.2, 0.03 * i, 0.3]) for i in range(2)])
    peers = ScriptedPeers(net, script)
    settings = OrchestratorSettings(robot="test", data_dir=tmp_path)
    orch = Orchestrator(FakeBus(net, "test", "orchestrator"), settings).start()
    yield net, script, peers, orch
    orch.close()


def wait_for(predicate, timeout=10.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.02)
    raise AssertionError("condition not met in time")


def test_the_page_is_served_self_contained_with_a_strict_policy(cell):
    client = TestClient(create_app(cell[3], HttpSettings()))
    for path in ("/", "/console"):
        r = client.get(path, follow_redirects=False)
        assert r.status_code == 307 and client.get(path).url.path == "/console/"
    page = client.get("/")  # follows / -> /console/
    assert page.status_code == 200 and page.url.path == "/console/"
    assert "default-src 'none'" in page.headers["content-security-policy"]
    html = page.text
    assert 'id="estop"' in html and 'id="start-form"' in html and 'lang="en"' in html
    for asset in ("console.js", "console.css"):
        r = client.get(f"/console/{asset}")
        assert r.status_code == 200 and r.headers["x-content-type-options"] == "nosniff"
    # Nothing is fetched from elsewhere: no absolute URL in any shipped file.
    for f in (f for f in STATIC_DIR.rglob("*") if f.is_file() and f.parent.name != "vendor"):
        text = re.sub(r'xmlns="[^"]*"', "", f.read_text())  # an SVG namespace names, it does not fetch
        assert not re.search(r"(https?:)?//[a-z0-9.-]+\.[a-z]{2,}", text), f.name


def test_state_shows_services_estop_arm_and_gripper(cell):
    net, script, peers, orch = cell
    client = TestClient(create_app(orch, HttpSettings()))
    s = client.get("/console/api/state").json()
    assert s["health"]["missing"] == [] and set(s["health"]["required"]) <= set(s["health"]["alive"])
    assert "blackberry" in s["crops"] and s["cameras"] == ["d415"] and s["arm"] is None
    motion = FakeBus(net, "test", "motion")
    joints = motion.publisher(motion.keys.joint_states(), JointState)
    for i in range(4):
        joints.put(JointState(header=joints.header(), names=[f"j{k}" for k in range(6)],
                              positions=np.full(6, 0.1 * i), moving=True))
        time.sleep(0.05)
    board = motion.publisher(motion.keys.gripper_state(), GripperState)
    board.put(GripperState(header=board.header(), connected=True, pressure_kpa=12.5, pumps_on=[True, False]))
    s = client.get("/console/api/state").json()
    assert s["arm"]["moving"] and not s["arm"]["still"] and s["arm"]["speed_deg_s"] > 50
    assert s["arm"]["positions_deg"][0] == pytest.approx(math.degrees(0.3), abs=0.01)
    assert s["gripper"]["pressure_kpa"] == 12.5 and s["gripper"]["pumps_on"] == [True, False]
    assert client.post("/estop", json={"reason": "test"}).status_code == 200
    assert client.get("/console/api/state").json()["health"]["estop"] == {"engaged": True, "reason": "test"}


def test_arm_summary_tells_a_still_arm_from_a_moving_one():
    def js(q, moving=False):
        return JointState(header=Header(), positions=np.array(q, float), moving=moving)

    still = arm_summary([(0.0, js([0.1, 0.2])), (0.5, js([0.1, 0.2])), (1.0, js([0.1, 0.2 + 1e-4]))], 1.1)
    assert still["still"] and still["speed_deg_s"] < math.degrees(STILL_RAD_S)
    moving = arm_summary([(0.0, js([0.1, 0.2])), (0.5, js([0.15, 0.2]))], 0.5)
    assert not moving["still"] and moving["speed_deg_s"] == pytest.approx(math.degrees(0.1), rel=1e-3)
    assert arm_summary([], 0.0) is None


def test_the_picture_is_the_latest_frame_with_its_detections_drawn_in(cell):
    net, script, peers, orch = cell
    client = TestClient(create_app(orch, HttpSettings()))
    vision = FakeBus(net, "test", "vision")
    frames = {"latest": None}
    vision.serve(vision.keys.frame_latest("d415"), FrameRequest,
                 lambda req: frames["latest"] or ErrorReply(code="busy", message="no frame from camera d415 yet"))
    r = client.get("/console/api/frame.jpg")
    assert r.status_code == 503 and "no frame" in r.json()["detail"]
    client.get("/console/api/state")  # the feed subscribes on first use
    pub = vision.publisher(vision.keys.detections("d415"), DetectionSet)
    frame = grey_frame(7)
    pub.put(detections_of(frame))
    frames["latest"] = frame
    r = client.get("/console/api/frame.jpg")
    assert r.status_code == 200 and r.headers["content-type"] == "image/jpeg"
    assert r.headers["x-frame-id"] == "d415-7" and r.headers["x-detections"] == "1"
    assert r.headers["x-detections-frame-id"] == "d415-7"
    img = cv2.cvtColor(cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    assert img.shape == (H, W, 3)
    colour = np.array(PALETTE_RGB[0], float)
    tinted = img[110, 140].astype(float)  # inside the mask: grey blended toward the class colour
    assert np.linalg.norm(tinted - colour) < np.linalg.norm(np.array([90.0, 90, 90]) - colour) - 40
    assert np.linalg.norm(img[int(BOX[1]) + 40, int(BOX[0])].astype(float) - colour) < 60  # the box outline
    assert np.abs(img[230, 300].astype(float) - 90).max() < 12  # far from the detection: untouched
    assert client.get("/console/api/frame.jpg?camera=palm").status_code == 404


def test_overlay_refuses_a_non_rgb_image():
    with pytest.raises(ValueError, match="HxWx3 uint8"):
        draw_overlays(np.zeros((4, 4), np.uint8), None)


def test_steps_and_report_follow_a_run(cell):
    net, script, peers, orch = cell
    client = TestClient(create_app(orch, HttpSettings()))
    assert client.get("/console/api/report").json() == {"run_id": None, "rows": []}
    run_id = client.post("/runs", json={"crop": "blackberry", "max_targets": 2}).json()["run_id"]
    wait_for(lambda: client.get(f"/runs/{run_id}").json()["state"] == "finished")
    steps = client.get(f"/console/api/runs/{run_id}/steps").json()
    names = [(s["target_id"], s["step"], s["outcome"]) for s in steps]
    assert ("b0", "inflation", "complete") in names and ("b1", "release", "complete") in names
    later = client.get(f"/console/api/runs/{run_id}/steps?after={steps[3]['id']}").json()
    assert [s["id"] for s in later] == [s["id"] for s in steps[4:]]
    rep = client.get("/console/api/report").json()
    assert rep["run_id"] == run_id and rep["trials"] == 2 and rep["overall"]["pct"] == 100.0
    grab = next(r for r in rep["rows"] if r["subtask"] == "grab")
    assert grab["complete"] == 2 and grab["relative_pct"] == 100.0 and grab["thesis_pct"] == 76.6
    chart = client.get(f"/console/api/report/{run_id}/chart.png")
    assert chart.status_code == 200 and chart.content[:8] == b"\x89PNG\r\n\x1a\n"
    assert client.get("/console/api/report/nosuchrun/chart.png").status_code == 404
    assert client.get("/console/api/runs/nosuchrun/steps").status_code == 404


def test_the_api_wants_the_token_the_page_does_not(cell):
    client = TestClient(create_app(cell[3], HttpSettings(token=TOKEN)))
    assert client.get("/console/").status_code == 200  # static, no data
    assert client.get("/console/api/state").status_code == 401
    assert client.get("/console/api/frame.jpg").status_code == 401
    ok = client.get("/console/api/state", headers={"Authorization": f"Bearer {TOKEN}"})
    assert ok.status_code == 200 and ok.json()["health"]["required"]


# -- the operator's console: status, history, log, home, push channel ------------------------------
def publish_detections(net, frame: CameraFrame, class_name: str = "ripe") -> None:
    vision = FakeBus(net, "test", "vision-pub")
    ds = detections_of(frame)
    ds.detections[0].class_name = class_name
    vision.publisher(vision.keys.detections("d415"), DetectionSet).put(ds)


def test_state_carries_one_status_model_and_warns_of_a_crop_the_scene_does_not_show(cell):
    net, script, peers, orch = cell
    client = TestClient(create_app(orch, HttpSettings()))
    s = client.get("/console/api/state").json()
    assert s["status"]["phase"] == "ready" and s["status"]["can_start"] and not s["status"]["can_cancel"]
    assert s["crop_checks"]["marigold"] == "" and s["pressure"]["t_s"] == []  # nothing seen yet: no warning
    publish_detections(net, grey_frame(3), "blackberry")
    s = client.get("/console/api/state").json()
    assert s["crop_checks"]["blackberry"] == ""
    assert "blackberry x1" in s["crop_checks"]["marigold"] and "does not match" in s["crop_checks"]["marigold"]
    client.post("/estop", json={"reason": "test"})
    st = client.get("/console/api/state").json()["status"]
    assert st["phase"] == "estopped" and not st["can_start"] and st["can_clear"] and not st["can_home"]
    assert "orchestrator" in st["latched_by"] and "E-STOP ENGAGED" in st["headline"]
    client.delete("/estop")
    board = FakeBus(net, "test", "gripper-pub")
    pub = board.publisher(board.keys.gripper_state(), GripperState)
    for kpa in (1.0, 5.0, 9.0):
        pub.put(GripperState(header=pub.header(), connected=True, pressure_kpa=kpa))
    p = client.get("/console/api/state").json()["pressure"]
    assert p["kpa"] == [1.0, 5.0, 9.0] and all(-p["window_s"] <= t <= 0 for t in p["t_s"])


#: The longest a held execution waits for its release (s): a bound on a test that forgot to let go.
HOLD_LIMIT_S = 10.0


def hold_executions(script: Script, kind: str) -> threading.Event:
    """Hold every execution of plans of ``kind`` until the returned event is set: the run stays in
    that step for as long as the test needs, without a guessed wall-clock window."""
    release = threading.Event()
    script.hooks[f"execute:{kind}"] = lambda: release.wait(HOLD_LIMIT_S)
    return release


def test_history_flags_stopped_runs_and_leaves_them_out_of_the_statistics_unless_asked(cell):
    net, script, peers, orch = cell
    berries = list(script.targets)
    client = TestClient(create_app(orch, HttpSettings()))
    done = client.post("/runs", json={"crop": "blackberry", "max_targets": 2}).json()["run_id"]
    wait_for(lambda: client.get(f"/runs/{done}").json()["state"] == "finished")
    # The second run finds the same berries and is held in its first approach until the e-stop.
    script.targets = berries
    in_approach = hold_executions(script, "approach")
    try:
        stopped = client.post("/runs", json={"crop": "blackberry", "max_targets": 2}).json()["run_id"]
        wait_for(lambda: client.get(f"/runs/{stopped}").json()["current_step"] == "approach")
        client.post("/estop", json={"reason": "operator"})
        wait_for(lambda: client.get(f"/runs/{stopped}").json()["state"] == "aborted")
    finally:
        in_approach.set()
    # The status names the step the e-stop cut off.
    st = client.get("/console/api/state").json()["status"]
    assert st["interrupted"]["run_id"] == stopped and st["interrupted"]["step"] == "approach"
    client.delete("/estop")
    h = client.get("/console/api/history").json()
    flags = {r["run_id"]: (r["state"], r["stopped"]) for r in h["runs"]}
    assert flags[done] == ("finished", False) and flags[stopped] == ("aborted", True)
    alone = client.get(f"/console/api/report?run_id={done}").json()
    assert h["stats"] == [{"crop": "blackberry", "runs": 1, "trials": alone["trials"],
                           "overall_pct": alone["overall"]["pct"], "overall_ci": alone["overall"]["ci"]}]
    assert h["stopped_left_out"] == 1
    both = client.get("/console/api/history?include_stopped=true").json()["stats"][0]
    assert both["runs"] == 2 and both["trials"] == alone["trials"] + 1
    assert client.get(f"/console/api/report?run_id={stopped}").json()["stopped"] is True
    assert client.get(f"/console/api/report?run_id={done}").json()["stopped"] is False
    # The aborted run's warning reached the log pane.
    log = client.get("/console/api/log").json()
    assert any(w["source"] == "orchestrator" and stopped in w["text"] and "e-stop" in w["text"] for w in log), log
    assert client.get(f"/console/api/log?after={log[-1]['id']}").json() == []


def test_home_is_guarded_and_plans_and_executes_a_validated_home_motion(cell):
    net, script, peers, orch = cell
    client = TestClient(create_app(orch, HttpSettings()))
    client.post("/estop", json={"reason": "test"})
    r = client.post("/console/api/home")
    assert r.status_code == 409 and "e-stop" in r.json()["detail"]
    client.delete("/estop")
    r = client.post("/console/api/home")
    assert r.status_code == 200 and r.json()["ok"], r.json()
    assert [k for _, k, _ in peers.executed_ok] == ["home"]
    in_approach = hold_executions(script, "approach")
    try:
        run_id = client.post("/runs", json={"crop": "blackberry", "max_targets": 1}).json()["run_id"]
        wait_for(lambda: client.get(f"/runs/{run_id}").json()["current_step"] == "approach")
        r = client.post("/console/api/home")
        assert r.status_code == 409 and run_id in r.json()["detail"]
        assert client.get("/console/api/state").json()["status"]["can_home"] is False
    finally:
        in_approach.set()
    wait_for(lambda: client.get(f"/runs/{run_id}").json()["state"] == "finished")
    script.plan_refusals = {"home": "unreachable: test"}
    r = client.post("/console/api/home")
    assert r.status_code == 200 and not r.json()["ok"] and "unreachable" in r.json()["reason"]
    assert any("home" in w["text"] for w in client.get("/console/api/log").json())


@pytest.fixture(scope="module")
def robot():
    from pathlib import Path

    from services.motion.robot import load_robot

    return load_robot(Path(__file__).resolve().parents[2] / "deploy" / "robots" / "mycobot_pro_320.yaml")


def motion_state(robot, q, goal=None, **kw) -> JointState:
    """A joint state as the motion service publishes it, with its geometry."""
    from services.motion.arm_view import state_geometry

    fields, problems = state_geometry(robot, q, goal)
    assert not problems
    return JointState(header=Header(source="motion"), names=robot.joint_names, positions=np.asarray(q, float),
                      **fields, **kw)


def test_the_arm_for_the_3d_view_is_what_motion_last_published(cell, robot):
    net, script, peers, orch = cell
    client = TestClient(create_app(orch, HttpSettings()))
    r = client.get("/console/api/robot")
    assert r.status_code == 503 and "no joint state" in r.json()["detail"]
    motion = FakeBus(net, "test", "motion-pub")
    joints = motion.publisher(motion.keys.joint_states(), JointState)
    joints.put(motion_state(robot, robot.home))
    d = wait_for(lambda: client.get("/console/api/robot").json() if client.get("/console/api/robot").status_code == 200
                 else None)
    assert d["joint_names"] == robot.joint_names and d["links"] == len(robot.link_names)
    assert d["link_radii_m"] == pytest.approx(list(robot.link_radii), abs=1e-4)
    view = client.get("/console/api/state").json()["view"]
    assert np.allclose(view["geometry"]["tool_T"], robot.fk(robot.home), atol=1e-4)
    assert np.allclose(view["geometry"]["segments_m"], robot.joint_positions(robot.home), atol=1e-4)
    assert view["target_rad"] is None and view["target_geometry"] is None


def test_the_push_channel_wants_a_ticket_and_pushes_arm_state_and_frames(cell, robot):
    from starlette.websockets import WebSocketDisconnect

    net, script, peers, orch = cell
    client = TestClient(create_app(orch, HttpSettings(token=TOKEN)))
    with pytest.raises(WebSocketDisconnect) as refused:
        with client.websocket_connect("/console/api/live?ticket=nope") as ws:
            ws.receive_text()
    assert refused.value.code == 1008
    assert client.post("/console/api/live-ticket").status_code == 401  # the ticket is behind the token
    ticket = client.post("/console/api/live-ticket", headers={"Authorization": f"Bearer {TOKEN}"}).json()["ticket"]
    vision = FakeBus(net, "test", "vision")
    frames = {"latest": None}
    vision.serve(vision.keys.frame_latest("d415"), FrameRequest,
                 lambda req: frames["latest"] or ErrorReply(code="busy", message="no frame from camera d415 yet"))
    motion = FakeBus(net, "test", "motion-pub")
    joints = motion.publisher(motion.keys.joint_states(), JointState)
    with client.websocket_connect(f"/console/api/live?ticket={ticket}") as ws:
        msgs = [ws.receive_json() for _ in range(2)]
        assert {m["type"] for m in msgs} >= {"no-frame"} or {m["type"] for m in msgs} == {"arm"}
        goal = robot.home + 0.1
        joints.put(motion_state(robot, robot.home, goal, moving=True, estopped=True))
        got = []
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline and not any(m["arm"] and m["arm"]["motion"] == "stopping" for m in got):
            m = ws.receive_json()
            if m["type"] == "arm":
                got.append(m)
        assert got[-1]["arm"]["motion"] == "stopping"  # e-stop latched, the arm not yet seen at rest
        joints.put(motion_state(robot, robot.home, goal, moving=False, estopped=True))
        while time.monotonic() < deadline and not any(m["arm"] and m["arm"]["motion"] == "stopped" for m in got):
            m = ws.receive_json()
            if m["type"] == "arm":
                got.append(m)
        last = got[-1]
        assert last["arm"]["motion"] == "stopped" and last["arm"]["estopped"]
        assert len(last["geometry"]["segments_m"]) == 7
        assert last["target_rad"] == pytest.approx(goal.tolist(), abs=1e-5)
        assert len(last["target_geometry"]["segments_m"]) == 7 and len(last["link_radii_m"]) == 7
        frame = grey_frame(11)
        frames["latest"] = frame
        publish_detections(net, frame)
        deadline = time.monotonic() + 5
        while True:
            m = ws.receive_json()
            if m["type"] == "frame":
                break
            assert time.monotonic() < deadline
        assert m["frame_id"] == "d415-11" and m["detections"] == 1 and m["age_s"] is not None
        jpeg = ws.receive_bytes()
        assert jpeg[:2] == b"\xff\xd8"
    with pytest.raises(WebSocketDisconnect):  # one use only
        with client.websocket_connect(f"/console/api/live?ticket={ticket}") as ws:
            ws.receive_text()


#: The fake camera's rate (fps) in the push-channel rate test: the twin camera's 25 fps.
CAMERA_FPS = 25.0
#: Its measuring window (s) and what the page must get of it (the acceptance's 90 % or 10 fps): at
#: 25 fps the floor decides, so 1.5 s (37 frames, 15 needed) already tells a channel that keeps up
#: from one that falls behind; the cell depth measures the console over longer runs.
PUSH_WINDOW_S, PUSH_SHARE, PUSH_FLOOR_FPS = 1.5, 0.9, 10.0
#: Frames published before the window opens (half a second at CAMERA_FPS): the channel's first
#: subscription and encoder start are not the rate under test.
PUSH_WARMUP_FRAMES = int(CAMERA_FPS / 2)


def test_the_push_channel_keeps_up_with_a_camera_at_its_rate(cell):
    """Vision publishing 1280x720 frames with four masked detections at 25 fps: the channel pushes
    at least 90 % of them (or 10 per second, whichever is fewer), each at most once."""
    net, script, peers, orch = cell
    w, h = 1280, 720
    client = TestClient(create_app(orch, HttpSettings()))
    intr = CameraIntrinsics(width=w, height=h, fx=900, fy=900, cx=w / 2, cy=h / 2)
    plane = ImagePlane.from_array(np.full((h, w, 3), 120, np.uint8), "jpeg", 90)
    masks, boxes = [], []
    for i in range(4):
        x0, y0 = 200 + 150 * i, 200
        full = np.zeros((h, w), bool)
        full[y0:y0 + 80, x0:x0 + 60] = True
        masks.append(InstanceMask.from_full(full))
        boxes.append(np.array([x0, y0, x0 + 60, y0 + 80], np.float32))

    def frame(seq: int) -> tuple[CameraFrame, DetectionSet]:
        fid = f"d415-{seq}"
        dets = [Detection(detection_id=f"{fid}-{i}", class_id=0, class_name="blackberry", score=0.9,
                          box_xyxy=boxes[i], mask=masks[i]) for i in range(4)]
        return (CameraFrame(header=Header(seq=seq, frame_id=fid, source="vision"), camera_id="d415",
                            intrinsics=intr, rgb=plane),
                DetectionSet(header=Header(seq=seq, frame_id=fid), camera_id="d415", image_width=w,
                             image_height=h, intrinsics=intr, detections=dets))

    ticket = client.post("/console/api/live-ticket").json()["ticket"]
    with client.websocket_connect(f"/console/api/live?ticket={ticket}") as ws, \
            FakeCamera(net, frame, CAMERA_FPS) as camera:
        published = camera.published
        pushed: list[str] = []
        while len(published) < PUSH_WARMUP_FRAMES:
            ws.receive()
        first = len(published)
        t_end = time.monotonic() + PUSH_WINDOW_S
        while time.monotonic() < t_end:
            m = ws.receive()
            if m.get("text") and m["text"].startswith('{"type": "frame"'):
                pushed.append(json.loads(m["text"])["frame_id"])
        window = set(published[first:])
    got = window & set(pushed)
    need = min(PUSH_SHARE * len(window), PUSH_FLOOR_FPS * PUSH_WINDOW_S)
    print(f"push channel: {len(got)} of {len(window)} frames published in {PUSH_WINDOW_S} s")
    assert len(got) >= need, (len(got), len(window))
    assert len(pushed) == len(set(pushed))  # no frame twice


def test_gripper_states_alone_are_pushed_at_a_tenth_of_a_second_and_joint_states_at_once(cell, robot):
    """The board publishes at up to 50 Hz: pushed alone, at most every GRIPPER_PUSH_S; a joint
    state is pushed without that wait."""
    from services.orchestrator.console.live import GRIPPER_PUSH_S

    net, script, peers, orch = cell
    client = TestClient(create_app(orch, HttpSettings()))
    board_bus = FakeBus(net, "test", "gripper-pub")
    board = board_bus.publisher(board_bus.keys.gripper_state(), GripperState)
    joints = FakeBus(net, "test", "motion-pub")
    joint_pub = joints.publisher(joints.keys.joint_states(), JointState)
    stop = threading.Event()

    def board_at_50_hz() -> None:
        while not stop.is_set():
            board.put(GripperState(header=board.header(), connected=True, pressure_kpa=1.0))
            time.sleep(0.02)

    window_s = 0.5  # 25 board states: enough to tell the 0.1 s pacing (6 at most) from none
    ticket = client.post("/console/api/live-ticket").json()["ticket"]
    with client.websocket_connect(f"/console/api/live?ticket={ticket}") as ws:
        threading.Thread(target=board_at_50_hz, daemon=True).start()
        try:
            ws.receive_json()  # the first push
            t_end, pushed = time.monotonic() + window_s, 0
            while time.monotonic() < t_end:
                pushed += ws.receive_json()["type"] == "arm"
            assert pushed <= window_s / GRIPPER_PUSH_S + 1, pushed  # not the board's 50
            delays = []
            for k in range(5):
                q = robot.home + 0.01 * (k + 1)
                joint_pub.put(motion_state(robot, q, moving=True))
                t_put = time.monotonic()
                while True:
                    m = ws.receive_json()
                    if m["type"] == "arm" and m["arm"] and m["arm"]["positions_deg"][0] == round(math.degrees(q[0]), 2):
                        break
                delays.append(time.monotonic() - t_put)
                time.sleep(0.05)
            # Joint states do not wait out the gripper pause: one that did would land anywhere in
            # it, half of it in the median.
            assert float(np.median(delays)) < GRIPPER_PUSH_S / 2, delays
        finally:
            stop.set()
