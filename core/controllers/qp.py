"""The condensed MPC quadratic program (the paper's eqs. 10-15) and its QP back ends.

Decision ``z = [u(k|k), ..., u(k+m-1|k), eps]`` (6m + 1): the MV moves over the control
horizon m (held for the rest of the prediction horizon p, MATLAB's blocking) and one slack.

The prediction is affine in the moves, ``Y = c + S u`` (``Y`` the outputs y(k+1..k+p)
stacked, (6p,); ``S`` (6p, 6m)). Every controller differs only in how it gets c and S.

Cost, MATLAB MPC Toolbox convention (each term is (weight * error)^2)::

    J_y   = sum_i sum_j (w_y,j (r_j - y_j(k+i|k)))^2           i = 1..p
    J_u   = sum_i sum_j (w_u,j (u_j(k+i|k) - u_nom,j))^2       i = 0..p-1, u_nom = 0
    J_du  = sum_i sum_j (w_du,j (u_j(k+i|k) - u_j(k+i-1|k)))^2 i = 0..p-1 (0 after m)
    J_eps = rho_eps * eps^2

Constraints: hard MV bounds |u| <= u_max, tightened near the joint ranges to the speed from
which the joint can still brake before the limit (``|u| <= sqrt(2 a d)``); hard MV-rate
bounds |u(k+i) - u(k+i-1)| <= du_max (u(k-1) is the last applied command), soft output bounds
y_min - eps <= y(k+i|k) <= y_max + eps (ECR = 1 on every output bound), eps >= 0. Angle
bounds that span the whole circle are satisfied by every wrapped angle and are left out.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
import scipy.sparse as sp
from mpclab.core.controllers.config import MPCConfig
from mpclab.core.errors import ConfigError

INF = 1e30  # DAQP treats |bound| >= 1e30 as infinite


@dataclass
class QPSolution:
    x: np.ndarray | None
    status: str
    ok: bool
    iterations: int


class CondensedQP:
    """Builds H, f, A, bounds of the condensed QP for a given prediction (c, S)."""

    def __init__(self, config: MPCConfig, mv_max: np.ndarray, q_lo=None, q_hi=None):
        p, m = config.prediction_horizon, config.control_horizon
        self.p, self.m = p, m
        self.n_u = 6 * m
        self.n = self.n_u + 1
        self.T = config.sample_time_s
        # blocking: u(k+i) = z_min(i, m-1); cumulative: y(k+i+1) = y(k) + T * sum_j<=i u(k+j)
        block = np.zeros((p, m))
        block[np.arange(p), np.minimum(np.arange(p), m - 1)] = 1.0
        self.block = block
        self.cumulative = np.cumsum(block, axis=0)
        diff = np.eye(m) - np.eye(m, k=-1)
        self.qy = np.asarray(config.output_weights, float) ** 2
        ru = np.asarray(config.mv_weights, float) ** 2
        rd = np.asarray(config.mv_rate_weights, float) ** 2
        self.rd = rd
        self.rho = float(config.ecr)
        self.qy_stacked = np.tile(self.qy, p)
        self.rd_stacked = np.tile(rd, m)
        self.diff_u = np.kron(diff, np.eye(6))  # (6m, 6m): z -> du(k..k+m-1)
        # constant part of the Hessian (J_u, J_du)
        self.H_const = np.kron(block.T @ block, np.diag(ru)) + np.kron(diff.T @ diff, np.diag(rd))
        self.mv_max = np.asarray(mv_max, float)
        self.du_max = config.rate_limit_per_interval()
        # joint ranges [rad] and the braking deceleration [rad/s^2] used near them: half what
        # the rate bound allows, so the bound on the speed never falls faster than u can
        self.q_lo = np.full(6, -np.inf) if q_lo is None else np.asarray(q_lo, float)
        self.q_hi = np.full(6, np.inf) if q_hi is None else np.asarray(q_hi, float)
        self.brake = 0.5 * self.du_max / config.sample_time_s
        lo = np.asarray(config.output_min, float)
        hi = np.asarray(config.output_max, float)
        # angle bounds only for the rpy outputs, and only when narrower than the circle
        bounded = [
            j
            for j in range(6)
            if j < 3
            or (config.orientation_error == "rpy" and (hi[j] - lo[j]) < 2.0 * math.pi - 1e-9)
        ]
        self.bounded_channels = np.array(bounded, dtype=int)
        self.y_lo, self.y_hi = lo, hi
        # rows of the stacked output vector that carry a soft bound
        self.bounded_rows = (np.arange(p)[:, None] * 6 + self.bounded_channels[None, :]).ravel()
        nb = len(self.bounded_rows)
        self.n_rate_rows = 6 * (m - 1)
        self.n_rows = self.n_rate_rows + 2 * nb
        A = np.zeros((self.n_rows, self.n))
        if m > 1:
            A[: self.n_rate_rows, : self.n_u] = self.diff_u[6:]
        A[self.n_rate_rows : self.n_rate_rows + nb, self.n_u] = -1.0
        A[self.n_rate_rows + nb :, self.n_u] = 1.0
        self.A = A
        self.bu = np.full(self.n + self.n_rows, INF)
        self.bl = np.full(self.n + self.n_rows, -INF)
        rate_hi = np.tile(self.du_max, max(m - 1, 0))
        self.bu[self.n : self.n + self.n_rate_rows] = rate_hi
        self.bl[self.n : self.n + self.n_rate_rows] = -rate_hi
        self.bu[self.n_u] = INF  # slack
        self.bl[self.n_u] = 0.0
        self.H = np.zeros((self.n, self.n))
        self.H[self.n_u, self.n_u] = 2.0 * self.rho + 1e-9
        self.f = np.zeros(self.n)

    # S for the linear models: y(k+i+1) = y(k) + T B sum_j<=i u(k+j)
    def linear_prediction_matrix(self, B: np.ndarray) -> np.ndarray:
        return np.kron(self.cumulative, self.T * B)

    def build(
        self,
        c: np.ndarray,
        S: np.ndarray,
        error0: np.ndarray,
        u_prev: np.ndarray,
        q: np.ndarray | None = None,
    ):
        """Fill H, f, A, bu, bl for prediction ``Y = c + S u`` (the numpy reference of the
        compiled builder in :mod:`core.controllers.codegen`).

        ``error0`` (6p,) is (reference - c) with the angle channels unwrapped so that
        ``error0 - S u`` is the tracking error; ``q`` (6,) the measured joints, for the
        braking bounds near the joint ranges.
        """
        n_u = self.n_u
        SQ = S.T * self.qy_stacked
        self.H[:n_u, :n_u] = 2.0 * (SQ @ S + self.H_const)
        d = np.zeros(n_u)
        d[:6] = u_prev
        self.f[:n_u] = -2.0 * (SQ @ error0 + self.diff_u.T @ (self.rd_stacked * d))
        # simple bounds on u: the MV box tightened by the braking distance to the joint
        # range limits, u(k) also within du_max of u(k-1) (the rate bound wins)
        ub, lb = self.mv_max.copy(), -self.mv_max
        if q is not None:
            d_hi, d_lo = np.maximum(self.q_hi - q, 0), np.maximum(q - self.q_lo, 0)
            ub = np.minimum(ub, np.minimum(np.sqrt(2 * self.brake * d_hi), d_hi / self.T))
            lb = np.maximum(lb, -np.minimum(np.sqrt(2 * self.brake * d_lo), d_lo / self.T))
        self.bu[:n_u] = np.tile(ub, self.m)
        self.bl[:n_u] = np.tile(lb, self.m)
        self.bu[:6] = np.maximum(np.minimum(ub, u_prev + self.du_max), u_prev - self.du_max)
        self.bl[:6] = np.minimum(np.maximum(lb, u_prev - self.du_max), u_prev + self.du_max)
        # soft output bounds
        nb = len(self.bounded_rows)
        r0 = self.n_rate_rows
        Sb = S[self.bounded_rows]
        cb = c[self.bounded_rows]
        self.A[r0 : r0 + nb, :n_u] = Sb
        self.A[r0 + nb :, :n_u] = Sb
        hi = np.tile(self.y_hi, self.p)[self.bounded_rows]
        lo = np.tile(self.y_lo, self.p)[self.bounded_rows]
        o = self.n + r0
        self.bu[o : o + nb] = hi - cb
        self.bl[o : o + nb] = -INF
        self.bu[o + nb :] = INF
        self.bl[o + nb :] = lo - cb


# ------------------------------------------------------------------------- back ends
class DaqpBackend:
    """DAQP: dense dual active-set solver. One workspace set up at the first solve and
    updated in place afterwards (warm-started from the previous active set); only the
    parts that changed are handed over (``structure_changed`` False: f and bounds only)."""

    name = "daqp"
    _STATUS: ClassVar[dict[int, str]] = {
        1: "solved",
        2: "solved (soft)",
        -1: "primal infeasible",
        -2: "cycling",
        -3: "unbounded",
        -4: "iteration limit",
        -5: "nonconvex",
        -6: "infeasible start",
    }

    def __init__(self, qp: CondensedQP, time_limit_s: float):
        import daqp

        self._daqp = daqp
        self.qp = qp
        self.sense = np.zeros(qp.n + qp.n_rows, dtype=np.int32)
        self.time_limit_s = time_limit_s
        self.model: Any = None  # a daqp.Model once set up (daqp ships no type stubs)

    def solve(self, structure_changed: bool = True) -> QPSolution:
        qp = self.qp
        if self.model is None:
            self.model = self._daqp.Model()
            # DAQP keeps pointers into these arrays: they live as long as the CondensedQP
            flag = self.model.setup(qp.H, qp.f, qp.A, qp.bu, qp.bl, self.sense)
            flag = flag[0] if isinstance(flag, tuple) else flag
            if flag < 0:
                self.model = None
                return QPSolution(None, f"setup failed ({flag})", False, 0)
            settings = self.model.settings
            settings.update(iter_limit=2000, time_limit=float(self.time_limit_s))
            self.model.settings = settings
        elif structure_changed:
            self.model.update(H=qp.H, f=qp.f, A=qp.A, bupper=qp.bu, blower=qp.bl)
        else:
            self.model.update(f=qp.f, bupper=qp.bu, blower=qp.bl)
        x, _fval, flag, info = self.model.solve()
        flag = int(flag)
        status = self._STATUS.get(flag, f"exitflag {flag}")
        ok = flag in (1, 2)
        return QPSolution(
            np.asarray(x, float) if ok else None, status, ok, int(info.get("iterations", 0))
        )


class OsqpBackend:
    """OSQP: set up once with a fixed sparsity pattern, updated in place, warm started.

    Polishing is off (it prints to stdout and is not needed at these tolerances)."""

    name = "osqp"

    def __init__(self, qp: CondensedQP, time_limit_s: float):
        import osqp

        self.qp = qp
        n, m = qp.n, qp.m
        # pattern: the u block of H dense (upper triangle), the slack diagonal
        P_mask = np.zeros((n, n), bool)
        P_mask[: qp.n_u, : qp.n_u] = True
        P_mask[qp.n_u, qp.n_u] = True
        P_mask = np.triu(P_mask)
        # A = [I; rate rows; output rows]; output rows follow the block pattern of S
        s_mask = np.kron(qp.cumulative > 0, np.ones((6, 6), bool))[qp.bounded_rows]
        A_mask = np.zeros((n + qp.n_rows, n), bool)
        A_mask[:n, :n] = np.eye(n, dtype=bool)
        if m > 1:
            A_mask[n : n + qp.n_rate_rows, : qp.n_u] = qp.A[: qp.n_rate_rows, : qp.n_u] != 0
        nb = len(qp.bounded_rows)
        r0 = n + qp.n_rate_rows
        A_mask[r0 : r0 + nb, : qp.n_u] = s_mask
        A_mask[r0 + nb :, : qp.n_u] = s_mask
        A_mask[r0:, qp.n_u] = True
        self._P_idx = self._csc_order(P_mask)
        self._A_idx = self._csc_order(A_mask)
        self._A_full = np.zeros((n + qp.n_rows, n))
        self._A_full[:n, :n] = np.eye(n)
        P = self._csc(qp.H, P_mask, self._P_idx)
        A = self._csc(self._full_A(), A_mask, self._A_idx)
        self.solver = osqp.OSQP()
        self.solver.setup(
            P,
            qp.f.copy(),
            A,
            self._l(),
            self._u(),
            verbose=False,
            eps_abs=1e-8,
            eps_rel=1e-8,
            max_iter=10000,
            polishing=False,
            warm_starting=True,
            check_termination=5,
            time_limit=float(time_limit_s),
        )

    @staticmethod
    def _csc_order(mask: np.ndarray):
        cols, rows = np.nonzero(mask.T)  # column-major order = CSC order
        return rows, cols

    @staticmethod
    def _csc(M: np.ndarray, mask: np.ndarray, idx) -> sp.csc_matrix:
        rows, cols = idx
        out = sp.csc_matrix((M[rows, cols] + 0.0, (rows, cols)), shape=mask.shape)
        out.sort_indices()
        return out

    def _full_A(self):
        self._A_full[self.qp.n :] = self.qp.A
        return self._A_full

    def _l(self):
        return np.maximum(self.qp.bl, -INF)

    def _u(self):
        return np.minimum(self.qp.bu, INF)

    def solve(self, structure_changed: bool = True) -> QPSolution:
        qp = self.qp
        self.solver.update(
            Px=qp.H[self._P_idx],
            Ax=self._full_A()[self._A_idx],
            q=qp.f,
            l=self._l(),
            u=self._u(),
        )
        res = self.solver.solve(raise_error=False)
        status = str(res.info.status)
        ok = status == "solved"
        x = np.asarray(res.x, float) if ok else None
        return QPSolution(x, status, ok, int(res.info.iter))


BACKENDS = {"daqp": DaqpBackend, "osqp": OsqpBackend}


def make_backend(name: str, qp: CondensedQP, time_limit_s: float):
    try:
        return BACKENDS[name](qp, time_limit_s)
    except KeyError:
        raise ConfigError(
            "qp_solver", f"unknown QP solver {name!r}; choose from {sorted(BACKENDS)}"
        ) from None
