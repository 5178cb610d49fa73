"""The classroom page in a real headless Chromium, several browser contexts at once (each a
separate student): sessions stay independent, a follower sees the leader's moves and cannot
change them, the race shows three arms and three traces per plot, a lesson loads and runs,
replay moves the arms with the slider, a bad run record file is refused on the page."""

from __future__ import annotations

import json
import math
import shutil
from contextlib import contextmanager

import pytest
from helpers import OUTPUT, PageWatch, running_server
from mpclab.core.report import make_run_record, to_json
from mpclab.core.simulation import Simulation, SimulationConfig

pytestmark = pytest.mark.browser
DOCS = OUTPUT.parent / "docs"


@pytest.fixture(scope="module")
def srv(tmp_path_factory):
    env = {"MPCLAB_MAX_SESSIONS": "6"}
    with running_server(tmp_path_factory.mktemp("classroom-browser"), env) as server:
        yield server


class Pages:
    def __init__(self, chromium, srv):
        self.browser, self.srv = chromium, srv
        self.contexts, self.watches = [], []

    def open(self, path: str = "/classroom") -> PageWatch:
        ctx = self.browser.new_context(
            viewport={"width": 1400, "height": 1000}, accept_downloads=True
        )
        self.contexts.append(ctx)
        page = ctx.new_page()
        watch = PageWatch(page)
        self.watches.append(watch)
        page.goto(self.srv.base + path, wait_until="load")
        page.wait_for_function(
            "() => window.__classroom && window.__classroom.stateMessages > 1", timeout=30000
        )
        return watch

    def close(self):
        for ctx in self.contexts:
            ctx.close()


@pytest.fixture
def pages(request, browser, srv):
    p = Pages(browser, srv)
    failed = request.session.testsfailed
    yield p
    if request.session.testsfailed > failed:
        for i, w in enumerate(p.watches):
            w.screenshot(f"failed-{request.node.name}-{i}", full_page=True)
    p.close()


def stats(w: PageWatch) -> dict:
    return w.page.evaluate("() => JSON.parse(JSON.stringify(window.__classroom))")


def target_of(srv, key) -> list[float]:
    return srv.get(f"/api/classroom/sessions/{key}/state").json()["target_m_deg"]


def set_target_on_page(w: PageWatch, x: float, y: float, z: float) -> None:
    form = w.page.locator("#target-form")
    for name, v in (("x", x), ("y", y), ("z", z)):
        form.locator(f"input[name={name}]").fill(str(v))
    w.page.click("#set-target")


@contextmanager
def no_page_errors(*watches):
    yield
    for w in watches:
        assert not w.errors, w.errors
        assert not w.external, w.external


def test_two_students_have_independent_sessions(pages, srv):
    a, b = pages.open(), pages.open()
    with no_page_errors(a, b):
        ka, kb = stats(a)["key"], stats(b)["key"]
        assert ka and kb and ka != kb
        assert stats(a)["role"] == stats(b)["role"] == "leader"
        set_target_on_page(a, 0.30, -0.10, 0.45)
        a.page.wait_for_function("() => window.__classroom.epoch >= 0")
        for _ in range(50):
            if abs(target_of(srv, ka)[1] + 0.10) < 1e-6:
                break
            a.page.wait_for_timeout(100)
        assert abs(target_of(srv, ka)[1] + 0.10) < 1e-6
        assert abs(target_of(srv, kb)[1] - 0.20) < 1e-6  # b untouched
        b.page.click("#pause")
        b.page.wait_for_function(
            "() => document.getElementById('pause').textContent === 'Resume'", timeout=10000
        )
        assert srv.get(f"/api/classroom/sessions/{ka}/state").json()["paused"] is False


def test_a_follower_sees_the_leader_and_cannot_change_it(pages, srv):
    lead = pages.open()
    link = lead.page.input_value("#share-link")
    assert "follow=" in link
    fol = pages.open(link.replace(srv.base, ""))
    with no_page_errors(lead, fol):
        assert stats(fol)["role"] == "follower"
        assert not fol.page.is_visible("#target-form")  # the writer's controls are hidden
        set_target_on_page(lead, 0.25, 0.15, 0.50)
        fol.page.wait_for_function(
            "() => Math.abs(Number(document.querySelector('#target-form input[name=z]')"
            ".value) - 0.5) < 1e-6",
            timeout=15000,
        )
        status = fol.page.evaluate(
            """async () => (await fetch(`/api/classroom/sessions/${window.__classroom.key}`
               + '/target', {method: 'POST', headers: {'Content-Type': 'application/json'},
               body: JSON.stringify({x: 0.3, y: 0.0, z: 0.3})})).status"""
        )
        assert status == 403
        fol.errors[:] = [e for e in fol.errors if "403" not in e]  # that refusal, expected
        assert abs(target_of(srv, stats(lead)["key"])[2] - 0.50) < 1e-6
        # the follower's arms follow the leader's
        fol.page.wait_for_timeout(600)
        la, fa = stats(lead)["arms"], stats(fol)["arms"]
        tip_l, tip_f = la["ampc"][-1], fa["ampc"][-1]
        assert math.dist(tip_l, tip_f) < 0.05


