"""ONE session engine for every page, and ONE scheduler that steps every live session.

A :class:`Session` is one lab: a single controller, or a race of the three controllers on
the same target (one :class:`Lane` per controller, in lockstep). It owns its simulations;
request handlers change it only through its methods, which take its lock, build and
validate the new value first (core raises ``ConfigError`` / ``ValueError`` naming the
field) and only then apply it, so a rejected change touches nothing. Readers get copies
(snapshots), never live objects.

The :class:`Scheduler` is one thread for the whole server. Each live session keeps its own
real-time schedule: control step k of a session starts at ``t0 + k T`` on the wall clock.
A step that starts more than one period T behind its schedule is *late*; a slip of more
than :data:`RESYNC_S` re-anchors that session's schedule instead of running a burst of
catch-up steps (a *resync*). Both are counted per session and for the server. Sessions
set to run "as fast as possible" get the time left over by the real-time ones.

Memory stays bounded in long runs: each lane's recorder keeps the current move plus
:data:`RECORD_BEFORE_MOVE_S` before it, at most :data:`RECORD_MAX_S` in all (core's
``Simulation.trim_record``); the metrics use their own buffer of the current move; the
live stream and the saved runs are bounded deques.
"""

from __future__ import annotations

import collections
import contextlib
import itertools
import logging
import math
import os
import secrets
import threading
import time
from dataclasses import dataclass, replace

import numpy as np
import orjson
from mpclab.core.controllers import CONTROLLER_NAMES, MPCConfig, make_controller
from mpclab.core.controllers.codegen import functions_ready
from mpclab.core.errors import ConfigError
from mpclab.core.metrics import STABILITY_WINDOW_S, run_metrics, stability
from mpclab.core.native import single_threaded_blas
from mpclab.core.plant import PIDGains
from mpclab.core.report import COST_TERMS, make_run_record, table3_rows
from mpclab.core.robot import Robot, default_model
from mpclab.core.simulation import (
    STANDARD_START_DEG,
    STANDARD_TARGET,
    RecordView,
    Simulation,
    SimulationConfig,
)

from .security import cpu_shares, host_cpu
from .workers import ControllerBuilds

log = logging.getLogger("mpclab.sessions")

SPEEDS = ("realtime", "fast")
MODES = ("race", *CONTROLLER_NAMES)  # a race of all three, or one controller
RESYNC_S = 0.5  # s of lag after which a session's real-time schedule is re-anchored
RECORD_BEFORE_MOVE_S = 30.0  # s of history kept before the current move
RECORD_MAX_S = 300.0  # s: a lane's recorder never holds more than this
TRIM_EVERY = 500  # steps between recorder trims
MOVE_MAX_LEN = 60_000  # samples of one move kept for its metrics (10 min)
STREAM_KEEP = 4000  # streamed samples kept per session (40 s at 100 Hz)
FAST_BATCH = 20  # steps of a "fast" session per turn of the scheduler
METRICS_PERIOD_S = 0.25  # s between metric computations of a watched session (4 Hz)
WATCHED_S = 2.0  # a session seen (stream, state, 3D view) this recently is watched
#: Watched sessions past which their metrics come at half the rate, then at a quarter (a
#: move's rise time, overshoot and errors at 2 Hz, then 1 Hz: a class of 40 watched NMPC
#: sessions took 0.88 / 0.85 server cores at 2 Hz against 0.83 / 0.81 at 1 Hz, alternating
#: runs of scripts/capacity.py, and 6.0 / 2.9 % of the steps late against 4.3 / 2.4 %)
BUSY_WATCHED = (16, 32)
#: s the metrics thread sleeps between two jobs (one session each), and the loop when it is
#: behind real time and someone waits for its gate (at most once in GATE_YIELD_EVERY_S)
GATE_YIELD_S = 0.001
GATE_YIELD_EVERY_S = 0.05
RUNS_KEEP = 6  # saved runs kept per session
MAX_STORED_SAMPLES = 1_500_000  # samples of kept runs on the whole server (~160 MB)
RT_EVERY = 25  # steps between two pace samples (0.25 s simulated)
RT_WINDOW = 16  # pace samples kept: the real-time factor is over the last ~4 s of wall time
LOOP_NICE = -10  # scheduling priority asked for the loop thread (Linux; needs privilege)
FALLBACK_CODES = {None: 0, "shifted": 1, "decelerate": 2}
FALLBACK_NAMES = np.array([None, "shifted", "decelerate"], dtype=object)  # by code


#: The live lab's horizons: a step stays under ~0.5 ms (measured here, AMPC: 0.23 ms at
#: p = 50, m = 10; 11.5 ms at m = 25), so one session cannot take the loop from the others.
LIVE_MAX_PREDICTION_HORIZON = 50
LIVE_MAX_CONTROL_HORIZON = 10


def ALLOW_SLOW_LIVE() -> bool:
    return os.environ.get("MPCLAB_ALLOW_SLOW_LIVE") == "1"


def _env_number(name: str, default: float) -> float:
    try:
        return float(os.environ.get(name, default))
    except ValueError:
        return default


#: Seats at most (MPCLAB_MAX_SESSIONS). How many of them a machine holds in real time is
#: the loop's budget's to say (LoopBudget): the sessions' measured step costs, not a count.
DEFAULT_MAX_SESSIONS = 60
#: The share of each sample period that the seated sessions' steps may take, each counted
#: at its configuration's step cost measured alone (LoopBudget; MPCLAB_LOOP_BUDGET, a
#: fraction; 0 for none). In the server a step takes longer than alone (the others' data
#: out of cache, the event loop's turns on the GIL, the metrics between turns), and the
#: event loop and the 3D scene need the rest of the core. Measured with scripts/capacity.py
#: (its clients on the same 2 cores): AMPC held at 30 % reserved (20 sessions, 0.96 % late)
#: and not at 37 % (25: 2.7 %); NMPC held at 37 % (25: 0.92 %), not at 44 % (5.0 %); races
#: cost more than their steps (their Table 3 between turns): 5 at 31 %, 1.5 % late.
LOOP_BUDGET_FRACTION = 0.28
#: Seats are also given by what the loop does, not only by what its sessions cost alone: a
#: new seat, or a costlier change, is refused while more than this share of the loop's steps
#: over the last LOAD_WINDOW_S started late (MPCLAB_ADMIT_LATE_FRACTION; "held" is at most
#: 1 %). The cost measured alone can be 2-3x off when this virtual machine's host is busy
#: (a step: 45-136 us within the hour here; 26-32 % of the CPU stolen in a soak's slow
#: spell), and the budget then seated 31 NMPC sessions at 5-10 % late.
ADMIT_LATE_FRACTION = 0.01
LOAD_WINDOW_S = 30.0
#: Steps in the window below which its late share says nothing yet (5 session-seconds)
LOAD_MIN_STEPS = 500
#: Nor before the window spans this much: the first seconds of a server (or of a class
#: joining at once) are late by a few steps while the sessions are made. A soak's start,
#: 14 students seated in a second, read 1.9 % late over a 1 s window and refused the 15th.
LOAD_MIN_WINDOW_S = 10.0
COST_WARMUP_STEPS = 10  # steps of a probe session before its steps are timed
COST_STEPS = 40  # steps timed; a configuration's cost is their lower quartile


_JSON_OPTIONS = orjson.OPT_SERIALIZE_NUMPY | orjson.OPT_NON_STR_KEYS


def _json_default(x):
    if isinstance(x, (collections.deque, set, frozenset)):
        return list(x)
    if isinstance(x, np.ndarray):  # a non-contiguous or non-native array
        return x.tolist()
    raise TypeError(f"{type(x).__name__} is not JSON")


def json_bytes(x) -> bytes:
    """JSON of x (orjson): numpy arrays and scalars as numbers, non-finite floats as null,
    keys as strings. The one encoder of what the server sends (state, stream, records)."""
    return orjson.dumps(x, default=_json_default, option=_JSON_OPTIONS)


def clean_json(x):
    """JSON-safe plain copy of x: numpy to lists, non-finite floats to None (by a round
    trip through :func:`json_bytes`: ~10x faster than walking it in Python)."""
    return orjson.loads(json_bytes(x))


@dataclass
class LoopStats:
    """Wall-clock timing of the real-time loop (a session's, or the whole server's)."""

    steps: int = 0  # control steps run (every lane of a race counts once)
    late_steps: int = 0  # steps whose start slipped by more than one sample period
    max_lag_s: float = 0.0  # largest slip of a step start behind its schedule
    resyncs: int = 0  # times a schedule was re-anchored after a slip > RESYNC_S
    last_step_wall_s: float = 0.0  # wall time of the latest step (controllers + plants)
    deadline_misses: int = 0  # steps whose wall time exceeded the sample period
    faults: int = 0  # sessions stopped because their step raised (Session.fault)

    def count(self, lag: float, period: float) -> None:
        self.steps += 1
        if lag > period:
            self.late_steps += 1
        if lag > self.max_lag_s:
            self.max_lag_s = lag

    def to_dict(self) -> dict:
        return {
            "steps": self.steps,
            "late_steps": self.late_steps,
            "late_fraction": self.late_steps / self.steps if self.steps else 0.0,
            "max_lag_s": self.max_lag_s,
            "resyncs": self.resyncs,
            "last_step_wall_s": self.last_step_wall_s,
            "deadline_misses": self.deadline_misses,
            "faults": self.faults,
        }


