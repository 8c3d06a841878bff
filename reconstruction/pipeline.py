"""One reconstruction: preprocess a cloud, build the geodesic MLS surface, mesh it; stages timed."""
from __future__ import annotations

import time
from dataclasses import dataclass, field as dc_field
from typing import Callable, NamedTuple

import numba as nb
import numpy as np
import trimesh
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from ._validate import choice, positive
from .cloud import PointCloud
from .decimate import average_cells, decimation_factor
from .errors import DegenerateCloudError, EmptySurfaceError, TooFewPointsError
from .fields.base import Field
from .support import MIN_SUPPORT_POINTS, curvature_support_points
from .mls import AUTO_SUPPORT_POINTS, DISTANCES, GRAPHS, KERNELS, MLSField
from .normals import _eig3, _eig3_many

__all__ = ["reconstruct", "build_field", "preprocess", "Reconstruction", "Canonical", "PARAMETERS",
           "auto_resolution", "STAGES"]

#: Parameters a client may set, their allowed values or ranges (the service publishes this).
PARAMETERS = {
    "graph": {"type": "choice", "values": list(GRAPHS), "default": "ksig"},
    "k": {"type": "int", "min": 1, "max": 64, "default": None,
          "help": "graph parameter (k-SIG / kNN); default 4 for ksig, 8 for knn"},
    "kernel": {"type": "choice", "values": list(KERNELS), "default": "wendland"},
    "bandwidth": {"type": "auto|float", "min_exclusive": 0.0, "default": "auto",
                  "help": "kernel bandwidth in the cloud's units, or 'auto' (per point, from density)"},
    "distance": {"type": "choice", "values": list(DISTANCES), "default": "geodesic"},
    "resolution": {"type": "auto|int", "min": 16, "max": 1024, "default": "auto",
                   "help": "marching-cubes cells along the longest side; 'auto' from the point spacing"},
    "outlier_filter": {"type": "bool", "default": True},
    "noise_decimation": {"type": "bool", "default": True,
                         "help": "average a scan denser than its noise before fitting (auto bandwidth only)"},
}

STAGES = ("preprocess", "graph", "normals", "neighbourhoods", "polygonize", "postprocess")

Progress = Callable[[str, float], None]


class Canonical(NamedTuple):
    """A cloud in the canonical frame (unit box centred at 0) and the map back: x = p * scale + center."""

    cloud: PointCloud
    center: np.ndarray
    scale: float
    kept: np.ndarray  # indices into the input cloud of the points kept


@dataclass
class Reconstruction:
    """Result of `reconstruct`: the mesh in input units, stats, seconds per stage, and the surface."""

    mesh: trimesh.Trimesh
    stats: dict
    timings: dict
    field: MLSField | None = None
    canonical: Canonical | None = dc_field(default=None, repr=False)


def _local_outliers(points: np.ndarray, *, k: int = 8, ratio: float = 3.0, global_ratio: float = 5.0,
                    k_plane: int = 16, plane_sigmas: float = 3.0) -> np.ndarray:
    """Mask of isolated points, by two tests, each applied twice (a pair of outliers close
    together goes too):

    - spacing: the k-th neighbour distance exceeds `ratio` x the median of the neighbours'
      k-th neighbour distances. Surface samples have neighbours of the same spacing (ratio ~ 1
      even where the density varies smoothly); a point off in space reaches surface points
      whose spacing is far smaller than its own reach. Also when it exceeds `global_ratio` x
      the median over the cloud: scattered outliers are each other's neighbours and pass the
      local test; a density that varies 10-fold changes the spacing only ~3-fold.
    - plane: the distance to the plane fitted to its `k_plane` nearest neighbours (itself
      excluded) exceeds `plane_sigmas` x max(the neighbours' RMS distance to that plane, a
      quarter of the local spacing). A sample with noise sigma sits ~sigma from its
      neighbours' plane; a stray point hovering a few spacings above the surface does not.

    The second pass re-queries only the points that had a removed point among their
    neighbours: every other point keeps the same neighbours, so its spacing and plane fit are
    unchanged (the medians are taken again for all). Same result as two full passes, a
    quarter of the time at 1M points.
    """
    n = points.shape[0]
    keep = np.ones(n, dtype=bool)
    nbg = dist_nb = None
    res = np.zeros(n)
    off = np.zeros(n)
    affected = None
    for _ in range(2):
        idx = np.flatnonzero(keep)
        if idx.size <= k + 1:
            break
        kk = min(max(k, k_plane) + 1, idx.size)
        tree = cKDTree(points[idx])
        if nbg is None or nbg.shape[1] != kk:
            rows = idx
            dd, nl = tree.query(points[idx], k=kk, workers=-1)
            nbg = np.zeros((n, kk), dtype=np.int64)
            dist_nb = np.zeros((n, kk))
        else:
            rows = idx[affected[idx]]
            dd, nl = tree.query(points[rows], k=kk, workers=-1) if rows.size else (None, None)
        if rows.size:
            nbg[rows] = idx[nl]
            dist_nb[rows] = dd
            _plane_offsets(points, nbg, rows, res, off)
        rk = dist_nb[:, k]
        local = np.zeros(n)
        _neighbour_medians(rk, nbg, idx, k, local)
        ri, li = rk[idx], local[idx]
        bad = (ri > ratio * np.maximum(li, 1e-300)) | (ri > global_ratio * np.median(ri))
        bad |= off[idx] > plane_sigmas * np.maximum(res[idx], 0.25 * li)
        if not bad.any():
            break
        gone = np.zeros(n, dtype=bool)
        gone[idx[bad]] = True
        keep[gone] = False
        affected = np.zeros(n, dtype=bool)
        affected[idx] = gone[nbg[idx]].any(axis=1)
    return ~keep


