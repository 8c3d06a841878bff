"""Superquadrics with |x|^p (superellipsoid, superhyperboloid, supertoroid) and the ratioquadric.

All are Fields with f < 0 inside, f > 0 outside and analytic, outward
gradients; rays are intersected by the generic sampling + Illinois marcher.
"""
from __future__ import annotations

import numpy as np
from numba import njit, prange

from .._validate import as_vector, positive
from .base import AABB, Field
from .quadrics import as_aabb

__all__ = ["Superellipsoid", "Superhyperboloid", "Supertoroid", "Ratioquadric", "pseudo_power"]


_PLUS = np.array([1.0, 1.0, 1.0])
_MINUS_Z = np.array([1.0, 1.0, -1.0])


def _positive_vector(x, *, name: str) -> np.ndarray:
    v = as_vector(x, name=name)
    if not np.all(v > 0):
        raise ValueError(f"{name} must be > 0, got {v.tolist()}")
    v.setflags(write=False)
    return v


# Kernels. A power of |u| whose derivative does not exist at u = 0 (exponent <= 1) gets derivative 0
# there: finite, and the mean of the one-sided slopes where the function is symmetric.

@njit(cache=True, nogil=True, inline="always")
def _apow(u, p):
    """|u|^p, by multiplication for the common exponents (pow costs ~10 of them)."""
    a = abs(u)
    if p == 2.0:
        return a * a
    if p == 1.0:
        return a
    if p == 3.0:
        return a * a * a
    if p == 4.0:
        a2 = a * a
        return a2 * a2
    if p == 0.5:
        return np.sqrt(a)
    return a ** p


@njit(cache=True, nogil=True, inline="always")
def _dpow1(u, p):
    """d|u|^p / du = p sign(u) |u|^(p-1), 0 at u = 0."""
    if u == 0.0:
        return 0.0
    g = p * _apow(u, p - 1.0)
    return g if u > 0.0 else -g


@njit(cache=True, nogil=True, parallel=True)
def _sum_of_powers_nb(p, axes, exps, signs):
    """sum_k signs_k |p_k / axes_k|^exps_k - 1 (superellipsoid: signs 1, 1, 1; superhyperboloid: 1, 1, -1)."""
    n = p.shape[0]
    out = np.empty(n)
    for i in prange(n):
        f = -1.0
        for k in range(3):
            f += signs[k] * _apow(p[i, k] / axes[k], exps[k])
        out[i] = f
    return out


@njit(cache=True, nogil=True, parallel=True)
def _sum_of_powers_gradient_nb(p, axes, exps, signs):
    n = p.shape[0]
    out = np.empty((n, 3))
    for i in prange(n):
        for k in range(3):
            out[i, k] = signs[k] * _dpow1(p[i, k] / axes[k], exps[k]) / axes[k]
    return out


@njit(cache=True, nogil=True, parallel=True)
def _supertoroid_nb(p, axes, exps, q, r, d, e, want_gradient):
    """Value |d - s|^r + |z/c|^p - e^2 with s = (|x/a|^m + |y/b|^n)^q, and (optionally) its gradient."""
    n = p.shape[0]
    val = np.empty(n)
    grad = np.empty((n if want_gradient else 0, 3))
    for i in prange(n):
        ux = p[i, 0] / axes[0]
        uy = p[i, 1] / axes[1]
        uz = p[i, 2] / axes[2]
        S = _apow(ux, exps[0]) + _apow(uy, exps[1])
        s = _apow(S, q)
        val[i] = _apow(d - s, r) + _apow(uz, exps[2]) - e * e
        if want_gradient:
            # d/ds |d - s|^r = -(d|w|^r/dw at w = d - s); ds/dS = q S^(q-1), 0 on the axis.
            outer = -_dpow1(d - s, r) * _dpow1(S, q)
            grad[i, 0] = outer * _dpow1(ux, exps[0]) / axes[0]
            grad[i, 1] = outer * _dpow1(uy, exps[1]) / axes[1]
            grad[i, 2] = _dpow1(uz, exps[2]) / axes[2]
    return val, grad


