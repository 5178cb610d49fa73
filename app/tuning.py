"""The Tune panel's routes: an Optuna study (:mod:`mpclab.core.tune`) started from the page,
on the session's current move or on a suite of moves, its trials drawn as they finish, one
of them applied to the live arm.

``POST``/``GET``/``DELETE .../study`` and ``POST .../study/apply``, served scoped
(``/api/sessions/{key}/study``) and unscoped (``/api/study``, the shared default session),
as every per-session route is (:mod:`mpclab.app.api`); a follow token may read, and gets 403
on a write.

Where the work happens:

* a study runs in a worker process of its own (``core.tune.StudyHandle``, ``spawn``), at a
  lower priority than the server (nice 10, as the report workers); never in the loop thread;
* its trials go to an Optuna journal file in a temporary folder of its own, removed when
  another study of the session replaces it, when the session goes, or when the server stops;
* the storage is read (the snapshot, the importances, a trial's settings, creating the study)
  in a worker process of this module's own: Optuna is never imported by the server process,
  whose GIL the loop thread needs.

At most one running study per session (409), and :data:`MAX_STUDIES` on the server (409).
"""
# no `from __future__ import annotations`: FastAPI reads the routes' Annotated dependencies

import asyncio
import contextlib
import json
import logging
import os
import shutil
import tempfile
import threading
from dataclasses import dataclass, field, replace
from pathlib import Path as FilePath
from typing import Annotated, Any, Literal

import numpy as np
from fastapi import APIRouter, Depends, FastAPI
from mpclab.core import tune
from mpclab.core.errors import ConfigError
from mpclab.core.robot import Robot
from mpclab.core.simulation import STANDARD_DURATION_S
from pydantic import BaseModel, ConfigDict, Field

from .api import SessionRef, config_out, core_error, leader_of, session_refs, worker_call
from .errors import ApiError, FieldError
from .sessions import Session, clean_json
from .workers import Workers

log = logging.getLogger("mpclab.tuning")

STUDY_RATE = "6/minute"  # studies one client may start (the teacher too: each costs a process)
MAX_STUDIES = 2  # studies running at once, server-wide (each in a process of its own)
DEFAULT_TRIALS = 40
MAX_TRIALS = 200
MAX_RANDOM_MOVES = 12  # random:N in a suite started from the page
MIN_CURRENT_MOVE_M = 0.01  # m: a shorter current move has no overshoot or rise to score
READ_DEADLINE_S = 60.0  # s a read of a study's storage may take in the worker
REAP_PERIOD_S = 2.0  # s between looks for studies whose session has gone
STUDY_NICE = 10  # the study process's priority below the server's (app.workers.WORKER_NICE)
SUITE_PATTERN = r"^(current|(standard|random:[0-9]{1,3})(,(standard|random:[0-9]{1,3}))*)$"

_EDGE = ConfigDict(extra="forbid", allow_inf_nan=False, strict=True)


# --------------------------------------------------------------------------- schemas
class StudyIn(BaseModel):
    """A study to start: which moves, how many trials, how long each move runs."""

    model_config = _EDGE
    moves: str = Field(
        "current",
        max_length=80,
        pattern=SUITE_PATTERN,
        description="current (the session's current move: its start joints and target) or "
        f"a suite: standard and/or random:N (N in [1, {MAX_RANDOM_MOVES}] reachable moves "
        "drawn from the seed), each at most once, comma separated",
    )
    trials: int = Field(
        DEFAULT_TRIALS, ge=1, le=MAX_TRIALS, description="the trial budget: trials to run"
    )
    duration_s: float = Field(
        STANDARD_DURATION_S, ge=1, le=30, description="simulated time of each move [s]"
    )
    seed: int = Field(1, ge=0, le=1_000_000, description="seed of the random moves and sampler")
    sampler: Literal["tpe", "nsga2", "random"] = Field("tpe", description="Optuna's sampler")


