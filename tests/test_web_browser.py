"""The web app in a real headless Chromium (Debian's package, driven by Playwright).

Open the app on a tiny synthetic scene, paint a foreground and a background stroke with mouse
events, press Select, and check that the overlay appears, that the mask the page shows is the
mask the API returns, and that the novel-view slider changes the rendered view. Then move to a
second capture view, paint a correction there, Select again, and check the overlay against the
API's mask in that view, the strokes listed per view, and their removal. Screenshots go to
``test-artifacts/web_select.png`` and ``test-artifacts/web_correction.png``.

Skips only when Chromium is not installed (``.ci/run`` installs it: ``apt-get install chromium``).
"""

import json
import shutil
import urllib.request
from pathlib import Path

import cv2
import numpy as np
import pytest

from nvos.select import SelectConfig
from nvos.synthetic import make_scene
from nvos.web.server import App, ServeConfig, load_served_scene, serve_in_thread

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
ARTIFACTS = Path(__file__).resolve().parents[1] / "test-artifacts"
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync"]

pytestmark = pytest.mark.skipif(not Path(CHROMIUM).is_file(),
                                reason=f"Chromium not found at {CHROMIUM}: apt-get install chromium (.ci/run does)")


@pytest.fixture(scope="module")
def server():
    app = App(load_served_scene("easy", ServeConfig(size="tiny")), SelectConfig(max_steps=40, progress=False))
    srv = serve_in_thread(app)
    yield srv
    srv.shutdown()
    srv.server_close()


@pytest.fixture(scope="module")
def page(tmp_path_factory):
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=FLAGS,
                                    env={"HOME": str(tmp_path_factory.mktemp("chromium-home"))})
        page = browser.new_page(viewport={"width": 1400, "height": 900})
        yield page
        browser.close()


def canvas_pixels(page, canvas_id):
    """(H, W, 4) uint8 pixels of a page canvas, as the page holds them."""
    data = page.evaluate(f"""() => {{
        const c = document.getElementById('{canvas_id}');
        return [c.width, c.height, Array.from(c.getContext('2d').getImageData(0, 0, c.width, c.height).data)];
    }}""")
    w, h, flat = data
    return np.array(flat, np.uint8).reshape(h, w, 4)


def drag(page, box, size, points):
    """Mouse-drag through image pixel coordinates on the stroke canvas."""
    h, w = size
    to_page = [(box["x"] + (x + 0.5) / w * box["width"], box["y"] + (y + 0.5) / h * box["height"]) for x, y in points]
    page.mouse.move(*to_page[0])
    page.mouse.down()
    for p in to_page[1:]:
        page.mouse.move(*p, steps=4)
    page.mouse.up()


def test_paint_select_overlay_and_novel_view(server, page):
    scene = make_scene("easy", "tiny")
    h, w = scene.size
    requests = []
    page.on("request", lambda r: requests.append(r.url))
    errors = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(server.url)
    page.wait_for_selector("body[data-ready='1']", timeout=60_000)
    box = page.locator("#strokes").bounding_box()

    gt = scene.object_mask(scene.reference)
    ys, xs = np.nonzero(gt)
    cy, cx = int(ys.mean()), int(xs.mean())
    page.keyboard.press("[")  # brush radius 2 -> 1: the sphere is ~13 pixels wide
    assert page.evaluate("window.nvos.radius") == 1
    drag(page, box, (h, w), [(cx - 3, cy - 1), (cx, cy + 1), (cx + 3, cy)])  # foreground (the default label)
    page.keyboard.press("b")  # switch to background with the shortcut
    drag(page, box, (h, w), [(1, 2), (24, 2), (46, 2), (46, 33)])
    strokes = page.evaluate("window.nvos.strokes")
    assert [s["label"] for s in strokes] == ["fg", "bg"] and all(len(s["points"]) > 2 for s in strokes)
    painted = canvas_pixels(page, "strokes")
    assert (painted[..., 2] > 200).any() and (painted[..., 0] > 200).any()  # blue and red strokes shown

    page.click("#select")
    page.wait_for_selector("#overlay[data-version='1']", timeout=600_000)
    assert page.locator("#error").is_hidden()
    shown = canvas_pixels(page, "overlay")[..., 3] > 0  # the overlay's painted pixels: the mask the page shows

    sid = page.evaluate("window.nvos.session")
    with urllib.request.urlopen(f"{server.url}api/sessions/{sid}/mask.png", timeout=60) as r:
        api_mask = cv2.imdecode(np.frombuffer(r.read(), np.uint8), cv2.IMREAD_UNCHANGED) >= 128
    assert shown.shape == api_mask.shape == (h, w)
    np.testing.assert_array_equal(shown, api_mask)
    assert (shown & gt).sum() > 0.5 * shown.sum() > 0  # most of what it selected is the sphere

    page.wait_for_selector("#view[data-t='0']", timeout=60_000)
    before = canvas_pixels(page, "view")
    page.evaluate("""() => { const s = document.getElementById('path');
                             s.value = 500; s.dispatchEvent(new Event('input')); }""")
    page.wait_for_selector("#view[data-t='0.5']", timeout=60_000)
    after = canvas_pixels(page, "view")
    assert np.abs(before.astype(int) - after.astype(int)).mean() > 0.5

    seconds = float(page.get_attribute("#overlay", "data-select-seconds"))
    assert seconds > 0
    ARTIFACTS.mkdir(exist_ok=True)
    page.screenshot(path=str(ARTIFACTS / "web_select.png"), full_page=True)
    assert not errors, errors
    assert all(u.startswith(server.url) for u in requests), [u for u in requests if not u.startswith(server.url)]


