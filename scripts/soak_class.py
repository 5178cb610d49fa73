"""The class soak: a classroom on one server for hours, memory and real time watched.

    .venv/bin/python scripts/soak_class.py                        # 40 sessions, 2 hours
    .venv/bin/python scripts/soak_class.py --sessions 10 --minutes 3
    nohup .venv/bin/python scripts/soak_class.py > runs/soak-class.log 2>&1 &
    .venv/bin/python scripts/soak_class.py --url http://127.0.0.1:8000 --token TOKEN
    .venv/bin/python scripts/soak_class.py --loop-budget 0   # every student seated

Without ``--url`` it starts a real server (``python -m mpclab.app.server``, what ``mpclab
serve`` runs, by :mod:`mpclab.app.launcher`: free loopback ports, enough seats, its log
beside ``--out``) and stops it at the end. The class:

* ``--sessions`` students, each from a loopback address of its own (127.0.2.x: the server's
  per-address limits see one student each), each session followed by its WebSocket stream
  as the page does (``/api/sessions/{id}/stream``; reconnects counted), a new target every
  ``--move-every`` s (two reachable poses, alternating; the students staggered);
* the teacher's view open: ``GET /api/sessions?token=...`` every second and the reports zip
  every ``--zip-every`` s (the first after a minute);
* uploads: every ``--upload-every`` s one student (in turn) uploads a run record made with
  core (an AMPC run, its samples repeated with increasing times; 5, 10, 20, 30 MB in turn:
  ``--upload-mb``) to ``POST .../replay``, then fetches it back (``GET .../runs/{id}``);
* configuration changes: every ``--config-every`` s one student (at random, seeded) changes
  the weights, the horizons (within the range the compiled builder covers, core's
  ``codegen.COMPILED_MAX``), the controller (at most ``--max-nmpc`` sessions on NMPC at
  once, with NMPC's horizons) or loads a preset.

Every ``--sample-every`` s it writes a JSON line to ``--out`` (flushed: a run killed early
keeps its data): the server's RSS, threads, open files, asyncio tasks and stream clients
(``/api/health``), the scheduler's steps, late steps and resyncs (``/api/server``), and what
the clients counted (requests, errors, stream messages, uploads, changes). The kept runs
are bounded by the server (6 per session, 1.5 M samples server-wide, oldest first); the
line also carries the arrays they hold (``stored_runs_mb``: 13 float64 a sample, counted
from the uploads under those bounds), so a leak can be told from the runs kept on purpose.

At the end it prints (and appends to ``--out``) a summary: RSS at 2 min and at the end, the
RSS's least-squares slope after the first ``--settle-min`` minutes (MB/hour; also of the RSS
less the stored runs), late fraction overall and per window, resyncs, errors seen by the
clients, and the share of the machine's CPU its hypervisor stole (``host_cpu`` of
``/api/health``; per window too: on a virtual machine the late steps follow it). PASS (exit
0) when the slope of the RSS less the stored runs (which grow by design until their bounds
fill) is below ``--max-rss-slope-mb-h`` and nothing resynced, else FAIL (exit 1); a
SIGTERM ends it early with the summary of what it measured, verdict STOPPED (exit 143; a
second SIGTERM ends it at once, its server stopped). Loopback
only; every loop is bounded in count and time and the script stops by itself
(``--minutes``, at most a day).

The clients run on the same machine as the server and take some of its CPU.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import itertools
import json
import random
import secrets
import signal
import sys
import time
from collections import Counter, deque
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import numpy as np
from mpclab.app.security import cpu_shares
from websockets.asyncio.client import connect

MAX_MINUTES = 24 * 60
MAX_SESSIONS = 200
TARGETS = (  # m and deg, as POST .../target takes them: two reachable poses
    {"x": 0.40, "y": 0.20, "z": 0.40, "roll": 180.0, "pitch": 0.0, "yaw": 150.0},
    {"x": 0.35, "y": -0.15, "z": 0.45, "roll": 170.0, "pitch": 20.0, "yaw": -160.0},
)
#: Horizons (prediction, control) tried; only those within core's compiled range are used.
HORIZONS = ((5, 3), (4, 2), (6, 2), (5, 2), (8, 3), (10, 3), (10, 2), (3, 3))
OUTPUT_WEIGHTS = (90.0, 90.0, 90.0, 50.0, 50.0, 50.0)  # the paper's (Table 2)
REQUEST_TIMEOUT_S = 60.0
UPLOAD_TIMEOUT_S = 120.0
LEAVE_TIMEOUT_S = 5.0  # s for each student's DELETE at the end (all at once)
RUNS_KEEP = 6  # the server's kept runs per session (app.sessions.RUNS_KEEP)
MAX_STORED_SAMPLES = 1_500_000  # and server-wide (app.sessions.MAX_STORED_SAMPLES)
FLOATS_PER_SAMPLE = 13  # t (1), q (6), y (6), float64, as the server keeps a run
CLIENT_BASE = "127.0.2."  # students' source addresses: 127.0.2.1, 127.0.2.2, ...
#: s a student's idle connection is kept for reuse: under uvicorn's keep-alive timeout (5 s),
#: so that a request every 5 s never races the server closing its connection (a browser
#: retries such a request; httpx does not)
KEEPALIVE_S = 3.0
HOST_TICK_S = 0.01  # the host clock's sleep
HOST_STALL_S = 0.5  # a wake-up this late is a stall of the machine, not of a process
#: The host clock: a process of its own that only sleeps HOST_TICK_S, over and over, and
#: prints (monotonic time, s late) of each wake-up over HOST_STALL_S late. It shares no GIL
#: and no work with the server or the clients, so when it stalls the machine did (the
#: hypervisor paused it, or the kernel did not run it): a resync of the server then is the
#: host's, told apart from one of the server's making. It ends by itself after argv[3] s.
HOST_CLOCK = """
import json, sys, time
tick, stall, until = float(sys.argv[1]), float(sys.argv[2]), time.monotonic() + float(sys.argv[3])
last = time.monotonic()
while last < until:
    time.sleep(tick)
    now = time.monotonic()
    if now - last - tick > stall:
        print(json.dumps([now, round(now - last - tick, 3)]), flush=True)
    last = now
