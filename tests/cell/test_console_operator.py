"""The operator console as an operator meets it, in headless Chromium against the whole simulated
cell (every service of deploy/cell/sim.yaml its own process on a loopback router):

- the e-stop bar stays inside the viewport at every scroll position (1400 x 900 and 800 x 900),
  Escape engages it from anywhere, and the bar says who holds it;
- the live view follows the camera over the push channel: over ``RATE_WINDOW_S`` the page shows at
  least 90 % of the distinct frames vision published, or 10 per second, whichever is fewer;
- during a run, Escape stops the arm and the page says "stopping", then "stopped" never before
  the twin's truth and within ``STOPPED_BOUND_S`` of it, over ``N_ESTOPS`` e-stops mid-motion (runs
  and Home motions; the lags are printed: the 200 ms acceptance is judged on them in BENCHMARKS.md,
  this test's bound is generous for a loaded CI machine); the step log names the step the e-stop cut off; after a clear, Home takes the arm home;
- the run's report (table and chart) is reachable from the history, the stopped run flagged;
- the 3D view draws the arm motion publishes, its tool where the twin's arm has it;
- with vision frozen the picture is greyed as stale within 1 s; with vision killed Start is disabled.

Screenshots are kept under build/test-artefacts/ (``HARVEST_TEST_ARTEFACTS`` picks another folder).
"""

from __future__ import annotations

import json
import os
import re
import signal
import threading
import time
import urllib.request

import numpy as np
import pytest

from schemas import DetectionSet, EStop
from schemas.twin import TruthRequest, TwinTruth
from services.common.bus import Bus
from services.common.cell import CellProcesses
from services.integration.demo import _free_port, demo_env
from services.motion.robot import load_robot
from tests.support.browser import (CHROMIUM, CHROMIUM_ARGS, REPO, ArmMotion, keep_screenshot, private_cell,
                                   require_browser, run_until_the_arm_moves, sync_playwright)
from tests.support.console_timing import (JointStateLog, StopBracket, TruthWatch, leg_table, page_instants,
                                          stop_bracket, stop_legs, summary)

try:
    from playwright.sync_api import TimeoutError as PlaywrightTimeout
except ImportError:  # pragma: no cover - without playwright the tests skip (require_browser)
    PlaywrightTimeout = TimeoutError

#: The window (s) over which the live view's frame rate is measured (the acceptance's 10 s).
RATE_WINDOW_S = 10.0
#: The page must show this share of the distinct frames vision published in the window ...
RATE_SHARE = 0.9
#: ... or this many per second, whichever is fewer (the acceptance's figures).
RATE_FLOOR_FPS = 10.0
#: A frame published at the window's end may reach the page this much later (s): vision's frame
#: query, drawing and the push take well under it.
FRAME_GRACE_S = 1.5
#: The acceptance: the page says "stopped" within this long (s) of the twin's truth. The figure is
#: measured and judged in BENCHMARKS.md; the tests hold the page to STOPPED_BOUND_S.
ARM_STOPPED_WITHIN_S = 0.2
#: The bound (s) the tests hold each lag to: generous, since on a loaded 2-core machine a starved
#: browser alone has taken 458 ms (BENCHMARKS.md, operator console). Never before the truth is strict.
STOPPED_BOUND_S = 1.0
#: E-stops mid-motion over which the page's "stopped" is timed against the truth (the task: n >= 5).
N_ESTOPS = 5
#: Tries (runs or Home motions) allowed for those e-stops: a motion that ends before Escape lands
#: is no mid-motion sample and is not counted.
ESTOP_TRIES = 3 * N_ESTOPS
#: Once the truth says the arm moves, Escape follows this much later (s), so the arm is under way.
ESTOP_AFTER_MOVING_S = 0.15
#: The picture must be marked stale within this long (s) of vision stopping (the acceptance).
STALE_WITHIN_S = 1.0
#: Joint tolerance (rad) for "the arm is home" after the Home action (the twin's arm reaches its
#: waypoints to within the motion service's arrival tolerance, far below this).
HOME_TOLERANCE_RAD = 0.02
#: How far (m) the drawn tool may be from the twin's true tool at rest: the arm's reading is
#: quantised to 0.01 deg per joint (the myCobot protocol), a few tenths of a mm at the tool.
TOOL_TOLERANCE_M = 0.002
VIEWPORTS = ({"width": 1400, "height": 900}, {"width": 800, "height": 900})

