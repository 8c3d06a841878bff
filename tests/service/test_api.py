"""Every route of the HTTP API through TestClient: status codes, headers and error bodies."""
from __future__ import annotations

import hashlib
import io
import sqlite3
from pathlib import Path

import numpy as np
import pytest
import trimesh
from PIL import Image

from conftest import submit, wait_for
from service_clouds import ply_ascii, ply_binary, sphere_cloud, xyz_text

RES = 32  # marching-cubes resolution of the test jobs: small and quick


@pytest.fixture
def done(client, sphere_ply):
    """One finished reconstruction of a unit sphere."""
    r = submit(client, sphere_ply, filename="ball.ply", resolution=str(RES))
    assert r.status_code == 202, r.text
    job = wait_for(client, r.json()["id"])
    assert job["status"] == "succeeded", job
    return job


def _leftovers(settings):
    tmp = list((settings.data_dir / "tmp").iterdir())
    jobs = list((settings.data_dir / "jobs").iterdir())
    return tmp, jobs


# -- health, capabilities, docs, page ---------------------------------------------------------
def test_health_answers_versions_without_a_key(client):
    r = client.get("/v1/health")
    assert r.status_code == 200
    body = r.json()
    assert body["status"] == "ok"
    for name in ("recon", "numpy", "open3d", "trimesh", "python"):
        assert name in body["versions"]
    import numpy

    assert body["versions"]["numpy"] == numpy.__version__
    assert body["workers"] == 1


def test_capabilities_list_formats_limits_and_parameter_ranges(client, settings):
    body = client.get("/v1/capabilities").json()
    assert {"ply", "xyz"} <= set(body["cloud_formats"])
    assert body["mesh_formats"] == ["ply", "obj", "stl", "off", "glb"]
    assert body["render_formats"] == ["png", "npy"]
    assert body["limits"] == {"RECON_MAX_UPLOAD_BYTES": settings.max_upload_bytes,
                              "RECON_MAX_POINTS": settings.max_points,
                              "RECON_CLUSTER_MAX_POINTS": settings.cluster_max_points,
                              "RECON_MAX_RESOLUTION": settings.max_resolution,
                              "RECON_MAX_RENDER_PIXELS": settings.max_render_pixels}
    params = body["parameters"]
    assert {"graph", "k", "kernel", "bandwidth", "distance", "resolution"} <= set(params)
    assert set(params["graph"]["values"]) == {"ksig", "delaunay", "knn"}
    assert set(params["kernel"]["values"]) == {"gauss", "cubic", "tricube", "wendland"}
    assert params["resolution"]["max"] == min(settings.max_resolution, 1024)
    assert params["resolution"]["limit"] == "RECON_MAX_RESOLUTION"
    assert body["auth"] == "none"


def test_capabilities_follow_the_parameter_object(client):
    from reconstruction.params import ReconstructionParams, schema

    body = client.get("/v1/capabilities").json()["parameters"]
    published = schema(client_only=True)
    assert set(body) == set(published) == set(ReconstructionParams().as_dict()) - {"max_resolution"}
    for name, spec in published.items():
        assert body[name]["type"] == spec["type"]
        assert body[name]["default"] == spec["default"]
        if "values" in spec:
            assert body[name]["values"] == list(spec["values"])


def test_openapi_documents_every_route_and_its_errors(client):
    spec = client.get("/openapi.json").json()
    paths = spec["paths"]
    expected = {
        ("/v1/reconstructions", "post"): {"202", "200", "401", "413", "415", "422"},
        ("/v1/reconstructions", "get"): {"200", "401", "422"},
        ("/v1/reconstructions/{job_id}", "get"): {"200", "401", "404"},
        ("/v1/reconstructions/{job_id}", "delete"): {"204", "401", "404"},
        ("/v1/reconstructions/{job_id}/mesh", "get"): {"200", "401", "404", "409", "415"},
        ("/v1/reconstructions/{job_id}/render", "get"): {"200", "401", "404", "409", "415", "422"},
        ("/v1/health", "get"): {"200"},
        ("/v1/capabilities", "get"): {"200", "401"},
        ("/v1/samples", "get"): {"200", "401"},
        ("/v1/samples/{name}", "get"): {"200", "401", "404"},
        ("/metrics", "get"): {"200"},
    }
    for (path, method), codes in expected.items():
        op = paths[path][method]
        assert codes <= set(op["responses"]), (path, method, sorted(op["responses"]))
        assert op.get("tags"), (path, method)
    post = paths["/v1/reconstructions"]["post"]
    assert {"multipart/form-data", "application/octet-stream"} <= set(post["requestBody"]["content"])
    assert {"resolution", "kernel", "format", "wait"} <= {p["name"] for p in post["parameters"]}
    assert post["responses"]["413"]["content"]["application/json"]["schema"]["$ref"].endswith("/ErrorBody")
    assert client.get("/docs").status_code == 200


