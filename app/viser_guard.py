"""The guard of the Viser port (the 3D view's second web server): Host, Origin, a connection
cap, a frame-size cap and who may embed it.

Viser offers no hook for its handshake, so the check sits in front of it, inside the
``websockets`` server viser builds. ``ViserServer(...)`` starts a thread whose event loop
calls ``websockets.asyncio.server.serve(ws_handler, host, port, max_size=50 MiB,
process_request=viser_http_server, ...)`` (``viser/infra/_infra.py``). While (and only
while) :func:`guarded_viser_server` constructs the ``ViserServer``, under a module lock, it
replaces that ``serve`` by a wrapper that recognises viser's call (its handler is defined in
``viser.infra._infra``; any other caller in that window passes through untouched) and passes
it on with

* ``process_request`` wrapped by :meth:`ViserGuard.process_request`, which runs on every
  request before viser sees it: HTTP requests (viser's client files) and WebSocket
  handshakes alike;
* ``max_size`` lowered to :attr:`ViserGuardSettings.max_frame_bytes` (websockets reads a
  frame's length from its header and closes the connection with 1009 before reading the
  payload, so an oversized frame never sits in memory);
* ``create_connection`` set to a ``ServerConnection`` subclass that frees the connection's
  slot in ``connection_lost`` (asyncio calls it exactly once per accepted socket, whatever
  ended the connection).

The original ``serve`` is put back in a ``finally``. Afterwards the function checks that
viser's server was really built through the wrapper and otherwise stops it and raises
(fail closed): a viser that builds its server differently cannot run unguarded. Pinned:
``viser==1.1.1``, ``websockets>=16,<17`` (pyproject.toml); tests/test_viser_guard.py
checks each refusal on a real server.

Why not a proxy in front: it would copy every byte of a 25 Hz stream per client through a
second event loop and socket pair, and still have to parse the same handshakes; the
wrapper keeps viser's own server and adds only checks at the handshake.

What is refused, in this order:

* **Host** (DNS rebinding): bound to loopback, a request whose ``Host`` is not a loopback
  name or address (``localhost``, 127.0.0.0/8, ``[::1]``) is answered 400; a wider bind
  accepts any Host, as the API port does (:mod:`mpclab.app.security`).
* **Origin**, on WebSocket handshakes: accepted without ``Origin`` (tools; browsers always
  send one), or when it is the Viser port's own origin for the host name the client used
  (the iframe's page: the ``Host`` header's scheme://host:port), or one of the page origins
  the caller allows (the API port's). ``Origin: null`` and anything else: 403.
* **Connections**: at most :attr:`ViserGuardSettings.max_connections` at once (503 beyond),
  and :attr:`ViserGuardSettings.max_views_per_client` 3D views (WebSockets) from one client
  address (429 beyond). The slot is taken in ``process_request``, which runs on the
  server's one event loop without awaiting, so a burst cannot overshoot the cap.

Every HTTP response (viser's files and the refusals) carries
``Content-Security-Policy: frame-ancestors <page origins>`` so that only the dashboard's
page may embed the 3D client.

**The embedded client draws only its canvas.** The dashboard's page has its own controls
and indicators, so viser's own control panel (expanded in a narrow iframe whatever
``main_panel.minimize()`` said) and its notifications ("Software WebGL rendering
detected") must not cover the 3D view. Viser offers no switch for either, so the guard
adds :data:`EMBED_STYLE` to viser's ``index.html`` (a 200 ``text/html`` answer to ``/`` or
``/index.html``, gzip or identity): one ``<style>`` element right after ``<head>``, the body
re-encoded as it came and ``Content-Length`` set to the new length; every other response
passes byte for byte. The rules are ``!important``, so they hold over viser's own styles
(which its script appends to the head later) and over Mantine's inline styles. The
selectors were checked on viser 1.1.1 in Chromium (tests/test_layout_browser.py); an
index without a ``<head>`` passes unchanged and is counted in
:attr:`ViserGuardStats.index_unstyled`.
"""

from __future__ import annotations

import dataclasses
import gzip
import http
import logging
import re
import threading
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass
from urllib.parse import urlsplit

import websockets.asyncio.server as ws_server
from websockets.datastructures import Headers
from websockets.http11 import Request, Response

from .security import is_loopback_name, same_origin, split_host

log = logging.getLogger("mpclab.viser_guard")

MAX_CONNECTIONS = 96  # Viser connections at once (HTTP requests and WebSockets; 503 beyond)
#: 3D views (WebSockets) open at once from one client address (429 beyond): a student's
#: tabs, not a script holding the class's slots (its asset requests are not counted: a page
#: load fetches several at once, and they end)
MAX_VIEWS_PER_CLIENT = 16
MAX_FRAME_BYTES = 1 << 20  # B: the largest frame/message a Viser client may send (1 MiB)
VISER_HANDLER_MODULE = "viser.infra._infra"  # where viser's ws_handler is defined (1.1.1)

