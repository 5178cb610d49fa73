"""The lab page's controls in a real headless Chromium, clicked and typed as a person
would, and the page's defects of issue 11 (each its own test). One page per module, its
own session; the tests run in order on it. The 3D view is not loaded here (its port is
blocked for this page: the 3D tests are tests/test_lab_browser.py), so that software GL
does not slow the rest. A failing test leaves a screenshot in test-output/.
"""

from __future__ import annotations

import json
import re

import pytest
from browser_kit import READY_JS, wait_until
from helpers import GIZMO_HOME, OUTPUT, PageWatch, Scope, running_server, screenshot_on_failure

pytestmark = [pytest.mark.browser, pytest.mark.timeout(300)]

KEYS = ("x", "y", "z", "roll", "pitch", "yaw")

#: Every label drawn on the page's canvases (uPlot draws its ticks with fillText), by the
#: plot element that holds the canvas; ``align`` "right": the ticks of a left y axis.
#: ``__canvasLabels``: the left-aligned labels (the page's own: bounds, limits, deadline)
#: of each canvas's latest frame, where they were drawn (canvas pixels).
CANVAS_TEXTS = """(() => {
  if (window.top !== window) return;
  const texts = new WeakMap();
  const last = new WeakMap();  // canvas -> text -> where it was drawn last (canvas px)
  const fill = CanvasRenderingContext2D.prototype.fillText;
  CanvasRenderingContext2D.prototype.fillText = function (text, x, y, ...rest) {
    let seen = texts.get(this.canvas);
    if (!seen) { seen = new Set(); texts.set(this.canvas, seen); last.set(this.canvas, new Map()); }
    if (seen.size < 4000) seen.add(`${this.textAlign}|${text}`);
    if (this.textAlign === "left" && this.textBaseline === "alphabetic") {
      const h = parseFloat(this.font) || 10;
      const w = this.measureText(String(text)).width;
      last.get(this.canvas).set(String(text), {text: String(text), x, y: y - 0.8 * h, w, h});
    }
    return fill.call(this, text, x, y, ...rest);
  };
  const clear = CanvasRenderingContext2D.prototype.clearRect;
  CanvasRenderingContext2D.prototype.clearRect = function (x, y, w, h) {
    // a whole-canvas clear starts a new frame: the labels of the last frame only
    if (w >= this.canvas.width && h >= this.canvas.height && last.get(this.canvas)) {
      last.get(this.canvas).clear();
    }
    return clear.call(this, x, y, w, h);
  };
  window.__canvasLabels = (sel) => {
    const out = [];
    const shown = (c) => (last.get(c) ? [...last.get(c).values()] : []);
    document.querySelectorAll(`${sel} canvas`).forEach((c) => out.push(...shown(c)));
    return out;
  };
  window.__canvasTexts = (sel, align) => {
    const out = [];
    document.querySelectorAll(`${sel} canvas`).forEach((c) => {
      for (const t of texts.get(c) || []) {
        const cut = t.indexOf("|");
        if (!align || t.slice(0, cut) === align) out.push(t.slice(cut + 1));
      }
    });
    return out;
  };
})();"""


class Lab:
    """The module's page, its session, and the requests it sent."""

    def __init__(self, watch: PageWatch, scope: Scope, context):
        self.watch, self.scope, self.context = watch, scope, context
        self.page = watch.page
        self.requests: list[tuple[str, str, str | None]] = []  # method, path, body
        self.answered: list[tuple[str, str]] = []  # method, path of each answered request
        self.page.on("request", self._request)
        self.page.on("requestfinished", self._finished)

    def _request(self, request) -> None:
        path = request.url.split("/", 3)[-1]
        self.requests.append((request.method, "/" + path, request.post_data))

    def _finished(self, request) -> None:  # its answer read whole
        path = request.url.split("/", 3)[-1]
        self.answered.append((request.method, "/" + path))

    def sent(self, method: str, suffix: str) -> int:
        return sum(
            1 for m, p, _ in self.requests if m == method and p.split("?")[0].endswith(suffix)
        )

    def answers(self, method: str, suffix: str) -> int:
        return sum(1 for m, p in self.answered if m == method and p.split("?")[0].endswith(suffix))

    def tab(self, name: str) -> None:
        self.page.click(f'#tabs [data-tab="{name}"]')

    def messages(self) -> list[str]:
        return self.page.eval_on_selector_all(
            "#messages .msg span", "ss => ss.map(s => s.textContent)"
        )

    def wait_message(self, pattern: str, timeout_s: float = 10.0) -> str:
        rx = re.compile(pattern)
        found = []

        def seen() -> bool:
            found[:] = [m for m in self.messages() if rx.search(m)]
            return bool(found)

        assert wait_until(self, seen, timeout_s), (pattern, self.messages())
        return found[0]

    def invalid(self, selector: str) -> bool:
        return self.page.eval_on_selector(selector, "e => e.classList.contains('invalid')")


