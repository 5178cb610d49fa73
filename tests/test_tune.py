"""mpclab tune and sweep: studies that finish, resume and write presets a run reproduces;
constraints that mark infeasible regions; presets that load in one place and refuse bad
values; the shipped tuned presets' claim against the paper's Table 3."""

from __future__ import annotations

import json
import math
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from mpclab.core import tune
from mpclab.core.controllers import MPCConfig
from mpclab.core.errors import ConfigError
from mpclab.core.metrics import PAPER_TABLE3, run_metrics
from mpclab.core.presets import PRESET_SCHEMA, load_preset, read_preset, tuned_preset_path
from mpclab.core.robot import Robot

MPCLAB = [sys.executable, "-m", "mpclab.app.cli"]
#: a small space inside the compiled horizons (the paper's): weights only
SMALL_SPACE = {
    "output_weight_position": {"low": 30.0, "high": 300.0, "log": True},
    "mv_weight": {"low": 0.3, "high": 3.0, "log": True},
    "rate_weight": {"low": 0.01, "high": 0.3, "log": True},
}


def cli(*args, timeout=600, cwd=None):
    return subprocess.run(
        [*MPCLAB, *args], capture_output=True, text=True, timeout=timeout, cwd=cwd
    )


# ------------------------------------------------------------------------ the metric
def test_move_overshoot_is_the_peak_beyond_the_target_along_the_move():
    # a straight move 0 -> (0.1, 0, 0) that peaks past the target, with a sideways wobble
    # (which is not overshoot), then settles; and one that stops short (0 %)
    t = np.linspace(0, 1, 101)
    x = 0.1 * (1 - np.exp(-4 * t) * np.cos(9 * t))  # a damped step: peaks past 0.1
    y = np.zeros((101, 6))
    y[:, 0] = x
    y[:, 1] = 0.02 * np.sin(2 * np.pi * t)
    target = np.array([0.1, 0, 0, 0, 0, 0])
    expected = (np.max(x) - 0.1) / 0.1 * 100
    assert expected > 5
    assert tune.move_overshoot_pct(y, target) == pytest.approx(expected, rel=1e-12)
    short = y.copy()
    short[:, 0] = 0.09 * (1 - np.exp(-8 * t))
    assert tune.move_overshoot_pct(short, target) == 0.0
    # the same move in any direction: rotation invariant
    R = np.linalg.qr(np.random.default_rng(3).normal(size=(3, 3)))[0]
    rotated = y.copy()
    rotated[:, :3] = y[:, :3] @ R.T
    rt = target.copy()
    rt[:3] = R @ target[:3]
    assert tune.move_overshoot_pct(rotated, rt) == pytest.approx(expected, rel=1e-9)
    figs = tune.move_figures(t, y, target)
    assert figs["length_m"] == pytest.approx(0.1)
    assert 0 < figs["rise_time_s"] < 0.5
    # along a single axis it is the per-channel overshoot of core.metrics
    ch = run_metrics(t, y, target, np.zeros(101), 0.01)["channels"]["x"]
    assert tune.move_overshoot_pct(y, target) == pytest.approx(ch["overshoot_pct"], rel=1e-9)


def test_random_moves_are_reachable_and_inside_the_bounds():
    robot = Robot()
    mpc = MPCConfig()
    moves = tune.random_moves(25, seed=7, robot=robot)
    assert len(moves) == 25
    assert moves == tune.random_moves(25, seed=7, robot=robot)  # drawn from the seed
    assert moves[0] != tune.random_moves(1, seed=8, robot=robot)[0]
    for m in moves:
        q = np.array(m.start_q)
        assert robot.within_limits(q)
        p0 = robot.pose(q)
        target = np.array(m.target)
        for p in (p0, target):
            assert np.all(p[:3] > mpc.output_min[:3]) and np.all(p[:3] < mpc.output_max[:3])
        assert np.linalg.norm(target[:3] - p0[:3]) >= tune.MIN_MOVE_M
        # reachable: the target is the pose of joints within the ranges (IK finds them)
        q_ik, ok = robot.inverse_kinematics(target, q, iterations=500)
        assert ok and robot.within_limits(q_ik)


