"""Plain helpers of the dashboard tests (the fixtures are in tests/conftest.py): a real
server on loopback with HTTP helpers, the page watcher, the browser's settings, 422 parsing.

The server is the real thing, ``python -m mpclab.app.server`` (what ``mpclab serve`` runs),
started and stopped by :mod:`mpclab.app.launcher`."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import time
from collections.abc import Iterator, Mapping
from pathlib import Path

import httpx
from mpclab.app.launcher import ServerProcess

ROOT = Path(__file__).resolve().parent.parent
OUTPUT = ROOT / "test-output"
CHROMIUM = os.environ.get("MPCLAB_CHROMIUM", "/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
    "--use-gl=angle",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    # offline: no host name resolves (the page and the 3D view are on 127.0.0.1)
    "--host-resolver-rules=MAP * ~NOTFOUND, EXCLUDE 127.0.0.1",
]
#: The pose at the fixed camera's look-at point (app.scene.CAMERA_LOOK_AT): a gizmo here
#: sits in the middle of the 3D view with its x arrow pointing right. m and deg.
GIZMO_HOME = {"x": 0.35, "y": 0.0, "z": 0.35, "roll": 180.0, "pitch": 0.0, "yaw": 0.0}


class LiveServer:
    """A running dashboard server: base URL, ports, HTTP helpers, its log."""

    def __init__(self, process: ServerProcess):
        self.process = process
        self.port = process.port
        self.viser_port = process.viser_port
        self.base = process.base
        self.log_path = process.log_path
        # long: the first use of new horizons or a controller compiles its C function
        self.client = httpx.Client(base_url=self.base, timeout=300.0)

    def get(self, path: str, **kw) -> httpx.Response:
        return self.client.get(path, **kw)

    def post(self, path: str, body=None, raw: str | None = None) -> httpx.Response:
        if raw is not None:
            return self.client.post(path, content=raw, headers={"Content-Type": "application/json"})
        return self.client.post(path, json=body)

    def put(self, path: str, body=None, raw: str | None = None) -> httpx.Response:
        if raw is not None:
            return self.client.put(path, content=raw, headers={"Content-Type": "application/json"})
        return self.client.put(path, json=body)

    def state(self) -> dict:
        r = self.get("/api/state")
        r.raise_for_status()
        return r.json()

    def config(self) -> dict:
        r = self.get("/api/config")
        r.raise_for_status()
        return r.json()

    def wait_for(self, predicate, timeout: float = 10.0, period: float = 0.2):
        """Poll GET /api/state until predicate(state) is truthy; returns the last state."""
        deadline = time.monotonic() + timeout
        state = self.state()
        while not predicate(state):
            if time.monotonic() > deadline:
                return state
            time.sleep(period)
            state = self.state()
        return state

    def standard(self) -> None:
        """Back to the standard scenario (paper defaults, AMPC, dynamic plant), running in
        real time."""
        self.post("/api/preset", {"name": "standard"}).raise_for_status()
        self.post("/api/resume").raise_for_status()
        self.post("/api/speed", {"mode": "realtime"}).raise_for_status()

    def log_text(self) -> str:
        return self.process.log_text()


@contextlib.contextmanager
def running_server(tmp_dir: Path, env: Mapping[str, str] | None = None) -> Iterator[LiveServer]:
    """A real server on free loopback ports (its log in tmp_dir/server.log, ``env`` added to
    its environment), stopped on exit."""
    process = ServerProcess(env=env, log_path=tmp_dir / "server.log", cwd=ROOT).start()
    server = LiveServer(process)
    try:
        yield server
    finally:
        server.client.close()
        process.stop()


def details(response: httpx.Response) -> dict[str, dict]:
    """A 422's detail entries by field name."""
    assert response.status_code == 422, (response.status_code, response.text)
    body = json.loads(response.text)  # strict JSON: a NaN here would raise
    return {d["field"]: d for d in body["detail"]}


def close(a, b, tol: float) -> bool:
    return all(abs(x - y) <= tol for x, y in zip(a, b, strict=True))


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
