"""The committed sample clouds: files and sidecars agree, points lie on their true shapes, one remakes bit for bit."""
import json
import os
from pathlib import Path

import numpy as np
import pytest

from reconstruction.io import read_cloud
from reconstruction.shapes import get_shape

FOLDER = Path(__file__).resolve().parent.parent / "sample_clouds"
SIDECARS = sorted(FOLDER.glob("*.json"))
NAMES = [p.stem for p in SIDECARS]


def _side(name):
    return json.loads((FOLDER / f"{name}.json").read_text())


def _distance(field, p):
    """First-order distance |f| / |grad f| to the zero set (exact for SDFs, O(d^2) error otherwise)."""
    return np.abs(field.value(p)) / np.linalg.norm(field.gradient(p), axis=1)


def test_the_ten_samples_are_there():
    want = {"sphere_noisy", "torus", "cube_minus_sphere", "metaball_blob", "superellipsoid", "thin_plate",
            "close_spheres", "ellipsoid_density", "sphere_outliers", "linked_tori_scan4"}
    assert want <= set(NAMES)
    assert (FOLDER / "make_samples.py").is_file() and (FOLDER / "README.md").is_file()


@pytest.mark.parametrize("name", NAMES)
def test_files_match_their_sidecar(name):
    side = _side(name)
    ply, xyz = FOLDER / side["files"]["ply"], FOLDER / side["files"]["xyz"]
    assert ply.stat().st_size <= 2_000_000 and xyz.stat().st_size <= 2_000_000
    cloud = read_cloud(str(ply))
    assert len(cloud) == side["n_points"] and 10_000 <= len(cloud) <= 30_000
    assert (cloud.normals is not None) == side["normals"]
    assert ply.read_bytes().startswith(b"ply\nformat binary_little_endian 1.0\n")
    text = read_cloud(str(xyz))
    assert text.normals is None
    assert np.array_equal(text.points, cloud.points)  # %.17g round-trips doubles exactly
    for key in ("shape", "params", "sampler", "sampler_params", "seed", "spacing", "command", "description"):
        assert key in side, key


@pytest.mark.parametrize("name", NAMES)
def test_points_lie_within_4_sigma_of_their_true_surface(name):
    side = _side(name)
    field = get_shape(side["shape"], **side["params"])
    cloud = read_cloud(str(FOLDER / side["files"]["ply"]))
    inlier = np.ones(len(cloud), dtype=bool)
    inlier[side.get("outlier_indices", [])] = False
    d = _distance(field, cloud.points[inlier])
    sigma = side["sampler_params"]["noise"]
    if sigma == 0:
        assert d.max() < 1e-7
    elif side["sampler"] == "scan":
        # Range noise runs along the ray: the offset from the surface is |noise cos(incidence)| <= |noise|.
        assert np.count_nonzero(d > 4 * sigma) <= 10 and d.max() < 6 * sigma
        assert 0.3 < np.sqrt(np.mean(d ** 2)) / sigma < 1.0
    else:
        # P(|z| > 4) = 6.3e-5 per point: about 1.3 of 20 000; allow 10, none past 6 sigma.
        assert np.count_nonzero(d > 4 * sigma) <= 10 and d.max() < 6 * sigma
        assert 0.9 < np.sqrt(np.mean(d ** 2)) / sigma < 1.1
    if cloud.normals is not None:
        n_true = field.normal(cloud.points[inlier])
        # Noise moves a point off the surface, so the normal there is close to, not equal to, the true one.
        assert np.min(np.einsum("ij,ij->i", n_true, cloud.normals[inlier])) > 0.9


def test_outliers_are_exactly_two_percent_and_inside_the_box():
    side = _side("sphere_outliers")
    cloud = read_cloud(str(FOLDER / "sphere_outliers.ply"))
    idx = np.array(side["outlier_indices"])
    assert idx.size == round(0.02 * len(cloud)) == 400 and np.unique(idx).size == idx.size
    out = cloud.points[idx]
    assert np.all(np.abs(out) <= 1.0)
    # Uniform in the cube, so most are far from the unit sphere (which a 4-sigma band would hold).
    assert np.count_nonzero(np.abs(np.linalg.norm(out, axis=1) - 1) > 0.02) > 350


def test_thin_plate_and_close_spheres_are_as_thin_as_promised():
    plate = _side("thin_plate")
    assert 2.3 < plate["params"]["thickness"] / plate["spacing"] < 2.7
    shells = _side("close_spheres")
    assert 2.8 < shells["params"]["gap"] / shells["spacing"] < 3.2
    # Both sheets are sampled, in the ratio of their areas (binomial, 4 sd).
    cloud = read_cloud(str(FOLDER / "close_spheres.ply"))
    r = np.linalg.norm(cloud.points, axis=1)
    inner = r < 1 - shells["params"]["gap"] / 2
    n, r_in = len(cloud), 1 - shells["params"]["gap"]
    p = r_in ** 2 / (1 + r_in ** 2)
    assert abs(inner.sum() - n * p) < 4 * np.sqrt(n * p * (1 - p))


