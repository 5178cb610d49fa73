"""How many sessions the server holds in real time on this machine.

    .venv/bin/python scripts/capacity.py --mode ampc --sessions 20 30 40 50
    .venv/bin/python scripts/capacity.py --mode nmpc --sessions 20 30 40
    .venv/bin/python scripts/capacity.py --mode race --sessions 5 10 15

Starts a real server on loopback (``python -m mpclab.app.server``, what ``mpclab serve``
runs, by :mod:`mpclab.app.launcher`: free ports, the seat caps raised to the largest count
asked for), then for each count N: opens N sessions in ``--mode`` (one controller, or
``race``: the three at once), follows each as the page does (its WebSocket stream: samples
at 20 Hz, the state at 4 Hz, a race's Table 3 at 1 Hz), gives each a new target every
``--move-every`` s (the standard target and a second pose, alternating, so the controllers
work rather than idle at rest), and after ``--warmup`` s counts over ``--window`` s the
scheduler's steps, late steps (a step whose start slipped by more than one 10 ms period)
and resyncs (``GET /api/server``), the server's RSS (``GET /api/health``), and the loop
time the sessions reserve (``loop_reserved_s``: each session's step cost measured alone,
summed; what the loop's budget, ``MPCLAB_LOOP_BUDGET``, is set from), and the share of the
machine's CPU its hypervisor stole in the window (``host_cpu`` of ``/api/health``: on a
virtual machine that figure varies with its neighbours, and the late steps with it). The
server runs
without that budget unless ``--loop-budget`` gives one, so that a count past it is
measured rather than refused. A count is
held in real time when the late steps stay under ``--max-late-fraction`` of the steps and
nothing resynced. The sessions are closed before the next count. Prints a table, or JSON
with ``--json``; exit status 0.

The following clients run on the same machine and take some of its CPU: the figures are a
lower bound for students whose browsers run elsewhere.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import secrets
import time

import httpx
import websockets
from mpclab.app.launcher import ServerProcess, exit_on_sigterm
from mpclab.app.security import cpu_shares

TARGETS = (  # m and deg, as POST .../target takes them
    {"x": 0.40, "y": 0.20, "z": 0.40, "roll": 180.0, "pitch": 0.0, "yaw": 150.0},
    {"x": 0.35, "y": -0.15, "z": 0.45, "roll": 170.0, "pitch": 20.0, "yaw": -160.0},
)
MAX_SESSIONS = 100
TEACHER_TOKEN = secrets.token_urlsafe(16)
PERIOD_S = 0.01


async def _session(client: httpx.AsyncClient, mode: str) -> str | None:
    """A new session's id, or None when the loop's budget refuses it (503)."""
    # as the teacher (exempt from the per-client rate and seat caps): one client opens all
    r = await client.post(
        "/api/sessions",
        json={"mode": mode, "label": "capacity"},
        headers={"X-Teacher-Token": TEACHER_TOKEN},
    )
    if r.status_code == 503 and "loop" in r.text:
        return None
    r.raise_for_status()
    return r.json()["id"]


async def _follow(ws_base: str, sid: str, stop: asyncio.Event, counts: dict) -> None:
    """Read the session's stream as the page does, until stopped."""
    async with websockets.connect(  # as the teacher: past one address's cap of streams
        f"{ws_base}/api/sessions/{sid}/stream?decimate=2",
        additional_headers={"X-Teacher-Token": TEACHER_TOKEN},
    ) as ws:
        while not stop.is_set():
            try:
                message = await asyncio.wait_for(ws.recv(), 1.0)
            except TimeoutError:
                continue
            counts["messages"] = counts.get("messages", 0) + 1
            counts["bytes"] = counts.get("bytes", 0) + len(message)


async def _move(client, sid: str, stop: asyncio.Event, move_every: float, offset: float):
    k = 0
    next_move = time.monotonic() + offset
    while not stop.is_set():
        await asyncio.sleep(max(0.0, next_move - time.monotonic()))
        if stop.is_set():
            return
        await client.post(f"/api/sessions/{sid}/target", json=TARGETS[k % 2])
        k += 1
        next_move += move_every


async def _server(client) -> dict:
    r = await client.get("/api/server")
    r.raise_for_status()
    return r.json()


