"""Find the joint-speed PID gain ranges by measurement (issue 12, item 4): core's PID_LIMITS.

    .venv/bin/python scripts/pid_sweep.py              # sweeps, box search, box check
    .venv/bin/python scripts/pid_sweep.py --check      # only check core's PID_LIMITS box
    .venv/bin/python scripts/pid_sweep.py --jobs 1     # one process (default: 2)
    .venv/bin/python scripts/pid_sweep.py --ranges-from sweep.json  # steps 2-3 from a --json

Every run is the closed loop of :class:`core.simulation.Simulation` (AMPC or NMPC at their
defaults over the dynamic plant: rigid-body dynamics and the six PID speed loops at 1 kHz)
on one of the test moves (``MOVES``, 3-4 s each): the standard scenario; the arm unfolding
from its most folded pose (joint 1's inertia 0.054 kg m^2 there); a small move held folded
(0.066 kg m^2 all along: the least the MPC's workspace, z <= 0.85 m, allows); a fast 90 deg
base turn (joint 1 at its speed limit); a 60 deg base turn with the arm stretched out
(0.8 kg m^2); a wrist turn. A run is classified (:func:`classify`):

* ``diverging``: a state that is not a number, a hard stop hit, a joint's torque at its limit
  more than half of the run, or :func:`core.metrics.stability` over the last 2 s says
  diverging or saturated;
* ``oscillating``: :func:`core.metrics.stability` says the joint speeds oscillate over the
  last 2 s;
* ``sluggish``: neither, but the final error is not within 1 mm (and 0.1 deg) of what the
  same controller reaches on the ideal plant, whose joints follow its commands exactly. That
  is "< 1 mm" on every move but the folded hold, where the MPC itself is slow (it ends
  2.8 mm short on any plant);
* ``stable`` otherwise: stable and tracking.

1. **Sweeps**: each gain (kp, ki, kd) of each joint alone, the others at the defaults, over
   0 and a log grid in half decades up to the API schema's old maximum (1e5, 1e6, 1e3), the
   edges refined by one geometric bisection. A value is stable when all its runs (2
   controllers x 6 moves) are; a joint's measured range is the stable interval around its
   default.
2. **Box search**: the measured ranges pulled in by ``PULL`` (a margin for poses and moves
   not tried). All joints at once then (they are coupled, joints 2 and 3 most: each alone
   is stable at its bound, all at once are not) and each bound geometrically between the
   default and its pulled-in value: kp at ``KP_SHARE`` of the way (the bounds trade off: a
   lower kp leaves less room for ki, a higher kp less for kd); ki's top at the largest
   fraction (3 bisections) for which both kp ends with it are stable; kd's top likewise
   (from ``KD_FLOOR``), at the 4 corners of kp and ki, and below the explicit 1 kHz loop's
   limit kp dt / M + 2 kd / M < 2 at the smallest inertia each joint reaches (a reset can
   start the arm there). The lower ends of ki and kd are their measured ones (0).
3. **Check**: every move and both controllers at the defaults, the 8 uniform corners (each
   gain at its bound on all joints at once), the 48 corners of one joint at a time,
   ``--vertices`` random corners of the whole 18-dimensional box and ``--interior`` random
   inner points (log-uniform, seeded): 105 points, 1260 runs. All must be stable. If some
   are not, the bounds they blame (:func:`pull_failures`) are pulled in by ``PULL`` and the
   box checked again (at most ``--rounds``).

Bounds are rounded to two significant digits toward the default; the defaults stay inside.
Prints the sweeps' classification counts, the measured ranges, the box as a ``PID_LIMITS``
table and the check's counts, and whether core's ``PID_LIMITS`` equals it. Exit status 0
when the box checked is all stable. ``--json FILE`` writes the figures.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections import Counter
from concurrent.futures import ProcessPoolExecutor
from types import SimpleNamespace

import numpy as np
from mpclab.core.metrics import orientation_metrics, stability
from mpclab.core.plant import PID_LIMITS, PIDGains
from mpclab.core.robot import Robot
from mpclab.core.simulation import (
    STANDARD_START_DEG,
    STANDARD_TARGET,
    Simulation,
    SimulationConfig,
)

GAINS = ("kp", "ki", "kd")
UNITS = {"kp": "N m s/rad", "ki": "N m/rad", "kd": "N m s^2/rad"}
CONTROLLERS = ("ampc", "nmpc")
#: The sweeps' grids: 0, then half decades 10^(k/2) from 10^lo to the schema's old maximum.
GRID_DECADES = {"kp": (-3, 5), "ki": (0, 6), "kd": (-5, 3)}
REFINE_STEPS = 1  # geometric bisections of each measured edge
SEARCH_STEPS = 3  # bisections of each bound's fraction in the box search
KP_SHARE = 0.5  # kp's range in the box: this fraction of its measured one (log)
KD_FLOOR = 1e-5  # the smallest kd top the box search tries (below: kd stays 0)
PULL = 1.3  # the factor by which measured bounds are pulled in toward the defaults
TRACK_MM, TRACK_DEG = 1.0, 0.1  # tracking: within these of the ideal plant's final errors
SATURATED_RUN_FRACTION = 0.5
WINDOW_S = 2.0
CLASSES = ("stable", "sluggish", "oscillating", "diverging")

ROBOT = Robot()


def _move(start_deg, target_deg=None, offset=(0, 0, 0, 0, 0, 0)):
    start = np.radians(start_deg)
    target = ROBOT.pose(np.radians(start_deg if target_deg is None else target_deg))
    return start, target + np.asarray(offset, float)


#: name -> (start joints [rad], target pose, duration [s]). With the default gains each
#: keeps >= 15 deg from every hard stop and ends within 0.1 mm of its target (the folded
#: hold: 2.8 mm, as on the ideal plant).
MOVES = {
    "standard": (np.radians(STANDARD_START_DEG), np.array(STANDARD_TARGET), 3.0),
    "unfold": (*_move([0, 10, -90, 0, 30, 0], [30, 0, 0, 0, 90, 0]), 4.0),
    "folded_hold": (*_move([0, 2, -64, 0, 99, 0], offset=[0, 0.03, 0, 0, 0, 0]), 3.0),
    "base_turn": (*_move([0, 20, 0, 0, 60, 0], [90, 20, 0, 0, 60, 0]), 3.0),
    "extended_turn": (*_move([0, 60, -20, 0, 50, 0], [60, 60, -20, 0, 50, 0]), 3.5),
    "wrist_turn": (*_move(STANDARD_START_DEG, [0, 0, 0, 30, 70, 60]), 3.0),
}


def grid(name: str) -> list[float]:
    lo, hi = GRID_DECADES[name]
    return [0.0] + [float(10.0 ** (k / 2)) for k in range(2 * lo, 2 * hi + 1)]


def gains_table(kp, ki, kd) -> SimpleNamespace:
    """Gains for the plant without PIDGains' range check (the sweep goes outside it):
    DynamicPlant.set_gains reads only .kp, .ki, .kd."""
    return SimpleNamespace(kp=tuple(kp), ki=tuple(ki), kd=tuple(kd))


def default_values() -> dict[str, list[float]]:
    d = PIDGains()
    return {g: [float(x) for x in getattr(d, g)] for g in GAINS}


def with_gains(changes: dict[tuple[str, int], float]) -> dict[str, list[float]]:
    """The defaults with some (gain, joint index) set."""
    values = default_values()
    for (g, j), v in changes.items():
        values[g][j] = float(v)
    return values


# -- one run ----------------------------------------------------------------------------------
_SIMS: dict = {}
_IDEAL: dict = {}


def _simulation(controller: str, move: str, plant: str = "dynamic") -> Simulation:
    key = (controller, move, plant)
    if key not in _SIMS:
        start, target, _ = MOVES[move]
        config = SimulationConfig(controller=controller, plant=plant)
        _SIMS[key] = Simulation(config, robot=ROBOT, start_q=start, target=target)
    return _SIMS[key]


def _final_errors(q_end, target) -> tuple[float, float]:
    """Position [mm] and orientation [deg] errors of the joints q_end to the target."""
    if not np.all(np.isfinite(q_end)):
        return math.inf, math.inf
    y = ROBOT.pose(q_end)
    position_mm = 1000 * float(np.linalg.norm(y[:3] - target[:3]))
    return position_mm, orientation_metrics(y[3:], target[3:])["final_error_deg"]


def ideal_errors(controller: str, move: str) -> tuple[float, float]:
    """The move's final errors on the ideal plant (the joints follow the commands)."""
    key = (controller, move)
    if key not in _IDEAL:
        sim = _simulation(controller, move, "ideal")
        start, target, duration = MOVES[move]
        sim.reset(start)
        sim.run(duration)
        _IDEAL[key] = _final_errors(sim.plant.q, target)
    return _IDEAL[key]


