"""How many classroom sessions the server holds in real time on this machine.

    .venv/bin/python scripts/capacity.py --mode ampc --sessions 4 8 12 16
    .venv/bin/python scripts/capacity.py --mode nmpc --sessions 4 8 12
    .venv/bin/python scripts/capacity.py --mode race --sessions 2 4 6

Starts a real server on loopback (``python -m mpclab.app.server``, what ``mpclab serve``
runs, by :mod:`mpclab.app.launcher`: free ports, ``MPCLAB_MAX_SESSIONS`` raised to the
largest count asked for), then for each count N: opens N sessions in ``--mode`` (one
controller, or ``race``: the three at once), polls each one's state as the page does (every
150 ms, ``since`` the last sample, with the live Table 3 every 2 s), gives each a new target
every ``--move-every`` s (the standard scenario's target and a second pose, alternating, so
the controllers work rather than idle at rest), and after ``--warmup`` s counts over
``--window`` s the steps, late steps (a step whose start slipped by more than one 10 ms
period) and resyncs of every session's loop (``state.loop``). A count is held in real time
when the late steps stay under ``--max-late-fraction`` of the steps and no loop resynced.
The sessions are closed before the next count. Prints a table, or JSON with ``--json``; exit
status 0.

The polling client runs on the same machine and takes some of its CPU: the figures are a
lower bound for students whose browsers run elsewhere.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import time

import httpx
from mpclab.app.launcher import ServerProcess

POLL_S = 0.15  # the classroom page's poll period
TABLE_EVERY_S = 2.0  # and how often it asks for the live Table 3
TARGETS = (  # m and deg, as POST .../target takes them
    {"x": 0.40, "y": 0.20, "z": 0.40, "roll": 180.0, "pitch": 0.0, "yaw": 150.0},
    {"x": 0.35, "y": -0.15, "z": 0.45, "roll": 170.0, "pitch": 20.0, "yaw": -160.0},
)
MAX_SESSIONS = 64


async def _session(client: httpx.AsyncClient, mode: str) -> str:
    r = await client.post("/api/classroom/sessions")
    r.raise_for_status()
    sid = r.json()["id"]
    (
        await client.post(f"/api/classroom/sessions/{sid}/mode", json={"mode": mode})
    ).raise_for_status()
    return sid


async def _drive(client, sid: str, stop: asyncio.Event, move_every: float, offset: float):
    """Poll like the page; move the target every move_every s."""
    since, k = 0, 0
    next_move = time.monotonic() + offset
    last_table = -TABLE_EVERY_S
    while not stop.is_set():
        now = time.monotonic()
        with_table = now - last_table > TABLE_EVERY_S
        if with_table:
            last_table = now
        r = await client.get(
            f"/api/classroom/sessions/{sid}/state",
            params={"since": since, "table": str(with_table).lower()},
        )
        if r.status_code == 200:
            since = r.json().get("seq", since)
        if time.monotonic() >= next_move:
            await client.post(f"/api/classroom/sessions/{sid}/target", json=TARGETS[k % 2])
            k += 1
            next_move += move_every
        await asyncio.sleep(POLL_S)


async def _loops(client, sids) -> dict[str, dict]:
    out = {}
    for sid in sids:
        r = await client.get(f"/api/classroom/sessions/{sid}/state")
        r.raise_for_status()
        out[sid] = r.json()["loop"]
    return out


async def measure(
    base: str, mode: str, n: int, warmup: float, window: float, move_every: float
) -> dict:
    limits = httpx.Limits(max_connections=n + 4)
    async with httpx.AsyncClient(
        base_url=base, timeout=30.0, limits=limits, trust_env=False
    ) as client:
        sids = [await _session(client, mode) for _ in range(n)]
        stop = asyncio.Event()
        tasks = [
            asyncio.create_task(_drive(client, sid, stop, move_every, move_every * i / max(n, 1)))
            for i, sid in enumerate(sids)
        ]
        try:
            await asyncio.sleep(warmup)
            a = await _loops(client, sids)
            w0 = time.monotonic()
            await asyncio.sleep(window)
            b = await _loops(client, sids)
            wall = time.monotonic() - w0
        finally:
            stop.set()
            await asyncio.gather(*tasks, return_exceptions=True)
            for sid in sids:
                await client.delete(f"/api/classroom/sessions/{sid}")
    steps = sum(b[s]["steps"] - a[s]["steps"] for s in sids)
    late = sum(b[s]["late_steps"] - a[s]["late_steps"] for s in sids)
    resyncs = sum(b[s]["resyncs"] - a[s]["resyncs"] for s in sids)
    return {
        "mode": mode,
        "sessions": n,
        "window_s": wall,
        "steps": steps,
        "steps_expected": round(n * wall / 0.01),
        "late_steps": late,
        "late_fraction": late / steps if steps else None,
        "resyncs": resyncs,
        "worst_session_late_fraction": max(
            (b[s]["late_steps"] - a[s]["late_steps"]) / max(b[s]["steps"] - a[s]["steps"], 1)
            for s in sids
        ),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="scripts/capacity.py", description=__doc__.split("\n")[0])
    p.add_argument("--mode", choices=("lmpc", "ampc", "nmpc", "race"), default="ampc")
    p.add_argument("--sessions", type=int, nargs="+", default=[4, 8, 12, 16])
    p.add_argument("--warmup", type=float, default=10.0, help="s before the window")
    p.add_argument("--window", type=float, default=60.0, help="s measured per count")
    p.add_argument("--move-every", type=float, default=5.0, help="s between target changes")
    p.add_argument("--max-late-fraction", type=float, default=0.01)
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    if not all(1 <= n <= MAX_SESSIONS for n in a.sessions):
        p.error(f"--sessions: 1 to {MAX_SESSIONS}")
    if not (a.warmup >= 0 and a.window > 0 and a.move_every > 0):
        p.error("--warmup >= 0, --window > 0, --move-every > 0")
    results = []
    with ServerProcess(env={"MPCLAB_MAX_SESSIONS": str(max(a.sessions))}) as server:
        for n in a.sessions:
            r = asyncio.run(measure(server.base, a.mode, n, a.warmup, a.window, a.move_every))
            r["real_time"] = bool(
                r["resyncs"] == 0
                and r["late_fraction"] is not None
                and r["late_fraction"] <= a.max_late_fraction
            )
            results.append(r)
            if not a.json:
                print(
                    f"{a.mode:5s} {n:3d} sessions: {r['steps']:7d} steps "
                    f"({r['steps_expected']} expected), late {r['late_steps']:6d} "
                    f"({100 * (r['late_fraction'] or 0):5.2f} %, worst session "
                    f"{100 * r['worst_session_late_fraction']:5.2f} %), resyncs "
                    f"{r['resyncs']}: {'real time' if r['real_time'] else 'NOT real time'}",
                    flush=True,
                )
    held = [r["sessions"] for r in results if r["real_time"]]
    if a.json:
        print(json.dumps({"results": results, "held": max(held) if held else 0}, indent=1))
    else:
        print(
            f"held in real time (late <= {100 * a.max_late_fraction:g} %, no resync): "
            f"{max(held) if held else 0} sessions of {a.mode}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
