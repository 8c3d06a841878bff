"""Proximity graphs against their O(N^2) definitions (scipy's cdist), plus structure and error paths."""
import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import given, strategies as st
from scipy.spatial import Delaunay, cKDTree
from scipy.spatial.distance import cdist

from reconstruction.params import GRAPHS as GRAPH_KINDS
from reconstruction.graphs import (WITNESS_FACTOR, ZERO_LENGTH, box_margin, connected_components, degree, delaunay_graph, edges,
                                   k_sig_graph, knn_graph, proximity_graph, pruned_delaunay_graph)


def _random(n, seed):
    return np.random.default_rng(seed).random((n, 3))


def _grid(m):
    """Integer lattice m^3: all distances are square roots of integers, ties are exact."""
    return np.stack(np.meshgrid(*[np.arange(float(m))] * 3, indexing="ij"), -1).reshape(-1, 3)


def _sphere(n, seed, noise=0.0):
    rng = np.random.default_rng(seed)
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    return u + noise * np.sqrt(4 * np.pi / n) * rng.normal(size=(n, 3))


def _check_structure(g, p):
    """Symmetric CSR, float64 lengths equal to the true distances, no self loops or stored zeros."""
    n = p.shape[0]
    assert sp.isspmatrix_csr(g) and g.shape == (n, n) and g.dtype == np.float64
    assert (g != g.T).nnz == 0
    assert g.diagonal().sum() == 0 and np.all(g.data > 0)
    g2 = g.copy()
    g2.sort_indices()
    assert np.array_equal(g2.indices, g.indices)  # already sorted
    e = edges(g)
    d = np.linalg.norm(p[e[:, 0]] - p[e[:, 1]], axis=1)
    np.testing.assert_allclose(np.asarray(g[e[:, 0], e[:, 1]]).ravel(), np.maximum(d, ZERO_LENGTH), rtol=1e-12)


def _adjacency(g):
    a = g.toarray() > 0
    return a


def _brute_ksig(p, k):
    d = cdist(p, p)
    r = np.sort(d, axis=1)[:, k]
    a = d <= r[:, None] + r[None, :]
    np.fill_diagonal(a, False)
    return a


# --------------------------------------------------------------------------- kNN

@pytest.mark.parametrize("k", [1, 3, 8])
def test_knn_matches_brute_force_on_random_points(k):
    p = _random(200, 1)
    g = knn_graph(p, k)
    _check_structure(g, p)
    d = cdist(p, p)
    np.fill_diagonal(d, np.inf)
    nearest = np.argsort(d, axis=1)[:, :k]
    want = np.zeros_like(d, dtype=bool)
    want[np.repeat(np.arange(200), k), nearest.ravel()] = True
    want |= want.T
    assert np.array_equal(_adjacency(g), want)
    assert degree(g).min() >= k


def test_knn_on_a_grid_with_ties():
    """With ties the neighbour set is not unique: every strictly closer point is in, nothing beyond the k-th is."""
    p = _grid(5)
    k = 4
    g = knn_graph(p, k)
    _check_structure(g, p)
    d = cdist(p, p)
    np.fill_diagonal(d, np.inf)
    dk = np.sort(d, axis=1)[:, k - 1]
    a = _adjacency(g)
    assert np.all(a[d < dk[:, None]])  # strictly closer than the k-th distance: always a neighbour
    assert not np.any(a & (d > np.maximum(dk[:, None], dk[None, :])))  # never beyond both k-th distances
    assert np.all(a.sum(axis=1) >= k)


# --------------------------------------------------------------------------- k-SIG

@pytest.mark.parametrize("k", [1, 2, 4, 7])
@pytest.mark.parametrize("cloud", ["random", "grid", "sphere"])
def test_k_sig_matches_its_definition(k, cloud):
    p = {"random": _random(200, 2), "grid": _grid(6), "sphere": _sphere(300, 3, 0.15)}[cloud]
    g = k_sig_graph(p, k)
    _check_structure(g, p)
    assert np.array_equal(_adjacency(g), _brute_ksig(p, k))


def test_k_sig_is_exact_with_many_points_on_the_kd_tree_path():
    """A dense blob and a sparse cloud: r_i > 2 median(r) for the sparse points sends them to the KD-tree path."""
    rng = np.random.default_rng(4)
    p = np.vstack([rng.random((150, 3)) * 0.1, rng.random((60, 3)) * 3.0 + 0.2])
    r = np.sort(cdist(p, p), axis=1)[:, 4]
    assert np.sum(r > 2 * np.median(r)) >= 40
    # exact while no ball B(p_i, 2 r_i) holds more than max_candidates points (here the blob is inside some)
    assert np.array_equal(_adjacency(k_sig_graph(p, 4, max_candidates=250)), _brute_ksig(p, 4))
    balls = (cdist(p, p) <= 2 * r[:, None]).sum(axis=1) - 1
    capped = _adjacency(k_sig_graph(p, 4))  # default cap 80: the sparse points seeing the blob lose far edges
    assert balls.max() > 80 and not np.any(capped & ~_brute_ksig(p, 4))


