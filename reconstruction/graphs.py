"""Proximity graphs over point clouds (kNN, k-SIG, pruned Delaunay) as symmetric CSR matrices.

Every builder returns an (N, N) `scipy.sparse.csr_matrix`: symmetric, float64
data = Euclidean edge length, sorted column indices, no self loops and no
explicit zeros. Two coincident points joined by an edge get the length
``ZERO_LENGTH`` (1e-12) instead of 0 so that the edge survives sparse
arithmetic. Duplicate points should still be merged by the caller beforehand:
they add nothing to a graph and make the k-th neighbour distance of the k-SIG
degenerate (0 when a point has k or more copies).
"""
from __future__ import annotations

from typing import NamedTuple

import numba as nb
import numpy as np
import scipy.sparse as sp
from scipy.sparse import csgraph
from scipy.spatial import Delaunay, QhullError, cKDTree

from ._validate import as_points, choice, integer, positive
from .errors import ReconstructionError
from .knn import is_own
from .params import DEFAULT_K, GRAPHS

__all__ = ["ZERO_LENGTH", "Components", "prune_cross_edges", "as_graph", "as_tree", "as_k", "knn_query", "knn_graph", "k_sig_graph", "delaunay_graph",
           "pruned_delaunay_graph", "proximity_graph", "edges", "degree", "connected_components"]

ZERO_LENGTH = 1e-12
"""Length stored for an edge between two coincident points (0 would vanish from a CSR matrix)."""
#: `k_sig_graph` takes the candidates of its heavy points (balls too large for its grid) from
#: the KD-tree this many points at a time (~200 MB with the default 80 candidates).
HEAVY_BLOCK = 50_000



class Components(NamedTuple):
    """Connected components: `count` and `labels` (N,) int64 in [0, count)."""

    count: int
    labels: np.ndarray


# --------------------------------------------------------------------------- validation helpers

def as_k(k, *, name: str = "k") -> int:
    """A graph parameter k: an integer >= 1."""
    return integer(k, name=name, minimum=1)


def as_tree(tree, points: np.ndarray) -> cKDTree:
    if tree is None:
        return cKDTree(points)
    if not isinstance(tree, cKDTree):
        raise TypeError(f"tree must be a scipy.spatial.cKDTree built on points, got {type(tree).__name__}")
    if tree.n != points.shape[0] or tree.m != 3:
        raise ValueError(f"tree must be built on the {points.shape[0]} points, "
                         f"got a tree of shape ({tree.n}, {tree.m})")
    return tree


def as_graph(graph, *, name: str = "graph") -> sp.csr_matrix:
    if not sp.issparse(graph):
        raise TypeError(f"{name} must be a scipy.sparse matrix, got {type(graph).__name__}")
    if graph.ndim != 2 or graph.shape[0] != graph.shape[1]:
        raise ValueError(f"{name} must be square (N, N), got {graph.shape}")
    return sp.csr_matrix(graph)


def _empty(n: int) -> sp.csr_matrix:
    return sp.csr_matrix((np.empty(0), np.empty(0, np.int32), np.zeros(n + 1, np.int32)), shape=(n, n))


# --------------------------------------------------------------------------- CSR assembly

@nb.njit(cache=True, nogil=True)
def _sort_segment(idx, val, lo, hi):
    """Sort idx[lo:hi] ascending, carrying val along (insertion sort; rows are short)."""
    if hi - lo > 48:
        order = np.argsort(idx[lo:hi], kind="mergesort")
        idx[lo:hi] = idx[lo:hi][order]
        val[lo:hi] = val[lo:hi][order]
        return
    for a in range(lo + 1, hi):
        ki = idx[a]
        kv = val[a]
        b = a - 1
        while b >= lo and idx[b] > ki:
            idx[b + 1] = idx[b]
            val[b + 1] = val[b]
            b -= 1
        idx[b + 1] = ki
        val[b + 1] = kv


@nb.njit(cache=True, nogil=True, parallel=True)
def _symmetric_csr_kernel(n, ii, jj, ww):
    """Both directions of the pairs (ii, jj, ww) as CSR, rows sorted, repeated pairs merged (first kept)."""
    m = ii.shape[0]
    counts = np.zeros(n + 1, np.int64)
    for e in range(m):
        counts[ii[e] + 1] += 1
        counts[jj[e] + 1] += 1
    ptr = np.cumsum(counts)
    fill = ptr[:-1].copy()
    idx = np.empty(2 * m, np.int64)
    val = np.empty(2 * m, np.float64)
    for e in range(m):
        a = ii[e]
        b = jj[e]
        idx[fill[a]] = b
        val[fill[a]] = ww[e]
        fill[a] += 1
        idx[fill[b]] = a
        val[fill[b]] = ww[e]
        fill[b] += 1
    keep = np.zeros(n + 1, np.int64)
    for r in nb.prange(n):
        lo = ptr[r]
        hi = ptr[r + 1]
        _sort_segment(idx, val, lo, hi)
        w = lo
        for a in range(lo, hi):
            if a == lo or idx[a] != idx[a - 1]:
                idx[w] = idx[a]
                val[w] = val[a]
                w += 1
        keep[r + 1] = w - lo
    out_ptr = np.cumsum(keep)
    out_idx = np.empty(out_ptr[n], np.int32)
    out_val = np.empty(out_ptr[n], np.float64)
    for r in nb.prange(n):
        lo = ptr[r]
        o = out_ptr[r]
        for a in range(out_ptr[r + 1] - o):
            out_idx[o + a] = idx[lo + a]
            out_val[o + a] = val[lo + a]
    return out_ptr, out_idx, out_val


