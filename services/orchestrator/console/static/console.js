// Harvest operator console: polls the orchestrator's HTTP API, follows its push channel (a
// WebSocket: camera frames, arm and gripper state) and drives it. No dependencies.
// Every value from the server goes into the page as text (textContent), never as markup.
"use strict";

const STATE_PERIOD_MS = 500;   // services, e-stop, arm, gripper
const RUN_PERIOD_MS = 500;     // the run being watched and its step log
const FRAME_PERIOD_MS = 1000;  // the camera picture, polled only while the push channel is down
const STALE_AFTER_S = 1.0;     // a picture older than this is greyed and marked stale
const AGE_TICK_MS = 100;       // how often the picture's age is redrawn
const LIVE_RETRY_MS = 1000;    // reconnect delay of the push channel
const LOG_PERIOD_MS = 2000;    // the warnings pane
const HISTORY_PERIOD_MS = 3000; // the run history
const ENDED = new Set(["finished", "aborted", "cancelled", "failed", "interrupted"]);
const TOKEN_KEY = "harvest-console-token";
// The page lives at <root>/console/; every API path below is relative to <root>, so the console
// also works behind a reverse proxy that serves the orchestrator under a path prefix.
const ROOT = new URL("../", document.baseURI);

const $ = (id) => document.getElementById(id);
const ui = {
  runId: null, lastStep: 0, runState: null, doneRun: null, reportRun: undefined, cropsLoaded: false,
  camerasLoaded: false, frameUrl: null, chartUrl: null, tokenAsked: false,
  status: null, live: null, liveOpen: false, pendingMeta: null, frameAt: 0, frameAge: null, noFrame: "",
  framesShown: 0, frameIds: new Set(), viewRun: null, lastLog: 0, interruptedShown: null, startedAt: null,
  jointsKey: "", drawn: {},
};

function headers(extra) {
  const h = Object.assign({}, extra || {});
  const token = sessionStorage.getItem(TOKEN_KEY);
  if (token) h["Authorization"] = "Bearer " + token;
  return h;
}

async function api(method, path, body) {
  const init = { method, headers: headers(body === undefined ? {} : { "Content-Type": "application/json" }) };
  if (body !== undefined) init.body = JSON.stringify(body);
  const r = await fetch(new URL(path, ROOT), init);
  if (r.status === 401) askToken();
  return r;
}

async function apiJson(method, path, body) {
  const r = await api(method, path, body);
  let data = null;
  try { data = await r.json(); } catch (e) { data = null; }
  return { ok: r.ok, status: r.status, data };
}

function detailOf(res) {
  const d = res.data && res.data.detail;
  if (Array.isArray(d)) return d.map((x) => (x.loc ? x.loc.join(".") + ": " : "") + x.msg).join("; ");
  return d || ("HTTP " + res.status);
}

function askToken() {
  if (ui.tokenAsked) return;
  ui.tokenAsked = true;
  const dlg = $("token-dialog");
  if (typeof dlg.showModal === "function") dlg.showModal();
}

function say(text, bad) {
  const el = $("action");
  el.textContent = text;
  el.classList.toggle("bad", !!bad);
}

function setText(id, text, cls) {
  const node = $(id);
  // Only real changes touch the page, so live regions announce news, not every poll.
  if (node.textContent !== text) node.textContent = text;
  if (cls !== undefined && node.className !== cls) node.className = cls;
}

function el(tag, text, cls) {
  const e = document.createElement(tag);
  if (text !== undefined && text !== null) e.textContent = text;
  if (cls) e.className = cls;
  return e;
}

function fmtTime(ns) {
  return ns ? new Date(ns / 1e6).toLocaleTimeString() : "";
}

// -- state: services, e-stop, arm, gripper ---------------------------------------------------
// The polled parts of the page (services, the run, the history) are rebuilt only when their data
// changed: each rebuild is style and layout work on the page's one thread, which the arm's state
// pushed meanwhile would wait behind.
function changed(part, data) {
  const key = JSON.stringify(data);
  if (ui.drawn[part] === key) return false;
  ui.drawn[part] = key;
  return true;
}

