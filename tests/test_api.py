"""The HTTP and WebSocket API against the real server on loopback, every per-session route
both ways: unscoped (``/api/...``, the shared default session scripts use) and scoped
(``/api/sessions/{id}/...``, a session of its own). The ``lab`` fixture gives each."""

from __future__ import annotations

import asyncio
import itertools
import json
import math
import re
import time

import psutil
import pytest
from helpers import STANDARD_TARGET_DEG, close, details, read_stream


def test_state_reports_the_live_simulation(lab):
    s = lab.wait_for(lambda s: s["t"] > 0.5 and s["metrics"], timeout=15)
    assert s["controller"] == "ampc" and s["plant"] == "dynamic" and s["mode"] == "ampc"
    assert len(s["q"]) == 6 and len(s["qd"]) == 6 and len(s["y"]) == 6 and len(s["u"]) == 6
    # SI in the state: target in m and rad (the standard target: roll 180 deg, yaw 150 deg)
    assert close(s["target"], [0.40, 0.20, 0.40, math.pi, 0.0, math.radians(150)], 1e-9)
    assert close(s["target_deg"], STANDARD_TARGET_DEG, 1e-9)
    assert close(s["y_deg"][3:], [math.degrees(v) for v in s["y"][3:]], 1e-9)
    assert set(s["metrics"]["channels"]) == {"x", "y", "z", "roll", "pitch", "yaw"}
    assert s["metrics"]["solve_time"]["median_s"] > 0
    loop = s["loop"]
    for key in ("steps", "late_steps", "late_fraction", "max_lag_s", "resyncs", "deadline_misses"):
        assert key in loop, key
    assert loop["steps"] >= 50 and 0 <= loop["late_fraction"] <= 1
    assert set(s["last_step"]) >= {"status", "ok", "fallback", "iterations", "solve_time_s"}
    assert set(s["last_step"]["cost"]) == {"J_y", "J_u", "J_du", "J_eps"}
    assert list(s["lanes"]) == ["ampc"] and s["lanes"]["ampc"]["q"] == s["q"]
    assert s["role"] == "leader" and s["id"] and s["epoch"] >= 0
    assert s["units"]["target"] == "m, rad"


def test_time_runs_at_real_time(lab):
    s0 = lab.state()
    time.sleep(2.0)
    s1 = lab.state()
    # real time: 2 s of wall clock is about 2 s simulated (a loaded machine may lag a bit)
    assert 1.2 <= s1["t"] - s0["t"] <= 2.3, (s0["t"], s1["t"])


def test_target_is_set_in_m_and_deg_and_the_arm_follows(lab):
    body = {"x": 0.42, "y": 0.05, "z": 0.45, "roll": 180.0, "pitch": 0.0, "yaw": 120.0}
    r = lab.post("/target", body)
    assert r.status_code == 200, r.text
    goal = [0.42, 0.05, 0.45, math.pi, 0.0, math.radians(120)]
    assert close(r.json()["target"], goal, 1e-9)
    s = lab.wait_for(lambda s: close(s["y"][:3], goal[:3], 0.002), timeout=15)
    assert close(s["y"][:3], goal[:3], 0.002), s["y"]
    assert s["move_start_s"] > 0  # a new move started at the set-point change
    # the long field names mean the same
    r = lab.post(
        "/target",
        {"x_m": 0.40, "y_m": 0.0, "z_m": 0.40, "roll_deg": 180, "pitch_deg": 0, "yaw_deg": 90},
    )
    assert r.status_code == 200 and close(r.json()["target"][:3], [0.40, 0.0, 0.40], 1e-12)


