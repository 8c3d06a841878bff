"""API keys: 401 without a known key, and a key sees only its own jobs (another key's job is 404)."""
from __future__ import annotations

import logging
import subprocess
import sys

import pytest
from fastapi.testclient import TestClient

from conftest import submit, wait_for
from service.main import create_app

A = {"Authorization": "Bearer key-a"}
B = {"Authorization": "Bearer key-b"}


@pytest.fixture
def keyed(make_settings):
    s = make_settings(api_keys="key-a, key-b")
    assert s.api_keys == ["key-a", "key-b"]
    with TestClient(create_app(s)) as c:
        yield c


@pytest.mark.parametrize("method, path", [
    ("get", "/v1/reconstructions"), ("post", "/v1/reconstructions"), ("get", "/v1/reconstructions/x"),
    ("get", "/v1/reconstructions/x/mesh"), ("get", "/v1/reconstructions/x/render"),
    ("delete", "/v1/reconstructions/x"), ("get", "/v1/capabilities"), ("get", "/v1/samples"),
    ("get", "/v1/samples/a.ply"),
])
def test_every_v1_call_needs_a_key(keyed, method, path):
    for headers, word in ((None, "Authorization: Bearer"), ({"Authorization": "Bearer nope"}, "unknown API key"),
                          ({"Authorization": "Basic a2V5LWE="}, "Authorization: Bearer"),
                          ({"Authorization": "Bearer "}, "Authorization: Bearer")):
        r = getattr(keyed, method)(path, headers=headers)
        assert r.status_code == 401, (path, headers)
        assert r.json()["error"] == "unauthorized" and word in r.json()["detail"]
        assert r.headers["www-authenticate"].startswith('Bearer realm="recon"')


def test_health_and_page_need_no_key_metrics_and_details_do(keyed):
    for path in ("/v1/health", "/", "/openapi.json"):
        assert keyed.get(path).status_code == 200, path
    assert keyed.get("/v1/health").json() == {"status": "ok"}  # no versions for an anonymous caller
    assert "versions" in keyed.get("/v1/health", headers=A).json()
    r = keyed.get("/metrics")
    assert r.status_code == 401 and r.headers["www-authenticate"].startswith('Bearer realm="recon"')
    assert keyed.get("/metrics", headers=B).status_code == 200
    assert keyed.get("/v1/capabilities", headers=A).json()["auth"] == "bearer"


@pytest.mark.slow
def test_a_key_sees_only_its_own_jobs(keyed, sphere_ply):
    ja = submit(keyed, sphere_ply, headers=A, resolution="24").json()["id"]
    jb = submit(keyed, sphere_ply, headers=B, resolution="24").json()["id"]
    wait_for(keyed, ja, headers=A)
    assert [j["id"] for j in keyed.get("/v1/reconstructions", headers=A).json()["items"]] == [ja]
    assert keyed.get("/v1/reconstructions", headers=B).json()["total"] == 1
    for method, path in (("get", ""), ("get", "/mesh"), ("get", "/render"), ("delete", "")):
        r = getattr(keyed, method)(f"/v1/reconstructions/{ja}{path}", headers=B)
        assert r.status_code == 404 and r.json()["error"] == "not_found", path
    assert keyed.get(f"/v1/reconstructions/{ja}/mesh", headers=A).status_code == 200
    assert keyed.delete(f"/v1/reconstructions/{ja}", headers=A).status_code == 204
    wait_for(keyed, jb, headers=B)


def test_the_key_itself_is_not_stored(keyed, sphere_ply, make_settings):
    jid = submit(keyed, sphere_ply, headers=A).json()["id"]
    db = make_settings().db_path
    # The database and its WAL, read by another process: closing a descriptor of these files
    # here would drop every POSIX lock this process (the server) holds on them, SQLite's
    # WAL-index lock included; the next worker to open the database then truncates the
    # -shm the server has mapped, and the server dies of SIGBUS (seen in a CI run).
    files = [str(p) for p in db.parent.glob(db.name + "*") if not p.name.endswith("-shm")]
    raw = subprocess.run([sys.executable, "-c", "import sys; sys.stdout.buffer.write(b''.join("
                          "open(p, 'rb').read() for p in sys.argv[1:]))", *files],
                         capture_output=True, check=True, timeout=60).stdout
    assert b"key-a" not in raw and jid.encode() in raw
    assert keyed.get(f"/v1/reconstructions/{jid}", headers=A).status_code == 200


def test_an_open_service_warns_at_start_up(make_settings, caplog):
    with caplog.at_level(logging.WARNING, logger="service"):
        with TestClient(create_app(make_settings())) as c:
            assert c.get("/v1/reconstructions").status_code == 200
    assert any("RECON_API_KEYS is not set" in r.getMessage() for r in caplog.records)
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="service"):
        with TestClient(create_app(make_settings(api_keys="k"))):
            pass
    assert not any("RECON_API_KEYS is not set" in r.getMessage() for r in caplog.records)