class ApplyIn(BaseModel):
    """A trial of the session's study to apply to the live arm."""

    model_config = _EDGE
    trial: int = Field(ge=0, le=100_000, description="the trial's number (GET .../study)")


# --------------------------------------------------------------------------- the spec
@dataclass(frozen=True)
class SessionStudySpec(tune.TuneSpec):
    """A :class:`core.tune.TuneSpec` whose suite may be given as moves (``given``: the
    session's current move) instead of named (``moves``, which then stays a valid suite
    for ``run_study``'s check and is replaced in the study's recorded identity)."""

    given: tuple[tune.Move, ...] = ()

    def identity(self) -> dict[str, Any]:
        out = super().identity()
        if self.given:
            out["moves"] = [m.to_dict() for m in self.given]
        return out

    def evaluator(self) -> tune.Evaluator:
        if not self.given:
            return super().evaluator()
        return tune.Evaluator(
            self.controller,
            list(self.given),
            self.duration_s,
            self.plant,
            self.base_mpc(),
            self.beat_paper,
        )


# ------------------------------------------------------------ in the reading worker
def _load(spec: tune.TuneSpec) -> Any:
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    return tune.load_study(spec)


def create_in_worker(spec: tune.TuneSpec) -> None:
    """In the worker: create the study (``core.tune.create_study``, what ``start_study``
    does before it starts the study's process); a mismatching resume raises ConfigError."""
    tune.create_study(spec)


def view_in_worker(spec: tune.TuneSpec) -> dict[str, Any]:
    """In the worker: ``core.tune.study_snapshot`` and the parameter importances."""
    snap = tune.study_snapshot(spec.storage, spec.study_name())
    snap["importances"] = tune.importances(_load(spec)) if snap["finished"] >= 4 else {}
    return json.loads(json.dumps(clean_json(snap)))


def preset_in_worker(spec: tune.TuneSpec, number: int) -> dict[str, Any] | None:
    """In the worker: the preset object (``core.tune.trial_preset``) of a complete trial,
    None when the study has no complete trial of that number."""
    import optuna

    study = _load(spec)
    for t in study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.COMPLETE,)):
        if t.number == number and "mpc" in t.user_attrs:
            return json.loads(json.dumps(clean_json(tune.trial_preset(t, spec, "page"))))
    return None


# --------------------------------------------------------------------------- studies
@dataclass
class PageStudy:
    """One session's study: its process, its folder, what it was asked for."""

    session_id: str
    spec: SessionStudySpec
    folder: FilePath
    request: dict[str, Any]
    handle: Any = None  # core.tune.StudyHandle once started
    stopped: bool = False
    view: dict[str, Any] | None = None
    view_key: tuple | None = None
    view_lock: asyncio.Lock = field(default_factory=asyncio.Lock)
    #: the finished study this one replaces: kept (and shown) until this one has started
    previous: "PageStudy | None" = None

    def progress(self) -> dict[str, Any]:
        """{status, ran, target, feasible, error}; status: starting, running, done,
        stopped, or error."""
        if self.handle is None:
            return {"status": "starting", "ran": 0, "target": self.spec.trials, "feasible": 0}
        p = self.handle.progress()
        if p["error"]:
            status = "error"
        elif p["done"]:
            status = "done"
        elif self.stopped:
            status = "stopped"
        elif p["running"]:
            status = "running"
        else:  # the process ended without a word (killed from outside)
            status, p["error"] = "error", f"the study's process ended (exit code {self.exitcode})"
        return {
            "status": status,
            "ran": p["ran"],
            "target": p["target"],
            "feasible": p["feasible"],
            "error": p["error"],
        }

    @property
    def exitcode(self) -> int | None:
        return self.handle.process.exitcode if self.handle is not None else None

    @property
    def running(self) -> bool:
        return self.handle is None or (self.handle.process.is_alive() and not self.stopped)

    def stop(self) -> None:
        if self.handle is not None and self.handle.process.is_alive():
            self.handle.stop()
            self.stopped = True

    def discard(self) -> None:
        """Stop it and remove its storage (and the finished one it was to replace)."""
        self.stop()
        shutil.rmtree(self.folder, ignore_errors=True)
        self.discard_previous()

    def discard_previous(self) -> None:
        """Remove the finished study this one was to replace (its trials, its folder)."""
        previous, self.previous = self.previous, None
        if previous is not None:
            previous.discard()


