"""Point normals by PCA over graph neighbourhoods (unoriented: the sign is arbitrary).

`estimate_normals` fits a plane to each point's neighbourhood; `local_pca` also gives the
eigenvalues and the surface variation, and with `adaptive` picks per point the neighbourhood
subset whose plane fits best (a neighbourhood that straddles two sheets is spoiled);
`crease_normals` keeps the normals near sharp creases to one face.
`reconstruction.orientation` gives the normals one consistent, outward sign.
"""
from __future__ import annotations

from typing import NamedTuple

import numba as nb
import numpy as np
from scipy.spatial import cKDTree

from ._validate import as_points
from .errors import TooFewPointsError
from .graphs import as_graph, as_k, as_tree, k_sig_graph, knn_query
from .linalg3 import eig3

__all__ = ["LocalPCA", "local_pca", "estimate_normals", "surface_variation", "crease_normals", "adaptive_min_size"]

#: Neighbourhood sizes the adaptive PCA tries (the best-fitting subset wins).
_SIZES = (8, 12, 16, 24, 32, 48, 64, 96, 128)


class LocalPCA(NamedTuple):
    """Per-point PCA of the neighbourhood.

    normals : (N, 3) unit eigenvectors of the smallest eigenvalue (sign arbitrary).
    eigenvalues : (N, 3) ascending eigenvalues of the neighbourhood covariance (length^2).
    variation : (N,) surface variation lambda_0 / (lambda_0 + lambda_1 + lambda_2) in [0, 1/3];
        0 on a plane, 1/3 for an isotropic blob (outliers, noise, sharp corners).
    size : (N,) int64 number of points (the point included) the fit used.
    """

    normals: np.ndarray
    eigenvalues: np.ndarray
    variation: np.ndarray
    size: np.ndarray


# --------------------------------------------------------------------------- 3x3 symmetric eigen-solver


# --------------------------------------------------------------------------- PCA kernel

@nb.njit(cache=True, nogil=True, parallel=True)
def _pca_kernel(points, ptr, idx, alt_row, alt_idx, sizes, adaptive):
    """PCA of each point's neighbourhood: itself plus row i of (ptr, idx), or row alt_row[i] of alt_idx.

    With `adaptive` the fit uses the nearest m points for the m in `sizes`
    (and the whole neighbourhood) with the lowest surface variation.
    """
    n = points.shape[0]
    vals = np.empty((n, 3))
    vecs = np.empty((n, 3))
    used = np.empty(n, np.int64)
    for i in nb.prange(n):
        if alt_row[i] >= 0:
            nbr = alt_idx[alt_row[i]]
        else:
            nbr = idx[ptr[i]:ptr[i + 1]]
        m = nbr.shape[0] + 1
        q = np.empty((m, 3))
        q[0, 0] = 0.0
        q[0, 1] = 0.0
        q[0, 2] = 0.0
        d2 = np.empty(m)
        d2[0] = -1.0
        for a in range(1, m):
            j = nbr[a - 1]
            for ax in range(3):
                q[a, ax] = points[j, ax] - points[i, ax]  # relative coordinates keep the sums exact enough
            d2[a] = q[a, 0] * q[a, 0] + q[a, 1] * q[a, 1] + q[a, 2] * q[a, 2]
        order = np.argsort(d2) if adaptive else np.arange(m)
        s0 = 0.0
        s1 = 0.0
        s2 = 0.0
        s00 = 0.0
        s01 = 0.0
        s02 = 0.0
        s11 = 0.0
        s12 = 0.0
        s22 = 0.0
        best_var = np.inf
        best = (0.0, 0.0, 0.0, 0.0, 0.0, 1.0)
        best_m = m
        nxt = 0
        for c in range(m):
            a = order[c]
            x = q[a, 0]
            y = q[a, 1]
            z = q[a, 2]
            s0 += x
            s1 += y
            s2 += z
            s00 += x * x
            s01 += x * y
            s02 += x * z
            s11 += y * y
            s12 += y * z
            s22 += z * z
            cnt = c + 1
            last = cnt == m
            if not last:
                if not adaptive:
                    continue
                while nxt < sizes.shape[0] and sizes[nxt] < cnt:
                    nxt += 1
                if nxt >= sizes.shape[0] or sizes[nxt] != cnt:
                    continue
            mx = s0 / cnt
            my = s1 / cnt
            mz = s2 / cnt
            r = eig3(s00 / cnt - mx * mx, s01 / cnt - mx * my, s02 / cnt - mx * mz,
                      s11 / cnt - my * my, s12 / cnt - my * mz, s22 / cnt - mz * mz)
            tr = r[0] + r[1] + r[2]
            var = r[0] / tr if tr > 0 else 0.0
            if var < best_var:
                best_var = var
                best = r
                best_m = cnt
        vals[i, 0] = max(best[0], 0.0)
        vals[i, 1] = max(best[1], 0.0)
        vals[i, 2] = max(best[2], 0.0)
        vecs[i, 0] = best[3]
        vecs[i, 1] = best[4]
        vecs[i, 2] = best[5]
        used[i] = best_m
    return vals, vecs, used


