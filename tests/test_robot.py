"""The robot model: URDF kinematics against an independent joint-table model, Jacobians
against finite differences, limits as the facts give them."""

import math

import numpy as np
import pinocchio as pin
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from mpclab.core.robot import (
    MAX_REACH_M,
    SHOULDER_M,
    WRIST_OFFSET_M,
    Robot,
    pose_error,
    wrap_angle,
)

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


def _rpy_rate_matrix(rpy):
    """The oracle: E(rpy) with omega = E d(rpy)/dt, omega in the base frame, for
    R = Rz(yaw) Ry(pitch) Rx(roll) (the hand-written matrix core/robot.py used before it
    called pin.rpy.computeRpyJacobian)."""
    _, pitch, yaw = rpy
    cp, sp = np.cos(pitch), np.sin(pitch)
    cy, sy = np.cos(yaw), np.sin(yaw)
    return np.array([[cy * cp, -sy, 0.0], [sy * cp, cy, 0.0], [-sp, 0.0, 1.0]])


def _analytic_jacobian(robot, q, damping=1e-3):
    """The oracle: the analytic Jacobian on the hand-written E (the code it replaces)."""
    J = robot.geometric_jacobian(q)
    rpy = robot.pose(q)[3:]
    E = _rpy_rate_matrix(rpy)
    cp = abs(np.cos(rpy[1]))
    if cp > 1e-2:
        E_inv = np.linalg.inv(E)
    else:
        lam2 = damping**2 * (1.0 - cp / 1e-2) + 1e-12
        E_inv = np.linalg.solve(E.T @ E + lam2 * np.eye(3), E.T)
    return np.vstack([J[:3], E_inv @ J[3:]])


angles = st.floats(-math.pi, math.pi)


@settings(max_examples=300, deadline=None)
@given(roll=angles, pitch=angles, yaw=angles)
def test_pinocchio_rpy_jacobian_is_the_base_frame_rate_matrix(roll, pitch, yaw):
    rpy = np.array([roll, pitch, yaw])
    E = _rpy_rate_matrix(rpy)
    for frame in (pin.LOCAL_WORLD_ALIGNED, pin.WORLD):  # the same for an angular velocity
        np.testing.assert_allclose(pin.rpy.computeRpyJacobian(rpy, frame), E, atol=1e-15)
    if abs(math.cos(pitch)) > 1e-3:  # det(E) = cos(pitch)
        E_inv = pin.rpy.computeRpyJacobianInverse(rpy, pin.LOCAL_WORLD_ALIGNED)
        np.testing.assert_allclose(E_inv, np.linalg.inv(E), atol=1e-12 / abs(math.cos(pitch)))
    # not the tool frame: LOCAL is the same omega expressed in tool0, R^T E
    R = _rot("z", yaw) @ _rot("y", pitch) @ _rot("x", roll)
    np.testing.assert_allclose(pin.rpy.computeRpyJacobian(rpy, pin.LOCAL), R.T @ E, atol=1e-15)


def test_rpy_jacobian_maps_rpy_rates_to_angular_velocity():
    rpy = np.array([0.3, -0.4, 1.1])
    h = 1e-7
    rates = np.array([0.2, -0.5, 0.7])

    def R(a):
        return _rot("z", a[2]) @ _rot("y", a[1]) @ _rot("x", a[0])

    w = pin.log3(R(rpy + h * rates) @ R(rpy).T) / h
    E = pin.rpy.computeRpyJacobian(rpy, pin.LOCAL_WORLD_ALIGNED)
    np.testing.assert_allclose(E @ rates, w, atol=1e-6)


def test_analytic_jacobian_equals_the_hand_written_rate_matrix_version(robot):
    rng = np.random.default_rng(5)
    qs = [rng.uniform(robot.limits.lower, robot.limits.upper) for _ in range(200)]
    qs += [np.zeros(6), np.radians([0, 0, 0, 0, 89.7, 0])]  # pitch 90 deg (damped) and near
    for q in qs:
        np.testing.assert_allclose(
            robot.analytic_jacobian(q), _analytic_jacobian(robot, q), rtol=1e-9, atol=1e-9
        )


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


