"""A race: the three controllers driven side by side on the same target.

Each lane is a full :class:`core.simulation.Simulation` (own plant, own controller, same start
and configuration but for the controller); :meth:`Race.step` advances all lanes by one
control period, so they stay in lockstep on the same set-points.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
from mpclab.core.controllers import CONTROLLER_NAMES
from mpclab.core.report import make_run_record, table3_rows
from mpclab.core.robot import Robot
from mpclab.core.simulation import Sample, Simulation, SimulationConfig


class Race:
    def __init__(
        self,
        config: SimulationConfig | None = None,
        robot: Robot | None = None,
        start_q=None,
        target=None,
        controllers=CONTROLLER_NAMES,
    ):
        base = config or SimulationConfig()
        robot = robot or Robot()
        self.lanes: dict[str, Simulation] = {
            name: Simulation(
                replace(base, controller=name),
                robot=Robot(robot.model),
                start_q=start_q,
                target=target,
            )
            for name in controllers
        }

    @property
    def t(self) -> float:
        return next(iter(self.lanes.values())).t

    @property
    def target(self) -> np.ndarray:
        return next(iter(self.lanes.values())).target

    def set_target(self, target) -> None:
        for sim in self.lanes.values():
            sim.set_target(target)

    def configure(self, config: SimulationConfig) -> None:
        """Apply a configuration to every lane (each keeps its own controller). Nothing
        changes unless every lane accepts it."""
        configs = {name: replace(config, controller=name) for name in self.lanes}
        for name, sim in self.lanes.items():  # validate all first
            Simulation(configs[name], robot=sim.robot, start_q=sim.plant.q.copy())
        for name, sim in self.lanes.items():
            sim.configure(configs[name])

    def reset(self, start_q=None) -> None:
        for sim in self.lanes.values():
            sim.reset(start_q)

    def step(self) -> dict[str, Sample]:
        return {name: sim.step() for name, sim in self.lanes.items()}

    def run(self, duration_s: float) -> None:
        n = round(duration_s / next(iter(self.lanes.values())).config.mpc.sample_time_s)
        for _ in range(n):
            self.step()

    def records(self) -> dict[str, dict]:
        return {name: make_run_record(sim) for name, sim in self.lanes.items()}

    def table(self) -> list[dict]:
        """The live Table 3 over the current move."""
        return table3_rows(self.records())