async def measure(
    base: str, mode: str, n: int, warmup: float, window: float, move_every: float
) -> dict:
    limits = httpx.Limits(max_connections=n + 4)
    ws_base = base.replace("http://", "ws://")
    async with httpx.AsyncClient(
        base_url=base, timeout=30.0, limits=limits, trust_env=False
    ) as client:
        sids = []
        for _ in range(n):
            sid = await _session(client, mode)
            if sid is None:  # the loop's budget is full: measure the seats it gave
                break
            sids.append(sid)
        n = len(sids)
        stop = asyncio.Event()
        counts: dict = {}
        tasks = [asyncio.create_task(_follow(ws_base, sid, stop, counts)) for sid in sids]
        tasks += [
            asyncio.create_task(_move(client, sid, stop, move_every, move_every * i / n))
            for i, sid in enumerate(sids)
        ]
        try:
            await asyncio.sleep(warmup)
            a = await _server(client)
            health0 = (await client.get("/api/health")).json()
            cpu0 = health0.get("host_cpu", {})
            m0 = counts.get("messages", 0)
            w0 = time.monotonic()
            await asyncio.sleep(window)
            b = await _server(client)
            wall = time.monotonic() - w0
            health = (await client.get("/api/health")).json()
            m1 = counts.get("messages", 0)
        finally:
            stop.set()
            await asyncio.gather(*tasks, return_exceptions=True)
            for sid in sids:
                await client.delete(f"/api/sessions/{sid}")
    steps = b["steps"] - a["steps"]
    late = b["late_steps"] - a["late_steps"]
    return {
        "mode": mode,
        "sessions": n,  # seated (fewer than asked when the loop's budget refused the rest)
        "window_s": wall,
        "steps": steps,
        "steps_expected": round((n + 1) * wall / PERIOD_S),  # + the shared arm, if live
        "late_steps": late,
        "late_fraction": late / steps if steps else None,
        "resyncs": b["resyncs"] - a["resyncs"],
        "max_lag_s": b["max_lag_s"],
        "rss_mb": health.get("rss_kb", 0) / 1024,
        # its worker processes (uploads, reports, builds), beside the server's own
        "workers_rss_mb": health.get("children", {}).get("rss_kb", 0) / 1024,
        "reserved_s": b.get("loop_reserved_s"),
        "stream_messages_per_s": (m1 - m0) / wall,
        # the hypervisor's share of the machine's CPU in the window: a loop that is late on
        # a host that steals is not told apart from a slow loop by the late steps alone
        "host_cpu": cpu_shares(cpu0, health.get("host_cpu", {})),
        # CPU the server process used in the window, in cores (its threads share one GIL:
        # near 1 it has no room left), and its worker processes beside it
        "server_cpu": _cpu_rate(health0, health, wall),
        "workers_cpu": _cpu_rate(health0.get("children", {}), health.get("children", {}), wall),
    }


def _cores(x: float | None) -> str:
    return "?" if x is None else f"{x:.2f}"


def _cpu_rate(before: dict, after: dict, wall: float) -> float | None:
    if "cpu_s" not in before or "cpu_s" not in after or wall <= 0:
        return None
    return max(0.0, after["cpu_s"] - before["cpu_s"]) / wall


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="scripts/capacity.py", description=__doc__.split("\n")[0])
    p.add_argument("--mode", choices=("lmpc", "ampc", "nmpc", "race"), default="ampc")
    p.add_argument("--sessions", type=int, nargs="+", default=[20, 30, 40, 50])
    p.add_argument("--warmup", type=float, default=10.0, help="s before the window")
    p.add_argument("--window", type=float, default=60.0, help="s measured per count")
    p.add_argument("--move-every", type=float, default=5.0, help="s between target changes")
    p.add_argument("--max-late-fraction", type=float, default=0.01)
    p.add_argument("--switch-interval", help="the server's GIL switch interval [s] (a trial)")
    p.add_argument(
        "--loop-budget",
        default="0",
        help="the server's MPCLAB_LOOP_BUDGET (a fraction of the period; 0, the default: none)",
    )
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    if not all(1 <= n <= MAX_SESSIONS for n in a.sessions):
        p.error(f"--sessions: 1 to {MAX_SESSIONS}")
    if not (a.warmup >= 0 and a.window > 0 and a.move_every > 0):
        p.error("--warmup >= 0, --window > 0, --move-every > 0")
    results = []
    env = {
        "MPCLAB_MAX_SESSIONS": str(max(a.sessions)),
        "MPCLAB_TEACHER_TOKEN": TEACHER_TOKEN,
        "MPCLAB_LOOP_BUDGET": a.loop_budget,
        **({"MPCLAB_SWITCH_INTERVAL_S": a.switch_interval} if a.switch_interval else {}),
    }
    with ServerProcess(env=env) as server:
        for n in a.sessions:
            r = asyncio.run(measure(server.base, a.mode, n, a.warmup, a.window, a.move_every))
            r["real_time"] = bool(
                r["sessions"] > 0
                and r["resyncs"] == 0
                and r["late_fraction"] is not None
                and r["late_fraction"] <= a.max_late_fraction
            )
            results.append(r)
            if not a.json:
                seated = "" if r["sessions"] == n else f" (of {n} asked: the loop's budget)"
                print(
                    f"{a.mode:5s} {r['sessions']:3d} sessions{seated}: {r['steps']:7d} steps "
                    f"({r['steps_expected']} expected), late {r['late_steps']:6d} "
                    f"({100 * (r['late_fraction'] or 0):5.2f} %), resyncs {r['resyncs']}, "
                    f"max lag {1000 * r['max_lag_s']:.0f} ms, RSS {r['rss_mb']:.0f} MB "
                    f"(+ workers {r['workers_rss_mb']:.0f}), "
                    f"reserved {100 * (r['reserved_s'] or 0) / PERIOD_S:.0f} % of the period, "
                    f"{r['stream_messages_per_s']:.0f} stream messages/s, server CPU "
                    f"{_cores(r['server_cpu'])} cores (workers {_cores(r['workers_cpu'])}), "
                    f"host CPU stolen {100 * r['host_cpu'].get('steal', 0):.1f} %: "
                    f"{'real time' if r['real_time'] else 'NOT real time'}",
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
    exit_on_sigterm()
    raise SystemExit(main())
