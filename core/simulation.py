"""The deterministic fixed-step closed loop: controller every T, plant every T/10.

:class:`Simulation` can be stepped one control period at a time (the live server does)
or run for a duration (the CLI does); either way it records a run.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from types import SimpleNamespace

import numpy as np
from mpclab.core.controllers import CONTROLLER_NAMES, MPCConfig, make_controller
from mpclab.core.controllers.base import COST_TERMS, StepRecord
from mpclab.core.errors import ConfigError
from mpclab.core.plant import PLANT_KINDS, PIDGains, make_plant
from mpclab.core.robot import Robot, wrap_angle

DEG = math.pi / 180.0

#: The standard scenario (README): the "ready" pose, tool pointing down, to a target
#: 0.2 m away in y, 0.15 m lower, 0.1 m further out, yaw turned by 30 deg.
STANDARD_START_DEG = (0.0, 0.0, 0.0, 0.0, 90.0, 0.0)
STANDARD_TARGET = (0.40, 0.20, 0.40, math.pi, 0.0, 150.0 * DEG)  # m, rad
STANDARD_DURATION_S = 15.0


@dataclass(frozen=True)
class FaultInjection:
    """Faults injected on purpose (tests, teaching): every Nth controller step (0 = never)
    a failed solve, or a NaN in the joint measurement handed to the controller."""

    fail_every: int = 0
    nan_state_every: int = 0

    def __post_init__(self):
        for name in ("fail_every", "nan_state_every"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 0:
                raise ConfigError(f"faults.{name}", "must be an integer >= 0")


@dataclass(frozen=True)
class SimulationConfig:
    controller: str = "ampc"
    plant: str = "dynamic"
    mpc: MPCConfig = field(default_factory=MPCConfig)
    pid: PIDGains = field(default_factory=PIDGains)
    plant_dt_s: float = 0.001
    faults: FaultInjection = field(default_factory=FaultInjection)

    def __post_init__(self):
        if self.controller not in CONTROLLER_NAMES:
            raise ConfigError(
                "controller", f"unknown {self.controller!r}; one of {', '.join(CONTROLLER_NAMES)}"
            )
        if self.plant not in PLANT_KINDS:
            raise ConfigError("plant", f"unknown {self.plant!r}; one of {', '.join(PLANT_KINDS)}")
        ratio = self.mpc.sample_time_s / self.plant_dt_s
        if not (self.plant_dt_s > 0 and abs(ratio - round(ratio)) < 1e-9 and ratio >= 1):
            raise ConfigError("plant_dt_s", "must divide the sample time")

    def to_dict(self) -> dict:
        return {
            "controller": self.controller,
            "plant": self.plant,
            "mpc": self.mpc.to_dict(),
            "pid": self.pid.to_dict(),
            "plant_dt_s": self.plant_dt_s,
            "faults": {
                "fail_every": self.faults.fail_every,
                "nan_state_every": self.faults.nan_state_every,
            },
        }


@dataclass
class Sample:
    """One control period: state at its start, the command applied during it."""

    t: float
    q: np.ndarray
    qd: np.ndarray
    y: np.ndarray
    u: np.ndarray
    target: np.ndarray
    record: StepRecord
    tau: np.ndarray | None = None  # the plant's joint torques over the period [N m]


#: The recorder's columns: (dtype, shape of one sample). Strings and None go in object
#: arrays; the cost terms as numbers (a dict a sample made a class's reports slow to pickle).
RECORD_COLUMNS: dict[str, tuple[type, tuple[int, ...]]] = {
    "t": (float, ()),
    "q": (float, (6,)),
    "qd": (float, (6,)),
    "u": (float, (6,)),
    "y": (float, (6,)),
    "target": (float, (6,)),
    "tau": (float, (6,)),
    "solve_time_s": (float, ()),
    "status": (object, ()),
    "ok": (bool, ()),
    "fallback": (object, ()),
    "iterations": (np.int64, ()),
    "cost": (float, (len(COST_TERMS),)),  # the cost terms, in COST_TERMS order
    "slack": (float, ()),
    "mv_at_bound": (np.int64, ()),
    "rate_at_bound": (np.int64, ()),
}


_SAMPLE_COLUMNS = ("t", "q", "qd", "u", "y", "target")  # read off the Sample
_STEP_COLUMNS = tuple(k for k in RECORD_COLUMNS if k not in (*_SAMPLE_COLUMNS, "tau", "cost"))


class _Column:
    """A recorder column as a read-only numpy view of the samples held."""

    def __set_name__(self, owner, name: str) -> None:
        self.name = name

    def __get__(self, rec: RunRecorder, owner=None) -> np.ndarray:
        view = rec._columns[self.name][rec._start : rec._stop]
        view.flags.writeable = False
        return view


class RunRecorder:
    """Accumulates samples into numpy columns (the run record's body): growable arrays, no
    Python object per sample. Lists of per-sample arrays made every full collection of the
    garbage collector walk each element of every list (at 40 live sessions: 20-400 ms of
    held GIL); numpy arrays are not walked. A column reads as a read-only view
    (``rec.t``, ``rec.q``, ...); recorded cells are never written again, so a view stays
    valid while the recorder grows, trims or compacts (those allocate new arrays)."""

    t = _Column()
    q = _Column()
    qd = _Column()
    u = _Column()
    y = _Column()
    target = _Column()
    tau = _Column()
    solve_time_s = _Column()
    status = _Column()
    ok = _Column()
    fallback = _Column()
    iterations = _Column()
    cost = _Column()
    slack = _Column()
    mv_at_bound = _Column()
    rate_at_bound = _Column()

    def __init__(self, capacity: int = 256) -> None:
        self._columns = self._allocate(max(int(capacity), 1))
        self._start = 0
        self._stop = 0

    @staticmethod
    def _allocate(n: int) -> dict[str, np.ndarray]:
        return {
            name: np.empty((n, *shape), dtype) for name, (dtype, shape) in RECORD_COLUMNS.items()
        }

    def _make_room(self) -> None:
        capacity = len(self._columns["t"])
        held = self._stop - self._start
        size = capacity if self._start >= capacity // 2 else 2 * capacity  # compact or grow
        new = self._allocate(max(size, 2 * held, 1))
        for name, column in self._columns.items():
            new[name][:held] = column[self._start : self._stop]
        self._columns, self._start, self._stop = new, 0, held

    def add(self, s: Sample) -> None:
        if self._stop == len(self._columns["t"]):
            self._make_room()
        i, c = self._stop, self._columns
        for name in _SAMPLE_COLUMNS:
            c[name][i] = getattr(s, name)
        c["tau"][i] = s.tau if s.tau is not None else np.nan
        for name in _STEP_COLUMNS:
            c[name][i] = getattr(s.record, name)
        cost = s.record.cost
        c["cost"][i] = [cost.get(k, 0.0) for k in COST_TERMS]  # numbers: no dict to pickle
        self._stop = i + 1

    def __len__(self) -> int:
        return self._stop - self._start

    def trim(self, n: int) -> None:
        """Drop the first n samples (a bounded recorder for long live runs)."""
        if n > 0:
            self._start = min(self._start + int(n), self._stop)

    def window(self, start: int = 0, stop: int | None = None) -> RunRecorder:
        """A new recorder holding samples [start:stop], sharing this one's cells (which are
        never written again; the window copies them only if samples are added to it)."""
        lo, hi, _ = slice(start, stop).indices(len(self))
        hi = max(hi, lo)
        out = RunRecorder.__new__(RunRecorder)
        out._columns = {
            name: column[self._start + lo : self._start + hi]
            for name, column in self._columns.items()
        }
        out._start, out._stop = 0, hi - lo
        return out

    def arrays(self) -> dict[str, np.ndarray]:
        """The numeric channels as float arrays (read-only views)."""
        return {
            name: getattr(self, name).astype(float, copy=False)
            for name in ("t", "q", "qd", "u", "y", "target", "solve_time_s")
        }


class Simulation:
    """A closed loop of one controller and one plant, stepped at the MPC sample time."""

    def __init__(
        self,
        config: SimulationConfig | None = None,
        robot: Robot | None = None,
        start_q=None,
        target=None,
    ):
        self.robot = robot if robot is not None else Robot()
        self.config = config or SimulationConfig()
        self.start_q = np.array(
            np.radians(STANDARD_START_DEG) if start_q is None else start_q, float
        )
        if not self.robot.within_limits(self.start_q):
            raise ConfigError("start", "joints outside the joint ranges")
        self.target = np.array(STANDARD_TARGET if target is None else target, float)
        self.target[3:] = wrap_angle(self.target[3:])
        self._build()
        self.reset()

    def _build(self) -> None:
        cfg = self.config
        self.controller = make_controller(cfg.controller, self.robot, cfg.mpc)
        self.controller.fault_injector = self._inject_failure
        self.plant = make_plant(cfg.plant, self.robot, cfg.pid)
        self.plant.dt_s = cfg.plant_dt_s

    def _inject_failure(self, _controller_step: int) -> bool:
        n = self.config.faults.fail_every
        return bool(n) and self.steps % n == n - 1

    def reset(self, start_q=None) -> None:
        if start_q is not None:
            q = np.asarray(start_q, float)
            if not self.robot.within_limits(q):
                raise ConfigError("start", "joints outside the joint ranges")
            self.start_q = q.copy()
        self.t = 0.0
        self.steps = 0
        self.plant.reset(self.start_q)
        self.controller.reset(self.start_q)
        self.recorder = RunRecorder()
        self.target_changes: list[tuple[float, int]] = [(0.0, 0)]  # (t, sample index)

    def set_target(self, target) -> None:
        target = np.array(target, float)
        if target.shape != (6,) or not np.all(np.isfinite(target)):
            raise ConfigError("target", "expected 6 finite values")
        target[3:] = wrap_angle(target[3:])
        if not np.allclose(target, self.target, atol=1e-12, rtol=0):
            self.target = target
            self.target_changes.append((self.t, len(self.recorder)))

    def set_controller(self, name: str) -> None:
        """Switch controller without restarting: the new one starts from the current
        state and the last command (bumpless)."""
        self.configure(replace(self.config, controller=name))

    def configure(self, config: SimulationConfig) -> None:
        """Apply a new configuration live. The controller is rebuilt and continues from the
        current joints and last command; a plant change keeps the joint state."""
        old = self.config
        u_prev = self.controller.u_prev.copy()
        # build first: an invalid config raises here and nothing changes
        controller = make_controller(config.controller, self.robot, config.mpc)
        plant = self.plant
        if config.plant != old.plant or config.plant_dt_s != old.plant_dt_s:
            plant = make_plant(config.plant, self.robot, config.pid)
            plant.dt_s = config.plant_dt_s
            plant.reset(self.plant.q, self.plant.qd)
        elif config.pid != old.pid and hasattr(plant, "set_gains"):
            plant.set_gains(config.pid)
        u_prev = np.clip(u_prev, -controller.mv_max, controller.mv_max)
        if (
            config.controller == "lmpc"
            and config.mpc.linearization_q is None
            and (old.controller == "lmpc")
        ):
            lin = getattr(self.controller, "q_lin", self.plant.q)
            controller.reset(lin, u_prev)
        else:
            controller.reset(self.plant.q, u_prev)
        controller.fault_injector = self._inject_failure
        self.controller, self.plant, self.config = controller, plant, config

    def step(self) -> Sample:
        """Advance one control period and return what happened."""
        q, qd = self.plant.q.copy(), self.plant.qd.copy()
        y = self.robot.pose(q)
        measured = q
        n = self.config.faults.nan_state_every
        if n and self.steps % n == n - 1:
            measured = q.copy()
            measured[self.steps % 6] = float("nan")
        u, record = self.controller.step(measured, self.target)
        self.plant.advance(u, self.config.mpc.sample_time_s)
        tau = getattr(self.plant, "tau", None)
        sample = Sample(
            self.t, q, qd, y, u, self.target.copy(), record, None if tau is None else tau.copy()
        )
        self.recorder.add(sample)
        self.steps += 1
        self.t = self.steps * self.config.mpc.sample_time_s
        return sample

    def run(self, duration_s: float, progress=None) -> RunRecorder:
        if not (math.isfinite(duration_s) and duration_s > 0):
            raise ConfigError("duration", "must be a finite number > 0 s")
        n = round(duration_s / self.config.mpc.sample_time_s)
        wall0 = time.perf_counter()
        for i in range(n):
            self.step()
            if progress is not None and (i % 50 == 0 or i == n - 1):
                progress((i + 1) / n)
        self.wall_time_s = time.perf_counter() - wall0
        return self.recorder

    def move_start(self) -> int:
        """The recorded sample at which the current move began (the last set-point change)."""
        start = self.target_changes[-1][1] if self.target_changes else 0
        return min(start, max(len(self.recorder) - 1, 0))

    def trim_record(self, before_move_s: float, max_s: float) -> int:
        """Keep the recorder bounded: the current move plus ``before_move_s`` before it, at
        most ``max_s`` in all. Set-point changes are re-indexed (those trimmed away become
        one at the new first sample). Returns the samples dropped."""
        T = self.config.mpc.sample_time_s
        n = len(self.recorder)
        keep_from = max(self.move_start() - round(before_move_s / T), n - round(max_s / T))
        if keep_from <= 0:
            return 0
        self.recorder.trim(keep_from)
        changes = [(t, i - keep_from) for t, i in self.target_changes]
        before = [c for c in changes if c[1] <= 0]
        after = [c for c in changes if c[1] > 0]
        head = [(self.recorder.t[0], 0)] if before and len(self.recorder) else []
        self.target_changes = head + after
        return keep_from

    def record_view(self, start: int = 0) -> RecordView:
        """A detached copy of what a run record is made of, from recorded sample ``start``:
        cheap to take (shallow list copies), safe to read while this simulation goes on."""
        return RecordView(self, start)

    def diagnostics(self) -> dict:
        """The arm's state as a user should read it: the Jacobian's condition number at the
        current joints and whether that is near a singularity, and whether the current
        target can be reached (cached per target; IK from the current joints)."""
        out = self.robot.singularity(self.plant.q)
        key = tuple(self.target)
        if getattr(self, "_reach_key", None) != key:
            self._reach = self.robot.reach(self.target, self.plant.q)
            self._reach_key = key
        out["target"] = self._reach
        return out


class RecordView:
    """What :func:`core.report.make_run_record` reads of a :class:`Simulation`, frozen at
    one moment over a window of its recorder (see :meth:`Simulation.record_view`)."""

    def __init__(self, sim: Simulation, start: int = 0):
        start = max(0, min(start, len(sim.recorder)))
        self.recorder = sim.recorder.window(start)
        self.config = sim.config
        self.target = sim.target.copy()
        self.start_q = (sim.recorder.q[start] if start else sim.start_q).copy()
        self.target_changes = [(t, max(i - start, 0)) for t, i in sim.target_changes if i >= start]
        if not self.target_changes or self.target_changes[0][1] != 0:
            self.target_changes.insert(0, (self.recorder.t[0] if len(self.recorder) else 0.0, 0))
        self.t = sim.t
        self.wall_time_s = getattr(sim, "wall_time_s", None)
        # only what a run record reads of them: a view can be pickled (to a worker process)
        self.robot = SimpleNamespace(limits=sim.robot.limits)
        self.controller = SimpleNamespace(
            du_max=np.array(sim.controller.du_max), mv_max=np.array(sim.controller.mv_max)
        )
        self.plant = SimpleNamespace(limit_hits=int(getattr(sim.plant, "limit_hits", 0)))
