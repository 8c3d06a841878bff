"""One reconstruction: stages chained and timed, nothing decided here.

    preprocess (`preprocess`) -> build surface (`surface.build_surface`)
        -> polygonize (`polygonize.marching_cubes` over the field's narrow band)
        -> clean mesh (`meshclean`) -> back to the input's units

Every knob is a field of `ReconstructionParams` (`reconstruction.params`); `reconstruct`
takes one, or the same names as keywords.
"""
from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field as dc_field
from functools import cached_property
from typing import TYPE_CHECKING, Callable

import numpy as np
from scipy.spatial import cKDTree

from .cloud import PointCloud
from .errors import EmptySurfaceError, SurfaceFitWarning
from .fields.base import Field
from .knn import forget_own_knn, own_knn
from .meshclean import drop_discontinuities, drop_fragments, is_watertight, median_spacing, simplify
from .meshdata import MeshData

if TYPE_CHECKING:
    import trimesh
from .mls import GAP_NEIGHBOUR, MLSField
from .params import ReconstructionParams
from .preprocess import PLANARITY_WARNING, Canonical, preprocess
from .surface import SURFACE_STAGES, build_surface

__all__ = ["reconstruct", "build_field", "Reconstruction", "STAGES", "auto_resolution", "ReconstructionParams",
           "mesh_bounds", "expected_support_radius",
           "preprocess", "Canonical"]

STAGES = ("preprocess", *SURFACE_STAGES, "polygonize", "postprocess")

Progress = Callable[[str, float], None]

#: `auto_resolution` measures the spacing on at most this many points (a stride).
RESOLUTION_SAMPLE = 50_000
#: ... and never goes below this many cells along the longest side.
MIN_AUTO_RESOLUTION = 32
#: On a plain surface (`plain_surface`) the automatic voxel is this many median nearest-point
#: distances (about 0.7 of the sample spacing sqrt(area / points)) instead of one. Marching
#: cubes' error on a smooth zero set shrinks like the voxel squared and is far below the fit's
#: own there. On the eight plain sample clouds at 1.5: F unchanged (1.0) but on the open scan
#: linked_tori_scan4 (0.8853 -> 0.8843: recall 0.7953 -> 0.7934, precision 0.9982 -> 0.9988),
#: Chamfer within +9 % (close_spheres), Hausdorff -15 % to +57 % (sphere_outliers 0.0084 ->
#: 0.0132, a fifth of the F-score's tolerance), 0.4-0.45x the faces, reconstruct() 20-35 %
#: faster in-process (polygonize, the slope test and the writer scale with the faces). At 2 the
#: Chamfer grew 11-20 % (torus, close spheres) for another 10-20 % of the time
#: (benchmarks/README.md, "Resolution on plain surfaces").
PLAIN_VOXEL = 1.5
#: ... plain: fewer than this share of the points has another sheet among its nearest points
#: (`MLSField.other_sheet`: the far side of a thin wall, the other face at a crease). Those need
#: the fine grid: a wall one spacing thick is two voxels of one nearest-point distance, and a
#: coarser grid cuts the creases (their precision is what issue 11 §3 measures). The noise and
#: the outliers of a smooth cloud put 0-0.35 % of its points in such lists, a CSG part with
#: creases 40 %, the plate one spacing thick (thin_plate) 22 %.
PLAIN_SHARE = 0.01


def plain_surface(field: MLSField) -> bool:
    """Whether `field` has neither thin walls nor creases to speak of (PLAIN_SHARE): the
    automatic resolution may then be coarser (PLAIN_VOXEL). The tiled path
    (`reconstruction.tiles`) fixes its grid before any field exists and keeps the fine one."""
    optr, _ = field.other_sheet
    n = optr.size - 1
    return n > 0 and float(np.count_nonzero(np.diff(optr))) < PLAIN_SHARE * n


