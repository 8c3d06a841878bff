"""Noise-adaptive decimation: average oriented points in cells where the noise exceeds the spacing.

A scan denser than its noise (a laser scanner sampling every 0.3 mm with 0.5 mm of range
noise; 1M points on a unit sphere with sigma = 0.005) carries its information in averages:
the MLS plane fit needs n >~ 30 (sigma / (0.3 s))^2 points of spacing s to reach the error
it has on a clean scan (`bandwidth.support_points_for_noise`). Fitting n raw points costs n
per query and n per Dijkstra list; the mean of each group of f raw points has noise
sigma / sqrt(f) at spacing s sqrt(f), so n / f means carry the same information at 1/f of
the cost in every later stage (graph, neighbourhoods, every field evaluation).

Groups are the points of one grid cell whose oriented normals point into the same of the six
cube-face cones (the sign of the normal's largest component): the two sheets of a thin plate
or of two close surfaces face opposite ways and never share a group, however close they are.
Open3D's `voxel_down_sample` averages per voxel but cannot split a voxel by orientation, so
the grouping is done here (one sort and a few `bincount`s).
"""
from __future__ import annotations

import numba as nb
import numpy as np
from scipy.spatial import cKDTree

from .cloud import PointCloud

__all__ = ["average_cells", "DecimatedCloud"]

#: Columns with fewer points than this share of the factor are dissolved into their neighbours
#: (at factor 2 none: a share of singletons is normal there, and dissolving them would double
#: the factor and the support).
SMALL_SHARE = 0.5
#: A column whose mean lies farther than this many standard errors off the count-weighted
#: centroid of its neighbouring columns (along its normal; the error from the pooled
#: within-column spread and both counts) is a noise tail and is dissolved: its points join
#: the neighbouring columns, nothing is lost. On the 1M-point sphere (noise 1.4 spacings)
#: faces the slope test dropped: 2370 without the test, 530 at 4, 64 at 3, 12 at 2.5 (2 %
#: of the columns dissolved, the mesh watertight). 0 turns the test off.
TAIL_SIGMAS = 2.5
#: Neighbouring columns in that test.
TAIL_NEIGHBOURS = 16


class DecimatedCloud:
    """`cloud` the averaged points (normals, colours averaged; the viewpoint of each group's
    first point), `group` (N,) the group of every input point (-1 for the few dropped: no
    column facing their way), `cell` the cell side used (0.0: not decimated, `cloud` is
    the input and `group` the identity)."""

    def __init__(self, cloud: PointCloud, group: np.ndarray, cell: float):
        self.cloud = cloud
        self.group = group
        self.cell = cell


def _groups(points: np.ndarray, normals: np.ndarray, cell: float, origin=None):
    lo = points.min(axis=0) if origin is None else origin
    q = np.floor((points - lo) / cell).astype(np.int64)
    q -= q.min(axis=0)  # a tile's cubes: the global cube numbers, shifted (the same groups)
    dims = q.max(axis=0) + 1
    axis = np.argmax(np.abs(normals), axis=1)
    side = normals[np.arange(points.shape[0]), axis] < 0
    cone = axis * 2 + side  # 0..5
    key = ((q[:, 0] * dims[1] + q[:, 1]) * dims[2] + q[:, 2]) * 6 + cone
    _, first, inv, counts = np.unique(key, return_index=True, return_inverse=True, return_counts=True)
    return first, inv.ravel(), counts


