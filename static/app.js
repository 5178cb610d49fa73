/* MPC Lab dashboard. Plain JavaScript, no build step, no CDN.
 *
 * One live simulation per server: this page reads it over a WebSocket (/api/stream:
 * increments at 20 Hz, state at 4 Hz, the configuration when it changes) and changes it
 * through the HTTP API. Units: SI from the API's state (m, rad); degrees at the edges.
 * Plots grow with Plotly.extendTraces over a rolling window, never a full redraw.
 */
"use strict";

const CHANNELS = ["x", "y", "z", "roll", "pitch", "yaw"];
const COST_TERMS = ["J_y", "J_u", "J_du", "J_eps"];
const COLORS = ["#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#17becf"];
const CTRL_COLORS = { lmpc: "#d62728", ampc: "#1f77b4", nmpc: "#2ca02c" };
const WINDOW_S = 10;          // rolling plot window [s] of simulated time
const DECIMATE = 4;           // the stream sends every 4th control sample (25 Hz)
const PLOT_HZ = 10;           // plot updates per second (each extends every plot once)
const MAX_POINTS = Math.round(WINDOW_S * 100 / DECIMATE);
const DEG = 180 / Math.PI;

const el = (id) => document.getElementById(id);
const stats = { extendCalls: 0, extendMs: 0, flushes: 0, flushTimes: [], plotUpdates: {}, messages: 0, samples: 0, stateMessages: 0 };
window.__mpclab = stats; // read by the browser tests (plot update rate)

let config = null;       // the configuration as GET /api/config gives it
let lastState = null;
let ws = null;
let plotsReady = false;

// ------------------------------------------------------------------ helpers
function fmt(v, digits = 3) {
  if (v === null || v === undefined || Number.isNaN(v)) return "n/a";
  const a = Math.abs(v);
  if (a >= 1e5) return v.toExponential(2);
  return Number(v).toFixed(digits);
}
function wrapDeg(a) { return 180 - ((((180 - a) % 360) + 360) % 360); }
function showMessage(text, kind = "error", ms = null) {
  const box = el("messages");
  box.className = kind === "info" ? "info" : "";
  box.textContent = text;
  clearTimeout(showMessage.timer);
  showMessage.timer = setTimeout(() => { box.textContent = ""; }, ms || (kind === "info" ? 2500 : 9000));
}
function describe422(body) {
  if (!body || !Array.isArray(body.detail)) return body && body.detail ? String(body.detail) : "rejected";
  return body.detail.map((d) => `${d.field}: ${d.msg}${d.allowed ? ` (allowed: ${d.allowed})` : ""}`).join("; ");
}
async function api(method, path, body) {
  const opts = { method, headers: {} };
  if (body !== undefined) { opts.headers["Content-Type"] = "application/json"; opts.body = JSON.stringify(body); }
  const res = await fetch(path, opts);
  let data = null;
  try { data = await res.json(); } catch (e) { data = null; }
  if (!res.ok) {
    const err = new Error(res.status === 422 ? describe422(data) : `${res.status} ${res.statusText}`);
    err.status = res.status; err.body = data;
    throw err;
  }
  return data;
}
function setPath(obj, path, value) {
  const keys = path.split(".");
  let o = obj;
  keys.slice(0, -1).forEach((k) => { o[k] = o[k] || {}; o = o[k]; });
  o[keys[keys.length - 1]] = value;
  return obj;
}
function getPath(obj, path) {
  return path.split(".").reduce((o, k) => (o == null ? undefined : o[k]), obj);
}

// ------------------------------------------------------------------ controls
function buildVectorInputs() {
  document.querySelectorAll("[data-vector]").forEach((box) => {
    const n = Number(box.dataset.n);
    const names = box.dataset.names ? box.dataset.names.split(",") : null;
    const field = box.dataset.vector;
    for (let i = 0; i < n; i++) {
      const label = document.createElement("label");
      label.textContent = names ? names[i] : `q${i + 1}`;
      const input = document.createElement("input");
      input.type = "number"; input.step = "any";
      input.name = `${field}[${i}]`;
      input.id = `${field.replace(/\./g, "-")}-${i}`;
      input.dataset.vfield = field; input.dataset.index = String(i);
      label.appendChild(input);
      box.appendChild(label);
    }
  });
}

