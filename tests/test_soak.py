"""A short soak (scripts/soak.py) and a small capacity run as tests, each on a real server
on loopback of its own.

* The soak (the whole server, with its 3D view): 20 WebSocket clients (one slow) on the
  shared arm's stream for 8 s, then 60 connect/leave cycles, every tenth a 3D-view
  client. The loop keeps going, memory stays bounded, nothing is left behind.
* The capacity run (the API without its 3D view: ``helpers.ApiServerProcess``): a handful
  of sessions of their own, each watched over its scoped stream like the page and given a
  new target every 2 s, AMPC and NMPC: the one scheduler holds them without a resync,
  steps each on its schedule, memory stays bounded.

No late-step fractions are asserted: on a shared 2-core machine they depend on what else
runs. The full runs: ``.venv/bin/python scripts/soak.py`` (20 clients x 10 min, 1000 cycles)
and ``scripts/capacity.py`` (the sessions held in real time)."""

from __future__ import annotations

import asyncio
import importlib.util
import itertools
import json
import random
import sys
import time

import httpx
import psutil
import pytest
from helpers import ROOT, ApiServerProcess, client_from, server_errors
from mpclab.app.launcher import ServerProcess


def _script(name: str):
    spec = importlib.util.spec_from_file_location(f"mpclab_{name}", ROOT / "scripts" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # (its dataclasses look their module up)
    spec.loader.exec_module(module)
    return module


def _soak_module():
    return _script("soak")


def test_the_loop_in_a_process_of_its_own_steps_and_moves_every_session_and_counts_it():
    """``scripts/step_cost.py --realtime``: the sessions on the server's Scheduler with
    nothing else in the process. Its figures are the scheduler's counts, every session is
    stepped on its schedule (1.5 s at 100 Hz: 150 steps each, fewer only if the machine
    stalls) and moved in turn."""
    from mpclab.app.sessions import Session

    step_cost = _script("step_cost")
    sessions = [Session(f"rt{i}", f"f{i}", mode="lmpc") for i in range(3)]
    r = step_cost.realtime(sessions, 1.5, move_every=0.3)
    assert r["steps"] == sum(s.loop.steps for s in sessions)
    assert r["late_steps"] == sum(s.loop.late_steps for s in sessions)
    assert r["resyncs"] == sum(s.loop.resyncs for s in sessions)
    assert all(50 <= s.loop.steps <= 160 for s in sessions), [s.loop.steps for s in sessions]
    # a move every 0.3 s, in turn: each of the 3 sessions moved at least once
    assert all(len(s.primary.sim.target_changes) >= 2 for s in sessions)
    assert 0 < r["cpu_cores"] and 0 <= r["late_fraction"] <= 1 and 0 <= r["steal"] <= 1


SOAK_CLIENTS, SOAK_S, SOAK_CYCLES = 20, 8.0, 60
SOAK_RSS_GROWTH_MB = 60.0  # the recorder fills for its first 300 s: ~1 MB per 1.5 s of run
SOAK_CYCLE_RSS_GROWTH_MB = 20.0  # MB across the cycles alone (the recorder still fills)


@pytest.mark.timeout(300)
def test_short_soak_twenty_clients_one_slow_then_connect_leave_cycles(tmp_path):
    soak = _soak_module()
    with ServerProcess(log_path=tmp_path / "server.log") as server:  # with its 3D view
        r = asyncio.run(
            soak.soak(
                server.base,
                server.pid,
                clients=SOAK_CLIENTS,
                seconds=SOAK_S,
                cycles=SOAK_CYCLES,
                slow=1,
                warmup_s=1.0,
                parallel=8,  # cycles at once
            )
        )
        log = server.log_text()
    report = json.dumps(r, indent=1)
    # Timing is the soak script's to report (scripts/soak.py, its own documented run): on a
    # shared 2-core machine late steps depend on what else runs, so here only what must hold
    # whatever the load: the loop kept going, memory and residue stayed bounded, no client
    # that reads was dropped, order kept.
    assert r["steps"] > 0.5 * 100 * (SOAK_S + r["cycles_s"]), report  # the loop kept going
    growth_mb = (r["rss_kb_after"] - r["rss_kb_before"]) / 1024
    assert growth_mb < SOAK_RSS_GROWTH_MB, report
    assert (r["rss_kb_after"] - r["rss_kb_after_hold"]) / 1024 < SOAK_CYCLE_RSS_GROWTH_MB, report
    assert r["cycle_failures"] == 0 and r["stream_clients_after"] == 0, report
    assert r["asyncio_tasks"][2] <= r["asyncio_tasks"][0] + 2, report  # no residue
    assert r["threads"][2] <= r["threads"][1] + 2, report
    assert r["open_fds"][2] <= r["open_fds"][1] + 2, report
    assert r["viewers"][2] <= r["viewers"][0], report
    assert r["client_drops"]["normal"] == 0 and r["order_violations"] == 0, report
    assert r["messages"]["normal_min"] > 5 * SOAK_S, report  # every reading client got data
    assert not server_errors(log), server_errors(log)[:3]


CAPACITY_SESSIONS, CAPACITY_S, NEW_TARGET_S = 6, 10.0, 2.0
CAPACITY_RSS_GROWTH_MB = 80.0  # six sessions' recorders filling for 10 s, and their streams


async def _watch(url: str, stop_at: float, seen: dict) -> None:
    """A page's transport: the scoped stream, read until stop_at."""
    from websockets.asyncio.client import connect

    loop = asyncio.get_running_loop()
    async with connect(url, proxy=None, open_timeout=20, max_size=2**24) as ws:
        while loop.time() < stop_at:
            m = json.loads(await asyncio.wait_for(ws.recv(), 10))
            seen[m["type"]] = seen.get(m["type"], 0) + 1


async def _drive(http: httpx.AsyncClient, prefix: str, stop_at: float, rng: random.Random):
    """A student: a new reachable target every NEW_TARGET_S."""
    loop = asyncio.get_running_loop()
    moves = 0
    while loop.time() < stop_at:
        body = {
            "x": rng.uniform(0.30, 0.45),
            "y": rng.uniform(-0.2, 0.2),
            "z": rng.uniform(0.30, 0.50),
            "roll": 180.0,
            "pitch": 0.0,
            "yaw": rng.uniform(-180, 180),
        }
        r = await http.post(prefix + "/target", json=body)
        assert r.status_code == 200, r.text
        moves += 1
        await asyncio.sleep(NEW_TARGET_S)
    return moves


@pytest.mark.timeout(300)
def test_a_small_class_is_held_by_the_one_scheduler_without_a_resync(tmp_path):
    rng = random.Random(10)
    with ApiServerProcess(log_path=tmp_path / "server.log") as server:
        made = []
        for i in range(CAPACITY_SESSIONS):  # a student each, from a loopback address each
            with client_from(server.base, f"127.0.0.{100 + i}") as http:
                mode = ("ampc", "nmpc")[i % 2]
                r = http.post("/api/sessions", json={"mode": mode, "label": f"s{i}"})
                assert r.status_code == 201, r.text
                made.append(r.json())
        proc = psutil.Process(server.pid)
        rss0 = proc.memory_info().rss
        base_ws = server.base.replace("http://", "ws://")

        async def run():
            loop = asyncio.get_running_loop()
            stop_at = loop.time() + CAPACITY_S
            seen = [{} for _ in made]
            async with httpx.AsyncClient(base_url=server.base, timeout=60.0, trust_env=False) as h:
                s0 = (await h.get("/api/server")).json()
                watchers = [
                    _watch(f"{base_ws}/api/sessions/{s['id']}/stream", stop_at, seen[i])
                    for i, s in enumerate(made)
                ]
                drivers = [_drive(h, f"/api/sessions/{s['id']}", stop_at, rng) for s in made]
                moves = await asyncio.gather(*watchers, *drivers)
                states = [(await h.get(f"/api/sessions/{s['id']}/state")).json() for s in made]
                s1 = (await h.get("/api/server")).json()
            return seen, moves[len(made) :], states, s0, s1

        t0 = time.monotonic()
        seen, moves, states, s0, s1 = asyncio.run(run())
        wall = time.monotonic() - t0
        rss1 = proc.memory_info().rss
        log = server.log_text()
    report = json.dumps({"server": s1, "loops": [s["loop"] for s in states], "wall": wall})
    assert s1["resyncs"] == s0["resyncs"] == 0, report  # held: no schedule re-anchored
    assert s1["seats_used"] == len(made), report
    for state, n in zip(states, moves, strict=True):
        assert state["loop"]["resyncs"] == 0, report
        # each session stepped on its own 100 Hz schedule (a loaded machine may lag a bit)
        assert state["loop"]["steps"] > 0.6 * 100 * CAPACITY_S, report
        assert n >= CAPACITY_S / NEW_TARGET_S - 1
        assert state["move_start_s"] > 0
    for counts in seen:
        assert counts.get("samples", 0) > 5 * CAPACITY_S and counts.get("state", 0) >= 10, seen
    assert (rss1 - rss0) / 2**20 < CAPACITY_RSS_GROWTH_MB, (rss0, rss1)
    assert not server_errors(log), server_errors(log)[:3]


@pytest.mark.timeout(300)
def test_a_soak_killed_with_sigterm_stops_the_server_it_started(tmp_path):
    """``kill`` on a running class soak (a script left in the background): its server goes
    too, and the samples written so far stay. Python's default SIGTERM ended the script at
    once and left its server running (found when a 2-hour soak was stopped early)."""
    import signal
    import subprocess

    out = tmp_path / "soak.jsonl"
    proc = subprocess.Popen(
        [
            *(sys.executable, str(ROOT / "scripts" / "soak_class.py"), "--sessions", "2"),
            *("--minutes", "10", "--sample-every", "1", "--upload-mb", "1", "--out", str(out)),
        ],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        server_pid, lines = None, []
        deadline = time.monotonic() + 240
        while server_pid is None and time.monotonic() < deadline:
            line = proc.stdout.readline()
            assert line, "".join(lines)  # the script ended before its server started
            lines.append(line)
            if line.startswith("server ") and "(pid " in line:
                server_pid = int(line.split("(pid ", 1)[1].split(")", 1)[0])
        assert server_pid is not None, "".join(lines)
        server = psutil.Process(server_pid)
        while '"sample"' not in (out.read_text() if out.exists() else ""):
            assert time.monotonic() < deadline and proc.poll() is None, "".join(lines)
            time.sleep(0.5)
        # its host clock (a process of its own beside the server) goes with it too
        helpers = [c for c in psutil.Process(proc.pid).children() if c.pid != server_pid]
        assert helpers, "no host clock beside the server"
        proc.send_signal(signal.SIGTERM)
        code = proc.wait(60)
        said = "".join(lines) + proc.stdout.read()
        assert code == 128 + signal.SIGTERM, said
        server.wait(30)  # raises psutil.TimeoutExpired if the server outlives its script
        assert not server.is_running()
        psutil.wait_procs(helpers, timeout=10)
        assert not [c for c in helpers if c.is_running()], helpers
        # what it measured until then: its samples, and a summary of them (written, printed)
        records = [json.loads(ln) for ln in out.read_text().splitlines()]
        samples = [r for r in records if r["type"] == "sample"]
        summary = records[-1]
        assert samples and summary["type"] == "summary", records[-1]
        assert 0 < summary["stopped_early_at_s"] < 600 and summary["sessions_seated"] == 2
        assert summary["verdict"] == "STOPPED"  # no PASS or FAIL on part of a soak
        assert "Traceback" not in said and "stopped by SIGTERM" in said, said
    finally:
        if proc.poll() is None:
            proc.kill()


def test_the_host_clock_tells_a_pause_of_the_machine_and_the_summary_puts_resyncs_in_it():
    """The class soak's host clock (a process that only sleeps 10 ms) reports a pause of
    itself (SIGSTOP for 1.5 s, as a hypervisor pausing the machine would), and the summary
    counts the resyncs of the windows that overlap a stall as the host's, not the others."""
    import signal
    import subprocess
    from types import SimpleNamespace

    soak = _script("soak_class")
    proc = subprocess.Popen(
        [sys.executable, "-c", soak.HOST_CLOCK, "0.01", "0.5", "8"],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        time.sleep(1.0)
        proc.send_signal(signal.SIGSTOP)
        time.sleep(1.5)
        proc.send_signal(signal.SIGCONT)
        out, _ = proc.communicate(timeout=30)  # it ends by itself (8 s)
    finally:
        if proc.poll() is None:
            proc.kill()
    stalls = [json.loads(line) for line in out.splitlines()]
    assert proc.returncode == 0 and stalls, out
    assert max(late for _, late in stalls) >= 1.4, stalls  # the 1.5 s paused, seen

    def row(t, resyncs):
        return {"t_s": t, "rss_mb": 100.0, "stored_runs_mb": 0.0, "steps": int(t * 100),
                "late_steps": 0, "resyncs": resyncs}  # fmt: skip

    rows = [row(0, 0), row(30, 0), row(60, 5), row(90, 5), row(120, 8)]
    for prev, r in itertools.pairwise(rows):
        r["window_resyncs"] = r["resyncs"] - prev["resyncs"]
    args = SimpleNamespace(sessions=2, settle_min=0.0, minutes=2.0, max_rss_slope_mb_h=20.0)
    # a 20 s stall ending at 50 s: the window (30, 60] is the host's; (90, 120] is not
    summary = soak.summarise(rows, args, soak.Counts(), [(50.0, 20.0)])
    assert summary["resyncs"] == 8 and summary["resyncs_in_host_stalls"] == 5, summary
    assert summary["host_stalls_count"] == 1 and summary["host_stall_max_s"] == 20.0
    assert summary["verdict"] == "FAIL"  # a resync is still a resync: the verdict says so
    # a stall that ends just before a window's start, by more than the second after it
    assert soak.summarise(rows, args, soak.Counts(), [(88.0, 5.0)])["resyncs_in_host_stalls"] == 0
