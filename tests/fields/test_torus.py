"""Torus: exact signed distance, quartic ray hits and intervals against analytic cases and dense sampling."""
import numpy as np
import pytest
from numpy.testing import assert_allclose

from reconstruction.fields import Torus
from reconstruction.fields.quadrics import slab_window
from reconstruction.fields.torus import torus_quartic


def test_value_is_the_signed_distance():
    T = Torus(1.0, 0.25)
    p = np.array([[1.0, 0.0, 0.0], [1.25, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 2.0], [0.0, -2.0, 0.0],
                  [np.sqrt(0.5), np.sqrt(0.5), 0.1]])
    assert_allclose(T.value(p), [-0.25, 0.0, 0.75, np.sqrt(5.0) - 0.25, 0.75, 0.1 - 0.25], atol=1e-14)


def test_center_moves_the_torus():
    T = Torus(2.0, 0.5, center=(1.0, 2.0, 3.0))
    assert_allclose(T.value([[3.0, 2.0, 3.0], [1.0, 2.0, 3.0]]), [-0.5, 1.5], atol=1e-14)
    assert_allclose(T.bounds.lo, [-1.5, -0.5, 2.5])
    assert_allclose(T.bounds.hi, [3.5, 4.5, 3.5])


def test_gradient_is_finite_on_axis_and_core_circle():
    T = Torus(1.0, 0.25)
    g = T.gradient([[0.0, 0.0, 0.5], [1.0, 0.0, 0.0], [1.25, 0.0, 0.0]])
    assert np.isfinite(g).all()
    assert_allclose(g[2], [1.0, 0.0, 0.0], atol=1e-14)


