"""Root finding: Laguerre (one and many polynomials) against known roots and numpy.roots; bracketing methods."""
import numpy as np
import pytest
from numpy.testing import assert_allclose
from scipy.optimize import linear_sum_assignment

from reconstruction.roots import (bisection, hybrid, illinois, illinois_many, laguerre_roots, laguerre_roots_many,
                                  newton, real_roots, regula_falsi)

EPS = np.finfo(float).eps


def _match(found, truth):
    """Distances between `found` and `truth` roots paired optimally (roots have no natural order)."""
    found, truth = np.asarray(found), np.asarray(truth)
    D = np.abs(found[:, None] - truth[None, :])
    i, j = linear_sum_assignment(D)
    assert i.size == truth.size
    return D[i, j]


# ---------------------------------------------------------------- Laguerre, one polynomial

KNOWN = [
    # (roots, tolerance): simple roots come out to round-off of their size times the conditioning
    # (here below 1e-12); a double root only to about sqrt(eps) ~ 1.5e-8 (a perturbation of the
    # coefficients by eps moves it by sqrt(eps)), so its tolerance is 10 sqrt(eps).
    (np.array([1.0, 2.0, 3.0]), 1e-12),
    (np.array([-2.0, 0.5, 1j, -1j]), 1e-12),
    (np.array([1 + 2j, 1 - 2j, -3.0, 4.0, 0.25]), 1e-12),
    (np.array([0.0, 0.0, 5.0]), 1e-12),
    (np.array([1.0, 1.0, -2.0]), 10 * np.sqrt(EPS)),
    (np.array([1.0, 1.0, 3.0, 2j, -2j]), 10 * np.sqrt(EPS)),
]


@pytest.mark.parametrize("roots, tol", KNOWN, ids=[str(len(r)) + ("d" if t > 1e-10 else "") for r, t in KNOWN])
def test_laguerre_roots_finds_known_roots(roots, tol):
    coeffs = np.poly(roots)
    found = laguerre_roots(coeffs)
    assert found.size == roots.size
    assert (_match(found, roots) <= tol * np.maximum(1.0, np.abs(roots))).all()


def test_laguerre_roots_keeps_the_coefficient_scale_out():
    found = laguerre_roots(7.5 * np.poly([2.0, -1.0, 0.5]))
    assert_allclose(np.sort(found.real), [-1.0, 0.5, 2.0], atol=1e-13)
    assert_allclose(found.imag, 0.0, atol=1e-13)


def test_real_roots_drops_the_complex_pair():
    assert_allclose(real_roots(np.poly([3.0, -1.0, 1 + 1j, 1 - 1j])), [-1.0, 3.0], atol=1e-12)


def test_laguerre_roots_rejects_bad_coefficients():
    with pytest.raises(ValueError, match="coefficients must not all be zero"):
        laguerre_roots([0.0, 0.0])
    with pytest.raises(ValueError, match="coefficients must be a finite 1-D sequence"):
        laguerre_roots([1.0, np.nan])


# ---------------------------------------------------------------- Laguerre, many polynomials

@pytest.mark.parametrize("roots, tol", [k for k in KNOWN if k[0].size == 5] + [(np.array([1.0, 2, 3, 4, 5]), 1e-11)])
def test_laguerre_roots_many_finds_known_roots(roots, tol):
    c = np.poly(roots)
    out = laguerre_roots_many(np.stack([c, -3.0 * c]))
    for row in out:
        assert (_match(row, roots) <= tol * np.maximum(1.0, np.abs(roots))).all()


@pytest.mark.parametrize("degree", [2, 3, 4, 6])
def test_laguerre_roots_many_agrees_with_numpy_roots(degree):
    rng = np.random.default_rng(degree)
    c = rng.normal(size=(300, degree + 1))
    out = laguerre_roots_many(c)
    assert out.shape == (300, degree)
    worst = 0.0
    for i in range(c.shape[0]):
        ref = np.roots(c[i])
        worst = max(worst, float((_match(out[i], ref) / np.maximum(1.0, np.abs(ref))).max()))
    # Random Gaussian coefficients give well separated roots (condition numbers below ~1e4 here): both
    # solvers are then within 1e4 eps of the truth, so they agree to 1e-10.
    assert worst < 1e-10


def test_laguerre_roots_many_residuals_are_at_round_off():
    rng = np.random.default_rng(9)
    c = rng.normal(size=(500, 5)) + 1j * rng.normal(size=(500, 5))
    r = laguerre_roots_many(c)
    res = np.abs(np.stack([np.polyval(c[i], r[i]) for i in range(500)]))
    # Bound of Horner's round-off: sum |c_k| |x|^k times a few eps.
    bound = np.stack([np.polyval(np.abs(c[i]), np.abs(r[i])) for i in range(500)]) * 64 * EPS
    assert (res <= bound).all()


def test_laguerre_roots_many_lower_degree_rows_and_zero_rows():
    c = np.array([[0.0, 1.0, -3.0, 2.0], [0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 4.0], [1.0, 0.0, 0.0, 0.0]])
    out = laguerre_roots_many(c)
    assert_allclose(np.sort(out[0, :2].real), [1.0, 2.0], atol=1e-14)
    assert np.isnan(out[0, 2])  # degree 2 in a degree-3 array: the missing root is NaN
    assert np.isnan(out[1]).all() and np.isnan(out[2]).all()
    assert_allclose(out[3], 0.0, atol=0)  # x^3: a triple root at 0, found exactly
    assert laguerre_roots_many(np.empty((0, 5))).shape == (0, 4)


