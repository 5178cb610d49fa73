"""The bench: its CLI contract, its scenarios, and the step-time regression check.

The regression check is relative, never absolute: it fails when a variant's median step
time under the quick protocol exceeds 3x the median recorded in benchmarks/baseline.json,
scaled to this machine by a fixed workload timed here and where the baseline was recorded
(bench.machine.reference_s: the baseline recorded on one machine held on another twice as
slow only by chance). Re-record with `.venv/bin/python -m mpclab.bench --record-baseline`.
"""

from __future__ import annotations

import json
import subprocess
import sys
from importlib import resources
from pathlib import Path

import numpy as np
import pytest
from mpclab.app.cli import main as cli_main
from mpclab.bench import (
    baseline,
    dompc,
    machine,
    measure,
    memory,
    protocol,
    scenarios,
    variants,
)
from mpclab.core.robot import Robot
from mpclab.core.simulation import STANDARD_START_DEG, STANDARD_TARGET

RESULT_KEYS = {
    "controller",
    "nmpc_method",
    "qp_solver",
    "step_time_s",
    "iterations",
    "real_time_factor",
    "failed_solves",
    "memory",
    "target_median_s",
    "verdict",
    "per_scenario",
}
TOP_KEYS = {
    "schema",
    "quick",
    "machine",
    "protocol",
    "scenarios",
    "results",
    "errors",
    "dompc",
    "targets",
    "wall_time_s",
}


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    """One `mpclab bench --quick --no-dompc --json out.json` shared by the tests below."""
    out = tmp_path_factory.mktemp("bench") / "out.json"
    rc = cli_main(["bench", "--quick", "--no-dompc", "--json", str(out)])
    return rc, out


@pytest.mark.timeout(180)
def test_cli_quick_bench_exits_0_and_writes_json(quick_run):
    rc, out = quick_run
    assert rc == 0
    data = json.loads(out.read_text())
    assert TOP_KEYS <= set(data)
    assert data["schema"] == protocol.SCHEMA and data["quick"] is True
    assert data["errors"] == {}
    assert data["protocol"]["warmup_steps_dropped"] == protocol.WARMUP_STEPS
    assert set(data["results"]) == {v.key for v in variants.VARIANTS}
    for key, r in data["results"].items():
        assert RESULT_KEYS <= set(r), key
        st = r["step_time_s"]
        assert 0 < st["median"] <= st["p99"] <= st["max"], key
        assert st["n"] > 0
        assert set(r["real_time_factor"]) == {"dynamic", "ideal"}
        assert all(v > 0 for v in r["real_time_factor"].values())
        assert r["verdict"]["median"] in ("PASS", "MISS")
        assert r["memory"] is not None and "error" not in r["memory"], (key, r["memory"])
        assert r["memory"]["peak_rss_mb"] > 0
        if sys.platform == "linux":  # the peak was reset before the build: growth is known
            assert 0 <= r["memory"]["growth_mb"] < r["memory"]["peak_rss_mb"], key
    assert data["dompc"] == {"available": False, "skipped": "--no-dompc"}


def test_every_scenario_is_reachable():
    reach = scenarios.check_scenarios()
    assert set(reach) == {s.name for s in scenarios.scenarios()}
    assert len(scenarios.scenarios()) >= 4
    for name, r in reach.items():
        assert r["reachable"], (name, r)


def test_regression_check_flags_only_real_slowdowns():
    base = {"median_step_s": {"a": 1e-4, "b": 1e-4}}
    assert baseline.regressions({"a": 2.9e-4, "b": 1e-5}, base) == {}
    assert set(baseline.regressions({"a": 3.1e-4, "b": 1e-4}, base)) == {"a"}
    assert set(baseline.regressions({"a": 1e-4}, base)) == {"b"}  # a variant went missing