def run_move(controller: str, move: str, gains) -> dict:
    """One closed-loop run: the recorded arrays, the torques after each control period
    (``tau``), the hard-stop hits and the final errors."""
    sim = _simulation(controller, move)
    start, target, duration = MOVES[move]
    sim.plant.set_gains(gains)
    sim.reset(start)
    n = round(duration / sim.config.mpc.sample_time_s)
    tau = np.zeros((n, 6))
    for k in range(n):
        sim.step()
        tau[k] = sim.plant.tau
        if not (np.all(np.isfinite(sim.plant.q)) and np.all(np.isfinite(sim.plant.qd))):
            tau = tau[: k + 1]
            break
    a = sim.recorder.arrays()
    a["tau"] = tau
    a["limit_hits"] = sim.plant.limit_hits
    a["final_mm"], a["final_deg"] = _final_errors(sim.plant.q, target)
    return a


def verdict(run: dict) -> dict:
    """core's stability verdict of a run (run_move's dict) over its last WINDOW_S."""
    return stability(
        run["t"],
        run["q"],
        run["qd"],
        run["u"],
        run["target"],
        run["y"],
        tau=run["tau"],
        limits=ROBOT.limits,
        window_s=WINDOW_S,
    )


def classify(run: dict, ideal: tuple[float, float] = (0.0, 0.0)) -> tuple[str, dict]:
    """The class of a run (CLASSES) and the stability verdict of its last 2 s."""
    v = verdict(run)
    effort = ROBOT.limits.effort
    saturated = float(np.mean(np.abs(run["tau"]) >= effort * (1 - 1e-6), axis=0).max())
    if (
        v["verdict"] in ("diverging", "saturated")
        or run["limit_hits"] > 0
        or not math.isfinite(run["final_mm"])
        or saturated > SATURATED_RUN_FRACTION
    ):
        return "diverging", v
    if v["verdict"] == "oscillating":
        return "oscillating", v
    if not (run["final_mm"] < ideal[0] + TRACK_MM and run["final_deg"] < ideal[1] + TRACK_DEG):
        return "sluggish", v
    return "stable", v


