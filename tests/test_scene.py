"""The per-client 3D scenes (mpclab.app.scene) on a real Viser server on loopback, with real
WebSocket clients that speak viser's protocol (msgpack messages, the viser-v<version>
subprotocol, a camera message to count as connected) and a real SessionManager.

The sessions are stepped by the tests (the manager's scheduler is not started) and the
scene is drawn by ``draw_once`` (no drawing thread), so every frame is deterministic.
"""

from __future__ import annotations

import itertools
import threading
import time
import xml.etree.ElementTree as ET

import msgspec
import numpy as np
import pinocchio as pin
import pytest
import viser
import zstandard
from mpclab.app.scene import (
    GONE_NODE,
    MARKER_NODE,
    TARGET_NODE,
    TRAIL_CHUNK,
    TRAIL_POINTS,
    ArmVisuals,
    SceneServer,
    Trail,
    rpy_to_wxyz,
    session_key,
    unit_mesh,
    wxyz_to_rpy,
)
from mpclab.app.sessions import SessionManager
from mpclab.core.robot import default_model, urdf_path
from viser import _messages as vm
from websockets.sync.client import connect

TIMEOUT_S = 5.0


def wait_for(predicate, timeout: float = TIMEOUT_S, what: str = "condition"):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        value = predicate()
        if value:
            return value
        time.sleep(0.01)
    raise AssertionError(f"timed out waiting for {what}")


def decode(data: bytes) -> list[dict]:
    """The messages of one server -> client frame (viser's wire format: inner size, compressed
    size, zstd-compressed msgpack, then raw binary buffers, which are not needed here)."""
    inner = int.from_bytes(data[:8], "little")
    size = int.from_bytes(data[8:16], "little")
    raw = zstandard.ZstdDecompressor().decompress(data[16 : 16 + size], max_output_size=inner)
    return list(msgspec.msgpack.decode(raw)["messages"])


class FakeViserClient:
    """A Viser client as the browser's is, minus the drawing: it opens the WebSocket at
    ``url`` with viser's subprotocol, reports a camera (viser counts a client as connected
    from its first camera message) and keeps every message it receives."""

    def __init__(self, url: str):
        self.url = url
        self.ws = connect(
            url, subprotocols=[f"viser-v{viser.__version__}"], max_size=None, open_timeout=5
        )
        self.messages: list[dict] = []
        self._lock = threading.Lock()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()
        self.send(
            vm.ViewerCameraMessage(
                wxyz=(1.0, 0.0, 0.0, 0.0),
                position=(0.35, -1.45, 0.45),
                fov=0.87,
                near=0.01,
                far=100.0,
                image_height=480,
                image_width=640,
                look_at=(0.35, 0.0, 0.35),
                up_direction=(0.0, 0.0, 1.0),
            )
        )

    def _read(self) -> None:
        try:
            for data in self.ws:
                batch = decode(data)
                with self._lock:
                    self.messages.extend(batch)
        except Exception:
            pass

    def send(self, message) -> None:
        self.ws.send(msgspec.msgpack.encode(message.as_serializable_dict()))

    def received(self, kind: str | None = None, name: str | None = None) -> list[dict]:
        with self._lock:
            return [
                m
                for m in self.messages
                if (kind is None or m["type"] == kind) and (name is None or m.get("name") == name)
            ]

    def drag(self, position, rpy, owner: str, release: bool = True) -> None:
        """What the browser sends for a drag of the gizmo to a pose: grab, one update, and
        (``release``) let go."""
        self.send(vm.TransformControlsDragStartMessage(name=TARGET_NODE, owner=owner))
        self.move(position, rpy, owner)
        if release:
            self.release(owner)

    def move(self, position, rpy, owner: str) -> None:
        """One pose update while the gizmo is held."""
        self.send(
            vm.TransformControlsUpdateMessage(
                name=TARGET_NODE,
                wxyz=tuple(float(v) for v in rpy_to_wxyz(rpy)),
                position=tuple(float(v) for v in position),
                owner=owner,
            )
        )

    def release(self, owner: str) -> None:
        self.send(vm.TransformControlsDragEndMessage(name=TARGET_NODE, owner=owner))

    def close(self) -> None:
        self.ws.close()


