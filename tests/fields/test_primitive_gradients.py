"""Every analytic primitive's gradient against central differences of its value, and its orientation."""
import zlib

import numpy as np
import pytest
from numpy.testing import assert_allclose

from reconstruction.fields import (AABB, Quadric, Ratioquadric, Superellipsoid, Superhyperboloid, Supertoroid, Torus,
                                   cone, cylinder, ellipsoid, hyperboloid, paraboloid, sphere)


def _general_quadric():
    M = np.random.default_rng(11).normal(size=(4, 4))
    return Quadric(M + M.T, bounds=AABB(-np.ones(3), np.ones(3)))


PRIMITIVES = {
    "sphere": lambda: sphere(0.8, center=(0.1, -0.2, 0.3)),
    "ellipsoid": lambda: ellipsoid((1.0, 0.5, 0.7), center=(0.2, 0.0, -0.1)),
    "cylinder": lambda: cylinder(0.6),
    "cone": lambda: cone(0.7),
    "paraboloid": lambda: paraboloid(),
    "hyperboloid1": lambda: hyperboloid(sheets=1),
    "hyperboloid2": lambda: hyperboloid(sheets=2),
    "quadric": _general_quadric,
    "torus": lambda: Torus(1.0, 0.3, center=(0.1, 0.2, -0.3)),
    "superellipsoid-round": lambda: Superellipsoid((1.0, 0.7, 0.5), (2.5, 3.0, 4.0)),
    "superellipsoid-star": lambda: Superellipsoid((1.0, 1.0, 1.0), (0.6, 0.8, 1.0)),
    "superhyperboloid": lambda: Superhyperboloid((1.0, 0.8, 1.2), (3.0, 2.5, 1.5)),
    "supertoroid": lambda: Supertoroid((1.0, 0.8, 0.6), (2.5, 3.0, 2.0), q=0.4, r=2.5, d=1.0, e=0.4),
    "ratioquadric-bulge": lambda: Ratioquadric((1.0, 0.8, 0.6), (3.0, 2.0, 4.0)),
    "ratioquadric-pinch": lambda: Ratioquadric((1.0, 1.0, 1.0), (0.5, 0.3, 0.8)),
}


def _sample(field, n, rng):
    """Points in (and a little beyond) the bounds, kept 0.03 away from the coordinate planes through
    the shape's centre, where |x|^p and |x| have their kinks and differences are not derivatives."""
    b = field.bounds
    p = b.lo - 0.2 * b.size + rng.random((4 * n, 3)) * 1.4 * b.size
    centre = getattr(field, "center", np.zeros(3))
    keep = (np.abs(p - centre) > 0.03).all(axis=1)
    return p[keep][:n]


@pytest.mark.parametrize("name", sorted(PRIMITIVES))
def test_gradient_matches_central_differences(name):
    field = PRIMITIVES[name]()
    rng = np.random.default_rng(zlib.crc32(name.encode()))
    p = _sample(field, 400, rng)
    if name == "torus":  # off the axis and the core circle, where the distance has its ridges
        q = p - field.center
        rho = np.hypot(q[:, 0], q[:, 1])
        p = p[(rho > 0.03) & (np.hypot(rho - field.R, q[:, 2]) > 0.03)]
    if name.startswith("ratioquadric"):  # away from the clamp |x/a| = 1 (C^1 only, second derivative jumps)
        u = np.abs(p / field.semi_axes)
        p = p[(np.abs(u - 1.0) > 1e-3).all(axis=1)]
    h = 1e-6
    num = np.empty_like(p)
    for k in range(3):
        e = np.zeros(3)
        e[k] = h
        num[:, k] = (field.value(p + e) - field.value(p - e)) / (2 * h)
    g = field.gradient(p)
    scale = np.maximum(np.linalg.norm(g, axis=1, keepdims=True), 1.0)
    assert p.shape[0] > 200
    # Central differences err by O(h^2 f''') + O(eps |f| / h): 1e-6 relative covers both here.
    assert_allclose(g / scale, num / scale, rtol=0, atol=2e-6)


@pytest.mark.parametrize("name", sorted(PRIMITIVES))
def test_gradient_points_outward(name):
    """Stepping along +gradient from a point near the surface increases f (outside is f > 0)."""
    field = PRIMITIVES[name]()
    rng = np.random.default_rng(5)
    p = _sample(field, 2000, rng)
    g = field.gradient(p)
    n = np.linalg.norm(g, axis=1)
    ok = n > 1e-3
    step = 1e-5 * g[ok] / n[ok, None]
    assert ok.sum() > 1000
    assert (field.value(p[ok] + step) > field.value(p[ok])).all()


@pytest.mark.parametrize("name", ["superellipsoid-star", "ratioquadric-pinch", "supertoroid"])
def test_gradient_is_finite_on_the_coordinate_planes(name):
    field = PRIMITIVES[name]()
    p = np.array([[0.0, 0.3, 0.2], [0.4, 0.0, 0.1], [0.2, 0.3, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.1]])
    g = field.gradient(p)
    assert np.isfinite(g).all()
    assert g[0, 0] == 0.0 and g[1, 1] == 0.0 and g[2, 2] == 0.0
