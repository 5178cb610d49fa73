"""The web server's guards, declared where the routes are, and ``/api/health``.

* **Host** (DNS rebinding): Starlette's ``TrustedHostMiddleware``. Bound to loopback, the
  server answers requests for 127.0.0.1, [::1] or localhost only (400 otherwise); a wider
  bind (``--host 0.0.0.0``, asked for explicitly and warned about) accepts any Host.
* **Origin** (:class:`Guard`, one ASGI middleware): a WebSocket handshake whose ``Origin`` is
  not the page's own origin (the scheme://host:port the client used, i.e. its ``Host``
  header) is refused (403). So is a state-changing request (POST, PUT, PATCH, DELETE) from a
  foreign origin (a cross-site form or fetch). A request *without* ``Origin`` is accepted:
  browsers always send it on WebSocket handshakes and on cross-origin POSTs, and tools
  (tests, curl, the scripts) send none. ``Origin: null`` counts as foreign.
* **Body size** (:class:`Guard`): every request body is capped at :data:`MAX_BODY_BYTES`
  (413), chunked bodies included. A route that takes more declares it where it is defined,
  ``openapi_extra={"x-max-body-bytes": N}``; :func:`install` reads the declarations off the
  app's routes, so renaming a route keeps its limit. A body is received within
  :data:`BODY_TIMEOUT_S`, longer while it keeps coming at :data:`MIN_BODY_RATE` (408); at
  most :data:`MAX_BODIES_PER_CLIENT` at once from one address and :data:`MAX_LARGE_BODIES`
  large ones server-wide (503), before the request
  counts among the :data:`MAX_IN_FLIGHT` being answered: slow bodies hold no answer's slot.
* **Rate limits**: the ``limits`` package (moving window per client address), attached to
  the routes they guard as a FastAPI dependency (:meth:`RateLimits.limit`): 429 with
  ``Retry-After``.
* **Controller builds**: a configuration change may compile a new controller; at most
  :data:`BUILD_PER_CLIENT` such changes per client and :data:`BUILD_MAX` server-wide are in
  flight (:meth:`Builds.slot`, a dependency of the routes that build; 429 beyond).
* **Live stream** (every WebSocket route): at most :data:`MAX_STREAM_CLIENTS` clients (503
  beyond; the slot is taken at the handshake, so a burst cannot overshoot the cap), and
  :data:`MAX_STREAMS_PER_CLIENT` from one address (429; the teacher's token, in
  ``X-Teacher-Token``, is exempt). A client
  that takes no data for :data:`SEND_TIMEOUT_S` is dropped (the page reconnects).

Every refusal is the API's one error envelope (:mod:`mpclab.app.errors`).
``GET /api/health`` reports the process (pid, RSS, threads, asyncio tasks, open files), the
stream and what was refused; ``scripts/soak.py`` reads it.
"""

from __future__ import annotations

import asyncio
import contextlib
import ctypes
import ipaddress
import json
import math
import os
import re
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from urllib.parse import urlsplit

from fastapi import APIRouter, Depends, Request
from limits import RateLimitItem, parse
from limits.storage import MemoryStorage
from limits.strategies import MovingWindowRateLimiter
from starlette.middleware.trustedhost import TrustedHostMiddleware

from .errors import ApiError

