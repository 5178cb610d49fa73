"""Hardening (issue 12), probed as an attacker or a careless script would, on loopback: slow
request heads, a burst of WebSockets, one address after every seat, a 30 MB upload and its
replay, SIGTERM in every state, the schema's largest horizon.

Every check is a count or a bound (answers counted, sockets counted, RSS against the file's
size), never a wall-clock assertion on the test machine's speed: the shared 2-core machine
is busy. The bounds that are time limits are the server's own contract (its head deadline,
SIGTERM within 5 s, an answer to the largest horizon within 60 s). The figures are printed
(``pytest -s`` shows them) and are in the assertion messages.

The real server (the API without its 3D view, free loopback ports, this module's own, so
its seats and loads reach no other module) serves every test but the SIGTERM ones, which
each start a full server (3D view included) of their own with its own ``TMPDIR`` and
``MPCLAB_CACHE_DIR`` and end it. ``/api/health`` is timed by a separate process (plain
``http.client``), so the test process's own threads do not add to the latencies."""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import psutil
import pytest
from helpers import ROOT, client_from, envelope, running_server
from mpclab.app import security
from mpclab.app.http_guard import HEAD_TIMEOUT_S
from mpclab.app.launcher import ServerProcess
from mpclab.core.native import cache_dir
from mpclab.core.report import make_run_record, sized_record_json
from mpclab.core.simulation import Simulation, SimulationConfig

MAX_SESSIONS, PER_CLIENT = 6, 2  # the module server's seat caps
TOKEN_HEADER = "X-Teacher-Token"

UPLOAD_BYTES = 30_000_000  # B: the run record uploaded (the route's limit is 32 MiB)
HEALTH_PERIOD_S = 0.05  # /api/health polled this often during the upload
HEALTH_SLOW_S = 0.100  # an answer slower than this is a missed deadline
MAX_SLOW_HEALTH = 3  # missed deadlines allowed over the upload and its replay
BASELINE_S = 8.0  # s of polling before the upload: the missed deadlines of the machine alone
RSS_PER_RUN = 3.0  # the server's RSS may grow by this many times the file per stored run

SLOW_SOCKETS = 300
SLOW_BYTE_PERIOD_S = 0.5  # a byte of the request head every 0.5 s
SLOW_SEND_S = 15.0  # s the slow sockets keep sending
SLOW_CLOSE_WAIT_S = 15.0  # s more for the server to close those still open
LEGIT_PERIOD_S = 0.5  # a legitimate /api/health (new connection) this often meanwhile
SLOW_BODY_ADDRESSES = 20  # slow bodies from this many loopback addresses, ...
SLOW_BODY_S = 8.0  # ... each with its cap of bodies dribbled a byte every 0.5 s this long

WS_BURST = 200  # WebSockets opened at once
WS_ADDRESSES = 100  # from this many loopback addresses (2 each)

SIGTERM_STOP_S = 5.0  # the server ends within this after SIGTERM, in every state
SIGTERM_WAIT_S = 20.0  # s waited before it is killed (the test then fails)
LIVE_SESSIONS = 20

MAX_HORIZON = {"mpc": {"prediction_horizon": 100, "control_horizon": 100}}
MAX_HORIZON_TIMEOUT_S = 60.0
LIVE_WATCH_S = 5.0  # s the loop is watched once the largest horizon is live
SIGTERM_AFTER_PUT_S = 0.1  # s between sending a configuration change and SIGTERM


def report(name: str, **figures) -> str:
    """Print one test's figures as a JSON line (``pytest -s``); returns it for messages."""
    line = f"hardening {name}: " + json.dumps(figures, default=str)
    print(line, flush=True)
    return line


# --------------------------------------------------------------------------- the server
@pytest.fixture(scope="module")
def srv(tmp_path_factory):
    env = {
        "MPCLAB_MAX_SESSIONS": str(MAX_SESSIONS),
        "MPCLAB_MAX_SESSIONS_PER_CLIENT": str(PER_CLIENT),
    }
    with running_server(tmp_path_factory.mktemp("mpclab-hardening"), env, viser=False) as s:
        yield s


@contextlib.contextmanager
def own_session(srv, **body):
    """A session of the teacher's (exempt from the per-client cap), closed on exit."""
    r = srv.post("/api/sessions", body, headers=srv.teacher)
    assert r.status_code == 201, (r.status_code, r.text)
    sid = r.json()["id"]
    try:
        yield sid
    finally:
        srv.client.delete(f"/api/sessions/{sid}")


# --------------------------------------------------------------------------- a large record
def large_run_record(size_bytes: int, decimals: int = 6) -> tuple[bytes, int]:
    """A run record of about size_bytes as JSON (what ``mpclab run --out`` writes): a 2 s
    AMPC run of core's Simulation, its samples repeated with increasing times, numbers to
    ``decimals`` places (um, urad). Returns (the JSON, its samples), at most
    MAX_REPLAY_SAMPLES samples."""
    sim = Simulation(SimulationConfig(controller="ampc"))
    sim.run(2.0)
    return sized_record_json(make_run_record(sim), size_bytes, decimals)


