"""Accuracy metrics between a reconstructed surface and a reference: Chamfer, Hausdorff, normal consistency, F-score.

Every metric compares two surfaces A and B through point samples:

- ``a``, the surface under test, is a mesh (``trimesh.Trimesh`` or anything
  with ``vertices`` and ``faces``: sampled area-uniformly with ``n_samples``
  points drawn with ``rng``) or a point cloud (an (N, 3) array, a
  `reconstruction.cloud.PointCloud` or a ``trimesh.PointCloud``: used as
  given, all points, no resampling).
- ``b``, the reference, is a mesh or a cloud (treated like ``a``) or a
  `Field`: its samples then lie on the exact implicit surface (marching cubes
  at ``field_resolution``, sampled, projected by Newton steps; see
  `field_surface_samples`).

``d(x, S)`` is the distance from x to the nearest sample of S (scipy's
cKDTree), refined with ``exact=True`` (the default) where S is a surface: to
a mesh it is the exact point-triangle distance (`point_mesh_distance`), to a
Field the smaller of the nearest-sample distance and the distance to the
Newton foot of x (`project_to_surface`; both are points of the surface, so
the result is an upper bound, exact up to second order). To a cloud it is
always the distance to the nearest point. Definitions:

- Chamfer: ``a_to_b = mean_{x in A} d(x, B)``, ``b_to_a = mean_{y in B} d(y, A)``,
  ``mean = (a_to_b + b_to_a) / 2``. Distances are *not* squared (the "L1"
  Chamfer of Mescheder et al. 2019); ``squared=True`` gives the "L2" variant
  with ``d**2`` in the means.
- Hausdorff: ``a_to_b = max_{x in A} d(x, B)``, likewise ``b_to_a``, and
  ``distance = max(a_to_b, b_to_a)``.
- F-score at ``tau`` (Knapitsch et al. 2017): precision = fraction of A with
  ``d(x, B) <= tau``, recall = fraction of B with ``d(y, A) <= tau``,
  ``f = 2 P R / (P + R)`` (0 when both are 0).
- Normal consistency: mean over A of ``|n_x . n_B(x)|`` with ``n_B(x)`` the
  normal of B at the closest point found (face normal, ``field.normal`` at
  the foot, or the nearest sample's normal), likewise from B to A, and the
  ``mean`` of the two. ``oriented=True`` drops the absolute value, so flipped
  normals score -1.

Why exact distances by default: sample-to-sample distances have a floor.
Two independent area-uniform samplings of one surface with density lambda
(points per unit area) are about ``1 / (2 sqrt(lambda))`` apart on average
(the nearest-neighbour law of a planar Poisson process): 0.0056 for 1e5
samples on the unit sphere, more than the error of a good reconstruction.
With ``exact=True`` the means are unbiased Monte Carlo estimates of the
surface integrals. ``exact=False`` gives the classic sample-to-sample
figures that most papers report.
"""
from __future__ import annotations

import numbers
from typing import NamedTuple

import numba as nb
import numpy as np
from scipy.spatial import cKDTree

from ._validate import as_points, positive
from .cloud import PointCloud
from .errors import EmptySurfaceError
from .fields.base import Field

__all__ = ["Chamfer", "Hausdorff", "FScore", "NormalConsistency", "SurfaceSamples", "Projection", "MeshDistance",
           "chamfer_distance", "hausdorff_distance", "f_score", "normal_consistency", "evaluate",
           "sample_mesh", "field_surface_samples", "project_to_surface", "point_mesh_distance",
           "closest_point_on_triangles"]


class Chamfer(NamedTuple):
    """Chamfer distance: `mean` of the two directed means `a_to_b` and `b_to_a`."""

    mean: float
    a_to_b: float
    b_to_a: float


class Hausdorff(NamedTuple):
    """Hausdorff distance: `distance` = max of the two directed maxima `a_to_b` and `b_to_a`."""

    distance: float
    a_to_b: float
    b_to_a: float


class FScore(NamedTuple):
    """F-score at a threshold: harmonic mean `f` of `precision` (A near B) and `recall` (B near A)."""

    f: float
    precision: float
    recall: float


class NormalConsistency(NamedTuple):
    """Mean agreement of normals with the nearest counterpart's normal, in [0, 1] (or [-1, 1] if oriented)."""

    mean: float
    a_to_b: float
    b_to_a: float


class SurfaceSamples(NamedTuple):
    """Points on a surface with their outward unit normals (both (N, 3) float64)."""

    points: np.ndarray
    normals: np.ndarray