def test_web_page_and_its_assets_are_served(client):
    r = client.get("/")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    assert 'src="/app.js"' in r.text and 'href="/style.css"' in r.text
    for asset, kind in (("/app.js", "javascript"), ("/style.css", "text/css")):
        a = client.get(asset)
        assert a.status_code == 200 and kind in a.headers["content-type"]
    # nothing is fetched from elsewhere (no CDN): no absolute URL in the page or its assets
    for text in (r.text, client.get("/app.js").text, client.get("/style.css").text):
        assert "http://" not in text and "https://" not in text and "//cdn" not in text


# -- submitting ---------------------------------------------------------------------------------
@pytest.mark.slow
def test_submit_stores_the_upload_and_commits_the_row_before_answering(client, settings, sphere_ply):
    r = submit(client, sphere_ply, filename="ball.ply", resolution=str(RES))
    assert r.status_code == 202
    body = r.json()
    assert set(body) == {"id", "status", "links"}
    assert r.headers["location"] == body["links"]["self"] == f"/v1/reconstructions/{body['id']}"
    # A second, independent connection sees the row and the whole file right away.
    con = sqlite3.connect(settings.db_path)
    row = con.execute("SELECT sha256, upload_bytes, format, points FROM jobs WHERE id = ?", (body["id"],)).fetchone()
    con.close()
    assert row == (hashlib.sha256(sphere_ply).hexdigest(), len(sphere_ply), "ply", 1500)
    stored = (settings.data_dir / "jobs" / body["id"] / "cloud.ply").read_bytes()
    assert stored == sphere_ply
    job = wait_for(client, body["id"])
    assert job["status"] == "succeeded"
    assert job["upload"] == {"filename": "ball.ply", "format": "ply", "bytes": len(sphere_ply),
                             "sha256": hashlib.sha256(sphere_ply).hexdigest(), "points": 1500}


@pytest.mark.slow
def test_a_finished_job_reports_stage_progress_timings_stats_and_links(done):
    assert done["stage"] == "done" and done["progress"] == 1.0
    assert done["error"] is None and done["attempts"] == 1
    assert done["parameters"]["resolution"] == RES
    assert {"reading", "writing", "total"} <= set(done["timings"])
    assert all(v >= 0 for v in done["timings"].values())
    assert done["stats"]["triangles"] > 0 and done["stats"]["vertices"] > 0
    assert done["created_at"] <= done["started_at"] <= done["finished_at"]
    assert set(done["links"]["mesh"]) == {"ply", "obj", "stl", "off", "glb"}


@pytest.mark.slow
def test_raw_body_with_format_query(client, sphere_ply):
    r = client.post("/v1/reconstructions", params={"format": "ply", "resolution": RES}, content=sphere_ply,
                    headers={"content-type": "application/octet-stream"})
    assert r.status_code == 202, r.text
    job = wait_for(client, r.json()["id"])
    assert job["upload"]["format"] == "ply" and job["upload"]["filename"] is None


