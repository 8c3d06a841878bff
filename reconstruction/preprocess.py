"""Preprocessing: exact duplicates merged, gross and isolated outliers dropped, the cloud moved
into the canonical unit box in spatial (Morton) order.

Everything downstream (graph, normals, bandwidth, fit, meshing) works in the canonical
frame: the cloud's bounding box centred at 0 with its longest side 1, so tolerances are
scale-free and a cloud in millimetres meshes like the same cloud in metres. `Canonical`
keeps the map back (x = p * scale + center). A cloud that spans no surface (one point, a line,
a float64 grid coarser than the cloud can carry) is refused with `DegenerateCloudError`.

The outlier filter's plane and median tests are numba kernels over a neighbour table
(`neighbour_plane`, `row_plane`, `neighbour_medians`), which the bandwidth rules reuse.
"""
from __future__ import annotations

from typing import NamedTuple

import numba as nb
import numpy as np
from scipy.spatial import cKDTree

from .cloud import PointCloud
from .errors import DegenerateCloudError, TooFewPointsError
from .knn import own_knn
from .linalg3 import eig3, eig3_many

__all__ = ["preprocess", "Canonical", "planarity", "PLANARITY_WARNING", "spatial_order", "local_outliers", "neighbour_medians", "neighbour_plane", "row_plane",
           "GROSS_OUTLIER_RADIUS", "MIN_SURFACE_EXTENT", "SAMPLES_ACROSS", "MAX_COORDINATE", "MIN_PRECISION_STEPS",
           "MIN_POINTS"]

#: A reconstruction needs at least this many distinct points.
MIN_POINTS = 10
#: The outlier filter runs on clouds of more than this many points (fewer have no statistics).
FILTER_MIN_POINTS = 20
#: The outlier filter's global test (`local_outliers`) spares points whose 16 neighbours lie
#: within this RMS distance of their plane, over the point's 8th-neighbour distance. Measured
#: on the points that only the global test removed: the scattered outliers of
#: sample_clouds/sphere_outliers.ply (107 points) 0.10-0.54, median 0.33 (random points in 3D:
#: ~0.3); a 1M-point LiDAR scene (benchmarks/make_lidar.py; 29,900 points, 3 %, its far
#: ground in scan lines) median 0.006, 95 % under 0.05. The surface points of the sample
#: clouds: median 0.01-0.11.
SCATTER_FLATNESS = 0.05


class Canonical(NamedTuple):
    """A cloud in the canonical frame (unit box centred at 0) and the map back: x = p * scale + center."""

    cloud: PointCloud
    center: np.ndarray
    scale: float
    kept: np.ndarray  # indices into the input cloud of the points kept


