"""Marching cubes over Fields: accuracy on analytic surfaces, brick/band/Lipschitz equivalence, errors."""
import numpy as np
import pytest
from numpy.testing import assert_allclose
from scipy.spatial import cKDTree
from scipy.spatial.distance import cdist
from skimage.measure import marching_cubes as skimage_marching_cubes

from reconstruction.errors import EmptySurfaceError
from reconstruction.fields.base import AABB, Field
from reconstruction.polygonize import Band, dense_grid, marching_cubes


class Ball(Field):
    """Signed distance to a sphere: f = |x - c| - r (Lipschitz 1), analytic gradient."""

    def __init__(self, radius=1.0, center=(0.0, 0.0, 0.0), lipschitz=1.0):
        self.r = float(radius)
        self.c = np.asarray(center, dtype=np.float64)
        self.bounds = AABB(self.c - self.r, self.c + self.r)
        self.lipschitz = lipschitz

    def _value(self, p):
        return np.linalg.norm(p - self.c, axis=1) - self.r

    def _gradient(self, p):
        q = p - self.c
        return q / np.linalg.norm(q, axis=1, keepdims=True)


class Counting(Field):
    """Wraps a field and records every point its value is asked for."""

    def __init__(self, field):
        self.field = field
        self.bounds = field.bounds
        self.lipschitz = field.lipschitz
        self.asked = []

    def _value(self, p):
        self.asked.append(p.copy())
        return self.field.value(p)

    def _gradient(self, p):
        return self.field.gradient(p)

    @property
    def points(self):
        return np.concatenate(self.asked) if self.asked else np.empty((0, 3))


class HalfDomain(Ball):
    """A ball whose field is undefined (NaN) for x > cut."""

    def __init__(self, cut, **kw):
        super().__init__(**kw)
        self.cut = cut

    def _value(self, p):
        v = super()._value(p)
        return np.where(p[:, 0] > self.cut, np.nan, v)


def _face_set(faces):
    """Faces as a sorted array of rows, each rotated so its smallest index comes first (keeps winding)."""
    f = np.asarray(faces)
    k = np.argmin(f, axis=1)
    rolled = np.stack([np.roll(row, -s) for row, s in zip(f, k)]) if f.size else f
    return rolled[np.lexsort(rolled.T[::-1])]


# ---------------------------------------------------------------- accuracy on the unit sphere

@pytest.fixture(scope="module")
def sphere_mesh():
    return marching_cubes(Ball(), resolution=64)


def test_sphere_mesh_is_closed_outward_and_accurate(sphere_mesh):
    m = sphere_mesh
    h = m.metadata["grid"]["spacing"]
    assert m.is_watertight
    assert m.volume > 0  # counter-clockwise seen from outside
    assert_allclose(m.volume, 4 / 3 * np.pi, rtol=0.01)
    # One-sided area bound (skimage's ellipsoid test): f = |x| - 1 is convex along every
    # grid edge, so the linear-interpolation root lies inside the ball and each triangle is
    # a chord of the sphere: the mesh area falls short of 4 pi, by well under 1 %.
    assert 0.99 * 4 * np.pi < m.area < 4 * np.pi
    r = np.linalg.norm(m.vertices, axis=1)
    assert np.all(np.abs(r - 1.0) <= 0.5 * h)
    assert np.all(r <= 1.0 + 1e-12)  # inside by convexity
    assert np.unique(m.vertices, axis=0).shape[0] == m.vertices.shape[0]
    assert_allclose(m.vertex_normals, m.vertices / r[:, None], atol=1e-12)