class Studies:
    """Every session's study on the server, under the caps; the worker that reads their
    storage; the reaper of the studies whose session has gone."""

    def __init__(self, sessions, max_running: int = MAX_STUDIES):
        self.sessions = sessions  # app.sessions.SessionManager
        self.max_running = max_running
        self.readers = Workers()
        self._studies: dict[str, PageStudy] = {}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._reaper: threading.Thread | None = None
        self._count = 0

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        if self._reaper is None:
            self._reaper = threading.Thread(target=self._reap_loop, name="mpclab-studies")
            self._reaper.daemon = True
            self._reaper.start()

    def stop(self) -> None:
        self._stop.set()
        with self._lock:
            studies = list(self._studies.values())
            self._studies.clear()
        for s in studies:
            s.discard()
        self.readers.stop()
        if self._reaper is not None:
            self._reaper.join(2.0)

    def _reap_loop(self) -> None:
        while not self._stop.wait(REAP_PERIOD_S):
            self.reap()

    def reap(self) -> int:
        """Discard the studies of sessions that are gone; how many."""
        live = {s.id for s in self.sessions.sessions()}
        with self._lock:
            gone = [self._studies.pop(k) for k in list(self._studies) if k not in live]
        for s in gone:
            s.discard()
        return len(gone)

    # ------------------------------------------------------------------ reading
    def of(self, session: Session) -> PageStudy | None:
        with self._lock:
            return self._studies.get(session.id)

    def running(self) -> int:
        with self._lock:
            return sum(s.running for s in self._studies.values())

    async def read(self, fn, *args):
        try:
            return await worker_call(
                self.readers,
                READ_DEADLINE_S,
                409,
                "study",
                "the study's storage could not be read",
                fn,
                *args,
            )
        except (ApiError, ConfigError):
            raise
        except Exception as exc:  # a storage a stopped process left half-written, ...
            log.warning("reading a study failed: %s: %s", type(exc).__name__, exc)
            raise ApiError(
                409, "study", f"the study's storage could not be read ({type(exc).__name__})"
            ) from None

    # ------------------------------------------------------------------ writing
    def reserve(self, session: Session, spec_of) -> PageStudy:
        """A new study of ``session`` (replacing its finished one), under the caps: 409 when
        the session's study still runs or MAX_STUDIES run on the server."""
        with self._lock:
            mine = self._studies.get(session.id)
            if mine is not None and mine.running:
                raise ApiError(
                    409,
                    "study",
                    "this session's study is still running: stop it (DELETE .../study) or "
                    "wait until it is done",
                )
            running = sum(s.running for s in self._studies.values())
            if running >= self.max_running:
                raise ApiError(
                    409,
                    "study",
                    f"{running} studies are running on this server (at most "
                    f"{self.max_running}): try again when one is done",
                )
            self._count += 1
            folder = FilePath(tempfile.mkdtemp(prefix="mpclab-study-"))
            spec, request = spec_of(folder, f"page-{session.id[:6]}-{self._count}")
            study = PageStudy(session.id, spec, folder, request, previous=mine)
            self._studies[session.id] = study
        return study

    def started(self, study: PageStudy) -> None:
        """The new study runs: the finished one it replaces goes."""
        study.discard_previous()

    def forget(self, study: PageStudy) -> None:
        """A study that could not start goes; the finished one it was to replace stays."""
        with self._lock:
            if self._studies.get(study.session_id) is study:
                if study.previous is not None:
                    self._studies[study.session_id] = study.previous
                else:
                    del self._studies[study.session_id]
        study.previous = None
        study.discard()


