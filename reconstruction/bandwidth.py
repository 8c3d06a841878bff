"""Where the bandwidth is decided: every rule that sets the kernel support h_i of a point.

The automatic bandwidth is a count of points per support, turned into a radius through the
graph. In the order the surface builder (`reconstruction.surface`) applies them:

1. the noise: `noise_ratio` (the cloud's) and `local_noise_ratio` (per point) measure the
   RMS off the local plane per spacing; `support_points_for_noise` turns it into a count,
   `params.support_points` (30) where the scan is clean, growing with the square of the
   ratio up to MAX_SUPPORT_POINTS (`support_counts`);
2. the decimation decision: a scan denser than its noise is averaged first
   (`decimation_factor`, `DECIMATE_MIN_POINTS`; the averaging itself is
   `reconstruction.decimate`), and the counts are carried to the means
   (`counts_after_decimation`);
3. the curvature: fewer points where the surface is curved for its sampling
   (`curvature_support_points`, below; `limit_by_curvature`);
4. the radius: each point's support reaches its count-th nearest point along the graph,
   smoothed (lowered only) and capped at MAX_SUPPORT_RATIO x the median, h_i = R_i / the
   kernel's support in units of h (`support_radii`).

A fixed `bandwidth` skips all four.

Curvature-limited support, in detail: the bias/variance balance of the MLS fit, per point.
A count is right
for density: in a sparse region the same count reaches farther. But the planar MLS fit has a
bias that grows with the square of the reach: on a surface of mean curvature H the weighted
mean a(x) of the points within radius r lies H m2 r^2 / 2 off the surface (m2 = E_w[(d/r)^2]
of the kernel's weights over a disk). Where the sampling is sparse *and* the surface curved
(the tips of the non-uniform ellipsoid) that bias dominates, and fewer points do better.

With n points in the support, r^2 = n A / pi (A the area per point) and the noise left in
a(x) has variance sigma^2 / (eta n) (eta: the efficiency of the kernel's weights). The error

    E(n) = (H m2 A n / (2 pi))^2 + sigma^2 / (eta n)

is least at

    n* = (sigma^2 / (2 eta (H m2 A / (2 pi))^2)) ** (1/3),

and that is the count this module returns per point; the pipeline takes
min(noise count, max(MIN_SUPPORT_POINTS, n*)). H, sigma and A come from a least-squares
quadric height field over each point's k nearest neighbours in the frame of its normal: H
its mean curvature, sigma the RMS residual (degrees of freedom corrected), A = pi r_k^2 / k.
sigma is floored at SIGMA_FLOOR x the local spacing: even a clean scan fits its surface
only to about that (irregular sampling, the field's steps where the nearest sample
changes), and without the floor a clean cloud would get the minimum count everywhere. One
quadric of k noisy points is a poor estimate of curvature: H^2 is taken unbiased (less the
fit's variance of H) and its median over the neighbours used.

No library fits per-point quadrics over a neighbour table in parallel (Open3D's normals are
plane fits; scipy has no batched least squares over ragged rows), hence the numba kernel.
"""
from __future__ import annotations

import numba as nb
import numpy as np
from scipy.spatial import cKDTree

from .knn import own_knn
from .linalg3 import eig3
from .neighbourhoods import Neighbourhoods, geodesic_neighbourhoods
from .params import DEFAULT_SUPPORT_POINTS, ReconstructionParams
from .preprocess import neighbour_medians, row_plane

__all__ = ["noise_ratio", "local_noise_ratio", "sheet_planes", "support_points_for_noise", "support_counts",
           "decimation_factor", "should_decimate", "counts_after_decimation", "curvature_support_points",
           "limit_by_curvature", "support_radii", "local_quadrics", "KERNEL_MOMENTS", "MIN_SUPPORT_POINTS", "MAX_SUPPORT_POINTS",
           "MAX_SUPPORT_RATIO", "NOISE_RATIO_REF"]

