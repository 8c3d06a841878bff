"""Tests of the virtual scanners: exact positions, noise scale, area-uniformity, outliers, range-scan visibility."""
import numpy as np
import pytest
from numpy.testing import assert_allclose
from scipy import stats

from reconstruction.errors import EmptySurfaceError
from reconstruction.fields.base import AABB, Field
from reconstruction.scanner import density_from_spec, orbit_viewpoints, sample_surface, scan


# ---------------------------------------------------------------- exact distance fields (ground truth)

class SphereSDF(Field):
    def __init__(self, r=1.0, c=(0.0, 0.0, 0.0), offset=0.0):
        self.r, self.c, self.offset = r, np.asarray(c, float), offset
        self.bounds = AABB(self.c - r, self.c + r)
        self.lipschitz = 1.0

    def _value(self, p):
        return np.linalg.norm(p - self.c, axis=1) - self.r + self.offset

    def _gradient(self, p):
        d = p - self.c
        return d / np.linalg.norm(d, axis=1, keepdims=True)


class TorusSDF(Field):
    def __init__(self, R=1.0, r=0.3):
        self.R, self.r = R, r
        self.bounds = AABB(np.array([-R - r, -R - r, -r]), np.array([R + r, R + r, r]))
        self.lipschitz = 1.0

    def _value(self, p):
        q = np.hypot(p[:, 0], p[:, 1]) - self.R
        return np.hypot(q, p[:, 2]) - self.r


class BoxSDF(Field):
    def __init__(self, half):
        self.half = np.asarray(half, float)
        self.bounds = AABB(-self.half, self.half)

    def _value(self, p):
        q = np.abs(p) - self.half
        return np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(axis=1), 0)


class ShellSDF(Field):
    """Solid between two concentric spheres: both sheets are surfaces."""

    def __init__(self, r_out, r_in):
        self.r_out, self.r_in = r_out, r_in
        self.bounds = AABB(np.full(3, -r_out), np.full(3, r_out))

    def _value(self, p):
        d = np.linalg.norm(p, axis=1)
        return np.maximum(d - self.r_out, self.r_in - d)


RES = 64  # marching-cubes resolution of the candidate mesh; projection makes positions exact anyway


# ---------------------------------------------------------------- sample_surface

def test_samples_lie_exactly_on_surface_with_true_normals():
    s = SphereSDF(1.5, c=(0.2, -0.1, 0.3))
    cloud = sample_surface(s, 3000, rng=0, resolution=RES)
    assert cloud.points.shape == (3000, 3)
    assert np.abs(s.value(cloud.points)).max() < 1e-9
    radial = (cloud.points - s.c) / np.linalg.norm(cloud.points - s.c, axis=1, keepdims=True)
    assert_allclose(cloud.normals, radial, atol=1e-9)
    assert not cloud.meta["outlier_mask"].any()


@pytest.mark.parametrize("field", [SphereSDF(1.0), TorusSDF(1.0, 0.3)], ids=["sphere", "torus"])
def test_noise_is_gaussian_along_normal_within_4_sigma(field):
    sigma = 0.01
    n = 5000
    cloud = sample_surface(field, n, noise=sigma, rng=1, resolution=RES)
    # The SDF value of a point moved by e along the normal is e (|e| < feature size).
    e = field.value(cloud.points)
    assert np.abs(field.value(cloud.meta["surface_points"])).max() < 1e-9
    # P(|z| > 4) = 6.3e-5: expected 0.3 of 5000; 3 would be a 1-in-4000 event.
    assert np.count_nonzero(np.abs(e) > 4 * sigma) <= 2
    # Sample std of n Gaussians has relative sd 1/sqrt(2n) = 1%; allow 5 sd.
    assert abs(e.std() / sigma - 1) < 0.05
    assert abs(e.mean()) < 5 * sigma / np.sqrt(n)
    # Displacement is along the true normal.
    disp = cloud.points - cloud.meta["surface_points"]
    along = np.einsum("ij,ij->i", disp, cloud.normals)
    assert_allclose(np.linalg.norm(disp, axis=1), np.abs(along), atol=1e-12)


def _chi2_bound(dof, p=1e-4):
    return stats.chi2.ppf(1 - p, dof)


def test_sphere_samples_are_area_uniform():
    # Archimedes: a zone between heights z1 < z2 has area 2 pi R (z2 - z1), so 10 equal z-bands
    # times 8 azimuth sectors are 80 cells of equal area.
    n = 16000
    cloud = sample_surface(SphereSDF(1.0), n, rng=2, resolution=RES)
    p = cloud.points
    zb = np.clip(((p[:, 2] + 1) / 2 * 10).astype(int), 0, 9)
    ab = np.clip(((np.arctan2(p[:, 1], p[:, 0]) + np.pi) / (2 * np.pi) * 8).astype(int), 0, 7)
    counts = np.bincount(zb * 8 + ab, minlength=80)
    expected = n / 80
    chi2 = ((counts - expected) ** 2 / expected).sum()
    assert chi2 < _chi2_bound(79)