def local_outliers(points: np.ndarray, *, k: int = 8, ratio: float = 3.0, global_ratio: float = 5.0,
                    k_plane: int = 16, plane_sigmas: float = 3.0, global_median: float | None = None,
                    flat: float = SCATTER_FLATNESS) -> np.ndarray:
    """Mask of isolated points, by two tests, each applied twice (a pair of outliers close
    together goes too):

    - spacing: the k-th neighbour distance exceeds `ratio` x the median of the neighbours'
      k-th neighbour distances. Surface samples have neighbours of the same spacing (ratio ~ 1
      even where the density varies smoothly); a point off in space reaches surface points
      whose spacing is far smaller than its own reach. Also when it exceeds `global_ratio` x
      the median over the cloud: scattered outliers are each other's neighbours and pass the
      local test; a density that varies 10-fold changes the spacing only ~3-fold. The global
      test spares a point whose neighbourhood is flat (its `k_plane` neighbours' RMS distance
      to their plane under `flat` x its k-th neighbour distance): that is a sparse sheet or a
      scan line, not scatter. A LiDAR scan's density falls 100-fold with range, and its far
      ground fails the global test (SCATTER_FLATNESS says what was measured).
    - plane: the distance to the plane fitted to its `k_plane` nearest neighbours (itself
      excluded) exceeds `plane_sigmas` x max(the neighbours' RMS distance to that plane, a
      quarter of the local spacing). A sample with noise sigma sits ~sigma from its
      neighbours' plane; a stray point hovering a few spacings above the surface does not.

    The second pass re-queries only the points that had a removed point among their
    neighbours: every other point keeps the same neighbours, so its spacing and plane fit are
    unchanged (the medians are taken again for all). Same result as two full passes, a
    quarter of the time at 1M points.

    `global_median`: the median k-th neighbour distance of the whole cloud when `points` is a
    piece of it (a tile, `reconstruction.tiles`): the global test then means the same in every
    piece. With the piece's own median, a tile that held a LiDAR station's dense surroundings
    and sparse far ground lost the ground as "outliers" (a 1M-point scene in 6 point-balanced
    tiles: 14 % of the faces).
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
        rk = np.ascontiguousarray(dist_nb[:, k])  # one signature of the kernel for every caller: one cache load
        local = np.zeros(n)
        neighbour_medians(rk, nbg, idx, k, local)
        ri, li = rk[idx], local[idx]
        med = np.median(ri) if global_median is None else global_median
        bad = (ri > ratio * np.maximum(li, 1e-300)) | ((ri > global_ratio * med) & (res[idx] > flat * ri))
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
def row_plane(points, row, m):
    """Centroid, smallest covariance eigenvalue and its unit eigenvector of the points
    row[:m] (the plane fitted to a neighbourhood)."""
    cx = cy = cz = 0.0
    for q in range(m):
        v = row[q]
        cx += points[v, 0]
        cy += points[v, 1]
        cz += points[v, 2]
    cx /= m
    cy /= m
    cz /= m
    a00 = a01 = a02 = a11 = a12 = a22 = 0.0
    for q in range(m):
        v = row[q]
        x = points[v, 0] - cx
        y = points[v, 1] - cy
        z = points[v, 2] - cz
        a00 += x * x
        a01 += x * y
        a02 += x * z
        a11 += y * y
        a12 += y * z
        a22 += z * z
    l0, _, _, nx, ny, nz = eig3(a00 / m, a01 / m, a02 / m, a11 / m, a12 / m, a22 / m)
    return cx, cy, cz, l0, nx, ny, nz


@nb.njit(cache=True, nogil=True, inline="always")
def neighbour_plane(points, nbg, r, first):
    """`row_plane` of the points nbg[r, first:]."""
    return row_plane(points, nbg[r, first:], nbg.shape[1] - first)


@nb.njit(cache=True, nogil=True, parallel=True)
def _plane_offsets(points, nbg, rows, res, off):
    """For each r in rows: the plane through its neighbours nbg[r, 1:] (PCA); res[r] their RMS
    distance to it, off[r] the distance of point r to it."""
    for t in nb.prange(rows.shape[0]):
        r = rows[t]
        cx, cy, cz, l0, nx, ny, nz = neighbour_plane(points, nbg, r, 1)
        res[r] = np.sqrt(max(l0, 0.0))
        off[r] = abs((points[r, 0] - cx) * nx + (points[r, 1] - cy) * ny + (points[r, 2] - cz) * nz)


@nb.njit(cache=True, nogil=True, parallel=True)
def neighbour_medians(rk, nbg, rows, k, out):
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
    100k points. Points in one cell (closer than 1/2^bits of the extent: where two scans
    overlap) are ordered by their coordinates, so the order depends on the point set only,
    never on the order the points came in (a stable sort kept the input order of such ties,
    and a permuted cloud gave vertices 1e-16 apart, `tests/test_invariance.py`).
    """
    lo = points.min(axis=0)
    ext = float((points.max(axis=0) - lo).max()) or 1.0
    q = np.minimum(((points - lo) / ext * (2 ** bits)).astype(np.uint64), 2 ** bits - 1)
    code = np.zeros(points.shape[0], dtype=np.uint64)
    for b in range(bits):
        for a in range(3):
            code |= ((q[:, a] >> np.uint64(b)) & np.uint64(1)) << np.uint64(3 * b + a)
    return np.lexsort((points[:, 2], points[:, 1], points[:, 0], code))


#: Points farther than this many median radii from the cloud's median are gross outliers
#: (a stray 1e300 among metre-scale points): dropped by the outlier filter, refused without it.
GROSS_OUTLIER_RADIUS = 1e6