def open_page(browser, server, width=1440, height=900, viser=False) -> tuple[PageWatch, object]:
    context = browser.new_context(
        viewport={"width": width, "height": height}, accept_downloads=True
    )
    if not viser and server.viser_port:
        context.route(f"http://127.0.0.1:{server.viser_port}/**", lambda route: route.abort())
    context.add_init_script(CANVAS_TEXTS)
    page = context.new_page()
    watch = PageWatch(page)
    page.goto(server.base + "/", wait_until="load")
    page.wait_for_function(READY_JS, timeout=60000)
    return watch, context


@pytest.fixture(scope="module")
def lab_page(browser, live_server):
    watch, context = open_page(browser, live_server)
    sid = watch.stats()["sessionId"]
    scope = Scope(live_server, f"/api/sessions/{sid}", {"id": sid})
    lab = Lab(watch, scope, context)
    try:
        yield lab
    finally:
        context.close()
        scope.close()


@pytest.fixture
def lab(request, lab_page):
    with screenshot_on_failure(request, lab_page.watch.screenshot):
        yield lab_page


def fill_target(lab: Lab, pose: dict) -> None:
    for k in KEYS:
        lab.page.fill(f"#target-{k}", str(pose[k]))


def open_group(lab: Lab, summary: str) -> None:
    """Open a collapsible group of the controls (a details element) by its summary."""
    lab.tab("controls")
    summary_rx = re.compile("^" + re.escape(summary))
    group = lab.page.locator("details.group", has=lab.page.locator("summary", has_text=summary_rx))
    if group.get_attribute("open") is None:
        group.locator("summary").click()


def field_msg(lab: Lab, path: str) -> str:
    return lab.page.inner_text(f'.fieldmsg[data-msg-for="{path}"]')


# ----------------------------------------------------------------------------- the page
def test_the_page_loads_with_its_controls_and_no_errors(lab):
    page = lab.page
    assert page.title().startswith("MPC Lab")
    ids = (
        "viser plots plot-position plot-orientation plot-speed metrics topbar panel messages mode "
        "controller target-x target-y target-z target-roll target-pitch target-yaw btn-target "
        "btn-pause btn-reset label share-link btn-shared role st-loop st-rt table3 horizon-p "
        "horizon-m"
    ).split()
    for name in ids:
        assert page.locator(f"#{name}").count() == 1, name
    tabs = page.eval_on_selector_all("#tabs [data-tab]", "ts => ts.map(t => t.dataset.tab)")
    assert tabs == ["controls", "equations", "lessons", "replay", "compare", "tune", "export"]
    text = page.inner_text("#panel")
    for label in ("x [m]", "roll [deg]", "Prediction horizon p [samples]", "ECR"):
        assert label in text, label
    open_group(lab, "Limits")
    assert "MV limit, joint speed [deg/s]" in page.inner_text("#panel")
    s = lab.watch.stats()
    assert s["role"] == "leader" and s["sessionId"] == lab.scope.id
    assert page.inner_text("#role") == "your lab"
    assert lab.watch.errors == [] and lab.watch.external == []


def test_live_plots_are_drawn_from_the_stream(lab):
    s0 = lab.watch.stats()
    lab.page.wait_for_timeout(2000)
    s1 = lab.watch.stats()
    for plot in ("plot-position", "plot-orientation", "plot-speed"):
        assert s1["plotUpdates"][plot] - s0["plotUpdates"][plot] >= 4, (plot, s0, s1)
        assert lab.page.locator(f"#{plot} canvas").count() >= 1, plot
    assert s1["samples"] > s0["samples"]
    assert lab.page.evaluate("() => window.__mpclab.plotRate()") > 1


def test_target_fields_set_the_target_and_a_bound_is_refused_in_place(lab):
    pose = {"x": 0.45, "y": -0.10, "z": 0.40, "roll": 180.0, "pitch": 0.0, "yaw": 90.0}
    fill_target(lab, pose)
    lab.page.click("#btn-target")
    s = lab.scope.wait_for(lambda s: abs(s["target"][1] + 0.10) < 1e-9, timeout=10)
    assert s["target_deg"] == pytest.approx([pose[k] for k in KEYS], abs=1e-9)
    # out of the soft output bounds: red in place with the allowed range, and not sent
    sent = lab.sent("POST", "/target")
    lab.page.fill("#target-x", "0.9")
    assert lab.invalid("#target-x")
    assert "soft output bounds" in lab.page.get_attribute("#target-x", "title")
    lab.page.click("#btn-target")
    refused = lab.wait_message("Not sent")
    assert "target x" in refused and "0.9" in refused and "soft output bounds" in refused, refused
    assert lab.sent("POST", "/target") == sent
    assert lab.scope.state()["target"][0] == pytest.approx(0.45)
    lab.page.fill("#target-x", "0.45")
    assert not lab.invalid("#target-x")


