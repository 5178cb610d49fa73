"""Peak resident memory of each variant, built and run in a fresh worker process
(``python -m mpclab.bench --memory-worker KEY``), C-side solver memory included."""

from __future__ import annotations

import contextlib
import gc
import json
import subprocess
import sys
import tempfile
import warnings
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import psutil

MB = 1024.0 * 1024.0


def rss_bytes() -> int:
    """Resident set size of this process [bytes] (Linux: VmRSS)."""
    return int(psutil.Process().memory_info().rss)


def peak_rss_bytes() -> int | None:
    """Peak resident set size of this process since start or the last
    :func:`reset_peak_rss` [bytes], or None where no such reading exists."""
    info = psutil.Process().memory_info()
    if hasattr(info, "peak_wset"):  # Windows: psutil reports the peak working set
        return int(info.peak_wset)
    # psutil has no peak-RSS field on Linux: VmHWM is read from /proc/self/status.
    with contextlib.suppress(OSError, ValueError, IndexError):
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) * 1024  # kB
    return None


def reset_peak_rss() -> bool:
    """Reset the kernel's peak-RSS mark (VmHWM) of this process (Linux >= 4.0). psutil has
    no equivalent, so this writes /proc/self/clear_refs; False where that is unavailable."""
    try:
        Path("/proc/self/clear_refs").write_text("5")
    except OSError:
        return False
    return True


def _ru_maxrss_bytes() -> int | None:
    """``getrusage`` peak RSS [bytes] (KiB on Linux, bytes on macOS); None without it."""
    try:
        import resource
    except ImportError:
        return None
    maxrss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return int(maxrss if sys.platform == "darwin" else maxrss * 1024)


def memory_worker(key: str, steps: int, out: Path) -> None:
    """Body of ``python -m mpclab.bench --memory-worker KEY``: build and run the variant
    ``KEY`` (or ``"dompc"``) for ``steps`` steps, write its peak RSS as JSON to ``out``."""
    import casadi  # noqa: F401  (the stack is imported before the baseline is taken)
    import daqp  # noqa: F401
    import osqp  # noqa: F401
    from mpclab.bench.dompc import run_dompc
    from mpclab.bench.measure import quiet_output
    from mpclab.bench.scenarios import STANDARD
    from mpclab.bench.variants import RTI_M5, VARIANT_BY_KEY
    from mpclab.core.robot import Robot
    from mpclab.core.simulation import Simulation, SimulationConfig

    if key == "dompc":
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            import do_mpc  # noqa: F401
    Robot().pose(np.zeros(6))
    gc.collect()
    before = rss_bytes()
    reset = reset_peak_rss()
    if key == "dompc":
        run_dompc(steps, warmup=0)
    else:
        variant = VARIANT_BY_KEY.get(key, RTI_M5)
        with quiet_output():
            sim = Simulation(
                SimulationConfig(
                    controller=variant.controller, plant="ideal", mpc=variant.config()
                ),
                start_q=STANDARD.start_q(),
                target=STANDARD.target,
            )
            for _ in range(steps):
                sim.step()
    hwm = peak_rss_bytes() if reset else None
    # Only a fallback: a child keeps its parent's mark across exec, so in a worker started
    # by a large bench process ru_maxrss reports the parent's peak.
    peak = hwm if hwm is not None else _ru_maxrss_bytes()
    out.write_text(
        json.dumps(
            {
                "peak_rss_mb": None if peak is None else peak / MB,
                "growth_mb": None if hwm is None else max(hwm - before, 0) / MB,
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

    def one(key):
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp) / "mem.json"
            cmd = [
                sys.executable,
                "-m",
                "mpclab.bench",
                "--memory-worker",
                key,
                "--steps",
                str(steps),
                "--out",
                str(out),
            ]
            try:
                proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
            except subprocess.TimeoutExpired:
                return key, {"error": "timeout"}
            if proc.returncode != 0 or not out.exists():
                tail = (proc.stderr or "").strip().splitlines()[-1:] or ["no output"]
                return key, {"error": f"worker exit {proc.returncode}: {tail[0]}"}
            return key, json.loads(out.read_text())

    with ThreadPoolExecutor(max_workers=jobs) as pool:
        return dict(pool.map(one, list(keys)))
