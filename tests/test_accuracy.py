"""Accuracy of the whole reconstruction on the scanner clouds of sample_clouds/ (raw XYZ, no normals).

Ground truth is the exact Field named in each cloud's JSON sidecar. Thresholds:
F-score at tau = 0.5 % of the bounding-box diagonal (the issue's measure). The clouds'
noise is at most 0.005 on a unit sphere (tau = 0.017, i.e. 3.5 sigma), so a correct
surface puts > 99.9 % of its area within tau; 0.95 leaves room only for the border
of holes and for sampling of the metric.
"""
import json
from functools import lru_cache
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from reconstruction.errors import EmptySurfaceError
from reconstruction.io import read_cloud
from reconstruction.mesh_distance import point_mesh_distance
from reconstruction.metrics import evaluate
from reconstruction.pipeline import reconstruct
from reconstruction.sampling import field_surface_samples, project_to_surface
from reconstruction.shapes import (cube_minus_sphere_crease_figures, cube_minus_sphere_creases,
                                   cube_minus_sphere_distance, get_shape)

SAMPLES = Path(__file__).resolve().parents[1] / "sample_clouds"


def load(name):
    side = json.loads((SAMPLES / f"{name}.json").read_text())
    cloud = read_cloud(SAMPLES / f"{name}.xyz")
    assert cloud.normals is None, "accuracy tests start from raw XYZ without normals"
    return cloud, get_shape(side["shape"], **side["params"]), side


@lru_cache(maxsize=None)
def default_reconstruction(name):
    cloud, truth, side = load(name)
    return reconstruct(cloud), truth, side, cloud


def vertex_error(mesh, truth):
    """Exact distance of every mesh vertex to the true surface."""
    v = np.asarray(mesh.vertices)
    return np.linalg.norm(v - project_to_surface(truth, v).points, axis=1)


@pytest.mark.parametrize("name", ["sphere_noisy", "torus", "metaball_blob", "superellipsoid", "ellipsoid_density"])
@pytest.mark.slow
def test_closed_shapes_f_score(name):
    rec, truth, side, _ = default_reconstruction(name)
    m = evaluate(rec.mesh, truth, n_samples=50_000)
    assert m["f_score"] >= 0.95, m
    # Smooth closed surfaces come back nearly closed: the reconstruction covers the truth.
    assert m["recall"] >= 0.98, m


@pytest.mark.slow
def test_outliers_do_not_grow_surface():
    """2 % uniform outliers in the box: within 0.01 F-score of the clean cloud (same noise/seed family)."""
    noisy, truth, _, _ = default_reconstruction("sphere_noisy")
    dirty, truth2, side, cloud = default_reconstruction("sphere_outliers")
    f_clean = evaluate(noisy.mesh, truth, n_samples=50_000)["f_score"]
    f_dirty = evaluate(dirty.mesh, truth2, n_samples=50_000)["f_score"]
    assert f_dirty >= f_clean - 0.01, (f_clean, f_dirty)
    # Nothing is meshed around the outliers: every vertex is near the sphere.
    assert vertex_error(dirty.mesh, truth2).max() < 0.05


def test_outlier_filter_flag_keeps_points():
    cloud, truth, side = load("sphere_outliers")
    from reconstruction.pipeline import preprocess

    assert len(preprocess(cloud, outlier_filter=False).kept) == len(cloud)
    kept = preprocess(cloud).kept
    outliers = np.asarray(side["outlier_indices"])
    far = np.abs(np.linalg.norm(cloud.points[outliers], axis=1) - 1.0) > 0.1
    # Every outlier farther than 0.1 from the sphere is gone; no inlier is lost.
    assert not np.isin(outliers[far], kept).any()
    inliers = np.setdiff1d(np.arange(len(cloud)), outliers)
    assert np.isin(inliers, kept).mean() > 0.995




@pytest.mark.parametrize("name,key,axis_test", [("thin_plate", "thickness", "plate"),
                                                ("close_spheres", "gap", "shell")])