class Projection(NamedTuple):
    """Newton feet on a Field's zero set: `points` (N, 3) and `converged` (N,) bool."""

    points: np.ndarray
    converged: np.ndarray


# ------------------------------------------------------------------ sampling
class _Mesh(NamedTuple):
    vertices: np.ndarray
    faces: np.ndarray


def _rng(rng) -> np.random.Generator:
    return rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)


def _count(n, *, name: str) -> int:
    if isinstance(n, bool) or not isinstance(n, numbers.Integral):
        raise TypeError(f"{name} must be an integer, got {type(n).__name__}")
    if n < 1:
        raise ValueError(f"{name} must be >= 1, got {n}")
    return int(n)


def _mesh_arrays(mesh, *, name: str) -> tuple[np.ndarray, np.ndarray]:
    v = as_points(np.asarray(mesh.vertices), name=f"{name}.vertices")
    f = np.asarray(mesh.faces)
    if f.size == 0:
        raise ValueError(f"{name} must be a mesh with at least one face, got an empty mesh")
    if f.ndim != 2 or f.shape[1] != 3 or not np.issubdtype(f.dtype, np.integer):
        raise ValueError(f"{name}.faces must be an (F, 3) integer array, got shape {f.shape} dtype {f.dtype}")
    if f.min() < 0 or f.max() >= v.shape[0]:
        raise ValueError(f"{name}.faces must index {v.shape[0]} vertices, got indices in [{f.min()}, {f.max()}]")
    return v, np.ascontiguousarray(f, dtype=np.int64)


def sample_mesh(mesh, n_samples: int, *, rng=0) -> SurfaceSamples:
    """Sample a triangle mesh area-uniformly.

    Parameters
    ----------
    mesh : trimesh.Trimesh or any object with ``vertices`` (V, 3) and ``faces`` (F, 3)
        Faces counter-clockwise seen from outside (the normals follow the winding).
    n_samples : int
        Number of points, >= 1.
    rng : int, numpy.random.Generator or None, default 0
        Source of randomness (`numpy.random.default_rng`).

    Returns
    -------
    SurfaceSamples
        ``points`` (n_samples, 3) and the unit ``normals`` of the faces they lie on.

    Raises
    ------
    ValueError
        If the mesh has no face or zero total area.

    Notes
    -----
    A face is picked with probability area / total area, then a point
    ``A + u (B - A) + v (C - A)`` with (u, v) uniform on the unit square,
    folded into the triangle by ``(u, v) -> (1 - u, 1 - v)`` when u + v > 1.
    """
    n = _count(n_samples, name="n_samples")
    v, f = _mesh_arrays(mesh, name="mesh")
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    cross = np.cross(b - a, c - a)
    double_area = np.linalg.norm(cross, axis=1)
    total = double_area.sum()
    if not total > 0:
        raise ValueError("mesh must have a positive surface area, got 0 (all faces degenerate)")
    g = _rng(rng)
    face = g.choice(f.shape[0], size=n, p=double_area / total)
    uv = g.random((n, 2))
    fold = uv.sum(axis=1) > 1.0
    uv[fold] = 1.0 - uv[fold]
    pts = a[face] + uv[:, :1] * (b[face] - a[face]) + uv[:, 1:] * (c[face] - a[face])
    normals = cross[face] / double_area[face, None]
    return SurfaceSamples(np.ascontiguousarray(pts), np.ascontiguousarray(normals))


