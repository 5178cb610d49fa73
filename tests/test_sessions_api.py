"""Sessions over the real server (the API without its 3D view, on loopback; this module's
own): POST /api/sessions, independent sessions, followers that read and get 403 on every
write, the shared default session of the unscoped routes, /api/server, the teacher's routes
(token), lessons, runs, replay uploads, races and their Table 3, the stream scoped and
unscoped, Host and Origin, 404 for an unknown session."""

from __future__ import annotations

import io
import itertools
import json
import math
import time
import zipfile

import pytest
from helpers import (
    STANDARD_TARGET_DEG,
    client_from,
    envelope,
    read_stream,
    running_server,
    server_errors,
    strict_json,
    ws_handshake_status,
)
from mpclab.core.report import make_run_record, to_json
from mpclab.core.simulation import Simulation, SimulationConfig

TARGET_A = {"x": 0.30, "y": -0.10, "z": 0.45, "roll": 180, "pitch": 0, "yaw": 90}


@pytest.fixture(scope="module")
def srv(tmp_path_factory):
    with running_server(tmp_path_factory.mktemp("sessions-api"), viser=False) as server:
        yield server


@pytest.fixture
def sessions(srv):
    """Makes sessions (``make(**body)``) and closes them after the test."""
    made = []

    def make(**body):
        scope = srv.new_session(**body)
        made.append(scope)
        return scope

    yield make
    for scope in made:
        scope.close()


def wait_for_stream(srv, prefix: str, kinds: set[str], seconds: float = 6.0) -> list[dict]:
    url = srv.base.replace("http://", "ws://") + prefix + "/stream"
    return read_stream(url, seconds, until=lambda ms: kinds <= {m["type"] for m in ms})


# --------------------------------------------------------------------------- sessions
def test_a_new_session_has_an_id_and_a_follow_token(srv):
    with client_from(srv.base, "127.0.0.21") as http:
        r = http.post("/api/sessions", json={"label": "Ada L.", "mode": "race"})
        assert r.status_code == 201, r.text
        info = r.json()
        try:
            assert set(info) >= {"id", "follow_token", "label", "mode"}
            assert info["id"] != info["follow_token"] and len(info["id"]) >= 12
            assert info["label"] == "Ada L." and info["mode"] == "race"
            lead = http.get(f"/api/sessions/{info['id']}").json()
            assert lead == {**lead, "id": info["id"], "role": "leader"}
            assert lead["follow_token"] == info["follow_token"]
            follow = http.get(f"/api/sessions/{info['follow_token']}").json()
            assert follow["role"] == "follower" and follow["id"] is None
            assert "follow_token" not in follow and follow["label"] == "Ada L."
            # no body: an AMPC session without a name
            r2 = http.post("/api/sessions")
            assert r2.status_code == 201 and r2.json()["mode"] == "ampc", r2.text
            http.delete(f"/api/sessions/{r2.json()['id']}")
            # bad bodies: 422 naming the field
            for body, field, allowed in (
                ({"mode": "pid"}, "mode", "race"),
                ({"label": "<script>"}, "label", ""),
                ({"label": "x" * 41}, "label", None),  # (its range: tests/test_security.py)
                ({"seats": 2}, "seats", None),
            ):
                d = {e["field"]: e for e in envelope(http.post("/api/sessions", json=body), 422)}
                assert field in d, (body, d)
                assert allowed is None or allowed in (d[field]["allowed"] or ""), (body, d)
        finally:
            http.delete(f"/api/sessions/{info['id']}")