def evaluate(value_sets, first_failure: bool) -> list[tuple]:
    """Every controller on every move with each set of gains: (controller, move, class,
    reason) per run. ``first_failure``: stop at the first run that is not stable."""
    out = []
    for values in value_sets:
        gains = gains_table(values["kp"], values["ki"], values["kd"])
        for move in MOVES:
            for controller in CONTROLLERS:
                run = run_move(controller, move, gains)
                cls, v = classify(run, ideal_errors(controller, move))
                out.append((controller, move, cls, v["reason"], v["joint"]))
                if first_failure and cls != "stable":
                    return out
    return out


def _job(args):
    label, value_sets, first_failure = args
    return label, evaluate(value_sets, first_failure)


class Runner:
    """Runs labelled jobs (lists of gain sets) in a process pool; counts the classes."""

    def __init__(self, pool):
        self.pool = pool
        self.counts: dict[str, Counter] = {}
        self.runs = 0

    def __call__(self, stage: str, jobs: dict, first_failure: bool = True) -> dict:
        items = [(label, sets, first_failure) for label, sets in jobs.items()]
        results = map(_job, items) if self.pool is None else self.pool.map(_job, items)
        out = {}
        counts = self.counts.setdefault(stage, Counter())
        for label, runs in results:
            out[label] = runs
            counts.update(r[2] for r in runs)
            self.runs += len(runs)
        return out


