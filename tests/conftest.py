"""The dashboard tests' fixtures (found by pytest): the shared real servers on loopback and
a real headless Chromium. Plain helpers are in tests/helpers.py; the servers are started and
stopped by :mod:`mpclab.app.launcher`.

Browser tests need Debian's Chromium and the playwright package: missing, they skip locally
but FAIL when ``MPCLAB_REQUIRE_BROWSER=1`` (CI).
"""

from __future__ import annotations

import os

import pytest
from helpers import (
    CHROMIUM_ARGS,
    GIZMO_HOME,
    PageWatch,
    browser_missing,
    chromium_executable,
    running_server,
    screenshot_on_failure,
)


@pytest.fixture(scope="session")
def live_server(tmp_path_factory):
    """The real dashboard server (uvicorn + Viser + the scheduler) on loopback."""
    with running_server(tmp_path_factory.mktemp("mpclab-server")) as server:
        yield server


@pytest.fixture(scope="session")
def api_server(tmp_path_factory):
    """The real server without its 3D view, for the API's tests (tests/test_api.py,
    tests/test_diagnostics_api.py): one for the whole run."""
    with running_server(tmp_path_factory.mktemp("mpclab-api"), viser=False) as server:
        yield server


@pytest.fixture
def server(api_server):
    """The API server, its shared default session back in the standard scenario."""
    api_server.standard()
    return api_server


@pytest.fixture(params=["unscoped", "scoped"])
def lab(request, api_server):
    """The per-session routes, both ways: unscoped (``/api/...``, the shared default session
    that scripts use) and scoped (``/api/sessions/{id}/...``, a new session, closed after
    the test). Either way in the standard scenario."""
    if request.param == "unscoped":
        api_server.standard()
        yield api_server.shared
        return
    scope = api_server.new_session()
    try:
        yield scope
    finally:
        scope.close()


@pytest.fixture(scope="module")
def browser():
    """A real headless Chromium (Debian's), software WebGL."""
    missing = browser_missing()
    if missing:
        if os.environ.get("MPCLAB_REQUIRE_BROWSER") == "1":
            pytest.fail(f"browser tests are required (MPCLAB_REQUIRE_BROWSER=1) but {missing}")
        pytest.skip(missing)
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(
            executable_path=chromium_executable(), args=CHROMIUM_ARGS, headless=True
        )
        try:
            yield b
        finally:
            b.close()


@pytest.fixture(scope="module")
def dashboard(browser, live_server):
    """The dashboard page, loaded once per module with the shared target at the gizmo's
    home (the middle of the 3D view), and its 3D view connected."""
    live_server.standard()
    live_server.post("/api/target", GIZMO_HOME).raise_for_status()
    context = browser.new_context(viewport={"width": 1280, "height": 800}, accept_downloads=True)
    page = context.new_page()
    watch = PageWatch(page)
    page.goto(live_server.base + "/", wait_until="load")
    page.wait_for_function(
        "() => window.__mpclab && window.__mpclab.stateMessages > 0", timeout=60000
    )
    try:
        yield watch
    finally:
        context.close()


@pytest.fixture
def shot_on_failure(request, dashboard):
    """Keep a screenshot of the page in test-output/ when the test fails."""
    with screenshot_on_failure(request, dashboard.screenshot):
        yield dashboard