def test_vertices_lie_on_the_grid_the_metadata_describes(sphere_mesh):
    g = sphere_mesh.metadata["grid"]
    # 64 cells across the unit sphere's box padded by two default voxels (2/64) a side.
    assert g["shape"] == (65, 65, 65)
    assert g["spacing"] == pytest.approx((2.0 + 4 * 2.0 / 64) / 64, rel=1e-15)
    assert_allclose(g["origin"], -0.5 * 64 * g["spacing"], rtol=1e-15)
    u = (sphere_mesh.vertices - g["origin"]) / g["spacing"]
    on_line = np.abs(u - np.round(u)) < 1e-9
    assert np.all(on_line.sum(axis=1) >= 2)  # every vertex sits on a grid edge
    assert np.all((u >= 0) & (u <= np.array(g["shape"]) - 1))


def test_projected_vertices_lie_on_the_sphere():
    m = marching_cubes(Ball(), resolution=32, project=True)
    assert np.max(np.abs(np.linalg.norm(m.vertices, axis=1) - 1.0)) < 1e-8
    assert m.is_watertight and m.volume > 0


def test_quadric_sphere_without_lipschitz_bound():
    quadrics = pytest.importorskip("reconstruction.fields.quadrics")
    m = marching_cubes(quadrics.sphere(1.0, center=(0.2, 0.0, -0.1)), resolution=48)
    assert m.is_watertight and m.volume > 0
    h = m.metadata["grid"]["spacing"]
    assert np.all(np.abs(np.linalg.norm(m.vertices - (0.2, 0.0, -0.1), axis=1) - 1.0) <= 0.5 * h)


# ---------------------------------------------------------------- bricks, Lipschitz skipping, threads

GENERIC = dict(radius=0.9, center=(0.1, -0.05, 0.03))


@pytest.fixture(scope="module")
def single_brick():
    return marching_cubes(Ball(**GENERIC), resolution=40, brick=1000, workers=1)


@pytest.mark.parametrize("brick", [8, 16, 1000])
def test_bricked_equals_single_brick(single_brick, brick):
    m = marching_cubes(Ball(**GENERIC), resolution=40, brick=brick, workers=2)
    assert m.vertices.shape == single_brick.vertices.shape
    assert m.faces.shape == single_brick.faces.shape
    assert np.array_equal(m.vertices, single_brick.vertices)  # float64 edge roots: bit-identical
    assert np.array_equal(_face_set(m.faces), _face_set(single_brick.faces))
    assert m.is_watertight


def test_single_brick_matches_skimage_on_the_dense_grid(single_brick):
    field = Ball(**GENERIC)
    grid = dense_grid(field, 40)
    verts, faces, _, _ = skimage_marching_cubes(grid.values, 0.0)
    ref = grid.origin + verts.astype(np.float64) * grid.spacing
    assert faces.shape == single_brick.faces.shape
    assert ref.shape == single_brick.vertices.shape
    # A bijection between the two vertex sets, within skimage's float32 precision.
    dist, nearest = cKDTree(ref).query(single_brick.vertices)
    assert np.unique(nearest).size == ref.shape[0]
    assert dist.max() < 1e-5 * grid.spacing


def test_lipschitz_skipping_keeps_the_mesh_and_skips_bricks():
    box = ((-2.0, -2.0, -2.0), (2.0, 2.0, 2.0))
    with_bound = marching_cubes(Ball(**GENERIC), resolution=40, bounds=box, brick=8)
    without = marching_cubes(Ball(lipschitz=None, **GENERIC), resolution=40, bounds=box, brick=8)
    assert np.array_equal(with_bound.vertices, without.vertices)
    assert np.array_equal(_face_set(with_bound.faces), _face_set(without.faces))
    assert without.metadata["bricks"]["evaluated"] == without.metadata["bricks"]["total"]
    # The shell |f| <= L * half-diagonal around the sphere holds well under half the box.
    assert with_bound.metadata["bricks"]["evaluated"] < 0.5 * with_bound.metadata["bricks"]["total"]


# ---------------------------------------------------------------- narrow band

