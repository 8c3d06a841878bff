"""Tiled reconstruction on Dask distributed (`reconstruction.tiles`, issue 9).

The tiled mesh must be the one-piece mesh: the same grid, every cell meshed by one tile, seam
vertices welded by their grid key. These tests compare the two on the sample clouds and a
200k-point closed scan, check the orientation agreement between tiles, a worker killed in the
middle of a run, the streamed file input, and the real `dask scheduler` / `dask worker`
topology.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from reconstruction.io import mesh_bytes, read_cloud, write_cloud
from reconstruction.pipeline import reconstruct
from reconstruction.tiles import BlockStore, agree_signs, iter_chunks, reconstruct_file, reconstruct_tiled

pytestmark = pytest.mark.slow

SAMPLES = Path(__file__).resolve().parent.parent / "sample_clouds"
VENV_BIN = Path(sys.executable).parent


@pytest.fixture(scope="module")
def dask_client():
    from dask.distributed import Client

    from reconstruction.tiles import local_cluster

    cluster = local_cluster(2)
    client = Client(cluster)
    yield client
    client.close()
    cluster.close()


def _seam_distance(v: np.ndarray, mesh_grid: dict, boxes_cells: np.ndarray) -> np.ndarray:
    """Distance (in cells) of each vertex to the nearest tile boundary plane."""
    origin, spacing = np.asarray(mesh_grid["origin"]), float(mesh_grid["spacing"])
    u = (v - origin) / spacing
    d = np.full(len(v), np.inf)
    for a in range(3):
        for plane in np.unique(boxes_cells[:, :, a]):
            d = np.minimum(d, np.abs(u[:, a] - plane))
    return d


def _compare(one, tiled):
    """Hausdorff distance between the two meshes' vertex sets in cells, and the share of the
    tiled mesh's vertices that are the one-piece vertices to float precision."""
    cell = float(one.mesh.metadata["grid"]["spacing"])
    a, b = np.asarray(one.mesh.vertices), np.asarray(tiled.mesh.vertices)
    d_ab, _ = cKDTree(a).query(b)
    d_ba, _ = cKDTree(b).query(a)
    return max(d_ab.max(), d_ba.max()) / cell, d_ab / cell


def _components(mesh) -> int:
    return len(mesh.split(only_watertight=False))


@pytest.mark.parametrize("name", ["sphere_noisy", "close_spheres", "thin_plate"])
def test_tiled_mesh_equals_the_one_piece_mesh(name, dask_client):
    """8 tiles against one tile holding the whole cloud (the same grid, the same builder): the
    same mesh. Against the default one-piece path (whose grid box follows the fit's largest
    support, `pipeline.mesh_bounds`): the same surface on a slightly different grid."""
    from reconstruction.metrics import chamfer_distance

    cloud = read_cloud(SAMPLES / f"{name}.ply")
    one = reconstruct(cloud, tiles=1, client=dask_client)
    tiled = reconstruct(cloud, tiles=8, client=dask_client)
    assert tiled.stats["tiles"] >= 8
    assert tiled.stats["tiles_with_points"] >= 4  # the cloud really is cut
    assert tiled.stats["tile_halo_short"] == 0
    assert _components(tiled.mesh) == _components(one.mesh)
    assert tiled.stats["watertight"] == one.stats["watertight"]
    hausdorff, d = _compare(one, tiled)
    assert hausdorff < 0.1, f"{name}: Hausdorff {hausdorff:.3f} cells"
    # Away from the seams (two cells), every vertex is the one-piece vertex.
    plan_boxes = tiled.stats["tile_boxes"]
    far = _seam_distance(np.asarray(tiled.mesh.vertices), tiled.mesh.metadata["grid"], np.asarray(plan_boxes)) > 2
    assert far.mean() > 0.5
    assert np.all(d[far] < 1e-9)
    default = reconstruct(cloud)
    # Measured: 0.025 (sphere_noisy), 0.007 (close_spheres, thin_plate) of a cell.
    assert chamfer_distance(tiled.mesh, default.mesh, n_samples=50_000).mean < 0.05 * tiled.mesh.metadata["grid"][
        "spacing"]


