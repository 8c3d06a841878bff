"""Metaballs and Blend: the lecture's potentials, analytic single-ball radii, gradients, KD-tree sums, errors."""
import numpy as np
import pytest
from numpy.testing import assert_allclose, assert_array_equal

from reconstruction.fields import Blend, Metaballs, sphere
from reconstruction.fields.metaballs import potential_function

ALL = ["inverse_square", "gauss", "wyvill", "soft", "blob4"]
FINITE = ["wyvill", "soft", "blob4"]


def _lecture_p(name, r, R, sharp):
    """The lecture's transfer functions written out literally, of the distance r (not scaled)."""
    r = np.asarray(r, float)
    if name == "inverse_square":
        return 1.0 / np.maximum(r / R, 1e-3) ** 2
    if name == "gauss":  # e^{-b r^2} with b = sharpness / R^2
        return np.exp(-(sharp / R**2) * r**2)
    if name == "wyvill":  # radius b = R
        b = R
        return np.where(r <= b / 3, 1 - 3 * r**2 / b**2, np.where(r <= b, 1.5 * (1 - r / b) ** 2, 0.0))
    if name == "soft":  # r scaled by R, parameter d
        s, d = r / R, sharp
        return np.where(s <= 1, (s**4 - 2 * s**2 + 1) / (1 + d * s**2), 0.0)
    if name == "blob4":  # radius d = R
        d = R
        return np.where(r <= d, (r / d - 1) ** 4, 0.0)
    raise AssertionError(name)


def _segment_distance(x, a, b):
    """Distance from points x (N, 3) to each segment [a_k, b_k], (N, S), by a different route:
    the foot on the infinite line, then the nearer end point where the foot falls outside."""
    ab = b - a
    u = np.einsum("nsk,sk->ns", x[:, None] - a[None], ab) / np.einsum("sk,sk->s", ab, ab)
    line = np.linalg.norm(x[:, None] - (a[None] + u[..., None] * ab[None]), axis=2)
    ends = np.minimum(np.linalg.norm(x[:, None] - a[None], axis=2), np.linalg.norm(x[:, None] - b[None], axis=2))
    return np.where((u >= 0) & (u <= 1), line, ends)


def _brute_potential(x, centers, weights, segs, seg_w, name, R, sharp):
    P = (weights * _lecture_p(name, np.linalg.norm(x[:, None] - centers[None], axis=2), R, sharp)).sum(axis=1)
    if len(segs):
        P = P + (seg_w * _lecture_p(name, _segment_distance(x, segs[:, 0], segs[:, 1]), R, sharp)).sum(axis=1)
    return P


def _central(f, p, eps=1e-6):
    e = np.eye(3) * eps
    return np.stack([(f(p + e[k]) - f(p - e[k])) / (2 * eps) for k in range(3)], axis=1)


def _scene(rng, n_points=6, n_segs=3):
    centers = rng.uniform(-1, 1, (n_points, 3))
    weights = rng.uniform(0.5, 1.5, n_points) * np.where(np.arange(n_points) % 3 == 2, -1.0, 1.0)
    segs = rng.uniform(-1, 1, (n_segs, 2, 3))
    seg_w = np.array([1.0, -0.4, 0.7])[:n_segs]
    return centers, weights, segs, seg_w


# ---------------------------------------------------------------- potentials

