/* MPC Lab classroom page: one session per tab (or a read-only follow link), the race of
   LMPC / AMPC / NMPC drawn on a canvas (side and top projections of the server's forward
   kinematics), overlaid plots, the live cost terms and constraints, lessons and replay. */
"use strict";

const API = "/api/classroom";
const COLORS = { lmpc: "#d62728", ampc: "#1f77b4", nmpc: "#2ca02c" };
const PALETTE = ["#9467bd", "#ff7f0e", "#8c564b", "#e377c2", "#17becf", "#7f7f7f"];
const WINDOW_S = 20;
const stats = (window.__classroom = {
  stateMessages: 0, role: null, key: null, lanes: [], armsDrawn: 0, arms: {},
  plotTraces: {}, replay: null, replayFrame: -1, errors: 0, epoch: -1,
});

let key = null;
let role = "leader";
let seq = 0;
let epoch = -1;
let latest = null;
let buffers = {};
let replay = null; // {run, frame}
let lessons = [];
let lessonCheck = {};
let lastTable = 0;
let plotsDirty = false;
let drag = null; // {view, pose}

const $ = (id) => document.getElementById(id);
const colorOf = (name, i) => COLORS[name] || PALETTE[i % PALETTE.length];
const fmt = (v, nd = 3) => (v === null || v === undefined ? "—" :
  (Math.abs(v) >= 1e4 || (Math.abs(v) < 1e-3 && v !== 0) ? v.toExponential(2) : v.toFixed(nd)));

function banner(text) {
  const b = $("banner");
  b.hidden = !text;
  b.textContent = text || "";
}

async function api(method, path, body, raw) {
  const opts = { method, headers: {} };
  if (raw !== undefined) {
    opts.body = raw;
    opts.headers["Content-Type"] = "application/json";
  } else if (body !== undefined) {
    opts.body = JSON.stringify(body);
    opts.headers["Content-Type"] = "application/json";
  }
  const r = await fetch(path, opts);
  let data = null;
  try { data = await r.json(); } catch (e) { data = null; }
  return { status: r.status, ok: r.ok, data };
}

function errorText(res) {
  const d = res.data && res.data.detail;
  if (Array.isArray(d)) {
    return d.map((e) => `${e.field || (e.loc || []).join(".")}: ${e.msg}` +
      (e.allowed ? ` (allowed: ${e.allowed})` : "")).join("; ");
  }
  return typeof d === "string" ? d : `HTTP ${res.status}`;
}

// ------------------------------------------------------------------ session
async function createSession() {
  const res = await api("POST", `${API}/sessions`);
  if (res.status === 503) {
    banner(errorText(res));
    return null;
  }
  if (!res.ok) { banner(errorText(res)); return null; }
  sessionStorage.setItem("mpclab-classroom", res.data.id);
  return res.data;
}

async function initSession() {
  const params = new URLSearchParams(location.search);
  const follow = params.get("follow");
  if (follow) {
    const res = await api("GET", `${API}/sessions/${encodeURIComponent(follow)}`);
    if (!res.ok) { banner(errorText(res)); return false; }
    key = follow;
    role = "follower";
  } else {
    let info = null;
    const wanted = params.get("s") || sessionStorage.getItem("mpclab-classroom");
    if (wanted) {
      const res = await api("GET", `${API}/sessions/${encodeURIComponent(wanted)}`);
      if (res.ok && res.data.role === "leader") info = res.data;
    }
    if (!info) info = await createSession();
    if (!info) return false;
    key = info.id;
    sessionStorage.setItem("mpclab-classroom", key);
    history.replaceState(null, "", `/classroom?s=${encodeURIComponent(key)}`);
    const link = `${location.origin}/classroom?follow=${encodeURIComponent(info.follow_token)}`;
    $("share").innerHTML = "Share (read-only): <input readonly id='share-link'>";
    $("share-link").value = link;
  }
  stats.key = key;
  stats.role = role;
  document.body.classList.toggle("follower", role === "follower");
  $("role").textContent = role === "follower" ? "following (read-only)" : "your session";
  $("role").classList.toggle("follower", role === "follower");
  return true;
}

