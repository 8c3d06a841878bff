"""Marching cubes over a Field: dense or narrow-band, in bricks evaluated in parallel, welded into one mesh."""
from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from contextlib import nullcontext
from typing import TYPE_CHECKING, Callable, NamedTuple

import numpy as np
from numba import njit
from skimage.measure import marching_cubes as _skimage_marching_cubes

from ._validate import as_points, integer, positive
from .errors import EmptySurfaceError
from .fields.base import AABB, Band
from .meshdata import MeshData
from .roots import illinois_many

if TYPE_CHECKING:
    import trimesh

__all__ = ["Band", "Grid", "marching_cubes", "marching_cubes_arrays", "dense_grid", "mesh_bricks", "weld_keyed", "grid_geometry"]

# Vertex kinds in the weld key: at a grid node, on an x/y/z edge, or inside a cell
# (Lewiner's extra vertex of the ambiguous cases).
_NODE, _EDGE_X, _EDGE_Y, _EDGE_Z, _INTERIOR = 0, 1, 2, 3, 4
_KINDS = 5
#: `dense_grid` evaluates at most this many nodes per call of ``field.value``.
DENSE_CHUNK = 1_000_000


class Grid(NamedTuple):
    """Node values of a regular grid: node (i, j, k) lies at ``origin + spacing * (i, j, k)``.

    Attributes
    ----------
    values : (NX, NY, NZ) float
        Field values at the nodes: f < 0 inside, f > 0 outside, NaN outside the domain.
    origin : (3,) float
        Position of node (0, 0, 0).
    spacing : float
        Edge length of the cubic voxels.
    """

    values: np.ndarray
    origin: np.ndarray
    spacing: float


# ---------------------------------------------------------------- validation

def _check_field(field) -> None:
    if not (hasattr(field, "value") and hasattr(field, "gradient") and hasattr(field, "bounds")):
        raise TypeError(f"field must be a Field (with value, gradient and bounds), got {type(field).__name__}")


def _as_box(bounds, *, name: str = "bounds") -> AABB:
    try:
        lo, hi = bounds
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{name} must be an AABB or a pair (lo, hi) of 3-vectors, got {type(bounds).__name__}") from exc
    box = as_points(np.stack([np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)]), name=name)
    if np.any(box[1] < box[0]) or not np.any(box[1] > box[0]):
        raise ValueError(f"{name} must have hi >= lo on every axis and a positive extent, got lo={box[0].tolist()}, "
                         f"hi={box[1].tolist()}")
    return AABB(box[0], box[1])


def _as_band(band) -> Band:
    try:
        points, radius = band.points, band.radius
    except AttributeError as exc:
        raise TypeError(f"band must be a Band(points, radius), got {type(band).__name__}") from exc
    points = as_points(points, name="band.points")
    if np.ndim(radius) == 0:
        return Band(points, positive(radius, name="band.radius"))
    r = np.asarray(radius, dtype=np.float64)
    if r.shape != (points.shape[0],) or not (np.isfinite(r).all() and (r > 0).all()):
        raise ValueError(f"band.radius must be a positive number or one per band point ({points.shape[0]},), "
                         f"got shape {r.shape}")
    return Band(points, r)


def grid_geometry(field, resolution: int, bounds=None) -> tuple[np.ndarray, float, np.ndarray]:
    """Origin, spacing and cell counts of the grid `marching_cubes` meshes `field` on."""
    return _grid_geometry(field, resolution, bounds)


def _grid_geometry(field, resolution: int, bounds) -> tuple[np.ndarray, float, np.ndarray]:
    """Origin, spacing and cell counts of the grid (cubic voxels, `resolution` cells on the longest side)."""
    if bounds is None:
        fb = field.bounds
        lo, hi = np.asarray(fb[0], dtype=np.float64), np.asarray(fb[1], dtype=np.float64)
        if not (np.isfinite(lo).all() and np.isfinite(hi).all()):
            raise ValueError(f"bounds must be given for a field with unbounded bounds, got lo={lo.tolist()}, "
                             f"hi={hi.tolist()}")
        box = _as_box((lo, hi), name="field.bounds")
        # Two voxels of margin so that the surface never touches the outer nodes.
        box = box.padded(2.0 * float(np.max(box.size)) / resolution)
    else:
        box = _as_box(bounds)
    spacing = float(np.max(box.size)) / resolution
    cells = np.maximum(np.ceil(box.size / spacing - 1e-9).astype(np.int64), 1)
    cells[int(np.argmax(box.size))] = resolution
    origin = box.center - 0.5 * cells * spacing
    return origin, spacing, cells


# ---------------------------------------------------------------- dense grid

