"""The web page in headless Chromium (Debian's /usr/bin/chromium driven by Playwright) against a real server."""
from __future__ import annotations

import os
from pathlib import Path

import pytest

from service_clouds import ply_ascii, sphere_cloud
from service_server import ROOT, Server

pytestmark = [pytest.mark.browser, pytest.mark.e2e]

CHROMIUM = "/usr/bin/chromium"
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync"]


@pytest.fixture
def server(tmp_path):
    samples = tmp_path / "samples"
    samples.mkdir()
    (samples / "ball.ply").write_bytes(ply_ascii(*sphere_cloud(2000, rng=11)))
    (samples / "ball.json").write_text('{"description": "a unit sphere"}')
    srv = Server(tmp_path / "data", fake=False, env={"RECON_SAMPLES_DIR": str(samples)}).start()
    yield srv
    srv.stop()


def test_upload_a_sample_watch_it_finish_and_orbit_the_render(server):
    if not os.path.exists(CHROMIUM):
        pytest.skip(f"{CHROMIUM} is absent (scripts/bootstrap.sh --test installs Debian's chromium)")
    from playwright.sync_api import sync_playwright

    out = ROOT / "test-artifacts"
    out.mkdir(exist_ok=True)
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=ARGS, headless=True)
        try:
            page = browser.new_page(viewport={"width": 1200, "height": 900})
            errors = []
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.goto(server.url + "/")
            page.wait_for_selector("#sample-select option[value='ball.ply']", state="attached")
            assert page.input_value("#sample-select") == "ball.ply"
            assert page.locator("#sample-description").inner_text() == "a unit sphere"
            # the parameters form is built from /v1/capabilities
            assert page.locator("#param-kernel option").count() == 4
            page.fill("#param-resolution", "40")
            page.click("#submit")
            page.wait_for_selector("#status.succeeded", timeout=120_000)
            page.wait_for_function("document.querySelector('#render').naturalWidth > 0", timeout=60_000)
            first = page.get_attribute("#render", "src")
            assert page.evaluate("document.querySelector('#render').naturalWidth") > 0
            assert page.locator("#stats tbody tr").count() > 0
            assert page.locator("#timings tbody tr").count() > 0
            links = page.locator("#downloads a")
            assert sorted(links.evaluate_all("els => els.map(e => e.dataset.format)")) == \
                ["glb", "obj", "off", "ply", "stl"]
            href = links.first.get_attribute("href")
            assert page.request.get(server.url + href).status == 200

            # drag to orbit: a new render when the mouse is released
            # (scrolled into view first: mouse events outside the viewport reach nothing)
            page.locator(".frame").scroll_into_view_if_needed()
            box = page.locator(".frame").bounding_box()
            cx, cy = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
            page.mouse.move(cx, cy)
            page.mouse.down()
            page.mouse.move(cx + 80, cy + 30, steps=5)
            page.mouse.up()
            page.wait_for_function(f"document.querySelector('#render').src !== {first!r}", timeout=60_000)
            page.wait_for_function("document.querySelector('#render').naturalWidth > 0")
            assert "azimuth -10" in page.locator("#view-angles").inner_text()

            # depth view
            orbit_src = page.get_attribute("#render", "src")
            page.check("#depth-toggle")
            page.wait_for_function(f"document.querySelector('#render').src !== {orbit_src!r}", timeout=60_000)
            page.wait_for_function("document.querySelector('#render').naturalWidth > 0")
            assert page.locator("#history li").count() >= 1
            depth_src = page.get_attribute("#render", "src")
            page.uncheck("#depth-toggle")  # the shaded view for the screenshot
            page.wait_for_function(f"document.querySelector('#render').src !== {depth_src!r}", timeout=60_000)
            page.wait_for_function("document.querySelector('#render').naturalWidth > 0")
            page.screenshot(path=str(out / "web.png"), full_page=True)
            assert errors == []
        finally:
            browser.close()
    assert Path(out / "web.png").stat().st_size > 10_000