@pytest.mark.slow
def test_a_cloud_that_is_no_surface_succeeds_with_a_warning(client, done):
    # 3,000 uniform random points in a cube: a mesh comes out, and the job says it may be meaningless.
    pts = np.random.default_rng(0).uniform(-1, 1, size=(3000, 3))
    r = client.post("/v1/reconstructions", params={"resolution": RES}, content=xyz_text(pts))
    assert r.status_code == 202, r.text
    job = wait_for(client, r.json()["id"])
    assert job["status"] == "succeeded", job
    assert job["stats"]["planarity"] < 0.5
    assert len(job["warnings"]) == 1 and "do not look like a surface" in job["warnings"][0]
    assert done["warnings"] == [] and done["stats"]["planarity"] > 0.9  # the sphere: no word


@pytest.mark.slow
def test_raw_body_without_format_is_sniffed(client):
    pts, _ = sphere_cloud(800, rng=3)
    r = client.post("/v1/reconstructions", params={"resolution": RES}, content=xyz_text(pts))
    assert r.status_code == 202, r.text
    assert wait_for(client, r.json()["id"])["upload"]["format"] == "xyz"


@pytest.mark.slow
def test_format_form_field_overrides_the_filename(client):
    pts, _ = sphere_cloud(800, rng=4)
    r = submit(client, xyz_text(pts), filename="points.dat", format="xyz", resolution=str(RES))
    assert r.status_code == 202, r.text
    assert wait_for(client, r.json()["id"])["upload"]["format"] == "xyz"


@pytest.mark.slow
def test_binary_ply_upload(client):
    p, n = sphere_cloud(900, rng=5)
    r = submit(client, ply_binary(p, n), filename="b.ply", resolution=str(RES))
    assert r.status_code == 202, r.text
    assert wait_for(client, r.json()["id"])["status"] == "succeeded"


@pytest.mark.slow
def test_wait_answers_200_with_the_finished_job(client, sphere_ply):
    r = submit(client, sphere_ply, params={"wait": 50, "resolution": RES})
    assert r.status_code == 200, r.text
    assert r.json()["status"] == "succeeded" and r.json()["stats"]
    assert r.headers["location"] == f"/v1/reconstructions/{r.json()['id']}"


def test_wait_is_bounded(client, sphere_ply, settings):
    r = submit(client, sphere_ply, params={"wait": 61})
    assert r.status_code == 422
    assert r.json()["error"] == "invalid_request" and "wait" in r.json()["detail"]
    assert _leftovers(settings) == ([], [])


@pytest.mark.parametrize("query, word", [
    ({"kernel": "bogus"}, "kernel"), ({"graph": "mesh"}, "graph"), ({"k": 65}, "k"), ({"k": 0}, "k"),
    ({"bandwidth": "-1"}, "bandwidth"), ({"bandwidth": "nan"}, "bandwidth"), ({"resolution": "8"}, "resolution"),
    ({"resolution": "fine"}, "resolution"), ({"distance": "manhattan"}, "distance"), ({"colour": "red"}, "colour"),
])
def test_bad_parameters_are_422_naming_them(client, sphere_ply, settings, query, word):
    r = submit(client, sphere_ply, params=query)
    assert r.status_code == 422, r.text
    assert r.json()["error"] == "invalid_parameters"
    assert word in r.json()["detail"]
    assert _leftovers(settings) == ([], [])


def test_bad_parameter_in_a_form_field_is_422(client, sphere_ply, settings):
    r = submit(client, sphere_ply, kernel="bogus")
    assert r.status_code == 422
    assert r.json()["error"] == "invalid_parameters" and "kernel" in r.json()["detail"]
    assert _leftovers(settings) == ([], [])


def test_resolution_over_the_limit_is_422_naming_the_limit(make_settings, sphere_ply):
    from fastapi.testclient import TestClient
    from service.main import create_app

    with TestClient(create_app(make_settings(max_resolution=64))) as c:
        for how in ("query", "form"):
            r = submit(c, sphere_ply, params={"resolution": 100} if how == "query" else None,
                       **({"resolution": "100"} if how == "form" else {}))
            assert r.status_code == 422, r.text
            assert r.json() == {"error": "resolution_too_large",
                                "detail": "the requested resolution is 100, over the limit RECON_MAX_RESOLUTION=64",
                                "limit": "RECON_MAX_RESOLUTION", "limit_value": 64, "value": 100}
        assert submit(c, sphere_ply, resolution="64").status_code == 202


