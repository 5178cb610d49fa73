"""The 3D view in Viser: one scene per browser tab, bound to that tab's session.

**Binding.** The page loads Viser's client in an iframe at
``http://HOST:VPORT/?websocket=<urlencoded ws://HOST:VPORT/?session=KEY>``; the client opens
its WebSocket at that URL, query included, and reuses it on every reconnect (viser's
``SearchParamsUtils.ts`` writes the value back into the iframe's URL unescaped, which
parses back to the same string because a key is URL-safe: reloads keep it too). When
viser reports a client connected, :class:`SceneServer` reads KEY off that client's
handshake path, ``server._websock_server._live_connections[client_id].request.path``
(private to viser: pinned ``viser==1.1.1``, checked at start-up and by
tests/test_scene.py), and looks it up in the :class:`~mpclab.app.sessions.SessionManager`:
a session id binds as its *leader* (may drag the target), a follow token as a *follower*
(read-only), no ``session`` parameter binds to the shared default session (leader), and
anything else binds to nothing: the tab sees an empty scene saying its session is gone,
never another session.

**Per-client scenes.** Everything of a session is drawn into ``client.scene`` (client
scoped: no other tab receives it), under ``/lab``; only the ground grid, the lights, the
camera and the theme are the server's. The links are the URDF's visual primitives as
Pinocchio reads them (``pin.buildGeomFromUrdf``: box, cylinder, sphere with their
``meshColor``), one batched mesh per primitive kind and arm, placed by
``pin.updateGeometryPlacements``; plus each arm's tool0 axes (three thin cylinders in that
batch) and trail, the predicted tool
path over the horizon, the soft output bounds and the target: a gizmo for a leader, a
fixed marker for a follower (which has no gizmo to drag). A race (three lanes) draws three
tinted, half-transparent arms; one controller, one opaque arm. A change of lanes (mode
switch) rebuilds that tab's arms. The race's legend is the page's (static/index.html
``#race-legend``, over a corner of the view, in :data:`LANE_COLOURS`): drawn in the scene,
it was cut in a narrow view.

**Drawing.** One thread draws every client at :data:`UPDATE_HZ`, slower when frames get
costly (it rests at least as long as it drew: at most :data:`MAX_DRAW_SHARE` of a core).
Per session and frame it takes one ``session.scene_state()`` and computes the arm poses
once (reused while the joints stay within :data:`STILL_RAD`); per client it sends, inside
``client.atomic()``, only what changed (identity of the shared pose / path objects, the
trail's growing chunk of at most :data:`TRAIL_CHUNK` points), and nothing at all, not even
a wake-up of viser's loop, when nothing did. Quaternions are viser's order (w, x, y, z);
rpy is URDF's (R = Rz(yaw) Ry(pitch) Rx(roll)). Lengths in m, angles in rad.

**Dragging.** A gizmo update from a leader's tab becomes the session's target (every
update is a set-point; position outside ``config.mpc.output_min/max`` or non-finite:
rejected and the gizmo snaps back). Targets are applied in order on one worker thread, off
viser's event loop. While a tab drags, its gizmo is not moved from the session's target for
:data:`DRAG_HOLD_S`, so the gizmo never fights the hand.

The port itself is guarded by :mod:`mpclab.app.viser_guard`.
"""

from __future__ import annotations

import collections
import itertools
import logging
import re
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from urllib.parse import parse_qs, urlsplit

import numpy as np
import pinocchio as pin
import viser.transforms as vtf
from mpclab.core.robot import RobotModel, wrap_angle

from .viser_guard import PageOrigins, ViserGuard, ViserGuardSettings, guarded_viser_server

log = logging.getLogger("mpclab.scene")

#: The fixed initial camera (m, base frame): looking along +y at CAMERA_LOOK_AT, z up, so
#: a gizmo at CAMERA_LOOK_AT sits in the middle of the view with its x arrow pointing right.
CAMERA_POSITION = (0.35, -1.45, 0.45)
CAMERA_LOOK_AT = (0.35, 0.0, 0.35)
CAMERA_UP = (0.0, 0.0, 1.0)
CAMERA_FOV_DEG = 50.0

GIZMO_SCALE = 0.16  # m: length of the gizmo's arrows
UPDATE_HZ = 25.0  # scene frames per second at most (one thread for every client)
MAX_DRAW_SHARE = 0.5  # the drawing thread rests so that it takes at most half a core
TRAIL_POINTS = 400  # tool0 positions kept per trail
TRAIL_CHUNK = 50  # points per trail node: only the newest chunk is re-sent as it grows
TRAIL_STEP_M = 1e-3  # m: a trail point is added once tool0 moved this far
STILL_RAD = 1e-6  # rad: joints within this of the last drawn ones are not redrawn
PATH_TOL_M = 1e-5  # m: a predicted path within this of the last one is not re-sent
DRAG_HOLD_S = 0.3  # s after a tab's last gizmo update during which its gizmo is left alone
TOOL_AXIS_LENGTH = 0.06  # m: tool0's drawn axes
TOOL_AXIS_RADIUS = 0.004  # m
TOOL_AXIS_COLOURS = ((220, 40, 40), (40, 170, 40), (40, 80, 220))  # x, y, z
RACE_OPACITY = 0.45  # opacity of each arm in a race
RACE_TINT = 0.75  # how much of the lane's colour goes into a race arm's links