@pytest.mark.timeout(180)
def test_no_controller_step_regressed_3x_against_the_baseline(quick_run):
    rc, out = quick_run
    assert rc == 0
    recorded = baseline.load_baseline()
    data = json.loads(out.read_text())
    medians = {k: r["step_time_s"]["median"] for k, r in data["results"].items()}
    missing = set(medians) - set(recorded["median_step_s"])
    assert not missing, f"variants not in the baseline, re-record it: {sorted(missing)}"
    # the recorded times scaled to this machine (and to its host's load now) by a fixed
    # workload timed here and on the baseline's machine
    reference = machine.reference_s()
    slow = baseline.regressions(medians, recorded, reference=reference)
    if slow:  # measure the slow ones again: a busy machine passes, a real slowdown stays
        again = baseline.quick_medians(keys=set(slow))
        medians = {k: min(v, again.get(k, v)) for k, v in medians.items()}
        reference = min(reference, machine.reference_s())
        slow = baseline.regressions(medians, recorded, reference=reference)
    scale = baseline.machine_scale(recorded, reference)
    assert not slow, (
        f"step time regressed more than 3x its recorded median (scaled x{scale:.2f} to this "
        "machine): "
        + ", ".join(
            f"{k}: {got * 1e6:.1f} us vs baseline {b * 1e6:.1f} us" for k, (got, b) in slow.items()
        )
        + " (re-record after a deliberate change: python -m mpclab.bench --record-baseline)"
    )


def test_the_baseline_is_scaled_by_the_machine_reference():
    """A machine twice as slow at the reference workload gets twice the baseline; a
    baseline or a run without a reference is compared as recorded."""
    recorded = {"reference_s": 0.01, "median_step_s": {"a": 10e-6, "b": 20e-6}}
    medians = {"a": 50e-6, "b": 50e-6}  # a: 5x its recording, b: 2.5x
    assert set(baseline.regressions(medians, recorded)) == {"a"}
    assert baseline.machine_scale(recorded, 0.02) == pytest.approx(2.0)
    assert baseline.regressions(medians, recorded, reference=0.02) == {}  # 2.5x, 1.25x
    slow = baseline.regressions(medians, recorded, reference=0.005)  # a faster machine
    assert set(slow) == {"a", "b"} and slow["b"][1] == pytest.approx(10e-6)
    assert baseline.machine_scale({"median_step_s": {}}, 0.02) == 1.0
    assert baseline.machine_scale(recorded, None) == 1.0
    assert 0 < machine.reference_s(repeats=2, n=200) < 1.0


@pytest.mark.filterwarnings("ignore::FutureWarning")  # casadi's numpy notice, via do-mpc
def test_dompc_problem_closes_the_loop():
    pytest.importorskip("do_mpc")
    res = dompc.run_dompc(steps=40, warmup=5)
    assert res["failed_solves"] == 0
    assert res["step_time_s"]["median"] > 0
    # it moves the tool towards the standard target: 40 steps = 0.4 s of the move
    start = Robot().pose(np.radians(STANDARD_START_DEG))
    step = np.linalg.norm(np.asarray(STANDARD_TARGET[:3]) - start[:3]) * 1e3
    assert res["final_pos_err_mm"] < 0.5 * step


def test_dompc_uses_the_project_chain():
    import casadi as ca

    q = ca.SX.sym("q", 6)
    fk = ca.Function("fk", [q], [dompc.tool_pose(q)])
    robot = Robot()
    rng = np.random.default_rng(0)
    for _ in range(5):
        qv = rng.uniform(robot.limits.lower, robot.limits.upper)
        got = np.asarray(fk(qv)).ravel()
        want = robot.pose(qv)
        assert np.allclose(got[:3], want[:3], atol=1e-9)
        assert np.allclose(np.cos(got[3:] - want[3:]), 1.0, atol=1e-9)


@pytest.mark.filterwarnings("ignore::FutureWarning")
def test_dompc_solves_the_same_problem_as_our_nlp():
    """With do-mpc's problem shape (5 free moves, rpy errors) and the bounds do-mpc does not
    have relaxed (MV rate, soft outputs), our NLP through IPOPT and do-mpc agree."""
    pytest.importorskip("do_mpc")
    from mpclab.core.controllers import MPCConfig, make_controller

    robot = Robot()
    q0 = np.radians(STANDARD_START_DEG)
    target = np.asarray(STANDARD_TARGET)
    wide = (np.pi,) * 3
    cfg = MPCConfig(
        nmpc_method="ipopt",
        mv_rate_max=(100.0,) * 6,
        output_min=(-5.0,) * 3 + tuple(-v for v in wide),
        output_max=(5.0,) * 3 + wide,
        solve_time_limit_s=5.0,
        **variants.dompc_shaped_overrides(),
    )
    ours = make_controller("nmpc", robot, cfg)
    ours.reset(q0)
    u_ours, record = ours.step(q0, target)
    assert record.ok, record.status
    mpc = dompc.build_dompc(target, MPCConfig(), robot)
    mpc.x0 = q0.reshape(6, 1)
    mpc.set_initial_guess()
    with measure.quiet_output():
        u_dompc = np.asarray(mpc.make_step(q0.reshape(6, 1))).ravel()
    assert np.max(np.abs(u_ours - u_dompc)) < 1e-5, (u_ours, u_dompc)


