"""Recall on the seen part of an open scan: where the meshes of `bench_cli.py` cover the truth.

An open scan's F-score against the whole exact surface mixes two things: how well the seen
surface is reconstructed, and how far a method extends its surface into the occlusion holes
(issue 11 §3 asks ours to stop within about half a sample spacing of the data). This splits
the recall by the distance from each truth sample to the nearest scanned point, in sample
spacings (the sidecar's, else sqrt(area / points) of the truth's samples):

    .venv/bin/python benchmarks/bench_seen_recall.py --workdir /tmp/bcw --cloud scan4_30k

after `bench_cli.py --workdir /tmp/bcw` has written the cloud, its sidecar and the meshes
(`meshes/CLOUD_METHOD.ply`). 100k truth samples (`metrics.field_surface_samples`), tau = 0.5 %
of the truth's diagonal, as in `metrics.evaluate`.
"""
from __future__ import annotations

import argparse
import glob
import json
import os

import numpy as np


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workdir", required=True)
    ap.add_argument("--cloud", default="scan4_30k")
    ap.add_argument("--samples", type=int, default=100_000)
    ap.add_argument("--bands", default="1,2,4,8", help="distance bands to the data, in spacings")
    args = ap.parse_args(argv)
    import trimesh
    from scipy.spatial import cKDTree

    from reconstruction.io import read_cloud
    from reconstruction.metrics import field_surface_samples, point_mesh_distance
    from reconstruction.shapes import get_shape

    meta = json.load(open(os.path.join(args.workdir, args.cloud + ".json")))
    truth = get_shape(meta["shape"], **meta.get("params", {}))
    cloud = read_cloud(os.path.join(args.workdir, args.cloud + ".ply"))
    s = field_surface_samples(truth, args.samples, resolution=128, rng=0).points
    tree = cKDTree(cloud.points)
    d_data, _ = tree.query(s)
    spacing = float(np.median(tree.query(cloud.points, 2)[0][:, 1]))
    tau = 0.005 * float(np.linalg.norm(truth.bounds.size))
    bands = [float(b) for b in args.bands.split(",")]
    print(f"{args.cloud}: {len(cloud.points)} points, nearest-neighbour spacing {spacing:.5f}, tau {tau:.5f}")
    head = " | ".join(f"R within {b:g} sp ({np.mean(d_data < b * spacing):.0%} of the truth)" for b in bands)
    print(f"| method | {head} | covered beyond {bands[-1]:g} sp |")
    print("|---" * (len(bands) + 2) + "|")
    for path in sorted(glob.glob(os.path.join(args.workdir, "meshes", args.cloud + "_*.ply"))):
        method = os.path.basename(path)[len(args.cloud) + 1:-4]
        mesh = trimesh.load(path, process=False)
        d = point_mesh_distance(s, mesh).distance
        cells = [f"{np.mean(d[d_data < b * spacing] < tau):.4f}" for b in bands]
        far = d_data >= bands[-1] * spacing
        print(f"| {method} | " + " | ".join(cells) + f" | {np.mean(d[far] < tau):.4f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
