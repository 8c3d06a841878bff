"""The web page in headless Chromium (Debian's /usr/bin/chromium driven by Playwright) against a real server.

WebGL (the three.js view) runs on SwiftShader, Chromium's CPU rasteriser: with --disable-gpu this
Chromium falls back to it by itself, and the two SwiftShader flags keep that so in versions that no
longer fall back without being asked.
"""
from __future__ import annotations

import os
from pathlib import Path

import pytest

from service_clouds import ply_ascii, sphere_cloud
from service_server import ROOT, Server

pytestmark = [pytest.mark.browser, pytest.mark.e2e, pytest.mark.slow]

CHROMIUM = "/usr/bin/chromium"
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync",
        "--use-angle=swiftshader", "--enable-unsafe-swiftshader"]


@pytest.fixture
def server(tmp_path):
    samples = tmp_path / "samples"
    samples.mkdir()
    (samples / "ball.ply").write_bytes(ply_ascii(*sphere_cloud(2000, rng=11)))
    (samples / "ball.json").write_text('{"description": "a unit sphere", "shape": "sphere", "params": {"radius": 1.0}}')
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
            # a sample cloud has a known exact surface: the page shows the error picture
            page.wait_for_function("document.querySelector('#error-figure').dataset.state === 'shown'",
                                   timeout=120_000)
            assert page.evaluate("document.querySelector('#error-img').naturalWidth") > 800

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

            # a job from the history: its re-run form is pre-filled, and the sample can be re-sent
            page.reload()
            page.wait_for_selector("#history li", timeout=30_000)
            page.wait_for_selector("#param-kernel", state="attached")
            page.locator("#history li").first.click()
            page.wait_for_selector("#status.succeeded", timeout=30_000)
            page.click("#rerun-panel summary")
            assert page.input_value("#rerun-param-resolution") == "40"
            assert page.is_enabled("#rerun")
            assert "ball.ply" in page.locator("#rerun-note").inner_text()
            assert errors == []
        finally:
            browser.close()
    assert Path(out / "web.png").stat().st_size > 10_000


# The WebGL canvas of the 3D view read back (the page asks for preserveDrawingBuffer): pixels that
# differ from the corner's (the background), and a hash of the whole image.
CANVAS_PIXELS = """() => {
  const c = document.querySelector('#view3d canvas');
  if (!c || !c.width || !c.height) return null;
  const t = document.createElement('canvas');
  t.width = c.width; t.height = c.height;
  const g = t.getContext('2d');
  g.drawImage(c, 0, 0);
  const d = g.getImageData(0, 0, t.width, t.height).data;
  const bg = [d[0], d[1], d[2]];
  let lit = 0, hash = 0;
  for (let i = 0; i < d.length; i += 4) {
    if (Math.abs(d[i] - bg[0]) + Math.abs(d[i + 1] - bg[1]) + Math.abs(d[i + 2] - bg[2]) > 24) lit++;
    hash = (hash * 31 + d[i] + 7 * d[i + 1] + 13 * d[i + 2]) % 1000000007;
  }
  return {lit: lit / (t.width * t.height), bg, hash, width: t.width, height: t.height};
}"""

# Every state the job panel shows, recorded as it changes (the page polls while the job runs).
RECORD_JOB_PANEL = """() => {
  window.__seen = [];
  const rec = () => window.__seen.push({
    status: document.querySelector('#status').textContent,
    stage: document.querySelector('#stage').textContent,
    text: document.querySelector('#progress-text').textContent,
    progress: document.querySelector('#progress').value,
  });
  new MutationObserver(rec).observe(document.querySelector('#job-panel'),
                                    {subtree: true, childList: true, characterData: true, attributes: true});
}"""


def _view_ready(page, job_id, timeout=60_000):
    page.wait_for_selector(f"#view3d[data-state='ready'][data-job='{job_id}']", state="attached", timeout=timeout)
    pixels = page.evaluate(CANVAS_PIXELS)
    assert pixels is not None and pixels["width"] > 100
    return pixels


