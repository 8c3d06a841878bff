"""Root finding: bracketing methods (bisection, regula falsi, hybrid, Illinois), Laguerre for polynomials.

Scalar forms count their iterations (to compare methods, as the lecture does);
`illinois_many` refines many brackets at once and is what ray casting uses.
"""
from __future__ import annotations

from typing import Callable, NamedTuple

import numpy as np

__all__ = [
    "RootResult",
    "bisection",
    "regula_falsi",
    "hybrid",
    "illinois",
    "newton",
    "illinois_many",
    "laguerre",
    "laguerre_roots",
    "real_roots",
]


class RootResult(NamedTuple):
    """Outcome of a scalar root search: the root, the iterations used, whether `tol` was met."""

    root: float
    iterations: int
    converged: bool


def _bracket(f, a, b):
    fa, fb = float(f(a)), float(f(b))
    if not (np.isfinite(fa) and np.isfinite(fb)):
        raise ValueError(f"f must be finite at the bracket ends, got f(a)={fa}, f(b)={fb}")
    if fa * fb > 0:
        raise ValueError(f"[a, b] must bracket a root (f(a) and f(b) of opposite sign), got f(a)={fa}, f(b)={fb}")
    return float(a), float(b), fa, fb


def bisection(f: Callable[[float], float], a: float, b: float, *, tol: float = 1e-12, max_iter: int = 200) -> RootResult:
    """Halve the bracket [a, b] until it is shorter than `tol` (one bit per iteration)."""
    a, b, fa, fb = _bracket(f, a, b)
    if fa == 0:
        return RootResult(a, 0, True)
    if fb == 0:
        return RootResult(b, 0, True)
    for it in range(1, max_iter + 1):
        m = 0.5 * (a + b)
        fm = float(f(m))
        if fm == 0 or abs(b - a) < tol:
            return RootResult(m, it, True)
        if (fm < 0) == (fa < 0):
            a, fa = m, fm
        else:
            b, fb = m, fm
    return RootResult(0.5 * (a + b), max_iter, False)


def _secant_point(x0, f0, x1, f1):
    return (x0 * f1 - x1 * f0) / (f1 - f0)


def regula_falsi(f, a, b, *, tol: float = 1e-12, max_iter: int = 200) -> RootResult:
    """False position: x2 = (x0 f1 - x1 f0) / (f1 - f0); keeps the sub-bracket with the sign change.

    Converged when |f(x)| <= tol or the step is below `tol`. On a convex or
    concave stretch one end-point is retained forever and convergence becomes
    linear; the Illinois method fixes exactly that.
    """
    a, b, fa, fb = _bracket(f, a, b)
    x_prev = a
    for it in range(1, max_iter + 1):
        x = _secant_point(a, fa, b, fb)
        fx = float(f(x))
        if abs(fx) <= tol or abs(x - x_prev) <= tol:
            return RootResult(x, it, True)
        if (fx < 0) == (fa < 0):
            a, fa = x, fx
        else:
            b, fb = x, fx
        x_prev = x
    return RootResult(x, max_iter, False)


def hybrid(f, a, b, *, tol: float = 1e-12, max_iter: int = 200) -> RootResult:
    """Per iteration one bisection and one regula-falsi step; keep the smaller bracket (lecture).

    Each iteration costs two evaluations of `f`; iterations are counted as in the lecture.
    """
    a, b, fa, fb = _bracket(f, a, b)
    x = a
    for it in range(1, max_iter + 1):
        m = 0.5 * (a + b)
        fm = float(f(m))
        x = _secant_point(a, fa, b, fb)
        fx = float(f(x))
        if abs(fx) <= tol or abs(fm) <= tol or abs(b - a) <= tol:
            return RootResult(x if abs(fx) <= abs(fm) else m, it, True)
        # Brackets from each step; keep the shorter one.
        ba = (a, fa, m, fm) if (fm < 0) != (fa < 0) else (m, fm, b, fb)
        bb = (a, fa, x, fx) if (fx < 0) != (fa < 0) else (x, fx, b, fb)
        a, fa, b, fb = ba if abs(ba[2] - ba[0]) <= abs(bb[2] - bb[0]) else bb
        if a > b:
            a, fa, b, fb = b, fb, a, fa
    return RootResult(x, max_iter, False)