@pytest.fixture(scope="module")
def manager():
    m = SessionManager(max_sessions=64, max_per_client=64, loop_budget=0)  # seats, not time
    yield m
    m.stop()


@pytest.fixture(scope="module")
def scene(manager):
    s = SceneServer(
        manager, "127.0.0.1", 0, allowed_page_origins={"http://127.0.0.1:1"}, autostart=False
    )
    yield s
    s.stop()


@pytest.fixture
def connect_client(scene):
    opened: list[FakeViserClient] = []

    def open_client(key: str | None) -> tuple[FakeViserClient, int]:
        before = set(scene.bindings())
        query = "" if key is None else f"?session={key}"
        client = FakeViserClient(f"ws://127.0.0.1:{scene.port}/{query}")
        opened.append(client)
        new = wait_for(lambda: set(scene.bindings()) - before, what="the client's binding")
        (client_id,) = new
        scene.draw_once()
        return client, client_id

    yield open_client
    for client in opened:
        client.close()
    wait_for(lambda: not scene.bindings(), what="clients gone")


def handle(scene, client_id: int, name: str):
    return scene.server.get_clients()[client_id].scene.get_handle_by_name(name)


def arm_nodes(scene, client_id: int) -> dict[str, set[str]]:
    """lane -> node names of that lane's arm in one client's scene."""
    out: dict[str, set[str]] = {}
    for name in scene.client_nodes(client_id):
        parts = name.split("/")
        if len(parts) == 5 and parts[2] == "arms":
            out.setdefault(parts[3], set()).add(parts[4])
    return out


# --------------------------------------------------------------------------- pure pieces
def _old_parse_visuals(urdf) -> dict[str, list[dict]]:
    """The hand-written URDF visual parser scene.py had before (the oracle)."""
    root = ET.parse(urdf).getroot()
    materials = {
        m.get("name"): [float(v) for v in m.find("color").get("rgba").split()]
        for m in root.findall("material")
        if m.find("color") is not None
    }
    out = {}
    for link in root.findall("link"):
        items = []
        for vis in link.findall("visual"):
            origin = vis.find("origin")
            xyz = [
                float(v)
                for v in (origin.get("xyz", "0 0 0") if origin is not None else "0 0 0").split()
            ]
            rpy = [
                float(v)
                for v in (origin.get("rpy", "0 0 0") if origin is not None else "0 0 0").split()
            ]
            geom = vis.find("geometry")[0]
            mat = vis.find("material")
            rgba = materials.get(mat.get("name"), [0.8, 0.8, 0.8, 1]) if mat is not None else None
            if mat is not None and mat.find("color") is not None:
                rgba = [float(v) for v in mat.find("color").get("rgba").split()]
            item = {
                "kind": geom.tag,
                "xyz": xyz,
                "rpy": rpy,
                "rgb": [round(255 * v) for v in rgba[:3]],
            }
            if geom.tag == "box":
                item["size"] = [float(v) for v in geom.get("size").split()]
            elif geom.tag == "cylinder":
                item["size"] = [float(geom.get("radius"))] * 2 + [float(geom.get("length"))]
            elif geom.tag == "sphere":
                item["size"] = [float(geom.get("radius"))] * 3
            items.append(item)
        out[link.get("name")] = items
    return out


