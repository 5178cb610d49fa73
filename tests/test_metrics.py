"""Metrics on synthetic signals whose answers are known in closed form."""

import math

import numpy as np
import pinocchio as pin
import pytest
from mpclab.core.metrics import channel_metrics, run_metrics, solve_time_summary

T = np.arange(0, 15, 0.001)


def test_first_order_step_rise_time_is_tau_ln9():
    tau, step = 0.5, 0.2
    y = step * (1 - np.exp(-T / tau))
    m = channel_metrics(T, y, step, is_angle=False)
    assert m["rise_time_s"] == pytest.approx(tau * math.log(9), abs=2e-3)
    assert m["overshoot_pct"] == pytest.approx(0.0, abs=1e-12)
    assert m["settling_time_s"] == pytest.approx(tau * math.log(50), abs=2e-3)
    assert m["accuracy_pct"] == pytest.approx(100 * (1 - math.exp(-15 / tau)), abs=1e-9)


def test_second_order_overshoot_matches_the_damping_formula():
    zeta, wn, step = 0.3, 4.0, 0.15
    wd = wn * math.sqrt(1 - zeta**2)
    phi = math.acos(zeta)
    y = step * (1 - np.exp(-zeta * wn * T) * np.sin(wd * T + phi) / math.sqrt(1 - zeta**2))
    m = channel_metrics(T, y, step, is_angle=False)
    expected = 100 * math.exp(-math.pi * zeta / math.sqrt(1 - zeta**2))
    assert m["overshoot_pct"] == pytest.approx(expected, rel=1e-3)


def test_accuracy_and_rmse_of_a_constant_offset():
    y = np.full_like(T, 0.09)  # a step of 0.1 m that stops 1 cm short from the start
    y[0] = 0.0
    m = channel_metrics(T, y, 0.1, is_angle=False)
    assert m["accuracy_pct"] == pytest.approx(90.0)
    expected_rmse = math.sqrt((0.1**2 + (len(T) - 1) * 0.01**2) / len(T))
    assert m["rmse_m"] == pytest.approx(expected_rmse)
    assert m["final_error_mm"] == pytest.approx(10.0)
    assert m["settling_time_s"] is None  # never within 2 % of the step


def test_negative_steps_are_measured_like_positive_ones():
    tau = 0.3
    up = channel_metrics(T, 0.2 * (1 - np.exp(-T / tau)), 0.2, is_angle=False)
    down = channel_metrics(T, 1.0 - 0.2 * (1 - np.exp(-T / tau)), 0.8, is_angle=False)
    for k in ("rise_time_s", "overshoot_pct", "accuracy_pct", "settling_time_s", "rmse_m"):
        assert up[k] == pytest.approx(down[k], abs=1e-9)


def test_small_steps_report_relative_metrics_as_not_applicable():
    y = 0.005 * (1 - np.exp(-T))
    m = channel_metrics(T, y, 0.005, is_angle=False)
    assert not m["applicable"]
    assert m["rise_time_s"] is None and m["overshoot_pct"] is None
    assert m["accuracy_pct"] is None and m["settling_time_s"] is None
    assert m["rmse_m"] > 0
    a = channel_metrics(T, np.radians(0.5) * (1 - np.exp(-T)), np.radians(0.5), is_angle=True)
    assert not a["applicable"]


def test_angle_step_across_180_degrees():
    """170 deg -> -170 deg is a 20 deg move through 180, not a 340 deg one."""
    tau = 0.4
    path = math.radians(170) + math.radians(20) * (1 - np.exp(-T / tau))
    wrapped = np.pi - np.mod(np.pi - path, 2 * np.pi)
    m = channel_metrics(T, wrapped, math.radians(-170), is_angle=True)
    assert m["step"] == pytest.approx(math.radians(20))
    assert m["rise_time_s"] == pytest.approx(tau * math.log(9), abs=2e-3)
    assert m["overshoot_pct"] == pytest.approx(0.0, abs=1e-9)
    assert m["final_error_deg"] < 1e-6


def test_target_at_roll_180_from_minus_179():
    y = np.full_like(T, math.radians(-179.0))
    m = channel_metrics(T, y, math.pi, is_angle=True)
    assert m["final_error_deg"] == pytest.approx(1.0)


def test_solve_time_summary_counts_deadline_misses():
    st = np.array([0.001] * 98 + [0.02, 0.03])
    s = solve_time_summary(st, 0.01)
    assert s["deadline_misses"] == 2
    assert s["median_s"] == pytest.approx(0.001)
    assert s["max_s"] == pytest.approx(0.03)
    assert s["total_s"] == pytest.approx(0.098 + 0.05)


