"""The one way an MLS surface is made: `build_surface(cloud, params) -> MLSField`.

`reconstruct`, the render path (`pipeline.build_field`), the service and each tile of a
distributed run call it; `MLSField` only holds what it computed. The recipe, in order
(each step's rule lives in the module named):

1. graph: the proximity graph over the points (`graphs.proximity_graph`);
2. normals: PCA normals (`normals.estimate_normals`), the graph's edges across the surface
   pruned with them (`graphs.prune_cross_edges`), tiny graph components dropped, the normals
   oriented over the pruned graph (`orientation.orient_normals`) unless the cloud has its own;
3. bandwidth: support counts from the noise, the decimation decision, the curvature limit
   (`bandwidth`), the averaging itself (`decimate.average_cells`);
4. fit: neighbour lists and per-point bandwidths (`fit_surface`, `bandwidth.support_radii`).

The surface lives in the frame of the cloud it is given: the pipeline gives it the
canonical cloud (`preprocess`), so a fixed `bandwidth` is passed in those units.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable, NamedTuple

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from . import bandwidth
from .cloud import PointCloud
from .knn import OWN_KNN_PREFETCH, PointTree
from .decimate import average_cells
from .errors import TooFewPointsError
from .graphs import prune_cross_edges, proximity_graph
from .meshclean import median_spacing
from .mls import SUPPORT, MLSField
from .neighbourhoods import LIST_MARGIN, euclidean_neighbourhoods, geodesic_neighbourhoods
from .normals import CREASE_NEIGHBOURS, adaptive_min_size, crease_normals, estimate_normals, local_pca
from .orientation import _edge_terms, bend_gap, orient_normals
from .params import ReconstructionParams
from .preprocess import planarity

__all__ = ["build_surface", "orient_surface_points", "fit_oriented", "SurfaceGlobals", "OrientedPoints",
           "fit_surface", "SURFACE_STAGES", "MIN_SURFACE_POINTS"]

#: The stages `build_surface` reports to its `progress` callback, in order.
SURFACE_STAGES = ("graph", "normals", "neighbourhoods")
#: An MLS surface needs at least this many points.
MIN_SURFACE_POINTS = 10
#: Neighbours of the PCA normals of a noisy cloud (from a strided subsample, see step 2).
PCA_NEIGHBOURS = 24
#: Graph components smaller than this share of the points (and than SMALL_COMPONENT_POINTS)
#: are clumps of outliers that survived the spacing test: dropped.
SMALL_COMPONENT_SHARE = 0.002
SMALL_COMPONENT_POINTS = 10
#: Sheets closer than a graph neighbourhood spoil the PCA of the points between them; the
#: normals are estimated again over the pruned graph this many times in a clean cloud.
PCA_PASSES = 2
#: The PCA normals are made to keep to one face at sharp creases (`normals.crease_normals`),
#: with inliers within CREASE_SIGMA_NOISE x the noise (`bandwidth.noise_ratio`) or
#: CREASE_SIGMA_MIN x the median nearest-neighbour distance, whichever is larger. The graph is
#: still pruned with the PCA normals: pruned with the sharp ones it lost the edges across the
#: creases (both ends steep, `graphs.prune_cross_edges`), and the rim of thin_plate came out
#: less precise (0.9994 -> 0.9989 with its normals given). False: the PCA normals, as before.
CREASE_NORMALS = True
CREASE_SIGMA_NOISE = 2.0
CREASE_SIGMA_MIN = 0.1
#: Where `_sheets` and `normals.crease_normals` disagree on a point, the crease normal stays where
#: its plane through the point holds at least as many neighbours within CREASE_FACE_TOL x the
#: crease sigma, their own normals within acos(CREASE_FACE_COS) of it, as the sheets' plane
#: (`_own_face`). The sheets' normal everywhere (as before) gave the cavity's points near
#: cube_minus_sphere's knife rims the cube face's line; the crease normal everywhere lost the
#: noisy plate one spacing thick 0.004 of its F (a bevel at its rim). With the test, on
#: cube_minus_sphere: fin area 0.0067 -> 0.0017 % (4 -> 1 of 200k samples), precision at the
#: knife rims 0.9999 -> 1.0, F 0.9993 -> 0.9994 (`benchmarks/bench_creases.py`); thin walls
#: within 0.0003 of F either way on all 80 (`bench_thin_walls.py --noise 0,0.1 --no-peers`);
#: thin_plate.ply's precision 0.9994 -> 0.9993, Hausdorff 0.028 -> 0.032.
CREASE_FACE_TOL = 2.0
CREASE_FACE_COS = 0.94
#: Two sheets of a neighbourhood are cut apart in the graph only when their distance is over
#: this many times their RMS (a Gaussian sheet split in two by chance: about 5).
SHEET_GAP_SIGMAS = 7.0

Progress = Callable[[str, float], None]


@dataclass(frozen=True)
class SurfaceGlobals:
    """Cloud-wide statistics a piece of a cloud (a tile with its halo, `reconstruction.tiles`)
    takes from the whole cloud instead of measuring them on its own points.

    Attributes
    ----------
    noise_ratio : float
        `bandwidth.noise_ratio` of the whole cloud.
    n_points : int
        Points in the whole cloud (the decimation and small-component thresholds).
    spacing : float
        Median nearest-neighbour distance of the whole cloud (the decimation cubes).
    origin : (3,) float
        Corner the decimation cubes are counted from (the same for every tile).
    support_median : float, optional
        The median support radius the cap of the automatic radii is a multiple of
        (`bandwidth.support_radii`); None: each piece's own median.
    graph_cell : float, optional
        The k-SIG graph's grid cell (`graphs.k_sig_graph`: 2 x the median k-th neighbour
        distance of the whole cloud); None: each piece's own.
    """

    noise_ratio: float
    n_points: int
    spacing: float
    origin: tuple
    support_median: float | None = None
    graph_cell: float | None = None


class OrientedPoints(NamedTuple):
    """Steps 1-2 of `build_surface`: the points kept, with oriented normals, the proximity
    graph pruned of edges across the surface, its KD-tree, and what was measured."""

    cloud: PointCloud
    graph: object
    tree: cKDTree
    stats: dict
    #: Indices of the points kept, into the cloud given.
    kept: np.ndarray


def build_surface(cloud: PointCloud, params: ReconstructionParams | None = None, *,
                  progress: Progress | None = None, timings: dict | None = None,
                  globals_: SurfaceGlobals | None = None) -> MLSField:
    """The MLS surface of `cloud`, in the cloud's own frame.

    Parameters
    ----------
    cloud : PointCloud
        Distinct points (duplicates merged: `preprocess.preprocess` does it), normals
        optional (estimated and oriented over the graph when absent; used as given
        otherwise).
    params : ReconstructionParams, optional
        Default: ``ReconstructionParams()``. `bandwidth` is in the cloud's units.
    progress : callable(stage, fraction), optional
        Called with fraction 0 at the start of each of SURFACE_STAGES, then with the fraction
        of the stage done as it moves (sub-steps, blocks of the neighbour lists).
    timings : dict, optional
        Seconds per stage are stored into it.
    globals_ : SurfaceGlobals, optional
        Statistics of the whole cloud when `cloud` is one piece of it (a tile); None: the
        cloud is the whole.

    Returns
    -------
    MLSField
        ``field.stats`` holds what the builder measured (``noise_ratio``,
        ``support_points``, decimation and dropped points).

    Raises
    ------
    TooFewPointsError
        Fewer than MIN_SURFACE_POINTS points.
    """
    params = ReconstructionParams() if params is None else params
    oriented = orient_surface_points(cloud, params, progress=progress, timings=timings, globals_=globals_)
    return fit_oriented(oriented, params, progress=progress, timings=timings, globals_=globals_)


def orient_surface_points(cloud: PointCloud, params: ReconstructionParams | None = None, *,
                          progress: Progress | None = None, timings: dict | None = None,
                          globals_: SurfaceGlobals | None = None, keep=None, box=None) -> OrientedPoints:
    """Steps 1-2 of `build_surface`: graph, PCA normals, pruning, small components, orientation.

    `keep` (N,) bool, optional: points whose graph component is never dropped as small (a
    tile's points near the edge of its halo: their component may go on outside it).
    `box` (lo, hi), optional: the cloud is the part of a larger one inside this box (a tile
    and its halo); the graph keeps only the edges the whole cloud's graph is sure to have
    near the box's faces (`graphs.proximity_graph`).
    """
    params = ReconstructionParams() if params is None else params
    report = progress if progress is not None else (lambda stage, fraction: None)
    timings = {} if timings is None else timings
    stats: dict = {}
    pts = cloud.points
    if pts.shape[0] < MIN_SURFACE_POINTS:
        raise TooFewPointsError(f"an MLS surface needs at least {MIN_SURFACE_POINTS} points, got {pts.shape[0]}")

    # 1. graph
    t0 = time.perf_counter()
    report("graph", 0.0)
    # One KD-tree per point set, shared by the graph, the noise and planarity estimates, the
    # curvature fits and the field (each built its own: 4-5 builds of the same tree).
    tree = PointTree(pts, prefetch=OWN_KNN_PREFETCH)
    g = proximity_graph(pts, kind=params.graph, k=params.graph_k, tree=tree,
                        cell=None if globals_ is None else globals_.graph_cell, box=box)
    timings["graph"] = time.perf_counter() - t0

    # 2. normals, pruning, components, orientation
    t0 = time.perf_counter()
    report("normals", 0.0)
    ratio = bandwidth.noise_ratio(pts, tree=tree) if globals_ is None else globals_.noise_ratio
    stats["noise_ratio"] = ratio
    stats["planarity"] = planarity(pts, int(bandwidth.support_points_for_noise(ratio, base=params.support_points)),
                                   tree=tree)
    report("normals", 0.1)
    pca, g, g_orient = _unoriented_normals(pts, g, ratio, tree=tree)
    report("normals", 0.5)
    n_in = pts.shape[0]
    cloud, pca, g, kept = _drop_small_components(
        cloud, pca, g, n_total=None if globals_ is None else globals_.n_points, keep=keep)
    dropped = int(n_in - kept.size)
    if dropped:
        stats["points_dropped_components"] = dropped
    pts = cloud.points
    if dropped:
        tree = PointTree(pts, prefetch=OWN_KNN_PREFETCH)
    normals = cloud.normals
    if normals is None:
        if dropped:
            g_orient = g_orient[kept][:, kept]
        normals = orient_normals(pts, pca, graph=g_orient, viewpoints=cloud.viewpoints)
    timings["normals"] = time.perf_counter() - t0
    return OrientedPoints(cloud.replace(normals=normals), g, tree, stats, kept)


def fit_oriented(oriented: OrientedPoints, params: ReconstructionParams | None = None, *,
                 progress: Progress | None = None, timings: dict | None = None,
                 globals_: SurfaceGlobals | None = None, box=None) -> MLSField:
    """Steps 3-4 of `build_surface`: the automatic bandwidth (support counts, decimation,
    curvature limit) and the fit, over points `orient_surface_points` oriented. `box`: as
    there (the graph over the decimated means)."""
    params = ReconstructionParams() if params is None else params
    report = progress if progress is not None else (lambda stage, fraction: None)
    timings = {} if timings is None else timings
    cloud, g, tree = oriented.cloud, oriented.graph, oriented.tree
    stats = {k: v for k, v in oriented.stats.items() if not k.startswith("_")}
    pts, normals = cloud.points, cloud.normals
    ratio = stats["noise_ratio"]
    dropped = stats.get("points_dropped_components", 0)

    # 3. bandwidth: counts, decimation, curvature
    t0 = time.perf_counter()
    report("neighbourhoods", 0.0)
    n_support = params.support_points
    masses = None
    if params.auto_bandwidth:
        if dropped and globals_ is None:
            ratio = bandwidth.noise_ratio(pts, tree=tree)
        n_support = bandwidth.support_counts(pts, ratio, params, tree=tree)
        factor = bandwidth.should_decimate(ratio, len(cloud) if globals_ is None else globals_.n_points, params)
        report("neighbourhoods", 0.05)
        if factor <= 1.0:
            dec = None
        elif globals_ is None:
            dec = average_cells(cloud, normals, factor)
        else:  # cubes of one size, counted from one corner, in every tile
            dec = average_cells(cloud, normals, factor, spacing=globals_.spacing, origin=np.asarray(globals_.origin))
        if dec is not None and dec.cell > 0.0:  # cell 0: nothing left to average, points kept
            # A cloud denser than its noise: average it in groups (see `decimate`), then the
            # graph again over the means. The support keeps the raw points' statistics.
            n_raw = len(cloud)
            cloud = dec.cloud
            pts, normals = cloud.points, cloud.normals
            tree = PointTree(pts, prefetch=OWN_KNN_PREFETCH)
            # A mean is exact when its whole cube is inside the box: one cube in from the faces.
            inner = None if box is None else (np.asarray(box[0]) + dec.cell, np.asarray(box[1]) - dec.cell)
            g = prune_cross_edges(proximity_graph(pts, kind=params.graph, k=params.graph_k, tree=tree, box=inner),
                                  pts, normals)
            n_support, masses, achieved = bandwidth.counts_after_decimation(n_support, dec.group, len(cloud), params)
            stats.update(decimation_factor=round(achieved, 3), decimation_cell=dec.cell,
                         points_decimated=int(len(cloud)), points_dropped_decimation=int(n_raw - masses.sum()))
        report("neighbourhoods", 0.2)
        if params.curvature_support:  # over the points the field is built on (the means, if any)
            n_support, limited = bandwidth.limit_by_curvature(n_support, pts, normals, params, tree=tree)
            stats["support_points_curvature_limited"] = limited
        stats["support_points"] = int(np.median(n_support))

    # 4. fit (the Dijkstra lists: 0.3 to 1 of the stage)
    report("neighbourhoods", 0.3)
    field = fit_surface(cloud.replace(normals=normals), g, params, support_points=n_support, weights=masses,
                        stats=stats, tree=tree, progress=lambda f: report("neighbourhoods", 0.3 + 0.7 * f),
                        support_median=None if globals_ is None else globals_.support_median)
    timings["neighbourhoods"] = time.perf_counter() - t0
    return field


#: |n_i . n_j| below which a steep edge's ends are not two parallel sheets (`_with_bends`).
BEND_PARALLEL = 0.9


def _unoriented_normals(pts: np.ndarray, g, ratio: float, *, tree: cKDTree | None = None):
    """Step 2a: PCA normals (kept to one face at sharp creases, CREASE_NORMALS), the graph
    pruned of edges across the surface (the fit's), and the graph the orientation runs over
    (the same, but for the edges across thin walls, plus the steep edges over sharp bends,
    `_with_bends`)."""
    noisy = bandwidth.decimation_factor(ratio)
    if noisy > 1.0:
        # Noise above the spacing: a graph neighbourhood (~17 points) lies inside the noisy
        # slab and its PCA is mostly noise (1M-point sphere, sigma = 1.4 spacings: median
        # error 35 degrees, 62 % oriented outward). The plane needs a radius of several sigma:
        # PCA_NEIGHBOURS points of every `noisy`-th one reach that at the cost of 24 (median
        # 5.9 degrees, > 99.99 % outward). Noise, not a second sheet, dominates such a
        # neighbourhood, so the adaptive subset choice is off (it would pick noise-thin subsets).
        pca = estimate_normals(pts, _strided_knn(pts, max(1, int(round(noisy))), PCA_NEIGHBOURS), adaptive=False)
        g = prune_cross_edges(g, pts, pca)
        return pca, g, g
    # PCA over a neighbourhood that bridges two sheets is spoiled, so the normals are
    # estimated again over the pruned graph and the original graph pruned with them.
    tree = cKDTree(pts) if tree is None else tree
    nn = median_spacing(pts, tree, sample=bandwidth.NOISE_SAMPLE)
    two, sheet_n, gap = _sheets(pts, g, ratio, tree, nn)
    smallest = adaptive_min_size(ratio)
    pca = estimate_normals(pts, g, min_size=smallest)
    pca[two] = sheet_n
    for _ in range(PCA_PASSES - 1):
        pca = estimate_normals(pts, prune_cross_edges(g, pts, pca, gap=gap), min_size=smallest)
        pca[two] = sheet_n
    sharp = pca
    if CREASE_NORMALS:
        sigma = max(CREASE_SIGMA_NOISE * ratio, CREASE_SIGMA_MIN) * nn
        sharp, changed = crease_normals(pts, pca, g, sigma, tree=tree)
        sheet = np.ones(two.size, dtype=bool)
        redone = np.flatnonzero(np.isin(two, changed))
        if redone.size:
            sheet[redone] = ~_own_face(pts, two[redone], sharp, sheet_n[redone], CREASE_FACE_TOL * sigma, tree)
        sharp[two[sheet]] = sheet_n[sheet]
    # The fit's graph loses every edge across a thin wall; the orientation keeps the oblique
    # ones the angle rules leave: they are its evidence that the two faces face opposite ways
    # (`orientation._propagate_signs`), and without them a wall one spacing thick is joined
    # only around its rim, too sharp a turn to follow (half the normals came out inward).
    g_fit = prune_cross_edges(g, pts, pca, gap=gap)
    g_orient = prune_cross_edges(g, pts, pca) if (gap > 0).any() else g_fit
    return sharp, g_fit, _with_bends(g, g_orient, pts, pca)


def _own_face(pts: np.ndarray, idx: np.ndarray, normals: np.ndarray, sheet_n: np.ndarray, tol: float,
              tree: cKDTree) -> np.ndarray:
    """(len(idx),) bool: the crease normal of point idx[r] (normals[idx[r]]) is its face's, not
    the two-sheet normal sheet_n[r]: at least as many of its CREASE_NEIGHBOURS nearest lie within
    `tol` of the plane through it along that normal, their own normal's line within
    acos(CREASE_FACE_COS) of it, as do for sheet_n's plane (`crease_normals` already found its
    plane to hold more inliers than sheet_n's: a tie keeps it).

    `_sheets` models two close sheets as parallel (a thin wall), and near the tip of an acute
    wedge (the 37 degree rims of cube_minus_sphere) it gives the points of the wedge's other face
    the first face's line; `normals.crease_normals` finds their own face there (the tangent plane
    of the cavity's points, its inliers facing the same way). At the rim of a plate one spacing
    thick the crease normal is a bevel across the rim whose inliers face along the plate's
    faces: there the sheets' normal stays."""
    _, nb_ = tree.query(pts[idx], k=min(CREASE_NEIGHBOURS + 1, pts.shape[0]), workers=-1)
    nb_ = nb_.reshape(idx.size, -1)[:, 1:]  # the point itself comes first
    d = pts[nb_] - pts[idx][:, None, :]
    nj = normals[nb_]

    def count(n):
        on = np.abs(np.einsum("rkj,rj->rk", d, n)) < tol
        agree = np.abs(np.einsum("rkj,rj->rk", nj, n)) > CREASE_FACE_COS
        return np.count_nonzero(on & agree, axis=1)

    return count(normals[idx]) >= count(sheet_n)


def _with_bends(g, g_orient, pts: np.ndarray, pca: np.ndarray):
    """`g_orient` plus the edges of `g` the pruning dropped that cross a sharp bend: both ends
    clearly off the other's tangent plane (`orientation.bend_gap`) and their normals' lines
    more than acos(BEND_PARALLEL) apart.

    At an acute crease (the 37 degree rims where a cube's faces meet a spherical cavity) these
    steep edges are the evidence that relates the two faces (`orientation._propagate_signs`:
    an edge that leaves both tangent planes says the ends face consistently when it leaves them
    on opposite sides); without them the cavity wall joined the faces the wrong way round (64 %
    of the normals of `cube_minus_sphere` outward, 95 % with them). Steep edges between two
    parallel sheets (a thin wall) stay out: with them a shell one spacing thick came out half
    inward (F 0.60).
    """
    up = sp.triu(g, k=1).tocoo()
    i, j = up.row.astype(np.int64), up.col.astype(np.int64)
    if i.size == 0:
        return g_orient
    dropped = np.asarray(g_orient[i, j]).ravel() == 0
    if not dropped.any():
        return g_orient
    ln2, nn, di, dj = _edge_terms(pts, pca, i, j)
    kept = ~dropped
    gap = bend_gap(np.abs(di[kept]), np.sqrt(ln2[kept])) if kept.any() else 0.0
    add = dropped & (np.minimum(np.abs(di), np.abs(dj)) > gap) & (np.abs(nn) < BEND_PARALLEL)
    if not add.any():
        return g_orient
    extra = sp.coo_matrix((up.data[add], (i[add], j[add])), shape=g.shape)
    return (g_orient + extra + extra.T).tocsr()


def _sheets(pts: np.ndarray, g, ratio: float, tree: cKDTree, nn: float):
    """The points whose neighbourhood is two close sheets clearly apart (more than
    SHEET_GAP_SIGMAS x their RMS and half the spacing; indices), the sheets' own unit normals
    there (`bandwidth.sheet_planes`), and (N,) the distance between the sheets (0 elsewhere):
    `graphs.prune_cross_edges` cuts the edges that jump it.

    A wall about one spacing thick puts both faces into one graph neighbourhood: its PCA
    normal was off by more than 30 degrees at a quarter of the points of a plate one spacing
    thick, the pruning then kept 28 % of the edges across the wall (18 % of all edges with
    noise of 0.1 spacing), and the orientation gave both faces the same side (one sheet).
    Only points whose whole graph neighbourhood's plane residual (the adaptive PCA picks a
    subset that hides the second sheet) is over SHEET_CHECK x the cloud's noise (at least
    PER_POINT_MIN_RATIO: curvature is not noise) are checked: 33 neighbours each. `nn`: the
    median nearest-neighbour distance (`meshclean.median_spacing`).
    """
    n = pts.shape[0]
    level = bandwidth.SHEET_CHECK * max(ratio, bandwidth.PER_POINT_MIN_RATIO) * nn
    check = np.flatnonzero(np.sqrt(local_pca(pts, g, adaptive=False).eigenvalues[:, 0]) > level)
    gap = np.zeros(n)
    if not check.size:
        return check, np.empty((0, 3)), gap
    rms, nrm, dist = bandwidth.sheet_planes(pts, check, tree=tree)
    apart = (dist > SHEET_GAP_SIGMAS * rms) & (dist > 0.5 * nn)
    gap[check[apart]] = dist[apart]
    return check[apart], nrm[apart], gap


def _drop_small_components(cloud: PointCloud, pca: np.ndarray, g, *, n_total: int | None = None, keep=None):
    """Step 2b: the cloud, normals and graph without graph components of fewer than
    max(SMALL_COMPONENT_POINTS, SMALL_COMPONENT_SHARE x N) points (N: `n_total`, default the
    cloud's), keeping every component that holds a `keep` point; and the indices kept."""
    n = cloud.points.shape[0]
    ncomp, labels = connected_components(g, directed=False)
    if ncomp > 1:
        sizes = np.bincount(labels)
        small = sizes[labels] < max(SMALL_COMPONENT_POINTS, int(SMALL_COMPONENT_SHARE * (n if n_total is None
                                                                                         else n_total)))
        if keep is not None and keep.any():
            held = np.zeros(ncomp, dtype=bool)
            held[labels[keep]] = True
            small &= ~held[labels]
        if small.any() and not small.all():
            idx = np.flatnonzero(~small)
            return cloud.subset(idx), pca[idx], g[idx][:, idx], idx
    return cloud, pca, g, np.arange(n)


def _strided_knn(points: np.ndarray, stride: int, k: int):
    """(N, N) CSR: row i holds the k nearest of every `stride`-th point (a PCA neighbourhood
    `normals.local_pca` takes as a graph; not symmetric, never used as a proximity graph)."""
    import scipy.sparse as sp

    n = points.shape[0]
    sub = np.arange(0, n, stride)
    k = min(k, sub.size)
    _, nb_ = cKDTree(points[sub]).query(points, k=k, workers=-1)
    cols = sub[nb_.reshape(n, k)].ravel()
    return sp.csr_matrix((np.ones(cols.size), cols, np.arange(0, cols.size + 1, k)), shape=(n, n))


def fit_surface(cloud: PointCloud, graph, params: ReconstructionParams | None = None, *, support_points=None,
                weights=None, domain: float = 1.0, stats: dict | None = None, progress=None,
                tree: cKDTree | None = None, support_median: float | None = None) -> MLSField:
    """Step 4 of `build_surface` alone: the MLS surface of oriented points over a given graph.

    Parameters
    ----------
    cloud : PointCloud
        Points with oriented normals (normalised here).
    graph : (N, N) scipy.sparse matrix
        Symmetric proximity graph, data = edge lengths, used as given (no pruning).
    params : ReconstructionParams, optional
        `kernel`, `distance`, `bandwidth` (in the cloud's units), `support_points`.
    support_points : int or (N,) int, optional
        Points in each automatic support (default ``params.support_points``); >= 4.
    weights : float or (N,) float, optional
        Positive point masses multiplying the kernel weights (a point that is the mean of m
        raw samples counts m times, see `reconstruction.decimate`); None: all 1.
    domain : float, default 1.0
        The field exists where the nearest point is within `domain` x its support radius.
    stats : dict, optional
        Kept as ``field.stats``.
    progress : callable(fraction), optional
        Called as the neighbour lists are built.
    tree : scipy.spatial.cKDTree, optional
        A KD-tree already built on the cloud's points (the field keeps it).
    support_median : float, optional
        The whole cloud's median support radius when `cloud` is a piece of it (the radii's
        cap, `bandwidth.support_radii`).

    Raises
    ------
    ValueError
        For normals missing or of the wrong shape, bad counts or weights.
    TooFewPointsError
        Fewer than MIN_SURFACE_POINTS points.
    """
    params = ReconstructionParams() if params is None else params
    pts = cloud.points
    n = pts.shape[0]
    if n < MIN_SURFACE_POINTS:
        raise TooFewPointsError(f"an MLS surface needs at least {MIN_SURFACE_POINTS} points, got {n}")
    if cloud.normals is None:
        raise ValueError("fit_surface needs oriented normals (build_surface estimates them)")
    support_points = _as_counts(params.support_points if support_points is None else support_points, n)
    nrm = np.linalg.norm(cloud.normals, axis=1, keepdims=True)
    nrm[nrm == 0] = 1.0
    cloud = cloud.replace(normals=np.ascontiguousarray(cloud.normals / nrm))
    if weights is None:
        masses = np.ones(n)
    else:
        masses = np.ascontiguousarray(np.broadcast_to(np.asarray(weights, dtype=np.float64), (n,)))
        if not (np.isfinite(masses).all() and (masses > 0).all()):
            raise ValueError("weights must be finite and positive, one per point")
    g = graph.tocsr()
    tree = cKDTree(pts) if tree is None else tree
    support = SUPPORT[params.kernel]
    geodesic = params.distance == "geodesic"
    if params.auto_bandwidth:
        radius, lists = bandwidth.support_radii(g, support_points, geodesic=geodesic, tree=tree, points=pts,
                                                progress=progress, median=support_median)
        h = radius / support
    else:
        h = np.full(n, float(params.bandwidth))
        radius = h * support
        lists = None
    if geodesic:
        # Lists to LIST_MARGIN x the radius (auto: the first pass already holds them).
        if lists is None:
            lists = geodesic_neighbourhoods(g, radius=radius, margin=LIST_MARGIN, progress=progress)
        list_radius = LIST_MARGIN * lists.h
        lists = lists._replace(h=radius)
    else:
        list_radius = 2.0 * LIST_MARGIN * radius
        lists = euclidean_neighbourhoods(pts, list_radius, tree=tree)._replace(h=radius)
    return MLSField(cloud, graph=g, lists=lists, h=h, list_radius=list_radius, masses=masses, params=params,
                    tree=tree, domain=domain, stats=stats)


def _as_counts(support_points, n: int):
    """An int >= 4, or (n,) such ints as int64."""
    if np.ndim(support_points) == 0:
        if isinstance(support_points, bool) or not isinstance(support_points, (int, np.integer)) \
                or support_points < 4:
            raise ValueError(f"support_points must be an integer >= 4, got {support_points!r}")
        return int(support_points)
    sp_ = np.asarray(support_points)
    if sp_.shape != (n,) or not np.issubdtype(sp_.dtype, np.integer) or sp_.min(initial=4) < 4:
        raise ValueError(f"support_points must be an integer >= 4 or ({n},) such integers")
    return sp_.astype(np.int64)
