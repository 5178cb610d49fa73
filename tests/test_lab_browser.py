"""Every tab on ``/`` is its own lab, in 3D (issue 10), in a real headless Chromium: two
browser contexts (two students), a follower of one, the teacher's view, a race.

What each tab's 3D client holds is read off its own WebSocket to the Viser port
(browser_kit.ViserWire); what it shows, off screenshots of its #viser iframe. The tests
run in order on the same contexts (the 3D view takes seconds to start in software GL);
a failing test leaves screenshots in test-output/.
"""

from __future__ import annotations

import math
import re
import socket
import zipfile

import numpy as np
import pytest
from browser_kit import (
    DOCS,
    drag,
    gizmo_x_arrow,
    image,
    open_lab,
    save,
    view_box,
    view_png,
    viser_overlays,
    wait_until,
    wait_view,
)
from helpers import GIZMO_HOME, OUTPUT, close, screenshot_on_failure
from mpclab.app.scene import (
    CAMERA_FOV_DEG,
    CAMERA_LOOK_AT,
    CAMERA_POSITION,
    CAMERA_UP,
    LANE_COLOURS,
)
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

pytestmark = [pytest.mark.browser, pytest.mark.timeout(300)]

KEYS = ("x", "y", "z", "roll", "pitch", "yaw")
#: two targets far apart on screen (m, deg): A up and to the left, B down and to the right
TARGET_A = {"x": 0.30, "y": -0.20, "z": 0.55, "roll": 180.0, "pitch": 0.0, "yaw": 0.0}
TARGET_B = {"x": 0.45, "y": 0.20, "z": 0.25, "roll": 180.0, "pitch": 0.0, "yaw": 90.0}
DRAG_PX = 40  # along the x arrow: about 0.1 m at the look-at point


def pose_si(t: dict) -> list[float]:
    return [t["x"], t["y"], t["z"], *(math.radians(t[k]) for k in ("roll", "pitch", "yaw"))]


def settled(state: dict, target_si, tol_m: float = 2e-3) -> bool:
    return (
        math.dist(state["y"][:3], target_si[:3]) < tol_m
        and state["t"] - state["move_start_s"] > 0.5
    )


class Class:
    """The module's browser contexts: students A and B, later a follower and the teacher."""

    def __init__(self, browser, server):
        self.browser, self.server = browser, server
        self.labs = {}

    def open(self, name: str, path: str = "/", **kw):
        self.labs[name] = open_lab(self.browser, self.server, path, **kw)
        return self.labs[name]

    def screenshots(self, prefix: str) -> None:
        for name, lab in self.labs.items():
            lab.watch.screenshot(f"{prefix}-{name}")


@pytest.fixture(scope="module")
def room(browser, live_server):
    c = Class(browser, live_server)
    c.open("a")
    c.open("b")
    sessions = [c.labs[n].stats()["sessionId"] for n in ("a", "b")]
    try:
        yield c
    finally:
        for lab in c.labs.values():
            lab.close()
        for sid in sessions:
            live_server.client.delete(f"/api/sessions/{sid}")


@pytest.fixture
def cls(request, room):
    with screenshot_on_failure(request, room.screenshots):
        yield room


def scope(cls, name):
    return cls.labs[name].scope(cls.server)


# ----------------------------------------------------------------------------- geometry
def project(box: dict, point) -> tuple[float, float]:
    """Image coordinates (px, in the #viser screenshot) of a world point [m] under the
    fixed initial camera (app.scene's constants; a vertical field of view)."""
    c, look, up = (np.asarray(v, float) for v in (CAMERA_POSITION, CAMERA_LOOK_AT, CAMERA_UP))
    f = (look - c) / np.linalg.norm(look - c)
    r = np.cross(f, up)
    r /= np.linalg.norm(r)
    u = np.cross(r, f)
    d = np.asarray(point, float) - c
    scale = box["height"] / (2 * math.tan(math.radians(CAMERA_FOV_DEG) / 2))
    return box["width"] / 2 + scale * d @ r / (d @ f), box["height"] / 2 - scale * d @ u / (d @ f)


def arm_region(box: dict) -> tuple[slice, slice]:
    """The part of the view where an IRB120 on the origin can be (x -0.2..0.6 m, z 0..0.8 m
    in the plane y = 0): rows, columns of the screenshot."""
    (x0, y0), (x1, y1) = project(box, (-0.2, 0.0, 0.8)), project(box, (0.6, 0.0, 0.0))
    rows = slice(max(0, int(y0)), min(int(box["height"]), int(y1)))
    cols = slice(max(0, int(x0)), min(int(box["width"]), int(x1)))
    return rows, cols


