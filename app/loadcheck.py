"""Measure the live loop's timing and the page's plot update rate on this machine.

    python -m app.loadcheck --duration 300            # the server alone
    python -m app.loadcheck --duration 300 --browser  # with the dashboard open in headless
                                                      # Chromium (software WebGL)
    python -m app.loadcheck --duration 300 --browsers 5  # five pages, each in its own
                                                         # browser context

Starts the server (``python -m mpclab.app.server``, by :mod:`mpclab.app.launcher`) on free
loopback ports, waits until it answers, reads ``GET /api/state`` at the start and the
end of the window and prints JSON: steps, late steps (start slipped by more than one 10 ms
period), max lag, simulated vs wall time, and with ``--browser`` the plot updates per second
each page managed (``window.__mpclab``), with ``--browsers N`` per page and their mean. Note
the pages render on the server's own cores here: on a 2-core machine N local pages take CPU
from the loop that browsers on other machines would not. ``--tall`` gives the pages a
viewport tall enough to show every plot (plots out of view are not redrawn).
"""

from __future__ import annotations

import argparse
import json
import time
import urllib.request

from .launcher import ServerProcess

CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
    "--use-gl=angle",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
]


def _get(base: str, path: str) -> dict:
    with urllib.request.urlopen(base + path, timeout=30) as r:
        return json.load(r)


def measure(duration_s: float, browser: bool, tall: bool, chromium: str, browsers: int = 1) -> dict:
    # each page (browser context) opens a session of its own from this one address
    with ServerProcess(env={"MPCLAB_MAX_SESSIONS_PER_CLIENT": "40"}) as server:
        base = server.base
        pages = []
        pw = chrome = None
        if browser:
            from playwright.sync_api import sync_playwright

            pw = sync_playwright().start()
            chrome = pw.chromium.launch(executable_path=chromium, args=CHROMIUM_ARGS)
            for _ in range(browsers):
                context = chrome.new_context(
                    viewport={"width": 1280, "height": 2600 if tall else 800}
                )
                page = context.new_page()
                page.goto(base + "/")
                pages.append(page)
            pages[0].wait_for_timeout(10000)

        def stats():
            return [
                pg.evaluate("() => JSON.parse(JSON.stringify(window.__mpclab))") for pg in pages
            ]

        p0 = stats()
        w0 = time.monotonic()
        s0 = _get(base, "/api/state")
        if pages:
            pages[0].wait_for_timeout(duration_s * 1000)
        else:
            time.sleep(duration_s)
        s1 = _get(base, "/api/state")
        w1 = time.monotonic()
        p1 = stats()
        out = {
            "wall_s": w1 - w0,
            "simulated_s": s1["t"] - s0["t"],
            "steps": s1["loop"]["steps"] - s0["loop"]["steps"],
            "late_steps": s1["loop"]["late_steps"] - s0["loop"]["late_steps"],
            "max_lag_s": s1["loop"]["max_lag_s"],
            "resyncs": s1["loop"]["resyncs"],
            "browsers": len(pages),
        }
        if pages:
            per_page = []
            for a, b in zip(p0, p1, strict=True):
                ticks = b["flushes"] - a["flushes"]
                per_page.append(
                    {
                        "plot_update_ticks_per_s": ticks / (w1 - w0),
                        "plot_updates_per_s": {
                            k: (b["plotUpdates"][k] - a["plotUpdates"][k]) / (w1 - w0)
                            for k in b["plotUpdates"]
                        },
                        "ms_per_tick": (b["extendMs"] - a["extendMs"]) / max(ticks, 1),
                    }
                )
            out["pages"] = per_page
            out["plot_update_ticks_per_s_mean"] = sum(
                pg["plot_update_ticks_per_s"] for pg in per_page
            ) / len(per_page)
        if chrome is not None:
            chrome.close()
            pw.stop()
        return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m app.loadcheck", description=__doc__.split("\n")[0])
    p.add_argument("--duration", type=float, default=300.0, help="measured window [s]")
    p.add_argument("--browser", action="store_true", help="open the page in headless Chromium")
    p.add_argument(
        "--browsers",
        type=int,
        default=1,
        help="with --browser: this many pages, each in its own context (1-20)",
    )
    p.add_argument("--tall", action="store_true", help="a viewport that shows every plot")
    p.add_argument("--chromium", default="/usr/bin/chromium")
    a = p.parse_args(argv)
    if not 1 <= a.browsers <= 20 or not a.duration > 0:
        p.error("--browsers must be 1 to 20 and --duration > 0")
    print(
        json.dumps(
            measure(a.duration, a.browser or a.browsers > 1, a.tall, a.chromium, a.browsers),
            indent=1,
        )
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