function renderServices(health) {
  if (!changed("services", [health.required, health.alive])) return;
  const ul = $("services");
  ul.replaceChildren();
  const names = new Set([...(health.required || []), ...(health.alive || [])]);
  for (const name of [...names].sort()) {
    const alive = (health.alive || []).includes(name);
    const required = (health.required || []).includes(name);
    const li = el("li", `${name}: ${alive ? "alive" : "missing"}${required ? "" : " (not required)"}`,
                  alive ? "alive" : "missing");
    li.dataset.service = name;
    li.dataset.alive = String(alive);
    ul.appendChild(li);
  }
}

function renderEstop(estop, heldBy) {
  const engaged = !!(estop && estop.engaged);
  const node = $("estop-state");
  const who = heldBy && heldBy.length ? `held by ${heldBy.join(", ")}` : "";
  const text = engaged ? `E-STOP ENGAGED${who ? " · " + who : ""}` : "E-stop: clear";
  const why = engaged ? estop.reason || "" : "";
  if (node.dataset.text !== text + "|" + why) {
    node.dataset.text = text + "|" + why;
    node.replaceChildren(document.createTextNode(text));
    if (why) node.appendChild(el("span", why, "why"));
  }
  node.className = "estop-state" + (engaged ? " engaged" : "");
  node.dataset.engaged = String(engaged);
  node.dataset.heldBy = (heldBy || []).join(",");
  document.body.classList.toggle("estopped", engaged);
  $("estop-clear").disabled = !engaged;
}

// The arm as the motion service reports it in its last joint state, not a speed estimated here:
// "moving", "stopping" (e-stop latched, STOP sent, the arm not yet seen at rest) or "stopped" (the
// motion service's own readings show it at rest); the joint target is the last waypoint of the
// motion in flight.
const ARM_LABELS = { moving: "Arm moving", stopping: "Arm stopping: e-stop latched, STOP sent, not yet at rest",
                     stopped: "Arm stopped" };
function renderArm(arm, view, arrivedMs) {
  const p = $("arm-state");
  const tbody = $("joints").tBodies[0];
  if (!arm) {
    setText("arm-state", "No joint states yet.", "arm-state");
    p.dataset.still = "";
    tbody.replaceChildren();
    ui.jointsKey = "";
    return;
  }
  const motion = arm.motion || (arm.moving ? (arm.estopped ? "stopping" : "moving") : "stopped");
  const flags = [arm.estopped && motion === "stopped" ? "e-stop latched" : "",
                 arm.link_ok === false ? "arm link DOWN" : "", arm.refusal ? "refuses execution: " + arm.refusal : "",
                 arm.age_s > 2 ? `last update ${arm.age_s.toFixed(1)} s ago` : ""].filter(Boolean).join("; ");
  const look = motion === "moving" ? "moving" : motion === "stopping" || arm.estopped ? "estopped" : "still";
  setText("arm-state", ARM_LABELS[motion] + (flags ? "; " + flags : ""), "arm-state " + look);
  p.dataset.motion = motion;
  p.dataset.still = String(motion === "stopped");
  p.dataset.estopped = String(!!arm.estopped);
  p.dataset.stampNs = String(arm.stamp_ns || "");  // when motion published it (wall clock)
  p.dataset.sentNs = String((view && view.sent_ns) || "");  // when the console pushed it
  p.dataset.receivedNs = String(arm.received_ns || "");  // when the console got it from motion
  p.dataset.arrivedMs = arrivedMs ? arrivedMs.toFixed(1) : "";  // when the page's handler began
  // The pinned bar says, next to the latched e-stop, whether the arm has actually come to rest.
  const bar = $("estop-arm");
  if (bar.hidden !== !arm.estopped) bar.hidden = !arm.estopped;
  setText("estop-arm", !arm.estopped ? "" : motion === "stopped" ? "Arm stopped (at rest)" : "Arm stopping…");
  bar.dataset.motion = arm.estopped ? motion : "";
  const target = view && view.target_rad;
  // The joint table is rebuilt only when what it shows changes: states come at up to 50 Hz, and a
  // rebuild per state is layout work the page's next state (the arm's "stopped") would wait behind.
  const key = JSON.stringify([arm.names, arm.positions_deg, target]);
  if (ui.jointsKey !== key) {
    ui.jointsKey = key;
    tbody.replaceChildren(...jointRows(arm, target));
  }
  window.dispatchEvent(new CustomEvent("harvest-arm", {
    detail: { view: view || null, motion, arm: { names: arm.names, positions_deg: arm.positions_deg } } }));
}

