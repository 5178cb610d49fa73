"""Nonlinear MPC: the prediction runs through the forward kinematics itself.

    q(k+i+1|k) = q(k) + T sum_{j<=i} u(k+j|k),     y(k+i|k) = fk(q(k+i|k))

with fk the CasADi expression of the URDF chain (:mod:`core.kinematics_casadi`).

Methods (``config.nmpc_method``):

* ``rti``: real-time iteration. One Gauss-Newton QP per sample, linearised along the
  previous plan shifted by one sample (warm start).
* ``sqp``: Gauss-Newton QPs repeated until the moves change by less than 1e-7 rad/s
  (or ``nmpc_max_iterations``): the converged NLP.
* ``ipopt``: the same NLP handed to IPOPT (interior point), with a wall-time limit.
"""

from __future__ import annotations

import math
from typing import Any

import casadi as ca
import numpy as np
from mpclab.core.controllers.base import MPCController
from mpclab.core.controllers.qp import QPSolution
from mpclab.core.kinematics_casadi import (
    log3_expression,
    rpy_expression,
    rpy_to_matrix_expression,
    tool_transform_expression,
)

_SQP_TOL = 1e-7  # rad/s, max change of the moves between Gauss-Newton iterations


class NonlinearMPC(MPCController):
    name = "nmpc"
    description = "Nonlinear MPC: prediction through the forward kinematics"

    def __init__(self, robot, config=None, qp_path=None):
        super().__init__(robot, config, qp_path)
        self._ipopt: ca.Function | None = None  # built on the first IPOPT solve

    def _fill_initial_guess(self, out: np.ndarray) -> np.ndarray:
        """Write U_bar, flat (6 m,), into ``out``: the previous plan shifted by one sample,
        its last move held (warm start); without a plan, the last command held."""
        n_u = self.qp.n_u
        if self._has_plan:
            out[:-6] = self._z[6:n_u]
            out[-6:] = self._z[n_u - 6 : n_u]
        else:
            out[:] = np.tile(self._u_prev, self.qp.m)
        return out

    def _initial_guess(self) -> np.ndarray:
        """U_bar (m, 6): see :meth:`_fill_initial_guess`."""
        return self._fill_initial_guess(np.empty(self.qp.n_u)).reshape(self.qp.m, 6)

    def _solve(self):
        if self.config.nmpc_method == "ipopt":
            return self._solve_ipopt()
        n_u = self.qp.n_u
        self._fill_initial_guess(self._lin)
        if self.config.nmpc_method == "rti":  # one Gauss-Newton QP
            self._build.trigger()
            solution = self._solve_built()
            return solution, {"sqp_iterations": 1}
        max_iter = self.config.nmpc_max_iterations
        iterations = 0
        sqp_iterations = 0
        solution = QPSolution(None, "not solved", False, 0)
        for _ in range(max_iter):
            self._build.trigger()
            solution = self._solve_built()
            iterations += solution.iterations
            sqp_iterations += 1
            if not solution.ok or solution.x is None:
                break
            step = float(np.max(np.abs(solution.x[:n_u] - self._lin)))
            if step < _SQP_TOL or sqp_iterations == max_iter:
                break
            self._lin[:] = solution.x[:n_u]
        solution.iterations = iterations
        return solution, {"sqp_iterations": sqp_iterations}

    # -- numpy reference (Pinocchio-free CasADi prediction, numpy QP) ----------------
    def reference_prediction(self, q, target, U_bar=None):
        """The Gauss-Newton linearisation along U_bar (m, 6), from Pinocchio in numpy:
        S[i, j] = T Lc[i, j] J(q_bar_i)."""
        qp, T = self.qp, self.config.sample_time_s
        U_bar = self._initial_guess() if U_bar is None else np.asarray(U_bar, float)
        S = np.zeros((6 * qp.p, 6 * qp.m))
        ys, errs = [], []
        q_bar = np.array(q, float)
        for i in range(qp.p):
            q_bar = q_bar + T * U_bar[min(i, qp.m - 1)]
            y, err = self.output_and_error(q_bar, target)
            ys.append(y)
            errs.append(err)
            J = self.jacobian(q_bar)
            for j in range(qp.m):
                S[6 * i : 6 * i + 6, 6 * j : 6 * j + 6] = T * qp.cumulative[i, j] * J
        u_bar = U_bar.ravel()
        c = np.concatenate(ys) - S @ u_bar
        error0 = S @ u_bar + np.concatenate(errs)
        return c, S, error0

    # -- IPOPT on the full NLP -------------------------------------------------------
    def _build_ipopt(self) -> ca.Function:
        """The IPOPT solver of the full NLP (and its bounds, kept on self)."""
        cfg, qp = self.config, self.qp
        p, m, T = qp.p, qp.m, cfg.sample_time_s
        z = ca.MX.sym("z", qp.n)
        q0 = ca.MX.sym("q0", 6)
        r = ca.MX.sym("r", 6)
        u_prev = ca.MX.sym("u_prev", 6)
        U = ca.reshape(z[: qp.n_u], 6, m)
        eps = z[qp.n_u]
        wy = ca.DM(cfg.output_weights)
        wu = ca.DM(cfg.mv_weights)
        wd = ca.DM(cfg.mv_rate_weights)
        q_sym = ca.SX.sym("q", 6)
        r_sym = ca.SX.sym("r", 6)
        R_q, p_q = tool_transform_expression(self.robot.model, q_sym)
        if cfg.orientation_error == "rpy":
            d = r_sym - ca.vertcat(p_q, rpy_expression(R_q))
            e_sym = ca.vertcat(d[:3], ca.atan2(ca.sin(d[3:]), ca.cos(d[3:])))
        else:
            e_sym = ca.vertcat(
                r_sym[:3] - p_q, log3_expression(rpy_to_matrix_expression(r_sym[3:]) @ R_q.T)
            )
        y_sym = ca.vertcat(p_q, rpy_expression(R_q))
        stage = ca.Function("stage_nlp", [q_sym, r_sym], [y_sym, e_sym])
        J: ca.MX | float = 0
        g: list[ca.MX] = []
        lbg: list[float] = []
        ubg: list[float] = []
        q = q0
        for i in range(p):
            u = U[:, min(i, m - 1)]
            q = q + T * u
            y, e = stage(q, r)
            J += ca.sumsqr(wy * e)
            J += ca.sumsqr(wu * u)
            for j in qp.bounded_channels:
                g += [y[int(j)] - eps, y[int(j)] + eps]
                lbg += [-math.inf, float(qp.y_lo[j])]
                ubg += [float(qp.y_hi[j]), math.inf]
        for i in range(m):
            du = U[:, i] - (u_prev if i == 0 else U[:, i - 1])
            J += ca.sumsqr(wd * du)
            g.append(du)
            lbg += list(-self.du_max)
            ubg += list(self.du_max)
        J += cfg.ecr * eps**2
        nlp: dict[str, ca.MX] = {
            "x": z,
            "p": ca.vertcat(q0, r, u_prev),
            "f": J,
            "g": ca.vertcat(*g),
        }
        opts: dict[str, Any] = {
            "ipopt.print_level": 0,
            "print_time": False,
            "ipopt.sb": "yes",
            "ipopt.max_wall_time": float(cfg.solve_time_limit_s),
            "ipopt.tol": 1e-10,
            "ipopt.max_iter": 200,
            # the MX graph expanded to SX: evaluations several times faster
            "expand": True,
        }
        solver = ca.nlpsol("nmpc_ipopt", "ipopt", nlp, opts)
        self._ipopt_lbg = np.array(lbg, float)
        self._ipopt_ubg = np.array(ubg, float)
        self._ipopt_lbx = np.concatenate([np.tile(-self.mv_max, m), [0.0]])
        self._ipopt_ubx = np.concatenate([np.tile(self.mv_max, m), [math.inf]])
        return solver

    def _solve_ipopt(self):
        if self._ipopt is None:
            self._ipopt = self._build_ipopt()
        guess = self._initial_guess()
        x0 = np.concatenate([guess.ravel(), [0.0]])
        res = self._ipopt(
            x0=x0,
            p=np.concatenate([self._q, self._r, self._u_prev]),
            lbx=self._ipopt_lbx,
            ubx=self._ipopt_ubx,
            lbg=self._ipopt_lbg,
            ubg=self._ipopt_ubg,
        )
        stats = self._ipopt.stats()
        status = str(stats.get("return_status", "unknown"))
        ok = bool(stats.get("success", False))
        x = np.asarray(res["x"], float).ravel()
        # the QP data around the solution, for the record's prediction and cost terms
        self._lin[:] = x[: self.qp.n_u] if np.isfinite(x).all() else guess.ravel()
        self._build.trigger()
        return QPSolution(x if ok else None, status, ok, int(stats.get("iter_count", 0))), {}