def test_two_sessions_stay_independent(srv, sessions):
    a, b = sessions(), sessions()
    assert a.id != b.id and a.follow_token != b.follow_token
    shared_before = srv.state()["target"]
    r = a.post("/target", TARGET_A)
    assert r.status_code == 200, r.text
    a.put("/config", {"mpc": {"ecr": 123.0}}).raise_for_status()
    b.post("/pause").raise_for_status()
    sa = a.wait_for(lambda s: s["t"] > 0.5)
    sb = b.state()
    assert sa["id"] == a.id and sb["id"] == b.id
    assert abs(sa["target"][1] + 0.10) < 1e-9 and abs(sa["target_deg"][5] - 90) < 1e-9
    assert sb["target_deg"] == pytest.approx(STANDARD_TARGET_DEG)  # untouched
    assert srv.state()["target"] == shared_before  # and so is the shared arm
    assert a.config()["mpc"]["ecr"] == 123.0 and b.config()["mpc"]["ecr"] == 500
    assert sb["paused"] and not sa["paused"]
    t_b = sb["t"]
    time.sleep(0.5)
    assert b.state()["t"] == t_b  # b stays paused while a runs
    assert a.state()["t"] > sa["t"]


def test_a_follower_reads_and_gets_403_on_every_write(srv, sessions):
    a = sessions(label="leader")
    a.post("/target", {**TARGET_A, "z": 0.50}).raise_for_status()
    a.wait_for(lambda s: s["t"] > 0.3)
    run = a.post("/runs")
    assert run.status_code == 200, run.text
    f = a.follower()
    s = f.state()
    assert s["role"] == "follower" and abs(s["target"][2] - 0.50) < 1e-9  # the leader's
    assert "follow_token" not in s
    for path in ("/config", "/table", "/compare", "/scene", f"/runs/{run.json()['id']}"):
        assert f.get(path).status_code == 200, path
    assert f.get("/report", params={"format": "csv"}).status_code == 200
    record = to_json(make_run_record(_short_run()))
    before = a.state()
    writes = [
        ("POST", "/target", {"x": 0.3, "y": 0.0, "z": 0.3, "roll": 180, "pitch": 0, "yaw": 0}),
        ("POST", "/controller", {"name": "lmpc"}),
        ("POST", "/mode", {"mode": "race"}),
        ("PUT", "/config", {"mpc": {"ecr": 3.0}}),
        ("POST", "/pause", None),
        ("POST", "/resume", None),
        ("POST", "/reset", None),
        ("POST", "/speed", {"mode": "fast"}),
        ("POST", "/preset", {"name": "paper"}),
        ("PUT", "/label", {"label": "hacked"}),
        ("POST", "/runs", None),
        ("POST", "/replay", record),
        ("POST", "/compare", {"duration_s": 1.0}),
        ("POST", "/lessons/horizon/start", None),
        ("POST", "/lessons/horizon/variants", None),
        ("PUT", "/scene", {"show_bounds": False, "show_prediction": False}),  # the leader's view
        ("DELETE", "", None),
    ]
    for method, path, body in writes:
        kw = {"content": body} if isinstance(body, str) else {"json": body}
        r = f.request(method, path, **kw)
        d = envelope(r, 403)
        assert d[0]["field"] == "session", (path, d)
        assert method == "DELETE" or "read-only" in d[0]["msg"], (path, d)
    after = a.state()
    for key in ("target", "controller", "mode", "paused", "speed", "label", "config_version"):
        assert after[key] == before[key], key
    assert len(after["runs"]) == len(before["runs"]) and after["lesson"] is None
    assert after["t"] >= before["t"] and after["epoch"] == before["epoch"]
    assert a.config()["mpc"]["ecr"] == 500
    assert srv.get(f"/api/sessions/{a.id}").status_code == 200  # not closed
    assert a.get("/scene").json() == f.get("/scene").json() and all(a.get("/scene").json().values())


