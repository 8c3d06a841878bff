"""Metaballs (blobby objects): iso-surfaces of summed radial potentials over point and segment skeletons.

A metaballs object is S = {x : P(x) = tau} with P(x) = sum_i a_i p(d_i(x) / R),
d_i the distance to skeleton element i (a point or a line segment), a_i its
weight (negative weights carve material out), p a potential (transfer)
function and tau the threshold. As a Field its value is tau - P(x): negative
inside (where the potential exceeds the threshold), positive outside.
`Blend` is the BlobTree node that sums the potentials of several metaballs.
"""
from __future__ import annotations

import functools
from typing import NamedTuple

import numpy as np
from numba import njit, prange
from scipy.spatial import cKDTree

from .._validate import as_points, choice, positive
from .base import AABB, Field

__all__ = ["Metaballs", "Blend", "POTENTIALS", "potential_function"]

#: inverse_square is clamped below this scaled distance (p <= 1 / INVERSE_SQUARE_CLAMP^2 = 1e6).
INVERSE_SQUARE_CLAMP = 1e-3

#: Query points per chunk of the KD-tree search (bounds the memory of its pair lists).
_TREE_CHUNK = 65_536


# ---------------------------------------------------------------- potentials of s = r / R

def _inverse_square(s, b):
    s2 = np.maximum(s * s, INVERSE_SQUARE_CLAMP ** 2)
    dp = np.where(s > INVERSE_SQUARE_CLAMP, -2.0 / (s2 * np.maximum(s, INVERSE_SQUARE_CLAMP)), 0.0)
    return 1.0 / s2, dp


def _gauss(s, b):
    p = np.exp(-b * s * s)
    return p, -2.0 * b * s * p


def _wyvill(s, b):
    inner = s <= 1.0 / 3.0
    outer = (s > 1.0 / 3.0) & (s <= 1.0)
    p = np.where(inner, 1.0 - 3.0 * s * s, np.where(outer, 1.5 * (1.0 - s) ** 2, 0.0))
    dp = np.where(inner, -6.0 * s, np.where(outer, -3.0 * (1.0 - s), 0.0))
    return p, dp


def _soft(s, d):
    w = 1.0 - s * s
    den = 1.0 + d * s * s
    inside = s <= 1.0
    p = np.where(inside, w * w / den, 0.0)
    dp = np.where(inside, (-4.0 * s * w * den - 2.0 * d * s * w * w) / (den * den), 0.0)
    return p, dp


def _blob4(s, b):
    inside = s <= 1.0
    return np.where(inside, (s - 1.0) ** 4, 0.0), np.where(inside, 4.0 * (s - 1.0) ** 3, 0.0)


class _Potential(NamedTuple):
    fn: object           # (s, sharpness) -> (p, dp/ds), both arrays like s
    support: float       # p(s) = 0 for s >= support (inf: infinite support)
    uses_sharpness: bool


POTENTIALS = {
    "inverse_square": _Potential(_inverse_square, np.inf, False),
    "gauss": _Potential(_gauss, np.inf, True),
    "wyvill": _Potential(_wyvill, 1.0, False),
    "soft": _Potential(_soft, 1.0, True),
    "blob4": _Potential(_blob4, 1.0, False),
}


_KIND = {name: k for k, name in enumerate(POTENTIALS)}


@njit(cache=True, nogil=True)
def _potential_nb(kind, s, b):
    """Scalar p(s), dp/ds of potential number `kind` (the order of POTENTIALS); mirrors the numpy ones."""
    if kind == 0:
        if s > INVERSE_SQUARE_CLAMP:
            return 1.0 / (s * s), -2.0 / (s * s * s)
        return 1.0 / (INVERSE_SQUARE_CLAMP * INVERSE_SQUARE_CLAMP), 0.0
    if kind == 1:
        p = np.exp(-b * s * s)
        return p, -2.0 * b * s * p
    if s > 1.0:
        return 0.0, 0.0
    if kind == 2:
        if s <= 1.0 / 3.0:
            return 1.0 - 3.0 * s * s, -6.0 * s
        return 1.5 * (1.0 - s) ** 2, -3.0 * (1.0 - s)
    if kind == 3:
        w = 1.0 - s * s
        den = 1.0 + b * s * s
        return w * w / den, (-4.0 * s * w * den - 2.0 * b * s * w * w) / (den * den)
    return (s - 1.0) ** 4, 4.0 * (s - 1.0) ** 3