def local_pca(points, graph=None, *, k: int = 16, adaptive: bool = True, tree=None,
              min_size: int = _SIZES[0]) -> LocalPCA:
    """PCA of every point's neighbourhood: normals, eigenvalues and surface variation.

    Parameters
    ----------
    points : (N, 3) float
    graph : (N, N) sparse matrix or None, default None
        Proximity graph (e.g. `k_sig_graph`); a point's neighbourhood is
        itself plus its graph neighbours. None: itself plus its k nearest.
    k : int, default 16
        Neighbours of the fallback: a point with fewer than 3 graph neighbours
        (and every point when `graph` is None) uses its k nearest instead.
        Clipped to N - 1. Recommended range 8-32.
    adaptive : bool, default True
        Fit the nearest m points of the neighbourhood for the m in
        {8, 12, 16, 24, 32, 48, ...} and the whole neighbourhood, and keep the
        fit with the lowest surface variation (see Notes). False: fit the
        whole neighbourhood.
    tree : scipy.spatial.cKDTree or None
        A tree built on `points` for the fallback.
    min_size : int, default 8
        The smallest subset the adaptive fit tries: sizes below it are
        skipped (the whole neighbourhood is always tried). A noisy cloud
        needs more points per plane (see `adaptive_min_size`).

    Returns
    -------
    LocalPCA
        normals (N, 3) unit, sign arbitrary; eigenvalues (N, 3) ascending;
        variation (N,); size (N,) points used per fit.

    Raises
    ------
    TypeError
        If `graph` is not a sparse matrix or `k` not an integer.
    ValueError
        If `points` is not (N, 3) finite, `graph` not (N, N), or `k` < 1.
    TooFewPointsError
        If 0 < N < 3 (a plane needs three points).

    Notes
    -----
    The normal is the eigenvector of the smallest eigenvalue of the covariance
    C = 1/m sum (q - c)(q - c)^T of the neighbourhood, c its centroid (the
    lecture's B with theta = 1). The surface variation sigma = lambda_0 /
    (lambda_0 + lambda_1 + lambda_2) measures how far the neighbourhood is
    from a plane (Pauly, Gross and Kobbelt 2002). A k-SIG over a thin plate
    reaches the opposite sheet from some points; such a neighbourhood is two
    parallel layers and can make an in-plane direction the smallest one. The
    adaptive fit then prefers the nearest subset that stays on one layer,
    which has the lower variation: on a plate 2.5 spacings thick it cuts the
    normals off by more than 45 degrees from 3.5 % to 0.5 % of the points,
    at about 0.5 degree more median error on smooth surfaces.
    """
    p = as_points(points, name="points")
    k = as_k(k)
    n = p.shape[0]
    if n == 0:
        z = np.empty((0, 3))
        return LocalPCA(z, z.copy(), np.empty(0), np.empty(0, np.int64))
    if n < 3:
        raise TooFewPointsError(f"normals need at least 3 points, got {n}")
    k = min(k, n - 1)
    if graph is None:
        ptr = np.zeros(n + 1, np.int64)
        idx = np.empty(0, np.int64)
        fallback = np.arange(n)
    else:
        g = as_graph(graph)
        if g.shape[0] != n:
            raise ValueError(f"graph must have shape ({n}, {n}) like points, got {g.shape}")
        ptr = g.indptr.astype(np.int64)
        idx = g.indices.astype(np.int64)
        fallback = np.flatnonzero(np.diff(ptr) < 3)
    alt_row = np.full(n, -1, np.int64)
    alt_idx = np.zeros((0, k), np.int64)
    if fallback.size:
        t = as_tree(tree, p)
        _, alt_idx = knn_query(t, p, k, None if fallback.size == n else fallback)
        alt_row[fallback] = np.arange(fallback.size)
    sizes = np.asarray([m for m in _SIZES if m >= min_size], np.int64)
    vals, vecs, used = _pca_kernel(p, ptr, idx, alt_row, np.ascontiguousarray(alt_idx), sizes, bool(adaptive))
    tr = vals.sum(axis=1)
    var = np.divide(vals[:, 0], tr, out=np.zeros(n), where=tr > 0)
    return LocalPCA(vecs, vals, var, used)


def estimate_normals(points, graph=None, *, k: int = 16, adaptive: bool = True,
                     min_size: int = _SIZES[0]) -> np.ndarray:
    """Unoriented unit PCA normals (N, 3) over graph neighbourhoods; see `local_pca` (its `normals`)."""
    return local_pca(points, graph, k=k, adaptive=adaptive, min_size=min_size).normals


