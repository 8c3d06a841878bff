"""Walls as thin as one sample spacing: ours against Open3D Poisson and ball pivoting, exact truth.

For each closed thin-walled solid of `reconstruction.shapes.thin_wall` (a sharp-edged box, a
disc plate with a rounded rim, a closed tube, two nested spheres) and each ratio of wall
thickness to sample spacing (spacing = sqrt(area / points), the sample clouds' rule), the
cloud is sampled area-uniformly on the exact surface, with Gaussian noise of 0 or 10 % of
the spacing along the normal, and reconstructed

- by ours from positions only (``raw``) and with the true normals given (``normals``);
- by Open3D screened Poisson depth 8 (`benchmarks/poisson.py`) and ball pivoting (radii 1,
  2 and 4 x the mean nearest-neighbour distance), each with the true normals and, for
  ``raw``, with Open3D's own estimated and tangent-plane-oriented normals.

F-score, precision and recall at tau = 0.5 % of the truth's diagonal, and the Chamfer
distance (in spacings), from `reconstruction.metrics.evaluate` against the exact Field.
Writes `benchmarks/results/thin_walls.md` (and .json). Reproduce (about 25 min on 2 cores):

    .venv/bin/python benchmarks/bench_thin_walls.py
    .venv/bin/python benchmarks/bench_thin_walls.py --kinds plate --ratios 1,1.25 --noise 0 --no-peers
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
import warnings

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))
sys.path.insert(0, HERE)

from common import machine_summary, markdown_table  # noqa: E402

from reconstruction.cloud import PointCloud  # noqa: E402
from reconstruction.metrics import evaluate  # noqa: E402
from reconstruction.pipeline import reconstruct  # noqa: E402
from reconstruction.scanner import sample_surface  # noqa: E402
from reconstruction.shapes import THIN_WALLS, thin_wall  # noqa: E402


def thin_cloud(kind: str, ratio: float, n: int, noise: float, seed: int = 1):
    """(cloud with true normals, field, thickness / spacing measured): the thickness is chosen
    from the area of a first sample so that thickness = ratio x sqrt(area / n)."""
    t = 0.05
    for _ in range(3):  # the area depends (a little) on the thickness: two corrections
        field = thin_wall(kind, t)
        probe = sample_surface(field, 2000, rng=seed, resolution=_sampling_resolution(t))
        t = ratio * np.sqrt(probe.meta["area"] / n)
    field = thin_wall(kind, t)
    clean = sample_surface(field, n, rng=seed, resolution=_sampling_resolution(t))
    s = clean.meta["spacing"]
    cloud = sample_surface(field, n, noise=noise * s, rng=seed, resolution=_sampling_resolution(t))
    return cloud, field, t / s


def _sampling_resolution(t: float) -> int:
    # The candidate mesh must resolve the wall: 4 cells across it, within 128-512.
    return int(np.clip(4 * 2.0 / t, 128, 512))


def _ours(cloud: PointCloud):
    rec = reconstruct(cloud)
    return rec.mesh, rec.stats.get("resolution")


def _open3d(kind: str, points, normals):
    import open3d as o3d
    import trimesh

    if kind == "poisson8":
        from poisson import poisson_reconstruct

        mesh, _ = poisson_reconstruct(points, depth=8, normals=normals)
        return mesh, None
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))
    if normals is None:
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(30))
        pc.orient_normals_consistent_tangent_plane(30)
    else:
        pc.normals = o3d.utility.Vector3dVector(np.asarray(normals, dtype=np.float64))
    nn = float(np.mean(pc.compute_nearest_neighbor_distance()))
    m = o3d.geometry.TriangleMesh.create_from_point_cloud_ball_pivoting(
        pc, o3d.utility.DoubleVector([nn, 2 * nn, 4 * nn]))
    return trimesh.Trimesh(np.asarray(m.vertices), np.asarray(m.triangles), process=False), None


def run(kinds, ratios, noises, n, peers: bool):
    rows = []
    for kind in kinds:
        for ratio in ratios:
            for noise in noises:
                cloud, field, ts = thin_cloud(kind, ratio, n, noise)
                s = cloud.meta["spacing"]
                methods = [("ours", "raw"), ("ours", "normals")]
                if peers:
                    methods += [(m, v) for m in ("poisson8", "bpa") for v in ("raw", "normals")]
                for method, variant in methods:
                    given = cloud.normals if variant == "normals" else None
                    t0 = time.perf_counter()
                    try:
                        with warnings.catch_warnings():
                            warnings.simplefilter("ignore")
                            if method == "ours":
                                mesh, res = _ours(cloud if given is not None else PointCloud(cloud.points))
                            else:
                                mesh, res = _open3d(method, cloud.points, given)
                        sec = time.perf_counter() - t0
                        m = evaluate(mesh, field, n_samples=50_000)
                        row = dict(kind=kind, ratio=round(ts, 2), noise=noise, method=method, normals=variant,
                                   F=m["f_score"], precision=m["precision"], recall=m["recall"],
                                   chamfer_spacings=m["chamfer"] / s, faces=len(mesh.faces), resolution=res,
                                   seconds=sec)
                    except Exception as e:  # a peer that fails is a row, not a crash
                        row = dict(kind=kind, ratio=round(ts, 2), noise=noise, method=method, normals=variant,
                                   error=f"{type(e).__name__}: {e}"[:120])
                    rows.append(row)
                    print(json.dumps(row), flush=True)
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--kinds", default=",".join(THIN_WALLS))
    ap.add_argument("--ratios", default="1,1.25,1.5,2,3")
    ap.add_argument("--noise", default="0,0.1", help="noise sigma in spacings, comma separated")
    ap.add_argument("--points", type=int, default=20_000)
    ap.add_argument("--no-peers", action="store_true")
    ap.add_argument("--out", default=os.path.join(HERE, "results", "thin_walls"))
    a = ap.parse_args(argv)
    rows = run(a.kinds.split(","), [float(x) for x in a.ratios.split(",")], [float(x) for x in a.noise.split(",")],
               a.points, not a.no_peers)
    with open(a.out + ".json", "w", encoding="utf-8") as fh:
        json.dump(rows, fh, indent=1)
    cols = [("kind", "wall"), ("ratio", "thickness / spacing"), ("noise", "noise / spacing"), ("method", "method"),
            ("normals", "normals"), ("F", "F"), ("precision", "precision"), ("recall", "recall"),
            ("chamfer_spacings", "Chamfer / spacing"), ("error", "error")]
    with open(a.out + ".md", "w", encoding="utf-8") as fh:
        fh.write("# Thin walls (`benchmarks/bench_thin_walls.py`)\n\n")
        fh.write(f"{machine_summary()}\n\nCommand: `.venv/bin/python benchmarks/bench_thin_walls.py "
                 f"{' '.join(argv if argv is not None else sys.argv[1:])}`; {a.points} points per cloud; F at "
                 "0.5 % of the diagonal against the exact surface; `raw`: positions only (each method "
                 "estimates normals), `normals`: the true normals given. Accuracy only (the seconds in the "
                 ".json are not a timing benchmark: the run may share the cores).\n\n")
        fh.write(markdown_table(rows, cols) + "\n")


if __name__ == "__main__":
    main()
