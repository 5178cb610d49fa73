"""Tuning by optimisation: Optuna studies and grid sweeps over closed-loop moves.

A *trial* is one MPC configuration run on every move of a suite (the standard scenario and
``random:N`` reachable moves drawn from a seed), each for 15 s on the dynamic plant. It is
scored by four objectives, all minimised, so a study's result is a Pareto front:

* ``overshoot_pct``: the largest move overshoot of the suite (:func:`move_overshoot_pct`:
  the peak beyond the target along the move's direction, % of the move);
* ``rise_time_s``: the mean over the moves of the 10 % -> 90 % rise of the progress along
  the move (the move's duration where it never gets to 90 %);
* ``rmse_rel``: the mean over the moves of the position RMSE divided by the move's length;
* ``solve_time_p99_s``: the 99th percentile of the controller's step time over all moves.

Constraints (Optuna's: each trial sets them by ``Trial.set_constraint``, TPE and NSGA-II rank
infeasible trials below feasible ones; a value <= 0 holds), never folded into the
objectives: ``bounds`` (the largest excess over the MV bound and the MV-rate bound [rad/s],
the joint ranges [rad] and the soft output position bounds [m]), ``completed`` (the share
of the moves that did not complete, :func:`core.metrics.run_metrics`) and, with
``beat_paper``, ``paper_table3`` (:func:`paper_shortfall`: the worst log ratio against the
paper's Table 3 on the standard scenario: overshoot, rise time and accuracy in x, y, z).

How it runs:

* one machine: ``workers`` processes each load the study from its storage (SQLite, or
  Optuna's journal file) and run ``study.optimize`` on their share of the trials; each
  builds its robot model, plant and compiled QP functions once and builds a controller per
  trial (under 1 ms once compiled), reused over the suite's moves (reset per move);
* a Ray cluster (``ray`` address): the driver asks Optuna for trials (ask/tell) and runs
  them as tasks on Ray actors, one per CPU, each holding its evaluator (built once). Ray
  Tune with its Optuna searcher was not used: Tune keeps its own trial bookkeeping and
  results directory, its Optuna searcher takes no ``constraints_func``, and a study it runs
  is not the storage's study that ``--workers`` resumes. With ask/tell the storage stays the
  one record: the same study, the same resume, the same preset, CSV and HTML, whichever
  ran the trials; Ray only supplies the processes.

A study resumes: the same storage and study name go on until the study holds ``trials``
finished trials. Optuna and Ray are imported inside the functions that need them, so
``import mpclab.core.tune`` stays light. The page calls :func:`start_study` (a study in a
worker process) and reads :meth:`StudyHandle.progress` and :func:`study_snapshot`.
"""

from __future__ import annotations

import csv
import functools
import importlib
import io
import json
import math
import multiprocessing
import os
import queue as queue_module
import sys
import time
import warnings
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from mpclab.core.controllers import CONTROLLER_NAMES, MPCConfig
from mpclab.core.errors import ConfigError
from mpclab.core.metrics import PAPER_TABLE3, run_metrics
from mpclab.core.robot import CHANNELS, Robot
from mpclab.core.simulation import (
    STANDARD_DURATION_S,
    STANDARD_START_DEG,
    STANDARD_TARGET,
    Simulation,
    SimulationConfig,
)

DEG = math.pi / 180.0
OBJECTIVES = ("overshoot_pct", "rise_time_s", "rmse_rel", "solve_time_p99_s")
OBJECTIVE_LABELS = {
    "overshoot_pct": "max overshoot along the move [% of the move]",
    "rise_time_s": "mean rise time along the move [s]",
    "rmse_rel": "mean position RMSE / move length",
    "solve_time_p99_s": "p99 controller step time [s]",
}
CONSTRAINTS = ("bounds", "completed")
PAPER_CONSTRAINT = "paper_table3"
STUDY_ATTR = "mpclab"
#: moves shorter than this are not drawn (their relative figures would be noise)
MIN_MOVE_M = 0.05
#: the step figures of Table 3 the tuned presets must beat, per channel x, y, z
T3_KEYS = ("overshoot_pct", "rise_time_s", "accuracy_pct")


def constraint_names(beat_paper: bool) -> tuple[str, ...]:
    return CONSTRAINTS + ((PAPER_CONSTRAINT,) if beat_paper else ())


# ------------------------------------------------------------------------------ metrics
def move_progress(y, target, start_position=None) -> tuple[np.ndarray, float]:
    """Progress (N,) of the tool position along the move: 0 at the start position, 1 at the
    target, (p - p0) . d / |d|^2 with d = target - p0; and the move's length |d| [m].
    ``y`` (N, 3+) positions first [m], ``target`` (3+,) [m]."""
    p = np.asarray(y, float)[:, :3]
    p0 = np.asarray(p[0] if start_position is None else start_position, float)[:3]
    d = np.asarray(target, float)[:3] - p0
    length = float(np.linalg.norm(d))
    if length == 0.0:
        return np.ones(len(p)), 0.0
    return (p - p0) @ d / (length * length), length


def move_overshoot_pct(y, target, start_position=None) -> float:
    """The peak beyond the target along the move's direction, % of the move (0 when the
    tool never passes the target's plane normal to the move)."""
    s, length = move_progress(y, target, start_position)
    if length == 0.0 or len(s) == 0:
        return 0.0
    return float(max(0.0, float(np.max(s)) - 1.0) * 100.0)


def _crossing(t: np.ndarray, s: np.ndarray, level: float) -> float | None:
    idx = np.nonzero(s >= level)[0]
    if len(idx) == 0:
        return None
    i = int(idx[0])
    if i == 0:
        return float(t[0])
    frac = (level - s[i - 1]) / (s[i] - s[i - 1]) if s[i] != s[i - 1] else 0.0
    return float(t[i - 1] + frac * (t[i] - t[i - 1]))


def move_figures(t, y, target, solve_time_s=None) -> dict[str, Any]:
    """The figures of one move from its samples: ``t`` (N,) s, ``y`` (N, 6) poses, ``target``
    (6,): overshoot along the move [%], rise time 10 -> 90 % along it [s] (None: never got
    to 90 %), position RMSE / move length, final position error [mm], the move's length [m],
    and the solve-time p99 [s] when ``solve_time_s`` is given."""
    t = np.asarray(t, float)
    y = np.asarray(y, float)
    target = np.asarray(target, float)
    s, length = move_progress(y, target)
    t10, t90 = _crossing(t, s, 0.1), _crossing(t, s, 0.9)
    err = target[:3] - y[:, :3]
    rmse = float(np.sqrt(np.mean(np.sum(err * err, axis=1)))) if len(err) else 0.0
    out: dict[str, Any] = {
        "length_m": length,
        "overshoot_pct": float(max(0.0, float(np.max(s)) - 1.0) * 100.0) if len(s) else 0.0,
        "rise_time_s": (t90 - t10) if (t10 is not None and t90 is not None) else None,
        "rmse_rel": rmse / length if length else 0.0,
        "final_error_mm": float(np.linalg.norm(err[-1]) * 1000.0) if len(err) else 0.0,
    }
    if solve_time_s is not None:
        st = np.asarray(solve_time_s, float)
        out["solve_time_p99_s"] = float(np.percentile(st, 99)) if len(st) else 0.0
    return out


def table3_figures(metrics: dict) -> dict[str, dict[str, float | None]]:
    """The step figures of Table 3 (overshoot, rise time, accuracy, RMSE in x, y, z) from
    :func:`core.metrics.run_metrics` (or a run record's ``metrics``)."""
    ch = metrics["channels"]
    return {
        c: {
            "overshoot_pct": ch[c]["overshoot_pct"],
            "rise_time_s": ch[c]["rise_time_s"],
            "accuracy_pct": ch[c]["accuracy_pct"],
            "rmse": ch[c]["rmse_m"],
        }
        for c in ("x", "y", "z")
    }


def paper_comparison(table3: dict, controller: str) -> list[dict[str, Any]]:
    """Each step figure of Table 3 beside the paper's: rows {channel, figure, ours, paper,
    better}; ``better`` is strict (lower overshoot and rise time, higher accuracy)."""
    paper = PAPER_TABLE3[controller]
    rows = []
    for c in ("x", "y", "z"):
        for key in ("overshoot_pct", "rise_time_s", "accuracy_pct"):
            ours, ref = table3[c][key], paper[c][key]
            if ours is None:
                better = False
            elif key == "accuracy_pct":
                better = ours > ref
            else:
                better = ours < ref
            rows.append({"channel": c, "figure": key, "ours": ours, "paper": ref, "better": better})
    return rows