async function applyChange(body, inputs) {
  inputs.forEach((i) => i.classList.remove("invalid"));
  // New horizons build a new QP function (compiled to C once, then cached): say so if slow.
  const slow = setTimeout(() => showMessage("building the controller for these settings " +
    "(the first use of new horizons compiles it, which can take a minute); the arm keeps running…", "info", 300000), 800);
  try {
    config = await api("PUT", "/api/config", body);
    renderConfig(true);
    showMessage("applied", "info");
  } catch (e) {
    inputs.forEach((i) => i.classList.add("invalid"));
    showMessage(e.message);
    renderConfig(true);
  } finally {
    clearTimeout(slow);
  }
}

function wireControls() {
  document.querySelectorAll("[data-field]").forEach((input) => {
    input.addEventListener("change", () => {
      const field = input.dataset.field;
      let value = input.value;
      if (input.type === "number") {
        value = input.dataset.type === "int" ? parseInt(value, 10) : parseFloat(value);
        if (!Number.isFinite(value)) { input.classList.add("invalid"); showMessage(`${field}: not a number`); return; }
      }
      if (field === "controller") {
        input.classList.remove("invalid");
        api("POST", "/api/controller", { name: value })
          .then((c) => { config = c; renderConfig(true); showMessage(`controller: ${value.toUpperCase()}`, "info"); })
          .catch((e) => showMessage(e.message));
        return;
      }
      applyChange(setPath({}, field, value), [input]);
    });
  });
  document.querySelectorAll("[data-vfield]").forEach((input) => {
    input.addEventListener("change", () => {
      const field = input.dataset.vfield;
      const inputs = Array.from(document.querySelectorAll(`[data-vfield="${field}"]`));
      const values = inputs.map((i) => parseFloat(i.value));
      if (!values.every(Number.isFinite)) { input.classList.add("invalid"); showMessage(`${field}: every value must be a number`); return; }
      applyChange(setPath({}, field, values), inputs);
    });
  });
  document.querySelectorAll("[data-scene]").forEach((box) => {
    box.addEventListener("change", () => {
      api("PUT", "/api/scene", { [box.dataset.scene]: box.checked }).catch((e) => showMessage(e.message));
    });
  });
  el("btn-pause").addEventListener("click", () => {
    const paused = lastState && lastState.paused;
    api("POST", paused ? "/api/resume" : "/api/pause").then(renderState).catch((e) => showMessage(e.message));
  });
  el("btn-reset").addEventListener("click", () => {
    api("POST", "/api/reset").then(renderState).catch((e) => showMessage(e.message));
  });
  el("speed").addEventListener("change", () => {
    api("POST", "/api/speed", { mode: el("speed").value }).then(renderState).catch((e) => showMessage(e.message));
  });
  el("preset-paper").addEventListener("click", () => {
    api("POST", "/api/preset", { name: "paper" }).then((c) => { config = c; renderConfig(true); showMessage("paper defaults loaded", "info"); })
      .catch((e) => showMessage(e.message));
  });
  el("preset-standard").addEventListener("click", () => {
    api("POST", "/api/preset", { name: "standard" }).then((c) => { config = c; renderConfig(true); showMessage("standard scenario from t = 0", "info"); })
      .catch((e) => showMessage(e.message));
  });
  el("btn-target").addEventListener("click", setTargetFromFields);
  document.querySelectorAll("#target-fields input").forEach((i) => {
    i.addEventListener("keydown", (ev) => { if (ev.key === "Enter") setTargetFromFields(); });
  });
  el("btn-compare").addEventListener("click", startCompare);
  el("export-compare").addEventListener("change", updateExportLinks);
}

function setTargetFromFields() {
  const body = {};
  const inputs = Array.from(document.querySelectorAll("#target-fields input"));
  for (const i of inputs) {
    const v = parseFloat(i.value);
    if (!Number.isFinite(v)) { i.classList.add("invalid"); showMessage(`${i.name}: not a number`); return; }
    body[i.name] = v;
  }
  inputs.forEach((i) => i.classList.remove("invalid"));
  api("POST", "/api/target", body).then((s) => { renderState(s); showMessage("target set", "info"); })
    .catch((e) => {
      if (e.body && Array.isArray(e.body.detail)) {
        e.body.detail.forEach((d) => {
          const f = inputs.find((i) => i.name === d.field || i.name === `${d.field}_m` || i.name === `${d.field}_deg`);
          if (f) f.classList.add("invalid");
        });
      }
      showMessage(e.message);
    });
}

