"""Degenerate clouds (issue 10): points that span no surface (one point, a line, a strip narrower
than the finest grid, a float64 grid too coarse) are refused with DegenerateCloudError, and any
finite float64 coordinates either reconstruct or are refused with a clear message."""
import numpy as np
import pytest

from reconstruction.cloud import PointCloud
from reconstruction.errors import DegenerateCloudError, ReconstructionError, TooFewPointsError
from reconstruction.pipeline import reconstruct
from reconstruction.preprocess import preprocess


def sphere_points(n=1500, seed=0):
    p = np.random.default_rng(seed).normal(size=(n, 3))
    return p / np.linalg.norm(p, axis=1, keepdims=True)


def line_points(n=1000, noise=0.0, seed=1):
    """`n` points along a segment of length |(1, 2, 3)| = 3.74, with Gaussian noise of `noise`
    times that length across."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0.0, 1.0, n)[:, None] * np.array([[1.0, 2.0, 3.0]])
    return t + noise * np.sqrt(14.0) * rng.normal(size=t.shape)


def test_all_one_point_is_refused_as_no_surface():
    # Before: TooFewPointsError "got 1 distinct points"; the cloud is no surface, whatever its size.
    with pytest.raises(DegenerateCloudError, match=r"^the points span no surface: all 1000 points are one point "
                                                   r"\[1.5, -2.0, 3.0\]; a reconstruction needs at least 10 "
                                                   r"distinct points$"):
        reconstruct(PointCloud(np.tile([1.5, -2.0, 3.0], (1000, 1))))
    with pytest.raises(TooFewPointsError, match="got 2"):  # two distinct points are too few, not one point
        reconstruct(PointCloud(np.repeat([[0.0, 0, 0], [1, 1, 1]], 500, axis=0)))
    assert issubclass(DegenerateCloudError, ReconstructionError)


@pytest.mark.parametrize("noise", [0.0, 1e-9, 1e-5, 1e-3])
def test_points_on_a_line_are_refused_with_or_without_noise(noise):
    # Before: the exact line was refused (rank test at 1e-6), but noise of 1e-5 of the length
    # 'succeeded' with a mesh of 18 triangles, 1e-3 with one of 374.
    with pytest.raises(DegenerateCloudError, match=r"^the points span no surface: they lie on a line \(principal "
                                                   r"extents .* fewer than 2 across their width\)$"):
        reconstruct(PointCloud(line_points(noise=noise)))


def test_a_strip_narrower_than_the_finest_grid_is_a_line():
    rng = np.random.default_rng(2)
    strip = np.c_[rng.uniform(size=20_000), 5e-4 * rng.uniform(size=20_000), np.zeros(20_000)]
    with pytest.raises(DegenerateCloudError, match=r"they lie on a line .*narrower than 0.001 of their length"):
        preprocess(PointCloud(strip))
    wide = strip * [1.0, 100.0, 1.0]  # 5e-2 of its length, 200 points across: a surface
    assert len(preprocess(PointCloud(wide)).kept) > 19_000


def _oblique_square():
    rng = np.random.default_rng(3)
    uv = rng.uniform(-1, 1, size=(2000, 2))
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))  # an oblique plane through (5, -2, 7)
    return uv @ q[:2] + [5.0, -2.0, 7.0], q[2]


def test_planes_are_surfaces_and_still_reconstruct():
    plane, normal = _oblique_square()
    rec = reconstruct(PointCloud(plane), resolution=32)
    assert rec.mesh.area > 4.0 * 0.98  # the whole 2 x 2 square, no holes
    assert np.abs((rec.mesh.vertices - [5.0, -2.0, 7.0]) @ normal).max() < 0.05


@pytest.mark.parametrize("resolution", [32, 64, "auto"])
def test_an_open_square_stops_at_its_rim(resolution):
    """The surface ends about half a sample spacing past the data's rim (`MLSField.rim`),
    whatever the grid: area at most (2 + spacing)^2, spacing = sqrt(4 / 2000) = 0.045, and not
    more than a thin strip less than 4. Before: 4.48, 4.75 and 4.65 at 32, 64 and the automatic
    131 cells (the surface went on up to a support radius past the rim); now 3.99, 4.03, 4.04."""
    plane, _ = _oblique_square()
    rec = reconstruct(PointCloud(plane), resolution=resolution)
    spacing = np.sqrt(4.0 / len(plane))
    assert 4.0 - 0.15 < rec.mesh.area < (2.0 + spacing) ** 2


@pytest.mark.parametrize("scale", [1e308, 1.7e308])
def test_coordinates_near_the_float64_limit_are_refused(scale):
    # Before: 'succeeded' with NaN vertices (the extent hi - lo overflowed to inf).
    with pytest.raises(DegenerateCloudError, match=r"^the coordinates are too large for float64 arithmetic: they run "
                                                   r"from -.*e\+308 to .*e\+30\d, past 1.12e\+307 .*scale the cloud "
                                                   r"down"):
        reconstruct(PointCloud(sphere_points() * scale))
    tiny_far = sphere_points() * 1e292 + 1e308  # before: "got 7 distinct points"
    with pytest.raises(DegenerateCloudError, match="too large for float64 arithmetic"):
        reconstruct(PointCloud(tiny_far))


def test_a_cloud_on_a_coarse_float64_grid_is_refused():
    # Before: 5e-324 x a sphere (27 representable positions) 'succeeded' with 488 faces.
    with pytest.raises(DegenerateCloudError, match=r"^the points span no surface at float64 precision: their extent "
                                                   r"9.88e-324 is 2 steps of 4.94e-324 .*fewer than 1000"):
        reconstruct(PointCloud(sphere_points() * 5e-324))
    # A 2e-3 wide cloud at 1e12 sits on a grid of 1.2e-4 (16 steps across); at 1e9, 1.7e4 steps.
    with pytest.raises(DegenerateCloudError, match=r"extent 0.00195 is 16 steps of 0.000122 .*magnitude 1e\+12"):
        preprocess(PointCloud(sphere_points() * 1e-3 + 1e12))
    assert len(preprocess(PointCloud(sphere_points() * 1e-3 + 1e9)).kept) == 1500


def test_far_points_are_dropped_and_the_rest_keeps_its_frame():
    """One point at 1e300 (or at -1.7e308, or several) among unit-scale points: dropped as gross
    outliers before any squared distance is taken, and the others' canonical frame is exactly
    the one they have alone (the bounding box frame is not squashed by the far point)."""
    p = sphere_points(600, seed=4)
    alone = preprocess(PointCloud(p))
    for far in ([[1e300, 0.0, 0.0]], [[-1.7e308, 1.7e308, 0.0]], [[1e300, 1e300, 1e300], [0.0, -1e300, 5.0]]):
        got = preprocess(PointCloud(np.vstack([p[:17], far, p[17:]])))
        assert len(got.kept) == 600
        np.testing.assert_array_equal(got.cloud.points, alone.cloud.points)
        assert (got.scale, got.center.tolist()) == (alone.scale, alone.center.tolist())
    with pytest.raises(DegenerateCloudError, match=r"^1 of the points lie more than 1e\+06 times the cloud's "
                                                   r"median radius .*\(point 17 at \[1e\+300, 0.0, 0.0\]\)"):
        preprocess(PointCloud(np.vstack([p[:17], [[1e300, 0.0, 0.0]], p[17:]])), outlier_filter=False)


@pytest.mark.parametrize("scale", [1e-318, 1e-300, 1e300])
def test_tiny_and_huge_scales_give_the_canonical_cloud_of_scale_one(scale):
    """The canonical frame makes the scale irrelevant: from subnormal coordinates (1e-318) to
    1e300 the same points come out (to rounding), so the mesh is the same (test_pipeline checks
    the meshes at 1e-300 and 1e300)."""
    p = sphere_points(800, seed=5)
    ref = preprocess(PointCloud(p))
    got = preprocess(PointCloud(p * scale))
    np.testing.assert_array_equal(got.kept, ref.kept)
    np.testing.assert_allclose(got.cloud.points, ref.cloud.points, rtol=0, atol=1e-12 if scale > 1e-308 else 1e-5)


def test_non_finite_coordinates_name_the_row():
    p = sphere_points(50)
    for bad in (np.nan, np.inf, -np.inf):
        q = p.copy()
        q[7, 1] = bad
        with pytest.raises(ValueError, match="points must be finite, got NaN or inf in row 7"):
            reconstruct(PointCloud(q))