def test_a_suite_names_its_moves_and_their_seeds():
    robot = Robot()
    suite = tune.parse_moves("standard,random:3,random:2@8", seed=7, robot=robot)
    assert suite[0] == tune.standard_move()
    assert suite[1:4] == tune.random_moves(3, seed=7, robot=robot)
    assert suite[4:] == tune.random_moves(2, seed=8, robot=robot)
    for bad in ("random:2@x", "random:@3", "random:0@3", "random:2@", "random:2@-5", "randoms:2"):
        with pytest.raises(ConfigError) as e:
            tune.parse_moves(bad, seed=7, robot=robot)
        assert e.value.field == "moves", bad


def test_each_pick_rule_takes_its_own_trial_of_the_feasible_front():
    """Hand-made trials (overshoot, rise time, rmse, p99 step time): every rule picks a
    different trial, worked out by hand; an infeasible trial that beats them all and a
    dominated one are never picked."""
    from types import SimpleNamespace

    def trial(number, values, bounds=0.0):
        return SimpleNamespace(
            number=number, values=list(values), constraints={"bounds": bounds, "completed": 0.0}
        )

    trials = [
        trial(0, (0, 10, 10, 10)),  # lowest overshoot (ties with 7: nearer the ideal)
        trial(1, (10, 0, 10, 10)),  # fastest rise
        trial(2, (10, 10, 0, 10)),  # lowest rmse
        trial(3, (10, 10, 10, 0)),  # fastest step
        trial(4, (4, 4, 4, 4)),  # the knee: scaled (0.4, 1/3, 0.4, 0.4), 0.77 from the ideal
        trial(5, (5, 5, 5, 5)),  # dominated by 4
        trial(6, (0, 0, 0, 0), bounds=1.0),  # beats all, breaks a bound
        trial(7, (0, 12, 9, 10)),  # overshoot 0 too: scaled 1.68 from the ideal, 0 at 1.64
    ]
    assert tune.OBJECTIVES == ("overshoot_pct", "rise_time_s", "rmse_rel", "solve_time_p99_s")
    assert sorted(t.number for t in tune.feasible_front(trials)) == [0, 1, 2, 3, 4, 7]
    picks = {rule: tune.pick_trial(trials, rule).number for rule in ("knee", *tune.OBJECTIVES)}
    assert picks == {
        "knee": 4,
        "overshoot_pct": 0,
        "rise_time_s": 1,
        "rmse_rel": 2,
        "solve_time_p99_s": 3,
    }
    with pytest.raises(ConfigError) as e:
        tune.pick_trial(trials, "fastest")
    assert e.value.field == "pick"


def test_a_validated_pick_skips_broken_hard_bounds_lost_moves_and_lost_accuracy():
    def row(trial, overshoot, final_mm, hard=0.0, not_completed=0.1):
        return {
            "trial": trial,
            "mean_overshoot_pct": overshoot,
            "mean_final_error_mm": final_mm,
            "hard_bounds_excess": hard,
            "output_bounds_excess": 0.0,
            "completed": not_completed,  # the share of the moves not completed
        }

    base = row(None, 9.0, 1.00)
    rows = [
        row(4, 1.0, 0.5, hard=1e-3),  # lowest overshoot, but an MV or joint bound broke
        row(3, 1.5, 0.5, not_completed=0.2),  # a move fewer completed than the base
        row(5, 2.0, 1.06),  # the final error 0.06 mm worse than the base's
        row(7, 3.0, 1.05),
        row(6, 3.0, 0.2, not_completed=0.0),  # a tie in overshoot: the lower trial number
        row(8, 4.0, 0.1),
    ]
    assert tune.pick_validated([*rows, base])["trial"] == 6
    assert tune.pick_validated([*rows[:3], base]) is None
    assert tune.pick_validated([{"trial": 9, "error": "bad"}, base]) is None
    assert tune.validation_figures(rows[1])["not_completed"] == 0.2


def test_a_point_whose_run_raises_is_an_error_row_and_the_others_run(monkeypatch):
    """A fault injected in one configuration's run: its row says the error, the other
    points of the same run_points call still run (a sweep's grid, a validated front)."""
    calls = []
    real = tune.Evaluator.evaluate

    def evaluate(self, mpc):
        calls.append(mpc.ecr)
        if mpc.ecr == 77.0:
            raise np.linalg.LinAlgError("singular")
        return real(self, mpc)

    monkeypatch.setattr(tune.Evaluator, "evaluate", evaluate)
    spec = tune.TuneSpec(controller="lmpc", moves="standard", duration_s=1.0)
    rows = tune.run_points(spec, [{"ecr": 77.0}, {"ecr": 500.0}])
    assert calls == [77.0, 500.0]
    assert rows[0] == {"ecr": 77.0, "error": "LinAlgError: singular"}
    assert "error" not in rows[1] and rows[1]["mean_final_error_mm"] >= 0


