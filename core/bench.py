"""`mpclab bench`: what one controller step costs, and how fast the closed loop runs.

What is measured
================
Every *variant* (controller x method x QP back end) runs the closed loop of
:class:`core.simulation.Simulation` on every *scenario* (below) with each plant
(``dynamic``: rigid-body dynamics + joint-speed PID at 1 kHz; ``ideal``: the joints follow the
commands exactly). One run = ``steps`` control periods of T = 0.01 s (full: 300 steps = 3 s
simulated per run; ``--quick``: the standard scenario only, 200 steps, IPOPT 50).

* **step time** (median, p99, max): ``StepRecord.solve_time_s``, the wall time
  (``time.perf_counter``) of the whole ``controller.step``: linearisation (Jacobian / CasADi
  prediction), QP or NLP build, solve, fallback logic. Pooled over every run of the variant
  (all scenarios, both plants). The **first 20 steps of every run are dropped** (warm-up:
  lazy solver builds, caches, first-touch allocations); the header says so.
* **iter** (median/max): ``StepRecord.iterations``: QP iterations (DAQP active-set
  iterations, OSQP ADMM iterations); for ``nmpc-sqp`` the sum over its Gauss-Newton QPs; for
  ``nmpc-ipopt`` IPOPT iterations. ``gn`` in the JSON: Gauss-Newton QPs per step.
* **RTF dyn / RTF ideal**: real-time factor of the whole closed loop with that plant,
  simulated seconds / wall seconds of ``Simulation.step`` (controller + plant + recording),
  over the same kept steps. RTF 10 = ten times faster than real time; below 1 the loop
  could not keep up with a real arm.
* **fail**: steps whose solve was not accepted (the fallback was used), kept steps only.
  Solver output (stdout and stderr: OSQP's notes, CasADi's warnings) is silenced while the
  loops run, so this column is where a failing solver shows.
* **peak RSS**: memory, measured in a *fresh worker process* (``python -m core.bench
  --memory-worker KEY``) that imports the stack, then resets the kernel's peak-RSS mark
  (``/proc/self/clear_refs``), builds the variant and runs it (standard scenario, ideal
  plant), and reads the peak (``VmHWM``; falls back to ``resource.getrusage().ru_maxrss``
  where the reset is not available, with no growth: Linux keeps the parent's mark across
  exec, so the bare ru_maxrss of a worker can be the bench process's own peak). Shown as
  ``peak MB (+growth)``: growth = that peak minus the resident set (``VmRSS``) just before
  the build, i.e. what the controller and its solver cost, C side included. tracemalloc is
  not used: it does not see the mallocs inside CasADi / IPOPT / DAQP / OSQP.
* **targets** (the project's aims on this 2-core machine; reported, never enforced here):
  median LMPC <= 15 us, AMPC <= 40 us, NMPC RTI <= 40 us, NMPC converged (``sqp`` and
  ``ipopt``) <= 300 us, p99 of every variant < 1 ms, and ours >= 100x faster than do-mpc.
  ``PASS``/``MISS`` is printed beside each figure; a target is for the controller, whatever
  its QP back end, so the daqp and osqp rows show which back end meets it.
* **per scenario**: median step per scenario (both plants pooled); the JSON also has p99
  and the final pose error of each run (a move that did not reach its target in 3 s still
  counts: the bench times steps, ``mpclab compare`` judges tracking).

Variants: ``lmpc``, ``ampc``, ``nmpc-rti`` (``MPCConfig(nmpc_method="rti")``, the default),
``nmpc-sqp`` (converged Gauss-Newton), each with ``qp_solver="daqp"`` and ``"osqp"``; and
``nmpc-ipopt`` (the NLP through IPOPT; no QP back end). All other settings are the
``MPCConfig()`` defaults (the paper's: p = 5, m = 3, weights of Tables 1-2).

Scenarios (:data:`SCENARIOS`; each is checked reachable with ``Robot().inverse_kinematics``,
from the start joints or, where that damped least-squares run stalls at a joint limit, from
the listed seed near a solution):

* ``standard``: :data:`core.simulation.STANDARD_START_DEG` -> :data:`STANDARD_TARGET`.
* ``base_rotation``: ready pose -> the same tool pose turned 120 deg about the base axis
  (the pose at q = (120, 0, 0, 0, 90, 0) deg): a long move across the workspace. LMPC's
  fixed linearisation does not get there; the time is still its step time.
* ``wrist_singularity``: ready pose -> the pose at q = (25, 20, -10, 0, 5, 0) deg, q5 = 5 deg,
  near the wrist singularity (axes 4 and 6 aligned; Jacobian condition ~80).
* ``orientation_change``: ready pose -> the same tool position with rpy (135, 30, 120) deg
  from (180, 0, 180): a large rotation with little translation.
* ``low_reach``: ready pose -> (0.45, -0.20, 0.12) m, tool down: extended and low, near the
  soft z bound.

do-mpc comparison (full run, unless ``--no-dompc``; needs the ``bench`` extra, ``do-mpc``)
=========================================================================================
The same NMPC problem written in do-mpc (CasADi + IPOPT): state q (6), input u = joint
speeds (6), discrete model q(k+1) = q(k) + T u(k), T = 0.01 s, horizon 5; output y = tool0
pose through :func:`core.kinematics_casadi.tool_pose_expression` (the identical chain);
cost = sum over the horizon of (w_y (r - y))^2 (angle errors wrapped with atan2(sin, cos))
+ (w_u u)^2, + do-mpc's ``set_rterm`` with factor w_du^2 (i.e. (w_du du)^2), weights from
``MPCConfig()`` (MATLAB convention); MV bounds = URDF speed limits; ``n_robust = 0``.
It runs closed loop on the ideal plant, standard scenario, as many steps as our runs, and
``mpc.make_step`` is timed per step (the same 20-step warm-up dropped). Printed: do-mpc's
median / our ``nmpc-rti/daqp`` median on the same loop (standard scenario, ideal plant).
Differences, all in do-mpc's favour or neutral:

* do-mpc has no control horizon: its 5 moves are all free (30 variables); ours block after
  m = 3 (18 + 1 slack). The bench also times ``nmpc-rti-m5/daqp`` on the same loop and
  prints that ratio too: our RTI with m = 5 (the same 30 free moves) and, where
  ``MPCConfig`` has ``orientation_error``, ``"rpy"`` (wrapped roll/pitch/yaw errors, do-mpc's
  cost here, where our default may track the rotation vector instead).
* do-mpc's problem has the MV bounds only: ours also has the hard MV-rate bounds and the
  soft output bounds with a slack (do-mpc cannot bound u(k) - u(k-1) without an extra
  state, which would change the model the brief fixes).
* do-mpc's stage cost is also evaluated at x(0) (a constant: no effect on the optimum);
  its terminal cost adds the output term at x(N), so y(1..N) are all weighted, as ours.
* IPOPT with do-mpc's defaults (tol 1e-8, MUMPS), warm-started by do-mpc from its previous
  solution, output suppressed; our ``nmpc-ipopt`` uses tol 1e-10 and a 50 ms wall-time limit.
* ``store_full_solution = False`` and ``store_lagr_multiplier = False`` (less bookkeeping
  inside ``make_step``).

That it is the same problem is tested (``tests/test_bench.py``): with m = 5, rpy errors and
the rate and output bounds relaxed, our ``nmpc-ipopt`` and do-mpc return the same first
move to 1e-5 rad/s.

Noise
=====
The machine has 2 cores and is shared: the header prints the load average before and after
the run. Medians are robust to it; max and p99 are not. GC stays enabled (it is part of
what a step costs) and is collected before every run.

Regression check and baseline
=============================
``benchmarks/baseline.json`` holds the median step time of every variant under the
``--quick`` protocol on the machine it was recorded on. ``tests/test_bench.py`` runs the
quick protocol and fails when a variant's median exceeds 3x its recorded median (a
variant over the limit is measured once more, and the better of the two counts). Re-record
after a deliberate change or on another machine::

    .venv/bin/python -m core.bench --record-baseline      # benchmarks/baseline.json
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import datetime as _dt
import gc
import json
import math
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
import warnings
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, fields
from importlib import metadata
from pathlib import Path

import numpy as np
from mpclab.core.controllers import MPCConfig
from mpclab.core.plant import PLANT_KINDS, IdealPlant
from mpclab.core.robot import Robot, default_model, pose_error
from mpclab.core.simulation import STANDARD_START_DEG, STANDARD_TARGET, Simulation, SimulationConfig

DEG = math.pi / 180.0
ROOT = Path(__file__).resolve().parent.parent
BASELINE_PATH = ROOT / "benchmarks" / "baseline.json"
SCHEMA = "mpclab-bench/1"

WARMUP_STEPS = 20
STEPS_FULL = 300
STEPS_QUICK = 200
STEPS_QUICK_IPOPT = 50
MEMORY_STEPS_FULL = 100
MEMORY_STEPS_QUICK = 30
REGRESSION_FACTOR = 3.0

#: The project's aims (median step time, s); p99 of every variant should stay under 1 ms.
TARGET_MEDIAN_S = {
    "lmpc": 15e-6,
    "ampc": 40e-6,
    "nmpc-rti": 40e-6,
    "nmpc-sqp": 300e-6,
    "nmpc-ipopt": 300e-6,
}
TARGET_P99_S = 1e-3
TARGET_DOMPC_RATIO = 100.0


# ----------------------------------------------------------------------------- scenarios
@dataclass(frozen=True)
class Scenario:
    name: str
    description: str
    start_deg: tuple[float, ...]
    target: tuple[float, ...]  # x, y, z [m], roll, pitch, yaw [rad]
    ik_seed_deg: tuple[float, ...] | None = None  # IK seed near a solution, if needed

    def start_q(self) -> np.ndarray:
        return np.radians(self.start_deg)


def _pose_at(q_deg) -> tuple[float, ...]:
    return tuple(float(v) for v in Robot().pose(np.radians(q_deg)))


READY_DEG = STANDARD_START_DEG

SCENARIOS: tuple[Scenario, ...] = (
    Scenario(
        "standard", "the standard scenario (README)", STANDARD_START_DEG, tuple(STANDARD_TARGET)
    ),
    Scenario(
        "base_rotation",
        "ready pose turned 120 deg about the base axis",
        READY_DEG,
        _pose_at((120.0, 0.0, 0.0, 0.0, 90.0, 0.0)),
        ik_seed_deg=(110.0, 5.0, 5.0, 5.0, 80.0, 5.0),
    ),
    Scenario(
        "wrist_singularity",
        "to q5 = 5 deg, near the wrist singularity",
        READY_DEG,
        _pose_at((25.0, 20.0, -10.0, 0.0, 5.0, 0.0)),
    ),
    Scenario(
        "orientation_change",
        "same position, rpy (180,0,180) -> (135,30,120) deg",
        READY_DEG,
        (0.302, 0.0, 0.558, 135.0 * DEG, 30.0 * DEG, 120.0 * DEG),
    ),
    Scenario(
        "low_reach",
        "extended and low: (0.45, -0.20, 0.12) m, tool down",
        READY_DEG,
        (0.45, -0.20, 0.12, math.pi, 0.0, math.pi),
        ik_seed_deg=(-20.0, 60.0, -10.0, 0.0, 40.0, -20.0),
    ),
)
SCENARIO_BY_NAME = {s.name: s for s in SCENARIOS}


def check_scenarios(robot: Robot | None = None) -> dict[str, dict]:
    """Each scenario's target checked reachable by ``Robot.inverse_kinematics`` (from the
    start joints, else from the scenario's seed), within the joint ranges."""
    robot = robot or Robot()
    out = {}
    for s in SCENARIOS:
        q, ok = robot.inverse_kinematics(s.target, s.start_q(), iterations=500)
        seed = "start"
        if not ok and s.ik_seed_deg is not None:
            q, ok = robot.inverse_kinematics(s.target, np.radians(s.ik_seed_deg), iterations=500)
            seed = "ik_seed"
        ok = bool(ok and robot.within_limits(q))
        out[s.name] = {
            "reachable": ok,
            "ik_from": seed,
            "ik_q_deg": [round(float(v), 3) for v in np.degrees(q)],
        }
    return out


