"""CSG nodes: values min/max/max(a, -b), gradients, interval lists and first hits against dense sampling."""
import numpy as np
import pytest
from hypothesis import assume, example, given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from numpy.testing import assert_allclose, assert_array_equal

from reconstruction.fields import AABB, Difference, Field, Intersection, Intervals, Metaballs, Union, sphere
from reconstruction.fields.base import central_gradient
from reconstruction.fields.csg import difference_intervals, intersection_intervals, union_intervals

A = sphere(1.0, center=(-0.5, 0.0, 0.0))
B = sphere(0.8, center=(0.6, 0.1, 0.0))
C = sphere(0.5, center=(0.0, 0.0, 0.2))

coords = st.floats(-2.5, 2.5, allow_nan=False, allow_infinity=False)


def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _rays(rng, n, radius=4.0, aim=0.8):
    """Rays from a sphere of `radius` towards random points of the ball of radius `aim`."""
    o = radius * _unit(rng.normal(size=(n, 3)))
    target = aim * rng.uniform(-1, 1, (n, 3))
    return o, _unit(target - o)


def _dense_inside(field, o, d, ts):
    pts = o[:, None, :] + ts[None, :, None] * d[:, None, :]
    return field.value(pts.reshape(-1, 3)).reshape(o.shape[0], ts.size) < 0


def _inside_by_spans(iv, ts):
    s, e = iv.start[:, :, None], iv.end[:, :, None]
    return ((ts[None, None, :] >= s) & (ts[None, None, :] <= e)).any(axis=1)


def _check_against_sampling(field, o, d, iv, t_max=8.0, step=2e-3, root_tol=1e-9):
    """Spans sorted and disjoint; each finite end a root of f; samples agree with the spans except
    within one step of an end (so no span or gap longer than two steps is missing)."""
    s, e = iv.start, iv.end
    used = np.isfinite(s)
    assert np.all(e[used] > s[used])
    assert np.all(np.isposinf(e[~used]))
    with np.errstate(invalid="ignore"):
        assert np.all(~used[:, 1:] | (s[:, 1:] > e[:, :-1]))
        assert np.all(used[:, :-1] | ~used[:, 1:])  # used slots first
    rows, cols = np.nonzero(used)
    for t in (s[rows, cols], e[rows, cols]):
        fin = np.isfinite(t)
        f = field.value(o[rows[fin]] + t[fin, None] * d[rows[fin]])
        assert_allclose(f, 0.0, atol=root_tol)
    ts = np.arange(0.0, t_max, step)
    dense = _dense_inside(field, o, d, ts)
    spans = _inside_by_spans(iv, ts)
    bad_r, bad_k = np.nonzero(dense != spans)
    ends = np.concatenate([s, e], axis=1)
    dist = np.min(np.abs(ends[bad_r] - ts[bad_k, None]), axis=1)
    assert np.all(dist <= step), f"sampling disagrees with spans far from any end: {dist.max()}"


# ---------------------------------------------------------------- values

@given(arrays(np.float64, (20, 3), elements=coords))
def test_union_is_min(p):
    assert_array_equal(Union(A, B, C).value(p), np.minimum(np.minimum(A.value(p), B.value(p)), C.value(p)))


@given(arrays(np.float64, (20, 3), elements=coords))
def test_intersection_is_max(p):
    assert_array_equal(Intersection(A, B).value(p), np.maximum(A.value(p), B.value(p)))


@given(arrays(np.float64, (20, 3), elements=coords))
def test_difference_is_max_a_minus_b(p):
    assert_array_equal(Difference(A, B).value(p), np.maximum(A.value(p), -B.value(p)))


def test_nested_tree_value_and_empty_input():
    tree = Difference(Union(A, B), C)
    p = np.random.default_rng(1).uniform(-2, 2, (50, 3))
    assert_array_equal(tree.value(p), np.maximum(np.minimum(A.value(p), B.value(p)), -C.value(p)))
    assert tree.value(np.empty((0, 3))).shape == (0,)
    assert tree.gradient(np.empty((0, 3))).shape == (0, 3)


def test_gradient_is_the_attaining_child_and_matches_differences():
    rng = np.random.default_rng(2)
    p = rng.uniform(-2, 2, (400, 3))
    fa, fb = A.value(p), B.value(p)
    # Away from the seams, where the choice of child is unambiguous.
    p = p[np.abs(fa - fb) > 1e-2]
    fa, fb = A.value(p), B.value(p)
    ga, gb = A.gradient(p), B.gradient(p)
    assert_array_equal(Union(A, B).gradient(p), np.where((fa <= fb)[:, None], ga, gb))
    assert_array_equal(Intersection(A, B).gradient(p), np.where((fa >= fb)[:, None], ga, gb))
    pd = p[np.abs(fa + fb) > 1e-2]
    fa, fb = A.value(pd), B.value(pd)
    assert_array_equal(Difference(A, B).gradient(pd),
                       np.where((fa >= -fb)[:, None], A.gradient(pd), -B.gradient(pd)))
    tree = Difference(Union(A, B), C)
    assert_allclose(tree.gradient(pd), central_gradient(tree, pd, eps=1e-6), atol=1e-5)