@njit(cache=True, nogil=True, parallel=True)
def _ratioquadric_nb(p, axes, exps, want_gradient):
    """Value sum_k [g_pk(min(u_k, 1)) + pk max(u_k - 1, 0)] - 1, u_k = |p_k / axes_k|, and its gradient."""
    n = p.shape[0]
    val = np.empty(n)
    grad = np.empty((n if want_gradient else 0, 3))
    for i in prange(n):
        f = -1.0
        for k in range(3):
            x = p[i, k] / axes[k]
            a = abs(x)
            pk = exps[k]
            if a < 1.0:
                den = pk + (1.0 - pk) * a
                f += a / den
                slope = pk / (den * den)
            else:
                f += 1.0 + pk * (a - 1.0)
                slope = pk
            if want_gradient:
                g = slope / axes[k]
                grad[i, k] = g if x > 0.0 else (-g if x < 0.0 else 0.0)
        val[i] = f
    return val, grad


def pseudo_power(x: np.ndarray, p: float) -> np.ndarray:
    """The pseudo-power g_p(x) = x / (p + (1 - p) x) of the ratioquadrics (for x in [0, 1]).

    g_p(0) = 0, g_p(1) = 1, increasing on [0, 1] for every p > 0; g_1(x) = x.
    For p > 1 it has a pole at x = p / (p - 1) > 1, so callers keep x in [0, 1].
    """
    return x / (p + (1.0 - p) * x)


def _hull(half: np.ndarray) -> AABB:
    """The tight box [-half, half] padded by 1e-6 of its largest half-extent: the surface touches the
    tight box, and the marcher's first sample must be strictly outside (f > 0) to see it enter."""
    h = np.asarray(half, dtype=np.float64) + 1e-6 * float(np.max(half))
    return AABB(-h, h)


def _marcher_step(bounds: AABB, thinnest: float) -> float:
    # At least 32 samples across the thinnest full extent, and 256 along the diagonal.
    return min(bounds.diagonal / 256.0, thinnest / 16.0)


class Superellipsoid(Field):
    """Superellipsoid |x/a|^p + |y/b|^q + |z/c|^r - 1 (f < 0 inside).

    Parameters
    ----------
    semi_axes : (3,) float, default (1, 1, 1)
        (a, b, c), each > 0: the extents along x, y, z.
    exponents : (3,) float, default (2, 2, 2)
        (p, q, r), each > 0. 2 gives the ellipsoid; large values a rounded box;
        1 the octahedron; below 1 a star with concave faces (cusps at the tips).
        Useful range 0.3 - 10.

    Raises
    ------
    ValueError
        If a semi-axis or an exponent is not > 0.

    Notes
    -----
    df/dx = p sign(x) |x/a|^(p-1) / a; it is taken as 0 at x = 0, where for
    p <= 1 it does not exist. Bounds: the tight box [-a, a] x [-b, b] x [-c, c], padded by
    1e-6 max(a, b, c) so that the surface does not touch it.
    """

    def __init__(self, semi_axes=(1.0, 1.0, 1.0), exponents=(2.0, 2.0, 2.0)):
        self.semi_axes = _positive_vector(semi_axes, name="semi_axes")
        self.exponents = _positive_vector(exponents, name="exponents")
        self.bounds = _hull(self.semi_axes)

    def __repr__(self) -> str:
        return f"Superellipsoid(semi_axes={self.semi_axes.tolist()}, exponents={self.exponents.tolist()})"

    @property
    def ray_step(self) -> float:
        return _marcher_step(self.bounds, 2.0 * float(self.semi_axes.min()))

    def _value(self, p):
        return _sum_of_powers_nb(p, self.semi_axes, self.exponents, _PLUS)

    def _gradient(self, p):
        return _sum_of_powers_gradient_nb(p, self.semi_axes, self.exponents, _PLUS)


