"""Scale-out benchmark (issue 9): `recon reconstruct --tiles auto` on LiDAR-like and closed scans
of 1M-30M points, against Open3D's Poisson on the same cloud, in one run.

For each size the cloud is generated once (`make_lidar.py`, cached under --cache) as a binary
PLY; then, each in a fresh process measured alone:

- ours: the CLI, start-up, streaming, a LocalCluster of --workers single-threaded workers and
  writing included; wall seconds, the CLI process's peak RSS (the driver: store, plan, welding)
  and the largest peak RSS of any worker process (polled over the process tree);
- Open3D Poisson (`benchmarks/poisson.py`: Open3D's normals and tangent-plane orientation) at
  the depth whose grid matches our cell (2^depth ~ our resolution x 1.1), with a time limit;
- accuracy of both meshes against the exact surface the cloud was scanned from
  (`reconstruction.metrics.evaluate`: F-score at 0.5 % of the diagonal, Chamfer, Hausdorff).

    .venv/bin/python benchmarks/bench_tiles.py --kind lidar --points 1e6 3e6 10e6 --workers 2
    .venv/bin/python benchmarks/bench_tiles.py --kind lidar --points 1e6 --workers 1   # speed-up

Prints a markdown table; --out FILE also writes it (benchmarks/results/tiles.md).
"""
from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import markdown_table, vm_hwm_mb  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
PY = sys.executable
RECON = str(Path(PY).parent / "recon")


def _tree_peaks(pid: int, stop: threading.Event, peaks: dict, poll: float = 0.2) -> None:
    """Peak VmHWM of `pid` and every descendant, polled until `stop` (psutil walks the tree)."""
    import psutil

    root = psutil.Process(pid)
    while not stop.is_set():
        try:
            procs = [root] + root.children(recursive=True)
        except psutil.Error:
            break
        for p in procs:
            hwm = vm_hwm_mb(p.pid)
            if hwm is not None:
                try:
                    name = " ".join(p.cmdline()[:3])
                except psutil.Error:
                    name = "?"
                peaks[p.pid] = (max(hwm, peaks.get(p.pid, (0, ""))[0]), name)
        stop.wait(poll)


def run_measured(argv: list[str], timeout: float) -> dict:
    """Run argv; wall seconds, its own peak RSS and its descendants' largest, return code."""
    import subprocess

    t0 = time.perf_counter()
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    stop, peaks = threading.Event(), {}
    th = threading.Thread(target=_tree_peaks, args=(proc.pid, stop, peaks), daemon=True)
    th.start()
    try:
        out, err = proc.communicate(timeout=timeout)
        timed_out = False
    except subprocess.TimeoutExpired:
        import psutil

        for c in psutil.Process(proc.pid).children(recursive=True):
            c.kill()
        proc.kill()
        out, err = proc.communicate()
        timed_out = True
    seconds = time.perf_counter() - t0
    stop.set()
    th.join()
    own = peaks.get(proc.pid, (None, ""))[0]
    others = [v for k, (v, _) in peaks.items() if k != proc.pid]
    return {"rc": proc.returncode, "seconds": seconds, "driver_mb": own, "worker_mb": max(others, default=None),
            "stdout": out, "stderr": err, "timed_out": timed_out}


POISSON = """
import sys, json, time
sys.path.insert(0, {bench!r})
from poisson import poisson_reconstruct
from reconstruction.io import read_cloud, write_mesh
t0 = time.perf_counter()
c = read_cloud({path!r})
mesh, t = poisson_reconstruct(c.points, depth={depth})
write_mesh(mesh, {out!r})
print(json.dumps({{"seconds": time.perf_counter() - t0, "faces": len(mesh.faces)}}))
"""


