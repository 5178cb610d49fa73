"""The session engine without a server (app/sessions.py): the one scheduler, seats, lookup,
idle pause and reaping, races, rejected changes touching nothing, bounded recorders whose
current-move metrics equal those of an untrimmed twin, records built off the lock."""

from __future__ import annotations

import gc
import json
import math
import threading
import time
from dataclasses import replace

import numpy as np
import pytest
from mpclab.app import sessions as sessions_module
from mpclab.app.api import ConfigIn, merged_config
from mpclab.app.errors import ApiError
from mpclab.app.security import is_loopback_name as is_loopback
from mpclab.app.sessions import (
    RESYNC_S,
    MoveBuffer,
    Scheduler,
    SeatsFull,
    Session,
    SessionManager,
    clean_json,
)
from mpclab.core.controllers import CONTROLLER_NAMES, MPCConfig
from mpclab.core.errors import ConfigError
from mpclab.core.metrics import STABILITY_WINDOW_S
from mpclab.core.report import make_run_record, table3_rows
from mpclab.core.robot import Robot, default_model
from mpclab.core.simulation import RecordView, Simulation, SimulationConfig

T = 0.01  # s: the live sample time
MOVE = [0.42, 0.1, 0.45, math.pi, 0.0, math.radians(120)]  # m, rad


def new_session(mode: str = "ampc", name: str = "s", **kw) -> Session:
    return Session(f"{name}-id", f"{name}-follow", mode=mode, **kw)


def fingerprint(s: Session) -> dict:
    """What a rejected change must leave as it was."""
    with s.lock:
        return {
            "mode": s.mode,
            "lanes": list(s.lanes),
            "lane_objects": [id(lane) for lane in s.lanes.values()],
            "configs": [lane.sim.config for lane in s.lanes.values()],
            "controllers": [id(lane.sim.controller) for lane in s.lanes.values()],
            "targets": [lane.sim.target.tolist() for lane in s.lanes.values()],
            "start_q": [lane.sim.start_q.tolist() for lane in s.lanes.values()],
            "t": [lane.sim.t for lane in s.lanes.values()],
            "epoch": s.epoch,
            "config_version": s.config_version,
            "paused": s.paused,
            "speed": s.speed,
            "stream": len(s._stream),
            "steps": s.loop.steps,
        }


# --------------------------------------------------------------------------- scheduler
def test_the_scheduler_steps_every_session_and_counts_per_session_and_for_the_server():
    sched = Scheduler()
    sessions = [new_session(name=f"s{i}") for i in range(3)]
    for s in sessions:
        sched.add(s)
    sched.start()
    try:
        time.sleep(1.0)
    finally:
        sched.stop()
    for s in sessions:
        # one loop, each session on its own 100 Hz schedule: about 100 steps in 1 s
        assert 40 <= s.loop.steps <= 110, s.loop
        assert s.loop.steps == s.primary.sim.steps == s.seq  # every step counted once
        assert s.loop.late_steps <= s.loop.steps
    assert sched.stats.steps == sum(s.loop.steps for s in sessions)
    assert sched.stats.late_steps == sum(s.loop.late_steps for s in sessions)
    assert sched.stats.resyncs == sum(s.loop.resyncs for s in sessions)
    assert sched._thread is None  # stopped


def test_a_session_whose_step_raises_is_stopped_in_words_and_the_others_keep_their_schedule():
    """A fault injected in one session's step: that session is paused with the reason (the
    page and the teacher's list say it), the server counts it, the other session's turns go
    on, and Reset starts the broken one again. Real time and "fast" alike."""
    sched = Scheduler()
    broken, ok = new_session(name="broken"), new_session(name="ok")
    sched.add(broken)
    sched.add(ok)

    def fail():
        raise RuntimeError("injected: evaluation failed")

    for speed in ("realtime", "fast"):
        broken.set_speed(speed)
        broken.primary.step = fail  # the lane's step, as a solver or CasADi error raises
        before = ok.loop.steps
        for _ in range(5):
            sched.turn()  # never raises
            ok.t0 -= T  # the next step of the good session is due
        assert broken.paused and broken.fault is not None, speed
        assert "RuntimeError: injected" in broken.fault and "Reset" in broken.fault
        assert broken.snapshot()["fault"] == broken.fault
        assert broken.summary()["fault"] == broken.fault  # the teacher's row
        assert ok.loop.steps >= before + 4 and ok.fault is None and not ok.paused
        steps = broken.loop.steps
        sched.turn()
        assert broken.loop.steps == steps  # paused: not stepped again
        with pytest.raises(ConfigError, match="cannot resume"):  # Resume: it would raise again
            broken.set_paused(False)
        assert broken.paused and broken.fault is not None
        del broken.primary.step
        broken.reset()
        assert broken.fault is None and not broken.paused
        sched.turn()
        assert broken.loop.steps >= 1 and broken.fault is None
    assert sched.stats.faults == 2


def test_a_kept_run_holds_arrays_of_its_own_not_views_of_the_recorders_columns():
    """A run is bounded by its own samples: a view of the recorder kept its whole column
    buffer alive (the recorder grows by doubling and compacts: up to 65 536 rows)."""
    s = new_session(mode="lmpc")
    s.step_now(300)
    s.set_target(np.array([0.40, 0.10, 0.45, math.pi, 0.0, 2.6]))
    s.step_now(150)
    run = s.save_run()
    assert run is not None
    lane = run["lanes"]["lmpc"]
    rec = s.primary.sim.recorder
    n = len(lane["t"])
    assert 140 <= n <= 160  # the current move
    for key, arr in lane.items():
        assert arr.base is None and arr.flags.owndata, key  # its own memory
        for column in (rec.t, rec.q, rec.y, rec.target):
            assert not np.shares_memory(arr, column), key
    assert lane["q"].nbytes == n * 6 * 8 and lane["target"].shape == (6,)


