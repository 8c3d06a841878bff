"""/v1/health and a damaged job database: 503 instead of 200/500, no 202 for a job that cannot run,
minimal answers to callers without a key, and the WAL checkpointed when the server stops."""
from __future__ import annotations

import shutil
import sqlite3
import struct
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from conftest import submit
from service.main import create_app
from service.store import JobStore, StorageFull, StoreUnavailable
from service_clouds import ply_ascii, sphere_cloud

A = {"Authorization": "Bearer key-a"}
#: What overwrites a page: 0xde is no b-tree page type, so SQLite reads it as SQLITE_CORRUPT.
DAMAGE = b"\xde\xad\xbe\xef" * 4096


def table_leaves(db: Path) -> tuple[int, list[tuple[int, int | None]]]:
    """(page size, [(leaf page, largest seq on it; None for the last leaf)]) of the jobs table, a
    two-level b-tree (read from the file: the database must be checkpointed, its connections closed)."""
    con = sqlite3.connect(db)
    page_size = con.execute("PRAGMA page_size").fetchone()[0]
    root = con.execute("SELECT rootpage FROM sqlite_master WHERE name = 'jobs'").fetchone()[0]
    con.close()
    page = db.read_bytes()[(root - 1) * page_size: root * page_size]
    if page[0] == 0x0D:  # a table that fits one page: the root is its only leaf
        return page_size, [(root, None)]
    assert page[0] == 0x05, "the jobs table must be a leaf or an interior page over leaves"
    n, right = struct.unpack(">H", page[3:5])[0], struct.unpack(">I", page[8:12])[0]
    out = []
    for c in range(n):
        off = struct.unpack(">H", page[12 + 2 * c: 14 + 2 * c])[0]
        key, i = 0, off + 4  # the cell: left child (4 bytes), then the largest rowid as a varint
        while True:
            b = page[i]
            key, i = (key << 7) | (b & 0x7F), i + 1
            if b < 0x80:
                break
        out.append((struct.unpack(">I", page[off:off + 4])[0], key))
    return page_size, [*out, (right, None)]


def damage_queue_head(db: Path) -> tuple[list[str], str]:
    """A job database as a crash might leave it: some 50 jobs, the newest still queued, and the page
    of the jobs table that holds the oldest queued one (not the last page) overwritten with garbage.

    What the server then did (the issue): /v1/health 200, the list and that job's status 500
    (the newest 21 rows reach the damaged page), a POST 202 (its row goes to the intact last
    page) for a job that never runs (every claim of the supervisor fails on the queue head).
    Returns the ids (oldest first) and the queue head's id.
    """
    ids: list[str] = []
    while True:  # until the table has 3 leaves: the last one then holds the few newest rows
        store = JobStore(db)
        ids += [store.create(owner="", parameters={"resolution": 24}, format="ply", filename=f"{i}.ply",
                             upload_bytes=100, sha256="0" * 64, points=10).id for i in range(len(ids), len(ids) + 5)]
        store._con().execute("UPDATE jobs SET status = 'succeeded', stage = 'done'")
        store.close()
        page_size, leaves = table_leaves(db)
        if len(leaves) >= 3:
            break
    victim, head_seq = leaves[-2]  # the last row of the second-last leaf heads the queue
    assert len(ids) - head_seq < 21, "the newest page must hold fewer rows than a list reads"
    store = JobStore(db)
    store._con().execute("UPDATE jobs SET status = 'queued', stage = 'queued' WHERE seq >= ?", (head_seq,))
    store.close()
    assert table_leaves(db) == (page_size, leaves)
    with open(db, "r+b") as f:
        f.seek((victim - 1) * page_size)
        f.write(DAMAGE[:page_size])
    return ids, ids[head_seq - 1]


def _row_count(db: Path) -> int:
    """Rows of the jobs table, counted on the id index (intact in `damage_queue_head`)."""
    con = sqlite3.connect(db)
    try:
        return con.execute("SELECT COUNT(*) FROM jobs INDEXED BY sqlite_autoindex_jobs_1").fetchone()[0]
    finally:
        con.close()


@pytest.fixture(scope="module")
def small_ply() -> bytes:
    p, n = sphere_cloud(300, rng=2)
    return ply_ascii(p, n)


# -- a damaged database ---------------------------------------------------------------------
def test_a_damaged_store_answers_503_everywhere_and_acknowledges_no_job(make_settings, small_ply):
    s = make_settings()
    ids, head = damage_queue_head(s.db_path)
    with TestClient(create_app(s)) as c:
        r = c.get("/v1/health")
        assert r.status_code == 503, r.text
        body = r.json()
        assert body["status"] == "unavailable" and body["error"] == "store_unavailable"
        assert body["detail"].startswith("the job store is unavailable: ") and "versions" in body
        for path in ("/v1/reconstructions", f"/v1/reconstructions/{head}"):
            r = c.get(path)
            assert r.status_code == 503, (path, r.text)
            assert r.json()["error"] == "store_unavailable" and "unavailable" in r.json()["detail"]
        r = submit(c, small_ply, resolution="24")
        assert r.status_code == 503, r.text
        assert r.json()["error"] == "store_unavailable"
    assert _row_count(s.db_path) == len(ids)  # nothing was committed for the refused POST


