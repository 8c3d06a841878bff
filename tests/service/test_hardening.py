"""Issue 10: the web process stays small (parsing, fields and renders run in helper processes
with a time limit), jobs have a time limit, slow clients are cut off, a 500 names a request
id and no exception, a full disk answers 507."""
from __future__ import annotations

import asyncio
import errno
import logging
import os
import socket
import sqlite3
import time

import httpx
import pytest
from fastapi.testclient import TestClient

import service_fakelib as fakelib
from conftest import submit, wait_for
from service.errors import ApiError
from service.main import create_app
from service.offload import Offload
from service_server import Server, alive


def _alive(pid: int) -> bool:
    return alive(pid)


# -- the helper pool ------------------------------------------------------------------------------
class _Request:
    """Stands in for a Starlette request: disconnects after `after_s`."""

    def __init__(self, after_s: float):
        self.t = time.monotonic() + after_s

    async def is_disconnected(self) -> bool:
        return time.monotonic() > self.t


def _pool(**kw) -> Offload:
    return Offload(1, start_method="forkserver", tasks="service_slowtasks", **kw)


def test_a_task_past_the_time_limit_is_stopped_and_its_helper_replaced():
    pool = _pool(timeout_s=0.5)

    async def go():
        first = await pool.run("pid")
        t0 = time.monotonic()
        with pytest.raises(ApiError) as e:
            await pool.run("sleep", 30)
        took = time.monotonic() - t0
        second = await pool.run("pid")
        return first, took, e.value, second

    try:
        first, took, err, second = asyncio.run(go())
    finally:
        pool.close()
    assert err.status == 503 and err.error == "render_timeout" and "RECON_RENDER_TIMEOUT_S=0.5" in err.detail
    assert took < 5
    assert not _alive(first) and second != first  # the busy helper was killed, a new one serves


def test_a_client_that_leaves_stops_its_task():
    from starlette.requests import ClientDisconnect

    pool = _pool(timeout_s=60)

    async def go():
        helper = await pool.run("pid")
        t0 = time.monotonic()
        with pytest.raises(ClientDisconnect):
            await pool.run("sleep", 30, request=_Request(0.3))
        return helper, time.monotonic() - t0

    try:
        helper, took = asyncio.run(go())
    finally:
        pool.close()
    assert took < 5 and not _alive(helper)


def test_a_helper_that_dies_answers_503_and_is_replaced():
    pool = _pool(timeout_s=30)

    async def go():
        with pytest.raises(ApiError) as e:
            await pool.run("crash")
        return e.value, await pool.run("cached", "a"), await pool.run("cached", "a")

    try:
        err, misses1, misses2 = asyncio.run(go())
    finally:
        pool.close()
    assert err.status == 503 and err.error == "helper_failed" and "exit code 7" in err.detail
    assert misses1 == misses2 == 1  # the helper keeps its cache between tasks


# -- the web process never parses, builds a field or ray casts ----------------------------------
@pytest.mark.slow
def test_the_web_process_never_parses_a_cloud_builds_a_field_or_renders(client, sphere_ply, monkeypatch):
    """The helpers and workers are forkserver children: what is patched here (the test's process
    is the web process) they do not see, so every request below succeeds only if none of it ran here."""
    import reconstruction.io
    import reconstruction.pipeline
    import reconstruction.raycast
    import service.library as lib

    def forbidden(*a, **k):
        raise AssertionError("the web process did this itself")

    for mod, name in ((lib, "read_cloud"), (lib, "build_field"), (lib, "render"), (lib, "load_mesh"),
                      (lib, "mesh_bytes"), (reconstruction.io, "read_cloud"),
                      (reconstruction.pipeline, "build_field"), (reconstruction.raycast, "render")):
        monkeypatch.setattr(mod, name, forbidden)
    r = submit(client, sphere_ply, resolution="24")
    assert r.status_code == 202, r.text
    job = wait_for(client, r.json()["id"])
    assert job["status"] == "succeeded", job
    for params in ({"surface": "implicit"}, {"surface": "mesh", "mode": "depth"}):
        r = client.get(job["links"]["render"], params={"width": 24, "height": 24, **params})
        assert r.status_code == 200 and r.content[:4] == b"\x89PNG", r.text
    r = client.get(job["links"]["mesh"]["obj"])
    assert r.status_code == 200 and b"\nv " in r.content
    bad = client.post("/v1/reconstructions", files={"cloud": ("x.xyz", b"1 2 three\n", "text/plain")})
    assert bad.status_code == 422 and bad.json()["error"] == "malformed_cloud"


