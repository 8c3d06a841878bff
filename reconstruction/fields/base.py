"""The Field protocol: a signed implicit surface f(x) (< 0 inside) with gradient, bounds and ray queries.

Every surface of the project is a Field: analytic primitives, CSG trees,
instances and the MLS surface over a point cloud. Marching cubes, the ray
caster, the virtual scanner and the metrics take any Field.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .._validate import as_points
from ..roots import illinois_many

__all__ = ["AABB", "Hits", "Intervals", "Band", "Occupancy", "Field", "ray_box", "as_rays", "generic_intervals", "generic_intersect",
           "hits_from_intervals", "central_gradient"]


class AABB(NamedTuple):
    """Axis-aligned box [lo, hi] (both (3,) float)."""

    lo: np.ndarray
    hi: np.ndarray

    @property
    def size(self) -> np.ndarray:
        return self.hi - self.lo

    @property
    def center(self) -> np.ndarray:
        return 0.5 * (self.lo + self.hi)

    @property
    def diagonal(self) -> float:
        return float(np.linalg.norm(self.hi - self.lo))

    def padded(self, margin: float) -> "AABB":
        return AABB(self.lo - margin, self.hi + margin)

    def union(self, other: "AABB") -> "AABB":
        return AABB(np.minimum(self.lo, other.lo), np.maximum(self.hi, other.hi))

    def intersection(self, other: "AABB") -> "AABB":
        return AABB(np.maximum(self.lo, other.lo), np.minimum(self.hi, other.hi))

    @classmethod
    def from_points(cls, points: np.ndarray) -> "AABB":
        p = np.asarray(points, dtype=np.float64)
        return cls(p.min(axis=0), p.max(axis=0))

    def corners(self) -> np.ndarray:
        """The 8 corners, (8, 3)."""
        idx = np.array([[i >> 2 & 1, i >> 1 & 1, i & 1] for i in range(8)], dtype=bool)
        return np.where(idx, self.hi, self.lo)


class Hits(NamedTuple):
    """First ray hits: `t` (N,) with inf on a miss, outward unit `normal` (N, 3) (NaN on a miss)."""

    t: np.ndarray
    normal: np.ndarray


class Intervals(NamedTuple):
    """Inside-spans along rays: `start`, `end` (N, K), sorted, disjoint; unused slots are +inf in both.

    Span j of ray i is the set of t with start[i, j] <= t <= end[i, j] where the
    ray is inside the solid (f < 0). A span may start at -inf or end at +inf for
    unbounded solids clipped by nothing.
    """

    start: np.ndarray
    end: np.ndarray

    @classmethod
    def empty(cls, n: int) -> "Intervals":
        return cls(np.full((n, 1), np.inf), np.full((n, 1), np.inf))

    @property
    def count(self) -> np.ndarray:
        """Number of spans per ray, (N,)."""
        return (self.start < np.inf).sum(axis=1)  # a span may start at -inf; unused slots are +inf


class Band(NamedTuple):
    """A narrow band: the surface is only sought within `radius` of one of `points`.

    Attributes
    ----------
    points : (M, 3) float
        Points near the surface (for example the input cloud).
    radius : float or (M,) float
        Grid nodes farther than this from every point (than point i's own radius, for an
        array) are not evaluated (NaN).
    """

    points: np.ndarray
    radius: float | np.ndarray


class Occupancy(NamedTuple):
    """Cells of a regular grid that may hold the surface: a hint for the ray marcher, which
    evaluates the field only in occupied cells (`generic_intersect`).

    Cell (i, j, k) spans ``lo + cell * (i, j, k)`` to ``lo + cell * (i + 1, j + 1, k + 1)``.
    """

    grid: np.ndarray  # (X, Y, Z) bool
    lo: np.ndarray  # (3,)
    cell: float

    @classmethod
    def around(cls, points: np.ndarray, *, reach: float, cell: float, bounds: "AABB") -> "Occupancy":
        """The cells within `reach` (rounded up to whole cells) of one of `points`, on a grid of
        side `cell` from ``bounds.lo``."""
        lo = bounds.lo
        shape = np.maximum(np.ceil((bounds.hi - lo) / cell).astype(np.int64), 1)
        grid = np.zeros(shape, dtype=bool)
        r = int(np.ceil(reach / cell))
        ijk = np.unique(np.floor((points - lo) / cell).astype(np.int64), axis=0)
        # One shifted copy of the occupied cells per offset of a ball of r cells: (2r+1)^3
        # vectorised passes, r is 2-3 (reach ~ the support, cell half the median support).
        for dx in range(-r, r + 1):
            for dy in range(-r, r + 1):
                for dz in range(-r, r + 1):
                    if dx * dx + dy * dy + dz * dz > (r + 1) ** 2:
                        continue
                    q = ijk + (dx, dy, dz)
                    q = q[np.all((q >= 0) & (q < shape), axis=1)]
                    grid[q[:, 0], q[:, 1], q[:, 2]] = True
        return cls(grid, lo, float(cell))


def as_rays(origins, directions) -> tuple[np.ndarray, np.ndarray]:
    """Validate rays; directions are returned normalised (t is then a Euclidean distance)."""
    o = as_points(origins, name="origins")
    d = as_points(directions, name="directions")
    if o.shape != d.shape:
        raise ValueError(f"origins and directions must have the same shape, got {o.shape} and {d.shape}")
    norm = np.linalg.norm(d, axis=1)
    if np.any(norm == 0):
        raise ValueError(f"directions must be non-zero, got a zero vector in row {int(np.flatnonzero(norm == 0)[0])}")
    return o, d / norm[:, None]


def ray_box(origins: np.ndarray, directions: np.ndarray, box: AABB) -> tuple[np.ndarray, np.ndarray]:
    """Slab test: entry and exit t of each ray through `box` (closed); tnear > tfar where it misses.

    A ray parallel to a slab (d_k = 0) is unconstrained by it when its origin lies within
    the slab, faces included, and misses the box otherwise.
    """
    par = directions == 0
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / np.where(par, 1.0, directions)
        t1 = (box.lo - origins) * inv
        t2 = (box.hi - origins) * inv
    tlo = np.minimum(t1, t2)
    thi = np.maximum(t1, t2)
    inside = (origins >= box.lo) & (origins <= box.hi)
    tlo = np.where(par, np.where(inside, -np.inf, np.inf), tlo)
    thi = np.where(par, np.where(inside, np.inf, -np.inf), thi)
    return tlo.max(axis=1), thi.min(axis=1)


def central_gradient(field: "Field", points: np.ndarray, eps: float | None = None) -> np.ndarray:
    """Gradient by central differences, step `eps` (default 1e-6 of the bounds' diagonal)."""
    p = np.asarray(points, dtype=np.float64)
    if eps is None:
        diag = field.bounds.diagonal
        eps = 1e-6 * (diag if np.isfinite(diag) and diag > 0 else 1.0)
    g = np.empty_like(p)
    for k in range(3):
        e = np.zeros(3)
        e[k] = eps
        g[:, k] = (field.value(p + e) - field.value(p - e)) / (2 * eps)
    return g


class Field:
    """Base class of every implicit surface.

    Subclasses implement `_value` (and, when known, `_gradient`) on validated
    (N, 3) float64 points, and set `bounds`. Sign convention everywhere:
    f < 0 inside, f > 0 outside, gradient pointing outward.

    Attributes
    ----------
    bounds : AABB
        A box holding the whole surface (for unbounded primitives, the clip box).
    lipschitz : float or None
        A bound L with |f(x) - f(y)| <= L |x - y| near the surface, if known;
        the generic ray marcher then steps |f| / L safely.
    ray_step : float
        Sampling step of the generic ray marcher where no Lipschitz bound is known.
    band : Band or None
        Where the surface can be (None: anywhere in `bounds`); marching cubes evaluates only
        there. `narrow_band(resolution)` may narrow it for one grid resolution.
    occupancy : Occupancy or None
        Cells that may hold the surface (None: all of `bounds`); the generic ray marcher
        samples only there.
    """

    bounds: AABB
    lipschitz: float | None = None
    band: Band | None = None
    occupancy: Occupancy | None = None

    def narrow_band(self, resolution: int) -> Band | None:
        """The band marching cubes evaluates at `resolution` cells along the longest side
        (default: `band`)."""
        return self.band

    # ---------------------------------------------------------------- points
    def value(self, points) -> np.ndarray:
        """Signed value (N,): f < 0 inside, f > 0 outside, 0 on the surface."""
        p = as_points(points)
        if p.shape[0] == 0:
            return np.empty(0)
        return self._value(p)

    def gradient(self, points) -> np.ndarray:
        """Gradient (N, 3) of f, pointing outward (analytic when the subclass knows it)."""
        p = as_points(points)
        if p.shape[0] == 0:
            return np.empty((0, 3))
        return self._gradient(p)

    def normal(self, points) -> np.ndarray:
        """Outward unit normal (N, 3): the normalised gradient."""
        g = self.gradient(points)
        n = np.linalg.norm(g, axis=1, keepdims=True)
        with np.errstate(invalid="ignore", divide="ignore"):
            return g / n

    def __call__(self, points) -> np.ndarray:
        return self.value(points)

    def _value(self, p: np.ndarray) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    def _gradient(self, p: np.ndarray) -> np.ndarray:
        return central_gradient(self, p)

    @property
    def ray_step(self) -> float:
        return self.bounds.diagonal / 256.0

    # ---------------------------------------------------------------- rays
    def intersect(self, origins, directions, t_min: float = 0.0, t_max: float = np.inf) -> Hits:
        """First hit of each ray o + t d (d normalised) with t in (t_min, t_max]; t = inf on a miss.

        The normal is the outward unit normal of the surface at the hit.
        """
        o, d = as_rays(origins, directions)
        if o.shape[0] == 0:
            return Hits(np.empty(0), np.empty((0, 3)))
        return self._intersect(o, d, float(t_min), float(t_max))

    def intervals(self, origins, directions, t_min: float = 0.0, t_max: float = np.inf) -> Intervals:
        """Inside-spans of each ray (d normalised), clipped to [t_min, t_max]; see `Intervals`."""
        o, d = as_rays(origins, directions)
        if o.shape[0] == 0:
            return Intervals(np.empty((0, 1)), np.empty((0, 1)))
        return self._intervals(o, d, float(t_min), float(t_max))

    def _intersect(self, o, d, t_min, t_max) -> Hits:
        return generic_intersect(self, o, d, t_min, t_max)

    def _intervals(self, o, d, t_min, t_max) -> Intervals:
        return generic_intervals(self, o, d, t_min, t_max)

    def _hits_normals(self, o, d, t) -> Hits:
        n = np.full(o.shape, np.nan)
        hit = np.isfinite(t)
        if hit.any():
            n[hit] = self.normal(o[hit] + t[hit, None] * d[hit])
        return Hits(t, n)


def _clip(field: Field, o, d, t_min, t_max):
    tn, tf = ray_box(o, d, field.bounds)
    tn = np.maximum(tn, t_min)
    tf = np.minimum(tf, t_max)
    return tn, tf


def _sample_segments(field: Field, o, d, tn, tf, step):
    """Sample f at regular t over [tn, tf] per ray; rays processed in chunks. Yields (idx, ts, fs)."""
    live = np.flatnonzero(tf >= tn)
    if live.size == 0:
        return
    lengths = tf[live] - tn[live]
    nsteps = np.maximum(np.ceil(lengths / step).astype(np.int64), 1)
    # Group rays of similar sample count so a chunk is a dense (R, S) block.
    order = np.argsort(nsteps, kind="stable")
    budget = 2_000_000
    i = 0
    while i < order.size:
        s = int(nsteps[order[min(i + max(budget // int(nsteps[order[i]] + 1), 1) - 1, order.size - 1)]])
        rows = max(budget // (s + 1), 1)
        sel = order[i:i + rows]
        s = int(nsteps[sel].max())
        idx = live[sel]
        frac = np.linspace(0.0, 1.0, s + 1)
        ts = tn[idx, None] + (tf[idx] - tn[idx])[:, None] * frac[None, :]
        pts = o[idx, None, :] + ts[..., None] * d[idx, None, :]
        fs = field.value(pts.reshape(-1, 3)).reshape(ts.shape)
        yield idx, ts, fs
        i += rows


def _refine(field: Field, o, d, ta, tb, fa, fb, rays, tol):
    def f(t, k):
        r = rays[k]
        return field.value(o[r] + t[:, None] * d[r])

    return illinois_many(f, ta, tb, fa, fb, xtol=tol)


def generic_intersect(field: Field, o, d, t_min, t_max) -> Hits:
    """First sign change along each ray by regular sampling within the bounds, refined by Illinois.

    The sampling step is `field.ray_step`; features thinner than a step can be
    missed (the price of a method that needs no formula). A ray starting inside
    (f < 0 at its first sample) reports its exit.
    """
    if field.occupancy is not None:
        return _occupancy_intersect(field, o, d, t_min, t_max, field.occupancy)
    n = o.shape[0]
    t = np.full(n, np.inf)
    tn, tf = _clip(field, o, d, t_min, t_max)
    step = field.ray_step
    tol = 1e-9 * max(field.bounds.diagonal, 1e-12)
    for idx, ts, fs in _sample_segments(field, o, d, tn, tf, step):
        fs = np.where(np.isnan(fs), np.inf, fs)  # outside the domain counts as outside
        # A ray whose first sample lies exactly on the surface (e.g. a tight box face) hits there.
        at_start = fs[:, 0] == 0
        t[idx[at_start]] = ts[at_start, 0]
        s = fs > 0
        change = (s[:, 1:] != s[:, :-1]) & ~at_start[:, None]
        has = change.any(axis=1)
        if not has.any():
            continue
        j = np.argmax(change, axis=1)[has]
        rows = np.flatnonzero(has)
        fa, fb = fs[rows, j], fs[rows, j + 1]
        ta, tb = ts[rows, j], ts[rows, j + 1]
        # A jump from a finite value to the NaN domain edge is not a surface crossing.
        real = np.isfinite(fa) & np.isfinite(fb)
        rows, ta, tb, fa, fb = rows[real], ta[real], tb[real], fa[real], fb[real]
        if rows.size:
            t[idx[rows]] = _refine(field, o, d, ta, tb, fa, fb, idx[rows], tol)
    return field._hits_normals(o, d, t)


def _occupancy_intersect(field: Field, o, d, t_min, t_max, hint: Occupancy) -> Hits:
    """First crossing along each ray with an occupancy hint: march in steps of half a cell,
    evaluate the field only in occupied cells (NaN elsewhere, which bounds no crossing),
    bracket the first sign change between finite samples, refine by Illinois."""
    n = o.shape[0]
    t = np.full(n, np.inf)
    grid, glo, cell = hint
    shape = np.array(grid.shape)
    tn, tf = _clip(field, o, d, t_min, t_max)
    step = 0.5 * cell
    window = 64  # samples per ray per pass: rays that hit early stop early
    active = np.flatnonzero(tf >= tn)
    start = tn.copy()
    prev_f = np.full(n, np.nan)
    prev_t = np.full(n, np.nan)
    tol = 1e-9 * field.bounds.diagonal
    while active.size:
        ts = start[active, None] + step * np.arange(window)[None, :]
        valid = ts <= tf[active, None]
        pts = o[active, None, :] + ts[..., None] * d[active, None, :]
        ijk = np.floor((pts - glo) / cell).astype(np.int64)
        inside = np.all((ijk >= 0) & (ijk < shape), axis=2) & valid
        occ = np.zeros(ts.shape, dtype=bool)
        ii = ijk[inside]
        occ[inside] = grid[ii[:, 0], ii[:, 1], ii[:, 2]]
        fs = np.full(ts.shape, np.nan)
        if occ.any():
            fs[occ] = field.value(pts[occ])
        # Prepend the last sample of the previous window so crossings at the seam are seen.
        f_all = np.concatenate([prev_f[active, None], fs], axis=1)
        t_all = np.concatenate([prev_t[active, None], ts], axis=1)
        fin = np.isfinite(f_all)
        pair = fin[:, 1:] & fin[:, :-1] & ((f_all[:, 1:] > 0) != (f_all[:, :-1] > 0))
        has = pair.any(axis=1)
        if has.any():
            rows = np.flatnonzero(has)
            j = np.argmax(pair[rows], axis=1)
            ta, tb = t_all[rows, j], t_all[rows, j + 1]
            fa, fb = f_all[rows, j], f_all[rows, j + 1]
            rays = active[rows]

            def f(tt, k):
                r = rays[k]
                v = field.value(o[r] + tt[:, None] * d[r])
                return np.where(np.isnan(v), 0.0, v)

            t[rays] = illinois_many(f, ta, tb, fa, fb, xtol=tol)
        prev_f[active] = fs[:, -1]
        prev_t[active] = ts[:, -1]
        start[active] = ts[:, -1] + step
        keep = ~has & (start[active] <= tf[active])
        active = active[keep]
    return field._hits_normals(o, d, t)


def generic_intervals(field: Field, o, d, t_min, t_max) -> Intervals:
    """Inside-spans by regular sampling within the bounds; every sign change refined by Illinois.

    A ray whose first sample is inside opens a span at its entry into the
    clipped range; one whose last sample is inside closes its span there.
    Crossings next to the NaN domain edge are placed at the middle of their
    sampling step (there is no sign change to refine).
    """
    n = o.shape[0]
    tn, tf = _clip(field, o, d, t_min, t_max)
    step = field.ray_step
    tol = 1e-9 * max(field.bounds.diagonal, 1e-12)
    # Boundaries as (ray, t, order-key): key -1 opens a span at tn, the sample index j orders the
    # crossings, and the largest key closes a span still open at tf.
    all_rays, all_t, all_k = [], [], []
    last = np.iinfo(np.int64).max
    for idx, ts, fs in _sample_segments(field, o, d, tn, tf, step):
        fs = np.where(np.isnan(fs), np.inf, fs)
        inside = fs < 0
        opens = idx[inside[:, 0]]
        all_rays.append(opens)
        all_t.append(tn[opens])
        all_k.append(np.full(opens.size, -1, dtype=np.int64))
        rr, jj = np.nonzero(inside[:, 1:] != inside[:, :-1])
        if rr.size:
            fa, fb = fs[rr, jj], fs[rr, jj + 1]
            fin = np.isfinite(fa) & np.isfinite(fb)
            roots = 0.5 * (ts[rr, jj] + ts[rr, jj + 1])
            if fin.any():
                roots[fin] = _refine(field, o, d, ts[rr, jj][fin], ts[rr, jj + 1][fin], fa[fin], fb[fin],
                                     idx[rr][fin], tol)
            all_rays.append(idx[rr])
            all_t.append(roots)
            all_k.append(jj.astype(np.int64))
        closes = idx[inside[:, -1]]
        all_rays.append(closes)
        all_t.append(tf[closes])
        all_k.append(np.full(closes.size, last, dtype=np.int64))
    if not all_rays:
        return Intervals.empty(n)
    rays = np.concatenate(all_rays)
    tt = np.concatenate(all_t)
    kk = np.concatenate(all_k)
    if rays.size == 0:
        return Intervals.empty(n)
    order = np.lexsort((kk, rays))
    rays, tt = rays[order], tt[order]
    # Rank of each boundary within its ray: even ranks open a span, odd ranks close it; an odd
    # trailing boundary (none in exact arithmetic, as the inside state alternates) is dropped.
    counts = np.bincount(rays, minlength=n)
    first = np.cumsum(counts) - counts
    rank = np.arange(rays.size) - first[rays]
    keep = rank < 2 * (counts[rays] // 2)
    rays, tt, rank = rays[keep], tt[keep], rank[keep]
    kmax = max(int((counts // 2).max()), 1)
    start = np.full((n, kmax), np.inf)
    end = np.full((n, kmax), np.inf)
    is_start = rank % 2 == 0
    start[rays[is_start], rank[is_start] // 2] = tt[is_start]
    end[rays[~is_start], rank[~is_start] // 2] = tt[~is_start]
    return Intervals(start, end)


def hits_from_intervals(iv: Intervals, t_min: float) -> np.ndarray:
    """First surface crossing after t_min from inside-spans: the first start > t_min, or, for a
    ray whose origin is inside a span, that span's end."""
    s, e = iv.start, iv.end
    cand = np.where(s > t_min, s, np.where(e > t_min, e, np.inf))
    return cand.min(axis=1) if cand.shape[1] else np.full(s.shape[0], np.inf)