#: Imported first by the import-time test: the stack may read its own files on import.
_PREIMPORT = (
    "import numpy, scipy, casadi, daqp, osqp, pinocchio, psutil, json, tempfile, argparse\n"
    "import concurrent.futures, importlib.metadata, importlib.resources, importlib.abc\n"
    "import mpclab.core.controllers, mpclab.core.simulation, mpclab.core.plant\n"
    "import mpclab.core.robot, mpclab.core.kinematics_casadi\n"
)
_IMPORT_BENCH = """
import sys
opened = []
CODE = ('.py', '.pyc', '.so', '.pth')
def hook(event, args):
    if event == 'open' and isinstance(args[0], str) and not args[0].endswith(CODE):
        opened.append(args[0])
sys.addaudithook(hook)
import mpclab.bench
from mpclab.bench import (baseline, cli, dompc, machine, measure, memory, protocol, runner,
                          scenarios, table, variants)
import mpclab.bench.__main__
import mpclab.core.robot as robot
import os
opened = [p for p in opened if not os.path.isdir(p)]
print(repr((robot._DEFAULT_MODEL is None, scenarios.scenarios.cache_info().currsize, opened)))
"""


def test_importing_the_bench_builds_no_model_and_reads_no_file():
    """Every module of mpclab.bench, imported in a fresh interpreter after the stack: no
    robot model built, no scenario computed, no data file opened."""
    proc = subprocess.run(
        [sys.executable, "-c", _PREIMPORT + _IMPORT_BENCH],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    no_model, cached, opened = eval(proc.stdout.strip().splitlines()[-1])
    assert no_model, "a robot model was built on import"
    assert cached == 0, "the scenarios were computed on import"
    assert opened == [], opened


def test_scenarios_are_built_once_on_first_use():
    first = scenarios.scenarios()
    assert scenarios.scenarios() is first
    assert tuple(s.name for s in first) == scenarios.SCENARIO_NAMES
    assert first[0] == scenarios.STANDARD == scenarios.scenario("standard")
    robot = Robot()
    wrist = scenarios.scenario("wrist_singularity")
    want = robot.pose(np.radians((25.0, 20.0, -10.0, 0.0, 5.0, 0.0)))
    assert np.allclose(wrist.target, want, atol=1e-12)
    with pytest.raises(KeyError):
        scenarios.scenario("no_such_move")


def test_baseline_is_package_data_and_record_takes_a_path(tmp_path, monkeypatch):
    shipped = resources.files("mpclab.bench") / "baseline.json"
    assert str(baseline.baseline_file()) == str(shipped)
    assert baseline.load_baseline() == json.loads(shipped.read_text())
    before = shipped.read_text()
    rounds = iter([{"a": 1.0, "b": 5.0}, {"a": 3.0, "b": 4.0}, {"a": 2.0, "b": 9.0}])
    monkeypatch.setattr(baseline, "quick_medians", lambda keys=None: next(rounds))
    out = tmp_path / "sub" / "base.json"
    data = baseline.record_baseline(out, repeats=3)
    assert data["median_step_s"] == {"a": 2.0, "b": 5.0}  # median of the three medians
    assert baseline.load_baseline(out) == data
    assert data["regression_factor"] == protocol.REGRESSION_FACTOR
    assert shipped.read_text() == before  # an explicit path leaves the package's alone


@pytest.mark.skipif(sys.platform != "linux", reason="VmRSS / VmHWM and clear_refs are Linux's")
def test_memory_readings_match_the_kernel_and_the_peak_resets():
    def status_kb(name):
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(name + ":"):
                return int(line.split()[1])
        raise KeyError(name)

    assert abs(memory.rss_bytes() / 1024 - status_kb("VmRSS")) < 4096  # within 4 MiB
    assert memory.peak_rss_bytes() == pytest.approx(status_kb("VmHWM") * 1024, abs=4 << 20)
    big = np.ones(200 << 17)  # 200 MiB, touched
    peak_with = memory.peak_rss_bytes()
    del big
    assert peak_with >= memory.rss_bytes() + (150 << 20)
    assert memory.reset_peak_rss()
    assert memory.peak_rss_bytes() < memory.rss_bytes() + (50 << 20)