def test_visuals_match_the_urdf_at_random_joints():
    """pin.buildGeomFromUrdf + updateGeometryPlacements place, size and colour every visual
    primitive as the old XML parser + link frames did (1e-9 m, 1e-9 in R)."""
    model = default_model()
    visuals = ArmVisuals(model)
    old = _old_parse_visuals(urdf_path())
    expected_count = sum(len(v) for v in old.values())
    assert sum(visuals.n_links[k] for k in visuals.kinds) == expected_count == 13
    data = model.model.createData()
    rng = np.random.default_rng(7)
    lo, hi = model.limits.lower, model.limits.upper
    for _ in range(20):
        q = rng.uniform(lo, hi)
        pose = visuals.pose(q)
        pin.framesForwardKinematics(model.model, data, q)
        for kind in visuals.kinds:
            for j, name in enumerate(visuals.names[kind][: visuals.n_links[kind]]):
                link, _, i = name.rpartition("_")
                item = old[link][int(i)]
                assert item["kind"] == kind
                M = data.oMf[model.model.getFrameId(link)] * pin.SE3(
                    pin.rpy.rpyToMatrix(*item["rpy"]), np.array(item["xyz"])
                )
                np.testing.assert_allclose(pose.positions[kind][j], M.translation, atol=1e-6)
                R = pin.Quaternion(*[float(v) for v in pose.wxyzs[kind][j]]).normalized().matrix()
                np.testing.assert_allclose(R, M.rotation, atol=1e-6)
                np.testing.assert_allclose(visuals.scales[kind][j], item["size"], atol=1e-7)
                assert list(visuals.colours[kind][j]) == item["rgb"]
        tool = data.oMf[model.tool_frame_id]
        np.testing.assert_allclose(pose.tool_position, tool.translation, atol=1e-12)
        # tool0's axes: the last three cylinders, from tool0 along its x, y, z
        n = visuals.n_links["cylinder"]
        assert visuals.names["cylinder"][n:] == ("tool0_x", "tool0_y", "tool0_z")
        for axis in range(3):
            length = visuals.scales["cylinder"][n + axis][2]
            R = pin.Quaternion(*[float(v) for v in pose.wxyzs["cylinder"][n + axis]]).matrix()
            np.testing.assert_allclose(R[:, 2], tool.rotation[:, axis], atol=1e-6)
            np.testing.assert_allclose(
                pose.positions["cylinder"][n + axis],
                tool.translation + tool.rotation[:, axis] * length / 2,
                atol=1e-6,
            )


@pytest.mark.parametrize(
    "kind, volume",
    [("box", 1.0), ("cylinder", 12 * np.sin(2 * np.pi / 24)), ("sphere", None)],
)
def test_unit_meshes_are_closed_and_face_outwards(kind, volume):
    vertices, faces = unit_mesh(kind)
    v = vertices.astype(float)
    a, b, c = (v[faces[:, i]] for i in range(3))
    normal = np.cross(b - a, c - a)
    assert np.all(np.einsum("ij,ij->i", normal, a + b + c) > 0)  # every face outwards
    enclosed = np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6  # divergence theorem
    if volume is None:  # a UV sphere of 12 rows x 24: below 4/3 pi, within 3 %
        assert 0.97 * 4 / 3 * np.pi < enclosed < 4 / 3 * np.pi
    else:
        assert enclosed == pytest.approx(volume, rel=1e-6)
    assert np.abs(v).max() == pytest.approx(1.0 if kind != "box" else 0.5, abs=1e-6)


def test_rpy_and_wxyz_follow_the_urdf_convention():
    rng = np.random.default_rng(3)
    for _ in range(50):
        rpy = rng.uniform([-np.pi, -1.5, -np.pi], [np.pi, 1.5, np.pi])
        w, x, y, z = rpy_to_wxyz(rpy)
        R = pin.Quaternion(w, x, y, z).matrix()
        np.testing.assert_allclose(R, pin.rpy.rpyToMatrix(*rpy), atol=1e-12)
        np.testing.assert_allclose(wxyz_to_rpy((w, x, y, z)), rpy, atol=1e-9)


def test_trail_keeps_the_last_points_in_joined_chunks():
    trail = Trail()
    rng = np.random.default_rng(1)
    added = []
    p = np.zeros(3)
    for k in range(1000):
        p = p + rng.normal(size=3) * 0.003
        if trail.add(p):
            added.append(p.astype(np.float32))
        if k % 7 == 0:
            assert not trail.add(p + 1e-4)  # under TRAIL_STEP_M from the last point
    pts = trail.points()
    assert TRAIL_POINTS - TRAIL_CHUNK < len(pts) <= TRAIL_POINTS
    np.testing.assert_array_equal(pts, np.array(added[-len(pts) :]))
    chunks = list(trail.chunks)
    for prev, nxt in itertools.pairwise(chunks):
        np.testing.assert_array_equal(prev.points[prev.n - 1], nxt.points[0])  # no gap


