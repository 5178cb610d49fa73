"""The Tune panel's API (app/tuning.py) on a real server of this module's own (no 3D view):
a small study on the session's current move runs in a worker process, its progress and
trials are read while it runs, a trial applied changes the live configuration to exactly that
trial's settings; a follower reads but gets 403 on every write; bad budgets are 422 naming
the field; one running study per session and MAX_STUDIES per server (409); a study is stopped
and its storage removed when its session closes."""

from __future__ import annotations

import itertools
import tempfile
import time
from pathlib import Path

import psutil
import pytest
from helpers import client_from, details, envelope, running_server, server_errors
from mpclab.app.tuning import MAX_STUDIES, STUDY_RATE
from mpclab.core.tune import setting_target

TRIALS = 6
SHORT_S = 3.0  # s simulated per move: a trial takes well under a second here
LONG = {"moves": "standard,random:3", "trials": 200, "duration_s": 30.0}  # minutes of work


@pytest.fixture(scope="module")
def tune_server(tmp_path_factory):
    with running_server(tmp_path_factory.mktemp("mpclab-tune"), viser=False) as server:
        yield server


ADDRESSES = (f"127.0.0.{n}" for n in itertools.count(10))  # starting studies is rate-limited


@pytest.fixture
def own(tune_server):
    """A session of its own, its routes from a loopback address of its own (the start of a
    study is rate-limited per client)."""
    scope = tune_server.new_session()
    http = client_from(tune_server.base, next(ADDRESSES))
    try:
        yield scope.via(http)
    finally:
        scope.close()
        http.close()


def study_until(scope, predicate, timeout_s: float = 240.0) -> dict:
    """GET .../study until predicate(study) holds; the last answer."""
    deadline = time.monotonic() + timeout_s
    while True:
        r = scope.get("/study")
        assert r.status_code == 200, r.text
        study = r.json()
        if predicate(study) or time.monotonic() > deadline:
            return study
        time.sleep(0.3)


def stop_all(*scopes) -> None:
    for s in scopes:
        s.request("DELETE", "/study")


def study_children(server) -> set[int]:
    """The server's study processes (spawned children that are no pool worker: a pool
    worker's parent is the server too, so tell them apart by their command line)."""
    me = psutil.Process(server.process.pid)
    out = set()
    for child in me.children(recursive=False):
        try:
            cmd = " ".join(child.cmdline())
        except psutil.Error:
            continue
        if "spawn_main" in cmd and child.is_running() and child.status() != "zombie":
            out.add(child.pid)
    return out


def test_a_study_runs_its_trials_and_a_picked_trial_is_applied_live(own):
    r = own.post("/study", {"moves": "current", "trials": TRIALS, "duration_s": SHORT_S})
    assert r.status_code == 202, r.text
    started = r.json()
    assert started["moves"] == "current" and started["trials"] == TRIALS
    assert started["move"][0]["name"] == "current"
    assert started["progress"]["target"] == TRIALS
    assert started["progress"]["status"] in ("running", "done")
    # progress while it runs: a count that only grows, up to the budget
    seen = []
    study = study_until(
        own, lambda s: seen.append(s["progress"]["ran"]) or s["progress"]["status"] != "running"
    )
    assert seen == sorted(seen), seen
    assert study["progress"]["status"] == "done", study["progress"]
    assert study["progress"]["ran"] == TRIALS
    assert len(study["trials"]) == TRIALS
    assert study["objectives"][:2] == ["overshoot_pct", "rise_time_s"]
    numbers = {t["number"] for t in study["trials"]}
    assert set(study["front"]) <= numbers
    complete = [t for t in study["trials"] if t["values"] is not None]
    assert complete, study["trials"]
    for t in complete:
        assert len(t["values"]) == 4 and t["values"][0] >= 0 and t["values"][1] > 0
        assert isinstance(t["feasible"], bool) and t["params"]
    # the trial to apply: the picked one (the knee of the feasible front) when there is one
    pick = study["picked"] if study["picked"] is not None else complete[-1]["number"]
    trial = next(t for t in complete if t["number"] == pick)
    before = own.config()
    r = own.post("/study/apply", {"trial": pick})
    assert r.status_code == 200, r.text
    applied = r.json()
    assert applied["trial"] == pick
    after = own.config()
    assert after["mpc"] == applied["config"]["mpc"]
    changed = False
    for name, value in trial["params"].items():
        fieldname, idx = setting_target(name)
        live = after["mpc"][fieldname]
        got = [live] if idx is None else [live[i] for i in idx]
        old = (
            [before["mpc"][fieldname]]
            if idx is None
            else [before["mpc"][fieldname][i] for i in idx]
        )
        for g in got:
            assert g == pytest.approx(value, rel=1e-9), (name, g, value)
        changed |= any(o != pytest.approx(value, rel=1e-9) for o in old)
    assert changed, "the trial's settings were those the session had already"
    assert after["mpc"]["control_horizon"] <= after["mpc"]["prediction_horizon"]
    # the arm goes on live with them
    t0 = own.state()["t"]
    assert own.wait_for(lambda s: s["t"] > t0 + 0.2)["t"] > t0 + 0.2
    # a trial the study does not have
    assert "trial" in details(own.post("/study/apply", {"trial": 9999}))
    # stopping a finished study: nothing to stop, the trials stay
    r = own.request("DELETE", "/study")
    assert r.status_code == 200 and r.json()["progress"]["status"] == "done"


