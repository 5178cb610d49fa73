/* MPC Lab, the teacher's view: every live session, updated every 2 s; click a row to
 * follow it (the 3D view bound to its follow token, or the lab page read-only when the
 * server has no 3D view); pause, resume or reset every session; every report in one zip.
 * The token comes in the page's address (?token=...) and goes with each request in the
 * X-Teacher-Token header. */
import { api, fmt, fmtDuration, fmtSig, escapeHtml, ctrlLabel, ctrlColor, viserUrl, DEG, isNum, fillRaceLegends } from "./lab.js";

const el = (id) => document.getElementById(id);
const token = new URLSearchParams(location.search).get("token") || "";
const headers = { "X-Teacher-Token": token };
const POLL_MS = 2000;
// a poll with no answer by then is given up and the next one sent, with twice the time
// (up to a minute: a server that is slow, not gone, still gets its list through)
const POLL_TIMEOUT_MS = 10000;
let pollTimeoutMs = POLL_TIMEOUT_MS;
let info = null;
let followed = null; // follow token of the followed session
let rows = [];

function say(text, kind = "error") {
  const box = el("messages");
  box.innerHTML = text ? `<div class="msg ${kind}"><span>${escapeHtml(text)}</span></div>` : "";
}

function targetText(t) {
  if (!Array.isArray(t)) return "–";
  return `${t.slice(0, 3).map((v) => fmt(v, 3)).join(", ")}; ${t.slice(3).map((v) => fmt(v * DEG, 0)).join(", ")}`;
}

function stateText(s) {
  if (s.fault) return ["stopped: its step failed", "bad"];
  if (s.paused) return ["paused", "warn"];
  if (s.idle_paused) return ["paused while idle", "warn"];
  return ["running", "good"];
}

function renderRows(list) {
  rows = list;
  // the race's legend over the followed 3D view (the lab page, shown without a 3D port,
  // has its own)
  const f = list.find((s) => s.follow_token === followed);
  el("follow-wrap").classList.toggle("race", !!(f && f.mode === "race" && info && info.viser_port));
  const body = el("sessions").tBodies[0];
  if (!list.length) {
    body.innerHTML = '<tr><td colspan="9" class="note">No session yet: each student who opens the lab gets one.</td></tr>';
    return;
  }
  body.innerHTML = list.map((s) => {
    const name = s.shared ? "shared arm" : s.label || `(no name) ${s.id.slice(0, 4)}`;
    const mode = s.mode === "race" ? "race: LMPC, AMPC, NMPC" : ctrlLabel(s.controller);
    const lesson = s.lesson ? `${escapeHtml(s.lesson.title)}: ${s.lesson.status === "finished" ? "finished" : `${fmt((s.lesson.progress || 0) * 100, 0)} %`}` : "–";
    const late = `${s.late_steps} of ${s.steps}${s.resyncs ? `, ${s.resyncs} resyncs` : ""}`;
    const [state, cls] = stateText(s);
    const sel = s.follow_token === followed;
    return `<tr data-session-id="${escapeHtml(s.id)}" data-follow="${escapeHtml(s.follow_token)}" tabindex="0" aria-selected="${sel}" class="${sel ? "selected" : ""}">` +
      `<td>${escapeHtml(name)}</td><td style="color:${s.mode === "race" ? "inherit" : ctrlColor(s.controller)}">${escapeHtml(mode)}</td>` +
      `<td>${targetText(s.target)}</td><td>${!isNum(s.error_mm) ? "–" : s.error_mm < 0.1 ? "< 0.1" : fmtSig(s.error_mm, 3)}</td><td>${fmt(s.t, 1)}</td>` +
      `<td>${lesson}</td><td class="${s.late_steps > 0.01 * s.steps ? "violated" : ""}">${late}</td><td>${fmtDuration(s.idle_s)}</td>` +
      `<td><span class="chip ${cls}"${s.fault ? ` title="${escapeHtml(s.fault)}"` : ""}>${state}</span></td></tr>`;
  }).join("");
  body.querySelectorAll("tr[data-session-id]").forEach((tr) => {
    tr.addEventListener("click", () => follow(tr.dataset.follow));
    tr.addEventListener("keydown", (ev) => {
      if (ev.key === "Enter" || ev.key === " ") { ev.preventDefault(); follow(tr.dataset.follow); }
    });
  });
}