def _stream_columns() -> dict[str, slice | int]:
    """Where each field of a lane's stream row is (the one layout, read by name): y (6, m
    and rad), target (6), u (6, rad/s), the cost terms, then solve time [s], QP iterations,
    slack, MV at bound, rate at bound, fallback code (FALLBACK_CODES)."""
    n = len(COST_TERMS)
    columns: dict[str, slice | int] = {
        "y": slice(0, 6),
        "target": slice(6, 12),
        "u": slice(12, 18),
        "cost": slice(18, 18 + n),
    }
    scalars = ("solve_time_s", "iterations", "slack", "mv_at_bound", "rate_at_bound")
    for i, name in enumerate((*scalars, "fallback"), start=18 + n):
        columns[name] = i
    return columns


COL = _stream_columns()
STREAM_SCALARS = COL["solve_time_s"]  # where the row's scalars start
STREAM_WIDTH = COL["fallback"] + 1


def fill_row(row: np.ndarray, sample) -> None:
    """Write a sample's stream row (STREAM_WIDTH floats, laid out as COL) into ``row``."""
    r = sample.record
    row[COL["y"]], row[COL["target"]], row[COL["u"]] = sample.y, sample.target, sample.u
    row[COL["cost"]] = [r.cost.get(k, 0.0) for k in COST_TERMS]
    row[STREAM_SCALARS:] = (  # in COL's order
        r.solve_time_s,
        r.iterations,
        r.slack,
        r.mv_at_bound,
        r.rate_at_bound,
        FALLBACK_CODES.get(r.fallback, 1),
    )


class MoveBuffer:
    """The current move of a lane (its samples since the last set-point change) for cheap
    metrics: each sample's stream row, its time and its ok flag, in growing numpy arrays.
    The row is written once a step and the stream copies it (one write of the sample's
    fields, not one for the stream and one for the metrics). Amortised O(1) append;
    bounded by ``max_len`` (when full it keeps the latest half)."""

    _ARRAYS = ("t", "ok", "rows")

    def __init__(self, capacity: int = 1024, max_len: int = MOVE_MAX_LEN):
        self.max_len = max_len
        self.n = 0
        self.t = np.zeros(capacity)
        self.ok = np.zeros(capacity, bool)
        self.rows = np.zeros((capacity, STREAM_WIDTH))

    def clear(self) -> None:
        self.n = 0

    def _grow(self) -> None:
        cap = len(self.t)
        if cap >= self.max_len:  # keep the most recent half: metrics of the move's tail
            half = cap // 2
            for name in self._ARRAYS:
                arr = getattr(self, name)
                arr[: cap - half] = arr[half:]
            self.n = cap - half
            return
        for name in self._ARRAYS:
            arr = getattr(self, name)
            new = np.zeros((min(cap * 2, self.max_len), *arr.shape[1:]), arr.dtype)
            new[:cap] = arr
            setattr(self, name, new)

    def add(self, sample) -> np.ndarray:
        """Append a sample; return its stream row (a view: copy it to keep it)."""
        if self.n >= len(self.t):
            self._grow()
        i = self.n
        self.t[i] = sample.t
        self.ok[i] = sample.record.ok
        row = self.rows[i]
        fill_row(row, sample)
        self.n += 1
        return row

    def copy(self) -> dict[str, np.ndarray]:
        """The move's columns, as :func:`move_metrics` reads them."""
        n = self.n
        rows = self.rows[:n]
        return {
            "t": self.t[:n].copy(),
            "y": rows[:, COL["y"]].copy(),
            "target": rows[:, COL["target"]].copy(),
            "solve_time_s": rows[:, COL["solve_time_s"]].copy(),
            "ok": self.ok[:n].copy(),
            "fallback": rows[:, COL["fallback"]].astype(np.intp),
            "slack": rows[:, COL["slack"]].copy(),
            "mv_at_bound": rows[:, COL["mv_at_bound"]].astype(np.int16),
            "rate_at_bound": rows[:, COL["rate_at_bound"]].astype(np.int16),
        }


def _lanes(names: tuple[str, ...], rows: np.ndarray) -> dict[str, tuple]:
    """A stream row as the stream's message reads it: per lane (y, target, u, cost terms,
    solve_time_s, iterations, slack, mv_at_bound, rate_at_bound, fallback code)."""
    c = COL
    return {
        name: (
            row[c["y"]],
            row[c["target"]],
            row[c["u"]],
            tuple(row[c["cost"]].tolist()),
            float(row[c["solve_time_s"]]),
            int(row[c["iterations"]]),
            float(row[c["slack"]]),
            int(row[c["mv_at_bound"]]),
            int(row[c["rate_at_bound"]]),
            int(row[c["fallback"]]),
        )
        for name, row in zip(names, rows, strict=True)
    }


def _recent(sim: Simulation) -> dict | None:
    """core's stability() arguments over the last STABILITY_WINDOW_S (and a margin) of a
    lane's record; the joint torques only from the dynamic plant (the ideal plant has none).
    None before 20 samples."""
    rec = sim.recorder
    n = round(1.5 * STABILITY_WINDOW_S / sim.config.mpc.sample_time_s)
    if len(rec) < 20:
        return None
    w = rec.window(max(0, len(rec) - n))
    return {
        "t": w.t,
        "q": w.q,
        "qd": w.qd,
        "u": w.u,
        "target": w.target,
        "y": w.y,
        "tau": w.tau if sim.config.plant == "dynamic" else None,
        "limits": sim.robot.limits,
    }


def move_metrics(data: dict[str, np.ndarray], sample_time_s: float) -> dict:
    """core's run metrics of a MoveBuffer copy (the current move of one lane)."""
    return run_metrics(
        data["t"],
        data["y"],
        data["target"],
        data["solve_time_s"],
        sample_time_s,
        ok=data["ok"],
        fallback=FALLBACK_NAMES[data["fallback"]],
        slack=data["slack"],
        mv_at_bound=data["mv_at_bound"],
        rate_at_bound=data["rate_at_bound"],
        start=0,
    )


class Lane:
    """One closed loop of a session (its controller, plant and recorder), with the buffer
    of its current move and its latest sample."""

    def __init__(self, name: str, sim: Simulation):
        self.name = name
        self.sim = sim
        self.move = MoveBuffer()
        self.move_changes = len(sim.target_changes)
        self.latest = None  # the latest Sample
        self.metrics: dict | None = None
        #: the current move's number: one more at every new move and at every clear (a
        #: count of set-point changes is not one: a trim folds old ones into one)
        self.move_id = 0
        self.metrics_move = -1  # the move_id the metrics are of
        self.stability: dict | None = None  # core's verdict over the last seconds, in words

    def step(self):
        sim = self.sim
        if len(sim.target_changes) != self.move_changes:
            self.move.clear()
            self.move_changes = len(sim.target_changes)
            self.move_id += 1
        sample = sim.step()
        self.latest = sample
        row = self.move.add(sample)
        if sim.steps % TRIM_EVERY == 0:
            sim.trim_record(RECORD_BEFORE_MOVE_S, RECORD_MAX_S)
            self.move_changes = len(sim.target_changes)
        return sample, row

    def clear(self) -> None:
        self.move.clear()
        self.move_changes = len(self.sim.target_changes)
        self.move_id += 1
        self.latest = None
        self.metrics = None
        self.stability = None


