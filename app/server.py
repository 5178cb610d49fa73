"""The dashboard server: FastAPI (page + API) on uvicorn, a Viser server for the 3D scene,
and the live simulation loop in its own thread.

``mpclab serve`` calls :func:`serve`. Everything is served locally (Plotly.js from the
installed plotly package, Swagger UI 5 and ReDoc vendored in static/vendor, Viser's client
from the viser package): no CDN, works offline.
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import logging
import os
import secrets
import socket
import sys
import threading
from pathlib import Path

from fastapi import FastAPI
from fastapi.responses import FileResponse, RedirectResponse
from fastapi.staticfiles import StaticFiles
from mpclab.core.errors import ConfigError

from . import static_dir
from .api import core_error, make_router
from .compare import Comparison
from .errors import ApiError, api_error_handler, install_handlers
from .http_guard import GuardedH11Protocol
from .security import (
    HEAP_TRIM_EVERY_S,
    MAX_WS_MESSAGE_BYTES,
    Builds,
    GuardStats,
    RateLimits,
    Settings,
    is_loopback_name,
    trim_heap,
    tune_allocator,
)
from .security import install as install_guards
from .sessions import SessionManager
from .tuning import make_router as make_tuning_router
from .workers import BuildCancelled, BuildFailed, Workers

log = logging.getLogger("mpclab.server")


def plotly_js_path() -> Path:
    """plotly.min.js as shipped inside the installed plotly package."""
    import plotly

    return Path(plotly.__file__).resolve().parent / "package_data" / "plotly.min.js"


GRACEFUL_SHUTDOWN_S = 2.0  # s open connections get on SIGTERM before they are closed
#: The GIL's switch interval: Python's default 5 ms. Shorter (0.5 ms measured) made a class
#: of sessions later, not sooner: the loop thread then gave the GIL up within every tick.
SWITCH_INTERVAL_S = 0.005
MAX_COMPARISONS = 2  # comparisons running at once, server-wide (each in its own process)


class ServerContext:
    """What the routes reach: the sessions, the 3D scene server, the comparisons, the guards
    and the teacher's token."""

    def __init__(
        self,
        host: str,
        viser_port: int | None,
        sessions: SessionManager | None = None,
        teacher_token: str | None = None,
        api_port: int | None = None,
    ):
        self.host = host
        self.api_port = api_port  # the page's port: its origins may embed the 3D view
        self.requested_viser_port = viser_port
        self.sessions = sessions if sessions is not None else SessionManager()
        self.teacher_token = (
            teacher_token or os.environ.get("MPCLAB_TEACHER_TOKEN") or secrets.token_urlsafe(16)
        )
        self.scene = None
        self.guard_stats = GuardStats()
        self.rate_limits = RateLimits(self.guard_stats)
        self.builds = Builds(Settings(), self.guard_stats)
        self.workers = Workers()  # uploads parsed in a worker process
        # reports made in one of their own: a job past its deadline ends its pool, and must
        # not end an upload's (measured in the class soak: a zip's timeout gave an upload 500)
        self.report_workers = Workers()
        self._comparisons: dict[str, Comparison] = {}
        self._comparisons_lock = threading.Lock()
        #: one lesson's variants run at a time, server-wide (they run in this process)
        self.variants_lock = asyncio.Lock()

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        self.sessions.default_session()
        self.sessions.start()
        if self.requested_viser_port is not None:
            from .scene import SceneServer
            from .viser_guard import ViserGuardSettings

            self.scene = SceneServer(
                self.sessions,
                self.host,
                self.requested_viser_port,
                allowed_page_origins=self._page_origins,
                settings=ViserGuardSettings(loopback_only=is_loopback_name(self.host)),
            )
        log.info("MPC Lab: scheduler running, 3D view on port %s", self.viser_port())

    def stop(self) -> None:
        self.sessions.stop()
        self.workers.stop()
        self.report_workers.stop()
        with self._comparisons_lock:
            comparisons = list(self._comparisons.values())
        for c in comparisons:
            c.stop()
        if self.scene is not None:
            self.scene.stop()

    def _page_origins(self) -> frozenset[str]:
        """The origins of the page that embeds the 3D view (the API port's)."""
        from .viser_guard import loopback_page_origins

        if self.api_port is None:
            return frozenset()
        if is_loopback_name(self.host):
            return loopback_page_origins(self.api_port)
        return frozenset({f"http://{self.host}:{self.api_port}", f"http://*:{self.api_port}"})

    # ------------------------------------------------------------------ reading
    def viser_port(self) -> int | None:
        return self.scene.port if self.scene is not None else None

    def viewers(self) -> int:
        """Browsers connected: 3D views and live streams."""
        scene = self.scene.clients() if self.scene is not None else 0
        return scene + self.guard_stats.stream_clients

    def is_teacher_token(self, token: str | None) -> bool:
        return bool(token) and secrets.compare_digest(
            str(token).encode("utf-8", "surrogatepass"), self.teacher_token.encode()
        )

    def scene_visibility(self, session) -> dict:
        return self.scene.visibility(session.id) if self.scene is not None else {}

    def set_scene_visibility(self, session, **kwargs) -> dict:
        if self.scene is None:
            return {}
        self.scene.set_visibility(session.id, **kwargs)
        return self.scene.visibility(session.id)

    # ------------------------------------------------------------------ comparisons
    def comparison_of(self, session) -> Comparison:
        with self._comparisons_lock:
            live = {s.id for s in self.sessions.sessions()}
            for sid in [k for k in self._comparisons if k not in live]:
                self._comparisons.pop(sid).stop()
            if session.id not in self._comparisons:
                self._comparisons[session.id] = Comparison()
            return self._comparisons[session.id]

    def start_comparison(self, comparison: Comparison, *args) -> None:
        """Start a comparison unless MAX_COMPARISONS already run (RuntimeError)."""
        with self._comparisons_lock:
            running = sum(c.status == "running" for c in self._comparisons.values())
            if running >= MAX_COMPARISONS and comparison.status != "running":
                raise RuntimeError(
                    f"{running} comparisons are running on this server (at most "
                    f"{MAX_COMPARISONS}): try again in a few seconds"
                )
            comparison.start(*args)


