"""The classroom: many independent sessions on one server, each racing LMPC, AMPC and NMPC
(or running one of them) on its own arm, with read-only followers, guided lessons and replay.

Every browser tab on ``/classroom`` creates a session (``POST /api/classroom/sessions``): its
own :class:`core.race.Race`, target, configuration and runs, stepped in real time by its own
loop thread (the schedule of :mod:`app.session`: step k starts at ``t0 + k T``; a slip of more
than one period counts as late). The session id is the writer's key; the ``follow_token`` is
a read-only key for a share link: the same state, and 403 on every write.

A cap (``MPCLAB_MAX_SESSIONS``, default 8) bounds the live sessions: beyond it, 503 with a
message the page shows. A session with no request for ``MPCLAB_IDLE_PAUSE_S`` (default 60 s)
is paused; after ``MPCLAB_IDLE_REAP_S`` (default 300 s) it is removed.

The arms are drawn by the page on a canvas (side and top projections) from the joint
positions sent here (forward kinematics on the server), so sessions never share a 3D scene.
"""

from __future__ import annotations

import collections
import itertools
import math
import os
import secrets
import threading
import time

import numpy as np
import pinocchio as pin
from fastapi import APIRouter, HTTPException, Request
from fastapi.responses import FileResponse, JSONResponse
from mpclab.core.controllers import CONTROLLER_NAMES, MPCConfig
from mpclab.core.lessons import lessons, run_variant
from mpclab.core.metrics import run_metrics
from mpclab.core.race import Race
from mpclab.core.report import (
    COST_TERMS,
    RunRecordError,
    load_run_record,
    move_start,
    table3_rows,
)
from mpclab.core.robot import Robot
from mpclab.core.simulation import STANDARD_START_DEG, STANDARD_TARGET, SimulationConfig
from pydantic import BaseModel, ConfigDict, Field

from . import static_dir
from .session import RESYNC_S, clean_json

DEG = math.pi / 180.0
MODES = ("race", *CONTROLLER_NAMES)
STREAM_EVERY = 5  # one streamed sample per 5 control steps (20 Hz)
STREAM_KEEP = 600  # streamed samples kept (30 s)
MOVE_MAX_STEPS = 6000  # a move's recorder keeps at most 60 s (then its older half goes)
RUNS_KEEP = 6  # finished runs kept per session
REPLAY_EVERY = 4  # replay frames: one per 4 samples (25 Hz)
TABLE_PERIOD_S = 1.0
_RECORDER_LISTS = (
    "t",
    "q",
    "qd",
    "u",
    "y",
    "target",
    "solve_time_s",
    "status",
    "ok",
    "fallback",
    "iterations",
    "cost",
    "slack",
    "mv_at_bound",
    "rate_at_bound",
)
_METRIC_LISTS = (
    "t",
    "y",
    "target",
    "solve_time_s",
    "ok",
    "fallback",
    "slack",
    "mv_at_bound",
    "rate_at_bound",
    "status",
)


def _env_float(name: str, default: float) -> float:
    try:
        return float(os.environ.get(name, default))
    except ValueError:
        return default


class Kinematics:
    """Joint origins and the tool point of the arm, for drawing (thread-safe)."""

    def __init__(self, robot: Robot):
        self.model = robot.model
        self._pin = robot.model.model
        self._data = self._pin.createData()
        self._lock = threading.Lock()

    def points(self, q) -> list[list[float]]:
        q = np.asarray(q, float)
        with self._lock:
            pin.framesForwardKinematics(self._pin, self._data, q)
            pts = [[0.0, 0.0, 0.0]]
            pts += [self._data.oMi[j].translation.tolist() for j in range(1, self._pin.njoints)]
            pts.append(self._data.oMf[self.model.tool_frame_id].translation.tolist())
        return [[round(v, 4) for v in p] for p in pts]