def stable(runs) -> bool:
    return all(r[2] == "stable" for r in runs)


# -- 1. sweeps --------------------------------------------------------------------------------
def sweeps(run: Runner) -> tuple[dict, dict]:
    """Each gain of each joint alone: its measured range, gain -> ((6,) lows, (6,) highs),
    and every value's classes."""
    base = default_values()
    results = run(
        "sweeps",
        {(g, j, v): [with_gains({(g, j): v})] for g in GAINS for j in range(6) for v in grid(g)},
    )
    # (gain, joint, side) -> [the last stable value out from the default, the first failing]
    edges = {}
    for g in GAINS:
        for j in range(6):
            d = base[g][j]
            up = [v for v in grid(g) if v > d]
            down = [v for v in reversed(grid(g)) if v < d]
            for side, values in (("hi", up), ("lo", down)):
                inner, outer = d, None
                for v in values:
                    if not stable(results[(g, j, v)]):
                        outer = v
                        break
                    inner = v
                edges[(g, j, side)] = [inner, outer]
    for _ in range(REFINE_STEPS):
        mids = {k: math.sqrt(a * b) for k, (a, b) in edges.items() if a and b}
        more = run(
            "sweeps", {(g, j, m): [with_gains({(g, j): m})] for (g, j, _), m in mids.items()}
        )
        results.update(more)
        for k, m in mids.items():
            edges[k][0 if stable(more[(k[0], k[1], m)]) else 1] = m
    ranges = {
        g: (
            [edges[(g, j, "lo")][0] for j in range(6)],
            [edges[(g, j, "hi")][0] for j in range(6)],
        )
        for g in GAINS
    }
    return ranges, results


# -- 2. box search ----------------------------------------------------------------------------
def _round_toward(x: float, default: float) -> float:
    """x to two significant digits, rounded toward the default."""
    if x == 0:
        return 0.0
    step = 10.0 ** (math.floor(math.log10(abs(x))) - 1)
    r = (math.floor if x > default else math.ceil)(x / step) * step
    return float(f"{r:.2g}")


def _pulled(lo: float, hi: float, d: float, pull: float) -> tuple[float, float]:
    lo = min(_round_toward(lo * pull, d), d)
    hi = max(_round_toward(hi / pull, d), d)
    return lo, hi


def _geo(a: float, b: float, s: float) -> float:
    """Geometric interpolation: a at s = 0, b at s = 1 (a, b > 0)."""
    return a * (b / a) ** s


def _largest_fraction(run: Runner, sets_at) -> float:
    """The largest s in [0, 1] (1, else by SEARCH_STEPS bisections) whose gain sets
    ``sets_at(s)`` are all stable (each set a job of its own, in parallel); 0 if none is."""
    ok, bad, s = 0.0, 1.0, 1.0
    for _ in range(SEARCH_STEPS + 1):
        res = run("box search", {i: [v] for i, v in enumerate(sets_at(s))})
        if all(stable(r) for r in res.values()):
            ok = s
            if s == 1.0:
                break
        else:
            bad = s
        s = (ok + bad) / 2
    return ok


def smallest_inertias(n: int = 4000, seed: int = 0) -> np.ndarray:
    """(6,) the smallest diagonal of the mass matrix [kg m^2] over random joints."""
    qs = np.random.default_rng(seed).uniform(ROBOT.limits.lower, ROBOT.limits.upper, (n, 6))
    return np.min([np.diag(ROBOT.mass_matrix(q)) for q in qs], axis=0)


