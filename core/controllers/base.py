"""The controller interface, the step record and the fallback policy shared by all MPCs."""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from mpclab.core.controllers.codegen import (
    N_PARAMS,
    PARAM_SLICES,
    QP_PATH_COMPILED,
    QP_PATH_NUMERIC,
    QP_PATHS,
    Buffered,
    compiled_fits,
    lin_size,
    qp_functions,
)
from mpclab.core.controllers.config import MPCConfig
from mpclab.core.controllers.numeric import NumericBuilder, NumericPost
from mpclab.core.controllers.qp import CondensedQP, QPSolution, make_backend
from mpclab.core.robot import Robot, pose_error, rotation_error

FALLBACK_SHIFTED = "shifted"
FALLBACK_DECELERATE = "decelerate"
COST_TERMS = ("J_y", "J_u", "J_du", "J_eps")  # the order of the post function's output


@dataclass(slots=True)
class StepRecord:
    """What one controller step did, for the app to draw and the run record to keep."""

    status: str  # solver status ("solved", "primal infeasible", ...)
    ok: bool  # the solve was accepted and its command applied
    iterations: int  # QP iterations (sum over SQP iterations for the NMPC)
    solve_time_s: float  # wall time of the whole controller step (perf_counter)
    cost: dict[str, float]  # J_y, J_u, J_du, J_eps at the applied plan
    predicted_outputs: np.ndarray  # (p, 6) predicted poses y(k+1..k+p) (angles wrapped)
    slack: float  # eps of the soft output bounds (0 when no bound is active)
    fallback: str | None = None  # None, "shifted" or "decelerate"
    mv_at_bound: int = 0  # MV components of the command at |u| = u_max
    rate_at_bound: int = 0  # components with |u(k) - u(k-1)| at the rate bound
    alarm: bool = False  # K failures in a row: decelerating to rest
    extra: dict = field(default_factory=dict)


