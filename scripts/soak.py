"""Soak test of the live dashboard: many WebSocket clients for a long time, one of them slow,
then many clients connecting and leaving. Talks to 127.0.0.1 only; every loop is bounded in
count and time, and the script stops by itself.

    .venv/bin/python scripts/soak.py                      # 20 clients x 10 min, 1000 cycles
    .venv/bin/python scripts/soak.py --clients 20 --minutes 1 --cycles 200
    .venv/bin/python scripts/soak.py --url http://127.0.0.1:8000 --minutes 2   # a running one

Without ``--url`` it starts a real server (``python -m mpclab.app.server``, what ``mpclab
serve`` runs: a subprocess on loopback, free ports, by :mod:`mpclab.app.launcher`) and stops
it at the end. Phases:

1. hold: ``--clients`` WebSocket clients on ``/api/stream`` for ``--minutes``; one of them
   (``--slow``) has a 4 KiB receive buffer and reads one message per ``--slow-period`` s, so
   the server must coalesce or drop it rather than buffer for it. The others read
   everything and check that sample times only increase.
2. cycles: ``--cycles`` connect/leave cycles (a clean close, every third an abrupt one, every
   tenth a 3D-view client on the Viser port), a few at a time. ``--stalled N`` adds clients
   that never read during the hold: the server must drop them.

It reports the live loop's steps, late steps (a step whose start slipped by more than one
period) and max lag (``GET /api/state`` ``loop``), the server's RSS (psutil; for an attached
server ``/api/health``'s) before, after the hold and after the cycles, threads, asyncio
tasks, open files and stream clients (``GET /api/health``), and the clients dropped. Exit
status 0 when the checks pass (``--max-late-fraction``, ``--max-rss-growth-mb``,
``--max-cycle-rss-growth-mb``, no residue after the cycles), 1 otherwise. Note ``max lag``
is the loop's lifetime maximum (the server keeps no windowed one): "before -> after" shows
whether the soak raised it. ``--json`` prints the result as JSON. Not part of ``make
test``: a short run is (tests/test_soak.py).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import socket
from dataclasses import dataclass, field
from urllib.parse import urlsplit

import httpx
import psutil
from mpclab.app.launcher import ServerProcess, exit_on_sigterm, loopback_url
from websockets.asyncio.client import connect

MAX_MINUTES = 24 * 60  # a bound on --minutes
MAX_CYCLES = 100_000  # and on --cycles
CYCLE_PARALLEL = 4  # connect/leave cycles at once
SETTLE_S = 3.0  # s after the cycles before the residue is measured


def rss_kb(pid: int) -> int | None:
    """The resident set size of process pid [kB]; None when it cannot be read."""
    try:
        return psutil.Process(pid).memory_info().rss // 1024
    except psutil.Error:
        return None


@dataclass
class ClientStats:
    messages: int = 0
    samples: int = 0
    bytes: int = 0
    drops: int = 0  # connections the server ended (the client then reconnects)
    reconnects: int = 0
    errors: list = field(default_factory=list)
    order_violations: int = 0  # sample times that did not increase within an epoch
    largest_message: int = 0


def _source(block: int, i: int) -> str:
    """A loopback address of its own for client ``i`` (127.0.``block``.x): the server caps
    the live streams of one address, as it would the tabs of one student."""
    return f"127.0.{block}.{i % 250 + 1}"


def _ws_url(base: str, decimate: int = 2) -> str:
    return base.replace("http://", "ws://", 1) + f"/api/stream?decimate={decimate}"


async def _slow_socket(base: str, source: str) -> socket.socket:
    """A connected socket with a small receive buffer: the server sees a slow reader."""
    parts = urlsplit(base)
    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    s.bind((source, 0))
    s.setblocking(False)
    await asyncio.get_running_loop().sock_connect(s, (parts.hostname, parts.port))
    return s


async def stream_client(
    base: str, stop_at: float, stats: ClientStats, slow: bool, slow_period_s: float, source: str
) -> None:
    """Read /api/stream until stop_at (from address ``source``); reconnect when the server
    drops the connection."""
    loop = asyncio.get_running_loop()
    while loop.time() < stop_at:
        kw: dict = dict(max_size=16 * 1024 * 1024, proxy=None, open_timeout=10, close_timeout=2)
        try:
            if slow:
                kw.update(sock=await _slow_socket(base, source), max_queue=1)
            else:
                kw.update(local_addr=(source, 0))
            async with connect(_ws_url(base), **kw) as ws:
                last_t = None
                epoch = None
                while loop.time() < stop_at:
                    timeout = max(0.1, min(10.0, stop_at - loop.time()))
                    try:
                        raw = await asyncio.wait_for(ws.recv(), timeout)
                    except TimeoutError:
                        continue
                    stats.messages += 1
                    stats.bytes += len(raw)
                    stats.largest_message = max(stats.largest_message, len(raw))
                    msg = json.loads(raw)
                    if msg.get("type") == "reset":
                        epoch, last_t = msg.get("epoch"), None
                    elif msg.get("type") == "samples":
                        if msg.get("epoch") != epoch:
                            epoch, last_t = msg.get("epoch"), None
                        ts = msg.get("t") or []
                        stats.samples += len(ts)
                        for t in ts:
                            if t is not None and last_t is not None and t <= last_t:
                                stats.order_violations += 1
                            last_t = t if t is not None else last_t
                    if slow:
                        await asyncio.sleep(slow_period_s)
                return
        except Exception as exc:  # the server ended it (a drop), or it could not connect
            if loop.time() >= stop_at:
                return
            stats.drops += 1
            if len(stats.errors) < 5:
                stats.errors.append(f"{type(exc).__name__}: {exc}"[:200])
            stats.reconnects += 1
            await asyncio.sleep(0.5)


async def stalled_client(base: str, stop_at: float, source: str) -> None:
    """Handshake, then never read until stop_at (the server should drop it: by its send
    timeout, or by uvicorn's keepalive ping timeout, whichever comes first)."""
    parts = urlsplit(base)
    reader, writer = await asyncio.open_connection(
        parts.hostname, parts.port, local_addr=(source, 0)
    )
    try:
        sock = writer.get_extra_info("socket")
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        writer.write(
            (
                f"GET /api/stream?decimate=1 HTTP/1.1\r\nHost: {parts.netloc}\r\n"
                "Upgrade: websocket\r\nConnection: Upgrade\r\n"
                "Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n"
                "Sec-WebSocket-Version: 13\r\n\r\n"
            ).encode()
        )
        await writer.drain()
        await asyncio.wait_for(reader.readuntil(b"\r\n\r\n"), 10)
        transport = writer.transport
        transport.pause_reading()  # from now on nothing is read
        loop = asyncio.get_running_loop()
        while loop.time() < stop_at:
            await asyncio.sleep(min(1.0, max(0.0, stop_at - loop.time())))
    finally:
        writer.transport.abort()


async def connect_leave(
    base: str, viser_url: str | None, i: int, viser_every: int = 10
) -> str | None:
    """One cycle: connect, read the first message, leave. None when fine, else the error.
    Every viser_every-th cycle is a 3D-view client on the Viser port (0: none)."""
    try:
        if viser_url is not None and viser_every and i % viser_every == viser_every - 1:
            import viser

            async with connect(
                viser_url,
                subprotocols=[f"viser-v{viser.__version__}"],
                proxy=None,
                open_timeout=10,
                max_size=None,
            ) as ws:
                await asyncio.wait_for(ws.recv(), 10)
            return None
        async with connect(
            _ws_url(base),
            proxy=None,
            open_timeout=10,
            max_size=16 * 1024 * 1024,
            local_addr=(_source(6, i), 0),
        ) as ws:
            await asyncio.wait_for(ws.recv(), 10)
            if i % 3 == 2:  # abrupt: no closing handshake
                ws.transport.abort()
        return None
    except Exception as exc:
        return f"{type(exc).__name__}: {exc}"[:200]


def _get(client: httpx.Client, path: str) -> dict:
    r = client.get(path)
    r.raise_for_status()
    return r.json()


async def _poll(client: httpx.Client, stop_at: float, samples: list, period_s: float) -> None:
    loop = asyncio.get_running_loop()
    t0 = loop.time()
    while loop.time() < stop_at:
        with contextlib.suppress(httpx.HTTPError):
            h = await asyncio.to_thread(_get, client, "/api/health")
            h["at_s"] = loop.time() - t0
            samples.append(h)
        await asyncio.sleep(min(period_s, max(0.0, stop_at - loop.time())))


def _snapshot(client: httpx.Client, pid: int | None) -> dict:
    h = _get(client, "/api/health")
    s = _get(client, "/api/state")
    pid = pid or h.get("pid")
    return {
        "loop": s["loop"],
        "viewers": s.get("viewers", h.get("viewers")),
        "rss_kb": rss_kb(pid) if pid else h.get("rss_kb"),
        "threads": h.get("threads"),
        "asyncio_tasks": h.get("asyncio_tasks"),
        "open_fds": h.get("open_fds"),
        "stream_clients": h["guards"]["stream_clients"],
        "stream_dropped": h["guards"]["stream_dropped"],
        "pid": pid,
    }


async def soak(
    base: str,
    pid: int | None,
    clients: int = 20,
    seconds: float = 600.0,
    cycles: int = 1000,
    slow: int = 1,
    slow_period_s: float = 1.0,
    warmup_s: float = 3.0,
    viser_every: int = 10,
    parallel: int = CYCLE_PARALLEL,
    stalled: int = 0,
) -> dict:
    """The soak against a running server at base (loopback); returns the measurements."""
    clients, slow = max(0, min(clients, 500)), max(0, min(slow, clients))
    seconds = max(0.0, min(seconds, MAX_MINUTES * 60.0))
    cycles = max(0, min(cycles, MAX_CYCLES))
    loop = asyncio.get_running_loop()
    with httpx.Client(base_url=base, timeout=10.0, trust_env=False) as http:
        info = _get(http, "/api/info")
        viser_url = f"ws://127.0.0.1:{info['viser_port']}" if info.get("viser_port") else None
        await asyncio.sleep(warmup_s)
        before = _snapshot(http, pid)
        # ---------------------------------------------------------------- hold
        t0 = loop.time()
        stop_at = t0 + seconds
        stats = [ClientStats() for _ in range(clients)]
        health: list[dict] = []
        tasks = [
            asyncio.create_task(
                stream_client(base, stop_at, st, i < slow, slow_period_s, _source(5, i))
            )
            for i, st in enumerate(stats)
        ]
        tasks += [
            asyncio.create_task(stalled_client(base, stop_at, _source(7, i)))
            for i in range(max(0, min(stalled, 10)))
        ]
        poller = asyncio.create_task(_poll(http, stop_at - 1.0, health, 5.0))
        await asyncio.wait_for(asyncio.gather(*tasks, poller), seconds + 60)
        hold_wall = loop.time() - t0
        await asyncio.sleep(SETTLE_S)
        after_hold = _snapshot(http, pid)
        # ---------------------------------------------------------------- cycles
        t1 = loop.time()
        failures: list[str] = []
        sem = asyncio.Semaphore(max(1, parallel))

        async def one(i: int) -> None:
            async with sem:
                err = await asyncio.wait_for(connect_leave(base, viser_url, i, viser_every), 30)
                if err:
                    failures.append(err)

        deadline = max(60.0, cycles * 2.0)  # s: the cycles' time bound
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(asyncio.gather(*(one(i) for i in range(cycles))), deadline)
        cycles_wall = loop.time() - t1
        await asyncio.sleep(SETTLE_S)
        after = _snapshot(http, pid)
    peak_rss = max([h.get("rss_kb") or 0 for h in health] + [after["rss_kb"] or 0])
    normal = stats[slow:]
    return {
        "url": base,
        "clients": clients,
        "slow_clients": slow,
        "hold_s": round(hold_wall, 1),
        "cycles": cycles,
        "cycle_failures": len(failures),
        "cycle_errors": failures[:5],
        "cycles_s": round(cycles_wall, 1),
        "steps": after["loop"]["steps"] - before["loop"]["steps"],
        "late_steps": after["loop"]["late_steps"] - before["loop"]["late_steps"],
        "late_steps_hold": after_hold["loop"]["late_steps"] - before["loop"]["late_steps"],
        "resyncs": after["loop"]["resyncs"] - before["loop"]["resyncs"],
        "max_lag_s_before": before["loop"]["max_lag_s"],
        "max_lag_s_after": after["loop"]["max_lag_s"],
        "rss_kb_before": before["rss_kb"],
        "rss_kb_after_hold": after_hold["rss_kb"],
        "rss_kb_after": after["rss_kb"],
        "rss_kb_peak": peak_rss,
        "threads": [before["threads"], after_hold["threads"], after["threads"]],
        "asyncio_tasks": [
            before["asyncio_tasks"],
            after_hold["asyncio_tasks"],
            after["asyncio_tasks"],
        ],
        "open_fds": [before["open_fds"], after_hold["open_fds"], after["open_fds"]],
        "viewers": [before["viewers"], after_hold["viewers"], after["viewers"]],
        "stream_clients_after": after["stream_clients"],
        "stalled_clients": stalled,
        "stream_clients_end_of_hold": (health[-1]["guards"]["stream_clients"] if health else None),
        "server_dropped": after["stream_dropped"] - before["stream_dropped"],
        "client_drops": {
            "normal": sum(s.drops for s in normal),
            "slow": sum(s.drops for s in stats[:slow]),
        },
        "client_errors": [e for s in stats for e in s.errors][:5],
        "messages": {
            "normal_min": min((s.messages for s in normal), default=0),
            "normal_max": max((s.messages for s in normal), default=0),
            "slow": [s.messages for s in stats[:slow]],
        },
        "samples_per_normal_client_min": min((s.samples for s in normal), default=0),
        "order_violations": sum(s.order_violations for s in stats),
        "largest_message_bytes": max((s.largest_message for s in stats), default=0),
        # (s into the hold, RSS MB, late steps so far) about every 30 s
        "timeline": [
            (
                round(h["at_s"]),
                round((h.get("rss_kb") or 0) / 1024, 1),
                h["loop"]["late_steps"] - before["loop"]["late_steps"],
            )
            for h in health[::6]
        ],
    }


def verdict(
    r: dict, max_late: int, max_rss_growth_mb: float, max_cycle_rss_growth_mb: float = 20.0
) -> list[str]:
    """The failed checks of a soak result (empty: passed)."""
    bad = []
    if r["late_steps"] > max_late:
        bad.append(f"late steps {r['late_steps']} > {max_late}")
    growth_mb = ((r["rss_kb_after"] or 0) - (r["rss_kb_before"] or 0)) / 1024
    if growth_mb > max_rss_growth_mb:
        bad.append(f"RSS grew {growth_mb:.1f} MB > {max_rss_growth_mb} MB")
    cycle_mb = ((r["rss_kb_after"] or 0) - (r["rss_kb_after_hold"] or 0)) / 1024
    if cycle_mb > max_cycle_rss_growth_mb:
        bad.append(f"RSS grew {cycle_mb:.1f} MB in the cycles > {max_cycle_rss_growth_mb} MB")
    if r["stream_clients_after"] != 0:
        bad.append(f"{r['stream_clients_after']} stream clients left after the cycles")
    if r["cycle_failures"]:
        bad.append(f"{r['cycle_failures']} connect/leave cycles failed")
    if r["asyncio_tasks"][2] > r["asyncio_tasks"][0] + 2:
        bad.append(f"asyncio tasks grew {r['asyncio_tasks']}")
    if r["threads"][2] > r["threads"][1] + 2:
        bad.append(f"threads grew in the cycles {r['threads']}")
    if r["viewers"][2] > r["viewers"][0]:
        bad.append(f"3D viewers left after the cycles {r['viewers']}")
    if r["client_drops"]["normal"]:
        bad.append(f"{r['client_drops']['normal']} drops of clients that read everything")
    if r["order_violations"]:
        bad.append(f"{r['order_violations']} sample times out of order")
    end = r.get("stream_clients_end_of_hold")
    if r.get("stalled_clients") and end is not None and end > r["clients"]:
        bad.append(f"stalled clients still connected at the end of the hold ({end} clients)")
    return bad


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="scripts/soak.py", description=__doc__.split("\n")[0])
    p.add_argument("--url", help="attach to a running server (http://127.0.0.1:PORT)")
    p.add_argument("--clients", type=int, default=20)
    p.add_argument("--minutes", type=float, default=10.0)
    p.add_argument("--cycles", type=int, default=1000)
    p.add_argument("--slow", type=int, default=1, help="slow clients among --clients")
    p.add_argument("--slow-period", type=float, default=1.0, help="s between slow reads")
    p.add_argument(
        "--stalled",
        type=int,
        default=0,
        help="extra clients that never read (the server must drop them)",
    )
    p.add_argument(
        "--viser-every", type=int, default=10, help="every N-th cycle is a 3D-view client (0: none)"
    )
    p.add_argument("--parallel", type=int, default=CYCLE_PARALLEL, help="cycles at once")
    p.add_argument(
        "--max-late-fraction",
        type=float,
        default=0.01,
        help="late steps allowed, as a fraction of the steps",
    )
    # The run's recorder (300 s) and move buffer (600 s) fill during the first minutes:
    # ~75 MB measured in 10 min, the same with no client at all.
    p.add_argument("--max-rss-growth-mb", type=float, default=120.0)
    p.add_argument(
        "--max-cycle-rss-growth-mb",
        type=float,
        default=20.0,
        help="RSS growth allowed across the connect/leave cycles alone",
    )
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    if not 0 < a.minutes <= MAX_MINUTES or not 0 <= a.cycles <= MAX_CYCLES:
        p.error(f"--minutes in (0, {MAX_MINUTES}], --cycles in [0, {MAX_CYCLES}]")
    with contextlib.ExitStack() as stack:
        if a.url:
            base, pid = loopback_url(a.url), None
        else:  # a real server of its own, stopped at the end
            server = stack.enter_context(ServerProcess())
            base, pid = server.base, server.pid
        result = asyncio.run(
            soak(
                base,
                pid,
                a.clients,
                a.minutes * 60.0,
                a.cycles,
                a.slow,
                a.slow_period,
                viser_every=a.viser_every,
                parallel=a.parallel,
                stalled=a.stalled,
            )
        )
    failed = verdict(
        result,
        int(a.max_late_fraction * result["steps"]),
        a.max_rss_growth_mb,
        a.max_cycle_rss_growth_mb,
    )
    result["failed"] = failed
    if a.json:
        print(json.dumps(result, indent=1))
    else:
        rb, ra = result["rss_kb_before"] or 0, result["rss_kb_after"] or 0
        print(
            f"soak {result['url']}: {result['clients']} clients ({result['slow_clients']} "
            f"slow) for {result['hold_s']} s, then {result['cycles']} connect/leave cycles "
            f"in {result['cycles_s']} s"
        )
        print(
            f"  steps {result['steps']}, late {result['late_steps']} (in the hold "
            f"{result['late_steps_hold']}), resyncs {result['resyncs']}, max lag "
            f"{result['max_lag_s_before'] * 1e3:.1f} -> {result['max_lag_s_after'] * 1e3:.1f}"
            " ms (lifetime max before -> after)"
        )
        rh = result["rss_kb_after_hold"] or 0
        print(
            f"  server RSS {rb / 1024:.1f} -> {rh / 1024:.1f} (after the hold) -> "
            f"{ra / 1024:.1f} MB (peak "
            f"{result['rss_kb_peak'] / 1024:.1f}), threads {result['threads']}, tasks "
            f"{result['asyncio_tasks']}, fds {result['open_fds']}, viewers "
            f"{result['viewers']}"
        )
        print(
            f"  stalled clients {result['stalled_clients']} (stream clients at the end of "
            f"the hold: {result['stream_clients_end_of_hold']})"
        )
        print(
            f"  dropped by the server {result['server_dropped']}, client drops "
            f"{result['client_drops']}, cycle failures {result['cycle_failures']}, "
            f"messages {result['messages']}, largest {result['largest_message_bytes']} B"
        )
        print("  PASS" if not failed else "  FAIL: " + "; ".join(failed))
    return 0 if not failed else 1


if __name__ == "__main__":
    exit_on_sigterm()
    raise SystemExit(main())
