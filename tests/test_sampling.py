"""Tests of reconstruction.sampling: area-uniform triangles and meshes, Newton projection, samples on a Field."""
import numpy as np
import pytest
import trimesh
from numpy.testing import assert_allclose

from reconstruction.sampling import field_surface_samples, project_to_surface, sample_mesh, sample_triangles

from analytic_fields import Sphere


def _soup(seed, f=7):
    """A random triangle soup (F, 3, 3) with one zero-area face (index 3) and its face areas."""
    tri = np.random.default_rng(seed).normal(size=(f, 3, 3))
    tri[3, 2] = tri[3, 0] + 0.4 * (tri[3, 1] - tri[3, 0])  # collinear corners
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    return tri, area


# ------------------------------------------------------------------ triangles
def test_sample_triangles_is_the_inverse_cdf_draw_with_folded_barycentrics():
    tri, area = _soup(0)
    cum = np.cumsum(area)
    n = 5000
    pts, face = sample_triangles(tri, n, rng=np.random.default_rng(8), cumulative_area=cum)
    # The reference, written from the definition: the same two draws from the same seed; face f is the
    # number of cumulative areas <= u * total (no searchsorted); (u, v) folded when u + v > 1.
    g = np.random.default_rng(8)
    u = g.random(n) * cum[-1]
    want_face = (cum[None, :] <= u[:, None]).sum(axis=1)
    uv = g.random((n, 2))
    uv = np.where(uv.sum(axis=1, keepdims=True) > 1, 1 - uv, uv)
    corner = tri[want_face]
    want = (1 - uv[:, :1] - uv[:, 1:]) * corner[:, 0] + uv[:, :1] * corner[:, 1] + uv[:, 1:] * corner[:, 2]
    assert face.dtype == np.int64 and np.array_equal(face, want_face)
    assert_allclose(pts, want, rtol=0, atol=1e-12)
    assert not np.any(face == 3)  # a zero-area face is never drawn
    # Any scale of the cumulative areas draws the same faces.
    again, face2 = sample_triangles(tri, n, rng=np.random.default_rng(8), cumulative_area=cum * 8.0)
    assert np.array_equal(face2, face) and np.array_equal(again, pts)


def test_sample_triangles_face_frequencies_follow_the_areas():
    tri, area = _soup(1, f=5)
    n = 200_000
    _, face = sample_triangles(tri, n, rng=np.random.default_rng(2), cumulative_area=np.cumsum(area))
    p = area / area.sum()
    freq = np.bincount(face, minlength=tri.shape[0]) / n
    assert np.all(np.abs(freq - p) <= 5 * np.sqrt(p * (1 - p) / n) + 1e-12)


def test_sample_mesh_draws_what_generator_choice_drew():
    # sample_mesh used rng.choice(F, p=area / total) before sample_triangles existed: the same seed must
    # still give the same points bit for bit (benchmark and test figures depend on it).
    mesh = trimesh.creation.icosphere(2)
    mesh.vertices *= np.random.default_rng(0).uniform(0.5, 1.5, size=(len(mesh.vertices), 1))  # uneven areas
    v, f = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    cross = np.cross(b - a, c - a)
    double_area = np.linalg.norm(cross, axis=1)
    for seed in (0, 1, 2):
        g = np.random.default_rng(seed)
        face = g.choice(len(f), size=3000, p=double_area / double_area.sum())
        uv = g.random((3000, 2))
        fold = uv.sum(axis=1) > 1.0
        uv[fold] = 1.0 - uv[fold]
        want = a[face] + uv[:, :1] * (b[face] - a[face]) + uv[:, 1:] * (c[face] - a[face])
        s = sample_mesh(mesh, 3000, rng=seed)
        assert np.array_equal(s.points, want)
        assert np.array_equal(s.normals, cross[face] / double_area[face, None])


