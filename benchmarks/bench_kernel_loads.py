"""Loading the cached numba kernels in a fresh process: with and without numba's registry refresh.

Each run is a fresh interpreter (the kernel cache warm, as after `recon warmup`) that reads a
cloud and calls `reconstruct()` once, with every `Dispatcher._compile_for_args` timed: that is
where a first call loads its signature from the disk cache (or compiles it). The variants
alternate run by run:

- ``light``: the default, `reconstruction.kernel_cache.light_cache_loads` (the cache load
  skips numba's registry refresh);
- ``numba's own``: the same with that import hook taken out before numba is imported, so
  numba's own `Cache.load_overload` runs.

Reported per variant, medians over the runs: seconds loading all kernels, seconds of the first
kernel (the refresh's share is there), kernels loaded, kernels compiled (must be 0: a compile
means the cache was cold and the figures mean nothing), the pipeline's total, and whether
numba's lowering registries were imported (`numba.np.random.generator_core`).

Run:  .venv/bin/python benchmarks/bench_kernel_loads.py CLOUD [--runs 5] [--out FILE]
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import textwrap

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)

CHILD = r"""
import json, sys, time
import reconstruction, reconstruction.kernel_cache as kc
if {numbas_own}:
    sys.meta_path[:] = [f for f in sys.meta_path if not isinstance(f, kc._PatchCachingOnImport)]
import numba.core.dispatcher as D
loads = []
orig = D.Dispatcher._compile_for_args
def timed(self, *a, **k):
    hits = sum(self.stats.cache_hits.values())
    t = time.perf_counter()
    try:
        return orig(self, *a, **k)
    finally:
        loads.append((time.perf_counter() - t, sum(self.stats.cache_hits.values()) > hits))
D.Dispatcher._compile_for_args = timed
from reconstruction.io import read_cloud
from reconstruction.pipeline import reconstruct
r = reconstruct(read_cloud({cloud!r}))
print(json.dumps({{"loads_s": sum(t for t, _ in loads), "first_s": loads[0][0] if loads else 0.0,
                  "loaded": sum(1 for _, hit in loads if hit), "compiled": sum(1 for _, hit in loads if not hit),
                  "total_s": r.timings["total"], "registries": "numba.np.random.generator_core" in sys.modules}}))
"""


def one(cloud: str, numbas_own: bool) -> dict:
    code = textwrap.dedent(CHILD.format(numbas_own=numbas_own, cloud=os.path.abspath(cloud)))
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=600)
    if out.returncode != 0:
        raise RuntimeError(out.stderr[-2000:])
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("cloud")
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--out", default=None, help="also write the table (markdown) here")
    a = ap.parse_args(argv)
    one(a.cloud, False)  # uncounted: the file cache, and a compile if the kernel cache is cold
    runs = {"light": [], "numba's own": []}
    for _ in range(a.runs):
        runs["light"].append(one(a.cloud, False))
        runs["numba's own"].append(one(a.cloud, True))
    lines = [f"Command: `.venv/bin/python benchmarks/bench_kernel_loads.py {a.cloud} --runs {a.runs}`; medians of "
             f"{a.runs} fresh processes per variant, alternating.", "",
             "| variant | loading all kernels s | first kernel s | kernels loaded | compiled | pipeline total s "
             "| registries imported |", "|---|---|---|---|---|---|---|"]
    for name, rs in runs.items():
        med = {k: statistics.median(r[k] for r in rs) for k in ("loads_s", "first_s", "total_s")}
        lines.append(f"| {name} | {med['loads_s']:.3f} | {med['first_s']:.3f} | {rs[0]['loaded']} | "
                     f"{max(r['compiled'] for r in rs)} | {med['total_s']:.3f} | {any(r['registries'] for r in rs)} |")
    text = "\n".join(lines)
    print(text)
    if a.out:
        with open(a.out, "w") as f:
            f.write("# Cached kernel loads in a fresh process\n\n" + text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
