"""The HTTP and WebSocket API: pydantic schemas at the edge, converted to core's dataclasses.

Units: SI inside; at this edge positions in m and angles in degrees, as every field name
says (``roll_deg``, ``mv_max_deg_s``). ``GET /api/state`` reports the simulation in SI
(m, rad, rad/s, s) as core does.

Every bad input (NaN, inf, missing fields, wrong types, out of range) is answered 422 with
``detail: [{field, msg, allowed}]`` and nothing is applied: the new ``SimulationConfig`` is
built (core validates it) before the live simulation is touched.
"""

from __future__ import annotations

import asyncio
import datetime as dt
import math
from typing import Annotated, Any, Literal

import numpy as np
from fastapi import APIRouter, Query, Request, WebSocket, WebSocketDisconnect
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from mpclab.core.controllers import CONTROLLER_NAMES, MPCConfig
from mpclab.core.controllers.config import NMPC_METHODS, QP_SOLVERS, RATE_BOUND_READINGS
from mpclab.core.plant import PLANT_KINDS, PIDGains
from mpclab.core.report import COST_TERMS, html_report, to_csv, to_json
from mpclab.core.robot import CHANNELS
from mpclab.core.simulation import STANDARD_DURATION_S, SimulationConfig
from pydantic import AliasChoices, BaseModel, ConfigDict, Field

from .session import SPEEDS, clean_json

DEG = math.pi / 180.0
STREAM_PERIOD_S = 0.05  # the WebSocket pushes increments at 20 Hz
STATE_PERIOD_S = 0.25  # and the state (with the metrics) at 4 Hz
STREAM_CHUNK = 100  # samples per message at most (a catch-up goes in several)

ControllerName = Literal["lmpc", "ampc", "nmpc"]
PlantKind = Literal["dynamic", "ideal"]
assert set(ControllerName.__args__) == set(CONTROLLER_NAMES)  # one list, checked
assert set(PlantKind.__args__) == set(PLANT_KINDS)

_EDGE = ConfigDict(extra="forbid", allow_inf_nan=False, strict=True)


def _vec(n: int, **bounds):
    """A list of n finite floats, each within bounds (ge/gt/le/lt)."""
    return Annotated[list[Annotated[float, Field(**bounds)]], Field(min_length=n, max_length=n)]


# --------------------------------------------------------------------------- schemas
class TargetIn(BaseModel):
    """A target pose of tool0: position [m], orientation as URDF roll/pitch/yaw [deg].
    ``x_m`` ... ``yaw_deg`` are accepted as the same fields."""

    model_config = _EDGE
    x: float = Field(description="x [m]", validation_alias=AliasChoices("x", "x_m"))
    y: float = Field(description="y [m]", validation_alias=AliasChoices("y", "y_m"))
    z: float = Field(description="z [m]", validation_alias=AliasChoices("z", "z_m"))
    roll: float = Field(
        ge=-180, le=180, description="roll [deg]", validation_alias=AliasChoices("roll", "roll_deg")
    )
    pitch: float = Field(
        ge=-180,
        le=180,
        description="pitch [deg]",
        validation_alias=AliasChoices("pitch", "pitch_deg"),
    )
    yaw: float = Field(
        ge=-180, le=180, description="yaw [deg]", validation_alias=AliasChoices("yaw", "yaw_deg")
    )


class ControllerIn(BaseModel):
    model_config = _EDGE
    name: ControllerName = Field(description="lmpc, ampc or nmpc")