def test_upload_a_file_follow_its_progress_orbit_the_3d_view_download_and_rerun(server, tmp_path):
    if not os.path.exists(CHROMIUM):
        pytest.skip(f"{CHROMIUM} is absent (scripts/bootstrap.sh --test installs Debian's chromium)")
    from playwright.sync_api import sync_playwright

    out = ROOT / "test-artifacts"
    out.mkdir(exist_ok=True)
    cloud = tmp_path / "ellipsoid.ply"
    pts, nrm = sphere_cloud(3000, rng=5)
    cloud.write_bytes(ply_ascii(pts * [1.0, 0.7, 0.5], nrm))
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=ARGS, headless=True)
        try:
            page = browser.new_page(viewport={"width": 1200, "height": 900}, accept_downloads=True)
            errors = []
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.on("console", lambda m: errors.append(f"{m.text} {m.location}") if m.type == "error" else None)
            page.goto(server.url + "/")
            page.wait_for_selector("#param-kernel", state="attached")
            # three.js is served by the service (no CDN: this browser reaches nothing else)
            assert page.request.get(server.url + "/vendor/three/build/three.module.min.js").status == 200

            # upload a file, with a parameter set
            page.check("input[name=source][value=file]")
            page.set_input_files("#cloud-file", str(cloud))
            page.fill("#param-resolution", "40")
            page.evaluate(RECORD_JOB_PANEL)
            page.click("#submit")
            page.wait_for_selector("#status.succeeded", timeout=120_000)
            first = page.evaluate("window.__seen")
            job_id = page.request.get(server.url + "/v1/reconstructions?limit=1").json()["items"][0]["id"]
            assert page.locator("#job-id").inner_text() == job_id[:8]

            # progress was shown live: running, the stage, a percentage, a bar that only moves forward
            running = [s for s in first if s["status"] == "running"]
            assert running, first
            assert any(s["stage"].startswith("— ") and s["text"].endswith("%") for s in running), running
            values = [s["progress"] for s in first]
            assert values == sorted(values) and values[-1] == 1.0, values
            assert "ellipsoid.ply" in page.locator("#job-cloud").inner_text()
            params = dict(page.locator("#job-params tbody tr").evaluate_all(
                "rows => rows.map(r => [r.cells[0].textContent, r.cells[1].textContent])"))
            assert params["resolution"] == "40" and params["kernel"] == "wendland"
            assert page.locator("#job-params tr.changed").count() >= 1  # resolution is not the default
            assert page.locator("#stats tbody tr").count() > 0

            # the 3D view: the GLB drawn in WebGL, neither blank nor all surface
            view = page.locator("#view3d")
            view.scroll_into_view_if_needed()
            start = _view_ready(page, job_id)
            assert start["bg"] == [0x1B, 0x23, 0x2C], start  # the scene's background, read back
            assert 0.05 < start["lit"] < 0.9, start
            assert "triangles" in page.locator("#view3d-note").inner_text()
            view.screenshot(path=str(out / "web-3d.png"))

            # orbit (drag) changes the picture; zoom (wheel) makes the mesh cover more of it
            box = view.bounding_box()
            cx, cy = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
            page.mouse.move(cx, cy)
            page.mouse.down()
            page.mouse.move(cx + 90, cy + 40, steps=6)
            page.mouse.up()
            orbited = page.evaluate(CANVAS_PIXELS)
            assert orbited["hash"] != start["hash"] and orbited["lit"] > 0.05, (start, orbited)
            page.mouse.move(cx, cy)
            for _ in range(4):
                page.mouse.wheel(0, -200)
            zoomed = f"(() => {{ const p = ({CANVAS_PIXELS})(); return p && p.lit > {orbited['lit'] * 1.2}; }})()"
            page.wait_for_function(zoomed, timeout=10_000)
            page.click("#view3d-reset")
            assert page.evaluate(CANVAS_PIXELS)["hash"] == start["hash"]  # back where it started
            page.check("#wireframe-toggle")
            wire = page.evaluate(CANVAS_PIXELS)
            assert wire["hash"] != start["hash"] and 0 < wire["lit"] < start["lit"], (start, wire)
            page.uncheck("#wireframe-toggle")

            # the uploaded cloud over the mesh: every point of the upload, drawn in a colour of its own
            page.check("#points-toggle")
            page.wait_for_function("document.querySelector('#view3d').dataset.points === 'on'", timeout=20_000)
            assert page.locator("#view3d").get_attribute("data-point-count") == "3000"
            # an uploaded cloud that is no sample: no truth, no error picture
            assert page.locator("#error-figure").get_attribute("data-state") == "none"
            assert page.locator("#error-figure").is_hidden()
            dotted = page.evaluate(CANVAS_PIXELS)
            assert dotted["hash"] != start["hash"], (start, dotted)
            page.uncheck("#points-toggle")
            assert page.evaluate(CANVAS_PIXELS)["hash"] == start["hash"]  # hidden again

            # download the GLB through its link
            with page.expect_download() as dl:
                page.click("#downloads a[data-format='glb']")
            glb = Path(dl.value.path()).read_bytes()
            assert glb[:4] == b"glTF" and len(glb) > 1000

            # re-run on the same cloud with other parameters: the form is pre-filled with this job's
            page.click("#rerun-panel summary")
            assert page.input_value("#rerun-param-resolution") == "40"
            assert page.input_value("#rerun-param-kernel") == "wendland"
            assert "ellipsoid.ply" in page.locator("#rerun-note").inner_text()
            page.select_option("#rerun-param-kernel", "gauss")
            page.fill("#rerun-param-resolution", "32")
            page.click("#rerun")
            page.wait_for_function(f"document.querySelector('#job-id').textContent !== {job_id[:8]!r}",
                                   timeout=30_000)
            page.wait_for_selector("#status.succeeded", timeout=120_000)
            second = page.request.get(server.url + "/v1/reconstructions?limit=1").json()["items"][0]
            assert second["id"] != job_id and page.locator("#job-id").inner_text() == second["id"][:8]
            assert second["parameters"]["kernel"] == "gauss" and second["parameters"]["resolution"] == 32
            old = page.request.get(server.url + f"/v1/reconstructions/{job_id}").json()
            assert second["upload"]["sha256"] == old["upload"]["sha256"]  # the same bytes sent again
            assert second["upload"]["filename"] == "ellipsoid.ply"
            params = dict(page.locator("#job-params tbody tr").evaluate_all(
                "rows => rows.map(r => [r.cells[0].textContent, r.cells[1].textContent])"))
            assert params["kernel"] == "gauss" and params["resolution"] == "32"
            again = _view_ready(page, second["id"])
            assert 0.05 < again["lit"] < 0.9, again
            page.screenshot(path=str(out / "web-rerun.png"), full_page=True)
            assert errors == []
        finally:
            browser.close()
    assert Path(out / "web-3d.png").stat().st_size > 5_000