# ------------------------------------------------------------------ meshes
def test_sample_mesh_is_area_uniform_and_on_the_faces():
    # Two triangles of area 1.5 and 0.5 in the plane z = 2, normal +z.
    v = np.array([[0, 0, 2], [3, 0, 2], [0, 1, 2], [1, 1, 2], [0, 2, 2.0]])
    f = np.array([[0, 1, 2], [2, 3, 4]])
    n = 40_000
    s = sample_mesh(trimesh.Trimesh(v, f, process=False), n, rng=3)
    assert s.points.shape == (n, 3) and s.normals.shape == (n, 3)
    assert_allclose(s.points[:, 2], 2.0, atol=0)
    assert_allclose(s.normals, np.tile([0, 0, 1.0], (n, 1)), atol=1e-15)
    x, y = s.points[:, 0], s.points[:, 1]
    in_big = (y <= 1) & (x + 3 * y <= 3 + 1e-12)
    in_small = (y >= 1) & (x <= 2 - y + 1e-12) & (x <= y + 1e-12)
    assert np.all(in_big | in_small)
    frac = in_big.mean()
    assert abs(frac - 0.75) < 5 * np.sqrt(0.75 * 0.25 / n)
    # Uniform inside the big triangle: its centroid is the mean, within 5 sigma.
    pb = s.points[in_big, :2]
    assert_allclose(pb.mean(axis=0), [1.0, 1 / 3], atol=5 * pb.std(axis=0).max() / np.sqrt(pb.shape[0]))
    again = sample_mesh(trimesh.Trimesh(v, f, process=False), n, rng=3)
    assert np.array_equal(again.points, s.points)


# ------------------------------------------------------------------ fields
def test_project_to_surface_reaches_the_sphere_and_reports_failures():
    field = Sphere(2.0, center=(1, 0, 0), squared=True)
    p = np.array([[1.0, 0, 0], [4.0, 0, 0], [1.0, 0.5, 0.1], [-7.0, 3.0, 2.0]])
    proj = project_to_surface(field, p)
    assert proj.converged.tolist() == [False, True, True, True]  # the centre has a zero gradient
    assert_allclose(proj.points[0], p[0])
    r = np.linalg.norm(proj.points[1:] - field.c, axis=1)
    tol = 1e-9 * field.bounds.diagonal  # the documented default: |f| / |grad f| <= tol
    assert_allclose(r, 2.0, rtol=0, atol=tol)
    # Radial gradient: the foot is the closest point, on the ray from the centre.
    d = (p[1:] - field.c) / np.linalg.norm(p[1:] - field.c, axis=1, keepdims=True)
    assert_allclose(proj.points[1:], field.c + 2.0 * d, rtol=0, atol=tol)


def test_field_surface_samples_lie_on_the_surface_uniformly():
    field = Sphere(1.5, center=(0.5, -1.0, 2.0))
    n = 20_000
    s = field_surface_samples(field, n, resolution=32, rng=1)
    assert s.points.shape[0] == n
    q = s.points - field.c
    assert_allclose(np.linalg.norm(q, axis=1), 1.5, rtol=1e-9)
    assert_allclose(s.normals, q / 1.5, atol=1e-9)
    # Uniform on a sphere: mean 0 (sd r / sqrt(3 n)) and E[x_k^2] = r^2 / 3.
    assert np.all(np.abs(q.mean(axis=0)) < 5 * 1.5 / np.sqrt(3 * n))
    assert_allclose((q ** 2).mean(axis=0), 0.75, rtol=0.03)


# ------------------------------------------------------------------ errors
def test_sample_mesh_and_field_samples_reject_bad_counts():
    mesh = trimesh.creation.icosphere(1)
    with pytest.raises(ValueError, match="n_samples must be >= 1, got 0"):
        sample_mesh(mesh, 0)
    with pytest.raises(TypeError, match="n_samples must be an integer, got float"):
        sample_mesh(mesh, 10.0)
    with pytest.raises(TypeError, match="n_samples must be an integer, got bool"):
        sample_mesh(mesh, True)
    assert sample_mesh(mesh, np.int64(4)).points.shape == (4, 3)
    with pytest.raises(ValueError, match="mesh must have a positive surface area"):
        sample_mesh(trimesh.Trimesh(np.zeros((3, 3)), [[0, 1, 2]], process=False), 4)
    with pytest.raises(ValueError, match="resolution must be >= 1, got 0"):
        field_surface_samples(Sphere(), 10, resolution=0)
    with pytest.raises(ValueError, match="max_steps must be >= 1, got 0"):
        project_to_surface(Sphere(), np.zeros((1, 3)), max_steps=0)
