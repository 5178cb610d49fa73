"""The MPC's QP built by one compiled CasADi function per controller kind.

Every controller's prediction is affine in the moves, ``Y = c + S u``, with the block
structure ``S[i, j] = T * Lc[i, j] * J_i`` (``Lc`` counts how often move j enters stage i,
``J_i`` the (6, 6) Jacobian used at stage i):

* ``lmpc``: J_i = B, given (the Jacobian at the linearisation point); c_i = y(k).
* ``ampc``: J_i = J(q(k)) at the measured joints; c_i = y(k).
* ``nmpc``: J_i = J(q_bar_i) along the joints the guess U_bar predicts, c_i = fk(q_bar_i)
  - S_i U_bar: the Gauss-Newton linearisation of y = fk(q(k) + T sum u).

One function maps (q, r, u_prev, lin, params) to the dense QP data (H, f, A, bounds) of
:mod:`core.controllers.qp` plus (c, S, error0); horizons are structural, every weight, bound
and the sample time are inputs, so a weight change needs no new function. The function is
compiled to C once and cached on disk (``$MPCLAB_CACHE_DIR``, else ``~/.cache/mpclab``); where
no C compiler is found it runs in CasADi's virtual machine instead (slower, same numbers).
Calls go through preallocated buffers (``Function.buffer()``): no per-call conversion.
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
from mpclab.core.kinematics_casadi import (
    exp3_expression,
    kinematics_expression,
    log3_expression,
    rpy_expression,
    rpy_to_matrix_expression,
)
from mpclab.core.native import (  # noqa: F401  (Buffered, cache_dir, set_background_compile: re-exported)
    Buffered,
    cache_dir,
    cholesky_solve,
    compiled_cached,
    is_built,
    set_background_compile,
)
from mpclab.core.robot import RobotModel

INF = 1e30
KINDS = ("lmpc", "ampc", "nmpc")
ORIENTATIONS = ("rpy", "log")

# params layout: wy(6) wu(6) wdu(6) rho(1) umax(6) dumax(6) ylo(6) yhi(6) T(1) damping(1)
#                qlo(6) qhi(6) brake(6)
PARAM_SLICES = {
    "wy": slice(0, 6),
    "wu": slice(6, 12),
    "wdu": slice(12, 18),
    "rho": slice(18, 19),
    "umax": slice(19, 25),
    "dumax": slice(25, 31),
    "ylo": slice(31, 37),
    "yhi": slice(37, 43),
    "T": slice(43, 44),
    "damping": slice(44, 45),
    "qlo": slice(45, 51),
    "qhi": slice(51, 57),
    "brake": slice(57, 63),
}
N_PARAMS = 63


QP_PATH_COMPILED = "compiled"
QP_PATH_NUMERIC = "numeric"
QP_PATHS = (QP_PATH_COMPILED, QP_PATH_NUMERIC)
#: The largest (control horizon, prediction horizon) the compiled symbolic builder is used
#: for, per kind; beyond them the numeric condensing (:mod:`core.controllers.numeric`).
COMPILED_MAX = {"lmpc": (3, 10), "ampc": (3, 10), "nmpc": (3, 5)}


def compiled_fits(kind: str, p: int, m: int) -> bool:
    """Whether the compiled builder is the path for this horizon (see :data:`COMPILED_MAX`)."""
    m_max, p_max = COMPILED_MAX[kind]
    return m <= m_max and p <= p_max


def _wrap(a):
    return ca.atan2(ca.sin(a), ca.cos(a))


def _structure(p: int, m: int):
    block = np.zeros((p, m))
    block[np.arange(p), np.minimum(np.arange(p), m - 1)] = 1.0
    cumulative = np.cumsum(block, axis=0)
    diff = np.eye(m) - np.eye(m, k=-1)
    return block, cumulative, diff


def lin_size(kind: str, m: int) -> int:
    return {"lmpc": 36, "ampc": 1, "nmpc": 6 * m}[kind]


def stage_function(model: RobotModel, orientation: str, r=None, prm=None) -> ca.Function:
    """One stage of every prediction: (q (6,), r (6,), params) -> (the output coordinates y
    (6,), the tracking error r - y (6,) with wrapped angles or the rotation-log error, the
    Jacobian dy/dq (6, 6)): the analytic one for "rpy", the geometric one for "log"."""
    r = ca.SX.sym("r", 6) if r is None else r
    prm = ca.SX.sym("params", N_PARAMS) if prm is None else prm
    qs = ca.SX.sym("qs", 6)
    kin = kinematics_expression(model, qs, prm[PARAM_SLICES["damping"]])
    if orientation == "rpy":
        err_s = r - ca.vertcat(kin["p"], kin["rpy"])
        err_s = ca.vertcat(err_s[:3], _wrap(err_s[3:]))
        jac_s = kin["Ja"]
    else:
        rot_err = log3_expression(rpy_to_matrix_expression(r[3:]) @ kin["R"].T)
        err_s = ca.vertcat(r[:3] - kin["p"], rot_err)
        jac_s = kin["Jg"]
    y_s = ca.vertcat(r[:3] - err_s[:3], kin["rpy"] if orientation == "rpy" else -err_s[3:])
    return ca.Function(f"mpclab_stage_{orientation}", [qs, r, prm], [y_s, err_s, jac_s])


def build_qp_function(
    model: RobotModel, kind: str, p: int, m: int, bounded: tuple[int, ...], orientation: str = "rpy"
) -> ca.Function:
    """The symbolic QP builder; see the module docstring. Outputs (numpy shapes when read
    through :class:`Buffered`): H (n, n), f (n,), A (rows, n), bu (n + rows,),
    bl (n + rows,), c (6p,), S (6p, 6m), error0 (6p,), z_unc (n,) the unconstrained
    minimiser, violation (1,) its largest constraint violation.

    ``orientation``: "rpy" (the paper: the outputs are roll, pitch, yaw and the analytic
    Jacobian predicts them) or "log" (the orientation error is the rotation vector
    log(R_target R^T) and the geometric Jacobian predicts it: no representation singularity;
    the angular entries of c are then minus that error, so c + error0 = 0 there)."""
    if kind not in KINDS:
        raise ValueError(kind)
    if orientation not in ORIENTATIONS:
        raise ValueError(orientation)
    n_u = 6 * m
    q = ca.SX.sym("q", 6)
    r = ca.SX.sym("r", 6)
    u_prev = ca.SX.sym("u_prev", 6)
    lin = ca.SX.sym("lin", lin_size(kind, m))
    prm = ca.SX.sym("params", N_PARAMS)
    P = {k: prm[s] for k, s in PARAM_SLICES.items()}
    T = P["T"]
    block, cumulative, diff = _structure(p, m)

    pose_jac = stage_function(model, orientation, r, prm)

    # stage Jacobians J_i, nominal outputs y_hat_i, affine offsets
    if kind == "nmpc":
        U_bar = ca.reshape(lin, 6, m)
        qbar = q
        J_st, y_hat, err = [], [], []
        for i in range(p):
            qbar = qbar + T * U_bar[:, min(i, m - 1)]
            yi, ei, Ji = pose_jac(qbar, r, prm)
            J_st.append(Ji)
            y_hat.append(yi)
            err.append(ei)
    else:
        y0, e0, J0 = pose_jac(q, r, prm)
        J = ca.reshape(lin, 6, 6) if kind == "lmpc" else J0
        J_st = [J] * p
        y_hat = [y0] * p
        err = [e0] * p

    rows = []
    for i in range(p):
        rows.append(ca.horzcat(*[T * float(cumulative[i, j]) * J_st[i] for j in range(m)]))
    S = ca.vertcat(*rows)  # (6p, 6m)
    y_hat_v = ca.vertcat(*y_hat)
    err_v = ca.vertcat(*err)
    if kind == "nmpc":
        Su = S @ ca.vec(U_bar)
        c = y_hat_v - Su
        error0 = Su + err_v
    else:
        c = y_hat_v
        error0 = err_v

    # Hessian and gradient from the block structure, without forming S^T Q S densely:
    # H_jk = 2 T^2 sum_i Lc_ij Lc_ik J_i^T Q J_i,   f_j = -2 T sum_i Lc_ij J_i^T Q e0_i
    Q = ca.diag(P["wy"] ** 2)
    rd = ca.repmat(P["wdu"] ** 2, m, 1)
    H_const = ca.kron(ca.DM(block.T @ block), ca.diag(P["wu"] ** 2)) + ca.kron(
        ca.DM(diff.T @ diff), ca.diag(P["wdu"] ** 2)
    )
    distinct = 1 if kind != "nmpc" else p
    G = [J_st[i].T @ Q @ J_st[i] for i in range(distinct)]
    g = [J_st[i].T @ Q @ error0[6 * i : 6 * i + 6] for i in range(p)]
    blocks: list[list[ca.SX | float]] = [[0.0] * m for _ in range(m)]  # each written below
    for j in range(m):
        for k in range(m):
            acc: ca.SX | float
            if kind == "nmpc":
                acc = 0
                for i in range(p):
                    w = float(cumulative[i, j] * cumulative[i, k])
                    if w:
                        acc = acc + w * G[i]
            else:
                acc = float(cumulative[:, j] @ cumulative[:, k]) * G[0]
            blocks[j][k] = acc
    Huu = 2 * (T**2) * ca.vertcat(*[ca.horzcat(*row) for row in blocks]) + 2 * H_const
    grad: list[ca.SX | float] = []
    for j in range(m):
        acc = 0
        for i in range(p):
            if cumulative[i, j]:
                acc = acc + float(cumulative[i, j]) * g[i]
        grad.append(acc)
    d_vec = ca.vertcat(u_prev, ca.SX.zeros(n_u - 6))
    Dm = ca.DM(np.kron(diff, np.eye(6)))
    fu = -2 * (T * ca.vertcat(*grad) + Dm.T @ (rd * d_vec))
    H = ca.diagcat(Huu, 2 * P["rho"] + 1e-9)
    f = ca.vertcat(fu, 0)

    b_rows = [6 * i + j for i in range(p) for j in bounded]
    nb = len(b_rows)
    n_rate = 6 * (m - 1)
    Sb = S[b_rows, :]
    cb = c[b_rows]
    A_parts: list[ca.SX | ca.DM] = []
    if m > 1:
        A_parts.append(ca.horzcat(ca.DM(np.kron(diff, np.eye(6))[6:]), ca.DM.zeros(n_rate, 1)))
    A_parts.append(ca.horzcat(Sb, -ca.DM.ones(nb, 1)))
    A_parts.append(ca.horzcat(Sb, ca.DM.ones(nb, 1)))
    A = ca.vertcat(*A_parts)

    umax, dumax = P["umax"], P["dumax"]
    # joint ranges as braking-distance speed bounds: |u| <= sqrt(2 a d), d the distance to
    # the range limit ahead, a the braking deceleration; the MV-rate bound always wins
    # (and by d / T: no single sample may carry a joint past its limit)
    d_hi = ca.fmax(P["qhi"] - q, 0)
    d_lo = ca.fmax(q - P["qlo"], 0)
    ub = ca.fmin(umax, ca.fmin(ca.sqrt(2 * P["brake"] * d_hi), d_hi / T))
    lb = ca.fmax(-umax, -ca.fmin(ca.sqrt(2 * P["brake"] * d_lo), d_lo / T))
    bu0 = ca.fmax(ca.fmin(ub, u_prev + dumax), u_prev - dumax)
    bl0 = ca.fmin(ca.fmax(lb, u_prev - dumax), u_prev + dumax)
    bu_u = ca.vertcat(bu0, ca.repmat(ub, m - 1, 1))
    bl_u = ca.vertcat(bl0, ca.repmat(lb, m - 1, 1))
    yhi = ca.vertcat(*[P["yhi"][j] for _ in range(p) for j in bounded])
    ylo = ca.vertcat(*[P["ylo"][j] for _ in range(p) for j in bounded])
    rate = ca.repmat(dumax, m - 1, 1) if m > 1 else ca.SX.zeros(0, 1)
    bu = ca.vertcat(bu_u, INF, rate, yhi - cb, INF * ca.SX.ones(nb, 1))
    bl = ca.vertcat(bl_u, 0, -rate, -INF * ca.SX.ones(nb, 1), ylo - cb)

    # outputs are read column-major: emit transposes where numpy wants (rows, cols)
    # the unconstrained minimiser and how far it breaks a constraint: when it breaks none it
    # is the QP's solution (strictly convex), and no solver needs to run
    # H = diag(Huu, 2 rho): the slack's minimiser is 0 (its gradient is 0)
    z_unc = ca.vertcat(cholesky_solve(Huu, -fu), 0)
    zz = ca.vertcat(z_unc, A @ z_unc)
    violation = ca.mmax(ca.vertcat(bl - zz, zz - bu))

    outs: list[ca.SX | ca.DM] = [H, f, A.T, bu, bl, c, S.T, error0, z_unc, violation]
    name = f"mpclab_qp_{kind}_{orientation}_p{p}_m{m}_b{''.join(map(str, bounded))}"
    return ca.Function(
        name,
        [q, r, u_prev, lin, prm],
        [ca.densify(o) for o in outs],
        ["q", "r", "u_prev", "lin", "params"],
        ["H", "f", "At", "bu", "bl", "c", "St", "error0", "z_unc", "violation"],
    )


def build_post_function(p: int, m: int, orientation: str = "rpy") -> ca.Function:
    """(z, c, S^T, error0, u_prev, params, command, r) -> (cost terms J_y, J_u, J_du, J_eps
    (4,), predicted poses (6p,) as x, y, z, roll, pitch, yaw with wrapped angles, (MV
    components at their bound, components at the rate bound) (2,))."""
    n_u, n = 6 * m, 6 * m + 1
    z = ca.SX.sym("z", n)
    c = ca.SX.sym("c", 6 * p)
    St = ca.SX.sym("St", n_u, 6 * p)
    e0 = ca.SX.sym("e0", 6 * p)
    u_prev = ca.SX.sym("u_prev", 6)
    prm = ca.SX.sym("params", N_PARAMS)
    command = ca.SX.sym("command", 6)
    r = ca.SX.sym("r", 6)
    P = {k: prm[s] for k, s in PARAM_SLICES.items()}
    block, _, diff = _structure(p, m)
    u = z[:n_u]
    Su = St.T @ u
    e = e0 - Su
    useq = ca.DM(np.kron(block, np.eye(6))) @ u
    du = ca.DM(np.kron(diff, np.eye(6))) @ u - ca.vertcat(u_prev, ca.SX.zeros(n_u - 6))
    Jy = ca.sumsqr(ca.repmat(P["wy"], p, 1) * e)
    Ju = ca.sumsqr(ca.repmat(P["wu"], p, 1) * useq)
    Jdu = ca.sumsqr(ca.repmat(P["wdu"], m, 1) * du)
    Jeps = P["rho"] * z[n_u] ** 2
    y = c + Su
    if orientation == "rpy":
        pred = ca.vertcat(
            *[ca.vertcat(y[6 * i : 6 * i + 3], _wrap(y[6 * i + 3 : 6 * i + 6])) for i in range(p)]
        )
    else:  # predicted rotation exp(-e) R_target from the predicted rotation error e
        R_t = rpy_to_matrix_expression(r[3:])
        pred = ca.vertcat(
            *[
                ca.vertcat(
                    y[6 * i : 6 * i + 3],
                    rpy_expression(exp3_expression(-e[6 * i + 3 : 6 * i + 6]) @ R_t),
                )
                for i in range(p)
            ]
        )
    at_mv = ca.sum1(ca.fabs(command) >= P["umax"] - 1e-6)
    at_rate = ca.sum1(ca.fabs(command - u_prev) >= P["dumax"] - 1e-6)
    return ca.Function(
        f"mpclab_post_{orientation}_p{p}_m{m}",
        [z, c, St, e0, u_prev, prm, command, r],
        [ca.vertcat(Jy, Ju, Jdu, Jeps), pred, ca.vertcat(at_mv, at_rate)],
    )


def qp_functions(
    model: RobotModel, kind: str, p: int, m: int, bounded: tuple[int, ...], orientation: str = "rpy"
):
    """(builder, post), compiled and cached per (kind, p, m, bounded channels, orientation).
    While a background compile runs, the virtual-machine functions are returned; controllers
    built after it finishes get the compiled ones."""
    key = (model.digest, kind, p, m, bounded, orientation)
    builder = compiled_cached(
        ("qp", *key), lambda: build_qp_function(model, kind, p, m, bounded, orientation)
    )
    post = compiled_cached(("post", *key), lambda: build_post_function(p, m, orientation))
    return builder, post


def bounded_channels(config) -> tuple[int, ...]:
    """The output channels with a soft bound (as CondensedQP keeps them): x, y, z, and the
    rpy angles only where their bounds are narrower than the circle."""
    lo, hi = config.output_min, config.output_max
    return tuple(
        j
        for j in range(6)
        if j < 3 or (config.orientation_error == "rpy" and (hi[j] - lo[j]) < 2.0 * math.pi - 1e-9)
    )


def functions_ready(model: RobotModel, kind: str, config) -> bool:
    """Whether a controller of this kind and config can be built without compiling anything
    (its compiled functions are in this process or on disk; the numeric path needs none of
    its own): else a build is a job for a worker process."""
    p, m = config.prediction_horizon, config.control_horizon
    if not compiled_fits(kind, p, m):
        return True
    key = (model.digest, kind, p, m, bounded_channels(config), config.orientation_error)
    return is_built(("qp", *key)) and is_built(("post", *key))


def prewarm(model: RobotModel, configs) -> None:
    """Build (and, in the background if so set, compile) the functions for these
    (kind, p, m, bounded, orientation) tuples, e.g. the defaults at server start."""
    for kind, p, m, bounded, orientation in configs:
        qp_functions(model, kind, p, m, bounded, orientation)
