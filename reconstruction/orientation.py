"""Normal orientation: one consistent, outward sign for unoriented (PCA) normals.

`orient_normals` picks the signs: from normals given with the cloud, from the scanner
viewpoints, or by propagation over the proximity graph (spanning trees of small patches,
patches joined by the vote of all edges between them) and a global outward rule (flux,
winding number for cavities); `oriented_normals` chains `normals.estimate_normals` and it
for a `PointCloud`. The union-find, the agglomeration heap and the winding sums are numba
kernels: no library orients normals across close sheets (Open3D's
`orient_normals_consistent_tangent_plane` is one MST over the whole cloud, and flips the
far side of a thin plate).
"""
from __future__ import annotations

import numba as nb
import numpy as np
import scipy.sparse as sp
from scipy.sparse import csgraph
from scipy.sparse.linalg import ArpackNoConvergence, eigsh
from scipy.spatial import cKDTree

from ._validate import as_points
from .cloud import PointCloud
from .graphs import as_graph, as_tree, k_sig_graph, knn_query
from .normals import estimate_normals

__all__ = ["orient_normals", "oriented_normals", "orientation_consistency", "CAVITY_WINDING"]


CAVITY_WINDING = 0.7
"""A component whose points see a winding number above this from the components around it bounds a cavity."""

_MIN_COMPONENT = 8
_MAJOR_SHARE = 0.02  # a group is oriented on its own when it holds this share of its component's largest
_ACROSS_NOISE = 5.0  # an edge is across when an end is more than this many noise scales ...
_ACROSS_LENGTH = 0.25  # ... and this share of the median edge length off the other's tangent plane
_MIN_AGREEMENT = 0.9  # |c| below this: the edge joins no patch (it only votes)
_MIN_VOTE = 4.0  # two patches are joined when the edges between them agree by at least this much ...
_VOTE_SHARE = 0.25  # ... and by at least this share of their number
_PATCH = 4.0  # patch cube side in median edge lengths
_AREA_K = 12  # neighbours of the area estimate per point
#: A flat island (`_flat_islands`): at most _ISLAND_SHARE of the points, tied by flat edges whose
#: normals agree, with at least _ISLAND_EDGES flat edges whose normals are opposite into parts at
#: least _ISLAND_RATIO times as large: flipped after the outward rule.
_ISLAND_SHARE = 0.01
_ISLAND_EDGES = 2
_ISLAND_RATIO = 4.0


def _gap(noise: float, median_length: float) -> float:
    return max(_ACROSS_NOISE * noise, _ACROSS_LENGTH * median_length)


def bend_gap(off, length) -> float:
    """How far an edge's end must lie off the other end's tangent plane to be clearly off it:
    max(5 x the median such distance (the noise scale), 0.25 x the median edge length), from
    the |n_i . (p_j - p_i)| `off` and the lengths `length` of a graph's edges."""
    if len(off) == 0:
        return 0.0
    return _gap(float(np.median(off)), float(np.median(length)))


def orientation_consistency(points, normals, i, j, *, noise: float = 0.0) -> np.ndarray:
    """Signed agreement of the normals at the ends of edges (i, j), in [-1, 1].

    Parameters
    ----------
    points, normals : (N, 3) float
    i, j : (E,) int
        Edge ends.
    noise : float, default 0.0
        Scale of the positional noise (length). The edge direction is taken
        as e = d / sqrt(|d|^2 + noise^2), d = p_j - p_i, so that on edges
        not much longer than the noise, whose direction is mostly noise, the
        rule falls back to n_i . n_j.

    Returns
    -------
    c : (E,) float
        c_ij = n_i . n_j - 2 (n_i . e)(n_j . e): the cosine between n_j and the
        mirror image of n_i in the bisector plane of the edge. It is +1 for
        consistently oriented normals of any circle through p_i and p_j:
        neighbours on a flat or curved sheet (where it reduces to Hoppe's
        n_i . n_j), but also the two sides of a thin plate or of a narrow gap,
        whose outward normals are opposite along an edge across the gap (e
        parallel to them; the rule holds while e is within 45 degrees of
        them). Coincident points: n_i . n_j.
    """
    i = np.asarray(i, np.int64)
    j = np.asarray(j, np.int64)
    d = points[j] - points[i]
    ln2 = (d * d).sum(axis=1) + noise * noise
    e = d / np.sqrt(np.where(ln2 > 0, ln2, 1.0))[:, None]
    ni = normals[i]
    nj = normals[j]
    return (ni * nj).sum(axis=1) - 2.0 * (ni * e).sum(axis=1) * (nj * e).sum(axis=1)


@nb.njit(cache=True, nogil=True)
def _find(parent, parity, v):
    """Root of v and the sign of v relative to it; compresses the path (parities multiplied along it)."""
    root = v
    sgn = 1.0
    while parent[root] != root:
        sgn *= parity[root]
        root = parent[root]
    # second pass: point every node of the path at the root with its parity relative to the root
    u = v
    acc = sgn
    while parent[u] != root and parent[u] != u:
        nxt = parent[u]
        here = parity[u]
        parent[u] = root
        parity[u] = acc
        acc *= here
        u = nxt
    return root, sgn


