"""Hardening of the upload route (issue 10): the byte limit covers the whole request, a form has a
part cap, a truncated body is never accepted, a wrong content type is named, error bodies stay short
and echo client strings clipped, and non-finite numbers are refused by name."""
from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

from service.main import create_app
from service.uploads import MAX_FORM_PARTS

from conftest import submit
from service_asgi import drive as _drive
from service_clouds import ply_ascii, sphere_cloud

CHUNK = 64 * 1024
MB = 1 << 20
CT_FORM = b"multipart/form-data; boundary=bnd"


# -- helpers ------------------------------------------------------------------------------------
def _part(name: str, data: bytes, filename: str | None = None, boundary: str = "bnd") -> bytes:
    disp = f'form-data; name="{name}"' + (f'; filename="{filename}"' if filename is not None else "")
    head = f"--{boundary}\r\nContent-Disposition: {disp}\r\n"
    if filename is not None:
        head += "Content-Type: application/octet-stream\r\n"
    return head.encode() + b"\r\n" + data + b"\r\n"


def _end(boundary: str = "bnd") -> bytes:
    return f"--{boundary}--\r\n".encode()


def _xyz(n: int, seed: int = 0) -> bytes:
    pts = np.random.default_rng(seed).normal(size=(n, 3))
    pts /= np.linalg.norm(pts, axis=1, keepdims=True)
    return ("\n".join(f"{x:.6f} {y:.6f} {z:.6f}" for x, y, z in pts) + "\n").encode()


def _rechunk(body: bytes, size: int = CHUNK):
    return [body[i:i + size] for i in range(0, len(body), size)]


def _leftovers(s):
    return list((s.data_dir / "tmp").iterdir()), list((s.data_dir / "jobs").iterdir())


@pytest.fixture
def limited(make_settings):
    """A client with a 1 MB upload limit and no workers running (jobs stay queued)."""
    s = make_settings(max_upload_bytes=MB)
    with TestClient(create_app(s)) as c:
        c.app.state.service.supervisor.stop()
        yield c, s


# -- 1. the limit covers the whole request ------------------------------------------------------
def test_text_fields_count_against_the_upload_limit(limited):
    c, s = limited
    cloud = _xyz(2000)  # ~80 KB, well under the limit on its own
    fields = b"".join(_part(f"f{i}", b"x" * 60_000) for i in range(40))  # 2.4 MB of text fields
    body = _part("cloud", cloud, "c.xyz") + fields + _end()
    status, out, raw, read = _drive(c, _rechunk(body), [(b"content-type", CT_FORM)])
    assert status == 413 and out["error"] == "upload_too_large", out
    assert out["limit"] == "RECON_MAX_UPLOAD_BYTES" and out["limit_value"] == MB and out["value"] > MB
    assert read <= MB + CHUNK
    assert _leftovers(s) == ([], [])


def test_declared_length_counts_the_whole_multipart_body(limited):
    c, s = limited
    body = _part("cloud", b"1 2 3\n" * 100, "c.xyz") + _part("pad", b"p" * 60_000) * 18 + _end()
    assert len(body) > MB
    status, out, raw, read = _drive(c, _rechunk(body), [(b"content-type", CT_FORM),
                                                        (b"content-length", str(len(body)).encode())])
    assert status == 413 and out["error"] == "upload_too_large" and out["value"] == len(body)
    assert read == 0


def test_a_form_over_the_part_cap_is_413_and_parsing_stops(limited):
    c, s = limited
    parts = [_part("cloud", _xyz(500), "c.xyz")] + [_part(f"f{i}", b"1") for i in range(MAX_FORM_PARTS)]
    head = b"".join(parts)
    tail = b"".join(_part(f"g{i}", b"1") for i in range(20_000)) + _end()
    # small chunks: the app must stop pulling right after the part over the cap
    status, out, raw, read = _drive(c, _rechunk(head + tail, 256), [(b"content-type", CT_FORM)])
    assert status == 413 and out["error"] == "too_many_fields", out
    assert str(MAX_FORM_PARTS) in out["detail"] and out["limit_value"] == MAX_FORM_PARTS
    assert read <= len(head) + 2 * 256
    assert len(raw) < 400
    assert _leftovers(s) == ([], [])