def test_a_follower_reads_the_study_and_may_not_start_apply_or_stop_it(own):
    follower = own.follower()
    for method, path, body in (
        ("POST", "/study", {"trials": 2, "duration_s": SHORT_S}),
        ("POST", "/study/apply", {"trial": 0}),
        ("DELETE", "/study", None),
    ):
        r = follower.request(method, path, **({"json": body} if body is not None else {}))
        assert envelope(r, 403)[0]["field"] == "session", (method, path)
    assert follower.get("/study").json()["progress"]["status"] == "none"  # none started yet
    r = own.post("/study", LONG)
    assert r.status_code == 202, r.text
    try:
        assert follower.get("/study").status_code == 200
        assert envelope(follower.request("DELETE", "/study"), 403)[0]["field"] == "session"
        assert own.get("/study").json()["progress"]["status"] in ("starting", "running")
    finally:
        stop_all(own)


@pytest.mark.parametrize(
    "body, field",
    [
        ({"trials": 0}, "trials"),
        ({"trials": -3}, "trials"),
        ({"trials": 201}, "trials"),
        ({"trials": 10**9}, "trials"),
        ({"trials": "40"}, "trials"),
        ({"trials": 2.5}, "trials"),
        ({"trials": True}, "trials"),
        ({"trials": None}, "trials"),
        ({"duration_s": 0.5}, "duration_s"),
        ({"duration_s": 31}, "duration_s"),
        ({"moves": "random:99"}, "moves"),
        ({"moves": "random:0"}, "moves"),
        ({"moves": "everything"}, "moves"),
        ({"moves": "random:12,random:12"}, "moves"),
        ({"moves": "standard,standard"}, "moves"),
        ({"sampler": "grid"}, "sampler"),
        ({"budget": 40}, "budget"),
    ],
)
def test_a_bad_study_is_422_naming_the_field_and_starts_nothing(own, body, field):
    d = details(own.post("/study", body))
    assert field in d, d
    assert d[field]["msg"]
    if field in ("trials", "duration_s", "moves"):
        assert d[field]["allowed"], d[field]
    assert own.get("/study").json()["progress"]["status"] == "none"


def test_the_trial_budget_allowed_is_said_in_the_envelope(own):
    d = details(own.post("/study", {"trials": 0}))
    assert "[1, 200]" in d["trials"]["allowed"], d


def test_one_running_study_per_session_and_a_few_per_server(tune_server, own):
    others = [tune_server.new_session() for _ in range(MAX_STUDIES)]
    try:
        r = own.post("/study", LONG)
        assert r.status_code == 202, r.text
        again = envelope(own.post("/study", {"trials": 2, "duration_s": SHORT_S}), 409)
        assert again[0]["field"] == "study" and "still running" in again[0]["msg"]
        # the server's cap: MAX_STUDIES run, the next session waits
        for s in others[: MAX_STUDIES - 1]:
            assert s.post("/study", LONG).status_code == 202
        full = envelope(others[-1].post("/study", LONG), 409)
        assert f"at most {MAX_STUDIES}" in full[0]["msg"], full
        # stopped: the session may start another
        r = own.request("DELETE", "/study")
        assert r.status_code == 200 and r.json()["progress"]["status"] == "stopped"
        kept = own.get("/study").json()
        assert kept["progress"]["status"] == "stopped"
        r = others[-1].post("/study", {"moves": "standard", "trials": 2, "duration_s": SHORT_S})
        assert r.status_code == 202, r.text
    finally:
        stop_all(own, *others)
        for s in others:
            s.close()


