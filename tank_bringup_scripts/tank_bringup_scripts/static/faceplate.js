// The tank's faceplate: the Foxglove WebSocket protocol (foxglove.sdk.v1) to the live server,
// CDR decoded here (the few ROS 2 types the page shows), no library. See docs/live.md.
"use strict";

const TREND_SECONDS = 600;
const STALE_SAMPLES = 3; // no level for this many sample times (wall): the stack is gone
const RECONNECT_MS = 1000;
const $ = (id) => document.getElementById(id);

let config = null;
let ws = null;
let channels = new Map(); // channel id -> channel
let subscriptions = new Map(); // subscription id -> topic
let setpointChannel = null;
let requestCount = 0;
let lastData = 0; // performance.now() of the last level
const trend = []; // {t, level, reference, estimate, flow}
const alarms = new Map(); // name -> {level, message}
let current = { t: NaN, level: NaN, reference: NaN, estimate: NaN, flow: NaN, mode: "" };

// -- CDR (little endian, XCDR1 as rclpy serializes) -------------------------------------------
class CdrReader {
  constructor(buffer) { this.view = new DataView(buffer); this.offset = 4; }
  align(n) { const rel = this.offset - 4; this.offset += (n - (rel % n)) % n; }
  uint8() { return this.view.getUint8(this.offset++); }
  int32() { this.align(4); const v = this.view.getInt32(this.offset, true); this.offset += 4; return v; }
  uint32() { this.align(4); const v = this.view.getUint32(this.offset, true); this.offset += 4; return v; }
  float64() { this.align(8); const v = this.view.getFloat64(this.offset, true); this.offset += 8; return v; }
  string() {
    const n = this.uint32();
    const bytes = new Uint8Array(this.view.buffer, this.view.byteOffset + this.offset, Math.max(n - 1, 0));
    this.offset += n;
    return new TextDecoder().decode(bytes);
  }
}

function float64Cdr(value) {
  const buffer = new ArrayBuffer(12);
  const view = new DataView(buffer);
  view.setUint8(1, 1); // encapsulation: CDR little endian
  view.setFloat64(4, value, true);
  return new Uint8Array(buffer);
}

function decodeDiagnostics(buffer) {
  const r = new CdrReader(buffer);
  r.int32(); r.uint32(); r.string(); // header
  const statuses = [];
  for (let i = 0, n = r.uint32(); i < n; i++) {
    const s = { level: r.uint8(), name: r.string(), message: r.string(), hardware_id: r.string(), values: {} };
    for (let j = 0, m = r.uint32(); j < m; j++) { const k = r.string(); s.values[k] = r.string(); }
    statuses.push(s);
  }
  return statuses;
}

// -- the protocol -----------------------------------------------------------------------------
const ns = () => $("tank").value;
const topics = () => ({
  level: `${ns()}/level`, estimate: `${ns()}/level_estimate`, flow: `${ns()}/applied_inlet_flow`,
  mode: `${ns()}/controller_mode`, diagnostics: "/diagnostics",
});

function send(message) {
  if (ws && ws.readyState === WebSocket.OPEN) ws.send(JSON.stringify(message));
}

function connect() {
  ws = new WebSocket(config.url, ["foxglove.sdk.v1"]);
  ws.binaryType = "arraybuffer";
  ws.onopen = () => setState("connection", true, "connected");
  ws.onclose = () => {
    setState("connection", false, "disconnected — reconnecting");
    channels = new Map(); subscriptions = new Map(); setpointChannel = null;
    setTimeout(connect, RECONNECT_MS);
  };
  ws.onmessage = (event) => (typeof event.data === "string" ? onJson(JSON.parse(event.data)) : onBinary(event.data));
}

function onJson(message) {
  if (message.op === "advertise") {
    for (const c of message.channels) channels.set(c.id, c);
    subscribe();
  } else if (message.op === "unadvertise") {
    for (const id of message.channelIds) channels.delete(id);
  } else if (message.op === "status") {
    alarms.set(`server:${message.id || ""}`, { level: message.level >= 2 ? 2 : 1, message: message.message });
    showAlarms();
  } else if (message.op === "parameterValues") {
    const text = message.parameters.map((p) => `${p.name} = ${p.value}`).join(", ");
    $("last-answer").textContent = text ? `controller: ${text}` : "";
    for (const p of message.parameters) {
      if (p.name === `${ns()}/controller.mode`) $("mode-select").value = p.value;
    }
  } else if (message.op === "serverInfo") {
    const control = message.capabilities.includes("clientPublish") && message.capabilities.includes("parameters");
    $("control-state").textContent = control ? "control allowed" : "view only (the server was started without --allow-control)";
    for (const el of document.querySelectorAll(".controls input, .controls button, .controls select")) el.disabled = !control;
    if (control) send({ op: "getParameters", parameterNames: [`${ns()}/controller.mode`], id: "initial" });
  }
}