def test_a_form_at_the_part_cap_is_accepted(limited):
    c, s = limited
    known = ["graph", "kernel", "resolution", "format"]
    vals = {"graph": b"knn", "kernel": b"gauss", "resolution": b"20", "format": b"xyz"}
    # duplicates of known fields (the last wins) fill the form up to the cap exactly
    names = [known[i % len(known)] for i in range(MAX_FORM_PARTS - 1)]
    body = _part("cloud", _xyz(500), "c") + b"".join(_part(n, vals[n]) for n in names) + _end()
    status, out, raw, read = _drive(c, _rechunk(body), [(b"content-type", CT_FORM)])
    assert status == 202, out
    job = c.get(out["links"]["self"]).json()
    assert job["parameters"]["graph"] == "knn" and job["parameters"]["resolution"] == 20
    assert job["upload"]["format"] == "xyz"


def _vm_rss() -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024
    return 0


def test_100_mb_of_small_fields_is_cut_off_without_growing_memory(limited):
    c, s = limited
    total = 100 * MB
    produced = {"bytes": 0}

    def body():
        yield _part("cloud", b"1 2 3\n4 5 6\n7 8 9\n", "c.xyz")
        i = 0
        while produced["bytes"] < total:
            chunk = b"".join(_part(f"field{i + j}", b"v" * 10) for j in range(1000))
            i += 1000
            produced["bytes"] += len(chunk)
            yield chunk
        yield _end()

    peak = {"rss": _vm_rss()}
    base = peak["rss"]
    stop = threading.Event()

    def sample():
        while not stop.is_set():
            peak["rss"] = max(peak["rss"], _vm_rss())
            time.sleep(0.005)

    t = threading.Thread(target=sample, daemon=True)
    t.start()
    try:
        status, out, raw, read = _drive(c, body(), [(b"content-type", CT_FORM)])
    finally:
        stop.set()
        t.join()
    assert status == 413 and out["error"] in ("too_many_fields", "upload_too_large"), out
    assert read <= MB + CHUNK and produced["bytes"] <= MB + CHUNK  # the server stopped reading
    assert len(raw) < 1024
    assert peak["rss"] - base < 32 * MB
    assert _leftovers(s) == ([], [])


# -- short error bodies -------------------------------------------------------------------------
def test_unknown_fields_error_is_short_and_names_a_few(limited):
    c, s = limited
    n = MAX_FORM_PARTS - 1
    fields = b"".join(_part(f"unknown{i:03d}_" + "z" * 3000, b"1") for i in range(n))
    body = _part("cloud", b"1 2 3\n", "c.xyz") + fields + _end()
    status, out, raw, read = _drive(c, _rechunk(body), [(b"content-type", CT_FORM)])
    assert status == 422 and out["error"] == "invalid_parameters", out
    assert len(raw) < 1024, len(raw)
    assert "unknown000_" in out["detail"] and f"and {n - 5} more" in out["detail"]
    assert "unknown005_" not in out["detail"]
    assert _leftovers(s) == ([], [])


def test_unknown_query_parameters_error_is_short(client):
    params = {f"q{i}": "1" for i in range(500)}
    r = client.post("/v1/reconstructions", params=params, content=b"1 2 3\n")
    assert r.status_code == 422 and r.json()["error"] == "invalid_parameters"
    assert len(r.content) < 1024 and "and 495 more" in r.json()["detail"]


def test_long_client_strings_are_clipped_in_errors(client, sphere_ply):
    long = "a" * 50_000
    for params in ({"kernel": long}, {"resolution": long}, {"format": long}, {long: "1"}):
        r = client.post("/v1/reconstructions", params=params, content=sphere_ply)
        assert r.status_code in (415, 422), r.text[:300]
        assert len(r.content) < 1024, (list(params)[0][:10], len(r.content))
    r = submit(client, sphere_ply, filename="c." + "q" * 3000)
    assert r.status_code == 415 and len(r.content) < 1024


