"""The classroom API against a real server (``python -m mpclab.app.server`` on loopback): sessions
stay independent, the cap answers 503, followers read but cannot write, the race has three
lanes on one target, every lesson's variants run, replay uploads are validated."""

from __future__ import annotations

import json
import time

import pytest
from helpers import running_server
from mpclab.app.classroom import ClassroomManager
from mpclab.core.report import make_run_record, to_json
from mpclab.core.simulation import Simulation, SimulationConfig

MAX_SESSIONS = 4


@pytest.fixture(scope="module")
def srv(tmp_path_factory):
    env = {"MPCLAB_MAX_SESSIONS": str(MAX_SESSIONS)}
    with running_server(tmp_path_factory.mktemp("classroom-api"), env) as server:
        yield server


@pytest.fixture
def sessions(srv):
    """Makes sessions and closes them after the test."""
    made = []

    def make():
        r = srv.post("/api/classroom/sessions")
        assert r.status_code == 201, r.text
        made.append(r.json())
        return r.json()

    yield make
    for s in made:
        srv.client.delete(f"/api/classroom/sessions/{s['id']}")


def state(srv, key, **params):
    r = srv.get(f"/api/classroom/sessions/{key}/state", params=params)
    assert r.status_code == 200, r.text
    return r.json()


def wait_state(srv, key, pred, timeout=20.0):
    deadline = time.monotonic() + timeout
    s = state(srv, key)
    while not pred(s) and time.monotonic() < deadline:
        time.sleep(0.2)
        s = state(srv, key)
    return s


def test_two_sessions_stay_independent(srv, sessions):
    a, b = sessions(), sessions()
    assert a["id"] != b["id"] and a["follow_token"] != b["follow_token"]
    r = srv.post(
        f"/api/classroom/sessions/{a['id']}/target",
        {"x": 0.30, "y": -0.10, "z": 0.45, "roll": 180, "pitch": 0, "yaw": 90},
    )
    assert r.status_code == 200, r.text
    srv.post(f"/api/classroom/sessions/{b['id']}/pause").raise_for_status()
    sa = wait_state(srv, a["id"], lambda s: s["t"] > 0.5)
    sb = state(srv, b["id"])
    assert abs(sa["target_m_deg"][1] + 0.10) < 1e-9
    assert abs(sb["target_m_deg"][1] - 0.20) < 1e-9  # the standard target, untouched
    assert sb["paused"] and not sa["paused"]
    t_b = sb["t"]
    time.sleep(0.5)
    assert state(srv, b["id"])["t"] == t_b  # b stays paused while a runs
    assert state(srv, a["id"])["t"] > sa["t"]


def test_the_race_has_three_lanes_on_one_target(srv, sessions):
    a = sessions()
    srv.post(
        f"/api/classroom/sessions/{a['id']}/target",
        {"x": 0.35, "y": 0.10, "z": 0.40, "roll": 180, "pitch": 0, "yaw": 0},
    ).raise_for_status()
    s = wait_state(srv, a["id"], lambda s: len(s["samples"]) > 5 and s["t"] > 1.0)
    assert s["lanes"] == ["lmpc", "ampc", "nmpc"]
    assert set(s["arms"]) == {"lmpc", "ampc", "nmpc"}
    for arm in s["arms"].values():
        assert len(arm["points"]) == 8  # base, six joints, tool
        assert set(arm["cost"]) == {"J_y", "J_u", "J_du", "J_eps"}
        assert {"mv_at_bound", "rate_at_bound", "slack"} <= set(arm)
    assert s["samples"][-1]["lanes"].keys() == {"lmpc", "ampc", "nmpc"}
    assert abs(s["target_m_deg"][0] - 0.35) < 1e-9
    time.sleep(1.2)
    s = state(srv, a["id"], table=True)
    rows = s["table"]
    assert rows and rows[0]["parameter"].startswith("Solution total time")
    assert {"lmpc", "ampc", "nmpc"} <= set(rows[0])
    # a single-controller session
    r = srv.post(f"/api/classroom/sessions/{a['id']}/mode", {"mode": "nmpc"})
    assert r.status_code == 200, r.text
    assert state(srv, a["id"])["lanes"] == ["nmpc"]
    assert srv.post(f"/api/classroom/sessions/{a['id']}/mode", {"mode": "pid"}).status_code == 422


def test_a_target_out_of_bounds_is_422_and_changes_nothing(srv, sessions):
    a = sessions()
    r = srv.post(f"/api/classroom/sessions/{a['id']}/target", {"x": 2.0, "y": 0.0, "z": 0.4})
    assert r.status_code == 422
    json.loads(r.text)
    assert abs(state(srv, a["id"])["target_m_deg"][0] - 0.40) < 1e-9


def test_a_follower_reads_and_gets_403_on_writes(srv, sessions):
    a = sessions()
    tok = a["follow_token"]
    info = srv.get(f"/api/classroom/sessions/{tok}").json()
    assert info["role"] == "follower" and "id" not in info and "follow_token" not in info
    srv.post(
        f"/api/classroom/sessions/{a['id']}/target",
        {"x": 0.30, "y": 0.05, "z": 0.50, "roll": 180, "pitch": 0, "yaw": 0},
    ).raise_for_status()
    s = state(srv, tok)
    assert s["role"] == "follower"
    assert abs(s["target_m_deg"][2] - 0.50) < 1e-9  # the leader's target
    writes = [
        ("post", "/target", {"x": 0.3, "y": 0.0, "z": 0.3}),
        ("post", "/mode", {"mode": "ampc"}),
        ("post", "/pause", None),
        ("post", "/resume", None),
        ("post", "/reset", None),
        ("post", "/runs", None),
        ("post", "/lessons/horizon/start", None),
        ("post", "/replay", {}),
        ("delete", "", None),
    ]
    for method, path, body in writes:
        url = f"/api/classroom/sessions/{tok}{path}"
        r = srv.client.request(method, url, json=body)
        assert r.status_code == 403, (path, r.status_code, r.text)
    assert abs(state(srv, a["id"])["target_m_deg"][2] - 0.50) < 1e-9
    assert srv.get("/api/classroom/sessions/nope/state").status_code == 404