def overlay_mask(shape, *boxes_lists) -> np.ndarray:
    """True where viser's own UI (panel, notifications) covers the canvas: not the scene."""
    mask = np.zeros(shape[:2], bool)
    for boxes in boxes_lists:
        for b in boxes:
            mask[
                max(0, int(b["y"]) - 1) : int(b["y"] + b["h"]) + 2,
                max(0, int(b["x"]) - 1) : int(b["x"] + b["w"]) + 2,
            ] = True
    return mask


def changed_fraction(a, b, region, mask) -> float:
    """The fraction of the region's unmasked pixels whose colour differs (any channel by
    more than 40 of 255)."""
    da = np.asarray(a, int)[region]
    db = np.asarray(b, int)[region]
    keep = ~mask[region]
    diff = np.abs(da - db).max(axis=-1) > 40
    return float((diff & keep).sum() / max(keep.sum(), 1))


# ----------------------------------------------------------------------------- sessions
def test_each_tab_gets_its_own_session_and_3d_scene(cls):
    a, b = cls.labs["a"], cls.labs["b"]
    sa, sb = a.stats(), b.stats()
    assert sa["sessionId"] and sb["sessionId"] and sa["sessionId"] != sb["sessionId"]
    assert sa["role"] == sb["role"] == "leader"
    for lab in (a, b):
        assert lab.page.inner_text("#role").strip() == "your lab"
    for lab, s in ((a, sa), (b, sb)):
        wait_view(lab)
        lab.rest()  # (the next tab's 3D view starts faster)
        # the 3D client connected bound to its own session, and draws one arm with a gizmo
        assert any(f"session={s['sessionId']}" in u for u in lab.wire.urls), lab.wire.urls
        assert lab.wire.arms() == {"ampc"}, lab.wire.arms()
        assert lab.wire.gizmo() is not None and lab.wire.gizmo().type == "TransformControlsMessage"
        assert any("Connected" in text for _, text in lab.watch.console)
    info = cls.server.get(f"/api/sessions/{sa['sessionId']}").json()
    assert info["role"] == "leader" and info["follow_token"] != sa["sessionId"]
    # B pauses its lab: A runs on
    b.page.click("#btn-pause")
    assert scope(cls, "b").wait_for(lambda s: s["paused"], timeout=5)["paused"] is True
    assert scope(cls, "a").state()["paused"] is False
    b.page.wait_for_function("() => document.getElementById('btn-pause').textContent === 'Resume'")
    b.page.click("#btn-pause")
    assert scope(cls, "b").wait_for(lambda s: not s["paused"], timeout=5)["paused"] is False


def test_different_targets_move_each_tabs_own_arm(cls):
    a, b = cls.labs["a"], cls.labs["b"]
    sa, sb = scope(cls, "a"), scope(cls, "b")
    a.wake()
    b.wake()
    # A through its page's target fields, B through the API with B's session id
    for k in KEYS:
        a.page.fill(f"#target-{k}", str(TARGET_A[k]))
    a.page.click("#btn-target")
    sb.post("/target", TARGET_B).raise_for_status()
    ta, tb = pose_si(TARGET_A), pose_si(TARGET_B)
    state_a = sa.wait_for(lambda s: settled(s, ta), timeout=20)
    state_b = sb.wait_for(lambda s: settled(s, tb), timeout=20)
    assert close(state_a["target"], ta, 1e-9), state_a["target"]
    assert close(state_b["target"], tb, 1e-9), state_b["target"]
    assert settled(state_a, ta) and settled(state_b, tb), (state_a["y"], state_b["y"])
    # each tab's gizmo went to its own session's target
    for lab, t in ((a, ta), (b, tb)):
        assert wait_until(
            lab, lambda lab=lab, t=t: close(lab.wire.gizmo().position or (9, 9, 9), t[:3], 1e-6)
        )
    a.page.wait_for_timeout(1500)  # the 3D views draw the arms at rest
    box = view_box(a.page)
    assert view_box(b.page) == box  # the same layout: the same camera, pixel for pixel
    png_a1, png_b = view_png(a.page), view_png(b.page)
    a.page.wait_for_timeout(500)
    png_a2 = view_png(a.page)
    save(png_a1, "lab-view-a")
    save(png_b, "lab-view-b")
    ia1, ia2, ib = image(png_a1), image(png_a2), image(png_b)
    mask = overlay_mask(np.asarray(ia1).shape, viser_overlays(a.page), viser_overlays(b.page))
    region = arm_region(box)
    same_tab = changed_fraction(ia1, ia2, region, mask)
    two_tabs = changed_fraction(ia1, ib, region, mask)
    # where the arms are, the two views differ; one view at rest stays the same
    assert two_tabs > 0.03, (two_tabs, same_tab)
    assert two_tabs > 10 * same_tab, (two_tabs, same_tab)
    # the picture for docs/: the two tabs side by side
    left, right = image(a.page.screenshot()), image(b.page.screenshot())
    from PIL import Image

    gap = 12
    both = Image.new(
        "RGB", (left.width + gap + right.width, max(left.height, right.height)), "white"
    )
    both.paste(left, (0, 0))
    both.paste(right, (left.width + gap, 0))
    DOCS.mkdir(exist_ok=True)
    both.save(DOCS / "screenshot-two-tabs.png", optimize=True)
    b.rest()


