// The live page: JSON-RPC 2.0 over the daemon's WebSocket (/ws), a small canvas 3D view
// (no library, nothing fetched from elsewhere) and per-axis bars. docs/daemon.md.
//
// How it works: one WebSocket; requests carry an id and resolve a promise with their reply;
// "telemetry" notifications (subscribe at 20 Hz) feed the header and the bars; the 3D data
// (wanted surface, predicted and measured nodes, shape list) comes from the "view" request,
// polled at 5 Hz. window.foState holds what the page shows (for tests and the console).

const TELEMETRY_HZ = 20;
const VIEW_MS = 200;
const RAD2DEG = 180 / Math.PI;
// AxisStatus bits that mean trouble: FROZEN, FAULTED, SATURATED_LONG, STALE (OFF = 32 is
// normal while not enabled)
const DEGRADED_BITS = 1 | 2 | 8 | 16;
const OFF = 32;

const state = {
  connected: false, state: null, reason: "", faults: [], degraded: [], seq: 0,
  view: null, frames: 0, errors: [], lastError: null,
};
window.foState = state;

// ------------------------------------------------------------------ JSON-RPC over WebSocket
let ws = null;
let nextId = 1;
const pending = new Map();

function connect() {
  const token = new URLSearchParams(location.search).get("token");
  const proto = location.protocol === "https:" ? "wss:" : "ws:";
  const url = `${proto}//${location.host}/ws` + (token ? `?token=${encodeURIComponent(token)}` : "");
  ws = new WebSocket(url);
  ws.onopen = async () => {
    state.connected = true;
    await call("subscribe", { rate_hz: TELEMETRY_HZ });
    pollView();
  };
  ws.onmessage = (ev) => onMessage(JSON.parse(ev.data));
  ws.onclose = () => {
    state.connected = false;
    for (const { reject } of pending.values()) reject(new Error("connection closed"));
    pending.clear();
    setBadge("disconnected", "reconnecting...");
    setTimeout(connect, 1000);
  };
}

function call(method, params = {}) {
  const id = nextId++;
  return new Promise((resolve, reject) => {
    pending.set(id, { resolve, reject });
    ws.send(JSON.stringify({ jsonrpc: "2.0", method, params, id }));
  });
}

function onMessage(msg) {
  if ("id" in msg && msg.id !== null && pending.has(msg.id)) {
    const { resolve } = pending.get(msg.id);
    pending.delete(msg.id);
    resolve(msg);
    return;
  }
  if (msg.error) {
    state.lastError = msg.error;
    return;
  }
  if (msg.method === "telemetry") onTelemetry(msg.params);
}

async function request(method, params = {}) {
  const reply = await call(method, params);
  const out = document.getElementById("message");
  if (reply.error) {
    state.lastError = reply.error;
    out.textContent = `${method}: ${reply.error.data ? reply.error.data.code : reply.error.code}: ${reply.error.message}`;
  } else {
    out.textContent = "";
  }
  return reply;
}

// ------------------------------------------------------------------ telemetry: header and bars
function setBadge(text, reason) {
  const badge = document.getElementById("state");
  badge.textContent = text;
  badge.className = `badge ${text}`;
  document.getElementById("reason").textContent = reason || "";
}

function onTelemetry(p) {
  const d = p.data || {};
  state.seq = p.seq;
  state.state = d.state;
  state.reason = d.reason || "";
  state.faults = d.fault_names || [];
  const axes = d.axes;
  state.degraded = [];
  if (axes) {
    const enabled = d.state === "enabled";
    axes.verdict.forEach((v, i) => {
      const bits = axes.status[i];
      if (v !== "ok" || bits & DEGRADED_BITS || (enabled && bits & OFF)) state.degraded.push(i);
    });
    drawBars("tension", axes.tension, 1, "#4a7ab8");
    drawBars("error", axes.error, RAD2DEG, "#c06030");
  }
  setBadge(d.state || "?", state.reason);
  document.getElementById("faults").textContent = `faults: ${state.faults.join(", ") || "none"}`;
  document.getElementById("degraded").textContent =
    `degraded axes: ${state.degraded.length ? state.degraded.join(", ") : "none"}`;
  const hz = typeof d.loop_hz === "number" ? d.loop_hz.toFixed(1) : "-";
  document.getElementById("loop").textContent = `loop: ${hz} Hz, cycle ${d.cycle ?? "-"}`;
}

function drawBars(id, values, scale, color) {
  const c = document.getElementById(id);
  const g = c.getContext("2d");
  g.clearRect(0, 0, c.width, c.height);
  const v = values.map((x) => (x === null ? 0 : x * scale));
  const span = Math.max(1e-9, ...v.map(Math.abs));
  const mid = v.some((x) => x < 0) ? c.height / 2 : c.height - 14;
  const h = v.some((x) => x < 0) ? c.height / 2 - 14 : c.height - 20;
  const w = c.width / v.length;
  g.fillStyle = color;
  v.forEach((x, i) => g.fillRect(i * w + 2, mid, w - 4, -h * x / span));
  g.fillStyle = "#444";
  g.font = "10px sans-serif";
  v.forEach((_, i) => g.fillText(String(i), i * w + 4, c.height - 2));
  g.fillText(`max ${span.toFixed(3)}`, 4, 10);
  g.strokeStyle = "#999";
  g.beginPath(); g.moveTo(0, mid); g.lineTo(c.width, mid); g.stroke();
}

// ------------------------------------------------------------------ 3D view (canvas)
const cam = { yaw: 0.6, pitch: 0.55, zoom: 1.0 };

