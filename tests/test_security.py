"""Robustness and security of the web edge (app/security.py and the API's validation):
bad input of every kind is a JSON-safe 422 that changes nothing; loopback binds; Host and
Origin checks; body caps (chunked too); rate limits on the expensive calls; one comparison at
a time; reports by opaque id only; slow and stalled stream clients. (The short soak is
tests/test_soak.py.)

The real server (``python -m mpclab.app.server`` on loopback, free ports) is this module's own, so
its rate limits and loads never reach the shared server of tests/test_api.py."""

from __future__ import annotations

import asyncio
import json
import logging
import math
import re
import socket
import time

import httpx
import pytest
from fastapi import FastAPI, WebSocket, WebSocketDisconnect
from helpers import details, running_server
from mpclab.app import security
from mpclab.app.launcher import free_port
from mpclab.app.security import Guard, GuardStats, RateRule, Settings, TokenBuckets, same_origin

# --------------------------------------------------------------------------- the server


@pytest.fixture(scope="module")
def srv(tmp_path_factory):
    with running_server(tmp_path_factory.mktemp("mpclab-security")) as server:
        yield server


@pytest.fixture
def fresh(srv):
    """The module's server in the standard scenario, running in real time."""
    srv.standard()
    return srv


def strict_json(text: str):
    """Parse as strict JSON: a bare NaN or Infinity raises."""

    def bad(name):
        raise ValueError(f"non-standard JSON constant {name}")

    return json.loads(text, parse_constant=bad)


def observable(server) -> dict:
    """What a rejected change must leave untouched: the configuration and the live state's
    settings (not its time, which runs)."""
    s = server.state()
    return {
        "config": server.config(),
        "target": s["target"],
        "controller": s["controller"],
        "plant": s["plant"],
        "paused": s["paused"],
        "speed": s["speed"],
        "config_version": s["config_version"],
        "scene": server.get("/api/scene").json(),
    }


# --------------------------------------------------------------------------- bad input
T = {"x": 0.4, "y": 0.0, "z": 0.4, "roll": 180, "pitch": 0, "yaw": 0}


def _t(**kw):
    return json.dumps({**T, **kw})