def search_box(run: Runner, ranges, dt_s: float = 0.001) -> tuple[dict, dict]:
    """The box of step 2 (gain -> ((6,) lows, (6,) highs)) and the fractions used: the
    measured ranges pulled in by PULL; kp at KP_SHARE of its way there from the default
    (geometrically); ki's top at the largest fraction of its way for which both kp ends are
    stable with it, all joints at once; kd's top likewise (from KD_FLOOR) at the 4 corners
    of kp and ki, and under the explicit loop's limit at the smallest inertias. The joints
    are coupled (joints 2 and 3 most): each alone is stable at its measured bounds, all at
    once are not; and the bounds trade off (a lower kp leaves less room for ki, a higher kp
    less for kd)."""
    base = default_values()
    pulled = {
        g: list(
            zip(
                *(
                    _pulled(a, b, d, PULL)
                    for a, b, d in zip(ranges[g][0], ranges[g][1], base[g], strict=True)
                ),
                strict=True,
            )
        )
        for g in GAINS
    }
    (kp_lo1, kp_hi1), (ki_lo1, ki_hi1), (kd_lo1, kd_hi1) = (pulled[g] for g in GAINS)

    def all_at(kp, ki, kd):
        return {"kp": list(kp), "ki": list(ki), "kd": list(kd)}

    def part(s, start, end):  # each joint's bound at the fraction s, geometrically
        return [
            _geo(a, b, s) if a > 0 and b > 0 else b * (s > 0)
            for a, b in zip(start, end, strict=True)
        ]

    def rounded(x, d):
        return [_round_toward(v, w) for v, w in zip(x, d, strict=True)]

    # kp: a fixed share of its way (the rest of the room is ki's and kd's)
    kp_lo = rounded(part(KP_SHARE, base["kp"], kp_lo1), base["kp"])
    kp_hi = rounded(part(KP_SHARE, base["kp"], kp_hi1), base["kp"])
    zeros = [0.0] * 6
    ki0 = base["ki"]
    s_ki = _largest_fraction(
        run, lambda s: [all_at(p, part(s, ki0, ki_hi1), zeros) for p in (kp_lo, kp_hi)]
    )
    ki_lo, ki_hi = list(ki_lo1), rounded(part(s_ki, ki0, ki_hi1), ki0)
    floor = [KD_FLOOR] * 6
    s_kd = _largest_fraction(
        run,
        lambda s: [
            all_at(p, i, part(s, floor, kd_hi1)) for p in (kp_lo, kp_hi) for i in (ki_lo, ki_hi)
        ],
    )
    kd_top = part(s_kd, floor, kd_hi1)
    # and the explicit 1 kHz loop's limit kp dt / M + 2 kd / M < 2 at the smallest inertia
    # each joint reaches: the arm can start there (a reset), though the MPC does not hold it
    m_min = smallest_inertias()
    kd_cap = [0.999 * (m - p * dt_s / 2) for m, p in zip(m_min, kp_hi, strict=True)]
    kd_hi = [
        _round_toward(min(x, c), 0) if s_kd > 0 else 0.0
        for x, c in zip(kd_top, kd_cap, strict=True)
    ]
    box = {
        "kp": (tuple(kp_lo), tuple(kp_hi)),
        "ki": (tuple(ki_lo), tuple(ki_hi)),
        "kd": (tuple(kd_lo1), tuple(kd_hi)),
    }
    return box, {"kp": KP_SHARE, "ki": s_ki, "kd": s_kd}


def _pull_one(box: dict, g: str, j: int, side: int) -> None:
    """Pull one bound (side 0: low, 1: top) of gain g, joint j, in by PULL (in place)."""
    d = default_values()[g][j]
    sides = [list(box[g][0]), list(box[g][1])]
    sides[side][j] = _pulled(sides[0][j], sides[1][j], d, PULL)[side]
    box[g] = (tuple(sides[0]), tuple(sides[1]))


def _blame(signs: dict[str, int], cls: str) -> tuple[str, int]:
    """Which bound of a failing corner to pull in: (gain, side). signs: gain -> 0 (at its
    low) or 1 (at its top). An oscillation with ki at its top and kp at its low is the
    underdamped loop: ki's top. Else kd's top, if there (the explicit 1 kHz loop's limit
    kp dt/M + 2 kd/M < 2), else kp's top, else kp's low (a loop too slow for the MPC)."""
    if signs["ki"] and not signs["kp"] and cls == "oscillating":
        return "ki", 1
    if signs["kd"]:
        return "kd", 1
    if signs["kp"]:
        return "kp", 1
    return ("ki", 1) if signs["ki"] else ("kp", 0)