def test_a_late_step_is_counted_and_a_slip_past_resync_s_reanchors_instead_of_a_burst():
    sched = Scheduler()
    s, other = new_session(name="late"), new_session(name="on-time")
    sched.add(s)
    sched.add(other)
    sched.turn()  # both anchored now and stepped once
    assert s.loop.steps == 1 and s.loop.late_steps == 0 and s.k == 1
    # step 1 was due 4 periods ago: late, but not past RESYNC_S
    s.t0 = time.perf_counter() - 5 * T
    sched.turn()
    assert s.loop.steps == 2 and s.loop.late_steps == 1 and s.loop.resyncs == 0
    assert s.loop.max_lag_s >= 4 * T
    assert sched.stats.late_steps == 1 + other.loop.late_steps
    # a slip of many RESYNC_S: one resync, one step on the new schedule, no catch-up burst
    s.t0 = time.perf_counter() - 10 * RESYNC_S
    sched.turn()
    assert s.loop.resyncs == 1 and sched.stats.resyncs == 1
    assert s.loop.steps == 3 and s.loop.late_steps == 1  # the resynced step is on time
    assert s.loop.max_lag_s < RESYNC_S
    assert time.perf_counter() - s.t0 < 0.5  # re-anchored at the turn
    sched.turn()  # the next step of the new schedule is not due yet
    assert s.loop.steps == 3
    assert other.loop.resyncs == 0
    assert sched.stats.steps == s.loop.steps + other.loop.steps


def test_a_session_held_by_a_lock_is_skipped_and_the_others_keep_stepping():
    sched = Scheduler()
    held, other = new_session(name="held"), new_session(name="other")
    sched.add(held)
    sched.add(other)
    sched.turn()
    got, release = threading.Event(), threading.Event()

    def hold():  # a handler applying a change, in another thread
        with held.lock:
            got.set()
            release.wait(10)

    thread = threading.Thread(target=hold)
    thread.start()
    assert got.wait(5)
    worst = 0.0
    try:
        end = time.perf_counter() + 0.4
        while time.perf_counter() < end:
            w0 = time.perf_counter()
            delay = sched.turn()
            worst = max(worst, time.perf_counter() - w0)
            time.sleep(min(delay, T))
    finally:
        release.set()
        thread.join(5)
    assert held.loop.steps == 1  # skipped, not waited for
    assert other.loop.steps >= 15, other.loop  # ~40 in 0.4 s
    assert worst < 0.1, worst  # no turn waited for the held lock
    sched.turn()
    assert held.loop.steps == 2  # once free it goes on


def test_a_loop_behind_real_time_still_lets_the_gates_other_users_in(monkeypatch):
    """Turns longer than the period (three sessions of 5 ms steps, held GIL, in a 10 ms
    period: the next turn is always due at once) must not shut out the gate's other users:
    a stream's tick on the event loop and the metrics. With a plain lock, the loop took it
    back before a waiter woke, and a waiter asking every 10 ms got it twice in 3 s (a
    40-seat soak's event loop froze in a stream's tick until the clients gave up)."""
    sched = Scheduler()
    for name in "abc":
        sched.add(new_session(name=name))

    def slow_step(self):  # the fault: a step that takes half the period, GIL held
        end = time.perf_counter() + 0.005
        while time.perf_counter() < end:
            pass

    monkeypatch.setattr(Session, "step", slow_step)
    sched.start()
    try:
        deadline = time.monotonic() + 10
        while sched.stats.steps < 30 and time.monotonic() < deadline:
            time.sleep(0.01)
        got = 0
        for _ in range(20):
            if sched.gate.acquire(timeout=1.0):
                got += 1
                sched.gate.release()
            time.sleep(0.01)
        behind = sched.stats.late_steps
    finally:
        sched.stop()
    assert behind > 0, sched.stats  # the loop was behind real time, as meant
    assert got == 20, got  # every ask answered within a second (before: within none)
    assert sched.gate.waiting == 0


def test_paused_and_idle_paused_sessions_are_not_stepped_and_resume_without_a_resync():
    sched = Scheduler()
    paused, idle, live = (new_session(name=n) for n in ("paused", "idle", "live"))
    for s in (paused, idle, live):
        sched.add(s)
    sched.turn()
    paused.set_paused(True)
    idle.idle_paused = True
    end = time.perf_counter() + 0.15
    while time.perf_counter() < end:
        time.sleep(min(sched.turn(), T))
    assert paused.loop.steps == 1 and idle.loop.steps == 1
    assert paused.primary.sim.steps == 1 and idle.primary.sim.steps == 1
    assert live.loop.steps >= 5
    # paused for long (its old schedule far behind): resuming starts a new schedule
    paused.t0 = idle.t0 = time.perf_counter() - 100.0
    paused.set_paused(False)
    idle.touch()
    assert paused.live and idle.live
    sched.turn()
    for s in (paused, idle):
        assert s.loop.steps == 2 and s.loop.resyncs == 0 and s.loop.late_steps == 0, s.loop
    assert sched.stats.resyncs == 0


def test_a_fast_session_runs_ahead_of_real_time_and_a_realtime_one_does_not():
    sched = Scheduler()
    fast, slow = new_session(name="fast"), new_session(name="slow")
    fast.set_speed("fast")
    sched.add(fast)
    sched.add(slow)
    end = time.perf_counter() + 0.3
    while time.perf_counter() < end:
        time.sleep(min(sched.turn(), T))
    assert slow.primary.sim.t <= 0.3 + 2 * T
    assert fast.primary.sim.t > 2 * slow.primary.sim.t, (fast.primary.sim.t, slow.primary.sim.t)


