"""The same condensed QP as :mod:`core.controllers.codegen`, condensed in numpy: the path for
large horizons.

The compiled symbolic builder unrolls the whole condensing (every block of S, H, the
Cholesky factor of H) into one C function: its build grows with about p m^2 for the NMPC
and (6 m)^3 for the Cholesky, and reached minutes and gigabytes at p = m = 40. Here only
one stage is symbolic, the kinematics at one joint vector ((q, r, params) -> output y,
tracking error r - y, Jacobian dy/dq; compiled once per orientation whatever the horizon,
mapped over the p stages of the NMPC in one call), and the condensing runs in numpy from
the block structure of the prediction::

    S[i, j] = T Lc[i, j] J_i          (Lc: how often move j enters stage i, blocking)
    H_jk    = 2 T^2 sum_i Lc_ij Lc_ik J_i^T Q J_i + 2 H_const
    f_j     = -2 T sum_i Lc_ij J_i^T Q e0_i - 2 (D^T (r_du d))_j

The first m - 1 columns of Lc are steps (1 from stage j on) and the last counts the held
move, so the Hessian blocks are suffix sums over the stages: O(36 (p + m^2)) work instead
of the (6m)^2 (6p) of S^T Q S. The objects here read and write the same buffers as the
compiled functions (:class:`~core.native.Buffered`) and have their ``trigger()``: the
controller does not know which path it runs.
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
from mpclab.core.controllers.codegen import (
    INF,
    KINDS,
    ORIENTATIONS,
    PARAM_SLICES,
    _structure,
    _wrap,
    stage_function,
)
from mpclab.core.kinematics_casadi import exp3_expression, rpy_expression, rpy_to_matrix_expression
from mpclab.core.native import Buffered, compiled_cached, single_threaded_blas
from mpclab.core.robot import RobotModel
from scipy.linalg import lapack

_P = PARAM_SLICES


def _pose_function(orientation: str) -> ca.Function:
    """(y (6,), e (6,), r (6,)) -> the predicted pose (6,) as x, y, z, roll, pitch, yaw, the
    angles wrapped; for "log", the rotation exp(-e) R_target of the predicted rotation error
    (as :func:`core.controllers.codegen.build_post_function` does stage by stage)."""
    y, e, r = ca.SX.sym("y", 6), ca.SX.sym("e", 6), ca.SX.sym("r", 6)
    if orientation == "rpy":
        angles = _wrap(y[3:])
    else:
        angles = rpy_expression(exp3_expression(-e[3:]) @ rpy_to_matrix_expression(r[3:]))
    return ca.Function(f"mpclab_pose_{orientation}", [y, e, r], [ca.vertcat(y[:3], angles)])


def _dense_stage_function(model: RobotModel, orientation: str) -> ca.Function:
    f = stage_function(model, orientation)
    args = f.sx_in()
    return ca.Function(f.name(), args, [ca.densify(o) for o in f(*args)])


def stage_kernel(model: RobotModel, orientation: str) -> ca.Function:
    """The compiled per-stage function, dense outputs (cached per model and orientation,
    not per horizon)."""
    return compiled_cached(
        ("stage", model.digest, orientation), lambda: _dense_stage_function(model, orientation)
    )


class NumericBuilder:
    """``trigger()`` fills H, f, A, bu, bl, c, S, error0, z_unc, violation from (q, r,
    u_prev, lin, params) exactly as the compiled builder of the same (kind, p, m,
    bounded, orientation) does; the arrays are the caller's (see ``MPCController``)."""

    def __init__(
        self,
        model: RobotModel,
        kind: str,
        p: int,
        m: int,
        bounded: tuple[int, ...],
        orientation: str,
        inputs: list[np.ndarray],
        outputs: list[np.ndarray],
    ):
        if kind not in KINDS:
            raise ValueError(kind)
        if orientation not in ORIENTATIONS:
            raise ValueError(orientation)
        self.kind, self.p, self.m = kind, p, m
        self.q, self.r, self.u_prev, self.lin, self.params = inputs
        (self.H, self.f, self.A, self.bu, self.bl, self.c, self.S, self.e0) = outputs[:8]
        self.z_unc, self.violation = outputs[8:]
        self.n_u = n_u = 6 * m
        block, cumulative, diff = _structure(p, m)
        self.block_index = np.minimum(np.arange(p), m - 1)  # move held at stage i
        self.Lc = cumulative  # (p, m)
        self.LcTLc = cumulative.T @ cumulative  # (m, m)
        self.BtB = block.T @ block
        self.DtD = diff.T @ diff
        self.b_rows = np.array([6 * i + j for i in range(p) for j in bounded], dtype=int)
        nb = len(self.b_rows)
        self.n_rate = 6 * (m - 1)
        self.nb = nb
        # the weight of the held move at each stage (the last column of Lc)
        self.hold = cumulative[:, m - 1]
        # the constant parts of A: the rate rows, the slack column of the output rows
        self.A[:] = 0.0
        if m > 1:
            self.A[: self.n_rate, :n_u] = np.kron(diff, np.eye(6))[6:]
        self.A[self.n_rate : self.n_rate + nb, n_u] = -1.0
        self.A[self.n_rate + nb :, n_u] = 1.0
        self.H[:] = 0.0
        self.f[:] = 0.0
        kernel = stage_kernel(model, orientation)
        if kind == "nmpc":
            # one call evaluates every stage: the joints (6, p) in, (6, p), (6, p), (6, 6p)
            # out; r and params shared
            kernel = kernel.map("stages", "serial", p, [1, 2], [])
            self.q_stages = np.zeros((p, 6))  # row i: q_bar at stage i+1 (C order = (6, p) F)
        else:
            self.q_stages = self.q
        self.y_st = np.zeros((p if kind == "nmpc" else 1, 6))
        self.err_st = np.zeros_like(self.y_st)
        self.J_st = np.zeros((len(self.y_st), 6, 6))  # row-major J_i; kernel writes J_i^T
        self._kernel = Buffered(
            kernel,
            inputs=[self.q_stages, self.r, self.params],
            outputs=[self.y_st, self.err_st, self.J_st],
        )
        self._S4 = self.S.reshape(p, 6, m, 6)
        self._Huu = np.zeros((n_u, n_u))
        self._JtQ = np.zeros((1, 6, 6))
        self._factor: np.ndarray | None = None  # the lower Cholesky factor of Huu
        self._zz = np.zeros(len(self.bu))  # [z; A z]
        channel = self.b_rows % 6
        self._yhi_index = _P["yhi"].start + channel
        self._ylo_index = _P["ylo"].start + channel
        self._key = np.zeros(36 + len(self.params))  # LMPC: (B, params) of the structure
        self._key_built = np.full_like(self._key, np.nan)
        self._steps = np.zeros((p + 1, 6))

    # -- one evaluation ------------------------------------------------------------------
    def trigger(self) -> None:
        single_threaded_blas()
        p, m, n_u = self.p, self.m, self.n_u
        prm = self.params
        T = prm[_P["T"]][0]
        lin = self.lin
        if self.kind == "nmpc":
            # q_bar_i = q + T sum_{i' <= i} u_bar(min(i', m - 1)), summed in stage order
            U = lin.reshape(m, 6)
            steps = self._steps
            steps[0] = self.q
            np.multiply(T, U[self.block_index], out=steps[1:])
            np.cumsum(steps, axis=0, out=steps)
            self.q_stages[:] = steps[1:]
        self._kernel.trigger()
        if self.kind != "lmpc":
            self._structure(self.J_st.transpose(0, 2, 1), T)
        else:
            # the LMPC's model, Hessian and constraint matrix depend on B and the
            # parameters only: kept until one of them changes
            key = self._key
            key[:36] = lin
            key[36:] = prm
            if self._factor is None or not np.array_equal(key, self._key_built):
                self._structure(lin.reshape(1, 6, 6).transpose(0, 2, 1), T)  # B, column-major
                self._key_built[:] = key
        JtQ = self._JtQ
        if self.kind == "nmpc":
            # Gauss-Newton: c = y_hat - S U_bar, error0 = S U_bar + e
            W = self.Lc @ U  # (p, 6): sum_j Lc_ij u_bar_j
            Su = T * np.einsum("iba,ib->ia", self.J_st, W)  # J_st[i] = J_i^T
            self.c[:] = (self.y_st - Su).ravel()
            self.e0[:] = (Su + self.err_st).ravel()
            # g_i = J_i^T Q e0_i
            g = np.einsum("iab,ib->ia", JtQ, self.e0.reshape(p, 6))
        else:
            self.c.reshape(p, 6)[:] = self.y_st
            self.e0.reshape(p, 6)[:] = self.err_st
            g = self.e0.reshape(p, 6) @ JtQ[0].T
        # f_j = -2 T sum_i Lc_ij g_i, minus the rate term of u(k) (D^T r_du d: u_prev only)
        fu = self.f[:n_u]
        fu[:] = (-2.0 * T) * (self.Lc.T @ g).ravel()
        fu[:6] -= 2.0 * (prm[_P["wdu"]] ** 2 * self.u_prev)
        self.f[n_u] = 0.0
        self._bounds(T)
        self._unconstrained(fu)

    def _structure(self, J: np.ndarray, T: float) -> None:
        """S, the Hessian (and its Cholesky factor) and the output rows of A from the stage
        Jacobians J (stages, 6, 6) (one stage: the same J at every stage)."""
        m, n_u, prm = self.m, self.n_u, self.params
        Q = prm[_P["wy"]] ** 2
        JtQ = self._JtQ = J.transpose(0, 2, 1) * Q  # J_i^T diag(Q)
        G = JtQ @ J  # J_i^T Q J_i
        np.multiply(T * self.Lc[:, None, :, None], J[:, :, None, :], out=self._S4)
        Huu = self._Huu  # contiguous: the (6m, 6m) block of H is a strided view of H
        H4 = Huu.reshape(m, 6, m, 6)
        if self.kind == "nmpc":
            self._nmpc_hessian_blocks(G, H4)
            H4 *= 2.0 * T * T
        else:
            w = (2.0 * T * T) * self.LcTLc[:, None, :, None]
            np.multiply(w, G[0][None, :, None, :], out=H4)
        diag = np.arange(6)
        H4[:, diag, :, diag] += 2.0 * (self.BtB[None] * (prm[_P["wu"]] ** 2)[:, None, None])
        H4[:, diag, :, diag] += 2.0 * (self.DtD[None] * (prm[_P["wdu"]] ** 2)[:, None, None])
        self.H[:n_u, :n_u] = Huu
        self.H[n_u, n_u] = 2.0 * prm[_P["rho"]][0] + 1e-9
        Sb = self.S[self.b_rows]
        r0, nb = self.n_rate, self.nb
        self.A[r0 : r0 + nb, :n_u] = Sb
        self.A[r0 + nb :, :n_u] = Sb
        factor, info = lapack.dpotrf(Huu, lower=1, clean=0)
        # not positive definite (info > 0), or NaN input that LAPACK did not refuse
        self._factor = factor if info == 0 and math.isfinite(factor.diagonal().sum()) else None

    def _nmpc_hessian_blocks(self, G: np.ndarray, H4: np.ndarray) -> None:
        """H4[j, :, k, :] = sum_i Lc_ij Lc_ik G_i, from suffix sums over the stages: columns
        j < m - 1 of Lc are 1 from stage j on, the last one is ``self.hold``."""
        m = self.m
        hold = self.hold
        R0 = np.cumsum(G[::-1], axis=0)[::-1]  # R0[t] = sum_{i >= t} G_i
        R1 = np.cumsum((hold[:, None, None] * G)[::-1], axis=0)[::-1]
        R2 = np.tensordot(hold * hold, G, axes=(0, 0))
        if m > 1:
            k = np.arange(m - 1)
            idx = np.maximum.outer(k, k)
            H4[: m - 1, :, : m - 1, :] = R0[idx].transpose(0, 2, 1, 3)
            H4[: m - 1, :, m - 1, :] = R1[: m - 1]
            H4[m - 1, :, : m - 1, :] = R1[: m - 1].transpose(1, 0, 2)  # R1[k] symmetric
        H4[m - 1, :, m - 1, :] = R2

    def _bounds(self, T: float) -> None:
        prm, q, u_prev = self.params, self.q, self.u_prev
        m, n_u, n_rate, nb = self.m, self.n_u, self.n_rate, self.nb
        umax, dumax = prm[_P["umax"]], prm[_P["dumax"]]
        brake = prm[_P["brake"]]
        d_hi = np.maximum(prm[_P["qhi"]] - q, 0.0)
        d_lo = np.maximum(q - prm[_P["qlo"]], 0.0)
        ub = np.minimum(umax, np.minimum(np.sqrt(2.0 * brake * d_hi), d_hi / T))
        lb = np.maximum(-umax, -np.minimum(np.sqrt(2.0 * brake * d_lo), d_lo / T))
        bu, bl = self.bu, self.bl
        bu[:n_u].reshape(m, 6)[:] = ub
        bl[:n_u].reshape(m, 6)[:] = lb
        bu[:6] = np.maximum(np.minimum(ub, u_prev + dumax), u_prev - dumax)
        bl[:6] = np.minimum(np.maximum(lb, u_prev - dumax), u_prev + dumax)
        bu[n_u] = INF
        bl[n_u] = 0.0
        o = n_u + 1
        if m > 1:
            bu[o : o + n_rate].reshape(m - 1, 6)[:] = dumax
            bl[o : o + n_rate].reshape(m - 1, 6)[:] = -dumax
        o += n_rate
        cb = self.c[self.b_rows]
        bu[o : o + nb] = prm[self._yhi_index] - cb
        bl[o : o + nb] = -INF
        bu[o + nb :] = INF
        bl[o + nb :] = prm[self._ylo_index] - cb

    def _unconstrained(self, fu: np.ndarray) -> None:
        """The unconstrained minimiser (Cholesky) and its largest constraint violation
        (NaN when H is not positive definite: the solver then runs)."""
        n_u = self.n_u
        z = self.z_unc
        if self._factor is None:
            z[:n_u] = math.nan
        else:
            z[:n_u] = lapack.dpotrs(self._factor, -fu, lower=1)[0]
        z[n_u] = 0.0
        zz = self._zz
        zz[: n_u + 1] = z
        np.matmul(self.A, z, out=zz[n_u + 1 :])
        v = max(float((self.bl - zz).max()), float((zz - self.bu).max()))
        self.violation[0] = v if math.isfinite(v) else math.nan


