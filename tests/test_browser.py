"""The dashboard in a real headless Chromium (software WebGL), clicked and dragged as a
person would. One page per module (the 3D view takes seconds to start in software): the
tests run in order on it. A failing test leaves a screenshot in test-output/.
"""

from __future__ import annotations

import io
import json
import math
import time

import pytest
from helpers import GIZMO_HOME, OUTPUT
from mpclab.app.scene import CAMERA_FOV_DEG, CAMERA_LOOK_AT, CAMERA_POSITION, GIZMO_SCALE

pytestmark = [pytest.mark.browser, pytest.mark.timeout(400)]


def _wait_viewer(server, timeout=90.0) -> dict:
    return server.wait_for(lambda s: s["viewers"] >= 1, timeout=timeout, period=0.5)


def test_page_loads_with_its_controls_and_no_errors(shot_on_failure, live_server):
    page = shot_on_failure.page
    assert page.title().startswith("MPC Lab")
    for selector in (
        "#viser",
        "#controller",
        "#btn-pause",
        "#btn-compare",
        "#export-html",
        "#plot-position",
        "#plot-speeds",
        "#plot-cost",
        "#plot-solve",
        "#cards",
    ):
        assert page.locator(selector).count() == 1, selector
    # units in the labels
    text = page.locator("#panel").inner_text()
    for label in ("x [m]", "roll [deg]", "MV limit, joint speed [deg/s]", "[deg/s per control"):
        assert label in text, label
    assert shot_on_failure.errors == []
    assert shot_on_failure.external == []  # nothing asked of another host (offline)


def test_3d_view_connects_and_draws(shot_on_failure, live_server):
    from PIL import Image

    s = _wait_viewer(live_server)
    assert s["viewers"] >= 1, "the Viser client in the page never connected"
    page = shot_on_failure.page
    frame = page.frame_locator("#viser")
    frame.locator("canvas").first.wait_for(timeout=60000)
    time.sleep(2.0)  # a few frames in software GL
    box = page.locator("#viser").bounding_box()
    png = page.screenshot(clip=box, timeout=90000)
    OUTPUT.mkdir(exist_ok=True)
    (OUTPUT / "browser-3d-view.png").write_bytes(png)
    img = Image.open(io.BytesIO(png)).convert("RGB").resize((200, 125))
    colours = len(img.getcolors(maxcolors=1 << 16) or range(1 << 16))
    assert colours > 200, f"the 3D view looks empty ({colours} colours)"
    assert any("Connected" in text for _, text in shot_on_failure.console)


def test_dragging_the_gizmo_moves_the_target_and_the_arm_follows(shot_on_failure, live_server):
    page = shot_on_failure.page
    _wait_viewer(live_server)
    s0 = live_server.state()
    home = [GIZMO_HOME[k] for k in ("x", "y", "z")]
    assert all(abs(a - b) < 1e-9 for a, b in zip(s0["target"][:3], home, strict=True))
    box = page.locator("#viser").bounding_box()
    cx, cy = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
    # where the x arrow is: perspective projection of the gizmo at the look-at point
    distance = math.dist(CAMERA_POSITION, CAMERA_LOOK_AT)
    px_per_m = box["height"] / (2 * distance * math.tan(math.radians(CAMERA_FOV_DEG) / 2))
    start = 0.8 * GIZMO_SCALE * px_per_m  # on the arrow, near its head
    page.mouse.move(cx + start, cy)
    time.sleep(0.3)
    page.mouse.down()
    time.sleep(0.2)
    for i in range(20):
        page.mouse.move(cx + start + 5 * (i + 1), cy)
        time.sleep(0.05)
    page.mouse.up()
    s1 = live_server.wait_for(lambda s: s["target"][0] > home[0] + 0.03, timeout=10)
    dx = s1["target"][0] - home[0]
    assert dx > 0.05, f"target x moved by {dx:.3f} m for a 100 px drag along the x arrow"
    assert abs(s1["target"][1] - home[1]) < 2e-3 and abs(s1["target"][2] - home[2]) < 2e-3
    # the arm follows: tool0 x gets most of the way there
    s2 = live_server.wait_for(lambda s: s["y"][0] > home[0] + 0.7 * dx, timeout=15)
    assert s2["y"][0] > home[0] + 0.7 * dx, (s2["y"], s1["target"])
    shot_on_failure.screenshot("browser-after-drag")


