"""Robustness and security of the web edge (app/security.py, app/errors.py and the API's
validation), on the scoped routes of a session and on the unscoped ones of the shared arm:
bad input of every kind is a JSON-safe 422 that names the field and the allowed range and
changes nothing; one error envelope for every refusal; loopback binds; Host and Origin
checks; body caps (chunked too, and the larger one a route declares); rate limits (limits,
on the routes) with Retry-After; seats per server and per client; the stream's client cap
under a burst; one comparison at a time; reports by opaque id only; slow and stalled stream
clients. (The short soak is tests/test_soak.py.)

The real server (the API without its 3D view, on loopback, free ports) is this module's
own, so its rate limits, seats and loads never reach the other modules' servers. Requests
that use up a per-address limit come from a loopback address of their own (127.0.0.x)."""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import os
import re
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest
from fastapi import Depends, FastAPI, Request, WebSocket, WebSocketDisconnect
from helpers import (
    client_from,
    details,
    envelope,
    running_server,
    strict_json,
    ws_handshake_status,
)
from mpclab.app import security
from mpclab.app.launcher import free_port
from mpclab.app.security import (
    Builds,
    Guard,
    GuardStats,
    RateLimits,
    Settings,
    children_status,
    cpu_shares,
    heap_status,
    host_cpu,
    process_status,
    same_origin,
    trim_heap,
)
from mpclab.core.report import make_run_record, to_json
from mpclab.core.simulation import Simulation, SimulationConfig

MAX_SESSIONS, PER_CLIENT = 6, 2

# --------------------------------------------------------------------------- the server


@pytest.fixture(scope="module")
def srv(tmp_path_factory):
    env = {
        "MPCLAB_MAX_SESSIONS": str(MAX_SESSIONS),
        "MPCLAB_MAX_SESSIONS_PER_CLIENT": str(PER_CLIENT),
        # the module's own session lives through the module: closed 30 s after its last
        # stream (the default) while tests ran on other sessions, it was gone (404) for
        # the tests after them in CI; reaping is tested in test_sessions_api.py
        "MPCLAB_LEFT_REAP_S": "3600",
        "MPCLAB_IDLE_REAP_S": "3600",
    }
    with running_server(tmp_path_factory.mktemp("mpclab-security"), env, viser=False) as server:
        yield server


@pytest.fixture(scope="module")
def own(srv):
    """A session of this module's own (scoped routes), for the whole module."""
    scope = srv.new_session(label="security")
    yield scope
    scope.close()


@pytest.fixture(params=["unscoped", "scoped"])
def lab(request, srv, own):
    """The per-session routes both ways, in the standard scenario, running in real time."""
    scope = srv.shared if request.param == "unscoped" else own
    scope.standard()
    return scope


def observable(scope) -> dict:
    """What a rejected change must leave untouched: the configuration and the live state's
    settings (not its time, which runs)."""
    s = scope.state()
    return {
        "config": scope.config(),
        "target": s["target"],
        "controller": s["controller"],
        "mode": s["mode"],
        "plant": s["plant"],
        "paused": s["paused"],
        "speed": s["speed"],
        "label": s["label"],
        "config_version": s["config_version"],
        "epoch": s["epoch"],
        "runs": s["runs"],
        "scene": scope.get("/scene").json(),
    }


def _short_record() -> str:
    sim = Simulation(SimulationConfig(plant="ideal"))
    sim.run(0.3)
    return to_json(make_run_record(sim))


# --------------------------------------------------------------------------- bad input
T = {"x": 0.4, "y": 0.0, "z": 0.4, "roll": 180, "pitch": 0, "yaw": 0}


def _t(**kw):
    return json.dumps({**T, **kw})


