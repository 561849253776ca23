// mobigrasp console: one WebSocket to the console service (services/console/bridge.py says
// what goes each way). No build step, no dependencies.
"use strict";

const $ = (id) => document.getElementById(id);
const video = $("video"), overlay = $("overlay"), vctx = video.getContext("2d"), octx = overlay.getContext("2d");
const state = { ws: null, me: null, operator: null, frame: null, pendingMeta: null, outline: [], track: [],
                stroke: null, dragFrom: null, clickAt: 0, frames: 0, fpsAt: performance.now(), rttMs: 0,
                phases: [], audio: null, askId: null, role: "operator" };

function send(msg) { if (state.ws && state.ws.readyState === 1) state.ws.send(JSON.stringify(msg)); }
function showError(text) { $("error").textContent = text || ""; }

function connect() {
  const ws = new WebSocket((location.protocol === "https:" ? "wss://" : "ws://") + location.host + "/ws");
  ws.binaryType = "arraybuffer";
  state.ws = ws;
  ws.onopen = () => { $("link").textContent = "connected"; $("link").className = "good"; };
  ws.onclose = (ev) => {
    $("link").textContent = "disconnected: retrying"; $("link").className = "bad";
    // a refused upgrade (no session: 401) closes at once; the login page gives a new session
    fetch("/", { redirect: "manual" }).then((r) => { if (r.type === "opaqueredirect" || r.status === 303) location.href = "/login"; })
      .catch(() => {}).finally(() => setTimeout(connect, 1000));
  };
  ws.onmessage = (ev) => {
    if (typeof ev.data !== "string") { drawFrame(ev.data); return; }
    const m = JSON.parse(ev.data);
    (handlers[m.type] || (() => {}))(m);
  };
}

const handlers = {
  hello: (m) => { state.me = m.viewer; state.role = m.role || "operator"; setOperator(m.operator); },
  control: (m) => setOperator(m.operator),
  frame: (m) => { state.pendingMeta = m; },
  outline: (m) => {
    state.outline = m.polygon || [];
    if (m.click_to_outline_ms !== undefined) $("c2o").textContent = Math.round(m.click_to_outline_ms);
    $("confirm").disabled = !(state.outline.length && state.operator === state.me);
    drawOverlay();
  },
  track: (m) => { state.track = m.lost ? [] : (m.polygon || []); drawOverlay(); },
  phase: (m) => {
    if (m.phase === "sent") { state.phases = []; $("result").textContent = ""; delete $("result").dataset.outcome;
                              state.outline = []; drawOverlay(); }  // the track's outline takes over
    else if (!state.phases.length || state.phases[state.phases.length - 1].phase !== m.phase) state.phases.push(m);
    renderPhases();
  },
  result: (m) => { $("result").textContent = `${m.outcome}${m.held ? " (held)" : ""}${m.reason ? ": " + m.reason : ""}`;
                   $("result").dataset.outcome = m.outcome; },
  health: (m) => renderHealth(m.services),
  map: (m) => drawMap(m),
  transcript: (m) => { $("heard").textContent = `heard "${m.text}" (${m.confidence})` + (m.intent ? ` -> ${m.intent.action}` : ""); },
  ask: (m) => { state.askId = m.prompt_id; $("ask").hidden = !m.prompt_id; $("asktext").textContent = `${m.intent} ${m.text || ""}`; },
  estop: (m) => showError(`E-STOP engaged (by viewer ${m.by}); release it with: mobigrasp estop --release`),
  error: (m) => showError(m.message),
  pong: (m) => { state.rttMs = performance.now() - m.t; },
};

function setOperator(op) {
  state.operator = op;
  const mine = op && op === state.me;
  $("control").textContent = mine ? "you operate" : op ? `viewer ${op} operates: you watch` : "nobody operates";
  $("take").textContent = mine ? "Release control" : op ? "Take over" : "Take control";
  $("take").hidden = state.role !== "operator";  // a viewer watches, and may press STOP
  for (const id of ["cancel", "ptt"]) $(id).disabled = !mine;
  $("confirm").disabled = !(mine && state.outline.length);
}