def test_box_face_counts_proportional_to_face_area():
    half = np.array([1.0, 0.5, 0.25])
    n = 14000
    cloud = sample_surface(BoxSDF(half), n, rng=3, resolution=96)
    p = cloud.points
    assert np.abs(BoxSDF(half).value(p)).max() < 1e-9
    axis = np.argmax(np.abs(p) / half, axis=1)
    face = axis * 2 + (p[np.arange(n), axis] > 0)
    counts = np.bincount(face, minlength=6)
    # Face normal to axis k has area 4 * prod(half) / half[k].
    area = np.repeat(4 * half.prod() / half, 2)
    expected = n * area / area.sum()
    chi2 = ((counts - expected) ** 2 / expected).sum()
    assert chi2 < _chi2_bound(5)


def test_two_sheets_sampled_by_area_without_jumping_the_gap():
    r_in = 0.9
    n = 8000
    cloud = sample_surface(ShellSDF(1.0, r_in), n, rng=4, resolution=96)
    d = np.linalg.norm(cloud.points, axis=1)
    outer = np.abs(d - 1.0) < 1e-9
    inner = np.abs(d - r_in) < 1e-9
    assert np.all(outer | inner)
    # Binomial proportion outer = 1 / (1 + r_in^2); sd of the count sqrt(n p (1 - p)).
    p_out = 1 / (1 + r_in ** 2)
    assert abs(outer.sum() - n * p_out) < 4 * np.sqrt(n * p_out * (1 - p_out))
    # The inner sheet's outward normal points towards the centre (out of the solid shell).
    assert np.all(np.einsum("ij,ij->i", cloud.normals[inner], cloud.points[inner]) < 0)


def test_same_seed_same_cloud_other_seed_other_cloud():
    kw = dict(noise=0.01, outliers=0.05, density=("x", 0.3), resolution=RES)
    a = sample_surface(TorusSDF(), 2000, rng=7, **kw)
    b = sample_surface(TorusSDF(), 2000, rng=np.random.default_rng(7), **kw)
    c = sample_surface(TorusSDF(), 2000, rng=8, **kw)
    assert np.array_equal(a.points, b.points) and np.array_equal(a.normals, b.normals)
    assert np.array_equal(a.meta["outlier_mask"], b.meta["outlier_mask"])
    assert not np.array_equal(a.points, c.points)


@pytest.mark.parametrize("n, frac, k", [(1000, 0.02, 20), (999, 0.1, 100), (50, 0.0, 0), (40, 1.0, 40)])
def test_outlier_count_is_exact_and_outliers_fill_the_box(n, frac, k):
    s = SphereSDF(1.0)
    cloud = sample_surface(s, n, outliers=frac, rng=5, resolution=32)
    mask = cloud.meta["outlier_mask"]
    assert len(cloud) == n and mask.sum() == k
    assert np.abs(s.value(cloud.points[~mask])).max(initial=0.0) < 1e-9
    out = cloud.points[mask]
    assert np.all((out >= s.bounds.lo) & (out <= s.bounds.hi))
    assert_allclose(np.linalg.norm(cloud.normals, axis=1), 1.0, atol=1e-12)


def test_outliers_are_uniform_in_the_box():
    s = SphereSDF(1.0)
    cloud = sample_surface(s, 4000, outliers=1.0, rng=6, resolution=16)
    # Octant counts of a uniform box sample: chi-square with 7 dof.
    octant = ((cloud.points > 0) * [1, 2, 4]).sum(axis=1)
    counts = np.bincount(octant, minlength=8)
    chi2 = ((counts - 500) ** 2 / 500).sum()
    assert chi2 < _chi2_bound(7)


def test_density_ramp_follows_requested_ratio():
    # Uniform area in z on a sphere, density 0.1 -> 1 linearly in z: the CDF of z is known.
    n = 6000
    cloud = sample_surface(SphereSDF(1.0), n, density=("z", 0.1), rng=9, resolution=RES)
    edges = np.linspace(-1, 1, 9)
    u = (edges + 1) / 2
    cdf = (0.1 * u + 0.45 * u ** 2) / 0.55
    expected = n * np.diff(cdf)
    counts = np.histogram(cloud.points[:, 2], edges)[0]
    chi2 = ((counts - expected) ** 2 / expected).sum()
    assert chi2 < _chi2_bound(7)


def test_callable_density_zero_half_gives_no_points_there():
    dens = lambda p: (p[:, 0] > 0).astype(float)  # noqa: E731
    cloud = sample_surface(SphereSDF(1.0), 1000, density=dens, rng=10, resolution=32)
    assert np.all(cloud.points[:, 0] > 0)