def _niced(pid: int | None) -> None:
    if pid is None:
        return
    with contextlib.suppress(OSError, AttributeError):
        os.setpriority(os.PRIO_PROCESS, pid, STUDY_NICE)


def _current_move(session: Session) -> tune.Move:
    """The session's current move (its start joints and target) as a study's move; 422
    when it is too short to score."""
    start_q, target, _ = session.current_move()
    # a workspace of its own: the session's is the one its loop steps with (pinocchio's
    # data: a pose computed here between two of the loop's calls would read the loop's)
    robot = Robot(session.model)
    length = float(np.linalg.norm(np.asarray(target[:3]) - robot.pose(start_q)[:3]))
    if length < MIN_CURRENT_MOVE_M:
        raise FieldError(
            "moves",
            f"the current move is {length * 1000:.1f} mm long: set a target first, or tune "
            "on a suite",
            f"a current move of at least {MIN_CURRENT_MOVE_M * 100:g} cm, or a suite: "
            "standard, random:N",
        )
    return tune.Move("current", tuple(map(float, start_q)), tuple(map(float, target)))


def _suite_check(moves: str) -> None:
    """422 unless the suite holds 1 to MAX_RANDOM_MOVES random moves in all (and the
    standard move at most once)."""
    parts = moves.split(",")
    counts = [int(p.split(":", 1)[1]) for p in parts if p.startswith("random:")]
    allowed = f"standard and/or random:N, N in [1, {MAX_RANDOM_MOVES}], each once"
    if any(n < 1 for n in counts) or sum(counts) > MAX_RANDOM_MOVES:
        raise FieldError("moves", f"{moves} asks for {sum(counts)} random moves in all", allowed)
    if len(counts) > 1 or parts.count("standard") > 1:
        raise FieldError("moves", f"{moves} names a move set twice", allowed)


NO_STUDY: dict[str, Any] = {
    "study": None,
    "progress": {"status": "none", "ran": 0, "target": 0, "feasible": 0, "error": None},
    "trials": [],
    "front": [],
    "picked": None,
    "importances": {},
}  # GET .../study of a session that has started none


def study_out(study: PageStudy) -> dict[str, Any]:
    return {
        **study.request,
        "progress": study.progress(),
        "objectives": list(tune.OBJECTIVES),
        "objective_labels": tune.OBJECTIVE_LABELS,
    }


