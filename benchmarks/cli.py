"""`mpclab bench` and ``python -m mpclab.bench``: print the table, write JSON, re-record the
baseline, and the hidden ``--memory-worker`` entry point of the memory workers."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from mpclab.bench.baseline import BASELINE_NAME, record_baseline
from mpclab.bench.memory import memory_worker
from mpclab.bench.protocol import MEMORY_STEPS_QUICK
from mpclab.bench.runner import run_bench
from mpclab.bench.table import fmt_time, format_table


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


def cli(argv=None) -> int:
    """``python -m mpclab.bench [--quick] [--no-dompc] [--json FILE] [--record-baseline FILE]``."""
    ap = argparse.ArgumentParser(
        prog="python -m mpclab.bench",
        description="What one controller step costs, and how fast the closed loop runs.",
    )
    ap.add_argument("--json", type=Path, help="write the results as JSON here")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--no-dompc", action="store_true")
    ap.add_argument(
        "--record-baseline",
        nargs="?",
        const="",
        default=None,
        metavar="FILE",
        help=f"record the quick medians (default: the package's {BASELINE_NAME})",
    )
    ap.add_argument("--memory-worker", metavar="KEY", help=argparse.SUPPRESS)
    ap.add_argument("--steps", type=int, default=MEMORY_STEPS_QUICK, help=argparse.SUPPRESS)
    ap.add_argument("--out", type=Path, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.memory_worker:
        if args.out is None:
            ap.error("--memory-worker needs --out FILE")
        memory_worker(args.memory_worker, args.steps, args.out)
        return 0
    if args.record_baseline is not None:
        path = Path(args.record_baseline) if args.record_baseline else None
        data = record_baseline(path)
        for k, v in data["median_step_s"].items():
            print(f"{k:<16} {fmt_time(v):>10}")
        print(f"baseline: {path if path is not None else BASELINE_NAME + ' (package data)'}")
        return 0
    return main(args.json, args.quick, not args.no_dompc)
