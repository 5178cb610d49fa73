"""The robot model: URDF kinematics against an independent joint-table model, Jacobians
against finite differences, limits as the facts give them."""

import math

import numpy as np
import pinocchio as pin
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from mpclab.core.robot import Robot, pose_error, rpy_rate_matrix, wrap_angle

# The joint table of the facts file, typed here independently of the URDF:
# (origin xyz in parent [m], axis), all origin rpy 0; tool0 = rpy (0, 90 deg, 0).
JOINT_TABLE = [
    ((0, 0, 0), "z"),
    ((0, 0, 0.29), "y"),
    ((0, 0, 0.27), "y"),
    ((0, 0, 0.07), "x"),
    ((0.302, 0, 0), "y"),
    ((0.072, 0, 0), "x"),
]
RANGES_DEG = [(-165, 165), (-110, 110), (-110, 70), (-160, 160), (-120, 120), (-400, 400)]
SPEEDS_DEG = [250, 250, 250, 320, 320, 420]


def _rot(axis, a):
    c, s = math.cos(a), math.sin(a)
    return {
        "x": np.array([[1, 0, 0], [0, c, -s], [0, s, c]]),
        "y": np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]),
        "z": np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]),
    }[axis]


def table_fk(q):
    """Homogeneous transforms straight from the joint table."""
    T = np.eye(4)
    for (xyz, axis), qi in zip(JOINT_TABLE, q, strict=True):
        step = np.eye(4)
        step[:3, 3] = xyz
        step[:3, :3] = _rot(axis, qi)
        T = T @ step
    tool = np.eye(4)
    tool[:3, :3] = _rot("y", math.pi / 2)
    return T @ tool


joint_vectors = st.lists(st.floats(-1.0, 1.0), min_size=6, max_size=6).map(lambda v: np.array(v))


@pytest.fixture(scope="module")
def robot():
    return Robot()


def test_zero_pose_matches_the_facts(robot):
    T = robot.tool_transform(np.zeros(6))
    np.testing.assert_allclose(T.translation, [0.374, 0.0, 0.630], atol=1e-12)
    np.testing.assert_allclose(T.rotation[:, 2], [1.0, 0.0, 0.0], atol=1e-12)  # z along base x


def test_tool_points_down_at_q5_90(robot):
    T = robot.tool_transform(np.radians([0, 0, 0, 0, 90, 0]))
    np.testing.assert_allclose(T.rotation[:, 2], [0.0, 0.0, -1.0], atol=1e-9)


@settings(max_examples=200, deadline=None)
@given(u=joint_vectors)
def test_urdf_fk_equals_joint_table_fk(u):
    robot = Robot()
    q = robot.limits.lower + (u + 1) / 2 * (robot.limits.upper - robot.limits.lower)
    T = robot.tool_transform(q)
    ref = table_fk(q)
    np.testing.assert_allclose(T.translation, ref[:3, 3], atol=1e-12)
    np.testing.assert_allclose(T.rotation, ref[:3, :3], atol=1e-12)


def test_pose_rpy_reconstructs_rotation(robot):
    rng = np.random.default_rng(3)
    for _ in range(100):
        q = rng.uniform(robot.limits.lower, robot.limits.upper)
        roll, pitch, yaw = robot.pose(q)[3:]
        R = _rot("z", yaw) @ _rot("y", pitch) @ _rot("x", roll)
        np.testing.assert_allclose(R, robot.tool_transform(q).rotation, atol=1e-9)


def test_limits_come_from_the_urdf_rounded_towards_zero(robot):
    lim = robot.limits
    for i, ((lo, hi), v) in enumerate(zip(RANGES_DEG, SPEEDS_DEG, strict=True)):
        # never wider than the facts, and within 1e-4 rad of them
        assert math.radians(lo) <= lim.lower[i] < math.radians(lo) + 1e-4
        assert math.radians(hi) - 1e-4 < lim.upper[i] <= math.radians(hi)
        assert math.radians(v) - 1e-4 < lim.velocity[i] <= math.radians(v)
    assert np.all(lim.effort > 0)