def _symmetric_csr(n: int, i: np.ndarray, j: np.ndarray, w: np.ndarray) -> sp.csr_matrix:
    """Symmetric CSR from unordered pairs (i != j); a pair given twice (either order) is stored once."""
    if n == 0 or i.size == 0:
        return _empty(n)
    ptr, idx, val = _symmetric_csr_kernel(n, np.ascontiguousarray(i, np.int64), np.ascontiguousarray(j, np.int64),
                                          np.ascontiguousarray(w, np.float64))
    idx_dtype = np.int32 if ptr[-1] < 2**31 else np.int64
    g = sp.csr_matrix((val, idx.astype(idx_dtype, copy=False), ptr.astype(idx_dtype)), shape=(n, n))
    g.has_sorted_indices = True
    return g


def _lengths(points: np.ndarray, i: np.ndarray, j: np.ndarray) -> np.ndarray:
    d = np.sqrt(((points[i] - points[j]) ** 2).sum(axis=1))
    return np.maximum(d, ZERO_LENGTH)


# --------------------------------------------------------------------------- kNN

def _query(tree: cKDTree, points: np.ndarray, rows: np.ndarray | None, k):
    """tree.query(points[rows]) (all points if None), issued in the tree's leaf order, answered in row order.

    Queries that are neighbours in space then run one after the other and
    share the cache: on a million random-order points that is about 4x faster
    than querying in input order.
    """
    leaf = np.asarray(tree.indices)
    if rows is None:
        order = leaf
        sub = order
    else:
        rank = np.empty(leaf.size, np.int64)
        rank[leaf] = np.arange(leaf.size)
        order = np.argsort(rank[rows], kind="stable")
        sub = rows[order]
    d, idx = tree.query(points[sub], k=k, workers=-1)
    out_d = np.empty_like(d)
    out_i = np.empty_like(idx)
    out_d[order] = d
    out_i[order] = idx
    return out_d, out_i


def knn_query(tree: cKDTree, points: np.ndarray, k: int, rows: np.ndarray | None = None):
    """The k nearest other points of points[rows] (all if None): (M, k) distances and indices, self removed.

    With coincident points the query may list a copy before the point itself,
    so self is removed by index, not by position; a row in which self did not
    appear (more than k copies) drops its last column instead.
    """
    own = np.arange(points.shape[0]) if rows is None else rows
    m = own.size
    if is_own(tree, points):
        d, idx = tree.own_knn(k + 1, rows)
    else:
        d, idx = _query(tree, points, rows, k + 1)
    d = d.reshape(m, k + 1)
    idx = idx.reshape(m, k + 1)
    is_self = idx == own[:, None]
    missing = ~is_self.any(axis=1)
    is_self[missing, -1] = True
    keep = ~is_self
    return d[keep].reshape(m, k), idx[keep].reshape(m, k).astype(np.int64)


def knn_graph(points, k: int = 8, *, tree=None, box=None) -> sp.csr_matrix:
    """Symmetrised k-nearest-neighbour graph: edge (i, j) iff j is among the k nearest of i or i of j.

    Parameters
    ----------
    points : (N, 3) float
        Points; duplicates should be merged beforehand (an edge between two
        coincident points gets the length ``ZERO_LENGTH``).
    k : int, default 8
        Neighbours per point, not counting the point itself; clipped to N - 1.
        Recommended range 6-16.
    tree : scipy.spatial.cKDTree or None
        A tree already built on `points` (saves its construction).
    box : (lo, hi) pair of (3,) arrays, optional
        `points` are all the points of a larger cloud inside this box (a tile
        and its halo, `reconstruction.tiles`): a point keeps the edges to its
        neighbours no farther than the box's nearest face only, since a nearer
        point of the whole cloud may lie beyond it (see `box_margin`).

    Returns
    -------
    graph : (N, N) scipy.sparse.csr_matrix
        Symmetric, data = Euclidean edge length, no self loops. Every point has
        degree >= k (when N > k and no `box`).

    Raises
    ------
    TypeError
        If `k` is not an integer or `tree` not a cKDTree.
    ValueError
        If `points` is not (N, 3) finite, `k` < 1 or `tree` was built on other points.
    """
    p = as_points(points, name="points")
    k = as_k(k)
    n = p.shape[0]
    if n < 2:
        return _empty(n)
    k = min(k, n - 1)
    tree = as_tree(tree, p)
    d, idx = knn_query(tree, p, k)
    rows = np.repeat(np.arange(n, dtype=np.int64), k)
    cols, d = idx.ravel(), d.ravel()
    if box is not None:
        sure = d <= np.repeat(box_margin(p, box), k)
        rows, cols, d = rows[sure], cols[sure], d[sure]
    return _symmetric_csr(n, rows, cols, np.maximum(d, ZERO_LENGTH))


def box_margin(points: np.ndarray, box) -> np.ndarray:
    """(N,) distance from each point to the nearest face of `box` = (lo, hi), 0 outside it.

    `points` being every point of a larger cloud inside the box, a point's neighbours within
    its margin are its neighbours in the whole cloud; beyond it they may not be: the points
    at the edge of a tile's halo see only half their neighbourhood, and their k-th neighbour
    distance comes out as large as an outlier's (26 median radii on a 200k-point scan in
    8 tiles), so without the margin they join points deep inside the tile by edges the
    whole cloud's graph does not have."""
    lo, hi = (np.asarray(b, dtype=np.float64).reshape(3) for b in box)
    return np.maximum(np.min(np.minimum(points - lo, hi - points), axis=1), 0.0)


# --------------------------------------------------------------------------- k-SIG

_HASH_MUL = np.uint64(0x9E3779B97F4A7C15)


@nb.njit(cache=True, nogil=True)
def _hash_build(cell_keys, bits):
    """Open-addressing table (size 2**bits) from cell key to cell number; empty slots hold -1."""
    size = 1 << bits
    table_keys = np.full(size, -1, np.int64)
    table_vals = np.full(size, -1, np.int64)
    mask = np.uint64(size - 1)
    shift = np.uint64(64 - bits)
    for c in range(cell_keys.shape[0]):
        key = cell_keys[c]
        slot = np.int64(((np.uint64(key) * _HASH_MUL) >> shift) & mask)
        while table_keys[slot] != -1:
            slot = (slot + 1) & (size - 1)
        table_keys[slot] = key
        table_vals[slot] = c
    return table_keys, table_vals