def test_a_pruned_delaunay_graph_tiles_like_one_piece(dask_client):
    """graph="delaunay" in 8 tiles: the one-piece vertices away from the seams. Before the
    witness rule (`graphs.pruned_delaunay_graph`) whether two points were joined could depend
    on points arbitrarily far away, past any halo: on this noise-free plate 7287 vertices far
    from the seams differed, by up to 2.4 cells."""
    cloud = read_cloud(SAMPLES / "thin_plate.ply")
    one = reconstruct(cloud, tiles=1, client=dask_client, graph="delaunay")
    tiled = reconstruct(cloud, tiles=8, client=dask_client, graph="delaunay")
    assert tiled.stats["tiles_with_points"] >= 4 and tiled.stats["tile_halo_short"] == 0
    _assert_one_piece_away_from_seams(one, tiled)


def _assert_one_piece_away_from_seams(one, tiled):
    """The same components, Hausdorff < 0.1 cell, and every vertex two cells or more from a
    seam the one-piece vertex to float precision (over half of them)."""
    assert _components(tiled.mesh) == _components(one.mesh)
    hausdorff, d = _compare(one, tiled)
    assert hausdorff < 0.1
    far = _seam_distance(np.asarray(tiled.mesh.vertices), tiled.mesh.metadata["grid"],
                         np.asarray(tiled.stats["tile_boxes"])) > 2
    assert far.mean() > 0.5
    assert np.all(d[far] < 1e-9)


def test_a_200k_point_closed_scan_tiled_equals_one_piece(dask_client):
    from reconstruction.fields.csg import Union
    from reconstruction.fields.quadrics import sphere
    from reconstruction.fields.torus import Torus
    from reconstruction.scanner import sample_surface

    shape = Union(sphere(1.0), Torus(1.3, 0.35))
    cloud = sample_surface(shape, 200_000, noise=0.002, rng=3)
    one = reconstruct(cloud, tiles=1, client=dask_client)
    tiled = reconstruct(cloud, tiles=8, client=dask_client)
    assert tiled.stats["watertight"] == one.stats["watertight"]  # the union's crease may open both
    # Away from the seams, the one-piece vertices. Before the graph's box margin
    # (`graphs.box_margin`), 830 of 874k vertices differed by up to 1.4 cells: the points at
    # the edge of a tile's halo took a k-th neighbour distance of 26 median radii and joined
    # points deep inside the tile; now none differs.
    _assert_one_piece_away_from_seams(one, tiled)


