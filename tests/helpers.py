"""Plain helpers of the dashboard tests (the fixtures are in tests/conftest.py): a real
server on loopback with HTTP helpers, scoped to one session or on the shared default one,
the page watcher, the browser's settings, 422 parsing.

The server is the real thing, ``python -m mpclab.app.server`` (what ``mpclab serve`` runs),
started and stopped by :mod:`mpclab.app.launcher`; or, for the API's own tests, the same
app and uvicorn settings without the 3D view (``viser=False``: :class:`ApiServerProcess`)."""

from __future__ import annotations

import contextlib
import json
import os
import secrets
import shutil
import socket
import sys
import time
import urllib.error
from collections.abc import Iterator, Mapping
from pathlib import Path

import httpx
from mpclab.app import loadcheck
from mpclab.app.launcher import _OPENER, ServerProcess

ROOT = Path(__file__).resolve().parent.parent
OUTPUT = ROOT / "test-output"
CHROMIUM = os.environ.get("MPCLAB_CHROMIUM", "/usr/bin/chromium")
CHROMIUM_ARGS = [
    *loadcheck.CHROMIUM_ARGS,  # Debian's Chromium, headless, software WebGL
    # offline: no host name resolves (the page and the 3D view are on 127.0.0.1)
    "--host-resolver-rules=MAP * ~NOTFOUND, EXCLUDE 127.0.0.1",
]
#: The pose at the fixed camera's look-at point (app.scene.CAMERA_LOOK_AT): a gizmo here
#: sits in the middle of the 3D view with its x arrow pointing right. m and deg.
GIZMO_HOME = {"x": 0.35, "y": 0.0, "z": 0.35, "roll": 180.0, "pitch": 0.0, "yaw": 0.0}
#: The standard target (core.simulation.STANDARD_TARGET) at the edge: m and deg.
STANDARD_TARGET_DEG = [0.40, 0.20, 0.40, 180.0, 0.0, 150.0]

#: The API-only server: ``mpclab.app.server.serve`` itself (its uvicorn settings, background
#: compiles, prewarmed controllers), with ``create_app(viser_port=None)``: no 3D view.
API_ONLY_SERVER = """
import sys
from mpclab.app import server

create_app = server.create_app
server.create_app = lambda *args, **kw: create_app(*args, **{**kw, "viser_port": None})
raise SystemExit(server.serve(sys.argv[1], int(sys.argv[2]), 0))
"""


class ApiServerProcess(ServerProcess):
    """The server without its 3D view (``create_app(viser_port=None)`` on uvicorn): ready
    once ``/api/health`` answers; ``/api/info`` then says ``viser_port: null``."""

    @property
    def command(self) -> list[str]:
        return [sys.executable, "-c", API_ONLY_SERVER, self.host, str(self.port), *self.args]

    def _answers(self) -> bool:
        try:
            with _OPENER.open(self.base + "/api/health", timeout=5.0) as r:
                return r.status == 200
        except (OSError, urllib.error.URLError):
            return False


def client_from(base: str, address: str | None = None, timeout: float = 300.0) -> httpx.Client:
    """An HTTP client of base; ``address``: the loopback source address to connect from
    (127.0.0.2, ...), a client of its own for the server's per-address limits."""
    transport = httpx.HTTPTransport(local_address=address) if address else None
    return httpx.Client(base_url=base, timeout=timeout, transport=transport, trust_env=False)


def _body(body, raw: str | None, kw: dict) -> dict:
    """httpx keywords of a JSON body, or of raw JSON text (sent as is: NaN, garbage)."""
    if raw is not None:
        headers = {"Content-Type": "application/json", **kw.pop("headers", {})}
        return {"content": raw, "headers": headers, **kw}
    return {"json": body, **kw}