def pull_failures(box: dict, failures, points: dict) -> dict:
    """The box with the bounds blamed for the failures pulled in (each once): for a corner,
    per joint by :func:`_blame` of its signs there; for an inner point, every bound."""
    box = dict(box)
    blamed = set()
    for label, _controller, _move, cls, _reason, _joint in failures:
        values = points[label]
        for j in range(6):
            signs = {}
            for g in GAINS:
                lo, hi = box[g][0][j], box[g][1][j]
                v = values[g][j]
                signs[g] = 1 if v == hi and hi != lo else 0 if v == lo else None
            if any(s is None for s in signs.values()):
                if label.startswith("interior"):
                    blamed |= {(g, j, side) for g in GAINS for side in (0, 1)}
                continue
            if all(values[g][j] == default_values()[g][j] for g in GAINS):
                continue  # this joint at its defaults: not to blame
            g, side = _blame(signs, cls)
            blamed.add((g, j, side))
    for g, j, side in sorted(blamed):
        _pull_one(box, g, j, side)
    return box


# -- 3. the check of a box ------------------------------------------------------------------
def box_points(box, n_vertices: int, n_interior: int, seed: int = 12) -> dict:
    """label -> gain values: the defaults, the uniform corners, one joint's corners, random
    vertices, random interior points."""
    lo = {g: np.asarray(box[g][0], float) for g in GAINS}
    hi = {g: np.asarray(box[g][1], float) for g in GAINS}

    def corner_name(bits):
        return " ".join(f"{g}{'+' if bits >> i & 1 else '-'}" for i, g in enumerate(GAINS))

    pts = {"defaults": default_values()}
    for bits in range(8):
        pts[f"all {corner_name(bits)}"] = {
            g: [float(x) for x in (hi if bits >> i & 1 else lo)[g]] for i, g in enumerate(GAINS)
        }
    for j in range(6):
        for bits in range(8):
            pts[f"joint {j + 1} {corner_name(bits)}"] = with_gains(
                {(g, j): (hi if bits >> i & 1 else lo)[g][j] for i, g in enumerate(GAINS)}
            )
    rng = np.random.default_rng(seed)
    for k in range(n_vertices):
        pts[f"vertex {k + 1}"] = {
            g: [float(x) for x in np.where(rng.random(6) < 0.5, lo[g], hi[g])] for g in GAINS
        }
    for k in range(n_interior):
        values = {}
        for g in GAINS:  # log-uniform between the bounds, uniform from a bound of 0
            r = rng.random(6)
            positive = lo[g] > 0
            ratio = hi[g] / np.where(positive, lo[g], 1.0)
            values[g] = [float(x) for x in np.where(positive, lo[g] * ratio**r, hi[g] * r)]
        pts[f"interior {k + 1}"] = values
    return pts


def check(run: Runner, box, n_vertices: int, n_interior: int) -> tuple[dict, list]:
    pts = box_points(box, n_vertices, n_interior)
    results = run("check", {label: [values] for label, values in pts.items()}, False)
    failures = [(label, *r) for label, runs in results.items() for r in runs if r[2] != "stable"]
    return pts, failures


# -- output -----------------------------------------------------------------------------------
def _fmt(v: float) -> str:
    return "0" if v == 0 else f"{v:.3g}"


def print_box(box, title: str) -> None:
    print(title)
    for g in GAINS:
        cells = "  ".join(
            f"[{_fmt(a)}, {_fmt(b)}]" for a, b in zip(box[g][0], box[g][1], strict=True)
        )
        print(f"  {g} [{UNITS[g]}]: {cells}")


def as_python(box) -> str:
    lines = ["PID_LIMITS = {"]
    for g in GAINS:
        lo, hi = (tuple(float(x) for x in side) for side in box[g])
        lines.append(f'    "{g}": ({lo}, {hi}),')
    return "\n".join([*lines, "}"])


def core_box() -> dict:
    return {g: (tuple(PID_LIMITS[g][0]), tuple(PID_LIMITS[g][1])) for g in GAINS}


def _counts(c: Counter) -> str:
    return ", ".join(f"{c[k]} {k}" for k in CLASSES)