# (method, path, raw JSON body, field named in the 422, whether "allowed" must be stated)
BAD = [
    # targets: non-finite, wrong types, missing, extra, outside the soft bounds, out of range
    ("POST", "/target", _t(x="NaN").replace('"NaN"', "NaN"), "x", True),
    ("POST", "/target", _t(y="Infinity").replace('"Infinity"', "Infinity"), "y", True),
    ("POST", "/target", _t(z="-Infinity").replace('"-Infinity"', "-Infinity"), "z", True),
    ("POST", "/target", _t(z="1e999").replace('"1e999"', "1e999"), "z", True),
    ("POST", "/target", _t(x="0.4"), "x", True),
    ("POST", "/target", _t(x=True), "x", True),
    ("POST", "/target", _t(x=None), "x", True),
    ("POST", "/target", _t(x=[0.4]), "x", True),
    ("POST", "/target", _t(x={"v": 0.4}), "x", True),
    ("POST", "/target", _t(x=0.7), "x", True),
    ("POST", "/target", _t(x=-5.0), "x", True),
    ("POST", "/target", _t(y=1e308), "y", True),
    ("POST", "/target", _t(z=-0.2), "z", True),
    ("POST", "/target", _t(roll=181), "roll", True),
    ("POST", "/target", _t(pitch=-180.5), "pitch", True),
    ("POST", "/target", _t(yaw=1e6), "yaw", True),
    ("POST", "/target", json.dumps({k: v for k, v in T.items() if k != "yaw"}), "yaw", False),
    ("POST", "/target", _t(w=1), "w", False),
    ("POST", "/target", "{}", "x", False),
    ("POST", "/target", "[0.4, 0, 0.4, 180, 0, 0]", "body", False),
    ("POST", "/target", '"x=0.4"', "body", False),
    ("POST", "/target", "null", "body", False),
    ("POST", "/target", "", "body", False),
    ("POST", "/target", '{"x": 0.4, "y": ', None, False),  # truncated JSON
    ("POST", "/target", "x" * 100, None, False),  # not JSON
    # controller, speed, preset, scene, compare
    ("POST", "/controller", '{"name": "pid"}', "name", True),
    ("POST", "/controller", '{"name": 1}', "name", True),
    ("POST", "/controller", '{"name": null}', "name", True),
    ("POST", "/controller", "{}", "name", False),
    ("POST", "/controller", '{"name": "lmpc", "x": 1}', "x", False),
    ("POST", "/controller", '{"name": "LMPC"}', "name", True),
    ("POST", "/speed", '{"mode": "warp"}', "mode", True),
    ("POST", "/speed", '{"mode": 2}', "mode", True),
    ("POST", "/preset", '{"name": "fancy"}', "name", True),
    ("POST", "/preset", '{"name": ""}', "name", True),
    ("PUT", "/scene", '{"show_bounds": "yes"}', "show_bounds", True),
    ("PUT", "/scene", '{"show_trail": 1}', "show_trail", True),
    ("POST", "/compare", '{"duration_s": 0}', "duration_s", True),
    ("POST", "/compare", '{"duration_s": 61}', "duration_s", True),
    ("POST", "/compare", '{"duration_s": NaN}', "duration_s", True),
    ("POST", "/compare", '{"duration_s": "5"}', "duration_s", True),
    ("POST", "/compare", '{"duration_s": true}', "duration_s", True),
    # reset: the start joints
    ("POST", "/reset", '{"start_deg": [0, 0, 0, 0, 0]}', "start_deg", True),
    ("POST", "/reset", '{"start_deg": [0, 0, 0, 0, 0, NaN]}', "start_deg[5]", True),
    ("POST", "/reset", '{"start_deg": [0, 0, 0, 0, 0, 401]}', "start_deg[5]", True),
    # (a start outside the joint ranges: its own test below)
    ("POST", "/reset", '{"start_deg": "home"}', "start_deg", True),
    # configuration: horizons
    ("PUT", "/config", '{"mpc": {"prediction_horizon": 0}}', "mpc.prediction_horizon", True),
    ("PUT", "/config", '{"mpc": {"prediction_horizon": 101}}', "mpc.prediction_horizon", True),
    ("PUT", "/config", '{"mpc": {"prediction_horizon": -1}}', "mpc.prediction_horizon", True),
    ("PUT", "/config", '{"mpc": {"prediction_horizon": 2.5}}', "mpc.prediction_horizon", True),
    ("PUT", "/config", '{"mpc": {"prediction_horizon": "5"}}', "mpc.prediction_horizon", True),
    ("PUT", "/config", '{"mpc": {"prediction_horizon": true}}', "mpc.prediction_horizon", True),
    (
        "PUT",
        "/config",
        '{"mpc": {"prediction_horizon": 1e999}}',
        "mpc.prediction_horizon",
        True,
    ),
    ("PUT", "/config", '{"mpc": {"control_horizon": 0}}', "mpc.control_horizon", True),
    (
        "PUT",
        "/config",
        '{"mpc": {"prediction_horizon": 4, "control_horizon": 5}}',
        "mpc.control_horizon",
        True,
    ),
    ("PUT", "/config", '{"mpc": {"control_horizon": 6}}', "mpc.control_horizon", True),
    # weights (>= 0, finite, six of them)
    (
        "PUT",
        "/config",
        '{"mpc": {"output_weights": [1, 1, 1, 1, 1, -1]}}',
        "mpc.output_weights[5]",
        True,
    ),
    (
        "PUT",
        "/config",
        '{"mpc": {"output_weights": [1, 1, 1, 1, 1, NaN]}}',
        "mpc.output_weights[5]",
        True,
    ),
    (
        "PUT",
        "/config",
        '{"mpc": {"output_weights": [1, 1, 1, 1, 1, Infinity]}}',
        "mpc.output_weights[5]",
        True,
    ),
    ("PUT", "/config", '{"mpc": {"output_weights": [1, 1, 1]}}', "mpc.output_weights", True),
    (
        "PUT",
        "/config",
        '{"mpc": {"output_weights": [1, 1, 1, 1, 1, 1, 1]}}',
        "mpc.output_weights",
        True,
    ),
    (
        "PUT",
        "/config",
        '{"mpc": {"output_weights": [1, 1, 1, 1, 1, 1e5]}}',
        "mpc.output_weights[5]",
        True,
    ),
    (
        "PUT",
        "/config",
        '{"mpc": {"mv_weights": [1, 1, 1, 1, 1, "a"]}}',
        "mpc.mv_weights[5]",
        True,
    ),
    (
        "PUT",
        "/config",
        '{"mpc": {"mv_rate_weights": [-0.1, 1, 1, 1, 1, 1]}}',
        "mpc.mv_rate_weights[0]",
        True,
    ),
    ("PUT", "/config", '{"mpc": {"mv_rate_weights": 1}}', "mpc.mv_rate_weights", True),
    ("PUT", "/config", '{"mpc": {"ecr": -1}}', "mpc.ecr", True),
    ("PUT", "/config", '{"mpc": {"ecr": NaN}}', "mpc.ecr", True),
    ("PUT", "/config", '{"mpc": {"ecr": 1e7}}', "mpc.ecr", True),
    # limits (> 0, at most the URDF's)
    (
        "PUT",
        "/config",
        '{"mpc": {"mv_max_deg_s": [0, 250, 250, 320, 320, 420]}}',
        "mpc.mv_max_deg_s[0]",
        True,
    ),
    (
        "PUT",
        "/config",
        '{"mpc": {"mv_max_deg_s": [-1, 250, 250, 320, 320, 420]}}',
        "mpc.mv_max_deg_s[0]",
        True,
    ),
    (
        "PUT",
        "/config",
        '{"mpc": {"mv_max_deg_s": [251, 250, 250, 320, 320, 420]}}',
        "mpc.mv_max_deg_s[0]",
        True,
    ),
    (
        "PUT",
        "/config",
        '{"mpc": {"mv_max_deg_s": [250, 250, 250, 320, 320, 1e9]}}',
        "mpc.mv_max_deg_s[5]",
        True,
    ),
    (
        "PUT",
        "/config",
        '{"mpc": {"mv_rate_max_deg": [0, 10, 10, 10, 10, 10]}}',
        "mpc.mv_rate_max_deg[0]",
        True,
    ),
    (
        "PUT",
        "/config",
        '{"mpc": {"mv_rate_max_deg": [10, 10, 10, 10, 10, -Infinity]}}',
        "mpc.mv_rate_max_deg[5]",
        True,
    ),
    (
        "PUT",
        "/config",
        '{"mpc": {"rate_bound_reading": "per_hour"}}',
        "mpc.rate_bound_reading",
        True,
    ),
    (
        "PUT",
        "/config",
        '{"mpc": {"position_min_m": [0.6, -0.58, -0.112]}}',
        "mpc.position_min_m[0]",
        True,
    ),
    ("PUT", "/config", '{"mpc": {"position_max_m": [0.5, 0.5]}}', "mpc.position_max_m", True),
    (
        "PUT",
        "/config",
        '{"mpc": {"position_max_m": [3, 0.5, 0.5]}}',
        "mpc.position_max_m[0]",
        True,
    ),
    (
        "PUT",
        "/config",
        '{"mpc": {"angle_min_deg": [-181, -180, -180]}}',
        "mpc.angle_min_deg[0]",
        True,
    ),
    (
        "PUT",
        "/config",
        '{"mpc": {"linearization_q_deg": [0, 0, 0, 0, 0]}}',
        "mpc.linearization_q_deg",
        True,
    ),
    (
        "PUT",
        "/config",
        '{"mpc": {"linearization_q_deg": [0, 0, 0, 0, 0, 401]}}',
        "mpc.linearization_q_deg[5]",
        True,
    ),
    ("PUT", "/config", '{"mpc": {"qp_solver": "cplex"}}', "mpc.qp_solver", True),
    ("PUT", "/config", '{"mpc": {"nmpc_method": "magic"}}', "mpc.nmpc_method", True),
    ("PUT", "/config", '{"mpc": {"nmpc_max_iterations": 0}}', "mpc.nmpc_max_iterations", True),
    (
        "PUT",
        "/config",
        '{"mpc": {"nmpc_max_iterations": 1.5}}',
        "mpc.nmpc_max_iterations",
        True,
    ),
    ("PUT", "/config", '{"mpc": {"solve_time_limit_s": 0}}', "mpc.solve_time_limit_s", True),
    ("PUT", "/config", '{"mpc": {"solve_time_limit_s": 0.5}}', "mpc.solve_time_limit_s", True),
    (
        "PUT",
        "/config",
        '{"mpc": {"max_consecutive_failures": 0}}',
        "mpc.max_consecutive_failures",
        True,
    ),
    ("PUT", "/config", '{"mpc": {"sample_time_s": 0.02}}', "mpc.sample_time_s", True),
    ("PUT", "/config", '{"mpc": {"sample_time_s": NaN}}', "mpc.sample_time_s", False),
    ("PUT", "/config", '{"mpc": {"horizon": 5}}', "mpc.horizon", False),
    ("PUT", "/config", '{"mpc": 5}', "mpc", False),
    ("PUT", "/config", '{"controller": "pid"}', "controller", True),
    ("PUT", "/config", '{"plant": "rigid"}', "plant", True),
    ("PUT", "/config", '{"pid": {"kp": [1, 1, 1, 1, 1, -1]}}', "pid.kp[5]", True),
    ("PUT", "/config", '{"pid": {"ki": [1e7, 1, 1, 1, 1, 1]}}', "pid.ki[0]", True),
    ("PUT", "/config", '{"pid": {"kd": [0, 0, 0, 0, 0]}}', "pid.kd", True),
    ("PUT", "/config", '{"pid": {"kd": [1, 1, 1, 1, 1, NaN]}}', "pid.kd[5]", True),
    ("PUT", "/config", '{"everything": true}', "everything", False),
]
BAD += [
    # mode, label (the new per-session routes)
    ("POST", "/mode", '{"mode": "pid"}', "mode", True),
    ("POST", "/mode", '{"mode": "RACE"}', "mode", True),
    ("POST", "/mode", '{"mode": 1}', "mode", True),
    ("POST", "/mode", "{}", "mode", False),
    ("PUT", "/label", '{"label": "<script>alert(1)</script>"}', "label", True),
    ("PUT", "/label", json.dumps({"label": "x" * 41}), "label", True),
    ("PUT", "/label", '{"label": 5}', "label", True),
    ("PUT", "/label", "{}", "label", False),
    ("PUT", "/label", '{"label": "ok", "admin": true}', "admin", False),
]