def illinois(f, a, b, *, tol: float = 1e-12, max_iter: int = 200, gamma: float = 0.5) -> RootResult:
    """The Illinois method: regula falsi that scales the retained end-point's value.

    With bracket (x0, f0; x1, f1), x0 the older end: x2 = (x0 f1 - x1 f0)/(f1 - f0).
    If sign(f2) != sign(f1) the new bracket is (x1, f1; x2, f2) (unmodified step);
    otherwise x0 is retained and its value scaled: (x0, gamma f0; x2, f2), and
    again by gamma (gamma^2, gamma^3, ...) for every further retention.

    Parameters
    ----------
    f : callable
        Scalar function.
    a, b : float
        A bracket: f(a) and f(b) of opposite sign.
    tol : float, default 1e-12
        Converged when |f(x)| <= tol or the step is below tol.
    max_iter : int, default 200
    gamma : float, default 0.5
        Scale of the retained end-point's value (0.5 is Illinois).
    """
    x0, x1, f0, f1 = _bracket(f, a, b)
    if f0 == 0:
        return RootResult(x0, 0, True)
    if f1 == 0:
        return RootResult(x1, 0, True)
    x2 = x1
    for it in range(1, max_iter + 1):
        x2_prev = x2
        x2 = _secant_point(x0, f0, x1, f1)
        f2 = float(f(x2))
        if abs(f2) <= tol or abs(x2 - x2_prev) <= tol:
            return RootResult(x2, it, True)
        if (f2 < 0) != (f1 < 0):
            x0, f0 = x1, f1  # unmodified step: x1 becomes the older end
        else:
            f0 = gamma * f0  # x0 retained: scale its value again (gamma^k)
        x1, f1 = x2, f2
    return RootResult(x2, max_iter, False)


def newton(f, df, x0: float, *, tol: float = 1e-12, max_iter: int = 50) -> RootResult:
    """Newton's method (open, needs the derivative); may diverge, kept for comparison."""
    x = float(x0)
    for it in range(1, max_iter + 1):
        d = float(df(x))
        if d == 0 or not np.isfinite(d):
            return RootResult(x, it, False)
        step = float(f(x)) / d
        x -= step
        if not np.isfinite(x):
            return RootResult(x, it, False)
        if abs(step) <= tol:
            return RootResult(x, it, True)
    return RootResult(x, max_iter, False)


def illinois_many(
    f: Callable[[np.ndarray, np.ndarray], np.ndarray],
    a: np.ndarray,
    b: np.ndarray,
    fa: np.ndarray,
    fb: np.ndarray,
    *,
    xtol: float = 1e-10,
    max_iter: int = 60,
    gamma: float = 0.5,
) -> np.ndarray:
    """Refine many brackets at once with the Illinois method.

    Parameters
    ----------
    f : callable
        ``f(x, index)`` evaluates the function of brackets ``index`` (int array)
        at abscissae ``x`` (same length) and returns their values.
    a, b : (M,) float
        Bracket ends; ``fa``, ``fb`` their values, of opposite sign (or zero).
    xtol : float, default 1e-10
        A bracket is done when it is shorter than ``xtol`` or its value is 0.
    max_iter : int, default 60

    Returns
    -------
    (M,) float
        The roots. Only still-open brackets are evaluated in each iteration.
    """
    x0 = np.array(a, dtype=np.float64, copy=True)
    x1 = np.array(b, dtype=np.float64, copy=True)
    f0 = np.array(fa, dtype=np.float64, copy=True)
    f1 = np.array(fb, dtype=np.float64, copy=True)
    root = np.where(f0 == 0, x0, x1)
    active = np.flatnonzero((f0 != 0) & (f1 != 0) & (np.abs(x1 - x0) > xtol))
    for _ in range(max_iter):
        if active.size == 0:
            break
        a0, a1, g0, g1 = x0[active], x1[active], f0[active], f1[active]
        denom = g1 - g0
        x2 = np.where(denom != 0, (a0 * g1 - a1 * g0) / np.where(denom != 0, denom, 1.0), 0.5 * (a0 + a1))
        g2 = np.asarray(f(x2, active), dtype=np.float64)
        flip = (g2 < 0) != (g1 < 0)
        x0[active] = np.where(flip, a1, a0)
        f0[active] = np.where(flip, g1, gamma * g0)
        x1[active] = x2
        f1[active] = g2
        root[active] = x2
        done = (g2 == 0) | (np.abs(x2 - np.where(flip, a1, a0)) <= xtol) | (np.abs(x2 - a1) <= 0.25 * xtol)
        active = active[~done]
    return root


