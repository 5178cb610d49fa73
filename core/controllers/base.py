"""The controller interface, the step record and the fallback policy shared by all MPCs."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from core.controllers.config import MPCConfig
from core.controllers.qp import CondensedQP, QPSolution, make_backend
from core.robot import Robot, pose_error, wrap_angle

FALLBACK_SHIFTED = "shifted"
FALLBACK_DECELERATE = "decelerate"


@dataclass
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
    extra: dict = field(default_factory=dict)


class MPCController:
    """Common machinery: the condensed QP, its back end, the fallback policy.

    Subclasses provide :meth:`_prediction` (the affine prediction ``Y = c + S u``).
    ``step(q, target)`` returns ``(command (6,) rad/s, StepRecord)``; it never sleeps,
    draws or logs.
    """

    name = "mpc"
    description = ""

    def __init__(self, robot: Robot, config: MPCConfig | None = None):
        self.robot = robot
        self.config = config if config is not None else MPCConfig()
        self.mv_max = self.config.mv_limit(robot.limits.velocity)
        self.du_max = self.config.rate_limit_per_interval()
        self.qp = CondensedQP(self.config, self.mv_max)
        self.backend = make_backend(self.config.qp_solver, self.qp,
                                    self.config.solve_time_limit_s)
        self.u_prev = np.zeros(6)
        self.plan: np.ndarray | None = None  # (m, 6) last accepted moves
        self.consecutive_failures = 0
        self.failures = 0
        self.fault_injector = None  # callable(step_index) -> bool: force a failed solve
        self._step_index = 0

    # -- interface -------------------------------------------------------------------
    def reset(self, q0, u0=None) -> None:
        """Start afresh at joints q0 (6,) [rad] with last command u0 (default 0)."""
        self.u_prev = np.zeros(6) if u0 is None else np.array(u0, float)
        self.plan = None
        self.consecutive_failures = 0
        self.failures = 0
        self._step_index = 0

    def step(self, q, target) -> tuple[np.ndarray, StepRecord]:
        t0 = time.perf_counter()
        q = np.asarray(q, float)
        target = np.asarray(target, float)
        solution, c, S, error0, extra = self._solve(q, target)
        if self.fault_injector is not None and self.fault_injector(self._step_index):
            solution = QPSolution(None, "injected fault", False, solution.iterations)
        self._step_index += 1
        z = solution.x
        fallback = None
        accepted = (
            solution.ok and z is not None and np.all(np.isfinite(z))
            and np.all(np.abs(z[:6]) <= self.mv_max + 1e-6)
            and np.all(np.abs(z[:6] - self.u_prev) <= self.du_max + 1e-6)
        )
        if accepted:
            self.consecutive_failures = 0
            moves = z[: self.qp.n_u].reshape(self.qp.m, 6)
            self.plan = moves.copy()
            slack = float(max(z[self.qp.n_u], 0.0))
        else:
            self.failures += 1
            self.consecutive_failures += 1
            if self.plan is not None and self.consecutive_failures < (
                self.config.max_consecutive_failures
            ):
                self.plan = np.vstack([self.plan[1:], self.plan[-1:]])
                fallback = FALLBACK_SHIFTED
            else:
                decel = self.u_prev - np.clip(self.u_prev, -self.du_max, self.du_max)
                self.plan = np.tile(decel, (self.qp.m, 1))
                fallback = FALLBACK_DECELERATE
            moves = self.plan
            z = np.concatenate([moves.ravel(), [0.0]])
            slack = 0.0
        command = np.clip(moves[0], self.u_prev - self.du_max, self.u_prev + self.du_max)
        command = np.clip(command, -self.mv_max, self.mv_max)
        if not np.all(np.isfinite(command)):  # cannot happen; never let it reach the plant
            command = np.zeros(6)
        cost = self.qp.cost_terms(z, S, error0, self.u_prev)
        predicted = (c + S @ z[: self.qp.n_u]).reshape(self.qp.p, 6)
        predicted[:, 3:] = wrap_angle(predicted[:, 3:])
        mv_at_bound = int(np.sum(np.abs(command) >= self.mv_max - 1e-6))
        rate_at_bound = int(np.sum(np.abs(command - self.u_prev) >= self.du_max - 1e-6))
        self.u_prev = command
        record = StepRecord(
            status=solution.status,
            ok=bool(accepted),
            iterations=solution.iterations,
            solve_time_s=time.perf_counter() - t0,
            cost=cost,
            predicted_outputs=predicted,
            slack=slack,
            fallback=fallback,
            mv_at_bound=mv_at_bound,
            rate_at_bound=rate_at_bound,
            extra=extra,
        )
        return command.copy(), record

    # -- the part each controller supplies ------------------------------------------------
    def _prediction(self, q: np.ndarray, target: np.ndarray):
        """Return (c (6p,), S (6p, 6m), error0 (6p,)) of the affine prediction."""
        raise NotImplementedError

    def _solve(self, q, target):
        c, S, error0 = self._prediction(q, target)
        self.qp.build(c, S, error0, self.u_prev)
        return self.backend.solve(), c, S, error0, {}


class LinearModelMPC(MPCController):
    """MPC on y(k+1) = y(k) + T B u(k) with B a (6, 6) Jacobian; subclasses choose B."""

    def _jacobian(self, q: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def _prediction(self, q, target):
        B = self._jacobian(q)
        y0 = self.robot.pose(q)
        p = self.qp.p
        c = np.tile(y0, p)
        S = self.qp.linear_prediction_matrix(B)
        error0 = np.tile(pose_error(target, y0), p)
        return c, S, error0