def create_app(
    host: str = "127.0.0.1",
    viser_port: int | None = 8081,
    sessions: SessionManager | None = None,
    teacher_token: str | None = None,
    api_port: int | None = None,
    own_process: bool = False,
) -> FastAPI:
    """The FastAPI app. ``viser_port=None``: no 3D view (API-only tests); 0: any free port.
    ``api_port``: the port the page is served on (the origins allowed to embed the 3D
    view). The scheduler, the Viser server and the threads start with the app's lifespan.
    ``own_process`` (the server process, not tests): once started, the objects already
    made are moved out of the cyclic collector's reach (``gc.freeze``), glibc's allocator
    gives large blocks back when they are freed, and its free pages are handed back every
    HEAP_TRIM_EVERY_S (``app.security.tune_allocator``, ``trim_heap``)."""
    ctx = ServerContext(host, viser_port, sessions, teacher_token, api_port)

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI):
        ctx.start()
        trimmer = None
        if own_process:
            # the ~10^5 objects of the imported libraries live as long as the process; left
            # in the oldest generation, every full collection walked them holding the GIL
            # (11 ms for 59k objects, measured), and every session stepped late behind it
            gc.collect()
            gc.freeze()
            tune_allocator()

            async def trim_every() -> None:
                while True:
                    await asyncio.sleep(HEAP_TRIM_EVERY_S)
                    await asyncio.to_thread(trim_heap)

            trimmer = asyncio.create_task(trim_every())
        try:
            yield
        finally:
            if trimmer is not None:
                trimmer.cancel()
            ctx.stop()

    app = FastAPI(
        docs_url=None,  # served below from the vendored Swagger UI 5 and ReDoc: offline
        redoc_url=None,
        title="MPC Lab",
        description="A live ABB IRB120 arm under Linear, Adaptive and Nonlinear MPC over "
        "joint-speed PID loops, a session per browser tab. SI units inside; degrees at the "
        "edges, as every field name says. Bad input is answered 422 with the field and the "
        "allowed range, and nothing is applied.",
        version="0.1.0",
        lifespan=lifespan,
    )
    app.state.ctx = ctx
    install_handlers(app)

    async def config_error(request, exc: ConfigError):  # core refused a setting: 422
        return await api_error_handler(request, core_error(exc))

    app.add_exception_handler(ConfigError, config_error)

    async def build_cancelled(request, exc: BuildCancelled):
        return await api_error_handler(request, ApiError(409, "config", f"not applied: {exc}"))

    async def build_failed(request, exc: BuildFailed):
        return await api_error_handler(
            request, ApiError(422, "config", f"the controller could not be built: {exc}")
        )

    app.add_exception_handler(BuildCancelled, build_cancelled)
    app.add_exception_handler(BuildFailed, build_failed)
    app.include_router(make_router(ctx))
    app.include_router(make_tuning_router(ctx))  # the Tune panel's studies: app/tuning.py

    @app.get("/", include_in_schema=False)
    def index():
        return FileResponse(static_dir() / "index.html", headers={"Cache-Control": "no-cache"})

    @app.get("/teacher", include_in_schema=False)
    def teacher_page(token: str | None = None):
        if not ctx.is_teacher_token(token):
            raise ApiError(
                403, "token", "the teacher's view needs the token `mpclab serve` printed"
            )
        return FileResponse(static_dir() / "teacher.html", headers={"Cache-Control": "no-cache"})

    @app.get("/vendor/plotly.min.js", include_in_schema=False)
    def plotly_js():
        return FileResponse(
            plotly_js_path(),
            media_type="application/javascript",
            headers={"Cache-Control": "max-age=86400"},
        )

    @app.get("/index.html", include_in_schema=False)
    def index_html():
        return RedirectResponse("/")

    from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html

    # the docs pages load nothing from outside this server (ReDoc would fetch its logo)
    offline = {
        "Content-Security-Policy": "default-src 'self'; img-src 'self' data:; "
        "style-src 'self' 'unsafe-inline'; script-src 'self' 'unsafe-inline'; "
        "worker-src 'self' blob:; font-src 'self' data:"
    }

    @app.get("/docs", include_in_schema=False)
    def docs():
        page = get_swagger_ui_html(
            openapi_url=app.openapi_url,
            title="MPC Lab API",
            swagger_js_url="/static/vendor/swagger-ui/swagger-ui-bundle.js",
            swagger_css_url="/static/vendor/swagger-ui/swagger-ui.css",
            swagger_favicon_url="/static/vendor/swagger-ui/favicon-32x32.png",
        )
        page.headers.update(offline)
        return page

    @app.get("/redoc", include_in_schema=False)
    def redoc():
        page = get_redoc_html(
            openapi_url=app.openapi_url,
            title="MPC Lab API",
            redoc_js_url="/static/vendor/redoc/redoc.standalone.js",
            redoc_favicon_url="/static/vendor/swagger-ui/favicon-32x32.png",
            with_google_fonts=False,
        )
        page.headers.update(offline)
        return page

    app.mount("/static", StaticFiles(directory=static_dir()), name="static")
    install_guards(app, ctx)  # Origin, body caps, Host (TrustedHostMiddleware): security.py
    return app