def paper_shortfall(table3: dict, controller: str) -> float:
    """How far the worst step figure of Table 3 falls short of the paper's, as a log ratio
    (< 0: every figure strictly better): log(ours / paper) for overshoot (+0.001 % on
    both) and rise time, log((100 - ours) / (100 - paper)) for accuracy; a figure that is
    not applicable counts as log(10)."""
    paper = PAPER_TABLE3[controller]
    worst = -math.inf
    for c in ("x", "y", "z"):
        for key in T3_KEYS:
            ours, ref = table3[c][key], paper[c][key]
            if ours is None:
                margin = math.log(10.0)
            elif key == "accuracy_pct":
                margin = math.log((100.0 - ours + 1e-6) / (100.0 - ref))
            elif key == "overshoot_pct":
                margin = math.log((ours + 1e-3) / (ref + 1e-3))
            else:
                margin = math.log(max(ours, 1e-6) / ref)
            worst = max(worst, margin)
    return worst + 1e-9  # a tie is not a win


# -------------------------------------------------------------------------------- moves
@dataclass(frozen=True)
class Move:
    """One closed-loop move: start joints (6,) [rad], target pose (6,) [m, rad]."""

    name: str
    start_q: tuple[float, ...]
    target: tuple[float, ...]

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "start_deg": [round(math.degrees(v), 6) for v in self.start_q],
            "target_m_deg": [float(v) for v in self.target[:3]]
            + [math.degrees(v) for v in self.target[3:]],
        }


def standard_move() -> Move:
    return Move("standard", tuple(np.radians(STANDARD_START_DEG)), tuple(STANDARD_TARGET))


def random_moves(n: int, seed: int, robot: Robot | None = None, mpc: MPCConfig | None = None):
    """``n`` reachable moves drawn from ``seed``: start joints uniform in the joint ranges
    (15 % margin at each end, the wrist at least 15 deg from its singularity, q6 within
    +-180 deg), target joints within +-30 deg of them in each joint, both poses (Robot FK)
    inside the soft output bounds, the position moving at least 5 cm."""
    robot = robot or Robot()
    mpc = mpc or MPCConfig()
    lim = robot.limits
    span = lim.upper - lim.lower
    lo, hi = lim.lower + 0.15 * span, lim.upper - 0.15 * span
    lo[5], hi[5] = max(lo[5], -math.pi), min(hi[5], math.pi)
    out_lo, out_hi = np.array(mpc.output_min[:3]), np.array(mpc.output_max[:3])
    rng = np.random.default_rng(seed)
    moves: list[Move] = []
    while len(moves) < n:
        q0 = rng.uniform(lo, hi)
        q1 = np.clip(q0 + rng.uniform(-30.0, 30.0, 6) * DEG, lo, hi)
        if min(abs(q0[4]), abs(q1[4])) < 15.0 * DEG:
            continue
        p0, p1 = robot.pose(q0), robot.pose(q1)
        inside = all(np.all(p[:3] > out_lo) and np.all(p[:3] < out_hi) for p in (p0, p1))
        if not inside or np.linalg.norm(p1[:3] - p0[:3]) < MIN_MOVE_M:
            continue
        moves.append(
            Move(f"random-{seed}-{len(moves)}", tuple(map(float, q0)), tuple(map(float, p1)))
        )
    return moves


def parse_moves(text: str, seed: int, robot: Robot | None = None) -> list[Move]:
    """A suite from ``"standard,random:12"``: ``standard``, ``random:N`` (N moves drawn
    from ``seed``) and ``random:N@S`` (from seed S), comma separated."""
    moves: list[Move] = []
    for part in (p.strip() for p in str(text).split(",")):
        if part == "standard":
            moves.append(standard_move())
        elif part.startswith("random:"):
            count, at, from_seed = part.split(":", 1)[1].partition("@")
            try:
                n, s = int(count), int(from_seed) if at else seed
            except ValueError:
                raise ConfigError(
                    "moves", f"random:N or random:N@SEED needs integers, got {part!r}"
                ) from None
            if not 1 <= n <= 1000:
                raise ConfigError("moves", "random:N needs 1 <= N <= 1000")
            if s < 0:
                raise ConfigError("moves", f"a seed is >= 0, got {part!r}")
            moves += random_moves(n, s, robot)
        else:
            raise ConfigError(
                "moves", f"unknown move set {part!r}: standard, random:N or random:N@SEED"
            )
    if not moves:
        raise ConfigError("moves", "no moves")
    return moves


# ------------------------------------------------------------------------------ settings
_INDEXED = {"mv_weight": "mv_weights", "rate_weight": "mv_rate_weights"}
_SCALARS = {
    "ecr",
    "prediction_horizon",
    "control_horizon",
    "nmpc_max_iterations",
    "qp_solver",
    "nmpc_method",
    "orientation_error",
}


def setting_target(name: str) -> tuple[str, tuple[int, ...]] | tuple[str, None]:
    """The MPCConfig field (and indices, for the six-vectors) a setting name writes:
    ``output_weight[_x|_y|_z|_roll|_pitch|_yaw|_position|_orientation]``,
    ``mv_weight[_1.._6]``, ``rate_weight[_1.._6]``, ``mv_rate_max[_1.._6]`` (rad/s per
    interval), or a scalar field (``ecr``, ``prediction_horizon``, ``control_horizon``,
    ``nmpc_max_iterations``, ``qp_solver``, ``nmpc_method``, ``orientation_error``)."""
    if name in _SCALARS:
        return name, None
    if name.startswith("output_weight"):
        rest = name[len("output_weight") :]
        groups = {"": tuple(range(6)), "_position": (0, 1, 2), "_orientation": (3, 4, 5)}
        groups.update({f"_{c}": (i,) for i, c in enumerate(CHANNELS)})
        if rest in groups:
            return "output_weights", groups[rest]
    for prefix, fieldname in (*_INDEXED.items(), ("mv_rate_max", "mv_rate_max")):
        if name == prefix:
            return fieldname, tuple(range(6))
        if name.startswith(prefix + "_") and name[len(prefix) + 1 :] in "123456":
            suffix = name[len(prefix) + 1 :]
            if len(suffix) == 1:
                return fieldname, (int(suffix) - 1,)
    raise ConfigError(name, "not a tunable setting (see mpclab.core.tune.setting_target)")


def apply_settings(base: MPCConfig, values: dict[str, Any]) -> MPCConfig:
    """``base`` with the settings written (the control horizon clipped to the prediction
    horizon). Raises :class:`ConfigError` naming the field."""
    changes: dict[str, Any] = {}
    for name, value in values.items():
        fieldname, idx = setting_target(name)
        if idx is None:
            changes[fieldname] = value
        else:
            current = changes.get(fieldname, getattr(base, fieldname))
            vec = list(current if current is not None else (0.0,) * 6)
            for i in idx:
                vec[i] = float(value)
            changes[fieldname] = tuple(vec)
    if "control_horizon" in changes or "prediction_horizon" in changes:
        p = changes.get("prediction_horizon", base.prediction_horizon)
        m = changes.get("control_horizon", base.control_horizon)
        if isinstance(m, int) and isinstance(p, int):
            changes["control_horizon"] = min(m, p)
    return replace(base, **changes)


@dataclass(frozen=True)
class Param:
    """One dimension of the search space: a float or int range (log scale or not), or a
    list of choices."""

    name: str
    low: float = 0.0
    high: float = 1.0
    log: bool = False
    integer: bool = False
    choices: tuple[Any, ...] | None = None

    def to_dict(self) -> dict[str, Any]:
        if self.choices is not None:
            return {"choices": list(self.choices)}
        out: dict[str, Any] = {"low": self.low, "high": self.high}
        if self.log:
            out["log"] = True
        if self.integer:
            out["int"] = True
        return out


#: The default search space: the output weights (x, y, z, one for the orientation), the MV
#: weight of each joint, one MV-rate weight, the ECR and the horizons (each new pair of
#: horizons is compiled once per machine, a few seconds; see core.controllers.codegen).
DEFAULT_SPACE: dict[str, dict[str, Any]] = {
    "output_weight_x": {"low": 10.0, "high": 1000.0, "log": True},
    "output_weight_y": {"low": 10.0, "high": 1000.0, "log": True},
    "output_weight_z": {"low": 10.0, "high": 1000.0, "log": True},
    "output_weight_orientation": {"low": 10.0, "high": 1000.0, "log": True},
    **{f"mv_weight_{j}": {"low": 0.01, "high": 5.0, "log": True} for j in range(1, 7)},
    "rate_weight": {"low": 0.001, "high": 1.0, "log": True},
    "ecr": {"low": 10.0, "high": 10000.0, "log": True},
    "prediction_horizon": {"low": 4, "high": 10, "int": True},
    "control_horizon": {"low": 2, "high": 3, "int": True},
}


