/* MPC Lab, the lab page. Plain ES module, no build step, nothing from a CDN.
 *
 * Each browser tab is its own lab (a session on the server); a share link follows one
 * read-only; "Join the shared arm" drives the one default session. The page reads its
 * session over ONE WebSocket (samples at 20 Hz, state at 4 Hz, the configuration when it
 * changes, a race's Table 3 at 1 Hz) and changes it through the HTTP API.
 *
 * Units: the API's state is SI (m, rad, rad/s, s); the page shows m, mm, deg, deg/s, s, ms.
 * Live plots: uPlot (static/vendor/uplot), redrawn on animation frames at up to 25 per
 * second, each redraw one setData per plot over ring buffers. Plotly (loaded on demand)
 * draws the offline comparison and the replayed joint angles.
 */
import {
  api, CHANNELS, COST_TERMS, CHANNEL_COLORS, JOINT_COLORS, DEG, ctrlColor, ctrlLabel,
  fmt, fmtSig, fmtSci, fmtPct, fmtInput, fmtTicks, pow10, wrapDeg, escapeHtml, isNum,
  describeField, table3Html, openStream, viserUrl, loadPlotly, fmtDuration, fillRaceLegends,
} from "./lab.js";

const WINDOW_S = 10; // live plots show the last 10 s of simulated time
const DECIMATE = 2; // the stream sends every 2nd control sample (50 per second)
const KEEP = Math.ceil(((WINDOW_S + 3) * 100) / DECIMATE); // samples kept per series
const FRAME_HZ = 25; // plot redraws per second at most
const STORE_KEY = "mpclab-session";
const NUM_RE = /^[+-]?(\d+(\.\d*)?|\.\d+)([eE][+-]?\d+)?$/;
const LABEL_RE = /^[\p{L}\p{N}_ .,'()-]*$/u;
const POS = [0, 1, 2];
const ANG = [3, 4, 5];

const el = (id) => document.getElementById(id);
/* Writes only what changed: a repaint of text costs a lot in a software-rendered browser,
 * and most of the page's words stay the same between two state messages. */
const htmlCache = new WeakMap();
function setHtml(node, html) {
  if (htmlCache.get(node) === html) return;
  htmlCache.set(node, html);
  node.innerHTML = html;
}
function setText(node, text) {
  if (node.textContent !== text) node.textContent = text;
}
function setClass(node, cls) {
  if (node.className !== cls) node.className = cls;
}
const params = new URLSearchParams(location.search);

// ------------------------------------------------------------------ page state
const S = { key: null, role: null, base: "/api", id: null, followToken: null };
let info = null; // GET /api/info
let schema = null; // GET /openapi.json: the allowed ranges of every field
let config = null; // the configuration as the API gives it (degrees at the edge)
let lastState = null;
let lanes = []; // controller names of the session's lanes, primary first
let epoch = -1;
let T = 0.01; // control period [s]
let replay = null; // {run, frame, t: [...], ...} while a run is replayed
let cardLane = null; // which lane's metrics the cards show (a race has three)
let stream = null;

const stats = {
  plotUpdates: {}, flushes: 0, dataFlushes: 0, extendMs: 0, flushTimes: [], dataTimes: [],
  messages: 0, samples: 0, stateMessages: 0, sessionId: null, role: null, key: null,
  lanes: [], epoch: -1, replay: null, replayFrame: -1, frameHz: FRAME_HZ,
  plotRate: () => rateOf(stats.flushTimes), dataRate: () => rateOf(stats.dataTimes),
};
window.__mpclab = stats; // read by app/loadcheck.py and the browser tests

function rateOf(times) {
  const now = performance.now();
  const recent = times.filter((x) => now - x < 3000);
  if (recent.length < 2) return 0;
  return (recent.length - 1) / ((recent[recent.length - 1] - recent[0]) / 1000);
}

// ------------------------------------------------------------------ messages
/* Each message has a key (the field or action it is about): a new message replaces only
 * the one with its own key, so two changes in flight never overwrite each other's words. */
const shown = new Map();
function say(key, text, kind = "error", ms = null) {
  const box = el("messages");
  let item = shown.get(key);
  if (!item) {
    const div = document.createElement("div");
    const span = document.createElement("span");
    const close = document.createElement("button");
    close.type = "button";
    close.textContent = "×";
    close.setAttribute("aria-label", "dismiss");
    close.addEventListener("click", () => unsay(key));
    div.append(span, close);
    box.appendChild(div);
    item = { div, span, timer: null };
    shown.set(key, item);
  }
  item.div.className = `msg ${kind}`;
  item.span.textContent = text;
  clearTimeout(item.timer);
  const life = ms ?? (kind === "info" ? 3500 : kind === "busy" ? 0 : 20000);
  if (life) item.timer = setTimeout(() => unsay(key), life);
}
function unsay(key) {
  const item = shown.get(key);
  if (!item) return;
  clearTimeout(item.timer);
  item.div.remove();
  shown.delete(key);
}

function banner(html, kind = "") {
  const b = el("banner");
  b.hidden = !html;
  b.className = kind;
  b.innerHTML = html || "";
}

// ------------------------------------------------------------------ session
const enc = encodeURIComponent;

/* Two tabs of one browser get two sessions, even after "duplicate tab" (which copies
 * sessionStorage): before resuming the stored id, ask the other tabs whether one of them
 * holds it. */
const tabs = "BroadcastChannel" in window ? new BroadcastChannel("mpclab-tabs") : null;
const nonce = Math.random();
let claiming = null;
if (tabs) {
  tabs.onmessage = (ev) => {
    const m = ev.data || {};
    if (m.type === "who" && m.id) {
      if (S.id === m.id && S.role === "leader") tabs.postMessage({ type: "mine", id: m.id });
      else if (claiming && claiming.id === m.id && nonce < m.nonce) tabs.postMessage({ type: "mine", id: m.id });
    } else if (m.type === "mine" && claiming && claiming.id === m.id) {
      claiming.taken = true;
    }
  };
}
async function heldElsewhere(id) {
  if (!tabs) return false;
  claiming = { id, taken: false };
  tabs.postMessage({ type: "who", id, nonce });
  await new Promise((r) => setTimeout(r, 250));
  const taken = claiming.taken;
  claiming = null;
  return taken;
}

async function startSession() {
  const follow = params.get("follow");
  if (follow) {
    const sinfo = await api("GET", `/api/sessions/${enc(follow)}`);
    Object.assign(S, { key: follow, role: sinfo.role === "leader" ? "leader" : "follower", base: `/api/sessions/${enc(follow)}`,
      id: sinfo.id, followToken: sinfo.follow_token || follow });
    return sinfo;
  }
  if (params.get("shared") === "1") {
    Object.assign(S, { key: null, role: "shared", base: "/api", id: null, followToken: null });
    return { label: "shared arm" };
  }
  const stored = sessionStorage.getItem(STORE_KEY);
  if (stored && !(await heldElsewhere(stored))) {
    try {
      const sinfo = await api("GET", `/api/sessions/${enc(stored)}`);
      if (sinfo.role === "leader") {
        Object.assign(S, { key: stored, role: "leader", base: `/api/sessions/${enc(stored)}`, id: stored, followToken: sinfo.follow_token });
        return sinfo;
      }
    } catch (e) {
      if (e.status !== 404) throw e;
    }
  }
  const made = await api("POST", "/api/sessions", {});
  sessionStorage.setItem(STORE_KEY, made.id);
  Object.assign(S, { key: made.id, role: "leader", base: `/api/sessions/${enc(made.id)}`, id: made.id, followToken: made.follow_token });
  return made;
}

function applyRole(sinfo) {
  stats.sessionId = S.id;
  stats.role = S.role;
  stats.key = S.key;
  const chip = el("role");
  const text = { leader: "your lab", follower: "following (read-only)", shared: "shared arm" }[S.role];
  chip.textContent = text;
  chip.className = `chip ${S.role === "leader" ? "good" : S.role === "follower" ? "warn" : "info"}`;
  document.body.classList.toggle("follower", S.role === "follower");
  if (S.role === "follower") {
    const who = sinfo && sinfo.label ? `“${escapeHtml(sinfo.label)}”` : "a session";
    banner(`<span>Following ${who} read-only: you see its arm, plots and metrics; the controls are off.</span>`);
    document.querySelectorAll(".writer").forEach((x) => { x.disabled = true; x.classList.add("disabled"); });
  } else if (S.role === "shared") {
    banner('<span>You are on the <b>shared arm</b>: everyone who joins it drives the same robot.</span> <button type="button" id="btn-leave-shared" class="secondary">Leave the shared arm</button>');
    el("btn-leave-shared").addEventListener("click", () => { location.href = "/"; });
  }
  let link = "";
  if (S.followToken) link = `${location.origin}/?follow=${enc(S.followToken)}`;
  const a = el("share-link");
  if (link) {
    a.href = link;
    a.textContent = link;
  } else {
    a.removeAttribute("href");
    a.textContent = "the shared arm has no read-only link (anyone who joins it may drive it)";
    el("btn-copy-share").disabled = true;
  }
  if (S.role === "shared") {
    el("btn-shared").textContent = "Back to my own lab";
    el("shared-note").textContent = "leave the shared arm for a lab of your own";
  }
  if (sinfo && sinfo.label !== undefined && S.role !== "shared") el("label").value = sinfo.label || "";
  if (S.role === "shared") { el("label").value = "shared arm"; el("label").disabled = true; }
}

function sessionGone() {
  banner('<span>This lab was closed (it sat idle too long, or the server restarted).</span> <button type="button" id="btn-new-lab">Start a new lab</button>', "bad");
  el("btn-new-lab").addEventListener("click", () => {
    sessionStorage.removeItem(STORE_KEY);
    location.href = "/";
  });
}

// ------------------------------------------------------------------ fields: ranges and validation
function schemaProp(model, prop) {
  const p = schema && schema.components && schema.components.schemas[model] && schema.components.schemas[model].properties[prop];
  if (!p) return null;
  let s = p;
  if (s.anyOf) s = s.anyOf.find((x) => x.type && x.type !== "null") || s.anyOf[0];
  if (s.type === "array") s = s.items || {};
  return {
    min: s.minimum, max: s.maximum, exMin: s.exclusiveMinimum, exMax: s.exclusiveMaximum,
    int: s.type === "integer",
  };
}

/** What a numeric field accepts: {name, unit, min, max, exMin, exMax, int}. */
function specOf(input) {
  if (input.dataset.target !== undefined) {
    const i = Number(input.dataset.target);
    const name = CHANNELS[i];
    if (i < 3) {
      const lo = config ? config.mpc.position_min_m[i] : undefined;
      const hi = config ? config.mpc.position_max_m[i] : undefined;
      return { name: `target ${name}`, unit: "m", min: lo, max: hi, why: "the soft output bounds" };
    }
    const r = schemaProp("TargetIn", name) || { min: -180, max: 180 };
    return { name: `target ${name}`, unit: "deg", ...r };
  }
  if (input.id === "compare-duration") return { name: "simulated time", unit: "s", ...(schemaProp("CompareIn", "duration_s") || { min: 0.5, max: 60 }) };
  if (input.id === "tune-trials") return { name: "trials", unit: "trials", ...(schemaProp("StudyIn", "trials") || { min: 1, max: 200, int: true }) };
  if (input.id === "tune-duration") return { name: "simulated time per move", unit: "s", ...(schemaProp("StudyIn", "duration_s") || { min: 1, max: 30 }) };
  const path = input.dataset.path || input.dataset.vpath;
  const [group, prop] = path.split(".");
  const model = group === "pid" ? "PIDIn" : "MPCConfigIn";
  const spec = { ...(schemaProp(model, prop) || {}) };
  spec.name = input.dataset.name || prop;
  if (input.dataset.int) spec.int = true;
  if (input.dataset.vpath) {
    const i = Number(input.dataset.index);
    spec.name = `${input.closest("[data-vector]").dataset.name} ${input.dataset.label}`;
    if (prop === "mv_max_deg_s" && config) {
      spec.max = Math.min(spec.max ?? Infinity, config.limits.joint_speed_deg_s[i]);
      spec.why = `joint ${i + 1}'s speed limit`;
    }
  }
  if (prop === "control_horizon") {
    const p = parseNum(el("horizon-p").value);
    const pv = p.ok && Number.isInteger(p.value) ? p.value : config && config.mpc.prediction_horizon;
    if (pv) { spec.max = Math.min(spec.max ?? Infinity, pv); spec.why = `p = ${pv}`; }
  }
  spec.unit = { mv_max_deg_s: "deg/s", mv_rate_max_deg: rateUnit(), position_min_m: "m", position_max_m: "m", angle_min_deg: "deg", angle_max_deg: "deg", prediction_horizon: "samples", control_horizon: "samples", solve_time_limit_s: "s", kp: "N m s/rad", ki: "N m/rad", kd: "N m s²/rad" }[prop] || "";
  return spec;
}
function rateUnit() {
  return config && config.mpc.rate_bound_reading === "per_s2" ? "deg/s²" : "deg/s per control interval";
}

function allowedText(spec) {
  const lo = spec.exMin ?? spec.min;
  const hi = spec.exMax ?? spec.max;
  const l = spec.exMin !== undefined ? "(" : "[";
  const r = spec.exMax !== undefined ? ")" : "]";
  const kind = spec.int ? "an integer" : "a number";
  const unit = spec.unit && spec.unit !== "samples" ? ` ${spec.unit}` : "";
  if (lo === undefined && hi === undefined) return `${kind}`;
  const hiText = hi === undefined || hi === Infinity ? "∞" : fmtInput(hi);
  const loText = lo === undefined ? "−∞" : fmtInput(lo);
  return `${kind} in ${l}${loText}, ${hiText}${r}${unit}${spec.why ? ` (${spec.why})` : ""}`;
}

function parseNum(text) {
  const s = String(text).trim().replace(/^\u2212/, "-");
  if (!s) return { ok: false, empty: true };
  if (!NUM_RE.test(s)) return { ok: false };
  const v = Number(s);
  return Number.isFinite(v) ? { ok: true, value: v } : { ok: false };
}

/** {ok, value} or {ok: false, msg} for one numeric field, in the words of that field. */
function validate(input) {
  const spec = specOf(input);
  const text = input.value.trim();
  // the text the page showed for the server's value stands for that exact value
  // (an MV limit shown as 250 is the URDF's 249.9987 deg/s)
  if (input.dataset.exact !== undefined && text === fmtInput(Number(input.dataset.exact))) {
    return { ok: true, value: Number(input.dataset.exact), spec };
  }
  const p = parseNum(text);
  const allowed = allowedText(spec);
  if (!p.ok) {
    const what = p.empty ? "is empty" : `“${text}” is not a number`;
    return { ok: false, spec, msg: `${spec.name}: ${what}; allowed: ${allowed}` };
  }
  let v = p.value;
  if (spec.int && !Number.isInteger(v)) return { ok: false, spec, msg: `${spec.name}: ${text} is not a whole number${spec.unit === "trials" ? "" : " of samples"}; allowed: ${allowed}` };
  if (spec.max !== undefined && v > spec.max && fmtInput(v) === fmtInput(spec.max)) v = spec.max; // typed the shown maximum
  const below = (spec.min !== undefined && v < spec.min) || (spec.exMin !== undefined && v <= spec.exMin);
  const above = (spec.max !== undefined && v > spec.max) || (spec.exMax !== undefined && v >= spec.exMax);
  if (below || above) return { ok: false, spec, msg: `${spec.name}: ${text}${spec.unit && spec.unit !== "samples" ? " " + spec.unit : ""} is out of range; allowed: ${allowed}` };
  return { ok: true, value: v, spec };
}

function fieldMsgBox(input) {
  if (input.dataset.target !== undefined) return null;
  if (input.id === "compare-duration") return el("compare-duration-msg");
  if (input.id === "tune-trials" || input.id === "tune-duration") return el("tune-msg");
  const path = input.dataset.path || input.dataset.vpath;
  return document.querySelector(`.fieldmsg[data-msg-for="${path}"]`);
}
function markInvalid(input, msg) {
  input.classList.add("invalid");
  input.setAttribute("aria-invalid", "true");
  input.title = msg;
  input.dataset.msg = msg;
  refreshFieldMsg(input);
}
function clearInvalid(input) {
  if (!input.classList.contains("invalid")) return;
  input.classList.remove("invalid");
  input.removeAttribute("aria-invalid");
  input.title = "";
  delete input.dataset.msg;
  refreshFieldMsg(input);
}
function refreshFieldMsg(input) {
  const box = fieldMsgBox(input);
  if (!box) return;
  const path = input.dataset.path || input.dataset.vpath;
  const group = input.dataset.vpath ? document.querySelectorAll(`[data-vpath="${path}"]`) : [input];
  box.textContent = Array.from(group).map((i) => i.dataset.msg).filter(Boolean).join(" · ");
  if (box.textContent) { input.setAttribute("aria-describedby", box.id || (box.id = `msg-${path.replace(/\W/g, "-")}`)); }
}

// ------------------------------------------------------------------ the configuration
function getPath(obj, path) {
  return path.split(".").reduce((o, k) => (o == null ? undefined : o[k]), obj);
}
function setPath(obj, path, value) {
  const keys = path.split(".");
  let o = obj;
  keys.slice(0, -1).forEach((k) => { o[k] = o[k] || {}; o = o[k]; });
  o[keys[keys.length - 1]] = value;
  return obj;
}

function buildVectorInputs() {
  document.querySelectorAll("[data-vector]").forEach((box) => {
    const path = box.dataset.vector;
    const names = box.dataset.names ? box.dataset.names.split(",") : ["q1", "q2", "q3", "q4", "q5", "q6"];
    names.forEach((n, i) => {
      const label = document.createElement("label");
      label.textContent = n;
      const input = document.createElement("input");
      input.id = `${path.replace(/\./g, "-")}-${i}`;
      input.className = "writer num";
      input.inputMode = "decimal";
      input.autocomplete = "off";
      input.dataset.vpath = path;
      input.dataset.index = String(i);
      input.dataset.label = n;
      input.setAttribute("aria-label", `${box.dataset.name} ${n}`);
      label.appendChild(input);
      box.appendChild(label);
    });
  });
}

const pending = new Set(); // config paths with a change in flight
let forceRender = false;

function renderConfig(cfg, opts = {}) {
  if (!cfg) return;
  config = cfg;
  const force = opts.force || forceRender;
  forceRender = false;
  const restored = new Set();
  const active = document.activeElement;
  document.querySelectorAll("select[data-path]").forEach((s) => {
    if (s === active && !force) return;
    if (pending.has(s.dataset.path)) return;
    let v = getPath(cfg, s.dataset.path);
    if (s.id === "controller" && lastState && lastState.mode === "race") v = "race";
    if (v !== undefined && v !== null) s.value = String(v);
  });
  document.querySelectorAll("input[data-path], input[data-vpath]").forEach((input) => {
    const path = input.dataset.path || input.dataset.vpath;
    if (pending.has(path)) return;
    if (!force && (input === active || input.classList.contains("invalid") || input.dataset.dirty === "1")) return;
    let v = getPath(cfg, path);
    if (input.dataset.vpath && Array.isArray(v)) v = v[Number(input.dataset.index)];
    if (!isNum(v)) return;
    input.dataset.exact = String(v);
    input.value = fmtInput(v);
    input.dataset.dirty = "0";
    if (input.classList.contains("invalid")) restored.add(path);
    clearInvalid(input);
  });
  for (const path of restored) if (!document.querySelector(`[data-path="${path}"].invalid, [data-vpath="${path}"].invalid`)) unsay(path);
  el("rate-unit").textContent = `[${rateUnit()}]`;
  el("rate-active").textContent = `Active reading: ${cfg.rate_bound_active.replace("<=", "≤")}`;
  el("horizon-note").textContent = `one sample is ${fmt(cfg.mpc.sample_time_s * 1e3, 0)} ms: p = ${cfg.mpc.prediction_horizon} looks ${fmt(cfg.mpc.prediction_horizon * cfg.mpc.sample_time_s * 1e3, 0)} ms ahead, m = ${cfg.mpc.control_horizon} moves are free`;
  T = cfg.mpc.sample_time_s || T;
  renderOptionNotes();
  updateLegends();
}

function renderOptionNotes() {
  document.querySelectorAll(".optnote").forEach((n) => {
    const sel = el(n.dataset.for);
    const opt = sel && sel.options[sel.selectedIndex];
    n.textContent = opt && opt.dataset.note ? opt.dataset.note : "";
  });
}

function describeChange(path, value) {
  const input = document.querySelector(`[data-path="${path}"]`) || document.querySelector(`[data-vpath="${path}"]`);
  const name = input ? (input.dataset.name || input.closest("[data-vector]")?.dataset.name || path) : path;
  if (Array.isArray(value)) return `${name}s = [${value.map((v) => fmtInput(v)).join(", ")}]`;
  if (input && input.tagName === "SELECT") return `${input.dataset.name || path}: ${input.options[input.selectedIndex]?.text}`;
  return `${name} = ${fmtInput(value)}`;
}

function fieldsOfError(fields) {
  // "mpc.mv_max_deg_s[2]" -> the input of joint 3; "mpc.control_horizon" -> #horizon-m
  const out = [];
  for (const d of fields || []) {
    const m = /^(.*?)(?:\[(\d+)\])?$/.exec(d.field || "");
    if (!m) continue;
    const path = m[1];
    let inputs = m[2] !== undefined
      ? [document.querySelector(`[data-vpath="${path}"][data-index="${m[2]}"]`)]
      : Array.from(document.querySelectorAll(`[data-path="${path}"], [data-vpath="${path}"]`));
    inputs = inputs.filter(Boolean);
    out.push({ d, inputs });
  }
  return out;
}

async function commitConfig(path) {
  const inputs = Array.from(document.querySelectorAll(`input[data-path="${path}"], input[data-vpath="${path}"]`));
  const results = inputs.map((i) => [i, validate(i)]);
  const bad = results.filter(([, r]) => !r.ok);
  results.forEach(([i, r]) => (r.ok ? clearInvalid(i) : markInvalid(i, r.msg)));
  if (bad.length) {
    say(path, bad.map(([, r]) => r.msg).join("; "), "error");
    return;
  }
  const value = inputs[0].dataset.vpath ? results.map(([, r]) => r.value) : results[0][1].value;
  const current = getPath(config, path);
  const same = Array.isArray(value) ? value.every((v, k) => v === current[k]) : value === current;
  if (same) {
    inputs.forEach((i) => { i.value = fmtInput(Array.isArray(current) ? current[Number(i.dataset.index)] : current); i.dataset.dirty = "0"; });
    unsay(path);
    return;
  }
  await sendConfig(path, value, inputs);
}

async function sendConfig(path, value, inputs = []) {
  const body = setPath({}, path, value);
  pending.add(path);
  inputs.forEach((i) => i.classList.add("pending"));
  // new horizons compile a new QP function once (then it is cached): say so when slow
  const slow = setTimeout(() => say(path, `${describeChange(path, value)}: building the controller (a new horizon compiles once, up to a minute); the arm keeps running…`, "busy"), 700);
  try {
    const cfg = await api("PUT", `${S.base}/config`, body);
    clearTimeout(slow);
    pending.delete(path);
    inputs.forEach((i) => { i.classList.remove("pending"); i.dataset.dirty = "0"; clearInvalid(i); });
    renderConfig(cfg);
    renderConfigPath(cfg, path);
    say(path, `applied: ${describeChange(path, value)}`, "info");
    // an m typed while p was too small for it goes now that p allows it
    if (path === "mpc.prediction_horizon" && el("horizon-m").dataset.dirty === "1") commitConfig("mpc.control_horizon");
  } catch (e) {
    clearTimeout(slow);
    pending.delete(path);
    inputs.forEach((i) => i.classList.remove("pending"));
    const hits = fieldsOfError(e.fields);
    hits.forEach(({ d, inputs: ins }) => ins.forEach((i) => markInvalid(i, describeField(d))));
    if (!hits.some((h) => h.inputs.length)) inputs.forEach((i) => markInvalid(i, e.message));
    say(path, e.message, "error");
  }
}
function renderConfigPath(cfg, path) {
  document.querySelectorAll(`input[data-path="${path}"], input[data-vpath="${path}"]`).forEach((input) => {
    let v = getPath(cfg, path);
    if (input.dataset.vpath && Array.isArray(v)) v = v[Number(input.dataset.index)];
    if (!isNum(v)) return;
    input.dataset.exact = String(v);
    input.value = fmtInput(v);
  });
}

// ------------------------------------------------------------------ controls
async function action(key, fn, okText) {
  try {
    const out = await fn();
    if (okText) say(key, okText, "info");
    return out;
  } catch (e) {
    say(key, e.message, "error");
    return null;
  }
}

function stepNumber(input, dir) {
  const t = input.dataset.target;
  const step = input.dataset.int ? 1 : t !== undefined ? (Number(t) < 3 ? 0.01 : 1) : null;
  if (!step) return false;
  const p = parseNum(input.value);
  if (!p.ok) return false;
  const v = Math.round((p.value + dir * step) / step) * step;
  input.value = step < 1 ? fmt(v, 3) : String(Math.round(v));
  input.dispatchEvent(new Event("input"));
  return true;
}

function wireControls() {
  // numeric config fields: check while typing, send on change (Enter or leaving the field)
  document.querySelectorAll("input[data-path], input[data-vpath]").forEach((input) => {
    const path = input.dataset.path || input.dataset.vpath;
    input.addEventListener("input", () => {
      input.dataset.dirty = "1";
      const r = validate(input);
      if (r.ok) clearInvalid(input); else markInvalid(input, r.msg);
      if (r.ok && input.dataset.exact !== undefined && r.value === Number(input.dataset.exact)) { input.dataset.dirty = "0"; }
      if (!document.querySelector(`[data-path="${path}"].invalid, [data-vpath="${path}"].invalid`)) unsay(path);
    });
    input.addEventListener("change", () => commitConfig(path));
    input.addEventListener("keydown", (ev) => {
      if (ev.key === "ArrowUp" || ev.key === "ArrowDown") { if (stepNumber(input, ev.key === "ArrowUp" ? 1 : -1)) ev.preventDefault(); }
      if (ev.key === "Escape") { // back to the value in effect
        const v = Number(input.dataset.exact);
        if (isNum(v)) { input.value = fmtInput(v); input.dataset.dirty = "0"; clearInvalid(input); unsay(path); }
      }
    });
  });
  // p bounds m: re-check m when p changes
  el("horizon-p").addEventListener("input", () => {
    const m = el("horizon-m");
    const r = validate(m);
    if (r.ok) { clearInvalid(m); unsay("mpc.control_horizon"); }
    else if (m.dataset.dirty === "1" || m.classList.contains("invalid")) markInvalid(m, r.msg);
  });
  document.querySelectorAll("select[data-path]").forEach((sel) => {
    sel.addEventListener("change", () => {
      renderOptionNotes();
      const path = sel.dataset.path;
      if (path === "controller") {
        forceRender = true;
        action("controller", () => api("POST", `${S.base}/controller`, { name: sel.value }).then(renderConfig), `controller: ${ctrlLabel(sel.value)}`);
        return;
      }
      sendConfig(path, sel.value);
    });
  });
  el("mode").addEventListener("change", () => {
    const mode = el("mode").value;
    say("mode", mode === "race" ? "starting the race: building three controllers…" : `switching to ${ctrlLabel(mode)}…`, "busy");
    action("mode", () => api("POST", `${S.base}/mode`, { mode }).then((s) => { renderState(s); return s; }),
      mode === "race" ? "race: LMPC, AMPC and NMPC on the same target" : `${ctrlLabel(mode)} only`);
  });
  el("btn-pause").addEventListener("click", () => {
    const paused = lastState && lastState.paused;
    action("pause", () => api("POST", `${S.base}/${paused ? "resume" : "pause"}`).then(renderState));
  });
  el("btn-reset").addEventListener("click", () => {
    action("reset", () => api("POST", `${S.base}/reset`).then(renderState), "reset: t = 0 at the start joints, counters from zero");
  });
  el("speed").addEventListener("change", () => {
    action("speed", () => api("POST", `${S.base}/speed`, { mode: el("speed").value }).then(renderState));
  });
  for (const name of ["paper", "standard"]) {
    el(`preset-${name}`).addEventListener("click", () => {
      forceRender = true;
      action("preset", () => api("POST", `${S.base}/preset`, { name }).then((cfg) => renderConfig(cfg, { force: true })),
        name === "paper" ? "the paper's settings (Tables 1-2) are loaded" : "the standard scenario, from t = 0");
    });
  }
  // target
  document.querySelectorAll("#target-fields input").forEach((input) => {
    input.addEventListener("input", () => {
      input.dataset.dirty = "1";
      const r = validate(input);
      if (r.ok) clearInvalid(input); else markInvalid(input, r.msg);
      if (!document.querySelector("#target-fields input.invalid")) unsay("target");
    });
    input.addEventListener("keydown", (ev) => {
      if (ev.key === "Enter") setTargetFromFields();
      if (ev.key === "ArrowUp" || ev.key === "ArrowDown") { if (stepNumber(input, ev.key === "ArrowUp" ? 1 : -1)) ev.preventDefault(); }
      if (ev.key === "Escape") { input.dataset.dirty = "0"; clearInvalid(input); if (lastState) renderTargetFields(lastState, true); }
    });
  });
  el("btn-target").addEventListener("click", setTargetFromFields);
  // session
  el("label").addEventListener("input", () => { el("label").dataset.dirty = "1"; });
  el("label").addEventListener("change", setLabel);
  el("label").addEventListener("keydown", (ev) => { if (ev.key === "Enter") setLabel(); });
  el("btn-copy-share").addEventListener("click", async () => {
    const link = el("share-link").href;
    try {
      await navigator.clipboard.writeText(link);
      say("share", "read-only link copied", "info");
    } catch (e) {
      const r = document.createRange();
      r.selectNodeContents(el("share-link"));
      getSelection().removeAllRanges();
      getSelection().addRange(r);
      say("share", "the link is selected: copy it with Ctrl+C", "info");
    }
  });
  el("btn-shared").addEventListener("click", () => { location.href = S.role === "shared" ? "/" : "/?shared=1"; });
  // scene
  document.querySelectorAll("[data-scene]").forEach((box) => {
    box.addEventListener("change", () => {
      action("scene", () => api("PUT", `${S.base}/scene`, { [box.dataset.scene]: box.checked }));
    });
  });
  // panel on/off (a projector gets the plots wider)
  el("btn-panel").addEventListener("click", () => setPanel(document.body.classList.contains("nopanel")));
  if (localStorage.getItem("mpclab-panel") === "hidden") setPanel(false);
}

function setPanel(show) {
  document.body.classList.toggle("nopanel", !show);
  el("btn-panel").setAttribute("aria-expanded", String(show));
  el("btn-panel").textContent = show ? "Hide controls" : "Show controls";
  localStorage.setItem("mpclab-panel", show ? "shown" : "hidden");
}

async function setLabel() {
  const input = el("label");
  const label = input.value.trim();
  const msg = el("label-msg");
  if (label.length > 40 || !LABEL_RE.test(label)) {
    input.classList.add("invalid");
    msg.textContent = "A name may hold letters, digits, spaces and . , ' ( ) - (40 at most).";
    return;
  }
  input.classList.remove("invalid");
  msg.textContent = "";
  if (lastState && lastState.label === label) { input.dataset.dirty = "0"; return; }
  const ok = await action("label", () => api("PUT", `${S.base}/label`, { label }), label ? `name: ${label}` : "name cleared");
  if (ok) input.dataset.dirty = "0";
}

// ------------------------------------------------------------------ target
let targetCheck = null; // the target just set, until the diagnostics have judged it

function renderTargetFields(s, force = false) {
  const active = document.activeElement;
  const t = s.target_deg;
  document.querySelectorAll("#target-fields input").forEach((input) => {
    const i = Number(input.dataset.target);
    if (!force && (input === active || input.dataset.dirty === "1" || input.classList.contains("invalid"))) return;
    input.value = i < 3 ? fmt(t[i], 3) : fmt(t[i], 1);
    input.dataset.dirty = "0";
    clearInvalid(input);
  });
}

function setTargetFromFields() {
  const inputs = Array.from(document.querySelectorAll("#target-fields input"));
  const results = inputs.map((i) => [i, validate(i)]);
  results.forEach(([i, r]) => (r.ok ? clearInvalid(i) : markInvalid(i, r.msg)));
  const bad = results.filter(([, r]) => !r.ok);
  if (bad.length) {
    say("target", `Not sent: ${bad.map(([, r]) => r.msg).join("; ")}`, "error");
    targetStatus([["bad", `Not sent: ${bad.map(([, r]) => r.msg).join("; ")}`]]);
    return;
  }
  const v = results.map(([, r]) => r.value);
  const body = { x: v[0], y: v[1], z: v[2], roll: v[3], pitch: v[4], yaw: v[5] };
  api("POST", `${S.base}/target`, body).then((s) => {
    inputs.forEach((i) => { i.dataset.dirty = "0"; });
    unsay("target");
    targetCheck = { pose: [v[0], v[1], v[2], v[3] / DEG, v[4] / DEG, v[5] / DEG], at: performance.now() };
    renderState(s);
  }).catch((e) => {
    (e.fields || []).forEach((d) => {
      const f = inputs.find((i) => CHANNELS[Number(i.dataset.target)] === String(d.field).replace(/_(m|deg)$/, ""));
      if (f) markInvalid(f, describeField(d));
    });
    say("target", `Target refused: ${e.message}`, "error");
    targetStatus([["bad", `Target refused: ${e.message}`]]);
  });
}

function targetStatus(lines) {
  const box = el("target-status");
  const worst = lines.some(([k]) => k === "bad") ? "bad" : lines.some(([k]) => k === "warn") ? "warn" : "";
  setClass(box, `status ${worst}`);
  setHtml(box, lines.map(([, text]) => `<span class="line">${escapeHtml(text)}</span>`).join(""));
}

function rpyMatrix(r, p, y) {
  const [cr, sr, cp, sp, cy, sy] = [Math.cos(r), Math.sin(r), Math.cos(p), Math.sin(p), Math.cos(y), Math.sin(y)];
  return [
    [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
    [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
    [-sp, cp * sr, cp * cr],
  ];
}
/** The angle [deg] of the rotation from one rpy orientation to another. */
function rotationAngleDeg(a, b) {
  const A = rpyMatrix(a[0], a[1], a[2]);
  const B = rpyMatrix(b[0], b[1], b[2]);
  let tr = 0;
  for (let i = 0; i < 3; i++) for (let k = 0; k < 3; k++) tr += A[k][i] * B[k][i];
  return Math.acos(Math.max(-1, Math.min(1, (tr - 1) / 2))) * DEG;
}

function renderTargetState(s) {
  if (replay) return;
  const lines = [];
  const d = s.diagnostics || {};
  const reach = d.target;
  const judged = !targetCheck || (performance.now() - targetCheck.at > 700 && targetCheck.pose.every((v, i) => Math.abs(v - s.target[i]) < 1e-6));
  if (targetCheck && performance.now() - targetCheck.at > 700) targetCheck = null;
  if (!judged) lines.push(["", "Target set; checking whether the arm can reach it…"]);
  else if (reach && reach.reachable === false) {
    if (isNum(reach.wrist_distance_m) && reach.wrist_distance_m > reach.max_reach_m) {
      lines.push(["bad", `This target cannot be reached: it puts the wrist centre ${fmt(reach.wrist_distance_m * 1e3, 0)} mm from the shoulder, and the arm reaches ${fmt(reach.max_reach_m * 1e3, 0)} mm. The arm stops as near as it can.`]);
    } else {
      lines.push(["bad", "This target cannot be reached within the joint ranges: no joint angles give this pose. The arm stops as near as it can."]);
    }
  }
  const y = s.y;
  if (y && s.target) {
    const dp = Math.hypot(y[0] - s.target[0], y[1] - s.target[1], y[2] - s.target[2]) * 1e3;
    const da = rotationAngleDeg(y.slice(3), s.target.slice(3));
    const far = dp > 5 || da > 2;
    const moving = Math.max(...(s.u || [0]).map((v) => Math.abs(v))) * DEG;
    const age = s.t - s.move_start_s;
    const stalled = far && judged && age > 2 && moving < 0.5 && !s.paused;
    const mm = dp < 0.01 ? "< 0.01" : fmtSig(dp, 3);
    const dg = da < 0.01 ? "< 0.01" : fmtSig(da, 3);
    const who = s.mode === "race" ? ` (${ctrlLabel(lanes[0])})` : "";
    if (stalled) lines.push(["bad", `Not reached: the arm has stopped ${mm} mm and ${dg} deg from the target${who} (its joint speeds are below 0.5 deg/s). Look for an active bound under Equations, or a pose the arm cannot hold.`]);
    else lines.push([far && judged && reach && reach.reachable === false ? "bad" : "", `tool0 is ${mm} mm and ${dg} deg from the target${who}.`]);
  }
  // core.metrics.stability over the last seconds of each lane: a loop that oscillates,
  // saturates or diverges is said in words, with the joint and the cause
  for (const [name, lane] of Object.entries(s.lanes || {})) {
    const v = lane.stability;
    if (!v || !v.verdict || v.verdict === "stable") continue;
    const who = s.mode === "race" ? `${ctrlLabel(name)}: ` : "";
    const span = isNum(v.window_s) ? ` over the last ${fmt(v.window_s, 1)} s` : "";
    lines.push(["bad", `${who}The closed loop looks ${v.verdict}${span}: ${v.reason}.`]);
  }
  if (d.near_singular) lines.push(["warn", `The arm is near a singularity (Jacobian condition number ${d.condition_number >= 1e4 ? fmtSci(d.condition_number, 1) : fmtSig(d.condition_number, 3)}): some directions need very fast joints.`]);
  targetStatus(lines);
}

// ------------------------------------------------------------------ header chips
let rtHist = [];
function renderChips(s) {
  setText(el("st-t"), `t = ${fmt(s.t, 2)} s`);
  const L = s.loop || {};
  const loop = el("st-loop");
  setText(loop, `loop: ${L.late_steps ?? "–"} late of ${L.steps ?? "–"}`);
  loop.title = `this session since its last reset: ${L.late_steps} of ${L.steps} steps started more than one 10 ms period late; ` +
    `max lag ${fmt((L.max_lag_s || 0) * 1e3, 1)} ms; ${L.resyncs} resyncs; ${L.deadline_misses} steps took longer than 10 ms (deadline misses). Reset starts them from zero.`;
  setClass(loop, `chip num ${L.late_fraction > 0.01 || L.resyncs > 0 ? "bad" : ""}`);
  // simulated time against wall time, over the last 3 s
  const now = performance.now() / 1000;
  const prev = rtHist[rtHist.length - 1];
  if (prev && (prev.epoch !== s.epoch || s.t < prev.t)) rtHist = []; // a reset: measure anew
  rtHist.push({ epoch: s.epoch, w: now, t: s.t, misses: L.deadline_misses || 0, late: L.late_steps || 0, resyncs: L.resyncs || 0, live: !s.paused && !s.idle_paused });
  rtHist = rtHist.filter((h) => now - h.w <= 3.2);
  const first = rtHist[0];
  const span = now - first.w;
  const ratio = span > 0.9 ? (s.t - first.t) / span : null;
  stats.realtimeRatio = ratio;
  const rt = el("st-rt");
  // a session whose step raised is stopped by the server (the others go on): said in words
  if (s.fault) say("fault", s.fault, "error"); else unsay("fault");
  if (s.fault) { setText(rt, "stopped"); setClass(rt, "chip bad"); rt.title = s.fault; }
  else if (s.paused) { setText(rt, "paused"); setClass(rt, "chip warn"); rt.title = "paused: Resume goes on"; }
  else if (s.idle_paused) { setText(rt, "paused while idle"); setClass(rt, "chip warn"); rt.title = "nobody watched this lab for a while: it goes on when watched"; }
  else if (s.realtime && isNum(s.realtime.factor)) {
    // the server measures its own pace (simulated s per wall s at the loop)
    const R = s.realtime;
    stats.realtimeRatio = R.factor;
    if (s.speed === "fast") { setText(rt, `fast (×${fmtSig(R.factor, 2)})`); setClass(rt, "chip info"); rt.title = "as fast as the server can: simulated time runs this many times faster than the clock"; }
    else if (R.behind) {
      const short = /deadline/.test(R.cause || "") ? "deadline misses" : /overload/.test(R.cause || "") ? "server overloaded" : "slow loop";
      setText(rt, `behind real time (×${fmt(R.factor, 2)}): ${short}`);
      setClass(rt, "chip bad");
      rt.title = `${R.cause || "the loop cannot keep up"}; the simulation runs at ×${fmt(R.factor, 2)} of real time`;
    } else { setText(rt, `real time (×${fmt(R.factor, 2)})`); setClass(rt, "chip good"); rt.title = "simulated time keeps up with the clock"; }
  }
  else if (ratio === null || !rtHist.every((h) => h.live)) { setText(rt, s.speed === "fast" ? "fast" : "real time"); setClass(rt, "chip"); rt.title = "measuring…"; }
  else if (s.speed === "fast") { setText(rt, `fast (×${fmtSig(ratio, 2)})`); setClass(rt, "chip info"); rt.title = "as fast as the server can: simulated time runs this many times faster than the clock"; }
  else if (ratio < 0.9) {
    const misses = (L.deadline_misses || 0) - first.misses;
    const late = (L.late_steps || 0) - first.late;
    const cause = misses > 0 ? "deadline misses" : late > 0 ? "server overloaded" : "slow loop";
    setText(rt, `behind real time (×${fmt(ratio, 2)}): ${cause}`);
    setClass(rt, "chip bad");
    rt.title = misses > 0
      ? `${misses} steps in the last ${fmt(span, 0)} s took longer than the 10 ms sample time (the controller's solve: see the controller-time plot); the simulation runs at ×${fmt(ratio, 2)} of real time.`
      : `the server's loop is late (${late} late steps in ${fmt(span, 0)} s): too many sessions for this machine?`;
  } else { setText(rt, `real time (×${fmt(ratio, 2)})`); setClass(rt, "chip good"); rt.title = "simulated time keeps up with the clock"; }
  const d = s.diagnostics || {};
  const arm = el("st-arm");
  if (d.target && d.target.reachable === false) { setText(arm, "target unreachable"); setClass(arm, "chip bad"); }
  else if (d.near_singular) { setText(arm, "near singular"); setClass(arm, "chip warn"); }
  else { setText(arm, "arm ok"); setClass(arm, "chip good"); }
  arm.title = `Jacobian condition number ${fmtSig(d.condition_number, 3)}${d.target ? `; target ${d.target.reachable ? "reachable" : "unreachable"}` : ""} (details under the target fields)`;
  setText(el("st-viewers"), `${s.viewers} viewer${s.viewers === 1 ? "" : "s"}`);
  const pr = stats.plotRate();
  setText(el("st-plots"), `plots ${fmt(pr, 0)}/s`);
  el("st-plots").title = `live plot redraws per second in this page (new data drawn ${fmt(stats.dataRate(), 1)} times a second)`;
}

// ------------------------------------------------------------------ state
function renderState(s) {
  if (!s || !s.loop) return;
  lastState = s;
  const names = Object.keys(s.lanes || {});
  if (names.join() !== lanes.join()) setLanes(names);
  renderChips(s);
  if (document.activeElement !== el("mode")) el("mode").value = s.mode;
  if (document.activeElement !== el("speed")) el("speed").value = s.speed;
  if (document.activeElement !== el("controller") && !pending.has("controller")) {
    const v = s.mode === "race" ? "race" : s.controller;
    if (el("controller").value !== v) { el("controller").value = v; renderOptionNotes(); }
  }
  el("controller").title = s.mode === "race" ? "a race runs all three: choosing one here leaves the race" : "";
  setText(el("btn-pause"), s.paused ? "Resume" : "Pause");
  if (document.activeElement !== el("label") && S.role !== "shared" && s.label !== undefined && el("label").dataset.dirty !== "1") el("label").value = s.label || "";
  renderTargetFields(s);
  renderTargetState(s);
  if (!replay) {
    renderCards(s);
    if (tabShown("equations")) renderEquations(s);
  }
  setText(el("move-since"), replay ? "replay: the frame under the slider" : `since t = ${fmt(s.move_start_s, 2)} s (the last set-point; a drag counts from where it ended)`);
  for (const name of names) {
    const ls = s.lanes[name].last_step;
    predicted[name] = ls && ls.predicted ? { t0: s.t, rows: ls.predicted } : null;
  }
  renderLesson(s);
  renderRuns(s.runs || []);
  renderCompareStatus(s.compare);
  if (s.mode !== "race") setHtml(el("table3"), '<p class="note">Choose Mode: race to run LMPC, AMPC and NMPC side by side; Table 3 of their current move shows here, updated every second.</p>');
}

// ------------------------------------------------------------------ metric cards
function cardCell(v, text, unit, naTitle) {
  if (text === null) return `<td class="v na" title="${escapeHtml(naTitle)}">–</td>`;
  return `<td class="v">${text}${unit ? ` ${unit}` : ""}</td>`;
}
function small(v, unit, digits = 3) {
  if (!isNum(v)) return null;
  const lim = 10 ** -digits;
  if (Math.abs(v) < lim) return `< ${fmt(lim, digits)}`;
  return fmtSig(v, 3);
}
function renderLaneButtons() {
  const box = el("metrics-lanes");
  if (lanes.length < 2) { box.innerHTML = ""; return; }
  box.innerHTML = lanes.map((n) => `<button type="button" class="secondary" data-lane="${n}" aria-pressed="${n === cardLane}" style="color:${ctrlColor(n)}">${ctrlLabel(n)}</button>`).join("");
  box.querySelectorAll("button").forEach((b) => b.addEventListener("click", () => {
    cardLane = b.dataset.lane;
    renderLaneButtons();
    if (lastState && !replay) renderCards(lastState);
  }));
}

const ROW_NAMES = ["rise 10-90 %", "overshoot", "accuracy", "RMSE", "settling 2 %", "final error"];
function cardsShell(head, body, names = ROW_NAMES) {
  return `<div class="labels" aria-hidden="true"><div class="lh">${head}</div>${names.map((n) => `<div class="lr">${n}</div>`).join("")}</div>${body}`;
}
function channelCard(ch, j, sub, values, cls = "") {
  const pos = j < 3;
  const rows = values.map(([text, unit, title], k) => (text === null
    ? `<tr><td class="l">${ROW_NAMES[k]}</td><td class="v na" title="${escapeHtml(title)}">–</td></tr>`
    : `<tr><td class="l">${ROW_NAMES[k]}</td><td class="v">${text}${unit ? ` ${unit}` : ""}</td></tr>`)).join("");
  return `<div class="card ch${cls}" data-channel="${ch}"><h3><span>${ch} [${pos ? "m" : "deg"}]</span><span class="sub">${sub}</span></h3><table>${rows}</table></div>`;
}
function sideCard(ch, title, sub, rows, cls = "") {
  const body = rows.map(([n, text, unit, t]) => (text === null || text === "–"
    ? `<tr><td class="l">${n}</td><td class="v na" title="${escapeHtml(t || "no samples yet")}">–</td></tr>`
    : `<tr><td class="l">${n}</td><td class="v">${text}${unit ? ` ${unit}` : ""}</td></tr>`)).join("");
  return `<div class="card side${cls}" data-channel="${ch}"><h3><span>${title}</span><span class="sub">${sub}</span></h3><table>${body}</table></div>`;
}

function renderCards(s) {
  const lane = s.lanes && s.lanes[cardLane] ? s.lanes[cardLane] : s;
  const m = lane.metrics;
  const cards = el("cards");
  if (!m || !m.channels) {
    setHtml(cards, cardsShell("", CHANNELS.map((ch, j) => channelCard(ch, j, "waiting…", ROW_NAMES.map(() => [null, "", "no samples yet"]))).join("") +
      sideCard("orientation", "orientation", "", []) + sideCard("solver", "solve time", "", [])));
    return;
  }
  const naStep = "not applicable: this channel's step is below 1 cm or 1 deg";
  const parts = CHANNELS.map((ch, j) => {
    const c = m.channels[ch] || {};
    const pos = j < 3;
    const stepV = pos ? c.step * 1e3 : c.step * DEG;
    const step = !isNum(stepV) || Math.abs(stepV) < 0.05 ? "no step" : `${fmt(stepV, 1)} ${pos ? "mm" : "deg"} step`;
    const na = c.applicable === false ? naStep : "not reached yet";
    const u = pos ? "mm" : "deg";
    return channelCard(ch, j, step, [
      [isNum(c.rise_time_s) ? fmt(c.rise_time_s, 3) : null, "s", na],
      [isNum(c.overshoot_pct) ? fmt(c.overshoot_pct, 2) : null, "%", na],
      [isNum(c.accuracy_pct) ? fmtPct(c.accuracy_pct, 2) : null, "%", na],
      [small(pos ? c.rmse_m * 1e3 : c.rmse_rad * DEG, u), u, "no samples yet"],
      [isNum(c.settling_time_s) ? fmt(c.settling_time_s, 2) : null, "s", na],
      [small(pos ? c.final_error_mm : c.final_error_deg, u), u, "no samples yet"],
    ], isNum(c.settling_time_s) ? " done" : "");
  });
  const o = m.orientation || {};
  parts.push(sideCard("orientation", "orientation", "rotation angle", [
    ["initial error", small(o.initial_error_deg, "deg"), "deg"], ["RMSE", small(o.rmse_deg, "deg"), "deg"], ["final error", small(o.final_error_deg, "deg"), "deg"]]));
  const st = m.solve_time || {};
  const ms = (v) => (isNum(v) ? fmtSig(v * 1e3, 3) : null);
  const cnt = (v) => (isNum(v) ? String(v) : null);
  parts.push(sideCard("solver", "solve time", ctrlLabel(lane.controller || s.controller), [
    ["median", ms(st.median_s), "ms"], ["p99", ms(st.p99_s), "ms"], ["max", ms(st.max_s), "ms"],
    ["over 10 ms", cnt(st.deadline_misses), ""], ["fallbacks", cnt(m.fallbacks), ""], ["failed solves", cnt(m.failed_solves), ""]]));
  setHtml(cards, cardsShell("", parts.join("")));
}

// ------------------------------------------------------------------ live plots (uPlot)
/* Ring buffers of the stream, per lane: y [m, deg], target, u [deg/s], cost, solve [ms],
 * iterations. The plots' data arrays ARE these arrays (no copy per frame). */
const buf = { t: [], lanes: {}, version: 0, lastT: null, lastWall: 0, events: [], prev: {} };
const predicted = {};
let plots = []; // [{id, u, kind, data, visible, range}]
let xMin = 0, xMax = WINDOW_S, nowT = null;
let frameMin = 1000 / FRAME_HZ;

function laneBuf() {
  const cols = (n) => Array.from({ length: n }, () => []);
  return { y: cols(6), tg: cols(6), u: cols(6), cost: cols(4), solve: [], iter: [] };
}
function clearBuffers() {
  buf.t.length = 0;
  buf.lanes = {};
  for (const n of lanes) buf.lanes[n] = laneBuf();
  buf.events = [];
  buf.prev = {};
  buf.lastT = null;
  buf.version += 1;
  rtHist = [];
  for (const k of Object.keys(predicted)) predicted[k] = null;
  if (!replay) rebuildPlots();
}
function setLanes(names) {
  lanes = names;
  stats.lanes = names.slice();
  if (!cardLane || !names.includes(cardLane)) cardLane = names[0];
  renderLaneButtons();
  for (const n of names) if (!buf.lanes[n]) buf.lanes[n] = laneBuf();
  for (const n of Object.keys(buf.lanes)) if (!names.includes(n)) delete buf.lanes[n];
  // a new lane joins with empty history: pad it to the common time axis
  for (const n of names) {
    const b = buf.lanes[n];
    const pad = buf.t.length - b.solve.length;
    if (pad > 0) for (const arr of [...b.y, ...b.tg, ...b.u, ...b.cost, b.solve, b.iter]) arr.unshift(...new Array(pad).fill(null));
  }
  if (!replay) rebuildPlots();
}

function trimBuffers() {
  const extra = buf.t.length - KEEP;
  if (extra < 50) return;
  buf.t.splice(0, extra);
  for (const b of Object.values(buf.lanes)) for (const arr of [...b.y, ...b.tg, ...b.u, ...b.cost, b.solve, b.iter]) arr.splice(0, extra);
  const t0 = buf.t[0];
  buf.events = buf.events.filter((e) => e.t >= t0);
}

function onSamples(msg) {
  if (msg.epoch !== epoch) { epoch = msg.epoch; stats.epoch = epoch; clearBuffers(); }
  // a race sends every lane in `lanes`; one controller sends its fields at the top level
  const laneMsgs = msg.lanes || { [lanes[0] || (lastState && lastState.controller) || "lane"]: msg };
  const names = Object.keys(laneMsgs);
  if (!names.length || !msg.t.length) return;
  if (names.join() !== lanes.join()) setLanes(names);
  stats.samples += msg.t.length;
  const n = msg.t.length;
  for (let k = 0; k < n; k++) buf.t.push(msg.t[k]);
  for (const name of names) {
    const L = laneMsgs[name];
    const b = buf.lanes[name];
    const prev = buf.prev[name] || (buf.prev[name] = { mv: 0, rate: 0, slack: 0, fb: 0 });
    for (let k = 0; k < n; k++) {
      const y = L.y[k], tg = L.target[k], u = L.u[k], c = L.cost[k];
      for (const j of POS) { b.y[j].push(y ? y[j] : null); b.tg[j].push(tg ? tg[j] : null); }
      for (const j of ANG) {
        const tgd = tg ? tg[j] * DEG : null;
        b.tg[j].push(tgd);
        b.y[j].push(y && tgd !== null ? tgd + wrapDeg(y[j] * DEG - tgd) : null); // within ±180° of the target: no wrap jumps
      }
      for (let j = 0; j < 6; j++) b.u[j].push(u ? u[j] * DEG : null);
      for (let j = 0; j < 4; j++) b.cost[j].push(c && c[j] > 0 ? c[j] : null);
      b.solve.push(isNum(L.solve_time_s[k]) ? L.solve_time_s[k] * 1e3 : null);
      b.iter.push(L.iterations ? L.iterations[k] : null);
      const t = msg.t[k];
      const mv = L.mv_at_bound ? L.mv_at_bound[k] : 0, rate = L.rate_at_bound ? L.rate_at_bound[k] : 0;
      const slack = L.slack ? L.slack[k] : 0, fb = L.fallback ? L.fallback[k] : 0;
      if (mv > 0 && !(prev.mv > 0)) buf.events.push({ t, kind: "mv", lane: name });
      if (rate > 0 && !(prev.rate > 0)) buf.events.push({ t, kind: "rate", lane: name });
      if (slack > 1e-9 && !(prev.slack > 1e-9)) buf.events.push({ t, kind: "slack", lane: name });
      if (fb > 0 && !(prev.fb > 0)) buf.events.push({ t, kind: "fallback", lane: name });
      Object.assign(prev, { mv, rate, slack, fb });
    }
  }
  if (buf.events.length > 400) buf.events.splice(0, buf.events.length - 400);
  buf.lastT = msg.t[n - 1];
  buf.lastWall = performance.now();
  buf.version += 1;
  trimBuffers();
}

// -------- plot construction
/* The plots' canvases are drawn by the CPU: a GPU canvas in a software-rendered browser
 * (SwiftShader: no GPU, as in headless Chromium or a VM) costs a GL emulation per frame,
 * and the page then got about 10 frames a second. uPlot makes its own canvas, so the
 * context attribute is added while a plot is being built. */
let cpuCanvas = false;
const getContext2d = HTMLCanvasElement.prototype.getContext;
HTMLCanvasElement.prototype.getContext = function (type, attrs) {
  if (cpuCanvas && type === "2d") return getContext2d.call(this, type, { ...(attrs || {}), willReadFrequently: true });
  return getContext2d.call(this, type, attrs);
};
function rootPx() { return parseFloat(getComputedStyle(document.documentElement).fontSize) || 14; }
function axisFont() { return `${Math.round(rootPx() * 0.72)}px system-ui, sans-serif`; }

function xAxis() {
  return {
    scale: "x", font: axisFont(), size: Math.round(rootPx() * 1.45), gap: 2,
    values: (u, splits, ax, space, incr) => fmtTicks(splits, incr),
    grid: { stroke: "#e6e8ec", width: 1 }, ticks: { stroke: "#c9ced6", width: 1, size: 3 },
  };
}
function yAxis(label, scale = "y", side = 3, opts = {}) {
  return {
    scale, side, label, font: axisFont(), labelFont: axisFont(), labelSize: Math.round(rootPx() * 1.05), labelGap: 0,
    size: side === 3 ? Math.round(rootPx() * 3.6) : RIGHT_AXIS, // one width for all: the time axes line up
    values: opts.values || ((u, splits, ax, space, incr) => fmtTicks(splits, incr)),
    grid: { show: side === 3, stroke: "#e6e8ec", width: 1 }, ticks: { stroke: "#c9ced6", width: 1, size: 3 },
    ...opts.extra,
  };
}

const RIGHT_AXIS = 30; // px of the solve plot's iterations axis; the other plots keep it free
const DASHES = [[], [7, 4], [2, 3]];
function seriesFor(kind, names) {
  const out = [{}];
  const race = names.length > 1;
  const line = (label, stroke, width, dash, scale = "y") => ({ label, stroke, width, dash, scale, points: { show: false }, spanGaps: false });
  if (kind === "position" || kind === "orientation") {
    const js = kind === "position" ? POS : ANG;
    for (const n of names) js.forEach((j, k) => out.push(line(`${ctrlLabel(n)} ${CHANNELS[j]}`, race ? ctrlColor(n) : CHANNEL_COLORS[j], race ? 1.5 : 1.8, race ? DASHES[k] : [])));
    js.forEach((j) => out.push(line(`target ${CHANNELS[j]}`, race ? "#6b7280" : CHANNEL_COLORS[j], 1.2, [5, 4])));
  } else if (kind === "speed") {
    for (const n of names) for (let j = 0; j < 6; j++) out.push(line(`${ctrlLabel(n)} q${j + 1}`, race ? ctrlColor(n) : JOINT_COLORS[j], race ? 1 : 1.5, []));
  } else if (kind === "solve") {
    for (const n of names) out.push(line(`${ctrlLabel(n)} solve time`, race ? ctrlColor(n) : "#30343b", 1.3, []));
    for (const n of names) out.push({ ...line(`${ctrlLabel(n)} iterations`, race ? ctrlColor(n) : "#9aa1ad", 1, [1, 2], "it"), paths: uPlot.paths && uPlot.paths.stepped ? uPlot.paths.stepped({ align: 1 }) : undefined, alpha: 0.6 });
  } else if (kind === "cost") {
    for (const n of names) COST_TERMS.forEach((c, k) => out.push(line(`${ctrlLabel(n)} ${c}`, race ? ctrlColor(n) : CHANNEL_COLORS[k], 1.4, race ? [[], [7, 4], [2, 3], [10, 3, 2, 3]][k] : [])));
  }
  return out;
}

function dataFor(kind, names, src) {
  const d = [src.t];
  if (kind === "position" || kind === "orientation") {
    const js = kind === "position" ? POS : ANG;
    for (const n of names) js.forEach((j) => d.push(src.lanes[n].y[j]));
    js.forEach((j) => d.push(src.lanes[names[0]].tg[j]));
  } else if (kind === "speed") {
    for (const n of names) for (let j = 0; j < 6; j++) d.push(src.lanes[n].u[j]);
  } else if (kind === "solve") {
    for (const n of names) d.push(src.lanes[n].solve);
    for (const n of names) d.push(src.lanes[n].iter);
  } else if (kind === "cost") {
    for (const n of names) for (let k = 0; k < 4; k++) d.push(src.lanes[n].cost[k]);
  }
  return d;
}

/** A y range that does not jitter: it grows at once, and shrinks only when the data use
 * less than half of it. */
function steadyRange(p, lo, hi, minSpan, extra = []) {
  for (const v of extra) if (isNum(v)) { lo = lo === null || v < lo ? v : lo; hi = hi === null || v > hi ? v : hi; }
  if (!isNum(lo) || !isNum(hi)) return p.range || [0, 1];
  let span = Math.max(hi - lo, minSpan);
  const mid = (lo + hi) / 2;
  const want = [mid - span * 0.56, mid + span * 0.56];
  const r = p.range;
  if (!r || want[0] < r[0] || want[1] > r[1] || span < 0.45 * (r[1] - r[0])) {
    span = want[1] - want[0];
    p.range = [want[0] - 0.1 * span, want[1] + 0.1 * span];
  }
  return p.range;
}

const PLOT_DEFS = [
  { id: "plot-position", kind: "position", yLabel: "m", minSpan: 0.02 },
  { id: "plot-orientation", kind: "orientation", yLabel: "deg", minSpan: 2 },
  { id: "plot-speed", kind: "speed", yLabel: "deg/s", minSpan: 4 },
  { id: "plot-solve", kind: "solve", yLabel: "ms", minSpan: 1 },
  { id: "plot-cost", kind: "cost", yLabel: "", minSpan: 0 },
];

function rebuildPlots() {
  const names = replay ? Object.keys(replay.src.lanes) : lanes;
  const src = replay ? replay.src : buf;
  for (const p of plots) { p.u.destroy(); p.ro.disconnect(); p.io.disconnect(); }
  plots = [];
  if (!names.length || typeof uPlot === "undefined") return;
  for (const def of PLOT_DEFS) {
    const box = el(def.id);
    box.innerHTML = "";
    const p = { ...def, names, visible: true, range: null };
    const scales = { x: { time: false, range: () => [xMin, xMax] } };
    const axes = [xAxis()];
    if (def.kind === "cost") {
      scales.y = { distr: 3, log: 10, range: (u, lo, hi) => costRange(p, lo, hi) };
      axes.push(yAxis("", "y", 3, { values: (u, splits) => splits.map((v) => (isNum(v) && Math.abs(Math.log10(v) - Math.round(Math.log10(v))) < 1e-6 && Math.round(Math.log10(v)) % 2 === 0 ? pow10(Math.round(Math.log10(v))) : "")) }));
    } else if (def.kind === "solve") {
      scales.y = { range: (u, lo, hi) => { const r = steadyRange(p, 0, Math.max(hi ?? 0, 12), 1); return [0, r[1]]; } };
      scales.it = { range: (u, lo, hi) => [0, Math.max(4, Math.ceil((hi ?? 1) * 1.3))] };
      axes.push(yAxis("ms", "y", 3));
      axes.push(yAxis("iter.", "it", 1, { values: (u, splits) => splits.map((v) => (Number.isInteger(v) ? String(v) : "")) }));
    } else {
      scales.y = { range: (u, lo, hi) => steadyRange(p, lo, hi, def.minSpan, extraRange(p)) };
      axes.push(yAxis(def.yLabel, "y", 3));
    }
    const w = Math.max(100, box.clientWidth), h = Math.max(60, box.clientHeight);
    cpuCanvas = true;
    p.u = new uPlot({
      width: w, height: h, pxAlign: 0,
      scales, axes, series: seriesFor(def.kind, names),
      legend: { show: false },
      cursor: { show: false, drag: { x: false, y: false } },
      padding: [6, def.kind === "solve" ? 0 : RIGHT_AXIS, 0, 0],
      hooks: { draw: [(u) => drawOverlay(u, p)] },
    }, dataFor(def.kind, names, src), box);
    cpuCanvas = false;
    p.data = dataFor(def.kind, names, src);
    p.ro = new ResizeObserver(() => {
      const W = box.clientWidth, H = box.clientHeight;
      if (W > 20 && H > 20 && (W !== p.u.width || H !== p.u.height)) p.u.setSize({ width: W, height: H });
    });
    p.ro.observe(box);
    p.io = new IntersectionObserver((entries) => { for (const e of entries) p.visible = e.isIntersecting; });
    p.io.observe(box);
    if (!(p.id in stats.plotUpdates)) stats.plotUpdates[p.id] = 0;
    if (replay && (def.kind === "solve" || def.kind === "cost")) {
      const ph = document.createElement("div");
      ph.className = "placeholder";
      ph.textContent = "not in a run record (it keeps t, joints, pose and target): no plot while replaying";
      box.appendChild(ph);
    }
    plots.push(p);
  }
  updateLegends();
}

function costRange(p, lo, hi) {
  const floor = 1e-12;
  const top = isNum(hi) && hi > floor ? hi : 1;
  const bottom = Math.max(floor, isNum(lo) && lo > 0 ? lo : floor);
  const r = [10 ** Math.floor(Math.log10(bottom)), 10 ** Math.ceil(Math.log10(top) + 1e-9)];
  if (r[1] <= r[0]) r[1] = r[0] * 100;
  return r;
}

function extraRange(p) {
  const out = [];
  if (replay) return out;
  if (p.kind === "speed" && config) {
    const lo = Math.min(...config.mpc.mv_max_deg_s);
    let peak = 0;
    for (const n of p.names) for (const col of buf.lanes[n] ? buf.lanes[n].u : []) for (let k = Math.max(0, col.length - 500); k < col.length; k++) if (col[k] !== null && Math.abs(col[k]) > peak) peak = Math.abs(col[k]);
    if (peak > 0.4 * lo) out.push(lo * 1.08, -lo * 1.08);
    return out;
  }
  const js = p.kind === "position" ? POS : p.kind === "orientation" ? ANG : null;
  if (!js) return out;
  for (const n of p.names) {
    const pr = predicted[n];
    if (!pr) continue;
    const tg = buf.lanes[n] && buf.lanes[n].tg;
    for (const row of pr.rows) for (const j of js) out.push(j < 3 ? row[j] : angleNear(row[j], tg && tg[j].length ? tg[j][tg[j].length - 1] : 0));
  }
  return out;
}
function angleNear(rad, targetDeg) {
  const d = rad * DEG;
  return targetDeg === null ? d : targetDeg + wrapDeg(d - targetDeg);
}

// -------- what the plots explain: bands, the plan, markers, the deadline, "now"
const MARK = {
  mv: { color: "#d97706", glyph: "▼", text: "MV", long: "an MV bound (joint-speed limit) became active" },
  rate: { color: "#64748b", glyph: "▽", text: "rate", long: "an MV-rate bound became active" },
  slack: { color: "#7c3aed", glyph: "◆", text: "slack", long: "the slack opened: a soft output bound was softened" },
  fallback: { color: "#b3261e", glyph: "✕", text: "fallback", long: "the solver failed and a fallback command ran" },
};
const MARKS_ON = { position: ["slack", "fallback"], orientation: ["slack", "fallback"], speed: ["mv", "rate"], solve: ["fallback"], cost: ["slack"] };

function drawOverlay(u, p) {
  const ctx = u.ctx;
  const { left, top, width, height } = u.bbox;
  const dpr = devicePixelRatio || 1;
  const X = (v) => u.valToPos(v, "x", true);
  const Y = (v, s = "y") => u.valToPos(v, s, true);
  ctx.save();
  ctx.beginPath();
  ctx.rect(left, top, width, height);
  ctx.clip();
  const yr = [u.scales.y.min, u.scales.y.max];
  const band = (lo, hi, color, alpha) => {
    const a = Math.max(lo, yr[0]), b = Math.min(hi, yr[1]);
    if (!(b > a)) return;
    ctx.globalAlpha = alpha;
    ctx.fillStyle = color;
    const y1 = Y(b), y0 = Y(a);
    ctx.fillRect(left, y1, width, y0 - y1);
    ctx.globalAlpha = 1;
  };
  const placed = [];  // label rows drawn: {y, x of the next free place}
  const hline = (v, color, dash, label) => {
    if (!(v >= yr[0] && v <= yr[1])) return;
    const y = Y(v);
    ctx.strokeStyle = color;
    ctx.lineWidth = dpr;
    ctx.setLineDash(dash.map((d) => d * dpr));
    ctx.beginPath(); ctx.moveTo(left, y); ctx.lineTo(left + width, y); ctx.stroke();
    ctx.setLineDash([]);
    if (label) {
      ctx.fillStyle = color;
      ctx.font = `${Math.round(10 * dpr)}px system-ui, sans-serif`;
      ctx.textAlign = "left";
      ctx.textBaseline = "alphabetic";
      // above the line, or below it when the line runs along the top edge; labels whose
      // lines lie within a text height of each other go side by side, never over each other
      const ty = y - top > 13 * dpr ? y - 3 * dpr : y + 11 * dpr;
      const row = placed.find((r) => Math.abs(r.y - ty) < 12 * dpr);
      const x = row ? row.x : left + 4 * dpr;
      ctx.fillText(label, x, ty);
      const next = x + ctx.measureText(label).width + 8 * dpr;
      if (row) row.x = next; else placed.push({ y: ty, x: next });
    }
  };
  const cfg = config && config.mpc;
  // soft output bounds (position, orientation): shaded beyond each bound, per channel colour
  if (cfg && (p.kind === "position" || p.kind === "orientation")) {
    const js = p.kind === "position" ? POS : ANG;
    const lo = p.kind === "position" ? cfg.position_min_m : cfg.angle_min_deg;
    const hi = p.kind === "position" ? cfg.position_max_m : cfg.angle_max_deg;
    js.forEach((j, k) => {
      const c = p.names.length > 1 ? "#6b7280" : CHANNEL_COLORS[j];
      // angle bounds at ±180° bound nothing (the angles wrap there): not drawn
      const open = p.kind === "orientation" ? [lo[k] <= -179.9, hi[k] >= 179.9] : [false, false];
      if (!open[0]) { band(-1e9, lo[k], c, 0.1); hline(lo[k], c, [2, 3], `${CHANNELS[j]} min`); }
      if (!open[1]) { band(hi[k], 1e9, c, 0.1); hline(hi[k], c, [2, 3], `${CHANNELS[j]} max`); }
    });
  }
  // MV bounds (joint-speed limits): lines at each limit, shaded beyond the largest and
  // lighter beyond the smallest
  if (cfg && p.kind === "speed") {
    const lims = cfg.mv_max_deg_s;
    const distinct = Array.from(new Set(lims.map((v) => Number(fmtInput(v)))));
    const lo = Math.min(...lims), hi = Math.max(...lims);
    band(lo, hi, "#d97706", 0.07); band(-hi, -lo, "#d97706", 0.07);
    band(hi, 1e9, "#d97706", 0.16); band(-1e9, -hi, "#d97706", 0.16);
    for (const v of distinct) {
      const joints = lims.map((x, i) => (Number(fmtInput(x)) === v ? i + 1 : 0)).filter(Boolean);
      const tag = `q${joints.join(",")} limit ${fmtInput(v)}`;
      hline(v, "#b45309", [4, 3], tag);
      hline(-v, "#b45309", [4, 3], "");
    }
  }
  if (p.kind === "solve") {
    const deadline = T * 1e3;
    band(deadline, 1e9, "#b3261e", 0.06);
    hline(deadline, "#b3261e", [5, 3], `${fmt(deadline, 0)} ms deadline`);
  }
  // the future: a light band after "now", and the latest plan over the horizon
  const tNow = replay ? null : buf.lastT;
  if (tNow !== null && tNow !== undefined && p.kind !== "cost") {
    const xn = X(tNow);
    const xf = Math.min(left + width, X(tNow + futureSpan()));
    ctx.fillStyle = "rgba(31, 94, 234, 0.06)";
    ctx.fillRect(xn, top, Math.max(0, xf - xn), height);
    ctx.strokeStyle = "rgba(31, 94, 234, 0.5)";
    ctx.lineWidth = dpr;
    ctx.beginPath(); ctx.moveTo(xn, top); ctx.lineTo(xn, top + height); ctx.stroke();
  }
  if (!replay && (p.kind === "position" || p.kind === "orientation")) {
    const js = p.kind === "position" ? POS : ANG;
    for (const n of p.names) {
      const pr = predicted[n];
      if (!pr || !pr.rows || !pr.rows.length) continue;
      const tg = buf.lanes[n] && buf.lanes[n].tg;
      js.forEach((j) => {
        const color = p.names.length > 1 ? ctrlColor(n) : CHANNEL_COLORS[j];
        const lastTg = tg && tg[j].length ? tg[j][tg[j].length - 1] : null;
        ctx.strokeStyle = color;
        ctx.fillStyle = color;
        ctx.lineWidth = 2.2 * dpr;
        ctx.setLineDash([2 * dpr, 2 * dpr]);
        ctx.beginPath();
        pr.rows.forEach((row, i) => {
          const v = j < 3 ? row[j] : angleNear(row[j], lastTg);
          const x = X(pr.t0 + (i + 1) * T), y = Y(v);
          if (i === 0) ctx.moveTo(x, y); else ctx.lineTo(x, y);
        });
        ctx.stroke();
        ctx.setLineDash([]);
        const lastRow = pr.rows[pr.rows.length - 1];
        const v = j < 3 ? lastRow[j] : angleNear(lastRow[j], lastTg);
        ctx.beginPath();
        ctx.arc(X(pr.t0 + pr.rows.length * T), Y(v), 2.5 * dpr, 0, 2 * Math.PI);
        ctx.fill();
      });
    }
  }
  // markers: a constraint became active, a slack opened, a fallback ran
  const kinds = MARKS_ON[p.kind] || [];
  if (!replay && kinds.length) {
    ctx.font = `${Math.round(9 * dpr)}px system-ui, sans-serif`;
    ctx.textAlign = "center";
    ctx.textBaseline = "top";
    for (const e of buf.events) {
      if (!kinds.includes(e.kind) || e.t < xMin || e.t > xMax) continue;
      const m = MARK[e.kind];
      ctx.fillStyle = p.names.length > 1 ? ctrlColor(e.lane) : m.color;
      const row = kinds.indexOf(e.kind);
      ctx.fillText(m.glyph, X(e.t), top + 1 * dpr + row * 9 * dpr);
    }
  }
  // replay: the frame under the slider
  if (replay && isNum(replay.cursorT)) {
    const x = X(replay.cursorT);
    ctx.strokeStyle = "#111";
    ctx.lineWidth = 1.5 * dpr;
    ctx.setLineDash([3 * dpr, 3 * dpr]);
    ctx.beginPath(); ctx.moveTo(x, top); ctx.lineTo(x, top + height); ctx.stroke();
    ctx.setLineDash([]);
  }
  ctx.restore();
  // the x axis' unit, at its right end (no extra row of height)
  ctx.save();
  ctx.fillStyle = "#596070";
  ctx.font = `${Math.round(rootPx() * 0.7 * dpr)}px system-ui, sans-serif`;
  ctx.textAlign = "right";
  ctx.textBaseline = "top";
  ctx.fillText("t [s]", left - 12 * dpr, top + height + 5 * dpr); // under the y axis' labels, left of the first tick
  ctx.restore();
}

function swatch(color, cls = "") { return `<span class="sw ${cls}" style="background:${color};color:${color}"></span>`; }
function updateLegends() {
  const names = replay ? Object.keys(replay.src.lanes) : lanes;
  const race = names.length > 1;
  const set = (id, html, title) => {
    const x = document.querySelector(`.legend[data-for="${id}"]`);
    if (!x) return;
    x.innerHTML = html;
    x.parentElement.title = title;
  };
  const lanesHtml = names.map((n) => `${swatch(ctrlColor(n))}${ctrlLabel(n)}`).join("");
  const marks = (ks) => (replay ? "" : ks.map((k) => `<span class="glyph" style="color:${MARK[k].color}">${MARK[k].glyph}</span>${MARK[k].text}`).join(""));
  const marksLong = (ks) => ks.map((k) => `${MARK[k].glyph} ${MARK[k].long}`).join("; ");
  const plan = replay ? "" : `${swatch("#555", "dash")}plan`;
  const chans = (js) => (race ? lanesHtml : js.map((j) => `${swatch(CHANNEL_COLORS[j])}${CHANNELS[j]}`).join(""));
  const raceNote = (js) => (race ? `; colour = controller, ${js.map((j, k) => `${CHANNELS[j]} ${["solid", "dashed", "dotted"][k]}`).join(", ")}` : "");
  set("plot-position", `${chans(POS)} ${swatch("#888", "dash")}target ${plan} ${swatch("#888", "band")}bounds ${marks(["slack", "fallback"])}`,
    `tool0 position [m] against t [s]${raceNote(POS)}; dashed: the target; dotted ahead of now: the latest plan over the prediction horizon; shaded: beyond the soft output bounds; ${marksLong(["slack", "fallback"])}`);
  set("plot-orientation", `${chans(ANG)} ${swatch("#888", "dash")}target ${plan}`,
    `tool0 roll, pitch, yaw [deg] against t [s], drawn within ±180° of the target (no wrap jumps)${raceNote(ANG)}; dashed: the target; dotted: the latest plan`);
  const speedTitle = document.querySelector('.legend[data-for="plot-speed"]')?.previousElementSibling;
  if (speedTitle) speedTitle.textContent = replay ? "joint speeds, from the replayed joints [deg/s]" : "joint-speed commands [deg/s]";
  set("plot-speed", `${race ? lanesHtml : `q${JOINT_COLORS.map((c, j) => `${swatch(c)}${j + 1}`).join("")}`} ${swatch("#d97706", "band")}limits ${marks(["mv", "rate"])}`,
    `the MPC's joint-speed commands u [deg/s] against t [s]; shaded: beyond the MV limits (lighter where only some joints are limited); ${marksLong(["mv", "rate"])}`);
  set("plot-solve", `${race ? lanesHtml : `${swatch("#30343b")}solve`} ${swatch("#9aa1ad", "dash")}iterations ${swatch("#b3261e", "dash")}${fmt(T * 1e3, 0)} ms deadline ${marks(["fallback"])}`,
    `controller time per step [ms] against the ${fmt(T * 1e3, 0)} ms sample time (its deadline); QP or SQP iterations on the right axis; ${marksLong(["fallback"])}`);
  set("plot-cost", race ? `${lanesHtml}` : COST_TERMS.map((c, k) => `${swatch(CHANNEL_COLORS[k])}${c.replace("du", "Δu").replace("eps", "ε")}`).join(""),
    `the cost terms of the applied plan, log scale${race ? "; J_y solid, J_u dashed, J_Δu dotted, J_ε dash-dot" : ""}; a term that is zero is not drawn, nor values below 10⁻¹²`);
}

// -------- the redraw loop
/** Room on the right of "now" [s]: the plan over the prediction horizon is drawn there. */
function futureSpan() {
  return Math.max(0.35, ((config && config.mpc.prediction_horizon) || 5) * T * 1.25);
}
let drawnVersion = -1, drawnX = null, nextDue = 0, costEma = 0;
function displayTime(now) {
  // scroll smoothly between stream messages: extrapolate at the measured speed for at
  // most one message period, drawn 50 ms behind so that new samples land in view
  if (buf.lastT === null) return null;
  const ratio = lastState && (lastState.paused || lastState.idle_paused) ? 0 : stats.realtimeRatio ?? 1;
  const ahead = Math.min(((now - buf.lastWall) / 1000) * Math.max(0, ratio), 0.06);
  return buf.lastT - 0.05 + ahead;
}
let lastRaf = 0, rafEma = 0;
function frame(now) {
  requestAnimationFrame(frame);
  if (lastRaf) rafEma = rafEma ? 0.9 * rafEma + 0.1 * (now - lastRaf) : now - lastRaf;
  lastRaf = now;
  if (document.hidden || replay || !plots.length || stats.noDraw) return;
  // on the frame rate's grid: animation frames at 30-60 per second give redraws at FRAME_HZ
  if (now < nextDue - 1) return;
  const td = displayTime(now);
  if (td === null) return;
  const fresh = buf.version !== drawnVersion;
  const tx = Math.max(td, drawnX !== null && td > drawnX - 1 ? drawnX : -Infinity);
  if (!fresh && drawnX !== null && Math.abs(tx - drawnX) < 1e-4) return;
  // a browser that makes fewer than ~22 frames a second (software compositing under load)
  // draws only new data: a frame only to scroll costs it as much as one with news
  if (!fresh && rafEma > 45) return;
  nextDue = Math.max(nextDue + frameMin, now - frameMin);
  const future = futureSpan();
  xMax = Math.max(tx + future, WINDOW_S + future); // from t = 0 until the window is full
  xMin = xMax - WINDOW_S - future;
  nowT = tx;
  const t0 = performance.now();
  let drawn = 0;
  for (const p of plots) {
    if (!p.visible) continue;
    p.u.setData(p.data);
    stats.plotUpdates[p.id] += 1;
    drawn += 1;
  }
  drawnX = tx;
  if (!drawn) return;
  queueMicrotask(() => { // uPlot draws in a microtask after setData: this one runs after it
    const cost = performance.now() - t0;
    stats.extendMs += cost;
    costEma = costEma ? 0.9 * costEma + 0.1 * cost : cost;
    // a slow machine draws less often, never below the stream's 20 per second
    frameMin = costEma > 14 ? 1000 / 20 : 1000 / FRAME_HZ;
    stats.frameHz = 1000 / frameMin;
  });
  stats.flushes += 1;
  stats.flushTimes.push(now);
  if (stats.flushTimes.length > 120) stats.flushTimes.shift();
  if (fresh) {
    stats.dataFlushes += 1;
    stats.dataTimes.push(now);
    if (stats.dataTimes.length > 120) stats.dataTimes.shift();
  }
  drawnVersion = buf.version;
}

// ------------------------------------------------------------------ live equations
function tabShown(name) {
  const tp = document.querySelector(`[data-panel="${name}"]`);
  return tp && !tp.hidden && !document.body.classList.contains("nopanel");
}
const TERM_LABEL = { J_y: "J<sub>y</sub> (12)", J_u: "J<sub>u</sub> (13)", J_du: "J<sub>Δu</sub> (14)", J_eps: "J<sub>ε</sub> (15)" };
/** [90, 90, 90, 50, 50, 50] -> "[90 ×3, 50 ×3]": equal neighbours once, with their count. */
function vecText(v, f) {
  const parts = [];
  for (let i = 0; i < v.length;) {
    let k = i;
    while (k + 1 < v.length && f(v[k + 1]) === f(v[i])) k++;
    parts.push(k > i ? `${f(v[i])} ×${k - i + 1}` : f(v[i]));
    i = k + 1;
  }
  return `[${parts.join(", ")}]`;
}
function renderEquations(s) {
  if (replay) {
    el("eq-source").textContent = "Replay: a run record keeps t, the joints, the pose and the target, not the cost terms or the constraints; back to live to see them.";
    el("cost-table").innerHTML = "";
    el("constraint-table").innerHTML = "";
    el("bounds-text").textContent = "";
    return;
  }
  setText(el("eq-source"), `The applied plan's terms at t = ${fmt(s.t, 2)} s (4 updates per second).`);
  const names = lanes.length ? lanes : [s.controller];
  const laneOf = (n) => (s.lanes && s.lanes[n]) || s;
  const cfg = config ? config.mpc : null;
  const w = cfg ? {
    J_y: `w<sub>y</sub> = ${vecText(cfg.output_weights, (v) => fmtSig(v, 3))}`,
    J_u: `w<sub>u</sub> = ${vecText(cfg.mv_weights, (v) => fmtSig(v, 3))}`,
    J_du: `w<sub>Δu</sub> = ${vecText(cfg.mv_rate_weights, (v) => fmtSig(v, 3))}`,
    J_eps: `ρ<sub>ε</sub> = ${fmtSig(cfg.ecr, 4)}`,
  } : {};
  const head = `<tr><th>term</th><th>weights</th>${names.map((n) => `<th style="color:${ctrlColor(n)}">${ctrlLabel(n)}</th>`).join("")}</tr>`;
  const rows = COST_TERMS.map((k) => `<tr><td>${TERM_LABEL[k]}</td><td>${w[k] || ""}</td>${names.map((n) => {
    const ls = laneOf(n).last_step;
    return `<td>${ls && ls.cost ? fmtSci(ls.cost[k], 2) : "–"}</td>`;
  }).join("")}</tr>`).join("");
  const total = `<tr><td><b>J</b> (10)</td><td>p = ${cfg ? cfg.prediction_horizon : "–"}, m = ${cfg ? cfg.control_horizon : "–"}</td>${names.map((n) => {
    const ls = laneOf(n).last_step;
    const sum = ls && ls.cost ? COST_TERMS.reduce((a, k) => a + (ls.cost[k] || 0), 0) : null;
    return `<td><b>${fmtSci(sum, 2)}</b></td>`;
  }).join("")}</tr>`;
  setHtml(el("cost-table"), head + rows + total);
  const cell = (cls, text) => `<td class="${cls}">${text}</td>`;
  const crow = (label, f) => `<tr><td>${label}</td>${names.map((n) => f(laneOf(n).last_step || {})).join("")}</tr>`;
  setHtml(el("constraint-table"), `<tr><th>constraint</th>${names.map((n) => `<th style="color:${ctrlColor(n)}">${ctrlLabel(n)}</th>`).join("")}</tr>` +
    crow("MV bounds |u<sub>j</sub>| ≤ u<sub>max,j</sub>", (ls) => (ls.mv_at_bound > 0 ? cell("active", `active: ${ls.mv_at_bound} of 6 joints`) : cell("okc", "inactive"))) +
    crow("MV-rate bounds |Δu<sub>j</sub>| ≤ Δu<sub>max,j</sub>", (ls) => (ls.rate_at_bound > 0 ? cell("active", `active: ${ls.rate_at_bound} of 6 joints`) : cell("okc", "inactive"))) +
    crow("soft output bounds y<sub>min</sub> − ε ≤ y ≤ y<sub>max</sub> + ε", (ls) => (ls.slack > 1e-9 ? cell("violated", `softened: ε = ${fmtSci(ls.slack, 2)}`) : cell("okc", "met, ε = 0"))) +
    crow("solver", (ls) => `<td>${escapeHtml(ls.status || "–")}${ls.fallback ? ` · fallback: ${escapeHtml(ls.fallback)}` : ""}<br>${isNum(ls.iterations) ? `${ls.iterations} iterations · ` : ""}${isNum(ls.solve_time_s) ? `${fmtSig(ls.solve_time_s * 1e3, 3)} ms` : ""}</td>`));
  if (cfg) {
    setText(el("bounds-text"), `u_max = ${vecText(cfg.mv_max_deg_s, fmtInput)} deg/s · Δu_max = ${vecText(cfg.mv_rate_max_deg, fmtInput)} ${rateUnit()} · ` +
      `position in [${cfg.position_min_m.map(fmtInput).join(", ")}] .. [${cfg.position_max_m.map(fmtInput).join(", ")}] m (x, y, z)`);
  }
}

// ------------------------------------------------------------------ race Table 3
function renderTable3(rows) {
  if (replay) {
    el("table3").innerHTML = '<p class="note">Replay: Table 3 is of the live race; back to live to see it.</p>';
    return;
  }
  setHtml(el("table3"), table3Html(rows, lanes, { caption: "ours over the current move beside the paper's (15 s in MATLAB/Simulink); RMSE in m as in the paper", empty: "Table 3 needs a few samples of the move first." }));
}

// ------------------------------------------------------------------ lessons
let lessons = [];
let lessonResult = {}; // id -> {runs, check, answer}
async function loadLessons() {
  try { lessons = await api("GET", "/api/lessons"); } catch (e) { say("lessons", `lessons: ${e.message}`); return; }
  el("lesson-select").innerHTML = lessons.map((l) => `<option value="${escapeHtml(l.id)}">${escapeHtml(l.title)}</option>`).join("");
  el("lesson-select").addEventListener("change", showLesson);
  el("lesson-start").addEventListener("click", startLesson);
  el("lesson-variants").addEventListener("click", runVariants);
  el("lesson-answer").addEventListener("click", () => {
    const l = currentLesson();
    el("lesson-answer-text").textContent = l ? l.answer : "";
    el("lesson-answer-box").hidden = false;
  });
  showLesson();
}
function currentLesson() { return lessons.find((l) => l.id === el("lesson-select").value); }
function poseText(p) { return `(${p.slice(0, 3).map((v) => fmt(v, 3)).join(", ")}) m, (${p.slice(3).map((v) => fmt(v, 0)).join(", ")}) deg`; }
function showLesson() {
  const l = currentLesson();
  if (!l) return;
  el("lesson-title").textContent = l.title;
  el("lesson-text").textContent = l.text;
  el("lesson-question").textContent = l.question;
  const targets = l.targets.map((t) => `${poseText(t.pose_m_deg)} at t = ${fmt(t.t_s, 1)} s`).join("; ");
  el("lesson-facts").textContent = `${ctrlLabel(l.controller)} on the ${l.plant} plant for ${fmt(l.duration_s, 1)} s, from joints [${(l.start_deg || []).map((v) => fmt(v, 0)).join(", ")}] deg; target ${targets}. Runs to compare: ${l.variants.map((v) => v.label).join(" · ")}.`;
  el("lesson-answer-box").hidden = true;
  el("lesson-tune").hidden = l.id !== "tuning";
  const r = lessonResult[l.id];
  renderLessonResult(l, r);
}
function renderLessonResult(l, r) {
  el("lesson-variants-status").textContent = r ? `the runs of “${l.title}” are kept under Replay:` : "";
  el("lesson-runs").innerHTML = r ? r.runs.map((run) => `<li>#${run.id} ${escapeHtml(run.label)} <button type="button" class="secondary small" data-run="${run.id}">Replay</button></li>`).join("") : "";
  el("lesson-runs").querySelectorAll("button[data-run]").forEach((b) => b.addEventListener("click", () => { selectTab("replay"); openRun(Number(b.dataset.run)); }));
  const c = el("lesson-check");
  c.className = `status ${r ? (r.check.ok ? "ok-text" : "bad-text") : ""}`;
  c.textContent = r ? `${r.check.ok ? "✔" : "✘"} measured: ${r.check.text}` : "";
}
async function startLesson() {
  const l = currentLesson();
  if (!l) return;
  if (replay) exitReplay();
  forceRender = true;
  say("lesson", `loading “${l.title}”: its settings, start joints and target, from t = 0…`, "busy");
  const s = await action("lesson", () => api("POST", `${S.base}/lessons/${enc(l.id)}/start`), `lesson “${l.title}” runs live`);
  if (s) { renderState(s); api("GET", `${S.base}/config`).then((cfg) => renderConfig(cfg, { force: true })).catch(() => {}); }
}
async function runVariants() {
  const l = currentLesson();
  if (!l) return;
  el("lesson-variants").disabled = true;
  el("lesson-variants-status").textContent = `running the ${l.variants.length} runs of “${l.title}” offline (a few seconds)…`;
  try {
    const r = await api("POST", `${S.base}/lessons/${enc(l.id)}/variants`);
    lessonResult[l.id] = r;
    renderLessonResult(l, r);
    el("lesson-answer-text").textContent = r.answer || l.answer;
  } catch (e) {
    el("lesson-variants-status").textContent = `could not run them: ${e.message}`;
  } finally {
    el("lesson-variants").disabled = S.role === "follower";
  }
}
function renderLesson(s) {
  const L = s.lesson;
  const box = el("lesson-live");
  if (!L) { box.hidden = true; return; }
  box.hidden = false;
  el("lesson-progress").value = L.progress || 0;
  const st = el("lesson-status");
  if (L.status === "finished" || L.done) {
    st.textContent = `“${L.title}”: finished (${fmt(L.end_s, 1)} s). The live run is kept under Replay as “lesson ${L.id} (live)”.`;
    st.className = "status ok-text";
  } else {
    st.textContent = `“${L.title}”: running live, ${fmt(Math.min(s.t, L.end_s), 1)} of ${fmt(L.end_s, 1)} s`;
    st.className = "status";
  }
}

// ------------------------------------------------------------------ replay
function renderRuns(runs) {
  const sel = el("run-select");
  const ids = runs.map((r) => r.id).join(",");
  if (sel.dataset.ids === ids) return;
  const keep = sel.value;
  sel.dataset.ids = ids;
  sel.innerHTML = runs.length ? runs.slice().reverse().map((r) => `<option value="${r.id}">#${r.id} ${escapeHtml(r.label)}</option>`).join("") : '<option value="">no runs yet</option>';
  if (keep && runs.some((r) => String(r.id) === keep)) sel.value = keep;
  el("replay-open").disabled = !runs.length;
}

async function openRun(id) {
  el("replay-msg").textContent = `opening run #${id}…`;
  try {
    const run = await api("GET", `${S.base}/runs/${id}`);
    el("replay-msg").textContent = "";
    enterReplay(run);
  } catch (e) {
    el("replay-msg").textContent = `Could not open run #${id}: ${e.message}`;
  }
}

function replaySource(run) {
  const names = Object.keys(run.lanes);
  const t = run.lanes[names[0]].t.slice();
  const src = { t, lanes: {} };
  for (const n of names) {
    const L = run.lanes[n];
    const b = laneBuf();
    const tg = Array.isArray(L.target[0]) ? L.target[L.target.length - 1] : L.target;
    for (let k = 0; k < t.length; k++) {
      const y = L.y[Math.min(k, L.y.length - 1)];
      for (const j of POS) { b.y[j].push(y[j]); b.tg[j].push(tg[j]); }
      for (const j of ANG) { const g = tg[j] * DEG; b.tg[j].push(g); b.y[j].push(g + wrapDeg(y[j] * DEG - g)); }
      const q = L.q, k0 = Math.max(0, k - 1), k1 = Math.min(L.q.length - 1, k + 1);
      const dt = L.t[k1] - L.t[k0];
      for (let j = 0; j < 6; j++) b.u[j].push(dt > 0 ? ((q[k1][j] - q[k0][j]) / dt) * DEG : 0);
      for (let j = 0; j < 4; j++) b.cost[j].push(null);
      b.solve.push(null);
      b.iter.push(null);
    }
    src.lanes[n] = b;
  }
  return src;
}

function enterReplay(run) {
  const src = replaySource(run);
  replay = { run, src, frame: 0, cursorT: src.t[0], playing: false };
  stats.replay = { id: run.id, frames: src.t.length, lanes: Object.keys(run.lanes) };
  document.body.classList.add("replaying");
  xMin = src.t[0];
  xMax = src.t[src.t.length - 1];
  if (!(xMax > xMin)) xMax = xMin + 1;
  rebuildPlots();
  el("replay-box").hidden = false;
  el("replay-title").textContent = `Run #${run.id}: ${run.label}`;
  const slider = el("replay-slider");
  slider.max = String(src.t.length - 1);
  slider.value = "0";
  el("st-t").textContent = "replay";
  el("st-t").className = "chip info";
  if (lastState) { renderEquations(lastState); renderTable3(null); }
  drawReplayPlot(run);
  showFrame(0);
  say("replay", `replaying run #${run.id}: the plots, the cards and the panels show the frame under the slider; “Back to live” returns`, "info", 6000);
}

function showFrame(i) {
  if (!replay) return;
  const src = replay.src;
  i = Math.max(0, Math.min(src.t.length - 1, i));
  replay.frame = i;
  stats.replayFrame = i;
  replay.cursorT = src.t[i];
  el("replay-slider").value = String(i);
  el("replay-time").textContent = `t = ${fmt(src.t[i], 2)} s of ${fmt(src.t[src.t.length - 1], 2)} s`;
  for (const p of plots) { p.u.setData(p.data); stats.plotUpdates[p.id] += 1; }
  const names = Object.keys(src.lanes);
  const rows = names.map((n) => {
    const b = src.lanes[n];
    const dp = Math.hypot(...POS.map((j) => b.y[j][i] - b.tg[j][i])) * 1e3;
    const yr = ANG.map((j) => b.y[j][i] / DEG), tr = ANG.map((j) => b.tg[j][i] / DEG);
    return `<tr><td style="color:${ctrlColor(n)}">${escapeHtml(ctrlLabel(n))}</td><td>${POS.map((j) => fmt(b.y[j][i], 3)).join(", ")}</td><td>${ANG.map((j) => fmt(wrapDeg(b.y[j][i]), 1)).join(", ")}</td><td>${fmtSig(dp, 3)} mm, ${fmtSig(rotationAngleDeg(yr, tr), 3)} deg</td></tr>`;
  }).join("");
  el("replay-frame").innerHTML = `<tr><th>run</th><th>x, y, z [m]</th><th>roll, pitch, yaw [deg]</th><th>from the target</th></tr>${rows}`;
  renderReplayCards(i);
  if (window.Plotly && el("replay-plot").data) Plotly.relayout("replay-plot", { shapes: [cursorShape(src.t[i])] });
}

function renderReplayCards(i) {
  const src = replay.src;
  const n = Object.keys(src.lanes).includes(cardLane) ? cardLane : Object.keys(src.lanes)[0];
  const b = src.lanes[n];
  const names = ["now", "target", "error", "at the start"];
  const parts = CHANNELS.map((ch, j) => {
    const pos = j < 3;
    const v = b.y[j][i], g = b.tg[j][i];
    const show = (x) => (pos ? fmt(x, 3) : fmt(wrapDeg(x), 1));
    const u = pos ? "m" : "deg";
    const rows = [[show(v), u], [show(g), u], [fmt(pos ? (v - g) * 1e3 : v - g, 1), pos ? "mm" : "deg"], [show(b.y[j][0]), u]];
    return `<div class="card ch replay" data-channel="${ch}"><h3><span>${ch} [${u}]</span><span class="sub">frame ${i + 1}</span></h3><table>` +
      rows.map(([text, unit], k) => `<tr><td class="l">${names[k]}</td><td class="v">${text} ${unit}</td></tr>`).join("") + "</table></div>";
  });
  const yr = ANG.map((j) => b.y[j][i] / DEG), tr = ANG.map((j) => b.tg[j][i] / DEG);
  parts.push(sideCard("orientation", "orientation", "rotation angle", [["error", fmtSig(rotationAngleDeg(yr, tr), 3), "deg"]], " replay"));
  parts.push(sideCard("solver", "solve time", "", [["not in a run record", null, ""]], " replay"));
  setHtml(el("cards"), cardsShell("", parts.join(""), names));
}

function cursorShape(t) {
  return { type: "line", xref: "x", yref: "paper", x0: t, x1: t, y0: 0, y1: 1, line: { color: "#111", width: 1.5, dash: "dot" } };
}
async function drawReplayPlot(run) {
  try { await loadPlotly(); } catch (e) { el("replay-msg").textContent = e.message; return; }
  if (!replay || replay.run !== run) return;
  const traces = [];
  const names = Object.keys(run.lanes);
  names.forEach((n) => {
    const L = run.lanes[n];
    for (let j = 0; j < 6; j++) {
      traces.push({ x: L.t, y: L.q.map((q) => q[j] * DEG), name: names.length > 1 ? `${ctrlLabel(n)} q${j + 1}` : `q${j + 1}`, mode: "lines",
        line: { color: names.length > 1 ? ctrlColor(n) : JOINT_COLORS[j], width: 1.5, dash: names.length > 1 ? ["solid", "dash", "dot", "dashdot", "longdash", "longdashdot"][j] : "solid" } });
    }
  });
  const layout = { height: 240, margin: { l: 48, r: 8, t: 26, b: 36 }, showlegend: true, legend: { orientation: "h", y: 1.0, yanchor: "bottom", x: 0, font: { size: 10 } },
    xaxis: { title: { text: "t [s]", standoff: 2 } }, yaxis: { title: { text: "joint angle [deg]" } }, shapes: [cursorShape(replay.cursorT)] };
  await Plotly.newPlot("replay-plot", traces, layout, { displaylogo: false, responsive: true });
}

function exitReplay() {
  if (!replay) return;
  replay = null;
  stats.replay = null;
  stats.replayFrame = -1;
  document.body.classList.remove("replaying");
  el("replay-box").hidden = true;
  el("st-t").className = "chip num";
  if (window.Plotly && el("replay-plot").data) Plotly.purge("replay-plot");
  el("replay-plot").innerHTML = "";
  drawnX = null;
  rebuildPlots();
  if (lastState) renderState(lastState);
}

function wireReplay() {
  el("replay-open").addEventListener("click", () => { const v = el("run-select").value; if (v) openRun(Number(v)); });
  el("replay-slider").addEventListener("input", (ev) => showFrame(Number(ev.target.value)));
  el("replay-exit").addEventListener("click", exitReplay);
  el("replay-play").addEventListener("click", () => {
    if (!replay) return;
    replay.playing = !replay.playing;
    el("replay-play").textContent = replay.playing ? "Pause" : "Play";
    if (!replay.playing) return;
    if (replay.frame >= replay.src.t.length - 1) showFrame(0);
    const t0 = performance.now(), s0 = replay.src.t[replay.frame];
    const step = () => {
      if (!replay || !replay.playing) return;
      const target = s0 + (performance.now() - t0) / 1000;
      let i = replay.frame;
      while (i < replay.src.t.length - 1 && replay.src.t[i + 1] <= target) i++;
      if (i !== replay.frame) showFrame(i);
      if (i >= replay.src.t.length - 1) { replay.playing = false; el("replay-play").textContent = "Play"; return; }
      requestAnimationFrame(step);
    };
    requestAnimationFrame(step);
  });
  el("btn-save-run").addEventListener("click", () => {
    action("runs", () => api("POST", `${S.base}/runs`).then((r) => { el("replay-msg").textContent = `kept as run #${r.id}: ${r.label}`; return r; }));
  });
  el("replay-file").addEventListener("change", async (ev) => {
    const file = ev.target.files[0];
    ev.target.value = "";
    if (!file) return;
    el("replay-msg").textContent = `loading ${file.name}…`;
    try {
      const text = await file.text();
      const r = await api("POST", `${S.base}/replay`, undefined, { raw: text });
      el("replay-msg").textContent = `loaded ${file.name}: run #${r.id}, ${r.samples} samples`;
      await openRun(r.id);
    } catch (e) {
      el("replay-msg").textContent = `Not loaded: ${e.message}`;
    }
  });
}

// ------------------------------------------------------------------ compare
let compareShown = null; // the comparison drawn (its move), so that it is drawn once
let compareData = null;
let lastCompareStatus = null;
function renderCompareStatus(c) {
  if (!c) return;
  const btn = el("btn-compare");
  el("compare-progress").value = c.progress || 0;
  if (c.status === "running") {
    btn.disabled = true;
    el("compare-status").textContent = `running ${c.current ? ctrlLabel(c.current) : ""}… ${fmt((c.progress || 0) * 100, 0)} %`;
  } else {
    btn.disabled = S.role === "follower";
    if (c.status === "error") el("compare-status").textContent = `failed: ${c.error}`;
    if (c.status === "done" && (lastCompareStatus !== "done" || !compareData)) fetchCompare();
  }
  lastCompareStatus = c.status;
}
async function fetchCompare() {
  try {
    const c = await api("GET", `${S.base}/compare`);
    if (c.status !== "done") return;
    compareData = c;
    compareShown = null;
    el("export-compare").disabled = false;
    el("compare-status").textContent = `done in ${fmtSig(c.wall_time_s, 2)} s of wall-clock time, ${fmt(c.move.duration_s, 1)} s simulated per controller, from joints [${c.move.start_q.map((v) => fmt(v * DEG, 0)).join(", ")}] deg to ${poseText([...c.move.target.slice(0, 3), ...c.move.target.slice(3).map((v) => v * DEG)])}`;
    el("compare-table").innerHTML = table3Html(c.table3, Object.keys(c.responses), { id: "compare-table3", caption: "Table 3: ours beside the paper's (15 s in MATLAB/Simulink)" });
    if (tabShown("compare")) drawCompare();
  } catch (e) {
    say("compare", e.message);
  }
}
async function drawCompare() {
  if (!compareData || compareShown === compareData) return;
  await loadPlotly();
  const c = compareData;
  const names = Object.keys(c.responses);
  const traces = [];
  ["x", "y", "z"].forEach((ch, j) => {
    names.forEach((n) => {
      const r = c.responses[n];
      traces.push({ x: r.t, y: r.y.map((row) => row[j]), name: ctrlLabel(n), legendgroup: n, showlegend: j === 0,
        xaxis: "x", yaxis: `y${j === 0 ? "" : j + 1}`, mode: "lines", line: { color: ctrlColor(n), width: 2 } });
    });
    const r0 = c.responses[names[0]];
    traces.push({ x: [r0.t[0], r0.t[r0.t.length - 1]], y: [c.move.target[j], c.move.target[j]], name: "target", legendgroup: "target", showlegend: j === 0,
      xaxis: "x", yaxis: `y${j === 0 ? "" : j + 1}`, mode: "lines", line: { color: "#888", dash: "dash", width: 1.5 } });
  });
  const box = el("compare-plot");
  const layout = {
    height: 460, autosize: true, margin: { l: 56, r: 8, t: 30, b: 40 },
    grid: { rows: 3, columns: 1, pattern: "coupled", roworder: "top to bottom" },
    xaxis: { title: { text: "t [s]" } },
    yaxis: { title: { text: "x [m]" } }, yaxis2: { title: { text: "y [m]" } }, yaxis3: { title: { text: "z [m]" } },
    legend: { orientation: "h", y: 1.0, yanchor: "bottom", x: 0, font: { size: 11 } },
  };
  await Plotly.newPlot(box, traces, layout, { displaylogo: false, responsive: true });
  compareShown = c;
}
function wireCompare() {
  el("btn-compare").addEventListener("click", async () => {
    const input = el("compare-duration");
    const r = validate(input);
    if (!r.ok) { markInvalid(input, r.msg); el("compare-duration-msg").textContent = r.msg; return; }
    clearInvalid(input);
    el("compare-duration-msg").textContent = "";
    el("btn-compare").disabled = true;
    el("compare-status").textContent = "starting…";
    try {
      await api("POST", `${S.base}/compare`, { duration_s: r.value });
      lastCompareStatus = "running";
      compareData = null;
    } catch (e) {
      el("compare-status").textContent = `not started: ${e.message}`;
      el("btn-compare").disabled = false;
    }
  });
  el("compare-duration").addEventListener("input", () => {
    const r = validate(el("compare-duration"));
    if (r.ok) { clearInvalid(el("compare-duration")); el("compare-duration-msg").textContent = ""; }
    else { markInvalid(el("compare-duration"), r.msg); el("compare-duration-msg").textContent = r.msg; }
  });
}

// ------------------------------------------------------------------ tune
/* A study (app/tuning.py) runs in a worker process on the server; the page polls its
 * progress and trials once a second while it runs and draws them with Plotly: overshoot [%]
 * against rise time [s], infeasible trials grey, the feasible front outlined, the picked
 * (knee) trial a star. A click on a point applies that trial's settings to the live arm. */
const TUNE_POLL_MS = 1000;
let tuneData = null; // the last GET .../study
let tuneTimer = null;
let tuneDrawn = null; // the data drawn, so that a redraw happens only for new trials
let tuneApplied = null; // the trial applied last (its number)
let tuneClickWired = false;
const TUNE_SHORT = { overshoot_pct: "overshoot", rise_time_s: "rise time", rmse_rel: "RMSE / move", solve_time_p99_s: "p99 step time" };

function tuneTrialText(t) {
  const v = t.values;
  return `trial ${t.number}: overshoot ${fmt(v[0], 2)} %, rise ${fmt(v[1], 3)} s, RMSE/move ${fmtSig(v[2], 3)}, p99 step ${fmt(v[3] * 1e6, 0)} µs${t.feasible ? "" : " (infeasible)"}`;
}
function tuneParamsText(p) {
  return Object.entries(p || {}).map(([k, v]) => `${k} = ${typeof v === "number" ? fmtSig(v, 3) : v}`).join(", ");
}
function renderTuneStatus(d) {
  const p = d.progress;
  el("tune-progress").max = Math.max(1, p.target);
  el("tune-progress").value = p.ran;
  const running = p.status === "running" || p.status === "starting";
  el("btn-tune").disabled = running || S.role === "follower";
  el("btn-tune-stop").disabled = !running || S.role === "follower";
  const where = d.moves === "current" ? "the current move" : `moves ${d.moves}`;
  const head = `${ctrlLabel(d.controller)} on ${where}, ${fmt(d.duration_s, 1)} s each: ${p.ran} of ${p.target} trials, ${p.feasible} feasible`;
  const tail = { starting: "starting…", running: "running…", done: "done.", stopped: "stopped.", error: `failed: ${p.error || "?"}` }[p.status] || p.status;
  el("tune-status").textContent = `${head}; ${tail}`;
}
function renderTuneTrials(d) {
  const sel = el("tune-trial");
  const complete = (d.trials || []).filter((t) => t.values);
  const front = new Set(d.front || []);
  const keep = sel.value;
  const shown = complete.filter((t) => front.has(t.number)).sort((a, b) => a.values[0] - b.values[0]);
  const rest = complete.filter((t) => !front.has(t.number)).sort((a, b) => a.number - b.number);
  if (!complete.length) {
    sel.innerHTML = '<option value="">no trials yet</option>';
  } else {
    const opt = (t) => `<option value="${t.number}" title="${escapeHtml(tuneTrialText(t))}">trial ${t.number}: ${fmt(t.values[0], 2)} %, ${fmt(t.values[1], 3)} s${t.feasible ? "" : ", infeasible"}${t.number === d.picked ? " · picked (knee)" : ""}</option>`;
    sel.innerHTML = (shown.length ? `<optgroup label="the feasible front">${shown.map(opt).join("")}</optgroup>` : "")
      + (rest.length ? `<optgroup label="the other trials">${rest.map(opt).join("")}</optgroup>` : "");
    const want = keep && complete.some((t) => String(t.number) === keep) ? keep : String(d.picked ?? (shown[0] || complete[0]).number);
    sel.value = want;
  }
  el("btn-tune-apply").disabled = !complete.length || S.role === "follower";
}
async function drawTune(d) {
  if (!tabShown("tune") || tuneDrawn === d) return;
  await loadPlotly();
  const complete = (d.trials || []).filter((t) => t.values);
  const front = new Set(d.front || []);
  const hover = (t) => `${tuneTrialText(t)}<br>${tuneParamsText(t.params).replace(/, /g, "<br>")}`;
  const group = (pred) => complete.filter(pred);
  const trace = (ts, name, marker) => ({
    x: ts.map((t) => t.values[1]), y: ts.map((t) => t.values[0]), customdata: ts.map((t) => t.number),
    text: ts.map(hover), hoverinfo: "text", mode: "markers", type: "scatter", name, marker,
  });
  const traces = [
    trace(group((t) => !t.feasible), "infeasible", { color: "#b9bec8", symbol: "x", size: 8 }),
    trace(group((t) => t.feasible && !front.has(t.number)), "feasible", { color: "#4c78a8", size: 8 }),
    trace(group((t) => front.has(t.number)), "feasible front", { color: "#4c78a8", size: 12, line: { color: "#111", width: 2 } }),
  ];
  const picked = complete.find((t) => t.number === d.picked);
  if (picked) traces.push(trace([picked], `picked (trial ${picked.number})`, { color: "#d62728", symbol: "star", size: 15 }));
  const applied = complete.find((t) => t.number === tuneApplied);
  if (applied) traces.push(trace([applied], `applied (trial ${applied.number})`, { color: "rgba(0,0,0,0)", size: 20, line: { color: "#2ca02c", width: 3 } }));
  const layout = {
    height: 320, autosize: true, margin: { l: 56, r: 8, t: 8, b: 44 }, hovermode: "closest",
    xaxis: { title: { text: "mean rise time along the move [s]" }, zeroline: false },
    yaxis: { title: { text: "max overshoot [% of the move]" }, zeroline: false, rangemode: "tozero" },
    legend: { orientation: "h", y: 1.02, yanchor: "bottom", x: 0, font: { size: 11 } },
  };
  const box = el("tune-plot");
  await Plotly.react(box, traces, layout, { displaylogo: false, responsive: true, displayModeBar: false });
  if (!tuneClickWired) {
    tuneClickWired = true;
    box.on("plotly_click", (ev) => {
      const pt = ev && ev.points && ev.points[0];
      if (pt && pt.customdata !== undefined) applyTrial(pt.customdata);
    });
  }
  const imp = d.importances || {};
  const objectives = Object.keys(imp);
  const ibox = el("tune-importance");
  if (!objectives.length) {
    if (ibox.data) Plotly.purge(ibox);
    ibox.innerHTML = `<p class="note">${complete.length < 4 ? "after 4 trials" : "not yet: too few distinct trials"}</p>`;
  } else {
    const params = [...new Set(objectives.flatMap((o) => Object.keys(imp[o])))].sort();
    const bars = objectives.map((o) => ({ type: "bar", orientation: "h", name: TUNE_SHORT[o] || o, y: params, x: params.map((p) => imp[o][p] || 0) }));
    if (!ibox.data) ibox.innerHTML = "";
    await Plotly.react(ibox, bars, {
      height: Math.max(200, 40 + params.length * 16 * Math.min(objectives.length, 2)), autosize: true, barmode: "group",
      margin: { l: 150, r: 8, t: 8, b: 36 }, xaxis: { title: { text: "importance [-] (sums to 1 per objective)" } },
      yaxis: { automargin: true, tickfont: { size: 10 } }, legend: { orientation: "h", y: 1.02, yanchor: "bottom", x: 0, font: { size: 11 } },
    }, { displaylogo: false, responsive: true, displayModeBar: false });
  }
  tuneDrawn = d;
}
function renderTune(d) {
  tuneData = d;
  stats.tune = { status: d.progress.status, ran: d.progress.ran, trials: (d.trials || []).length, applied: tuneApplied };
  renderTuneStatus(d);
  renderTuneTrials(d);
  drawTune(d).catch((e) => say("tune", e.message));
}
async function pollTune() {
  clearTimeout(tuneTimer);
  tuneTimer = null;
  let d;
  try {
    d = await api("GET", `${S.base}/study`);
  } catch (e) {
    say("tune", `the study: ${e.message}`);
    const s = tuneData && tuneData.progress.status;
    if (s === "running" || s === "starting") tuneTimer = setTimeout(pollTune, 2 * TUNE_POLL_MS);
    return;
  }
  const s = d.progress.status;
  if (s === "none") return; // this session has started no study
  renderTune(d);
  if (s === "running" || s === "starting") tuneTimer = setTimeout(pollTune, TUNE_POLL_MS);
}
async function startTune() {
  const inputs = [el("tune-trials"), el("tune-duration")];
  const results = inputs.map((i) => validate(i));
  const bad = results.map((r, k) => [r, inputs[k]]).filter(([r]) => !r.ok);
  inputs.forEach((i) => clearInvalid(i));
  if (bad.length) { bad.forEach(([r, i]) => markInvalid(i, r.msg)); return; }
  el("tune-msg").textContent = "";
  el("btn-tune").disabled = true;
  el("tune-status").textContent = "starting…";
  try {
    const d = await api("POST", `${S.base}/study`, { moves: el("tune-moves").value, trials: results[0].value, duration_s: results[1].value });
    tuneApplied = null;
    tuneDrawn = null;
    renderTune({ ...d, trials: [], front: [], picked: null, importances: {} });
    tuneTimer = setTimeout(pollTune, 300);
  } catch (e) {
    const f = (e.fields || [])[0];
    const input = f && { trials: el("tune-trials"), duration_s: el("tune-duration") }[f.field];
    if (input) markInvalid(input, e.message);
    else el("tune-msg").textContent = e.message;
    el("tune-status").textContent = `not started: ${e.message}`;
    el("btn-tune").disabled = S.role === "follower";
  }
}
async function applyTrial(number) {
  if (S.role === "follower") { el("tune-applied").textContent = "read-only: a follower cannot change the arm"; return; }
  el("tune-applied").textContent = `applying trial ${number}…`;
  try {
    const r = await api("POST", `${S.base}/study/apply`, { trial: Number(number) });
    tuneApplied = r.trial;
    renderConfig(r.config);
    const t = tuneData && (tuneData.trials || []).find((x) => x.number === r.trial);
    el("tune-applied").textContent = `trial ${r.trial} applied to the arm${t ? `: ${tuneParamsText(t.params)}` : ""}. Reset runs the move again from its start with them; Preset: paper brings the paper's settings back to compare.`;
    if (tuneData) { tuneDrawn = null; renderTune(tuneData); }
  } catch (e) {
    el("tune-applied").textContent = `not applied: ${e.message}`;
  }
}
function wireTune() {
  el("btn-tune").addEventListener("click", startTune);
  el("btn-tune-stop").addEventListener("click", async () => {
    el("btn-tune-stop").disabled = true;
    try { renderTune({ ...tuneData, ...(await api("DELETE", `${S.base}/study`)) }); } catch (e) { say("tune", e.message); }
    pollTune();
  });
  el("btn-tune-apply").addEventListener("click", () => { const v = el("tune-trial").value; if (v !== "") applyTrial(v); });
  for (const input of [el("tune-trials"), el("tune-duration")]) {
    input.addEventListener("input", () => {
      const r = validate(input);
      if (r.ok) clearInvalid(input); else markInvalid(input, r.msg);
    });
  }
}

// ------------------------------------------------------------------ export
function updateExportLinks() {
  const source = el("export-compare").checked ? "compare" : "run";
  for (const f of ["html", "json", "csv"]) el(`export-${f}`).href = `${S.base}/report?format=${f}&source=${source}`;
}

// ------------------------------------------------------------------ tabs
// a lesson that asks for another horizon leads to the control (issue 11, defect 13)
document.getElementById("lesson-horizons")?.addEventListener("click", () => {
  selectTab("controls");
  const p = document.getElementById("horizon-p");
  p?.closest("details")?.setAttribute("open", "");
  p?.scrollIntoView({ block: "center" });
  p?.focus();
});

// the tuning lesson leads to the Tune panel
document.getElementById("lesson-tune")?.addEventListener("click", () => {
  selectTab("tune");
  const b = document.getElementById("btn-tune");
  b?.scrollIntoView({ block: "center" });
  b?.focus();
});

function selectTab(name, focus = false) {
  document.querySelectorAll("#tabs [role=tab]").forEach((t) => {
    const on = t.dataset.tab === name;
    t.setAttribute("aria-selected", String(on));
    t.tabIndex = on ? 0 : -1;
    if (on && focus) t.focus();
  });
  document.querySelectorAll("[role=tabpanel]").forEach((p) => { p.hidden = p.dataset.panel !== name; });
  if (name === "equations" && lastState) renderEquations(lastState);
  if (name === "compare") {
    if (compareData) drawCompare();
    if (window.Plotly && el("compare-plot").data) Plotly.Plots.resize("compare-plot");
  }
  if (name === "replay" && window.Plotly && el("replay-plot").data) Plotly.Plots.resize("replay-plot");
  if (name === "tune") {
    if (tuneData) { tuneDrawn = null; drawTune(tuneData).catch((e) => say("tune", e.message)); }
    else pollTune();
  }
}
function wireTabs() {
  const list = Array.from(document.querySelectorAll("#tabs [role=tab]"));
  list.forEach((t, i) => {
    t.addEventListener("click", () => selectTab(t.dataset.tab));
    t.addEventListener("keydown", (ev) => {
      let k = null;
      if (ev.key === "ArrowRight") k = (i + 1) % list.length;
      else if (ev.key === "ArrowLeft") k = (i - 1 + list.length) % list.length;
      else if (ev.key === "Home") k = 0;
      else if (ev.key === "End") k = list.length - 1;
      if (k !== null) { ev.preventDefault(); selectTab(list[k].dataset.tab, true); }
    });
  });
}

// ------------------------------------------------------------------ stream
let closesInRow = 0;
function connect() {
  stream = openStream(`${S.base}/stream?decimate=${DECIMATE}`, {
    onOpen() {
      closesInRow = 0;
      el("st-conn").textContent = "live";
      el("st-conn").className = "chip good";
    },
    onClose(ev, retry) {
      closesInRow += 1;
      el("st-conn").textContent = `reconnecting in ${fmt(retry / 1000, 1)} s`;
      el("st-conn").className = "chip bad";
      if (closesInRow >= 2 && S.key) {
        api("GET", `/api/sessions/${enc(S.key)}`).catch((e) => { if (e.status === 404) { stream.close(); sessionGone(); } });
      }
    },
    onMessage(msg) {
      stats.messages += 1;
      if (msg.type === "samples") onSamples(msg);
      else if (msg.type === "state") { stats.stateMessages += 1; renderState(msg); }
      else if (msg.type === "config") renderConfig(msg); // the config's fields, and type: "config"
      else if (msg.type === "table") renderTable3(msg.table);
      else if (msg.type === "reset") { if (msg.epoch !== epoch) { epoch = msg.epoch; stats.epoch = epoch; clearBuffers(); } }
    },
  });
}

// ------------------------------------------------------------------ start
async function main() {
  fillRaceLegends();
  buildVectorInputs();
  wireTabs();
  wireControls();
  wireReplay();
  wireCompare();
  wireTune();
  el("export-compare").addEventListener("change", updateExportLinks);
  let sinfo;
  try {
    sinfo = await startSession();
  } catch (e) {
    el("role").textContent = "no lab";
    el("role").className = "chip bad";
    banner(`<span>No lab of your own: ${escapeHtml(e.message)}</span> <button type="button" id="btn-join-instead">Join the shared arm</button>`, "bad");
    el("btn-join-instead").addEventListener("click", () => { location.href = "/?shared=1"; });
    return;
  }
  applyRole(sinfo);
  updateExportLinks();
  const [inf, sch, cfg, state, scene] = await Promise.all([
    api("GET", "/api/info"), api("GET", "/openapi.json").catch(() => null), api("GET", `${S.base}/config`),
    api("GET", `${S.base}/state`), api("GET", `${S.base}/scene`).catch(() => ({})),
  ]);
  info = inf;
  schema = sch;
  T = info.sample_time_s || T;
  if (info.viser_port) {
    el("viser").src = viserUrl(info.viser_port, S.key);
    // a fresh 3D client starts at the server's initial camera (its scene is the session's)
    el("btn-view-reset").addEventListener("click", () => { el("viser").src = viserUrl(info.viser_port, S.key); });
  } else {
    el("btn-view-reset").hidden = true;
    el("viser").srcdoc = '<body style="margin:0;display:flex;align-items:center;justify-content:center;height:100vh;font:15px system-ui;color:#596070;background:#e7e9ee;text-align:center">The 3D view is off: this server runs without its Viser port.</body>';
    el("view-hint").textContent = "No 3D view on this server: set the target with the fields.";
  }
  if (!scene || !Object.keys(scene).length) {
    document.querySelectorAll("[data-scene]").forEach((b) => { b.disabled = true; });
    el("scene-note").textContent = "The 3D view is off on this server.";
  } else {
    el("show-bounds").checked = scene.show_bounds ?? scene.bounds ?? true;
    el("show-trail").checked = scene.show_trail ?? scene.trail ?? true;
    el("show-prediction").checked = scene.show_prediction ?? scene.prediction ?? true;
  }
  renderConfig(cfg, { force: true });
  epoch = state.epoch;
  stats.epoch = epoch;
  setLanes(Object.keys(state.lanes || {}));
  renderState(state);
  loadLessons();
  pollTune(); // a study this session started before a reload
  connect();
  requestAnimationFrame(frame);
}
main().catch((e) => say("start", `could not start: ${e.message}`));
