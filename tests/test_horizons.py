"""Horizons: the two QP paths (one compiled symbolic function per horizon; numpy condensing
around a compiled per-stage function) build the same QP, the closed loop does not see which
one runs, and every accepted horizon builds in bounded time and memory."""

import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest
from mpclab.core.controllers import REGISTRY, MPCConfig, base, codegen
from mpclab.core.controllers.config import MAX_CONTROL_HORIZON, MAX_PREDICTION_HORIZON
from mpclab.core.report import make_run_record
from mpclab.core.robot import Robot
from mpclab.core.simulation import Simulation, SimulationConfig

ROBOT = Robot()
Q_TEST = np.radians([10.0, 15.0, -20.0, 30.0, 70.0, -40.0])
# narrower angle bounds so that the rpy QP carries soft bounds on every channel
RPY_BOUNDS = dict(output_min=(-0.56, -0.58, -0.112, -3.0, -1.4, -3.0))
# the standard settings with a solve time limit no busy machine reaches: a solve cut short
# on one path and not on the other would tell nothing about the QPs
SLOW_OK = MPCConfig(solve_time_limit_s=5.0)
RTOL = 1e-9  # relative, on max(1, |entry|): the sums run in another order, nothing else


def _close(a, b, what):
    a, b = np.asarray(a, float), np.asarray(b, float)
    assert a.shape == b.shape, what
    err = np.max(np.abs(a - b) / np.maximum(1.0, np.abs(a)), initial=0.0)
    assert err <= RTOL, f"{what}: relative difference {err:.3g}"


def _pair(kind, p, m, orientation, **extra):
    cfg = MPCConfig(
        prediction_horizon=p,
        control_horizon=m,
        orientation_error=orientation,
        **(RPY_BOUNDS if orientation == "rpy" else {}),
        **extra,
    )
    cls = REGISTRY[kind]
    return cls(ROBOT, cfg, qp_path="compiled"), cls(ROBOT, cfg, qp_path="numeric")


def _fill(ctrl, q, target, plan):
    ctrl._q[:], ctrl._r[:] = q, target
    if ctrl.name == "nmpc":
        ctrl._lin[:] = plan
    else:
        ctrl._set_linearisation()


@pytest.mark.parametrize("orientation", ["log", "rpy"])
@pytest.mark.parametrize("kind", list(REGISTRY))
@pytest.mark.parametrize(("p", "m"), [(5, 3), (4, 1), (3, 3), (1, 1), (6, 2)])
def test_numeric_qp_equals_the_compiled_one(kind, orientation, p, m):
    """At random joints, targets, last commands and (NMPC) linearisation plans: H, f, A, the
    bounds, the prediction (c, S, error0), the unconstrained minimiser and its violation,
    and the post function's cost terms, predicted poses and bound counts."""
    compiled, numeric = _pair(kind, p, m, orientation)
    rng = np.random.default_rng(1000 * p + m)
    for _ in range(4):
        u_prev = rng.uniform(-0.15, 0.15, 6)
        compiled.reset(Q_TEST, u_prev)
        numeric.reset(Q_TEST, u_prev)
        q = Q_TEST + rng.uniform(-0.3, 0.3, 6)
        target = ROBOT.pose(q + rng.uniform(-0.5, 0.5, 6))
        plan = rng.uniform(-0.5, 0.5, 6 * m)
        for ctrl in (compiled, numeric):
            _fill(ctrl, q, target, plan)
            ctrl._build.trigger()
        for attr in ("H", "f", "A", "bu", "bl"):
            _close(getattr(compiled.qp, attr), getattr(numeric.qp, attr), attr)
        for attr in ("_c", "_S", "_e0", "_z_unc", "_violation"):
            _close(getattr(compiled, attr), getattr(numeric, attr), attr)
        z = np.concatenate([rng.uniform(-0.3, 0.3, 6 * m), [rng.uniform(0, 0.02)]])
        command = np.clip(z[:6] + rng.uniform(-0.05, 0.05, 6), -2.0, 2.0)
        for ctrl in (compiled, numeric):
            ctrl._z[:] = z
            ctrl._command[:] = command
            ctrl._post.trigger()
        for name, a, b in zip(
            ("cost", "predicted", "counts"),
            compiled._post.outputs,
            numeric._post.outputs,
            strict=True,
        ):
            _close(a, b, name)


