"""One screen (issue 11): at 1440x900 and 1920x1080 the 3D view, the position, orientation
and joint-speed plots and the move's metric cards are all on the first screen, nothing
covers the 3D view, the header is one row; a projector (1280x720) and a narrow window keep
a layout that works. One page in real headless Chromium, resized between the sizes; the
pictures go to docs/ (docs/screenshot-1440x900.png, docs/screenshot-1920x1080.png).
"""

from __future__ import annotations

import numpy as np
import pytest
from browser_kit import (
    DOCS,
    OVERLAPS_JS,
    box_inside,
    image,
    open_lab,
    view_box,
    view_png,
    viser_frame,
    viser_overlays,
    wait_until,
    wait_view,
)
from helpers import screenshot_on_failure

pytestmark = [pytest.mark.browser, pytest.mark.timeout(300)]

ONE_SCREEN = [(1440, 900), (1920, 1080)]
ON_SCREEN = ("#viser", "#plot-position", "#plot-orientation", "#plot-speed", "#metrics")


@pytest.fixture(scope="module")
def page_lab(browser, live_server):
    lab = open_lab(browser, live_server, width=1440, height=900)
    sid = lab.stats()["sessionId"]
    wait_view(lab)
    try:
        yield lab
    finally:
        lab.close()
        live_server.client.delete(f"/api/sessions/{sid}")


@pytest.fixture
def lab(request, page_lab):
    with screenshot_on_failure(request, page_lab.watch.screenshot):
        yield page_lab


@pytest.fixture(scope="module", params=ONE_SCREEN, ids=lambda s: f"{s[0]}x{s[1]}")
def size(request, page_lab):
    """Each one-screen size in turn (the tests that take it run at one size, then the
    other: one resize each)."""
    at_size(page_lab, *request.param)
    return request.param


def at_size(lab, width: int, height: int) -> None:
    page = lab.page
    if page.viewport_size != {"width": width, "height": height}:
        page.set_viewport_size({"width": width, "height": height})
        page.wait_for_timeout(1200)  # the plots and the 3D view take the new size
    assert page.evaluate("() => [innerWidth, innerHeight]") == [width, height]


def boxes(page, selectors) -> dict:
    return {s: page.locator(s).bounding_box() for s in selectors}


def test_the_3d_view_the_three_plots_and_the_cards_fit_one_screen(lab, size):
    w, h = size
    at_size(lab, w, h)
    page = lab.page
    assert page.evaluate("() => window.scrollY") == 0
    doc = page.evaluate(
        "() => [document.documentElement.scrollWidth, document.documentElement.scrollHeight]"
    )
    assert doc[0] <= w and doc[1] <= h, doc  # nothing to scroll to
    found = boxes(page, ON_SCREEN)
    for sel, box in found.items():
        assert box and box["width"] > 0 and box["height"] > 0, (sel, box)
        assert box_inside(box, w, h), (sel, box)
    # big enough to read: the 3D view a good part of the screen, plots of real height
    view = found["#viser"]
    assert view["width"] >= 0.28 * w and view["height"] >= 0.5 * h, view
    for sel in ("#plot-position", "#plot-orientation", "#plot-speed"):
        assert found[sel]["height"] >= 0.12 * h and found[sel]["width"] >= 0.25 * w, (
            sel,
            found[sel],
        )
        canvas = page.locator(f"{sel} canvas").first.bounding_box()
        assert canvas and box_inside(
            {**canvas, "x": canvas["x"] - found[sel]["x"], "y": canvas["y"] - found[sel]["y"]},
            found[sel]["width"],
            found[sel]["height"],
            tol=1.5,
        ), (sel, canvas, found[sel])
    # every metric card whole on the screen, none cut inside its section
    cards = page.eval_on_selector_all(  # (in one go: the cards are redrawn 4 times a second)
        "#cards .card",
        "cs => cs.map(c => { const r = c.getBoundingClientRect();"
        " return {x: r.x, y: r.y, width: r.width, height: r.height}; })",
    )
    assert len(cards) == 8  # x y z roll pitch yaw, orientation, solve time
    metrics = found["#metrics"]
    for i, card in enumerate(cards):
        assert box_inside(card, w, h), (i, card)
        assert card["y"] + card["height"] <= metrics["y"] + metrics["height"] + 0.5, (i, card)
    clipped = page.eval_on_selector_all(
        "#cards .card", "cs => cs.filter(c => c.scrollHeight > c.clientHeight + 1).length"
    )
    assert clipped == 0


