"""Superquadrics and the ratioquadric: values against closed forms, sign everywhere, ray hits, bad arguments."""
import numpy as np
import pytest
from numpy.testing import assert_allclose

from reconstruction.fields import (Ratioquadric, Superellipsoid, Superhyperboloid, Supertoroid, Torus, ellipsoid,
                                   hyperboloid)
from reconstruction.fields.superquadrics import pseudo_power


def _points(n, half, rng):
    return (rng.random((n, 3)) * 2 - 1) * half


def test_superellipsoid_with_exponent_2_is_the_ellipsoid():
    rng = np.random.default_rng(0)
    p = _points(500, 2.0, rng)
    s = Superellipsoid((1.0, 0.5, 2.0), (2.0, 2.0, 2.0))
    assert_allclose(s.value(p), ellipsoid((1.0, 0.5, 2.0)).value(p), rtol=1e-13, atol=1e-13)
    assert_allclose(s.bounds.hi, [1.0, 0.5, 2.0], rtol=0, atol=2.1e-6)
    assert (s.bounds.hi > [1.0, 0.5, 2.0]).all()  # padded: the surface does not touch the box


def test_superellipsoid_values():
    s = Superellipsoid((2.0, 1.0, 1.0), (4.0, 1.0, 0.5))
    p = np.array([[2.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.5, 0.25], [0.0, 0.0, 0.0]])
    assert_allclose(s.value(p), [0.0, 0.0, 0.0, 0.5**4 + 0.5 + 0.5 - 1.0, -1.0], atol=1e-14)