function renderConfig(force = false) {
  if (!config) return;
  const active = document.activeElement;
  document.querySelectorAll("[data-field]").forEach((input) => {
    if (input === active && !force) return;
    const v = getPath(config, input.dataset.field);
    if (v !== undefined && v !== null) input.value = String(v);
  });
  document.querySelectorAll("[data-vfield]").forEach((input) => {
    if (input === active && !force) return;
    const v = getPath(config, input.dataset.vfield);
    if (Array.isArray(v)) {
      const x = v[Number(input.dataset.index)];
      input.value = x === null || x === undefined ? "" : String(Math.round(x * 1e3) / 1e3);
    }
  });
  const perInterval = config.mpc.rate_bound_reading === "per_interval";
  el("rate-unit").textContent = perInterval ? "[deg/s per control interval]" : "[deg/s²]";
  el("rate-active").textContent = `Active reading: ${config.rate_bound_active}`;
  if (plotsReady) updateSpeedLimitLines();
}

function renderTargetFields(state) {
  const active = document.activeElement;
  const t = state.target_deg;
  ["x_m", "y_m", "z_m", "roll_deg", "pitch_deg", "yaw_deg"].forEach((name, i) => {
    const input = el(`target-${name}`);
    if (input === active || input.dataset.dirty === "1") return;
    input.value = (i < 3 ? t[i].toFixed(3) : t[i].toFixed(1));
  });
}

// ------------------------------------------------------------------ state + metrics
function renderState(s) {
  if (!s) return;
  lastState = s;
  el("st-t").textContent = `t = ${s.t.toFixed(2)} s`;
  el("st-ctrl").textContent = `${s.controller.toUpperCase()} · ${s.plant} plant`;
  el("st-run").textContent = s.paused ? "paused" : (s.speed === "fast" ? "running fast" : "running, real time");
  el("st-run").className = `chip ${s.paused ? "bad" : "good"}`;
  const L = s.loop;
  el("st-loop").textContent = `loop: ${L.late_steps} late of ${L.steps} steps, max lag ${(L.max_lag_s * 1e3).toFixed(1)} ms`;
  renderDiagnostics(s.diagnostics);
  el("st-plots").textContent = `plots ${plotRate().toFixed(1)} Hz`;
  el("st-viewers").textContent = `${s.viewers} viewer${s.viewers === 1 ? "" : "s"}`;
  el("btn-pause").textContent = s.paused ? "Resume" : "Pause";
  if (document.activeElement !== el("speed")) el("speed").value = s.speed;
  if (document.activeElement !== el("controller")) el("controller").value = s.controller;
  renderTargetFields(s);
  if (s.metrics) renderMetrics(s.metrics);
  el("move-since").textContent = `since the last set-point change at t = ${s.move_start_s.toFixed(2)} s`;
  renderCompareStatus(s.compare);
}

function renderDiagnostics(d) {
  const chip = el("st-arm");
  if (!d) return;
  const cond = d.condition_number == null ? "∞" : d.condition_number.toFixed(0);
  const parts = [];
  if (d.target && d.target.reachable === false) {
    parts.push(d.target.wrist_distance_m > d.target.max_reach_m
      ? `target unreachable (wrist ${(d.target.wrist_distance_m * 1e3).toFixed(0)} mm from the shoulder, reach ${(d.target.max_reach_m * 1e3).toFixed(0)} mm)`
      : "target unreachable within the joint ranges");
  }
  if (d.near_singular) parts.push(`near singular (Jacobian condition ${cond})`);
  chip.textContent = parts.length ? parts.join(" · ") : `arm ok (condition ${cond})`;
  chip.className = `chip ${parts.length ? "bad" : "good"}`;
}

function metricRows(ch, m) {
  const pos = ch === "x" || ch === "y" || ch === "z";
  const rmse = pos ? m.rmse_m * 1e3 : m.rmse_rad * DEG;
  return [
    ["rise 10-90 %", m.rise_time_s, "s", 3],
    ["overshoot", m.overshoot_pct, "%", 2],
    ["accuracy", m.accuracy_pct, "%", 2],
    ["RMSE", rmse, pos ? "mm" : "deg", 2],
    ["settling 2 %", m.settling_time_s, "s", 2],
    ["final error", pos ? m.final_error_mm : m.final_error_deg, pos ? "mm" : "deg", 3],
  ];
}