@nb.njit(cache=True, nogil=True)
def _kruskal_signs(n, order, i, j, rel):
    """Signs from the minimum spanning forest: Kruskal over edges in `order` with a signed union-find.

    Joining the trees of i[e] and j[e] fixes their relative sign so that
    s_j = rel[e] s_i; the result equals propagating the relations from a root
    down the minimum spanning tree, in O(E alpha(N)) after the sort. Returns
    (sign, root): the root labels the trees (the connected components).
    """
    parent = np.arange(n)
    parity = np.ones(n)
    size = np.ones(n, np.int64)
    for t in range(order.shape[0]):
        e = order[t]
        ra, sa = _find(parent, parity, i[e])
        rb, sb = _find(parent, parity, j[e])
        if ra == rb:
            continue
        if size[ra] < size[rb]:
            ra, rb = rb, ra
            sa, sb = sb, sa
        parent[rb] = ra
        parity[rb] = sa * sb * rel[e]
        size[ra] += size[rb]
    sign = np.empty(n)
    root = np.empty(n, np.int64)
    for v in range(n):
        root[v], sign[v] = _find(parent, parity, v)
    return sign, root


@nb.njit(cache=True, nogil=True, parallel=True)
def _winding(queries, src, src_an):
    """Generalised winding number at `queries` of oriented points `src` with area-weighted normals `src_an`."""
    m = queries.shape[0]
    out = np.zeros(m)
    for a in nb.prange(m):
        acc = 0.0
        qx = queries[a, 0]
        qy = queries[a, 1]
        qz = queries[a, 2]
        for b in range(src.shape[0]):
            dx = src[b, 0] - qx
            dy = src[b, 1] - qy
            dz = src[b, 2] - qz
            r2 = dx * dx + dy * dy + dz * dz
            if r2 > 0:
                acc += (dx * src_an[b, 0] + dy * src_an[b, 1] + dz * src_an[b, 2]) / (r2 * np.sqrt(r2))
        out[a] = acc / (4.0 * np.pi)
    return out


def _point_areas(p: np.ndarray, tree, rows: np.ndarray) -> np.ndarray:
    """Surface area per point of p[rows]: pi sum_j d_j^2 / sum_j j over its 12 nearest.

    For a uniform random sample pi d_j^2 has mean j / density, so the estimate
    is unbiased; on regular grids it is within about 15 %.
    """
    kk = min(_AREA_K, p.shape[0] - 1)
    if kk < 1:
        return np.ones(rows.size)
    d, _ = knn_query(as_tree(tree, p), p, kk, rows)
    return np.pi * (d * d).sum(axis=1) / (kk * (kk + 1) / 2)


def _graph_areas(n: int, i: np.ndarray, j: np.ndarray, l2: np.ndarray) -> np.ndarray:
    """Rough surface area per point from its graph edges (i, j) of squared lengths l2: 2 pi mean(|e|^2) / degree.

    (Neighbours spread over a disc of radius R: degree = density pi R^2 and
    mean |e|^2 = R^2 / 2.) Points without edges get the median area.
    """
    if i.size == 0:
        return np.ones(n)
    deg = np.bincount(i, minlength=n) + np.bincount(j, minlength=n)
    s2 = np.bincount(i, weights=l2, minlength=n) + np.bincount(j, weights=l2, minlength=n)
    area = np.divide(2.0 * np.pi * s2, deg * deg, out=np.zeros(n), where=deg > 0)
    fill = np.median(area[deg > 0])
    area[deg == 0] = fill if fill > 0 else 1.0
    return area