@nb.njit(cache=True, nogil=True, inline="always")
def _hash_find(table_keys, table_vals, bits, key):
    size = table_keys.shape[0]
    slot = np.int64(((np.uint64(key) * _HASH_MUL) >> np.uint64(64 - bits)) & np.uint64(size - 1))
    while True:
        k = table_keys[slot]
        if k == key:
            return table_vals[slot]
        if k == -1:
            return -1
        slot = (slot + 1) & (size - 1)


@nb.njit(cache=True, nogil=True, parallel=True)
def _ksig_grid(ps, rs, ids, origin, h, dims, table_keys, table_vals, bits, cell_start, active, cap, count_only,
               offsets, out_i, out_j, out_d):
    """Owned k-SIG edges of the `active` points by a uniform-grid search of radius 2 r_i.

    Works on the points sorted by cell (`ps`, `rs`; `ids` their original
    indices), so that neighbouring queries touch neighbouring memory. Point i
    owns the pair (i, j) iff r_i > r_j, or r_i == r_j and id_i < id_j; every
    k-SIG edge then has exactly one owner, and the owner finds it within 2 r_i
    because |p_i - p_j| <= r_i + r_j <= 2 r_i. With `count_only` the kernel
    returns, per active point, the number of other points within 2 r_i
    (`ball`) and of owned edges (`owned`); a point whose ball holds more than
    `cap` points gets ball = cap + 1 and is left to the caller (KD-tree).
    Otherwise it writes the owned edges (original indices) at `offsets`.
    """
    m = active.shape[0]
    ball = np.zeros(m, np.int64)
    owned = np.zeros(m, np.int64)
    ny = dims[1]
    nz = dims[2]
    for a in nb.prange(m):
        i = active[a]
        xi = ps[i, 0]
        yi = ps[i, 1]
        zi = ps[i, 2]
        ri = rs[i]
        idi = ids[i]
        rad = 2.0 * ri
        reach = rad * (1.0 + 1e-9) + 1e-300
        lx = max(0, int(np.floor((xi - reach - origin[0]) / h)))
        hx = min(dims[0] - 1, int(np.floor((xi + reach - origin[0]) / h)))
        ly = max(0, int(np.floor((yi - reach - origin[1]) / h)))
        hy = min(dims[1] - 1, int(np.floor((yi + reach - origin[1]) / h)))
        lz = max(0, int(np.floor((zi - reach - origin[2]) / h)))
        hz = min(dims[2] - 1, int(np.floor((zi + reach - origin[2]) / h)))
        nb_ball = 0
        nb_own = 0
        w = 0 if count_only else offsets[a]
        over = False
        for cx in range(lx, hx + 1):
            for cy in range(ly, hy + 1):
                for cz in range(lz, hz + 1):
                    c = _hash_find(table_keys, table_vals, bits, (cx * ny + cy) * nz + cz)
                    if c < 0:
                        continue
                    for j in range(cell_start[c], cell_start[c + 1]):
                        if j == i:
                            continue
                        dx = xi - ps[j, 0]
                        dy = yi - ps[j, 1]
                        dz = zi - ps[j, 2]
                        d = np.sqrt(dx * dx + dy * dy + dz * dz)
                        if d <= rad:
                            nb_ball += 1
                        rj = rs[j]
                        if d <= ri + rj and (ri > rj or (ri == rj and idi < ids[j])):
                            if not count_only:
                                out_i[w] = idi
                                out_j[w] = ids[j]
                                out_d[w] = d
                                w += 1
                            nb_own += 1
                    if count_only and nb_ball > cap:
                        over = True
                        break
                if over:
                    break
            if over:
                break
        ball[a] = cap + 1 if over else nb_ball
        owned[a] = nb_own
    return ball, owned


def _grid(points: np.ndarray, h: float):
    """Sort points into cubic cells of side h.

    Returns (origin, h, dims, cell_keys, cell_start, order): the cells that
    hold points, by increasing linear key, the points of cell c being
    order[cell_start[c]:cell_start[c + 1]].
    """
    origin = points.min(axis=0)
    extent = points.max(axis=0) - origin
    # at most 2e5 cells per axis keeps the linear cell key far inside int64 (cells are stored sparsely)
    h = max(h, float(extent.max()) / 2e5, 1e-300)
    dims = np.floor(extent / h).astype(np.int64) + 1
    c = np.floor((points - origin) / h).astype(np.int64)
    np.minimum(c, dims - 1, out=c)
    keys = (c[:, 0] * dims[1] + c[:, 1]) * dims[2] + c[:, 2]
    order = np.argsort(keys, kind="stable")
    sk = keys[order]
    first = np.flatnonzero(np.r_[True, sk[1:] != sk[:-1]])
    cell_keys = sk[first]
    cell_start = np.r_[first, sk.size].astype(np.int64)
    return origin, h, dims, cell_keys, cell_start, order.astype(np.int64)