# --------------------------------------------------------------------------- race
def test_a_race_has_three_lanes_in_lockstep_on_one_target_and_counts_one_step():
    race = new_session("race", name="race")
    assert tuple(race.lanes) == CONTROLLER_NAMES
    assert {lane.sim.config.controller for lane in race.lanes.values()} == set(CONTROLLER_NAMES)
    race.step_now(30)
    race.set_target(MOVE)
    race.step_now(20)
    for lane in race.lanes.values():
        assert lane.sim.steps == 50 and lane.sim.t == pytest.approx(0.5)
        assert np.allclose(lane.sim.target, MOVE)
        assert lane.sim.target_changes[-1] == (pytest.approx(0.3), 30)
    _, seq, items = race.stream_since(0)
    assert seq == 50 and [it[0] for it in items] == list(range(1, 51))
    assert all(set(it[2]) == set(CONTROLLER_NAMES) for it in items)
    snap = race.snapshot()
    assert snap["mode"] == "race" and set(snap["lanes"]) == set(CONTROLLER_NAMES)
    assert snap["controller"] == CONTROLLER_NAMES[0]  # the primary lane's fields
    # the three arms differ (three controllers), the target is one
    qs = [tuple(np.round(lane["q"], 9)) for lane in snap["lanes"].values()]
    assert len(set(qs)) == 3
    sched = Scheduler()
    sched.add(race)
    sched.turn()
    assert race.loop.steps == 1 and sched.stats.steps == 1  # a race step counts once
    assert all(lane.sim.steps == 51 for lane in race.lanes.values())


def test_leaving_the_race_keeps_the_joints_and_target():
    race = new_session("race", name="race")
    race.set_target(MOVE)
    race.step_now(40)
    q = race.primary.sim.plant.q.copy()
    epoch = race.epoch
    race.set_controller("nmpc")  # a controller named in a race: the race ends for it
    assert race.mode == "nmpc" and list(race.lanes) == ["nmpc"]
    assert np.allclose(race.primary.sim.plant.q, q) and np.allclose(race.primary.sim.target, MOVE)
    assert race.epoch == epoch + 1  # viewers clear their plots
    race.set_mode("race")
    assert tuple(race.lanes) == CONTROLLER_NAMES


def test_the_live_table_equals_table3_of_the_full_run_records():
    """The race's Table 3 is computed from copies of the current move taken under the lock,
    metrics outside it: it must equal Table 3 of the lanes' full run records."""
    race = new_session("race", name="table")
    race.step_now(80)
    race.set_target([0.35, -0.1, 0.45, 3.0, 0.2, -2.8])
    race.step_now(150)
    live = race.table()
    reference = clean_json(
        table3_rows({n: make_run_record(lane.sim) for n, lane in race.lanes.items()})
    )
    assert live is not None and len(live) == len(reference) >= 10
    assert json.dumps(live, sort_keys=True) == json.dumps(reference, sort_keys=True)
    assert new_session(name="single").table() is None  # no current move yet


# --------------------------------------------------------------------------- rejected changes
BAD_SAMPLE_TIME = SimulationConfig(mpc=MPCConfig(sample_time_s=0.02))
OUT_OF_RANGE_START = np.radians([0, 200, 0, 0, 0, 0])

BAD_CHANGES = [
    ("set_mode", ("pid",), {}, "mode"),
    ("set_controller", ("pid",), {}, "controller"),
    ("set_speed", ("warp",), {}, "speed"),
    ("load_preset", ("fancy",), {}, "name"),
    ("configure", (BAD_SAMPLE_TIME,), {}, "sample_time_s"),
    ("reset", (), {"start_q": OUT_OF_RANGE_START}, "start"),
    ("reset", (), {"target": [float("nan")] * 6}, "target"),
    # a valid new configuration travelling with a bad start is not applied either
    (
        "reset",
        (),
        {"start_q": OUT_OF_RANGE_START, "config": SimulationConfig(mpc=MPCConfig(ecr=7.0))},
        "start",
    ),
    ("set_target", ([0.4, 0.0, float("inf"), 0, 0, 0],), {}, "target"),
]


@pytest.mark.parametrize("mode", ["ampc", "race"])
@pytest.mark.parametrize(
    "method, args, kwargs, field", BAD_CHANGES, ids=[f"{c[0]}-{c[3]}" for c in BAD_CHANGES]
)
def test_a_rejected_change_raises_config_error_naming_the_field_and_changes_nothing(
    mode, method, args, kwargs, field
):
    s = new_session(mode, name="bad")
    s.set_target(MOVE)
    s.step_now(5)
    before = fingerprint(s)
    with pytest.raises(ValueError) as err:
        getattr(s, method)(*args, **kwargs)
    assert fingerprint(s) == before
    s.step_now(1)  # and it still runs
    assert s.primary.sim.steps == 6
    # typed, so that the API maps it onto its field without parsing the text
    assert isinstance(err.value, ConfigError), (type(err.value).__name__, str(err.value))
    assert err.value.field == field, (err.value.field, str(err.value))


def test_a_rejected_configuration_at_the_edge_changes_nothing():
    s = new_session(name="edge")
    before = s.config
    with pytest.raises(ApiError) as err:
        merged_config(
            before,
            ConfigIn.model_validate(
                {"controller": "nmpc", "mpc": {"prediction_horizon": 2, "control_horizon": 3}}
            ),
            s.primary.sim.robot,
        )
    assert err.value.status == 422 and err.value.field == "mpc.control_horizon"
    assert s.config is before


