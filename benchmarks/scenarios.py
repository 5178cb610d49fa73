"""The moves the bench times (standard, base rotation, wrist singularity, orientation change,
low reach). Targets that need the robot's kinematics are computed on first use."""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
from mpclab.core.robot import Robot
from mpclab.core.simulation import STANDARD_START_DEG, STANDARD_TARGET

DEG = math.pi / 180.0
READY_DEG = STANDARD_START_DEG


@dataclass(frozen=True)
class Scenario:
    name: str
    description: str
    start_deg: tuple[float, ...]  # (6,) [deg]
    target: tuple[float, ...]  # x, y, z [m], roll, pitch, yaw [rad]
    ik_seed_deg: tuple[float, ...] | None = None  # IK seed near a solution, if needed

    def start_q(self) -> np.ndarray:
        """Start joints (6,) [rad]."""
        return np.radians(self.start_deg)


#: The README's standard move (needs no kinematics: available without building a model).
STANDARD = Scenario(
    "standard", "the standard scenario (README)", STANDARD_START_DEG, tuple(STANDARD_TARGET)
)
SCENARIO_NAMES = (
    "standard",
    "base_rotation",
    "wrist_singularity",
    "orientation_change",
    "low_reach",
)


def _pose_at(robot: Robot, q_deg) -> tuple[float, ...]:
    return tuple(float(v) for v in robot.pose(np.radians(q_deg)))


@functools.cache
def scenarios() -> tuple[Scenario, ...]:
    """Every scenario, in :data:`SCENARIO_NAMES` order (builds the robot model once)."""
    robot = Robot()
    out = (
        STANDARD,
        Scenario(
            "base_rotation",
            "ready pose turned 120 deg about the base axis",
            READY_DEG,
            _pose_at(robot, (120.0, 0.0, 0.0, 0.0, 90.0, 0.0)),
            ik_seed_deg=(110.0, 5.0, 5.0, 5.0, 80.0, 5.0),
        ),
        Scenario(
            "wrist_singularity",
            "to q5 = 5 deg, near the wrist singularity",
            READY_DEG,
            _pose_at(robot, (25.0, 20.0, -10.0, 0.0, 5.0, 0.0)),
        ),
        Scenario(
            "orientation_change",
            "same position, rpy (180,0,180) -> (135,30,120) deg",
            READY_DEG,
            (0.302, 0.0, 0.558, 135.0 * DEG, 30.0 * DEG, 120.0 * DEG),
        ),
        Scenario(
            "low_reach",
            "extended and low: (0.45, -0.20, 0.12) m, tool down",
            READY_DEG,
            (0.45, -0.20, 0.12, math.pi, 0.0, math.pi),
            ik_seed_deg=(-20.0, 60.0, -10.0, 0.0, 40.0, -20.0),
        ),
    )
    assert tuple(s.name for s in out) == SCENARIO_NAMES
    return out


def scenario(name: str) -> Scenario:
    """The scenario called ``name`` (KeyError if there is none)."""
    if name == STANDARD.name:
        return STANDARD
    by_name = {s.name: s for s in scenarios()}
    return by_name[name]


def check_scenarios(robot: Robot | None = None) -> dict[str, dict]:
    """Each scenario's target checked reachable by ``Robot.inverse_kinematics`` (from the
    start joints, else from the scenario's seed), within the joint ranges."""
    robot = robot or Robot()
    out = {}
    for s in scenarios():
        q, ok = robot.inverse_kinematics(s.target, s.start_q(), iterations=500)
        seed = "start"
        if not ok and s.ik_seed_deg is not None:
            q, ok = robot.inverse_kinematics(s.target, np.radians(s.ik_seed_deg), iterations=500)
            seed = "ik_seed"
        ok = bool(ok and robot.within_limits(q))
        out[s.name] = {
            "reachable": ok,
            "ik_from": seed,
            "ik_q_deg": [round(float(v), 3) for v in np.degrees(q)],
        }
    return out