def test_superellipsoid_ray_hit():
    s = Superellipsoid((1.0, 1.0, 1.0), (4.0, 4.0, 4.0))
    h = s.intersect([[-5.0, 0.5, 0.0], [0.0, 0.0, -5.0]], [[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    assert_allclose(h.t, [5.0 - (1 - 0.5**4) ** 0.25, 4.0], rtol=1e-9)
    assert_allclose(h.normal[1], [0.0, 0.0, -1.0], atol=1e-12)
    # The star (p < 1) is thin near its tips: at y = 0.001 its spike is 0.12 long and 0.005 wide, and the
    # marcher, running along it, still finds the tip at |x| = (1 - 0.001^0.5)^2.
    star = Superellipsoid((1.0, 1.0, 1.0), (0.5, 0.5, 0.5))
    h = star.intersect([[-5.0, 0.001, 0.0]], [[1.0, 0.0, 0.0]])
    assert_allclose(h.t, [5.0 - (1 - 0.001**0.5) ** 2], rtol=1e-9)


def test_superhyperboloid_with_exponent_2_is_the_hyperboloid():
    rng = np.random.default_rng(1)
    p = _points(500, 1.5, rng)
    s = Superhyperboloid()
    assert_allclose(s.value(p), hyperboloid(sheets=1).value(p), rtol=1e-13, atol=1e-13)
    assert_allclose(s.bounds.hi, [np.sqrt(2), np.sqrt(2), 1.0])
    o, d = np.array([[-5.0, 0.0, 0.5]]), np.array([[1.0, 0.0, 0.0]])
    assert_allclose(s.intersect(o, d).t, hyperboloid(sheets=1).intersect(o, d).t, rtol=1e-9)


def test_superhyperboloid_is_clipped_by_its_box():
    s = Superhyperboloid((1.0, 1.0, 1.0), (2.0, 2.0, 2.0), bounds=((-3, -3, -0.5), (3, 3, 0.5)))
    h = s.intersect([[-5.0, 0.0, 0.8], [-5.0, 0.0, 0.3]], [[1.0, 0.0, 0.0]] * 2)
    assert h.t[0] == np.inf  # the wall at |z| = 0.8 lies outside the box
    assert_allclose(h.t[1], 5.0 - np.sqrt(1 + 0.3**2), rtol=1e-9)


def test_supertoroid_reduces_to_the_torus():
    st = Supertoroid((1.0, 1.0, 1.0), (2.0, 2.0, 2.0), q=0.5, r=2.0, d=1.0, e=0.25)
    T = Torus(1.0, 0.25)
    assert_allclose(st.bounds.lo, T.bounds.lo, rtol=0, atol=1.3e-6)
    assert_allclose(st.bounds.hi, T.bounds.hi, rtol=0, atol=1.3e-6)
    rng = np.random.default_rng(2)
    p = _points(500, 1.3, rng)
    rho = np.hypot(p[:, 0], p[:, 1])
    assert_allclose(st.value(p), (1.0 - rho) ** 2 + p[:, 2] ** 2 - 0.0625, rtol=1e-12, atol=1e-13)
    assert np.array_equal(st.value(p) < 0, T.value(p) < 0)
    u = rng.normal(size=(200, 3))
    o = 4.0 * u / np.linalg.norm(u, axis=1, keepdims=True)
    d = rng.random((200, 3)) * [2.5, 2.5, 0.5] - [1.25, 1.25, 0.25] - o
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    h, ht = st.intersect(o, d), T.intersect(o, d)
    both = np.isfinite(h.t) & np.isfinite(ht.t)
    assert both.sum() > 30
    assert (np.isfinite(h.t) == np.isfinite(ht.t)).mean() > 0.97  # grazing rays may differ
    assert_allclose(h.t[both], ht.t[both], atol=1e-8)
    assert_allclose(h.normal[both], ht.normal[both], atol=1e-6)


def test_supertoroid_bounds_hold_the_surface():
    st = Supertoroid((1.5, 1.0, 0.5), (4.0, 3.0, 1.5), q=0.3, r=1.5, d=1.2, e=0.5)
    b = st.bounds
    rng = np.random.default_rng(3)
    p = b.lo + rng.random((20000, 3)) * b.size * 1.6 - 0.3 * b.size
    outside = ((p < b.lo) | (p > b.hi)).any(axis=1)
    assert (st.value(p[outside]) > 0).all()
    # The box is tight: its extreme points on the axes are on the surface.
    m, n, pz = st.exponents
    smax = st.d + st.e ** (2 / st.r)
    x = 1.5 * smax ** (1 / (st.q * m))
    assert_allclose(st.value([[x, 0.0, 0.0], [0.0, 0.0, 0.0]])[0], 0.0, atol=1e-12)
    assert_allclose(st.value([[1.5 * st.d ** (1 / (st.q * m)), 0.0, 0.5 * st.e ** (2 / pz)]]), [0.0], atol=1e-12)


def test_pseudo_power():
    x = np.linspace(0.0, 1.0, 11)
    assert_allclose(pseudo_power(x, 1.0), x)
    for p in (0.3, 2.0, 5.0):
        g = pseudo_power(x, p)
        assert_allclose([g[0], g[-1]], [0.0, 1.0])
        assert (np.diff(g) > 0).all()
    assert_allclose(pseudo_power(np.array([0.5]), 2.0), [0.5 / 1.5])


def test_ratioquadric_with_exponent_1_is_the_octahedron():
    rng = np.random.default_rng(4)
    p = _points(500, 0.99, rng)
    r = Ratioquadric((1.0, 1.0, 1.0), (1.0, 1.0, 1.0))
    assert_allclose(r.value(p), np.abs(p).sum(axis=1) - 1.0, atol=1e-14)


def test_ratioquadric_inside_the_box_is_the_lecture_form():
    r = Ratioquadric((2.0, 1.0, 0.5), (3.0, 0.5, 2.0))
    rng = np.random.default_rng(5)
    p = _points(500, 1.0, rng) * [2.0, 1.0, 0.5]
    u = np.abs(p) / [2.0, 1.0, 0.5]
    ref = sum(u[:, k] / (e + (1 - e) * u[:, k]) for k, e in enumerate((3.0, 0.5, 2.0))) - 1.0
    assert_allclose(r.value(p), ref, rtol=1e-13, atol=1e-14)
    assert_allclose(r.value([[2.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -0.5]]), 0.0, atol=1e-14)


def test_ratioquadric_sign_is_right_beyond_the_pole():
    # g_3 has its pole at |x| = 1.5; unclamped, the value would be -inf / large negative just past it.
    r = Ratioquadric((1.0, 1.0, 1.0), (3.0, 3.0, 3.0))
    x = np.linspace(-4.0, 4.0, 8001)
    f = r.value(np.stack([x, np.zeros_like(x), np.zeros_like(x)], axis=1))
    assert np.isfinite(f).all()
    assert (f[np.abs(x) > 1.0 + 1e-12] > 0).all() and (f[np.abs(x) < 1.0 - 1e-12] < 0).all()
    assert (np.diff(f[x >= 0]) > 0).all()  # increasing away from the centre: a single crossing
    assert_allclose(r.value([[1.5, 0.0, 0.0], [2.0, 0.5, 0.0]]), [3 * 0.5, 3 * 1.0 + 0.5 / (3 - 2 * 0.5)],
                    rtol=1e-13)


def test_ratioquadric_ray_hit():
    r = Ratioquadric((1.0, 1.0, 1.0), (2.0, 2.0, 2.0))
    # Along the x axis at y = 0.5: g_2(|x|) = 1 - g_2(0.5) = 2/3 -> |x| = 2 (2/3) / (1 + 2/3) = 0.8.
    h = r.intersect([[-5.0, 0.5, 0.0]], [[1.0, 0.0, 0.0]])
    assert_allclose(h.t, [4.2], rtol=1e-9)


@pytest.mark.parametrize("cls", [Superellipsoid, Superhyperboloid, Ratioquadric, Supertoroid])
@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"semi_axes": (1.0, 0.0, 1.0)}, "semi_axes must be > 0"),
        ({"semi_axes": (1.0, -1.0, 1.0)}, "semi_axes must be > 0"),
        ({"semi_axes": (1.0, 1.0)}, r"semi_axes must have shape \(3,\)"),
        ({"exponents": (2.0, 0.0, 2.0)}, "exponents must be > 0"),
        ({"exponents": (2.0, 2.0, -1.0)}, "exponents must be > 0"),
        ({"exponents": (2.0, np.inf, 2.0)}, "exponents must be finite"),
    ],
)
def test_bad_shape_arguments_raise_naming_them(cls, kwargs, match):
    with pytest.raises(ValueError, match=match):
        cls(**kwargs)


