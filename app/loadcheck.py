"""Measure the live loop's timing and the page's plot update rate on this machine.

    python -m app.loadcheck --duration 300            # the server alone
    python -m app.loadcheck --duration 300 --browser  # with the dashboard open in headless
                                                      # Chromium (software WebGL)
    python -m app.loadcheck --duration 300 --browsers 5  # five pages, each in its own
                                                         # browser context
    python -m app.loadcheck --duration 120 --browser --study 200  # the first page starts a
                                                         # study of 200 trials (Tune panel)

Starts the server (``python -m mpclab.app.server``, by :mod:`mpclab.app.launcher`) on free
loopback ports, waits until it answers, reads the scheduler's counters (``GET /api/server``:
every session) at the start and the end of the window and prints JSON: steps, late steps
(start slipped by more than one 10 ms period), resyncs, max lag, and with ``--browser`` the
plot updates per second each page managed (``window.__mpclab``), with ``--browsers N`` per
page and their mean. Pages are 1440x900 by default (``--viewport WxH``), where the one-screen
layout shows every live plot.
``--study N``: the first page starts a study of N trials on its current move from its Tune
panel before the window opens, and the output says how many trials ran in it. Note
the pages render on the server's own cores here: on a 2-core machine N local pages take CPU
from the loop that browsers on other machines would not. ``--tall`` gives the pages a
viewport tall enough to show every plot (plots out of view are not redrawn).

Chromium's flags are the test suite's (software WebGL through ANGLE's SwiftShader, which
also composites the pages on SwiftShader: with several pages that GPU process is the limit);
``--software-compositing`` composites on the CPU instead, as Chromium does by itself on a
machine without a usable GPU. ``--no-3d``: pages without their 3D view.
"""

from __future__ import annotations

import argparse
import json
import time
import urllib.request

from .launcher import ServerProcess, exit_on_sigterm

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


def measure(
    duration_s: float,
    browser: bool,
    tall: bool,
    chromium: str,
    browsers: int = 1,
    viewport: tuple[int, int] = (1440, 900),
    study: int = 0,
    view: bool = True,
    software_compositing: bool = False,
) -> dict:
    # each page (browser context) opens a session of its own from this one address
    env = {"MPCLAB_MAX_SESSIONS_PER_CLIENT": "40"}
    with ServerProcess(env=env) as server:
        base = server.base
        pages = []
        pw = chrome = None
        if browser:
            from playwright.sync_api import sync_playwright

            pw = sync_playwright().start()
            args = CHROMIUM_ARGS + (["--disable-gpu-compositing"] if software_compositing else [])
            chrome = pw.chromium.launch(executable_path=chromium, args=args)
            width, height = viewport
            viser_port = None if view else _get(base, "/api/info")["viser_port"]
            for _ in range(browsers):
                context = chrome.new_context(
                    viewport={"width": width, "height": max(height, 2600) if tall else height}
                )
                if viser_port is not None:  # the page without its 3D view (port unreachable)
                    context.route(f"http://127.0.0.1:{viser_port}/**", lambda r: r.abort())
                page = context.new_page()
                page.goto(base + "/")
                pages.append(page)
            pages[0].wait_for_timeout(10000)
            if study:
                _start_study(pages[0], study)

        def stats():
            return [
                pg.evaluate("() => JSON.parse(JSON.stringify(window.__mpclab))") for pg in pages
            ]

        p0 = stats()
        w0 = time.monotonic()
        s0 = _get(base, "/api/server")
        if pages:
            pages[0].wait_for_timeout(duration_s * 1000)
        else:
            time.sleep(duration_s)
        s1 = _get(base, "/api/server")
        w1 = time.monotonic()
        p1 = stats()
        steps = s1["steps"] - s0["steps"]
        late = s1["late_steps"] - s0["late_steps"]
        out = {
            "wall_s": w1 - w0,
            "sessions_live": s1["sessions_live"],
            "steps": steps,
            "late_steps": late,
            "late_fraction": late / max(steps, 1),
            "resyncs": s1["resyncs"] - s0["resyncs"],
            "max_lag_s": s1["max_lag_s"],
            "browsers": len(pages),
            "viewport": list(viewport),
            "view_3d": view,
            "compositing": "software" if software_compositing else "gpu (SwiftShader)",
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
            if study:
                t0, t1 = (p[0].get("tune") or {} for p in (p0, p1))
                out["study"] = {
                    "trials_in_window": t1.get("ran", 0) - t0.get("ran", 0),
                    "status": t1.get("status"),
                }
        if chrome is not None:
            chrome.close()
            pw.stop()
        return out


def _start_study(page, trials: int) -> None:
    """Start a study of ``trials`` on the current move from the page's Tune panel, and wait
    until the page says it runs."""
    page.click("#tab-tune")
    page.fill("#tune-trials", str(trials))
    page.select_option("#tune-moves", "current")
    page.click("#btn-tune")
    page.wait_for_function(
        "() => { const t = window.__mpclab.tune; return !!t && t.status === 'running'; }",
        timeout=60000,
    )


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
    p.add_argument("--viewport", default="1440x900", help="each page's size, WxH [px]")
    p.add_argument(
        "--study",
        type=int,
        default=0,
        help="the first page starts a study of this many trials on its current move (1-200)",
    )
    p.add_argument("--no-3d", action="store_true", help="pages without their 3D view")
    p.add_argument(
        "--software-compositing",
        action="store_true",
        help="Chromium composites the pages on the CPU (--disable-gpu-compositing), as it does "
        "on a machine without a usable GPU; WebGL stays on SwiftShader",
    )
    a = p.parse_args(argv)
    if not 1 <= a.browsers <= 20 or not a.duration > 0:
        p.error("--browsers must be 1 to 20 and --duration > 0")
    try:
        w, h = (int(v) for v in a.viewport.lower().split("x"))
        if not (320 <= w <= 7680 and 240 <= h <= 4320):
            raise ValueError
    except ValueError:
        p.error("--viewport must be WxH in pixels, e.g. 1440x900")
    if not 0 <= a.study <= 200:
        p.error("--study must be 0 to 200 trials")
    browser = a.browser or a.browsers > 1 or a.study > 0
    result = measure(
        a.duration,
        browser,
        a.tall,
        a.chromium,
        a.browsers,
        (w, h),
        a.study,
        not a.no_3d,
        a.software_compositing,
    )
    print(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    exit_on_sigterm()
    raise SystemExit(main())
