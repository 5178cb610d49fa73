"""Lessons say what the simulator does; the race keeps its lanes in lockstep; run records
load back for replay, and bad files are refused with the field named."""

import json

import numpy as np
import pytest
from mpclab.core.lessons import lessons, run_lesson
from mpclab.core.race import Race
from mpclab.core.report import (
    RunRecordError,
    load_replay,
    load_run_record,
    make_run_record,
    to_json,
)
from mpclab.core.simulation import Simulation, SimulationConfig


def test_there_are_at_least_six_lessons_with_text_and_a_question():
    assert len(lessons()) >= 6
    ids = [lesson.id for lesson in lessons()]
    assert len(set(ids)) == len(ids)
    for lesson in lessons():
        assert len(lesson.text) > 80 and lesson.question.endswith("?")
        assert len(lesson.variants) >= 2
        json.dumps(lesson.to_dict())


@pytest.mark.parametrize("lesson", lessons(), ids=lambda lesson: lesson.id)
def test_every_lesson_shows_what_it_claims(lesson):
    records = run_lesson(lesson)
    for rec in records.values():
        assert rec["summary"]["mv_bounds_respected"] and rec["summary"]["rate_bounds_respected"]
    ok, message = lesson.check(records)
    assert ok, message


def test_race_lanes_share_the_target_and_stay_in_lockstep():
    race = Race(SimulationConfig(plant="ideal"))
    race.run(0.5)
    target = race.target + np.array([0.02, 0.0, 0.0, 0.0, 0.0, 0.0])
    race.set_target(target)
    race.run(0.5)
    assert set(race.lanes) == {"lmpc", "ampc", "nmpc"}
    for name, sim in race.lanes.items():
        assert sim.config.controller == name
        assert len(sim.recorder) == 100
        np.testing.assert_allclose(sim.target, target)
    rows = race.table()
    assert rows[0]["parameter"].startswith("Solution total time")
    assert {"lmpc", "ampc", "nmpc"} <= set(rows[0])


def test_a_run_record_round_trips_for_replay():
    sim = Simulation(SimulationConfig(plant="ideal"))
    sim.run(0.3)
    rec = load_run_record(to_json(make_run_record(sim)))
    assert len(rec["t"]) == 30 and len(rec["q"][0]) == 6


@pytest.mark.parametrize(
    "mutate,field",
    [
        (lambda r: r.pop("q"), "q"),
        (lambda r: r.__setitem__("u", r["u"][:-1]), "u"),
        (lambda r: r.__setitem__("schema", "other/1"), "schema"),
        (lambda r: r.__setitem__("target", [0, 0, 0]), "target"),
        (lambda r: r.__setitem__("t", list(reversed(r["t"]))), "t"),
        (lambda r: r["y"][3].__setitem__(2, "abc"), "y"),
    ],
)
def test_a_bad_run_record_is_refused_naming_the_field(mutate, field):
    sim = Simulation(SimulationConfig(plant="ideal"))
    sim.run(0.1)
    rec = json.loads(to_json(make_run_record(sim)))
    mutate(rec)
    with pytest.raises(RunRecordError, match=f"^{field}"):
        load_run_record(json.dumps(rec))


def test_not_json_is_refused():
    with pytest.raises(RunRecordError, match="not JSON"):
        load_run_record("{nope")


def _record_json(controller="ampc", duration=0.2):
    sim = Simulation(SimulationConfig(controller=controller, plant="ideal"))
    sim.run(duration)
    return make_run_record(sim)


def test_replay_loads_one_record_as_numpy_lanes():
    rec = _record_json()
    lanes = load_replay(to_json(rec))
    assert list(lanes) == ["ampc"]
    lane = lanes["ampc"]
    assert lane["q"].dtype == np.float64 and lane["q"].shape == (20, 6)
    np.testing.assert_array_equal(lane["y"], np.asarray(rec["y"]))
    np.testing.assert_array_equal(lane["target"], np.asarray(rec["target"]))


def test_replay_loads_a_comparison_as_one_lane_per_controller():
    doc = {name: _record_json(name) for name in ("lmpc", "ampc", "nmpc")}
    lanes = load_replay(to_json(doc))
    assert list(lanes) == ["lmpc", "ampc", "nmpc"]
    bad = json.loads(to_json(doc))
    bad["nmpc"]["q"] = bad["nmpc"]["q"][:-1]
    with pytest.raises(RunRecordError) as info:
        load_replay(json.dumps(bad))
    assert info.value.field == "nmpc.q"
    assert str(info.value).count("q:") == 1  # said once, not "schema: schema: ..."


@pytest.mark.parametrize(
    "doc",
    [
        {"schema": "mpclab.run/1", "t": 0},  # t not a list
        {"schema": "mpclab.run/1", "controller": [1], "t": []},  # an unhashable name
        {"schema": "mpclab.run/1", "controller": {"a": 1}},
        {"lmpc": {"schema": "mpclab.run/1", "t": 5}, "ampc": {"schema": "mpclab.run/1"}},
        [1, 2, 3],
        "a string",
        None,
    ],
)
def test_replay_of_a_malformed_record_is_a_run_record_error_not_a_crash(doc):
    """Every shape of JSON gets RunRecordError naming a field (the route's 422), never a
    TypeError on the way (which the server answered as a plain-text 500)."""
    with pytest.raises(RunRecordError) as info:
        load_replay(json.dumps(doc))
    assert info.value.field and info.value.message


def test_replay_refuses_more_samples_than_its_cap():
    rec = _record_json(duration=0.5)
    with pytest.raises(RunRecordError) as info:
        load_replay(to_json(rec), max_samples=49)
    assert info.value.field == "t"
    assert len(load_replay(to_json(rec), max_samples=50)["ampc"]["t"]) == 50