@pytest.fixture(scope="module")
def record30() -> tuple[bytes, int]:
    return large_run_record(UPLOAD_BYTES)


# --------------------------------------------------------------------------- watchers
#: A poller in its own process: GET path every period s for at most seconds s (a new
#: connection per request when fresh), one JSON line per answer: [start wall s, latency s,
#: status or error]. Ended by its parent (terminate) or by its own bound.
POLLER = r"""
import http.client, json, sys, time
host, port, path = sys.argv[1], int(sys.argv[2]), sys.argv[3]
period, seconds, fresh = float(sys.argv[4]), float(sys.argv[5]), sys.argv[6] == "1"
conn, end = None, time.time() + seconds
while time.time() < end:
    start = time.time()
    try:
        if conn is None:
            conn = http.client.HTTPConnection(host, port, timeout=30)
        conn.request("GET", path)
        r = conn.getresponse()
        r.read()
        status = r.status
        if fresh:
            conn.close()
            conn = None
    except Exception as exc:
        status, conn = repr(exc), None
    print(json.dumps([start, time.time() - start, status]), flush=True)
    time.sleep(max(0.0, period - (time.time() - start)))
"""


class Poller:
    """GET ``path`` of a server every ``period_s`` from a separate process, until stopped;
    ``answers``: [start wall s, latency s, status] each."""

    def __init__(self, base: str, period_s: float, *, fresh: bool = False, max_s: float = 300):
        host, port = base.removeprefix("http://").split(":")
        self.cmd = [
            sys.executable,
            "-c",
            POLLER,
            host,
            port,
            "/api/health",
            str(period_s),
            str(max_s),
            "1" if fresh else "0",
        ]
        self.answers: list[list] = []

    def __enter__(self) -> Poller:
        self.proc = subprocess.Popen(self.cmd, stdout=subprocess.PIPE, text=True)
        time.sleep(0.5)  # its interpreter is up
        return self

    def __exit__(self, *exc) -> None:
        self.proc.terminate()
        out, _ = self.proc.communicate(timeout=30)
        self.answers = [json.loads(line) for line in out.splitlines() if line.startswith("[")]

    def within(self, t0: float, t1: float) -> list[list]:
        """The requests started in [t0, t1] (wall clock, time.time())."""
        return [a for a in self.answers if t0 <= a[0] <= t1]


class RssPeak:
    """A process's RSS, sampled every 20 ms in a thread: the peak between start and stop."""

    def __init__(self, pid: int):
        self.proc = psutil.Process(pid)
        self.peak = 0
        self._stop = threading.Event()

    def __enter__(self) -> RssPeak:
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        return self

    def _run(self) -> None:
        while not self._stop.wait(0.02):
            with contextlib.suppress(psutil.Error):
                self.peak = max(self.peak, self.proc.memory_info().rss)

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(5)


def settled_rss(pid: int, wait_s: float = 1.0) -> int:
    """The process's RSS [B] after wait_s (freed buffers given back)."""
    time.sleep(wait_s)
    return psutil.Process(pid).memory_info().rss


def loop_counters(srv) -> dict:
    r = srv.get("/api/server")
    assert r.status_code == 200, r.text
    return r.json()


def loop_delta(before: dict, after: dict) -> dict:
    steps = after["steps"] - before["steps"]
    late = after["late_steps"] - before["late_steps"]
    return {
        "steps": steps,
        "late_steps": late,
        "late_fraction": round(late / steps, 4) if steps else None,
        "resyncs": after["resyncs"] - before["resyncs"],
    }


# =========================================================================== SIGTERM
# First in the module: each case has a server of its own, started and ended here (the
# module's shared server is not running yet).


def _descendants_by_env(cache: Path) -> list[psutil.Process]:
    """Live processes whose environment carries this server's MPCLAB_CACHE_DIR (the server
    and everything it started, even those reparented after it ended)."""
    out = []
    for p in psutil.process_iter():
        with contextlib.suppress(psutil.Error):
            if p.status() == psutil.STATUS_ZOMBIE:
                continue
            if p.environ().get("MPCLAB_CACHE_DIR") == str(cache):
                out.append(p)
    return out


