"""core/ never pulls in the web or drawing stack."""

import subprocess
import sys


def test_core_imports_no_web_or_drawing_code():
    code = (
        "import sys, core.cli, core.simulation, core.report, core.metrics\n"
        "bad = [m for m in ('fastapi', 'uvicorn', 'viser', 'plotly', 'app') if m in sys.modules]\n"
        "print(','.join(bad))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""


def test_core_source_never_imports_app():
    from pathlib import Path

    root = Path(__file__).resolve().parent.parent / "core"
    # module-level imports only: `mpclab serve` imports app inside its function
    offenders = [
        str(p) for p in root.rglob("*.py")
        if any(line.startswith(("import app", "from app")) for line in p.read_text().splitlines())
    ]
    assert offenders == []