@nb.njit(cache=True, nogil=True, inline="always")
def _neighbour_plane(points, nbg, r, first):
    """Centroid, smallest covariance eigenvalue and its unit eigenvector of the points
    nbg[r, first:] (the plane fitted to a neighbourhood)."""
    m = nbg.shape[1] - first
    cx = cy = cz = 0.0
    for q in range(first, nbg.shape[1]):
        v = nbg[r, q]
        cx += points[v, 0]
        cy += points[v, 1]
        cz += points[v, 2]
    cx /= m
    cy /= m
    cz /= m
    a00 = a01 = a02 = a11 = a12 = a22 = 0.0
    for q in range(first, nbg.shape[1]):
        v = nbg[r, q]
        x = points[v, 0] - cx
        y = points[v, 1] - cy
        z = points[v, 2] - cz
        a00 += x * x
        a01 += x * y
        a02 += x * z
        a11 += y * y
        a12 += y * z
        a22 += z * z
    l0, _, _, nx, ny, nz = _eig3(a00 / m, a01 / m, a02 / m, a11 / m, a12 / m, a22 / m)
    return cx, cy, cz, l0, nx, ny, nz


@nb.njit(cache=True, nogil=True, parallel=True)
def _plane_offsets(points, nbg, rows, res, off):
    """For each r in rows: the plane through its neighbours nbg[r, 1:] (PCA); res[r] their RMS
    distance to it, off[r] the distance of point r to it."""
    for t in nb.prange(rows.shape[0]):
        r = rows[t]
        cx, cy, cz, l0, nx, ny, nz = _neighbour_plane(points, nbg, r, 1)
        res[r] = np.sqrt(max(l0, 0.0))
        off[r] = abs((points[r, 0] - cx) * nx + (points[r, 1] - cy) * ny + (points[r, 2] - cz) * nz)


