"""`recon reconstruct`: a point-cloud file in, a mesh file out, with a progress bar (tqdm)."""
from __future__ import annotations

import json
import sys
import warnings
from pathlib import Path

from .. import params as _params
from ._progress import ProgressBar
from ..errors import SurfaceFitWarning


def cmd_reconstruct(args) -> int:
    from ..io import read_cloud, write_mesh

    out = Path(args.output)
    fmt = out.suffix.lstrip(".").lower()
    if fmt not in ("ply", "obj", "stl", "off", "glb"):  # before the cloud is read: fail fast
        raise ValueError(f"output format from the extension must be one of ply, obj, stl, off, glb, got {fmt!r}")
    params = _params.from_args(args)  # validated before the cloud is read
    cloud = read_cloud(args.cloud)  # before the pipeline is imported (trimesh, scipy): a bad file fails fast
    from ..pipeline import STAGES, reconstruct

    bar = ProgressBar(STAGES, enabled=not args.quiet)
    try:
        with warnings.catch_warnings():  # reported once below, as one line each
            warnings.simplefilter("ignore", SurfaceFitWarning)
            rec = reconstruct(cloud, params, progress=bar)
    finally:
        bar.close()
    for text in rec.warnings:
        print(f"recon reconstruct: warning: {text}", file=sys.stderr)
    write_mesh(rec.mesh, out, format=fmt, precision="float64" if args.double else "float32")
    summary = {"output": str(out), "stats": rec.stats, "warnings": rec.warnings, "timings": {k: round(v, 4) for k, v in rec.timings.items()}}
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        s = rec.stats
        simplified = (f" (simplified from {s['triangles_before_simplification']})"
                      if "triangles_before_simplification" in s else "")
        print(f"{out}: {s['triangles']} triangles{simplified}, {s['vertices']} vertices from {s['points_in']} points "
              f"(resolution {s['resolution']}) in {rec.timings['total']:.2f} s")
    return 0


def register(sub) -> None:
    p = sub.add_parser("reconstruct", help="reconstruct a mesh from a point cloud (PLY, XYZ, PCD, PTS, LAS)",
                       description="Reconstruct a triangle mesh from a point cloud with the geodesic MLS surface.")
    p.add_argument("cloud", help="input point cloud file")
    p.add_argument("-o", "--output", required=True, help="mesh file; format from the extension (ply, obj, stl, off, glb)")
    _params.add_arguments(p)  # one option per ReconstructionParams field
    p.add_argument("--double", action="store_true",
                   help="write a PLY's positions and normals as float64 (default float32: half the bytes)")
    p.add_argument("--json", action="store_true", help="print stats and timings as JSON")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_reconstruct)