"""


# --------------------------------------------------------------------------- records
def run_records(sizes_mb: list[float], decimals: int = 6) -> list[tuple[bytes, int]]:
    """Run records of about these sizes, as JSON (what ``mpclab run --out`` writes): a 2 s
    AMPC run of core's Simulation, its samples repeated with increasing times, numbers to
    ``decimals`` places. (JSON, samples) each, at most core's MAX_REPLAY_SAMPLES."""
    from mpclab.core.report import make_run_record, sized_record_json
    from mpclab.core.simulation import Simulation, SimulationConfig

    sim = Simulation(SimulationConfig(controller="ampc"))
    sim.run(2.0)
    rec = make_run_record(sim)
    return [sized_record_json(rec, mb * 1e6, decimals) for mb in sizes_mb]


def fast_horizons() -> dict[str, list[tuple[int, int]]]:
    """Per controller the horizons of HORIZONS that core builds on its compiled path."""
    from mpclab.core.controllers import codegen

    out = {}
    for kind in ("lmpc", "ampc", "nmpc"):
        fits = [(p, m) for p, m in HORIZONS if m <= p and codegen.compiled_fits(kind, p, m)]
        out[kind] = fits or [(5, 3)]
    return out


# --------------------------------------------------------------------------- the class
@dataclass
class Counts:
    """What the clients saw."""

    requests: Counter = field(default_factory=Counter)  # route -> answers
    errors: Counter = field(default_factory=Counter)  # "route status" or "route Exception"
    error_examples: list = field(default_factory=list)
    stream_messages: int = 0
    stream_bytes: int = 0
    stream_reconnects: int = 0
    stream_ends: Counter = field(default_factory=Counter)  # why a stream ended early
    uploads: int = 0
    upload_s: list = field(default_factory=list)
    replays: int = 0
    config_changes: Counter = field(default_factory=Counter)
    #: changes the server refused because the loop's budget was full (422 "loop is full")
    #: or the loop behind real time ("behind real time"): the server doing its job, not an
    #: error
    budget_refusals: Counter = field(default_factory=Counter)
    zips: int = 0
    teacher_polls: int = 0

    def error(self, key: str, example: str = "") -> None:
        self.errors[key] += 1
        if len(self.error_examples) < 20:
            self.error_examples.append(f"{key}: {example[:200]}")

    def brief(self) -> dict:
        return {
            "requests": sum(self.requests.values()),
            "errors": sum(self.errors.values()),
            "errors_by_kind": dict(self.errors),
            "stream_messages": self.stream_messages,
            "stream_mb": round(self.stream_bytes / 1e6, 1),
            "stream_reconnects": self.stream_reconnects,
            "stream_ends": dict(self.stream_ends),
            "uploads": self.uploads,
            "replays": self.replays,
            "config_changes": dict(self.config_changes),
            "budget_refusals": dict(self.budget_refusals),
            "zips": self.zips,
            "teacher_polls": self.teacher_polls,
        }


@dataclass
class Student:
    index: int
    address: str
    client: httpx.AsyncClient
    sid: str = ""
    controller: str = "ampc"
    horizons: tuple[int, int] = (5, 3)


