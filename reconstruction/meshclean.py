"""Mesh clean-up after marching cubes: faces on jumps of the field dropped, small fragments
removed, watertightness checked.

Marching cubes meshes every sign change of the field, and an MLS field also changes sign
where the nearest sample switches between two sheets (a jump, not a zero): those faces go
(`drop_discontinuities`). Tiny components are what is left of outlier clumps
(`drop_fragments`). Both work on the face-vertex arrays with numpy and scipy's sparse
components; trimesh's own `split` and `is_watertight` were 5-10x slower on 2M faces.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from scipy.sparse.csgraph import connected_components

from .fields.base import Field
from .meshdata import MeshData

if TYPE_CHECKING:
    import trimesh

__all__ = ["drop_discontinuities", "discontinuous_faces", "drop_fragments", "is_watertight", "keep_faces", "median_spacing", "simplify"]


#: A vertex lies on a genuine part of the zero set when the field's slope across it, measured
#: SLOPE_STEP x max(voxel, point spacing) either way along the normal, is within this range (a
#: signed distance has slope 1).
SLOPE_RANGE = (0.25, 2.5)


SLOPE_STEP = 1.0


#: A face goes when this many of its corners fail the slope test.
BAD_CORNERS = 1


def drop_discontinuities(mesh, field: Field, *, point_spacing: float) -> tuple:
    """Remove faces that marching cubes put on a jump of the field rather than on its zero set.

    Where the nearest sample switches between two sheets or the two faces of a knife edge,
    the MLS value jumps from one fitted plane to the other; a sign change there is no
    surface, but marching cubes meshes it (ragged fins beyond sharp edges). Across a true
    zero crossing the value grows like the distance (slope ~ 1); across a jump the slope,
    (f(v + s n) - f(v - s n)) / 2s, is far larger or reversed.

    s is a voxel, or the point spacing when the grid is finer than the points: the field
    also steps a little (a fraction of the noise) wherever the nearest sample changes, and
    over a shorter stencil such a step reads as a jump (1M noisy points at resolution 512:
    3 % of the vertices flagged over half a voxel, 0.06 % over one spacing, once the
    decimation leaves no stray means). The accuracy tests (fins at the CSG creases, the
    thin plate, the close spheres) hold with this stencil.
    """
    bad_f = discontinuous_faces(np.asarray(mesh.vertices), np.asarray(mesh.vertex_normals), np.asarray(mesh.faces),
                                field, grid_spacing=float(mesh.metadata["grid"]["spacing"]),
                                point_spacing=point_spacing)
    if not bad_f.any():
        return mesh, 0
    return keep_faces(mesh, ~bad_f), int(bad_f.sum())


def discontinuous_faces(v: np.ndarray, n: np.ndarray, faces: np.ndarray, field: Field, *, grid_spacing: float,
                        point_spacing: float) -> np.ndarray:
    """(F,) bool: the faces `drop_discontinuities` removes (vertices `v`, unit normals `n`)."""
    s = SLOPE_STEP * max(grid_spacing, point_spacing)
    ok = np.isfinite(n).all(axis=1)
    slope = np.full(len(v), np.nan)
    slope[ok] = (field.value(v[ok] + s * n[ok]) - field.value(v[ok] - s * n[ok])) / (2 * s)
    with np.errstate(invalid="ignore"):
        bad_v = ~((slope > SLOPE_RANGE[0]) & (slope < SLOPE_RANGE[1]))
    return bad_v[faces].sum(axis=1) >= BAD_CORNERS


def is_watertight(faces: np.ndarray, n_vertices: int) -> bool:
    """Every edge in exactly two faces (trimesh's `is_watertight`, by one sort of int64 keys
    instead of its row hashing: 0.3 s instead of 2 s for 2M faces)."""
    if len(faces) == 0:
        return False
    e = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    k = np.sort(e[:, 0].astype(np.int64) * int(n_vertices) + e[:, 1])
    if k.size % 2:
        return False
    return bool(np.all(k[0::2] == k[1::2]) and np.all(k[2::2] != k[1:-1:2]))


def median_spacing(points: np.ndarray, tree=None, *, k: int = 1, sample: int = 20_000) -> float:
    """Median distance of `points` to their k-th nearest (a strided subsample of at most
    `sample` queries; `tree` a cKDTree already built on `points`)."""
    from scipy.spatial import cKDTree

    tree = cKDTree(points) if tree is None else tree
    k = min(k, points.shape[0] - 1)
    pick = points if points.shape[0] <= sample else points[:: points.shape[0] // sample]
    d, _ = tree.query(pick, k=k + 1, workers=-1)
    return float(np.median(d[:, k]))


def keep_faces(mesh, keep: np.ndarray):
    """The mesh (a trimesh.Trimesh or a `MeshData`, returned as the same) restricted to the faces
    in `keep`, unused vertices dropped, vertex normals and metadata kept."""
    faces = np.asarray(mesh.faces)[keep]
    if len(faces) == 0:
        out = MeshData(np.empty((0, 3)), np.empty((0, 3), dtype=np.int64), metadata=mesh.metadata)
    else:
        used = np.unique(faces)
        remap = np.full(len(mesh.vertices), -1, dtype=np.int64)
        remap[used] = np.arange(used.size)
        normals = mesh.vertex_normals
        out = MeshData(np.asarray(mesh.vertices)[used], remap[faces],
                       vertex_normals=None if normals is None else np.asarray(normals)[used], metadata=mesh.metadata)
    return out if isinstance(mesh, MeshData) else out.to_trimesh()


def drop_fragments(mesh, min_fragment: float):
    """Remove connected components with fewer than `min_fragment` x the faces.

    Components through shared vertices (scipy's connected_components on the face-vertex
    incidence), which is what a welded marching-cubes mesh needs and much faster than
    trimesh's edge-adjacency graph.
    """
    from scipy.sparse import coo_matrix

    faces = np.asarray(mesh.faces)
    nv = len(mesh.vertices)
    rows = np.repeat(np.arange(len(faces)), 3)
    inc = coo_matrix((np.ones(rows.size), (rows, faces.ravel())), shape=(len(faces), nv)).tocsr()
    # Vertex graph: v ~ w when they share a face (F^T F), components of that.
    _, vlabel = connected_components(inc.T @ inc, directed=False)
    labels = vlabel[faces[:, 0]]
    sizes = np.bincount(labels)
    keep = sizes[labels] >= max(1, int(np.ceil(min_fragment * len(faces))))
    if keep.all():
        return mesh
    return keep_faces(mesh, keep)


def simplify(mesh: "trimesh.Trimesh", target_faces: int) -> "trimesh.Trimesh":
    """The mesh decimated to about `target_faces` triangles by quadric edge collapse, closed
    where it was closed.

    fast-simplification (the pyvista project's wrapper of Sven Forstmann's simplifier: 0.7-1.3 s
    for 200k faces here, against 3.7 s for Open3D's `simplify_quadric_decimation`) first; if
    that opens a closed mesh (the 200k-face torus at 4k faces did), Open3D's, which keeps it
    closed more often; if both open it, the first closed result of twice the target, and so on
    up to the input. Vertex normals are dropped (the caller sets them); metadata kept. A mesh
    already at or below the target is returned as it is.
    """
    faces = np.asarray(mesh.faces)
    if len(faces) <= target_faces:
        return mesh
    verts = np.asarray(mesh.vertices, dtype=np.float64)
    closed = is_watertight(faces, len(verts))
    target = int(target_faces)
    while True:
        for method in (_simplify_fast, _simplify_open3d):
            v, f = method(verts, faces, target)
            if not closed or is_watertight(f, len(v)):
                import trimesh

                out = trimesh.Trimesh(vertices=v, faces=f, process=False)
                out.metadata.update(mesh.metadata)
                return out
        target *= 2
        if target >= len(faces):
            return mesh


def _simplify_fast(verts: np.ndarray, faces: np.ndarray, target: int):
    import fast_simplification

    v, f = fast_simplification.simplify(verts, faces.astype(np.int32), target_count=target)
    return np.asarray(v, dtype=np.float64), np.asarray(f, dtype=np.int64)


def _simplify_open3d(verts: np.ndarray, faces: np.ndarray, target: int):
    import open3d as o3d

    m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(verts), o3d.utility.Vector3iVector(faces))
    m = m.simplify_quadric_decimation(target_number_of_triangles=target)
    m.remove_unreferenced_vertices()
    return np.asarray(m.vertices, dtype=np.float64), np.asarray(m.triangles, dtype=np.int64)
