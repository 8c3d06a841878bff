"""`recon reconstruct`: a point-cloud file in, a mesh file out, with a progress bar (tqdm)."""
from __future__ import annotations

import json
import sys
import warnings
from pathlib import Path

from .. import params as _params
from ..errors import SurfaceFitWarning


class ProgressBar:
    """The overall progress over the pipeline's stages on stderr: a tqdm bar (percent, elapsed,
    ETA) whose label is the stage running, fed by `reconstruct`'s progress(stage, fraction)."""

    def __init__(self, stream=None, *, enabled: bool = True):
        from ..pipeline import STAGES

        self.stages = STAGES
        self.enabled = enabled
        self.bar = None
        if enabled:
            from tqdm import tqdm

            # sys.stderr looked up now, not at import (a default argument would keep a stale stream).
            self.bar = tqdm(total=100, file=sys.stderr if stream is None else stream, unit="%", ncols=80,
                            bar_format="{l_bar}{bar}| {n:.0f}% [{elapsed}<{remaining}]", leave=True)

    def __call__(self, stage: str, fraction: float) -> None:
        if self.bar is None:
            return
        i = self.stages.index(stage) if stage in self.stages else 0
        overall = 100.0 * (i + min(max(fraction, 0.0), 1.0)) / len(self.stages)
        if overall > self.bar.n:
            self.bar.set_description_str(f"{stage:<14s}", refresh=False)
            self.bar.update(overall - self.bar.n)

    def close(self):
        if self.bar is not None:
            self.bar.close()


def cmd_reconstruct(args) -> int:
    from ..io import read_cloud, write_mesh
    from ..pipeline import reconstruct

    out = Path(args.output)
    fmt = out.suffix.lstrip(".").lower()
    if fmt not in ("ply", "obj", "stl", "off", "glb"):  # before the cloud is read: fail fast
        raise ValueError(f"output format from the extension must be one of ply, obj, stl, off, glb, got {fmt!r}")
    params = _params.from_args(args)  # validated before the cloud is read
    cloud = read_cloud(args.cloud)
    bar = ProgressBar(enabled=not args.quiet)
    try:
        with warnings.catch_warnings():  # reported once below, as one line each
            warnings.simplefilter("ignore", SurfaceFitWarning)
            rec = reconstruct(cloud, params, progress=bar)
    finally:
        bar.close()
    for text in rec.stats.get("warnings", ()):
        print(f"recon reconstruct: warning: {text}", file=sys.stderr)
    write_mesh(rec.mesh, out, format=fmt, precision="float64" if args.double else "float32")
    summary = {"output": str(out), "stats": rec.stats, "timings": {k: round(v, 4) for k, v in rec.timings.items()}}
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
