"""Per-point against per-cloud noise adaptation of the automatic support.

A unit sphere of 30k points whose upper hemisphere has 7.5x the radial noise of the lower
(sigma 0.015 against 0.002): the per-cloud rule gives the whole cloud one support count, the
per-point rule (`bandwidth.local_noise_ratio`, `per_point_noise=True`, the default) widens the support where the noise
is. Mean distances both ways per hemisphere (|z| > 0.1), against the exact sphere.

Run:  .venv/bin/python benchmarks/bench_noise.py
Writes benchmarks/results/noise.md.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

import reconstruction.pipeline as P
from reconstruction.cloud import PointCloud
from reconstruction.mesh_distance import point_mesh_distance

ROOT = Path(__file__).resolve().parents[1]


def main():
    g = np.random.default_rng(0)
    n = 30_000
    d = g.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    sigma = np.where(d[:, 2] > 0, 0.015, 0.002)
    p = d * (1 + sigma[:, None] * g.normal(size=(n, 1)))
    s = g.normal(size=(100_000, 3))
    s /= np.linalg.norm(s, axis=1, keepdims=True)
    lines = ["| rule | noisy side: truth->mesh / mesh->truth | clean side: truth->mesh / mesh->truth "
             "| median h noisy / clean |", "|---|---|---|---|"]
    for per_point in (False, True):
        rec = P.reconstruct(PointCloud(p), resolution=128, per_point_noise=per_point)
        dist = point_mesh_distance(s, rec.mesh).distance
        v = np.asarray(rec.mesh.vertices)
        ve = np.abs(np.linalg.norm(v, axis=1) - 1.0)
        up = rec.field.points[:, 2] > 0
        h = rec.field.h * rec.canonical.scale
        lines.append(f"| {'per point' if per_point else 'per cloud'} "
                     f"| {dist[s[:, 2] > 0.1].mean():.5f} / {ve[v[:, 2] > 0.1].mean():.5f} "
                     f"| {dist[s[:, 2] < -0.1].mean():.5f} / {ve[v[:, 2] < -0.1].mean():.5f} "
                     f"| {np.median(h[up]):.4f} / {np.median(h[~up]):.4f} |")
        print(lines[-1], flush=True)
    out = ROOT / "benchmarks" / "results" / "noise.md"
    out.write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