class MPCConfigIn(BaseModel):
    """MPC settings at the edge (degrees). Fields left out keep their current value."""

    model_config = _EDGE
    sample_time_s: float | None = Field(None, description="s; fixed at 0.01 s live")
    prediction_horizon: int | None = Field(None, ge=1, le=100, description="samples")
    control_horizon: int | None = Field(
        None, ge=1, le=100, description="samples, <= prediction_horizon"
    )
    output_weights: _vec(6, ge=0, le=1e4) | None = Field(
        None, description="x, y, z, roll, pitch, yaw [-] (cost (w e)^2)"
    )
    mv_weights: _vec(6, ge=0, le=1e4) | None = Field(None, description="per joint [-]")
    mv_rate_weights: _vec(6, ge=0, le=1e4) | None = Field(None, description="per joint [-]")
    ecr: float | None = Field(None, ge=0, le=1e6, description="slack weight [-]")
    mv_max_deg_s: _vec(6, gt=0, le=420) | None = Field(
        None, description="joint speed limits [deg/s], each at most the URDF's"
    )
    mv_rate_max_deg: _vec(6, gt=0, le=1e5) | None = Field(
        None,
        description="MV-rate limits: deg/s per control interval (rate_bound_reading "
        "per_interval) or deg/s^2 (per_s2)",
    )
    rate_bound_reading: Literal["per_interval", "per_s2"] | None = None
    position_min_m: _vec(3, ge=-2, le=2) | None = Field(None, description="soft bounds [m]")
    position_max_m: _vec(3, ge=-2, le=2) | None = Field(None, description="soft bounds [m]")
    angle_min_deg: _vec(3, ge=-180, le=180) | None = Field(None, description="[deg]")
    angle_max_deg: _vec(3, ge=-180, le=180) | None = Field(None, description="[deg]")
    linearization_q_deg: _vec(6, ge=-400, le=400) | None = Field(
        None, description="LMPC linearisation joints [deg]; null = the start pose"
    )
    qp_solver: Literal["daqp", "osqp"] | None = None
    nmpc_method: Literal["rti", "sqp", "ipopt"] | None = None
    orientation_error: Literal["log", "rpy"] | None = Field(
        None,
        description="log: rotation vector log(R_target R^T); rpy: the paper's roll, "
        "pitch, yaw outputs",
    )
    nmpc_max_iterations: int | None = Field(None, ge=1, le=100)
    solve_time_limit_s: float | None = Field(None, ge=0.001, le=0.1, description="s")
    max_consecutive_failures: int | None = Field(None, ge=1, le=1000)


assert set(MPCConfigIn.model_fields["qp_solver"].annotation.__args__[0].__args__) == set(QP_SOLVERS)
assert set(MPCConfigIn.model_fields["nmpc_method"].annotation.__args__[0].__args__) == set(
    NMPC_METHODS
)
assert set(MPCConfigIn.model_fields["rate_bound_reading"].annotation.__args__[0].__args__) == (
    set(RATE_BOUND_READINGS)
)


class PIDIn(BaseModel):
    """Joint-speed PID gains per joint: kp [N m s/rad], ki [N m/rad], kd [N m s^2/rad]."""

    model_config = _EDGE
    kp: _vec(6, ge=0, le=1e5) | None = None
    ki: _vec(6, ge=0, le=1e6) | None = None
    kd: _vec(6, ge=0, le=1e3) | None = None


class ConfigIn(BaseModel):
    """A configuration change; fields left out keep their current value."""

    model_config = _EDGE
    controller: ControllerName | None = None
    plant: PlantKind | None = None
    mpc: MPCConfigIn | None = None
    pid: PIDIn | None = None


class SpeedIn(BaseModel):
    model_config = _EDGE
    mode: Literal["realtime", "fast"] = Field(description="realtime, or as fast as possible")


class PresetIn(BaseModel):
    model_config = _EDGE
    name: Literal["paper", "standard"] = Field(
        description="paper: Tables 1-2 defaults; standard: the standard scenario from t = 0"
    )


class ResetIn(BaseModel):
    model_config = _EDGE
    start_deg: _vec(6, ge=-400, le=400) | None = Field(
        None, description="start joints q1..q6 [deg]; default the current start"
    )


class CompareIn(BaseModel):
    model_config = _EDGE
    duration_s: float = Field(STANDARD_DURATION_S, ge=0.5, le=60, description="simulated [s]")


class SceneIn(BaseModel):
    model_config = _EDGE
    show_bounds: bool | None = None
    show_trail: bool | None = None
    show_prediction: bool | None = None


assert set(SpeedIn.model_fields["mode"].annotation.__args__) == set(SPEEDS)

BODY_MODELS: dict[str, type[BaseModel]] = {
    "/api/target": TargetIn,
    "/api/controller": ControllerIn,
    "/api/config": ConfigIn,
    "/api/speed": SpeedIn,
    "/api/preset": PresetIn,
    "/api/reset": ResetIn,
    "/api/compare": CompareIn,
    "/api/scene": SceneIn,
}


