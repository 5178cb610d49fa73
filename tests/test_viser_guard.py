"""The Viser port's guard (mpclab.app.viser_guard) on a real, guarded Viser server on
loopback (the SceneServer the app runs, with a real SessionManager), probed with real
WebSocket clients (the websockets package), plain HTTP and raw sockets."""

from __future__ import annotations

import asyncio
import base64
import gzip
import http.client
import os
import socket
import threading
import time
from pathlib import Path

import psutil
import pytest
import viser
import websockets
import websockets.asyncio.server as ws_server
from mpclab.app import viser_guard
from mpclab.app.scene import SceneServer
from mpclab.app.sessions import SessionManager
from mpclab.app.viser_guard import (
    EMBED_STYLE,
    EMBED_STYLE_ID,
    MAX_CONNECTIONS,
    MAX_FRAME_BYTES,
    MAX_VIEWS_PER_CLIENT,
    loopback_page_origins,
)
from websockets.asyncio.client import connect as async_connect
from websockets.datastructures import Headers
from websockets.exceptions import InvalidStatus
from websockets.http11 import Request, Response
from websockets.sync.client import connect

PAGE_PORT = 8123  # the API page's port the guard is told about (nothing listens there)
SUBPROTOCOL = f"viser-v{viser.__version__}"


@pytest.fixture(scope="module")
def manager():
    m = SessionManager()
    yield m
    m.stop()


@pytest.fixture(scope="module")
def scene(manager):
    s = SceneServer(
        manager,
        "127.0.0.1",
        0,
        allowed_page_origins=lambda: loopback_page_origins(PAGE_PORT),
        autostart=False,
    )
    yield s
    s.stop()


def open_ws(port: int, *, origin=None, host: str = "127.0.0.1", path: str = "/"):
    """A handshake as a browser (Origin given) or a tool (none) makes it; ``host`` is what
    the URL, hence the Host header, names (the socket always goes to 127.0.0.1)."""
    sock = socket.create_connection(("127.0.0.1", port), timeout=5)
    return connect(
        f"ws://{host}:{port}{path}",
        sock=sock,
        origin=origin,
        subprotocols=[SUBPROTOCOL],
        open_timeout=5,
    )


def refused_status(port: int, **kwargs) -> int | None:
    """The HTTP status a handshake was refused with (None: accepted)."""
    try:
        ws = open_ws(port, **kwargs)
    except InvalidStatus as exc:
        return exc.response.status_code
    ws.close()
    return None


def http_get(port: int, host: str, path: str = "/") -> http.client.HTTPResponse:
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=5)
    conn.request("GET", path, headers={"Host": host})
    response = conn.getresponse()
    response.body = response.read()
    conn.close()
    return response


# --------------------------------------------------------------------------- Origin
@pytest.mark.parametrize(
    "origin",
    ["http://evil.example", "null", "http://127.0.0.1:1", "https://127.0.0.1:{port}"],
)
def test_a_foreign_origin_is_refused_at_the_handshake(scene, origin):
    before = scene.guard.stats.refused_origin
    assert refused_status(scene.port, origin=origin.format(port=scene.port)) == 403
    assert scene.guard.stats.refused_origin == before + 1


@pytest.mark.parametrize(
    "origin, host",
    [
        (None, "127.0.0.1"),  # a tool: no Origin
        ("http://127.0.0.1:{port}", "127.0.0.1"),  # the iframe's page, as the client named it
        ("http://localhost:{port}", "localhost"),
        ("http://[::1]:{port}", "[::1]"),
        (f"http://127.0.0.1:{PAGE_PORT}", "127.0.0.1"),  # the dashboard page
        (f"http://LOCALHOST:{PAGE_PORT}", "127.0.0.1"),
    ],
)
def test_an_allowed_origin_or_none_is_accepted(scene, origin, host):
    origin = origin.format(port=scene.port) if origin else None
    assert refused_status(scene.port, origin=origin, host=host) is None


def test_the_viser_origin_must_match_the_host_the_client_used(scene):
    # http://localhost:VPORT is the Viser page only for a client that connected to localhost
    assert refused_status(scene.port, origin=f"http://localhost:{scene.port}") == 403


# --------------------------------------------------------------------------- Host
@pytest.mark.parametrize("host", ["evil.example", "evil.example:{port}", "10.1.2.3:{port}"])
def test_a_foreign_host_is_refused_on_websocket_and_http(scene, host):
    host = host.format(port=scene.port)
    name = host.rsplit(":", 1)[0] if host.count(":") == 1 else host
    assert refused_status(scene.port, host=name) == 400
    response = http_get(scene.port, host)
    assert response.status == 400
    assert b"<html" not in response.body.lower()  # not viser's client
    assert response.getheader("Content-Security-Policy").startswith("frame-ancestors")