async function pollView() {
  if (!state.connected) return;
  try {
    const reply = await call("view");
    if (reply.result) {
      state.view = reply.result;
      updateShapes(reply.result.shapes);
      document.getElementById("target").textContent =
        reply.result.target ? `target: ${reply.result.target} (${reply.result.motion})` : "";
      drawView();
    }
  } catch (e) { /* reconnecting */ }
  setTimeout(pollView, VIEW_MS);
}

function updateShapes(names) {
  const sel = document.getElementById("shapes");
  if (sel.options.length === names.length) return;
  sel.innerHTML = "";
  for (const n of names) sel.add(new Option(n, n));
}

function project(p, center, scale, c) {
  const x = p[0] - center[0], y = p[1] - center[1], z = p[2] - center[2];
  const cy = Math.cos(cam.yaw), sy = Math.sin(cam.yaw);
  const cp = Math.cos(cam.pitch), sp = Math.sin(cam.pitch);
  const x1 = cy * x - sy * y, y1 = sy * x + cy * y;          // yaw about z
  const y2 = cp * y1 - sp * z, z2 = sp * y1 + cp * z;        // pitch about x
  return [c.width / 2 + scale * x1, c.height / 2 - scale * z2, y2];
}

function meshEdges(nodes) {
  // neighbours in the 3x3 mesh: pairs closer than 1.3 x the shortest node spacing
  let dmin = Infinity;
  const dist = (a, b) => Math.hypot(a[0] - b[0], a[1] - b[1], a[2] - b[2]);
  for (let i = 0; i < nodes.length; i++)
    for (let j = i + 1; j < nodes.length; j++) dmin = Math.min(dmin, dist(nodes[i], nodes[j]));
  const edges = [];
  for (let i = 0; i < nodes.length; i++)
    for (let j = i + 1; j < nodes.length; j++)
      if (dist(nodes[i], nodes[j]) < 1.3 * dmin) edges.push([i, j]);
  return edges;
}

function drawView() {
  const c = document.getElementById("view");
  const g = c.getContext("2d");
  g.clearRect(0, 0, c.width, c.height);
  const v = state.view;
  const ref = v && (v.predicted || v.measured);
  if (!ref) {
    g.fillStyle = "#888";
    g.fillText("no pose yet (enable and choose a shape)", 20, 30);
    state.frames++;
    return;
  }
  const center = [0, 1, 2].map((k) => ref.reduce((s, p) => s + p[k], 0) / ref.length);
  const extent = Math.max(...ref.map((p) => Math.hypot(p[0] - center[0], p[1] - center[1])), 1e-3);
  const scale = cam.zoom * 0.38 * Math.min(c.width, c.height) / extent;
  const P = (p) => project(p, center, scale, c);
  if (v.surface) {
    const { x, y, z } = v.surface;
    g.strokeStyle = "#9aa3ad";
    g.lineWidth = 1;
    for (let i = 0; i < y.length; i++) {
      g.beginPath();
      for (let j = 0; j < x.length; j++) {
        const q = P([x[j], y[i], z[i][j]]);
        j ? g.lineTo(q[0], q[1]) : g.moveTo(q[0], q[1]);
      }
      g.stroke();
    }
    for (let j = 0; j < x.length; j++) {
      g.beginPath();
      for (let i = 0; i < y.length; i++) {
        const q = P([x[j], y[i], z[i][j]]);
        i ? g.lineTo(q[0], q[1]) : g.moveTo(q[0], q[1]);
      }
      g.stroke();
    }
  }
  const drawPose = (nodes, color, width, dash) => {
    if (!nodes) return;
    const pts = nodes.map(P);
    g.strokeStyle = color;
    g.lineWidth = width;
    g.setLineDash(dash);
    for (const [i, j] of meshEdges(nodes)) {
      g.beginPath(); g.moveTo(pts[i][0], pts[i][1]); g.lineTo(pts[j][0], pts[j][1]); g.stroke();
    }
    g.setLineDash([]);
    g.fillStyle = color;
    for (const q of pts) { g.beginPath(); g.arc(q[0], q[1], width + 2, 0, 2 * Math.PI); g.fill(); }
  };
  // measured under predicted: both stay visible where they coincide
  drawPose(v.measured, "#e07010", 5, []);
  drawPose(v.predicted, "#2060d0", 2, [8, 5]);
  state.frames++;
}

function orbit() {
  const c = document.getElementById("view");
  let drag = null;
  c.addEventListener("pointerdown", (e) => { drag = [e.clientX, e.clientY]; c.setPointerCapture(e.pointerId); });
  c.addEventListener("pointerup", () => { drag = null; });
  c.addEventListener("pointermove", (e) => {
    if (!drag) return;
    cam.yaw += (e.clientX - drag[0]) * 0.01;
    cam.pitch = Math.max(-1.5, Math.min(1.5, cam.pitch + (e.clientY - drag[1]) * 0.01));
    drag = [e.clientX, e.clientY];
    drawView();
  });
  c.addEventListener("wheel", (e) => {
    e.preventDefault();
    cam.zoom = Math.max(0.2, Math.min(5, cam.zoom * (e.deltaY < 0 ? 1.1 : 1 / 1.1)));
    drawView();
  }, { passive: false });
}

// ------------------------------------------------------------------ buttons
function buttons() {
  // e-stop: one click, no ownership needed (the daemon never owns stopping)
  document.getElementById("estop").addEventListener("click", () => request("estop"));
  document.getElementById("enable").addEventListener("click", () => request("enable"));
  document.getElementById("disable").addEventListener("click", () => request("disable"));
  document.getElementById("clear").addEventListener("click", () => request("clear-fault"));
  document.getElementById("goto").addEventListener("click", () => {
    const shape = document.getElementById("shapes").value;
    if (shape) request("goto-shape", { shape, takeover: true });
  });
}

window.addEventListener("error", (e) => state.errors.push(String(e.message)));
orbit();
buttons();
connect();