@pytest.mark.parametrize("text", ["abc", "NaN", "", "1e", "Infinity", "0,3"])
def test_letters_nan_or_empty_in_a_target_field_are_refused_and_not_sent(lab, text):
    """issue 11, defect 2: they were sent as 0 m."""
    before = lab.scope.state()["target"]
    sent = lab.sent("POST", "/target")
    try:
        lab.page.fill("#target-y", text)
        assert lab.invalid("#target-y"), text
        assert lab.page.get_attribute("#target-y", "aria-invalid") == "true"
        assert "allowed" in lab.page.get_attribute("#target-y", "title")
        lab.page.click("#btn-target")
        lab.page.press("#target-y", "Enter")
        refused = lab.wait_message("Not sent")
        assert "target y" in refused and "allowed" in refused, refused
        assert ("is empty" if text == "" else "not a number") in refused, refused
        lab.page.wait_for_timeout(300)
        assert lab.sent("POST", "/target") == sent, lab.requests[-3:]
        assert lab.scope.state()["target"] == before
    finally:
        lab.page.focus("#target-y")
        lab.page.press("#target-y", "Escape")  # back to the target in effect
    assert not lab.invalid("#target-y")


def test_p_2_5_is_refused_naming_the_prediction_horizon(lab):
    """issue 11, defect 9: it was read as 2, and the error named the control horizon."""
    puts = lab.sent("PUT", "/config")
    lab.page.fill("#horizon-p", "2.5")
    lab.page.press("#horizon-p", "Tab")
    lab.page.wait_for_timeout(300)
    assert lab.invalid("#horizon-p")
    assert not lab.invalid("#horizon-m")
    msg = field_msg(lab, "mpc.prediction_horizon")
    assert "Prediction horizon" in msg and "2.5" in msg and "whole number" in msg, msg
    assert "Control horizon" not in msg
    assert not any("Control horizon" in m for m in lab.messages()), lab.messages()
    assert lab.sent("PUT", "/config") == puts
    assert lab.scope.config()["mpc"]["prediction_horizon"] == 5
    lab.page.press("#horizon-p", "Escape")
    assert lab.page.input_value("#horizon-p") == "5" and not lab.invalid("#horizon-p")


def test_red_fields_clear_when_the_value_reverts_or_a_preset_restores_it(lab):
    """issue 11, defect 7."""
    page = lab.page
    # typed back by hand
    shown = page.input_value("#ecr")
    page.fill("#ecr", "abc")
    assert lab.invalid("#ecr")
    page.fill("#ecr", shown)
    assert not lab.invalid("#ecr") and field_msg(lab, "mpc.ecr") == ""
    # refused by the server (min above max), then Escape: the value in effect, no red
    open_group(lab, "Soft output bounds")
    field = "#mpc-position_min_m-0"
    shown = page.input_value(field)
    page.fill(field, "0.7")
    page.press(field, "Tab")
    lab.wait_message("Position min|must be below")
    assert wait_until(lab, lambda: lab.invalid(field)), "the refused value is not marked"
    page.focus(field)
    page.press(field, "Escape")
    assert page.input_value(field) == shown and not lab.invalid(field)
    # a bad value in a vector, then a preset restores every field
    page.fill("#mpc-mv_weights-0", "x")
    page.fill("#mpc-position_min_m-1", "-")
    page.press("#mpc-position_min_m-1", "Tab")  # (its message shows before the click)
    assert lab.invalid("#mpc-mv_weights-0") and lab.invalid("#mpc-position_min_m-1")
    page.click("#preset-paper")
    assert wait_until(lab, lambda: not page.locator("#panel input.invalid").count()), (
        page.eval_on_selector_all("#panel input.invalid", "es => es.map(e => e.id)")
    )
    cfg = lab.scope.config()["mpc"]
    assert float(page.input_value("#mpc-mv_weights-0")) == pytest.approx(cfg["mv_weights"][0])
    assert float(page.input_value("#mpc-position_min_m-1")) == pytest.approx(
        cfg["position_min_m"][1]
    )
    assert field_msg(lab, "mpc.mv_weights") == "" and field_msg(lab, "mpc.position_min_m") == ""