function subscribe() {
  const wanted = new Set(Object.values(topics()));
  const have = new Set(subscriptions.values());
  const list = [];
  for (const c of channels.values()) {
    if (wanted.has(c.topic) && !have.has(c.topic)) { subscriptions.set(c.id, c.topic); list.push({ id: c.id, channelId: c.id }); }
  }
  if (list.length) send({ op: "subscribe", subscriptions: list });
}

function onBinary(buffer) {
  const view = new DataView(buffer);
  if (view.getUint8(0) !== 1) return; // time broadcasts: the messages carry their own log time
  const topic = subscriptions.get(view.getUint32(1, true));
  const t = Number(view.getBigUint64(5, true)) / 1e9;
  const payload = buffer.slice(13);
  const names = topics();
  if (topic === names.level) {
    current.level = new CdrReader(payload).float64(); current.t = t; lastData = performance.now();
    trend.push({ t, level: current.level, reference: current.reference, estimate: current.estimate, flow: current.flow });
    while (trend.length && trend[0].t < t - TREND_SECONDS) trend.shift();
  } else if (topic === names.estimate) {
    current.estimate = new CdrReader(payload).float64();
  } else if (topic === names.flow) {
    current.flow = new CdrReader(payload).float64();
  } else if (topic === names.mode) {
    current.mode = new CdrReader(payload).string();
    if (document.activeElement !== $("mode-select")) $("mode-select").value = current.mode;
  } else if (topic === names.diagnostics) {
    onDiagnostics(decodeDiagnostics(payload));
  }
  render();
}

function onDiagnostics(statuses) {
  for (const s of statuses) {
    if (s.name === `${ns()}/controller` && s.values.reference_m !== undefined) {
      current.reference = parseFloat(s.values.reference_m);
    }
    if (!s.name.startsWith(ns()) && s.name !== "/live") continue;
    if (s.level >= 1) alarms.set(s.name, { level: s.level, message: s.message });
    else alarms.delete(s.name);
  }
  showAlarms();
}

// -- the page ---------------------------------------------------------------------------------
function setState(id, ok, text) {
  const el = $(id);
  el.textContent = text;
  el.className = `state ${ok ? "ok" : "bad"}`;
}

function showAlarms() {
  const box = $("alarms");
  box.replaceChildren(...[...alarms.entries()].map(([name, a]) => {
    const div = document.createElement("div");
    div.className = a.level >= 2 ? "error" : "warn";
    div.textContent = `${name}: ${a.message}`;
    return div;
  }));
}

const fmt = (v, digits) => (Number.isFinite(v) ? v.toFixed(digits) : "–");

function render() {
  $("level").textContent = fmt(current.level, 4);
  $("level").dataset.level = String(current.level);
  $("level").dataset.time = String(current.t);
  $("reference").textContent = fmt(current.reference, 3);
  $("estimate").textContent = fmt(current.estimate, 4);
  $("flow").textContent = fmt(current.flow, 4);
  $("flow").dataset.flow = String(current.flow);
  $("mode").textContent = current.mode || "–";
  $("time").textContent = fmt(current.t, 1);
  drawCone();
  drawTrend();
}

function drawCone() {
  const svg = $("cone");
  const H = config.height, R = Math.max(config.radius_top, config.radius_bottom);
  const scale = Math.min(280 / H, 110 / R);
  const x0 = 120, y0 = 300;
  const radius = (h) => config.radius_bottom + (config.radius_top - config.radius_bottom) * h / H;
  const outline = (h) => [[x0 - radius(0) * scale, y0], [x0 + radius(0) * scale, y0],
    [x0 + radius(h) * scale, y0 - h * scale], [x0 - radius(h) * scale, y0 - h * scale]];
  const points = (ps) => ps.map((p) => p.join(",")).join(" ");
  const level = Math.min(Math.max(current.level, 0), H);
  const ref = current.reference;
  let html = `<polygon points="${points(outline(H))}" fill="#eceff1" stroke="#37474f" stroke-width="2"/>`;
  if (Number.isFinite(level)) html += `<polygon id="water" points="${points(outline(level))}" fill="#42a5f5"/>`;
  if (Number.isFinite(ref)) {
    const y = y0 - ref * scale;
    html += `<line x1="${x0 - radius(ref) * scale - 10}" x2="${x0 + radius(ref) * scale + 10}" y1="${y}" y2="${y}" stroke="#2e7d32" stroke-width="2" stroke-dasharray="6 3"/>`;
  }
  html += `<text x="4" y="${y0}" font-size="11">0 m</text><text x="4" y="${y0 - H * scale + 10}" font-size="11">${H} m</text>`;
  svg.innerHTML = html;
}