def test_the_unscoped_routes_act_on_the_shared_default_session(srv, sessions):
    srv.standard()
    a = sessions()
    r = srv.post("/api/target", TARGET_A)
    assert r.status_code == 200, r.text
    shared = srv.state()
    assert abs(shared["target"][1] + 0.10) < 1e-9
    assert shared["target_deg"][5] == pytest.approx(90)
    assert a.state()["target_deg"] == pytest.approx(STANDARD_TARGET_DEG)
    assert shared["id"] != a.id
    # the scoped routes reach the shared arm by its id too: the same session
    listing = srv.get("/api/sessions", headers=srv.teacher).json()["sessions"]
    row = next(row for row in listing if row["shared"])
    assert row["id"] == shared["id"]
    assert srv.get(f"/api/sessions/{row['id']}/state").json()["target"] == shared["target"]
    # a script's workflow keeps working on it
    assert srv.post("/api/controller", {"name": "lmpc"}).json()["controller"] == "lmpc"
    assert srv.put("/api/config", {"mpc": {"ecr": 77.0}}).json()["mpc"]["ecr"] == 77.0
    assert srv.post("/api/pause").json()["paused"] is True
    assert srv.post("/api/resume").json()["paused"] is False
    assert a.config()["mpc"]["ecr"] == 500 and a.state()["controller"] == "ampc"
    srv.standard()


def test_a_script_on_the_unscoped_routes_keeps_the_shared_arm_awake_and_its_metrics_live(
    tmp_path,
):
    """A script that only polls /api/state and sets targets (no stream, no 3D view) is a
    viewer of the shared arm: it is not idle-paused under it, and its metrics and
    diagnostics follow the moves. (A server of its own: idle pause after 2 s.)"""
    env = {"MPCLAB_IDLE_PAUSE_S": "2", "MPCLAB_IDLE_REAP_S": "60"}
    with running_server(tmp_path, env, viser=False) as server:
        far = {"x": 0.55, "y": 0.35, "z": 0.35, "roll": 180.0, "pitch": 0.0, "yaw": 180.0}
        assert server.post("/api/target", far).status_code == 200
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline:  # a script polling at 5 Hz
            s = server.state()
            time.sleep(0.2)
        assert not s["idle_paused"] and s["t"] > 4.0, (s["idle_paused"], s["t"])
        d = s["diagnostics"]
        assert d and d["target"]["reachable"] is False, d  # of the target just set
        assert s["metrics"] and s["metrics"]["move_start_s"] == pytest.approx(s["move_start_s"]), (
            s["metrics"],
            s["move_start_s"],
        )


def test_a_closed_tab_frees_its_seat_and_a_script_keeps_its_own(tmp_path):
    """A tab's stream closes (the tab closed): its seat is freed once nothing has seen the
    session for MPCLAB_LEFT_REAP_S; a session that never had a stream (a script) is only
    closed after MPCLAB_IDLE_REAP_S; a tab that comes back in time keeps its session."""
    env = {"MPCLAB_LEFT_REAP_S": "2", "MPCLAB_IDLE_REAP_S": "60", "MPCLAB_IDLE_PAUSE_S": "60"}
    with running_server(tmp_path, env, viser=False) as server:
        tab, back, script = (server.new_session() for _ in range(3))
        for scope in (tab, back):
            assert wait_for_stream(server, scope.prefix, {"state"})

        def listed() -> set[str]:  # the teacher's list, which does not touch the sessions
            rows = server.get("/api/sessions", headers=server.teacher).json()["sessions"]
            return {row["id"] for row in rows if not row["shared"]}

        mine = {tab.id, back.id, script.id}
        assert mine <= listed()
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline and tab.id in listed():
            wait_for_stream(server, back.prefix, {"state"}, seconds=0.5)  # "back" came back
            time.sleep(0.5)
        assert listed() & mine == {back.id, script.id}  # only the closed tab went
        assert server.get(tab.prefix + "/state").status_code == 404


def test_get_server_reports_seats_and_the_schedulers_counters(srv, sessions):
    s0 = srv.get("/api/server").json()
    for key in ("seats_used", "seats_allowed", "steps", "late_steps", "resyncs", "max_lag_s"):
        assert key in s0, key
    assert s0["seats_allowed"] == 40 == srv.get("/api/info").json()["seats_allowed"]
    assert isinstance(s0["steps"], int) and s0["steps"] > 0
    assert 0 <= s0["late_steps"] <= s0["steps"] and s0["resyncs"] >= 0
    assert s0["max_lag_s"] >= 0
    a = sessions()
    s1 = srv.get("/api/server").json()
    assert s1["seats_used"] == s0["seats_used"] + 1
    time.sleep(0.3)
    assert srv.get("/api/server").json()["steps"] > s1["steps"]  # the scheduler runs
    assert srv.client.delete(f"/api/sessions/{a.id}").json() == {"closed": True}
    assert srv.get("/api/server").json()["seats_used"] == s0["seats_used"]
    envelope(a.get("/state"), 404)  # closed


