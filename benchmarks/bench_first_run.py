"""First `recon reconstruct` after set-up against the tenth: whole CLI processes, as a user times them.

Each run is a fresh `recon reconstruct CLOUD -o MESH -q` process (interpreter start, imports,
kernel cache loads, reading, reconstruction, writing), timed from outside. The numba cache is
a new empty folder (NUMBA_CACHE_DIR), so the figures do not depend on what this machine
compiled before:

1. `--cold` only: one run on the empty cache without the warm-up (what a user met before
   the set-up compiled the kernels);
2. `recon warmup` on the empty cache (what the set-up does), timed;
3. ten runs in a row; the table gives each and the ratio of the first to the tenth.

Run:  .venv/bin/python benchmarks/bench_first_run.py [--points 20000] [--runs 10] [--cold]
      [--out benchmarks/results/first_run.md]
"""
from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
RECON = [sys.executable, "-m", "service.cli"]


def timed(argv, env) -> float:
    t0 = time.perf_counter()
    subprocess.run(argv, env=env, cwd=ROOT, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - t0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=20000)
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--cold", action="store_true", help="also time one run on the empty cache before the warm-up")
    ap.add_argument("--out", default=None, help="write the table (markdown) here too")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        env = {**os.environ, "NUMBA_CACHE_DIR": os.path.join(tmp, "numba")}
        cloud, mesh = os.path.join(tmp, "torus.ply"), os.path.join(tmp, "mesh.ply")
        subprocess.run(RECON + ["sample", "torus", "-o", cloud, "--points", str(args.points), "--noise", "0.002",
                                "--seed", "1"], env={**os.environ}, cwd=ROOT, check=True, stdout=subprocess.DEVNULL)
        rows = []
        if args.cold:
            rows.append(("cold cache, no warm-up", timed(RECON + ["reconstruct", cloud, "-o", mesh, "-q"], env)))
            env["NUMBA_CACHE_DIR"] = os.path.join(tmp, "numba2")
        warm = timed(RECON + ["warmup"], env)
        rows.append(("`recon warmup` on an empty cache", warm))
        runs = [timed(RECON + ["reconstruct", cloud, "-o", mesh, "-q"], env) for _ in range(args.runs)]
    lines = [f"`recon reconstruct` of a {args.points}-point torus (noise 0.002), whole processes, "
             f"{time.strftime('%Y-%m-%d %H:%M')}", "", "| run | wall s |", "|---|---|"]
    lines += [f"| {name} | {sec:.2f} |" for name, sec in rows]
    lines += [f"| after set-up, run {i + 1} | {sec:.2f} |" for i, sec in enumerate(runs)]
    lines += ["", f"first / tenth: {runs[0] / runs[-1]:.2f}; first / median of runs 2-{len(runs)}: "
                  f"{runs[0] / statistics.median(runs[1:]):.2f}"]
    text = "\n".join(lines) + "\n"
    print(text)
    if args.out:
        Path(args.out).write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