# ------------------------------------------------------------------------------ variants
@dataclass(frozen=True)
class Variant:
    key: str
    controller: str
    family: str  # key of TARGET_MEDIAN_S
    overrides: dict = field(default_factory=dict)

    def config(self) -> MPCConfig:
        return MPCConfig(**self.overrides)

    def description(self) -> dict:
        cfg = self.config()
        return {
            "controller": self.controller,
            "nmpc_method": cfg.nmpc_method if self.controller == "nmpc" else None,
            "qp_solver": None if self.family == "nmpc-ipopt" else cfg.qp_solver,
            "overrides": dict(self.overrides),
        }


def _variants() -> tuple[Variant, ...]:
    out = []
    for family, controller, method in (
        ("lmpc", "lmpc", None),
        ("ampc", "ampc", None),
        ("nmpc-rti", "nmpc", "rti"),
        ("nmpc-sqp", "nmpc", "sqp"),
    ):
        for solver in ("daqp", "osqp"):
            kw = {"qp_solver": solver}
            if method:
                kw["nmpc_method"] = method
            out.append(Variant(f"{family}/{solver}", controller, family, kw))
    out.append(Variant("nmpc-ipopt", "nmpc", "nmpc-ipopt", {"nmpc_method": "ipopt"}))
    return tuple(out)