def test_k_sig_takes_the_kd_tree_path_in_blocks(monkeypatch):
    """The heavy points' candidates come in blocks of HEAVY_BLOCK (memory): blocks of 7 give
    the graph of one block, bit for bit."""
    import reconstruction.graphs as graphs

    rng = np.random.default_rng(4)
    p = np.vstack([rng.random((150, 3)) * 0.1, rng.random((60, 3)) * 3.0 + 0.2])
    whole = k_sig_graph(p, 4, max_candidates=250)
    monkeypatch.setattr(graphs, "HEAVY_BLOCK", 7)
    blocks = k_sig_graph(p, 4, max_candidates=250)
    assert np.array_equal(whole.indptr, blocks.indptr) and np.array_equal(whole.indices, blocks.indices)
    assert np.array_equal(whole.data, blocks.data)
    assert np.array_equal(_adjacency(blocks), _brute_ksig(p, 4))


def test_k_sig_caps_the_candidates_of_an_outlier():
    """A point at the centre of a sampled sphere: r = 1 and the definition joins it to all 300 points.

    With max_candidates = 64 it examines only its 64 nearest; the sphere points, whose balls B(p, 2 r) hold
    fewer than 64 points, keep their exact edges.
    """
    p = np.vstack([_sphere(300, 5), [[0.0, 0.0, 0.0]]])
    exact = _brute_ksig(p, 4)
    assert exact[-1].sum() == 300
    r = np.sort(cdist(p, p), axis=1)[:, 4]
    balls = (cdist(p, p) <= 2 * r[:, None]).sum(axis=1) - 1
    assert balls[:-1].max() <= 64 and balls[-1] == 300
    a = _adjacency(k_sig_graph(p, 4, max_candidates=64))
    assert 1 <= a[-1].sum() <= 64
    np.testing.assert_array_equal(a[:-1, :-1], exact[:-1, :-1])
    assert not np.any(a & ~exact)
    assert np.array_equal(_adjacency(k_sig_graph(p, 4, max_candidates=400)), exact)


def test_k_sig_keeps_coincident_points_joined_by_a_tiny_length():
    p = np.vstack([_random(50, 6), [[0.5, 0.5, 0.5], [0.5, 0.5, 0.5]]])
    g = k_sig_graph(p, 1)
    assert g[50, 51] == ZERO_LENGTH and g[51, 50] == ZERO_LENGTH
    assert np.array_equal(_adjacency(g), _brute_ksig(p, 1))


@given(st.integers(2, 40), st.integers(1, 6), st.integers(0, 10_000))
def test_k_sig_property_random_small_clouds(n, k, seed):
    p = np.random.default_rng(seed).normal(size=(n, 3))
    g = k_sig_graph(p, k)
    assert np.array_equal(_adjacency(g), _brute_ksig(p, min(k, n - 1)))
    assert (g != g.T).nnz == 0


def test_k_sig_contains_the_knn_graph():
    """Each point reaches its k nearest (|p_i - p_j| <= r_i <= r_i + r_j): kNN(k) is a subgraph of the k-SIG."""
    p = _sphere(400, 7, 0.1)
    a, b = _adjacency(knn_graph(p, 4)), _adjacency(k_sig_graph(p, 4))
    assert not np.any(a & ~b)


# --------------------------------------------------------------------------- Delaunay

def _simplex_edges(simplices):
    pairs = set()
    for t in simplices:
        for x in range(4):
            for y in range(x + 1, 4):
                a, b = sorted((int(t[x]), int(t[y])))
                pairs.add((a, b))
    return pairs