def k_sig_graph(points, k: int = 4, *, tree=None, max_candidates: int | None = None,
                cell: float | None = None, box=None) -> sp.csr_matrix:
    """k-th order sphere-of-influence graph (k-SIG): edge (i, j) iff |p_i - p_j| <= r_i + r_j.

    Parameters
    ----------
    points : (N, 3) float
        Points; duplicates should be merged beforehand. When a point has k or
        more copies its r_i is 0 and it connects to its copies only.
    k : int, default 4
        r_i is the distance from p_i to its k-th nearest other point; k = 1 is
        the classic sphere-of-influence graph. Clipped to N - 1. Recommended
        range 2-8 (the lecture shows 1-, 2- and 3-SIGs). With 4, a surface
        sample gets about 16 edges per point, up to about 4 spacings long
        (r_i is about 1.1 spacings): it connects a noisy scan reliably, and
        it does join sheets 2.5-3 spacings apart by a few hundred edges per
        8000 points (`orient_normals` copes with such edges; the MLS
        pruning of edges across the surface removes them).
    tree : scipy.spatial.cKDTree or None
        A tree already built on `points`.
    max_candidates : int or None, default None = max(64, 16 (k + 1))
        The most points a point examines for the edges it owns (see Notes).
        The graph is exact as long as no ball B(p_i, 2 r_i) holds more than
        this many other points; on a surface sample a ball holds about
        4 (k + 1) points, in a volume about 8 (k + 1).
    cell : float, optional
        The grid cell instead of 2 median(r) (see Notes).
    box : (lo, hi) pair of (3,) arrays, optional
        `points` are all the points of a larger cloud inside this box (a tile
        and its halo): r_i is clipped to p_i's distance to the box's nearest
        face (`box_margin`), the farthest its k-th neighbour in the whole
        cloud is sure to be seen. A point whose ball lies inside the box then
        gets the whole cloud's edges exactly.

    Returns
    -------
    graph : (N, N) scipy.sparse.csr_matrix
        Symmetric, data = Euclidean edge length, no self loops.

    Raises
    ------
    TypeError
        If `k` or `max_candidates` is not an integer, or `tree` not a cKDTree.
    ValueError
        If `points` is not (N, 3) finite, `k` or `max_candidates` < 1, or
        `tree` was built on other points.

    Notes
    -----
    Every edge is found exactly once, by its owner: the endpoint with the
    larger r (the lower index on a tie), because |p_i - p_j| <= r_i + r_j <=
    2 r_i. The owner searches the ball of radius 2 r_i in a uniform grid of
    cell size 2 median(r) (numba, parallel over points, hashed cells). An
    outlier far from the cloud has a huge r_i and a ball holding much of the
    cloud, so a point whose ball holds more than `max_candidates` points (or
    whose r_i exceeds the grid cell, 2 median(r)) examines only its `max_candidates`
    nearest neighbours (KD-tree query) for the edges it owns: it keeps its
    short edges and loses the excess long ones, which bounds time and memory
    by O(N max_candidates). Edges owned by the other endpoint are unaffected.
    `cell` sets the grid cell instead of 2 median(r): a piece of a larger cloud (a tile,
    `reconstruction.tiles`) passes the whole cloud's, so that every tile takes the same
    points down the KD-tree path and finds the same edges.

    References
    ----------
    Klein, J. and Zachmann, G. (2004). Point cloud surfaces using geometric
    proximity graphs. Computers & Graphics 28(6).
    """
    p = as_points(points, name="points")
    k = as_k(k)
    cap = max(64, 16 * (k + 1)) if max_candidates is None else as_k(max_candidates, name="max_candidates")
    n = p.shape[0]
    if n < 2:
        return _empty(n)
    k = min(k, n - 1)
    tree = as_tree(tree, p)
    # The (k+1)-th counts the point itself: the k-th other point.
    if is_own(tree, p):
        r = tree.own_knn(k + 1)[0][:, k]
    else:
        r = _query(tree, p, None, [k + 1])[0].reshape(n)
    if box is not None:  # r is exact where it is within the margin, else too large: clipped
        r = np.minimum(r, box_margin(p, box))
    r = np.ascontiguousarray(r)
    r_med = float(np.median(r))
    r_max = float(r.max())
    h = 2.0 * r_med if r_med > 0 else (r_max if r_max > 0 else 1.0)
    if cell is not None and cell > 0:
        h = float(cell)
    origin, h, dims, cell_keys, cell_start, order = _grid(p, h)
    ps = np.ascontiguousarray(p[order])
    rs = np.ascontiguousarray(r[order])
    bits = max(4, int(np.ceil(np.log2(2 * cell_keys.size))))
    table_keys, table_vals = _hash_build(cell_keys, bits)
    # a ball spanning more than 3 cells per axis goes to the KD-tree path
    huge = 2.0 * rs > 2.0 * h
    active = np.flatnonzero(~huge).astype(np.int64)
    none_i = np.empty(0, np.int64)
    none_d = np.empty(0, np.float64)
    ball, owned = _ksig_grid(ps, rs, order, origin, h, dims, table_keys, table_vals, bits, cell_start, active, cap,
                             True, np.zeros(active.size, np.int64), none_i, none_i, none_d)
    over = ball > cap
    grid_pts = active[~over]
    offsets = np.concatenate([[0], np.cumsum(owned[~over])]).astype(np.int64)
    gi = np.empty(offsets[-1], np.int64)
    gj = np.empty(offsets[-1], np.int64)
    gd = np.empty(offsets[-1], np.float64)
    if grid_pts.size:
        _ksig_grid(ps, rs, order, origin, h, dims, table_keys, table_vals, bits, cell_start, grid_pts, cap, False,
                   offsets[:-1], gi, gj, gd)
    heavy = order[np.concatenate([np.flatnonzero(huge), active[over]])]
    parts_i, parts_j, parts_d = [gi], [gj], [gd]
    kc = min(cap, n - 1)
    # In blocks: each heavy point holds kc candidates in six arrays (~50 bytes each) until its
    # edges are picked. A LiDAR tile's far ground, sparser than the whole cloud's grid cell
    # (`cell`), is heavy throughout: 1M such points at once took 4 GB.
    for s in range(0, heavy.size, HEAVY_BLOCK):
        part = heavy[s:s + HEAVY_BLOCK]
        d, idx = knn_query(tree, p, kc, part)
        i = np.repeat(part, kc)
        j = idx.ravel()
        d = d.ravel()
        ri, rj = r[i], r[j]
        own = (d <= ri + rj) & ((ri > rj) | ((ri == rj) & (i < j)))
        parts_i.append(i[own])
        parts_j.append(j[own])
        parts_d.append(d[own])
    ii = np.concatenate(parts_i)
    jj = np.concatenate(parts_j)
    dd = np.maximum(np.concatenate(parts_d), ZERO_LENGTH)
    return _symmetric_csr(n, ii, jj, dd)