class StoredRuns:
    """The uploaded runs the server keeps, by its bounds (per session, then server-wide,
    oldest first): what the server's RSS holds on purpose [samples]."""

    def __init__(self):
        self.per_session: dict[str, deque] = {}
        self.order: deque = deque()  # (sid, samples) oldest first

    def add(self, sid: str, samples: int) -> None:
        runs = self.per_session.setdefault(sid, deque())
        runs.append(samples)
        self.order.append((sid, samples))
        if len(runs) > RUNS_KEEP:
            gone = runs.popleft()
            self.order.remove((sid, gone))
        while sum(s for _, s in self.order) > MAX_STORED_SAMPLES and self.order:
            sid0, s0 = self.order.popleft()
            self.per_session[sid0].remove(s0)

    def mb(self) -> float:
        return sum(s for _, s in self.order) * FLOATS_PER_SAMPLE * 8 / 1e6


class ClassSoak:
    def __init__(self, base: str, token: str, args, records: list[tuple[bytes, int]], out):
        self.base, self.token, self.a = base, token, args
        self.records = records
        self.out = out
        self.counts = Counts()
        self.stored = StoredRuns()
        self.students: list[Student] = []
        self.rng = random.Random(args.seed)
        self.horizons = fast_horizons()
        self.loop = asyncio.get_running_loop()
        self.t0 = self.loop.time()
        self.end = self.t0 + args.minutes * 60.0
        self.samples: list[dict] = []
        self.seated_by_budget: int | None = None  # students seated when the budget was full
        self.stopped = asyncio.Event()  # set by a SIGTERM: the soak ends early, summarised
        self.host_stalls: list[tuple[float, float]] = []  # (t_s, s late) of the host clock

    # ------------------------------------------------------------------ requests
    async def request(self, client: httpx.AsyncClient, route: str, method: str, url: str, **kw):
        """One request, counted; the answer, or None after an exception."""
        try:
            r = await client.request(method, url, **kw)
        except httpx.HTTPError as exc:
            self.counts.error(f"{route} {type(exc).__name__}", str(exc))
            return None
        self.counts.requests[route] += 1
        text = r.text if r.status_code in (422, 503) else ""
        refused = "behind real time" in text or (
            "loop is full" in text if r.status_code == 422 else "loop's time" in text
        )
        if refused:  # a change or a seat the loop's budget had no room for
            self.counts.budget_refusals[route] += 1
        elif r.status_code >= 400:
            self.counts.error(f"{route} {r.status_code}", r.text)
        return r

    def now(self) -> float:
        return self.loop.time() - self.t0

    async def sleep_until(self, when: float) -> bool:
        """Sleep until loop time ``when`` (at most until the end); False once over."""
        delay = min(when, self.end) - self.loop.time()
        if delay > 0:
            await asyncio.sleep(delay)
        return self.loop.time() < self.end

    # ------------------------------------------------------------------ the students
    async def enrol(self) -> None:
        for i in range(self.a.sessions):
            if self.stopped.is_set():  # a SIGTERM meanwhile: the class seated so far
                break
            address = f"{CLIENT_BASE}{i + 1}"
            client = httpx.AsyncClient(
                base_url=self.base,
                timeout=REQUEST_TIMEOUT_S,
                trust_env=False,
                transport=httpx.AsyncHTTPTransport(
                    local_address=address, limits=httpx.Limits(keepalive_expiry=KEEPALIVE_S)
                ),
            )
            s = Student(i, address, client)
            r = await self.request(
                client, "new session", "POST", "/api/sessions", json={"label": f"student {i + 1}"}
            )
            if r is not None and r.status_code == 503 and "loop" in r.text and self.students:
                # the loop's budget is full: the class is as large as this machine holds
                await client.aclose()
                self.seated_by_budget = len(self.students)
                print(
                    f"the loop's budget seated {len(self.students)} of {self.a.sessions} "
                    f"students: {r.json().get('detail', r.text)}",
                    flush=True,
                )
                return
            if r is None or r.status_code != 201:
                raise RuntimeError(f"session {i + 1} refused: {r.text if r else 'no answer'}")
            s.sid = r.json()["id"]
            self.students.append(s)

    async def follow(self, s: Student) -> None:
        """The student's page: its stream, read until the end; reconnect when dropped."""
        url = self.base.replace("http://", "ws://", 1)
        url += f"/api/sessions/{s.sid}/stream?decimate=2"
        first = True
        while self.loop.time() < self.end:
            if not first:
                self.counts.stream_reconnects += 1
                await asyncio.sleep(1.0)
            first = False
            try:
                async with connect(
                    url,
                    proxy=None,
                    open_timeout=30,
                    close_timeout=2,
                    max_size=2**24,
                    local_addr=(s.address, 0),
                ) as ws:
                    while self.loop.time() < self.end:
                        timeout = max(0.1, min(10.0, self.end - self.loop.time()))
                        try:
                            message = await asyncio.wait_for(ws.recv(), timeout)
                        except TimeoutError:
                            continue
                        self.counts.stream_messages += 1
                        self.counts.stream_bytes += len(message)
            except Exception as exc:  # dropped or refused: counted, and the page reconnects
                if self.loop.time() < self.end:
                    self.counts.stream_ends[type(exc).__name__] += 1
                    self.counts.error(f"stream {type(exc).__name__}", str(exc))

    async def move(self, s: Student) -> None:
        """A new target every move_every s, alternating; students staggered."""
        period = self.a.move_every
        when = self.loop.time() + period * s.index / max(1, self.a.sessions)
        k = 0
        while await self.sleep_until(when):
            await self.request(
                s.client, "target", "POST", f"/api/sessions/{s.sid}/target", json=TARGETS[k % 2]
            )
            k += 1
            when += period

    # ------------------------------------------------------------------ the teacher
    async def teacher(self) -> None:
        headers = {"X-Teacher-Token": self.token}
        async with httpx.AsyncClient(
            base_url=self.base, timeout=REQUEST_TIMEOUT_S, trust_env=False
        ) as client:
            when = self.loop.time()
            next_zip = self.t0 + min(60.0, self.a.minutes * 30.0)
            while await self.sleep_until(when):
                r = await self.request(
                    client, "teacher list", "GET", "/api/sessions", params={"token": self.token}
                )
                if r is not None and r.status_code == 200:
                    self.counts.teacher_polls += 1
                if self.loop.time() >= next_zip:
                    r = await self.request(
                        client, "reports zip", "GET", "/api/teacher/reports.zip", headers=headers
                    )
                    if r is not None and r.status_code == 200:
                        self.counts.zips += 1
                    next_zip += self.a.zip_every
                when += 1.0

    # ------------------------------------------------------------------ uploads
    async def uploads(self) -> None:
        when = self.loop.time() + min(self.a.upload_every / 2, 30.0)
        k = 0
        while await self.sleep_until(when):
            s = self.students[k % len(self.students)]
            raw, samples = self.records[k % len(self.records)]
            k += 1
            when += self.a.upload_every
            t = self.loop.time()
            r = await self.request(
                s.client,
                "upload",
                "POST",
                f"/api/sessions/{s.sid}/replay",
                content=raw,
                headers={"Content-Type": "application/json"},
                timeout=UPLOAD_TIMEOUT_S,
            )
            if r is None or r.status_code != 200:
                continue
            self.counts.uploads += 1
            self.counts.upload_s.append(round(self.loop.time() - t, 2))
            self.stored.add(s.sid, samples)
            run_id = r.json()["id"]
            g = await self.request(
                s.client, "replay", "GET", f"/api/sessions/{s.sid}/runs/{run_id}"
            )
            if g is not None and g.status_code == 200:
                self.counts.replays += 1

    # ------------------------------------------------------------------ changes
    def _horizon_change(self, kind: str) -> tuple[int, int]:
        return self.rng.choice(self.horizons[kind])

    async def changes(self) -> None:
        when = self.loop.time() + self.a.config_every
        while await self.sleep_until(when):
            when += self.a.config_every
            s = self.rng.choice(self.students)
            kind = self.rng.choice(("weights", "horizons", "controller", "preset"))
            url = f"/api/sessions/{s.sid}"
            r = None
            if kind == "weights":
                factor = self.rng.uniform(0.5, 2.0)
                body = {"mpc": {"output_weights": [round(w * factor, 3) for w in OUTPUT_WEIGHTS]}}
                r = await self.request(s.client, "config", "PUT", url + "/config", json=body)
            elif kind == "horizons":
                p, m = self._horizon_change(s.controller)
                body = {"mpc": {"prediction_horizon": p, "control_horizon": m}}
                r = await self.request(s.client, "config", "PUT", url + "/config", json=body)
            elif kind == "controller":
                nmpc_now = sum(x.controller == "nmpc" for x in self.students)
                choices = [c for c in ("lmpc", "ampc", "nmpc") if c != s.controller]
                if nmpc_now >= self.a.max_nmpc:
                    choices = [c for c in choices if c != "nmpc"]
                name = self.rng.choice(choices)
                if name == "nmpc":  # with horizons NMPC builds on its compiled path
                    p, m = self._horizon_change("nmpc")
                    body = {
                        "controller": "nmpc",
                        "mpc": {"prediction_horizon": p, "control_horizon": m},
                    }
                    r = await self.request(s.client, "config", "PUT", url + "/config", json=body)
                else:
                    r = await self.request(
                        s.client, "controller", "POST", url + "/controller", json={"name": name}
                    )
            else:
                name = self.rng.choice(("paper", "standard"))
                r = await self.request(
                    s.client, "preset", "POST", url + "/preset", json={"name": name}
                )
            if r is not None and r.status_code == 200:
                self.counts.config_changes[kind] += 1
                config = r.json()
                if "controller" in config and "mpc" in config:
                    s.controller = config["controller"]
                    s.horizons = (
                        config["mpc"]["prediction_horizon"],
                        config["mpc"]["control_horizon"],
                    )

    # ------------------------------------------------------------------ samples
    async def sample(self, client: httpx.AsyncClient) -> dict:
        health = await self.request(client, "health", "GET", "/api/health")
        server = await self.request(client, "server", "GET", "/api/server")
        h = health.json() if health is not None and health.status_code == 200 else {}
        v = server.json() if server is not None and server.status_code == 200 else {}
        row = {
            "type": "sample",
            "t_s": round(self.now(), 1),
            "wall": time.strftime("%Y-%m-%dT%H:%M:%S"),
            "rss_mb": round(h["rss_kb"] / 1024, 1) if "rss_kb" in h else None,
            # the server's worker processes (uploads, reports, builds), beside its own RSS
            "workers_rss_mb": round(h.get("children", {}).get("rss_kb", 0) / 1024, 1),
            "stored_runs_mb": round(self.stored.mb(), 1),
            # a leak or the allocator's keeping: Python's live blocks, glibc's heap [MB]
            "python_blocks": h.get("heap", {}).get("python_blocks"),
            **{
                f"{k[:-3]}_mb": round(v / 1024, 1)
                for k, v in h.get("heap", {}).items()
                if k.endswith("_kb")
            },
            "host_cpu": h.get("host_cpu", {}),
            "threads": h.get("threads"),
            "python_threads": h.get("python_threads"),
            "open_fds": h.get("open_fds"),
            "asyncio_tasks": h.get("asyncio_tasks"),
            "stream_clients": h.get("guards", {}).get("stream_clients"),
            "steps": v.get("steps"),
            "late_steps": v.get("late_steps"),
            "resyncs": v.get("resyncs"),
            "max_lag_s": v.get("max_lag_s"),
            "seats_used": v.get("seats_used"),
            # the server's own window (its admission reads it): no seat is given while closed
            "admission_closed": bool(v.get("admission_closed")),
            "sessions_live": v.get("sessions_live"),
            "nmpc_sessions": sum(s.controller == "nmpc" for s in self.students),
            "clients": self.counts.brief(),
            "host_stalls": len(self.host_stalls),
        }
        if self.samples and row["steps"] is not None and self.samples[-1]["steps"] is not None:
            prev = self.samples[-1]
            steps = row["steps"] - prev["steps"]
            late = row["late_steps"] - prev["late_steps"]
            row["window_steps"] = steps
            row["window_late_fraction"] = round(late / steps, 5) if steps else None
            row["window_resyncs"] = row["resyncs"] - prev["resyncs"]
            steal = cpu_shares(prev["host_cpu"], row["host_cpu"]).get("steal")
            row["window_steal_fraction"] = None if steal is None else round(steal, 4)
        self.samples.append(row)
        self.out.write(json.dumps(row) + "\n")
        self.out.flush()
        if not self.a.quiet:
            print(
                f"[{row['t_s']:7.0f} s] RSS {row['rss_mb']} MB (runs {row['stored_runs_mb']} MB)"
                f", late {row.get('window_late_fraction')}, resyncs {row['resyncs']}, "
                f"streams {row['stream_clients']}, threads {row['threads']}, fds "
                f"{row['open_fds']}, errors {row['clients']['errors']}",
                flush=True,
            )
        return row

    async def host_clock(self) -> None:
        """Run the host clock (HOST_CLOCK) for the soak and keep its stalls, in soak time
        (its monotonic clock is the loop's)."""
        proc = await asyncio.create_subprocess_exec(
            sys.executable,
            "-c",
            HOST_CLOCK,
            str(HOST_TICK_S),
            str(HOST_STALL_S),
            str(max(self.end - self.loop.time(), 0.0) + 5.0),
            stdout=asyncio.subprocess.PIPE,
        )
        try:
            async for line in proc.stdout:
                at, late = json.loads(line)
                self.host_stalls.append((round(at - self.t0, 1), late))
        finally:
            if proc.returncode is None:
                proc.kill()
            await proc.wait()

    async def sampler(self) -> None:
        async with httpx.AsyncClient(
            base_url=self.base, timeout=REQUEST_TIMEOUT_S, trust_env=False
        ) as client:
            await self.sample(client)
            when = self.loop.time() + self.a.sample_every
            while await self.sleep_until(when):
                await self.sample(client)
                when += self.a.sample_every
            await self.sample(client)  # the end

    # ------------------------------------------------------------------ the run
    def stop_early(self) -> None:
        """SIGTERM: the soak ends now, and its summary covers the samples taken so far; a
        second SIGTERM (its clean-up hangs on the server) ends the script at once, its
        ``finally`` blocks stopping the server."""
        if self.stopped.is_set():
            raise SystemExit(128 + signal.SIGTERM)
        self.end = min(self.end, self.loop.time())
        self.stopped.set()

    async def run(self) -> dict:
        self.loop.add_signal_handler(signal.SIGTERM, self.stop_early)
        await self.enrol()
        self.t0 = self.loop.time()
        self.end = self.t0 + self.a.minutes * 60.0
        if self.stopped.is_set():  # a SIGTERM while the class enrolled
            self.end = self.t0
        tasks = [asyncio.create_task(self.sampler()), asyncio.create_task(self.host_clock())]
        tasks += [asyncio.create_task(self.follow(s)) for s in self.students]
        tasks += [asyncio.create_task(self.move(s)) for s in self.students]
        tasks += [asyncio.create_task(c()) for c in (self.teacher, self.uploads, self.changes)]
        every = asyncio.gather(*tasks, return_exceptions=True)
        stopped = asyncio.create_task(self.stopped.wait())
        try:  # every task ends by itself at self.end; this is the bound if one does not
            done, _ = await asyncio.wait(
                (every, stopped),
                timeout=self.a.minutes * 60.0 + UPLOAD_TIMEOUT_S + 60.0,
                return_when=asyncio.FIRST_COMPLETED,
            )
            if not done:
                self.counts.error("soak overran", "a task did not end by itself")
        finally:
            stopped.cancel()
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)

            async def leave(s: Student) -> None:  # the seats back, at once and briefly
                with contextlib.suppress(httpx.HTTPError):
                    await s.client.delete(f"/api/sessions/{s.sid}", timeout=LEAVE_TIMEOUT_S)
                await s.client.aclose()

            await asyncio.gather(*(leave(s) for s in self.students))
        summary = summarise(self.samples, self.a, self.counts, self.host_stalls)
        summary["sessions_seated"] = len(self.students)
        if self.stopped.is_set():  # what it measured so far: no verdict on part of a soak
            summary["stopped_early_at_s"] = round(self.end - self.t0, 1)
            summary["verdict"] = "STOPPED"
        return summary