class Session:
    """One lab: its arm(s), its controller(s), its schedule, its stream and its runs.

    ``mode`` is a controller name (one lane) or ``"race"`` (one lane per controller, on
    the same target and configuration). ``follow_token`` opens it read-only.
    """

    def __init__(
        self,
        session_id: str,
        follow_token: str,
        *,
        mode: str = "ampc",
        config: SimulationConfig | None = None,
        start_q=None,
        target=None,
        label: str = "",
        owner: str = "",
        shared: bool = False,
        model=None,
    ):
        if mode not in MODES:
            raise ConfigError("mode", f"one of {', '.join(MODES)}")
        self.id = session_id
        self.follow_token = follow_token
        self.label = label
        self.owner = owner  # the address that created it (per-client seat caps)
        self.shared = shared  # the default session that unscoped routes act on
        self.model = model if model is not None else default_model()
        self.lock = threading.RLock()
        self.created_wall = time.time()
        self.last_seen = time.monotonic()
        self.streams = 0  # live streams open on this session (its tab's, followers')
        self.left_at: float | None = None  # when its last stream closed (None: one is open)
        self.mode = mode
        base = config if config is not None else SimulationConfig()
        if mode != "race":
            base = replace(base, controller=mode)
        self.lanes: dict[str, Lane] = self._new_lanes(
            mode,
            base,
            np.radians(STANDARD_START_DEG) if start_q is None else start_q,
            STANDARD_TARGET if target is None else target,
        )
        self.paused = False
        self.idle_paused = False
        #: why the loop stopped this session (its step raised), in words; None: it runs.
        #: A broken session is paused so that the others keep their schedule; Reset clears it
        self.fault: str | None = None
        self.speed = "realtime"
        self.loop = LoopStats()
        #: (wall s, simulated s, deadline misses) every RT_EVERY steps: the pace of the loop
        self._pace: collections.deque = collections.deque(maxlen=RT_WINDOW)
        self.epoch = 0  # bumped on reset and mode change: viewers clear their plots
        self.config_version = 0  # bumped on every applied configuration change
        self.seq = 0  # sample counter of the stream
        self._stream: collections.deque = collections.deque(maxlen=STREAM_KEEP)
        self._stream_names: tuple[str, ...] = ()
        self._metrics_time = 0.0
        #: the scheduler's gate (SessionManager gives it): metrics are computed between turns
        self.gate = Gate()
        self._diagnostics: dict | None = None
        self._diag_robot = Robot(self.model)
        self._reach_key = None
        self._reach: dict | None = None
        self._build_robot = Robot(self.model)  # a workspace of its own for prebuilds
        self._build_lock = threading.Lock()
        self.builder = None  # ControllerBuilds of the manager: new compiles in a worker
        self.budget: LoopBudget | None = None  # the manager's: what the loop can take
        self.cost_s = 0.0  # its configuration's step cost, reserved in the loop's budget
        self.build_state: dict | None = None  # {status, what, since_s} while one runs
        self.runs: collections.deque = collections.deque(maxlen=RUNS_KEEP)
        self._run_ids = itertools.count(1)
        self.lesson: dict | None = None  # {id, schedule, end_s, done}
        # the scheduler's bookkeeping for this session (touched by its thread only)
        self.resync = True
        self.t0 = 0.0
        self.k = 0

    # ------------------------------------------------------------------ lanes
    def _new_lanes(self, mode: str, config: SimulationConfig, start_q, target) -> dict:
        names = CONTROLLER_NAMES if mode == "race" else (mode,)
        return {
            name: Lane(
                name,
                Simulation(
                    replace(config, controller=name),
                    robot=Robot(self.model),
                    start_q=start_q,
                    target=target,
                ),
            )
            for name in names
        }

    @property
    def primary(self) -> Lane:
        """The lane whose state the single-controller fields show (the first one)."""
        return next(iter(self.lanes.values()))

    @property
    def config(self) -> SimulationConfig:
        return self.primary.sim.config

    @property
    def sample_time_s(self) -> float:
        return self.primary.sim.config.mpc.sample_time_s

    @property
    def live(self) -> bool:
        """Stepped by the scheduler now (not paused by the user or for being idle)."""
        return not (self.paused or self.idle_paused)

    # ------------------------------------------------------------------ stepping
    def step(self) -> None:
        """One control period of every lane (the scheduler calls it; so may tests)."""
        with self.lock:
            w0 = time.perf_counter()
            stepped = [lane.step() for lane in self.lanes.values()]
            wall = time.perf_counter() - w0
            self.loop.last_step_wall_s = wall
            if wall > self.sample_time_s:
                self.loop.deadline_misses += 1
            self.seq += 1
            if self.seq % RT_EVERY == 0:
                self._pace.append(
                    (time.perf_counter(), self.primary.sim.t, self.loop.deadline_misses)
                )
            first = stepped[0][0]
            # one float row a lane (STREAM_WIDTH; the move buffer's, copied), no dict or
            # nested tuple: a dict per sample stayed tracked by the collector, and 40
            # sessions' streams made each full collection ~50-80 ms of held GIL
            names = tuple(self.lanes)
            if names != self._stream_names:
                self._stream_names = names
            rows = np.array([row for _, row in stepped])
            self._stream.append((self.seq, first.t, self._stream_names, rows))
            if self.lesson is not None:
                self._advance_lesson_locked(first.t)

    def step_now(self, n: int = 1) -> None:
        """Advance n control periods at once (tests and tools)."""
        for _ in range(n):
            self.step()

    def stream_opened(self) -> None:
        self.streams += 1
        self.left_at = None

    def stream_closed(self) -> None:
        self.streams = max(0, self.streams - 1)
        if self.streams == 0:
            self.left_at = time.monotonic()

    def touch(self) -> None:
        """A viewer was seen: an idle-paused session goes on."""
        with self.lock:  # with the reaper's decision (idle_pause): one or the other first
            self.last_seen = time.monotonic()
            if self.idle_paused:
                self.idle_paused = False
                self.resync = True
                self._restart_pace()

    def idle_pause(self, idle_s: float) -> bool:
        """Pause it for being idle if nothing has seen it for ``idle_s`` (decided under the
        lock, with the latest sight: a touch just before wins). True if it was paused."""
        with self.lock:
            if self.idle_paused or time.monotonic() - self.last_seen <= idle_s:
                return False
            self.idle_paused = True
            return True

    # ------------------------------------------------------------------ changes
    def set_target(self, pose, *, from_lesson: bool = False) -> None:
        """Set the target pose (6,) [m, rad] of every lane (validated by the caller)."""
        pose = np.asarray(pose, float)
        if pose.shape != (6,) or not np.all(np.isfinite(pose)):
            raise ConfigError("target", "expected 6 finite values")
        with self.lock:
            if not from_lesson:
                self.lesson = None
            for lane in self.lanes.values():
                lane.sim.set_target(pose)

    def prebuild(self, config: SimulationConfig) -> None:
        """Build the controllers of a configuration outside the session's lock. What needs a
        compile (new horizons on the compiled path) is built in a worker process first
        (``self.builder``: a deadline, a memory limit; a newer change cancels it), so the
        symbolic build never holds this process: the build here then loads the compiled
        library. Meanwhile the arm keeps its controller and the state says ``build``.
        Raises core's ConfigError for an invalid configuration."""
        names = CONTROLLER_NAMES if self.mode == "race" else (config.controller,)
        need = [n for n in names if not functions_ready(self.model, n, config.mpc)]
        if need and self.builder is not None:
            what = ", ".join(n.upper() for n in need)
            mpc = config.mpc
            mine = {
                "status": "building",
                "what": f"{what} with p = {mpc.prediction_horizon}, m = {mpc.control_horizon}",
                "since_s": time.time(),
            }
            self.build_state = mine
            try:
                self.builder.build(self.id, need, mpc)
            finally:
                # a newer change's build (which cancelled this one) keeps its own state
                if self.build_state is mine:
                    self.build_state = None
        with self._build_lock:
            for name in names:
                make_controller(name, self._build_robot, config.mpc)

    def live_check(self, config: SimulationConfig) -> None:
        """Refuse what would stall every session of the server: the one loop thread steps
        them all, and a controller step holds it (an IPOPT step held it 16 ms, median, and 34
        ms at p99 on the standard move here: more than the 10 ms sample period).
        ``MPCLAB_ALLOW_SLOW_LIVE=1`` (a lab of one) lets it run behind real time instead,
        which the session's ``realtime`` then says."""
        mpc = config.mpc
        if mpc.control_horizon > LIVE_MAX_CONTROL_HORIZON:
            raise ConfigError(
                "control_horizon",
                f"at most {LIVE_MAX_CONTROL_HORIZON} in the live lab: the QP grows with 6 m "
                f"variables and a step at m = {mpc.control_horizon} would take more of the one "
                "loop than a class can spare (measured here at p = 50: 0.3 ms median and 1.9 "
                "ms at p99 at m = 10; 0.6 and 9.6 ms at m = 25). "
                "Larger horizons run offline: Compare, `mpclab run`, `mpclab tune`",
            )
        if mpc.prediction_horizon > LIVE_MAX_PREDICTION_HORIZON:
            raise ConfigError(
                "prediction_horizon",
                f"at most {LIVE_MAX_PREDICTION_HORIZON} in the live lab; larger horizons run "
                "offline: Compare, `mpclab run`, `mpclab tune`",
            )
        nmpc = config.controller == "nmpc" or self.mode == "race"
        if nmpc and config.mpc.nmpc_method == "ipopt" and not ALLOW_SLOW_LIVE():
            raise ConfigError(
                "nmpc_method",
                "ipopt takes 16 ms a step here (median; 34 ms at p99), more than the 10 ms "
                "sample period: in the live lab it would stall every arm on this server. Use "
                "rti or sqp live, "
                "and ipopt in Compare or `mpclab run --nmpc-method ipopt`",
            )

    def configure(self, config: SimulationConfig, prebuilt: bool = False) -> None:
        """Apply a validated configuration to every lane (each keeps its own controller in a
        race); a ValueError leaves everything as it was."""
        self.live_check(config)
        if config.mpc.sample_time_s != self.sample_time_s:
            raise ConfigError("sample_time_s", f"fixed at {self.sample_time_s:g} s in the live lab")
        if self.mode != "race":
            self.mode_check(config.controller)
        if not prebuilt:
            self.prebuild(config)
        held = self.cost_s
        self._admit(self.mode if self.mode == "race" else config.controller, config)
        admitted = self.cost_s
        with self.lock:
            if self.mode != "race":  # the single lane may switch controller
                (lane,) = self.lanes.values()
                lanes = {config.controller: lane}
                configs = {config.controller: config}
            else:
                lanes = dict(self.lanes)
                configs = {name: replace(config, controller=name) for name in lanes}
            applied: list[tuple[Lane, SimulationConfig]] = []
            try:
                for name, lane in lanes.items():
                    old = lane.sim.config
                    lane.sim.configure(configs[name])  # raises before it changes its lane
                    applied.append((lane, old))
            except Exception:  # every lane as it was, and the loop's time it held
                for lane, old in reversed(applied):
                    lane.sim.configure(old)
                self._unreserve(held, admitted)
                raise
            for name, lane in lanes.items():  # a single lane takes its controller's name
                lane.name = name
            if self.mode != "race":
                self.mode = config.controller
            self.lanes = lanes
            self.config_version += 1

    def _unreserve(self, held: float, admitted: float) -> None:
        """A change that failed gives back the loop's time it was admitted for, unless
        another change of this session has been admitted since (its reservation stays)."""
        lock = self.budget.admitting if self.budget is not None else contextlib.nullcontext()
        with lock:
            if self.cost_s == admitted:
                self.cost_s = held

    def _admit(self, mode: str, config: SimulationConfig, field: str | None = None) -> None:
        """Reserve the loop's time for ``config`` in ``mode`` (LoopBudget.admit), or raise
        ConfigError naming what changed (controller, horizons, method) when it does not fit."""
        if self.budget is None:
            return
        if field is None:  # the first of what changed, in this order
            old, new = self.config, config
            changed = [n for n in ("controller", "plant") if getattr(old, n) != getattr(new, n)]
            changed += [
                n
                for n in ("prediction_horizon", "control_horizon", "nmpc_method", "qp_solver")
                if getattr(old.mpc, n) != getattr(new.mpc, n)
            ]
            field = (changed or ["controller"])[0]
        self.budget.admit(self, self.budget.cost_of(mode, config), field)

    @staticmethod
    def mode_check(name: str) -> None:
        if name not in CONTROLLER_NAMES:
            raise ConfigError(
                "controller", f"unknown {name!r}; one of {', '.join(CONTROLLER_NAMES)}"
            )

    def set_controller(self, name: str) -> None:
        """Switch the controller (bumpless); in a race, leave the race for that one."""
        self.mode_check(name)
        if self.mode == "race":
            self.set_mode(name)
        else:
            self.configure(replace(self.config, controller=name))

    def set_mode(self, mode: str) -> None:
        """A race of all three, or one controller: from the current joints and target."""
        if mode not in MODES:
            raise ConfigError("mode", f"one of {', '.join(MODES)}")
        if mode == self.mode:
            return
        with self.lock:
            first = self.primary.sim
            cfg = first.config if mode == "race" else replace(first.config, controller=mode)
            q, target = first.plant.q.copy(), first.target.copy()
        if mode == "race" or mode == "nmpc":
            self.live_check(replace(cfg, controller="nmpc"))
        held = self.cost_s
        self._admit(mode, cfg, field="mode")
        admitted = self.cost_s
        try:
            lanes = self._new_lanes(mode, cfg, q, target)  # built unlocked: the loop goes on
        except Exception:
            self._unreserve(held, admitted)  # nothing changed: nor does the time it holds
            raise
        with self.lock:
            self.lanes, self.mode = lanes, mode
            self._after_reset_locked()

    def set_paused(self, paused: bool) -> None:
        with self.lock:
            if not paused and self.fault is not None:  # stepped again, it would raise again
                raise ConfigError("session", f"it cannot resume: {self.fault}")
            self.paused = bool(paused)
            self.resync = True
            self._restart_pace()

    def set_speed(self, speed: str) -> None:
        if speed not in SPEEDS:
            raise ConfigError("speed", f"one of {', '.join(SPEEDS)}")
        with self.lock:
            self.speed = speed
            self.resync = True
            self._restart_pace()

    def set_label(self, label: str) -> None:
        with self.lock:
            self.label = label

    def reset(self, start_q=None, target=None, config: SimulationConfig | None = None) -> None:
        """Back to t = 0 at start_q (default: the current start) with an optional new target
        and configuration (all validated before anything changes). Counters restart."""
        if config is not None:
            self.prebuild(config)
        robot = self.primary.sim.robot
        if start_q is not None and not robot.within_limits(start_q):
            raise ConfigError("start", "joints outside the joint ranges")
        if target is not None:
            target = np.asarray(target, float)
            if target.shape != (6,) or not np.all(np.isfinite(target)):
                raise ConfigError("target", "expected 6 finite values")
        if config is not None and self.budget is not None:
            # the step cost of a configuration not seen yet is measured here, unlocked (50
            # probe steps): under the lock it held a stream that holds the scheduler's gate
            self.budget.cost_of(self.mode if self.mode == "race" else config.controller, config)
        with self.lock:
            if config is not None:
                self.configure(config, prebuilt=True)
            for lane in self.lanes.values():
                if target is not None:
                    lane.sim.set_target(target)
                lane.sim.reset(start_q)
            self._after_reset_locked()

    def _after_reset_locked(self) -> None:
        if self.fault is not None:  # a fresh start: the loop may step it again
            self.fault, self.paused = None, False
        for lane in self.lanes.values():
            lane.clear()
        self._stream.clear()
        self.loop = LoopStats()
        self._restart_pace()
        self.epoch += 1
        self.resync = True

    def load_preset(self, name: str) -> None:
        """``paper``: the paper's Tables 1-2 (MPCConfig(), PIDGains()), keeping controller,
        plant and move; ``standard``: the standard scenario (ready pose, standard target,
        paper defaults, the session's controller on the dynamic plant), from t = 0."""
        cfg = self.config
        if name == "paper":
            self.configure(replace(cfg, mpc=MPCConfig(), pid=PIDGains()))
        elif name == "standard":
            self.reset(
                start_q=np.radians(STANDARD_START_DEG),
                target=STANDARD_TARGET,
                config=SimulationConfig(controller=cfg.controller),
            )
        else:
            raise ConfigError("name", "one of paper, standard")

    # ------------------------------------------------------------------ lessons
    def start_lesson(self, lesson) -> None:
        """The lesson's preset, start and first target, from t = 0; its later targets are
        set on schedule by the loop; when its duration is over it saves a run."""
        cfg = lesson.simulation_config()
        targets = lesson.targets_si()
        self.reset(config=cfg, start_q=lesson.start_q(), target=targets[0][1])
        with self.lock:
            self.lesson = {
                "id": lesson.id,
                "title": lesson.title,
                "schedule": list(targets[1:]),
                "end_s": lesson.duration_s,
                "done": False,
            }

    def _advance_lesson_locked(self, t: float) -> None:
        lesson = self.lesson
        while lesson["schedule"] and lesson["schedule"][0][0] <= t + 1e-9:
            _, pose = lesson["schedule"].pop(0)
            for lane in self.lanes.values():
                lane.sim.set_target(pose)
        if not lesson["done"] and t >= lesson["end_s"]:
            lesson["done"] = True
            self._save_run_locked(f"lesson {lesson['id']} (live)", whole=True)

    def _restart_pace(self) -> None:
        """The pace is measured from now (after a reset, a pause, a change of speed)."""
        self._pace.clear()
        self._pace.append((time.perf_counter(), self.primary.sim.t, self.loop.deadline_misses))

    def realtime(self) -> dict:
        """How the session keeps pace: ``factor`` (simulated s per wall s over the last
        seconds), ``behind`` (a real-time session that runs slower than 0.95x), ``cause``
        in words."""
        pace = list(self._pace)
        if self.paused or self.idle_paused:
            return {"factor": None, "behind": False, "cause": None, "status": "paused"}
        now = time.perf_counter()
        if not pace or now - pace[0][0] < 1.0:
            return {"factor": None, "behind": False, "cause": None, "status": self.speed}
        w0, t0, d0 = pace[0]
        t1, d1 = self.primary.sim.t, self.loop.deadline_misses  # up to now: a stall shows
        factor = (t1 - t0) / (now - w0)
        behind = self.speed == "realtime" and factor is not None and factor < 0.95
        cause = None
        if behind:
            steps = (t1 - t0) / self.sample_time_s
            misses = d1 - d0
            if steps > 0 and misses > 0.1 * steps:
                ms = self.loop.last_step_wall_s * 1e3
                cause = (
                    f"deadline misses: the controller takes {ms:.0f} ms a step, more than the "
                    f"{self.sample_time_s * 1e3:.0f} ms sample period"
                )
            else:
                cause = "the server is overloaded: too many sessions for this machine"
        return {
            "factor": factor,
            "behind": behind,
            "cause": cause,
            "status": "behind real time" if behind else self.speed,
        }

    def lesson_state(self) -> dict | None:
        lesson = self.lesson
        if lesson is None:
            return None
        t = self.primary.sim.t
        return {
            "id": lesson["id"],
            "title": lesson["title"],
            "end_s": lesson["end_s"],
            "progress": min(1.0, t / lesson["end_s"]) if lesson["end_s"] > 0 else 1.0,
            "done": lesson["done"],
            "status": "finished" if lesson["done"] else "running",
        }

    # ------------------------------------------------------------------ runs (replay)
    def _save_run_locked(self, label: str, whole: bool = False) -> dict | None:
        lanes = {}
        for name, lane in self.lanes.items():
            window = lane.sim.recorder.window(0 if whole else lane.sim.move_start())
            if len(window) < 20:
                return None
            arrays = window.arrays()
            lanes[name] = {
                "t": arrays["t"],
                "q": arrays["q"],
                "y": arrays["y"],
                "target": arrays["target"][-1],
            }
        return self.add_run(label, lanes)

    def save_run(self, label: str | None = None) -> dict | None:
        """Keep the current move of every lane as a run to replay (None: too short)."""
        with self.lock:
            t = self.primary.sim.target
            return self._save_run_locked(label or f"move to ({t[0]:.2f}, {t[1]:.2f}, {t[2]:.2f})")

    def add_run(self, label: str, lanes: dict, extra: dict | None = None) -> dict:
        """Store a run: per lane ``t`` (N,), ``q`` (N, 6), ``y`` (N, 6) as numpy arrays of
        their own (copied: a view of the recorder's columns kept the whole column buffer, up
        to 65 536 rows, alive as long as the run)."""
        run = {
            "id": next(self._run_ids),
            "label": label,
            "lanes": {
                name: {k: np.array(v, dtype=float) for k, v in lane.items()}
                for name, lane in lanes.items()
            },
            "time": time.time(),
            **(extra or {}),
        }
        with self.lock:
            self.runs.append(run)
        return run

    def run(self, run_id: int) -> dict | None:
        with self.lock:
            return next((r for r in self.runs if r["id"] == run_id), None)

    # ------------------------------------------------------------------ reading
    def stream_since(self, seq: int, limit: int = 1000, every: int = 1) -> tuple[int, int, list]:
        """Stream samples with a sequence number > seq, of those only each ``every``-th
        (sequence numbers divisible by it): (epoch, last seq, samples); at most ``limit``
        samples read, the latest."""
        with self.lock:
            epoch = self.epoch
            if not self._stream or self._stream[-1][0] <= seq:
                return epoch, seq if self._stream else 0, []
            first = self._stream[0][0]
            start = max(0, seq - first + 1, len(self._stream) - limit)
            # from the right end: a deque sliced from the left walks every sample before
            # ``start`` (4000 kept; 8 % of the server's GIL at 40 sessions, by py-spy)
            items = list(itertools.islice(reversed(self._stream), len(self._stream) - start))
            items.reverse()
        last = items[-1][0]
        return (
            epoch,
            last,
            [(q, t, _lanes(names, rows)) for q, t, names, rows in items if q % every == 0],
        )

    def record(self, lane: str | None = None, extra: dict | None = None) -> dict:
        """The run record of a lane (default: the primary one), as core writes it."""
        with self.lock:
            chosen = self.lanes.get(lane) if lane else self.primary
            if chosen is None:
                raise ConfigError("lane", f"one of {', '.join(self.lanes)}")
            view = chosen.sim.record_view()  # a detached copy: the record is built unlocked
        return make_run_record(view, extra=extra)

    def record_views(self) -> dict[str, RecordView]:
        """Every lane's record as a detached, picklable view (what a report is made of, in
        a worker process: a class's reports built here held the GIL for seconds)."""
        with self.lock:
            return {name: lane.sim.record_view() for name, lane in self.lanes.items()}

    def current_move(self) -> tuple[np.ndarray, np.ndarray, SimulationConfig]:
        """(joints at the current move's start (6,) rad, target (6,) m and rad, config):
        what a comparison of the three controllers on this move starts from."""
        with self.lock:
            sim = self.primary.sim
            rec = sim.recorder
            i = sim.move_start()
            q = rec.q[i].copy() if len(rec) else sim.plant.q.copy()
            return q, sim.target.copy(), sim.config

    def records(self) -> dict[str, dict]:
        return {name: self.record(name) for name in self.lanes}

    def snapshot(self) -> dict:
        """The current state, JSON-safe (SI units: m, rad, rad/s, s); the single-controller
        fields are the primary lane's, ``lanes`` has every lane's pose and last step."""
        with self.lock:
            lanes = {}
            for name, lane in self.lanes.items():
                sim = lane.sim
                latest = lane.latest
                q = sim.plant.q.copy()
                entry = {
                    "controller": name,
                    "q": q,
                    "qd": sim.plant.qd.copy(),
                    "y": latest.y.copy() if latest is not None else None,
                    "u": latest.u.copy() if latest is not None else np.zeros(6),
                    "metrics": lane.metrics,
                    "stability": lane.stability,
                    "last_step": None,
                }
                if latest is not None:
                    r = latest.record
                    entry["last_step"] = {
                        "status": r.status,
                        "ok": r.ok,
                        "fallback": r.fallback,
                        "iterations": r.iterations,
                        "solve_time_s": r.solve_time_s,
                        "cost": dict(r.cost),
                        "slack": r.slack,
                        "mv_at_bound": r.mv_at_bound,
                        "rate_at_bound": r.rate_at_bound,
                        "predicted": r.predicted_outputs,  # (p, 6) y(k+1..k+p), m and rad
                    }
                lanes[name] = entry
            first = self.primary
            sim = first.sim
            out = {
                "id": self.id,
                "label": self.label,
                "mode": self.mode,
                "t": sim.t,
                "epoch": self.epoch,
                "seq": self.seq,
                "controller": sim.config.controller,
                "plant": sim.config.plant,
                "paused": self.paused,
                "idle_paused": self.idle_paused,
                "fault": self.fault,
                "speed": self.speed,
                "target": sim.target.copy(),
                "move_start_s": float(sim.target_changes[-1][0]),
                "config_version": self.config_version,
                "loop": self.loop.to_dict(),
                "diagnostics": self._diagnostics,
                "lesson": self.lesson_state(),
                "realtime": self.realtime(),
                "build": self.build_state,
                "runs": [{"id": r["id"], "label": r["label"]} for r in self.runs],
                "idle_s": time.monotonic() - self.last_seen,
                "lanes": lanes,
            }
            primary = lanes[next(iter(lanes))]
            for key in ("q", "qd", "u", "metrics", "stability", "last_step"):
                out[key] = primary[key]
            for name, entry in lanes.items():
                if entry["y"] is None:
                    entry["y"] = self.lanes[name].sim.robot.pose(entry["q"])
            out["y"] = primary["y"]
        return clean_json(out)

    def scene_state(self) -> dict:
        """What the 3D view draws: per lane the joints and the predicted tool positions
        (p, 6), and the target and soft output bounds (m, rad)."""
        with self.lock:
            sim = self.primary.sim
            return {
                "epoch": self.epoch,
                "t": sim.t,
                "mode": self.mode,
                "target": sim.target.copy(),
                "output_min": np.array(sim.config.mpc.output_min),
                "output_max": np.array(sim.config.mpc.output_max),
                "lanes": {
                    name: {
                        "q": lane.sim.plant.q.copy(),
                        "predicted": (
                            lane.latest.record.predicted_outputs.copy()
                            if lane.latest is not None
                            else None
                        ),
                    }
                    for name, lane in self.lanes.items()
                },
            }

    def summary(self) -> dict:
        """One row of the teacher's list (JSON-safe)."""
        with self.lock:
            sim = self.primary.sim
            latest = self.primary.latest
            error_mm = None
            if latest is not None:
                error_mm = float(np.linalg.norm(sim.target[:3] - latest.y[:3]) * 1000.0)
            loop = self.loop
            return clean_json(
                {
                    "id": self.id,
                    "follow_token": self.follow_token,
                    "label": self.label,
                    "mode": self.mode,
                    "controller": sim.config.controller,
                    "target": sim.target.copy(),
                    "error_mm": error_mm,
                    "t": sim.t,
                    "paused": self.paused,
                    "idle_paused": self.idle_paused,
                    "lesson": self.lesson_state(),
                    "late_steps": loop.late_steps,
                    "steps": loop.steps,
                    "resyncs": loop.resyncs,
                    "fault": self.fault,
                    "idle_s": time.monotonic() - self.last_seen,
                    "shared": self.shared,
                }
            )

    # ------------------------------------------------------------------ metrics
    def update_diagnostics(self) -> dict:
        """The arm's state as the user should read it (outside the loop's lock, on a robot
        workspace of its own): the Jacobian's condition number and "near singular" at the
        current joints; whether the target can be reached (IK, once per target)."""
        with self.lock:
            sim = self.primary.sim
            q = sim.plant.q.copy()
            target = sim.target.copy()
        d = self._diag_robot.singularity(q)
        key = tuple(np.round(target, 9))
        if key != self._reach_key:
            self._reach = self._diag_robot.reach(target, q)
            self._reach_key = key
        d["target"] = {**(self._reach or {}), "pose": target}  # the pose this verdict is of
        self._diagnostics = clean_json(d)
        return self._diagnostics

    def update_metrics(self, force: bool = False, period_s: float = METRICS_PERIOD_S) -> None:
        """Recompute every lane's metrics of the current move, at most every ``period_s``
        (off the loop: only a copy of the move is taken under the lock; the work is done
        under the scheduler's gate, between two of its turns)."""
        now = time.perf_counter()
        if not force and now - self._metrics_time < period_s - 0.01:
            return
        self._metrics_time = now
        with self.gate:
            self.update_diagnostics()
            T = self.sample_time_s
            with self.lock:
                # each lane with its move's number: a reset, a new mode or a new move
                # while the work below runs unlocked makes what it finds stale
                moves = {
                    name: (lane, lane.move_id, lane.move.copy())
                    for name, lane in self.lanes.items()
                    if lane.move.n >= 2
                }
                # the last seconds of each record: views of cells never written again
                recent = {
                    name: (lane, lane.move_id, _recent(lane.sim))
                    for name, lane in self.lanes.items()
                }
            for name, (lane, move_id, args) in recent.items():
                verdict = clean_json(stability(**args)) if args is not None else None
                with self.lock:
                    if self.lanes.get(name) is lane and lane.move_id == move_id:
                        lane.stability = verdict
            for name, (lane, move_id, data) in moves.items():
                m = move_metrics(data, T)
                m["samples"] = len(data["t"])
                with self.lock:
                    if self.lanes.get(name) is lane and lane.move_id == move_id:
                        lane.metrics = clean_json(m)
                        lane.metrics_move = move_id

    def table(self) -> list[dict] | None:
        """The live Table 3 of the lanes over the current move (a race's comparison), from
        the lanes' metrics (the metrics thread's, or computed now when a lane has none of
        this move); None while a lane's move is too short."""
        for attempt in range(2):
            with self.lock:
                lanes = self.lanes.values()
                if any(lane.move.n < 2 for lane in lanes):
                    return None
                if all(
                    lane.metrics is not None and lane.metrics_move == lane.move_id for lane in lanes
                ):
                    records = {name: {"metrics": lane.metrics} for name, lane in self.lanes.items()}
                    return clean_json(table3_rows(records))
            if attempt == 0:
                self.update_metrics(force=True)
        return None


