"""Quadrics x^T Q x = 0 (x = (x, y, z, 1)) with analytic ray intersection, and their constructors.

Sphere, ellipsoid, cylinder, cone, paraboloid and hyperboloids are all one
`Quadric` with a different symmetric 4x4 matrix Q. Unbounded quadrics are
clipped by an explicit box (`bounds`).
"""
from __future__ import annotations

import numpy as np
from numba import njit, prange

from .._validate import as_vector, choice, positive
from .base import AABB, Field, Hits, Intervals

__all__ = ["Quadric", "sphere", "ellipsoid", "cylinder", "cone", "paraboloid", "hyperboloid", "as_aabb", "slab_window"]


def as_aabb(bounds, *, name: str = "bounds") -> AABB:
    """Return `bounds` (an `AABB` or a pair (lo, hi) of 3-vectors) as an `AABB` with lo < hi, or raise."""
    try:
        lo, hi = bounds
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be an AABB or a pair (lo, hi) of 3-vectors, got {bounds!r}") from exc
    lo = as_vector(lo, name=f"{name}.lo")
    hi = as_vector(hi, name=f"{name}.hi")
    if not np.all(lo < hi):
        raise ValueError(f"{name} must have lo < hi on every axis, got lo={lo.tolist()}, hi={hi.tolist()}")
    return AABB(lo, hi)


@njit(cache=True, nogil=True, parallel=True)
def _slab_window_nb(o, d, lo, hi):
    n = o.shape[0]
    tn = np.empty(n)
    tf = np.empty(n)
    for i in prange(n):
        a = -np.inf
        b = np.inf
        for k in range(3):
            if d[i, k] == 0.0:
                if o[i, k] < lo[k] or o[i, k] > hi[k]:
                    a = np.inf
                    b = -np.inf
            else:
                inv = 1.0 / d[i, k]
                t1 = (lo[k] - o[i, k]) * inv
                t2 = (hi[k] - o[i, k]) * inv
                a = max(a, min(t1, t2))
                b = min(b, max(t1, t2))
        tn[i] = a
        tf[i] = b
    return tn, tf


def slab_window(origins: np.ndarray, directions: np.ndarray, box: AABB) -> tuple[np.ndarray, np.ndarray]:
    """Entry and exit t (N,) of each ray through the closed `box` (tnear > tfar where it misses).

    A direction component of 0 leaves that axis unconstrained when the origin
    lies within the slab (faces included) and empties the window otherwise
    (where a plain slab test computes 0 * inf = NaN).
    """
    o = np.ascontiguousarray(origins, dtype=np.float64)
    d = np.ascontiguousarray(directions, dtype=np.float64)
    return _slab_window_nb(o, d, np.asarray(box.lo, dtype=np.float64), np.asarray(box.hi, dtype=np.float64))


# Kernels of the quadratic form. (N, 3) @ (3, 3) through BLAS is slow for tall-thin shapes and
# oversubscribes the cores when several processes share them; a loop per row is exact and cheap.

@njit(cache=True, nogil=True, parallel=True)
def _form_nb(p, Q):
    n = p.shape[0]
    out = np.empty(n)
    for i in prange(n):
        x, y, z = p[i, 0], p[i, 1], p[i, 2]
        out[i] = (Q[0, 0] * x * x + Q[1, 1] * y * y + Q[2, 2] * z * z
                  + 2.0 * (Q[0, 1] * x * y + Q[0, 2] * x * z + Q[1, 2] * y * z)
                  + 2.0 * (Q[0, 3] * x + Q[1, 3] * y + Q[2, 3] * z) + Q[3, 3])
    return out


@njit(cache=True, nogil=True, parallel=True)
def _form_gradient_nb(p, Q):
    n = p.shape[0]
    out = np.empty((n, 3))
    for i in prange(n):
        for k in range(3):
            out[i, k] = 2.0 * (Q[k, 0] * p[i, 0] + Q[k, 1] * p[i, 1] + Q[k, 2] * p[i, 2] + Q[k, 3])
    return out