def test_a_message_does_not_move_the_control_under_the_pointer(lab):
    """A click that leaves a bad field (its change event) shows that field's message; the
    click itself must still land on what was under the pointer."""
    page = lab.page
    posts, answers = lab.sent("POST", "/preset"), lab.answers("POST", "/preset")
    page.fill("#mpc-mv_weights-0", "x")
    page.click("#preset-paper")  # blurs the field: its message appears, then the click
    landed = wait_until(lab, lambda: lab.sent("POST", "/preset") > posts, timeout_s=5)
    page.focus("#mpc-mv_weights-0")
    page.press("#mpc-mv_weights-0", "Escape")
    assert landed, "the click on Preset: paper was lost: the new message moved the button"
    # its answer re-renders every field (a preset replaces them all): the next test's typing
    # must not race it (on a slow machine it came between a fill and its Tab)
    assert wait_until(lab, lambda: lab.answers("POST", "/preset") > answers, timeout_s=30)
    lab.wait_message("the paper's settings")


def test_two_changes_in_flight_keep_their_own_messages(lab):
    """issue 11, defect 8: the second one's error was overwritten by the first one's
    "building the controller..."."""
    page = lab.page
    held = []

    def hold(route):
        body = route.request.post_data or ""
        if route.request.method == "PUT" and "prediction_horizon" in body:
            held.append(route)  # answered below, once the second change has its answer
        else:
            route.continue_()

    page.route("**/config", hold)
    try:
        page.fill("#horizon-p", "12")
        page.press("#horizon-p", "Tab")
        assert wait_until(lab, lambda: held), "the horizon change was not sent"
        building = lab.wait_message("building the controller", timeout_s=5)
        assert "Prediction horizon" in building, building
        field = "#mpc-position_min_m-0"
        page.eval_on_selector(field, "e => { e.closest('details').open = true; }")  # its group
        page.fill(field, "0.7")
        page.press(field, "Tab")
        refused = lab.wait_message("must be below|Position min")
        page.wait_for_timeout(300)
        msgs = lab.messages()
        assert any("building the controller" in m for m in msgs), msgs
        assert refused in msgs, msgs
        held[0].continue_()
        applied = lab.wait_message(r"applied: Prediction horizon p = 12")
        msgs = lab.messages()
        assert refused in msgs, msgs  # still there, untouched by the first change's answer
        assert not any("building the controller" in m for m in msgs), msgs
        assert applied
    finally:
        page.unroute("**/config", hold)
    assert lab.scope.config()["mpc"]["prediction_horizon"] == 12
    page.focus("#mpc-position_min_m-0")
    page.press("#mpc-position_min_m-0", "Escape")
    page.fill("#horizon-p", "5")
    page.press("#horizon-p", "Tab")
    lab.wait_message(r"applied: Prediction horizon p = 5")


def test_an_unreachable_target_is_said_in_words_at_the_target_fields(lab):
    """issue 11, defect 10: it said "target set" while the arm stayed 120 mm off."""
    fill_target(lab, dict(GIZMO_HOME, pitch=90.0))
    lab.page.click("#btn-target")
    s = lab.scope.wait_for(
        lambda s: (s["diagnostics"] or {}).get("target", {}).get("reachable") is False, timeout=10
    )
    assert s["diagnostics"]["target"]["reachable"] is False  # the server's judgement
    assert wait_until(
        lab, lambda: "cannot be reached" in lab.page.inner_text("#target-status"), timeout_s=5
    ), lab.page.inner_text("#target-status")
    box = lab.page.locator("#target-status")
    assert "bad" in box.get_attribute("class")
    # said where it was set: inside the target's group, under its fields
    assert lab.page.locator("#target-group #target-status").count() == 1
    fill_target(lab, GIZMO_HOME)
    lab.page.click("#btn-target")
    assert wait_until(
        lab, lambda: "cannot be reached" not in lab.page.inner_text("#target-status"), timeout_s=8
    )


def test_a_loop_that_is_not_stable_is_said_in_words_at_the_target_fields(lab):
    """issue 12: "an unstable-looking run is said in words on the page". A target behind the
    arm drives joint 5 onto its hard stop (120 deg): the server's verdict (core.metrics
    .stability over the last 2 s) is "saturated", and the page says so, with the joint."""
    fill_target(lab, {"x": -0.40, "y": 0.02, "z": 0.45, "roll": 180.0, "pitch": 0.0, "yaw": 180.0})
    lab.page.click("#btn-target")
    s = lab.scope.wait_for(
        lambda s: (s.get("stability") or {}).get("verdict") not in (None, "stable"), timeout=20
    )
    verdict = s["stability"]
    assert verdict["verdict"] == "saturated" and verdict["joint"] == 5, verdict
    assert wait_until(
        lab, lambda: "looks saturated" in lab.page.inner_text("#target-status"), timeout_s=5
    ), lab.page.inner_text("#target-status")
    text = lab.page.inner_text("#target-status")
    assert "joint 5" in text and "hard stop" in text, text
    assert "bad" in lab.page.locator("#target-status").get_attribute("class")
    # (from both stops the arm cannot come back to a target in front by itself: the page
    # says "Not reached"; Reset starts the move again, and its verdict with it)
    lab.page.click("#btn-reset")
    assert wait_until(
        lab, lambda: "looks saturated" not in lab.page.inner_text("#target-status"), timeout_s=20
    ), lab.page.inner_text("#target-status")
    fill_target(lab, GIZMO_HOME)
    lab.page.click("#btn-target")