VARIANTS = _variants()
VARIANT_BY_KEY = {v.key: v for v in VARIANTS}


def _has_config_field(name: str) -> bool:
    return name in {f.name for f in fields(MPCConfig)}


def dompc_shaped_overrides() -> dict:
    """MPCConfig overrides that give our NMPC do-mpc's problem shape here: all 5 moves free
    (control horizon = prediction horizon) and wrapped rpy angle errors."""
    kw = {"control_horizon": MPCConfig().prediction_horizon}
    if _has_config_field("orientation_error"):
        kw["orientation_error"] = "rpy"
    return kw


#: Our RTI in do-mpc's problem shape (comparison only, see the module docstring).
RTI_M5 = Variant(
    "nmpc-rti-m5/daqp",
    "nmpc",
    "nmpc-rti",
    {"qp_solver": "daqp", "nmpc_method": "rti", **dompc_shaped_overrides()},
)


# ---------------------------------------------------------------------------- utilities
def _libc_fflush() -> None:
    with contextlib.suppress(Exception):
        ctypes.CDLL(None).fflush(None)


@contextlib.contextmanager
def quiet_output(fds=(1, 2)):
    """Send file descriptors 1 and 2 to /dev/null while solvers run: OSQP printf's its
    polishing notes, CasADi logs its warnings (e.g. NaN in a derivative) to stderr, once per
    solve, thousands per run. A failed solve still shows, in the table's ``fail`` column."""
    sys.stdout.flush()
    sys.stderr.flush()
    _libc_fflush()
    saved = []
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        for fd in fds:
            with contextlib.suppress(OSError):
                saved.append((fd, os.dup(fd)))
                os.dup2(devnull, fd)
        yield
    finally:
        with contextlib.suppress(Exception):
            sys.stdout.flush()
            sys.stderr.flush()
        _libc_fflush()
        for fd, copy in saved:
            os.dup2(copy, fd)
            os.close(copy)
        os.close(devnull)


def _stats(x) -> dict:
    x = np.asarray(x, float)
    if len(x) == 0:
        return {"n": 0, "median": None, "p99": None, "max": None}
    return {
        "n": len(x),
        "median": float(np.median(x)),
        "p99": float(np.percentile(x, 99)),
        "max": float(np.max(x)),
    }


def _verdict(value, limit) -> str | None:
    if value is None or limit is None:
        return None
    return "PASS" if value <= limit else "MISS"


def _version(dist: str) -> str | None:
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return None


