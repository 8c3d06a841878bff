"""A writer of small COPC files for the tests: laspy reads COPC (by region, `CopcReader`) but
cannot write one; copclib (a test dependency) writes the octree's nodes and hierarchy."""
from __future__ import annotations

import numpy as np


def write_copc(path, points: np.ndarray, *, depth: int = 3, scale: float = 1e-6, seed: int = 0,
               fill_parents: bool = True) -> None:
    """`points` (N, 3) as a COPC file (point format 6) with an octree `depth` levels deep: a
    random 2 % of the points in the root node, 8 % in each level below but the deepest, the
    rest in the nodes of the deepest level, each point in the node of its level whose cube holds it, as a level-of-
    detail writer (PDAL's, untwine) spreads them. A reader walks the hierarchy from the root
    and never reaches a node below a missing one, so where a node's parent would hold no
    point, the node's first point is moved up into it (`fill_parents=False`: left there, an
    invalid file whose reader misses those nodes)."""
    import copclib
    import laspy

    pts = np.asarray(points, dtype=np.float64)
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    center = 0.5 * (lo + hi)
    half = 0.5 * float((hi - lo).max()) * (1 + 1e-6)
    offset = np.round(center, 3)
    cfg = copclib.CopcConfigWriter(6, copclib.Vector3(scale, scale, scale), copclib.Vector3(*offset))
    cfg.copc_info.center_x, cfg.copc_info.center_y, cfg.copc_info.center_z = (float(c) for c in center)
    cfg.copc_info.halfsize = half
    cfg.copc_info.spacing = 2 * half / 64
    cfg.las_header.min = copclib.Vector3(*lo)
    cfg.las_header.max = copclib.Vector3(*hi)
    writer = copclib.FileWriter(str(path), cfg)
    u = np.random.default_rng(seed).random(len(pts))
    level = np.minimum(depth, np.where(u < 0.02, 0, 1 + np.floor((u - 0.02) / 0.08)).astype(np.int64))

    def cells(d):
        return np.clip(np.floor((pts - (center - half)) / (2 * half) * 2 ** d).astype(np.int64), 0, 2 ** d - 1)

    # A node whose parent holds no point would be unreachable: its first point moves up.
    for d in range(depth, 0, -1) if fill_parents else ():
        up = cells(d - 1)
        key = (up[:, 0] * 2 ** (d - 1) + up[:, 1]) * 2 ** (d - 1) + up[:, 2]
        have = np.unique(key[level == d - 1])
        child = np.flatnonzero(level == d)
        orphan = child[~np.isin(key[child], have)]
        _, first = np.unique(key[orphan], return_index=True)
        level[orphan[first]] = d - 1
    fmt = laspy.PointFormat(6)
    for d in sorted(set(level.tolist())):
        p = pts[level == d]
        cell = cells(d)[level == d]
        keys, inv = np.unique(cell, axis=0, return_inverse=True)
        inv = inv.reshape(-1)
        for i, k in enumerate(keys):  # a loop over the octree's nodes, not its points
            q = p[inv == i]
            rec = laspy.ScaleAwarePointRecord.zeros(len(q), point_format=fmt, scales=np.full(3, scale),
                                                    offsets=offset)
            rec.x, rec.y, rec.z = q[:, 0], q[:, 1], q[:, 2]
            writer.AddNode(copclib.VoxelKey(d, int(k[0]), int(k[1]), int(k[2])),
                           copclib.VectorChar(rec.array.view(np.int8).reshape(-1)))
    writer.Close()