MAX_BODY_BYTES = 64 * 1024  # B: the largest request body (a full ConfigIn is ~2 KB)
MAX_WS_MESSAGE_BYTES = 64 * 1024  # B: the largest WebSocket message a client may send
MAX_IN_FLIGHT = 128  # HTTP requests being answered at once (503 beyond); idle sockets free
BODY_TIMEOUT_S = 30.0  # s any request body may take (408 beyond, unless it keeps coming)
#: B/s: a body that keeps coming at this average rate has longer than BODY_TIMEOUT_S, its
#: deadline being BODY_TIMEOUT_S + the bytes received / MIN_BODY_RATE after it started. A
#: 32 MiB upload at 1 MB/s arrives (a flat 30 s refused one on loopback in the class soak,
#: a 20 MB run, while the loop took the server's core); a byte every 0.5 s still ends at 30 s
MIN_BODY_RATE = 64 * 1024
#: Bodies being received at once from one client address (503 beyond). A body on its way is
#: not a request being answered: 128 slow bodies counted in flight locked everyone out
MAX_BODIES_PER_CLIENT = 8
#: Bodies above LARGE_BODY_BYTES (uploads, up to 32 MiB) received at once server-wide (503
#: beyond): each is held whole before its route runs
MAX_LARGE_BODIES = 2
LARGE_BODY_BYTES = 1024 * 1024
MAX_STREAM_CLIENTS = 64  # live stream WebSocket clients at once (503 beyond)
#: ... and from one client address (429 beyond; the teacher's token is exempt): a student's
#: tabs and their followers, not a script taking every stream of the class
MAX_STREAMS_PER_CLIENT = 16
SEND_TIMEOUT_S = 5.0  # s a stream client may take no data before it is dropped
DISCONNECT_GRACE_S = 0.05  # s a WebSocket route has to end by itself once its client left
BUILD_PER_CLIENT = 2  # configuration changes in flight per client address
BUILD_MAX = 8  # and server-wide (uvicorn's worker threads: 40)
UNSAFE_METHODS = frozenset({"POST", "PUT", "PATCH", "DELETE"})
LOOPBACK_HOSTS = ("127.0.0.1", "localhost", "::1", "[::1]")


@dataclass
class GuardStats:
    """What the guards saw since the server started."""

    stream_clients: int = 0  # live stream clients now
    stream_peak: int = 0
    stream_total: int = 0  # handshakes accepted
    stream_dropped: int = 0  # clients dropped for taking no data for SEND_TIMEOUT_S
    refused_origin: int = 0
    refused_full: int = 0  # stream handshakes refused at MAX_STREAM_CLIENTS
    refused_per_client: int = 0  # ... and at MAX_STREAMS_PER_CLIENT from one address
    too_large: int = 0  # 413
    bodies_timed_out: int = 0  # 408: a body that did not arrive in time
    rate_limited: int = 0  # 429 by a rate limit
    busy: int = 0  # 429: too many configuration changes in flight
    bodies_refused: int = 0  # 503: a client's bodies, or the large ones, at their cap


@dataclass
class Settings:
    """The guards' limits (defaults above). ``body_limits``: (methods, path regex, bytes) of
    the routes that declared a larger body (filled by :func:`install`)."""

    loopback_only: bool = True
    max_body_bytes: int = MAX_BODY_BYTES
    max_stream_clients: int = MAX_STREAM_CLIENTS
    max_streams_per_client: int = MAX_STREAMS_PER_CLIENT
    #: headers (dict) -> True for a handshake past the per-client cap (the teacher's token
    #: in X-Teacher-Token: a script that follows a whole class); None: none is
    stream_exempt: Callable[[dict], bool] | None = None
    send_timeout_s: float = SEND_TIMEOUT_S
    body_timeout_s: float = BODY_TIMEOUT_S
    min_body_rate: float = MIN_BODY_RATE
    build_per_client: int = BUILD_PER_CLIENT
    build_max: int = BUILD_MAX
    body_limits: list[tuple[frozenset, re.Pattern, int]] = field(default_factory=list)

    def body_limit(self, method: str, path: str) -> int:
        for methods, pattern, limit in self.body_limits:
            if method in methods and pattern.match(path):
                return limit
        return self.max_body_bytes


# --------------------------------------------------------------------------- pieces
def count_down(counts: dict, key) -> None:
    """One less of ``key`` in a count of things in progress (the key goes at zero)."""
    left = counts.get(key, 1) - 1
    if left > 0:
        counts[key] = left
    else:
        counts.pop(key, None)


def scope_client(scope) -> str:
    """The client address of an ASGI connection ("?" when the server gives none)."""
    return (scope.get("client") or ("?", 0))[0]


