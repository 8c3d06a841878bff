"""Jobs over time: worker processes, the queue, cancellation, restarts, dead workers, retention.

These run the stand-in library (tests/service/service_fakelib.py) with a chosen delay and the
"fork" start method, so that a job is reliably still running when the test acts on it; they
test the service's supervisor, not the reconstruction.
"""
from __future__ import annotations

import hashlib
import os
import signal
import sqlite3
import time

import pytest
from fastapi.testclient import TestClient

import service_fakelib as fakelib
from conftest import submit, wait_for
from service.main import create_app
from service.settings import Settings


@pytest.fixture
def slow(monkeypatch, tmp_path):
    """make(delay_s, **settings) -> Settings; jobs take `delay_s` seconds in the fake pipeline."""
    fakelib.install(monkeypatch)

    def make(delay_s: float, **kw):
        monkeypatch.setitem(fakelib.DELAY_S, "value", delay_s)
        base = dict(data_dir=tmp_path / "data", samples_dir=tmp_path / "samples", workers=1,
                    sweep_interval_s=3600.0, start_method="fork")
        return Settings(**{**base, **kw})

    return make


def _until(pred, timeout=20.0, what="condition"):
    deadline = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.02)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie still answers kill(0): look at its state
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def _worker_pid(client, job_id) -> int:
    sup = client.app.state.service.supervisor
    _until(lambda: job_id in sup.running(), what="a worker")
    return sup._procs[job_id][0].pid


def test_delete_stops_the_running_worker_process(slow, sphere_ply):
    s = slow(60.0)
    with TestClient(create_app(s)) as c:
        jid = submit(c, sphere_ply).json()["id"]
        pid = _worker_pid(c, jid)
        wait_for(c, jid, statuses=("running",))
        assert _alive(pid)
        t0 = time.monotonic()
        assert c.delete(f"/v1/reconstructions/{jid}").status_code == 204
        assert time.monotonic() - t0 < 10
        assert not _alive(pid)
        job = c.get(f"/v1/reconstructions/{jid}").json()
        assert job["status"] == "cancelled"
        assert not (s.data_dir / "jobs" / jid).exists()
        assert c.app.state.service.supervisor.running() == []


@pytest.mark.slow
def test_a_wait_that_runs_out_answers_the_jobs_current_state(slow, sphere_ply):
    """?wait= that ends before the job: 202 with the state the job is in then (running), not
    the row at submission ("queued")."""
    s = slow(60.0)
    with TestClient(create_app(s)) as c:
        r = submit(c, sphere_ply, params={"wait": 8})  # the worker starts within a second or two
        assert r.status_code == 202, r.text
        assert r.json()["status"] == "running", r.json()
        assert r.headers["location"] == f"/v1/reconstructions/{r.json()['id']}"
        assert c.delete(r.headers["location"]).status_code == 204


@pytest.mark.slow
def test_at_most_workers_jobs_run_and_the_rest_wait_in_creation_order(slow, sphere_ply):
    from datetime import datetime

    s = slow(1.0, workers=2)
    with TestClient(create_app(s)) as c:
        ids = [submit(c, sphere_ply).json()["id"] for _ in range(5)]
        jobs = [wait_for(c, j) for j in ids]
    assert all(j["status"] == "succeeded" for j in jobs)
    t = lambda x: datetime.fromisoformat(x).timestamp()  # noqa: E731
    spans = [(t(j["started_at"]), t(j["finished_at"])) for j in jobs]
    # how many ran at once, from the recorded start and finish times (not from sampling)
    events = sorted([(a, 1) for a, _ in spans] + [(b, -1) for _, b in spans], key=lambda e: (e[0], e[1]))
    running = peak = 0
    for _, step in events:
        running += step
        peak = max(peak, running)
    assert peak == 2
    starts = [a for a, _ in spans]
    assert starts == sorted(starts)  # creation order
    # the third job could only start once one of the first two had finished
    assert spans[2][0] >= min(spans[0][1], spans[1][1])


def test_a_restart_re_runs_interrupted_and_queued_jobs(slow, sphere_ply):
    s = slow(60.0)
    with TestClient(create_app(s)) as c:
        first = submit(c, sphere_ply, filename="a.ply").json()["id"]
        second = submit(c, sphere_ply, filename="b.ply").json()["id"]
        wait_for(c, first, statuses=("running",))
        assert c.get(f"/v1/reconstructions/{second}").json()["status"] == "queued"
    # the server stopped: its worker was stopped, the job is waiting to run again
    con = sqlite3.connect(s.db_path)
    assert con.execute("SELECT status FROM jobs WHERE id = ?", (first,)).fetchone() == ("queued",)
    con.close()
    s2 = slow(0.1)
    with TestClient(create_app(s2)) as c:
        a = wait_for(c, first)
        b = wait_for(c, second)
        assert a["status"] == b["status"] == "succeeded"
        assert a["attempts"] == 2 and b["attempts"] == 1
        assert a["upload"]["sha256"] == hashlib.sha256(sphere_ply).hexdigest()
        assert (s.data_dir / "jobs" / first / "cloud.ply").read_bytes() == sphere_ply