def test_the_race_view_shows_three_arms_and_three_traces(pages, srv):
    w = pages.open()
    with no_page_errors(w):
        set_target_on_page(w, 0.35, 0.10, 0.40)
        w.page.wait_for_function(
            "() => window.__classroom.armsDrawn === 3 && window.__classroom.plotTraces['plot-x']"
            " === 3",
            timeout=15000,
        )
        s = stats(w)
        assert s["lanes"] == ["lmpc", "ampc", "nmpc"]
        for plot in ("plot-x", "plot-y", "plot-z", "plot-solve"):
            assert s["plotTraces"][plot] == 3
            n = w.page.locator(f"#{plot} .scatterlayer .trace").count()
            assert n == 3, (plot, n)
        w.page.wait_for_function(
            "() => document.querySelectorAll('#table3 tr').length > 5", timeout=15000
        )
        assert w.page.locator("#cost-table tr").count() == 6
        assert "J" in w.page.inner_text("#cost-table")
        w.page.select_option("#layout", "side")
        w.page.wait_for_timeout(2500)  # let the arms travel for the picture
        DOCS.mkdir(exist_ok=True)
        w.page.screenshot(path=str(OUTPUT / "classroom-race.png"), full_page=False)
        OUTPUT.mkdir(exist_ok=True)
        shutil.copy(OUTPUT / "classroom-race.png", DOCS / "screenshot-race.png")


def test_a_lesson_loads_runs_and_replays(pages, srv):
    w = pages.open()
    with no_page_errors(w):
        w.page.wait_for_function(
            "() => document.querySelectorAll('#lesson-select option').length === 6"
        )
        lesson_id = w.page.eval_on_selector("#lesson-select", "s => s.options[0].value")
        w.page.select_option("#lesson-select", lesson_id)
        assert w.page.inner_text("#lesson-question")
        w.page.click("#lesson-start")
        w.page.wait_for_function(
            f"() => window.__classroom.stateMessages > 0 && "
            f"document.getElementById('status').textContent.includes('lesson {lesson_id}')",
            timeout=30000,
        )
        w.page.click("#lesson-answer")  # runs the variants, then reveals the measured answer
        w.page.wait_for_selector("#lesson-answer-box:not([hidden])", timeout=90000)
        check = w.page.inner_text("#lesson-check")
        assert check.startswith("✔"), check
        s = stats(w)
        assert s["replay"] and s["replay"]["frames"] > 10
        DOCS.mkdir(exist_ok=True)
        w.page.locator("#lesson-box").scroll_into_view_if_needed()
        w.page.screenshot(path=str(DOCS / "screenshot-lesson.png"), full_page=True)
        # replay: moving the slider moves the arms
        before = stats(w)["arms"]
        box = w.page.locator("#replay-slider").bounding_box()
        w.page.mouse.click(box["x"] + box["width"] * 0.6, box["y"] + box["height"] / 2)
        w.page.wait_for_function("() => window.__classroom.replayFrame > 0", timeout=5000)
        after = stats(w)["arms"]
        assert set(after) == set(before)
        lane = next(iter(after))
        assert math.dist(before[lane][-1], after[lane][-1]) > 0.005


def test_replay_of_a_run_record_file(pages, srv, tmp_path):
    w = pages.open()
    with no_page_errors(w):
        sim = Simulation(SimulationConfig(plant="ideal"))
        sim.run(1.0)
        good = json.loads(to_json(make_run_record(sim)))
        bad = dict(good, q=good["q"][:-2])
        (tmp_path / "bad.json").write_text(json.dumps(bad))
        (tmp_path / "good.json").write_text(json.dumps(good))
        w.page.set_input_files("#replay-file", str(tmp_path / "bad.json"))
        w.page.wait_for_function(
            "() => document.getElementById('replay-error').textContent.includes('q:')",
            timeout=10000,
        )
        w.errors[:] = [e for e in w.errors if "422" not in e]  # that refusal, expected
        w.page.set_input_files("#replay-file", str(tmp_path / "good.json"))
        w.page.wait_for_function("() => window.__classroom.replay !== null", timeout=10000)
        assert w.page.inner_text("#replay-error") == ""
        before = stats(w)["arms"]["ampc"][-1]
        w.page.evaluate("""() => { const s = document.getElementById('replay-slider');
            s.value = s.max; s.dispatchEvent(new Event('input')); }""")
        after = stats(w)["arms"]["ampc"][-1]
        assert math.dist(before, after) > 0.01