def machine_info() -> dict:
    cpu = platform.processor() or ""
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    commit = None
    if (ROOT / ".git").exists():  # not a parent directory's repository
        with contextlib.suppress(Exception):
            commit = (
                subprocess.run(
                    ["git", "rev-parse", "--short", "HEAD"],
                    cwd=ROOT,
                    capture_output=True,
                    text=True,
                    timeout=5,
                ).stdout.strip()
                or None
            )
        with contextlib.suppress(Exception):
            dirty = subprocess.run(
                [
                    "git",
                    "status",
                    "--porcelain",
                    "--untracked-files=no",
                    "--",
                    "core",
                    "urdf",
                ],  # the measured code only
                cwd=ROOT,
                capture_output=True,
                text=True,
                timeout=5,
            ).stdout
            if commit and dirty.strip():
                commit += "+dirty"
    return {
        "cpu": cpu,
        "cpus": os.cpu_count(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "git_commit": commit,
        "packages": {
            d: _version(d) for d in ("numpy", "scipy", "casadi", "daqp", "osqp", "pin", "do-mpc")
        },
    }


def _loadavg() -> list[float] | None:
    try:
        return [round(v, 2) for v in os.getloadavg()]
    except OSError:
        return None


# ------------------------------------------------------------------------------ runners
def _run_scenario(sim: Simulation, scenario: Scenario, steps: int, warmup: int) -> dict:
    sim.set_target(scenario.target)
    sim.reset(scenario.start_q())
    loop = np.empty(steps)
    gn = np.zeros(steps, dtype=int)
    pc = time.perf_counter
    gc.collect()
    for i in range(steps):
        t0 = pc()
        sample = sim.step()
        loop[i] = pc() - t0
        gn[i] = sample.record.extra.get("sqp_iterations", 1)
    rec = sim.recorder
    err = pose_error(sim.target, sim.robot.pose(sim.plant.q))
    return {
        "solve": np.asarray(rec.solve_time_s, float)[warmup:],
        "iterations": np.asarray(rec.iterations, int)[warmup:],
        "gn": gn[warmup:],
        "ok": np.asarray(rec.ok, bool)[warmup:],
        "fallback": sum(1 for f in rec.fallback[warmup:] if f),
        "loop": loop[warmup:],
        "final_pos_err_mm": float(np.linalg.norm(err[:3]) * 1e3),
        "final_ang_err_deg": float(np.max(np.abs(err[3:])) / DEG),
    }


def run_variant(
    variant: Variant,
    scenarios=SCENARIOS,
    plants=PLANT_KINDS,
    steps: int = STEPS_FULL,
    warmup: int = WARMUP_STEPS,
) -> dict:
    """Time one variant on the given scenarios and plants; return its result row."""
    if steps <= warmup:
        raise ValueError("steps must exceed the warm-up")
    T = MPCConfig().sample_time_s
    runs: dict[tuple[str, str], dict] = {}
    build_s = {}
    with quiet_output():
        for plant in plants:
            t0 = time.perf_counter()
            sim = Simulation(
                SimulationConfig(controller=variant.controller, plant=plant, mpc=variant.config()),
                start_q=scenarios[0].start_q(),
                target=scenarios[0].target,
            )
            build_s[plant] = time.perf_counter() - t0
            for sc in scenarios:
                runs[(sc.name, plant)] = _run_scenario(sim, sc, steps, warmup)

    def cat(k, sel=lambda key: True):
        return np.concatenate([r[k] for key, r in runs.items() if sel(key)])

    solve = cat("solve")
    iters = cat("iterations")
    step = _stats(solve)
    rtf = {}
    for plant in plants:
        loop = cat("loop", lambda key, p=plant: key[1] == p)
        rtf[plant] = float(len(loop) * T / loop.sum()) if loop.sum() > 0 else None
    per_scenario = {}
    for sc in scenarios:
        both = cat("solve", lambda key, n=sc.name: key[0] == n)
        per_scenario[sc.name] = {
            "median_s": float(np.median(both)),
            "p99_s": float(np.percentile(both, 99)),
            "plants": {
                p: {
                    "median_s": float(np.median(runs[(sc.name, p)]["solve"])),
                    "final_pos_err_mm": runs[(sc.name, p)]["final_pos_err_mm"],
                    "final_ang_err_deg": runs[(sc.name, p)]["final_ang_err_deg"],
                    "failed_solves": int(np.sum(~runs[(sc.name, p)]["ok"])),
                }
                for p in plants
            },
        }
    target = TARGET_MEDIAN_S.get(variant.family)
    gn = cat("gn")
    return {
        **variant.description(),
        "family": variant.family,
        "steps_per_run": steps,
        "runs": len(runs),
        "step_time_s": step,
        "iterations": {"median": float(np.median(iters)), "max": int(np.max(iters))},
        "gn": {"median": float(np.median(gn)), "max": int(np.max(gn))},
        "real_time_factor": rtf,
        "failed_solves": int(np.sum(~cat("ok"))),
        "fallbacks": int(sum(r["fallback"] for r in runs.values())),
        "build_s": build_s,
        "target_median_s": target,
        "target_p99_s": TARGET_P99_S,
        "verdict": {
            "median": _verdict(step["median"], target),
            "p99": _verdict(step["p99"], TARGET_P99_S),
        },
        "per_scenario": per_scenario,
        "memory": None,
    }


# ------------------------------------------------------------------------------- do-mpc
def dompc_available() -> tuple[bool, str]:
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            import do_mpc  # noqa: F401
    except Exception as exc:  # ImportError, or a broken install
        return (
            False,
            f"do-mpc is not installed ({type(exc).__name__}: {exc}); "
            "pip install 'mpclab[bench]' (or do-mpc) to compare",
        )
    return True, _version("do-mpc") or "unknown"


def build_dompc(target, config: MPCConfig | None = None, robot: Robot | None = None):
    """The NMPC problem in do-mpc (see the module docstring); returns the set-up MPC."""
    import casadi as ca
    import do_mpc

    cfg = config or MPCConfig()
    robot = robot or Robot()
    T = cfg.sample_time_s
    model = do_mpc.model.Model("discrete")
    q = model.set_variable("_x", "q", shape=(6, 1))
    u = model.set_variable("_u", "u", shape=(6, 1))
    r = model.set_variable("_tvp", "r", shape=(6, 1))
    model.set_rhs("q", q + T * u)
    model.setup()
    y = tool_pose(q)
    d = r - y
    e = ca.vertcat(d[:3], ca.atan2(ca.sin(d[3:]), ca.cos(d[3:])))
    j_y = ca.sumsqr(ca.DM(cfg.output_weights) * e)
    mpc = do_mpc.controller.MPC(model)
    mpc.settings.n_horizon = cfg.prediction_horizon
    mpc.settings.t_step = T
    mpc.settings.n_robust = 0
    mpc.settings.store_full_solution = False
    mpc.settings.store_lagr_multiplier = False
    mpc.settings.supress_ipopt_output()
    mpc.settings.nlpsol_opts["record_time"] = True  # solver_stats()["t_wall_total"]
    mpc.set_objective(lterm=j_y + ca.sumsqr(ca.DM(cfg.mv_weights) * u), mterm=j_y)
    mpc.set_rterm(u=np.asarray(cfg.mv_rate_weights, float) ** 2)
    vmax = cfg.mv_limit(robot.limits.velocity)
    mpc.bounds["lower", "_u", "u"] = -vmax
    mpc.bounds["upper", "_u", "u"] = vmax
    tvp = mpc.get_tvp_template()
    target = np.asarray(target, float).reshape(6, 1)

    def tvp_fun(_t):
        for k in range(cfg.prediction_horizon + 1):
            tvp["_tvp", k, "r"] = target
        return tvp

    mpc.set_tvp_fun(tvp_fun)
    mpc.setup()
    return mpc


def tool_pose(q_sx):
    """tool0 pose of a CasADi SX joint vector: the project's chain, unchanged."""
    from mpclab.core.kinematics_casadi import tool_pose_expression

    return tool_pose_expression(default_model(), q_sx)


def run_dompc(
    steps: int = STEPS_FULL, warmup: int = WARMUP_STEPS, scenario: Scenario = SCENARIOS[0]
) -> dict:
    """Closed loop of the do-mpc NMPC on the ideal plant; ``make_step`` timed per step."""
    robot = Robot()
    cfg = MPCConfig()
    with warnings.catch_warnings(), quiet_output():
        warnings.simplefilter("ignore")
        t0 = time.perf_counter()
        mpc = build_dompc(scenario.target, cfg, robot)
        q0 = scenario.start_q()
        mpc.x0 = q0.reshape(6, 1)
        mpc.set_initial_guess()
        setup_s = time.perf_counter() - t0
        plant = IdealPlant(robot)
        plant.reset(q0)
        times = np.empty(steps)
        iters = np.zeros(steps, dtype=int)
        inside = np.zeros(steps)
        ok = np.zeros(steps, dtype=bool)
        pc = time.perf_counter
        gc.collect()
        for i in range(steps):
            x0 = plant.q.reshape(6, 1)
            t1 = pc()
            u = mpc.make_step(x0)
            times[i] = pc() - t1
            st = mpc.solver_stats
            iters[i] = int(st.get("iter_count", 0))
            inside[i] = float(st.get("t_wall_total", math.nan))
            ok[i] = bool(st.get("success", False))
            plant.advance(np.asarray(u, float).ravel(), cfg.sample_time_s)
    err = pose_error(scenario.target, robot.pose(plant.q))
    return {
        "available": True,
        "version": _version("do-mpc"),
        "scenario": scenario.name,
        "plant": "ideal",
        "steps": steps,
        "setup_s": setup_s,
        "step_time_s": _stats(times[warmup:]),
        "iterations": {
            "median": float(np.median(iters[warmup:])),
            "max": int(np.max(iters[warmup:])),
        },
        "nlpsol_wall_median_s": float(np.median(inside[warmup:])),
        "failed_solves": int(np.sum(~ok[warmup:])),
        "final_pos_err_mm": float(np.linalg.norm(err[:3]) * 1e3),
        "final_ang_err_deg": float(np.max(np.abs(err[3:])) / DEG),
    }


# ------------------------------------------------------------------------------- memory
def _proc_status_kb(field_name: str) -> int | None:
    with contextlib.suppress(OSError, ValueError, IndexError):
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(field_name + ":"):
                return int(line.split()[1])
    return None


def _reset_peak_rss() -> bool:
    """Reset the kernel's peak-RSS mark (VmHWM) of this process (Linux >= 4.0)."""
    try:
        Path("/proc/self/clear_refs").write_text("5")
    except OSError:
        return False
    return True


def _memory_worker(key: str, steps: int, out: Path) -> None:
    """Body of ``python -m core.bench --memory-worker KEY``: build and run, report RSS."""
    import casadi  # noqa: F401  (the stack is imported before the baseline is taken)
    import daqp  # noqa: F401
    import osqp  # noqa: F401

    if key == "dompc":
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            import do_mpc  # noqa: F401
    Robot().pose(np.zeros(6))
    gc.collect()
    before = _proc_status_kb("VmRSS")
    reset = _reset_peak_rss()
    if key == "dompc":
        run_dompc(steps, warmup=0)
    else:
        variant = VARIANT_BY_KEY[key] if key in VARIANT_BY_KEY else RTI_M5
        sc = SCENARIOS[0]
        with quiet_output():
            sim = Simulation(
                SimulationConfig(
                    controller=variant.controller, plant="ideal", mpc=variant.config()
                ),
                start_q=sc.start_q(),
                target=sc.target,
            )
            for _ in range(steps):
                sim.step()
    hwm = _proc_status_kb("VmHWM") if reset else None
    # KiB on Linux. Only a fallback: a child keeps its parent's mark across exec, so in a
    # worker started by a large bench process ru_maxrss reports the parent's peak.
    maxrss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    peak = hwm if hwm is not None else maxrss
    out.write_text(
        json.dumps(
            {
                "peak_rss_mb": peak / 1024.0,
                "growth_mb": None
                if (before is None or hwm is None)
                else max(hwm - before, 0) / 1024.0,
                "steps": steps,
                "method": (
                    "VmHWM after resetting it (/proc/self/clear_refs) just before the build; "
                    "growth = that peak - VmRSS before the build"
                    if hwm is not None
                    else "ru_maxrss of the worker process (peak-RSS reset unavailable)"
                ),
            }
        )
    )


def measure_memory(keys, steps: int, jobs: int = 2) -> dict[str, dict]:
    """Peak RSS of each key (a variant key or "dompc") in its own worker process."""
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + (
        os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else ""
    )

    def one(key):
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp) / "mem.json"
            cmd = [
                sys.executable,
                "-m",
                "mpclab.core.bench",
                "--memory-worker",
                key,
                "--steps",
                str(steps),
                "--out",
                str(out),
            ]
            try:
                proc = subprocess.run(
                    cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=300
                )
            except subprocess.TimeoutExpired:
                return key, {"error": "timeout"}
            if proc.returncode != 0 or not out.exists():
                tail = (proc.stderr or "").strip().splitlines()[-1:] or ["no output"]
                return key, {"error": f"worker exit {proc.returncode}: {tail[0]}"}
            return key, json.loads(out.read_text())

    with ThreadPoolExecutor(max_workers=jobs) as pool:
        return dict(pool.map(one, list(keys)))