BAD_TARGETS = [
    ('{"x": NaN, "y": 0, "z": 0.4, "roll": 180, "pitch": 0, "yaw": 0}', "x"),
    ('{"x": 0.4, "y": Infinity, "z": 0.4, "roll": 180, "pitch": 0, "yaw": 0}', "y"),
    ('{"x": 0.4, "y": 0, "z": 1e999, "roll": 180, "pitch": 0, "yaw": 0}', "z"),
    ('{"x": 0.4, "y": 0, "z": 0.4, "roll": 180, "pitch": 0}', "yaw"),
    ('{"x": "0.4", "y": 0, "z": 0.4, "roll": 180, "pitch": 0, "yaw": 0}', "x"),
    ('{"x": 0.4, "y": 0, "z": 0.4, "roll": 181, "pitch": 0, "yaw": 0}', "roll"),
    ('{"x": 0.7, "y": 0, "z": 0.4, "roll": 180, "pitch": 0, "yaw": 0}', "x"),
    ('{"x": 0.4, "y": 0, "z": -0.2, "roll": 180, "pitch": 0, "yaw": 0}', "z"),
    ('{"x": 0.4, "y": 0, "z": 0.4, "roll": 180, "pitch": 0, "yaw": 0, "w": 1}', "w"),
]


def test_bad_targets_are_422_with_the_field_and_change_nothing(lab):
    before = lab.state()["target"]
    for raw, field in BAD_TARGETS:
        d = details(lab.post("/target", raw=raw))
        assert field in d, (raw, d)
        if field in ("x", "y", "z", "roll"):
            assert d[field]["allowed"], d[field]  # the allowed range is stated
    assert lab.state()["target"] == before


def test_target_outside_the_soft_bounds_names_the_range(lab):
    d = details(
        lab.post("/target", {"x": 0.7, "y": 0, "z": 0.4, "roll": 180, "pitch": 0, "yaw": 0})
    )
    assert "[-0.56, 0.58]" in d["x"]["allowed"]
    d = details(
        lab.post("/target", {"x": 0.4, "y": 0, "z": 0.4, "roll": 190, "pitch": 0, "yaw": 0})
    )
    assert "[-180, 180]" in d["roll"]["allowed"]


def test_controller_switch_without_restart(lab):
    t0 = lab.state()["t"]
    for name in ("lmpc", "nmpc", "ampc"):
        r = lab.post("/controller", {"name": name})
        assert r.status_code == 200, r.text
        assert r.json()["controller"] == name
        s = lab.state()
        assert s["controller"] == name and s["mode"] == name and list(s["lanes"]) == [name]
    assert lab.state()["t"] >= t0  # the run went on, no restart
    d = details(lab.post("/controller", {"name": "pid"}))
    assert "lmpc" in d["name"]["allowed"] and "nmpc" in d["name"]["allowed"]
    assert lab.state()["controller"] == "ampc"


def test_config_get_and_put(lab):
    c = lab.config()
    assert c["mpc"]["output_weights"] == [90, 90, 90, 50, 50, 50]
    assert c["mpc"]["prediction_horizon"] == 5 and c["mpc"]["control_horizon"] == 3
    assert c["mpc"]["mv_max_deg_s"] == pytest.approx([250, 250, 250, 320, 320, 420], abs=0.01)
    assert c["mpc"]["mv_rate_max_deg"] == pytest.approx([10] * 6)
    assert "per control interval" in c["units"]["mv_rate_max_deg"]
    version = lab.state()["config_version"]
    r = lab.put(
        "/config",
        {
            "mpc": {
                "output_weights": [80, 90, 90, 50, 50, 40],
                "prediction_horizon": 8,
                "control_horizon": 4,
            },
            "pid": {"kd": [0.003, 0, 0, 0, 0, 0]},
        },
    )
    assert r.status_code == 200, r.text
    c = lab.config()
    assert c["mpc"]["output_weights"] == [80, 90, 90, 50, 50, 40]
    assert (c["mpc"]["prediction_horizon"], c["mpc"]["control_horizon"]) == (8, 4)
    assert c["pid"]["kd"][0] == 0.003
    assert lab.state()["config_version"] == version + 1
    r = lab.put("/config", {"mpc": {"orientation_error": "rpy"}})
    assert r.status_code == 200 and r.json()["mpc"]["orientation_error"] == "rpy"
    r = lab.put("/config", {"mpc": {"rate_bound_reading": "per_s2", "mv_rate_max_deg": [1000] * 6}})
    assert r.status_code == 200 and "deg/s^2" in r.json()["units"]["mv_rate_max_deg"]
    assert lab.state()["t"] > 0  # still running