#: Kernel moments over a disk of uniformly spread points, radius = the kernel's support:
#: m2 = E_w[u^2] and the efficiency eta = (sum w)^2 / (n sum w^2), u = d / support.
#: (Computed by quadrature of the `mls.kernel_weight` profiles; gauss is cut at 2.5 h.)
KERNEL_MOMENTS = {"wendland": (5.0 / 36.0, 0.2886), "tricube": (0.2418, 0.5409),
                  "cubic": (0.2381, 0.5250), "gauss": (0.1581, 0.3188)}
#: Neighbours of the quadric fit: 6 unknowns, and the variance of the fitted H falls as
#: 1/k^3 (k points over a patch of radius ~ sqrt(k)). With 20 its sd was 1.2x H itself on a
#: sphere with noise 0.15 spacings (12k points), and the noisy sphere's Hausdorff rose from
#: 0.0075 to 0.0123 where noise read as curvature; 40 gives sd 0.4 H and n* within 3 % of
#: the model there (`tests/test_support.py`), small enough a patch for the ellipsoid's tip.
QUADRIC_NEIGHBOURS = 40
#: The bias measured on a clean sampled unit sphere (2000 and 8000 points, 12-80 support
#: points, `MLSField` evaluated on the true surface) is 1.21-1.39x the H m2 r^2 / 2 above,
#: 1.33 at the default 30 (the geodesic kernel blends each point's own support, and a query
#: sits between samples); the noise's sd matched sigma / sqrt(eta n) to 0.85-1.03x (noise
#: 0.3 and 0.6 spacings). `benchmarks/bench_support_model.py`.
BIAS_CALIBRATION = 1.33
#: Noise floor, in local spacings (see the module docstring).
SIGMA_FLOOR = 0.1
#: Never fewer points in a support. The field steps a little where the nearest sample
#: changes, and more the smaller the support: at 12 a clean 3000-point torus lost 7 faces
#: to the slope test (15 boundary edges), at 13-20 none; 16 leaves a margin (on the
#: non-uniform ellipsoid 12 -> 16 costs 2 % of Chamfer, Hausdorff -8 %).
MIN_SUPPORT_POINTS = 16


@nb.njit(cache=True, nogil=True)
def _solve6(a, b):
    """Solve the symmetric 6x6 system a x = b by Gaussian elimination with partial
    pivoting (a, b are overwritten); zeros where it is singular."""
    n = 6
    for c in range(n):
        p = c
        for r in range(c + 1, n):
            if abs(a[r, c]) > abs(a[p, c]):
                p = r
        if abs(a[p, c]) < 1e-300:
            return np.zeros(n)
        if p != c:
            for q in range(n):
                t = a[c, q]
                a[c, q] = a[p, q]
                a[p, q] = t
            t = b[c]
            b[c] = b[p]
            b[p] = t
        for r in range(c + 1, n):
            f = a[r, c] / a[c, c]
            for q in range(c, n):
                a[r, q] -= f * a[c, q]
            b[r] -= f * b[c]
    x = np.zeros(n)
    for c in range(n - 1, -1, -1):
        s = b[c]
        for q in range(c + 1, n):
            s -= a[c, q] * x[q]
        x[c] = s / a[c, c]
    return x