def _clipped_dls_ik(robot, target, q_init, iterations=200, tol=1e-7):
    """The oracle: the clipped damped least-squares IK core/robot.py used before it called
    scipy.optimize.least_squares with bounds (it stalls when a step is clipped at a limit)."""
    q = np.array(q_init, dtype=float)
    for _ in range(iterations):
        err = pose_error(target, robot.pose(q))
        if np.linalg.norm(err) < tol:
            return q, True
        J = robot.analytic_jacobian(q)
        dq = J.T @ np.linalg.solve(J @ J.T + 1e-6 * np.eye(6), err)
        q = np.clip(q + dq, robot.limits.lower, robot.limits.upper)
    return q, bool(np.linalg.norm(pose_error(target, robot.pose(q))) < tol)


@pytest.mark.parametrize("at_limit", [False, True], ids=["inside", "one_joint_at_a_limit"])
def test_bounded_ik_reaches_random_reachable_poses_within_the_ranges(robot, at_limit):
    """Targets from FK of random joints in range (one of them on its lower or upper limit,
    where the solution sits on the bound), seeds up to 0.5 rad away per joint, away from
    kinematic singularities: the bounded least squares reaches every one within the ranges,
    every target the clipped DLS reaches, and more than it."""
    from mpclab.core.robot import NEAR_SINGULAR_CONDITION

    lower, upper = robot.limits.lower, robot.limits.upper
    rng = np.random.default_rng(11)
    reached_new = reached_old = n = 0
    while n < 60:
        q_true = rng.uniform(lower, upper)
        j = rng.integers(0, 6)
        if at_limit:
            q_true[j] = lower[j] if rng.random() < 0.5 else upper[j]
        if robot.jacobian_condition(q_true) > NEAR_SINGULAR_CONDITION:
            continue
        n += 1
        target = robot.pose(q_true)
        seed = np.clip(q_true + rng.uniform(-0.5, 0.5, 6), lower, upper)
        q, ok = robot.inverse_kinematics(target, seed)
        assert np.all(q >= lower) and np.all(q <= upper), (q, lower, upper)
        assert ok, (np.degrees(q_true), np.degrees(seed))
        # the pose reached, measured independently of the solver's own residual
        np.testing.assert_allclose(robot.tool_transform(q).translation, target[:3], atol=1e-7)
        np.testing.assert_allclose(pose_error(target, robot.pose(q))[3:], 0.0, atol=1e-6)
        _, ok_old = _clipped_dls_ik(robot, target, seed)
        reached_new += ok
        reached_old += ok_old
    assert reached_new == n > reached_old


def test_bounded_ik_solution_on_a_limit_stays_on_it(robot):
    """A target whose solution has joint 3 on its upper limit (70 deg), from a seed 25 deg
    inside the range: the answer is that q, on the bound, not past it."""
    q_true = np.radians([20.0, 30.0, 70.0, 40.0, 60.0, -30.0])
    q_true[2] = robot.limits.upper[2]
    target = robot.pose(q_true)
    q, ok = robot.inverse_kinematics(target, q_true + np.radians([10, -10, -25, 10, -10, 10]))
    assert ok
    assert q[2] <= robot.limits.upper[2]
    np.testing.assert_allclose(q, q_true, atol=1e-6)


def test_reach_measures_the_wrist_centre_behind_tool0(robot):
    """wrist_distance_m against the hand-written tool z axis reach() used before it read
    the third column of pin.rpy.rpyToMatrix."""
    rng = np.random.default_rng(2)
    for _ in range(20):
        target = np.concatenate([rng.uniform(-0.8, 0.8, 3), rng.uniform(-math.pi, math.pi, 3)])
        roll, pitch, yaw = target[3:]
        cr, sr, cp, sp = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch)
        cy, sy = math.cos(yaw), math.sin(yaw)
        z_tool = np.array([cy * sp * cr + sy * sr, sy * sp * cr - cy * sr, cp * cr])
        expected = np.linalg.norm(target[:3] - WRIST_OFFSET_M * z_tool - SHOULDER_M)
        r = robot.reach(target, np.zeros(6), iterations=20)
        assert r["wrist_distance_m"] == pytest.approx(expected, abs=1e-15)
        if expected > MAX_REACH_M:
            assert r["reachable"] is False and r["residual"] is None