@pytest.mark.parametrize(
    "path, key",
    [
        ("/", None),
        ("/?foo=1", None),
        ("/?session=abc_DEF-123", "abc_DEF-123"),
        ("/?session=", ""),
        ("/?session=a&session=b", ""),
        ("/?session=a%20b", ""),
        ("/?session=" + "x" * 65, ""),
        (None, ""),
    ],
)
def test_session_key_from_the_handshake_path(path, key):
    assert session_key(path) == key


# --------------------------------------------------------------------------- binding
def test_the_handshake_path_is_where_viser_keeps_it(scene, manager, connect_client):
    """The pinned private API the binding reads: viser 1.1.1 keeps each client's raw
    connection in _websock_server._live_connections, its request path with the query."""
    s = manager.create(owner="path")
    _client, cid = connect_client(s.id)
    conn = scene.server._websock_server._live_connections[cid]
    assert conn.request.path == f"/?session={s.id}"
    assert scene.bindings()[cid]["session"] == s.id


def test_two_sessions_get_two_scenes(scene, manager, connect_client):
    a = manager.create(owner="t2")
    b = manager.create(owner="t2")
    b.set_target([0.30, 0.15, 0.40, np.pi, 0.0, 0.3])
    ca, ida = connect_client(a.id)
    cb, idb = connect_client(b.id)
    bindings = scene.bindings()
    assert (bindings[ida]["session"], bindings[ida]["role"]) == (a.id, "leader")
    assert (bindings[idb]["session"], bindings[idb]["role"]) == (b.id, "leader")
    for cid, s in ((ida, a), (idb, b)):
        gizmo = handle(scene, cid, TARGET_NODE)
        np.testing.assert_allclose(gizmo.position, s.scene_state()["target"][:3], atol=1e-9)
        assert handle(scene, cid, "/lab/arms/ampc/box") is not None
    # nothing of either session is in the server's (shared) scene
    assert scene.server.scene.get_handle_by_name(TARGET_NODE) is None
    assert scene.server.scene.get_handle_by_name("/lab") is None
    # on the wire: each client got its own session's target, stamped with its own owner id
    wait_for(lambda: ca.received("SetPositionMessage", TARGET_NODE), what="A's target")
    wait_for(lambda: cb.received("SetPositionMessage", TARGET_NODE), what="B's target")
    ta, tb = a.scene_state()["target"][:3], b.scene_state()["target"][:3]
    got_a = [m["position"] for m in ca.received("SetPositionMessage", TARGET_NODE)]
    got_b = [m["position"] for m in cb.received("SetPositionMessage", TARGET_NODE)]
    assert all(np.allclose(p, ta) for p in got_a) and all(np.allclose(p, tb) for p in got_b)
    assert {m["owner"] for m in ca.received(name=TARGET_NODE)} == {str(ida)}
    assert {m["owner"] for m in cb.received(name=TARGET_NODE)} == {str(idb)}


def test_a_drag_moves_only_its_own_session(scene, manager, connect_client):
    a = manager.create(owner="drag")
    b = manager.create(owner="drag")
    ca, ida = connect_client(a.id)
    _cb, idb = connect_client(b.id)
    tb = b.scene_state()["target"].copy()
    owner = wait_for(lambda: ca.received("TransformControlsMessage", TARGET_NODE))[0]["owner"]
    assert owner == str(ida)
    goal = np.array([0.32, -0.12, 0.42, np.pi - 0.2, 0.1, -0.3])
    for s in np.linspace(0.2, 1.0, 5):  # five drags, each a set-point at its release
        ca.drag(goal[:3] * s + (1 - s) * a.scene_state()["target"][:3], goal[3:], owner)
    ca.drag(goal[:3], goal[3:], owner)
    wait_for(lambda: np.allclose(a.scene_state()["target"], goal, atol=1e-6), what="A's target")
    wait_for(lambda: scene.bindings()[ida]["set_points"] >= 5, what="set-points")
    np.testing.assert_array_equal(b.scene_state()["target"], tb)
    # a forged update aimed at B's scope from A's socket reaches nothing of B
    ca.drag([0.2, 0.2, 0.2], goal[3:], owner=str(idb))
    time.sleep(0.2)
    np.testing.assert_array_equal(b.scene_state()["target"], tb)
    np.testing.assert_allclose(a.scene_state()["target"], goal, atol=1e-6)


