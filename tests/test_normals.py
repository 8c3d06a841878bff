"""PCA normals against brute force and analytic truth; orientation on closed shapes, thin parts and nested walls."""
import json
from pathlib import Path

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.spatial import cKDTree

from reconstruction.cloud import PointCloud
from reconstruction.errors import TooFewPointsError
from reconstruction.graphs import k_sig_graph, knn_graph, proximity_graph
from reconstruction.linalg3 import eig3_many
from reconstruction.normals import adaptive_min_size, crease_normals, estimate_normals, local_pca, surface_variation
from reconstruction.orientation import _winding, orient_normals, orientation_consistency, oriented_normals

SAMPLES = Path(__file__).resolve().parent.parent / "sample_clouds"


# --------------------------------------------------------------------------- test clouds: points, true normals, spacing

def sphere(n, rng, radius=1.0):
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    return radius * u, u.copy(), np.sqrt(4 * np.pi * radius ** 2 / n)


def torus(n, rng, big=1.0, small=0.35):
    """Area-uniform by rejection on the tube angle (the area element is (R + r cos v) du dv)."""
    uv = np.empty((0, 2))
    while uv.shape[0] < n:
        cand = rng.uniform(0, 2 * np.pi, size=(2 * n, 2))
        keep = rng.uniform(size=2 * n) < (big + small * np.cos(cand[:, 1])) / (big + small)
        uv = np.vstack([uv, cand[keep]])
    u, v = uv[:n, 0], uv[:n, 1]
    nrm = np.column_stack([np.cos(v) * np.cos(u), np.cos(v) * np.sin(u), np.sin(v)])
    ring = np.column_stack([big * np.cos(u), big * np.sin(u), np.zeros(n)])
    return ring + small * nrm, nrm, np.sqrt(4 * np.pi ** 2 * big * small / n)