def parse_space(spec: dict[str, Any]) -> list[Param]:
    """The space from its JSON form: ``{name: {"low": a, "high": b, "log": bool, "int":
    bool}}`` or ``{name: {"choices": [...]}}``; names as :func:`setting_target` reads them."""
    if not isinstance(spec, dict) or not spec:
        raise ConfigError("space", "expected a non-empty object of settings")
    params = []
    for name, d in spec.items():
        setting_target(name)  # a known setting, else ConfigError
        if not isinstance(d, dict):
            raise ConfigError(name, "expected {low, high[, log, int]} or {choices}")
        if "choices" in d:
            ch = d["choices"]
            if not isinstance(ch, list) or not ch:
                raise ConfigError(name, "choices: expected a non-empty list")
            params.append(Param(name, choices=tuple(ch)))
            continue
        unknown = set(d) - {"low", "high", "log", "int"}
        if unknown:
            raise ConfigError(name, f"unknown keys {sorted(unknown)}")
        low, high = d.get("low"), d.get("high")
        integer = bool(d.get("int", name in ("prediction_horizon", "control_horizon")))
        log = bool(d.get("log", False))
        ok = all(isinstance(v, (int, float)) and math.isfinite(v) for v in (low, high))
        if not ok or not low < high:  # type: ignore[operator]
            raise ConfigError(name, "needs finite numbers low < high")
        assert isinstance(low, (int, float)) and isinstance(high, (int, float))
        if log and low <= 0:
            raise ConfigError(name, "a log scale needs low > 0")
        if integer and (int(low) != low or int(high) != high):
            raise ConfigError(name, "an integer range needs integer bounds")
        params.append(Param(name, float(low), float(high), log, integer))
    return params


def load_space(path: str | Path | None) -> list[Param]:
    """The space of a JSON file (see :func:`parse_space`), or :data:`DEFAULT_SPACE`."""
    if path is None:
        return parse_space(DEFAULT_SPACE)
    try:
        data = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise ConfigError("space", f"no such file: {path}") from None
    except (OSError, ValueError) as exc:
        raise ConfigError("space", f"cannot read {path}: {exc}") from None
    return parse_space(data)


def suggest(trial: Any, space: Sequence[Param]) -> dict[str, Any]:
    """Ask an Optuna trial for a value of every dimension."""
    values: dict[str, Any] = {}
    for p in space:
        if p.choices is not None:
            values[p.name] = trial.suggest_categorical(p.name, list(p.choices))
        elif p.integer:
            values[p.name] = trial.suggest_int(p.name, int(p.low), int(p.high), log=p.log)
        else:
            values[p.name] = trial.suggest_float(p.name, p.low, p.high, log=p.log)
    return values


# ----------------------------------------------------------------------------- evaluator
@dataclass
class TrialResult:
    """What one configuration did over a suite."""

    objectives: tuple[float, ...]
    constraints: tuple[float, ...]
    moves: list[dict[str, Any]]
    table3: dict[str, dict[str, float | None]] | None
    mpc: dict[str, Any]
    wall_s: float
    error: str | None = None

    @property
    def feasible(self) -> bool:
        return self.error is None and all(c <= 0 for c in self.constraints)

    def named(self) -> dict[str, Any]:
        return {
            "objectives": dict(zip(OBJECTIVES, self.objectives, strict=True)),
            "constraints": list(self.constraints),
            "feasible": self.feasible,
        }


class Evaluator:
    """Runs configurations over a suite of moves. Builds the robot model, the plant and
    (through the first controller of each horizon pair) the compiled QP functions once;
    each configuration gets a controller (< 1 ms once compiled) reused over the moves, the
    simulation reset per move."""

    def __init__(
        self,
        controller: str,
        moves: Sequence[Move],
        duration_s: float = STANDARD_DURATION_S,
        plant: str = "dynamic",
        base: MPCConfig | None = None,
        beat_paper: bool = False,
    ):
        if controller not in CONTROLLER_NAMES:
            raise ConfigError("controller", f"unknown {controller!r}; one of {CONTROLLER_NAMES}")
        if not (math.isfinite(duration_s) and duration_s > 0):
            raise ConfigError("duration", "must be a finite number > 0 s")
        self.controller = controller
        self.moves = list(moves)
        self.duration_s = float(duration_s)
        self.plant = plant
        self.base = base or MPCConfig()
        self.beat_paper = bool(beat_paper)
        if beat_paper and (
            controller not in PAPER_TABLE3 or not any(m.name == "standard" for m in self.moves)
        ):
            raise ConfigError("moves", "beating the paper's Table 3 needs the standard move")
        self.robot = Robot()
        self.sim = Simulation(
            SimulationConfig(controller=controller, plant=plant, mpc=self.base),
            robot=self.robot,
            start_q=self.moves[0].start_q,
            target=self.moves[0].target,
        )
        self.constraint_names = constraint_names(self.beat_paper)

    def evaluate(self, mpc: MPCConfig) -> TrialResult:
        """The objectives, constraints and per-move figures of ``mpc`` over the suite."""
        wall0 = time.perf_counter()
        sim = self.sim
        sim.configure(SimulationConfig(controller=self.controller, plant=self.plant, mpc=mpc))
        lim = self.robot.limits
        lo, hi = np.array(mpc.output_min[:3]), np.array(mpc.output_max[:3])
        moves, solve_times, table3 = [], [], None
        excess, not_completed = -math.inf, 0
        for move in self.moves:
            sim.reset(np.asarray(move.start_q))
            sim.set_target(move.target)
            sim.run(self.duration_s)
            rec = sim.recorder
            a = rec.arrays()
            figs = move_figures(a["t"], a["y"], move.target, a["solve_time_s"])
            metrics = run_metrics(
                a["t"], a["y"], a["target"], a["solve_time_s"], mpc.sample_time_s, ok=rec.ok
            )
            u, q, p = a["u"], a["q"], a["y"][:, :3]
            du = np.abs(np.diff(np.vstack([np.zeros((1, 6)), u]), axis=0))
            ctl = sim.controller
            hard_excess = max(
                float(np.max(np.abs(u) - ctl.mv_max)),
                float(np.max(du - ctl.du_max)) - 1e-9,
                float(np.max(np.maximum(lim.lower - q, q - lim.upper))),
            )
            output_excess = float(np.max(np.maximum(lo - p, p - hi)))
            move_excess = max(hard_excess, output_excess)
            figs["bounds_excess"] = move_excess
            figs["hard_bounds_excess"] = hard_excess
            figs["output_bounds_excess"] = output_excess
            figs["completed"] = bool(metrics["completed"])
            figs["orientation_error_deg"] = metrics["orientation"]["final_error_deg"]
            figs["failed_solves"] = metrics.get("failed_solves", 0)
            figs["move"] = move.name
            excess = max(excess, move_excess)
            not_completed += 0 if metrics["completed"] else 1
            solve_times.append(a["solve_time_s"])
            if move.name == "standard":
                table3 = table3_figures(metrics)
                figs["table3"] = table3
            moves.append(figs)
        rise = [
            m["rise_time_s"] if m["rise_time_s"] is not None else self.duration_s for m in moves
        ]
        objectives = (
            max(m["overshoot_pct"] for m in moves),
            float(np.mean(rise)),
            float(np.mean([m["rmse_rel"] for m in moves])),
            float(np.percentile(np.concatenate(solve_times), 99)),
        )
        constraints: list[float] = [excess, not_completed / len(moves)]
        if self.beat_paper:
            assert table3 is not None
            constraints.append(paper_shortfall(table3, self.controller))
        return TrialResult(
            objectives,
            tuple(constraints),
            moves,
            table3,
            json.loads(json.dumps(mpc.to_dict())),
            time.perf_counter() - wall0,
        )