def metrics_period(watched: int) -> float:
    """Seconds between two metric computations of a watched session, with ``watched`` of
    them: METRICS_PERIOD_S (4 Hz), doubled past each of BUSY_WATCHED (a class: 2 Hz, a
    large one: 1 Hz)."""
    return METRICS_PERIOD_S * 2 ** sum(watched > n for n in BUSY_WATCHED)


def run_samples(run: dict) -> int:
    """Samples a kept run holds (all its lanes)."""
    return int(sum(len(lane["t"]) for lane in run["lanes"].values()))


def cost_key(mode: str, config: SimulationConfig) -> tuple:
    """What a session's step cost depends on (weights and bounds change it little)."""
    m = config.mpc
    return (
        mode,
        config.controller if mode != "race" else "race",
        config.plant,
        m.prediction_horizon,
        m.control_horizon,
        m.nmpc_method,
        m.qp_solver,
        m.nmpc_max_iterations,
        m.orientation_error,
    )


def measure_step_cost(model, mode: str, config: SimulationConfig) -> tuple[float, bool]:
    """(s, exact): one session step of ``config`` in ``mode`` (every lane, the stream's
    row), timed alone on a probe session running the standard move: the lower quartile of
    COST_STEPS steps, so that a turn of the GIL to another thread in a few of them does
    not count. ``exact`` is False while a compiled function is still missing (the virtual
    machine's then stand in, many times slower)."""
    names = CONTROLLER_NAMES if mode == "race" else (config.controller,)
    exact = all(functions_ready(model, n, config.mpc) for n in names)
    probe = Session("cost", "cost", mode=mode, config=config, model=model)
    for _ in range(COST_WARMUP_STEPS):
        probe.step()
    times = np.empty(COST_STEPS)
    for i in range(COST_STEPS):
        t0 = time.perf_counter()
        probe.step()
        times[i] = time.perf_counter() - t0
    return float(np.percentile(times, 25)), exact