# --------------------------------------------------------------------------- errors
class FieldError(Exception):
    """A 422 about one field: its dotted name, what is wrong, what is allowed."""

    def __init__(self, field: str, msg: str, allowed: str | None = None):
        super().__init__(f"{field}: {msg}")
        self.field, self.msg, self.allowed = field, msg, allowed


def _json_safe(x):
    if isinstance(x, float) and not math.isfinite(x):
        return str(x)  # "nan", "inf": never a bare NaN in JSON
    if isinstance(x, dict):
        return {str(k): _json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_safe(v) for v in x]
    if isinstance(x, (str, int, bool)) or x is None:
        return x
    return repr(x)


def _schema_node(schema: dict, defs: dict, path: list) -> dict | None:
    """The JSON-schema node of a field path (names and list indices)."""
    node = schema
    for key in path:
        node = _resolve(node, defs)
        if node is None:
            return None
        if isinstance(key, int):
            node = node.get("items")
        else:
            props = node.get("properties", {})
            node = props.get(key)
        if node is None:
            return None
    return _resolve(node, defs)


def _resolve(node, defs):
    if node is None:
        return None
    if "$ref" in node:
        return defs.get(node["$ref"].split("/")[-1])
    for key in ("anyOf", "oneOf"):
        if key in node:
            options = [_resolve(o, defs) for o in node[key]]
            options = [o for o in options if o and o.get("type") != "null"]
            if len(options) == 1:
                return options[0]
    return node


def _allowed_text(node: dict | None) -> str | None:
    if not node:
        return None
    if "enum" in node:
        return "one of " + ", ".join(str(v) for v in node["enum"])
    if "const" in node:
        return f"exactly {node['const']}"
    kind = node.get("type")
    lo = node.get("minimum", node.get("exclusiveMinimum"))
    hi = node.get("maximum", node.get("exclusiveMaximum"))
    if kind in ("number", "integer"):
        what = "an integer" if kind == "integer" else "a finite number"
        if lo is None and hi is None:
            return what
        left = "(" if "exclusiveMinimum" in node else "["
        right = ")" if "exclusiveMaximum" in node else "]"
        return f"{what} in {left}{_g(lo)}, {_g(hi)}{right}"
    if kind == "array":
        n = node.get("minItems")
        inner = _allowed_text(node.get("items") or {})
        return f"a list of {n} values, each {inner}" if n is not None else "a list"
    if kind == "boolean":
        return "true or false"
    if kind == "object":
        return "an object with fields " + ", ".join(node.get("properties", {}))
    return kind


def _g(v):
    return "..." if v is None else f"{v:g}"


def _field_name(loc) -> tuple[str, list]:
    path = [p for p in loc if p != "body"]
    text = ""
    for p in path:
        text += f"[{p}]" if isinstance(p, int) else (("." if text else "") + str(p))
    return text or "body", path


async def validation_error_handler(request: Request, exc: RequestValidationError):
    model = BODY_MODELS.get(request.url.path)
    schema = model.model_json_schema() if model else None
    details = []
    for err in exc.errors():
        loc = list(err.get("loc", ()))
        name, path = _field_name(loc)
        allowed = None
        if schema is not None and loc and loc[0] == "body":
            allowed = _allowed_text(_schema_node(schema, schema.get("$defs", {}), path))
        elif loc and loc[0] == "query":
            allowed = _QUERY_ALLOWED.get(name.replace("query.", ""))
        details.append(
            _json_safe(
                {
                    "field": name,
                    "loc": loc,
                    "msg": err.get("msg"),
                    "type": err.get("type"),
                    "input": err.get("input"),
                    "allowed": allowed,
                }
            )
        )
    return JSONResponse(status_code=422, content={"detail": details})


async def field_error_handler(request: Request, exc: FieldError):
    return JSONResponse(
        status_code=422,
        content={
            "detail": [_json_safe({"field": exc.field, "msg": exc.msg, "allowed": exc.allowed})]
        },
    )