# ----------------------------------------------------------------------------- the spec
@dataclass(frozen=True)
class TuneSpec:
    """Everything a study needs (picklable: it is handed to worker processes).

    ``trials`` is the number of finished trials the study should hold: a resumed study runs
    only the difference. ``storage``: ``sqlite:///PATH`` (or any SQLAlchemy URL),
    ``journal:PATH``, or a path ending in ``.log``/``.jsonl`` (Optuna's journal file)."""

    controller: str = "ampc"
    trials: int = 100
    workers: int = 1
    moves: str = "standard,random:12"
    seed: int = 1
    study: str | None = None
    storage: str = "sqlite:///runs/tune.db"
    space: tuple[Param, ...] = ()
    duration_s: float = STANDARD_DURATION_S
    plant: str = "dynamic"
    beat_paper: bool = False
    sampler: str = "tpe"
    ray: str | None = None
    base: dict[str, Any] = field(default_factory=dict)  # MPCConfig fields of the base

    def study_name(self) -> str:
        return self.study or f"mpclab-{self.controller}"

    def params(self) -> tuple[Param, ...]:
        return self.space or tuple(parse_space(DEFAULT_SPACE))

    def base_mpc(self) -> MPCConfig:
        from mpclab.core.presets import mpc_from_dict

        return mpc_from_dict(self.base) if self.base else MPCConfig()

    def identity(self) -> dict[str, Any]:
        """What must not change when a study resumes."""
        return {
            "controller": self.controller,
            "moves": self.moves,
            "seed": self.seed,
            "duration_s": self.duration_s,
            "plant": self.plant,
            "beat_paper": self.beat_paper,
            "space": {p.name: p.to_dict() for p in self.params()},
            "base": self.base,
            "objectives": list(OBJECTIVES),
        }

    def evaluator(self) -> Evaluator:
        return Evaluator(
            self.controller,
            parse_moves(self.moves, self.seed),
            self.duration_s,
            self.plant,
            self.base_mpc(),
            self.beat_paper,
        )


def open_storage(url: str) -> Any:
    """An Optuna storage from ``sqlite:///PATH`` (the folder is made), another SQLAlchemy
    URL, ``journal:PATH`` or a ``.log``/``.jsonl`` path (Optuna's journal file)."""
    import optuna
    from optuna.storages.journal import JournalFileBackend

    if url.startswith("journal:") or url.endswith((".log", ".jsonl")):
        path = Path(url.removeprefix("journal:"))
        path.parent.mkdir(parents=True, exist_ok=True)
        return optuna.storages.JournalStorage(JournalFileBackend(str(path)))
    if url.startswith("sqlite:///"):
        path = Path(url.removeprefix("sqlite:///"))
        if str(path) != ":memory:":
            path.parent.mkdir(parents=True, exist_ok=True)
        # several worker processes write at once: wait for SQLite's lock instead of failing
        return optuna.storages.RDBStorage(url, engine_kwargs={"connect_args": {"timeout": 120}})
    if "://" in url:
        return optuna.storages.RDBStorage(url)
    raise ConfigError("storage", f"expected sqlite:///PATH, journal:PATH or a URL, got {url!r}")


