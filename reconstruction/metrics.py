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
  `reconstruction.sampling.field_surface_samples`).

``d(x, S)`` is the distance from x to the nearest sample of S (scipy's
cKDTree), refined with ``exact=True`` (the default) where S is a surface: to
a mesh it is the exact point-triangle distance
(`reconstruction.mesh_distance.point_mesh_distance`), to a Field the smaller
of the nearest-sample distance and the distance to the Newton foot of x
(`reconstruction.sampling.project_to_surface`; both are points of the surface, so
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

This module only compares: drawing the samples is `reconstruction.sampling`
(shared with the virtual scanner), the exact distance to a mesh is
`reconstruction.mesh_distance`.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np
from scipy.spatial import cKDTree

from ._validate import MeshArrays, as_mesh, as_points, integer, positive
from .cloud import PointCloud
from .fields.base import Field
from .mesh_distance import point_mesh_distance
from .sampling import field_surface_samples, project_to_surface, sample_mesh

__all__ = ["Chamfer", "Hausdorff", "FScore", "NormalConsistency",
           "chamfer_distance", "hausdorff_distance", "f_score", "normal_consistency", "evaluate",
           "ErrorProfile", "error_profile"]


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


# ------------------------------------------------------------------ inputs
class _Side(NamedTuple):
    points: np.ndarray
    normals: np.ndarray | None
    diagonal: float
    field: Field | None
    mesh: MeshArrays | None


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
        m = as_mesh(x, name=name)
        s = sample_mesh(x, n_samples, rng=rng)
        return _Side(s.points, s.normals, _diag(m.vertices), None, m)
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
    n = integer(n_samples, name="n_samples", minimum=1)
    res = integer(field_resolution, name="field_resolution", minimum=1)
    g = np.random.default_rng(rng)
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


class ErrorProfile(NamedTuple):
    """Where a mesh is off its truth: `vertex` (V,) exact distance of each mesh vertex to the
    truth, `mesh_to_truth` and `truth_to_mesh` the directed distances of the surface samples
    (precision and recall at tau are the shares of each within tau), `diagonal` the truth's."""

    vertex: np.ndarray
    mesh_to_truth: np.ndarray
    truth_to_mesh: np.ndarray
    diagonal: float


def error_profile(mesh, truth, *, n_samples: int = 100_000, rng=0, field_resolution: int = 128) -> ErrorProfile:
    """Per-vertex and per-sample distances between a mesh and its truth (a mesh, cloud or Field),
    for pictures of where the error is (`reconstruction.plots`); the same sampling as `evaluate`."""
    c = _compare(mesh, truth, n_samples=n_samples, rng=rng, field_resolution=field_resolution, normals=False)
    m = as_mesh(mesh, name="mesh")
    g = np.random.default_rng(rng)
    side = _side(truth, name="truth", n_samples=integer(n_samples, name="n_samples", minimum=1), rng=g,
                 resolution=integer(field_resolution, name="field_resolution", minimum=1), allow_field=True)
    d_kd, i_kd = cKDTree(side.points).query(m.vertices, workers=-1)
    d_vertex, _ = _to_surface(m.vertices, side, d_kd, i_kd, False)
    return ErrorProfile(np.asarray(d_vertex, dtype=np.float64), c.d_ab, c.d_ba, c.diagonal)
