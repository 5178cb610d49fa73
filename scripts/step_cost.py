"""What a session step costs when N sessions are stepped in one thread, as the scheduler
steps them (round robin, every session once a turn), without the server around it.

    .venv/bin/python scripts/step_cost.py [--mode nmpc] [--sessions 40] [--turns 1000]
    .venv/bin/python scripts/step_cost.py --mode nmpc --sessions 40 --realtime 30

Makes N sessions of ``--mode`` (one controller, or ``race``), steps each 50 times to warm
up, then runs ``--turns`` turns (every 250 turns each session gets a new target a few cm
away, so the controllers work) and prints the wall time of a session step, the share of it
in core's ``Simulation.step`` (controller, plant, kinematics, recorder) and the rest (the
session's stream row and move buffer), and the turn's median and p99 [ms]. Against
``scripts/capacity.py`` (the same sessions inside the server, with their clients) the
difference is what the server's other threads and the host take from the loop.

``--realtime S`` then runs the same sessions for S s on the server's own scheduler
(:class:`mpclab.app.sessions.Scheduler`: one thread, every session on its 100 Hz schedule), in
this process with nothing else in it, each session given a new target every ``--move-every``
s (staggered), and prints what ``GET /api/server`` would: steps, late steps, resyncs, the
largest lag, with this process's CPU in cores and the share of the machine's CPU its
hypervisor stole meanwhile. That is the loop with a process of its own: what it holds
when no event loop, stream or metrics shares its GIL.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import numpy as np
from mpclab.app.security import cpu_shares, host_cpu
from mpclab.app.sessions import MODES, Scheduler, Session
from mpclab.core.native import single_threaded_blas
from mpclab.core.simulation import Simulation


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="scripts/step_cost.py", description=__doc__.split("\n")[0])
    p.add_argument("--mode", choices=MODES, default="nmpc")
    p.add_argument("--sessions", type=int, default=40)
    p.add_argument("--turns", type=int, default=1000)
    p.add_argument("--realtime", type=float, default=0.0, help="s on the scheduler (0: none)")
    p.add_argument("--move-every", type=float, default=5.0, help="s between a session's targets")
    a = p.parse_args(argv)
    if not (1 <= a.sessions <= 200 and 1 <= a.turns <= 100_000):
        p.error("--sessions 1 to 200, --turns 1 to 100000")
    if not (0 <= a.realtime <= 3600 and a.move_every > 0):
        p.error("--realtime 0 to 3600 s, --move-every > 0")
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
    if a.realtime > 0:
        r = realtime(sessions, a.realtime, a.move_every)
        print(
            f"{a.mode} x {a.sessions} on the scheduler for {r['wall_s']:.0f} s: {r['steps']} "
            f"steps, late {r['late_steps']} ({100 * r['late_fraction']:.2f} %), resyncs "
            f"{r['resyncs']}, max lag {1e3 * r['max_lag_s']:.0f} ms; this process's CPU "
            f"{r['cpu_cores']:.2f} cores, host CPU stolen {100 * r['steal']:.1f} %"
        )
    return 0


def realtime(sessions: list[Session], seconds: float, move_every: float) -> dict:
    """The sessions on one Scheduler for ``seconds``, new targets every ``move_every`` s."""
    scheduler = Scheduler()
    for s in sessions:
        scheduler.add(s)
    poses = [s.primary.sim.target.copy() for s in sessions]
    host0, cpu0 = host_cpu(), os.times()
    t0 = time.monotonic()
    scheduler.start()
    try:
        k = 0
        slot = move_every / len(sessions)  # the sessions' moves, staggered over the period
        while (now := time.monotonic()) < t0 + seconds:
            time.sleep(min(slot, t0 + seconds - now))
            i = k % len(sessions)
            target = poses[i].copy()
            if (k // len(sessions)) % 2 == 0:  # out 4 cm and back, alternating
                target[:3] += (0.04, -0.04, 0.02)
            sessions[i].set_target(target)
            k += 1
    finally:
        scheduler.stop()
    wall = time.monotonic() - t0
    cpu1 = os.times()
    st = scheduler.stats
    return {
        "wall_s": wall,
        "steps": st.steps,
        "late_steps": st.late_steps,
        "late_fraction": st.late_steps / st.steps if st.steps else 0.0,
        "resyncs": st.resyncs,
        "max_lag_s": st.max_lag_s,
        "cpu_cores": (cpu1.user + cpu1.system - cpu0.user - cpu0.system) / wall,
        "steal": cpu_shares(host0, host_cpu()).get("steal", 0.0),
    }


if __name__ == "__main__":
    raise SystemExit(main())