def _accuracy(mesh, cloud, truth, kind: str) -> dict:
    """Closed scan: `metrics.evaluate` against the exact surface (F at 0.5 % of the diagonal).
    LiDAR tile: precision against the exact surface, recall against the surface the scanners
    saw (`make_lidar.visible_f_score`; the tile's bottom and shadows were never scanned), at
    0.1 % of the diagonal (0.11 m; 0.5 % would be 0.57 m, wider than the parapet)."""
    import make_lidar

    from reconstruction.metrics import evaluate

    if kind == "closed":
        m = evaluate(mesh, truth, n_samples=200_000)
        return {k: m[k] for k in ("f_score", "precision", "recall", "chamfer", "hausdorff")}
    pts = cloud.points
    tau = 0.001 * float(np.linalg.norm(pts.max(axis=0) - pts.min(axis=0)))
    f = make_lidar.visible_f_score(mesh, cloud, truth, tau)
    return {"f_score": f.f, "precision": f.precision, "recall": f.recall}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--kind", choices=["lidar", "closed"], default="lidar")
    ap.add_argument("--points", type=float, nargs="+", default=[1e6])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--tiles", default="auto", help="--tiles of recon reconstruct (auto, none or N)")
    ap.add_argument("--cache", default="/tmp/recon-bench-tiles")
    ap.add_argument("--no-poisson", action="store_true")
    ap.add_argument("--timeout", type=float, default=1800)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    import make_lidar

    from reconstruction.io import read_mesh

    cache = Path(args.cache)
    cache.mkdir(parents=True, exist_ok=True)
    rows = []
    for n in (int(x) for x in args.points):
        cloud_path = cache / f"{args.kind}_{n}.ply"
        maker = make_lidar.lidar_scene if args.kind == "lidar" else make_lidar.closed_scan
        t0 = time.perf_counter()
        cloud, truth = maker(n, seed=0)
        if not cloud_path.exists():
            from reconstruction.io import write_cloud

            write_cloud(cloud, cloud_path)
        n_real = len(cloud)
        print(f"# {args.kind} {n_real} points: generated in {time.perf_counter() - t0:.1f} s", flush=True)
        out = cache / f"ours_{args.kind}_{n}_{args.workers}w_{args.tiles}.ply"
        r = run_measured([RECON, "reconstruct", str(cloud_path), "-o", str(out), "--tiles", args.tiles, "--dask-workers",
                          str(args.workers), "-q", "--json"], args.timeout)
        row = {"cloud": f"{args.kind} {n_real / 1e6:.1f}M", "method": f"ours, tiles {args.tiles}, {args.workers} workers",
               "seconds": r["seconds"], "driver_mb": r["driver_mb"], "worker_mb": r["worker_mb"]}
        if r["rc"] == 0:
            info = json.loads(r["stdout"])
            st = info["stats"]
            row.update(tiles=st.get("tiles", 1), resolution=st["resolution"], triangles=st["triangles"],
                       watertight=st["watertight"])
            # Printed with the row (not in the table): the stages' seconds and which step set the
            # workers' peak memory (`tiles._peak_mb`).
            row.update(stages=info.get("timings"), worker_peak_by_step=st.get("worker_peak_mb"),
                       tile_seconds_max=st.get("tile_seconds_max"), points_used=st.get("points_used"))
            row.update(_accuracy(read_mesh(out), cloud, truth, args.kind))
        else:
            row["note"] = f"failed rc {r['rc']}: {r['stderr'][-300:]}"
        rows.append(row)
        print(json.dumps(row, default=str), flush=True)
        if not args.no_poisson and r["rc"] == 0:
            depth = int(np.clip(np.ceil(np.log2(row["resolution"] * 1.1)), 6, 12))
            pout = cache / f"poisson_{args.kind}_{n}.ply"
            code = POISSON.format(bench=str(Path(__file__).resolve().parent), path=str(cloud_path), depth=depth,
                                  out=str(pout))
            p = run_measured([PY, "-c", code], args.timeout)
            prow = {"cloud": row["cloud"], "method": f"Open3D Poisson d{depth}", "seconds": p["seconds"],
                    "driver_mb": p["driver_mb"], "worker_mb": None}
            if p["rc"] == 0:
                prow.update(triangles=json.loads(p["stdout"].strip().splitlines()[-1])["faces"],
                            **_accuracy(read_mesh(pout), cloud, truth, args.kind))
            else:
                prow["note"] = "timed out" if p["timed_out"] else f"failed rc {p['rc']}: {p['stderr'][-200:]}"
            rows.append(prow)
            print(json.dumps(prow, default=str), flush=True)
    cols = [("cloud", "cloud"), ("method", "method"), ("seconds", "wall s"), ("driver_mb", "driver MB"),
            ("worker_mb", "worker peak MB"), ("tiles", "tiles"), ("resolution", "res"), ("triangles", "triangles"),
            ("watertight", "watertight"), ("f_score", "F"), ("precision", "precision"), ("recall", "recall"),
            ("chamfer", "Chamfer"), ("hausdorff", "Hausdorff"), ("note", "note")]
    table = markdown_table(rows, cols)
    print(table)
    if args.out:
        Path(args.out).write_text(f"`{' '.join(sys.argv)}`\n\n{table}\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
