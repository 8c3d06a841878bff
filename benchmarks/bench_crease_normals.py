"""Normals at sharp creases (`reconstruction.normals.crease_normals`): how far the PCA normals
and the crease normals are from their own face near the edges of a cube, how many normals the
step looks at and changes on the sample clouds, and what it costs against one PCA pass.

- **cube**: 20k area-uniform points on the surface of [-1, 1]^3, noise 0, 0.1 and 0.2 spacing
  along the normals; the median and 90th-percentile angle to the point's own face, by
  distance to the nearest edge (inlier scale: the pipeline's, 2x the noise, at least 0.05
  spacing);
- **sample clouds**: the points the step looks at (a neighbour's normal more than 30 degrees
  off) and those whose normal it changes, inside `reconstruct` (raw XYZ);
- **cost**: a noisy sphere of 1M points (noise 0.15 spacing): the k-SIG graph, one PCA pass
  and `crease_normals`, seconds (warm kernels, this process).

Run:  .venv/bin/python benchmarks/bench_crease_normals.py
"""
from __future__ import annotations

import argparse
import glob
import os
import sys
import time
import warnings

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, HERE)
sys.path.insert(0, ROOT)
from common import machine_summary, markdown_table  # noqa: E402


def cube_surface(n, rng, noise):
    face = rng.integers(0, 6, n)
    axis, side = face // 2, np.where(face % 2, 1.0, -1.0)
    p = rng.uniform(-1, 1, (n, 3))
    p[np.arange(n), axis] = side
    nrm = np.zeros((n, 3))
    nrm[np.arange(n), axis] = side
    a = np.sort(np.abs(p), axis=1)
    s = np.sqrt(24.0 / n)
    return p + noise * s * rng.normal(size=(n, 1)) * nrm, nrm, s, np.hypot(1 - a[:, 1], 1 - a[:, 2])


def angles(n, t):
    return np.degrees(np.arccos(np.clip(np.abs((n * t).sum(axis=1)), 0, 1)))


def cube_rows():
    from reconstruction.graphs import k_sig_graph
    from reconstruction.normals import crease_normals, estimate_normals

    rows = []
    for noise in (0.0, 0.1, 0.2):
        p, t, s, edge = cube_surface(20_000, np.random.default_rng(0), noise)
        g = k_sig_graph(p)
        pca = estimate_normals(p, g)
        sharp, changed = crease_normals(p, pca, g, max(2.0 * noise, 0.05) * s)
        for lo, hi in ((0, 0.5), (0.5, 1), (1, 2), (2, 4), (4, np.inf)):
            m = (edge >= lo * s) & (edge < hi * s)
            a0, a1 = angles(pca, t)[m], angles(sharp, t)[m]
            rows.append({"noise": noise, "band": f"{lo}-{hi}" if np.isfinite(hi) else f"> {lo}", "points": int(m.sum()),
                         "pca_median": float(np.median(a0)), "pca_p90": float(np.percentile(a0, 90)),
                         "crease_median": float(np.median(a1)), "crease_p90": float(np.percentile(a1, 90)),
                         "changed": int(np.isin(np.flatnonzero(m), changed).sum())})
    return rows


def sample_rows():
    import reconstruction.normals as normals
    from reconstruction.io import read_cloud
    from reconstruction.pipeline import reconstruct

    seen = {}
    breaks, crease = normals._normal_breaks, normals.crease_normals

    def counting_breaks(*args):
        out = breaks(*args)
        seen["looked"] = int(out.sum())
        return out

    def counting_crease(*args, **kw):
        out = crease(*args, **kw)
        seen["changed"] = int(out[1].size)
        return out

    rows = []
    normals._normal_breaks = counting_breaks
    import reconstruction.surface as surface
    surface.crease_normals = counting_crease
    try:
        for path in sorted(glob.glob(os.path.join(ROOT, "sample_clouds", "*.xyz"))):
            seen.clear()
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                rec = reconstruct(read_cloud(path))
            n = rec.stats["points_after_preprocess"]
            rows.append({"cloud": os.path.basename(path)[:-4], "points": n,
                         "looked_at": seen.get("looked", 0) / n, "changed": seen.get("changed", 0) / n})
    finally:
        normals._normal_breaks, surface.crease_normals = breaks, crease
    return rows


def cost_row():
    from scipy.spatial import cKDTree

    from reconstruction.graphs import k_sig_graph
    from reconstruction.normals import crease_normals, estimate_normals

    rng = np.random.default_rng(0)
    n = 1_000_000
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    s = np.sqrt(4 * np.pi / n)
    p = u + 0.15 * s * rng.normal(size=(n, 1)) * u
    tree = cKDTree(p)
    t0 = time.perf_counter()
    g = k_sig_graph(p, tree=tree)
    t1 = time.perf_counter()
    pca = estimate_normals(p, g)
    t2 = time.perf_counter()
    _, changed = crease_normals(p, pca, g, 2 * 0.15 * s, tree=tree)
    t3 = time.perf_counter()
    return {"points": n, "graph_s": t1 - t0, "pca_pass_s": t2 - t1, "crease_normals_s": t3 - t2,
            "changed": int(changed.size)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=os.path.join(HERE, "results", "crease_normals.md"))
    args = ap.parse_args(argv)
    text = ("# Normals at sharp creases\n\nCommand: `.venv/bin/python benchmarks/bench_crease_normals.py`\n\n"
            + machine_summary() + "\n\n## Cube edges: angle to the point's own face (degrees), by distance to the edge "
            "(spacings)\n\n"
            + markdown_table(cube_rows(), [("noise", "noise (spacings)"), ("band", "distance to edge"),
                                           ("points", "points"), ("pca_median", "PCA median"), ("pca_p90", "PCA 90 %"),
                                           ("crease_median", "crease median"), ("crease_p90", "crease 90 %"),
                                           ("changed", "changed")])
            + "\n\n## Sample clouds (raw XYZ, inside `reconstruct`): share of the points\n\n"
            + markdown_table(sample_rows(), [("cloud", "cloud"), ("points", "points"), ("looked_at", "looked at"),
                                             ("changed", "changed")])
            + "\n\n## Cost (noisy sphere, warm kernels)\n\n"
            + markdown_table([cost_row()], [("points", "points"), ("graph_s", "k-SIG graph (s)"),
                                            ("pca_pass_s", "one PCA pass (s)"),
                                            ("crease_normals_s", "crease_normals (s)"), ("changed", "changed")])
            + "\n")
    with open(args.out, "w") as fh:
        fh.write(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