class SigtermCase:
    """A full server with its own TMPDIR and MPCLAB_CACHE_DIR (a copy of the compiled
    functions cached here, so that it starts as fast as a configured lab), to be ended by
    SIGTERM: :meth:`sigterm` measures the stop and what it left behind."""

    def __init__(self, tmp_path: Path, env: dict | None = None):
        self.tmp = tmp_path / "tmp"
        self.cache = tmp_path / "cache"
        self.tmp.mkdir()
        self.cache.mkdir()
        for so in cache_dir().glob("*.so"):
            shutil.copy2(so, self.cache / so.name)
        self.cache_before = {p.name for p in self.cache.iterdir()}
        self.token = "hardening-teacher"
        self.server = ServerProcess(
            env={
                "TMPDIR": str(self.tmp),
                "MPCLAB_CACHE_DIR": str(self.cache),
                "MPCLAB_TEACHER_TOKEN": self.token,
                **(env or {}),
            },
            log_path=tmp_path / "server.log",
            cwd=ROOT,
        )

    def __enter__(self) -> SigtermCase:
        self.server.start()
        self.http = client_from(self.server.base, timeout=60)
        return self

    def __exit__(self, *exc) -> None:
        self.http.close()
        self.server.stop(5)
        for p in _descendants_by_env(self.cache):  # never leave one behind, even on failure
            with contextlib.suppress(psutil.Error):
                p.kill()

    def new_session(self) -> str:
        r = self.http.post("/api/sessions", json={}, headers={TOKEN_HEADER: self.token})
        assert r.status_code == 201, r.text
        return r.json()["id"]

    def sigterm(self) -> dict:
        """SIGTERM the server; returns the time it took to end, its exit code, and what it
        left: processes (its children, and any process with its cache dir in its
        environment), files in its TMPDIR, non-library files in its cache dir."""
        pid = self.server.pid
        proc = psutil.Process(pid)
        children = proc.children(recursive=True)
        child_info = [(c.pid, " ".join(c.cmdline()[:3])[:80]) for c in children]
        t0 = time.monotonic()
        os.kill(pid, signal.SIGTERM)
        try:
            code = self.server.proc.wait(SIGTERM_WAIT_S)
        except subprocess.TimeoutExpired:
            code = None
        stop_s = time.monotonic() - t0
        if code is None:
            self.server.proc.kill()
            self.server.proc.wait(10)
        time.sleep(0.5)  # a child being terminated goes
        left = [c for c in children if c.is_running() and c.status() != psutil.STATUS_ZOMBIE]
        left += [p for p in _descendants_by_env(self.cache) if p not in left]
        tmp_left = sorted(str(p.relative_to(self.tmp)) for p in self.tmp.rglob("*"))
        cache_left = sorted(
            str(p.relative_to(self.cache))
            for p in self.cache.rglob("*")
            # compiled libraries and their index (core.native) are the cache itself; an
            # index entry is one small file, never a temporary (".tmp")
            if not (p.parent == self.cache and p.suffix == ".so")
            and not (p == self.cache / "index")
            and not (p.parent == self.cache / "index" and p.suffix != ".tmp")
        )
        return {
            "stop_s": round(stop_s, 2),
            "exit_code": code,
            "children_at_sigterm": child_info,
            "processes_left": [(p.pid, " ".join(p.cmdline()[:3])[:80]) for p in left],
            "tmp_left": tmp_left,
            "cache_left": cache_left,
        }


def check_sigterm(name: str, r: dict, **extra) -> None:
    line = report(f"sigterm {name}", **r, **extra)
    assert r["exit_code"] is not None and r["stop_s"] <= SIGTERM_STOP_S, line
    assert not r["processes_left"], line
    assert not r["tmp_left"] and not r["cache_left"], line


@pytest.mark.timeout(120)
def test_sigterm_when_idle(tmp_path):
    with SigtermCase(tmp_path) as case:
        time.sleep(1.0)
        r = case.sigterm()
        log = case.server.log_text()
    check_sigterm("idle", r)
    # a clean start (the launcher's readiness checks on both ports included) and stop: no
    # traceback in the log (a bare connection to the 3D port logged a failed handshake)
    assert "Traceback" not in log and "handshake failed" not in log, log[-3000:]


@pytest.mark.timeout(180)
def test_sigterm_with_twenty_sessions_live_and_their_streams_open(tmp_path):
    """20 sessions live, each moving to a target and followed by its stream, then SIGTERM."""
    from websockets.asyncio.client import connect

    # 20 seats whatever the loop's budget makes of this machine: the test is the shutdown
    env = {"MPCLAB_MAX_SESSIONS": str(LIVE_SESSIONS + 4), "MPCLAB_LOOP_BUDGET": "0"}
    with SigtermCase(tmp_path, env) as case:
        sids = [case.new_session() for _ in range(LIVE_SESSIONS)]
        for sid in sids:
            r = case.http.post(
                f"/api/sessions/{sid}/target",
                json={"x": 0.35, "y": -0.15, "z": 0.45, "roll": 170, "pitch": 20, "yaw": -160},
            )
            assert r.status_code == 200, r.text
        ws_base = case.server.base.replace("http://", "ws://")
        streaming: list[str] = []
        ended: list[str] = []
        ready = threading.Event()

        async def follow(sid: str) -> None:
            try:
                async with connect(  # a student each, from an address each
                    f"{ws_base}/api/sessions/{sid}/stream",
                    proxy=None,
                    open_timeout=30,
                    local_addr=(f"127.0.8.{sids.index(sid) + 1}", 0),
                ) as ws:
                    await asyncio.wait_for(ws.recv(), 30)
                    streaming.append(sid)
                    if len(streaming) == len(sids):
                        ready.set()
                    async with asyncio.timeout(SIGTERM_WAIT_S + 30):  # bounded: until closed
                        async for _ in ws:
                            pass
                ended.append("closed")
            except Exception as exc:  # the server went away: how, is reported
                ended.append(type(exc).__name__)

        async def all_streams() -> None:
            await asyncio.gather(*(follow(sid) for sid in sids))

        streams = threading.Thread(target=asyncio.run, args=(all_streams(),), daemon=True)
        streams.start()
        assert ready.wait(60), f"{len(streaming)} of {len(sids)} streams open"
        health = case.http.get("/api/health").json()
        r = case.sigterm()
        streams.join(30)
    check_sigterm(
        "live",
        r,
        sessions=len(sids),
        streams_open=health["guards"]["stream_clients"],
        streams_ended={k: ended.count(k) for k in set(ended)},
    )
    assert not streams.is_alive()


