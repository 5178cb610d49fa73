"""Controllers: oracles (closed-form least squares, an independent NLP solver) and the
contract every registered controller must keep."""

import math

import numpy as np
import pytest
from mpclab.core.controllers import REGISTRY, MPCConfig, make_controller
from mpclab.core.report import make_run_record
from mpclab.core.robot import Robot, pose_error, rotation_error, wrap_angle
from mpclab.core.simulation import STANDARD_TARGET, Simulation, SimulationConfig
from scipy.optimize import least_squares

ROBOT = Robot()
Q_TEST = np.radians([10.0, 15.0, -20.0, 30.0, 70.0, -40.0])
TARGET_NEAR = ROBOT.pose(Q_TEST) + np.array([0.02, -0.015, 0.01, 0.05, -0.04, 0.03])
UNCONSTRAINED = dict(
    mv_max=(1e3,) * 6,
    mv_rate_max=(1e3,) * 6,
    output_min=(-1e3,) * 6,
    output_max=(1e3,) * 6,
)


def _prediction_matrix(B, p, m, T):
    """S built stage by stage: y(k+i) = y(k) + T B sum_{j<i} u(k + min(j, m-1))."""
    S = np.zeros((6 * p, 6 * m))
    for i in range(p):
        for j in range(i + 1):
            S[6 * i : 6 * i + 6, 6 * min(j, m - 1) : 6 * min(j, m - 1) + 6] += T * B
    return S


def _closed_form(B, error, u_prev, cfg):
    p, m, T = cfg.prediction_horizon, cfg.control_horizon, cfg.sample_time_s
    S = _prediction_matrix(B, p, m, T)
    wy = np.tile(cfg.output_weights, p)
    rows = [wy[:, None] * S]
    rhs = [wy * np.tile(error, p)]
    for i in range(p):  # J_u: u(k+i) = z_min(i, m-1)
        blk = np.zeros((6, 6 * m))
        blk[:, 6 * min(i, m - 1) : 6 * min(i, m - 1) + 6] = np.eye(6)
        rows.append(np.asarray(cfg.mv_weights)[:, None] * blk)
        rhs.append(np.zeros(6))
    for i in range(m):  # J_du
        blk = np.zeros((6, 6 * m))
        blk[:, 6 * i : 6 * i + 6] = np.eye(6)
        prev = u_prev if i == 0 else np.zeros(6)
        if i > 0:
            blk[:, 6 * (i - 1) : 6 * i] = -np.eye(6)
        rows.append(np.asarray(cfg.mv_rate_weights)[:, None] * blk)
        rhs.append(np.asarray(cfg.mv_rate_weights) * prev)
    z, *_ = np.linalg.lstsq(np.vstack(rows), np.concatenate(rhs), rcond=None)
    return z


def _model(q, target, orientation):
    """(Jacobian, tracking error) of the output coordinates, written from Pinocchio."""
    if orientation == "rpy":
        return ROBOT.analytic_jacobian(q), pose_error(target, ROBOT.pose(q))
    T = ROBOT.tool_transform(q)
    err = np.concatenate([target[:3] - T.translation, rotation_error(target[3:], T.rotation)])
    return ROBOT.geometric_jacobian(q), err


@pytest.mark.parametrize("orientation", ["log", "rpy"])
@pytest.mark.parametrize("solver", ["daqp", "osqp"])
@pytest.mark.parametrize("name", ["lmpc", "ampc"])
def test_unconstrained_linear_mpc_equals_least_squares(name, solver, orientation):
    cfg = MPCConfig(qp_solver=solver, orientation_error=orientation, **UNCONSTRAINED)
    ctrl = make_controller(name, ROBOT, cfg)
    u_prev = np.array([0.1, -0.2, 0.05, 0.0, 0.3, -0.1])
    ctrl.reset(Q_TEST, u_prev)
    u, rec = ctrl.step(Q_TEST, TARGET_NEAR)
    z = _closed_form(*_model(Q_TEST, TARGET_NEAR, orientation), u_prev, cfg)
    tol = 1e-8 if solver == "daqp" else 1e-4
    np.testing.assert_allclose(u, z[:6], atol=tol, rtol=0)
    assert rec.ok and rec.status == "solved"


