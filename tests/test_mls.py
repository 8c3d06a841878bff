"""MLS surface: kernels, geodesic neighbourhoods and the per-query fit against brute force."""
import numpy as np
import pytest
from numpy.testing import assert_allclose
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra
from scipy.spatial import cKDTree

from reconstruction.cloud import PointCloud
from reconstruction.errors import TooFewPointsError
from reconstruction.graphs import prune_cross_edges
from reconstruction.linalg3 import smallest_eigvec as _smallest_eigvec
from reconstruction.mls import kernel_weight
from reconstruction.neighbourhoods import geodesic_neighbourhoods
from reconstruction.params import KERNELS, ReconstructionParams
from reconstruction.surface import build_surface, fit_surface


def mls_field(p, nrm, graph, **params):
    """The MLS surface of oriented points over exactly `graph` (no pruning)."""
    return fit_surface(PointCloud(p, nrm), graph, ReconstructionParams(**params))


def ksig_brute(p, k=4):
    """k-SIG by its definition, O(N^2)."""
    d = np.linalg.norm(p[:, None] - p[None], axis=2)
    r = np.sort(d, axis=1)[:, k]
    adj = (d <= r[:, None] + r[None, :]) & ~np.eye(len(p), dtype=bool)
    i, j = np.nonzero(adj)
    return csr_matrix((d[i, j], (i, j)), shape=(len(p), len(p)))


def sphere_cloud(n=3000, radius=0.5, noise=0.0, seed=0):
    rng = np.random.default_rng(seed)
    p = rng.normal(size=(n, 3))
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    nrm = p.copy()
    return p * radius + noise * rng.normal(size=(n, 1)) * nrm, nrm


@pytest.mark.parametrize("kernel", sorted(KERNELS))
def test_kernel_formulas(kernel):
    h = 0.7
    d = np.linspace(0, 2 * h, 41)
    u = d / h
    expected = {
        "gauss": np.where(u < 2.5, np.exp(-u ** 2), 0.0),
        "cubic": np.where(u < 1, 2 * u ** 3 - 3 * u ** 2 + 1, 0.0),
        "tricube": np.where(u < 1, (1 - u ** 3) ** 3, 0.0),
        "wendland": np.where(u < 1, (1 - u) ** 4 * (4 * u + 1), 0.0),
    }[kernel]
    assert_allclose(kernel_weight(d, h, kernel=kernel), expected, rtol=1e-12, atol=1e-15)
    assert kernel_weight(np.array([0.0]), h, kernel=kernel)[0] == pytest.approx(1.0)


def test_kernel_rejects_unknown():
    with pytest.raises(ValueError, match="kernel must be one of"):
        kernel_weight([0.1], 1.0, kernel="box")


def test_smallest_eigvec_matches_numpy():
    rng = np.random.default_rng(3)
    for _ in range(500):
        q = np.linalg.qr(rng.normal(size=(3, 3)))[0]
        lam = np.sort(rng.uniform(1e-3, 1, 3)) * 10.0 ** rng.uniform(-6, 0)
        lam[0] *= 10.0 ** rng.uniform(-6, -1)
        a = q @ np.diag(lam) @ q.T
        v = np.array(_smallest_eigvec(a[0, 0], a[0, 1], a[0, 2], a[1, 1], a[1, 2], a[2, 2]))
        ref = np.linalg.eigh(a)[1][:, 0]
        assert abs(abs(v @ ref) - 1) < 1e-9


def test_geodesic_neighbourhoods_match_dijkstra():
    p, _ = sphere_cloud(400, seed=1)
    g = ksig_brute(p, 3)
    radius = 0.15
    nb = geodesic_neighbourhoods(g, radius=radius, margin=1.0)
    ref = dijkstra(g, limit=radius)
    for i in range(0, 400, 7):
        row = slice(nb.indptr[i], nb.indptr[i + 1])
        idx, dist = nb.indices[row], nb.dist[row]
        assert np.all(np.diff(idx) > 0), "rows sorted by index"
        expect = np.flatnonzero(np.isfinite(ref[i]))
        assert_allclose(idx, expect)
        assert_allclose(dist, ref[i, expect], rtol=1e-6)


