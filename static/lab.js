/* MPC Lab: the one module of shared page code (the lab page app.js and the teacher's page
 * teacher.js import it). Plain ES module, no build step, nothing from a CDN.
 *
 *   api()          fetch JSON with the server's one error envelope
 *                  {"detail": [{"field", "msg", "allowed"}]} turned into an ApiError
 *   fmt*()         numbers for people: fixed decimals without "-0.0", significant digits,
 *                  axis ticks of one step, powers of ten, degrees
 *   colours        per controller (the same as the 3D arms and the reports), channel, joint
 *   table3Html()   the paper's Table 3 as an HTML table, ours beside the paper's
 *   openStream()   the WebSocket client (JSON messages, reconnect with backoff)
 *   viserUrl()     the 3D view's address bound to a session key
 */

export const CHANNELS = ["x", "y", "z", "roll", "pitch", "yaw"];
export const COST_TERMS = ["J_y", "J_u", "J_du", "J_eps"];
export const CONTROLLERS = ["lmpc", "ampc", "nmpc"];
export const DEG = 180 / Math.PI;

// ------------------------------------------------------------------ colours
/** One colour per controller: the race's three arms in 3D (app/scene.py LANE_COLOURS), the
 * race legend over the 3D view (style.css #race-legend), the plots, Table 3, reports. */
export const CTRL_COLORS = { lmpc: "#d62728", ampc: "#1f77b4", nmpc: "#2ca02c" };
/** Okabe-Ito: tells apart for colour-blind readers too. x y z roll pitch yaw. */
export const CHANNEL_COLORS = ["#0072b2", "#d55e00", "#009e73", "#cc79a7", "#e69f00", "#56b4e9"];
/** Joints 1-6. */
export const JOINT_COLORS = ["#0072b2", "#d55e00", "#009e73", "#cc79a7", "#e69f00", "#56b4e9"];
export const CTRL_LABELS = { lmpc: "LMPC", ampc: "AMPC", nmpc: "NMPC" };

export function ctrlColor(name, i = 0) {
  return CTRL_COLORS[name] || JOINT_COLORS[i % JOINT_COLORS.length];
}
export function ctrlLabel(name) {
  return CTRL_LABELS[name] || String(name || "").toUpperCase();
}

// ------------------------------------------------------------------ formatting
export const isNum = (v) => typeof v === "number" && Number.isFinite(v);

/** Fixed decimals; null/NaN -> "–"; never "-0.0" (a value that rounds to zero has no sign). */
export function fmt(v, digits = 2) {
  if (!isNum(v)) return "–";
  let s = v.toFixed(digits);
  if (/^-0(\.0+)?$/.test(s)) s = s.slice(1);
  return s;
}

function trimZeros(s) {
  return s.includes(".") && !s.includes("e") ? s.replace(/\.?0+$/, "") : s;
}

const SUPERSCRIPT = { "-": "⁻", 0: "⁰", 1: "¹", 2: "²", 3: "³", 4: "⁴", 5: "⁵", 6: "⁶", 7: "⁷", 8: "⁸", 9: "⁹" };
/** 10 to a power, written with superscripts: pow10(-5) -> "10⁻⁵". */
export function pow10(k) {
  return "10" + String(k).split("").map((c) => SUPERSCRIPT[c] || c).join("");
}

/** Scientific notation for people: 3.4 × 10⁻⁵. */
export function fmtSci(v, digits = 2) {
  if (!isNum(v)) return "–";
  if (v === 0) return "0";
  if (Math.abs(v) >= 1e-3 && Math.abs(v) < 1e4) return fmtSig(v, digits + 1);
  const k = Math.floor(Math.log10(Math.abs(v)));
  let m = v / 10 ** k;
  let mk = k;
  if (Math.abs(Number(m.toFixed(digits))) >= 10) { m /= 10; mk += 1; }
  const ms = trimZeros(m.toFixed(digits));
  return ms === "1" ? pow10(mk) : ms === "-1" ? `−${pow10(mk)}` : `${ms.replace("-", "−")} × ${pow10(mk)}`;
}

/** `sig` significant digits, trailing zeros trimmed, scientific only when very small/large. */
export function fmtSig(v, sig = 4) {
  if (!isNum(v)) return "–";
  if (v === 0) return "0";
  const a = Math.abs(v);
  if (a >= 1e7 || a >= 10 ** (sig + 1) || a < 1e-4) return fmtSci(v, sig - 1);
  const dec = Math.max(0, sig - 1 - Math.floor(Math.log10(a)));
  return trimZeros(fmt(v, dec));
}

/** A percentage near 100 that is not 100 is not shown as 100. */
export function fmtPct(v, digits = 2) {
  if (!isNum(v)) return "–";
  const s = fmt(v, digits);
  if (v < 100 && Number(s) >= 100) return `> ${fmt(100 - 10 ** -digits, digits)}`;
  return s;
}