class Superhyperboloid(Field):
    """Superhyperboloid of one sheet |x/a|^p + |y/b|^q - |z/c|^r - 1 about the z axis (f < 0 inside),
    clipped by an explicit box.

    Parameters
    ----------
    semi_axes : (3,) float, default (1, 1, 1)
        (a, b, c), each > 0; (a, b) are the waist's extents at z = 0.
    exponents : (3,) float, default (2, 2, 2)
        (p, q, r), each > 0; (2, 2, 2) is the hyperboloid x^2 + y^2 - z^2 = 1.
    bounds : AABB or (lo, hi) or None, default None
        Clip box (the generic marcher only looks inside it). None gives |z| <= c
        and x, y tight around the surface there: |x| <= a 2^(1/p), |y| <= b 2^(1/q).

    Raises
    ------
    ValueError
        If a semi-axis or an exponent is not > 0, or `bounds` is bad.
    """

    def __init__(self, semi_axes=(1.0, 1.0, 1.0), exponents=(2.0, 2.0, 2.0), *, bounds=None):
        self.semi_axes = _positive_vector(semi_axes, name="semi_axes")
        self.exponents = _positive_vector(exponents, name="exponents")
        if bounds is None:
            a, b, c = self.semi_axes
            p, q, _ = self.exponents
            half = np.array([a * 2.0 ** (1.0 / p), b * 2.0 ** (1.0 / q), c])
            self.bounds = AABB(-half, half)
        else:
            self.bounds = as_aabb(bounds)

    def __repr__(self) -> str:
        return (f"Superhyperboloid(semi_axes={self.semi_axes.tolist()}, exponents={self.exponents.tolist()}, "
                f"bounds=({self.bounds.lo.tolist()}, {self.bounds.hi.tolist()}))")

    @property
    def ray_step(self) -> float:
        return _marcher_step(self.bounds, 2.0 * float(self.semi_axes[:2].min()))

    def _value(self, p):
        return _sum_of_powers_nb(p, self.semi_axes, self.exponents, _MINUS_Z)

    def _gradient(self, p):
        return _sum_of_powers_gradient_nb(p, self.semi_axes, self.exponents, _MINUS_Z)