def test_linear_mpc_keeps_its_linearisation_point():
    cfg = MPCConfig(**UNCONSTRAINED)
    ctrl = make_controller("lmpc", ROBOT, cfg)
    q_far = Q_TEST + np.radians([20, -10, 15, 0, -20, 10])
    ctrl.reset(Q_TEST)
    u, _ = ctrl.step(q_far, TARGET_NEAR)
    J_far, e = _model(q_far, TARGET_NEAR, "log")
    z_lin = _closed_form(_model(Q_TEST, TARGET_NEAR, "log")[0], e, np.zeros(6), cfg)
    z_adapt = _closed_form(J_far, e, np.zeros(6), cfg)
    np.testing.assert_allclose(u, z_lin[:6], atol=1e-8)
    assert np.max(np.abs(z_lin[:6] - z_adapt[:6])) > 1e-3


def _error(q, target, orientation):
    return (
        _model(q, target, orientation)[1]
        if orientation == "log"
        else pose_error(target, ROBOT.pose(q))
    )


def _nlp_residual(U_flat, q0, target, u_prev, cfg):
    p, m, T = cfg.prediction_horizon, cfg.control_horizon, cfg.sample_time_s
    U = U_flat.reshape(m, 6)
    res, q = [], q0.copy()
    for i in range(p):
        u = U[min(i, m - 1)]
        q = q + T * u
        res.append(np.asarray(cfg.output_weights) * _error(q, target, cfg.orientation_error))
        res.append(np.asarray(cfg.mv_weights) * u)
    for i in range(m):
        res.append(np.asarray(cfg.mv_rate_weights) * (U[i] - (u_prev if i == 0 else U[i - 1])))
    return np.concatenate(res)


@pytest.mark.parametrize("orientation", ["log", "rpy"])
@pytest.mark.parametrize("method", ["sqp", "ipopt"])
def test_converged_nmpc_equals_an_independent_nonlinear_least_squares(method, orientation):
    """Far from the target, so the FK's curvature matters over the horizon."""
    cfg = MPCConfig(
        nmpc_method=method, orientation_error=orientation, **UNCONSTRAINED, solve_time_limit_s=5.0
    )
    ctrl = make_controller("nmpc", ROBOT, cfg)
    target = ROBOT.pose(Q_TEST) + np.array([0.3, -0.25, 0.2, 0.8, -0.6, 0.9])
    target[3:] = wrap_angle(target[3:])
    ctrl.reset(Q_TEST)
    u, rec = ctrl.step(Q_TEST, target)
    ref = least_squares(
        _nlp_residual,
        np.zeros(18),
        args=(Q_TEST, target, np.zeros(6), cfg),
        xtol=1e-15,
        ftol=1e-15,
        gtol=1e-15,
    )
    assert rec.ok
    np.testing.assert_allclose(u, ref.x[:6], atol=1e-5 * max(1.0, np.abs(ref.x).max()))


def test_constrained_qp_back_ends_agree():
    """DAQP (active set) and OSQP (ADMM) on the same constrained step, with MV, rate and
    soft output bounds active."""
    target = np.array(STANDARD_TARGET)
    target[2] = -0.2  # below the soft z bound of -0.112 m: the slack must work
    outs = {}
    for solver in ("daqp", "osqp"):
        ctrl = make_controller("ampc", ROBOT, MPCConfig(qp_solver=solver))
        ctrl.reset(Q_TEST, np.radians([5, -5, 5, 0, 5, 0]))
        outs[solver] = ctrl.step(Q_TEST, target)
    (u1, r1), (u2, r2) = outs["daqp"], outs["osqp"]
    assert r1.ok and r2.ok
    assert r1.rate_at_bound > 0  # the rate bound is active
    np.testing.assert_allclose(u1, u2, atol=1e-4)
    for k in r1.cost:
        assert math.isclose(r1.cost[k], r2.cost[k], rel_tol=1e-3, abs_tol=1e-6)


# ------------------------------------------------------------------------- contract
@pytest.fixture(scope="module")
def standard_runs():
    runs = {}
    for name in REGISTRY:
        sim = Simulation(SimulationConfig(controller=name, plant="dynamic"))
        sim.run(15.0)
        runs[name] = make_run_record(sim)
    return runs