#: The lanes' colours, as the page draws them (static/lab.js CTRL_COLORS, the race legend's
#: dots in static/style.css).
LANE_COLOURS = {"lmpc": (214, 39, 40), "ampc": (31, 119, 180), "nmpc": (44, 160, 44)}
TRAIL_COLOUR = (30, 110, 220)  # one controller's trail
PATH_COLOUR = (240, 120, 0)  # one controller's predicted path
BOUNDS_COLOUR = (120, 120, 120)

TARGET_NODE = "/lab/target"  # the leader's gizmo
MARKER_NODE = "/lab/target_marker"  # the follower's fixed target frame
GONE_NODE = "/gone"
GONE_TEXT = "This lab session is gone (closed or expired). Reload the page to start a new one."
_KEY = re.compile(r"[A-Za-z0-9_-]{1,64}")  # what secrets.token_urlsafe gives
_CHUNK_IDS = itertools.count(1)


def rpy_to_wxyz(rpy) -> np.ndarray:
    return np.asarray(vtf.SO3.from_rpy_radians(*[float(a) for a in rpy]).wxyz, float)


def wxyz_to_rpy(wxyz) -> np.ndarray:
    r = vtf.SO3(np.asarray(wxyz, float)).as_rpy_radians()
    return np.array([float(r.roll), float(r.pitch), float(r.yaw)])


def _same_pose(a, b, tol: float = 1e-6) -> bool:
    if a is None or b is None:
        return False
    d = np.asarray(a, float) - np.asarray(b, float)
    d[3:] = wrap_angle(d[3:])
    return bool(np.all(np.abs(d) < tol))


def session_key(path: str | None) -> str | None:
    """The ``session`` query parameter of a handshake path: None when there is none, ""
    when it is empty, repeated or malformed (which binds to nothing)."""
    if path is None:
        return ""
    values = parse_qs(urlsplit(path).query, keep_blank_values=True).get("session")
    if values is None:
        return None
    if len(values) != 1 or not _KEY.fullmatch(values[0]):
        return ""
    return values[0]


