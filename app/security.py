"""The web server's guards: one ASGI middleware in front of every route, and ``/api/health``.

What it enforces (each answer is JSON ``{"detail": "..."}`` saying what and why):

* **Host** (DNS rebinding): when the server is bound to loopback, a request whose ``Host``
  header names anything but a loopback address or ``localhost`` is refused (400). A wider
  bind (``--host 0.0.0.0``, asked for explicitly and warned about) accepts any Host.
* **Origin**: a WebSocket handshake whose ``Origin`` is not the page's own origin (the
  scheme://host:port the client used, i.e. its ``Host`` header) is refused (403). So is a
  state-changing request (POST, PUT, PATCH, DELETE) from a foreign origin (a cross-site form
  or fetch). A handshake or request *without* ``Origin`` is accepted: browsers always send
  ``Origin`` on WebSocket handshakes and on cross-origin POSTs, so refusing a foreign one is
  the protection, and tools (tests, curl, the soak script) send none. ``Origin: null``
  (sandboxed frames, file:// pages) counts as foreign.
* **Body size**: every request body is capped at :data:`MAX_BODY_BYTES` (413), chunked
  bodies without ``Content-Length`` included: the body is read (up to the cap) before the
  route sees it. Replay uploads of run records (:data:`BODY_LIMITS`) may be larger.
* **Expensive calls** (:data:`RATE_RULES`: ``POST /api/compare``, ``GET /api/report``, the
  classroom's lesson variants and replay uploads) are rate limited per client address by a
  token bucket (429 with ``Retry-After``); only a call that succeeds pays its token, so a
  422 or a 409 costs nothing. At most one comparison runs server-wide (the route answers
  409 for a second one).
* **Controller builds**: a configuration change may compile a new controller (minutes the
  first time for new horizons) and waits for the one before it; at most
  :data:`BUILD_PER_CLIENT` such changes per client and :data:`BUILD_MAX` server-wide are in
  flight (429 with ``Retry-After`` beyond), so one tab cannot tie up the server's worker
  threads.
* **Live stream** (every WebSocket route; ``/api/stream`` is the one): at most
  :data:`MAX_STREAM_CLIENTS` clients (503 beyond). Nothing queues for a slow client without
  bound: the OS socket buffer takes what it can (at most ``net.ipv4.tcp_wmem``'s max),
  then a send waits while uvicorn's write buffer is full (its flow control), and the route
  coalesces what accumulated meanwhile into its next message (at most 1000 samples). A
  client that takes no data for :data:`SEND_TIMEOUT_S` is dropped (the page reconnects
  and catches up).

``GET /api/health`` reports the process (pid, RSS, threads, asyncio tasks, open files), the
stream (clients, peak, total, dropped) and what was refused; ``scripts/soak.py`` reads it.
"""

from __future__ import annotations

import asyncio
import contextlib
import ipaddress
import json
import math
import os
import re
import threading
import time
from dataclasses import asdict, dataclass
from urllib.parse import urlsplit

from fastapi import APIRouter

MAX_BODY_BYTES = 64 * 1024  # B: the largest request body (a full ConfigIn is ~2 KB)
MAX_WS_MESSAGE_BYTES = 64 * 1024  # B: the largest WebSocket message a client may send
MAX_CONNECTIONS = 256  # uvicorn's limit_concurrency: connections + tasks (503 beyond)
MAX_STREAM_CLIENTS = 64  # live stream WebSocket clients at once (503 beyond)
SEND_TIMEOUT_S = 5.0  # s a stream client may take no data before it is dropped
DISCONNECT_GRACE_S = 0.05  # s a WebSocket route has to end by itself once its client left
BUILD_PER_CLIENT = 2  # configuration changes in flight per client address
BUILD_MAX = 8  # and server-wide (uvicorn's worker threads: 40)
BUILD_ROUTES = frozenset(
    {
        ("PUT", "/api/config"),
        ("POST", "/api/controller"),
        ("POST", "/api/preset"),
        ("POST", "/api/reset"),
    }
)
UNSAFE_METHODS = frozenset({"POST", "PUT", "PATCH", "DELETE"})
MAX_BUCKETS = 4096  # client addresses remembered by the rate limiter