BAD_CONFIGS = [
    ({"mpc": {"prediction_horizon": 0}}, "mpc.prediction_horizon"),
    ({"mpc": {"prediction_horizon": 2.5}}, "mpc.prediction_horizon"),
    ({"mpc": {"prediction_horizon": 2, "control_horizon": 3}}, "mpc.control_horizon"),
    ({"mpc": {"output_weights": [1, 2, 3]}}, "mpc.output_weights"),
    ({"mpc": {"output_weights": [1, 2, 3, 4, 5, -6]}}, "mpc.output_weights[5]"),
    ({"mpc": {"mv_max_deg_s": [300, 250, 250, 320, 320, 420]}}, "mpc.mv_max_deg_s[0]"),
    ({"mpc": {"ecr": "big"}}, "mpc.ecr"),
    ({"mpc": {"sample_time_s": 0.02}}, "mpc.sample_time_s"),
    ({"mpc": {"position_min_m": [0.6, -0.58, -0.112]}}, "mpc.position_min_m[0]"),
    ({"mpc": {"qp_solver": "cplex"}}, "mpc.qp_solver"),
    ({"plant": "rigid"}, "plant"),
    ({"pid": {"kp": [1, 1, 1, 1, 1, -1]}}, "pid.kp[5]"),
    ({"mpc": {"horizon": 5}}, "mpc.horizon"),
]


def test_bad_config_is_422_and_nothing_is_half_applied(lab):
    before = lab.config()
    version = lab.state()["config_version"]
    for body, field in BAD_CONFIGS:
        # a valid change travels with the invalid one: it must not be applied either
        d = details(lab.put("/config", {**body, "controller": "nmpc"}))
        assert field in d, (body, d)
        assert d[field]["allowed"] or field == "mpc.horizon", (field, d[field])
    assert lab.config() == before
    assert lab.state()["config_version"] == version


def test_nan_in_config_is_a_json_safe_422(lab):
    r = lab.put("/config", raw='{"mpc": {"ecr": NaN, "mv_weights": [1, 1, 1, 1, 1, Infinity]}}')
    d = details(r)  # parses as strict JSON: no bare NaN in the answer
    assert "mpc.ecr" in d and "mpc.mv_weights[5]" in d
    assert "[0, 1e+06]" in d["mpc.ecr"]["allowed"]
    assert d["mpc.ecr"]["input"] in ("nan", "NaN", None)


def test_pause_resume_reset_and_speed(lab):
    lab.post("/pause").raise_for_status()
    t0 = lab.state()["t"]
    time.sleep(0.5)
    assert lab.state()["t"] == t0 and lab.state()["paused"]
    lab.post("/resume").raise_for_status()
    assert lab.wait_for(lambda s: s["t"] > t0 + 0.2, timeout=5)["t"] > t0 + 0.2
    r = lab.post("/speed", {"mode": "fast"})
    assert r.status_code == 200 and r.json()["speed"] == "fast"
    s0 = lab.state()
    time.sleep(1.0)
    s1 = lab.state()
    assert s1["t"] - s0["t"] > 2.0  # faster than real time
    assert details(lab.post("/speed", {"mode": "warp"}))["mode"]["allowed"]
    lab.post("/speed", {"mode": "realtime"}).raise_for_status()
    epoch = lab.state()["epoch"]
    r = lab.post("/reset")
    assert r.status_code == 200 and r.json()["t"] < 0.5 and r.json()["epoch"] == epoch + 1
    r = lab.post("/reset", {"start_deg": [0, 10, 20, 0, 30, 0]})
    assert r.status_code == 200, r.text
    s = lab.state()
    assert close(s["q"], [math.radians(v) for v in (0, 10, 20, 0, 30, 0)], 0.05)