@pytest.mark.slow
def test_close_sheets_stay_apart(name, key, axis_test):
    rec, truth, side, _ = default_reconstruction(name)
    gap = side["params"][key]
    m = evaluate(rec.mesh, truth, n_samples=50_000)
    assert m["f_score"] >= 0.95, m
    v = np.asarray(rec.mesh.vertices)
    err = vertex_error(rec.mesh, truth)
    if axis_test == "plate":
        # Away from the rounded rim the plate is two flat sheets at z = +-gap/2.
        inner = np.hypot(v[:, 0], v[:, 1]) < side["params"]["radius"] - 2 * gap
    else:
        inner = np.ones(len(v), dtype=bool)
    # No bridging faces: a face between the sheets would have vertices near the middle of
    # the gap, gap/2 from both; every vertex lies within gap/4 of a true sheet.
    assert err[inner].max() < gap / 4, err[inner].max()
    faces = np.asarray(rec.mesh.faces)
    side_of = (v[:, 2] > 0) if axis_test == "plate" else (np.linalg.norm(v, axis=1) > 1.0 - gap / 2)
    f_inner = inner[faces].all(axis=1)
    mixed = side_of[faces].any(axis=1) & ~side_of[faces].all(axis=1)
    assert not (mixed & f_inner).any()


@pytest.mark.parametrize("name,key,h", [("thin_plate", "thickness", 0.1), ("close_spheres", "gap", 0.2)])
@pytest.mark.slow
def test_euclidean_mls_merges_what_geodesic_keeps_apart(name, key, h):
    """Same fixed bandwidth (about 2.2x the gap) for both: the geodesic kernel ignores the other
    sheet, the Euclidean one averages both sheets into one distorted surface."""
    cloud, truth, side = load(name)
    assert h > 2 * side["params"][key]
    res = 64
    geo = reconstruct(cloud, bandwidth=h, distance="geodesic", resolution=res)
    tau = 0.005 * np.linalg.norm(truth.bounds.size)
    f_geo = evaluate(geo.mesh, truth, tau=tau, n_samples=30_000)["f_score"]
    assert f_geo >= 0.95, f_geo
    try:
        euc = reconstruct(cloud, bandwidth=h, distance="euclidean", resolution=res)
    except EmptySurfaceError:
        return  # nothing consistent is left at all: the Euclidean kernel failed outright
    f_euc = evaluate(euc.mesh, truth, tau=tau, n_samples=30_000)["f_score"]
    assert f_euc < 0.5, f_euc


def _crease_distance(v):
    """Distance of points to the creases of cube_minus_sphere (half 1, sphere radius 1.25):
    the 12 cube edges and the 6 circles where the faces meet the sphere (radius 0.75)."""
    return np.minimum(*cube_minus_sphere_creases(v))


def _crease_errors():
    """(exact vertex errors near the creases, in voxels; the reconstruction, its truth)."""
    rec, truth, side, _ = default_reconstruction("cube_minus_sphere")
    assert side["params"] == {"half": 1.0, "radius": 1.25}
    voxel = rec.mesh.metadata["grid"]["spacing"] * rec.canonical.scale
    v = np.asarray(rec.mesh.vertices)
    near = _crease_distance(v) < 4 * voxel
    assert near.sum() > 1000
    # Exact distances: the Newton projection does not converge at a CSG crease, and its feet
    # there made the former figures (99 % within 1.7 voxels) look better than they are.
    return cube_minus_sphere_distance(v[near]) / voxel, rec, truth


@pytest.mark.slow
def test_csg_creases_close_to_the_truth():
    err, rec, truth = _crease_errors()
    # Half of the vertices near a crease (12 right-angled edges, 6 knife rims of 37 degrees)
    # are within half a voxel of the exact surface (measured 0.19; 0.29 before the field ended
    # at the knife rims, 0.34 before the crease blend).
    assert np.median(err) < 0.5, np.percentile(err, [50, 90, 99])
    m = evaluate(rec.mesh, truth, n_samples=50_000)
    assert m["f_score"] >= 0.95, m


@pytest.mark.slow
def test_csg_creases_within_two_voxels():
    """99 % of the vertices near the creases within 2 voxels of the truth (exact distances):
    3.47 before the field ended at the knife rims (`MLSField.rim`: the cavity wall, projected on
    a face, lies on the face's side of the rim, so the rim is an open boundary of that face and
    the fin past it is cut), 1.66 now; the mesh's precision 0.955 -> 0.994."""
    err, rec, truth = _crease_errors()
    assert np.percentile(err, 99) < 2, np.percentile(err, [50, 90, 99])
    assert evaluate(rec.mesh, truth, n_samples=50_000)["precision"] >= 0.99