def test_upload_over_the_byte_limit_is_413_and_leaves_nothing(make_settings, sphere_ply):
    from fastapi.testclient import TestClient
    from service.main import create_app

    s = make_settings(max_upload_bytes=10_000)
    with TestClient(create_app(s)) as c:
        r = submit(c, sphere_ply)
        assert r.status_code == 413
        body = r.json()
        assert body["error"] == "upload_too_large" and body["limit"] == "RECON_MAX_UPLOAD_BYTES"
        assert body["limit_value"] == 10_000 and body["value"] > 10_000
        # raw body: refused from its Content-Length alone
        r = c.post("/v1/reconstructions", params={"format": "ply"}, content=sphere_ply)
        assert r.status_code == 413 and r.json()["value"] == len(sphere_ply)
        assert _leftovers(s) == ([], [])
        assert c.get("/v1/reconstructions").json()["total"] == 0
        small = ply_ascii(*sphere_cloud(100, rng=2))
        assert len(small) < 10_000
        assert submit(c, small).status_code == 202


def test_too_many_points_is_413_with_the_count(make_settings, sphere_ply):
    from fastapi.testclient import TestClient
    from service.main import create_app

    s = make_settings(max_points=1000)
    with TestClient(create_app(s)) as c:
        r = submit(c, sphere_ply)
        assert r.status_code == 413
        assert r.json() == {"error": "too_many_points",
                            "detail": "the point count the cloud declares is 1500, over the limit RECON_MAX_POINTS=1000",
                            "limit": "RECON_MAX_POINTS", "limit_value": 1000, "value": 1500}
        assert _leftovers(s) == ([], [])


@pytest.mark.parametrize("filename, params", [("cloud.obj", None), ("cloud.ply", {"format": "stl"})])
def test_unsupported_cloud_format_is_415(client, sphere_ply, settings, filename, params):
    r = submit(client, sphere_ply, filename=filename, params=params)
    assert r.status_code == 415
    assert r.json()["error"] == "unsupported_format"
    assert "ply" in r.json()["detail"] and "supported" in r.json()["detail"]
    assert _leftovers(settings) == ([], [])


def test_malformed_cloud_is_422_with_the_readers_message(client, settings):
    bad = b"0 0 0\n1 1 1\n2 2 two\n" + b"3 3 3\n" * 20
    r = submit(client, bad, filename="bad.xyz")
    assert r.status_code == 422
    assert r.json()["error"] == "malformed_cloud"
    from service import library
    from reconstruction.errors import CloudFormatError

    with pytest.raises(CloudFormatError) as info:
        library.read_cloud(bad, format="xyz")
    assert r.json()["detail"] == str(info.value)
    assert "3" in r.json()["detail"]  # names line 3
    assert _leftovers(settings) == ([], [])


def test_truncated_binary_ply_is_422(client, settings):
    p, n = sphere_cloud(200, rng=6)
    data = ply_binary(p, n)[:-100]
    r = submit(client, data, filename="cut.ply")
    assert r.status_code == 422 and r.json()["error"] == "malformed_cloud"
    assert _leftovers(settings) == ([], [])


def test_multipart_without_a_cloud_field_is_422(client, settings, sphere_ply):
    r = client.post("/v1/reconstructions", files={"points": ("a.ply", sphere_ply)})
    assert r.status_code == 422 and r.json()["error"] == "invalid_multipart"
    r = client.post("/v1/reconstructions", data={"format": "ply"}, files={})
    assert r.status_code in (415, 422)
    r = client.post("/v1/reconstructions", content=b"--x\r\nbroken", headers={
        "content-type": "multipart/form-data; boundary=x"})
    assert r.status_code == 422
    assert _leftovers(settings) == ([], [])


# -- reading jobs -------------------------------------------------------------------------------
def test_unknown_job_is_404_everywhere(client):
    for method, path in (("get", ""), ("get", "/mesh"), ("get", "/render"), ("delete", "")):
        r = getattr(client, method)(f"/v1/reconstructions/nope{path}")
        assert r.status_code == 404, (method, path)
        assert r.json() == {"error": "not_found", "detail": "no reconstruction with id 'nope'"}