def test_settings_and_space_parse_and_refuse_by_name():
    base = MPCConfig()
    mpc = tune.apply_settings(
        base, {"output_weight_z": 7.0, "mv_weight_2": 0.5, "rate_weight": 0.2, "ecr": 9.0}
    )
    assert mpc.output_weights == (90.0, 90.0, 7.0, 50.0, 50.0, 50.0)
    assert mpc.mv_weights[1] == 0.5 and mpc.mv_weights[0] == 1.5
    assert mpc.mv_rate_weights == (0.2,) * 6 and mpc.ecr == 9.0
    clipped = tune.apply_settings(base, {"prediction_horizon": 2, "control_horizon": 3})
    assert (clipped.prediction_horizon, clipped.control_horizon) == (2, 2)
    with pytest.raises(ConfigError) as e:
        tune.parse_space({"output_weight_w": {"low": 1, "high": 2}})
    assert e.value.field == "output_weight_w"
    with pytest.raises(ConfigError) as e:
        tune.parse_space({"ecr": {"low": 0, "high": 10, "log": True}})
    assert e.value.field == "ecr"
    axis = tune.parse_axis("rate_weight=0.01:1:5:log")
    assert axis.values == pytest.approx((0.01, 0.0316227766, 0.1, 0.316227766, 1.0))
    assert tune.parse_axis("prediction_horizon=5:30:6").values == (5, 10, 15, 20, 25, 30)


# -------------------------------------------------------------------------- a study
def _tune(tmp_path, *extra, trials=20, workers=2, study="small"):
    space = tmp_path / "space.json"
    space.write_text(json.dumps(SMALL_SPACE))
    return cli(
        "tune",
        "--controller",
        "ampc",
        "--trials",
        str(trials),
        "--workers",
        str(workers),
        "--moves",
        "standard",
        "--duration",
        "4",
        "--seed",
        "3",
        "--study",
        study,
        "--storage",
        f"sqlite:///{tmp_path / 'tune.db'}",
        "--space",
        str(space),
        "--out",
        str(tmp_path / "preset.json"),
        "--quiet",
        *extra,
    )


def picked_on_page(page: Path) -> tuple[int, str]:
    """The trial the study's page marks as picked, and by which rule: its star's name and
    the front table's row (the two must agree)."""
    text = page.read_text()
    stars = re.findall(r"picked \(trial (\d+), by (\w+)\)", text)
    rows = re.findall(r"<tr><td>(\d+)</td>(?:<td>[^<]*</td>)*?<td>picked</td></tr>", text)
    assert len(set(stars)) == 1 and len(rows) == 1, (stars, rows)
    (trial, rule), row = stars[0], rows[0]
    assert int(row) == int(trial), (row, trial)
    return int(trial), rule


