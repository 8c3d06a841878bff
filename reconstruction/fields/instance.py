"""Instances: a Field placed in the world by a 4x4 affine matrix, evaluated through its inverse.

The exemplar (child) lives in model space; the instance maps it to world
space by x = M x'. Points and rays are carried into model space by M^-1,
normals back by (M^-1)^T.
"""
from __future__ import annotations

import numbers

import numpy as np

from .._validate import as_vector
from .base import AABB, Band, Field, Hits, Intervals

__all__ = ["Instance", "translate", "scale", "rotate"]

#: Largest condition number of the linear part of M accepted as invertible.
MAX_CONDITION = 1e12


def _as_matrix(M) -> np.ndarray:
    try:
        a = np.asarray(M, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"M must be a 4x4 array of numbers, got {type(M).__name__}") from exc
    if a.shape != (4, 4):
        raise ValueError(f"M must have shape (4, 4), got {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError("M must be finite, got NaN or inf")
    if not np.array_equal(a[3], [0.0, 0.0, 0.0, 1.0]):
        raise ValueError(f"M must be affine with last row (0, 0, 0, 1), got {a[3].tolist()}")
    cond = np.linalg.cond(a[:3, :3])
    if not np.isfinite(cond) or cond > MAX_CONDITION:
        raise ValueError(f"M must be invertible, got a linear part with condition number {cond:.3g}")
    return a


class Instance(Field):
    """The child Field moved by the affine map x = M x' (f(x) = f_child(M^-1 x)).

    Parameters
    ----------
    field : Field
        The exemplar, in model space.
    M : (4, 4) float
        Affine model-to-world matrix, last row (0, 0, 0, 1), linear part
        invertible (condition number <= 1e12). Build it from `translate`,
        `scale` and `rotate` (matrix products compose right to left).

    Notes
    -----
    With A the linear part of M and x' = M^-1 x:

    - value(x) = f(x') (f < 0 inside, f > 0 outside; the sign and the zero
      set are kept, the magnitude is no longer a distance under scaling);
    - gradient(x) = A^-T grad f(x'), outward;
    - bounds: the box of the 8 child corners mapped by M;
    - a ray o + t d becomes o' = M^-1 o, d' = A^-1 d; the child measures
      t' along d'/|d'|, so t = t'/|d'|; normals n = A^-T n', normalised.
    """

    def __init__(self, field: Field, M) -> None:
        if not isinstance(field, Field):
            raise TypeError(f"field must be a Field, got {type(field).__name__}")
        self.field = field
        self.M = _as_matrix(M)
        self.M_inv = np.linalg.inv(self.M)
        self._A_inv = np.ascontiguousarray(self.M_inv[:3, :3])
        self._b_inv = self.M_inv[:3, 3].copy()
        lo, hi = field.bounds
        if np.isfinite(lo).all() and np.isfinite(hi).all():
            c = field.bounds.corners() @ self.M[:3, :3].T + self.M[:3, 3]
            self.bounds = AABB(c.min(axis=0), c.max(axis=0))
        else:
            self.bounds = AABB(np.full(3, -np.inf), np.full(3, np.inf))
        sv = np.linalg.svd(self.M[:3, :3], compute_uv=False)
        # |f(M^-1 x) - f(M^-1 y)| <= L |A^-1| |x - y| and |A^-1| = 1 / smallest singular value.
        self.lipschitz = None if field.lipschitz is None else field.lipschitz / sv[-1]
        self._ray_step = field.ray_step * sv[-1]
        self._stretch = float(sv[0])  # a ball of radius r maps into one of radius r * sv[0]

    def _moved(self, band: Band | None) -> Band | None:
        if band is None:
            return None
        pts = np.asarray(band.points, dtype=np.float64) @ self.M[:3, :3].T + self.M[:3, 3]
        return Band(pts, np.asarray(band.radius, dtype=np.float64) * self._stretch)

    @property
    def band(self) -> Band | None:
        """The child's band mapped by M (radii scaled by the largest stretch of A)."""
        return self._moved(self.field.band)

    def narrow_band(self, resolution: int) -> Band | None:
        # A rigid or uniformly scaled map keeps the grid's resolution along the longest side.
        return self._moved(self.field.narrow_band(resolution))

    @property
    def ray_step(self) -> float:
        return self._ray_step

    def to_model(self, points: np.ndarray) -> np.ndarray:
        """World points (N, 3) in model space, M^-1 x."""
        return points @ self._A_inv.T + self._b_inv

    def _value(self, p):
        return self.field.value(self.to_model(p))

    def _gradient(self, p):
        return self.field.gradient(self.to_model(p)) @ self._A_inv

    # ------------------------------------------------------------ rays
    def _model_rays(self, o, d, t_min):
        om = self.to_model(o)
        dm = d @ self._A_inv.T
        scale = np.linalg.norm(dm, axis=1)
        if np.isfinite(t_min) and t_min != 0.0:
            # The child takes one t_min for all rays, but t_min scales per ray: start the ray there.
            om = om + t_min * dm
            return om, dm / scale[:, None], scale, t_min, 0.0
        return om, dm / scale[:, None], scale, 0.0, t_min

    def _intersect(self, o, d, t_min, t_max) -> Hits:
        om, dm, scale, shift, child_tmin = self._model_rays(o, d, t_min)
        h = self.field._intersect(om, dm, child_tmin, np.inf)
        t = shift + h.t / scale
        miss = ~(t <= t_max)
        t[miss] = np.inf
        n = h.normal @ self._A_inv
        with np.errstate(invalid="ignore", divide="ignore"):
            n = n / np.linalg.norm(n, axis=1, keepdims=True)
        n[miss] = np.nan
        return Hits(t, n)

    def _intervals(self, o, d, t_min, t_max) -> Intervals:
        om, dm, scale, shift, child_tmin = self._model_rays(o, d, t_min)
        iv = self.field._intervals(om, dm, child_tmin, np.inf)
        s = shift + iv.start / scale[:, None]
        e = shift + iv.end / scale[:, None]
        beyond = ~(s <= t_max)
        s[beyond] = np.inf
        e[beyond] = np.inf
        e = np.where(beyond, e, np.minimum(e, t_max))
        return Intervals(s, e)


# ---------------------------------------------------------------- matrices

def translate(offset) -> np.ndarray:
    """4x4 matrix of the translation x -> x + offset (`offset` (3,) float)."""
    M = np.eye(4)
    M[:3, 3] = as_vector(offset, name="offset")
    return M


def scale(factors) -> np.ndarray:
    """4x4 matrix of the scaling x -> factors * x (`factors` a number or (3,) float, none zero)."""
    if isinstance(factors, numbers.Real) and not isinstance(factors, bool):
        f = np.full(3, float(factors))
    else:
        f = as_vector(factors, name="factors")
    if not np.isfinite(f).all() or np.any(f == 0):
        raise ValueError(f"factors must be finite and non-zero, got {f.tolist()}")
    return np.diag(np.append(f, 1.0))


def rotate(axis, angle: float) -> np.ndarray:
    """4x4 matrix of the right-handed rotation by `angle` (radians) about `axis` ((3,) float, non-zero).

    Notes
    -----
    Rodrigues: R = I + sin(a) K + (1 - cos(a)) K^2 with K the cross-product
    matrix of the unit axis.
    """
    u = as_vector(axis, name="axis")
    norm = np.linalg.norm(u)
    if norm == 0:
        raise ValueError("axis must be non-zero, got [0.0, 0.0, 0.0]")
    if isinstance(angle, bool) or not isinstance(angle, numbers.Real) or not np.isfinite(angle):
        raise ValueError(f"angle must be a finite number of radians, got {angle!r}")
    x, y, z = u / norm
    K = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    M = np.eye(4)
    M[:3, :3] = np.eye(3) + np.sin(angle) * K + (1.0 - np.cos(angle)) * K @ K
    return M
