"""Instances: a unit sphere under affine maps against the analytic ellipsoid, rays and normals, errors."""
import numpy as np
import pytest
from numpy.testing import assert_allclose, assert_array_equal

from reconstruction.fields import Instance, Metaballs, Union, ellipsoid, rotate, scale, sphere, translate
from reconstruction.fields.base import central_gradient

AXES = np.array([2.0, 0.5, 1.2])


def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _pinhole(eye, look_at, n=24, fov=0.9):
    """n x n rays of a pinhole camera at `eye` looking at `look_at` (up +z unless that is the view)."""
    eye, look_at = np.asarray(eye, float), np.asarray(look_at, float)
    fwd = _unit(look_at - eye)
    up = np.array([0.0, 0.0, 1.0]) if abs(fwd[2]) < 0.9 else np.array([0.0, 1.0, 0.0])
    right = _unit(np.cross(fwd, up))
    up = np.cross(right, fwd)
    u = np.tan(fov / 2) * np.linspace(-1, 1, n)
    uu, vv = np.meshgrid(u, u)
    d = fwd + uu.reshape(-1, 1) * right + vv.reshape(-1, 1) * up
    return np.tile(eye, (n * n, 1)), _unit(d)


def _ellipsoid_hits(o, d, R, c, axes):
    """First hit and normal of (x - c)^T Q (x - c) = 1 with Q = R diag(1 / axes^2) R^T, in world space."""
    Q = R @ np.diag(1.0 / axes**2) @ R.T
    oc = o - c
    a = np.einsum("ni,ij,nj->n", d, Q, d)
    b = np.einsum("ni,ij,nj->n", oc, Q, d)
    cc = np.einsum("ni,ij,nj->n", oc, Q, oc) - 1.0
    disc = b * b - a * cc
    with np.errstate(invalid="ignore"):
        t0 = (-b - np.sqrt(disc)) / a
        t1 = (-b + np.sqrt(disc)) / a
    t = np.where(disc > 0, np.where(t0 > 0, t0, np.where(t1 > 0, t1, np.inf)), np.inf)
    x = o + np.where(np.isfinite(t), t, 0.0)[:, None] * d
    n = _unit((x - c) @ Q)
    return t, t0, t1, n, disc / a**2


def test_nonuniform_scale_matches_the_analytic_ellipsoid():
    inst = Instance(sphere(1.0), scale(AXES))
    o, d = _pinhole([0.3, -6.0, 1.0], [0.0, 0.0, 0.0])
    t, _, _, n, disc = _ellipsoid_hits(o, d, np.eye(3), np.zeros(3), AXES)
    clear = np.abs(disc) > 1e-6  # leave out grazing rays, where a hit is a matter of rounding
    h = inst.intersect(o, d)
    assert (np.isfinite(t) & clear).sum() > 100 and (~np.isfinite(t) & clear).sum() > 50
    assert_array_equal(np.isfinite(h.t[clear]), np.isfinite(t[clear]))
    hit = np.isfinite(t) & clear
    assert_allclose(h.t[hit], t[hit], rtol=1e-12, atol=1e-12)
    assert_allclose(h.normal[hit], n[hit], atol=1e-12)
    assert np.isnan(h.normal[~np.isfinite(h.t)]).all()
    q = ellipsoid(AXES).intersect(o, d)  # the same surface as a quadric
    assert_allclose(h.t[hit], q.t[hit], rtol=1e-12, atol=1e-12)
    assert_allclose(h.normal[hit], q.normal[hit], atol=1e-12)
    assert_allclose(inst.bounds.lo, -AXES)
    assert_allclose(inst.bounds.hi, AXES)