def test_band_evaluates_only_nodes_near_the_points_and_keeps_the_mesh_there():
    rng = np.random.default_rng(3)
    pts = rng.standard_normal((40, 3))
    pts[:, 2] = np.abs(pts[:, 2]) + 2.0  # a cap around the north pole
    pts /= np.linalg.norm(pts, axis=1, keepdims=True)
    radius = 0.2
    dense_field = Counting(Ball(lipschitz=None))
    dense = marching_cubes(dense_field, resolution=48, brick=8)
    field = Counting(Ball(lipschitz=None))
    banded = marching_cubes(field, resolution=48, brick=8, band=Band(pts, radius), track=False)
    g = banded.metadata["grid"]
    asked = np.unique(field.points, axis=0)
    # Every evaluated node is within the band, and every grid node within the band was evaluated.
    assert np.all(cdist(asked, pts).min(axis=1) <= radius)
    idx = np.stack(np.meshgrid(*(np.arange(n) for n in g["shape"]), indexing="ij"), -1).reshape(-1, 3)
    nodes = g["origin"] + idx * g["spacing"]
    near = cdist(nodes, pts).min(axis=1) <= radius
    assert asked.shape[0] == near.sum()
    assert field.points.shape[0] < 0.1 * dense_field.points.shape[0]
    assert banded.metadata["bricks"]["nodes_evaluated"] == field.points.shape[0]
    assert dense.metadata["bricks"]["nodes_evaluated"] == dense_field.points.shape[0]
    assert banded.metadata["bricks"]["evaluated"] < banded.metadata["bricks"]["total"]
    # Near the points (two voxels inside the band) the band mesh has exactly the dense vertices.
    h = g["spacing"]
    keep = cdist(dense.vertices, pts).min(axis=1) <= radius - 2 * h
    assert keep.sum() > 50
    d = cdist(dense.vertices[keep], banded.vertices).min(axis=1)
    assert np.all(d == 0.0)
    # And nothing outside the band.
    assert np.all(cdist(banded.vertices, pts).min(axis=1) <= radius)
    assert not banded.is_watertight  # the cap is open


def test_tracking_meshes_what_the_whole_band_meshes_from_a_third_of_its_nodes():
    rng = np.random.default_rng(5)
    pts = rng.standard_normal((2000, 3))
    pts /= np.linalg.norm(pts, axis=1, keepdims=True)
    pts *= 1.0 + 0.01 * rng.standard_normal((2000, 1))  # near the surface, not on it
    band = Band(pts, 0.2)
    whole_field, tracked_field = Counting(Ball(lipschitz=None)), Counting(Ball(lipschitz=None))
    whole = marching_cubes(whole_field, resolution=48, brick=8, band=band, track=False)
    tracked = marching_cubes(tracked_field, resolution=48, brick=8, band=band)
    assert np.array_equal(tracked.vertices, whole.vertices)
    assert np.array_equal(tracked.faces, whole.faces)
    assert tracked.is_watertight
    asked = np.unique(tracked_field.points, axis=0)
    assert asked.shape[0] == tracked_field.points.shape[0]  # no node evaluated twice
    assert tracked.metadata["bricks"]["nodes_evaluated"] == asked.shape[0]
    assert np.all(cdist(asked, pts).min(axis=1) <= 0.2)  # still inside the band
    assert asked.shape[0] < 0.5 * whole_field.points.shape[0]
    # Tracking runs across the bricks: the same mesh whatever their size.
    small = marching_cubes(Ball(lipschitz=None), resolution=48, brick=5, band=band)
    assert small.faces.shape == tracked.faces.shape
    assert np.array_equal(np.sort(small.vertices, axis=0), np.sort(tracked.vertices, axis=0))