def test_quartic_is_the_implicit_form_along_the_ray():
    rng = np.random.default_rng(0)
    o = rng.normal(size=(20, 3))
    d = rng.normal(size=(20, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    t = rng.normal(size=20)
    x = o + t[:, None] * d
    R, r = 1.3, 0.4
    direct = (np.sum(x * x, axis=1) + R * R - r * r) ** 2 - 4 * R * R * (x[:, 0] ** 2 + x[:, 1] ** 2)
    c = torus_quartic(o, d, R, r)
    assert_allclose(np.array([np.polyval(c[i], t[i]) for i in range(20)]), direct, rtol=1e-11, atol=1e-11)


def test_ray_through_both_tubes():
    T = Torus(1.0, 0.25)
    o = np.array([[-5.0, 0.0, 0.0]])
    d = np.array([[1.0, 0.0, 0.0]])
    h = T.intersect(o, d)
    assert_allclose(h.t, [3.75], rtol=1e-13)
    assert_allclose(h.normal, [[-1.0, 0.0, 0.0]], atol=1e-12)
    iv = T.intervals(o, d)
    assert_allclose(iv.start, [[3.75, 5.75]], rtol=1e-13)
    assert_allclose(iv.end, [[4.25, 6.25]], rtol=1e-13)


def test_ray_down_the_hole_misses_and_from_above_hits_the_top():
    T = Torus(1.0, 0.25)
    o = np.array([[0.0, 0.0, 5.0], [1.0, 0.0, 5.0], [3.0, 0.0, 5.0]])
    d = np.array([[0.0, 0.0, -1.0]] * 3)
    h = T.intersect(o, d)
    assert_allclose(h.t, [np.inf, 4.75, np.inf])
    assert_allclose(h.normal[1], [0.0, 0.0, 1.0], atol=1e-12)
    iv = T.intervals(o, d)
    assert (iv.start[[0, 2]] == np.inf).all()
    assert_allclose([iv.start[1, 0], iv.end[1, 0]], [4.75, 5.25], rtol=1e-13)


def test_origin_inside_the_tube_and_t_limits():
    T = Torus(1.0, 0.25)
    o = np.array([[1.0, 0.0, 0.0]])
    d = np.array([[1.0, 0.0, 0.0]])
    assert_allclose(T.intersect(o, d).t, [0.25], rtol=1e-12)
    o2 = np.array([[-5.0, 0.0, 0.0]])
    assert_allclose(T.intersect(o2, d, t_min=4.0).t, [4.25], rtol=1e-13)  # inside at t_min: the exit
    assert_allclose(T.intersect(o2, d, t_min=4.3).t, [5.75], rtol=1e-13)
    assert T.intersect(o2, d, t_max=3.7).t[0] == np.inf
    # Inside at t_max: the span is cut there, which is not a surface crossing.
    assert T.intersect(o2, d, t_min=4.0, t_max=4.1).t[0] == np.inf
    iv = T.intervals(o2, d, t_min=4.0, t_max=6.0)
    assert_allclose(iv.start, [[4.0, 5.75]], rtol=1e-13)
    assert_allclose(iv.end, [[4.25, 6.0]], rtol=1e-13)


def test_far_camera_keeps_precision():
    T = Torus(1.0, 0.25)
    h = T.intersect([[-1000.0, 0.0, 0.0]], [[1.0, 0.0, 0.0]])
    assert_allclose(h.t, [998.75], rtol=1e-14)


def _random_rays(T, n, rng):
    box = T.bounds
    u = rng.normal(size=(n, 3))
    o = box.center + 1.2 * box.diagonal * u / np.linalg.norm(u, axis=1, keepdims=True)
    target = box.lo + rng.random((n, 3)) * box.size
    d = target - o
    return o, d / np.linalg.norm(d, axis=1, keepdims=True)


@pytest.mark.parametrize("R, r, center", [(1.0, 0.25, (0.0, 0.0, 0.0)), (2.0, 1.5, (0.5, -1.0, 2.0)),
                                          (1.0, 0.05, (0.0, 0.0, 0.0))])
def test_hits_and_intervals_match_dense_sampling(R, r, center):
    T = Torus(R, r, center=center)
    rng = np.random.default_rng(3)
    o, d = _random_rays(T, 400, rng)
    iv = T.intervals(o, d)
    h = T.intersect(o, d)
    tn, tf = slab_window(o, d, T.bounds)
    live = tn < tf
    ts = np.linspace(0.0, 1.0, 4001)[None, :] * np.where(live, tf - tn, 0.0)[:, None] + np.where(live, tn, 0)[:, None]
    pts = o[:, None, :] + ts[..., None] * d[:, None, :]
    f = T.value(pts.reshape(-1, 3)).reshape(ts.shape)
    inside = (f < 0) & live[:, None]
    in_span = ((ts[:, :, None] >= iv.start[:, None, :]) & (ts[:, :, None] <= iv.end[:, None, :])).any(axis=2)
    # Undecided by sampling: samples within 1e-7 of the surface (f is a distance here).
    sure = np.abs(f) > 1e-7
    assert np.array_equal(inside[sure], in_span[sure])
    # The first hit: the first sample inside, to within one sample spacing; and on the surface.
    first = np.where(inside.any(axis=1), ts[np.arange(ts.shape[0]), np.argmax(inside, axis=1)], np.inf)
    hit = np.isfinite(h.t)
    assert hit.sum() > 40
    assert (np.isfinite(first) <= hit).all()
    spacing = (tf - tn) / 4000
    ok = np.isfinite(first)
    assert (np.abs(h.t[ok] - first[ok]) <= spacing[ok] + 1e-9).all()
    p = o[hit] + h.t[hit, None] * d[hit]
    assert_allclose(T.value(p), 0.0, atol=1e-9 * R)
    assert_allclose(h.normal[hit], T.normal(p), atol=1e-12)
    assert (np.einsum("ni,ni->n", h.normal[hit], d[hit]) <= 1e-9).all()  # arriving from outside


@pytest.mark.parametrize(
    "args, kwargs, match",
    [
        ((0.0, 0.1), {}, "R must be finite and > 0"),
        ((-1.0, 0.1), {}, "R must be finite and > 0"),
        ((1.0, 0.0), {}, "r must be finite and > 0"),
        ((1.0, 1.0), {}, "r must be < R"),
        ((1.0, 2.0), {}, "r must be < R"),
        ((1.0, 0.5), {"center": (0.0, 1.0)}, r"center must have shape \(3,\)"),
        ((1.0, 0.5), {"center": (0.0, np.nan, 1.0)}, "center must be finite"),
    ],
)
def test_bad_arguments_raise_naming_them(args, kwargs, match):
    with pytest.raises(ValueError, match=match):
        Torus(*args, **kwargs)