const sessionPath = (p) => `${API}/sessions/${encodeURIComponent(key)}${p}`;

async function write(method, p, body, raw) {
  const res = await api(method, sessionPath(p), body, raw);
  if (res.status === 403) banner(errorText(res));
  return res;
}

// ------------------------------------------------------------------ polling
async function poll() {
  const withTable = performance.now() - lastTable > 2000;
  try {
    const res = await api("GET", sessionPath(`/state?since=${seq}&table=${withTable}`));
    if (res.status === 404) {
      banner(errorText(res));
      return setTimeout(poll, 3000);
    }
    if (res.ok) {
      if (withTable) lastTable = performance.now();
      onState(res.data);
    }
  } catch (e) {
    stats.errors += 1;
  }
  setTimeout(poll, 150);
}

function onState(s) {
  stats.stateMessages += 1;
  latest = s;
  if (s.epoch !== epoch) {
    epoch = s.epoch;
    stats.epoch = epoch;
    buffers = {};
    seq = 0;
  }
  for (const name of s.lanes) {
    if (!buffers[name]) buffers[name] = { t: [], x: [], y: [], z: [], solve: [] };
  }
  for (const smp of s.samples) {
    for (const [name, v] of Object.entries(smp.lanes)) {
      const b = buffers[name];
      if (!b) continue;
      b.t.push(smp.t); b.x.push(v.xyz[0]); b.y.push(v.xyz[1]); b.z.push(v.xyz[2]);
      b.solve.push(v.solve_ms);
    }
  }
  seq = s.seq;
  for (const b of Object.values(buffers)) {
    const t0 = b.t.length ? b.t[b.t.length - 1] - WINDOW_S : 0;
    let i = 0;
    while (i < b.t.length && b.t[i] < t0) i++;
    if (i) for (const k of Object.keys(b)) b[k].splice(0, i);
  }
  stats.lanes = s.lanes;
  Object.keys(buffers).forEach((n) => { if (!s.lanes.includes(n)) delete buffers[n]; });
  plotsDirty = true;
  $("pause").textContent = s.paused ? "Resume" : "Pause";
  $("mode").value = s.mode;
  const tg = s.target_m_deg;
  if (role === "follower" || document.activeElement?.form !== $("target-form")) {
    const names = ["x", "y", "z", "roll", "pitch", "yaw"];
    names.forEach((n, i) => {
      $("target-form").elements[n].value = (i < 3 ? tg[i].toFixed(3) : tg[i].toFixed(1));
    });
  }
  const lesson = s.lesson ? ` · lesson ${s.lesson.id}${s.lesson.done ? " (done)" : ""}` : "";
  $("status").textContent = `t = ${s.t.toFixed(2)} s · ${s.lanes.length} lane(s) · late ` +
    `steps ${s.loop.late_steps}/${s.loop.steps}${s.paused ? " · paused" : ""}` +
    `${s.idle_paused ? " · paused while idle" : ""}${lesson}`;
  updateRuns(s.runs);
  if (!replay) {
    drawArms(Object.fromEntries(Object.entries(s.arms).map(([n, a]) => [n, a.points])),
      tg, `live t = ${s.t.toFixed(2)} s`);
    updateCost(s);
  }
  if (s.table) updateTable3(s.table, s.lanes);
}

// ------------------------------------------------------------------ canvas
const VIEW = { xmin: -0.35, xmax: 0.75, zmin: -0.2, zmax: 0.95, ymin: -0.6, ymax: 0.6 };

