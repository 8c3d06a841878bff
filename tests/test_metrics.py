"""Tests of reconstruction.metrics and reconstruction.mesh_distance: brute force on small inputs, analytic spheres, errors."""
import json

import numpy as np
import pytest
import trimesh
from hypothesis import given, strategies as st
from hypothesis.extra.numpy import arrays
from numpy.testing import assert_allclose
from scipy.spatial.distance import cdist
from skimage.measure import marching_cubes

from reconstruction.cloud import PointCloud
from reconstruction.errors import EmptySurfaceError
from reconstruction.fields.base import AABB, Field
from reconstruction.mesh_distance import closest_point_on_triangles, point_mesh_distance
from reconstruction.metrics import chamfer_distance, evaluate, f_score, hausdorff_distance, normal_consistency
from reconstruction.sampling import field_surface_samples, project_to_surface

from analytic_fields import Sphere


class _Nothing(Field):
    bounds = AABB(np.full(3, -1.0), np.full(3, 1.0))

    def _value(self, p):
        return np.ones(p.shape[0])


def _sphere_mesh(h, r=1.0):
    """Marching-cubes mesh of the unit sphere on a grid of spacing h, wound counter-clockwise from outside."""
    ax = np.arange(-r - 2 * h, r + 2.5 * h, h)
    x = np.stack(np.meshgrid(ax, ax, ax, indexing="ij"), axis=-1)
    v, f, _, _ = marching_cubes(np.linalg.norm(x, axis=-1) - r, 0.0, spacing=(h, h, h))
    mesh = trimesh.Trimesh(v + ax[0], f, process=False)
    assert mesh.volume > 0  # outward winding, checked once here
    return mesh


@pytest.fixture(scope="module")
def sphere_mesh():
    h = 2.4 / 64
    return _sphere_mesh(h), h


# ------------------------------------------------------------------ exact distance to a mesh
def _brute_mesh_distance(mesh, p):
    """Distance from each point to every face with trimesh's own closest-point routine; the minimum."""
    from trimesh.triangles import closest_point

    tri = np.asarray(mesh.vertices)[np.asarray(mesh.faces)]
    q = np.repeat(p, len(tri), axis=0)
    cp = closest_point(np.tile(tri, (len(p), 1, 1)), q)
    return np.linalg.norm(cp - q, axis=1).reshape(len(p), len(tri)).min(axis=1)


def test_closest_point_on_triangles_matches_trimesh():
    from trimesh.triangles import closest_point

    g = np.random.default_rng(11)
    n = 3000
    a, b, c = g.normal(size=(3, n, 3))
    p = 2 * g.normal(size=(n, 3))
    b[:50] = a[:50]  # two coincident corners
    c[50:100] = a[50:100] + 0.3 * (b[50:100] - a[50:100])  # collinear: a segment
    got = closest_point_on_triangles(p, a, b, c)
    want = closest_point(np.stack([a, b, c], axis=1), p)
    assert_allclose(got, want, atol=1e-12)
    # The closest point of a triangle is no farther than each corner.
    d = np.linalg.norm(got - p, axis=1)
    assert np.all(d <= np.linalg.norm(np.stack([a, b, c]) - p, axis=2).min(axis=0) + 1e-12)


def test_point_mesh_distance_matches_brute_force():
    g = np.random.default_rng(12)
    bumpy = trimesh.creation.icosphere(3)
    bumpy.vertices += 0.02 * g.normal(size=bumpy.vertices.shape)
    mixed = trimesh.util.concatenate([bumpy, trimesh.creation.box((3.0, 3.0, 3.0))])  # 12 large faces
    for mesh in (bumpy, mixed):
        v = np.asarray(mesh.vertices)
        p = np.concatenate([0.6 * g.normal(size=(200, 3)), 5 * g.normal(size=(50, 3)),
                            v[:40] + 1e-3 * g.normal(size=(40, 3)), v[mesh.faces[:40]].mean(axis=1)])
        md = point_mesh_distance(p, mesh)
        want = _brute_mesh_distance(mesh, p)
        tri = v[mesh.faces]
        rho = np.linalg.norm(tri - tri.mean(axis=1, keepdims=True), axis=2).max()
        assert md.exact.mean() > 0.9
        assert_allclose(md.distance[md.exact], want[md.exact], rtol=0, atol=1e-12)
        # Not certified: an upper bound within the largest face radius.
        assert np.all(md.distance >= want - 1e-12) and np.all(md.distance <= want + rho)
        assert_allclose(np.linalg.norm(md.points - p, axis=1), md.distance, atol=1e-12)
        # The closest point lies on its face.
        on = _brute_mesh_distance(trimesh.Trimesh(v, mesh.faces, process=False), md.points)
        assert_allclose(on, 0.0, atol=1e-12)