def is_loopback_name(host: str) -> bool:
    if host.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def split_host(value: str) -> tuple[str, int | None]:
    """``"[::1]:8000"`` -> ("::1", 8000); ``"localhost"`` -> ("localhost", None)."""
    value = value.strip()
    if value.startswith("["):
        host, _, rest = value[1:].partition("]")
        port = rest[1:] if rest.startswith(":") else ""
    elif value.count(":") == 1:
        host, _, port = value.partition(":")
    else:
        host, port = value, ""
    try:
        return host.lower(), (int(port) if port else None)
    except ValueError:
        return host.lower(), -1  # never equal to a real port


_DEFAULT_PORT = {"http": 80, "ws": 80, "https": 443, "wss": 443}
_PAGE_SCHEME = {"ws": "http", "wss": "https", "http": "http", "https": "https"}


def same_origin(origin: str, host_header: str, scheme: str) -> bool:
    """Whether an Origin header is the page's own origin: the scheme (http for ws, https for
    wss) and the host:port of the request's Host header."""
    try:
        o = urlsplit(origin)
        o_port = o.port
    except ValueError:
        return False
    if o.scheme != _PAGE_SCHEME.get(scheme, scheme) or not o.hostname:
        return False
    host, port = split_host(host_header)
    default = _DEFAULT_PORT.get(o.scheme)
    return o.hostname.lower() == host and (o_port or default) == (port or default)


class RateLimits:
    """Rate limits per client address, by the ``limits`` package (moving window, in memory).

    ``Depends(rate_limits.limit("compare", "4/minute"))`` on a route guards it: past the
    rate the route is answered 429 with ``Retry-After`` and does not run."""

    def __init__(self, stats: GuardStats | None = None):
        self.limiter = MovingWindowRateLimiter(MemoryStorage())
        self.stats = stats or GuardStats()
        self._pending: dict[tuple, int] = {}
        self._pending_lock = threading.Lock()
        self.rules: dict[str, RateLimitItem] = {}

    def limit(self, name: str, rate: str, exempt=None, charge_refused: bool = False):
        """A FastAPI dependency; ``exempt(request) -> bool`` lets some requests through (the
        teacher's). A request the route refuses (an error raised through the dependency)
        costs nothing, unless ``charge_refused``: for a route whose work is done before it
        can refuse (an upload is parsed in full to find it is not a run record)."""
        item = parse(rate)
        self.rules[name] = item

        def check(request: Request):
            if exempt is not None and exempt(request):
                yield
                return
            client = request.client.host if request.client else "?"
            key = (name, client)
            with self._pending_lock:  # calls let through whose charge is still to come
                pending = self._pending.get(key, 0)
                free = self.limiter.get_window_stats(item, name, client).remaining - pending
                if free > 0:
                    self._pending[key] = pending + 1
            if free <= 0:
                self.stats.rate_limited += 1
                reset = self.limiter.get_window_stats(item, name, client).reset_time
                retry = max(1, math.ceil(reset - time.time()))
                raise ApiError(
                    429,
                    "body",
                    f"too many {name} requests from this client: at most {item}; "
                    f"retry in {retry} s",
                    headers={"Retry-After": str(retry)},
                )
            try:
                yield  # the route runs; only a call that succeeds pays (a 409 or 422 does not)
                self.limiter.hit(item, name, client)
            except BaseException as exc:
                # ... unless charge_refused; a busy server's 503 is not the caller's doing
                if charge_refused and getattr(exc, "status", None) != 503:
                    self.limiter.hit(item, name, client)
                raise
            finally:
                with self._pending_lock:
                    count_down(self._pending, key)

        return Depends(check)

    def describe(self) -> dict:
        return {name: str(item) for name, item in self.rules.items()}