def test_reset_restarts_the_loop_counters(lab):
    """issue 11, defect 11: the chip counted from server start and Reset kept it."""

    def chip_steps() -> int:
        text = lab.page.inner_text("#st-loop")
        m = re.search(r"(\d+)\s+late of\s+(\d+)", text)
        assert m, text
        return int(m.group(2))

    lab.scope.wait_for(lambda s: s["loop"]["steps"] > 300, timeout=10)
    assert wait_until(lab, lambda: chip_steps() > 300), lab.page.inner_text("#st-loop")
    epoch = lab.scope.state()["epoch"]
    lab.page.click("#btn-reset")
    s = lab.scope.wait_for(lambda s: s["epoch"] != epoch, timeout=10)
    assert s["loop"]["steps"] < 300, s["loop"]
    assert wait_until(lab, lambda: chip_steps() < 300), lab.page.inner_text("#st-loop")
    assert s["loop"]["late_steps"] <= s["loop"]["steps"]


def test_a_lesson_runs_live_until_its_status_says_finished(lab):
    """issue 11, defect 12: after a lesson ended, its status stayed "running live"."""
    page = lab.page
    lab.tab("lessons")
    page.select_option("#lesson-select", "horizon")
    assert "prediction horizon" in page.inner_text("#lesson-text")
    page.click("#lesson-start")
    assert wait_until(
        lab, lambda: "running live" in page.inner_text("#lesson-status"), timeout_s=10
    )
    assert wait_until(lab, lambda: "finished" in page.inner_text("#lesson-status"), timeout_s=20), (
        page.inner_text("#lesson-status")
    )
    state = lab.scope.state()
    assert state["lesson"]["status"] == "finished" and state["lesson"]["done"] is True
    assert "running live" not in page.inner_text("#lesson-status")


def test_the_horizon_lesson_reaches_a_horizon_control(lab):
    """issue 11, defect 13: a lesson asks the student to set the prediction horizon to 30;
    the lesson panel offers that control, or leads to it."""
    page = lab.page
    lab.tab("lessons")
    page.select_option("#lesson-select", "horizon")
    assert "prediction horizon to 30" in page.inner_text("#lesson-text")
    panel = page.locator("#tp-lessons")
    control = panel.locator('input[data-path="mpc.prediction_horizon"]:visible')
    if not control.count():
        link = panel.locator("a:visible, button:visible").filter(
            has_text=re.compile("horizon", re.I)
        )
        assert link.count(), "the lesson panel has no horizon control and no link to it"
        link.first.click()
        control = page.locator("#horizon-p")
        assert control.is_visible(), "the link does not show the horizon control"
    control.first.fill("30")
    control.first.press("Tab")
    assert wait_until(
        lab, lambda: lab.scope.config()["mpc"]["prediction_horizon"] == 30, timeout_s=15
    )


def test_a_lesson_shows_its_runs_check_and_answer(lab):
    page = lab.page
    lab.tab("lessons")
    page.select_option("#lesson-select", "horizon")
    page.click("#lesson-variants")
    page.wait_for_selector("#lesson-runs li", timeout=60000)
    runs = page.locator("#lesson-runs li")
    assert runs.count() == 2 and "p = 30" in runs.nth(1).inner_text()
    check = page.inner_text("#lesson-check")
    assert check.startswith("✔") and "overshoot" in check, check
    page.click("#lesson-answer")
    assert page.is_visible("#lesson-answer-box")
    assert "braking" in page.inner_text("#lesson-answer-text")


