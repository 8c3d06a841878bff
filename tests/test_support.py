"""Curvature-limited support (`reconstruction.bandwidth`): the quadric fits, the n* rule and its
effect on the non-uniform ellipsoid."""
import json
from pathlib import Path

import numpy as np
import pytest

from reconstruction.io import read_cloud
from reconstruction.metrics import evaluate
from reconstruction.scanner import sample_surface
from reconstruction.shapes import get_shape
from reconstruction.bandwidth import (BIAS_CALIBRATION, KERNEL_MOMENTS, curvature_support_points,
                                    local_quadrics)

SAMPLES = Path(__file__).resolve().parents[1] / "sample_clouds"


def test_quadric_fit_recovers_sphere_curvature():
    # Outward normals: z = -(u^2 + v^2) / (2R) locally, mean curvature -1/R in the fit's sign.
    for radius in (0.5, 2.0):
        c = sample_surface(get_shape("sphere", radius=radius), 20_000, rng=3)
        sigma, curv, var, area, _ = local_quadrics(c.points, c.normals)
        assert np.median(curv) == pytest.approx(-1.0 / radius, rel=0.03)
        assert np.median(sigma) < 1e-3 * radius  # a sphere is a quadric up to 4th order
        assert np.median(area) == pytest.approx(4 * np.pi * radius ** 2 / 20_000, rel=0.15)
        # Flipping the normals flips the curvature, not its size.
        _, curv2, _, _, _ = local_quadrics(c.points, -c.normals)
        np.testing.assert_allclose(curv2, -curv, rtol=1e-6, atol=1e-9)


def test_quadric_residual_is_the_noise_and_noise_is_not_curvature():
    rng = np.random.default_rng(0)
    xy = rng.uniform(-1, 1, (20_000, 2))
    spacing = np.sqrt(4.0 / 20_000)
    noise = 0.3 * spacing
    p = np.column_stack([xy, rng.normal(0, noise, len(xy))])
    nrm = np.tile([0.0, 0.0, 1.0], (len(p), 1))
    sigma, curv, var, _, _ = local_quadrics(p, nrm)
    inner = np.abs(xy).max(axis=1) < 0.9
    assert np.median(sigma[inner]) == pytest.approx(noise, rel=0.1)
    # The spread of the fitted H is the fit's own variance estimate: E[H^2] = var(H) on a plane.
    assert np.mean(curv[inner] ** 2) == pytest.approx(np.mean(var[inner]), rel=0.15)
    # Hence n* on a noisy plane is unbounded almost everywhere: no curvature limits it.
    nstar = curvature_support_points(p, nrm)
    assert np.median(nstar[inner]) > 1000


def test_nstar_follows_the_bias_variance_balance():
    """On a noisy sphere n* is the minimiser of (c H m2 A n / 2pi)^2 + sigma^2 / (eta n) with
    the true H, sigma and area per point; and it falls as the sampling gets sparser."""
    m2, eta = KERNEL_MOMENTS["wendland"]
    out = []
    for n_points in (3000, 12_000):
        area = 4 * np.pi / n_points
        sigma = 0.15 * np.sqrt(area)
        c = sample_surface(get_shape("sphere"), n_points, noise=sigma, rng=5)
        nstar = np.median(curvature_support_points(c.points, c.normals))
        bias = BIAS_CALIBRATION * 1.0 * m2 * area / (2 * np.pi)
        expect = (sigma ** 2 / (2 * eta * bias ** 2)) ** (1 / 3)
        assert nstar == pytest.approx(expect, rel=0.1), (n_points, nstar, expect)
        out.append(nstar)
    assert out[0] < out[1]


@pytest.mark.slow
def test_ellipsoid_sparse_tip_gets_a_smaller_support_and_a_better_surface(monkeypatch):
    """The non-uniform ellipsoid (10x density from -x to +x): its sparse, curved -x tip gets
    fewer support points, and the surface is closer to the truth than with the count rule
    alone (measured 0.00088 -> 0.00074 Chamfer; here at least 10 % lower)."""
    import reconstruction.pipeline as pl

    side = json.loads((SAMPLES / "ellipsoid_density.json").read_text())
    truth = get_shape(side["shape"], **side["params"])
    cloud = read_cloud(SAMPLES / "ellipsoid_density.xyz")
    g = truth.gradient(cloud.points)
    nstar = curvature_support_points(cloud.points, g / np.linalg.norm(g, axis=1, keepdims=True))
    x = cloud.points[:, 0]
    assert np.median(nstar[x < -0.9]) < 20  # below the 30 of the count rule: the limit binds
    assert np.median(nstar[np.abs(x) < 0.2]) > 30  # ... and leaves the flatter middle alone
    with_rule = evaluate(pl.reconstruct(cloud, resolution=128).mesh, truth, n_samples=40_000)
    without = evaluate(pl.reconstruct(cloud, resolution=128, curvature_support=False).mesh, truth, n_samples=40_000)
    assert with_rule["chamfer"] < 0.9 * without["chamfer"], (with_rule, without)
    assert with_rule["f_score"] >= without["f_score"] - 1e-4


@pytest.mark.slow
@pytest.mark.parametrize("shape", ["sphere", "torus"])
def test_coarse_clean_clouds_gain_and_stay_watertight(shape, monkeypatch):
    """3000 clean points: the sampling is coarse for the curvature, the count rule's 30
    points reach far and the planar fit shrinks the surface (measured: Chamfer -40 % on the
    sphere, -41 % on the torus with the limit). The mesh stays watertight."""
    import reconstruction.pipeline as pl
    from reconstruction.cloud import PointCloud

    truth = get_shape(shape)
    cloud = PointCloud(sample_surface(truth, 3000, rng=4).points)
    rec = pl.reconstruct(cloud)
    with_rule = evaluate(rec.mesh, truth, n_samples=40_000)
    assert rec.stats["watertight"], rec.stats
    assert rec.stats["support_points"] < 30
    without = evaluate(pl.reconstruct(cloud, curvature_support=False).mesh, truth, n_samples=40_000)
    assert with_rule["chamfer"] < 0.75 * without["chamfer"], (with_rule, without)
    assert with_rule["hausdorff"] < without["hausdorff"]
