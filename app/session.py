"""The one live simulation of a server: its loop thread, the lock, snapshots for readers.

The loop thread owns the :class:`core.simulation.Simulation`. Request handlers change it
only through the methods here, which take the lock, build and validate the new value first
(core's constructors raise ``ValueError`` naming the field) and only then apply it, so a
rejected change touches nothing. Readers get copies (snapshots), never live objects.

Timing: in real time the loop starts control step k at ``t0 + k T`` on the wall clock
(T = the MPC sample time, 10 ms); a step whose start slips by more than one period is
counted as late (``loop.late_steps``). A slip of more than :data:`RESYNC_S` re-anchors the
schedule instead of running a burst of catch-up steps (``loop.resyncs``).

Memory stays bounded in long runs: the recorder keeps the current move plus
:data:`RECORD_BEFORE_MOVE_S` before it, at most :data:`RECORD_MAX_S` in all; the metrics use
their own buffer of the current move (at most :data:`MOVE_MAX_S`).
"""

from __future__ import annotations

import collections
import contextlib
import logging
import math
import os
import threading
import time
from dataclasses import dataclass
from types import SimpleNamespace

import numpy as np
from mpclab.core.controllers import MPCConfig, make_controller
from mpclab.core.metrics import run_metrics
from mpclab.core.plant import PIDGains
from mpclab.core.report import COST_TERMS, make_run_record
from mpclab.core.robot import Robot
from mpclab.core.simulation import (
    STANDARD_START_DEG,
    STANDARD_TARGET,
    RunRecorder,
    Simulation,
    SimulationConfig,
)

log = logging.getLogger("mpclab.session")

SPEEDS = ("realtime", "fast")
RESYNC_S = 0.5  # s of lag after which the real-time schedule is re-anchored
RECORD_BEFORE_MOVE_S = 30.0  # s of history kept before the current move
RECORD_MAX_S = 300.0  # s: the recorder never holds more than this
MOVE_MAX_S = 600.0  # s: metrics cover at most the last 10 min of one move
STREAM_KEEP = 4000  # samples kept for the live stream (40 s at 100 Hz)
FAST_BATCH = 20  # steps per lock hold when running as fast as possible
METRICS_PERIOD_S = 0.25  # s between metric computations (4 Hz)
LOOP_NICE = -10  # scheduling priority asked for the loop thread (Linux; needs privilege)

FALLBACK_CODES = {None: 0, "shifted": 1, "decelerate": 2}
FALLBACK_NAMES = {0: None, 1: "shifted", 2: "decelerate"}

_RECORDER_LISTS = (
    "t",
    "q",
    "qd",
    "u",
    "y",
    "target",
    "solve_time_s",
    "status",
    "ok",
    "fallback",
    "iterations",
    "cost",
    "slack",
    "mv_at_bound",
    "rate_at_bound",
)


class MoveBuffer:
    """Growing numpy arrays of the current move (the samples since the last set-point
    change), for cheap metrics. Amortised O(1) append."""

    def __init__(self, capacity: int = 1024, max_len: int = 60000):
        self.max_len = max_len
        self._alloc(capacity)

    def _alloc(self, capacity: int) -> None:
        self.n = 0
        self.t = np.zeros(capacity)
        self.y = np.zeros((capacity, 6))
        self.target = np.zeros((capacity, 6))
        self.solve_time_s = np.zeros(capacity)
        self.ok = np.zeros(capacity, bool)
        self.fallback = np.zeros(capacity, np.int8)
        self.slack = np.zeros(capacity)
        self.mv_at_bound = np.zeros(capacity, np.int16)
        self.rate_at_bound = np.zeros(capacity, np.int16)

    _FIELDS = (
        "t",
        "y",
        "target",
        "solve_time_s",
        "ok",
        "fallback",
        "slack",
        "mv_at_bound",
        "rate_at_bound",
    )

    def clear(self) -> None:
        self.n = 0

    def _grow(self) -> None:
        cap = len(self.t)
        if cap >= self.max_len:  # keep the most recent half: metrics of the move's tail
            half = cap // 2
            for name in self._FIELDS:
                arr = getattr(self, name)
                arr[: cap - half] = arr[half:]
            self.n = cap - half
            return
        for name in self._FIELDS:
            arr = getattr(self, name)
            new = np.zeros((min(cap * 2, self.max_len), *arr.shape[1:]), arr.dtype)
            new[:cap] = arr
            setattr(self, name, new)

    def add(self, sample) -> None:
        if self.n >= len(self.t):
            self._grow()
        i, r = self.n, sample.record
        self.t[i] = sample.t
        self.y[i] = sample.y
        self.target[i] = sample.target
        self.solve_time_s[i] = r.solve_time_s
        self.ok[i] = r.ok
        self.fallback[i] = FALLBACK_CODES.get(r.fallback, 1)
        self.slack[i] = r.slack
        self.mv_at_bound[i] = r.mv_at_bound
        self.rate_at_bound[i] = r.rate_at_bound
        self.n += 1

    def copy(self) -> dict[str, np.ndarray]:
        return {name: getattr(self, name)[: self.n].copy() for name in self._FIELDS}


