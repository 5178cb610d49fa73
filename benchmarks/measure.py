"""Measuring helpers: solver output silenced while the loops run, and summary statistics."""

from __future__ import annotations

import contextlib
import ctypes
import os
import sys

import numpy as np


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


def stats(x) -> dict:
    """n, median, p99 and max of a sample (None for an empty one)."""
    x = np.asarray(x, float)
    if len(x) == 0:
        return {"n": 0, "median": None, "p99": None, "max": None}
    return {
        "n": len(x),
        "median": float(np.median(x)),
        "p99": float(np.percentile(x, 99)),
        "max": float(np.max(x)),
    }


def verdict(value, limit) -> str | None:
    """PASS when ``value <= limit``, MISS above, None when either is unknown."""
    if value is None or limit is None:
        return None
    return "PASS" if value <= limit else "MISS"