def _with_valid_change(path: str, raw: str) -> str:
    """A configuration body with a valid change (controller -> nmpc) added: it must not be
    applied either."""
    if path == "/config" and raw.startswith("{") and raw != "{}":
        body = json.loads(raw, parse_constant=lambda c: c)  # keep NaN text as is
        if isinstance(body, dict) and "controller" not in body:
            return raw[:-1] + ', "controller": "nmpc"}'
    return raw


@pytest.mark.timeout(300)
def test_every_bad_input_is_a_json_safe_422_naming_the_field_and_changes_nothing(lab):
    """(From an address of its own per scope: the compare cases stay within its rate.)"""
    before = observable(lab)
    wrong = []
    address = "127.0.0.61" if lab.scoped else "127.0.0.62"
    with client_from(lab.server.base, address) as http:
        answers = [
            (
                case,
                http.request(
                    case[0],
                    lab.url(case[1]),
                    content=_with_valid_change(case[1], case[2]),
                    headers={"Content-Type": "application/json"},
                ),
            )
            for case in BAD
        ]
    for (method, path, raw, field, allowed), r in answers:
        if r.status_code != 422:
            wrong.append((method, path, raw[:80], r.status_code, r.text[:200]))
            continue
        body = strict_json(r.text)  # never a bare NaN in the answer
        by_field = {d["field"]: d for d in body["detail"]}
        if field is not None and field not in by_field:
            wrong.append((method, path, raw[:80], "field", field, list(by_field)))
        elif field is not None and allowed and not by_field[field].get("allowed"):
            wrong.append((method, path, raw[:80], "allowed", by_field[field]))
    assert not wrong, wrong
    assert len(BAD) >= 105
    assert observable(lab) == before


# (path, raw body, field, text the allowed range must hold)
RANGES = [
    ("/target", _t(x=0.7), "x", "[-0.56, 0.58]"),
    ("/target", _t(z=-0.2), "z", "[-0.112, 0.85]"),
    ("/target", _t(roll=181), "roll", "[-180, 180]"),
    ("/config", '{"mpc": {"prediction_horizon": 0}}', "mpc.prediction_horizon", "[1, 50]"),
    ("/config", '{"mpc": {"control_horizon": 6}}', "mpc.control_horizon", "prediction_horizon"),
    ("/config", '{"mpc": {"ecr": NaN}}', "mpc.ecr", "[0, 1e+06]"),
    (
        "/config",
        '{"mpc": {"output_weights": [1, 1, 1, 1, 1, -1]}}',
        "mpc.output_weights[5]",
        "[0, 10000]",
    ),
    (
        "/config",
        '{"mpc": {"mv_max_deg_s": [251, 250, 250, 320, 320, 420]}}',
        "mpc.mv_max_deg_s[0]",
        "250",
    ),
    (
        "/config",
        '{"mpc": {"mv_rate_max_deg": [0, 1, 1, 1, 1, 1]}}',
        "mpc.mv_rate_max_deg[0]",
        "(0, 100000]",
    ),
    ("/config", '{"mpc": {"nmpc_max_iterations": 0}}', "mpc.nmpc_max_iterations", "[1, 100]"),
    ("/config", '{"mpc": {"solve_time_limit_s": 0.5}}', "mpc.solve_time_limit_s", "[0.001, 0.1]"),
    ("/config", '{"mpc": {"sample_time_s": 0.02}}', "mpc.sample_time_s", "0.01"),
    ("/config", '{"pid": {"ki": [1e7, 1, 1, 1, 1, 1]}}', "pid.ki[0]", "[0, 68000]"),
    ("/config", '{"mpc": {"qp_solver": "cplex"}}', "mpc.qp_solver", "daqp"),
    ("/reset", '{"start_deg": [0, 0, 0, 0, 0, 401]}', "start_deg[5]", "[-400, 400]"),
    ("/compare", '{"duration_s": 61}', "duration_s", "[0.5, 60]"),
    ("/speed", '{"mode": "warp"}', "mode", "realtime"),
    ("/label", json.dumps({"label": "x" * 41}), "label", "40"),
]


@pytest.mark.parametrize("path, raw, field, text", RANGES, ids=[r[2] for r in RANGES])
def test_the_allowed_range_is_stated_for_the_field(srv, own, path, raw, field, text):
    method = "PUT" if path in ("/config", "/label") else "POST"
    for scope in (srv.shared, own):
        with client_from(srv.base, "127.0.0.63" if scope is own else "127.0.0.64") as http:
            r = scope.via(http).request(
                method, path, content=raw, headers={"Content-Type": "application/json"}
            )
        d = details(r)
        assert field in d, (scope, list(d))
        assert text in (d[field]["allowed"] or ""), (scope, d[field])