_QUERY_ALLOWED = {"format": "one of html, json, csv", "source": "one of run, compare"}

#: core's field names (ValueError "name: ...") -> the API's
_CORE_TO_API = {
    "output_min": "mpc.position_min_m",
    "output_max": "mpc.position_max_m",
    "mv_max": "mpc.mv_max_deg_s",
    "mv_rate_max": "mpc.mv_rate_max_deg",
    "linearization_q": "mpc.linearization_q_deg",
    "pid.kp": "pid.kp",
    "pid.ki": "pid.ki",
    "pid.kd": "pid.kd",
    "controller": "controller",
    "plant": "plant",
    "plant_dt_s": "plant_dt_s",
    "start": "start_deg",
    "target": "target",
}


def core_error(exc: ValueError) -> FieldError:
    """A core ValueError ("field: message; other: message") as a 422 on its field."""
    text = str(exc)
    first = text.split(";")[0]
    name, _, msg = first.partition(":")
    name = name.strip()
    if not msg:
        return FieldError("body", text)
    api = _CORE_TO_API.get(
        name,
        f"mpc.{name}"
        if name in MPCConfigIn.model_fields or name in MPCConfig.__dataclass_fields__
        else name,
    )
    allowed = _CROSS_FIELD_ALLOWED.get(api)
    if allowed is None:
        schema = ConfigIn.model_json_schema()
        allowed = _allowed_text(_schema_node(schema, schema.get("$defs", {}), api.split(".")))
    return FieldError(api, text, allowed)


_CROSS_FIELD_ALLOWED = {
    "mpc.control_horizon": "an integer in [1, prediction_horizon]",
    "mpc.position_min_m": "each below the matching position_max_m",
}


# --------------------------------------------------------------------------- conversion
def config_out(cfg: SimulationConfig, robot) -> dict:
    """A SimulationConfig at the edge (degrees), with units and the URDF limits."""
    m = cfg.mpc
    mv_max = m.mv_limit(robot.limits.velocity)
    per_interval = m.rate_bound_reading == "per_interval"
    return clean_json(
        {
            "controller": cfg.controller,
            "plant": cfg.plant,
            "mpc": {
                "sample_time_s": m.sample_time_s,
                "prediction_horizon": m.prediction_horizon,
                "control_horizon": m.control_horizon,
                "output_weights": list(m.output_weights),
                "mv_weights": list(m.mv_weights),
                "mv_rate_weights": list(m.mv_rate_weights),
                "ecr": m.ecr,
                "mv_max_deg_s": np.degrees(mv_max),
                "mv_rate_max_deg": np.degrees(m.mv_rate_max),
                "rate_bound_reading": m.rate_bound_reading,
                "position_min_m": list(m.output_min[:3]),
                "position_max_m": list(m.output_max[:3]),
                "angle_min_deg": np.degrees(m.output_min[3:]),
                "angle_max_deg": np.degrees(m.output_max[3:]),
                "linearization_q_deg": (
                    None if m.linearization_q is None else np.degrees(m.linearization_q)
                ),
                "qp_solver": m.qp_solver,
                "nmpc_method": m.nmpc_method,
                "orientation_error": getattr(m, "orientation_error", "rpy"),
                "nmpc_max_iterations": m.nmpc_max_iterations,
                "solve_time_limit_s": m.solve_time_limit_s,
                "max_consecutive_failures": m.max_consecutive_failures,
            },
            "pid": {"kp": list(cfg.pid.kp), "ki": list(cfg.pid.ki), "kd": list(cfg.pid.kd)},
            "units": {
                "mv_rate_max_deg": "deg/s per control interval" if per_interval else "deg/s^2",
                "mv_max_deg_s": "deg/s",
                "position": "m",
                "angle": "deg",
                "pid": {"kp": "N m s/rad", "ki": "N m/rad", "kd": "N m s^2/rad"},
            },
            "rate_bound_active": (
                "|u(k) - u(k-1)| <= limit, in deg/s per control interval (MATLAB's reading)"
                if per_interval
                else "|u(k) - u(k-1)| / T <= limit, in deg/s^2"
            ),
            "limits": {
                "joint_speed_deg_s": np.degrees(robot.limits.velocity),
                "joint_lower_deg": np.degrees(robot.limits.lower),
                "joint_upper_deg": np.degrees(robot.limits.upper),
            },
        }
    )