def test_tracking_leaves_out_a_component_with_no_band_point_in_its_cells():
    # Two balls; band points on the first one's surface and one at the second one's centre,
    # whose radius takes in that ball's whole surface: the whole band meshes both balls, the
    # tracked one only the first (no cell of the second's surface holds a band point).
    class TwoBalls(Field):
        bounds = AABB((-1.5, -1.5, -1.5), (4.5, 1.5, 1.5))
        lipschitz = None

        def _value(self, p):
            return np.minimum(np.linalg.norm(p, axis=1) - 1.0, np.linalg.norm(p - (3.0, 0.0, 0.0), axis=1) - 1.0)

        def _gradient(self, p):
            raise NotImplementedError

        def gradient(self, p):  # normals only: the nearer ball's radial direction
            p = np.asarray(p, dtype=np.float64)
            q = np.where((np.linalg.norm(p, axis=1) < np.linalg.norm(p - (3.0, 0.0, 0.0), axis=1))[:, None],
                         p, p - (3.0, 0.0, 0.0))
            return q / np.linalg.norm(q, axis=1, keepdims=True)

    rng = np.random.default_rng(6)
    pts = rng.standard_normal((300, 3))
    pts /= np.linalg.norm(pts, axis=1, keepdims=True)
    band = Band(np.vstack([pts, [[3.0, 0.0, 0.0]]]), np.r_[np.full(300, 0.3), 1.2])
    whole = marching_cubes(TwoBalls(), resolution=60, brick=8, band=band, track=False)
    tracked = marching_cubes(TwoBalls(), resolution=60, brick=8, band=band)
    assert whole.vertices[:, 0].max() > 3.9 and whole.vertices[:, 0].min() < -0.9
    assert tracked.vertices[:, 0].max() < 1.1 and tracked.vertices[:, 0].min() < -0.9
    first = whole.vertices[:, 0] < 1.5
    assert np.array_equal(np.sort(tracked.vertices, axis=0), np.sort(whole.vertices[first], axis=0))
    for track in (True, False):  # a band without points meshes nothing, tracked or not
        with pytest.raises(EmptySurfaceError):
            marching_cubes(TwoBalls(), resolution=16, band=Band(np.empty((0, 3)), 0.5), track=track)
    with pytest.raises(TypeError, match="track must be a bool"):
        marching_cubes(TwoBalls(), resolution=16, band=band, track=1)


def test_band_attribute_of_the_field_is_used():
    pts = np.array([[0.0, 0.0, 1.0]])
    field = Counting(Ball())
    field.band = Band(pts, 0.3)
    m = marching_cubes(field, resolution=32)
    assert np.all(np.linalg.norm(m.vertices - pts, axis=1) <= 0.3)
    assert np.all(cdist(field.points, pts).min(axis=1) <= 0.3)


def test_nan_domain_cells_are_skipped():
    m = marching_cubes(HalfDomain(cut=0.3), resolution=32)
    h = m.metadata["grid"]["spacing"]
    assert m.vertices[:, 0].max() <= 0.3
    assert m.vertices[:, 0].max() > 0.3 - 2 * h
    assert m.vertices[:, 0].min() < -0.99
    assert not m.is_watertight


# ---------------------------------------------------------------- torus

def test_torus_topology_and_area():
    torus = pytest.importorskip("reconstruction.fields.torus")
    R, r = 1.0, 0.35
    m = marching_cubes(torus.Torus(R, r), resolution=128)
    assert m.is_watertight
    assert m.euler_number == 0
    assert m.volume > 0
    assert_allclose(m.area, 4 * np.pi ** 2 * R * r, rtol=0.01)


# ---------------------------------------------------------------- dense_grid

def test_dense_grid_values_are_the_field_at_the_nodes():
    field = Ball(**GENERIC)
    values, origin, spacing = dense_grid(field, 12, AABB(np.array([-1.0, -1.0, -0.5]), np.array([1.0, 1.0, 0.5])))
    assert values.shape == (13, 13, 7)
    assert spacing == pytest.approx(2.0 / 12)
    rng = np.random.default_rng(0)
    ijk = rng.integers(0, values.shape, size=(50, 3))
    assert_allclose(values[tuple(ijk.T)], field.value(origin + ijk * spacing), rtol=0, atol=1e-15)


# ---------------------------------------------------------------- errors