def test_a_full_loop_refuses_a_new_seat_and_a_costlier_change_in_words(tmp_path):
    """A loop budget of 10 ns a period holds nothing but the shared arm: a new session gets
    503 saying the loop is full, a change to NMPC at p = 10 gets 422 on its field and leaves
    the configuration as it was, a change that costs no more (a weight) is applied."""
    with running_server(tmp_path, {"MPCLAB_LOOP_BUDGET": "1e-6"}, viser=False) as server:
        before = server.get("/api/config").json()
        (refused,) = envelope(server.post("/api/sessions", json={"label": "late"}), 503)
        assert "loop" in refused["msg"] and "us a period" in refused["msg"], refused
        change = {"controller": "nmpc", "mpc": {"prediction_horizon": 10}}
        (err,) = envelope(server.client.put("/api/config", json=change), 422)
        assert err["field"] == "controller" and "loop is full" in err["msg"], err
        assert server.get("/api/config").json() == before
        r = server.client.put("/api/config", json={"mpc": {"ecr": 1234.0}})
        assert r.status_code == 200 and r.json()["mpc"]["ecr"] == 1234.0, r.text
        info = server.get("/api/server").json()
        assert info["loop_budget_s"] == pytest.approx(1e-8)
        assert info["loop_reserved_s"] > 0  # the shared arm's step, measured
        assert info["seats_used"] == 0


def test_an_unknown_session_is_404_in_the_envelope(srv):
    for method, path in (
        ("GET", "/api/sessions/nope"),
        ("GET", "/api/sessions/nope/state"),
        ("POST", "/api/sessions/nope/pause"),
        ("PUT", "/api/sessions/nope/config"),
        ("GET", "/api/sessions/nope/report"),
        ("DELETE", "/api/sessions/nope"),
    ):
        r = srv.client.request(method, path, json={} if method == "PUT" else None)
        d = envelope(r, 404)
        assert d[0]["field"] == "session" and "no such session" in d[0]["msg"], (path, d)
    url = srv.base.replace("http://", "ws://") + "/api/sessions/nope/stream"
    assert ws_handshake_status(url) in (403, 404)
    assert not server_errors(srv.log_text()), server_errors(srv.log_text())[:3]


# --------------------------------------------------------------------------- teacher
def test_the_teachers_list_needs_the_token(srv, sessions):
    a = sessions(label="Grace")
    for kw in ({}, {"params": {"token": "wrong"}}, {"headers": {"X-Teacher-Token": "x"}}):
        d = envelope(srv.get("/api/sessions", **kw), 403)
        assert d[0]["field"] == "token"
    envelope(srv.get("/teacher"), 403)
    envelope(srv.get("/teacher", params={"token": "wrong"}), 403)
    page = srv.get("/teacher", params={"token": srv.teacher_token})
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    by_query = srv.get("/api/sessions", params={"token": srv.teacher_token})
    assert by_query.status_code == 200
    body = srv.get("/api/sessions", headers=srv.teacher).json()
    assert body["server"]["seats_used"] >= 1
    rows = {row["id"]: row for row in body["sessions"]}
    row = rows[a.id]
    for key in (
        "follow_token",
        "label",
        "mode",
        "controller",
        "target",
        "error_mm",
        "t",
        "paused",
        "idle_paused",
        "lesson",
        "late_steps",
        "steps",
        "resyncs",
        "idle_s",
        "shared",
    ):
        assert key in row, key
    assert row["label"] == "Grace" and row["follow_token"] == a.follow_token
    assert not row["shared"] and sum(r["shared"] for r in rows.values()) == 1
    a.put("/label", {"label": "Grace H."}).raise_for_status()
    body = srv.get("/api/sessions", headers=srv.teacher).json()
    assert {r["id"]: r for r in body["sessions"]}[a.id]["label"] == "Grace H."