def test_rotation_and_translation_match_the_analytic_ellipsoid():
    R4 = rotate([1.0, 2.0, -0.5], 0.7)
    offset = np.array([0.4, -0.3, 1.1])
    M = translate(offset) @ R4 @ scale(AXES)
    inst = Instance(sphere(1.0), M)
    o, d = _pinhole([5.0, 3.0, 4.0], offset, fov=0.6)
    t, t0, t1, n, disc = _ellipsoid_hits(o, d, R4[:3, :3], offset, AXES)
    clear = np.abs(disc) > 1e-6
    h = inst.intersect(o, d)
    assert (np.isfinite(t) & clear).sum() > 100
    assert_array_equal(np.isfinite(h.t[clear]), np.isfinite(t[clear]))
    hit = np.isfinite(t) & clear
    assert_allclose(h.t[hit], t[hit], rtol=1e-12, atol=1e-11)
    assert_allclose(h.normal[hit], n[hit], atol=1e-11)
    iv = inst.intervals(o, d)
    assert_allclose(iv.start[hit, 0], t0[hit], rtol=1e-12, atol=1e-11)
    assert_allclose(iv.end[hit, 0], t1[hit], rtol=1e-12, atol=1e-11)
    assert np.isposinf(iv.start[~np.isfinite(t) & clear]).all()
    # Bounds hold the surface: the hit points lie inside the box.
    x = o[hit] + h.t[hit, None] * d[hit]
    assert np.all((x >= inst.bounds.lo - 1e-12) & (x <= inst.bounds.hi + 1e-12))


def test_value_sign_and_gradient_through_the_inverse():
    M = translate([1.0, 0.0, -0.5]) @ rotate([0, 0, 1], 0.3) @ scale(AXES)
    inst = Instance(sphere(1.0), M)
    rng = np.random.default_rng(0)
    p = rng.uniform(-3, 3, (300, 3))
    Mi = np.linalg.inv(M)
    q = p @ Mi[:3, :3].T + Mi[:3, 3]
    assert_allclose(inst.value(p), np.einsum("ij,ij->i", q, q) - 1.0, rtol=1e-12, atol=1e-12)
    assert_allclose(inst.gradient(p), (Mi[:3, :3].T @ (2.0 * q).T).T, rtol=1e-12, atol=1e-12)
    assert_allclose(inst.gradient(p), central_gradient(inst, p, eps=1e-6), atol=1e-6)
    assert inst.value(np.empty((0, 3))).shape == (0,)


def test_t_range_and_start_inside():
    inst = Instance(sphere(1.0), translate([0, 0, 2]) @ scale([1.0, 1.0, 2.0]))
    o, d = np.array([[0.0, 0.0, -3.0]]), np.array([[0.0, 0.0, 2.0]])  # un-normalised on purpose
    assert_allclose(inst.intersect(o, d).t, [3.0], atol=1e-12)
    # t_min past the entry: the exit at z = 4; the normal points out (+z).
    h = inst.intersect(o, d, t_min=4.0)
    assert_allclose(h.t, [7.0], atol=1e-12)
    assert_allclose(h.normal, [[0, 0, 1]], atol=1e-12)
    assert np.isposinf(inst.intersect(o, d, t_max=2.5).t).all()
    assert np.isnan(inst.intersect(o, d, t_max=2.5).normal).all()
    # From inside the solid the first boundary is the exit.
    assert_allclose(inst.intersect(np.array([[0.0, 0.0, 2.0]]), d).t, [2.0], atol=1e-12)
    iv = inst.intervals(o, d, t_min=4.0, t_max=6.0)
    assert_allclose((iv.start[0, 0], iv.end[0, 0]), (4.0, 6.0), atol=1e-12)
    iv = inst.intervals(o, d, t_max=2.0)
    assert np.isposinf(iv.start).all()


