"""Quadrics: values, the lecture's ray cases (miss, tangent, two roots, inside, linear), clipping, intervals."""
import numpy as np
import pytest
from numpy.testing import assert_allclose

from reconstruction.fields import Quadric, cone, cylinder, ellipsoid, hyperboloid, paraboloid, sphere
from reconstruction.fields.base import AABB, generic_intersect
from reconstruction.fields.quadrics import slab_window

Z = np.array([[0.0, 0.0, 1.0]])


def _ray(o, d):
    return np.array([o], dtype=float), np.array([d], dtype=float)


# ---------------------------------------------------------------- values and construction

def test_sphere_value_and_gradient_are_the_quadratic_form():
    s = sphere(2.0, center=(1.0, 0.0, 0.0))
    p = np.array([[1.0, 0.0, 0.0], [3.0, 0.0, 0.0], [1.0, 3.0, 0.0]])
    assert_allclose(s.value(p), [-4.0, 0.0, 5.0], atol=1e-12)
    assert_allclose(s.gradient(p), [[0, 0, 0], [4, 0, 0], [0, 6, 0]], atol=1e-12)
    assert_allclose(s.normal(p[1:2]), [[1, 0, 0]], atol=1e-12)


def test_bounded_quadric_gets_its_tight_box():
    e = ellipsoid((1.0, 2.0, 3.0), center=(1.0, -1.0, 0.5))
    assert_allclose(e.bounds.lo, [0.0, -3.0, -2.5], atol=1e-12)
    assert_allclose(e.bounds.hi, [2.0, 1.0, 3.5], atol=1e-12)
    # A rotated ellipsoid: the box of x^2/4 + y^2 rotated by 45 degrees about z has half-width sqrt((4+1)/2).
    c, s = np.cos(np.pi / 4), np.sin(np.pi / 4)
    Rm = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    A = Rm @ np.diag([0.25, 1.0, 1.0]) @ Rm.T
    Q = np.zeros((4, 4))
    Q[:3, :3], Q[3, 3] = A, -1.0
    assert_allclose(Quadric(Q).bounds.hi, [np.sqrt(2.5), np.sqrt(2.5), 1.0], atol=1e-12)


def test_explicit_bounds_accept_a_pair():
    q = cylinder(0.5, bounds=((-1, -1, -2), (1, 1, 2)))
    assert_allclose(q.bounds.lo, [-1, -1, -2])
    assert_allclose(q.bounds.hi, [1, 1, 2])
    assert_allclose(cylinder(0.5).bounds.hi, [0.5, 0.5, 1.0])


def test_unbounded_quadric_needs_bounds():
    with pytest.raises(ValueError, match="bounds must be given"):
        Quadric(np.diag([1.0, 1.0, 0.0, -1.0]))


@pytest.mark.parametrize(
    "Q, match",
    [
        (np.eye(3), r"Q must have shape \(4, 4\)"),
        (np.diag([1.0, 1.0, 1.0, np.nan]), "Q must be finite"),
        (np.diag([1.0, 1.0, 1.0, -1.0]) + np.triu(np.ones((4, 4)), 1), "Q must be symmetric"),
        (np.diag([0.0, 0.0, 0.0, -1.0]), "Q must have a non-zero"),
        ("abc", "Q must be"),
    ],
)
def test_bad_Q_raises(Q, match):
    with pytest.raises(ValueError, match=match):
        Quadric(Q, bounds=AABB(-np.ones(3), np.ones(3)))


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda: sphere(0.0), "radius must be finite and > 0"),
        (lambda: sphere(-1.0), "radius must be finite and > 0"),
        (lambda: sphere(1.0, center=(0, 0)), r"center must have shape \(3,\)"),
        (lambda: ellipsoid((1.0, 0.0, 1.0)), "semi_axes must be > 0"),
        (lambda: ellipsoid((1.0, -2.0, 1.0)), "semi_axes must be > 0"),
        (lambda: cylinder(-0.5), "radius must be finite and > 0"),
        (lambda: cone(0.0), "slope must be finite and > 0"),
        (lambda: hyperboloid(sheets=3), r"sheets must be one of \[1, 2\], got 3"),
        (lambda: paraboloid(bounds=((0, 0, 0), (1, -1, 1))), "bounds must have lo < hi"),
        (lambda: cylinder(1.0, bounds=(0, 1)), r"bounds.lo must have shape \(3,\)"),
        (lambda: cylinder(1.0, bounds=5), "bounds must be an AABB or a pair"),
    ],
)
def test_bad_arguments_raise_naming_them(make, match):
    with pytest.raises(ValueError, match=match):
        make()


# ---------------------------------------------------------------- the lecture's ray cases

def test_unit_sphere_hit_from_outside_and_from_the_centre():
    s = sphere()
    h = s.intersect(np.array([[0.0, 0.0, -5.0], [0.0, 0.0, 0.0]]), np.repeat(Z, 2, axis=0))
    assert_allclose(h.t, [4.0, 1.0], rtol=1e-14)
    assert_allclose(h.normal, [[0, 0, -1], [0, 0, 1]], atol=1e-14)