function renderMetrics(m) {
  const cards = el("cards");
  const parts = [];
  CHANNELS.forEach((ch) => {
    const c = m.channels[ch];
    if (!c) return;
    const pos = ch === "x" || ch === "y" || ch === "z";
    const step = pos ? `${fmt(c.step * 1e3, 1)} mm step` : `${fmt(c.step * DEG, 1)} deg step`;
    const rows = metricRows(ch, c).map(([name, v, unit, d]) =>
      `<tr><td>${name}</td><td class="v${v === null ? " na" : ""}" title="${v === null ? "not applicable: step below 1 cm / 1 deg, or not reached yet" : ""}">${fmt(v, d)} ${v === null ? "" : unit}</td></tr>`).join("");
    parts.push(`<div class="card${c.settling_time_s !== null ? " done" : ""}" data-channel="${ch}"><h3><span>${ch} [${pos ? "m" : "deg"}]</span><span class="sub">${step}</span></h3><table>${rows}</table></div>`);
  });
  const o = m.orientation;
  if (o) {
    const rows = [["initial", o.initial_error_deg, "deg", 2], ["RMSE", o.rmse_deg, "deg", 2],
      ["final error", o.final_error_deg, "deg", 3]]
      .map(([name, v, unit, d]) => `<tr><td>${name}</td><td class="v">${fmt(v, d)} ${unit}</td></tr>`).join("");
    parts.push(`<div class="card" data-channel="orientation"><h3><span>orientation</span><span class="sub">rotation angle</span></h3><table>${rows}</table></div>`);
  }
  const st = m.solve_time || {};
  const ms = (v) => (v === null || v === undefined ? null : v * 1e3);
  const solverRows = [
    ["median", ms(st.median_s), "ms", 3], ["p99", ms(st.p99_s), "ms", 3], ["max", ms(st.max_s), "ms", 3],
    ["over 10 ms", st.deadline_misses, "", 0], ["fallbacks", m.fallbacks, "", 0],
    ["failed solves", m.failed_solves, "", 0],
  ].map(([name, v, unit, d]) => `<tr><td>${name}</td><td class="v">${fmt(v, d)} ${unit}</td></tr>`).join("");
  parts.push(`<div class="card" data-channel="solver"><h3><span>controller time per step</span></h3><table>${solverRows}</table></div>`);
  cards.innerHTML = parts.join("");
}