# (method, path, raw JSON body, field named in the 422, whether "allowed" must be stated)
BAD = [
    # targets: non-finite, wrong types, missing, extra, outside the soft bounds, out of range
    ("POST", "/api/target", _t(x="NaN").replace('"NaN"', "NaN"), "x", True),
    ("POST", "/api/target", _t(y="Infinity").replace('"Infinity"', "Infinity"), "y", True),
    ("POST", "/api/target", _t(z="-Infinity").replace('"-Infinity"', "-Infinity"), "z", True),
    ("POST", "/api/target", _t(z="1e999").replace('"1e999"', "1e999"), "z", True),
    ("POST", "/api/target", _t(x="0.4"), "x", True),
    ("POST", "/api/target", _t(x=True), "x", True),
    ("POST", "/api/target", _t(x=None), "x", True),
    ("POST", "/api/target", _t(x=[0.4]), "x", True),
    ("POST", "/api/target", _t(x={"v": 0.4}), "x", True),
    ("POST", "/api/target", _t(x=0.7), "x", True),
    ("POST", "/api/target", _t(x=-5.0), "x", True),
    ("POST", "/api/target", _t(y=1e308), "y", True),
    ("POST", "/api/target", _t(z=-0.2), "z", True),
    ("POST", "/api/target", _t(roll=181), "roll", True),
    ("POST", "/api/target", _t(pitch=-180.5), "pitch", True),
    ("POST", "/api/target", _t(yaw=1e6), "yaw", True),
    ("POST", "/api/target", json.dumps({k: v for k, v in T.items() if k != "yaw"}), "yaw", False),
    ("POST", "/api/target", _t(w=1), "w", False),
    ("POST", "/api/target", "{}", "x", False),
    ("POST", "/api/target", "[0.4, 0, 0.4, 180, 0, 0]", "body", False),
    ("POST", "/api/target", '"x=0.4"', "body", False),
    ("POST", "/api/target", "null", "body", False),
    ("POST", "/api/target", "", "body", False),
    ("POST", "/api/target", '{"x": 0.4, "y": ', None, False),  # truncated JSON
    ("POST", "/api/target", "x" * 100, None, False),  # not JSON
    # controller, speed, preset, scene, compare
    ("POST", "/api/controller", '{"name": "pid"}', "name", True),
    ("POST", "/api/controller", '{"name": 1}', "name", True),
    ("POST", "/api/controller", '{"name": null}', "name", True),
    ("POST", "/api/controller", "{}", "name", False),
    ("POST", "/api/controller", '{"name": "lmpc", "x": 1}', "x", False),
    ("POST", "/api/controller", '{"name": "LMPC"}', "name", True),
    ("POST", "/api/speed", '{"mode": "warp"}', "mode", True),
    ("POST", "/api/speed", '{"mode": 2}', "mode", True),
    ("POST", "/api/preset", '{"name": "fancy"}', "name", True),
    ("POST", "/api/preset", '{"name": ""}', "name", True),
    ("PUT", "/api/scene", '{"show_bounds": "yes"}', "show_bounds", True),
    ("PUT", "/api/scene", '{"show_trail": 1}', "show_trail", True),
    ("POST", "/api/compare", '{"duration_s": 0}', "duration_s", True),
    ("POST", "/api/compare", '{"duration_s": 61}', "duration_s", True),
    ("POST", "/api/compare", '{"duration_s": NaN}', "duration_s", True),
    ("POST", "/api/compare", '{"duration_s": "5"}', "duration_s", True),
    ("POST", "/api/compare", '{"duration_s": true}', "duration_s", True),
    # reset: the start joints
    ("POST", "/api/reset", '{"start_deg": [0, 0, 0, 0, 0]}', "start_deg", True),
    ("POST", "/api/reset", '{"start_deg": [0, 0, 0, 0, 0, NaN]}', "start_deg[5]", True),
    ("POST", "/api/reset", '{"start_deg": [0, 0, 0, 0, 0, 401]}', "start_deg[5]", True),
    ("POST", "/api/reset", '{"start_deg": [0, 200, 0, 0, 0, 0]}', "start_deg", False),
    ("POST", "/api/reset", '{"start_deg": "home"}', "start_deg", True),
    # configuration: horizons
    ("PUT", "/api/config", '{"mpc": {"prediction_horizon": 0}}', "mpc.prediction_horizon", True),
    ("PUT", "/api/config", '{"mpc": {"prediction_horizon": 101}}', "mpc.prediction_horizon", True),
    ("PUT", "/api/config", '{"mpc": {"prediction_horizon": -1}}', "mpc.prediction_horizon", True),
    ("PUT", "/api/config", '{"mpc": {"prediction_horizon": 2.5}}', "mpc.prediction_horizon", True),
    ("PUT", "/api/config", '{"mpc": {"prediction_horizon": "5"}}', "mpc.prediction_horizon", True),
    ("PUT", "/api/config", '{"mpc": {"prediction_horizon": true}}', "mpc.prediction_horizon", True),
    (
        "PUT",
        "/api/config",
        '{"mpc": {"prediction_horizon": 1e999}}',
        "mpc.prediction_horizon",
        True,
    ),
    ("PUT", "/api/config", '{"mpc": {"control_horizon": 0}}', "mpc.control_horizon", True),
    (
        "PUT",
        "/api/config",
        '{"mpc": {"prediction_horizon": 4, "control_horizon": 5}}',
        "mpc.control_horizon",
        True,
    ),
    ("PUT", "/api/config", '{"mpc": {"control_horizon": 6}}', "mpc.control_horizon", True),
    # weights (>= 0, finite, six of them)
    (
        "PUT",
        "/api/config",
        '{"mpc": {"output_weights": [1, 1, 1, 1, 1, -1]}}',
        "mpc.output_weights[5]",
        True,
    ),
    (
        "PUT",
        "/api/config",
        '{"mpc": {"output_weights": [1, 1, 1, 1, 1, NaN]}}',
        "mpc.output_weights[5]",
        True,
    ),
    (
        "PUT",
        "/api/config",
        '{"mpc": {"output_weights": [1, 1, 1, 1, 1, Infinity]}}',
        "mpc.output_weights[5]",
        True,
    ),
    ("PUT", "/api/config", '{"mpc": {"output_weights": [1, 1, 1]}}', "mpc.output_weights", True),
    (
        "PUT",
        "/api/config",
        '{"mpc": {"output_weights": [1, 1, 1, 1, 1, 1, 1]}}',
        "mpc.output_weights",
        True,
    ),
    (
        "PUT",
        "/api/config",
        '{"mpc": {"output_weights": [1, 1, 1, 1, 1, 1e5]}}',
        "mpc.output_weights[5]",
        True,
    ),
    (
        "PUT",
        "/api/config",
        '{"mpc": {"mv_weights": [1, 1, 1, 1, 1, "a"]}}',
        "mpc.mv_weights[5]",
        True,
    ),
    (
        "PUT",
        "/api/config",
        '{"mpc": {"mv_rate_weights": [-0.1, 1, 1, 1, 1, 1]}}',
        "mpc.mv_rate_weights[0]",
        True,
    ),
    ("PUT", "/api/config", '{"mpc": {"mv_rate_weights": 1}}', "mpc.mv_rate_weights", True),
    ("PUT", "/api/config", '{"mpc": {"ecr": -1}}', "mpc.ecr", True),
    ("PUT", "/api/config", '{"mpc": {"ecr": NaN}}', "mpc.ecr", True),
    ("PUT", "/api/config", '{"mpc": {"ecr": 1e7}}', "mpc.ecr", True),
    # limits (> 0, at most the URDF's)
    (
        "PUT",
        "/api/config",
        '{"mpc": {"mv_max_deg_s": [0, 250, 250, 320, 320, 420]}}',
        "mpc.mv_max_deg_s[0]",
        True,
    ),
    (
        "PUT",
        "/api/config",
        '{"mpc": {"mv_max_deg_s": [-1, 250, 250, 320, 320, 420]}}',
        "mpc.mv_max_deg_s[0]",
        True,
    ),
    (
        "PUT",
        "/api/config",
        '{"mpc": {"mv_max_deg_s": [251, 250, 250, 320, 320, 420]}}',
        "mpc.mv_max_deg_s[0]",
        True,
    ),
    (
        "PUT",
        "/api/config",
        '{"mpc": {"mv_max_deg_s": [250, 250, 250, 320, 320, 1e9]}}',
        "mpc.mv_max_deg_s[5]",
        True,
    ),
    (
        "PUT",
        "/api/config",
        '{"mpc": {"mv_rate_max_deg": [0, 10, 10, 10, 10, 10]}}',
        "mpc.mv_rate_max_deg[0]",
        True,
    ),
    (
        "PUT",
        "/api/config",
        '{"mpc": {"mv_rate_max_deg": [10, 10, 10, 10, 10, -Infinity]}}',
        "mpc.mv_rate_max_deg[5]",
        True,
    ),
    (
        "PUT",
        "/api/config",
        '{"mpc": {"rate_bound_reading": "per_hour"}}',
        "mpc.rate_bound_reading",
        True,
    ),
    (
        "PUT",
        "/api/config",
        '{"mpc": {"position_min_m": [0.6, -0.58, -0.112]}}',
        "mpc.position_min_m[0]",
        True,
    ),
    ("PUT", "/api/config", '{"mpc": {"position_max_m": [0.5, 0.5]}}', "mpc.position_max_m", True),
    (
        "PUT",
        "/api/config",
        '{"mpc": {"position_max_m": [3, 0.5, 0.5]}}',
        "mpc.position_max_m[0]",
        True,
    ),
    (
        "PUT",
        "/api/config",
        '{"mpc": {"angle_min_deg": [-181, -180, -180]}}',
        "mpc.angle_min_deg[0]",
        True,
    ),
    (
        "PUT",
        "/api/config",
        '{"mpc": {"linearization_q_deg": [0, 0, 0, 0, 0]}}',
        "mpc.linearization_q_deg",
        True,
    ),
    (
        "PUT",
        "/api/config",
        '{"mpc": {"linearization_q_deg": [0, 0, 0, 0, 0, 401]}}',
        "mpc.linearization_q_deg[5]",
        True,
    ),
    ("PUT", "/api/config", '{"mpc": {"qp_solver": "cplex"}}', "mpc.qp_solver", True),
    ("PUT", "/api/config", '{"mpc": {"nmpc_method": "magic"}}', "mpc.nmpc_method", True),
    ("PUT", "/api/config", '{"mpc": {"nmpc_max_iterations": 0}}', "mpc.nmpc_max_iterations", True),
    (
        "PUT",
        "/api/config",
        '{"mpc": {"nmpc_max_iterations": 1.5}}',
        "mpc.nmpc_max_iterations",
        True,
    ),
    ("PUT", "/api/config", '{"mpc": {"solve_time_limit_s": 0}}', "mpc.solve_time_limit_s", True),
    ("PUT", "/api/config", '{"mpc": {"solve_time_limit_s": 0.5}}', "mpc.solve_time_limit_s", True),
    (
        "PUT",
        "/api/config",
        '{"mpc": {"max_consecutive_failures": 0}}',
        "mpc.max_consecutive_failures",
        True,
    ),
    ("PUT", "/api/config", '{"mpc": {"sample_time_s": 0.02}}', "mpc.sample_time_s", True),
    ("PUT", "/api/config", '{"mpc": {"sample_time_s": NaN}}', "mpc.sample_time_s", False),
    ("PUT", "/api/config", '{"mpc": {"horizon": 5}}', "mpc.horizon", False),
    ("PUT", "/api/config", '{"mpc": 5}', "mpc", False),
    ("PUT", "/api/config", '{"controller": "pid"}', "controller", True),
    ("PUT", "/api/config", '{"plant": "rigid"}', "plant", True),
    ("PUT", "/api/config", '{"pid": {"kp": [1, 1, 1, 1, 1, -1]}}', "pid.kp[5]", True),
    ("PUT", "/api/config", '{"pid": {"ki": [1e7, 1, 1, 1, 1, 1]}}', "pid.ki[0]", True),
    ("PUT", "/api/config", '{"pid": {"kd": [1, 1, 1, 1, 1]}}', "pid.kd", True),
    ("PUT", "/api/config", '{"pid": {"kd": [1, 1, 1, 1, 1, NaN]}}', "pid.kd[5]", True),
    ("PUT", "/api/config", '{"everything": true}', "everything", False),
]