def test_parallel_squares_are_exactly_their_gap_apart():
    sq = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0.0]])
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    lower = trimesh.Trimesh(sq, faces, process=False)
    upper = trimesh.Trimesh(sq + [0, 0, 0.1], faces, process=False)
    c = chamfer_distance(lower, upper, n_samples=2000)
    h = hausdorff_distance(lower, upper, n_samples=2000)
    assert_allclose([*c, *h], 0.1, rtol=1e-12)
    assert f_score(lower, upper, 0.1 + 1e-9, n_samples=2000) == (1.0, 1.0, 1.0)
    assert f_score(lower, upper, 0.1 - 1e-9, n_samples=2000) == (0.0, 0.0, 0.0)
    # Sample to sample the gap looks larger: sqrt(g^2 + s^2) with s the lateral offset to the nearest sample,
    # E[s^2] = 1 / (pi lambda) in a planar Poisson process, so the excess is about 1 / (2 pi lambda g).
    excess = chamfer_distance(lower, upper, n_samples=2000, exact=False).mean - 0.1
    assert_allclose(excess, 1 / (2 * np.pi * 2000 * 0.1), rtol=0.15)
    assert normal_consistency(lower, upper, n_samples=2000, oriented=True) == (1.0, 1.0, 1.0)


# ------------------------------------------------------------------ against brute force
def _clouds(seed, na=40, nb=55):
    g = np.random.default_rng(seed)
    return g.normal(size=(na, 3)), g.normal(size=(nb, 3)) + 0.3


@pytest.mark.parametrize("seed", [0, 1])
def test_chamfer_and_hausdorff_match_cdist(seed):
    a, b = _clouds(seed)
    d = cdist(a, b)
    c = chamfer_distance(a, b)
    assert_allclose([c.a_to_b, c.b_to_a], [d.min(1).mean(), d.min(0).mean()], rtol=1e-12)
    assert_allclose(c.mean, 0.5 * (d.min(1).mean() + d.min(0).mean()), rtol=1e-12)
    c2 = chamfer_distance(a, b, squared=True)
    assert_allclose([c2.a_to_b, c2.b_to_a], [(d.min(1) ** 2).mean(), (d.min(0) ** 2).mean()], rtol=1e-12)
    h = hausdorff_distance(PointCloud(a), b)
    ab, ba = d.min(1).max(), d.min(0).max()
    assert_allclose([h.a_to_b, h.b_to_a, h.distance], [ab, ba, max(ab, ba)], rtol=1e-12)


@pytest.mark.parametrize("tau", [0.1, 0.4, 1.0])
def test_f_score_matches_cdist(tau):
    a, b = _clouds(2)
    d = cdist(a, b)
    p, r = (d.min(1) <= tau).mean(), (d.min(0) <= tau).mean()
    fs = f_score(a, b, tau)
    assert_allclose([fs.precision, fs.recall], [p, r], rtol=1e-12)
    assert_allclose(fs.f, 2 * p * r / (p + r) if p + r else 0.0, rtol=1e-12)


def test_normal_consistency_matches_cdist_and_sees_flips():
    g = np.random.default_rng(5)
    a, b = _clouds(5)
    na = g.normal(size=a.shape)
    na /= np.linalg.norm(na, axis=1, keepdims=True)
    nb = g.normal(size=b.shape)
    nb /= np.linalg.norm(nb, axis=1, keepdims=True)
    d = cdist(a, b)
    ab = np.abs(np.sum(na * nb[d.argmin(1)], axis=1)).mean()
    ba = np.abs(np.sum(nb * na[d.argmin(0)], axis=1)).mean()
    nc = normal_consistency(PointCloud(a, na), PointCloud(b, nb))
    assert_allclose([nc.a_to_b, nc.b_to_a, nc.mean], [ab, ba, 0.5 * (ab + ba)], rtol=1e-12)
    same = normal_consistency(PointCloud(a, na), PointCloud(a, -na))
    assert_allclose(same, (1.0, 1.0, 1.0), rtol=1e-12)
    flipped = normal_consistency(PointCloud(a, na), PointCloud(a, -na), oriented=True)
    assert_allclose(flipped, (-1.0, -1.0, -1.0), rtol=1e-12)


