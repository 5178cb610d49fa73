"""Measure the live loop's timing and the page's plot update rate on this machine.

    python -m app.loadcheck --duration 300            # the server alone
    python -m app.loadcheck --duration 300 --browser  # with the dashboard open in headless
                                                      # Chromium (software WebGL)

Starts ``mpclab serve`` on free ports, waits, reads ``GET /api/state`` at the start and the
end of the window and prints JSON: steps, late steps (start slipped by more than one 10 ms
period), max lag, simulated vs wall time, and with ``--browser`` the plot updates per second
the page managed (``window.__mpclab``). ``--tall`` gives the page a viewport tall enough to
show every plot (plots out of view are not redrawn).
"""

from __future__ import annotations

import argparse
import json
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

CHROMIUM_ARGS = [
    "--no-sandbox", "--disable-background-networking", "--disable-component-update",
    "--disable-sync", "--no-first-run", "--use-gl=angle", "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _get(base: str, path: str) -> dict:
    with urllib.request.urlopen(base + path, timeout=30) as r:
        return json.load(r)


def measure(duration_s: float, browser: bool, tall: bool, chromium: str) -> dict:
    port, viser_port = _free_port(), _free_port()
    base = f"http://127.0.0.1:{port}"
    root = Path(__file__).resolve().parent.parent
    server = subprocess.Popen([sys.executable, "-m", "app.server", "--port", str(port),
                               "--viser-port", str(viser_port)], cwd=root,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        for _ in range(1200):
            try:
                _get(base, "/api/state")
                break
            except OSError:
                time.sleep(0.25)
        page = pw = chrome = None
        if browser:
            from playwright.sync_api import sync_playwright

            pw = sync_playwright().start()
            chrome = pw.chromium.launch(executable_path=chromium, args=CHROMIUM_ARGS)
            page = chrome.new_page(viewport={"width": 1280, "height": 2600 if tall else 800})
            page.goto(base + "/")
            page.wait_for_timeout(10000)

        def stats():
            if page is None:
                return None
            return page.evaluate("() => JSON.parse(JSON.stringify(window.__mpclab))")

        p0 = stats()
        w0 = time.monotonic()
        s0 = _get(base, "/api/state")
        if page is not None:
            page.wait_for_timeout(duration_s * 1000)
        else:
            time.sleep(duration_s)
        s1 = _get(base, "/api/state")
        w1 = time.monotonic()
        p1 = stats()
        out = {
            "wall_s": w1 - w0, "simulated_s": s1["t"] - s0["t"],
            "steps": s1["loop"]["steps"] - s0["loop"]["steps"],
            "late_steps": s1["loop"]["late_steps"] - s0["loop"]["late_steps"],
            "max_lag_s": s1["loop"]["max_lag_s"], "resyncs": s1["loop"]["resyncs"],
            "browser": browser,
        }
        if p0 is not None and p1 is not None:
            ticks = p1["flushes"] - p0["flushes"]
            out["plot_update_ticks_per_s"] = ticks / (w1 - w0)
            out["plot_updates_per_s"] = {k: (p1["plotUpdates"][k] - p0["plotUpdates"][k])
                                         / (w1 - w0) for k in p1["plotUpdates"]}
            out["ms_per_tick"] = (p1["extendMs"] - p0["extendMs"]) / max(ticks, 1)
        if chrome is not None:
            chrome.close()
            pw.stop()
        return out
    finally:
        server.terminate()
        server.wait(15)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m app.loadcheck", description=__doc__.split(
        "\n")[0])
    p.add_argument("--duration", type=float, default=300.0, help="measured window [s]")
    p.add_argument("--browser", action="store_true", help="open the page in headless Chromium")
    p.add_argument("--tall", action="store_true", help="a viewport that shows every plot")
    p.add_argument("--chromium", default="/usr/bin/chromium")
    a = p.parse_args(argv)
    print(json.dumps(measure(a.duration, a.browser, a.tall, a.chromium), indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