class LoadWindow:
    """The loop's recent record: a reading of the scheduler's counters and of the host's CPU
    times (:func:`host_cpu`), taken once a second by the manager's reaper, kept for
    ``window_s``; :meth:`shares` gives the late share of the steps since the oldest reading
    and the host's steal share meanwhile. Nothing is added to the loop's own turns."""

    def __init__(self, stats: LoopStats, window_s: float = LOAD_WINDOW_S):
        self.stats = stats
        self.window_s = window_s
        self._readings: collections.deque = collections.deque()
        self._lock = threading.Lock()

    def sample(self, now: float | None = None) -> None:
        now = time.monotonic() if now is None else now
        st = self.stats
        reading = (now, st.steps, st.late_steps, st.resyncs, host_cpu())
        with self._lock:
            self._readings.append(reading)
            # keep one reading at or before the window's start, so that it spans window_s
            while len(self._readings) > 2 and self._readings[1][0] <= now - self.window_s:
                self._readings.popleft()

    def shares(self) -> dict:
        """Over the window: its length [s], steps, late steps, their share, resyncs and the
        host's steal share (None where unreadable); zeros before two readings."""
        with self._lock:
            first, last = (self._readings[0], self._readings[-1]) if self._readings else (None,) * 2
        if first is None or first is last:
            return {"window_s": 0.0, "steps": 0, "late_steps": 0, "late_fraction": 0.0,
                    "resyncs": 0, "host_steal_fraction": None}  # fmt: skip
        steps, late = last[1] - first[1], last[2] - first[2]
        return {
            "window_s": last[0] - first[0],
            "steps": steps,
            "late_steps": late,
            "late_fraction": late / steps if steps else 0.0,
            "resyncs": last[3] - first[3],
            "host_steal_fraction": cpu_shares(first[4], last[4]).get("steal"),
        }