def test_replay_shows_the_replayed_frames_panels(lab):
    """issue 11, defect 14: replay kept the cost, constraints, Table 3 and solve-time panels
    live instead of showing the replayed frame."""
    page = lab.page
    runs = lab.scope.state()["runs"]
    live = [r for r in runs if "lesson horizon" in r["label"]]
    assert live, runs
    run_id = live[-1]["id"]
    run = lab.scope.get(f"/runs/{run_id}").json()
    lab.tab("replay")
    page.select_option("#run-select", str(run_id))
    page.click("#replay-open")
    page.wait_for_function("() => window.__mpclab.replay !== null", timeout=15000)
    box = page.locator("#replay-slider").bounding_box()
    page.mouse.click(box["x"] + box["width"] * 0.6, box["y"] + box["height"] / 2)
    assert wait_until(lab, lambda: lab.watch.stats()["replayFrame"] > 0, timeout_s=5)
    i = lab.watch.stats()["replayFrame"]
    lane = next(iter(run["lanes"]))
    y = run["lanes"][lane]["y"][i]
    cards = page.locator("#cards")
    for j, ch in enumerate(("x", "y", "z")):
        now = cards.locator(f"[data-channel={ch}] tr").first.locator("td.v").inner_text()
        assert float(now.split()[0]) == pytest.approx(y[j], abs=6e-4), (ch, now, y[j])
    assert f"frame {i + 1}" in cards.locator("[data-channel=x] .sub").inner_text()
    frozen = cards.inner_text()
    page.wait_for_timeout(1200)
    assert cards.inner_text() == frozen  # the live stream does not overwrite the frame
    lab.tab("equations")
    assert "Replay" in page.inner_text("#eq-source")
    assert page.inner_text("#cost-table").strip() == ""
    assert "Replay" in page.inner_text("#table3")
    assert "not in a run record" in page.inner_text("#plot-solve")
    lab.tab("replay")
    page.click("#replay-exit")
    page.wait_for_function("() => window.__mpclab.replay === null", timeout=5000)


def test_the_compare_plot_fills_its_pane_with_titled_subplots(lab):
    """issue 11, defect 5: the plot was 700 px wide in a 1867 px pane, with no x/y/z
    titles."""
    page = lab.page
    lab.scope.standard()
    lab.tab("compare")
    page.fill("#compare-duration", "2")
    page.click("#btn-compare")
    page.wait_for_selector("#compare-plot .main-svg", timeout=90000)
    first = page.locator("#compare-plot .main-svg").first.bounding_box()["width"]  # as drawn
    page.wait_for_timeout(500)
    titles = []

    def titled() -> bool:
        titles[:] = page.eval_on_selector_all(
            "#compare-plot [class$='title'] text", "ts => ts.map(t => t.textContent)"
        )
        return {"x [m]", "y [m]", "z [m]", "t [s]"} <= set(titles)

    assert wait_until(lab, titled, timeout_s=5), titles  # a title on each subplot
    # the plot fills its pane, and no more (it was 700 px wide in any pane)
    pane = page.evaluate("() => document.getElementById('compare-plot').parentElement.clientWidth")
    plot = page.locator("#compare-plot .main-svg").first.bounding_box()
    for width in (first, plot["width"]):
        assert 0.9 * (pane - 20) <= width <= pane + 1, (first, plot["width"], pane)
    assert page.locator("#compare-table table.table3").count() == 1


def test_a_compare_json_loads_into_replay_and_a_broken_one_says_why_once(lab, tmp_path):
    """issue 11, defect 15: a compare JSON in Replay gave "schema: schema: expected
    'mpclab.run/1', got None"."""
    page = lab.page
    if lab.scope.get("/compare").json()["status"] != "done":  # (the test above ran it)
        lab.scope.post("/compare", {"duration_s": 2}).raise_for_status()
        assert wait_until(lab, lambda: lab.scope.get("/compare").json()["status"] == "done", 90)
        page.wait_for_timeout(600)
    # the comparison as JSON (Export, "the offline comparison"), loaded under Replay
    lab.tab("export")
    page.check("#export-compare")
    href = page.get_attribute("#export-json", "href")
    assert "source=compare" in href, href
    body = lab.scope.get(href.replace(lab.scope.prefix, "")).text
    path = tmp_path / "compare.json"
    path.write_text(body)
    lab.tab("replay")
    page.set_input_files("#replay-file", str(path))
    page.wait_for_function("() => window.__mpclab.replay !== null", timeout=20000)
    msg = page.inner_text("#replay-msg")
    assert "schema: schema:" not in msg and "Not loaded" not in msg, msg
    assert sorted(lab.watch.stats()["replay"]["lanes"]) == ["ampc", "lmpc", "nmpc"]
    page.click("#replay-exit")
    # a broken record: one clear message naming its field, once
    record = json.loads(body)["ampc"]
    record["q"] = record["q"][:-2]
    path.write_text(json.dumps(record))
    page.set_input_files("#replay-file", str(path))
    assert wait_until(lab, lambda: "Not loaded" in page.inner_text("#replay-msg"), timeout_s=15)
    msg = page.inner_text("#replay-msg")
    assert "q" in msg and "schema: schema:" not in msg, msg
    assert msg.count("Not loaded") == 1
    lab.tab("export")
    page.uncheck("#export-compare")
    lab.watch.errors[:] = [e for e in lab.watch.errors if "422" not in e]  # that refusal