def merged_config(current: SimulationConfig, change: ConfigIn, robot) -> SimulationConfig:
    """The new SimulationConfig of a change (core validates; ValueError -> 422)."""
    m = current.mpc
    kw: dict[str, Any] = {}
    c = change.mpc
    if c is not None:
        if c.sample_time_s is not None and c.sample_time_s != m.sample_time_s:
            raise FieldError(
                "mpc.sample_time_s", "fixed in the live lab", f"exactly {m.sample_time_s:g}"
            )
        for name in (
            "prediction_horizon",
            "control_horizon",
            "ecr",
            "rate_bound_reading",
            "qp_solver",
            "nmpc_method",
            "orientation_error",
            "nmpc_max_iterations",
            "solve_time_limit_s",
            "max_consecutive_failures",
        ):
            v = getattr(c, name)
            if v is not None and (name in MPCConfig.__dataclass_fields__):
                kw[name] = v
        for name in ("output_weights", "mv_weights", "mv_rate_weights"):
            v = getattr(c, name)
            if v is not None:
                kw[name] = tuple(v)
        if c.mv_max_deg_s is not None:
            limit = np.degrees(robot.limits.velocity)
            for i, v in enumerate(c.mv_max_deg_s):
                if v > limit[i] + 1e-9:
                    raise FieldError(
                        f"mpc.mv_max_deg_s[{i}]",
                        f"{v:g} deg/s is above joint {i + 1}'s speed limit",
                        f"a finite number in (0, {limit[i]:.4g}]",
                    )
            kw["mv_max"] = tuple(np.radians(c.mv_max_deg_s))
        if c.mv_rate_max_deg is not None:
            kw["mv_rate_max"] = tuple(np.radians(c.mv_rate_max_deg))
        lo, hi = list(m.output_min), list(m.output_max)
        if c.position_min_m is not None:
            lo[:3] = c.position_min_m
        if c.position_max_m is not None:
            hi[:3] = c.position_max_m
        if c.angle_min_deg is not None:
            lo[3:] = np.radians(c.angle_min_deg)
        if c.angle_max_deg is not None:
            hi[3:] = np.radians(c.angle_max_deg)
        for i in range(6):
            if lo[i] >= hi[i]:
                name = "mpc.position_min_m" if i < 3 else "mpc.angle_min_deg"
                raise FieldError(
                    f"{name}[{i % 3}]", f"must be below the max of {CHANNELS[i]}", "min < max"
                )
        kw["output_min"], kw["output_max"] = tuple(lo), tuple(hi)
        if "linearization_q_deg" in c.model_fields_set:
            kw["linearization_q"] = (
                None if c.linearization_q_deg is None else tuple(np.radians(c.linearization_q_deg))
            )
    pid = current.pid
    if change.pid is not None:
        gains = {
            k: (
                tuple(getattr(change.pid, k))
                if getattr(change.pid, k) is not None
                else getattr(pid, k)
            )
            for k in ("kp", "ki", "kd")
        }
        try:
            pid = PIDGains(**gains)
        except ValueError as exc:
            raise core_error(exc) from None
    try:
        mpc = m.replace(**kw) if kw else m
        return SimulationConfig(
            controller=change.controller or current.controller,
            plant=change.plant or current.plant,
            mpc=mpc,
            pid=pid,
            plant_dt_s=current.plant_dt_s,
        )
    except ValueError as exc:
        raise core_error(exc) from None


def target_from(body: TargetIn, mpc: MPCConfig) -> np.ndarray:
    pos = [body.x, body.y, body.z]
    for i, name in enumerate(("x", "y", "z")):
        lo, hi = mpc.output_min[i], mpc.output_max[i]
        if not lo <= pos[i] <= hi:
            raise FieldError(
                name,
                f"{pos[i]:g} m is outside the soft output bounds",
                f"a finite number in [{lo:g}, {hi:g}] m",
            )
    return np.array([*pos, *np.radians([body.roll, body.pitch, body.yaw])])


