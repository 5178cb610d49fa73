"""CasADi expression of the same kinematic chain, for the nonlinear MPC.

Built from the placements Pinocchio read from the URDF (:attr:`RobotModel.chain`), so the
chain is never retyped; tests check it against Pinocchio at random joint angles. Written
here, not taken from ``pinocchio.casadi``: the PyPI ``pin`` wheel is built without it.
"""

from __future__ import annotations

import casadi as ca
from mpclab.core.robot import RobotModel


def _rot(axis: str, angle):
    c, s = ca.cos(angle), ca.sin(angle)
    if axis == "x":
        return ca.vertcat(ca.horzcat(1, 0, 0), ca.horzcat(0, c, -s), ca.horzcat(0, s, c))
    if axis == "y":
        return ca.vertcat(ca.horzcat(c, 0, s), ca.horzcat(0, 1, 0), ca.horzcat(-s, 0, c))
    if axis == "z":
        return ca.vertcat(ca.horzcat(c, -s, 0), ca.horzcat(s, c, 0), ca.horzcat(0, 0, 1))
    raise ValueError(axis)


def tool_transform_expression(model: RobotModel, q: ca.SX) -> tuple[ca.SX, ca.SX]:
    """Symbolic (R (3, 3), p (3,)) of tool0 in base_link at joints q (6,)."""
    R = ca.SX.eye(3)
    p = ca.SX.zeros(3)
    joint = 0
    for rotation, translation, axis in model.chain:
        p = p + R @ ca.DM(translation)
        R = R @ ca.DM(rotation)
        if axis:
            R = R @ _rot(axis, q[joint])
            joint += 1
    return R, p


def rpy_expression(R: ca.SX) -> ca.SX:
    """URDF roll, pitch, yaw (3,) of a rotation R = Rz(yaw) Ry(pitch) Rx(roll)."""
    roll = ca.atan2(R[2, 1], R[2, 2])
    pitch = ca.atan2(-R[2, 0], ca.sqrt(R[0, 0] ** 2 + R[1, 0] ** 2))
    yaw = ca.atan2(R[1, 0], R[0, 0])
    return ca.vertcat(roll, pitch, yaw)


def tool_pose_expression(model: RobotModel, q: ca.SX) -> ca.SX:
    """Symbolic tool0 pose (6,) (x, y, z [m], roll, pitch, yaw [rad], URDF rpy) of q (6,)."""
    R, p = tool_transform_expression(model, q)
    return ca.vertcat(p, rpy_expression(R))


def kinematics_expression(model: RobotModel, q: ca.SX, damping: float | ca.SX = 1e-3) -> dict:
    """Symbolic kinematics of tool0 at q: ``p`` (3,), ``R`` (3, 3), ``rpy`` (3,), the
    geometric Jacobian ``Jg`` (6, 6) (v; omega in the base frame) and the damped analytic
    Jacobian ``Ja`` (6, 6) = blockdiag(I, E(rpy)^+) Jg, the same as
    :meth:`core.robot.Robot.analytic_jacobian` (finite at the rpy singularity)."""
    R, p = tool_transform_expression(model, q)
    rpy = rpy_expression(R)
    Jp = ca.jacobian(p, q)
    dR = ca.jacobian(ca.vec(R), q)
    cols = []
    for i in range(6):
        W = ca.reshape(dR[:, i], 3, 3) @ R.T  # skew(omega_i)
        cols.append(ca.vertcat(W[2, 1], W[0, 2], W[1, 0]))
    Jw = ca.horzcat(*cols)
    pitch, yaw = rpy[1], rpy[2]
    cp, sp, cy, sy = ca.cos(pitch), ca.sin(pitch), ca.cos(yaw), ca.sin(yaw)
    E = ca.vertcat(ca.horzcat(cy * cp, -sy, 0), ca.horzcat(sy * cp, cy, 0), ca.horzcat(-sp, 0, 1))
    lam2 = damping**2 * ca.fmax(0, 1 - ca.fabs(cp) / 1e-2) + 1e-12
    E_pinv = ca.inv(E.T @ E + lam2 * ca.SX.eye(3)) @ E.T
    return {"p": p, "R": R, "rpy": rpy, "Jg": ca.vertcat(Jp, Jw), "Ja": ca.vertcat(Jp, E_pinv @ Jw)}


def analytic_jacobian_expression(model: RobotModel, q: ca.SX, damping: float | ca.SX = 1e-3):
    """Symbolic (pose (6,), Ja (6, 6)); see :func:`kinematics_expression`."""
    k = kinematics_expression(model, q, damping)
    return ca.vertcat(k["p"], k["rpy"]), k["Ja"]


