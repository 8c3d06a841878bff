"""Constructive solid geometry: union, intersection and difference of Fields, on points and on rays.

On points the operators act on the signed values (f < 0 inside, f > 0
outside): union min, intersection max, difference max(a, -b). On rays they
act on the inside-spans of the children (`Intervals`), which may split into
several disjoint spans; spans shorter than a tolerance are killed.
"""
from __future__ import annotations

import functools

import numpy as np

from .._validate import positive
from .base import AABB, Band, Field, Hits, Intervals, hits_from_intervals

__all__ = ["Union", "Intersection", "Difference", "union_intervals", "intersection_intervals",
           "difference_intervals"]

#: Default span tolerance, relative to the diagonal of the node's bounds (see `CSGField`).
RELATIVE_TOL = 1e-7


# ---------------------------------------------------------------- interval lists

def _compact(mask: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Move the entries of `values` where `mask` holds to the front of their row, pad with +inf."""
    n = mask.shape[0]
    counts = mask.sum(axis=1)
    k = max(int(counts.max()) if n else 0, 1)
    out = np.full((n, k), np.inf)
    rows, cols = np.nonzero(mask)
    pos = np.cumsum(mask, axis=1) - 1
    out[rows, pos[rows, cols]] = values[rows, cols]
    return out


def _tidy(start: np.ndarray, end: np.ndarray, tol: float) -> Intervals:
    """Merge spans separated by a gap <= tol, then drop spans of length <= tol."""
    valid = start < np.inf
    with np.errstate(invalid="ignore"):
        gap = start[:, 1:] - end[:, :-1]
        opens = valid & np.concatenate([np.ones((start.shape[0], 1), dtype=bool), gap > tol], axis=1)
    nxt_opens = np.concatenate([opens[:, 1:], np.zeros((start.shape[0], 1), dtype=bool)], axis=1)
    nxt_valid = np.concatenate([valid[:, 1:], np.zeros((start.shape[0], 1), dtype=bool)], axis=1)
    closes = valid & (nxt_opens | ~nxt_valid)
    s = _compact(opens, start)
    e = _compact(closes, end)
    with np.errstate(invalid="ignore"):
        keep = (s < np.inf) & (e - s > tol)
    return Intervals(_compact(keep, s), _compact(keep, e))


def _sweep(children: list[Intervals], weights: list[int], inside, tol: float) -> Intervals:
    """Combine span lists by an event sweep over each ray.

    Every span of child c adds `weights[c]` at its start and removes it at its
    end; after sorting the events of a ray by t (ends before starts at equal
    t, so a child's count stays 0 or 1) the cumulative sum tells which
    children hold the ray, and `inside(sum)` whether the node does.
    """
    ts, ds = [], []
    for iv, w in zip(children, weights):
        with np.errstate(invalid="ignore"):
            valid = (iv.start < np.inf) & (iv.end > iv.start)
        ts += [np.where(valid, iv.start, np.inf), np.where(valid, iv.end, np.inf)]
        ds += [np.where(valid, w, 0), np.where(valid, -w, 0)]
    t = np.concatenate(ts, axis=1)
    delta = np.concatenate(ds, axis=1).astype(np.int64)
    order = np.lexsort((np.sign(delta), t), axis=1)
    t = np.take_along_axis(t, order, axis=1)
    state = inside(np.cumsum(np.take_along_axis(delta, order, axis=1), axis=1))
    before = np.concatenate([np.zeros((t.shape[0], 1), dtype=bool), state[:, :-1]], axis=1)
    start = _compact(state & ~before, t)
    end = _compact(~state & before, t)
    return _tidy(start, end, tol)


def _check_same_rays(children: list[Intervals]) -> None:
    n = {iv.start.shape[0] for iv in children}
    if len(n) != 1:
        raise ValueError(f"intervals must all hold the same rays, got row counts {sorted(n)}")


def union_intervals(*intervals: Intervals, tol: float = 0.0) -> Intervals:
    """Spans inside at least one of the span lists (the union of the solids along each ray).

    Parameters
    ----------
    *intervals : Intervals
        One or more span lists over the same N rays.
    tol : float, default 0.0
        Gaps and spans no longer than `tol` (in units of t) are removed.

    Returns
    -------
    Intervals
        Sorted, disjoint spans, (N, K) padded with +inf.
    """
    if not intervals:
        raise ValueError("intervals must hold at least one Intervals, got 0")
    _check_same_rays(list(intervals))
    return _sweep(list(intervals), [1] * len(intervals), lambda c: c > 0, tol)


def intersection_intervals(*intervals: Intervals, tol: float = 0.0) -> Intervals:
    """Spans inside every one of the span lists; see `union_intervals` for the arguments."""
    if not intervals:
        raise ValueError("intervals must hold at least one Intervals, got 0")
    _check_same_rays(list(intervals))
    k = len(intervals)
    return _sweep(list(intervals), [1] * k, lambda c: c == k, tol)


def difference_intervals(a: Intervals, b: Intervals, *, tol: float = 0.0) -> Intervals:
    """Spans inside `a` and outside `b`; see `union_intervals` for `tol`."""
    _check_same_rays([a, b])
    # Weights 1 and 2 make the sum 1 exactly where a holds the ray and b does not.
    return _sweep([a, b], [1, 2], lambda c: c == 1, tol)


# ---------------------------------------------------------------- the nodes

def _union_bands(bands) -> Band | None:
    if any(b is None for b in bands):
        return None
    pts = np.concatenate([np.asarray(b.points, dtype=np.float64) for b in bands])
    radius = np.concatenate([np.broadcast_to(np.asarray(b.radius, dtype=np.float64), (len(b.points),))
                             for b in bands])
    return Band(pts, radius)


def _as_fields(fields, name: str) -> tuple[Field, ...]:
    if len(fields) == 0:
        raise ValueError(f"{name} must hold at least one Field, got 0")
    for i, f in enumerate(fields):
        if not isinstance(f, Field):
            raise TypeError(f"{name}[{i}] must be a Field, got {type(f).__name__}")
    return tuple(fields)


class CSGField(Field):
    """Common part of the CSG nodes: children, span tolerance, ray queries through interval lists.

    Attributes
    ----------
    children : tuple of Field
    tol : float
        Spans (and gaps between spans) no longer than `tol` along a ray are
        killed when interval lists are combined. Default: ``RELATIVE_TOL``
        (1e-7) times the diagonal of the node's bounds, well above the root
        tolerance of the generic ray marcher (1e-9 of a diagonal) and far
        below any feature one would model.
    """

    children: tuple[Field, ...]

    def __init__(self, children: tuple[Field, ...], tol: float | None) -> None:
        self.children = children
        self.bounds = self._bounds()
        if tol is None:
            diag = self.bounds.diagonal
            tol = RELATIVE_TOL * (diag if np.isfinite(diag) and diag > 0 else 1.0)
        self.tol = positive(tol, name="tol")
        ls = [c.lipschitz for c in children]
        # min / max of L_i-Lipschitz functions is max(L_i)-Lipschitz.
        self.lipschitz = max(ls) if all(v is not None for v in ls) else None

    def _bounds(self) -> AABB:  # pragma: no cover - abstract
        raise NotImplementedError

    @property
    def band(self) -> Band | None:
        """The union of the children's bands (the surface of a union, intersection or
        difference lies on a child's surface); None if a child has none."""
        return _union_bands([c.band for c in self.children])

    def narrow_band(self, resolution: int) -> Band | None:
        return _union_bands([c.narrow_band(resolution) for c in self.children])

    @property
    def ray_step(self) -> float:
        return min(c.ray_step for c in self.children)

    # ------------------------------------------------------------ points
    def _values(self, p: np.ndarray) -> np.ndarray:
        return np.stack([c.value(p) for c in self.children], axis=1)

    def _pick(self, values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:  # pragma: no cover
        """Index (N,) of the child that gives the node value, and the sign (C,) of its term."""
        raise NotImplementedError

    def _gradient(self, p: np.ndarray) -> np.ndarray:
        values = self._values(p)
        pick, sign = self._pick(values)
        g = np.full(p.shape, np.nan)
        for c, child in enumerate(self.children):
            sel = np.flatnonzero(pick == c)
            if sel.size:
                g[sel] = sign[c] * child.gradient(p[sel])
        g[np.isnan(self._combine(values))] = np.nan
        return g

    def _value(self, p: np.ndarray) -> np.ndarray:
        return self._combine(self._values(p))

    def _combine(self, values: np.ndarray) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    # ------------------------------------------------------------ rays
    def _combine_intervals(self, ivs: list[Intervals]) -> Intervals:  # pragma: no cover - abstract
        raise NotImplementedError

    def _intervals(self, o, d, t_min, t_max) -> Intervals:
        return self._combine_intervals([c._intervals(o, d, t_min, t_max) for c in self.children])

    def _intersect(self, o, d, t_min, t_max) -> Hits:
        # Spans are taken unclipped at t_max: a span cut there would fake a boundary.
        t = hits_from_intervals(self._intervals(o, d, t_min, np.inf), t_min)
        t = np.where(t <= t_max, t, np.inf)
        return self._hits_normals(o, d, t)


class Union(CSGField):
    """Union of solids: f = min_i f_i (f < 0 inside, gradient outward).

    Parameters
    ----------
    *fields : Field
        One or more children.
    tol : float or None, default None
        Span tolerance along rays (see `CSGField`); None: 1e-7 of the bounds' diagonal.

    Notes
    -----
    The gradient is that of the child attaining the minimum. Bounds are the
    union of the children's. A child's NaN (outside its domain) counts as
    outside: the union is NaN only where every child is.
    """

    def __init__(self, *fields: Field, tol: float | None = None) -> None:
        super().__init__(_as_fields(fields, "fields"), tol)

    def _bounds(self) -> AABB:
        return functools.reduce(AABB.union, (c.bounds for c in self.children))

    def _combine(self, values):
        return np.fmin.reduce(values, axis=1)

    def _pick(self, values):
        return np.argmin(np.where(np.isnan(values), np.inf, values), axis=1), np.ones(values.shape[1])

    def _combine_intervals(self, ivs):
        return union_intervals(*ivs, tol=self.tol)


class Intersection(CSGField):
    """Intersection of solids: f = max_i f_i (f < 0 inside, gradient outward).

    Parameters
    ----------
    *fields : Field
        One or more children.
    tol : float or None, default None
        Span tolerance along rays (see `CSGField`); None: 1e-7 of the bounds' diagonal.

    Notes
    -----
    The gradient is that of the child attaining the maximum. Bounds are the
    intersection of the children's (possibly empty: lo > hi, every ray
    misses). A NaN child value makes the node NaN (outside).
    """

    def __init__(self, *fields: Field, tol: float | None = None) -> None:
        super().__init__(_as_fields(fields, "fields"), tol)

    def _bounds(self) -> AABB:
        return functools.reduce(AABB.intersection, (c.bounds for c in self.children))

    def _combine(self, values):
        return np.maximum.reduce(values, axis=1)

    def _pick(self, values):
        return np.argmax(np.where(np.isnan(values), -np.inf, values), axis=1), np.ones(values.shape[1])

    def _combine_intervals(self, ivs):
        return intersection_intervals(*ivs, tol=self.tol)


class Difference(CSGField):
    """Difference of solids a \\ b: f = max(f_a, -f_b) (f < 0 inside, gradient outward).

    Parameters
    ----------
    a, b : Field
        The solid and the part carved out of it.
    tol : float or None, default None
        Span tolerance along rays (see `CSGField`); None: 1e-7 of the bounds' diagonal.

    Notes
    -----
    The gradient is grad f_a where f_a >= -f_b, else -grad f_b. Bounds are
    a's. Where b is NaN (outside its domain) the node is f_a.
    """

    def __init__(self, a: Field, b: Field, *, tol: float | None = None) -> None:
        for name, f in (("a", a), ("b", b)):
            if not isinstance(f, Field):
                raise TypeError(f"{name} must be a Field, got {type(f).__name__}")
        super().__init__((a, b), tol)

    @property
    def a(self) -> Field:
        return self.children[0]

    @property
    def b(self) -> Field:
        return self.children[1]

    def _bounds(self) -> AABB:
        return self.children[0].bounds

    def _combine(self, values):
        fa, fb = values[:, 0], values[:, 1]
        return np.where(np.isnan(fb), fa, np.maximum(fa, -fb))

    def _pick(self, values):
        fa, fb = values[:, 0], values[:, 1]
        use_b = ~np.isnan(fb) & (-fb > fa)
        return use_b.astype(np.int64), np.array([1.0, -1.0])

    def _combine_intervals(self, ivs):
        return difference_intervals(ivs[0], ivs[1], tol=self.tol)