def test_the_client_page_is_served_on_loopback_with_frame_ancestors(scene):
    response = http_get(scene.port, f"127.0.0.1:{scene.port}")
    assert response.status == 200
    assert b"<html" in response.body.lower()
    csp = response.getheader("Content-Security-Policy")
    assert csp.split()[0] == "frame-ancestors"
    # every page origin but the IPv6 literal, which Chrome refuses as a CSP source
    expected = {o for o in loopback_page_origins(PAGE_PORT) if "[" not in o}
    assert set(csp.split()[1:]) == expected
    assert response.getheader("X-Content-Type-Options") == "nosniff"
    assert http_get(scene.port, f"localhost:{scene.port}").status == 200


def test_a_wide_bind_accepts_any_host_but_still_checks_the_origin(manager):
    guard = viser_guard.ViserGuard("0.0.0.0", set())
    assert guard.loopback_only is False
    headers = websockets.datastructures.Headers
    assert guard.host_refused(headers({"Host": "lab.school.example:8081"})) is None
    refused = guard.origin_refused(
        headers({"Host": "lab.school.example:8081", "Origin": "http://evil.example"})
    )
    assert refused and "refused" in refused
    assert guard.frame_ancestors() == "frame-ancestors 'none'"


# --------------------------------------------------------------------------- caps
def test_200_connections_at_once_get_at_most_the_cap(scene):
    port = scene.port

    async def burst():
        async def one(i):
            try:  # two from each of 100 addresses: under one address's cap of views
                return await async_connect(
                    f"ws://127.0.0.1:{port}/",
                    subprotocols=[SUBPROTOCOL],
                    open_timeout=10,
                    local_addr=(f"127.0.10.{i % 100 + 1}", 0),
                )
            except InvalidStatus as exc:
                return exc.response.status_code

        results = await asyncio.gather(*(one(i) for i in range(200)))
        opened = [r for r in results if not isinstance(r, int)]
        statuses = sorted({r for r in results if isinstance(r, int)})
        peak = scene.guard.stats.connections
        for ws in opened:
            await ws.close()
        return len(opened), statuses, peak

    accepted, statuses, peak = asyncio.run(burst())
    assert accepted == MAX_CONNECTIONS  # all slots taken, none beyond
    assert statuses == [503]
    assert peak == MAX_CONNECTIONS
    # the slots come back when the connections close
    deadline = time.monotonic() + 5
    while scene.guard.stats.connections and time.monotonic() < deadline:
        time.sleep(0.02)
    assert scene.guard.stats.connections == 0
    assert refused_status(port) is None


def test_one_address_gets_at_most_its_cap_of_3d_views(scene):
    """16 3D views from one address stay open, the 17th is refused (429, in words), another
    address still gets one; the views' slots come back when they close."""
    port = scene.port
    cap = MAX_VIEWS_PER_CLIENT

    async def go():
        def view(address):
            return async_connect(
                f"ws://127.0.0.1:{port}/",
                subprotocols=[SUBPROTOCOL],
                open_timeout=10,
                local_addr=(address, 0),
            )

        mine = [await view("127.0.0.71") for _ in range(cap)]
        try:
            with pytest.raises(InvalidStatus) as refused:
                await view("127.0.0.71")
            other = await view("127.0.0.72")
            await other.close()
        finally:
            for ws in mine:
                await ws.close()
        return refused.value.response

    response = asyncio.run(go())
    assert response.status_code == 429
    assert f"already has {cap} 3D views" in response.body.decode()
    assert scene.guard.stats.refused_per_client >= 1
    deadline = time.monotonic() + 5
    while scene.guard.stats.connections and time.monotonic() < deadline:
        time.sleep(0.02)
    assert scene.guard.stats.connections == 0
    assert refused_status(port) is None


def _raw_handshake(port: int) -> socket.socket:
    sock = socket.create_connection(("127.0.0.1", port), timeout=5)
    key = base64.b64encode(os.urandom(16)).decode()
    sock.sendall(
        (
            f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\n"
            f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n"
            f"Sec-WebSocket-Protocol: {SUBPROTOCOL}\r\n\r\n"
        ).encode()
    )
    head = b""
    while b"\r\n\r\n" not in head:
        head += sock.recv(4096)
    assert head.startswith(b"HTTP/1.1 101"), head[:80]
    return sock