@pytest.mark.parametrize("name", ALL)
def test_potentials_are_the_lecture_formulas(name):
    R, sharp = 1.7, 2.5
    r = np.linspace(0.0, 2.5 * R, 401)
    p, dp = potential_function(name, r / R, sharpness=sharp)
    assert_allclose(p, _lecture_p(name, r, R, sharp), rtol=1e-13, atol=1e-15)
    # dp/ds against central differences of the literal formula, away from the clamp of 1/r^2.
    s = r[5:-5] / R
    h = 1e-6
    fd = (_lecture_p(name, (s + h) * R, R, sharp) - _lecture_p(name, (s - h) * R, R, sharp)) / (2 * h)
    assert_allclose(dp[5:-5], fd, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("name", FINITE)
def test_finite_potentials_vanish_beyond_the_radius(name):
    p, dp = potential_function(name, np.array([1.0, 1.0 + 1e-9, 3.0]), sharpness=5.0)
    assert_array_equal(p[1:], 0.0)
    assert_array_equal(dp[1:], 0.0)
    assert_allclose(p[0], 0.0, atol=1e-30)


@pytest.mark.parametrize("name, radius", [
    # The single-ball radius solves a p(r) = tau by hand for a = 1.5, tau = 0.3, R = 0.8, sharpness 2.
    ("gauss", 0.8 * np.sqrt(np.log(1.5 / 0.3) / 2.0)),
    ("inverse_square", 0.8 * np.sqrt(1.5 / 0.3)),
    ("wyvill", 0.8 * (1 - np.sqrt(2 * 0.2 / 3))),  # p = 0.2 < 2/3 lies on the outer branch
    ("blob4", 0.8 * (1 - 0.2 ** 0.25)),
])
def test_single_ball_is_a_sphere_of_the_analytic_radius(name, radius):
    ball = Metaballs([[0.3, -0.2, 0.1]], [1.5], 0.3, potential=name, radius=0.8, sharpness=2.0)
    c = np.array([0.3, -0.2, 0.1])
    dirs = np.random.default_rng(0).normal(size=(20, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    assert_allclose(ball.value(c + radius * dirs), 0.0, atol=1e-12)
    assert np.all(ball.value(c + 0.99 * radius * dirs) < 0)
    assert np.all(ball.value(c + 1.01 * radius * dirs) > 0)
    # Rays from outside hit at |o - c| - radius with the radial normal.
    o = c + 3.0 * dirs
    h = ball.intersect(o, -dirs)
    assert_allclose(h.t, 3.0 - radius, atol=1e-9)
    assert_allclose(h.normal, dirs, atol=1e-7)
    # The bounds hug the sphere.
    assert_allclose(ball.bounds.lo, c - radius, atol=1e-5)
    assert_allclose(ball.bounds.hi, c + radius, atol=1e-5)


def test_soft_single_ball_against_sphere_intersect():
    d, tau = 4.0, 0.25
    # (1 - s^2)^2 = tau (1 + d s^2) is a quadratic in s^2.
    s2 = ((2 + tau * d) - np.sqrt((2 + tau * d) ** 2 - 4 * (1 - tau))) / 2
    radius = 1.3 * np.sqrt(s2)
    ball = Metaballs([[0.0, 0.0, 0.0]], [1.0], tau, potential="soft", radius=1.3, sharpness=d)
    ref = sphere(radius)
    rng = np.random.default_rng(1)
    o = 3.0 * rng.normal(size=(30, 3))
    d_ = rng.uniform(-0.3, 0.3, (30, 3)) - o
    a, b = ball.intersect(o, d_), ref.intersect(o, d_)
    assert np.isfinite(b.t).sum() > 10
    assert_array_equal(np.isfinite(a.t), np.isfinite(b.t))
    fin = np.isfinite(b.t)
    assert_allclose(a.t[fin], b.t[fin], atol=1e-8)
    assert_allclose(a.normal[fin], b.normal[fin], atol=1e-6)


# ---------------------------------------------------------------- sums and gradients

@pytest.mark.parametrize("name", ALL)
def test_value_is_threshold_minus_brute_force_sum(name):
    rng = np.random.default_rng(2)
    centers, weights, segs, seg_w = _scene(rng)
    m = Metaballs(centers, weights, 0.4, potential=name, radius=0.9, sharpness=1.5, segments=segs,
                  segment_weights=seg_w)
    x = rng.uniform(-2, 2, (300, 3))
    P = _brute_potential(x, centers, weights, segs, seg_w, name, 0.9, 1.5)
    assert_allclose(m.potential(x), P, rtol=1e-12, atol=1e-12)
    assert_allclose(m.value(x), 0.4 - P, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("name", ALL)
@pytest.mark.parametrize("skeleton", ["points", "segments", "both"])
def test_gradient_matches_finite_differences(name, skeleton):
    rng = np.random.default_rng(3)
    centers, weights, segs, seg_w = _scene(rng)
    if skeleton == "segments":
        centers, weights = np.empty((0, 3)), np.empty(0)
    if skeleton == "points":
        segs, seg_w = None, None
    m = Metaballs(centers, weights, 0.3, potential=name, radius=1.1, sharpness=2.0, segments=segs,
                  segment_weights=seg_w)
    x = rng.uniform(-1.8, 1.8, (400, 3))
    # Keep away from the skeleton (the clamp of 1/r^2, the cusp of blob4 at d = 0).
    d_min = np.full(len(x), np.inf)
    if len(centers):
        d_min = np.minimum(d_min, np.linalg.norm(x[:, None] - centers[None], axis=2).min(axis=1))
    if segs is not None:
        d_min = np.minimum(d_min, _segment_distance(x, segs[:, 0], segs[:, 1]).min(axis=1))
    x = x[d_min > 0.05]
    g = m.gradient(x)
    assert np.abs(g).max() > 0.1  # not trivially zero
    scale = np.maximum(np.abs(g).max(), 1.0)
    assert_allclose(g, _central(m.value, x), atol=2e-6 * scale)
    assert_allclose(m.potential_gradient(x), -g, rtol=0, atol=0)


@pytest.mark.parametrize("name", FINITE)
def test_kdtree_path_equals_the_dense_sum(name):
    rng = np.random.default_rng(4)
    n = 60
    centers = rng.uniform(-3, 3, (n, 3))
    weights = rng.uniform(-0.5, 1.5, n)
    segs = rng.uniform(-3, 3, (8, 2, 3))
    segs[0] = [[-3, -3, -3], [3, 3, 3]]  # longer than the radius: many pieces in the tree
    segs[1, 1] = segs[1, 0]  # a degenerate segment acts as a point
    seg_w = rng.uniform(-0.5, 1.5, 8)
    kw = dict(potential=name, radius=0.7, sharpness=3.0, segments=segs, segment_weights=seg_w)
    tree = Metaballs(centers, weights, 0.3, method="kdtree", **kw)
    dense = Metaballs(centers, weights, 0.3, method="dense", **kw)
    assert Metaballs(centers, weights, 0.3, **kw)._use_tree
    x = rng.uniform(-4, 4, (2000, 3))
    x[:5] = centers[:5]  # exactly on skeleton points
    P = tree.potential(x)
    assert (P == 0).sum() > 300 and (P != 0).sum() > 300  # both regimes are exercised
    assert_allclose(P, dense.potential(x), rtol=1e-12, atol=1e-13)
    assert_allclose(P, _brute_potential(x, centers, weights, segs, seg_w, name, 0.7, 3.0), rtol=1e-12, atol=1e-13)
    assert_allclose(tree.gradient(x), dense.gradient(x), rtol=1e-12, atol=1e-12)


def test_negative_weights_carve_a_hole():
    # A rod along x (segment) with a negative point at its middle: the middle is carved out.
    rod = Metaballs([[0.0, 0.0, 0.0]], [-2.0], 0.5, potential="wyvill", radius=1.0,
                    segments=[[[-2.0, 0, 0], [2.0, 0, 0]]], segment_weights=[1.0])
    plain = Metaballs(np.empty((0, 3)), np.empty(0), 0.5, potential="wyvill", radius=1.0,
                      segments=[[[-2.0, 0, 0], [2.0, 0, 0]]])
    p = np.array([[0.0, 0.0, 0.0], [0.8, 0.3, 0.0]])
    assert plain.value(p)[0] < 0 and rod.value(p)[0] > 0
    carve = 2.0 * _lecture_p("wyvill", np.hypot(0.8, 0.3), 1.0, 0.0)
    assert carve > 0.01
    assert_allclose(rod.value(p)[1], plain.value(p)[1] + carve, atol=1e-15)
    iv = rod.intervals(np.array([[-4.0, 0, 0]]), np.array([[1.0, 0, 0]]))
    assert np.isfinite(iv.start).sum() == 2  # the ray crosses two separate pieces
    # On the axis P = 1 - 2 p(|x|) = 0.5 where 3/2 (1 - |x|)^2 = 1/4; beyond the rod's ends
    # P = p(|x| - 2) = 0.5 where 3/2 (1 - r)^2 = 1/2.
    hole, cap = 1 - np.sqrt(1 / 6), 1 - np.sqrt(1 / 3)
    assert_allclose(iv.start[0], [2.0 - cap, 4.0 + hole], atol=1e-7)
    assert_allclose(iv.end[0], [4.0 - hole, 6.0 + cap], atol=1e-7)


def test_bounds_hold_the_surface():
    rng = np.random.default_rng(5)
    for name in ALL:
        centers, weights, segs, seg_w = _scene(rng)
        m = Metaballs(centers, weights, 0.2, potential=name, radius=0.6, sharpness=1.0, segments=segs,
                      segment_weights=seg_w)
        lo, hi = m.bounds
        x = rng.uniform(lo - 3, hi + 3, (4000, 3))
        out = np.any((x < lo) | (x > hi), axis=1)
        assert np.all(m.value(x[out]) > 0), name
        assert np.any(m.value(x[~out]) < 0), name


# ---------------------------------------------------------------- Blend

def test_blend_sums_potentials():
    rng = np.random.default_rng(6)
    a = Metaballs([[-0.6, 0, 0]], [1.0], 0.5, potential="gauss", radius=0.5)
    b = Metaballs([[0.6, 0, 0]], [1.0], 0.5, potential="wyvill", radius=1.0,
                  segments=[[[0.6, -1, 0], [0.6, 1, 0]]], segment_weights=[0.5])
    blend = Blend(a, b, threshold=0.3)
    x = rng.uniform(-2, 2, (300, 3))
    assert_allclose(blend.value(x), 0.3 - a.potential(x) - b.potential(x), rtol=1e-14, atol=1e-14)
    assert_allclose(blend.gradient(x), -(a.potential_gradient(x) + b.potential_gradient(x)), atol=1e-14)
    nested = Blend(blend, Metaballs([[0, 1, 0]], [0.5], 0.5, potential="blob4"), threshold=0.4)
    assert_allclose(nested.potential(x), blend.potential(x) + 0.5 * _lecture_p("blob4", np.linalg.norm(
        x - [0, 1, 0], axis=1), 1.0, 0.0), atol=1e-14)
    for node in (blend, nested):
        lo, hi = node.bounds
        y = rng.uniform(lo - 3, hi + 3, (4000, 3))
        out = np.any((y < lo) | (y > hi), axis=1)
        assert np.all(node.value(y[out]) > 0)
        assert np.any(node.value(y[~out]) < 0)
    # The blend fills the gap between the balls at the origin, which neither ball reaches alone.
    o = np.zeros((1, 3))
    assert blend.value(o)[0] < 0 and a.value(o)[0] > 0 and b.value(o)[0] > 0


def test_blend_of_coincident_balls_is_the_analytic_sphere():
    # 2 exp(-s^2) = 0.3: one ball of twice the weight; each child alone would reach only ln(1/0.3).
    a = Metaballs([[0.0, 0.0, 0.0]], [1.0], 0.9, potential="gauss", radius=1.0)
    blend = Blend(a, a, threshold=0.3)
    radius = np.sqrt(np.log(2 / 0.3))
    assert_allclose(blend.value(np.array([[radius, 0, 0], [0, 0, -radius]])), 0.0, atol=1e-14)
    assert_allclose(blend.bounds.lo, -radius, atol=1e-5)
    assert_allclose(blend.bounds.hi, radius, atol=1e-5)
    h = blend.intersect(np.array([[0.0, 3.0, 0.0]]), np.array([[0.0, -1.0, 0.0]]))
    assert_allclose(h.t, [3.0 - radius], atol=1e-8)


# ---------------------------------------------------------------- errors

def test_bad_arguments():
    c, w = [[0.0, 0.0, 0.0]], [1.0]
    with pytest.raises(ValueError, match=r"weights must have shape \(1,\)"):
        Metaballs(c, [1.0, 2.0], 0.5)
    with pytest.raises(ValueError, match="weights must be finite"):
        Metaballs(c, [np.nan], 0.5)
    with pytest.raises(TypeError, match="weights must be an array of numbers"):
        Metaballs(c, ["a"], 0.5)
    with pytest.raises(ValueError, match=r"centers must have shape \(N, 3\)"):
        Metaballs([[0.0, 0.0]], w, 0.5)
    with pytest.raises(ValueError, match="threshold must be finite and > 0"):
        Metaballs(c, w, 0.0)
    with pytest.raises(ValueError, match="radius must be finite and > 0"):
        Metaballs(c, w, 0.5, radius=-1.0)
    with pytest.raises(ValueError, match="sharpness must be finite and > 0"):
        Metaballs(c, w, 0.5, potential="gauss", sharpness=0.0)
    with pytest.raises(ValueError, match="sharpness must be finite and >= 0"):
        Metaballs(c, w, 0.5, potential="soft", sharpness=-1.0)
    with pytest.raises(ValueError, match=r"potential must be one of \[.*'wyvill'\], got 'cubic'"):
        Metaballs(c, w, 0.5, potential="cubic")
    with pytest.raises(ValueError, match=r"method must be one of .* got 'fast'"):
        Metaballs(c, w, 0.5, method="fast")
    with pytest.raises(ValueError, match="method 'kdtree' needs a potential of finite support"):
        Metaballs(c, w, 0.5, potential="gauss", method="kdtree")
    with pytest.raises(ValueError, match=r"segments must have shape \(S, 2, 3\)"):
        Metaballs(c, w, 0.5, segments=np.zeros((2, 3)))
    with pytest.raises(ValueError, match="segments must be finite"):
        Metaballs(c, w, 0.5, segments=np.full((1, 2, 3), np.inf))
    with pytest.raises(ValueError, match=r"segment_weights must have shape \(1,\)"):
        Metaballs(c, w, 0.5, segments=np.zeros((1, 2, 3)), segment_weights=[1.0, 1.0])
    with pytest.raises(ValueError, match="centers and segments hold no skeleton element"):
        Metaballs(np.empty((0, 3)), np.empty(0), 0.5)
    with pytest.raises(ValueError, match="weights must include a positive weight"):
        Metaballs(c, [-1.0], 0.5)
    with pytest.raises(ValueError, match="potential must be one of"):
        potential_function("cubic", [0.5])
    ball = Metaballs(c, w, 0.5)
    with pytest.raises(ValueError, match="threshold must be finite and > 0"):
        Blend(ball, threshold=-0.1)
    with pytest.raises(ValueError, match="fields must hold at least one Metaballs or Blend"):
        Blend(threshold=0.5)
    with pytest.raises(TypeError, match=r"fields\[1\] must be a Metaballs or Blend, got Quadric"):
        Blend(ball, sphere(1.0), threshold=0.5)
    with pytest.raises(ValueError, match="points must have shape"):
        ball.potential(np.zeros(3))
