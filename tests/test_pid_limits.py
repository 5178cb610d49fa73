"""PID gain limits (core.plant.PID_LIMITS, found by scripts/pid_sweep.py) and the stability
verdict (core.metrics.stability).

* The oracle claim: gains at the box's corners keep the arm stable and on target. Checked
  here through the live path (``Simulation.configure`` with a new ``PIDGains``), by signals
  that do not go through the verdict function: the final error, the joint speeds at rest,
  no hard stop, no torque held at its limit.
* Just outside the box, PIDGains refuses with a ConfigError naming the field and the joint.
* The probes of issue 12 (kp 1e5, ki 1e6, kd 1e3, kp 0) are refused, and they are indeed
  unstable: run outside the check, the verdict says what goes wrong.
* The verdict on runs whose nature is known from the physics (the explicit 1 kHz loop
  diverges for kp dt / M > 2; kp = 0 leaves the loop undamped) and on synthetic signals.
"""

from __future__ import annotations

import importlib.util
import math
import sys
from dataclasses import replace

import numpy as np
import pytest
from helpers import ROOT
from mpclab.core.errors import ConfigError
from mpclab.core.metrics import stability
from mpclab.core.plant import PID_LIMITS, PIDGains
from mpclab.core.robot import Robot
from mpclab.core.simulation import Simulation, SimulationConfig

GAINS = ("kp", "ki", "kd")
ROBOT = Robot()
LIMITS = ROBOT.limits


@pytest.fixture(scope="module")
def sweep():
    """scripts/pid_sweep.py as a module: its test moves and its runs outside the box."""
    spec = importlib.util.spec_from_file_location(
        "mpclab_pid_sweep", ROOT / "scripts" / "pid_sweep.py"
    )
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


def corner(signs: str) -> PIDGains:
    """The box's corner "+-+": kp at its top, ki at its low, kd at its top (all joints)."""
    return PIDGains(**{g: PID_LIMITS[g][s == "+"] for g, s in zip(GAINS, signs, strict=True)})


# -- the table --------------------------------------------------------------------------------
def test_the_table_holds_the_defaults_and_is_physically_bounded():
    d = PIDGains()
    for g in GAINS:
        lo, hi = (np.asarray(x, float) for x in PID_LIMITS[g])
        assert lo.shape == hi.shape == (6,)
        assert np.all(
            (0 <= lo) & (lo <= np.asarray(getattr(d, g))) & (np.asarray(getattr(d, g)) <= hi)
        )
    # kp > 0: without it the speed loop has no damping
    assert np.all(np.asarray(PID_LIMITS["kp"][0]) > 0)
    # the explicit 1 kHz loop (semi-implicit Euler) is stable only for kp dt / M + 2 kd / M
    # < 2: at the smallest inertia each joint reaches (random joints over the ranges), the
    # box's top corner keeps clear of it
    rng = np.random.default_rng(0)
    qs = rng.uniform(LIMITS.lower, LIMITS.upper, (4000, 6))
    m_min = np.min([np.diag(ROBOT.mass_matrix(q)) for q in qs], axis=0)
    kp, kd = np.asarray(PID_LIMITS["kp"][1]), np.asarray(PID_LIMITS["kd"][1])
    assert np.all((kp * 0.001 + 2 * kd) / m_min < 2.0), (kp * 0.001 + 2 * kd) / m_min


# -- the oracle claim: the corners are stable -------------------------------------------------
def _settled(sim: Simulation, seconds: float) -> dict:
    sim.reset(sim.start_q)
    n = round(seconds / sim.config.mpc.sample_time_s)
    tau_at_limit = 0
    for k in range(n):
        sim.step()
        if k >= n - 100:  # the last second
            tau_at_limit += int(np.any(np.abs(sim.plant.tau) >= LIMITS.effort * (1 - 1e-6)))
    qd = sim.recorder.arrays()["qd"]
    y = ROBOT.pose(sim.plant.q)
    return {
        "final_mm": 1000 * float(np.linalg.norm(y[:3] - sim.target[:3])),
        "speed_end": float(np.abs(qd[-50:]).max()),  # rad/s over the last 0.5 s
        "ringing": _ringing(qd),
        "limit_hits": sim.plant.limit_hits,
        "tau_at_limit": tau_at_limit,
        "finite": bool(np.all(np.isfinite(qd))),
    }