@pytest.mark.timeout(180)
def test_sigterm_during_an_upload(tmp_path, record30):
    """A 30 MB run record is being parsed (its worker process is up), then SIGTERM."""
    raw, samples = record30
    with SigtermCase(tmp_path) as case:
        sid = case.new_session()
        outcome: dict = {}

        def upload() -> None:
            t0 = time.monotonic()
            try:
                with client_from(case.server.base, timeout=120) as c:
                    resp = c.post(
                        f"/api/sessions/{sid}/replay",
                        content=raw,
                        headers={"Content-Type": "application/json"},
                    )
                outcome["status"] = resp.status_code
            except httpx.HTTPError as exc:
                outcome["status"] = type(exc).__name__
            outcome["after_s"] = round(time.monotonic() - t0, 2)

        uploader = threading.Thread(target=upload, daemon=True)
        uploader.start()
        server = psutil.Process(case.server.pid)
        deadline = time.monotonic() + 60
        workers: list = []
        while not workers and time.monotonic() < deadline and uploader.is_alive():
            workers = [
                c for c in server.children(recursive=True) if "spawn_main" in " ".join(c.cmdline())
            ]
            time.sleep(0.05)
        time.sleep(0.5)  # the worker has the record
        busy = uploader.is_alive()
        r = case.sigterm()
        uploader.join(60)
    check_sigterm(
        "upload",
        r,
        record_bytes=len(raw),
        samples=samples,
        workers_seen=len(workers),
        upload_in_flight_at_sigterm=busy,
        upload=outcome,
    )
    assert workers and busy, "the upload was not in its worker at SIGTERM"


@pytest.mark.timeout(180)
# (9, 3): a new horizon on the compiled path, built (and compiled) in a worker process for
# seconds; (50, 10): the live lab's largest, on the numeric path (built in well under 1 s)
@pytest.mark.parametrize("horizons", [(9, 3), (50, 10)], ids=["9-3", "50-10"])
def test_sigterm_during_a_configuration_change_that_builds_a_controller(tmp_path, horizons):
    """PUT .../config with new horizons (a new controller to build) sent just before
    SIGTERM. (50, 10) builds in well under a second here, so SIGTERM may come after its
    answer; (9, 3) compiles in a worker process for seconds: SIGTERM must come before its
    answer, and the worker must go with the server."""
    p, m = horizons
    change = {"mpc": {"prediction_horizon": p, "control_horizon": m}}
    with SigtermCase(tmp_path) as case:
        sid = case.new_session()
        outcome: dict = {}
        sent = threading.Event()

        def put() -> None:
            t0 = time.monotonic()
            try:
                with client_from(case.server.base, timeout=120) as c:
                    sent.set()
                    resp = c.put(f"/api/sessions/{sid}/config", json=change)
                outcome["status"] = resp.status_code
                outcome["body"] = resp.text[:200]
            except httpx.HTTPError as exc:
                outcome["status"] = type(exc).__name__
            outcome["after_s"] = round(time.monotonic() - t0, 2)

        putter = threading.Thread(target=put, daemon=True)
        putter.start()
        sent.wait(10)
        time.sleep(SIGTERM_AFTER_PUT_S)  # the request is in the server, the build under way
        answered_before = bool(outcome)
        r = case.sigterm()
        putter.join(60)
    check_sigterm(f"build {p}/{m}", r, put=outcome, put_answered_before_sigterm=answered_before)
    if horizons == (9, 3):
        assert not answered_before, "the build was over before SIGTERM: not this state"