def test_a_real_gizmo_drag_in_a_moves_a_only_and_its_move_starts_at_the_release(cls):
    a = cls.labs["a"]
    sa, sb = scope(cls, "a"), scope(cls, "b")
    home = pose_si(GIZMO_HOME)
    sa.post("/target", GIZMO_HOME).raise_for_status()
    s0 = sa.wait_for(lambda s: settled(s, home, 1e-3), timeout=20)
    assert settled(s0, home, 1e-3), s0["y"]
    assert wait_until(a, lambda: close(a.wire.gizmo().position or (9, 9, 9), home[:3], 1e-6))
    a.page.wait_for_timeout(800)  # the gizmo drawn in the middle of the view
    b_before = sb.state()["target"]
    sent_before = len(a.wire.sent_updates)
    x, y = gizmo_x_arrow(view_box(a.page))
    while_held = {}

    def held() -> None:  # the gizmo is away from home, the button still down
        a.page.wait_for_timeout(400)  # (updates sent reach the server)
        while_held["updates"] = len(a.wire.sent_updates) - sent_before
        while_held["target"] = sa.state()["target"]

    drag(a.page, x, y, DRAG_PX, held=held)
    t_release = sa.state()["t"]
    s1 = sa.wait_for(lambda s: s["target"][0] > home[0] + 0.03, timeout=10)
    updates = a.wire.sent_updates[sent_before:]
    assert updates, "the 3D client sent no gizmo update: the drag did not catch the arrow"
    # while the gizmo was held away from home, the target stayed (one set-point, at release)
    assert while_held["updates"] > 0, while_held
    assert while_held["target"] == pytest.approx(home, abs=1e-9), while_held
    dx = s1["target"][0] - home[0]
    assert dx > 0.05, f"A's target x moved by {dx:.3f} m for a {DRAG_PX} px drag along the x arrow"
    assert abs(s1["target"][1] - home[1]) < 2e-3 and abs(s1["target"][2] - home[2]) < 2e-3
    assert close(s1["target"][3:], home[3:], 1e-3)
    # the gesture set ONE target, the pose at its release (the last update sent)
    assert close(s1["target"][:3], updates[-1]["position"], 1e-6)
    assert sb.state()["target"] == b_before  # B untouched
    # issue 11, defect 4: the move starts at the drag's end, its step is the drag's distance
    # and the axes never moved have no step (no metrics)
    s2 = sa.wait_for(lambda s: s["metrics"] and s["t"] - s["move_start_s"] > 0.3, timeout=10)
    assert s2["move_start_s"] >= t_release - 0.3, (s2["move_start_s"], t_release)
    ch = s2["metrics"]["channels"]
    assert ch["x"]["step"] == pytest.approx(dx, abs=1.5e-3), (ch["x"]["step"], dx)
    assert ch["x"]["applicable"] is True
    for name in ("y", "z", "roll", "pitch", "yaw"):
        assert ch[name]["applicable"] is False, (name, ch[name])
        assert abs(ch[name]["step"]) < 1e-3, (name, ch[name]["step"])
    a.page.wait_for_timeout(600)  # the page's next state
    sub_x = a.page.inner_text("#cards [data-channel=x] .sub")
    assert sub_x == f"{ch['x']['step'] * 1e3:.1f} mm step", (sub_x, ch["x"]["step"])
    for name in ("y", "z"):
        card = a.page.locator(f"#cards [data-channel={name}]")
        sub = card.locator(".sub").inner_text()
        assert sub == "no step" or abs(float(sub.split()[0])) < 1.0, (name, sub)
        # rise, overshoot, accuracy, settling: not applicable on an axis never moved
        assert card.locator("td.v.na").count() >= 4, (name, card.inner_text())