# ---------------------------------------------------------------- polynomials

def _horner3(c: np.ndarray, x: complex):
    """P(x), P'(x), P''(x) for coefficients `c`, highest degree first."""
    p, dp, ddp = c[0], 0j, 0j
    for coef in c[1:]:
        ddp = ddp * x + 2 * dp
        dp = dp * x + p
        p = p * x + coef
    return p, dp, ddp


def laguerre(coefficients, x0: complex = 0j, *, tol: float = 1e-14, max_iter: int = 100) -> tuple[complex, int]:
    """One root of a polynomial by Laguerre's method, from start `x0`, in complex arithmetic.

    a = n / (G +- sqrt((n-1)(nH - G^2))), G = P'/P, H = G^2 - P''/P, the sign
    chosen so that |a| is smallest; x <- x - a. Returns (root, iterations).
    """
    c = np.asarray(coefficients, dtype=np.complex128)
    n = c.size - 1
    x = complex(x0)
    for it in range(1, max_iter + 1):
        p, dp, ddp = _horner3(c, x)
        if p == 0:
            return x, it
        g = dp / p
        h = g * g - ddp / p
        sq = np.sqrt((n - 1) * (n * h - g * g))
        den = g + sq if abs(g + sq) >= abs(g - sq) else g - sq
        # A zero denominator (flat spot): take a bounded step in a fixed direction.
        a = n / den if den != 0 else (1 + abs(x)) * np.exp(1j * it)
        x_new = x - a
        if abs(a) <= tol * max(1.0, abs(x_new)):
            return x_new, it
        # Break limit cycles (Numerical Recipes): every 10th step take a fractional one.
        x = x_new if it % 10 else x - a * (0.5 + 0.25 * (it % 3))
    return x, max_iter


def laguerre_roots(coefficients, *, polish: bool = True, tol: float = 1e-14) -> np.ndarray:
    """All complex roots of a polynomial, highest-degree coefficient first (as `numpy.roots`).

    Laguerre's method finds one root, it is divided out (deflation by synthetic
    division), the next is found on the smaller polynomial, and so on; each root
    is then polished by Laguerre on the full polynomial to undo deflation error.

    Raises
    ------
    ValueError
        If the coefficients are not finite or all zero.
    """
    c = np.atleast_1d(np.asarray(coefficients, dtype=np.complex128))
    if c.ndim != 1 or not np.isfinite(c).all():
        raise ValueError(f"coefficients must be a finite 1-D sequence, got {coefficients!r}")
    nz = np.flatnonzero(c != 0)
    if nz.size == 0:
        raise ValueError("coefficients must not all be zero")
    c = c[nz[0]:]
    # Trailing zeros are roots at 0.
    n_zero = c.size - 1 - int(np.flatnonzero(c != 0)[-1])
    if n_zero:
        c = c[: c.size - n_zero]
    roots = [0j] * n_zero
    work = c / c[0]
    while work.size > 1:
        if work.size == 2:
            r = -work[1] / work[0]
        else:
            r, _ = laguerre(work, 0j, tol=tol)
        # Synthetic division by (x - r).
        q = np.empty(work.size - 1, dtype=np.complex128)
        acc = 0j
        for i in range(work.size - 1):
            acc = acc * r + work[i]
            q[i] = acc
        roots.append(r)
        work = q
    out = np.array(roots, dtype=np.complex128)
    if polish and c.size > 2:
        for i in range(out.size):
            if out[i] != 0 or i >= n_zero:
                out[i], _ = laguerre(c, out[i], tol=tol, max_iter=20)
    return out