@pytest.mark.timeout(300)
def test_every_bad_input_is_a_json_safe_422_naming_the_field_and_changes_nothing(fresh):
    """Each bad body travels with a valid change (controller -> nmpc where the route takes
    one) that must not be applied either."""
    before = observable(fresh)
    seen = 0
    for method, path, raw, field, allowed in BAD:
        if path == "/api/config" and raw.startswith("{") and raw != "{}":
            body = json.loads(raw, parse_constant=lambda c: c)  # keep NaN text as is
            if isinstance(body, dict) and "controller" not in body:
                raw = raw[:-1] + ', "controller": "nmpc"}'
        r = fresh.client.request(
            method, path, content=raw, headers={"Content-Type": "application/json"}
        )
        assert r.status_code == 422, (method, path, raw, r.status_code, r.text)
        body = strict_json(r.text)  # never a bare NaN in the answer
        by_field = {d["field"]: d for d in body["detail"]}
        if field is not None:
            assert field in by_field, (raw, list(by_field))
            if allowed:
                assert by_field[field].get("allowed"), (raw, by_field[field])
        seen += 1
    assert seen == len(BAD) >= 100
    assert observable(fresh) == before


def test_query_and_path_garbage_is_rejected(fresh):
    for params in (
        {"format": "pdf"},
        {"format": "../../etc/passwd"},
        {"source": "../run"},
        {"source": "/etc/passwd"},
        {"format": "HTML"},
    ):
        d = details(fresh.get("/api/report", params=params))
        assert any(k.startswith("query.") for k in d), d
    for path in (
        "/api/report/../../etc/passwd",
        "/api/report/%2e%2e%2fetc%2fpasswd",
        "/static/../app/api.py",
        "/static/%2e%2e/app/api.py",
        "/api/nothing",
    ):
        r = fresh.get(path)
        assert r.status_code == 404, (path, r.status_code)
        assert "import" not in r.text