def test_an_unexpected_file_field_name_is_clipped(limited):
    c, s = limited
    body = _part("x" * 3000, b"1 2 3\n", "c.xyz") + _end()
    status, out, raw, read = _drive(c, _rechunk(body), [(b"content-type", CT_FORM)])
    assert status == 422 and out["error"] == "invalid_multipart" and len(raw) < 400


# -- 2. truncated bodies ------------------------------------------------------------------------
@pytest.mark.parametrize("where", ["half", "in_final_boundary", "before_final_boundary", "in_headers"])
def test_a_multipart_body_without_its_closing_boundary_is_422(limited, where):
    c, s = limited
    cloud = _xyz(20_000)[:900_000]
    body = _part("cloud", cloud, "c.xyz") + _part("resolution", b"20") + _end()
    cut = {"half": len(body) // 2, "in_final_boundary": len(body) - 4,
           "before_final_boundary": len(body) - len(_end()),
           "in_headers": len(_part("cloud", cloud, "c.xyz")) + 20}[where]
    status, out, raw, read = _drive(c, _rechunk(body[:cut]), [(b"content-type", CT_FORM)])
    assert status == 422 and out["error"] == "invalid_multipart", out
    assert "closing boundary" in out["detail"]
    assert _leftovers(s) == ([], [])
    assert c.get("/v1/reconstructions").json()["total"] == 0


def test_a_complete_multipart_body_with_an_epilogue_is_accepted(limited):
    c, s = limited
    body = _part("cloud", _xyz(300), "c.xyz") + _end() + b"epilogue\r\n"
    status, out, raw, read = _drive(c, _rechunk(body), [(b"content-type", CT_FORM)])
    assert status == 202, out


