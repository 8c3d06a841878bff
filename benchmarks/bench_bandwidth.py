"""Automatic per-point bandwidth against the best single fixed bandwidth.

For each cloud (raw XYZ, no normals) the reconstruction runs once with
``bandwidth="auto"`` and once per fixed bandwidth of a sweep (multiples of the
cloud's median automatic bandwidth); the table gives F-score at 0.5 % of the
diagonal, Chamfer (mean of both directions) and Hausdorff against the exact
surface of the cloud's sidecar. Clouds: the non-uniform ellipsoid (density 10x
from one end to the other) and noisy ones (the sample sphere, plus a torus with
noise 0.3x and 0.6x its point spacing made here with the scanner).

Run:  .venv/bin/python benchmarks/bench_bandwidth.py [--resolution 128]
Writes benchmarks/results/bandwidth.md.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from reconstruction.cloud import PointCloud
from reconstruction.errors import ReconstructionError
from reconstruction.io import read_cloud
from reconstruction.metrics import evaluate
from reconstruction.pipeline import reconstruct
from reconstruction.scanner import sample_surface
from reconstruction.shapes import get_shape

ROOT = Path(__file__).resolve().parents[1]
FACTORS = (0.5, 0.75, 1.0, 1.5, 2.0)


def clouds():
    for name in ("ellipsoid_density", "sphere_noisy"):
        side = json.loads((ROOT / "sample_clouds" / f"{name}.json").read_text())
        yield name, read_cloud(ROOT / "sample_clouds" / f"{name}.xyz"), get_shape(side["shape"], **side["params"])
    torus = get_shape("torus")
    for rel in (0.3, 0.6):
        n = 20000
        spacing = float(np.sqrt(sample_surface(torus, 100, rng=0).meta["area"] / n))
        c = sample_surface(torus, n, noise=rel * spacing, rng=11)
        yield f"torus_noise{rel:g}s", PointCloud(c.points), torus


def run(cloud, truth, resolution, **kw):
    t0 = time.perf_counter()
    try:
        rec = reconstruct(cloud, resolution=resolution, **kw)
    except ReconstructionError as exc:
        return None, str(exc)
    m = evaluate(rec.mesh, truth, n_samples=60_000)
    m["seconds"] = time.perf_counter() - t0
    m["median_bandwidth"] = rec.stats["median_bandwidth"]
    return m, None


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--resolution", type=int, default=128)
    args = ap.parse_args(argv)
    lines = ["| cloud | bandwidth | F-score | Chamfer | Hausdorff | s |", "|---|---|---|---|---|---|"]
    summary = []
    for name, cloud, truth in clouds():
        auto, _ = run(cloud, truth, args.resolution)
        h0 = auto["median_bandwidth"]
        rows = [("auto", auto)]
        for f in FACTORS:
            m, err = run(cloud, truth, args.resolution, bandwidth=f * h0)
            rows.append((f"{f:g} x median ({f * h0:.4f})", m))
        # The best fixed bandwidth by F-score, ties broken by Chamfer.
        best_fixed = max((m for _, m in rows[1:] if m), key=lambda m: (round(m["f_score"], 4), -m["chamfer"]),
                         default=None)
        for label, m in rows:
            if m is None:
                lines.append(f"| {name} | {label} | failed | | | |")
                continue
            lines.append(f"| {name} | {label} | {m['f_score']:.4f} | {m['chamfer']:.6f} | {m['hausdorff']:.4f} "
                         f"| {m['seconds']:.1f} |")
        best_label = next(label for label, m in rows[1:] if m is best_fixed)
        summary.append((name, auto, best_label.split(" (")[0], best_fixed))
        print("\n".join(lines[-len(rows):]), flush=True)
    # Best fixed = the highest F-score, ties broken by the lower Chamfer. More digits here:
    # the auto and the best fixed Chamfer can agree to the table's five decimals.
    lines += ["", "| cloud | auto F | auto Chamfer | auto Hausdorff | best fixed | its F | its Chamfer | its Hausdorff |",
              "|---|---|---|---|---|---|---|---|"]
    lines += [f"| {n} | {a['f_score']:.4f} | {a['chamfer']:.6f} | {a['hausdorff']:.4f} | {lab} | {b['f_score']:.4f} "
              f"| {b['chamfer']:.6f} | {b['hausdorff']:.4f} |" for n, a, lab, b in summary]
    out = ROOT / "benchmarks" / "results" / "bandwidth.md"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(lines) + "\n")
    print("\n".join(lines[-len(summary) - 2:]))


if __name__ == "__main__":
    main()
