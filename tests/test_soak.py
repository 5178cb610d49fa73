"""A short soak (scripts/soak.py) as a test: a real server on loopback, 20
WebSocket clients (one slow) for 20 s, then 100 connect/leave cycles (every tenth a 3D-view
client). The loop keeps real time, memory stays bounded, nothing is left behind. (Its own
module, so no other test server of this suite's modules runs beside it but the shared one.)

The full run: ``.venv/bin/python scripts/soak.py`` (20 clients x 10 min, 1000 cycles)."""

from __future__ import annotations

import asyncio
import importlib.util
import json
import sys

import pytest
from helpers import ROOT
from mpclab.app.launcher import ServerProcess


def _soak_module():
    spec = importlib.util.spec_from_file_location("mpclab_soak", ROOT / "scripts" / "soak.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # (its dataclasses look their module up)
    spec.loader.exec_module(module)
    return module


SOAK_CLIENTS, SOAK_S, SOAK_CYCLES = 20, 20.0, 100
SOAK_RSS_GROWTH_MB = 60.0  # the recorder fills for its first 300 s: ~1 MB per 1.5 s of run
SOAK_CYCLE_RSS_GROWTH_MB = 20.0  # MB across the 100 cycles alone (the recorder still fills)


@pytest.mark.timeout(300)
def test_short_soak_twenty_clients_one_slow_then_connect_leave_cycles(tmp_path):
    soak = _soak_module()
    with ServerProcess(log_path=tmp_path / "server.log") as server:
        r = asyncio.run(
            soak.soak(
                server.base,
                server.pid,
                clients=SOAK_CLIENTS,
                seconds=SOAK_S,
                cycles=SOAK_CYCLES,
                slow=1,
            )
        )
    report = json.dumps(r, indent=1)
    # Timing is the soak script's to report (scripts/soak.py, its own documented run): on a
    # shared 2-core machine late steps depend on what else runs, so here only what must hold
    # whatever the load: the loop kept going, memory and residue stayed bounded, no client
    # that reads was dropped, order kept.
    assert r["steps"] > 0.5 * 100 * (SOAK_S + r["cycles_s"]), report  # the loop kept going
    growth_mb = (r["rss_kb_after"] - r["rss_kb_before"]) / 1024
    assert growth_mb < SOAK_RSS_GROWTH_MB, report
    assert (r["rss_kb_after"] - r["rss_kb_after_hold"]) / 1024 < SOAK_CYCLE_RSS_GROWTH_MB, report
    assert r["cycle_failures"] == 0 and r["stream_clients_after"] == 0, report
    assert r["asyncio_tasks"][2] <= r["asyncio_tasks"][0] + 2, report  # no residue
    assert r["threads"][2] <= r["threads"][1] + 2, report
    assert r["open_fds"][2] <= r["open_fds"][1] + 2, report
    assert r["viewers"][2] <= r["viewers"][0], report
    assert r["client_drops"]["normal"] == 0 and r["order_violations"] == 0, report
    assert r["messages"]["normal_min"] > 5 * SOAK_S, report  # every reading client got data
