"""The torus about the z axis: exact signed distance, and ray intersection by its quartic (Laguerre)."""
from __future__ import annotations

import numpy as np
from numba import njit, prange

from .._validate import as_vector, positive
from ..roots import laguerre_roots_many
from .base import AABB, Field, Hits, Intervals, hits_from_intervals
from .quadrics import slab_window

__all__ = ["Torus", "torus_quartic"]


def torus_quartic(origins: np.ndarray, directions: np.ndarray, R: float, r: float) -> np.ndarray:
    """Coefficients (N, 5), highest first, of the torus quartic along rays o + t d (|d| = 1).

    The torus is centred at the origin with axis z; the quartic is
    (|o + t d|^2 + R^2 - r^2)^2 - 4 R^2 ((o_x + t d_x)^2 + (o_y + t d_y)^2),
    negative inside the tube and positive outside.
    """
    o, d = origins, directions
    k = np.einsum("ni,ni->n", o, o) + (R * R - r * r)
    e = np.einsum("ni,ni->n", o, d)
    a2 = d[:, 0] ** 2 + d[:, 1] ** 2
    b2 = o[:, 0] * d[:, 0] + o[:, 1] * d[:, 1]
    c2 = o[:, 0] ** 2 + o[:, 1] ** 2
    R2 = R * R
    return np.stack([np.ones_like(k), 4.0 * e, 4.0 * e * e + 2.0 * k - 4.0 * R2 * a2,
                     4.0 * e * k - 8.0 * R2 * b2, k * k - 4.0 * R2 * c2], axis=1)


@njit(cache=True, nogil=True, parallel=True)
def _torus_value_nb(p, center, R, r):
    n = p.shape[0]
    out = np.empty(n)
    for i in prange(n):
        x, y, z = p[i, 0] - center[0], p[i, 1] - center[1], p[i, 2] - center[2]
        w = np.sqrt(x * x + y * y) - R
        out[i] = np.sqrt(w * w + z * z) - r
    return out


@njit(cache=True, nogil=True, parallel=True)
def _torus_gradient_nb(p, center, R):
    """Unit gradient of the distance; on the axis (rho = 0) the radial direction and on the core circle
    (dist = 0) the whole gradient are undefined: both are given 0 there, which keeps it finite."""
    n = p.shape[0]
    out = np.empty((n, 3))
    for i in prange(n):
        x, y, z = p[i, 0] - center[0], p[i, 1] - center[1], p[i, 2] - center[2]
        rho = np.sqrt(x * x + y * y)
        w = rho - R
        dist = np.sqrt(w * w + z * z)
        s = w / dist if dist > 0 else 0.0
        ux = x / rho if rho > 0 else 0.0
        uy = y / rho if rho > 0 else 0.0
        out[i, 0] = s * ux
        out[i, 1] = s * uy
        out[i, 2] = z / dist if dist > 0 else 0.0
    return out


@njit(cache=True, nogil=True, parallel=True)
def _spans_from_roots(roots, coef, lo, hi, imag_tol):
    """Inside-spans in [lo, hi] per row from the quartic's roots: the pieces between sorted real
    roots whose midpoint has a negative quartic, merged where they touch (at most 2 for a torus)."""
    m = roots.shape[0]
    start = np.full((m, 2), np.inf)
    end = np.full((m, 2), np.inf)
    bufs = np.empty((m, roots.shape[1] + 2))  # allocated once: allocation inside prange serialises
    for i in prange(m):
        b = bufs[i]
        nb = 1
        b[0] = lo[i]
        for j in range(roots.shape[1]):
            z = roots[i, j]
            if np.isfinite(z.real) and abs(z.imag) <= imag_tol * max(1.0, abs(z)) and lo[i] < z.real < hi[i]:
                b[nb] = z.real
                nb += 1
        b[nb] = hi[i]
        nb += 1
        b[1:nb - 1].sort()
        k = 0
        open_ = False
        for j in range(nb - 1):
            x = 0.5 * (b[j] + b[j + 1])
            p = coef[i, 0]
            for c in range(1, coef.shape[1]):
                p = p * x + coef[i, c]
            inside = p < 0 and b[j + 1] > b[j]
            if inside and not open_:
                if k == 2:  # cannot happen for a torus; merge into the last span rather than drop it
                    k = 1
                else:
                    start[i, k] = b[j]
                open_ = True
            if open_:
                end[i, k] = b[j + 1]
            if not inside and b[j + 1] > b[j] and open_:
                end[i, k] = b[j]
                open_ = False
                k += 1
        if open_:
            k += 1
    return start, end