pytestmark = pytest.mark.timeout(300)


def wait_js(page, expression: str, timeout_s: float) -> None:
    """Wait until ``expression`` is true in the page. Polled from here with ``evaluate``: the
    page's Content-Security-Policy forbids the eval that ``wait_for_function`` relies on."""
    deadline = time.monotonic() + timeout_s
    while not page.evaluate(expression):
        assert time.monotonic() < deadline, f"never true in the page: {expression}"
        time.sleep(0.02)


class Cell:
    """The running cell, a bus session of the test's own and one browser page on the console."""

    def __init__(self, procs, bus, page, origin, say):
        self.procs, self.bus, self.page, self.origin, self.say = procs, bus, page, origin, say
        self.estops: list[EStop] = []
        bus.subscribe(bus.keys.estop(), EStop, self.estops.append)
        self.arm = ArmMotion(bus, self.truth)
        self.joint_log = JointStateLog(bus)

    def truth(self) -> TwinTruth:
        return self.bus.query(self.bus.keys.twin("truth"), TruthRequest(), TwinTruth, timeout=2.0)

    def pid(self, service: str) -> int:
        return self.procs.sup.pids()[service]


@pytest.fixture(scope="module")
def cell(tmp_path_factory, request):
    require_browser()
    tmp = tmp_path_factory.mktemp("console-operator")
    capman = request.config.pluginmanager.getplugin("capturemanager")

    def say(text: str) -> None:  # to the terminal even when output is captured (CI logs)
        with capman.global_and_fixture_disabled():
            print(f"\n[console operator] {text}")

    port = _free_port()
    procs = CellProcesses(private_cell(tmp), env=demo_env("blackberry", port, tmp / "data"), log_dir=tmp / "logs")
    procs.start()
    bus = None
    try:
        bus = Bus.open(procs.bus_settings, robot=procs.robot, service="consoletest")
        assert procs.wait_alive(bus.watch_alive(), 90), "the cell did not come up (see the logs above)"
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
            try:
                page = browser.new_page(viewport=VIEWPORTS[0])
                errors: list[str] = []
                page.on("pageerror", lambda e: errors.append(str(e)))
                origin = f"http://127.0.0.1:{port}"
                page.goto(origin + "/", wait_until="domcontentloaded")
                for name in ("vision", "pose", "motion", "gripper"):
                    page.wait_for_selector(f'#services li[data-service="{name}"][data-alive="true"]', timeout=30_000)
                c = Cell(procs, bus, page, origin, say)
                c.tmp = tmp
                yield c
                assert errors == [], errors
            finally:
                browser.close()
    finally:
        if bus is not None:
            bus.close()
        procs.close()


def test_estop_stays_in_view_at_every_scroll_position_and_escape_engages_it(cell):
    page = cell.page
    page.wait_for_selector("#frame[data-frame-id]", state="attached", timeout=30_000)
    for viewport in VIEWPORTS:
        page.set_viewport_size(viewport)
        height = page.evaluate("document.documentElement.scrollHeight")
        assert height > viewport["height"], "the page does not scroll at this size: nothing to test"
        for y in list(range(0, height, 120)) + [height]:
            page.evaluate(f"window.scrollTo(0, {y})")
            box = page.locator("#estop").bounding_box()
            assert box is not None
            assert box["y"] >= 0 and box["y"] + box["height"] <= viewport["height"], (viewport, y, box)
            assert box["x"] >= 0 and box["x"] + box["width"] <= viewport["width"], (viewport, y, box)
    page.set_viewport_size(VIEWPORTS[0])
    page.evaluate("window.scrollTo(0, document.documentElement.scrollHeight)")
    assert "Esc" in page.text_content("#estop-key")
    n = len(cell.estops)
    page.keyboard.press("Escape")
    page.wait_for_selector('#estop-state[data-engaged="true"]', timeout=5_000)
    wait_js(page, "document.body.classList.contains('estopped')", 2.0)
    page.wait_for_selector('#estop-state[data-held-by*="orchestrator"]', timeout=5_000)
    assert any(e.engaged for e in cell.estops[n:]), "Escape published no engaged e-stop"
    assert page.is_disabled("#start") and page.is_disabled("#home")
    keep_screenshot(page, cell.tmp, "console-estop-scrolled.png", cell.say, full_page=False)
    page.click("#estop-clear")
    page.wait_for_selector('#estop-state[data-engaged="false"]', timeout=5_000)
    page.wait_for_selector("#start:not([disabled])", timeout=10_000)