def test_a_follower_sees_a_and_cannot_change_it(cls):
    a = cls.labs["a"]
    sa = scope(cls, "a")
    token = cls.server.get(f"/api/sessions/{a.stats()['sessionId']}").json()["follow_token"]
    home = pose_si(GIZMO_HOME)
    sa.post("/target", GIZMO_HOME).raise_for_status()
    link = a.page.get_attribute("#share-link", "href")
    assert link.endswith(f"/?follow={token}"), link
    a.rest()
    f = cls.open("follower", f"/?follow={token}")
    s = f.stats()
    assert s["role"] == "follower" and s["key"] == token
    assert "read-only" in f.page.inner_text("#role")
    assert f.page.is_disabled("#btn-target") and f.page.is_disabled("#target-x")
    # the follower's page shows A's target in its fields
    want = [GIZMO_HOME[k] for k in KEYS]
    assert wait_until(
        f,
        lambda: (
            [float(f.page.input_value(f"#target-{k}")) for k in KEYS]
            == pytest.approx(want, abs=1e-3)
        ),
    ), [f.page.input_value(f"#target-{k}") for k in KEYS]
    # its 3D view: A's arm and a fixed marker at A's target, no gizmo to drag
    wait_view(f)
    assert f.wire.arms() == {"ampc"} and f.wire.gizmo() is None
    marker = f.wire.nodes.get("/lab/target_marker")
    assert marker is not None and close(marker.position, home[:3], 1e-6), marker
    # writes are refused (403), with the follow token in place of the id
    statuses = f.page.evaluate(
        """async (key) => {
          const send = (method, path, body) => fetch(`/api/sessions/${key}${path}`, {method,
            headers: {'Content-Type': 'application/json'}, body: JSON.stringify(body)})
            .then(r => r.status);
          return [await send('POST', '/target', {x: 0.3, y: 0.1, z: 0.3, roll: 180, pitch: 0,
                                                 yaw: 0}),
                  await send('POST', '/pause', {}),
                  await send('PUT', '/config', {mpc: {ecr: 7}})];
        }""",
        token,
    )
    assert statuses == [403, 403, 403], statuses
    f.watch.errors[:] = [e for e in f.watch.errors if "403" not in e]  # those refusals
    # a drag where A's gizmo is changes nothing (the follower's 3D view has none)
    a.page.wait_for_timeout(500)
    x, y = gizmo_x_arrow(view_box(f.page))
    drag(f.page, x, y, DRAG_PX)
    f.page.wait_for_timeout(1500)
    assert sa.state()["target"] == pytest.approx(home, abs=1e-9)
    assert not f.wire.sent_updates, f.wire.sent_updates
    assert "/lab/target" not in f.wire.nodes
    assert f.watch.errors == [] and f.watch.external == [], (f.watch.errors, f.watch.external)
    cls.labs.pop("follower").close()


def test_the_teachers_list_goes_on_after_a_poll_that_gets_no_answer(cls):
    """A poll of the session list that never gets an answer is given up after 10 s (said on
    the page) and the next one goes out: before, the page waited for it for good, and its
    list stopped changing (a CI run saw the list stale for 10 s)."""
    srv = cls.server
    held: list = []

    def hold_the_first(route):
        if not held:
            held.append(route)  # no answer, ever
        else:
            route.continue_()

    t = cls.browser.new_context(viewport={"width": 1280, "height": 800})
    try:
        t.route(re.compile(r".*/api/sessions(\?.*)?$"), hold_the_first)
        page = t.new_page()
        page.goto(srv.base + f"/teacher?token={srv.teacher_token}", wait_until="load")
        page.wait_for_function(
            "() => document.getElementById('t-conn').textContent === 'not answering'",
            timeout=20000,
        )
        assert held and "no answer in 10 s" in page.text_content("#messages")
        sid = cls.labs["a"].stats()["sessionId"]
        page.wait_for_selector(f'#sessions tr[data-session-id="{sid}"]', timeout=20000)
        assert page.text_content("#t-conn") == "live"
    finally:
        t.close()