class Builds:
    """Configuration changes in flight (each may build a controller), per client and for
    the server: ``Depends(builds.slot)`` on the routes that build."""

    def __init__(self, settings: Settings, stats: GuardStats):
        self.settings, self.stats = settings, stats
        self._lock = threading.Lock()
        self._per_client: dict[str, int] = {}
        self._total = 0

    def slot(self, request: Request):
        client = request.client.host if request.client else "?"
        s = self.settings
        with self._lock:
            mine = self._per_client.get(client, 0)
            if mine >= s.build_per_client or self._total >= s.build_max:
                self.stats.busy += 1
                raise ApiError(
                    429,
                    "body",
                    "a configuration change is still being applied (building a controller for "
                    "new horizons takes a while the first time); retry when it is done",
                    headers={"Retry-After": "2"},
                )
            self._per_client[client] = mine + 1
            self._total += 1
        try:
            yield
        finally:
            with self._lock:
                count_down(self._per_client, client)
                self._total -= 1


class SlowClient(OSError):
    """Raised into a WebSocket route when its client took no data for SEND_TIMEOUT_S
    (Starlette turns an OSError from send into WebSocketDisconnect)."""


def _headers(scope) -> dict[str, str]:
    out: dict[str, str] = {}
    for k, v in scope.get("headers", ()):
        out.setdefault(k.decode("latin-1").lower(), v.decode("latin-1"))
    return out


def _envelope_bytes(detail: str, field: str = "request") -> bytes:
    """The API's one error envelope (mpclab.app.errors), for answers given here."""
    return json.dumps({"detail": [{"field": field, "msg": detail, "allowed": None}]}).encode()


async def _respond(send, status: int, detail: str, headers: dict | None = None) -> None:
    body = _envelope_bytes(detail)
    hdrs = [
        (b"content-type", b"application/json"),
        (b"content-length", str(len(body)).encode()),
        *((k.lower().encode(), str(v).encode()) for k, v in (headers or {}).items()),
    ]
    await send({"type": "http.response.start", "status": status, "headers": hdrs})
    await send({"type": "http.response.body", "body": body})


async def _refuse_handshake(scope, send, status: int, detail: str) -> None:
    """Refuse a WebSocket handshake with an HTTP status (403 when the server cannot send
    a response body on a handshake)."""
    if "websocket.http.response" in scope.get("extensions", {}):
        body = _envelope_bytes(detail)
        await send(
            {
                "type": "websocket.http.response.start",
                "status": status,
                "headers": [(b"content-type", b"application/json")],
            }
        )
        await send({"type": "websocket.http.response.body", "body": body})
    else:
        await send({"type": "websocket.close", "code": 1008, "reason": detail[:120]})