def test_a_small_study_finishes_resumes_and_writes_a_preset_a_run_reproduces(tmp_path):
    import optuna

    out = _tune(tmp_path, trials=20, workers=2)
    assert out.returncode == 0, out.stderr
    lines = [ln for ln in out.stdout.splitlines() if ln.startswith("trial ")]
    assert len(lines) == 20  # one line a trial under --quiet
    storage = tune.open_storage(f"sqlite:///{tmp_path / 'tune.db'}")
    study = optuna.load_study(study_name="small", storage=storage)
    assert len(tune.finished_trials(study)) == 20
    # resume: the same storage and study go on to 30
    out = _tune(tmp_path, trials=30, workers=2)
    assert out.returncode == 0, out.stderr
    assert "30 finished trials (10 run now" in out.stdout
    study = optuna.load_study(study_name="small", storage=storage)
    trials = tune.finished_trials(study)
    assert len(trials) == 30 and len({t.number for t in trials}) == 30
    # the outputs
    csv_rows = (tmp_path / "preset.csv").read_text().splitlines()
    assert len(csv_rows) == 31 and csv_rows[0].startswith("number,state,feasible")
    page = (tmp_path / "preset.html").read_text()
    assert "Pareto front" in page and "importances" in page.lower()
    preset = json.loads((tmp_path / "preset.json").read_text())
    assert preset["schema"] == PRESET_SCHEMA and preset["controller"] == "ampc"
    prov = preset["provenance"]
    assert prov["study"] == "small" and prov["moves"] == "standard" and prov["seed"] == 3
    assert "mpclab tune" in prov["command"]
    picked = study.trials[prov["trial"]]
    assert tune.is_feasible(picked)
    assert prov["objectives"]["overshoot_pct"] == picked.values[0]
    # the picked trial is on the feasible front
    front = tune.pareto_front([t for t in trials if tune.is_feasible(t)])
    assert picked.number in {t.number for t in front}

    # mpclab run --preset of that preset gives the objectives the study recorded
    record = tmp_path / "run.json"
    out = cli(
        "run", "--preset", str(tmp_path / "preset.json"), "--duration", "4", "--out", str(record)
    )
    assert out.returncode == 0, out.stderr
    rec = json.loads(record.read_text())
    assert rec["controller"] == "ampc"
    assert rec["config"]["mpc"] == preset["mpc"]
    figs = tune.move_figures(rec["t"], rec["y"], rec["target"])
    recorded = picked.user_attrs["moves"][0]
    # the deterministic figures to the solver's tolerance (DAQP, 1e-9 on the moves);
    # the p99 step time is a wall-clock figure and is not compared
    for key in ("overshoot_pct", "rise_time_s", "rmse_rel", "final_error_mm"):
        assert figs[key] == pytest.approx(recorded[key], rel=1e-6, abs=1e-9), key
    assert figs["overshoot_pct"] == pytest.approx(picked.values[0], rel=1e-6, abs=1e-9)
    assert figs["rise_time_s"] == pytest.approx(picked.values[1], rel=1e-6, abs=1e-9)
    assert figs["rmse_rel"] == pytest.approx(picked.values[2], rel=1e-6, abs=1e-12)
    assert prov["pick"].startswith("knee:")
    assert picked_on_page(tmp_path / "preset.html") == (prov["trial"], "knee")

    # another rule on the same study: no new trial, the front's fastest rise, said so
    out = _tune(tmp_path, "--pick", "rise_time_s", trials=30, workers=2)
    assert out.returncode == 0 and "(0 run now" in out.stdout, out.stdout + out.stderr
    prov = json.loads((tmp_path / "preset.json").read_text())["provenance"]
    fastest = min(front, key=lambda t: t.values[1])
    assert (
        prov["trial"] == fastest.number
        or study.trials[prov["trial"]].values[1] == (fastest.values[1])
    )
    assert prov["pick"].startswith("rise_time_s: ") and "--pick rise_time_s" in prov["command"]
    assert picked_on_page(tmp_path / "preset.html") == (prov["trial"], "rise_time_s")

    # by moves it never tuned on: every front point and the base run there (two workers),
    # the pick the one the rule names when each is run here, in this process, alone
    out = _tune(tmp_path, "--validate", "random:2@5", trials=30, workers=2)
    assert out.returncode == 0 and "(0 run now" in out.stdout, out.stdout + out.stderr
    prov = json.loads((tmp_path / "preset.json").read_text())["provenance"]
    assert prov["pick"].startswith("validation: ") and prov["validation"]["moves"] == "random:2@5"
    assert picked_on_page(tmp_path / "preset.html") == (prov["trial"], "validation")
    assert prov["validation"]["front"] == len(front)
    moves = tune.random_moves(2, seed=5)
    ev = tune.Evaluator("ampc", moves, duration_s=4.0)
    base = tune.held_out_summary(ev.evaluate(MPCConfig()))
    alone = {
        t.number: tune.held_out_summary(ev.evaluate(tune.apply_settings(MPCConfig(), t.params)))
        for t in front
    }
    ok = [
        n
        for n, s in alone.items()
        if s["completed"] >= base["completed"]
        and s["hard_bounds_excess"] <= 0
        and s["mean_final_error_mm"] <= base["mean_final_error_mm"] + 0.05
    ]
    assert ok, alone
    best = min(ok, key=lambda n: (alone[n]["mean_overshoot_pct"], n))
    assert prov["trial"] == best
    assert prov["validation"]["picked"]["mean_overshoot_pct"] == pytest.approx(
        alone[best]["mean_overshoot_pct"], rel=1e-6, abs=1e-9
    )
    assert prov["validation"]["base"]["mean_final_error_mm"] == pytest.approx(
        base["mean_final_error_mm"], rel=1e-6, abs=1e-9
    )
    for args in (
        ("--validate", "random:2@5", "--pick", "knee"),  # one rule: the validation's or --pick's
        ("--pick", "validation"),  # no moves to validate on
        ("--validate", "random:two"),
        ("--validate", "standard,random:2@5"),  # the standard move is the study's own
    ):
        out = _tune(tmp_path, *args, trials=30, workers=1)
        assert out.returncode == 2 and "(0 run now" not in out.stdout, (args, out.stdout)
        assert out.stderr.startswith("mpclab: error:"), out.stderr


