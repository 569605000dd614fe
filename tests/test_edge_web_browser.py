"""The live map page in a real browser (issue 24): headless Chromium driven by Selenium against the real edge.

The page loads, shows the objects the edge holds (its state ``window.livemap`` and the DOM), follows each delta,
and after the edge is restarted on the same ports reconnects and shows the new edge's map. A screenshot goes to
``out/edge-web/page.png``. Skipped, with the reason, where Chromium, ChromeDriver or Selenium is missing (CI
installs Debian's ``chromium`` and ``chromium-driver``: the Makefile's DEBIAN_PACKAGES).
"""

from __future__ import annotations

import math
import re
import shutil
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import cv2
import numpy as np

import pytest
import zmq

from tests.test_edge_server import VEHICLE, Client, make_frame, recv_results, write_oracle_trace
from tools.processes import EDGE, ROOT, LoopbackPorts, Supervisor, edge_stats, wait_until

WAIT_S = 30.0
CHROMIUM, CHROMEDRIVER = shutil.which("chromium") or shutil.which("chromium-browser"), shutil.which("chromedriver")
webdriver = pytest.importorskip("selenium.webdriver", reason="selenium is not installed")
pytestmark = pytest.mark.skipif(not (CHROMIUM and CHROMEDRIVER),
                                reason="no headless browser: install Debian's chromium and chromium-driver")


@pytest.fixture
def browser():
    from selenium.webdriver.chrome.options import Options
    from selenium.webdriver.chrome.service import Service

    options = Options()
    options.binary_location = CHROMIUM
    for arg in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage", "--window-size=1300,800"):
        options.add_argument(arg)
    driver = webdriver.Chrome(service=Service(CHROMEDRIVER), options=options)
    driver.set_page_load_timeout(WAIT_S)
    try:
        yield driver
    finally:
        driver.quit()


def page_state(driver) -> dict:
    return driver.execute_script(
        "const s = window.livemap; return s ? {objects: s.objects.size, version: s.version, epoch: s.epoch, "
        "connected: s.connected, ids: Array.from(s.objects.keys()).sort((a, b) => a - b)} : null")


def test_the_page_shows_the_map_follows_deltas_and_survives_an_edge_restart(browser, tmp_path):
    trace = write_oracle_trace(tmp_path / "trace", frames=2)
    ports = LoopbackPorts.allocate()
    config = {"endpoints": ports.edge_endpoints(), "workers": 1, "deadline_s": 10.0,
              "control": {"policy": {"type": "static", "x": 1, "y": 3}},
              "data_plane": {"detector": "oracle", "oracle_trace": str(trace)}}
    client = Client()
    with Supervisor(tmp_path) as supervisor:
        edge = supervisor.start(EDGE, config).wait_ready(60.0)
        dealer = client.socket(zmq.DEALER, ports.vehicle_endpoints()["upload"], VEHICLE.encode())

        def upload(n: int) -> dict:
            for _ in range(n):
                client.index += 1
                frame_id, _ = client.upload(dealer, make_frame(client.index), 3)
                assert recv_results(dealer, 1)[frame_id]["status"] == "applied", edge.log(3000)
            return edge_stats(ports.stats_url)

        stats = upload(2)
        browser.get(f"http://127.0.0.1:{ports.http}/")

        def shows(version: int):
            state = page_state(browser)
            return state if state and state["connected"] and state["version"] == version else None

        state = wait_until(lambda: shows(stats["map"]["version"]), WAIT_S, "the page at the edge's map version")
        assert state["objects"] == stats["map"]["objects"] >= 1
        assert state["epoch"] == stats["map"]["epoch"]
        assert browser.find_element("id", "object-count").text == str(stats["map"]["objects"])
        # a delta: the page follows it (no reload)
        stats = upload(1)
        wait_until(lambda: shows(stats["map"]["version"]), WAIT_S, "the page at the next version")
        wait_until(lambda: browser.find_element("id", "frames-applied").text == str(stats["frames_applied"]),
                   WAIT_S, "the status counters on the page")
        old_epoch = stats["map"]["epoch"]
        out = ROOT / "out" / "edge-web"
        out.mkdir(parents=True, exist_ok=True)
        browser.save_screenshot(str(out / "page.png"))

        # the edge restarts on the same ports: the page reconnects and shows the new edge's map
        assert edge.stop() == 0
        wait_until(lambda: page_state(browser)["connected"] is False, WAIT_S, "the page noticing the edge is gone")
        supervisor.start(EDGE, config).wait_ready(60.0)
        stats = upload(2)
        assert stats["map"]["epoch"] != old_epoch
        state = wait_until(lambda: (s := shows(stats["map"]["version"])) and s["epoch"] == stats["map"]["epoch"]
                           and s, WAIT_S, "the page on the restarted edge's map")
        assert state["objects"] == stats["map"]["objects"]
        browser.save_screenshot(str(out / "page-after-restart.png"))
    client.close()
    assert Path(out / "page.png").stat().st_size > 10_000