function jointRows(arm, target) {
  return arm.positions_deg.map((deg, i) => {
    const tr = el("tr");
    const th = el("th", arm.names[i] || `joint ${i + 1}`);
    th.scope = "row";
    tr.appendChild(th);
    tr.appendChild(el("td", deg.toFixed(1), "num"));
    tr.appendChild(el("td", target && target[i] !== undefined ? (target[i] * 180 / Math.PI).toFixed(1) : "–", "num"));
    return tr;
  });
}

function renderGripper(g) {
  if (!g) { setText("gripper-state", "No gripper state yet."); return; }
  const pumps = g.pumps_on.some(Boolean) ? "pumps on" : "pumps off";
  const parts = [g.connected ? "board connected" : "board NOT connected", `${(Math.abs(g.pressure_kpa) < 0.05 ? 0 : g.pressure_kpa).toFixed(1)} kPa`, pumps];
  if (g.state) parts.push(g.state);
  if (g.fault) parts.push("fault: " + g.fault);
  setText("gripper-state", parts.join(", "));
}

function drawPressure(series) {
  const canvas = $("pressure-plot");
  const ctx = canvas.getContext("2d");
  const w = canvas.width, h = canvas.height, left = 40, bottom = 18;
  ctx.clearRect(0, 0, w, h);
  ctx.fillStyle = "#4b544e";
  ctx.font = "11px system-ui, sans-serif";
  if (!series || !series.t_s.length) { ctx.fillText("no gripper states yet", left, h / 2); return; }
  const win = series.window_s;
  let top = Math.max(10, ...series.kpa.map((v) => Math.abs(v)));
  top = Math.ceil(top / 10) * 10;
  const x = (t) => left + (w - left - 6) * (1 + t / win);
  const y = (v) => (h - bottom) - (h - bottom - 6) * (v / top);
  ctx.strokeStyle = "#c9d1cb";
  ctx.beginPath(); ctx.moveTo(left, y(0)); ctx.lineTo(w - 6, y(0)); ctx.moveTo(left, y(top)); ctx.lineTo(w - 6, y(top)); ctx.stroke();
  ctx.fillText(`${top} kPa`, 2, y(top) + 4);
  ctx.fillText("0", 2, y(0) + 4);
  ctx.fillText(`-${win} s`, left, h - 4);
  ctx.fillText("now", w - 30, h - 4);
  ctx.strokeStyle = "#1f4e79";
  ctx.lineWidth = 2;
  ctx.beginPath();
  series.t_s.forEach((t, i) => { const px = x(t), py = y(series.kpa[i]); if (i) ctx.lineTo(px, py); else ctx.moveTo(px, py); });
  ctx.stroke();
  canvas.dataset.points = String(series.t_s.length);
}

function fillSelect(select, values, keep) {
  const current = select.value;
  select.replaceChildren(...values.map((v) => { const o = el("option", v); o.value = v; return o; }));
  if (keep && values.includes(current)) select.value = current;
}

// One status model (the server's, /console/api/state "status") drives the header, the buttons
// and the step log, so they cannot contradict each other.
function applyStatus(st) {
  ui.status = st;
  setText("link", `Connected · ${st.headline}`, "link" + (st.phase === "ready" || st.phase === "running" ? "" : " bad"));
  $("link").dataset.phase = st.phase;
  $("start").disabled = !st.can_start;
  $("cancel").disabled = !st.can_cancel;
  $("estop-clear").disabled = !st.can_clear;
  $("home").disabled = !st.can_home;
  const it = st.interrupted;
  if (it && it.run_id === ui.runId && ui.interruptedShown !== it.run_id && ui.doneRun === it.run_id) {
    ui.interruptedShown = it.run_id;
    const li = el("li", `Interrupted: ${it.state} during step "${it.step || "?"}"${it.target_id ? " of target " + it.target_id : ""} – ${it.reason}`,
                  "outcome-aborted interrupted");
    li.dataset.step = "interrupted";
    li.dataset.interruptedStep = it.step || "";
    $("steps").appendChild(li);
  }
}