#: A set of page origins ("http://127.0.0.1:8000"), or a callable returning one (read on
#: every request, so the API port may be known only after the Viser server started).
PageOrigins = Iterable[str] | Callable[[], Iterable[str]]

_PATCH_LOCK = threading.Lock()

#: What the guard adds to viser's index.html, so that the embedded client draws only its
#: 3D canvas (and the labels of its scene). Checked on viser 1.1.1 in Chromium:
#:
#: * ``.mantine-Notifications-notification``: viser's notifications (Mantine's own class;
#:   viser renders them in its page, top left, not in a portal), but for the two that say
#:   the view cannot work at all (``#webgl-unavailable``, ``#version-mismatch``): then there
#:   is no canvas to cover and nothing else would say why the view is empty;
#: * ``[data-floating-window]`` inside the dock surface ``[data-dock-root]``: the control
#:   panel floating over the canvas (a wide iframe), expanded or minimised to its strip;
#:   viser floats no other panel unless the server adds one (this app adds none);
#: * ``[data-dock-collapsed]`` inside the dock surface: a panel minimised to an edge;
#: * ``.mantine-Paper-root`` in ``#root`` outside the dock surface: the bottom sheet that
#:   holds the control panel in a narrow iframe (below 36em), fixed over the canvas.
EMBED_STYLE = (
    "#root .mantine-Notifications-notification:not(#webgl-unavailable, #version-mismatch),"
    "#root [data-dock-root] [data-floating-window],"
    "#root [data-dock-root] [data-dock-collapsed],"
    "#root .mantine-Paper-root:not([data-dock-root] *)"
    "{display:none!important}"
)
EMBED_STYLE_ID = "mpclab-embed"  # the id of the <style> element the guard adds
EMBED_PATHS = ("/", "/index.html")  # the paths viser answers with its index.html
_HEAD = re.compile(rb"<head(?:\s[^>]*)?>", re.IGNORECASE)


@dataclass
class ViserGuardSettings:
    """The Viser port's limits. ``loopback_only`` None: follow the bind host."""

    loopback_only: bool | None = None
    max_connections: int = MAX_CONNECTIONS
    max_views_per_client: int = MAX_VIEWS_PER_CLIENT
    max_frame_bytes: int = MAX_FRAME_BYTES


@dataclass
class ViserGuardStats:
    """What the guard saw since the server started."""

    connections: int = 0  # slots held now (open WebSockets and requests in flight)
    peak: int = 0
    accepted: int = 0  # requests and handshakes let through to viser
    refused_host: int = 0  # 400: foreign Host
    refused_origin: int = 0  # 403: foreign Origin on a handshake
    refused_full: int = 0  # 503: no slot left
    refused_per_client: int = 0  # 429: MAX_VIEWS_PER_CLIENT views open from the address
    closed_too_large: int = 0  # connections closed for a frame over the cap (1009)
    index_styled: int = 0  # viser index.html answers given EMBED_STYLE
    index_unstyled: int = 0  # viser index.html answers it could not be added to (no <head>)


def loopback_page_origins(port: int) -> frozenset[str]:
    """The origins a page served on loopback ``port`` may have (127.0.0.1, localhost, [::1])."""
    return frozenset(f"http://{h}:{port}" for h in ("127.0.0.1", "localhost", "[::1]"))


def normalise_origin(origin: str) -> str | None:
    """``scheme://host[:port]`` in lower case without a default port; None if malformed."""
    try:
        parts = urlsplit(origin.strip())
        port = parts.port
    except ValueError:
        return None
    if parts.scheme not in ("http", "https") or not parts.hostname:
        return None
    host = parts.hostname.lower()
    if ":" in host:
        host = f"[{host}]"
    default = 80 if parts.scheme == "http" else 443
    return f"{parts.scheme}://{host}" + (f":{port}" if port not in (None, default) else "")