def test_a_closed_session_takes_its_study_and_its_storage_along(tune_server):
    scope = tune_server.new_session()
    folders = set(Path(tempfile.gettempdir()).glob("mpclab-study-*"))
    before = study_children(tune_server)
    r = scope.post("/study", LONG)
    assert r.status_code == 202, r.text
    study_until(scope, lambda s: s["progress"]["ran"] >= 1, timeout_s=120)
    mine = set(Path(tempfile.gettempdir()).glob("mpclab-study-*")) - folders
    assert len(mine) == 1, mine
    running = study_children(tune_server) - before
    assert running, "no study process"
    scope.close()
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline and (
        any(p.exists() for p in mine) or running & study_children(tune_server)
    ):
        time.sleep(0.3)
    assert not any(p.exists() for p in mine), mine
    assert not running & study_children(tune_server)


def test_the_study_routes_are_in_the_openapi_schema_with_summaries(tune_server):
    paths = tune_server.get("/openapi.json").json()["paths"]
    for prefix in ("/api", "/api/sessions/{key}"):
        ops = paths[f"{prefix}/study"]
        assert {"post", "get", "delete"} <= set(ops), ops.keys()
        assert "post" in paths[f"{prefix}/study/apply"]
        for op in (*ops.values(), paths[f"{prefix}/study/apply"]["post"]):
            assert op["summary"], op


def test_the_tuning_lesson_starts_live_and_its_move_can_be_tuned(own, tune_server):
    lessons = {item["id"]: item for item in tune_server.get("/api/lessons").json()}
    lesson = lessons["tuning"]
    assert "Tune" in lesson["text"] and lesson["question"].endswith("?")
    assert [v["label"] for v in lesson["variants"]] == ["paper's preset", "a study's pick"]
    r = own.post("/lessons/tuning/start")
    assert r.status_code == 200, r.text
    r = own.post("/study", {"moves": "current", "trials": 3, "duration_s": SHORT_S})
    assert r.status_code == 202, r.text
    move = r.json()["move"][0]
    assert move["target_m_deg"][:3] == pytest.approx(lesson["targets"][0]["pose_m_deg"][:3])
    study = study_until(own, lambda s: s["progress"]["status"] != "running")
    assert study["progress"]["status"] == "done" and len(study["trials"]) == 3


def test_the_server_log_holds_no_error(tune_server):
    assert server_errors(tune_server.log_text()) == []


def test_starting_studies_is_rate_limited_per_client_and_refusals_cost_nothing(own):
    """Past STUDY_RATE started studies a client gets 429 with the retry time; requests the
    route refuses (422, 409) are not counted."""
    limit = int(STUDY_RATE.split("/")[0])
    tiny = {"moves": "standard", "trials": 1, "duration_s": 1.0}
    for _ in range(limit + 2):  # refused: not counted
        details(own.post("/study", {"trials": 0}))
    for n in range(limit):
        r = own.post("/study", tiny)
        assert r.status_code == 202, (n, r.text)
        if n < limit - 1:  # (the last start spends the quota: a 429 comes before the 409)
            assert envelope(own.post("/study", tiny), 409)  # one per session: not counted
        stop_all(own)
    fields = envelope(own.post("/study", tiny), 429)
    assert "too many study requests" in fields[0]["msg"] and "retry in" in fields[0]["msg"]


def test_a_new_study_that_cannot_start_leaves_the_finished_one_it_was_to_replace():
    """A session's finished study is replaced only once the new one has started: a start
    that fails (its worker late, no process) leaves the finished one, its trials on disk and
    shown; a start that succeeds removes it. The study's process is stood in for (finished)."""
    from types import SimpleNamespace

    from mpclab.app.sessions import Session
    from mpclab.app.tuning import Studies

    session = Session("st-id", "st-follow", mode="lmpc")
    studies = Studies(SimpleNamespace(sessions=lambda: [session]))
    finished = SimpleNamespace(process=SimpleNamespace(is_alive=lambda: False, pid=None))

    def spec_of(folder, name):
        return SimpleNamespace(folder=folder, name=name, trials=10), {"study": name}

    try:
        first = studies.reserve(session, spec_of)
        first.handle = finished
        studies.started(first)
        (first.folder / "journal").write_text("the first study's trials")
        second = studies.reserve(session, spec_of)
        assert studies.of(session) is second and (first.folder / "journal").exists()
        studies.forget(second)  # its start failed
        assert studies.of(session) is first and (first.folder / "journal").exists()
        assert not second.folder.exists()
        third = studies.reserve(session, spec_of)
        third.handle = finished
        studies.started(third)
        assert studies.of(session) is third and not first.folder.exists()
    finally:
        studies.stop()
    assert not third.folder.exists()
