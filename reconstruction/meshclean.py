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

__all__ = ["drop_discontinuities", "discontinuous_faces", "close_punched_holes", "drop_fragments", "is_watertight", "keep_faces", "median_spacing", "simplify"]


#: A vertex lies on a genuine part of the zero set when the field's slope across it, measured
#: SLOPE_STEP x max(voxel, point spacing) either way along the normal, is within this range (a
#: signed distance has slope 1).
SLOPE_RANGE = (0.25, 2.5)


SLOPE_STEP = 1.0


#: A face goes when this many of its corners fail the slope test.
BAD_CORNERS = 1

#: `close_punched_holes`: a hole the slope test punched is closed when its rim is one simple
#: loop of at most this many edges, every one of them an edge of a dropped face.
PUNCHED_HOLE_EDGES = 24
#: ... and its rim's vertex normals agree: their mean is at least this long (a flat fan fits a
#: smooth patch; at a crease they disagree). Measured: the one hole of the noisy 200k torus
#: 0.992; the holes along cube_minus_sphere's creases 0.34-0.95 but 8 of 120 (closing them
#: all raised its Hausdorff distance 0.023 -> 0.032), the thin plate's rim 0.67-0.96 but 3 of 29.
PUNCHED_HOLE_NORMALS = 0.95
#: ... and the field's PUNCHED_HOLE_NEIGHBOURS points nearest its centroid all have normals
#: within acos(PUNCHED_HOLE_POINT_COS) of that mean: no crease, no second sheet, no flap left
#: of a fin there. With the rim's normals alone, 7 holes closed on cube_minus_sphere and the
#: fan on a flap 4.7 voxels off the truth raised its fin area near the creases 0 -> 1.7e-5
#: (and 6x on its range scan).
PUNCHED_HOLE_NEIGHBOURS = 24
PUNCHED_HOLE_POINT_COS = 0.9


def drop_discontinuities(mesh, field: Field, *, point_spacing: float, close_holes: bool = True) -> tuple:
    """Remove faces that marching cubes put on a jump of the field rather than on its zero set:
    (mesh, faces dropped, holes closed).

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

    With `close_holes`, the small holes the dropped faces leave in a surface that was whole
    there are closed again (`close_punched_holes`).
    """
    bad_f = discontinuous_faces(np.asarray(mesh.vertices), np.asarray(mesh.vertex_normals), np.asarray(mesh.faces),
                                field, grid_spacing=float(mesh.metadata["grid"]["spacing"]),
                                point_spacing=point_spacing)
    if not bad_f.any():
        return mesh, 0, 0
    if close_holes:
        out, closed = close_punched_holes(mesh, bad_f, field)
        return out, int(bad_f.sum()), closed
    return keep_faces(mesh, ~bad_f), int(bad_f.sum()), 0


def _edge_keys(faces: np.ndarray, n_vertices: int) -> tuple[np.ndarray, np.ndarray]:
    """(3F,) int64 keys of the faces' undirected edges (a, b, a < b: a * V + b), and the
    directed edges (3F, 2) in the faces' own order (a -> b, b -> c, c -> a)."""
    d = faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    e = np.sort(d, axis=1)
    return e[:, 0].astype(np.int64) * int(n_vertices) + e[:, 1], d


