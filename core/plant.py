"""The plant under the MPC: six joint-speed PID loops on the arm's rigid-body dynamics.

``DynamicPlant``: rigid-body forward dynamics integrated at 1 kHz (semi-implicit Euler;
one compiled function per control period, checked against Pinocchio's ABA stepped in
Python); each joint's torque is

    tau = g(q) + kp (u_ref - qd) + ki * integral(u_ref - qd) + kd * d/dt(u_ref - qd)

clipped to the URDF torque limits, with clamping anti-windup (the integrator stops while the
torque is saturated in the direction of the error). The joint ranges are hard stops: a joint
that reaches one stops there.

``IdealPlant``: the joints follow the commanded speeds exactly (the MPC's own model of the
joints), within the same ranges. For teaching and comparison.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from mpclab.core.dynamics_casadi import (
    N_PLANT_PARAMS,
    N_STATE,
    PLANT_PARAM_SLICES,
    STATE_SLICES,
    plant_function,
)
from mpclab.core.errors import ConfigError
from mpclab.core.native import Buffered
from mpclab.core.robot import Robot

PLANT_KINDS = ("dynamic", "ideal")
MAX_STEPS_PER_CALL = 100  # plant steps per compiled call (longer holds are split)

PID_UNITS = {"kp": "N m s/rad", "ki": "N m/rad", "kd": "N m s^2/rad"}
#: The joint-speed PID gains accepted, per gain a (6,) lower and a (6,) upper bound, found by
#: measurement (``scripts/pid_sweep.py`` prints this table; ``--check`` checks it): AMPC and
#: NMPC on six moves (the standard scenario, the arm unfolding from its most folded pose,
#: held folded, a fast base turn, a base turn stretched out, a wrist turn) stay stable (no
#: NaN, hard stop, held torque limit or sustained oscillation: a ringing that dies out is
#: allowed) and on target at the defaults, at every corner of the box with all joints at
#: once and one joint at a time, at 32 random corners of the 18 gains and at 16 random
#: inner points. Each joint alone was measured stable over a wider range (kp of joint 1:
#: 53 to 100); the box keeps a margin of 1.3 on those, and its bounds trade off: the damping
#: kp / (2 sqrt(ki M)) limits ki at kp's low end, the explicit 1 kHz loop
#: (kp dt + 2 kd) / M < 2 limits kd at kp's top (and kp of joint 1 itself: its inertia falls
#: to 0.052 kg m^2 with the arm folded). ki and kd may be 0 (gravity is compensated); kp may
#: not (no damping then). For the default MPC settings (100 Hz) and the 1 kHz plant.
PID_LIMITS: dict[str, tuple[tuple[float, ...], tuple[float, ...]]] = {
    "kp": ((80.0, 170.0, 30.0, 0.65, 0.46, 0.17), (90.0, 210.0, 40.0, 2.0, 1.0, 0.5)),
    "ki": ((0.0, 0.0, 0.0, 0.0, 0.0, 0.0), (24000.0, 68000.0, 19000.0, 380.0, 130.0, 68.0)),
    "kd": ((0.0, 0.0, 0.0, 0.0, 0.0, 0.0), (0.0033, 0.015, 0.0033, 0.0012, 0.0007, 0.00026)),
}


@dataclass(frozen=True)
class PIDGains:
    """Joint-speed PID gains, per joint (6,): kp [N m s/rad], ki [N m/rad], kd [N m s^2/rad].

    Defaults: about 200 rad/s of speed-loop bandwidth on the typical joint inertias of the
    arm (kp ~ M_ii * 200, ki = 50 kp), no derivative action. The MPC assumes the joints
    follow its speed commands at once, so the speed loops must be several times faster
    than the MPC's own closed loop: at 50 rad/s the loop limit-cycles. Joint 1's gain is
    held lower because its inertia falls to 0.053 kg m^2 with the arm folded, where a
    stiffer gain would make the 1 kHz explicit integration unstable (kp dt / M < 2).

    Each gain of each joint must lie in :data:`PID_LIMITS` (the range measured stable with
    every other gain in its range); outside, a :class:`ConfigError` names the gain
    (``pid.kp``), the joint and the range.
    """

    kp: tuple[float, ...] = (90.0, 200.0, 36.0, 1.0, 0.5, 0.2)
    ki: tuple[float, ...] = (4500.0, 10000.0, 1800.0, 50.0, 25.0, 10.0)
    kd: tuple[float, ...] = (0.0,) * 6

    def __post_init__(self):
        for name in ("kp", "ki", "kd"):
            v = getattr(self, name)
            if len(v) != 6 or not all(np.isfinite(v)) or min(v) < 0:
                raise ConfigError(f"pid.{name}", "expected 6 finite values >= 0")
            lo, hi = PID_LIMITS[name]
            for i, (x, a, b) in enumerate(zip(v, lo, hi, strict=True)):
                if not a <= x <= b:
                    raise ConfigError(
                        f"pid.{name}",
                        f"joint {i + 1}: {x:g} outside [{a:g}, {b:g}] {PID_UNITS[name]}, the "
                        "range in which the arm was measured stable with every other gain",
                    )

    def to_dict(self) -> dict:
        return asdict(self)


class Plant:
    """Common state and joint-range handling."""

    kind = "plant"

    def __init__(self, robot: Robot, dt_s: float = 0.001):
        self.robot = robot
        self.dt_s = float(dt_s)
        self.q = np.zeros(6)
        self.qd = np.zeros(6)
        self.tau = np.zeros(6)
        self.limit_hits = 0  # plant steps at which some joint sat at a range limit

    def reset(self, q0, qd0=None) -> None:
        q0 = np.asarray(q0, float)
        if not self.robot.within_limits(q0):
            raise ConfigError("start", "joints outside the joint ranges")
        self.q = q0.copy()
        self.qd = np.zeros(6) if qd0 is None else np.asarray(qd0, float).copy()
        self.tau = np.zeros(6)
        self.limit_hits = 0

    def _enforce_ranges(self) -> np.ndarray:
        lo, hi = self.robot.limits.lower, self.robot.limits.upper
        below, above = self.q < lo, self.q > hi
        at_limit = below | above
        if np.any(at_limit):
            self.limit_hits += 1
            self.q = np.clip(self.q, lo, hi)
            self.qd = np.where(below, np.maximum(self.qd, 0.0), self.qd)
            self.qd = np.where(above, np.minimum(self.qd, 0.0), self.qd)
        return at_limit

    def advance(self, u_ref, duration_s: float) -> None:
        """Hold the joint-speed reference u_ref (6,) [rad/s] for duration_s."""
        n = max(1, round(duration_s / self.dt_s))
        u_ref = np.asarray(u_ref, float)
        for _ in range(n):
            self._substep(u_ref)

    def _substep(self, u_ref: np.ndarray) -> None:
        raise NotImplementedError


class IdealPlant(Plant):
    """q' = u_ref exactly. A constant speed integrates in closed form, so a whole control
    period is one step (a range limit reached inside it clamps the same way)."""

    kind = "ideal"

    def advance(self, u_ref, duration_s: float) -> None:
        u_ref = np.asarray(u_ref, float)
        self.qd = u_ref.copy()
        self.q = self.q + duration_s * u_ref
        self._enforce_ranges()

    def _substep(self, u_ref):
        self.advance(u_ref, self.dt_s)


class DynamicPlant(Plant):
    """Rigid-body dynamics driven by the joint-speed PID loops.

    ``advance`` runs a whole control period through one compiled CasADi function
    (:func:`core.dynamics_casadi.plant_function`: the same step, its dynamics an independent
    Newton-Euler implementation); ``compiled=False`` steps in Python with Pinocchio's ABA
    instead, the reference the compiled period is tested against."""

    kind = "dynamic"

    def __init__(
        self,
        robot: Robot,
        gains: PIDGains | None = None,
        dt_s: float = 0.001,
        compiled: bool = True,
    ):
        super().__init__(robot, dt_s)
        self.compiled = bool(compiled)
        self._x = np.zeros(N_STATE)
        self._x_next = np.zeros(N_STATE)  # not aliased with the input
        self._u = np.zeros(6)
        self._prm = np.zeros(N_PLANT_PARAMS)
        self._hits = np.zeros(1)
        self._periods: dict[int, tuple[object, Buffered]] = {}
        P = PLANT_PARAM_SLICES  # gains: set_gains; dt and tau_max: at every advance
        self._prm[P["lower"]] = robot.limits.lower
        self._prm[P["upper"]] = robot.limits.upper
        self.set_gains(gains or PIDGains())
        self.tau_max = np.asarray(robot.limits.effort, float)
        self.integral = np.zeros(6)
        self._prev_error = np.zeros(6)
        lo, hi = robot.limits.lower, robot.limits.upper
        self._mid, self._half = (hi + lo) / 2, (hi - lo) / 2
        self._at_limit = False

    def set_gains(self, gains: PIDGains) -> None:
        self.gains = gains
        self._kp = np.asarray(gains.kp, float)
        self._ki = np.asarray(gains.ki, float)
        self._kd = np.asarray(gains.kd, float)
        self._use_kd = bool(np.any(self._kd))
        P = PLANT_PARAM_SLICES
        self._prm[P["kp"]], self._prm[P["ki"]] = self._kp, self._ki
        self._prm[P["kd"]], self._prm[P["use_kd"]] = self._kd, float(self._use_kd)

    def reset(self, q0, qd0=None) -> None:
        super().reset(q0, qd0)
        self.integral = np.zeros(6)
        self._prev_error = np.zeros(6)
        self._at_limit = bool(np.count_nonzero(np.abs(self.q - self._mid) >= self._half))

    def advance(self, u_ref, duration_s: float) -> None:
        if not self.compiled:
            return super().advance(u_ref, duration_s)
        n = max(1, round(duration_s / self.dt_s))
        while n > MAX_STEPS_PER_CALL:  # a long hold: in pieces (one compiled size)
            self._advance_steps(u_ref, MAX_STEPS_PER_CALL)
            n -= MAX_STEPS_PER_CALL
        self._advance_steps(u_ref, n)

    def _advance_steps(self, u_ref, n: int) -> None:
        fn = plant_function(self.robot.model, n)
        entry = self._periods.get(n)
        if entry is None or entry[0] is not fn:  # first use, or the compiled one is ready
            entry = (
                fn,
                Buffered(
                    fn, inputs=[self._x, self._u, self._prm], outputs=[self._x_next, self._hits]
                ),
            )
            self._periods[n] = entry
        x, S = self._x, STATE_SLICES
        x[S["q"]], x[S["qd"]], x[S["integral"]] = self.q, self.qd, self.integral
        x[S["tau"]], x[S["prev_error"]] = self.tau, self._prev_error
        self._u[:] = u_ref
        self._prm[PLANT_PARAM_SLICES["dt"]] = self.dt_s
        self._prm[PLANT_PARAM_SLICES["tau_max"]] = self.tau_max  # an attribute users may set
        entry[1].trigger()
        x = self._x_next
        self.q, self.qd = x[S["q"]].copy(), x[S["qd"]].copy()
        self.integral, self.tau = x[S["integral"]].copy(), x[S["tau"]].copy()
        self._prev_error = x[S["prev_error"]].copy()
        self.limit_hits += int(self._hits[0])
        self._at_limit = bool(np.count_nonzero(np.abs(self.q - self._mid) >= self._half))

    def _substep(self, u_ref):
        # written for few numpy calls (count_nonzero is the cheapest reduction): this runs
        # 1000 times per simulated second
        dt = self.dt_s
        q, qd = self.q, self.qd
        error = u_ref - qd
        tau_raw = self.robot.gravity(q)
        tau_raw += self._kp * error
        tau_raw += self._ki * self.integral
        if self._use_kd:
            tau_raw += self._kd * ((error - self._prev_error) / dt)
            self._prev_error = error
        if self._at_limit or np.count_nonzero(np.abs(tau_raw) > self.tau_max):
            tau = np.clip(tau_raw, -self.tau_max, self.tau_max)
            # clamping anti-windup: no integration while saturated in the error's direction
            # or while pushing into a range limit
            hold = (tau != tau_raw) & (np.sign(error) == np.sign(tau_raw))
            lo, hi = self.robot.limits.lower, self.robot.limits.upper
            hold |= ((q <= lo) & (error < 0)) | ((q >= hi) & (error > 0))
            self.integral = np.where(hold, self.integral, self.integral + error * dt)
        else:
            tau = tau_raw
            self.integral += error * dt
        self.tau = tau
        qdd = self.robot.forward_dynamics(q, qd, tau)
        self.qd = qd + dt * qdd
        self.q = q + dt * self.qd
        self._at_limit = bool(np.count_nonzero(np.abs(self.q - self._mid) >= self._half))
        if self._at_limit:
            self._enforce_ranges()


def make_plant(kind: str, robot: Robot, gains: PIDGains | None = None) -> Plant:
    if kind == "dynamic":
        return DynamicPlant(robot, gains)
    if kind == "ideal":
        return IdealPlant(robot)
    raise ConfigError("plant", f"unknown plant {kind!r}; choose from {', '.join(PLANT_KINDS)}")
