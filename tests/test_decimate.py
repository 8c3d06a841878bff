"""Noise-adaptive decimation, the noisy-cloud normals, the incremental outlier filter and point masses."""
import numpy as np
import pytest
from scipy.spatial import cKDTree

from reconstruction.cloud import PointCloud
from reconstruction.bandwidth import MAX_FACTOR, MIN_FACTOR, decimation_factor
from reconstruction.decimate import average_cells
from reconstruction.graphs import proximity_graph
from reconstruction.linalg3 import eig3_many
from reconstruction.params import ReconstructionParams
from reconstruction.pipeline import reconstruct
from reconstruction.preprocess import local_outliers as _local_outliers
from reconstruction.surface import fit_surface


def noisy_sphere(n, sigma, seed=0):
    g = np.random.default_rng(seed)
    d = g.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return d * (1.0 + sigma * g.normal(size=(n, 1))), d


def test_decimation_factor_rule():
    assert decimation_factor(0.3, 0.3) == 1.0
    assert decimation_factor(0.3 * np.sqrt(MIN_FACTOR) * 0.99, 0.3) == 1.0
    assert decimation_factor(0.6, 0.3) == pytest.approx(4.0)
    assert decimation_factor(5.0, 0.3) == MAX_FACTOR


def test_average_cells_reduces_noise_like_independent_means():
    sigma = 0.01
    p, d = noisy_sphere(200_000, sigma)
    dec = average_cells(PointCloud(p), d, 4.0)
    q = dec.cloud.points
    ok = dec.group >= 0  # -1: the few points with no column facing their way
    assert ok.mean() > 0.999
    p, group = p[ok], dec.group[ok]
    counts = np.bincount(group)
    assert counts.sum() == len(p) and counts.min() >= 1
    assert 3.0 <= len(p) / len(q) <= 5.0
    r = np.linalg.norm(q, axis=1) - 1.0
    weighted_rms = np.sqrt(np.average(r ** 2, weights=counts))
    ideal = sigma * np.sqrt(np.average(1.0 / counts, weights=counts))  # independent means
    # Cubes thinner than the noisy slab would leave ~sigma; columns come within 25 % of ideal.
    assert weighted_rms < 1.25 * ideal < 0.7 * sigma
    # Every group is one point's column: its mean lies within the group's spread of its points.
    spread = np.sqrt(np.bincount(group, weights=((p - q[group]) ** 2).sum(1)) / counts)
    assert np.median(spread) < 4 * sigma
    # Normals averaged and unit; the order follows the first point of each group.
    assert np.allclose(np.linalg.norm(dec.cloud.normals, axis=1), 1.0)
    first = np.full(len(q), len(p))
    np.minimum.at(first, group, np.arange(len(p)))
    assert np.all(np.diff(first) > 0)


def test_average_cells_never_mixes_opposite_sheets():
    # Two sheets 0.01 apart (far less than the cells) facing away from each other.
    g = np.random.default_rng(1)
    xy = g.uniform(0, 1, size=(40_000, 2))
    top = np.c_[xy[:20_000], 0.005 + 0.002 * g.normal(size=20_000)]
    bot = np.c_[xy[20_000:], -0.005 + 0.002 * g.normal(size=20_000)]
    p = np.vstack([top, bot])
    nrm = np.vstack([np.tile([0, 0, 1.0], (20_000, 1)), np.tile([0, 0, -1.0], (20_000, 1))])
    dec = average_cells(PointCloud(p), nrm, 4.0)
    ok = dec.group >= 0  # -1: dropped, no column facing its way
    assert ok.mean() > 0.999
    g = dec.group[ok]
    side = np.bincount(g, weights=(np.arange(len(p))[ok] < 20_000).astype(float)) / np.bincount(g)
    assert np.all((side == 0) | (side == 1))
    z = dec.cloud.points[:, 2]
    assert abs(z[side == 1].mean() - 0.005) < 5e-4 and abs(z[side == 0].mean() + 0.005) < 5e-4


def test_average_cells_carries_colors_and_viewpoints():
    p, d = noisy_sphere(30_000, 0.02, seed=3)
    colors = np.tile(np.array([[10, 200, 30]], np.uint8), (len(p), 1))
    vps = np.tile([0.0, 0.0, 5.0], (len(p), 1))
    dec = average_cells(PointCloud(p, colors=colors, viewpoints=vps), d, 3.0)
    assert np.all(dec.cloud.colors == [10, 200, 30])
    assert np.allclose(dec.cloud.viewpoints, [0, 0, 5])
    again = average_cells(PointCloud(p, colors=colors, viewpoints=vps), d, 3.0)
    assert np.array_equal(again.group, dec.group)  # deterministic
    same = average_cells(PointCloud(p), d, 1.0)
    assert len(same.cloud) == len(p)