def test_reports_are_built_from_memory_by_opaque_names_only(fresh):
    fresh.wait_for(lambda s: s["t"] > 0.3)
    r = fresh.get("/api/report", params={"format": "json"})
    assert r.status_code == 200
    disposition = r.headers["content-disposition"]
    assert re.fullmatch(r'attachment; filename="mpclab-run-\d{8}-\d{6}\.json"', disposition)
    # no route takes a file path: every path parameter is an opaque key or number
    schema = fresh.get("/openapi.json").json()
    for path in schema["paths"]:
        for name in re.findall(r"\{([^}]+)\}", path):
            assert name in {"key", "run_id", "lesson_id"}, (path, name)
    assert ":path}" not in json.dumps(schema)


# --------------------------------------------------------------------------- web security
def test_both_servers_bind_loopback_by_default_and_a_wide_bind_warns(monkeypatch, caplog):
    import inspect

    import uvicorn
    from mpclab.app import server as server_module
    from mpclab.app.cli import build_parser

    assert inspect.signature(server_module.serve).parameters["host"].default == "127.0.0.1"
    assert build_parser().parse_args(["serve"]).host == "127.0.0.1"
    from mpclab.core.controllers import codegen

    calls = []
    monkeypatch.setattr(uvicorn, "run", lambda app, **kw: calls.append((app, kw)))
    # serve() also switches this process to background compiles and prewarms: not here
    monkeypatch.setattr(codegen, "set_background_compile", lambda *a, **k: None)
    monkeypatch.setattr(codegen, "prewarm", lambda *a, **k: None)
    monkeypatch.setattr(server_module, "_port_free", lambda host, port: True)
    with caplog.at_level(logging.WARNING, logger="mpclab.server"):
        assert server_module.serve(host="0.0.0.0", port=0, viser_port=0) == 0
    assert "reachable from other machines" in caplog.text
    app, kw = calls[-1]
    assert kw["host"] == "0.0.0.0"
    assert kw["ws_max_size"] == security.MAX_WS_MESSAGE_BYTES
    assert kw["limit_concurrency"] == security.MAX_CONNECTIONS
    assert app.state.ctx.host == "0.0.0.0"  # the 3D view binds where the page does
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="mpclab.server"):
        server_module.serve(host="127.0.0.1", port=0, viser_port=0)
    assert "reachable from other machines" not in caplog.text