def test_presets(lab):
    lab.put("/config", {"mpc": {"ecr": 10.0}}).raise_for_status()
    r = lab.post("/preset", {"name": "paper"})
    assert r.status_code == 200 and r.json()["mpc"]["ecr"] == 500
    lab.post("/target", {"x": 0.3, "y": 0, "z": 0.4, "roll": 180, "pitch": 0, "yaw": 0})
    r = lab.post("/preset", {"name": "standard"})
    assert r.status_code == 200
    s = lab.state()
    assert s["t"] < 0.5 and close(s["target_deg"], STANDARD_TARGET_DEG, 1e-9)
    assert details(lab.post("/preset", {"name": "fancy"}))["name"]


def test_label_is_set_and_checked(lab):
    r = lab.put("/label", {"label": "  Team 3 (left)  "})
    assert r.status_code == 200 and r.json() == {"label": "Team 3 (left)"}
    assert lab.state()["label"] == "Team 3 (left)"
    assert details(lab.put("/label", {"label": "<b>x</b>"}))["label"]
    assert lab.state()["label"] == "Team 3 (left)"
    lab.put("/label", {"label": "shared arm" if not lab.scoped else ""}).raise_for_status()


def test_report_in_three_formats(lab):
    lab.wait_for(lambda s: s["t"] > 0.5)
    r = lab.get("/report", params={"format": "html"})
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    assert "attachment" in r.headers["content-disposition"]
    assert "<html" in r.text and "plotly" in r.text.lower() and "AMPC" in r.text
    r = lab.get("/report", params={"format": "json"})
    rec = json.loads(r.text)
    assert rec["schema"] == "mpclab.run/1" and rec["controller"] == "ampc"
    assert len(rec["t"]) == len(rec["y"]) > 10
    r = lab.get("/report", params={"format": "csv"})
    lines = r.text.splitlines()
    assert lines[0].startswith("t_s,q1_rad") and len(lines) > 10
    d = details(lab.get("/report", params={"format": "pdf"}))
    assert "html" in d["format"]["allowed"]


def test_websocket_streams_increments(lab):
    msgs = read_stream(lab.ws_url(), 1.5)
    kinds = {m["type"] for m in msgs}
    assert {"reset", "samples", "state", "config"} <= kinds, kinds
    samples = [m for m in msgs if m["type"] == "samples"]
    assert len(samples) >= 10  # 20 Hz increments
    ts = [t for m in samples for t in m["t"]]
    assert all(b > a for a, b in itertools.pairwise(ts))  # increments, no repeats
    last = samples[-1]
    assert len(last["y"][0]) == 6 and len(last["u"][0]) == 6 and len(last["cost"][0]) == 4
    assert last.get("lanes", {"ampc": None}).keys() == {"ampc"}
    assert last["epoch"] == msgs[0]["epoch"]
    assert last["seq"] > 0
    decimated = [m for m in read_stream(lab.ws_url(decimate=10), 1.0) if m["type"] == "samples"]
    ts = [t for m in decimated for t in m["t"]]
    steps = [round((b - a) / 0.01) for a, b in itertools.pairwise(ts)]
    assert steps and all(s == 10 for s in steps), steps


def test_change_in_one_client_shows_in_another(lab):
    import websockets

    async def watch_config() -> dict:
        async with websockets.connect(lab.ws_url(), proxy=None) as ws:
            seen = 0
            while True:
                m = json.loads(await asyncio.wait_for(ws.recv(), 5))
                if m["type"] == "config":
                    seen += 1
                    if seen == 1:  # the initial one; now another client changes it
                        await asyncio.to_thread(lab.put, "/config", {"mpc": {"ecr": 123.0}})
                    else:
                        return m

    m = asyncio.run(asyncio.wait_for(watch_config(), 15))
    assert m["mpc"]["ecr"] == 123.0