def test_the_dijkstra_heap_pops_in_order_ties_included():
    from reconstruction.linalg3 import heap_pop, heap_push

    rng = np.random.default_rng(4)
    d = np.round(rng.uniform(0, 1, 400), 2)  # many ties
    hd, hv, size = np.empty(400), np.empty(400, dtype=np.int64), 0
    for i in range(200):
        size = heap_push(hd, hv, size, float(d[i]), i)
    inside = sorted(d[:200].tolist())  # the keys the heap holds
    got = []
    for i in range(200, 400):  # pops interleaved with pushes, then the rest
        dd, v, size = heap_pop(hd, hv, size)
        assert dd == inside.pop(0)  # always the smallest held
        got.append((dd, v))
        size = heap_push(hd, hv, size, float(d[i]), i)
        inside = sorted(inside + [d[i]])
    while size:
        dd, v, size = heap_pop(hd, hv, size)
        assert dd == inside.pop(0)
        got.append((dd, v))
    assert sorted(v for _, v in got) == list(range(400)) and all(d[v] == dd for dd, v in got)


def test_auto_support_is_nth_graph_distance():
    p, _ = sphere_cloud(400, seed=2)
    g = ksig_brute(p, 3)
    nb = geodesic_neighbourhoods(g, n_support=12)
    ref = dijkstra(g)
    nth = np.sort(ref, axis=1)[:, 11]
    assert_allclose(nb.h, nth, rtol=1e-6)
    counts = np.diff(nb.indptr)
    assert np.all(counts >= 12)


def mls_reference(field, x, geodesic=True):
    """Brute-force MLS value at one query, straight from the formulas (scipy Dijkstra)."""
    P, N, g = field.points, field.point_normals, field.graph
    _, i1 = cKDTree(P).query(x)
    best = (np.inf, i1, 0.0)
    for j in g.indices[g.indptr[i1]:g.indptr[i1 + 1]]:
        e = P[j] - P[i1]
        t = np.clip((x - P[i1]) @ e / (e @ e), 0, 1)
        dd = np.linalg.norm(x - P[i1] - t * e)
        if dd < best[0]:
            best = (dd, j, t)
    _, i2, a = best
    L = np.linalg.norm(P[i2] - P[i1])
    hx = (1 - a) * field.h[i1] + a * field.h[i2]
    if geodesic:
        # Lists hold the points within field.list_radius of their centre; a point missing from
        # one list gets the triangle bound through the edge (documented in `_mls_eval`).
        lim = field.list_radius
        d1 = dijkstra(g, indices=i1, limit=lim[i1])
        d2 = dijkstra(g, indices=i2, limit=lim[i2]) if i2 != i1 else np.full(len(P), np.inf)
        d1, d2 = np.where(np.isinf(d1), d2 + L, d1), np.where(np.isinf(d2), d1 + L, d2)
        d = (1 - a) * (d1 + a * L) + a * (d2 + (1 - a) * L)
        d0 = min(a * L * (3 - 2 * a), (1 - a) * L * (1 + 2 * a))
        d = np.maximum(d - d0, 0)
    else:
        d = np.linalg.norm(P - x, axis=1)
    w = kernel_weight(d, hx, kernel=field.kernel)
    s = w > 0
    a_x = (w[s, None] * P[s]).sum(0) / w[s].sum()
    B = ((P[s] - a_x).T * w[s]) @ (P[s] - a_x)
    n = np.linalg.eigh(B)[1][:, 0]
    if n @ (w[s, None] * N[s]).sum(0) < 0:
        n = -n
    return n @ (x - a_x)


@pytest.mark.parametrize("distance", ["geodesic", "euclidean"])
@pytest.mark.parametrize("kernel", ["wendland", "gauss"])
def test_mls_value_matches_brute_force(distance, kernel):
    p, nrm = sphere_cloud(600, noise=0.005, seed=4)
    field = mls_field(p, nrm, ksig_brute(p, 4), distance=distance, kernel=kernel)
    rng = np.random.default_rng(5)
    q = p[rng.choice(600, 25)] + rng.normal(scale=0.01, size=(25, 3))
    got = field.value(q)
    ref = np.array([mls_reference(field, x, distance == "geodesic") for x in q])
    assert_allclose(got, ref, rtol=1e-6, atol=1e-9)


@pytest.mark.slow
def test_mls_reproduces_a_sphere():
    p, nrm = sphere_cloud(4000, noise=0.0, seed=6)
    field = mls_field(p, nrm, ksig_brute(p, 4))
    rng = np.random.default_rng(7)
    q = rng.normal(size=(2000, 3))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q *= rng.uniform(0.49, 0.51, size=(2000, 1))
    f = field.value(q)
    assert np.isfinite(f).all()
    # Signed distance to the sphere up to the fit's curvature bias: every weighted point lies within
    # the support radius rho of the nearest sample, and the centroid of a spherical cap of radius rho
    # sits at most rho^2 / (2R) below the sphere.
    rho = float((field.h * field.support).max())
    err = np.abs(f - (np.linalg.norm(q, axis=1) - 0.5))
    assert err.max() < rho ** 2 / (2 * 0.5)
    assert np.median(err) < 0.25 * rho ** 2 / (2 * 0.5)
    nx = field.normal(q)
    assert np.min(np.einsum("ij,ij->i", nx, q / np.linalg.norm(q, axis=1, keepdims=True))) > 0.99