// ------------------------------------------------------------------ plots
const PLOT_CONFIG = { displaylogo: false, responsive: true, modeBarButtonsToRemove: ["toImage"] };
// Live plots are static (no hover or zoom layers): a redraw costs about half as much. The
// comparison plot and the exported report stay interactive.
const LIVE_CONFIG = { staticPlot: true, responsive: true };
// Titles and legends are HTML beside the plots (see index.html): Plotly then redraws less
// on every update.
function baseLayout(title, ytitle, extra = {}) {
  return Object.assign({
    margin: { l: 55, r: 10, t: 8, b: 36 }, showlegend: false,
    xaxis: { title: { text: "t [s]" } }, yaxis: { title: { text: ytitle } },
    uirevision: "keep", paper_bgcolor: "#fff", plot_bgcolor: "#fafbfc",
  }, extra);
}
function drawLegend(id, traces) {
  const box = document.querySelector(`.legend[data-for="${id}"]`);
  if (!box) return;
  box.innerHTML = traces.filter((t) => t.line.dash !== "dash").map((t) =>
    `<span style="color:${t.line.color}"><i style="background:${t.line.color}"></i></span>${t.name}`).join(" ");
}
function line(name, color, dash = "solid", width = 2) {
  return { x: [], y: [], name, mode: "lines", type: "scatter", line: { color, dash, width } };
}
function initPlots() {
  const pos = [];
  ["x", "y", "z"].forEach((c, i) => pos.push(line(`${c}`, COLORS[i])));
  ["x", "y", "z"].forEach((c, i) => pos.push(line(`${c} target`, COLORS[i], "dash", 1.5)));
  drawLegend("plot-position", pos);
  Plotly.newPlot("plot-position", pos, baseLayout("tool0 position against the target", "[m]"), LIVE_CONFIG);
  const ori = [];
  ["roll", "pitch", "yaw"].forEach((c, i) => ori.push(line(c, COLORS[i + 3])));
  ["roll", "pitch", "yaw"].forEach((c, i) => ori.push(line(`${c} target`, COLORS[i + 3], "dash", 1.5)));
  drawLegend("plot-orientation", ori);
  Plotly.newPlot("plot-orientation", ori, baseLayout("tool0 orientation against the target (within ±180° of it)", "[deg]"), LIVE_CONFIG);
  const sp = [1, 2, 3, 4, 5, 6].map((j) => line(`joint ${j}`, COLORS[j - 1], "solid", 1.6));
  drawLegend("plot-speeds", sp);
  Plotly.newPlot("plot-speeds", sp, baseLayout("joint-speed commands against their limits (dashed)", "[deg/s]"), LIVE_CONFIG);
  const cost = COST_TERMS.map((k, i) => line(k, COLORS[i], "solid", 1.6));
  drawLegend("plot-cost", cost);
  Plotly.newPlot("plot-cost", cost, baseLayout("cost terms of the applied plan", "[-]", { yaxis: { title: { text: "[-]" }, type: "log" } }), LIVE_CONFIG);
  const solve = [line("controller time per step", "#444", "solid", 1.4)];
  Plotly.newPlot("plot-solve", solve, baseLayout("controller time per step against the 10 ms deadline", "[ms]", {
    shapes: [{ type: "line", xref: "paper", x0: 0, x1: 1, y0: 10, y1: 10, line: { color: "#b3261e", dash: "dash", width: 1.5 } }],
    yaxis: { title: { text: "[ms]" }, rangemode: "tozero" },
  }), LIVE_CONFIG);
  plotsReady = true;
  updateSpeedLimitLines();
}
function updateSpeedLimitLines() {
  if (!config) return;
  const limits = Array.from(new Set(config.mpc.mv_max_deg_s.map((v) => Math.round(v * 10) / 10)));
  const shapes = [];
  limits.forEach((v) => [v, -v].forEach((y) => shapes.push({ type: "line", xref: "paper", x0: 0, x1: 1, y0: y, y1: y, line: { color: "#888", dash: "dash", width: 1 } })));
  Plotly.relayout("plot-speeds", { shapes });
}
function clearPlots() {
  PLOT_IDS.forEach((id) => { pending[id] = null; });
  ["plot-position", "plot-orientation", "plot-speeds", "plot-cost", "plot-solve"].forEach((id) => {
    const div = el(id);
    if (!div || !div.data) return;
    const n = div.data.length;
    Plotly.restyle(div, { x: Array.from({ length: n }, () => []), y: Array.from({ length: n }, () => []) });
  });
}

function extend(id, xs, ys) {
  const n = ys.length;
  Plotly.extendTraces(id, { x: Array.from({ length: n }, () => xs), y: ys }, [...Array(n).keys()], MAX_POINTS);
  stats.extendCalls += 1;
}