def dense_grid(field, resolution: int = 128, bounds=None) -> Grid:
    """Evaluate `field` at every node of a regular grid (the toy, whole-box version).

    Parameters
    ----------
    field : Field
        Surface to sample; f < 0 inside, f > 0 outside, NaN outside its domain.
    resolution : int, default 128
        Number of cubic cells along the longest side of the box. Range 2-1024
        (memory grows with its cube: 8 bytes per node).
    bounds : AABB or (lo, hi), optional
        Box to sample; default `field.bounds` padded by two voxels.

    Returns
    -------
    Grid
        ``values`` (NX, NY, NZ) with ``NX = cells_x + 1`` nodes, ``origin``, ``spacing``.
    """
    _check_field(field)
    resolution = integer(resolution, name="resolution", minimum=2)
    origin, spacing, cells = _grid_geometry(field, resolution, bounds)
    shape = tuple(int(c) + 1 for c in cells)
    values = np.empty(shape)
    j, k = np.meshgrid(np.arange(shape[1]), np.arange(shape[2]), indexing="ij")
    yz = np.stack([j.ravel(), k.ravel()], axis=1) * spacing + origin[1:]
    # Whole x-slabs, at most DENSE_CHUNK nodes per call: a small temporary, and calls large
    # enough for a field that evaluates in parallel.
    slabs = max(1, DENSE_CHUNK // yz.shape[0])
    for i0 in range(0, shape[0], slabs):
        xs = origin[0] + np.arange(i0, min(i0 + slabs, shape[0])) * spacing
        pts = np.empty((xs.size, yz.shape[0], 3))
        pts[..., 0] = xs[:, None]
        pts[..., 1:] = yz[None]
        values[i0:i0 + xs.size] = np.asarray(field.value(pts.reshape(-1, 3)), dtype=np.float64).reshape(
            xs.size, *shape[1:])
    return Grid(values, origin, spacing)


# ---------------------------------------------------------------- bricks

def _brick_ranges(cells: np.ndarray, brick: int) -> np.ndarray:
    """(B, 2, 3) int: first node and node count of every brick (bricks share their boundary nodes)."""
    nb = -(-cells // brick)
    ids = np.stack(np.meshgrid(*(np.arange(n) for n in nb), indexing="ij"), axis=-1).reshape(-1, 3)
    lo = ids * brick
    count = np.minimum(lo + brick, cells) - lo + 1
    return np.stack([lo, count], axis=1)


def _band_pairs(ranges, cells, brick, origin, spacing, band: Band) -> tuple[np.ndarray, np.ndarray]:
    """Band points grouped by the bricks whose box their radius-ball may touch.

    Returns ``order`` (P,) point indices sorted by brick and ``start`` (B + 1,)
    offsets: the points of brick b are ``order[start[b]:start[b + 1]]``.
    Conservative (box of the ball against the brick box); exact per node later.
    """
    nb = -(-cells // brick)
    pts, r = band.points, band.radius
    if np.ndim(r):
        r = r[:, None]
    side = brick * spacing
    lo_b = np.floor((pts - r - origin) / side).astype(np.int64)
    hi_b = np.floor((pts + r - origin) / side).astype(np.int64)
    # Bricks share their boundary node planes; a node on one is evaluated by either brick.
    lo_b = np.clip(lo_b, 0, nb - 1)
    hi_b = np.clip(hi_b, 0, nb - 1)
    outside = np.any((pts + r < origin) | (pts - r > origin + cells * spacing), axis=1)
    span = int((hi_b - lo_b).max(initial=0)) + 1
    point_ids, brick_ids = [], []
    # Loop over the (few) brick offsets a ball can span, never over points.
    for dx in range(span):
        for dy in range(span):
            for dz in range(span):
                b = lo_b + (dx, dy, dz)
                ok = ~outside & np.all(b <= hi_b, axis=1)
                point_ids.append(np.flatnonzero(ok))
                bb = b[ok]
                brick_ids.append((bb[:, 0] * nb[1] + bb[:, 1]) * nb[2] + bb[:, 2])
    point_ids = np.concatenate(point_ids)
    brick_ids = np.concatenate(brick_ids)
    sort = np.argsort(brick_ids, kind="stable")
    start = np.searchsorted(brick_ids[sort], np.arange(ranges.shape[0] + 1))
    return point_ids[sort], start


@njit(cache=True, nogil=True)
def _band_mask(points, radii, origin, spacing, lo, shape):
    """Nodes of one brick within radii[p] of a point p (world units, node x = origin + (lo + i) spacing)."""
    mask = np.zeros((shape[0], shape[1], shape[2]), dtype=np.bool_)
    for p in range(points.shape[0]):
        radius = radii[p]
        r2 = radius * radius
        i0 = np.empty(3, dtype=np.int64)
        i1 = np.empty(3, dtype=np.int64)
        for a in range(3):
            u = (points[p, a] - origin[a]) / spacing - lo[a]
            i0[a] = max(int(np.floor(u - radius / spacing)), 0)
            i1[a] = min(int(np.ceil(u + radius / spacing)), shape[a] - 1)
        for i in range(i0[0], i1[0] + 1):
            dx = origin[0] + (lo[0] + i) * spacing - points[p, 0]
            for j in range(i0[1], i1[1] + 1):
                dy = origin[1] + (lo[1] + j) * spacing - points[p, 1]
                for k in range(i0[2], i1[2] + 1):
                    dz = origin[2] + (lo[2] + k) * spacing - points[p, 2]
                    if dx * dx + dy * dy + dz * dz <= r2:
                        mask[i, j, k] = True
    return mask


def _node_positions(origin, spacing, lo, shape) -> np.ndarray:
    """(N, 3) world positions of a brick's nodes in C order: x_a = origin_a + (lo_a + i_a) spacing."""
    pts = np.empty(shape + (3,))
    for a in range(3):
        coord = origin[a] + (lo[a] + np.arange(shape[a])) * spacing
        view = [None, None, None]
        view[a] = slice(None)
        pts[..., a] = coord[tuple(view)]
    return pts.reshape(-1, 3)


def _bricks_far_by_lipschitz(field, ranges, origin, spacing, lipschitz: float) -> np.ndarray:
    """Mask of the bricks that provably hold no zero: |f(centre)| > L * half-diagonal, corners of one sign."""
    lo = origin + ranges[:, 0] * spacing
    hi = origin + (ranges[:, 0] + ranges[:, 1] - 1) * spacing
    box_corners = np.array([[i >> 2 & 1, i >> 1 & 1, i & 1] for i in range(8)], dtype=bool)
    corners = np.where(box_corners[None], hi[:, None], lo[:, None])  # (B, 8, 3)
    centre = 0.5 * (lo + hi)
    probe = np.concatenate([centre[:, None], corners], axis=1)  # (B, 9, 3)
    f = np.asarray(field.value(probe.reshape(-1, 3)), dtype=np.float64).reshape(-1, 9)
    half = 0.5 * np.linalg.norm(hi - lo, axis=1)
    with np.errstate(invalid="ignore"):
        one_sign = np.all(f > 0, axis=1) | np.all(f < 0, axis=1)
        return one_sign & (np.abs(f[:, 0]) > lipschitz * half)


def _cell_corners_all(a: np.ndarray, op) -> np.ndarray:
    """Reduce the 8 corner values of every cell of node array `a` with `op` (np.logical_and, np.minimum, ...)."""
    out = a[:-1, :-1, :-1]
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                if dx or dy or dz:
                    out = op(out, a[dx:a.shape[0] - 1 + dx, dy:a.shape[1] - 1 + dy, dz:a.shape[2] - 1 + dz])
    return out


# ---------------------------------------------------------------- surface tracking in the band
#
# A band holds 3-5x the nodes that the crossing cells need (the MLS band of a 20k-point torus:
# 687k nodes evaluated, 217k of them corners of a cell the surface crosses), and the field
# evaluation is most of the time. Tracking evaluates the corners of the cells that hold a band
# point (the seeds) and then only the cells across a face with a sign change of a crossing cell,
# wave by wave, until no new cell comes: the classic continuation polygonizer (Bloomenthal,
# "An implicit surface polygonizer", Graphics Gems IV), restricted to the band. Marching cubes
# then runs per brick on the values found, as before. A component of the zero set is meshed
# exactly as the full band meshes it when one of its cells holds a band point; one that lies
# farther than a cell from every point (an MLS extrapolation off the data) is not meshed.
# skimage has no sparse or tracking marching cubes, hence the hand-written kernels.

#: Empty slot of the open-addressing tables below.
_EMPTY = -1


@njit(cache=True, nogil=True, inline="always")
def _slot(tk, key):
    """Slot of `key` in the table keys `tk` (its own, or the empty one where it would go)."""
    mask = tk.shape[0] - 1
    h = (key * 2654435761) & mask
    while tk[h] != _EMPTY and tk[h] != key:
        h = (h + 1) & mask
    return h


@njit(cache=True, nogil=True)
def _table_put(tk, tv, keys, vals):
    """Insert keys (not yet present) with their values."""
    for i in range(keys.shape[0]):
        h = _slot(tk, keys[i])
        tk[h] = keys[i]
        tv[h] = vals[i]


@njit(cache=True, nogil=True)
def _table_set(tk, tv, keys, vals):
    """Set the values of keys already in the table."""
    for i in range(keys.shape[0]):
        tv[_slot(tk, keys[i])] = vals[i]


@njit(cache=True, nogil=True)
def _table_add_new(tk, tv, keys):
    """Add `keys` (value NaN) and return the mask of the first occurrence of each new one."""
    out = np.empty(keys.shape[0], dtype=np.bool_)
    for i in range(keys.shape[0]):
        h = _slot(tk, keys[i])
        out[i] = tk[h] == _EMPTY
        if out[i]:
            tk[h] = keys[i]
            tv[h] = np.nan
    return out


@njit(cache=True, nogil=True)
def _in_band(nodes, brick, nb, slot_of_brick, masks):
    """Whether each node (i, j, k) lies in the band: the mask of the brick whose lower planes
    hold it (a node on the planes two bricks share is in both their masks)."""
    out = np.zeros(nodes.shape[0], dtype=np.bool_)
    for q in range(nodes.shape[0]):
        b0 = min(nodes[q, 0] // brick, nb[0] - 1)
        b1 = min(nodes[q, 1] // brick, nb[1] - 1)
        b2 = min(nodes[q, 2] // brick, nb[2] - 1)
        s = slot_of_brick[(b0 * nb[1] + b1) * nb[2] + b2]
        if s >= 0:
            out[q] = masks[s, nodes[q, 0] - b0 * brick, nodes[q, 1] - b1 * brick, nodes[q, 2] - b2 * brick]
    return out


@njit(cache=True, nogil=True)
def _examine_cells(cells_q, cells, node_dims, tk, tv, crossing, nbrs):
    """For each cell (i, j, k) of `cells_q`, all of whose corners are in the table: whether it
    crosses the zero level (a corner >= 0 and one <= 0, every corner finite), and for a
    crossing cell the neighbour across each face with such a sign change (nbrs[6 q + f], or -1)."""
    ny, nz = node_dims[1], node_dims[2]
    v = np.empty(8)
    for q in range(cells_q.shape[0]):
        ci, cj, ck = cells_q[q, 0], cells_q[q, 1], cells_q[q, 2]
        for f in range(6):
            nbrs[6 * q + f] = -1
        crossing[q] = False
        finite = True
        for c in range(8):
            key = ((ci + (c >> 2 & 1)) * ny + cj + (c >> 1 & 1)) * nz + ck + (c & 1)
            h = _slot(tk, key)
            v[c] = tv[h] if tk[h] == key else np.nan
            if not np.isfinite(v[c]):
                finite = False
        if not finite:
            continue
        pos = neg = False
        for c in range(8):
            pos |= v[c] >= 0.0
            neg |= v[c] <= 0.0
        if not (pos and neg):
            continue
        crossing[q] = True
        for a in range(3):
            bit = 2 - a  # corner c has offset (c >> 2 & 1, c >> 1 & 1, c & 1)
            for side in range(2):
                fpos = fneg = False
                for c in range(8):
                    if (c >> bit & 1) == side:
                        fpos |= v[c] >= 0.0
                        fneg |= v[c] <= 0.0
                if not (fpos and fneg):
                    continue
                n0, n1, n2 = ci, cj, ck
                step = 1 if side == 1 else -1
                if a == 0:
                    n0 += step
                elif a == 1:
                    n1 += step
                else:
                    n2 += step
                if 0 <= n0 < cells[0] and 0 <= n1 < cells[1] and 0 <= n2 < cells[2]:
                    nbrs[6 * q + 2 * a + side] = (n0 * cells[1] + n1) * cells[2] + n2


@njit(cache=True, nogil=True)
def _gather_brick(tk, tv, lo, shape, node_dims):
    """A brick's node values from the table (NaN where none was evaluated)."""
    out = np.empty((shape[0], shape[1], shape[2]))
    for i in range(shape[0]):
        for j in range(shape[1]):
            for k in range(shape[2]):
                key = ((lo[0] + i) * node_dims[1] + lo[1] + j) * node_dims[2] + lo[2] + k
                h = _slot(tk, key)
                out[i, j, k] = tv[h] if tk[h] == key else np.nan
    return out


class _Table:
    """A growing open-addressing hash table of int64 keys (grid nodes or cells) in numpy
    arrays for the kernels above; kept at most half full."""

    def __init__(self, expected: int):
        cap = 1 << max(10, int(2 * max(expected, 1) - 1).bit_length())
        self.keys = np.full(cap, _EMPTY, dtype=np.int64)
        self.vals = np.empty(cap)
        self.size = 0

    def reserve(self, more: int):
        if 2 * (self.size + more) <= self.keys.shape[0]:
            return
        old_k, old_v = self.keys, self.vals
        live = old_k != _EMPTY
        self.__init__(self.size + more)
        _table_put(self.keys, self.vals, old_k[live], old_v[live])

    def add_new(self, keys):
        """Add `keys` (repeats allowed); the mask of the first occurrence of each new one."""
        self.reserve(keys.shape[0])
        new = _table_add_new(self.keys, self.vals, keys)
        self.size += int(new.sum())
        return new

    def set(self, keys, vals):
        _table_set(self.keys, self.vals, keys, vals)


_CORNERS = np.array([[c >> 2 & 1, c >> 1 & 1, c & 1] for c in range(8)], dtype=np.int64)


def _unravel(keys, dims):
    """(K, 3) indices of linear keys (C order over `dims`)."""
    return np.stack(np.unravel_index(keys, tuple(int(d) for d in dims)), axis=1).astype(np.int64)


def _track(field, origin, spacing, cells, brick, band, ranges, order, start, pool, progress):
    """Surface tracking in the band (see above): the node values, the bricks holding a crossing
    cell and the number of nodes evaluated."""
    node_dims = np.asarray(cells) + 1
    nb = -(-np.asarray(cells) // brick)
    banded = np.flatnonzero(np.diff(start) > 0)
    slot_of_brick = np.full(ranges.shape[0], -1, dtype=np.int64)
    slot_of_brick[banded] = np.arange(banded.size)
    masks = np.zeros((banded.size, brick + 1, brick + 1, brick + 1), dtype=bool)

    def mask_job(s):
        b = banded[s]
        lo, count = ranges[b]
        sel = order[start[b]:start[b + 1]]
        radii = band.radius[sel] if np.ndim(band.radius) else np.full(sel.size, float(band.radius))
        masks[s, :count[0], :count[1], :count[2]] = _band_mask(band.points[sel], radii, origin, spacing, lo, count)

    list(pool.map(mask_job, range(banded.size)) if pool is not None else map(mask_job, range(banded.size)))

    # Seeds: the cells that hold a band point.
    c = np.floor((band.points - origin) / spacing)
    inside = np.all(np.isfinite(c), axis=1)
    c = np.clip(c[inside], 0, np.asarray(cells) - 1).astype(np.int64)
    wave = np.unique((c[:, 0] * cells[1] + c[:, 1]) * cells[2] + c[:, 2])
    values = _Table(8 * wave.size)
    seen = _Table(2 * wave.size)
    seen.add_new(wave)
    crossing_cells = [np.empty(0, dtype=np.int64)]  # none when the band has no point
    evaluated = 0
    waves = 0
    while wave.size:
        cq = _unravel(wave, cells)
        corners = (((cq[:, None, 0] + _CORNERS[None, :, 0]) * node_dims[1] + cq[:, None, 1] + _CORNERS[None, :, 1])
                   * node_dims[2] + cq[:, None, 2] + _CORNERS[None, :, 2]).ravel()
        todo = corners[values.add_new(corners)]  # NaN until evaluated below
        if todo.size:
            ijk = _unravel(todo, node_dims)
            vals = np.full(todo.size, np.nan)
            near = _in_band(ijk, brick, nb, slot_of_brick, masks)
            if near.any():
                # origin + index * spacing, as `_node_positions` computes it (bit-identical nodes).
                vals[near] = np.asarray(field.value(origin + ijk[near] * spacing), dtype=np.float64)
                evaluated += int(near.sum())
            values.set(todo, vals)
        crossing = np.empty(wave.size, dtype=bool)
        nbrs = np.empty(6 * wave.size, dtype=np.int64)
        _examine_cells(cq, np.asarray(cells, dtype=np.int64), node_dims, values.keys, values.vals, crossing, nbrs)
        crossing_cells.append(wave[crossing])
        nbrs = nbrs[nbrs >= 0]
        wave = nbrs[seen.add_new(nbrs)]
        waves += 1
        if progress is not None:
            progress(0.8 * (1.0 - 1.0 / (waves + 1)))
    cross = _unravel(np.concatenate(crossing_cells), cells) // brick
    bricks = np.unique((cross[:, 0] * nb[1] + cross[:, 1]) * nb[2] + cross[:, 2])
    return values, bricks, evaluated


def _mesh_brick(field, lo, count, origin, spacing, node_dims, band_points, band_radius):
    """Evaluate one brick and run skimage's marching cubes on it.

    Returns the number of field evaluations and (keys (V,), positions (V, 3) in global
    index units, faces (F, 3)), or None in place of the latter where no cell crosses.
    Edge and node vertices are recomputed in float64 from the node values (skimage
    works in float32), which makes a vertex shared by two bricks bit-identical.
    """
    shape = (int(count[0]), int(count[1]), int(count[2]))
    pts = _node_positions(origin, spacing, lo, shape)
    if band_points is not None:
        near = _band_mask(band_points, band_radius, origin, spacing, lo, np.array(shape)).reshape(-1)
        if not near.any():
            return 0, None
        values = np.full(pts.shape[0], np.nan)
        values[near] = field.value(pts[near])
    else:
        values = np.asarray(field.value(pts), dtype=np.float64)
    evaluated = int(near.sum()) if band_points is not None else pts.shape[0]
    return evaluated, _mesh_values(values.reshape(shape), lo, shape, node_dims)


def _mesh_values(vol, lo, shape, node_dims):
    """Marching cubes on one brick's node values (NaN = outside the domain); see `_mesh_brick`."""
    finite = np.isfinite(vol)
    if finite.all():
        if not (vol.min() <= 0 <= vol.max()) or vol.min() == vol.max():
            return None
        filled, mask = vol, None
    else:
        cell_ok = _cell_corners_all(finite, np.logical_and)
        if not cell_ok.any():
            return None
        filled = np.where(finite, vol, 1.0)  # masked cells never read these
        if not (filled.min() <= 0 <= filled.max()):
            return None
        # skimage keys a cell's mask entry on its highest-index corner.
        mask = np.zeros(shape, dtype=bool)
        mask[1:, 1:, 1:] = cell_ok
    # With skimage's default gradient_direction="descent" and f < 0 inside, faces come out
    # counter-clockwise seen from outside (a closed mesh has positive volume): no flip needed.
    try:
        verts, faces, _, _ = _skimage_marching_cubes(filled, 0.0, mask=mask, allow_degenerate=True)
    except (ValueError, RuntimeError):
        return None  # no crossing in the unmasked cells
    if faces.shape[0] == 0:
        return None
    c = verts.astype(np.float64)
    r = np.round(c)
    frac = c != r
    nfrac = frac.sum(axis=1)
    kind = np.full(c.shape[0], _INTERIOR, dtype=np.int64)
    kind[nfrac == 0] = _NODE
    edge = nfrac == 1
    axis = np.argmax(frac, axis=1)
    kind[edge] = _EDGE_X + axis[edge]
    base = np.where(frac, np.floor(c), r).astype(np.int64)
    base = np.minimum(base, np.array(shape) - 1)
    g = base + lo
    # Global index positions: integer part first, then the fraction, so that a vertex shared
    # by two bricks (or computed in a single one) comes out bit-identical.
    pos = c + lo  # interior vertices: skimage's (float32) position
    pos[nfrac == 0] = g[nfrac == 0]
    if edge.any():
        e = np.flatnonzero(edge)
        a = axis[e]
        rows = np.arange(e.size)
        i0 = base[e]
        i1 = i0.copy()
        i1[rows, a] += 1
        f0 = vol[i0[:, 0], i0[:, 1], i0[:, 2]]
        f1 = vol[i1[:, 0], i1[:, 1], i1[:, 2]]
        den = f0 - f1
        with np.errstate(invalid="ignore", divide="ignore"):
            t = np.where(den != 0, f0 / np.where(den != 0, den, 1.0), c[e, a] - i0[rows, a])
        p = g[e].astype(np.float64)
        p[rows, a] += np.clip(t, 0.0, 1.0)
        pos[e] = p
    keys = ((g[:, 0] * node_dims[1] + g[:, 1]) * node_dims[2] + g[:, 2]) * _KINDS + kind
    return keys, pos, faces.astype(np.int64)


def weld_keyed(parts):
    """Merge meshes whose vertices carry global grid keys (brick meshes, or the meshes of the
    tiles of a distributed run): the first position of each key is kept, faces that
    collapsed and vertices no face uses are dropped.

    `parts` is a sequence of (keys (V,), positions (V, k), faces (F, 3)) (positions may carry
    more columns than 3: normals, colours). Returns (keys, positions, faces) welded.
    """
    keys = np.concatenate([p[0] for p in parts])
    pos = np.concatenate([p[1] for p in parts])
    offsets = np.cumsum([0] + [p[0].shape[0] for p in parts[:-1]])
    faces = np.concatenate([p[2] + o for p, o in zip(parts, offsets)])
    ukeys, first, inverse = np.unique(keys, return_index=True, return_inverse=True)
    vertices = pos[first]
    faces = inverse.reshape(-1)[faces]
    good = (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])
    faces = faces[good]
    used = np.zeros(vertices.shape[0], dtype=bool)
    used[faces.ravel()] = True
    remap = np.cumsum(used) - 1
    return ukeys[used], vertices[used], remap[faces]


def _weld(parts):
    """Merge brick meshes by vertex key (`weld_keyed`, keys dropped)."""
    _, vertices, faces = weld_keyed(parts)
    return vertices, faces


def _unit_gradient(field, points: np.ndarray) -> np.ndarray:
    g = np.asarray(field.gradient(points), dtype=np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        return g / np.linalg.norm(g, axis=1, keepdims=True)


def _project(field, vertices: np.ndarray, spacing: float) -> np.ndarray:
    """Move vertices onto f = 0 along their gradient line, within one voxel either way (Illinois)."""
    n = _unit_gradient(field, vertices)
    ok = np.isfinite(n).all(axis=1)
    v = vertices.copy()
    rows = np.flatnonzero(ok)
    if rows.size == 0:
        return v
    a = np.full(rows.size, -spacing)
    b = np.full(rows.size, spacing)
    fa = np.asarray(field.value(v[rows] + a[:, None] * n[rows]), dtype=np.float64)
    fb = np.asarray(field.value(v[rows] + b[:, None] * n[rows]), dtype=np.float64)
    with np.errstate(invalid="ignore"):
        br = np.isfinite(fa) & np.isfinite(fb) & (fa * fb <= 0)
    rows, a, b, fa, fb = rows[br], a[br], b[br], fa[br], fb[br]
    if rows.size == 0:
        return v
    base, dirs = v[rows], n[rows]

    def f(s, k):
        return field.value(base[k] + s[:, None] * dirs[k])

    s = illinois_many(f, a, b, fa, fb, xtol=1e-13 * spacing, max_iter=100)
    v[rows] = base + s[:, None] * dirs
    return v


def marching_cubes(field, *, resolution: int = 128, bounds=None, band: Band | None = None, brick: int = 32,
                   project: bool = False, workers: int | None = None, track: bool = True,
                   progress: Callable[[float], None] | None = None) -> "trimesh.Trimesh":
    """Polygonize the zero set of `field` by marching cubes over a regular grid, brick by brick.

    Parameters
    ----------
    field : Field
        Surface to polygonize: f < 0 inside, f > 0 outside, NaN outside its domain
        (cells with a NaN corner are skipped, leaving the mesh open there).
    resolution : int, default 128
        Number of cubic cells along the longest side of the box. Range 16-1024;
        the mesh has about 2 (resolution * area / box side ** 2) faces.
    bounds : AABB or (lo, hi), optional
        Box to polygonize; default `field.bounds` padded by two voxels of the
        default-box grid.
    band : Band, optional
        Narrow band: only bricks within ``band.radius`` of a band point are
        evaluated, and nodes farther than the radius from every point are NaN.
        Default: the field's own, ``field.narrow_band(resolution)`` (None: the whole box).
        Time and memory then follow the surface area, not the box volume.
    brick : int, default 32
        Cells per brick side (bricks share boundary nodes and are welded). Range 8-128.
    project : bool, default False
        Move every vertex onto the exact surface by root finding along the
        gradient line, bracketed within one voxel either way.
    workers : int, optional
        Threads evaluating bricks; default ``os.cpu_count()``.
    track : bool, default True
        With a band: evaluate only what surface tracking reaches, the corners of the cells
        that hold a band point and, wave by wave, of every cell across a face with a sign
        change of a crossing cell (a third of the band's nodes for an MLS surface). The
        mesh is the whole band's except for a component of the zero set none of whose
        cells holds a band point, which is left out. False: every node of the band.
    progress : callable(fraction), optional
        Called with the fraction of bricks meshed as they complete (from this thread).

    Returns
    -------
    trimesh.Trimesh
        Vertices (V, 3) without duplicates, faces (F, 3) counter-clockwise seen
        from outside (a closed surface has positive volume), ``vertex_normals``
        the normalised field gradient (outward). ``metadata["grid"]`` holds
        ``origin`` (3,), ``spacing`` (float) and ``shape`` (nodes per axis);
        ``metadata["bricks"]`` holds the ``total`` and ``evaluated`` brick counts
        and ``nodes_evaluated``, the number of field evaluations on grid nodes.

    Raises
    ------
    TypeError
        If `field` is not a Field or an integer option is not an integer.
    ValueError
        If an option is out of range, or the box is unbounded or empty.
    EmptySurfaceError
        If no grid cell crosses the surface.

    Notes
    -----
    Without a band, a brick is skipped when the field has a finite Lipschitz
    bound L and |f(c)| > L r at its centre c (r its half-diagonal): no zero can
    lie within r of c. Vertices on cell edges are placed at the linear-interpolation
    root x0 + f0 / (f0 - f1) (x1 - x0), in float64.
    """
    return marching_cubes_arrays(field, resolution=resolution, bounds=bounds, band=band, brick=brick,
                                 project=project, workers=workers, track=track, progress=progress).to_trimesh()


def marching_cubes_arrays(field, *, resolution: int = 128, bounds=None, band: Band | None = None, brick: int = 32,
                          project: bool = False, workers: int | None = None, track: bool = True,
                          progress: Callable[[float], None] | None = None) -> MeshData:
    """`marching_cubes` as a `reconstruction.meshdata.MeshData` (the same arrays and metadata,
    no trimesh: what the pipeline uses)."""
    _check_field(field)
    resolution = integer(resolution, name="resolution", minimum=2)
    brick = integer(brick, name="brick", minimum=1)
    if workers is not None:
        workers = integer(workers, name="workers", minimum=1)
    for name, flag in (("project", project), ("track", track)):
        if not isinstance(flag, (bool, np.bool_)):
            raise TypeError(f"{name} must be a bool, got {type(flag).__name__}")
    if band is None:
        band = field.narrow_band(resolution)
    if band is not None:
        band = _as_band(band)

    origin, spacing, cells = _grid_geometry(field, resolution, bounds)
    node_dims = cells + 1
    parts, info = mesh_bricks(field, origin, spacing, cells, brick=brick, band=band, workers=workers,
                              track=bool(track), progress=progress)
    if not parts:
        raise EmptySurfaceError(f"the field has no zero crossing in the grid box lo={origin.tolist()}, "
                                f"hi={(origin + cells * spacing).tolist()} at resolution {resolution}")
    index_vertices, faces = _weld(parts)
    if faces.shape[0] == 0:
        raise EmptySurfaceError("every marching-cubes triangle collapsed to zero area")
    vertices = origin + index_vertices * spacing
    if project:
        vertices = _project(field, vertices, spacing)
    normals = _unit_gradient(field, vertices)
    return MeshData(vertices, faces, vertex_normals=normals,
                    metadata={"grid": {"origin": origin, "spacing": spacing, "shape": tuple(int(n) for n in node_dims)},
                              "bricks": info})


def mesh_bricks(field, origin: np.ndarray, spacing: float, cells: np.ndarray, *, brick: int = 32,
                band: Band | None = None, cell_box=None, workers: int | None = None, track: bool = True,
                progress: Callable[[float], None] | None = None):
    """Marching cubes on the bricks of one grid, each brick's vertices keyed in the whole grid.

    The grid has node (i, j, k) at ``origin + spacing * (i, j, k)`` and `cells` cells per axis;
    bricks of `brick` cells are counted from node 0. `cell_box` (lo (3,), hi (3,)) in cells,
    optional: only the bricks whose first node lies in [lo, hi) (a tile of a distributed run
    owns such a box: its bricks and no others, so every cell is meshed by one tile). `band`
    (a Band, or None for the whole box with the Lipschitz skip) and `track` as in `marching_cubes`
    (tracking runs over every brick the band touches, owned or not, so that a tile reaches
    its cells as the whole grid does).

    Returns
    -------
    parts : list of (keys (V,), positions (V, 3) in grid index units, faces (F, 3))
        One per brick that crosses the surface, in brick order (`weld_keyed` merges them).
    info : dict
        ``total`` and ``evaluated`` bricks and ``nodes_evaluated``.
    """
    node_dims = np.asarray(cells) + 1
    ranges = _brick_ranges(np.asarray(cells), brick)
    active = np.ones(ranges.shape[0], dtype=bool)
    if cell_box is not None:
        lo_c, hi_c = np.asarray(cell_box[0]), np.asarray(cell_box[1])
        active &= np.all((ranges[:, 0] >= lo_c) & (ranges[:, 0] < hi_c), axis=1)
    order = start = None
    if band is not None:
        order, start = _band_pairs(ranges, cells, brick, origin, spacing, band)
        active &= np.diff(start) > 0
    else:
        lip = getattr(field, "lipschitz", None)
        if lip is not None and np.isfinite(lip) and lip > 0:
            active[active] = ~_bricks_far_by_lipschitz(field, ranges[active], origin, spacing, float(lip))
    todo = np.flatnonzero(active)
    tracked = band is not None and track
    values = None

    def job(b):
        lo, count = ranges[b]
        if tracked:
            return 0, _mesh_values(_gather_brick(values.keys, values.vals, lo, count, node_dims), lo,
                                   (int(count[0]), int(count[1]), int(count[2])), node_dims)
        if band is None:
            return _mesh_brick(field, lo, count, origin, spacing, node_dims, None, 0.0)
        sel = order[start[b]:start[b + 1]]
        radii = band.radius[sel] if np.ndim(band.radius) else np.full(sel.size, float(band.radius))
        return _mesh_brick(field, lo, count, origin, spacing, node_dims, band.points[sel], radii)

    n_workers = workers if workers is not None else (os.cpu_count() or 1)
    results = []
    nodes = 0
    with ThreadPoolExecutor(max_workers=n_workers) if n_workers > 1 and todo.size > 1 else nullcontext() as pool:
        done, share = 0.0, 1.0
        if tracked:
            values, crossing, nodes = _track(field, origin, spacing, np.asarray(cells), brick, band, ranges, order,
                                             start, pool, progress)
            todo = np.intersect1d(todo, crossing)
            done, share = 0.8, 0.2
        for r in (pool.map(job, todo) if pool is not None else map(job, todo)):
            results.append(r)
            if progress is not None:
                progress(done + share * len(results) / todo.size)
    info = {"total": int(ranges.shape[0]), "evaluated": int(todo.size),
            "nodes_evaluated": int(nodes + sum(r[0] for r in results))}
    return [r[1] for r in results if r[1] is not None], info
