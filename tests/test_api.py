"""The HTTP and WebSocket API against the real server (uvicorn + Viser + live loop) on
loopback."""

from __future__ import annotations

import asyncio
import itertools
import json
import math
import time

import psutil
import pytest
from helpers import close, details

STANDARD_TARGET_DEG = [0.40, 0.20, 0.40, 180.0, 0.0, 150.0]


def test_state_reports_the_live_simulation(server):
    s = server.wait_for(lambda s: s["t"] > 0.5 and s["metrics"], timeout=15)
    assert s["controller"] == "ampc" and s["plant"] == "dynamic"
    assert len(s["q"]) == 6 and len(s["y"]) == 6 and len(s["target"]) == 6
    # SI in the state: target in m and rad (the standard target: roll 180 deg, yaw 150 deg)
    assert close(s["target"], [0.40, 0.20, 0.40, math.pi, 0.0, math.radians(150)], 1e-9)
    assert close(s["target_deg"], STANDARD_TARGET_DEG, 1e-9)
    assert set(s["metrics"]["channels"]) == {"x", "y", "z", "roll", "pitch", "yaw"}
    assert s["metrics"]["solve_time"]["median_s"] > 0
    assert {"steps", "late_steps", "max_lag_s"} <= set(s["loop"])
    assert s["loop"]["steps"] >= 50


def test_time_runs_at_real_time(server):
    s0 = server.state()
    time.sleep(2.0)
    s1 = server.state()
    # real time: 2 s of wall clock is about 2 s simulated (a loaded machine may lag a bit)
    assert 1.2 <= s1["t"] - s0["t"] <= 2.3, (s0["t"], s1["t"])


def test_target_is_set_in_m_and_deg_and_the_arm_follows(server):
    body = {"x": 0.42, "y": 0.05, "z": 0.45, "roll": 180.0, "pitch": 0.0, "yaw": 120.0}
    r = server.post("/api/target", body)
    assert r.status_code == 200, r.text
    goal = [0.42, 0.05, 0.45, math.pi, 0.0, math.radians(120)]
    assert close(r.json()["target"], goal, 1e-9)
    s = server.wait_for(lambda s: close(s["y"][:3], goal[:3], 0.002), timeout=15)
    assert close(s["y"][:3], goal[:3], 0.002), s["y"]
    assert s["move_start_s"] > 0  # a new move started at the set-point change
    # the long field names mean the same
    r = server.post(
        "/api/target",
        {"x_m": 0.40, "y_m": 0.0, "z_m": 0.40, "roll_deg": 180, "pitch_deg": 0, "yaw_deg": 90},
    )
    assert r.status_code == 200 and close(r.json()["target"][:3], [0.40, 0.0, 0.40], 1e-12)


@pytest.mark.parametrize(
    "raw, field",
    [
        ('{"x": NaN, "y": 0, "z": 0.4, "roll": 180, "pitch": 0, "yaw": 0}', "x"),
        ('{"x": 0.4, "y": Infinity, "z": 0.4, "roll": 180, "pitch": 0, "yaw": 0}', "y"),
        ('{"x": 0.4, "y": 0, "z": 1e999, "roll": 180, "pitch": 0, "yaw": 0}', "z"),
        ('{"x": 0.4, "y": 0, "z": 0.4, "roll": 180, "pitch": 0}', "yaw"),
        ('{"x": "0.4", "y": 0, "z": 0.4, "roll": 180, "pitch": 0, "yaw": 0}', "x"),
        ('{"x": 0.4, "y": 0, "z": 0.4, "roll": 181, "pitch": 0, "yaw": 0}', "roll"),
        ('{"x": 0.7, "y": 0, "z": 0.4, "roll": 180, "pitch": 0, "yaw": 0}', "x"),
        ('{"x": 0.4, "y": 0, "z": -0.2, "roll": 180, "pitch": 0, "yaw": 0}', "z"),
        ('{"x": 0.4, "y": 0, "z": 0.4, "roll": 180, "pitch": 0, "yaw": 0, "w": 1}', "w"),
    ],
)
def test_bad_targets_are_422_with_the_field_and_change_nothing(server, raw, field):
    before = server.state()["target"]
    r = server.post("/api/target", raw=raw)
    d = details(r)
    assert field in d, d
    if field in ("x", "y", "z", "roll"):
        assert d[field]["allowed"], d[field]  # the allowed range is stated
    assert server.state()["target"] == before


def test_target_outside_the_soft_bounds_names_the_range(server):
    d = details(
        server.post("/api/target", {"x": 0.7, "y": 0, "z": 0.4, "roll": 180, "pitch": 0, "yaw": 0})
    )
    assert "[-0.56, 0.58]" in d["x"]["allowed"]