@pytest.mark.timeout(400)
def test_compare_runs_the_three_in_the_background(lab):
    lab.wait_for(lambda s: s["t"] > 0.3)
    r = lab.post("/compare", {"duration_s": 1.0})
    assert r.status_code == 202, r.text
    assert details(lab.post("/compare", {"duration_s": 1000}))["duration_s"]
    t0 = time.monotonic()
    progress = []
    while time.monotonic() - t0 < 350:  # a fresh machine compiles each controller first
        c = lab.get("/compare").json()
        progress.append(c["progress"])
        if c["status"] != "running":
            break
        time.sleep(0.3)
    assert c["status"] == "done", c
    assert progress == sorted(progress)
    assert set(c["responses"]) == {"lmpc", "ampc", "nmpc"}
    rows = {row["parameter"]: row for row in c["table3"]}
    assert rows and all("paper_ampc" in row for row in rows.values())
    assert lab.state()["compare"]["status"] == "done"
    html = lab.get("/report", params={"format": "html", "source": "compare"})
    assert html.status_code == 200 and "Table 3" in html.text
    csv = lab.get("/report", params={"format": "csv", "source": "compare"})
    assert csv.text.splitlines()[0].startswith("controller,t_s")


def test_a_report_of_a_comparison_before_one_ran_names_the_source(api_server):
    scope = api_server.new_session()
    try:
        d = details(scope.get("/report", params={"source": "compare"}))
        assert "source" in d and d["source"]["allowed"]
    finally:
        scope.close()


def test_page_and_plotly_are_served_locally(server):
    page = server.get("/").text
    assert "https://" not in page and "http://" not in page  # no CDN
    js = server.get("/vendor/plotly.min.js")
    assert js.status_code == 200 and len(js.content) > 1_000_000
    info = server.get("/api/info").json()
    assert info["sample_time_s"] == 0.01 and info["modes"] == ["race", "lmpc", "ampc", "nmpc"]
    assert info["controllers"] == ["lmpc", "ampc", "nmpc"] and info["seats_allowed"] >= 1
    paths = server.get("/openapi.json").json()["paths"]
    for route in ("state", "target", "controller", "config", "report", "runs"):
        assert f"/api/{route}" in paths and f"/api/sessions/{{key}}/{route}" in paths, route
    for route in ("/api/sessions", "/api/server", "/api/teacher/reports.zip"):
        assert route in paths, route
    docs = server.get("/docs")
    assert docs.status_code == 200 and "MPC Lab" in docs.text
    # /docs works offline: every script and style it loads is served here
    assets = re.findall(r'(?:src|href)="([^"]+\.(?:js|css))"', docs.text)
    assert assets, docs.text[:500]
    for url in assets:
        assert url.startswith("/"), url
        assert server.get(url).status_code == 200, url


def _listening(pid: int, port: int) -> set[str]:
    """The local addresses process pid listens on at TCP port (psutil)."""
    return {
        c.laddr.ip
        for c in psutil.Process(pid).net_connections(kind="tcp")
        if c.status == psutil.CONN_LISTEN and c.laddr.port == port
    }


def test_the_api_listens_on_loopback_only(server):
    addrs = _listening(server.process.pid, server.port)
    assert addrs and addrs <= {"127.0.0.1", "::1"}, addrs


def test_the_server_and_its_3d_view_listen_on_loopback_only(live_server):
    """The full server (uvicorn + Viser): both ports on loopback."""
    info = live_server.get("/api/info").json()
    assert info["viser_port"] == live_server.viser_port
    for port in (live_server.port, info["viser_port"]):
        addrs = _listening(live_server.process.pid, port)
        assert addrs and addrs <= {"127.0.0.1", "::1"}, (port, addrs)
