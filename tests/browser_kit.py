"""Helpers of the real-browser tests of the one page (tests/test_browser.py,
tests/test_lab_browser.py, tests/test_layout_browser.py): open the lab page in a browser
context of its own, read what its 3D client received, drag the gizmo, take pictures.

What a tab's 3D client holds is read off its own WebSocket to the Viser port
(:class:`ViserWire`): viser 1.1.1 sends each window of messages as 16 header bytes (the
msgpack's size, the compressed size), the zstd-compressed msgpack ``{"messages": [...]}``,
then raw binary buffers; each message is a dict with its ``type`` (the Python class name)
and, for scene nodes, its ``name``. So a test sees the scene nodes the server put into
that tab's scene (``/lab/arms/<lane>/...``, ``/lab/target``, ...), as the client does.
"""

from __future__ import annotations

import io
import math
import time
from dataclasses import dataclass, field

import msgspec
import zstandard
from helpers import OUTPUT, ROOT, PageWatch, Scope
from mpclab.app.scene import CAMERA_FOV_DEG, CAMERA_LOOK_AT, CAMERA_POSITION, GIZMO_SCALE

DOCS = ROOT / "docs"
READY_JS = "() => window.__mpclab && window.__mpclab.stateMessages > 0"


# ----------------------------------------------------------------------------- 3D wire
@dataclass
class SceneNode:
    type: str
    props: dict = field(default_factory=dict)
    position: tuple | None = None
    wxyz: tuple | None = None


class ViserWire:
    """The scene a page's 3D client received (nodes by name, removals applied) and the
    messages it sent (gizmo updates), read off its WebSocket to ``viser_port``."""

    def __init__(self, page, viser_port: int):
        self.port = viser_port
        self.urls: list[str] = []
        self.nodes: dict[str, SceneNode] = {}
        self.received: dict[str, int] = {}
        self.sent: dict[str, int] = {}
        self.sent_updates: list[dict] = []  # TransformControlsUpdateMessage, in order
        self._zstd = zstandard.ZstdDecompressor()
        page.on("websocket", self._on_socket)

    def _on_socket(self, ws) -> None:
        if f":{self.port}/" not in ws.url:
            return
        self.urls.append(ws.url)
        ws.on("framereceived", self._received)
        ws.on("framesent", self._sent)

    def _received(self, payload) -> None:
        if isinstance(payload, str) or len(payload) < 16:
            return
        size = int.from_bytes(payload[:8], "little")
        packed = int.from_bytes(payload[8:16], "little")
        inner = self._zstd.decompress(payload[16 : 16 + packed], max_output_size=size)
        for m in msgspec.msgpack.decode(inner).get("messages", ()):
            self._apply(m)

    def _apply(self, m: dict) -> None:
        kind = str(m.get("type"))
        self.received[kind] = self.received.get(kind, 0) + 1
        name = m.get("name")
        if not isinstance(name, str):
            return
        if kind == "RemoveSceneNodeMessage":
            self.nodes.pop(name, None)  # the server sends one removal per descendant
        elif "props" in m:
            self.nodes[name] = SceneNode(kind, dict(m["props"] or {}))
        elif name in self.nodes:
            node = self.nodes[name]
            if kind == "SetPositionMessage":
                node.position = tuple(m["position"])
            elif kind == "SetOrientationMessage":
                node.wxyz = tuple(m["wxyz"])
            elif kind == "SceneNodeUpdateMessage":
                node.props.update(m.get("updates") or {})

    def _sent(self, payload) -> None:
        if isinstance(payload, str):
            return
        try:
            m = msgspec.msgpack.decode(payload)
        except msgspec.DecodeError:
            return
        kind = str(m.get("type")) if isinstance(m, dict) else "?"
        self.sent[kind] = self.sent.get(kind, 0) + 1
        if kind == "TransformControlsUpdateMessage":
            self.sent_updates.append(m)

    def arms(self) -> set[str]:
        """The lanes whose arm is in this tab's scene now (``/lab/arms/<lane>/<kind>``)."""
        return {
            n.split("/")[3]
            for n, node in self.nodes.items()
            if n.startswith("/lab/arms/")
            and n.count("/") == 4
            and node.type == "BatchedMeshesMessage"
        }

    def gizmo(self) -> SceneNode | None:
        return self.nodes.get("/lab/target")


