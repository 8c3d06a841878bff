"""Calibration of the curvature-limited support model (`reconstruction/bandwidth.py`).

Bias: a clean unit sphere (2000 and 8000 points), `MLSField` with a fixed support count n
and the true normals, evaluated on 20 000 points of the true sphere: the mean value is the
fit's offset, compared with the model's H m2 r^2 / 2 (r^2 = n A / pi). Their ratio is
`support.BIAS_CALIBRATION`.
Variance: the same sphere (8000 points) with radial noise 0.3 and 0.6 spacings; the
standard deviation of (noisy field - clean field) on the true sphere against the model's
sigma / sqrt(eta n).

Run:  .venv/bin/python benchmarks/bench_support_model.py
Writes benchmarks/results/support_model.md.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from reconstruction.cloud import PointCloud
from reconstruction.graphs import proximity_graph, prune_cross_edges
from reconstruction.normals import estimate_normals
from reconstruction.scanner import sample_surface
from reconstruction.shapes import get_shape
from reconstruction.bandwidth import KERNEL_MOMENTS
from reconstruction.surface import fit_surface

ROOT = Path(__file__).resolve().parents[1]


def graph(points):
    """The k-SIG the surface is fitted over, edges across the surface pruned with PCA normals."""
    g = proximity_graph(points)
    return prune_cross_edges(g, points, estimate_normals(points, g))


def main():
    m2, eta = KERNEL_MOMENTS["wendland"]
    sphere = get_shape("sphere")
    truth = sample_surface(sphere, 20_000, rng=2).points
    lines = ["| points | support n | measured offset | model H m2 n A / 2pi | ratio |", "|---|---|---|---|---|"]
    for n_points in (2000, 8000):
        c = sample_surface(sphere, n_points, rng=1)
        area = 4 * np.pi / n_points
        for n in (12, 20, 30, 50, 80):
            v, _ = fit_surface(PointCloud(c.points, normals=c.normals), graph(c.points), support_points=n).evaluate(truth)
            model = 1.0 * m2 * n * area / (2 * np.pi)
            lines.append(f"| {n_points} | {n} | {np.nanmean(v):.5f} | {model:.5f} | {np.nanmean(v) / model:.2f} |")
    lines += ["", "| noise / spacing | support n | measured sd | model sigma / sqrt(eta n) | ratio |",
              "|---|---|---|---|---|"]
    n_points = 8000
    spacing = np.sqrt(4 * np.pi / n_points)
    clean = sample_surface(sphere, n_points, rng=1)
    for rel in (0.3, 0.6):
        noisy = sample_surface(sphere, n_points, noise=rel * spacing, rng=1)
        for n in (12, 30, 60, 120):
            v, _ = fit_surface(PointCloud(noisy.points, normals=clean.normals), graph(noisy.points), support_points=n).evaluate(truth)
            v0, _ = fit_surface(PointCloud(clean.points, normals=clean.normals), graph(clean.points), support_points=n).evaluate(truth)
            sd = float(np.nanstd(v - v0))
            model = rel * spacing / np.sqrt(eta * n)
            lines.append(f"| {rel} | {n} | {sd:.5f} | {model:.5f} | {sd / model:.2f} |")
    out = ROOT / "benchmarks" / "results" / "support_model.md"
    out.write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