def test_numbers_show_no_minus_zero_no_mixed_prefixes_and_250_not_249_999(lab):
    """issue 11, defect 16."""
    page = lab.page
    lab.tab("controls")
    page.click("#preset-standard")
    lab.scope.wait_for(lambda s: s["t"] > 1.0 and s["metrics"], timeout=10)
    cfg = lab.scope.config()["mpc"]
    assert abs(cfg["mv_max_deg_s"][0] - 250) < 0.01  # (the URDF gives 249.9987 deg/s)
    page.wait_for_timeout(600)
    shown = [page.input_value(f"#mpc-mv_max_deg_s-{i}") for i in range(6)]
    assert shown == ["250", "250", "250", "320", "320", "420"], shown
    lab.tab("equations")
    page.wait_for_timeout(1500)  # the cost plot draws its axis
    assert "250" in page.inner_text("#bounds-text") and "249.99" not in page.inner_text(
        "#bounds-text"
    )
    text = page.inner_text("body")
    assert not re.search(r"[-−]0\.0+(?![0-9]*[1-9])", text), re.findall(r".{20}[-−]0\.0+.{5}", text)
    assert "249.99" not in text
    # the cost plot's axis: powers of ten only (no "100n" beside "10f")
    drawn = page.evaluate("() => window.__canvasTexts('#plot-cost', 'right')")
    ticks = [t for t in drawn if re.search(r"[0-9⁰¹²³⁴⁵⁶⁷⁸⁹]", t) and t != "t [s]"]
    assert ticks, "the cost plot drew no tick label"
    assert all(re.fullmatch(r"10[⁻]?[⁰¹²³⁴⁵⁶⁷⁸⁹]+", t) for t in ticks), ticks
    for plot in ("plot-position", "plot-orientation", "plot-speed", "plot-solve"):
        labels = page.evaluate(f"() => window.__canvasTexts('#{plot}')")
        assert labels, plot
        assert not [t for t in labels if re.fullmatch(r"[-−]0(\.0+)?", t)], (plot, labels)
        assert not [t for t in labels if re.search(r"\d[munpfkµ]$", t)], (plot, labels)
    lab.tab("controls")


def test_the_plots_labels_of_bounds_and_limits_do_not_overlap(lab):
    """The joint-speed plot wrote "q1,2,3 limit 250" over "q4,5 limit 320" (both at the
    plot's top edge)."""
    lab.tab("controls")
    lab.page.wait_for_timeout(500)
    for plot in ("plot-position", "plot-orientation", "plot-speed", "plot-solve"):
        labels = lab.page.evaluate(f"() => window.__canvasLabels('#{plot}')")
        labels = [b for b in labels if b["text"].strip()]
        for i, a in enumerate(labels):
            for b in labels[i + 1 :]:
                w = min(a["x"] + a["w"], b["x"] + b["w"]) - max(a["x"], b["x"])
                h = min(a["y"] + a["h"], b["y"] + b["h"]) - max(a["y"], b["y"])
                assert w <= 0 or h <= 0, (plot, a, b)


def test_durations_are_said_without_60_s_or_60_min(lab):
    """The teacher's list showed an idle time of "1 min 60 s" (lab.js fmtDuration, the one
    formatter of both pages)."""
    said = lab.page.evaluate(
        """async () => {
          const m = await import('/static/lab.js');
          return [59.4, 59.6, 119.6, 3599.6, 7199.9, 7170].map((s) => [s, m.fmtDuration(s)]);
        }"""
    )
    for seconds, text in said:
        assert not re.search(r"(min|h) 60 (s|min)\b", text), (seconds, text)
        parts = dict((unit, int(v)) for v, unit in re.findall(r"(\d+) (h|min|s)", text))
        total = parts.get("h", 0) * 3600 + parts.get("min", 0) * 60 + parts.get("s", 0)
        assert abs(total - seconds) <= 30 if "h" in parts else abs(total - seconds) <= 0.5, (
            seconds,
            text,
        )