@dataclass(frozen=True)
class RateRule:
    """A token bucket per client address for the requests of ``method`` whose path matches
    ``path`` (a regular expression, whole path): ``burst`` calls at once, then one every
    ``1 / per_s`` s."""

    method: str
    path: str
    burst: int
    per_s: float

    def matches(self, method: str, path: str) -> bool:
        return method == self.method and re.fullmatch(self.path, path) is not None


_KEY = r"[^/]+"
#: The expensive calls: each runs simulations or builds a large document.
RATE_RULES: tuple[RateRule, ...] = (
    RateRule("POST", "/api/compare", burst=4, per_s=1 / 15),  # 4 at once, then 1 / 15 s
    RateRule("GET", "/api/report", burst=10, per_s=0.5),  # 10 at once, then 1 / 2 s
    RateRule("POST", f"/api/classroom/sessions/{_KEY}/lessons/{_KEY}/variants", burst=4, per_s=0.1),
    RateRule("POST", f"/api/classroom/sessions/{_KEY}/replay", burst=4, per_s=0.1),
)
#: Routes that take a bigger body than MAX_BODY_BYTES: (method, path regex, bytes).
BODY_LIMITS: tuple[tuple[str, str, int], ...] = (
    # a run record for replay: ~0.8 kB per sample, the recorder keeps at most 300 s (30000)
    ("POST", f"/api/classroom/sessions/{_KEY}/replay", 32 * 1024 * 1024),
)


@dataclass
class GuardStats:
    """What the guards saw since the server started."""

    stream_clients: int = 0  # live stream clients now
    stream_peak: int = 0
    stream_total: int = 0  # handshakes accepted
    stream_dropped: int = 0  # clients dropped for taking no data for SEND_TIMEOUT_S
    refused_host: int = 0
    refused_origin: int = 0
    refused_full: int = 0  # stream handshakes refused at MAX_STREAM_CLIENTS
    too_large: int = 0  # 413
    rate_limited: int = 0  # 429 by a token bucket
    busy: int = 0  # 429: too many configuration changes in flight


@dataclass
class Settings:
    """The guards' limits (defaults above); ``allowed_host`` None accepts any Host."""

    loopback_only: bool = True
    max_body_bytes: int = MAX_BODY_BYTES
    max_stream_clients: int = MAX_STREAM_CLIENTS
    send_timeout_s: float = SEND_TIMEOUT_S
    build_per_client: int = BUILD_PER_CLIENT
    build_max: int = BUILD_MAX
    rate_rules: tuple[RateRule, ...] = RATE_RULES
    body_limits: tuple[tuple[str, str, int], ...] = BODY_LIMITS

    def body_limit(self, method: str, path: str) -> int:
        for m, pattern, limit in self.body_limits:
            if m == method and re.fullmatch(pattern, path):
                return limit
        return self.max_body_bytes

    def rate_rule(self, method: str, path: str) -> RateRule | None:
        return next((r for r in self.rate_rules if r.matches(method, path)), None)


# --------------------------------------------------------------------------- pieces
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


class TokenBuckets:
    """Token buckets per key, thread safe, with a bounded number of keys. A call is let
    through while its bucket holds a token (:meth:`wait` is 0) and pays for it with
    :meth:`charge` once it succeeded, so rejected calls (422, 409) cost nothing."""

    def __init__(self, max_keys: int = MAX_BUCKETS):
        self.max_keys = max_keys
        self._lock = threading.Lock()
        self._buckets: dict[tuple, tuple[float, float]] = {}  # key -> (tokens, at)

    def _refill(self, key: tuple, rule: RateRule, now: float) -> float:
        tokens, at = self._buckets.get(key, (float(rule.burst), now))
        tokens = min(float(rule.burst), tokens + (now - at) * rule.per_s)
        self._buckets[key] = (tokens, now)
        if len(self._buckets) > self.max_keys:
            self._prune(now, rule)
        return tokens

    def wait(self, key: tuple, rule: RateRule, now: float | None = None) -> float:
        """0.0 when a token is there, else the seconds until one is."""
        now = time.monotonic() if now is None else now
        with self._lock:
            tokens = self._refill(key, rule, now)
            return 0.0 if tokens >= 1.0 else (1.0 - tokens) / rule.per_s

    def charge(self, key: tuple, rule: RateRule, now: float | None = None) -> None:
        """Pay a token (concurrent calls may take the bucket below zero: a longer wait)."""
        now = time.monotonic() if now is None else now
        with self._lock:
            tokens = self._refill(key, rule, now)
            self._buckets[key] = (tokens - 1.0, now)

    def take(self, key: tuple, rule: RateRule, now: float | None = None) -> float:
        """wait() and, when 0, charge() at once."""
        wait = self.wait(key, rule, now)
        if wait == 0.0:
            self.charge(key, rule, now)
        return wait

    def _prune(self, now: float, rule: RateRule) -> None:
        # Full buckets carry no information: forget them; then the oldest, if still too many.
        full_after = rule.burst / rule.per_s
        for key in [k for k, (_, at) in self._buckets.items() if now - at > full_after]:
            del self._buckets[key]
        while len(self._buckets) > self.max_keys:
            del self._buckets[next(iter(self._buckets))]