# ----------------------------------------------------------------------------- pages
@dataclass
class Lab:
    """One browser context on the lab page: its page watch, 3D wire, and session."""

    watch: PageWatch
    wire: ViserWire
    context: object
    server: object = None

    @property
    def page(self):
        return self.watch.page

    def stats(self) -> dict:
        return self.watch.stats()

    def scope(self, server=None) -> Scope:
        """The page's session through the API (its id, or its follow token)."""
        s = self.stats()
        return Scope(server or self.server, f"/api/sessions/{s['key']}", {"id": s["sessionId"]})

    def rest(self) -> None:
        """Spare the CPU while this tab is not looked at (two cores run every tab's
        software GL): no live plot redraws (the page's own ``noDraw`` switch) and the 3D
        view moved off screen, where Chromium does not render it; its WebSocket and the
        page's stream go on."""
        self.page.evaluate(
            """() => { window.__mpclab.noDraw = true;
                 document.getElementById('viser').style.transform = 'translateX(-10000px)'; }"""
        )

    def wake(self) -> None:
        self.page.evaluate(
            """() => { window.__mpclab.noDraw = false;
                 document.getElementById('viser').style.transform = ''; }"""
        )
        self.page.wait_for_timeout(600)  # a few frames

    def close(self) -> None:
        self.context.close()


def open_lab(browser, server, path: str = "/", width: int = 1280, height: int = 800) -> Lab:
    """A browser context of its own on ``path``, once the page has its first state."""
    context = browser.new_context(
        viewport={"width": width, "height": height}, accept_downloads=True
    )
    page = context.new_page()
    watch = PageWatch(page)
    wire = ViserWire(page, server.viser_port)
    page.goto(server.base + path, wait_until="load")
    page.wait_for_function(READY_JS, timeout=60000)
    return Lab(watch, wire, context, server)


def wait_view(lab: Lab, timeout_s: float = 90.0, lanes: int = 1) -> None:
    """Until the tab's 3D client has drawn ``lanes`` arms and its gizmo or marker."""
    lab.page.frame_locator("#viser").locator("canvas").first.wait_for(timeout=timeout_s * 1000)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        nodes = lab.wire.nodes
        if len(lab.wire.arms()) >= lanes and (
            "/lab/target" in nodes or "/lab/target_marker" in nodes
        ):
            break
        lab.page.wait_for_timeout(200)
    lab.page.wait_for_timeout(800)  # a few frames in software GL


def wait_until(on, predicate, timeout_s: float = 10.0, period_ms: int = 100) -> bool:
    """Poll ``predicate()`` while a page (``on``, or the page of ``on``) runs: its events
    keep being delivered meanwhile. True when it held within ``timeout_s``."""
    page = getattr(on, "page", on)
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            return False
        page.wait_for_timeout(period_ms)
    return True


def view_box(page) -> dict:
    return page.locator("#viser").bounding_box()


def view_png(page) -> bytes:
    return page.screenshot(clip=view_box(page), timeout=90000)


def image(png: bytes):
    from PIL import Image

    return Image.open(io.BytesIO(png)).convert("RGB")


def save(png: bytes, name: str):
    OUTPUT.mkdir(exist_ok=True)
    path = OUTPUT / f"{name}.png"
    path.write_bytes(png)
    return path


# ----------------------------------------------------------------------------- the camera
def px_per_m(box: dict) -> float:
    """Pixels per metre at the camera's look-at point (vertical field of view)."""
    distance = math.dist(CAMERA_POSITION, CAMERA_LOOK_AT)
    return box["height"] / (2 * distance * math.tan(math.radians(CAMERA_FOV_DEG) / 2))


def gizmo_x_arrow(box: dict) -> tuple[float, float]:
    """Page coordinates of a point on the x arrow of a gizmo at the look-at point (the
    middle of the view; the camera looks along +y, so +x is to the right), near its head."""
    cx, cy = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
    return cx + 0.8 * GIZMO_SCALE * px_per_m(box), cy