def test_live_view_follows_the_camera_over_the_push_channel(cell):
    page = cell.page
    page.evaluate("window.scrollTo(0, 0)")
    page.wait_for_selector('#live-link[data-state="open"]', timeout=15_000)
    page.wait_for_selector('#frame-box[data-stale="false"]', timeout=15_000)
    published: set[str] = set()
    counting = threading.Event()

    def on_detections(ds: DetectionSet) -> None:
        if counting.is_set():
            published.add(ds.header.frame_id)

    cell.bus.subscribe(cell.bus.keys.detections("d415"), DetectionSet, on_detections)
    time.sleep(0.5)  # the subscription is in place
    counting.set()
    time.sleep(RATE_WINDOW_S)
    counting.clear()
    time.sleep(FRAME_GRACE_S)  # the window's last frames are still on their way to the page
    on_page = set(page.evaluate("() => [...ui.frameIds]"))
    shown = len(published & on_page)
    need = min(RATE_SHARE * len(published), RATE_FLOOR_FPS * RATE_WINDOW_S)
    cell.say(f"live view: {shown} of the {len(published)} frames vision published in {RATE_WINDOW_S:.0f} s shown "
             f"({shown / RATE_WINDOW_S:.1f} of {len(published) / RATE_WINDOW_S:.1f} fps; needed {need:.0f})")
    assert published, "vision published no detection set in the window"
    assert shown >= need, (shown, len(published))
    assert re.match(r"^[0-9.]+ s old", page.text_content("#frame-age")), page.text_content("#frame-age")
    keep_screenshot(page, cell.tmp, "console-live.png", cell.say, full_page=False)


# Records, in the page, the wall time (ms since the epoch) at which the arm's state first says
# "stopping" (the e-stop latched, the arm not yet at rest) and "stopped" (motion saw it at rest).
WATCH_ARM = """() => {
  window.__armStoppingAt = null;
  window.__armStoppedAt = null;
  const node = document.getElementById("arm-state");
  const check = () => { const m = node.dataset.motion;
                        if (m === "stopping" && window.__armStoppingAt === null) window.__armStoppingAt = Date.now();
                        if (m === "stopped" && window.__armStoppedAt === null) {
                          window.__armStoppedAt = Date.now();
                          const d = node.dataset;
                          window.__armStoppedStamps = { stamp_ns: d.stampNs, received_ns: d.receivedNs,
                            sent_ns: d.sentNs, arrived_ms: d.arrivedMs, dom_ms: performance.timeOrigin + performance.now(),
                            painted_ms: null };
                          // The frame that shows it: the next animation frame after the change.
                          requestAnimationFrame(() => {
                            window.__armStoppedStamps.painted_ms = performance.timeOrigin + performance.now(); }); } };
  new MutationObserver(check).observe(node, { attributes: true, childList: true, characterData: true, subtree: true });
  return node.dataset.motion;
}"""


