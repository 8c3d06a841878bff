"""End to end over real HTTP: `recon serve` in a subprocess, a sample cloud in, every mesh format and
both renders out; then kill -9 while a job runs, restart on the same data directory, nothing lost."""
from __future__ import annotations

import hashlib
import io
import signal
import socket
import sqlite3
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
import trimesh
from PIL import Image

from service_clouds import ply_ascii, sphere_cloud
from service_server import Server, alive, descendants

pytestmark = [pytest.mark.e2e, pytest.mark.slow]

LIMIT = 2_000_000


def _poll(base, jid, statuses=("succeeded", "failed", "cancelled"), timeout=120.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        job = httpx.get(f"{base}/v1/reconstructions/{jid}", timeout=10).json()
        if job["status"] in statuses:
            return job
        time.sleep(0.05)
    raise AssertionError(f"{jid} still {job['status']} after {timeout} s")


def _all_gone(pids, timeout=15.0):
    deadline = time.monotonic() + timeout
    while any(alive(pid) for pid in pids) and time.monotonic() < deadline:
        time.sleep(0.1)
    left = {pid: Path(f"/proc/{pid}/cmdline").read_bytes()[:120] for pid in pids if alive(pid)}
    assert not left, left


def _streamed_413(port: int, total: int) -> tuple[int, int, bool]:
    """POST a chunked body of `total` bytes; return (status, bytes sent when the answer came, sender done)."""
    sock = socket.create_connection(("127.0.0.1", port))
    sock.settimeout(30)
    sent = {"n": 0, "done": False, "at_answer": None}
    sock.sendall(b"POST /v1/reconstructions?format=xyz HTTP/1.1\r\nHost: x\r\n"
                 b"Content-Type: application/octet-stream\r\nTransfer-Encoding: chunked\r\n\r\n")

    def sender():
        chunk = b"1 2 3\n" * 10923  # 64 KiB
        try:
            while sent["n"] < total:
                sock.sendall(b"%x\r\n" % len(chunk) + chunk + b"\r\n")
                sent["n"] += len(chunk)
            sock.sendall(b"0\r\n\r\n")
            sent["done"] = True
        except OSError:  # the server closed the connection after answering: expected
            pass

    t = threading.Thread(target=sender, daemon=True)
    t.start()
    head = b""
    while b"\r\n" not in head:
        part = sock.recv(4096)
        if not part:
            break
        head += part
    sent["at_answer"] = sent["n"]
    done_at_answer = sent["done"]
    sock.close()
    t.join(30)
    return int(head.split(b" ")[1]), sent["at_answer"], done_at_answer


def test_end_to_end_and_a_restart_after_kill_9(tmp_path):
    samples = tmp_path / "samples"
    samples.mkdir()
    p, n = sphere_cloud(2500, rng=7)
    sample = ply_ascii(p, n)
    (samples / "ball.ply").write_bytes(sample)
    (samples / "ball.json").write_text('{"description": "unit sphere, 2500 points"}')
    env = {"RECON_SAMPLES_DIR": str(samples), "RECON_MAX_UPLOAD_BYTES": str(LIMIT)}
    data = tmp_path / "data"
    srv = Server(data, fake=False, env=env).start()
    base = srv.url
    try:
        # a sample cloud, fetched and uploaded like the web page does
        listed = httpx.get(f"{base}/v1/samples").json()["items"]
        assert [s["name"] for s in listed] == ["ball.ply"]
        got = httpx.get(f"{base}/v1/samples/ball.ply").content
        assert got == sample
        r = httpx.post(f"{base}/v1/reconstructions", files={"cloud": ("ball.ply", got)},
                       data={"resolution": "48"}, timeout=30)
        assert r.status_code == 202, r.text
        assert r.headers["location"] == f"/v1/reconstructions/{r.json()['id']}"
        job = _poll(base, r.json()["id"])
        assert job["status"] == "succeeded", job

        faces = None
        for fmt, url in job["links"]["mesh"].items():
            m = httpx.get(base + url, timeout=30)
            assert m.status_code == 200, (fmt, m.text)
            mesh = trimesh.load(io.BytesIO(m.content), file_type=fmt, force="mesh", process=False)
            assert len(mesh.faces) > 0
            faces = faces or len(mesh.faces)
            assert len(mesh.faces) == faces, fmt
        png = httpx.get(base + job["links"]["render"], params={"width": 96, "height": 64}, timeout=60)
        assert png.status_code == 200 and png.headers["content-type"] == "image/png"
        assert Image.open(io.BytesIO(png.content)).size == (96, 64)
        npy = httpx.get(base + job["links"]["render"], params={"width": 40, "height": 30, "format": "npy"},
                        timeout=60)
        depth = np.load(io.BytesIO(npy.content))
        assert depth.shape == (30, 40) and depth.dtype == np.float32
        assert np.isfinite(depth).any()

        # an oversized upload is answered 413 while the client is still sending
        status, sent_at_answer, finished = _streamed_413(srv.port, 50 * LIMIT)
        assert status == 413 and not finished and sent_at_answer < 50 * LIMIT
        assert not any((data / "tmp").iterdir())

        # now a queue of slower jobs; kill -9 the server while one runs
        clouds = [ply_ascii(*sphere_cloud(4000 if i == 0 else 2000, rng=10 + i)) for i in range(3)]
        ids = []
        for i, c in enumerate(clouds):
            r = httpx.post(f"{base}/v1/reconstructions", files={"cloud": ("c.ply", c)},
                           data={"resolution": "160" if i == 0 else "48"}, timeout=30)
            assert r.status_code == 202
            ids.append(r.json()["id"])
        _poll(base, ids[0], statuses=("running",), timeout=60)
        below = descendants(srv.proc.pid)
        assert below, "no worker processes"
        srv.kill9()
    finally:
        if srv.proc.poll() is None:
            srv.stop()

    # the server's worker processes (and the forkserver) do not outlive it
    _all_gone(below)
    con = sqlite3.connect(data / "jobs.sqlite3")
    states = dict(con.execute("SELECT id, status FROM jobs WHERE id IN (?, ?, ?)", ids).fetchall())
    con.close()
    interrupted = [j for j in ids if states[j] == "running"]
    assert interrupted, states

    srv2 = Server(data, fake=False, env=env).start()
    try:
        for jid, cloud in zip(ids, clouds):
            job = _poll(srv2.url, jid)
            assert job["status"] == "succeeded", job
            sha = hashlib.sha256(cloud).hexdigest()
            assert job["upload"]["sha256"] == sha
            assert hashlib.sha256((data / "jobs" / jid / "cloud.ply").read_bytes()).hexdigest() == sha
            assert job["attempts"] == (2 if jid in interrupted else 1)
            assert httpx.get(srv2.url + job["links"]["mesh"]["stl"], timeout=30).status_code == 200
        below = descendants(srv2.proc.pid)
    finally:
        # SIGTERM: uvicorn shuts down (lifespan stops the workers), then re-raises the signal
        assert srv2.stop() in (0, -signal.SIGTERM)
    _all_gone(below)
