"""Proximity graphs (kNN, k-SIG, pruned Delaunay) and normals (PCA + orientation) at 100k and 1M points.

Run from the repository root::

    .venv/bin/python benchmarks/bench_graphs.py            # 100k and 1M
    .venv/bin/python benchmarks/bench_graphs.py 200000     # other sizes
    .venv/bin/python benchmarks/bench_graphs.py --delaunay-max 1000000

The cloud is an area-uniform sample of a torus (R = 1, r = 0.35) with Gaussian
noise of 0.15 x spacing, the regime of the orientation tests. Every stage is
timed after a warm-up call on 2000 points, so numba compilation is not counted.
The 3D Delaunay tetrahedralisation (qhull, single-threaded) is run up to
``--delaunay-max`` points (default 100 000). "agree" is the share of oriented
normals on the side of the true ones; "deg" the mean number of edges per point.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import machine_summary, markdown_table, peak_rss_mb  # noqa: E402

from reconstruction.graphs import k_sig_graph, knn_graph, pruned_delaunay_graph  # noqa: E402
from reconstruction.normals import estimate_normals  # noqa: E402
from reconstruction.orientation import orient_normals  # noqa: E402


def torus_cloud(n: int, rng: np.random.Generator, noise: float = 0.15):
    """Area-uniform torus sample with noise (in spacings); returns points, true normals, spacing."""
    big, small = 1.0, 0.35
    uv = np.empty((0, 2))
    while uv.shape[0] < n:
        cand = rng.uniform(0, 2 * np.pi, size=(2 * n, 2))
        keep = rng.uniform(size=2 * n) < (big + small * np.cos(cand[:, 1])) / (big + small)
        uv = np.vstack([uv, cand[keep]])
    u, v = uv[:n, 0], uv[:n, 1]
    nrm = np.column_stack([np.cos(v) * np.cos(u), np.cos(v) * np.sin(u), np.sin(v)])
    p = np.column_stack([big * np.cos(u), big * np.sin(u), np.zeros(n)]) + small * nrm
    s = np.sqrt(4 * np.pi ** 2 * big * small / n)
    return p + noise * s * rng.normal(size=p.shape), nrm, s


def run(n: int, delaunay_max: int) -> dict:
    rng = np.random.default_rng(0)
    p, truth, _ = torus_cloud(n, rng)
    row: dict = {"n": n}

    def clock(name, fn):
        t0 = time.perf_counter()
        out = fn()
        row[name] = time.perf_counter() - t0
        return out

    tree = clock("tree", lambda: cKDTree(p))
    g_knn = clock("knn8", lambda: knn_graph(p, 8, tree=tree))
    g = clock("ksig4", lambda: k_sig_graph(p, 4, tree=tree))
    row["deg_knn"] = g_knn.nnz / n
    row["deg_ksig"] = g.nnz / n
    del g_knn
    if n <= delaunay_max:
        g_del = clock("delaunay", lambda: pruned_delaunay_graph(p, tree=tree))
        row["deg_del"] = g_del.nnz / n
        del g_del
    nrm = clock("pca", lambda: estimate_normals(p, g))
    out = clock("orient", lambda: orient_normals(p, nrm, graph=g, tree=tree))
    row["agree"] = float(np.mean((out * truth).sum(axis=1) > 0))
    row["rss"] = peak_rss_mb()
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sizes", nargs="*", type=int, default=[100_000, 1_000_000])
    ap.add_argument("--delaunay-max", type=int, default=100_000)
    args = ap.parse_args(argv)
    run(2000, 2000)  # warm-up: compile (or load) the numba kernels
    rows = []
    for n in args.sizes:
        rows.append(run(n, args.delaunay_max))
        print(f"done n={n}", file=sys.stderr, flush=True)
    print(machine_summary())
    print()
    print(markdown_table(rows, [("n", "points"), ("tree", "KD-tree s"), ("knn8", "kNN(8) s"), ("deg_knn", "deg"),
                                ("ksig4", "4-SIG s"), ("deg_ksig", "deg"), ("delaunay", "pruned Delaunay s"),
                                ("deg_del", "deg"), ("pca", "PCA normals s"), ("orient", "orientation s"),
                                ("agree", "agree"), ("rss", "peak RSS MiB")]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
