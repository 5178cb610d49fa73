"""Compare: LMPC, AMPC and NMPC on the same move, faster than real time, in a child process.

A child process (not a thread) so that the live loop keeps its real-time schedule: the
comparison runs on the other core instead of competing for the GIL.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import threading
import time
from dataclasses import replace

import numpy as np
from mpclab.app.workers import end_worker, own_process_group
from mpclab.core.controllers import CONTROLLER_NAMES
from mpclab.core.simulation import Simulation, SimulationConfig

log = logging.getLogger("mpclab.compare")

DECIMATE = 5  # samples of the overlay plot: every 5th (20 Hz)


def _worker(config: SimulationConfig, start_q, target, duration_s: float, names, queue) -> None:
    from mpclab.core.report import make_run_record

    own_process_group()  # stopped with the compiler a new horizon may have started
    try:
        records = {}
        for k, name in enumerate(names):
            queue.put(("progress", name, k / len(names)))
            sim = Simulation(replace(config, controller=name), start_q=start_q, target=target)

            def progress(frac, k=k, name=name):
                queue.put(("progress", name, (k + frac) / len(names)))

            sim.run(duration_s, progress=progress)
            records[name] = make_run_record(sim)
        queue.put(("done", records))
    except Exception as exc:  # reported to the page, never raised into the parent
        queue.put(("error", f"{type(exc).__name__}: {exc}"))


class Comparison:
    """State of the latest comparison: idle | running | done | error, progress 0..1."""

    def __init__(self):
        self.lock = threading.Lock()
        self.status = "idle"
        self.progress = 0.0
        self.current: str | None = None
        self.error: str | None = None
        self.records: dict | None = None
        self.move: dict | None = None
        self.wall_time_s: float | None = None
        self._process = None

    def start(
        self, config: SimulationConfig, start_q, target, duration_s: float, names=CONTROLLER_NAMES
    ) -> None:
        with self.lock:
            if self.status == "running":
                raise RuntimeError("a comparison is already running")
            self.status, self.progress, self.current, self.error = "running", 0.0, None, None
            self.records = None
            self.move = {
                "start_q": np.asarray(start_q, float).tolist(),
                "target": np.asarray(target, float).tolist(),
                "duration_s": duration_s,
                "controllers": list(names),
            }
        ctx = mp.get_context("spawn")
        queue = ctx.Queue()
        proc = ctx.Process(
            target=_worker,
            args=(
                config,
                np.asarray(start_q, float),
                np.asarray(target, float),
                duration_s,
                tuple(names),
                queue,
            ),
            daemon=True,
        )
        proc.start()
        self._process = proc
        threading.Thread(
            target=self._collect, args=(proc, queue), daemon=True, name="mpclab-compare"
        ).start()

    def _collect(self, proc, queue) -> None:
        t0 = time.perf_counter()
        while True:
            try:
                kind, *payload = queue.get(timeout=1.0)
            except Exception:
                if not proc.is_alive():
                    with self.lock:
                        self.status = "error"
                        self.error = f"comparison process ended (exit code {proc.exitcode})"
                    return
                continue
            with self.lock:
                if kind == "progress":
                    self.current, self.progress = payload[0], float(payload[1])
                    continue
                if kind == "done":
                    self.records = payload[0]
                    self.status, self.progress = "done", 1.0
                else:
                    self.status, self.error = "error", payload[0]
                self.wall_time_s = time.perf_counter() - t0
            proc.join(5.0)
            return

    def stop(self) -> None:
        if self._process is not None and self._process.is_alive():
            end_worker(self._process)

    def brief(self) -> dict:
        with self.lock:
            return {
                "status": self.status,
                "progress": self.progress,
                "current": self.current,
                "error": self.error,
            }

    def summary(self) -> dict:
        """JSON-safe status, and when done Table 3 and the overlaid responses."""
        from mpclab.core.report import table3_rows

        with self.lock:
            out = {
                "status": self.status,
                "progress": self.progress,
                "current": self.current,
                "error": self.error,
                "move": self.move,
                "wall_time_s": self.wall_time_s,
            }
            records = self.records
        if records:
            out["table3"] = table3_rows(records)
            out["responses"] = {
                name: {
                    "t": rec["t"][::DECIMATE],
                    "y": rec["y"][::DECIMATE],
                    "metrics": rec["metrics"],
                }
                for name, rec in records.items()
            }
        return out