class NumericPost:
    """``trigger()`` fills (cost terms (4,), predicted poses (p, 6), bound counts (2,)) from
    (z, c, S, error0, u_prev, params, command, r), as the compiled post function does."""

    def __init__(self, p: int, m: int, orientation: str, inputs, outputs):
        if orientation not in ORIENTATIONS:
            raise ValueError(orientation)
        self.p, self.m, self.orientation = p, m, orientation
        (self.z, self.c, self.S, self.e0, self.u_prev, self.params, self.command, self.r) = inputs
        self.outputs = outputs
        self.cost, self.pred, self.counts = outputs
        self.block_index = np.minimum(np.arange(p), m - 1)
        self._y = np.zeros(6 * p)  # predicted outputs c + S u
        self._e = np.zeros(6 * p)  # predicted tracking errors error0 - S u
        kernel = compiled_cached(("pose", orientation), lambda: _pose_function(orientation))
        self._pose = Buffered(
            kernel.map("poses", "serial", p, [2], []),
            inputs=[self._y, self._e, self.r],
            outputs=[self.pred],
        )

    def trigger(self) -> None:
        p, m = self.p, self.m
        prm = self.params
        n_u = 6 * m
        u = self.z[:n_u]
        Su = self.S @ u
        e = (self.e0 - Su).reshape(p, 6)
        U = u.reshape(m, 6)
        du = U.copy()
        du[1:] -= U[:-1]
        du[0] -= self.u_prev
        wy, wu, wdu = prm[_P["wy"]], prm[_P["wu"]], prm[_P["wdu"]]
        self.cost[0] = np.sum((wy * e) ** 2)
        self.cost[1] = np.sum((wu * U[self.block_index]) ** 2)
        self.cost[2] = np.sum((wdu * du) ** 2)
        self.cost[3] = prm[_P["rho"]][0] * self.z[n_u] ** 2
        np.add(self.c, Su, out=self._y)
        self._e[:] = e.ravel()
        self._pose.trigger()
        cmd = self.command
        self.counts[0] = np.count_nonzero(np.abs(cmd) >= prm[_P["umax"]] - 1e-6)
        self.counts[1] = np.count_nonzero(np.abs(cmd - self.u_prev) >= prm[_P["dumax"]] - 1e-6)