def project_to_surface(field: Field, points, *, max_steps: int = 20, tol: float | None = None,
                       max_step: float | None = None) -> Projection:
    """Move points onto the zero set of `field` by Newton steps along the gradient.

    Parameters
    ----------
    field : Field
        f < 0 inside, f > 0 outside; NaN outside its domain.
    points : (N, 3) float
    max_steps : int, default 20
        Newton iterations at most (quadratic convergence: 3-6 suffice near the surface).
    tol : float, optional
        A point has converged when its first-order distance ``|f| / |grad f|``
        is <= tol. Default ``1e-9 * field.bounds.diagonal``.
    max_step : float, optional
        Longest move per iteration (a damped Newton step); default unlimited.

    Returns
    -------
    Projection
        ``points``: the feet (the input point where not converged) and the
        ``converged`` mask. A converged foot lies on the surface, so
        ``|x - foot|`` is an upper bound of the distance from x to the surface,
        equal to it up to second order in that distance.

    Notes
    -----
    The step is ``x <- x - f(x) grad f(x) / |grad f(x)|^2``.
    """
    p = as_points(points)
    steps = _count(max_steps, name="max_steps")
    diag = field.bounds.diagonal
    scale = diag if np.isfinite(diag) and diag > 0 else 1.0
    tol = 1e-9 * scale if tol is None else positive(tol, name="tol")
    cap = np.inf if max_step is None else positive(max_step, name="max_step")
    x = p.copy()
    done = np.zeros(p.shape[0], dtype=bool)
    live = np.arange(p.shape[0])
    for _ in range(steps + 1):
        if live.size == 0:
            break
        xl = x[live]
        fv = field.value(xl)
        g = field.gradient(xl)
        g2 = np.einsum("ij,ij->i", g, g)
        with np.errstate(invalid="ignore", divide="ignore"):
            first_order = np.abs(fv) / np.sqrt(g2)
        ok = first_order <= tol
        done[live[ok]] = True
        bad = ~np.isfinite(fv) | ~(g2 > 0)
        move = ~ok & ~bad
        if not move.any():
            break
        with np.errstate(invalid="ignore", divide="ignore"):
            delta = (fv[move] / g2[move])[:, None] * g[move]
        length = np.linalg.norm(delta, axis=1)
        over = length > cap
        delta[over] *= (cap / length[over])[:, None]
        x[live[move]] = xl[move] - delta
        live = live[move]
    return Projection(np.where(done[:, None], x, p), done)