@pytest.mark.parametrize("name", list(REGISTRY))
def test_every_controller_reaches_the_standard_move_within_limits(name, standard_runs):
    rec = standard_runs[name]
    s, m = rec["summary"], rec["metrics"]
    assert s["mv_bounds_respected"] and s["rate_bounds_respected"]
    assert s["joint_ranges_respected"]
    assert all(np.all(np.isfinite(np.asarray(rec[k], float))) for k in ("q", "qd", "u", "y"))
    assert m["failed_solves"] == 0 and m["fallbacks"] == 0
    for ch in ("x", "y", "z"):
        assert m["channels"][ch]["final_error_mm"] < 0.5, (ch, m["channels"][ch])
    for ch in ("roll", "pitch", "yaw"):
        assert m["channels"][ch]["final_error_deg"] < 0.1, (ch, m["channels"][ch])


@pytest.mark.parametrize("name", list(REGISTRY))
def test_every_controller_returns_a_full_record(name):
    ctrl = make_controller(name, ROBOT, MPCConfig())
    ctrl.reset(Q_TEST)
    u, rec = ctrl.step(Q_TEST, TARGET_NEAR)
    assert u.shape == (6,) and np.all(np.isfinite(u))
    assert set(rec.cost) == {"J_y", "J_u", "J_du", "J_eps"}
    assert all(v >= 0 for v in rec.cost.values())
    assert rec.predicted_outputs.shape == (5, 6)
    assert rec.solve_time_s > 0 and rec.iterations >= 0


@pytest.mark.parametrize("name", list(REGISTRY))
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_every_controller_stays_within_limits_on_random_moves(name, seed):
    rng = np.random.default_rng(seed)
    start = np.radians([0, 10, 10, 0, 60, 0]) + rng.uniform(-0.4, 0.4, 6)
    goal = start + rng.uniform(-0.8, 0.8, 6)
    goal = np.clip(goal, ROBOT.limits.lower, ROBOT.limits.upper)
    target = ROBOT.pose(goal)
    sim = Simulation(SimulationConfig(controller=name, plant="ideal"), start_q=start, target=target)
    sim.run(4.0)
    rec = make_run_record(sim)
    s = rec["summary"]
    assert s["mv_bounds_respected"] and s["rate_bounds_respected"] and s["joint_ranges_respected"]
    assert np.all(np.isfinite(np.asarray(rec["u"], float)))


@pytest.mark.parametrize("name", list(REGISTRY))
def test_a_failed_solve_never_reaches_the_plant(name):
    sim = Simulation(SimulationConfig(controller=name, plant="ideal"))
    sim.controller.fault_injector = lambda k: k % 10 == 5
    sim.run(3.0)
    rec = make_run_record(sim)
    m, s = rec["metrics"], rec["summary"]
    assert m["failed_solves"] == 30
    assert m["fallbacks"] == 30
    assert s["mv_bounds_respected"] and s["rate_bounds_respected"]
    assert set(f for f in rec["fallback"] if f) == {"shifted"}
    assert m["channels"]["x"]["final_error_mm"] < 1.0  # the move still completes


def test_repeated_failures_decelerate_to_rest():
    ctrl = make_controller("ampc", ROBOT, MPCConfig())
    ctrl.reset(Q_TEST, np.radians([100, -50, 30, 0, 0, 0]))
    ctrl.fault_injector = lambda k: True
    us = []
    for _ in range(40):
        u, rec = ctrl.step(Q_TEST, TARGET_NEAR)
        us.append(u)
    du = np.abs(np.diff(np.vstack([np.radians([100, -50, 30, 0, 0, 0]), *us]), axis=0))
    assert np.all(du <= ctrl.du_max + 1e-12)
    assert rec.fallback == "decelerate"
    np.testing.assert_allclose(us[-1], 0.0, atol=1e-12)


def test_rti_tracks_within_one_percent_of_the_converged_nlp():
    errs = {}
    for method in ("rti", "sqp"):
        cfg = SimulationConfig(controller="nmpc", plant="ideal", mpc=MPCConfig(nmpc_method=method))
        sim = Simulation(cfg)
        sim.run(3.0)
        a = sim.recorder.arrays()
        errs[method] = np.linalg.norm(pose_error(a["target"], a["y"])[:, :3], axis=1)
    rms = {k: float(np.sqrt(np.mean(v**2))) for k, v in errs.items()}
    assert abs(rms["rti"] - rms["sqp"]) <= 0.01 * rms["sqp"], rms


