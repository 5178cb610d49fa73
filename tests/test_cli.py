"""The console command: runs that write what they say, and bad input that gets one clear
line on stderr and exit status 2."""

import json
import subprocess
import sys

import pytest

MPCLAB = [sys.executable, "-m", "mpclab.app.cli"]


def run(*args, timeout=120):
    return subprocess.run([*MPCLAB, *args], capture_output=True, text=True, timeout=timeout)


@pytest.mark.parametrize(
    "args,fragment",
    [
        (["run", "--controller", "pid"], "--controller"),
        (["run", "--duration", "0"], "--duration"),
        (["run", "--duration", "-3"], "--duration"),
        (["run", "--duration", "nan"], "--duration"),
        (["run", "--target", "0.4", "0.2", "nan", "180", "0", "150"], "--target"),
        (["run", "--target", "0.4", "0.2", "0.4"], "--target"),
        (["run", "--start", "0", "0", "0", "0", "90"], "--start"),
        (["run", "--start", "170", "0", "0", "0", "90", "0"], "q1"),
        (["run", "--start", "0", "0", "80", "0", "90", "0"], "q3"),
        (["run", "--target", "0.4", "0.2", "0.9", "180", "0", "150"], "Z"),
        (["run", "--target", "-0.6", "0.2", "0.4", "180", "0", "150"], "X"),
        (["run", "--target", "0.4", "0.2", "0.4", "inf", "0", "150"], "--target"),
        (["run", "--prediction-horizon", "2", "--control-horizon", "3"], "control_horizon"),
        (["compare", "--duration", "abc"], "--duration"),
        (["frobnicate"], "invalid choice"),
    ],
)
def test_bad_input_exits_2_with_one_line(args, fragment):
    out = run(*args)
    assert out.returncode == 2, out
    lines = [line for line in out.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, out.stderr
    assert lines[0].startswith("mpclab: error:")
    assert fragment in lines[0]
    assert "Traceback" not in out.stderr


def test_run_writes_the_run_record(tmp_path):
    out_json, out_csv = tmp_path / "run.json", tmp_path / "run.csv"
    out = run(
        "run",
        "--controller",
        "ampc",
        "--duration",
        "0.5",
        "--plant",
        "ideal",
        "--out",
        str(out_json),
        "--csv",
        str(out_csv),
    )
    assert out.returncode == 0, out.stderr
    rec = json.loads(out_json.read_text())
    n = len(rec["t"])
    assert n == 50
    for key, shape in (("q", 6), ("qd", 6), ("u", 6), ("y", 6)):
        assert len(rec[key]) == n and all(len(r) == shape for r in rec[key])
    assert len(rec["target"]) == 6 and len(rec["solve_time_s"]) == n and len(rec["status"]) == n
    for ch in ("x", "y", "z", "roll", "pitch", "yaw"):
        m = rec["metrics"]["channels"][ch]
        assert {"rise_time_s", "overshoot_pct", "accuracy_pct", "settling_time_s"} <= set(m)
        assert ("rmse_m" if ch in "xyz" else "rmse_rad") in m
    assert rec["config"]["controller"] == "ampc"
    assert rec["config"]["mpc"]["prediction_horizon"] == 5
    assert len(rec["config"]["start_q"]) == 6
    assert len(out_csv.read_text().splitlines()) == n + 1
    assert "AMPC on the ideal plant" in out.stdout


def test_compare_prints_table3_and_writes_three_records(tmp_path):
    out = run("compare", "--duration", "1", "--plant", "ideal", "--out-dir", str(tmp_path))
    assert out.returncode == 0, out.stderr
    assert "Solution total time" in out.stdout and "paper" in out.stdout
    for name in ("lmpc", "ampc", "nmpc"):
        rec = json.loads((tmp_path / f"{name}.json").read_text())
        assert rec["controller"] == name