@pytest.mark.parametrize("name", ["q", "r", "d", "e"])
@pytest.mark.parametrize("bad", [0.0, -1.0])
def test_bad_supertoroid_parameters_raise_naming_them(name, bad):
    with pytest.raises(ValueError, match=f"{name} must be finite and > 0"):
        Supertoroid(**{name: bad})


def test_bad_superhyperboloid_bounds():
    with pytest.raises(ValueError, match="bounds must have lo < hi"):
        Superhyperboloid(bounds=((0, 0, 0), (0, 1, 1)))


@pytest.mark.parametrize("exps", [(0.5, 1.0, 2.0), (3.0, 4.0, 2.7), (0.3, 1.5, 6.0)])
def test_kernels_match_the_numpy_formulas(exps):
    """The numba kernels (with multiplication fast paths for exponents 0.5, 1, 2, 3, 4) against plain numpy."""
    rng = np.random.default_rng(6)
    axes = np.array([1.2, 0.7, 0.9])
    p = _points(300, 2.0, rng)
    p[:5, 0] = 0.0
    u = np.abs(p / axes)
    e = np.array(exps)
    assert_allclose(Superellipsoid(axes, e).value(p), (u**e).sum(axis=1) - 1.0, rtol=1e-13, atol=1e-13)
    assert_allclose(Superhyperboloid(axes, e).value(p), u[:, 0] ** e[0] + u[:, 1] ** e[1] - u[:, 2] ** e[2] - 1.0,
                    rtol=1e-13, atol=1e-13)
    g = np.where(u > 0, e * np.sign(p) * np.where(u > 0, u, 1.0) ** (e - 1.0), 0.0) / axes
    assert_allclose(Superellipsoid(axes, e).gradient(p), g, rtol=1e-13, atol=1e-13)
    st = Supertoroid(axes, e, q=0.5, r=exps[2], d=1.0, e=0.4)
    s = (u[:, 0] ** e[0] + u[:, 1] ** e[1]) ** 0.5
    assert_allclose(st.value(p), np.abs(1.0 - s) ** exps[2] + u[:, 2] ** e[2] - 0.16, rtol=1e-13, atol=1e-13)