def rpy_to_matrix_expression(rpy) -> ca.SX:
    """R = Rz(yaw) Ry(pitch) Rx(roll)."""
    return _rot("z", rpy[2]) @ _rot("y", rpy[1]) @ _rot("x", rpy[0])


def log3_expression(R) -> ca.SX:
    """The rotation vector (3,) of R (axis * angle, angle in [0, pi]).

    Three branches, each fed only values at which it and its derivatives stay finite (SX
    evaluates both sides of an if_else, also in derivatives):

    * tiny angle: w (1 + |w|^2 / 6), w = vee(R - R^T) / 2 = sin(theta) a;
    * angle up to 90 deg: theta / sin(theta) * w, theta = atan2(|w|, cos(theta));
    * beyond 90 deg (up to 180): the axis from the symmetric part,
      a a^T = ((R + R^T) / 2 - cos(theta) I) / (1 - cos(theta)), exact at every angle,
      its sign taken from w.
    """
    cos_t = (R[0, 0] + R[1, 1] + R[2, 2] - 1) / 2
    w = ca.vertcat(R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]) / 2
    s2 = ca.sumsqr(w)
    tiny = s2 < 1e-12
    wide = cos_t < 0
    small_branch = w * (1 + s2 / 6)
    s2_safe = ca.if_else(tiny, 1.0, s2)
    sin_t = ca.sqrt(s2_safe)
    regular = ca.atan2(sin_t, ca.if_else(tiny, 1.0, cos_t)) / sin_t * w
    c_safe = ca.if_else(wide, cos_t, -0.5)
    theta_w = ca.acos(ca.fmax(c_safe, -1 + 1e-12))
    M = ((R + R.T) / 2 - c_safe * ca.SX.eye(3)) / (1 - c_safe)
    d0, d1, d2 = M[0, 0], M[1, 1], M[2, 2]
    col = ca.if_else(
        ca.logic_and(d0 >= d1, d0 >= d2), M[:, 0], ca.if_else(d1 >= d2, M[:, 1], M[:, 2])
    )
    axis = col / ca.sqrt(ca.fmax(ca.sumsqr(col), 1e-24))
    axis = ca.if_else(ca.dot(axis, w) < 0, -axis, axis)
    return ca.if_else(wide, theta_w * axis, ca.if_else(tiny, small_branch, regular))


def exp3_expression(w) -> ca.SX:
    """Rodrigues: the rotation matrix of the rotation vector w (3,)."""
    theta2 = ca.sumsqr(w)
    theta = ca.sqrt(theta2 + 1e-30)
    K = ca.vertcat(
        ca.horzcat(0, -w[2], w[1]), ca.horzcat(w[2], 0, -w[0]), ca.horzcat(-w[1], w[0], 0)
    )
    small = theta2 < 1e-10
    a = ca.if_else(small, 1 - theta2 / 6, ca.sin(theta) / theta)
    b = ca.if_else(small, 0.5 - theta2 / 24, (1 - ca.cos(theta)) / theta2)
    return ca.SX.eye(3) + a * K + b * (K @ K)


def pose_functions(model: RobotModel) -> tuple[ca.Function, ca.Function]:
    """(fk, jac): CasADi functions q -> pose (6,) and q -> d pose / dq (6, 6)."""
    q = ca.SX.sym("q", 6)
    pose = tool_pose_expression(model, q)
    fk = ca.Function("fk", [q], [pose], ["q"], ["pose"])
    jac = ca.Function("pose_jacobian", [q], [ca.jacobian(pose, q)], ["q"], ["J"])
    return fk, jac


def prediction_function(
    model: RobotModel, horizon: int, control_horizon: int, sample_time_s: float
) -> ca.Function:
    """The NMPC's prediction and its linearisation in one compiled function.

    Inputs: ``q0`` (6,) measured joints [rad], ``U`` (6, m) joint-speed moves [rad/s]
    (held after the control horizon m). Outputs: ``Y`` (6, p) predicted poses
    y(k+1..k+p) = fk(q0 + T * sum_{j<=i} u(k+j)), ``S`` (6p, 6m) = dvec(Y)/dvec(U),
    ``Q`` (6, p) predicted joints.
    """
    q0 = ca.SX.sym("q0", 6)
    U = ca.SX.sym("U", 6, control_horizon)
    ys, qs = [], []
    q = q0
    for i in range(horizon):
        q = q + sample_time_s * U[:, min(i, control_horizon - 1)]
        qs.append(q)
        ys.append(tool_pose_expression(model, q))
    Y = ca.horzcat(*ys)
    S = ca.jacobian(ca.vec(Y), ca.vec(U))
    return ca.Function("prediction", [q0, U], [Y, S, ca.horzcat(*qs)], ["q0", "U"], ["Y", "S", "Q"])