def _cut_cloud():
    """A sheet z = 0 over [0, 1]^2 (spacing 0.02) inside a box, and a blob of 20 points at
    z = 0.6 just outside the box's x = -0.01 face with one point, p0, just inside: the box's
    points see p0 alone, as a tile sees a point at the edge of its halo."""
    rng = np.random.default_rng(1)
    g = np.arange(0.0, 1.0001, 0.02)
    x, y = np.meshgrid(g, g, indexing="ij")
    sheet = np.column_stack([x.ravel(), y.ravel(), np.zeros(x.size)]) + rng.normal(0, 1e-3, (x.size, 3))
    blob = np.array([-0.03, 0.5, 0.6]) + rng.normal(0, 0.006, (20, 3))
    blob[:, 0] = np.minimum(blob[:, 0], -0.0101)
    pts = np.vstack([sheet, blob, [[-0.005, 0.5, 0.6]]])
    box = (np.array([-0.01, -0.01, -0.5]), np.array([1.01, 1.01, 1.0]))
    inside = np.flatnonzero(np.all((pts >= box[0]) & (pts <= box[1]), axis=1))
    return pts, box, inside


@pytest.mark.parametrize("kind", ["ksig", "knn", "delaunay"])
def test_a_graph_inside_a_box_has_the_whole_clouds_edges_away_from_its_faces(kind):
    pts, box, inside = _cut_cloud()
    whole = proximity_graph(pts, kind, cell=0.06).tocsr()[inside][:, inside]
    cut = proximity_graph(pts[inside], kind, cell=0.06, box=box).tocsr()
    naive = proximity_graph(pts[inside], kind, cell=0.06).tocsr()
    # Rows whose neighbours' neighbourhoods are inside the box too (edges <= 0.06 here; a
    # Delaunay edge's witness ball lies within 2 * WITNESS_FACTOR * s of its ends, s = 0.028).
    inner = box_margin(pts[inside], box) >= (0.25 if kind == "delaunay" else 0.1)
    assert inner.sum() > (600 if kind == "delaunay" else 1500)

    def differing(g):
        rows = np.flatnonzero(np.diff((abs(g - whole) > 0).tocsr().indptr) > 0)
        return rows[inner[rows]]

    def invented(g):  # edges of g that the whole cloud's graph lacks
        has = (abs(g) > 0).astype(np.int8)
        return int((has - has.multiply(abs(whole) > 0)).count_nonzero())

    p0 = inside.size - 1
    if kind != "delaunay":  # p0's Delaunay edges to the sheet are too long for any rule
        assert naive[p0].nnz > 0 and invented(naive) > 0  # p0 alone: its k nearest are on the sheet
    assert cut[p0].nnz == 0 and invented(cut) == 0
    assert differing(cut).size == 0
    if kind == "ksig":  # p0's radius, 0.6, joins it to sheet points 0.15 inside the box
        assert differing(naive).size > 0


def test_delaunay_graph_is_the_edge_set_of_the_tetrahedra():
    p = _random(200, 8)
    g = delaunay_graph(p)
    _check_structure(g, p)
    want = _simplex_edges(Delaunay(p, qhull_options="Qbb Qc Qz Q12").simplices)
    assert set(map(tuple, edges(g).tolist())) == want


def test_pruned_delaunay_follows_its_length_rule():
    p = _sphere(500, 9, 0.15)
    full = delaunay_graph(p)
    for factor, k in [(1.5, 6), (2.0, 4), (1.0, 3)]:
        g = pruned_delaunay_graph(p, factor=factor, k=k, witness=np.inf)
        _check_structure(g, p)
        s = np.sort(cdist(p, p), axis=1)[:, k]
        e = edges(full)
        d = np.linalg.norm(p[e[:, 0]] - p[e[:, 1]], axis=1)
        keep = d <= factor * np.minimum(s[e[:, 0]], s[e[:, 1]])
        assert set(map(tuple, edges(g).tolist())) == set(map(tuple, e[keep].tolist()))


def _smallest_empty_ball(p, i, j, tets):
    """Brute force: the radius of the smallest ball with p_i, p_j on its sphere and no point
    inside: the diametral ball, the circumball of (i, j, r) for every other point r, the
    circumsphere of each Delaunay tetrahedron through (i, j); the empty ones' smallest."""
    others = np.delete(np.arange(len(p)), [i, j])
    best = np.inf
    mid, half = 0.5 * (p[i] + p[j]), 0.5 * np.linalg.norm(p[i] - p[j])
    if np.linalg.norm(p[others] - mid, axis=1).min() >= half * (1 - 1e-12):
        best = half
    a, b = p[j] - p[i], p[others] - p[i]
    n = np.cross(a, b)  # circumcentre of (i, j, r): the plane's point equidistant from the three
    c = p[i] + np.cross(np.dot(a, a) * b - np.einsum("ij,ij->i", b, b)[:, None] * a, n) / (
        2 * np.einsum("ij,ij->i", n, n))[:, None]
    r = np.linalg.norm(c - p[i], axis=1)
    d = np.linalg.norm(c[:, None, :] - p[None, :, :], axis=2)
    d[np.arange(len(others)), others] = np.inf
    d[:, [i, j]] = np.inf
    empty = d.min(axis=1) >= r * (1 - 1e-12)
    if empty.any():
        best = min(best, r[empty].min())
    for t in tets[np.any(tets == i, axis=1) & np.any(tets == j, axis=1)]:
        m = 2 * (p[t[1:]] - p[t[0]])  # |c - p_t|^2 equal for the four corners
        c = np.linalg.solve(m, (p[t[1:]] ** 2).sum(1) - (p[t[0]] ** 2).sum())
        best = min(best, np.linalg.norm(c - p[t[0]]))
    return best