@dataclass
class Reconstruction:
    """Result of `reconstruct`: the mesh in input units, stats, seconds per stage, the surface
    (in the canonical frame) and the parameters used.

    `mesh` is a trimesh.Trimesh, built from `mesh_data` (the same arrays, a `MeshData`) when
    first read: writing `mesh_data` (`reconstruction.io.write_mesh`) needs no trimesh at all.
    """

    mesh_data: MeshData
    stats: dict
    timings: dict
    field: MLSField | None = None
    canonical: Canonical | None = dc_field(default=None, repr=False)
    params: ReconstructionParams | None = None
    #: What a user should know about a reconstruction that succeeded (e.g. the points do
    #: not look like a surface); stats stays flat numbers.
    warnings: list = dc_field(default_factory=list)
    #: Where a tiled run streamed its mesh (`tiles.reconstruct_file`); `mesh_data` is then None.
    mesh_path: str | None = None
    mesh_metadata: dict = dc_field(default_factory=dict, repr=False)

    @cached_property
    def mesh(self) -> "trimesh.Trimesh":
        """The mesh as a trimesh.Trimesh (process=False; vertex normals and colours kept); read
        back from `mesh_path` when the mesh was streamed there."""
        d = self.mesh_data
        if d is None and self.mesh_path is not None:
            from .io import read_mesh

            m = read_mesh(self.mesh_path)
            m.metadata.update(self.mesh_metadata)
            return m
        return d.to_trimesh() if isinstance(d, MeshData) else d


