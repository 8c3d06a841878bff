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
    tiles = _tiles_arg(args.tiles)
    dask = {"scheduler": args.scheduler, "dask_workers": args.dask_workers}
    if tiles is not None and _streamed(args.cloud, tiles):
        # Larger than one process should hold: streamed from the file into the tile store.
        from ..tiles import TILED_STAGES, reconstruct_file

        bar = ProgressBar(TILED_STAGES, enabled=not args.quiet)
        try:
            # A PLY is streamed into `out` tile by tile: the mesh is never whole in this process.
            rec = reconstruct_file(args.cloud, out if fmt == "ply" else None, params, tiles=tiles, progress=bar,
                                   precision="float64" if args.double else "float32", **dask)
        finally:
            bar.close()
    else:
        cloud = read_cloud(args.cloud)  # before the pipeline is imported (trimesh, scipy): a bad file fails fast
        from ..pipeline import STAGES, reconstruct
        from ..tiles import TILED_STAGES, resolve_tiles

        tiled = tiles is not None and resolve_tiles(tiles, len(cloud)) is not None
        bar = ProgressBar(TILED_STAGES if tiled else STAGES, enabled=not args.quiet)
        try:
            with warnings.catch_warnings():  # reported once below, as one line each
                warnings.simplefilter("ignore", SurfaceFitWarning)
                rec = reconstruct(cloud, params, progress=bar, tiles=tiles, **dask)
        finally:
            bar.close()
    for text in rec.warnings:
        print(f"recon reconstruct: warning: {text}", file=sys.stderr)
    if rec.mesh_path is None:
        write_mesh(rec.mesh_data, out, format=fmt, precision="float64" if args.double else "float32")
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


def _tiles_arg(text: str):
    """--tiles: none, auto or a count >= 1."""
    if text in ("none", "auto"):
        return None if text == "none" else "auto"
    try:
        n = int(text)
    except ValueError:
        n = 0
    if n < 1:
        raise ValueError(f"--tiles must be auto, none or an integer >= 1, got {text!r}")
    return n


def _streamed(path: str, tiles) -> bool:
    """A tiled run streams the file (never reads it into one array) when it declares more
    than TILE_AUTO_POINTS points."""
    from ..io import declared_points
    from ..tiles import TILE_AUTO_POINTS

    n = declared_points(path)
    return n is not None and n > TILE_AUTO_POINTS


def register(sub) -> None:
    p = sub.add_parser("reconstruct", help="reconstruct a mesh from a point cloud (PLY, XYZ, PCD, PTS, LAS)",
                       description="Reconstruct a triangle mesh from a point cloud with the geodesic MLS surface.")
    p.add_argument("cloud", help="input point cloud file")
    p.add_argument("-o", "--output", required=True, help="mesh file; format from the extension (ply, obj, stl, off, glb)")
    _params.add_arguments(p)  # one option per ReconstructionParams field
    scale = p.add_argument_group("scale out (tiles on Dask distributed)")
    scale.add_argument("--tiles", default="auto", metavar="auto|none|N",
                       help="cut the grid into N tiles, each a Dask task; auto (default): tiles of about 1M points "
                            "for clouds of more than 2M points (streamed from the file), one piece below; none: "
                            "always one piece")
    scale.add_argument("--scheduler", default=None, metavar="tcp://HOST:PORT",
                       help="an existing Dask scheduler (dask scheduler / dask worker); default: the "
                            "RECON_DASK_SCHEDULER variable, else a local cluster started for the run")
    scale.add_argument("--dask-workers", type=int, default=None, metavar="N",
                       help="worker processes of the local cluster (default: one per core)")
    p.add_argument("--double", action="store_true",
                   help="write a PLY's positions and normals as float64 (default float32: half the bytes)")
    p.add_argument("--json", action="store_true", help="print stats and timings as JSON")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_reconstruct)
