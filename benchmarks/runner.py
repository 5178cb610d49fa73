"""The timed closed loops: one variant over scenarios and plants, and the whole bench run."""

from __future__ import annotations

import datetime as _dt
import gc
import sys
import time

import numpy as np
from mpclab.bench.dompc import dompc_available, run_dompc
from mpclab.bench.machine import loadavg, machine_info
from mpclab.bench.measure import quiet_output, stats, verdict
from mpclab.bench.memory import measure_memory
from mpclab.bench.protocol import (
    SCHEMA,
    STEPS_FULL,
    TARGET_DOMPC_RATIO,
    TARGET_MEDIAN_S,
    TARGET_P99_S,
    WARMUP_STEPS,
    protocol,
)
from mpclab.bench.scenarios import DEG, STANDARD, Scenario, check_scenarios, scenario, scenarios
from mpclab.bench.variants import RTI_M5, VARIANTS, Variant
from mpclab.core.controllers import MPCConfig
from mpclab.core.plant import PLANT_KINDS
from mpclab.core.robot import pose_error
from mpclab.core.simulation import Simulation, SimulationConfig


def _run_scenario(sim: Simulation, sc: Scenario, steps: int, warmup: int) -> dict:
    sim.set_target(sc.target)
    sim.reset(sc.start_q())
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
    scenario_list: tuple[Scenario, ...] | None = None,
    plants=PLANT_KINDS,
    steps: int = STEPS_FULL,
    warmup: int = WARMUP_STEPS,
) -> dict:
    """Time one variant on the given scenarios (default: all) and plants; return its row."""
    if steps <= warmup:
        raise ValueError("steps must exceed the warm-up")
    scenario_list = scenarios() if scenario_list is None else tuple(scenario_list)
    T = MPCConfig().sample_time_s
    runs: dict[tuple[str, str], dict] = {}
    build_s = {}
    with quiet_output():
        for plant in plants:
            t0 = time.perf_counter()
            sim = Simulation(
                SimulationConfig(controller=variant.controller, plant=plant, mpc=variant.config()),
                start_q=scenario_list[0].start_q(),
                target=scenario_list[0].target,
            )
            build_s[plant] = time.perf_counter() - t0
            for sc in scenario_list:
                runs[(sc.name, plant)] = _run_scenario(sim, sc, steps, warmup)

    def cat(k, sel=lambda key: True):
        return np.concatenate([r[k] for key, r in runs.items() if sel(key)])

    solve = cat("solve")
    iters = cat("iterations")
    step = stats(solve)
    rtf = {}
    for plant in plants:
        loop = cat("loop", lambda key, p=plant: key[1] == p)
        rtf[plant] = float(len(loop) * T / loop.sum()) if loop.sum() > 0 else None
    per_scenario = {}
    for sc in scenario_list:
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
            "median": verdict(step["median"], target),
            "p99": verdict(step["p99"], TARGET_P99_S),
        },
        "per_scenario": per_scenario,
        "memory": None,
    }


def run_bench(
    quick: bool = False, dompc: bool = True, memory: bool = True, keys=None, log=None
) -> dict:
    """Run the bench and return its JSON-able result (README.md says what is in it)."""
    log = log or (lambda msg: print(msg, file=sys.stderr, flush=True))
    wall0 = time.perf_counter()
    proto = protocol(quick)
    used = tuple(scenario(n) for n in proto["scenarios"])
    variants = [v for v in VARIANTS if keys is None or v.key in keys]
    out = {
        "schema": SCHEMA,
        "quick": quick,
        "recorded_at": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "machine": machine_info(),
        "loadavg_before": loadavg(),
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
    for sc in scenarios():
        out["scenarios"][sc.name] = {
            "description": sc.description,
            "start_deg": list(sc.start_deg),
            "target": [float(v) for v in sc.target],
            "used": sc in used,
            **reach[sc.name],
        }
    for v in variants:
        steps = proto["steps_per_run_ipopt"] if v.family == "nmpc-ipopt" else proto["steps_per_run"]
        t0 = time.perf_counter()
        try:
            out["results"][v.key] = run_variant(v, used, PLANT_KINDS, steps, WARMUP_STEPS)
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
    out["loadavg_after"] = loadavg()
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
    std = STANDARD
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