def test_a_resume_with_other_settings_is_refused(tmp_path):
    out = _tune(tmp_path, trials=2, workers=1, study="other")
    assert out.returncode == 0, out.stderr
    out = _tune(tmp_path, "--beat-paper", trials=3, workers=1, study="other")
    assert out.returncode == 2
    assert "beat_paper" in out.stderr and "another --study" in out.stderr


def test_a_constraint_breaking_region_is_marked_infeasible(tmp_path):
    """Output weights so small against the MV weights that the arm cannot finish the move
    in 3 s: every trial of that region breaks "completed"; the paper's region holds."""
    import optuna

    moves = "standard"
    storage = f"journal:{tmp_path / 'j.log'}"
    slow = tune.parse_space(
        {
            "output_weight_position": {"low": 0.01, "high": 0.1, "log": True},
            "mv_weight": {"low": 5.0, "high": 20.0},
        }
    )
    fine = tune.parse_space({"output_weight_position": {"low": 80.0, "high": 100.0}})
    for name, space in (("slow", slow), ("fine", fine)):
        spec = tune.TuneSpec(
            controller="lmpc",
            trials=4,
            moves=moves,
            duration_s=3.0,
            study=name,
            storage=storage,
            space=tuple(space),
        )
        tune.run_study(spec)
    st = optuna.load_study(study_name="slow", storage=tune.open_storage(storage))
    assert len(st.trials) == 4
    for t in st.trials:
        assert t.constraints["completed"] == 1.0  # the one move did not complete
        assert t.constraints["bounds"] <= 0
        assert not tune.is_feasible(t)
    assert tune.pick_trial(st) is None
    ok = optuna.load_study(study_name="fine", storage=tune.open_storage(storage))
    assert all(tune.is_feasible(t) for t in ok.trials)
    assert tune.pick_trial(ok) is not None
    # best_trials agrees: Optuna reads the same constraints
    assert st.best_trials == []


def test_sweep_writes_csv_and_html_of_every_figure(tmp_path):
    out = cli(
        "sweep",
        "--controller",
        "ampc",
        "--set",
        "output_weight_position=30:300:2:log",
        "--set",
        "rate_weight=0.01,0.1",
        "--duration",
        "3",
        "--workers",
        "2",
        "--csv",
        str(tmp_path / "s.csv"),
        "--html",
        str(tmp_path / "s.html"),
        "--quiet",
    )
    assert out.returncode == 0, out.stderr
    rows = (tmp_path / "s.csv").read_text().splitlines()
    assert len(rows) == 5
    head = rows[0].split(",")
    for key in ("output_weight_position", "rate_weight", *tune.OBJECTIVES, "feasible"):
        assert key in head
    page = (tmp_path / "s.html").read_text()
    assert page.count("heatmap") >= len(tune.OBJECTIVES)
    # the sweep's figures are the evaluator's: one point checked in this process
    ev = tune.Evaluator("ampc", [tune.standard_move()], 3.0)
    r = ev.evaluate(
        tune.apply_settings(MPCConfig(), {"output_weight_position": 30.0, "rate_weight": 0.1})
    )
    import csv

    first = next(
        row
        for row in csv.DictReader(rows)
        if math.isclose(float(row["output_weight_position"]), 30.0)
        and math.isclose(float(row["rate_weight"]), 0.1)
    )
    assert float(first["overshoot_pct"]) == pytest.approx(r.objectives[0], rel=1e-9, abs=1e-12)


