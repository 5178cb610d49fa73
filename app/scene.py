"""The 3D scene in Viser: the IRB120 from its URDF primitives, the target gizmo, the tool0
trail, the predicted tool path and the soft output bounds.

The links are drawn here from the URDF's own visual primitives (box, cylinder, sphere)
placed at Pinocchio's link frames, so no mesh loader (yourdfpy) is needed. Quaternions are
viser's order (w, x, y, z); rpy is URDF's (R = Rz(yaw) Ry(pitch) Rx(roll)).

Dragging the gizmo sets the target (position and orientation); a target set elsewhere (the
page's fields, the API) moves the gizmo. Every frame's updates go in one
``server.atomic()`` batch.
"""

from __future__ import annotations

import collections
import logging
import threading
import xml.etree.ElementTree as ET
from collections.abc import Callable

import numpy as np
import pinocchio as pin
import viser
import viser.transforms as vtf
from mpclab.core.robot import default_model, urdf_path, wrap_angle

log = logging.getLogger("mpclab.scene")

#: The fixed initial camera (m, base frame): looking along +y at CAMERA_LOOK_AT, z up, so
#: a gizmo at CAMERA_LOOK_AT sits in the middle of the view with its x arrow pointing right.
CAMERA_POSITION = (0.35, -1.45, 0.45)
CAMERA_LOOK_AT = (0.35, 0.0, 0.35)
CAMERA_UP = (0.0, 0.0, 1.0)
CAMERA_FOV_DEG = 50.0

GIZMO_SCALE = 0.16  # m: length of the gizmo's arrows
TRAIL_POINTS = 400  # tool0 positions kept in the trail
UPDATE_HZ = 30.0  # scene frames per second


def rpy_to_wxyz(rpy) -> np.ndarray:
    return np.asarray(vtf.SO3.from_rpy_radians(*[float(a) for a in rpy]).wxyz, float)


def wxyz_to_rpy(wxyz) -> np.ndarray:
    r = vtf.SO3(np.asarray(wxyz, float)).as_rpy_radians()
    return np.array([float(r.roll), float(r.pitch), float(r.yaw)])


def _se3_wxyz(T: pin.SE3) -> tuple[np.ndarray, np.ndarray]:
    q = pin.Quaternion(T.rotation)  # coeffs() are (x, y, z, w)
    x, y, z, w = q.coeffs()
    return np.array([w, x, y, z]), np.array(T.translation)


def _same_pose(a, b, tol: float = 1e-6) -> bool:
    d = np.asarray(a, float) - np.asarray(b, float)
    d[3:] = wrap_angle(d[3:])
    return bool(np.all(np.abs(d) < tol))


def parse_visuals(urdf=None) -> dict[str, list[dict]]:
    """Link name -> its visual primitives: kind, size, origin (xyz, rpy), rgb (0-255)."""
    root = ET.parse(urdf if urdf is not None else urdf_path()).getroot()
    materials = {}
    for m in root.findall("material"):
        c = m.find("color")
        if c is not None:
            materials[m.get("name")] = [float(v) for v in c.get("rgba").split()]
    out: dict[str, list[dict]] = {}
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
            rgba = [0.8, 0.8, 0.8, 1.0]
            if mat is not None:
                c = mat.find("color")
                rgba = (
                    [float(v) for v in c.get("rgba").split()]
                    if c is not None
                    else materials.get(mat.get("name"), rgba)
                )
            item = {
                "kind": geom.tag,
                "xyz": xyz,
                "rpy": rpy,
                "rgb": tuple(round(255 * v) for v in rgba[:3]),
            }
            if geom.tag == "box":
                item["size"] = [float(v) for v in geom.get("size").split()]
            elif geom.tag == "cylinder":
                item["radius"] = float(geom.get("radius"))
                item["length"] = float(geom.get("length"))
            elif geom.tag == "sphere":
                item["radius"] = float(geom.get("radius"))
            else:
                continue  # meshes are not used by this URDF
            items.append(item)
        out[link.get("name")] = items
    return out


