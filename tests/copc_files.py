"""A writer of small COPC files for the tests: laspy reads COPC (by region, `CopcReader`) but
cannot write one; copclib (a test dependency) writes the octree's nodes and hierarchy."""
from __future__ import annotations

import numpy as np


def write_copc(path, points: np.ndarray, *, depth: int = 3, scale: float = 1e-6, seed: int = 0) -> None:
    """`points` (N, 3) as a COPC file (point format 6) with an octree `depth` levels deep: a
    random 2 % of the points in the root node, 8 % in each level below but the deepest, the
    rest in the nodes of the deepest level, each point in the node of its level whose cube holds it, as a level-of-
    detail writer (PDAL's, untwine) spreads them. Every level holds points: a reader walks
    the hierarchy from the root and never reaches a node below a missing one."""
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
    fmt = laspy.PointFormat(6)
    for d in sorted(set(level.tolist())):
        p = pts[level == d]
        cell = np.clip(np.floor((p - (center - half)) / (2 * half) * 2 ** d).astype(np.int64), 0, 2 ** d - 1)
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
