"""Does it look like a surface: `preprocess.planarity` of the sample clouds, noisy spheres, a
thick slab and random points in a cube (the figure behind PLANARITY_WARNING).

Run:  .venv/bin/python benchmarks/bench_planarity.py [--out benchmarks/results/planarity.md]
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from reconstruction.bandwidth import noise_ratio, support_points_for_noise  # noqa: E402
from reconstruction.cloud import PointCloud  # noqa: E402
from reconstruction.io import read_cloud  # noqa: E402
from reconstruction.preprocess import PLANARITY_WARNING, planarity, preprocess  # noqa: E402


def clouds():
    for path in sorted((ROOT / "sample_clouds").glob("*.ply")):
        yield path.stem, read_cloud(path).points
    g = np.random.default_rng(0)
    yield "random points in a cube, 3,000", g.uniform(-1, 1, (3000, 3))
    yield "random points in a cube, 30,000", g.uniform(-1, 1, (30000, 3))
    d = g.normal(size=(20000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    s = np.sqrt(4 * np.pi / 20000)  # the sampling's spacing
    for m in (0.5, 1.4, 3.0):
        yield f"sphere 20,000, noise {m} spacings", d * (1 + m * s * g.normal(size=(20000, 1)))
    xy = g.uniform(-1, 1, (20000, 2))
    yield "slab 2 spacings thick", np.c_[xy, g.uniform(-1, 1, 20000) * 2 * np.sqrt(4 / 20000)]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    rows = [f"| cloud | noise ratio | planarity | warns (< {PLANARITY_WARNING}) |", "|---|---|---|---|"]
    for name, p in clouds():
        c = preprocess(PointCloud(p)).cloud.points
        r = noise_ratio(c)
        v = planarity(c, int(support_points_for_noise(r)))
        rows.append(f"| {name} | {r:.2f} | {v:.3f} | {'yes' if v < PLANARITY_WARNING else 'no'} |")
        print(rows[-1], flush=True)
    if args.out:
        Path(args.out).write_text("\n".join(rows) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