@pytest.mark.slow
def test_a_render_past_its_time_limit_answers_503_and_the_next_one_works(make_settings, sphere_ply):
    with TestClient(create_app(make_settings(render_timeout_s=10.0))) as c:
        job = wait_for(c, submit(c, sphere_ply, resolution="24").json()["id"])
        t0 = time.monotonic()
        r = c.get(job["links"]["render"], params={"width": 2048, "height": 2048, "surface": "implicit"})
        assert time.monotonic() - t0 < 30
        assert r.status_code == 503 and r.json()["error"] == "render_timeout", r.text
        assert r.headers["retry-after"]
        assert c.app.state.service.offload.timeouts == 1
        r = c.get(job["links"]["render"], params={"width": 16, "height": 16})
        assert r.status_code == 200


@pytest.mark.slow
def test_renders_are_kept_with_the_job(client, sphere_ply, settings):
    job = wait_for(client, submit(client, sphere_ply, resolution="24").json()["id"])
    url, view = job["links"]["render"], {"width": 20, "height": 20, "azimuth": 10}
    first = client.get(url, params=view)
    builds = client.app.state.service.offload.field_builds
    again = client.get(url, params=view)
    assert first.status_code == again.status_code == 200 and first.content == again.content
    assert client.app.state.service.offload.field_builds == builds  # answered from the job's folder
    assert len(list((settings.data_dir / "jobs" / job["id"] / "renders").iterdir())) == 1


# -- jobs have a time limit ---------------------------------------------------------------------
@pytest.mark.slow
def test_a_job_past_its_time_limit_is_killed_and_failed(monkeypatch, make_settings, sphere_ply):
    fakelib.install(monkeypatch)
    monkeypatch.setitem(fakelib.DELAY_S, "value", 60.0)
    with TestClient(create_app(make_settings(start_method="fork", job_timeout_s=1.0))) as c:
        job_id = submit(c, sphere_ply).json()["id"]
        sup = c.app.state.service.supervisor
        deadline = time.monotonic() + 20
        while job_id not in sup.running() and time.monotonic() < deadline:
            time.sleep(0.02)
        pid = sup._procs[job_id][0].pid
        t0 = time.monotonic()
        job = wait_for(c, job_id, timeout=20)
        assert time.monotonic() - t0 < 30
        assert job["status"] == "failed", job
        assert "RECON_JOB_TIMEOUT_S=1 s" in job["error"] and "stopped" in job["error"], job["error"]
        time.sleep(0.3)
        assert not _alive(pid)


# -- errors: a request id instead of an exception, 507 for a full disk ----------------------------
def test_a_500_names_a_request_id_and_never_the_exception(settings, monkeypatch, caplog):
    import service.jobs as jobs

    def boom(*a, **k):
        raise RuntimeError("secret internal detail /etc/passwd")

    monkeypatch.setattr(jobs, "job_view", boom)
    with TestClient(create_app(settings), raise_server_exceptions=False) as c:
        with caplog.at_level(logging.ERROR, logger="service"):
            r = c.get("/v1/reconstructions?limit=1")  # an empty list calls no job_view
            assert r.status_code == 200
            jid = c.app.state.service.store.create(owner="", parameters={}, format="ply", filename=None,
                                                   upload_bytes=1, sha256="0", points=1).id
            r = c.get(f"/v1/reconstructions/{jid}")
    assert r.status_code == 500
    body = r.json()
    assert body["error"] == "internal_error"
    assert "RuntimeError" not in r.text and "secret" not in r.text
    rid = body["request_id"]
    assert r.headers["x-request-id"] == rid and rid in body["detail"]
    logged = "\n".join(rec.getMessage() + (rec.exc_text or "") for rec in caplog.records)
    assert rid in logged
    assert any(rec.exc_info and "secret internal detail" in str(rec.exc_info[1]) for rec in caplog.records)


