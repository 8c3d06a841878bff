"""Exact Euclidean distance from points to a triangle mesh: the closest point, its face, and whether it is certified.

Metrics need the distance from a sample to a *surface*, not to the nearest
sample of it: sample-to-sample distances have a floor of about
``1 / (2 sqrt(lambda))`` at sampling density lambda, larger than the error of a
good reconstruction (see `reconstruction.metrics`). A mesh is a surface, so
its distance can be exact; this module computes it.

Brute force costs N x F point-triangle tests. A KD-tree over the face
centroids gives each point a few candidate faces and a bound (the face radius)
that certifies when no unseen face can be closer, so almost every point is
exact after 16 candidates, and the rare rest is redone with more or flagged.
The point-triangle test is a numba kernel (Ericson's Voronoi-region walk, no
allocation), run in parallel over the points.
"""
from __future__ import annotations

from typing import NamedTuple

import numba as nb
import numpy as np
from scipy.spatial import cKDTree

from ._validate import as_mesh, as_points

__all__ = ["MeshDistance", "point_mesh_distance", "closest_point_on_triangles"]

#: Candidate faces per point in the successive rounds: 16 certify almost every point near
#: the mesh; the larger rounds only run for the few that were not certified.
_CANDIDATE_ROUNDS = (16, 64, 256)
#: A face whose radius exceeds this multiple of the median radius is "large": tested
#: against every point, so that it does not inflate the certification bound of all.
_LARGE_FACE_RATIO = 4.0
#: At most this many large faces are tested against every point (their cost is N per face);
#: with more, the mesh is not "a few large faces" and all go through the KD-tree.
_MAX_LARGE_FACES = 64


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
    """out[i] = closest point of triangle tri[i] (3, 3) to p[i]; p, out (N, 3), tri (N, 3, 3)."""
    for i in nb.prange(p.shape[0]):
        x, y, z = _closest_on_triangle(p[i, 0], p[i, 1], p[i, 2], tri[i])
        out[i, 0] = x
        out[i, 1] = y
        out[i, 2] = z


@nb.njit(cache=True, nogil=True, parallel=True)
def _closest_candidates(p, rows, tri, cand, best_d, best_p, best_f):
    """For each point p[rows[r]], keep the closest point over faces cand[r, :] if nearer than best_d.

    p (N, 3), rows (R,) int64, tri (F, 3, 3), cand (R, C) int64 face indices; best_d (N,),
    best_p (N, 3) and best_f (N,) int64 are updated in place for the rows given.
    """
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
    """Closest point of triangle (a_i, b_i, c_i) to p_i, row by row.

    Parameters
    ----------
    p, a, b, c : (N, 3) float
        The points and the corners of one triangle per point.

    Returns
    -------
    (N, 3) float64

    Raises
    ------
    ValueError
        If the four arrays are not all (N, 3) with the same N.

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
    v, f = as_mesh(mesh, name="mesh")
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
    big = rad > _LARGE_FACE_RATIO * np.median(rad)
    if big.sum() > _MAX_LARGE_FACES:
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
        for k in _CANDIDATE_ROUNDS:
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
