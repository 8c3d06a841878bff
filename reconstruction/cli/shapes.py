"""`recon sample`, `recon polygonize`, `recon render`: clouds, meshes and images of the named shapes.

`sample` writes the cloud and, with ``--sidecar``, a JSON record (shape,
parameters, sampler, seed, spacing, the exact command) from which the same
command remakes the file bit for bit. `render` loads its surface through
`_load_surface`, the one place that decides what a name or a file means.
"""
from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

__all__ = ["register", "sample_shape", "parse_params"]

#: Mesh formats `polygonize` writes (trimesh exporters, chosen by the output's extension).
MESH_FORMATS = ("ply", "obj", "stl", "off", "glb", "gltf", "3mf", "dae")


# ---------------------------------------------------------------- argument helpers

def parse_params(items) -> dict:
    """``["radius=1.2", "semi_axes=[1, 0.5, 0.5]"]`` -> ``{"radius": 1.2, "semi_axes": [1, 0.5, 0.5]}``.

    A value is read as JSON (numbers, lists); anything that is not JSON is kept as a string.

    Raises
    ------
    ValueError
        If an item has no ``=`` or an empty key.
    """
    out = {}
    for item in items or ():
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ValueError(f"--param must look like KEY=VALUE, got {item!r}")
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out


def _density_arg(text: str):
    axis, sep, ratio = text.partition(":")
    if not sep:
        raise argparse.ArgumentTypeError(f"--density must look like AXIS:MIN_RATIO (e.g. x:0.2), got {text!r}")
    try:
        return [axis.strip().lower(), float(ratio)]
    except ValueError:
        raise argparse.ArgumentTypeError(f"--density ratio must be a number, got {ratio!r}") from None