# --------------------------------------------------------------------------- Delaunay

_QHULL_EXACT = "Qbb Qc Qz Q12"
_QHULL_JOGGLE = "QJ Qbb"


def delaunay_graph(points, *, qhull_options: str | None = None) -> sp.csr_matrix:
    """Edges of the 3D Delaunay tetrahedralisation (unpruned) as a symmetric CSR graph.

    Parameters
    ----------
    points : (N, 3) float
        Points; duplicates should be merged beforehand.
    qhull_options : str or None, default None
        None: ``"Qbb Qc Qz Q12"`` (exact input), rerun with joggled input
        ``"QJ Qbb"`` when qhull fails (all points coplanar or collinear) or
        leaves a point out of the tetrahedralisation (a duplicate, or a point
        qhull judged coplanar). A string is passed to qhull as is.

    Returns
    -------
    graph : (N, N) scipy.sparse.csr_matrix
        Symmetric, data = edge length. N < 5 (qhull needs 5 points in 3D): the
        complete graph, which is the Delaunay graph of <= 4 points in general
        position (one tetrahedron); N <= 1: no edges.

    Raises
    ------
    ValueError
        If `points` is not (N, 3) finite.
    ReconstructionError
        If qhull fails even on joggled input.
    """
    p = as_points(points, name="points")
    n = p.shape[0]
    if n < 2:
        return _empty(n)
    if n < 5:
        i, j = np.triu_indices(n, 1)
        return _symmetric_csr(n, i, j, _lengths(p, i, j))
    if qhull_options is not None and not isinstance(qhull_options, str):
        raise TypeError(f"qhull_options must be a string or None, got {type(qhull_options).__name__}")
    return _delaunay_csr(p, _delaunay_simplices(p, qhull_options))


def _delaunay_simplices(p: np.ndarray, options: str | None) -> np.ndarray:
    if options is not None:
        try:
            return Delaunay(p, qhull_options=options).simplices
        except QhullError as exc:
            raise ReconstructionError(f"qhull failed with options {options!r}: {str(exc).splitlines()[0]}") from exc
    try:
        tri = Delaunay(p, qhull_options=_QHULL_EXACT)
        if tri.coplanar.shape[0] == 0:
            return tri.simplices
    except QhullError:
        pass
    try:
        return Delaunay(p, qhull_options=_QHULL_JOGGLE).simplices
    except QhullError as exc:
        raise ReconstructionError(f"qhull failed even on joggled input: {str(exc).splitlines()[0]}") from exc


#: `pruned_delaunay_graph` keeps an edge only where some empty ball through its two ends has a
#: radius of at most this many times the smaller end's spacing s (its k-th neighbour distance).
WITNESS_FACTOR = 4.0
#: `pruned_delaunay_graph` triangulates each point moved by this many times its spacing s.
JITTER = 1e-6
#: Tetrahedra handled at a time by `pruned_delaunay_graph` (its per-tetrahedron arrays: ~100 MB).
TET_BLOCK = 1_000_000
_TET_EDGES = np.array([[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]])
# The two vertices of a tetrahedron off each of its edges (the faces through that edge).
_TET_OFF = np.array([[2, 3], [1, 3], [1, 2], [0, 3], [0, 2], [0, 1]])