@nb.njit(cache=True, nogil=True, parallel=True)
def _quadric_fits(points, normals, nbg, dk, sigma, curv, curv_var, area):
    """Per row r: quadric height field w = c0 + c1 u + c2 v + c3 u^2 + c4 uv + c5 v^2 over
    the points nbg[r, :] in the frame (t1, t2, n_r) at point r, scaled by dk[r]; its RMS
    residual (sigma), mean curvature c3 + c5 (curv), the sampling variance of that estimate
    (curv_var, from the fit's covariance) and the area per point (area)."""
    m = nbg.shape[1]
    for r in nb.prange(nbg.shape[0]):
        nx, ny, nz = normals[r, 0], normals[r, 1], normals[r, 2]
        # A tangent t1 orthogonal to n (from the axis least aligned with n), t2 = n x t1.
        if abs(nx) < 0.9:
            ax, ay, az = 1.0, 0.0, 0.0
        else:
            ax, ay, az = 0.0, 1.0, 0.0
        d = ax * nx + ay * ny + az * nz
        t1x, t1y, t1z = ax - d * nx, ay - d * ny, az - d * nz
        ln = np.sqrt(t1x * t1x + t1y * t1y + t1z * t1z)
        t1x, t1y, t1z = t1x / ln, t1y / ln, t1z / ln
        t2x, t2y, t2z = ny * t1z - nz * t1y, nz * t1x - nx * t1z, nx * t1y - ny * t1x
        s = dk[r] if dk[r] > 0 else 1.0
        a = np.zeros((6, 6))
        b = np.zeros(6)
        phi = np.empty(6)
        uu, vv, ww = np.empty(m), np.empty(m), np.empty(m)  # local coordinates, kept for residuals
        for q in range(m):
            v = nbg[r, q]
            x = (points[v, 0] - points[r, 0]) / s
            y = (points[v, 1] - points[r, 1]) / s
            z = (points[v, 2] - points[r, 2]) / s
            uu[q] = x * t1x + y * t1y + z * t1z
            vv[q] = x * t2x + y * t2y + z * t2z
            ww[q] = x * nx + y * ny + z * nz
            phi[0] = 1.0
            phi[1] = uu[q]
            phi[2] = vv[q]
            phi[3] = uu[q] * uu[q]
            phi[4] = uu[q] * vv[q]
            phi[5] = vv[q] * vv[q]
            for i in range(6):
                b[i] += phi[i] * ww[q]
                for j in range(6):
                    a[i, j] += phi[i] * phi[j]
        for i in range(6):
            a[i, i] += 1e-9  # ridge: a degenerate patch (collinear points) stays solvable
        a2 = a.copy()
        c = _solve6(a, b)
        pick = np.zeros(6)
        pick[3] = 1.0
        pick[5] = 1.0
        g = _solve6(a2, pick)  # (Phi^T Phi)^-1 e: var(c3 + c5) = sigma^2 (g3 + g5)
        ssr = 0.0
        for q in range(m):
            u_, v_ = uu[q], vv[q]
            res = ww[q] - (c[0] + c[1] * u_ + c[2] * v_ + c[3] * u_ * u_ + c[4] * u_ * v_ + c[5] * v_ * v_)
            ssr += res * res
        var = ssr / max(m - 6, 1)
        sigma[r] = np.sqrt(var) * s
        curv[r] = (c[3] + c[5]) / s
        curv_var[r] = max(var * (g[3] + g[5]), 0.0) / (s * s)
        area[r] = np.pi * s * s / (m - 1)


def local_quadrics(points: np.ndarray, normals: np.ndarray, *, k: int = QUADRIC_NEIGHBOURS, tree=None):
    """Per point: (sigma, mean curvature H, var(H), area per point A, neighbour table (N, k+1)) of a
    least-squares quadric height field over its k nearest neighbours (see the module
    docstring). normals need not be oriented (H then takes the normal's sign)."""
    pts = np.ascontiguousarray(points, dtype=np.float64)
    n = pts.shape[0]
    k = int(min(k, n - 1))
    tree = cKDTree(pts) if tree is None else tree
    d, nbg = own_knn(tree, pts, k + 1)
    nbg = np.ascontiguousarray(nbg.reshape(n, k + 1), dtype=np.int64)
    dk = np.ascontiguousarray(d.reshape(n, k + 1)[:, -1])
    sigma, curv, curv_var, area = np.empty(n), np.empty(n), np.empty(n), np.empty(n)
    _quadric_fits(pts, np.ascontiguousarray(normals, dtype=np.float64), nbg, dk, sigma, curv, curv_var, area)
    return sigma, curv, curv_var, area, nbg


