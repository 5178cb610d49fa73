"""Heavy work off the loop and off the event loop: worker processes with deadlines.

Parsing a large uploaded run record (json.loads of 30 MB holds the GIL for seconds and
takes ~300 MB of Python lists) would stall the simulation loop thread and the event loop
if done in-process, even in a thread. :class:`Workers` runs such jobs in a pool of
worker processes (``spawn``: no inherited threads or locks), each job with a deadline;
the server process receives only the compact result (numpy arrays).

A job that overruns its deadline is abandoned and its process pool replaced (the old
workers are terminated), so a hostile file cannot hold a worker either. A pool that has
done its jobs lets its processes end; it is shut down, its processes terminated, when the
server stops.
"""

from __future__ import annotations

import asyncio
import collections
import concurrent.futures as cf
import contextlib
import logging
import multiprocessing as mp
import os
import shutil
import signal
import tempfile
import threading
import time

log = logging.getLogger("mpclab.workers")

UPLOAD_DEADLINE_S = 60.0  # s a run record may take to parse
WORKER_NICE = 10  # the workers' priority below the server's
QUEUE_POLL_S = 0.05  # s between looks for a free worker process by a job waiting for one


def _limit_memory(max_bytes: int | None) -> None:
    """In a worker: yield the CPU to the server's loop (nice 10: on a 2-core machine a parse
    at full priority made /api/health wait), and cap the address space (a bomb of a file
    cannot take the machine)."""
    try:
        os.nice(WORKER_NICE)
    except OSError:
        pass
    if max_bytes:
        import resource

        resource.setrlimit(resource.RLIMIT_AS, (max_bytes, max_bytes))


def parse_replay(raw: bytes, max_samples: int) -> dict:
    """In a worker: the lanes of an uploaded run record or comparison (numpy arrays)."""
    from mpclab.core.report import load_replay

    return load_replay(raw, max_samples=max_samples)


class WorkersBusy(RuntimeError):
    """Every worker process stayed busy for the job's whole deadline: the server is busy,
    the job itself was never tried (503, not the caller's fault)."""


class Workers:
    """A small pool of worker processes for jobs with deadlines. The processes exist while
    there is work: a pool that has run ``jobs_per_process`` jobs a process ends once none
    runs, and the next job starts a new one."""

    def __init__(
        self,
        processes: int = 1,
        memory_limit_bytes: int | None = 2 << 30,
        jobs_per_process: int | None = 1,
    ):
        self.processes = processes
        self.memory_limit_bytes = memory_limit_bytes
        #: the pool ends after this many jobs a process, once none runs (None: never), so
        #: that what a job made goes back to the system: a class soak's upload and report
        #: workers held 459 MB between jobs after 29 uploads of 5-30 MB and 9 zips. (Not
        #: the executor's max_tasks_per_child: it starts a fresh process at once, which
        #: imports what the server's main module does, two idle ones 340 MB in a class
        #: soak; and on Python 3.11 its manager thread raises when that pool is shut down)
        self.jobs_per_process = jobs_per_process
        self._lock = threading.Lock()
        self._pool: cf.ProcessPoolExecutor | None = None
        self._pool_jobs = 0  # jobs given to the current pool
        self._in_flight = 0
        self._line: collections.deque = collections.deque()  # jobs waiting for a process
        self.jobs = 0
        self.timeouts = 0
        self.busy = 0  # jobs that waited their whole deadline for a process (WorkersBusy)

    def _executor(self, ticket: object) -> cf.ProcessPoolExecutor | None:
        """The pool, with a process taken for the job holding ``ticket`` when it is first in
        line and a process is free; None meanwhile."""
        with self._lock:
            if self._in_flight >= self.processes or self._line[0] is not ticket:
                return None
            self._line.popleft()
            if self._pool is None:
                self._pool = cf.ProcessPoolExecutor(
                    max_workers=self.processes,
                    mp_context=mp.get_context("spawn"),
                    initializer=_limit_memory,
                    initargs=(self.memory_limit_bytes,),
                )
                self._pool_jobs = 0
            self._in_flight += 1
            self._pool_jobs += 1
            return self._pool

    async def run(self, deadline_s: float, fn, *args):
        """``fn(*args)`` in a worker process; TimeoutError past ``deadline_s`` of its run
        (the pool is then replaced, its processes terminated). Jobs wait in line for a free
        process, in their order, for at most ``deadline_s`` too (WorkersBusy past it): the
        pool never holds more jobs than processes, so a job that overruns ends no other."""
        ticket = object()
        with self._lock:
            self._line.append(ticket)
        end = time.monotonic() + deadline_s
        try:
            while (pool := self._executor(ticket)) is None:
                if time.monotonic() >= end:
                    self.busy += 1
                    raise WorkersBusy(
                        f"every worker process was busy for {deadline_s:g} s; try again"
                    )
                await asyncio.sleep(QUEUE_POLL_S)
        finally:
            with self._lock:
                if ticket in self._line:  # gave up (or cancelled) while waiting
                    self._line.remove(ticket)
        self.jobs += 1
        try:
            future = asyncio.wrap_future(pool.submit(fn, *args))
            return await asyncio.wait_for(future, deadline_s)
        except TimeoutError:
            self.timeouts += 1
            self._replace(pool)
            raise
        except cf.process.BrokenProcessPool:  # a worker died (out of memory): a new pool
            self._replace(pool)
            raise MemoryError("the worker process ended while doing this job") from None
        finally:
            with self._lock:
                self._in_flight -= 1
                spent = (
                    self._pool is pool
                    and self._in_flight == 0
                    and self.jobs_per_process is not None
                    and self._pool_jobs >= self.jobs_per_process * self.processes
                )
                if spent:
                    self._pool = None
            if spent:  # its processes are idle: they end by themselves
                pool.shutdown(wait=False)

    def _replace(self, pool: cf.ProcessPoolExecutor) -> None:
        with self._lock:
            if self._pool is pool:
                self._pool = None
        # in a thread: its joins (up to 2 s) would hold the event loop that called it
        threading.Thread(target=_terminate, args=(pool,), name="mpclab-pool-end").start()

    def stop(self) -> None:
        with self._lock:
            pool, self._pool = self._pool, None
        if pool is not None:
            _terminate(pool)


