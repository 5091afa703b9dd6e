"""The viewer page in headless Chromium (Playwright driving Debian's /usr/bin/chromium).

The page is opened with ``?token=``: the live MJPEG video, the stats panel (bit rate, frame
rate, loss, latency) and the rig's view chooser must all work through the token it passes on.
"""

from __future__ import annotations

import os
import shutil
import time
from collections.abc import Iterator

import cv2
import numpy as np
import pytest

from decoder.http import HttpServer, HttpSettings, create_app
from decoder.hub import FrameHub, Stats
from decoder.view import ViewSelector, default_rig
from tests.decoder.test_http import FakeClock, make_jpeg

CHROMIUM = os.environ.get("BAPCAST_CHROMIUM", "/usr/bin/chromium")
TOKEN = "browser-token-42"
TIMEOUT_MS = 10_000

playwright_api = pytest.importorskip("playwright.sync_api", reason="pip install playwright")
if not (os.path.isfile(CHROMIUM) or shutil.which(CHROMIUM)):
    pytest.skip(f"no Chromium at {CHROMIUM} (apt-get install chromium; CI installs it)",
                allow_module_level=True)


@pytest.fixture(scope="module")
def browser() -> Iterator[object]:
    with playwright_api.sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox"])
        try:
            yield b
        finally:
            b.close()


@pytest.fixture
def live() -> Iterator[tuple[HttpServer, FrameHub, ViewSelector]]:
    # Frozen clocks: the panel must show exactly the numbers recorded below.
    clock, wall = FakeClock(0.0), FakeClock(5000.0)
    stats = Stats(stream="bapcast/browser/bap", window_s=2.0, clock=clock, wall_clock=wall)
    hub = FrameHub(stats=stats)
    views = ViewSelector(default_rig(64, 48), 64, 48)
    settings = HttpSettings(port=0, token=TOKEN, title="bapcast browser test")
    server = HttpServer(create_app(hub, settings, views), settings)
    server.start()
    stats.set_connected(True)
    stats.set_bdp_received()
    try:
        yield server, hub, views
    finally:
        server.stop()


def test_viewer_page_in_chromium(browser, live) -> None:
    server, hub, views = live
    stats = hub.stats
    page = browser.new_page()
    requests: list[str] = []
    page.on("request", lambda r: requests.append(r.url))
    # In the 2 s window: 50 packets of 100 bytes (20 kbit/s), 5 lost, 49 frames 30 ms after
    # capture, and the frames the video shows (published by the hub, counted below).
    stats._clock.t = 10.0
    for _ in range(50):
        stats.record_packet(100)
    stats.record_lost(5)
    for _ in range(49):
        stats.record_frame(capture_time=stats._wall_clock.t - 0.030)
    hub.publish(make_jpeg(7), frame_index=7, pts_us=0)
    try:
        if True:
            page.goto(f"{server.url}/?token={TOKEN}", timeout=TIMEOUT_MS,
                      wait_until="domcontentloaded")  # "load" waits for the endless video
            assert page.title() == "bapcast browser test"
            # the live video: the <img> decodes MJPEG frames of the published size
            # Chrome shows an MJPEG part once the next one starts: publish until it shows.
            published = 1
            deadline = time.monotonic() + TIMEOUT_MS / 1000
            while not page.evaluate("document.getElementById('video').naturalWidth === 64"):
                assert time.monotonic() < deadline, "the video never showed"
                hub.publish(make_jpeg(7), frame_index=7, pts_us=0)
                published += 1
                page.wait_for_timeout(40)
            fps = f"{(49 + published) / 2.0:.1f} fps"  # every frame is in the frozen window
            page.wait_for_function(
                f"document.getElementById('fps').textContent === '{fps}'", timeout=TIMEOUT_MS
            )
            pixels = page.evaluate("""() => {
                const img = document.getElementById('video');
                const c = document.createElement('canvas'); c.width = 64; c.height = 48;
                const g = c.getContext('2d'); g.drawImage(img, 0, 0);
                return Array.from(g.getImageData(0, 0, 64, 48).data);
            }""")
            shown = np.array(pixels, float).reshape(48, 64, 4)[..., :3]
            sent = cv2.imdecode(np.frombuffer(make_jpeg(7), np.uint8), cv2.IMREAD_COLOR)
            assert np.abs(shown - sent[..., ::-1]).mean() < 3.0  # the frame the hub holds
            # the stats panel fills from /stats
            page.wait_for_function(
                "document.getElementById('status-text').textContent === 'live'",
                timeout=TIMEOUT_MS,
            )
            assert page.inner_text("#bitrate") == "20.00 kbit/s"
            assert page.inner_text("#lost") == "5 (9.1 %)"  # 5 of 55
            assert page.inner_text("#latency") == "30.0 ms"
            assert page.inner_text("#latency95") == "30.0 ms"
            assert page.inner_text("#packets") == "50"
            assert page.inner_text("#stream-name") == "bapcast/browser/bap"
            assert page.inner_text("#clients") == "1"
            # the view chooser lists the rig's cameras and the orbit, and sets the view
            options = page.eval_on_selector_all("#view option", "os => os.map(o => o.value)")
            assert options == ["left", "centre", "right", "orbit"]
            assert page.input_value("#view") == "centre"
            assert page.is_hidden("#orbit")
            page.select_option("#view", "left")
            page.wait_for_function(
                "document.getElementById('view').dataset.current === 'left'", timeout=TIMEOUT_MS
            )
            assert views.current.name == "left"
            page.select_option("#view", "orbit")
            assert page.is_visible("#orbit")
            page.fill("#azimuth", "45")  # a range input: fill sets the value, change fires
            page.dispatch_event("#azimuth", "change")
            deadline = time.monotonic() + TIMEOUT_MS / 1000
            while not (views.current.name == "orbit" and views.current.azimuth_deg == 45.0):
                assert time.monotonic() < deadline, views.current
                page.wait_for_timeout(20)
    finally:
        page.close()
    # every request of the page carried the token (video, stats, view)
    own = [u for u in requests if u.startswith(server.url)]
    assert any("/video.mjpg" in u for u in own) and any("/stats" in u for u in own)
    assert all(f"token={TOKEN}" in u for u in own), own


def test_viewer_page_without_token_is_refused(browser, live) -> None:
    server, _, _ = live
    page = browser.new_page()
    try:
        response = page.goto(f"{server.url}/", timeout=TIMEOUT_MS)
        assert response is not None and response.status == 401
    finally:
        page.close()