@pytest.mark.slow
def test_many_unordered_queries_give_the_same_values_as_small_batches():
    # From SORT_MIN_QUERIES on, evaluate() sorts the queries by grid cell and puts the results
    # back in the caller's order: the values, normals and NaNs must be those of small batches.
    from reconstruction import mls

    p, nrm = sphere_cloud(4000, noise=0.002, seed=9)
    field = mls_field(p, nrm, ksig_brute(p, 4))
    rng = np.random.default_rng(10)
    n = mls.SORT_MIN_QUERIES + 123
    q = rng.normal(size=(n, 3))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q *= rng.uniform(0.3, 0.7, size=(n, 1))  # some far from the points: NaN
    f, nx = field.evaluate(q)
    step = mls.SORT_MIN_QUERIES // 4
    parts = [field.evaluate(q[i:i + step]) for i in range(0, n, step)]
    assert_allclose(f, np.concatenate([a for a, _ in parts]), rtol=0, atol=0)
    assert_allclose(nx, np.concatenate([b for _, b in parts]), rtol=0, atol=0)
    assert 0.05 < np.isnan(f).mean() < 0.95


def test_domain_is_nan_far_from_points():
    p, nrm = sphere_cloud(2000, seed=8)
    field = mls_field(p, nrm, ksig_brute(p, 4))
    f = field.value(np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.5], [2.0, 0.0, 0.0]]))
    assert np.isnan(f[0]) and np.isnan(f[2])
    assert abs(f[1]) < 1e-2


def test_prune_cross_edges_cuts_bridges_between_parallel_sheets():
    rng = np.random.default_rng(9)
    xy = rng.uniform(0, 1, size=(800, 2))
    top = np.c_[xy[:400], np.full(400, 0.125)]  # gap 2.5x the spacing sqrt(1/400)
    bot = np.c_[xy[400:], np.zeros(400)]
    p = np.r_[top, bot]
    n = np.tile([0.0, 0.0, 1.0], (800, 1))
    g = ksig_brute(p, 6)
    cross = lambda m: np.sum((m.tocoo().row < 400) != (m.tocoo().col < 400))  # noqa: E731
    assert cross(g) > 0, "the test needs a graph with bridges"
    pruned = prune_cross_edges(g, p, n)
    assert cross(pruned) == 0
    # Edges within a sheet all survive.
    assert pruned.nnz == g.nnz - cross(g)


def test_mls_arguments_are_validated():
    p, nrm = sphere_cloud(200)
    g = ksig_brute(p)
    with pytest.raises(ValueError, match="kernel must be one of"):
        ReconstructionParams(kernel="box")
    with pytest.raises(ValueError, match="graph must be one of"):
        ReconstructionParams(graph="rng")
    with pytest.raises(ValueError, match="distance must be one of"):
        ReconstructionParams(distance="manhattan")
    with pytest.raises(ValueError, match="bandwidth must be 'auto' or a positive number"):
        ReconstructionParams(bandwidth="wide")
    with pytest.raises(ValueError, match="bandwidth must be 'auto' or a positive number"):
        ReconstructionParams(bandwidth=-1.0)
    with pytest.raises(ValueError, match=r"k must be an integer in \[1, 64\]"):
        ReconstructionParams(k=0)
    with pytest.raises(ValueError, match="support_points must be an integer >= 4"):
        fit_surface(PointCloud(p, nrm), g, support_points=3)
    with pytest.raises(ValueError, match="needs oriented normals"):
        fit_surface(PointCloud(p), g)
    with pytest.raises(TooFewPointsError, match="at least 10 points"):
        fit_surface(PointCloud(p[:5], nrm[:5]), g[:5, :5])
    with pytest.raises(TooFewPointsError, match="at least 10 points"):
        build_surface(PointCloud(p[:5]))
    with pytest.raises(ValueError, match=r"points must have shape \(N, 3\)"):
        PointCloud(p[:, :2])


