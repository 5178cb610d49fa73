"""The do-mpc peer: our NMPC problem written in do-mpc (CasADi + IPOPT), run closed loop on
the ideal plant with ``make_step`` timed. What differs from ours: README.md."""

from __future__ import annotations

import gc
import math
import time
import warnings

import numpy as np
from mpclab.bench.machine import package_version
from mpclab.bench.measure import quiet_output, stats
from mpclab.bench.protocol import STEPS_FULL, WARMUP_STEPS
from mpclab.bench.scenarios import DEG, STANDARD, Scenario
from mpclab.core.controllers import MPCConfig
from mpclab.core.plant import IdealPlant
from mpclab.core.robot import Robot, default_model, pose_error


def dompc_available() -> tuple[bool, str]:
    """(True, version) when do-mpc imports, else (False, why and how to install it)."""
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
    return True, package_version("do-mpc") or "unknown"


def tool_pose(q_sx):
    """tool0 pose of a CasADi SX joint vector: the project's chain, unchanged."""
    from mpclab.core.kinematics_casadi import tool_pose_expression

    return tool_pose_expression(default_model(), q_sx)


def build_dompc(target, config: MPCConfig | None = None, robot: Robot | None = None):
    """The NMPC problem in do-mpc (README.md, "do-mpc comparison"); returns the set-up MPC.
    ``target``: x, y, z [m], roll, pitch, yaw [rad]."""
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


def run_dompc(
    steps: int = STEPS_FULL, warmup: int = WARMUP_STEPS, scenario: Scenario = STANDARD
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
        "version": package_version("do-mpc"),
        "scenario": scenario.name,
        "plant": "ideal",
        "steps": steps,
        "setup_s": setup_s,
        "step_time_s": stats(times[warmup:]),
        "iterations": {
            "median": float(np.median(iters[warmup:])),
            "max": int(np.max(iters[warmup:])),
        },
        "nlpsol_wall_median_s": float(np.median(inside[warmup:])),
        "failed_solves": int(np.sum(~ok[warmup:])),
        "final_pos_err_mm": float(np.linalg.norm(err[:3]) * 1e3),
        "final_ang_err_deg": float(np.max(np.abs(err[3:])) / DEG),
    }