def _assert_sharp_creases(mesh, truth, *, f_min, fins_max, crease_min, knife_min):
    """F (50k samples a side) and `cube_minus_sphere_crease_figures` of a cube_minus_sphere mesh."""
    m = evaluate(mesh, truth, n_samples=50_000)
    assert m["f_score"] >= f_min, m
    fig = cube_minus_sphere_crease_figures(mesh, m["tau"])
    assert fig["fin_area"] < fins_max, fig
    assert fig["crease_precision"] >= crease_min and fig["knife_precision"] >= knife_min, fig


@pytest.mark.slow
def test_csg_creases_grow_almost_no_fins():
    """The share of the mesh near the creases that lies outside the solid and farther than tau
    from it (fins, and blisters along the 90 degree edges: the PCA normals there averaged both
    faces, and a query past an edge took the value of one face's plane continued past it):
    0.71 % before `normals.crease_normals` and the sharp two-face value (`mls.SHARP_ITERATIONS`),
    0.064 % with them; precision near the creases 0.9924 -> 0.9992, at the knife rims 0.9927 ->
    0.9993 (`bench_creases.py`). Then the value of the other sheet's fit where the nearest
    sample's neighbourhood holds one face only (`mls.SHEET_COS`) and each face's own value in
    the sharp value (`mls.SHARP_SETTLED_LO`): fin area 0.0067 %, 0.9999 near the creases and at
    the rims, and the edges no longer rounded: F 0.9979 -> 0.9993 (recall 0.9963 -> 0.9988).
    Then the crease normals kept at the knife rims' tips (`surface._own_face`): fin area 0.0017 %
    (1 of 200k samples), F 0.9994; with two candidates of the other sheet and the nearest
    sample's own face plane as a bound at a crease too (`mls.SHEET_CANDIDATES`,
    `mls.OWN_FACE_LINE_COS`): 0.0033 % (2 samples), 1.0 near the creases and at the rims, F
    0.9997 (0.9995 at 50k samples). The last two fin samples lay where a small patch of the cube's
    face near a rim faced inward; with such islands flipped back (`orientation._flat_islands`):
    no fin sample, F 0.9998. Before the four this test fails on the fins."""
    rec, truth, _, _ = default_reconstruction("cube_minus_sphere")
    _assert_sharp_creases(rec.mesh, truth, f_min=0.9995, fins_max=0.00001, crease_min=0.9999, knife_min=0.9999)


@pytest.mark.slow
def test_a_scanned_csg_part_keeps_its_creases_sharp():
    """cube_minus_sphere range-scanned from 8 views (48k points, range noise 0.002), positions
    only, as a machined part comes off a scanner (`benchmarks/bench_creases.py --scan`): before
    the crease normals and the sharp two-face value fin area 0.20 %, precision near the creases
    0.9980, at the knife rims 0.9962, F 0.9984; with them 0.068 %, 0.9993, 0.9986, F 0.9994 (ball
    pivoting: no fins, precision 1.0 there, recall 0.973). The cavity, seen at grazing angles
    near the lower rims, is sampled sparsely there: with a point's nearest points on its face
    too, not only its graph neighbours (`MLSField.face_support`), 0.013 %, 0.9999, 0.9997, F
    0.9998; with the graph alone this test fails on all three crease figures. Then two
    candidates of the other sheet and the nearest sample's own face plane as a bound at a crease
    (`mls.SHEET_CANDIDATES`, `mls.OWN_FACE_LINE_COS`): 0.0016 % (1 of 200k samples), 1.0, 1.0,
    F 0.99995; before them this test fails on the fins and the two precisions."""
    from reconstruction.shapes import cube_minus_sphere_scan

    rec = reconstruct(cube_minus_sphere_scan())
    truth = get_shape("cube_minus_sphere", half=1.0, radius=1.25)
    _assert_sharp_creases(rec.mesh, truth, f_min=0.9998, fins_max=0.00006, crease_min=0.99995, knife_min=0.9999)