function panels() {
  const c = $("arms");
  const W = c.width, H = c.height;
  if ($("layout").value === "side" && currentLanes().length > 1) {
    const n = currentLanes().length;
    return currentLanes().map((name, i) => ({ kind: "side", lane: name, x0: (i * W) / n,
      w: W / n, h: H }));
  }
  return [{ kind: "side", lane: null, x0: 0, w: W / 2, h: H },
    { kind: "top", lane: null, x0: W / 2, w: W / 2, h: H }];
}

function currentLanes() {
  if (replay) return Object.keys(replay.run.lanes);
  return latest ? latest.lanes : [];
}

function projector(p) {
  const span = p.kind === "side" ? [VIEW.zmin, VIEW.zmax] : [VIEW.ymin, VIEW.ymax];
  const sx = p.w / (VIEW.xmax - VIEW.xmin), sy = (p.h - 20) / (span[1] - span[0]);
  const s = Math.min(sx, sy);
  const ox = p.x0 + (p.w - s * (VIEW.xmax - VIEW.xmin)) / 2;
  return {
    to: (pt) => [ox + (pt[0] - VIEW.xmin) * s,
      p.h - 6 - ((p.kind === "side" ? pt[2] : pt[1]) - span[0]) * s],
    from: (px, py) => [VIEW.xmin + (px - ox) / s, span[0] + (p.h - 6 - py) / s],
  };
}

function drawArms(arms, target, caption) {
  const c = $("arms");
  const ctx = c.getContext("2d");
  ctx.clearRect(0, 0, c.width, c.height);
  const lanes = Object.keys(arms);
  const overlay = panels().length === 2;
  const tgt = drag ? drag.pose : target;
  for (const p of panels()) {
    const pr = projector(p);
    ctx.strokeStyle = "#c9ced8";
    ctx.strokeRect(p.x0 + 1, 1, p.w - 2, p.h - 2);
    ctx.fillStyle = "#6b7280";
    ctx.font = "12px sans-serif";
    ctx.fillText(p.kind === "side" ? `side view (x–z)${p.lane ? " · " + p.lane.toUpperCase() : ""}`
      : "top view (x–y)", p.x0 + 6, 14);
    const g0 = pr.to([VIEW.xmin, 0, 0]), g1 = pr.to([VIEW.xmax, 0, 0]);
    ctx.strokeStyle = "#e3e6ec";
    ctx.beginPath(); ctx.moveTo(g0[0], g0[1]); ctx.lineTo(g1[0], g1[1]); ctx.stroke();
    lanes.forEach((name, i) => {
      if (p.lane && p.lane !== name) return;
      const pts = arms[name];
      if (!pts) return;
      ctx.globalAlpha = overlay && lanes.length > 1 ? 0.6 : 1.0;
      ctx.strokeStyle = colorOf(name, i);
      ctx.fillStyle = colorOf(name, i);
      ctx.lineWidth = 6;
      ctx.lineCap = "round";
      ctx.lineJoin = "round";
      ctx.beginPath();
      pts.forEach((pt, j) => {
        const [u, v] = pr.to(pt);
        if (j === 0) ctx.moveTo(u, v); else ctx.lineTo(u, v);
      });
      ctx.stroke();
      pts.forEach((pt) => {
        const [u, v] = pr.to(pt);
        ctx.beginPath(); ctx.arc(u, v, 3.5, 0, 2 * Math.PI); ctx.fill();
      });
      const tip = pr.to(pts[pts.length - 1]);
      ctx.globalAlpha = 1.0;
      ctx.font = "bold 11px sans-serif";
      ctx.fillText(name.toUpperCase(), tip[0] + 6, tip[1] - 6 - 12 * i);
    });
    if (tgt) {
      const [u, v] = pr.to(tgt);
      ctx.strokeStyle = "#111";
      ctx.lineWidth = 2;
      ctx.beginPath();
      ctx.moveTo(u - 8, v); ctx.lineTo(u + 8, v); ctx.moveTo(u, v - 8); ctx.lineTo(u, v + 8);
      ctx.stroke();
      ctx.beginPath(); ctx.arc(u, v, 5, 0, 2 * Math.PI); ctx.stroke();
    }
  }
  ctx.fillStyle = "#4a5568";
  ctx.font = "12px sans-serif";
  ctx.fillText(caption || "", 8, c.height - 8);
  stats.armsDrawn = lanes.filter((n) => arms[n]).length;
  stats.arms = arms;
  $("legend").innerHTML = lanes.map((n, i) =>
    `<span style="color:${colorOf(n, i)}">■ ${n.toUpperCase()}</span>`).join("");
}