def test_correction_on_a_second_view(server, page):
    scene = make_scene("easy", "tiny")
    h, w = scene.size
    errors = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(server.url)
    page.wait_for_selector("body[data-ready='1']", timeout=60_000)
    box = page.locator("#strokes").bounding_box()
    ref = scene.names[scene.reference]
    assert page.input_value("#paint-view") == f"view:{ref}"
    ys, xs = np.nonzero(scene.object_mask(scene.reference))
    cy, cx = int(ys.mean()), int(xs.mean())
    page.keyboard.press("[")
    drag(page, box, (h, w), [(cx - 3, cy), (cx + 3, cy)])
    page.keyboard.press("b")
    drag(page, box, (h, w), [(1, 2), (46, 2)])
    page.click("#select")
    page.wait_for_selector("#overlay[data-version='1']", timeout=600_000)

    other = 0 if scene.reference != 0 else 1  # a corner view of the capture grid
    name = scene.names[other]
    page.select_option("#paint-view", f"view:{name}")
    page.wait_for_selector(f"#image[data-view='view:{name}']", timeout=60_000)
    page.wait_for_selector(f"#overlay[data-view='view:{name}']", timeout=60_000)
    photo = canvas_pixels(page, "image")[..., :3]
    assert np.abs(photo.astype(int) - np.round(scene.images[other] * 255)).mean() < 2  # that view's photo
    ys, xs = np.nonzero(scene.object_mask(other))
    cy, cx = int(ys.mean()), int(xs.mean())
    page.keyboard.press("f")
    drag(page, box, (h, w), [(cx, cy - 2), (cx, cy + 2)])  # a foreground correction on the second view
    listed = page.locator("#stroke-views li")
    assert listed.count() == 2 and "1 fg, 0 bg" in listed.nth(1).inner_text()
    page.click("#select")
    page.wait_for_selector("#overlay[data-version='2']", timeout=600_000)
    assert page.locator("#error").is_hidden()
    shown = canvas_pixels(page, "overlay")[..., 3] > 0
    sid = page.evaluate("window.nvos.session")
    with urllib.request.urlopen(f"{server.url}api/sessions/{sid}/mask.png?view={name}", timeout=60) as r:
        api_mask = cv2.imdecode(np.frombuffer(r.read(), np.uint8), cv2.IMREAD_UNCHANGED) >= 128
    np.testing.assert_array_equal(shown, api_mask)  # the overlay is the API's mask in the second view
    with urllib.request.urlopen(f"{server.url}api/sessions/{sid}", timeout=60) as r:
        status = json.loads(r.read())
    assert [v.get("view") for v in status["views"]] == [ref, name] and status["warm_start"] is True
    ARTIFACTS.mkdir(exist_ok=True)
    page.screenshot(path=str(ARTIFACTS / "web_correction.png"), full_page=True)
    page.click(f"#stroke-views button[data-view='view:{name}']")  # remove the second view's strokes
    assert page.locator("#stroke-views li").count() == 1
    assert not errors, errors


def test_page_shows_selection_errors(server, page):
    page.goto(server.url)
    page.wait_for_selector("body[data-ready='1']", timeout=60_000)
    page.click("#select")  # no strokes yet
    assert "at least one foreground" in page.locator("#error").inner_text()
    page.keyboard.press("Enter")
    assert page.locator("#error").is_visible()