def _terminate(pool: cf.ProcessPoolExecutor) -> None:
    processes = list(getattr(pool, "_processes", {}).values())  # no public handle
    pool.shutdown(wait=False, cancel_futures=True)
    for p in processes:
        if p.is_alive():
            p.terminate()
    for p in processes:
        p.join(2.0)


BUILD_DEADLINE_S = 90.0  # s a controller build may take in its worker
BUILD_MEMORY_BYTES = 3 << 30  # address space of a build worker (its compiler included)
WORKER_EXIT_S = 1.0  # s a worker that has answered gets to exit before it is stopped


class BuildCancelled(RuntimeError):
    """A build was cancelled: a newer change to the same session, or the server stopping."""


class BuildFailed(RuntimeError):
    """A build did not finish: over its deadline or memory limit, or the builder failed."""


def _exit_on_sigterm(signum, frame) -> None:
    raise SystemExit(128 + signum)


def own_process_group() -> None:
    """In a worker: lead a process group of its own, so that :func:`end_worker` stops it
    together with what it started (a compiler and its passes, which outlived a worker
    terminated alone and left their temporary files), and end by SystemExit on SIGTERM, so
    that its ``finally`` blocks run (a compile's temporary sources are removed)."""
    os.setpgrp()
    signal.signal(signal.SIGTERM, _exit_on_sigterm)


def end_worker(proc, sig: int = signal.SIGTERM) -> None:
    """Send ``sig`` to a worker's process group (it and its compiler), or to the worker
    alone while it has none yet (it makes one before it starts anything)."""
    pid = proc.pid
    if pid is None or proc.exitcode is not None:
        return
    try:
        if os.getpgid(pid) == pid:
            os.killpg(pid, sig)
            return
    except OSError:  # gone meanwhile
        return
    with contextlib.suppress(OSError):
        os.kill(pid, sig)


def stop_workers(procs, wait_s: float = 2.0) -> int:
    """SIGTERM each worker's group, wait up to ``wait_s`` in all, then SIGKILL what is left;
    returns how many were still running (and were signalled)."""
    procs = [proc for proc in procs if proc.pid is not None]  # one not started: no process
    running = [proc for proc in procs if proc.exitcode is None]
    for proc in running:
        end_worker(proc)
    deadline = time.monotonic() + wait_s
    for proc in procs:
        proc.join(max(0.0, deadline - time.monotonic()))
    for proc in procs:
        if proc.is_alive():
            end_worker(proc, signal.SIGKILL)
            proc.join(1.0)
    return len(running)


def kill_group(proc) -> None:
    """SIGKILL what is left of an ended worker's process group (a compiler pass that
    outlived it: cc1 writing its assembly after the driver and the worker had gone)."""
    if proc.pid is not None:
        with contextlib.suppress(OSError):
            os.killpg(proc.pid, signal.SIGKILL)