def auto_resolution(points: np.ndarray, *, max_resolution: int = 512, min_resolution: int = MIN_AUTO_RESOLUTION,
                    tree: cKDTree | None = None, voxel: float = 1.0) -> int:
    """Cells along the longest side so that a voxel is about `voxel` x the median distance
    from a point to its nearest (`tree`: a KD-tree already built on `points`)."""
    tree = tree if tree is not None else cKDTree(points)
    n = points.shape[0]
    d, _ = own_knn(tree, points, 2, None if n <= RESOLUTION_SAMPLE else slice(None, None, n // RESOLUTION_SAMPLE))
    spacing = float(np.median(d[:, 1]))
    extent = float((points.max(axis=0) - points.min(axis=0)).max())
    if spacing <= 0:
        return min_resolution
    return int(np.clip(np.ceil(extent / (voxel * spacing)), min_resolution, max_resolution))


def expected_support_radius(spacing: float, noise_ratio: float, params: ReconstructionParams) -> float:
    """The kernel support radius to expect before any fit: a fixed bandwidth's, or that of the
    automatic support count (`bandwidth.support_points_for_noise`) on a surface of median
    spacing `spacing` (a random sample of density rho has a median nearest distance of about
    0.47 / sqrt(rho), a disc of radius R holds rho pi R^2 samples; geodesic distances ~10 %
    longer). It pads the mesh grid and sizes the halo of a tile (`reconstruction.tiles`)."""
    from .mls import SUPPORT

    if not params.auto_bandwidth:
        return float(params.bandwidth) * SUPPORT[params.kernel]
    from .bandwidth import support_points_for_noise

    n = support_points_for_noise(noise_ratio, base=params.support_points)
    return 1.1 * spacing / 0.47 * float(np.sqrt(n / np.pi))


def mesh_bounds(lo: np.ndarray, hi: np.ndarray, resolution: int, radius: float):
    """The box a tiled run (`reconstruction.tiles`) meshes in: the points' box padded by two
    voxels and `radius` (the MLS surface can extrapolate about a support past an open rim). A
    function of the whole cloud's box and statistics only, so every tile has the same grid.

    The one-piece path pads the field's own bounds instead (`marching_cubes`: the points' box
    plus the largest support radius, known only after the fit); a tiled run cannot know that
    before its tiles are fitted, so its grid is not the one-piece grid: the two meshes are the
    same surface on two grids (tests/test_tiles.py measures how close)."""
    from .fields.base import AABB

    pad = 2.0 * float((hi - lo).max()) / resolution + radius
    return AABB(np.asarray(lo, dtype=np.float64) - pad, np.asarray(hi, dtype=np.float64) + pad)


def _canonical_params(params: ReconstructionParams, canon: Canonical) -> ReconstructionParams:
    """The parameters in the canonical frame (a fixed bandwidth divided by the scale)."""
    if params.auto_bandwidth:
        return params
    return params.replace(bandwidth=float(params.bandwidth) / canon.scale)


def build_field(cloud: PointCloud, params: ReconstructionParams | dict | None = None, /, *,
                progress: Progress | None = None, **overrides) -> Field:
    """The MLS surface of `cloud` as a Field in the cloud's own units (for rendering).

    The same preprocessing and `build_surface` as `reconstruct`; the field lives in the
    canonical unit box and is returned wrapped in an `Instance` that maps it back
    (x = p * scale + center). `params` as in `reconstruct`; `progress(stage, fraction)` is
    called for "preprocess" and each of `surface.SURFACE_STAGES`.
    """
    from .fields.instance import Instance

    params = ReconstructionParams.coerce(params, **overrides)
    if progress is not None:
        progress("preprocess", 0.0)
    canon = preprocess(cloud, outlier_filter=params.outlier_filter)
    f = build_surface(canon.cloud, _canonical_params(params, canon), progress=progress)
    m = np.eye(4)
    m[:3, :3] *= canon.scale
    m[:3, 3] = canon.center
    return Instance(f, m)


def reconstruct(cloud: PointCloud, params: ReconstructionParams | dict | None = None, /, *,
                workers: int | None = None, progress: Progress | None = None, tiles=None, client=None,
                scheduler: str | None = None, dask_workers: int | None = None, **overrides) -> Reconstruction:
    """Reconstruct a triangle mesh from a point cloud.

    Parameters
    ----------
    cloud : PointCloud
        Raw scan; normals optional (estimated and oriented over the graph when absent).
    params : ReconstructionParams or dict, optional
        Every knob with its default, range and meaning: see `ReconstructionParams`
        (graph, k, kernel, bandwidth, distance, support_points, outlier_filter,
        noise_decimation, per_point_noise, curvature_support, resolution, max_resolution,
        local_gap_cap, min_fragment).
    **overrides
        The same names as keywords (``reconstruct(cloud, graph="knn", resolution=64)``),
        applied over `params`.
    workers : int, optional
        Threads meshing bricks; default ``os.cpu_count()``.
    progress : callable(stage: str, fraction: float) or None
        Called at the start of each of STAGES (fraction 0), as it moves (the fraction of
        the stage done: sub-steps, blocks of neighbour lists, bricks meshed) and at its end (1).
        A tiled run reports `tiles.TILED_STAGES` instead (the fraction of tiles done).
    tiles : None, "auto" or int, default None
        None: one piece, in this process. An int: that many tiles of the grid, each a task on
        Dask distributed (`reconstruction.tiles`); "auto": tiles of about
        `tiles.TILE_POINTS` points for a cloud of more than `tiles.TILE_AUTO_POINTS`, one
        piece below. The tiled mesh equals the one-piece mesh (see `reconstruction.tiles`).
    client : dask.distributed.Client, optional
        The cluster a tiled run uses; default: one to `scheduler` (an address such as
        ``tcp://host:8786``, or the RECON_DASK_SCHEDULER variable), else a LocalCluster of
        `dask_workers` processes (default one per core) started for the run.

    Returns
    -------
    Reconstruction
        mesh in the input's units and position (outward winding, vertex normals from the
        field, colours from the nearest points when the cloud has colours), stats,
        timings (seconds per stage, and "total"), the field and the parameters.

    Raises
    ------
    ValueError
        For a bad parameter (the message names it).
    TypeError
        For a name that is not a parameter.
    TooFewPointsError, DegenerateCloudError, EmptySurfaceError
        When no surface can be fitted or meshed.

    Warns
    -----
    SurfaceFitWarning
        When the points do not look like a surface (``stats["planarity"]`` below
        PLANARITY_WARNING); the texts are also in ``Reconstruction.warnings``.
    """
    params = ReconstructionParams.coerce(params, **overrides)
    if tiles is not None:
        from .tiles import reconstruct_tiled, resolve_tiles

        n_tiles = resolve_tiles(tiles, len(cloud))
        if n_tiles is not None:
            return reconstruct_tiled(cloud, params, tiles=n_tiles, client=client, scheduler=scheduler,
                                     dask_workers=dask_workers, progress=progress)
    timings: dict[str, float] = {}
    stats: dict = {"points_in": len(cloud)}
    last = {"stage": None}

    def report(stage, frac):
        if progress is not None:
            if last["stage"] is not None and last["stage"] != stage:
                progress(last["stage"], 1.0)
            progress(stage, frac)
        last["stage"] = stage

    t_all = time.perf_counter()
    t0 = time.perf_counter()
    report("preprocess", 0.0)
    canon = preprocess(cloud, outlier_filter=params.outlier_filter)
    stats["points_after_preprocess"] = int(len(canon.cloud))
    timings["preprocess"] = time.perf_counter() - t0

    fieldobj = build_surface(canon.cloud, _canonical_params(params, canon), progress=report, timings=timings)
    stats.update(fieldobj.stats)
    if "decimation_cell" in stats:
        stats["decimation_cell"] *= canon.scale
    stats["points_used"] = int(fieldobj.points.shape[0])
    stats["graph_edges"] = int(fieldobj.graph.nnz // 2)
    stats["median_bandwidth"] = float(np.median(fieldobj.h) * canon.scale)

    t0 = time.perf_counter()
    report("polygonize", 0.0)
    from .polygonize import grid_geometry, marching_cubes_arrays

    res = auto_resolution(fieldobj.points, max_resolution=params.max_resolution, tree=fieldobj.tree,
                          voxel=PLAIN_VOXEL if plain_surface(fieldobj) else 1.0) \
        if params.resolution == "auto" else int(params.resolution)
    stats["resolution"] = res
    # Over fieldobj.narrow_band(res), tracking the surface in it (`polygonize.marching_cubes`);
    # the field reaches 2 voxels along each point's normal (`MLSField.for_grid`: cells coarser
    # than the supports of a dense scan).
    fieldobj = fieldobj.for_grid(grid_geometry(fieldobj, res)[1])
    # The fit's neighbour table goes before the meshing's memory peak, but for the columns the
    # narrow band's gap cap reads.
    forget_own_knn(fieldobj.tree, keep=GAP_NEIGHBOUR + 1)
    mesh = marching_cubes_arrays(fieldobj, resolution=res, workers=workers,
                                 progress=lambda f: report("polygonize", 0.05 + 0.95 * f))
    timings["polygonize"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    report("postprocess", 0.0)
    if len(mesh.faces) == 0:
        raise EmptySurfaceError("the MLS surface has no zero crossing on the grid; "
                                "try a larger bandwidth or a finer resolution")
    mesh, stats["faces_dropped_discontinuous"], closed = drop_discontinuities(
        mesh, fieldobj, point_spacing=median_spacing(fieldobj.points, fieldobj.tree))
    if closed:
        stats["holes_closed"] = closed
    if params.min_fragment > 0:
        mesh = drop_fragments(mesh, params.min_fragment)
    if len(mesh.faces) == 0:
        raise EmptySurfaceError("no consistent surface: every meshed cell lies on a jump of the field; "
                                "try a smaller bandwidth")
    if params.target_faces is not None and len(mesh.faces) > params.target_faces:
        stats["triangles_before_simplification"] = int(len(mesh.faces))
        mesh = simplify(mesh.to_trimesh(), params.target_faces)  # trimesh: its face-based vertex normals below
        verts_c = np.asarray(mesh.vertices)
        vn = fieldobj.normal(verts_c)  # the field's normal at the kept vertices ...
        bad = ~np.isfinite(vn).all(axis=1)
        vn[bad] = np.asarray(mesh.vertex_normals)[bad]  # ... or the faces' where it has none
    else:
        verts_c = np.asarray(mesh.vertices)
        vn = np.asarray(mesh.vertex_normals)  # the field's normal at each vertex (direction is scale-free)
    colors = None
    if fieldobj.cloud.colors is not None:
        _, nn = fieldobj.tree.query(verts_c, k=1, workers=-1)
        colors = np.concatenate([fieldobj.cloud.colors[nn], np.full((len(verts_c), 1), 255, np.uint8)], axis=1)
    verts = verts_c * canon.scale + canon.center
    out = MeshData(verts, np.asarray(mesh.faces), vertex_normals=vn, vertex_colors=colors, metadata=mesh.metadata)
    timings["postprocess"] = time.perf_counter() - t0
    report("postprocess", 1.0)
    timings["total"] = time.perf_counter() - t_all
    stats.update(vertices=int(len(out.vertices)), triangles=int(len(out.faces)),
                 watertight=is_watertight(np.asarray(out.faces), len(out.vertices)))
    notes = _warnings(stats)
    for text in notes:
        warnings.warn(text, SurfaceFitWarning, stacklevel=2)
    return Reconstruction(out, stats, timings, fieldobj, canon, params, notes)


def _warnings(stats: dict) -> list[str]:
    """What a user should know about a reconstruction that succeeded (`Reconstruction.warnings`)."""
    out = []
    if stats.get("planarity", 1.0) < PLANARITY_WARNING:
        out.append(f"the points do not look like a surface (planarity {stats['planarity']:.2f}, below "
                   f"{PLANARITY_WARNING}; a sampled surface scores near 1, scattered points in a volume "
                   f"0.2-0.4): the mesh may be meaningless")
    return out