@pytest.mark.parametrize("kind", list(REGISTRY))
def test_numeric_and_compiled_steps_give_the_same_commands(kind):
    """A closed loop of 60 steps on the kinematic model, both paths side by side (the rate
    bounds are active at the start: the QP solver runs)."""
    compiled, numeric = _pair(kind, 5, 3, "log", solve_time_limit_s=SLOW_OK.solve_time_limit_s)
    q = np.radians([0.0, 0.0, 0.0, 0.0, 90.0, 0.0])
    target = ROBOT.pose(q) + np.array([0.1, 0.2, -0.15, 0.0, 0.0, 0.5])
    compiled.reset(q)
    numeric.reset(q)
    solver_ran = 0
    for _ in range(60):
        u1, r1 = compiled.step(q, target)
        u2, r2 = numeric.step(q, target)
        assert r1.ok and r2.ok
        np.testing.assert_allclose(u2, u1, rtol=0, atol=1e-9)
        np.testing.assert_allclose(r2.predicted_outputs, r1.predicted_outputs, atol=1e-9)
        for k in r1.cost:
            assert r2.cost[k] == pytest.approx(r1.cost[k], rel=1e-7, abs=1e-12)
        solver_ran += r1.iterations > 0
        q = q + 0.01 * u1
    assert solver_ran > 5


@pytest.fixture(scope="module")
def standard_pairs():
    """The standard scenario (dynamic plant, 15 s) of every controller on either path."""
    runs = {}
    for kind in REGISTRY:
        for path in codegen.QP_PATHS:
            fits = base.compiled_fits
            base.compiled_fits = lambda *_a, path=path: path == codegen.QP_PATH_COMPILED
            try:
                sim = Simulation(SimulationConfig(controller=kind, plant="dynamic", mpc=SLOW_OK))
                assert sim.controller.qp_path == path
                sim.run(15.0)
            finally:
                base.compiled_fits = fits
            runs[kind, path] = make_run_record(sim)
    return runs


@pytest.mark.parametrize("kind", list(REGISTRY))
def test_standard_scenario_metrics_are_the_same_on_both_paths(kind, standard_pairs):
    a = standard_pairs[kind, codegen.QP_PATH_COMPILED]
    b = standard_pairs[kind, codegen.QP_PATH_NUMERIC]
    ma, mb = a["metrics"], b["metrics"]
    for key in ("failed_solves", "fallbacks", "completed"):
        assert ma[key] == mb[key], key
    for ch, ca in ma["channels"].items():
        cb = mb["channels"][ch]
        for key, va in ca.items():
            if isinstance(va, float):
                assert cb[key] == pytest.approx(va, rel=1e-5, abs=1e-6), (ch, key)
            else:
                assert cb[key] == va, (ch, key)
    np.testing.assert_allclose(b["u"], a["u"], atol=1e-6)
    np.testing.assert_allclose(b["y"], a["y"], atol=1e-7)


@pytest.mark.parametrize("orientation", ["log", "rpy"])
@pytest.mark.parametrize("kind", list(REGISTRY))
@pytest.mark.parametrize(("p", "m"), [(40, 9), (12, 12), (25, 1)])
def test_numeric_qp_at_large_horizons_equals_the_numpy_reference(kind, orientation, p, m):
    """Where the compiled builder cannot run, against the reference written from the
    equations (``reference_qp``: S built stage by stage, H = 2 (S^T Q S + H_const))."""
    cfg = MPCConfig(
        prediction_horizon=p,
        control_horizon=m,
        orientation_error=orientation,
        **(RPY_BOUNDS if orientation == "rpy" else {}),
    )
    ctrl = REGISTRY[kind](ROBOT, cfg)
    assert ctrl.qp_path == codegen.QP_PATH_NUMERIC
    rng = np.random.default_rng(p * m)
    ctrl.reset(Q_TEST, rng.uniform(-0.1, 0.1, 6))
    for _ in range(2):
        q = Q_TEST + rng.uniform(-0.3, 0.3, 6)
        target = ROBOT.pose(q + rng.uniform(-0.5, 0.5, 6))
        if kind == "nmpc":
            ctrl.plan = rng.uniform(-0.5, 0.5, (m, 6))
            plan = ctrl._initial_guess().ravel()
        else:
            plan = None
        ref = ctrl.reference_qp(q, target)
        _fill(ctrl, q, target, plan)
        ctrl._build.trigger()
        for attr in ("H", "f", "A", "bu", "bl"):
            _close(getattr(ref, attr), getattr(ctrl.qp, attr), attr)
        z = np.linalg.solve(ref.H, -ref.f)
        _close(z, ctrl._z_unc, "z_unc")


