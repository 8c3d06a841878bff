"""`recon reconstruct`: a point-cloud file in, a mesh file out, with a progress bar."""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from .. import params as _params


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
        from ..pipeline import STAGES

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
    from ..pipeline import reconstruct

    out = Path(args.output)
    fmt = out.suffix.lstrip(".").lower()
    if fmt not in ("ply", "obj", "stl", "off", "glb"):  # before the cloud is read: fail fast
        raise ValueError(f"output format from the extension must be one of ply, obj, stl, off, glb, got {fmt!r}")
    params = _params.from_args(args)  # validated before the cloud is read
    cloud = read_cloud(args.cloud)
    bar = ProgressBar()
    bar.enabled = not args.quiet
    try:
        rec = reconstruct(cloud, params, progress=bar)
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
    _params.add_arguments(p)  # one option per ReconstructionParams field
    p.add_argument("--json", action="store_true", help="print stats and timings as JSON")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_reconstruct)