def test_switching_controller_is_bumpless():
    sim = Simulation(SimulationConfig(controller="ampc", plant="ideal"))
    for _ in range(30):
        sim.step()
    u_before = sim.controller.u_prev.copy()
    sim.set_controller("nmpc")
    s = sim.step()
    assert np.all(np.abs(s.u - u_before) <= sim.controller.du_max + 1e-12)
    assert sim.config.controller == "nmpc"


def test_invalid_configuration_changes_nothing():
    sim = Simulation(SimulationConfig(controller="ampc"))
    before = sim.config
    with pytest.raises(ValueError, match="control_horizon"):
        sim.configure(SimulationConfig(mpc=MPCConfig(prediction_horizon=3, control_horizon=4)))
    assert sim.config is before


@pytest.mark.parametrize(
    "field,value,message",
    [
        ("prediction_horizon", 0, "prediction_horizon"),
        ("output_weights", (1.0,) * 5, "output_weights"),
        ("mv_weights", (-1.0,) * 6, "mv_weights"),
        ("mv_rate_max", (0.0,) * 6, "mv_rate_max"),
        ("ecr", float("nan"), "ecr"),
        ("qp_solver", "cplex", "qp_solver"),
    ],
)
def test_config_validation_names_the_field(field, value, message):
    with pytest.raises(ValueError, match=message):
        MPCConfig(**{field: value})


def test_rate_bound_readings():
    per_interval = MPCConfig().rate_limit_per_interval()
    per_s2 = MPCConfig(rate_bound_reading="per_s2").rate_limit_per_interval()
    np.testing.assert_allclose(per_interval, np.radians(10))
    np.testing.assert_allclose(per_s2, np.radians(10) * 0.01)


@pytest.mark.parametrize("orientation", ["log", "rpy"])
@pytest.mark.parametrize("name", list(REGISTRY))
def test_compiled_qp_builder_equals_the_numpy_reference(name, orientation):
    """Two implementations of the same QP: the compiled CasADi builder (what runs) and the
    numpy/Pinocchio one (written from the equations, kron-structured)."""
    ctrl = make_controller(name, ROBOT, MPCConfig(orientation_error=orientation))
    ctrl.reset(Q_TEST, np.radians([3, -2, 1, 4, -5, 2]))
    rng = np.random.default_rng(7)
    for _ in range(5):
        q = Q_TEST + rng.uniform(-0.3, 0.3, 6)
        target = ROBOT.pose(q + rng.uniform(-0.5, 0.5, 6))
        if name == "nmpc":
            ctrl.plan = rng.uniform(-0.5, 0.5, (3, 6))
            ref = ctrl.reference_qp(q, target)
            ctrl._q[:], ctrl._r[:] = q, target
            ctrl._lin[:] = ctrl._initial_guess().ravel()
        else:
            ref = ctrl.reference_qp(q, target)
            ctrl._q[:], ctrl._r[:] = q, target
            ctrl._set_linearisation()
        ctrl._build.trigger()
        for attr in ("H", "f", "A", "bu", "bl"):
            np.testing.assert_allclose(
                getattr(ctrl.qp, attr), getattr(ref, attr), rtol=1e-9, atol=1e-9, err_msg=attr
            )
        # the builder's unconstrained minimiser (its own Cholesky) and how far it breaks
        # the constraints, against numpy's solve of the reference QP
        z = np.linalg.solve(ref.H, -ref.f)
        np.testing.assert_allclose(ctrl._z_unc, z, rtol=1e-8, atol=1e-10)
        Az = np.concatenate([z, ref.A @ z])
        violation = max(np.max(ref.bl - Az), np.max(Az - ref.bu))
        assert ctrl._violation[0] == pytest.approx(violation, rel=1e-6, abs=1e-9)


def test_ipopt_solves_when_the_orientation_is_already_on_target():
    """The rotation-log error must keep finite derivatives at zero error (IPOPT reported a
    NaN gradient there once)."""
    ctrl = make_controller("nmpc", ROBOT, MPCConfig(nmpc_method="ipopt", solve_time_limit_s=5.0))
    ctrl.reset(Q_TEST)
    target = ROBOT.pose(Q_TEST) + np.array([0.05, 0.0, -0.05, 0.0, 0.0, 0.0])
    u, rec = ctrl.step(Q_TEST, target)
    assert rec.ok and rec.status == "Solve_Succeeded", rec.status
    assert np.abs(u).max() > 0.01