def test_controller_switch_without_restart(server):
    t0 = server.state()["t"]
    for name in ("lmpc", "nmpc", "ampc"):
        r = server.post("/api/controller", {"name": name})
        assert r.status_code == 200, r.text
        assert r.json()["controller"] == name
        assert server.state()["controller"] == name
    assert server.state()["t"] >= t0  # the run went on, no restart
    d = details(server.post("/api/controller", {"name": "pid"}))
    assert "lmpc" in d["name"]["allowed"] and "nmpc" in d["name"]["allowed"]
    assert server.state()["controller"] == "ampc"


def test_config_get_and_put(server):
    c = server.config()
    assert c["mpc"]["output_weights"] == [90, 90, 90, 50, 50, 50]
    assert c["mpc"]["prediction_horizon"] == 5 and c["mpc"]["control_horizon"] == 3
    assert c["mpc"]["mv_max_deg_s"] == pytest.approx([250, 250, 250, 320, 320, 420], abs=0.01)
    assert c["mpc"]["mv_rate_max_deg"] == pytest.approx([10] * 6)
    assert "per control interval" in c["units"]["mv_rate_max_deg"]
    r = server.put(
        "/api/config",
        {
            "mpc": {
                "output_weights": [80, 90, 90, 50, 50, 40],
                "prediction_horizon": 8,
                "control_horizon": 4,
            },
            "pid": {"kd": [0.1, 0, 0, 0, 0, 0]},
        },
    )
    assert r.status_code == 200, r.text
    c = server.config()
    assert c["mpc"]["output_weights"] == [80, 90, 90, 50, 50, 40]
    assert (c["mpc"]["prediction_horizon"], c["mpc"]["control_horizon"]) == (8, 4)
    assert c["pid"]["kd"][0] == 0.1
    r = server.put("/api/config", {"mpc": {"orientation_error": "rpy"}})
    assert r.status_code == 200 and r.json()["mpc"]["orientation_error"] == "rpy"
    r = server.put(
        "/api/config", {"mpc": {"rate_bound_reading": "per_s2", "mv_rate_max_deg": [1000] * 6}}
    )
    assert r.status_code == 200 and "deg/s^2" in r.json()["units"]["mv_rate_max_deg"]
    assert server.state()["t"] > 0  # still running


@pytest.mark.parametrize(
    "body, field",
    [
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
    ],
)
def test_bad_config_is_422_and_nothing_is_half_applied(server, body, field):
    before = server.config()
    # a valid change travels with the invalid one: it must not be applied either
    body = {**body, "controller": "nmpc"}
    d = details(server.put("/api/config", body))
    assert field in d, d
    assert server.config() == before


def test_nan_in_config_is_a_json_safe_422(server):
    r = server.put(
        "/api/config", raw='{"mpc": {"ecr": NaN, "mv_weights": [1, 1, 1, 1, 1, Infinity]}}'
    )
    d = details(r)  # parses as strict JSON: no bare NaN in the answer
    assert "mpc.ecr" in d and "mpc.mv_weights[5]" in d
    assert "[0, 1e+06]" in d["mpc.ecr"]["allowed"]


def test_pause_resume_reset_and_speed(server):
    server.post("/api/pause").raise_for_status()
    t0 = server.state()["t"]
    time.sleep(0.5)
    assert server.state()["t"] == t0 and server.state()["paused"]
    server.post("/api/resume").raise_for_status()
    assert server.wait_for(lambda s: s["t"] > t0 + 0.2, timeout=5)["t"] > t0 + 0.2
    server.post("/api/speed", {"mode": "fast"}).raise_for_status()
    s0 = server.state()
    time.sleep(1.0)
    s1 = server.state()
    assert s1["t"] - s0["t"] > 2.0  # faster than real time
    assert details(server.post("/api/speed", {"mode": "warp"}))["mode"]["allowed"]
    server.post("/api/speed", {"mode": "realtime"}).raise_for_status()
    r = server.post("/api/reset")
    assert r.status_code == 200 and r.json()["t"] < 0.5


def test_presets(server):
    server.put("/api/config", {"mpc": {"ecr": 10.0}}).raise_for_status()
    r = server.post("/api/preset", {"name": "paper"})
    assert r.status_code == 200 and r.json()["mpc"]["ecr"] == 500
    assert details(server.post("/api/preset", {"name": "fancy"}))["name"]


def test_report_in_three_formats(server):
    server.wait_for(lambda s: s["t"] > 0.5)
    r = server.get("/api/report", params={"format": "html"})
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    assert "attachment" in r.headers["content-disposition"]
    assert "<html" in r.text and "plotly" in r.text.lower() and "AMPC" in r.text
    r = server.get("/api/report", params={"format": "json"})
    rec = json.loads(r.text)
    assert rec["schema"] == "mpclab.run/1" and rec["controller"] == "ampc"
    assert len(rec["t"]) == len(rec["y"]) > 10
    r = server.get("/api/report", params={"format": "csv"})
    lines = r.text.splitlines()
    assert lines[0].startswith("t_s,q1_rad") and len(lines) > 10
    d = details(server.get("/api/report", params={"format": "pdf"}))
    assert "html" in d["query.format"]["allowed"]