def test_agree_signs_flips_the_tile_that_oriented_the_other_way():
    rng = np.random.default_rng(0)
    n = rng.normal(size=(50, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    gid = np.arange(50)

    def result(tile, normals, core):
        return {"tile": tile, "labels": 1, "points": core, "core_per_label": np.array([core]),
                "overlap_gid": gid, "overlap_label": np.zeros(50, dtype=np.int64), "overlap_normal": normals}

    # Tile 1 holds the same points with its normals flipped; tile 0 has more core points.
    signs = agree_signs([result(0, n, 900), result(1, -n, 100), result(2, n, 100)])
    assert signs[0].tolist() == [1.0] and signs[1].tolist() == [-1.0] and signs[2].tolist() == [1.0]
    # The majority outward side wins, whichever tile comes first.
    signs = agree_signs([result(0, -n, 100), result(1, n, 900)])
    assert signs[0].tolist() == [-1.0] and signs[1].tolist() == [1.0]


def test_tiles_that_orient_oppositely_on_their_own_agree(monkeypatch):
    """The tiles of the x < 0, y < 0 quarter flip their own normals (as a tile's outward rule
    can get wrong on a piece of a surface): the agreement must turn them back."""
    from dask.distributed import Client, LocalCluster

    import reconstruction.surface as surface

    real = surface.orient_surface_points

    def contrary(cloud, *args, **kw):
        op = real(cloud, *args, **kw)
        if op.cloud.points[:, 0].mean() < 0 and op.cloud.points[:, 1].mean() < 0:
            op = op._replace(cloud=op.cloud.replace(normals=-op.cloud.normals))
        return op

    monkeypatch.setattr(surface, "orient_surface_points", contrary)
    cloud = read_cloud(SAMPLES / "sphere_noisy.ply")
    with LocalCluster(n_workers=1, threads_per_worker=2, processes=False, dashboard_address=":0") as cluster, \
            Client(cluster) as client:  # threads: the patch is seen by the tasks
        tiled = reconstruct(cloud, tiles=8, client=client)
    assert tiled.stats["tile_components_flipped"] >= 1
    assert tiled.stats["watertight"]
    v, vn = np.asarray(tiled.mesh.vertices), np.asarray(tiled.mesh.vertex_normals)
    centre = v.mean(axis=0)
    assert np.mean(np.einsum("ij,ij->i", v - centre, vn) > 0) > 0.999  # outward everywhere
    assert tiled.mesh.volume > 0


def test_a_worker_killed_mid_run_gives_the_same_mesh_as_an_undisturbed_run():
    from dask.distributed import Client

    from reconstruction.tiles import local_cluster

    cloud = read_cloud(SAMPLES / "torus.ply")
    with local_cluster(1) as c1, Client(c1) as client1:  # one worker: another order of tiles
        calm = reconstruct(cloud, tiles=8, client=client1)
    with local_cluster(2) as c2, Client(c2) as client2:
        pids = list(client2.run(os.getpid).values())
        killed = []

        def progress(stage, fraction):
            if stage == "mesh tiles" and 0 < fraction < 1 and not killed:
                killed.append(pids[0])
                os.kill(pids[0], signal.SIGKILL)

        disturbed = reconstruct(cloud, tiles=8, client=client2, progress=progress)
    assert killed
    assert np.array_equal(calm.mesh.faces, disturbed.mesh.faces)
    assert np.array_equal(np.asarray(calm.mesh.vertices), np.asarray(disturbed.mesh.vertices))


def test_iter_chunks_streams_ply_and_laz_like_read_cloud(tmp_path):
    import laspy

    cloud = read_cloud(SAMPLES / "sphere_noisy.ply")
    write_cloud(cloud, tmp_path / "c.ply")
    header = laspy.LasHeader(point_format=3, version="1.2")
    header.scales = np.array([1e-6, 1e-6, 1e-6])
    header.offsets = cloud.points.min(axis=0)
    las = laspy.LasData(header)
    las.x, las.y, las.z = cloud.points.T
    las.write(str(tmp_path / "c.laz"))
    for name in ("c.ply", "c.laz"):
        whole = read_cloud(tmp_path / name)
        parts = list(iter_chunks(tmp_path / name, chunk=3000))
        assert len(parts) == -(-len(whole) // 3000)
        assert np.array_equal(np.concatenate([p.points for p in parts]), whole.points)


def test_block_store_returns_every_point_of_a_box_once(tmp_path):
    rng = np.random.default_rng(1)
    pts = rng.uniform(-0.5, 0.5, size=(5000, 3))
    store = BlockStore(tmp_path, pts.min(axis=0), pts.max(axis=0), 5000, has_normals=False, has_colors=False)
    store.add(pts[:2500], np.arange(2500))
    store.add(pts[2500:], np.arange(2500, 5000))
    lo, hi = np.array([-0.2, -0.3, -0.1]), np.array([0.25, 0.1, 0.4])
    got, gid, _, _ = store.load(lo, hi)
    want = np.flatnonzero(np.all((pts >= lo) & (pts <= hi), axis=1))
    assert np.array_equal(gid, want)
    assert np.array_equal(got, pts[want])


def test_reconstruct_file_streams_a_file_into_tiles(tmp_path, dask_client):
    cloud = read_cloud(SAMPLES / "sphere_noisy.ply")
    write_cloud(cloud, tmp_path / "in.ply")
    one = reconstruct(cloud, tiles=1, client=dask_client)
    rec = reconstruct_file(tmp_path / "in.ply", tmp_path / "out.ply", tiles=8, client=dask_client)
    # The PLY was streamed tile by tile (`assemble.stream_ply`): never whole in this process,
    # and the same bytes as the mesh assembled in memory by a run without an output path.
    assert rec.mesh_data is None and rec.mesh_path == str(tmp_path / "out.ply")
    in_memory = reconstruct_file(tmp_path / "in.ply", None, tiles=8, client=dask_client)
    assert (tmp_path / "out.ply").read_bytes() == mesh_bytes(in_memory.mesh_data, "ply")
    assert rec.stats["triangles"] == len(rec.mesh.faces) == len(in_memory.mesh_data.faces)
    assert rec.stats["watertight"] and _components(rec.mesh) == 1
    # Streamed, the statistics come from samples of the blocks (not the whole cloud's: here the
    # resolution 150 instead of 148) and each tile filters its own points: the same surface on
    # another grid, not the same bits. Measured: Chamfer 0.024 cell, Hausdorff 0.72 cell.
    from reconstruction.metrics import chamfer_distance, hausdorff_distance

    cell = float(one.mesh.metadata["grid"]["spacing"])
    assert chamfer_distance(rec.mesh, one.mesh, n_samples=50_000).mean < 0.1 * cell
    assert hausdorff_distance(rec.mesh, one.mesh, n_samples=50_000).distance < 1.0 * cell


def test_a_copc_file_is_read_by_region_and_gives_the_mesh_of_the_same_points_as_laz(tmp_path, dask_client):
    """A COPC file is not copied into the tile store: each tile decodes only the octree nodes
    its box and halo overlap (`tiles.CopcStore`), and the mesh is the one of the same points,
    in the same (file) order, streamed from a plain LAZ into the store."""
    import laspy

    from copc_files import write_copc
    from reconstruction.tiles import is_copc

    cloud = read_cloud(SAMPLES / "sphere_noisy.ply")
    write_copc(tmp_path / "in.copc.laz", cloud.points * 10.0 + [500.0, 200.0, 30.0], depth=4)
    src = laspy.read(str(tmp_path / "in.copc.laz"))  # the points in file order (node by node)
    header = laspy.LasHeader(point_format=6, version="1.4")
    header.scales, header.offsets = src.header.scales, src.header.offsets
    las = laspy.LasData(header)
    las.X, las.Y, las.Z = src.X, src.Y, src.Z  # the same integer coordinates
    las.write(str(tmp_path / "in.laz"))
    assert is_copc(tmp_path / "in.copc.laz") and not is_copc(tmp_path / "in.laz")
    scratch = tmp_path / "scratch"
    copc = reconstruct_file(tmp_path / "in.copc.laz", None, tiles=8, client=dask_client, scratch=str(scratch))
    assert not list(scratch.glob("b*.npy"))  # no block of the store was written
    plain = reconstruct_file(tmp_path / "in.laz", None, tiles=8, client=dask_client)
    assert mesh_bytes(copc.mesh_data, "ply") == mesh_bytes(plain.mesh_data, "ply")
    assert copc.stats["watertight"] and _components(copc.mesh) == 1
    # Every tile read its own region: its core, its halo (4 support radii: large on so small
    # a cloud) and the rest of the nodes they overlap; 8 tiles reading everything: 8 x 20000.
    # Measured 72,074 (octree depth 3: 77,281; 5: 71,527).
    read = copc.stats["copc_points_read"]
    assert len(cloud) <= read < 0.5 * 8 * len(cloud), read
    assert "copc_points_read" not in plain.stats and not copc.warnings
    # A hierarchy that does not reach every point (nodes under a parent it lacks) is read
    # whole, as a plain LAZ, with a warning: never a cloud with points missing.
    write_copc(tmp_path / "bad.copc.laz", cloud.points * 10.0 + [500.0, 200.0, 30.0], depth=4, fill_parents=False)
    bad = reconstruct_file(tmp_path / "bad.copc.laz", None, tiles=8, client=dask_client)
    assert "copc_points_read" not in bad.stats and bad.stats["points_in"] == len(cloud)
    assert len(bad.warnings) == 1 and "plain LAZ" in bad.warnings[0]


def test_a_real_scheduler_and_two_workers_run_the_cli(tmp_path):
    """The topology of docker-compose.yml without containers: `dask scheduler`, two `dask
    worker` processes on 127.0.0.1, `recon reconstruct --scheduler`."""
    sched_file = tmp_path / "scheduler.json"
    env = dict(os.environ, NUMBA_NUM_THREADS="1")
    procs = [subprocess.Popen([str(VENV_BIN / "dask"), "scheduler", "--host", "127.0.0.1", "--port", "0",
                               "--no-dashboard", "--scheduler-file", str(sched_file)], env=env,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    try:
        deadline = time.monotonic() + 60
        while not sched_file.exists() and time.monotonic() < deadline:
            time.sleep(0.2)
        address = json.loads(sched_file.read_text())["address"]
        for _ in range(2):
            procs.append(subprocess.Popen([str(VENV_BIN / "dask"), "worker", address, "--nworkers", "1",
                                           "--nthreads", "1", "--no-dashboard"], env=env,
                                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        from dask.distributed import Client

        with Client(address, timeout="60s") as c:
            c.wait_for_workers(2, timeout=120)
        out = tmp_path / "mesh.ply"
        r = subprocess.run([str(VENV_BIN / "recon"), "reconstruct", str(SAMPLES / "close_spheres.ply"), "-o", str(out),
                            "--tiles", "4", "--scheduler", address, "-q", "--json"],
                           capture_output=True, text=True, timeout=600)
        assert r.returncode == 0, r.stderr
        stats = json.loads(r.stdout)["stats"]
        assert stats["tiles"] >= 4 and stats["watertight"]
    finally:
        for p in procs[::-1]:
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()


def test_progress_counts_finished_tiles(dask_client):
    cloud = read_cloud(SAMPLES / "sphere_noisy.ply")
    seen = []
    lock = threading.Lock()

    def progress(stage, fraction):
        with lock:
            seen.append((stage, fraction))

    rec = reconstruct_tiled(cloud, tiles=8, client=dask_client, progress=progress)
    live = rec.stats["tiles_with_points"]
    mesh_steps = [f for s, f in seen if s == "mesh tiles" and f > 0]
    assert len(mesh_steps) == live and mesh_steps[-1] == 1.0
    assert [s for s, _ in seen if s == "orient tiles"].__len__() == rec.stats["tiles"] + 1


def _shares(boxes, sample):
    """The share of `sample` (cell units) in each [lo, hi) box."""
    return np.array([np.all((sample >= lo) & (sample < hi), axis=1).sum() for lo, hi in boxes]) / len(sample)


def test_tiles_share_a_skewed_cloud_evenly():
    """`_tile_boxes` with a density sample: exactly n_tiles boxes of whole bricks that cover
    every cell once, each with a near-equal share of the points. A LiDAR-like sample (most of
    the points around one station) in equal blocks gives one block most of them."""
    from reconstruction.tiles import _tile_boxes

    rng = np.random.default_rng(0)
    cells = np.array([1000, 1000, 200])
    sample = np.clip(np.r_[rng.normal([200, 200, 50], 30, (50_000, 3)),
                           rng.uniform([0, 0, 0], [1000, 1000, 200], (10_000, 3))], 0, 999)

    boxes = _tile_boxes(cells, 32, 10, sample)
    assert boxes.shape == (10, 2, 3) and (boxes[:, 0] % 32 == 0).all()
    cover = np.zeros(cells, dtype=np.int8)
    for lo, hi in boxes:
        cover[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]] += 1
    assert (cover == 1).all()
    assert _shares(boxes, sample).max() < 0.15  # 0.135 measured (the dense spot is a brick wide); 1 / 10 is the ideal
    assert _shares(_tile_boxes(cells, 32, 10), sample).max() > 0.7  # equal blocks: one holds most


@pytest.mark.parametrize("n_tiles", [3, 6, 12, 30])
def test_tiles_share_evenly_for_any_count(n_tiles):
    """Equal shares whatever the count, not only for powers of two: halving the fullest box
    until there were n_tiles left boxes of two sizes (30 tiles: 28 of 1/32, 2 of 1/16; a
    uniform sample's largest share was 1.5-1.8 x the ideal, and the largest tile sets the
    workers' peak memory). Measured now: 1.007-1.036 x."""
    from reconstruction.tiles import _tile_boxes

    rng = np.random.default_rng(1)
    cells = np.array([1024, 1024, 256])
    sample = rng.uniform([0, 0, 0], cells, (60_000, 3))
    boxes = _tile_boxes(cells, 16, n_tiles, sample)
    assert boxes.shape == (n_tiles, 2, 3)
    share = _shares(boxes, sample)
    assert share.max() * n_tiles < 1.1 and share.min() * n_tiles > 0.9
