"""Points on surfaces: area-uniform samples of triangles and meshes, and samples on a Field's exact zero set.

The virtual scanner (`reconstruction.scanner`) and the metrics
(`reconstruction.metrics`) both need points spread uniformly by area over a
surface: the scanner to make test clouds, the metrics to turn a mesh or a
Field into the samples whose distances are averaged. One way to draw them
lives here, so a seed means the same thing to both and a fix reaches both:
pick a face by inverse CDF of the cumulative face areas, then a point
``A + u (B - A) + v (C - A)`` with (u, v) uniform on the unit square folded
into the triangle (`sample_triangles`).

A Field's surface has no triangles of its own: `field_surface_samples`
samples a marching-cubes mesh of it and moves every sample onto the exact
zero set by damped Newton steps (`project_to_surface`). The scanner moves its
candidates by a bracketed root search along the gradient line instead (it
must never jump to a farther sheet of a thin shape); that projection stays
in the scanner.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ._validate import MeshArrays, as_mesh, as_points, integer, positive
from .errors import EmptySurfaceError
from .fields.base import Field

__all__ = ["SurfaceSamples", "Projection", "sample_triangles", "sample_mesh", "project_to_surface",
           "field_surface_samples"]

#: Points per ``field.value`` call when a Field is evaluated on a grid: it bounds the (N, 3)
#: temporary at 24 MB and still keeps the calls few.


class SurfaceSamples(NamedTuple):
    """Points on a surface with their outward unit normals (both (N, 3) float64)."""

    points: np.ndarray
    normals: np.ndarray


class Projection(NamedTuple):
    """Newton feet on a Field's zero set: `points` (N, 3) and `converged` (N,) bool."""

    points: np.ndarray
    converged: np.ndarray


def sample_triangles(triangles: np.ndarray, n: int, *, rng: np.random.Generator,
                     cumulative_area: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Draw `n` points uniformly by area on a triangle soup, with the face each lies on.

    Parameters
    ----------
    triangles : (F, 3, 3) float
        Corners A, B, C of each face (``triangles[f, k]`` is corner k of face f).
    n : int
        Number of points, >= 0 (not validated: an internal building block).
    rng : numpy.random.Generator
        Consumed as ``rng.random(n)`` for the faces, then ``rng.random((n, 2))``
        for the positions.
    cumulative_area : (F,) float
        Running sum of the face weights (the areas, at any positive scale), last
        entry > 0. A caller that draws several batches from one mesh computes
        it once.

    Returns
    -------
    points : (n, 3) float64
    face : (n,) int64
        Index of the face each point lies on.

    Notes
    -----
    Face f is picked when u * total falls in [cum[f-1], cum[f]) for u uniform
    in [0, 1) (so with probability area_f / total; a zero-area face never),
    then ``A + u (B - A) + v (C - A)`` with (u, v) uniform on the unit square,
    folded into the triangle by ``(u, v) -> (1 - u, 1 - v)`` when u + v > 1:
    uniform on the face.
    """
    face = np.searchsorted(cumulative_area, rng.random(n) * cumulative_area[-1], side="right")
    face = np.minimum(face, triangles.shape[0] - 1)
    uv = rng.random((n, 2))
    fold = uv.sum(axis=1) > 1.0
    uv[fold] = 1.0 - uv[fold]
    a, b, c = triangles[face, 0], triangles[face, 1], triangles[face, 2]
    return a + uv[:, :1] * (b - a) + uv[:, 1:] * (c - a), face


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
        ``points`` (n_samples, 3) and the unit ``normals`` (n_samples, 3) of
        the faces they lie on.

    Raises
    ------
    TypeError
        If `n_samples` is not an integer.
    ValueError
        If the mesh has no face or zero total area.

    Notes
    -----
    `sample_triangles` with the cumulative distribution of the face areas
    normalised to end at 1, computed the way ``Generator.choice(p=area /
    total)`` computes it, which drew the faces before `sample_triangles`
    existed: the same seed still gives the same samples, bit for bit.
    """
    n = integer(n_samples, name="n_samples", minimum=1)
    v, f = as_mesh(mesh, name="mesh")
    tri = v[f]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    double_area = np.linalg.norm(cross, axis=1)
    total = double_area.sum()
    if not total > 0:
        raise ValueError("mesh must have a positive surface area, got 0 (all faces degenerate)")
    cdf = np.cumsum(double_area / total)
    cdf /= cdf[-1]
    pts, face = sample_triangles(tri, n, rng=np.random.default_rng(rng), cumulative_area=cdf)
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

    Raises
    ------
    TypeError
        If `max_steps` is not an integer.
    ValueError
        If `points` is not (N, 3) and finite, `max_steps` < 1, or `tol` /
        `max_step` is not > 0.

    Notes
    -----
    The step is ``x <- x - f(x) grad f(x) / |grad f(x)|^2``.
    """
    p = as_points(points)
    steps = integer(max_steps, name="max_steps", minimum=1)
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


def _field_grid(field: Field, resolution: int) -> tuple[np.ndarray, np.ndarray, float]:
    """Values of `field` on a grid padded by 2 cells around its bounds: (values (I, J, K), origin (3,), spacing).

    The spacing is the longest side of the bounds over `resolution`; the nodes are those of
    `polygonize.dense_grid` over the padded box (the one dense grid of the library).
    """
    from .polygonize import dense_grid

    box = field.bounds
    if not (np.isfinite(box.lo).all() and np.isfinite(box.hi).all()) or not (box.size > 0).all():
        raise ValueError(f"field.bounds must be a finite box with positive size, got lo={box.lo}, hi={box.hi}")
    h = float(box.size.max()) / resolution
    lo = box.lo - 2 * h
    cells = np.ceil((box.size + 4 * h) / h).astype(np.int64)
    grid = dense_grid(field, resolution=int(cells.max()), bounds=(lo, lo + cells * h))
    return grid.values, grid.origin, grid.spacing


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
        ``points`` (M, 3) on the surface and ``normals`` (M, 3), M <= n_samples
        (samples whose projection failed are dropped, not redrawn).

    Raises
    ------
    TypeError
        If `field` is not a Field or a count is not an integer.
    ValueError
        If a count is < 1 or ``field.bounds`` is not a finite box.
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
    n = integer(n_samples, name="n_samples", minimum=1)
    res = integer(resolution, name="resolution", minimum=1)
    vol, lo, h = _field_grid(field, res)
    finite = np.isfinite(vol)
    if not finite.any() or not (vol[finite].min() < 0 < vol[finite].max()):
        raise EmptySurfaceError("field has no zero crossing inside its bounds")
    # NaN (outside the domain) counts as outside, as in the ray caster.
    fill = np.where(finite, vol, vol[finite].max())
    verts, faces, _, _ = marching_cubes(fill, level=0.0, spacing=(h, h, h))

    s = sample_mesh(MeshArrays(verts + lo, faces), n, rng=rng)
    proj = project_to_surface(field, s.points, max_step=h)
    keep = proj.converged & (np.linalg.norm(proj.points - s.points, axis=1) <= 2 * h)
    if not keep.any():
        raise EmptySurfaceError("no marching-cubes sample could be projected onto the field's surface")
    pts = proj.points[keep]
    nrm = field.normal(pts)
    good = np.isfinite(nrm).all(axis=1)
    return SurfaceSamples(np.ascontiguousarray(pts[good]), np.ascontiguousarray(nrm[good]))
