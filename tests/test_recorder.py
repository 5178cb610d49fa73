"""The recorder's own verbs: trim, window, the current move's start and a detached view, so
that the web layer never edits core's lists. Oracles: an untrimmed twin simulation."""

import numpy as np
import pytest
from mpclab.core.controllers.base import COST_TERMS
from mpclab.core.report import make_run_record
from mpclab.core.simulation import RunRecorder, Simulation, SimulationConfig

T = 0.01


def _moves(sim: Simulation, twin: Simulation | None = None, trim=None):
    """Three set-points at 0, 0.6 and 1.2 s; ``trim`` is called every 20 steps."""
    targets = [(0.40, 0.20, 0.40, np.pi, 0.0, 2.6), (0.38, 0.10, 0.45, np.pi, 0.0, 2.6)]
    for k in range(180):
        if k in (60, 120):
            for s in (sim, twin):
                if s is not None:
                    s.set_target(targets[k // 60 - 1])
        for s in (sim, twin):
            if s is not None:
                s.step()
        if trim is not None and k % 20 == 19:
            trim(sim)


@pytest.fixture(scope="module")
def pair():
    cfg = SimulationConfig(controller="ampc", plant="ideal")
    sim, twin = Simulation(cfg), Simulation(cfg)
    _moves(sim, twin, trim=lambda s: s.trim_record(before_move_s=0.2, max_s=1.0))
    return sim, twin


def test_trim_keeps_the_current_move_and_no_more(pair):
    sim, twin = pair
    n = len(sim.recorder)
    # the last move began at 1.2 s = sample 120 of 180; 0.2 s before it stays, 1 s at most
    assert n == 180 - (120 - round(0.2 / T))
    assert len(twin.recorder) == 180
    offset = 180 - n
    np.testing.assert_array_equal(np.asarray(sim.recorder.t), np.asarray(twin.recorder.t)[offset:])
    np.testing.assert_array_equal(np.asarray(sim.recorder.y), np.asarray(twin.recorder.y)[offset:])


def test_trim_reindexes_the_set_point_changes(pair):
    sim, twin = pair
    offset = len(twin.recorder) - len(sim.recorder)
    t_last, i_last = sim.target_changes[-1]
    assert (t_last, i_last + offset) == twin.target_changes[-1]
    assert sim.recorder.t[sim.move_start()] == pytest.approx(1.2)
    assert sim.move_start() == twin.move_start() - offset
    assert all(i >= 0 for _, i in sim.target_changes)


def test_metrics_of_the_move_agree_with_the_untrimmed_twin(pair):
    sim, twin = pair
    a = make_run_record(sim)["metrics"]["channels"]
    b = make_run_record(twin)["metrics"]["channels"]
    for ch in ("x", "y", "z"):
        for key in ("rise_time_s", "overshoot_pct", "final_error_mm"):
            if b[ch][key] is None:
                assert a[ch][key] is None, (ch, key)
            else:
                assert a[ch][key] == pytest.approx(b[ch][key], rel=1e-12, abs=1e-12), (ch, key)


def test_the_cap_trims_even_the_current_move():
    sim = Simulation(SimulationConfig(controller="ampc", plant="ideal"))
    for _ in range(100):
        sim.step()
    assert sim.trim_record(before_move_s=10.0, max_s=0.3) == 70
    assert len(sim.recorder) == 30
    assert sim.target_changes == [(pytest.approx(0.7), 0)]


def test_window_is_a_detached_slice():
    sim = Simulation(SimulationConfig(controller="lmpc", plant="ideal"))
    for _ in range(30):
        sim.step()
    w = sim.recorder.window(10, 20)
    assert len(w) == 10
    before = w.t.copy(), w.y.copy()
    np.testing.assert_array_equal(w.t, sim.recorder.t[10:20])
    sim.recorder.trim(15)
    assert len(w) == 10 and len(sim.recorder) == 15  # the window kept its samples
    for _ in range(600):  # the recorder grows and compacts: the window's cells stay
        sim.step()
    np.testing.assert_array_equal(w.t, before[0])
    np.testing.assert_array_equal(w.y, before[1])
    with pytest.raises(ValueError):  # views are read-only: a recorded cell never changes
        sim.recorder.y[0, 0] = 1.0


def test_record_view_equals_the_live_record_and_stays_fixed():
    sim = Simulation(SimulationConfig(controller="ampc", plant="dynamic"))
    for _ in range(50):
        sim.step()
    view = sim.record_view()
    expected = make_run_record(sim)
    for _ in range(25):  # the simulation goes on; the view does not
        sim.step()
    got = make_run_record(view)
    assert got["t"] == expected["t"]
    assert got["metrics"] == expected["metrics"]
    assert got["summary"]["steps"] == 50


def test_record_view_from_a_later_sample_starts_its_own_history():
    sim = Simulation(SimulationConfig(controller="ampc", plant="ideal"))
    for _ in range(40):
        sim.step()
    view = sim.record_view(25)
    rec = make_run_record(view)
    assert len(rec["t"]) == 15
    assert rec["t"][0] == pytest.approx(0.25)
    assert rec["config"]["start_q"] == pytest.approx(list(sim.recorder.q[25]))
    assert rec["target_history"][0]["sample"] == 0


def test_recorder_columns_match_a_list_reference_under_adds_and_trims():
    """Growth, trims and compaction against plain lists, at random (seeded) sequences."""
    sim = Simulation(SimulationConfig(controller="lmpc", plant="ideal"))
    samples = [sim.step() for _ in range(400)]
    rng = np.random.default_rng(7)
    for _ in range(20):
        rec, ref = RunRecorder(capacity=int(rng.integers(1, 40))), []
        for s in samples[: int(rng.integers(1, 400))]:
            rec.add(s)
            ref.append(s)
            if rng.random() < 0.05:
                n = int(rng.integers(0, len(ref) + 3))
                rec.trim(n)
                del ref[:n]
        assert len(rec) == len(ref)
        np.testing.assert_array_equal(rec.t, [s.t for s in ref])
        np.testing.assert_array_equal(rec.q.reshape(-1, 6), np.reshape([s.q for s in ref], (-1, 6)))
        assert list(rec.status) == [s.record.status for s in ref]
        assert list(rec.fallback) == [s.record.fallback for s in ref]
        np.testing.assert_array_equal(
            rec.cost.reshape(-1, len(COST_TERMS)),
            np.reshape([[s.record.cost.get(k, 0.0) for k in COST_TERMS] for s in ref], (-1, 4)),
        )
        lo = int(rng.integers(0, len(ref) + 1))
        w = rec.window(lo)
        assert len(w) == len(ref) - lo
        np.testing.assert_array_equal(w.t, [s.t for s in ref[lo:]])


def test_the_record_holds_the_plants_torques_over_each_period():
    """tau of sample k is the dynamic plant's torque after the period that sample starts
    (what core's stability() reads); the ideal plant's are its zeros."""
    sim = Simulation(SimulationConfig(controller="ampc", plant="dynamic"))
    taus = []
    for _ in range(30):
        sim.step()
        taus.append(sim.plant.tau.copy())
    np.testing.assert_array_equal(sim.recorder.tau, np.array(taus))
    ideal = Simulation(SimulationConfig(controller="ampc", plant="ideal"))
    ideal.step()
    np.testing.assert_array_equal(ideal.recorder.tau, ideal.plant.tau[None, :])
