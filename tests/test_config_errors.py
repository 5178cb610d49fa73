"""The engine refuses a bad setting with a typed ConfigError naming the field (the web
layer maps ``field`` onto its own names instead of parsing message strings)."""

import math

import numpy as np
import pytest
from mpclab.core.controllers import MPCConfig, make_controller
from mpclab.core.errors import ConfigError
from mpclab.core.plant import PIDGains
from mpclab.core.robot import Robot
from mpclab.core.simulation import FaultInjection, Simulation, SimulationConfig


@pytest.mark.parametrize(
    ("build", "field"),
    [
        (lambda: MPCConfig(prediction_horizon=0), "prediction_horizon"),
        (lambda: MPCConfig(prediction_horizon=5, control_horizon=6), "control_horizon"),
        (lambda: MPCConfig(output_weights=(1.0,) * 5), "output_weights"),
        (lambda: MPCConfig(mv_weights=(math.nan,) * 6), "mv_weights"),
        (lambda: MPCConfig(mv_max=(0.0,) * 6), "mv_max"),
        (lambda: MPCConfig(ecr=-1.0), "ecr"),
        (lambda: MPCConfig(qp_solver="cplex"), "qp_solver"),
        (lambda: MPCConfig(nmpc_method="newton"), "nmpc_method"),
        (lambda: MPCConfig(output_min=(1.0,) * 6, output_max=(0.0,) * 6), "output_min"),
        (lambda: PIDGains(kp=(-1.0,) * 6), "pid.kp"),
        (lambda: SimulationConfig(controller="pid"), "controller"),
        (lambda: SimulationConfig(plant="rigid"), "plant"),
        (lambda: SimulationConfig(plant_dt_s=0.003), "plant_dt_s"),
        (lambda: FaultInjection(fail_every=-1), "faults.fail_every"),
        (lambda: Simulation(start_q=np.full(6, 10.0)), "start"),
        (lambda: Simulation().set_target([0.4, 0.2, math.inf, 0, 0, 0]), "target"),
        (lambda: Simulation().run(-1.0), "duration"),
        (lambda: make_controller("mpc", Robot()), "controller"),
    ],
)
def test_refusals_name_their_field(build, field):
    with pytest.raises(ConfigError) as info:
        build()
    assert info.value.field == field
    assert str(info.value).startswith(f"{field}: ")
    assert isinstance(info.value, ValueError)


def test_every_problem_found_at_once_is_kept():
    with pytest.raises(ConfigError) as info:
        MPCConfig(prediction_horizon=0, ecr=-1.0, qp_solver="x")
    fields = [info.value.field, *(o.field for o in info.value.others)]
    # control_horizon (3) is above the (bad) prediction horizon too
    assert fields == ["prediction_horizon", "control_horizon", "ecr", "qp_solver"]


def test_config_errors_cross_process_boundaries():
    import pickle

    from mpclab.core.report import RunRecordError

    err = ConfigError("ecr", "must be >= 0", (ConfigError("qp_solver", "one of daqp, osqp"),))
    back = pickle.loads(pickle.dumps(err))
    assert (back.field, back.message, str(back)) == (err.field, err.message, str(err))
    rec = pickle.loads(pickle.dumps(RunRecordError("lmpc.q", "non-finite values")))
    assert (rec.field, str(rec)) == ("lmpc.q", "lmpc.q: non-finite values")