def test_sphere_miss_tangent_behind():
    s = sphere()
    o = np.array([[2.0, 0.0, -5.0], [1.0, 0.0, -5.0], [0.0, 0.0, 5.0]])
    h = s.intersect(o, np.repeat(Z, 3, axis=0))
    assert h.t[0] == np.inf and np.isnan(h.normal[0]).all()  # no real root
    assert_allclose(h.t[1], 5.0, rtol=1e-14)  # tangent: one (double) root
    assert_allclose(h.normal[1], [1.0, 0.0, 0.0], atol=1e-14)
    assert h.t[2] == np.inf  # both roots behind the origin


def test_sphere_t_min_and_t_max():
    s = sphere()
    o, d = _ray((0.0, 0.0, -5.0), (0.0, 0.0, 1.0))
    assert_allclose(s.intersect(o, d, t_min=4.5).t, [6.0])  # first root below t_min: the larger one
    assert_allclose(s.intersect(o, d, t_max=4.0).t, [4.0])  # t_max is inclusive
    assert s.intersect(o, d, t_max=3.9).t[0] == np.inf
    assert s.intersect(o, d, t_min=6.0).t[0] == np.inf  # t_min is exclusive


def test_ray_direction_is_normalised():
    h = sphere().intersect([[0.0, 0.0, -5.0]], [[0.0, 0.0, 10.0]])
    assert_allclose(h.t, [4.0])


def test_cylinder_side_hit_and_clip_box():
    c = cylinder(1.0)  # box [-1, 1]^2 x [-1, 1]
    o = np.array([[-5.0, 0.0, 0.0], [-5.0, 0.0, 2.0], [-5.0, 0.0, 0.99]])
    h = c.intersect(o, np.repeat([[1.0, 0.0, 0.0]], 3, axis=0))
    assert_allclose(h.t, [4.0, np.inf, 4.0])
    assert_allclose(h.normal[0], [-1, 0, 0], atol=1e-14)


def test_linear_case_ray_parallel_to_cylinder_axis():
    c = cylinder(1.0)
    o = np.array([[0.5, 0.0, -5.0], [2.0, 0.0, -5.0]])
    d = np.repeat(Z, 2, axis=0)
    qa, qb, qc = c._coefficients(o, d)
    assert (qa == 0).all() and (qb == 0).all()  # the quadratic is constant along the ray
    h = c.intersect(o, d)
    assert (h.t == np.inf).all()  # never crosses the wall
    iv = c.intervals(o, d)
    # Inside all the way through the clip box z in [-1, 1]; the outer ray never.
    assert_allclose([iv.start[0, 0], iv.end[0, 0]], [4.0, 6.0], atol=1e-8)
    assert (iv.start[1] == np.inf).all()


def test_linear_case_ray_along_paraboloid_axis():
    p = paraboloid()  # x^2 + y^2 - z, box [-1, 1]^2 x [0, 1]
    o = np.array([[0.5, 0.0, 5.0], [0.5, 0.0, -5.0]])
    d = np.array([[0.0, 0.0, -1.0], [0.0, 0.0, 1.0]])
    qa, _, _ = p._coefficients(o, d)
    assert (qa == 0).all()
    h = p.intersect(o, d)
    assert_allclose(h.t, [4.75, 5.25], rtol=1e-14)  # the wall at z = 0.25
    g = np.array([1.0, 0.0, -1.0]) / np.sqrt(2.0)
    assert_allclose(h.normal, [g, g], atol=1e-14)
    iv = p.intervals(o, d)
    assert_allclose(iv.start[:, 0], [4.0, 5.25], atol=1e-8)  # down from the cap; up from the wall
    assert_allclose(iv.end[:, 0], [4.75, 6.0], atol=1e-8)


def test_cone_and_hyperboloids():
    c = cone(1.0)
    h = c.intersect([[-5.0, 0.0, 0.5]], [[1.0, 0.0, 0.0]])
    assert_allclose(h.t, [4.5])
    h1 = hyperboloid(sheets=1).intersect([[-5.0, 0.0, 0.0]], [[1.0, 0.0, 0.0]])
    assert_allclose(h1.t, [4.0])
    assert_allclose(h1.normal, [[-1, 0, 0]], atol=1e-14)
    # Two sheets: the ray enters the clip box inside the lower bowl and leaves it at z = -1.
    h2 = hyperboloid(sheets=2).intersect([[0.0, 0.0, -5.0]], Z)
    assert_allclose(h2.t, [4.0])
    assert_allclose(h2.normal, [[0, 0, 1]], atol=1e-14)  # outward from the solid z < -1
    iv = hyperboloid(sheets=2).intervals([[0.0, 0.0, -5.0]], Z)
    assert_allclose(iv.start, [[3.0, 6.0]], atol=1e-8)
    assert_allclose(iv.end, [[4.0, 7.0]], atol=1e-8)