function drawFrame(buffer) {
  const meta = state.pendingMeta;
  const blob = new Blob([buffer], { type: "image/jpeg" });
  createImageBitmap(blob).then((img) => {
    vctx.drawImage(img, 0, 0, video.width, video.height);
    state.frame = meta;
    if (meta) $("age").textContent = meta.age_ms === null ? "? (clocks differ)" : Math.round(meta.age_ms + state.rttMs / 2);
    state.frames += 1;
    const now = performance.now();
    if (now - state.fpsAt > 1000) { $("fps").textContent = (1000 * state.frames / (now - state.fpsAt)).toFixed(1); state.frames = 0; state.fpsAt = now; }
  });
}

function polygon(points, colour, width) {
  if (!points.length) return;
  octx.strokeStyle = colour; octx.lineWidth = width; octx.beginPath();
  points.forEach(([x, y], i) => (i ? octx.lineTo(x, y) : octx.moveTo(x, y)));
  octx.closePath(); octx.stroke();
}

function drawOverlay() {
  octx.clearRect(0, 0, overlay.width, overlay.height);
  polygon(state.track, "#0cf", 2);
  polygon(state.outline, "#0f0", 3);
  if (state.stroke && state.stroke.length > 1) {
    octx.strokeStyle = "#ff0"; octx.lineWidth = 2; octx.beginPath();
    state.stroke.forEach(([x, y], i) => (i ? octx.lineTo(x, y) : octx.moveTo(x, y))); octx.stroke();
  }
}

function tool() { return document.querySelector("input[name=tool]:checked").value; }
function at(ev) { const r = overlay.getBoundingClientRect(); return [ev.clientX - r.left, ev.clientY - r.top]; }
function frameRef() { const f = state.frame; return f && { camera_id: f.camera_id, sequence: f.sequence, stamp_ns: f.stamp_ns }; }

function prompt(fields) {
  const frame = frameRef();
  if (!frame) { showError("no video yet"); return; }
  showError("");
  state.clickAt = performance.now();
  send({ type: "prompt", frame, ...fields });
}

overlay.addEventListener("contextmenu", (ev) => ev.preventDefault());
overlay.addEventListener("mousedown", (ev) => {
  const p = at(ev);
  if (tool() === "box") state.dragFrom = p;
  if (tool() === "draw") { state.stroke = [p]; }
});
overlay.addEventListener("mousemove", (ev) => { if (state.stroke) { state.stroke.push(at(ev)); drawOverlay(); } });
overlay.addEventListener("mouseup", (ev) => {
  const [x, y] = at(ev);
  const positive = !(ev.button === 2 || ev.shiftKey);
  if (tool() === "click") prompt({ points: [{ x, y, positive }] });
  else if (tool() === "box" && state.dragFrom) {
    const [x0, y0] = state.dragFrom; state.dragFrom = null;
    prompt({ box: [Math.min(x0, x), Math.min(y0, y), Math.max(x0, x), Math.max(y0, y)] });
  } else if (tool() === "draw" && state.stroke) {
    const points = state.stroke; state.stroke = null;
    if (points.length > 1) prompt({ strokes: [{ kind: "lasso", points, positive }] });
  }
});
$("textform").addEventListener("submit", (ev) => { ev.preventDefault(); prompt({ text: $("text").value }); });
$("confirm").onclick = () => send({ type: "confirm", profile: $("profile").value });
$("cancel").onclick = () => send({ type: "cancel" });
$("stop").onclick = () => send({ type: "stop" });
$("askyes").onclick = () => send({ type: "confirm", prompt_id: state.askId });
$("take").onclick = () => {
  if (state.operator === state.me) { send({ type: "release_control" }); return; }
  if (state.operator && !confirm(`Take control over from viewer ${state.operator}?`)) return;
  send({ type: "take_control", force: Boolean(state.operator) });
};