def _two_full_passes(points, k=8, ratio=3.0, global_ratio=5.0, k_plane=16, plane_sigmas=3.0, flat=0.05):
    """The filter as two complete passes (the reference the incremental one must equal)."""
    n = points.shape[0]
    keep = np.ones(n, dtype=bool)
    for _ in range(2):
        idx = np.flatnonzero(keep)
        kk = min(max(k, k_plane) + 1, idx.size)
        d, nb = cKDTree(points[idx]).query(points[idx], k=kk)
        rk = d[:, k]
        local = np.median(rk[nb[:, 1:k + 1]], axis=1)
        nbp = points[idx][nb[:, 1:]]
        c = nbp.mean(axis=1)
        q = nbp - c[:, None, :]
        normal = eig3_many(np.einsum("nki,nkj->nij", q, q))[1]
        res = np.sqrt(np.mean(np.einsum("nkj,nj->nk", q, normal) ** 2, axis=1))
        bad = (rk > ratio * np.maximum(local, 1e-300)) | ((rk > global_ratio * np.median(rk)) & (res > flat * rk))
        dist = np.abs(np.einsum("nj,nj->n", points[idx] - c, normal))
        bad |= dist > plane_sigmas * np.maximum(res, 0.25 * local)
        if not bad.any():
            break
        keep[idx[bad]] = False
    return ~keep


def test_incremental_outlier_filter_equals_two_full_passes():
    g = np.random.default_rng(5)
    p, _ = noisy_sphere(20_000, 0.003, seed=5)
    scatter = g.uniform(-1.3, 1.3, size=(400, 3))
    pairs = np.repeat(g.uniform(-1.3, 1.3, size=(30, 3)), 2, axis=0) + 0.001 * g.normal(size=(60, 3))
    pts = np.vstack([p, scatter, pairs])
    got = _local_outliers(pts)
    assert np.array_equal(got, _two_full_passes(pts))
    assert got[len(p):].mean() > 0.9 and got[:len(p)].mean() < 0.01


def test_masses_weigh_the_fit():
    # A slab of two interleaved layers, z = 0 and z = 0.02: the fit sits between them, and moves
    # towards the layer whose points weigh more.
    g = np.random.default_rng(2)
    xy = g.uniform(-1, 1, size=(6000, 2))
    z = np.where(np.arange(6000) % 2 == 0, 0.0, 0.02)
    p = np.c_[xy, z]
    nrm = np.tile([0, 0, 1.0], (6000, 1))
    q = np.array([[0.0, 0.0, 0.3]])
    cloud, graph = PointCloud(p, nrm), proximity_graph(p)
    params = ReconstructionParams(bandwidth=0.3, kernel="gauss")
    base = fit_surface(cloud, graph, params)
    assert fit_surface(cloud, graph, params, weights=2.0).value(q)[0] == pytest.approx(base.value(q)[0], abs=1e-12)
    w = np.where(z > 0, 9.0, 1.0)
    heavy = fit_surface(cloud, graph, params, weights=w)
    # Zero set: z = 0.3 - f. Equal weights: ~0.01; weights 9:1 put it at ~0.018.
    assert 0.3 - base.value(q)[0] == pytest.approx(0.01, abs=0.002)
    assert 0.3 - heavy.value(q)[0] == pytest.approx(0.018, abs=0.002)
    with pytest.raises(ValueError, match="weights"):
        fit_surface(cloud, graph, params, weights=np.zeros(6000))


@pytest.fixture(scope="module")
def dense_noisy_sphere():
    # 60k points with sigma = 1 spacing: noise ratio well above the decimation threshold.
    p, _ = noisy_sphere(60_000, 0.012, seed=7)
    return p


@pytest.mark.slow
def test_dense_noisy_cloud_is_decimated_with_the_accuracy_of_all_points(dense_noisy_sphere):
    from reconstruction.metrics import chamfer_distance, f_score
    from reconstruction.shapes import get_shape

    p = dense_noisy_sphere
    truth = get_shape("sphere", radius=1.0)
    dec = reconstruct(PointCloud(p), resolution=128)
    full = reconstruct(PointCloud(p), resolution=128, noise_decimation=False)
    assert "decimation_factor" in dec.stats and "decimation_factor" not in full.stats
    assert dec.stats["decimation_factor"] > 1.5
    assert all(isinstance(v, (int, float, bool)) for v in dec.stats.values())  # flat: the service shows them
    assert dec.stats["points_used"] < 0.7 * full.stats["points_used"]
    # Oriented normals of the noisy cloud: the strided PCA keeps them outward.
    u = dec.field.points / np.linalg.norm(dec.field.points, axis=1, keepdims=True)
    assert np.mean(np.sum(dec.field.point_normals * u, axis=1) > 0) > 0.999
    cd_dec = chamfer_distance(dec.mesh, truth, n_samples=50_000).mean
    cd_full = chamfer_distance(full.mesh, truth, n_samples=50_000).mean
    assert cd_dec < 1.15 * cd_full
    assert f_score(dec.mesh, truth, tau=0.005 * np.sqrt(12), n_samples=50_000).f > 0.99


