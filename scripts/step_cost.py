"""What a session step costs when N sessions are stepped in one thread, as the scheduler
steps them (round robin, every session once a turn), without the server around it.

    .venv/bin/python scripts/step_cost.py [--mode nmpc] [--sessions 40] [--turns 1000]

Makes N sessions of ``--mode`` (one controller, or ``race``), steps each 50 times to warm
up, then runs ``--turns`` turns (every 250 turns each session gets a new target a few cm
away, so the controllers work) and prints the wall time of a session step, the share of it
in core's ``Simulation.step`` (controller, plant, kinematics, recorder) and the rest (the
session's stream row and move buffer), and the turn's median and p99 [ms]. Against
``scripts/capacity.py`` (the same sessions inside the server, with their clients) the
difference is what the server's other threads and the host take from the loop.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
from mpclab.app.sessions import MODES, Session
from mpclab.core.native import single_threaded_blas
from mpclab.core.simulation import Simulation


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="scripts/step_cost.py", description=__doc__.split("\n")[0])
    p.add_argument("--mode", choices=MODES, default="nmpc")
    p.add_argument("--sessions", type=int, default=40)
    p.add_argument("--turns", type=int, default=1000)
    a = p.parse_args(argv)
    if not (1 <= a.sessions <= 200 and 1 <= a.turns <= 100_000):
        p.error("--sessions 1 to 200, --turns 1 to 100000")
    single_threaded_blas()  # as the scheduler's thread
    sessions = [Session(f"s{i}", f"f{i}", mode=a.mode) for i in range(a.sessions)]
    for s in sessions:
        s.step_now(50)
    in_core = [0.0]
    step = Simulation.step

    def timed(self):
        t = time.perf_counter()
        out = step(self)
        in_core[0] += time.perf_counter() - t
        return out

    Simulation.step = timed  # type: ignore[method-assign]
    rng = np.random.default_rng(0)
    turns = []
    for k in range(a.turns):
        if k % 250 == 125:
            for s in sessions:
                target = s.primary.sim.target.copy()
                target[:3] += rng.uniform(-0.03, 0.03, 3)
                s.set_target(target)
        t = time.perf_counter()
        for s in sessions:
            s.step()
        turns.append(time.perf_counter() - t)
    Simulation.step = step  # type: ignore[method-assign]
    n = a.turns * a.sessions
    total = sum(turns)
    print(
        f"{a.mode} x {a.sessions}: {total / n * 1e6:.1f} us a session step (core's "
        f"Simulation.step {in_core[0] / n * 1e6:.1f} us, the session's own "
        f"{(total - in_core[0]) / n * 1e6:.1f} us); a turn {statistics.median(turns) * 1e3:.2f} "
        f"ms median, {float(np.percentile(turns, 99)) * 1e3:.2f} ms p99"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