def orient_normals(points, normals, *, graph=None, given=None, viewpoints=None, tree=None) -> np.ndarray:
    """Flip normals to a consistent, outward orientation; lines are kept, only signs change.

    Parameters
    ----------
    points : (N, 3) float
    normals : (N, 3) float
        Unoriented normals (e.g. `estimate_normals`).
    graph : (N, N) sparse matrix or None, default None
        Proximity graph for the propagation; None: ``k_sig_graph(points)``.
        Used only when neither `given` nor `viewpoints` is.
    given : (N, 3) float or None
        Oriented normals that came with the cloud: each normal is flipped to
        agree with its given one (n . g >= 0). Rows with n . g = 0 are kept.
    viewpoints : (N, 3) float or None
        Scanner position per point: each normal is flipped to face it,
        n . (v - p) >= 0.
    tree : scipy.spatial.cKDTree or None
        A tree built on `points` (area estimates of the outward rule).

    Returns
    -------
    normals : (N, 3) float
        The input normals times +-1 each; outward for a closed surface.

    Raises
    ------
    TypeError, ValueError
        On arrays of the wrong kind or shape, or a graph not (N, N).

    Notes
    -----
    Without `given` or `viewpoints` (in this order of preference), signs
    are propagated over the graph in the spirit of Hoppe et al. (1992), but
    with a consistency that also holds across thin parts, and with votes in
    place of single tree edges wherever two sheets meet:

    0. Every edge gets c_ij, the `orientation_consistency` (n_i . n_j minus
       the mirror term, with the noise scale sigma = median |n_i . (p_j -
       p_i)| over the edges). c = +1 for the two sides of a plate or gap as
       for neighbours on one sheet; Hoppe's n_i . n_j would be -1 there and
       would propagate the wrong sign along every edge that jumps the gap.
       An edge whose ends both lie more than max(5 sigma, 0.25 x the median
       edge length) off the other's tangent plane crosses a bend (a curve,
       a thin wall, a crease of any angle): c = +1 when it leaves the two
       planes on opposite sides ((n_i . d)(n_j . d) < 0), else -1.
    1. An edge is *along* the surface when both ends are within max(5 sigma,
       0.25 x the median edge length) of the other's tangent plane and
       |c| >= 0.9; otherwise (an edge across a gap, or one with a poor
       normal at an end) it only votes.
    2. Patches: the points of a cube of 4 median edge lengths joined by
       along-edges inside that cube; each is signed along the minimum
       spanning tree of its along-edges with weight 1 - |c| (+ 1e-3 x
       length / median length, which breaks ties by length). Patches are
       small, so a bridge of a few poor normals between two sheets spoils a
       patch, not a sheet.
    3. Patches are merged greedily by the sum of c_ij s_i s_j over all edges
       between them, strongest first (the later one flipped when the sum is
       negative; sums of merged clusters add up), while the sum is >= max(4,
       0.25 x the number of those edges). Each resulting group is then
       re-signed by the leading eigenvector of its normalised signed patch
       vote matrix (spectral relaxation), which weighs all votes at once.

    Each group is then turned outward as a whole:

    4. Major groups (>= 8 points and >= 2 % of the largest group of their
       connected component), in order of decreasing bounding box: the sign
       that makes the flux sum a_i (p_i - o) . n_i positive, a_i the area
       per point (2 pi mean |e|^2 / degree over its graph edges) and o the
       centroid of the major points; for a closed surface it is 3 x the
       enclosed volume, whatever its shape (a torus is not star-shaped: a
       majority vote on (p - o) . n could fail).
    5. Nested walls: the generalised winding number w(x) = sum_i a_i
       (p_i - x) . n_i / (4 pi |p_i - x|^3) (Barill et al. 2018; here a_i
       from the 12 nearest neighbours) of the major groups already oriented
       whose boxes contain this one's, at up to 64 of its points (median):
       above `CAVITY_WINDING` (0.7) the group lies inside the solid and
       bounds a cavity, so it is flipped to point into it. The inner wall of
       a shell (Difference of two spheres) thus points to the centre, a
       solid inside that cavity (winding 0 again) outward, and two open
       pieces that see about 0.5 of each other (the faces of a plate whose
       rim the graph cut) stay outward.
    6. Minor groups follow the sum of c over their edges into major groups
       (or, without such edges, their nearest major point).
    7. Small islands that face the other way from the sheet around them
       (flat edges with opposite normals into a part at least 4 times their
       size) are flipped (`_flat_islands`).

    Measured on noisy (0.15-0.2 spacing) samples of 3000-8000 points of a
    sphere, a torus, a rounded plate 2.5 spacings thick, a shell with walls
    3 and 6 spacings apart and three nested spheres: >= 99 % of the normals
    agree with the truth over k-SIG, kNN and pruned Delaunay graphs (99.9 %
    typical with the k-SIG). At noise 0.3 spacing the two faces of such a
    plate are barely apart and parts of it can flip (90-98 %). On the
    committed sample clouds, from positions only over the 4-SIG: 99.99-100 %
    on nine of ten; cube_minus_sphere 95 % (75 % with the mirror term alone
    on the bend edges): at its acute (37 degree) rims the PCA normals of the
    points nearest the rim mix both faces, and 5 % of the points, within
    about one spacing of a rim, keep the wrong side.

    Open surfaces (a one-sided scan) have no inside; pass `viewpoints` for them.

    References
    ----------
    Hoppe, H. et al. (1992). Surface reconstruction from unorganized points. SIGGRAPH.
    Barill, G. et al. (2018). Fast winding numbers for soups and clouds. ACM TOG 37(4).
    """
    p = as_points(points, name="points")
    nrm = as_points(normals, name="normals")
    n = p.shape[0]
    if nrm.shape[0] != n:
        raise ValueError(f"normals must have shape ({n}, 3) like points, got {nrm.shape}")
    if given is not None:
        g = as_points(given, name="given")
        if g.shape[0] != n:
            raise ValueError(f"given must have shape ({n}, 3) like points, got {g.shape}")
        return np.where(((nrm * g).sum(axis=1) < 0)[:, None], -nrm, nrm)
    if viewpoints is not None:
        v = as_points(viewpoints, name="viewpoints")
        if v.shape[0] != n:
            raise ValueError(f"viewpoints must have shape ({n}, 3) like points, got {v.shape}")
        return np.where(((nrm * (v - p)).sum(axis=1) < 0)[:, None], -nrm, nrm)
    if n == 0:
        return nrm.copy()
    if graph is None:
        graph = k_sig_graph(p, tree=tree)
    g = as_graph(graph)
    if g.shape[0] != n:
        raise ValueError(f"graph must have shape ({n}, {n}) like points, got {g.shape}")
    sign, groups, component, i, j, agree, ln2, flat = _propagate_signs(p, nrm, g)
    out = nrm * sign[:, None]
    flip = _outward_flips(p, out, groups, component, i, j, agree, ln2, tree)
    out *= flip[:, None]
    out[_flat_islands(sign * flip, i, j, flat)] *= -1.0
    return out