def test_results_of_an_unfinished_job_are_409(client, sphere_ply):
    state = client.app.state.service
    state.supervisor.stop()  # nothing runs: the job stays queued
    r = submit(client, sphere_ply)
    jid = r.json()["id"]
    assert client.get(f"/v1/reconstructions/{jid}").json()["status"] == "queued"
    for path in ("/mesh", "/mesh?format=obj", "/render", "/render?surface=implicit"):
        m = client.get(f"/v1/reconstructions/{jid}{path}")
        assert m.status_code == 409, path
        assert m.json()["error"] == "not_ready" and m.json()["status"] == "queued"
        assert "queued" in m.json()["detail"]


def test_list_is_newest_first_with_offset_and_cursor_pages(client, sphere_ply):
    state = client.app.state.service
    state.supervisor.stop()
    ids = [submit(client, sphere_ply).json()["id"] for _ in range(5)]
    page = client.get("/v1/reconstructions").json()
    assert [j["id"] for j in page["items"]] == ids[::-1] and page["total"] == 5
    assert page["next_cursor"] is None
    p1 = client.get("/v1/reconstructions", params={"limit": 2}).json()
    assert [j["id"] for j in p1["items"]] == ids[:2:-1] and p1["total"] == 5
    p2 = client.get(p1["next"]).json()
    p3 = client.get("/v1/reconstructions", params={"limit": 2, "cursor": p2["next_cursor"]}).json()
    assert [j["id"] for j in p2["items"] + p3["items"]] == ids[2::-1]
    assert p3["next_cursor"] is None
    off = client.get("/v1/reconstructions", params={"limit": 2, "offset": 3}).json()
    assert [j["id"] for j in off["items"]] == ids[1::-1]
    assert client.get("/v1/reconstructions", params={"status": "queued"}).json()["total"] == 5
    assert client.get("/v1/reconstructions", params={"status": "failed"}).json()["total"] == 0
    for bad in ({"limit": 0}, {"limit": 101}, {"offset": -1}, {"cursor": "abc"}, {"status": "done"},
                {"offset": "99999999999999999999"}, {"cursor": "99999999999999999999"}):
        r = client.get("/v1/reconstructions", params=bad)
        assert r.status_code == 422, bad
        assert r.json()["error"] in ("invalid_request", "invalid_cursor")


# -- results --------------------------------------------------------------------------------------
@pytest.mark.slow
def test_every_mesh_format_downloads_and_loads(client, done):
    from service import library

    ply = trimesh.load(io.BytesIO(client.get(done["links"]["mesh"]["ply"]).content), file_type="ply",
                       process=False)
    assert len(ply.faces) == done["stats"]["triangles"]
    for fmt, url in done["links"]["mesh"].items():
        r = client.get(url)
        assert r.status_code == 200, fmt
        assert r.headers["content-type"].split(";")[0] == library.media_type(fmt)
        assert r.headers["content-disposition"] == f'attachment; filename="ball-{done["id"][:8]}.{fmt}"'
        mesh = trimesh.load(io.BytesIO(r.content), file_type=fmt, force="mesh", process=False)
        assert len(mesh.faces) == len(ply.faces), fmt
        np.testing.assert_allclose(mesh.bounds, ply.bounds, atol=1e-4)
    # converted once, then served from disk
    obj = client.get(done["links"]["mesh"]["obj"]).content
    assert obj == client.get(done["links"]["mesh"]["obj"]).content
    # the OBJ object is named like the download, not after the stored mesh.ply
    names = [line for line in obj.decode().splitlines() if line.startswith("o ")]
    assert names == [f"o ball-{done['id'][:8]}"], names


@pytest.mark.slow
def test_unknown_mesh_format_is_415(client, done):
    r = client.get(done["links"]["self"] + "/mesh", params={"format": "fbx"})
    assert r.status_code == 415 and r.json()["error"] == "unsupported_format" and "glb" in r.json()["detail"]