@njit(cache=True, nogil=True, parallel=True)
def _ray_coefficients_nb(o, d, Q):
    """a = d^T Q d, b = o^T Q d, c = o^T Q o with o = (o, 1), d = (d, 0): f(t) = a t^2 + 2 b t + c."""
    n = o.shape[0]
    qa = np.empty(n)
    qb = np.empty(n)
    qc = np.empty(n)
    for i in prange(n):
        a = 0.0
        b = 0.0
        c = Q[3, 3]
        for k in range(3):
            qd = Q[k, 0] * d[i, 0] + Q[k, 1] * d[i, 1] + Q[k, 2] * d[i, 2]
            qo = Q[k, 0] * o[i, 0] + Q[k, 1] * o[i, 1] + Q[k, 2] * o[i, 2]
            a += d[i, k] * qd
            b += o[i, k] * qd + Q[3, k] * d[i, k]
            c += o[i, k] * qo + 2.0 * Q[3, k] * o[i, k]
        qa[i] = a
        qb[i] = b
        qc[i] = c
    return qa, qb, qc


def _ellipsoid_box(Q: np.ndarray) -> AABB | None:
    """Tight box of the surface when Q's 3x3 block is definite (the surface is an ellipsoid), else None."""
    A, b, c = Q[:3, :3], Q[:3, 3], Q[3, 3]
    w = np.linalg.eigvalsh(A)
    if not (np.all(w > 0) or np.all(w < 0)):
        return None
    Ainv = np.linalg.inv(A)
    centre = -Ainv @ b
    # (x - centre)^T A (x - centre) = k on the surface.
    k = float(b @ Ainv @ b - c)
    if k * w[0] <= 0:
        return None  # empty or a single point
    half = np.sqrt(k * np.diag(Ainv))
    return AABB(centre - half, centre + half)


