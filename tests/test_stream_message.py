"""The stream's samples messages across a controller switch (the single lane is renamed
mid-stream) and in a race (every lane), from a real session's buffer."""

import numpy as np
from mpclab.app.api import samples_message
from mpclab.app.sessions import SessionManager
from mpclab.core.simulation import SimulationConfig


def test_a_controller_switch_mid_stream_keeps_the_message_whole():
    manager = SessionManager(max_sessions=4, max_per_client=4)
    s = manager.create(owner="t", mode="ampc")
    s.step_now(5)
    s.configure(SimulationConfig(controller="nmpc"))  # the lane is now "nmpc"
    s.step_now(5)
    epoch, _seq, items = s.stream_since(0)
    assert {next(iter(it[2])) for it in items} == {"ampc", "nmpc"}
    message = samples_message(epoch, items)
    assert len(message["t"]) == len(message["y"]) == len(message["solve_time_s"]) == 10
    assert "lanes" not in message  # one lane: its fields at the top level only
    np.testing.assert_array_equal(message["y"][-1], items[-1][2]["nmpc"][0])


def test_a_race_sends_every_lane():
    manager = SessionManager(max_sessions=4, max_per_client=4)
    s = manager.create(owner="t", mode="race")
    s.step_now(4)
    epoch, _seq, items = s.stream_since(0)
    message = samples_message(epoch, items)
    assert set(message["lanes"]) == {"lmpc", "ampc", "nmpc"}
    for lane in message["lanes"].values():
        assert len(lane["u"]) == 4
    assert message["y"] == message["lanes"]["lmpc"]["y"]  # the primary lane on top