@pytest.mark.parametrize(
    "c, kwargs, err, match",
    [
        (np.ones(5), {}, ValueError, r"coefficients must have shape \(M, n\+1\) with n >= 1, got \(5,\)"),
        (np.ones((3, 1)), {}, ValueError, r"coefficients must have shape \(M, n\+1\)"),
        (np.array([[1.0, np.inf]]), {}, ValueError, "coefficients must be finite, got NaN or inf in row 0"),
        (np.array([["a", "b"]]), {}, TypeError, "coefficients must be an array of numbers"),
        (np.ones((2, 3)), {"max_iter": 0}, ValueError, "max_iter must be an integer >= 1"),
    ],
)
def test_laguerre_roots_many_rejects_bad_input(c, kwargs, err, match):
    with pytest.raises(err, match=match):
        laguerre_roots_many(c, **kwargs)


# ---------------------------------------------------------------- bracketing methods

def test_illinois_beats_regula_falsi_on_a_convex_function():
    # f(x) = exp(x) - 2 on [0, 3]: convex and increasing, so regula falsi keeps the end-point 3
    # forever and converges linearly; Illinois halves the retained value and converges superlinearly.
    f = lambda x: np.exp(x) - 2.0  # noqa: E731
    rf, il = regula_falsi(f, 0.0, 3.0), illinois(f, 0.0, 3.0)
    assert il.converged and rf.converged
    assert_allclose(il.root, np.log(2.0), atol=1e-12)
    assert il.iterations < rf.iterations / 4


def test_illinois_beats_regula_falsi_on_a_concave_function():
    # f(x) = log(x) on [0.2, 5]: concave, regula falsi retains the end-point 0.2.
    f = np.log
    rf, il = regula_falsi(f, 0.2, 5.0), illinois(f, 0.2, 5.0)
    assert il.converged and rf.converged
    assert_allclose(il.root, 1.0, atol=1e-12)
    assert il.iterations < rf.iterations / 2


def test_hybrid_and_bisection_converge_to_the_same_root():
    f = lambda x: x**3 - 2 * x - 5  # noqa: E731  (Wallis' cubic, root 2.0945514815423265)
    for method in (bisection, hybrid, illinois, regula_falsi):
        r = method(f, 2.0, 3.0)
        assert r.converged
        assert_allclose(r.root, 2.0945514815423265, atol=1e-11)
    assert bisection(f, 2.0, 3.0).iterations >= 35  # one bit per iteration: log2(1 / 1e-12) ~ 40


@pytest.mark.parametrize(
    "f, df, x0, a, b",
    [
        (np.arctan, lambda x: 1.0 / (1.0 + x * x), 2.0, -2.0, 3.0),  # overshoots further each step
        (np.cbrt, lambda x: 1.0 / (3.0 * np.cbrt(x) ** 2), 0.5, -1.0, 2.0),  # x <- -2 x
    ],
    ids=["atan", "cbrt"],
)
def test_newton_diverges_where_bracketing_converges(f, df, x0, a, b):
    nw = newton(f, df, x0, max_iter=50)
    assert not nw.converged
    assert not np.isfinite(nw.root) or abs(nw.root) > 1e3
    for method in (bisection, illinois):
        r = method(f, a, b)
        assert r.converged
        assert abs(r.root) < 1e-9


def test_newton_converges_quadratically_near_a_simple_root():
    r = newton(lambda x: x * x - 2.0, lambda x: 2.0 * x, 1.0)
    assert r.converged and r.iterations <= 7
    assert_allclose(r.root, np.sqrt(2.0), rtol=1e-15)


def test_illinois_many_agrees_with_scalar_illinois():
    rng = np.random.default_rng(4)
    c = rng.uniform(0.1, 20.0, size=200)
    a = np.zeros(200)
    b = np.full(200, 3.0)

    def f(x, idx):
        return x**3 + x - c[idx]

    many = illinois_many(f, a, b, f(a, np.arange(200)), f(b, np.arange(200)), xtol=1e-13)
    scalar = np.array([illinois(lambda x, ci=ci: x**3 + x - ci, 0.0, 3.0, tol=1e-13).root for ci in c])
    assert_allclose(many, scalar, atol=1e-11)
    assert_allclose(many**3 + many - c, 0.0, atol=1e-10)


def test_illinois_many_handles_a_root_at_an_end():
    def f(x, idx):
        return x - 1.0

    r = illinois_many(f, np.array([1.0, 0.0]), np.array([2.0, 1.0]), np.array([0.0, -1.0]), np.array([1.0, 0.0]))
    assert_allclose(r, [1.0, 1.0])


@pytest.mark.parametrize("method", [bisection, regula_falsi, hybrid, illinois])
def test_bracketing_methods_reject_a_non_bracket(method):
    with pytest.raises(ValueError, match=r"\[a, b\] must bracket a root"):
        method(lambda x: x * x + 1.0, -1.0, 1.0)
    with pytest.raises(ValueError, match="f must be finite at the bracket ends"), np.errstate(divide="ignore"):
        method(np.log, 0.0, 2.0)
