"""The SQLite job table: creation order, claims, token-guarded worker writes, re-queue, expiry."""
from __future__ import annotations

import threading
import time

import pytest

from service.store import JobStore, RunHandle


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