def test_jobs_left_running_by_a_crashed_server_are_picked_up(slow, sphere_ply):
    s = slow(0.0)
    with TestClient(create_app(s)) as c:
        c.app.state.service.supervisor.stop()
        jid = submit(c, sphere_ply).json()["id"]
    # as after kill -9: the row says running, with the dead run's token
    con = sqlite3.connect(s.db_path)
    con.execute("UPDATE jobs SET status = 'running', stage = 'graph', token = 'dead', attempts = 1 WHERE id = ?",
                (jid,))
    con.commit()
    con.close()
    with TestClient(create_app(s)) as c:
        job = wait_for(c, jid)
        assert job["status"] == "succeeded" and job["attempts"] == 2


def test_a_worker_killed_from_outside_fails_its_job(slow, sphere_ply):
    s = slow(60.0)
    with TestClient(create_app(s)) as c:
        jid = submit(c, sphere_ply).json()["id"]
        pid = _worker_pid(c, jid)
        wait_for(c, jid, statuses=("running",))
        os.kill(pid, signal.SIGKILL)
        job = wait_for(c, jid, timeout=10)
        assert job["status"] == "failed"
        assert job["error"] == "worker process exited unexpectedly (exit code -9)"
        # the queue goes on
        monkey = fakelib.DELAY_S
        monkey["value"] = 0.0
        assert wait_for(c, submit(c, sphere_ply).json()["id"])["status"] == "succeeded"


def test_a_failing_reconstruction_records_its_message(slow, sphere_ply, monkeypatch):
    from reconstruction.errors import EmptySurfaceError
    import service.library as lib

    def boom(cloud, **kw):
        raise EmptySurfaceError("the MLS surface has no zero crossing on the grid")

    monkeypatch.setattr(lib, "reconstruct", boom)
    s = slow(0.0)
    with TestClient(create_app(s)) as c:
        job = wait_for(c, submit(c, sphere_ply).json()["id"])
        assert job["status"] == "failed"
        assert job["error"] == "EmptySurfaceError: the MLS surface has no zero crossing on the grid"
        assert not (s.data_dir / "jobs" / job["id"] / "mesh.ply").exists()


def test_retention_sweep_deletes_old_finished_jobs_only(slow, sphere_ply):
    s = slow(0.0, retention_hours=1.0)
    with TestClient(create_app(s)) as c:
        sup = c.app.state.service.supervisor
        old = wait_for(c, submit(c, sphere_ply).json()["id"])["id"]
        new = wait_for(c, submit(c, sphere_ply).json()["id"])["id"]
        sup.stop()
        queued = submit(c, sphere_ply).json()["id"]
        con = sqlite3.connect(s.db_path)
        con.execute("UPDATE jobs SET updated_at = updated_at - 7200 WHERE id IN (?, ?)", (old, queued))
        con.commit()
        con.close()
        assert sup.sweep() == [old]
        assert c.get(f"/v1/reconstructions/{old}").status_code == 404
        assert not (s.data_dir / "jobs" / old).exists()
        for jid in (new, queued):
            assert c.get(f"/v1/reconstructions/{jid}").status_code == 200
            assert (s.data_dir / "jobs" / jid).exists()


def test_the_periodic_sweep_runs_by_itself(slow, sphere_ply):
    s = slow(0.0, retention_hours=0.5 / 3600, sweep_interval_s=0.2)
    with TestClient(create_app(s)) as c:
        jid = wait_for(c, submit(c, sphere_ply).json()["id"])["id"]
        _until(lambda: c.get(f"/v1/reconstructions/{jid}").status_code == 404, timeout=10, what="expiry")
        assert not (s.data_dir / "jobs" / jid).exists()


def test_start_up_removes_orphaned_files(slow):
    s = slow(0.0)
    (s.data_dir / "jobs" / "deadbeef").mkdir(parents=True)
    (s.data_dir / "jobs" / "deadbeef" / "cloud.ply").write_bytes(b"x")
    (s.data_dir / "tmp").mkdir(parents=True)
    (s.data_dir / "tmp" / "upload.part").write_bytes(b"half")
    with TestClient(create_app(s)):
        assert not (s.data_dir / "jobs" / "deadbeef").exists()
        assert not (s.data_dir / "tmp" / "upload.part").exists()


@pytest.mark.slow
def test_progress_is_reported_while_running(slow, sphere_ply):
    s = slow(3.0)
    with TestClient(create_app(s)) as c:
        jid = submit(c, sphere_ply).json()["id"]
        seen = []
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            j = c.get(f"/v1/reconstructions/{jid}").json()
            seen.append((j["status"], j["stage"], j["progress"]))
            if j["status"] == "succeeded":
                break
            time.sleep(0.05)
        running = [x for x in seen if x[0] == "running"]
        stages = {x[1] for x in running}
        assert len(stages & set(fakelib.STAGES)) >= 3, stages
        progress = [x[2] for x in seen]
        assert progress == sorted(progress) and 0 < max(p for _, _, p in running) < 1
        assert seen[-1] == ("succeeded", "done", 1.0)