def estop_mid_motion(cell) -> tuple[StopBracket, float, float | None, float | None, dict[str, float]] | str:
    """With the arm moving (its motion started from the page), Escape, and time the page against
    the truth: (the truth's stop bracket, the page's "stopped" and first "stopping" wall times in
    s, the latter None when the page went straight to stopped, the stamp of motion's first still
    joint state after the truth's stop, None if none came, and the stop's legs from the truth to
    the page, :func:`~tests.support.console_timing.stop_legs`), or why this was no mid-motion stop."""
    page = cell.page
    try:
        page.wait_for_selector('#arm-state[data-motion="moving"]', timeout=30_000)
    except PlaywrightTimeout:
        return "the page never showed the arm moving (the motion did not start, or ended unseen)"
    with TruthWatch(cell.truth) as watch:
        moving_deadline = time.monotonic() + 5.0
        while not any(m for _, m in watch.samples) and time.monotonic() < moving_deadline:
            time.sleep(0.005)
        time.sleep(ESTOP_AFTER_MOVING_S)
        # Watched from the key press on: a run pauses between its motions, and the page rightly
        # says "stopped" then; only a stop after Escape counts, and only with the page at "moving".
        shown = page.evaluate(WATCH_ARM)
        t_key = time.time()
        page.keyboard.press("Escape")
        wait_js(page, "window.__armStoppedAt !== null", 10.0)
        time.sleep(0.2)  # a few still answers after the page's stop
    stopping_ms = page.evaluate("window.__armStoppingAt")
    bracket = stop_bracket(watch.samples, t_key)
    instants = page_instants(page.evaluate("window.__armStoppedStamps"))
    if shown != "moving":
        return f"the page showed the arm {shown!r}, not moving, when Escape was pressed"
    if isinstance(bracket, str):
        return f"{bracket} ({len(watch.samples)} answers, {watch.failures} unanswered)"
    stopped_s = page.evaluate("window.__armStoppedAt") / 1000.0
    stopping_s = None if stopping_ms is None else stopping_ms / 1000.0
    instants["truth_still"] = bracket.still_s
    legs = stop_legs(instants)
    cell.say("stop's legs (ms): " + ", ".join(f"{k.split(' -> ')[-1]} {1e3 * v:.0f}" for k, v in legs.items()))
    return bracket, stopped_s, stopping_s, cell.joint_log.first_still_after(bracket.moving_s), legs


def clear_estop(page) -> None:
    """Clear the e-stop from the page when it is engaged (its state settles first)."""
    page.wait_for_selector("#estop-state[data-engaged]", timeout=5_000)
    time.sleep(0.3)  # an e-stop pressed just now reaches the bar within this
    if page.get_attribute("#estop-state", "data-engaged") != "true":
        return
    page.click("#estop-clear")
    page.wait_for_selector('#estop-state[data-engaged="false"]', timeout=5_000)


def start_home(page) -> None:
    """Home from the page (confirmed in its dialog); returns once the motion service moves the arm."""
    page.wait_for_selector("#home:not([disabled])", timeout=15_000)
    page.click("#home")
    page.wait_for_selector("#confirm-dialog[open]", timeout=5_000)
    page.click("#confirm-yes")


def test_keyboard_estop_mid_run_shows_the_arm_stopped_at_once_then_home_and_history(cell):
    page = cell.page
    page.evaluate("window.scrollTo(0, 0)")
    run_id = run_until_the_arm_moves(page, cell.arm, cell.say)
    page.wait_for_selector('#link[data-phase="running"]', timeout=10_000)
    assert page.is_disabled("#start") and not page.is_disabled("#cancel")
    timed = estop_mid_motion(cell)
    # Timed here for the log; the bound is asserted over many e-stops in the next test.
    if isinstance(timed, str):
        cell.say(f"NOTE: this e-stop is not timed: {timed}")
    else:
        bracket, page_stopped_s, _, _, _ = timed
        cell.say(f"arm stopped (truth) between answers {1e3 * (bracket.still_s - bracket.moving_s):.0f} ms apart; "
                 f"the page said stopped {1e3 * (page_stopped_s - bracket.still_s):.0f} ms after the first still one")
    assert not cell.truth().arm_moving
    page.wait_for_selector('#arm-state[data-motion="stopped"][data-estopped="true"]', timeout=5_000)
    assert page.text_content("#estop-arm").startswith("Arm stopped")
    page.wait_for_selector('#run-state[data-state="aborted"]', timeout=15_000)
    # The step log names the step the e-stop cut off.
    page.wait_for_selector('#steps li[data-step="interrupted"]', timeout=10_000)
    step = page.get_attribute('#steps li[data-step="interrupted"]', "data-interrupted-step")
    assert step, page.text_content('#steps li[data-step="interrupted"]')
    cell.say(f"interrupted step on the page: {page.text_content('#steps li[data-step=interrupted]')}")
    keep_screenshot(page, cell.tmp, "console-estop-run.png", cell.say)

    # Recover: clear, then Home (confirmed in the page's dialog) takes the arm home.
    assert page.is_disabled("#home")
    clear_estop(page)
    start_home(page)
    page.wait_for_selector(r"#action:text-matches('^Arm is home')", timeout=60_000)
    home = load_robot(REPO / "deploy" / "robots" / "mycobot_pro_320.yaml").home
    q = np.asarray(cell.truth().q_true)
    assert np.max(np.abs(q - home)) < HOME_TOLERANCE_RAD, q - home

    # The run's report is reachable from the history; the stopped run is flagged.
    page.wait_for_selector(f'#history tr[data-run="{run_id}"][data-state="aborted"] .flag', timeout=15_000)
    page.click(f'#history tr[data-run="{run_id}"] button')
    page.wait_for_selector(f'#report-summary[data-run="{run_id}"]', timeout=10_000)
    assert "STOPPED" in page.text_content("#report-summary")
    page.wait_for_selector(f'#chart[data-run="{run_id}"]', timeout=15_000)  # visible: a real picture
    assert page.evaluate("document.getElementById('chart').naturalWidth") > 100
    graded = page.is_visible("#report thead th.graded")
    assert graded == ("graded" in page.text_content("#report-summary"))
    page.locator("#history").scroll_into_view_if_needed()
    keep_screenshot(page, cell.tmp, "console-history.png", cell.say)