def test_a_start_outside_the_joint_ranges_is_named_and_changes_nothing(lab):
    before = observable(lab)
    d = details(lab.post("/reset", {"start_deg": [0, 200, 0, 0, 0, 0]}))
    assert "start_deg" in d, d  # the API's name of core's field "start"
    assert observable(lab) == before


def test_nan_is_echoed_as_text_never_as_a_bare_nan(lab):
    r = lab.post("/target", raw=_t(x="NaN").replace('"NaN"', "NaN"))
    d = details(r)
    assert d["x"]["input"] in ("nan", "NaN"), d["x"]
    assert "NaN" not in r.text.replace('"NaN"', "")


def test_query_and_path_garbage_is_rejected(lab):
    for params in (
        {"format": "pdf"},
        {"format": "../../etc/passwd"},
        {"source": "../run"},
        {"source": "/etc/passwd"},
        {"format": "HTML"},
    ):
        d = details(lab.get("/report", params=params))
        assert set(d) & {"format", "source"}, d
    for path in (
        "/report/../../etc/passwd",
        "/report/%2e%2e%2fetc%2fpasswd",
        "/nothing",
        "/runs/%2e%2e",
    ):
        r = lab.get(path)
        assert r.status_code in (404, 422), (path, r.status_code)
        assert "import" not in r.text
    for path in ("/static/../app/api.py", "/static/%2e%2e/app/api.py", "/api/nothing"):
        r = lab.server.get(path)
        assert r.status_code == 404, (path, r.status_code)
        assert "import" not in r.text
    assert details(lab.get("/runs/0"))["run_id"]["allowed"]
    assert "run_id" in details(lab.get("/runs/x"))


def test_reports_are_built_from_memory_by_opaque_names_only(lab):
    lab.wait_for(lambda s: s["t"] > 0.3)
    r = lab.get("/report", params={"format": "json"})
    assert r.status_code == 200
    disposition = r.headers["content-disposition"]
    assert re.fullmatch(
        r'attachment; filename="mpclab-[A-Za-z0-9_-]+-run-\d{8}-\d{6}\.json"', disposition
    ), disposition
    # a student's name in any script: the label takes it, the file name stays ASCII (HTTP
    # headers are Latin-1: "Łukasz" made the report a 500 after it was rendered)
    assert lab.put("/label", {"label": "Łukasz Żółć 日本"}).status_code == 200
    r = lab.get("/report", params={"format": "json"})
    assert r.status_code == 200, r.text[:300]
    disposition = r.headers["content-disposition"]
    assert re.fullmatch(
        r'attachment; filename="mpclab-[A-Za-z0-9_-]+-run-\d{8}-\d{6}\.json"', disposition
    ), disposition
    assert "ukasz" in disposition
    # no route takes a file path: every path parameter is an opaque key or number
    schema = lab.server.get("/openapi.json").json()
    for path in schema["paths"]:
        for name in re.findall(r"\{([^}]+)\}", path):
            assert name in {"key", "run_id", "lesson_id"}, (path, name)
    assert ":path}" not in json.dumps(schema)


# --------------------------------------------------------------------------- the envelope
def _compare_twice(srv, own):
    with client_from(srv.base, "127.0.0.40") as http:
        scope = f"/api/sessions/{own.id}"
        _wait_compare(srv, scope)
        http.post(scope + "/compare", json={"duration_s": 0.5})
        return http.post(scope + "/compare", json={"duration_s": 0.5})  # (left to run)


def _seats_per_client(srv, own):
    made, r = [], None
    with client_from(srv.base, "127.0.0.41") as http:
        for _ in range(PER_CLIENT + 1):
            r = http.post("/api/sessions")
            if r.status_code == 201:
                made.append(r.json()["id"])
        for sid in made:
            http.delete(f"/api/sessions/{sid}")
    return r


def _seats_full(srv, own):
    made, r = [], None
    try:
        for _ in range(MAX_SESSIONS + 1):
            r = srv.client.post("/api/sessions", headers=srv.teacher)
            if r.status_code != 201:
                break
            made.append(r.json()["id"])
    finally:
        for sid in made:
            srv.client.delete(f"/api/sessions/{sid}")
    return r


def _rate_limited(srv, own):
    with client_from(srv.base, "127.0.0.42") as http:
        for _ in range(21):  # new sessions: 20 a minute per address
            r = http.post("/api/sessions")
            if r.status_code == 201:
                http.delete(f"/api/sessions/{r.json()['id']}")
        return r


ERRORS = [
    (400, "host", lambda srv, own: srv.get("/api/state", headers={"Host": "evil.example"})),
    (403, "follower", lambda srv, own: own.follower().post("/pause")),
    (403, "origin", lambda srv, own: own.post("/pause", headers={"Origin": "http://evil.example"})),
    (403, "teacher", lambda srv, own: srv.get("/api/sessions")),
    (404, "session", lambda srv, own: srv.get("/api/sessions/nope/state")),
    (404, "route", lambda srv, own: srv.get("/api/nothing")),
    (404, "run", lambda srv, own: own.get("/runs/999")),
    (404, "lesson", lambda srv, own: own.post("/lessons/nope/start")),
    (405, "method", lambda srv, own: srv.client.delete("/api/state")),
    (409, "compare", _compare_twice),
    (413, "body", lambda srv, own: own.post("/speed", raw=" " * (security.MAX_BODY_BYTES + 1))),
    (422, "target", lambda srv, own: own.post("/target", {"x": "far"})),
    (422, "json", lambda srv, own: own.post("/target", raw="{")),
    (429, "seats-per-client", _seats_per_client),
    (429, "rate", _rate_limited),
    (503, "seats", _seats_full),
]


@pytest.mark.parametrize("status, case, make", ERRORS, ids=[f"{e[0]}-{e[1]}" for e in ERRORS])
def test_every_refusal_is_the_one_error_envelope(srv, own, status, case, make):
    r = make(srv, own)
    items = envelope(r, status, allowed_key=True)
    if status == 429:
        assert 1 <= int(r.headers["Retry-After"]) <= 60, r.headers
    if status in (422, 400) and case != "json":
        assert items[0]["field"] != "request", items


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
    assert app.state.ctx.host == "0.0.0.0"  # the 3D view binds where the page does
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="mpclab.server"):
        server_module.serve(host="127.0.0.1", port=0, viser_port=0)
    assert "reachable from other machines" not in caplog.text
    assert calls[-1][1]["host"] == "127.0.0.1"


def test_host_header_is_checked_on_loopback(lab):
    port = lab.server.port
    for host in (f"127.0.0.1:{port}", f"localhost:{port}", "127.0.0.1", f"[::1]:{port}"):
        assert lab.get("/state", headers={"Host": host}).status_code == 200, host
    for host in (f"evil.example:{port}", "attacker.test", f"192.168.1.10:{port}", "evil.example"):
        r = lab.get("/state", headers={"Host": host})
        assert r.status_code == 400, (host, r.status_code, r.text)
        r = lab.post("/pause", headers={"Host": host})
        assert r.status_code == 400, (host, r.status_code, r.text)
    assert not lab.state()["paused"]
    url = lab.ws_url()
    assert ws_handshake_status(url, headers={"Host": "evil.example"}) == 400


