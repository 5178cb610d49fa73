"""Controller builds that need a compile run in a worker process: with a deadline, one at a
time per session (a newer change cancels the older build), while the arm keeps its
controller; the server process then loads the compiled library without building it."""

import contextlib
import threading
import time

import pytest
from mpclab.app import workers
from mpclab.app.sessions import SessionManager
from mpclab.app.workers import BuildCancelled, BuildFailed, ControllerBuilds
from mpclab.core import native
from mpclab.core.controllers import MPCConfig
from mpclab.core.controllers.codegen import functions_ready
from mpclab.core.robot import default_model
from mpclab.core.simulation import SimulationConfig

pytestmark = pytest.mark.skipif(native._compiler() is None, reason="needs a C compiler")


@pytest.fixture
def fresh_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("MPCLAB_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(native, "_CACHED", {})
    return tmp_path


def test_a_worker_build_leaves_the_functions_ready_for_this_process(fresh_cache):
    mpc = MPCConfig(prediction_horizon=6, control_horizon=2)
    assert not functions_ready(default_model(), "lmpc", mpc)
    builds = ControllerBuilds(deadline_s=120)
    builds.build("s1", ["lmpc"], mpc)
    assert functions_ready(default_model(), "lmpc", mpc)  # through the on-disk index
    assert builds.stopped == 0  # the worker that answered ended by itself, unsignalled


def test_a_newer_build_cancels_the_older_and_the_deadline_holds(fresh_cache):
    builds = ControllerBuilds(deadline_s=120)
    outcome = {}

    def first():
        try:
            builds.build("s1", ["ampc"], MPCConfig(prediction_horizon=9, control_horizon=3))
            outcome["first"] = "built"
        except BuildCancelled as exc:
            outcome["first"] = exc

    thread = threading.Thread(target=first)
    thread.start()
    time.sleep(0.5)
    builds.build("s1", ["lmpc"], MPCConfig(prediction_horizon=5, control_horizon=2))
    thread.join(30)
    assert isinstance(outcome["first"], BuildCancelled)
    assert builds.cancelled == 1
    quick = ControllerBuilds(deadline_s=0.2)  # a worker cannot even start that fast
    with pytest.raises(BuildFailed, match=r"more than 0\.2 s"):
        quick.build("s2", ["nmpc"], MPCConfig(prediction_horizon=4, control_horizon=2))


def test_a_build_worker_that_dies_without_a_newer_change_is_a_failure_not_a_cancel(fresh_cache):
    """A worker killed mid-build (as the kernel's out-of-memory killer does) with no newer
    change for the session: the request is told the build failed (422), not that a newer
    change replaced it (409), which would have it wait for a change that never comes."""
    import os
    import signal

    builds = ControllerBuilds(deadline_s=120)
    killed = []

    def kill_once_started():
        end = time.monotonic() + 30
        while time.monotonic() < end and not killed:
            proc = builds._jobs.get("s1")
            if proc is not None and proc.pid is not None:
                time.sleep(0.3)  # into its imports and build
                os.kill(proc.pid, signal.SIGKILL)
                killed.append(proc.pid)
            time.sleep(0.02)

    killer = threading.Thread(target=kill_once_started)
    killer.start()
    with pytest.raises(BuildFailed, match="ended without an answer") as info:
        builds.build("s1", ["ampc"], MPCConfig(prediction_horizon=9, control_horizon=3))
    killer.join(30)
    assert killed and "exit code -9" in str(info.value)
    assert builds.cancelled == 0 and "s1" not in builds._jobs


def test_the_session_keeps_its_controller_while_a_build_runs(fresh_cache):
    manager = SessionManager(max_sessions=2, max_per_client=2)
    session = manager.create(owner="t", mode="ampc")
    manager.start()
    try:
        before = session.primary.sim.controller
        seen = []

        def watch():
            for _ in range(200):
                seen.append((session.build_state, session.primary.sim.controller is before))
                time.sleep(0.02)

        watcher = threading.Thread(target=watch)
        watcher.start()
        cfg = SimulationConfig(
            controller="ampc", mpc=MPCConfig(prediction_horizon=8, control_horizon=2)
        )
        session.configure(cfg)
        watcher.join()
        building = [same for state, same in seen if state is not None]
        assert building and all(building)  # the old controller ran during the whole build
        assert session.build_state is None
        assert session.config.mpc.prediction_horizon == 8
    finally:
        manager.stop()


def test_a_cancelled_build_leaves_the_newer_builds_state(fresh_cache):
    """Two changes that need a build: the newer one cancels the older (as ControllerBuilds
    does), and the older one's end must not clear the state the newer one shows ("building
    p = 9" stays until that build ends). The builder is a stand-in that blocks: the fault
    (a cancel at a chosen moment) is injected."""
    from mpclab.app.sessions import Session

    session = Session("b", "bf", mode="ampc")
    first_started, second_started, release = (threading.Event() for _ in range(3))

    class Builder:
        def build(self, owner, names, mpc):
            if mpc.prediction_horizon == 7:
                first_started.set()
                assert second_started.wait(30)
                raise BuildCancelled("a newer change to this session replaced it")
            second_started.set()
            assert release.wait(30)
            raise BuildCancelled("stopped by the test")  # no build here: nothing compiles

    session.builder = Builder()
    errors = []

    def change(p):
        try:
            session.prebuild(
                SimulationConfig(
                    controller="ampc", mpc=MPCConfig(prediction_horizon=p, control_horizon=2)
                )
            )
        except BuildCancelled as exc:
            errors.append((p, str(exc)))

    older = threading.Thread(target=change, args=(7,))
    older.start()
    assert first_started.wait(30)
    newer = threading.Thread(target=change, args=(9,))
    newer.start()
    older.join(30)
    assert [p for p, _ in errors] == [7]
    state = session.build_state
    assert state is not None and "p = 9" in state["what"], state
    release.set()
    newer.join(30)
    assert session.build_state is None and [p for p, _ in errors] == [7, 9]


def _compiling_worker(ready, scratch: str) -> None:
    """A stand-in for a build worker at its compile: its own group, a child process that
    would run long (as gcc and cc1 do), a temporary file removed in ``finally``."""
    import subprocess
    from pathlib import Path

    from mpclab.app import workers

    workers.own_process_group()
    tmp = Path(scratch, "source.c")
    tmp.write_text("int main(void) { return 0; }\n")
    try:
        child = subprocess.Popen(["sleep", "60"])
        Path(scratch, "child.pid").write_text(str(child.pid))
        ready.set()
        subprocess.run(["sleep", "60"], check=False)  # the compile being waited for
    finally:
        tmp.unlink()


def test_a_stopped_build_worker_takes_its_compiler_and_temporary_files_with_it(tmp_path):
    """The server's stop (or a newer change) ends a build worker: the compiler it runs goes
    with it, and its temporary files are removed (a worker terminated alone left gcc and
    cc1 running and their files behind, seen by the SIGTERM test in CI)."""
    import multiprocessing as mp
    import os

    import psutil
    from mpclab.app import workers

    ctx = mp.get_context("spawn")
    ready = ctx.Event()
    proc = ctx.Process(target=_compiling_worker, args=(ready, str(tmp_path)), daemon=True)
    proc.start()
    assert ready.wait(30), "the worker did not start its child"
    child = psutil.Process(int((tmp_path / "child.pid").read_text()))
    assert os.getpgid(child.pid) == proc.pid  # in the worker's own group
    t0 = time.monotonic()
    workers.stop_workers([proc])
    took = time.monotonic() - t0
    assert proc.exitcode == 128 + 15  # by its SystemExit: its finally blocks ran
    gone = psutil.wait_procs([child], timeout=5)[0]
    assert [p.pid for p in gone] == [child.pid], "the worker's child outlived it"
    assert not (tmp_path / "source.c").exists()
    assert took < 2.0


def test_a_builds_temporary_files_stay_in_its_own_directory_and_go_at_stop(
    fresh_cache, tmp_path, monkeypatch
):
    """A build's compiler writes its temporaries (cc*.s, cc*.o) under the builds' own
    directory, never loose in TMPDIR, and the server's stop in the middle of the compile
    leaves TMPDIR empty: a cc*.s was left in TMPDIR when SIGTERM came during a build in CI
    (a compiler pass outliving its driver and worker)."""
    import tempfile

    tmp = tmp_path / "tmp"
    tmp.mkdir()
    monkeypatch.setenv("TMPDIR", str(tmp))
    monkeypatch.setattr(tempfile, "tempdir", str(tmp))
    builds = ControllerBuilds(deadline_s=120)
    outcome: dict = {}

    def build() -> None:
        try:
            builds.build("s1", ["ampc"], MPCConfig(prediction_horizon=9, control_horizon=3))
            outcome["end"] = "built"
        except (BuildCancelled, BuildFailed) as exc:
            outcome["end"] = exc

    thread = threading.Thread(target=build)
    thread.start()
    seen: set[str] = set()
    deadline = time.monotonic() + 60
    while not seen and thread.is_alive() and time.monotonic() < deadline:
        seen = {str(f.relative_to(tmp)) for f in tmp.rglob("cc*") if f.is_file()}
        time.sleep(0.01)
    assert seen, f"no compiler temporaries seen during the build: {outcome}"
    assert all(name.startswith("mpclab-builds-") for name in seen), seen
    builds.stop()
    thread.join(30)
    assert isinstance(outcome.get("end"), BuildCancelled), outcome
    time.sleep(0.5)
    assert not list(tmp.rglob("*")), sorted(str(f.relative_to(tmp)) for f in tmp.rglob("*"))


def _keep_lists(n: int) -> int:
    """In a worker: what a JSON parse leaves, many small objects (freed, but kept by the
    allocator in the process), then a small answer."""
    rows = [[float(i)] * 8 for i in range(n)]
    count = len(rows)
    del rows
    return count


def _sleep(s: float) -> float:
    time.sleep(s)
    return s


def test_a_pool_without_work_lets_its_processes_end_and_a_new_job_starts_one():
    """A pool of one job a process (the server's) keeps no process after its job: none
    waits idle (a fresh one imports what the server's main module does). The next job is
    served by a new pool."""
    import asyncio

    import psutil

    me = psutil.Process()
    before = {p.pid for p in me.children()}

    def pool_processes() -> int:
        """This process's own new workers (multiprocessing's resource tracker, a child
        too, stays; other tests' servers' workers are grandchildren)."""
        n = 0
        for p in me.children():
            with contextlib.suppress(psutil.Error):
                n += p.pid not in before and "spawn_main" in " ".join(p.cmdline())
        return n

    async def until(predicate, timeout_s: float) -> bool:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if predicate():
                return True
            await asyncio.sleep(0.05)
        return predicate()

    once = workers.Workers(processes=1)  # jobs_per_process=1, as the server's

    async def go():
        assert await once.run(120, _sleep, 0.0) == 0.0
        assert await until(lambda: pool_processes() == 0, 15), "a process outlived its job"
        await asyncio.sleep(1.0)
        assert pool_processes() == 0  # and none was started to wait for the next job
        assert await once.run(120, _sleep, 0.0) == 0.0  # a new pool for the next job

    try:
        asyncio.run(go())
    finally:
        once.stop()


def test_a_job_that_waits_for_a_busy_worker_times_out_alone_and_ends_no_other_job():
    """One worker process, a 3 s job running and a second job with a 1.5 s deadline behind
    it: the second is told the workers were busy (WorkersBusy, the route's 503), and the
    first ends with its answer (a queued job's timeout used to replace the pool: the running
    job then ended as 'out of memory'). Jobs waiting are served in their order."""
    import asyncio

    w = workers.Workers(processes=1)

    async def go():
        first = asyncio.ensure_future(w.run(60, _sleep, 3.0))
        await asyncio.sleep(0.2)
        with pytest.raises(workers.WorkersBusy, match="busy"):  # never tried: not a timeout
            await w.run(1.5, _sleep, 0.0)
        # in line, in order: the second waits for the first, the third for both
        second = asyncio.ensure_future(w.run(60, _sleep, 0.5))
        await asyncio.sleep(0.1)
        third = asyncio.ensure_future(w.run(60, _sleep, 0.1))
        assert await first == 3.0
        done, _ = await asyncio.wait({second, third}, return_when=asyncio.FIRST_COMPLETED)
        assert done == {second}, "the later job went first"
        assert await third == 0.1
        assert await w.run(60, _sleep, 0.0) == 0.0  # and the pool goes on

    try:
        asyncio.run(go())
        assert w.timeouts == 0 and w.busy == 1
    finally:
        w.stop()


def test_a_pool_worker_ends_after_its_job_and_hands_its_memory_back():
    """A Workers job that made ~150 MB of small objects: its process ends after it, so the
    pool holds at most a fresh process (tens of MB) between jobs. Only the processes made
    by this pool are counted (other tests' servers may be children of this process too)."""
    import asyncio

    import psutil

    me = psutil.Process()
    before = {p.pid for p in me.children(recursive=True)}

    def pool_rss_kb() -> int:
        total = 0
        for p in me.children(recursive=True):
            if p.pid not in before:
                with contextlib.suppress(psutil.Error):
                    total += p.memory_info().rss // 1024
        return total

    w = workers.Workers(processes=1)
    try:
        assert asyncio.run(w.run(120, _keep_lists, 1_000_000)) == 1_000_000
        assert asyncio.run(w.run(120, _keep_lists, 10)) == 10  # and the pool goes on
        end = time.monotonic() + 20
        while time.monotonic() < end and pool_rss_kb() > 100_000:
            time.sleep(0.2)
        assert pool_rss_kb() <= 100_000
    finally:
        w.stop()
