"""MLS field evaluation throughput: queries per second near the surface.

A 100k-point noisy sphere scan (no normals) is turned into the geodesic MLS field
(default k-SIG graph, Wendland kernel, automatic bandwidth: about 30 points per
support); then 1M query points within one support radius of the surface are
evaluated (after a warm-up call that compiles), in random and in spatial order,
with wall and CPU seconds (on a shared machine CPU / 2 cores is the unloaded wall).

`MLSField.evaluate` sorts large unordered batches by grid cell (`mls.SORT_MIN_QUERIES`);
--no-sort turns that off, for the before/after figure.

Last, the kernel alone (`MLSField._eval`: `_mls_eval` on the spatially ordered queries, their
nearest samples given), best and median of 7 calls: the figure to compare two checkouts'
`_mls_eval` with (run this file with PYTHONPATH and the working directory set to the other one).

Run:  .venv/bin/python benchmarks/bench_mls.py [--points 100000] [--queries 1000000] [--no-sort]
"""
from __future__ import annotations

import argparse
import resource
import time

import numpy as np

from reconstruction.cloud import PointCloud
from reconstruction.preprocess import preprocess, spatial_order
from reconstruction.surface import build_surface


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=100_000)
    ap.add_argument("--queries", type=int, default=1_000_000)
    ap.add_argument("--no-sort", action="store_true", help="evaluate queries in the order given")
    args = ap.parse_args(argv)
    rng = np.random.default_rng(0)
    p = rng.normal(size=(args.points, 3))
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    p *= 1 + 0.002 * rng.normal(size=(args.points, 1))
    canon = preprocess(PointCloud(p))
    t0 = time.perf_counter()
    field = build_surface(canon.cloud)
    t_build = time.perf_counter() - t0
    support = float(np.median(field.h)) * field.support
    q = rng.normal(size=(args.queries, 3))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q *= (0.5 + rng.uniform(-0.5, 0.5, size=(args.queries, 1)) * support)
    field.value(q[:1000])
    lists = np.diff(field.lists.indptr)
    print(f"points {args.points}, field build {t_build:.2f} s, list size mean {lists.mean():.1f}")
    # Marching cubes asks brick by brick (spatially coherent); random order is the worst case.
    q_sorted = np.ascontiguousarray(q[spatial_order(q)])
    for label, qq in (("random order", q), ("spatial order", q_sorted)):
        c0, t0 = resource.getrusage(resource.RUSAGE_SELF).ru_utime, time.perf_counter()
        f = field.evaluate(qq, sort=False if args.no_sort else None)[0]
        t_eval, cpu = time.perf_counter() - t0, resource.getrusage(resource.RUSAGE_SELF).ru_utime - c0
        t0 = time.perf_counter()
        field._grid.nearest(qq, field._reach)
        t_nn = time.perf_counter() - t0
        print(f"{args.queries} queries, {label}{' (no sort)' if args.no_sort else ''}: {t_eval:.3f} s wall ({cpu:.3f} s CPU) -> "
              f"{args.queries / t_eval / 1e6:.2f} M queries/s (nearest-sample search {t_nn:.3f} s); "
              f"{np.isnan(f).mean():.1%} outside domain")
    qq = q_sorted
    nn = field._grid.nearest(qq, field._reach)
    f, g = np.empty(len(qq)), np.empty((len(qq), 3))
    ts = []
    for _ in range(7):
        t0 = time.perf_counter()
        field._eval(qq, nn, f, g)
        ts.append(time.perf_counter() - t0)
    print(f"kernel alone (_mls_eval, spatial order, nearest given): best {min(ts):.3f} s, "
          f"median {float(np.median(ts)):.3f} s of 7 calls")


if __name__ == "__main__":
    main()
