"""Robustness: injected faults, corrupt measurements, singular and unreachable targets, any
finite input, and determinism."""

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mpclab.core.controllers import REGISTRY, MPCConfig, make_controller
from mpclab.core.report import make_run_record
from mpclab.core.robot import Robot, pose_error
from mpclab.core.simulation import FaultInjection, Simulation, SimulationConfig

ROBOT = Robot()
LIM = ROBOT.limits


def _targets(seed, n, spread=0.6):
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        q = np.radians([0, 10, 10, 0, 60, 0]) + rng.uniform(-spread, spread, 6)
        out.append(ROBOT.pose(np.clip(q, LIM.lower, LIM.upper)))
    return out


def test_ten_thousand_steps_with_a_fault_every_tenth():
    cfg = SimulationConfig(
        controller="ampc", plant="dynamic", faults=FaultInjection(fail_every=10, nan_state_every=0)
    )
    sim = Simulation(cfg)
    targets = _targets(0, 10, spread=0.4)
    for k in range(10_000):
        if k % 1000 == 0:
            sim.set_target(targets[k // 1000])
        sim.step()
    rec = make_run_record(sim, start=0)
    u = np.asarray(rec["u"], float)
    assert len(u) == 10_000 and np.isfinite(u).all()
    s = rec["summary"]
    assert s["mv_bounds_respected"] and s["rate_bounds_respected"] and s["joint_ranges_respected"]
    counts = rec["metrics"]["status_counts"]
    assert counts["injected fault"] == 1000
    assert rec["metrics"]["failed_solves"] == 1000
    assert rec["metrics"]["fallbacks"] == 1000
    # the last move still completes despite the faults
    final = pose_error(sim.target, sim.robot.pose(sim.plant.q))
    assert np.linalg.norm(final[:3]) < 1e-3


@pytest.mark.parametrize("name", list(REGISTRY))
def test_nan_in_the_measurement_never_reaches_a_solver_or_the_plant(name):
    cfg = SimulationConfig(controller=name, plant="ideal", faults=FaultInjection(nan_state_every=5))
    sim = Simulation(cfg)
    sim.run(2.0)
    rec = make_run_record(sim)
    assert np.isfinite(np.asarray(rec["u"], float)).all()
    assert np.isfinite(np.asarray(rec["q"], float)).all()
    assert rec["metrics"]["status_counts"]["non-finite measurement"] == 40
    assert rec["summary"]["mv_bounds_respected"] and rec["summary"]["rate_bounds_respected"]


CONTROLLERS = {name: make_controller(name, ROBOT, MPCConfig()) for name in REGISTRY}
finite = st.floats(-1e3, 1e3, allow_nan=False)
unit = st.floats(0.0, 1.0)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    name=st.sampled_from(list(REGISTRY)),
    qs=st.lists(unit, min_size=6, max_size=6),
    target=st.lists(finite, min_size=6, max_size=6),
    us=st.lists(st.floats(-1.0, 1.0), min_size=6, max_size=6),
)
def test_any_finite_input_gives_a_finite_command_within_every_bound(name, qs, target, us):
    ctrl = CONTROLLERS[name]
    q = LIM.lower + np.array(qs) * (LIM.upper - LIM.lower)
    u_prev = np.array(us) * ctrl.mv_max
    ctrl.reset(q, u_prev)
    for _ in range(3):
        u, rec = ctrl.step(q, np.array(target))
        assert u.shape == (6,) and np.isfinite(u).all()
        assert np.all(np.abs(u) <= ctrl.mv_max + 1e-12)
        assert np.all(np.abs(u - u_prev) <= ctrl.du_max + 1e-12)
        assert np.isfinite(rec.predicted_outputs).all()
        assert all(math.isfinite(v) for v in rec.cost.values())
        u_prev = u


@pytest.mark.parametrize("name", list(REGISTRY))
def test_the_mpc_brakes_before_a_joint_range_limit(name):
    """A target that needs joint 1 past its range: the arm stops at the limit, not in it."""
    start = np.radians([150, 10, 10, 0, 60, 0])
    beyond = np.radians([200, 10, 10, 0, 60, 0])  # q1 = 200 deg > 165 deg
    sim = Simulation(
        SimulationConfig(controller=name, plant="ideal"), start_q=start, target=ROBOT.pose(beyond)
    )
    sim.run(3.0)
    q = np.asarray(sim.recorder.q)
    assert sim.plant.limit_hits == 0
    assert q[:, 0].max() <= LIM.upper[0]
    assert q[:, 0].max() > LIM.upper[0] - np.radians(2)  # it got to the limit


@pytest.mark.parametrize("name", list(REGISTRY))
def test_a_start_on_the_wrist_singularity_is_left_safely(name):
    start = np.radians([0, 10, 20, 0, 0.0, 0])  # q5 = 0: axes 4 and 6 aligned
    sim = Simulation(SimulationConfig(controller=name, plant="dynamic"), start_q=start)
    assert sim.diagnostics()["near_singular"]
    target = ROBOT.pose(np.radians([10, 20, 10, 10, 40, -10]))
    sim.set_target(target)
    sim.run(4.0)
    rec = make_run_record(sim)
    assert np.isfinite(np.asarray(rec["u"], float)).all()
    s = rec["summary"]
    assert s["mv_bounds_respected"] and s["rate_bounds_respected"] and s["joint_ranges_respected"]
    err = pose_error(target, ROBOT.pose(sim.plant.q))
    if name != "lmpc":  # the LMPC keeps the singular Jacobian of its start: see the README
        assert np.linalg.norm(err[:3]) < 0.01


@pytest.mark.parametrize("orientation", ["log", "rpy"])
@pytest.mark.parametrize("name", list(REGISTRY))
def test_a_target_at_pitch_90_stays_finite(name, orientation):
    """pitch = 90 deg: the rpy representation is singular (tool z along base x)."""
    target = np.array([0.45, 0.0, 0.45, 0.0, math.pi / 2, 0.0])
    cfg = SimulationConfig(
        controller=name, plant="ideal", mpc=MPCConfig(orientation_error=orientation)
    )
    sim = Simulation(cfg, target=target)
    sim.run(3.0)
    rec = make_run_record(sim)
    assert np.isfinite(np.asarray(rec["u"], float)).all()
    assert np.isfinite(np.asarray(rec["y"], float)).all()
    if orientation == "log" and name != "lmpc":  # the rotation-vector error has no
        assert rec["metrics"]["completed"], rec["metrics"]  # singularity: it gets there


def test_an_unreachable_target_is_approached_and_reported():
    target = np.array([0.55, 0.35, 0.35, math.pi, 0.0, math.pi])  # 0.66 m from the shoulder
    sim = Simulation(SimulationConfig(controller="ampc", plant="dynamic"), target=target)
    diag = sim.diagnostics()
    assert not diag["target"]["reachable"]
    assert diag["target"]["wrist_distance_m"] > diag["target"]["max_reach_m"]
    start_dist = np.linalg.norm(ROBOT.pose(sim.plant.q)[:3] - target[:3])
    sim.run(6.0)
    rec = make_run_record(sim)
    assert not rec["metrics"]["completed"]
    end_dist = np.linalg.norm(ROBOT.pose(sim.plant.q)[:3] - target[:3])
    assert end_dist < 0.5 * start_dist  # it gets as close as it can
    s = rec["summary"]
    assert s["mv_bounds_respected"] and s["rate_bounds_respected"] and s["joint_ranges_respected"]


def _strip_timing(rec):
    rec = dict(rec)
    for key in ("solve_time_s",):
        rec.pop(key)
    rec["metrics"] = {k: v for k, v in rec["metrics"].items() if k != "solve_time"}
    rec["summary"] = {
        k: v for k, v in rec["summary"].items() if k not in ("wall_time_s", "real_time_factor")
    }
    return rec


@pytest.mark.parametrize("name", list(REGISTRY))
def test_same_configuration_and_set_points_give_an_identical_record(name):
    recs = []
    for _ in range(2):
        sim = Simulation(SimulationConfig(controller=name, plant="dynamic"))
        for k, target in enumerate(_targets(3, 3)):
            sim.set_target(target)
            sim.run(1.0 + 0.5 * k)
        recs.append(_strip_timing(make_run_record(sim, start=0)))
    assert recs[0] == recs[1]