def test_a_raw_body_shorter_than_its_content_length_is_rejected(limited):
    c, s = limited
    data = _xyz(5000)
    status, out, raw, read = _drive(c, _rechunk(data[: len(data) // 2]),
                                    [(b"content-type", b"application/octet-stream"),
                                     (b"content-length", str(len(data)).encode())], b"format=xyz")
    assert status == 400 and out["error"] == "incomplete_body", out
    assert str(len(data)) in out["detail"]
    assert _leftovers(s) == ([], [])
    assert c.get("/v1/reconstructions").json()["total"] == 0


def test_a_raw_body_cut_by_a_disconnect_is_rejected(limited):
    c, s = limited
    data = _xyz(5000)
    chunks = _rechunk(data[: len(data) // 2]) + [None]  # then http.disconnect, never more_body=False
    status_box = {}

    async def run():
        it = iter(chunks)
        sent = []

        async def receive():
            cur = next(it, None)
            if cur is None:
                return {"type": "http.disconnect"}
            return {"type": "http.request", "body": cur, "more_body": True}

        async def send(m):
            sent.append(m)

        scope = {"type": "http", "asgi": {"version": "3.0"}, "http_version": "1.1", "method": "POST",
                 "scheme": "http", "path": "/v1/reconstructions", "raw_path": b"/v1/reconstructions",
                 "query_string": b"format=xyz", "headers": [(b"content-length", str(len(data)).encode())],
                 "client": ("127.0.0.1", 1), "server": ("t", 80), "root_path": "", "app": c.app, "state": {}}
        await c.app(scope, receive, send)
        status_box["s"] = next((m["status"] for m in sent if m["type"] == "http.response.start"), None)

    c.portal.call(run)
    assert status_box["s"] in (None, 400)
    assert _leftovers(s) == ([], [])
    assert c.get("/v1/reconstructions").json()["total"] == 0


# -- 3. content types ---------------------------------------------------------------------------
@pytest.mark.parametrize("ctype", [b"application/x-www-form-urlencoded", b"multipart/mixed; boundary=bnd",
                                   b"multipart/related; boundary=bnd", b"application/json", b"image/png"])
def test_a_body_of_the_wrong_content_type_is_415_naming_it(limited, ctype):
    c, s = limited
    body = _part("cloud", _xyz(300), "c.xyz") + _end()
    status, out, raw, read = _drive(c, _rechunk(body), [(b"content-type", ctype)])
    assert status == 415 and out["error"] == "unsupported_media_type", out
    d = out["detail"]
    assert ctype.split(b";")[0].decode() in d and "multipart/form-data" in d and "'cloud'" in d
    assert "application/octet-stream" in d and "format" in d
    assert read == 0
    assert _leftovers(s) == ([], [])


@pytest.mark.parametrize("ctype", [None, b"text/plain", b"application/octet-stream"])
def test_a_form_sent_as_a_raw_body_is_415(limited, ctype):
    c, s = limited
    body = _part("cloud", _xyz(300), "c.xyz") + _end()
    headers = [] if ctype is None else [(b"content-type", ctype)]
    status, out, raw, read = _drive(c, _rechunk(body), headers, b"format=xyz")
    assert status == 415 and out["error"] == "unsupported_media_type", out
    assert "multipart/form-data" in out["detail"]
    assert _leftovers(s) == ([], [])


@pytest.mark.parametrize("ctype", [None, "application/octet-stream", "text/plain; charset=utf-8",
                                   "application/x-ply", "Application/Octet-Stream"])
def test_raw_bodies_of_the_accepted_types_are_taken(limited, ctype):
    c, s = limited
    data = ply_ascii(*sphere_cloud(300, rng=3))
    headers = {} if ctype is None else {"content-type": ctype}
    r = c.post("/v1/reconstructions", params={"format": "ply"}, content=data, headers=headers)
    assert r.status_code == 202, r.text


def test_format_is_echoed_as_given(client, sphere_ply, settings):
    r = client.post("/v1/reconstructions", params={"format": "../../x"}, content=sphere_ply)
    assert r.status_code == 415 and r.json()["error"] == "unsupported_format"
    assert "'../../x'" in r.json()["detail"]
    r = submit(client, sphere_ply, format="..ply")
    assert r.status_code == 415 and "'..ply'" in r.json()["detail"]
    r = client.post("/v1/reconstructions", params={"format": ".ply"}, content=sphere_ply)
    assert r.status_code == 415 and "'.ply'" in r.json()["detail"]
    r = client.post("/v1/reconstructions", params={"format": "PLY"}, content=sphere_ply)
    assert r.status_code == 202, r.text
    assert client.get(r.json()["links"]["self"]).json()["upload"]["format"] == "ply"
    assert _leftovers(settings)[0] == []


# -- non-finite numbers -------------------------------------------------------------------------
@pytest.mark.parametrize("query", ["azimuth=nan", "azimuth=inf", "elevation=nan", "elevation=-inf",
                                   "distance=inf", "distance=nan", "fov=nan", "fov=inf"])
def test_render_refuses_non_finite_numbers_by_name(client, query):
    r = client.get(f"/v1/reconstructions/nope/render?{query}")
    assert r.status_code == 422, r.text
    name = query.split("=")[0]
    assert r.json()["error"] == "invalid_request"
    assert name in r.json()["detail"] and "finite" in r.json()["detail"]
    assert "less than" not in r.json()["detail"] and "greater than" not in r.json()["detail"]


@pytest.mark.parametrize("query", ["width=nan", "height=inf"])
def test_render_refuses_non_finite_sizes(client, query):
    r = client.get(f"/v1/reconstructions/nope/render?{query}")
    assert r.status_code == 422 and query.split("=")[0] in r.json()["detail"]


@pytest.mark.parametrize("name, value, word", [
    ("bandwidth", "nan", "finite"), ("bandwidth", "inf", "finite"), ("min_fragment", "nan", "finite"),
    ("min_fragment", "-inf", "finite"), ("resolution", "inf", "integer"), ("resolution", "nan", "integer"),
    ("k", "inf", "integer"), ("support_points", "nan", "integer")])
def test_non_finite_parameters_are_one_clear_422(client, sphere_ply, name, value, word):
    for how in ("query", "form"):
        r = (client.post("/v1/reconstructions", params={"format": "ply", name: value}, content=sphere_ply)
             if how == "query" else submit(client, sphere_ply, **{name: value}))
        assert r.status_code == 422 and r.json()["error"] == "invalid_parameters", r.text
        d = r.json()["detail"]
        assert d.startswith(f"{name}: ") and d.count(f"{name}:") == 1, d
        assert word in d and repr(value) in d