def _close_code(sock: socket.socket) -> int | None:
    """Read server frames (unmasked) until a close frame: its code (None: EOF first)."""
    buf = b""

    def take(n: int) -> bytes | None:
        nonlocal buf
        while len(buf) < n:
            try:
                data = sock.recv(65536)
            except OSError:
                return None
            if not data:
                return None
            buf += data
        out, buf = buf[:n], buf[n:]
        return out

    while True:
        head = take(2)
        if head is None:
            return None
        opcode, length = head[0] & 0x0F, head[1] & 0x7F
        if length == 126:
            length = int.from_bytes(take(2) or b"\0\0", "big")
        elif length == 127:
            length = int.from_bytes(take(8) or bytes(8), "big")
        payload = take(length)
        if payload is None:
            return None
        if opcode == 0x8:
            return int.from_bytes(payload[:2], "big")


def _send_huge_frame(port: int, size: int) -> tuple[int, float, int | None]:
    """Send one binary frame of ``size`` bytes (streamed from a 64 kB buffer, so this side
    holds no copy); return (payload bytes sent before the server hung up, peak RSS growth
    of this process [MB] while sending, the close code the server sent)."""
    proc = psutil.Process()
    base = proc.memory_info().rss
    peak = [base]
    done = threading.Event()

    def sample():
        while not done.is_set():
            peak[0] = max(peak[0], proc.memory_info().rss)
            time.sleep(0.005)

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    sock = _raw_handshake(port)
    header = bytes([0x82, 0x80 | 127]) + size.to_bytes(8, "big") + b"\0\0\0\0"  # masked, key 0
    chunk = bytes(64 * 1024)
    sent = 0
    code = None
    try:
        sock.sendall(header)
        while sent < size:
            n = min(len(chunk), size - sent)
            sock.sendall(chunk[:n])
            sent += n
        code = _close_code(sock)
    except OSError:
        pass  # the server closed the connection
    finally:
        sock.close()
        time.sleep(0.1)
        done.set()
        sampler.join()
    return sent, (peak[0] - base) / 2**20, code


def test_a_frame_over_the_cap_closes_the_connection_and_is_not_kept(scene):
    size = 49 * 2**20
    before = scene.guard.stats.closed_too_large
    sent, grown_mb, code = _send_huge_frame(scene.port, size)
    print(f"guarded: sent {sent / 2**20:.0f} MB, RSS +{grown_mb:.1f} MB, close code {code}")
    assert code in (1009, None)  # 1009 "message too big" (None: the socket was reset first)
    assert grown_mb < 12, f"RSS grew {grown_mb:.0f} MB"
    deadline = time.monotonic() + 5
    while scene.guard.stats.closed_too_large == before and time.monotonic() < deadline:
        time.sleep(0.02)
    assert scene.guard.stats.closed_too_large == before + 1
    assert refused_status(scene.port) is None  # the server is fine


def test_an_unguarded_viser_keeps_the_huge_frame():
    """The measurement above can fail: viser as shipped (max_size 50 MiB) reads the whole
    49 MB frame into memory."""
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        size = 49 * 2**20
        sent, grown_mb, code = _send_huge_frame(server.get_port(), size)
        print(f"unguarded: sent {sent / 2**20:.0f} MB, RSS +{grown_mb:.1f} MB, close code {code}")
        assert sent == size and code != 1009
        assert grown_mb > 40, f"RSS grew only {grown_mb:.0f} MB"
    finally:
        server.stop()