def _flat_islands(sign: np.ndarray, i: np.ndarray, j: np.ndarray, flat: np.ndarray) -> np.ndarray:
    """(N,) bool: the points of the small islands that face the other way from the sheet around them.

    `sign` (N,) +-1 turns the unoriented normals into the oriented ones; `flat` (edges,) int8 is
    `_propagate_signs`'s: +1 / -1 where an edge is flat and its unoriented normals agree / are
    opposite, else 0. A flat edge has both ends within the gap of the other's tangent plane (step
    1); its ends lie on one sheet, and on a closed, resolved surface their normals agree. The islands
    are the pieces the flat edges whose normals agree (n_i . n_j >= _MIN_AGREEMENT) tie together;
    one of at most _ISLAND_SHARE of the points with _ISLAND_EDGES or more flat edges whose normals
    are opposite (<= -_MIN_AGREEMENT) into pieces _ISLAND_RATIO times its size or larger is a
    patch the propagation left the wrong way round, and is flipped. Near the 37 degree rims of
    cube_minus_sphere (positions only) 7 such islands of 1-16 points on the cube's faces faced
    inward: the fits there took the flipped points' planes, and the mesh a fin 1-2 tau outside
    the face. The two sides of a wall thinner than the gap would look like that too; a wall one
    spacing thick is 4 gaps (`_ACROSS_LENGTH`) across.
    """
    n = sign.shape[0]
    out = np.zeros(n, dtype=bool)
    kind = flat * (sign[i] * sign[j]).astype(np.int8)
    opposite = kind == -1
    if not opposite.any():
        return out  # the common case
    same = kind == 1
    m, label = csgraph.connected_components(sp.csr_matrix((np.ones(int(same.sum())), (i[same], j[same])),
                                                          shape=(n, n)), directed=False)
    size = np.bincount(label, minlength=m)
    a, b = label[i[opposite]], label[j[opposite]]
    small = np.where(size[a] <= size[b], a, b)
    large = np.where(size[a] <= size[b], b, a)
    edges = np.bincount(small[size[large] >= _ISLAND_RATIO * size[small]], minlength=m)
    island = (edges >= _ISLAND_EDGES) & (size <= _ISLAND_SHARE * n)
    return island[label]


@nb.njit(cache=True, nogil=True, parallel=True)
def _edge_terms(p, nrm, i, j):
    """Per edge: |d|^2, n_i . n_j, n_i . d and n_j . d with d = p_j - p_i."""
    m = i.shape[0]
    ln2 = np.empty(m)
    nn = np.empty(m)
    di = np.empty(m)
    dj = np.empty(m)
    for e in nb.prange(m):
        a = i[e]
        b = j[e]
        dx = p[b, 0] - p[a, 0]
        dy = p[b, 1] - p[a, 1]
        dz = p[b, 2] - p[a, 2]
        ln2[e] = dx * dx + dy * dy + dz * dz
        nn[e] = nrm[a, 0] * nrm[b, 0] + nrm[a, 1] * nrm[b, 1] + nrm[a, 2] * nrm[b, 2]
        di[e] = nrm[a, 0] * dx + nrm[a, 1] * dy + nrm[a, 2] * dz
        dj[e] = nrm[b, 0] * dx + nrm[b, 1] * dy + nrm[b, 2] * dz
    return ln2, nn, di, dj