def test_host_header_is_checked_on_loopback(fresh):
    port = fresh.port
    for host in (f"127.0.0.1:{port}", f"localhost:{port}", "127.0.0.1"):
        assert fresh.get("/api/info", headers={"Host": host}).status_code == 200, host
    for host in (f"evil.example:{port}", "attacker.test", f"192.168.1.10:{port}"):
        r = fresh.get("/api/state", headers={"Host": host})
        assert r.status_code == 400 and "loopback" in r.json()["detail"], (host, r.text)


def test_state_changing_requests_from_a_foreign_origin_are_refused(fresh):
    before = observable(fresh)
    for origin in (
        "http://evil.example",
        f"http://localhost:{fresh.port}",
        "null",
        f"https://127.0.0.1:{fresh.port}",
        f"http://127.0.0.1:{fresh.port + 1}",
    ):
        h = {"Origin": origin}
        for method, path, body in (
            ("POST", "/api/pause", None),
            ("POST", "/api/reset", None),
            ("POST", "/api/target", T),
            ("PUT", "/api/config", {"mpc": {"ecr": 3.0}}),
        ):
            r = fresh.client.request(method, path, json=body, headers=h)
            assert r.status_code == 403, (origin, path, r.status_code)
            assert "Origin" in r.json()["detail"]
    assert observable(fresh) == before
    # reads from anywhere are fine (no credentials, nothing secret); the page's own origin
    # and tools without Origin may write
    assert fresh.get("/api/state", headers={"Origin": "http://evil.example"}).status_code == 200
    r = fresh.client.post("/api/pause", headers={"Origin": fresh.base})
    assert r.status_code == 200 and r.json()["paused"]
    assert fresh.post("/api/resume").status_code == 200


def _ws_status(url: str, origin: str | None) -> int:
    """The HTTP status of a WebSocket handshake (101 when it was accepted)."""
    from websockets.asyncio.client import connect
    from websockets.exceptions import InvalidStatus

    async def go():
        try:
            async with connect(url, origin=origin, proxy=None, open_timeout=10) as ws:
                await asyncio.wait_for(ws.recv(), 10)
                return 101
        except InvalidStatus as exc:
            return exc.response.status_code

    return asyncio.run(go())


def test_websocket_handshake_from_a_foreign_origin_is_refused(fresh):
    url = fresh.base.replace("http://", "ws://") + "/api/stream"
    assert _ws_status(url, None) == 101  # tools and tests send no Origin
    assert _ws_status(url, fresh.base) == 101  # the page's own origin
    for origin in (
        "http://evil.example",
        f"http://localhost:{fresh.port}",
        "null",
        f"http://127.0.0.1:{fresh.port + 1}",
        f"https://127.0.0.1:{fresh.port}",
    ):
        assert _ws_status(url, origin) == 403, origin
    guards = fresh.get("/api/health").json()["guards"]
    assert guards["refused_origin"] >= 5


