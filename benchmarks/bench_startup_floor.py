"""What a `recon reconstruct` process pays before it computes anything, against whole peer runs
(issue 11 §1: CLI wall time <= 0.5x the fastest peer as accurate).

Whole processes, `runs` counted rounds after one uncounted, the commands interleaved within a
round: the interpreter; the imports of numpy, scipy.spatial and numba (the stack the kernels
need); `import reconstruction.pipeline`; `recon reconstruct`; and the peers' command lines of
`peer_cli.py` (APSS, ball pivoting, Open3D Poisson) on the same cloud. Then, in one process,
`reconstruct()` twice: the first call loads every numba kernel from the on-disk cache, the
second does not; their difference is the cache's load time. The imports plus that load are a
floor under any `recon reconstruct` run, whatever its work costs.

Run:  .venv/bin/python benchmarks/bench_startup_floor.py /tmp/bcw/torus_20k.ply [runs]
      (the cloud: `recon sample torus --points 20000 --noise 0.002 --seed 1 --no-normals -o torus_20k.ply`)
"""
from __future__ import annotations

import os
import statistics
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
BIN = os.path.dirname(sys.executable)
PY = sys.executable
RECON = os.path.join(BIN, "recon")


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if not argv:
        print(__doc__)
        return 2
    cloud = argv[0]
    runs = int(argv[1]) if len(argv) > 1 else 5
    tmp = tempfile.mkdtemp(prefix="floor-")
    peer = os.path.join(HERE, "peer_cli.py")
    cmds = {
        "python -c pass": [PY, "-c", "pass"],
        "import numpy": [PY, "-c", "import numpy"],
        "import numpy, scipy.spatial": [PY, "-c", "import numpy, scipy.spatial"],
        "import numpy, scipy.spatial, numba": [PY, "-c", "import numpy, scipy.spatial, numba"],
        "import reconstruction.pipeline": [PY, "-c", "import reconstruction.pipeline"],
        "recon reconstruct": [RECON, "reconstruct", cloud, "-o", os.path.join(tmp, "ours.ply"), "-q"],
        "apss (peer_cli.py)": [PY, peer, "apss", cloud, os.path.join(tmp, "apss.ply")],
        "bpa (peer_cli.py)": [PY, peer, "bpa", cloud, os.path.join(tmp, "bpa.ply")],
        "poisson (peer_cli.py)": [PY, peer, "poisson", cloud, os.path.join(tmp, "poisson.ply")],
    }
    times: dict = {k: [] for k in cmds}
    for r in range(runs + 1):
        for k, c in cmds.items():
            t0 = time.perf_counter()
            subprocess.run(c, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            if r:
                times[k].append(time.perf_counter() - t0)
    print(f"Command: `.venv/bin/python benchmarks/bench_startup_floor.py {cloud} {runs}`\n")
    print("| process | median wall s | min-max s |\n|---|---|---|")
    for k, v in times.items():
        print(f"| {k} | {statistics.median(v):.2f} | {min(v):.2f}-{max(v):.2f} |")
    code = ("import sys, time; from reconstruction.io import read_cloud; from reconstruction.pipeline import reconstruct; "
            "c = read_cloud(sys.argv[1]); t0 = time.perf_counter(); reconstruct(c); t1 = time.perf_counter(); "
            "reconstruct(c); t2 = time.perf_counter(); print(t1 - t0, t2 - t1)")
    pairs = [subprocess.run([PY, "-c", code, cloud], capture_output=True, text=True, check=True).stdout.split()
             for _ in range(3)]
    first = statistics.median(float(a) for a, _ in pairs)
    second = statistics.median(float(b) for _, b in pairs)
    print(f"| reconstruct(), first call in a process (median of 3) | {first:.2f} | |")
    print(f"| reconstruct(), second call | {second:.2f} | |")
    print(f"| numba kernels loaded from the cache (first - second) | {first - second:.2f} | |")
    floor = statistics.median(times["import numpy, scipy.spatial, numba"]) + first - second
    fastest = min(statistics.median(times[k]) for k in cmds if "peer_cli" in k)
    print(f"\nfloor (imports + cache load) {floor:.2f} s; 0.5 x the fastest peer {0.5 * fastest:.2f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
