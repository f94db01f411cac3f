"""Time from pressing Select to the overlay, in a real headless Chromium (Debian's, via Playwright).

Serves a synthetic scene as ``nvos serve`` does (kernels warmed up at start, the interactive
100-step classifier budget), paints one foreground and one background stroke with the mouse,
presses Select ``--repeats`` times and prints, per press, the wall time from the click to the
overlay being painted and the page's own measurement (``data-select-seconds``).

    python benchmarks/web_select.py --size default
"""

from __future__ import annotations

import argparse
import os
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path[:0] = [os.path.join(ROOT, "tests"), ROOT]

import numpy as np  # noqa: E402
from test_web_browser import CHROMIUM, FLAGS, drag  # noqa: E402

from nvos.select import SelectConfig  # noqa: E402
from nvos.synthetic import make_scene  # noqa: E402
from nvos.web.server import INTERACTIVE_MAX_STEPS, App, ServeConfig, load_served_scene, serve_in_thread  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--preset", default="easy")
    parser.add_argument("--size", default="default")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--refine-views", type=int, default=SelectConfig().refine_views,
                        help="views of the multi-view refinement (0: the volume-only selection)")
    args = parser.parse_args()

    from playwright.sync_api import sync_playwright

    app = App(load_served_scene(args.preset, ServeConfig(size=args.size)),
              SelectConfig(max_steps=INTERACTIVE_MAX_STEPS, refine_views=args.refine_views, progress=False))
    app.warm_up().join()
    server = serve_in_thread(app)
    scene = make_scene(args.preset, args.size)
    h, w = scene.size
    ys, xs = np.nonzero(scene.object_mask(scene.reference))
    cy, cx = int(ys.mean()), int(xs.mean())
    home = os.path.join(ROOT, "test-artifacts", "chromium-home")
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=FLAGS, env={"HOME": home})
        page = browser.new_page(viewport={"width": 1400, "height": 900})
        page.goto(server.url)
        page.wait_for_selector("body[data-ready='1']", timeout=60_000)
        box = page.locator("#strokes").bounding_box()
        drag(page, box, (h, w), [(cx - 8, cy - 2), (cx, cy + 2), (cx + 8, cy)])
        page.keyboard.press("b")
        drag(page, box, (h, w), [(3, 4), (w // 2, 4), (w - 5, 6), (w - 5, h - 10)])
        for k in range(1, args.repeats + 1):
            t = time.perf_counter()
            page.click("#select")
            page.wait_for_selector(f"#overlay[data-version='{k}']", timeout=600_000)
            wall = time.perf_counter() - t
            page_s = float(page.get_attribute("#overlay", "data-select-seconds"))
            print(f"select {k}: click -> overlay {wall:.2f} s (page: {page_s:.2f} s)")
        browser.close()
    server.shutdown()


if __name__ == "__main__":
    main()