def test_state_changing_requests_from_a_foreign_origin_are_refused(lab):
    before = observable(lab)
    port = lab.server.port
    for origin in (
        "http://evil.example",
        f"http://localhost:{port}",
        "null",
        f"https://127.0.0.1:{port}",
        f"http://127.0.0.1:{port + 1}",
    ):
        h = {"Origin": origin}
        for method, path, body in (
            ("POST", "/pause", None),
            ("POST", "/reset", None),
            ("POST", "/target", T),
            ("PUT", "/config", {"mpc": {"ecr": 3.0}}),
            ("PUT", "/label", {"label": "pwned"}),
            ("POST", "/mode", {"mode": "race"}),
        ):
            r = lab.request(method, path, json=body, headers=h)
            d = envelope(r, 403)
            assert "Origin" in d[0]["msg"], (origin, path, d)
        r = lab.server.client.post("/api/sessions", headers=h)
        assert r.status_code == 403, (origin, r.status_code)
    assert observable(lab) == before
    # reads from anywhere are fine (no credentials, nothing secret); the page's own origin
    # and tools without Origin may write
    assert lab.get("/state", headers={"Origin": "http://evil.example"}).status_code == 200
    r = lab.post("/pause", headers={"Origin": lab.server.base})
    assert r.status_code == 200 and r.json()["paused"]
    assert lab.post("/resume").status_code == 200


def test_websocket_handshake_from_a_foreign_origin_is_refused(lab):
    url = lab.ws_url()
    assert ws_handshake_status(url, None) == 101  # tools and tests send no Origin
    assert ws_handshake_status(url, lab.server.base) == 101  # the page's own origin
    port = lab.server.port
    for origin in (
        "http://evil.example",
        f"http://localhost:{port}",
        "null",
        f"http://127.0.0.1:{port + 1}",
        f"https://127.0.0.1:{port}",
    ):
        assert ws_handshake_status(url, origin) == 403, origin
    guards = lab.server.get("/api/health").json()["guards"]
    assert guards["refused_origin"] >= 5


def _chunks(total: int, size: int = 8192):
    sent = 0
    while sent < total:
        n = min(size, total - sent)
        sent += n
        yield b" " * n


def test_request_bodies_are_capped_chunked_ones_too(lab):
    cap = security.MAX_BODY_BYTES
    json_type = {"Content-Type": "application/json"}
    big = b'{"mode": "realtime"' + b" " * (cap + 10) + b"}"
    r = lab.request("POST", "/speed", content=big, headers=json_type)
    assert str(cap) in envelope(r, 413)[0]["msg"]
    # chunked: no Content-Length
    r = lab.request("POST", "/speed", content=_chunks(cap + 1), headers=json_type)
    assert "content-length" not in r.request.headers
    assert r.status_code == 413, r.text
    r = lab.request("PUT", "/config", content=_chunks(10 * cap), headers=json_type)
    assert r.status_code == 413
    # a GET with a body, too
    r = lab.request("GET", "/state", content=_chunks(cap + 1))
    assert r.status_code == 413
    # just under the cap is read and applied
    ok = b'{"mode": "realtime"' + b" " * (cap - 100) + b"}"
    assert len(ok) <= cap
    r = lab.request("POST", "/speed", content=ok, headers=json_type)
    assert r.status_code == 200, r.text
    assert lab.state()["t"] > 0  # the server is fine


def test_the_replay_route_declares_its_larger_body_limit_scoped_and_unscoped(lab):
    """POST .../replay declares 32 MiB where it is defined: a 1 MiB upload is read (and
    refused as a run record: 422), where any other route answers 413."""
    size = 1024 * 1024
    body = b'{"schema": "mpclab.run/1", "pad": "' + b"x" * size + b'"}'
    json_type = {"Content-Type": "application/json"}
    with client_from(lab.server.base, "127.0.0.43") as http:
        r = http.post(lab.url("/replay"), content=body, headers=json_type)
        assert r.status_code == 422, (r.status_code, r.text[:200])
        r = http.post(lab.url("/target"), content=body, headers=json_type)
        assert r.status_code == 413
        big = b" " * (32 * 1024 * 1024 + 1)
        r = http.post(
            lab.url("/replay"), headers={**json_type, "Content-Length": str(len(big))}, content=big
        )
        assert r.status_code == 413
        # shapes a parser may trip on get the one envelope (a TypeError was a text 500)
        for odd in (b'{"schema": "mpclab.run/1", "t": 0}', b'{"controller": [1], "t": []}'):
            r = http.post(lab.url("/replay"), content=odd, headers=json_type)
            assert r.status_code == 422 and r.json()["detail"][0]["field"], (odd, r.text[:200])


# --------------------------------------------------------------------------- rate limits
def _limited(http: httpx.Client, call, most: int) -> tuple[list[int], httpx.Response]:
    """Codes of up to most + 2 calls, stopping at the first 429 (and that answer)."""
    codes = []
    for _ in range(most + 2):
        r = call(http)
        codes.append(r.status_code)
        if r.status_code == 429:
            break
    return codes, r


def _check_429(r: httpx.Response, name: str) -> None:
    d = envelope(r, 429)
    retry = int(r.headers["Retry-After"])
    assert 1 <= retry <= 60, retry
    assert f"too many {name} requests" in d[0]["msg"] and "retry in" in d[0]["msg"], d


def test_reports_are_rate_limited_per_client(srv):
    # a session of its own, paused with a short record: the 31 reports must come within the
    # limit's minute (the module's session, minutes old, gave reports of 2 s each in CI and
    # the first left the moving window before the 31st)
    lab = srv.new_session(label="reports")
    try:
        lab.wait_for(lambda s: s["t"] > 0.3)
        assert lab.post("/pause").status_code == 200
        with client_from(srv.base, "127.0.0.31") as http:
            t0 = time.monotonic()
            codes, r = _limited(
                http, lambda h: h.get(lab.url("/report"), params={"format": "csv"}), 30
            )
            took = time.monotonic() - t0
            assert codes == [200] * 30 + [429], (codes, f"{took:.1f} s for the calls")
            _check_429(r, "report")
            # the unscoped route is the same route: the same limit
            assert http.get("/api/report", params={"format": "csv"}).status_code == 429
        with client_from(srv.base, "127.0.0.32") as other:  # per client address
            assert other.get(lab.url("/report"), params={"format": "csv"}).status_code == 200
    finally:
        lab.close()


def test_uploads_are_rate_limited_per_client(srv, own):
    good = _short_record()
    with client_from(srv.base, "127.0.0.33") as http:
        codes, r = _limited(http, lambda h: h.post(own.url("/replay"), content=good), 10)
        assert codes == [200] * 10 + [429], codes
        _check_429(r, "upload")
    # refused uploads pay too: each was read and parsed in full before it was refused
    bad = b'{"schema": "mpclab.run/1", "t": [0.0]}'
    with client_from(srv.base, "127.0.0.34") as http:
        codes, r = _limited(http, lambda h: h.post(own.url("/replay"), content=bad), 10)
        assert codes == [422] * 10 + [429], codes