def test_a_gesture_sets_one_target_at_its_release(scene, manager, connect_client):
    """While the gizmo is held the arm keeps its target; the release sets the last pose:
    the move (and its metrics) starts at the drag's end, on the axes that changed."""
    a = manager.create(owner="gesture")
    ca, ida = connect_client(a.id)
    before = a.scene_state()["target"].copy()
    owner = wait_for(lambda: ca.received("TransformControlsMessage", TARGET_NODE))[0]["owner"]
    ca.drag([0.30, 0.05, 0.40], before[3:], owner, release=False)
    for y in (0.08, 0.12, 0.16):
        ca.move([0.30, y, 0.40], before[3:], owner)
    time.sleep(0.3)
    np.testing.assert_array_equal(a.scene_state()["target"], before)  # held: nothing yet
    changes = len(a.primary.sim.target_changes)
    ca.release(owner)
    goal = np.array([0.30, 0.16, 0.40, *before[3:]])
    wait_for(lambda: np.allclose(a.scene_state()["target"], goal, atol=1e-6), what="the release")
    assert len(a.primary.sim.target_changes) == changes + 1  # one move for the gesture
    assert scene.bindings()[ida]["set_points"] == 1


def test_a_drag_outside_the_soft_bounds_is_refused_and_snaps_back(scene, manager, connect_client):
    a = manager.create(owner="snap")
    ca, ida = connect_client(a.id)
    target = a.scene_state()["target"].copy()
    owner = wait_for(lambda: ca.received("TransformControlsMessage", TARGET_NODE))[0]["owner"]
    hi = np.asarray(a.config.mpc.output_max)
    ca.drag([hi[0] + 0.05, 0.0, 0.3], target[3:], owner)
    wait_for(lambda: scene.bindings()[ida]["rejected"] == 1, what="the refusal")
    np.testing.assert_array_equal(a.scene_state()["target"], target)
    gizmo = handle(scene, ida, TARGET_NODE)
    assert gizmo.position[0] == pytest.approx(hi[0] + 0.05)  # viser took the drag...
    n_before = len(ca.received("SetPositionMessage", TARGET_NODE))
    scene.draw_once()  # ...and the next frame puts it back
    np.testing.assert_allclose(gizmo.position, target[:3], atol=1e-9)
    wait_for(lambda: len(ca.received("SetPositionMessage", TARGET_NODE)) > n_before)
    np.testing.assert_allclose(
        ca.received("SetPositionMessage", TARGET_NODE)[-1]["position"], target[:3], atol=1e-6
    )


def test_a_follower_sees_the_session_and_cannot_drag(scene, manager, connect_client):
    s = manager.create(owner="follow")
    cl, _idl = connect_client(s.id)
    cf, idf = connect_client(s.follow_token)
    assert (scene.bindings()[idf]["session"], scene.bindings()[idf]["role"]) == (s.id, "follower")
    assert handle(scene, idf, TARGET_NODE) is None  # no gizmo to drag
    marker = handle(scene, idf, MARKER_NODE)
    target = s.scene_state()["target"].copy()
    np.testing.assert_allclose(marker.position, target[:3], atol=1e-9)
    wait_for(lambda: cf.received("FrameMessage", MARKER_NODE), what="the marker")
    assert not cf.received("TransformControlsMessage")
    for owner in (str(idf), ""):  # its own scope, and the server's
        cf.drag([0.3, 0.1, 0.3], target[3:], owner)
        cf.send(
            vm.TransformControlsUpdateMessage(MARKER_NODE, (1, 0, 0, 0), (0.3, 0.1, 0.3), owner)
        )
    time.sleep(0.2)
    np.testing.assert_array_equal(s.scene_state()["target"], target)
    # the leader's drag reaches the follower's marker
    owner = wait_for(lambda: cl.received("TransformControlsMessage", TARGET_NODE))[0]["owner"]
    goal = np.array([0.3, 0.1, 0.33, np.pi, 0.0, 0.0])
    cl.drag(goal[:3], goal[3:], owner)
    wait_for(lambda: np.allclose(s.scene_state()["target"], goal, atol=1e-6))
    scene.draw_once()
    np.testing.assert_allclose(marker.position, goal[:3], atol=1e-9)