def _lazy_epilog(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Give `parser` the list of shapes as its epilog only when its help is printed: building it
    imports every field (numba, scipy: 0.7 s), which `recon --help` and every other command
    should not pay."""
    plain = parser.format_help

    def format_help():
        if parser.epilog is None:
            parser.epilog = _shape_epilog()
        return plain()

    parser.format_help = format_help
    return parser


def _shape_epilog() -> str:
    from ..shapes import describe_shapes

    return "shapes:\n" + describe_shapes()


def _shape_field(name: str, params: dict):
    from ..shapes import get_shape

    try:
        return get_shape(name, **params)
    except TypeError as exc:  # an unknown parameter is a user error here, not a bug
        raise ValueError(str(exc)) from exc


def _format_of(path: str, allowed, what: str) -> str:
    ext = os.path.splitext(path)[1].lower().lstrip(".")
    if ext not in allowed:
        raise ValueError(f"{what} {path!r}: the extension must be one of {', '.join('.' + a for a in allowed)}, "
                         f"got {'.' + ext if ext else 'none'}")
    return ext


# ---------------------------------------------------------------- sample

def sample_shape(shape: str, *, params: dict | None = None, points: int = 20000, noise: float = 0.0,
                 seed: int = 0, outliers: float = 0.0, density=None, resolution: int = 128,
                 scan_views: int = 0, scan_width: int = 128, scan_height: int = 128, fov: float = 40.0,
                 elevation: float = 25.0, distance: float | None = None, dropout: float = 0.0):
    """Make the cloud of a named shape and its sidecar record (what `recon sample` writes).

    With ``scan_views == 0`` the cloud is `scanner.sample_surface` (`points`,
    `noise`, `outliers`, `density`, `resolution`); otherwise `scanner.scan`
    from `scan_views` viewpoints of `scanner.orbit_viewpoints` (`elevation`,
    `distance`) with `scan_width` x `scan_height` rays each (`fov`, `noise`,
    `dropout`); `points` then has no effect. One generator seeded with `seed`
    drives everything.

    Returns
    -------
    cloud : PointCloud
    record : dict
        JSON-ready: ``shape``, ``params`` (all of them), ``sampler``,
        ``sampler_params``, ``seed``, ``n_points``, ``spacing`` with
        ``spacing_rule``, ``mean_nn_distance``, and ``outlier_indices`` when
        there are outliers.
    """
    from scipy.spatial import cKDTree

    from ..scanner import orbit_viewpoints, sample_surface, scan
    from ..shapes import shape_params

    try:
        full = shape_params(shape, **(params or {}))
    except TypeError as exc:
        raise ValueError(str(exc)) from exc
    field = _shape_field(shape, full)
    rng = np.random.default_rng(seed)
    if scan_views:
        eyes = orbit_viewpoints(field.bounds, scan_views, elevation=elevation, distance=distance)
        cloud = scan(field, eyes, width=scan_width, height=scan_height, fov=fov, noise=noise, dropout=dropout,
                     rng=rng)
        sampler = "scan"
        sp = {"viewpoints": eyes.tolist(), "width": scan_width, "height": scan_height, "fov": fov,
              "target": field.bounds.center.tolist(), "noise": noise, "dropout": dropout,
              "elevation": elevation, "distance": distance,
              # Points are ordered by viewpoint: view k saw the k-th run of this many points.
              "points_per_view": np.bincount(cloud.meta["viewpoint_index"], minlength=scan_views).tolist()}
    else:
        cloud = sample_surface(field, points, noise=noise, outliers=outliers, density=density, rng=rng,
                               resolution=resolution)
        sampler = "sample_surface"
        sp = {"n": points, "noise": noise, "outliers": outliers,
              "density": None if density is None else {"axis": density[0], "min_ratio": density[1]},
              "resolution": resolution}
    nn = np.empty(0)
    if len(cloud) > 1:
        nn = cKDTree(cloud.points).query(cloud.points, k=2)[0][:, 1]
    if sampler == "sample_surface":
        spacing, rule = cloud.meta["spacing"], "sqrt(surface area / inlier count)"
    else:
        spacing, rule = (float(np.median(nn)) if nn.size else float("nan")), "median nearest-neighbour distance"
    record = {
        "shape": shape.strip().lower().replace("-", "_"),
        "params": full,
        "sampler": sampler,
        "sampler_params": sp,
        "seed": seed,
        "n_points": len(cloud),
        "spacing": spacing,
        "spacing_rule": rule,
        "mean_nn_distance": float(nn.mean()) if nn.size else None,
    }
    if sampler == "sample_surface":
        record["surface_area"] = cloud.meta["area"]
        if cloud.meta["outlier_mask"].any():
            record["outlier_indices"] = np.flatnonzero(cloud.meta["outlier_mask"]).tolist()
    return cloud, record


def _sample_argv(args, output: str) -> list[str]:
    """The canonical command line (every option explicit) that remakes `output`."""
    argv = ["recon", "sample", args.shape, "-o", output, "--seed", str(args.seed), "--noise", repr(args.noise)]
    for k, v in sorted(parse_params(args.param).items()):
        argv += ["--param", f"{k}={json.dumps(v)}"]
    if args.scan_views:
        argv += ["--scan-views", str(args.scan_views), "--scan-width", str(args.scan_width),
                 "--scan-height", str(args.scan_height), "--fov", repr(args.fov), "--elevation",
                 repr(args.elevation), "--dropout", repr(args.dropout)]
        if args.distance is not None:
            argv += ["--distance", repr(args.distance)]
    else:
        argv += ["--points", str(args.points), "--outliers", repr(args.outliers), "--resolution",
                 str(args.resolution)]
        if args.density is not None:
            argv += ["--density", f"{args.density[0]}:{args.density[1]!r}"]
    if args.no_normals:
        argv.append("--no-normals")
    if args.ascii:
        argv.append("--ascii")
    return argv


def _run_sample(args) -> int:
    from ..io import write_cloud

    fmt = _format_of(args.output, ("ply", "xyz"), "--output")
    cloud, record = sample_shape(
        args.shape, params=parse_params(args.param), points=args.points, noise=args.noise, seed=args.seed,
        outliers=args.outliers, density=args.density, resolution=args.resolution, scan_views=args.scan_views,
        scan_width=args.scan_width, scan_height=args.scan_height, fov=args.fov, elevation=args.elevation,
        distance=args.distance, dropout=args.dropout)
    if args.no_normals:
        cloud = cloud.replace(normals=None)
    record["normals"] = cloud.normals is not None
    write_cloud(cloud, args.output, format=fmt, binary=not args.ascii)
    if args.sidecar:
        record["command"] = _sample_argv(args, os.path.basename(args.output))
        record["file"] = os.path.basename(args.output)
        with open(args.sidecar, "w", encoding="utf-8") as fh:
            json.dump(record, fh, indent=1)
            fh.write("\n")
    print(f"{args.output}: {len(cloud)} points of {record['shape']} ({record['sampler']}), "
          f"spacing {record['spacing']:.4g}")
    return 0


# ---------------------------------------------------------------- polygonize

def _run_polygonize(args) -> int:
    from ..polygonize import marching_cubes

    fmt = _format_of(args.output, MESH_FORMATS, "--output")
    field = _shape_field(args.shape, parse_params(args.param))
    mesh = marching_cubes(field, resolution=args.resolution, project=args.project)
    mesh.export(args.output, file_type=fmt)
    print(f"{args.output}: {len(mesh.vertices)} vertices, {len(mesh.faces)} faces")
    return 0


# ---------------------------------------------------------------- render

def _load_surface(path_or_name, *, params: dict | None = None, progress=None):
    """What `recon render` draws: a registry shape name -> its Field, a mesh file -> a trimesh.Trimesh,
    a point-cloud file -> its MLS surface (a Field).

    A path that exists is a file; anything else is a shape name. Extend here
    for other kinds of file (a point cloud rendered through its MLS surface).

    Raises
    ------
    ValueError
        If the file holds no triangles, or the name is no known shape.
    """
    if os.path.isfile(path_or_name):
        import trimesh

        ext = os.path.splitext(path_or_name)[1].lower().lstrip(".")
        if ext in _CLOUD_ONLY:
            return _cloud_surface(path_or_name, progress)
        try:
            mesh = trimesh.load(path_or_name, force="mesh", process=False)
        except Exception as exc:  # trimesh raises many kinds for bad files
            raise ValueError(f"{path_or_name}: cannot read a mesh: {exc}") from exc
        if not hasattr(mesh, "faces") or len(mesh.faces) == 0:
            if ext == "ply":
                return _cloud_surface(path_or_name, progress)  # a PLY without faces is a point cloud
            raise ValueError(f"{path_or_name}: holds no triangles (render takes a mesh file or a shape name)")
        return mesh
    if os.sep in path_or_name or os.path.splitext(path_or_name)[1]:
        raise FileNotFoundError(f"{path_or_name}: no such file")
    return _shape_field(path_or_name, params or {})


#: Extensions that always hold a point cloud (rendered through its MLS surface).
_CLOUD_ONLY = ("xyz", "pts", "pcd", "las", "laz", "txt", "csv", "asc", "xyzn", "xyzrgb")


def _cloud_surface(path, progress=None):
    """A point-cloud file -> its geodesic MLS surface (a Field in the file's units), ray cast
    directly: bracketing in the occupied band, Illinois refinement."""
    from ..io import read_cloud
    from ..pipeline import build_field

    return build_field(read_cloud(path), progress=progress)


def _surface_bounds(surface):
    """The box the camera frames: a mesh's vertices, a field's band points when it has a band
    (an MLS surface: its points, so a cloud's implicit render frames like the render of its
    mesh; its `bounds` are padded by the kernel support), else the field's bounds."""
    band = getattr(surface, "band", None)
    if band is not None and len(band.points):
        pts = np.asarray(band.points, dtype=np.float64)
        return pts.min(axis=0), pts.max(axis=0)
    b = getattr(surface, "bounds", None)
    if hasattr(b, "lo"):
        return b.lo, b.hi
    b = np.asarray(b, dtype=np.float64)
    return b[0], b[1]


def _run_render(args) -> int:
    from ..raycast import Camera, render, write_npy, write_png

    _format_of(args.output, ("png",), "--output")
    if args.depth:
        _format_of(args.depth, ("npy",), "--depth")
    from ..surface import SURFACE_STAGES
    from ._progress import ProgressBar

    bar = ProgressBar(("preprocess", *SURFACE_STAGES, "ray casting"), enabled=not args.quiet)
    try:
        surface = _load_surface(args.surface, params=parse_params(args.param), progress=bar)
        cam = Camera.orbit(_surface_bounds(surface), azimuth=args.azimuth, elevation=args.elevation,
                           distance=args.distance, fov_y=args.fov, width=args.width, height=args.height)
        r = render(surface, cam, progress=bar.stage("ray casting"))
    finally:
        bar.close()
    write_png(r, args.output, mode=args.mode)
    if args.depth:
        write_npy(r, args.depth)
    hit = float(np.isfinite(r.depth).mean())
    print(f"{args.output}: {args.width}x{args.height} {args.mode}, {100 * hit:.1f}% of pixels hit")
    return 0


# ---------------------------------------------------------------- registration



def register(subparsers) -> None:
    """Add `sample`, `polygonize` and `render` to the `recon` parser."""
    epilog = None  # the shape list is made when a help is printed (`_lazy_epilog`): it imports every field
    fmt = argparse.RawDescriptionHelpFormatter

    p = _lazy_epilog(subparsers.add_parser(
        "sample", help="sample a named shape into a point cloud (virtual scanner)", epilog=epilog,
        formatter_class=fmt,
        description="Sample a named shape into a PLY/XYZ cloud: area-uniform points on the exact surface "
                    "(default) or a multi-view range scan (--scan-views). The same arguments and seed give "
                    "the same file, bit for bit."))
    p.add_argument("shape", metavar="SHAPE", help="a shape name (listed below)")
    p.add_argument("-o", "--output", required=True, help="output cloud, .ply (binary unless --ascii) or .xyz")
    p.add_argument("--points", type=int, default=20000, help="points of the surface sampler (default 20000)")
    p.add_argument("--noise", type=float, default=0.0,
                   help="Gaussian noise sigma in scene units, along the normal (sampler) or the ray (scan)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--outliers", type=float, default=0.0,
                   help="fraction of points replaced by uniform points in the bounds (default 0)")
    p.add_argument("--density", type=_density_arg, default=None, metavar="AXIS:MIN_RATIO",
                   help="non-uniform density rising linearly from MIN_RATIO to 1 along AXIS (x, y or z)")
    p.add_argument("--resolution", type=int, default=128, help="marching-cubes resolution of the sampler's mesh")
    p.add_argument("--scan-views", type=int, default=0, metavar="K",
                   help="range-scan from K viewpoints around the shape instead of sampling it")
    p.add_argument("--scan-width", type=int, default=128, help="scan image width in rays (default 128)")
    p.add_argument("--scan-height", type=int, default=128, help="scan image height in rays (default 128)")
    p.add_argument("--fov", type=float, default=40.0, help="scanner vertical field of view, degrees")
    p.add_argument("--elevation", type=float, default=25.0, help="scanner elevation, degrees (default 25)")
    p.add_argument("--distance", type=float, default=None,
                   help="scanner distance from the centre (default 1.5 x the bounds' diagonal)")
    p.add_argument("--dropout", type=float, default=0.0, help="fraction of scan hits dropped (default 0)")
    p.add_argument("--param", action="append", default=[], metavar="KEY=VALUE",
                   help="shape parameter (JSON value), repeatable: --param radius=1.2")
    p.add_argument("--sidecar", default=None, metavar="JSON", help="also write the JSON record of the cloud")
    p.add_argument("--no-normals", action="store_true",
                   help="write positions only (as a range scanner gives them; the sidecar keeps the viewpoints)")
    p.add_argument("--ascii", action="store_true", help="write ASCII PLY")
    p.set_defaults(func=_run_sample)

    p = _lazy_epilog(subparsers.add_parser(
        "polygonize", help="marching-cubes mesh of a named shape", epilog=epilog, formatter_class=fmt,
        description="Polygonize a named shape by marching cubes; the format follows the output's extension "
                    f"({', '.join(MESH_FORMATS)})."))
    p.add_argument("shape", metavar="SHAPE", help="a shape name (listed below)")
    p.add_argument("-o", "--output", required=True, help="output mesh file")
    p.add_argument("--resolution", type=int, default=128, help="cells along the longest side (default 128)")
    p.add_argument("--project", action="store_true", help="move vertices onto the exact surface")
    p.add_argument("--param", action="append", default=[], metavar="KEY=VALUE",
                   help="shape parameter (JSON value), repeatable")
    p.set_defaults(func=_run_polygonize)

    p = _lazy_epilog(subparsers.add_parser(
        "render", help="ray-cast a named shape or a mesh file into a PNG", epilog=epilog, formatter_class=fmt,
        description="Ray-cast SHAPE_OR_MESH (a shape name or a mesh file) from an orbit camera into a PNG, "
                    "optionally with the float32 depth (range along each ray, inf on a miss) as NPY."))
    p.add_argument("surface", metavar="SHAPE_OR_MESH", help="a shape name (listed below) or a mesh file")
    p.add_argument("-o", "--output", required=True, help="output PNG")
    p.add_argument("--width", type=int, default=640, help="image width (default 640)")
    p.add_argument("--height", type=int, default=480, help="image height (default 480)")
    p.add_argument("--azimuth", type=float, default=30.0, help="camera azimuth, degrees about +z (default 30)")
    p.add_argument("--elevation", type=float, default=20.0, help="camera elevation, degrees (default 20)")
    p.add_argument("--distance", type=float, default=None, help="camera distance (default frames the bounds)")
    p.add_argument("--fov", type=float, default=40.0, help="vertical field of view, degrees (default 40)")
    p.add_argument("--mode", choices=("shaded", "depth", "normal"), default="shaded", help="PNG content")
    p.add_argument("--depth", default=None, metavar="NPY", help="also write the depth image as .npy")
    p.add_argument("--param", action="append", default=[], metavar="KEY=VALUE",
                   help="shape parameter (JSON value), repeatable")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_run_render)