function renderCropWarning() {
  const checks = (ui.lastState && ui.lastState.crop_checks) || {};
  const text = checks[$("crop").value] || "";
  const box = $("crop-warning");
  box.hidden = !text;
  if (box.textContent !== text) box.textContent = text ? "Before you start: " + text : "";
}

async function pollState() {
  try {
    const res = await apiJson("GET", "console/api/state");
    if (!res.ok) throw new Error(detailOf(res));
    const s = res.data;
    ui.lastState = s;
    const h = s.health;
    if (!ui.cropsLoaded && s.crops.length) { fillSelect($("crop"), s.crops, false); ui.cropsLoaded = true; }
    if (!ui.camerasLoaded && s.cameras.length) { fillSelect($("camera"), s.cameras, false); ui.camerasLoaded = true; connectLive(); }
    renderServices(h);
    renderEstop(h.estop, s.status.latched_by);
    if (!ui.liveOpen) { renderArm(s.arm, s.view); renderGripper(s.gripper); }
    drawPressure(s.pressure);
    if (h.active_run && h.active_run !== ui.runId) watchRun(h.active_run);
    if (ui.runId === null && s.recent_runs.length) watchRun(s.recent_runs[0].run_id);
    applyStatus(s.status);
    renderCropWarning();
  } catch (e) {
    setText("link", "Orchestrator unreachable: " + e.message, "link bad");
    $("start").disabled = true;
  } finally {
    setTimeout(pollState, STATE_PERIOD_MS);
  }
}

// -- the watched run ----------------------------------------------------------------------------
function watchRun(runId) {
  ui.runId = runId;
  ui.lastStep = 0;
  ui.runState = null;
  ui.doneRun = null;
  ui.endedPolls = 0;
  $("steps").replaceChildren();
}

// Short sub-task names, as the thesis's Table 8.1 heads them.
const SUBTASK_HEADS = { detection: "Det.", pose: "Pose", approach: "Appr.", recentre_detection: "Rec.Det.",
  recentre: "Rec.", ingestion: "Ing.", grab: "Grab", cut: "Cut", detach: "Detach", dispose: "Disp.", release: "Rel." };

function scoreText(scores) {
  const order = Object.keys(SUBTASK_HEADS);
  const rank = (k) => (order.includes(k) ? order.indexOf(k) : order.length);
  return Object.entries(scores || {}).filter(([, v]) => v !== null && v !== undefined)
    .sort(([a], [b]) => rank(a) - rank(b))
    .map(([k, v]) => `${SUBTASK_HEADS[k] || k} ${v}`).join(" · ");
}

function renderRun(run) {
  if (!changed("run", run)) return;
  setText("run-id", run.run_id);
  setText("run-state", run.state, "state-" + run.state);
  $("run-state").dataset.state = run.state;
  setText("run-step", run.current_step || "–");
  $("run-step").dataset.step = run.current_step || "";
  setText("run-reason", run.reason || "–");
  const tbody = $("targets").tBodies[0];
  tbody.replaceChildren();
  const running = run.state === "running";
  run.targets.forEach((t, i) => {
    const isCurrent = running && i === run.targets.length - 1 && !t.outcome.match(/picked|failed|skipped|aborted|cancelled/);
    const tr = el("tr", null, isCurrent ? "current" : "");
    tr.dataset.target = t.target_id;
    tr.appendChild(el("td", t.target_id));
    tr.appendChild(el("td", isCurrent ? (run.current_step || "") : "done"));
    tr.appendChild(el("td", t.outcome));
    tr.appendChild(el("td", scoreText(t.scores)));
    tr.appendChild(el("td", t.reason));
    tbody.appendChild(tr);
  });
}

function appendSteps(steps) {
  const ol = $("steps");
  for (const s of steps) {
    // A step not performed (score -1) has no task-based score to show.
    const score = s.score === null || s.score < 0 ? "" : ` [${s.score}]`;
    const who = s.target_id ? s.target_id + " " : "";
    const li = el("li", `${fmtTime(s.started_ns)} ${who}${s.step}: ${s.outcome.replace("_", " ")}${score}${s.detail ? " – " + s.detail : ""}`,
                  "outcome-" + s.outcome);
    li.dataset.step = s.step;
    li.dataset.outcome = s.outcome;
    ol.appendChild(li);
    ui.lastStep = Math.max(ui.lastStep, s.id);
  }
  if (steps.length) ol.scrollTop = ol.scrollHeight;
}