class ClassSession:
    """One classroom session: a race (or a single lane) in its own real-time loop."""

    def __init__(self, manager: ClassroomManager, sid: str, follow_token: str):
        self.manager = manager
        self.id = sid
        self.follow_token = follow_token
        self.lock = threading.RLock()
        self.mode = "race"
        self.race = self._new_race(CONTROLLER_NAMES)
        self.paused = False
        self.idle_paused = False
        self.last_seen = time.monotonic()
        self.created = time.time()
        self.epoch = 0
        self.seq = 0
        self.steps = 0
        self.late_steps = 0
        self.max_lag_s = 0.0
        self.resyncs = 0
        self._stream: collections.deque = collections.deque(maxlen=STREAM_KEEP)
        self._latest: dict = {}
        self.runs: list[dict] = []
        self._run_ids = itertools.count(1)
        self.lesson: dict | None = None  # {id, t0, schedule, end, saved}
        self._table = None
        self._table_time = 0.0
        self._resync = True
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"classroom-{sid[:6]}", daemon=True)

    def _new_race(self, controllers, config=None, start_q=None, target=None) -> Race:
        return Race(
            config,
            robot=Robot(self.manager.robot.model),
            start_q=np.radians(STANDARD_START_DEG) if start_q is None else start_q,
            target=STANDARD_TARGET if target is None else target,
            controllers=controllers,
        )

    # ------------------------------------------------------------------ loop
    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._wake.set()
        if self._thread.is_alive() and self._thread is not threading.current_thread():
            self._thread.join(2.0)

    def _run(self) -> None:
        T = 0.01
        t0, k = time.perf_counter(), 0
        while not self._stop.is_set():
            if self.paused or self.idle_paused:
                self._wake.wait(0.05)
                self._wake.clear()
                self._resync = True
                continue
            now = time.perf_counter()
            if self._resync:
                t0, k, self._resync = now, 0, False
            lag = now - (t0 + k * T)
            if lag > RESYNC_S:
                self.resyncs += 1
                t0, k, lag = now, 0, 0.0
            if lag > T:
                self.late_steps += 1
            self.max_lag_s = max(self.max_lag_s, lag)
            with self.lock:
                self._step_locked()
            k += 1
            delay = t0 + k * T - time.perf_counter()
            if delay > 0:
                self._wake.wait(delay)
                self._wake.clear()

    def _step_locked(self) -> None:
        samples = self.race.step()
        self.steps += 1
        self._latest = samples
        if self.steps % STREAM_EVERY == 0:
            self.seq += 1
            first = next(iter(samples.values()))
            self._stream.append(
                (
                    self.seq,
                    round(first.t, 3),
                    {
                        name: (
                            [round(v, 5) for v in s.y[:3]],
                            round(s.record.solve_time_s * 1e3, 3),
                        )
                        for name, s in samples.items()
                    },
                )
            )
        for sim in self.race.lanes.values():
            rec = sim.recorder
            if len(rec) > MOVE_MAX_STEPS:
                half = len(rec) // 2
                for name in _RECORDER_LISTS:
                    del getattr(rec, name)[:half]
                sim.target_changes[:] = [(rec.t[0], 0)]
        lesson = self.lesson
        if lesson is not None:
            t = self.race.t
            while lesson["schedule"] and lesson["schedule"][0][0] <= t + 1e-9:
                _, pose = lesson["schedule"].pop(0)
                self._set_target_locked(pose, save=False)
            if not lesson["saved"] and t >= lesson["end"]:
                lesson["saved"] = True
                self._save_run_locked(f"lesson {lesson['id']} (live)", start=0)

    # ------------------------------------------------------------------ changes
    def touch(self) -> None:
        self.last_seen = time.monotonic()
        if self.idle_paused:
            self.idle_paused = False
            self._wake.set()

    def _save_run_locked(self, label: str, start: int | None = None) -> dict | None:
        lanes = {}
        for name, sim in self.race.lanes.items():
            rec = sim.recorder
            if len(rec) < 20:
                return None
            i0 = 0 if start is None else start
            lanes[name] = {
                "t": list(rec.t[i0:]),
                "q": [x.tolist() for x in rec.q[i0:]],
                "y": [x.tolist() for x in rec.y[i0:]],
                "target": rec.target[-1].tolist(),
            }
        return self._add_run(label, lanes)

    def _add_run(self, label: str, lanes: dict, extra: dict | None = None) -> dict:
        run = {
            "id": next(self._run_ids),
            "label": label,
            "lanes": lanes,
            "time": time.time(),
            **(extra or {}),
        }
        self.runs.append(run)
        del self.runs[:-RUNS_KEEP]
        return run

    def _set_target_locked(self, pose, save: bool = True) -> None:
        if save:
            self._save_run_locked(f"move to ({pose[0]:.2f}, {pose[1]:.2f}, {pose[2]:.2f})")
        for sim in self.race.lanes.values():  # each move records from its own start
            sim.recorder = type(sim.recorder)()
            sim.target_changes[:] = [(sim.t, 0)]
        self.race.set_target(pose)
        for sim in self.race.lanes.values():
            sim.target_changes[:] = [(sim.t, 0)]
        self._table = None

    def set_target(self, pose) -> None:
        with self.lock:
            self.lesson = None
            self._set_target_locked(pose)
        self._wake.set()

    def set_mode(self, mode: str) -> None:
        controllers = CONTROLLER_NAMES if mode == "race" else (mode,)
        with self.lock:
            first = next(iter(self.race.lanes.values()))
            race = self._new_race(
                controllers, config=first.config, start_q=first.plant.q.copy(), target=first.target
            )
            self.race, self.mode = race, mode
            self._after_reset_locked()

    def reset(self, config: SimulationConfig | None = None, start_q=None, target=None) -> None:
        with self.lock:
            first = next(iter(self.race.lanes.values()))
            cfg = config if config is not None else first.config
            self.race = self._new_race(
                tuple(self.race.lanes), config=cfg, start_q=start_q, target=target
            )
            self._after_reset_locked()

    def _after_reset_locked(self) -> None:
        self._stream.clear()
        self._latest = {}
        self._table = None
        self.epoch += 1
        self._resync = True
        self._wake.set()

    def set_paused(self, paused: bool) -> None:
        with self.lock:
            self.paused = paused
            self._resync = True
        self._wake.set()

    def start_lesson(self, lesson) -> None:
        cfg = lesson.simulation_config()
        targets = lesson.targets_si()
        with self.lock:
            self.reset(config=cfg, start_q=lesson.start_q(), target=targets[0][1])
            self.lesson = {
                "id": lesson.id,
                "schedule": list(targets[1:]),
                "end": lesson.duration_s,
                "saved": False,
            }

    # ------------------------------------------------------------------ reading
    def table(self) -> list[dict] | None:
        now = time.monotonic()
        if self._table is not None and now - self._table_time < TABLE_PERIOD_S:
            return self._table
        # the session's loop waits for its lock: take only a shallow copy of the current
        # move's samples under it (the metrics over a minute of a race took 50-300 ms)
        with self.lock:
            if any(len(sim.recorder) < 2 for sim in self.race.lanes.values()):
                return None
            moves = {}
            for name, sim in self.race.lanes.items():
                start = move_start(sim)
                moves[name] = (
                    {k: getattr(sim.recorder, k)[start:] for k in _METRIC_LISTS},
                    sim.config.mpc.sample_time_s,
                )
        records = {}
        for name, (m, T) in moves.items():
            records[name] = {
                "metrics": run_metrics(
                    m["t"],
                    m["y"],
                    m["target"],
                    m["solve_time_s"],
                    T,
                    ok=m["ok"],
                    fallback=m["fallback"],
                    slack=m["slack"],
                    mv_at_bound=m["mv_at_bound"],
                    rate_at_bound=m["rate_at_bound"],
                    status=m["status"],
                )
            }
        self._table, self._table_time = clean_json(table3_rows(records)), now
        return self._table

    def state(self, since: int = 0, with_table: bool = False) -> dict:
        kin = self.manager.kinematics
        with self.lock:
            items = [s for s in self._stream if s[0] > since]
            lanes = {}
            for name, sim in self.race.lanes.items():
                s = self._latest.get(name)
                q = sim.plant.q.copy()
                rec = s.record if s is not None else None
                lanes[name] = {
                    "q": q,
                    "y": s.y if s is not None else sim.robot.pose(q),
                    "cost": {k: (rec.cost.get(k, 0.0) if rec else 0.0) for k in COST_TERMS},
                    "slack": rec.slack if rec else 0.0,
                    "mv_at_bound": rec.mv_at_bound if rec else 0,
                    "rate_at_bound": rec.rate_at_bound if rec else 0,
                    "solve_ms": rec.solve_time_s * 1e3 if rec else None,
                    "status": rec.status if rec else None,
                    "ok": rec.ok if rec else True,
                    "fallback": rec.fallback if rec else None,
                }
            first = next(iter(self.race.lanes.values()))
            mpc = first.config.mpc
            mv_max = first.controller.mv_max
            du_max = first.controller.du_max
            out = {
                "mode": self.mode,
                "lanes": list(self.race.lanes),
                "paused": self.paused,
                "idle_paused": self.idle_paused,
                "epoch": self.epoch,
                "seq": self.seq,
                "t": first.t,
                "target": first.target.copy(),
                "lesson": (
                    {
                        "id": self.lesson["id"],
                        "end_s": self.lesson["end"],
                        "done": self.lesson["saved"],
                    }
                    if self.lesson
                    else None
                ),
                "loop": {
                    "steps": self.steps,
                    "late_steps": self.late_steps,
                    "max_lag_s": self.max_lag_s,
                    "resyncs": self.resyncs,
                },
                "weights": {
                    "output": list(mpc.output_weights),
                    "mv": list(mpc.mv_weights),
                    "mv_rate": list(mpc.mv_rate_weights),
                    "ecr": mpc.ecr,
                    "p": mpc.prediction_horizon,
                    "m": mpc.control_horizon,
                },
                "bounds": {
                    "mv_max_deg_s": (np.degrees(mv_max)).tolist(),
                    "mv_rate_max_deg_s": (np.degrees(du_max)).tolist(),
                    "output_min": list(mpc.output_min[:3]),
                    "output_max": list(mpc.output_max[:3]),
                },
                "runs": [{"id": r["id"], "label": r["label"]} for r in self.runs],
            }
        for lane in lanes.values():
            lane["points"] = kin.points(lane["q"])
            y = np.asarray(lane["y"], float)
            lane["y"] = [*y[:3].tolist(), *np.degrees(y[3:]).tolist()]
            del lane["q"]
        tgt = out["target"]
        out["target_m_deg"] = [*tgt[:3].tolist(), *np.degrees(tgt[3:]).tolist()]
        out["arms"] = lanes
        out["samples"] = [
            {
                "seq": s[0],
                "t": s[1],
                "lanes": {n: {"xyz": v[0], "solve_ms": v[1]} for n, v in s[2].items()},
            }
            for s in items
        ]
        if with_table:
            out["table"] = self.table()
        return clean_json(out)

    def replay(self, run_id: int) -> dict | None:
        with self.lock:
            run = next((r for r in self.runs if r["id"] == run_id), None)
        if run is None:
            return None
        kin = self.manager.kinematics
        lanes = {}
        for name, lane in run["lanes"].items():
            idx = list(range(0, len(lane["t"]), REPLAY_EVERY))
            if idx[-1] != len(lane["t"]) - 1:
                idx.append(len(lane["t"]) - 1)
            lanes[name] = {
                "t": [lane["t"][i] for i in idx],
                "xyz": [lane["y"][i][:3] for i in idx],
                "points": [kin.points(lane["q"][i]) for i in idx],
                "target": lane["target"],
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


class ClassroomManager:
    """All classroom sessions of the process, their cap and their idle clean-up."""

    def __init__(
        self,
        max_sessions: int | None = None,
        idle_pause_s: float | None = None,
        idle_reap_s: float | None = None,
    ):
        self.max_sessions = int(
            max_sessions if max_sessions is not None else _env_float("MPCLAB_MAX_SESSIONS", 8)
        )
        self.idle_pause_s = (
            idle_pause_s if idle_pause_s is not None else _env_float("MPCLAB_IDLE_PAUSE_S", 60.0)
        )
        self.idle_reap_s = (
            idle_reap_s if idle_reap_s is not None else _env_float("MPCLAB_IDLE_REAP_S", 300.0)
        )
        self.robot = Robot()
        self.kinematics = Kinematics(self.robot)
        self.sessions: dict[str, ClassSession] = {}
        self.followers: dict[str, str] = {}
        self.lock = threading.Lock()
        self.reaped = 0
        self._reaper: threading.Thread | None = None
        self._stop = threading.Event()

    def create(self) -> ClassSession:
        with self.lock:
            if len(self.sessions) >= self.max_sessions:
                raise HTTPException(
                    503,
                    f"The classroom is full: {len(self.sessions)} of "
                    f"{self.max_sessions} sessions are in use. Try again "
                    "when a session ends (idle ones are closed after "
                    f"{self.idle_reap_s:g} s), or follow the teacher's "
                    "share link.",
                )
            sid = secrets.token_urlsafe(12)
            token = secrets.token_urlsafe(12)
            s = ClassSession(self, sid, token)
            self.sessions[sid] = s
            self.followers[token] = sid
        s.start()
        self._start_reaper()
        return s

    def lookup(self, key: str) -> tuple[ClassSession, str]:
        with self.lock:
            s = self.sessions.get(key)
            role = "leader"
            if s is None and key in self.followers:
                s, role = self.sessions.get(self.followers[key]), "follower"
        if s is None:
            raise HTTPException(
                404,
                "no such classroom session (it may have been closed "
                "after being idle): reload the page for a new one",
            )
        s.touch()
        return s, role

    def remove(self, sid: str) -> None:
        with self.lock:
            s = self.sessions.pop(sid, None)
            if s is not None:
                self.followers.pop(s.follow_token, None)
        if s is not None:
            s.stop()

    def _start_reaper(self) -> None:
        with self.lock:
            if self._reaper is not None:
                return
            self._reaper = threading.Thread(
                target=self._reap_loop, name="classroom-reaper", daemon=True
            )
        self._reaper.start()

    def _reap_loop(self) -> None:
        while not self._stop.wait(1.0):
            self.reap()

    def reap(self) -> None:
        now = time.monotonic()
        for s in list(self.sessions.values()):
            idle = now - s.last_seen
            if idle > self.idle_reap_s:
                self.remove(s.id)
                self.reaped += 1
            elif idle > self.idle_pause_s and not s.idle_paused:
                s.idle_paused = True

    def stop(self) -> None:
        self._stop.set()
        for sid in list(self.sessions):
            self.remove(sid)


# ---------------------------------------------------------------------------- API
class TargetBody(BaseModel):
    model_config = ConfigDict(extra="forbid")
    x: float = Field(ge=-0.56, le=0.58, description="m")
    y: float = Field(ge=-0.58, le=0.58, description="m")
    z: float = Field(ge=-0.112, le=0.85, description="m")
    roll: float = Field(180.0, ge=-360, le=360, description="deg")
    pitch: float = Field(0.0, ge=-360, le=360, description="deg")
    yaw: float = Field(0.0, ge=-360, le=360, description="deg")


class ModeBody(BaseModel):
    model_config = ConfigDict(extra="forbid")
    mode: str = Field(pattern="^(race|lmpc|ampc|nmpc)$")


def _error(field: str, msg: str, status: int = 422) -> JSONResponse:
    return JSONResponse(status_code=status, content={"detail": [{"field": field, "msg": msg}]})


def make_router(manager: ClassroomManager | None = None) -> APIRouter:
    """The classroom's routes: the page at /classroom, the API under /api/classroom."""
    mgr = manager if manager is not None else ClassroomManager()
    router = APIRouter()
    router.manager = mgr  # for tools and tests in-process

    def writer(key: str) -> ClassSession:
        s, role = mgr.lookup(key)
        if role != "leader":
            raise HTTPException(
                403, "this is a follow link: read-only (the session's owner drives it)"
            )
        return s

    @router.get("/classroom", include_in_schema=False)
    def classroom_page():
        return FileResponse(static_dir() / "classroom.html", headers={"Cache-Control": "no-cache"})

    @router.get("/api/classroom")
    def info():
        return {
            "sessions": len(mgr.sessions),
            "max_sessions": mgr.max_sessions,
            "idle_pause_s": mgr.idle_pause_s,
            "idle_reap_s": mgr.idle_reap_s,
            "reaped": mgr.reaped,
            "modes": list(MODES),
        }

    @router.post("/api/classroom/sessions", status_code=201)
    def create_session():
        s = mgr.create()
        return {"id": s.id, "follow_token": s.follow_token, "role": "leader"}

    @router.get("/api/classroom/sessions/{key}")
    def session_info(key: str):
        s, role = mgr.lookup(key)
        out = {"role": role, "mode": s.mode}
        if role == "leader":
            out.update(id=s.id, follow_token=s.follow_token)
        return out

    @router.delete("/api/classroom/sessions/{key}")
    def close_session(key: str):
        s = writer(key)
        mgr.remove(s.id)
        return {"closed": True}

    @router.get("/api/classroom/sessions/{key}/state")
    def state(key: str, since: int = 0, table: bool = False):
        s, role = mgr.lookup(key)
        out = s.state(since, table)
        out["role"] = role
        return out

    @router.post("/api/classroom/sessions/{key}/target")
    def set_target(key: str, body: TargetBody):
        s = writer(key)
        s.set_target([body.x, body.y, body.z, body.roll * DEG, body.pitch * DEG, body.yaw * DEG])
        return {"target_m_deg": [body.x, body.y, body.z, body.roll, body.pitch, body.yaw]}

    @router.post("/api/classroom/sessions/{key}/mode")
    def set_mode(key: str, body: ModeBody):
        s = writer(key)
        s.set_mode(body.mode)
        return {"mode": s.mode}

    @router.post("/api/classroom/sessions/{key}/pause")
    def pause(key: str):
        writer(key).set_paused(True)
        return {"paused": True}

    @router.post("/api/classroom/sessions/{key}/resume")
    def resume(key: str):
        writer(key).set_paused(False)
        return {"paused": False}

    @router.post("/api/classroom/sessions/{key}/reset")
    def reset(key: str):
        s = writer(key)
        with s.lock:
            s.lesson = None
            s.reset(
                config=SimulationConfig(mpc=MPCConfig()),
                start_q=np.radians(STANDARD_START_DEG),
                target=STANDARD_TARGET,
            )
        return {"reset": True}

    @router.post("/api/classroom/sessions/{key}/runs")
    def save_run(key: str):
        s = writer(key)
        with s.lock:
            run = s._save_run_locked("saved move")
        if run is None:
            return _error("run", "nothing recorded yet (wait a moment after a move)")
        return {"id": run["id"], "label": run["label"]}

    @router.get("/api/classroom/sessions/{key}/runs/{run_id}")
    def get_run(key: str, run_id: int):
        s, _ = mgr.lookup(key)
        out = s.replay(run_id)
        if out is None:
            raise HTTPException(404, f"run {run_id}: not in this session (kept: last {RUNS_KEEP})")
        return out

    @router.post("/api/classroom/sessions/{key}/replay")
    async def upload(key: str, request: Request):
        s = writer(key)
        text = await request.body()
        try:
            rec = load_run_record(text)
        except RunRecordError as exc:
            msg = str(exc)
            field = (
                msg.split(":", 1)[0] if ":" in msg and " " not in msg.split(":", 1)[0] else "record"
            )
            return _error(field, msg)
        name = str(rec.get("controller") or "run")
        lane = {
            "t": list(rec["t"]),
            "q": [list(v) for v in rec["q"]],
            "y": [list(v) for v in rec["y"]],
            "target": list(rec["target"]),
        }
        with s.lock:
            run = s._add_run(f"file: {name}", {name: lane})
        return {"id": run["id"], "label": run["label"], "samples": len(lane["t"])}

    @router.get("/api/classroom/lessons")
    def list_lessons():
        return [clean_json(lesson.to_dict()) for lesson in lessons()]

    def _lesson(lesson_id: str):
        lesson = {item.id: item for item in lessons()}.get(lesson_id)
        if lesson is None:
            raise HTTPException(404, f"lesson: one of {', '.join(item.id for item in lessons())}")
        return lesson

    @router.post("/api/classroom/sessions/{key}/lessons/{lesson_id}/start")
    def start_lesson(key: str, lesson_id: str):
        s = writer(key)
        lesson = _lesson(lesson_id)
        s.start_lesson(lesson)
        return clean_json(lesson.to_dict() | {"answer": None})

    @router.post("/api/classroom/sessions/{key}/lessons/{lesson_id}/variants")
    def run_lesson_variants(key: str, lesson_id: str):
        s = writer(key)
        lesson = _lesson(lesson_id)
        records = {v.label: run_variant(lesson, v) for v in lesson.variants}
        ok, message = lesson.check(records)
        lanes = {
            label: {"t": r["t"], "q": r["q"], "y": r["y"], "target": r["target"]}
            for label, r in records.items()
        }
        with s.lock:
            run = s._add_run(
                f"lesson {lesson.id}: variants",
                lanes,
                {"check": {"ok": bool(ok), "message": message}, "answer": lesson.answer},
            )
        return {
            "run_id": run["id"],
            "check": {"ok": bool(ok), "message": message},
            "answer": lesson.answer,
            "variants": list(records),
        }

    return router