# --------------------------------------------------------------------------- middleware
class Guard:
    """The ASGI middleware: Origin, body size, the stream's client cap and send timeout."""

    def __init__(self, app, settings: Settings | None = None, stats: GuardStats | None = None):
        self.app = app
        self.settings = settings or Settings()
        self.stats = stats or GuardStats()
        self._in_flight = 0  # requests being answered (one event loop: no lock needed)
        self._bodies: dict[str, int] = {}  # bodies being received, per client address
        self._streams: dict[str, int] = {}  # live streams, per client address
        self._large_bodies = 0

    async def __call__(self, scope, receive, send):
        kind = scope["type"]
        if kind == "http":
            await self._http(scope, receive, send)
        elif kind == "websocket":
            await self._websocket(scope, receive, send)
        else:
            await self.app(scope, receive, send)

    def _origin_refused(self, headers: dict, scheme: str) -> str | None:
        origin = headers.get("origin")
        if origin is None or same_origin(origin, headers.get("host", ""), scheme):
            return None
        self.stats.refused_origin += 1
        return f"Origin {origin!r} refused: only the dashboard's own page may do this"

    # ------------------------------------------------------------------ http
    async def _http(self, scope, receive, send):
        headers = _headers(scope)
        method, path = scope.get("method", "GET"), scope.get("path", "")
        if method in UNSAFE_METHODS:
            refused = self._origin_refused(headers, scope.get("scheme", "http"))
            if refused:
                return await _respond(send, 403, refused)
        limit = self.settings.body_limit(method, path)
        length = headers.get("content-length")
        declared = None
        if length is not None:
            try:
                declared = int(length)
            except ValueError:
                return await _respond(send, 400, "Content-Length is not a number")
            if declared > limit:
                return await self._too_large(send, limit)
        body = await self._receive_body(scope, receive, send, headers, declared, limit)
        if body is None:
            return  # answered: too large, too slow, or too many at once
        # only now a request to answer: one whose body is still on its way holds no slot
        if self._in_flight >= MAX_IN_FLIGHT:
            self.stats.busy += 1
            return await _respond(
                send,
                503,
                "the server is answering too many requests at once; retry",
                {"Retry-After": 1},
            )
        self._in_flight += 1
        try:
            await self.app(scope, _Replay(body, receive), send)
        finally:
            self._in_flight -= 1

    async def _receive_body(self, scope, receive, send, headers, declared, limit):
        """The request's body, within its deadline (``body_timeout_s``, plus the time its
        bytes take at ``min_body_rate``) and the caps on bodies being received
        (MAX_BODIES_PER_CLIENT, MAX_LARGE_BODIES); None once it has been answered."""
        if declared == 0 or (declared is None and "transfer-encoding" not in headers):
            body = await self._read_body(receive, limit)  # none on its way: at once
            if body is None:
                await self._too_large(send, limit)
            return body
        client = scope_client(scope)
        large = (declared or limit) > LARGE_BODY_BYTES
        mine = self._bodies.get(client, 0)
        if mine >= MAX_BODIES_PER_CLIENT or (large and self._large_bodies >= MAX_LARGE_BODIES):
            self.stats.bodies_refused += 1
            what = (
                f"{MAX_LARGE_BODIES} large uploads are being received"
                if mine < MAX_BODIES_PER_CLIENT
                else f"{MAX_BODIES_PER_CLIENT} request bodies from this address are on their way"
            )
            await _respond(send, 503, f"{what}; retry", {"Retry-After": 2, "Connection": "close"})
            return None
        self._bodies[client] = mine + 1
        self._large_bodies += large
        timeout_s, rate = self.settings.body_timeout_s, self.settings.min_body_rate
        start = asyncio.get_running_loop().time()
        try:
            async with asyncio.timeout_at(start + timeout_s) as deadline:
                body = await self._read_body(
                    receive,
                    limit,
                    lambda size: deadline.reschedule(start + timeout_s + size / rate),
                )
        except TimeoutError:
            self.stats.bodies_timed_out += 1
            await _respond(
                send,
                408,
                f"the request body did not arrive in time: {timeout_s:g} s, and longer only "
                f"while it keeps coming at {rate / 1024:g} KiB/s on average",
                {"Connection": "close"},
            )
            return None
        finally:
            self._large_bodies -= large
            count_down(self._bodies, client)
        if body is None:
            await self._too_large(send, limit)
        return body

    async def _too_large(self, send, limit: int):
        self.stats.too_large += 1
        await _respond(
            send, 413, f"request body too large: at most {limit} bytes", {"Connection": "close"}
        )

    @staticmethod
    async def _read_body(receive, limit: int, received=None) -> bytes | None:
        """The whole body (None when over the limit); a disconnect ends it early.
        ``received(size)`` is told the bytes so far after each chunk."""
        chunks, size = [], 0
        while True:
            message = await receive()
            if message["type"] != "http.request":
                break
            chunk = message.get("body", b"")
            size += len(chunk)
            if size > limit:
                return None
            chunks.append(chunk)
            if received is not None:
                received(size)
            if not message.get("more_body", False):
                break
        return b"".join(chunks)

    # ------------------------------------------------------------------ websocket
    async def _websocket(self, scope, receive, send):
        headers = _headers(scope)
        refused = self._origin_refused(headers, scope.get("scheme", "ws"))
        if refused:
            return await _refuse_handshake(scope, send, 403, refused)
        stats = self.stats
        # the slot is taken here, before any await: concurrent handshakes cannot overshoot
        if stats.stream_clients >= self.settings.max_stream_clients:
            stats.refused_full += 1
            return await _refuse_handshake(
                scope,
                send,
                503,
                (
                    f"too many live clients (at most {self.settings.max_stream_clients}); close "
                    "a tab and reload"
                ),
            )
        client = scope_client(scope)
        mine = self._streams.get(client, 0)
        check = self.settings.stream_exempt
        exempt = bool(check and check(headers))  # the teacher's: not counted for the address
        if mine >= self.settings.max_streams_per_client and not exempt:
            stats.refused_per_client += 1
            return await _refuse_handshake(
                scope,
                send,
                429,
                (
                    f"this address already has {mine} live streams open (at most "
                    f"{self.settings.max_streams_per_client}); close a tab and reload"
                ),
            )
        stats.stream_clients += 1
        stats.stream_total += 1
        stats.stream_peak = max(stats.stream_peak, stats.stream_clients)
        if not exempt:
            self._streams[client] = mine + 1
        timeout = self.settings.send_timeout_s

        async def guarded_send(message):
            if message["type"] == "websocket.send":
                try:
                    async with asyncio.timeout(timeout):
                        await send(message)
                except TimeoutError:
                    stats.stream_dropped += 1
                    raise SlowClient(f"client took no data for {timeout:g} s") from None
                return
            await send(message)

        try:
            await self._run_until_gone(scope, receive, guarded_send)
        finally:
            stats.stream_clients -= 1
            if not exempt:
                count_down(self._streams, client)

    async def _run_until_gone(self, scope, receive, send) -> None:
        """Run a WebSocket route, and end it as soon as its client is gone. A route that
        only sends (the stream) would notice a departed client at its next send only (a
        quarter of a second while the simulation is paused); so the client's messages are
        read here, handed to the route through a small queue, and on the disconnect the
        route gets a moment to see it, then is cancelled. (A full queue stops the reading:
        the client is slowed down, nothing piles up.)"""
        inbox: asyncio.Queue = asyncio.Queue(maxsize=16)

        async def pump():
            while True:
                message = await receive()
                await inbox.put(message)
                if message["type"] == "websocket.disconnect":
                    return

        route = asyncio.create_task(self.app(scope, inbox.get, send))
        reader = asyncio.create_task(pump())
        try:
            await asyncio.wait({route, reader}, return_when=asyncio.FIRST_COMPLETED)
            if not route.done():
                await asyncio.wait({route}, timeout=DISCONNECT_GRACE_S)
            if not route.done():
                route.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await route
            if not route.cancelled():
                route.result()  # the route's own error, if any, goes to the server's log
        finally:
            for task in (route, reader):
                task.cancel()
            await asyncio.gather(route, reader, return_exceptions=True)