def _chunks(total: int, size: int = 8192):
    sent = 0
    while sent < total:
        n = min(size, total - sent)
        sent += n
        yield b" " * n


def test_request_bodies_are_capped_chunked_ones_too(fresh):
    cap = security.MAX_BODY_BYTES
    big = b'{"mode": "realtime"' + b" " * (cap + 10) + b"}"
    r = fresh.client.post("/api/speed", content=big, headers={"Content-Type": "application/json"})
    assert r.status_code == 413 and str(cap) in r.json()["detail"]
    # chunked: no Content-Length
    r = fresh.client.post(
        "/api/speed", content=_chunks(cap + 1), headers={"Content-Type": "application/json"}
    )
    assert "content-length" not in r.request.headers
    assert r.status_code == 413, r.text
    r = fresh.client.put(
        "/api/config", content=_chunks(10 * cap), headers={"Content-Type": "application/json"}
    )
    assert r.status_code == 413
    # a GET with a body, too
    r = fresh.client.request("GET", "/api/state", content=_chunks(cap + 1))
    assert r.status_code == 413
    # just under the cap is read and applied
    ok = b'{"mode": "realtime"' + b" " * (cap - 100) + b"}"
    assert len(ok) <= cap
    r = fresh.client.post("/api/speed", content=ok, headers={"Content-Type": "application/json"})
    assert r.status_code == 200, r.text
    assert fresh.state()["t"] > 0  # the server is fine


def test_reports_are_rate_limited_per_client(fresh):
    rule = next(r for r in security.RATE_RULES if r.path == "/api/report")
    codes = []
    for _ in range(rule.burst + 3):
        r = fresh.get("/api/report", params={"format": "csv"})
        codes.append(r.status_code)
        if r.status_code == 429:
            break
    assert codes[-1] == 429 and set(codes[:-1]) <= {200}, codes  # 200s, then 429
    retry = int(r.headers["Retry-After"])
    assert 1 <= retry <= math.ceil(1 / rule.per_s)
    assert "retry in" in r.json()["detail"]
    time.sleep(retry + 0.1)  # a token is back
    assert fresh.get("/api/report", params={"format": "csv"}).status_code == 200


@pytest.mark.timeout(400)
def test_one_comparison_at_a_time(fresh):
    fresh.wait_for(lambda s: s["t"] > 0.3)
    r = fresh.post("/api/compare", {"duration_s": 0.5})
    assert r.status_code == 202, r.text
    for _ in range(6):  # a 409 is cheap and costs no token: never a 429 here
        r = fresh.post("/api/compare", {"duration_s": 0.5})
        assert r.status_code == 409 and "already running" in r.json()["detail"], r.text
    deadline = time.monotonic() + 350  # a fresh machine compiles each controller first
    while fresh.get("/api/compare").json()["status"] == "running":
        assert time.monotonic() < deadline
        time.sleep(0.3)
    assert fresh.get("/api/compare").json()["status"] == "done"


def test_compare_is_rate_limited_per_client_by_its_successes():
    status = {"code": 202}

    async def app(scope, receive, send):
        await send({"type": "http.response.start", "status": status["code"], "headers": []})
        await send({"type": "http.response.body", "body": b"{}"})

    guard = Guard(app, Settings())
    rule = next(r for r in security.RATE_RULES if r.path == "/api/compare")

    async def post(ip: str) -> httpx.Response:
        transport = httpx.ASGITransport(app=guard, client=(ip, 5000))
        async with httpx.AsyncClient(transport=transport, base_url="http://127.0.0.1") as c:
            return await c.post("/api/compare", json={"duration_s": 1})

    async def go():
        status["code"] = 409
        busy = [(await post("127.0.0.2")).status_code for _ in range(rule.burst + 2)]
        status["code"] = 202
        ok = [(await post("127.0.0.2")).status_code for _ in range(rule.burst + 1)]
        other = (await post("127.0.0.3")).status_code
        return busy, ok, other

    busy, ok, other = asyncio.run(go())
    assert busy == [409] * (rule.burst + 2)
    assert ok == [202] * rule.burst + [429]
    assert other == 202  # per client address