def _field_grid(field: Field, resolution: int):
    box = field.bounds
    if not (np.isfinite(box.lo).all() and np.isfinite(box.hi).all()) or not (box.size > 0).all():
        raise ValueError(f"field.bounds must be a finite box with positive size, got lo={box.lo}, hi={box.hi}")
    h = float(box.size.max()) / resolution
    lo = box.lo - 2 * h
    shape = np.ceil((box.size + 4 * h) / h).astype(np.int64) + 1
    axes = [lo[k] + h * np.arange(shape[k]) for k in range(3)]
    vol = np.empty(tuple(shape))
    yz = np.stack(np.meshgrid(axes[1], axes[2], indexing="ij"), axis=-1).reshape(-1, 2)
    slabs = max(1, 1_000_000 // yz.shape[0])
    for i0 in range(0, shape[0], slabs):
        xs = axes[0][i0:i0 + slabs]
        pts = np.empty((xs.size, yz.shape[0], 3))
        pts[..., 0] = xs[:, None]
        pts[..., 1:] = yz[None]
        vol[i0:i0 + xs.size] = field.value(pts.reshape(-1, 3)).reshape(xs.size, shape[1], shape[2])
    return vol, lo, h


def field_surface_samples(field: Field, n_samples: int, *, resolution: int = 128, rng=0) -> SurfaceSamples:
    """Nearly area-uniform samples on the exact zero set of a Field, with ``field.normal`` as normals.

    Parameters
    ----------
    field : Field
        f < 0 inside; its ``bounds`` must be a finite box holding the surface
        (the clip box of an unbounded primitive).
    n_samples : int
        Samples drawn before projection; those whose projection fails are dropped.
    resolution : int, default 128
        Marching-cubes cells along the longest side of ``field.bounds``. It
        only has to resolve the topology and the thinnest feature: the samples
        are moved onto the exact surface afterwards. Range 32-512.
    rng : int, numpy.random.Generator or None, default 0

    Returns
    -------
    SurfaceSamples

    Raises
    ------
    EmptySurfaceError
        If the field has no zero crossing in its bounds, or no sample converges.

    Notes
    -----
    Marching cubes (scikit-image, the grid padded by 2 cells) gives a mesh
    within O(h^2) of the surface; it is sampled area-uniformly (`sample_mesh`)
    and every sample is projected by `project_to_surface` (moves capped at
    one cell per step, and rejected when longer than two cells in total: such
    a sample came from a spurious crossing, e.g. at the NaN edge of an MLS
    domain). Area distortion of the projection is O(h^2), so the samples stay
    uniform to that order. Why not ``|f| / |grad f|`` alone: it is only a
    first-order distance, wrong away from the surface (outliers) and for
    fields that are not distance-like; the Newton foot is a true surface point.
    """
    from skimage.measure import marching_cubes

    if not isinstance(field, Field):
        raise TypeError(f"field must be a Field, got {type(field).__name__}")
    n = _count(n_samples, name="n_samples")
    res = _count(resolution, name="resolution")
    vol, lo, h = _field_grid(field, res)
    finite = np.isfinite(vol)
    if not finite.any() or not (vol[finite].min() < 0 < vol[finite].max()):
        raise EmptySurfaceError("field has no zero crossing inside its bounds")
    # NaN (outside the domain) counts as outside, as in the ray caster.
    fill = np.where(finite, vol, vol[finite].max())
    verts, faces, _, _ = marching_cubes(fill, level=0.0, spacing=(h, h, h))

    s = sample_mesh(_Mesh(verts + lo, faces), n, rng=rng)
    proj = project_to_surface(field, s.points, max_step=h)
    keep = proj.converged & (np.linalg.norm(proj.points - s.points, axis=1) <= 2 * h)
    if not keep.any():
        raise EmptySurfaceError("no marching-cubes sample could be projected onto the field's surface")
    pts = proj.points[keep]
    nrm = field.normal(pts)
    good = np.isfinite(nrm).all(axis=1)
    return SurfaceSamples(np.ascontiguousarray(pts[good]), np.ascontiguousarray(nrm[good]))


# ------------------------------------------------------------------ exact distance to a mesh
class MeshDistance(NamedTuple):
    """Closest points on a mesh: `distance` (N,), `points` (N, 3), their `face` (N,) int64, and `exact` (N,) bool.

    Where ``exact`` is False the distance is an upper bound, larger than the
    true one by at most the largest face radius (see `point_mesh_distance`).
    """

    distance: np.ndarray
    points: np.ndarray
    face: np.ndarray
    exact: np.ndarray


@nb.njit(cache=True, nogil=True, inline="always")
def _closest_on_triangle(px, py, pz, t):
    """Closest point of triangle t = [[ax, ay, az], [bx, ...], [cx, ...]] to p (Ericson 5.1.5), as x, y, z."""
    ax, ay, az = t[0, 0], t[0, 1], t[0, 2]
    abx, aby, abz = t[1, 0] - ax, t[1, 1] - ay, t[1, 2] - az
    acx, acy, acz = t[2, 0] - ax, t[2, 1] - ay, t[2, 2] - az
    apx, apy, apz = px - ax, py - ay, pz - az
    d1 = abx * apx + aby * apy + abz * apz
    d2 = acx * apx + acy * apy + acz * apz
    if d1 <= 0.0 and d2 <= 0.0:
        return ax, ay, az
    bpx, bpy, bpz = px - t[1, 0], py - t[1, 1], pz - t[1, 2]
    d3 = abx * bpx + aby * bpy + abz * bpz
    d4 = acx * bpx + acy * bpy + acz * bpz
    if d3 >= 0.0 and d4 <= d3:
        return t[1, 0], t[1, 1], t[1, 2]
    vc = d1 * d4 - d3 * d2
    if vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0 and d1 - d3 > 0.0:
        v = d1 / (d1 - d3)
        return ax + v * abx, ay + v * aby, az + v * abz
    cpx, cpy, cpz = px - t[2, 0], py - t[2, 1], pz - t[2, 2]
    d5 = abx * cpx + aby * cpy + abz * cpz
    d6 = acx * cpx + acy * cpy + acz * cpz
    if d6 >= 0.0 and d5 <= d6:
        return t[2, 0], t[2, 1], t[2, 2]
    vb = d5 * d2 - d1 * d6
    if vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0 and d2 - d6 > 0.0:
        w = d2 / (d2 - d6)
        return ax + w * acx, ay + w * acy, az + w * acz
    va = d3 * d6 - d5 * d4
    e43 = d4 - d3
    e56 = d5 - d6
    if va <= 0.0 and e43 >= 0.0 and e56 >= 0.0 and e43 + e56 > 0.0:
        w = e43 / (e43 + e56)
        return (t[1, 0] + w * (t[2, 0] - t[1, 0]), t[1, 1] + w * (t[2, 1] - t[1, 1]),
                t[1, 2] + w * (t[2, 2] - t[1, 2]))
    den = va + vb + vc
    if den > 0.0:
        v = vb / den
        w = vc / den
        return ax + abx * v + acx * w, ay + aby * v + acy * w, az + abz * v + acz * w
    # A degenerate (zero-area) triangle that slipped through the region tests: its nearest vertex.
    best = np.inf
    bx, by, bz = ax, ay, az
    for k in range(3):
        dx, dy, dz = px - t[k, 0], py - t[k, 1], pz - t[k, 2]
        d = dx * dx + dy * dy + dz * dz
        if d < best:
            best = d
            bx, by, bz = t[k, 0], t[k, 1], t[k, 2]
    return bx, by, bz


@nb.njit(cache=True, nogil=True, parallel=True)
def _closest_rows(p, tri, out):
    for i in nb.prange(p.shape[0]):
        x, y, z = _closest_on_triangle(p[i, 0], p[i, 1], p[i, 2], tri[i])
        out[i, 0] = x
        out[i, 1] = y
        out[i, 2] = z


@nb.njit(cache=True, nogil=True, parallel=True)
def _closest_candidates(p, rows, tri, cand, best_d, best_p, best_f):
    """For each point p[rows[r]], keep the closest point over faces cand[r, :] if nearer than best_d."""
    for r in nb.prange(rows.shape[0]):
        i = rows[r]
        px, py, pz = p[i, 0], p[i, 1], p[i, 2]
        bd = best_d[i] * best_d[i]
        for j in range(cand.shape[1]):
            f = cand[r, j]
            x, y, z = _closest_on_triangle(px, py, pz, tri[f])
            d = (x - px) ** 2 + (y - py) ** 2 + (z - pz) ** 2
            if d < bd:
                bd = d
                best_p[i, 0] = x
                best_p[i, 1] = y
                best_p[i, 2] = z
                best_f[i] = f
        best_d[i] = np.sqrt(bd)


def closest_point_on_triangles(p, a, b, c) -> np.ndarray:
    """Closest point of triangle (a_i, b_i, c_i) to p_i, row by row (all (N, 3) float).

    Notes
    -----
    Ericson, *Real-Time Collision Detection* (2005), 5.1.5: the Voronoi region
    of p (a vertex, an edge or the face) follows from six dot products. A
    degenerate (zero-area) triangle yields its nearest vertex or edge point.
    """
    p = as_points(p, name="p")
    tri = np.ascontiguousarray(np.stack([as_points(a, name="a"), as_points(b, name="b"),
                                         as_points(c, name="c")], axis=1))
    if tri.shape[0] != p.shape[0]:
        raise ValueError(f"a, b and c must have shape {p.shape} like p, got {tri.shape[0]} rows")
    out = np.empty_like(p)
    _closest_rows(p, tri, out)
    return out


def point_mesh_distance(points, mesh) -> MeshDistance:
    """Exact Euclidean distance from each point to a triangle mesh, with the closest point and face.

    Parameters
    ----------
    points : (N, 3) float
    mesh : trimesh.Trimesh or any object with ``vertices`` (V, 3) and ``faces`` (F, 3)

    Returns
    -------
    MeshDistance

    Raises
    ------
    ValueError
        If the mesh has no face.

    Notes
    -----
    Candidates come from a cKDTree over the face centroids. A face whose
    vertices lie within rho of its centroid cannot hold a point closer than
    ``|x - centroid| - rho``, so once the k-th nearest centroid is farther than
    ``best + rho_max`` no unseen face can win: the answer is exact. Points not
    certified with k = 16 candidates are redone with 64, then 256. Beyond
    that (points far from the mesh compared with its faces, near its medial
    axis: gross errors, not the near-surface samples metrics deal in)
    ``exact`` is False and the distance exceeds the true one by at most
    rho_max, because the face of the nearest centroid is within
    ``D + rho_max``. The few faces much larger than the rest (radius above
    4x the median, at most 64 of them) are checked against every point, so
    one large face does not inflate rho_max for all.
    """
    p = as_points(points)
    v, f = _mesh_arrays(mesh, name="mesh")
    tri = np.ascontiguousarray(v[f])
    n = p.shape[0]
    best_d = np.full(n, np.inf)
    best_p = np.zeros((n, 3))
    best_f = np.zeros(n, dtype=np.int64)
    exact = np.ones(n, dtype=bool)
    if n == 0:
        return MeshDistance(best_d, best_p, best_f, exact)
    cent = tri.mean(axis=1)
    rad = np.linalg.norm(tri - cent[:, None], axis=2).max(axis=1)
    big = rad > 4.0 * np.median(rad)
    if big.sum() > 64:
        big[:] = False
    everyone = np.arange(n)
    if big.any():
        bf = np.flatnonzero(big)
        _closest_candidates(p, everyone, tri, np.ascontiguousarray(np.broadcast_to(bf, (n, bf.size))), best_d,
                            best_p, best_f)
    small = np.flatnonzero(~big)
    if small.size:
        tree = cKDTree(cent[small])
        rho = rad[small].max()
        todo = everyone
        for k in (16, 64, 256):
            k = min(k, small.size)
            dc, ic = tree.query(p[todo], k=k, workers=-1)
            dc, ic = dc.reshape(todo.size, k), ic.reshape(todo.size, k)
            _closest_candidates(p, todo, tri, small[ic], best_d, best_p, best_f)
            if k == small.size:
                todo = todo[:0]
                break
            todo = todo[dc[:, -1] < best_d[todo] + rho]
            if todo.size == 0:
                break
        exact[todo] = False
    return MeshDistance(best_d, best_p, best_f, exact)


# ------------------------------------------------------------------ inputs
class _Side(NamedTuple):
    points: np.ndarray
    normals: np.ndarray | None
    diagonal: float
    field: Field | None
    mesh: "_Mesh | None"


def _diag(p: np.ndarray) -> float:
    return float(np.linalg.norm(p.max(axis=0) - p.min(axis=0)))


def _side(x, *, name: str, n_samples: int, rng: np.random.Generator, resolution: int,
          allow_field: bool) -> _Side:
    if isinstance(x, Field):
        if not allow_field:
            raise TypeError(f"{name} must be a mesh or a point cloud, got a Field; a Field can only be the "
                            f"reference b")
        s = field_surface_samples(x, n_samples, resolution=resolution, rng=rng)
        return _Side(s.points, s.normals, _diag(s.points), x, None)
    if isinstance(x, PointCloud):
        pts, nrm = x.points, x.normals
    elif hasattr(x, "vertices") and hasattr(x, "faces"):
        v, f = _mesh_arrays(x, name=name)
        s = sample_mesh(x, n_samples, rng=rng)
        return _Side(s.points, s.normals, _diag(v), None, _Mesh(v, f))
    elif hasattr(x, "vertices"):  # trimesh.PointCloud
        pts, nrm = as_points(np.asarray(x.vertices), name=name), None
    elif isinstance(x, (np.ndarray, list, tuple)):
        pts, nrm = as_points(x, name=name), None
    else:
        kinds = "a mesh, a point cloud or a Field" if allow_field else "a mesh or a point cloud"
        raise TypeError(f"{name} must be {kinds}, got {type(x).__name__}")
    if pts.shape[0] == 0:
        raise ValueError(f"{name} must hold at least one point, got an empty cloud")
    return _Side(pts, nrm, _diag(pts), None, None)


class _Comparison(NamedTuple):
    d_ab: np.ndarray
    d_ba: np.ndarray
    dot_ab: np.ndarray | None
    dot_ba: np.ndarray | None
    diagonal: float
    n_a: int
    n_b: int


def _to_surface(points, side: _Side, d_kd, i_kd, normals: bool):
    """Distances (and normals) from `points` to the surface of `side`, from the nearest-sample ones `d_kd`."""
    n_at = side.normals[i_kd] if normals else None
    if side.mesh is not None:
        md = point_mesh_distance(points, side.mesh)
        closer = md.distance < d_kd
        d = np.where(closer, md.distance, d_kd)
        if normals and closer.any():
            v, f = side.mesh
            fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])[md.face[closer]]
            with np.errstate(invalid="ignore", divide="ignore"):
                fn /= np.linalg.norm(fn, axis=1, keepdims=True)
            ok = np.isfinite(fn).all(axis=1)  # a zero-area face keeps the nearest sample's normal
            n_at[np.flatnonzero(closer)[ok]] = fn[ok]
        return d, n_at
    if side.field is not None:
        foot = project_to_surface(side.field, points)
        df = np.linalg.norm(points - foot.points, axis=1)
        closer = foot.converged & (df < d_kd)
        d = np.where(closer, df, d_kd)
        if normals and closer.any():
            nf = side.field.normal(foot.points[closer])
            ok = np.isfinite(nf).all(axis=1)
            n_at[np.flatnonzero(closer)[ok]] = nf[ok]
        return d, n_at
    return d_kd, n_at