def test_inertias_from_the_facts(robot):
    model = robot.model.model
    masses = [model.inertias[j].mass for j in range(1, 7)]
    np.testing.assert_allclose(masses, [3.067, 3.909, 2.944, 1.328, 0.546, 0.137])


@settings(max_examples=60, deadline=None)
@given(u=joint_vectors)
def test_geometric_jacobian_matches_finite_differences(u):
    robot = Robot()
    q = 0.8 * u * np.minimum(np.abs(robot.limits.lower), robot.limits.upper)
    J = robot.geometric_jacobian(q)
    h = 1e-6
    T0 = robot.tool_transform(q).copy()
    for i in range(6):
        dq = np.zeros(6)
        dq[i] = h
        T1 = robot.tool_transform(q + dq)
        v = (T1.translation - T0.translation) / h
        w = pin.log3(T1.rotation @ T0.rotation.T) / h  # base-frame angular velocity
        np.testing.assert_allclose(J[:3, i], v, atol=1e-5)
        np.testing.assert_allclose(J[3:, i], w, atol=1e-5)


@settings(max_examples=60, deadline=None)
@given(u=joint_vectors)
def test_analytic_jacobian_is_the_derivative_of_the_pose(u):
    robot = Robot()
    q = 0.8 * u * np.minimum(np.abs(robot.limits.lower), robot.limits.upper)
    pose = robot.pose(q)
    if abs(math.cos(pose[4])) < 0.05:  # the rpy singularity: covered by its own test
        return
    J = robot.analytic_jacobian(q)
    h = 1e-6
    for i in range(6):
        dq = np.zeros(6)
        dq[i] = h
        fd = pose_error(robot.pose(q + dq), robot.pose(q - dq)) / (2 * h)
        np.testing.assert_allclose(J[:, i], fd, atol=2e-5 / max(abs(math.cos(pose[4])), 0.1))


def test_analytic_jacobian_stays_finite_at_the_rpy_singularity(robot):
    J = robot.analytic_jacobian(np.zeros(6))  # q = 0: pitch = 90 deg
    assert np.all(np.isfinite(J))


def test_rpy_rate_matrix_maps_rpy_rates_to_angular_velocity():
    rpy = np.array([0.3, -0.4, 1.1])
    h = 1e-7
    rates = np.array([0.2, -0.5, 0.7])

    def R(a):
        return _rot("z", a[2]) @ _rot("y", a[1]) @ _rot("x", a[0])

    w = pin.log3(R(rpy + h * rates) @ R(rpy).T) / h
    np.testing.assert_allclose(rpy_rate_matrix(rpy) @ rates, w, atol=1e-6)


@given(a=st.floats(-1e3, 1e3))
def test_wrap_angle_lands_in_the_half_open_interval(a):
    w = wrap_angle(a)
    assert -math.pi < w <= math.pi
    assert math.isclose(math.cos(w), math.cos(a), abs_tol=1e-9)
    assert math.isclose(math.sin(w), math.sin(a), abs_tol=1e-9)


def test_wrap_angle_keeps_pi_and_maps_minus_pi_to_pi():
    assert wrap_angle(math.pi) == math.pi
    assert wrap_angle(-math.pi) == math.pi
    np.testing.assert_allclose(
        wrap_angle(np.radians([179, 181, -181, 540])), np.radians([179, -179, 179, 180]), atol=1e-12
    )


def test_pose_error_wraps_through_180_degrees():
    target = np.array([0, 0, 0, math.pi, 0, 0])
    pose = np.array([0, 0, 0, math.radians(-179), 0, 0])
    np.testing.assert_allclose(pose_error(target, pose)[3], math.radians(-1), atol=1e-12)


def test_inverse_kinematics_reaches_the_standard_target(robot):
    from mpclab.core.simulation import STANDARD_START_DEG, STANDARD_TARGET

    q, ok = robot.inverse_kinematics(STANDARD_TARGET, np.radians(STANDARD_START_DEG))
    assert ok and robot.within_limits(q)