class Scene:
    """Draws the live session into a Viser server and turns gizmo drags into targets.

    ``on_target(pose (6,) [m, rad]) -> bool`` is called when the user drags the gizmo;
    False (rejected, e.g. outside the soft bounds) snaps the gizmo back to the target.
    """

    def __init__(self, server: viser.ViserServer, on_target: Callable[[np.ndarray], bool]):
        self.server = server
        self.on_target = on_target
        self.model = default_model()
        self._pin = self.model.model
        self._data = self._pin.createData()
        self._link_frames = {}
        self._trail: collections.deque = collections.deque(maxlen=TRAIL_POINTS)
        self._epoch = None
        self._target = None
        self._bounds = None
        self._horizon = None
        self.show_bounds = True
        self.show_trail = True
        self.show_prediction = True
        self.frames = 0  # scene updates sent
        self.gizmo_updates = 0  # gizmo drags received
        self._build()

    # ------------------------------------------------------------------ build
    def _build(self) -> None:
        s = self.server
        cam = s.initial_camera
        cam.position = CAMERA_POSITION
        cam.look_at = CAMERA_LOOK_AT
        cam.up = CAMERA_UP
        if hasattr(cam, "fov"):
            cam.fov = np.radians(CAMERA_FOV_DEG)
        s.gui.configure_theme(show_logo=False, show_share_button=False)
        s.gui.main_panel.minimize()  # the controls live in the page, not in viser's panel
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
        for link, visuals in parse_visuals().items():
            if not self._pin.existFrame(link):
                continue
            fid = self._pin.getFrameId(link)
            frame = sc.add_frame(f"/robot/{link}", show_axes=False)
            self._link_frames[link] = (fid, frame)
            for i, v in enumerate(visuals):
                name = f"/robot/{link}/visual_{i}"
                wxyz = rpy_to_wxyz(v["rpy"])
                if v["kind"] == "box":
                    sc.add_box(
                        name,
                        color=v["rgb"],
                        dimensions=tuple(v["size"]),
                        wxyz=wxyz,
                        position=tuple(v["xyz"]),
                        flat_shading=False,
                        cast_shadow=False,
                        receive_shadow=False,
                    )
                elif v["kind"] == "cylinder":
                    sc.add_cylinder(
                        name,
                        radius=v["radius"],
                        height=v["length"],
                        color=v["rgb"],
                        wxyz=wxyz,
                        position=tuple(v["xyz"]),
                        cast_shadow=False,
                        receive_shadow=False,
                    )
                else:
                    sc.add_icosphere(
                        name,
                        radius=v["radius"],
                        color=v["rgb"],
                        wxyz=wxyz,
                        position=tuple(v["xyz"]),
                        cast_shadow=False,
                        receive_shadow=False,
                    )
        self.tool_frame = sc.add_frame("/tool0", axes_length=0.06, axes_radius=0.004)
        self.trail = sc.add_line_segments(
            "/trail",
            points=np.zeros((1, 2, 3)),
            colors=(30, 110, 220),
            thickness=3.0,
            thickness_units="screen",
        )
        self.prediction = sc.add_line_segments(
            "/prediction",
            points=np.zeros((1, 2, 3)),
            colors=(240, 120, 0),
            thickness=6.0,
            thickness_units="screen",
        )
        self.bounds = sc.add_box(
            "/soft_bounds",
            color=(120, 120, 120),
            dimensions=(1, 1, 1),
            wireframe=True,
            opacity=0.6,
            cast_shadow=False,
            receive_shadow=False,
        )
        self.gizmo = sc.add_transform_controls(
            "/target", scale=GIZMO_SCALE, line_width=3.0, depth_test=False
        )
        self.gizmo.on_update(self._gizmo_moved)

    # ------------------------------------------------------------------ gizmo
    def _gizmo_moved(self, event) -> None:
        handle = event.target if hasattr(event, "target") else event
        pose = np.concatenate([np.asarray(handle.position, float), wxyz_to_rpy(handle.wxyz)])
        if self._target is not None and _same_pose(pose, self._target, tol=1e-5):
            return  # a re-sync, not a drag: no new set-point
        self.gizmo_updates += 1
        try:
            accepted = self.on_target(pose)
        except Exception:  # a callback must never kill viser's thread
            log.exception("target from gizmo failed")
            accepted = False
        if not accepted and self._target is not None:
            self._place_gizmo(self._target)
        elif accepted:
            self._target = pose

    def _place_gizmo(self, target) -> None:
        self.gizmo.position = tuple(float(v) for v in target[:3])
        self.gizmo.wxyz = tuple(rpy_to_wxyz(target[3:]))

    # ------------------------------------------------------------------ frames
    def set_visibility(
        self, bounds: bool | None = None, trail: bool | None = None, prediction: bool | None = None
    ) -> None:
        if bounds is not None:
            self.show_bounds = bool(bounds)
            self.bounds.visible = self.show_bounds
        if trail is not None:
            self.show_trail = bool(trail)
            self.trail.visible = self.show_trail
        if prediction is not None:
            self.show_prediction = bool(prediction)
            self.prediction.visible = self.show_prediction

    def visibility(self) -> dict:
        return {
            "bounds": self.show_bounds,
            "trail": self.show_trail,
            "prediction": self.show_prediction,
        }

    def update(self, state: dict) -> None:
        """Draw one frame of a session scene_state()."""
        q = np.asarray(state["q"], float)
        pin.framesForwardKinematics(self._pin, self._data, q)
        tool = self._data.oMf[self.model.tool_frame_id]
        tool_wxyz, tool_pos = _se3_wxyz(tool)
        if state["epoch"] != self._epoch:
            self._epoch = state["epoch"]
            self._trail.clear()
        if not self._trail or np.linalg.norm(self._trail[-1] - tool_pos) > 1e-3:
            self._trail.append(tool_pos.copy())
        with self.server.atomic():
            for fid, frame in self._link_frames.values():
                wxyz, pos = _se3_wxyz(self._data.oMf[fid])
                frame.wxyz = wxyz
                frame.position = pos
            self.tool_frame.wxyz = tool_wxyz
            self.tool_frame.position = tool_pos
            target = np.asarray(state["target"], float)
            if self._target is None or not _same_pose(target, self._target):
                self._target = target.copy()
                self._place_gizmo(target)
            if self.show_trail and len(self._trail) >= 2:
                pts = np.asarray(self._trail)
                self.trail.points = np.stack([pts[:-1], pts[1:]], axis=1)
            pred = state.get("predicted")
            if self.show_prediction and pred is not None and len(pred):
                path = np.vstack([tool_pos, np.asarray(pred, float)[:, :3]])
                self.prediction.points = np.stack([path[:-1], path[1:]], axis=1)
            lo, hi = np.asarray(state["output_min"])[:3], np.asarray(state["output_max"])[:3]
            bounds = (tuple(lo), tuple(hi))
            if bounds != self._bounds:
                self._bounds = bounds
                self.bounds.dimensions = tuple(float(v) for v in hi - lo)
                self.bounds.position = tuple(float(v) for v in (hi + lo) / 2)
        self.frames += 1


class SceneUpdater:
    """A thread that draws the session into the scene at UPDATE_HZ and refreshes the
    session's metrics (which cap their own rate)."""

    def __init__(self, session, scene: Scene | None):
        self.session = session
        self.scene = scene
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="mpclab-scene", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(2.0)

    def _run(self) -> None:
        period = 1.0 / UPDATE_HZ
        while not self._stop.wait(period):
            try:
                self.session.update_metrics()
                if self.scene is not None:
                    self.scene.update(self.session.scene_state())
            except Exception:  # keep drawing: log and go on
                log.exception("scene update failed")