# --------------------------------------------------------------------------------- bench
def protocol(quick: bool) -> dict:
    return {
        "quick": quick,
        "scenarios": ["standard"] if quick else [s.name for s in SCENARIOS],
        "plants": list(PLANT_KINDS),
        "steps_per_run": STEPS_QUICK if quick else STEPS_FULL,
        "steps_per_run_ipopt": STEPS_QUICK_IPOPT if quick else STEPS_FULL,
        "warmup_steps_dropped": WARMUP_STEPS,
        "sample_time_s": MPCConfig().sample_time_s,
        "memory_steps": MEMORY_STEPS_QUICK if quick else MEMORY_STEPS_FULL,
        "step_time": "StepRecord.solve_time_s (perf_counter over controller.step: "
        "linearisation + QP/NLP build + solve), pooled over runs",
        "real_time_factor": "simulated s / wall s of Simulation.step over the kept steps",
        "memory": "peak RSS (VmHWM, reset just before the build) of a fresh worker process "
        "that builds and runs the variant (standard scenario, ideal plant); "
        "growth = peak - VmRSS before the build",
    }


def run_bench(
    quick: bool = False, dompc: bool = True, memory: bool = True, keys=None, log=None
) -> dict:
    """Run the bench and return its JSON-able result (see the module docstring)."""
    log = log or (lambda msg: print(msg, file=sys.stderr, flush=True))
    wall0 = time.perf_counter()
    proto = protocol(quick)
    scenarios = tuple(SCENARIO_BY_NAME[n] for n in proto["scenarios"])
    variants = [v for v in VARIANTS if keys is None or v.key in keys]
    out = {
        "schema": SCHEMA,
        "quick": quick,
        "recorded_at": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "machine": machine_info(),
        "loadavg_before": _loadavg(),
        "protocol": proto,
        "scenarios": {},
        "results": {},
        "errors": {},
        "dompc": None,
        "targets": {
            "median_s": TARGET_MEDIAN_S,
            "p99_s": TARGET_P99_S,
            "dompc_ratio_min": TARGET_DOMPC_RATIO,
        },
    }
    reach = check_scenarios()
    for sc in SCENARIOS:
        out["scenarios"][sc.name] = {
            "description": sc.description,
            "start_deg": list(sc.start_deg),
            "target": [float(v) for v in sc.target],
            "used": sc in scenarios,
            **reach[sc.name],
        }
    for v in variants:
        steps = proto["steps_per_run_ipopt"] if v.family == "nmpc-ipopt" else proto["steps_per_run"]
        t0 = time.perf_counter()
        try:
            out["results"][v.key] = run_variant(v, scenarios, PLANT_KINDS, steps, WARMUP_STEPS)
        except Exception as exc:  # report the broken variant, measure the others
            out["errors"][v.key] = f"{type(exc).__name__}: {exc}"
            log(f"bench: {v.key}: FAILED: {exc}")
            continue
        log(f"bench: {v.key:<16} {time.perf_counter() - t0:6.1f} s")
    if not dompc:
        out["dompc"] = {"available": False, "skipped": "--no-dompc"}
    else:
        ok, info = dompc_available()
        if not ok:
            out["dompc"] = {"available": False, "skipped": info}
            log(f"bench: {info}")
        else:
            out["dompc"] = _dompc_section(out, proto, log)
    if memory:
        t0 = time.perf_counter()
        mem_keys = list(out["results"])
        if out["dompc"].get("available"):
            mem_keys.append("dompc")
        mem = measure_memory(mem_keys, proto["memory_steps"])
        for k, m in mem.items():
            if k == "dompc":
                out["dompc"]["memory"] = m
            else:
                out["results"][k]["memory"] = m
        log(f"bench: memory workers {time.perf_counter() - t0:6.1f} s")
    out["loadavg_after"] = _loadavg()
    out["wall_time_s"] = time.perf_counter() - wall0
    return out


