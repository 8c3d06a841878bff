"""The Open3D screened Poisson baseline: normals estimated and oriented by Open3D, low-density vertices cropped."""
from __future__ import annotations

import time

import numpy as np

__all__ = ["poisson_reconstruct"]


def poisson_reconstruct(points, *, depth: int = 8, normals=None, k_normals: int = 30, k_orient: int = 30,
                        density_quantile: float = 0.01, scale: float = 1.1, linear_fit: bool = False,
                        n_threads: int = -1):
    """Reconstruct a mesh from `points` with Open3D's screened Poisson surface reconstruction.

    Parameters
    ----------
    points : (N, 3) float
    depth : int, default 8
        Octree depth (the grid is at most 2**depth cells across ``scale``
        times the bounding box). 8 and 9 are the usual settings; each step
        costs about 4x the memory and time. Range 6-11.
    normals : (N, 3) float or None, default None
        Oriented normals. None: estimated (below) -- the case we benchmark,
        since scans reach us without normals.
    k_normals : int, default 30
        Neighbours of the PCA normal fit (``KDTreeSearchParamKNN(k_normals)``);
        k rather than a radius keeps the rule scale-free. Range 10-50.
    k_orient : int, default 30
        Neighbours of the Riemannian graph of
        ``orient_normals_consistent_tangent_plane`` (Hoppe et al. 1992 MST
        propagation). Range 10-50.
    density_quantile : float, default 0.01
        Vertices whose Poisson density (the number of samples that support
        them) falls below this quantile of all densities are removed with
        their faces: the usual rule (Open3D's tutorial) that trims the
        membrane Poisson stretches across holes and beyond the data. 0 keeps
        everything; 0.01-0.1 is the usual range.
    scale : float, default 1.1
        Ratio of the reconstruction cube to the bounding-box size (Open3D's default).
    linear_fit : bool, default False
        Open3D's option: place iso-vertices by linear interpolation.
    n_threads : int, default -1
        Threads of Open3D's Poisson solver; -1 uses all.

    Returns
    -------
    mesh : trimesh.Trimesh
        The cropped mesh (not processed/merged by trimesh), faces flipped if
        needed so that the signed volume is positive (outward winding): the
        tangent-plane orientation fixes only a consistent sign, not which one.
    timings : dict
        Seconds of ``normals``, ``orient``, ``poisson``, ``crop`` and ``total``.

    Raises
    ------
    ValueError
        If `points` is not (N, 3) with N >= 4 finite, or an option is out of range.
    """
    import open3d as o3d
    import trimesh

    p = np.ascontiguousarray(np.asarray(points, dtype=np.float64))
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {p.shape}")
    if p.shape[0] < 4:
        raise ValueError(f"points must hold at least 4 points for Poisson, got {p.shape[0]}")
    if not np.isfinite(p).all():
        raise ValueError("points must be finite")
    if not 0 <= density_quantile < 1:
        raise ValueError(f"density_quantile must be in [0, 1), got {density_quantile!r}")
    if not 1 <= int(depth) <= 16:
        raise ValueError(f"depth must be in [1, 16], got {depth!r}")

    timings: dict[str, float] = {}
    t_all = time.perf_counter()
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))
    t = time.perf_counter()
    if normals is None:
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(int(k_normals)))
        timings["normals"] = time.perf_counter() - t
        t = time.perf_counter()
        pc.orient_normals_consistent_tangent_plane(int(k_orient))
        timings["orient"] = time.perf_counter() - t
    else:
        n = np.ascontiguousarray(np.asarray(normals, dtype=np.float64))
        if n.shape != p.shape:
            raise ValueError(f"normals must have shape {p.shape} like points, got {n.shape}")
        pc.normals = o3d.utility.Vector3dVector(n)
        timings["normals"] = timings["orient"] = 0.0
    t = time.perf_counter()
    mesh, density = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(
        pc, depth=int(depth), scale=float(scale), linear_fit=bool(linear_fit), n_threads=int(n_threads))
    timings["poisson"] = time.perf_counter() - t
    t = time.perf_counter()
    v = np.asarray(mesh.vertices)
    f = np.asarray(mesh.triangles).astype(np.int64)
    if density_quantile > 0 and v.shape[0]:
        dens = np.asarray(density)
        keep = dens >= np.quantile(dens, density_quantile)
        remap = np.cumsum(keep) - 1
        f = remap[f[keep[f].all(axis=1)]]
        v = v[keep]
    out = trimesh.Trimesh(v, f, process=False)
    if len(out.faces) and out.volume < 0:
        out = trimesh.Trimesh(v, f[:, ::-1], process=False)
    timings["crop"] = time.perf_counter() - t
    timings["total"] = time.perf_counter() - t_all
    return out, timings
