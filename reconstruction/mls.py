"""The weighted moving-least-squares (MLS) surface over a point cloud, with geodesic kernel distances.

For a query x with kernel weights w_i = theta(d(x, p_i) / h(x)):

    a(x) = sum w_i p_i / sum w_i
    B    = sum w_i (p_i - a)(p_i - a)^T
    n(x) = eigenvector of the smallest eigenvalue of B, oriented like sum w_i n_i
    f(x) = n(x) . (x - a(x))        (f < 0 inside, f > 0 outside)

The distance d is geodesic (Klein & Zachmann 2004): through a proximity graph
over the points, blended along the graph edge that passes closest to x, so that
points of another sheet (the far side of a thin plate, the other wall of a
narrow gap) get no weight even when they are Euclidean-close. `distance=
"euclidean"` is the classic MLS kept as the baseline.

Hot loops (bounded Dijkstra neighbourhoods, the per-query fit) are numba
kernels, parallel over sources / queries. They are written here by hand
because no maintained library evaluates an MLS fit with graph distances.
"""
from __future__ import annotations

from functools import cached_property
from typing import NamedTuple

import numba as nb
import numpy as np
from scipy.spatial import cKDTree

from ._validate import as_points, choice, positive
from .cloud import PointCloud
from .errors import TooFewPointsError
from .fields.base import AABB, Field, Hits, _clip
from .roots import illinois_many

__all__ = ["MLSField", "KERNELS", "GRAPHS", "DISTANCES", "Neighbourhoods", "geodesic_neighbourhoods",
           "kernel_weight", "prune_cross_edges", "AUTO_SUPPORT_POINTS"]

KERNELS = {"gauss": 0, "cubic": 1, "tricube": 2, "wendland": 3}
#: Kernel support in units of h: compact kernels vanish beyond d = h; the Gaussian is cut at 2.5 h
#: (weight e^-6.25 = 0.002 there).
SUPPORT = {"gauss": 2.5, "cubic": 1.0, "tricube": 1.0, "wendland": 1.0}
GRAPHS = ("ksig", "delaunay", "knn")
DISTANCES = ("geodesic", "euclidean")
#: Automatic bandwidth: the kernel support of point i reaches its AUTO_SUPPORT_POINTS-th nearest
#: point along the graph (see `MLSField` Notes).
AUTO_SUPPORT_POINTS = 30
#: The automatic support radius is capped at this multiple of its median.
MAX_SUPPORT_RATIO = 4.0
#: Lists hold every point within LIST_MARGIN x support of their centre, so that the blended h(x)
#: (which may exceed h_i by the ratio to a neighbour's h) still finds all weighted points.
LIST_MARGIN = 1.3
#: Cap on the size of one neighbourhood list (memory bound); reached only for very large fixed h.
LIST_CAP = 512
#: From this many queries `MLSField.evaluate` sorts them by grid cell first, unless at least
#: COHERENT_RUNS of consecutive queries already share a cell (Morton order of 1M queries
#: near a 100k-point sphere: 0.27; random order: 2e-6).
SORT_MIN_QUERIES = 50_000
COHERENT_RUNS = 0.1


# --------------------------------------------------------------------------- kernels

@nb.njit(cache=True, nogil=True, inline="always")
def _theta(u, kind):
    """Kernel theta(u) for u = d / h >= 0 (lecture formulas); 0 beyond the support."""
    if kind == 0:
        if u >= 2.5:
            return 0.0
        return np.exp(-u * u)
    if u >= 1.0:
        return 0.0
    if kind == 1:
        return 2.0 * u * u * u - 3.0 * u * u + 1.0
    if kind == 2:
        c = 1.0 - u * u * u
        return c * c * c
    c = 1.0 - u
    return c * c * c * c * (4.0 * u + 1.0)


@nb.njit(cache=True, nogil=True, parallel=True)
def _theta_many(u, kind):
    out = np.empty(u.shape[0])
    for i in nb.prange(u.shape[0]):
        out[i] = _theta(u[i], kind)
    return out


def kernel_weight(d, h, *, kernel: str = "wendland") -> np.ndarray:
    """theta(d / h) for distances `d` (any shape) and bandwidth `h`; see `KERNELS`.

    gauss e^{-(d/h)^2} (cut at 2.5 h), cubic 2(d/h)^3 - 3(d/h)^2 + 1, tricube
    (1 - |d/h|^3)^3, wendland (1 - d/h)^4 (4 d/h + 1); compact ones are 0 for d > h.
    """
    kind = KERNELS[choice(kernel, name="kernel", allowed=KERNELS)]
    d = np.asarray(d, dtype=np.float64)
    u = np.abs(d / h).ravel()
    return _theta_many(u, kind).reshape(d.shape)


# --------------------------------------------------------------------------- neighbourhoods

class Neighbourhoods(NamedTuple):
    """Per-point neighbour lists in CSR form, each row sorted by neighbour index.

    ``indices[indptr[i]:indptr[i+1]]`` are the neighbours of i (i itself included,
    at distance 0) and ``dist`` their graph (or Euclidean) distances from i.
    ``h`` is the per-point bandwidth the lists were built for.
    """

    indptr: np.ndarray
    indices: np.ndarray
    dist: np.ndarray
    h: np.ndarray


@nb.njit(cache=True, nogil=True)
def _heap_push(hd, hv, size, d, v):
    i = size
    hd[i] = d
    hv[i] = v
    while i > 0:
        p = (i - 1) >> 1
        if hd[p] <= hd[i]:
            break
        hd[p], hd[i] = hd[i], hd[p]
        hv[p], hv[i] = hv[i], hv[p]
        i = p
    return size + 1