def _dompc_section(out: dict, proto: dict, log) -> dict:
    steps = proto["steps_per_run"]
    t0 = time.perf_counter()
    try:
        d = run_dompc(steps, WARMUP_STEPS)
    except Exception as exc:
        log(f"bench: do-mpc FAILED: {exc}")
        out["errors"]["dompc"] = f"{type(exc).__name__}: {exc}"
        return {"available": True, "error": str(exc)}
    log(f"bench: {'do-mpc':<16} {time.perf_counter() - t0:6.1f} s")
    std = SCENARIOS[0]
    # ours on exactly the same loop: standard scenario, ideal plant, same steps and warm-up
    ours = {}
    for key in ("nmpc-rti/daqp", "nmpc-ipopt"):
        r = out["results"].get(key)
        if r is not None and std.name in r["per_scenario"]:
            ours[key] = r["per_scenario"][std.name]["plants"]["ideal"]["median_s"]
    try:
        m5 = run_variant(RTI_M5, (std,), ("ideal",), steps, WARMUP_STEPS)
        ours[RTI_M5.key] = m5["step_time_s"]["median"]
    except Exception as exc:
        out["errors"][RTI_M5.key] = f"{type(exc).__name__}: {exc}"
        log(f"bench: {RTI_M5.key}: FAILED: {exc}")
    med = d["step_time_s"]["median"]
    d["ours_same_loop_median_s"] = ours
    d["ratio"] = {k: med / v for k, v in ours.items() if v}
    main_ratio = d["ratio"].get("nmpc-rti/daqp")
    d["ratio_vs_rti"] = main_ratio
    d["target_ratio_min"] = TARGET_DOMPC_RATIO
    d["verdict"] = (
        None if main_ratio is None else ("PASS" if main_ratio >= TARGET_DOMPC_RATIO else "MISS")
    )
    d["problem"] = (
        "state q (6), input u = joint speeds (6), q+ = q + T u (discrete), T 0.01 s, "
        "horizon 5 (all 5 moves free), y = tool_pose_expression(default_model(), q), "
        "cost sum (w_y (r - y))^2 (wrapped angles) + (w_u u)^2 + rterm w_du^2 du^2, "
        "MV bounds = URDF speed limits, n_robust 0, IPOPT defaults, output suppressed"
    )
    d["differences"] = [
        "do-mpc has no control horizon: 5 free moves (30 variables); ours blocks after m=3 "
        "(18 + slack); nmpc-rti-m5/daqp is ours with m=5 (and rpy angle errors where "
        "MPCConfig has orientation_error)",
        "do-mpc problem has MV bounds only; ours adds hard MV-rate bounds and soft output "
        "bounds with a slack",
        "IPOPT: do-mpc defaults (tol 1e-8); our nmpc-ipopt: tol 1e-10, 50 ms wall limit",
    ]
    d["memory"] = None
    return d