def _build_job(conn, names, mpc, memory_limit_bytes, tmp_dir: str) -> None:
    """In a build worker: build (and compile, on disk) the controllers of a configuration,
    so that the server process then loads them without building anything. Its temporary
    files, the compiler's included (TMPDIR), go to ``tmp_dir``, which the server removes
    once the worker's process group is gone."""
    try:
        os.environ["TMPDIR"] = tmp_dir
        tempfile.tempdir = tmp_dir
        own_process_group()
        _limit_memory(memory_limit_bytes)
        from mpclab.core.controllers import make_controller
        from mpclab.core.controllers.codegen import set_background_compile
        from mpclab.core.robot import Robot

        set_background_compile(False)  # compile here and now: that is this process's job
        robot = Robot()
        for name in names:
            make_controller(name, robot, mpc)
        conn.send(("ok", None))
    except MemoryError:
        conn.send(("error", "the build ran out of its memory limit"))
    except Exception as exc:  # reported to the request, never raised in the server
        conn.send(("error", f"{type(exc).__name__}: {exc}"))
    finally:
        conn.close()


class ControllerBuilds:
    """Controller builds in worker processes, one at a time per session: each with a
    deadline and a memory limit; a newer build for the same session cancels the older one
    (its process is terminated), and so does the server stopping."""

    def __init__(self, deadline_s: float = BUILD_DEADLINE_S, memory_limit_bytes=BUILD_MEMORY_BYTES):
        self.deadline_s = deadline_s
        self.memory_limit_bytes = memory_limit_bytes
        self._lock = threading.Lock()
        self._jobs: dict[str, mp.Process] = {}
        self._stopping = False
        self.builds = 0
        self.cancelled = 0
        self.timeouts = 0
        self.stopped = 0  # workers that had to be signalled (cancelled, late, or stuck)
        #: the builds' temporary files, a directory each under this one (made at the first
        #: build, removed by stop): a compiler killed with its worker leaves its temporary
        #: assembly behind (a cc*.s in TMPDIR, seen when SIGTERM came during a build)
        self._tmp_root: str | None = None

    def build(self, owner: str, names, mpc) -> None:
        """Build ``names`` for ``mpc`` in a worker; blocks the calling (request) thread only.
        Raises BuildCancelled, or BuildFailed with the worker's message or the deadline."""
        ctx = mp.get_context("spawn")
        with self._lock:
            if self._stopping:
                raise BuildCancelled("the server is stopping")
            if self._tmp_root is None:
                self._tmp_root = tempfile.mkdtemp(prefix="mpclab-builds-")
            tmp = tempfile.mkdtemp(dir=self._tmp_root)
        parent, child = ctx.Pipe(duplex=False)
        proc = ctx.Process(
            target=_build_job,
            args=(child, tuple(names), mpc, self.memory_limit_bytes, tmp),
            name=f"mpclab-build-{owner[:6]}",
            daemon=True,
        )
        with self._lock:
            if self._stopping:
                raise BuildCancelled("the server is stopping")
            older = self._jobs.pop(owner, None)
            self._jobs[owner] = proc
            self.builds += 1
        if older is not None and older.is_alive():
            self.cancelled += 1
            end_worker(older)
        try:
            try:
                proc.start()
            except Exception as exc:  # out of processes or file descriptors: said, not a 500
                raise BuildFailed(f"no worker process could start: {exc}") from None
            finally:
                child.close()
            self._cancel_if_replaced(owner, proc)  # the server stopped while it started
            if not parent.poll(self.deadline_s):
                self.timeouts += 1
                raise BuildFailed(f"the build took more than {self.deadline_s:g} s")
            try:
                kind, message = parent.recv()
            except EOFError:  # the process ended without a word: cancelled, or killed
                self._cancel_if_replaced(owner, proc)
                proc.join(WORKER_EXIT_S)
                raise BuildFailed(  # killed (out of memory) or crashed in native code
                    f"the build worker ended without an answer (exit code {proc.exitcode})"
                ) from None
            proc.join(WORKER_EXIT_S)  # it answered and is on its way out: let it end itself
            if kind != "ok":
                raise BuildFailed(message)
        finally:
            if stop_workers([proc]):  # one that answered has ended by itself by now
                self.stopped += 1
            kill_group(proc)
            shutil.rmtree(tmp, ignore_errors=True)
            parent.close()
            with self._lock:
                if self._jobs.get(owner) is proc:
                    del self._jobs[owner]

    def _cancel_if_replaced(self, owner: str, proc) -> None:
        """BuildCancelled if the server is stopping or a newer build of ``owner`` replaced
        ``proc`` (its end is then no failure of this build)."""
        with self._lock:
            stopping, replaced = self._stopping, self._jobs.get(owner) is not proc
        if stopping or replaced:
            raise BuildCancelled(
                "the server is stopping"
                if stopping
                else "a newer change to this session replaced it"
            )

    def stop(self) -> None:
        with self._lock:
            self._stopping = True
            jobs = list(self._jobs.values())
            self._jobs.clear()
            root, self._tmp_root = self._tmp_root, None
        stop_workers(jobs)
        for proc in jobs:
            kill_group(proc)
        if root is not None:  # the builds' requests may not get to their own clean-up
            shutil.rmtree(root, ignore_errors=True)