def test_a_frame_under_the_cap_is_read(scene):
    """Half the cap goes through to viser, which reads it (and, as it is no message of
    its protocol, ends the connection with 1011, not the guard's 1009)."""
    ws = open_ws(scene.port)
    try:
        ws.send(b"\x80" * (MAX_FRAME_BYTES // 2))
        with pytest.raises(websockets.exceptions.ConnectionClosed) as info:
            deadline = time.monotonic() + 5
            while time.monotonic() < deadline:
                ws.recv(timeout=5)  # viser's own messages, then the close
        assert info.value.rcvd is not None and info.value.rcvd.code == 1011
    finally:
        ws.close()


# --------------------------------------------------------------------------- the patch
def test_the_patch_is_scoped_and_fails_closed(manager, monkeypatch):
    original = ws_server.serve
    s = SceneServer(manager, "127.0.0.1", 0, allowed_page_origins=set(), autostart=False)
    try:
        assert ws_server.serve is original  # put back after construction
        assert s.guard.installed == 1
    finally:
        s.stop()
    # a viser whose server does not come through the wrapper must not start unguarded
    monkeypatch.setattr(viser_guard, "VISER_HANDLER_MODULE", "not.viser")
    with pytest.raises(RuntimeError, match="unguarded"):
        SceneServer(manager, "127.0.0.1", 0, allowed_page_origins=set(), autostart=False)
    assert ws_server.serve is original


# --------------------------------------------------------------------------- the embed style
STYLE_TAG = f'<style id="{EMBED_STYLE_ID}">{EMBED_STYLE}</style>'.encode()
VISER_INDEX = Path(viser.__file__).parent / "client" / "build" / "index.html"


def http_get_raw(port: int, path: str, gzip_ok: bool) -> http.client.HTTPResponse:
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    headers = {"Host": f"127.0.0.1:{port}", "Accept-Encoding": "gzip" if gzip_ok else "identity"}
    conn.request("GET", path, headers=headers)
    response = conn.getresponse()
    response.body = response.read()
    conn.close()
    return response


@pytest.mark.parametrize("gzip_ok", [True, False], ids=["gzip", "identity"])
@pytest.mark.parametrize("path", ["/", "/index.html", "/?websocket=ws%3A%2F%2F127.0.0.1%3A1%2F"])
def test_viser_s_index_carries_the_embed_style_and_nothing_else_changes(scene, path, gzip_ok):
    before = scene.guard.stats.index_styled
    response = http_get_raw(scene.port, path, gzip_ok)
    assert response.status == 200
    assert response.getheader("Content-Encoding") == ("gzip" if gzip_ok else "identity")
    assert int(response.getheader("Content-Length")) == len(response.body)
    html = gzip.decompress(response.body) if gzip_ok else response.body
    # the style right after <head>; without it, viser's file byte for byte
    original = VISER_INDEX.read_bytes()
    head = original.index(b"<head>") + len(b"<head>")
    assert html == original[:head] + STYLE_TAG + original[head:]
    assert html.count(STYLE_TAG) == 1
    assert response.getheader("Content-Security-Policy").startswith("frame-ancestors ")
    assert response.getheader("X-Content-Type-Options") == "nosniff"
    assert scene.guard.stats.index_styled == before + 1


def test_other_answers_of_the_viser_port_are_not_styled(scene):
    for path in ("/missing.js", "/../index.html", "/assets/none.css"):
        response = http_get_raw(scene.port, path, True)
        assert response.status == 404, path
        assert STYLE_TAG not in response.body and b"mpclab" not in response.body, path
    refused = http_get(scene.port, "evil.example")
    assert refused.status == 400 and STYLE_TAG not in refused.body


class _Inner:
    """viser's process_request stand-in: answers every request with one given response."""

    def __init__(self, status: int, content_type: str, body: bytes, encoding="identity"):
        self.response = Response(
            status,
            "OK",
            Headers(
                [
                    ("Content-Type", content_type),
                    ("Content-Length", str(len(body))),
                    ("Content-Encoding", encoding),
                ]
            ),
            body,
        )

    def __call__(self, connection, request):
        return self.response


def _ask(inner: _Inner, path: str = "/"):
    guard = viser_guard.ViserGuard("127.0.0.1", set())
    request = Request(path, Headers([("Host", "127.0.0.1:8081")]))
    return guard, guard.process_request(inner)(object(), request)


@pytest.mark.parametrize(
    "inner, path",
    [
        (_Inner(200, "application/javascript", b"const x = '<head>';"), "/app.js"),
        (_Inner(200, "text/html; charset=utf-8", b"<html><head></head></html>"), "/other.html"),
        (_Inner(404, "text/html; charset=utf-8", b"<html><head></head></html>"), "/"),
        (_Inner(200, "text/html", b"<html><head></head></html>", encoding="br"), "/"),
        (_Inner(200, "text/html", b"<html><body>no head</body></html>"), "/"),
    ],
    ids=["script", "another-page", "404", "brotli", "no-head"],
)
def test_only_viser_s_index_is_rewritten(inner, path):
    body = inner.response.body
    guard, response = _ask(inner, path)
    assert response.body is body  # byte for byte: the very object viser answered
    assert response.headers.get_all("Content-Length") == [str(len(body))]
    assert guard.stats.index_styled == 0
    assert guard.stats.index_unstyled == (1 if b"no head" in body else 0)


def test_the_rewritten_index_is_made_once_per_body_of_viser_s():
    html = b'<!doctype html><html lang="en"><HEAD data-x="1"><title>t</title></head></html>'
    inner = _Inner(200, "text/html; charset=utf-8", gzip.compress(html), encoding="gzip")
    guard = viser_guard.ViserGuard("127.0.0.1", set())
    wrapped = guard.process_request(inner)
    request = Request("/?websocket=x", Headers([("Host", "127.0.0.1:8081")]))
    first, second = wrapped(object(), request), wrapped(object(), request)
    assert first.body is second.body  # the cache: viser answers with the same bytes
    assert gzip.decompress(first.body) == html.replace(
        b'<HEAD data-x="1">', b'<HEAD data-x="1">' + STYLE_TAG
    )
    assert first.headers.get_all("Content-Length") == [str(len(first.body))]
    assert inner.response.headers.get_all("Content-Length") == [str(len(inner.response.body))]
    assert guard.stats.index_styled == 2