def test_nan_children_count_as_outside():
    class Domain(Field):  # NaN (outside its domain) for x > 0
        bounds = AABB(np.full(3, -1.0), np.full(3, 1.0))

        def _value(self, p):
            return np.where(p[:, 0] > 0, np.nan, -1.0)

    p = np.array([[0.5, 0.0, 0.0], [-0.5, 0.0, 0.0]])
    nan_child = Domain()
    assert_array_equal(Union(nan_child, A).value(p), [A.value(p)[0], -1.0])
    assert np.isnan(Intersection(nan_child, A).value(p)[0])
    assert_array_equal(Difference(A, nan_child).value(p)[0], A.value(p)[0])
    assert np.isnan(Union(nan_child, nan_child).value(p)[0])
    assert np.isnan(Intersection(nan_child, A).gradient(p)[0]).all()


def test_bounds():
    assert_allclose(Union(A, B).bounds.lo, [-1.5, -1.0, -1.0])
    assert_allclose(Union(A, B).bounds.hi, [1.4, 1.0, 1.0])
    assert_allclose(Intersection(A, B).bounds.lo, [-0.2, -0.7, -0.8])
    assert_allclose(Intersection(A, B).bounds.hi, [0.5, 0.9, 0.8])
    assert_array_equal(Difference(A, B).bounds.lo, A.bounds.lo)
    assert_array_equal(Difference(A, B).bounds.hi, A.bounds.hi)


# ---------------------------------------------------------------- interval lists

def _iv(rows):
    k = max(len(r) for r in rows)
    s = np.full((len(rows), max(k, 1)), np.inf)
    e = np.full_like(s, np.inf)
    for i, r in enumerate(rows):
        for j, (a, b) in enumerate(r):
            s[i, j], e[i, j] = a, b
    return Intervals(s, e)


def test_interval_algebra_by_hand():
    a = _iv([[(0, 2), (5, 7)], [(0, 1)], [], [(-np.inf, 3)]])
    b = _iv([[(1, 6)], [(1, 2)], [(4, 5)], [(1, 2), (2.5, np.inf)]])
    u = union_intervals(a, b)
    assert_array_equal(u.start, [[0], [0], [4], [-np.inf]])
    assert_array_equal(u.end, [[7], [2], [5], [np.inf]])
    i = intersection_intervals(a, b)
    assert_array_equal(i.start, [[1, 5], [np.inf, np.inf], [np.inf, np.inf], [1, 2.5]])
    assert_array_equal(i.end, [[2, 6], [np.inf, np.inf], [np.inf, np.inf], [2, 3]])
    d = difference_intervals(a, b)
    assert_array_equal(d.start, [[0, 6], [0, np.inf], [np.inf, np.inf], [-np.inf, 2]])
    assert_array_equal(d.end, [[1, 7], [1, np.inf], [np.inf, np.inf], [1, 2.5]])
    d2 = difference_intervals(b, a)
    assert_array_equal(d2.start, [[2], [1], [4], [3]])
    assert_array_equal(d2.end, [[5], [2], [5], [np.inf]])
    split = difference_intervals(_iv([[(0, 10)]]), _iv([[(2, 3), (5, 6)]]))
    assert_array_equal((split.start, split.end), ([[0, 3, 6]], [[2, 5, 10]]))


def test_tiny_spans_and_gaps_are_killed():
    a = _iv([[(0.0, 1.0), (1.0 + 1e-12, 2.0)], [(0.0, 1e-12), (3.0, 4.0)]])
    kept = union_intervals(a, tol=0.0)
    assert_array_equal(np.isfinite(kept.start).sum(axis=1), [2, 2])
    cleaned = union_intervals(a, tol=1e-9)
    assert_array_equal(cleaned.start, [[0.0], [3.0]])
    assert_array_equal(cleaned.end, [[2.0], [4.0]])
    # Touching spans of different children merge even with tol = 0.
    t = union_intervals(_iv([[(0, 1)]]), _iv([[(1, 2)]]))
    assert_array_equal((t.start, t.end), ([[0]], [[2]]))
    # Intersection of spans that only touch is empty.
    t = intersection_intervals(_iv([[(0, 1)]]), _iv([[(1, 2)]]), tol=1e-9)
    assert np.isposinf(t.start).all()