def test_valid_changes_apply_to_every_lane_and_bump_the_versions():
    race = new_session("race", name="ok")
    version, epoch = race.config_version, race.epoch
    race.configure(replace(race.config, mpc=race.config.mpc.replace(ecr=42.0)))
    assert race.config_version == version + 1
    assert [lane.sim.config.mpc.ecr for lane in race.lanes.values()] == [42.0] * 3
    assert [lane.sim.config.controller for lane in race.lanes.values()] == list(CONTROLLER_NAMES)
    race.step_now(10)
    race.reset()
    assert race.epoch == epoch + 1 and race.loop.steps == 0
    assert all(lane.sim.t == 0.0 for lane in race.lanes.values())
    single = new_session(name="switch")
    single.set_controller("lmpc")
    assert single.mode == "lmpc" and list(single.lanes) == ["lmpc"]
    assert single.config.controller == "lmpc"


# --------------------------------------------------------------------------- seats, lookup, reap
@pytest.fixture(scope="module")
def model():
    return default_model()


def test_seats_capped_per_server_and_per_client_the_teacher_exempt(model):
    mgr = SessionManager(max_sessions=3, max_per_client=2, model=model)
    shared = mgr.default_session()
    assert mgr.seats_used() == 0  # the shared arm takes no seat
    a1 = mgr.create(owner="10.0.0.1")
    mgr.create(owner="10.0.0.1")
    with pytest.raises(SeatsFull) as err:
        mgr.create(owner="10.0.0.1")
    assert err.value.per_client and "2 sessions" in str(err.value)
    # the teacher is not held to the per-client cap
    teacher = mgr.create(owner="10.0.0.1", exempt=True)
    assert mgr.seats_used() == 3
    with pytest.raises(SeatsFull) as err:
        mgr.create(owner="10.0.0.2")  # a new client, but the server is full
    assert not err.value.per_client and "3 of 3" in str(err.value)
    with pytest.raises(SeatsFull):
        mgr.create(owner="10.0.0.2", exempt=True)  # the server's cap holds for everyone
    # refused sessions are nowhere: not in the manager, not in the scheduler
    assert len(mgr.sessions()) == 4 and len(mgr.scheduler.sessions()) == 4
    state = mgr.server_state()
    assert state["seats_used"] == 3 and state["seats_allowed"] == 3
    assert state["seats_per_client"] == 2
    mgr.remove(a1.id)
    assert mgr.seats_used() == 2 and a1 not in mgr.scheduler.sessions()
    assert mgr.create(owner="10.0.0.2").owner == "10.0.0.2"
    mgr.remove(shared.id)  # the shared arm cannot be removed
    assert mgr.default is shared and mgr.get(shared.id) is shared
    assert teacher.owner == "10.0.0.1"


def test_the_loop_budget_seats_what_it_holds_and_refuses_the_next_in_words(model):
    """Budget = 2.5 AMPC sessions' measured cost (cached per configuration: the arithmetic
    is exact): two AMPC seats fit, the third is refused with the figures, and nothing of it
    is left; a session that goes frees its share."""
    mgr = SessionManager(max_sessions=10, max_per_client=10, model=model)
    cost = mgr.budget.cost_of("ampc", SimulationConfig())
    assert 1e-6 < cost < 5e-3  # a step of one AMPC session, alone [s]
    assert mgr.budget.cost_of("ampc", SimulationConfig()) == cost  # measured once
    mgr.budget.budget_s = 2.5 * cost
    a, b = mgr.create(), mgr.create()
    assert a.cost_s == b.cost_s == cost
    assert mgr.server_state()["loop_reserved_s"] == pytest.approx(2 * cost)
    with pytest.raises(SeatsFull) as err:
        mgr.create()
    text = str(err.value)
    assert "loop" in text and f"{2 * cost * 1e6:.0f} of {2.5 * cost * 1e6:.0f} us" in text, text
    assert not err.value.per_client
    assert len(mgr.sessions()) == 2 and len(mgr.scheduler.sessions()) == 2
    mgr.remove(a.id)
    assert mgr.create().cost_s == cost  # its share came back


def test_a_reset_to_a_new_configuration_measures_its_cost_without_holding_the_session(
    model, monkeypatch
):
    """A preset or a lesson resets to a configuration whose step cost is not known yet: it
    is measured (50 probe steps) before the session's lock is taken. Held, a stream holding
    the scheduler's gate waited for it, and so did every session of the server."""
    mgr = SessionManager(max_sessions=4, max_per_client=4, model=model)
    s = mgr.create()
    held_during = []
    measure = sessions_module.measure_step_cost

    def watched(model_, mode, config):
        free = []

        def probe():  # from another thread, as the scheduler or a stream would
            got = s.lock.acquire(blocking=False)
            if got:
                s.lock.release()
            free.append(got)

        t = threading.Thread(target=probe)
        t.start()
        t.join()
        held_during.append(not free[0])
        return measure(model_, mode, config)

    monkeypatch.setattr(sessions_module, "measure_step_cost", watched)
    fresh = SimulationConfig(controller="ampc", mpc=MPCConfig(ecr=123.0, prediction_horizon=6))
    s.reset(config=fresh)
    assert held_during == [False]  # measured once, with the session free
    assert s.config.mpc.prediction_horizon == 6 and s.cost_s == mgr.budget.cost_of("ampc", fresh)