def pruned_delaunay_graph(points, *, factor: float = 1.5, k: int = 6, tree=None,
                          qhull_options: str | None = None, witness: float = WITNESS_FACTOR,
                          box=None) -> sp.csr_matrix:
    """Delaunay graph without the edges that are long against the local spacing, or that only a
    ball far larger than it witnesses.

    Parameters
    ----------
    points : (N, 3) float
        Points; duplicates should be merged beforehand.
    factor : float, default 1.5
        Keep (i, j) only if |p_i - p_j| <= factor * min(s_i, s_j). Recommended
        range 1.25-2.5 (see Notes).
    k : int, default 6
        s_i is the distance from p_i to its k-th nearest other point (clipped
        to N - 1). Recommended range 4-8.
    tree : scipy.spatial.cKDTree or None
        A tree already built on `points`.
    qhull_options : str or None, default None
        As in `delaunay_graph`.
    witness : float, default `WITNESS_FACTOR` (4)
        Keep (i, j) only if a ball with p_i and p_j on its sphere, no point inside
        and a radius <= witness * min(s_i, s_j) exists (see Notes). ``np.inf``: every
        Delaunay edge that passes the length rule (not box-exact).
    box : (lo, hi), optional
        `points` are the part of a larger cloud inside this box (a tile and its halo):
        keep only the edges whose spacings and witness ball lie inside the box, which the
        whole cloud's graph has too (see Notes).

    Returns
    -------
    graph : (N, N) scipy.sparse.csr_matrix
        Symmetric, data = edge length. N < 5: the complete graph pruned by the
        length rule (see `delaunay_graph`).

    Raises
    ------
    TypeError, ValueError
        If `factor` or `witness` is not a positive number, `k` not an integer >= 1,
        or `points` not (N, 3) finite.
    ReconstructionError
        If qhull fails even on joggled input.

    Notes
    -----
    The tetrahedra of a surface sample fill the solid, so a point's Delaunay
    edges include chords through it and across thin parts; on a noisy sphere
    more than half of them are not surface edges, so the median Delaunay edge
    length is no measure of the spacing (a rule of 2 x the median keeps
    edges 10 spacings long and 10 000 edges across a plate 2.5 spacings
    thick, sampled by 8000 points). The nearest-neighbour distance is no
    better: in a random sample it is often far below the spacing (a tenth of
    the points have their nearest neighbour closer than 0.4 times the typical
    one), and min(s_i, s_j) would cut such a point off. The distance to the
    6th nearest neighbour is stable (about 1.35 spacings on a surface) and
    1.5 times it keeps the surface edges: on noisy spheres, tori, plates and
    shells of 3000-8000 points each sheet stays connected (but for a handful
    of stray points), keeps about 8 edges per point, and a gap of 3
    spacings is crossed by fewer than 10 edges (a 4-SIG: several hundred;
    a plate 2.5 spacings thick: 270 against 4800). Taking the
    min of the two ends makes the rule symmetric and strict: an edge must be
    short at both ends. With factor = 2 and k = 4 the pruned graph is a
    subgraph of the 4-SIG (|p_i - p_j| <= 2 min(r_i, r_j) <= r_i + r_j).

    The witness rule makes the graph local. (i, j) is a Delaunay edge iff some
    ball with both on its sphere holds no point; the smallest such ball is the
    diametral ball of the edge (when that is empty: a Gabriel edge), or the
    circumball of a Delaunay triangle through the edge (its Voronoi edge crosses
    the edge's Voronoi face), or the circumsphere of a Delaunay tetrahedron
    through it (a corner of that face): the distance to p_i is convex over the
    face, so its minimum is at one of those. Without a bound on that radius,
    whether two points near each other are joined can depend on points
    arbitrarily far away: on a nearly flat patch four nearly cocircular samples
    make one diagonal or the other, and only huge balls, grazing the sheet,
    witness it. A tile of a larger cloud then makes such an edge where the
    whole cloud has a point inside every witness (another sheet beyond the
    tile's box), and no finite halo bounds that. With the radius bounded, an
    edge is decided by the points within 2 * witness * s_i of p_i, and a ball
    inside the box holds the same points in the box's part as in the whole cloud
    (so `box` gives the whole cloud's edges, never one it lacks). Measured over
    the Delaunay edges that pass the length rule (the radius over min(s_i, s_j)
    has a median of 0.5): witness = 4 drops 0.2 % of a noisy sphere's, 0.9 %
    of a torus' and 5 % of a 4-view range scan (grid-like rows, many cocircular
    quads), nearly all of them diagonals of such quads; each sheet stays as
    connected (benchmarks/results/delaunay_witness.md).

    Noise-free samples of planes (a CAD part's faces) are degenerate: qhull took
    a minute on 25k such points, and what it makes of four coplanar points is
    arbitrary (flat tetrahedra, edges no empty ball witnesses: 11 % of a
    noise-free plate's). So the points are triangulated moved by `JITTER` x s_i,
    in a direction hashed from their own coordinates (the same in a tile as in
    the whole cloud, which qhull's random joggle is not): 0.8 s on those 25k,
    and the witness rule, taken on the points themselves, drops the arbitrary
    edges; the graph it leaves is the one of the exact triangulation to within
    a few edges in 60 000.
    """
    factor = positive(factor, name="factor")
    witness = np.inf if witness == np.inf else positive(witness, name="witness")
    k = as_k(k)
    p = as_points(points, name="points")
    n = p.shape[0]
    if n < 5:
        g = delaunay_graph(p, qhull_options=qhull_options)
        if g.nnz == 0:
            return g
        s = _query(as_tree(tree, p), p, None, [min(k, n - 1) + 1])[0].reshape(n)
        rows = np.repeat(np.arange(n), np.diff(g.indptr))
        return _filter_entries(g, g.data <= factor * np.minimum(s[rows], s[g.indices]))
    if qhull_options is not None and not isinstance(qhull_options, str):
        raise TypeError(f"qhull_options must be a string or None, got {type(qhull_options).__name__}")
    tree = as_tree(tree, p)
    s = _query(tree, p, None, [min(k, n - 1) + 1])[0].reshape(n)
    margin = None if box is None else box_margin(p, box)
    box = None if box is None else tuple(np.asarray(b, dtype=np.float64).reshape(3) for b in box)
    # qhull on points moved by JITTER * s_i in a direction hashed from their own coordinates:
    # in general position (a CAD part's exactly planar faces made exact qhull take 60 s on 25k
    # points, joggled 1.2 s) and the same in a tile as in the whole cloud, which qhull's own
    # joggle (QJ, random) is not. The witnesses are taken on the points themselves.
    simplices = _delaunay_simplices(p + _jitter(p, JITTER * s), qhull_options).astype(np.int64)
    g = _delaunay_csr(p, simplices)
    # The candidates: each Delaunay edge once (i < j), in key order i * n + j (CSR order).
    rows = np.repeat(np.arange(n, dtype=np.int64), np.diff(g.indptr))
    cols = g.indices.astype(np.int64)
    up = cols > rows
    rows, cols, length = rows[up], cols[up], g.data[up]
    small = np.minimum(s[rows], s[cols])
    ok = length <= factor * small
    if margin is not None:  # both spacings from neighbourhoods inside the box
        ok &= (s[rows] <= margin[rows]) & (s[cols] <= margin[cols])
    rows, cols, length, small = rows[ok], cols[ok], length[ok], small[ok]
    if np.isfinite(witness):
        keep = _witnessed(p, s, box, tree, simplices, rows, cols, length, witness * small, witness)
        rows, cols, length = rows[keep], cols[keep], length[keep]
    return _symmetric_csr(n, rows, cols, length)


def _delaunay_csr(p: np.ndarray, simplices: np.ndarray) -> sp.csr_matrix:
    pairs = simplices[:, _TET_EDGES.ravel()].reshape(-1, 2)
    i = pairs[:, 0].astype(np.int64)
    j = pairs[:, 1].astype(np.int64)
    # duplicates (each edge belongs to several tetrahedra) are merged in the CSR assembly
    return _symmetric_csr(p.shape[0], i, j, _lengths(p, i, j))


