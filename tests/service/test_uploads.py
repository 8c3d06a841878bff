"""Streaming uploads: cut off while streaming at the byte limit, multipart parsed like Starlette does."""
from __future__ import annotations

import hashlib

import numpy as np
import pytest
from fastapi.testclient import TestClient
from hypothesis import given, settings as hsettings, strategies as st

from service.main import create_app
from service_asgi import drive

CHUNK = 64 * 1024
LIMIT = 200_000


def _multipart(boundary: str, parts: list[tuple[str, str | None, bytes]]) -> bytes:
    out = b""
    for name, filename, data in parts:
        disp = f'form-data; name="{name}"' + (f'; filename="{filename}"' if filename is not None else "")
        out += f"--{boundary}\r\nContent-Disposition: {disp}\r\n".encode()
        if filename is not None:
            out += b"Content-Type: application/octet-stream\r\n"
        out += b"\r\n" + data + b"\r\n"
    return out + f"--{boundary}--\r\n".encode()


def _call(client, body: bytes, headers: list[tuple[bytes, bytes]], query: bytes = b""):
    """Drive the ASGI app directly, feeding the body in 64 KiB chunks; return (status, json, bytes read)."""
    chunks = [body[i:i + CHUNK] for i in range(0, len(body), CHUNK)] or [b""]
    status, out, _, read = drive(client, chunks, headers, query)
    return status, out, read


@pytest.fixture
def small_client(make_settings):
    s = make_settings(max_upload_bytes=LIMIT)
    with TestClient(create_app(s)) as c:
        c.app.state.service.supervisor.stop()
        yield c, s


def _empty(s) -> bool:
    return not any((s.data_dir / "tmp").iterdir()) and not any((s.data_dir / "jobs").iterdir())


def test_multipart_upload_is_cut_off_while_streaming(small_client):
    c, s = small_client
    big = b"1 2 3\n" * 1_000_000  # 6 MB
    body = _multipart("xyzzy", [("format", None, b"xyz"), ("cloud", "big.xyz", big)])
    # no Content-Length: the server cannot refuse up front, it must count while reading
    status, out, read = _call(c, body, [(b"content-type", b"multipart/form-data; boundary=xyzzy")])
    assert status == 413 and out["error"] == "upload_too_large"
    assert out["limit"] == "RECON_MAX_UPLOAD_BYTES" and out["limit_value"] == LIMIT and out["value"] > LIMIT
    assert read <= LIMIT + 2 * CHUNK < len(body) / 10
    assert _empty(s)


def test_raw_upload_is_cut_off_while_streaming(small_client):
    c, s = small_client
    body = b"1 2 3\n" * 1_000_000
    status, out, read = _call(c, body, [(b"content-type", b"application/octet-stream")], b"format=xyz")
    assert status == 413 and out["value"] > LIMIT
    assert read <= LIMIT + CHUNK
    assert _empty(s)


def test_declared_length_over_the_limit_is_refused_before_reading(small_client):
    c, s = small_client
    body = b"1 2 3\n" * 100_000
    status, out, read = _call(c, body, [(b"content-type", b"application/octet-stream"),
                                        (b"content-length", str(len(body)).encode())], b"format=xyz")
    assert status == 413 and out["value"] == len(body) and read == 0
    assert _empty(s)


def test_a_streamed_upload_under_the_limit_is_stored_whole(small_client):
    c, s = small_client
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(5000, 3))
    data = ("\n".join(f"{x:.6f} {y:.6f} {z:.6f}" for x, y, z in pts) + "\n").encode()
    assert CHUNK < len(data) < LIMIT
    body = _multipart("b0undary", [("cloud", "p.xyz", data), ("resolution", None, b"20")])
    status, out, read = _call(c, body, [(b"content-type", b"multipart/form-data; boundary=b0undary")])
    assert status == 202, out
    assert read == len(body)
    job = c.get(out["links"]["self"]).json()
    assert job["upload"]["sha256"] == hashlib.sha256(data).hexdigest()
    assert job["upload"]["bytes"] == len(data) and job["parameters"]["resolution"] == 20
    assert (s.data_dir / "jobs" / out["id"] / "cloud.xyz").read_bytes() == data