def test_a_race_draws_three_arms_and_a_mode_switch_rebuilds(scene, manager, connect_client):
    race = manager.create(owner="race", mode="race")
    single = manager.create(owner="race")
    _cr, idr = connect_client(race.id)
    _cs, ids = connect_client(single.id)
    visuals = scene.visuals
    arms = arm_nodes(scene, idr)
    assert set(arms) == {"lmpc", "ampc", "nmpc"}
    assert all(parts == set(visuals.kinds) for parts in arms.values())
    assert set(arm_nodes(scene, ids)) == {"ampc"}
    for lane in arms:  # tinted, half-transparent; the single arm opaque in URDF colours
        box = handle(scene, idr, f"/lab/arms/{lane}/box")
        assert box.opacity is not None and box.opacity < 1
        assert not np.array_equal(box.batched_colors, visuals.colours["box"])
        cylinders = handle(scene, idr, f"/lab/arms/{lane}/cylinder").batched_colors
        n = visuals.n_links["cylinder"]
        np.testing.assert_array_equal(cylinders[n:], visuals.colours["cylinder"][n:])  # axes
    assert handle(scene, ids, "/lab/arms/ampc/box").opacity is None
    np.testing.assert_array_equal(
        handle(scene, ids, "/lab/arms/ampc/box").batched_colors, visuals.colours["box"]
    )
    # the race's legend is the page's (over the 3D view), not scene nodes
    assert not [n for n in scene.client_nodes(idr) if n.startswith("/lab/legend")]
    # the lanes move apart: each lane's arm is drawn at its own joints
    race.step_now(15)
    scene.draw_once()
    state = race.scene_state()
    for lane, entry in state["lanes"].items():
        pose = visuals.pose(entry["q"])
        got = handle(scene, idr, f"/lab/arms/{lane}/cylinder").batched_positions
        np.testing.assert_allclose(got, pose.positions["cylinder"], atol=1e-6)
    single.set_mode("race")
    scene.draw_once()
    assert set(arm_nodes(scene, ids)) == {"lmpc", "ampc", "nmpc"}
    single.set_mode("nmpc")
    scene.draw_once()
    assert set(arm_nodes(scene, ids)) == {"nmpc"}
    assert not [n for n in scene.client_nodes(ids) if n.startswith("/lab/legend")]


def test_a_reconnect_with_the_same_key_binds_to_the_same_session(scene, manager, connect_client):
    s = manager.create(owner="again")
    first, id1 = connect_client(s.follow_token)
    first.close()
    wait_for(lambda: id1 not in scene.bindings(), what="the first connection gone")
    _second, id2 = connect_client(s.follow_token)
    assert id2 != id1
    assert (scene.bindings()[id2]["session"], scene.bindings()[id2]["role"]) == (s.id, "follower")


@pytest.mark.parametrize("key", ["no-such-session", "", "bad%20key%21"])
def test_an_unknown_key_binds_to_nothing(scene, manager, connect_client, key):
    s = manager.create(owner="unknown")  # a live session it must not see
    s.set_target([0.31, 0.11, 0.41, np.pi, 0.0, 0.0])
    client, cid = connect_client(key)
    assert scene.bindings()[cid]["session"] is None and scene.bindings()[cid]["role"] is None
    assert scene.client_nodes(cid) == {GONE_NODE}
    wait_for(lambda: client.received("LabelMessage", GONE_NODE), what="the gone label")
    time.sleep(0.1)
    names = {m.get("name") for m in client.received()}
    assert not [n for n in names if isinstance(n, str) and n.startswith("/lab")]
    assert not client.received("TransformControlsMessage")
    assert not client.received("BatchedMeshesMessage")


def test_no_key_binds_to_the_shared_session(scene, manager, connect_client):
    _client, cid = connect_client(None)
    shared = manager.default_session()
    assert (scene.bindings()[cid]["session"], scene.bindings()[cid]["role"]) == (
        shared.id,
        "leader",
    )
    assert handle(scene, cid, TARGET_NODE) is not None