# ------------------------------------------------------------------ invariants
def test_hausdorff_of_a_translated_copy_is_the_translation():
    a = np.random.default_rng(7).random((300, 3))
    t = np.array([0.02, -0.05, 0.01])
    h = hausdorff_distance(a, a + t)
    assert_allclose([h.distance, h.a_to_b, h.b_to_a], np.linalg.norm(t), rtol=1e-12)


def test_hausdorff_of_a_translated_sphere_field(sphere_mesh):
    mesh, h = sphere_mesh
    t = 0.3
    hd = hausdorff_distance(mesh, Sphere(1.0, center=(t, 0, 0)), n_samples=20_000, field_resolution=48)
    # Exact distances both ways (foot on the sphere, point-triangle to the mesh): off by the chord error only.
    assert abs(hd.a_to_b - t) < h * h
    assert abs(hd.b_to_a - t) < h * h
    # Sample to sample, B -> A reaches the nearest mesh sample: up to one sample spacing more.
    hs = hausdorff_distance(mesh, Sphere(1.0, center=(t, 0, 0)), n_samples=20_000, field_resolution=48,
                            exact=False)
    for d in (hs.a_to_b, hs.b_to_a):
        assert t - h * h < d < t + np.sqrt(4 * np.pi / 20_000)


@given(arrays(np.float64, st.tuples(st.integers(1, 12), st.just(3)), elements=st.floats(-10, 10)),
       arrays(np.float64, st.tuples(st.integers(1, 12), st.just(3)), elements=st.floats(-10, 10)))
def test_cloud_metrics_of_any_clouds_equal_brute_force_and_are_symmetric(a, b):
    # The reference: every pairwise distance by numpy broadcasting (no KD-tree), then min / mean / max.
    d = np.sqrt(((a[:, None, :] - b[None, :, :]) ** 2).sum(axis=2))
    ab_min, ba_min = d.min(axis=1), d.min(axis=0)
    tol = dict(rtol=1e-12, atol=1e-12)
    c = chamfer_distance(a, b)
    assert_allclose([c.a_to_b, c.b_to_a], [ab_min.mean(), ba_min.mean()], **tol)
    assert_allclose(c.mean, 0.5 * (ab_min.mean() + ba_min.mean()), **tol)
    c2 = chamfer_distance(a, b, squared=True)
    assert_allclose([c2.a_to_b, c2.b_to_a], [(ab_min ** 2).mean(), (ba_min ** 2).mean()], **tol)
    h = hausdorff_distance(a, b)
    assert_allclose([h.a_to_b, h.b_to_a, h.distance], [ab_min.max(), ba_min.max(), max(ab_min.max(), ba_min.max())],
                    **tol)
    # Swapping the arguments swaps the directed figures exactly.
    ba = chamfer_distance(b, a)
    assert (c.a_to_b, c.b_to_a) == (ba.b_to_a, ba.a_to_b)
    assert ba.mean == c.mean


def test_f_score_is_one_for_identical_clouds_and_drops_by_the_moved_fraction():
    g = np.arange(10.0)
    grid = np.stack(np.meshgrid(g, g, g[:4], indexing="ij"), axis=-1).reshape(-1, 3)  # 400 points, spacing 1
    assert f_score(grid, grid, 0.1) == (1.0, 1.0, 1.0)
    moved = grid.copy()
    k = 60
    pick = np.random.default_rng(0).choice(grid.shape[0], k, replace=False)
    moved[pick] += 1000.0
    fs = f_score(moved, grid, 0.1)
    # Spacing 1 >> tau: a moved point matches nothing and leaves its partner unmatched.
    q = 1 - k / grid.shape[0]
    assert_allclose(fs, (q, q, q), rtol=1e-12)


# ------------------------------------------------------------------ analytic sphere
def test_marching_cubes_sphere_against_the_analytic_field(sphere_mesh):
    mesh, h = sphere_mesh
    n = 20_000
    r = evaluate(mesh, Sphere(), n_samples=n, field_resolution=48)
    # Chords of MC triangles (enclosing radius <= h) sag <= h^2 / 2, vertices are off by <= h^2 / 8.
    for key in ("hausdorff_a_to_b", "hausdorff_b_to_a", "chamfer_a_to_b", "chamfer_b_to_a"):
        assert r[key] <= 0.625 * h * h, key
    # The gap is the chord sag both ways: the two means agree to Monte Carlo accuracy.
    assert_allclose(r["chamfer_a_to_b"], r["chamfer_b_to_a"], rtol=0.05)
    assert r["f_score"] == 1.0
    assert r["normal_consistency"] > 0.999
    assert_allclose(r["diagonal"], 2 * np.sqrt(3), rtol=0.01)
    nc = normal_consistency(mesh, Sphere(), n_samples=n, oriented=True, field_resolution=48)
    assert nc.mean > 0.999  # outward mesh against outward field normals