def curvature_support_points(points: np.ndarray, normals: np.ndarray, *, kernel: str = "wendland",
                             k: int = QUADRIC_NEIGHBOURS, sigma_floor: float = SIGMA_FLOOR,
                             tree=None) -> np.ndarray:
    """n* per point (float, unclipped; inf on flat patches): the support count that balances
    the curvature bias of the planar MLS fit against its noise (module docstring)."""
    m2, eta = KERNEL_MOMENTS[kernel]
    sigma, curv, curv_var, area, nbg = local_quadrics(points, normals, k=k, tree=tree)
    # H^2 enters the bias squared: its unbiased estimate per point is the fitted H^2 less the
    # fit's variance of H. Where the scan is noisy for its curvature that estimate is noisy
    # itself, and a patch whose normal is off (a stray mean, a crease) fits a huge H; so the
    # estimate is the median over the neighbours (a mean was pulled to n* = 6 on the noisy
    # sphere by one such patch, and folded the surface there). The median of the unbiased
    # H^2 lies below H^2 where the noise dominates (chi-square), so n* errs high: toward the
    # count rule. sigma^2 likewise.
    h2 = _ring_median(curv * curv - curv_var, nbg)
    s2 = np.maximum(_ring_median(sigma * sigma, nbg), sigma_floor ** 2 * area)
    bias2 = np.maximum(h2, 0.0) * (BIAS_CALIBRATION * m2 * area / (2.0 * np.pi)) ** 2
    with np.errstate(divide="ignore"):
        return np.cbrt(s2 / (2.0 * eta * bias2))


def _ring_median(x: np.ndarray, nbg: np.ndarray) -> np.ndarray:
    """Median of x over each point's k neighbours (rows of the neighbour table)."""
    out = np.empty(x.shape[0])
    neighbour_medians(np.ascontiguousarray(x, dtype=np.float64), nbg, np.arange(x.shape[0], dtype=np.int64),
                      nbg.shape[1] - 1, out)
    return out


# ---------------------------------------------------------------------- 1. noise

#: Noise (RMS off the local plane) per nearest-neighbour distance up to which the automatic
#: support keeps `params.support_points` points; beyond, the count grows with the square of
#: the ratio (a plane fit's error falls as 1/sqrt(points)), up to MAX_SUPPORT_POINTS.
NOISE_RATIO_REF = 0.3
#: The most points in an automatic support (the noise estimate saturates at high noise).
MAX_SUPPORT_POINTS = 120
#: The support count follows each point's local noise only in clouds whose median noise ratio
#: reaches this: in a clean scan the plane residual of a neighbourhood on a crease or a thin
#: edge is shape, not noise, and a wider support there rounded the CSG cube (Chamfer 0.0025
#: -> 0.0032) and the plate's rim (0.00038 -> 0.00059). Per point (`per_point_noise`) on a
#: sphere noisy on one side only halves the error there (0.0042 -> 0.0027 truth-to-mesh,
#: `benchmarks/bench_noise.py`) and lowers it on the clean side too.
PER_POINT_MIN_RATIO = 0.15
#: Neighbours of one plane fit in the noise estimates (13 points with the centre).
NOISE_NEIGHBOURS = 12
#: `noise_ratio` estimates from at most this many points (a stride through the cloud).
NOISE_SAMPLE = 20_000
#: Neighbours that give the direction two close sheets are told apart along (`_sheet_rms`).
SHEET_NEIGHBOURS = 32
#: Share of a neighbourhood's residual variance between its two groups above which it is two
#: sheets, not one noisy one (`_sheet_rms`). Two sheets one spacing apart with noise 0.1 of
#: the spacing: 0.96; a Gaussian sheet's 13 points exceed it in 4 % of the neighbourhoods
#: (the noise estimate of a noisy sphere drops 1-2 % by them).
SHEET_SPLIT = 0.85
#: Refinements of that direction (1: the pooled plane of one split; measured: 2 finds the
#: wall's normal in 99 % of the neighbourhoods of a plate one spacing thick, 1 in 95 %).
SHEET_ITERATIONS = 2
#: `local_noise_ratio` checks for two sheets only the neighbourhoods whose plane residual is
#: over this multiple of the cloud's `noise_ratio` (a noisy sheet's: ~5 % of them).
SHEET_CHECK = 1.5