# --------------------------------------------------------------------------- summary
def slope_mb_h(points: list[tuple[float, float]]) -> float | None:
    """Least-squares slope of (t [s], MB) points, in MB/hour (None under 3 points)."""
    if len(points) < 3:
        return None
    t = np.array([p[0] for p in points]) / 3600.0
    y = np.array([p[1] for p in points])
    return float(np.polyfit(t, y, 1)[0])


def in_host_stall(start: float, end: float, stalls) -> bool:
    """Whether the soak's window (start, end] [s] overlaps a stall of the host clock, from
    the time it went to sleep to a second after it woke (the server wakes with it)."""
    return any(at - late - HOST_TICK_S < end and at + 1.0 > start for at, late in stalls)


def summarise(samples: list[dict], a, counts: Counts, host_stalls=()) -> dict:
    rows = [r for r in samples if r.get("rss_mb") is not None and r.get("steps") is not None]
    settle_s = min(a.settle_min * 60.0, a.minutes * 30.0)  # at most half the run
    late = [r for r in rows if r["t_s"] >= settle_s]
    at2 = next((r for r in rows if r["t_s"] >= 120.0), rows[-1] if rows else None)
    first, last = (rows[0], rows[-1]) if rows else ({}, {})
    steps = last.get("steps", 0) - first.get("steps", 0)
    late_steps = last.get("late_steps", 0) - first.get("late_steps", 0)
    windows = [r["window_late_fraction"] for r in rows if r.get("window_late_fraction") is not None]
    slope = slope_mb_h([(r["t_s"], r["rss_mb"]) for r in late])
    slope_less = slope_mb_h([(r["t_s"], r["rss_mb"] - r["stored_runs_mb"]) for r in late])
    resyncs = last.get("resyncs", 0) - first.get("resyncs", 0) if rows else None
    # the kept runs grow until their bounds fill, on purpose: the verdict is on the rest
    ok = slope_less is not None and slope_less < a.max_rss_slope_mb_h and resyncs == 0
    steals = [
        r["window_steal_fraction"] for r in rows if r.get("window_steal_fraction") is not None
    ]
    steal = cpu_shares(first.get("host_cpu", {}), last.get("host_cpu", {})).get("steal")
    # resyncs in windows where the host itself stalled: the machine's, not the server's
    resyncs_stalled = sum(
        row.get("window_resyncs") or 0
        for prev, row in itertools.pairwise(rows)
        if in_host_stall(prev["t_s"], row["t_s"], host_stalls)
    )
    return {
        "type": "summary",
        "verdict": "PASS" if ok else "FAIL",
        "sessions": a.sessions,  # asked for; sessions_seated: what the loop's budget took
        "minutes": a.minutes,
        "samples": len(rows),
        "rss_mb_start": first.get("rss_mb"),
        "rss_mb_at_2min": at2.get("rss_mb") if at2 else None,
        "rss_mb_at_2min_t_s": at2.get("t_s") if at2 else None,
        "rss_mb_end": last.get("rss_mb"),
        "workers_rss_mb_end": last.get("workers_rss_mb"),
        "stored_runs_mb_end": last.get("stored_runs_mb"),
        "slope_after_s": settle_s,
        "slope_points": len(late),
        "rss_slope_mb_h": round(slope, 1) if slope is not None else None,
        "rss_less_runs_slope_mb_h": round(slope_less, 1) if slope_less is not None else None,
        "max_rss_slope_mb_h": a.max_rss_slope_mb_h,
        "steps": steps,
        "late_steps": late_steps,
        "late_fraction": round(late_steps / steps, 5) if steps else None,
        "late_fraction_windows": windows,
        "late_fraction_window_max": max(windows) if windows else None,
        "resyncs": resyncs,
        "host_steal_fraction": None if steal is None else round(steal, 4),
        "host_steal_fraction_windows": steals,
        "host_stall_s": HOST_STALL_S,
        "host_stalls": [list(x) for x in host_stalls[:50]],  # (t_s, s late), the first 50
        "host_stalls_count": len(host_stalls),
        "host_stall_max_s": max((late for _, late in host_stalls), default=0.0),
        "resyncs_in_host_stalls": resyncs_stalled,
        # samples in which the server gave no new seat (its loop behind real time)
        "admission_closed_samples": sum(1 for r in rows if r.get("admission_closed")),
        "threads": [first.get("threads"), last.get("threads")],
        # after the settling minutes and at the end: what the RSS is made of
        **{
            key: [late[0].get(key) if late else None, last.get(key)]
            for key in ("python_blocks", "malloc_in_use_mb", "malloc_free_mb", "malloc_mapped_mb")
        },
        "open_fds": [first.get("open_fds"), last.get("open_fds")],
        "asyncio_tasks": [first.get("asyncio_tasks"), last.get("asyncio_tasks")],
        "upload_s": counts.upload_s,
        "clients": counts.brief(),
        "error_examples": counts.error_examples,
    }