def _compare(a, b, *, n_samples, rng, field_resolution, normals: bool | None, exact: bool = True,
             oriented: bool = False) -> _Comparison:
    """Both directed distance arrays (and normal dot products: required if `normals`, when available if None)."""
    n = _count(n_samples, name="n_samples")
    res = _count(field_resolution, name="field_resolution")
    g = _rng(rng)
    sa = _side(a, name="a", n_samples=n, rng=g, resolution=res, allow_field=False)
    sb = _side(b, name="b", n_samples=n, rng=g, resolution=res, allow_field=True)
    if normals:
        for nm, s in (("a", sa), ("b", sb)):
            if s.normals is None:
                raise ValueError(f"{nm} has no normals: pass a mesh, a PointCloud with normals or a Field")
    normals = normals is not False and sa.normals is not None and sb.normals is not None
    d_ab, i_ab = cKDTree(sb.points).query(sa.points, workers=-1)
    d_ba, i_ba = cKDTree(sa.points).query(sb.points, workers=-1)
    if exact:
        d_ab, nb_at_a = _to_surface(sa.points, sb, d_ab, i_ab, normals)
        d_ba, na_at_b = _to_surface(sb.points, sa, d_ba, i_ba, normals)
    elif normals:
        nb_at_a, na_at_b = sb.normals[i_ab], sa.normals[i_ba]
    dot_ab = dot_ba = None
    if normals:
        dot_ab = np.einsum("ij,ij->i", sa.normals, nb_at_a)
        dot_ba = np.einsum("ij,ij->i", sb.normals, na_at_b)
        if not oriented:
            dot_ab, dot_ba = np.abs(dot_ab), np.abs(dot_ba)
    return _Comparison(d_ab, d_ba, dot_ab, dot_ba, sb.diagonal, sa.points.shape[0], sb.points.shape[0])