# =========================================================================== seats
def test_one_client_address_cannot_take_every_seat_the_teacher_exempt(srv):
    """MPCLAB_MAX_SESSIONS=6, MPCLAB_MAX_SESSIONS_PER_CLIENT=2: 127.0.0.2 gets two seats,
    its third is 429 in the envelope; another address still gets one; the teacher's token
    (from 127.0.0.2 too) is not held to the per-client cap."""
    made: list[str] = []
    try:
        with client_from(srv.base, "127.0.0.2") as a, client_from(srv.base, "127.0.0.3") as b:
            codes = []
            for _ in range(PER_CLIENT):
                r = a.post("/api/sessions")
                codes.append(r.status_code)
                if r.status_code == 201:
                    made.append(r.json()["id"])
            third = a.post("/api/sessions")
            other = b.post("/api/sessions")
            if other.status_code == 201:
                made.append(other.json()["id"])
            teacher = a.post("/api/sessions", headers=srv.teacher)
            if teacher.status_code == 201:
                made.append(teacher.json()["id"])
            seats = loop_counters(srv)
        line = report(
            "seats",
            first_two=codes,
            third=third.status_code,
            third_msg=third.text[:160],
            other_address=other.status_code,
            teacher_same_address=teacher.status_code,
            seats_used=seats["seats_used"],
        )
        assert codes == [201] * PER_CLIENT, line
        detail = envelope(third, 429)
        assert detail[0]["field"] == "session", line
        assert third.headers.get("Retry-After"), line
        assert other.status_code == 201 and teacher.status_code == 201, line
        assert seats["seats_used"] == PER_CLIENT + 2, line
    finally:
        for sid in made:
            srv.client.delete(f"/api/sessions/{sid}")


# =========================================================================== slow heads
async def _slow_client(
    host: str,
    port: int,
    out: list,
    *,
    at_once: bytes = b"",
    dribble: bytes = b" ",
    seconds: float = SLOW_SEND_S,
    close_wait_s: float = 0.0,
    source: str | None = None,
) -> None:
    """One slow client: sends ``at_once``, then ``dribble`` a byte every
    SLOW_BYTE_PERIOD_S (over again when it runs out) for ``seconds`` or until the server
    answers or closes, then waits at most ``close_wait_s`` for that; records what came."""
    loop = asyncio.get_running_loop()
    result = {"closed_by_server": False, "bytes_sent": 0, "answer": b"", "source": source}
    opened = loop.time()  # before the connection: the server's deadline starts later
    try:
        reader, writer = await asyncio.open_connection(
            host, port, local_addr=(source, 0) if source else None
        )
    except OSError as exc:
        result["connect_error"] = repr(exc)
        out.append(result)
        return
    writer.write(at_once)
    reading = asyncio.ensure_future(reader.read(4096))
    try:
        while loop.time() - opened < seconds and not reading.done():
            i = result["bytes_sent"] % len(dribble)
            writer.write(dribble[i : i + 1])
            result["bytes_sent"] += 1
            try:
                await writer.drain()
            except ConnectionError:
                break
            await asyncio.wait({reading}, timeout=SLOW_BYTE_PERIOD_S)
        await asyncio.wait({reading}, timeout=close_wait_s)
        if reading.done():
            with contextlib.suppress(ConnectionError):
                result["answer"] = reading.result()
            result["closed_by_server"] = True
            result["closed_after_s"] = loop.time() - opened
    finally:
        reading.cancel()
        writer.close()
        with contextlib.suppress(Exception):
            await writer.wait_closed()
        out.append(result)


async def _slow_head(host: str, port: int, out: list) -> None:
    """A request head a byte every SLOW_BYTE_PERIOD_S for SLOW_SEND_S (it never ends), then
    at most SLOW_CLOSE_WAIT_S for the server to close."""
    head = b"GET /api/health HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Slow: " + b"a" * 4096
    await _slow_client(host, port, out, dribble=head, close_wait_s=SLOW_CLOSE_WAIT_S)


@pytest.mark.timeout(180)
def test_slow_request_heads_do_not_lock_out_legitimate_requests(srv):
    """300 sockets send a request head a byte every 0.5 s for 15 s; meanwhile a legitimate
    GET /api/health on a new connection every 0.5 s: every one answered 200; every slow
    socket closed by the server, none before its head deadline (HEAD_TIMEOUT_S)."""
    host, port = srv.base.removeprefix("http://").split(":")

    async def attack() -> list:
        out: list = []
        await asyncio.gather(*(_slow_head(host, int(port), out) for _ in range(SLOW_SOCKETS)))
        return out

    with Poller(srv.base, LEGIT_PERIOD_S, fresh=True, max_s=SLOW_SEND_S + 5) as legit:
        t0 = time.time()
        slow = asyncio.run(attack())
        t1 = t0 + SLOW_SEND_S
    during = legit.within(t0, t1)
    closed = [s for s in slow if s["closed_by_server"]]
    times = [s["closed_after_s"] for s in closed]
    answers = {s["answer"][:40] for s in closed}
    line = report(
        "slow heads",
        sockets=len(slow),
        connect_errors=sum("connect_error" in s for s in slow),
        closed_by_server=len(closed),
        closed_after_s_min=round(min(times), 2) if times else None,
        closed_after_s_max=round(max(times), 2) if times else None,
        answers_to_slow=[a.decode("latin-1") for a in answers],
        head_timeout_s=HEAD_TIMEOUT_S,
        legit_requests=len(during),
        legit_200=sum(a[2] == 200 for a in during),
        legit_max_latency_s=round(max((a[1] for a in during), default=0), 3),
        legit_other=[a[2] for a in during if a[2] != 200][:5],
    )
    assert len(slow) == SLOW_SOCKETS and not any("connect_error" in s for s in slow), line
    assert len(during) >= 0.6 * SLOW_SEND_S / LEGIT_PERIOD_S, line  # the poller ran
    assert all(a[2] == 200 for a in during), line
    assert len(closed) == SLOW_SOCKETS, line
    assert min(times) >= HEAD_TIMEOUT_S, line  # none before its deadline