#: A cloud whose second principal (RMS) extent is below this fraction of its first lies on a
#: line: it is narrower than half a grid cell at the finest resolution (512 cells over the
#: longest side), so no surface across it can be meshed.
MIN_SURFACE_EXTENT = 1e-3
#: ... or below this many points' worth of width: with N points spread over a strip of width w
#: and length L, about sqrt(N w / L) lie across it, so a ratio w / L under SAMPLES_ACROSS**2 / N
#: leaves fewer than SAMPLES_ACROSS samples across (a line of samples, noisy or not).
SAMPLES_ACROSS = 2
#: Points whose coordinates (magnitude plus extent) pass this are refused: the mesh and the
#: arithmetic around them (the frame, padded bands, the map back) would overflow float64
#: (max 1.8e308). 2**1020 is about 1.1e307.
MAX_COORDINATE = 2.0 ** 1020
#: The cloud's extent must hold at least this many float64 steps at its magnitude (the spacing
#: of representable numbers there): fewer leave the points on a grid coarser than 1e-3 of the
#: cloud, half a cell at the finest resolution, and the mesh would follow the grid, not a surface.
MIN_PRECISION_STEPS = 1000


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
    """Raise DegenerateCloudError if `points` (canonical frame) lie on a line: their second
    principal (RMS) extent is below MIN_SURFACE_EXTENT of the first, or leaves fewer than
    SAMPLES_ACROSS points across. A line has no surface to fit (1,000 colinear points gave a
    'succeeded' mesh of 5,000 triangles; with noise of 1e-5 of their length, one of 18). A plane
    is a surface and passes."""
    q = points - points.mean(axis=0)
    ext = np.sqrt(np.maximum(np.linalg.eigvalsh(q.T @ q / max(len(q), 1)), 0.0))[::-1]
    least = max(MIN_SURFACE_EXTENT, SAMPLES_ACROSS ** 2 / max(len(q), 1))
    if ext[1] < least * ext[0]:
        why = (f"narrower than {MIN_SURFACE_EXTENT:g} of their length, below what the finest grid resolves"
               if least == MIN_SURFACE_EXTENT else
               f"their {len(q)} points leave fewer than {SAMPLES_ACROSS} across their width")
        raise DegenerateCloudError(f"the points span no surface: they lie on a line (principal extents "
                                   f"{ext[0]:.3g}, {ext[1]:.3g}, {ext[2]:.3g} in the unit box: {why})")


def _check_representable(lo: np.ndarray, hi: np.ndarray) -> None:
    """Raise DegenerateCloudError if float64 cannot carry a reconstruction of points with bounds
    lo, hi (input units): coordinates too near the float64 limit (MAX_COORDINATE), or an
    extent of fewer than MIN_PRECISION_STEPS representable steps (a cloud scaled down to
    subnormal numbers, or a tiny cloud far from the origin)."""
    with np.errstate(over="ignore"):
        extent = float((hi - lo).max())  # inf when it overflows
    reach = float(np.maximum(np.abs(lo), np.abs(hi)).max())
    if not reach + extent <= MAX_COORDINATE:
        raise DegenerateCloudError(
            f"the coordinates are too large for float64 arithmetic: they run from {float(lo.min()):.3g} to "
            f"{float(hi.max()):.3g}, past {MAX_COORDINATE:.3g} in magnitude plus extent (the reconstruction's frame "
            f"and mesh would overflow float64, max 1.8e308); scale the cloud down or move it nearer the origin")
    step = float(np.spacing(reach))
    if extent < MIN_PRECISION_STEPS * step:
        raise DegenerateCloudError(
            f"the points span no surface at float64 precision: their extent {extent:.3g} is {extent / step:.3g} "
            f"steps of {step:.3g} (the spacing of float64 numbers at their magnitude {reach:.3g}), fewer than "
            f"{MIN_PRECISION_STEPS}: to float64 they are one point or a coarse grid; scale the cloud up or move "
            f"it nearer the origin")


def _distinct(cloud: PointCloud) -> np.ndarray:
    """Indices of one point per distinct position. Among exact duplicates that carry different
    normals or colours, the one whose (position, normal, colour) row is smallest: a rule of the
    point set, not of the input order (the first occurrence made a permuted cloud's mesh move
    by 3.5e-3 of a cell, `tests/test_invariance.py`)."""
    pts = cloud.points
    extra = [a for a in (cloud.normals, cloud.colors) if a is not None]
    if not extra:
        return np.unique(pts, axis=0, return_index=True)[1]
    rows = np.concatenate([pts, *(np.asarray(a, dtype=np.float64).reshape(len(pts), -1) for a in extra)], axis=1)
    uniq, first = np.unique(rows, axis=0, return_index=True)  # sorted by position, then the rest
    new_point = np.ones(len(uniq), dtype=bool)
    new_point[1:] = np.any(uniq[1:, :3] != uniq[:-1, :3], axis=1)
    return first[new_point]