def make_sampler(spec: TuneSpec, stream: int = 0) -> Any:
    """The spec's sampler, seeded from the seed and ``stream`` (each worker and each resume
    draws its own numbers). TPE and NSGA-II read the constraints each trial sets
    (``Trial.set_constraint``): infeasible trials rank below every feasible one."""
    import optuna

    seed = (spec.seed * 1_000_003 + stream) % (2**31)
    if spec.sampler == "tpe":
        return optuna.samplers.TPESampler(
            seed=seed,
            multivariate=True,
            constant_liar=True,
            n_startup_trials=min(10, max(2, spec.trials // 5)),
        )
    if spec.sampler == "nsga2":
        return optuna.samplers.NSGAIISampler(seed=seed, population_size=20)
    if spec.sampler == "random":
        return optuna.samplers.RandomSampler(seed=seed)
    raise ConfigError("sampler", f"one of tpe, nsga2, random; got {spec.sampler!r}")


def create_study(spec: TuneSpec) -> Any:
    """Create the study, or load it to resume; a resumed study must have been made with the
    same controller, moves, seed, space and objectives (else ConfigError)."""
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    storage = open_storage(spec.storage)
    study = optuna.create_study(
        study_name=spec.study_name(),
        storage=storage,
        directions=["minimize"] * len(OBJECTIVES),
        load_if_exists=True,
    )
    ident = json.loads(json.dumps(spec.identity()))
    existing = study.user_attrs.get(STUDY_ATTR)
    if existing is None:
        study.set_user_attr(STUDY_ATTR, ident)
    elif existing != ident:
        diff = sorted(k for k in ident if existing.get(k) != ident.get(k))
        raise ConfigError(
            "study",
            f"{spec.study_name()!r} in {spec.storage} was made with other settings "
            f"({', '.join(diff)}); give another --study",
        )
    return study


FINISHED = ("COMPLETE", "FAIL", "PRUNED")


def finished_trials(study: Any) -> list[Any]:
    import optuna

    states = tuple(getattr(optuna.trial.TrialState, s) for s in FINISHED)
    return study.get_trials(deepcopy=False, states=states)


def _record(trial: Any, result: TrialResult, names: Sequence[str]) -> None:
    for name, value in zip(names, result.constraints, strict=True):
        trial.set_constraint(name, float(value))
    trial.set_user_attr("moves", result.moves)
    trial.set_user_attr("mpc", result.mpc)
    trial.set_user_attr("wall_s", result.wall_s)
    if result.table3 is not None:
        trial.set_user_attr("table3", result.table3)


def trial_summary(trial: Any) -> dict[str, Any]:
    """A small JSON-safe summary of a finished trial (progress lines, the page)."""
    cons = dict(trial.constraints)
    return {
        "number": trial.number,
        "state": trial.state.name,
        "values": list(trial.values) if trial.values is not None else None,
        "constraints": cons,
        "feasible": is_feasible(trial),
        "params": dict(trial.params),
        "wall_s": trial.user_attrs.get("wall_s"),
    }


def _objective(evaluator: Evaluator, space: Sequence[Param]) -> Callable[[Any], Sequence[float]]:
    def objective(trial: Any) -> Sequence[float]:
        params = suggest(trial, space)
        result = evaluator.evaluate(apply_settings(evaluator.base, params))
        _record(trial, result, evaluator.constraint_names)
        return result.objectives

    return objective


def _run_local_worker(
    spec: TuneSpec, stream: int, quota: int, report: Any, stream_is_child: bool = False
) -> None:
    """One worker: load the study, run ``quota`` trials, report each finished one (a worker
    process stops after the trial it is in when its parent goes away)."""
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    evaluator = spec.evaluator()
    study = optuna.load_study(
        study_name=spec.study_name(),
        storage=open_storage(spec.storage),
        sampler=make_sampler(spec, stream),
    )

    parent = os.getppid()

    def callback(st: Any, trial: Any) -> None:
        report(trial_summary(trial))
        if stream_is_child and os.getppid() != parent:  # the parent is gone: stop too
            st.stop()

    study.optimize(
        _objective(evaluator, spec.params()),
        n_trials=quota,
        callbacks=[callback],
        catch=TRIAL_ERRORS,
    )


#: What a configuration's run may raise that fails that configuration only (a trial, a
#: sweep's point, a validated front point), not the study
TRIAL_ERRORS = (ConfigError, ArithmeticError, np.linalg.LinAlgError)


def _worker_process(spec: TuneSpec, stream: int, quota: int, out: Any) -> None:
    try:
        _run_local_worker(spec, stream, quota, out.put, stream_is_child=True)
    except BaseException as exc:  # told to the parent, which reports it
        out.put({"error": f"{type(exc).__name__}: {exc}"})
        raise
    finally:
        out.put({"worker_done": stream})


def _ray_module() -> Any:
    try:
        return importlib.import_module("ray")
    except ImportError:
        raise ConfigError("ray", "Ray is not installed: pip install 'mpclab[ray]'") from None


class _RayEvaluator:
    """A Ray actor's state: one evaluator, built once, many configurations."""

    def __init__(self, spec: TuneSpec):
        self.evaluator = spec.evaluator()

    def evaluate(self, mpc: MPCConfig) -> TrialResult:
        return self.evaluator.evaluate(mpc)


def _ray_actors(spec: TuneSpec) -> tuple[Any, list[Any]]:
    ray = _ray_module()
    if not ray.is_initialized():
        ray.init(address=spec.ray, log_to_driver=False, configure_logging=False)
    cpus = int(ray.cluster_resources().get("CPU", 1))
    n = spec.workers if spec.workers > 1 else cpus
    actor_class = ray.remote(num_cpus=1)(_RayEvaluator)
    return ray, [actor_class.remote(spec) for _ in range(max(1, n))]


def _run_ray(spec: TuneSpec, study: Any, quota: int, report: Callable[[dict], None]) -> None:
    """Trials as Ray actor tasks, fed by the study's ask/tell; results told to the same
    storage the local workers use."""
    import optuna

    ray, actors = _ray_actors(spec)
    space = spec.params()
    base = spec.base_mpc()
    names = constraint_names(spec.beat_paper)
    pending: dict[Any, tuple[Any, Any, dict[str, Any]]] = {}
    idle = list(actors)
    asked = 0
    try:
        while asked < quota or pending:
            while idle and asked < quota:
                trial = study.ask()
                params = suggest(trial, space)
                try:
                    mpc = apply_settings(base, params)
                except ConfigError:
                    study.tell(trial, state=optuna.trial.TrialState.FAIL)
                    asked += 1
                    continue
                actor = idle.pop()
                pending[actor.evaluate.remote(mpc)] = (trial, actor, params)
                asked += 1
            if not pending:
                continue
            done, _ = ray.wait(list(pending), num_returns=1)
            for ref in done:
                trial, actor, params = pending.pop(ref)
                idle.append(actor)
                try:
                    result = ray.get(ref)
                except Exception:  # a task that raised: the trial failed, the study goes on
                    frozen = study.tell(trial, state=optuna.trial.TrialState.FAIL)
                else:
                    _record(trial, result, names)
                    frozen = study.tell(trial, list(result.objectives))
                report(trial_summary(frozen))
    finally:
        for actor in actors:
            ray.kill(actor)


@dataclass
class StudyResult:
    study: str
    storage: str
    finished: int
    ran: int
    wall_s: float


def run_study(
    spec: TuneSpec, report: Callable[[dict], None] | None = None, mp_context: str = "spawn"
) -> StudyResult:
    """Run (or resume) the study until it holds ``spec.trials`` finished trials: in this
    process (one worker), in ``spec.workers`` worker processes sharing the storage, or on
    Ray (``spec.ray``). ``report`` is called with each finished trial's summary."""
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    report = report or (lambda _s: None)
    parse_moves(spec.moves, spec.seed)  # a bad suite is refused before the study is made
    study = create_study(spec)
    done = len(finished_trials(study))
    remaining = max(0, spec.trials - done)
    wall0 = time.perf_counter()
    if remaining and spec.ray:
        study.sampler = make_sampler(spec, stream=done)
        _run_ray(spec, study, remaining, report)
    elif remaining and spec.workers <= 1:
        _run_local_worker(spec, done, remaining, report)
    elif remaining:
        ctx: Any = multiprocessing.get_context(mp_context)
        out = ctx.Queue()
        n = min(spec.workers, remaining)
        quotas = [remaining // n + (1 if i < remaining % n else 0) for i in range(n)]
        procs = [
            ctx.Process(
                target=_worker_process,
                args=(spec, done * 100 + i, quotas[i], out),
                name=f"mpclab-tune-{i}",
                daemon=True,
            )
            for i in range(n)
        ]
        for p in procs:
            p.start()
        errors: list[str] = []
        try:
            alive = n
            while alive:
                try:
                    msg = out.get(timeout=1.0)
                except queue_module.Empty:
                    if not any(p.is_alive() for p in procs):
                        break
                    continue
                if "worker_done" in msg:
                    alive -= 1
                elif "error" in msg:
                    errors.append(msg["error"])
                else:
                    report(msg)
        finally:
            for p in procs:
                p.join(timeout=5.0)
                if p.is_alive():
                    p.terminate()
                    p.join()
        errors += [f"exit code {p.exitcode}" for p in procs if p.exitcode not in (0, None)]
        if errors:
            raise RuntimeError(f"a tuning worker failed: {errors[0]}")
    finished = len(finished_trials(study))
    return StudyResult(
        spec.study_name(), spec.storage, finished, finished - done, time.perf_counter() - wall0
    )


# --------------------------------------------------------------------------- the front
def _complete(study: Any) -> list[Any]:
    import optuna

    return study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.COMPLETE,))


def is_feasible(trial: Any) -> bool:
    """Complete, with every constraint it set holding (<= 0)."""
    cons = trial.constraints
    return bool(trial.values is not None and cons and all(c <= 0 for c in cons.values()))


def pareto_front(trials: Sequence[Any]) -> list[Any]:
    """The non-dominated trials among ``trials`` (all objectives minimised)."""
    if not trials:
        return []
    values = np.array([t.values for t in trials], float).reshape(len(trials), -1)
    front = []
    for i, v in enumerate(values):
        dominated = np.any(np.all(values <= v, axis=1) & np.any(values < v, axis=1))
        if not dominated:
            front.append(trials[i])
    return front


def feasible_front(study_or_trials: Any) -> list[Any]:
    """The Pareto front of a study's (or a list's) feasible complete trials."""
    trials = study_or_trials if isinstance(study_or_trials, list) else _complete(study_or_trials)
    return pareto_front([t for t in trials if is_feasible(t)])


def pick_trial(study_or_trials: Any, rule: str = "knee") -> Any | None:
    """The trial a preset is written from: among the feasible trials' Pareto front, scale
    each objective to [0, 1] over the front and take the point nearest the ideal (0, ...)
    ("knee", the compromise rule), or the one lowest in a named objective (ties: knee).
    None when no trial is feasible."""
    front = feasible_front(study_or_trials)
    if not front:
        return None
    v = np.array([t.values for t in front], float)
    lo, hi = v.min(axis=0), v.max(axis=0)
    scaled = (v - lo) / np.where(hi > lo, hi - lo, 1.0)
    dist = np.linalg.norm(scaled, axis=1)
    if rule == "knee":
        key = list(dist)
    elif rule in OBJECTIVES:
        j = OBJECTIVES.index(rule)
        key = list(v[:, j] + 1e-12 * dist)
    else:
        raise ConfigError("pick", f"knee or one of {OBJECTIVES}; got {rule!r}")
    order = sorted(range(len(front)), key=lambda i: (key[i], front[i].number))
    return front[order[0]]


#: A validated pick keeps the base's final errors: its mean over the validation moves is at
#: most this much above the base configuration's [mm] (the held-out claim's tolerance)
VALIDATION_FINAL_ERROR_TOL_MM = 0.05


def validation_moves(spec: TuneSpec, moves: str) -> list[Move]:
    """The suite ``moves`` (:func:`parse_moves`, drawn from ``spec.seed`` where it names no
    seed), refused (ConfigError "validate") when it shares a move with the study's suite:
    validation moves are moves the study never tuned on."""
    try:
        suite = parse_moves(moves, spec.seed)
    except ConfigError as exc:
        raise ConfigError("validate", exc.message) from None
    tuned_on = {m.name for m in parse_moves(spec.moves, spec.seed)}
    shared = sorted({m.name for m in suite} & tuned_on)
    if shared:
        raise ConfigError(
            "validate",
            f"{moves} shares {len(shared)} moves with the study's suite {spec.moves} (e.g. "
            f"{shared[0]}): validate on moves it never tuned on (random:N@SEED, another seed)",
        )
    return suite


def validate_front(
    spec: TuneSpec,
    study_or_trials: Any,
    moves: str,
    report: Callable[[int, int, dict], None] | None = None,
) -> list[dict[str, Any]]:
    """The feasible front's trials, and the base configuration, each run over ``moves``
    (:func:`validation_moves`) on ``spec``'s workers or Ray, each trial's settings applied
    to the base as its study did: :func:`run_points`' rows, each with its ``trial`` number
    (None: the base), the base's row last."""
    validation_moves(spec, moves)
    front = sorted(feasible_front(study_or_trials), key=lambda t: t.number)
    names = [p.name for p in spec.params()]
    for t in front:
        if set(t.params) != set(names):
            raise ConfigError(
                "space", f"trial {t.number} has the settings {sorted(t.params)}, not {names}"
            )
    points = [{name: t.params[name] for name in names} for t in front]  # suggest's order
    rows = run_points(replace(spec, moves=moves, beat_paper=False), [*points, {}], report)
    for row, trial in zip(rows, [*front, None], strict=True):
        row["trial"] = None if trial is None else trial.number
    if "error" in rows[-1]:
        raise ConfigError("validate", f"the base configuration failed: {rows[-1]['error']}")
    return rows


def validation_figures(row: dict[str, Any]) -> dict[str, float]:
    """What a preset's provenance keeps of a validation row: the means, the worst bounds
    and the share of the moves not completed."""
    return {**{k: row[k] for k in MEAN_FIGURES}, "not_completed": row["completed"]}


def pick_validated(rows: Sequence[dict[str, Any]]) -> dict[str, Any] | None:
    """The row of :func:`validate_front` a "validation" pick takes: among the front's rows
    that completed as many validation moves as the base, held the hard bounds (MV, MV rate,
    joint ranges) on every one and kept the mean final error within
    VALIDATION_FINAL_ERROR_TOL_MM of the base's, the lowest mean overshoot along the move
    (ties: the lower trial number). None when none did."""
    base = rows[-1]
    ok = [
        r
        for r in rows[:-1]
        if "error" not in r
        and r["completed"] <= base["completed"]  # the share of the moves not completed
        and r["hard_bounds_excess"] <= 0
        and r["mean_final_error_mm"] <= base["mean_final_error_mm"] + VALIDATION_FINAL_ERROR_TOL_MM
    ]
    return min(ok, key=lambda r: (r["mean_overshoot_pct"], r["trial"])) if ok else None


def study_snapshot(storage: str, study: str) -> dict[str, Any]:
    """What the page draws: every finished trial's summary, the feasible front, the picked
    trial's number and the study's settings (read from the storage; safe while it runs)."""
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    st = optuna.load_study(study_name=study, storage=open_storage(storage))
    trials = finished_trials(st)
    complete = [t for t in trials if t.values is not None]
    front = feasible_front(complete)
    picked = pick_trial(complete)
    return {
        "study": study,
        "settings": st.user_attrs.get(STUDY_ATTR),
        "objectives": list(OBJECTIVES),
        "finished": len(trials),
        "trials": [trial_summary(t) for t in trials],
        "front": [t.number for t in front],
        "picked": picked.number if picked is not None else None,
    }


def _value_of(trial: Any, j: int) -> float:
    return float(trial.values[j])


def importances(study: Any) -> dict[str, dict[str, float]]:
    """Parameter importances per objective (optuna.importance, PED-ANOVA: fast, and
    meaningful from a few dozen trials), over the complete trials."""
    import optuna

    trials = _complete(study)
    out: dict[str, dict[str, float]] = {}
    if len(trials) < 4:
        return out
    evaluator = optuna.importance.PedAnovaImportanceEvaluator()
    for j, name in enumerate(OBJECTIVES):
        try:
            with warnings.catch_warnings():  # its note that low values are the goal: they are
                warnings.simplefilter("ignore", UserWarning)
                out[name] = optuna.importance.get_param_importances(
                    study, evaluator=evaluator, target=functools.partial(_value_of, j=j)
                )
        except (RuntimeError, ValueError, ZeroDivisionError):
            continue
    return out


# ----------------------------------------------------------------------------- outputs
def pick_description(rule: str = "knee") -> str:
    """How :func:`pick_trial` (or :func:`pick_validated`) chose, in words (a preset's
    provenance)."""
    if rule == "knee":
        return "knee: the feasible front's point nearest the ideal, objectives scaled to [0, 1]"
    if rule == "validation":
        return (
            "validation: of the feasible front, run on moves the study never tuned on "
            "(provenance.validation), the point lowest in mean overshoot along the move among "
            "those completing as many moves as the base configuration, holding the hard "
            "bounds on every move, with a mean final error within "
            f"{VALIDATION_FINAL_ERROR_TOL_MM} mm of the base's"
        )
    return f"{rule}: the feasible front's point lowest in {rule} (ties: the knee)"


def trial_preset(
    trial: Any, spec: TuneSpec, command: str = "", pick: str = "knee"
) -> dict[str, Any]:
    """A preset file's object from a trial (its MPCConfig fields and provenance; ``pick``:
    the rule that chose it, :func:`pick_trial`'s)."""
    import optuna
    from mpclab.core.presets import mpc_from_dict, preset_dict

    mpc = mpc_from_dict(trial.user_attrs["mpc"])
    provenance = {
        "study": spec.study_name(),
        "storage": spec.storage,
        "trial": trial.number,
        "objectives": dict(zip(OBJECTIVES, trial.values, strict=True)),
        "constraints": dict(trial.constraints),
        "params": dict(trial.params),
        "moves": spec.moves,
        "seed": spec.seed,
        "duration_s": spec.duration_s,
        "plant": spec.plant,
        "pick": pick_description(pick),
        "command": command,
        "optuna": optuna.__version__,
    }
    if trial.user_attrs.get("table3"):
        provenance["table3"] = trial.user_attrs["table3"]
    return preset_dict(mpc, spec.controller, provenance)


def trials_csv(study: Any) -> str:
    """Every finished trial as CSV: number, state, feasibility, objectives, constraints, the
    standard scenario's Table 3 figures (when in the suite), parameters, wall time."""
    trials = finished_trials(study)
    names = sorted({k for t in trials for k in t.params})
    buf = io.StringIO()
    w = csv.writer(buf)
    t3 = [
        f"table3_{c}_{k}" for c in "xyz" for k in ("overshoot_pct", "rise_time_s", "accuracy_pct")
    ]
    w.writerow(
        [
            "number",
            "state",
            "feasible",
            *OBJECTIVES,
            "bounds",
            "completed",
            "paper_table3",
            *t3,
            *names,
            "wall_s",
        ]
    )
    for t in trials:
        values = list(t.values) if t.values is not None else [""] * len(OBJECTIVES)
        c = t.constraints
        cons = [c.get(n, "") for n in (*CONSTRAINTS, PAPER_CONSTRAINT)]
        table3 = t.user_attrs.get("table3")
        t3v = [table3[c][k] if table3 else "" for c in "xyz" for k in T3_KEYS]
        w.writerow(
            [t.number, t.state.name, is_feasible(t), *values, *cons[:3]]
            + t3v
            + [t.params.get(n, "") for n in names]
            + [t.user_attrs.get("wall_s", "")]
        )
    return buf.getvalue()


def study_html(
    study: Any,
    title: str = "MPC Lab tuning study",
    picked: Any | None = None,
    pick: str = "knee",
) -> str:
    """A self-contained page (Plotly.js inlined): the Pareto front (overshoot against rise
    time, the colour the RMSE; infeasible trials grey), every pair of objectives, and the
    parameter importances per objective. ``picked``: the trial the preset was made of, by
    the rule ``pick`` (default: the knee of the front, what :func:`pick_trial` gives)."""
    import html

    import plotly.graph_objects as go

    trials = _complete(study)
    feas = [t for t in trials if is_feasible(t)]
    infeas = [t for t in trials if not is_feasible(t)]
    front = pareto_front(feas) if feas else []
    if picked is None and pick in ("knee", *OBJECTIVES):
        picked = pick_trial(trials, pick)

    def hover(t: Any) -> str:
        vals = ", ".join(f"{k}={v:.4g}" for k, v in zip(OBJECTIVES, t.values, strict=True))
        ps = "<br>".join(
            f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in t.params.items()
        )
        return f"trial {t.number}<br>{vals}<br>{ps}"

    scatter = go.Figure()
    if infeas:
        scatter.add_trace(
            go.Scatter(
                x=[t.values[1] for t in infeas],
                y=[t.values[0] for t in infeas],
                mode="markers",
                name="infeasible",
                marker={"color": "#bbbbbb", "symbol": "x"},
                text=[hover(t) for t in infeas],
                hoverinfo="text",
            )
        )
    if feas:
        scatter.add_trace(
            go.Scatter(
                x=[t.values[1] for t in feas],
                y=[t.values[0] for t in feas],
                mode="markers",
                name="feasible",
                marker={
                    "color": [t.values[2] for t in feas],
                    "colorscale": "Viridis",
                    "colorbar": {"title": "RMSE / move"},
                    "size": [12 if t in front else 7 for t in feas],
                    "line": {"width": [2 if t in front else 0 for t in feas], "color": "black"},
                },
                text=[hover(t) for t in feas],
                hoverinfo="text",
            )
        )
    if picked is not None:
        scatter.add_trace(
            go.Scatter(
                x=[picked.values[1]],
                y=[picked.values[0]],
                mode="markers",
                name=f"picked (trial {picked.number}, by {pick})",
                marker={"symbol": "star", "size": 18, "color": "#d62728"},
            )
        )
    scatter.update_layout(
        title="Pareto front: overshoot against rise time (outlined: the feasible front)",
        xaxis_title=OBJECTIVE_LABELS["rise_time_s"],
        yaxis_title=OBJECTIVE_LABELS["overshoot_pct"],
        height=550,
    )
    figs = [scatter]
    if feas:
        splom = go.Figure(
            go.Splom(
                dimensions=[
                    {"label": k, "values": [t.values[j] for t in feas]}
                    for j, k in enumerate(OBJECTIVES)
                ],
                text=[f"trial {t.number}" for t in feas],
                marker={"size": 5, "color": ["#d62728" if t in front else "#1f77b4" for t in feas]},
                diagonal_visible=False,
            )
        )
        splom.update_layout(
            title="Every pair of objectives (feasible trials; red: front)", height=700
        )
        figs.append(splom)
    imp = importances(study)
    if imp:
        bars = go.Figure()
        params = sorted({p for d in imp.values() for p in d})
        for name, d in imp.items():
            bars.add_trace(go.Bar(name=name, x=params, y=[d.get(p, 0.0) for p in params]))
        bars.update_layout(
            barmode="group", title="Parameter importances (PED-ANOVA) per objective", height=450
        )
        figs.append(bars)
    parts = [f.to_html(full_html=False, include_plotlyjs=(i == 0)) for i, f in enumerate(figs)]
    rows = "".join(
        f"<tr><td>{t.number}</td>"
        + "".join(f"<td>{v:.4g}</td>" for v in t.values)
        + f"<td>{'picked' if picked is not None and t.number == picked.number else ''}</td></tr>"
        for t in sorted(front, key=lambda t: t.values[0])
    )
    table = (
        "<table><tr><th>trial</th>"
        + "".join(f"<th>{html.escape(k)}</th>" for k in OBJECTIVES)
        + "<th></th></tr>"
        + rows
        + "</table>"
    )
    settings = html.escape(json.dumps(study.user_attrs.get(STUDY_ATTR), indent=1))
    style = (
        "body{font-family:system-ui,sans-serif;margin:2em;max-width:1300px}"
        "table{border-collapse:collapse}td,th{border:1px solid #ccc;padding:3px 8px;"
        "text-align:right}pre{background:#f7f7f7;padding:0.5em}"
    )
    return (
        f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>"
        f"<style>{style}</style></head><body><h1>{html.escape(title)}</h1>"
        f"<p>Study {html.escape(study.study_name)}: {len(trials)} complete trials, "
        f"{len(feas)} feasible, {len(front)} on the front.</p>"
        + "".join(parts)
        + "<h2>The feasible front</h2>"
        + table
        + f"<details><summary>Study settings</summary><pre>{settings}</pre></details>"
        + "</body></html>"
    )


def load_study(spec: TuneSpec) -> Any:
    import optuna

    return optuna.load_study(study_name=spec.study_name(), storage=open_storage(spec.storage))


# ------------------------------------------------------------------------------- sweep
@dataclass(frozen=True)
class Axis:
    """One swept setting and its values."""

    name: str
    values: tuple[Any, ...]


def parse_axis(text: str) -> Axis:
    """``name=low:high:count[:log]`` (evenly or log spaced, rounded for the integer
    settings) or ``name=v1,v2,...``."""
    name, sep, rhs = text.partition("=")
    name = name.strip()
    if not sep or not rhs:
        raise ConfigError("set", f"expected name=low:high:count[:log] or name=a,b,c; got {text!r}")
    fieldname, _ = setting_target(name)
    integer = fieldname in ("prediction_horizon", "control_horizon", "nmpc_max_iterations")
    values: list[Any]
    if ":" in rhs:
        parts = rhs.split(":")
        if len(parts) not in (3, 4) or (len(parts) == 4 and parts[3] != "log"):
            raise ConfigError(name, f"expected low:high:count[:log], got {rhs!r}")
        try:
            low, high, count = float(parts[0]), float(parts[1]), int(parts[2])
        except ValueError:
            raise ConfigError(name, f"expected numbers low:high:count, got {rhs!r}") from None
        log = len(parts) == 4
        if not (math.isfinite(low) and math.isfinite(high)) or count < 1 or count > 200:
            raise ConfigError(name, "needs finite bounds and 1 <= count <= 200")
        if log and min(low, high) <= 0:
            raise ConfigError(name, "a log scale needs positive bounds")
        grid = np.geomspace(low, high, count) if log else np.linspace(low, high, count)
        values = [round(float(v)) for v in grid] if integer else [float(v) for v in grid]
    else:
        raw = [v.strip() for v in rhs.split(",") if v.strip()]
        if fieldname in ("qp_solver", "nmpc_method", "orientation_error"):
            values = raw
        else:
            try:
                values = [int(v) if integer else float(v) for v in raw]
            except ValueError:
                raise ConfigError(name, f"expected numbers, got {rhs!r}") from None
    unique = list(dict.fromkeys(values))
    if not unique:
        raise ConfigError(name, "no values")
    return Axis(name, tuple(unique))


@dataclass(frozen=True)
class SweepSpec:
    controller: str = "ampc"
    axes: tuple[Axis, ...] = ()
    moves: str = "standard"
    seed: int = 1
    workers: int = 1
    duration_s: float = STANDARD_DURATION_S
    plant: str = "dynamic"
    ray: str | None = None
    base: dict[str, Any] = field(default_factory=dict)

    def points(self) -> list[dict[str, Any]]:
        if not 1 <= len(self.axes) <= 2:
            raise ConfigError("set", "a sweep takes one or two --set")
        if len(self.axes) == 1:
            return [{self.axes[0].name: v} for v in self.axes[0].values]
        a, b = self.axes
        return [{a.name: va, b.name: vb} for va in a.values for vb in b.values]

    def tune_spec(self) -> TuneSpec:
        return TuneSpec(
            controller=self.controller,
            moves=self.moves,
            seed=self.seed,
            duration_s=self.duration_s,
            plant=self.plant,
            base=self.base,
            workers=self.workers,
            ray=self.ray,
        )


_SWEEP_EVALUATOR: Evaluator | None = None


def _sweep_init(spec: TuneSpec) -> None:
    global _SWEEP_EVALUATOR
    _SWEEP_EVALUATOR = spec.evaluator()


def _sweep_point(args: tuple[int, dict[str, Any]]) -> tuple[int, dict[str, Any]]:
    index, point = args
    assert _SWEEP_EVALUATOR is not None
    return index, _evaluate_point(_SWEEP_EVALUATOR, point)


def _evaluate_point(evaluator: Evaluator, point: dict[str, Any]) -> dict[str, Any]:
    try:
        return _sweep_row(point, evaluator.evaluate(apply_settings(evaluator.base, point)))
    except TRIAL_ERRORS as exc:
        return {**point, "error": f"{type(exc).__name__}: {exc}"}


def _sweep_row(point: dict[str, Any], r: TrialResult) -> dict[str, Any]:
    row: dict[str, Any] = dict(point)
    row.update(dict(zip(OBJECTIVES, r.objectives, strict=True)))
    row["bounds"], row["completed"] = r.constraints[0], r.constraints[1]
    row["feasible"] = r.feasible
    summary = held_out_summary(r)
    for key in MEAN_FIGURES:
        row[key] = summary[key]
    if r.table3:
        for c in "xyz":
            for k in T3_KEYS:
                row[f"table3_{c}_{k}"] = r.table3[c][k]
    row["wall_s"] = r.wall_s
    return row


def run_sweep(
    spec: SweepSpec, report: Callable[[int, int, dict], None] | None = None
) -> list[dict[str, Any]]:
    """Every grid point's figures (rows in grid order), :func:`run_points`."""
    points = spec.points()
    for p in points:  # every point's settings are valid before anything runs
        setting_target(next(iter(p)))
    return run_points(spec.tune_spec(), points, report)


def run_points(
    tspec: TuneSpec,
    points: Sequence[dict[str, Any]],
    report: Callable[[int, int, dict], None] | None = None,
) -> list[dict[str, Any]]:
    """Each point's figures (:func:`apply_settings` on ``tspec``'s base, run over its
    moves; rows in the points' order), on this process, ``workers`` processes (each builds
    its evaluator once) or Ray actors."""
    points = list(points)
    rows: list[dict[str, Any] | None] = [None] * len(points)
    report = report or (lambda _i, _n, _r: None)
    n_done = 0

    def take(i: int, row: dict[str, Any]) -> None:
        nonlocal n_done
        rows[i] = row
        n_done += 1
        report(n_done, len(points), row)

    if tspec.ray:
        ray, actors = _ray_actors(tspec)
        base = tspec.base_mpc()
        try:
            pending: dict[Any, tuple[int, Any]] = {}
            todo = list(enumerate(points))
            idle = list(actors)
            while todo or pending:
                while idle and todo:
                    i, point = todo.pop(0)
                    try:
                        mpc = apply_settings(base, point)
                    except ConfigError as exc:
                        take(i, {**point, "error": str(exc)})
                        continue
                    actor = idle.pop()
                    pending[actor.evaluate.remote(mpc)] = (i, actor)
                if not pending:
                    continue
                done, _ = ray.wait(list(pending), num_returns=1)
                for ref in done:
                    i, actor = pending.pop(ref)
                    idle.append(actor)
                    try:  # Ray's task error is also an instance of its cause's class
                        take(i, _sweep_row(points[i], ray.get(ref)))
                    except TRIAL_ERRORS as exc:
                        take(i, {**points[i], "error": f"{type(exc).__name__}: {exc}"})
        finally:
            for actor in actors:
                ray.kill(actor)
    elif tspec.workers <= 1:
        evaluator = tspec.evaluator()
        for i, point in enumerate(points):
            take(i, _evaluate_point(evaluator, point))
    else:
        ctx = multiprocessing.get_context("spawn")
        with ctx.Pool(min(tspec.workers, len(points)), _sweep_init, (tspec,)) as pool:
            for i, row in pool.imap_unordered(_sweep_point, list(enumerate(points))):
                take(i, row)
    return [r for r in rows if r is not None]


def sweep_csv(rows: Sequence[dict[str, Any]]) -> str:
    keys: list[str] = []
    for r in rows:
        keys += [k for k in r if k not in keys]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=keys)
    w.writeheader()
    for r in rows:
        w.writerow(r)
    return buf.getvalue()


