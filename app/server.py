"""The dashboard server: FastAPI (page + API) on uvicorn, a Viser server for the 3D scene,
and the live simulation loop in its own thread.

``mpclab serve`` calls :func:`serve`. Everything is served locally (Plotly.js from the
installed plotly package, Viser's client from the viser package): no CDN, works offline.
"""

from __future__ import annotations

import contextlib
import ipaddress
import logging
import socket
from pathlib import Path

from fastapi import FastAPI
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, RedirectResponse
from fastapi.staticfiles import StaticFiles

from . import static_dir
from .api import FieldError, field_error_handler, make_router, validation_error_handler
from .classroom import make_router as make_classroom_router
from .compare import Comparison
from .security import MAX_CONNECTIONS, MAX_WS_MESSAGE_BYTES
from .security import install as install_guards
from .session import LiveSession

log = logging.getLogger("mpclab.server")


def plotly_js_path() -> Path:
    """plotly.min.js as shipped inside the installed plotly package."""
    import plotly

    return Path(plotly.__file__).resolve().parent / "package_data" / "plotly.min.js"


def swagger_assets() -> Path | None:
    """Swagger UI's files from the swagger-ui-bundle package, for /docs offline; None when
    that package is missing (then /docs is FastAPI's default, which loads them from a CDN)."""
    try:
        import swagger_ui_bundle
    except ImportError:
        return None
    path = Path(swagger_ui_bundle.swagger_ui_path)
    return path if (path / "swagger-ui-bundle.js").exists() else None


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


class ServerContext:
    """What the routes reach: the session, the scene, the comparison, the Viser server."""

    def __init__(self, session: LiveSession, host: str, viser_port: int | None):
        self.session = session
        self.host = host
        self.requested_viser_port = viser_port
        self.viser = None
        self.scene = None
        self.updater = None
        self.comparison = Comparison()

    def viser_port(self) -> int | None:
        return self.viser.get_port() if self.viser is not None else None

    def viewers(self) -> int:
        return len(self.viser.get_clients()) if self.viser is not None else 0

    def start(self) -> None:
        from .scene import Scene, SceneUpdater

        if self.requested_viser_port is not None:
            import viser

            self.viser = viser.ViserServer(
                host=self.host, port=self.requested_viser_port, label="MPC Lab", verbose=False
            )
            self.scene = Scene(self.viser, self._target_from_gizmo)
        self.session.start()
        self.updater = SceneUpdater(self.session, self.scene)
        self.updater.start()
        log.info(
            "MPC Lab: simulation running (%s), 3D view on port %s",
            self.session.sim.config.controller,
            self.viser_port(),
        )

    def stop(self) -> None:
        if self.updater is not None:
            self.updater.stop()
        self.session.stop()
        self.comparison.stop()
        if self.viser is not None:
            self.viser.stop()

    def _target_from_gizmo(self, pose) -> bool:
        """A gizmo drag: accepted when the position is inside the soft output bounds."""
        mpc = self.session.sim.config.mpc
        for i in range(3):
            if not mpc.output_min[i] <= pose[i] <= mpc.output_max[i]:
                return False
        self.session.set_target(pose)
        return True


def create_app(
    session: LiveSession | None = None, host: str = "127.0.0.1", viser_port: int | None = 8081
) -> FastAPI:
    """The FastAPI app. ``viser_port=None``: no 3D view (API-only tests); 0: any free port.
    The session, the Viser server and the threads start with the app's lifespan."""
    session = session if session is not None else LiveSession()
    ctx = ServerContext(session, host, viser_port)

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI):
        ctx.start()
        try:
            yield
        finally:
            ctx.stop()

    assets = swagger_assets()
    app = FastAPI(
        docs_url=None if assets else "/docs",
        redoc_url=None,
        title="MPC Lab",
        description="A live ABB IRB120 arm under Linear, Adaptive and Nonlinear MPC over "
        "joint-speed PID loops. SI units inside; degrees at the edges, as every "
        "field name says. Bad input is answered 422 with the field and the "
        "allowed range, and nothing is applied.",
        version="0.1.0",
        lifespan=lifespan,
    )
    app.state.ctx = ctx
    app.add_exception_handler(RequestValidationError, validation_error_handler)
    app.add_exception_handler(FieldError, field_error_handler)
    app.include_router(make_router(ctx))
    app.include_router(make_classroom_router())
    install_guards(app, ctx)  # Host/Origin checks, body cap, rate limits: app/security.py

    @app.get("/", include_in_schema=False)
    def index():
        return FileResponse(static_dir() / "index.html", headers={"Cache-Control": "no-cache"})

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

    if assets is not None:
        from fastapi.openapi.docs import get_swagger_ui_html

        app.mount("/docs-assets", StaticFiles(directory=assets), name="docs-assets")

        @app.get("/docs", include_in_schema=False)
        def docs():
            return get_swagger_ui_html(
                openapi_url=app.openapi_url,
                title="MPC Lab API",
                swagger_js_url="/docs-assets/swagger-ui-bundle.js",
                swagger_css_url="/docs-assets/swagger-ui.css",
                swagger_favicon_url="/docs-assets/favicon-32x32.png",
            )

    app.mount("/static", StaticFiles(directory=static_dir()), name="static")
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
    for name, value in (("--port", port), ("--viser-port", viser_port)):
        if not 0 <= value <= 65535:
            log.error("%s: %s is not a port (0-65535)", name, value)
            return 2
    if not is_loopback(host):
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
    app = create_app(host=host, viser_port=viser_port)
    shown = "127.0.0.1" if host in ("0.0.0.0", "::") else host
    log.info("MPC Lab dashboard: http://%s:%s  (API docs: /docs)", shown, port)
    try:
        uvicorn.run(
            app,
            host=host,
            port=port,
            log_level="info",
            ws_max_size=MAX_WS_MESSAGE_BYTES,
            limit_concurrency=MAX_CONNECTIONS,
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