def test_pruned_delaunay_keeps_the_edges_a_small_empty_ball_witnesses():
    """The witness rule against a brute-force smallest empty ball per edge."""
    p = np.vstack([_sphere(200, 12, 0.15), _random(50, 13) * [1, 1, 0.01] + [1.5, 0, 0]])  # and a near-flat patch
    s = np.sort(cdist(p, p), axis=1)[:, 6]
    tets = Delaunay(p, qhull_options="Qbb Qc Qz Q12").simplices
    e = edges(pruned_delaunay_graph(p, witness=np.inf))
    ball = np.array([_smallest_empty_ball(p, i, j, tets) for i, j in e])
    for witness in (1.0, WITNESS_FACTOR):
        want = ball <= witness * np.minimum(s[e[:, 0]], s[e[:, 1]])
        assert 0.002 < 1 - want.mean() < 0.5  # the rule really drops some
        got = set(map(tuple, edges(pruned_delaunay_graph(p, witness=witness)).tolist()))
        assert got == set(map(tuple, e[want].tolist()))


def test_a_pruned_delaunay_graph_inside_a_box_is_the_whole_clouds_away_from_its_faces():
    """A nearly flat sheet in a box, two more sheets 0.5 above and below it outside: without
    the witness rule the box's points make edges deep inside that the whole cloud lacks (only
    huge balls, reaching the other sheets, witness them); with it, none."""
    rng = np.random.default_rng(1)
    g = np.arange(0.0, 1.0001, 0.02)
    x, y = np.meshgrid(g, g, indexing="ij")
    sheet = np.column_stack([x.ravel(), y.ravel(), np.zeros(x.size)])
    pts = np.vstack([sheet, sheet + [0, 0, 0.5], sheet - [0, 0, 0.5]]) + rng.normal(0, 1e-3, (3 * x.size, 3))
    box = (np.array([-0.01, -0.01, -0.45]), np.array([1.01, 1.01, 0.45]))
    inside = np.flatnonzero(np.all((pts >= box[0]) & (pts <= box[1]), axis=1))
    inner = box_margin(pts[inside], box) >= 0.25  # 2 * WITNESS_FACTOR * s (s = 0.028)
    assert inner.sum() > 500

    def compare(witness):
        whole = pruned_delaunay_graph(pts, witness=witness).tocsr()[inside][:, inside]
        cut = pruned_delaunay_graph(pts[inside], witness=witness, box=box).tocsr()
        has = (abs(cut) > 0).astype(np.int8)
        invented = int((has - has.multiply(abs(whole) > 0)).count_nonzero())
        rows = np.flatnonzero(np.diff((abs(cut - whole) > 0).tocsr().indptr) > 0)
        return invented, int(inner[rows].sum())

    invented, differing = compare(np.inf)
    assert invented > 100 and differing > 50  # measured 518 and 123
    assert compare(WITNESS_FACTOR) == (0, 0)


def test_pruned_delaunay_with_factor_2_and_k_4_is_inside_the_4_sig():
    p = _sphere(600, 10, 0.15)
    a = _adjacency(pruned_delaunay_graph(p, factor=2.0, k=4))
    assert not np.any(a & ~_adjacency(k_sig_graph(p, 4)))


def test_pruned_delaunay_keeps_a_noisy_sphere_connected_without_chords():
    p = _sphere(3000, 11, 0.15)
    g = pruned_delaunay_graph(p)
    assert connected_components(g).count <= 2
    e = edges(g)
    depth = 1 - np.linalg.norm(0.5 * (p[e[:, 0]] + p[e[:, 1]]), axis=1)
    assert depth.max() < 2 * np.sqrt(4 * np.pi / 3000)  # no chord dives into the ball
    assert 5 <= 2 * len(e) / len(p) <= 11


