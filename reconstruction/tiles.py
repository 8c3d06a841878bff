"""Tiled reconstruction: a cloud cut into tiles of the one global marching-cubes grid, each
tile built by the same surface builder as a whole cloud (`surface`), the tiles run as tasks
on Dask distributed, their meshes welded into one.

The driver (the process that calls `reconstruct_tiled`) does the small global steps; the
workers do the tiles. In order:

0. **Store.** The points are bucketed into blocks on disk (a scratch directory every worker
   can read: `BlockStore`), in the canonical frame (centre and scale of the whole cloud).
   A cloud in memory is preprocessed as a whole first (`preprocess`: duplicates, outliers,
   spatial order), exactly as the one-piece path does; a file is streamed in chunks
   (`iter_chunks`: binary PLY by memory map, LAS/LAZ by laspy's chunk iterator) and each
   tile merges duplicates and filters outliers over its own points and halo. A COPC file is
   only counted: the tasks read it by region (`CopcStore`).
1. **Global statistics** (`SurfaceGlobals`): the noise ratio, the median spacing and the
   point count, measured on the whole cloud (a cloud in memory) or from a sample of every
   block (a file, `_block_stats`), then the automatic resolution, the grid (origin, cell
   side, cells) and the tiles: boxes of whole bricks of that grid, so that every cell
   belongs to exactly one tile, cut by a k-d split at the quantiles of the statistics' sample
   so that they hold near-equal shares of the points (`_tile_boxes`). A tile's outlier filter
   (a streamed file) measures against the whole cloud's median spacing.
2. **Orient** (one task per tile): graph, PCA normals, pruning and orientation
   (`surface.orient_surface_points`) over the tile and its halo, saved to the scratch
   directory; the task returns the normals of the points near the tile's boundary.
3. **Agree** (driver, `agree_signs`): the tile's graph components are the unknowns, one sign
   each; two of them that hold the same point vote with their normals there; the signs come
   from a maximum spanning tree of the votes, and each connected group keeps the outward
   side most of its points were given by their own tile's outward rule. The points near
   the tiles' boundaries are saved by the orient tasks and matched a range of ids at a time.
4. **Mesh** (one task per tile): the bandwidth and fit (`surface.fit_oriented`), marching
   cubes on the tile's own bricks of the global grid (`polygonize.mesh_bricks`), the slope
   test; vertices carry their global grid key.
5. **Assemble** (driver, `assemble`): the tile meshes welded by key in tile order, one tile
   at a time: a vertex on a seam is the same key on both sides and becomes one vertex, so a
   closed surface stays watertight. Each mesh task summarises its tile (components, seam
   vertices), so the fragments and the counts are known before a vertex is written, and a
   PLY output is streamed tile by tile (`reconstruct_file`, the service's cluster jobs):
   the whole mesh is never in the driver. Then simplification (in memory), the input's units.

The halo: a node of a tile's cell is evaluated from its nearest point and that point's
neighbour list, which reaches LIST_MARGIN support radii; the support radius, the PCA and the
graph of every point on the way need their own neighbourhoods. The halo is HALO_SUPPORTS x
the support radius expected from the spacing and the support count
(`pipeline.expected_support_radius`). The points at the halo's outer edge see half their
neighbourhood, so their k-th neighbour distance comes out too large: the tile's graph clips it
to each point's distance from the loaded box's faces (`graphs.box_margin`), and the points
deep in the tile get the whole cloud's graph exactly (a 200k-point scan in 8 tiles: the
one-piece mesh's every vertex). Every graph kind is decided locally: a k-SIG or kNN edge by
the ends' k-th neighbour distances, a pruned Delaunay edge by an empty ball of radius at most
`graphs.WITNESS_FACTOR` (4) times the ends' spacing s (6th neighbour distance), so by the
points within 8 s of its ends; with graph="delaunay" the halo is 8 median s wider (the support
halo alone is 10-14 median s). An edge the box cannot decide is left out, never invented.
Every mesh task checks the halo: ``stats["tile_halo_short"]`` counts the points that decide a
tile's nodes but whose neighbour list reached the edge of the halo (0 in every test and
benchmark so far).

Determinism: every task is a pure function of the stored points and the plan, and the
driver welds in tile order, so the mesh bytes do not depend on the number of workers or on
the order tiles finish in. A worker lost mid-run has its tasks re-run by Dask (`retries`).
"""
from __future__ import annotations

import math
import os
import shutil
import tempfile
import time
from dataclasses import dataclass, field as dc_field
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from .cloud import PointCloud
from .meshdata import MeshData
from .params import ReconstructionParams

__all__ = ["reconstruct_tiled", "reconstruct_file", "TilePlan", "BlockStore", "iter_chunks", "agree_signs",
           "TILED_STAGES", "TILE_AUTO_POINTS", "TILE_POINTS", "local_cluster", "resolve_tiles", "CopcStore", "is_copc"]

#: The stages a tiled run reports to its progress callback.
TILED_STAGES = ("preprocess", "orient tiles", "mesh tiles", "assemble")
#: ``tiles="auto"`` tiles a cloud of more than this many points (one process below it: a
#: one-piece run of 2M points takes ~3 GB and a few minutes on 2 cores).
TILE_AUTO_POINTS = 2_000_000
#: ``tiles="auto"`` aims at about this many points per tile (the LiDAR benchmark's workers,
#: benchmarks/results/tiles.md: 2.3 GB peak at 10M points, 2.9 GB at 30M).
TILE_POINTS = 1_000_000
#: Halo width in expected support radii (see the module docstring).
HALO_SUPPORTS = 4.0
#: Points per block of the store (blocks are read by the tiles that overlap them).
BLOCK_POINTS = 200_000
#: Points read per chunk when a file is streamed into the store.
CHUNK_POINTS = 2_000_000
#: Sample of the per-block statistics (all blocks together).
STATS_SAMPLE = 60_000
#: Ranges of global ids the driver matches the tiles' overlap points in, one at a time
#: (`agree_signs`): its memory for the agreement is about 1 / AGREE_RANGES of the overlaps'.
AGREE_RANGES = 16
#: Retries of a tile task whose worker died.
RETRIES = 3

Progress = Callable[[str, float], None]


# ------------------------------------------------------------------------------- the plan

@dataclass
class TilePlan:
    """What the driver decided for the whole cloud; every task gets it."""

    center: np.ndarray          # canonical frame: x_canonical = (x - center) / scale
    scale: float
    origin: np.ndarray          # the global grid: node (i,j,k) at origin + spacing (i,j,k)
    spacing: float
    cells: np.ndarray
    resolution: int
    brick: int
    boxes: np.ndarray           # (T, 2, 3) cell boxes [lo, hi) of the tiles, in cells
    halo: float                 # canonical units
    globals_: object            # surface.SurfaceGlobals
    point_spacing: float        # the slope test's spacing (of the points the fields are built on)
    support_radius: float       # the expected median support radius (the band's base term)
    gap_median: float           # median 6th-neighbour distance of the points the fields are built on
    params: ReconstructionParams
    prefiltered: bool           # the points were preprocessed as a whole (duplicates, outliers)
    threads: int = 1            # threads of one task's marching cubes
    outlier_median: float | None = None  # the whole cloud's median 8th-neighbour distance (`_filter_tile`)

    def core_box(self, t: int) -> tuple[np.ndarray, np.ndarray]:
        """Canonical box [lo, hi] of tile `t`'s own cells."""
        return self.origin + self.boxes[t, 0] * self.spacing, self.origin + self.boxes[t, 1] * self.spacing