def _ringing(qd) -> tuple[float, float]:
    """The joint speeds' ringing (the largest RMS of their second differences, rad/s) over
    the last 0.5 s and the 0.5 s before."""
    last, before = (np.diff(w, 2, axis=0) for w in (qd[-50:], qd[-100:-50]))
    return tuple(float(np.sqrt((d**2).mean(axis=0)).max()) for d in (last, before))


def _settles(ringing) -> bool:
    """Quiet (below 1e-4 rad/s) or dying out (the last 0.5 s under 0.8 times the one
    before); a sustained oscillation keeps its level."""
    last, before = ringing
    return last < 1e-4 or last < 0.8 * before


#: The standard scenario at all 8 uniform corners (every joint at once), and the corners
#: that are the most critical by the physics on the moves that stress them: the top kp and
#: kd where the inertias are smallest (the folded arm: the explicit loop's limit
#: kp dt / M + 2 kd / M < 2), the low kp with the top ki where they are largest (the
#: stretched arm: the damping kp / (2 sqrt(ki M)) is least), the low kp and ki on the fast
#: base turn (the slowest loop under the MPC's fastest command).
CORNERS = [("standard", s) for s in ("---", "--+", "-+-", "-++", "+--", "+-+", "++-", "+++")] + [
    ("folded_hold", "+-+"),
    ("folded_hold", "+++"),
    ("unfold", "+++"),
    ("extended_turn", "-+-"),
    ("extended_turn", "-++"),
    ("base_turn", "---"),
]


@pytest.fixture(scope="module")
def move_sims(sweep):
    sims = {}

    def get(move: str) -> Simulation:
        if move not in sims:
            start, target, _ = sweep.MOVES[move]
            sims[move] = Simulation(
                SimulationConfig(controller="ampc"), robot=ROBOT, start_q=start, target=target
            )
        return sims[move]

    return get


@pytest.mark.parametrize("move,signs", CORNERS)
def test_a_corner_of_the_box_is_stable_and_on_target(move_sims, sweep, move, signs):
    sim = move_sims(move)
    sim.configure(replace(sim.config, pid=corner(signs)))  # the live path: set_gains
    r = _settled(sim, sweep.MOVES[move][2])
    assert r["finite"] and r["limit_hits"] == 0 and r["tau_at_limit"] == 0, r
    assert _settles(r["ringing"]) and r["speed_end"] < 0.05, r  # rad/s: coming to rest
    # on target; the folded hold: as near as on the ideal plant (the MPC crawls there)
    ideal_mm = sweep.ideal_errors("ampc", move)[0] if move == "folded_hold" else 0.0
    assert r["final_mm"] < ideal_mm + 1.0, (r, ideal_mm)


def test_the_corner_oracle_fails_on_an_oscillating_loop(move_sims, sweep):
    """The same signals on a run known to oscillate (kp = 0 on joint 3, set past the check
    on the plant): they say so."""
    start, target, _ = sweep.MOVES["standard"]
    sim = Simulation(SimulationConfig(controller="ampc"), robot=ROBOT, start_q=start, target=target)
    v = sweep.with_gains({("kp", 2): 0.0})
    sim.plant.set_gains(sweep.gains_table(v["kp"], v["ki"], v["kd"]))
    r = _settled(sim, 3.0)
    assert not _settles(r["ringing"]) and r["speed_end"] > 0.05, r


# -- refusals ---------------------------------------------------------------------------------
def _outside():
    for g in GAINS:
        lo, hi = PID_LIMITS[g]
        for j in range(6):
            yield g, j, hi[j] * 1.01 + 1e-9
            if lo[j] > 0:
                yield g, j, lo[j] * 0.99


@pytest.mark.parametrize("gain,joint,value", list(_outside()))
def test_just_outside_the_box_is_refused_naming_the_field_and_joint(gain, joint, value):
    values = list(getattr(PIDGains(), gain))
    values[joint] = value
    with pytest.raises(ConfigError) as e:
        PIDGains(**{gain: tuple(values)})
    assert e.value.field == f"pid.{gain}"
    lo, hi = PID_LIMITS[gain][0][joint], PID_LIMITS[gain][1][joint]
    assert f"joint {joint + 1}: {value:g} outside [{lo:g}, {hi:g}]" in e.value.message


def test_the_bounds_themselves_are_accepted():
    for signs in ("---", "+++", "+-+", "-+-"):
        corner(signs)