@nb.njit(cache=True, nogil=True)
def _heap_pop(hd, hv, size):
    d, v = hd[0], hv[0]
    size -= 1
    hd[0] = hd[size]
    hv[0] = hv[size]
    i = 0
    while True:
        l = 2 * i + 1
        if l >= size:
            break
        r = l + 1
        c = r if (r < size and hd[r] < hd[l]) else l
        if hd[i] <= hd[c]:
            break
        hd[c], hd[i] = hd[i], hd[c]
        hv[c], hv[i] = hv[i], hv[c]
        i = c
    return d, v, size


@nb.njit(cache=True, nogil=True, parallel=True)
def _dijkstra_block(sources, indptr, indices, weights, n_support, radii, margin, cap, nthreads,
                    out_idx, out_dist, out_count, out_h):
    """Bounded Dijkstra from each source of a block.

    Where radii[s] <= 0 the bandwidth is the distance to the n_support[s]-th settled
    node (the source counts as the first), else radii[s]; nodes are settled up to
    margin x the bandwidth.
    """
    n = indptr.shape[0] - 1
    nsrc = sources.shape[0]
    nchunks = max(1, min(nsrc, 4 * nthreads))
    per = (nsrc + nchunks - 1) // nchunks
    for c in nb.prange(nchunks):
        dist = np.full(n, np.inf)
        done = np.zeros(n, dtype=np.bool_)
        touched = np.empty(cap * 64 + 64, dtype=np.int64)
        hcap = cap * 64 + 64
        hd = np.empty(hcap)
        hv = np.empty(hcap, dtype=np.int64)
        for s in range(c * per, min((c + 1) * per, nsrc)):
            src = sources[s]
            fixed_radius = radii[s]
            ntouch = 0
            size = 0
            dist[src] = 0.0
            touched[ntouch] = src
            ntouch += 1
            size = _heap_push(hd, hv, size, 0.0, src)
            bound = fixed_radius * margin if fixed_radius > 0 else np.inf
            h = fixed_radius
            m = 0
            while size > 0:
                d, v, size = _heap_pop(hd, hv, size)
                if done[v] or d > dist[v]:
                    continue
                if d > bound:
                    break
                done[v] = True
                out_idx[s, m] = v
                out_dist[s, m] = d
                m += 1
                if fixed_radius <= 0 and m == n_support[s]:
                    h = d
                    bound = d * margin
                if m >= cap:
                    break
                for e in range(indptr[v], indptr[v + 1]):
                    u = indices[e]
                    nd = d + weights[e]
                    if nd < dist[u] and nd <= bound and not done[u]:
                        if dist[u] == np.inf:
                            if ntouch < touched.shape[0]:
                                touched[ntouch] = u
                                ntouch += 1
                        dist[u] = nd
                        if size < hcap:
                            size = _heap_push(hd, hv, size, nd, u)
            if fixed_radius <= 0 and m < n_support[s]:
                # Component smaller than n_support: the support spans all of it.
                h = out_dist[s, m - 1] if m > 1 else 0.0
            out_count[s] = m
            out_h[s] = h
            for t in range(ntouch):
                dist[touched[t]] = np.inf
                done[touched[t]] = False
            if ntouch >= touched.shape[0]:
                # More nodes touched than the scratch list holds (rare): reset everything.
                dist[:] = np.inf
                done[:] = False
            # Rows sorted by neighbour index for the merge-join at query time.
            order = np.argsort(out_idx[s, :m])
            tmp_i = out_idx[s, :m][order].copy()
            tmp_d = out_dist[s, :m][order].copy()
            out_idx[s, :m] = tmp_i
            out_dist[s, :m] = tmp_d


@nb.njit(cache=True, nogil=True, parallel=True)
def _compact_rows(oi, od, starts, out_i, out_d):
    """Row r's first starts[r+1] - starts[r] entries of (oi, od) to out[starts[r]:starts[r+1]].

    A boolean mask over the (block, cap) scratch does the same in numpy, single-threaded and
    several times slower (11 s of 40 at 1M points with 120-point supports).
    """
    for r in nb.prange(oi.shape[0]):
        s = starts[r]
        for t in range(starts[r + 1] - s):
            out_i[s + t] = oi[r, t]
            out_d[s + t] = od[r, t]


def geodesic_neighbourhoods(graph, *, n_support: int = AUTO_SUPPORT_POINTS, radius=None,
                            margin: float = LIST_MARGIN, cap: int = LIST_CAP,
                            block: int = 65536) -> Neighbourhoods:
    """Shortest-path neighbourhoods of every point through `graph` (bounded Dijkstra).

    Parameters
    ----------
    graph : (N, N) scipy.sparse CSR, symmetric, data = edge lengths
    n_support : int or (N,) int, default AUTO_SUPPORT_POINTS
        With `radius` None, point i's support radius is its graph distance to its
        `n_support`-th nearest point (itself first): the automatic bandwidth.
    radius : float or (N,) float or None
        A fixed support radius instead.
    margin : float, default LIST_MARGIN
        Lists hold the points within margin x radius.
    cap : int, default LIST_CAP
        At most this many points per list (the nearest ones).

    Returns
    -------
    Neighbourhoods
        Lists sorted by index and the support radius per point (in `h`).
    """
    g = graph.tocsr()
    n = g.shape[0]
    indptr = g.indptr.astype(np.int64)
    indices = g.indices.astype(np.int64)
    weights = g.data.astype(np.float64)
    fixed = None
    if radius is not None:
        fixed = np.broadcast_to(np.asarray(radius, dtype=np.float64), (n,))
    counts_wanted = np.ascontiguousarray(np.broadcast_to(np.asarray(n_support, dtype=np.int64), (n,)))
    counts = np.empty(n, dtype=np.int64)
    hs = np.empty(n)
    parts_i, parts_d = [], []
    for b0 in range(0, n, block):
        src = np.arange(b0, min(b0 + block, n), dtype=np.int64)
        oi = np.empty((src.size, cap), dtype=np.int32)
        od = np.empty((src.size, cap), dtype=np.float32)
        oc = np.empty(src.size, dtype=np.int64)
        oh = np.empty(src.size)
        rad = np.full(src.size, -1.0) if fixed is None else np.ascontiguousarray(fixed[src])
        _dijkstra_block(src, indptr, indices, weights, counts_wanted[src], rad, float(margin), int(cap),
                        nb.get_num_threads(), oi, od, oc, oh)
        counts[src] = oc
        hs[src] = oh
        starts = np.zeros(src.size + 1, dtype=np.int64)
        np.cumsum(oc, out=starts[1:])
        ci = np.empty(int(starts[-1]), dtype=np.int32)
        cd = np.empty(int(starts[-1]), dtype=np.float32)
        _compact_rows(oi, od, starts, ci, cd)
        parts_i.append(ci)
        parts_d.append(cd)
    ptr = np.zeros(n + 1, dtype=np.int64)
    np.cumsum(counts, out=ptr[1:])
    return Neighbourhoods(ptr, np.concatenate(parts_i) if parts_i else np.empty(0, np.int32),
                          np.concatenate(parts_d) if parts_d else np.empty(0, np.float32), hs)


