"""Curvature-limited kernel support: the bias/variance balance of the MLS fit, per point.

The automatic support of `MLSField` holds a count of points (`mls.AUTO_SUPPORT_POINTS`,
raised where the scan is noisy by `pipeline.support_points_for_noise`). A count is right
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
    d, nbg = tree.query(pts, k=k + 1, workers=-1)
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
    from .pipeline import _neighbour_medians

    out = np.empty(x.shape[0])
    _neighbour_medians(np.ascontiguousarray(x, dtype=np.float64), nbg, np.arange(x.shape[0], dtype=np.int64),
                       nbg.shape[1] - 1, out)
    return out