@pytest.mark.slow
def test_render_png_npy_and_modes(client, done):
    url = done["links"]["render"]
    r = client.get(url, params={"width": 64, "height": 48})
    assert r.status_code == 200 and r.headers["content-type"] == "image/png"
    img = Image.open(io.BytesIO(r.content))
    assert img.size == (64, 48)
    for mode in ("depth", "normal"):
        m = client.get(url, params={"width": 40, "height": 30, "mode": mode})
        assert m.status_code == 200 and Image.open(io.BytesIO(m.content)).size == (40, 30)
    n = client.get(url, params={"width": 32, "height": 24, "format": "npy"})
    assert n.status_code == 200 and n.headers["content-type"] == "application/x-npy"
    depth = np.load(io.BytesIO(n.content))
    assert depth.shape == (24, 32) and depth.dtype == np.float32


@pytest.mark.slow
def test_render_depth_matches_the_unit_sphere(client, done):
    """The cloud is the unit sphere: from distance d the nearest depth is d - 1 (mesh and implicit)."""
    for surface in ("mesh", "implicit"):
        r = client.get(done["links"]["render"], params={"width": 48, "height": 48, "format": "npy",
                                                         "distance": 4.0, "surface": surface})
        assert r.status_code == 200, r.text
        depth = np.load(io.BytesIO(r.content))
        hit = np.isfinite(depth)
        assert hit.any() and not hit.all()
        assert abs(float(depth[hit].min()) - 3.0) < 0.05, surface
        # the sphere covers a disc: angular radius asin(1/4) of the 40 degree field of view
        frac = hit.mean()
        expect = np.pi * (np.tan(np.arcsin(0.25)) / np.tan(np.radians(20))) ** 2 / 4
        assert abs(frac - expect) < 0.06, (surface, frac, expect)


@pytest.mark.slow
def test_render_limits_and_choices(make_settings, sphere_ply):
    from fastapi.testclient import TestClient
    from service.main import create_app

    with TestClient(create_app(make_settings(max_render_pixels=10_000))) as c:
        job = wait_for(c, submit(c, sphere_ply, resolution=str(RES)).json()["id"])
        url = job["links"]["render"]
        r = c.get(url, params={"width": 101, "height": 100})
        assert r.status_code == 422
        assert r.json() == {"error": "render_too_large",
                            "detail": "the render size 101x100 (pixels) is 10100, over the limit "
                                      "RECON_MAX_RENDER_PIXELS=10000",
                            "limit": "RECON_MAX_RENDER_PIXELS", "limit_value": 10000, "value": 10100}
        assert c.get(url, params={"width": 100, "height": 100}).status_code == 200
        r = c.get(url, params={"format": "jpg", "width": 10, "height": 10})
        assert r.status_code == 415 and r.json()["error"] == "unsupported_format"
        for bad in ({"mode": "xray"}, {"surface": "points"}, {"elevation": 90}, {"fov": 0}, {"width": 0},
                    {"distance": -1}, {"distance": 1e-300}, {"distance": 1e300}):
            r = c.get(url, params={"width": 10, "height": 10, **bad})
            assert r.status_code == 422 and r.json()["error"] == "invalid_request", bad


@pytest.mark.slow
def test_implicit_renders_are_cached_per_job(client, done):
    offload = client.app.state.service.offload
    url = done["links"]["render"]
    assert client.get(url, params={"width": 16, "height": 16}).status_code == 200  # loads the mesh
    before = offload.field_builds
    for size in (16, 17):  # two views: the second one is not on disk yet
        assert client.get(url, params={"width": size, "height": size, "surface": "implicit"}).status_code == 200
    assert offload.field_builds - before == 1  # the helper built the field once (it had the mesh)


# -- deleting -------------------------------------------------------------------------------------
@pytest.mark.slow
def test_delete_a_finished_job_removes_it_and_its_files(client, settings, done):
    folder = settings.data_dir / "jobs" / done["id"]
    assert folder.is_dir()
    r = client.delete(done["links"]["self"])
    assert r.status_code == 204 and r.content == b""
    assert not folder.exists()
    assert client.get(done["links"]["self"]).status_code == 404
    assert client.delete(done["links"]["self"]).status_code == 404