def test_a_token_that_is_not_ascii_is_refused_like_any_wrong_token(srv):
    with client_from(srv.base) as http:  # (a connection of its own: a 500 would close it)
        for token in ("é", "токен", srv.teacher_token + "é"):
            r = http.get("/api/sessions", params={"token": token})
            assert r.status_code == 403, (token, r.status_code, r.text[:100])
            r = http.get("/teacher", params={"token": token})
            assert r.status_code == 403, (token, r.status_code, r.text[:100])


def test_teacher_pause_all_resume_all_and_reset_all(srv, sessions):
    a, b = sessions(), sessions(mode="race")
    for path in ("pause-all", "resume-all", "reset-all"):
        envelope(srv.post(f"/api/teacher/{path}"), 403)
    b.wait_for(lambda s: s["t"] > 0.5)
    r = srv.post("/api/teacher/pause-all", headers=srv.teacher)
    assert r.status_code == 200 and r.json()["paused"] >= 3, r.text
    for scope in (a, b, srv.shared):
        assert scope.state()["paused"], scope
    t_b = b.state()["t"]
    time.sleep(0.3)
    assert b.state()["t"] == t_b
    epochs = {scope: scope.state()["epoch"] for scope in (a, b)}
    r = srv.post("/api/teacher/reset-all", headers=srv.teacher)
    assert r.status_code == 200 and r.json()["reset"] >= 3
    for scope in (a, b):
        s = scope.state()
        assert s["t"] == 0.0 and s["epoch"] == epochs[scope] + 1 and s["loop"]["steps"] == 0
    r = srv.post("/api/teacher/resume-all", headers=srv.teacher)
    assert r.status_code == 200
    assert not a.state()["paused"] and not srv.state()["paused"]
    assert b.wait_for(lambda s: s["t"] > 0.2)["t"] > 0.2


def test_the_reports_zip_holds_one_html_report_per_session(srv, sessions):
    sessions(label="Zip one")
    sessions(label="Zip two", mode="race")
    envelope(srv.get("/api/teacher/reports.zip"), 403)
    time.sleep(0.5)
    n = len(srv.get("/api/sessions", headers=srv.teacher).json()["sessions"])
    r = srv.get("/api/teacher/reports.zip", headers=srv.teacher)
    assert r.status_code == 200, r.text[:300]
    assert r.headers["content-type"] == "application/zip"
    assert "attachment" in r.headers["content-disposition"]
    with zipfile.ZipFile(io.BytesIO(r.content)) as zf:
        names = [name for name in zf.namelist() if name != "plotly.min.js"]
        assert zf.namelist().count("plotly.min.js") == 1  # the reports' one Plotly.js
        assert len(names) == n and len(set(names)) == n, names
        assert all(name.endswith(".html") for name in names)
        assert any("Zip-one" in name for name in names)
        for name in names:
            html = zf.read(name).decode()
            assert "<html" in html and "MPC Lab" in html, name
        race = zf.read(next(name for name in names if "Zip-two" in name)).decode()
        assert all(c in race for c in ("LMPC", "AMPC", "NMPC"))