@nb.njit(cache=True, nogil=True, parallel=True)
def _neighbour_medians(rk, nbg, rows, k, out):
    """out[r] = median of rk over the neighbours nbg[r, 1:k+1] (numpy's median: mean of the
    two middle values for even k), for r in rows."""
    nrows = rows.shape[0]
    nchunks = min(nrows, 64)
    per = (nrows + nchunks - 1) // max(nchunks, 1)
    for c in nb.prange(nchunks):
        buf = np.empty(k)
        for t in range(c * per, min((c + 1) * per, nrows)):
            r = rows[t]
            for q in range(k):  # insertion sort: k is small
                v = rk[nbg[r, q + 1]]
                w = q
                while w > 0 and buf[w - 1] > v:
                    buf[w] = buf[w - 1]
                    w -= 1
                buf[w] = v
            out[r] = buf[k // 2] if k % 2 == 1 else 0.5 * (buf[k // 2 - 1] + buf[k // 2])


def spatial_order(points: np.ndarray, *, bits: int = 10) -> np.ndarray:
    """Permutation sorting points along a Morton (Z-order) curve of a 2^bits grid.

    Points near in space get near indices, so the graph searches and the per-query fits
    touch memory that is already in cache: 3x faster neighbourhoods, 2x faster queries on
    100k points. Stable, hence deterministic.
    """
    lo = points.min(axis=0)
    ext = float((points.max(axis=0) - lo).max()) or 1.0
    q = np.minimum(((points - lo) / ext * (2 ** bits)).astype(np.uint64), 2 ** bits - 1)
    code = np.zeros(points.shape[0], dtype=np.uint64)
    for b in range(bits):
        for a in range(3):
            code |= ((q[:, a] >> np.uint64(b)) & np.uint64(1)) << np.uint64(3 * b + a)
    return np.argsort(code, kind="stable")


#: Points farther than this many median radii from the cloud's median are gross outliers
#: (a stray 1e300 among metre-scale points): dropped by the outlier filter, refused without it.
GROSS_OUTLIER_RADIUS = 1e6
#: A cloud whose second principal extent is below this fraction of its first lies on a line.
MIN_SURFACE_EXTENT = 1e-6


def _robust_frame(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The points centred on their median and scaled by their median distance to it, and the
    mask of gross outliers (farther than GROSS_OUTLIER_RADIUS, or not representable there).

    Any finite float64 cloud comes out of order 1, so the outlier filter's squared distances
    cannot overflow (one point at 1e300: inf distances, an IndexError in the KD-tree query)
    or underflow (a cloud scaled by 1e-300 read as one point)."""
    center = np.median(points, axis=0)
    with np.errstate(over="ignore", invalid="ignore"):
        d = np.hypot(np.hypot(points[:, 0] - center[0], points[:, 1] - center[1]), points[:, 2] - center[2])
        scale = float(np.median(d))
        if not scale > 0:  # over half the points share the median: take the largest finite reach
            finite = d[np.isfinite(d)]
            scale = float(finite.max()) if finite.size and finite.max() > 0 else 1.0
        work = (points - center) / scale
        gross = ~np.isfinite(work).all(axis=1) | ~(d / scale <= GROSS_OUTLIER_RADIUS)
    return np.where(gross[:, None], 0.0, work), gross


def _check_spans_a_surface(points: np.ndarray) -> None:
    """Raise DegenerateCloudError if `points` (canonical frame) lie on a line: a line has no
    surface to fit (1,000 colinear points gave a 'succeeded' mesh of 5,000 triangles). A plane
    is a surface and passes."""
    q = points - points.mean(axis=0)
    ext = np.sqrt(np.maximum(np.linalg.eigvalsh(q.T @ q / max(len(q), 1)), 0.0))[::-1]
    if ext[1] < MIN_SURFACE_EXTENT * ext[0]:
        raise DegenerateCloudError(f"the points span no surface: they lie on a line (principal extents "
                                   f"{ext[0]:.3g}, {ext[1]:.3g}, {ext[2]:.3g} in the unit box)")


def preprocess(cloud: PointCloud, *, outlier_filter: bool = True) -> Canonical:
    """Merge exact duplicates, drop isolated outliers (optional) and scale into the unit box.

    Deterministic: the first occurrence of a duplicate is kept; the points kept are put in
    spatial (Morton) order for locality (`Canonical.kept` maps them to the input).
    """
    pts = cloud.points
    _, first = np.unique(pts, axis=0, return_index=True)
    kept = np.sort(first)
    work, gross = _robust_frame(pts[kept])
    if gross.any():
        if not outlier_filter:
            i = int(kept[np.flatnonzero(gross)[0]])
            raise DegenerateCloudError(
                f"{int(gross.sum())} of the points lie more than {GROSS_OUTLIER_RADIUS:g} times the cloud's median "
                f"radius from its median (point {i} at {pts[i].tolist()}); remove them or turn the outlier "
                f"filter on")
        kept, work = kept[~gross], work[~gross]
    if outlier_filter and kept.size > 20:
        # In Morton order the filter's KD-tree queries run 4x faster (cache locality). The
        # filter is scale-free (ratios of distances); it runs in the robust frame, where
        # squared distances neither overflow nor underflow.
        order = spatial_order(work)
        out = _local_outliers(work[order])
        kept = np.sort(kept[order][~out])
    if kept.size < 10:
        raise TooFewPointsError(f"a reconstruction needs at least 10 distinct points, got {kept.size}")
    kept = kept[spatial_order(pts[kept])]
    sub = cloud.subset(kept)
    lo, hi = sub.points.min(axis=0), sub.points.max(axis=0)
    center = 0.5 * (lo + hi)
    scale = float((hi - lo).max())
    if scale <= 0:
        raise TooFewPointsError("all points coincide; no surface can be fitted")
    canon_pts = (sub.points - center) / scale
    _check_spans_a_surface(canon_pts)
    vp = None if sub.viewpoints is None else (sub.viewpoints - center) / scale
    canon = PointCloud(canon_pts, sub.normals, sub.colors, vp, dict(cloud.meta))
    return Canonical(canon, center, scale, kept)


def auto_resolution(points: np.ndarray, *, max_resolution: int = 512, min_resolution: int = 32,
                    tree: cKDTree | None = None) -> int:
    """Cells along the longest side so that a voxel is about the median point spacing
    (`tree`: a KD-tree already built on `points`)."""
    tree = tree if tree is not None else cKDTree(points)
    sample = points if points.shape[0] <= 50_000 else points[:: points.shape[0] // 50_000]
    d, _ = tree.query(sample, k=2, workers=-1)
    spacing = float(np.median(d[:, 1]))
    extent = float((points.max(axis=0) - points.min(axis=0)).max())
    if spacing <= 0:
        return min_resolution
    return int(np.clip(np.ceil(extent / spacing), min_resolution, max_resolution))


#: Noise (RMS off the local plane) per nearest-neighbour distance up to which the automatic
#: support keeps AUTO_SUPPORT_POINTS points; beyond, the count grows with the square of the
#: ratio (a plane fit's error falls as 1/sqrt(points)), up to MAX_SUPPORT_POINTS.
NOISE_RATIO_REF = 0.3
MAX_SUPPORT_POINTS = 120


def noise_ratio(points: np.ndarray, *, k: int = 12, sample: int = 20_000) -> float:
    """Median RMS distance of a point's k-neighbourhood to its own best-fit plane, over the
    median nearest-neighbour distance (a subsample of at most `sample` points)."""
    n = points.shape[0]
    k = min(k, n - 1)
    pick = points if n <= sample else points[:: max(1, n // sample)]
    d, nb = cKDTree(points).query(pick, k=k + 1, workers=-1)
    q = points[nb] - points[nb].mean(axis=1, keepdims=True)
    lam0 = _eig3_many(np.einsum("nki,nkj->nij", q, q) / (k + 1))[0][:, 0]
    nn = float(np.median(d[:, 1]))
    return float(np.median(np.sqrt(np.maximum(lam0, 0.0)))) / nn if nn > 0 else 0.0


def support_points_for_noise(ratio):
    """Points in the automatic kernel support for the given `noise_ratio` (a number, or an
    array of per-point ratios: an array of counts)."""
    scale = np.maximum(1.0, (np.asarray(ratio, dtype=np.float64) / NOISE_RATIO_REF) ** 2)
    n = np.minimum(MAX_SUPPORT_POINTS, np.round(AUTO_SUPPORT_POINTS * scale)).astype(np.int64)
    return int(n) if n.ndim == 0 else n


def local_noise_ratio(points: np.ndarray, *, k: int = 12) -> np.ndarray:
    """`noise_ratio` per point: the RMS distance of its k-neighbourhood to its best-fit plane
    over the median nearest-neighbour distance in that neighbourhood, then the median of
    that over the neighbourhood (one estimate from 13 points is too noisy to use alone)."""
    n = points.shape[0]
    k = min(k, n - 1)
    d, nb_ = cKDTree(points).query(points, k=k + 1, workers=-1)
    nb_ = np.ascontiguousarray(nb_.reshape(n, k + 1), dtype=np.int64)
    rows = np.arange(n, dtype=np.int64)
    sigma = np.empty(n)
    _plane_rms(points, nb_, sigma)
    spacing = np.zeros(n)
    _neighbour_medians(np.ascontiguousarray(d[:, 1]), nb_, rows, k, spacing)
    r = sigma / np.maximum(spacing, 1e-300)
    out = np.zeros(n)
    _neighbour_medians(r, nb_, rows, k, out)
    return out


@nb.njit(cache=True, nogil=True, parallel=True)
def _plane_rms(points, nbg, out):
    """out[r]: RMS distance of the points nbg[r, :] to their best-fit plane."""
    for r in nb.prange(nbg.shape[0]):
        out[r] = np.sqrt(max(_neighbour_plane(points, nbg, r, 0)[3], 0.0))


#: The support count follows each point's local noise (False: the cloud's median noise);
#: `benchmarks/bench_noise.py`: on a sphere noisy on one side only, per point halves the
#: error there (0.0042 -> 0.0027 truth-to-mesh) and lowers it on the clean side too.
PER_POINT_NOISE = True
#: ... in clouds whose median noise ratio reaches this: in a clean scan the plane residual of
#: a neighbourhood on a crease or a thin edge is shape, not noise, and a wider support there
#: rounded the CSG cube (Chamfer 0.0025 -> 0.0032) and the plate's rim (0.00038 -> 0.00059).
PER_POINT_MIN_RATIO = 0.15
#: Fewer points where the surface is curved for its sampling (`support.curvature_support_points`:
#: the count n* that balances the planar fit's curvature bias against its noise; the support
#: takes min(noise count, max(MIN_SUPPORT_POINTS, n*))). On the non-uniform ellipsoid (sparse
#: tip of mean curvature 3) Chamfer 0.00088 -> 0.00074; the noisy clouds are unchanged within
#: 2 % (`benchmarks/bench_bandwidth.py`).
CURVATURE_SUPPORT = True

#: Smaller clouds are never decimated: they are fast anyway, and a few hundred means would
#: leave too few points for the graph and the fits.
DECIMATE_MIN_POINTS = 2000

#: Neighbours of the PCA normals of a noisy cloud (from a strided subsample, see `_build`).
PCA_NEIGHBOURS = 24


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


def _check_params(graph, k, kernel, bandwidth, distance, resolution, max_resolution):
    choice(graph, name="graph", allowed=GRAPHS)
    choice(kernel, name="kernel", allowed=KERNELS)
    choice(distance, name="distance", allowed=DISTANCES)
    if k is not None and (isinstance(k, bool) or not isinstance(k, (int, np.integer)) or not 1 <= k <= 64):
        raise ValueError(f"k must be an integer in [1, 64] or None, got {k!r}")
    if not (isinstance(bandwidth, str) and bandwidth == "auto"):
        if isinstance(bandwidth, str):
            raise ValueError(f"bandwidth must be 'auto' or a positive number, got {bandwidth!r}")
        positive(bandwidth, name="bandwidth")
    if not (isinstance(resolution, str) and resolution == "auto"):
        if isinstance(resolution, bool) or not isinstance(resolution, (int, np.integer)) \
                or not 16 <= resolution <= max_resolution:
            raise ValueError(f"resolution must be 'auto' or an integer in [16, {max_resolution}], got {resolution!r}")


def _build(canon: Canonical, *, graph, k, kernel, bandwidth, distance, report, timings, stats,
           noise_decimation=True):
    from . import graphs as _graphs
    from . import normals as _normals
    from .mls import prune_cross_edges

    cloud = canon.cloud
    pts = cloud.points
    t0 = time.perf_counter()
    report("graph", 0.0)
    kk = k if k is not None else {"ksig": 4, "knn": 8, "delaunay": None}[graph]
    g = _graphs.proximity_graph(pts, kind=graph, **({} if kk is None else {"k": kk}))
    timings["graph"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    report("normals", 0.0)
    ratio = noise_ratio(pts)
    stats["noise_ratio"] = ratio
    noisy = decimation_factor(ratio, NOISE_RATIO_REF)
    if noisy > 1.0:
        # Noise above the spacing: a graph neighbourhood (~17 points) lies inside the noisy
        # slab and its PCA is mostly noise (1M-point sphere, sigma = 1.4 spacings: median
        # error 35 degrees, 62 % oriented outward). The plane needs a radius of several sigma:
        # PCA_NEIGHBOURS points of every `noisy`-th one reach that at the cost of 24 (median
        # 5.9 degrees, > 99.99 % outward). Noise, not a second sheet, dominates such a
        # neighbourhood, so the adaptive subset choice is off (it would pick noise-thin subsets).
        pca = _normals.estimate_normals(pts, _strided_knn(pts, max(1, int(round(noisy))), PCA_NEIGHBOURS),
                                        adaptive=False)
        g = prune_cross_edges(g, pts, pca)
    else:
        # Two passes: PCA over a neighbourhood that bridges two sheets is spoiled, so the normals
        # are estimated again over the pruned graph and the original graph pruned with them.
        pca = _normals.estimate_normals(pts, g)
        pruned = prune_cross_edges(g, pts, pca)
        pca = _normals.estimate_normals(pts, pruned)
        g = prune_cross_edges(g, pts, pca)
    # Drop tiny graph components: clumps of outliers that survived the spacing test.
    ncomp, labels = connected_components(g, directed=False)
    if ncomp > 1:
        sizes = np.bincount(labels)
        small = sizes[labels] < max(10, int(0.002 * pts.shape[0]))
        if small.any() and not small.all():
            keep = ~small
            stats["points_dropped_components"] = int(small.sum())
            idx = np.flatnonzero(keep)
            g = g[idx][:, idx]
            pca = pca[idx]
            cloud = cloud.subset(idx)
            pts = cloud.points
    normals = cloud.normals
    if normals is None:
        normals = _normals.orient_normals(pts, pca, graph=g, viewpoints=cloud.viewpoints)
    timings["normals"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    report("neighbourhoods", 0.0)
    bw = bandwidth if isinstance(bandwidth, str) else float(bandwidth) / canon.scale
    n_support = AUTO_SUPPORT_POINTS
    masses = None
    if bw == "auto":
        if stats.get("points_dropped_components"):
            ratio = noise_ratio(pts)
        per_point = PER_POINT_NOISE and ratio >= PER_POINT_MIN_RATIO
        n_support = support_points_for_noise(local_noise_ratio(pts)) if per_point \
            else support_points_for_noise(ratio)
        factor = decimation_factor(ratio, NOISE_RATIO_REF) if noise_decimation else 1.0
        dec = average_cells(cloud, normals, factor) if factor > 1.0 and len(cloud) >= DECIMATE_MIN_POINTS else None
        if dec is not None and dec.cell > 0.0:  # cell 0: nothing left to average, points kept
            # A cloud denser than its noise: average it in groups (see `decimate`), then the
            # graph again over the means. The support keeps the raw points' statistics: as many
            # means as make n_support raw points (masses weigh each mean by its group size).
            n_raw = len(cloud)
            cloud = dec.cloud
            pts, normals = cloud.points, cloud.normals
            g = _graphs.proximity_graph(pts, kind=graph, **({} if kk is None else {"k": kk}))
            g = prune_cross_edges(g, pts, normals)
            ok = dec.group >= 0  # a few points with no column facing their way are dropped
            masses = np.bincount(dec.group[ok], minlength=len(cloud)).astype(np.float64)
            achieved = float(ok.sum()) / len(cloud)
            if np.ndim(n_support):  # per mean: its group's mean count
                n_support = np.bincount(dec.group[ok], weights=n_support[ok], minlength=len(cloud)) / masses
            n_support = np.maximum(AUTO_SUPPORT_POINTS, np.round(np.asarray(n_support) / achieved)).astype(np.int64)
            if n_support.ndim == 0:
                n_support = int(n_support)
            stats.update(decimation_factor=round(achieved, 3), decimation_cell=dec.cell * canon.scale,
                         points_decimated=int(len(cloud)), points_dropped_decimation=int(n_raw - ok.sum()))
        if CURVATURE_SUPPORT:  # over the points the field is built on (the means, if any)
            nstar = curvature_support_points(pts, normals, kernel=kernel)
            n_support = np.minimum(n_support, np.maximum(MIN_SUPPORT_POINTS, np.round(np.minimum(nstar, 1e6))))
            n_support = n_support.astype(np.int64)
            stats["support_points_curvature_limited"] = int(np.count_nonzero(nstar < n_support + 0.5))
        stats["support_points"] = int(np.median(n_support))
    fieldobj = MLSField(cloud, graph=graph, k=kk, kernel=kernel, bandwidth=bw, distance=distance,
                        normals=normals, graph_matrix=g, prune=False, support_points=n_support,
                        weights=masses)
    timings["neighbourhoods"] = time.perf_counter() - t0
    stats["points_used"] = int(pts.shape[0])
    stats["graph_edges"] = int(g.nnz // 2)
    stats["median_bandwidth"] = float(np.median(fieldobj.h) * canon.scale)
    return fieldobj


def build_field(cloud: PointCloud, *, graph: str = "ksig", k: int | None = None, kernel: str = "wendland",
                bandwidth="auto", distance: str = "geodesic", outlier_filter: bool = True,
                noise_decimation: bool = True, **_ignored) -> Field:
    """The MLS surface of `cloud` as a Field in the cloud's own units (for rendering).

    The MLS field lives in the canonical unit box; it is returned wrapped in an `Instance`
    that maps it back (x = p * scale + center). Other keyword arguments (e.g. `resolution`)
    are accepted and ignored, so a job's stored parameters can be passed as they are.
    """
    _check_params(graph, k, kernel, bandwidth, distance, "auto", 1024)
    canon = preprocess(cloud, outlier_filter=outlier_filter)
    f = _build(canon, graph=graph, k=k, kernel=kernel, bandwidth=bandwidth, distance=distance,
               report=lambda *a: None, timings={}, stats={}, noise_decimation=noise_decimation)
    from .fields.instance import Instance

    m = np.eye(4)
    m[:3, :3] *= canon.scale
    m[:3, 3] = canon.center
    return Instance(f, m)



def reconstruct(cloud: PointCloud, *, graph: str = "ksig", k: int | None = None, kernel: str = "wendland",
                bandwidth="auto", distance: str = "geodesic", resolution="auto", max_resolution: int = 512,
                outlier_filter: bool = True, noise_decimation: bool = True, min_fragment: float = 0.01,
                workers: int | None = None, progress: Progress | None = None) -> Reconstruction:
    """Reconstruct a triangle mesh from a point cloud.

    Parameters
    ----------
    cloud : PointCloud
        Raw scan; normals optional (estimated and oriented over the graph when absent).
    graph : {"ksig", "delaunay", "knn"}, default "ksig"
    k : int or None, default None (4 for ksig, 8 for knn)
    kernel : {"wendland", "gauss", "cubic", "tricube"}, default "wendland"
    bandwidth : "auto" or float, default "auto"
        Kernel bandwidth in the cloud's units. "auto": per point, the support reaches the
        n_i-th nearest point along the graph, n_i = `support_points_for_noise` of the point's
        own `local_noise_ratio` (30 where the scan is clean, up to 120 raw points where it is
        noisy; see `MLSField` Notes).
    distance : {"geodesic", "euclidean"}, default "geodesic"
    resolution : "auto" or int, default "auto"
        Marching-cubes cells along the longest side; "auto" makes a voxel about the
        median point spacing, capped by `max_resolution`.
    max_resolution : int, default 512
    outlier_filter : bool, default True
        Drop isolated points (see `preprocess`) and tiny graph components.
    noise_decimation : bool, default True
        With the automatic bandwidth, a cloud whose noise exceeds 0.3 x its spacing by more
        than sqrt(1.5) is averaged in groups of (ratio / 0.3)^2 points (at most 8), split by
        orientation so that close sheets never mix (`reconstruction.decimate`): the same fit
        at a fraction of the cost. False fits every point.
    min_fragment : float, default 0.01
        Mesh components with fewer than this fraction of the faces are removed (0 keeps all).
    progress : callable(stage: str, fraction: float) or None
        Called at the start of each stage (fraction 0) and at its end (1).

    Returns
    -------
    Reconstruction
        mesh in the input's units and position (outward winding, vertex normals from the
        field, colours from the nearest points when the cloud has colours), stats,
        timings (seconds per stage, and "total").

    Raises
    ------
    ValueError
        For a bad parameter (the message names it).
    TooFewPointsError, EmptySurfaceError
        When no surface can be fitted or meshed.
    """
    _check_params(graph, k, kernel, bandwidth, distance, resolution, max_resolution)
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
    canon = preprocess(cloud, outlier_filter=outlier_filter)
    stats["points_after_preprocess"] = int(len(canon.cloud))
    timings["preprocess"] = time.perf_counter() - t0

    fieldobj = _build(canon, graph=graph, k=k, kernel=kernel, bandwidth=bandwidth, distance=distance,
                      report=report, timings=timings, stats=stats, noise_decimation=noise_decimation)

    t0 = time.perf_counter()
    report("polygonize", 0.0)
    from .polygonize import marching_cubes

    res = auto_resolution(fieldobj.points, max_resolution=max_resolution, tree=fieldobj.tree) \
        if resolution == "auto" else int(resolution)
    stats["resolution"] = res
    mesh = marching_cubes(fieldobj, resolution=res, band=surface_band(fieldobj, res), workers=workers)
    timings["polygonize"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    report("postprocess", 0.0)
    if len(mesh.faces) == 0:
        raise EmptySurfaceError("the MLS surface has no zero crossing on the grid; "
                                "try a larger bandwidth or a finer resolution")
    mesh, stats["faces_dropped_discontinuous"] = _drop_discontinuities(mesh, fieldobj)
    if min_fragment > 0:
        mesh = _drop_fragments(mesh, min_fragment)
    if len(mesh.faces) == 0:
        raise EmptySurfaceError("no consistent surface: every meshed cell lies on a jump of the field; "
                                "try a smaller bandwidth")
    verts_c = np.asarray(mesh.vertices)
    vn = np.asarray(mesh.vertex_normals)  # the field's normal at each vertex (direction is scale-free)
    colors = None
    if fieldobj.cloud.colors is not None:
        _, nn = fieldobj.tree.query(verts_c, k=1, workers=-1)
        colors = np.concatenate([fieldobj.cloud.colors[nn], np.full((len(verts_c), 1), 255, np.uint8)], axis=1)
    verts = verts_c * canon.scale + canon.center
    out = trimesh.Trimesh(vertices=verts, faces=np.asarray(mesh.faces), vertex_normals=vn,
                          vertex_colors=colors, process=False)
    out.metadata.update(mesh.metadata)
    timings["postprocess"] = time.perf_counter() - t0
    report("postprocess", 1.0)
    timings["total"] = time.perf_counter() - t_all
    stats.update(vertices=int(len(out.vertices)), triangles=int(len(out.faces)),
                 watertight=_is_watertight(np.asarray(out.faces), len(out.vertices)))
    return Reconstruction(out, stats, timings, fieldobj, canon)


#: The band reaches GAP_FACTOR x a point's distance to its 6th nearest, plus a cell diagonal.
GAP_FACTOR = 1.0
#: ... of at most GAP_CAP x the median such distance (the rim of a scan's occlusion hole has
#: one-sided, far neighbours: it would mesh the MLS extrapolation into the hole).
GAP_CAP = 2.0
GAP_LOCAL = True


def surface_band(fieldobj: MLSField, resolution: int):
    """Narrow band for meshing: grid nodes within a radius of a point are evaluated.

    The zero set lies within the noise and the fit's smoothing offset of the points, far
    inside the kernel support; a cell crossing it needs its 8 corners evaluated. So the
    radius of point i is max(2 sqrt(3) voxels, 0.4 x the median support, GAP_FACTOR x g_i
    + sqrt(3) voxels), capped by the domain (the largest support): a third to a half of the
    nodes of the whole domain, for the same mesh. g_i is point i's distance to its 6th
    nearest point, at most GAP_CAP x the larger of the cloud's median and the local one (the
    neighbours' median over sqrt 2, see below): the surface in a gap between samples lies
    up to about that far from every one of them, and the corners of its cell a cell
    diagonal farther. Without the term, the meshes of the sample clouds had holes (boundary
    edges: torus 170, superellipsoid 226, ellipsoid_density 3967, close_spheres 589; with
    it 0, 0, 6, 0, and the ellipsoid's last 6, at its sparse tip, closed by the local cap),
    for 30-60 % more nodes evaluated. The cap keeps a range scan's occlusion holes open
    (`tests/test_accuracy.py`).
    """
    from .polygonize import Band

    pts = fieldobj.points
    extent = float((pts.max(axis=0) - pts.min(axis=0)).max())
    voxel = extent / resolution
    support = fieldobj.h * fieldobj.support
    cap = float(support.max()) * fieldobj.domain_factor
    base = max(2.0 * np.sqrt(3.0) * voxel, 0.4 * float(np.median(support)))
    k = min(6, pts.shape[0] - 1)
    d, nbr = fieldobj.tree.query(pts, k=k + 1, workers=-1)
    d6 = d[:, k]
    if GAP_LOCAL:
        # The cap follows the local spacing (a sampling 10x sparser at one end of a cloud has
        # 3x the gaps there; the global median capped them and left the ellipsoid's sparse tip
        # with 6 boundary edges): the median of the neighbours' own d6, over sqrt(2). At a
        # hole's rim every neighbourhood is one-sided, which inflates that median by about
        # sqrt(2) (half a disk holds the 6 nearest): so a rim keeps the global cap (the
        # range scan's occlusion holes stay open), a sparse region gets its own.
        local = np.median(d6[nbr[:, 1:]], axis=1) / np.sqrt(2.0)
        gap = np.minimum(d6, GAP_CAP * np.maximum(float(np.median(d6)), local))
    else:
        gap = np.minimum(d6, GAP_CAP * float(np.median(d6)))
    radius = np.minimum(cap, np.maximum(base, GAP_FACTOR * gap + np.sqrt(3.0) * voxel))
    return Band(pts, radius)


#: A vertex lies on a genuine part of the zero set when the field's slope across it, measured
#: SLOPE_STEP x max(voxel, point spacing) either way along the normal, is within this range (a
#: signed distance has slope 1).
SLOPE_RANGE = (0.25, 2.5)
SLOPE_STEP = 1.0
#: A face goes when this many of its corners fail the slope test.
BAD_CORNERS = 1


def _drop_discontinuities(mesh: trimesh.Trimesh, fieldobj: MLSField) -> tuple[trimesh.Trimesh, int]:
    """Remove faces that marching cubes put on a jump of the field rather than on its zero set.

    Where the nearest sample switches between two sheets or the two faces of a knife edge,
    the MLS value jumps from one fitted plane to the other; a sign change there is no
    surface, but marching cubes meshes it (ragged fins beyond sharp edges). Across a true
    zero crossing the value grows like the distance (slope ~ 1); across a jump the slope,
    (f(v + s n) - f(v - s n)) / 2s, is far larger or reversed.

    s is a voxel, or the point spacing when the grid is finer than the points: the field
    also steps a little (a fraction of the noise) wherever the nearest sample changes, and
    over a shorter stencil such a step reads as a jump (1M noisy points at resolution 512:
    3 % of the vertices flagged over half a voxel, 0.06 % over one spacing, once the
    decimation leaves no stray means). The accuracy tests (fins at the CSG creases, the
    thin plate, the close spheres) hold with this stencil.
    """
    v = np.asarray(mesh.vertices)
    n = np.asarray(mesh.vertex_normals)
    s = SLOPE_STEP * max(float(mesh.metadata["grid"]["spacing"]), _spacing(fieldobj))
    ok = np.isfinite(n).all(axis=1)
    slope = np.full(len(v), np.nan)
    slope[ok] = (fieldobj.value(v[ok] + s * n[ok]) - fieldobj.value(v[ok] - s * n[ok])) / (2 * s)
    with np.errstate(invalid="ignore"):
        bad_v = ~((slope > SLOPE_RANGE[0]) & (slope < SLOPE_RANGE[1]))
    bad_f = bad_v[np.asarray(mesh.faces)].sum(axis=1) >= BAD_CORNERS
    if not bad_f.any():
        return mesh, 0
    return _keep_faces(mesh, ~bad_f), int(bad_f.sum())


def _is_watertight(faces: np.ndarray, n_vertices: int) -> bool:
    """Every edge in exactly two faces (trimesh's `is_watertight`, by one sort of int64 keys
    instead of its row hashing: 0.3 s instead of 2 s for 2M faces)."""
    if len(faces) == 0:
        return False
    e = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    k = np.sort(e[:, 0].astype(np.int64) * int(n_vertices) + e[:, 1])
    if k.size % 2:
        return False
    return bool(np.all(k[0::2] == k[1::2]) and np.all(k[2::2] != k[1:-1:2]))


def _spacing(fieldobj: MLSField, k: int = 1, sample: int = 20_000) -> float:
    """Median distance of the field's points to their k-th nearest (a subsample of queries)."""
    pts = fieldobj.points
    k = min(k, pts.shape[0] - 1)
    pick = pts if pts.shape[0] <= sample else pts[:: pts.shape[0] // sample]
    d, _ = fieldobj.tree.query(pick, k=k + 1, workers=-1)
    return float(np.median(d[:, k]))


def _keep_faces(mesh: trimesh.Trimesh, keep: np.ndarray) -> trimesh.Trimesh:
    """The mesh restricted to the faces in `keep`, unused vertices dropped, metadata kept."""
    faces = np.asarray(mesh.faces)[keep]
    if len(faces) == 0:
        m = trimesh.Trimesh(vertices=np.empty((0, 3)), faces=np.empty((0, 3), dtype=np.int64), process=False)
        m.metadata.update(mesh.metadata)
        return m
    used = np.unique(faces)
    remap = np.full(len(mesh.vertices), -1, dtype=np.int64)
    remap[used] = np.arange(used.size)
    m = trimesh.Trimesh(vertices=np.asarray(mesh.vertices)[used], faces=remap[faces],
                        vertex_normals=np.asarray(mesh.vertex_normals)[used], process=False)
    m.metadata.update(mesh.metadata)
    return m


def _drop_fragments(mesh: trimesh.Trimesh, min_fragment: float) -> trimesh.Trimesh:
    """Remove connected components with fewer than `min_fragment` x the faces.

    Components through shared vertices (scipy's connected_components on the face-vertex
    incidence), which is what a welded marching-cubes mesh needs and much faster than
    trimesh's edge-adjacency graph.
    """
    from scipy.sparse import coo_matrix

    faces = np.asarray(mesh.faces)
    nv = len(mesh.vertices)
    rows = np.repeat(np.arange(len(faces)), 3)
    inc = coo_matrix((np.ones(rows.size), (rows, faces.ravel())), shape=(len(faces), nv)).tocsr()
    # Vertex graph: v ~ w when they share a face (F^T F), components of that.
    _, vlabel = connected_components(inc.T @ inc, directed=False)
    labels = vlabel[faces[:, 0]]
    sizes = np.bincount(labels)
    keep_faces = sizes[labels] >= max(1, int(np.ceil(min_fragment * len(faces))))
    if keep_faces.all():
        return mesh
    return _keep_faces(mesh, keep_faces)
