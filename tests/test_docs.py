"""/docs and /redoc render the API's operations offline, in a real Chromium: the bundled
Swagger UI 5 reads the OpenAPI 3.1 that FastAPI writes (Swagger UI 4 could not: "Unable
to render this definition ... not a valid version field"), and ReDoc is there too. Every
request of the page that leaves loopback and is not stopped by the page's CSP counts (the
browser resolves no outside host anyway)."""

import pytest

pytestmark = pytest.mark.browser


def _offline_page(browser):
    context = browser.new_context(viewport={"width": 1280, "height": 900})
    page = context.new_page()
    outside = []  # requests to anywhere but this server that the page's policy let go

    def seen(request):
        if not request.url.startswith(("http://127.0.0.1", "data:", "blob:")):
            outside.append(request.url)

    def failed(request):
        if request.failure == "csp" and request.url in outside:
            outside.remove(request.url)  # stopped by the page's own CSP: nothing left

    page.on("request", seen)
    page.on("requestfailed", failed)
    return context, page, outside


def test_swagger_ui_renders_every_operation(browser, api_server):
    spec = api_server.get("/openapi.json").json()
    assert spec["openapi"].startswith("3.1")
    operations = sum(len(ops) for ops in spec["paths"].values())
    context, page, outside = _offline_page(browser)
    try:
        page.goto(api_server.base + "/docs", wait_until="load")
        page.wait_for_selector(".opblock", timeout=30000)
        shown = page.locator(".opblock").count()
        text = page.inner_text("body")
        assert "Unable to render" not in text
        assert shown == operations  # one block per operation, scoped and unscoped
        assert "/api/sessions/{key}/target" in text
        page.wait_for_load_state("networkidle")
        assert outside == []
    finally:
        context.close()


def test_redoc_renders_the_operations(browser, api_server):
    context, page, outside = _offline_page(browser)
    try:
        page.goto(api_server.base + "/redoc", wait_until="load")
        page.wait_for_selector("[data-section-id^='operation/']", timeout=30000)
        assert page.locator("[data-section-id^='operation/']").count() >= 30
        page.wait_for_load_state("networkidle")
        assert outside == []
    finally:
        context.close()