def test_a_change_that_fails_in_one_lane_leaves_every_lane_and_the_reserved_time_as_they_were(
    model,
):
    """A fault injected in the last lane's configure: in a race the lanes configured before
    it go back, and a single session that was switching controller keeps its lane's name
    and mode; either way the loop's time the session holds is what it held."""
    mgr = SessionManager(max_sessions=4, max_per_client=4, model=model)

    def fail(_config):
        raise RuntimeError("injected: the build failed late")

    for mode, change in (
        ("race", lambda c: replace(c, mpc=c.mpc.replace(ecr=77.0))),
        ("lmpc", lambda c: replace(c, controller="ampc", mpc=c.mpc.replace(ecr=77.0))),
    ):
        s = mgr.create(mode=mode)
        s.step_now(3)
        before = fingerprint(s)
        held = s.cost_s
        last = list(s.lanes.values())[-1]
        last.sim.configure = fail  # the lane's own configure raises
        with pytest.raises(RuntimeError, match="injected"):
            s.configure(change(s.config))
        del last.sim.configure
        after = fingerprint(s)
        before.pop("controllers"), after.pop("controllers")  # rebuilt, as they were
        assert after == before, mode
        assert [lane.name for lane in s.lanes.values()] == list(s.lanes), mode
        assert all(lane.sim.config.mpc.ecr != 77.0 for lane in s.lanes.values()), mode
        assert s.cost_s == held, mode
        s.configure(change(s.config))  # and the same change applies once nothing fails
        assert all(lane.sim.config.mpc.ecr == 77.0 for lane in s.lanes.values()), mode


def test_metrics_computed_across_a_reset_are_not_taken_for_the_new_move(monkeypatch):
    """The metrics are computed unlocked from a copy of the move: a reset that arrives
    meanwhile (injected inside the computation) makes them stale, and they are dropped,
    not written onto the cleared lane as the new move's; the next ones are taken."""
    s = new_session(mode="lmpc")
    s.set_target(MOVE)
    s.step_now(120)
    real = sessions_module.move_metrics

    def with_a_reset_meanwhile(data, T):
        out = real(data, T)
        s.reset()
        return out

    monkeypatch.setattr(sessions_module, "move_metrics", with_a_reset_meanwhile)
    s.update_metrics(force=True)
    lane = s.primary
    assert lane.metrics is None and lane.metrics_move != lane.move_id
    monkeypatch.setattr(sessions_module, "move_metrics", real)
    s.step_now(60)
    s.update_metrics(force=True)
    assert lane.metrics is not None and lane.metrics_move == lane.move_id
    assert lane.metrics["samples"] == lane.move.n


def test_the_idle_pause_is_decided_with_the_latest_sight_of_the_session():
    """The reaper read an old last_seen, a request touched the session, and the reaper then
    paused it anyway. Now the pause is decided under the session's lock, on its latest
    sight: a touch before it wins; one after it resumes the session."""
    s = new_session(mode="lmpc")
    s.last_seen -= 100.0  # what the reaper saw: idle for 100 s
    s.touch()  # a request meanwhile
    assert not s.idle_pause(60.0) and not s.idle_paused
    s.last_seen -= 100.0
    assert s.idle_pause(60.0) and s.idle_paused and not s.live
    assert not s.idle_pause(60.0)  # once
    s.touch()
    assert not s.idle_paused and s.live


def test_a_costlier_change_past_the_loop_budget_is_refused_naming_the_field_and_changes_nothing(
    model,
):
    """NMPC at p = 10 costs a few AMPC steps (measured here: 3x); with the budget one AMPC
    session short of that, the change is refused on the horizon and on the race, the session
    as it was; a change that costs no more (a weight) still passes when the loop is full."""
    mgr = SessionManager(max_sessions=10, max_per_client=10, model=model)
    base = SimulationConfig()
    cost = mgr.budget.cost_of("ampc", base)
    long = replace(base, controller="nmpc", mpc=base.mpc.replace(prediction_horizon=10))
    costly = mgr.budget.cost_of("nmpc", long)
    race = mgr.budget.cost_of("race", base)
    assert costly > 1.5 * cost and race > 1.5 * cost, (costly, race, cost)
    mgr.budget.budget_s = 2.5 * cost
    s, _ = mgr.create(), mgr.create()
    s.set_target(MOVE)
    s.step_now(3)
    before = fingerprint(s)
    with pytest.raises(ConfigError) as err:
        s.configure(long)
    assert err.value.field == "controller" and "loop is full" in str(err.value)
    with pytest.raises(ConfigError) as err:
        s.set_mode("race")
    assert err.value.field == "mode"
    assert fingerprint(s) == before and s.cost_s == cost
    nmpc = replace(base, controller="nmpc")
    if mgr.budget.cost_of("nmpc", nmpc) <= 1.5 * cost:  # NMPC at p = 5 fits the room left
        s.configure(nmpc)
        before = fingerprint(s)
        with pytest.raises(ConfigError) as err:
            s.configure(long)  # only the horizon changes now
        assert err.value.field == "prediction_horizon", str(err.value)
        assert fingerprint(s) == before
    s.configure(replace(s.config, mpc=s.config.mpc.replace(ecr=42.0)))  # no costlier: passes
    assert s.config.mpc.ecr == 42.0
    mgr.budget.budget_s = None  # no budget: everything fits, and is reserved
    s.configure(long)
    assert s.cost_s == costly
    assert mgr.server_state()["loop_reserved_s"] == pytest.approx(costly + cost)
    mgr.budget.budget_s = 2.5 * cost  # over budget now: no change may add to it ...
    with pytest.raises(ConfigError):
        mgr.sessions()[1].set_mode("race")
    s.configure(replace(long, mpc=long.mpc.replace(prediction_horizon=5)))  # ... one may shed
    assert s.cost_s < costly