def test_websocket_streams_increments(server):
    import websockets

    async def read(seconds: float) -> list[dict]:
        url = server.base.replace("http", "ws") + "/api/stream"
        out = []
        async with websockets.connect(url) as ws:
            end = asyncio.get_running_loop().time() + seconds
            while asyncio.get_running_loop().time() < end:
                out.append(json.loads(await asyncio.wait_for(ws.recv(), 5)))
        return out

    msgs = asyncio.run(read(1.5))
    kinds = {m["type"] for m in msgs}
    assert {"samples", "state", "config"} <= kinds, kinds
    samples = [m for m in msgs if m["type"] == "samples"]
    assert len(samples) >= 10  # 20 Hz increments
    ts = [t for m in samples for t in m["t"]]
    assert all(b > a for a, b in itertools.pairwise(ts))  # increments, no repeats
    first = samples[-1]
    assert len(first["y"][0]) == 6 and len(first["u"][0]) == 6 and len(first["cost"][0]) == 4


def test_change_in_one_client_shows_in_another(server):
    import websockets

    async def watch_config() -> dict:
        url = server.base.replace("http", "ws") + "/api/stream"
        async with websockets.connect(url) as ws:
            seen = 0
            while True:
                m = json.loads(await asyncio.wait_for(ws.recv(), 5))
                if m["type"] == "config":
                    seen += 1
                    if seen == 1:  # the initial one; now another client changes it
                        await asyncio.to_thread(server.put, "/api/config", {"mpc": {"ecr": 123.0}})
                    else:
                        return m

    m = asyncio.run(asyncio.wait_for(watch_config(), 15))
    assert m["mpc"]["ecr"] == 123.0


@pytest.mark.timeout(400)
def test_compare_runs_the_three_in_the_background(server):
    server.wait_for(lambda s: s["t"] > 0.3)
    r = server.post("/api/compare", {"duration_s": 2.0})
    assert r.status_code == 202, r.text
    assert details(server.post("/api/compare", {"duration_s": 1000}))["duration_s"]
    t0 = time.monotonic()
    progress = []
    while time.monotonic() - t0 < 350:  # a fresh machine compiles each controller first
        c = server.get("/api/compare").json()
        progress.append(c["progress"])
        if c["status"] != "running":
            break
        time.sleep(0.3)
    assert c["status"] == "done", c
    assert progress == sorted(progress)
    assert set(c["responses"]) == {"lmpc", "ampc", "nmpc"}
    rows = {row["parameter"]: row for row in c["table3"]}
    assert rows and all("paper_ampc" in row for row in rows.values())
    html = server.get("/api/report", params={"format": "html", "source": "compare"})
    assert html.status_code == 200 and "Table 3" in html.text
    csv = server.get("/api/report", params={"format": "csv", "source": "compare"})
    assert csv.text.splitlines()[0].startswith("controller,t_s")


def test_page_and_plotly_are_served_locally(server):
    page = server.get("/").text
    assert "/vendor/plotly.min.js" in page and "/static/app.js" in page
    assert "https://" not in page and "http://" not in page  # no CDN
    js = server.get("/vendor/plotly.min.js")
    assert js.status_code == 200 and len(js.content) > 1_000_000
    app_js = server.get("/static/app.js").text
    assert "extendTraces" in app_js and "https://" not in app_js
    info = server.get("/api/info").json()
    assert info["viser_port"] and info["sample_time_s"] == 0.01
    assert "/api/state" in server.get("/openapi.json").json()["paths"]
    docs = server.get("/docs")
    assert docs.status_code == 200 and "MPC Lab" in docs.text
    from mpclab.app.server import swagger_assets

    if swagger_assets() is not None:  # swagger-ui-bundle installed: /docs works offline
        assert "/docs-assets/swagger-ui-bundle.js" in docs.text and "cdn" not in docs.text
        assert server.get("/docs-assets/swagger-ui-bundle.js").status_code == 200


def _listening(pid: int, port: int) -> set[str]:
    """The local addresses process pid listens on at TCP port (psutil)."""
    return {
        c.laddr.ip
        for c in psutil.Process(pid).net_connections(kind="tcp")
        if c.status == psutil.CONN_LISTEN and c.laddr.port == port
    }


def test_server_and_3d_view_listen_on_loopback_only(server):
    loopback = {"127.0.0.1", "::1"}
    for port in (server.port, server.get("/api/info").json()["viser_port"]):
        addrs = _listening(server.process.pid, port)
        assert addrs and addrs <= loopback, (port, addrs)
