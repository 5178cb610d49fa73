"""The HTTP and WebSocket API: pydantic schemas at the edge, converted to core's dataclasses.

Every per-session route is defined once (:func:`session_routes`) and served twice: scoped,
``/api/sessions/{key}/...`` on the session whose id (or, on the read routes, follow token)
is ``key``; and unscoped, ``/api/...`` on the server's default session (the shared arm that
scripts and the "join the shared arm" choice use). A follow token on a write route: 403.

Units: SI inside; at this edge positions in m and angles in degrees, as every field name
says (``roll_deg``, ``mv_max_deg_s``). ``GET .../state`` reports the simulation in SI
(m, rad, rad/s, s) as core does.

Every bad input (NaN, inf, missing fields, wrong types, out of range) is answered 422 in
the one error envelope (:mod:`mpclab.app.errors`) and nothing is applied: the new
``SimulationConfig`` is built (core validates it) before the live session is touched.
"""
# no `from __future__ import annotations` here: FastAPI reads the routes' local
# Annotated dependencies (Reader, Writer) from their evaluated annotations

import asyncio
import datetime as dt
import io
import json
import math
import pathlib
import zipfile
from collections.abc import Callable
from dataclasses import dataclass
from typing import Annotated, Any, Literal

import numpy as np
from fastapi import APIRouter, Depends, Header, Path, Query, Request, WebSocket, WebSocketDisconnect
from fastapi.responses import Response
from mpclab.core.controllers import CONTROLLER_NAMES, MPCConfig
from mpclab.core.controllers.config import NMPC_METHODS, QP_SOLVERS, RATE_BOUND_READINGS
from mpclab.core.errors import ConfigError
from mpclab.core.lessons import lessons, run_variant
from mpclab.core.plant import PID_LIMITS, PLANT_KINDS, PIDGains
from mpclab.core.report import (
    COST_TERMS,
    MAX_REPLAY_SAMPLES,
    RunRecordError,
    html_report,
    make_run_record,
    to_csv,
    to_json,
)
from mpclab.core.robot import CHANNELS
from mpclab.core.simulation import STANDARD_DURATION_S, SimulationConfig
from pydantic import AliasChoices, BaseModel, ConfigDict, Field

from .errors import ApiError, FieldError, field_constraints
from .sessions import (
    LIVE_MAX_CONTROL_HORIZON,
    LIVE_MAX_PREDICTION_HORIZON,
    MODES,
    SPEEDS,
    SeatsFull,
    Session,
    clean_json,
    json_bytes,
)
from .workers import UPLOAD_DEADLINE_S, WorkersBusy, parse_replay

DEG = math.pi / 180.0
STREAM_PERIOD_S = 0.05  # the WebSocket pushes increments at 20 Hz
STATE_PERIOD_S = 0.25  # and the state (with the metrics) at 4 Hz
#: With more live streams than this on the server, each stream halves its rates (10 Hz
#: samples, 2 Hz state): the same samples in fewer messages, so a class of 40 fits the
#: loop; one page (or a few) keeps 20 Hz for its plots.
BUSY_STREAMS = 16


def stream_periods(streams: int) -> tuple[float, float]:
    """(samples period, state period) [s] for a server with this many live streams."""
    if streams > BUSY_STREAMS:
        return 2 * STREAM_PERIOD_S, 2 * STATE_PERIOD_S
    return STREAM_PERIOD_S, STATE_PERIOD_S


TABLE_EVERY = 4  # and a race's Table 3 with every 4th state (1 Hz)
STREAM_CHUNK = 100  # samples per message at most (a catch-up goes in several)
#: s a stream's tick waits for the loop's gate at most: it waits on the event loop's thread
STREAM_GATE_WAIT_S = 0.02
REPORT_DEADLINE_S = 120.0  # s a report (or a class's zip) may take in its worker process
LABEL_MAX = 40
LABEL_PATTERN = r"^[\w .,'()\-]*$"
UPLOAD_MAX_BYTES = 32 * 1024 * 1024  # a run record for replay
REPLAY_FRAMES = 2000  # a replay is served decimated to at most this many frames