#: `adaptive_min_size`: the smallest adaptive subset is _SIZES[0] points up to this noise ratio
#: (`bandwidth.noise_ratio`) and grows in proportion above it. The adaptive fit keeps the
#: subset with the lowest surface variation, and among 8 noisy points one that happens to lie
#: flat along a wrong plane often wins: on a 200k-point torus at noise ratio 0.35, 540 normals
#: were > 30 degrees off the truth after the crease pass with subsets from 8 points, 41 from
#: 12 (this rule) and 18 from 16 (the other-sheet lists of the field's points 39 -> 1 -> 0,
#: the faces the slope test dropped 70 -> 15 -> 15); on the noisy sphere (0.305) 16 -> 0 from
#: 12. The thin walls of issue 11 §2 at 10 % noise measure 0.18-0.19, the sample clouds but
#: the noisy spheres 0.22 at most: they keep subsets from 8 (a wall one spacing thick needs
#: them: the nearest subset that stays on one sheet).
PCA_MIN_SIZE_RATIO = 0.25


def adaptive_min_size(ratio: float) -> int:
    """The smallest subset (points) the adaptive PCA tries at noise ratio `ratio`:
    _SIZES[0] x max(1, ratio / PCA_MIN_SIZE_RATIO), rounded up (the plane's tilt from noise
    falls like ratio / points, so the error stays about level)."""
    return int(np.ceil(_SIZES[0] * max(1.0, float(ratio) / PCA_MIN_SIZE_RATIO) - 1e-9))


def surface_variation(points, graph=None, *, k: int = 16, adaptive: bool = True) -> np.ndarray:
    """Surface variation lambda_0 / (lambda_0 + lambda_1 + lambda_2) per point, (N,); see `local_pca`."""
    return local_pca(points, graph, k=k, adaptive=adaptive).variation


# --------------------------------------------------------------------------- orientation





# --------------------------------------------------------------------------- crease normals
#: `crease_normals` looks again at the points with a graph neighbour whose normal's line is more
#: than acos(CREASE_BREAK_COS) = 30 degrees from their own (a PCA normal averaged across a
#: crease turns by about half the crease angle within a spacing of it). 20 degrees gave the same
#: fins on cube_minus_sphere (0.186 against 0.189 % of the area near the creases) but looked at
#: 27 % of the noisy sphere's points instead of 7 % ...
CREASE_BREAK_COS = 0.866
#: ... and scores the planes through each along its own and its CREASE_NEIGHBOURS nearest
#: points' normals by their inliers among those points, a point at residual r counting
#: exp(-r^2 / 2 sigma^2) ...
CREASE_NEIGHBOURS = 24
#: ... a plane replacing the point's own where it scores more than CREASE_GAIN times as much and
#: its own scores under CREASE_OWN_MAX of the points (a normal averaged over both faces of a
#: crease: its plane holds only the points along the crease), or where it turns the normal by
#: more than acos(CREASE_TURN_COS), scores CREASE_TURN_GAIN times as much and over
#: CREASE_TURN_MIN of the points (a normal the adaptive PCA took from a few noisy points) ...
CREASE_GAIN = 2.0
CREASE_OWN_MAX = 0.5
CREASE_TURN_COS = 0.866
CREASE_TURN_GAIN = 1.2
CREASE_TURN_MIN = 0.6
#: ... refitted CREASE_REFITS times by PCA, each point weighted by its residual the same way.
CREASE_REFITS = 2


@nb.njit(cache=True, nogil=True, parallel=True)
def _normal_breaks(ptr, idx, normals, max_cos):
    """(N,) bool: the points with a neighbour (row i of ptr, idx) whose normal's line is more
    than acos(max_cos) from their own."""
    n = ptr.shape[0] - 1
    out = np.zeros(n, np.bool_)
    for i in nb.prange(n):
        for e in range(ptr[i], ptr[i + 1]):
            j = idx[e]
            if abs(normals[i, 0] * normals[j, 0] + normals[i, 1] * normals[j, 1]
                   + normals[i, 2] * normals[j, 2]) < max_cos:
                out[i] = True
                break
    return out