def test_create_commits_only_a_job_the_queue_can_reach(tmp_path):
    db = tmp_path / "jobs.sqlite3"
    ids, head = damage_queue_head(db)
    store = JobStore(db)  # fresh: no failure seen, no check run yet
    with pytest.raises(StoreUnavailable, match="malformed"):
        store.create(owner="", parameters={}, format="ply", filename="new.ply", upload_bytes=1, sha256="0" * 64,
                     points=10)
    assert _row_count(db) == len(ids)
    assert store.health()[0] is False
    with pytest.raises(StoreUnavailable):
        store.list(owner=None, limit=20)
    with pytest.raises(StoreUnavailable):
        store.get(head)
    assert store.get(ids[0]).status == "succeeded"  # rows on intact pages still read
    store.close()


def test_a_damaged_store_tells_a_caller_without_a_key_only_that_it_is_unavailable(make_settings):
    s = make_settings(api_keys="key-a")
    damage_queue_head(s.db_path)
    with TestClient(create_app(s)) as c:
        r = c.get("/v1/health")
        assert r.status_code == 503
        assert r.json() == {"status": "unavailable", "error": "store_unavailable",
                            "detail": "the job store is unavailable"}
        r = c.get("/v1/health", headers=A)
        assert r.status_code == 503
        assert len(r.json()["detail"]) > len("the job store is unavailable: ") and "versions" in r.json()


def test_store_errors_become_503_and_507():
    from fastapi import FastAPI

    from service.errors import install_handlers

    app = FastAPI()
    install_handlers(app)

    @app.get("/gone")
    def _gone():
        raise StoreUnavailable("the job store is unavailable: database disk image is malformed")

    @app.get("/full")
    def _full():
        raise StorageFull("the disk of the job database is full (database or disk is full)")

    with TestClient(app) as c:
        r = c.get("/gone")
        assert r.status_code == 503 and r.json()["error"] == "store_unavailable"
        assert "malformed" in r.json()["detail"] and r.headers["retry-after"]
        r = c.get("/full")
        assert r.status_code == 507 and r.json()["error"] == "insufficient_storage"
        assert "full" in r.json()["detail"]


# -- who sees what ----------------------------------------------------------------------------
def test_health_of_an_open_service_is_ok_with_versions(client):
    r = client.get("/v1/health")
    assert r.status_code == 200
    body = r.json()
    assert body["status"] == "ok" and "numpy" in body["versions"] and body["workers"] == 1
    assert "error" not in body and "detail" not in body


def test_with_keys_health_says_only_ok_unless_the_caller_sends_a_key(make_settings):
    with TestClient(create_app(make_settings(api_keys="key-a"))) as c:
        for headers in (None, {"Authorization": "Bearer nope"}, {"Authorization": "Basic a2V5LWE="}):
            r = c.get("/v1/health", headers=headers)
            assert r.status_code == 200 and r.json() == {"status": "ok"}, headers
        body = c.get("/v1/health", headers=A).json()
        assert body["status"] == "ok" and "numpy" in body["versions"] and body["workers"] == 1
        spec = c.get("/openapi.json").json()
    assert {"200", "503"} <= set(spec["paths"]["/v1/health"]["get"]["responses"])
    schema = spec["components"]["schemas"]["Health"]
    assert schema["required"] == ["status"]
    # Both answers (and the 503 one) are instances of the published model.
    import jsonschema

    for instance in ({"status": "ok"}, body, {"status": "unavailable", "error": "store_unavailable",
                                              "detail": "the job store is unavailable"}):
        jsonschema.validate(instance, schema)


# -- shutdown ---------------------------------------------------------------------------------
def _finished_jobs(db: Path, n: int) -> list[str]:
    store = JobStore(db)
    ids = [store.create(owner="", parameters={}, format="ply", filename=f"{i}.ply", upload_bytes=1,
                        sha256="0" * 64, points=10).id for i in range(n)]
    store._con().execute("UPDATE jobs SET status = 'succeeded', stage = 'done'")
    store.close()
    return ids


def _assert_checkpointed(db: Path, expected_ids: set[str], tmp: Path) -> None:
    wal = Path(str(db) + "-wal")
    assert not wal.exists() or wal.stat().st_size == 0, f"WAL left with {wal.stat().st_size} bytes"
    alone = tmp / "main-file-alone.sqlite3"  # the main file without its WAL: every change is in it
    shutil.copyfile(db, alone)
    con = sqlite3.connect(alone)
    try:
        assert {r[0] for r in con.execute("SELECT id FROM jobs")} == expected_ids
    finally:
        con.close()


def test_stopping_the_app_checkpoints_the_wal_into_the_database_file(make_settings, tmp_path):
    s = make_settings()
    ids = _finished_jobs(s.db_path, 6)
    with TestClient(create_app(s)) as c:
        for jid in ids[:3]:  # writes from the threadpool's threads, each with its own connection
            assert c.delete(f"/v1/reconstructions/{jid}").status_code == 204
        assert c.get("/v1/reconstructions").json()["total"] == 3
    _assert_checkpointed(s.db_path, set(ids[3:]), tmp_path)


@pytest.mark.slow
def test_sigterm_to_recon_serve_checkpoints_the_wal(tmp_path):
    import httpx

    from service_server import Server

    data = tmp_path / "data"
    db = data / "jobs.sqlite3"
    ids = _finished_jobs(db, 6)
    server = Server(data, fake=True).start()
    try:
        for jid in ids[:3]:
            assert httpx.delete(f"{server.url}/v1/reconstructions/{jid}", timeout=30).status_code == 204
        assert httpx.get(f"{server.url}/v1/reconstructions", timeout=30).json()["total"] == 3
    finally:
        server.stop()  # SIGTERM: uvicorn's graceful shutdown runs the app's lifespan end
    _assert_checkpointed(db, set(ids[3:]), tmp_path)