// Samples wait here, per plot, until that plot's next update. A plot out of view (scrolled
// away) is not redrawn; it keeps the newest window and catches up when it comes into view.
const PLOT_IDS = ["plot-position", "plot-orientation", "plot-speeds", "plot-cost", "plot-solve"];
const pending = {};
const visible = {};
PLOT_IDS.forEach((id) => { pending[id] = null; visible[id] = true; stats.plotUpdates[id] = 0; });
function watchVisibility() {
  if (!("IntersectionObserver" in window)) return;
  const io = new IntersectionObserver((entries) => {
    entries.forEach((e) => { visible[e.target.id] = e.isIntersecting; });
  });
  PLOT_IDS.forEach((id) => io.observe(el(id)));
}
function queue(id, t, ys) {
  let p = pending[id];
  if (!p) { p = pending[id] = { t: [], ys: ys.map(() => []) }; }
  p.t.push(...t);
  ys.forEach((y, i) => p.ys[i].push(...y));
  if (p.t.length > MAX_POINTS) { // fell behind (or out of view): keep the newest window
    const k = p.t.length - MAX_POINTS;
    p.t.splice(0, k);
    p.ys.forEach((y) => y.splice(0, k));
  }
}
function onSamples(msg) {
  stats.samples += msg.t.length;
  const t = msg.t;
  const col = (rows, j, f = (v) => v) => rows.map((r) => f(r[j]));
  // positions and their targets [m]
  queue("plot-position", t, [0, 1, 2].map((j) => col(msg.y, j)).concat([0, 1, 2].map((j) => col(msg.target, j))));
  // angles [deg], shown within ±180 deg of the target so that the wrap does not cut the line
  const ang = [3, 4, 5].map((j) => msg.y.map((r, k) => {
    const tg = msg.target[k][j] * DEG;
    return tg + wrapDeg(r[j] * DEG - tg);
  }));
  queue("plot-orientation", t, ang.concat([3, 4, 5].map((j) => col(msg.target, j, (v) => v * DEG))));
  queue("plot-speeds", t, [0, 1, 2, 3, 4, 5].map((j) => col(msg.u, j, (v) => v * DEG)));
  queue("plot-cost", t, [0, 1, 2, 3].map((j) => col(msg.cost, j, (v) => (v > 0 ? v : null))));
  queue("plot-solve", t, [msg.solve_time_s.map((v) => v * 1e3)]);
}

function flushPlots() {
  if (!plotsReady || document.hidden) return 0;
  const t0 = performance.now();
  let drawn = 0;
  PLOT_IDS.forEach((id) => {
    const p = pending[id];
    if (!p || !p.t.length || !visible[id]) return;
    pending[id] = null;
    extend(id, p.t, p.ys);
    stats.plotUpdates[id] += 1;
    drawn += 1;
  });
  if (!drawn) return 0;
  const cost = performance.now() - t0;
  stats.extendMs += cost;
  stats.flushes += 1;
  stats.flushTimes.push(performance.now());
  if (stats.flushTimes.length > 50) stats.flushTimes.shift();
  return cost;
}

// Plot updates at PLOT_HZ; a slow machine (software rendering) spaces them so that drawing
// takes at most about 40 % of the page's time, and the status bar says the rate it gets.
function plotLoop() {
  const cost = flushPlots();
  const interval = Math.min(1000, Math.max(1000 / PLOT_HZ, cost * 2.5));
  setTimeout(plotLoop, interval);
}
function plotRate() {
  const ts = stats.flushTimes;
  const now = performance.now();
  const recent = ts.filter((x) => now - x < 3000);
  if (recent.length < 2) return 0;
  return (recent.length - 1) / ((recent[recent.length - 1] - recent[0]) / 1000);
}

// ------------------------------------------------------------------ stream
function connect() {
  const proto = location.protocol === "https:" ? "wss" : "ws";
  ws = new WebSocket(`${proto}://${location.host}/api/stream?decimate=${DECIMATE}`);
  ws.onopen = () => { el("st-conn").textContent = "live"; el("st-conn").className = "chip good"; };
  ws.onclose = () => {
    el("st-conn").textContent = "disconnected, retrying…"; el("st-conn").className = "chip bad";
    setTimeout(connect, 1500);
  };
  ws.onerror = () => { /* onclose follows and retries */ };
  ws.onmessage = (ev) => {
    const msg = JSON.parse(ev.data);
    stats.messages += 1;
    if (msg.type === "samples") onSamples(msg);
    else if (msg.type === "state") { stats.stateMessages += 1; renderState(msg); }
    else if (msg.type === "config") { config = msg; renderConfig(); }
    else if (msg.type === "reset") clearPlots();
  };
}

