"""Open boundaries (issue 11 §3, `MLSField.rim`): a rim point is found from the angular gap of
its neighbours on its tangent plane, and the field ends just past it; closed surfaces have no
rim, so their meshes stay watertight."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from reconstruction.io import read_cloud
from reconstruction.mls import rim_directions
from reconstruction.pipeline import build_field

SAMPLES = Path(__file__).resolve().parent.parent / "sample_clouds"


def _jittered_square(n: int = 50, jitter: float = 0.1, seed: int = 0):
    """n x n points on [-1, 1]^2 (z = 0), each moved by up to `jitter` x the step."""
    rng = np.random.default_rng(seed)
    step = 2.0 / (n - 1)
    u, v = np.meshgrid(np.linspace(-1, 1, n), np.linspace(-1, 1, n))
    uv = np.c_[u.ravel(), v.ravel()] + rng.uniform(-jitter, jitter, (n * n, 2)) * step
    return np.c_[uv, np.zeros(n * n)], step


@pytest.mark.parametrize("flip", [False, True])
def test_the_rim_of_a_square_is_found_and_points_outward(flip):
    p, step = _jittered_square()
    normals = np.tile([0.0, 0.0, -1.0 if flip else 1.0], (len(p), 1))
    direction, tau = rim_directions(p, normals, 4.0 * step)
    rim = np.isfinite(tau)
    cheb = np.abs(p[:, :2]).max(axis=1)
    assert rim[cheb > 1 - 0.5 * step].all()      # the outer row, corners included
    assert not rim[cheb < 1 - 0.5 * step].any()  # and nothing inside it
    # Along the edge x = +1 (away from the corners) the direction is +x, the end about a step.
    edge = (p[:, 0] > 1 - 0.5 * step) & (np.abs(p[:, 1]) < 1 - 2 * step)
    assert (direction[edge, 0] > 0.98).all()
    np.testing.assert_allclose(np.linalg.norm(direction[rim], axis=1), 1.0, atol=1e-12)
    assert 0.8 * step < np.median(tau[rim]) < 1.05 * step
    # Off the rim the direction is zero and the end infinite.
    assert (direction[~rim] == 0).all() and np.isinf(tau[~rim]).all()


@pytest.mark.parametrize("name", ["sphere_noisy", "torus", "ellipsoid_density", "superellipsoid", "metaball_blob",
                                  "close_spheres"])
def test_a_closed_surface_has_no_rim(name):
    """No point of a closed sample cloud is taken for a rim point. Within one support radius
    (RIM_SUPPORTS = 1) the densest points of torus, ellipsoid_density and superellipsoid had
    11, 8 and 6 gaps over 150 degrees, and their meshes holes; within 2, none."""
    field = build_field(read_cloud(SAMPLES / f"{name}.xyz")).field
    assert np.isinf(field.rim[1]).all(), int(np.isfinite(field.rim[1]).sum())


def test_a_thin_wall_and_a_crease_are_no_rim():
    """Two sheets 0.3 steps apart (the other side of a thin wall, opposite normals) and a
    right-angled crease: the neighbours across, projected on the tangent plane, fill the
    gap; only the sheets' own outer rows are rims."""
    p, step = _jittered_square(30)
    top = p + [0, 0, 0.15 * step]
    bottom = p - [0, 0, 0.15 * step]
    pts = np.vstack([top, bottom])
    nrm = np.vstack([np.tile([0, 0, 1.0], (len(p), 1)), np.tile([0, 0, -1.0], (len(p), 1))])
    _, tau = rim_directions(pts, nrm, 4.0 * step)
    cheb = np.abs(pts[:, :2]).max(axis=1)
    assert not np.isfinite(tau[cheb < 1 - 0.5 * step]).any()
    # A crease: the square folded at x = 0 (the half x > 0 turned down by 90 degrees).
    left = p[p[:, 0] <= 0]
    right = p[p[:, 0] > 0]
    down = np.c_[np.zeros(len(right)), right[:, 1], -right[:, 0]]
    pts = np.vstack([left, down])
    nrm = np.vstack([np.tile([0, 0, 1.0], (len(left), 1)), np.tile([1.0, 0, 0], (len(down), 1))])
    _, tau = rim_directions(pts, nrm, 4.0 * step)
    near = (np.abs(pts[:, 0]) < 2 * step) & (pts[:, 2] > -2 * step) & (np.abs(pts[:, 1]) < 1 - 2 * step)
    assert near.sum() > 50 and not np.isfinite(tau[near]).any()


def test_a_void_inside_a_surface_is_no_rim():
    """A hole 14 nearest-point distances across cut into a clean unit sphere: seen from one point
    of its edge its 32 nearest leave a gap over 150 degrees (seeds 0-3: one such point each), but
    a lone rim point is no open boundary (RIM_CHAIN: an open boundary is a line of them) and is
    dropped; the square's rim, a line of rim points, stays (above)."""
    from scipy.spatial import cKDTree

    for seed in range(4):
        rng = np.random.default_rng(seed)
        p = rng.normal(size=(20000, 3))
        p /= np.linalg.norm(p, axis=1, keepdims=True)
        nn = np.median(cKDTree(p).query(p, k=2)[0][:, 1])
        p = p[np.linalg.norm(p - [0, 0, 1], axis=1) > 7 * nn]
        radius = np.full(len(p), 20 * nn)
        assert np.isfinite(rim_directions(p, p, radius, chain=0)[1]).sum() == 1
        direction, tau = rim_directions(p, p, radius)
        assert np.isinf(tau).all() and (direction == 0).all()
