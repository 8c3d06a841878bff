"""`recon reconstruct`: a point-cloud file in, a mesh file out, with a progress bar."""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from ..pipeline import STAGES, reconstruct


def _bandwidth(text: str):
    if text == "auto":
        return "auto"
    try:
        v = float(text)
    except ValueError:
        raise ValueError(f"--bandwidth must be 'auto' or a positive number, got {text!r}") from None
    return v


def _resolution(text: str):
    return "auto" if text == "auto" else int(text)


class ProgressBar:
    """A one-line progress bar on stderr: overall fraction over the pipeline's stages."""

    def __init__(self, stream=None, width: int = 30):
        # sys.stderr looked up now, not at import (a default argument would keep a stale stream).
        self.stream, self.width = (sys.stderr if stream is None else stream), width
        self.t0 = time.perf_counter()
        self.enabled = True

    def __call__(self, stage: str, fraction: float) -> None:
        if not self.enabled:
            return
        i = STAGES.index(stage) if stage in STAGES else 0
        overall = (i + fraction) / len(STAGES)
        n = int(round(overall * self.width))
        self.stream.write(f"\r[{'#' * n}{'.' * (self.width - n)}] {overall:4.0%} {stage:<15s}"
                          f" {time.perf_counter() - self.t0:6.1f} s")
        self.stream.flush()

    def close(self):
        if self.enabled:
            self.stream.write("\n")
            self.stream.flush()


def cmd_reconstruct(args) -> int:
    from ..io import read_cloud, write_mesh

    out = Path(args.output)
    fmt = out.suffix.lstrip(".").lower()
    if fmt not in ("ply", "obj", "stl", "off", "glb"):  # before the cloud is read: fail fast
        raise ValueError(f"output format from the extension must be one of ply, obj, stl, off, glb, got {fmt!r}")
    cloud = read_cloud(args.cloud)
    bar = ProgressBar()
    bar.enabled = not args.quiet
    try:
        rec = reconstruct(cloud, graph=args.graph, k=args.k, kernel=args.kernel, bandwidth=args.bandwidth,
                          distance=args.distance, resolution=args.resolution,
                          max_resolution=args.max_resolution, outlier_filter=not args.no_outlier_filter,
                          noise_decimation=not args.no_decimation, progress=bar)
    finally:
        bar.close()
    write_mesh(rec.mesh, out, format=fmt)
    summary = {"output": str(out), "stats": rec.stats, "timings": {k: round(v, 4) for k, v in rec.timings.items()}}
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        s = rec.stats
        print(f"{out}: {s['triangles']} triangles, {s['vertices']} vertices from {s['points_in']} points "
              f"(resolution {s['resolution']}) in {rec.timings['total']:.2f} s")
    return 0


def register(sub) -> None:
    p = sub.add_parser("reconstruct", help="reconstruct a mesh from a point cloud (PLY, XYZ, PCD, PTS, LAS)",
                       description="Reconstruct a triangle mesh from a point cloud with the geodesic MLS surface.")
    p.add_argument("cloud", help="input point cloud file")
    p.add_argument("-o", "--output", required=True, help="mesh file; format from the extension (ply, obj, stl, off, glb)")
    p.add_argument("--graph", choices=["ksig", "delaunay", "knn"], default="ksig", help="proximity graph (default ksig)")
    p.add_argument("--k", type=int, default=None, help="graph parameter k: for ksig the k of the k-th nearest sphere of influence "
                        "(default 4), for knn the neighbours per point (default 8), for delaunay the "
                        "neighbour whose distance sets each point's pruning spacing (default 6)")
    p.add_argument("--kernel", choices=["wendland", "gauss", "cubic", "tricube"], default="wendland",
                   help="MLS weight of the geodesic distance (default wendland)")
    p.add_argument("--resolution", type=_resolution, default="auto", help="marching-cubes cells along the longest side, 16-1024, or auto: a voxel about the "
                        "median point spacing (default auto)")
    p.add_argument("--max-resolution", type=int, default=512, help="cap for --resolution auto (default 512)")
    p.add_argument("--bandwidth", type=_bandwidth, default="auto", help="kernel bandwidth in the cloud's units, or auto: per point, from the local "
                        "density and noise (default auto)")
    p.add_argument("--distance", choices=["geodesic", "euclidean"], default="geodesic",
                   help="distance the kernel measures: through the graph, or straight (default geodesic)")
    p.add_argument("--no-outlier-filter", action="store_true", help="keep isolated points")
    p.add_argument("--no-decimation", action="store_true",
                   help="fit every point even when the scan is denser than its noise")
    p.add_argument("--json", action="store_true", help="print stats and timings as JSON")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_reconstruct)