def test_a_removed_session_leaves_an_empty_scene(scene, manager, connect_client):
    s = manager.create(owner="gone")
    _client, cid = connect_client(s.id)
    assert handle(scene, cid, TARGET_NODE) is not None
    manager.remove(s.id)
    scene.draw_once()
    assert scene.bindings()[cid]["session"] is None
    assert scene.client_nodes(cid) == {GONE_NODE}
    assert handle(scene, cid, "/lab") is None


# --------------------------------------------------------------------------- drawing
def test_an_unchanged_session_sends_nothing_and_a_moving_one_does(scene, manager, connect_client):
    s = manager.create(owner="quiet")
    s.set_target([0.30, 0.2, 0.45, np.pi, 0.0, 0.0])
    client, cid = connect_client(s.id)
    s.step_now(5)
    scene.draw_once()
    time.sleep(0.15)
    before = len(client.received())
    for _ in range(3):
        scene.draw_once()
    time.sleep(0.15)
    assert len(client.received()) == before  # nothing changed: nothing sent
    s.step_now(5)
    scene.draw_once()
    wait_for(lambda: len(client.received()) > before, what="the moving arm")
    kinds = {m["type"] for m in client.received()[before:]}
    assert "SceneNodeUpdateMessage" in kinds  # the batched link poses
    nodes = scene.client_nodes(cid)
    assert [n for n in nodes if n.startswith("/lab/trail/ampc/")]  # the trail grew


def test_visibility_is_per_session(scene, manager, connect_client):
    a = manager.create(owner="vis")
    b = manager.create(owner="vis")
    _ca, ida = connect_client(a.id)
    _cb, idb = connect_client(b.id)
    assert scene.visibility(a.id) == {"bounds": True, "trail": True, "prediction": True}
    got = scene.set_visibility(a.id, trail=False, bounds=False)
    assert got == {"bounds": False, "trail": False, "prediction": True}
    scene.draw_once()
    assert handle(scene, ida, "/lab/trail").visible is False
    assert handle(scene, ida, "/lab/bounds").visible is False
    assert handle(scene, ida, "/lab/prediction").visible is True
    assert handle(scene, idb, "/lab/trail").visible is True
    assert handle(scene, idb, "/lab/bounds").visible is True
    assert scene.visibility(b.id)["trail"] is True
    scene.set_visibility(a.id, trail=True)
    scene.draw_once()
    assert handle(scene, ida, "/lab/trail").visible is True


def test_a_follower_is_refused_even_if_its_update_reached_the_worker(
    scene, manager, connect_client
):
    """Defence in depth: the target worker itself checks the role (a follower has no gizmo,
    so this path is only reachable from inside)."""
    s = manager.create(owner="depth")
    _cf, idf = connect_client(s.follow_token)
    target = s.scene_state()["target"].copy()
    view = scene._views[idf]
    scene._apply_target(view, np.array([0.3, 0.1, 0.3, np.pi, 0.0, 0.0]))
    np.testing.assert_array_equal(s.scene_state()["target"], target)
    assert scene.bindings()[idf]["rejected"] == 1


def test_the_drawing_thread_draws_every_client(manager):
    a = manager.create(owner="thread")
    b = manager.create(owner="thread", mode="race")
    scene = SceneServer(manager, "127.0.0.1", 0, allowed_page_origins=set())
    clients = []
    try:
        clients = [FakeViserClient(f"ws://127.0.0.1:{scene.port}/?session={s.id}") for s in (a, b)]
        wait_for(
            lambda: (
                len(scene.bindings()) == 2 and all(v["lanes"] for v in scene.bindings().values())
            )
        )
        a.step_now(10)
        b.step_now(10)
        ids = {v["session"]: cid for cid, v in scene.bindings().items()}
        for s in (a, b):
            for lane, entry in s.scene_state()["lanes"].items():
                want = scene.visuals.pose(entry["q"]).positions["box"]
                wait_for(
                    lambda s=s, lane=lane, want=want: np.allclose(
                        handle(scene, ids[s.id], f"/lab/arms/{lane}/box").batched_positions,
                        want,
                        atol=1e-6,
                    ),
                    what=f"{lane} drawn by the thread",
                )
        frames = scene.frames
        time.sleep(0.4)
        assert scene.frames - frames >= 5  # about UPDATE_HZ frames per second
        assert scene.stats()["clients"] == 2
    finally:
        for c in clients:
            c.close()
        scene.stop()