/** A number as an input field shows it: 5 significant digits (250, not 249.99867), plain
 * decimal notation a person can edit back. */
export function fmtInput(v) {
  if (!isNum(v)) return "";
  if (v === 0) return "0";
  const a = Math.abs(v);
  if (a < 1e-4) return String(Number(v.toExponential(4)));
  return String(Number(v.toPrecision(5)));
}

/** Axis tick labels: every label of one axis with the decimals its step needs
 * (a step of 0.15 gets two, 0.2 one, 5 none), never "-0". */
export function fmtTicks(splits, incr) {
  let dec = 2;
  if (isNum(incr) && incr > 0) {
    dec = 0;
    while (dec < 8 && Math.abs(Math.round(incr * 10 ** dec) - incr * 10 ** dec) > 1e-6 * 10 ** dec) dec++;
  }
  return splits.map((v) => (v === null || v === undefined ? "" : fmt(Math.abs(v) < incr * 1e-6 ? 0 : v, dec)));
}

/** Wrap an angle [deg] into (-180, 180]. */
export function wrapDeg(a) {
  return 180 - ((((180 - a) % 360) + 360) % 360);
}

export function escapeHtml(s) {
  return String(s ?? "").replace(/[&<>"']/g, (c) => ({ "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;", "'": "&#39;" })[c]);
}

/** Seconds as people say them: 42 s, 3 min 5 s, 2 h 4 min. */
export function fmtDuration(s) {
  if (!isNum(s)) return "–";
  const whole = Math.round(s);  // round once, then split: never "1 min 60 s"
  if (whole < 60) return `${whole} s`;
  if (whole < 3600) return `${Math.floor(whole / 60)} min ${whole % 60} s`;
  const minutes = Math.round(whole / 60);
  return `${Math.floor(minutes / 60)} h ${minutes % 60} min`;
}

// ------------------------------------------------------------------ fetch
/** A refused request: HTTP status and the envelope's fields ([{field, msg, allowed}]). */
export class ApiError extends Error {
  constructor(status, fields, message) {
    super(message);
    this.status = status;
    this.fields = fields;
  }
}

/** One envelope entry in words: "x: 0.9 m is outside ... (allowed: ...)". The field name is
 * not repeated when the message already starts with it, and "body" is not a field a person
 * knows. */
export function describeField(d, names = {}) {
  const field = d.field || "";
  const msg = String(d.msg || "");
  const known = names[field] || field;
  const prefix = !field || field === "body" || msg.startsWith(field + ":") || msg.startsWith(known + ":") ? "" : `${known}: `;
  return `${prefix}${msg}${d.allowed ? ` (allowed: ${d.allowed})` : ""}`;
}

export function describeError(status, body, statusText = "") {
  const detail = body && body.detail;
  if (Array.isArray(detail)) {
    return detail.map((d) => (typeof d === "string" ? d : describeField(d))).join("; ");
  }
  if (typeof detail === "string") return detail;
  return `${status} ${statusText}`.trim();
}

/** fetch JSON. body: an object (sent as JSON) or, with opts.raw, a string/Blob sent as is.
 * Resolves with the decoded answer (null if it has none); rejects with ApiError. */
export async function api(method, path, body, opts = {}) {
  const init = { method, headers: { ...(opts.headers || {}) } };
  if (opts.raw !== undefined) {
    init.body = opts.raw;
    init.headers["Content-Type"] = "application/json";
  } else if (body !== undefined) {
    init.body = JSON.stringify(body);
    init.headers["Content-Type"] = "application/json";
  }
  // opts.timeoutMs: a request (its answer's body included) that is not over by then is given
  // up (a poll that hung would otherwise stop the poller's loop for good)
  let timer = null;
  if (opts.timeoutMs && typeof AbortController !== "undefined") {
    const abort = new AbortController();
    timer = setTimeout(() => abort.abort(), opts.timeoutMs);
    init.signal = abort.signal;
  }
  const noAnswer = (e) => new ApiError(0, [], `the server does not answer (${
    init.signal && init.signal.aborted ? `no answer in ${opts.timeoutMs / 1000} s` : e.message})`);
  let res, text;
  try {
    res = await fetch(path, init);
    text = await res.text();
  } catch (e) {
    throw noAnswer(e);
  } finally {
    clearTimeout(timer);
  }
  let data = null;
  if (text) {
    try { data = JSON.parse(text); } catch (e) { data = null; }
  }
  if (!res.ok) {
    const fields = data && Array.isArray(data.detail) ? data.detail.filter((d) => typeof d === "object") : [];
    throw new ApiError(res.status, fields, describeError(res.status, data, res.statusText));
  }
  return data;
}

// ------------------------------------------------------------------ Table 3
function fmtCell(parameter, v) {
  if (!isNum(v)) return "–";
  if (/accuracy/i.test(parameter)) return fmtPct(v, 2);
  if (v !== 0 && Math.abs(v) < 1e-4) return `<span title="${v.toExponential(2)}">≈ 0</span>`;
  return fmtSig(v, 4);
}

/** Fill every race legend of the page (``ul.race-legend``, over a 3D view of a race): one
 * entry per controller, its dot in the controller's colour (the arms' and the plots'). */
export function fillRaceLegends() {
  for (const ul of document.querySelectorAll("ul.race-legend")) {
    ul.innerHTML = CONTROLLERS.map((c) => `<li data-lane="${c}"><span class="dot" style="background:${CTRL_COLORS[c]}"></span>${CTRL_LABELS[c]}</li>`).join("");
  }
}

/** Table 3 (rows as the server gives them: {parameter, lmpc, ampc, nmpc, paper_lmpc, ...})
 * as an HTML table: per controller our value, then the paper's beside it. */
export function table3Html(rows, lanes = CONTROLLERS, opts = {}) {
  const names = lanes.filter((n) => rows && rows.length && n in rows[0]);
  if (!rows || !rows.length || !names.length) return `<p class="note">${escapeHtml(opts.empty || "Table 3 needs a few samples of the move first.")}</p>`;
  const id = opts.id ? ` id="${escapeHtml(opts.id)}"` : "";
  const caption = opts.caption ? `<caption>${escapeHtml(opts.caption)}</caption>` : "";
  const head1 = names.map((n) => `<th colspan="2" scope="colgroup" style="color:${ctrlColor(n)}">${ctrlLabel(n)}</th>`).join("");
  const head2 = names.map(() => `<th scope="col">ours</th><th scope="col" class="paper">paper</th>`).join("");
  const body = rows.map((r) => {
    const cells = names.map((n) => `<td>${fmtCell(r.parameter, r[n])}</td><td class="paper">${fmtCell(r.parameter, r[`paper_${n}`])}</td>`).join("");
    return `<tr><th scope="row">${escapeHtml(r.parameter)}</th>${cells}</tr>`;
  }).join("");
  return `<table class="table3"${id}>${caption}<thead><tr><th rowspan="2" scope="col">parameter</th>${head1}</tr><tr>${head2}</tr></thead><tbody>${body}</tbody></table>`;
}

// ------------------------------------------------------------------ WebSocket
export function wsUrl(path) {
  const proto = location.protocol === "https:" ? "wss" : "ws";
  return `${proto}://${location.host}${path}`;
}

/** A WebSocket of JSON messages that reconnects with backoff (0.5 s doubling to 10 s).
 * handlers: onMessage(msg), onOpen(), onClose(event, retryInMs). Returns {close()}. */
export function openStream(path, handlers) {
  let ws = null;
  let delay = 500;
  let timer = null;
  let closed = false;
  function connect() {
    ws = new WebSocket(wsUrl(path));
    ws.onopen = () => {
      delay = 500;
      if (handlers.onOpen) handlers.onOpen();
    };
    ws.onmessage = (ev) => {
      let msg;
      try { msg = JSON.parse(ev.data); } catch (e) { return; }
      handlers.onMessage(msg);
    };
    ws.onerror = () => { /* onclose follows */ };
    ws.onclose = (ev) => {
      if (closed) return;
      if (handlers.onClose) handlers.onClose(ev, delay);
      timer = setTimeout(connect, delay);
      delay = Math.min(delay * 2, 10000);
    };
  }
  connect();
  return {
    close() {
      closed = true;
      clearTimeout(timer);
      if (ws) ws.close();
    },
  };
}

// ------------------------------------------------------------------ 3D view, scripts
/** The Viser client's address, bound to a session id or follow token (none: the shared arm). */
export function viserUrl(port, key) {
  const host = location.hostname;
  const ws = `ws://${host}:${port}/` + (key ? `?session=${encodeURIComponent(key)}` : "");
  return `http://${host}:${port}/?websocket=${encodeURIComponent(ws)}`;
}

const scripts = {};
/** Load a classic script once (Plotly is loaded only when a comparison or a replay needs it). */
export function loadScript(src) {
  if (!scripts[src]) {
    scripts[src] = new Promise((resolve, reject) => {
      const s = document.createElement("script");
      s.src = src;
      s.onload = () => resolve();
      s.onerror = () => reject(new Error(`could not load ${src}`));
      document.head.appendChild(s);
    });
  }
  return scripts[src];
}
export const loadPlotly = () => loadScript("/vendor/plotly.min.js");