function canvasPoint(ev) {
  const c = $("arms");
  const r = c.getBoundingClientRect();
  return [(ev.clientX - r.left) * (c.width / r.width), (ev.clientY - r.top) * (c.height / r.height)];
}

function setupDrag() {
  const c = $("arms");
  c.addEventListener("mousedown", (ev) => {
    if (role !== "leader" || replay || !latest) return;
    const [px, py] = canvasPoint(ev);
    const tg = latest.target_m_deg;
    for (const p of panels()) {
      if (px < p.x0 || px > p.x0 + p.w) continue;
      const [u, v] = projector(p).to(tg);
      if (Math.hypot(px - u, py - v) < 16) {
        drag = { panel: p, pose: tg.slice() };
        ev.preventDefault();
      }
    }
  });
  c.addEventListener("mousemove", (ev) => {
    if (!drag) return;
    const [px, py] = canvasPoint(ev);
    const [a, b] = projector(drag.panel).from(px, py);
    drag.pose[0] = a;
    if (drag.panel.kind === "side") drag.pose[2] = b; else drag.pose[1] = b;
  });
  window.addEventListener("mouseup", async () => {
    if (!drag) return;
    const pose = drag.pose;
    drag = null;
    await sendTarget(pose);
  });
}

async function sendTarget(pose) {
  const names = ["x", "y", "z", "roll", "pitch", "yaw"];
  const body = {};
  names.forEach((n, i) => { body[n] = Number(Number(pose[i]).toFixed(i < 3 ? 4 : 2)); });
  const res = await write("POST", "/target", body);
  $("target-error").textContent = res.ok ? "" : errorText(res);
  lastTable = 0;
}

// ------------------------------------------------------------------ plots
const PLOTS = [["plot-x", "x", "x [m]"], ["plot-y", "y", "y [m]"], ["plot-z", "z", "z [m]"],
  ["plot-solve", "solve", "solve time [ms]"]];

let dataRevision = 0;

function plotLayout(title, cursor) {
  const layout = { datarevision: dataRevision, title: { text: title, font: { size: 12 } }, margin: { l: 45, r: 8, t: 24, b: 28 },
    showlegend: false, xaxis: { title: { text: "t [s]", font: { size: 10 } } } };
  if (cursor !== undefined) {
    layout.shapes = [{ type: "line", xref: "x", yref: "paper", x0: cursor, x1: cursor, y0: 0,
      y1: 1, line: { color: "#111", width: 1.5, dash: "dot" } }];
  }
  return layout;
}

function drawPlots(cursor) {
  const src = replay ? replayBuffers() : buffers;
  const lanes = Object.keys(src);
  dataRevision += 1;
  for (const [id, field, title] of PLOTS) {
    if (replay && field === "solve") continue;
    const traces = lanes.map((n, i) => ({ x: src[n].t.slice(), y: src[n][field].slice(), name: n.toUpperCase(),
      mode: "lines", line: { color: colorOf(n, i), width: 1.6 }, type: "scatter" }));
    Plotly.react($(id), traces, plotLayout(title, cursor), { displayModeBar: false,
      staticPlot: true });
    stats.plotTraces[id] = traces.length;
  }
}