class ViserGuard:
    """The checks of :mod:`mpclab.app.viser_guard` for one Viser server bound to ``host``.

    ``page_origins``: the origins of the dashboard's page (the API port), a set or a callable
    returning one; they may embed the 3D client (frame-ancestors) and open its WebSocket.
    """

    def __init__(
        self, host: str, page_origins: PageOrigins, settings: ViserGuardSettings | None = None
    ):
        self.settings = settings or ViserGuardSettings()
        self.loopback_only = (
            self.settings.loopback_only
            if self.settings.loopback_only is not None
            else is_loopback_name(host.strip("[]"))
        )
        self._page_origins = page_origins
        self.stats = ViserGuardStats()
        self._lock = threading.Lock()
        self._holders: set[int] = set()  # id() of the connections holding a slot
        self._views: dict[int, str] = {}  # id() of the WebSockets -> their client address
        self.installed = 0  # times viser's serve() went through the wrapper
        self._styled: dict[tuple[bytes, str], bytes | None] = {}  # viser's body -> ours

    # ------------------------------------------------------------------ pieces
    def page_origins(self) -> frozenset[str]:
        source = self._page_origins
        origins = source() if callable(source) else source
        out = set()
        for origin in origins or ():
            norm = normalise_origin(origin)
            if norm is not None:
                out.add(norm)
        return frozenset(out)

    def frame_ancestors(self) -> str:
        """The Content-Security-Policy that lets only the page origins embed the client."""
        origins = sorted(self.page_origins())
        # Chrome rejects an IPv6 literal as a CSP source (a console error on every load):
        # the [::1] origin is left out of the header (its handshake Origin check stays)
        origins = [o for o in origins if "[" not in o]
        return "frame-ancestors " + (" ".join(origins) if origins else "'none'")

    def host_refused(self, headers: Headers) -> str | None:
        values = headers.get_all("Host")
        if len(values) != 1:
            return "exactly one Host header is required"
        if not self.loopback_only:
            return None
        host, port = split_host(values[0])
        if port == -1 or not is_loopback_name(host):
            return f"Host {values[0]!r} refused: this server answers loopback names only"
        return None

    def origin_refused(self, headers: Headers) -> str | None:
        values = headers.get_all("Origin")
        if not values:
            return None  # tools; a browser always sends Origin on a WebSocket handshake
        if len(values) > 1:
            return "more than one Origin header"
        origin = values[0]
        if origin.strip().lower() != "null":
            if same_origin(origin, headers.get("Host", ""), "ws"):
                return None  # the Viser page itself (the iframe), for the host it used
            norm = normalise_origin(origin)
            if norm is not None and norm in self.page_origins():
                return None
        return f"Origin {origin!r} refused: only the dashboard's page may open the 3D view"

    # ------------------------------------------------------------------ slots
    def _views_of(self, connection) -> tuple[str, int]:
        """(the connection's client address, the 3D views it has open now)."""
        address = (getattr(connection, "remote_address", None) or ("?",))[0]
        return address, sum(1 for a in self._views.values() if a == address)

    def _take_slot(self, connection, view: bool = False) -> str | None:
        """Take a slot (and, for a WebSocket, one of its address's views): None, or why not
        ("full", "client")."""
        with self._lock:
            key = id(connection)
            if key in self._holders:
                return None
            if len(self._holders) >= self.settings.max_connections:
                self.stats.refused_full += 1
                return "full"
            if view:
                address, open_views = self._views_of(connection)
                if open_views >= self.settings.max_views_per_client:
                    self.stats.refused_per_client += 1
                    return "client"
                self._views[key] = address
            self._holders.add(key)
            stats = self.stats
            stats.connections = len(self._holders)
            stats.peak = max(stats.peak, stats.connections)
            return None

    def _release(self, connection) -> None:
        with self._lock:
            self._holders.discard(id(connection))
            self._views.pop(id(connection), None)
            self.stats.connections = len(self._holders)
            sent = getattr(connection.protocol, "close_sent", None)
            if sent is not None and sent.code == 1009:
                self.stats.closed_too_large += 1

    def snapshot(self) -> dict:
        with self._lock:
            return {
                **asdict(self.stats),
                "max_connections": self.settings.max_connections,
                "max_views_per_client": self.settings.max_views_per_client,
                "max_frame_bytes": self.settings.max_frame_bytes,
                "loopback_only": self.loopback_only,
            }

    # ------------------------------------------------------------------ websockets hooks
    def _refuse(self, status: int, detail: str) -> Response:
        body = (detail + "\n").encode()
        headers = Headers(
            [
                ("Connection", "close"),
                ("Content-Type", "text/plain; charset=utf-8"),
                ("Content-Length", str(len(body))),
            ]
        )
        return self._decorate(Response(status, http.HTTPStatus(status).phrase, headers, body))

    def _embedded(self, body: bytes, encoding: str) -> bytes | None:
        """viser's index.html ``body`` (as encoded) with EMBED_STYLE added, encoded the same
        way; None when it has no ``<head>``. Kept per body: viser answers from its own file
        cache, so the same bytes come back and are rewritten once."""
        key = (body, encoding)
        if key in self._styled:
            return self._styled[key]
        html = gzip.decompress(body) if encoding == "gzip" else body
        head = _HEAD.search(html)
        out = None
        if head is not None:
            tag = f'<style id="{EMBED_STYLE_ID}">{EMBED_STYLE}</style>'.encode()
            html = html[: head.end()] + tag + html[head.end() :]
            out = gzip.compress(html, compresslevel=6, mtime=0) if encoding == "gzip" else html
        if len(self._styled) >= 4:  # (one index, at most two encodings)
            self._styled.clear()
        self._styled[key] = out
        return out

    def _embed_style(self, request: Request, response: Response) -> Response:
        """``response`` with EMBED_STYLE added if it is viser's index.html; otherwise (any
        other file, a 404, an encoding other than gzip or identity) the same object."""
        headers = response.headers
        if (
            response.status_code != 200
            or request.path.partition("?")[0] not in EMBED_PATHS
            or not headers.get("Content-Type", "").startswith("text/html")
            or len(headers.get_all("Content-Encoding")) > 1
        ):
            return response
        encoding = headers.get("Content-Encoding", "identity").strip().lower()
        if encoding not in ("gzip", "identity"):
            return response
        body = self._embedded(bytes(response.body), encoding)
        if body is None:
            if self.stats.index_unstyled == 0:
                log.warning("viser's index.html has no <head>: its panel is not hidden")
            self.stats.index_unstyled += 1
            return response
        self.stats.index_styled += 1
        out = Headers(headers.raw_items())
        if "Content-Length" in out:
            del out["Content-Length"]
        out["Content-Length"] = str(len(body))
        return dataclasses.replace(response, headers=out, body=body)

    def _decorate(self, response: Response) -> Response:
        response.headers["Content-Security-Policy"] = self.frame_ancestors()
        response.headers["X-Content-Type-Options"] = "nosniff"
        response.headers["Referrer-Policy"] = "no-referrer"  # the URL holds a session key
        return response

    def process_request(self, inner: Callable | None) -> Callable:
        """Wrap viser's ``process_request(connection, request)`` with the checks."""

        def guarded(connection, request: Request) -> Response | None:
            headers = request.headers
            refused = self.host_refused(headers)
            if refused:
                self.stats.refused_host += 1
                return self._refuse(400, refused)
            upgrade = "websocket" in headers.get("Upgrade", "").lower()
            if upgrade:
                refused = self.origin_refused(headers)
                if refused:
                    self.stats.refused_origin += 1
                    return self._refuse(403, refused)
            refused_slot = self._take_slot(connection, view=upgrade)
            if refused_slot == "full":
                return self._refuse(
                    503,
                    f"too many 3D views open (at most {self.settings.max_connections}); "
                    "close a tab and reload",
                )
            if refused_slot == "client":
                return self._refuse(
                    429,
                    f"this address already has {self.settings.max_views_per_client} 3D views "
                    "open; close a tab and reload",
                )
            self.stats.accepted += 1
            response = inner(connection, request) if inner is not None else None
            if response is None:
                if not upgrade:  # websockets would try a handshake the checks above skipped
                    return self._refuse(400, "not a WebSocket handshake")
                return None
            return self._decorate(self._embed_style(request, response))

        return guarded

    def connection_class(self) -> type:
        guard = self

        class GuardedConnection(ws_server.ServerConnection):
            def connection_lost(self, exc) -> None:
                try:
                    super().connection_lost(exc)
                finally:
                    guard._release(self)

        return GuardedConnection


def guarded_viser_server(guard: ViserGuard, **kwargs):
    """``viser.ViserServer(**kwargs)`` with ``guard`` in front of its port (see the module
    docstring). Raises RuntimeError, leaving no server running, if viser did not build its
    server through the guard."""
    import viser

    original = ws_server.serve

    def serve(handler, *args, **kw):
        if getattr(handler, "__module__", None) != VISER_HANDLER_MODULE:
            return original(handler, *args, **kw)
        if "create_connection" in kw:
            raise RuntimeError("viser passes its own create_connection: the guard needs review")
        kw["process_request"] = guard.process_request(kw.get("process_request"))
        kw["max_size"] = guard.settings.max_frame_bytes
        kw["create_connection"] = guard.connection_class()
        guard.installed += 1
        return original(handler, *args, **kw)

    with _PATCH_LOCK:
        installed = guard.installed
        ws_server.serve = serve
        try:
            server = viser.ViserServer(**kwargs)
        finally:
            ws_server.serve = original
    if guard.installed == installed:
        server.stop()
        raise RuntimeError(
            f"viser {viser.__version__} did not build its server through "
            "websockets.asyncio.server.serve: its port would be unguarded (pinned: viser==1.1.1)"
        )
    return server