def _fscore(c: _Comparison, tau: float) -> FScore:
    p = float(np.mean(c.d_ab <= tau))
    r = float(np.mean(c.d_ba <= tau))
    f = 2 * p * r / (p + r) if p + r > 0 else 0.0
    return FScore(f, p, r)


def _nc(c: _Comparison) -> NormalConsistency:
    ab, ba = float(np.mean(c.dot_ab)), float(np.mean(c.dot_ba))
    return NormalConsistency(0.5 * (ab + ba), ab, ba)


# ------------------------------------------------------------------ metrics
_COMMON = """
    a : trimesh.Trimesh, PointCloud or (N, 3) float
        Surface under test. Meshes are sampled area-uniformly with
        `n_samples` points; clouds are used as given.
    b : trimesh.Trimesh, PointCloud, (M, 3) float or Field
        Reference surface (see the module docstring for a Field).
    n_samples : int, default 100_000
        Samples per mesh (and per Field). More samples lower the sampling bias
        ``~ 1 / (2 sqrt(n / area))``; cost is O(n log n).
    rng : int, numpy.random.Generator or None, default 0
        Randomness of the mesh sampling.
    exact : bool, default True
        Distances *to* a mesh or a Field are to its surface (the exact
        point-triangle distance, `point_mesh_distance`; the Newton foot,
        `project_to_surface`), so the samples of the other side are Monte
        Carlo estimates of a surface integral with no sampling floor. False
        gives the classic sample-to-sample figures (biased up by about
        ``1 / (2 sqrt(n / area))``; what most papers report). Distances to a
        cloud are always to its points.
    field_resolution : int, default 128
        Marching-cubes cells along the longest side when ``b`` is a Field."""