def test_controller_weight_and_rate_reading_change_through_the_page(lab):
    page = lab.page
    lab.tab("controls")
    page.select_option("#controller", "nmpc")
    # (long on a fresh machine: the first NMPC compiles its C function)
    s = lab.scope.wait_for(lambda s: s["controller"] == "nmpc", timeout=240)
    assert s["controller"] == "nmpc"
    weight = page.locator("#mpc-output_weights-0")
    weight.fill("77")
    weight.press("Tab")
    assert wait_until(lab, lambda: lab.scope.config()["mpc"]["output_weights"][0] == 77)
    open_group(lab, "Limits")
    page.select_option("#rate_bound_reading", "per_s2")
    page.wait_for_function(
        "() => document.getElementById('rate-unit').textContent.includes('deg/s²')", timeout=10000
    )
    assert lab.scope.config()["mpc"]["rate_bound_reading"] == "per_s2"
    page.select_option("#rate_bound_reading", "per_interval")
    page.select_option("#controller", "ampc")
    lab.scope.wait_for(lambda s: s["controller"] == "ampc", timeout=30)


def test_export_downloads_a_report_that_opens_offline(lab, browser):
    page = lab.page
    lab.tab("export")
    with page.expect_download(timeout=60000) as info:
        page.click("#export-html")
    download = info.value
    assert download.suggested_filename.endswith(".html")
    OUTPUT.mkdir(exist_ok=True)
    path = OUTPUT / "browser-report.html"
    download.save_as(str(path))
    context = browser.new_context()
    try:
        report = context.new_page()
        errors = []
        report.on("pageerror", lambda e: errors.append(str(e)))
        report.route(
            "**/*", lambda r: r.abort() if not r.request.url.startswith("file:") else r.continue_()
        )
        report.goto(path.as_uri())
        report.wait_for_selector(".plotly-graph-div .main-svg", timeout=60000)
        assert report.title().startswith("MPC Lab")
        assert report.locator(".plotly-graph-div").count() >= 3
        assert errors == []
    finally:
        context.close()
    lab.tab("controls")


def test_no_console_errors_in_the_whole_session(lab):
    # Chromium logs each refused request ("Failed to load resource: ... 422"): the only
    # ones allowed are those the tests above caused (the server's refusal of min > max)
    errors = [e for e in lab.watch.errors if "status of 422" not in e]
    assert errors == [], errors
    assert sum("status of 422" in e for e in lab.watch.errors) <= 3, lab.watch.errors
    assert lab.watch.external == [], lab.watch.external


# ----------------------------------------------------------------------------- behind
def test_behind_real_time_is_said_in_the_header_with_its_cause(browser, tmp_path_factory):
    """issue 11, defect 3: NMPC through IPOPT ran ~6x slower than real time while the header
    said "running, real time". (IPOPT is refused live unless MPCLAB_ALLOW_SLOW_LIVE=1.)"""
    env = {"MPCLAB_ALLOW_SLOW_LIVE": "1"}
    with running_server(tmp_path_factory.mktemp("slow-live"), env, viser=False) as server:
        watch, context = open_page(browser, server, 1440, 900)
        try:
            page = watch.page
            sid = watch.stats()["sessionId"]
            scope = Scope(server, f"/api/sessions/{sid}", {"id": sid})
            page.select_option("#mode", "nmpc")
            scope.wait_for(lambda s: s["controller"] == "nmpc" and s["mode"] == "nmpc", timeout=120)
            assert re.search(r"real time", page.inner_text("#st-rt"))
            page.select_option("#nmpc_method", "ipopt")
            assert wait_until(
                page,
                lambda: "behind real time" in page.inner_text("#st-rt"),
                timeout_s=30,
            ), page.inner_text("#st-rt")
            # the pace window fills with IPOPT's steps: until then it may blame the server
            s = scope.wait_for(lambda s: "deadline" in s["realtime"]["cause"], timeout=30)
            assert scope.config()["mpc"]["nmpc_method"] == "ipopt"
            assert s["realtime"]["behind"] is True and s["realtime"]["factor"] < 0.95, s["realtime"]
            assert "deadline" in s["realtime"]["cause"], s["realtime"]
            assert wait_until(page, lambda: "deadline" in page.inner_text("#st-rt"), timeout_s=10)
            # the factor moves while IPOPT runs (0.83 then 0.64 seconds later on a busy
            # machine): the chip is compared with the server's readings just before and after
            before = scope.state()["realtime"]["factor"]
            chip = page.inner_text("#st-rt")
            after = scope.state()["realtime"]["factor"]
            m = re.search(r"behind real time \([x×](0\.\d\d)\)", chip)
            assert m, chip
            assert "deadline" in chip, chip
            shown = float(m.group(1))
            assert min(before, after) - 0.15 <= shown <= max(before, after) + 0.15, (
                shown,
                before,
                after,
            )
            assert s["loop"]["deadline_misses"] > 0
            watch.screenshot("browser-behind-real-time")
            page.select_option("#nmpc_method", "rti")
            scope.wait_for(lambda s: not s["realtime"]["behind"], timeout=20)
        finally:
            context.close()