class LoopBudget:
    """What the loop can take: every seated session reserves its configuration's step cost
    (measured alone, :func:`measure_step_cost`, cached per :func:`cost_key`), paused or
    not, since it may resume at any time. A new session, or a change that costs more, is
    refused when the sum would pass ``budget_s`` a period: the students already seated
    keep real time, and the one refused is told why. ``budget_s`` None: no limit.

    What the loop does counts too (``load``, a :class:`LoadWindow`): while more than
    ``late_fraction`` of its recent steps started late, nothing more is admitted, whatever
    the costs measured alone say (the host may be slower now than when they were measured).
    """

    def __init__(
        self,
        model,
        sessions,
        budget_s: float | None,
        load: LoadWindow | None = None,
        late_fraction: float = ADMIT_LATE_FRACTION,
    ):
        self.model = model
        self._sessions = sessions  # callable: the seated sessions
        self.budget_s = budget_s
        self.load = load
        self.late_fraction = late_fraction
        self._costs: dict[tuple, float] = {}
        #: held while a seat or a costlier change is admitted (seats: with the
        #: manager's lock inside it; the manager's never before it)
        self.admitting = threading.Lock()

    def cost_of(self, mode: str, config: SimulationConfig) -> float:
        key = cost_key(mode, config)
        cost = self._costs.get(key)
        if cost is None:
            cost, exact = measure_step_cost(self.model, mode, config)
            if exact:
                self._costs[key] = cost
        return cost

    def reserved_s(self, but=None) -> float:
        return float(sum(s.cost_s for s in self._sessions() if s is not but))

    def free_s(self) -> float:
        return math.inf if self.budget_s is None else self.budget_s - self.reserved_s()

    def behind(self) -> str | None:
        """Why the loop takes nothing more now, in words, or None: the late share of its
        recent steps is past ``late_fraction`` (with the host's steal, when it takes any)."""
        if self.budget_s is None or self.load is None:
            return None
        w = self.load.shares()
        if (
            w["steps"] < LOAD_MIN_STEPS
            or w["window_s"] < LOAD_MIN_WINDOW_S
            or w["late_fraction"] <= self.late_fraction
        ):
            return None
        steal = w["host_steal_fraction"]
        host = (
            f"; the machine's host took {steal * 100:.0f} % of its CPU meanwhile"
            if steal is not None and steal >= 0.01
            else ""
        )
        return (
            f"the server's loop is behind real time: {w['late_fraction'] * 100:.1f} % of its "
            f"steps in the last {w['window_s']:.0f} s started late (real time is at most "
            f"{self.late_fraction * 100:g} %){host}. The sessions seated keep their seats"
        )

    def over(self, cost_s: float, others_s: float) -> bool:
        """Would ``cost_s`` beside ``others_s`` reserved pass the budget?"""
        return self.budget_s is not None and others_s + cost_s > self.budget_s

    def refusal(self, cost_s: float, others_s: float) -> str | None:
        """Why ``cost_s`` beside ``others_s`` reserved does not fit, in words, or None: past
        the budget (:meth:`over`), or with the loop behind real time (:meth:`behind`)."""
        if self.budget_s is None:
            return None
        if self.over(cost_s, others_s):
            free = max(self.budget_s - others_s, 0.0)
            return (
                f"the server's loop is full: this takes about {cost_s * 1e6:.0f} us a step "
                f"and {free * 1e6:.0f} of its {self.budget_s * 1e6:.0f} us a period are free "
                "(the other sessions hold the rest)"
            )
        return self.behind()

    def admit(self, session, cost_s: float, field: str) -> None:
        """Reserve ``cost_s`` for ``session`` (seated or about to be), or raise ConfigError
        on ``field``. A change that costs no more than what the session holds passes. (A
        new seat is checked by the manager, under its own lock: :meth:`refusal`.)"""
        with self.admitting:
            others = self.reserved_s(but=session)
            why = self.refusal(cost_s, others) if cost_s > session.cost_s else None
            if why:
                raise ConfigError(
                    field,
                    f"{why}. Shorter horizons or a cheaper controller fit; larger ones run "
                    "offline: Compare, `mpclab run`, `mpclab tune`",
                )
            session.cost_s = cost_s