class Scope:
    """The per-session routes of one session (``/api/sessions/KEY``) or of the shared
    default session (``/api``): the same helpers either way."""

    def __init__(
        self,
        server: LiveServer,
        prefix: str,
        info: dict | None = None,
        http: httpx.Client | None = None,
    ):
        self.server = server
        self.prefix = prefix
        self.info = info or {}
        self.http = http or server.client

    def via(self, http: httpx.Client) -> Scope:
        """The same routes through another client (another source address)."""
        return Scope(self.server, self.prefix, self.info, http)

    def __repr__(self) -> str:
        return f"Scope({self.prefix})"

    @property
    def scoped(self) -> bool:
        return self.prefix != "/api"

    @property
    def id(self) -> str | None:
        return self.info.get("id")

    @property
    def follow_token(self) -> str | None:
        return self.info.get("follow_token")

    def url(self, path: str) -> str:
        return self.prefix + path

    def ws_url(self, path: str = "/stream", **params) -> str:
        query = "&".join(f"{k}={v}" for k, v in params.items())
        base = self.server.base.replace("http://", "ws://", 1)
        return base + self.url(path) + (f"?{query}" if query else "")

    def request(self, method: str, path: str, **kw) -> httpx.Response:
        return self.http.request(method, self.url(path), **kw)

    def get(self, path: str, **kw) -> httpx.Response:
        return self.request("GET", path, **kw)

    def post(self, path: str, body=None, raw: str | None = None, **kw) -> httpx.Response:
        return self.request("POST", path, **_body(body, raw, kw))

    def put(self, path: str, body=None, raw: str | None = None, **kw) -> httpx.Response:
        return self.request("PUT", path, **_body(body, raw, kw))

    def state(self) -> dict:
        r = self.get("/state")
        assert r.status_code == 200, (self.prefix, r.status_code, r.text)
        return r.json()

    def config(self) -> dict:
        r = self.get("/config")
        assert r.status_code == 200, (self.prefix, r.status_code, r.text)
        return r.json()

    def wait_for(self, predicate, timeout: float = 10.0, period: float = 0.2) -> dict:
        """Poll the state until predicate(state) is truthy; returns the last state."""
        deadline = time.monotonic() + timeout
        state = self.state()
        while not predicate(state):
            if time.monotonic() > deadline:
                return state
            time.sleep(period)
            state = self.state()
        return state

    def standard(self) -> None:
        """Back to the standard scenario (paper defaults, this session's controller, or AMPC
        when it races, on the dynamic plant), running in real time."""
        if self.state()["mode"] == "race":
            self.post("/mode", {"mode": "ampc"}).raise_for_status()
        self.post("/preset", {"name": "standard"}).raise_for_status()  # default horizons
        self.post("/controller", {"name": "ampc"}).raise_for_status()
        self.post("/resume").raise_for_status()
        self.post("/speed", {"mode": "realtime"}).raise_for_status()

    def follower(self) -> Scope:
        """The same session through its follow token (read-only)."""
        assert self.follow_token, self
        return Scope(self.server, f"/api/sessions/{self.follow_token}", {"role": "follower"})

    def close(self) -> None:
        if self.scoped and self.id:
            self.server.client.delete(f"/api/sessions/{self.id}")


class LiveServer:
    """A running dashboard server: base URL, ports, HTTP helpers, its log, the teacher's
    token. Its own helpers (``state()``, ``config()``, ...) act on the shared default session
    (the unscoped routes), as scripts do; :meth:`new_session` gives a session of its own."""

    def __init__(self, process: ServerProcess, teacher_token: str):
        self.process = process
        self.port = process.port
        self.viser_port = process.viser_port if not isinstance(process, ApiServerProcess) else None
        self.base = process.base
        self.log_path = process.log_path
        self.teacher_token = teacher_token
        # long: the first use of new horizons or a controller compiles its C function
        self.client = client_from(self.base)
        self.shared = Scope(self, "/api")

    @property
    def teacher(self) -> dict:
        """Headers that carry the teacher's token."""
        return {"X-Teacher-Token": self.teacher_token}

    def get(self, path: str, **kw) -> httpx.Response:
        return self.client.get(path, **kw)

    def post(self, path: str, body=None, raw: str | None = None, **kw) -> httpx.Response:
        return self.client.post(path, **_body(body, raw, kw))

    def put(self, path: str, body=None, raw: str | None = None, **kw) -> httpx.Response:
        return self.client.put(path, **_body(body, raw, kw))

    def new_session(self, teacher: bool = True, **body) -> Scope:
        """A session of its own (POST /api/sessions). ``teacher``: with the teacher's token,
        exempt from the per-client seat cap and the rate limit (fixtures make many)."""
        r = self.client.post("/api/sessions", json=body, headers=self.teacher if teacher else {})
        assert r.status_code == 201, (r.status_code, r.text)
        info = r.json()
        return Scope(self, f"/api/sessions/{info['id']}", info)

    def state(self) -> dict:
        return self.shared.state()

    def config(self) -> dict:
        return self.shared.config()

    def wait_for(self, predicate, timeout: float = 10.0, period: float = 0.2) -> dict:
        return self.shared.wait_for(predicate, timeout, period)

    def standard(self) -> None:
        self.shared.standard()

    def log_text(self) -> str:
        return self.process.log_text()