function renderPhases() {
  $("phases").innerHTML = "";
  for (const p of state.phases) {
    const li = document.createElement("li");
    li.textContent = p.phase + (p.detail ? `: ${p.detail}` : "") + (p.distance_mm != null ? ` (${p.distance_mm} mm)` : "");
    li.dataset.phase = p.phase;
    $("phases").appendChild(li);
  }
}

function renderHealth(services) {
  const rows = Object.entries(services).sort();
  $("health").innerHTML = rows.map(([name, h]) => `<tr><td>${name}</td><td class="${h.state}">${h.state}</td><td>${h.detail || ""}</td></tr>`).join("");
}

function drawMap(m) {
  if (!m.png) return;
  const img = new Image();
  img.onload = () => {
    const c = $("map"), ctx = c.getContext("2d"), s = Math.min(c.width / img.width, c.height / img.height);
    ctx.clearRect(0, 0, c.width, c.height);
    ctx.drawImage(img, 0, 0, img.width * s, img.height * s);
    const px = ([x, y]) => [(x - m.origin[0]) / m.resolution_m * s, (m.height - (y - m.origin[1]) / m.resolution_m) * s];
    if (m.path.length > 1) { ctx.strokeStyle = "#c00"; ctx.beginPath(); m.path.forEach((p, i) => { const [u, v] = px(p); i ? ctx.lineTo(u, v) : ctx.moveTo(u, v); }); ctx.stroke(); }
    if (m.pose) { const [u, v] = px([m.pose.x_m, m.pose.y_m]); ctx.fillStyle = "#06f"; ctx.beginPath(); ctx.arc(u, v, 4, 0, 7); ctx.fill();
                  ctx.strokeStyle = "#06f"; ctx.beginPath(); ctx.moveTo(u, v); ctx.lineTo(u + 10 * Math.cos(m.pose.yaw_rad), v - 10 * Math.sin(m.pose.yaw_rad)); ctx.stroke(); }
    if (m.target) { const [u, v] = px(m.target); ctx.strokeStyle = "#0a0"; ctx.lineWidth = 2; ctx.beginPath(); ctx.arc(u, v, 5, 0, 7); ctx.stroke(); ctx.lineWidth = 1; }
  };
  img.src = m.png;
}

// push-to-talk: the microphone at 16 kHz, int16, sent while the button is held
async function startTalking() {
  try {
    if (!state.audio) {
      const stream = await navigator.mediaDevices.getUserMedia({ audio: { channelCount: 1, echoCancellation: true, noiseSuppression: true } });
      const ctx = new AudioContext({ sampleRate: 16000 });
      const source = ctx.createMediaStreamSource(stream);
      const node = ctx.createScriptProcessor(2048, 1, 1);
      node.onaudioprocess = (ev) => {
        if (!state.talking) return;
        const x = ev.inputBuffer.getChannelData(0), out = new Int16Array(x.length);
        for (let i = 0; i < x.length; i++) out[i] = Math.max(-32768, Math.min(32767, x[i] * 32768));
        if (state.ws && state.ws.readyState === 1) state.ws.send(out.buffer);
      };
      source.connect(node); node.connect(ctx.destination);
      state.audio = ctx;
    }
    state.talking = true; $("ptt").classList.add("on");
    send({ type: "ptt", down: true });
  } catch (e) { showError(`no microphone: ${e.message} (the page needs https or localhost)`); }
}
function stopTalking() { if (!state.talking) return; state.talking = false; $("ptt").classList.remove("on"); send({ type: "ptt", down: false }); }
$("ptt").addEventListener("mousedown", startTalking);
$("ptt").addEventListener("mouseup", stopTalking);
$("ptt").addEventListener("mouseleave", stopTalking);

setInterval(() => send({ type: "ping", t: performance.now() }), 2000);
connect();