def test_density_cloud_is_denser_towards_plus_x():
    cloud = read_cloud(str(FOLDER / "ellipsoid_density.ply"))
    x = cloud.points[:, 0]
    # Mirror-image bands of the ellipsoid have equal area, so their count ratio is the density ratio.
    lo = np.count_nonzero(x < -0.5)
    hi = np.count_nonzero(x > 0.5)
    mid_lo = np.count_nonzero((x > -0.5) & (x < 0))
    mid_hi = np.count_nonzero((x > 0) & (x < 0.5))
    # The density 0.55 + 0.45 x (0.1 at x = -1, 1 at x = 1) of mirror points x, -x has the ratio
    # (0.55 + 0.45 x) / (0.55 - 0.45 x): 2.38 at x = 0.5, 10 at x = 1, so the bands' ratio lies between.
    assert 2.38 < hi / lo < 10
    assert mid_hi > mid_lo


def test_range_scan_points_are_visible_from_their_viewpoint():
    side = _side("linked_tori_scan4")
    sp = side["sampler_params"]
    eyes = np.array(sp["viewpoints"])
    assert eyes.shape == (4, 3) and sum(sp["points_per_view"]) == side["n_points"]
    cloud = read_cloud(str(FOLDER / "linked_tori_scan4.ply"))
    view = np.repeat(np.arange(4), sp["points_per_view"])
    # Every third point keeps the brute-force march cheap; each view still has over 800.
    e, p = eyes[view][::3], cloud.points[::3]
    field = get_shape(side["shape"], **side["params"])  # a union of rigidly moved torus SDFs: a distance
    # The segment from the scanner to 0.05 before the point stays outside the solid, up to the range noise;
    # an occluder (a tube 0.5 thick) would push f to -0.25.
    length = np.linalg.norm(p - e, axis=1)
    u = np.linspace(0.0, 1.0, 120)[None, :] * (1 - 0.05 / length)[:, None]
    seg = e[:, None, :] + u[..., None] * (p - e)[:, None, :]
    f = field.value(seg.reshape(-1, 3)).reshape(len(p), -1)
    assert f.min() > -5 * sp["noise"]
    # Every view contributes and sees only its front side (normals at grazing hits may tilt by the noise).
    to_eye = (e - p) / length[:, None]
    assert np.einsum("ij,ij->i", field.normal(p), to_eye).min() > -0.2
    assert np.quantile(np.einsum("ij,ij->i", field.normal(p), to_eye), 0.01) > 0.0


def test_one_cloud_remakes_bit_for_bit_from_its_sidecar(tmp_path, monkeypatch):
    from reconstruction.cli import main

    side = _side("sphere_noisy")
    assert side["command"][:2] == ["recon", "sample"]
    monkeypatch.chdir(tmp_path)
    assert main(side["command"][1:]) == 0
    assert (tmp_path / side["file"]).read_bytes() == (FOLDER / side["files"]["ply"]).read_bytes()


def test_make_samples_remakes_a_scan_with_its_sidecar(tmp_path):
    import importlib.util

    spec = importlib.util.spec_from_file_location("make_samples", FOLDER / "make_samples.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    sample = next(s for s in mod.SAMPLES if s.name == "linked_tori_scan4")
    side = mod.make(sample, folder=str(tmp_path))
    for kind in ("ply", "xyz"):
        assert (tmp_path / side["files"][kind]).read_bytes() == (FOLDER / side["files"][kind]).read_bytes()
    committed = _side("linked_tori_scan4")
    assert side == committed
    assert os.path.basename(side["file"]) == "linked_tori_scan4.ply"


@pytest.mark.slow
def test_every_cloud_remakes_bit_for_bit(tmp_path):
    """All ten through make_samples (about 20 s): a change in the sampler, marching cubes, a primitive or the
    PLY writer that moves any point shows up here; then run make_samples.py and commit the new clouds."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("make_samples", FOLDER / "make_samples.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    stale = []
    for sample in mod.SAMPLES:
        side = mod.make(sample, folder=str(tmp_path))
        if (tmp_path / side["files"]["ply"]).read_bytes() != (FOLDER / side["files"]["ply"]).read_bytes():
            stale.append(sample.name)
    assert not stale, f"sample clouds out of date: {stale}"