async function pollRun() {
  try {
    const runId = ui.runId;
    if (runId && ui.doneRun !== runId) {
      const res = await apiJson("GET", `runs/${encodeURIComponent(runId)}`);
      if (res.ok && runId === ui.runId) {
        renderRun(res.data);
        const steps = await apiJson("GET", `console/api/runs/${encodeURIComponent(runId)}/steps?after=${ui.lastStep}`);
        if (steps.ok && runId === ui.runId) appendSteps(steps.data);
        ui.runState = res.data.state;
        // An ended run no longer changes: one more poll picks up its closing step, then stop.
        if (ENDED.has(res.data.state) && ++ui.endedPolls >= 2) {
          ui.doneRun = runId;
          if (ui.startedAt && ui.startedAt.run === runId) {
            say(`Run ${runId} started at ${ui.startedAt.time}; it has ended: ${res.data.state}` +
                (res.data.reason ? ` (${res.data.reason})` : ""), res.data.state !== "finished");
            ui.startedAt = null;
          }
          if (ui.reportRun !== runId) loadReport();
          loadHistory();
        }
      }
    }
  } catch (e) {
    /* the state poll reports the link */
  } finally {
    setTimeout(pollRun, RUN_PERIOD_MS);
  }
}

// -- actions --------------------------------------------------------------------------------------
async function startRun(ev) {
  ev.preventDefault();
  const body = { crop: $("crop").value, max_targets: parseInt($("max-targets").value, 10) || 1,
                 options: { label: $("label").value || "operator console" } };
  const warning = ((ui.lastState && ui.lastState.crop_checks) || {})[body.crop];
  if (warning && !(await confirmDialog(`Start a ${body.crop} run anyway? ${warning}`))) {
    say("Run not started: the crop does not match what the cameras see.", true);
    return;
  }
  say("Starting a " + body.crop + " run…");
  const res = await apiJson("POST", "runs", body);
  if (res.ok) {
    watchRun(res.data.run_id);
    ui.startedAt = { run: res.data.run_id, time: new Date().toLocaleTimeString() };
    say(`Run ${res.data.run_id} started.`);
  } else {
    say("Run refused: " + detailOf(res), true);
  }
}

async function cancelRun() {
  if (!ui.runId) return;
  const res = await apiJson("POST", `runs/${encodeURIComponent(ui.runId)}/cancel`);
  say(res.ok ? "Cancelling after the step in progress…" : "Cancel refused: " + detailOf(res), !res.ok);
}

async function engageEstop() {
  const res = await apiJson("POST", "estop", { reason: "operator console" });
  say(res.ok ? "E-stop engaged." : "E-STOP FAILED: " + detailOf(res), !res.ok);
  if (res.ok) renderEstop({ engaged: true, reason: "operator console" });
}

function confirmDialog(text) {
  const dlg = $("confirm-dialog");
  $("confirm-text").textContent = text;
  return new Promise((resolve) => {
    dlg.addEventListener("close", () => resolve(dlg.returnValue === "yes"), { once: true });
    dlg.returnValue = "";
    dlg.showModal();
  });
}

async function goHome() {
  if (!(await confirmDialog("Move the arm home now? It plans a home motion from where the arm stopped and " +
                            "executes it; keep the cell clear. The e-stop stops it."))) return;
  say("Arm going home…");
  const res = await apiJson("POST", "console/api/home");
  if (res.ok) say(res.data.ok ? `Arm is home (${res.data.duration_s.toFixed(1)} s).` : "Home motion failed: " + res.data.reason, !res.data.ok);
  else say("Home refused: " + detailOf(res), true);
}

async function clearEstop() {
  const res = await apiJson("DELETE", "estop");
  say(res.ok ? "E-stop cleared. Start a new run when ready." : "Clear refused: " + detailOf(res), !res.ok);
}

