"""What input bombs cost the web process (issue 10): peak RSS of the `recon serve` process and
the slowest /v1/health answer while three bombs are uploaded at once.

Bombs: a 20M-point LAZ (all points equal: a few hundred KB), a 60 MB XYZ of 10M lines, and
a 2048x2048 implicit render of a small job. Before the hardening the web process decoded the
first two itself (+1.3 GB and +1.15 GB, seconds to minutes) and ray cast the third (210 s).

    .venv/bin/python benchmarks/bench_bombs.py [--out benchmarks/results/bombs.md]
"""
from __future__ import annotations

import argparse
import io
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def laz_bomb(n: int = 20_000_000) -> bytes:
    import laspy

    header = laspy.LasHeader(point_format=0, version="1.2")
    header.scales, header.offsets = np.full(3, 0.001), np.zeros(3)
    las = laspy.LasData(header)
    las.points = laspy.ScaleAwarePointRecord.zeros(n, header=header)
    buf = io.BytesIO()
    las.write(buf, do_compress=True)
    return buf.getvalue()


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return 0.0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bombs-"))
    port = 8790
    env = {**os.environ, "RECON_MAX_UPLOAD_BYTES": str(200 << 20), "RECON_RENDER_TIMEOUT_S": "30"}
    srv = subprocess.Popen([sys.executable, "-m", "service.cli", "serve", "--port", str(port), "--data-dir",
                            str(tmp / "data"), "--log-level", "warning"], cwd=ROOT, env=env,
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    url = f"http://127.0.0.1:{port}"
    try:
        for _ in range(600):
            try:
                if httpx.get(url + "/v1/health", timeout=1).status_code == 200:
                    break
            except httpx.HTTPError:
                time.sleep(0.2)
        # A small job for the render bomb.
        torus = (ROOT / "sample_clouds" / "torus.xyz").read_bytes()
        job = httpx.post(url + "/v1/reconstructions?wait=60", files={"cloud": ("t.xyz", torus)},
                         data={"resolution": "48"}, timeout=120).json()
        laz = laz_bomb()
        xyz = b"0.5 0.25 0.125\n" * 4_000_000  # 60 MB
        rows, peak, slowest, done = [], [rss_mb(srv.pid)], [0.0], threading.Event()
        base = peak[0]

        def watch():
            while not done.is_set():
                peak.append(rss_mb(srv.pid))
                t0 = time.perf_counter()
                try:
                    httpx.get(url + "/v1/health", timeout=60)
                except httpx.HTTPError:
                    pass
                slowest[0] = max(slowest[0], time.perf_counter() - t0)
                time.sleep(0.1)

        def upload(name, data, fmt):
            t0 = time.perf_counter()
            r = httpx.post(f"{url}/v1/reconstructions?format={fmt}", content=data,
                           headers={"content-type": "application/octet-stream"}, timeout=300)
            rows.append((f"{name} ({len(data) / 1e6:.1f} MB)", r.status_code, r.json().get("error"),
                         time.perf_counter() - t0))

        def render():
            t0 = time.perf_counter()
            r = httpx.get(f"{url}{job['links']['render']}",
                          params={"width": 2048, "height": 2048, "surface": "implicit"}, timeout=300)
            rows.append(("implicit render 2048x2048", r.status_code,
                         r.json().get("error") if r.status_code != 200 else "", time.perf_counter() - t0))

        w = threading.Thread(target=watch)
        w.start()
        threads = [threading.Thread(target=upload, args=("LAZ declaring 20M points", laz, "laz")),
                   threading.Thread(target=upload, args=("XYZ of 4M lines", xyz, "xyz")),
                   threading.Thread(target=render)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        done.set()
        w.join()
        lines = ["| request | status | error | seconds |", "|---|---|---|---|"]
        lines += [f"| {n} | {s} | {e} | {t:.2f} |" for n, s, e, t in rows]
        lines += ["", f"web process RSS: {base:.0f} MB before, {max(peak):.0f} MB peak during the three; "
                      f"slowest /v1/health meanwhile {slowest[0]:.2f} s"]
        text = "\n".join(lines)
        print(text)
        if args.out:
            Path(args.out).write_text("# Input bombs against `recon serve` (benchmarks/bench_bombs.py)\n\n"
                                      + text + "\n")
    finally:
        srv.terminate()
        srv.wait(30)
        shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
