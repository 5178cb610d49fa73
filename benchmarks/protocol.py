"""The bench protocol: step counts, warm-up, the project's targets, the JSON schema name."""

from __future__ import annotations

from mpclab.bench.scenarios import SCENARIO_NAMES
from mpclab.core.controllers import MPCConfig
from mpclab.core.plant import PLANT_KINDS

SCHEMA = "mpclab-bench/1"

WARMUP_STEPS = 20  # dropped at the start of every run
STEPS_FULL = 300  # control periods per run (T = 0.01 s: 3 s simulated)
STEPS_QUICK = 200
STEPS_QUICK_IPOPT = 50
MEMORY_STEPS_FULL = 100
MEMORY_STEPS_QUICK = 30
REGRESSION_FACTOR = 3.0  # a variant fails the check above this x its baseline median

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


def protocol(quick: bool) -> dict:
    """What a run measures, as recorded in its JSON and in the baseline."""
    return {
        "quick": quick,
        "scenarios": ["standard"] if quick else list(SCENARIO_NAMES),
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