# --------------------------------------------------------------------------- presets
@pytest.mark.parametrize(
    "content,field",
    [
        ({"schema": PRESET_SCHEMA, "mpc": {"prediction_horizon": 0}}, "prediction_horizon"),
        ({"schema": PRESET_SCHEMA, "mpc": {"ecr": -1}}, "ecr"),
        ({"schema": PRESET_SCHEMA, "mpc": {"output_weights": [1, 2, 3]}}, "output_weights"),
        ({"schema": PRESET_SCHEMA, "mpc": {"mv_weights": "big"}}, "mv_weights"),
        ({"schema": PRESET_SCHEMA, "mpc": {"horizon": 5}}, "horizon"),
        ({"schema": PRESET_SCHEMA, "mpc": {"qp_solver": "cplex"}}, "qp_solver"),
        ({"schema": PRESET_SCHEMA, "mpc": {"control_horizon": 9}}, "control_horizon"),
        ({"schema": "something/1", "mpc": {}}, "schema"),
        ("not json {", "preset"),
    ],
)
def test_bad_preset_files_exit_2_naming_the_field_and_touch_nothing(tmp_path, content, field):
    path = tmp_path / "bad.json"
    path.write_text(content if isinstance(content, str) else json.dumps(content))
    with pytest.raises(ConfigError) as e:
        load_preset(path, "ampc")
    assert e.value.field == field
    out_dir = tmp_path / "out"
    commands = [["run", "--preset", str(path), "--out", str(out_dir / "r.json")]]
    if field == "prediction_horizon":  # compare checks every preset before it runs one
        commands.append(["compare", "--preset", str(path), "--out-dir", str(out_dir)])
    for args in commands:
        out = cli(*args, timeout=120)
        assert out.returncode == 2, out
        lines = [ln for ln in out.stderr.splitlines() if ln.strip()]
        assert len(lines) == 1 and lines[0].startswith("mpclab: error:")
        assert field in lines[0]
        assert out.stdout == ""  # nothing ran
        assert not out_dir.exists()  # nothing written


def test_preset_names_and_run_records():
    assert load_preset("paper", "nmpc") == MPCConfig()
    for name in ("lmpc", "ampc", "nmpc"):
        p = read_preset("tuned", name)
        assert p.controller == name and p.mpc != MPCConfig()
        assert tuned_preset_path(name).is_file()
        prov = p.provenance
        assert prov["command"].startswith("mpclab tune") and "--seed" in prov["command"]
        assert {"study", "trial", "objectives", "moves", "seed"} <= set(prov)
    with pytest.raises(ConfigError) as e:
        load_preset("missing-file.json", "ampc")
    assert e.value.field == "preset"


# ------------------------------------------------------------------ the shipped claim
@pytest.mark.parametrize(
    "controller",
    ["lmpc", "ampc", "nmpc"],
)
def test_tuned_presets_beat_the_papers_table3_on_the_standard_scenario(controller):
    ev = tune.Evaluator(controller, [tune.standard_move()])
    result = ev.evaluate(load_preset("tuned", controller))
    rows = tune.paper_comparison(result.table3, controller)
    assert len(rows) == 9
    losing = [r for r in rows if not r["better"]]
    assert losing == [], losing
    assert result.feasible  # completed, bounds held
    paper = PAPER_TABLE3[controller]
    assert result.table3["z"]["overshoot_pct"] < paper["z"]["overshoot_pct"]


@pytest.mark.parametrize(
    ("controller", "soft_box_held"), [("lmpc", False), ("ampc", True), ("nmpc", True)]
)
def test_tuned_presets_overshoot_less_on_held_out_moves(controller, soft_box_held):
    """20 random moves from a seed no study tuned on nor picked by (the studies used seed 1,
    the LMPC pick seeds 99, 8, 3 and 4): the tuned preset's mean overshoot along the move is
    lower than the paper's, its final errors as small (within 0.05 mm of the paper's mean),
    the hard bounds (MV, MV rate, joint ranges) held on every move, and the soft output box
    left on no move by more than the paper's preset leaves it there (soft: the ECR slack's;
    on random-2024-19, which neither LMPC preset completes, the paper's leaves it by 54 mm
    and the tuned one by 27). The AMPC and NMPC presets hold the soft box too."""
    moves = tune.random_moves(20, seed=2024)
    res = tune.compare_configs(
        controller, {"paper": MPCConfig(), "tuned": load_preset("tuned", controller)}, moves
    )
    paper, tuned = (tune.held_out_summary(res[k]) for k in ("paper", "tuned"))
    assert tuned["mean_overshoot_pct"] < paper["mean_overshoot_pct"]
    assert tuned["mean_final_error_mm"] <= paper["mean_final_error_mm"] + 0.05
    assert tuned["hard_bounds_excess"] <= 0
    for p, t in zip(res["paper"].moves, res["tuned"].moves, strict=True):
        assert t["output_bounds_excess"] <= max(p["output_bounds_excess"], 0.0), t["move"]
    if soft_box_held:
        assert tuned["bounds_excess"] <= 0