def _turns(mgr: SessionManager, n: int, late_by_periods: float) -> None:
    """n turns of the manager's scheduler with every session's step due ``late_by_periods``
    ago (the fault injected: a loop behind real time, or one on time at 0)."""
    for _ in range(n):
        for s in mgr.scheduler.sessions():
            s.t0 = time.perf_counter() - (s.k + late_by_periods) * T
        mgr.scheduler.turn()


def test_a_loop_behind_real_time_gives_no_seat_and_no_costlier_change_until_it_keeps_time(
    model,
):
    """The budget's costs (measured alone) leave room, but the loop's recent steps start
    late: a new seat and a costlier change are refused, in words, with the late share; a
    change that costs no more passes; once the window's steps are on time, seats are given
    again. The server's state says both."""
    mgr = SessionManager(max_sessions=10, max_per_client=10, model=model)
    mgr.budget.budget_s = 1.0  # the costs alone never refuse here
    a, b = mgr.create(), mgr.create()
    for s in (a, b):
        s.set_target(MOVE)
    mgr.scheduler.turn()  # both anchored on the grid (a first step, on time)
    mgr.load.sample(now=100.0)
    _turns(mgr, 300, late_by_periods=3)  # every step starts 3 periods late
    mgr.load.sample(now=101.0)
    assert mgr.budget.behind() is None  # a window of 1 s says nothing yet
    mgr.load.sample(now=112.0)  # nothing stepped since: the window spans 12 s
    recent = mgr.server_state()["recent"]
    assert recent["steps"] == 600 and recent["late_steps"] == 600, recent
    assert recent["window_s"] == 12.0 and recent["resyncs"] == 0
    assert recent["host_steal_fraction"] is None or 0 <= recent["host_steal_fraction"] <= 1
    closed = mgr.server_state()["admission_closed"]
    assert "behind real time: 100.0 % of its steps in the last 12 s started late" in closed
    with pytest.raises(SeatsFull) as err:
        mgr.create()
    assert "behind real time" in str(err.value) and not err.value.per_client
    assert len(mgr.sessions()) == 2 and len(mgr.scheduler.sessions()) == 2
    before = fingerprint(a)
    long = replace(a.config, controller="nmpc", mpc=a.config.mpc.replace(prediction_horizon=10))
    with pytest.raises(ConfigError) as cerr:
        a.configure(long)
    assert cerr.value.field == "controller" and "behind real time" in str(cerr.value)
    assert fingerprint(a) == before
    a.configure(replace(a.config, mpc=a.config.mpc.replace(ecr=42.0)))  # costs no more
    assert a.config.mpc.ecr == 42.0
    # the loop keeps time again: the late readings leave the window, seats are given
    _turns(mgr, 300, late_by_periods=0)
    mgr.load.sample(now=112.0 + mgr.load.window_s + 1.0)
    recent = mgr.server_state()["recent"]
    assert recent["steps"] == 600 and recent["late_steps"] == 0, recent
    assert mgr.server_state()["admission_closed"] is None
    assert mgr.create().cost_s > 0
    a.configure(long)
    assert a.config.controller == "nmpc"


def test_a_loop_window_with_few_steps_or_no_budget_refuses_nothing(model):
    """Under LOAD_MIN_STEPS steps (or LOAD_MIN_WINDOW_S) the late share says nothing yet;
    without a budget
    (MPCLAB_LOOP_BUDGET=0) the late share refuses nothing either."""
    mgr = SessionManager(max_sessions=10, max_per_client=10, model=model)
    mgr.budget.budget_s = 1.0
    mgr.create()
    mgr.scheduler.turn()  # anchored
    mgr.load.sample(now=0.0)
    _turns(mgr, sessions_module.LOAD_MIN_STEPS - 1, late_by_periods=3)
    mgr.load.sample(now=11.0)
    assert mgr.server_state()["recent"]["late_steps"] == sessions_module.LOAD_MIN_STEPS - 1
    assert mgr.budget.behind() is None
    _turns(mgr, 1, late_by_periods=3)
    mgr.load.sample(now=12.0)
    assert mgr.budget.behind() is not None
    mgr.budget.budget_s = None
    assert mgr.budget.behind() is None
    assert mgr.create().id


def test_the_metrics_slow_down_as_a_class_grows_and_a_watched_session_gets_them(model):
    """4 Hz for up to 16 watched sessions, 2 Hz to 32, 1 Hz past; the metrics thread gives
    a watched session its move's metrics, and leaves one nobody looks at."""
    period = sessions_module.metrics_period
    assert [period(n) for n in (0, 16, 17, 32, 33, 60)] == [0.25, 0.25, 0.5, 0.5, 1.0, 1.0]
    mgr = SessionManager(max_sessions=4, max_per_client=4, model=model, loop_budget=0)
    watched, unwatched = mgr.create(), mgr.create()
    for s in (watched, unwatched):
        s.set_target(MOVE)
    unwatched.last_seen -= 10 * sessions_module.WATCHED_S
    mgr.start()
    try:
        end = time.monotonic() + 20
        while time.monotonic() < end and watched.primary.metrics is None:
            watched.touch()
            time.sleep(0.05)
        assert watched.primary.metrics is not None and watched.primary.metrics["samples"] > 1
        assert unwatched.primary.metrics is None
    finally:
        mgr.stop()