def _propagate_signs(p: np.ndarray, nrm: np.ndarray, g: sp.csr_matrix):
    """Relative signs and the groups they hold in (see `orient_normals`, Notes, steps 0-3).

    Returns (sign (N,) +-1, group (N,) int64, component (N,) int64, i, j,
    agree, ln2, flat): the signs are consistent within each group, the relation
    between groups is left to the outward rule; component labels the
    connected components of the graph; (i, j) are its edges (i < j), agree
    their `orientation_consistency` after the sign changes, ln2 their
    squared lengths and flat (int8) +1 / -1 where an edge lies along the
    sheet (not across, step 1) and the input normals agree / are opposite
    (|n_i . n_j| >= _MIN_AGREEMENT), 0 elsewhere (`_flat_islands`).
    """
    n = p.shape[0]
    coo = sp.triu(g, k=1).tocoo()
    i = coo.row.astype(np.int64)
    j = coo.col.astype(np.int64)
    if i.size == 0:
        single = np.arange(n, dtype=np.int64)
        return np.ones(n), single, single, i, j, np.empty(0), np.empty(0), np.empty(0, dtype=np.int8)
    ln2, nn, di, dj = _edge_terms(p, nrm, i, j)
    ln = np.sqrt(ln2)
    off_i = np.abs(di)
    off_j = np.abs(dj)
    noise = float(np.median(off_i))
    med = float(np.median(ln))
    # step 1: edges along a sheet vs across (an end far off the other's tangent plane)
    gap = _gap(noise, med)
    across = np.maximum(off_i, off_j) > gap
    flat = np.where(across, 0, np.where(nn >= _MIN_AGREEMENT, 1, np.where(nn <= -_MIN_AGREEMENT, -1, 0)))
    flat = flat.astype(np.int8)
    den = ln2 + noise * noise
    den = np.where(den > 0, den, 1.0)
    c = nn - 2.0 * di * dj / den  # orientation_consistency(..., noise=noise)
    # An edge that leaves both tangent planes (each end more than the gap off the other's)
    # crosses a bend of the surface, and the sides it leaves them on say how the ends face:
    # along a circle through both ends, across the two faces of a thin wall or of a narrow
    # gap, and over a sharp crease of any angle, consistently oriented normals have
    # (n_i . d)(n_j . d) < 0 (d = p_j - p_i); a flipped end changes the sign. Two adjacent
    # sheets of a closed surface always face opposite ways (solid or void lies between them).
    # The mirror term says so only for edges within 45 degrees of the normal, and the pruning
    # keeps just the oblique ones (`graphs.prune_cross_edges`): on a plate 1.5 spacings thick
    # 630 of its 672 edges across the plate voted "same side", and both faces got one
    # orientation. At the 37 degree rims of `cube_minus_sphere` (PCA normals) the mirror term
    # was right on 50 % of the edges whose ends lie 1-2 gaps off the other's plane and on 87 %
    # at 2-4 gaps, this rule on 87 % and 96 %.
    bend = np.minimum(off_i, off_j) > gap
    c = np.where(bend, np.where(di * dj < 0, 1.0, -1.0), c)
    # an edge whose normals are far from one line (one of them is poor, near a bridge) joins nothing directly
    along = ~across & (np.abs(c) >= _MIN_AGREEMENT)
    # step 2: patches, the pieces of the sheets inside cubes of 4 median edge lengths (joined by along-edges
    # within a cube), each signed along its minimum spanning tree of weights 1 - |c|
    h = _PATCH * (med if med > 0 else 1.0)
    cell = np.floor((p - p.min(axis=0)) / h).astype(np.int64)
    dims = cell.max(axis=0) + 1
    voxel = (cell[:, 0] * dims[1] + cell[:, 1]) * dims[2] + cell[:, 2]
    local = along & (voxel[i] == voxel[j])
    ia, ja = i[local], j[local]
    w = (1.0 - np.abs(c[local])) + 1e-3 * ln[local] / (med if med > 0 else 1.0)
    rel = np.where(c[local] < 0, -1.0, 1.0)
    sign, root = _kruskal_signs(n, np.argsort(w, kind="stable"), ia, ja, rel)
    # step 3: patches merged by the aggregated vote of all edges between them (along or across), strongest
    # first, then each group re-signed by the spectral relaxation of all its votes at once
    _, patch = np.unique(root, return_inverse=True)
    patch = patch.ravel().astype(np.int64)
    m = int(patch.max()) + 1
    between = patch[i] != patch[j]
    if not between.any():
        return sign, patch, patch, i, j, c * sign[i] * sign[j], ln2, flat
    pa, pb = patch[i[between]], patch[j[between]]
    lo, hi = np.minimum(pa, pb), np.maximum(pa, pb)
    keys, inv = np.unique(lo * m + hi, return_inverse=True)
    inv = inv.ravel()
    vote = np.bincount(inv, weights=c[between] * sign[i[between]] * sign[j[between]], minlength=keys.size)
    count = np.bincount(inv, minlength=keys.size).astype(np.float64)
    pa, pb = keys // m, keys % m
    patch_sign, group = _agglomerate(m, pa, pb, vote, count)
    patch_sign = _spectral_refine(m, pa, pb, vote, patch_sign, group)
    sign = sign * patch_sign[patch]
    # every graph edge lies in a patch or between two: the patch graph has the graph's components
    _, component = csgraph.connected_components(sp.csr_matrix((np.ones(pa.size), (pa, pb)), shape=(m, m)),
                                                directed=False)
    return sign, group[patch], component.astype(np.int64)[patch], i, j, c * sign[i] * sign[j], ln2, flat


def _agglomerate(m: int, a: np.ndarray, b: np.ndarray, vote: np.ndarray, count: np.ndarray):
    """Greedy merging of m patches by the summed votes between them; returns (sign (m,), group (m,)).

    Repeatedly merges the two clusters whose edges agree most strongly (|sum
    of votes|, the later cluster flipped when the sum is negative); the votes
    of a merged cluster are the sums of its parts'. Merging stops when no link
    reaches |vote| >= max(4, 0.25 x number of edges): what is left are groups
    whose relative orientation the edges do not settle. The merge is the numba
    kernel `_agglomerate_links`, hand-written because no library does signed
    agglomeration with vote sums (the linkage routines of scipy and sklearn
    merge by distances, unsigned).
    """
    a = np.ascontiguousarray(a, dtype=np.int64)
    b = np.ascontiguousarray(b, dtype=np.int64)
    vote = np.ascontiguousarray(vote, dtype=np.float64)
    key = -np.abs(vote)
    order = _order_ties(np.argsort(key).astype(np.int64), key, a, b, int(m))  # by (-|vote|, a, b), as heapq pops
    parent, rel = _agglomerate_links(int(m), a, b, vote, np.ascontiguousarray(count, dtype=np.float64), order,
                                     _MIN_VOTE, _VOTE_SHARE)
    sign, root = _resolve(parent, rel)
    return sign, root


@nb.njit(cache=True, nogil=True, inline="always")
def _heap_less(heap, i, j):
    """Row i of the heap before row j: (key, x, y) compared as Python compares tuples."""
    for t in range(3):
        if heap[i, t] != heap[j, t]:
            return heap[i, t] < heap[j, t]
    return False