// -- pictures -------------------------------------------------------------------------------------
function showBlob(img, key, blob) {
  const url = URL.createObjectURL(blob);
  if (ui[key]) URL.revokeObjectURL(ui[key]);
  ui[key] = url;
  img.src = url;
}

// The live view: the push channel sends each frame's facts (text) then its JPEG (binary).
async function connectLive() {
  if (ui.live) return;
  const cam = $("camera").value;
  setLiveState("connecting");
  let ticket;
  try {
    const res = await apiJson("POST", "console/api/live-ticket");
    if (!res.ok) throw new Error(detailOf(res));
    ticket = res.data.ticket;
  } catch (e) {
    setLiveState("closed", "push channel: " + e.message);
    setTimeout(connectLive, LIVE_RETRY_MS);
    return;
  }
  const url = new URL(`console/api/live?ticket=${encodeURIComponent(ticket)}&camera=${encodeURIComponent(cam)}`, ROOT);
  url.protocol = url.protocol === "https:" ? "wss:" : "ws:";
  const ws = new WebSocket(url);
  ws.binaryType = "blob";
  ui.live = ws;
  ws.onopen = () => { ui.liveOpen = true; setLiveState("open"); };
  ws.onmessage = (ev) => {
    if (typeof ev.data === "string") onLiveText(JSON.parse(ev.data), performance.timeOrigin + performance.now());
    else if (ui.pendingMeta) {
      showFrame(ui.pendingMeta, ev.data);
      // Taken: the server sends the next picture only now, so none queue up ahead of an arm state.
      if (ws.readyState === WebSocket.OPEN) ws.send(JSON.stringify({ ack: ui.pendingMeta.frame_id }));
      ui.pendingMeta = null;
    }
  };
  ws.onclose = () => {
    ui.live = null;
    ui.liveOpen = false;
    setLiveState("closed", "push channel closed; reconnecting");
    setTimeout(connectLive, LIVE_RETRY_MS);
  };
}

function setLiveState(state, text) {
  const n = $("live-link");
  n.dataset.state = state;
  n.textContent = text || { open: "live", connecting: "connecting…", closed: "closed" }[state];
}

// ``arrivedMs``: wall clock (ms) when the message's handler began, kept on the arm's state so its
// age on the page can be split into the push's share and the page's own.
function onLiveText(msg, arrivedMs) {
  if (msg.type === "frame") ui.pendingMeta = msg;
  else if (msg.type === "no-frame") {
    ui.noFrame = msg.reason;
    setText("frame-caption", "No picture: " + msg.reason);
    tickAge();
  } else if (msg.type === "arm") {
    renderArm(msg.arm, msg, arrivedMs);
    renderGripper(msg.gripper);
  }
}

function showFrame(meta, blob) {
  if (meta.camera !== $("camera").value) return;  // a frame of the camera before a switch
  const img = $("frame");
  showBlob(img, "frameUrl", blob);
  ui.frameAt = performance.now();
  ui.frameAge = meta.age_s === null || meta.age_s === undefined ? 0 : Math.max(0, meta.age_s);
  ui.noFrame = "";
  if (!ui.frameIds.has(meta.frame_id)) { ui.frameIds.add(meta.frame_id); ui.framesShown += 1; }
  if (ui.frameIds.size > 5000) ui.frameIds.clear();
  img.alt = `Camera ${meta.camera}, frame ${meta.frame_id}, with ${meta.detections} detection(s) outlined` +
            (meta.target_id ? `; the target being picked, ${meta.target_id}, framed in white` : "");
  img.dataset.frameId = meta.frame_id;
  img.dataset.framesShown = String(ui.framesShown);
  img.dataset.target = meta.target_id || "";
  setText("frame-caption", `${meta.camera} · frame ${meta.frame_id} · ${meta.detections} detection(s)` +
          (meta.target_id ? ` · target ${meta.target_id}` : "") + ` · ${fmtTime(meta.stamp_ns)}`);
  tickAge();
}

