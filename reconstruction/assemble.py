"""One mesh from the tile meshes of a tiled run, one tile at a time: into memory, or streamed
into a binary PLY without the whole mesh ever being in one process.

A tile's mesh (`tiles._mesh_tile`) has its vertices keyed by the global marching-cubes grid
(`polygonize` keys: node index x 5 + vertex kind), welded within the tile. Only a vertex on
a tile box's boundary planes can also be in another tile (`seam_mask`): the few "seam"
vertices are all the driver has to match across tiles. So the assembly holds the seam
vertices of all tiles (they grow with the area of the cuts, not with the cloud) and one
tile's mesh at a time:

1. **Per tile** (in the mesh task, `tile_summary`): the connected components of the tile's
   faces (through shared vertices), each one's faces and non-seam vertices, and the seam
   vertices with their component.
2. **Driver** (`AssemblyPlan`): the components of all tiles joined through the seam keys
   they share: the fragments (`params.min_fragment`, as `meshclean.drop_fragments` on the
   welded mesh) are known before any vertex is written, and so are the vertex and face
   counts a PLY header declares. A seam vertex is written once, by the first tile (in tile
   order) that keeps a face on it.
3. **Write** (`assemble`): tile by tile, in tile order, the kept vertices (welded seam
   vertices by the global number their first tile gave them) and faces, into a `MeshData`
   or a PLY (`stream_ply`: vertex rows to the file, face rows to a scratch file appended
   after them). Watertightness is counted on the way: an edge between two seam vertices
   may have its two faces in two tiles; every other edge lies in one tile.

Both sinks give the same mesh, vertex for vertex, and the same mesh whatever the number of
workers (everything is in tile order). Written here because it is specific to our keyed
tiles: trimesh and Open3D merge meshes that are in memory.
"""
from __future__ import annotations

import os
import shutil
import tempfile
from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from .meshdata import MeshData
from .polygonize import _INTERIOR, _KINDS

__all__ = ["seam_mask", "tile_summary", "AssemblyPlan", "assemble", "stream_ply"]


def seam_mask(keys: np.ndarray, box: np.ndarray, node_dims) -> np.ndarray:
    """Vertices of a tile (keys of `polygonize`) that another tile can hold too: at a grid
    node or on a grid edge that lies on one of the planes bounding the tile's cell box
    `box` ((2, 3), [lo, hi) in cells). A cell's interior vertex never is. (The test also
    takes the edges that leave such a plane at right angles; they match no other tile's
    key, which costs nothing but a slot.)"""
    keys = np.asarray(keys, dtype=np.int64)
    node = keys // _KINDS
    g = np.stack(np.unravel_index(node, tuple(int(d) for d in node_dims)), axis=1)
    on = ((g == box[0]) | (g == box[1])).any(axis=1)
    return on & (keys % _KINDS != _INTERIOR)


def _components(faces: np.ndarray, n: int) -> np.ndarray:
    """Component label of each of `n` vertices, through the faces' edges (unused vertices:
    components of their own)."""
    if faces.shape[0] == 0:
        return np.arange(n, dtype=np.int64)
    r = faces[:, [0, 1, 2]].ravel()
    c = faces[:, [1, 2, 0]].ravel()
    g = coo_matrix((np.ones(r.size, dtype=np.int8), (r, c)), shape=(n, n))
    return connected_components(g, directed=False)[1].astype(np.int64)


def tile_summary(keys: np.ndarray, faces: np.ndarray, seam: np.ndarray) -> tuple[np.ndarray, dict]:
    """Step 1 for one tile: (vertex component labels (V,), the summary the driver needs:
    faces and non-seam used vertices per component, and the seam vertices' keys, local
    indices, components and whether a face uses them)."""
    n = keys.shape[0]
    labels = _components(faces, n)
    m = int(labels.max()) + 1 if n else 0
    used = np.zeros(n, dtype=bool)
    used[faces.ravel()] = True
    comp_faces = np.bincount(labels[faces[:, 0]], minlength=m) if faces.shape[0] else np.zeros(m, np.int64)
    inner = used & ~seam
    s = np.flatnonzero(seam)
    return labels, {"comp_faces": comp_faces.astype(np.int64),
                    "comp_inner": np.bincount(labels[inner], minlength=m).astype(np.int64),
                    "seam_keys": keys[s].astype(np.int64), "seam_index": s.astype(np.int64),
                    "seam_label": labels[s], "seam_used": used[s]}


