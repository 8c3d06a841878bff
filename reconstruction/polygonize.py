"""Marching cubes over a Field: dense or narrow-band, in bricks evaluated in parallel, welded into one mesh."""
from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from contextlib import nullcontext
from typing import Callable, NamedTuple

import numpy as np
import trimesh
from numba import njit
from skimage.measure import marching_cubes as _skimage_marching_cubes

from ._validate import as_points, integer, positive
from .errors import EmptySurfaceError
from .fields.base import AABB, Band
from .roots import illinois_many

__all__ = ["Band", "Grid", "marching_cubes", "dense_grid", "mesh_bricks", "weld_keyed", "grid_geometry"]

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
                   project: bool = False, workers: int | None = None,
                   progress: Callable[[float], None] | None = None) -> trimesh.Trimesh:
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
    _check_field(field)
    resolution = integer(resolution, name="resolution", minimum=2)
    brick = integer(brick, name="brick", minimum=1)
    if workers is not None:
        workers = integer(workers, name="workers", minimum=1)
    if not isinstance(project, (bool, np.bool_)):
        raise TypeError(f"project must be a bool, got {type(project).__name__}")
    if band is None:
        band = field.narrow_band(resolution)
    if band is not None:
        band = _as_band(band)

    origin, spacing, cells = _grid_geometry(field, resolution, bounds)
    node_dims = cells + 1
    parts, info = mesh_bricks(field, origin, spacing, cells, brick=brick, band=band, workers=workers,
                              progress=progress)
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
    mesh = trimesh.Trimesh(vertices=vertices, faces=faces, vertex_normals=normals, process=False)
    mesh.metadata["grid"] = {"origin": origin, "spacing": spacing, "shape": tuple(int(n) for n in node_dims)}
    mesh.metadata["bricks"] = info
    return mesh


def mesh_bricks(field, origin: np.ndarray, spacing: float, cells: np.ndarray, *, brick: int = 32,
                band: Band | None = None, cell_box=None, workers: int | None = None,
                progress: Callable[[float], None] | None = None):
    """Marching cubes on the bricks of one grid, each brick's vertices keyed in the whole grid.

    The grid has node (i, j, k) at ``origin + spacing * (i, j, k)`` and `cells` cells per axis;
    bricks of `brick` cells are counted from node 0. `cell_box` (lo (3,), hi (3,)) in cells,
    optional: only the bricks whose first node lies in [lo, hi) (a tile of a distributed run
    owns such a box: its bricks and no others, so every cell is meshed by one tile). `band`
    (a Band, or None for the whole box with the Lipschitz skip) as in `marching_cubes`.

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

    def job(b):
        lo, count = ranges[b]
        if band is None:
            return _mesh_brick(field, lo, count, origin, spacing, node_dims, None, 0.0)
        sel = order[start[b]:start[b + 1]]
        radii = band.radius[sel] if np.ndim(band.radius) else np.full(sel.size, float(band.radius))
        return _mesh_brick(field, lo, count, origin, spacing, node_dims, band.points[sel], radii)

    n_workers = workers if workers is not None else (os.cpu_count() or 1)
    results = []
    with ThreadPoolExecutor(max_workers=n_workers) if n_workers > 1 and todo.size > 1 else nullcontext() as pool:
        for r in (pool.map(job, todo) if pool is not None else map(job, todo)):
            results.append(r)
            if progress is not None:
                progress(len(results) / todo.size)
    info = {"total": int(ranges.shape[0]), "evaluated": int(todo.size),
            "nodes_evaluated": int(sum(r[0] for r in results))}
    return [r[1] for r in results if r[1] is not None], info