def _port_free(host: str, port: int) -> bool:
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


def serve(host: str = "127.0.0.1", port: int = 8000, viser_port: int = 8081) -> int:
    """Run the dashboard until interrupted; returns the process exit code."""
    import uvicorn

    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    sys.setswitchinterval(float(os.environ.get("MPCLAB_SWITCH_INTERVAL_S", SWITCH_INTERVAL_S)))
    for name, value in (("--port", port), ("--viser-port", viser_port)):
        if not 0 <= value <= 65535:
            log.error("%s: %s is not a port (0-65535)", name, value)
            return 2
    if not is_loopback_name(host):
        log.warning(
            "serving on %s: the dashboard is reachable from other machines and has no "
            "authentication; use --host 127.0.0.1 to keep it on this machine",
            host,
        )
    if port and not _port_free(host, port):
        log.error("port %s on %s is already in use (try --port)", port, host)
        return 1
    # a new horizon or controller never waits for the C compiler: CasADi's virtual machine
    # runs it until its compiled library is ready; the defaults start compiling now
    from mpclab.core.controllers import codegen
    from mpclab.core.robot import default_model

    codegen.set_background_compile(True)
    codegen.prewarm(default_model(), [(k, 5, 3, (0, 1, 2), "log") for k in codegen.KINDS])
    from mpclab.core.dynamics_casadi import plant_function

    plant_function(default_model(), 10)  # the dynamic plant's 10 ms period
    app = create_app(host=host, viser_port=viser_port, api_port=port, own_process=True)
    shown = "127.0.0.1" if host in ("0.0.0.0", "::") else host
    log.info("MPC Lab dashboard: http://%s:%s  (API docs: /docs)", shown, port)
    token = app.state.ctx.teacher_token
    log.info(
        "Teacher's view (keep this link to yourself): http://%s:%s/teacher?token=%s",
        shown,
        port,
        token,
    )
    print(f"Teacher's view: http://{shown}:{port}/teacher?token={token}", flush=True)
    try:
        uvicorn.run(
            app,
            host=host,
            port=port,
            log_level="info",
            http=GuardedH11Protocol,  # a deadline for the request head: app/http_guard.py
            ws_max_size=MAX_WS_MESSAGE_BYTES,
            # no permessage-deflate: compressing every stream message took half of the event
            # loop's time at 40 sessions (py-spy), which the loop thread waited for
            ws_per_message_deflate=False,
            timeout_graceful_shutdown=GRACEFUL_SHUTDOWN_S,
        )
    except SystemExit as exc:  # uvicorn exits on a bind failure
        return int(exc.code or 0)
    except KeyboardInterrupt:
        return 130
    return 0


if __name__ == "__main__":  # python -m mpclab.app.server [--host H] [--port P] [--viser-port V]
    import argparse

    p = argparse.ArgumentParser(prog="python -m mpclab.app.server")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--viser-port", type=int, default=8081)
    a = p.parse_args()
    raise SystemExit(serve(a.host, a.port, a.viser_port))