def test_is_watertight_matches_trimesh():
    import trimesh

    from reconstruction.meshclean import is_watertight as _is_watertight

    for mesh in (trimesh.creation.icosphere(3), trimesh.creation.box(), trimesh.creation.torus(1, 0.3)):
        assert _is_watertight(mesh.faces, len(mesh.vertices)) is True is mesh.is_watertight
        open_ = trimesh.Trimesh(mesh.vertices, mesh.faces[1:], process=False)
        assert _is_watertight(open_.faces, len(open_.vertices)) is False is open_.is_watertight
    # An edge in three faces (a fin on a closed box) is not watertight either.
    box = trimesh.creation.box()
    v = np.vstack([box.vertices, [[2.0, 2.0, 2.0]]])
    f = np.vstack([box.faces, [[box.faces[0, 0], box.faces[0, 1], len(v) - 1]]])
    assert _is_watertight(f, len(v)) is False


@pytest.mark.slow
def test_grid_finer_than_the_points_leaves_no_holes(dense_noisy_sphere):
    # Resolution 256 puts 2-4 voxels between neighbouring means: the narrow band must still
    # hold the whole zero set, or the sphere gets holes (35 boundary edges with a band of
    # 0.4 x the median support).
    rec = reconstruct(PointCloud(dense_noisy_sphere), resolution=256)
    assert rec.stats["watertight"], rec.stats


@pytest.mark.slow
@pytest.mark.parametrize("name", ["torus", "superellipsoid", "close_spheres", "sphere_noisy", "ellipsoid_density"])
def test_closed_sample_clouds_give_watertight_meshes(name):
    # The band must hold the zero set in the widest gaps between samples (before the per-point
    # gap term these meshes had 170, 226, 589, 0 and 3967 boundary edges; the ellipsoid kept 6
    # at its sparse end until the curvature-limited support).
    from pathlib import Path

    from reconstruction.io import read_cloud

    rec = reconstruct(read_cloud(Path(__file__).resolve().parents[1] / "sample_clouds" / f"{name}.xyz"))
    assert rec.stats["watertight"], rec.stats


@pytest.mark.slow
@pytest.mark.parametrize("shape, points, noise, seed", [("torus", 200_000, 0.002, 5), ("sphere", 100_000, 0.0025, 1)])
def test_dense_noisy_clouds_below_the_decimation_give_watertight_meshes(shape, points, noise, seed):
    # Noise ratio 0.33-0.35 (`benchmarks/bench_noisy_normals.py`): before session 22 the torus lost
    # 70 faces to the slope test (normals fitted to 8 noisy points; then 15 at a sampling gap,
    # closed by `meshclean.close_punched_holes`) and the sphere had a 16-edge hole where a lone
    # rim point at a sampling void ended the field (`mls.RIM_CHAIN`).
    from reconstruction.cli.shapes import sample_shape

    cloud, _ = sample_shape(shape, points=points, noise=noise, seed=seed)
    rec = reconstruct(cloud.replace(normals=None))
    assert 0.3 < rec.stats["noise_ratio"] < 0.367 and rec.stats.get("decimation_factor") is None
    assert rec.stats["watertight"], rec.stats