def euclidean_neighbourhoods(points: np.ndarray, radius: np.ndarray, *, tree=None,
                             cap: int = 4 * LIST_CAP) -> Neighbourhoods:
    """All points within `radius[i]` (Euclidean) of each point, rows sorted by index."""
    tree = tree or cKDTree(points)
    lists = tree.query_ball_point(points, r=radius, workers=-1, return_sorted=True)
    counts = np.fromiter((min(len(x), cap) for x in lists), dtype=np.int64, count=len(lists))
    ptr = np.zeros(points.shape[0] + 1, dtype=np.int64)
    np.cumsum(counts, out=ptr[1:])
    idx = np.concatenate([np.asarray(x[:cap], dtype=np.int32) for x in lists]) if len(lists) else np.empty(0, np.int32)
    rows = np.repeat(np.arange(points.shape[0]), counts)
    dist = np.linalg.norm(points[idx] - points[rows], axis=1).astype(np.float32)
    return Neighbourhoods(ptr, idx, dist, np.asarray(radius, dtype=np.float64))


# --------------------------------------------------------------------------- graph preparation

def prune_cross_edges(graph, points: np.ndarray, normals: np.ndarray, *, max_cos: float = 0.5,
                      max_cos_one: float = 0.8):
    """Drop graph edges that run across the surface rather than along it.

    An edge (i, j) is dropped when both |n_i . e| and |n_j . e| exceed `max_cos`, or
    either exceeds `max_cos_one` (e the unit edge direction, n the unoriented PCA
    normals); the second rule catches bridges from a point whose own PCA normal is
    spoiled (its neighbourhood straddles both sheets) to a clean one. Such edges join
    the two sides of a thin plate or the two walls of a narrow gap; along a
    sheet, edges lie near the tangent plane (|n . e| ~ 0). A k-SIG on a plate
    whose thickness is ~2.5x the spacing has a few such bridges; one is enough
    to leak weight to the far side. Default 0.5 (60 deg from the normal): on a
    plate 2.5 spacings thick a 4-SIG has ~8% bridging edges, all steeper than that,
    while noise of 0.1 spacing tilts tangent edges by ~10 deg and curvature by
    L / 2R (negligible at MLS sampling rates). Across a sharp crease both ends
    must be steep, which PCA normals (averaged at the crease) rarely are.
    """
    from scipy.sparse import csr_matrix

    g = graph.tocsr()
    indptr = g.indptr.astype(np.int64)
    indices = g.indices.astype(np.int64)
    keep = _steep_edges(indptr, indices, points, normals, float(max_cos), float(max_cos_one))
    rows = np.repeat(np.arange(g.shape[0]), np.diff(indptr))
    counts = np.bincount(rows[keep], minlength=g.shape[0])
    ptr = np.zeros(g.shape[0] + 1, dtype=np.int64)
    np.cumsum(counts, out=ptr[1:])
    return csr_matrix((g.data[keep], indices[keep], ptr), shape=g.shape)


@nb.njit(cache=True, nogil=True, parallel=True)
def _steep_edges(indptr, indices, points, normals, max_cos, max_cos_one):
    """Per stored CSR entry: True to keep the edge (see `prune_cross_edges`)."""
    n = indptr.shape[0] - 1
    keep = np.ones(indices.shape[0], dtype=np.bool_)
    for i in nb.prange(n):
        for e in range(indptr[i], indptr[i + 1]):
            j = indices[e]
            dx = points[j, 0] - points[i, 0]
            dy = points[j, 1] - points[i, 1]
            dz = points[j, 2] - points[i, 2]
            ln = np.sqrt(dx * dx + dy * dy + dz * dz)
            if ln == 0.0:
                continue
            ci = abs(normals[i, 0] * dx + normals[i, 1] * dy + normals[i, 2] * dz) / ln
            cj = abs(normals[j, 0] * dx + normals[j, 1] * dy + normals[j, 2] * dz) / ln
            if (ci > max_cos and cj > max_cos) or max(ci, cj) > max_cos_one:
                keep[e] = False
    return keep


# --------------------------------------------------------------------------- the query kernel