@contextlib.contextmanager
def screenshot_on_failure(request, shoot) -> Iterator[None]:
    """Around a test: ``shoot("failed-<test name>")`` when the test failed (the browser
    tests' pictures of what went wrong, in test-output/)."""
    failed = request.session.testsfailed
    yield
    if request.session.testsfailed > failed:
        shoot(f"failed-{request.node.name}")


@contextlib.contextmanager
def running_server(
    tmp_dir: Path, env: Mapping[str, str] | None = None, *, viser: bool = True
) -> Iterator[LiveServer]:
    """A real server on free loopback ports (its log in tmp_dir/server.log, ``env`` added to
    its environment; the teacher's token MPCLAB_TEACHER_TOKEN a known one unless ``env``
    sets it), stopped on exit. ``viser=False``: without the 3D view."""
    env = dict(env or {})
    env.setdefault("MPCLAB_TEACHER_TOKEN", secrets.token_urlsafe(16))
    # a whole test run shares these servers: more seats than the machine's class default,
    # and no loop budget (a busy test machine measures every step cost high); the budget's
    # own tests set MPCLAB_LOOP_BUDGET
    env.setdefault("MPCLAB_MAX_SESSIONS", "40")
    env.setdefault("MPCLAB_LOOP_BUDGET", "0")
    kind = ServerProcess if viser else ApiServerProcess
    process = kind(env=env, log_path=tmp_dir / "server.log", cwd=ROOT).start()
    server = LiveServer(process, env["MPCLAB_TEACHER_TOKEN"])
    try:
        yield server
    finally:
        server.client.close()
        process.stop()


# ----------------------------------------------------------------------------- answers
def strict_json(text: str):
    """Parse as strict JSON: a bare NaN or Infinity raises."""

    def bad(name):
        raise AssertionError(f"bare {name} in a JSON answer")

    return json.loads(text, parse_constant=bad)


def envelope(
    response: httpx.Response, status: int | None = None, *, allowed_key: bool = False
) -> list[dict]:
    """The one error envelope's entries, checked: strict JSON ``{"detail": [{"field",
    "msg", "allowed", ...}]}`` with a text field and message; ``allowed`` text or null, and
    with ``allowed_key`` always present (tests/test_security.py checks that everywhere)."""
    if status is not None:
        assert response.status_code == status, (response.status_code, status, response.text)
    assert response.headers.get("content-type", "").startswith("application/json"), (
        response.status_code,
        response.headers.get("content-type"),
        response.text[:200],
    )
    body = strict_json(response.text)
    assert isinstance(body, dict) and isinstance(body.get("detail"), list), body
    assert body["detail"], body
    for item in body["detail"]:
        keys = {"field", "msg", "allowed"} if allowed_key else {"field", "msg"}
        assert keys <= set(item), (response.status_code, item)
        assert isinstance(item["field"], str) and item["field"], item
        assert isinstance(item["msg"], str) and item["msg"], item
        assert item.get("allowed") is None or isinstance(item["allowed"], str), item
    return body["detail"]


def details(response: httpx.Response) -> dict[str, dict]:
    """A 422's detail entries by field name (the envelope checked)."""
    return {d["field"]: d for d in envelope(response, 422, allowed_key=True)}