def test_nothing_on_the_page_covers_the_3d_view(lab, size):
    at_size(lab, *size)
    over = lab.page.evaluate(OVERLAPS_JS, "#viser")
    assert over == [], over
    # (the check sees a box put over the view: a probe in the view's middle)
    lab.page.evaluate(
        """() => {
          const v = document.getElementById('viser').getBoundingClientRect();
          const d = document.createElement('div');
          d.id = 'probe';
          Object.assign(d.style, {position: 'fixed', left: `${v.x + v.width / 2}px`,
            top: `${v.y + v.height / 2}px`, width: '20px', height: '20px'});
          document.body.appendChild(d);
        }"""
    )
    probe = lab.page.evaluate(OVERLAPS_JS, "#viser")
    lab.page.evaluate("() => document.getElementById('probe').remove()")
    assert [p for p in probe if p.startswith("div#probe")], probe


#: viser's own UI in its page: the control panel (the floating window of a wide iframe, the
#: bottom sheet of a narrow one, both Mantine Papers in #root), the notifications, the canvas
VISER_OWN_UI_JS = """() => {
  const shown = (e) => e.getClientRects().length > 0 && getComputedStyle(e).visibility !== 'hidden';
  const panel = [...document.querySelectorAll('#root .mantine-Paper-root')];
  const notices = [...document.querySelectorAll('.mantine-Notifications-notification')];
  const c = document.querySelector('canvas[data-engine]').getBoundingClientRect();
  return {panel: panel.length, panelShown: panel.filter(shown).length,
          floating: document.querySelectorAll('[data-floating-window]').length,
          notices: notices.map((n) => n.textContent.slice(0, 40)),
          noticesShown: notices.filter(shown).length,
          canvas: [c.x, c.y, c.width, c.height], frame: [innerWidth, innerHeight]};
}"""


def test_viser_s_own_panel_and_notices_do_not_cover_the_3d_view(lab, size):
    """issue 11: "Viser's own panel (Dev Settings, Scene tree) sits over the 3D view", and
    its "Software WebGL rendering detected" notice. The guard's stylesheet in viser's page
    (mpclab.app.viser_guard.EMBED_STYLE) leaves only the canvas: viser's panel and notice
    are still there (so this sees them) but not drawn."""
    at_size(lab, *size)
    over = viser_overlays(lab.page)
    assert over == [], [(o["text"], round(o["w"]), round(o["h"])) for o in over]
    ui = viser_frame(lab.page).evaluate(VISER_OWN_UI_JS)
    # 1440x900: a narrow iframe, the bottom sheet; 1920x1080: the floating panel
    assert ui["panel"] >= 1 and ui["panelShown"] == 0, ui
    assert (ui["floating"] >= 1) == (ui["frame"][0] > 576), ui  # viser's breakpoint: 36em
    assert any("Software WebGL" in n for n in ui["notices"]), ui  # (the tests' software GL)
    assert ui["noticesShown"] == 0, ui
    assert ui["canvas"] == [0, 0, *ui["frame"]], ui  # the canvas fills the frame


def test_a_notice_that_the_3d_view_cannot_work_is_still_shown(lab):
    """The two notices that say viser's view cannot work at all (no WebGL, a client of
    another version) stay: then there is no canvas to cover and nothing else says why the
    view is empty. (Probes with Mantine's notification class in viser's real page.)"""
    shown = viser_frame(lab.page).evaluate(
        """() => {
          const root = document.querySelector('.mantine-Notifications-root');
          const out = {};
          for (const id of ['webgl-unavailable', 'version-mismatch', 'mpclab-probe']) {
            const n = document.createElement('div');
            n.id = id;
            n.className = 'mantine-Notifications-notification';
            n.textContent = id;
            root.appendChild(n);
            out[id] = n.getClientRects().length > 0;
            n.remove();
          }
          return out;
        }"""
    )
    assert shown == {"webgl-unavailable": True, "version-mismatch": True, "mpclab-probe": False}


def test_a_drag_where_viser_s_panel_was_turns_the_camera(lab):
    """With viser's panel not drawn, a drag on the view's lower right (where its bottom
    sheet sat in a narrow iframe) reaches the canvas and turns the camera: the client sends
    camera updates and the picture changes. A fresh 3D client restores the camera."""
    at_size(lab, 1440, 900)
    page = lab.page
    box = view_box(page)
    before_png = view_png(page)
    sent = lab.wire.sent.get("ViewerCameraMessage", 0)
    x, y = box["x"] + 0.75 * box["width"], box["y"] + 0.8 * box["height"]
    page.mouse.move(x, y)
    page.mouse.down()
    for i in range(10):
        page.mouse.move(x - 12 * (i + 1), y - 3 * (i + 1))
        page.wait_for_timeout(50)
    page.mouse.up()
    assert wait_until(lab, lambda: lab.wire.sent.get("ViewerCameraMessage", 0) > sent, 10)
    page.wait_for_timeout(800)  # a few frames in software GL
    a, b = (np.asarray(image(png), int) for png in (before_png, view_png(page)))
    changed = float((np.abs(a - b).max(axis=-1) > 40).mean())
    assert changed > 0.02, changed  # the arm and the grid seen from elsewhere
    # "Reset view": a fresh 3D client, at the initial camera: the first picture again
    lab.wire.nodes.clear()  # (wait for the fresh client's scene)
    page.click("#btn-view-reset")
    wait_view(lab)
    page.wait_for_timeout(800)
    c = np.asarray(image(view_png(page)), int)
    back = float((np.abs(a - c).max(axis=-1) > 40).mean())
    assert back < 0.5 * changed, (back, changed)