def test_client_disconnect_mid_upload_leaves_nothing(small_client):
    c, s = small_client

    async def run():
        n = {"i": 0}

        async def receive():
            n["i"] += 1
            if n["i"] <= 2:
                return {"type": "http.request", "body": b"1 2 3\n" * 1000, "more_body": True}
            return {"type": "http.disconnect"}

        async def send(message):
            pass

        scope = {"type": "http", "asgi": {"version": "3.0"}, "http_version": "1.1", "method": "POST",
                 "scheme": "http", "path": "/v1/reconstructions", "raw_path": b"/v1/reconstructions",
                 "query_string": b"format=xyz", "headers": [], "client": ("127.0.0.1", 1),
                 "server": ("t", 80), "root_path": "", "app": c.app, "state": {}}
        await c.app(scope, receive, send)

    c.portal.call(run)
    assert _empty(s)
    assert c.get("/v1/reconstructions").json()["total"] == 0


@hsettings(max_examples=15, deadline=None)
@given(data=st.binary(min_size=0, max_size=3000), fields=st.dictionaries(
    st.sampled_from(["format", "resolution", "kernel"]), st.text("abc0123456789", max_size=8), max_size=3),
    cloud_first=st.booleans())
def test_multipart_parser_agrees_with_starlette(data, fields, cloud_first):
    """Our streaming parser returns the same file bytes and fields as Starlette's own form parser."""
    import anyio

    from service.uploads import receive_upload

    parts = [(k, None, v.encode()) for k, v in fields.items()]
    parts = ([("cloud", "c.xyz", data)] + parts) if cloud_first else (parts + [("cloud", "c.xyz", data)])
    body = _multipart("----hyp", parts)

    def request():
        return _chunked_request(body, b"multipart/form-data; boundary=----hyp", 777)

    import tempfile
    from pathlib import Path

    async def both():
        with tempfile.TemporaryDirectory() as d:
            up = await receive_upload(request(), Path(d) / "u.part", max_bytes=10_000)
            ours = ((Path(d) / "u.part").read_bytes(), up.filename, up.fields, up.sha256)
        form = await request().form()
        theirs_file = await form["cloud"].read()
        theirs = (theirs_file, form["cloud"].filename, {k: v for k, v in form.items() if k != "cloud"},
                  hashlib.sha256(theirs_file).hexdigest())
        return ours, theirs

    ours, theirs = anyio.run(both)
    assert ours == theirs


# -- issue 10: the limit covers the whole body; a truncated form is never accepted ----------------
def _chunked_request(body: bytes, ctype: bytes, chunk: int, headers: tuple = ()):
    """A Starlette request whose body arrives in `chunk`-byte pieces, then a disconnect."""
    from starlette.requests import Request

    chunks = [body[i:i + chunk] for i in range(0, len(body), chunk)] or [b""]
    it = iter(enumerate(chunks))

    async def receive():
        try:
            i, c = next(it)
        except StopIteration:
            return {"type": "http.disconnect"}
        return {"type": "http.request", "body": c, "more_body": i < len(chunks) - 1}

    scope = {"type": "http", "method": "POST", "query_string": b"",
             "headers": [(b"content-type", ctype), *headers]}
    return Request(scope, receive)


def _direct(body: bytes, *, max_bytes: int, ctype: bytes = b"multipart/form-data; boundary=----hyp",
            chunk: int = 777, headers: tuple = ()):
    """receive_upload on `body` fed in `chunk`-byte pieces; (Upload, file bytes) or the ApiError raised."""
    import tempfile
    from pathlib import Path

    import anyio

    from service.errors import ApiError
    from service.uploads import receive_upload

    async def go():
        with tempfile.TemporaryDirectory() as d:
            tmp = Path(d) / "u.part"
            try:
                up = await receive_upload(_chunked_request(body, ctype, chunk, headers), tmp, max_bytes=max_bytes)
            except ApiError as exc:
                assert not tmp.exists(), "a rejected upload left its temporary file"
                return exc
            return up, tmp.read_bytes()

    return anyio.run(go)


