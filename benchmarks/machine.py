"""The machine a run was measured on: CPU, Python, package versions, git commit, load."""

from __future__ import annotations

import contextlib
import platform
import subprocess
import time
from importlib import metadata, resources
from pathlib import Path

import psutil

PACKAGES = ("numpy", "scipy", "casadi", "daqp", "osqp", "pin", "do-mpc")


def package_version(dist: str) -> str | None:
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return None


def _cpu_model() -> str:
    # psutil reports CPU counts and frequencies, not the model name: that stays
    # /proc/cpuinfo's "model name" on Linux, platform.processor() elsewhere.
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    return platform.processor() or ""


def _cpu_freq_mhz() -> float | None:
    with contextlib.suppress(Exception):
        freq = psutil.cpu_freq()
        if freq is not None and freq.current:
            return round(float(freq.current), 1)
    return None


def _git(root: Path, *args: str) -> str | None:
    with contextlib.suppress(Exception):
        out = subprocess.run(
            ["git", *args], cwd=root, capture_output=True, text=True, timeout=5
        ).stdout.strip()
        return out
    return None


def git_commit() -> str | None:
    """Short commit of the checkout the measured code (mpclab.core, mpclab.urdf) lives in,
    with ``+dirty`` when that code has uncommitted changes; None outside a checkout."""
    core = Path(str(resources.files("mpclab.core")))
    urdf = Path(str(resources.files("mpclab.urdf")))
    root = core.parent
    if not (root / ".git").exists():  # installed, or a parent directory's repository
        return None
    commit = _git(root, "rev-parse", "--short", "HEAD") or None
    dirty = _git(root, "status", "--porcelain", "--untracked-files=no", "--", str(core), str(urdf))
    if commit and dirty:
        commit += "+dirty"
    return commit


def machine_info() -> dict:
    return {
        "cpu": _cpu_model(),
        "cpus": psutil.cpu_count(logical=True),
        "cpu_freq_mhz": _cpu_freq_mhz(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "git_commit": git_commit(),
        "packages": {d: package_version(d) for d in PACKAGES},
    }


def loadavg() -> list[float] | None:
    """The 1, 5 and 15 min load averages (psutil emulates them where the OS has none)."""
    try:
        return [round(v, 2) for v in psutil.getloadavg()]
    except (OSError, AttributeError):
        return None


def _reference_work(n: int) -> float:
    """What a controller step is made of, without the project's code: Python calls and
    attribute reads, ufuncs on 6-vectors, small matrix products, a small dict a step."""
    import numpy as np

    a = np.linspace(0.1, 1.0, 6)
    m = np.eye(6) + 0.01
    lo, hi = -np.ones(6), np.ones(6)
    out = np.empty(6)
    acc = 0.0
    for i in range(n):
        b = m @ a
        np.minimum(np.maximum(b, lo, out=out), hi, out=out)
        acc += float(out @ out) + len({"k": i, "v": acc})
        a[i % 6] = 0.1 + (i % 7) * 0.01
    return acc


def reference_s(repeats: int = 7, n: int = 2000) -> float:
    """This machine's speed at the kind of work a step does [s]: the fastest of ``repeats``
    runs of a fixed workload (the fastest: a run slowed by a neighbour says nothing of the
    machine). A baseline records it, so that a check on another machine, or on this one
    while its host is slow, scales the recorded step times by it."""
    _reference_work(200)
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        _reference_work(n)
        best = min(best, time.perf_counter() - t)
    return best
