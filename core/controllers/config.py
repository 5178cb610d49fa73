"""MPC configuration: the paper's Tables 1-2 as a frozen dataclass (SI units inside)."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace

import numpy as np
from mpclab.core.errors import ConfigError

DEG = math.pi / 180.0

RATE_PER_INTERVAL = "per_interval"
RATE_PER_SECOND_SQUARED = "per_s2"
RATE_BOUND_READINGS = (RATE_PER_INTERVAL, RATE_PER_SECOND_SQUARED)
QP_SOLVERS = ("daqp", "osqp")
ORIENTATION_ERRORS = ("log", "rpy")
NMPC_METHODS = ("rti", "sqp", "ipopt")
#: The accepted horizons [samples]. Every one builds in well under 10 s and 500 MB (large
#: horizons take the numeric condensing, :mod:`core.controllers.numeric`: 0.2-0.6 s here,
#: cold). The control horizon is bounded by the step time: at p = 100 an AMPC step took
#: 1.0 ms median and 8.3 ms at p99 (CPU) at m = 30, but 6 ms median and 160 ms at p99 at
#: m = 100, where a QP of 601 variables is solved in every transient.
MAX_PREDICTION_HORIZON = 100
MAX_CONTROL_HORIZON = 30


@dataclass(frozen=True)
class MPCConfig:
    """Everything a controller needs, with the paper's defaults (Tables 1-2).

    Weights follow the MATLAB MPC Toolbox convention: each cost term is
    ``(weight * error)^2``; the ECR weights the slack squared.

    Output order: x, y, z [m], roll, pitch, yaw [rad]. MV = joint speeds [rad/s].
    ``mv_max`` None means the joint speed limits of the URDF.
    The MV-rate bound ``mv_rate_max`` is read per ``rate_bound_reading``:
    ``per_interval`` (MATLAB: |u(k) - u(k-1)| <= value, in rad/s) or ``per_s2``
    (|u(k) - u(k-1)| / T <= value, in rad/s^2).
    """

    sample_time_s: float = 0.01
    prediction_horizon: int = 5
    control_horizon: int = 3
    output_weights: tuple[float, ...] = (90.0, 90.0, 90.0, 50.0, 50.0, 50.0)
    mv_weights: tuple[float, ...] = (1.5,) * 6
    mv_rate_weights: tuple[float, ...] = (0.044,) * 6
    ecr: float = 500.0
    mv_max: tuple[float, ...] | None = None  # rad/s; None = URDF velocity limits
    mv_rate_max: tuple[float, ...] = (10.0 * DEG,) * 6
    rate_bound_reading: str = RATE_PER_INTERVAL
    output_min: tuple[float, ...] = (-0.56, -0.58, -0.112, -math.pi, -math.pi, -math.pi)
    output_max: tuple[float, ...] = (0.58, 0.58, 0.85, math.pi, math.pi, math.pi)
    #: LMPC linearisation point [rad]; None = the pose at reset (the start pose).
    linearization_q: tuple[float, ...] | None = None
    qp_solver: str = "daqp"
    #: How the orientation is tracked. "log" (default): the error is the rotation vector
    #: log(R_target R^T), predicted through the geometric Jacobian: no singularity at
    #: pitch = +-90 deg. "rpy": the paper's literal outputs roll, pitch, yaw, predicted
    #: through the analytic Jacobian (eqs. 4-9); singular at pitch = +-90 deg. Output weights
    #: 4-6 weigh the rotation-vector components (about base x, y, z) or roll, pitch, yaw.
    orientation_error: str = "log"
    #: NMPC: "rti" (one Gauss-Newton QP per sample), "sqp" (Gauss-Newton QPs iterated to
    #: convergence) or "ipopt" (the full NLP through IPOPT).
    nmpc_method: str = "rti"
    nmpc_max_iterations: int = 10
    #: Wall-time limit of one solve [s] (IPOPT and OSQP are told; DAQP is checked after).
    solve_time_limit_s: float = 0.05
    #: Consecutive failed solves after which the fallback decelerates to rest.
    max_consecutive_failures: int = 3

    def __post_init__(self):
        errors = validate_config(self)
        if errors:
            first, *others = errors
            raise ConfigError(first.field, first.message, tuple(others))

    # -- derived -----------------------------------------------------------------
    def mv_limit(self, velocity_limits: np.ndarray) -> np.ndarray:
        return np.array(self.mv_max if self.mv_max is not None else velocity_limits, float)

    def rate_limit_per_interval(self) -> np.ndarray:
        """|u(k) - u(k-1)| bound [rad/s] for each joint, per the active reading."""
        r = np.array(self.mv_rate_max, dtype=float)
        return r if self.rate_bound_reading == RATE_PER_INTERVAL else r * self.sample_time_s

    def replace(self, **changes) -> MPCConfig:
        return replace(self, **changes)

    def to_dict(self) -> dict:
        return asdict(self)


def _finite(values) -> bool:
    return all(isinstance(v, (int, float)) and math.isfinite(v) for v in values)


def validate_config(c: MPCConfig) -> list[ConfigError]:
    """The problems with a configuration, one per field; empty when it is valid."""
    errs: list[ConfigError] = []

    def six(name, values, positive=False, nonneg=False):
        if values is None:
            return
        if len(values) != 6:
            errs.append(ConfigError(name, f"expected 6 values, got {len(values)}"))
            return
        if not _finite(values):
            errs.append(ConfigError(name, "values must be finite numbers"))
            return
        if positive and min(values) <= 0:
            errs.append(ConfigError(name, "values must be > 0"))
        if nonneg and min(values) < 0:
            errs.append(ConfigError(name, "values must be >= 0"))

    if not (
        isinstance(c.sample_time_s, (int, float))
        and math.isfinite(c.sample_time_s)
        and 1e-4 <= c.sample_time_s <= 1.0
    ):
        errs.append(ConfigError("sample_time_s", "must be in [0.0001, 1] s"))
    p_max, m_max = MAX_PREDICTION_HORIZON, MAX_CONTROL_HORIZON
    if not isinstance(c.prediction_horizon, int) or not 1 <= c.prediction_horizon <= p_max:
        errs.append(ConfigError("prediction_horizon", f"must be an integer in [1, {p_max}]"))
    if not isinstance(c.control_horizon, int) or not 1 <= c.control_horizon <= m_max:
        errs.append(ConfigError("control_horizon", f"must be an integer in [1, {m_max}]"))
    elif isinstance(c.prediction_horizon, int) and c.control_horizon > c.prediction_horizon:
        errs.append(ConfigError("control_horizon", "must be <= prediction_horizon"))
    six("output_weights", c.output_weights, nonneg=True)
    six("mv_weights", c.mv_weights, nonneg=True)
    six("mv_rate_weights", c.mv_rate_weights, nonneg=True)
    six("mv_max", c.mv_max, positive=True)
    six("mv_rate_max", c.mv_rate_max, positive=True)
    six("output_min", c.output_min)
    six("output_max", c.output_max)
    six("linearization_q", c.linearization_q)
    if not errs and any(lo >= hi for lo, hi in zip(c.output_min, c.output_max, strict=True)):
        errs.append(ConfigError("output_min", "each must be < output_max"))
    if not (isinstance(c.ecr, (int, float)) and math.isfinite(c.ecr) and c.ecr >= 0):
        errs.append(ConfigError("ecr", "must be a finite number >= 0"))
    if c.rate_bound_reading not in RATE_BOUND_READINGS:
        errs.append(ConfigError("rate_bound_reading", f"one of {RATE_BOUND_READINGS}"))
    if c.orientation_error not in ORIENTATION_ERRORS:
        errs.append(ConfigError("orientation_error", f"one of {ORIENTATION_ERRORS}"))
    if c.qp_solver not in QP_SOLVERS:
        errs.append(ConfigError("qp_solver", f"one of {QP_SOLVERS}"))
    if c.nmpc_method not in NMPC_METHODS:
        errs.append(ConfigError("nmpc_method", f"one of {NMPC_METHODS}"))
    if not isinstance(c.nmpc_max_iterations, int) or not 1 <= c.nmpc_max_iterations <= 100:
        errs.append(ConfigError("nmpc_max_iterations", "must be an integer in [1, 100]"))
    if not (isinstance(c.solve_time_limit_s, (int, float)) and 1e-4 <= c.solve_time_limit_s <= 10):
        errs.append(ConfigError("solve_time_limit_s", "must be in [0.0001, 10] s"))
    if not isinstance(c.max_consecutive_failures, int) or c.max_consecutive_failures < 1:
        errs.append(ConfigError("max_consecutive_failures", "must be an integer >= 1"))
    return errs