class Supertoroid(Field):
    """Supertoroid |d - (|x/a|^m + |y/b|^n)^q|^r + |z/c|^p - e^2 about the z axis (f < 0 inside).

    The lecture's form, with |.| on every power. With m = n = p = r = 2, q = 1/2
    and a = b = c = 1 it is the torus of ring radius d and tube radius e.

    Parameters
    ----------
    semi_axes : (3,) float, default (1, 1, 1)
        (a, b, c), each > 0: scales of x, y, z.
    exponents : (3,) float, default (2, 2, 2)
        (m, n, p), each > 0: the powers of |x/a|, |y/b| and |z/c|. m = n = 2 gives
        a round ring, larger values a squarer one; p shapes the tube's profile.
    q : float, default 0.5
        > 0: the power of the in-plane sum; q = 1/m makes s = (|x/a|^m + |y/b|^n)^q
        a radius, so that `d` is the ring radius.
    r : float, default 2.0
        > 0: the power of the radial offset |d - s|.
    d : float, default 1.0
        > 0: ring radius (in units of a, b when q = 1/m).
    e : float, default 0.25
        > 0: tube size; the tube's radial half-width is e^(2/r) (= e for r = 2).
        A ring with a hole needs e^(2/r) < d.

    Raises
    ------
    ValueError
        If a semi-axis, an exponent, q, r, d or e is not > 0.

    Notes
    -----
    Bounds: s <= d + e^(2/r) gives |x| <= a (d + e^(2/r))^(1/(q m)) (likewise y),
    and |z| <= c e^(2/p) (padded by 1e-6 of the largest extent). The gradient is taken as 0 where a power's derivative
    does not exist (x = 0 for m <= 1, on the axis for q < 1, s = d for r <= 1).
    """

    def __init__(self, semi_axes=(1.0, 1.0, 1.0), exponents=(2.0, 2.0, 2.0), *, q: float = 0.5, r: float = 2.0,
                 d: float = 1.0, e: float = 0.25):
        self.semi_axes = _positive_vector(semi_axes, name="semi_axes")
        self.exponents = _positive_vector(exponents, name="exponents")
        self.q = positive(q, name="q")
        self.r = positive(r, name="r")
        self.d = positive(d, name="d")
        self.e = positive(e, name="e")
        a, b, c = self.semi_axes
        m, n, p = self.exponents
        smax = self.d + self.e ** (2.0 / self.r)
        half = np.array([a * smax ** (1.0 / (self.q * m)), b * smax ** (1.0 / (self.q * n)),
                         c * self.e ** (2.0 / p)])
        self.bounds = _hull(half)

    def __repr__(self) -> str:
        return (f"Supertoroid(semi_axes={self.semi_axes.tolist()}, exponents={self.exponents.tolist()}, "
                f"q={self.q!r}, r={self.r!r}, d={self.d!r}, e={self.e!r})")

    @property
    def ray_step(self) -> float:
        # The tube's thickness along z is the thinnest feature.
        return _marcher_step(self.bounds, float(self.bounds.size[2]))

    def _value(self, p):
        return _supertoroid_nb(p, self.semi_axes, self.exponents, self.q, self.r, self.d, self.e, False)[0]

    def _gradient(self, p):
        return _supertoroid_nb(p, self.semi_axes, self.exponents, self.q, self.r, self.d, self.e, True)[1]


class Ratioquadric(Field):
    """Ratio-ellipsoid g_p(|x/a|) + g_q(|y/b|) + g_r(|z/c|) - 1 with g_p(x) = x / (p + (1 - p) x)
    (f < 0 inside).

    Parameters
    ----------
    semi_axes : (3,) float, default (1, 1, 1)
        (a, b, c), each > 0: the extents along x, y, z (g_p(1) = 1).
    exponents : (3,) float, default (2, 2, 2)
        (p, q, r), each > 0. 1 gives the octahedron |x| + |y| + |z| = 1; larger
        values bulge towards the box, smaller ones pinch towards the axes.

    Raises
    ------
    ValueError
        If a semi-axis or an exponent is not > 0.

    Notes
    -----
    g_p has a pole at x = p / (p - 1) > 1 for p > 1, beyond which it changes
    sign. So each term uses u = |x/a| clamped to [0, 1] and adds the excess
    p (|x/a| - 1) beyond it, continuing g_p with its slope g_p'(1) = p: the term
    is C^1, increasing, and >= 1 outside the slab, so f is sign-correct
    everywhere and the surface (which lies in [-a, a] x [-b, b] x [-c, c], the
    bounds, padded by 1e-6 max(a, b, c)) is unchanged. dg_p/dx = p / (p + (1 - p) x)^2; the gradient is taken as 0 at
    x = 0, where |x| has its kink.
    """

    def __init__(self, semi_axes=(1.0, 1.0, 1.0), exponents=(2.0, 2.0, 2.0)):
        self.semi_axes = _positive_vector(semi_axes, name="semi_axes")
        self.exponents = _positive_vector(exponents, name="exponents")
        self.bounds = _hull(self.semi_axes)

    def __repr__(self) -> str:
        return f"Ratioquadric(semi_axes={self.semi_axes.tolist()}, exponents={self.exponents.tolist()})"

    @property
    def ray_step(self) -> float:
        return _marcher_step(self.bounds, 2.0 * float(self.semi_axes.min()))

    def _value(self, p):
        return _ratioquadric_nb(p, self.semi_axes, self.exponents, False)[0]

    def _gradient(self, p):
        return _ratioquadric_nb(p, self.semi_axes, self.exponents, True)[1]