def real_roots(coefficients, *, imag_tol: float = 1e-7) -> np.ndarray:
    """Sorted real roots of a polynomial (Laguerre), those whose imaginary part is below
    `imag_tol` relative to their size."""
    r = laguerre_roots(coefficients)
    keep = np.abs(r.imag) <= imag_tol * np.maximum(1.0, np.abs(r))
    return np.sort(r[keep].real)


# ---------------------------------------------------------------- many polynomials at once (numba)

import cmath as _cmath  # noqa: E402

from numba import njit as _njit, prange as _prange  # noqa: E402

# Limit-cycle breaking fractions of Numerical Recipes' `laguer` (one fractional step every _LAG_MT).
_LAG_FRAC = np.array([0.0, 0.5, 0.25, 0.75, 0.13, 0.38, 0.62, 0.88, 1.0])
_LAG_MT = 10
_LAG_EPS = 2.220446049250313e-16


@_njit(cache=True, nogil=True, inline="always")
def _cabs1(z):
    """|re| + |im|: within a factor sqrt(2) of |z|, without hypot (the hot loop's costliest call)."""
    return abs(z.real) + abs(z.imag)


@_njit(cache=True, nogil=True)
def _laguer_nb(c, deg, x, max_iter, frac):
    """Laguerre's method on the polynomial c[0:deg+1] (highest first) from x.

    Stops when |P(x)| is within the round-off bound of its Horner evaluation
    (Numerical Recipes' criterion), when the step no longer changes x, or after
    max_iter steps.
    """
    n = deg
    for it in range(1, max_iter + 1):
        b = c[0]
        d = 0j
        f = 0j
        abx = _cabs1(x)
        err = _cabs1(b)
        for j in range(1, deg + 1):
            f = x * f + d
            d = x * d + b
            b = x * b + c[j]
            err = _cabs1(b) + abx * err
        # The 1-norm bounds overestimate |.| by at most sqrt(2) each: 4 eps keeps the test conservative.
        if _cabs1(b) <= 4.0 * _LAG_EPS * err:
            return x
        g = d / b
        g2 = g * g
        h = g2 - 2.0 * f / b
        sq = _cmath.sqrt((n - 1) * (n * h - g2))
        gp = g + sq
        gm = g - sq
        ap = gp.real * gp.real + gp.imag * gp.imag
        am = gm.real * gm.real + gm.imag * gm.imag
        if ap < am:
            gp = gm
            ap = am
        if ap > 0.0:
            dx = n / gp
        else:
            dx = (1.0 + abx) * complex(np.cos(float(it)), np.sin(float(it)))
        x1 = x - dx
        if x1 == x:
            return x
        if it % _LAG_MT != 0:
            x = x1
        else:
            x = x - dx * frac[(it // _LAG_MT) % frac.size]
    return x


@_njit(cache=True, nogil=True, parallel=True)
def _laguerre_roots_many_nb(c, polish, max_iter, frac):
    m, n1 = c.shape
    n = n1 - 1
    out = np.full((m, n), complex(np.nan, np.nan))
    # Per-row scratch allocated once: allocation inside a prange loop serialises on the allocator.
    fulls = np.empty((m, n1), dtype=np.complex128)
    works = np.empty((m, n1), dtype=np.complex128)
    for i in _prange(m):
        lead = -1
        for j in range(n1):
            if c[i, j] != 0:
                lead = j
                break
        if lead < 0 or lead == n:
            continue  # all zero, or a non-zero constant: no roots
        deg = n - lead
        full = fulls[i]
        work = works[i]
        for j in range(deg + 1):
            full[j] = c[i, lead + j] / c[i, lead]
            work[j] = full[j]
        for k in range(deg):
            cur = deg - k
            if cur == 1:
                r = -work[1] / work[0]
            else:
                r = _laguer_nb(work, cur, 0j, max_iter, frac)
            # Deflate: synthetic division of work[0:cur+1] by (x - r).
            acc = 0j
            for j in range(cur):
                acc = acc * r + work[j]
                work[j] = acc
            out[i, k] = r
        if polish and deg > 1:
            for k in range(deg):
                out[i, k] = _laguer_nb(full, deg, out[i, k], max_iter, frac)
    return out


def laguerre_roots_many(coefficients, *, polish: bool = True, max_iter: int = 80) -> np.ndarray:
    """All complex roots of many polynomials at once (Laguerre with deflation, numba, parallel).

    Parameters
    ----------
    coefficients : (M, n+1) float or complex
        One polynomial per row, highest-degree coefficient first (as `numpy.roots`),
        degree n >= 1.
    polish : bool, default True
        Polish every deflated root by Laguerre on the full polynomial, which undoes
        the error deflation accumulates.
    max_iter : int, default 80
        Laguerre steps per root (a fractional step every 10th breaks limit cycles).

    Returns
    -------
    (M, n) complex
        The roots of each row in the order found (small ones first, from the
        start value 0). A row whose leading coefficients are zero has a lower
        degree; its missing roots are NaN (all NaN for an all-zero row).

    Raises
    ------
    ValueError
        If `coefficients` is not a finite (M, n+1) array with n >= 1.

    Notes
    -----
    Each step is a = n / (G +- sqrt((n-1)(nH - G^2))), G = P'/P, H = G^2 - P''/P,
    with the sign that makes |a| smallest, x <- x - a; it stops when |P(x)| is
    below the round-off bound of its evaluation. Simple roots come out to
    machine precision; a root of multiplicity k only to about eps^(1/k).

    References
    ----------
    Press et al., Numerical Recipes, 2nd ed., section 9.5 (`laguer`, `zroots`).
    """
    try:
        c = np.asarray(coefficients)
    except Exception as exc:  # pragma: no cover - numpy raises many kinds here
        raise TypeError(f"coefficients must be an array of numbers, got {type(coefficients).__name__}") from exc
    if not (np.issubdtype(c.dtype, np.number) or c.dtype == bool):
        raise TypeError(f"coefficients must be an array of numbers, got dtype {c.dtype}")
    if c.ndim != 2 or c.shape[1] < 2:
        raise ValueError(f"coefficients must have shape (M, n+1) with n >= 1, got {c.shape}")
    c = np.ascontiguousarray(c, dtype=np.complex128)
    if not np.isfinite(c).all():
        bad = int(np.flatnonzero(~np.isfinite(c).all(axis=1))[0])
        raise ValueError(f"coefficients must be finite, got NaN or inf in row {bad}")
    if isinstance(max_iter, bool) or not isinstance(max_iter, (int, np.integer)) or max_iter < 1:
        raise ValueError(f"max_iter must be an integer >= 1, got {max_iter!r}")
    if c.shape[0] == 0:
        return np.empty((0, c.shape[1] - 1), dtype=np.complex128)
    return _laguerre_roots_many_nb(c, bool(polish), int(max_iter), _LAG_FRAC)


__all__ += ["laguerre_roots_many"]
