"""The plants: ideal integration exactly, the PID loops tracking, gravity held, hard stops."""

import numpy as np
import pytest
from mpclab.core.plant import PID_LIMITS, DynamicPlant, IdealPlant, PIDGains
from mpclab.core.robot import Robot

ROBOT = Robot()
Q0 = np.radians([0, 20, -10, 0, 60, 0])


def test_ideal_plant_integrates_the_command_exactly():
    p = IdealPlant(ROBOT)
    p.reset(Q0)
    u = np.array([0.1, -0.2, 0.3, -0.4, 0.5, -0.6])
    p.advance(u, 0.5)
    np.testing.assert_allclose(p.q, Q0 + 0.5 * u, atol=1e-12)


def test_dynamic_plant_holds_still_against_gravity():
    p = DynamicPlant(ROBOT)
    p.reset(Q0)
    p.advance(np.zeros(6), 1.0)
    np.testing.assert_allclose(p.q, Q0, atol=1e-6)


def test_dynamic_plant_tracks_a_speed_command():
    p = DynamicPlant(ROBOT)
    p.reset(Q0)
    u = np.radians([30, -20, 25, 40, -30, 60])
    p.advance(u, 0.1)
    np.testing.assert_allclose(p.qd, u, rtol=0.02, atol=1e-3)
    assert np.all(np.abs(p.tau) <= ROBOT.limits.effort + 1e-12)


def test_torque_saturates_and_the_integrator_does_not_wind_up():
    weak = PIDGains()
    p = DynamicPlant(ROBOT, weak)
    p.reset(Q0)
    p.tau_max = np.full(6, 0.5)  # far too weak for joint 2 against gravity
    p.advance(np.zeros(6), 0.2)
    assert np.all(np.abs(p.tau) <= 0.5 + 1e-12)
    assert np.all(np.abs(p.integral) < 1.0)


@pytest.mark.parametrize("plant_cls", [IdealPlant, DynamicPlant])
def test_joint_ranges_are_hard_stops(plant_cls):
    p = plant_cls(ROBOT)
    start = ROBOT.limits.upper - np.radians(2)
    start[1] = 0.0
    p.reset(start)
    p.advance(np.radians([100, 0, 100, 100, 100, 100]), 0.5)
    assert np.all(p.q <= ROBOT.limits.upper + 1e-12)
    assert p.limit_hits > 0


def test_reset_refuses_joints_outside_the_ranges():
    p = IdealPlant(ROBOT)
    with pytest.raises(ValueError):
        p.reset(ROBOT.limits.upper + 0.1)


# -- the compiled plant against Pinocchio ---------------------------------------------------
def test_newton_euler_dynamics_equal_pinocchio_at_random_states():
    """Two implementations of the arm's dynamics: the CasADi Newton-Euler one the compiled
    plant runs, and Pinocchio's RNEA / CRBA / ABA."""
    import casadi as ca
    import pinocchio as pin
    from mpclab.core.dynamics_casadi import (
        forward_dynamics_expression,
        mass_matrix_expression,
        rnea_expression,
    )

    model = ROBOT.model
    pm, data = model.model, model.model.createData()
    q, qd, x = (ca.SX.sym(n, 6) for n in ("q", "qd", "x"))
    f = ca.Function(
        "dyn",
        [q, qd, x],
        [
            rnea_expression(model, q, qd, x),
            mass_matrix_expression(model, q),
            forward_dynamics_expression(model, q, qd, x),
        ],
    )
    rng = np.random.default_rng(3)
    for _ in range(40):
        a, b, c = rng.uniform(-3, 3, 6), rng.uniform(-4, 4, 6), rng.uniform(-20, 20, 6)
        tau, M, acc = (np.asarray(v, float) for v in f(a, b, c))
        np.testing.assert_allclose(tau.ravel(), pin.rnea(pm, data, a, b, c), atol=1e-10)
        Mp = pin.crba(pm, data, a)
        np.testing.assert_allclose(M, np.triu(Mp) + np.triu(Mp, 1).T, atol=1e-12)
        np.testing.assert_allclose(acc.ravel(), pin.aba(pm, data, a, b, c), atol=1e-8)


@pytest.mark.parametrize("kd", [(0.0,) * 6, PID_LIMITS["kd"][1]])  # none, the largest accepted
def test_compiled_period_equals_the_python_steps(kd):
    """The compiled control period against ten Python steps with Pinocchio's ABA, through
    torque saturation, the anti-windup, hard stops and a derivative term."""
    gains = PIDGains(kd=kd)
    fast, ref = DynamicPlant(ROBOT, gains), DynamicPlant(ROBOT, gains, compiled=False)
    for p in (fast, ref):
        p.reset(Q0)
    rng = np.random.default_rng(11)
    for k in range(200):
        # random speeds, then pushes hard into the ranges and the torque limits
        u = rng.uniform(-3, 3, 6) if k % 40 < 20 else np.array([4.0, 4.0, -4.0, 6.0, 6.0, 7.0])
        fast.advance(u, 0.01)
        ref.advance(u, 0.01)
        np.testing.assert_allclose(fast.q, ref.q, atol=1e-9, rtol=0)
        np.testing.assert_allclose(fast.qd, ref.qd, atol=1e-7, rtol=0)
        np.testing.assert_allclose(fast.integral, ref.integral, atol=1e-9, rtol=0)
        np.testing.assert_allclose(fast.tau, ref.tau, atol=1e-6, rtol=0)
    assert fast.limit_hits == ref.limit_hits > 0
    assert np.any(np.abs(ref.tau) >= ref.tau_max - 1e-12)  # the test did saturate


def test_compiled_period_follows_a_gain_and_step_change():
    fast, ref = DynamicPlant(ROBOT), DynamicPlant(ROBOT, compiled=False)
    gains = PIDGains(kp=PID_LIMITS["kp"][0], ki=PID_LIMITS["ki"][1])  # a corner of the box
    for p in (fast, ref):
        p.reset(Q0)
        p.set_gains(gains)
        p.dt_s = 0.0005
    u = np.array([0.3, -0.2, 0.4, -0.5, 0.6, -0.7])
    for _ in range(30):
        fast.advance(u, 0.01)
        ref.advance(u, 0.01)
    np.testing.assert_allclose(fast.q, ref.q, atol=1e-9, rtol=0)
    # joint 6's stiff loop (kp dt / M near its stability edge) amplifies round-off
    np.testing.assert_allclose(fast.qd, ref.qd, atol=1e-6, rtol=0)


def test_a_long_hold_runs_in_pieces_and_equals_the_python_steps():
    fast, ref = DynamicPlant(ROBOT), DynamicPlant(ROBOT, compiled=False)
    u = np.array([0.2, -0.3, 0.25, 0.4, -0.5, 0.6])
    for p in (fast, ref):
        p.reset(Q0)
        p.advance(u, 0.35)  # 350 steps: 100 + 100 + 100 + 50
    np.testing.assert_allclose(fast.q, ref.q, atol=1e-9, rtol=0)
    np.testing.assert_allclose(fast.qd, ref.qd, atol=1e-6, rtol=0)