def test_new_sessions_are_rate_limited_per_client_the_teacher_exempt(srv):
    made = []
    try:
        with client_from(srv.base, "127.0.0.34") as http:

            def new(h):
                r = h.post("/api/sessions")
                if r.status_code == 201:
                    made.append(r.json()["id"])
                    h.delete(f"/api/sessions/{made.pop()}")  # the seat goes back at once
                return r

            codes, r = _limited(http, new, 20)
            assert codes == [201] * 20 + [429], codes
            _check_429(r, "new session")
            r = http.post("/api/sessions", headers=srv.teacher)
            assert r.status_code == 201, r.text
            made.append(r.json()["id"])
    finally:
        for sid in made:
            srv.client.delete(f"/api/sessions/{sid}")


def _wait_compare(srv, prefix: str, timeout: float = 350.0) -> dict:
    deadline = time.monotonic() + timeout  # a fresh machine compiles each controller first
    c = srv.get(prefix + "/compare").json()
    while c["status"] == "running":
        assert time.monotonic() < deadline, c
        time.sleep(0.3)
        c = srv.get(prefix + "/compare").json()
    return c


@pytest.mark.timeout(400)
def test_one_comparison_at_a_time_and_compare_is_rate_limited_by_its_starts(srv, own):
    """From one address: six comparisons started (two at a time, the server's most), a
    busy answer (409: this session's comparison is still running) after each pair, which
    costs nothing of the rate; then the seventh start is 429 with Retry-After."""
    assert srv.get("/api/health").json()["limits"]["rate"]["compare"] == "6 per 1 minute"
    other = srv.new_session(label="second")
    try:
        with client_from(srv.base, "127.0.0.36") as http:
            codes = []
            for _ in range(3):
                for scope in (own, other):
                    _wait_compare(srv, scope.prefix)
                for scope in (own, other):
                    r = http.post(scope.url("/compare"), json={"duration_s": 0.5})
                    codes.append(r.status_code)
                r = http.post(own.url("/compare"), json={"duration_s": 0.5})
                codes.append(r.status_code)
                if r.status_code == 409:
                    assert "already running" in envelope(r, 409)[0]["msg"], r.text
            # the two busy answers (409) cost nothing: six starts went through; the next call
            # finds the budget used, so it is 429 before the route could say busy
            assert codes == [202, 202, 409] * 2 + [202, 202, 429], codes
            for scope in (own, other):
                assert _wait_compare(srv, scope.prefix)["status"] == "done"
            r = http.post(own.url("/compare"), json={"duration_s": 0.5})
            _check_429(r, "compare")
    finally:
        for scope in (own, other):
            _wait_compare(srv, scope.prefix)
        other.close()


# --------------------------------------------------------------------------- seats
def test_a_client_cannot_take_every_seat_the_teacher_exempt(srv):
    """MPCLAB_MAX_SESSIONS=6, MPCLAB_MAX_SESSIONS_PER_CLIENT=2: a third session from one
    address is 429; the teacher's token is not held to it; the server's cap is 503."""
    made = []
    try:
        with (
            client_from(srv.base, "127.0.0.51") as a,
            client_from(srv.base, "127.0.0.52") as b,
        ):
            for _ in range(PER_CLIENT):
                r = a.post("/api/sessions")
                assert r.status_code == 201, r.text
                made.append(r.json()["id"])
            r = a.post("/api/sessions")
            d = envelope(r, 429)
            assert d[0]["field"] == "session" and "already holds" in d[0]["msg"], d
            assert int(r.headers["Retry-After"]) >= 1
            r = a.post("/api/sessions", headers=srv.teacher)  # the teacher, same address
            assert r.status_code == 201, r.text
            made.append(r.json()["id"])
            while True:  # the rest of the seats, from other addresses and the teacher
                used = srv.get("/api/server").json()["seats_used"]
                if used >= MAX_SESSIONS:
                    break
                r = b.post("/api/sessions", headers=srv.teacher)
                assert r.status_code == 201, r.text
                made.append(r.json()["id"])
            for client, headers in ((b, {}), (b, srv.teacher)):
                r = client.post("/api/sessions", headers=headers)
                d = envelope(r, 503)
                assert "full" in d[0]["msg"], d
            server = srv.get("/api/server").json()
            assert server["seats_used"] == server["seats_allowed"] == MAX_SESSIONS
            # a seat freed is a seat for the next
            a.delete(f"/api/sessions/{made.pop(0)}")
            with client_from(srv.base, "127.0.0.53") as c:
                r = c.post("/api/sessions")
            assert r.status_code == 201, r.text
            made.append(r.json()["id"])
    finally:
        for sid in made:
            srv.client.delete(f"/api/sessions/{sid}")


# --------------------------------------------------------------------------- the stream cap
@pytest.mark.timeout(120)
def test_the_stream_cap_holds_when_many_connect_at_once(srv, own):
    """cap + 20 WebSocket clients connect at the same moment (scoped and unscoped): at most
    cap are accepted, the others are refused with 503; all gone, nothing is left."""
    from websockets.asyncio.client import connect
    from websockets.exceptions import InvalidStatus

    cap = security.MAX_STREAM_CLIENTS
    base = srv.base.replace("http://", "ws://")
    urls = [base + ("/api/stream" if i % 2 else own.url("/stream")) for i in range(cap + 20)]

    async def burst():
        gate = asyncio.Event()
        hold = asyncio.Event()
        outcome: list = []

        async def one(i, url):
            await gate.wait()
            try:  # each from an address of its own: one address has a cap of its own
                async with connect(
                    url, proxy=None, open_timeout=30, local_addr=(f"127.0.9.{i + 1}", 0)
                ) as ws:
                    await asyncio.wait_for(ws.recv(), 30)
                    outcome.append(101)
                    await hold.wait()
            except InvalidStatus as exc:
                outcome.append(exc.response.status_code)
                outcome.append(("body", exc.response.body))

        tasks = [asyncio.create_task(one(i, url)) for i, url in enumerate(urls)]
        await asyncio.sleep(0.2)
        gate.set()
        deadline = asyncio.get_running_loop().time() + 60
        while sum(1 for o in outcome if isinstance(o, int)) < len(urls):
            assert asyncio.get_running_loop().time() < deadline, outcome
            await asyncio.sleep(0.05)
        health = await asyncio.to_thread(srv.get, "/api/health")
        hold.set()
        await asyncio.gather(*tasks)
        return outcome, health.json()

    outcome, health = asyncio.run(burst())
    codes = [o for o in outcome if isinstance(o, int)]
    accepted = codes.count(101)
    assert accepted <= cap and codes.count(503) == len(urls) - accepted, codes
    assert accepted >= cap - 4, codes  # (a stream of another test may still be closing)
    assert health["guards"]["stream_clients"] <= cap and health["guards"]["stream_peak"] <= cap
    for _, body in (o for o in outcome if isinstance(o, tuple)):
        assert json.loads(body)["detail"][0]["msg"], body
    deadline = time.monotonic() + 10
    while srv.get("/api/health").json()["guards"]["stream_clients"] and time.monotonic() < deadline:
        time.sleep(0.1)
    assert srv.get("/api/health").json()["guards"]["stream_clients"] == 0