def test_reports_of_sessions_without_samples_yet(srv, sessions):
    """A session paused and reset has no samples: its report (every format) and the
    teacher's zip still answer, e.g. right after the teacher paused and reset everyone."""
    a = sessions(label="Empty")
    a.post("/pause").raise_for_status()
    a.post("/reset").raise_for_status()
    with client_from(srv.base, "127.0.0.22") as http:  # (a 500 would close a connection)
        for fmt in ("json", "csv", "html"):
            r = http.get(a.url("/report"), params={"format": fmt})
            assert r.status_code == 200, (fmt, r.status_code, r.text[:200])
        try:
            for path in ("pause-all", "reset-all"):
                http.post(f"/api/teacher/{path}", headers=srv.teacher).raise_for_status()
            r = http.get("/api/teacher/reports.zip", headers=srv.teacher)
            assert r.status_code == 200, (r.status_code, r.text[:200])
            with zipfile.ZipFile(io.BytesIO(r.content)) as zf:
                assert any("Empty" in name for name in zf.namelist())
        finally:
            http.post("/api/teacher/resume-all", headers=srv.teacher)


# --------------------------------------------------------------------------- lessons, runs
def _retry_429(call):
    r = call()
    for _ in range(3):
        if r.status_code != 429:
            break
        time.sleep(float(r.headers.get("Retry-After", 5)))
        r = call()
    return r


def test_lessons_list_start_live_finish_and_run_their_variants(srv, sessions):
    a = sessions()
    lessons = srv.get("/api/lessons").json()
    assert len(lessons) == 7 and lessons[-1]["id"] == "tuning"
    for lesson in lessons:
        assert lesson["text"] and lesson["question"] and len(lesson["variants"]) >= 2
        r = a.post(f"/lessons/{lesson['id']}/start")
        assert r.status_code == 200, (lesson["id"], r.text)
        s = r.json()
        assert s["lesson"]["id"] == lesson["id"] and s["lesson"]["status"] == "running"
        assert s["t"] < 0.5
    d = envelope(a.post("/lessons/no-such-lesson/start"), 404)
    assert d[0]["field"] == "lesson_id" and "horizon" in d[0]["allowed"]
    # the last one, as fast as possible: it finishes and keeps its run
    a.post("/speed", {"mode": "fast"}).raise_for_status()
    s = a.wait_for(lambda s: s["lesson"]["done"], timeout=30)
    assert s["lesson"]["status"] == "finished" and s["lesson"]["progress"] == 1.0
    assert any("(live)" in run["label"] for run in s["runs"])
    for lesson in lessons[:3]:  # (the variants' rate limit: 6 a minute per client)
        r = _retry_429(lambda lesson=lesson: a.post(f"/lessons/{lesson['id']}/variants"))
        assert r.status_code == 200, (lesson["id"], r.text)
        body = r.json()
        assert body["check"]["ok"], (lesson["id"], body["check"])
        assert body["answer"] == lesson["answer"]
        assert len(body["runs"]) == len(lesson["variants"])
        run = a.get(f"/runs/{body['runs'][0]['id']}").json()
        assert run["check"]["ok"] and run["answer"] == lesson["answer"]
        lane = next(iter(run["lanes"].values()))
        assert len(lane["t"]) == len(lane["q"]) > 10 and len(lane["q"][0]) == 6


def test_runs_are_kept_and_served_for_replay(srv, sessions):
    a = sessions()
    a.post("/target", TARGET_A).raise_for_status()
    a.wait_for(lambda s: s["t"] - s["move_start_s"] > 0.5)
    r = a.post("/runs")
    assert r.status_code == 200, r.text
    run_id = r.json()["id"]
    assert r.json()["label"] and run_id in [run["id"] for run in a.state()["runs"]]
    run = a.get(f"/runs/{run_id}").json()
    lane = run["lanes"]["ampc"]
    assert len(lane["t"]) == len(lane["q"]) == len(lane["y"]) >= 10
    assert all(len(q) == 6 for q in lane["q"])
    assert lane["t"] == sorted(lane["t"]) and lane["t"][0] >= run["lanes"]["ampc"]["t"][0]
    assert lane["target"][1] == pytest.approx(-0.10)
    assert lane["q"][0] != lane["q"][-1]  # the arm moved during the run
    envelope(a.get("/runs/999"), 404)
    assert envelope(a.get("/runs/0"), 422)[0]["field"] == "run_id"
    # a race keeps all three lanes; a move too short is refused by name
    race = sessions(mode="race")
    race.wait_for(lambda s: s["t"] > 0.5)
    run = race.get(f"/runs/{race.post('/runs').json()['id']}").json()
    assert set(run["lanes"]) == {"lmpc", "ampc", "nmpc"}
    fresh = sessions()
    fresh.post("/pause").raise_for_status()
    fresh.post("/reset").raise_for_status()
    assert envelope(fresh.post("/runs"), 422)[0]["field"] == "runs"