@pytest.mark.slow
def test_small_noisy_clouds_are_not_decimated():
    from reconstruction.bandwidth import DECIMATE_MIN_POINTS

    p, _ = noisy_sphere(DECIMATE_MIN_POINTS // 4, 0.08, seed=2)  # noise well above the spacing
    rec = reconstruct(PointCloud(p), resolution=48)
    assert rec.stats["noise_ratio"] > 0.4 and "decimation_factor" not in rec.stats
    assert len(rec.mesh.faces) > 0


@pytest.mark.slow
def test_support_follows_the_local_noise():
    # One hemisphere 7x noisier than the other: the per-point noise rule widens the support
    # there only; the per-cloud rule gives both the same and leaves the noisy side bumpy.
    from reconstruction.mesh_distance import point_mesh_distance

    g = np.random.default_rng(0)
    d = g.normal(size=(30_000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    sigma = np.where(d[:, 2] > 0, 0.015, 0.002)
    p = d * (1 + sigma[:, None] * g.normal(size=(30_000, 1)))
    s = g.normal(size=(40_000, 3))
    s /= np.linalg.norm(s, axis=1, keepdims=True)
    err, ratio = {}, {}
    for per_point in (False, True):
        rec = reconstruct(PointCloud(p), resolution=128, per_point_noise=per_point)
        dist = point_mesh_distance(s, rec.mesh).distance
        err[per_point] = (dist[s[:, 2] > 0.1].mean(), dist[s[:, 2] < -0.1].mean())
        up = rec.field.points[:, 2] > 0
        ratio[per_point] = np.median(rec.field.h[up]) / np.median(rec.field.h[~up])
    assert ratio[True] > 1.5 and ratio[False] < 1.2, ratio
    assert err[True][0] < 0.75 * err[False][0], err  # noisy side
    assert err[True][1] < 1.05 * err[False][1], err  # clean side


@pytest.mark.slow
def test_clean_clouds_keep_one_support_count():
    # On a clean scan the plane residual at a crease is shape, not noise: no per-point growth.
    from pathlib import Path

    from reconstruction import bandwidth as B
    from reconstruction.io import read_cloud

    cloud = read_cloud(Path(__file__).resolve().parents[1] / "sample_clouds" / "cube_minus_sphere.xyz")
    rec = reconstruct(cloud, resolution=48)
    assert rec.stats["noise_ratio"] < B.PER_POINT_MIN_RATIO
    pts = rec.field.points
    assert (B.local_noise_ratio(pts) > B.NOISE_RATIO_REF).mean() > 0.01  # creases read as noise
    h_cloud = reconstruct(cloud, resolution=48, per_point_noise=False).field.h
    assert np.array_equal(rec.field.h, h_cloud)
    # The gate is what keeps one count: at the gate's ratio the same points get counts of their own.
    params = ReconstructionParams()
    assert np.ndim(B.support_counts(pts, rec.stats["noise_ratio"], params)) == 0
    ungated = B.support_counts(pts, B.PER_POINT_MIN_RATIO, params)
    assert np.ndim(ungated) == 1 and ungated.max() > params.support_points


def test_tail_columns_are_found_and_gaussian_ones_kept():
    # 2025 columns of 4 points on the plane z = 0 (noise sigma along the normal); 20 columns
    # moved off by 4 sigma (8 standard errors of a 4-point mean): the tails the test is for.
    from reconstruction.decimate import _tail_columns

    g = np.random.default_rng(4)
    sigma, m = 0.01, 4
    xy = np.stack(np.meshgrid(np.arange(45.0), np.arange(45.0)), axis=-1).reshape(-1, 2) * 0.05
    cols = xy.shape[0]
    p = np.c_[np.repeat(xy, m, axis=0) + g.normal(0, 0.005, (cols * m, 2)), g.normal(0, sigma, cols * m)]
    group = np.repeat(np.arange(cols), m)
    moved = g.choice(cols, 20, replace=False)
    p[np.isin(group, moved), 2] += 4 * sigma
    seed_n = np.tile([0.0, 0.0, 1.0], (cols, 1))
    tail = _tail_columns(p, group, seed_n, cols)
    assert tail[moved].all()
    # Gaussian columns: flagged at about the two-sided normal rate beyond TAIL_SIGMAS = 2.5 (1.2 %).
    rest = np.setdiff1d(np.arange(cols), moved)
    assert tail[rest].mean() < 0.03
    # Columns facing the other way are not neighbours: the same 20 columns on a sheet of
    # opposite normals 0.5 sigma away are still found, and no other column is moved by them.
    q = p.copy()
    q[:, 2] = -q[:, 2] - 0.005
    both = np.vstack([p, q])
    seed_both = np.vstack([seed_n, -seed_n])
    tail2 = _tail_columns(both, np.r_[group, group + cols], seed_both, 2 * cols)
    assert tail2[moved].all() and tail2[moved + cols].all()
    assert tail2[np.r_[rest, rest + cols]].mean() < 0.03


@pytest.mark.slow
def test_a_cloud_whose_columns_all_dissolve_is_kept_not_emptied():
    """4000 clean points on two sheets 1.3 spacings apart read as noisy (ratio ~0.96, factor 8),
    and every column then failed the size or tail test: the decimated cloud was empty and
    `reconstruct` died on a division by zero. Nothing to average means: keep the points."""
    from reconstruction.scanner import sample_surface
    from reconstruction.shapes import get_shape

    shell = get_shape("close_spheres")
    cloud = sample_surface(shell, 4000, rng=0)
    n = shell.gradient(cloud.points)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    dec = average_cells(cloud, n, MAX_FACTOR)
    assert dec.cell == 0.0 and dec.cloud is cloud
    np.testing.assert_array_equal(dec.group, np.arange(len(cloud)))
    rec = reconstruct(cloud, resolution=48)
    assert "decimation_factor" not in rec.stats and rec.stats["points_used"] == len(cloud)
    assert len(rec.mesh.faces) > 0