@pytest.mark.timeout(120)
def test_one_address_cannot_take_every_stream_the_teacher_exempt(srv, own):
    """From one address the 17th live stream is refused (429, in words) while the 16 stay
    open; another address still gets one; the teacher's token (X-Teacher-Token) opens
    more from the first address. Closed, the address's count goes back to 0."""
    from websockets.asyncio.client import connect
    from websockets.exceptions import InvalidStatus

    cap = security.MAX_STREAMS_PER_CLIENT
    url = srv.base.replace("http://", "ws://") + own.url("/stream")

    async def go():
        async with contextlib.AsyncExitStack() as stack:
            opened = []
            for _ in range(cap):
                ws = await stack.enter_async_context(
                    connect(url, proxy=None, open_timeout=30, local_addr=("127.0.0.61", 0))
                )
                await asyncio.wait_for(ws.recv(), 30)
                opened.append(ws)
            with pytest.raises(InvalidStatus) as refused:
                async with connect(url, proxy=None, local_addr=("127.0.0.61", 0)):
                    pass
            other = await stack.enter_async_context(
                connect(url, proxy=None, local_addr=("127.0.0.62", 0))
            )
            await asyncio.wait_for(other.recv(), 30)
            teacher = await stack.enter_async_context(
                connect(
                    url,
                    proxy=None,
                    local_addr=("127.0.0.61", 0),
                    additional_headers={"X-Teacher-Token": srv.teacher_token},
                )
            )
            await asyncio.wait_for(teacher.recv(), 30)
            # the teacher's stream is not counted for the address: one of the 16 closed, a
            # student's browser on the same address gets its place back
            await opened[0].close()
            await asyncio.sleep(0.3)
            again = await stack.enter_async_context(
                connect(url, proxy=None, local_addr=("127.0.0.61", 0))
            )
            await asyncio.wait_for(again.recv(), 30)
            return refused.value.response

    response = asyncio.run(go())
    assert response.status_code == 429, response.status_code
    msg = json.loads(response.body)["detail"][0]["msg"]
    assert f"already has {cap} live streams" in msg, msg
    deadline = time.monotonic() + 10
    while srv.get("/api/health").json()["guards"]["stream_clients"] and time.monotonic() < deadline:
        time.sleep(0.1)
    assert srv.get("/api/health").json()["guards"]["stream_clients"] == 0


# --------------------------------------------------------------------------- in process
def test_a_stalled_client_is_dropped_under_real_flow_control():
    """A client that never reads, on a real uvicorn (in a thread): the OS socket buffer fills
    (at most tcp_wmem's max), then uvicorn's flow control holds the route's send, and after
    send_timeout_s without progress the guard drops the client: the route ends, nothing
    grows. (Here fast: 32 KB messages at 100 Hz, a 1 s timeout.)"""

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
    with _serving(app) as port, socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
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


@contextlib.contextmanager
def _serving(app):
    """``app`` on a real uvicorn server on a free loopback port, in a thread: the port."""
    import threading

    import uvicorn

    port = free_port()
    server = uvicorn.Server(
        uvicorn.Config(app, host="127.0.0.1", port=port, log_level="error", ws="websockets-sansio")
    )
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    try:
        deadline = time.monotonic() + 20
        while not server.started:
            assert time.monotonic() < deadline
            time.sleep(0.05)
        yield port
    finally:
        server.should_exit = True
        thread.join(10)


def test_a_body_that_keeps_coming_arrives_past_the_timeout_and_a_trickle_gets_408():
    """A body's deadline is body_timeout_s (here 0.5 s) plus the time its bytes take at
    min_body_rate (here 4 KiB/s), on a real server: 16 KiB sent in 1 KiB pieces every 0.1 s
    (10 KiB/s) takes 1.6 s, past the timeout, and arrives whole; a byte every 0.1 s gets 408
    after about 0.5 s, its route never run, the timeout counted."""
    inner = FastAPI()
    bodies = []

    @inner.post("/api/echo")
    async def echo(request: Request):
        bodies.append(len(await request.body()))
        return {"bytes": bodies[-1]}

    stats = GuardStats()
    app = Guard(inner, Settings(body_timeout_s=0.5, min_body_rate=4096), stats)

    def send(port: int, pieces: int, piece: bytes, every_s: float) -> tuple[bytes, float]:
        with socket.create_connection(("127.0.0.1", port), timeout=10) as s:
            s.sendall(
                (
                    f"POST /api/echo HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\n"
                    f"Content-Type: application/octet-stream\r\n"
                    f"Content-Length: {pieces * len(piece)}\r\n\r\n"
                ).encode()
            )
            t0 = time.monotonic()
            with contextlib.suppress(OSError):  # the server may close on a trickle
                for _ in range(pieces):
                    s.sendall(piece)
                    time.sleep(every_s)
                    s.setblocking(False)
                    try:
                        if s.recv(1, socket.MSG_PEEK):
                            break  # answered before the body was sent: stop sending
                    except BlockingIOError:
                        pass
                    finally:
                        s.setblocking(True)
            answer = s.recv(4096)
            return answer, time.monotonic() - t0

    with _serving(app) as port:
        answer, took = send(port, 16, b"x" * 1024, 0.1)
        assert answer.startswith(b"HTTP/1.1 200"), answer
        assert took > 0.5 * 2 and bodies == [16 * 1024]  # past the flat timeout, all of it
        answer, took = send(port, 1000, b"x", 0.1)
        assert answer.startswith(b"HTTP/1.1 408"), answer
        assert b"in time" in answer and took < 60  # long before the 100 s the trickle needs
        assert bodies == [16 * 1024] and stats.bodies_timed_out == 1


def _asgi_client(app, ip: str) -> httpx.AsyncClient:
    transport = httpx.ASGITransport(app=app, client=(ip, 5000))
    return httpx.AsyncClient(transport=transport, base_url="http://127.0.0.1")


def test_rate_limits_are_per_route_and_client_with_retry_after_in_process():
    """RateLimits (the limits package, a moving window) as a route dependency: past the
    rate 429 with Retry-After, per client address, per rule; ``exempt`` lets a request by."""
    from mpclab.app.errors import install_handlers

    limits = RateLimits()
    app = FastAPI()
    install_handlers(app)

    @app.get("/a", dependencies=[limits.limit("a", "3/minute")])
    def a():
        return {}

    exempt = limits.limit("b", "1/minute", exempt=lambda req: req.headers.get("x-ok") == "1")

    @app.get("/b", dependencies=[exempt])
    def b():
        return {}

    async def go():
        async with _asgi_client(app, "10.0.0.1") as c, _asgi_client(app, "10.0.0.2") as d:
            first = [(await c.get("/a")).status_code for _ in range(4)]
            limited = await c.get("/a")
            other = (await d.get("/a")).status_code
            other_rule = (await c.get("/b")).status_code
            b_again = (await c.get("/b")).status_code
            b_exempt = [(await c.get("/b", headers={"x-ok": "1"})).status_code for _ in range(3)]
            return first, limited, other, other_rule, b_again, b_exempt

    first, limited, other, other_rule, b_again, b_exempt = asyncio.run(go())
    assert first == [200, 200, 200, 429]
    assert 1 <= int(limited.headers["Retry-After"]) <= 60
    assert "3 per 1 minute" in limited.json()["detail"][0]["msg"]
    assert other == 200 and other_rule == 200 and b_again == 429 and b_exempt == [200] * 3
    assert limits.describe() == {"a": "3 per 1 minute", "b": "1 per 1 minute"}
    assert limits.stats.rate_limited == 3  # the exempt ones are not counted


