"""The Tune panel in a real headless Chromium, as a student uses it: open the Tune tab, start
a tiny study on the current move, watch its points arrive on the Pareto scatter and its
progress bar fill, click a point with the mouse and see the live configuration become that
trial's settings (through the API and in the page's own fields); a picture for docs/."""

from __future__ import annotations

import pytest
from browser_kit import DOCS, open_lab, wait_until
from mpclab.core.tune import setting_target

TRIALS = 6
SHORT_S = "3"  # s simulated per move


@pytest.fixture
def lab(browser, live_server):
    lab = open_lab(browser, live_server, width=1440, height=900)
    try:
        yield lab
    finally:
        try:
            lab.scope().request("DELETE", "/study")
        finally:
            lab.close()


def _trial_point(page, number: int) -> dict | None:
    """The page coordinates [px] of a trial's marker on the Pareto scatter (Plotly's axes)."""
    return page.evaluate(
        """(n) => {
          const gd = document.getElementById('tune-plot');
          if (!gd || !gd._fullLayout || !gd.data) return null;
          for (const tr of gd.data) {
            const k = (tr.customdata || []).indexOf(n);
            if (k < 0) continue;
            const xa = gd._fullLayout.xaxis, ya = gd._fullLayout.yaxis;
            const r = gd.getBoundingClientRect();
            return { x: r.left + xa._offset + xa.l2p(tr.x[k]),
                     y: r.top + ya._offset + ya.l2p(tr.y[k]) };
          }
          return null;
        }""",
        number,
    )


def test_a_study_from_the_tune_panel_and_a_clicked_point_applied_live(lab):
    page = lab.page
    scope = lab.scope()
    page.click("#tab-tune")
    assert page.locator("#tp-tune").is_visible()
    # a bad budget is refused in the page, in the field's words, and nothing starts
    page.fill("#tune-trials", "0")
    page.click("#btn-tune")
    assert "trials" in page.inner_text("#tune-msg") and "[1, 200]" in page.inner_text("#tune-msg")
    assert scope.get("/study").json()["progress"]["status"] == "none"
    page.fill("#tune-trials", str(TRIALS))
    page.fill("#tune-duration", SHORT_S)
    page.select_option("#tune-moves", "current")
    page.click("#btn-tune")
    done_js = "(n) => { const t = window.__mpclab.tune; return !!t && t.status === 'done'"
    done_js += " && t.trials >= n; }"
    done = wait_until(page, lambda: page.evaluate(done_js, TRIALS), timeout_s=240)
    assert done, page.evaluate("() => window.__mpclab.tune")
    assert page.eval_on_selector("#tune-progress", "p => [p.value, p.max]") == [TRIALS, TRIALS]
    assert f"{TRIALS} of {TRIALS} trials" in page.inner_text("#tune-status")
    assert wait_until(
        page, lambda: page.locator("#tune-plot .scatterlayer .points path").count() >= 1, 30
    )
    study = scope.get("/study").json()
    complete = {t["number"]: t for t in study["trials"] if t["values"] is not None}
    # the point to click: the picked (knee) trial, else a feasible one, else any
    feasible = [n for n, t in complete.items() if t["feasible"]]
    number = study["picked"] if study["picked"] is not None else (feasible or list(complete))[0]
    trial = complete[number]
    before = scope.config()
    point = _trial_point(page, number)
    assert point, "the trial's marker is not on the scatter"
    page.mouse.move(point["x"] - 6, point["y"] - 6)
    page.mouse.move(point["x"], point["y"], steps=4)
    page.wait_for_timeout(200)  # Plotly's hover picks the point up
    page.mouse.click(point["x"], point["y"])
    assert wait_until(
        page, lambda: page.evaluate("() => window.__mpclab.tune.applied") == number, 30
    ), page.inner_text("#tune-applied")
    assert f"trial {number} applied" in page.inner_text("#tune-applied")
    after = scope.config()
    changed = False
    for name, value in trial["params"].items():
        fieldname, idx = setting_target(name)
        now = (
            [after["mpc"][fieldname]] if idx is None else [after["mpc"][fieldname][i] for i in idx]
        )
        was = (
            [before["mpc"][fieldname]]
            if idx is None
            else [before["mpc"][fieldname][i] for i in idx]
        )
        assert all(v == pytest.approx(value, rel=1e-9) for v in now), (name, now, value)
        changed |= any(v != pytest.approx(value, rel=1e-9) for v in was)
    assert changed
    # the page's own fields show the applied horizons (the config reached the page)
    p = str(after["mpc"]["prediction_horizon"])
    assert wait_until(page, lambda: page.input_value("#horizon-p") == p, 10), (
        page.input_value("#horizon-p"),
        p,
    )
    # the importances' bars (after 4 trials)
    if study["importances"]:
        assert page.locator("#tune-importance .barlayer .point").count() >= 1
    page.mouse.move(5, 5)  # the hover label off the plot
    page.locator("#tune-plot").scroll_into_view_if_needed()
    page.wait_for_timeout(500)
    page.screenshot(path=str(DOCS / "screenshot-tune.png"))