function replayBuffers() {
  const out = {};
  for (const [n, l] of Object.entries(replay.run.lanes)) {
    out[n] = { t: l.t, x: l.xyz.map((p) => p[0]), y: l.xyz.map((p) => p[1]),
      z: l.xyz.map((p) => p[2]) };
  }
  return out;
}

setInterval(() => {
  if (plotsDirty && !replay) {
    plotsDirty = false;
    drawPlots();
  }
}, 300);

// ------------------------------------------------------------------ equations
function updateCost(s) {
  const lanes = s.lanes;
  const w = s.weights;
  const wtext = {
    J_y: `w<sup>y</sup> = [${w.output.map((v) => fmt(v, 1)).join(", ")}]`,
    J_u: `w<sup>u</sup> = [${w.mv.map((v) => fmt(v, 2)).join(", ")}]`,
    J_du: `w<sup>Δu</sup> = [${w.mv_rate.map((v) => fmt(v, 3)).join(", ")}]`,
    J_eps: `ρ<sub>ε</sub> = ${fmt(w.ecr, 0)}`,
  };
  const labels = { J_y: "J<sub>y</sub> (12)", J_u: "J<sub>u</sub> (13)",
    J_du: "J<sub>Δu</sub> (14)", J_eps: "J<sub>ε</sub> (15)" };
  let h = "<tr><th>term</th><th>weight</th>" +
    lanes.map((n) => `<th style="color:${colorOf(n, 0)}">${n.toUpperCase()}</th>`).join("") +
    "</tr>";
  for (const k of ["J_y", "J_u", "J_du", "J_eps"]) {
    h += `<tr><td>${labels[k]}</td><td>${wtext[k]}</td>` +
      lanes.map((n) => `<td>${fmt(s.arms[n].cost[k], 5)}</td>`).join("") + "</tr>";
  }
  h += "<tr><td><b>J</b> (10)</td><td>p = " + w.p + ", m = " + w.m + "</td>" +
    lanes.map((n) => {
      const c = s.arms[n].cost;
      return `<td><b>${fmt(c.J_y + c.J_u + c.J_du + c.J_eps, 5)}</b></td>`;
    }).join("") + "</tr>";
  $("cost-table").innerHTML = h;
  let k = "<tr><th>constraint</th>" + lanes.map((n) => `<th>${n.toUpperCase()}</th>`).join("") +
    "</tr>";
  const cell = (n, active, violated, text) =>
    `<td class="${violated ? "violated" : active ? "active" : "okc"}">${text}</td>`;
  k += "<tr><td>MV bounds |u<sub>j</sub>| ≤ u<sub>max</sub></td>" + lanes.map((n) => {
    const a = s.arms[n].mv_at_bound;
    return cell(n, a > 0, false, a > 0 ? `active (${a} of 6 at bound)` : "inactive");
  }).join("") + "</tr>";
  k += "<tr><td>MV-rate bounds |Δu<sub>j</sub>| ≤ Δu<sub>max</sub></td>" + lanes.map((n) => {
    const a = s.arms[n].rate_at_bound;
    return cell(n, a > 0, false, a > 0 ? `active (${a} of 6 at bound)` : "inactive");
  }).join("") + "</tr>";
  k += "<tr><td>soft output bounds y<sub>min</sub> − ε ≤ y ≤ y<sub>max</sub> + ε</td>" +
    lanes.map((n) => {
      const e = s.arms[n].slack || 0;
      return cell(n, false, e > 1e-9, e > 1e-9 ? `violated (ε = ${fmt(e, 4)})` : "met (ε = 0)");
    }).join("") + "</tr>";
  k += "<tr><td>solver</td>" + lanes.map((n) => {
    const a = s.arms[n];
    return `<td>${a.status || "—"}${a.fallback ? " · fallback " + a.fallback : ""} · ` +
      `${fmt(a.solve_ms, 2)} ms</td>`;
  }).join("") + "</tr>";
  $("constraint-table").innerHTML = k;
  const b = s.bounds;
  $("bounds-text").textContent = `u_max = [${b.mv_max_deg_s.map((v) => v.toFixed(0)).join(", ")}]` +
    ` deg/s · Δu_max = [${b.mv_rate_max_deg_s.map((v) => v.toFixed(1)).join(", ")}] deg/s per ` +
    `step · position bounds x, y, z in [${b.output_min.map((v) => v.toFixed(3)).join(", ")}] .. ` +
    `[${b.output_max.map((v) => v.toFixed(3)).join(", ")}] m`;
}