def test_a_stalled_client_is_dropped_under_real_flow_control():
    """A client that never reads, on a real uvicorn (in a thread): the OS socket buffer fills
    (at most tcp_wmem's max), then uvicorn's flow control holds the route's send, and after
    send_timeout_s without progress the guard drops the client: the route ends, nothing
    grows. (Here fast: 32 KB messages at 100 Hz, a 1 s timeout.)"""
    import threading

    import uvicorn

    inner = FastAPI()
    progress = {"sent": 0, "ended": None}

    @inner.websocket("/api/stream")
    async def flood(ws: WebSocket):
        await ws.accept()
        try:
            for _ in range(100_000):
                await ws.send_text("x" * 32_000)
                progress["sent"] += 32_000
                await asyncio.sleep(0.01)
            progress["ended"] = "finished"
        except WebSocketDisconnect:
            progress["ended"] = "disconnect"

    stats = GuardStats()
    app = Guard(inner, Settings(send_timeout_s=1.0), stats)
    port = free_port()
    server = uvicorn.Server(
        uvicorn.Config(app, host="127.0.0.1", port=port, log_level="error", ws="websockets-sansio")
    )
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    try:
        deadline = time.monotonic() + 20
        while not server.started:
            assert time.monotonic() < deadline
            time.sleep(0.05)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        s.settimeout(10)
        s.connect(("127.0.0.1", port))
        s.sendall(
            (
                f"GET /api/stream HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\n"
                "Upgrade: websocket\r\nConnection: Upgrade\r\n"
                "Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n"
                "Sec-WebSocket-Version: 13\r\n\r\n"
            ).encode()
        )
        assert b"101" in s.recv(64)  # accepted; from now on nothing is read
        deadline = time.monotonic() + 60
        while progress["ended"] is None:
            assert time.monotonic() < deadline, progress
            time.sleep(0.1)
        assert progress["ended"] == "disconnect" and stats.stream_dropped == 1
        assert stats.stream_clients == 0
        assert progress["sent"] < 16 * 1024 * 1024  # OS buffer + flow control, then dropped
    finally:
        s.close()
        server.should_exit = True
        thread.join(10)


def test_configuration_changes_in_flight_are_bounded_per_client():
    """A change that builds a controller can take minutes; a client that fires many is
    answered 429 beyond BUILD_PER_CLIENT instead of tying up the worker threads."""
    release = asyncio.Event()
    entered = 0

    async def slow_app(scope, receive, send):
        nonlocal entered
        if scope["method"] == "PUT":
            entered += 1
            await release.wait()
        await send({"type": "http.response.start", "status": 200, "headers": []})
        await send({"type": "http.response.body", "body": b"{}"})

    guard = Guard(slow_app, Settings())

    async def go():
        transport = httpx.ASGITransport(app=guard, client=("127.0.0.7", 5000))
        async with httpx.AsyncClient(transport=transport, base_url="http://127.0.0.1") as c:
            tasks = [asyncio.create_task(c.put("/api/config", json={})) for _ in range(2)]
            while entered < 2:
                await asyncio.sleep(0.01)
            third = await c.put("/api/config", json={})
            other = await c.get("/api/state")  # reads are not held up
            release.set()
            return third, other, [await t for t in tasks]

    third, other, first = asyncio.run(go())
    assert third.status_code == 429 and third.headers["Retry-After"] == "2"
    assert "being applied" in third.json()["detail"]
    assert other.status_code == 200 and [r.status_code for r in first] == [200, 200]


# --------------------------------------------------------------------------- the guard, unit
def test_same_origin_and_host_parsing():
    assert same_origin("http://127.0.0.1:8000", "127.0.0.1:8000", "ws")
    assert same_origin("http://LOCALHOST:8000", "localhost:8000", "ws")
    assert same_origin("http://[::1]:8000", "[::1]:8000", "ws")
    assert same_origin("http://127.0.0.1", "127.0.0.1:80", "ws")
    assert same_origin("https://lab.example", "lab.example", "wss")
    assert not same_origin("http://127.0.0.1:8000", "127.0.0.1:8001", "ws")
    assert not same_origin("https://127.0.0.1:8000", "127.0.0.1:8000", "ws")
    assert not same_origin("http://localhost:8000", "127.0.0.1:8000", "ws")
    assert not same_origin("null", "127.0.0.1:8000", "ws")
    assert not same_origin("http://127.0.0.1:99999", "127.0.0.1:99999", "ws")
    assert not same_origin("http://127.0.0.1:8000", "127.0.0.1:x", "ws")
    assert not same_origin("", "127.0.0.1:8000", "ws")