def _short_run() -> Simulation:
    sim = Simulation(SimulationConfig(plant="ideal"))
    sim.run(0.5)
    return sim


def test_replay_upload_of_a_real_run_record_and_of_bad_ones(srv, sessions):
    a = sessions()
    good = to_json(make_run_record(_short_run()))
    r = a.post("/replay", raw=good)
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["samples"] == 50
    run = a.get(f"/runs/{body['id']}").json()
    lane = run["lanes"]["ampc"]
    assert len(lane["t"]) == len(lane["q"]) == 50 and lane["t"][-1] == pytest.approx(0.49)
    assert body["id"] in [run["id"] for run in a.state()["runs"]]
    bad = json.loads(good)
    bad["u"] = bad["u"][:-1]
    d = envelope(a.post("/replay", raw=json.dumps(bad)), 422)
    assert d[0]["field"] == "u", d
    d = envelope(a.post("/replay", raw="{nope"), 422)
    assert "JSON" in d[0]["msg"], d
    d = envelope(a.post("/replay", raw=json.dumps({"schema": "other/1"})), 422)
    assert d[0]["allowed"], d


# --------------------------------------------------------------------------- race, stream
def test_race_mode_has_three_lanes_and_a_table(srv, sessions):
    a = sessions(mode="race")
    a.post("/target", {"x": 0.35, "y": 0.10, "z": 0.40, "roll": 180, "pitch": 0, "yaw": 0})
    s = a.wait_for(lambda s: s["t"] - s["move_start_s"] > 1.2, timeout=20)
    assert s["mode"] == "race" and set(s["lanes"]) == {"lmpc", "ampc", "nmpc"}
    for name, lane in s["lanes"].items():
        assert lane["controller"] == name
        assert len(lane["q"]) == len(lane["qd"]) == len(lane["y"]) == len(lane["u"]) == 6
        assert set(lane["last_step"]["cost"]) == {"J_y", "J_u", "J_du", "J_eps"}
        assert {"mv_at_bound", "rate_at_bound", "slack"} <= set(lane["last_step"])
    assert abs(s["target"][0] - 0.35) < 1e-9
    rows = a.get("/table").json()["table"]
    assert rows and rows[0]["parameter"].startswith("Solution total time")
    assert {"lmpc", "ampc", "nmpc"} <= set(rows[0])
    r = a.post("/mode", {"mode": "nmpc"})
    assert r.status_code == 200, r.text
    s = a.state()
    assert list(s["lanes"]) == ["nmpc"] and s["mode"] == "nmpc" and s["controller"] == "nmpc"
    assert a.get("/table").json() == {"table": None}
    d = envelope(a.post("/mode", {"mode": "pid"}), 422)
    assert d[0]["field"] == "mode" and "race" in d[0]["allowed"]


@pytest.mark.parametrize("scoped", [False, True], ids=["unscoped", "scoped"])
def test_the_stream_sends_reset_samples_state_and_config(srv, sessions, scoped):
    scope = sessions() if scoped else srv.shared
    if not scoped:
        srv.standard()
    msgs = wait_for_stream(srv, scope.prefix, {"reset", "samples", "state", "config"})
    assert msgs[0]["type"] == "reset"
    kinds = {m["type"] for m in msgs}
    assert {"samples", "state", "config"} <= kinds, kinds
    state = next(m for m in msgs if m["type"] == "state")
    assert state["id"] == (scope.id if scoped else srv.state()["id"])
    assert state["role"] == "leader"
    samples = [m for m in msgs if m["type"] == "samples" and m["t"]]
    ts = [t for m in samples for t in m["t"]]
    assert ts and all(b > a for a, b in itertools.pairwise(ts))  # no repeats
    m = samples[-1]
    assert len(m["y"][0]) == 6 and len(m["u"][0]) == 6 and len(m["cost"][0]) == 4
    assert len(m["y"]) == len(m["t"]) == len(m["fallback"])
    if "lanes" in m:  # (one controller: its fields at the top level, lanes optional)
        assert set(m["lanes"]) == {"ampc"} and m["lanes"]["ampc"]["y"] == m["y"]
    config = next(m for m in msgs if m["type"] == "config")
    assert config["mpc"]["prediction_horizon"] == 5