def test_the_byte_limit_counts_the_whole_body_not_only_the_cloud():
    from service.errors import ApiError

    cloud = b"1 2 3\n" * 50
    body = _multipart("----hyp", [("cloud", "c.xyz", cloud), ("resolution", None, b"32"),
                                  ("kernel", None, b"gauss")])
    up, data = _direct(body, max_bytes=len(body))
    assert data == cloud and up.nbytes == len(cloud)  # nbytes is still the cloud's size
    err = _direct(body, max_bytes=len(body) - 1)
    assert isinstance(err, ApiError) and err.status == 413 and err.error == "upload_too_large"
    assert err.extra["value"] > len(body) - 1 and len(cloud) < len(body) - 1


@hsettings(max_examples=40, deadline=None)
@given(data=st.binary(min_size=1, max_size=2000), cut=st.floats(0, 1), chunk=st.integers(1, 900),
       field_last=st.booleans())
def test_every_truncation_of_a_form_is_rejected(data, cut, chunk, field_last):
    """A form cut anywhere before its closing boundary ('--boundary--') is refused, never stored."""
    from service.errors import ApiError

    parts = [("cloud", "c.xyz", data), ("resolution", None, b"32")]
    body = _multipart("----hyp", parts if field_last else parts[::-1])
    whole = len(body) - 2  # the CRLF after the closing boundary is optional
    n = int(cut * (whole - 1))
    out = _direct(body[:n], max_bytes=10_000, chunk=chunk)
    assert isinstance(out, ApiError) and out.status == 422, out
    assert out.error in ("invalid_multipart", "missing_cloud")
    up, got = _direct(body[:whole], max_bytes=10_000, chunk=chunk)
    assert got == data and up.fields == {"resolution": "32"}


def test_a_raw_body_short_of_its_content_length_is_400():
    from service.errors import ApiError

    data = b"1 2 3\n" * 100
    err = _direct(data[:-6], max_bytes=10_000, ctype=b"application/octet-stream",
                  headers=((b"content-length", str(len(data)).encode()),))
    assert isinstance(err, ApiError) and err.status == 400 and err.error == "incomplete_body"
    up, got = _direct(data, max_bytes=10_000, ctype=b"application/octet-stream",
                      headers=((b"content-length", str(len(data)).encode()),))
    assert got == data


def test_a_form_under_another_content_type_is_415_before_reading():
    from service.errors import ApiError

    body = _multipart("----hyp", [("cloud", "c.xyz", b"1 2 3\n")])
    for ctype in (b"application/x-www-form-urlencoded", b"multipart/mixed; boundary=----hyp", b"text/plain",
                  b"application/octet-stream"):
        err = _direct(body, max_bytes=10_000, ctype=ctype)
        assert isinstance(err, ApiError) and err.status == 415 and err.error == "unsupported_media_type", ctype
        assert "multipart/form-data" in err.detail and "'cloud'" in err.detail


@pytest.mark.parametrize("chunk", [1, 3, 7, 40])
def test_a_header_name_split_across_chunks_is_read_whole(chunk):
    """A chunk boundary inside 'Content-Disposition' once lost the part's name (the cloud, or a field)."""
    body = _multipart("----hyp", [("resolution", None, b"32"), ("cloud", "c.xyz", b"1 2 3\n"),
                                  ("kernel", None, b"gauss")])
    up, got = _direct(body, max_bytes=10_000, chunk=chunk)
    assert got == b"1 2 3\n" and up.filename == "c.xyz" and up.fields == {"resolution": "32", "kernel": "gauss"}