@nb.njit(cache=True, nogil=True, parallel=True)
def _crease_kernel(points, cand, nbr, normals, sigma, out, score):
    """For point cand[c] and its nearest nbr[c]: the best-scoring plane through it along its own
    or a neighbour's normal, refitted (out[c]); score[c] = (own plane's score, best's, |cos| of
    the angle between the two normals), the scores as fractions of the neighbours."""
    k = nbr.shape[1]
    inv = 1.0 / (2.0 * sigma * sigma)
    for c in nb.prange(cand.shape[0]):
        i = cand[c]
        px, py, pz = points[i, 0], points[i, 1], points[i, 2]
        best = -1.0
        own = 0.0
        bx, by, bz = normals[i, 0], normals[i, 1], normals[i, 2]
        for hyp in range(k + 1):
            j = i if hyp == k else nbr[c, hyp]
            nx, ny, nz = normals[j, 0], normals[j, 1], normals[j, 2]
            s = 0.0
            for m in range(k):
                l = nbr[c, m]
                r = nx * (points[l, 0] - px) + ny * (points[l, 1] - py) + nz * (points[l, 2] - pz)
                s += np.exp(-r * r * inv)
            if hyp == k:
                own = s
            if s > best:
                best = s
                bx, by, bz = nx, ny, nz
        score[c, 0] = own / k
        score[c, 1] = best / k
        score[c, 2] = abs(bx * normals[i, 0] + by * normals[i, 1] + bz * normals[i, 2])
        # Refit: PCA of the point and its neighbours weighted by their residual to the plane.
        cx, cy, cz = 0.0, 0.0, 0.0  # the plane's point, relative to p
        for _ in range(CREASE_REFITS):
            sw = 1.0
            sx = sy = sz = sxx = sxy = sxz = syy = syz = szz = 0.0
            for m in range(k):
                l = nbr[c, m]
                qx, qy, qz = points[l, 0] - px, points[l, 1] - py, points[l, 2] - pz
                r = bx * (qx - cx) + by * (qy - cy) + bz * (qz - cz)
                w = np.exp(-r * r * inv)
                sw += w
                sx += w * qx
                sy += w * qy
                sz += w * qz
                sxx += w * qx * qx
                sxy += w * qx * qy
                sxz += w * qx * qz
                syy += w * qy * qy
                syz += w * qy * qz
                szz += w * qz * qz
            mx, my, mz = sx / sw, sy / sw, sz / sw
            r3 = eig3(sxx / sw - mx * mx, sxy / sw - mx * my, sxz / sw - mx * mz,
                      syy / sw - my * my, syz / sw - my * mz, szz / sw - mz * mz)
            ex, ey, ez = r3[3], r3[4], r3[5]
            if ex * bx + ey * by + ez * bz < 0.0:
                ex, ey, ez = -ex, -ey, -ez
            bx, by, bz = ex, ey, ez
            cx, cy, cz = mx, my, mz
        out[c, 0] = bx
        out[c, 1] = by
        out[c, 2] = bz


def crease_normals(points, normals, graph, sigma: float, *, tree=None) -> tuple[np.ndarray, np.ndarray]:
    """Unoriented normals that keep to one face at sharp creases: (normals (N, 3), the indices of
    the points whose normal changed).

    A PCA normal near a crease averages both faces (within a spacing of the 90 degree edges of
    `cube_minus_sphere`: median 15-38 degrees off its own face), and the MLS planes of those
    points then reach past the edge (fins). Of the planes through the point along its own or a
    neighbour's normal (the neighbours a spacing or two off the crease have clean ones), the
    one with the most inliers among the neighbours is its own face's: a point on one face near
    the edge has more of its neighbours on that face than on the other, and the other face's
    plane through it misses them by its distance to the edge. Hough- and RANSAC-style normal
    estimators (Boulch and Marlet 2012; Li et al. 2010) sample their planes from point
    triples; here the candidates are the neighbours' own normals, so one pass costs
    CREASE_NEIGHBOURS^2 dot products per point and only the points at a break of the normals
    (see CREASE_BREAK_COS) are looked at. `sigma` is the inlier scale (a few times the noise).
    Written here because neither Open3D nor scikit-learn estimates normals this way.
    """
    p = as_points(points, name="points")
    n = p.shape[0]
    out = np.array(normals, dtype=np.float64, copy=True)
    k = min(CREASE_NEIGHBOURS, n - 1)
    if n == 0 or k < 3:
        return out, np.empty(0, np.int64)
    g = as_graph(graph)
    cand = np.flatnonzero(_normal_breaks(g.indptr.astype(np.int64), g.indices.astype(np.int64), out,
                                         CREASE_BREAK_COS))
    if cand.size == 0:
        return out, cand
    _, idx = as_tree(tree, p).query(p[cand], k=k + 1, workers=-1)
    nbr = np.ascontiguousarray(idx[:, 1:], dtype=np.int64)  # the point itself comes first
    res = np.empty((cand.size, 3))
    score = np.empty((cand.size, 3))
    _crease_kernel(p, cand, nbr, out, float(sigma), res, score)
    own, best, cos = score[:, 0], score[:, 1], score[:, 2]
    rep = ((best > CREASE_GAIN * own) & (own < CREASE_OWN_MAX)) \
        | ((cos < CREASE_TURN_COS) & (best > CREASE_TURN_GAIN * own) & (best > CREASE_TURN_MIN))
    out[cand[rep]] = res[rep]
    return out, cand[rep]