class _Replay:
    """An ASGI receive that hands over a body read beforehand, then the original receive
    (for http.disconnect)."""

    def __init__(self, body: bytes, receive):
        self._message = {"type": "http.request", "body": body, "more_body": False}
        self._receive = receive

    async def __call__(self):
        if self._message is not None:
            message, self._message = self._message, None
            return message
        return await self._receive()


# --------------------------------------------------------------------------- process
def process_status(pid: int | str = "self") -> dict:
    """RSS [kB], threads and open file descriptors of a process ("self": this one), by
    psutil; what cannot be read is left out ({} for a process that is gone)."""
    import psutil

    out: dict[str, float] = {}
    try:
        proc = psutil.Process(None if pid == "self" else int(pid))
        out["rss_kb"] = proc.memory_info().rss // 1024
        cpu = proc.cpu_times()
        out["cpu_s"] = cpu.user + cpu.system  # CPU time used since it started [s]
        out["threads"] = proc.num_threads()
        out["open_fds"] = proc.num_fds()  # POSIX only
    except (psutil.Error, ValueError, AttributeError):
        pass
    return out


def children_status() -> dict:
    """The server's worker processes (uploads, reports, builds, studies; recursive): how
    many, their RSS summed [kB] and their CPU time summed [s], so that the server's memory
    and CPU are told whole."""
    import psutil

    rss, cpu, n = 0, 0.0, 0
    try:
        for child in psutil.Process().children(recursive=True):
            with contextlib.suppress(psutil.Error):
                rss += child.memory_info().rss // 1024
                times = child.cpu_times()
                cpu += times.user + times.system
                n += 1
    except psutil.Error:
        pass
    return {"processes": n, "rss_kb": rss, "cpu_s": cpu}