class _TileServer(BaseHTTPRequestHandler):
    """A user's tile server: one grey 256 x 256 PNG for every /z/x/y.png, and the paths asked for."""

    png = cv2.imencode(".png", np.full((256, 256, 3), 200, np.uint8))[1].tobytes()
    asked: list[str] = []

    def do_GET(self):
        type(self).asked.append(self.path)
        self.send_response(200)
        self.send_header("Content-Type", "image/png")
        self.send_header("Content-Length", str(len(self.png)))
        self.end_headers()
        self.wfile.write(self.png)

    def log_message(self, *args):
        pass


def test_the_page_draws_tiles_around_the_configured_origin(browser, tmp_path):
    tile_server = ThreadingHTTPServer(("127.0.0.1", 0), _TileServer)
    threading.Thread(target=tile_server.serve_forever, daemon=True).start()
    lat0, lon0 = 48.137, 11.575
    ports = LoopbackPorts.allocate()
    config = {"endpoints": ports.edge_endpoints(), "workers": 1,
              "web": {"origin_wgs84": [lat0, lon0, 520.0],
                      "tiles_url": f"http://127.0.0.1:{tile_server.server_address[1]}/{{z}}/{{x}}/{{y}}.png"},
              "data_plane": {"detector": "oracle", "oracle_trace": str(write_oracle_trace(tmp_path / "trace", 2))}}
    client = Client()
    try:
        with Supervisor(tmp_path) as supervisor:
            edge = supervisor.start(EDGE, config).wait_ready(60.0)
            dealer = client.socket(zmq.DEALER, ports.vehicle_endpoints()["upload"], VEHICLE.encode())
            client.index += 1
            frame_id, _ = client.upload(dealer, make_frame(client.index), 3)
            assert recv_results(dealer, 1)[frame_id]["status"] == "applied", edge.log(3000)
            browser.get(f"http://127.0.0.1:{ports.http}/")
            wait_until(lambda: page_state(browser) and page_state(browser)["objects"] >= 1, WAIT_S, "the map shown")
            wait_until(lambda: _TileServer.asked, WAIT_S, "the page asking the tile server for tiles")
    finally:
        client.close()
        tile_server.shutdown()
    # every tile asked for is one around the origin at its zoom (the map here spans metres around it)
    for path in _TileServer.asked:
        z, x, y = (int(v) for v in re.fullmatch(r"/(\d+)/(\d+)/(\d+)\.png", path).groups())
        n = 2 ** z
        x0 = math.floor((lon0 + 180) / 360 * n)
        y0 = math.floor((1 - math.asinh(math.tan(math.radians(lat0))) / math.pi) / 2 * n)
        assert abs(x - x0) <= 2 and abs(y - y0) <= 2 and z >= 15, (path, x0, y0)
