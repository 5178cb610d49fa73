"""CasADi expression of the arm's rigid-body dynamics, and the plant's control period as one
compiled function.

The dynamics are a second, independent implementation beside Pinocchio's (tests check the
inverse dynamics against ``pin.rnea``, the mass matrix against ``pin.crba`` and the forward
dynamics against ``pin.aba`` at random states): the classical recursive Newton-Euler
algorithm over the chain Pinocchio read from the URDF (:attr:`RobotModel.chain`) with the
link inertias Pinocchio holds (mass, centre of mass and rotational inertia about it, in the
joint frame), the mass matrix as its columns M e_j = RNEA(q, 0, e_j) without gravity, and
the accelerations by a Cholesky solve of M. Written here, not taken from
``pinocchio.casadi``: the PyPI ``pin`` wheel is built without it.

:func:`plant_period_function` unrolls :class:`core.plant.DynamicPlant`'s 1 kHz step (PID
with gravity feed-forward, torque limits, clamping anti-windup, semi-implicit Euler, joint
ranges) over one control period: one call per 10 ms instead of ten Python steps.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
from mpclab.core.kinematics_casadi import _rot
from mpclab.core.native import cholesky_solve, compiled_cached
from mpclab.core.robot import RobotModel

_AXES = {"x": (1.0, 0.0, 0.0), "y": (0.0, 1.0, 0.0), "z": (0.0, 0.0, 1.0)}

# state layout of the plant period: q, qd, integral, tau (of the last step), prev_error
STATE_SLICES = {
    "q": slice(0, 6),
    "qd": slice(6, 12),
    "integral": slice(12, 18),
    "tau": slice(18, 24),
    "prev_error": slice(24, 30),
}
N_STATE = 30
# params: kp, ki, kd, tau_max, lower, upper (6 each), use_kd, dt
PLANT_PARAM_SLICES = {
    "kp": slice(0, 6),
    "ki": slice(6, 12),
    "kd": slice(12, 18),
    "tau_max": slice(18, 24),
    "lower": slice(24, 30),
    "upper": slice(30, 36),
    "use_kd": slice(36, 37),
    "dt": slice(37, 38),
}
N_PLANT_PARAMS = 38


def _links(model: RobotModel):
    """Per joint: (R (3, 3) rotation of the joint frame at q = 0 in its parent's joint frame,
    p (3,) its origin there, axis (3,), mass, com (3,), inertia about the com (3, 3))."""
    pin_model = model.model
    out = []
    for j, (rotation, translation, axis) in enumerate(model.chain[:-1], start=1):
        inertia = pin_model.inertias[j]
        out.append(
            (
                np.asarray(rotation),
                np.asarray(translation),
                axis,
                float(inertia.mass),
                np.asarray(inertia.lever),
                np.asarray(inertia.inertia),
            )
        )
    return out


def rnea_expression(model: RobotModel, q, qd, qdd, gravity: bool = True):
    """Joint torques (6,) [N m] that give accelerations qdd at (q, qd): classical recursive
    Newton-Euler in the joint frames (gravity as an upward acceleration of the base)."""
    links = _links(model)
    g = np.asarray(model.model.gravity.linear) if gravity else np.zeros(3)
    w = ca.SX.zeros(3)
    dw = ca.SX.zeros(3)
    a = ca.DM(-g)  # linear acceleration of the frame origin
    frames = []
    for i, (R0, p, axis, mass, com, inertia) in enumerate(links):
        R = ca.DM(R0) @ _rot(axis, q[i])  # child frame in the parent frame
        z = ca.DM(_AXES[axis])
        Rt = R.T
        w_in = Rt @ w
        a = Rt @ (a + ca.cross(dw, ca.DM(p)) + ca.cross(w, ca.cross(w, ca.DM(p))))
        w = w_in + z * qd[i]
        dw = Rt @ dw + z * qdd[i] + ca.cross(w_in, z * qd[i])
        c = ca.DM(com)
        a_c = a + ca.cross(dw, c) + ca.cross(w, ca.cross(w, c))
        I_c = ca.DM(inertia)
        F = mass * a_c
        N = I_c @ dw + ca.cross(w, I_c @ w)
        frames.append((R, ca.DM(p), c, F, N, z))
    tau = [ca.SX(0.0)] * len(links)  # placeholders, each written below
    f_next = ca.SX.zeros(3)
    n_next = ca.SX.zeros(3)
    R_next = ca.DM.eye(3)
    p_next = ca.DM.zeros(3)
    for i in reversed(range(len(links))):
        R, p, c, F, N, z = frames[i]
        f_child = R_next @ f_next
        n = N + ca.cross(c, F) + R_next @ n_next + ca.cross(p_next, f_child)
        f = F + f_child
        tau[i] = ca.dot(z, n)
        f_next, n_next, R_next, p_next = f, n, R, p
    return ca.vertcat(*tau)


def mass_matrix_expression(model: RobotModel, q):
    """Joint-space mass matrix M(q) (6, 6) [kg m^2], column j = RNEA(q, 0, e_j) without
    gravity."""
    zero = ca.SX.zeros(6)
    cols = [
        rnea_expression(model, q, zero, ca.DM(np.eye(6)[:, j]), gravity=False) for j in range(6)
    ]
    M = ca.horzcat(*cols)
    return (M + M.T) / 2


def forward_dynamics_expression(model: RobotModel, q, qd, tau):
    """Joint accelerations (6,) [rad/s^2]: M(q)^-1 (tau - RNEA(q, qd, 0))."""
    bias = rnea_expression(model, q, qd, ca.SX.zeros(6), gravity=True)
    return cholesky_solve(mass_matrix_expression(model, q), tau - bias)


def plant_step_expression(model: RobotModel, x, u_ref, prm):
    """One DynamicPlant step (see :meth:`core.plant.DynamicPlant._substep`) on the state x
    (N_STATE,) with the joint-speed reference u_ref (6,); returns (x', limit hit 0/1)."""
    S, P = STATE_SLICES, {k: prm[s] for k, s in PLANT_PARAM_SLICES.items()}
    q, qd, integral, prev = x[S["q"]], x[S["qd"]], x[S["integral"]], x[S["prev_error"]]
    dt, lo, hi, tau_max = P["dt"], P["lower"], P["upper"], P["tau_max"]
    error = u_ref - qd
    gravity = rnea_expression(model, q, ca.SX.zeros(6), ca.SX.zeros(6), gravity=True)
    tau_raw = gravity + P["kp"] * error + P["ki"] * integral
    tau_raw = tau_raw + P["use_kd"] * (P["kd"] * ((error - prev) / dt))
    prev_new = ca.if_else(P["use_kd"] > 0, error, prev)
    tau = ca.fmin(ca.fmax(tau_raw, -tau_max), tau_max)
    saturated = ca.fabs(tau_raw) > tau_max
    hold = ca.logic_or(
        ca.logic_and(saturated, ca.sign(error) == ca.sign(tau_raw)),
        ca.logic_or(ca.logic_and(q <= lo, error < 0), ca.logic_and(q >= hi, error > 0)),
    )
    integral_new = ca.if_else(hold, integral, integral + error * dt)
    qdd = forward_dynamics_expression(model, q, qd, tau)
    qd_new = qd + dt * qdd
    q_new = q + dt * qd_new
    below, above = q_new < lo, q_new > hi
    hit = ca.mmax(ca.logic_or(below, above))
    qd_new = ca.if_else(below, ca.fmax(qd_new, 0), ca.if_else(above, ca.fmin(qd_new, 0), qd_new))
    q_new = ca.fmin(ca.fmax(q_new, lo), hi)
    x_new = ca.vertcat(q_new, qd_new, integral_new, tau, prev_new)
    return x_new, hit


def plant_period_function(model: RobotModel, steps: int) -> ca.Function:
    """(x (N_STATE,), u_ref (6,), params (N_PLANT_PARAMS,)) -> (x after ``steps`` plant
    steps, the number of steps at which a joint hit its range limit). The step is one SX
    function called ``steps`` times (small generated code, quick to compile)."""
    xs = ca.SX.sym("xs", N_STATE)
    us = ca.SX.sym("us", 6)
    ps = ca.SX.sym("ps", N_PLANT_PARAMS)
    x_next, hit = plant_step_expression(model, xs, us, ps)
    step = ca.Function("mpclab_plant_step", [xs, us, ps], [x_next, hit])
    x = ca.MX.sym("x", N_STATE)
    u_ref = ca.MX.sym("u_ref", 6)
    prm = ca.MX.sym("params", N_PLANT_PARAMS)
    state = x
    hits: ca.MX | int = 0
    for _ in range(steps):
        state, h = step(state, u_ref, prm)
        hits = hits + h
    return ca.Function(
        f"mpclab_plant_{steps}",
        [x, u_ref, prm],
        [state, hits],
        ["x", "u_ref", "params"],
        ["x_next", "hits"],
    )


def plant_function(model: RobotModel, steps: int) -> ca.Function:
    """The plant period function for ``steps`` steps, compiled and cached (the virtual
    machine's while a background compile runs; later calls get the compiled one)."""
    return compiled_cached(
        ("plant", model.digest, int(steps)), lambda: plant_period_function(model, steps)
    )