@nb.njit(cache=True, nogil=True, inline="always")
def _heap_swap(heap, i, j):
    for t in range(4):
        heap[i, t], heap[j, t] = heap[j, t], heap[i, t]


@nb.njit(cache=True, nogil=True)
def _heap_up(heap, i):
    """Sifts row i of the 4-ary min-heap `heap` (children of row i: 4i + 1 ... 4i + 4) up to its place."""
    while i > 0 and _heap_less(heap, i, (i - 1) >> 2):
        _heap_swap(heap, i, (i - 1) >> 2)
        i = (i - 1) >> 2


@nb.njit(cache=True, nogil=True)
def _heap_pop(heap, size):
    """Removes row 0 of the 4-ary min-heap held in the first `size` rows (bottom-up: the hole goes down the
    smallest children to a leaf, the last row fills it and sifts up)."""
    size -= 1
    i = 0
    while 4 * i + 1 < size:
        ch = 4 * i + 1
        for other in range(4 * i + 2, min(4 * i + 5, size)):
            if _heap_less(heap, other, ch):
                ch = other
        for t in range(4):
            heap[i, t] = heap[ch, t]
        i = ch
    if i < size:
        for t in range(4):
            heap[i, t] = heap[size, t]
        _heap_up(heap, i)


@nb.njit(cache=True, nogil=True, inline="always")
def _pair_slot(table, key):
    """Row of `key` in the linear-probing table of rows (key, value) (key -1: empty), or of the empty row
    where it goes."""
    mask = table.shape[0] - 1
    i = np.int64((np.uint64(key) * np.uint64(0x9E3779B97F4A7C15)) >> np.uint64(29)) & mask
    while table[i, 0] != key and table[i, 0] != -1:
        i = (i + 1) & mask
    return i


@nb.njit(cache=True, nogil=True)
def _pair_table(n):
    """An empty pair table with room for n pairs (2 to 4 rows per pair; filled up to 70 %)."""
    cap = 16
    while cap < 2 * n:
        cap *= 2
    return np.full((cap, 2), -1, np.int64)


