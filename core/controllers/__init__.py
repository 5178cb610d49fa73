"""The controllers and their explicit registry (name -> class)."""

from __future__ import annotations

from mpclab.core.controllers.ampc import AdaptiveMPC
from mpclab.core.controllers.base import MPCController, StepRecord
from mpclab.core.controllers.config import MPCConfig
from mpclab.core.controllers.lmpc import LinearMPC
from mpclab.core.controllers.nmpc import NonlinearMPC
from mpclab.core.errors import ConfigError
from mpclab.core.robot import Robot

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
        raise ConfigError(
            "controller", f"unknown controller {name!r}; choose from {', '.join(CONTROLLER_NAMES)}"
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