def test_target_fields_set_the_target(shot_on_failure, live_server):
    page = shot_on_failure.page
    for name, value in (
        ("x_m", "0.45"),
        ("y_m", "-0.10"),
        ("z_m", "0.40"),
        ("roll_deg", "180"),
        ("pitch_deg", "0"),
        ("yaw_deg", "90"),
    ):
        page.fill(f"#target-{name}", value)
    page.click("#btn-target")
    s = live_server.wait_for(lambda s: abs(s["target"][1] + 0.10) < 1e-9, timeout=10)
    assert s["target_deg"] == pytest.approx([0.45, -0.10, 0.40, 180, 0, 90], abs=1e-9)
    # out of the soft bounds: refused, said on the page, nothing changed
    page.fill("#target-x_m", "0.9")
    page.click("#btn-target")
    page.wait_for_function(
        "() => document.getElementById('messages').textContent.includes('soft output bounds')",
        timeout=10000,
    )
    assert live_server.state()["target"][0] == pytest.approx(0.45)


def test_controller_and_weight_changed_through_the_page(shot_on_failure, live_server):
    page = shot_on_failure.page
    page.select_option("#controller", "nmpc")
    # (long: on a fresh machine the first NMPC compiles its C function)
    s = live_server.wait_for(lambda s: s["controller"] == "nmpc", timeout=240)
    assert s["controller"] == "nmpc"
    weight = page.locator("#mpc-output_weights-0")
    weight.fill("77")
    weight.press("Tab")  # commit: the change event
    deadline = time.monotonic() + 10
    while live_server.config()["mpc"]["output_weights"][0] != 77 and time.monotonic() < deadline:
        time.sleep(0.2)
    assert live_server.config()["mpc"]["output_weights"][0] == 77
    page.select_option("#rate_bound_reading", "per_s2")
    page.wait_for_function(
        "() => document.getElementById('rate-unit').textContent.includes('deg/s²')", timeout=10000
    )
    assert live_server.config()["mpc"]["rate_bound_reading"] == "per_s2"
    page.select_option("#rate_bound_reading", "per_interval")


def test_plots_grow_with_extend_traces(shot_on_failure, live_server):
    page = shot_on_failure.page
    page.locator("#plot-position").scroll_into_view_if_needed()
    time.sleep(1.0)

    def length():
        return page.evaluate("() => document.getElementById('plot-position').data[0].x.length")

    s0, n0, w0 = shot_on_failure.stats(), length(), time.monotonic()
    time.sleep(5.0)
    s1, n1, w1 = shot_on_failure.stats(), length(), time.monotonic()
    assert n1 > n0 or n1 >= 200, (n0, n1)  # grows until the rolling window is full
    updates = {k: s1["plotUpdates"][k] - s0["plotUpdates"][k] for k in s1["plotUpdates"]}
    assert updates["plot-position"] >= 2, updates
    assert s1["extendCalls"] - s0["extendCalls"] == sum(updates.values())  # one call each
    rate = updates["plot-position"] / (w1 - w0)
    flushes = s1["flushes"] - s0["flushes"]
    OUTPUT.mkdir(exist_ok=True)
    (OUTPUT / "browser-plot-rate.json").write_text(
        json.dumps(
            {
                "plot_position_updates_per_s": rate,
                "updates_per_plot": updates,
                "ms_per_update_tick": (s1["extendMs"] - s0["extendMs"]) / max(flushes, 1),
                "points": n1,
            }
        )
    )
    # 6 channels, the orientation as one rotation angle, the controller time
    assert page.locator("#cards .card").count() == 8
    page.locator("#viser").scroll_into_view_if_needed()


def test_export_downloads_a_report_that_opens(shot_on_failure, live_server, browser):
    page = shot_on_failure.page
    with page.expect_download(timeout=60000) as info:
        page.click("#export-html")
    download = info.value
    assert download.suggested_filename.endswith(".html")
    path = OUTPUT / "browser-report.html"
    OUTPUT.mkdir(exist_ok=True)
    download.save_as(str(path))
    report = browser.new_page()
    errors = []
    report.on("pageerror", lambda e: errors.append(str(e)))
    report.route(
        "**/*", lambda r: r.abort() if not r.request.url.startswith("file:") else r.continue_()
    )  # offline: everything it needs is inside
    report.goto(path.as_uri())
    report.wait_for_selector(".plotly-graph-div .main-svg", timeout=60000)
    assert report.title() == "MPC Lab run"
    assert report.locator(".plotly-graph-div").count() >= 3
    assert errors == []
    report.close()


def test_no_console_errors_in_the_whole_session(dashboard):
    # Chromium logs every 4xx answer as "Failed to load resource"; the only ones allowed
    # are the 422s of the out-of-bounds target that test_target_fields_set_the_target sends
    expected = "Failed to load resource: the server responded with a status of 422"
    errors = [e for e in dashboard.errors if expected not in e]
    assert errors == [], errors
    assert sum(expected in e for e in dashboard.errors) <= 1
    assert dashboard.external == [], dashboard.external
