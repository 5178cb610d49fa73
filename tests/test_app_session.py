"""The live session without a server: bounded memory, set-point bookkeeping after trimming,
metrics of the current move, snapshots, rejected changes touching nothing."""

from __future__ import annotations

import math

import numpy as np
import pytest
from mpclab.app import session as session_module
from mpclab.app.api import ConfigIn, FieldError, merged_config
from mpclab.app.server import is_loopback
from mpclab.app.session import LiveSession
from mpclab.core.controllers import MPCConfig
from mpclab.core.simulation import SimulationConfig


@pytest.fixture
def live():
    return LiveSession()  # not started: the test steps it


def test_recorder_stays_bounded_and_keeps_the_current_move(live, monkeypatch):
    monkeypatch.setattr(session_module, "RECORD_MAX_S", 20.0)
    monkeypatch.setattr(session_module, "RECORD_BEFORE_MOVE_S", 2.0)
    live.step_now(600)
    target = [0.42, 0.1, 0.45, math.pi, 0.0, math.radians(120)]
    live.set_target(target)
    live.step_now(1500)  # 21 s in all, trimmed every 5 s: 4 s before the move go
    rec = live.sim.recorder
    assert len(rec) == 2100 - 400
    assert rec.t[0] == pytest.approx(4.0)
    t, i = live.sim.target_changes[-1]
    assert t == pytest.approx(6.0)
    # the index of the set-point change still points at the first sample of the move
    assert 0 <= i < len(rec) and rec.t[i] == pytest.approx(6.0)
    assert np.allclose(rec.target[i], target) and not np.allclose(rec.target[i - 1], target)
    assert all(len(getattr(rec, name)) == len(rec) for name in session_module._RECORDER_LISTS)
    record = live.recorded_run()  # core's run record over the trimmed recorder
    assert record["metrics"]["move_start_s"] == pytest.approx(6.0)
    assert len(record["t"]) == len(rec)
    # a move longer than RECORD_MAX_S keeps only its last RECORD_MAX_S (+ one trim period)
    live.step_now(2000)
    assert len(rec) <= 2000 + 500
    assert live.sim.target_changes[0] == (pytest.approx(rec.t[0]), 0)


def test_metrics_are_of_the_current_move(live):
    live.step_now(300)
    live.set_target([0.40, 0.0, 0.45, math.pi, 0.0, math.radians(150)])
    live.step_now(300)
    m = live.update_metrics(force=True)
    assert m["move_start_s"] == pytest.approx(3.0)
    assert m["samples"] == 300
    y = m["channels"]["y"]
    assert y["step"] == pytest.approx(-0.2, abs=1e-3) and y["rise_time_s"] is not None
    assert m["solve_time"]["steps"] == 300


def test_snapshot_is_json_safe_si(live):
    live.step_now(5)
    s = live.snapshot()
    assert s["t"] == pytest.approx(0.05) and len(s["q"]) == 6 and len(s["y"]) == 6
    assert isinstance(s["q"][0], float) and s["last_step"]["ok"] in (True, False)


def test_a_rejected_configuration_changes_nothing(live):
    before = live.sim.config
    with pytest.raises(FieldError) as err:
        merged_config(
            before,
            ConfigIn.model_validate(
                {"controller": "nmpc", "mpc": {"prediction_horizon": 2, "control_horizon": 3}}
            ),
            live.robot,
        )
    assert err.value.field == "mpc.control_horizon"
    with pytest.raises(ValueError):
        live.configure(SimulationConfig(mpc=MPCConfig(sample_time_s=0.02), plant_dt_s=0.001))
    assert live.sim.config is before


def test_stream_gives_each_sample_once(live):
    live.step_now(10)
    epoch, seq, items = live.stream_since(0)
    assert [it[0] for it in items] == list(range(1, 11))
    live.step_now(3)
    _, seq2, items2 = live.stream_since(seq)
    assert [it[0] for it in items2] == [11, 12, 13] and seq2 == 13
    live.reset()
    assert live.stream_since(seq2)[0] == epoch + 1


def test_loopback_detection():
    assert is_loopback("127.0.0.1") and is_loopback("::1") and is_loopback("localhost")
    assert not is_loopback("0.0.0.0") and not is_loopback("192.168.1.5")