def _witnessed(p, s, box, tree, simplices, rows, cols, length, limit, witness) -> np.ndarray:
    """(E,) bool: which candidate edges (rows < cols, sorted by rows * n + cols) have an empty
    ball through both ends of radius <= limit, inside `box` if one is given (see
    `pruned_delaunay_graph`): a tetrahedron's circumsphere, the diametral ball, a triangle's
    circumball, cheapest first."""
    n = p.shape[0]
    key = rows * n + cols
    done = np.zeros(key.size, bool)
    if key.size == 0:
        return done

    def inside(centre, radius):
        return np.ones(radius.size, bool) if box is None else box_margin(centre, box) >= radius

    # 1. circumspheres of the tetrahedra through the edge (always empty)
    for t0 in range(0, simplices.shape[0], TET_BLOCK):
        tets = simplices[t0:t0 + TET_BLOCK]
        centre, radius = _circumsphere(p, tets)
        near = np.flatnonzero(radius <= witness * s[tets].max(axis=1))  # else above its edges' limits
        near = near[inside(centre[near], radius[near])]
        tets, radius = tets[near], radius[near]
        a, b = tets[:, _TET_EDGES[:, 0]], tets[:, _TET_EDGES[:, 1]]
        pos, hit = _find(key, np.minimum(a, b) * n + np.maximum(a, b))
        hit &= radius[:, None] <= limit[pos]
        done[pos[hit]] = True
    # 2. the diametral ball (Gabriel), for the rest
    rest = np.flatnonzero(~done)
    if rest.size:
        mid = 0.5 * (p[rows[rest]] + p[cols[rest]])
        half = 0.5 * length[rest]
        d, idx = tree.query(mid, k=3, workers=-1)
        own = (idx == rows[rest, None]) | (idx == cols[rest, None])
        empty = np.where(own, np.inf, d).min(axis=1) >= half * (1.0 - 1e-12)
        done[rest[empty & inside(mid, half)]] = True
    # 3. circumballs of the triangles through the edge, for the rest
    rest = np.flatnonzero(~done)
    if rest.size == 0:
        return done
    rest_key = key[rest]
    for t0 in range(0, simplices.shape[0], TET_BLOCK):
        tets = simplices[t0:t0 + TET_BLOCK]
        a, b = tets[:, _TET_EDGES[:, 0]], tets[:, _TET_EDGES[:, 1]]
        pos, hit = _find(rest_key, np.minimum(a, b) * n + np.maximum(a, b))
        t, e = np.nonzero(hit)
        if t.size == 0:
            continue
        # each open edge with the two faces of its tetrahedron through it: (edge, third vertex)
        t, e = np.repeat(t, 2), np.repeat(e, 2)
        third = tets[t, _TET_OFF[e, np.tile([0, 1], t.size // 2)]]
        face = np.column_stack([a[t, e], b[t, e], third])
        centre, radius = _circumcircle(p, face)
        edge = rest[pos[t, e]]
        ok = (radius <= limit[edge]) & inside(centre, radius)
        face, centre, radius, edge = face[ok], centre[ok], radius[ok], edge[ok]
        if edge.size == 0:
            continue
        d, idx = tree.query(centre, k=4, workers=-1)
        own = (idx == face[:, [0]]) | (idx == face[:, [1]]) | (idx == face[:, [2]])
        empty = np.where(own, np.inf, d).min(axis=1) >= radius * (1.0 - 1e-12)
        done[edge[empty]] = True
    return done


def _jitter(p: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """(N, 3) offsets in [-scale, scale), each a function of its point's coordinates only (their
    float64 bits, mixed by splitmix64): a point gets the same offset in any subset of the cloud."""
    bits = np.ascontiguousarray(p, dtype=np.float64).view(np.uint64)
    h = (bits[:, 0] * np.uint64(0x9E3779B97F4A7C15)) ^ (bits[:, 1] * np.uint64(0xC2B2AE3D27D4EB4F)) \
        ^ (bits[:, 2] * np.uint64(0x165667B19E3779F9))
    out = np.empty(p.shape)
    for a in range(3):
        z = h + np.uint64((0x9E3779B97F4A7C15 * (a + 1)) % 2**64)
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        z ^= z >> np.uint64(31)
        out[:, a] = (z >> np.uint64(11)).astype(np.float64) * 2.0 ** -52 - 1.0
    return out * np.asarray(scale, dtype=np.float64).reshape(-1, 1)


def _find(sorted_keys: np.ndarray, keys: np.ndarray):
    """Positions of `keys` in `sorted_keys` (clipped) and whether each is there."""
    pos = np.minimum(np.searchsorted(sorted_keys, keys), sorted_keys.size - 1)
    return pos, sorted_keys[pos] == keys


def _circumsphere(p: np.ndarray, tets: np.ndarray):
    """Centres (M, 3) and radii (M,) of the tetrahedra's circumspheres; a flat one: inf."""
    o = p[tets[:, 0]]
    a, b, c = p[tets[:, 1]] - o, p[tets[:, 2]] - o, p[tets[:, 3]] - o
    bc, ca, ab = np.cross(b, c), np.cross(c, a), np.cross(a, b)
    det = 2.0 * np.einsum("ij,ij->i", a, bc)
    num = (np.einsum("ij,ij->i", a, a)[:, None] * bc + np.einsum("ij,ij->i", b, b)[:, None] * ca
           + np.einsum("ij,ij->i", c, c)[:, None] * ab)
    return _centre_radius(o, num, det)


def _circumcircle(p: np.ndarray, faces: np.ndarray):
    """Centres (M, 3) and radii (M,) of the triangles' circumcircles; a degenerate one: inf."""
    o = p[faces[:, 0]]
    a, b = p[faces[:, 1]] - o, p[faces[:, 2]] - o
    axb = np.cross(a, b)
    det = 2.0 * np.einsum("ij,ij->i", axb, axb)
    num = np.cross(np.einsum("ij,ij->i", a, a)[:, None] * b - np.einsum("ij,ij->i", b, b)[:, None] * a, axb)
    return _centre_radius(o, num, det)


def _centre_radius(o, num, det):
    with np.errstate(divide="ignore", invalid="ignore"):
        off = num / det[:, None]
    radius = np.sqrt(np.einsum("ij,ij->i", off, off))
    bad = ~np.isfinite(radius)
    radius[bad] = np.inf
    off[bad] = 0.0
    return o + off, radius


def _filter_entries(g: sp.csr_matrix, keep: np.ndarray) -> sp.csr_matrix:
    rows = np.repeat(np.arange(g.shape[0]), np.diff(g.indptr))
    ptr = np.concatenate([[0], np.cumsum(np.bincount(rows[keep], minlength=g.shape[0]))])
    out = sp.csr_matrix((g.data[keep], g.indices[keep], ptr.astype(g.indices.dtype)), shape=g.shape)
    out.has_sorted_indices = True
    return out


# --------------------------------------------------------------------------- dispatch and helpers

def proximity_graph(points, kind: str = "ksig", *, k: int | None = None, tree=None,
                    factor: float = 1.5, cell: float | None = None, box=None) -> sp.csr_matrix:
    """The proximity graph of `kind` over `points`.

    Parameters
    ----------
    points : (N, 3) float
    kind : {"ksig", "knn", "delaunay"}, default "ksig"
        `k_sig_graph`, `knn_graph` or `pruned_delaunay_graph` (`params.GRAPHS`).
    k : int or None, default None
        None: the kind's default, `params.DEFAULT_K` (4 for "ksig", 8 for "knn", 6 for
        "delaunay", where it sets the spacing s_i of the pruning rule).
    tree : scipy.spatial.cKDTree or None
        A tree built on `points`.
    factor : float, default 1.5
        Pruning factor of "delaunay"; ignored by the others.
    cell : float, optional
        The grid cell of "ksig" (`k_sig_graph`); ignored by the others.
    box : (lo, hi), optional
        `points` are the part of a larger cloud inside this box: only the edges the
        whole cloud's graph has too (`k_sig_graph`, `knn_graph`, `pruned_delaunay_graph`).

    Returns
    -------
    graph : (N, N) scipy.sparse.csr_matrix

    Raises
    ------
    ValueError
        If `kind` is not one of the allowed kinds (the message lists them).
    """
    choice(kind, name="kind", allowed=GRAPHS)
    k = DEFAULT_K[kind] if k is None else k
    if kind == "delaunay":
        return pruned_delaunay_graph(points, factor=factor, k=k, tree=tree, box=box)
    if kind == "knn":
        return knn_graph(points, k, tree=tree, box=box)
    return k_sig_graph(points, k, tree=tree, cell=cell, box=box)


def edges(graph) -> np.ndarray:
    """The edges of a symmetric graph as an (E, 2) int64 array with i < j, sorted by (i, j)."""
    g = as_graph(graph)
    rows = np.repeat(np.arange(g.shape[0], dtype=np.int64), np.diff(g.indptr))
    cols = g.indices.astype(np.int64)
    upper = cols > rows
    out = np.column_stack([rows[upper], cols[upper]])
    if not g.has_sorted_indices:
        out = out[np.lexsort((out[:, 1], out[:, 0]))]
    return np.ascontiguousarray(out)


def degree(graph) -> np.ndarray:
    """Number of stored neighbours of each node, (N,) int64."""
    g = as_graph(graph)
    return np.diff(g.indptr).astype(np.int64)


def connected_components(graph) -> Components:
    """Connected components of an undirected graph (scipy.sparse.csgraph) as `Components(count, labels)`."""
    g = as_graph(graph)
    count, labels = csgraph.connected_components(g, directed=False)
    return Components(int(count), labels.astype(np.int64))


def prune_cross_edges(graph, points: np.ndarray, normals: np.ndarray, *, max_cos: float = 0.5,
                      max_cos_one: float = 0.8, gap: np.ndarray | None = None):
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

    `gap` (N,) float, optional: at a point whose neighbourhood is two close sheets this far
    apart (`bandwidth.sheet_planes`; 0 elsewhere) an edge is also dropped when its other end
    lies more than gap / 2 off the point's tangent plane, however oblique the edge: on a
    plate one spacing thick with noise of 0.1 spacing the angle rules alone kept 28k edges
    across it (18 % of the graph), every one of them longer than ~2 x the thickness.
    """
    from scipy.sparse import csr_matrix

    g = graph.tocsr()
    indptr = g.indptr.astype(np.int64)
    indices = g.indices.astype(np.int64)
    gaps = np.zeros(g.shape[0]) if gap is None else np.ascontiguousarray(gap, dtype=np.float64)
    keep = _steep_edges(indptr, indices, points, normals, float(max_cos), float(max_cos_one), gaps)
    rows = np.repeat(np.arange(g.shape[0]), np.diff(indptr))
    counts = np.bincount(rows[keep], minlength=g.shape[0])
    ptr = np.zeros(g.shape[0] + 1, dtype=np.int64)
    np.cumsum(counts, out=ptr[1:])
    return csr_matrix((g.data[keep], indices[keep], ptr), shape=g.shape)


@nb.njit(cache=True, nogil=True, parallel=True)
def _steep_edges(indptr, indices, points, normals, max_cos, max_cos_one, gap):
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
            oi = abs(normals[i, 0] * dx + normals[i, 1] * dy + normals[i, 2] * dz)
            oj = abs(normals[j, 0] * dx + normals[j, 1] * dy + normals[j, 2] * dz)
            ci = oi / ln
            cj = oj / ln
            if (ci > max_cos and cj > max_cos) or max(ci, cj) > max_cos_one:
                keep[e] = False
            elif (gap[i] > 0.0 and oi > 0.5 * gap[i]) or (gap[j] > 0.0 and oj > 0.5 * gap[j]):
                keep[e] = False
    return keep