@nb.njit(cache=True, nogil=True)
def _pair_table_live(table, parent, m):
    """The pair table rebuilt with the live pairs only (both clusters roots), and their number."""
    live = 0
    for i in range(table.shape[0]):
        q = table[i, 0]
        if q >= 0 and parent[q // m] == q // m and parent[q % m] == q % m:
            live += 1
    out = _pair_table(live)
    for i in range(table.shape[0]):
        q = table[i, 0]
        if q >= 0 and parent[q // m] == q // m and parent[q % m] == q % m:
            j = _pair_slot(out, q)
            out[j, 0] = q
            out[j, 1] = table[i, 1]
    return out, live


@nb.njit(cache=True, nogil=True)
def _order_ties(order, key, a, b, m):
    """`order` (sorted by key) with each run of equal keys sorted by (a, b), in place."""
    n = order.shape[0]
    i = 0
    while i < n:
        j = i + 1
        while j < n and key[order[j]] == key[order[i]]:
            j += 1
        if j - i > 1:
            run = order[i:j].copy()
            order[i:j] = run[np.argsort(a[run] * m + b[run])]
        i = j
    return order


@nb.njit(cache=True, nogil=True)
def _agglomerate_links(m, a, b, vote, count, order, min_vote, vote_share):
    """Parent forest (parent, rel) of the greedy signed merge of `_agglomerate`; links are distinct pairs.

    Link k has its summed vote and edge count in vc[k] and its clusters in
    ends[k]; a link that moves from the merged-away cluster y to the survivor
    x keeps its id, so these arrays never grow. Every cluster keeps a list of
    slots (slot 2k or 2k + 1: link k seen from either end; dead links are
    dropped when met), its number of live links in deg, and `table` maps a
    pair lo * m + hi to its link (insert only: a pair dies only with one of
    its clusters; rebuilt with the live pairs when 70 % full). The queue
    holds rows (-|vote|, x, y, link), popped in the order of the former
    heapq tuples (-|vote|, x, y): the input links in that order (`order`)
    and a 4-ary min-heap of the rows pushed by merges, the smaller front
    first. A row is stale when x or y was merged away or the vote changed
    since, as there.
    """
    n = a.shape[0]
    vc = np.empty((n, 2))
    ends = np.empty((n, 2), np.int64)
    parent = np.arange(m)
    rel = np.ones(m)
    deg = np.zeros(m, np.int64)
    head = np.full(m, -1, np.int64)
    tail = np.full(m, -1, np.int64)
    nxt = np.full(2 * n, -1, np.int64)
    table = _pair_table(n)
    filled = 0
    heap = np.empty((max(n, 16), 4))
    for k in range(n):
        vc[k, 0], vc[k, 1] = vote[k], count[k]
        ends[k, 0], ends[k, 1] = a[k], b[k]
        for s, x in ((2 * k, a[k]), (2 * k + 1, b[k])):
            deg[x] += 1
            if head[x] < 0:
                head[x] = s
            else:
                nxt[tail[x]] = s
            tail[x] = s
        pair = min(a[k], b[k]) * m + max(a[k], b[k])
        i = _pair_slot(table, pair)
        table[i, 0] = pair
        table[i, 1] = k
        filled += 1
    size = 0
    nxt_in = 0  # the next input link in `order`
    while size > 0 or nxt_in < n:
        if nxt_in < n:
            k = order[nxt_in]
            key, x, y, link = -abs(vote[k]), a[k], b[k], k
        if nxt_in < n and (size == 0 or key < heap[0, 0] or (key == heap[0, 0] and (
                x < heap[0, 1] or (x == heap[0, 1] and y < heap[0, 2])))):
            nxt_in += 1
        else:
            key, x, y, link = heap[0, 0], np.int64(heap[0, 1]), np.int64(heap[0, 2]), np.int64(heap[0, 3])
            _heap_pop(heap, size)
            size -= 1
        v = vc[link, 0]
        if parent[x] != x or parent[y] != y or -key != abs(v):
            continue  # merged away or updated since it was pushed
        if abs(v) < max(min_vote, vote_share * vc[link, 1]):
            continue
        if deg[x] < deg[y]:
            x, y = y, x
        f = 1.0 if v >= 0 else -1.0
        parent[y] = x
        rel[y] = f
        deg[x] -= 1
        s = head[y]
        while s >= 0:
            after = nxt[s]
            lz = s >> 1
            side = s & 1  # ends[lz, side] is y
            z = ends[lz, 1 - side]
            if z != x and parent[z] == z:  # a live link y-z (a dead link has a merged-away end)
                deg[z] -= 1
                if 10 * filled > 7 * table.shape[0]:
                    table, filled = _pair_table_live(table, parent, m)
                pair = min(x, z) * m + max(x, z)
                i = _pair_slot(table, pair)
                if table[i, 0] == pair:  # x links to z already: the links add up
                    lx = table[i, 1]
                    vc[lx, 0] += f * vc[lz, 0]
                    vc[lx, 1] += vc[lz, 1]
                else:  # the link y-z becomes x-z
                    table[i, 0] = pair
                    table[i, 1] = lz
                    filled += 1
                    vc[lz, 0] = f * vc[lz, 0]
                    ends[lz, side] = x
                    deg[x] += 1
                    deg[z] += 1
                    nxt[s] = -1
                    nxt[tail[x]] = s
                    tail[x] = s
                    lx = lz
                if size == heap.shape[0]:
                    grown = np.empty((2 * size, 4))
                    grown[:size] = heap
                    heap = grown
                heap[size, 0], heap[size, 1], heap[size, 2], heap[size, 3] = -abs(vc[lx, 0]), x, z, lx
                _heap_up(heap, size)
                size += 1
            s = after
        head[y] = -1
        deg[y] = 0
    return parent, rel


def _spectral_refine(m: int, a: np.ndarray, b: np.ndarray, vote: np.ndarray, sign: np.ndarray,
                     group: np.ndarray) -> np.ndarray:
    """Patch signs of each group from the leading eigenvector of its normalised signed vote matrix.

    The greedy merge settles each relation by the links of two clusters at the
    time they meet, so a region can join the wrong way round when the few
    links it has then happen to mislead (on a noisy thin plate a part of one
    face, through edges across the plate). The eigenvector s maximising
    sum_ab V_ab s_a s_b / sqrt(d_a d_b), d_a = sum_b |V_ab| (the spectral
    relaxation of the sign problem), weighs all links at once. Lanczos (scipy
    eigsh) starts from the greedy signs, so it takes a few steps where they
    are right; its overall sign is kept (the outward rule sets it later).
    """
    out = sign.copy()
    same = group[a] == group[b]
    a, b, v = a[same], b[same], vote[same]
    sizes = np.bincount(group, minlength=m)
    local = np.empty(m, np.int64)
    order = np.argsort(group, kind="stable")
    starts = np.concatenate([[0], np.cumsum(sizes)])
    link_order = np.argsort(group[a], kind="stable")
    link_starts = np.concatenate([[0], np.cumsum(np.bincount(group[a], minlength=m))])
    for g in np.flatnonzero(sizes >= 3):
        members = order[starts[g]:starts[g + 1]]
        sel = link_order[link_starts[g]:link_starts[g + 1]]
        if sel.size < 2:
            continue
        k = members.size
        local[members] = np.arange(k)
        la, lb, lv = local[a[sel]], local[b[sel]], v[sel]
        w = sp.csr_matrix((np.concatenate([lv, lv]), (np.concatenate([la, lb]), np.concatenate([lb, la]))),
                          shape=(k, k))
        deg = np.asarray(abs(w).sum(axis=1)).ravel()
        inv = 1.0 / np.sqrt(np.where(deg > 0, deg, 1.0))
        mat = sp.diags(inv) @ w @ sp.diags(inv)
        try:
            _, vec = eigsh(mat, k=1, which="LA", v0=sign[members] * np.sqrt(deg) + 1e-12, tol=1e-4,
                           maxiter=max(1000, 10 * k))
        except ArpackNoConvergence:
            continue  # keep the greedy signs
        s = np.where(vec[:, 0] < 0, -1.0, 1.0)
        if float(s @ sign[members]) < 0:
            s = -s
        out[members] = s
    return out


@nb.njit(cache=True, nogil=True)
def _resolve(parent, rel):
    """Root and sign relative to the root of every node of a parent forest with edge signs `rel`."""
    m = parent.shape[0]
    sign = np.zeros(m)
    root = np.empty(m, np.int64)
    stack = np.empty(m, np.int64)
    for v in range(m):
        if sign[v] != 0:
            continue
        top = 0
        u = v
        while parent[u] != u and sign[u] == 0:
            stack[top] = u
            top += 1
            u = parent[u]
        if sign[u] == 0:
            sign[u] = 1.0
            root[u] = u
        while top > 0:
            top -= 1
            w = stack[top]
            sign[w] = rel[w] * sign[parent[w]]
            root[w] = root[parent[w]]
    return sign, root


def _outward_flips(p: np.ndarray, nrm: np.ndarray, labels: np.ndarray, component: np.ndarray, i: np.ndarray,
                   j: np.ndarray, agree: np.ndarray, ln2: np.ndarray, tree) -> np.ndarray:
    """+-1 per point: the outward rule per group (see `orient_normals`, Notes, steps 4-6).

    `labels` are the groups, `component` the connected components of the
    graph, (i, j, agree, ln2) its edges with the consistency of the
    propagated normals `nrm` and the squared lengths.
    """
    n = p.shape[0]
    count = int(labels.max()) + 1
    sizes = np.bincount(labels, minlength=count)
    comp_of = np.zeros(count, np.int64)
    comp_of[labels] = component
    largest = np.zeros(int(component.max()) + 1, np.int64)
    np.maximum.at(largest, comp_of, sizes)
    is_major = sizes >= np.maximum(_MIN_COMPONENT, _MAJOR_SHARE * largest[comp_of])
    if not is_major.any():
        is_major[:] = True
    major = np.flatnonzero(is_major)
    area = _graph_areas(n, i, j, ln2)
    in_major = is_major[labels]
    origin = p[in_major].mean(axis=0)
    flux = np.bincount(labels, weights=area * ((p - origin) * nrm).sum(axis=1), minlength=count)
    comp_sign = np.where(flux < 0, -1.0, 1.0)
    if major.size > 1:
        members = np.argsort(labels, kind="stable")
        starts = np.concatenate([[0], np.cumsum(sizes)])
        lo = np.full((count, 3), np.inf)
        hi = np.full((count, 3), -np.inf)
        np.minimum.at(lo, labels, p)
        np.maximum.at(hi, labels, p)
        order = major[np.argsort(-np.linalg.norm(hi[major] - lo[major], axis=1), kind="stable")]
        done: list[int] = []
        for g in order:
            around = [d for d in done if np.all(lo[d] <= lo[g]) and np.all(hi[d] >= hi[g])]
            if around:
                pts = members[starts[g]:starts[g + 1]]
                sample = pts[np.linspace(0, pts.size - 1, min(64, pts.size)).astype(np.int64)]
                src = np.concatenate([members[starts[d]:starts[d + 1]] for d in around])
                if tree is None:
                    tree = cKDTree(p)
                an = _point_areas(p, tree, src)[:, None] * nrm[src] * comp_sign[labels[src]][:, None]
                w = _winding(p[sample], p[src], an)
                if np.median(w) > CAVITY_WINDING:
                    comp_sign[g] = -comp_sign[g]
            done.append(int(g))
    minor = ~is_major
    if minor.any():
        # minor groups follow the vote of their graph edges into major groups ...
        gi, gj = labels[i], labels[j]
        vote = np.zeros(count)
        to_major = minor[gi] & is_major[gj]
        np.add.at(vote, gi[to_major], agree[to_major] * comp_sign[gj[to_major]])
        to_major = minor[gj] & is_major[gi]
        np.add.at(vote, gj[to_major], agree[to_major] * comp_sign[gi[to_major]])
        # ... or, without such edges, their nearest major point
        lone = np.flatnonzero(minor[labels] & (vote[labels] == 0))
        if lone.size:
            major_pts = np.flatnonzero(in_major)
            _, nearest = cKDTree(p[major_pts]).query(p[lone], k=1, workers=-1)
            partner = major_pts[np.asarray(nearest, np.int64)]
            c = orientation_consistency(p, nrm, lone, partner) * comp_sign[labels[partner]]
            np.add.at(vote, labels[lone], c)
        comp_sign[minor] = np.where(vote[minor] < 0, -1.0, 1.0)
    return comp_sign[labels]


def oriented_normals(cloud: PointCloud, graph=None, *, k: int = 16) -> np.ndarray:
    """Oriented unit normals of a cloud: `estimate_normals` over `graph`, then `orient_normals`.

    The cloud's own normals (if any) orient the PCA ones, else its viewpoints,
    else the propagation over `graph` (None: ``k_sig_graph(cloud.points)``).

    Parameters
    ----------
    cloud : PointCloud
    graph : (N, N) sparse matrix or None, default None
    k : int, default 16
        Fallback neighbourhood of `estimate_normals`.

    Returns
    -------
    normals : (N, 3) float, unit, outward.
    """
    if not isinstance(cloud, PointCloud):
        raise TypeError(f"cloud must be a PointCloud, got {type(cloud).__name__}")
    p = cloud.points
    tree = cKDTree(p) if len(p) else None
    if graph is None and len(p):
        graph = k_sig_graph(p, tree=tree)
    nrm = estimate_normals(p, graph, k=k)
    return orient_normals(p, nrm, graph=graph, given=cloud.normals, viewpoints=cloud.viewpoints, tree=tree)