def test_run_metrics_measures_from_the_given_start():
    t = np.arange(0, 4, 0.01)
    y = np.zeros((len(t), 6))
    target = np.zeros((len(t), 6))
    target[200:, 0] = 0.1  # set-point change at 2 s
    y[200:, 0] = 0.1 * (1 - np.exp(-(t[200:] - 2.0) / 0.2))
    m = run_metrics(t, y, target, np.full(len(t), 1e-4), 0.01, start=200)
    assert m["move_start_s"] == pytest.approx(2.0)
    assert m["channels"]["x"]["rise_time_s"] == pytest.approx(0.2 * math.log(9), abs=0.01)
    assert not m["channels"]["y"]["applicable"]


def test_orientation_error_is_the_rotation_angle_whatever_the_rpy():
    from mpclab.core.metrics import orientation_metrics

    # the same rotation written two ways at pitch = 90 deg: no error
    same = orientation_metrics(np.radians([[30.0, 90.0, 30.0]]), np.radians([0.0, 90.0, 0.0]))
    assert same["final_error_deg"] == pytest.approx(0.0, abs=1e-12)
    # a pure 10 deg turn about base z
    turn = orientation_metrics(np.radians([[180.0, 0.0, 170.0]]), np.radians([180.0, 0.0, 180.0]))
    assert turn["final_error_deg"] == pytest.approx(10.0, abs=1e-12)


def _trace_angle_deg(rpy, target_rpy):
    """The oracle: the angle from the arccos of the trace of R_target^T R, what
    core/metrics.py computed before it used scipy's Rotation (loses precision near 0)."""
    Rt = pin.rpy.rpyToMatrix(*target_rpy)
    R = pin.rpy.rpyToMatrix(*rpy)
    return math.degrees(math.acos(np.clip((np.trace(Rt.T @ R) - 1.0) / 2.0, -1.0, 1.0)))


def test_orientation_angle_equals_the_trace_formula_and_scipy_at_random_rotations():
    from mpclab.core.metrics import orientation_metrics
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(4)
    rpy = rng.uniform(-math.pi, math.pi, (500, 3))
    target = rng.uniform(-math.pi, math.pi, (500, 3))
    # scipy: "xyz" (fixed axes) is Rz(yaw) Ry(pitch) Rx(roll); magnitude from the quaternion
    scipy_deg = np.degrees(
        (Rotation.from_euler("xyz", target).inv() * Rotation.from_euler("xyz", rpy)).magnitude()
    )
    for r, t, ref in zip(rpy, target, scipy_deg, strict=True):
        got = orientation_metrics(r[None, :], t)["final_error_deg"]
        assert got == pytest.approx(ref, rel=0, abs=1e-12)
        # the trace formula is well conditioned away from 0 and 180 deg
        assert got == pytest.approx(_trace_angle_deg(r, t), rel=0, abs=1e-6)
    m = orientation_metrics(rpy, target)
    assert m["initial_error_deg"] == pytest.approx(scipy_deg[0], rel=0, abs=1e-12)
    assert m["rmse_deg"] == pytest.approx(math.sqrt(np.mean(scipy_deg**2)), rel=1e-13)


@pytest.mark.parametrize("angle_rad", [1e-3, 1e-5, 1e-7, 1e-9])
def test_orientation_angle_is_exact_at_small_angles(angle_rad):
    """A known rotation of angle_rad about a random axis after a random target: the angle
    comes back to 1e-12 deg (measured: within 6e-14 deg; the arccos of the trace was off by
    5e-11 deg at 1e-3 rad and 5e-7 deg at 1e-7 rad)."""
    from mpclab.core.metrics import orientation_metrics

    rng = np.random.default_rng(int(-math.log10(angle_rad)))
    for _ in range(20):
        target = rng.uniform(-math.pi, math.pi, 3)
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        R = pin.rpy.rpyToMatrix(*target) @ pin.exp3(angle_rad * axis)
        rpy = pin.rpy.matrixToRpy(R)
        got = orientation_metrics(rpy[None, :], target)["final_error_deg"]
        assert got == pytest.approx(math.degrees(angle_rad), rel=0, abs=1e-12)


def test_solve_time_quantiles_equal_numpys():
    rng = np.random.default_rng(7)
    for n in (1, 2, 3, 10, 101, 1000):
        st = rng.exponential(2e-5, n)
        s = solve_time_summary(st, 0.01)
        assert s["median_s"] == pytest.approx(float(np.median(st)), rel=1e-12)
        assert s["p99_s"] == pytest.approx(float(np.percentile(st, 99)), rel=1e-12)
        assert s["max_s"] == float(st.max())