def test_the_teacher_view_lists_both_sessions_and_needs_its_token(cls):
    srv = cls.server
    for path in ("/teacher", "/teacher?token=wrong"):
        assert srv.get(path).status_code == 403, path
    ids = [cls.labs[n].stats()["sessionId"] for n in ("a", "b")]
    cls.labs["a"].page.fill("#label", "Ada L.")
    cls.labs["a"].page.press("#label", "Enter")
    for name in ("a", "b"):
        cls.labs[name].rest()
    t = cls.browser.new_context(viewport={"width": 1440, "height": 900}, accept_downloads=True)
    try:
        page = t.new_page()
        response = page.goto(srv.base + "/teacher", wait_until="load")
        assert response.status == 403
        page.goto(srv.base + f"/teacher?token={srv.teacher_token}", wait_until="load")
        for sid in ids:
            page.wait_for_selector(f'#sessions tr[data-session-id="{sid}"]', timeout=15000)
        page.wait_for_function(
            f"""() => document.querySelector('#sessions tr[data-session-id="{ids[0]}"]')
                .textContent.includes('Ada L.')""",
            timeout=10000,
        )
        listed = page.eval_on_selector_all(
            "#sessions tr[data-session-id]", "rs => rs.map(r => r.dataset.sessionId)"
        )
        assert set(ids) <= set(listed), (ids, listed)
        # the loop's chip: its late share over the recent window, no seat refused for it
        page.wait_for_function(
            r"() => /% late \(last \d+ s\)/.test(document.getElementById('t-loop').textContent)",
            timeout=10000,
        )
        assert "steps started late" in page.get_attribute("#t-loop", "title")
        assert page.is_hidden("#t-admit")
        # click A's row: the teacher follows A in 3D, read-only
        token = srv.get(f"/api/sessions/{ids[0]}").json()["follow_token"]
        page.click(f'#sessions tr[data-session-id="{ids[0]}"]')
        page.wait_for_function(
            f"() => document.getElementById('follow-view').src.includes('{token}')", timeout=5000
        )
        page.frame_locator("#follow-view").locator("canvas").first.wait_for(timeout=60000)
        page.wait_for_timeout(2500)
        DOCS.mkdir(exist_ok=True)
        page.screenshot(path=str(DOCS / "screenshot-teacher.png"))
        # one button pauses all, one resumes all; every report in one zip
        scopes = [scope(cls, n) for n in ("a", "b")]
        page.click("#btn-pause-all")
        for sc in scopes:
            assert sc.wait_for(lambda s: s["paused"], timeout=5)["paused"] is True
        page.click("#btn-resume-all")
        for sc in scopes:
            assert sc.wait_for(lambda s: not s["paused"], timeout=5)["paused"] is False
        with page.expect_download(timeout=60000) as info:
            page.click("#btn-zip")
        path = OUTPUT / "teacher-reports.zip"
        info.value.save_as(str(path))
        with zipfile.ZipFile(path) as zf:
            names = zf.namelist()
            pages = [zf.read(n).decode() for n in names if n.endswith(".html")]
            js = zf.read("plotly.min.js")
        # one Plotly.js for every report, each reading it from beside itself (offline)
        assert names.count("plotly.min.js") == 1 and len(js) > 1_000_000
        assert len(pages) >= 2 and len(pages) == len(names) - 1, names
        assert all('src="plotly.min.js"' in p and "Plotly.newPlot" in p for p in pages)
        head = js[:200].decode(errors="ignore")  # Plotly.js's own banner: not inlined
        assert head.strip() and not any(head in p for p in pages)
        assert any("Ada L." in p for p in pages), names  # who: A's report names A
    finally:
        t.close()


