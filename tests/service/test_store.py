"""The SQLite job table: creation order, claims, token-guarded worker writes, re-queue, expiry, health
and the checkpoint at close."""
from __future__ import annotations

import shutil
import sqlite3
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

from service.store import JobStore, RunHandle, StorageFull, StoreUnavailable


def _make(store, n, owner=""):
    return [store.create(owner=owner, parameters={"i": i}, format="ply", filename=f"{i}.ply", upload_bytes=i,
                         sha256="0" * 64, points=10).id for i in range(n)]


def test_claims_follow_creation_order_and_each_job_is_claimed_once(tmp_path):
    store = JobStore(tmp_path / "j.db")
    ids = _make(store, 20)
    claimed, lock = [], threading.Lock()

    def claimer():
        s = JobStore(tmp_path / "j.db")  # its own connection, like another process would
        while (row := s.claim_next()) is not None:
            with lock:
                claimed.append((row.seq, row.id))

    threads = [threading.Thread(target=claimer) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert sorted(i for _, i in claimed) == sorted(ids)  # every job exactly once
    assert [i for _, i in sorted(claimed)] == ids
    assert store.counts() == {"queued": 0, "running": 20, "succeeded": 0, "failed": 0, "cancelled": 0}


def test_worker_writes_need_the_current_token(tmp_path):
    store = JobStore(tmp_path / "j.db")
    (jid,) = _make(store, 1)
    row = store.claim_next()
    h = RunHandle(store.path, jid, row.token)
    assert h.update(stage="graph", progress=0.5, timings={"graph": 1.0})
    got = store.get(jid)
    assert (got.stage, got.progress, got.timings) == ("graph", 0.5, {"graph": 1.0})
    stale = RunHandle(store.path, jid, "not-the-token")
    assert not stale.update(stage="x")
    # a restart re-queues the job: the old run's token is dead
    assert store.requeue_running() == [jid]
    assert not h.update(stage="late")
    again = store.claim_next()
    assert again.id == jid and again.attempts == 2 and again.token != row.token
    assert RunHandle(store.path, jid, again.token).finish("succeeded", progress=1.0)
    assert store.get(jid).status == "succeeded" and store.get(jid).finished_at is not None
    assert not RunHandle(store.path, jid, again.token).update(stage="after")  # finished: no more writes


def test_cancel_only_touches_unfinished_jobs(tmp_path):
    store = JobStore(tmp_path / "j.db")
    a, b = _make(store, 2)
    row = store.claim_next()
    assert store.cancel(a)
    assert store.get(a).status == "cancelled" and store.get(a).token is None
    assert not RunHandle(store.path, a, row.token).update(stage="x")
    store.claim_next()
    RunHandle(store.path, b, store.get(b).token).finish("failed", error="boom")
    assert not store.cancel(b) and store.get(b).status == "failed"


def test_fail_if_running_is_guarded_by_the_token(tmp_path):
    store = JobStore(tmp_path / "j.db")
    (jid,) = _make(store, 1)
    row = store.claim_next()
    assert not store.fail_if_running(jid, "other", "x")
    assert store.fail_if_running(jid, row.token, "worker died")
    assert store.get(jid).error == "worker died"
    assert not store.fail_if_running(jid, row.token, "again")


def test_list_owner_filter_pages_and_expiry(tmp_path):
    store = JobStore(tmp_path / "j.db")
    a = _make(store, 3, owner="a")
    b = _make(store, 2, owner="b")
    rows, total = store.list(owner="a", limit=10)
    assert [r.id for r in rows] == a[::-1] and total == 3
    rows, total = store.list(owner=None, limit=2, offset=1)
    assert [r.id for r in rows] == [b[0], a[2]] and total == 5
    rows, _ = store.list(owner=None, limit=10, before_seq=store.get(a[2]).seq)
    assert [r.id for r in rows] == a[1::-1]
    assert store.get(a[0], owner="b") is None and store.get(a[0], owner="a").id == a[0]
    for jid in a:
        store.claim_next()
        RunHandle(store.path, jid, store.get(jid).token).finish("succeeded")
    assert store.expired(time.time() - 3600) == []
    assert sorted(store.expired(time.time() + 1)) == sorted(a)


def test_a_second_store_on_the_same_file_sees_committed_rows(tmp_path):
    s1 = JobStore(tmp_path / "j.db")
    (jid,) = _make(s1, 1)
    s2 = JobStore(tmp_path / "j.db")
    assert s2.get(jid).parameters == {"i": 0}
    with pytest.raises(Exception, match="UNIQUE"):
        s1.create(owner="", parameters={}, format=None, filename=None, upload_bytes=0, sha256="", points=None,
                  job_id=jid)


# -- shutdown, health, errors ------------------------------------------------------------------
def test_close_checkpoints_the_wal_and_closes_the_connections_of_every_thread(tmp_path):
    db = tmp_path / "j.db"
    store = JobStore(db)
    with ThreadPoolExecutor(3) as pool:  # threads that outlive the close, like a server's threadpool
        ids = list(pool.map(lambda i: _make(store, 1)[0], range(12)))
        store.close()
        wal = Path(str(db) + "-wal")
        assert not wal.exists() or wal.stat().st_size == 0
        alone = tmp_path / "alone.db"  # the database file without its WAL holds every row
        shutil.copyfile(db, alone)
        con = sqlite3.connect(alone)
        assert {r[0] for r in con.execute("SELECT id FROM jobs")} == set(ids)
        con.close()
        # After close the store opens new connections, in any thread.
        assert list(pool.map(lambda j: store.get(j).id, ids)) == ids
    assert len(store._cons) >= 1
    store.close()
    assert store._cons == {}


def _damage_page(db: Path, page: int) -> bytes:
    """Overwrite one page with garbage (0xde is no b-tree page type); return what was there."""
    size = sqlite3.connect(db).execute("PRAGMA page_size").fetchone()[0]
    with open(db, "r+b") as f:
        f.seek((page - 1) * size)
        before = f.read(size)
        f.seek((page - 1) * size)
        f.write(b"\xde" * size)
    return before


def _restore_page(db: Path, page: int, data: bytes) -> None:
    with open(db, "r+b") as f:
        f.seek((page - 1) * len(data))
        f.write(data)


def _last_table_page(store: JobStore) -> int:
    """The leaf of the jobs table holding its newest rows (the store closed: all in the file)."""
    from test_health import table_leaves

    store.close()
    return table_leaves(store.path)[1][-1][0]


def test_health_runs_a_throttled_integrity_check_and_caches_it(tmp_path):
    store = JobStore(tmp_path / "j.db")
    _make(store, 40)
    store.check_interval_s = 3600.0
    assert store.health() == (True, None)
    page = _last_table_page(store)
    _damage_page(store.path, page)
    assert store.health() == (True, None)  # the cached result: no second check within the interval
    store._checked_at -= 3600.0
    ok, reason = store.health()
    assert not ok and reason.startswith("integrity check")
    with pytest.raises(StoreUnavailable):  # nothing is queued while the store is unhealthy
        _make(store, 1)
    store.close()


def test_an_operation_on_a_damaged_page_marks_the_store_unhealthy_until_a_check_passes(tmp_path):
    store = JobStore(tmp_path / "j.db")
    ids = _make(store, 40)
    store.check_interval_s = store.recheck_s = 3600.0
    assert store.health() == (True, None)
    page = _last_table_page(store)
    good = _damage_page(store.path, page)
    with pytest.raises(StoreUnavailable, match="malformed"):
        store.list(owner=None, limit=20)
    ok, reason = store.health()  # at once, without waiting for the next check
    assert not ok and "malformed" in reason and "list" in reason
    store.close()
    _restore_page(store.path, page, good)
    assert store.health()[0] is False  # still: no check has run since
    store._checked_at -= 3600.0
    assert store.health() == (True, None)
    assert [r.id for r in store.list(owner=None, limit=3)[0]] == ids[:-4:-1]
    store.close()


def test_a_full_disk_raises_storage_full(tmp_path):
    store = JobStore(tmp_path / "j.db")
    con = store._con()
    con.execute(f"PRAGMA max_page_count = {con.execute('PRAGMA page_count').fetchone()[0] + 2}")
    with pytest.raises(StorageFull, match="full"):
        for i in range(200):
            store.create(owner="", parameters={"pad": "x" * 3000}, format="ply", filename=f"{i}.ply",
                         upload_bytes=1, sha256="0" * 64, points=1)
    assert store.health() == (True, None)  # a full disk is not a damaged database
    store.close()