# --------------------------------------------------------------------------- routes
def make_router(ctx) -> APIRouter:
    """Routes over a server context ``ctx`` (``.session``, ``.scene``, ``.comparison``,
    ``.viser_port()``, ``.viewers()``)."""
    router = APIRouter(prefix="/api")
    session = ctx.session

    def state() -> dict:
        s = session.snapshot()
        s["target_deg"] = s["target"][:3] + [math.degrees(v) for v in s["target"][3:]]
        s["y_deg"] = s["y"][:3] + [math.degrees(v) for v in s["y"][3:]]
        s["units"] = {
            "t": "s",
            "q": "rad",
            "qd": "rad/s",
            "u": "rad/s",
            "y": "m, rad (URDF rpy)",
            "target": "m, rad",
            "target_deg": "m, deg",
            "y_deg": "m, deg",
        }
        s["viewers"] = ctx.viewers()
        s["compare"] = ctx.comparison.brief()
        return s

    router.state_fn = state  # the WebSocket reuses it

    @router.get("/state", summary="The live simulation now (SI: m, rad, rad/s, s)")
    def get_state() -> dict:
        return state()

    @router.get("/info", summary="Ports, channels, joint limits, the standard scenario")
    def get_info() -> dict:
        robot = session.robot
        return clean_json(
            {
                "viser_port": ctx.viser_port(),
                "channels": list(CHANNELS),
                "controllers": list(CONTROLLER_NAMES),
                "plants": list(PLANT_KINDS),
                "cost_terms": list(COST_TERMS),
                "joint_speed_limit_deg_s": np.degrees(robot.limits.velocity),
                "sample_time_s": session.sim.config.mpc.sample_time_s,
            }
        )

    @router.post("/target", summary="Set the target: x, y, z [m], roll, pitch, yaw [deg]")
    def post_target(body: TargetIn) -> dict:
        pose = target_from(body, session.sim.config.mpc)
        session.set_target(pose)
        return state()

    @router.post("/controller", summary="Switch the controller live (bumpless)")
    def post_controller(body: ControllerIn) -> dict:
        try:
            session.set_controller(body.name)
        except ValueError as exc:
            raise core_error(exc) from None
        return config_out(session.sim.config, session.robot)

    @router.get("/config", summary="The configuration (degrees at this edge)")
    def get_config() -> dict:
        return config_out(session.sim.config, session.robot)

    @router.put("/config", summary="Change the configuration live; fields left out stay")
    def put_config(body: ConfigIn) -> dict:
        new = merged_config(session.sim.config, body, session.robot)
        try:
            session.configure(new)
        except ValueError as exc:
            raise core_error(exc) from None
        return config_out(session.sim.config, session.robot)

    @router.post("/pause", summary="Pause the live simulation")
    def post_pause() -> dict:
        session.set_paused(True)
        return state()

    @router.post("/resume", summary="Resume the live simulation")
    def post_resume() -> dict:
        session.set_paused(False)
        return state()

    @router.post("/reset", summary="Back to t = 0 at the start joints")
    def post_reset(body: ResetIn | None = None) -> dict:
        start = None
        if body is not None and body.start_deg is not None:
            start = np.radians(body.start_deg)
        try:
            session.reset(start_q=start)
        except ValueError as exc:
            raise core_error(exc) from None
        return state()

    @router.post("/speed", summary="realtime, or as fast as possible")
    def post_speed(body: SpeedIn) -> dict:
        session.set_speed(body.mode)
        return state()

    @router.post("/preset", summary="paper (Tables 1-2) or standard (the standard scenario)")
    def post_preset(body: PresetIn) -> dict:
        session.load_preset(body.name)
        return config_out(session.sim.config, session.robot)

    @router.get("/scene", summary="What the 3D view shows")
    def get_scene() -> dict:
        return ctx.scene.visibility() if ctx.scene else {}

    @router.put("/scene", summary="Show or hide the soft bounds box, trail, predicted path")
    def put_scene(body: SceneIn) -> dict:
        if ctx.scene is not None:
            ctx.scene.set_visibility(
                bounds=body.show_bounds, trail=body.show_trail, prediction=body.show_prediction
            )
            return ctx.scene.visibility()
        return {}

    @router.post(
        "/compare",
        status_code=202,
        summary="Run LMPC, AMPC and NMPC on the current move in the background",
    )
    def post_compare(body: CompareIn | None = None) -> dict:
        duration = body.duration_s if body is not None else STANDARD_DURATION_S
        start_q, target, cfg = session.move_start()
        try:
            ctx.comparison.start(cfg, start_q, target, duration)
        except RuntimeError as exc:
            return JSONResponse(status_code=409, content={"detail": str(exc)})
        return ctx.comparison.summary()

    @router.get("/compare", summary="Progress, and when done Table 3 and the responses")
    def get_compare() -> dict:
        return ctx.comparison.summary()

    @router.get("/report", summary="Download the run (or comparison) as html, json or csv")
    def get_report(
        format: Literal["html", "json", "csv"] = Query("html"),
        source: Literal["run", "compare"] = Query("run"),
    ) -> Response:
        stamp = dt.datetime.now().strftime("%Y%m%d-%H%M%S")
        if source == "compare":
            records = ctx.comparison.records
            if not records:
                raise FieldError(
                    "source",
                    "no comparison has finished yet",
                    "run (or compare after POST /api/compare)",
                )
            title = "MPC Lab comparison"
        else:
            rec = session.recorded_run()
            records = {rec["controller"]: rec}
            title = "MPC Lab run"
        name = f"mpclab-{source}-{stamp}"
        if format == "html":
            body, media = html_report(records, title=title), "text/html"
        elif format == "json":
            body = to_json(records if source == "compare" else next(iter(records.values())))
            media = "application/json"
        else:
            parts = []
            for ctrl, rec in records.items():
                lines = to_csv(rec).splitlines()
                if source == "compare":
                    lines = ["controller," + lines[0]] + [f"{ctrl},{ln}" for ln in lines[1:]]
                parts.append("\n".join(lines) if not parts else "\n".join(lines[1:]))
            body, media = "\n".join(parts) + "\n", "text/csv"
        return Response(
            content=body,
            media_type=media,
            headers={"Content-Disposition": f'attachment; filename="{name}.{format}"'},
        )

    @router.websocket("/stream")
    async def stream(ws: WebSocket, decimate: int = 2):
        """Live increments: ``samples`` messages at 20 Hz (every ``decimate``-th control
        sample: t [s], y [m, rad], target, u [rad/s], cost, solve_time_s), ``state`` at 4 Hz,
        ``config`` whenever it changes."""
        await ws.accept()
        decimate = max(1, min(int(decimate), 50))
        seq = max(session.seq - 1000, 0)
        epoch = None
        config_version = None
        last_state = 0.0
        loop = asyncio.get_running_loop()
        try:
            while True:
                ep, seq, items = session.stream_since(seq)
                if ep != epoch:
                    epoch = ep
                    await ws.send_json({"type": "reset", "epoch": ep})
                items = [it for it in items if it[0] % decimate == 0]
                # in chunks: a catch-up (or a slow client's backlog) encoded in one piece
                # holds the GIL for >10 ms and makes the live loop late
                for k in range(0, len(items), STREAM_CHUNK):
                    part = items[k : k + STREAM_CHUNK]
                    await ws.send_json(
                        clean_json(
                            {
                                "type": "samples",
                                "epoch": ep,
                                "seq": part[-1][0],
                                "t": [it[1] for it in part],
                                "y": [it[2] for it in part],
                                "target": [it[3] for it in part],
                                "u": [it[4] for it in part],
                                "cost": [it[5] for it in part],
                                "solve_time_s": [it[6] for it in part],
                            }
                        )
                    )
                    await asyncio.sleep(0)
                now = loop.time()
                if now - last_state >= STATE_PERIOD_S:
                    last_state = now
                    st = state()
                    await ws.send_json({"type": "state", **st})
                    if st["config_version"] != config_version:
                        config_version = st["config_version"]
                        await ws.send_json(
                            {"type": "config", **config_out(session.sim.config, session.robot)}
                        )
                await asyncio.sleep(STREAM_PERIOD_S)
        except (WebSocketDisconnect, RuntimeError):
            return

    return router