def test_the_header_is_one_row(lab, size):
    w, _ = size
    at_size(lab, *size)
    page = lab.page
    bar = page.locator("#topbar").bounding_box()
    font = page.evaluate("() => parseFloat(getComputedStyle(document.body).fontSize)")
    assert bar["height"] < 2 * 1.6 * font, (bar, font)  # below two lines of text
    items = page.eval_on_selector_all(
        "#topbar > *",
        """es => es.filter(e => getComputedStyle(e).display !== 'none' && e.offsetWidth > 0)
                 .map(e => { const r = e.getBoundingClientRect();
                   return {id: e.id || e.tagName, top: r.top, bottom: r.bottom, left: r.left,
                           right: r.right, text: e.textContent.trim().slice(0, 30)}; })""",
    )
    assert len(items) >= 6, items
    middles = [(i["top"] + i["bottom"]) / 2 for i in items if not i["id"].startswith("SPAN")]
    assert max(middles) - min(middles) < 6, items  # one row
    for i in items:  # none pushed out of the bar (it hides what overflows)
        assert i["left"] >= bar["x"] - 0.5 and i["right"] <= bar["x"] + bar["width"] + 0.5, i
        assert i["right"] <= w + 0.5, i


def test_dropdown_labels_are_not_cut(lab, size):
    """issue 11: "AMPC (adaptive, Jacobia..." was cut."""
    at_size(lab, *size)
    lab.page.click('#tabs [data-tab="controls"]')
    cut = lab.page.evaluate(
        """() => {
          const canvas = document.createElement('canvas').getContext('2d');
          const out = [];
          for (const s of document.querySelectorAll('#panel select')) {
            if (!s.offsetWidth) continue;  // in a closed group
            const cs = getComputedStyle(s);
            canvas.font = `${cs.fontWeight} ${cs.fontSize} ${cs.fontFamily}`;
            const pad = parseFloat(cs.paddingLeft) + parseFloat(cs.paddingRight);
            const room = s.clientWidth - pad - 18;  // the arrow
            for (const o of s.options) {
              if (o.hidden) continue;
              const need = canvas.measureText(o.text).width;
              if (need > room) out.push(`${s.id}: "${o.text}" ${need | 0} px of ${room | 0}`);
            }
          }
          return out;
        }"""
    )
    assert cut == [], cut


def test_a_screenshot_at_each_size_for_the_docs(lab, size):
    w, h = size
    at_size(lab, w, h)
    page = lab.page
    scope = lab.scope()
    # a fresh move, so that the plots and the cards have something to show
    scope.post("/target", {"x": 0.45, "y": -0.1, "z": 0.4, "roll": 180, "pitch": 0, "yaw": 90})
    assert wait_until(lab, lambda: scope.state()["t"] - scope.state()["move_start_s"] > 2.5, 15)
    DOCS.mkdir(exist_ok=True)
    page.screenshot(path=str(DOCS / f"screenshot-{w}x{h}.png"))


@pytest.mark.parametrize("size", [(1280, 720), (900, 700)], ids=lambda s: f"{s[0]}x{s[1]}")
def test_a_projector_and_a_narrow_window_keep_a_layout_that_works(lab, size):
    """1280x720: still one screen; narrower than 1100 px: one column that scrolls, each part
    whole and reachable, nothing over the 3D view."""
    w, h = size
    at_size(lab, w, h)
    page = lab.page
    assert page.evaluate(OVERLAPS_JS, "#viser") == []
    one_screen = page.evaluate("() => document.documentElement.scrollHeight") <= h
    if w >= 1100:
        assert one_screen, "a 1280x720 projector lost the one-screen layout"
    for sel in ON_SCREEN:
        page.locator(sel).scroll_into_view_if_needed()
        box = page.locator(sel).bounding_box()
        assert box["width"] >= min(300, 0.25 * w) and box["height"] >= 60, (sel, box)
        assert box["x"] >= -0.5 and box["x"] + box["width"] <= w + 0.5, (sel, box)
    page.evaluate("() => window.scrollTo(0, 0)")