// The picture's age: its age when sent plus the time since it arrived; past STALE_AFTER_S it greys.
function tickAge() {
  const box = $("frame-box");
  let age = null;
  if (ui.frameAt) age = ui.frameAge + (performance.now() - ui.frameAt) / 1000;
  const stale = age === null || age > STALE_AFTER_S || !!ui.noFrame;
  const text = age === null ? "no frame yet" : `${age < 10 ? age.toFixed(2) : age.toFixed(0)} s old` + (stale ? " – STALE" : "");
  if ($("frame-age").textContent !== text) $("frame-age").textContent = text;
  if (box.dataset.stale !== String(stale)) box.dataset.stale = String(stale);
}

async function pollFrame() {
  if (!ui.liveOpen) await refreshFrame();
  setTimeout(pollFrame, FRAME_PERIOD_MS);
}

async function refreshFrame() {
  try {
    const cam = $("camera").value;
    if (cam) {
      const r = await api("GET", `console/api/frame.jpg?camera=${encodeURIComponent(cam)}`);
      if (r.ok) {
        const stamp = parseInt(r.headers.get("X-Stamp-Ns") || "0", 10);
        showFrame({ camera: cam, frame_id: r.headers.get("X-Frame-Id"), stamp_ns: stamp,
                    age_s: stamp ? Date.now() / 1000 - stamp / 1e9 : 0, detections: r.headers.get("X-Detections"),
                    target_id: "" }, await r.blob());
      } else {
        let detail = "HTTP " + r.status;
        try { detail = (await r.json()).detail || detail; } catch (e) { /* not JSON */ }
        ui.noFrame = detail;
        setText("frame-caption", "No picture: " + detail);
      }
    }
  } catch (e) {
    ui.noFrame = e.message;
    setText("frame-caption", "No picture: " + e.message);
  }
}

function switchCamera() {
  ui.frameAt = 0;
  ui.noFrame = "";
  tickAge();
  if (ui.live && ui.liveOpen) ui.live.send(JSON.stringify({ camera: $("camera").value }));
  else refreshFrame();
}

function pct(v) { return v === null || v === undefined ? "–" : typeof v === "string" ? v : v.toFixed(1); }
function ci(v) { return v ? `${v[0].toFixed(1)}–${v[1].toFixed(1)}` : "–"; }

async function loadReport(runId) {
  const res = await apiJson("GET", "console/api/report" + (runId ? `?run_id=${encodeURIComponent(runId)}` : ""));
  if (!res.ok || !res.data.run_id) return;
  const rep = res.data;
  if (!runId) ui.reportRun = rep.run_id;
  ui.viewRun = rep.run_id;
  setText("report-summary", `Run ${rep.run_id} (${rep.crop}, ${rep.state}): ${rep.trials} trial(s); ` +
          `overall success ${pct(rep.overall.pct)} % [${ci(rep.overall.ci)}]` +
          (rep.graded ? `, graded ${pct(rep.overall.graded_pct)} %` : "") +
          (rep.stopped ? ` – STOPPED run (${rep.reason}): not counted in the statistics` : ""));
  $("report-summary").dataset.run = rep.run_id;
  // No grader ran: the graded column would be all dashes, so it is hidden.
  $("report").classList.toggle("hide-graded", !rep.graded);
  const tbody = $("report").tBodies[0];
  tbody.replaceChildren();
  for (const row of rep.rows) {
    const tr = el("tr");
    const th = el("th", row.subtask);
    th.scope = "row";
    tr.appendChild(th);
    const cells = [[pct(row.relative_pct)], [ci(row.relative_ci)], [pct(row.graded_relative_pct), "graded"], [pct(row.absolute_pct)],
                   [row.counts || `${row.complete}/${row.partial}/${row.unsatisfactory}`], [pct(row.thesis_pct)]];
    for (const [v, cls] of cells) tr.appendChild(el("td", v, "num" + (cls ? " " + cls : "")));
    tbody.appendChild(tr);
  }
  for (const tr of $("history").tBodies[0].rows) tr.classList.toggle("selected", tr.dataset.run === rep.run_id);
  const img = $("chart");
  const r = await api("GET", `console/api/report/${encodeURIComponent(rep.run_id)}/chart.png`);
  if (r.ok) {
    showBlob(img, "chartUrl", await r.blob());
    img.alt = `Chart of run ${rep.run_id}: absolute counts and relative percentages per sub-task`;
    img.dataset.run = rep.run_id;
    img.hidden = false;
    $("chart-none").hidden = true;
  } else {
    img.hidden = true;
    $("chart-none").hidden = false;
    $("chart-none").textContent = "No chart for run " + rep.run_id + ": " + detailOf({ status: r.status, data: null });
  }
}