def plate(n, rng, a=1.0, b=0.6, thickness=2.5):
    """Rounded slab: the points at distance rho from the rectangle [-a, a] x [-b, b] x {0}, 2 rho = thickness x spacing.

    Faces, half-cylinder rims and quarter-sphere corners, each sampled by area; the normal is the unit vector
    from the nearest point of the rectangle.
    """
    rho = 0.0
    for _ in range(60):  # the spacing depends on the area, which depends on rho
        area = 8 * a * b + 2 * np.pi * rho * (2 * a + 2 * b) + 4 * np.pi * rho ** 2
        rho = 0.5 * thickness * np.sqrt(area / n)
    pieces = np.array([8 * a * b, 4 * np.pi * rho * a, 4 * np.pi * rho * b, 4 * np.pi * rho ** 2])
    which = rng.choice(4, size=n, p=pieces / pieces.sum())
    base = np.zeros((n, 3))
    nrm = np.zeros((n, 3))
    m = which == 0
    base[m, 0], base[m, 1] = rng.uniform(-a, a, m.sum()), rng.uniform(-b, b, m.sum())
    nrm[m, 2] = rng.choice([-1.0, 1.0], m.sum())
    for piece, along, across, half in ((1, 0, 1, b), (2, 1, 0, a)):
        m = which == piece
        k = m.sum()
        phi = rng.uniform(-np.pi / 2, np.pi / 2, k)
        side = rng.choice([-1.0, 1.0], k)
        base[m, along] = rng.uniform(-(a + b - half), a + b - half, k)
        base[m, across] = side * half
        nrm[m, across] = side * np.cos(phi)
        nrm[m, 2] = np.sin(phi)
    m = which == 3
    u = rng.normal(size=(m.sum(), 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    base[m, 0], base[m, 1] = np.sign(u[:, 0]) * a, np.sign(u[:, 1]) * b
    nrm[m] = u
    return base + rho * nrm, nrm, np.sqrt(area / n)


def shell(n, rng, gap=3.0):
    """Difference(sphere 1, sphere 1 - gap x spacing): the outer wall points out, the inner one to the centre."""
    s = np.sqrt(4 * np.pi / n)
    for _ in range(60):
        s = np.sqrt(4 * np.pi * (1 + (1 - gap * s) ** 2) / n)
    inner = 1 - gap * s
    n_out = int(round(n / (1 + inner ** 2)))
    po, no, _ = sphere(n_out, rng)
    pi, ni, _ = sphere(n - n_out, rng, inner)
    return np.vstack([po, pi]), np.vstack([no, -ni]), s


def nested(n, rng):
    """A ball r = 0.5 inside the cavity r = 0.8 of a ball r = 1: out, in, out."""
    radii, signs = np.array([1.0, 0.8, 0.5]), np.array([1.0, -1.0, 1.0])
    counts = np.round(n * radii ** 2 / (radii ** 2).sum()).astype(int)
    parts = [sphere(c, rng, r) for c, r in zip(counts, radii)]
    return (np.vstack([q[0] for q in parts]), np.vstack([sg * q[1] for q, sg in zip(parts, signs)]),
            np.sqrt(4 * np.pi * (radii ** 2).sum() / counts.sum()))


SHAPES = {"sphere": sphere, "torus": torus, "plate": plate, "shell": shell,
          "wide_shell": lambda n, rng: shell(n, rng, 6.0), "nested": nested}


def noisy(shape, n=4000, noise=0.15, seed=0):
    rng = np.random.default_rng(seed)
    p, nrm, s = SHAPES[shape](n, rng)
    return p + noise * s * rng.normal(size=p.shape), nrm, s


def agreement(normals, truth):
    return float(np.mean((normals * truth).sum(axis=1) > 0))


def angles(normals, truth):
    return np.degrees(np.arccos(np.clip(np.abs((normals * truth).sum(axis=1)), 0, 1)))


# --------------------------------------------------------------------------- the 3x3 eigen-solver

def test_eig3_matches_lapack_on_generic_and_degenerate_matrices():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(300, 3, 3))
    spd = a @ a.transpose(0, 2, 1)
    b = rng.normal(size=(300, 3, 2))
    planar = b @ b.transpose(0, 2, 1)  # rank 2: the smallest eigenvalue is 0
    c = rng.normal(size=(300, 3, 1))
    line = c @ c.transpose(0, 2, 1)  # rank 1: a double zero eigenvalue
    q, _ = np.linalg.qr(rng.normal(size=(300, 3, 3)))
    repeated = q @ np.diag([1.0, 1.0, 5.0]) @ q.transpose(0, 2, 1)
    special = np.stack([np.eye(3) * 2.0, np.zeros((3, 3)), np.diag([3.0, 1.0, 1.0]), np.diag([1e-300, 2.0, 3.0])])
    # a double root of the characteristic cubic moves by O(sqrt(eps)) under rounding: 1e-7 there, 1e-12 elsewhere
    for m, tol in ((spd, 1e-12), (planar, 1e-12), (spd * 1e-12, 1e-12), (spd * 1e12, 1e-12), (line, 1e-7),
                   (repeated, 1e-7), (special, 1e-7)):
        vals, vecs = eig3_many(np.ascontiguousarray(m))
        want = np.linalg.eigvalsh(m)
        scale = np.abs(want).max(axis=1, keepdims=True) + 1e-300
        np.testing.assert_allclose(vals / scale, want / scale, atol=tol)
        np.testing.assert_allclose(np.linalg.norm(vecs, axis=1), 1.0, rtol=1e-12)
        resid = np.einsum("nij,nj->ni", m, vecs) - vals[:, :1] * vecs
        assert np.all(np.linalg.norm(resid, axis=1) <= 10 * tol * scale[:, 0])


# --------------------------------------------------------------------------- PCA

def test_pca_of_a_plane_is_exact():
    rng = np.random.default_rng(1)
    uv = rng.uniform(-1, 1, size=(800, 2))
    e1, e2 = np.array([1.0, 0.0, 0.3]), np.array([0.0, 1.0, -0.2])
    p = uv[:, :1] * e1 + uv[:, 1:] * e2 + np.array([5.0, -3.0, 2.0])
    true = np.cross(e1, e2) / np.linalg.norm(np.cross(e1, e2))
    for graph in (k_sig_graph(p), None):
        pca = local_pca(p, graph)
        np.testing.assert_allclose(np.abs(pca.normals @ true), 1.0, atol=1e-10)
        assert pca.variation.max() < 1e-12 and pca.eigenvalues[:, 0].max() < 1e-12 * pca.eigenvalues[:, 2].min()


def _cov_eigs(p, idx):
    q = p[idx]
    c = q - q.mean(axis=0)
    return np.linalg.eigvalsh(c.T @ c / len(idx))


def test_pca_matches_brute_force_over_graph_neighbourhoods():
    rng = np.random.default_rng(2)
    p, _, _ = sphere(150, rng)
    p += 0.05 * rng.normal(size=p.shape)
    g = k_sig_graph(p, 3)
    full = local_pca(p, g, adaptive=False)
    adaptive = local_pca(p, g)
    sizes = np.array([8, 12, 16, 24, 32, 48, 64, 96, 128])
    for i in range(len(p)):
        nbr = np.concatenate([[i], g.indices[g.indptr[i]:g.indptr[i + 1]]])
        np.testing.assert_allclose(full.eigenvalues[i], _cov_eigs(p, nbr), rtol=1e-8, atol=1e-14)
        assert full.size[i] == len(nbr)
        # adaptive: the nearest m (self first) for m in the size ladder or all, whichever is flattest
        order = nbr[np.argsort(np.linalg.norm(p[nbr] - p[i], axis=1), kind="stable")]
        cands = [m for m in sizes if m < len(order)] + [len(order)]
        var = [(lambda e: e[0] / e.sum())(_cov_eigs(p, order[:m])) for m in cands]
        assert adaptive.size[i] == cands[int(np.argmin(var))]
        np.testing.assert_allclose(adaptive.variation[i], min(var), rtol=1e-8, atol=1e-14)


def test_points_with_fewer_than_three_graph_neighbours_use_their_k_nearest():
    rng = np.random.default_rng(3)
    p, _, _ = sphere(300, rng)
    g = k_sig_graph(p).tolil()
    lonely = np.arange(0, 300, 7)
    for i in lonely:
        for j in g.rows[i][2:]:  # keep at most two neighbours
            g[i, j] = 0
            g[j, i] = 0
    g = sp.csr_matrix(g)
    g.eliminate_zeros()
    few = np.flatnonzero(np.diff(g.indptr) < 3)
    assert few.size >= lonely.size
    pca = local_pca(p, g, k=10, adaptive=False)
    _, nn = cKDTree(p).query(p[few], k=11)
    for row, i in enumerate(few):
        np.testing.assert_allclose(pca.eigenvalues[i], _cov_eigs(p, nn[row]), rtol=1e-8, atol=1e-14)


def test_pca_normals_of_a_sphere():
    """Noise-free: the fitted plane of a patch of the unit sphere tilts by less than the patch's angular radius,
    here bounded by the longest graph edge at the point. Noisy (0.1 spacing): regression bounds on the measured
    2.3 degrees median, 12 degrees at the 99th percentile."""
    rng = np.random.default_rng(4)
    p, truth, s = sphere(4000, rng)
    g = k_sig_graph(p)
    longest = np.maximum.reduceat(g.data, g.indptr[:-1])
    for adaptive in (True, False):
        err = np.radians(angles(estimate_normals(p, g, adaptive=adaptive), truth))
        assert np.all(err <= longest)
    q = p + 0.1 * s * rng.normal(size=p.shape)
    err = angles(estimate_normals(q, k_sig_graph(q)), truth)
    assert np.median(err) < 3.0 and np.percentile(err, 99) < 15.0


def test_a_noisy_cloud_fits_no_plane_to_fewer_points_than_its_noise_needs():
    """Noise 0.2 spacing on a torus (noise ratio ~0.31, below the decimation's 0.37): the adaptive
    fit over subsets from 8 points leaves ~100 of 20k normals more than 30 degrees off (measured
    117 and 91 with seeds 1 and 2), from `adaptive_min_size` (10-11 points) 3; after the crease
    pass the pipeline's normals have 0-3 over seeds 1-3 (18-30 with subsets from 8). The thin walls' noise ratios
    (0.18-0.19 at 10 % noise) keep subsets from 8."""
    from reconstruction.bandwidth import noise_ratio
    from reconstruction.surface import _unoriented_normals

    rng = np.random.default_rng(1)
    p, truth, s = torus(20000, rng)
    q = p + 0.2 * s * rng.normal(size=p.shape)
    ratio = noise_ratio(q)
    assert 0.27 < ratio < 0.35
    g = k_sig_graph(q)
    smallest = adaptive_min_size(ratio)
    assert smallest > 8 and adaptive_min_size(0.19) == 8
    off_8 = np.sum(angles(estimate_normals(q, g), truth) > 30)
    off = np.sum(angles(estimate_normals(q, g, min_size=smallest), truth) > 30)
    assert off <= 10 and off_8 >= 5 * max(off, 10)
    assert np.sum(angles(_unoriented_normals(q, g, ratio)[0], truth) > 30) <= 8


def test_adaptive_fit_resists_the_far_side_of_a_thin_plate():
    p, truth, _ = noisy("plate", 6000)
    g = k_sig_graph(p)
    bad_full = np.mean(angles(estimate_normals(p, g, adaptive=False), truth) > 45)
    bad_adaptive = np.mean(angles(estimate_normals(p, g), truth) > 45)
    assert bad_adaptive < 0.01 and bad_adaptive < 0.5 * bad_full


def test_surface_variation_separates_planes_from_blobs():
    rng = np.random.default_rng(5)
    blob = rng.normal(size=(500, 3))
    # 1/3 for an exactly isotropic neighbourhood; 31 Gaussian samples give a median of about 0.22
    assert np.median(surface_variation(blob, k=30, adaptive=False)) > 0.18
    flat = np.column_stack([rng.random((500, 2)), np.zeros(500)])
    assert surface_variation(flat, knn_graph(flat, 8)).max() < 1e-12


def test_pca_edge_cases_and_errors():
    empty = local_pca(np.zeros((0, 3)))
    assert empty.normals.shape == (0, 3) and empty.variation.shape == (0,)
    three = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    np.testing.assert_allclose(np.abs(estimate_normals(three)), [[0, 0, 1]] * 3, atol=1e-12)
    with pytest.raises(TooFewPointsError, match="normals need at least 3 points, got 2"):
        estimate_normals(three[:2])
    p = np.random.default_rng(6).random((20, 3))
    with pytest.raises(ValueError, match=r"graph must have shape \(20, 20\) like points, got \(10, 10\)"):
        estimate_normals(p, sp.csr_matrix((10, 10)))
    with pytest.raises(TypeError, match="graph must be a scipy.sparse matrix, got list"):
        estimate_normals(p, [[0]])
    with pytest.raises(ValueError, match="k must be >= 1, got 0"):
        estimate_normals(p, k=0)
    with pytest.raises(ValueError, match=r"points must have shape \(N, 3\), got \(20,\)"):
        local_pca(p[:, 0])


# --------------------------------------------------------------------------- orientation building blocks

def test_orientation_consistency_analytic_cases():
    t = np.linspace(0.1, 6.0, 12)
    circle = np.column_stack([np.cos(t), np.sin(t), np.zeros(12)])  # any two points of a circle, outward normals
    i, j = np.triu_indices(12, 1)
    np.testing.assert_allclose(orientation_consistency(circle, circle, i, j), 1.0, atol=1e-12)
    np.testing.assert_allclose(orientation_consistency(circle, -circle, i, j), 1.0, atol=1e-12)  # both flipped
    assert np.all(orientation_consistency(circle, circle * np.where(np.arange(12) < 6, 1, -1)[:, None],
                                          i[j >= 6], j[j >= 6])[i[j >= 6] < 6] < -0.99)
    plate = np.array([[0.0, 0, 0.5], [0.1, 0, -0.5]])  # two faces of a plate, across it: opposite normals agree
    up_down = np.array([[0.0, 0, 1], [0, 0, -1]])
    assert orientation_consistency(plate, up_down, [0], [1])[0] > 0.9
    assert orientation_consistency(plate, up_down * [[1], [-1]], [0], [1])[0] < -0.9
    flat = np.array([[0.0, 0, 0], [1, 0, 0]])  # on one sheet it is Hoppe's n_i . n_j
    assert orientation_consistency(flat, up_down, [0], [1])[0] == -1.0
    np.testing.assert_allclose(orientation_consistency(plate, up_down, [0], [1], noise=1e6), -1.0, atol=1e-9)


def test_generalised_winding_number_of_a_sphere():
    rng = np.random.default_rng(7)
    p, nrm, _ = sphere(20000, rng)
    an = nrm * (4 * np.pi / len(p))
    w = _winding(np.array([[0.0, 0, 0], [0.3, -0.2, 0.1], [3.0, 0, 0], [0, 0, -1.8]]), p, an)
    np.testing.assert_allclose(w, [1, 1, 0, 0], atol=0.01)


# --------------------------------------------------------------------------- orientation: propagation and outward rule

@pytest.mark.parametrize("shape", list(SHAPES))
def test_orientation_of_estimated_normals_matches_the_truth(shape):
    p, truth, _ = noisy(shape)
    g = k_sig_graph(p)
    out = orient_normals(p, estimate_normals(p, g), graph=g)
    assert agreement(out, truth) >= 0.99


@pytest.mark.parametrize("shape", list(SHAPES))
def test_orientation_recovers_randomly_flipped_true_normals(shape):
    p, truth, _ = noisy(shape, seed=1)
    flips = np.random.default_rng(8).choice([-1.0, 1.0], size=(len(p), 1))
    out = orient_normals(p, truth * flips)
    assert agreement(out, truth) >= 0.995


@pytest.mark.parametrize("kind", ["knn", "delaunay"])
@pytest.mark.parametrize("shape", ["plate", "shell"])
def test_orientation_over_other_graphs(shape, kind):
    p, truth, _ = noisy(shape, seed=2)
    g = proximity_graph(p, kind)
    assert agreement(orient_normals(p, estimate_normals(p, g), graph=g), truth) >= 0.99


def test_orientation_is_per_component_for_separate_objects():
    rng = np.random.default_rng(9)
    a, na, _ = sphere(1500, rng)
    b, nb, _ = torus(2500, rng)
    p = np.vstack([a * 0.5 + [3.0, 0, 0], b])
    truth = np.vstack([na, nb])
    out = orient_normals(p, estimate_normals(p))
    assert agreement(out, truth) >= 0.99


def test_a_small_island_facing_the_other_way_is_flipped_back():
    """`orientation._flat_islands`: 15 true normals of a noisy sphere flipped in one patch are
    flagged, nothing else is; the two faces of a plate one spacing thick (opposite normals, but
    not on one tangent plane) and a randomly flipped half of the sphere (no small island) are not."""
    from reconstruction.orientation import _flat_islands, _propagate_signs

    def edges(q, nrm):
        _, _, _, i, j, _, _, flat = _propagate_signs(q, nrm, k_sig_graph(q))
        return i, j, flat

    p, truth, _ = noisy("sphere", 4000, noise=0.1, seed=4)
    i, j, flat = edges(p, truth)
    ones = np.ones(len(p))
    assert not _flat_islands(ones, i, j, flat).any()
    patch = cKDTree(p).query(p[0], k=15)[1]
    bad = ones.copy()
    bad[patch] = -1.0
    np.testing.assert_array_equal(np.flatnonzero(_flat_islands(bad, i, j, flat)), np.sort(patch))
    assert not _flat_islands(np.where(p[:, 2] > 0, 1.0, -1.0), i, j, flat).any()
    q, nq, _ = plate(4000, np.random.default_rng(5), thickness=1.0)
    assert not _flat_islands(np.ones(len(q)), *edges(q, nq)).any()


def test_orientation_only_flips_signs():
    p, truth, _ = noisy("torus", 2000, seed=3)
    n0 = estimate_normals(p) * np.linspace(0.5, 2.0, 2000)[:, None]  # lengths are kept too
    out = orient_normals(p, n0)
    assert np.array_equal(np.abs(out), np.abs(n0))
    assert agreement(out, truth) >= 0.99


def test_given_normals_set_the_signs_point_by_point():
    p, truth, _ = noisy("sphere", 1000, seed=4)
    n0 = estimate_normals(p)
    given = truth + 0.3 * np.random.default_rng(10).normal(size=truth.shape)
    given[:10] = 0.0
    out = orient_normals(p, n0, given=given, viewpoints=np.zeros_like(p))  # given wins over viewpoints
    want = np.where(((n0 * given).sum(axis=1) < 0)[:, None], -n0, n0)
    np.testing.assert_array_equal(out, want)
    np.testing.assert_array_equal(out[:10], n0[:10])


def test_viewpoints_orient_towards_the_scanner():
    """Each point seen from a scanner in front of it (3 spacings out along the normal, jittered sideways)."""
    rng = np.random.default_rng(11)
    p, truth, s = noisy("torus", 3000, seed=5)
    views = p + 3 * truth + rng.normal(size=p.shape) * 0.5
    n0 = estimate_normals(p)
    out = orient_normals(p, n0, viewpoints=views)
    np.testing.assert_array_equal(out, np.where(((n0 * (views - p)).sum(axis=1) < 0)[:, None], -n0, n0))
    assert agreement(out, truth) >= 0.999


def test_oriented_normals_of_a_cloud_use_given_then_viewpoints_then_propagation():
    p, truth, _ = noisy("shell", 3000, seed=6)
    g = k_sig_graph(p)
    n0 = estimate_normals(p, g)
    bare = oriented_normals(PointCloud(p), g)
    np.testing.assert_array_equal(bare, orient_normals(p, n0, graph=g))
    assert agreement(bare, truth) >= 0.99
    wrong_views = p - truth  # scanners behind the surface: viewpoints must be obeyed, not outvoted
    assert agreement(oriented_normals(PointCloud(p, viewpoints=wrong_views), g), truth) <= 0.01
    inward = oriented_normals(PointCloud(p, normals=-truth, viewpoints=p + truth))
    assert agreement(inward, truth) <= 0.01  # given normals win
    assert oriented_normals(PointCloud(np.zeros((0, 3)))).shape == (0, 3)


def test_orientation_errors_name_the_argument():
    p = np.random.default_rng(12).random((30, 3))
    n0 = estimate_normals(p)
    with pytest.raises(ValueError, match=r"normals must have shape \(30, 3\) like points, got \(29, 3\)"):
        orient_normals(p, n0[:29])
    with pytest.raises(ValueError, match=r"given must have shape \(30, 3\) like points, got \(3, 3\)"):
        orient_normals(p, n0, given=n0[:3])
    with pytest.raises(ValueError, match=r"viewpoints must have shape \(30, 3\) like points, got \(1, 3\)"):
        orient_normals(p, n0, viewpoints=[[0.0, 0.0, 5.0]])
    with pytest.raises(ValueError, match=r"graph must have shape \(30, 30\) like points, got \(31, 31\)"):
        orient_normals(p, n0, graph=sp.csr_matrix((31, 31)))
    with pytest.raises(ValueError, match="normals must be finite"):
        orient_normals(p, np.full((30, 3), np.nan))
    with pytest.raises(TypeError, match="cloud must be a PointCloud, got ndarray"):
        oriented_normals(p)


# --------------------------------------------------------------------------- normals at sharp creases

def cube_surface(n, rng, noise=0.0):
    """Area-uniform points on the surface of [-1, 1]^3, noise along the normals in spacings:
    (points, true normals, spacing, distance to the nearest of the 12 edges)."""
    face = rng.integers(0, 6, n)
    axis, side = face // 2, np.where(face % 2, 1.0, -1.0)
    p = rng.uniform(-1, 1, (n, 3))
    p[np.arange(n), axis] = side
    nrm = np.zeros((n, 3))
    nrm[np.arange(n), axis] = side
    a = np.sort(np.abs(p), axis=1)
    spacing = np.sqrt(24.0 / n)
    return p + noise * spacing * rng.normal(size=(n, 1)) * nrm, nrm, spacing, np.hypot(1 - a[:, 1], 1 - a[:, 2])


@pytest.mark.parametrize("noise,pca_median,crease_median", [(0.0, 32.8, 0.1), (0.1, 32.3, 13.7)])
def test_crease_normals_keep_to_one_face_at_the_edges_of_a_cube(noise, pca_median, crease_median):
    """Within half a spacing of an edge the PCA normals average both faces (median 32.8 degrees
    off their own face, 32.3 with noise of 0.1 spacing); of the planes through each point along
    its neighbours' normals, its own face's has the most inliers (medians 0.1 and 13.7 degrees:
    with noise, a point within the noise of the edge is on either face). Away from the edges
    nothing changes."""
    rng = np.random.default_rng(0)
    p, truth, s, edge = cube_surface(20_000, rng, noise)
    g = k_sig_graph(p)
    pca = estimate_normals(p, g)
    sharp, changed = crease_normals(p, pca, g, max(2.0 * noise, 0.05) * s)
    near, far = edge < 0.5 * s, edge > 3 * s
    assert np.median(angles(pca, truth)[near]) > 0.8 * pca_median
    assert np.median(angles(sharp, truth)[near]) < max(1.0, 1.5 * crease_median)
    if noise == 0.0:
        assert np.percentile(angles(sharp, truth)[near], 90) < 5.0  # PCA: 69.9, crease normals: 2.5
    assert np.isin(changed, np.flatnonzero(far)).sum() <= 0.01 * far.sum()
    unchanged = np.setdiff1d(np.arange(len(p)), changed)
    assert np.array_equal(sharp[unchanged], pca[unchanged])


def test_crease_normals_leave_a_smooth_noisy_sphere_alone():
    """Noise of 0.3 spacing: about 2.5 % of the normals change, the ones the adaptive PCA took
    from a few noisy points (99th percentile error 45 -> 27 degrees); the median stays."""
    rng = np.random.default_rng(1)
    p, truth, s = sphere(20_000, rng)
    p = p + 0.3 * s * rng.normal(size=(len(p), 1)) * truth
    g = k_sig_graph(p)
    pca = estimate_normals(p, g)
    sharp, changed = crease_normals(p, pca, g, 2 * 0.3 * s)
    assert changed.size < 0.05 * len(p)
    assert np.median(angles(sharp, truth)) <= np.median(angles(pca, truth)) + 0.05
    assert np.percentile(angles(sharp, truth), 99) < np.percentile(angles(pca, truth), 99)


def test_crease_normals_of_tiny_or_flat_clouds():
    p = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    n = np.tile([0.0, 0, 1], (3, 1))
    out, changed = crease_normals(p, n, k_sig_graph(p), 0.1)
    assert np.array_equal(out, n) and changed.size == 0
    rng = np.random.default_rng(2)
    q = np.c_[rng.uniform(size=(500, 2)), np.zeros(500)]
    out, changed = crease_normals(q, np.tile([0.0, 0, 1], (500, 1)), k_sig_graph(q), 0.01)
    assert changed.size == 0  # one plane: no normal breaks


# --------------------------------------------------------------------------- the committed sample clouds

def _sample_names():
    return sorted(q.stem for q in SAMPLES.glob("*.json")) if SAMPLES.is_dir() else []


def _sample(name):
    from reconstruction.io import read_cloud
    from reconstruction.shapes import get_shape

    side = json.loads((SAMPLES / f"{name}.json").read_text())
    cloud = read_cloud(str(SAMPLES / side["files"]["ply"]))
    keep = np.ones(len(cloud), bool)
    keep[side.get("outlier_indices", [])] = False  # the pipeline removes outliers before the normals
    p = cloud.points[keep]
    if cloud.normals is not None:
        truth = cloud.normals[keep]
    else:
        truth = get_shape(side["shape"], **side["params"]).gradient(p)
        truth /= np.linalg.norm(truth, axis=1, keepdims=True)
    return side, p, truth


@pytest.mark.parametrize("name", _sample_names() or [pytest.param("none", marks=pytest.mark.skip)])
def test_sample_clouds_orientation_from_positions_only(name):
    """PCA normals kept to one face at sharp creases (`crease_normals`, as the reconstruction
    does), then oriented over the k-SIG. cube_minus_sphere: 95.4 % outward from the PCA normals
    alone (within about a spacing of its 37 degree rims they mix both faces; this was a known
    failure), 99.3 % now."""
    from reconstruction.bandwidth import noise_ratio

    _, p, truth = _sample(name)
    g = k_sig_graph(p)
    nn = np.median(cKDTree(p).query(p, k=2)[0][:, 1])
    normals, _ = crease_normals(p, estimate_normals(p, g), g, max(2 * noise_ratio(p), 0.1) * nn)
    out = orient_normals(p, normals, graph=g)
    assert agreement(out, truth) >= 0.99


def test_reconstruction_orients_the_faces_and_cavity_of_cube_minus_sphere_together():
    """The reconstruction's orientation (PCA over the pruned graph, then `orient_normals` over it
    plus the steep edges over sharp bends, `surface._with_bends`): the spherical cavity of
    cube_minus_sphere meets the faces at 37 degree rims, and without those edges it joined them
    the wrong way round (64 % of the normals outward; 95.4 % with them, 99.4 % with the normals
    kept to one face at the creases, `normals.crease_normals`)."""
    from reconstruction.surface import orient_surface_points

    _, p, truth = _sample("cube_minus_sphere")
    oriented = orient_surface_points(PointCloud(p))
    assert agreement(oriented.cloud.normals, truth[oriented.kept]) >= 0.99


def test_the_cavity_points_at_an_acute_rim_keep_their_own_face():
    """Near the tip of cube_minus_sphere's 37 degree rims the faces are closer than a spacing, and
    `surface._sheets` took them for the two parallel sheets of a thin wall: the cavity's points
    there got the cube face's line, overwriting the crease normal (`normals.crease_normals`)
    that had found their own face. Within 0.5-2 tau of the rims (tau 0.5 % of the diagonal),
    normals more than 25 degrees off their face: 86 of 1799 before, 67 with the crease normal
    kept where its plane's inliers face its way (`surface._own_face`)."""
    from reconstruction.shapes import cube_minus_sphere_creases
    from reconstruction.surface import orient_surface_points

    _, p, truth = _sample("cube_minus_sphere")
    oriented = orient_surface_points(PointCloud(p))
    q, t = p[oriented.kept], truth[oriented.kept]
    _, rims = cube_minus_sphere_creases(q)
    tau = 0.005 * np.linalg.norm(q.max(axis=0) - q.min(axis=0))
    near = (rims > 0.5 * tau) & (rims < 2 * tau)
    off = np.abs(np.einsum("ij,ij->i", oriented.cloud.normals, t)) < np.cos(np.radians(25))
    assert near.sum() > 1000
    assert np.count_nonzero(off & near) <= 75


@pytest.mark.skipif(not (SAMPLES / "linked_tori_scan4.json").is_file(), reason="no scan sample")
def test_sample_scan_orientation_from_its_viewpoints():
    side, p, truth = _sample("linked_tori_scan4")
    runs = side["sampler_params"]["points_per_view"]
    views = np.repeat(np.asarray(side["sampler_params"]["viewpoints"], float), runs, axis=0)
    assert views.shape == p.shape
    out = oriented_normals(PointCloud(p, viewpoints=views))
    assert agreement(out, truth) >= 0.99
