"""mpclab tune --ray against a real local Ray head, started and stopped here (clients on
127.0.0.1; Ray itself listens on all interfaces, hence the token): the trials run as Ray
actor tasks fed by Optuna's ask/tell and land in the study's storage."""

from __future__ import annotations

import json
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

ray = pytest.importorskip("ray")

MPCLAB = [sys.executable, "-m", "mpclab.app.cli"]
SPACE = {
    "output_weight_position": {"low": 30.0, "high": 300.0, "log": True},
    "rate_weight": {"low": 0.01, "high": 0.3, "log": True},
}


def _ray_command() -> list[str]:
    exe = Path(sys.executable).parent / "ray"
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "ray.scripts.scripts"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _stop(pgid: int) -> None:
    """The head's processes, all in the process group `ray start` led: TERM, then KILL."""
    for sig, wait in ((signal.SIGTERM, 10.0), (signal.SIGKILL, 5.0)):
        try:
            os.killpg(pgid, sig)
        except ProcessLookupError:
            return
        deadline = time.monotonic() + wait
        while time.monotonic() < deadline:
            try:
                os.killpg(pgid, 0)
            except ProcessLookupError:
                return
            time.sleep(0.2)


@pytest.fixture
def ray_env():
    """A Ray head on this machine (2 CPUs, no dashboard, a small object store) in its own
    process group and temp folder, with a fresh auth token; stopped by its group id.

    Ray 2.61 refuses `ray start` without a token (token auth is on by default), and it maps
    --node-ip-address=127.0.0.1 to the machine's own address (services.resolve_ip_for_localhost):
    its banner never prints 127.0.0.1, so the address is ours (the free port), not parsed.
    Clients connect through 127.0.0.1:PORT with the same token in their environment."""
    temp = tempfile.mkdtemp(prefix="r")  # short: Ray's socket paths must fit 107 bytes
    port = _free_port()
    env = {
        **os.environ,
        "RAY_AUTH_MODE": "token",
        "RAY_AUTH_TOKEN": secrets.token_hex(32),
        "RAY_USAGE_STATS_ENABLED": "0",
    }
    proc = subprocess.Popen(
        [
            *_ray_command(),
            "start",
            "--head",
            "--node-ip-address=127.0.0.1",
            f"--port={port}",
            "--num-cpus=2",
            "--include-dashboard=false",
            "--object-store-memory=100000000",
            f"--temp-dir={temp}",
            "--disable-usage-stats",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=env,
        start_new_session=True,  # the head's daemons stay in this group: stopped by its id
    )
    try:
        try:
            log, _ = proc.communicate(timeout=120)
        except subprocess.TimeoutExpired:
            _stop(proc.pid)
            log, _ = proc.communicate(timeout=10)
        if proc.returncode != 0:
            pytest.fail(f"the Ray head did not start (exit {proc.returncode}):\n{log[-3000:]}")
        yield f"127.0.0.1:{port}", env
    finally:
        _stop(proc.pid)
        shutil.rmtree(temp, ignore_errors=True)


@pytest.mark.timeout(240)
def test_tune_runs_eight_trials_on_a_local_ray_head(tmp_path, ray_env):
    address, env = ray_env
    import optuna
    from mpclab.core import tune

    space = tmp_path / "space.json"
    space.write_text(json.dumps(SPACE))
    storage = f"sqlite:///{tmp_path / 'ray.db'}"
    out = subprocess.run(
        [
            *MPCLAB,
            "tune",
            "--controller",
            "ampc",
            "--trials",
            "8",
            "--moves",
            "standard",
            "--duration",
            "3",
            "--seed",
            "5",
            "--study",
            "on-ray",
            "--storage",
            storage,
            "--space",
            str(space),
            "--ray",
            address,
            "--out",
            str(tmp_path / "ray-preset.json"),
            "--quiet",
        ],
        capture_output=True,
        text=True,
        timeout=180,
        env=env,
    )
    assert out.returncode == 0, out.stdout + out.stderr
    study = optuna.load_study(study_name="on-ray", storage=tune.open_storage(storage))
    trials = tune.finished_trials(study)
    assert len(trials) == 8
    assert all(t.state.name == "COMPLETE" for t in trials)
    # each carries its figures and constraints, as a local worker's trial does
    for t in trials:
        assert len(t.values) == len(tune.OBJECTIVES)
        assert set(t.constraints) == set(tune.CONSTRAINTS)
        assert t.user_attrs["moves"][0]["move"] == "standard"
    # and a trial's figures are those the same configuration gives in this process
    t = trials[0]
    ev = tune.Evaluator("ampc", [tune.standard_move()], 3.0)
    r = ev.evaluate(tune.apply_settings(ev.base, t.params))
    assert r.objectives[0] == pytest.approx(t.values[0], rel=1e-9, abs=1e-12)
    assert r.objectives[2] == pytest.approx(t.values[2], rel=1e-9, abs=1e-12)
    assert json.loads((tmp_path / "ray-preset.json").read_text())["provenance"]["study"] == "on-ray"