@nb.njit(cache=True, nogil=True, inline="always")
def _smallest_eigvec(a00, a01, a02, a11, a12, a22):
    """Unit eigenvector of the smallest eigenvalue of a symmetric 3x3 matrix.

    Eigenvalues in closed form (trigonometric solution of the characteristic cubic),
    the vector as the longest cross product of two rows of (A - lambda I).
    """
    p1 = a01 * a01 + a02 * a02 + a12 * a12
    q = (a00 + a11 + a22) / 3.0
    b00, b11, b22 = a00 - q, a11 - q, a22 - q
    p2 = b00 * b00 + b11 * b11 + b22 * b22 + 2.0 * p1
    if p2 <= 1e-300:
        return 0.0, 0.0, 1.0
    p = np.sqrt(p2 / 6.0)
    det = (b00 * (b11 * b22 - a12 * a12) - a01 * (a01 * b22 - a12 * a02) + a02 * (a01 * a12 - b11 * a02))
    r = det / (2.0 * p * p * p)
    if r <= -1.0:
        phi = np.pi / 3.0
    elif r >= 1.0:
        phi = 0.0
    else:
        phi = np.arccos(r) / 3.0
    lam = q + 2.0 * p * np.cos(phi + 2.0 * np.pi / 3.0)  # the smallest
    r0x, r0y, r0z = a00 - lam, a01, a02
    r1x, r1y, r1z = a01, a11 - lam, a12
    r2x, r2y, r2z = a02, a12, a22 - lam
    c0x, c0y, c0z = r0y * r1z - r0z * r1y, r0z * r1x - r0x * r1z, r0x * r1y - r0y * r1x
    c1x, c1y, c1z = r0y * r2z - r0z * r2y, r0z * r2x - r0x * r2z, r0x * r2y - r0y * r2x
    c2x, c2y, c2z = r1y * r2z - r1z * r2y, r1z * r2x - r1x * r2z, r1x * r2y - r1y * r2x
    n0 = c0x * c0x + c0y * c0y + c0z * c0z
    n1 = c1x * c1x + c1y * c1y + c1z * c1z
    n2 = c2x * c2x + c2y * c2y + c2z * c2z
    if n0 >= n1 and n0 >= n2:
        s = np.sqrt(n0)
        return c0x / s, c0y / s, c0z / s
    if n1 >= n2:
        s = np.sqrt(n1)
        return c1x / s, c1y / s, c1z / s
    s = np.sqrt(n2)
    if s == 0.0:
        return 0.0, 0.0, 1.0
    return c2x / s, c2y / s, c2z / s


@nb.njit(cache=True, nogil=True, parallel=True)
def _mls_eval(X, nn, P, N, M, h, gptr, gidx, lptr, lidx, ldist, kind, support, domain, geodesic,
              out_f, out_n):
    """Evaluate the MLS value and fitted normal at queries X, given their nearest points `nn`
    (M: the points' masses, multiplying their kernel weights)."""
    q_count = X.shape[0]
    for q in nb.prange(q_count):
        sw = sx = sy = sz = sxx = sxy = sxz = syy = syz = szz = snx = sny = snz = 0.0
        i1 = nn[q]
        x0, x1, x2 = X[q, 0], X[q, 1], X[q, 2]
        p1x, p1y, p1z = P[i1, 0], P[i1, 1], P[i1, 2]
        dx, dy, dz = x0 - p1x, x1 - p1y, x2 - p1z
        r1 = np.sqrt(dx * dx + dy * dy + dz * dz)
        if r1 > domain * support * h[i1]:
            out_f[q] = np.nan
            out_n[q, 0] = np.nan
            out_n[q, 1] = np.nan
            out_n[q, 2] = np.nan
            continue
        # p2*: the graph neighbour of p1* whose edge passes closest to x; p0 the foot on it.
        i2 = i1
        a = 0.0
        best = np.inf
        L = 0.0
        for e in range(gptr[i1], gptr[i1 + 1]):
            j = gidx[e]
            ex, ey, ez = P[j, 0] - p1x, P[j, 1] - p1y, P[j, 2] - p1z
            ll = ex * ex + ey * ey + ez * ez
            if ll == 0.0:
                continue
            t = (dx * ex + dy * ey + dz * ez) / ll
            if t < 0.0:
                t = 0.0
            elif t > 1.0:
                t = 1.0
            fx, fy, fz = dx - t * ex, dy - t * ey, dz - t * ez
            dd = fx * fx + fy * fy + fz * fz
            if dd < best:
                best = dd
                i2 = j
                a = t
                L = np.sqrt(ll)
        hx = (1.0 - a) * h[i1] + a * h[i2]
        if hx <= 0.0:
            hx = h[i1] if h[i1] > 0 else 1e-12
        inv_h = 1.0 / hx
        # Merge-join of the two index-sorted lists; a point in only one list gets the other
        # distance through the edge (triangle bound d_G(p2, p) <= d_G(p1, p) + L). The
        # Euclidean kernel walks p1*'s list alone (it holds every point within 2x the support).
        s1, e1 = lptr[i1], lptr[i1 + 1]
        s2, e2 = lptr[i2], lptr[i2 + 1]
        if i2 == i1 or not geodesic:
            e2 = s2
        u, v = s1, s2
        aL = a * L
        bL = (1.0 - a) * L
        # Offset d0 = min(d_geo(x, p1), d_geo(x, p2)) (with d_G(p1, p2) <= L): the blend of two
        # paths over-counts the edge for the points near it; measuring the kernel from d0
        # gives a query between two samples the same support as one at a sample.
        d0 = min(aL * (3.0 - 2.0 * a), bL * (1.0 + 2.0 * a))
        while u < e1 or v < e2:
            if v >= e2 or (u < e1 and lidx[u] < lidx[v]):
                j = lidx[u]
                d1 = ldist[u]
                d2 = d1 + L
                u += 1
            elif u >= e1 or lidx[v] < lidx[u]:
                j = lidx[v]
                d2 = ldist[v]
                d1 = d2 + L
                v += 1
            else:
                j = lidx[u]
                d1 = ldist[u]
                d2 = ldist[v]
                u += 1
                v += 1
            qx, qy, qz = P[j, 0] - p1x, P[j, 1] - p1y, P[j, 2] - p1z
            if geodesic:
                dg = (1.0 - a) * (d1 + aL) + a * (d2 + bL) - d0
                if dg < 0.0:
                    dg = 0.0
            else:
                ex, ey, ez = qx - dx, qy - dy, qz - dz
                dg = np.sqrt(ex * ex + ey * ey + ez * ez)
            w = _theta(dg * inv_h, kind) * M[j]
            if w > 0.0:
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
                snx += w * N[j, 0]
                sny += w * N[j, 1]
                snz += w * N[j, 2]
        if sw <= 0.0:
            out_f[q] = np.nan
            out_n[q, 0] = np.nan
            out_n[q, 1] = np.nan
            out_n[q, 2] = np.nan
            continue
        ax, ay, az = sx / sw, sy / sw, sz / sw
        b00 = sxx / sw - ax * ax
        b01 = sxy / sw - ax * ay
        b02 = sxz / sw - ax * az
        b11 = syy / sw - ay * ay
        b12 = syz / sw - ay * az
        b22 = szz / sw - az * az
        nx, ny, nz = _smallest_eigvec(b00, b01, b02, b11, b12, b22)
        if nx * snx + ny * sny + nz * snz < 0.0:
            nx, ny, nz = -nx, -ny, -nz
        fq = nx * (dx - ax) + ny * (dy - ay) + nz * (dz - az)
        out_f[q] = fq
        out_n[q, 0] = nx
        out_n[q, 1] = ny
        out_n[q, 2] = nz