class _MallInfo2(ctypes.Structure):
    _fields_ = [
        (name, ctypes.c_size_t)
        for name in (
            "arena", "ordblks", "smblks", "hblks", "hblkhd",
            "usmblks", "fsmblks", "uordblks", "fordblks", "keepcost",
        )
    ]  # fmt: skip


def _libc():
    try:
        return ctypes.CDLL(None)
    except OSError:
        return None


def heap_status() -> dict:
    """Where the process's memory is, to tell a leak from memory the allocator keeps:
    Python's allocated blocks (objects that live), and glibc's heap (``mallinfo2``: in use,
    mapped for large blocks, and free but kept in its arenas); {} where not glibc."""
    out: dict[str, int] = {"python_blocks": sys.getallocatedblocks()}
    fn = getattr(_libc(), "mallinfo2", None)
    if fn is None:
        return out
    fn.restype = _MallInfo2
    m = fn()
    out["malloc_in_use_kb"] = (m.uordblks + m.hblkhd) // 1024
    out["malloc_mapped_kb"] = m.hblkhd // 1024
    out["malloc_free_kb"] = m.fordblks // 1024  # freed, kept by the arenas (fragments)
    return out


#: glibc's mmap threshold [B]: larger blocks (an upload's arrays, a run's record, a zip) get
#: pages of their own, given back when freed. Left to itself glibc raises the threshold to the
#: largest block freed (up to 32 MB), so later ones come from its arenas, which keep the
#: pages freed: in the class soak (19 sessions, 12 min) Python's live blocks stayed at
#: 0.92-0.94 M while the arenas' free memory went 36 -> 155 MB, most of the RSS growth.
MMAP_THRESHOLD_B = 1 << 20
HEAP_TRIM_EVERY_S = 30.0  # s between malloc_trim calls: freed pages back to the system
_M_MMAP_THRESHOLD = -3  # glibc's mallopt parameter


def tune_allocator() -> bool:
    """Fix glibc's mmap threshold (MMAP_THRESHOLD_B) for this process; False where not
    glibc."""
    fn = getattr(_libc(), "mallopt", None)
    return bool(fn and fn(_M_MMAP_THRESHOLD, MMAP_THRESHOLD_B))


def trim_heap() -> bool:
    """Give glibc's free pages back to the system (``malloc_trim``; it releases the GIL,
    being a plain ctypes call); False where not glibc or nothing went back."""
    fn = getattr(_libc(), "malloc_trim", None)
    return bool(fn and fn(0))


def host_cpu() -> dict:
    """The machine's CPU time since boot [s], summed over its CPUs (psutil): ``busy_s``,
    ``idle_s`` and ``steal_s``, the time a hypervisor ran other guests while this virtual
    machine had work (every step then takes longer on the wall clock, whatever the code
    does); {} where unreadable. Two readings give a window's shares (:func:`cpu_shares`)."""
    import psutil

    try:
        t = psutil.cpu_times()
    except (psutil.Error, OSError):
        return {}
    steal = float(getattr(t, "steal", 0.0))
    idle = float(t.idle) + float(getattr(t, "iowait", 0.0))
    # guest time is already counted in user time (Linux): left out, not added twice
    busy = sum(float(getattr(t, k, 0.0)) for k in ("user", "nice", "system", "irq", "softirq"))
    return {"cpus": psutil.cpu_count() or 1, "busy_s": busy, "idle_s": idle, "steal_s": steal}


def cpu_shares(before: dict, after: dict) -> dict:
    """Shares of the machine's CPU time between two :func:`host_cpu` readings: ``busy``,
    ``idle`` and ``steal`` (fractions summing to 1); {} without two readings."""
    keys = ("busy_s", "idle_s", "steal_s")
    if not all(k in before and k in after for k in keys):
        return {}
    d = {k[:-2]: after[k] - before[k] for k in keys}
    total = sum(d.values())
    return {k: v / total for k, v in d.items()} if total > 0 else {}