def test_errors_name_the_argument():
    f = Ball()
    with pytest.raises(TypeError, match="resolution must be an integer"):
        marching_cubes(f, resolution=32.0)
    with pytest.raises(ValueError, match="resolution must be >= 2"):
        marching_cubes(f, resolution=1)
    with pytest.raises(ValueError, match="brick must be >= 1"):
        marching_cubes(f, brick=0)
    with pytest.raises(ValueError, match="workers must be >= 1"):
        marching_cubes(f, workers=0)
    with pytest.raises(TypeError, match="project must be a bool"):
        marching_cubes(f, project="yes")
    with pytest.raises(TypeError, match="field must be a Field"):
        marching_cubes(np.zeros(3))
    with pytest.raises(ValueError, match="bounds must have hi >= lo"):
        marching_cubes(f, bounds=((0, 0, 0), (1, -1, 1)))
    with pytest.raises(TypeError, match="bounds must be an AABB"):
        marching_cubes(f, bounds=3.0)
    with pytest.raises(TypeError, match="band must be a Band"):
        marching_cubes(f, band=np.zeros((3, 3)))
    with pytest.raises(ValueError, match="band.radius must be finite and > 0"):
        marching_cubes(f, band=Band(np.zeros((1, 3)), 0.0))
    with pytest.raises(ValueError, match=r"band.points must have shape \(N, 3\)"):
        marching_cubes(f, band=Band(np.zeros((4, 2)), 0.1))
    with pytest.raises(TypeError, match="resolution must be an integer"):
        dense_grid(f, "64")


def test_unbounded_field_needs_bounds():
    f = Ball()
    f.bounds = AABB(np.full(3, -np.inf), np.full(3, np.inf))
    with pytest.raises(ValueError, match="bounds must be given"):
        marching_cubes(f)
    m = marching_cubes(f, resolution=16, bounds=((-1.5, -1.5, -1.5), (1.5, 1.5, 1.5)))
    assert m.is_watertight


def test_no_surface_in_the_box_raises():
    with pytest.raises(EmptySurfaceError, match="no zero crossing"):
        marching_cubes(Ball(), resolution=16, bounds=((2.0, 2.0, 2.0), (3.0, 3.0, 3.0)))
    with pytest.raises(EmptySurfaceError, match="no zero crossing"):
        marching_cubes(Ball(), resolution=16, band=Band(np.full((1, 3), 5.0), 0.5))


def test_band_with_a_radius_per_point_evaluates_each_points_own_ball():
    rng = np.random.default_rng(4)
    pts = rng.standard_normal((60, 3))
    pts /= np.linalg.norm(pts, axis=1, keepdims=True)
    radii = rng.uniform(0.05, 0.3, size=60)
    field = Counting(Ball(lipschitz=None))
    mesh = marching_cubes(field, resolution=40, brick=8, band=Band(pts, radii), track=False)
    g = mesh.metadata["grid"]
    asked = np.unique(field.points, axis=0)
    idx = np.stack(np.meshgrid(*(np.arange(n) for n in g["shape"]), indexing="ij"), -1).reshape(-1, 3)
    nodes = g["origin"] + idx * g["spacing"]
    inside = (cdist(nodes, pts) <= radii[None, :]).any(axis=1)
    assert asked.shape[0] == inside.sum()
    assert np.all((cdist(asked, pts) <= radii[None, :] + 1e-12).any(axis=1))
    # The same radius for every point gives the mesh of the scalar band.
    same = marching_cubes(Ball(lipschitz=None), resolution=40, brick=8, band=Band(pts, np.full(60, 0.2)))
    scalar = marching_cubes(Ball(lipschitz=None), resolution=40, brick=8, band=Band(pts, 0.2))
    assert np.array_equal(same.faces, scalar.faces) and np.allclose(same.vertices, scalar.vertices)
    with pytest.raises(ValueError, match="band.radius"):
        marching_cubes(Ball(), resolution=16, band=Band(pts, np.full(59, 0.2)))
    with pytest.raises(ValueError, match="band.radius"):
        marching_cubes(Ball(), resolution=16, band=Band(pts, np.r_[0.0, np.full(59, 0.2)]))