#: The suite's means and worst bounds a sweep row (and a validation) carries beside the
#: objectives (:func:`held_out_summary`'s)
MEAN_FIGURES = (
    "mean_overshoot_pct",
    "mean_final_error_mm",
    "hard_bounds_excess",
    "output_bounds_excess",
)
SWEEP_FIGURES = (
    *OBJECTIVES,
    "bounds",
    "completed",
    "mean_overshoot_pct",
    "mean_final_error_mm",
    *(f"table3_{c}_{k}" for c in "xyz" for k in ("overshoot_pct", "rise_time_s", "accuracy_pct")),
)


def sweep_html(spec: SweepSpec, rows: Sequence[dict[str, Any]], title: str = "") -> str:
    """Lines (one setting) or heatmaps (two) of every figure, Plotly.js inlined."""
    import html

    import plotly.graph_objects as go

    figures = [f for f in SWEEP_FIGURES if any(f in r and r[f] is not None for r in rows)]
    parts = []
    for k, fig_name in enumerate(figures):
        if len(spec.axes) == 1:
            a = spec.axes[0]
            fig = go.Figure(
                go.Scatter(
                    x=[r[a.name] for r in rows],
                    y=[r.get(fig_name) for r in rows],
                    mode="lines+markers",
                )
            )
            fig.update_layout(xaxis_title=a.name, yaxis_title=fig_name)
            if a.values and all(isinstance(v, (int, float)) for v in a.values):
                vals = [float(v) for v in a.values]
                if min(vals) > 0 and max(vals) / min(vals) > 20:
                    fig.update_xaxes(type="log")
        else:
            a, b = spec.axes
            grid = {(r[a.name], r[b.name]): r.get(fig_name) for r in rows}
            z = [[grid.get((va, vb)) for va in a.values] for vb in b.values]
            fig = go.Figure(
                go.Heatmap(
                    x=[str(v) for v in a.values],
                    y=[str(v) for v in b.values],
                    z=z,
                    colorscale="Viridis",
                    colorbar={"title": fig_name},
                )
            )
            fig.update_layout(xaxis_title=a.name, yaxis_title=b.name)
        fig.update_layout(title=OBJECTIVE_LABELS.get(fig_name, fig_name), height=420)
        parts.append(fig.to_html(full_html=False, include_plotlyjs=(k == 0)))
    title = title or f"MPC Lab sweep: {spec.controller.upper()} over " + " x ".join(
        a.name for a in spec.axes
    )
    return (
        f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>"
        "<style>body{font-family:system-ui,sans-serif;margin:2em;max-width:1300px}</style>"
        f"</head><body><h1>{html.escape(title)}</h1><p>Moves: {html.escape(spec.moves)} "
        f"(seed {spec.seed}), {spec.duration_s:g} s each, {html.escape(spec.plant)} plant.</p>"
        + "".join(parts)
        + "</body></html>"
    )