def test_delete_a_queued_job_cancels_it(client, settings, sphere_ply):
    client.app.state.service.supervisor.stop()
    jid = submit(client, sphere_ply).json()["id"]
    assert client.delete(f"/v1/reconstructions/{jid}").status_code == 204
    job = client.get(f"/v1/reconstructions/{jid}").json()
    assert job["status"] == "cancelled" and job["error"] == "cancelled by the client"
    assert not (settings.data_dir / "jobs" / jid).exists()
    assert client.get(f"/v1/reconstructions/{jid}/mesh").status_code == 409


# -- samples and metrics ----------------------------------------------------------------------------
def test_samples_are_listed_and_served(client, settings, sphere_ply):
    settings.samples_dir.mkdir()
    (settings.samples_dir / "ball.ply").write_bytes(sphere_ply)
    (settings.samples_dir / "ball.json").write_text('{"description": "a unit sphere", "points": 1500}')
    (settings.samples_dir / "notes.md").write_text("not a cloud")
    items = client.get("/v1/samples").json()["items"]
    assert items == [{"name": "ball.ply", "format": "ply", "bytes": len(sphere_ply), "description": "a unit sphere",
                      "meta": {"description": "a unit sphere", "points": 1500}, "url": "/v1/samples/ball.ply"}]
    r = client.get("/v1/samples/ball.ply")
    assert r.status_code == 200 and r.content == sphere_ply
    for name in ("notes.md", "ball.json", "nope.ply", "..%2Fjobs.sqlite3"):
        r = client.get(f"/v1/samples/{name}")
        assert r.status_code == 404 and r.json()["error"] == "not_found", name


def test_samples_of_the_repository(make_settings):
    """The default samples folder is the repository's sample_clouds/; each cloud comes with its sidecar."""
    import json
    from pathlib import Path

    from fastapi.testclient import TestClient
    from service.main import create_app
    from service.settings import Settings

    repo = Path(__file__).resolve().parents[2] / "sample_clouds"
    assert Settings().samples_dir == repo
    s = make_settings(samples_dir=repo)
    with TestClient(create_app(s)) as c:
        items = c.get("/v1/samples").json()["items"]
    clouds = sorted(p.name for p in repo.glob("*") if p.suffix in (".ply", ".xyz"))
    assert [i["name"] for i in items] == clouds
    for item in items:
        side = repo / (Path(item["name"]).stem + ".json")
        if side.exists():
            assert item["meta"] == json.loads(side.read_text())
            assert item["description"] == item["meta"].get("description")


def _metric(text: str, name: str, **labels) -> float:
    from prometheus_client.parser import text_string_to_metric_families

    for family in text_string_to_metric_families(text):  # labels in any order
        for s in family.samples:
            if s.name == name and s.labels == labels:
                return s.value
    raise AssertionError(f"{name}{labels} not in metrics")


@pytest.mark.slow
def test_metrics_count_jobs_uploads_and_durations(client, sphere_ply):
    jobs = [submit(client, sphere_ply, resolution=str(RES)).json()["id"] for _ in range(2)]
    for j in jobs:
        wait_for(client, j)
    assert submit(client, b"garbage\x00\x01", filename="x.ply").status_code == 422
    # the supervisor observes durations when it reaps the worker; give it a tick
    import time

    deadline = time.monotonic() + 10
    while True:
        r = client.get("/metrics")
        text = r.text
        if _metric(text, "recon_job_duration_seconds_count", status="succeeded") == 2 or time.monotonic() > deadline:
            break
        time.sleep(0.1)
    assert r.headers["content-type"].startswith("text/plain; version=0.0.4")
    assert _metric(text, "recon_jobs", state="succeeded") == 2
    assert _metric(text, "recon_jobs", state="queued") == 0
    assert _metric(text, "recon_upload_bytes_total") == 2 * len(sphere_ply)
    assert _metric(text, "recon_uploads_total") == 2
    assert _metric(text, "recon_uploads_rejected_total", reason="malformed_cloud") == 1
    assert _metric(text, "recon_job_duration_seconds_count", status="succeeded") == 2
    assert _metric(text, "recon_job_duration_seconds_bucket", status="succeeded", le="+Inf") == 2
    assert _metric(text, "recon_stage_duration_seconds_count", stage="reading") == 2
    assert "# TYPE recon_jobs gauge" in text and "# TYPE recon_job_duration_seconds histogram" in text


