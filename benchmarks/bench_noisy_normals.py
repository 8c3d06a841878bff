"""Noisy dense clouds: the adaptive PCA's smallest subset, the punched holes and lone rim points, against exact truth.

For each cloud (made with `recon sample`'s `sample_shape`, positions only) the default
reconstruction runs in five variants, one process, each after one uncounted warm-up run:

- ``before``: the code before session 22: adaptive PCA subsets from 8 points whatever the noise
  (`normals.PCA_MIN_SIZE_RATIO` = inf), the slope test's holes left open
  (`drop_discontinuities(close_holes=False)`), every rim point kept (`rim_directions(chain=0)`);
- ``min size``: only subsets from `normals.adaptive_min_size` (8 x noise ratio / 0.25 above 0.25);
- ``holes``: only the punched holes closed (`meshclean.close_punched_holes`);
- ``rim chain``: only lone rim points on a smooth sheet dropped (`mls.RIM_CHAIN`);
- ``all``: the default now.

Columns: the noise ratio; the field's point normals more than 30 degrees off the truth (after
the crease pass and the orientation); points with other-sheet lists (`MLSField.other_sheet`);
faces the slope test dropped; holes closed; watertight; F, precision, recall (tau = 0.5 % of
the diagonal), Chamfer and Hausdorff against the exact surface (`metrics.evaluate`, 100k
samples a side); in-process seconds (second call, shared machine: a guide, not a benchmark).

Run:  .venv/bin/python benchmarks/bench_noisy_normals.py [--out benchmarks/results/noisy_normals.md]
      (about 3 minutes on 2 cores)
"""
from __future__ import annotations

import argparse
import math
import os
import sys
import time
import warnings

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))
sys.path.insert(0, HERE)

from common import machine_summary, markdown_table  # noqa: E402

#: (label, shape, points, noise, seed): the 200k torus of `bench_cli.py`'s cli_200k and the
#: noisy sample sphere's recipe at 20k and 100k points.
CLOUDS = (
    ("torus_200k", "torus", 200_000, 0.002, 5),
    ("sphere_noisy_20k", "sphere", 20_000, 0.005, 1),
    ("sphere_noisy_100k", "sphere", 100_000, 0.0025, 1),
)


def _variant(name: str):
    """Set the module switches for variant `name`; return a function that undoes them."""
    import functools

    from reconstruction import meshclean, mls, normals, pipeline

    ratio, drop, rims = normals.PCA_MIN_SIZE_RATIO, pipeline.drop_discontinuities, mls.rim_directions
    if name not in ("min size", "all"):
        normals.PCA_MIN_SIZE_RATIO = math.inf
    if name not in ("holes", "all"):
        pipeline.drop_discontinuities = functools.partial(meshclean.drop_discontinuities, close_holes=False)
    if name not in ("rim chain", "all"):
        mls.rim_directions = functools.partial(rims, chain=0)

    def undo():
        normals.PCA_MIN_SIZE_RATIO = ratio
        pipeline.drop_discontinuities = drop
        mls.rim_directions = rims
    return undo


def run(clouds, variants):
    from reconstruction.cli.shapes import sample_shape
    from reconstruction.metrics import evaluate
    from reconstruction.pipeline import reconstruct
    from reconstruction.shapes import get_shape

    rows = []
    for label, shape, n, noise, seed in clouds:
        cloud, record = sample_shape(shape, points=n, noise=noise, seed=seed)
        cloud = cloud.replace(normals=None)
        truth = get_shape(record["shape"], **record["params"])
        for name in variants:
            undo = _variant(name)
            try:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    reconstruct(cloud)
                    t0 = time.perf_counter()
                    rec = reconstruct(cloud)
                    seconds = time.perf_counter() - t0
            finally:
                undo()
            f, cn = rec.field, rec.canonical
            g = truth.gradient(f.points * cn.scale + cn.center)
            g /= np.linalg.norm(g, axis=1, keepdims=True)
            off = int(np.count_nonzero(np.einsum("ij,ij->i", g, f.point_normals) < math.cos(math.radians(30))))
            m = evaluate(rec.mesh, truth, n_samples=100_000)
            s = rec.stats
            rows.append(dict(cloud=label, variant=name, noise_ratio=round(s["noise_ratio"], 3), normals_off=off,
                             other_sheet=int(np.count_nonzero(np.diff(f.other_sheet[0]))),
                             dropped=s["faces_dropped_discontinuous"], closed=s.get("holes_closed", 0),
                             watertight=s["watertight"], F=m["f_score"], precision=m["precision"],
                             recall=m["recall"], chamfer=m["chamfer"], hausdorff=m["hausdorff"],
                             seconds=round(seconds, 2)))
            print(rows[-1], flush=True)
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clouds", default=",".join(c[0] for c in CLOUDS))
    ap.add_argument("--variants", default="before,min size,holes,rim chain,all")
    ap.add_argument("--out", default=os.path.join(HERE, "results", "noisy_normals.md"))
    a = ap.parse_args(argv)
    chosen = [c for c in CLOUDS if c[0] in a.clouds.split(",")]
    rows = run(chosen, a.variants.split(","))
    cols = [("cloud", "cloud"), ("variant", "variant"), ("noise_ratio", "noise ratio"),
            ("normals_off", "normals > 30° off"), ("other_sheet", "other-sheet points"), ("dropped", "faces dropped"),
            ("closed", "holes closed"), ("watertight", "watertight"), ("F", "F"), ("precision", "precision"),
            ("recall", "recall"), ("chamfer", "Chamfer"), ("hausdorff", "Hausdorff"), ("seconds", "s (in process)")]
    text = (f"# Noisy dense clouds: the adaptive PCA's smallest subset, the punched holes, lone rim points\n\n{machine_summary()}\n\n"
            f"Command: `.venv/bin/python benchmarks/bench_noisy_normals.py`; positions only; the exact surface as truth.\n\n"
            + markdown_table(rows, cols) + "\n")
    os.makedirs(os.path.dirname(a.out), exist_ok=True)
    with open(a.out, "w") as fh:
        fh.write(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
