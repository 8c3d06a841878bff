"""Per-point neighbour lists for the MLS fit: bounded Dijkstra through the proximity graph
(geodesic distances) or a Euclidean ball search.

The lists are built once per surface; every query then merges the lists of its two
nearest graph points instead of searching the graph again. The Dijkstra is a numba
kernel, parallel over sources, written here because scipy's `dijkstra` has no per-source
stopping count (it would settle the whole graph from every point).
"""
from __future__ import annotations

from typing import NamedTuple

import numba as nb
import numpy as np
from scipy.spatial import cKDTree

from .linalg3 import heap_pop, heap_push
from .params import DEFAULT_SUPPORT_POINTS

__all__ = ["Neighbourhoods", "geodesic_neighbourhoods", "euclidean_neighbourhoods", "LIST_MARGIN", "LIST_CAP"]

#: Sources per Dijkstra call: at most BLOCK_MAX (scratch of BLOCK_MAX x LIST_CAP entries), at
#: least BLOCK_MIN (each call also clears per-thread arrays of the graph's size).
BLOCK_MAX = 65536
BLOCK_MIN = 8192


#: Lists hold every point within LIST_MARGIN x support of their centre, so that the blended h(x)
#: (which may exceed h_i by the ratio to a neighbour's h) still finds all weighted points.
LIST_MARGIN = 1.3


#: Cap on the size of one neighbourhood list (memory bound); reached only for very large fixed h.
LIST_CAP = 512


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
    dist_bits = out_dist.view(np.int32)  # the float32 distances' bits, carried in the sort keys' low half
    nchunks = max(1, min(nsrc, 4 * nthreads))
    per = (nsrc + nchunks - 1) // nchunks
    for c in nb.prange(nchunks):
        dist = np.full(n, np.inf)
        done = np.zeros(n, dtype=np.bool_)
        touched = np.empty(cap * 64 + 64, dtype=np.int64)
        hcap = cap * 64 + 64
        hd = np.empty(hcap)
        hv = np.empty(hcap, dtype=np.int64)
        key = np.empty(cap, dtype=np.int64)
        for s in range(c * per, min((c + 1) * per, nsrc)):
            src = sources[s]
            fixed_radius = radii[s]
            ntouch = 0
            size = 0
            dist[src] = 0.0
            touched[ntouch] = src
            ntouch += 1
            size = heap_push(hd, hv, size, 0.0, src)
            bound = fixed_radius * margin if fixed_radius > 0 else np.inf
            h = fixed_radius
            m = 0
            while size > 0:
                d, v, size = heap_pop(hd, hv, size)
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
                            size = heap_push(hd, hv, size, nd, u)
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
            # Rows sorted by neighbour index for the merge-join at query time: one in-place
            # sort of (index << 32 | the distance's float32 bits) keys. Indices are distinct, so
            # the order is argsort's; no allocation and no gathers (argsort and its two gathers
            # were ~18 % of this kernel).
            for t in range(m):
                key[t] = (np.int64(out_idx[s, t]) << 32) | (np.int64(dist_bits[s, t]) & 0xFFFFFFFF)
            key[:m].sort()
            for t in range(m):
                out_idx[s, t] = np.int32(key[t] >> 32)
                dist_bits[s, t] = np.int32(key[t] & 0xFFFFFFFF)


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


def geodesic_neighbourhoods(graph, *, n_support: int = DEFAULT_SUPPORT_POINTS, radius=None,
                            margin: float = LIST_MARGIN, cap: int = LIST_CAP,
                            block: int | None = None, progress=None) -> Neighbourhoods:
    """Shortest-path neighbourhoods of every point through `graph` (bounded Dijkstra).

    Parameters
    ----------
    graph : (N, N) scipy.sparse CSR, symmetric, data = edge lengths
    n_support : int or (N,) int, default params.DEFAULT_SUPPORT_POINTS (30)
        With `radius` None, point i's support radius is its graph distance to its
        `n_support`-th nearest point (itself first): the automatic bandwidth.
    radius : float or (N,) float or None
        A fixed support radius instead.
    margin : float, default LIST_MARGIN
        Lists hold the points within margin x radius.
    cap : int, default LIST_CAP
        At most this many points per list (the nearest ones).
    block : int, optional
        Sources per kernel call (scratch memory is block x cap); default a 16th of the
        points, between BLOCK_MIN and BLOCK_MAX. The lists do not depend on it.
    progress : callable(fraction), optional
        Called after each block with the fraction of sources done.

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
    if block is None:
        block = int(min(BLOCK_MAX, max(BLOCK_MIN, -(-n // 16))))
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
        if progress is not None:
            progress(min(b0 + block, n) / n)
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
