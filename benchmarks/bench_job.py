"""One service job as a user times it, upload to mesh ready (``?wait=``), against the same
reconstruction in process.

Starts `recon serve` (one worker, a temporary data directory) on a free loopback port. For each
cloud file: one job first (untimed: the forkserver's first fork, file caches), then `--runs`
jobs, each timed from the start of the upload (``POST /v1/reconstructions?wait=60``) to the
200 answer with the finished job, and then the mesh download (``GET .../mesh``). In between,
in this process, `reconstruct()` on the same cloud (its second call and later: warm kernels),
and the job's own stage timings. Reports the medians and the ratio job / in-process.

Run:  .venv/bin/python benchmarks/bench_job.py CLOUD [CLOUD ...] [--runs 3] [--out FILE.md]
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
import warnings
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests" / "service"))
sys.path.insert(0, str(ROOT / "benchmarks"))

from common import machine_summary  # noqa: E402
from service_server import Server  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("clouds", nargs="+")
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    from reconstruction.io import read_cloud
    from reconstruction.pipeline import reconstruct

    lines = ["# A service job, upload to mesh, against `reconstruct()` in process\n", f"{machine_summary()}\n",
             f"Command: `.venv/bin/python benchmarks/bench_job.py {' '.join(sys.argv[1:] if argv is None else argv)}`; "
             f"medians of {a.runs} runs (jobs and in-process calls interleaved, after one of each untimed); "
             "`recon serve` with one worker.\n",
             "| cloud | points | job: upload to 200 s | mesh download s | job's own pipeline s | in process s | "
             "job / in process |", "|---|---|---|---|---|---|---|"]
    with tempfile.TemporaryDirectory(prefix="bench-job-") as tmp:
        srv = Server(Path(tmp) / "data", fake=False, env={"RECON_WORKERS": "1"}, log=Path(tmp) / "server.log").start()
        try:
            with httpx.Client(base_url=srv.url, timeout=300) as http:
                for path in a.clouds:
                    data = Path(path).read_bytes()
                    cloud = read_cloud(path)
                    job_s, get_s, own_s, local_s = [], [], [], []
                    for rnd in range(-1, a.runs):
                        t0 = time.perf_counter()
                        r = http.post("/v1/reconstructions", params={"wait": 60},
                                      files={"cloud": (os.path.basename(path), data)})
                        t1 = time.perf_counter()
                        if r.status_code != 200:
                            raise SystemExit(f"job on {path}: HTTP {r.status_code}: {r.text[:300]}")
                        job = r.json()
                        m = http.get(f"/v1/reconstructions/{job['id']}/mesh")
                        t2 = time.perf_counter()
                        if m.status_code != 200:
                            raise SystemExit(f"mesh of {path}: HTTP {m.status_code}")
                        with warnings.catch_warnings():
                            warnings.simplefilter("ignore")
                            t3 = time.perf_counter()
                            rec = reconstruct(cloud)
                            t4 = time.perf_counter()
                        timings = job.get("timings") or {}
                        print(f"{os.path.basename(path)} run {rnd + 1}: job {t1 - t0:.2f} s, download {t2 - t1:.2f} s, "
                              f"in process {t4 - t3:.2f} s ({rec.timings['total']:.2f} s pipeline)", flush=True)
                        if rnd >= 0:
                            job_s.append(t1 - t0)
                            get_s.append(t2 - t1)
                            own_s.append(sum(v for k, v in timings.items() if k not in ("total", "reading", "writing")))
                            local_s.append(t4 - t3)
                    med = [statistics.median(x) for x in (job_s, get_s, own_s, local_s)]
                    lines.append(f"| {os.path.basename(path)} | {len(cloud)} | {med[0]:.2f} | {med[1]:.2f} | "
                                 f"{med[2]:.2f} | {med[3]:.2f} | {med[0] / med[3]:.2f} |")
        finally:
            srv.stop()
    text = "\n".join(lines) + "\n"
    print(text)
    if a.out:
        Path(a.out).write_text(text, encoding="utf-8")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