def test_a_stream_row_reads_back_every_field_of_its_sample_by_name():
    """The one row layout (COL) covers each of the STREAM_WIDTH cells once; a real sample's
    row, read by the stream (_lanes) and by the move buffer (copy), gives back its fields."""
    from mpclab.core.report import COST_TERMS

    cells = []
    for where in sessions_module.COL.values():
        cells += list(range(where.start, where.stop)) if isinstance(where, slice) else [where]
    assert sorted(cells) == list(range(sessions_module.STREAM_WIDTH))
    s = new_session("nmpc")
    s.set_target(MOVE)
    s.step_now(30)
    lane = s.primary
    sample, r = lane.latest, lane.latest.record
    row = lane.move.rows[lane.move.n - 1]
    y, target, u, cost, solve, iters, slack, mvb, rb, fb = sessions_module._lanes(("x",), [row])[
        "x"
    ]
    assert np.array_equal(y, sample.y) and np.array_equal(target, sample.target)
    assert np.array_equal(u, sample.u)
    assert cost == tuple(r.cost.get(k, 0.0) for k in COST_TERMS)
    assert (solve, iters, slack, mvb, rb) == (
        r.solve_time_s, r.iterations, r.slack, r.mv_at_bound, r.rate_at_bound
    )  # fmt: skip
    assert fb == sessions_module.FALLBACK_CODES[r.fallback]
    data = lane.move.copy()
    assert np.array_equal(data["y"][-1], sample.y) and data["t"][-1] == sample.t
    assert data["solve_time_s"][-1] == r.solve_time_s and data["slack"][-1] == r.slack
    assert data["mv_at_bound"][-1] == r.mv_at_bound and data["ok"][-1] == r.ok


def test_lookup_by_id_leads_and_by_follow_token_follows(model):
    mgr = SessionManager(max_sessions=2, model=model)
    s = mgr.create(owner="a")
    assert mgr.lookup(s.id) == (s, "leader")
    assert mgr.lookup(s.follow_token) == (s, "follower")
    assert s.follow_token != s.id
    for key in ("nope", "", s.id[:-1]):
        with pytest.raises(KeyError):
            mgr.lookup(key)
    mgr.remove(s.id)
    with pytest.raises(KeyError):
        mgr.lookup(s.follow_token)  # the follow token goes with its session


def test_idle_sessions_are_paused_then_reaped_and_a_request_wakes_them(model):
    mgr = SessionManager(max_sessions=3, idle_pause_s=10.0, idle_reap_s=30.0, model=model)
    shared = mgr.default_session()
    a, b = mgr.create(owner="a"), mgr.create(owner="b")
    now = time.monotonic()
    a.last_seen = now - 15.0  # idle past the pause
    b.last_seen = now - 1.0
    shared.last_seen = now - 1000.0
    mgr.reap()
    assert a.idle_paused and not a.live and not b.idle_paused
    mgr.lookup(a.id)  # a request wakes it
    assert not a.idle_paused and a.resync
    a.last_seen = now - 31.0
    mgr.reap()
    assert mgr.get(a.id) is None and a not in mgr.scheduler.sessions() and mgr.reaped == 1
    with pytest.raises(KeyError):
        mgr.lookup(a.follow_token)
    assert mgr.get(b.id) is b
    assert mgr.get(shared.id) is shared  # the shared arm is never reaped


# --------------------------------------------------------------------------- bounded memory
def test_the_recorder_stays_bounded_and_the_moves_metrics_equal_an_untrimmed_twins(monkeypatch):
    monkeypatch.setattr(sessions_module, "TRIM_EVERY", 100)
    monkeypatch.setattr(sessions_module, "RECORD_MAX_S", 5.0)
    monkeypatch.setattr(sessions_module, "RECORD_BEFORE_MOVE_S", 1.0)
    # a generous solve time limit: no fallback can come from a slow moment of the machine,
    # so the session and its twin compute the same trajectory
    cfg = SimulationConfig(mpc=MPCConfig(solve_time_limit_s=0.1))
    s = new_session(config=cfg, name="long")
    lane = s.primary
    twin = Simulation(s.config, robot=Robot(s.model))  # never trimmed

    def both(n: int) -> None:
        for _ in range(n):
            s.step()
            twin.step()

    both(300)
    s.set_target(MOVE)
    twin.set_target(MOVE)
    both(450)  # 7.5 s, trimmed every 1 s: what is older than 1 s before the move goes
    rec = lane.sim.recorder
    assert rec.t[0] == pytest.approx(2.0) and len(rec) == 550
    t, i = lane.sim.target_changes[-1]
    assert t == pytest.approx(3.0)
    # the index of the set-point change still points at the first sample of the move
    assert rec.t[i] == pytest.approx(3.0) and np.allclose(rec.target[i], MOVE)
    assert not np.allclose(rec.target[i - 1], MOVE)
    first = round(rec.t[0] / T)
    assert np.array_equal(np.array(rec.y), np.array(twin.recorder.y[first:]))
    # the metrics of the current move: the session's record (trimmed recorder), its live
    # metrics (the move buffer) and the untrimmed twin's record agree
    reference = clean_json(make_run_record(twin)["metrics"])
    recorded = clean_json(s.record()["metrics"])
    s.update_metrics(force=True)
    live = lane.metrics
    assert reference["move_start_s"] == pytest.approx(3.0)
    for name in ("move_start_s", "channels", "orientation", "failed_solves", "fallbacks"):
        assert recorded[name] == reference[name], name
        assert live[name] == reference[name], name
    assert live["samples"] == 450 and recorded["solve_time"]["steps"] == 450
    assert live["solve_time"] == recorded["solve_time"]  # the same samples' solve times
    # a move longer than RECORD_MAX_S: the recorder keeps its last RECORD_MAX_S (+ one trim
    # period), the move's metrics still cover all of it
    both(1500)
    assert len(rec) <= 500 + 100
    assert lane.sim.target_changes[0] == (pytest.approx(rec.t[0]), 0)
    s.update_metrics(force=True)
    reference = clean_json(make_run_record(twin)["metrics"])
    assert lane.metrics["samples"] == 1950
    for name in ("move_start_s", "channels", "orientation"):
        assert lane.metrics[name] == reference[name], name
    assert len(s._stream) <= sessions_module.STREAM_KEEP