# --------------------------------------------------------------------------- nearest point

class PointGrid:
    """Uniform-grid index of points for bounded nearest-point queries (`nearest`).

    Every field evaluation starts with the nearest sample p1*. scipy's cKDTree answers it
    exactly but, called per marching-cubes brick (a few thousand queries) from worker
    threads, starts its own threads each time and took 40 % of the evaluation time at 100k
    points. The queries are grid nodes next to a surface sampled at a near-uniform
    spacing, which is a grid's best case: a cell of twice the median spacing holds a few
    points and the answer is found in the 27 cells around the query. Exact (ties aside).
    """

    #: Rings of cells searched around a query before it is left to the KD-tree.
    SHELLS = 3

    def __init__(self, points: np.ndarray, *, tree: cKDTree | None = None, max_cells: int = 8_000_000):
        p = np.ascontiguousarray(points, dtype=np.float64)
        n = p.shape[0]
        self.points = p
        if tree is not None:
            self.tree = tree
        sample = p if n <= 20_000 else p[:: n // 20_000]
        d, _ = self.tree.query(sample, k=2, workers=-1)
        spacing = float(np.median(d[:, 1])) if n > 1 else 1.0
        lo, hi = p.min(axis=0), p.max(axis=0)
        ext = np.maximum(hi - lo, 1e-12)
        cell = max(2.0 * spacing, float(np.prod(ext) / max_cells) ** (1.0 / 3.0), 1e-12)
        dims = np.minimum(np.floor(ext / cell).astype(np.int64) + 1, 1 << 20)
        while int(np.prod(dims)) > max_cells:  # thin boxes: the volume bound above is not enough
            cell *= 1.25
            dims = np.floor(ext / cell).astype(np.int64) + 1
        q = np.minimum(((p - lo) / cell).astype(np.int64), dims - 1)
        cid = (q[:, 0] * dims[1] + q[:, 1]) * dims[2] + q[:, 2]
        self.order = np.argsort(cid, kind="stable").astype(np.int64)
        self.starts = np.zeros(int(np.prod(dims)) + 1, dtype=np.int64)
        np.cumsum(np.bincount(cid, minlength=int(np.prod(dims))), out=self.starts[1:])
        self.lo, self.cell, self.dims = lo.astype(np.float64), float(cell), dims

    def nearest(self, x: np.ndarray, reach: float) -> np.ndarray:
        """Index of the nearest point within `reach` of each row of `x`, or N where none is."""
        x = np.ascontiguousarray(x, dtype=np.float64)
        out = np.empty(x.shape[0], dtype=np.int64)
        _grid_nearest(x, self.points, self.order, self.starts, self.lo, self.cell, self.dims, float(reach),
                      self.SHELLS, out)
        rest = np.flatnonzero(out < 0)
        if rest.size:
            # Farther than SHELLS cells from every point (inside a closed surface, off an
            # open one): a grid walks many empty cells there, the KD-tree does not.
            _, out[rest] = self.tree.query(x[rest], k=1, workers=-1, distance_upper_bound=reach)
        return out

    def cell_ids(self, x: np.ndarray) -> np.ndarray:
        """Linear index of the grid cell each row of x falls in (clipped to the grid)."""
        q = np.clip(((x - self.lo) / self.cell).astype(np.int64), 0, self.dims - 1)
        cid = (q[:, 0] * self.dims[1] + q[:, 1]) * self.dims[2] + q[:, 2]
        # int32 where it fits (always, with max_cells <= 2^31): it sorts 5x faster.
        return cid.astype(np.int32) if int(np.prod(self.dims)) < 2 ** 31 else cid

    @cached_property
    def tree(self) -> cKDTree:
        return cKDTree(self.points)


@nb.njit(cache=True, nogil=True, inline="always")
def _scan_cell(x0, x1, x2, P, order, starts, cid, best, bi):
    for t in range(starts[cid], starts[cid + 1]):
        j = order[t]
        dx, dy, dz = P[j, 0] - x0, P[j, 1] - x1, P[j, 2] - x2
        dd = dx * dx + dy * dy + dz * dz
        if dd < best or (dd == best and j < bi):
            best = dd
            bi = j
    return best, bi


@nb.njit(cache=True, nogil=True, parallel=True)
def _grid_nearest(X, P, order, starts, lo, cell, dims, reach, shells, out):
    """out[q]: nearest point within reach, N if none, -1 if undecided after `shells` rings."""
    n = P.shape[0]
    d0, d1, d2 = dims[0], dims[1], dims[2]
    r_max = min(int(np.ceil(reach / cell)) + 1, shells)
    reach2 = reach * reach
    for q in nb.prange(X.shape[0]):
        x0, x1, x2 = X[q, 0], X[q, 1], X[q, 2]
        f0, f1, f2 = (x0 - lo[0]) / cell, (x1 - lo[1]) / cell, (x2 - lo[2]) / cell
        if not (np.isfinite(f0) and np.isfinite(f1) and np.isfinite(f2)):
            out[q] = n
            continue
        # The cell holding x (possibly outside the grid; its cells are then empty).
        c0 = int(np.floor(max(min(f0, d0 + r_max + 1.0), -r_max - 2.0)))
        c1 = int(np.floor(max(min(f1, d1 + r_max + 1.0), -r_max - 2.0)))
        c2 = int(np.floor(max(min(f2, d2 + r_max + 1.0), -r_max - 2.0)))
        best = np.inf
        bi = n
        for r in range(r_max + 1):
            for i in range(max(c0 - r, 0), min(c0 + r, d0 - 1) + 1):
                for j in range(max(c1 - r, 0), min(c1 + r, d1 - 1) + 1):
                    base = (i * d1 + j) * d2
                    if abs(i - c0) == r or abs(j - c1) == r:
                        for k in range(max(c2 - r, 0), min(c2 + r, d2 - 1) + 1):
                            best, bi = _scan_cell(x0, x1, x2, P, order, starts, base + k, best, bi)
                    else:
                        k = c2 - r
                        if 0 <= k < d2:
                            best, bi = _scan_cell(x0, x1, x2, P, order, starts, base + k, best, bi)
                        k = c2 + r
                        if r > 0 and 0 <= k < d2:
                            best, bi = _scan_cell(x0, x1, x2, P, order, starts, base + k, best, bi)
            # Everything outside the (2r+1)^3 block is at least r cells away from x.
            edge = r * cell
            if best <= edge * edge or edge > reach:
                break
        edge = r_max * cell
        if best < reach2 and best <= edge * edge:
            out[q] = bi
        elif edge > reach:
            out[q] = n
        else:
            out[q] = -1


# --------------------------------------------------------------------------- the Field

class MLSField(Field):
    """The weighted MLS surface of an oriented point cloud, as a Field.

    Parameters
    ----------
    cloud : PointCloud or (N, 3) float
        Points (and, if present, oriented normals used as given). Duplicates must be
        merged beforehand (`reconstruction.pipeline.preprocess` does it).
    graph : {"ksig", "delaunay", "knn"}, default "ksig"
        Proximity graph for geodesic distances and normal orientation.
    k : int or None, default None
        Graph parameter (k of the k-SIG / kNN); None: 4 for ksig, 8 for knn.
        Recommended range 2-8 for ksig.
    kernel : {"wendland", "gauss", "cubic", "tricube"}, default "wendland"
    bandwidth : "auto" or float, default "auto"
        Kernel bandwidth h in the cloud's units, or per-point automatic (Notes).
    distance : {"geodesic", "euclidean"}, default "geodesic"
    normals : (N, 3) float or None
        Oriented normals; None: the cloud's, or estimated and oriented over the graph.
    support_points : int or (N,) int, default AUTO_SUPPORT_POINTS
        Points inside the automatic support (15-80; more smooths noise more).
    domain : float, default 1.0
        The field exists (is not NaN) where the nearest point is within
        `domain` x its support radius.
    prune : bool, default True
        Remove graph edges that cross the surface (`prune_cross_edges`).
    graph_matrix : sparse matrix or None
        A prebuilt proximity graph (skips building one).
    weights : (N,) float or None
        Positive point masses multiplying the kernel weights (a point that is the mean of m
        raw samples counts m times, see `reconstruction.decimate`); None: all 1.

    Notes
    -----
    Automatic bandwidth: the support radius R_i of point i is its shortest-path
    distance through the graph to its `support_points`-th nearest point, so the
    kernel always covers about that many samples whatever the local density (a
    plane fit needs >= 3; ~30 averages out noise of a few tenths of the spacing
    while keeping features of a few spacings). R_i is then lowered to the mean over itself
    and its graph neighbours where that is smaller (spikes removed, so h varies slowly) and
    capped at MAX_SUPPORT_RATIO x the median. For compact kernels
    h_i = R_i; for the Gaussian h_i = R_i / 2.5. At a query, h(x) = (1 - a) h_p1 +
    a h_p2 with the blend a of the geodesic distance.

    Geodesic distance (DESIGN.md): p1 = nearest point of x, p2 = the graph
    neighbour of p1 whose edge passes closest to x, p0 the foot of x on that
    edge, a = |p0 - p1| / |p2 - p1|, d(x, p) = (1 - a)(d_G(p1, p) + |p0 - p1|)
    + a (d_G(p2, p) + |p0 - p2|); |p0 - x| is not added.

    References
    ----------
    J. Klein, G. Zachmann, "Point Cloud Surfaces using Geometric Proximity Graphs",
    Computers & Graphics 28(6), 2004.
    """

    def __init__(self, cloud, *, graph: str = "ksig", k: int | None = None, kernel: str = "wendland",
                 bandwidth="auto", distance: str = "geodesic", normals=None,
                 support_points: int = AUTO_SUPPORT_POINTS, domain: float = 1.0,
                 prune: bool = True, graph_matrix=None, weights=None):
        if not isinstance(cloud, PointCloud):
            cloud = PointCloud(as_points(cloud, name="cloud"))
        self.graph_kind = choice(graph, name="graph", allowed=GRAPHS)
        self.kernel = choice(kernel, name="kernel", allowed=KERNELS)
        self.distance = choice(distance, name="distance", allowed=DISTANCES)
        if k is None:
            k = {"ksig": 4, "knn": 8, "delaunay": 0}[graph]
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or (graph != "delaunay" and k < 1):
            raise ValueError(f"k must be a positive integer, got {k!r}")
        self.k = int(k)
        self.domain_factor = positive(domain, name="domain")
        pts = cloud.points
        n = pts.shape[0]
        if np.ndim(support_points) == 0:
            if isinstance(support_points, bool) or not isinstance(support_points, (int, np.integer)) \
                    or support_points < 4:
                raise ValueError(f"support_points must be an integer >= 4, got {support_points!r}")
            support_points = int(support_points)
        else:
            sp_ = np.asarray(support_points)
            if sp_.shape != (n,) or not np.issubdtype(sp_.dtype, np.integer) or sp_.min(initial=4) < 4:
                raise ValueError(f"support_points must be an integer >= 4 or ({n},) such integers")
            support_points = sp_.astype(np.int64)
        if n < 10:
            raise TooFewPointsError(f"an MLS surface needs at least 10 points, got {n}")
        self.points = pts
        self.cloud = cloud
        self.tree = cKDTree(pts)
        if graph_matrix is None:
            from . import graphs as _graphs

            graph_matrix = _graphs.proximity_graph(pts, kind=self.graph_kind, k=self.k) if graph != "delaunay" \
                else _graphs.proximity_graph(pts, kind="delaunay")
        given = cloud.normals if normals is None else as_points(normals, name="normals")
        if prune or given is None:
            from . import normals as _normals

            pca = _normals.estimate_normals(pts, graph_matrix)
            if isinstance(pca, tuple):
                pca = pca[0]
        if prune:
            graph_matrix = prune_cross_edges(graph_matrix, pts, pca)
        self.graph = graph_matrix.tocsr()
        if given is None:
            given = _normals.orient_normals(pts, pca, graph=self.graph, viewpoints=cloud.viewpoints)
        nrm = np.linalg.norm(given, axis=1, keepdims=True)
        nrm[nrm == 0] = 1.0
        self.point_normals = np.ascontiguousarray(given / nrm)
        if weights is None:
            self.masses = np.ones(n)
        else:
            self.masses = np.ascontiguousarray(np.broadcast_to(np.asarray(weights, dtype=np.float64), (n,)))
            if not (np.isfinite(self.masses).all() and (self.masses > 0).all()):
                raise ValueError("weights must be finite and positive, one per point")

        support = SUPPORT[self.kernel]
        if isinstance(bandwidth, str):
            if bandwidth != "auto":
                raise ValueError(f"bandwidth must be 'auto' or a positive number, got {bandwidth!r}")
            self.bandwidth_mode = "auto"
            if self.distance == "geodesic":
                nb_ = geodesic_neighbourhoods(self.graph, n_support=support_points)
                radius = nb_.h.copy()
            else:
                want = np.broadcast_to(np.asarray(support_points), (n,))
                kmax = int(min(want.max(), n))
                d, _ = self.tree.query(pts, k=kmax, workers=-1)
                d = d.reshape(n, kmax)
                radius = d[np.arange(n), np.minimum(want, kmax) - 1]
                nb_ = None
            # Smoothing that only lowers: a point whose support reaches farther than its
            # neighbours' on average (a sparse spot, a stray sample) is pulled back; the lists
            # of the first pass then still hold every weighted point, so no second Dijkstra.
            radius = np.minimum(self._smooth(radius), radius)
            med = float(np.median(radius[radius > 0])) if np.any(radius > 0) else 1.0
            # A stray point that survived filtering would reach across the whole cloud and blow
            # up the domain; a real density variation of MAX_SUPPORT_RATIO^2 is still followed.
            radius = np.clip(np.where(radius > 0, radius, med), None, MAX_SUPPORT_RATIO * med)
            h = radius / support
        else:
            self.bandwidth_mode = "fixed"
            h = np.full(n, positive(bandwidth, name="bandwidth"))
            radius = h * support
            nb_ = None
        self.h = h
        self.support = support
        if self.distance == "geodesic":
            # Lists to LIST_MARGIN x the radius (auto: the first pass already holds them).
            if nb_ is None:
                nb_ = geodesic_neighbourhoods(self.graph, radius=radius, margin=LIST_MARGIN)
            #: Every point within list_radius[i] (graph distance) of point i is in its list.
            self.list_radius = LIST_MARGIN * nb_.h
            self.lists = nb_._replace(h=radius)
        else:
            self.list_radius = 2.0 * LIST_MARGIN * radius
            self.lists = euclidean_neighbourhoods(pts, self.list_radius, tree=self.tree)
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        pad = float(radius.max()) * self.domain_factor
        self.bounds = AABB(lo - pad, hi + pad)
        self._kind = KERNELS[self.kernel]

    def _smooth(self, r: np.ndarray) -> np.ndarray:
        """One pass of averaging r over each point and its graph neighbours."""
        g = self.graph
        deg = np.diff(g.indptr)
        s = r + _unit(g) @ r
        return s / (deg + 1)

    # -------------------------------------------------------------- evaluation
    def evaluate(self, points) -> tuple[np.ndarray, np.ndarray]:
        """MLS value (N,) (NaN outside the domain; f < 0 inside) and fitted unit normal n(x) (N, 3)."""
        x = as_points(points)
        if x.shape[0] == 0:
            return np.empty(0), np.empty((0, 3))
        if x.shape[0] >= SORT_MIN_QUERIES:
            # Many queries in no particular order (metrics, projections, a user's samples):
            # each fit reads the lists of its nearest samples, and in random order those reads
            # miss the cache (0.77 M queries/s against 1.45 M/s in spatial order). Unless the
            # queries already come in runs within one grid cell, they are evaluated sorted by
            # cell and the results put back (1M random queries: 1.24 M/s; `bench_mls.py`).
            cid = self._grid.cell_ids(x)
            if np.count_nonzero(cid[1:] == cid[:-1]) < COHERENT_RUNS * (cid.size - 1):
                # Any order of ties will do: every query is evaluated on its own.
                order = np.argsort(cid)
                fo, no = self._evaluate(np.take(x, order, axis=0))
                f, nrm = np.empty_like(fo), np.empty_like(no)
                f[order], nrm[order] = fo, no
                return f, nrm
        return self._evaluate(x)

    def _evaluate(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        # Bounded search: beyond the largest support there is no surface, and an unbounded
        # nearest-neighbour query far from the data (e.g. the centre of a sphere) is the
        # KD-tree's worst case.
        nn = self._grid.nearest(x, self._reach)
        f = np.full(x.shape[0], np.nan)
        nrm = np.full((x.shape[0], 3), np.nan)
        near = nn < self.points.shape[0]
        if not near.all():
            if not near.any():
                return f, nrm
            fi, ni = np.empty(int(near.sum())), np.empty((int(near.sum()), 3))
            self._eval(x[near], nn[near], fi, ni)
            f[near], nrm[near] = fi, ni
            return f, nrm
        self._eval(x, nn, f, nrm)
        return f, nrm

    @cached_property
    def _grid(self) -> "PointGrid":
        return PointGrid(self.points, tree=self.tree)

    @cached_property
    def _reach(self) -> float:
        return float((self.h * self.support).max()) * self.domain_factor * (1 + 1e-9)

    @cached_property
    def _kernel_args(self):
        L = self.lists
        return (self.points, self.point_normals, self.masses, self.h, self.graph.indptr.astype(np.int64),
                self.graph.indices.astype(np.int64), L.indptr, L.indices, L.dist, self._kind, self.support,
                self.domain_factor, self.distance == "geodesic")

    def _eval(self, x, nn, f, nrm):
        _mls_eval(x, nn.astype(np.int64), *self._kernel_args, f, nrm)

    def _value(self, p):
        return self.evaluate(p)[0]

    def _gradient(self, p):
        # grad f = n(x) + (d n / dx)^T (x - a) - (d a / dx)^T n: on the surface (x - a ~ n f = 0)
        # and with a slowly varying a, the fitted normal is the gradient to first order. It costs
        # one evaluation instead of six; `central_gradient(field, p)` gives the finite-difference one.
        return self.evaluate(p)[1]

    def normal(self, points) -> np.ndarray:
        """Fitted normal n(x) of the local plane (NaN outside the domain): the MLS surface normal."""
        return self.evaluate(points)[1]

    @property
    def ray_step(self) -> float:
        return 0.5 * float(np.median(self.h)) * self.support

    @cached_property
    def band(self):
        """Narrow band for marching cubes: within the support radius of a point."""
        from .polygonize import Band

        return Band(self.points, float((self.h * self.support).max()) * self.domain_factor)

    # -------------------------------------------------------------- rays
    @cached_property
    def _occupancy(self):
        """Occupancy grid of the domain (cells within a support radius of a point)."""
        cell = 0.5 * float(np.median(self.h)) * self.support
        lo = self.bounds.lo
        shape = np.maximum(np.ceil((self.bounds.hi - lo) / cell).astype(np.int64), 1)
        grid = np.zeros(shape, dtype=bool)
        reach = int(np.ceil(float((self.h * self.support).max()) * self.domain_factor / cell))
        ijk = np.floor((self.points - lo) / cell).astype(np.int64)
        ijk = np.unique(ijk, axis=0)
        for dx in range(-reach, reach + 1):
            for dy in range(-reach, reach + 1):
                for dz in range(-reach, reach + 1):
                    if dx * dx + dy * dy + dz * dz > (reach + 1) ** 2:
                        continue
                    q = ijk + (dx, dy, dz)
                    q = q[np.all((q >= 0) & (q < shape), axis=1)]
                    grid[q[:, 0], q[:, 1], q[:, 2]] = True
        return grid, lo, cell

    def _intersect(self, o, d, t_min, t_max) -> Hits:
        """First crossing along each ray: march in steps of half an occupancy cell, evaluate the
        MLS only in occupied cells, bracket the first sign change, refine by Illinois."""
        n = o.shape[0]
        t = np.full(n, np.inf)
        grid, glo, cell = self._occupancy
        shape = np.array(grid.shape)
        tn, tf = _clip(self, o, d, t_min, t_max)
        step = 0.5 * cell
        window = 64
        active = np.flatnonzero(tf >= tn)
        start = tn.copy()
        prev_f = np.full(n, np.nan)
        prev_t = np.full(n, np.nan)
        tol = 1e-9 * self.bounds.diagonal
        while active.size:
            ts = start[active, None] + step * np.arange(window)[None, :]
            valid = ts <= tf[active, None]
            pts = o[active, None, :] + ts[..., None] * d[active, None, :]
            ijk = np.floor((pts - glo) / cell).astype(np.int64)
            inside = np.all((ijk >= 0) & (ijk < shape), axis=2) & valid
            occ = np.zeros(ts.shape, dtype=bool)
            ii = ijk[inside]
            occ[inside] = grid[ii[:, 0], ii[:, 1], ii[:, 2]]
            fs = np.full(ts.shape, np.nan)
            if occ.any():
                fs[occ] = self._value(pts[occ])
            # Prepend the last sample of the previous window so crossings at the seam are seen.
            f_all = np.concatenate([prev_f[active, None], fs], axis=1)
            t_all = np.concatenate([prev_t[active, None], ts], axis=1)
            fin = np.isfinite(f_all)
            pair = fin[:, 1:] & fin[:, :-1] & ((f_all[:, 1:] > 0) != (f_all[:, :-1] > 0))
            has = pair.any(axis=1)
            if has.any():
                rows = np.flatnonzero(has)
                j = np.argmax(pair[rows], axis=1)
                ta, tb = t_all[rows, j], t_all[rows, j + 1]
                fa, fb = f_all[rows, j], f_all[rows, j + 1]
                rays = active[rows]

                def f(tt, k):
                    r = rays[k]
                    v = self._value(o[r] + tt[:, None] * d[r])
                    return np.where(np.isnan(v), 0.0, v)

                t[rays] = illinois_many(f, ta, tb, fa, fb, xtol=tol)
            prev_f[active] = fs[:, -1]
            prev_t[active] = ts[:, -1]
            start[active] = ts[:, -1] + step
            keep = ~has & (start[active] <= tf[active])
            active = active[keep]
        return self._hits_normals(o, d, t)


def _unit(g):
    u = g.copy()
    u.data = np.ones_like(u.data)
    return u