#: What the server's log says when a request or a thread of the app failed: uvicorn's
#: "Exception in ASGI application", the app's own loggers (the scheduler, the metrics...).
#: (Not the handshake errors of the websockets library: the launcher's readiness probe
#: connects to the Viser port and closes.)
SERVER_ERROR_MARKERS = ("Exception in ASGI application", "ERROR mpclab", "ERROR:    Exception")


def server_errors(log: str) -> list[str]:
    """The failures in a server's log (with the lines after each), [] when none."""
    lines = log.splitlines()
    return [
        "\n".join(lines[i : i + 40])
        for i, line in enumerate(lines)
        if any(marker in line for marker in SERVER_ERROR_MARKERS)
    ]


def close(a, b, tol: float) -> bool:
    return all(abs(x - y) <= tol for x, y in zip(a, b, strict=True))


def port_accepts(host: str, port: int) -> bool:
    with contextlib.suppress(OSError), socket.create_connection((host, port), timeout=2.0):
        return True
    return False


# ----------------------------------------------------------------------------- browser
def browser_missing() -> str | None:
    """Why the browser tests cannot run here (None: they can)."""
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        return "the playwright package is not installed"
    if not (Path(CHROMIUM).exists() or shutil.which("chromium")):
        return f"Chromium is not installed at {CHROMIUM}"
    return None


def chromium_executable() -> str | None:
    return CHROMIUM if Path(CHROMIUM).exists() else shutil.which("chromium")


class PageWatch:
    """A page and everything it logged: console errors, page errors, iframe messages."""

    def __init__(self, page):
        self.page = page
        self.console: list[tuple[str, str]] = []
        self.errors: list[str] = []
        self.external: list[str] = []  # requests to other hosts (none resolve: offline)
        page.on("console", self._console)
        page.on("request", self._request)
        page.on("pageerror", lambda exc: self.errors.append(f"pageerror: {exc}"))

    def _console(self, msg) -> None:
        self.console.append((msg.type, msg.text))
        if msg.type == "error":
            self.errors.append(f"console.error: {msg.text}")

    def _request(self, request) -> None:
        # (observed, not intercepted: a routed request waits for the test thread)
        if not request.url.startswith(("http://127.0.0.1:", "ws://127.0.0.1:", "data:", "blob:")):
            self.external.append(request.url)

    def stats(self) -> dict:
        return self.page.evaluate("() => JSON.parse(JSON.stringify(window.__mpclab))")

    def screenshot(self, name: str, **kw) -> Path:
        OUTPUT.mkdir(exist_ok=True)
        path = OUTPUT / f"{name}.png"
        with contextlib.suppress(Exception):
            self.page.screenshot(path=str(path), timeout=60000, **kw)
        return path


# ----------------------------------------------------------------------------- streams
def read_stream(url: str, seconds: float, until=None) -> list[dict]:
    """The messages of a WebSocket stream for ``seconds`` (or until ``until(messages)``)."""
    import asyncio

    from websockets.asyncio.client import connect

    async def read() -> list[dict]:
        out: list[dict] = []
        loop = asyncio.get_running_loop()
        async with connect(url, proxy=None, open_timeout=20, max_size=2**24) as ws:
            end = loop.time() + seconds
            while loop.time() < end and not (until and until(out)):
                out.append(json.loads(await asyncio.wait_for(ws.recv(), 10)))
        return out

    return asyncio.run(read())


def ws_handshake_status(url: str, origin: str | None = None, headers=None) -> int:
    """The HTTP status of a WebSocket handshake (101 when it was accepted and a first
    message came)."""
    import asyncio

    from websockets.asyncio.client import connect
    from websockets.exceptions import InvalidStatus

    async def go() -> int:
        try:
            async with connect(
                url, origin=origin, additional_headers=headers, proxy=None, open_timeout=20
            ) as ws:
                await asyncio.wait_for(ws.recv(), 10)
                return 101
        except InvalidStatus as exc:
            return exc.response.status_code

    return asyncio.run(go())
