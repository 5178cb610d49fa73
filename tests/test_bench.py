"""The bench: its CLI contract, its scenarios, and the step-time regression check.

The regression check is relative, never absolute: it fails when a variant's median step
time under the quick protocol exceeds 3x the median recorded in benchmarks/baseline.json
(machine-specific; re-record with `.venv/bin/python -m core.bench --record-baseline`).
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from mpclab.app.cli import main as cli_main
from mpclab.core import bench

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
    assert data["schema"] == bench.SCHEMA and data["quick"] is True
    assert data["errors"] == {}
    assert data["protocol"]["warmup_steps_dropped"] == bench.WARMUP_STEPS
    assert set(data["results"]) == {v.key for v in bench.VARIANTS}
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
    assert data["dompc"] == {"available": False, "skipped": "--no-dompc"}


def test_every_scenario_is_reachable():
    reach = bench.check_scenarios()
    assert set(reach) == {s.name for s in bench.SCENARIOS}
    assert len(bench.SCENARIOS) >= 4
    for name, r in reach.items():
        assert r["reachable"], (name, r)


def test_regression_check_flags_only_real_slowdowns():
    base = {"median_step_s": {"a": 1e-4, "b": 1e-4}}
    assert bench.regressions({"a": 2.9e-4, "b": 1e-5}, base) == {}
    assert set(bench.regressions({"a": 3.1e-4, "b": 1e-4}, base)) == {"a"}
    assert set(bench.regressions({"a": 1e-4}, base)) == {"b"}  # a variant went missing


@pytest.mark.timeout(180)
def test_no_controller_step_regressed_3x_against_the_baseline(quick_run):
    rc, out = quick_run
    assert rc == 0
    baseline = bench.load_baseline()
    data = json.loads(out.read_text())
    medians = {k: r["step_time_s"]["median"] for k, r in data["results"].items()}
    missing = set(medians) - set(baseline["median_step_s"])
    assert not missing, f"variants not in the baseline, re-record it: {sorted(missing)}"
    slow = bench.regressions(medians, baseline)
    if slow:  # measure the slow ones again: a busy machine passes, a real slowdown stays
        again = bench.quick_medians(keys=set(slow))
        medians = {k: min(v, again.get(k, v)) for k, v in medians.items()}
        slow = bench.regressions(medians, baseline)
    assert not slow, (
        "step time regressed more than 3x its recorded median: "
        + ", ".join(
            f"{k}: {got * 1e6:.1f} us vs baseline {b * 1e6:.1f} us" for k, (got, b) in slow.items()
        )
        + " (re-record after a deliberate change: python -m core.bench --record-baseline)"
    )


@pytest.mark.filterwarnings("ignore::FutureWarning")  # casadi's numpy notice, via do-mpc
def test_dompc_problem_closes_the_loop():
    pytest.importorskip("do_mpc")
    res = bench.run_dompc(steps=40, warmup=5)
    assert res["failed_solves"] == 0
    assert res["step_time_s"]["median"] > 0
    # it moves the tool towards the standard target: 40 steps = 0.4 s of the move
    start = bench.Robot().pose(np.radians(bench.STANDARD_START_DEG))
    step = np.linalg.norm(np.asarray(bench.STANDARD_TARGET[:3]) - start[:3]) * 1e3
    assert res["final_pos_err_mm"] < 0.5 * step


def test_dompc_uses_the_project_chain():
    import casadi as ca

    q = ca.SX.sym("q", 6)
    fk = ca.Function("fk", [q], [bench.tool_pose(q)])
    robot = bench.Robot()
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

    robot = bench.Robot()
    q0 = np.radians(bench.STANDARD_START_DEG)
    target = np.asarray(bench.STANDARD_TARGET)
    wide = (np.pi,) * 3
    cfg = MPCConfig(
        nmpc_method="ipopt",
        mv_rate_max=(100.0,) * 6,
        output_min=(-5.0,) * 3 + tuple(-v for v in wide),
        output_max=(5.0,) * 3 + wide,
        solve_time_limit_s=5.0,
        **bench.dompc_shaped_overrides(),
    )
    ours = make_controller("nmpc", robot, cfg)
    ours.reset(q0)
    u_ours, record = ours.step(q0, target)
    assert record.ok, record.status
    mpc = bench.build_dompc(target, MPCConfig(), robot)
    mpc.x0 = q0.reshape(6, 1)
    mpc.set_initial_guess()
    with bench.quiet_output():
        u_dompc = np.asarray(mpc.make_step(q0.reshape(6, 1))).ravel()
    assert np.max(np.abs(u_ours - u_dompc)) < 1e-5, (u_ours, u_dompc)