async function loadHistory() {
  const res = await apiJson("GET", `console/api/history?include_stopped=${$("include-stopped").checked}`);
  if (!res.ok) return;
  const h = res.data;
  if (!changed("history", [h, ui.viewRun])) return;
  const stats = $("history-stats").tBodies[0];
  stats.replaceChildren(...h.stats.map((s) => {
    const tr = el("tr");
    tr.dataset.crop = s.crop;
    for (const [v, cls] of [[s.crop], [String(s.runs), "num"], [String(s.trials), "num"], [pct(s.overall_pct), "num"], [ci(s.overall_ci), "num"]])
      tr.appendChild(el("td", v, cls));
    return tr;
  }));
  setText("history-note", h.include_stopped ? "Aborted and cancelled runs are counted." :
          `${h.stopped_left_out} aborted or cancelled run(s) flagged below and left out of the statistics.`);
  const tbody = $("history").tBodies[0];
  tbody.replaceChildren(...h.runs.map((r) => {
    const tr = el("tr", null, (r.stopped ? "stopped" : "") + (r.run_id === ui.viewRun ? " selected" : ""));
    tr.dataset.run = r.run_id;
    tr.dataset.state = r.state;
    const td = el("td");
    const b = el("button", r.run_id, "link-button");
    b.type = "button";
    b.addEventListener("click", () => loadReport(r.run_id));
    td.appendChild(b);
    tr.appendChild(td);
    tr.appendChild(el("td", r.crop));
    const st = el("td", r.state, "state-" + r.state);
    if (r.stopped) st.appendChild(el("span", "not counted", "flag"));
    tr.appendChild(st);
    tr.appendChild(el("td", fmtTime(r.started_ns)));
    tr.appendChild(el("td", r.reason));
    return tr;
  }));
}

async function pollHistory() {
  try { await loadHistory(); } catch (e) { /* the state poll reports the link */ }
  setTimeout(pollHistory, HISTORY_PERIOD_MS);
}

async function pollLog() {
  try {
    const res = await apiJson("GET", `console/api/log?after=${ui.lastLog}`);
    if (res.ok && res.data.length) {
      const ol = $("log");
      for (const w of res.data) {
        const li = el("li", `${fmtTime(w.t_ns)} ${w.source}: ${w.text}${w.count > 1 ? ` (x${w.count})` : ""}`, "level-" + w.level);
        li.dataset.source = w.source;
        ol.appendChild(li);
        ui.lastLog = Math.max(ui.lastLog, w.id);
      }
      while (ol.children.length > 200) ol.removeChild(ol.firstChild);
      ol.scrollTop = ol.scrollHeight;
      $("log-none").hidden = true;
    }
  } catch (e) { /* the state poll reports the link */ }
  setTimeout(pollLog, LOG_PERIOD_MS);
}

// -- start ----------------------------------------------------------------------------------------
document.addEventListener("DOMContentLoaded", () => {
  $("start-form").addEventListener("submit", startRun);
  $("cancel").addEventListener("click", cancelRun);
  $("estop").addEventListener("click", engageEstop);
  $("estop-clear").addEventListener("click", clearEstop);
  $("home").addEventListener("click", goHome);
  $("camera").addEventListener("change", switchCamera);
  $("crop").addEventListener("change", renderCropWarning);
  $("include-stopped").addEventListener("change", loadHistory);
  // The e-stop's keyboard shortcut: Escape, from anywhere on the page, whatever has the focus.
  document.addEventListener("keydown", (ev) => {
    if (ev.key === "Escape" && !ev.repeat) { ev.preventDefault(); engageEstop(); }
  }, true);
  $("token-form").addEventListener("submit", (ev) => {
    ev.preventDefault();
    sessionStorage.setItem(TOKEN_KEY, $("token").value);
    ui.tokenAsked = false;
    $("token-dialog").close();
  });
  pollState();
  pollRun();
  pollFrame();
  pollHistory();
  pollLog();
  setInterval(tickAge, AGE_TICK_MS);
  loadReport();
});