def test_configuration_changes_in_flight_are_bounded_per_client():
    """A change that builds a controller can take minutes; a client that fires many is
    answered 429 beyond BUILD_PER_CLIENT instead of tying up the worker threads."""
    from mpclab.app.errors import install_handlers

    builds = Builds(Settings(), GuardStats())
    app = FastAPI()
    install_handlers(app)
    release = asyncio.Event()
    entered = 0

    @app.put("/api/config", dependencies=[Depends(builds.slot)])
    async def slow():
        nonlocal entered
        entered += 1
        await release.wait()
        return {}

    @app.get("/api/state")
    async def state():
        return {}

    async def go():
        async with _asgi_client(app, "127.0.0.7") as c, _asgi_client(app, "127.0.0.8") as d:
            tasks = [asyncio.create_task(c.put("/api/config", json={})) for _ in range(2)]
            while entered < 2:
                await asyncio.sleep(0.01)
            third = await c.put("/api/config", json={})
            other = await c.get("/api/state")  # reads are not held up
            another = asyncio.create_task(d.put("/api/config", json={}))  # another client
            while entered < 3:
                await asyncio.sleep(0.01)
            release.set()
            return third, other, [await t for t in (*tasks, another)]

    third, other, done = asyncio.run(go())
    assert third.status_code == 429 and third.headers["Retry-After"] == "2"
    assert "being applied" in third.json()["detail"][0]["msg"]
    assert other.status_code == 200 and [r.status_code for r in done] == [200, 200, 200]
    assert builds._total == 0 and not builds._per_client  # every slot given back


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
    assert math.isfinite(took)


def test_the_heap_status_sees_python_objects_come_and_go():
    """/api/health's heap: Python's live blocks rise by the objects made and fall when they
    go (what tells a leak from memory the allocator keeps); glibc's figures are there."""
    before = heap_status()
    junk = [object() for _ in range(100_000)]
    during = heap_status()
    assert during["python_blocks"] - before["python_blocks"] >= 100_000
    del junk
    after = heap_status()
    assert after["python_blocks"] <= during["python_blocks"] - 99_000  # a few made since
    for key in ("malloc_in_use_kb", "malloc_mapped_kb", "malloc_free_kb"):
        assert isinstance(after.get(key), int) and after[key] >= 0, (key, after)


def test_the_host_cpu_is_read_as_the_kernel_counts_it():
    """/api/health's host_cpu against /proc/stat read directly (two readers of one
    counter), and a window's shares: the steal share is what the hypervisor took."""
    proc = Path("/proc/stat")
    if not proc.exists():
        pytest.skip("no /proc/stat on this system: host_cpu is psutil's reading only")
    hz = os.sysconf("SC_CLK_TCK")
    fields = [int(v) for v in proc.read_text().split("\n", 1)[0].split()[1:]]
    reading = host_cpu()
    user, nice, system, idle, iowait, irq, softirq, steal = fields[:8]
    # the counters only grow between the two reads (a sum of floats may come out a hair
    # under the same ticks): within a second of each other
    eps = 1e-6
    assert -eps <= reading["steal_s"] - steal / hz < 1.0
    assert -eps <= reading["idle_s"] - (idle + iowait) / hz < 2.0 * reading["cpus"]
    assert -eps <= reading["busy_s"] - (user + nice + system + irq + softirq) / hz < 2.0
    before = {"busy_s": 10.0, "idle_s": 10.0, "steal_s": 0.0}
    after = {"busy_s": 16.0, "idle_s": 12.0, "steal_s": 2.0}
    assert cpu_shares(before, after) == pytest.approx({"busy": 0.6, "idle": 0.2, "steal": 0.2})
    assert cpu_shares({}, after) == {} and cpu_shares(after, after) == {}
    live = cpu_shares(reading, host_cpu())
    assert live == {} or (sum(live.values()) == pytest.approx(1.0) and min(live.values()) >= 0)


def test_the_servers_cpu_and_its_workers_are_read_as_the_kernel_counts_them():
    """process_status's CPU time against os.times() (two readers of one counter), growing
    by the work done; children_status counts a child process with its RSS and CPU, and
    counts it no more once it is gone."""
    before, t0 = process_status(), os.times()
    assert abs(before["cpu_s"] - (t0.user + t0.system)) < 0.05
    x, end = 0, time.process_time() + 0.3
    while time.process_time() < end:  # 0.3 s of this process's CPU
        x += 1
    after = process_status()
    assert 0.25 < after["cpu_s"] - before["cpu_s"] < 2.0
    alone = children_status()
    child = subprocess.Popen(
        [sys.executable, "-c", "import time\nend = time.process_time() + 0.3\n"
         "while time.process_time() < end: pass\ntime.sleep(30)"]
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:
            now = children_status()
            if now["processes"] == alone["processes"] + 1 and now["cpu_s"] - alone["cpu_s"] > 0.25:
                break
            time.sleep(0.1)
        assert now["processes"] == alone["processes"] + 1, now
        assert now["rss_kb"] - alone["rss_kb"] > 1000 and now["cpu_s"] - alone["cpu_s"] > 0.25
    finally:
        child.kill()
        child.wait()
    assert children_status()["processes"] == alone["processes"]


_KEPT_SCRIPT = """
import sys
import numpy as np
from mpclab.app.security import heap_status, tune_allocator
if sys.argv[1] == "tuned":
    assert tune_allocator()
kept = 0
for _ in range(3):
    before = heap_status()
    block = np.ones(2_000_000)  # 16 MB
    del block
    kept = max(kept, heap_status()["malloc_free_kb"] - before["malloc_free_kb"])
print(kept)
"""


def test_large_blocks_go_back_to_the_system_once_the_allocator_is_tuned():
    """Three 16 MB arrays made and freed in a fresh process: left to itself glibc raises its
    mmap threshold after the first and keeps the second's pages in its arena (about 16 MB
    kept, measured); after tune_allocator (what the server process does at start) none."""
    import subprocess
    import sys

    def kept_kb(mode: str) -> int:
        out = subprocess.run(
            [sys.executable, "-c", _KEPT_SCRIPT, mode], capture_output=True, text=True, timeout=60
        )
        assert out.returncode == 0, out.stderr
        return int(out.stdout.split()[-1])

    assert kept_kb("default") >= 15_000
    assert kept_kb("tuned") < 1_000
    assert isinstance(trim_heap(), bool)