@pytest.mark.slow
def test_range_scan_keeps_occlusion_holes_open():
    rec, truth, side, cloud = default_reconstruction("linked_tori_scan4")
    samples = field_surface_samples(truth, 40_000, resolution=128, rng=0).points
    # Truth samples far from every scanned point were never seen (occluded or outside the views).
    d_data, _ = cKDTree(cloud.points).query(samples)
    unseen = d_data > 0.15
    assert unseen.mean() > 0.1, "the scan should leave a good part of the tori unseen"
    d_mesh = point_mesh_distance(samples[unseen], rec.mesh).distance
    tau = 0.005 * np.linalg.norm(truth.bounds.size)
    covered = (d_mesh < tau).mean()
    assert covered < 0.01, covered
    # ... while what was seen is reconstructed.
    seen = d_data < 0.01
    assert (point_mesh_distance(samples[seen], rec.mesh).distance < tau).mean() > 0.95
    # ... and the surface stops at the holes' rims (`MLSField.rim`): 0.986 of it within tau of
    # the truth before (it went on up to a support radius past every rim), 0.998 now.
    assert evaluate(rec.mesh, truth, n_samples=50_000)["precision"] >= 0.995
    # The mesh's own rim (its boundary edges) lies about half a sample spacing past the data:
    # its distance to the nearest scanned point, over that point's local spacing (the mean of
    # its 6 nearest-neighbour distances; at the grazing hole rims ~4x the cloud's median).
    # Measured: median 0.62, 90 % 1.20, 99 % 1.57 local spacings; with the field never ending
    # at a rim (RIM_OFFSET = 1e9) median 1.20, 90 % 1.60, 99 % 1.95.
    faces = np.asarray(rec.mesh.faces)
    edges = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    unique, count = np.unique(edges, axis=0, return_counts=True)
    rim = np.unique(unique[count == 1])
    assert len(rim) > 500, len(rim)  # the holes' rims are there: the holes stay holes
    tree = cKDTree(cloud.points)
    d_rim, nearest = tree.query(np.asarray(rec.mesh.vertices)[rim])
    spacing = tree.query(cloud.points[nearest], k=7)[0][:, 1:].mean(axis=1)
    past = d_rim / spacing
    assert np.median(past) < 0.75 and np.percentile(past, 90) < 1.5, np.percentile(past, [50, 90, 99])


@pytest.mark.slow
@pytest.mark.parametrize("name", ["torus", "ellipsoid_density"])
def test_a_grid_coarser_than_the_supports_leaves_no_holes(name):
    """At resolution 64 the cells are larger than the supports of the densest points; the
    field used to be NaN at the corners of crossing cells there (`MLSField.for_grid`). Measured
    before: the torus had 27 open edges and a Hausdorff distance of 0.032, ellipsoid_density
    (10x density range) was open with recall 0.995 and Hausdorff 0.043; now both are closed,
    Hausdorff 0.006 and 0.007."""
    cloud, truth, _ = load(name)
    rec = reconstruct(cloud, resolution=64)
    assert rec.stats["watertight"]
    m = evaluate(rec.mesh, truth, n_samples=50_000)
    assert m["recall"] >= 0.999 and m["hausdorff"] < 0.02, m


@pytest.mark.slow
def test_a_coarse_grid_on_a_range_scan_keeps_its_surface_and_its_holes():
    """linked_tori_scan4 at resolution 64: F 0.70 (recall 0.54) before `MLSField.for_grid`,
    0.89 now; the occlusion holes stay open as at the automatic resolution."""
    cloud, truth, _ = load("linked_tori_scan4")
    rec = reconstruct(cloud, resolution=64)
    m = evaluate(rec.mesh, truth, n_samples=50_000)
    assert m["f_score"] >= 0.85 and m["precision"] >= 0.99, m
    samples = field_surface_samples(truth, 40_000, resolution=128, rng=0).points
    d_data, _ = cKDTree(cloud.points).query(samples)
    tau = 0.005 * np.linalg.norm(truth.bounds.size)
    assert (point_mesh_distance(samples[d_data > 0.15], rec.mesh).distance < tau).mean() < 0.01