def test_rigid_instance_of_a_generic_field_equals_the_moved_field():
    centers = np.array([[0.0, 0.0, 0.0], [0.9, 0.2, 0.0], [0.0, 0.0, 0.8]])
    blob = Metaballs(centers, [1.0, 0.8, -0.3], 0.2, potential="soft", radius=1.1, sharpness=3.0)
    M = translate([0.5, -1.0, 0.3]) @ rotate([0.2, 1.0, 0.4], 1.1)
    moved = Metaballs(centers @ M[:3, :3].T + M[:3, 3], [1.0, 0.8, -0.3], 0.2, potential="soft",
                      radius=1.1, sharpness=3.0)
    inst = Instance(blob, M)
    rng = np.random.default_rng(3)
    p = rng.uniform(-2, 2, (200, 3))
    assert_allclose(inst.value(p), moved.value(p), atol=1e-12)
    assert_allclose(inst.gradient(p), moved.gradient(p), atol=1e-12)
    o, d = _pinhole([4.0, 3.0, 2.0], M[:3, 3], n=12, fov=0.5)
    a, b = inst.intersect(o, d), moved.intersect(o, d)
    assert np.isfinite(b.t).sum() > 30
    assert_array_equal(np.isfinite(a.t), np.isfinite(b.t))
    fin = np.isfinite(b.t)
    assert_allclose(a.t[fin], b.t[fin], atol=1e-6)
    assert_allclose(a.normal[fin], b.normal[fin], atol=1e-5)


def test_instances_compose_and_work_in_csg():
    unit = sphere(1.0)
    twice = Instance(Instance(unit, scale(2.0)), translate([3.0, 0, 0]))
    direct = Instance(unit, translate([3.0, 0, 0]) @ scale(2.0))
    p = np.random.default_rng(4).uniform(-2, 6, (100, 3))
    assert_allclose(twice.value(p), direct.value(p), atol=1e-12)
    both = Union(Instance(unit, translate([-2.0, 0, 0])), Instance(unit, translate([2.0, 0, 0])))
    iv = both.intervals(np.array([[-5.0, 0, 0]]), np.array([[1.0, 0, 0]]))
    assert_allclose(iv.start, [[2.0, 6.0]], atol=1e-12)
    assert_allclose(iv.end, [[4.0, 8.0]], atol=1e-12)


def test_matrix_helpers():
    assert_array_equal(translate([1, 2, 3])[:3, 3], [1, 2, 3])
    assert_array_equal(np.diag(scale([1, 2, 3])), [1, 2, 3, 1])
    assert_array_equal(np.diag(scale(2)), [2, 2, 2, 1])
    R = rotate([0, 0, 1], np.pi / 2)
    assert_allclose(R[:3, :3] @ [1, 0, 0], [0, 1, 0], atol=1e-15)
    R = rotate([1, 1, 1], 0.8)[:3, :3]
    assert_allclose(R @ R.T, np.eye(3), atol=1e-15)
    assert np.linalg.det(R) == pytest.approx(1.0)
    assert_allclose(R @ np.ones(3), np.ones(3), atol=1e-15)


def test_bad_arguments():
    s = sphere(1.0)
    with pytest.raises(ValueError, match=r"M must have shape \(4, 4\), got \(3, 3\)"):
        Instance(s, np.eye(3))
    with pytest.raises(ValueError, match="M must be finite"):
        Instance(s, np.full((4, 4), np.nan))
    bad = np.eye(4)
    bad[3, 0] = 0.5
    with pytest.raises(ValueError, match=r"M must be affine with last row \(0, 0, 0, 1\)"):
        Instance(s, bad)
    with pytest.raises(ValueError, match="M must be invertible"):
        Instance(s, np.diag([1.0, 0.0, 1.0, 1.0]))
    with pytest.raises(ValueError, match="M must be invertible"):
        Instance(s, np.diag([1.0, 1e-14, 1.0, 1.0]))
    with pytest.raises(TypeError, match="M must be a 4x4 array of numbers"):
        Instance(s, "eye")
    with pytest.raises(TypeError, match="field must be a Field, got int"):
        Instance(3, np.eye(4))
    with pytest.raises(ValueError, match="offset must have shape"):
        translate([1, 2])
    with pytest.raises(ValueError, match="factors must be finite and non-zero"):
        scale([1, 0, 1])
    with pytest.raises(ValueError, match="factors must be finite and non-zero"):
        scale(0.0)
    with pytest.raises(ValueError, match="axis must be non-zero"):
        rotate([0, 0, 0], 1.0)
    with pytest.raises(ValueError, match="angle must be a finite number"):
        rotate([0, 0, 1], np.inf)
