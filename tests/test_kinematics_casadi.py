"""The CasADi chain of the NMPC against Pinocchio: pose, Jacobian, prediction."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from mpclab.core.kinematics_casadi import pose_functions, prediction_function
from mpclab.core.robot import Robot, pose_error

ROBOT = Robot()
FK, JAC = pose_functions(ROBOT.model)

joints = st.lists(st.floats(-1.0, 1.0), min_size=6, max_size=6).map(
    lambda u: ROBOT.limits.lower + (np.array(u) + 1) / 2 * (ROBOT.limits.upper - ROBOT.limits.lower)
)


@settings(max_examples=300, deadline=None)
@given(q=joints)
def test_casadi_pose_equals_pinocchio(q):
    ours = np.asarray(FK(q)).ravel()
    np.testing.assert_allclose(pose_error(ours, ROBOT.pose(q)), 0.0, atol=1e-12)


@settings(max_examples=150, deadline=None)
@given(q=joints)
def test_casadi_jacobian_equals_pinocchio_analytic_jacobian(q):
    pitch = ROBOT.pose(q)[4]
    if abs(np.cos(pitch)) < 0.02:  # Pinocchio side is damped there on purpose
        return
    np.testing.assert_allclose(np.asarray(JAC(q)), ROBOT.analytic_jacobian(q), atol=1e-9)


def test_prediction_function_integrates_the_moves_and_holds_after_m():
    p, m, T = 5, 3, 0.01
    f = prediction_function(ROBOT.model, p, m, T)
    rng = np.random.default_rng(0)
    q0 = np.radians([10, 20, -30, 5, 60, -10])
    U = rng.normal(scale=0.5, size=(6, m))
    Y, S, Q = (np.asarray(x) for x in f(q0, U))
    q = q0.copy()
    for i in range(p):
        q = q + T * U[:, min(i, m - 1)]
        np.testing.assert_allclose(Q[:, i], q, atol=1e-12)
        np.testing.assert_allclose(pose_error(Y[:, i], ROBOT.pose(q)), 0, atol=1e-12)
    # S against central finite differences
    h = 1e-6
    for k in range(6 * m):
        dU = np.zeros(6 * m)
        dU[k] = h
        Yp = np.asarray(f(q0, U + dU.reshape(m, 6).T)[0])
        Ym = np.asarray(f(q0, U - dU.reshape(m, 6).T)[0])
        fd = pose_error(Yp.T, Ym.T).ravel() / (2 * h)
        np.testing.assert_allclose(S[:, k], fd, atol=1e-6)