def test_node_kills_slivers_below_its_tolerance():
    # Two unit spheres overlapping by 1e-9 along x: the lens is thinner than the default tolerance.
    gap = 1e-9
    s1, s2 = sphere(1.0, center=(-1.0 + gap / 2, 0, 0)), sphere(1.0, center=(1.0 - gap / 2, 0, 0))
    o, d = np.array([[-3.0, 0.0, 0.0]]), np.array([[1.0, 0.0, 0.0]])
    node = Intersection(s1, s2)
    assert node.tol == pytest.approx(1e-7 * node.bounds.diagonal)
    assert np.isposinf(node.intervals(o, d).start).all()
    assert np.isposinf(node.intersect(o, d).t).all()
    fine = Intersection(s1, s2, tol=1e-12)
    assert np.isfinite(fine.intervals(o, d).start[0, 0])


def test_several_disjoint_spans_along_one_ray():
    o, d = np.array([[-4.0, 0.0, 0.0]]), np.array([[1.0, 0.0, 0.0]])
    two = Union(sphere(1.0, center=(-2, 0, 0)), sphere(1.0, center=(2, 0, 0)))
    iv = two.intervals(o, d)
    assert_allclose(iv.start, [[1.0, 5.0]], atol=1e-12)
    assert_allclose(iv.end, [[3.0, 7.0]], atol=1e-12)
    shell = Difference(sphere(2.0), sphere(1.0))
    iv = shell.intervals(o, d)
    assert_allclose(iv.start, [[2.0, 5.0]], atol=1e-12)
    assert_allclose(iv.end, [[3.0, 6.0]], atol=1e-12)
    # Three spans: a shell with a ball inside its hole.
    nested = Union(shell, sphere(0.5))
    iv = nested.intervals(o, d)
    assert_allclose(iv.start, [[2.0, 3.5, 5.0]], atol=1e-12)
    assert_allclose(iv.end, [[3.0, 4.5, 6.0]], atol=1e-12)
    _check_against_sampling(nested, o, d, iv)


@given(st.integers(0, 2**32 - 1))
def test_tree_intervals_match_dense_sampling(seed):
    rng = np.random.default_rng(seed)
    balls = [sphere(float(rng.uniform(0.3, 1.0)), center=rng.uniform(-0.8, 0.8, 3)) for _ in range(4)]
    tree = Difference(Union(balls[0], Intersection(balls[1], balls[2])), balls[3])
    o, d = _rays(rng, 24)
    _check_against_sampling(tree, o, d, tree.intervals(o, d))


def test_generic_children_intervals_match_dense_sampling():
    # A metaball (generic sampled intervals) in a tree with quadrics (analytic intervals).
    blob = Metaballs([[-0.6, 0, 0], [0.6, 0, 0]], [1.0, 1.0], 0.6, potential="wyvill", radius=1.2)
    tree = Difference(Union(blob, sphere(0.4, center=(0, 0.9, 0))), sphere(0.35, center=(0.6, 0, 0.3)))
    rng = np.random.default_rng(5)
    o, d = _rays(rng, 40)
    iv = tree.intervals(o, d)
    assert (np.isfinite(iv.start).sum(axis=1) >= 2).any()
    _check_against_sampling(tree, o, d, iv, root_tol=1e-7)


def test_intervals_clip_to_t_range():
    o, d = np.array([[-4.0, 0.0, 0.0]]), np.array([[1.0, 0.0, 0.0]])
    shell = Difference(sphere(2.0), sphere(1.0))
    iv = shell.intervals(o, d, t_min=2.5, t_max=5.5)
    assert_allclose(iv.start, [[2.5, 5.0]], atol=1e-12)
    assert_allclose(iv.end, [[3.0, 5.5]], atol=1e-12)


# ---------------------------------------------------------------- first hits

def _first_bracket_by_sampling(field, o, d, t_min, t_max=8.0, step=2e-3):
    """The first sampling step [ta, tb] over which the inside state changes (inf, inf if none)."""
    ts = np.arange(t_min, t_max, step)
    inside = _dense_inside(field, o, d, ts)
    change = inside[:, 1:] != inside[:, :-1]
    k = np.argmax(change, axis=1)
    has = change.any(axis=1)
    return np.where(has, ts[k], np.inf), np.where(has, ts[k + 1], np.inf)