# ------------------------------------------------------------------- the page's handle
def _study_process(spec: TuneSpec, out: Any) -> None:
    try:
        result = run_study(spec, report=out.put)
        out.put({"finished": asdict(result)})
    except BaseException as exc:
        out.put({"error": f"{type(exc).__name__}: {exc}"})
        raise


class StudyHandle:
    """A study running in its own worker process (never the caller's thread): poll it for
    finished trials, read its front from the storage, stop it."""

    def __init__(self, spec: TuneSpec, mp_context: str = "spawn"):
        ctx: Any = multiprocessing.get_context(mp_context)
        self.spec = spec
        self._queue = ctx.Queue()
        self.trials: list[dict[str, Any]] = []
        self.result: dict[str, Any] | None = None
        self.error: str | None = None
        self.process = ctx.Process(
            target=_study_process, args=(spec, self._queue), name="mpclab-study", daemon=True
        )
        self.process.start()

    def poll(self) -> list[dict[str, Any]]:
        """The trial summaries that finished since the last poll (never blocks)."""
        new = []
        while True:
            try:
                msg = self._queue.get_nowait()
            except queue_module.Empty:
                break
            if "finished" in msg:
                self.result = msg["finished"]
            elif "error" in msg:
                self.error = msg["error"]
            else:
                new.append(msg)
        self.trials += new
        return new

    def progress(self) -> dict[str, Any]:
        """{ran, budget, running, error, best_feasible}: trials finished by this run out of
        what it had left to run (the study's total is ``spec.trials``)."""
        self.poll()
        feasible = [t for t in self.trials if t["feasible"]]
        return {
            "ran": len(self.trials),
            "target": self.spec.trials,
            "running": self.process.is_alive(),
            "done": self.result is not None,
            "error": self.error,
            "feasible": len(feasible),
        }

    def snapshot(self) -> dict[str, Any]:
        """:func:`study_snapshot` of this study (reads the storage)."""
        return study_snapshot(self.spec.storage, self.spec.study_name())

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop the study's process (its finished trials stay in the storage)."""
        if self.process.is_alive():
            self.process.terminate()
        self.process.join(timeout_s)

    def join(self, timeout_s: float | None = None) -> None:
        self.process.join(timeout_s)
        self.poll()


