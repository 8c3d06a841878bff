"""`recon evaluate`: accuracy of a mesh (or cloud) against a named shape, a shape sidecar, or a reference file."""
from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

_MESH_SUFFIXES = {".ply", ".obj", ".stl", ".off", ".glb", ".gltf"}


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "evaluate", help="Chamfer, Hausdorff, F-score and normal consistency of a mesh against a truth",
        description="Compare MESH (a mesh or cloud file) with --truth: a shape name from "
                    "reconstruction.shapes, a JSON sidecar {\"shape\": name, \"params\": {...}}, "
                    "or a mesh/cloud file. Distances are in the files' units.")
    p.add_argument("mesh", help="mesh or point-cloud file to evaluate (PLY, OBJ, STL, OFF, GLB, XYZ, ...)")
    p.add_argument("--truth", required=True, metavar="SHAPE_OR_FILE",
                   help="shape name, JSON sidecar, or reference mesh/cloud file")
    p.add_argument("--tau", type=float, default=None,
                   help="F-score threshold (default 0.5%% of the truth's bounding-box diagonal)")
    p.add_argument("--samples", type=int, default=100_000, help="samples per mesh or field (default 100000)")
    p.add_argument("--seed", type=int, default=0, help="seed of the surface sampling (default 0)")
    p.add_argument("--field-resolution", type=int, default=128,
                   help="marching-cubes cells along the longest side for a shape truth (default 128)")
    p.add_argument("--plot", metavar="PNG", default=None,
                   help="also write a picture: the mesh coloured by its distance to the truth, and the "
                        "precision/recall curve over tau")
    p.add_argument("--json", action="store_true", help="print the metrics as one JSON object")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def load_surface(path: str):
    """A mesh file as a trimesh.Trimesh, or a point cloud (PointCloud, or (N, 3) points) from any cloud file.

    Raises
    ------
    OSError
        If `path` does not exist.
    ValueError
        If the file holds neither faces nor points.
    """
    if not os.path.isfile(path):
        raise FileNotFoundError(f"no such file: {path}")
    suffix = os.path.splitext(path)[1].lower()
    if suffix in _MESH_SUFFIXES:
        import trimesh

        try:
            geom = trimesh.load(path, process=False)
        except Exception as exc:  # trimesh raises many kinds on bad bytes
            raise ValueError(f"{path}: cannot be read as a mesh: {exc}") from exc
        if isinstance(geom, trimesh.Scene):
            geom = geom.to_geometry() if hasattr(geom, "to_geometry") else geom.dump(concatenate=True)
        if isinstance(geom, trimesh.Trimesh) and len(geom.faces):
            return geom
        if suffix != ".ply" and hasattr(geom, "vertices") and len(geom.vertices):
            return np.asarray(geom.vertices, dtype=np.float64)
    from ..io import read_cloud

    return read_cloud(path)


def shape_from_spec(name: str, params: dict | None = None):
    """The Field of a named shape from `reconstruction.shapes.get_shape` (with optional parameters)."""
    from ..shapes import get_shape

    try:
        shape = get_shape(name, **params) if params else get_shape(name)
    except KeyError as exc:
        raise ValueError(f"unknown shape {name!r}: {exc}") from exc
    return getattr(shape, "field", shape)


def load_truth(spec: str):
    """--truth: a JSON sidecar (shape + params), a mesh/cloud file, or a shape name."""
    if os.path.isfile(spec):
        if spec.lower().endswith(".json"):
            with open(spec, encoding="utf-8") as fh:
                try:
                    side = json.load(fh)
                except json.JSONDecodeError as exc:
                    raise ValueError(f"{spec}: not valid JSON: {exc}") from exc
            if not isinstance(side, dict) or "shape" not in side:
                raise ValueError(f"{spec}: a truth sidecar must be an object with a 'shape' key")
            return shape_from_spec(side["shape"], side.get("params") or {})
        return load_surface(spec)
    if os.sep in spec or os.path.splitext(spec)[1]:
        raise FileNotFoundError(f"--truth {spec!r}: no such file")
    return shape_from_spec(spec)


def run(args: argparse.Namespace) -> int:
    from ..metrics import evaluate

    if args.plot and not args.plot.lower().endswith(".png"):  # before anything is read
        raise ValueError(f"--plot {args.plot!r}: the extension must be .png")
    from ._progress import ProgressBar

    bar = ProgressBar(("reading", "metrics", *(("plot",) if args.plot else ())), enabled=not args.quiet)
    try:
        bar("reading", 0.0)
        mesh = load_surface(args.mesh)
        truth = load_truth(args.truth)
        if args.plot and not hasattr(mesh, "faces"):
            raise ValueError(f"--plot needs a mesh, {args.mesh} holds points only")
        bar("metrics", 0.0)
        r = evaluate(mesh, truth, tau=args.tau, n_samples=args.samples, rng=args.seed,
                     field_resolution=args.field_resolution)  # errors: one line, exit 2 (cli.main)
        if args.plot:
            from ..plots import error_figure

            bar("plot", 0.0)
            error_figure(mesh, truth, args.plot, tau=r["tau"], n_samples=args.samples, rng=args.seed,
                         field_resolution=args.field_resolution)
        bar(bar.stages[-1], 1.0)
    finally:
        bar.close()
    if args.json:
        print(json.dumps({"mesh": args.mesh, "truth": args.truth, **r, **({"plot": args.plot} if args.plot else {})}))
        return 0
    nc = "n/a (no normals)" if r["normal_consistency"] is None else f"{r['normal_consistency']:.6f}"
    lines = [
        f"mesh                {args.mesh}",
        f"truth               {args.truth}",
        f"chamfer (L1)        {r['chamfer']:.6g}   a->b {r['chamfer_a_to_b']:.6g}   b->a {r['chamfer_b_to_a']:.6g}",
        f"hausdorff           {r['hausdorff']:.6g}   a->b {r['hausdorff_a_to_b']:.6g}   "
        f"b->a {r['hausdorff_b_to_a']:.6g}",
        f"f-score @ {r['tau']:.4g}  {r['f_score']:.6f}   precision {r['precision']:.6f}   recall {r['recall']:.6f}",
        f"normal consistency  {nc}",
        f"samples             {r['n_samples_a']} / {r['n_samples_b']}   truth diagonal {r['diagonal']:.6g}",
    ]
    if args.plot:
        lines.append(f"plot                {args.plot}")
    sys.stdout.write("\n".join(lines) + "\n")
    return 0