async def _slow_body(host, port, source, path, length, seconds, out) -> None:
    """A whole request head, then its body a byte every SLOW_BYTE_PERIOD_S for ``seconds``;
    what the server answered meanwhile."""
    head = (
        f"POST {path} HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"
        f"Content-Length: {length}\r\n\r\n"
    ).encode()
    await _slow_client(host, port, out, at_once=head, seconds=seconds, source=source)


@pytest.mark.timeout(180)
def test_slow_request_bodies_do_not_lock_out_legitimate_requests(srv):
    """160 requests whose heads arrive whole and whose bodies come a byte every 0.5 s (8 from
    each of 20 addresses: more than the 128 requests answered at once). Meanwhile a GET
    /api/health every 0.5 s is answered 200 every time: a body on its way holds no answer's
    slot. A 9th body from one address, and a 3rd large upload at once, get 503 at once."""
    host, port = srv.base.removeprefix("http://").split(":")
    per_client = security.MAX_BODIES_PER_CLIENT
    sources = [f"127.0.4.{i + 1}" for i in range(SLOW_BODY_ADDRESSES)]

    async def attack() -> tuple[list, list, list]:
        slow: list = []
        extra: list = []
        large: list = []
        tasks = [
            _slow_body(host, int(port), src, "/api/target", 1000, SLOW_BODY_S, slow)
            for src in sources
            for _ in range(per_client)
        ]
        tasks += [  # uploads (the replay route takes 32 MiB), all from one more address
            _slow_body(host, int(port), "127.0.4.200", "/api/replay", 30_000_000, 4.0, large)
            for _ in range(security.MAX_LARGE_BODIES + 1)
        ]
        running = [asyncio.ensure_future(t) for t in tasks]
        await asyncio.sleep(2.0)  # every slow body is on its way
        await _slow_body(host, int(port), sources[0], "/api/target", 1000, 3.0, extra)
        await asyncio.gather(*running)
        return slow, extra, large

    with Poller(srv.base, LEGIT_PERIOD_S, fresh=True, max_s=SLOW_BODY_S + 10) as legit:
        t0 = time.time()
        slow, extra, large = asyncio.run(attack())
        t1 = t0 + SLOW_BODY_S
    during = legit.within(t0 + 1.0, t1)
    line = report(
        "slow bodies",
        sockets=len(slow),
        connect_errors=sum("connect_error" in r for r in slow + extra + large),
        answered_early=[r["answer"][:12].decode("latin-1") for r in slow if r["answer"]][:5],
        extra=[r["answer"][:40].decode("latin-1") for r in extra],
        large=[r["answer"][:12].decode("latin-1") for r in large],
        legit_requests=len(during),
        legit_other=[a[2] for a in during if a[2] != 200][:5],
    )
    assert not any("connect_error" in r for r in slow + extra + large), line
    assert len(slow) == SLOW_BODY_ADDRESSES * per_client > security.MAX_IN_FLIGHT, line
    assert not any(r["answer"] for r in slow), line  # each within its deadline and its cap
    assert len(during) >= 0.6 * (SLOW_BODY_S - 1) / LEGIT_PERIOD_S, line  # the poller ran
    assert all(a[2] == 200 for a in during), line
    assert extra and extra[0]["answer"].startswith(b"HTTP/1.1 503"), line
    assert sum(r["answer"].startswith(b"HTTP/1.1 503") for r in large) == 1, line