@pytest.mark.parametrize(
    "gain,value",
    [("kp", 1e5), ("ki", 1e6), ("kd", 1e3), ("kp", 0.0)],
)
def test_the_issue_probes_are_refused(gain, value):
    with pytest.raises(ConfigError) as e:
        PIDGains(**{gain: (value,) * 6})
    assert e.value.field == f"pid.{gain}" and "joint 1" in e.value.message


def test_the_zero_probes_inside_the_box_are_stable(move_sims):
    """ki = 0 and kd = 0 are inside (the plant compensates gravity, so no integral action is
    needed to hold): stable and on target."""
    sim = move_sims("standard")
    sim.configure(replace(sim.config, pid=PIDGains(ki=(0.0,) * 6, kd=(0.0,) * 6)))
    r = _settled(sim, 3.0)
    assert r["final_mm"] < 1.0 and _settles(r["ringing"]) and r["limit_hits"] == 0, r


# -- the verdict on runs ----------------------------------------------------------------------
def _run(sweep, changes: dict, move: str = "standard", controller: str = "ampc"):
    v = sweep.with_gains(changes)
    run = sweep.run_move(controller, move, sweep.gains_table(v["kp"], v["ki"], v["kd"]))
    return run, sweep.verdict(run)


@pytest.mark.parametrize("controller", ["ampc", "nmpc"])
def test_the_verdict_on_the_defaults_is_stable(sweep, controller):
    run, v = _run(sweep, {}, controller=controller)
    assert v["verdict"] == "stable" and v["joint"] is None, v
    assert sweep.classify(run)[0] == "stable"


@pytest.mark.parametrize(
    "changes,verdicts,joint",
    [
        # the issue's probes, everywhere at once: the arm falls or shakes
        ({("kp", j): 1e5 for j in range(6)}, {"saturated", "diverging"}, None),
        ({("ki", j): 1e6 for j in range(6)}, {"saturated", "diverging", "oscillating"}, None),
        ({("kd", j): 1e3 for j in range(6)}, {"saturated", "diverging"}, None),
        ({("kp", j): 0.0 for j in range(6)}, {"oscillating", "diverging", "saturated"}, None),
        # kp dt / M = 3 > 2 on joint 6 (M = 0.001 kg m^2): the explicit loop diverges
        ({("kp", 5): 3.0}, {"saturated", "diverging"}, 6),
        # kp = 0 on joint 3: M s^2 + ki has no damping (and explicit Euler adds energy)
        ({("kp", 2): 0.0}, {"oscillating"}, 3),
        # joint 5's damping kp / (2 sqrt(ki M)) = 0.16
        ({("ki", 4): 1000.0}, {"oscillating"}, 5),
    ],
)
def test_the_verdict_on_runs_known_unstable(sweep, changes, verdicts, joint):
    run, v = _run(sweep, changes)
    assert v["verdict"] in verdicts, v
    if joint is not None:
        assert v["joint"] == joint, v
        assert f"joint {joint}" in v["reason"]
    assert sweep.classify(run)[0] in ("oscillating", "diverging")


@pytest.mark.parametrize("move", ["standard", "extended_turn", "wrist_turn"])
def test_a_healthy_move_is_stable_in_every_window(sweep, move):
    """During the move too (the window holding its start, its fastest part): no false
    alarm at the defaults nor at the box's most lightly damped corner (kp low, ki top)."""
    for values in (
        sweep.default_values(),
        {g: list(PID_LIMITS[g][s == "+"]) for g, s in zip(GAINS, "-+-", strict=True)},
    ):
        run = sweep.run_move(
            "ampc", move, sweep.gains_table(values["kp"], values["ki"], values["kd"])
        )
        for end in range(150, len(run["t"]) + 1, 10):
            a = {k: run[k][:end] for k in ("t", "q", "qd", "u", "y", "tau")}
            v = stability(
                a["t"],
                a["q"],
                a["qd"],
                a["u"],
                run["target"][:end],
                a["y"],
                tau=a["tau"],
                limits=LIMITS,
            )
            assert v["verdict"] == "stable", (end, v)


def test_an_oscillating_loop_is_said_in_words(sweep):
    _, v = _run(sweep, {("kp", 2): 0.0})
    assert v["verdict"] == "oscillating" and v["frequency_hz"] > 4
    assert f"joint-speed loop of joint 3 oscillates at {v['frequency_hz']:.0f} Hz" in v["reason"]
    assert "PID" in v["reason"]


# -- the verdict on synthetic signals ---------------------------------------------------------
T = np.arange(0, 3.0, 0.01)