# ------------------------------------------------------------------------------- output
def _t(s) -> str:
    if s is None:
        return "-"
    if s < 1e-3:
        return f"{s * 1e6:.1f} us"
    if s < 1.0:
        return f"{s * 1e3:.2f} ms"
    return f"{s:.2f} s"


def _target_text(limit, verdict) -> str:
    if limit is None:
        return "-"
    return f"<={limit * 1e6:g}us {verdict}"


def _mem_text(m) -> str:
    if not m:
        return "-"
    if "error" in m:
        return "error"
    g = m.get("growth_mb")
    return f"{m['peak_rss_mb']:.0f} (+{g:.1f})" if g is not None else f"{m['peak_rss_mb']:.0f}"


def format_table(res: dict) -> str:
    p = res["protocol"]
    lines = []
    lines.append(
        f"MPC Lab bench ({'quick' if res['quick'] else 'full'}): {len(p['scenarios'])} "
        f"scenario(s) x {len(p['plants'])} plants ({', '.join(p['plants'])}), "
        f"{p['steps_per_run']} steps per run (IPOPT {p['steps_per_run_ipopt']}), "
        f"T = {p['sample_time_s'] * 1e3:g} ms"
    )
    lines.append(
        f"warm-up excluded: the first {p['warmup_steps_dropped']} steps of every run "
        "are dropped from every figure below"
    )
    lines.append(
        "step = StepRecord.solve_time_s (linearisation + QP/NLP build + solve), "
        "pooled over all runs of the variant"
    )
    m = res["machine"]
    lines.append(
        f"machine: {m['cpu']} x{m['cpus']}, Python {m['python']}, commit "
        f"{m['git_commit']}; load average before {res.get('loadavg_before')} after "
        f"{res.get('loadavg_after')}"
    )
    lines.append(
        "scenarios: "
        + "; ".join(
            f"{n} ({'reachable' if s['reachable'] else 'NOT REACHABLE'})"
            for n, s in res["scenarios"].items()
            if s["used"]
        )
    )
    lines.append("")
    head = (
        f"{'variant':<16}{'median':>10}{'p99':>10}{'max':>10}  {'median target':<15}"
        f"{'p99<1ms':<8}{'iter med/max':>13}{'RTF dyn':>9}{'RTF ideal':>10}{'fail':>6}"
        f"  peak RSS MB (+ctrl)"
    )
    lines.append(head)
    lines.append("-" * len(head))
    for key, r in res["results"].items():
        st = r["step_time_s"]
        it = r["iterations"]
        it_text = f"{it['median']:g}/{it['max']}"
        rtf = r["real_time_factor"]
        lines.append(
            f"{key:<16}{_t(st['median']):>10}{_t(st['p99']):>10}{_t(st['max']):>10}  "
            f"{_target_text(r['target_median_s'], r['verdict']['median']):<15}"
            f"{r['verdict']['p99']:<8}{it_text:>13}"
            f"{rtf.get('dynamic', 0):>9.1f}{rtf.get('ideal', 0):>10.1f}"
            f"{r['failed_solves']:>6}  {_mem_text(r['memory'])}"
        )
    for key, e in res.get("errors", {}).items():
        lines.append(f"{key:<16} ERROR: {e}")
    lines.append(
        "iter: QP iterations per step (nmpc-sqp: summed over its Gauss-Newton QPs; "
        "nmpc-ipopt: IPOPT iterations)"
    )
    lines.append(
        "RTF: simulated s / wall s of the whole closed loop (controller + plant); "
        "peak RSS: of a fresh worker process (VmHWM), (+ctrl) = growth from building and "
        "running the variant"
    )
    if len(p["scenarios"]) > 1 and res["results"]:
        lines.append("")
        names = p["scenarios"]
        w = max(len(n) for n in names) + 2
        lines.append("median step per scenario (both plants):")
        lines.append(f"{'variant':<16}" + "".join(f"{n:>{w}}" for n in names))
        for key, r in res["results"].items():
            lines.append(
                f"{key:<16}"
                + "".join(f"{_t(r['per_scenario'][n]['median_s']):>{w}}" for n in names)
            )
    lines.append("")
    lines.extend(_dompc_lines(res.get("dompc")))
    lines.append(f"bench wall time {res.get('wall_time_s', 0):.1f} s")
    return "\n".join(lines)