@njit(cache=True, nogil=True, parallel=True)
def _dense_sum_nb(x, centers, weights, seg_a, seg_ab, seg_inv_len2, seg_w, kind, radius, b, want_grad, P, G):
    """P(x) and grad P(x) summed over every skeleton element, one query point per parallel task."""
    for i in prange(x.shape[0]):
        acc, gx, gy, gz = 0.0, 0.0, 0.0, 0.0
        for j in range(centers.shape[0] + seg_a.shape[0]):
            if j < centers.shape[0]:
                ox, oy, oz = x[i, 0] - centers[j, 0], x[i, 1] - centers[j, 1], x[i, 2] - centers[j, 2]
                a = weights[j]
            else:
                k = j - centers.shape[0]
                ax, ay, az = x[i, 0] - seg_a[k, 0], x[i, 1] - seg_a[k, 1], x[i, 2] - seg_a[k, 2]
                u = (ax * seg_ab[k, 0] + ay * seg_ab[k, 1] + az * seg_ab[k, 2]) * seg_inv_len2[k]
                u = min(max(u, 0.0), 1.0)
                ox, oy, oz = ax - u * seg_ab[k, 0], ay - u * seg_ab[k, 1], az - u * seg_ab[k, 2]
                a = seg_w[k]
            d = np.sqrt(ox * ox + oy * oy + oz * oz)
            p, dp = _potential_nb(kind, d / radius, b)
            acc += a * p
            if want_grad and d > 0.0:
                coef = a * dp / (radius * d)
                gx += coef * ox
                gy += coef * oy
                gz += coef * oz
        P[i] = acc
        if want_grad:
            G[i, 0], G[i, 1], G[i, 2] = gx, gy, gz