def test_origin_inside_ellipsoid_reports_the_exit():
    e = ellipsoid((2.0, 1.0, 1.0), center=(1.0, 0.0, 0.0))
    h = e.intersect([[1.0, 0.0, 0.0]], [[1.0, 0.0, 0.0]])
    assert_allclose(h.t, [2.0])
    iv = e.intervals([[1.0, 0.0, 0.0]], [[1.0, 0.0, 0.0]])
    assert_allclose(iv.start, [[0.0, np.inf]])  # clipped to t_min = 0
    assert_allclose(iv.end, [[2.0, np.inf]])


def test_box_face_ray_is_not_lost():
    # A ray lying in a face plane of the clip box (d_x = 0, o_x = hi_x): the face belongs to the box.
    lo, hi = slab_window(np.array([[1.0, 0.0, -5.0]]), Z, AABB(-np.ones(3), np.ones(3)))
    assert_allclose([lo[0], hi[0]], [4.0, 6.0])
    lo, hi = slab_window(np.array([[1.5, 0.0, -5.0]]), Z, AABB(-np.ones(3), np.ones(3)))
    assert lo[0] > hi[0]


# ---------------------------------------------------------------- against brute force

def _all_quadrics():
    rng = np.random.default_rng(7)
    M = rng.normal(size=(4, 4))
    return [sphere(0.8, center=(0.1, -0.2, 0.3)), ellipsoid((1.0, 0.5, 0.7)), cylinder(0.6), cone(0.7),
            paraboloid(), hyperboloid(sheets=1), hyperboloid(sheets=2),
            Quadric(M + M.T, bounds=AABB(-np.ones(3), np.ones(3)))]


def _random_rays(box: AABB, n: int, rng):
    """Rays from a sphere around the box towards random points in it."""
    c, rad = box.center, box.diagonal
    u = rng.normal(size=(n, 3))
    o = c + 1.5 * rad * u / np.linalg.norm(u, axis=1, keepdims=True)
    target = box.lo + rng.random((n, 3)) * box.size
    d = target - o
    return o, d / np.linalg.norm(d, axis=1, keepdims=True)


@pytest.mark.parametrize("q", _all_quadrics(), ids=lambda q: np.array2string(np.diag(q.Q), precision=2))
def test_intervals_match_dense_sampling(q):
    rng = np.random.default_rng(1)
    o, d = _random_rays(q.bounds, 300, rng)
    iv = q.intervals(o, d)
    tn, tf = slab_window(o, d, q.bounds)
    live = tn < tf
    ts = np.linspace(0.0, 1.0, 801)[None, :] * (tf - tn)[:, None] + tn[:, None]
    ts = np.where(live[:, None], ts, 0.0)
    pts = o[:, None, :] + ts[..., None] * d[:, None, :]
    inside = (q.value(pts.reshape(-1, 3)) < 0).reshape(ts.shape) & live[:, None]
    in_span = ((ts[:, :, None] >= iv.start[:, None, :]) & (ts[:, :, None] <= iv.end[:, None, :])).any(axis=2)
    # Samples within a hair of a span end are undecided by sampling; elsewhere the two must agree.
    ends = np.concatenate([iv.start, iv.end], axis=1)
    near = (np.abs(ts[:, :, None] - np.where(np.isfinite(ends), ends, 1e300)[:, None, :]) < 1e-7).any(axis=2)
    assert live.sum() > 200
    assert np.array_equal(inside[~near], in_span[~near])
    second = np.where(np.isfinite(iv.start[:, 1]), iv.start[:, 1], np.inf)
    assert (iv.start <= iv.end).all() and (iv.end[:, 0] <= second).all()  # sorted, disjoint


@pytest.mark.parametrize("q", _all_quadrics(), ids=lambda q: np.array2string(np.diag(q.Q), precision=2))
def test_first_hit_matches_generic_marcher_and_lies_on_surface(q):
    rng = np.random.default_rng(2)
    o, d = _random_rays(q.bounds, 400, rng)
    h = q.intersect(o, d)
    ref = generic_intersect(q, o, d, 0.0, np.inf)
    hit = np.isfinite(h.t)
    assert hit.sum() > 50
    # Sampling can miss a grazing double crossing inside one step; where both see a hit they agree.
    both = hit & np.isfinite(ref.t)
    assert both.sum() >= 0.9 * hit.sum()
    assert_allclose(h.t[both], ref.t[both], atol=1e-7 * q.bounds.diagonal)
    assert (np.isfinite(ref.t) <= hit).all()  # the marcher never finds a hit the analytic solver lacks
    p = o[hit] + h.t[hit, None] * d[hit]
    scale = np.linalg.norm(q.gradient(p), axis=1) * q.bounds.diagonal
    assert (np.abs(q.value(p)) <= 1e-10 * np.maximum(scale, 1.0)).all()
    assert (p >= q.bounds.lo - 1e-8).all() and (p <= q.bounds.hi + 1e-8).all()
    # The normal is the unit outward gradient: it faces against a ray arriving from outside.
    assert_allclose(np.linalg.norm(h.normal[hit], axis=1), 1.0, rtol=1e-12)


def test_empty_input():
    h = sphere().intersect(np.empty((0, 3)), np.empty((0, 3)))
    assert h.t.shape == (0,) and h.normal.shape == (0, 3)