def _dompc_lines(d) -> list[str]:
    if not d:
        return []
    if not d.get("available"):
        reason = d.get("skipped", "")
        if reason == "--no-dompc":
            return ["do-mpc: skipped (--no-dompc)"]
        return [f"do-mpc: not installed, row skipped: {reason}"]
    if "error" in d:
        return [f"do-mpc: FAILED: {d['error']}"]
    st = d["step_time_s"]
    out = [
        f"do-mpc {d['version']} (CasADi + IPOPT), the same NMPC problem, closed loop: "
        f"{d['scenario']} scenario, {d['plant']} plant, {d['steps']} steps, first "
        f"{WARMUP_STEPS} dropped; mpc.make_step timed",
        f"{'do-mpc':<16}{_t(st['median']):>10}{_t(st['p99']):>10}{_t(st['max']):>10}  "
        f"IPOPT iter {d['iterations']['median']:g}/{d['iterations']['max']}, failed "
        f"{d['failed_solves']}, setup {d['setup_s']:.2f} s, peak RSS MB {_mem_text(d['memory'])}",
        f"{'':16}of which inside CasADi's nlpsol call (IPOPT + CasADi evaluations): median "
        f"{_t(d.get('nlpsol_wall_median_s'))}; the rest is do-mpc's Python around it",
    ]
    ours = d["ours_same_loop_median_s"]
    for key, med in ours.items():
        ratio = d["ratio"].get(key)
        tail = ""
        if key == "nmpc-rti/daqp":
            tail = f"   target >= {TARGET_DOMPC_RATIO:g}x {d['verdict']}"
        elif key == RTI_M5.key:
            tail = "   (ours in do-mpc's shape: 5 free moves" + (
                ", rpy errors)" if "orientation_error" in RTI_M5.overrides else ")"
            )
        elif key == "nmpc-ipopt":
            tail = "   (ours through IPOPT; our NLP also has rate and output bounds)"
        out.append(
            f"  ratio do-mpc / {key:<16} = {ratio:8.1f}x  (ours {_t(med)} on the same loop){tail}"
        )
    out.append(
        "  differences: do-mpc's 5 moves are all free (ours: m = 3, blocked); its NLP "
        "has MV bounds only (ours adds"
    )
    out.append(
        "  MV-rate bounds and soft output bounds); its angle errors are wrapped rpy; "
        "IPOPT at do-mpc's defaults (core/bench.py docstring)"
    )
    return out


# ----------------------------------------------------------------------------- baseline
def quick_medians(keys=None) -> dict[str, float]:
    res = run_bench(quick=True, dompc=False, memory=False, keys=keys, log=lambda _m: None)
    return {k: r["step_time_s"]["median"] for k, r in res["results"].items()}


def record_baseline(path: Path = BASELINE_PATH, repeats: int = 3) -> dict:
    """Run the quick protocol ``repeats`` times; record the median of the medians."""
    rounds = [quick_medians() for _ in range(repeats)]
    medians = {k: float(np.median([r[k] for r in rounds if k in r])) for k in rounds[0]}
    data = {
        "note": "Machine-specific: median step times [s] of `mpclab bench --quick` on the "
        "machine below. tests/test_bench.py fails when a variant's median exceeds "
        f"{REGRESSION_FACTOR:g}x its value here. Re-record after a deliberate change or "
        "on another machine.",
        "how_to_re_record": ".venv/bin/python -m core.bench --record-baseline",
        "recorded_at": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "machine": machine_info(),
        "loadavg": _loadavg(),
        "protocol": protocol(True),
        "repeats": repeats,
        "regression_factor": REGRESSION_FACTOR,
        "median_step_s": medians,
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=2) + "\n")
    return data


def load_baseline(path: Path = BASELINE_PATH) -> dict:
    return json.loads(Path(path).read_text())


def regressions(
    medians: dict[str, float], baseline: dict, factor: float = REGRESSION_FACTOR
) -> dict[str, tuple[float, float]]:
    """Variants whose median exceeds ``factor`` x baseline: key -> (measured, baseline)."""
    out = {}
    for key, base in baseline["median_step_s"].items():
        got = medians.get(key)
        if got is None or got > factor * base:
            out[key] = (got, base)
    return out


# ---------------------------------------------------------------------------------- main
def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def main(json_path: Path | None = None, quick: bool = False, dompc: bool = True) -> int:
    """`mpclab bench`: print the table; write JSON when asked. Exit 1 if a variant broke."""
    res = run_bench(quick=quick, dompc=dompc)
    print(format_table(res), flush=True)
    if json_path is not None:
        json_path = Path(json_path)
        json_path.parent.mkdir(parents=True, exist_ok=True)
        json_path.write_text(json.dumps(res, indent=2, default=_json_default) + "\n")
        print(f"JSON: {json_path}")
    return 1 if res["errors"] else 0


def _cli(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m core.bench", description=__doc__.split("\n")[0])
    ap.add_argument("--json", type=Path, help="write the results as JSON here")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--no-dompc", action="store_true")
    ap.add_argument(
        "--record-baseline",
        nargs="?",
        const=BASELINE_PATH,
        type=Path,
        metavar="FILE",
        help=f"record the quick medians (default {BASELINE_PATH})",
    )
    ap.add_argument("--memory-worker", metavar="KEY", help=argparse.SUPPRESS)
    ap.add_argument("--steps", type=int, default=MEMORY_STEPS_QUICK, help=argparse.SUPPRESS)
    ap.add_argument("--out", type=Path, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.memory_worker:
        _memory_worker(args.memory_worker, args.steps, args.out)
        return 0
    if args.record_baseline:
        data = record_baseline(args.record_baseline)
        for k, v in data["median_step_s"].items():
            print(f"{k:<16} {_t(v):>10}")
        print(f"baseline: {args.record_baseline}")
        return 0
    return main(args.json, args.quick, not args.no_dompc)


if __name__ == "__main__":
    raise SystemExit(_cli())