def test_a_race_draws_three_translucent_arms_in_that_tab_only(cls):
    a, b = cls.labs["a"], cls.labs["b"]
    sb = scope(cls, "b")
    b.page.select_option("#mode", "race")
    assert wait_until(b, lambda: b.wire.arms() == {"lmpc", "ampc", "nmpc"}, timeout_s=60), (
        b.wire.arms()
    )
    state = sb.wait_for(lambda s: set(s["lanes"]) == {"lmpc", "ampc", "nmpc"}, timeout=10)
    assert state["mode"] == "race"
    for lane in ("lmpc", "ampc", "nmpc"):
        props = b.wire.nodes[f"/lab/arms/{lane}/box"].props
        assert props.get("opacity") is not None and 0 < props["opacity"] < 1, (
            lane,
            props.get("opacity"),
        )
    assert a.wire.arms() == {"ampc"}  # A's scene keeps its one arm
    # the page overlays the three lanes and shows the live Table 3
    assert wait_until(b, lambda: b.stats()["lanes"] == ["lmpc", "ampc", "nmpc"], timeout_s=10)
    b.page.wait_for_function(
        "() => document.querySelectorAll('#table3 table tbody tr').length >= 5", timeout=15000
    )
    for plot in ("plot-position", "plot-orientation", "plot-speed"):
        legend = b.page.inner_text(f'.legend[data-for="{plot}"]')
        assert all(name in legend for name in ("LMPC", "AMPC", "NMPC")), (plot, legend)
    b.wake()
    sb.post("/target", TARGET_A).raise_for_status()  # a move, for the picture
    sb.wait_for(lambda s: s["t"] - s["move_start_s"] > 1.2, timeout=10)
    png = view_png(b.page)
    save(png, "lab-race-view")
    b.page.screenshot(path=str(DOCS / "screenshot-race.png"))
    # the picture of the 3D view: the race's legend in it, a dot in each lane's colour
    box, pixels = view_box(b.page), np.asarray(image(png), int)
    entries = legend_entries(b.page)
    assert [e["text"] for e in entries] == ["LMPC", "AMPC", "NMPC"], entries
    for e in entries:
        d = e["dot"]
        u, v = int(d["x"] + d["width"] / 2 - box["x"]), int(d["y"] + d["height"] / 2 - box["y"])
        patch = pixels[v - 1 : v + 2, u - 1 : u + 2].reshape(-1, 3)
        # the dot's middle is flat colour (anti-aliasing only at its rim): within 12 of 255
        assert np.abs(patch - LANE_COLOURS[e["lane"]]).max() <= 12, (e["lane"], patch.tolist())


#: The race legend's entries as the page draws them: lane, text, boxes of the entry and its
#: dot (page coordinates), the dot's colour, and whether the entry's text is cut.
LEGEND_JS = """() => [...document.querySelectorAll('#race-legend li')].map((li) => {
  const box = (e) => { const r = e.getBoundingClientRect();
    return {x: r.x, y: r.y, width: r.width, height: r.height}; };
  const dot = li.querySelector('.dot');
  return {lane: li.dataset.lane, text: li.textContent.trim(), box: box(li), dot: box(dot),
          colour: getComputedStyle(dot).backgroundColor, cut: li.scrollWidth > li.clientWidth};
})"""


def legend_entries(page) -> list[dict]:
    return page.evaluate(LEGEND_JS)


def inside(inner: dict, outer: dict, tol: float = 0.5) -> bool:
    return (
        inner["x"] >= outer["x"] - tol
        and inner["y"] >= outer["y"] - tol
        and inner["x"] + inner["width"] <= outer["x"] + outer["width"] + tol
        and inner["y"] + inner["height"] <= outer["y"] + outer["height"] + tol
    )


def check_legend_fits(page) -> None:
    """The legend shown, whole inside the 3D view, clear of its middle (the gizmo), each
    entry's label whole beside a dot in its lane's colour, and a drag on it reaching the
    3D view (it takes no pointer events)."""
    legend = page.locator("#race-legend")
    assert legend.is_visible()
    view, box = view_box(page), legend.bounding_box()
    assert inside(box, view), (box, view)
    middle = (view["x"] + view["width"] / 2, view["y"] + view["height"] / 2)
    assert not (box["x"] <= middle[0] <= box["x"] + box["width"]) or not (
        box["y"] <= middle[1] <= box["y"] + box["height"]
    ), (box, view)
    entries = legend_entries(page)
    assert [e["lane"] for e in entries] == ["lmpc", "ampc", "nmpc"]
    for e in entries:
        assert e["text"] == e["lane"].upper() and not e["cut"], e
        assert inside(e["box"], box) and inside(e["dot"], e["box"]), e
        assert e["dot"]["width"] >= 6 and e["dot"]["x"] + e["dot"]["width"] <= e["box"]["x"] + 30
        assert e["colour"] == "rgb({}, {}, {})".format(*LANE_COLOURS[e["lane"]]), e
    hit = page.evaluate(
        "([x, y]) => document.elementFromPoint(x, y).id",
        [box["x"] + box["width"] / 2, box["y"] + box["height"] / 2],
    )
    assert hit == "viser", hit