def test_zero_points_is_a_valid_request():
    cloud = sample_surface(SphereSDF(1.0), 0, rng=0, resolution=16)
    assert cloud.points.shape == (0, 3) and cloud.normals.shape == (0, 3)


def test_density_spec_ramp_values():
    ramp = density_from_spec((1, 0.25), AABB(np.zeros(3), np.array([1.0, 2.0, 1.0])))
    assert_allclose(ramp(np.array([[0, 0, 0], [0, 1, 0], [0, 2, 0], [0, 5, 0]], float)), [0.25, 0.625, 1, 1])
    assert density_from_spec(None, AABB(np.zeros(3), np.ones(3))) is None


@pytest.mark.parametrize("kwargs, exc, match", [
    (dict(field="sphere"), TypeError, "field must be a Field"),
    (dict(n=-1), ValueError, "n must be >= 0"),
    (dict(n=2.5), TypeError, "n must be an integer"),
    (dict(n=10.0), TypeError, "n must be an integer, got float"),
    (dict(n=True), TypeError, "n must be an integer, got bool"),
    (dict(noise=-0.1), ValueError, "noise must be finite and >= 0"),
    (dict(outliers=1.5), ValueError, r"outliers must be in \[0, 1\]"),
    (dict(resolution=1), ValueError, "resolution must be >= 2"),
    (dict(resolution=-1), ValueError, "resolution must be >= 2, got -1"),
    (dict(resolution=16.0), TypeError, "resolution must be an integer, got float"),
    (dict(density=("w", 0.5)), ValueError, "density axis must be one of"),
    (dict(density=("x", 2.0)), ValueError, r"density min_ratio must be in \(0, 1\]"),
    (dict(density=("x", 0.0)), ValueError, "density min_ratio must be finite and > 0"),
    (dict(density="uniform"), TypeError, "density must be None, a callable or a pair"),
    (dict(density=lambda p: np.ones(3)), ValueError, r"density must return shape"),
    (dict(density=lambda p: -np.ones(len(p))), ValueError, "density must return finite values >= 0"),
    (dict(density=lambda p: np.zeros(len(p))), ValueError, "density must be > 0 somewhere"),
])
def test_sample_surface_rejects_bad_arguments(kwargs, exc, match):
    args = dict(field=SphereSDF(1.0), n=10, resolution=16)
    args.update(kwargs)
    field, n = args.pop("field"), args.pop("n")
    with pytest.raises(exc, match=match):
        sample_surface(field, n, **args)


def test_field_without_surface_raises_empty_surface():
    with pytest.raises(EmptySurfaceError, match="surface"):
        sample_surface(SphereSDF(1.0, offset=5.0), 10, resolution=16)


# ---------------------------------------------------------------- orbit viewpoints

def test_orbit_viewpoints_circle_the_centre():
    b = AABB(np.array([0.0, 0, 0]), np.array([2.0, 2, 2]))
    v = orbit_viewpoints(b, 4, elevation=30.0, distance=5.0)
    assert_allclose(np.linalg.norm(v - 1.0, axis=1), 5.0)
    assert_allclose(v[:, 2] - 1.0, 5.0 * np.sin(np.deg2rad(30.0)))
    assert_allclose(v[0, :2], [1 + 5 * np.cos(np.deg2rad(30)), 1.0])
    with pytest.raises(ValueError, match="k must be >= 1, got 0"):
        orbit_viewpoints(b, 0)
    with pytest.raises(ValueError, match="k must be >= 1, got -1"):
        orbit_viewpoints(b, -1)
    with pytest.raises(TypeError, match="k must be an integer, got float"):
        orbit_viewpoints(b, 4.0)
    assert_allclose(orbit_viewpoints(b, np.int64(4), elevation=30.0, distance=5.0), v, rtol=0, atol=0)
    with pytest.raises(ValueError, match=r"elevation must be in \(-90, 90\)"):
        orbit_viewpoints(b, 2, elevation=90)


# ---------------------------------------------------------------- scan

def _ray_sphere_hits(o, d, c, r):
    oc = o - c
    b = np.einsum("ij,ij->i", oc, d)
    disc = b ** 2 - (np.einsum("ij,ij->i", oc, oc) - r ** 2)
    return disc > 0