def _smooth_move(peak=2.0):
    """A joint speed profile of a move: up and down again in 1.5 s (raised cosine)."""
    s = np.where(T < 1.5, 0.5 * (1 - np.cos(2 * math.pi * T / 1.5)), 0.0) * peak
    return np.outer(s, [1, -0.5, 0.8, 1.2, -1, 1.5])


def _signals(qd, u=None):
    q = np.cumsum(qd, axis=0) * 0.01
    y = np.zeros((len(T), 6))
    return T, q, qd, qd if u is None else u, np.zeros(6), y


def test_a_smooth_fast_move_is_stable():
    v = stability(*_signals(_smooth_move()), limits=LIMITS)
    assert v["verdict"] == "stable", v


def test_a_loop_oscillating_at_37_hz_is_found_with_its_joint_and_frequency():
    command = _smooth_move()
    qd = command.copy()
    qd[:, 1] += 0.05 * np.sin(2 * math.pi * 37.0 * T)  # joint 2 shakes, its command is smooth
    v = stability(*_signals(qd, command), limits=LIMITS)
    assert v["verdict"] == "oscillating" and v["joint"] == 2, v
    assert v["frequency_hz"] == pytest.approx(37.0, abs=0.6)
    assert "joint-speed loop of joint 2 oscillates at 37 Hz" in v["reason"]
    assert "PID" in v["reason"]


def test_a_command_that_oscillates_is_the_mpc_loop():
    qd = _smooth_move()
    qd[:, 3] += 0.15 * np.sin(2 * math.pi * 8.0 * T)  # the joint follows its command
    v = stability(*_signals(qd, qd), limits=LIMITS)
    assert v["verdict"] == "oscillating" and v["joint"] == 4, v
    assert v["frequency_hz"] == pytest.approx(8.0, abs=0.6)
    assert v["loop_amplification"] == pytest.approx(1.0, abs=0.05)
    assert "MPC" in v["reason"]


def test_an_oscillation_that_dies_out_is_not_sustained():
    qd = _smooth_move()
    qd[:, 1] += 0.05 * np.sin(2 * math.pi * 20.0 * T) * np.exp(-T / 0.4)
    v = stability(*_signals(qd, _smooth_move()), limits=LIMITS)
    assert v["verdict"] == "stable", v


def test_not_a_number_is_diverging():
    qd = _smooth_move()
    qd[-5:, 4] = np.nan
    v = stability(*_signals(qd))
    assert v["verdict"] == "diverging" and v["joint"] == 5, v


def test_speeds_far_beyond_the_limits_are_diverging():
    qd = _smooth_move()
    qd[-20:, 0] = 3 * LIMITS.velocity[0]
    v = stability(*_signals(qd), limits=LIMITS)
    assert v["verdict"] == "diverging" and v["joint"] == 1, v


def test_a_torque_held_at_its_limit_is_saturated():
    qd = _smooth_move()
    tau = np.zeros((len(T), 6))
    tau[len(T) // 4 :, 2] = LIMITS.effort[2]  # 3/4 of the window
    v = stability(*_signals(qd), tau=tau, limits=LIMITS)
    assert v["verdict"] == "saturated" and v["joint"] == 3, v
    assert "35 N m" in v["reason"]
    tau[: len(T) * 3 // 4, 2] = 0.0  # 1/4 of the window only: a move's peak, not saturation
    assert stability(*_signals(qd), tau=tau, limits=LIMITS)["verdict"] == "stable"


def test_a_joint_at_its_hard_stop_is_saturated():
    t, q, qd, u, target, y = _signals(_smooth_move(0.0))
    q[-30:, 2] = LIMITS.lower[2]
    v = stability(t, q, qd, u, target, y, limits=LIMITS)
    assert v["verdict"] == "saturated" and v["joint"] == 3, v
    assert "hard stop" in v["reason"]


def test_only_the_window_counts():
    qd = _smooth_move()
    t = np.arange(0, 6.0, 0.01)
    qd = np.vstack([qd, qd])
    qd[:150, 1] += 0.05 * np.sin(2 * math.pi * 37.0 * t[:150])  # long before the window
    q = np.cumsum(qd, axis=0) * 0.01
    v = stability(t, q, qd, qd, np.zeros(6), np.zeros((len(t), 6)), window_s=2.0)
    assert v["verdict"] == "stable" and v["window_s"] == pytest.approx(2.0), v