def test_the_cap_answers_503_with_a_message(srv, sessions):
    info = srv.get("/api/classroom").json()
    assert info["max_sessions"] == MAX_SESSIONS
    for _ in range(MAX_SESSIONS - info["sessions"]):
        sessions()
    r = srv.post("/api/classroom/sessions")
    assert r.status_code == 503
    assert "full" in r.json()["detail"]


def test_closing_a_session_frees_a_place(srv, sessions):
    a = sessions()
    n = srv.get("/api/classroom").json()["sessions"]
    assert srv.client.delete(f"/api/classroom/sessions/{a['id']}").status_code == 200
    assert srv.get("/api/classroom").json()["sessions"] == n - 1
    assert srv.get(f"/api/classroom/sessions/{a['id']}/state").status_code == 404


def test_every_lesson_runs_its_variants_and_checks(srv, sessions):
    a = sessions()
    lessons = srv.get("/api/classroom/lessons").json()
    assert len(lessons) == 6
    for lesson in lessons:
        assert lesson["text"] and lesson["question"] and lesson["variants"]
        r = srv.post(f"/api/classroom/sessions/{a['id']}/lessons/{lesson['id']}/start")
        assert r.status_code == 200, r.text
        url = f"/api/classroom/sessions/{a['id']}/lessons/{lesson['id']}/variants"
        r = srv.post(url)
        while r.status_code == 429:  # the server's rate limit on costly calls: wait as told
            time.sleep(float(r.headers.get("Retry-After", 5)))
            r = srv.post(url)
        assert r.status_code == 200, (lesson["id"], r.text)
        body = r.json()
        assert body["check"]["ok"], (lesson["id"], body["check"])
        assert body["answer"] == lesson["answer"]
        run = srv.get(f"/api/classroom/sessions/{a['id']}/runs/{body['run_id']}").json()
        assert set(run["lanes"]) == {v["label"] for v in lesson["variants"]}
    s = state(srv, a["id"])
    assert s["lesson"] is not None


def test_replay_upload_good_and_bad(srv, sessions):
    a = sessions()
    sim = Simulation(SimulationConfig(plant="ideal"))
    sim.run(0.5)
    good = to_json(make_run_record(sim))
    r = srv.post(f"/api/classroom/sessions/{a['id']}/replay", raw=good)
    assert r.status_code == 200, r.text
    run = srv.get(f"/api/classroom/sessions/{a['id']}/runs/{r.json()['id']}").json()
    lane = run["lanes"]["ampc"]
    assert len(lane["t"]) == len(lane["points"]) > 10
    bad = json.loads(good)
    bad["u"] = bad["u"][:-1]
    r = srv.post(f"/api/classroom/sessions/{a['id']}/replay", raw=json.dumps(bad))
    assert r.status_code == 422
    assert r.json()["detail"][0]["field"] == "u"
    r = srv.post(f"/api/classroom/sessions/{a['id']}/replay", raw="{nope")
    assert r.status_code == 422 and "not JSON" in r.json()["detail"][0]["msg"]


def test_a_finished_move_is_a_replayable_run(srv, sessions):
    a = sessions()
    time.sleep(0.6)
    srv.post(
        f"/api/classroom/sessions/{a['id']}/target", {"x": 0.3, "y": 0.1, "z": 0.4}
    ).raise_for_status()
    runs = state(srv, a["id"])["runs"]
    assert runs, "the move before the new target is kept as a run"
    run = srv.get(f"/api/classroom/sessions/{a['id']}/runs/{runs[-1]['id']}").json()
    assert set(run["lanes"]) == {"lmpc", "ampc", "nmpc"}
    pts = run["lanes"]["ampc"]["points"]
    assert pts[0] != pts[-1]  # the arm moved during the run


def test_idle_sessions_are_paused_then_reclaimed():
    mgr = ClassroomManager(max_sessions=2, idle_pause_s=0.3, idle_reap_s=0.8)
    try:
        s = mgr.create()
        mgr.create()
        time.sleep(0.4)
        mgr.reap()
        assert s.idle_paused
        mgr.lookup(s.id)  # a request wakes it
        assert not s.idle_paused
        time.sleep(0.9)
        mgr.reap()
        assert not mgr.sessions and mgr.reaped == 2
    finally:
        mgr.stop()


def test_the_live_table_equals_the_one_from_the_full_run_records():
    """The live Table 3 is computed from a copy of the current move taken under the
    session's lock (so the loop never waits for the metrics): it must equal Table 3 of the
    full run records of the same samples."""
    from mpclab.app.session import clean_json

    mgr = ClassroomManager(max_sessions=1)
    try:
        s = mgr.create()
        time.sleep(1.0)
        s.set_target([0.35, -0.1, 0.45, 3.0, 0.2, -2.8])  # a second move: metrics from here
        time.sleep(1.5)
        s.set_paused(True)
        time.sleep(0.2)
        s._table = None
        live = s.table()
        with s.lock:
            reference = clean_json(s.race.table())
        assert live is not None and len(live) == 13
        assert json.dumps(live, sort_keys=True) == json.dumps(reference, sort_keys=True)
    finally:
        mgr.stop()