def resolve_tiles(tiles, n_points: int) -> int | None:
    """The number of tiles `tiles` ("auto", an int >= 1 or None) asks for a cloud of
    `n_points`; None: one piece (no tiling)."""
    if tiles is None:
        return None
    if tiles == "auto":
        return None if n_points <= TILE_AUTO_POINTS else max(2, math.ceil(n_points / TILE_POINTS))
    if isinstance(tiles, bool) or not isinstance(tiles, (int, np.integer)) or tiles < 1:
        raise ValueError(f"tiles must be 'auto', None or an integer >= 1, got {tiles!r}")
    return int(tiles)


def _split_counts(bricks: np.ndarray, n_tiles: int) -> np.ndarray:
    """Tiles per axis (product >= n_tiles) keeping tiles near cubic in bricks."""
    t = np.ones(3, dtype=np.int64)
    while t.prod() < n_tiles:
        room = np.where(t < bricks, bricks / t, -1.0)
        a = int(np.argmax(room))
        if room[a] <= 0:
            break
        t[a] += 1
    return t


def _tile_boxes(cells: np.ndarray, brick: int, n_tiles: int, sample: np.ndarray | None = None) -> np.ndarray:
    """(T, 2, 3) cell boxes of whole bricks that cover the grid's cells.

    With `sample` (points in cell units, a sample of the cloud in proportion to its density),
    the boxes hold near-equal shares of the points: a k-d split at the sample's quantiles, each
    side getting tiles for its share (`_balanced_boxes`). Without, the brick grid is cut into
    near-equal blocks (at least n_tiles). A scan's density is far from uniform (a LiDAR station's
    surroundings are sampled 10-100x denser than the far ground): equal blocks of 10M points in
    12 tiles gave one tile most of the points and its worker a 5.8 GB peak."""
    nb = -(-cells // brick)
    if sample is not None and len(sample):
        lo, hi = _balanced_boxes(nb, n_tiles, np.clip(np.floor(sample / brick).astype(np.int64), 0, nb - 1))
        return np.stack([lo * brick, np.minimum(hi * brick, cells)], axis=1).astype(np.int64)
    t = _split_counts(nb, n_tiles)
    cuts = [np.unique(np.round(np.linspace(0, nb[a], t[a] + 1)).astype(np.int64)) * brick for a in range(3)]
    boxes = []
    for i in range(len(cuts[0]) - 1):
        for j in range(len(cuts[1]) - 1):
            for k in range(len(cuts[2]) - 1):
                lo = np.array([cuts[0][i], cuts[1][j], cuts[2][k]])
                hi = np.minimum(np.array([cuts[0][i + 1], cuts[1][j + 1], cuts[2][k + 1]]), cells)
                boxes.append((lo, hi))
    return np.array(boxes, dtype=np.int64).reshape(-1, 2, 3)


def _balanced_boxes(nb: np.ndarray, n_tiles: int, bricks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """k-d split of the brick box [0, nb) into n_tiles boxes holding near-equal counts of the
    sample's bricks `bricks` (M, 3); (lo, hi) in bricks, (T, 3) each, in a deterministic order.

    A box that gets n tiles is cut at the brick boundary nearest to the (n // 2) / n quantile
    of its sample, along whichever of its sides at least half as long as the longest brings
    that boundary nearest (a dense spot narrower than a brick spoils one axis's cut; tiles stay
    near cubic, so their halos stay small), and each side gets tiles in proportion to the
    sample it holds: near-equal shares for any n. Halving the fullest box until there were
    n_tiles (the first version) left boxes of two sizes unless n_tiles was a power of two: 30
    tiles of a 30M-point cloud were 28 of 1/32 and 2 of 1/16 of the points, and the largest
    set the workers' peak memory. A loop over tiles (a few dozen), not over points."""
    los, his = [], []
    todo = [(np.zeros(3, dtype=np.int64), np.asarray(nb, dtype=np.int64), np.arange(len(bricks)), int(n_tiles))]
    while todo:
        lo, hi, idx, n = todo.pop()
        e = hi - lo
        if n <= 1 or e.max() <= 1:  # a box of one brick cannot be cut: fewer tiles
            los.append(lo)
            his.append(hi)
            continue
        n1 = n // 2
        if idx.size:
            target = idx.size * n1 / n
            best = np.inf
            for ax in np.flatnonzero((e > 1) & (2 * e >= e.max())):
                cum = np.cumsum(np.bincount(bricks[idx, ax] - lo[ax], minlength=int(e[ax])))[:-1]
                j = int(np.argmin(np.abs(cum - target)))
                if abs(cum[j] - target) < best:
                    best, a, c = abs(cum[j] - target), int(ax), j + 1
            left = bricks[idx, a] < lo[a] + c
            n1 = int(np.clip(np.round(n * np.count_nonzero(left) / idx.size), 1, n - 1))
        else:
            a = int(np.argmax(e))
            c = max(1, int(e[a]) * n1 // n)
            left = np.zeros(0, dtype=bool)
        mid_hi, mid_lo = hi.copy(), lo.copy()
        mid_hi[a] = mid_lo[a] = lo[a] + c
        todo.append((mid_lo, hi, idx[~left], n - n1))  # popped second: the left side comes first
        todo.append((lo, mid_hi, idx[left], n1))
    return np.array(los), np.array(his)


# ------------------------------------------------------------------------------- the store

class BlockStore:
    """Points bucketed on disk into a regular grid of blocks over the canonical box.

    Every block is a list of .npy files (one per chunk written), named in `files`; a tile
    reads the blocks its box and halo overlap. Small to pickle: tasks get the store itself.
    """

    #: Points decoded from the input by this copy of the store (a task's own count): a
    #: `CopcStore` reads the file by region; this store reads its own blocks, never the file.
    points_read = 0

    def __init__(self, root: str | Path, lo: np.ndarray, hi: np.ndarray, n_points: int, *, has_normals: bool,
                 has_colors: bool):
        self.root = str(root)
        self.lo = np.asarray(lo, dtype=np.float64)
        size = np.maximum(np.asarray(hi, dtype=np.float64) - self.lo, 1e-12)
        n_blocks = max(1, math.ceil(n_points / BLOCK_POINTS))
        # Blocks along each axis in proportion to the extent, about n_blocks in all (a surface
        # fills few of them, so they are taken a little smaller).
        side = float(np.prod(size) / (2 * n_blocks)) ** (1 / 3)
        self.dims = np.maximum(1, np.ceil(size / max(side, 1e-12))).astype(np.int64)
        self.side = size / self.dims
        self.files: dict[int, list[str]] = {}
        self.counts: dict[int, int] = {}
        self.has_normals, self.has_colors = has_normals, has_colors
        self._chunks = 0

    def block_of(self, pts: np.ndarray) -> np.ndarray:
        q = np.clip(np.floor((pts - self.lo) / self.side).astype(np.int64), 0, self.dims - 1)
        return (q[:, 0] * self.dims[1] + q[:, 1]) * self.dims[2] + q[:, 2]

    def add(self, pts: np.ndarray, gid: np.ndarray, normals=None, colors=None) -> None:
        """Write one chunk of canonical points (with their global ids) into their blocks."""
        b = self.block_of(pts)
        order = np.argsort(b, kind="stable")
        ub, start = np.unique(b[order], return_index=True)
        stop = np.append(start[1:], order.size)
        c = self._chunks
        self._chunks += 1
        for blk, s0, s1 in zip(ub.tolist(), start.tolist(), stop.tolist()):
            sel = order[s0:s1]
            cols = [pts[sel], gid[sel][:, None].astype(np.float64)]
            if self.has_normals:
                cols.append(normals[sel])
            if self.has_colors:
                cols.append(colors[sel].astype(np.float64))
            path = os.path.join(self.root, f"b{blk}_{c}.npy")
            np.save(path, np.concatenate(cols, axis=1))
            self.files.setdefault(blk, []).append(path)
            self.counts[blk] = self.counts.get(blk, 0) + int(sel.size)

    def blocks_in(self, lo: np.ndarray, hi: np.ndarray) -> list[int]:
        a = np.clip(np.floor((lo - self.lo) / self.side).astype(np.int64), 0, self.dims - 1)
        b = np.clip(np.floor((hi - self.lo) / self.side).astype(np.int64), 0, self.dims - 1)
        ids = np.stack(np.meshgrid(*(np.arange(a[i], b[i] + 1) for i in range(3)), indexing="ij"), -1).reshape(-1, 3)
        keys = (ids[:, 0] * self.dims[1] + ids[:, 1]) * self.dims[2] + ids[:, 2]
        return [int(k) for k in keys if int(k) in self.files]

    def read_blocks(self, blocks) -> np.ndarray:
        rows = [np.load(p) for b in blocks for p in self.files[b]]
        width = 4 + 3 * self.has_normals + 3 * self.has_colors
        return np.concatenate(rows) if rows else np.empty((0, width))

    def load(self, lo: np.ndarray, hi: np.ndarray):
        """The points in the box [lo, hi], sorted by global id: (points, gid, normals, colors)."""
        data = self.read_blocks(self.blocks_in(lo, hi))
        inside = np.all((data[:, :3] >= lo) & (data[:, :3] <= hi), axis=1)
        data = data[inside]
        data = data[np.argsort(data[:, 3], kind="stable")]
        pts = np.ascontiguousarray(data[:, :3])
        gid = data[:, 3].astype(np.int64)
        c = 4
        normals = colors = None
        if self.has_normals:
            normals = np.ascontiguousarray(data[:, c:c + 3])
            c += 3
        if self.has_colors:
            colors = np.ascontiguousarray(data[:, c:c + 3]).astype(np.uint8)
        return pts, gid, normals, colors


def is_copc(path: str | Path) -> bool:
    """Whether `path` is a COPC file: a LAS 1.4 / LAZ file whose first VLR is the COPC info
    (what laspy's `CopcReader` requires)."""
    path = Path(path)
    if path.suffix.lower() not in (".las", ".laz"):
        return False
    try:
        import laspy
        from laspy.copc import CopcInfoVlr

        with laspy.open(str(path)) as reader:
            vlrs = reader.header.vlrs
            return len(vlrs) > 0 and isinstance(vlrs[0], CopcInfoVlr)
    except Exception:  # noqa: BLE001 - unreadable here: the chunked reader reports it
        return False


def _node_key(key) -> tuple[int, int, int, int]:
    return int(key.level), int(key.x), int(key.y), int(key.z)


class CopcStore(BlockStore):
    """A COPC file read by region (laspy's `CopcReader`): nothing is copied into the scratch
    directory; a tile decodes only the octree nodes its loaded box overlaps, a statistics
    task those of one block. The blocks (`BlockStore`'s grid) are only counted, in one
    streamed pass. Same interface and the same rows as a `BlockStore` of the file's points.

    A point's global id is its position in the file (nodes in file order), so the same point
    has the same id in every tile that loads it, and the same id as when the file is streamed
    into a `BlockStore` as a plain LAZ: the two give the same mesh. laspy's public ``query``
    returns no such index, so the nodes are listed with laspy's `load_octree_for_query` and
    decoded with the reader's node decoder, in the order ``query`` uses (by file offset).
    """

    def __init__(self, path: str | Path, center, scale: float, lo: np.ndarray, hi: np.ndarray, n_points: int):
        from laspy import CopcReader
        from laspy.copc import load_octree_for_query

        super().__init__("", lo, hi, n_points, has_normals=False, has_colors=False)
        self.path = str(path)
        self.center = np.asarray(center, dtype=np.float64)
        self.scale = float(scale)
        with CopcReader.open(self.path) as reader:
            nodes = load_octree_for_query(reader.source, reader.copc_info, reader.root_page)
        nodes = sorted((n for n in nodes if n.point_count > 0), key=lambda n: n.offset)
        counts = np.array([n.point_count for n in nodes], dtype=np.int64)
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
        self.starts = {_node_key(n.key): int(s) for n, s in zip(nodes, starts)}
        self.reachable = int(counts.sum())  # the points a walk of the hierarchy reaches

    def count(self, pts: np.ndarray) -> None:
        """Count one streamed chunk of canonical points into their blocks (nothing written)."""
        ub, c = np.unique(self.block_of(pts), return_counts=True)
        for blk, n in zip(ub.tolist(), c.tolist()):
            self.files.setdefault(blk, [])
            self.counts[blk] = self.counts.get(blk, 0) + int(n)

    def _query(self, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Canonical points in [lo, hi] and their global ids, sorted by id."""
        from laspy import CopcReader
        from laspy.copc import Bounds, load_octree_for_query

        flo, fhi = lo * self.scale + self.center, hi * self.scale + self.center
        with CopcReader.open(self.path) as reader:
            # Nodes chosen with a pad of two coordinate steps: a writer that put a point in
            # the node of its unrounded position may store it half a step outside that cube.
            pad = 2.0 * np.asarray(reader.header.scales, dtype=np.float64)
            nodes = load_octree_for_query(reader.source, reader.copc_info, reader.root_page,
                                          query_bounds=Bounds(flo - pad, fhi + pad))
            nodes = sorted((n for n in nodes if n.point_count > 0), key=lambda n: n.offset)
            if not nodes:
                return np.empty((0, 3)), np.empty(0, dtype=np.int64)
            rec = reader._fetch_and_decompress_points_of_nodes(nodes)
        # One range of ids per node (a loop over the few nodes, not over points).
        first = [self.starts[_node_key(n.key)] for n in nodes]
        gid = np.concatenate([np.arange(f, f + n.point_count) for f, n in zip(first, nodes)])
        self.points_read += int(gid.size)
        xyz = np.stack([np.asarray(rec.x, dtype=np.float64), np.asarray(rec.y, dtype=np.float64),
                        np.asarray(rec.z, dtype=np.float64)], axis=1)
        pts = (xyz - self.center) / self.scale  # as `_store_file` maps a streamed chunk
        keep = np.all((pts >= lo) & (pts <= hi), axis=1)
        pts, gid = pts[keep], gid[keep]
        order = np.argsort(gid, kind="stable")
        return pts[order], gid[order]

    def read_blocks(self, blocks) -> np.ndarray:
        blocks = sorted(int(b) for b in blocks)
        if not blocks:
            return np.empty((0, 4))
        q = np.stack(np.unravel_index(np.asarray(blocks), tuple(int(d) for d in self.dims)), axis=1)
        pad = 1e-6 * self.side  # a point of the block rounded just past its box: `mine` decides
        lo = self.lo + q.min(axis=0) * self.side - pad
        hi = self.lo + (q.max(axis=0) + 1) * self.side + pad
        pts, gid = self._query(lo, hi)
        mine = np.isin(self.block_of(pts), blocks)
        return np.concatenate([pts[mine], gid[mine][:, None].astype(np.float64)], axis=1)

    def load(self, lo: np.ndarray, hi: np.ndarray):
        pts, gid = self._query(np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64))
        return np.ascontiguousarray(pts), gid, None, None


def iter_chunks(path: str | Path, chunk: int = CHUNK_POINTS) -> Iterator[PointCloud]:
    """The cloud in `path` as PointClouds of at most `chunk` points, never all in memory where
    the format allows: LAS/LAZ through laspy's chunk iterator, binary little-endian PLY whose
    vertex properties are all scalars through a memory map; any other file is read whole
    (`io.read_cloud`) and cut."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix in (".las", ".laz"):
        import laspy

        with laspy.open(str(path)) as reader:
            for pts in reader.chunk_iterator(chunk):
                xyz = np.stack([np.asarray(pts.x, dtype=np.float64), np.asarray(pts.y, dtype=np.float64),
                                np.asarray(pts.z, dtype=np.float64)], axis=1)
                yield PointCloud(xyz)
        return
    if suffix == ".ply":
        layout = _ply_layout(path)
        if layout is not None:
            dtype, body, count = layout
            names = dtype.names
            for s in range(0, count, chunk):
                # A map of this chunk only, dropped before the next: the pages of one map over
                # the whole file stay resident while it lives and count in the process's RSS
                # (the 30M-point PLY, 1.44 GB, raised the driver's peak from 0.5 to 1.9 GB).
                part = np.memmap(path, dtype=dtype, mode="r", offset=body + s * dtype.itemsize,
                                 shape=(min(chunk, count - s),))
                xyz = np.stack([part["x"], part["y"], part["z"]], axis=1).astype(np.float64)
                nrm = None
                if all(n in names for n in ("nx", "ny", "nz")):
                    nrm = np.stack([part["nx"], part["ny"], part["nz"]], axis=1).astype(np.float64)
                col = None
                if all(n in names for n in ("red", "green", "blue")):
                    col = np.stack([part["red"], part["green"], part["blue"]], axis=1).astype(np.uint8)
                del part
                yield PointCloud(xyz, nrm, col)
            return
    from .io import read_cloud

    cloud = read_cloud(path)
    for s in range(0, len(cloud), chunk):
        yield cloud.subset(np.arange(s, min(s + chunk, len(cloud))))


_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
              "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
              "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}


def _ply_layout(path: Path):
    """(structured dtype, byte offset, count) of a binary PLY's vertex element (the first
    element, scalar properties only), or None where the file is not such a PLY."""
    with open(path, "rb") as fh:
        head = fh.read(65536)
    end = head.find(b"end_header")
    if not head.startswith(b"ply") or end < 0:
        return None
    lines = head[:end].decode("ascii", "replace").splitlines()
    body = end + len("end_header")
    body += 2 if head[body:body + 2] == b"\r\n" else 1
    fmt, count, props, first = None, 0, [], None
    for line in lines:
        tok = line.split()
        if not tok:
            continue
        if tok[0] == "format":
            fmt = tok[1]
        elif tok[0] == "element":
            if first is not None:
                break
            first = tok[1]
            count = int(tok[2])
        elif tok[0] == "property" and first is not None:
            if tok[1] == "list" or tok[1] not in _PLY_TYPES:
                return None
            props.append((tok[2], "<" + _PLY_TYPES[tok[1]]))
    if fmt != "binary_little_endian" or first != "vertex" or not {"x", "y", "z"} <= {p[0] for p in props}:
        return None
    return np.dtype(props), body, count


# ------------------------------------------------------------------------------- tasks

def _block_stats(store: BlockStore, block: int, sample: int, k: int = 12, kg: int = 4):
    """A sample of one block's points: RMS plane residual of the 12-neighbourhood, the nearest,
    the 6th- and the `kg`-th nearest distance (what `bandwidth.noise_ratio`, the narrow band
    and the k-SIG graph take their medians of), only for points whose k-neighbourhood lies
    inside the block; and the sample's positions (the tiles' point balance, `_tile_boxes`)."""
    from scipy.spatial import cKDTree

    from .linalg3 import eig3_many

    data = store.read_blocks([block])
    pts = data[:, :3]
    step = max(1, pts.shape[0] // max(sample, 1))
    pick = pts[::step]
    if pts.shape[0] <= k:
        return np.empty(0), np.empty(0), np.empty(0), np.empty(0), pick, np.empty(0)
    d, nb_ = cKDTree(pts).query(pick, k=k + 1, workers=1)
    lo = store.lo + np.floor((pick - store.lo) / store.side) * store.side
    inner = np.min(np.minimum(pick - lo, lo + store.side - pick), axis=1) > d[:, k]
    nb_ = nb_[:, :13]  # the plane fit of `bandwidth.noise_ratio`: 12 neighbours and the point
    q = pts[nb_] - pts[nb_].mean(axis=1, keepdims=True)
    lam0 = eig3_many(np.einsum("nki,nkj->nij", q, q) / 13)[0][:, 0]
    return np.sqrt(np.maximum(lam0[inner], 0.0)), d[inner, 1], d[inner, 6], d[inner, kg], pick, d[inner, 8]


def _tile_paths(scratch: str, t: int) -> tuple[str, str, str]:
    return (os.path.join(scratch, f"tile{t}_orient.npz"), os.path.join(scratch, f"tile{t}_graph.npz"),
            os.path.join(scratch, f"tile{t}_mesh.npz"))


def _overlap_base(scratch: str, t: int) -> str:
    return os.path.join(scratch, f"tile{t}_overlap")


def _loaded_box(plan: TilePlan, t: int):
    lo, hi = plan.core_box(t)
    return lo - plan.halo, hi + plan.halo


def _orient_tile(store: BlockStore, plan: TilePlan, t: int, scratch: str) -> dict:
    """Step 2 for tile `t`: its points and halo oriented and saved; the normals near the
    tile's boundary (for `agree_signs`) returned."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    from .errors import TooFewPointsError
    from .surface import MIN_SURFACE_POINTS, orient_surface_points

    t0 = time.perf_counter()
    lo, hi = _loaded_box(plan, t)
    before = store.points_read
    pts, gid, normals, colors = store.load(lo, hi)
    read = store.points_read - before  # a COPC store: the points its nodes held
    core_lo, core_hi = plan.core_box(t)
    empty = {"tile": t, "points": 0, "labels": 0, "points_read": read}
    if pts.shape[0] < MIN_SURFACE_POINTS or not np.any(np.all((pts >= core_lo) & (pts < core_hi), axis=1)):
        return empty
    cloud = PointCloud(pts, normals, colors)
    if not plan.prefiltered:
        cloud, gid = _filter_tile(cloud, gid, plan.outlier_median)
        pts = cloud.points
    # A component that reaches the outer part of the halo may go on outside it: never small.
    edge = np.min(np.minimum(pts - lo, hi - pts), axis=1) < 0.5 * plan.halo
    try:
        op = orient_surface_points(cloud, plan.params, globals_=plan.globals_, keep=edge, box=(lo, hi))
    except TooFewPointsError:
        return empty
    gid = gid[op.kept]
    pts = op.cloud.points
    nrm = op.cloud.normals
    ncomp, labels = connected_components(op.graph, directed=False)
    path, gpath, _ = _tile_paths(scratch, t)
    arrays = {"points": pts, "gid": gid, "normals": nrm, "labels": labels,
              "stats_noise": np.array([op.stats["noise_ratio"], op.stats.get("planarity", np.nan)])}
    if op.cloud.colors is not None:
        arrays["colors"] = op.cloud.colors
    np.savez(path, **arrays)
    sp.save_npz(gpath, op.graph.tocsr())
    # The points whose normals the neighbouring tiles also computed: within half the halo of
    # the tile's boundary, on either side (each side has at least half a halo of context).
    w = 0.5 * plan.halo
    near = np.all((pts >= core_lo - w) & (pts <= core_hi + w), axis=1) & \
        ~np.all((pts > core_lo + w) & (pts < core_hi - w), axis=1)
    core = np.all((pts >= core_lo) & (pts < core_hi), axis=1)
    # Saved, sorted by global id, for the driver to read a range of ids at a time
    # (`agree_signs`): returned, they were all in the driver at once (a closed 10M-point scan:
    # 190 MB held and 620 MB more while they were matched, its peak).
    near = np.flatnonzero(near)
    near = near[np.argsort(gid[near], kind="stable")]
    base = _overlap_base(scratch, t)
    np.save(base + "_gid.npy", gid[near].astype(np.int64))
    np.save(base + "_label.npy", labels[near].astype(np.int64))
    np.save(base + "_normal.npy", nrm[near].astype(np.float32))
    return {"tile": t, "points": int(core.sum()), "labels": int(ncomp), "points_read": read,
            "core_per_label": np.bincount(labels[core], minlength=ncomp), "overlap": base,
            "seconds": time.perf_counter() - t0, "peak_mb": _peak_mb()}


def _filter_tile(cloud: PointCloud, gid: np.ndarray, global_median: float | None = None):
    """Duplicates merged and isolated outliers dropped over a tile's points and halo (a
    streamed file is never preprocessed as a whole)."""
    from .preprocess import local_outliers, spatial_order

    pts = cloud.points
    _, first = np.unique(pts, axis=0, return_index=True)
    first = np.sort(first)
    if first.size > 50:
        order = spatial_order(pts[first])
        out = np.zeros(first.size, dtype=bool)
        out[order] = local_outliers(pts[first][order], global_median=global_median)
        first = first[~out]
    return cloud.subset(first), gid[first]


def _mesh_tile(plan: TilePlan, t: int, scratch: str, flips: np.ndarray) -> dict:
    """Step 4 for tile `t`: fit over its oriented points (signs from `agree_signs`), mesh its
    own bricks, drop the faces on jumps of the field; saved to the scratch directory."""
    import scipy.sparse as sp

    from .bandwidth import MAX_SUPPORT_RATIO
    from .knn import OWN_KNN_PREFETCH, PointTree, forget_own_knn
    from .assemble import seam_mask, tile_summary
    from .meshclean import discontinuous_faces
    from .polygonize import _unit_gradient, mesh_bricks, weld_keyed
    from .surface import OrientedPoints, fit_oriented

    t0 = time.perf_counter()
    path, gpath, mpath = _tile_paths(scratch, t)
    with np.load(path) as z:
        pts, nrm, labels = z["points"], z["normals"], z["labels"]
        colors = z["colors"] if "colors" in z else None
        noise, planarity = z["stats_noise"]
    graph = sp.load_npz(gpath).tocsr()
    nrm = nrm * flips[labels][:, None]
    cloud = PointCloud(pts, nrm, colors)
    op = OrientedPoints(cloud, graph, PointTree(pts, prefetch=OWN_KNN_PREFETCH), {"noise_ratio": float(noise), "planarity": float(planarity)},
                        np.arange(pts.shape[0]))
    field = fit_oriented(op, plan.params, globals_=plan.globals_, box=_loaded_box(plan, t))
    # The whole cloud's figures, never the tile's own medians: every tile draws the same band.
    band = field.narrow_band(plan.resolution, voxel=plan.spacing, support_median=plan.support_radius,
                             gap_median=plan.gap_median,
                             cap=MAX_SUPPORT_RATIO * plan.support_radius * field.domain_factor)
    field = field.for_grid(plan.spacing)  # as the one-piece path: 2 voxels along each point's normal
    forget_own_knn(field.tree)  # the band is drawn: the table has served, before the meshing's peak
    parts, info = mesh_bricks(field, plan.origin, plan.spacing, plan.cells, brick=plan.brick, band=band,
                              cell_box=plan.boxes[t], workers=plan.threads)
    out = {"tile": t, "faces": 0, "seconds_fit_mesh": 0.0, "nodes_evaluated": info["nodes_evaluated"],
           "field_points": int(field.points.shape[0]), "halo_short": _halo_short(field, plan, t),
           "support_median": float(np.median(field.h * field.support)),
           "stats": {k: v for k, v in field.stats.items() if isinstance(v, (int, float))}}
    if parts:
        keys, iv, faces = weld_keyed(parts)
        v = plan.origin + iv * plan.spacing
        n = _unit_gradient(field, v)
        bad = discontinuous_faces(v, n, faces, field, grid_spacing=plan.spacing, point_spacing=plan.point_spacing)
        out["faces_dropped_discontinuous"] = int(bad.sum())
        faces = faces[~bad]
        cols = [v, n]
        if colors is not None:
            _, nn = field.tree.query(v, k=1, workers=plan.threads)
            cols.append(field.cloud.colors[nn].astype(np.float64))
        # The assembly's step 1 (`assemble`): components and seam vertices, here in the task.
        labels, summary = tile_summary(keys, faces, seam_mask(keys, plan.boxes[t], plan.cells + 1))
        np.savez(mpath, keys=keys, data=np.concatenate(cols, axis=1), faces=faces, labels=labels,
                 seam_index=summary["seam_index"])
        out["faces"] = int(faces.shape[0])
        out["assembly"] = summary
    out["seconds_fit_mesh"] = time.perf_counter() - t0
    out["peak_mb"] = _peak_mb()
    return out


def _peak_mb() -> float:
    """The worker process's peak resident memory so far, in MB (Linux: ru_maxrss in KiB): which
    step of which tile sets a worker's peak (``stats["worker_peak_mb"]``)."""
    try:
        import resource
    except ImportError:  # not on Windows
        return 0.0
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _halo_short(field, plan: TilePlan, t: int) -> int:
    """Points that can be a node's nearest point in tile `t` but whose neighbour list reaches
    farther than the edge of the tile's halo: where the tile might see less than the whole
    cloud would (0 means every node of the tile saw the whole cloud's neighbourhoods)."""
    lo, hi = plan.core_box(t)
    pts = field.points
    reach = np.maximum(field.reach, field.grid_floor)
    gap = np.max(np.maximum(lo - pts, pts - hi), axis=1)  # > 0 outside the core box
    deciding = gap <= reach
    edge = np.min(np.minimum(pts - (lo - plan.halo), (hi + plan.halo) - pts), axis=1)
    return int(np.count_nonzero(deciding & (field.list_radius >= edge)))


# ------------------------------------------------------------------------------- signs

def _overlap_arrays(r: dict):
    """(gid, label, normal) of a tile's overlap points, sorted by gid: in the result, or
    memory-mapped from the files its task saved (`_orient_tile`)."""
    if "overlap" in r:
        return tuple(np.load(r["overlap"] + f"_{k}.npy", mmap_mode="r") for k in ("gid", "label", "normal"))
    g = np.asarray(r["overlap_gid"])
    order = np.argsort(g, kind="stable")
    return g[order], np.asarray(r["overlap_label"])[order], np.asarray(r["overlap_normal"])[order]


def agree_signs(results: list[dict], id_ranges: int = AGREE_RANGES) -> dict[int, np.ndarray]:
    """One sign per graph component of every tile: +1 keeps its normals, -1 flips them.

    Two (tile, component) nodes that hold the same point vote n_a . n_b there; the signs
    follow a maximum spanning tree of |votes| (the strongest agreements decide, as in the
    per-point orientation); then every connected group of nodes takes the outward side
    that most of its core points were given by their own tile's outward rule.

    The copies of one point are matched within `id_ranges` ranges of global ids, one at a
    time: each tile's overlap points are sorted by id, so a range is a slice of each, and
    only one range's copies and the summed vote of each pair of nodes are in memory.
    """
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components, minimum_spanning_tree

    offsets, weight = {}, []
    m = 0
    for r in results:
        if r["labels"]:
            offsets[r["tile"]] = m
            m += r["labels"]
            weight.append(r["core_per_label"])
    if m == 0:
        return {}
    weight = np.concatenate(weight).astype(np.float64)
    live = [r for r in results if r["labels"]]
    top = 0
    for r in live:
        g = _overlap_arrays(r)[0]
        top = max(top, int(g[-1]) + 1 if g.shape[0] else 0)
        del g
    bounds = np.unique(np.linspace(0, top, max(1, int(id_ranges)) + 1).astype(np.int64))
    keys, sums = [], []
    for lo_id, hi_id in zip(bounds[:-1], bounds[1:]):  # a loop over a few id ranges
        gids, nodes, nrm = [], [], []
        for r in live:  # the maps are opened per range: the pages read are let go after it
            g, lab, n = _overlap_arrays(r)
            i, j = np.searchsorted(g, [lo_id, hi_id])
            gids.append(np.array(g[i:j]))
            nodes.append(np.array(lab[i:j]) + offsets[r["tile"]])
            nrm.append(np.array(n[i:j], dtype=np.float64))
            del g, lab, n
        gids, nodes, nrm = np.concatenate(gids), np.concatenate(nodes), np.concatenate(nrm)
        order = np.lexsort((nodes, gids))
        gids, nodes, nrm = gids[order], nodes[order], nrm[order]
        same = np.flatnonzero((gids[1:] == gids[:-1]) & (nodes[1:] != nodes[:-1]))  # chains of copies of a point
        a, b = nodes[same], nodes[same + 1]
        vote = np.einsum("ij,ij->i", nrm[same], nrm[same + 1])
        key, inv = np.unique(np.minimum(a, b) * m + np.maximum(a, b), return_inverse=True)
        keys.append(key)
        sums.append(np.bincount(inv.reshape(-1), weights=vote, minlength=key.size))
        del gids, nodes, nrm, order, same, a, b, vote
    key = np.concatenate(keys)
    vote = np.concatenate(sums)
    sign = np.ones(m)
    if key.size:
        lo_, hi_ = key // m, key % m
        votes = sp.coo_matrix((vote, (lo_, hi_)), shape=(m, m)).tocsr()
        votes.sum_duplicates()
        strength = votes.copy()
        strength.data = -(np.abs(strength.data) + 1e-12)  # the MST of -|vote| is the maximum one
        tree = minimum_spanning_tree(strength).tocoo()
        agree = np.asarray(votes[tree.row, tree.col]).ravel() >= 0
        # Signs along the tree without walking it: node v has copies v (kept) and v + m
        # (flipped); an agreeing edge joins kept-kept and flipped-flipped, a disagreeing one
        # kept-flipped. A node's sign is whether its kept copy lies with its root's kept copy.
        r, c = tree.row, tree.col
        rows = np.concatenate([r, r + m])
        cols = np.concatenate([np.where(agree, c, c + m), np.where(agree, c + m, c)])
        doubled = sp.coo_matrix((np.ones(rows.size), (rows, cols)), shape=(2 * m, 2 * m))
        _, lab2 = connected_components(doubled, directed=False)
        _, group = connected_components(tree, directed=False)
        root = np.full(group.max() + 1, m)
        np.minimum.at(root, group, np.arange(m))  # the first node of each group
        sign = np.where(lab2[:m] == lab2[root[group]], 1.0, -1.0)
        # Each group: the outward side most of its core points were given by their own tile.
        side = np.bincount(group, weights=sign * weight)
        sign *= np.where(side[group] < 0, -1.0, 1.0)
    out = {}
    for r in results:
        if r["labels"]:
            o = offsets[r["tile"]]
            out[r["tile"]] = sign[o:o + r["labels"]]
    return out


# ------------------------------------------------------------------------------- the driver

@dataclass
class _Run:
    progress: Progress
    timings: dict = dc_field(default_factory=dict)
    stats: dict = dc_field(default_factory=dict)
    notes: list = dc_field(default_factory=list)  # the result's warnings


def local_cluster(workers: int | None = None):
    """A Dask LocalCluster of single-threaded worker processes, one per core by default
    (numba's own threads limited to one per worker, so that workers do not fight for cores)."""
    from dask.distributed import LocalCluster

    n = workers or os.cpu_count() or 1
    saved = {k: os.environ.get(k) for k in ("NUMBA_NUM_THREADS", "OMP_NUM_THREADS")}
    os.environ["NUMBA_NUM_THREADS"] = os.environ["OMP_NUM_THREADS"] = "1"
    try:  # the worker processes take the environment they are started with
        return LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=":0",
                            silence_logs=40)
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _client(client, scheduler: str | None, workers: int | None):
    """(client, things to close): the client given, one to `scheduler`, or a LocalCluster's."""
    from dask.distributed import Client

    if client is not None:
        return client, []
    scheduler = scheduler or os.environ.get("RECON_DASK_SCHEDULER") or None
    if scheduler:
        c = Client(scheduler, timeout="30s")
        return c, [c]
    cluster = local_cluster(workers)
    c = Client(cluster)
    return c, [c, cluster]


def reconstruct_tiled(cloud: PointCloud | None, params: ReconstructionParams | dict | None = None, /, *,
                      tiles="auto", client=None, scheduler: str | None = None, dask_workers: int | None = None,
                      scratch: str | None = None, progress: Progress | None = None, path: str | None = None,
                      out_path: str | os.PathLike | None = None, precision: str = "float32", **overrides):
    """Reconstruct `cloud` (or the file at `path`) in tiles on Dask distributed.

    Same parameters and result as `pipeline.reconstruct` (``field`` is None: there is one
    field per tile). `tiles`: an int, or "auto" (TILE_POINTS per tile). `client`: a
    ``dask.distributed.Client``; else `scheduler` (an address, or RECON_DASK_SCHEDULER),
    else a `local_cluster` of `dask_workers` processes started and stopped here.
    `scratch`: a directory every worker can read and write (default a temporary one; with a
    remote cluster it must be shared). `out_path`: the mesh is also written there (any format
    `io.write_mesh` knows; `precision` for a PLY); a PLY is streamed tile by tile
    (`assemble.stream_ply`, unless `target_faces` simplifies the mesh) and the result's
    ``mesh_data`` is then None: ``mesh`` reads the file back. See the module docstring for
    the steps.
    """
    from .pipeline import Reconstruction

    params = ReconstructionParams.coerce(params, **overrides)
    report = progress or (lambda stage, fraction: None)
    run = _Run(report)
    t_all = time.perf_counter()
    own_scratch = scratch is None
    if own_scratch:
        base = os.environ.get("RECON_SCRATCH") or None
        if base:
            os.makedirs(base, exist_ok=True)
        scratch = tempfile.mkdtemp(prefix="recon-tiles-", dir=base)
    os.makedirs(scratch, exist_ok=True)
    dask_client, closers = _client(client, scheduler, dask_workers)
    try:
        report("preprocess", 0.0)
        t0 = time.perf_counter()
        if cloud is not None:
            store, plan = _store_cloud(cloud, params, tiles, scratch, run)
        else:
            store, plan = _store_file(path, params, tiles, scratch, run, dask_client)
        run.timings["preprocess"] = time.perf_counter() - t0
        mesh, meta = _run_tiles(dask_client, store, plan, scratch, run, out_path=out_path, precision=precision)
    finally:
        for c in closers:
            try:
                c.close()
            except Exception:  # noqa: BLE001 - closing a cluster that is already gone
                pass
        if own_scratch:
            shutil.rmtree(scratch, ignore_errors=True)
    run.timings["total"] = time.perf_counter() - t_all
    report("assemble", 1.0)
    rec = Reconstruction(mesh, run.stats, run.timings, None, None, params, run.notes)
    if mesh is None:  # streamed into out_path
        rec.mesh_path = str(out_path)
        rec.mesh_metadata = meta
    return rec


def _plan(params: ReconstructionParams, tiles, n_points: int, lo: np.ndarray, hi: np.ndarray, *,
          noise: float, spacing: float, gap: float, kth: float, center, scale, prefiltered: bool,
          resolution_spacing: float | None = None, sample: np.ndarray | None = None):
    from . import bandwidth
    from .pipeline import MIN_AUTO_RESOLUTION, expected_support_radius, mesh_bounds
    from .polygonize import grid_geometry
    from .surface import SurfaceGlobals

    factor = bandwidth.should_decimate(noise, n_points, params) if params.auto_bandwidth else 1.0
    # The fields are built on the means when the cloud is decimated: their spacing.
    eff = resolution_spacing if resolution_spacing is not None else spacing * math.sqrt(factor)
    extent = float((hi - lo).max())
    n_tiles = resolve_tiles(tiles, n_points) or 1
    # The cap grows with the cloud past the one-piece size: x sqrt(points / TILE_AUTO_POINTS)
    # (a sheet-like cloud, a terrain or a building, has that many times the samples along a
    # side). It depends on the cloud only, never on the number of tiles: 1 and 8 tiles of
    # one cloud mesh the same grid.
    cap = params.max_resolution * max(1, int(math.sqrt(n_points / TILE_AUTO_POINTS)))
    if params.resolution == "auto":
        res = int(np.clip(np.ceil(extent / eff), MIN_AUTO_RESOLUTION, cap)) if eff > 0 else MIN_AUTO_RESOLUTION
    else:
        res = int(params.resolution)
    radius = expected_support_radius(eff, noise, params)
    halo = HALO_SUPPORTS * radius
    if params.graph == "delaunay":  # an edge is decided within 2 * WITNESS_FACTOR * s of its ends
        from .graphs import WITNESS_FACTOR

        halo += 2.0 * WITNESS_FACTOR * kth
    origin, cell, cells = grid_geometry(None, res, mesh_bounds(lo, hi, res, radius))
    brick = 32 if res >= 256 else 16
    # Tiles of near-equal point counts (`sample`: canonical positions, density-proportional).
    boxes = _tile_boxes(cells, brick, n_tiles, None if sample is None else (sample - origin) / cell)
    g = SurfaceGlobals(noise_ratio=float(noise), n_points=int(n_points), spacing=float(spacing),
                       origin=tuple(float(x) for x in lo), support_median=radius if params.auto_bandwidth else None,
                       graph_cell=2.0 * kth if kth > 0 else None)
    return TilePlan(center=np.asarray(center, dtype=np.float64), scale=float(scale), origin=origin, spacing=cell,
                    cells=cells, resolution=res, brick=brick, boxes=boxes, halo=halo, globals_=g,
                    point_spacing=eff, support_radius=radius, gap_median=gap * math.sqrt(factor), params=params,
                    prefiltered=prefiltered)


def _store_cloud(cloud: PointCloud, params, tiles, scratch: str, run: _Run):
    """Step 0-1 for a cloud in memory: preprocessed as a whole, measured as a whole, stored."""
    from . import bandwidth
    from .meshclean import median_spacing
    from .pipeline import RESOLUTION_SAMPLE
    from .preprocess import preprocess

    canon = preprocess(cloud, outlier_filter=params.outlier_filter)
    pts = canon.cloud.points
    run.stats.update(points_in=len(cloud), points_after_preprocess=int(pts.shape[0]))
    from scipy.spatial import cKDTree

    tree = cKDTree(pts)
    noise = bandwidth.noise_ratio(pts, tree=tree)
    # The same sample as the one-piece path's `auto_resolution`, its slope test's spacing and
    # the decimation's (`decimate.average_cells`).
    spacing = median_spacing(pts, tree, sample=RESOLUTION_SAMPLE)
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    factor = bandwidth.should_decimate(noise, pts.shape[0], params) if params.auto_bandwidth else 1.0
    step = max(1, pts.shape[0] // RESOLUTION_SAMPLE)
    kg = params.graph_k
    dq, _ = tree.query(pts[::step], k=max(7, kg + 1), workers=-1)
    plan = _plan(params, tiles, pts.shape[0], lo, hi, noise=noise, spacing=spacing, gap=float(np.median(dq[:, 6])),
                 kth=float(np.median(dq[:, kg])), center=canon.center, scale=canon.scale, prefiltered=True,
                 resolution_spacing=None if factor > 1.0 else spacing, sample=pts[::step])
    if factor <= 1.0:
        plan.point_spacing = median_spacing(pts, tree)
    store = BlockStore(scratch, lo, hi, pts.shape[0], has_normals=canon.cloud.normals is not None,
                       has_colors=canon.cloud.colors is not None)
    store.add(pts, np.arange(pts.shape[0]), canon.cloud.normals, canon.cloud.colors)
    return store, plan


def _store_file(path, params, tiles, scratch: str, run: _Run, client):
    """Step 0-1 for a file: two streaming passes (box, then blocks), statistics per block."""
    n = 0
    lo = np.full(3, np.inf)
    hi = np.full(3, -np.inf)
    has_n = has_c = None
    for ch in iter_chunks(path):
        p = ch.points
        finite = np.isfinite(p).all(axis=1)
        p = p[finite]
        if p.size:
            lo, hi = np.minimum(lo, p.min(axis=0)), np.maximum(hi, p.max(axis=0))
        n += int(finite.sum())
        has_n = ch.normals is not None if has_n is None else has_n
        has_c = ch.colors is not None if has_c is None else has_c
    from .errors import TooFewPointsError

    if n < 10:
        raise TooFewPointsError(f"a reconstruction needs at least 10 points, got {n}")
    center = 0.5 * (lo + hi)
    scale = float((hi - lo).max())
    if not scale > 0:
        from .errors import DegenerateCloudError

        raise DegenerateCloudError("the points span no surface: all one point")
    clo, chi = (lo - center) / scale, (hi - center) / scale
    copc = is_copc(path)
    if copc:  # read by region by the tasks: only counted here
        store = CopcStore(path, center, scale, clo, chi, n)
        if store.reachable != n:  # a hierarchy that misses points: streamed as a plain LAZ
            run.notes.append(f"COPC hierarchy reaches {store.reachable} of the file's {n} points: "
                             "read as a plain LAZ instead of by region")
            copc = False
    if not copc:
        store = BlockStore(scratch, clo, chi, n, has_normals=bool(has_n), has_colors=bool(has_c))
    start = 0
    for ch in iter_chunks(path):
        p = ch.points
        finite = np.isfinite(p).all(axis=1)
        if copc:
            store.count((p[finite] - center) / scale)
            continue
        gid = start + np.arange(int(finite.sum()))
        start += gid.size
        nrm = ch.normals[finite] if has_n and ch.normals is not None else (np.zeros((gid.size, 3)) if has_n else None)
        col = ch.colors[finite] if has_c and ch.colors is not None else (np.zeros((gid.size, 3), np.uint8)
                                                                          if has_c else None)
        store.add((p[finite] - center) / scale, gid, nrm, col)
    run.stats.update(points_in=n, points_after_preprocess=n)
    blocks = sorted(store.files)
    per = {b: max(20, int(STATS_SAMPLE * store.counts[b] / n)) for b in blocks}
    kg = params.graph_k
    futures = client.map(_block_stats, [store] * len(blocks), blocks, [per[b] for b in blocks],
                         [max(12, kg)] * len(blocks), [kg] * len(blocks), pure=False, retries=RETRIES)
    res = client.gather(futures)
    sigma = np.concatenate([r[0] for r in res])
    d1 = np.concatenate([r[1] for r in res])
    d6 = np.concatenate([r[2] for r in res])
    dk = np.concatenate([r[3] for r in res])
    positions = np.concatenate([r[4] for r in res])
    d8 = np.concatenate([r[5] for r in res])
    spacing = float(np.median(d1)) if d1.size else 0.0
    noise = float(np.median(sigma)) / spacing if spacing > 0 else 0.0
    plan = _plan(params, tiles, n, clo, chi, noise=noise, spacing=spacing, gap=float(np.median(d6)) if d6.size else
                 spacing, kth=float(np.median(dk)) if dk.size else 0.0, center=center, scale=scale,
                 prefiltered=False, sample=positions)
    # The tiles' outlier filter measures every tile against the whole cloud (`local_outliers`).
    plan.outlier_median = float(np.median(d8)) if d8.size else None
    return store, plan


def _run_tiles(client, store: BlockStore, plan: TilePlan, scratch: str, run: _Run, *, out_path=None,
               precision: str = "float32"):
    """Steps 2-5 on the client; the mesh in the input's units (a `MeshData`), or None when it
    was streamed into the binary PLY `out_path` (`assemble.stream_ply`)."""
    from dask.distributed import as_completed

    from .assemble import AssemblyPlan, assemble, stream_ply
    from .errors import EmptySurfaceError
    from .meshclean import simplify

    T = plan.boxes.shape[0]
    run.stats.update(tiles=int(T), resolution=int(plan.resolution), tile_halo=float(plan.halo * plan.scale),
                     noise_ratio=float(plan.globals_.noise_ratio), tile_boxes=plan.boxes.tolist())
    t0 = time.perf_counter()
    run.progress("orient tiles", 0.0)
    futs = client.map(_orient_tile, [store] * T, [plan] * T, range(T), [scratch] * T, pure=False, retries=RETRIES)
    oriented = {}
    for i, f in enumerate(as_completed(futs), 1):
        r = f.result()
        oriented[r["tile"]] = r
        run.progress("orient tiles", i / T)
    results = [oriented[t] for t in range(T)]
    flips = agree_signs(results)
    live = [t for t in range(T) if results[t]["labels"]]
    run.timings["orient tiles"] = time.perf_counter() - t0
    run.stats["tiles_with_points"] = len(live)
    run.stats["tile_components"] = int(sum(results[t]["labels"] for t in live))
    run.stats["tile_components_flipped"] = int(sum(int(np.sum(flips[t] < 0)) for t in live))
    if isinstance(store, CopcStore):  # read by region: what the tiles decoded, halos included
        run.stats["copc_points_read"] = int(sum(r.get("points_read", 0) for r in results))

    t0 = time.perf_counter()
    run.progress("mesh tiles", 0.0)
    futs = client.map(_mesh_tile, [plan] * len(live), live, [scratch] * len(live), [flips[t] for t in live],
                      pure=False, retries=RETRIES)
    meshed = {}
    for i, f in enumerate(as_completed(futs), 1):
        r = f.result()
        meshed[r["tile"]] = r
        run.progress("mesh tiles", i / max(1, len(live)))
    run.timings["mesh tiles"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    run.progress("assemble", 0.0)
    have = [t for t in live if meshed[t]["faces"]]  # tile order: the same mesh whatever order they finished in
    run.stats["faces_dropped_discontinuous"] = int(sum(meshed[t].get("faces_dropped_discontinuous", 0)
                                                       for t in live))
    run.stats["tile_halo_short"] = int(sum(meshed[t]["halo_short"] for t in live))
    run.stats["points_used"] = int(sum(meshed[t]["field_points"] for t in live))
    run.stats["support_radius_expected"] = float(plan.support_radius * plan.scale)
    run.stats["support_radius_median"] = float(np.median([meshed[t]["support_median"] for t in live]) * plan.scale)
    # Peaks of the worker processes after each step (cumulative per process, not per task).
    run.stats["worker_peak_mb"] = {"orient": float(max((results[t].get("peak_mb", 0.0) for t in live), default=0.0)),
                                   "mesh": float(max((meshed[t].get("peak_mb", 0.0) for t in live), default=0.0))}
    run.stats["tile_seconds_max"] = float(max((meshed[t]["seconds_fit_mesh"] + results[t]["seconds"]
                                               for t in live), default=0.0))
    if not have:
        raise EmptySurfaceError("the MLS surface has no zero crossing on the grid; "
                                "try a larger bandwidth or a finer resolution")
    params = plan.params
    aplan = AssemblyPlan.build([meshed[t]["assembly"] for t in have], params.min_fragment)
    if aplan.n_faces == 0:
        raise EmptySurfaceError("no consistent surface: every meshed cell lies on a jump of the field")
    paths = [_tile_paths(scratch, t)[2] for t in have]
    meta = {"grid": {"origin": plan.origin * plan.scale + plan.center, "spacing": plan.spacing * plan.scale,
                     "shape": tuple(int(c) + 1 for c in plan.cells)}}
    simplified = params.target_faces is not None and aplan.n_faces > params.target_faces
    if out_path is not None and not simplified:
        watertight = stream_ply(paths, aplan, out_path, scale=plan.scale, center=plan.center, precision=precision)
        out, nv, nf = None, aplan.n_vertices, aplan.n_faces
    else:
        mesh, watertight = assemble(paths, aplan)
        if simplified:
            run.stats["triangles_before_simplification"] = int(len(mesh.faces))
            m = simplify(mesh.to_trimesh(), params.target_faces)
            colors = m.visual.vertex_colors if mesh.vertex_colors is not None else None
            mesh = MeshData(np.asarray(m.vertices), np.asarray(m.faces), np.asarray(m.vertex_normals), colors)
            from .meshclean import is_watertight

            watertight = is_watertight(mesh.faces, len(mesh.vertices))
        out = MeshData(mesh.vertices * plan.scale + plan.center, mesh.faces, mesh.vertex_normals, mesh.vertex_colors,
                       meta)
        nv, nf = len(out.vertices), len(out.faces)
        if out_path is not None:
            from .io import write_mesh

            write_mesh(out, str(out_path), precision=precision)
    run.timings["assemble"] = time.perf_counter() - t0
    run.stats.update(vertices=int(nv), triangles=int(nf), watertight=bool(watertight))
    return out, meta


def reconstruct_file(path: str | Path, out_path: str | Path | None = None,
                     params: ReconstructionParams | dict | None = None, /, *, tiles="auto", precision: str = "float32",
                     **kwargs):
    """Reconstruct the cloud in the file `path` without reading it into one array (it is
    streamed into the tile store, `iter_chunks`) and write the mesh to `out_path` (any
    format `io.write_mesh` knows) if given: a PLY is streamed there tile by tile, never
    assembled in this process (``mesh_data`` is then None; ``mesh`` reads the file).
    Returns the `Reconstruction`; keywords as in `reconstruct_tiled`."""
    n_tiles = tiles
    if tiles == "auto":
        from .io import declared_points

        declared = declared_points(str(path))
        n_tiles = resolve_tiles("auto", declared if declared is not None else TILE_AUTO_POINTS + 1) or 1
    ply = out_path is not None and Path(out_path).suffix.lower() == ".ply"
    rec = reconstruct_tiled(None, params, tiles=n_tiles, path=str(path), out_path=out_path if ply else None,
                            precision=precision, **kwargs)
    if out_path is not None and not ply:
        from .io import write_mesh

        write_mesh(rec.mesh_data, str(out_path))
    return rec
