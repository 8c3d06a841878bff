"""The driver's memory over a tiled run, stage by stage (issue 9: the client process <= 1 GB).

Runs `reconstruction.tiles.reconstruct_file` in this process (the driver) on a local cluster of
2 worker processes and samples this process's VmRSS every 50 ms with the stage the progress
callback last reported. Prints the peak, the peak per stage and the stages' seconds, and saves
the samples next to the output mesh (OUT.mem.json). The whole-process VmHWM of `recon
reconstruct` (what `bench_tiles.py` reports as "driver MB") is the same process's peak.

Run:  .venv/bin/python benchmarks/trace_driver_memory.py /tmp/recon-bench-tiles/closed_10000000.ply /tmp/closed10.ply
"""
from __future__ import annotations

import json
import resource
import sys
import threading
import time

STAGE = ["start"]
LOG: list = []


def _rss_mb() -> float:
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmRSS"):
                return int(line.split()[1]) / 1024
    return 0.0


def _sample() -> None:
    while True:
        LOG.append((time.perf_counter(), _rss_mb(), STAGE[0]))
        time.sleep(0.05)


def _progress(stage: str, fraction: float) -> None:
    STAGE[0] = stage


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 2:
        print(__doc__)
        return 2
    from reconstruction.tiles import reconstruct_file

    threading.Thread(target=_sample, daemon=True).start()
    rec = reconstruct_file(argv[0], argv[1], tiles="auto", dask_workers=2, progress=_progress)
    STAGE[0] = "done"
    time.sleep(0.2)
    peak = max(LOG, key=lambda r: r[1])
    by_stage: dict = {}
    for _, mb, stage in LOG:
        by_stage[stage] = max(by_stage.get(stage, 0.0), mb)
    print(f"peak {peak[1]:.0f} MB in '{peak[2]}'; VmHWM {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB")
    print("peak MB by stage:", json.dumps({k: round(v) for k, v in by_stage.items()}))
    print("seconds:", json.dumps({k: round(v, 1) for k, v in rec.timings.items()}))
    with open(argv[1] + ".mem.json", "w") as fh:
        json.dump(LOG, fh)
    return 0


if __name__ == "__main__":  # the local cluster's worker processes import this module
    raise SystemExit(main())