def test_the_page_says_stopped_soon_after_the_arm_and_never_before_over_repeated_estops(cell):
    """``N_ESTOPS`` e-stops mid-motion: the first in a run started from the page, the rest in the
    Home motion after each clear (a new run whenever the arm got home). Each time the page must
    say "stopped" after the last truth that saw the arm move, and within ``STOPPED_BOUND_S`` of the
    first that saw it still; the lags are printed against the acceptance's 200 ms."""
    page = cell.page
    page.evaluate("window.scrollTo(0, 0)")
    home = load_robot(REPO / "deploy" / "robots" / "mycobot_pro_320.yaml").home
    lags_s: list[float] = []
    motion_lags_s: list[float] = []  # motion's still state after the truth's first still answer
    early: list[float] = []
    resolution_s: list[float] = []
    stopping_seen = 0
    skipped: list[str] = []
    legs_per_stop: list[dict[str, float]] = []
    try:
        for _ in range(ESTOP_TRIES):
            if len(lags_s) >= N_ESTOPS:
                break
            at_home = np.max(np.abs(np.asarray(cell.truth().q_true) - home)) < HOME_TOLERANCE_RAD
            if at_home:
                run_until_the_arm_moves(page, cell.arm, cell.say, label="estop timing")
            else:
                start_home(page)
            timed = estop_mid_motion(cell)
            if at_home:
                page.wait_for_selector('#run-state:not([data-state="running"])', timeout=15_000)
            if isinstance(timed, str):
                skipped.append(timed)
            else:
                bracket, page_stopped_s, page_stopping_s, motion_stopped_s, legs = timed
                legs_per_stop.append(legs)
                lags_s.append(page_stopped_s - bracket.still_s)
                if motion_stopped_s is not None:
                    motion_lags_s.append(motion_stopped_s - bracket.still_s)
                early.append(bracket.moving_s - page_stopped_s)
                resolution_s.append(bracket.still_s - bracket.moving_s)
                stopping_seen += page_stopping_s is not None
            clear_estop(page)
    finally:  # whatever happened, the tests after this one find the e-stop clear and the arm home
        clear_estop(page)
        start_home(page)
        page.wait_for_selector(r"#action:text-matches('^Arm is home')", timeout=60_000)
    assert len(lags_s) >= N_ESTOPS, f"only {len(lags_s)} mid-motion e-stops in {ESTOP_TRIES} tries: {skipped}"
    s = summary(lags_s)
    cell.say(f"page 'stopped' minus truth stopped over {s['n']} e-stops mid-motion: median {s['median_ms']:.0f} ms, "
             f"p95 {s['p95_ms']:.0f} ms, max {s['max_ms']:.0f} ms (truth resolution: answers "
             f"{1e3 * float(np.median(resolution_s)):.0f} ms apart, median); 'stopping' shown first in "
             f"{stopping_seen} of {s['n']}; all lags (ms): {[round(1e3 * v) for v in lags_s]}; of which motion's "
             f"still joint state (ms): {[round(1e3 * v) for v in motion_lags_s]}; skipped: {skipped}")
    cell.say("where the time went, per leg:\n" + leg_table(legs_per_stop))
    assert max(early) < 0, f"the page said stopped while the arm still moved (by {1e3 * max(early):.0f} ms)"
    within = sum(lag <= ARM_STOPPED_WITHIN_S for lag in lags_s)
    cell.say(f"{within} of {len(lags_s)} within the acceptance's {1e3 * ARM_STOPPED_WITHIN_S:.0f} ms")
    assert max(lags_s) <= STOPPED_BOUND_S, lags_s