def drag(page, x: float, y: float, dx: float, steps: int = 8, held=None) -> None:
    """A person's drag: onto (x, y), press, move right by dx in small steps, release.
    ``held()``: called while the button is still down, after the last move."""
    page.mouse.move(x - 6, y)
    page.wait_for_timeout(150)
    page.mouse.move(x, y)
    page.wait_for_timeout(400)  # the hover picks the arrow
    page.mouse.down()
    page.wait_for_timeout(250)
    for i in range(steps):
        page.mouse.move(x + dx * (i + 1) / steps, y)
        page.wait_for_timeout(60)
    page.wait_for_timeout(200)
    try:
        if held is not None:
            held()
    finally:
        page.mouse.up()


# ----------------------------------------------------------------------------- page geometry
OVERLAPS_JS = """(sel) => {
  const target = document.querySelector(sel);
  const t = target.getBoundingClientRect();
  const out = [];
  for (const e of document.querySelectorAll('body *')) {
    if (e === target || e.contains(target) || target.contains(e)) continue;
    const cs = getComputedStyle(e);
    if (cs.display === 'none' || cs.visibility === 'hidden' || Number(cs.opacity) === 0) continue;
    const r = e.getBoundingClientRect();
    if (r.width < 1 || r.height < 1) continue;
    const w = Math.min(r.right, t.right) - Math.max(r.left, t.left);
    const h = Math.min(r.bottom, t.bottom) - Math.max(r.top, t.top);
    const name = `${e.tagName.toLowerCase()}#${e.id}.${e.className}`;
    if (w > 0.5 && h > 0.5) out.push(`${name} ${w.toFixed(0)}x${h.toFixed(0)}`);
  }
  return out;
}"""

#: viser's own panel, notifications and controls in the 3D client's document: every
#: visible element drawn over its canvas that is not a container of the canvas
VISER_OVERLAYS_JS = """() => {
  const canvas = document.querySelector('canvas');
  if (!canvas) return null;
  const c = canvas.getBoundingClientRect();
  const out = [];
  for (const e of document.querySelectorAll('body *')) {
    if (e === canvas || e.contains(canvas)) continue;
    const cs = getComputedStyle(e);
    if (cs.display === 'none' || cs.visibility === 'hidden' || Number(cs.opacity) === 0) continue;
    const r = e.getBoundingClientRect();
    if (r.width < 2 || r.height < 2) continue;
    const w = Math.min(r.right, c.right) - Math.max(r.left, c.left);
    const h = Math.min(r.bottom, c.bottom) - Math.max(r.top, c.top);
    if (w <= 1 || h <= 1) continue;
    const text = (e.innerText || '').trim().split('\\n')[0].slice(0, 40);
    if (!text && !(e.matches('button, input, [role=button]'))) continue;
    out.push({text, x: r.x, y: r.y, w: r.width, h: r.height});
  }
  return out;
}"""


def viser_frame(page):
    """The 3D client's frame (the #viser iframe)."""
    handle = page.locator("#viser").element_handle()
    return handle.content_frame()


def viser_overlays(page) -> list[dict]:
    """Viser's own UI over its 3D canvas (text or controls), in the iframe's coordinates;
    only the outermost of nested boxes is kept."""
    boxes = viser_frame(page).evaluate(VISER_OVERLAYS_JS) or []
    outer = []
    for b in boxes:
        inside = any(
            o["x"] <= b["x"] + 0.5
            and o["y"] <= b["y"] + 0.5
            and o["x"] + o["w"] >= b["x"] + b["w"] - 0.5
            and o["y"] + o["h"] >= b["y"] + b["h"] - 0.5
            for o in outer
        )
        if not inside:
            outer.append(b)
    return outer


def box_inside(box: dict, width: float, height: float, tol: float = 0.5) -> bool:
    return (
        box["x"] >= -tol
        and box["y"] >= -tol
        and box["x"] + box["width"] <= width + tol
        and box["y"] + box["height"] <= height + tol
    )