def potential_function(name: str, s, *, sharpness: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Evaluate a potential p(s) and its derivative dp/ds at scaled distances s = r / R >= 0.

    Parameters
    ----------
    name : {"inverse_square", "gauss", "wyvill", "soft", "blob4"}
        - inverse_square: p = 1 / s^2, clamped to 1 / 1e-3^2 for s < 1e-3.
        - gauss: p = exp(-b s^2), b = `sharpness`.
        - wyvill: 1 - 3 s^2 for s <= 1/3, 3/2 (1 - s)^2 for 1/3 <= s <= 1, 0 beyond
          (the lecture's piecewise function with its radius b = R).
        - soft: (s^4 - 2 s^2 + 1) / (1 + d s^2) for s <= 1, 0 beyond; d = `sharpness`.
        - blob4: (s - 1)^4 for s <= 1, 0 beyond (the lecture's radius d = R).
    s : array of float
    sharpness : float, default 1.0
        b of gauss (> 0) or d of soft (>= 0); unused by the others.

    Returns
    -------
    p, dp : arrays shaped like `s`
    """
    pot = POTENTIALS[choice(name, name="potential", allowed=POTENTIALS)]
    return pot.fn(np.asarray(s, dtype=np.float64), sharpness)


def _reach(name: str, level: float, sharpness: float) -> float:
    """sup{s >= 0 : p(s) >= level} for level > 0 (p decreases in s); 0 if p never gets there."""
    if name == "inverse_square":
        return 1.0 / np.sqrt(level) if level <= INVERSE_SQUARE_CLAMP ** -2 else 0.0
    if level >= 1.0:
        return 0.0
    if name == "gauss":
        return float(np.sqrt(-np.log(level) / sharpness))
    if name == "wyvill":
        return float(np.sqrt((1.0 - level) / 3.0) if level >= 2.0 / 3.0 else 1.0 - np.sqrt(2.0 * level / 3.0))
    if name == "blob4":
        return float(1.0 - level ** 0.25)
    lo, hi = 0.0, 1.0  # soft: no closed form; bisection on a decreasing function
    for _ in range(64):
        mid = 0.5 * (lo + hi)
        if _soft(np.array(mid), sharpness)[0] >= level:
            lo = mid
        else:
            hi = mid
    return hi


# ---------------------------------------------------------------- skeleton distances

def _point_offsets(x: np.ndarray, c: np.ndarray) -> np.ndarray:
    """x - c, the offset from the skeleton point (the nearest point of a point is itself)."""
    return x - c


def _segment_offsets(x: np.ndarray, a: np.ndarray, ab: np.ndarray, inv_len2: np.ndarray) -> np.ndarray:
    """x - q with q the point of segment [a, a + ab] nearest to x (broadcasting over leading axes)."""
    u = np.clip(np.einsum("...k,...k->...", x - a, ab) * inv_len2, 0.0, 1.0)
    return x - (a + u[..., None] * ab)


def _as_weights(w, n: int, name: str) -> np.ndarray:
    a = np.asarray(w)
    if a.dtype == object or not (np.issubdtype(a.dtype, np.number) or a.dtype == bool):
        raise TypeError(f"{name} must be an array of numbers, got dtype {a.dtype}")
    a = np.asarray(a, dtype=np.float64)
    if a.shape != (n,):
        raise ValueError(f"{name} must have shape ({n},), one weight per skeleton element, got {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"{name} must be finite, got NaN or inf at index {int(np.flatnonzero(~np.isfinite(a))[0])}")
    return a


class Metaballs(Field):
    """Summed radial potentials over a skeleton of points and segments; value = tau - P(x).

    Parameters
    ----------
    centers : (M, 3) float
        Skeleton points (M may be 0 when `segments` are given).
    weights : (M,) float
        a_i of the points; negative weights carve. Typical magnitude 1.
    threshold : float
        Iso-value tau > 0 (with tau <= 0 the far field, where P -> 0, would be
        inside). With unit weights a sensible range is 0.05-0.9 of p(0) = 1.
    potential : {"gauss", "inverse_square", "wyvill", "soft", "blob4"}, default "gauss"
        Transfer function p of s = r / radius; see `potential_function`.
    radius : float, default 1.0
        R > 0, in the units of the points: the support radius of wyvill,
        soft and blob4 (p = 0 beyond), the length scale of gauss and
        inverse_square.
    sharpness : float, default 1.0
        b of gauss (> 0; larger = tighter blobs, 0.5-10), d of soft (>= 0;
        the lecture shows 10-2000); ignored by the other potentials.
    segments : (S, 2, 3) float or None, default None
        Line-segment skeleton elements by their end points; the distance is
        to the nearest point of the segment (degenerate segments act as points).
    segment_weights : (S,) float or None, default None
        a_i of the segments; None gives every segment weight 1.
    method : {"auto", "kdtree", "dense"}, default "auto"
        How P is summed. "kdtree" (finite-support potentials only) visits
        only the elements within reach of each query through a KD-tree, so
        the cost grows with the nearby elements; "dense" sums over every
        element (a parallel numba kernel, one query point per task); "auto"
        is "kdtree" for finite support, else "dense".

    Notes
    -----
    - value(x) = tau - sum_i a_i p(d_i(x) / R), negative inside, positive outside.
    - gradient(x) = -sum_i a_i p'(s_i) / R * (x - q_i) / d_i with q_i the
      nearest point of element i (chain rule; grad d_i = (x - q_i) / d_i).
      At a skeleton point (d_i = 0) the term is taken as 0, which is exact
      for every potential but blob4 (which has a cusp there).
    - bounds: with A+ the sum of the positive weights, P(x) >= tau needs
      A+ p(d_min / R) >= tau for d_min the distance to the nearest element
      of positive weight, so the surface lies within R * s* of those
      elements, s* = sup{s : p(s) >= tau / A+} (closed form except for soft,
      bisected). The box of the positive elements is padded by R (s* + 1e-6).

    Raises
    ------
    ValueError
        Bad shapes, non-finite values, no skeleton element, no positive
        weight, threshold <= 0, radius <= 0, bad sharpness, unknown
        potential or method, or "kdtree" with an infinite-support potential.
    """

    def __init__(self, centers, weights, threshold: float, *, potential: str = "gauss", radius: float = 1.0,
                 sharpness: float = 1.0, segments=None, segment_weights=None, method: str = "auto") -> None:
        self.potential_name = choice(potential, name="potential", allowed=POTENTIALS)
        self._pot = POTENTIALS[potential]
        self.centers = as_points(centers, name="centers")
        self.weights = _as_weights(weights, self.centers.shape[0], "weights")
        if segments is None:
            seg = np.empty((0, 2, 3))
        else:
            seg = np.asarray(segments, dtype=np.float64)
            if seg.ndim != 3 or seg.shape[1:] != (2, 3):
                raise ValueError(f"segments must have shape (S, 2, 3), got {seg.shape}")
            if not np.isfinite(seg).all():
                raise ValueError("segments must be finite, got NaN or inf")
        self.segments = np.ascontiguousarray(seg)
        s = self.segments.shape[0]
        self.segment_weights = (np.ones(s) if segment_weights is None
                                else _as_weights(segment_weights, s, "segment_weights"))
        if self.centers.shape[0] + s == 0:
            raise ValueError("centers and segments hold no skeleton element, got 0 of each")
        self.threshold = positive(threshold, name="threshold")
        self.radius = positive(radius, name="radius")
        self.sharpness = positive(sharpness, name="sharpness", allow_zero=potential != "gauss")
        if not (self.weights > 0).any() and not (self.segment_weights > 0).any():
            raise ValueError("weights must include a positive weight (in weights or segment_weights), "
                             "else P <= 0 < threshold everywhere and the surface is empty")
        self.method = choice(method, name="method", allowed={"auto", "kdtree", "dense"})
        finite = np.isfinite(self._pot.support)
        if method == "kdtree" and not finite:
            raise ValueError(f"method 'kdtree' needs a potential of finite support ('wyvill', 'soft', 'blob4'), "
                             f"got {potential!r}")
        self._use_tree = finite and method != "dense"
        self._seg_a = np.ascontiguousarray(self.segments[:, 0])
        self._seg_ab = np.ascontiguousarray(self.segments[:, 1] - self.segments[:, 0])
        len2 = np.einsum("ij,ij->i", self._seg_ab, self._seg_ab)
        with np.errstate(divide="ignore"):
            self._seg_inv_len2 = np.where(len2 > 0, 1.0 / len2, 0.0)
        self.bounds = self._potential_box(self.threshold)

    # ------------------------------------------------------------ potential
    def _potential_box(self, level: float) -> AABB:
        """A box holding every x with P(x) >= level (level > 0); see the class Notes."""
        pos_pts = [self.centers[self.weights > 0], self.segments[self.segment_weights > 0].reshape(-1, 3)]
        box = AABB.from_points(np.concatenate(pos_pts))
        a_plus = self.weights[self.weights > 0].sum() + self.segment_weights[self.segment_weights > 0].sum()
        # A margin of 1e-6 R keeps the surface off the box faces (where a ray's first and last
        # samples would straddle nothing) and gives an empty surface a non-degenerate box.
        pad = self.radius * (_reach(self.potential_name, level / a_plus, self.sharpness) + 1e-6)
        return box.padded(pad)

    @property
    def feature_size(self) -> float:
        """The radius R: the length scale of the smallest feature one potential makes."""
        return self.radius

    @property
    def ray_step(self) -> float:
        return min(self.bounds.diagonal / 256.0, self.radius / 16.0)

    def potential(self, points) -> np.ndarray:
        """Total potential P(x) = sum_i a_i p(d_i(x) / R), (N,)."""
        p = as_points(points)
        return self._evaluate(p, False)[0]

    def potential_gradient(self, points) -> np.ndarray:
        """Gradient of P (N, 3), pointing inward (towards larger potential)."""
        p = as_points(points)
        return self._evaluate(p, True)[1]

    def _value(self, p):
        return self.threshold - self._evaluate(p, False)[0]

    def _gradient(self, p):
        return -self._evaluate(p, True)[1]

    # ------------------------------------------------------------ summation
    def _terms(self, off: np.ndarray, a: np.ndarray, want_grad: bool):
        """Potential terms a p(d / R) and, if asked, their gradients, from offsets x - q (..., 3)."""
        d = np.sqrt(np.einsum("...k,...k->...", off, off))
        p, dp = self._pot.fn(d / self.radius, self.sharpness)
        term = a * p
        if not want_grad:
            return term, None
        with np.errstate(divide="ignore", invalid="ignore"):
            coef = np.where(d > 0, a * dp / (self.radius * d), 0.0)
        return term, coef[..., None] * off

    def _evaluate(self, x: np.ndarray, want_grad: bool):
        n = x.shape[0]
        P = np.zeros(n)
        G = np.zeros((n, 3)) if want_grad else None
        if n == 0:
            return P, G
        if self._use_tree:
            self._sum_tree(x, P, G)
        else:
            self._sum_dense(x, P, G)
        return P, G

    def _sum_dense(self, x, P, G):
        want = G is not None
        _dense_sum_nb(x, self.centers, self.weights, self._seg_a, self._seg_ab, self._seg_inv_len2,
                      self.segment_weights, _KIND[self.potential_name], self.radius, self.sharpness, want,
                      P, G if want else np.empty((0, 3)))

    @functools.cached_property
    def _center_tree(self) -> cKDTree:
        return cKDTree(self.centers)

    @functools.cached_property
    def _piece_tree(self) -> tuple[cKDTree, np.ndarray, float]:
        """Segments cut into pieces no longer than R: KD-tree of the piece midpoints, the segment of
        each piece, and the largest half piece length."""
        length = np.sqrt(np.einsum("ij,ij->i", self._seg_ab, self._seg_ab))
        k = np.maximum(np.ceil(length / self.radius).astype(np.int64), 1)
        seg = np.repeat(np.arange(k.size), k)
        j = np.arange(seg.size) - np.repeat(np.cumsum(k) - k, k)
        u = (j + 0.5) / k[seg]
        mid = self._seg_a[seg] + u[:, None] * self._seg_ab[seg]
        return cKDTree(mid), seg, float((0.5 * length / k).max())

    def _pairs(self, x: np.ndarray, tree: cKDTree, r: float) -> tuple[np.ndarray, np.ndarray]:
        """All (query, element) index pairs closer than r, by a dual-tree search (no Python loop)."""
        pairs = cKDTree(x).sparse_distance_matrix(tree, r, output_type="ndarray")
        return pairs["i"].astype(np.int64), pairs["j"].astype(np.int64)

    def _sum_tree(self, x, P, G):
        reach = self._pot.support * self.radius
        want = G is not None
        for lo in range(0, x.shape[0], _TREE_CHUNK):
            xs = x[lo:lo + _TREE_CHUNK]
            n = xs.shape[0]
            if self.centers.shape[0]:
                i, j = self._pairs(xs, self._center_tree, reach)
                term, grad = self._terms(_point_offsets(xs[i], self.centers[j]), self.weights[j], want)
                self._scatter(lo, n, i, term, grad, P, G)
            if self.segments.shape[0]:
                tree, piece_seg, half = self._piece_tree
                i, j = self._pairs(xs, tree, reach + half)
                # A segment near a query through several of its pieces counts once.
                key = np.unique(i * self.segments.shape[0] + piece_seg[j])
                i, s = key // self.segments.shape[0], key % self.segments.shape[0]
                off = _segment_offsets(xs[i], self._seg_a[s], self._seg_ab[s], self._seg_inv_len2[s])
                term, grad = self._terms(off, self.segment_weights[s], want)
                self._scatter(lo, n, i, term, grad, P, G)

    @staticmethod
    def _scatter(lo, n, i, term, grad, P, G):
        P[lo:lo + n] += np.bincount(i, weights=term, minlength=n)
        if G is not None:
            for k in range(3):
                G[lo:lo + n, k] += np.bincount(i, weights=grad[:, k], minlength=n)


class Blend(Field):
    """BlobTree blend node: the sum of the children's potentials against a new threshold.

    Parameters
    ----------
    *fields : Metaballs or Blend
        Children whose potentials P_i are summed (their own thresholds are
        not used).
    threshold : float
        tau > 0 of the blend.

    Notes
    -----
    value(x) = tau - sum_i P_i(x) (negative inside), gradient -sum_i grad P_i.
    Bounds: sum_i P_i >= tau needs P_i >= tau / C for some of the C
    children, so the box is the union of the children's boxes for tau / C.
    """

    def __init__(self, *fields, threshold: float) -> None:
        if len(fields) == 0:
            raise ValueError("fields must hold at least one Metaballs or Blend, got 0")
        for i, f in enumerate(fields):
            if not isinstance(f, (Metaballs, Blend)):
                raise TypeError(f"fields[{i}] must be a Metaballs or Blend, got {type(f).__name__}")
        self.children = tuple(fields)
        self.threshold = positive(threshold, name="threshold")
        self.bounds = self._potential_box(self.threshold)

    def _potential_box(self, level: float) -> AABB:
        c = len(self.children)
        return functools.reduce(AABB.union, (f._potential_box(level / c) for f in self.children))

    @property
    def feature_size(self) -> float:
        return min(f.feature_size for f in self.children)

    @property
    def ray_step(self) -> float:
        return min(self.bounds.diagonal / 256.0, self.feature_size / 16.0)

    def potential(self, points) -> np.ndarray:
        """Summed potential of the children, (N,)."""
        p = as_points(points)
        return sum(f.potential(p) for f in self.children)

    def potential_gradient(self, points) -> np.ndarray:
        """Gradient of the summed potential (N, 3), pointing inward."""
        p = as_points(points)
        return sum(f.potential_gradient(p) for f in self.children)

    def _value(self, p):
        return self.threshold - self.potential(p)

    def _gradient(self, p):
        return -self.potential_gradient(p)