// ------------------------------------------------------------------ compare
async function startCompare() {
  const duration = parseFloat(el("compare-duration").value);
  try {
    await api("POST", "/api/compare", { duration_s: duration });
    el("btn-compare").disabled = true;
    el("compare-status").textContent = "running…";
    pollCompare();
  } catch (e) { showMessage(e.message); }
}
let comparePolling = false;
async function pollCompare() {
  if (comparePolling) return;
  comparePolling = true;
  try {
    for (;;) {
      const c = await api("GET", "/api/compare");
      el("compare-progress").value = c.progress || 0;
      if (c.status === "running") {
        el("compare-status").textContent = `running ${c.current ? c.current.toUpperCase() : ""}… ${Math.round((c.progress || 0) * 100)} %`;
        await new Promise((r) => setTimeout(r, 300));
        continue;
      }
      el("btn-compare").disabled = false;
      if (c.status === "done") renderCompare(c);
      else if (c.status === "error") el("compare-status").textContent = `failed: ${c.error}`;
      break;
    }
  } catch (e) { showMessage(e.message); el("btn-compare").disabled = false; }
  comparePolling = false;
}
function renderCompareStatus(c) {
  if (!c) return;
  if (c.status === "running" && !comparePolling) { el("btn-compare").disabled = true; pollCompare(); }
  if (c.status === "done" && !renderCompare.shown) {
    api("GET", "/api/compare").then(renderCompare).catch(() => {});
  }
}
function renderCompare(c) {
  renderCompare.shown = true;
  el("compare-progress").value = 1;
  el("compare-status").textContent = `done in ${fmt(c.wall_time_s, 1)} s (wall clock) for ${fmt(c.move.duration_s, 1)} s simulated per controller`;
  const traces = [];
  const names = Object.keys(c.responses);
  ["x", "y", "z"].forEach((ch, j) => {
    names.forEach((name) => {
      const r = c.responses[name];
      traces.push({ x: r.t, y: r.y.map((row) => row[j]), name: `${name.toUpperCase()} ${ch}`, legendgroup: name,
        xaxis: `x${j + 1}`, yaxis: `y${j + 1}`, mode: "lines", line: { color: CTRL_COLORS[name], width: 2 } });
    });
    const r0 = c.responses[names[0]];
    traces.push({ x: [r0.t[0], r0.t[r0.t.length - 1]], y: [c.move.target[j], c.move.target[j]], name: `target ${ch}`,
      xaxis: `x${j + 1}`, yaxis: `y${j + 1}`, mode: "lines", line: { color: "#888", dash: "dash", width: 1.5 }, showlegend: j === 0 });
  });
  const layout = { grid: { rows: 1, columns: 3, pattern: "independent" }, margin: { l: 50, r: 10, t: 30, b: 40 },
    title: { text: "responses on the same move: x, y, z [m] against t [s]", font: { size: 15 } },
    legend: { orientation: "h", y: -0.2 } };
  Plotly.newPlot("compare-plot", traces, layout, PLOT_CONFIG);
  const cols = names.map((n) => `<th>${n.toUpperCase()} (ours)</th><th>paper</th>`).join("");
  const rows = c.table3.map((row) => {
    const cells = names.map((n) => `<td>${fmt(row[n], 4)}</td><td class="paper">${fmt(row[`paper_${n}`], 4)}</td>`).join("");
    return `<tr><td>${row.parameter}</td>${cells}</tr>`;
  }).join("");
  el("compare-table").innerHTML = `<table id="table3"><caption>Table 3: ours beside the paper's (15 s in MATLAB/Simulink)</caption><tr><th>parameter</th>${cols}</tr>${rows}</table>`;
  el("export-compare").disabled = false;
}
function updateExportLinks() {
  const source = el("export-compare").checked ? "compare" : "run";
  ["html", "json", "csv"].forEach((f) => { el(`export-${f}`).href = `/api/report?format=${f}&source=${source}`; });
}

// ------------------------------------------------------------------ start
async function main() {
  buildVectorInputs();
  wireControls();
  document.querySelectorAll("#target-fields input").forEach((i) => {
    i.addEventListener("input", () => { i.dataset.dirty = "1"; });
    i.addEventListener("blur", () => { setTimeout(() => { i.dataset.dirty = "0"; }, 3000); });
  });
  const [info, cfg, state, scene] = await Promise.all([
    api("GET", "/api/info"), api("GET", "/api/config"), api("GET", "/api/state"), api("GET", "/api/scene"),
  ]);
  config = cfg;
  if (info.viser_port) {
    el("viser").src = `${location.protocol}//${location.hostname}:${info.viser_port}/`;
  }
  el("show-bounds").checked = scene.bounds !== false;
  el("show-trail").checked = scene.trail !== false;
  el("show-prediction").checked = scene.prediction !== false;
  initPlots();
  renderConfig(true);
  renderState(state);
  connect();
  watchVisibility();
  plotLoop();
}
main().catch((e) => showMessage(`could not start: ${e.message}`));
