"""The controllers and their explicit registry (name -> class)."""

from __future__ import annotations

from core.controllers.ampc import AdaptiveMPC
from core.controllers.base import MPCController, StepRecord
from core.controllers.config import MPCConfig
from core.controllers.lmpc import LinearMPC
from core.controllers.nmpc import NonlinearMPC
from core.robot import Robot

#: Every controller MPC Lab offers, in the paper's order. One line per controller.
REGISTRY: dict[str, type[MPCController]] = {
    "lmpc": LinearMPC,
    "ampc": AdaptiveMPC,
    "nmpc": NonlinearMPC,
}

CONTROLLER_NAMES = tuple(REGISTRY)


def make_controller(name: str, robot: Robot, config: MPCConfig | None = None) -> MPCController:
    """Build a registered controller by name."""
    try:
        cls = REGISTRY[name]
    except KeyError:
        raise ValueError(
            f"unknown controller {name!r}; choose from {', '.join(CONTROLLER_NAMES)}"
        ) from None
    return cls(robot, config)


__all__ = [
    "CONTROLLER_NAMES",
    "REGISTRY",
    "AdaptiveMPC",
    "LinearMPC",
    "MPCConfig",
    "MPCController",
    "NonlinearMPC",
    "StepRecord",
    "make_controller",
]