class Quadric(Field):
    """The quadric surface x^T Q x = 0 with x = (x, y, z, 1), Q symmetric 4x4.

    The value is f(x) = x^T Q x: f < 0 inside, f > 0 outside (not a distance;
    its gradient 2 (Q x)[:3] points outward).

    Parameters
    ----------
    Q : (4, 4) float
        Symmetric matrix of the quadratic form.
    bounds : AABB or (lo, hi) or None, default None
        The clip box. `intersect` reports crossings of the quadric surface
        inside it only (so a clipped cylinder renders as an open tube), and
        `intervals` are the spans of solid ∩ box (their ends on the box faces
        are not surface crossings). None: the tight box of the surface when it
        is an ellipsoid (Q's 3x3 block definite); required otherwise.

    Raises
    ------
    ValueError
        If `Q` is not a finite symmetric (4, 4) array, or `bounds` is bad or
        missing for an unbounded quadric.

    Notes
    -----
    A ray o + t d gives f = a t^2 + 2 b t + c with a = d^T Q d, b = o^T Q d,
    c = o^T Q o (o = (o, 1), d = (d, 0)); its roots are taken in the stable form
    q = -(b + sign(b) sqrt(b^2 - a c)), t = q / a and c / q, which also covers
    a = 0 (the linear case: a ray parallel to a cylinder's or paraboloid's axis).
    """

    def __init__(self, Q, *, bounds=None):
        try:
            q = np.asarray(Q, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"Q must be a (4, 4) array of numbers, got {type(Q).__name__}") from exc
        if q.shape != (4, 4):
            raise ValueError(f"Q must have shape (4, 4), got {q.shape}")
        if not np.isfinite(q).all():
            raise ValueError("Q must be finite, got NaN or inf")
        scale = max(float(np.abs(q).max()), np.finfo(float).tiny)
        if not np.allclose(q, q.T, rtol=0.0, atol=1e-12 * scale):
            raise ValueError(f"Q must be symmetric, got max |Q - Q^T| = {float(np.abs(q - q.T).max()):.3g}")
        if not np.any(q[:3, :] != 0):
            raise ValueError("Q must have a non-zero x, y or z part, got a constant form")
        self.Q = np.ascontiguousarray(0.5 * (q + q.T))
        self.Q.setflags(write=False)
        if bounds is None:
            box = _ellipsoid_box(self.Q)
            if box is None:
                raise ValueError("bounds must be given for a quadric whose surface is not a bounded ellipsoid")
            self.bounds = box
        else:
            self.bounds = as_aabb(bounds)

    def __repr__(self) -> str:
        return f"Quadric(Q={self.Q.tolist()}, bounds=({self.bounds.lo.tolist()}, {self.bounds.hi.tolist()}))"

    # ---------------------------------------------------------------- points
    def _value(self, p):
        return _form_nb(p, self.Q)

    def _gradient(self, p):
        return _form_gradient_nb(p, self.Q)

    # ---------------------------------------------------------------- rays
    def _coefficients(self, o, d):
        return _ray_coefficients_nb(o, d, self.Q)

    def _window(self, o, d, t_min, t_max):
        """The part of each ray inside the clip box (a hair wider, so a hit on the box face counts)."""
        tlo, thi = slab_window(o, d, self.bounds)
        pad = 1e-9 * self.bounds.diagonal
        return np.maximum(tlo - pad, t_min), np.minimum(thi + pad, t_max)

    @staticmethod
    def _roots(qa, qb, qc):
        """Both roots (r1 <= r2, +-inf where absent) and the discriminant of a t^2 + 2 b t + c."""
        disc = qb * qb - qa * qc
        with np.errstate(divide="ignore", invalid="ignore"):
            sq = np.sqrt(np.maximum(disc, 0.0))
            q = -(qb + np.where(qb >= 0, sq, -sq))
            r1 = np.where(qa != 0, q / qa, np.inf)
            r2 = np.where(q != 0, qc / q, np.inf)
        r1 = np.where(np.isnan(r1), np.inf, r1)
        r2 = np.where(np.isnan(r2), np.inf, r2)
        lo, hi = np.minimum(r1, r2), np.maximum(r1, r2)
        # With a == 0 and b != 0 only the linear root -c / (2b) is real; r1 is then +-inf.
        return lo, hi, disc

    def _intersect(self, o, d, t_min, t_max) -> Hits:
        qa, qb, qc = self._coefficients(o, d)
        lo, hi = self._window(o, d, t_min, t_max)
        r1, r2, disc = self._roots(qa, qb, qc)
        real = disc >= 0
        ok1 = real & np.isfinite(r1) & (r1 > t_min) & (r1 >= lo) & (r1 <= hi)
        ok2 = real & np.isfinite(r2) & (r2 > t_min) & (r2 >= lo) & (r2 <= hi)
        t = np.where(ok1, r1, np.where(ok2, r2, np.inf))
        return self._hits_normals(o, d, t)

    def _intervals(self, o, d, t_min, t_max) -> Intervals:
        qa, qb, qc = self._coefficients(o, d)
        lo, hi = self._window(o, d, t_min, t_max)
        r1, r2, disc = self._roots(qa, qb, qc)
        n = o.shape[0]
        inf = np.inf
        s = np.full((n, 2), inf)
        e = np.full((n, 2), inf)
        two = disc > 0
        # a > 0: inside between the roots; a < 0: outside between them.
        m = (qa > 0) & two
        s[m, 0], e[m, 0] = r1[m], r2[m]
        m = (qa < 0) & two
        s[m, 0], e[m, 0] = -inf, r1[m]
        s[m, 1], e[m, 1] = r2[m], inf
        m = (qa < 0) & ~two
        s[m, 0], e[m, 0] = -inf, inf
        # a == 0: 2 b t + c < 0 is a half-line (b != 0) or all or nothing (b == 0).
        lin = qa == 0
        with np.errstate(divide="ignore", invalid="ignore"):
            root = -qc / (2.0 * qb)
        m = lin & (qb > 0)
        s[m, 0], e[m, 0] = -inf, root[m]
        m = lin & (qb < 0)
        s[m, 0], e[m, 0] = root[m], inf
        m = lin & (qb == 0) & (qc < 0)
        s[m, 0], e[m, 0] = -inf, inf
        # Clip to the window, drop empty spans, keep the used slots first.
        filled = ~np.isposinf(s)  # unused slots start at +inf; used ones at a root or -inf
        s = np.maximum(s, lo[:, None])
        e = np.minimum(e, hi[:, None])
        keep = filled & (e > s)
        s = np.where(keep, s, inf)
        e = np.where(keep, e, inf)
        swap = ~keep[:, 0] & keep[:, 1]
        s[swap] = s[swap][:, ::-1]
        e[swap] = e[swap][:, ::-1]
        return Intervals(s, e)


# ---------------------------------------------------------------- constructors

def _translated(Q: np.ndarray, center: np.ndarray) -> np.ndarray:
    """Q of the same quadric moved by `center`: M^T Q M with M the inverse translation."""
    M = np.eye(4)
    M[:3, 3] = -center
    return M.T @ Q @ M


def _box_or(bounds, lo, hi) -> AABB:
    return as_aabb(bounds) if bounds is not None else AABB(np.asarray(lo, float), np.asarray(hi, float))


