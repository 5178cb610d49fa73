"""The step-time baseline (``baseline.json``, package data of mpclab.bench): record it, load
it, and list the variants whose quick median regressed past a factor of it."""

from __future__ import annotations

import datetime as _dt
import json
from importlib import resources
from importlib.abc import Traversable
from pathlib import Path

import numpy as np
from mpclab.bench.machine import loadavg, machine_info, reference_s
from mpclab.bench.protocol import REGRESSION_FACTOR, protocol
from mpclab.bench.runner import run_bench

BASELINE_NAME = "baseline.json"
RE_RECORD = ".venv/bin/python -m mpclab.bench --record-baseline"


def baseline_file() -> Traversable:
    """The baseline shipped with the package."""
    return resources.files("mpclab.bench") / BASELINE_NAME


def quick_medians(keys=None) -> dict[str, float]:
    """Median step time [s] of each variant (or of ``keys``) under the quick protocol."""
    res = run_bench(quick=True, dompc=False, memory=False, keys=keys, log=lambda _m: None)
    return {k: r["step_time_s"]["median"] for k, r in res["results"].items()}


def record_baseline(path: Path | str | None = None, repeats: int = 3) -> dict:
    """Run the quick protocol ``repeats`` times; write the median of the medians to ``path``
    (default: the package's own ``baseline.json``, which must then be a file on disk)."""
    if path is None:
        target = baseline_file()
        if not isinstance(target, Path):
            raise ValueError("the package's baseline is not a file on disk: pass a path")
        path = target
    path = Path(path)
    rounds = [quick_medians() for _ in range(repeats)]
    medians = {k: float(np.median([r[k] for r in rounds if k in r])) for k in rounds[0]}
    data = {
        "note": "Median step times [s] of `mpclab bench --quick` on the machine below, with "
        "that machine's reference_s (a fixed workload, bench.machine.reference_s). "
        "tests/test_bench.py fails when a variant's median exceeds "
        f"{REGRESSION_FACTOR:g}x its value here, scaled by the machine's reference_s now "
        "over the one here. Re-record after a deliberate change.",
        "how_to_re_record": RE_RECORD,
        "recorded_at": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "machine": machine_info(),
        "loadavg": loadavg(),
        "protocol": protocol(True),
        "repeats": repeats,
        "regression_factor": REGRESSION_FACTOR,
        "reference_s": reference_s(),
        "median_step_s": medians,
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=2) + "\n")
    return data


def load_baseline(path: Path | str | None = None) -> dict:
    """The baseline at ``path``, default the package's own."""
    source = baseline_file() if path is None else Path(path)
    return json.loads(source.read_text())


def machine_scale(baseline: dict, reference: float | None) -> float:
    """How much slower this machine is than the baseline's at a step's kind of work: this
    machine's reference_s over the one recorded (1 when either is missing)."""
    recorded = baseline.get("reference_s")
    if not (reference and recorded and reference > 0 and recorded > 0):
        return 1.0
    return float(reference) / float(recorded)


def regressions(
    medians: dict[str, float],
    baseline: dict,
    factor: float = REGRESSION_FACTOR,
    reference: float | None = None,
) -> dict[str, tuple[float, float]]:
    """Variants whose median exceeds ``factor`` x baseline, the baseline scaled to this
    machine by ``reference`` (its :func:`reference_s`; see :func:`machine_scale`): key ->
    (measured, scaled baseline). A variant of the baseline missing from ``medians`` counts
    as regressed."""
    scale = machine_scale(baseline, reference)
    out = {}
    for key, recorded in baseline["median_step_s"].items():
        base = recorded * scale
        got = medians.get(key)
        if got is None or got > factor * base:
            out[key] = (got, base)
    return out