def _sweep_stage(run: Runner, figures: dict, elapsed) -> dict:
    ranges, results = sweeps(run)
    print(f"1. sweeps: {len(results)} gain values, {run.runs} runs (a value's runs stop at ")
    print(f"   its first that is not stable): {_counts(run.counts['sweeps'])} {elapsed()}")
    for g in GAINS:
        c = Counter(r[2] for (gg, _j, _v), runs in results.items() if gg == g for r in runs)
        print(f"   {g}: {_counts(c)}")
    print_box(ranges, "   measured ranges (each value from the default to the bound stable):")
    figures["sweep"] = {
        f"{g} joint {j + 1} = {v:.4g}": sorted({r[2] for r in runs})
        for (g, j, v), runs in sorted(results.items())
    }
    return ranges


def _run(args, pool, figures: dict, t0: float) -> bool:
    run = Runner(pool)

    def elapsed():
        return f"({time.perf_counter() - t0:.0f} s)"

    if args.check:
        box = core_box()
    else:
        if args.ranges_from:
            with open(args.ranges_from) as fh:
                measured = json.load(fh)["measured"]
            ranges = {g: (list(measured[g][0]), list(measured[g][1])) for g in GAINS}
            print(f"1. measured ranges from {args.ranges_from}")
            print_box(
                ranges, "   measured ranges (each value from the default to the bound stable):"
            )
        else:
            ranges = _sweep_stage(run, figures, elapsed)
        figures["measured"] = ranges

        box, fraction = search_box(run, ranges)
        figures["fraction"] = fraction
        print(
            "2. box search: the fractions of the pulled-in ranges (log) "
            + ", ".join(f"{g} {x:g}" for g, x in fraction.items())
            + f"; runs: {_counts(run.counts['box search'])} {elapsed()}"
        )
    for round_ in range(1, args.rounds + 1):
        print_box(box, f"   the box (round {round_}):")
        before = Counter(run.counts.get("check", Counter()))
        points, failures = check(run, box, args.vertices, args.interior)
        n = len(points)
        c = run.counts["check"] - before
        print(
            f"3. check: {n} gain points x {len(CONTROLLERS) * len(MOVES)} runs: {_counts(c)} "
            f"{elapsed()}"
        )
        for f in failures[:12]:
            print("   ", " | ".join(str(x) for x in f))
        figures.setdefault("checks", []).append(
            {"box": box, "points": n, "counts": dict(c), "failures": failures}
        )
        if not failures:
            figures["box"] = box
            print(as_python(box))
            print(f"core's PID_LIMITS {'equals' if box == core_box() else 'differs from'} this box")
            return True
        if args.check:
            return False
        box = pull_failures(box, failures, points)
    return False


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="scripts/pid_sweep.py", description=__doc__.split("\n")[0])
    p.add_argument("--check", action="store_true", help="only check core's PID_LIMITS")
    p.add_argument("--jobs", type=int, default=2, help="processes (default 2)")
    p.add_argument("--vertices", type=int, default=32, help="random corners checked (32)")
    p.add_argument("--interior", type=int, default=16, help="random inner points checked (16)")
    p.add_argument("--rounds", type=int, default=3, help="at most this many box checks (3)")
    p.add_argument("--json", help="write the figures to this file")
    p.add_argument("--ranges-from", help="take the measured ranges from an earlier --json file")
    args = p.parse_args(argv)
    if not (1 <= args.jobs <= 8 and 0 <= args.vertices <= 1000 and 0 <= args.interior <= 1000):
        p.error("--jobs in 1..8, --vertices and --interior in 0..1000")
    if not 1 <= args.rounds <= 10:
        p.error("--rounds in 1..10")
    sys.stdout.reconfigure(line_buffering=True)
    t0 = time.perf_counter()
    figures: dict = {"moves": list(MOVES), "controllers": list(CONTROLLERS)}
    if args.jobs == 1:
        ok = _run(args, None, figures, t0)
    else:
        with ProcessPoolExecutor(args.jobs) as pool:
            ok = _run(args, pool, figures, t0)
    print(f"{'all stable' if ok else 'NOT all stable'}; {time.perf_counter() - t0:.0f} s")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(figures, fh, indent=1, default=str)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