function drawTrend() {
  const canvas = $("trend"), g = canvas.getContext("2d");
  const W = canvas.width, Hc = canvas.height, left = 48, right = 56, top = 10, bottom = 24;
  g.clearRect(0, 0, W, Hc);
  const tEnd = Number.isFinite(current.t) ? current.t : 0, tStart = tEnd - TREND_SECONDS;
  const x = (t) => left + (t - tStart) / TREND_SECONDS * (W - left - right);
  const yLevel = (h) => top + (1 - h / config.height) * (Hc - top - bottom);
  const yFlow = (q) => top + (1 - (q - config.q_min) / (config.q_max - config.q_min)) * (Hc - top - bottom);
  g.strokeStyle = "#ccc"; g.strokeRect(left, top, W - left - right, Hc - top - bottom);
  g.fillStyle = "#333"; g.font = "11px sans-serif";
  for (const h of [0, config.height / 2, config.height]) g.fillText(`${h} m`, 4, yLevel(h) + 4);
  for (const q of [config.q_min, config.q_max]) g.fillText(`${q}`, W - right + 4, yFlow(q) + 4);
  g.fillText(`${fmt(tStart, 0)} s`, left, Hc - 6); g.fillText(`${fmt(tEnd, 0)} s`, W - right - 40, Hc - 6);
  const limit = (y) => { g.strokeStyle = "#c62828"; g.setLineDash([4, 4]); g.beginPath(); g.moveTo(left, y); g.lineTo(W - right, y); g.stroke(); g.setLineDash([]); };
  limit(yLevel(config.level_min)); limit(yLevel(config.level_max)); limit(yFlow(config.q_min)); limit(yFlow(config.q_max));
  const line = (key, y, color) => {
    g.strokeStyle = color; g.lineWidth = 2; g.beginPath();
    let started = false;
    for (const p of trend) {
      if (!Number.isFinite(p[key])) { started = false; continue; }
      if (started) g.lineTo(x(p.t), y(p[key])); else { g.moveTo(x(p.t), y(p[key])); started = true; }
    }
    g.stroke(); g.lineWidth = 1;
  };
  line("reference", yLevel, "#2e7d32"); line("estimate", yLevel, "#8e24aa");
  line("level", yLevel, "#1565c0"); line("flow", yFlow, "#ef6c00");
}

// -- the operator's commands --------------------------------------------------------------------
function setParameter(name, value) {
  send({ op: "setParameters", parameters: [{ name: `${ns()}/controller.${name}`, value }], id: `set${++requestCount}` });
}

$("setpoint-form").addEventListener("submit", (event) => {
  event.preventDefault();
  const value = parseFloat($("setpoint").value);
  if (setpointChannel === null) {
    setpointChannel = 1;
    send({ op: "advertise", channels: [{ id: setpointChannel, topic: `${ns()}/setpoint`, encoding: "cdr", schemaName: "std_msgs/msg/Float64" }] });
  }
  const header = new Uint8Array(5);
  new DataView(header.buffer).setUint8(0, 1);
  new DataView(header.buffer).setUint32(1, setpointChannel, true);
  const payload = float64Cdr(value);
  const frame = new Uint8Array(header.length + payload.length);
  frame.set(header); frame.set(payload, header.length);
  ws.send(frame);
  $("last-answer").textContent = `setpoint ${value} m sent`;
});

$("mode-select").addEventListener("change", () => setParameter("mode", $("mode-select").value));

$("manual-form").addEventListener("submit", (event) => {
  event.preventDefault();
  setParameter("manual_flow", parseFloat($("manual-flow").value));
});

$("tank").addEventListener("change", () => {
  trend.length = 0; alarms.clear(); current = { t: NaN, level: NaN, reference: NaN, estimate: NaN, flow: NaN, mode: "" };
  if (ws) ws.close();
});

setInterval(() => {
  const fresh = performance.now() - lastData < STALE_SAMPLES * config.sample_time * 1000;
  setState("data-state", fresh, fresh ? "data live" : "no data — the stack is gone or not started");
}, 500);

fetch("config.json").then((r) => r.json()).then((c) => {
  config = c;
  for (const name of c.namespaces) $("tank").add(new Option(name, name));
  $("setpoint").min = c.level_min; $("setpoint").max = c.level_max;
  $("manual-flow").min = c.q_min; $("manual-flow").max = c.q_max;
  render();
  connect();
});