def test_scan_of_sphere_hits_every_pixel_that_sees_it_and_only_the_front():
    from reconstruction.raycast import Camera

    s = SphereSDF(1.0)
    eyes = np.array([[4.0, 0, 0], [0, -3.0, 1.0]])
    cloud = scan(s, eyes, width=40, height=30, fov=45.0)
    vi = cloud.meta["viewpoint_index"]
    for k, eye in enumerate(eyes):
        up = np.array([0.0, 0, 1])
        o, d = Camera(eye, np.zeros(3), up, 45.0, 40, 30).rays()
        d = d / np.linalg.norm(d, axis=1, keepdims=True)
        expect = np.flatnonzero(_ray_sphere_hits(o, d, s.c, s.r))
        assert np.array_equal(np.sort(cloud.meta["pixel_index"][vi == k]), expect)
    assert np.abs(s.value(cloud.points)).max() < 1e-8
    to_eye = cloud.viewpoints - cloud.points
    # Front side only, and the stored normals face the scanner.
    assert np.all(np.einsum("ij,ij->i", s.normal(cloud.points), to_eye) > 0)
    assert np.all(np.einsum("ij,ij->i", cloud.normals, to_eye) > 0)
    assert_allclose(cloud.viewpoints, eyes[vi])


def test_scan_points_are_visible_from_their_viewpoint_torus_occlusions():
    t = TorusSDF(1.0, 0.3)
    eyes = orbit_viewpoints(t.bounds, 3, elevation=20.0, distance=3.5)
    cloud = scan(t, eyes, width=48, height=48, fov=50.0)
    assert len(cloud) > 500
    assert np.abs(t.value(cloud.points)).max() < 1e-7
    # Brute-force visibility: the segment from the scanner to just before the point stays outside
    # the solid (an occluder here is >= 0.6 thick, far more than the 1/400 sampling step).
    e, p = cloud.viewpoints, cloud.points
    u = np.linspace(0.0, 1.0, 400)[:-2]
    seg = e[:, None, :] + u[None, :, None] * (p - e)[:, None, :]
    f = t.value(seg.reshape(-1, 3)).reshape(len(p), -1)
    assert np.all(f > -1e-9)
    to_eye = e - p
    assert np.all(np.einsum("ij,ij->i", t.normal(p), to_eye) > 0)
    assert np.all(np.einsum("ij,ij->i", cloud.normals, to_eye) > 0)
    # The torus hides part of itself: the hole and far side leave pixels unmatched for some view.
    assert set(np.unique(cloud.meta["viewpoint_index"])) == {0, 1, 2}


def test_scan_dropout_fraction_and_range_noise():
    s = SphereSDF(1.0)
    eyes = np.array([[3.0, 0, 0], [0, 3.0, 0]])
    full = scan(s, eyes, width=50, height=50, fov=50.0)
    kept = scan(s, eyes, width=50, height=50, fov=50.0, dropout=0.3, rng=1)
    for k in range(2):
        nk = np.count_nonzero(full.meta["viewpoint_index"] == k)
        assert np.count_nonzero(kept.meta["viewpoint_index"] == k) == nk - round(0.3 * nk)
    assert np.isin(kept.meta["pixel_index"] + 10_000 * kept.meta["viewpoint_index"],
                   full.meta["pixel_index"] + 10_000 * full.meta["viewpoint_index"]).all()
    sigma = 0.005
    noisy = scan(s, eyes, width=50, height=50, fov=50.0, noise=sigma, rng=2)
    ray = noisy.points - noisy.meta["surface_points"]
    dirs = noisy.meta["surface_points"] - noisy.viewpoints
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    along = np.einsum("ij,ij->i", ray, dirs)
    assert_allclose(np.linalg.norm(ray, axis=1), np.abs(along), atol=1e-12)
    assert abs(along.std() / sigma - 1) < 5 / np.sqrt(2 * len(along))
    again = scan(s, eyes, width=50, height=50, fov=50.0, noise=sigma, rng=2)
    assert np.array_equal(noisy.points, again.points)


@pytest.mark.parametrize("kwargs, exc, match", [
    (dict(field=None), TypeError, "field must be a Field"),
    (dict(viewpoints=[3.0, 0, 0]), ValueError, r"viewpoints must have shape \(N, 3\)"),
    (dict(viewpoints=[[0.0, 0, 0]]), ValueError, r"viewpoints\[0\] coincides with the target"),
    (dict(width=0), ValueError, "width and height must be >= 1"),
    (dict(height=-2), ValueError, "width and height must be >= 1, got 4 x -2"),
    (dict(width=4.0), TypeError, "width must be an integer, got float"),
    (dict(fov=180.0), ValueError, r"fov must be in \(0, 180\)"),
    (dict(dropout=1.0), ValueError, r"dropout must be in \[0, 1\)"),
    (dict(noise=-1.0), ValueError, "noise must be finite and >= 0"),
    (dict(target=[0.0, 0]), ValueError, r"target must have shape \(3,\)"),
])
def test_scan_rejects_bad_arguments(kwargs, exc, match):
    args = dict(field=SphereSDF(1.0), viewpoints=[[3.0, 0, 0]], width=4, height=4)
    args.update(kwargs)
    field, vps = args.pop("field"), args.pop("viewpoints")
    with pytest.raises(exc, match=match):
        scan(field, vps, **args)