# -- one handler for library errors -------------------------------------------------------------------
def test_library_errors_become_json_answers():
    from fastapi import FastAPI
    from fastapi.testclient import TestClient

    from reconstruction.errors import CloudFormatError, EmptySurfaceError
    from service.errors import install_handlers

    app = FastAPI()
    install_handlers(app)

    @app.get("/format")
    def _f():
        raise CloudFormatError("PLY header line 2: bad format line")

    @app.get("/empty")
    def _e():
        raise EmptySurfaceError("no zero crossing")

    @app.get("/boom")
    def _b():
        raise RuntimeError("kaput")

    c = TestClient(app, raise_server_exceptions=False)
    assert c.get("/format").status_code == 422
    assert c.get("/format").json() == {"error": "malformed_cloud", "detail": "PLY header line 2: bad format line"}
    assert c.get("/empty").json() == {"error": "EmptySurfaceError", "detail": "no zero crossing"}
    r = c.get("/boom")
    assert r.status_code == 500 and r.json()["error"] == "internal_error"
    assert "kaput" not in r.text and "RuntimeError" not in r.text and r.json()["request_id"] in r.json()["detail"]
    assert c.get("/missing").json()["error"] == "not_found"


def test_a_cloud_the_pipeline_cannot_mesh_fails_with_its_message(client):
    """Twelve points at two places: a well-formed file, accepted, then the pipeline finds too few distinct
    points; the job says so in the library's words."""
    from reconstruction.cloud import PointCloud
    from reconstruction.errors import ReconstructionError
    from reconstruction.pipeline import reconstruct

    pts = np.repeat([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]], 6, axis=0)
    with pytest.raises(ReconstructionError) as info:
        reconstruct(PointCloud(pts), resolution=RES)
    r = submit(client, xyz_text(pts), filename="two.xyz", resolution=str(RES))
    assert r.status_code == 202, r.text
    job = wait_for(client, r.json()["id"])
    assert job["status"] == "failed"
    assert job["error"] == f"{type(info.value).__name__}: {info.value}"
    assert client.get(job["links"]["mesh"]["ply"]).status_code == 409


@pytest.mark.slow
def test_points_of_a_finished_job_are_the_uploaded_cloud_as_float32(client, done, sphere_ply):
    from reconstruction.io import read_cloud

    assert done["links"]["points"] == f"/v1/reconstructions/{done['id']}/points"
    r = client.get(done["links"]["points"])
    assert r.status_code == 200 and r.headers["content-type"] == "application/octet-stream"
    got = np.frombuffer(r.content, dtype="<f4").reshape(-1, 3)
    want = read_cloud(sphere_ply, format="ply").points
    assert got.shape == want.shape == (1500, 3)
    np.testing.assert_array_equal(got, want.astype(np.float32))
    assert client.get("/v1/reconstructions/" + "0" * 32 + "/points").status_code == 404



@pytest.mark.slow
def test_a_sample_clouds_job_has_an_error_picture_and_another_has_none(client, settings, done):
    import shutil

    from PIL import Image

    root = settings.samples_dir
    root.mkdir(parents=True, exist_ok=True)
    src = Path(__file__).resolve().parents[2] / "sample_clouds"
    for name in ("torus.ply", "torus.json"):
        shutil.copy(src / name, root / name)
    r = submit(client, (root / "torus.ply").read_bytes(), filename="mine.ply", resolution="64")
    job = wait_for(client, r.json()["id"])
    assert job["status"] == "succeeded", job
    pic = client.get(f"/v1/reconstructions/{job['id']}/error.png")
    assert pic.status_code == 200 and pic.headers["content-type"] == "image/png"
    assert Image.open(io.BytesIO(pic.content)).size[0] > 800
    # The sphere of `done` is no sample (its bytes match none): no truth, a clear 404.
    none = client.get(f"/v1/reconstructions/{done['id']}/error.png")
    assert none.status_code == 404 and none.json()["error"] == "no_truth"