def sphere(radius: float = 1.0, center=(0.0, 0.0, 0.0)) -> Quadric:
    """Sphere |x - center|^2 - radius^2 (f < 0 inside); bounds: its tight box.

    Parameters
    ----------
    radius : float, default 1.0
        > 0, in scene units.
    center : (3,) float, default (0, 0, 0)

    Raises
    ------
    ValueError
        If `radius` is not > 0 or `center` is not a finite 3-vector.
    """
    r = positive(radius, name="radius")
    c = as_vector(center, name="center")
    return Quadric(_translated(np.diag([1.0, 1.0, 1.0, -r * r]), c))


def ellipsoid(semi_axes, center=(0.0, 0.0, 0.0)) -> Quadric:
    """Axis-aligned ellipsoid (x/a)^2 + (y/b)^2 + (z/c)^2 - 1 about `center` (f < 0 inside).

    Parameters
    ----------
    semi_axes : (3,) float
        (a, b, c), each > 0.
    center : (3,) float, default (0, 0, 0)

    Raises
    ------
    ValueError
        If a semi-axis is not > 0, or a vector is not finite with 3 entries.
    """
    s = as_vector(semi_axes, name="semi_axes")
    if not np.all(s > 0):
        raise ValueError(f"semi_axes must be > 0, got {s.tolist()}")
    c = as_vector(center, name="center")
    return Quadric(_translated(np.diag([*(1.0 / s**2), -1.0]), c))


def cylinder(radius: float = 1.0, *, bounds=None) -> Quadric:
    """Infinite cylinder x^2 + y^2 - radius^2 about the z axis (f < 0 inside), clipped by `bounds`.

    Parameters
    ----------
    radius : float, default 1.0
        > 0.
    bounds : AABB or (lo, hi) or None, default None
        Clip box; None gives [-radius, radius]^2 x [-1, 1].
    """
    r = positive(radius, name="radius")
    return Quadric(np.diag([1.0, 1.0, 0.0, -r * r]), bounds=_box_or(bounds, (-r, -r, -1.0), (r, r, 1.0)))


def cone(slope: float = 1.0, *, bounds=None) -> Quadric:
    """Double cone x^2 + y^2 - (slope z)^2 about the z axis, apex at the origin (f < 0 inside).

    Parameters
    ----------
    slope : float, default 1.0
        > 0: radius per unit height (tan of the half-opening angle).
    bounds : AABB or (lo, hi) or None, default None
        Clip box; None gives [-slope, slope]^2 x [-1, 1] (both nappes up to |z| = 1).
    """
    s = positive(slope, name="slope")
    return Quadric(np.diag([1.0, 1.0, -s * s, 0.0]), bounds=_box_or(bounds, (-s, -s, -1.0), (s, s, 1.0)))


def paraboloid(*, bounds=None) -> Quadric:
    """Paraboloid x^2 + y^2 - z opening towards +z (f < 0 inside).

    Parameters
    ----------
    bounds : AABB or (lo, hi) or None, default None
        Clip box; None gives [-1, 1]^2 x [0, 1] (the cap at z = 1 has radius 1).
    """
    Q = np.diag([1.0, 1.0, 0.0, 0.0])
    Q[2, 3] = Q[3, 2] = -0.5
    return Quadric(Q, bounds=_box_or(bounds, (-1.0, -1.0, 0.0), (1.0, 1.0, 1.0)))


def hyperboloid(*, sheets: int = 1, bounds=None) -> Quadric:
    """Hyperboloid about the z axis (f < 0 inside).

    One sheet: x^2 + y^2 - z^2 - 1 (inside: the waisted tube's interior).
    Two sheets: x^2 + y^2 - z^2 + 1 (inside: the two bowls |z| > sqrt(1 + x^2 + y^2)).

    Parameters
    ----------
    sheets : {1, 2}, default 1
    bounds : AABB or (lo, hi) or None, default None
        Clip box; None gives, for one sheet, |z| <= 1 ([-sqrt 2, sqrt 2]^2 x [-1, 1]);
        for two sheets, |z| <= 2 ([-sqrt 3, sqrt 3]^2 x [-2, 2]).
    """
    choice(sheets, name="sheets", allowed={1, 2})
    if sheets == 1:
        r = np.sqrt(2.0)
        return Quadric(np.diag([1.0, 1.0, -1.0, -1.0]), bounds=_box_or(bounds, (-r, -r, -1.0), (r, r, 1.0)))
    r = np.sqrt(3.0)
    return Quadric(np.diag([1.0, 1.0, -1.0, 1.0]), bounds=_box_or(bounds, (-r, -r, -2.0), (r, r, 2.0)))