def close_punched_holes(mesh, dropped: np.ndarray, field=None, *, max_edges: int = PUNCHED_HOLE_EDGES) -> tuple:
    """Close the small holes `drop_discontinuities` left: (mesh, holes closed).

    `mesh` is the mesh marching cubes made, `dropped` (F,) bool its faces the slope test
    removes. A hole is closed where its rim is one simple loop (each rim vertex on two rim
    edges) of at most `max_edges` edges, all of them edges of dropped faces: a hole the jump
    of the field punched into a surface that was whole there. A fan from the rim's centroid
    closes it, wound like the faces around it; the centroid's normal is its rim's mean. The
    field itself is broken across such a hole (that is why its faces went), so the fan is not
    projected onto it. Rims that were there before (an open scan's boundary, its occlusion
    holes, cells without 8 corners) and long or pinched rims stay open.

    Written here because the libraries' hole fillers (trimesh.repair.fill_holes: triangles
    and quads only; VTK's vtkFillHolesFilter through Open3D or pyvista: every hole below a
    radius, scan holes included) cannot be told which holes are the slope test's.

    Measured on the 200k-point noisy torus (a sampling gap, 15 faces dropped): one hole,
    closed, and the mesh watertight again.
    """
    faces = np.asarray(mesh.faces)
    nv = len(mesh.vertices)
    if not dropped.any() or dropped.all():
        return keep_faces(mesh, ~dropped), 0
    # Only the kept faces around the dropped ones: every edge with an end on a dropped face
    # has all its faces there, so its count is exact (a hole's rim is such edges; a rim that
    # leaves them shows as a loop with loose ends, which stays open below).
    on_dropped = np.zeros(nv, dtype=bool)
    on_dropped[faces[dropped].ravel()] = True
    kept = faces[~dropped & on_dropped[faces].any(axis=1)]
    keys, directed = _edge_keys(kept, nv)
    order = np.argsort(keys, kind="stable")
    ks = keys[order]
    single = np.ones(ks.size, dtype=bool)
    same = ks[1:] == ks[:-1]
    single[1:] &= ~same
    single[:-1] &= ~same
    rim = order[single]  # edges of one kept face: the holes' rims, directed as their faces
    rim = rim[on_dropped[directed[rim, 0]] | on_dropped[directed[rim, 1]]]
    if rim.size == 0:
        return keep_faces(mesh, ~dropped), 0
    dkeys, _ = _edge_keys(faces[dropped], nv)
    punched = np.isin(keys[rim], dkeys)
    d = directed[rim]
    from scipy.sparse import coo_matrix

    g = coo_matrix((np.ones(len(d)), (d[:, 0], d[:, 1])), shape=(nv, nv))
    _, label = connected_components(g, directed=False)
    loop = label[d[:, 0]]
    n_loops = int(label.max()) + 1
    edges = np.bincount(loop, minlength=n_loops)
    new = np.bincount(loop, weights=punched, minlength=n_loops) == edges
    # A simple loop: every rim vertex starts one rim edge and ends one.
    out_deg = np.bincount(d[:, 0], minlength=nv)
    in_deg = np.bincount(d[:, 1], minlength=nv)
    bad_vertex = (out_deg != 1) | (in_deg != 1)
    pinched = np.bincount(loop, weights=bad_vertex[d[:, 0]] | bad_vertex[d[:, 1]], minlength=n_loops) > 0
    close = (edges > 0) & new & ~pinched & (edges <= max_edges)
    if mesh.vertex_normals is None or field is None or not close.any():
        return keep_faces(mesh, ~dropped), 0
    # Per loop: the sums of its rim vertices' positions and normals (each vertex starts one edge).
    v, vn = np.asarray(mesh.vertices), np.asarray(mesh.vertex_normals)
    centroid = np.stack([np.bincount(loop, weights=v[d[:, 0], ax], minlength=n_loops) for ax in range(3)],
                        axis=1) / np.maximum(edges, 1)[:, None]
    m = np.stack([np.bincount(loop, weights=vn[d[:, 0], ax], minlength=n_loops) for ax in range(3)], axis=1)
    length = np.linalg.norm(m, axis=1)
    close &= length >= PUNCHED_HOLE_NORMALS * np.maximum(edges, 1)
    mean_n = m / np.maximum(length, 1e-300)[:, None]
    ids = np.flatnonzero(close)
    if ids.size:
        k = min(PUNCHED_HOLE_NEIGHBOURS, field.points.shape[0])
        _, nb_ = field.tree.query(centroid[ids], k=k, workers=-1)
        agree = np.einsum("hkc,hc->hk", field.point_normals[np.asarray(nb_).reshape(ids.size, k)], mean_n[ids])
        close[ids[agree.min(axis=1) < PUNCHED_HOLE_POINT_COS]] = False
        ids = np.flatnonzero(close)
    if ids.size == 0:
        return keep_faces(mesh, ~dropped), 0
    take = close[loop]
    slot = np.full(n_loops, -1, np.int64)
    slot[ids] = np.arange(ids.size)
    fan = np.column_stack([d[take, 1], d[take, 0], nv + slot[loop[take]]])  # rim edge reversed: wound like its face
    whole = MeshData(np.concatenate([v, centroid[ids]]), np.concatenate([faces, fan]),
                     vertex_normals=np.concatenate([vn, mean_n[ids]]), metadata=mesh.metadata)
    out = keep_faces(whole, np.concatenate([~dropped, np.ones(len(fan), dtype=bool)]))
    return (out if isinstance(mesh, MeshData) else out.to_trimesh()), int(ids.size)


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
    k = np.sort(_edge_keys(np.asarray(faces), n_vertices)[0])
    if k.size % 2:
        return False
    return bool(np.all(k[0::2] == k[1::2]) and np.all(k[2::2] != k[1:-1:2]))


def median_spacing(points: np.ndarray, tree=None, *, k: int = 1, sample: int = 20_000) -> float:
    """Median distance of `points` to their k-th nearest (a strided subsample of at most
    `sample` queries; `tree` a cKDTree already built on `points`)."""
    from scipy.spatial import cKDTree

    from .knn import own_knn

    tree = cKDTree(points) if tree is None else tree
    k = min(k, points.shape[0] - 1)
    n = points.shape[0]
    d, _ = own_knn(tree, points, k + 1, None if n <= sample else slice(None, None, n // sample))
    return float(np.median(d[:, k]))


def keep_faces(mesh, keep: np.ndarray):
    """The mesh (a trimesh.Trimesh or a `MeshData`, returned as the same) restricted to the faces
    in `keep`, unused vertices dropped, vertex normals and metadata kept."""
    faces = np.asarray(mesh.faces)[keep]
    if len(faces) == 0:
        out = MeshData(np.empty((0, 3)), np.empty((0, 3), dtype=np.int64), metadata=mesh.metadata)
    else:
        # The used vertices, sorted: a mask over the vertices (np.unique hashes and sorts 3F
        # entries: 0.15 s a call at 2M faces; this is one scatter).
        mask = np.zeros(len(mesh.vertices), dtype=bool)
        mask[faces.ravel()] = True
        used = np.flatnonzero(mask)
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