def print_summary(s: dict) -> None:
    def mb(v):
        return "?" if v is None else f"{v:.0f} MB"

    seated = s.get("sessions_seated", s["sessions"])
    if "stopped_early_at_s" in s:
        print(
            f"class soak stopped by SIGTERM at {s['stopped_early_at_s']:g} s of the "
            f"{s['minutes']:g} min asked: what it measured until then (no verdict)"
        )
    print(
        f"class soak: {seated} sessions ({s['sessions']} asked; the loop's budget seats what "
        f"it holds) for {s['minutes']:g} min, {s['samples']} samples"
    )
    print(
        f"  RSS {mb(s['rss_mb_start'])} at start, {mb(s['rss_mb_at_2min'])} at "
        f"{s['rss_mb_at_2min_t_s']} s, {mb(s['rss_mb_end'])} at the end "
        f"(uploaded runs kept: {mb(s['stored_runs_mb_end'])}); its worker processes "
        f"{mb(s.get('workers_rss_mb_end'))} at the end"
    )
    print(
        f"  RSS slope after {s['slope_after_s']:.0f} s ({s['slope_points']} points): "
        f"{s['rss_slope_mb_h']} MB/h; less the kept runs: {s['rss_less_runs_slope_mb_h']} MB/h "
        f"(limit {s['max_rss_slope_mb_h']:g})"
    )
    windows = ", ".join(f"{100 * w:.2f}" for w in s["late_fraction_windows"])
    lf = s["late_fraction"]
    print(
        f"  steps {s['steps']}, late {s['late_steps']} "
        f"({'?' if lf is None else f'{100 * lf:.2f}'} %), per window [%]: {windows}"
    )
    st = s.get("host_steal_fraction")
    stolen = ", ".join(f"{100 * w:.1f}" for w in s.get("host_steal_fraction_windows", []))
    print(
        f"  host CPU stolen by the hypervisor: {'?' if st is None else f'{100 * st:.1f}'} %, "
        f"per window [%]: {stolen}"
    )
    stalls = s.get("host_stalls", [])
    worst = ", ".join(
        f"{late:g} s at {at:g} s" for at, late in sorted(stalls, key=lambda x: -x[1])[:5]
    )
    print(
        f"  host stalls (a process of its own that only sleeps {1000 * HOST_TICK_S:g} ms woke "
        f"over {s.get('host_stall_s', HOST_STALL_S):g} s late): {s.get('host_stalls_count', 0)}"
        f"{'; the longest: ' + worst if worst else ''}; resyncs in their windows: "
        f"{s.get('resyncs_in_host_stalls', 0)} of {s['resyncs']}"
    )
    c = s["clients"]
    print(
        f"  heap after settling -> at the end: Python blocks {s['python_blocks']}, malloc in use "
        f"{s['malloc_in_use_mb']} MB, free in its arenas {s['malloc_free_mb']} MB"
    )
    print(
        f"  resyncs {s['resyncs']}; threads {s['threads']}, open fds {s['open_fds']}, "
        f"asyncio tasks {s['asyncio_tasks']}"
    )
    closed = s.get("admission_closed_samples")
    if closed is not None:
        print(f"  samples with new seats closed (the loop behind real time): {closed}")
    print(
        f"  clients: {c['requests']} requests, {c['errors']} errors {c['errors_by_kind']}, "
        f"{c['stream_messages']} stream messages, {c['stream_reconnects']} reconnects, "
        f"{c['uploads']} uploads (s: {s['upload_s']}), {c['replays']} replays, changes "
        f"{c['config_changes']} ({c['budget_refusals']} refused: the loop's budget full), "
        f"{c['zips']} zips, {c['teacher_polls']} teacher polls"
    )
    for example in s["error_examples"][:5]:
        print(f"    {example}")
    print(f"  {s['verdict']}")