class Gate:
    """The scheduler's gate: a lock that knows whether anyone waits for it.

    A turn holds it; the work beside the loop (metrics, a stream's tick) takes it between
    turns. A lock is not fair: the thread that releases it takes it again before a waiter
    wakes. So a loop behind real time, whose next turn is due at once, shut every waiter out
    for as long as it stayed behind (measured: turns of 12 ms in a 10 ms period, and a
    thread asking for the gate every 10 ms got it twice in 3 s, each after its 2 s timeout;
    heeding ``waiting``, it gets it within 47 ms), and the event loop,
    blocked in a stream's tick, with them: no stream, no request, no ping for a minute in a
    40-seat soak, until the clients gave up and their sessions were reaped. ``waiting``
    tells the scheduler to step aside for a moment, now and then (:meth:`Scheduler._run`)."""

    def __init__(self):
        self._lock = threading.Lock()
        self._count = threading.Lock()  # guards waiting (+= is not atomic across threads)
        self.waiting = 0

    def acquire(self, timeout: float = -1) -> bool:
        if self._lock.acquire(blocking=False):
            return True
        with self._count:
            self.waiting += 1
        try:
            return self._lock.acquire(timeout=timeout)
        finally:
            with self._count:
                self.waiting -= 1

    def release(self) -> None:
        self._lock.release()

    def __enter__(self) -> Gate:
        self.acquire()
        return self

    def __exit__(self, *exc) -> None:
        self.release()


class Scheduler:
    """One thread that steps every live session on its own 100 Hz schedule.

    Real-time sessions come first, in the order of their due times; sessions set to "fast"
    share the time left until the next due step. Late steps and resyncs are counted for
    each session (``session.loop``) and for the server (``self.stats``).
    """

    def __init__(self, period_s: float = 0.01):
        self.period_s = period_s
        self.stats = LoopStats()
        self._sessions: dict[str, Session] = {}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._thread: threading.Thread | None = None
        self.busy_s = 0.0  # wall time spent stepping sessions
        #: Held by a turn; work beside the loop (metrics) takes it for each short job, so
        #: the two never run at once: a job waits for the end of a turn, and a turn for the
        #: end of one job, instead of the GIL changing hands every few steps (measured at 40
        #: sessions: 4.5 % of the steps late with the metrics thread free, and without it)
        self.gate = Gate()
        #: Every session's schedule is on one grid of periods from here, so that one turn
        #: steps every session due and the thread wakes once a period, not once a session:
        #: each wake-up waits for the GIL (up to the switch interval, 5 ms, beside a busy
        #: event loop), and 40 sessions each on a phase of its own made 40 such waits a
        #: period
        self._epoch = time.perf_counter()

    def _on_grid(self, now: float) -> float:
        """The latest tick of the common grid at or before ``now``."""
        return self._epoch + math.floor((now - self._epoch) / self.period_s) * self.period_s

    def add(self, session: Session) -> None:
        with self._lock:
            self._sessions[session.id] = session
            session.resync = True
        self._wake.set()

    def remove(self, session: Session) -> None:
        with self._lock:
            self._sessions.pop(session.id, None)

    def sessions(self) -> list[Session]:
        with self._lock:
            return list(self._sessions.values())

    def start(self) -> None:
        if self._thread is not None:
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="mpclab-scheduler", daemon=True)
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
        single_threaded_blas()  # at these sizes BLAS threads only wait for each other
        yielded = 0.0  # when the gate's waiters were last let in while behind real time
        while not self._stop.is_set():
            try:
                with self.gate:
                    delay = self.turn()
            except Exception:  # a broken session must not stop the others
                log.exception("scheduler turn failed")
                delay = self.period_s
            if delay > 0:
                self._wake.wait(delay)
                self._wake.clear()
            elif self.gate.waiting and time.perf_counter() - yielded >= GATE_YIELD_EVERY_S:
                # behind real time, with someone waiting: a moment for them, at most once in
                # GATE_YIELD_EVERY_S (the loop keeps the rest; a waiter let in at every turn
                # took the GIL for its switch interval each time, and 40 streams made the
                # class 60-87 % late where it was 3-18 % with none let in)
                time.sleep(GATE_YIELD_S)
                yielded = time.perf_counter()

    def _stop_on_fault(self, s: Session, exc: Exception) -> None:
        """A session whose step raised is paused with the reason (its lock is held): stepped
        again at once it would raise again, first in every turn, and make the others late."""
        log.exception("session %s: its step raised; paused", s.id)
        s.paused = True
        s.fault = (
            f"the simulation stopped at t = {s.primary.sim.t:.2f} s: its step raised "
            f"{type(exc).__name__}: {str(exc)[:200]}. The other sessions go on; Reset starts "
            "this one again"
        )
        self.stats.faults += 1

    def turn(self) -> float:
        """Step every session that is due; return the time until the next due step."""
        T = self.period_s
        now = time.perf_counter()
        realtime, fast = [], []
        for s in self.sessions():
            if not s.live:
                s.resync = True
                continue
            (fast if s.speed == "fast" else realtime).append(s)
        due = []
        for s in realtime:
            if s.resync:
                s.t0, s.k, s.resync = self._on_grid(now), 0, False
            due.append((s.t0 + s.k * T, s))
        due.sort(key=lambda d: d[0])
        next_due = math.inf
        for when, s in due:
            start = time.perf_counter()
            if when > start:
                next_due = min(next_due, when)
                continue
            lag = start - when
            if lag > RESYNC_S:
                s.loop.resyncs += 1
                self.stats.resyncs += 1
                s.t0, s.k = self._on_grid(start), 0
                lag = start - s.t0
            if not s.lock.acquire(blocking=False):
                # a handler holds this session (a change being applied): the others go on;
                # this one is stepped at the next turn, late if it must be
                next_due = min(next_due, start + 0.0005)
                continue
            try:
                s.loop.count(lag, T)
                self.stats.count(lag, T)
                s.step()
            except Exception as exc:  # this session only: the others keep their schedule
                self._stop_on_fault(s, exc)
            finally:
                s.lock.release()
            s.k += 1
            self.busy_s += time.perf_counter() - start
            next_due = min(next_due, s.t0 + s.k * T)
        if fast:
            budget_end = min(next_due, time.perf_counter() + T)
            for s in fast:
                if time.perf_counter() >= budget_end:
                    break
                start = time.perf_counter()
                if not s.lock.acquire(blocking=False):
                    continue
                try:
                    for _ in range(FAST_BATCH):
                        s.step()
                        s.loop.steps += 1
                        if time.perf_counter() >= budget_end:  # a race's batch: ~12 ms
                            break
                except Exception as exc:
                    self._stop_on_fault(s, exc)
                finally:
                    s.lock.release()
                self.busy_s += time.perf_counter() - start
            return 0.0005  # let handlers take the locks, then go on
        if next_due is math.inf:
            return 0.05
        return max(0.0, next_due - time.perf_counter())


class SeatsFull(Exception):
    """No seat left (server-wide or for one client): the message says which."""

    def __init__(self, message: str, *, per_client: bool = False):
        super().__init__(message)
        self.per_client = per_client