def start_study(spec: TuneSpec) -> StudyHandle:
    """Run ``spec`` in a new worker process (the page's Tune panel): returns at once."""
    create_study(spec)  # a mismatching resume is refused here, in the caller
    return StudyHandle(spec)


# ---------------------------------------------------------------------------- the claim
def compare_configs(
    controller: str, configs: dict[str, MPCConfig], moves: Sequence[Move], **kw: Any
) -> dict[str, TrialResult]:
    """Each configuration over the same moves (one evaluator)."""
    ev = Evaluator(controller, moves, **kw)
    return {label: ev.evaluate(mpc) for label, mpc in configs.items()}


def held_out_summary(result: TrialResult) -> dict[str, float]:
    """Means over a suite: overshoot along the move [%], final position error [mm], final
    orientation error [deg]; the worst bound excess (> 0: broken) of every bound, of the
    hard ones (MV [rad/s], MV rate [rad/s an interval], joint ranges [rad]) and of the soft
    output box [m]; the moves completed."""
    m = result.moves
    return {
        "mean_overshoot_pct": float(np.mean([x["overshoot_pct"] for x in m])),
        "max_overshoot_pct": float(np.max([x["overshoot_pct"] for x in m])),
        "mean_final_error_mm": float(np.mean([x["final_error_mm"] for x in m])),
        "max_final_error_mm": float(np.max([x["final_error_mm"] for x in m])),
        "max_orientation_error_deg": float(np.max([x["orientation_error_deg"] for x in m])),
        "bounds_excess": float(np.max([x["bounds_excess"] for x in m])),
        "hard_bounds_excess": float(np.max([x["hard_bounds_excess"] for x in m])),
        "output_bounds_excess": float(np.max([x["output_bounds_excess"] for x in m])),
        "completed": float(sum(1 for x in m if x["completed"])),
        "moves": float(len(m)),
    }


def iter_progress_lines(summary: dict[str, Any]) -> Iterator[str]:
    """The line a trial prints under --quiet."""
    v = summary.get("values")
    if v is None:
        yield f"trial {summary['number']}: {summary['state'].lower()}"
        return
    text = (
        f"trial {summary['number']}: overshoot {v[0]:.3f} %  rise {v[1]:.3f} s  "
        f"rmse/move {v[2]:.4f}  p99 {v[3] * 1e6:.0f} us  "
        f"{'feasible' if summary['feasible'] else 'infeasible'}"
    )
    if summary.get("wall_s") is not None:
        text += f"  ({summary['wall_s']:.2f} s)"
    yield text


def stdout_is_tty() -> bool:
    return sys.stderr.isatty() and os.environ.get("TERM") != "dumb"