def test_a_races_stream_has_three_lanes_and_its_table_and_a_follower_streams_too(srv, sessions):
    a = sessions(mode="race")
    a.wait_for(lambda s: s["t"] > 0.3)
    msgs = wait_for_stream(srv, a.prefix, {"samples", "state", "table"}, seconds=10)
    samples = [m for m in msgs if m["type"] == "samples" and m["t"]]
    assert samples and set(samples[-1]["lanes"]) == {"lmpc", "ampc", "nmpc"}
    for lane in samples[-1]["lanes"].values():
        assert len(lane["y"]) == len(samples[-1]["t"])
        assert set(lane) >= {"y", "target", "u", "cost", "solve_time_s", "fallback"}
        assert lane["target"] == samples[-1]["lanes"]["lmpc"]["target"]  # one target
    assert samples[-1]["y"] == samples[-1]["lanes"]["lmpc"]["y"]  # the primary lane's
    ys = {name: lane["y"][-1] for name, lane in samples[-1]["lanes"].items()}
    assert len({tuple(y) for y in ys.values()}) == 3  # three controllers, three arms
    table = [m for m in msgs if m["type"] == "table"]
    assert table, {m["type"] for m in msgs}
    msgs = wait_for_stream(srv, a.follower().prefix, {"samples", "state"})
    state = next(m for m in msgs if m["type"] == "state")
    # the id is the write key: neither the follower's stream nor its state route gives it
    assert state["role"] == "follower" and state["id"] is None
    assert a.id not in json.dumps(msgs)
    r = srv.get(a.follower().prefix + "/state")
    assert r.status_code == 200 and r.json()["id"] is None and a.id not in r.text


# --------------------------------------------------------------------------- guards
def test_host_and_origin_are_checked_on_the_scoped_and_unscoped_routes(srv, sessions):
    a = sessions()
    for prefix in ("/api", a.prefix):
        r = srv.get(prefix + "/state", headers={"Host": "evil.example"})
        assert r.status_code == 400, (prefix, r.status_code)
        r = srv.post(prefix + "/pause", headers={"Origin": "http://evil.example"})
        d = envelope(r, 403)
        assert "Origin" in d[0]["msg"], d
        url = srv.base.replace("http://", "ws://") + prefix + "/stream"
        assert ws_handshake_status(url, origin="http://evil.example") == 403
        assert ws_handshake_status(url, origin=srv.base) == 101
    assert not a.state()["paused"] and not srv.state()["paused"]
    r = srv.post(a.prefix + "/pause", headers={"Origin": srv.base})  # the page's own origin
    assert r.status_code == 200 and r.json()["paused"]


def test_every_answer_is_strict_json_without_nan(srv, sessions):
    a = sessions(mode="race")
    a.wait_for(lambda s: s["t"] > 0.3)
    for path in ("/state", "/config", "/table", "/compare", "/scene"):
        for prefix in ("/api", a.prefix, a.follower().prefix):
            r = srv.get(prefix + path)
            assert r.status_code == 200, (prefix, path, r.text)
            strict_json(r.text)
    for path in ("/api/server", "/api/info", "/api/lessons", "/api/health", "/openapi.json"):
        strict_json(srv.get(path).text)
    s = a.state()
    assert math.isfinite(s["t"]) and all(math.isfinite(v) for v in s["q"])