@pytest.mark.slow
def test_build_surface_is_the_surface_reconstruct_meshes():
    # One recipe: the field `reconstruct` meshes is `build_surface` of the canonical cloud.
    from reconstruction.pipeline import preprocess, reconstruct

    p, _ = sphere_cloud(3000, noise=0.003, seed=12)
    cloud = PointCloud(p)
    rec = reconstruct(cloud, resolution=32)
    field = build_surface(preprocess(cloud).cloud)
    assert np.array_equal(field.points, rec.field.points)
    assert np.array_equal(field.h, rec.field.h)
    assert np.array_equal(field.point_normals, rec.field.point_normals)
    q = rec.field.points[::50] + 0.01
    assert np.array_equal(field.value(q), rec.field.value(q), equal_nan=True)


@pytest.mark.parametrize("shape", ["sphere", "plane", "line"])
@pytest.mark.parametrize("reach", [0.01, 0.05, 0.5])
def test_point_grid_nearest_matches_kdtree(shape, reach):
    from scipy.spatial import cKDTree

    from reconstruction.mls import PointGrid

    g = np.random.default_rng(11)
    if shape == "sphere":
        p = g.normal(size=(20_000, 3))
        p /= np.linalg.norm(p, axis=1, keepdims=True)
    elif shape == "plane":  # a flat box: one grid axis has a single cell
        p = np.c_[g.uniform(-1, 1, size=(20_000, 2)), np.zeros(20_000)]
    else:
        p = np.c_[g.uniform(-1, 1, 5000), np.zeros(5000), np.zeros(5000)]
    x = np.vstack([p[g.integers(0, len(p), 20_000)] + g.normal(scale=0.02, size=(20_000, 3)),
                   g.uniform(-1.5, 1.5, size=(5000, 3)), [[1e6, 0, 0], [0, -1e6, 3]]])
    grid = PointGrid(p)
    got = grid.nearest(x, reach)
    d, want = cKDTree(p).query(x, k=1, distance_upper_bound=reach)
    assert np.array_equal(got, want)
    assert (got == len(p)).any() and (got < len(p)).any()


def _convex_edge(given: bool, n: int = 6000):
    """Two faces meeting at a 90 degree convex edge along y (the solid: x < 0 and z < 0), n
    random points, and their spacing: (field, spacing)."""
    rng = np.random.default_rng(0)
    u, y = rng.uniform(-1, 0, n), rng.uniform(-1, 1, n)
    on_z = rng.uniform(size=n) < 0.5
    p = np.where(on_z[:, None], np.c_[u, y, 0 * u], np.c_[0 * u, y, u])
    nrm = np.where(on_z[:, None], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0])
    return build_surface(PointCloud(p, nrm if given else None)), np.sqrt(4.0 / n)


@pytest.mark.parametrize("given", [True, False], ids=["normals-given", "normals-estimated"])
def test_no_blister_outside_a_convex_edge(given):
    """Two faces meeting at a 90 degree convex edge (the solid: x < 0 and z < 0). A query just
    outside one face but near the other took that other face's plane continued past the edge
    (inside by a fraction of a spacing): 17 of 7,060 queries within 1.5 spacings of the edge
    came out inside with the true normals given, 10 with estimated ones. The larger of the two
    faces' values there (`mls.SHARP_ITERATIONS`) leaves none."""
    field, s = _convex_edge(given)
    g = np.linspace(-1.5, 1.5, 31) * s
    gx, gz = (a.ravel() for a in np.meshgrid(g, g))
    q = np.concatenate([np.c_[gx, np.full(gx.size, yy), gz] for yy in np.linspace(-0.5, 0.5, 11)])
    outside = (q[:, 0] > 0.2 * s) | (q[:, 2] > 0.2 * s)
    v = field.value(q)
    ok = np.isfinite(v)
    assert (outside & ok).sum() > 6000
    assert (v[outside & ok] >= 0).all(), np.flatnonzero(outside & ok & (v < 0)).size


@pytest.mark.parametrize("given", [True, False], ids=["normals-given", "normals-estimated"])
def test_a_convex_edge_is_not_rounded(given):
    """On the edge line itself the value is zero. The sharp value took the larger of the crease
    blend and the second face, and the blend's plain-fit part (the plane through both faces'
    centroid) lies inside the edge: +0.33 spacings there (median; 5-95 % 0.16-0.51), a rounded
    edge (cube_minus_sphere: +0.6 tau, recall 0.9968). With each face's own refitted value where
    the refit has settled on one face (`mls.SHARP_SETTLED_LO`) the edge is sharp."""
    field, s = _convex_edge(given)
    y = np.linspace(-0.5, 0.5, 201)
    v = field.value(np.c_[0 * y, y, 0 * y]) / s
    assert np.isfinite(v).all()
    assert abs(np.median(v)) < 0.02 and np.quantile(np.abs(v), 0.9) < 0.15, np.quantile(v, [0.05, 0.5, 0.95])