# --------------------------------------------------------------------------- main
def parse_args(argv):
    p = argparse.ArgumentParser(prog="scripts/soak_class.py", description=__doc__.split("\n")[0])
    p.add_argument("--sessions", type=int, default=40)
    p.add_argument("--minutes", type=float, default=120.0)
    p.add_argument("--url", help="a running server on loopback (else one is started)")
    p.add_argument("--token", help="its teacher token (with --url)")
    p.add_argument("--out", type=Path, default=Path("runs/soak-class.jsonl"))
    p.add_argument("--sample-every", type=float, default=30.0, help="s")
    p.add_argument("--move-every", type=float, default=5.0, help="s per session")
    p.add_argument("--config-every", type=float, default=10.0, help="s, class-wide")
    p.add_argument("--upload-every", type=float, default=180.0, help="s, class-wide")
    p.add_argument("--upload-mb", type=float, nargs="+", default=[5.0, 10.0, 20.0, 30.0])
    p.add_argument("--zip-every", type=float, default=600.0, help="s")
    p.add_argument("--max-nmpc", type=int, default=4, help="sessions on NMPC at once")
    p.add_argument("--settle-min", type=float, default=2.0, help="minutes left out of the slope")
    p.add_argument("--max-rss-slope-mb-h", type=float, default=20.0)
    p.add_argument("--seed", type=int, default=12)
    p.add_argument("--quiet", action="store_true", help="no line per sample")
    p.add_argument(
        "--loop-budget",
        type=float,
        help="the started server's MPCLAB_LOOP_BUDGET (a fraction of the period; 0: no "
        "admission by cost or late share, every asked session seated); default: the server's",
    )
    a = p.parse_args(argv)
    if not 1 <= a.sessions <= MAX_SESSIONS:
        p.error(f"--sessions: 1 to {MAX_SESSIONS}")
    if not 0 < a.minutes <= MAX_MINUTES:
        p.error(f"--minutes: in (0, {MAX_MINUTES}]")
    for name in ("sample_every", "move_every", "config_every", "upload_every", "zip_every"):
        if not getattr(a, name) > 0:
            p.error(f"--{name.replace('_', '-')} must be > 0")
    if not all(0 < mb <= 32 for mb in a.upload_mb):
        p.error("--upload-mb: each in (0, 32] (the route's limit is 32 MiB)")
    if a.url and not a.token:
        p.error("--url needs --token (the teacher's view is part of the class)")
    return a


