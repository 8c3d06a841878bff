"""KD queries of a surface build's own points: one table (`knn.PointTree`) against a query per request.

In one process, for each cloud, warm `reconstruct()` calls alternate between two variants:

- ``per request``: `PointTree.own_knn` replaced by a plain cKDTree query of exactly what is
  asked (the code before the table);
- ``table``: the default (the table computed once at `knn.OWN_KNN_PREFETCH`, then sliced).

Every `query` of the surface's tree (the `PointTree` the graph, the normals, the bandwidth
and the field share; the preprocessing's own tree is the same in both variants and not
counted) is timed: seconds in queries, queries made, and each stage's
seconds (the pipeline's own timings), medians over the counted calls; the meshes of the two
variants are compared (identical vertex and face arrays, or not).

Run:  .venv/bin/python benchmarks/bench_knn.py CLOUD [CLOUD ...] [--runs 5] [--out FILE]
      (the clouds of `bench_cli.py`: `recon sample ... --no-normals`)
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))
sys.path.insert(0, HERE)

from common import machine_summary, markdown_table  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("clouds", nargs="+")
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--out")
    args = ap.parse_args(argv)

    from scipy.spatial import cKDTree

    import reconstruction.knn as knn
    from reconstruction.io import read_cloud
    from reconstruction.pipeline import reconstruct

    spent = {"s": 0.0, "n": 0}

    def timed_query(self, x, k=1, *a, **kw):
        t = time.perf_counter()
        try:
            return cKDTree.query(self, x, k, *a, **kw)
        finally:
            spent["s"] += time.perf_counter() - t
            spent["n"] += 1

    knn.PointTree.query = timed_query

    table_own_knn = knn.PointTree.own_knn

    def per_request(self, k, rows=None):
        q = self.data if rows is None else self.data[rows]
        d, i = self.query(q, k=int(k), workers=-1)
        return d.reshape(-1, int(k)), i.reshape(-1, int(k)).astype(np.int64)

    variants = {"per request": per_request, "table": table_own_knn}
    rows = []
    for path in args.clouds:
        cloud = read_cloud(path)
        res: dict = {v: {"query": [], "n": [], "total": [], "stages": []} for v in variants}
        meshes = {}
        for r in range(args.runs + 1):
            for v, fn in variants.items():
                knn.PointTree.own_knn = fn
                spent.update(s=0.0, n=0)
                rec = reconstruct(cloud)
                meshes[v] = rec.mesh_data
                if r:  # the first round loads the kernels
                    res[v]["query"].append(spent["s"])
                    res[v]["n"].append(spent["n"])
                    res[v]["total"].append(rec.timings["total"])
                    res[v]["stages"].append(rec.timings)
        knn.PointTree.own_knn = table_own_knn
        same = all(np.array_equal(getattr(meshes["table"], a), getattr(meshes["per request"], a))
                   for a in ("vertices", "faces"))
        for v in variants:
            st = res[v]["stages"]
            row = {"cloud": os.path.basename(path), "points": len(cloud), "variant": v,
                   "KD queries": int(statistics.median(res[v]["n"])),
                   "s in queries": round(statistics.median(res[v]["query"]), 3)}
            for s in ("graph", "normals", "neighbourhoods", "polygonize", "postprocess"):
                row[s] = round(statistics.median(t[s] for t in st), 3)
            row["total s"] = round(statistics.median(res[v]["total"]), 3)
            row["same mesh"] = "yes" if same else "NO"
            rows.append(row)
    cols = [(c, c) for c in rows[0]]
    text = (f"Command: `.venv/bin/python benchmarks/bench_knn.py {' '.join(args.clouds)} --runs {args.runs}`\n\n"
            f"{machine_summary()}\n\n{markdown_table(rows, cols)}\n")
    print(text)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