@given(st.integers(0, 2**32 - 1))
@example(seed=1177160)  # the first span is a sliver of 2.2e-4, thinner than the sampling step
def test_intersect_is_first_sign_change(seed):
    rng = np.random.default_rng(seed)
    balls = [sphere(float(rng.uniform(0.3, 1.0)), center=rng.uniform(-0.8, 0.8, 3)) for _ in range(3)]
    tree = Difference(Union(balls[0], balls[1]), balls[2])
    o, d = _rays(rng, 24)  # every origin lies outside the tree
    h = tree.intersect(o, d)
    step = 2e-3
    ta, tb = _first_bracket_by_sampling(tree, o, d, 0.0, step=step)
    found = np.isfinite(ta)
    # A draw where the difference is empty or every ray misses it says nothing (seed 117836).
    assume(found.any())
    # Each sampled crossing is matched by a hit no later than it ...
    assert np.all(h.t[found] <= tb[found] + 1e-12)
    hit = np.isfinite(h.t)
    assert hit.sum() >= found.sum()
    # ... and every hit is a genuine entry (outside just before, inside just after) with no inside
    # sample before it, even one into a sliver thinner than a sampling step.
    x = o[hit] + h.t[hit, None] * d[hit]
    f_at, f_before, f_after = tree.value(np.concatenate([x, x - 1e-7 * d[hit], x + 1e-7 * d[hit]])).reshape(3, -1)
    assert_allclose(f_at, 0.0, atol=1e-9)
    assert np.all(f_before > 0) and np.all(f_after < 0)
    ts = np.arange(0.0, 8.0, step)
    early = ts[None, :] < h.t[:, None] - 1e-9
    assert not (_dense_inside(tree, o, d, ts) & early).any()
    # The normal is the normalised tree gradient at the hit, and it faces the incoming ray.
    assert_allclose(h.normal[hit], _unit(tree.gradient(x)), atol=1e-12)
    assert np.all(np.einsum("ij,ij->i", h.normal[hit], d[hit]) < 0)
    assert np.isnan(h.normal[~hit]).all()


def test_intersect_normals_on_carved_face_and_exit_from_inside():
    shell = Difference(sphere(2.0), sphere(1.0))
    o = np.array([[0.0, 0.0, -1.5], [0.0, 0.0, 0.0], [0.0, 0.0, -4.0]])
    d = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    h = shell.intersect(o, d)
    # On the hole's face the solid's outward normal points into the hole, towards the centre:
    # from inside the wall the ray exits there (t 0.5, +z), from the hole it meets it at t 1 (-z).
    assert_allclose(h.t, [0.5, 1.0, 2.0], atol=1e-12)
    assert_allclose(h.normal, [[0, 0, 1], [0, 0, -1], [0, 0, -1]], atol=1e-12)
    # t_min past the first hit gives the next boundary; t_max before it gives a miss.
    h = shell.intersect(o[2:], d[2:], t_min=2.5)
    assert_allclose(h.t, [3.0], atol=1e-12)
    assert_allclose(h.normal, [[0, 0, 1]], atol=1e-12)
    assert np.isposinf(shell.intersect(o[2:], d[2:], t_max=1.9).t).all()
    # A span cut by t_max is no hit: from inside the wall, t_max before the wall's exit.
    assert np.isposinf(shell.intersect(o[:1], d[:1], t_max=0.4).t).all()


def test_intersection_of_empty_bounds_misses():
    far = Intersection(sphere(1.0, center=(-5, 0, 0)), sphere(1.0, center=(5, 0, 0)))
    o, d = _rays(np.random.default_rng(0), 10, radius=8.0)
    assert np.isposinf(far.intersect(o, d).t).all()
    assert np.isposinf(far.intervals(o, d).start).all()


# ---------------------------------------------------------------- errors

def test_bad_arguments():
    with pytest.raises(ValueError, match="fields must hold at least one Field"):
        Union()
    with pytest.raises(ValueError, match="fields must hold at least one Field"):
        Intersection()
    with pytest.raises(TypeError, match=r"fields\[1\] must be a Field, got int"):
        Union(A, 3)
    with pytest.raises(TypeError, match="b must be a Field, got str"):
        Difference(A, "B")
    with pytest.raises(TypeError, match="a must be a Field, got NoneType"):
        Difference(None, A)
    with pytest.raises(ValueError, match="tol must be finite and > 0"):
        Union(A, B, tol=-1.0)
    with pytest.raises(ValueError, match="intervals must all hold the same rays"):
        union_intervals(_iv([[(0, 1)]]), _iv([[(0, 1)], [(0, 1)]]))
    with pytest.raises(ValueError, match="intervals must hold at least one Intervals"):
        intersection_intervals()
    with pytest.raises(ValueError, match="origins must have shape"):
        Union(A, B).intersect(np.zeros((2, 2)), np.zeros((2, 2)))