class Torus(Field):
    """Torus with ring radius `R` and tube radius `r` about the z axis through `center`.

    The value is the exact signed distance
    f(x) = sqrt((sqrt(x^2 + y^2) - R)^2 + z^2) - r (coordinates relative to
    `center`): f < 0 inside the tube, f > 0 outside, |grad f| = 1.

    Parameters
    ----------
    R : float
        Ring (major) radius, > 0: distance from the axis to the tube's core circle.
    r : float
        Tube (minor) radius, 0 < r < R (a ring torus, with a hole).
    center : (3,) float, default (0, 0, 0)

    Raises
    ------
    ValueError
        If `R` or `r` is not > 0, if r >= R, or `center` is not a finite 3-vector.

    Notes
    -----
    Rays are intersected through the quartic of `torus_quartic`, written from
    the ray's entry into the bounding box and in units of R (for conditioning),
    and solved for all four complex roots at once by `laguerre_roots_many`.
    Only rays that meet the box and the bounding sphere (radius R + r) are solved.
    """

    lipschitz = 1.0

    def __init__(self, R: float, r: float, *, center=(0.0, 0.0, 0.0)):
        self.R = positive(R, name="R")
        self.r = positive(r, name="r")
        if not self.r < self.R:
            raise ValueError(f"r must be < R (a ring torus), got r={r!r}, R={R!r}")
        self.center = as_vector(center, name="center")
        self.center.setflags(write=False)
        half = np.array([self.R + self.r, self.R + self.r, self.r])
        self.bounds = AABB(self.center - half, self.center + half)

    def __repr__(self) -> str:
        return f"Torus(R={self.R!r}, r={self.r!r}, center={self.center.tolist()})"

    def _value(self, p):
        return _torus_value_nb(p, self.center, self.R, self.r)

    def _gradient(self, p):
        return _torus_gradient_nb(p, self.center, self.R)

    # ---------------------------------------------------------------- rays
    def _spans(self, o, d, t_min, t_max) -> Intervals:
        n = o.shape[0]
        start = np.full((n, 2), np.inf)
        end = np.full((n, 2), np.inf)
        q = o - self.center
        box = AABB(self.bounds.lo - self.center, self.bounds.hi - self.center)
        tn, tf = slab_window(q, d, box)
        pad = 1e-9 * self.bounds.diagonal
        lo = np.maximum(tn - pad, t_min)
        hi = np.minimum(tf + pad, t_max)
        live = np.flatnonzero(lo < hi)
        # A line farther than R + r from the centre misses the torus's bounding sphere: cull it too.
        miss = np.linalg.norm(np.cross(q[live], d[live]), axis=1) > self.R + self.r + pad
        live = live[~miss]
        if live.size == 0:
            return Intervals(start, end)
        t0 = lo[live]
        # Solve in s = (t - t0) / R from the window's start: small, well-scaled roots.
        p0 = (q[live] + t0[:, None] * d[live]) / self.R
        coef = torus_quartic(p0, d[live], 1.0, self.r / self.R)
        roots = laguerre_roots_many(coef)
        s_hi = (hi[live] - t0) / self.R
        s, e = _spans_from_roots(roots, coef, np.zeros(live.size), s_hi, 1e-6)
        start[live] = t0[:, None] + self.R * s
        end[live] = t0[:, None] + self.R * e
        return Intervals(start, end)

    def _intervals(self, o, d, t_min, t_max) -> Intervals:
        return self._spans(o, d, t_min, t_max)

    def _intersect(self, o, d, t_min, t_max) -> Hits:
        # Spans up to the box exit (not t_max), so a span cut by t_max does not fake a hit there.
        iv = self._spans(o, d, t_min, np.inf)
        t = hits_from_intervals(iv, t_min)
        t = np.where(t <= t_max, t, np.inf)
        return self._hits_normals(o, d, t)
