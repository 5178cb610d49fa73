"""Shared fixtures of the dashboard tests: a real server on loopback, HTTP helpers and a
real headless Chromium (imported by tests/test_api*.py, test_app*.py, test_browser*.py).

The server is the real thing, ``python -m mpclab.app.server`` (what ``mpclab serve`` runs) in a
subprocess on free ports, shared by the tests of a session. Browser tests need Debian's
Chromium and the playwright package: missing, they skip locally but FAIL when
``MPCLAB_REQUIRE_BROWSER=1`` (CI).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

#: The fixtures, for ``from conftest_app import *`` in the test modules.
__all__ = ["browser", "dashboard", "live_server", "server", "shot_on_failure"]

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


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class LiveServer:
    """A running dashboard server: base URL, HTTP helpers, its log."""

    def __init__(self, port: int, viser_port: int, log_path: Path):
        self.port = port
        self.viser_port = viser_port
        self.base = f"http://127.0.0.1:{port}"
        self.log_path = log_path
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
        return self.log_path.read_text(errors="replace") if self.log_path.exists() else ""


def _start_server(tmp_dir: Path) -> tuple[subprocess.Popen, LiveServer]:
    port, viser_port = free_port(), free_port()
    log_path = tmp_dir / "server.log"
    log = open(log_path, "w")  # closed with the process
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "mpclab.app.server",
            "--host",
            "127.0.0.1",
            "--port",
            str(port),
            "--viser-port",
            str(viser_port),
        ],
        cwd=ROOT,
        stdout=log,
        stderr=subprocess.STDOUT,
        env=env,
    )
    server = LiveServer(port, viser_port, log_path)
    deadline = time.monotonic() + 300  # a fresh cache compiles the controller's C first
    while True:
        if proc.poll() is not None:
            raise RuntimeError(f"server exited ({proc.returncode}):\n{server.log_text()}")
        try:
            if server.get("/api/state").status_code == 200:
                break
        except httpx.HTTPError:
            pass
        if time.monotonic() > deadline:
            proc.kill()
            raise RuntimeError(f"server did not start:\n{server.log_text()}")
        time.sleep(0.25)
    return proc, server


@pytest.fixture(scope="session")
def live_server(tmp_path_factory):
    """The real dashboard server (uvicorn + Viser + the live loop) on loopback."""
    proc, server = _start_server(tmp_path_factory.mktemp("mpclab-server"))
    try:
        yield server
    finally:
        server.client.close()
        proc.terminate()
        try:
            proc.wait(15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)


@pytest.fixture
def server(live_server):
    """The live server, back in the standard scenario before each test."""
    live_server.standard()
    return live_server


def details(response: httpx.Response) -> dict[str, dict]:
    """A 422's detail entries by field name."""
    assert response.status_code == 422, (response.status_code, response.text)
    body = json.loads(response.text)  # strict JSON: a NaN here would raise
    return {d["field"]: d for d in body["detail"]}


def close(a, b, tol: float) -> bool:
    return all(abs(x - y) <= tol for x, y in zip(a, b, strict=True))


def deg(v: float) -> float:
    return math.degrees(v)


# ----------------------------------------------------------------------------- browser
def _browser_missing() -> str | None:
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        return "the playwright package is not installed"
    if not (Path(CHROMIUM).exists() or shutil.which("chromium")):
        return f"Chromium is not installed at {CHROMIUM}"
    return None


@pytest.fixture(scope="module")
def browser():
    """A real headless Chromium (Debian's), software WebGL."""
    missing = _browser_missing()
    if missing:
        if os.environ.get("MPCLAB_REQUIRE_BROWSER") == "1":
            pytest.fail(f"browser tests are required (MPCLAB_REQUIRE_BROWSER=1) but {missing}")
        pytest.skip(missing)
    from playwright.sync_api import sync_playwright

    exe = CHROMIUM if Path(CHROMIUM).exists() else shutil.which("chromium")
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=exe, args=CHROMIUM_ARGS, headless=True)
        try:
            yield b
        finally:
            b.close()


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


@pytest.fixture(scope="module")
def dashboard(browser, live_server):
    """The dashboard page, loaded once per module with the target at the gizmo's home
    (the middle of the 3D view), and its 3D view connected."""
    live_server.standard()
    live_server.post("/api/target", GIZMO_HOME).raise_for_status()
    context = browser.new_context(viewport={"width": 1280, "height": 800}, accept_downloads=True)
    page = context.new_page()
    watch = PageWatch(page)
    page.goto(live_server.base + "/", wait_until="load")
    page.wait_for_function(
        "() => window.__mpclab && window.__mpclab.stateMessages > 0", timeout=60000
    )
    try:
        yield watch
    finally:
        context.close()


@pytest.fixture
def shot_on_failure(request, dashboard):
    """Keep a screenshot of the page in test-output/ when the test fails."""
    failed_before = request.session.testsfailed
    yield dashboard
    if request.session.testsfailed > failed_before:
        dashboard.screenshot(f"failed-{request.node.name}")
