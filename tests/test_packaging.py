"""The wheel as a user gets it: one import name, `mpclab`, with its data inside, installed
non-editable into a fresh virtual environment and run from a folder that is not the
repository (`mpclab run` writes a record; `mpclab serve` answers the page, the API and the 3D
view). The Dockerfile copies what the build reads.

The wheel is built offline from a copy of what the build reads, with the project venv's
setuptools (``pip wheel --no-build-isolation --no-index``). The fresh venv gets only the wheel;
the dependencies come from the project venv's site-packages, added by a ``.pth`` file after the
fresh venv's own site-packages and without the editable install's finder, so ``mpclab`` can
only be found in the fresh venv (asserted).
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import sysconfig
import time
import tomllib
import zipfile
from importlib import metadata
from pathlib import Path

import httpx
import pytest

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parent.parent
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())
#: import name -> repository folder, from [tool.setuptools.package-dir]
PACKAGE_DIRS: dict[str, str] = PYPROJECT["tool"]["setuptools"]["package-dir"]
#: what the build reads besides the package folders
BUILD_FILES = [
    "pyproject.toml",
    PYPROJECT["project"]["readme"],
    *PYPROJECT["project"]["license-files"],
]
IGNORED = shutil.ignore_patterns("__pycache__", "*.pyc", "*.egg-info")
DEPS_SITE = Path(sysconfig.get_paths()["purelib"])  # the project venv's site-packages


def _files(folder: Path) -> list[str]:
    """Every file under a repository folder, relative to it, caches left out."""
    return sorted(
        p.relative_to(folder).as_posix()
        for p in folder.rglob("*")
        if p.is_file() and "__pycache__" not in p.parts and p.suffix != ".pyc"
    )


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    """The wheel, built offline once for this module from a copy of what the build reads."""
    need = (77,)
    have = tuple(int(p) for p in metadata.version("setuptools").split(".")[:1])
    if have < need:
        pytest.fail(
            f"the project venv has setuptools {metadata.version('setuptools')}; pyproject's "
            "build-system needs >= 77 to build offline (the dev extra should bring it): "
            ".venv/bin/pip install 'setuptools>=77'"
        )
    src = tmp_path_factory.mktemp("wheel-src")
    for name in BUILD_FILES:
        shutil.copy2(ROOT / name, src / name)
    for folder in sorted(set(PACKAGE_DIRS.values())):
        shutil.copytree(ROOT / folder, src / folder, ignore=IGNORED)
    out = tmp_path_factory.mktemp("wheel")
    env = dict(os.environ, PIP_DISABLE_PIP_VERSION_CHECK="1", PIP_NO_INDEX="1")
    cmd = [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation"]
    done = subprocess.run(
        [*cmd, "--no-index", "--wheel-dir", str(out), str(src)],
        capture_output=True,
        text=True,
        timeout=300,
        env=env,
    )
    assert done.returncode == 0, done.stdout + done.stderr
    wheels = list(out.glob("mpclab-*.whl"))
    assert len(wheels) == 1, wheels
    return wheels[0]


@pytest.fixture(scope="module")
def names(wheel) -> list[str]:
    with zipfile.ZipFile(wheel) as z:
        return z.namelist()


def test_the_only_top_level_import_name_is_mpclab(wheel, names):
    dist_info = {n.split("/")[0] for n in names if n.split("/")[0].endswith(".dist-info")}
    assert len(dist_info) == 1, dist_info
    (info,) = dist_info
    assert {n.split("/")[0] for n in names} == {"mpclab", info}
    assert {n.split("/")[0] for n in names if n.endswith(".py")} == {"mpclab"}
    with zipfile.ZipFile(wheel) as z:
        top_level = z.read(f"{info}/top_level.txt").decode().split()
        record = z.read(f"{info}/RECORD").decode().splitlines()
    assert top_level == ["mpclab"]
    recorded = [line.rsplit(",", 2)[0] for line in record if line]
    assert sorted(recorded) == sorted(names)
    # the repository's folders exist only under mpclab/, never beside it
    for folder in set(PACKAGE_DIRS.values()):
        assert not any(n.startswith(f"{folder}/") for n in names), folder
    assert "mpclab/__init__.py" not in names  # mpclab stays an implicit namespace


def test_the_wheel_holds_every_module_and_data_file(names):
    for name in ("mpclab/urdf/irb120.urdf", "mpclab/bench/baseline.json"):
        assert name in names
    for page in ("index.html", "app.js", "style.css"):
        assert f"mpclab/static/{page}" in names
    # every file of the page, so a new one cannot be forgotten in the package data
    for rel in _files(ROOT / PACKAGE_DIRS["mpclab.static"]):
        assert f"mpclab/static/{rel}" in names, rel
    for rel in _files(ROOT / PACKAGE_DIRS["mpclab.urdf"]):
        assert f"mpclab/urdf/{rel}" in names, rel
    # every module of every package folder (a subpackage missing from `packages` fails here)
    for package, folder in PACKAGE_DIRS.items():
        prefix = package.replace(".", "/")
        for rel in _files(ROOT / folder):
            if rel.endswith(".py"):
                assert f"{prefix}/{rel}" in names, f"{folder}/{rel}"


def test_the_dockerfile_copies_what_the_build_reads():
    copied = set()
    for line in (ROOT / "Dockerfile").read_text().splitlines():
        words = line.split()
        if words and words[0] == "COPY" and not any(w.startswith("--from") for w in words):
            copied.update(w.rstrip("/") for w in words[1:-1])
    needed = set(BUILD_FILES) | set(PACKAGE_DIRS.values())
    assert needed <= copied, needed - copied
    allowed = {
        line[1:].strip().rstrip("/")
        for line in (ROOT / ".dockerignore").read_text().splitlines()
        if line.startswith("!")
    }
    assert needed <= allowed, needed - allowed


# ----------------------------------------------------------------------------- installed
_DEPS_MODULE = '''"""Test-only: the project venv's site-packages as a dependency folder,
after this venv's own, with its .pth files except the editable install's (which would find
the repository)."""
import os
import sys

DEPS = {deps!r}
sys.path.append(DEPS)
for _name in sorted(os.listdir(DEPS)):
    if not _name.endswith(".pth") or _name.startswith("__editable__"):
        continue
    with open(os.path.join(DEPS, _name)) as _f:
        for _line in _f:
            _line = _line.rstrip()
            if not _line or _line.startswith("#"):
                continue
            if _line.startswith(("import ", "import\\t")):
                exec(_line)
            elif os.path.exists(os.path.join(DEPS, _line)):
                sys.path.append(os.path.join(DEPS, _line))
'''

_WHERE = """
import importlib.metadata, importlib.resources, json, sys
import pinocchio
import mpclab, mpclab.core, mpclab.app.cli, mpclab.bench
from mpclab.core.robot import urdf_path
print(json.dumps({
    "mpclab_path": list(mpclab.__path__),
    "core": mpclab.core.__file__,
    "cli": mpclab.app.cli.__file__,
    "bench": mpclab.bench.__file__,
    "static": str(importlib.resources.files("mpclab.static") / "index.html"),
    "baseline": str(importlib.resources.files("mpclab.bench") / "baseline.json"),
    "urdf": str(urdf_path()),
    "dist": str(importlib.metadata.distribution("mpclab").locate_file("")),
    "editable": sorted(m for m in sys.modules if "editable" in m)
    + [repr(f) for f in sys.meta_path if "editable" in repr(f).lower()],
    "pinocchio": pinocchio.__file__,
}))
"""


class Installed:
    """A fresh venv holding the wheel (non-editable); runs its commands from a tmp folder."""

    def __init__(self, venv: Path, work: Path):
        self.venv = venv
        self.bin = venv / "bin"
        self.site = Path(
            subprocess.check_output(
                [
                    str(self.bin / "python"),
                    "-c",
                    "import sysconfig; print(sysconfig.get_path('purelib'))",
                ],
                text=True,
            ).strip()
        )
        self.work = work  # the folder the commands run in: not the repository
        env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
        env.update(
            VIRTUAL_ENV=str(venv),
            PATH=f"{self.bin}{os.pathsep}{env.get('PATH', '')}",
            PYTHONUNBUFFERED="1",
        )
        self.env = env

    def run(self, *args: str, timeout: float = 180) -> subprocess.CompletedProcess:
        return subprocess.run(
            list(args),
            cwd=self.work,
            env=self.env,
            capture_output=True,
            text=True,
            timeout=timeout,
        )


@pytest.fixture(scope="module")
def installed(wheel, tmp_path_factory) -> Installed:
    venv = tmp_path_factory.mktemp("fresh") / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True)
    pip = [sys.executable, "-m", "pip", "--python", str(venv / "bin" / "python")]
    done = subprocess.run(
        [*pip, "install", "--no-deps", "--no-index", "--no-cache-dir", str(wheel)],
        capture_output=True,
        text=True,
        timeout=300,
        env=dict(os.environ, PIP_DISABLE_PIP_VERSION_CHECK="1"),
    )
    assert done.returncode == 0, done.stdout + done.stderr
    inst = Installed(venv, tmp_path_factory.mktemp("elsewhere"))
    assert inst.site != DEPS_SITE and inst.site.is_relative_to(venv)
    (inst.site / "_mpclab_test_deps.py").write_text(_DEPS_MODULE.format(deps=str(DEPS_SITE)))
    (inst.site / "_mpclab_test_deps.pth").write_text("import _mpclab_test_deps\n")
    return inst


def test_the_fresh_venv_imports_mpclab_from_its_own_site_packages(installed):
    assert (installed.site / "mpclab" / "core" / "__init__.py").is_file()
    assert not any(installed.site.glob("__editable__*")), "the wheel went in editable"
    done = installed.run(str(installed.bin / "python"), "-c", _WHERE)
    assert done.returncode == 0, done.stderr
    where = json.loads(done.stdout)
    site = installed.site.resolve()
    assert where["mpclab_path"], where
    for p in where["mpclab_path"]:
        assert Path(p).resolve().is_relative_to(site), (p, where)
    for key in ("core", "cli", "bench", "static", "baseline", "urdf", "dist"):
        path = Path(where[key]).resolve()
        assert path.is_relative_to(site), (key, where[key])
        assert not path.is_relative_to(ROOT), (key, where[key])
    assert where["editable"] == [], where["editable"]
    # the dependencies come from the project venv (its cmeel .pth was read for pinocchio)
    assert Path(where["pinocchio"]).resolve().is_relative_to(DEPS_SITE.resolve())
    # the console command is the fresh venv's and runs the installed CLI
    script = (installed.bin / "mpclab").read_text()
    assert script.startswith(f"#!{installed.bin / 'python'}"), script.splitlines()[0]
    assert "mpclab.app.cli" in script


def test_installed_run_writes_a_record_from_another_folder(installed):
    out = installed.work / "r.json"
    out.unlink(missing_ok=True)
    done = installed.run(
        str(installed.bin / "mpclab"),
        "run",
        "--controller",
        "ampc",
        "--duration",
        "2",
        "--out",
        "r.json",
    )
    assert done.returncode == 0, done.stdout + done.stderr
    assert "AMPC on the dynamic plant" in done.stdout
    rec = json.loads(out.read_text())  # relative to the cwd: the tmp folder
    n = len(rec["t"])
    assert n == 200  # 2 s at the 10 ms control period
    for key in ("q", "qd", "u", "y"):
        assert len(rec[key]) == n and all(len(row) == 6 for row in rec[key]), key
    for key in ("solve_time_s", "status", "fallback", "iterations", "slack"):
        assert len(rec[key]) == n, key
    assert set(rec["cost"]) == {"J_y", "J_u", "J_du", "J_eps"}
    assert len(rec["target"]) == 6
    assert set(rec["metrics"]["channels"]) == {"x", "y", "z", "roll", "pitch", "yaw"}
    assert rec["config"]["controller"] == "ampc" and rec["config"]["plant"] == "dynamic"
    assert rec["summary"]["mv_bounds_respected"] is True
    assert rec["summary"]["joint_ranges_respected"] is True
    # the arm moved towards the target: x error at the end below the one at the start
    start_err = abs(rec["target"][0] - rec["y"][0][0])
    end_err = abs(rec["target"][0] - rec["y"][-1][0])
    assert end_err < 0.5 * start_err, (start_err, end_err)


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_installed_serve_answers_from_another_folder(installed):
    port, viser_port = _free_port(), _free_port()
    log_path = installed.work / "serve.log"
    cmd = [str(installed.bin / "mpclab"), "serve", "--host", "127.0.0.1"]
    cmd += ["--port", str(port), "--viser-port", str(viser_port)]
    with open(log_path, "w") as log:
        proc = subprocess.Popen(
            cmd, cwd=installed.work, env=installed.env, stdout=log, stderr=subprocess.STDOUT
        )
    try:
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=30.0) as client:
            deadline = time.monotonic() + 180  # a fresh cache compiles the C functions first
            while True:
                assert proc.poll() is None, log_path.read_text()
                try:
                    state = client.get("/api/state")
                    if state.status_code == 200:
                        break
                except httpx.HTTPError:
                    pass
                assert time.monotonic() < deadline, log_path.read_text()
                time.sleep(0.25)
            first = state.json()
            assert len(first["q"]) == 6 and len(first["y"]) == 6, first
            assert first["controller"] == "ampc" and first["units"]["q"] == "rad"
            # the live loop runs: simulated time goes on
            later = first
            for _ in range(40):
                time.sleep(0.25)
                later = client.get("/api/state").json()
                if later["t"] > first["t"]:
                    break
            assert later["t"] > first["t"], (first["t"], later["t"])
            page = client.get("/")
            assert page.status_code == 200
            assert page.headers["content-type"].startswith("text/html")
            index = (ROOT / PACKAGE_DIRS["mpclab.static"] / "index.html").read_text()
            assert page.text == index  # the installed copy of the page
            viser = httpx.get(f"http://127.0.0.1:{viser_port}/", timeout=30.0)
            assert viser.status_code == 200, viser.text[:200]
            assert "<html" in viser.text.lower()
        proc.send_signal(signal.SIGTERM)
        code = proc.wait(30)
        # uvicorn shuts down cleanly, then re-raises the signal it caught
        assert code in (0, -signal.SIGTERM), (code, log_path.read_text())
        assert "Application shutdown complete" in log_path.read_text()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