# --------------------------------------------------------------------------- routes
def study_routes(ctx, studies: Studies, resolve) -> APIRouter:
    """The study routes of one session, over ``resolve`` (the :class:`SessionRef` of the
    request: scoped by path, or the default session)."""
    router = APIRouter(tags=["tune"])

    writer = leader_of(resolve)

    Reader = Annotated[SessionRef, Depends(resolve)]
    Writer = Annotated[Session, Depends(writer)]

    def study_of(session: Session) -> PageStudy:
        study = studies.of(session)
        if study is None:
            raise ApiError(404, "study", "this session has no study: start one (POST .../study)")
        return study

    @router.post(
        "/study",
        status_code=202,
        summary="Start a tuning study on the current move or a suite (in a worker process)",
        dependencies=[ctx.rate_limits.limit("study", STUDY_RATE)],
    )
    async def post_study(session: Writer, body: StudyIn | None = None) -> dict:
        body = body or StudyIn()
        given: tuple[tune.Move, ...] = ()
        if body.moves == "current":  # (the session's lock: off the event loop)
            given = (await asyncio.to_thread(_current_move, session),)
        else:
            _suite_check(body.moves)
        cfg = session.config
        base = json.loads(json.dumps(cfg.mpc.to_dict()))

        def spec_of(folder: FilePath, name: str):
            spec = SessionStudySpec(
                controller=cfg.controller,
                trials=body.trials,
                workers=1,
                moves="standard" if given else body.moves,
                seed=body.seed,
                study=name,
                storage=f"journal:{folder / 'study.jsonl'}",
                duration_s=body.duration_s,
                plant=cfg.plant,
                sampler=body.sampler,
                base=base,
                given=given,
            )
            request = {
                "study": name,
                "controller": cfg.controller,
                "plant": cfg.plant,
                "moves": body.moves,
                "move": [m.to_dict() for m in given] or None,
                "trials": body.trials,
                "duration_s": body.duration_s,
                "seed": body.seed,
                "sampler": body.sampler,
            }
            return spec, request

        study = studies.reserve(session, spec_of)
        try:
            await studies.read(create_in_worker, study.spec)
            # start_study's two steps: the study made (above, in the worker), its process
            study.handle = await asyncio.to_thread(tune.StudyHandle, study.spec)
        except ConfigError as exc:
            studies.forget(study)
            raise FieldError(exc.field, exc.message) from None
        except OSError as exc:  # no process could start (out of processes, of memory)
            studies.forget(study)
            raise ApiError(503, "study", f"the study's process could not start: {exc}") from None
        except BaseException:
            studies.forget(study)
            raise
        studies.started(study)
        _niced(study.handle.process.pid)
        return study_out(study)

    @router.get(
        "/study",
        summary="The study's progress, its trials, Pareto front and parameter importances",
    )
    async def get_study(ref: Reader) -> dict:
        study = studies.of(ref.session)
        if study is None:  # not an error: a page asks on load whether one runs
            return {**NO_STUDY, "progress": dict(NO_STUDY["progress"])}
        out = study_out(study)
        p = out["progress"]
        key = (p["ran"], p["status"])
        if study.handle is not None and study.view_key != key:
            async with study.view_lock:  # one read at a time per study
                if study.view_key != key:
                    try:
                        study.view = await studies.read(view_in_worker, study.spec)
                        study.view_key = key
                    except ApiError:
                        if study.view is None:
                            raise  # (else the last view read stands)
        view = study.view or NO_STUDY  # (no trial read yet: NO_STUDY's empty lists)
        out.update(
            {
                "trials": view["trials"],
                "front": view["front"],
                "picked": view["picked"],
                "importances": view["importances"],
            }
        )
        return out

    @router.delete("/study", summary="Stop the session's study (its finished trials stay)")
    def delete_study(session: Writer) -> dict:
        study = study_of(session)
        study.stop()
        return study_out(study)

    @router.post(
        "/study/apply",
        summary="Apply a trial's MPC settings to the live arm",
        dependencies=[Depends(ctx.builds.slot)],
    )
    async def apply_trial(body: ApplyIn, session: Writer) -> dict:
        study = study_of(session)
        preset_obj = await studies.read(preset_in_worker, study.spec, body.trial)
        if preset_obj is None:
            raise FieldError(
                "trial", f"no complete trial {body.trial} in this study", "a number from trials"
            )
        from mpclab.core.presets import parse_preset

        try:
            preset = parse_preset(preset_obj, f"{study.spec.study_name()} trial {body.trial}")
            cfg = session.config
            new = replace(cfg, controller=preset.controller or cfg.controller, mpc=preset.mpc)
            await asyncio.to_thread(session.configure, new)
        except ValueError as exc:  # ConfigError: the live lab refused it
            raise core_error(exc) from None
        return {
            "trial": body.trial,
            "study": study.spec.study_name(),
            "config": config_out(session.config, session.primary.sim.robot),
        }

    return router


def make_router(ctx) -> APIRouter:
    """The Tune panel's routes over a server context ``ctx`` (``.sessions``, ``.builds``),
    scoped and unscoped; their studies are stopped and removed with the app's lifespan."""
    manager = ctx.sessions
    studies = Studies(manager)
    ctx.studies = studies

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI):
        studies.start()
        try:
            yield
        finally:
            studies.stop()

    router = APIRouter(prefix="/api", lifespan=lifespan)

    scoped_ref, default_ref = session_refs(manager)
    router.include_router(study_routes(ctx, studies, scoped_ref), prefix="/sessions/{key}")
    router.include_router(study_routes(ctx, studies, default_ref))
    return router