def chamfer_distance(a, b, *, n_samples: int = 100_000, rng=0, squared: bool = False, exact: bool = True,
                     field_resolution: int = 128) -> Chamfer:
    """Chamfer distance between `a` and the reference `b`.

    Parameters
    ----------{common}
    squared : bool, default False
        Average squared distances (the "L2" Chamfer) instead of distances ("L1").

    Returns
    -------
    Chamfer
        ``mean = (a_to_b + b_to_a) / 2`` with ``a_to_b = mean_x d(x, B)``, in
        the units of the input (squared units if ``squared``).

    Raises
    ------
    TypeError
        If `a` or `b` is not a supported kind (or `a` is a Field).
    ValueError
        If an input is empty or an option is out of range.
    EmptySurfaceError
        If the Field `b` has no surface in its bounds.
    """
    c = _compare(a, b, n_samples=n_samples, rng=rng, field_resolution=field_resolution, normals=False,
                 exact=exact)
    ab, ba = (c.d_ab ** 2, c.d_ba ** 2) if squared else (c.d_ab, c.d_ba)
    ab, ba = float(ab.mean()), float(ba.mean())
    return Chamfer(0.5 * (ab + ba), ab, ba)


def hausdorff_distance(a, b, *, n_samples: int = 100_000, rng=0, exact: bool = True,
                       field_resolution: int = 128) -> Hausdorff:
    """Hausdorff distance between `a` and the reference `b`.

    Parameters
    ----------{common}

    Returns
    -------
    Hausdorff
        ``distance = max(a_to_b, b_to_a)`` with ``a_to_b = max_x d(x, B)``.

    Raises
    ------
    TypeError, ValueError, EmptySurfaceError
        As `chamfer_distance`.
    """
    c = _compare(a, b, n_samples=n_samples, rng=rng, field_resolution=field_resolution, normals=False,
                 exact=exact)
    ab, ba = float(c.d_ab.max()), float(c.d_ba.max())
    return Hausdorff(max(ab, ba), ab, ba)