def test_the_3d_view_draws_the_arm_where_the_twin_has_it(cell):
    """The 3D view is the arm's URDF (exported from the description motion drives) posed from
    motion's joint states: the page's tool lies where the twin's true joints put it."""
    robot = load_robot(REPO / "deploy" / "robots" / "mycobot_pro_320.yaml")
    with urllib.request.urlopen(cell.origin + "/console/api/robot.urdf", timeout=5) as r:
        assert r.headers["content-type"].startswith("application/xml")
        assert f'<robot name="{robot.name}"' in r.read().decode()
    page = cell.page
    page.wait_for_selector("#arm3d[data-state]", state="attached", timeout=10_000)
    state = page.get_attribute("#arm3d", "data-state")
    if state == "no-webgl":  # the page says so; nothing drawn to check in this browser
        assert "unavailable" in page.text_content("#arm3d-caption")
        cell.say("NOTE: this Chromium gives no WebGL context; the 3D view could not be drawn")
        return
    page.wait_for_selector('#arm3d[data-state="drawn"]', timeout=10_000)
    assert int(page.get_attribute("#arm3d", "data-joints")) == robot.n_joints
    assert page.get_attribute("#arm3d", "data-robot") == robot.name
    assert "URDF" in page.text_content("#arm3d-caption")
    # The arm is idle (home, from the test before): its reading is the truth to encoder resolution.
    q_true = np.asarray(cell.truth().q_true)
    tool_page = np.asarray(json.loads(page.get_attribute("#arm3d", "data-tool")))
    err = np.linalg.norm(tool_page - robot.fk(q_true)[:3, 3])
    cell.say(f"3D view's tool {1e3 * err:.3f} mm from the twin's true tool position")
    assert err < TOOL_TOLERANCE_M, (tool_page, q_true)
    page.locator("#arm3d").scroll_into_view_if_needed()
    keep_screenshot(page, cell.tmp, "console-3d.png", cell.say, full_page=False)


def test_frozen_vision_greys_the_picture_and_a_killed_one_disables_start(cell):
    page = cell.page
    page.evaluate("window.scrollTo(0, 0)")
    page.wait_for_selector('#frame-box[data-stale="false"]', timeout=15_000)
    page.wait_for_selector("#start:not([disabled])", timeout=15_000)
    page.evaluate("""() => { window.__staleAt = null; const n = document.getElementById("frame-box");
      new MutationObserver(() => { if (n.dataset.stale === "true" && window.__staleAt === null) window.__staleAt = Date.now(); })
        .observe(n, { attributes: true }); }""")
    pid = cell.pid("vision")
    t_stop = time.time()
    os.kill(pid, signal.SIGSTOP)  # frozen: no frame, its liveliness token still up
    try:
        wait_js(page, "window.__staleAt !== null", 5.0)
        stale_s = page.evaluate("window.__staleAt") / 1000.0 - t_stop
        cell.say(f"picture marked stale {1e3 * stale_s:.0f} ms after vision froze")
        assert stale_s <= STALE_WITHIN_S, stale_s
        assert "STALE" in page.text_content("#frame-age")
        keep_screenshot(page, cell.tmp, "console-stale.png", cell.say, full_page=False)
    finally:
        os.kill(pid, signal.SIGKILL)  # a stopped process dies at once on SIGKILL
    page.wait_for_selector('#services li[data-service="vision"][data-alive="false"]', timeout=10_000)
    page.wait_for_selector("#start[disabled]", timeout=2_000)
    assert "missing: vision" in page.text_content("#link")
    keep_screenshot(page, cell.tmp, "console-vision-missing.png", cell.say, full_page=False)