ControllerName = Literal["lmpc", "ampc", "nmpc"]
ModeName = Literal["race", "lmpc", "ampc", "nmpc"]
PlantKind = Literal["dynamic", "ideal"]
assert set(ControllerName.__args__) == set(CONTROLLER_NAMES)  # one list, checked
assert set(ModeName.__args__) == set(MODES)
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
    prediction_horizon: int | None = Field(
        None,
        ge=1,
        le=LIVE_MAX_PREDICTION_HORIZON,
        description="samples (the live lab's range; offline runs take up to 100)",
    )
    control_horizon: int | None = Field(
        None,
        ge=1,
        le=LIVE_MAX_CONTROL_HORIZON,
        description="samples, <= prediction_horizon (the live lab's range)",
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
    # each list within the widest joint's range here; each joint's own range (core's
    # PID_LIMITS, measured stable: scripts/pid_sweep.py) is checked by core, per joint
    kp: _vec(6, ge=0, le=max(PID_LIMITS["kp"][1])) | None = None
    ki: _vec(6, ge=0, le=max(PID_LIMITS["ki"][1])) | None = None
    kd: _vec(6, ge=0, le=max(PID_LIMITS["kd"][1])) | None = None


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


class SessionIn(BaseModel):
    """A new session: what the student calls it, and a race or one controller."""

    model_config = _EDGE
    label: str = Field("", max_length=LABEL_MAX, pattern=LABEL_PATTERN, description="a name")
    mode: ModeName = Field("ampc", description="race (all three) or one controller")


class LabelIn(BaseModel):
    model_config = _EDGE
    label: str = Field(max_length=LABEL_MAX, pattern=LABEL_PATTERN, description="a name")


class ModeIn(BaseModel):
    model_config = _EDGE
    mode: ModeName = Field(description="race (all three controllers) or one controller")


assert set(SpeedIn.model_fields["mode"].annotation.__args__) == set(SPEEDS)


#: core's field names (ConfigError.field) -> the API's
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


def core_error(exc: ValueError) -> ApiError:
    """Core's ConfigError (field, message) as a 422 on the API's name of that field."""
    if not isinstance(exc, ConfigError):
        return FieldError("body", str(exc))
    name = exc.field
    api = _CORE_TO_API.get(
        name,
        f"mpc.{name}"
        if name in MPCConfigIn.model_fields or name in MPCConfig.__dataclass_fields__
        else name,
    )
    allowed = _CROSS_FIELD_ALLOWED.get(api) or field_constraints(ConfigIn, api.split("."))
    return FieldError(api, exc.message, allowed)


def _pid_allowed(name: str) -> str:
    lo, hi = PID_LIMITS[name]
    unit = {"kp": "N m s/rad", "ki": "N m/rad", "kd": "N m s^2/rad"}[name]
    ranges = ", ".join(
        f"joint {i + 1} [{a:g}, {b:g}]" for i, (a, b) in enumerate(zip(lo, hi, strict=True))
    )
    return f"per joint, in {unit}: {ranges} (measured stable together)"


_CROSS_FIELD_ALLOWED = {
    "pid.kp": _pid_allowed("kp"),
    "pid.ki": _pid_allowed("ki"),
    "pid.kd": _pid_allowed("kd"),
    "mpc.position_min_m": "each below the matching position_max_m",
    "mpc.nmpc_method": "rti or sqp in the live lab (ipopt offline)",
    "mpc.control_horizon": "an integer in [1, min(prediction_horizon, 10)] in the live lab",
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
                if v > limit[i] + 1e-3:  # the URDF's 4.3633 rad/s reads 249.9987 deg/s
                    raise FieldError(
                        f"mpc.mv_max_deg_s[{i}]",
                        f"{v:g} deg/s is above joint {i + 1}'s speed limit",
                        f"a finite number in (0, {limit[i]:.1f}]",
                    )
            kw["mv_max"] = tuple(
                np.minimum(np.radians(c.mv_max_deg_s), robot.limits.velocity)  # 250 -> limit
            )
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
@dataclass
class SessionRef:
    """The session a request acts on, and the caller's role in it."""

    session: Session
    role: str  # "leader" (may write) or "follower" (read-only)


def state_of(ctx, session: Session, role: str = "leader") -> dict:
    """A session's state at the edge: SI as core keeps it, plus degrees where named."""
    s = session.snapshot()
    s["role"] = role
    if role != "leader":  # the id is the session's write key: a follower never sees it
        s["id"] = None
        s.pop("follow_token", None)
    s["target_deg"] = s["target"][:3] + [math.degrees(v) for v in s["target"][3:]]
    if s.get("y") is not None:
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
    s["compare"] = ctx.comparison_of(session).brief()
    return s


def session_refs(manager) -> tuple[Callable[..., SessionRef], Callable[[], SessionRef]]:
    """The two resolutions of a request's session, as dependencies: ``scoped_ref`` (the
    session id or follow token in the path: leader or follower) and ``default_ref`` (the
    shared default session of the unscoped routes, always the leader)."""

    def default_ref() -> SessionRef:
        session = manager.default_session()
        session.touch()  # a script on the unscoped routes keeps the shared arm awake
        return SessionRef(session, "leader")

    def scoped_ref(
        key: str = Path(min_length=1, max_length=64, description="session id or follow token"),
    ) -> SessionRef:
        try:
            session, role = manager.lookup(key)
        except KeyError:
            raise ApiError(
                404,
                "session",
                "no such session (it may have been closed after being idle): reload the page "
                "for a new one",
            ) from None
        return SessionRef(session, role)

    return scoped_ref, default_ref


def leader_of(resolve) -> Callable[..., Session]:
    """A dependency over ``resolve`` that gives the session to a leader, 403 to a follower."""

    def writer(ref: SessionRef = Depends(resolve)) -> Session:
        if ref.role != "leader":
            raise ApiError(
                403, "session", "this link follows a session read-only: it cannot change it"
            )
        return ref.session

    return writer


def session_routes(ctx, resolve) -> APIRouter:
    """Every route that acts on one session, over a dependency ``resolve`` that gives the
    :class:`SessionRef` (scoped by path, or the default session)."""
    router = APIRouter()

    writer = leader_of(resolve)

    Reader = Annotated[SessionRef, Depends(resolve)]
    Writer = Annotated[Session, Depends(writer)]
    build = Depends(ctx.builds.slot)

    def config_of(session: Session) -> dict:
        return config_out(session.config, session.primary.sim.robot)

    @router.get("/state", summary="The live session now (SI: m, rad, rad/s, s)")
    def get_state(ref: Reader) -> dict:
        return state_of(ctx, ref.session, ref.role)

    @router.post("/target", summary="Set the target: x, y, z [m], roll, pitch, yaw [deg]")
    def post_target(body: TargetIn, session: Writer) -> dict:
        session.set_target(target_from(body, session.config.mpc))
        return state_of(ctx, session)

    @router.post(
        "/controller", summary="Switch the controller live (bumpless)", dependencies=[build]
    )
    def post_controller(body: ControllerIn, session: Writer) -> dict:
        try:
            session.set_controller(body.name)
        except ValueError as exc:
            raise core_error(exc) from None
        return config_of(session)

    @router.post(
        "/mode", summary="race (all three controllers) or one controller", dependencies=[build]
    )
    def post_mode(body: ModeIn, session: Writer) -> dict:
        session.set_mode(body.mode)
        return state_of(ctx, session)

    @router.get("/config", summary="The configuration (degrees at this edge)")
    def get_config(ref: Reader) -> dict:
        return config_of(ref.session)

    @router.put(
        "/config",
        summary="Change the configuration live; fields left out stay",
        dependencies=[build],
    )
    def put_config(body: ConfigIn, session: Writer) -> dict:
        new = merged_config(session.config, body, session.primary.sim.robot)
        try:
            session.configure(new)
        except ValueError as exc:
            raise core_error(exc) from None
        return config_of(session)

    @router.post("/pause", summary="Pause the live session")
    def post_pause(session: Writer) -> dict:
        session.set_paused(True)
        return state_of(ctx, session)

    @router.post("/resume", summary="Resume the live session")
    def post_resume(session: Writer) -> dict:
        session.set_paused(False)
        return state_of(ctx, session)

    @router.post(
        "/reset",
        summary="Back to t = 0 at the start joints; counters restart",
        dependencies=[build],
    )
    def post_reset(session: Writer, body: ResetIn | None = None) -> dict:
        start = None
        if body is not None and body.start_deg is not None:
            start = np.radians(body.start_deg)
        try:
            session.reset(start_q=start)
        except ValueError as exc:
            raise core_error(exc) from None
        return state_of(ctx, session)

    @router.post("/speed", summary="realtime, or as fast as possible")
    def post_speed(body: SpeedIn, session: Writer) -> dict:
        session.set_speed(body.mode)
        return state_of(ctx, session)

    @router.post(
        "/preset",
        summary="paper (Tables 1-2) or standard (the standard scenario)",
        dependencies=[build],
    )
    def post_preset(body: PresetIn, session: Writer) -> dict:
        session.load_preset(body.name)
        return config_of(session)

    @router.put("/label", summary="The session's name, as the teacher's list shows it")
    def put_label(body: LabelIn, session: Writer) -> dict:
        session.set_label(body.label.strip())
        return {"label": session.label}

    @router.get("/scene", summary="What this session's 3D view shows")
    def get_scene(ref: Reader) -> dict:
        return ctx.scene_visibility(ref.session)

    @router.put("/scene", summary="Show or hide the soft bounds box, trail, predicted path")
    def put_scene(body: SceneIn, session: Writer) -> dict:
        # the leader's: it is kept per session, so a follower's choice changed the
        # leader's 3D view too
        return ctx.set_scene_visibility(
            session,
            bounds=body.show_bounds,
            trail=body.show_trail,
            prediction=body.show_prediction,
        )

    @router.get("/table", summary="Table 3 of a race's current move (null: too short yet)")
    def get_table(ref: Reader) -> dict:
        return {"table": ref.session.table() if len(ref.session.lanes) > 1 else None}

    @router.post(
        "/compare",
        status_code=202,
        summary="Run LMPC, AMPC and NMPC on the current move in the background",
        dependencies=[ctx.rate_limits.limit("compare", "6/minute")],
    )
    def post_compare(session: Writer, body: CompareIn | None = None) -> dict:
        duration = body.duration_s if body is not None else STANDARD_DURATION_S
        start_q, target, cfg = session.current_move()
        comparison = ctx.comparison_of(session)
        try:
            ctx.start_comparison(comparison, cfg, start_q, target, duration)
        except RuntimeError as exc:
            raise ApiError(409, "compare", str(exc)) from None
        return comparison.summary()

    @router.get("/compare", summary="Progress, and when done Table 3 and the responses")
    def get_compare(ref: Reader) -> dict:
        return ctx.comparison_of(ref.session).summary()

    @router.get(
        "/report",
        summary="Download the run (or comparison) as html, json or csv",
        dependencies=[ctx.rate_limits.limit("report", "30/minute")],
    )
    async def get_report(
        ref: Reader,
        format: Literal["html", "json", "csv"] = Query("html"),
        source: Literal["run", "compare"] = Query("run"),
    ) -> Response:
        session = ref.session
        views, records = None, None
        if source == "compare":
            records = ctx.comparison_of(session).records
            if not records:
                raise FieldError(
                    "source",
                    "no comparison has finished yet",
                    "run (or compare after POST compare)",
                )
        else:
            views = session.record_views()
        who = (session.label, session.id)
        body, media, name = await in_worker(ctx, render_report, who, views, records, format, source)
        return Response(
            content=body,
            media_type=media,
            headers={"Content-Disposition": f'attachment; filename="{name}.{format}"'},
        )

    @router.post("/runs", summary="Keep the current move as a run to replay")
    def post_run(session: Writer) -> dict:
        run = session.save_run()
        if run is None:
            raise FieldError("runs", "the current move is too short to keep (20 samples at least)")
        return {"id": run["id"], "label": run["label"]}

    @router.get("/runs/{run_id}", summary="A kept run, decimated for replay (joints in rad)")
    async def get_run(
        ref: Reader,
        run_id: int = Path(ge=1),
        start: int = Query(0, ge=0, description="first sample"),
        frames: int = Query(REPLAY_FRAMES, ge=2, le=REPLAY_FRAMES, description="at most"),
    ) -> Response:
        run = ref.session.run(run_id)
        if run is None:
            raise ApiError(404, "run_id", f"no run {run_id} in this session")
        body = await asyncio.to_thread(lambda: json.dumps(replay_of(run, start, frames)))
        return Response(content=body, media_type="application/json")

    @router.post(
        "/replay",
        summary="Upload a run record (JSON, as `mpclab run --out` writes) to replay",
        openapi_extra={"x-max-body-bytes": UPLOAD_MAX_BYTES},
        dependencies=[ctx.rate_limits.limit("upload", "10/minute", charge_refused=True)],
    )
    async def post_replay(request: Request, session: Writer) -> dict:
        raw = await request.body()
        try:  # in a worker process: json of 30 MB would hold the GIL here for seconds
            lanes = await ctx.workers.run(UPLOAD_DEADLINE_S, parse_replay, raw, MAX_REPLAY_SAMPLES)
        except RunRecordError as exc:
            raise FieldError(
                exc.field, exc.message, "a run record (schema mpclab.run/1) or a comparison"
            ) from None
        except (TypeError, ValueError, KeyError, AttributeError) as exc:  # a shape not foreseen
            raise FieldError(
                "body",
                f"not a run record: {type(exc).__name__}: {str(exc)[:200]}",
                "a run record (schema mpclab.run/1) or a comparison",
            ) from None
        except WorkersBusy as exc:  # never tried: the server is busy, not the file bad
            raise ApiError(
                503, "body", f"the file was not read: {exc}", headers={"Retry-After": "5"}
            ) from None
        except TimeoutError:
            raise ApiError(
                422, "body", f"the file could not be read within {UPLOAD_DEADLINE_S:g} s"
            ) from None
        except MemoryError as exc:  # the worker ended (out of memory): nothing was kept
            raise ApiError(503, "body", f"{exc}; nothing was kept, try again") from None
        names = ", ".join(lanes)
        run = session.add_run(f"uploaded ({names})", lanes)
        ctx.sessions.bound_runs()
        return {
            "id": run["id"],
            "label": run["label"],
            "samples": int(sum(len(lane["t"]) for lane in lanes.values())),
            "lanes": list(lanes),
        }

    @router.post("/lessons/{lesson_id}/start", summary="Start a guided lesson live")
    def start_lesson(lesson_id: str, session: Writer) -> dict:
        session.start_lesson(lesson_by_id(lesson_id))
        return state_of(ctx, session)

    @router.post(
        "/lessons/{lesson_id}/variants",
        summary="Run the lesson's variants and keep them as runs to replay",
        dependencies=[ctx.rate_limits.limit("lesson variants", "6/minute")],
    )
    async def lesson_variants(lesson_id: str, session: Writer) -> dict:
        lesson = lesson_by_id(lesson_id)
        # one lesson's variants at a time, server-wide: they run in this process (~0.1 s of
        # simulation a lesson; a worker process would take ~1.5 s of CPU to start), so a
        # class clicking at once shares the loop's GIL with one of them, not forty
        async with ctx.variants_lock:
            records = await asyncio.to_thread(
                lambda: {v.label: run_variant(lesson, v) for v in lesson.variants}
            )
        ok, text = lesson.check(records)
        ids = []
        for label, rec in records.items():
            lanes = {
                rec["controller"]: {
                    "t": np.asarray(rec["t"], float),
                    "q": np.asarray(rec["q"], float),
                    "y": np.asarray(rec["y"], float),
                    "target": np.asarray(rec["target"], float),
                }
            }
            run = session.add_run(
                f"{lesson.id}: {label}",
                lanes,
                {"check": {"ok": ok, "text": text}, "answer": lesson.answer},
            )
            ids.append({"id": run["id"], "label": run["label"]})
        return {"runs": ids, "check": {"ok": ok, "text": text}, "answer": lesson.answer}

    @router.websocket("/stream")
    async def stream(ws: WebSocket, ref: Reader, decimate: int = 2):
        """Live increments: ``samples`` messages at 20 Hz (every ``decimate``-th control
        sample: t [s], y [m, rad], target, u [rad/s], cost, solve_time_s; per lane in
        ``lanes``), ``state`` at 4 Hz, ``config`` whenever it changes, ``table`` (a race's
        Table 3) at 1 Hz."""
        session = ref.session
        await ws.accept()
        session.stream_opened()

        async def send(message: dict) -> None:  # orjson: numpy as numbers, NaN as null
            await ws.send_text(json_bytes(message).decode())

        decimate = max(1, min(int(decimate), 50))
        seq = max(session.seq - 1000, 0)
        epoch = None
        config_version = None
        last_state = 0.0
        states = 0
        loop = asyncio.get_running_loop()
        next_tick = loop.time()
        try:
            while True:
                # the tick's reading and encoding wait for the end of the loop's turn
                # (its gate), so that a turn is not cut by the GIL passing to this thread;
                # this blocks the event loop, so at most STREAM_GATE_WAIT_S: past it the
                # tick is skipped (the next one reads from the same sample)
                if not session.gate.acquire(timeout=STREAM_GATE_WAIT_S):
                    next_tick = loop.time()
                    await asyncio.sleep(stream_periods(ctx.guard_stats.stream_clients)[0])
                    continue
                try:
                    ep, seq, items = session.stream_since(seq, every=decimate)
                    reset = ep != epoch
                    # in chunks: a catch-up (or a slow client's backlog) encoded in one
                    # piece holds the GIL for >10 ms and makes the live loop late
                    first = samples_message(ep, items[:STREAM_CHUNK]) if items else None
                    first_text = json_bytes(first).decode() if first else None
                finally:
                    session.gate.release()
                if reset:
                    epoch = ep
                    await send({"type": "reset", "epoch": ep})
                if first_text is not None:
                    await ws.send_text(first_text)
                for k in range(STREAM_CHUNK, len(items), STREAM_CHUNK):
                    await asyncio.sleep(0)
                    await send(samples_message(ep, items[k : k + STREAM_CHUNK]))
                now = loop.time()
                period, state_period = stream_periods(ctx.guard_stats.stream_clients)
                if now - last_state >= state_period:
                    session.touch()  # seen, whether its state goes now or with a later tick
                if now - last_state >= state_period and session.gate.acquire(
                    timeout=STREAM_GATE_WAIT_S
                ):
                    last_state = now
                    try:
                        st = state_of(ctx, session, ref.role)
                    finally:
                        session.gate.release()
                    await send({"type": "state", **st})
                    if st["config_version"] != config_version:
                        config_version = st["config_version"]
                        await send(
                            {
                                "type": "config",
                                **config_out(session.config, session.primary.sim.robot),
                            }
                        )
                    states += 1
                    if len(session.lanes) > 1 and states % TABLE_EVERY == 0:
                        table = await asyncio.to_thread(session.table)
                        await send({"type": "table", "table": table})
                next_tick += period  # a fixed schedule (20 Hz), not a sleep after the work
                await asyncio.sleep(max(0.0, next_tick - loop.time()))
                if loop.time() - next_tick > period:
                    next_tick = loop.time()  # fell behind: no burst
        except (WebSocketDisconnect, RuntimeError):
            return
        finally:  # the tab closed (or moved on): its seat is freed soon unless it comes back
            session.stream_closed()

    return router


def samples_message(epoch: int, part: list) -> dict:
    """A stream message of samples: the first (primary) lane's at the top level, and every
    lane in ``lanes`` when there are several (a race). Values stay numpy: the encoder
    (``json_bytes``) writes them, NaN as null. A controller switch renames a single
    session's lane mid-stream: each sample's own first lane is the primary one."""

    def fields(rows: list) -> dict:
        return {
            "y": [r[0] for r in rows],
            "target": [r[1] for r in rows],
            "u": [r[2] for r in rows],
            "cost": [r[3] for r in rows],
            "solve_time_s": [r[4] for r in rows],
            "iterations": [r[5] for r in rows],
            "slack": [r[6] for r in rows],
            "mv_at_bound": [r[7] for r in rows],
            "rate_at_bound": [r[8] for r in rows],
            "fallback": [r[9] for r in rows],  # 0 none, 1 shifted, 2 decelerate
        }

    message = {
        "type": "samples",
        "epoch": epoch,
        "seq": part[-1][0] if part else 0,
        "t": [it[1] for it in part],
        **fields([next(iter(it[2].values())) for it in part]),
    }
    if part and len(part[-1][2]) > 1:  # a race: the lanes every sample of the part has
        names = [n for n in part[-1][2] if all(n in it[2] for it in part)]
        message["lanes"] = {n: fields([it[2][n] for it in part]) for n in names}
    return message


def lesson_by_id(lesson_id: str):
    known = {item.id: item for item in lessons()}
    lesson = known.get(lesson_id)
    if lesson is None:
        raise ApiError(404, "lesson_id", f"no lesson {lesson_id!r}", "one of " + ", ".join(known))
    return lesson


def replay_of(run: dict, start: int = 0, frames: int = REPLAY_FRAMES) -> dict:
    """A kept run for replay: per lane t [s], q [rad] (6), y, target, decimated evenly to at
    most ``frames`` frames from sample ``start`` (``samples``: the lane's full length)."""
    lanes = {}
    for name, lane in run["lanes"].items():
        n = len(lane["t"])
        first = min(max(start, 0), max(n - 1, 0))
        step = max(1, -(-(n - first) // max(frames - 1, 1)))  # and the last: <= frames
        idx = np.unique(np.r_[np.arange(first, n, step), n - 1]) if n else np.zeros(0, int)
        target = lane["target"]
        lanes[name] = {
            "samples": n,
            "every": step,
            "t": lane["t"][idx],
            "q": lane["q"][idx],
            "y": lane["y"][idx],
            "target": target if target.ndim == 1 else target[-1],
        }
    return clean_json(
        {
            "id": run["id"],
            "label": run["label"],
            "lanes": lanes,
            "check": run.get("check"),
            "answer": run.get("answer"),
        }
    )


def report_body(
    who: tuple[str, str], records: dict, format: str, source: str, plotly_js: bool | str = True
) -> tuple[Any, str, str]:
    """(body, media type, file name without extension) of a session's report; ``who``: the
    session's (label, id); ``plotly_js``: as :func:`core.report.html_report` takes it."""
    session_label, session_id = who
    stamp = dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    label = session_label or session_id[:6]
    # ASCII only: the name goes into a Content-Disposition header, which is Latin-1
    safe = "".join(c if (c.isascii() and c.isalnum()) or c in "-_" else "-" for c in label)[:40]
    name = f"mpclab-{safe}-{source}-{stamp}"
    title = f"MPC Lab {'comparison' if source == 'compare' or len(records) > 1 else 'run'}: {label}"
    if format == "html":
        by = session_label or f"session {session_id[:6]}"
        return html_report(records, title=title, who=by, plotly_js=plotly_js), "text/html", name
    if format == "json":
        body = to_json(records if len(records) > 1 else next(iter(records.values())))
        return body, "application/json", name
    parts = []
    for ctrl, rec in records.items():
        lines = to_csv(rec).splitlines()
        if len(records) > 1:
            lines = ["controller," + lines[0]] + [f"{ctrl},{ln}" for ln in lines[1:]]
        parts.append("\n".join(lines) if not parts else "\n".join(lines[1:]))
    return "\n".join(parts) + "\n", "text/csv", name


async def worker_call(workers, deadline_s: float, status: int, field: str, what: str, fn, *args):
    """``fn(*args)`` in a pool of worker processes (:class:`app.workers.Workers`); past its
    deadline, or its worker gone (out of memory: the next call gets a new one), an
    :class:`ApiError` of ``status`` naming ``field``, ``what`` saying what could not be done."""
    try:
        return await workers.run(deadline_s, fn, *args)
    except WorkersBusy as exc:  # never tried: the server is busy
        raise ApiError(503, field, f"{what}: {exc}", headers={"Retry-After": "5"}) from None
    except TimeoutError:
        raise ApiError(status, field, f"{what} within {deadline_s:g} s") from None
    except MemoryError as exc:
        raise ApiError(status, field, f"{exc}; try again") from None


async def in_worker(ctx, fn, *args):
    """``fn(*args)`` in the server's worker process: reports (a class's zip, made here, held
    the GIL for seconds and resynced every session, measured in the class soak)."""
    return await worker_call(
        ctx.report_workers,
        REPORT_DEADLINE_S,
        503,
        "report",
        "the report could not be made",
        fn,
        *args,
    )


def render_report(
    who: tuple[str, str],
    views: dict | None,
    records: dict | None,
    format: str,
    source: str,
    plotly_js: bool | str = True,
) -> tuple[Any, str, str]:
    """report_body of a session's record views (or of finished records), in a worker
    process: the records and the report are made there, off the loop's GIL."""
    if records is None:
        records = {name: make_run_record(view) for name, view in (views or {}).items()}
    return report_body(who, records, format, source, plotly_js)


def render_reports_zip(jobs: list[tuple[tuple[str, str], dict]]) -> bytes:
    """One zip of every session's HTML report (``jobs``: (label, id), record views), in a
    worker process; the reports read Plotly.js from the one ``plotly.min.js`` in the zip
    (inlined in each, a class's zip held 40 copies of its 3.6 MB)."""
    import plotly

    js = pathlib.Path(plotly.__file__).resolve().parent / "package_data" / "plotly.min.js"
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        zf.write(js, "plotly.min.js")
        for who, views in jobs:
            body, _, name = render_report(who, views, None, "html", "run", "directory")
            zf.writestr(f"{name}.html", body)
    return buf.getvalue()


def make_router(ctx) -> APIRouter:
    """The whole API over a server context ``ctx`` (``.sessions``, ``.teacher_token``,
    ``.rate_limits``, ``.builds``, comparisons, scene visibility, ``.viewers()``)."""
    manager = ctx.sessions
    router = APIRouter(prefix="/api")

    scoped_ref, default_ref = session_refs(manager)

    def is_teacher(request: Request) -> bool:
        token = request.headers.get("x-teacher-token") or request.query_params.get("token")
        return ctx.is_teacher_token(token)

    def teacher(
        token: str | None = Query(None, description="the teacher token `mpclab serve` printed"),
        x_teacher_token: str | None = Header(None),
    ) -> None:
        if not ctx.is_teacher_token(x_teacher_token or token):
            raise ApiError(
                403, "token", "the teacher's view needs the token `mpclab serve` printed"
            )

    @router.post(
        "/sessions",
        status_code=201,
        summary="A session of your own: {id, follow_token}",
        dependencies=[ctx.rate_limits.limit("new session", "20/minute", exempt=is_teacher)],
    )
    def create_session(request: Request, body: SessionIn | None = None) -> dict:
        body = body or SessionIn()
        owner = request.client.host if request.client else ""
        try:
            session = manager.create(
                owner=owner, exempt=is_teacher(request), mode=body.mode, label=body.label.strip()
            )
        except SeatsFull as exc:
            raise ApiError(
                429 if exc.per_client else 503, "session", str(exc), headers={"Retry-After": "10"}
            ) from None
        return {
            "id": session.id,
            "follow_token": session.follow_token,
            "label": session.label,
            "mode": session.mode,
        }

    @router.get(
        "/sessions",
        summary="Every live session (the teacher's view; token)",
        dependencies=[Depends(teacher)],
    )
    def list_sessions() -> dict:
        return {
            "server": manager.server_state(),
            "sessions": [s.summary() for s in manager.sessions()],
        }

    @router.get("/sessions/{key}", summary="A session: your role in it, its label and mode")
    def session_info(ref: SessionRef = Depends(scoped_ref)) -> dict:
        s = ref.session
        out = {
            "id": s.id if ref.role == "leader" else None,
            "role": ref.role,
            "label": s.label,
            "mode": s.mode,
        }
        if ref.role == "leader":
            out["follow_token"] = s.follow_token
        return out

    @router.delete("/sessions/{key}", summary="Close a session (its seat is freed)")
    def close_session(ref: SessionRef = Depends(scoped_ref)) -> dict:
        if ref.role != "leader":
            raise ApiError(403, "session", "a follower cannot close the session it follows")
        manager.remove(ref.session.id)
        return {"closed": True}

    router.include_router(session_routes(ctx, scoped_ref), prefix="/sessions/{key}")
    router.include_router(session_routes(ctx, default_ref))

    @router.get("/server", summary="Seats used and allowed, and the scheduler's counters")
    def get_server() -> dict:
        return clean_json(manager.server_state())

    @router.get("/info", summary="Ports, channels, controllers, joint limits, sample time")
    def get_info() -> dict:
        from mpclab.core.robot import Robot

        robot = Robot(manager.model)
        return clean_json(
            {
                "viser_port": ctx.viser_port(),
                "channels": list(CHANNELS),
                "controllers": list(CONTROLLER_NAMES),
                "modes": list(MODES),
                "plants": list(PLANT_KINDS),
                "cost_terms": list(COST_TERMS),
                "joint_speed_limit_deg_s": np.degrees(robot.limits.velocity),
                "sample_time_s": MPCConfig().sample_time_s,
                "seats_allowed": manager.max_sessions,
            }
        )

    @router.get("/lessons", summary="The guided lessons")
    def list_lessons() -> list[dict]:
        return [clean_json(lesson.to_dict()) for lesson in lessons()]

    @router.post(
        "/teacher/pause-all", summary="Pause every session (token)", dependencies=[Depends(teacher)]
    )
    def pause_all() -> dict:
        sessions = manager.sessions()
        for s in sessions:
            s.set_paused(True)
        return {"paused": len(sessions)}

    @router.post(
        "/teacher/resume-all",
        summary="Resume every session (token)",
        dependencies=[Depends(teacher)],
    )
    def resume_all() -> dict:
        resumed = 0
        for s in manager.sessions():
            try:
                s.set_paused(False)
                resumed += 1
            except ConfigError:  # stopped by a fault: Reset starts it again
                pass
        return {"resumed": resumed}

    @router.post(
        "/teacher/reset-all",
        summary="Reset every session to t = 0 (token)",
        dependencies=[Depends(teacher)],
    )
    def reset_all() -> dict:
        sessions = manager.sessions()
        for s in sessions:
            s.reset()
        return {"reset": len(sessions)}

    @router.get(
        "/teacher/reports.zip",
        summary="Every session's HTML report in one zip (token)",
        dependencies=[Depends(teacher), ctx.rate_limits.limit("reports zip", "6/minute")],
    )
    async def reports_zip() -> Response:
        jobs = [((s.label, s.id), s.record_views()) for s in manager.sessions()]
        data = await in_worker(ctx, render_reports_zip, jobs)
        stamp = dt.datetime.now().strftime("%Y%m%d-%H%M%S")
        return Response(
            content=data,
            media_type="application/zip",
            headers={"Content-Disposition": f'attachment; filename="mpclab-reports-{stamp}.zip"'},
        )

    return router