def noise_ratio(points: np.ndarray, *, k: int = NOISE_NEIGHBOURS, sample: int = NOISE_SAMPLE,
                tree: cKDTree | None = None) -> float:
    """Median RMS distance of a point's k-neighbourhood to its own best-fit plane (or, where
    the neighbourhood is two close sheets, to each sheet's: `_sheet_rms`), over the median
    nearest-neighbour distance (a subsample of at most `sample` points; `tree` a KD-tree
    already built on `points`)."""
    n = points.shape[0]
    k = min(k, n - 1)
    rows = np.arange(n) if n <= sample else np.arange(0, n, max(1, n // sample))
    tree = cKDTree(points) if tree is None else tree
    d, _ = own_knn(tree, points, 2, rows)
    sigma = sheet_planes(points, rows, k=k, tree=tree)[0]
    nn = float(np.median(d[:, 1]))
    return float(np.median(sigma)) / nn if nn > 0 else 0.0


def support_points_for_noise(ratio, *, base: int = DEFAULT_SUPPORT_POINTS):
    """Points in the automatic kernel support for the given `noise_ratio` (a number, or an
    array of per-point ratios: an array of counts); `base` where the scan is clean."""
    scale = np.maximum(1.0, (np.asarray(ratio, dtype=np.float64) / NOISE_RATIO_REF) ** 2)
    n = np.minimum(MAX_SUPPORT_POINTS, np.round(base * scale)).astype(np.int64)
    return int(n) if n.ndim == 0 else n


def local_noise_ratio(points: np.ndarray, *, k: int = NOISE_NEIGHBOURS, tree: cKDTree | None = None,
                      ratio: float | None = None) -> np.ndarray:
    """`noise_ratio` per point: the RMS distance of its k-neighbourhood to its best-fit plane
    (to each sheet's where it is two close sheets, `_sheet_rms`) over the median
    nearest-neighbour distance in that neighbourhood, then the median of that over the
    neighbourhood (one estimate from 13 points is too noisy to use alone). `ratio`: the
    cloud's `noise_ratio` if known."""
    n = points.shape[0]
    k = min(k, n - 1)
    tree = cKDTree(points) if tree is None else tree
    d, nb_ = own_knn(tree, points, k + 1)
    nb_ = np.ascontiguousarray(nb_.reshape(n, k + 1), dtype=np.int64)
    rows = np.arange(n, dtype=np.int64)
    sigma = np.empty(n)
    _plane_rms(points, nb_, sigma)
    spacing = np.zeros(n)
    neighbour_medians(np.ascontiguousarray(d[:, 1]), nb_, rows, k, spacing)
    r = sigma / np.maximum(spacing, 1e-300)
    # Only a neighbourhood that reads noisier than the cloud (whose estimate tells sheets
    # apart) can be two sheets read as noise: those are checked (`_sheet_rms`: 33 neighbours
    # each, 4x the cost of the plane fit).
    if ratio is None:
        ratio = noise_ratio(points, k=k, tree=tree)
    check = np.flatnonzero(r > SHEET_CHECK * ratio)
    if check.size:
        r[check] = sheet_planes(points, check, k=k, tree=tree)[0] / np.maximum(spacing[check], 1e-300)
    out = np.zeros(n)
    neighbour_medians(r, nb_, rows, k, out)
    return out


@nb.njit(cache=True, nogil=True, parallel=True)
def _plane_rms(points, nbg, out):
    """out[r]: RMS distance of the points nbg[r, :] to their best-fit plane."""
    for r in nb.prange(nbg.shape[0]):
        out[r] = np.sqrt(max(row_plane(points, nbg[r], nbg.shape[1])[3], 0.0))


@nb.njit(cache=True, nogil=True)
def _best_split(r):
    """The 1-D two-means split of the values r (their mean 0): (the share of their sum of
    squares between the two groups, the threshold between them)."""
    m = r.shape[0]
    rs = np.sort(r)
    tot = 0.0
    for j in range(m):
        tot += rs[j] * rs[j]
    best, thr, s1 = 0.0, 0.0, 0.0
    for i in range(1, m):
        s1 += rs[i - 1]
        b = s1 * s1 / i + s1 * s1 / (m - i)
        if b > best:
            best, thr = b, 0.5 * (rs[i - 1] + rs[i])
    return (best / tot if tot > 0.0 else 0.0), thr


@nb.njit(cache=True, nogil=True)
def _residuals(points, row, m, cx, cy, cz, nx, ny, nz, r):
    """r[:m]: the offsets of points row[:m] from (cx, cy, cz) along (nx, ny, nz)."""
    for j in range(m):
        v = row[j]
        r[j] = (points[v, 0] - cx) * nx + (points[v, 1] - cy) * ny + (points[v, 2] - cz) * nz


@nb.njit(cache=True, nogil=True)
def _pooled_normal(points, row, r, thr):
    """The unit normal of the two groups r < thr and r >= thr of points row: the smallest
    eigenvector of their covariance about each group's own mean (pooled)."""
    m = row.shape[0]
    s = np.zeros((2, 4))
    for j in range(m):
        g = 1 if r[j] >= thr else 0
        v = row[j]
        s[g, 0] += points[v, 0]
        s[g, 1] += points[v, 1]
        s[g, 2] += points[v, 2]
        s[g, 3] += 1.0
    for g in range(2):
        if s[g, 3] > 0:
            s[g, :3] /= s[g, 3]
    a00 = a01 = a02 = a11 = a12 = a22 = 0.0
    for j in range(m):
        g = 1 if r[j] >= thr else 0
        v = row[j]
        x = points[v, 0] - s[g, 0]
        y = points[v, 1] - s[g, 1]
        z = points[v, 2] - s[g, 2]
        a00 += x * x
        a01 += x * y
        a02 += x * z
        a11 += y * y
        a12 += y * z
        a22 += z * z
    _, _, _, nx, ny, nz = eig3(a00, a01, a02, a11, a12, a22)
    return nx, ny, nz


@nb.njit(cache=True, nogil=True, parallel=True)
def _sheet_rms(points, nbg, m, split, out, nrm, two):
    """out[r]: RMS distance of the m points nbg[r, :m] to their best-fit plane or, when they are
    two sheets (two[r] set to the distance between them, else 0), to their own sheet's plane:
    whichever is smaller; nrm[r] the unit normal of the sheets (see below).

    Two close sheets (the faces of a wall about one spacing thick) put both in one small
    neighbourhood, and its plane residual, their half-distance, read as noise of a spacing:
    the cloud was then decimated across the wall and its two faces merged. A neighbourhood's
    13 points are too few to find the wall's normal (its covariance mixes the gap with the
    tangent spread: the smallest axis was 25 degrees off), so the direction comes from all
    the columns of nbg (SHEET_NEIGHBOURS): their plane, then SHEET_ITERATIONS times the
    pooled plane of the two groups a two-means split along it gives. Along that direction the
    m points' residuals are split in two again; when more than `split` of their variance is
    between the groups (two sheets: ~1; one Gaussian sheet: 2 / pi on average, over `split`
    in 4 % of its 13-point neighbourhoods) the within-group RMS is used.
    """
    big = nbg.shape[1]
    for i in nb.prange(nbg.shape[0]):
        row = nbg[i]
        # the plane of the m nearest (the old estimate) and the direction from all of them
        sx, sy, sz, lam0, _, _, _ = row_plane(points, row, m)
        lam0 = max(lam0, 0.0)
        cx, cy, cz, _, nx, ny, nz = row_plane(points, row, big)
        if big > m:
            rb = np.empty(big)
            for _ in range(SHEET_ITERATIONS):
                _residuals(points, row, big, cx, cy, cz, nx, ny, nz, rb)
                _, thr = _best_split(rb)
                nx, ny, nz = _pooled_normal(points, row, rb, thr)
        r = np.empty(m)
        _residuals(points, row, m, sx, sy, sz, nx, ny, nz, r)
        frac, thr = _best_split(r)
        var = lam0
        two[i] = 0.0
        if frac > split:
            tot = 0.0
            hi = lo = 0.0
            n_hi = 0
            for j in range(m):
                tot += r[j] * r[j]
                if r[j] >= thr:
                    hi += r[j]
                    n_hi += 1
                else:
                    lo += r[j]
            within = max(1.0 - frac, 0.0) * tot / m
            var = min(var, within)
            # two sheets only where they explain the points far better than one plane (a flat
            # sheet split along a tilted direction can look bimodal too)
            if 0 < n_hi < m and within < 0.25 * lam0:
                two[i] = hi / n_hi - lo / (m - n_hi)
        out[i] = np.sqrt(var)
        nrm[i, 0] = nx
        nrm[i, 1] = ny
        nrm[i, 2] = nz


def sheet_planes(points: np.ndarray, rows: np.ndarray, *, k: int = NOISE_NEIGHBOURS, tree: cKDTree | None = None):
    """For the points `rows`: (RMS off their plane or their own sheet's, (len(rows), 3) unit
    normals, (len(rows),) the distance between the two close sheets of the neighbourhood, 0
    where it is one); see `_sheet_rms`."""
    n = points.shape[0]
    tree = cKDTree(points) if tree is None else tree
    rows = np.asarray(rows, dtype=np.int64)
    _, nb_ = own_knn(tree, points, min(n, max(k + 1, SHEET_NEIGHBOURS + 1)), rows)
    nb_ = np.ascontiguousarray(nb_.reshape(rows.size, -1), dtype=np.int64)
    rms, nrm, two = np.empty(rows.size), np.empty((rows.size, 3)), np.zeros(rows.size)
    if rows.size:
        _sheet_rms(points, nb_, min(k + 1, nb_.shape[1]), SHEET_SPLIT, rms, nrm, two)
    return rms, nrm, two


def support_counts(points: np.ndarray, ratio: float, params: ReconstructionParams, *, tree: cKDTree | None = None):
    """Step 1: the support count of every point (an int, or (N,) ints with `per_point_noise`
    in a noisy cloud) for the cloud's noise `ratio` (`noise_ratio`)."""
    if params.per_point_noise and ratio >= PER_POINT_MIN_RATIO:
        return support_points_for_noise(local_noise_ratio(points, tree=tree, ratio=ratio), base=params.support_points)
    return support_points_for_noise(ratio, base=params.support_points)


# ---------------------------------------------------------------------- 2. decimation

#: Smaller clouds are never decimated: they are fast anyway, and a few hundred means would
#: leave too few points for the graph and the fits.
DECIMATE_MIN_POINTS = 2000
#: Below this factor decimation is not worth a second graph (the cost is the rebuild).
MIN_FACTOR = 1.5
#: At most this many raw points are averaged into one (the noise estimate saturates at
#: high noise; larger groups would also round off features of a few cells).
MAX_FACTOR = 8.0


def decimation_factor(ratio: float, reference: float = NOISE_RATIO_REF) -> float:
    """Raw points per average for a cloud of noise ratio `ratio` (noise RMS / spacing), so that
    the averages have about the reference ratio: (ratio / reference)^2, capped at MAX_FACTOR;
    1 (no decimation) below MIN_FACTOR."""
    f = (ratio / reference) ** 2 if reference > 0 else 1.0
    return float(min(MAX_FACTOR, f)) if f >= MIN_FACTOR else 1.0


def should_decimate(ratio: float, n_points: int, params: ReconstructionParams) -> float:
    """Step 2: the decimation factor to apply (1.0: none): only with the automatic bandwidth
    and `noise_decimation`, and only clouds of DECIMATE_MIN_POINTS or more."""
    if not (params.auto_bandwidth and params.noise_decimation) or n_points < DECIMATE_MIN_POINTS:
        return 1.0
    return decimation_factor(ratio)


def counts_after_decimation(n_support, group: np.ndarray, n_means: int, params: ReconstructionParams):
    """The support counts carried from the raw points to their means: as many means as make
    the raw points' count (`group` (N,) the mean of each raw point, -1 for the few dropped).

    Returns
    -------
    counts : int or (n_means,) int64
    masses : (n_means,) float64
        Raw points per mean (the kernel weighs each mean by it).
    achieved : float
        Raw points kept per mean.
    """
    ok = group >= 0  # a few points with no column facing their way are dropped
    masses = np.bincount(group[ok], minlength=n_means).astype(np.float64)
    achieved = float(ok.sum()) / n_means
    if np.ndim(n_support):  # per mean: its group's mean count
        n_support = np.bincount(group[ok], weights=n_support[ok], minlength=n_means) / masses
    counts = np.maximum(params.support_points, np.round(np.asarray(n_support) / achieved)).astype(np.int64)
    return (int(counts) if counts.ndim == 0 else counts), masses, achieved


# ---------------------------------------------------------------------- 3. curvature

def limit_by_curvature(n_support, points: np.ndarray, normals: np.ndarray, params: ReconstructionParams, *,
                       tree: cKDTree | None = None):
    """Step 3: min(count, max(MIN_SUPPORT_POINTS, n*)) per point (`curvature_support_points`);
    also the number of points the curvature limited. On the non-uniform ellipsoid (sparse tip
    of mean curvature 3) Chamfer 0.00088 -> 0.00074; the noisy clouds are unchanged within
    2 % (`benchmarks/bench_bandwidth.py`)."""
    nstar = curvature_support_points(points, normals, kernel=params.kernel, tree=tree)
    n_support = np.minimum(n_support, np.maximum(MIN_SUPPORT_POINTS, np.round(np.minimum(nstar, 1e6))))
    n_support = n_support.astype(np.int64)
    return n_support, int(np.count_nonzero(nstar < n_support + 0.5))


# ---------------------------------------------------------------------- 4. radius

#: The automatic support radius is capped at this multiple of its median.
MAX_SUPPORT_RATIO = 4.0


def support_radii(graph, n_support, *, geodesic: bool = True, tree: cKDTree | None = None,
                  points: np.ndarray | None = None, progress=None,
                  median: float | None = None) -> tuple[np.ndarray, Neighbourhoods | None]:
    """Step 4: the automatic support radius R_i of every point, and the geodesic neighbour lists
    the first pass built (None for Euclidean distances).

    R_i is the graph distance (Euclidean: the straight distance, `tree` over `points`) to the
    point's `n_support`-th nearest point, itself first; lowered to the mean over itself and
    its graph neighbours where that is smaller (spikes removed, so h varies slowly; only
    lowering keeps every weighted point inside the lists of the first pass, so no second
    Dijkstra), then capped at MAX_SUPPORT_RATIO x the median (a stray point that survived
    filtering would reach across the whole cloud; a real density variation of
    MAX_SUPPORT_RATIO^2 is still followed). `median`: the whole cloud's figure when the graph
    is a piece of it (a tile, `reconstruction.tiles`); default the median of these radii.
    """
    g = graph.tocsr()
    n = g.shape[0]
    if geodesic:
        lists = geodesic_neighbourhoods(g, n_support=n_support, progress=progress)
        radius = lists.h.copy()
    else:
        want = np.broadcast_to(np.asarray(n_support), (n,))
        kmax = int(min(want.max(), n))
        d, _ = tree.query(points, k=kmax, workers=-1)
        d = d.reshape(n, kmax)
        radius = d[np.arange(n), np.minimum(want, kmax) - 1]
        lists = None
    radius = np.minimum(_smooth(g, radius), radius)
    if median is not None:
        med = float(median)
    else:
        med = float(np.median(radius[radius > 0])) if np.any(radius > 0) else 1.0
    radius = np.clip(np.where(radius > 0, radius, med), None, MAX_SUPPORT_RATIO * med)
    return radius, lists


def _smooth(g, r: np.ndarray) -> np.ndarray:
    """One pass of averaging r over each point and its graph neighbours."""
    deg = np.diff(g.indptr)
    u = g.copy()
    u.data = np.ones_like(u.data)
    return (r + u @ r) / (deg + 1)