def f_score(a, b, tau: float, *, n_samples: int = 100_000, rng=0, exact: bool = True,
            field_resolution: int = 128) -> FScore:
    """F-score of `a` against the reference `b` at distance threshold `tau`.

    Parameters
    ----------{common}
    tau : float
        Distance threshold (> 0, input units); 0.5-1 % of the reference's
        bounding-box diagonal is usual.

    Returns
    -------
    FScore
        ``precision`` = fraction of A within tau of B, ``recall`` = fraction of
        B within tau of A, ``f = 2 P R / (P + R)`` (0 if both are 0).

    Raises
    ------
    TypeError, ValueError, EmptySurfaceError
        As `chamfer_distance`; ValueError also if tau is not > 0.
    """
    t = positive(tau, name="tau")
    c = _compare(a, b, n_samples=n_samples, rng=rng, field_resolution=field_resolution, normals=False,
                 exact=exact)
    return _fscore(c, t)


def normal_consistency(a, b, *, n_samples: int = 100_000, rng=0, oriented: bool = False, exact: bool = True,
                       field_resolution: int = 128) -> NormalConsistency:
    """Agreement of the normals of `a` with those of the nearest point of `b`, and back.

    Parameters
    ----------{common}
    oriented : bool, default False
        Use the signed dot product (flipped normals then score -1) instead of its absolute value.

    Returns
    -------
    NormalConsistency
        ``a_to_b = mean_x |n_x . n_B(x)|``, likewise ``b_to_a``; ``mean`` of the two.
        1 is perfect; in [0, 1] (or [-1, 1] if `oriented`).

    Raises
    ------
    ValueError
        If `a` or `b` has no normals (a plain array or a PointCloud without normals).
    TypeError, EmptySurfaceError
        As `chamfer_distance`.
    """
    c = _compare(a, b, n_samples=n_samples, rng=rng, field_resolution=field_resolution, normals=True,
                 oriented=oriented, exact=exact)
    return _nc(c)


for _f in (chamfer_distance, hausdorff_distance, f_score, normal_consistency):
    _f.__doc__ = _f.__doc__.replace("{common}", _COMMON)


def evaluate(mesh, truth, *, tau: float | None = None, n_samples: int = 100_000, rng=0, exact: bool = True,
             field_resolution: int = 128) -> dict:
    """All metrics of `mesh` against `truth` from one sampling.

    Parameters
    ----------
    mesh : trimesh.Trimesh, PointCloud or (N, 3) float
        The reconstruction (argument ``a`` of the other metrics).
    truth : trimesh.Trimesh, PointCloud, (M, 3) float or Field
        The reference (argument ``b``).
    tau : float, optional
        F-score threshold; default 0.5 % of the truth's bounding-box diagonal
        (of its vertices for a mesh, its points for a cloud, its surface
        samples for a Field).
    n_samples, rng, exact, field_resolution
        As in `chamfer_distance`.

    Returns
    -------
    dict
        Plain floats/ints (JSON-ready): ``chamfer``, ``chamfer_a_to_b``,
        ``chamfer_b_to_a``, ``hausdorff``, ``hausdorff_a_to_b``,
        ``hausdorff_b_to_a``, ``f_score``, ``precision``, ``recall``, ``tau``,
        ``normal_consistency`` (None when either side has no normals),
        ``diagonal``, ``n_samples_a``, ``n_samples_b``.

    Raises
    ------
    TypeError, ValueError, EmptySurfaceError
        As `chamfer_distance`.
    """
    t = None if tau is None else positive(tau, name="tau")
    c = _compare(mesh, truth, n_samples=n_samples, rng=rng, field_resolution=field_resolution, normals=None,
                 exact=exact)
    if t is None:
        t = 0.005 * c.diagonal
        if not t > 0:
            raise ValueError("truth has a zero bounding-box diagonal; pass tau explicitly")
    fs = _fscore(c, t)
    ab, ba = float(c.d_ab.mean()), float(c.d_ba.mean())
    hab, hba = float(c.d_ab.max()), float(c.d_ba.max())
    return {
        "chamfer": 0.5 * (ab + ba), "chamfer_a_to_b": ab, "chamfer_b_to_a": ba,
        "hausdorff": max(hab, hba), "hausdorff_a_to_b": hab, "hausdorff_b_to_a": hba,
        "f_score": fs.f, "precision": fs.precision, "recall": fs.recall, "tau": float(t),
        "normal_consistency": None if c.dot_ab is None else _nc(c).mean,
        "diagonal": float(c.diagonal), "n_samples_a": int(c.n_a), "n_samples_b": int(c.n_b),
    }