def test_the_race_legend_fits_in_the_3d_view(cls):
    """issue 11: the legend drawn in the scene at x = 0.85 m was cut to "L", "A", "N" in a
    narrow 3D view. The page's legend stays whole in the view at every layout: the tab's
    1280x800, the one-screen sizes, a tall narrow window and the one column below 1100 px;
    only in race mode (A's single arm has none; B back to one controller loses it)."""
    a, b = cls.labs["a"], cls.labs["b"]
    assert not a.page.locator("#race-legend").is_visible()  # A: one controller
    page = b.page
    first = page.viewport_size
    try:
        for size in (
            first,
            {"width": 1440, "height": 900},
            {"width": 1920, "height": 1080},
            {"width": 1100, "height": 1200},
            {"width": 900, "height": 700},
        ):
            page.set_viewport_size(size)
            page.wait_for_timeout(400)
            page.locator("#viser").scroll_into_view_if_needed()
            check_legend_fits(page)
    finally:
        page.set_viewport_size(first)
        page.evaluate("() => window.scrollTo(0, 0)")
    # the teacher following B's race sees the same legend over the followed 3D view
    srv = cls.server
    t = cls.browser.new_context(viewport={"width": 1440, "height": 900})
    try:
        teacher = t.new_page()
        teacher.goto(srv.base + f"/teacher?token={srv.teacher_token}", wait_until="load")
        sid = b.stats()["sessionId"]
        teacher.click(f'#sessions tr[data-session-id="{sid}"]', timeout=15000)
        legend = teacher.locator("#follow-legend")
        legend.wait_for(state="visible", timeout=10000)
        box, view = legend.bounding_box(), teacher.locator("#follow-view").bounding_box()
        assert inside(box, view), (box, view)
        texts = teacher.eval_on_selector_all(
            "#follow-legend li", "ls => ls.map(l => l.textContent)"
        )
        assert [x.strip() for x in texts] == ["LMPC", "AMPC", "NMPC"], texts
        hit = teacher.evaluate(
            "([x, y]) => document.elementFromPoint(x, y).id",
            [box["x"] + box["width"] / 2, box["y"] + box["height"] / 2],
        )
        assert hit == "follow-view", hit  # it takes no pointer events
        sb = scope(cls, "b")
        page.select_option("#mode", "ampc")
        assert sb.wait_for(lambda s: s["mode"] == "ampc", timeout=30)["mode"] == "ampc"
        assert wait_until(b, lambda: b.wire.arms() == {"ampc"}, timeout_s=60), b.wire.arms()
        assert wait_until(b, lambda: not page.locator("#race-legend").is_visible(), timeout_s=5)
        # the teacher's list (polled every 2 s) says: no race; if not, what the page showed
        gone = wait_until(teacher, lambda: not legend.is_visible(), timeout_s=30)
        assert gone, teacher.evaluate(
            """(sid) => [document.getElementById("t-conn").textContent,
                document.querySelector(`#sessions tr[data-session-id="${sid}"]`)?.textContent,
                document.getElementById("messages").textContent]""",
            sid,
        )
    finally:
        t.close()


def test_the_viser_port_refuses_a_foreign_origin_and_host(cls):
    srv = cls.server
    key = cls.labs["a"].stats()["sessionId"]

    def status(host: str = "127.0.0.1", origin: str | None = None) -> int:
        sock = socket.create_connection(("127.0.0.1", srv.viser_port), timeout=5)
        try:
            with connect(
                f"ws://{host}:{srv.viser_port}/?session={key}",
                sock=sock,
                origin=origin,
                open_timeout=10,
            ):
                return 101
        except InvalidStatus as exc:
            return exc.response.status_code

    assert status(origin=f"http://127.0.0.1:{srv.port}") == 101  # the page's own origin
    assert status(origin="http://evil.example") in (400, 403)
    assert status(host="evil.example") in (400, 403)
    assert status(host="evil.example", origin="http://evil.example") in (400, 403)


def test_no_page_errors_in_these_tabs(cls):
    for name, lab in cls.labs.items():
        # Chromium logs each refused request; the follower's 403s were dropped above
        assert lab.watch.errors == [], (name, lab.watch.errors)
        assert lab.watch.external == [], (name, lab.watch.external)
