"""mpclab.core never pulls in the web or drawing stack, at any depth."""

from __future__ import annotations

import ast
import subprocess
import sys
from importlib import resources
from pathlib import Path

import pytest

#: The web layer and the 3D view: never imported by the engine, at any depth. (Plotly is
#: imported inside ``report.html_report`` alone, and never on import: see the last test.)
FORBIDDEN = ("mpclab.app", "fastapi", "starlette", "uvicorn", "viser")


def _core_files() -> list[Path]:
    return sorted(Path(str(resources.files("mpclab.core"))).rglob("*.py"))


def imported_modules(source: str, module: str) -> list[tuple[int, str]]:
    """Every module an import statement anywhere in ``source`` names (line, absolute name):
    module level, inside functions, classes and ``if`` blocks alike; relative imports
    resolved against ``module`` (the file's dotted name)."""
    out = []
    package = module.rsplit(".", 1)[0]
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            out += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                name = ".".join(base + ([node.module] if node.module else []))
            else:
                name = node.module or ""
            out.append((node.lineno, name))
            out += [(node.lineno, f"{name}.{alias.name}") for alias in node.names]
    return out


def _is_forbidden(name: str) -> bool:
    return any(name == f or name.startswith(f + ".") for f in FORBIDDEN) or name in ("app",)


def test_walker_sees_nested_and_relative_imports():
    source = (
        "def f():\n"
        "    if True:\n"
        "        from mpclab.app.server import serve\n"
        "class C:\n"
        "    def g(self):\n"
        "        import viser\n"
        "from .. import app\n"
    )
    names = [name for _, name in imported_modules(source, "mpclab.core.x")]
    assert "mpclab.app.server" in names
    assert "viser" in names
    assert "mpclab.app" in names
    assert sum(_is_forbidden(n) for n in names) >= 3


def test_core_source_never_imports_web_code():
    files = _core_files()
    assert len(files) > 10
    root = Path(str(resources.files("mpclab.core")))
    offenders = []
    for path in files:
        rel = path.relative_to(root).with_suffix("")
        module = ".".join(("mpclab", "core", *rel.parts)).removesuffix(".__init__")
        for line, name in imported_modules(path.read_text(), module):
            if _is_forbidden(name):
                offenders.append(f"{path.name}:{line} imports {name}")
    assert offenders == []


@pytest.mark.parametrize(
    "module",
    ["mpclab.core.simulation", "mpclab.core.report", "mpclab.core.metrics", "mpclab.core.lessons"],
)
def test_importing_core_loads_no_web_code(module):
    code = (
        f"import sys, {module}\n"
        f"bad = [m for m in sys.modules if m.split('.')[0] in "
        f"('fastapi', 'starlette', 'uvicorn', 'viser', 'plotly') or m.startswith('mpclab.app')]\n"
        "print(','.join(bad))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""
