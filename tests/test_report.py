"""The HTML report says who, when and what in the page's units, with Table 3 as a table."""

import math
import re

import numpy as np
import pytest
from mpclab.core.report import (
    _deg_near,
    html_report,
    load_replay,
    make_run_record,
    settings_rows,
    sized_record_json,
    tile_record,
)
from mpclab.core.simulation import STANDARD_TARGET, Simulation, SimulationConfig


@pytest.fixture(scope="module")
def records():
    out = {}
    for name in ("lmpc", "ampc"):
        sim = Simulation(SimulationConfig(controller=name, plant="ideal"))
        sim.run(0.6)
        sim.set_target((0.38, 0.1, 0.45, math.pi, 0.0, 2.6))
        sim.run(0.6)
        out[name] = make_run_record(sim)
    return out


def test_the_report_says_who_when_and_the_move(records):
    page = html_report(records, title="MPC Lab comparison", who="Ann", when="2026-12-15 10:00")
    assert "<b>Ann</b> · 2026-12-15 10:00 · LMPC, AMPC" in page
    assert "start joints q1-q6: 0.0, 0.0, 0.0, 0.0, 90.0, 0.0 deg" in page
    x, y, z = STANDARD_TARGET[:3]
    assert f"t = 0.00 s: target x {x:.3f}, y {y:.3f}, z {z:.3f} m; roll 180.0" in page
    assert "t = 0.60 s: target x 0.380, y 0.100, z 0.450 m" in page


def test_table3_is_an_html_table_beside_the_paper(records):
    page = html_report(records)
    table = re.search(r"<table class='table3'>(.*?)</table>", page).group(1)
    assert "<th>LMPC (ours)</th><th>paper</th><th>AMPC (ours)</th><th>paper</th>" in table
    assert table.count("<tr>") == 1 + 1 + 3 * 4  # header, solve time, 4 figures x 3 axes
    assert "7.7200" in table  # the paper's LMPC x overshoot


def test_rmse_in_mm_and_deg_and_settings_in_page_units(records):
    page = html_report({"ampc": records["ampc"]})
    rmse = records["ampc"]["metrics"]["channels"]["y"]["rmse_m"]
    assert f"{rmse * 1000:.2f} mm" in page
    rows = {k: (v, u) for k, v, u in settings_rows(records["ampc"]["config"])}
    assert rows["joint speed limits"] == ("250, 250, 250, 320, 320, 420", "deg/s")
    assert rows["MV-rate limits"] == ("10, 10, 10, 10, 10, 10", "deg/s per control interval")
    assert rows["prediction horizon p"] == ("5", "samples")
    assert "Raw configuration (JSON, SI units)" in page


def test_an_empty_slack_plot_says_why(records):
    rec = records["ampc"]
    assert not any(rec["cost"]["J_eps"])
    page = html_report({"ampc": rec})
    assert "J_eps (the slack of the soft output bounds) is zero throughout" in page


def test_angles_are_drawn_without_a_wrap_spike():
    # roll near 180 deg, crossing the wrap: drawn near the target, never jumping 360 deg
    roll = np.array([math.pi - 0.01, -math.pi + 0.01, math.pi - 0.02, -math.pi + 0.005])
    drawn = _deg_near(roll, math.pi)
    assert np.max(np.abs(np.diff(drawn))) < 2.0
    np.testing.assert_allclose(drawn, [179.427, 180.573, 178.854, 180.286], atol=1e-3)


def test_a_run_with_no_samples_still_has_a_report():
    sim = Simulation(SimulationConfig(controller="ampc", plant="ideal"))
    page = html_report({"ampc": make_run_record(sim)}, who="Bo")
    assert "No samples yet" in page
    assert "<b>Bo</b>" in page


def test_a_tiled_record_repeats_the_samples_at_increasing_times_and_loads_back():
    """tile_record / sized_record_json (the soak's and the upload tests' large records): n
    samples of the run's own, times k T, of about the size asked, readable as a replay."""
    sim = Simulation(SimulationConfig(controller="ampc", plant="ideal"))
    sim.run(0.5)
    rec = make_run_record(sim)
    tiled = tile_record(rec, 120, decimals=6)
    assert len(tiled["t"]) == 120 and tiled["t"][-1] == pytest.approx(1.19)
    assert tiled["q"][50] == pytest.approx(rec["q"][0], abs=1e-6)  # sample 50 = sample 0
    assert tiled["status"][51] == rec["status"][1]
    body, n = sized_record_json(rec, 200_000)
    assert abs(len(body) - 200_000) < 20_000 and n > len(rec["t"])
    lanes = load_replay(body, max_samples=10**6)
    assert len(next(iter(lanes.values()))["t"]) == n