@dataclass
class LoopStats:
    """Wall-clock timing of the live loop since the server started."""

    steps: int = 0  # control steps run live
    late_steps: int = 0  # steps whose start slipped by more than one sample period
    max_lag_s: float = 0.0  # largest slip of a step start behind its schedule
    resyncs: int = 0  # times the schedule was re-anchored after a slip > RESYNC_S
    last_step_wall_s: float = 0.0  # wall time of the latest step (controller + plant)

    def to_dict(self) -> dict:
        return {
            "steps": self.steps,
            "late_steps": self.late_steps,
            "max_lag_s": self.max_lag_s,
            "resyncs": self.resyncs,
            "last_step_wall_s": self.last_step_wall_s,
        }


def _finite_or_none(v):
    if v is None:
        return None
    v = float(v)
    return v if math.isfinite(v) else None


def clean_json(x):
    """JSON-safe copy: numpy to lists, non-finite floats to None."""
    if isinstance(x, dict):
        return {str(k): clean_json(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [clean_json(v) for v in x]
    if isinstance(x, np.ndarray):
        return clean_json(x.tolist())
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return _finite_or_none(x)
    return x


class LiveSession:
    """One live simulation, stepped in its own thread, shared by every browser."""

    def __init__(self, config: SimulationConfig | None = None, start_q=None, target=None):
        self.lock = threading.RLock()
        self.sim = Simulation(config, start_q=start_q, target=target)
        self.robot = self.sim.robot
        self.paused = False
        self.speed = "realtime"
        self.loop = LoopStats()
        self.epoch = 0  # bumped on reset: the stream's clients clear their plots
        self.config_version = 0  # bumped on every applied configuration change
        self._offset = 0  # samples trimmed off the recorder's front since the last reset
        self._seq = 0  # global sample counter for the stream
        self._stream: collections.deque = collections.deque(maxlen=STREAM_KEEP)
        self._move = MoveBuffer()
        self._move_changes = len(self.sim.target_changes)
        self._latest = None  # the latest Sample
        self._metrics = None
        self._metrics_time = 0.0
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._thread: threading.Thread | None = None
        self._resync = True
        self._build_robot = Robot(self.robot.model)  # a workspace of its own (not shared)
        self._build_lock = threading.Lock()

    # ------------------------------------------------------------------ thread
    def start(self) -> None:
        if self._thread is not None:
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="mpclab-loop", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 2.0) -> None:
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None

    def _run(self) -> None:
        # Ask the OS to run this thread ahead of other processes (a browser rendering in
        # software on the same machine); allowed for root, quietly refused otherwise.
        with contextlib.suppress(OSError, AttributeError):
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), LOOP_NICE)
        T = self.sim.config.mpc.sample_time_s
        t0 = time.perf_counter()
        k = 0
        while not self._stop.is_set():
            if self.paused:
                self._wake.wait(0.05)
                self._wake.clear()
                self._resync = True
                continue
            if self.speed == "fast":
                with self.lock:
                    for _ in range(FAST_BATCH):
                        self._step_locked()
                time.sleep(0.0005)  # let handlers take the lock
                self._resync = True
                continue
            now = time.perf_counter()
            if self._resync:
                t0, k, self._resync = now, 0, False
            scheduled = t0 + k * T
            lag = now - scheduled
            if lag > RESYNC_S:
                self.loop.resyncs += 1
                t0, k, lag = now, 0, 0.0
            if lag > T:
                self.loop.late_steps += 1
            self.loop.max_lag_s = max(self.loop.max_lag_s, lag)
            with self.lock:
                w0 = time.perf_counter()
                self._step_locked()
                self.loop.last_step_wall_s = time.perf_counter() - w0
            k += 1
            delay = t0 + k * T - time.perf_counter()
            if delay > 0:
                self._wake.wait(delay)
                self._wake.clear()

    def _step_locked(self) -> None:
        sim = self.sim
        if len(sim.target_changes) != self._move_changes:
            self._move.clear()
            self._move_changes = len(sim.target_changes)
        sample = sim.step()
        self.loop.steps += 1
        self._seq += 1
        self._latest = sample
        self._move.add(sample)
        r = sample.record
        self._stream.append(
            (
                self._seq,
                sample.t,
                sample.y,
                sample.target,
                sample.u,
                tuple(r.cost.get(k, 0.0) for k in COST_TERMS),
                r.solve_time_s,
            )
        )
        if sim.steps % 500 == 0:
            self._trim_recorder()

    def step_now(self, n: int = 1) -> None:
        """Advance n control periods at once (for tests and tools; the loop may run too)."""
        with self.lock:
            for _ in range(n):
                self._step_locked()

    def _trim_recorder(self) -> None:
        sim = self.sim
        rec = sim.recorder
        T = sim.config.mpc.sample_time_s
        n = len(rec)
        move_start = sim.target_changes[-1][1]
        keep_from = max(move_start - round(RECORD_BEFORE_MOVE_S / T), n - round(RECORD_MAX_S / T))
        if keep_from <= 0:
            return
        for name in _RECORDER_LISTS:
            del getattr(rec, name)[:keep_from]
        changes = [(t, i - keep_from) for t, i in sim.target_changes]
        before = [c for c in changes if c[1] <= 0]
        after = [c for c in changes if c[1] > 0]
        head = (rec.t[0], 0) if before else None
        sim.target_changes[:] = ([head] if head else []) + after
        self._move_changes = len(sim.target_changes)
        self._offset += keep_from

    # ------------------------------------------------------------------ changes
    def set_target(self, pose) -> None:
        """Set the target pose (6,) [m, rad] (validated by the caller's schema)."""
        with self.lock:
            n = len(self.sim.target_changes)
            self.sim.set_target(pose)
            if len(self.sim.target_changes) != n:  # index in the (trimmed) recorder
                t, i = self.sim.target_changes[-1]
                self.sim.target_changes[-1] = (t, i - self._offset)
        self._wake.set()

    def prebuild(self, config: SimulationConfig) -> None:
        """Build the controller of a configuration once, outside the lock, so that a first
        use of new horizons (core compiles its QP function to C and caches it) never stalls
        the live loop; the build under the lock then reuses the compiled function.
        Raises ValueError for an invalid configuration."""
        with self._build_lock:
            make_controller(config.controller, self._build_robot, config.mpc)

    def set_controller(self, name: str) -> None:
        cfg = self.sim.config
        self.configure(
            SimulationConfig(
                controller=name,
                plant=cfg.plant,
                mpc=cfg.mpc,
                pid=cfg.pid,
                plant_dt_s=cfg.plant_dt_s,
            )
        )

    def configure(self, config: SimulationConfig, prebuilt: bool = False) -> None:
        """Apply a validated configuration; ValueError leaves everything as it was."""
        if not prebuilt:
            self.prebuild(config)
        with self.lock:
            if config.mpc.sample_time_s != self.sim.config.mpc.sample_time_s:
                raise ValueError(
                    "sample_time_s: fixed at "
                    f"{self.sim.config.mpc.sample_time_s:g} s in the live lab"
                )
            self.sim.configure(config)
            self.config_version += 1

    def set_paused(self, paused: bool) -> None:
        with self.lock:
            self.paused = bool(paused)
        self._wake.set()

    def set_speed(self, speed: str) -> None:
        if speed not in SPEEDS:
            raise ValueError(f"speed: one of {', '.join(SPEEDS)}")
        with self.lock:
            self.speed = speed
            self._resync = True
        self._wake.set()

    def reset(self, start_q=None, target=None, config: SimulationConfig | None = None) -> None:
        """Back to t = 0 at start_q (default: the current start) with an optional new
        target and configuration (both validated before anything changes)."""
        if config is not None:
            self.prebuild(config)
        with self.lock:
            sim = self.sim
            if start_q is not None and not self.robot.within_limits(start_q):
                raise ValueError("start: joints outside the joint ranges")
            if target is not None:
                target = np.asarray(target, float)
                if target.shape != (6,) or not np.all(np.isfinite(target)):
                    raise ValueError("target: expected 6 finite values")
            if config is not None:
                self.configure(config, prebuilt=True)
            if target is not None:
                sim.set_target(target)
            sim.reset(start_q)
            self._offset = 0
            self._move.clear()
            self._move_changes = len(sim.target_changes)
            self._stream.clear()
            self._latest = None
            self._metrics = None
            self.epoch += 1
            self._resync = True
        self._wake.set()

    def load_preset(self, name: str) -> None:
        """``paper``: the paper's Tables 1-2 (MPCConfig(), PIDGains()), keeping controller,
        plant and move; ``standard``: the standard scenario (ready pose, standard target,
        paper defaults, AMPC on the dynamic plant), from t = 0."""
        cfg = self.sim.config
        if name == "paper":
            self.configure(
                SimulationConfig(
                    controller=cfg.controller,
                    plant=cfg.plant,
                    mpc=MPCConfig(),
                    pid=PIDGains(),
                    plant_dt_s=cfg.plant_dt_s,
                )
            )
        elif name == "standard":
            self.reset(
                start_q=np.radians(STANDARD_START_DEG),
                target=STANDARD_TARGET,
                config=SimulationConfig(),
            )
        else:
            raise ValueError("name: one of paper, standard")

    # ------------------------------------------------------------------ reading
    def stream_since(self, seq: int, limit: int = 1000) -> tuple[int, int, list]:
        """Stream samples with a sequence number > seq: (epoch, last seq, samples)."""
        with self.lock:
            items = [s for s in self._stream if s[0] > seq] if self._stream else []
            epoch = self.epoch
        if len(items) > limit:
            items = items[-limit:]
        return epoch, (items[-1][0] if items else seq), items

    @property
    def seq(self) -> int:
        return self._seq

    def snapshot(self) -> dict:
        """The current state, JSON-safe (SI units: m, rad, rad/s, s)."""
        with self.lock:
            sim = self.sim
            q = sim.plant.q.copy()
            qd = sim.plant.qd.copy()
            latest = self._latest
            out = {
                "t": sim.t,
                "epoch": self.epoch,
                "seq": self._seq,
                "controller": sim.config.controller,
                "plant": sim.config.plant,
                "paused": self.paused,
                "speed": self.speed,
                "q": q,
                "qd": qd,
                "target": sim.target.copy(),
                "move_start_s": float(sim.target_changes[-1][0]),
                "config_version": self.config_version,
                "loop": self.loop.to_dict(),
                "metrics": self._metrics,
                "diagnostics": getattr(self, "_diagnostics", None),
            }
            if latest is not None:
                r = latest.record
                out["u"] = latest.u.copy()
                out["last_step"] = {
                    "status": r.status,
                    "ok": r.ok,
                    "fallback": r.fallback,
                    "solve_time_s": r.solve_time_s,
                    "cost": dict(r.cost),
                    "slack": r.slack,
                }
            else:
                out["u"] = np.zeros(6)
                out["last_step"] = None
        out["y"] = self._pose(q)
        return clean_json(out)

    def _pose(self, q) -> np.ndarray:
        # Robot workspaces are not thread safe: use the session's own under the lock.
        with self.lock:
            return self.robot.pose(q)

    def scene_state(self) -> dict | None:
        """What the 3D scene draws: joints, target, predicted tool positions."""
        with self.lock:
            latest = self._latest
            return {
                "q": self.sim.plant.q.copy(),
                "target": self.sim.target.copy(),
                "predicted": (
                    latest.record.predicted_outputs.copy() if latest is not None else None
                ),
                "output_min": np.array(self.sim.config.mpc.output_min),
                "output_max": np.array(self.sim.config.mpc.output_max),
                "epoch": self.epoch,
                "t": self.sim.t,
            }

    def update_diagnostics(self) -> dict:
        """The arm's state as the user should read it (outside the loop's lock, on a robot
        workspace of its own): Jacobian condition number and "near singular" at the current
        joints; whether the target can be reached (IK, recomputed when the target changes)."""
        with self.lock:
            q = self.sim.plant.q.copy()
            target = self.sim.target.copy()
        if not hasattr(self, "_diag_robot"):
            self._diag_robot = Robot(self.sim.robot.model)
            self._reach_key = None
        robot = self._diag_robot
        d = robot.singularity(q)
        key = tuple(np.round(target, 9))
        if key != self._reach_key:
            self._reach = robot.reach(target, q)
            self._reach_key = key
        d["target"] = self._reach
        self._diagnostics = clean_json(d)
        return self._diagnostics

    def update_metrics(self, force: bool = False) -> dict | None:
        """Recompute the metrics of the current move at most every METRICS_PERIOD_S."""
        now = time.perf_counter()
        if not force and now - self._metrics_time < METRICS_PERIOD_S:
            return self._metrics
        self._metrics_time = now
        self.update_diagnostics()
        with self.lock:
            if self._move.n < 2:
                return self._metrics
            data = self._move.copy()
            T = self.sim.config.mpc.sample_time_s
        fallback = np.array(
            [FALLBACK_NAMES.get(int(c), "shifted") for c in data["fallback"]], dtype=object
        )
        m = run_metrics(
            data["t"],
            data["y"],
            data["target"],
            data["solve_time_s"],
            T,
            ok=data["ok"],
            fallback=fallback,
            slack=data["slack"],
            mv_at_bound=data["mv_at_bound"],
            rate_at_bound=data["rate_at_bound"],
            start=0,
        )
        m["samples"] = len(data["t"])
        self._metrics = clean_json(m)
        return self._metrics

    def move_start(self) -> tuple[np.ndarray, np.ndarray, SimulationConfig]:
        """(start joints of the current move [rad], target [m, rad], configuration)."""
        with self.lock:
            sim = self.sim
            idx = sim.target_changes[-1][1]
            rec = sim.recorder
            q0 = np.array(rec.q[idx]) if idx < len(rec) else sim.plant.q.copy()
            return q0, sim.target.copy(), sim.config

    def recorded_run(self) -> dict:
        """The run record (core.report.make_run_record) of what the recorder holds."""
        with self.lock:
            sim = self.sim
            rec = RunRecorder()
            for name in _RECORDER_LISTS:
                setattr(rec, name, list(getattr(sim.recorder, name)))
            view = SimpleNamespace(
                recorder=rec,
                config=sim.config,
                target_changes=list(sim.target_changes),
                robot=SimpleNamespace(limits=sim.robot.limits),
                controller=SimpleNamespace(
                    mv_max=sim.controller.mv_max.copy(), du_max=sim.controller.du_max.copy()
                ),
                plant=SimpleNamespace(limit_hits=getattr(sim.plant, "limit_hits", 0)),
                start_q=sim.start_q.copy(),
                target=sim.target.copy(),
                wall_time_s=None,
            )
        return make_run_record(view)