function updateTable3(rows, lanes) {
  let h = "<tr><th>parameter</th>" + lanes.map((n) =>
    `<th>${n.toUpperCase()}</th><th class="hint">paper</th>`).join("") + "</tr>";
  for (const r of rows) {
    h += `<tr><td>${r.parameter}</td>` + lanes.map((n) =>
      `<td>${fmt(r[n], 4)}</td><td class="hint">${fmt(r["paper_" + n], 3)}</td>`).join("") +
      "</tr>";
  }
  $("table3").innerHTML = h;
}

// ------------------------------------------------------------------ lessons
async function loadLessons() {
  const res = await api("GET", `${API}/lessons`);
  if (!res.ok) return;
  lessons = res.data;
  $("lesson-select").innerHTML = lessons.map((l) => `<option value="${l.id}">${l.title}</option>`)
    .join("");
  showLesson();
}

function currentLesson() {
  return lessons.find((l) => l.id === $("lesson-select").value);
}

function showLesson() {
  const l = currentLesson();
  if (!l) return;
  $("lesson-title").textContent = l.title;
  $("lesson-text").textContent = l.text;
  $("lesson-question").textContent = l.question;
  $("lesson-variants-list").textContent = "Variants to compare: " +
    l.variants.map((v) => v.label).join(" · ");
  $("lesson-answer-box").hidden = true;
  $("lesson-status").textContent = "";
}

async function runVariants() {
  const l = currentLesson();
  $("lesson-status").textContent = `running the variants of "${l.title}"…`;
  const res = await write("POST", `/lessons/${l.id}/variants`);
  if (!res.ok) {
    $("lesson-status").textContent = errorText(res);
    return null;
  }
  lessonCheck[l.id] = res.data;
  $("lesson-status").textContent = `variants done (${res.data.variants.join(", ")}): ` +
    "open the run under Replay to scrub through it";
  await openRun(res.data.run_id);
  return res.data;
}

async function revealAnswer() {
  const l = currentLesson();
  let check = lessonCheck[l.id];
  if (!check && role === "leader") check = await runVariants();
  if (!check && latest) { // a follower: the leader's measured run, when there is one
    const run = latest.runs.slice().reverse().find((r) => r.label === `lesson ${l.id}: variants`);
    if (run) {
      const res = await api("GET", sessionPath(`/runs/${run.id}`));
      if (res.ok && res.data.check) check = { check: res.data.check };
    }
  }
  $("lesson-answer-text").textContent = l.answer;
  $("lesson-check").textContent = check ? `${check.check.ok ? "✔" : "✘"} ${check.check.message}`
    : "run the variants to measure it";
  $("lesson-answer-box").hidden = false;
}

// ------------------------------------------------------------------ replay
function updateRuns(runs) {
  const sel = $("run-select");
  const ids = runs.map((r) => String(r.id)).join(",");
  if (sel.dataset.ids === ids) return;
  const keep = sel.value;
  sel.dataset.ids = ids;
  sel.innerHTML = runs.slice().reverse().map((r) =>
    `<option value="${r.id}">#${r.id} ${r.label}</option>`).join("");
  if (keep && ids.split(",").includes(keep)) sel.value = keep;
}