def average_cells(cloud: PointCloud, normals: np.ndarray, factor: float, *, tries: int = 3,
                  k: int = 8, lloyd: int = 1, spacing: float | None = None,
                  origin: np.ndarray | None = None) -> DecimatedCloud:
    """Average the points of `cloud` (with oriented unit `normals`) in groups of about `factor`.

    Groups are columns across the noise, not cubes: averaging the points of a cube smaller
    than the noisy slab's thickness leaves the means spread over the slab (a 1M-point sphere
    with sigma = 0.005 averaged in cubes of 0.011 had a radial RMS of 0.0061, no better).
    So: seeds are one point per (cube, normal cone) group, with the group's mean normal;
    every point joins, among its `k` nearest seeds whose normal faces its own way
    (n_s . n_p > 0), the one nearest in the seed's tangent plane, i.e. the column through
    the slab it lies in (radial RMS 0.0024 = sigma / sqrt(4.4) for groups of 4.4).

    The cube side starts at 1.6 sqrt(factor) x the median nearest-neighbour distance (a
    surface crossing a cube of side c has a section of about 1.5 c^2; a random sample of
    spacing s has density 1 / (4 s^2)) and is corrected from the measured points per seed,
    up to `tries` times, until that is within 25 % of `factor`. Groups are numbered in the
    order of their first points, so a spatially ordered cloud stays ordered.
    Deterministic.
    """
    p = cloud.points
    n = p.shape[0]
    if factor <= 1.0 or n < 10:
        return DecimatedCloud(cloud, np.arange(n), 0.0)
    fixed = spacing is not None
    if not fixed:
        sample = p if n <= 50_000 else p[:: n // 50_000]
        d, _ = cKDTree(p).query(sample, k=2, workers=-1)
        spacing = float(np.median(d[:, 1]))
    if spacing <= 0:
        return DecimatedCloud(cloud, np.arange(n), 0.0)
    cell = 1.6 * np.sqrt(factor) * spacing
    for _ in range(1 if fixed else tries):
        first, inv, counts = _groups(p, normals, cell, origin)
        if fixed:
            break
        mean = n / counts.size
        if abs(mean - factor) <= 0.25 * factor:
            break
        cell *= np.sqrt(factor / mean)
    order = np.argsort(first, kind="stable")
    rank = np.empty_like(order)
    rank[order] = np.arange(order.size)
    cube = rank[inv]
    m = order.size
    seeds = p[first[order]]
    seed_n = np.stack([np.bincount(cube, weights=normals[:, c], minlength=m) for c in range(3)], axis=1)
    seed_n /= np.maximum(np.linalg.norm(seed_n, axis=1, keepdims=True), 1e-300)
    group = cube
    for step in range(1 + lloyd):
        kk = min(k, seeds.shape[0])
        _, near = cKDTree(seeds).query(p, k=kk, workers=-1)
        near = np.ascontiguousarray(near.reshape(n, kk), dtype=np.int64)
        group = _assign_columns(p, normals, seeds, seed_n, near, group)
        if step < lloyd:
            # Lloyd step: the seeds move to their columns' means, mid-slab, so that the
            # nearest seeds of a point at the top of the slab are no longer biased upward.
            cnt = np.maximum(np.bincount(group, minlength=seeds.shape[0]), 1)[:, None]
            seeds = np.stack([np.bincount(group, weights=p[:, c], minlength=seeds.shape[0])
                              for c in range(3)], axis=1) / cnt
            seed_n = np.stack([np.bincount(group, weights=normals[:, c], minlength=seeds.shape[0])
                               for c in range(3)], axis=1)
            seed_n /= np.maximum(np.linalg.norm(seed_n, axis=1, keepdims=True), 1e-300)
    # Columns of fewer than SMALL_SHARE x factor points (noise tails far off the mid-surface
    # that seeded their own column) would be means little better than raw points, off the
    # surface and poorly joined to the graph; as nearest samples they made the field step
    # (1M-point sphere: 1.3 % of the mesh vertices on such steps, 0.06 % after). Their points
    # join the best remaining column.
    small = np.bincount(group, minlength=seeds.shape[0]) < SMALL_SHARE * factor
    if small.any():
        seed_n[small] = 0.0  # n_s . n_p = 0: never chosen
        group = _assign_columns(p, normals, seeds, seed_n, near, group)
    dead = small
    if TAIL_SIGMAS:
        # Columns that pass the size test but whose mean lies off its neighbours' surface by
        # more than its count explains are noise tails too (1M-point sphere: columns of 3
        # points at 4 sigma of their mean were the nearest samples of 60 % of the vertices
        # the slope test dropped). Their points join the best remaining column as well.
        tail = _tail_columns(p, group, seed_n, seeds.shape[0])
        if tail.any():
            seed_n[tail] = 0.0
            group = _assign_columns(p, normals, seeds, seed_n, near, group)
            dead = small | tail
    # Points left in a dissolved column had no live column facing their way among their k
    # nearest seeds (a stray normal): they are dropped (group -1), not kept as lone means
    # that the graph joins by one edge. Seeds nobody joined are dropped; groups are numbered
    # in the order of their first points.
    orphan = dead[group] if dead.any() else np.zeros(n, dtype=bool)
    live_pts = np.flatnonzero(~orphan)
    if live_pts.size == 0:
        # Every column dissolved: the cloud is not denser than its noise after all (a clean,
        # sparse scan of two close sheets reads as noisy: 4000 points on `close_spheres`
        # gave factor 8 and no live column). Averaging would leave nothing: keep the points.
        return DecimatedCloud(cloud, np.arange(n), 0.0)
    _, first, sub = np.unique(group[live_pts], return_index=True, return_inverse=True)
    rank = np.empty(first.size, dtype=np.int64)
    rank[np.argsort(first, kind="stable")] = np.arange(first.size)
    group = np.full(n, -1, dtype=np.int64)
    group[live_pts] = rank[sub.ravel()]
    m = first.size
    g_live = group[live_pts]
    counts = np.bincount(g_live, minlength=m).astype(np.float64)

    def mean_of(a):
        a = a[live_pts]
        return np.stack([np.bincount(g_live, weights=a[:, c], minlength=m) for c in range(a.shape[1])],
                        axis=1) / counts[:, None]

    pts = mean_of(p)
    nrm = mean_of(normals)
    length = np.linalg.norm(nrm, axis=1, keepdims=True)
    nrm = nrm / np.where(length > 0, length, 1.0)
    colors = None if cloud.colors is None else np.rint(mean_of(cloud.colors.astype(np.float64))).astype(np.uint8)
    vps = None
    if cloud.viewpoints is not None:
        rep = np.full(m, -1, dtype=np.int64)
        rep[g_live[::-1]] = live_pts[::-1]  # the first point of each group
        vps = cloud.viewpoints[rep]
    out = PointCloud(pts, nrm, colors, vps, dict(cloud.meta))
    return DecimatedCloud(out, group, float(cell))


@nb.njit(cache=True, nogil=True, parallel=True)
def _assign_columns(p, nrm, seeds, seed_n, near, fallback):
    """Per point: the seed among `near` facing its way that is nearest in the seed's tangent
    plane; `fallback` (its own cube's seed) when none faces its way."""
    n = p.shape[0]
    out = np.empty(n, dtype=np.int64)
    for i in nb.prange(n):
        best = np.inf
        pick = fallback[i]
        for t in range(near.shape[1]):
            s = near[i, t]
            nx, ny, nz = seed_n[s, 0], seed_n[s, 1], seed_n[s, 2]
            if nx * nrm[i, 0] + ny * nrm[i, 1] + nz * nrm[i, 2] <= 0.0:
                continue
            dx, dy, dz = p[i, 0] - seeds[s, 0], p[i, 1] - seeds[s, 1], p[i, 2] - seeds[s, 2]
            h = dx * nx + dy * ny + dz * nz
            t2 = dx * dx + dy * dy + dz * dz - h * h
            if t2 < best:
                best = t2
                pick = s
        out[i] = pick
    return out


def _tail_columns(p, group, seed_n, n_seeds):
    """Mask (n_seeds,) of the live columns whose mean is off its neighbours' (TAIL_SIGMAS)."""
    cnt = np.bincount(group, minlength=n_seeds).astype(np.float64)
    live = np.flatnonzero((cnt > 0) & (np.abs(seed_n).sum(axis=1) > 0))
    out = np.zeros(n_seeds, dtype=bool)
    if live.size <= TAIL_NEIGHBOURS:
        return out
    mean = np.stack([np.bincount(group, weights=p[:, c], minlength=n_seeds) for c in range(3)],
                    axis=1) / np.maximum(cnt, 1.0)[:, None]
    # Pooled spread of the points along their column's normal: the raw noise.
    h = np.einsum("ij,ij->i", p - mean[group], seed_n[group])
    dof = float(np.sum(cnt[live] - 1.0))
    if dof <= 0:
        return out
    sigma2 = float(np.sum(h * h)) / dof
    kk = min(TAIL_NEIGHBOURS + 1, live.size)
    _, nb_ = cKDTree(mean[live]).query(mean[live], k=kk, workers=-1)
    nb_ = np.ascontiguousarray(live[nb_.reshape(live.size, kk)], dtype=np.int64)
    z = np.zeros(live.size)
    _column_offsets(mean, seed_n, cnt, live, nb_, sigma2, z)
    out[live] = z > TAIL_SIGMAS
    return out


@nb.njit(cache=True, nogil=True, parallel=True)
def _column_offsets(mean, nrm, cnt, live, nbg, sigma2, out):
    """|offset| / standard error of each live column's mean from the count-weighted centroid
    of its neighbours nbg[t, 1:] that face its way (n_i . n_j > 0.5), along its normal."""
    for t in nb.prange(live.shape[0]):
        i = live[t]
        cx = cy = cz = 0.0
        w = 0.0
        for q in range(1, nbg.shape[1]):
            j = nbg[t, q]
            if nrm[i, 0] * nrm[j, 0] + nrm[i, 1] * nrm[j, 1] + nrm[i, 2] * nrm[j, 2] <= 0.5:
                continue
            cx += cnt[j] * mean[j, 0]
            cy += cnt[j] * mean[j, 1]
            cz += cnt[j] * mean[j, 2]
            w += cnt[j]
        if w <= 0.0:
            out[t] = 0.0
            continue
        off = (nrm[i, 0] * (mean[i, 0] - cx / w) + nrm[i, 1] * (mean[i, 1] - cy / w)
               + nrm[i, 2] * (mean[i, 2] - cz / w))
        out[t] = abs(off) / np.sqrt(sigma2 * (1.0 / cnt[i] + 1.0 / w))