class SlowClient(OSError):
    """Raised into a WebSocket route when its client took no data for SEND_TIMEOUT_S
    (Starlette turns an OSError from send into WebSocketDisconnect)."""


def _headers(scope) -> dict[str, str]:
    out: dict[str, str] = {}
    for k, v in scope.get("headers", ()):
        out.setdefault(k.decode("latin-1").lower(), v.decode("latin-1"))
    return out


async def _respond(send, status: int, detail: str, headers: dict | None = None) -> None:
    body = json.dumps({"detail": detail}).encode()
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
        body = json.dumps({"detail": detail}).encode()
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
    """The ASGI middleware: Host, Origin, body size, rate and build limits, the stream's
    client cap and send timeout."""

    def __init__(self, app, settings: Settings | None = None, stats: GuardStats | None = None):
        self.app = app
        self.settings = settings or Settings()
        self.stats = stats or GuardStats()
        self.buckets = TokenBuckets()
        self._builds: dict[str, int] = {}
        self._builds_total = 0
        self._lock = threading.Lock()

    async def __call__(self, scope, receive, send):
        kind = scope["type"]
        if kind == "http":
            await self._http(scope, receive, send)
        elif kind == "websocket":
            await self._websocket(scope, receive, send)
        else:
            await self.app(scope, receive, send)

    # ------------------------------------------------------------------ checks
    def _host_refused(self, headers: dict) -> str | None:
        host = headers.get("host")
        if not self.settings.loopback_only or host is None:
            return None
        name, _ = split_host(host)
        if is_loopback_name(name):
            return None
        self.stats.refused_host += 1
        return (
            f"Host {host!r} refused: this server listens on loopback only and answers "
            "requests for 127.0.0.1, [::1] or localhost"
        )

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
        refused = self._host_refused(headers)
        if refused:
            return await _respond(send, 400, refused)
        if method in UNSAFE_METHODS:
            refused = self._origin_refused(headers, scope.get("scheme", "http"))
            if refused:
                return await _respond(send, 403, refused)
        limit = self.settings.body_limit(method, path)
        length = headers.get("content-length")
        if length is not None:
            try:
                too_large = int(length) > limit
            except ValueError:
                return await _respond(send, 400, "Content-Length is not a number")
            if too_large:
                return await self._too_large(send, limit)
        client = (scope.get("client") or ("?", 0))[0]
        rule = self.settings.rate_rule(method, path)
        if rule is not None:
            bucket = (rule.method, rule.path, client)
            wait = self.buckets.wait(bucket, rule)
            if wait > 0:
                self.stats.rate_limited += 1
                retry = max(1, math.ceil(wait))
                every = 1 / rule.per_s
                return await _respond(
                    send,
                    429,
                    (
                        f"too many {method} {path} from this client: at most {rule.burst} at once, "
                        f"then one every {every:g} s; retry in {retry} s"
                    ),
                    {"Retry-After": retry},
                )
        body = await self._read_body(receive, limit)
        if body is None:
            return await self._too_large(send, limit)
        replay = _Replay(body, receive)
        build = (method, path) in BUILD_ROUTES
        if build and not self._enter_build(client):
            self.stats.busy += 1
            return await _respond(
                send,
                429,
                (
                    "a configuration change is still being applied (building a controller for new "
                    "horizons can take minutes the first time); retry when it is done"
                ),
                {"Retry-After": 2},
            )
        if rule is not None:
            send = self._charging(send, bucket, rule)
        try:
            await self.app(scope, replay, send)
        finally:
            if build:
                self._leave_build(client)

    def _charging(self, send, bucket: tuple, rule: RateRule):
        """send, paying the client's token when the response is a success (< 400)."""

        async def charging_send(message):
            if message["type"] == "http.response.start" and message["status"] < 400:
                self.buckets.charge(bucket, rule)
            await send(message)

        return charging_send

    async def _too_large(self, send, limit: int):
        self.stats.too_large += 1
        await _respond(
            send, 413, f"request body too large: at most {limit} bytes", {"Connection": "close"}
        )

    @staticmethod
    async def _read_body(receive, limit: int) -> bytes | None:
        """The whole body (None when over the limit); a disconnect ends it early."""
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
            if not message.get("more_body", False):
                break
        return b"".join(chunks)

    def _enter_build(self, client: str) -> bool:
        s = self.settings
        with self._lock:
            mine = self._builds.get(client, 0)
            if mine >= s.build_per_client or self._builds_total >= s.build_max:
                return False
            self._builds[client] = mine + 1
            self._builds_total += 1
            return True

    def _leave_build(self, client: str) -> None:
        with self._lock:
            n = self._builds.get(client, 1) - 1
            if n > 0:
                self._builds[client] = n
            else:
                self._builds.pop(client, None)
            self._builds_total -= 1

    # ------------------------------------------------------------------ websocket
    async def _websocket(self, scope, receive, send):
        headers = _headers(scope)
        refused = self._host_refused(headers)
        if refused:
            return await _refuse_handshake(scope, send, 400, refused)
        refused = self._origin_refused(headers, scope.get("scheme", "ws"))
        if refused:
            return await _refuse_handshake(scope, send, 403, refused)
        stats = self.stats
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
        timeout = self.settings.send_timeout_s
        accepted = False

        async def guarded_send(message):
            nonlocal accepted
            if message["type"] == "websocket.send":
                try:
                    async with asyncio.timeout(timeout):
                        await send(message)
                except TimeoutError:
                    stats.stream_dropped += 1
                    raise SlowClient(f"client took no data for {timeout:g} s") from None
                return
            if message["type"] == "websocket.accept" and not accepted:
                accepted = True
                stats.stream_clients += 1
                stats.stream_total += 1
                stats.stream_peak = max(stats.stream_peak, stats.stream_clients)
            await send(message)

        try:
            await self._run_until_gone(scope, receive, guarded_send)
        finally:
            if accepted:
                stats.stream_clients -= 1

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

    out: dict[str, int] = {}
    try:
        proc = psutil.Process(None if pid == "self" else int(pid))
        out["rss_kb"] = proc.memory_info().rss // 1024
        out["threads"] = proc.num_threads()
        out["open_fds"] = proc.num_fds()  # POSIX only
    except (psutil.Error, ValueError, AttributeError):
        pass
    return out