def test_sample_to_sample_distance_follows_the_poisson_law(sphere_mesh):
    mesh, h = sphere_mesh
    n = 20_000
    c = chamfer_distance(mesh, Sphere(), n_samples=n, field_resolution=48, exact=False)
    # From the exact surface to the nearest of n area-uniform mesh samples: the planar Poisson law
    # 1 / (2 sqrt(lambda)), lambda = n / area (the gap between mesh and sphere, < h^2, is negligible).
    assert_allclose(c.b_to_a, 1 / (2 * np.sqrt(n / mesh.area)), rtol=0.03)
    # The other way the same law with the density of the field's samples.
    assert_allclose(c.a_to_b, 1 / (2 * np.sqrt(n / (4 * np.pi))), rtol=0.03)

def test_quadrics_sphere_field_if_available(sphere_mesh):
    quadrics = pytest.importorskip("reconstruction.fields.quadrics")
    mesh, h = sphere_mesh
    r = evaluate(mesh, quadrics.sphere(1.0), n_samples=20_000, field_resolution=48)
    assert r["hausdorff"] <= 0.625 * h * h
    assert r["normal_consistency"] > 0.999


@pytest.mark.parametrize("squared", [False, True])
def test_cloud_off_the_sphere_has_the_exact_distance(squared):
    g = np.random.default_rng(4)
    d = g.normal(size=(500, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    a = 1.1 * d
    field = Sphere(squared=squared)
    c = chamfer_distance(a, field, n_samples=5000, field_resolution=32)
    h = hausdorff_distance(a, field, n_samples=5000, field_resolution=32)
    assert_allclose([c.a_to_b, h.a_to_b], [0.1, 0.1], rtol=1e-9)


def test_evaluate_keys_default_tau_and_json():
    g = np.random.default_rng(9)
    a, b = g.random((200, 3)), g.random((300, 3))
    r = evaluate(a, b)
    diag = np.linalg.norm(b.max(0) - b.min(0))
    assert_allclose(r["tau"], 0.005 * diag, rtol=1e-12)
    assert r["normal_consistency"] is None
    fs = f_score(a, b, r["tau"])
    assert (r["f_score"], r["precision"], r["recall"]) == tuple(fs)
    assert r["chamfer"] == chamfer_distance(a, b).mean
    assert r["hausdorff"] == hausdorff_distance(a, b).distance
    assert (r["n_samples_a"], r["n_samples_b"]) == (200, 300)
    assert json.loads(json.dumps(r)) == r
    assert evaluate(a, b, tau=0.2)["tau"] == 0.2


# ------------------------------------------------------------------ errors
def test_errors():
    a = np.zeros((4, 3))
    a[1:, 0] = 1.0
    with pytest.raises(TypeError, match="a must be a mesh or a point cloud, got a Field"):
        chamfer_distance(Sphere(), a)
    with pytest.raises(TypeError, match="b must be a mesh, a point cloud or a Field, got str"):
        chamfer_distance(a, "sphere")
    with pytest.raises(ValueError, match=r"a must have shape \(N, 3\), got \(5, 2\)"):
        chamfer_distance(np.zeros((5, 2)), a)
    with pytest.raises(ValueError, match="b must hold at least one point, got an empty cloud"):
        hausdorff_distance(a, np.empty((0, 3)))
    with pytest.raises(ValueError, match="a must be a mesh with at least one face, got an empty mesh"):
        chamfer_distance(trimesh.Trimesh(), a)
    with pytest.raises(ValueError, match="mesh must have a positive surface area"):
        chamfer_distance(trimesh.Trimesh(a, [[0, 0, 0]], process=False), a)
    with pytest.raises(ValueError, match=r"a.faces must index 4 vertices, got indices in \[0, 7\]"):
        chamfer_distance(trimesh.Trimesh(a, [[0, 1, 7]], process=False, validate=False), a)
    with pytest.raises(ValueError, match="tau must be finite and > 0, got 0"):
        f_score(a, a, 0)
    with pytest.raises(ValueError, match="tau must be finite and > 0, got -1"):
        evaluate(a, a, tau=-1)
    with pytest.raises(ValueError, match="n_samples must be >= 1, got 0"):
        chamfer_distance(a, a, n_samples=0)
    with pytest.raises(TypeError, match="n_samples must be an integer, got float"):
        chamfer_distance(a, a, n_samples=1.5)
    with pytest.raises(ValueError, match="a has no normals"):
        normal_consistency(a, PointCloud(a, np.tile([0, 0, 1.0], (4, 1))))
    with pytest.raises(ValueError, match="b has no normals"):
        normal_consistency(PointCloud(a, np.tile([0, 0, 1.0], (4, 1))), a)
    with pytest.raises(ValueError, match="truth has a zero bounding-box diagonal; pass tau explicitly"):
        evaluate(a, np.ones((3, 3)))
    with pytest.raises(EmptySurfaceError, match="field has no zero crossing inside its bounds"):
        chamfer_distance(a, _Nothing(), field_resolution=8)
    unbounded = Sphere()
    unbounded.bounds = AABB(np.full(3, -np.inf), np.full(3, np.inf))
    with pytest.raises(ValueError, match="field.bounds must be a finite box"):
        chamfer_distance(a, unbounded)
    with pytest.raises(TypeError, match="field must be a Field, got ndarray"):
        field_surface_samples(a, 10)
    with pytest.raises(ValueError, match="max_steps must be >= 1, got 0"):
        project_to_surface(Sphere(), a, max_steps=0)


# ------------------------------------------------------------------ recon evaluate
def _cli(argv, capsys):
    from reconstruction.cli import main

    code = main(argv)
    out, err = capsys.readouterr()
    return code, out, err


def test_cli_evaluate_mesh_against_mesh_file(tmp_path, capsys):
    test = _sphere_mesh(0.2)
    ref = _sphere_mesh(0.1)
    test.export(tmp_path / "test.ply")
    ref.export(tmp_path / "ref.ply")
    code, out, _ = _cli(["evaluate", str(tmp_path / "test.ply"), "--truth", str(tmp_path / "ref.ply"),
                         "--samples", "3000", "--seed", "2", "--json"], capsys)
    assert code == 0
    r = json.loads(out)
    want = evaluate(trimesh.load(tmp_path / "test.ply", process=False),
                    trimesh.load(tmp_path / "ref.ply", process=False), n_samples=3000, rng=2)
    for k, v in want.items():
        assert r[k] == pytest.approx(v, rel=1e-12), k
    code, out, _ = _cli(["evaluate", str(tmp_path / "test.ply"), "--truth", str(tmp_path / "ref.ply"),
                         "--samples", "3000", "--tau", "0.05"], capsys)
    assert code == 0
    assert "chamfer (L1)" in out and "f-score @ 0.05" in out and "normal consistency  0.99" in out


def test_cli_evaluate_shape_name_and_sidecar(tmp_path, capsys):
    shapes = pytest.importorskip("reconstruction.shapes")
    name = "sphere"
    field = shapes.get_shape(name)
    field = getattr(field, "field", field)
    s = field_surface_samples(field, 2000, resolution=32, rng=0)
    np.savetxt(tmp_path / "c.xyz", s.points)
    code, out, _ = _cli(["evaluate", str(tmp_path / "c.xyz"), "--truth", name, "--samples", "4000", "--json"],
                        capsys)
    assert code == 0, out
    assert json.loads(out)["chamfer_a_to_b"] < 1e-6  # the cloud lies on the exact surface
    (tmp_path / "c.json").write_text(json.dumps({"shape": name, "params": {}}))
    code, out, _ = _cli(["evaluate", str(tmp_path / "c.xyz"), "--truth", str(tmp_path / "c.json"),
                         "--samples", "4000", "--json"], capsys)
    assert code == 0 and json.loads(out)["chamfer_a_to_b"] < 1e-6
    code, _, err = _cli(["evaluate", str(tmp_path / "c.xyz"), "--truth", "no_such_shape"], capsys)
    assert code == 2 and "unknown shape 'no_such_shape'" in err


def test_cli_evaluate_errors(tmp_path, capsys):
    mesh = tmp_path / "m.ply"
    _sphere_mesh(0.25).export(mesh)
    code, _, err = _cli(["evaluate", str(tmp_path / "none.ply"), "--truth", str(mesh)], capsys)
    assert code == 2 and "no such file" in err
    code, _, err = _cli(["evaluate", str(mesh), "--truth", str(tmp_path / "missing.ply")], capsys)
    assert code == 2 and "--truth" in err and "no such file" in err
    (tmp_path / "bad.json").write_text("[1, 2]")
    code, _, err = _cli(["evaluate", str(mesh), "--truth", str(tmp_path / "bad.json")], capsys)
    assert code == 2 and "a truth sidecar must be an object with a 'shape' key" in err
    code, _, err = _cli(["evaluate", str(mesh), "--truth", str(mesh), "--tau", "-1"], capsys)
    assert code == 2 and "tau must be finite and > 0" in err
