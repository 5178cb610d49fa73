"""Run records: building them from a simulation, JSON and CSV, and the HTML report.

The run record (JSON, SI units; see README "Run record"):

``t`` [N] s, ``q`` [N][6] rad (measured joints), ``qd`` [N][6] rad/s, ``u`` [N][6] rad/s
(the MPC's command), ``y`` [N][6] (tool0 pose of q: m, rad, URDF rpy), ``target`` [6]
(the last set-point; ``target_history`` lists every change), ``solve_time_s`` [N],
``status`` [N], ``fallback`` [N], ``iterations`` [N], ``cost`` {J_y, J_u, J_du, J_eps: [N]},
``slack`` [N], ``metrics`` (see :mod:`core.metrics`), ``config``, ``summary``.
"""

from __future__ import annotations

import csv
import io
import json
import math
from typing import Any

import numpy as np
from mpclab.core.controllers.base import COST_TERMS
from mpclab.core.metrics import PAPER_TABLE3, run_metrics
from mpclab.core.robot import CHANNELS

SCHEMA = "mpclab.run/1"


def _clean(x):
    """JSON-safe: numpy to lists, non-finite floats to None."""
    if isinstance(x, dict):
        return {str(k): _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    if isinstance(x, np.ndarray):
        return _clean(x.tolist())
    if isinstance(x, (np.floating, float)):
        v = float(x)
        return v if math.isfinite(v) else None
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    return x


def move_start(sim) -> int:
    """The recorded sample at which the current move began (the last set-point change)."""
    start = sim.target_changes[-1][1] if sim.target_changes else 0
    return min(start, max(len(sim.recorder) - 1, 0))


def make_run_record(sim, start: int | None = None, extra: dict | None = None) -> dict:
    """The run record of a :class:`core.simulation.Simulation`'s recorded samples.

    Metrics are of the move since the last set-point change (or since ``start``)."""
    rec = sim.recorder
    a = rec.arrays()
    T = sim.config.mpc.sample_time_s
    start = move_start(sim) if start is None else min(start, max(len(rec) - 1, 0))
    metrics = (
        run_metrics(
            a["t"],
            a["y"],
            a["target"],
            a["solve_time_s"],
            T,
            ok=rec.ok,
            fallback=rec.fallback,
            slack=rec.slack,
            mv_at_bound=rec.mv_at_bound,
            rate_at_bound=rec.rate_at_bound,
            status=rec.status,
            start=start,
        )
        if len(rec)
        else None
    )
    lim = sim.robot.limits
    u = a["u"]
    q = a["q"]
    du = np.abs(np.diff(u, axis=0)) if len(u) > 1 else np.zeros((0, 6))
    du_max = sim.controller.du_max
    mv_max = sim.controller.mv_max
    summary: dict[str, Any] = {
        "steps": len(rec),
        "duration_s": float(len(rec) * T),
        "wall_time_s": getattr(sim, "wall_time_s", None),
        "max_abs_u_over_limit": _clean(np.max(np.abs(u) / mv_max, axis=0)) if len(u) else None,
        "max_abs_du_over_limit": _clean(np.max(du / du_max, axis=0)) if len(du) else None,
        "mv_bounds_respected": bool(np.all(np.abs(u) <= mv_max + 1e-9)) if len(u) else True,
        "rate_bounds_respected": bool(np.all(du <= du_max + 1e-9)) if len(du) else True,
        "joint_ranges_respected": bool(
            np.all(q >= lim.lower - 1e-9) and np.all(q <= lim.upper + 1e-9)
        )
        if len(q)
        else True,
        "plant_limit_hits": int(getattr(sim.plant, "limit_hits", 0)),
    }
    if summary["wall_time_s"]:
        summary["real_time_factor"] = summary["duration_s"] / summary["wall_time_s"]
    record: dict[str, Any] = {
        "schema": SCHEMA,
        "units": {
            "t": "s",
            "q": "rad",
            "qd": "rad/s",
            "u": "rad/s",
            "y": "m (x, y, z), rad (roll, pitch, yaw; URDF rpy)",
            "solve_time_s": "s",
        },
        "channels": list(CHANNELS),
        "controller": sim.config.controller,
        "plant": sim.config.plant,
        "config": {**sim.config.to_dict(), "start_q": sim.start_q.tolist()},
        "t": a["t"],
        "q": q,
        "qd": a["qd"],
        "u": u,
        "y": a["y"],
        "target": sim.target,
        "target_history": [
            {
                "t": t,
                "sample": i,
                "target": a["target"][i].tolist() if i < len(rec) else sim.target.tolist(),
            }
            for t, i in sim.target_changes
        ],
        "solve_time_s": a["solve_time_s"],
        "status": rec.status.tolist(),
        "fallback": rec.fallback.tolist(),
        "iterations": rec.iterations.tolist(),
        "cost": {k: rec.cost[:, j].tolist() for j, k in enumerate(COST_TERMS)},
        "slack": rec.slack.tolist(),
        "metrics": metrics,
        "summary": summary,
    }
    if extra:
        record.update(extra)
    return _clean(record)


_TILED = ("q", "qd", "u", "y", "solve_time_s", "iterations", "slack")  # numbers per sample
_TILED_TEXT = ("status", "fallback")


def tile_record(rec: dict, n: int, decimals: int = 6) -> dict:
    """A run record's samples repeated to ``n`` samples, at increasing times (k T), numbers
    rounded to ``decimals`` places: a large record for load tests and soaks."""
    n0 = len(rec["t"])
    idx = np.arange(n) % n0
    T = float(rec["config"]["mpc"]["sample_time_s"])
    out = dict(rec)
    out["t"] = np.round(np.arange(n) * T, decimals).tolist()
    for key in _TILED:
        out[key] = np.round(np.asarray(rec[key], float)[idx], decimals).tolist()
    for key in _TILED_TEXT:
        out[key] = [rec[key][i] for i in idx]
    out["cost"] = {
        k: np.round(np.asarray(v, float)[idx], decimals).tolist() for k, v in rec["cost"].items()
    }
    out["target_history"] = rec["target_history"][:1]
    return out


def sized_record_json(rec: dict, size_bytes: float, decimals: int = 6) -> tuple[bytes, int]:
    """(JSON, samples) of ``rec`` tiled to about ``size_bytes`` of JSON, at most
    MAX_REPLAY_SAMPLES samples."""
    n = len(rec["t"])
    for _ in range(3):  # the fixed part (config, metrics) matters for small n only
        size = len(json.dumps(tile_record(rec, n, decimals)))
        n = min(MAX_REPLAY_SAMPLES, max(1, int(n * size_bytes / size)))
    return json.dumps(tile_record(rec, n, decimals)).encode(), n


def to_json(record: dict, indent: int | None = None) -> str:
    return json.dumps(_clean(record), indent=indent, allow_nan=False)


def to_csv(record: dict) -> str:
    """One row per control sample: t, q1..q6, qd1..qd6, u1..u6, pose, target, solve time."""
    buf = io.StringIO()
    w = csv.writer(buf)
    header = (
        ["t_s"]
        + [f"q{i}_rad" for i in range(1, 7)]
        + [f"qd{i}_rad_s" for i in range(1, 7)]
        + [f"u{i}_rad_s" for i in range(1, 7)]
        + [f"{c}_{'m' if j < 3 else 'rad'}" for j, c in enumerate(CHANNELS)]
        + [f"target_{c}_{'m' if j < 3 else 'rad'}" for j, c in enumerate(CHANNELS)]
        + ["solve_time_s", "status", "fallback"]
        + list(COST_TERMS)
    )
    w.writerow(header)
    hist = record.get("target_history") or []
    starts = [h["sample"] for h in hist]
    for i, t in enumerate(record["t"]):
        k = max((n for n, s in enumerate(starts) if s <= i), default=None)
        tgt = hist[k]["target"] if k is not None else record["target"]
        w.writerow(
            [t]
            + record["q"][i]
            + record["qd"][i]
            + record["u"][i]
            + record["y"][i]
            + tgt
            + [record["solve_time_s"][i], record["status"][i], record["fallback"][i] or ""]
            + [record["cost"][k2][i] for k2 in COST_TERMS]
        )
    return buf.getvalue()


# ---------------------------------------------------------------------------- tables
def _fmt(v, nd=3):
    if v is None:
        return "n/a"
    return f"{v:.{nd}f}"


def table3_rows(records: dict[str, dict]) -> list[dict]:
    """Rows of the paper's Table 3 with our figures and the paper's beside them.

    ``records`` maps controller name -> run record."""
    rows = []
    rows.append(
        {
            "parameter": "Solution total time [s]",
            **{name: rec["metrics"]["solve_time"]["total_s"] for name, rec in records.items()},
            **{
                f"paper_{name}": PAPER_TABLE3[name]["total_solve_time_s"]
                for name in records
                if name in PAPER_TABLE3
            },
        }
    )
    for ch in ("x", "y", "z"):
        for key, label in (
            ("overshoot_pct", "Overshoot [%]"),
            ("rise_time_s", "Rise time [s]"),
            ("accuracy_pct", "Accuracy [%]"),
            ("rmse", "RMSE [m]"),
        ):
            mkey = "rmse_m" if key == "rmse" else key
            rows.append(
                {
                    "parameter": f"{label} {ch}",
                    **{name: rec["metrics"]["channels"][ch][mkey] for name, rec in records.items()},
                    **{
                        f"paper_{name}": PAPER_TABLE3[name][ch][key]
                        for name in records
                        if name in PAPER_TABLE3
                    },
                }
            )
    return rows


def table3_text(records: dict[str, dict]) -> str:
    names = list(records)
    head = f"{'Parameter':<28}" + "".join(
        f"{n.upper() + ' (ours)':>14}{'paper':>10}" for n in names
    )
    lines = [head, "-" * len(head)]
    for row in table3_rows(records):
        cells = "".join(
            f"{_fmt(row.get(n), 4):>14}{_fmt(row.get('paper_' + n), 4):>10}" for n in names
        )
        lines.append(f"{row['parameter']:<28}{cells}")
    return "\n".join(lines)


# ----------------------------------------------------------------------------- HTML
COLORS = {"lmpc": "#d62728", "ampc": "#1f77b4", "nmpc": "#2ca02c"}  # the page's too
DEADLINE_S = 0.01  # the controller's sample time: the deadline of one step


def _deg_near(angles, reference):
    """Angles [rad] in degrees, each taken within 180 deg of ``reference`` (no wrap spikes
    at +-180 deg: a tool pointing down sits on the wrap)."""
    a = np.asarray(angles, float)
    return np.degrees(reference + (np.mod(a - reference + np.pi, 2 * np.pi) - np.pi))


def _mv_max(mpc: dict):
    """The joint speed limits of a config [rad/s]: its own, or the URDF's (None)."""
    if mpc.get("mv_max") is not None:
        return mpc["mv_max"]
    from mpclab.core.robot import default_model

    return default_model().limits.velocity.tolist()


def settings_rows(config: dict) -> list[tuple[str, str, str]]:
    """(setting, value, unit) of a run record's ``config`` in the page's units: degrees
    where the page uses them, per-joint values listed joint 1..6."""
    mpc = config.get("mpc", {})
    pid = config.get("pid", {})

    def vec(values, scale=1.0, nd=3):
        if values is None:
            return "the URDF's"
        return ", ".join(f"{v * scale:.{nd}g}" for v in values)

    per_interval = mpc.get("rate_bound_reading") == "per_interval"
    rows = [
        ("controller", str(config.get("controller")), ""),
        ("plant", str(config.get("plant")), ""),
        ("sample time", f"{mpc.get('sample_time_s', 0.01):g}", "s"),
        ("prediction horizon p", str(mpc.get("prediction_horizon")), "samples"),
        ("control horizon m", str(mpc.get("control_horizon")), "samples"),
        ("output weights x, y, z, roll, pitch, yaw", vec(mpc.get("output_weights")), ""),
        ("MV weights, joints 1-6", vec(mpc.get("mv_weights")), ""),
        ("MV-rate weights, joints 1-6", vec(mpc.get("mv_rate_weights")), ""),
        ("ECR (slack weight)", f"{mpc.get('ecr', 0):g}", ""),
        ("joint speed limits", vec(_mv_max(mpc), 180 / math.pi, 4), "deg/s"),
        (
            "MV-rate limits",
            vec(mpc.get("mv_rate_max"), 180 / math.pi, 4),
            "deg/s per control interval" if per_interval else "deg/s^2",
        ),
        ("soft position bounds, min", vec((mpc.get("output_min") or [])[:3]), "m"),
        ("soft position bounds, max", vec((mpc.get("output_max") or [])[:3]), "m"),
        ("orientation error", str(mpc.get("orientation_error")), ""),
        ("QP solver", str(mpc.get("qp_solver")), ""),
        ("NMPC method", str(mpc.get("nmpc_method")), ""),
        ("PID kp, joints 1-6", vec(pid.get("kp")), "N m s/rad"),
        ("PID ki, joints 1-6", vec(pid.get("ki")), "N m/rad"),
        ("PID kd, joints 1-6", vec(pid.get("kd")), "N m s^2/rad"),
    ]
    start = config.get("start_q")
    if start is not None:
        rows.insert(2, ("start joints q1-q6", vec(start, 180 / math.pi, 4), "deg"))
    return rows


def _pose_text(pose) -> str:
    p = list(pose)
    return (
        f"x {p[0]:.3f}, y {p[1]:.3f}, z {p[2]:.3f} m; roll {math.degrees(p[3]):.1f}, "
        f"pitch {math.degrees(p[4]):.1f}, yaw {math.degrees(p[5]):.1f} deg"
    )


def table3_html(records: dict[str, dict]) -> str:
    """Table 3 as an HTML table: ours beside the paper's, per controller (the page's)."""
    import html

    names = list(records)
    head = "".join(f"<th>{html.escape(n.upper())} (ours)</th><th>paper</th>" for n in names)
    body = []
    for row in table3_rows(records):
        cells = "".join(
            f"<td>{_fmt(row.get(n), 4)}</td><td>{_fmt(row.get('paper_' + n), 4)}</td>"
            for n in names
        )
        body.append(f"<tr><th>{html.escape(row['parameter'])}</th>{cells}</tr>")
    return f"<table class='table3'><tr><th>Parameter</th>{head}</tr>{''.join(body)}</table>"


def html_report(
    records: dict[str, dict],
    title: str = "MPC Lab report",
    who: str | None = None,
    when: str | None = None,
    plotly_js: bool | str = True,
) -> str:
    """A self-contained HTML report (Plotly.js inlined: opens offline) of one or more runs
    (name -> run record), in the page's units: who and when, the move (start joints in
    deg, every target in m and deg with its time), the settings as a table (the raw
    configuration folded), the metrics (RMSE in mm and deg), Table 3 beside the paper's as
    an HTML table, and interactive plots (pose, joint speeds, cost terms, controller time
    against the 10 ms deadline). The page, ``mpclab run --html`` and the teacher's zip all
    write it. ``plotly_js="directory"``: Plotly.js read from ``plotly.min.js`` beside the
    file instead (the teacher's zip holds one copy for every report)."""
    import datetime as dt
    import html

    import plotly.graph_objects as go
    from plotly.subplots import make_subplots

    esc = html.escape
    when = when or dt.datetime.now().astimezone().strftime("%Y-%m-%d %H:%M:%S %Z")
    first = next(iter(records.values()))
    tg = np.asarray(first["target"], float)
    figs: list[tuple[go.Figure, str]] = []

    pose = make_subplots(
        rows=2,
        cols=3,
        subplot_titles=["x [m]", "y [m]", "z [m]", "roll [deg]", "pitch [deg]", "yaw [deg]"],
    )
    for name, rec in records.items():
        t = rec["t"]
        y = np.asarray(rec["y"], float).reshape(-1, 6)
        for j in range(6):
            vals = y[:, j] if j < 3 else _deg_near(y[:, j], tg[j])
            pose.add_trace(
                go.Scatter(
                    x=t,
                    y=vals,
                    name=name.upper(),
                    legendgroup=name,
                    showlegend=j == 0,
                    line={"color": COLORS.get(name)},
                ),
                row=j // 3 + 1,
                col=j % 3 + 1,
            )
    for j in range(6):
        val = tg[j] if j < 3 else math.degrees(tg[j])
        pose.add_hline(y=val, line_dash="dash", line_color="grey", row=j // 3 + 1, col=j % 3 + 1)
    pose.update_xaxes(title_text="t [s]")
    pose.update_layout(title="tool0 pose against the target (dashed)", height=620)
    figs.append((pose, ""))

    speeds = make_subplots(
        rows=2, cols=3, subplot_titles=[f"joint {i} speed [deg/s]" for i in range(1, 7)]
    )
    for name, rec in records.items():
        u = np.degrees(np.asarray(rec["u"], float).reshape(-1, 6))
        for j in range(6):
            speeds.add_trace(
                go.Scatter(
                    x=rec["t"],
                    y=u[:, j],
                    name=name.upper(),
                    legendgroup=name,
                    showlegend=j == 0,
                    line={"color": COLORS.get(name)},
                ),
                row=j // 3 + 1,
                col=j % 3 + 1,
            )
    speeds.update_xaxes(title_text="t [s]")
    speeds.update_layout(title="MPC joint-speed commands", height=520)
    figs.append((speeds, ""))

    terms = [
        k for k in COST_TERMS if any(np.any(np.asarray(r["cost"][k]) > 0) for r in records.values())
    ]
    empty = [k for k in COST_TERMS if k not in terms]
    note = ""
    if "J_eps" in empty:
        note = (
            "J_eps (the slack of the soft output bounds) is zero throughout: no soft bound "
            "was ever active, so it is not plotted."
        )
    other = [k for k in empty if k != "J_eps"]
    if other:
        note += f" {', '.join(other)} zero throughout: not plotted."
    if terms:
        cost = make_subplots(rows=1, cols=len(terms), subplot_titles=terms)
        for name, rec in records.items():
            for k, term in enumerate(terms):
                values = np.asarray(rec["cost"][term], float)
                cost.add_trace(
                    go.Scatter(
                        x=rec["t"],
                        y=np.where(values > 0, values, np.nan),  # log axis: zeros are gaps
                        name=name.upper(),
                        legendgroup=name,
                        showlegend=k == 0,
                        line={"color": COLORS.get(name)},
                    ),
                    row=1,
                    col=k + 1,
                )
        cost.update_yaxes(type="log", exponentformat="power")
        cost.update_xaxes(title_text="t [s]")
        cost.update_layout(title="Cost terms of the applied plan (eqs. 10-15) [-]", height=360)
        figs.append((cost, note.strip()))

    hist = go.Figure()
    for name, rec in records.items():
        hist.add_trace(
            go.Histogram(
                x=np.asarray(rec["solve_time_s"], float) * 1e3,
                name=name.upper(),
                opacity=0.6,
                marker_color=COLORS.get(name),
            )
        )
    hist.add_vline(x=DEADLINE_S * 1e3, line_dash="dash", line_color="red")
    hist.update_layout(
        barmode="overlay",
        title="Controller time per step [ms] (dashed: the 10 ms deadline)",
        xaxis_title="ms",
        yaxis_title="steps",
        height=360,
    )
    figs.append((hist, ""))

    def metrics_table(rec):
        if not rec.get("metrics"):
            return "<p class='note'>No samples yet: nothing to measure (the run has not run).</p>"
        rows = []
        for ch, m in rec["metrics"]["channels"].items():
            if ch in ("x", "y", "z"):
                rmse = m.get("rmse_m")
                rmse_text = "n/a" if rmse is None else f"{rmse * 1000:.2f} mm"
                fe = f"{_fmt(m.get('final_error_mm'), 3)} mm"
            else:
                rmse = m.get("rmse_rad")
                rmse_text = "n/a" if rmse is None else f"{math.degrees(rmse):.3f} deg"
                fe = f"{_fmt(m.get('final_error_deg'), 3)} deg"
            rows.append(
                f"<tr><th>{ch}</th><td>{_fmt(m['rise_time_s'])}</td>"
                f"<td>{_fmt(m['overshoot_pct'])}</td><td>{_fmt(m['accuracy_pct'])}</td>"
                f"<td>{rmse_text}</td><td>{_fmt(m['settling_time_s'])}</td><td>{fe}</td></tr>"
            )
        st = rec["metrics"]["solve_time"]
        return (
            "<table><tr><th>channel</th><th>rise time [s]</th><th>overshoot [%]</th>"
            "<th>accuracy [%]</th><th>RMSE</th><th>settling 2% [s]</th><th>final error</th></tr>"
            + "".join(rows)
            + "</table><p class='note'>A channel whose step is below 1 cm or 1 deg has no rise "
            "time, overshoot or accuracy (n/a).</p>"
            + f"<p>Controller time per step: median {_fmt((st['median_s'] or 0) * 1e6, 1)} us, "
            f"p99 {_fmt((st['p99_s'] or 0) * 1e6, 1)} us, max {_fmt((st['max_s'] or 0) * 1e6, 1)}"
            f" us, total {_fmt(st['total_s'], 3)} s; deadline misses {st['deadline_misses']}; "
            f"fallbacks {rec['metrics'].get('fallbacks', 0)}.</p>"
        )

    def move_section(rec):
        cfg = rec["config"]
        start = cfg.get("start_q")
        items = []
        if start is not None:
            joints = ", ".join(f"{math.degrees(v):.1f}" for v in start)
            items.append(f"<li>start joints q1-q6: {joints} deg</li>")
        for change in rec.get("target_history") or []:
            items.append(
                f"<li>t = {change['t']:.2f} s: target {esc(_pose_text(change['target']))}</li>"
            )
        duration = rec.get("summary", {}).get("duration_s")
        if duration is not None:
            items.append(f"<li>{duration:.2f} s simulated</li>")
        return "<ul>" + "".join(items) + "</ul>"

    sections = []
    for name, rec in records.items():
        settings = "".join(
            f"<tr><th>{esc(k)}</th><td>{esc(v)}</td><td>{esc(u)}</td></tr>"
            for k, v, u in settings_rows({**rec["config"], "controller": rec["controller"]})
        )
        raw = esc(json.dumps(rec["config"], indent=1))
        sections.append(
            f"<h2>{esc(name.upper())} ({esc(rec['plant'])} plant)</h2>"
            + "<h3>The move</h3>"
            + move_section(rec)
            + "<h3>Metrics of the last move</h3>"
            + metrics_table(rec)
            + "<h3>Settings</h3><table class='settings'>"
            + settings
            + "</table>"
            + f"<details><summary>Raw configuration (JSON, SI units)</summary><pre>{raw}</pre>"
            "</details>"
        )
    measured = {n: r for n, r in records.items() if r.get("metrics")}
    t3 = "<h2>Table 3: ours beside the paper's</h2>" + (
        table3_html(measured) if measured else "<p class='note'>No samples yet.</p>"
    )
    parts = []
    for i, (fig, caption) in enumerate(figs):
        parts.append(fig.to_html(full_html=False, include_plotlyjs=plotly_js if i == 0 else False))
        if caption:
            parts.append(f"<p class='note'>{esc(caption)}</p>")
    style = (
        "body{font-family:system-ui,sans-serif;margin:2em;max-width:1300px}"
        "table{border-collapse:collapse;margin:0.5em 0}td,th{border:1px solid #ccc;"
        "padding:4px 8px;text-align:right}th{background:#f3f3f3;text-align:left}"
        "pre{background:#f7f7f7;padding:0.5em;overflow:auto}.note{color:#555}"
        "table.settings td:nth-child(2){text-align:left}"
    )
    controllers = ", ".join(n.upper() for n in records)
    return (
        "<!DOCTYPE html><html><head><meta charset='utf-8'>"
        f"<title>{esc(title)}</title><style>{style}</style></head><body>"
        f"<h1>{esc(title)}</h1>"
        f"<p class='who'><b>{esc(who or 'MPC Lab')}</b> · {esc(when)} · {esc(controllers)}</p>"
        "<p>Units: positions m (errors mm), angles deg, joint speeds deg/s; the JSON data "
        "keep SI (m, rad, rad/s).</p>" + t3 + "".join(sections) + "".join(parts) + "</body></html>"
    )


class RunRecordError(ValueError):
    """A run record file that cannot be loaded: ``field`` names what is wrong in it,
    ``message`` says what; ``str()`` reads ``"field: message"``."""

    def __init__(self, field: str, message: str):
        self.field, self.message = field, message
        super().__init__(field, message)  # args as given: it pickles (worker processes)

    def __str__(self) -> str:
        return f"{self.field}: {self.message}"


#: Samples a replayed record may hold (50 min at 100 Hz); longer files are refused.
MAX_REPLAY_SAMPLES = 300_000


def load_run_record(text: str | bytes) -> dict:
    """Parse and check a JSON run record (for replay): every per-sample array present, of
    one length N, finite where it must be. Raises :class:`RunRecordError` naming the field."""
    try:
        rec = json.loads(text)
    except (ValueError, UnicodeDecodeError) as exc:
        raise RunRecordError("file", f"not JSON: {exc}") from None
    return check_run_record(rec)


def check_run_record(rec, max_samples: int | None = None) -> dict:
    """A parsed run record, checked (see :func:`load_run_record`); returned as given."""
    if not isinstance(rec, dict):
        raise RunRecordError("file", "a run record is a JSON object")
    if rec.get("schema") != SCHEMA:
        raise RunRecordError("schema", f"expected {SCHEMA!r}, got {rec.get('schema')!r}")
    t = rec.get("t")
    if not isinstance(t, list) or not t:
        raise RunRecordError("t", "expected a non-empty list of times [s]")
    n = len(t)
    if max_samples is not None and n > max_samples:
        raise RunRecordError("t", f"{n} samples; at most {max_samples} can be replayed")
    for key, width in (("q", 6), ("qd", 6), ("u", 6), ("y", 6)):
        value = rec.get(key)
        try:
            arr = np.asarray(value, dtype=float)
        except (TypeError, ValueError):
            raise RunRecordError(key, f"expected [N][{width}] numbers") from None
        if arr.shape != (n, width):
            raise RunRecordError(key, f"expected shape [{n}][{width}], got {list(arr.shape)}")
        if not np.isfinite(arr).all():
            raise RunRecordError(key, "non-finite values")
    target = rec.get("target")
    try:
        target_arr = np.asarray(target, dtype=float)
    except (TypeError, ValueError):
        raise RunRecordError("target", "expected 6 numbers") from None
    if target_arr.shape != (6,) or not np.isfinite(target_arr).all():
        raise RunRecordError("target", "expected 6 finite numbers (m, rad)")
    times = np.asarray(t, dtype=float)
    if not np.isfinite(times).all() or np.any(np.diff(times) <= 0):
        raise RunRecordError("t", "times must be finite and increasing")
    for key in ("solve_time_s", "status"):
        if key in rec and (not isinstance(rec[key], list) or len(rec[key]) != n):
            raise RunRecordError(key, f"expected {n} values")
    return rec


def load_replay(text: str | bytes, max_samples: int = MAX_REPLAY_SAMPLES) -> dict:
    """The lanes to replay from a JSON file: one run record (``mpclab run --out``) or a
    comparison (``{controller: record}``, as ``mpclab compare`` and the page export). Per
    lane ``t`` (N,) s, ``q`` (N, 6) rad, ``y`` (N, 6) m and rad, ``target`` (6,), as numpy
    arrays (8 bytes a number: a 280k-sample record keeps ~30 MB, not the ~280 MB of its
    parsed lists). Raises :class:`RunRecordError` naming the field (``lmpc.q`` in a
    comparison)."""
    try:
        doc = json.loads(text)
    except (ValueError, UnicodeDecodeError) as exc:
        raise RunRecordError("file", f"not JSON: {exc}") from None
    if (
        isinstance(doc, dict)
        and "schema" not in doc
        and doc
        and all(isinstance(v, dict) and "schema" in v for v in doc.values())
    ):
        records = doc  # a comparison: one record per controller
    else:
        name = doc.get("controller") if isinstance(doc, dict) else None
        records = {name if isinstance(name, str) else "run": doc}

    def samples(r) -> int:  # before the checks: any JSON may come here
        t = r.get("t") if isinstance(r, dict) else None
        return len(t) if isinstance(t, list) else 0

    if sum(samples(r) for r in records.values()) > max_samples:
        raise RunRecordError("t", f"more than {max_samples} samples in all")
    lanes = {}
    for name, rec in records.items():
        try:
            check_run_record(rec, max_samples)
        except RunRecordError as exc:
            if len(records) == 1:
                raise
            raise RunRecordError(f"{name}.{exc.field}", exc.message) from None
        lanes[str(name)] = {
            "t": np.asarray(rec["t"], float),
            "q": np.asarray(rec["q"], float),
            "y": np.asarray(rec["y"], float),
            "target": np.asarray(rec["target"], float),
        }
        rec.clear()  # let the parsed lists go as soon as their arrays exist
    return lanes
