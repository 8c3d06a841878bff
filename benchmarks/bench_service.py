"""Load on the HTTP service: concurrent clients upload small clouds and poll their jobs while workers run.

Starts `recon serve` on a free loopback port with a temporary data directory and
``--workers 2`` (both cores of the reference machine busy with reconstructions), then runs
`--clients` threads for `--duration` seconds. Each client loops: upload a small sphere cloud,
poll ``GET /v1/reconstructions/{id}`` every `--poll` seconds until it finishes, repeat.

Reports reconstructions finished per minute and the latency of the status GET (p50/p95/p99;
target p95 < 50 ms) and of the upload POST.

Run (from the repository root):

    .venv/bin/python benchmarks/bench_service.py --clients 8 --duration 60

Reference run (2-core shared machine, load average ~5 from other work, real pipeline, 1500-point
clouds at resolution 32, 8 clients, 60 s): 76 jobs/min, GET p50 7.3 ms, p95 25.8 ms, p99 47 ms
(4143 GETs), POST p50 23 ms, p95 112 ms; the machine's 2 cores 100 % busy (the service's
share 0.5 core: its workers run at nice +5, below everything else on the machine).

``--fake`` runs the server on the test suite's stand-in pipeline (tests/service/service_fakelib.py,
each job sleeping `--fake-delay` s), which measures the service alone.
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests" / "service"))

from service_clouds import ply_binary, sphere_cloud  # noqa: E402
from service_server import Server, descendants  # noqa: E402

MAX_CLIENTS = 64
MAX_DURATION_S = 600


def _pct(values, q):
    if not values:
        return float("nan")
    return float(np.percentile(np.asarray(values) * 1000.0, q))


def client_loop(base: str, cloud: bytes, params: dict, stop: threading.Event, poll_s: float, out: dict,
                lock: threading.Lock) -> None:
    get_ms, post_ms, done, failed = [], [], 0, 0
    with httpx.Client(base_url=base, timeout=60) as http:
        while not stop.is_set():
            t0 = time.perf_counter()
            r = http.post("/v1/reconstructions", files={"cloud": ("ball.ply", cloud)}, data=params)
            post_ms.append(time.perf_counter() - t0)
            if r.status_code != 202:
                failed += 1
                time.sleep(poll_s)
                continue
            url = r.headers["location"]
            while True:
                time.sleep(poll_s)
                t0 = time.perf_counter()
                job = http.get(url).json()
                get_ms.append(time.perf_counter() - t0)
                if job["status"] == "succeeded":
                    done += 1
                    break
                if job["status"] in ("failed", "cancelled"):
                    failed += 1
                    break
                if stop.is_set():
                    break
    with lock:
        out["get"] += get_ms
        out["post"] += post_ms
        out["done"] += done
        out["failed"] += failed


def cpu_busy(pid: int, seconds: float = 1.0) -> tuple[float, float]:
    """Cores busy over `seconds`: (the server with its workers, the whole machine); 2.0 = two cores.

    A finished worker's time is counted in its parent's cutime/cstime once reaped.
    """
    import os

    def ours():
        s = 0
        for p in {pid, *descendants(pid)}:
            try:
                f = Path(f"/proc/{p}/stat").read_text().rsplit(")", 1)[1].split()
                s += int(f[11]) + int(f[12]) + int(f[13]) + int(f[14])
            except (OSError, IndexError):
                pass
        return s

    def machine():
        f = [int(x) for x in Path("/proc/stat").read_text().split("\n")[0].split()[1:]]
        return sum(f) - f[3] - f[4], sum(f)  # busy (all but idle and iowait), total

    hz = os.sysconf("SC_CLK_TCK")
    a, (mb, mt) = ours(), machine()
    time.sleep(seconds)
    b, (mb2, mt2) = ours(), machine()
    ncpu = os.cpu_count() or 1
    return (b - a) / hz / seconds, (mb2 - mb) / max(1, mt2 - mt) * ncpu


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--clients", type=int, default=8, help=f"concurrent clients (1..{MAX_CLIENTS})")
    ap.add_argument("--duration", type=float, default=60.0, help=f"seconds of load (<= {MAX_DURATION_S})")
    ap.add_argument("--workers", type=int, default=2, help="server worker processes")
    ap.add_argument("--points", type=int, default=1500, help="points per uploaded cloud")
    ap.add_argument("--resolution", type=int, default=32, help="marching-cubes resolution of each job")
    ap.add_argument("--poll", type=float, default=0.1, help="seconds between status polls of a client")
    ap.add_argument("--fake", action="store_true", help="stand-in pipeline (measures the service alone)")
    ap.add_argument("--fake-delay", type=float, default=2.0, help="seconds per job with --fake")
    ap.add_argument("--json", type=Path, default=None, help="also write the figures here")
    a = ap.parse_args(argv)
    if not 1 <= a.clients <= MAX_CLIENTS:
        ap.error(f"--clients must be in 1..{MAX_CLIENTS}, got {a.clients}")
    if not 0 < a.duration <= MAX_DURATION_S:
        ap.error(f"--duration must be in (0, {MAX_DURATION_S}], got {a.duration}")

    cloud = ply_binary(*sphere_cloud(a.points, rng=0))
    params = {"resolution": str(a.resolution)}
    with tempfile.TemporaryDirectory(prefix="bench-service-") as tmp:
        env = {"RECON_WORKERS": str(a.workers), "FAKE_DELAY": str(a.fake_delay)}
        srv = Server(Path(tmp) / "data", fake=a.fake, env=env, log=Path(tmp) / "server.log").start()
        try:
            # one job first, so numba's caches are warm before timing
            with httpx.Client(base_url=srv.url, timeout=300) as http:
                r = http.post("/v1/reconstructions", params={"wait": 60}, files={"cloud": ("b.ply", cloud)},
                              data=params)
                assert r.status_code in (200, 202), r.text
            out = {"get": [], "post": [], "done": 0, "failed": 0}
            lock, stop = threading.Lock(), threading.Event()
            threads = [threading.Thread(target=client_loop, args=(srv.url, cloud, params, stop, a.poll, out, lock))
                       for _ in range(a.clients)]
            t0 = time.perf_counter()
            for t in threads:
                t.start()
            time.sleep(min(5.0, a.duration / 3))
            busy, machine = cpu_busy(srv.proc.pid, min(10.0, a.duration / 3))
            time.sleep(max(0.0, a.duration - (time.perf_counter() - t0)))
            stop.set()
            for t in threads:
                t.join(120)
            elapsed = time.perf_counter() - t0
        finally:
            srv.stop()
    figures = {
        "clients": a.clients, "workers": a.workers, "duration_s": round(elapsed, 1), "fake": a.fake,
        "points": a.points, "resolution": a.resolution,
        "jobs_done": out["done"], "jobs_failed": out["failed"],
        "jobs_per_minute": round(out["done"] / elapsed * 60.0, 1),
        "service_cores_busy": round(busy, 2), "machine_cores_busy": round(machine, 2),
        "machine_cores": __import__("os").cpu_count(),
        "get_requests": len(out["get"]),
        "get_p50_ms": round(_pct(out["get"], 50), 2), "get_p95_ms": round(_pct(out["get"], 95), 2),
        "get_p99_ms": round(_pct(out["get"], 99), 2),
        "get_mean_ms": round(statistics.fmean(out["get"]) * 1000, 2) if out["get"] else None,
        "post_p50_ms": round(_pct(out["post"], 50), 2), "post_p95_ms": round(_pct(out["post"], 95), 2),
    }
    print(json.dumps(figures, indent=2))
    print(f"GET /v1/reconstructions/{{id}} p95 = {figures['get_p95_ms']} ms "
          f"({'meets' if figures['get_p95_ms'] < 50 else 'misses'} the 50 ms target)")
    if a.json:
        a.json.write_text(json.dumps(figures, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