class MPCController:
    """Common machinery: the condensed QP (built by one compiled function for small
    horizons, condensed in numpy around a compiled per-stage function for large ones:
    ``qp_path``, chosen by :func:`~core.controllers.codegen.compiled_fits` unless given), its
    back end, the fallback policy.

    ``step(q, target)`` returns ``(command (6,) rad/s, StepRecord)``; it never sleeps,
    draws or logs. Subclasses set ``name`` (the builder kind) and fill the ``lin`` input
    (:meth:`_set_linearisation`).
    """

    name = "mpc"
    description = ""
    #: the QP's Hessian and constraint matrix change every step (False: only f and bounds)
    structure_changes = True

    def __init__(self, robot: Robot, config: MPCConfig | None = None, qp_path: str | None = None):
        self.robot = robot
        self.config = cfg = config if config is not None else MPCConfig()
        self.mv_max = cfg.mv_limit(robot.limits.velocity)
        self.du_max = cfg.rate_limit_per_interval()
        lim = robot.limits
        self.qp = qp = CondensedQP(cfg, self.mv_max, lim.lower, lim.upper)
        p, m, n, rows = qp.p, qp.m, qp.n, qp.n_rows
        self.params = np.zeros(N_PARAMS)
        for key, value in (
            ("wy", cfg.output_weights),
            ("wu", cfg.mv_weights),
            ("wdu", cfg.mv_rate_weights),
            ("rho", [cfg.ecr]),
            ("umax", self.mv_max),
            ("dumax", self.du_max),
            ("ylo", cfg.output_min),
            ("yhi", cfg.output_max),
            ("T", [cfg.sample_time_s]),
            ("damping", [1e-3]),
            ("qlo", lim.lower),
            ("qhi", lim.upper),
            ("brake", qp.brake),
        ):
            self.params[PARAM_SLICES[key]] = value
        self.orientation = cfg.orientation_error
        bounded = tuple(int(c) for c in qp.bounded_channels)
        if qp_path is None:
            qp_path = QP_PATH_COMPILED if compiled_fits(self.name, p, m) else QP_PATH_NUMERIC
        if qp_path not in QP_PATHS:
            raise ValueError(f"qp_path: one of {QP_PATHS}")
        #: "compiled" (one symbolic function per horizon, fastest steps, for small horizons)
        #: or "numeric" (numpy condensing around a compiled per-stage kinematics function)
        self.qp_path = qp_path
        self._qr = np.zeros(12)  # one buffer: a single finiteness check covers both
        self._q = self._qr[:6]  # measured joints, rad
        self._r = self._qr[6:]  # target pose, m and rad
        self._u_prev = np.zeros(6)  # the last applied command, rad/s
        self._lin = np.zeros(lin_size(self.name, m))
        self._c = np.zeros(6 * p)
        self._S = np.zeros((6 * p, 6 * m))
        self._e0 = np.zeros(6 * p)
        self._z = np.zeros(n)
        self._command = np.zeros(6)
        self._z_unc = np.zeros(n)
        self._violation = np.zeros(1)
        self._lo = np.zeros(6)
        self._hi = np.zeros(6)
        self._neg_mv_max = -self.mv_max
        self._diff = np.zeros(6)
        build_in = [self._q, self._r, self._u_prev, self._lin, self.params]
        build_out = [
            qp.H,
            qp.f,
            qp.A,
            qp.bu,
            qp.bl,
            self._c,
            self._S,
            self._e0,
            self._z_unc,
            self._violation,
        ]
        post_in = [
            self._z,
            self._c,
            self._S,
            self._e0,
            self._u_prev,
            self.params,
            self._command,
            self._r,
        ]
        post_out = [np.zeros(4), np.zeros((p, 6)), np.zeros(2)]
        self._build: Buffered | NumericBuilder
        self._post: Buffered | NumericPost
        if qp_path == QP_PATH_COMPILED:
            builder, post = qp_functions(robot.model, self.name, p, m, bounded, self.orientation)
            self._build = Buffered(builder, inputs=build_in, outputs=build_out)
            self._post = Buffered(post, inputs=post_in, outputs=post_out)
        else:
            self._build = NumericBuilder(
                robot.model, self.name, p, m, bounded, self.orientation, build_in, build_out
            )
            self._post = NumericPost(p, m, self.orientation, post_in, post_out)
        assert rows == qp.A.shape[0]
        self.backend = make_backend(cfg.qp_solver, qp, cfg.solve_time_limit_s)
        self._has_plan = False
        self.consecutive_failures = 0
        self.failures = 0
        # callable(step_index) -> bool: force a failed solve
        self.fault_injector: Callable[[int], bool] | None = None
        self._step_index = 0
        self._built_once = False

    @property
    def plan(self) -> np.ndarray | None:
        """(m, 6) the moves being applied (the last accepted plan, shifted after a failure)."""
        return self._z[: self.qp.n_u].reshape(self.qp.m, 6) if self._has_plan else None

    @plan.setter
    def plan(self, moves) -> None:
        if moves is None:
            self._has_plan = False
        else:
            self._z[: self.qp.n_u] = np.asarray(moves, float).ravel()
            self._has_plan = True

    @property
    def u_prev(self) -> np.ndarray:
        """The last applied command (6,) [rad/s]."""
        return self._u_prev

    @u_prev.setter
    def u_prev(self, value) -> None:
        self._u_prev[:] = value

    # -- interface -------------------------------------------------------------------
    def reset(self, q0, u0=None) -> None:
        """Start afresh at joints q0 (6,) [rad] with last command u0 (default 0)."""
        self._u_prev[:] = 0.0 if u0 is None else np.asarray(u0, float)
        self.plan = None
        self.consecutive_failures = 0
        self.failures = 0
        self._step_index = 0
        self._built_once = False

    def step(self, q, target) -> tuple[np.ndarray, StepRecord]:
        # the hot path: few numpy calls, preallocated buffers, dot products as finiteness
        # checks (NaN and inf propagate through them)
        t0 = time.perf_counter()
        qr = self._qr
        qr[:6] = q
        qr[6:] = target
        extra: dict
        if not math.isfinite(qr @ qr):
            # a corrupt measurement or set-point never reaches a solver
            solution, extra = QPSolution(None, "non-finite measurement", False, 0), {}
            qr[~np.isfinite(qr)] = 0.0
            self._build.trigger()  # finite QP data for the record's prediction
        else:
            solution, extra = self._solve()
        if self.fault_injector is not None and self.fault_injector(self._step_index):
            solution = QPSolution(None, "injected fault", False, solution.iterations)
        self._step_index += 1
        n_u = self.qp.n_u
        z = solution.x
        fallback = None
        u_prev, command, lo, hi = self._u_prev, self._command, self._lo, self._hi
        # the hard MV and MV-rate bounds of u(k), independent of what the solver said
        # (four 6-vector ufuncs: faster than one broadcast over a (2, 6) box)
        np.subtract(u_prev, self.du_max, out=lo)
        np.maximum(lo, self._neg_mv_max, out=lo)
        np.add(u_prev, self.du_max, out=hi)
        np.minimum(hi, self.mv_max, out=hi)
        accepted = False
        if solution.ok and z is not None and math.isfinite(z @ z):
            z6 = z[:6]
            np.minimum(np.maximum(z6, lo, out=command), hi, out=command)
            d = np.subtract(command, z6, out=self._diff)
            accepted = bool(d @ d <= 1e-12)
        if accepted:
            self.consecutive_failures = 0
            self._z[:] = z
            self._has_plan = True
            assert z is not None  # accepted: a finite solution
            slack = max(float(z[n_u]), 0.0)
        else:
            self.failures += 1
            self.consecutive_failures += 1
            plan = self.plan
            if plan is not None and self.consecutive_failures < (
                self.config.max_consecutive_failures
            ):
                plan[:-1] = plan[1:].copy()  # shift by one sample, hold the last move
                fallback = FALLBACK_SHIFTED
            else:
                decel = u_prev - np.clip(u_prev, -self.du_max, self.du_max)
                self.plan = np.tile(decel, (self.qp.m, 1))
                fallback = FALLBACK_DECELERATE
            self._z[n_u] = 0.0
            slack = 0.0
            np.minimum(np.maximum(self._z[:6], lo, out=command), hi, out=command)
            if not np.isfinite(command).all():  # cannot happen; never reach the plant
                command[:] = 0.0
            for buf in (self._c, self._S, self._e0):
                if not np.isfinite(buf).all():
                    buf[:] = 0.0
        self._post.trigger()
        cost_v, predicted, counts = self._post.outputs
        u_prev[:] = command
        at_mv, at_rate = counts.tolist()
        record = StepRecord(
            solution.status,
            accepted,
            solution.iterations,
            0.0,
            dict(zip(COST_TERMS, cost_v.tolist(), strict=True)),
            predicted.copy(),
            slack,
            fallback,
            int(at_mv),
            int(at_rate),
            fallback == FALLBACK_DECELERATE,
            extra,
        )
        out = command.copy()
        record.solve_time_s = time.perf_counter() - t0
        return out, record

    # -- what each controller supplies ---------------------------------------------------
    def _set_linearisation(self) -> None:
        """Fill ``self._lin`` for this step (B for the LMPC, U_bar for the NMPC)."""

    def _solve(self) -> tuple[QPSolution, dict]:
        self._set_linearisation()
        self._build.trigger()
        return self._solve_built(), {}

    def _solve_built(self) -> QPSolution:
        """Solve the QP the builder just filled. When its unconstrained minimiser (computed
        by the builder) breaks no constraint, that is the solution and no solver runs."""
        v = self._violation[0]
        if v <= 1e-9 and math.isfinite(v):
            return QPSolution(self._z_unc.copy(), "solved", True, 0)
        changed = self.structure_changes or not self._built_once
        self._built_once = True
        return self.backend.solve(structure_changed=changed)

    # -- the numpy reference of the same QP (tests compare the compiled builder to it) ---
    def reference_prediction(self, q, target):
        """(c (6p,), S (6p, 6m), error0 (6p,)) computed in numpy from Pinocchio."""
        raise NotImplementedError

    def reference_qp(self, q, target) -> CondensedQP:
        """A CondensedQP filled by the numpy reference implementation."""
        lim = self.robot.limits
        ref = CondensedQP(self.config, self.mv_max, lim.lower, lim.upper)
        q = np.asarray(q, float)
        c, S, error0 = self.reference_prediction(q, np.asarray(target, float))
        ref.build(c, S, error0, self._u_prev.copy(), q=q)
        return ref

    def jacobian(self, q) -> np.ndarray:
        """(6, 6) dy/dq of the output coordinates the MPC predicts: the analytic Jacobian
        for "rpy", the geometric one for "log" (Pinocchio)."""
        if self.orientation == "rpy":
            return self.robot.analytic_jacobian(q)
        return self.robot.geometric_jacobian(q)

    def output_and_error(self, q, target) -> tuple[np.ndarray, np.ndarray]:
        """(y (6,), target - y (6,)) in the output coordinates the MPC uses (Pinocchio)."""
        pose = self.robot.pose(q)
        if self.orientation == "rpy":
            return pose, pose_error(target, pose)
        err = np.concatenate(
            [
                target[:3] - pose[:3],
                rotation_error(target[3:], self.robot.tool_transform(q).rotation),
            ]
        )
        return np.concatenate([pose[:3], -err[3:]]), err


class LinearModelMPC(MPCController):
    """MPC on y(k+1) = y(k) + T B u(k) with B a (6, 6) Jacobian; subclasses choose B."""

    def _reference_jacobian(self, q: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def reference_prediction(self, q, target):
        B = self._reference_jacobian(q)
        y0, err = self.output_and_error(q, target)
        p = self.qp.p
        return np.tile(y0, p), self.qp.linear_prediction_matrix(B), np.tile(err, p)