def test_delaunay_handles_coplanar_and_tiny_inputs():
    rng = np.random.default_rng(12)
    flat = np.column_stack([rng.random((100, 2)), np.zeros(100)])  # qhull fails on it without joggle
    g = delaunay_graph(flat)
    _check_structure(g, flat)
    assert degree(g).min() >= 2 and connected_components(g).count == 1
    four = rng.random((4, 3))
    assert edges(delaunay_graph(four)).shape == (6, 2)  # one tetrahedron
    assert delaunay_graph(np.zeros((1, 3))).nnz == 0 and delaunay_graph(np.zeros((0, 3))).shape == (0, 0)


def test_delaunay_duplicates_fall_back_to_joggle_and_keep_every_point():
    p = np.vstack([_random(60, 13), _random(5, 13)])  # five duplicated rows: qhull leaves them out
    g = delaunay_graph(p)
    assert degree(g).min() >= 1


# --------------------------------------------------------------------------- dispatch, helpers, errors

def test_proximity_graph_dispatches_with_defaults():
    p = _sphere(300, 14, 0.1)
    tree = cKDTree(p)
    assert (proximity_graph(p) != k_sig_graph(p, 4)).nnz == 0
    assert (proximity_graph(p, "knn", tree=tree) != knn_graph(p, 8)).nnz == 0
    assert (proximity_graph(p, "ksig", k=2) != k_sig_graph(p, 2)).nnz == 0
    assert (proximity_graph(p, kind="delaunay") != pruned_delaunay_graph(p)).nnz == 0
    assert set(GRAPH_KINDS) == {"ksig", "knn", "delaunay"}


def test_edges_degree_and_components():
    p = np.vstack([_random(40, 15), _random(30, 16) + 10.0])
    g = knn_graph(p, 3)
    e = edges(g)
    assert e.dtype == np.int64 and np.all(e[:, 0] < e[:, 1]) and len(e) == g.nnz // 2
    assert np.array_equal(e, e[np.lexsort((e[:, 1], e[:, 0]))])
    np.testing.assert_array_equal(degree(g), np.bincount(e.ravel(), minlength=70))
    comps = connected_components(g)
    assert comps.count == 2 and comps.labels.dtype == np.int64
    assert len(set(comps.labels[:40])) == 1 and len(set(comps.labels[40:])) == 1


def test_empty_and_single_point_inputs():
    for builder in (knn_graph, k_sig_graph, pruned_delaunay_graph):
        assert builder(np.zeros((0, 3))).shape == (0, 0)
        assert builder(np.zeros((1, 3))).nnz == 0
    assert edges(knn_graph(np.zeros((0, 3)))).shape == (0, 2)
    two = knn_graph(np.array([[0.0, 0, 0], [1, 0, 0]]), 8)  # k clipped to N - 1
    assert two.nnz == 2 and two[0, 1] == 1.0


def test_errors_name_the_argument():
    p = _random(20, 17)
    with pytest.raises(ValueError, match=r"kind must be one of \['delaunay', 'knn', 'ksig'\], got 'mst'"):
        proximity_graph(p, "mst")
    with pytest.raises(ValueError, match="k must be >= 1, got 0"):
        knn_graph(p, 0)
    with pytest.raises(TypeError, match="k must be an integer, got float"):
        k_sig_graph(p, 2.5)
    with pytest.raises(TypeError, match="k must be an integer, got bool"):
        k_sig_graph(p, True)
    with pytest.raises(ValueError, match="max_candidates must be >= 1, got 0"):
        k_sig_graph(p, 4, max_candidates=0)
    with pytest.raises(ValueError, match=r"points must have shape \(N, 3\), got \(20, 2\)"):
        knn_graph(p[:, :2])
    with pytest.raises(ValueError, match="points must be finite"):
        k_sig_graph(np.vstack([p, [[np.nan, 0, 0]]]))
    with pytest.raises(ValueError, match="tree must be built on the 20 points"):
        knn_graph(p, tree=cKDTree(p[:10]))
    with pytest.raises(TypeError, match="tree must be a scipy.spatial.cKDTree"):
        k_sig_graph(p, tree="tree")
    with pytest.raises(ValueError, match="factor must be finite and > 0, got -1"):
        pruned_delaunay_graph(p, factor=-1)
    with pytest.raises(TypeError, match="qhull_options must be a string or None, got int"):
        delaunay_graph(p, qhull_options=3)
    with pytest.raises(TypeError, match="graph must be a scipy.sparse matrix, got ndarray"):
        edges(np.eye(3))
    with pytest.raises(ValueError, match=r"graph must be square \(N, N\), got \(3, 4\)"):
        degree(sp.csr_matrix((3, 4)))