@dataclass
class AssemblyPlan:
    """Step 2: what the driver decides from the tile summaries (in tile order)."""

    keep: list            # per tile: (components,) bool, the components that are kept
    owner: list           # per tile: (seam vertices,) bool, the tile writes that vertex
    seam_offsets: np.ndarray  # tile t's seam vertices are the seam entries [off[t], off[t + 1])
    group: np.ndarray     # per seam entry: its key's group (one per distinct key)
    base: np.ndarray      # per tile: global number of its first written vertex
    n_vertices: int
    n_faces: int

    @classmethod
    def build(cls, summaries: list[dict], min_fragment: float) -> "AssemblyPlan":
        T = len(summaries)
        ncomp = np.array([s["comp_faces"].size for s in summaries], dtype=np.int64)
        coff = np.concatenate([[0], np.cumsum(ncomp)])
        comp_faces = np.concatenate([s["comp_faces"] for s in summaries]) if T else np.zeros(0, np.int64)
        sizes = np.array([s["seam_keys"].size for s in summaries], dtype=np.int64)
        soff = np.concatenate([[0], np.cumsum(sizes)])
        keys = np.concatenate([s["seam_keys"] for s in summaries]) if T else np.zeros(0, np.int64)
        node = np.concatenate([s["seam_label"] + coff[t] for t, s in enumerate(summaries)]) if T else keys
        used = np.concatenate([s["seam_used"] for s in summaries]) if T else np.zeros(0, bool)
        order = np.argsort(keys, kind="stable")  # equal keys stay in tile order
        ks = keys[order]
        same = ks[1:] == ks[:-1]
        # Components of all tiles joined through the seam keys they share.
        n = int(coff[-1])
        pairs = np.unique(node[order[:-1][same]] * n + node[order[1:][same]])  # one edge per pair
        g = coo_matrix((np.ones(pairs.size), (pairs // n, pairs % n)), shape=(n, n))
        _, glabel = connected_components(g, directed=False)
        total = int(comp_faces.sum())
        gfaces = np.bincount(glabel, weights=comp_faces)
        need = max(1, int(np.ceil(min_fragment * total))) if min_fragment > 0 else 1
        keep_all = gfaces[glabel] >= need
        # The group of each entry (one per distinct key), and its owner: the first entry, in
        # tile order, whose tile keeps a face on it.
        gid_sorted = np.concatenate([[0], np.cumsum(~same)]) if ks.size else np.zeros(0, np.int64)
        group = np.empty(ks.size, dtype=np.int64)
        group[order] = gid_sorted
        live = used & keep_all[node]
        first = np.full(int(gid_sorted[-1]) + 1 if ks.size else 0, -1, dtype=np.int64)
        lo = order[live[order]]  # live entries in key order, tile order within a key
        grp = group[lo]
        head = np.ones(lo.size, dtype=bool)
        head[1:] = grp[1:] != grp[:-1]
        first[grp[head]] = lo[head]
        owner_all = np.zeros(ks.size, dtype=bool)
        owner_all[first[first >= 0]] = True
        keep = [keep_all[coff[t]:coff[t + 1]] for t in range(T)]
        owner = [owner_all[soff[t]:soff[t + 1]] for t in range(T)]
        counts = np.array([int(s["comp_inner"][keep[t]].sum()) + int(owner[t].sum())
                           for t, s in enumerate(summaries)], dtype=np.int64)  # a loop over tiles
        faces = np.array([int(s["comp_faces"][keep[t]].sum()) for t, s in enumerate(summaries)], dtype=np.int64)
        base = np.concatenate([[0], np.cumsum(counts)])[:-1]
        return cls(keep=keep, owner=owner, seam_offsets=soff, group=group, base=base, n_vertices=int(counts.sum()), n_faces=int(faces.sum()))


class _Edges:
    """Watertightness counted tile by tile: an edge must be in exactly two faces."""

    def __init__(self):
        self.ok = True
        self.seam = []
        self.faces = 0

    def add(self, faces: np.ndarray, on_seam: np.ndarray) -> None:
        """One tile's kept faces (F, 3) in global vertex numbers; `on_seam` (F, 3): which
        corners are seam vertices."""
        self.faces += faces.shape[0]
        if faces.shape[0] == 0:
            return
        # Edge keys lo * 2^31 + hi, sorted in place and counted by runs: 2 arrays of 3F int64
        # at most (np.unique on the (3F, 2) sorted pairs took 276 MB for 2M faces, this 100 MB;
        # the driver holds one tile's mesh at a time, and a tile's faces set its peak).
        nxt = np.asarray(faces, dtype=np.int64)[:, [1, 2, 0]]
        key = np.minimum(faces, nxt).astype(np.int64, copy=False)
        np.maximum(faces, nxt, out=nxt)
        key *= 1 << 31
        key += nxt
        del nxt
        key = key.reshape(-1)
        seam_keys = key[(on_seam & on_seam[:, [1, 2, 0]]).reshape(-1)]
        key.sort()
        first = np.flatnonzero(np.concatenate([[True], key[1:] != key[:-1]]))
        c = np.diff(np.append(first, key.size))
        k = key[first]
        del key, first
        ks = np.zeros(k.size, dtype=bool)
        ks[np.searchsorted(k, seam_keys)] = True
        if np.any(c[~ks] != 2):
            self.ok = False
        self.seam.append((k[ks], c[ks]))

    def watertight(self) -> bool:
        if not self.ok or self.faces == 0:
            return False
        if not self.seam:
            return True
        k = np.concatenate([s[0] for s in self.seam])
        c = np.concatenate([s[1] for s in self.seam])
        u, inv = np.unique(k, return_inverse=True)
        return bool(np.all(np.bincount(inv.reshape(-1), weights=c, minlength=u.size) == 2))


def _tile_pieces(plan: AssemblyPlan, t: int, tile: dict, gseam: np.ndarray):
    """The rows tile `t` writes and its kept faces in global numbers; fills `gseam` (global
    number per seam group) for the seam vertices it owns."""
    labels, faces, seam_index = tile["labels"], tile["faces"], tile["seam_index"]
    n = labels.shape[0]
    keep = plan.keep[t]
    kept = keep[labels[faces[:, 0]]] if faces.shape[0] else np.zeros(0, dtype=bool)
    faces = faces[kept]
    used = np.zeros(n, dtype=bool)
    used[faces.ravel()] = True
    seam = np.zeros(n, dtype=bool)
    seam[seam_index] = True
    write = used & ~seam
    write[seam_index[plan.owner[t]]] = True
    gnum = np.full(n, -1, dtype=np.int64)
    rows = np.flatnonzero(write)
    gnum[rows] = plan.base[t] + np.arange(rows.size)
    groups = plan.group[plan.seam_offsets[t]:plan.seam_offsets[t + 1]]
    own = plan.owner[t]
    gseam[groups[own]] = gnum[seam_index[own]]
    other = used[seam_index] & ~own
    gnum[seam_index[other]] = gseam[groups[other]]
    return rows, gnum[faces], seam[faces]


def _tiles(paths: list, plan: AssemblyPlan, edges: _Edges):
    """Step 3's walk, shared by both sinks: per tile in order, the data rows it writes and its
    kept faces in global vertex numbers (watertightness counted into `edges`)."""
    gseam = np.full(int(plan.group.max()) + 1 if plan.group.size else 0, -1, dtype=np.int64)
    for t, path in enumerate(paths):
        with np.load(path) as z:
            tile = {k: z[k] for k in ("data", "faces", "labels", "seam_index")}
        rows, f, on = _tile_pieces(plan, t, tile, gseam)
        edges.add(f, on)
        yield tile["data"][rows], f


def _rgb(d: np.ndarray) -> np.ndarray | None:
    """The colour columns of tile data (float, after positions and normals) as uint8, or None."""
    return np.clip(np.round(d[:, 6:9]), 0, 255).astype(np.uint8) if d.shape[1] > 6 else None


def assemble(paths: list, plan: AssemblyPlan) -> tuple[MeshData, bool]:
    """Step 3 into memory: the welded mesh (columns of the tiles' ``data``: positions,
    normals, colours) as a `MeshData` in the tiles' frame, and whether it is watertight.
    `paths`: the saved meshes of the tiles `plan` was built on, in tile order."""
    edges = _Edges()
    pieces = list(_tiles(paths, plan, edges))
    if not pieces:
        return MeshData(np.zeros((0, 3)), np.zeros((0, 3), np.int64)), False
    d = np.concatenate([p[0] for p in pieces])
    rgb = _rgb(d)
    colors = None if rgb is None else np.concatenate([rgb, np.full((d.shape[0], 1), 255, np.uint8)], axis=1)
    return MeshData(d[:, :3], np.concatenate([p[1] for p in pieces]), d[:, 3:6], colors), edges.watertight()


def stream_ply(paths: list, plan: AssemblyPlan, out_path, *, scale: float = 1.0, center=0.0,
               precision: str = "float32") -> bool:
    """Step 3 into a binary PLY at `out_path` (the bytes `io.write_mesh` writes for the mesh
    `assemble` returns, moved by x * scale + center): only one tile's mesh is in memory at a
    time. Returns whether the mesh is watertight."""
    from .io.mesh import ply_face_bytes, ply_header, ply_vertex_bytes

    edges = _Edges()
    out_path = os.fspath(out_path)
    tmp = tempfile.NamedTemporaryFile(prefix=".faces-", dir=os.path.dirname(os.path.abspath(out_path)), delete=False)
    try:
        with open(out_path, "wb") as out, tmp:
            wrote_header = False
            for d, f in _tiles(paths, plan, edges):
                rgb = _rgb(d)
                if not wrote_header:
                    out.write(ply_header(plan.n_vertices, plan.n_faces, normals=True, colors=rgb is not None,
                                         precision=precision))
                    wrote_header = True
                out.write(ply_vertex_bytes(d[:, :3] * scale + center, d[:, 3:6], rgb, precision))
                tmp.write(ply_face_bytes(f))
            if not wrote_header:
                out.write(ply_header(0, 0, normals=True, colors=False, precision=precision))
            tmp.flush()
            with open(tmp.name, "rb") as src:
                shutil.copyfileobj(src, out, 16 << 20)
    except BaseException:
        if os.path.exists(out_path):  # no half-written mesh left behind
            os.unlink(out_path)
        raise
    finally:
        os.unlink(tmp.name)
    return edges.watertight()