class SessionManager:
    """Every session of the server: creation under the seat caps, lookup by id or follow
    token, the default (shared) session of the unscoped routes, idle pause and clean-up,
    and the one scheduler."""

    def __init__(
        self,
        max_sessions: int | None = None,
        max_per_client: int | None = None,
        idle_pause_s: float | None = None,
        idle_reap_s: float | None = None,
        left_reap_s: float | None = None,
        model=None,
        loop_budget: float | None = None,
    ):
        self.max_sessions = int(
            max_sessions
            if max_sessions is not None
            else _env_number("MPCLAB_MAX_SESSIONS", DEFAULT_MAX_SESSIONS)
        )
        self.max_per_client = int(
            max_per_client
            if max_per_client is not None
            else _env_number("MPCLAB_MAX_SESSIONS_PER_CLIENT", 4)
        )
        self.idle_pause_s = (
            idle_pause_s if idle_pause_s is not None else _env_number("MPCLAB_IDLE_PAUSE_S", 60.0)
        )
        self.idle_reap_s = (
            idle_reap_s if idle_reap_s is not None else _env_number("MPCLAB_IDLE_REAP_S", 300.0)
        )
        self.left_reap_s = (
            left_reap_s if left_reap_s is not None else _env_number("MPCLAB_LEFT_REAP_S", 30.0)
        )
        self.model = model if model is not None else default_model()
        self.scheduler = Scheduler()
        fraction = (
            loop_budget
            if loop_budget is not None
            else _env_number("MPCLAB_LOOP_BUDGET", LOOP_BUDGET_FRACTION)
        )
        #: the loop's recent record (read once a second by the reaper): what admission
        #: and the teacher's view see of how the loop keeps real time now
        self.load = LoadWindow(self.scheduler.stats)
        self.budget = LoopBudget(
            self.model,
            self.sessions,
            fraction * self.scheduler.period_s if fraction > 0 else None,
            load=self.load,
            late_fraction=_env_number("MPCLAB_ADMIT_LATE_FRACTION", ADMIT_LATE_FRACTION),
        )
        self.builder = ControllerBuilds()
        self._sessions: dict[str, Session] = {}
        self._followers: dict[str, str] = {}
        self._lock = threading.Lock()
        self.default: Session | None = None
        self.reaped = 0
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        """Start the scheduler, the idle reaper and the metrics thread (which refreshes the
        metrics and diagnostics of every live session at METRICS_PERIOD_S, off the loop)."""
        self.scheduler.start()
        if not self._threads:
            for target, name in ((self._reap_loop, "reaper"), (self._metrics_loop, "metrics")):
                thread = threading.Thread(target=target, name=f"mpclab-{name}", daemon=True)
                thread.start()
                self._threads.append(thread)

    def stop(self) -> None:
        self._stop.set()
        self.builder.stop()
        self.scheduler.stop()
        for thread in self._threads:
            thread.join(2.0)

    def _metrics_loop(self) -> None:
        single_threaded_blas()
        while not self._stop.wait(METRICS_PERIOD_S):
            now = time.monotonic()
            watched = [s for s in self.sessions() if s.live and now - s.last_seen <= WATCHED_S]
            period = metrics_period(len(watched))
            for s in watched:  # sessions nobody looks at: their metrics can wait
                try:
                    s.update_metrics(period_s=period)
                    time.sleep(GATE_YIELD_S)  # the lock is not fair: let a waiting turn in
                except Exception:  # keep the others going: log and go on
                    log.exception("metrics of session %s failed", s.id[:6])

    def default_session(self, **kwargs) -> Session:
        """The shared session of the unscoped routes (created on first use; it does not
        take a seat and is never reaped)."""
        with self._lock:
            if self.default is None:
                self.default = self._new(shared=True, label="shared arm", **kwargs)
                self._followers[self.default.follow_token] = self.default.id
                self._sessions[self.default.id] = self.default
                self.scheduler.add(self.default)
            default = self.default
        if not default.cost_s:  # it has no seat but steps like one: it holds its cost
            default.cost_s = self.budget.cost_of(default.mode, default.config)
        return default

    def _new(self, **kwargs) -> Session:
        session = Session(
            secrets.token_urlsafe(12), secrets.token_urlsafe(12), model=self.model, **kwargs
        )
        session.builder = self.builder
        session.budget = self.budget
        session.gate = self.scheduler.gate
        return session

    def seats_used(self) -> int:
        with self._lock:
            return sum(1 for s in self._sessions.values() if not s.shared)

    def create(self, owner: str = "", exempt: bool = False, **kwargs) -> Session:
        """A new session with a seat of its own. Raises SeatsFull past the server's cap or
        the owner's (``exempt``: the teacher's requests, which have no per-client cap)."""
        session = self._new(owner=owner, **kwargs)  # built outside the lock (~ms)
        cost = self.budget.cost_of(session.mode, session.config)  # ~ms, cached
        later = (
            f"Try again when a session ends (idle ones are closed after {self.idle_reap_s:g} "
            "s), or follow a share link."
        )
        # the budget's admission lock first: a costlier change admitted meanwhile
        # (LoopBudget.admit) is counted here, and this seat there
        with self.budget.admitting, self._lock:
            seats = [s for s in self._sessions.values() if not s.shared]
            if len(seats) >= self.max_sessions:
                raise SeatsFull(
                    f"The classroom is full: {len(seats)} of {self.max_sessions} seats are in "
                    f"use. {later}"
                )
            reserved = sum(s.cost_s for s in self._sessions.values())
            if self.budget.over(cost, reserved):
                budget = self.budget.budget_s or 0.0
                raise SeatsFull(
                    f"The classroom is full: {len(seats)} sessions take the loop's time on this "
                    f"machine ({reserved * 1e6:.0f} of {budget * 1e6:.0f} us a period; a new "
                    f"{session.mode.upper()} session needs {cost * 1e6:.0f}). {later}"
                )
            behind = self.budget.behind()
            if behind:
                raise SeatsFull(
                    f"The classroom is full: {behind}, and a new session would make them later."
                    f" {later}"
                )
            mine = sum(1 for s in seats if s.owner == owner)
            if not exempt and owner and mine >= self.max_per_client:
                raise SeatsFull(
                    f"This address already holds {mine} sessions, the most one client may "
                    "open: close a tab, or follow a share link.",
                    per_client=True,
                )
            session.cost_s = cost
            self._sessions[session.id] = session
            self._followers[session.follow_token] = session.id
        self.scheduler.add(session)
        return session

    def lookup(self, key: str) -> tuple[Session, str]:
        """The session of an id ("leader") or of a follow token ("follower"); KeyError."""
        with self._lock:
            s = self._sessions.get(key)
            role = "leader"
            if s is None and key in self._followers:
                s, role = self._sessions.get(self._followers[key]), "follower"
        if s is None:
            raise KeyError(key)
        s.touch()
        return s, role

    def get(self, key: str) -> Session | None:
        try:
            return self.lookup(key)[0]
        except KeyError:
            return None

    def sessions(self) -> list[Session]:
        with self._lock:
            return list(self._sessions.values())

    def remove(self, session_id: str) -> None:
        with self._lock:
            s = self._sessions.get(session_id)
            if s is None or s.shared:
                return
            del self._sessions[session_id]
            self._followers.pop(s.follow_token, None)
        self.scheduler.remove(s)

    def _reap_loop(self) -> None:
        self.load.sample()
        while not self._stop.wait(1.0):
            self.load.sample()
            self.reap()

    def reap(self) -> None:
        for s in self.sessions():
            with s.lock:  # with its latest sight (touch() takes the lock too)
                idle = time.monotonic() - s.last_seen
                # a closed tab: its stream went and nothing has seen the session since
                left = s.left_at is not None and s.streams == 0 and idle > self.left_reap_s
            if (idle > self.idle_reap_s or left) and not s.shared:  # the shared arm pauses
                self.remove(s.id)
                self.reaped += 1
            elif idle > self.idle_pause_s and not s.idle_paused:
                s.idle_pause(self.idle_pause_s)

    def bound_runs(self, max_samples: int = MAX_STORED_SAMPLES) -> int:
        """Drop the oldest kept runs, server-wide, until they hold at most ``max_samples``
        samples; returns how many went."""
        dropped = 0
        while True:
            runs = [(r["time"], s, r) for s in self.sessions() for r in list(s.runs)]
            total = sum(run_samples(r) for _, _, r in runs)
            if total <= max_samples or not runs:
                return dropped
            _, session, oldest = min(runs, key=lambda item: item[0])
            with session.lock:
                with contextlib.suppress(ValueError):
                    session.runs.remove(oldest)
            dropped += 1

    def server_state(self) -> dict:
        """Seats used and allowed, and the scheduler's counters."""
        stats = self.scheduler.stats.to_dict()
        budget = self.budget.budget_s
        return {
            "seats_used": self.seats_used(),
            "seats_allowed": self.max_sessions,
            # the loop's budget a period and what the seated sessions reserve of it [s]
            "loop_budget_s": budget,
            "loop_reserved_s": self.budget.reserved_s(),
            "seats_per_client": self.max_per_client,
            # how the loop kept real time over the last LOAD_WINDOW_S, and why no seat is
            # given now (None: seats are given while the caps and the budget allow)
            "recent": self.load.shares(),
            "admission_closed": self.budget.behind(),
            "sessions_live": sum(1 for s in self.sessions() if s.live),
            "reaped": self.reaped,
            **{
                k: stats[k]
                for k in ("steps", "late_steps", "late_fraction", "resyncs", "max_lag_s")
            },
        }