def preprocess(cloud: PointCloud, *, outlier_filter: bool = True) -> Canonical:
    """Merge exact duplicates, drop isolated outliers (optional) and scale into the unit box.

    A function of the point set: of exact duplicates the one with the smallest (normal,
    colour) is kept, and the points kept are put in spatial (Morton) order, ties broken by
    their coordinates (`Canonical.kept` maps them to the input).

    Any finite float64 coordinates either come out in the unit box or are refused: the outlier
    filter works in a robust frame (median centre and radius), so a point at 1e300 is dropped as
    a gross outlier and a cloud scaled by 1e-300 is no single point.

    Raises
    ------
    TooFewPointsError
        Fewer than MIN_POINTS distinct points are left.
    DegenerateCloudError
        The points span no surface: all one point, on a line (`_check_spans_a_surface`), or on a
        float64 grid too coarse to hold one (MIN_PRECISION_STEPS); or they reach past
        MAX_COORDINATE; or, without the outlier filter, gross outliers (GROSS_OUTLIER_RADIUS).
    """
    pts = cloud.points
    kept = np.sort(_distinct(cloud))
    if kept.size == 1 and len(pts) > 1:
        raise DegenerateCloudError(f"the points span no surface: all {len(pts)} points are one point "
                                   f"{pts[kept[0]].tolist()}; a reconstruction needs at least {MIN_POINTS} "
                                   f"distinct points")
    work, gross = _robust_frame(pts[kept])
    if gross.any():
        if not outlier_filter:
            i = int(kept[np.flatnonzero(gross)[0]])
            raise DegenerateCloudError(
                f"{int(gross.sum())} of the points lie more than {GROSS_OUTLIER_RADIUS:g} times the cloud's median "
                f"radius from its median (point {i} at {pts[i].tolist()}); remove them or turn the outlier "
                f"filter on")
        kept, work = kept[~gross], work[~gross]
    if outlier_filter and kept.size > FILTER_MIN_POINTS:
        # In Morton order the filter's KD-tree queries run 4x faster (cache locality). The
        # filter is scale-free (ratios of distances); it runs in the robust frame, where
        # squared distances neither overflow nor underflow.
        order = spatial_order(work)
        out = local_outliers(work[order])
        kept = np.sort(kept[order][~out])
    if kept.size >= 2:
        _check_representable(pts[kept].min(axis=0), pts[kept].max(axis=0))
    if kept.size < MIN_POINTS:
        raise TooFewPointsError(f"a reconstruction needs at least {MIN_POINTS} distinct points, got {kept.size}")
    kept = kept[spatial_order(pts[kept])]
    sub = cloud.subset(kept)
    lo, hi = sub.points.min(axis=0), sub.points.max(axis=0)
    center = 0.5 * (lo + hi)
    scale = float((hi - lo).max())
    canon_pts = (sub.points - center) / scale
    _check_spans_a_surface(canon_pts)
    vp = None if sub.viewpoints is None else (sub.viewpoints - center) / scale
    canon = PointCloud(canon_pts, sub.normals, sub.colors, vp, dict(cloud.meta))
    return Canonical(canon, center, scale, kept)


#: Below this `planarity` the points do not look like a surface (a warning, not an error).
#: Measured (benchmarks/README.md, "Does it look like a surface"): every sample cloud 0.91-1.0
#: (the 1-spacing thin plate 0.62), spheres with noise of 0.5-3 spacings 0.98-0.72, a slab 2
#: spacings thick 0.95; uniform random points in a cube 0.37 (3,000) and 0.20 (30,000).
PLANARITY_WARNING = 0.5
#: `planarity` measures at most this many points (a stride through the cloud) ...
PLANARITY_SAMPLE = 2000
#: ... at the support scale and at PLANARITY_SCALE times it (at most MAX_PLANARITY_NEIGHBOURS
#: and an eighth of the cloud): a noisy surface turns planar at the larger scale, close
#: sheets only at the smaller one, a volume at neither.
PLANARITY_SCALE = 4
MAX_PLANARITY_NEIGHBOURS = 480


def planarity(points: np.ndarray, k: int, *, tree: cKDTree | None = None) -> float:
    """How much the points look like a surface: 1 - 3 x the median surface variation
    lambda_0 / (lambda_0 + lambda_1 + lambda_2) of their k- and PLANARITY_SCALE x k-
    neighbourhoods, the better of the two scales. A sampled surface scores near 1 (flat
    neighbourhoods), scattered points in a volume near 0.2-0.4 (isotropic ones)."""
    n = points.shape[0]
    step = max(1, n // PLANARITY_SAMPLE)
    tree = cKDTree(points) if tree is None else tree
    best = 0.0
    for kk in sorted({min(k, n), min(PLANARITY_SCALE * k, MAX_PLANARITY_NEIGHBOURS, max(k, n // 8), n)}):
        if kk < 4:
            continue
        _, nb = own_knn(tree, points, kk, slice(None, None, step))
        g = points[nb]
        q = g - g.mean(axis=1, keepdims=True)
        lam = eig3_many(np.einsum("nki,nkj->nij", q, q) / kk)[0]
        total = lam.sum(axis=1)
        variation = np.where(total > 0, lam[:, 0] / np.where(total > 0, total, 1.0), 0.0)
        best = max(best, 1.0 - 3.0 * float(np.median(variation)))
    return best