def test_every_response_carries_a_request_id_and_keeps_a_plain_one_given(client):
    r = client.get("/v1/health")
    assert len(r.headers["x-request-id"]) == 16
    assert client.get("/v1/health", headers={"X-Request-ID": "abc-123"}).headers["x-request-id"] == "abc-123"
    odd = client.get("/v1/health", headers={"X-Request-ID": "a b\"<script>"}).headers["x-request-id"]
    assert odd != "a b\"<script>" and len(odd) == 16


@pytest.mark.parametrize("failure", ["file", "sqlite"])
def test_a_full_disk_answers_507_stores_nothing_and_recovers(settings, sphere_ply, monkeypatch, failure):
    with TestClient(create_app(settings), raise_server_exceptions=False) as c:
        state = c.app.state.service
        if failure == "file":
            real = state.data.adopt

            def full(*a, **k):
                raise OSError(errno.ENOSPC, "No space left on device")

            monkeypatch.setattr(state.data, "adopt", full)
        else:
            real = state.store.create

            def full(*a, **k):
                raise sqlite3.OperationalError("database or disk is full")

            monkeypatch.setattr(state.store, "create", full)
        r = submit(c, sphere_ply)
        assert r.status_code == 507, r.text
        assert r.json()["error"] == "insufficient_storage" and "OSError" not in r.text
        assert r.headers["retry-after"]
        assert list((settings.data_dir / "tmp").iterdir()) == []
        assert list((settings.data_dir / "jobs").iterdir()) == []
        assert c.get("/v1/reconstructions").json()["total"] == 0
        monkeypatch.setattr(state.data if failure == "file" else state.store,
                            "adopt" if failure == "file" else "create", real)
        assert submit(c, sphere_ply, resolution="16").status_code == 202  # the space is back: so is the service


# -- slow clients -------------------------------------------------------------------------------
@pytest.mark.slow
@pytest.mark.e2e
def test_slow_clients_are_cut_off_and_the_server_stays_responsive(tmp_path):
    srv = Server(tmp_path / "data", fake=False,
                 env={"RECON_HEADER_TIMEOUT_S": "1", "RECON_BODY_TIMEOUT_S": "1"}).start()
    try:
        loris = []
        for _ in range(100):  # slow loris: a request head that never ends
            s = socket.create_connection(("127.0.0.1", srv.port))
            s.sendall(b"GET /v1/health HTTP/1.1\r\nHost: x\r\n")
            loris.append(s)
        t0 = time.monotonic()
        assert httpx.get(srv.url + "/v1/health", timeout=5).status_code == 200
        closed = 0
        for s in loris:
            s.settimeout(10)
            data = b""
            while chunk := s.recv(4096):
                data += chunk
            closed += data.startswith(b"HTTP/1.1 408")
            s.close()
        assert closed == len(loris) and time.monotonic() - t0 < 10
        # A body that stops arriving.
        s = socket.create_connection(("127.0.0.1", srv.port))
        s.sendall(b"POST /v1/reconstructions?format=xyz HTTP/1.1\r\nHost: x\r\nContent-Length: 100000\r\n\r\n0 0 0\n")
        s.settimeout(10)
        t0 = time.monotonic()
        head = s.recv(4096)
        assert head.startswith(b"HTTP/1.1 408") and b"RECON_BODY_TIMEOUT_S" in head and time.monotonic() - t0 < 5
        s.close()
        deadline = time.monotonic() + 10  # the handler sees the disconnect, then cleans up
        while os.listdir(tmp_path / "data" / "tmp") and time.monotonic() < deadline:
            time.sleep(0.05)
        assert os.listdir(tmp_path / "data" / "tmp") == []  # the partial upload is gone
        # A client that is merely slow between requests, within the limits, is served.
        with httpx.Client(base_url=srv.url) as c:
            assert c.get("/v1/health").status_code == 200
            time.sleep(0.5)
            assert c.get("/v1/health").status_code == 200
    finally:
        srv.stop()