# =========================================================================== WebSocket burst
@pytest.mark.timeout(180)
def test_two_hundred_websockets_at_once_hold_the_cap(srv):
    """200 WebSockets to /api/stream opened at the same moment (from 100 loopback addresses,
    2 each): at most MAX_STREAM_CLIENTS accepted, the others refused with 503 in the
    envelope; meanwhile a legitimate HTTP request is answered; afterwards none is left."""
    from websockets.asyncio.client import connect
    from websockets.exceptions import InvalidStatus

    cap = security.MAX_STREAM_CLIENTS
    url = srv.base.replace("http://", "ws://") + "/api/stream"
    addresses = [f"127.0.1.{1 + i % WS_ADDRESSES}" for i in range(WS_BURST)]

    async def burst():
        gate, hold = asyncio.Event(), asyncio.Event()
        outcome: list = []
        bodies: list = []

        async def one(address: str) -> None:
            await gate.wait()
            try:
                async with connect(url, proxy=None, open_timeout=60, local_addr=(address, 0)) as ws:
                    await asyncio.wait_for(ws.recv(), 60)
                    outcome.append(101)
                    await hold.wait()
            except InvalidStatus as exc:
                outcome.append(exc.response.status_code)
                bodies.append(exc.response.body)
            except Exception as exc:
                outcome.append(type(exc).__name__)

        tasks = [asyncio.create_task(one(a)) for a in addresses]
        await asyncio.sleep(0.2)
        gate.set()
        loop = asyncio.get_running_loop()
        deadline = loop.time() + 90
        while len(outcome) < WS_BURST and loop.time() < deadline:
            await asyncio.sleep(0.05)
        with client_from(srv.base, timeout=30) as c:  # legitimate, with the streams held
            health = await asyncio.to_thread(c.get, "/api/health")
            state = await asyncio.to_thread(c.get, "/api/state")
        hold.set()
        await asyncio.wait_for(asyncio.gather(*tasks), 60)
        return outcome, bodies, health, state

    outcome, bodies, health, state = asyncio.run(burst())
    accepted = outcome.count(101)
    refused = outcome.count(503)
    others = [o for o in outcome if o not in (101, 503)]
    guards = health.json()["guards"] if health.status_code == 200 else {}
    deadline = time.monotonic() + 15
    while time.monotonic() < deadline:
        left = srv.get("/api/health").json()["guards"]["stream_clients"]
        if not left:
            break
        time.sleep(0.2)
    line = report(
        "websocket burst",
        opened=WS_BURST,
        cap=cap,
        accepted=accepted,
        refused_503=refused,
        other=others[:10],
        health_during=health.status_code,
        state_during=state.status_code,
        stream_peak=guards.get("stream_peak"),
        stream_clients_after=left,
    )
    assert len(outcome) == WS_BURST and not others, line
    assert accepted <= cap and accepted + refused == WS_BURST, line
    assert accepted == cap, line  # the cap is reached: nothing refused below it
    for body in bodies:
        assert json.loads(body)["detail"][0]["msg"], body
    assert health.status_code == 200 and state.status_code == 200, line
    assert guards["stream_peak"] <= cap, line
    assert left == 0, line


# =========================================================================== upload
@pytest.mark.timeout(240)
def test_a_30_mb_upload_and_its_replay_keep_the_server_answering(srv, record30):
    """A ~30 MB run record uploaded while /api/health is polled every 50 ms, then fetched
    back for replay: the health answers over 100 ms are counted (at most MAX_SLOW_HEALTH
    over the upload and the replay), the loop has no resync, the server's RSS grows by at
    most RSS_PER_RUN times the file per stored run (settled, after the upload and after the
    replay; the peak is reported), and the replay is decimated."""
    raw, samples = record30
    pid = srv.get("/api/health").json()["pid"]
    with own_session(srv) as sid:
        time.sleep(1.0)
        before = loop_counters(srv)
        rss0 = settled_rss(pid)
        with Poller(srv.base, HEALTH_PERIOD_S) as health, RssPeak(pid) as peak:
            t_base0 = time.time()
            time.sleep(BASELINE_S)  # the machine's own missed deadlines, without an upload
            t_up0 = time.time()
            up = srv.post(
                f"/api/sessions/{sid}/replay",
                content=raw,
                headers={"Content-Type": "application/json"},
            )
            t_up1 = time.time()
            rss1 = settled_rss(pid)
            run_id = up.json().get("id") if up.status_code == 200 else None
            t_get0 = time.time()
            got = srv.get(f"/api/sessions/{sid}/runs/{run_id}")
            t_get1 = time.time()
            rss2 = settled_rss(pid)
        after = loop_counters(srv)
    baseline = health.within(t_base0, t_up0)
    slow_base = [round(a[1], 3) for a in baseline if a[1] > HEALTH_SLOW_S]
    during_up = health.within(t_up0, t_up1)
    during_get = health.within(t_get0, t_get1)
    slow_up = [round(a[1], 3) for a in during_up if a[1] > HEALTH_SLOW_S]
    slow_get = [round(a[1], 3) for a in during_get if a[1] > HEALTH_SLOW_S]
    lane = next(iter(got.json()["lanes"].values())) if got.status_code == 200 else {}
    mb = 1e6
    line = report(
        "upload",
        file_mb=round(len(raw) / mb, 1),
        samples=samples,
        upload_status=up.status_code,
        upload_s=round(t_up1 - t_up0, 2),
        upload_answer=up.text[:160],
        health_baseline=len(baseline),
        health_over_100ms_baseline=slow_base,
        health_during_upload=len(during_up),
        health_over_100ms_upload=slow_up,
        slow_at_s=[round(a[0] - t_up0, 2) for a in during_up + during_get if a[1] > HEALTH_SLOW_S],
        replay_status=got.status_code,
        replay_s=round(t_get1 - t_get0, 2),
        replay_bytes=len(got.content),
        replay_frames=len(lane.get("t", ())),
        replay_every=lane.get("every"),
        health_during_replay=len(during_get),
        health_over_100ms_replay=slow_get,
        health_max_latency_s=round(max((a[1] for a in during_up + during_get), default=0), 3),
        health_not_200=[a[2] for a in during_up + during_get if a[2] != 200][:5],
        rss_mb_before=round(rss0 / mb),
        rss_mb_after_upload=round(rss1 / mb),
        rss_mb_after_replay=round(rss2 / mb),
        rss_mb_peak=round(peak.peak / mb),
        rss_bound_mb=round((rss0 + RSS_PER_RUN * len(raw)) / mb),
        loop=loop_delta(before, after),
    )
    assert up.status_code == 200 and up.json()["samples"] == samples, line
    assert got.status_code == 200, line
    assert lane["samples"] == samples and 2 <= len(lane["t"]) <= 2000 < samples, line
    assert during_up and all(a[2] == 200 for a in during_up + during_get), line
    assert len(slow_up) + len(slow_get) <= MAX_SLOW_HEALTH, line
    assert after["resyncs"] == before["resyncs"], line
    assert rss1 - rss0 <= RSS_PER_RUN * len(raw), line
    assert rss2 - rss0 <= RSS_PER_RUN * len(raw), line