function follow(followToken) {
  followed = followToken;
  const s = rows.find((r) => r.follow_token === followToken);
  const name = s ? (s.shared ? "the shared arm" : s.label || `session ${s.id.slice(0, 4)}`) : "a session";
  el("follow-title").textContent = `Following ${name} (read-only)`;
  const page = `/?follow=${encodeURIComponent(followToken)}`;
  const view = el("follow-view");
  view.removeAttribute("srcdoc"); // srcdoc wins over src
  view.src = info && info.viser_port ? viserUrl(info.viser_port, followToken) : page;
  const open = el("follow-open");
  open.href = page;
  open.hidden = false;
  renderRows(rows);
}

async function refresh() {
  try {
    const data = await api("GET", "/api/sessions", undefined, { headers, timeoutMs: pollTimeoutMs });
    pollTimeoutMs = POLL_TIMEOUT_MS;
    const srv = data.server;
    el("t-seats").textContent = `seats ${srv.seats_used} of ${srv.seats_allowed}`;
    if (srv.loop_budget_s) {
      const pct = (100 * srv.loop_reserved_s) / srv.loop_budget_s;
      el("t-seats").textContent += `, loop ${fmt(pct, 0)} % taken`;
      el("t-seats").title = `the seated sessions' steps take ${fmt(srv.loop_reserved_s * 1e6, 0)} of the ${fmt(srv.loop_budget_s * 1e6, 0)} us a period the loop has for them: a new session or a costlier setting is refused past it`;
    }
    const w = srv.recent;
    const steal = w.host_steal_fraction == null ? "" : `; the host took ${fmt(w.host_steal_fraction * 100, 0)} % of the CPU`;
    el("t-loop").textContent = `loop: ${fmt(w.late_fraction * 100, 1)} % late (last ${fmt(w.window_s, 0)} s)${w.resyncs ? `, ${w.resyncs} resyncs` : ""}`;
    el("t-loop").className = `chip num ${w.late_fraction > 0.01 || w.resyncs ? "bad" : ""}`;
    el("t-loop").title = `over the last ${fmt(w.window_s, 0)} s: ${w.late_steps} of ${w.steps} steps started late${steal}. Since the server started: ${srv.late_steps} of ${srv.steps} (${fmt(srv.late_fraction * 100, 2)} %), ${srv.resyncs} resyncs, max lag ${fmt(srv.max_lag_s * 1e3, 1)} ms; ${srv.sessions_live} sessions running; ${srv.reaped} closed for being idle`;
    el("t-admit").hidden = !srv.admission_closed;
    el("t-admit").title = srv.admission_closed || "";
    el("t-conn").textContent = "live";
    el("t-conn").className = "chip good";
    renderRows(data.sessions);
    if (!data.sessions.some((s) => s.follow_token === followed) && followed) {
      el("follow-title").textContent = "The followed session has closed";
    }
  } catch (e) {
    el("t-conn").textContent = e.status === 403 ? "no access" : "not answering";
    el("t-conn").className = "chip bad";
    say(e.status === 403 ? "This page needs the teacher's link that `mpclab serve` printed (with its token)." : e.message);
    if (e.status === 403) return;
    if (e.status === 0) pollTimeoutMs = Math.min(2 * pollTimeoutMs, 60000);
  }
  setTimeout(refresh, POLL_MS);
}

async function all(what, question) {
  if (question && !confirm(question)) return;
  try {
    const r = await api("POST", `/api/teacher/${what}`, undefined, { headers });
    const n = Object.values(r)[0];
    say(`${what.replace("-all", "")}: ${n} session${n === 1 ? "" : "s"}`, "info");
  } catch (e) {
    say(e.message);
  }
}

async function main() {
  fillRaceLegends();
  el("btn-zip").href = `/api/teacher/reports.zip?token=${encodeURIComponent(token)}`;
  el("btn-pause-all").addEventListener("click", () => all("pause-all"));
  el("btn-resume-all").addEventListener("click", () => all("resume-all"));
  el("btn-reset-all").addEventListener("click", () => all("reset-all", "Reset every session to t = 0? Their current moves are lost."));
  el("follow-view").srcdoc = '<body style="margin:0;display:flex;align-items:center;justify-content:center;height:100vh;font:15px system-ui;color:#596070;background:#e7e9ee">Click a session in the list to follow it here.</body>';
  try { info = await api("GET", "/api/info"); } catch (e) { info = null; }
  refresh();
}
main();
