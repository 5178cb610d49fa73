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

import casadi as ca
import numpy as np

from core.controllers.base import MPCController
from core.controllers.qp import QPSolution
from core.kinematics_casadi import prediction_function, tool_pose_expression
from core.robot import pose_error

_SQP_TOL = 1e-7  # rad/s, max change of the moves between Gauss-Newton iterations


class _BufferedFunction:
    """Calls a CasADi function through preallocated numpy buffers (no per-call
    conversion): inputs and outputs are column-major, so a (6, m) CasADi matrix is a
    numpy (m, 6) array here."""

    def __init__(self, function: ca.Function, in_shapes, out_shapes):
        self.inputs = [np.zeros(s) for s in in_shapes]
        self.outputs = [np.zeros(s) for s in out_shapes]
        self._buffer, self._trigger = function.buffer()
        for i, a in enumerate(self.inputs):
            self._buffer.set_arg(i, memoryview(a))
        for i, a in enumerate(self.outputs):
            self._buffer.set_res(i, memoryview(a))

    def __call__(self, *args):
        for dst, src in zip(self.inputs, args, strict=True):
            dst[...] = src
        self._trigger()
        return self.outputs


class NonlinearMPC(MPCController):
    name = "nmpc"
    description = "Nonlinear MPC: prediction through the forward kinematics"

    def __init__(self, robot, config=None):
        super().__init__(robot, config)
        p, m = self.qp.p, self.qp.m
        f = prediction_function(robot.model, p, m, self.config.sample_time_s)
        q0, U = ca.MX.sym("q0", 6), ca.MX.sym("U", 6, m)
        Y, S, _ = f(q0, U)
        dense = ca.Function("prediction_dense", [q0, U], [ca.densify(Y), ca.densify(S)])
        # outputs: Y (6, p) -> numpy (p, 6); S (6p, 6m) -> numpy (6m, 6p)
        self._predict = _BufferedFunction(dense, [(6,), (m, 6)], [(p, 6), (6 * m, 6 * p)])
        self._ipopt = None

    def reset(self, q0, u0=None) -> None:
        super().reset(q0, u0)

    # the affine prediction around the moves U_bar (m, 6)
    def _linearise(self, q, target, U_bar):
        Y, S_t = self._predict(q, U_bar)
        S = S_t.T
        y = Y.ravel()
        u_bar = U_bar.ravel()
        c = y - S @ u_bar
        error0 = S @ u_bar + pose_error(target, Y).ravel()
        return c, S, error0

    def _initial_guess(self) -> np.ndarray:
        if self.plan is not None:
            return np.vstack([self.plan[1:], self.plan[-1:]])
        return np.tile(self.u_prev, (self.qp.m, 1))

    def _solve(self, q, target):
        if self.config.nmpc_method == "ipopt":
            return self._solve_ipopt(q, target)
        U_bar = self._initial_guess()
        iterations = 0
        max_iter = 1 if self.config.nmpc_method == "rti" else self.config.nmpc_max_iterations
        sqp_iterations = 0
        solution = QPSolution(None, "not solved", False, 0)
        for _ in range(max_iter):
            c, S, error0 = self._linearise(q, target, U_bar)
            self.qp.build(c, S, error0, self.u_prev)
            solution = self.backend.solve()
            iterations += solution.iterations
            sqp_iterations += 1
            if not solution.ok:
                break
            U_new = solution.x[: self.qp.n_u].reshape(self.qp.m, 6)
            step = float(np.max(np.abs(U_new - U_bar)))
            U_bar = U_new
            if step < _SQP_TOL:
                break
        solution.iterations = iterations
        return solution, c, S, error0, {"sqp_iterations": sqp_iterations}

    # -- IPOPT on the full NLP -------------------------------------------------------
    def _build_ipopt(self):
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
        fk = ca.Function("fk_nlp", [q_sym], [tool_pose_expression(self.robot.model, q_sym)])
        J = 0
        g, lbg, ubg = [], [], []
        q = q0
        for i in range(p):
            u = U[:, min(i, m - 1)]
            q = q + T * u
            y = fk(q)
            e = ca.vertcat(r[:3] - y[:3], ca.atan2(ca.sin(r[3:] - y[3:]), ca.cos(r[3:] - y[3:])))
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
        nlp = {"x": z, "p": ca.vertcat(q0, r, u_prev), "f": J, "g": ca.vertcat(*g)}
        opts = {
            "ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes",
            "ipopt.max_wall_time": float(cfg.solve_time_limit_s),
            "ipopt.tol": 1e-10, "ipopt.max_iter": 200,
        }
        self._ipopt = ca.nlpsol("nmpc_ipopt", "ipopt", nlp, opts)
        self._ipopt_lbg = np.array(lbg, float)
        self._ipopt_ubg = np.array(ubg, float)
        self._ipopt_lbx = np.concatenate([np.tile(-self.mv_max, m), [0.0]])
        self._ipopt_ubx = np.concatenate([np.tile(self.mv_max, m), [math.inf]])

    def _solve_ipopt(self, q, target):
        if self._ipopt is None:
            self._build_ipopt()
        x0 = np.concatenate([self._initial_guess().ravel(), [0.0]])
        res = self._ipopt(
            x0=x0, p=np.concatenate([q, target, self.u_prev]),
            lbx=self._ipopt_lbx, ubx=self._ipopt_ubx, lbg=self._ipopt_lbg, ubg=self._ipopt_ubg,
        )
        stats = self._ipopt.stats()
        status = str(stats.get("return_status", "unknown"))
        ok = bool(stats.get("success", False))
        x = np.asarray(res["x"], float).ravel()
        U = x[: self.qp.n_u].reshape(self.qp.m, 6)
        c, S, error0 = self._linearise(q, target, U)
        solution = QPSolution(x if ok else None, status, ok, int(stats.get("iter_count", 0)))
        return solution, c, S, error0, {}
