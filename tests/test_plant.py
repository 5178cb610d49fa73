"""The plants: ideal integration exactly, the PID loops tracking, gravity held, hard stops."""

import numpy as np
import pytest

from core.plant import DynamicPlant, IdealPlant, PIDGains
from core.robot import Robot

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