# --------------------------------------------------------------------------- the arm
def _outward(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Faces of a convex mesh around the origin, wound counter-clockwise seen from outside."""
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    normal = np.cross(b - a, c - a)
    keep = np.linalg.norm(normal, axis=1) > 1e-12
    flip = np.einsum("ij,ij->i", normal, a + b + c) < 0
    faces = np.where(flip[:, None], faces[:, [0, 2, 1]], faces)
    return faces[keep].astype(np.uint32)


def unit_mesh(kind: str, segments: int = 24) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (V, 3) float32, faces (F, 3) uint32) of a unit primitive around the origin:
    box of side 1, cylinder of radius 1 and height 1 along z, sphere of radius 1. Boxes and
    cylinder caps have vertices of their own, so their normals come out flat."""
    verts: list = []
    faces: list = []
    if kind == "box":
        for axis in range(3):
            for sign in (-1.0, 1.0):
                n = np.zeros(3)
                n[axis] = sign
                u = np.zeros(3)
                u[(axis + 1) % 3] = 1.0
                v = np.cross(n, u)
                base = len(verts)
                verts += [
                    0.5 * (n + s * u + t * v) for s, t in ((-1, -1), (1, -1), (1, 1), (-1, 1))
                ]
                faces += [(base, base + 1, base + 2), (base, base + 2, base + 3)]
    elif kind == "cylinder":
        theta = np.linspace(0.0, 2 * np.pi, segments, endpoint=False)
        ring = np.stack([np.cos(theta), np.sin(theta)], axis=1)
        for z in (-0.5, 0.5):  # the side
            verts += [(x, y, z) for x, y in ring]
        for i in range(segments):
            j = (i + 1) % segments
            faces += [(i, j, segments + j), (i, segments + j, segments + i)]
        for z in (-0.5, 0.5):  # the caps
            centre = len(verts)
            verts.append((0.0, 0.0, z))
            verts += [(x, y, z) for x, y in ring]
            faces += [
                (centre, centre + 1 + i, centre + 1 + (i + 1) % segments) for i in range(segments)
            ]
    elif kind == "sphere":
        rows = segments // 2
        for i in range(rows + 1):
            phi = np.pi * i / rows
            for j in range(segments):
                t = 2 * np.pi * j / segments
                verts.append((np.sin(phi) * np.cos(t), np.sin(phi) * np.sin(t), np.cos(phi)))
        for i in range(rows):
            for j in range(segments):
                a, b = i * segments + j, i * segments + (j + 1) % segments
                faces += [(a, b, b + segments), (a, b + segments, a + segments)]
    else:
        raise ValueError(f"unknown primitive {kind!r}")
    vertices = np.asarray(verts, float)
    return vertices.astype(np.float32), _outward(vertices, np.asarray(faces, int))


def _primitive(geometry) -> tuple[str, np.ndarray] | None:
    """(kind, scale of the unit mesh (3,) [m]) of a coal/hppfcl shape; None if not drawn."""
    name = type(geometry).__name__
    if name == "Box":
        return "box", 2.0 * np.asarray(geometry.halfSide, float)
    if name == "Cylinder":
        r = float(geometry.radius)
        return "cylinder", np.array([r, r, 2.0 * float(geometry.halfLength)])
    if name == "Sphere":
        r = float(geometry.radius)
        return "sphere", np.array([r, r, r])
    return None


@dataclass(frozen=True)
class ArmPose:
    """An arm at joints ``q`` (6,) [rad]: per primitive kind the instances' positions (n, 3)
    [m] and orientations (n, 4) (w, x, y, z), and tool0's position and orientation."""

    q: np.ndarray
    positions: dict
    wxyzs: dict
    tool_position: np.ndarray
    tool_wxyz: np.ndarray


class ArmVisuals:
    """The URDF's visual primitives, grouped by kind, and their placements at given joints.

    The cylinder group ends with tool0's three axes (x red, y green, z blue: thin
    cylinders of TOOL_AXIS_LENGTH), so an arm's pose is one update per primitive kind."""

    def __init__(self, model: RobotModel):
        self.model = model
        self.geometry = pin.buildGeomFromUrdf(
            model.model, str(model.urdf_path), pin.GeometryType.VISUAL
        )
        self._data = model.model.createData()
        self._gdata = self.geometry.createData()
        n_geoms = len(self.geometry.geometryObjects)
        groups: dict[str, list] = collections.defaultdict(list)
        for i, obj in enumerate(self.geometry.geometryObjects):
            prim = _primitive(obj.geometry)
            if prim is None:
                log.warning("visual %s (%s) is not drawn", obj.name, type(obj.geometry).__name__)
                continue
            kind, scale = prim
            rgb = np.round(255 * np.clip(np.asarray(obj.meshColor, float)[:3], 0, 1))
            groups[kind].append((i, scale, rgb, obj.name))
        self.n_links = {k: len(v) for k, v in groups.items()}  # URDF visuals first in each kind
        # tool0's axes: a cylinder along z, turned onto x / y / z, half its length out
        half = TOOL_AXIS_LENGTH / 2
        self._axis_offsets = [
            pin.SE3(pin.rpy.rpyToMatrix(0.0, np.pi / 2, 0.0), np.array([half, 0.0, 0.0])),
            pin.SE3(pin.rpy.rpyToMatrix(-np.pi / 2, 0.0, 0.0), np.array([0.0, half, 0.0])),
            pin.SE3(np.eye(3), np.array([0.0, 0.0, half])),
        ]
        axis_scale = np.array([TOOL_AXIS_RADIUS, TOOL_AXIS_RADIUS, TOOL_AXIS_LENGTH])
        for j, (axis, rgb) in enumerate(zip("xyz", TOOL_AXIS_COLOURS, strict=True)):
            groups["cylinder"].append((n_geoms + j, axis_scale, np.array(rgb), f"tool0_{axis}"))
        self.kinds = tuple(k for k in ("box", "cylinder", "sphere") if groups.get(k))
        self.n_links.setdefault("cylinder", 0)
        self.index = {k: np.array([g[0] for g in groups[k]]) for k in self.kinds}
        self.scales = {k: np.array([g[1] for g in groups[k]], np.float32) for k in self.kinds}
        self.colours = {k: np.array([g[2] for g in groups[k]], np.uint8) for k in self.kinds}
        self.names = {k: tuple(g[3] for g in groups[k]) for k in self.kinds}
        self.meshes = {k: unit_mesh(k) for k in self.kinds}

    def tinted(self, kind: str, colour) -> np.ndarray:
        """The colours of ``kind`` with the links blended towards a lane's colour (n, 3) uint8
        (tool0's axes keep theirs)."""
        out = self.colours[kind].copy()
        n = self.n_links[kind]
        mixed = (1 - RACE_TINT) * out[:n].astype(float) + RACE_TINT * np.asarray(colour, float)
        out[:n] = np.round(mixed).astype(np.uint8)
        return out

    def pose(self, q) -> ArmPose:
        m, d = self.model.model, self._data
        q = np.array(q, float)
        pin.forwardKinematics(m, d, q)
        pin.updateGeometryPlacements(m, d, self.geometry, self._gdata)
        tool = pin.updateFramePlacement(m, d, self.model.tool_frame_id)
        placements = [*self._gdata.oMg, *(tool * offset for offset in self._axis_offsets)]
        xyzquat = np.array([pin.SE3ToXYZQUAT(M) for M in placements])  # x y z qx qy qz qw
        positions = xyzquat[:, :3].astype(np.float32)
        wxyzs = xyzquat[:, [6, 3, 4, 5]].astype(np.float32)
        t = pin.SE3ToXYZQUAT(tool)
        return ArmPose(
            q=q,
            positions={k: positions[self.index[k]] for k in self.kinds},
            wxyzs={k: wxyzs[self.index[k]] for k in self.kinds},
            tool_position=np.array(t[:3]),
            tool_wxyz=np.array(t[[6, 3, 4, 5]]),
        )


# --------------------------------------------------------------------------- per session
@dataclass
class _Chunk:
    id: int
    points: np.ndarray  # (TRAIL_CHUNK, 3) float32
    n: int = 0

    def segments(self) -> np.ndarray:
        p = self.points[: self.n]
        return np.stack([p[:-1], p[1:]], axis=1)


class Trail:
    """A lane's tool0 trail: at most TRAIL_POINTS positions [m], in chunks of TRAIL_CHUNK
    (each chunk starts at the previous one's last point, so the line has no gap)."""

    def __init__(self):
        self.chunks: collections.deque[_Chunk] = collections.deque()
        self.last: np.ndarray | None = None

    def add(self, p) -> bool:
        p = np.asarray(p, np.float32)
        if self.last is not None and np.linalg.norm(p - self.last) < TRAIL_STEP_M:
            return False
        if not self.chunks or self.chunks[-1].n == TRAIL_CHUNK:
            chunk = _Chunk(next(_CHUNK_IDS), np.empty((TRAIL_CHUNK, 3), np.float32))
            if self.last is not None:
                chunk.points[0] = self.last
                chunk.n = 1
            self.chunks.append(chunk)
            while len(self.chunks) > TRAIL_POINTS // TRAIL_CHUNK:
                self.chunks.popleft()
        chunk = self.chunks[-1]
        chunk.points[chunk.n] = p
        chunk.n += 1
        self.last = p
        return True

    def state(self) -> tuple:
        """Changes whenever a point is added or a chunk dropped."""
        if not self.chunks:
            return ()
        return (self.chunks[0].id, self.chunks[-1].id, self.chunks[-1].n)

    def points(self) -> np.ndarray:
        """Every position of the trail, oldest first (n, 3)."""
        parts = [c.points[(1 if i else 0) : c.n] for i, c in enumerate(self.chunks)]
        return np.concatenate(parts) if parts else np.zeros((0, 3), np.float32)


@dataclass
class _LaneFrame:
    pose: ArmPose
    path: np.ndarray | None  # (k, 2, 3) float32 segments from tool0 along the prediction


@dataclass
class _SessionCache:
    """What the drawing thread keeps of a session between frames (only it touches this)."""

    epoch: int = -1
    lanes: tuple = ()
    poses: dict = field(default_factory=dict)
    paths: dict = field(default_factory=dict)
    trails: dict = field(default_factory=dict)
    target: np.ndarray | None = None
    bounds: tuple | None = None


@dataclass
class _SessionFrame:
    lanes: tuple
    mode: str
    target: np.ndarray
    bounds: tuple  # ((3,) low, (3,) high) [m]
    lane: dict
    trails: dict


# --------------------------------------------------------------------------- per client
class _ClientView:
    """One connected Viser client: its binding and the nodes drawn into its scene."""

    def __init__(self, client, key: str | None):
        self.client = client
        self.client_id = client.client_id
        self.key = key
        self.bound = False
        self.session = None
        self.role: str | None = None  # "leader", "follower", or None (bound to nothing)
        self.built: tuple | None = None  # the lanes drawn, or ("gone",)
        self.closed = False
        self.nodes: dict[str, object] = {}
        self.arms: dict[str, dict] = {}
        self.paths: dict[str, object] = {}
        self.trail_nodes: dict[str, dict] = {}
        self.sent_pose: dict = {}
        self.sent_path: dict = {}
        self.sent_trail: dict = {}
        self.sent_bounds = None
        self.sent_visibility: dict | None = None
        self.gizmo = None
        self.marker = None
        self.placed_target: np.ndarray | None = None
        self.snap = False
        self.last_drag_s = -1e9
        self.last_applied: np.ndarray | None = None
        self.gizmo_updates = 0  # gizmo messages received (start, update, end)
        self.drags = 0  # drag gestures started
        self.set_points = 0  # targets given to the session
        self.rejected = 0  # updates refused (out of bounds, not a leader)

    def reset_nodes(self) -> None:
        self.nodes.clear()
        self.arms.clear()
        self.paths.clear()
        self.trail_nodes.clear()
        self.sent_pose.clear()
        self.sent_path.clear()
        self.sent_trail.clear()
        self.sent_bounds = None
        self.sent_visibility = None
        self.gizmo = None
        self.marker = None
        self.placed_target = None

    def describe(self) -> dict:
        return {
            "client_id": self.client_id,
            "session": self.session.id if self.session is not None else None,
            "role": self.role,
            "bound": self.bound,
            "lanes": list(self.built) if self.built and self.built != ("gone",) else [],
            "gizmo_updates": self.gizmo_updates,
            "drags": self.drags,
            "set_points": self.set_points,
            "rejected": self.rejected,
        }


DEFAULT_VISIBILITY = {"bounds": True, "trail": True, "prediction": True}


# --------------------------------------------------------------------------- the server
class SceneServer:
    """The Viser server (guarded) and one scene per connected client, drawn by one thread.

    ``allowed_page_origins``: the dashboard page's origins (a set, or a callable returning
    one), which may embed the 3D client. ``settings``: the guard's limits. ``autostart``
    False: no drawing thread (tests call :meth:`draw_once`).
    """

    def __init__(
        self,
        manager,
        host: str,
        port: int,
        *,
        allowed_page_origins: PageOrigins,
        settings: ViserGuardSettings | None = None,
        autostart: bool = True,
    ):
        self.manager = manager
        self.guard = ViserGuard(host, allowed_page_origins, settings)
        self.server = guarded_viser_server(
            self.guard, host=host, port=port, label="MPC Lab", verbose=False
        )
        try:
            self._live_connections = getattr(self.server._websock_server, "_live_connections", None)
            if not isinstance(self._live_connections, dict):
                raise RuntimeError(
                    "viser keeps no _live_connections: the session binding needs review "
                    "(pinned: viser==1.1.1)"
                )
            self.visuals = ArmVisuals(manager.model)
        except BaseException:
            self.server.stop()
            raise
        self._views: dict[int, _ClientView] = {}
        self._views_lock = threading.Lock()
        self._visibility: dict[str, dict] = {}
        self._visibility_lock = threading.Lock()
        self._caches: dict[str, _SessionCache] = {}
        self._draw_lock = threading.Lock()
        self._targets = ThreadPoolExecutor(max_workers=1, thread_name_prefix="mpclab-gizmo")
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.frames = 0  # frames drawn
        self.last_frame_s = 0.0  # wall time of the latest frame
        self.busy_s = 0.0  # wall time spent drawing
        self.rate_hz = UPDATE_HZ  # frames per second the thread achieves (smoothed)
        self._setup_server_scene()
        self.server.on_client_connect(self._on_connect)
        self.server.on_client_disconnect(self._on_disconnect)
        if autostart:
            self.start()

    # ------------------------------------------------------------------ lifecycle
    @property
    def port(self) -> int:
        """The port Viser is bound to (viser moves on to the next free one if asked for a
        taken port)."""
        return self.server.get_port()

    def start(self) -> None:
        if self._thread is not None:
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="mpclab-scene", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
            self._thread = None
        self._targets.shutdown(wait=False, cancel_futures=True)
        self.server.stop()

    def _setup_server_scene(self) -> None:
        s = self.server
        cam = s.initial_camera
        cam.position = CAMERA_POSITION
        cam.look_at = CAMERA_LOOK_AT
        cam.up = CAMERA_UP
        cam.fov = float(np.radians(CAMERA_FOV_DEG))
        s.gui.configure_theme(show_logo=False, show_share_button=False)
        # the controls live in the page, not in viser's panel: the embedded client does not
        # draw it (viser_guard.EMBED_STYLE; minimize() alone does not hold in a narrow view)
        s.gui.main_panel.minimize()
        sc = s.scene
        sc.set_up_direction("+z")
        sc.configure_default_lights(enabled=True, cast_shadow=False)  # cheaper in software GL
        sc.add_grid(
            "/ground",
            width=1.6,
            height=1.6,
            cell_size=0.1,
            section_size=0.5,
            plane="xy",
            position=(0.2, 0.0, 0.0),
            shadow_opacity=0.0,
        )

    # ------------------------------------------------------------------ clients
    async def _on_connect(self, client) -> None:
        """On viser's event loop: read the client's key off its handshake path."""
        conn = self._live_connections.get(client.client_id)
        request = getattr(conn, "request", None)
        key = session_key(getattr(request, "path", None))
        view = _ClientView(client, key)
        with self._views_lock:
            self._views[client.client_id] = view

    async def _on_disconnect(self, client) -> None:
        with self._views_lock:
            view = self._views.pop(client.client_id, None)
        if view is not None:
            view.closed = True

    def _bind(self, view: _ClientView) -> None:
        view.bound = True
        if view.key is None:
            view.session, view.role = self.manager.default_session(), "leader"
            return
        try:
            if not view.key:
                raise KeyError(view.key)
            view.session, view.role = self.manager.lookup(view.key)
        except KeyError:
            view.session, view.role = None, None

    def _views_now(self) -> list[_ClientView]:
        with self._views_lock:
            return list(self._views.values())

    def clients(self, session_id: str | None = None) -> int:
        """Connected Viser clients (of one session, if given)."""
        views = self._views_now()
        if session_id is None:
            return len(views)
        return sum(1 for v in views if v.session is not None and v.session.id == session_id)

    def bindings(self) -> dict[int, dict]:
        """client id -> its binding (session id or None, role, lanes drawn, gizmo counts)."""
        return {v.client_id: v.describe() for v in self._views_now()}

    def client_nodes(self, client_id: int) -> set[str]:
        """Names of the nodes drawn into one client's scene (empty if unknown)."""
        with self._views_lock:
            view = self._views.get(client_id)
        if view is None:
            return set()
        names = set(view.nodes)
        for nodes in view.trail_nodes.values():
            names.update(h.name for h, _ in nodes.values())
        return names

    def stats(self) -> dict:
        return {
            "clients": self.clients(),
            "frames": self.frames,
            "last_frame_s": self.last_frame_s,
            "busy_s": self.busy_s,
            "update_hz": UPDATE_HZ,
            "rate_hz": self.rate_hz,
            "guard": self.guard.snapshot(),
        }

    # ------------------------------------------------------------------ visibility
    def set_visibility(
        self,
        session_id: str,
        bounds: bool | None = None,
        trail: bool | None = None,
        prediction: bool | None = None,
    ) -> dict:
        """Show or hide a session's soft bounds box, trails and predicted paths (in every
        tab of that session, from the next frame on)."""
        with self._visibility_lock:
            current = dict(self._visibility.get(session_id, DEFAULT_VISIBILITY))
            for name, value in (("bounds", bounds), ("trail", trail), ("prediction", prediction)):
                if value is not None:
                    current[name] = bool(value)
            self._visibility[session_id] = current
        return dict(current)

    def visibility(self, session_id: str) -> dict:
        """{"bounds", "trail", "prediction"}: what that session's tabs show."""
        with self._visibility_lock:
            return dict(self._visibility.get(session_id, DEFAULT_VISIBILITY))

    # ------------------------------------------------------------------ gizmo
    def _gizmo_callback(self, view: _ClientView):
        async def moved(event) -> None:  # on viser's event loop, in message order
            view.gizmo_updates += 1
            if event.phase == "start":
                view.drags += 1
            view.last_drag_s = time.monotonic()
            if event.phase != "end":
                # one set-point per gesture, at its release: the arm keeps the old target
                # while the gizmo is dragged, so the move (and its metrics: step, rise,
                # overshoot) starts at the drag's end, from rest, on the axes that changed
                return
            handle = event.target
            wxyz = np.asarray(handle.wxyz, float)
            norm = float(np.linalg.norm(wxyz))
            if np.isfinite(norm) and norm > 1e-9:
                rpy = wxyz_to_rpy(wxyz / norm)
            else:
                rpy = np.full(3, np.nan)  # rejected below
            pose = np.concatenate([np.asarray(handle.position, float), rpy])
            try:
                self._targets.submit(self._apply_target, view, pose)
            except RuntimeError:  # shutting down
                pass

        return moved

    def _apply_target(self, view: _ClientView, pose: np.ndarray) -> None:
        """A gizmo pose (6,) [m, rad] from ``view``'s tab: the session's new target if the
        tab leads it and the position lies inside the soft output bounds."""
        try:
            session = view.session
            if view.role != "leader" or session is None:
                view.rejected += 1
                view.snap = True
                return
            if view.last_applied is not None and _same_pose(pose, view.last_applied, 1e-9):
                return  # the drag's end at the pose of its last update
            mpc = session.config.mpc
            lo, hi = np.asarray(mpc.output_min, float)[:3], np.asarray(mpc.output_max, float)[:3]
            if not np.all(np.isfinite(pose)) or np.any(pose[:3] < lo) or np.any(pose[:3] > hi):
                view.rejected += 1
                view.snap = True
                return
            session.set_target(pose)
            view.last_applied = pose
            view.placed_target = pose
            view.set_points += 1
        except Exception:  # a bad pose must not stop the worker
            log.exception("target from gizmo failed")
            view.snap = True

    # ------------------------------------------------------------------ drawing
    def _run(self) -> None:
        period = 1.0 / UPDATE_HZ
        next_due = time.perf_counter()
        last = None
        while not self._stop.is_set():
            start = time.perf_counter()
            try:
                self.draw_once()
            except Exception:  # keep drawing: log and go on
                log.exception("scene frame failed")
            now = time.perf_counter()
            if last is not None:  # frames per second, smoothed over about a second
                self.rate_hz += 0.05 * (1.0 / max(start - last, 1e-6) - self.rate_hz)
            last = start
            next_due += period
            if next_due < now:  # late: no burst of catch-up frames
                next_due = now
            # at most MAX_DRAW_SHARE of a core: costly frames lower the rate, not the loop's
            next_due = max(next_due, now + (now - start) * (1.0 / MAX_DRAW_SHARE - 1.0))
            self._stop.wait(next_due - now)

    def draw_once(self) -> None:
        """One frame of every client (the drawing thread calls it; so may tests)."""
        with self._draw_lock:
            t0 = time.perf_counter()
            views = [v for v in self._views_now() if not v.closed]
            for view in views:
                if not view.bound:
                    try:
                        self._bind(view)
                    except Exception:
                        log.exception("binding of client %s failed", view.client_id)
            live = {s.id for s in self.manager.sessions()}
            groups: dict[str, list[_ClientView]] = collections.defaultdict(list)
            for view in views:
                try:
                    if view.session is not None and view.session.id not in live:
                        view.session, view.role = None, None
                    if view.session is None:
                        if view.built != ("gone",):
                            self._build_gone(view)
                        continue
                    groups[view.session.id].append(view)
                except Exception:
                    log.exception("scene of client %s failed", view.client_id)
            for sid, members in groups.items():
                frame = self._session_frame(members[0].session)
                visibility = self.visibility(sid)
                for view in members:
                    if view.closed:
                        continue
                    try:
                        self._draw(view, frame, visibility)
                    except Exception:
                        log.exception("scene of client %s failed", view.client_id)
            for sid in [s for s in self._caches if s not in groups]:
                del self._caches[sid]  # no tab shows it: drop its trails
            with self._visibility_lock:
                for sid in [s for s in self._visibility if s not in live]:
                    del self._visibility[sid]
            self.frames += 1
            self.last_frame_s = time.perf_counter() - t0
            self.busy_s += self.last_frame_s

    def _session_frame(self, session) -> _SessionFrame:
        state = session.scene_state()
        cache = self._caches.get(session.id)
        lanes = tuple(state["lanes"])
        if cache is None or cache.epoch != state["epoch"] or cache.lanes != lanes:
            cache = _SessionCache(epoch=state["epoch"], lanes=lanes)
            cache.trails = {name: Trail() for name in lanes}
            self._caches[session.id] = cache
        out = {}
        for name, lane in state["lanes"].items():
            q = np.asarray(lane["q"], float)
            pose = cache.poses.get(name)
            if pose is None or np.max(np.abs(q - pose.q)) > STILL_RAD:
                pose = self.visuals.pose(q)
                cache.poses[name] = pose
                cache.trails[name].add(pose.tool_position)
            path = cache.paths.get(name)
            predicted = lane["predicted"]
            if predicted is not None and len(predicted):
                points = np.vstack([pose.tool_position, np.asarray(predicted, float)[:, :3]])
                segments = np.stack([points[:-1], points[1:]], axis=1).astype(np.float32)
                if path is None or path.shape != segments.shape:
                    path = segments
                elif np.max(np.abs(path - segments)) > PATH_TOL_M:
                    path = segments
                cache.paths[name] = path
            out[name] = _LaneFrame(pose, path)
        target = np.asarray(state["target"], float)
        if cache.target is None or not _same_pose(target, cache.target, 1e-9):
            cache.target = target
        lo = tuple(float(v) for v in np.asarray(state["output_min"])[:3])
        hi = tuple(float(v) for v in np.asarray(state["output_max"])[:3])
        cache.bounds = (lo, hi)
        return _SessionFrame(lanes, state["mode"], cache.target, cache.bounds, out, cache.trails)

    # ------------------------------------------------------------------ building
    def _clear(self, view: _ClientView) -> None:
        sc = view.client.scene
        for name in ("/lab", GONE_NODE):
            if sc.get_handle_by_name(name) is not None:
                sc.remove_by_name(name)
        view.reset_nodes()

    def _build_gone(self, view: _ClientView) -> None:
        with view.client.atomic():
            self._clear(view)
            view.nodes[GONE_NODE] = view.client.scene.add_label(
                GONE_NODE,
                GONE_TEXT,
                position=CAMERA_LOOK_AT,
                anchor="center-center",
                font_screen_scale=1.2,
            )
        view.built = ("gone",)

    def _build(self, view: _ClientView, frame: _SessionFrame, visibility: dict) -> None:
        sc = view.client.scene
        self._clear(view)
        race = len(frame.lanes) > 1
        nodes = view.nodes
        nodes["/lab"] = sc.add_frame("/lab", show_axes=False)
        for name in ("trail", "prediction"):
            nodes[f"/lab/{name}"] = sc.add_frame(
                f"/lab/{name}", show_axes=False, visible=visibility[name]
            )
        visuals = self.visuals
        for lane in frame.lanes:
            lf = frame.lane[lane]
            colour = LANE_COLOURS.get(lane, TRAIL_COLOUR)
            batches = {}
            for kind in visuals.kinds:
                vertices, faces = visuals.meshes[kind]
                name = f"/lab/arms/{lane}/{kind}"
                batches[kind] = nodes[name] = sc.add_batched_meshes_simple(
                    name,
                    vertices,
                    faces,
                    batched_wxyzs=lf.pose.wxyzs[kind],
                    batched_positions=lf.pose.positions[kind],
                    batched_scales=visuals.scales[kind],
                    batched_colors=(
                        visuals.tinted(kind, colour) if race else visuals.colours[kind]
                    ),
                    opacity=RACE_OPACITY if race else None,
                    lod="off",
                    flat_shading=kind == "box",
                    cast_shadow=False,
                    receive_shadow=False,
                )
            view.arms[lane] = batches
            view.sent_pose[lane] = lf.pose
            name = f"/lab/prediction/{lane}"
            tip = lf.pose.tool_position.astype(np.float32)
            view.paths[lane] = nodes[name] = sc.add_line_segments(
                name,
                points=lf.path if lf.path is not None else np.stack([[tip, tip]]),
                colors=colour if race else PATH_COLOUR,
                thickness=5.0 if race else 6.0,
                thickness_units="screen",
            )
            view.sent_path[lane] = lf.path
            view.trail_nodes[lane] = {}
        lo, hi = (np.asarray(v) for v in frame.bounds)
        nodes["/lab/bounds"] = sc.add_box(
            "/lab/bounds",
            color=BOUNDS_COLOUR,
            dimensions=tuple(float(v) for v in hi - lo),
            position=tuple(float(v) for v in (hi + lo) / 2),
            wireframe=True,
            opacity=0.6,
            cast_shadow=False,
            receive_shadow=False,
            visible=visibility["bounds"],
        )
        view.sent_bounds = frame.bounds
        target = frame.target
        if view.role == "leader":
            view.gizmo = nodes[TARGET_NODE] = sc.add_transform_controls(
                TARGET_NODE,
                scale=GIZMO_SCALE,
                line_width=3.0,
                depth_test=False,
                position=tuple(float(v) for v in target[:3]),
                wxyz=rpy_to_wxyz(target[3:]),
            )
            view.gizmo.on_update(self._gizmo_callback(view))
        else:
            view.marker = nodes[MARKER_NODE] = sc.add_frame(
                MARKER_NODE,
                axes_length=0.6 * GIZMO_SCALE,
                axes_radius=0.006,
                position=tuple(float(v) for v in target[:3]),
                wxyz=rpy_to_wxyz(target[3:]),
            )
        view.placed_target = target
        view.sent_visibility = dict(visibility)
        view.built = frame.lanes

    # ------------------------------------------------------------------ one client
    def _draw(self, view: _ClientView, frame: _SessionFrame, visibility: dict) -> None:
        if not self._pending(view, frame, visibility):
            return  # nothing changed: no message, no wake-up of viser's loop
        with view.client.atomic():
            if view.built != frame.lanes:
                self._build(view, frame, visibility)
            if view.sent_visibility != visibility:
                for name in ("trail", "prediction"):
                    view.nodes[f"/lab/{name}"].visible = visibility[name]
                view.nodes["/lab/bounds"].visible = visibility["bounds"]
                view.sent_visibility = dict(visibility)
            race = len(frame.lanes) > 1
            for lane in frame.lanes:
                lf = frame.lane[lane]
                if view.sent_pose.get(lane) is not lf.pose:
                    for kind, batch in view.arms[lane].items():
                        batch.batched_positions = lf.pose.positions[kind]
                        batch.batched_wxyzs = lf.pose.wxyzs[kind]
                    view.sent_pose[lane] = lf.pose
                if visibility["prediction"] and lf.path is not None:
                    if view.sent_path.get(lane) is not lf.path:
                        view.paths[lane].points = lf.path
                        view.sent_path[lane] = lf.path
                trail = frame.trails[lane]
                if visibility["trail"] and view.sent_trail.get(lane) != trail.state():
                    colour = LANE_COLOURS.get(lane, TRAIL_COLOUR) if race else TRAIL_COLOUR
                    self._sync_trail(view, lane, trail, colour)
                    view.sent_trail[lane] = trail.state()
            if visibility["bounds"] and view.sent_bounds != frame.bounds:
                lo, hi = (np.asarray(v) for v in frame.bounds)
                box = view.nodes["/lab/bounds"]
                box.dimensions = tuple(float(v) for v in hi - lo)
                box.position = tuple(float(v) for v in (hi + lo) / 2)
                view.sent_bounds = frame.bounds
            if self._target_due(view, frame.target):
                self._place_target(view, frame.target)

    def _pending(self, view: _ClientView, frame: _SessionFrame, visibility: dict) -> bool:
        """Whether ``_draw`` has anything to send to this client (cheap: identities)."""
        if view.built != frame.lanes or view.sent_visibility != visibility:
            return True
        for lane in frame.lanes:
            lf = frame.lane[lane]
            if view.sent_pose.get(lane) is not lf.pose:
                return True
            if visibility["prediction"] and lf.path is not None:
                if view.sent_path.get(lane) is not lf.path:
                    return True
            if visibility["trail"] and view.sent_trail.get(lane) != frame.trails[lane].state():
                return True
        if visibility["bounds"] and view.sent_bounds != frame.bounds:
            return True
        return self._target_due(view, frame.target)

    def _sync_trail(self, view: _ClientView, lane: str, trail: Trail, colour) -> None:
        have = view.trail_nodes[lane]
        ids = {c.id for c in trail.chunks}
        for cid in [c for c in have if c not in ids]:
            handle, _ = have.pop(cid)
            handle.remove()
        for chunk in trail.chunks:
            if chunk.n < 2:
                continue
            entry = have.get(chunk.id)
            if entry is None:
                handle = view.client.scene.add_line_segments(
                    f"/lab/trail/{lane}/{chunk.id}",
                    points=chunk.segments(),
                    colors=colour,
                    thickness=3.0,
                    thickness_units="screen",
                )
                have[chunk.id] = [handle, chunk.n]
            elif entry[1] != chunk.n:
                entry[0].points = chunk.segments()
                entry[1] = chunk.n

    def _target_due(self, view: _ClientView, target: np.ndarray) -> bool:
        """Whether the gizmo (or marker) must be put at the session's target now: it snaps
        back after a refused drag, and follows a target set elsewhere unless this tab is
        dragging."""
        if view.snap:
            return True
        if view.placed_target is target:
            return False
        if _same_pose(target, view.placed_target):
            view.placed_target = target  # the same pose: compare by identity from now on
            return False
        if view.gizmo is not None:
            return time.monotonic() - view.last_drag_s >= DRAG_HOLD_S
        return view.marker is not None

    def _place_target(self, view: _ClientView, target: np.ndarray) -> None:
        node = view.gizmo if view.gizmo is not None else view.marker
        if node is not None:
            node.position = tuple(float(v) for v in target[:3])
            node.wxyz = rpy_to_wxyz(target[3:])
        view.placed_target = target
        view.snap = False