def test_the_move_buffer_is_bounded_and_keeps_the_latest_samples():
    sim = Simulation(SimulationConfig(plant="ideal"))
    buf = MoveBuffer(capacity=4, max_len=16)
    samples = [sim.step() for _ in range(50)]
    for sample in samples:
        buf.add(sample)
        assert buf.n <= 16 and len(buf.t) <= 16
    data = buf.copy()
    assert data["t"][-1] == pytest.approx(samples[-1].t)
    assert np.all(np.diff(data["t"]) > 0)  # in order, no gaps
    assert np.allclose(np.diff(data["t"]), T)
    # its columns are the recorder's, sample for sample (two stores of one run)
    rec = sim.recorder
    kept = slice(len(rec) - buf.n, len(rec))
    for name in ("t", "y", "target", "solve_time_s", "ok", "slack", "mv_at_bound"):
        assert np.array_equal(data[name], np.asarray(getattr(rec, name))[kept]), name


def test_records_are_built_off_the_sessions_lock(monkeypatch):
    race = new_session("race", name="rec")
    race.step_now(30)
    calls = []
    build = sessions_module.make_run_record

    def spy(view, *args, **kw):
        free = []
        probe = threading.Thread(
            target=lambda: free.append(race.lock.acquire(blocking=False) and race.lock.release())
        )
        probe.start()
        probe.join(5)
        calls.append((type(view), free == [None]))
        return build(view, *args, **kw)

    monkeypatch.setattr(sessions_module, "make_run_record", spy)
    records = race.records()
    assert set(records) == set(CONTROLLER_NAMES)
    assert calls == [(RecordView, True)] * 3  # a detached view, the lock free meanwhile
    record = race.record("nmpc")
    assert record["controller"] == "nmpc" and len(record["t"]) == 30
    with pytest.raises(ValueError):
        race.record("pid")


# --------------------------------------------------------------------------- reading
def test_snapshot_is_json_safe_si():
    s = new_session(name="snap")
    s.step_now(5)
    snap = s.snapshot()
    json.dumps(snap, allow_nan=False)
    assert snap["t"] == pytest.approx(0.05) and len(snap["q"]) == 6 and len(snap["y"]) == 6
    assert isinstance(snap["q"][0], float) and snap["last_step"]["ok"] in (True, False)
    assert snap["target"][3] == pytest.approx(math.pi)  # rad
    assert snap["loop"]["steps"] == 0  # stepped by hand, not by the scheduler


def test_stream_gives_each_sample_once():
    s = new_session(name="stream")
    s.step_now(10)
    epoch, seq, items = s.stream_since(0)
    assert [it[0] for it in items] == list(range(1, 11))
    s.step_now(3)
    _, seq2, items2 = s.stream_since(seq)
    assert [it[0] for it in items2] == [11, 12, 13] and seq2 == 13
    assert s.stream_since(seq2)[2] == []
    _, last, third = s.stream_since(0, every=3)  # decimated before it is read
    assert [it[0] for it in third] == [3, 6, 9, 12] and last == 13
    assert [it[0] for it in s.stream_since(0, limit=5)[2]] == [9, 10, 11, 12, 13]
    s.reset()
    assert s.stream_since(seq2)[0] == epoch + 1


def test_clean_json_drops_non_finite_numbers():
    out = clean_json({"a": float("nan"), "b": np.array([1.0, np.inf]), "c": (np.int64(3),)})
    assert out == {"a": None, "b": [1.0, None], "c": [3]}
    json.dumps(out, allow_nan=False)


def test_loopback_detection():
    assert is_loopback("127.0.0.1") and is_loopback("::1") and is_loopback("localhost")
    assert not is_loopback("0.0.0.0") and not is_loopback("192.168.1.5")


def test_a_stepping_session_leaves_no_object_for_the_collector_to_walk():
    """Recorder, move buffer and stream hold numbers in arrays and untracked tuples: the
    objects the cyclic collector tracks do not grow with the steps (each one it tracks is
    walked, holding the GIL, by every full collection)."""
    manager = SessionManager(max_sessions=2, max_per_client=2)
    s = manager.create(owner="t", mode="race")
    s.step_now(20)
    s.set_target(np.array([0.35, -0.15, 0.45, 2.97, 0.35, -2.79]))
    gc.collect()
    before = len(gc.get_objects())
    s.step_now(600)
    gc.collect()
    grown = len(gc.get_objects()) - before
    assert grown < 60, f"{grown} tracked objects more after 600 steps of a race"


def test_a_watched_session_says_whether_its_loop_is_stable():
    """core's stability verdict over the last seconds of the primary lane's record (with the
    dynamic plant's torques), in the state; reset clears it."""
    manager = SessionManager(max_sessions=2, max_per_client=2)
    s = manager.create(owner="t", mode="ampc")
    s.step_now(5)
    s.update_metrics(force=True)
    assert s.snapshot()["stability"] is None  # fewer than 20 samples
    s.set_target(np.array([0.35, -0.15, 0.45, 2.97, 0.35, -2.79]))
    s.step_now(300)
    s.update_metrics(force=True)
    snap = s.snapshot()
    assert snap["stability"]["verdict"] == "stable", snap["stability"]
    assert snap["stability"]["window_s"] == pytest.approx(STABILITY_WINDOW_S, abs=0.02)
    assert snap["lanes"]["ampc"]["stability"] == snap["stability"]
    rec = s.primary.sim.recorder
    assert np.all(np.isfinite(rec.tau)) and np.abs(rec.tau).max() > 0.1  # N m, recorded
    s.reset()
    assert s.snapshot()["stability"] is None