async function openRun(id) {
  const res = await api("GET", sessionPath(`/runs/${id}`));
  if (!res.ok) { $("replay-error").textContent = errorText(res); return; }
  $("replay-error").textContent = "";
  replay = { run: res.data, frame: 0 };
  const n = Math.max(...Object.values(res.data.lanes).map((l) => l.t.length));
  const slider = $("replay-slider");
  slider.max = String(n - 1);
  slider.value = "0";
  slider.disabled = false;
  stats.replay = { id: res.data.id, frames: n, lanes: Object.keys(res.data.lanes) };
  drawPlots(0);
  showFrame(0);
}

function showFrame(i) {
  if (!replay) return;
  const arms = {};
  let t = 0;
  let target = null;
  for (const [n, l] of Object.entries(replay.run.lanes)) {
    const j = Math.min(i, l.t.length - 1);
    arms[n] = l.points[j];
    t = l.t[j];
    target = target || l.target;
  }
  replay.frame = i;
  stats.replayFrame = i;
  const tg = target ? [...target.slice(0, 3), ...target.slice(3).map((v) => (v * 180) / Math.PI)]
    : null;
  drawArms(arms, tg, `replay #${replay.run.id} ${replay.run.label} · t = ${t.toFixed(2)} s`);
  $("replay-time").textContent = `t = ${t.toFixed(2)} s (frame ${i + 1})`;
  for (const [id, field] of PLOTS) {
    if (field !== "solve") Plotly.relayout($(id), { shapes: plotLayout("", t).shapes });
  }
}

function exitReplay() {
  replay = null;
  stats.replay = null;
  stats.replayFrame = -1;
  $("replay-slider").disabled = true;
  $("replay-time").textContent = "";
  plotsDirty = true;
}

async function uploadRecord(file) {
  const text = await file.text();
  const res = await write("POST", "/replay", undefined, text);
  if (!res.ok) {
    $("replay-error").textContent = `Not loaded: ${errorText(res)}`;
    return;
  }
  $("replay-error").textContent = "";
  await openRun(res.data.id);
}

// ------------------------------------------------------------------ wiring
function wire() {
  $("target-form").addEventListener("submit", async (ev) => {
    ev.preventDefault();
    const f = ev.target.elements;
    await sendTarget(["x", "y", "z", "roll", "pitch", "yaw"].map((n) => Number(f[n].value)));
    f["x"].blur();
  });
  $("mode").addEventListener("change", async () => {
    $("status").textContent = "building the controllers…";
    await write("POST", "/mode", { mode: $("mode").value });
  });
  $("layout").addEventListener("change", () => {
    if (replay) showFrame(replay.frame);
  });
  $("pause").addEventListener("click", () =>
    write("POST", latest && latest.paused ? "/resume" : "/pause"));
  $("reset").addEventListener("click", () => write("POST", "/reset"));
  $("save-run").addEventListener("click", () => write("POST", "/runs"));
  $("lesson-select").addEventListener("change", showLesson);
  $("lesson-start").addEventListener("click", async () => {
    const l = currentLesson();
    exitReplay();
    $("lesson-status").textContent = `loading "${l.title}" (preset, start, targets)…`;
    const res = await write("POST", `/lessons/${l.id}/start`);
    $("lesson-status").textContent = res.ok ? `running live: ${l.duration_s} s, ` +
      `${l.targets.length} target(s)` : errorText(res);
  });
  $("lesson-variants").addEventListener("click", runVariants);
  $("lesson-answer").addEventListener("click", revealAnswer);
  $("replay-load").addEventListener("click", () => {
    if ($("run-select").value) openRun($("run-select").value);
  });
  $("replay-slider").addEventListener("input", (ev) => showFrame(Number(ev.target.value)));
  $("replay-exit").addEventListener("click", exitReplay);
  $("replay-file").addEventListener("change", (ev) => {
    if (ev.target.files.length) uploadRecord(ev.target.files[0]);
    ev.target.value = "";
  });
  setupDrag();
}

(async function main() {
  wire();
  loadLessons();
  if (await initSession()) poll();
})();