def health_router(ctx, guard_stats: GuardStats, settings: Settings) -> APIRouter:
    router = APIRouter(prefix="/api")

    @router.get("/health", summary="The server process, the live stream and the guards")
    async def get_health() -> dict:
        return {
            "pid": os.getpid(),
            **process_status(),
            "heap": heap_status(),
            "host_cpu": host_cpu(),
            "children": children_status(),
            "python_threads": threading.active_count(),
            "asyncio_tasks": len(asyncio.all_tasks()),
            "viewers": ctx.viewers(),
            "loop": ctx.sessions.scheduler.stats.to_dict(),
            "guards": asdict(guard_stats),
            "limits": {
                "max_body_bytes": settings.max_body_bytes,
                "max_stream_clients": settings.max_stream_clients,
                "max_streams_per_client": settings.max_streams_per_client,
                "send_timeout_s": settings.send_timeout_s,
                "build_per_client": settings.build_per_client,
                "build_max": settings.build_max,
                "loopback_only": settings.loopback_only,
                "rate": ctx.rate_limits.describe(),
            },
        }

    return router


def declared_body_limits(app) -> list[tuple[frozenset, re.Pattern, int]]:
    """(methods, path regex, bytes) of every operation that declares
    ``openapi_extra={"x-max-body-bytes": N}``, read from the app's OpenAPI description (the
    one public view of every route, however routers are nested)."""
    out = []
    for path, operations in app.openapi().get("paths", {}).items():
        for method, op in operations.items():
            if isinstance(op, dict) and "x-max-body-bytes" in op:
                pattern = re.compile("^" + re.sub(r"\\{[^/]+?\\}", "[^/]+", re.escape(path)) + "$")
                out.append((frozenset({method.upper()}), pattern, int(op["x-max-body-bytes"])))
    return out


class TrustedHost(TrustedHostMiddleware):
    """Starlette's TrustedHostMiddleware, its refusal given in the API's error envelope
    (JSON) instead of its plain "Invalid host header"."""

    async def __call__(self, scope, receive, send):
        if scope["type"] not in ("http", "websocket"):
            return await super().__call__(scope, receive, send)
        state = {"refusing": False}

        async def enveloped(message):
            kind = message["type"]
            if kind.endswith("http.response.start") and message.get("status") == 400:
                headers = dict(message.get("headers") or [])
                if headers.get(b"content-type", b"").startswith(b"text/plain"):
                    state["refusing"] = True
                    body = _envelope_bytes(
                        "Host refused: this server listens on loopback only and answers "
                        "requests for 127.0.0.1, [::1] or localhost",
                        "host",
                    )
                    message = {
                        **message,
                        "headers": [
                            (b"content-type", b"application/json"),
                            (b"content-length", str(len(body)).encode()),
                        ],
                    }
                    await send(message)
                    await send({"type": kind.replace(".start", ".body"), "body": body})
                    return
            if state["refusing"] and kind.endswith("http.response.body"):
                return  # the plain text body: replaced above
            await send(message)

        await super().__call__(scope, receive, enveloped)


def install(app, ctx, settings: Settings | None = None) -> GuardStats:
    """Put the guards in front of ``app`` (after its routes are added) and add
    ``/api/health``. Loopback-only Host checking follows the bind address ``ctx.host``."""
    if settings is None:
        settings = Settings(loopback_only=is_loopback_name(ctx.host))
    stats = ctx.guard_stats
    app.include_router(health_router(ctx, stats, settings))
    settings.body_limits = declared_body_limits(app)
    if settings.stream_exempt is None:
        settings.stream_exempt = lambda headers: ctx.is_teacher_token(
            headers.get("x-teacher-token")
        )
    app.add_middleware(Guard, settings=settings, stats=stats)
    if settings.loopback_only:
        app.add_middleware(TrustedHost, allowed_hosts=list(LOOPBACK_HOSTS))
    app.state.guard_stats = stats
    return stats