def test_token_bucket_allows_a_burst_then_the_rate():
    b = TokenBuckets(max_keys=8)
    rule = RateRule("GET", "/x", burst=3, per_s=0.5)
    assert [b.take(("a",), rule, now=0.0) for _ in range(3)] == [0.0, 0.0, 0.0]
    assert b.take(("a",), rule, now=0.0) == pytest.approx(2.0)
    assert b.take(("b",), rule, now=0.0) == 0.0  # per client
    assert b.take(("a",), rule, now=2.0) == 0.0  # one token back after 2 s
    assert b.take(("a",), rule, now=2.0) > 0
    for i in range(100):  # many clients: the table stays bounded
        b.take((f"c{i}",), rule, now=100.0 + i)
    assert len(b._buckets) <= 8 + 1


def test_stream_client_cap_and_send_timeout_in_process():
    hold = asyncio.Event()

    async def ws_app(scope, receive, send):
        await receive()  # websocket.connect
        await send({"type": "websocket.accept"})
        if scope["query_string"] == b"stall":
            await send({"type": "websocket.send", "text": "x"})
        await hold.wait()

    stats = GuardStats()
    guard = Guard(ws_app, Settings(max_stream_clients=2, send_timeout_s=0.2), stats)

    def scope(query=b""):
        return {
            "type": "websocket",
            "path": "/api/stream",
            "query_string": query,
            "headers": [(b"host", b"127.0.0.1:8000")],
            "extensions": {"websocket.http.response": {}},
        }

    async def connect_msg():
        return {"type": "websocket.connect"}

    async def go():
        sent: list[list] = [[], [], []]

        def sender(i):
            async def send(m):
                sent[i].append(m)

            return send

        tasks = [asyncio.create_task(guard(scope(), connect_msg, sender(i))) for i in range(2)]
        await asyncio.sleep(0.05)
        await guard(scope(), connect_msg, sender(2))  # the third: refused at once
        peak = stats.stream_clients
        hold.set()
        await asyncio.gather(*tasks)

        async def never(m):  # a socket that never drains
            if m["type"] == "websocket.send":
                await asyncio.Event().wait()

        with pytest.raises(OSError):
            await guard(scope(b"stall"), connect_msg, never)
        return sent, peak

    sent, peak = asyncio.run(go())
    assert peak == 2
    assert sent[2][0]["type"] == "websocket.http.response.start" and sent[2][0]["status"] == 503
    assert stats.refused_full == 1 and stats.stream_dropped == 1 and stats.stream_clients == 0


def test_a_departed_client_ends_its_route_at_once_in_process():
    """A route that only sends (the stream, paused: a message every 0.25 s) would see its
    client gone at its next send; the guard reads the disconnect and ends it within
    DISCONNECT_GRACE_S instead, so clients coming and going leave nothing behind."""
    ended = {}

    async def sender_only(scope, receive, send):
        await receive()  # websocket.connect
        await send({"type": "websocket.accept"})
        try:
            while True:
                await asyncio.sleep(10)  # a long time between two sends
                await send({"type": "websocket.send", "text": "x"})
        except asyncio.CancelledError:
            ended["cancelled"] = True
            raise

    stats = GuardStats()
    guard = Guard(sender_only, Settings(), stats)
    scope = {
        "type": "websocket",
        "path": "/api/stream",
        "query_string": b"",
        "headers": [(b"host", b"127.0.0.1:8000")],
    }

    async def go():
        messages = asyncio.Queue()
        await messages.put({"type": "websocket.connect"})

        async def send(m):
            pass

        task = asyncio.create_task(guard(scope, messages.get, send))
        await asyncio.sleep(0.05)
        assert stats.stream_clients == 1
        t0 = time.monotonic()
        await messages.put({"type": "websocket.disconnect", "code": 1001})
        await asyncio.wait_for(task, 2)
        return time.monotonic() - t0

    took = asyncio.run(go())
    assert took < security.DISCONNECT_GRACE_S + 0.5
    assert ended == {"cancelled": True} and stats.stream_clients == 0