def health_router(ctx, guard_stats: GuardStats, settings: Settings) -> APIRouter:
    router = APIRouter(prefix="/api")

    @router.get("/health", summary="The server process, the live stream and the guards")
    async def get_health() -> dict:
        return {
            "pid": os.getpid(),
            **process_status(),
            "python_threads": threading.active_count(),
            "asyncio_tasks": len(asyncio.all_tasks()),
            "viewers": ctx.viewers(),
            "loop": ctx.session.loop.to_dict(),
            "guards": asdict(guard_stats),
            "limits": {
                "max_body_bytes": settings.max_body_bytes,
                "max_stream_clients": settings.max_stream_clients,
                "send_timeout_s": settings.send_timeout_s,
                "build_per_client": settings.build_per_client,
                "build_max": settings.build_max,
                "loopback_only": settings.loopback_only,
                "rate": {
                    f"{r.method} {r.path}": {"burst": r.burst, "every_s": 1 / r.per_s}
                    for r in settings.rate_rules
                },
            },
        }

    return router


def install(app, ctx, settings: Settings | None = None) -> GuardStats:
    """Put the guards in front of ``app`` and add ``/api/health``. Loopback-only Host
    checking follows the bind address ``ctx.host``."""
    if settings is None:
        settings = Settings(loopback_only=is_loopback_name(ctx.host))
    stats = GuardStats()
    app.include_router(health_router(ctx, stats, settings))
    app.add_middleware(Guard, settings=settings, stats=stats)
    app.state.guard_stats = stats
    return stats