# =========================================================================== largest horizon
@pytest.mark.timeout(240)
def test_the_schemas_largest_horizon_is_answered_in_bounded_time_while_serving(srv):
    """PUT .../config {"mpc": {"prediction_horizon": 100, "control_horizon": 100}} (the
    schema's maximum) is answered within MAX_HORIZON_TIMEOUT_S (200, or a 422 that names
    the limit), and meanwhile /api/health (polled every 0.2 s) and another session's write
    are answered."""
    with own_session(srv) as sid, own_session(srv) as other:
        before = loop_counters(srv)
        side: dict = {}

        def other_write() -> None:  # another session's target, while the build runs
            time.sleep(1.0)
            t0 = time.monotonic()
            with client_from(srv.base, "127.0.0.4", timeout=MAX_HORIZON_TIMEOUT_S) as c:
                try:
                    resp = c.post(
                        f"/api/sessions/{other}/target",
                        json={"x": 0.4, "y": 0.2, "z": 0.4, "roll": 180, "pitch": 0, "yaw": 150},
                    )
                    side["status"] = resp.status_code
                except httpx.HTTPError as exc:
                    side["status"] = type(exc).__name__
            side["after_s"] = round(time.monotonic() - t0, 2)

        writer = threading.Thread(target=other_write, daemon=True)
        with Poller(srv.base, 0.2) as health:
            writer.start()
            t0 = time.time()
            try:
                with client_from(srv.base, timeout=MAX_HORIZON_TIMEOUT_S) as c:
                    r = c.put(f"/api/sessions/{sid}/config", json=MAX_HORIZON)
                status, body = r.status_code, r.text
            except httpx.TimeoutException:
                status, body = "timeout", ""
            t1 = time.time()
            writer.join(MAX_HORIZON_TIMEOUT_S)
            time.sleep(2.0)  # the live loop with the new controller, if it was applied
            after = loop_counters(srv)
        state = srv.get(f"/api/sessions/{sid}/state").json()
    during = health.within(t0, t1)
    line = report(
        "largest horizon",
        status=status,
        answer=body[:300],
        answered_s=round(t1 - t0, 2),
        health_during=len(during),
        health_200=sum(a[2] == 200 for a in during),
        health_max_latency_s=round(max((a[1] for a in during), default=0), 3),
        other_write=side,
        loop=loop_delta(before, after),
        session_realtime=state.get("realtime"),
    )
    assert status in (200, 422), line
    if status == 422:
        fields = {d["field"] for d in envelope(r, 422)}
        assert fields & {"mpc.prediction_horizon", "mpc.control_horizon"}, line
    else:
        assert r.json()["mpc"]["prediction_horizon"] == 100, line
    assert all(a[2] == 200 for a in during), line
    assert len(during) >= min(3, (t1 - t0) / 0.2 - 2), line  # the poller kept getting answers
    assert side.get("status") == 200, line


@pytest.mark.timeout(120)
def test_the_largest_horizon_once_live_does_not_stall_the_other_sessions(srv):
    """Beyond answering it: once a session runs the schema's largest horizon, the one loop
    thread that steps every session must still keep them in real time (the scheduler has
    no resync over LIVE_WATCH_S), as it does for IPOPT by refusing it live."""
    with own_session(srv) as sid, own_session(srv) as other:
        r = srv.put(f"/api/sessions/{sid}/config", MAX_HORIZON)
        before = loop_counters(srv)
        time.sleep(LIVE_WATCH_S)
        after = loop_counters(srv)
        mine = srv.get(f"/api/sessions/{sid}/state").json().get("realtime")
        theirs = srv.get(f"/api/sessions/{other}/state").json().get("realtime")
    line = report(
        "largest horizon live",
        status=r.status_code,
        watched_s=LIVE_WATCH_S,
        loop=loop_delta(before, after),
        session_realtime=mine,
        other_session_realtime=theirs,
    )
    assert r.status_code in (200, 422), line
    assert after["resyncs"] == before["resyncs"], line