@pytest.mark.parametrize("kind", list(REGISTRY))
def test_a_large_horizon_reaches_the_standard_move(kind):
    cfg = SLOW_OK.replace(prediction_horizon=40, control_horizon=10)
    sim = Simulation(SimulationConfig(controller=kind, plant="dynamic", mpc=cfg))
    assert sim.controller.qp_path == codegen.QP_PATH_NUMERIC
    sim.run(8.0)
    rec = make_run_record(sim)
    s, m = rec["summary"], rec["metrics"]
    assert s["mv_bounds_respected"] and s["rate_bounds_respected"]
    assert m["failed_solves"] == 0 and m["fallbacks"] == 0
    for ch in ("x", "y", "z"):
        assert m["channels"][ch]["final_error_mm"] < 0.5, (ch, m["channels"][ch])


def test_the_default_horizons_keep_the_compiled_path():
    for kind in REGISTRY:
        assert REGISTRY[kind](ROBOT, MPCConfig()).qp_path == codegen.QP_PATH_COMPILED


def test_the_accepted_horizon_range():
    MPCConfig(prediction_horizon=MAX_PREDICTION_HORIZON, control_horizon=MAX_CONTROL_HORIZON)
    with pytest.raises(ValueError, match="prediction_horizon"):
        MPCConfig(prediction_horizon=MAX_PREDICTION_HORIZON + 1)
    with pytest.raises(ValueError, match="control_horizon"):
        MPCConfig(
            prediction_horizon=MAX_PREDICTION_HORIZON, control_horizon=MAX_CONTROL_HORIZON + 1
        )


_BUILD_ALL = textwrap.dedent(
    """
    import json, resource, sys, time
    # Linux carries a process's peak-RSS mark over fork and exec: pytest's own peak would be
    # read as this builder's. Reset it, and read this process's own peak (VmHWM) at the end.
    try:
        open("/proc/self/clear_refs", "w").write("5")
    except OSError:
        pass
    import numpy as np
    from mpclab.core.controllers import REGISTRY, MPCConfig
    from mpclab.core.robot import Robot
    robot = Robot()
    out, paths = {}, {}
    for p, m in json.loads(sys.argv[1]):
        cfg = MPCConfig(prediction_horizon=p, control_horizon=m)
        for kind, cls in REGISTRY.items():
            t0 = time.perf_counter()
            ctrl = cls(robot, cfg)
            ctrl.reset(np.zeros(6))
            ctrl.step(np.radians([0, 0, 0, 0, 90, 0]), robot.pose(np.radians([5, 5, 5, 5, 80, 5])))
            out[f"{kind} p={p} m={m}"] = time.perf_counter() - t0
            paths[f"{kind} p={p} m={m}"] = ctrl.qp_path
    self_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    try:
        status = open("/proc/self/status").read()
        self_kb = int(status.split("VmHWM:")[1].split()[0])  # the peak since the reset
    except (OSError, IndexError, ValueError):
        pass
    child_kb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss  # the C compiler
    peak_mb = max(self_kb, child_kb) / 1024
    print(json.dumps({"build_s": out, "paths": paths, "peak_rss_mb": peak_mb}))
    """
)


def test_every_accepted_horizon_builds_within_bounds(tmp_path):
    """Cold cache, a fresh process: each controller built and stepped once at the largest
    accepted horizons (the numeric path) and at the largest that still take the compiled
    one. Bounds, the goal's: each numeric build within 10 s (measured about 0.5 s: no
    timing assertion on the compiled builds, whose C compile a busy machine can slow many
    times over), the process and its C compiler within 500 MB. Before the numeric path,
    p = m = 100 did not build in 14 minutes: the subprocess timeout fails the test."""
    largest = [(MAX_PREDICTION_HORIZON, MAX_CONTROL_HORIZON), (MAX_PREDICTION_HORIZON, 1)]
    compiled = sorted({tuple(reversed(v)) for v in codegen.COMPILED_MAX.values()})
    env = dict(os.environ, MPCLAB_CACHE_DIR=str(tmp_path / "cache"))
    res = subprocess.run(
        [sys.executable, "-c", _BUILD_ALL, json.dumps(largest + compiled)],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert res.returncode == 0, res.stderr[-2000:]
    report = json.loads(res.stdout.strip().splitlines()[-1])
    assert report["paths"] == {
        f"{kind} p={p} m={m}": (
            codegen.QP_PATH_COMPILED if codegen.compiled_fits(kind, p, m) else "numeric"
        )
        for p, m in largest + compiled
        for kind in REGISTRY
    }, report
    slow = {
        k: round(v, 2)
        for k, v in report["build_s"].items()
        if report["paths"][k] == codegen.QP_PATH_NUMERIC and v > 10.0
    }
    assert not slow, report
    assert report["peak_rss_mb"] < 500, report