def main(argv: list[str] | None = None) -> int:
    a = parse_args(argv)
    a.out.parent.mkdir(parents=True, exist_ok=True)
    print(f"making run records of {a.upload_mb} MB with core ...", flush=True)
    records = run_records(a.upload_mb)
    server = None
    from mpclab.app.launcher import ServerProcess, exit_on_sigterm, loopback_url

    if a.url:
        base, token = loopback_url(a.url), a.token
    else:
        token = secrets.token_urlsafe(16)
        env = {
            "MPCLAB_TEACHER_TOKEN": token,
            "MPCLAB_MAX_SESSIONS": str(max(a.sessions, 40)),
        }
        if a.loop_budget is not None:
            env["MPCLAB_LOOP_BUDGET"] = str(a.loop_budget)
        server = ServerProcess(env=env, log_path=a.out.with_suffix(".server.log")).start()
        base = server.base
        print(f"server {base} (pid {server.pid}), log {server.log_path}", flush=True)
    try:
        with open(a.out, "w") as out:
            out.write(json.dumps({"type": "start", "args": vars(a) | {"out": str(a.out)}}) + "\n")
            out.flush()

            async def go():
                return await ClassSoak(base, token, a, records, out).run()

            summary = asyncio.run(go())  # a SIGTERM meanwhile ends it early, summarised
            out.write(json.dumps(summary) + "\n")
    finally:
        exit_on_sigterm()  # asyncio's loop put the default back when it closed
        if server is not None:
            server.stop()
    print_summary(summary)
    if "stopped_early_at_s" in summary:
        return 128 + signal.SIGTERM
    return 0 if summary["verdict"] == "PASS" else 1


if __name__ == "__main__":
    from mpclab.app.launcher import exit_on_sigterm

    exit_on_sigterm()
    sys.exit(main())
