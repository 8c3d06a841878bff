"""Cameras and renders: analytic sphere depths and silhouettes, Field vs mesh, Instance vs ellipsoid, encoders."""
import dataclasses
import io

import numpy as np
import pytest
from numpy.testing import assert_allclose
from PIL import Image

from reconstruction.fields.base import AABB, Field
from reconstruction.raycast import (Camera, Render, encode_npy, encode_png, read_depth_png, render, write_npy,
                                    write_png)


class Ball(Field):
    """Signed distance to a sphere, intersected by the generic sampler + Illinois of the base class."""

    lipschitz = 1.0

    def __init__(self, radius=1.0, center=(0.0, 0.0, 0.0)):
        self.r = float(radius)
        self.c = np.asarray(center, dtype=float)
        # A margin: the generic sampler misses a hit that falls exactly on its first sample
        # (the box face), which the tight box would make happen on the optical axis.
        self.bounds = AABB(self.c - 1.05 * self.r, self.c + 1.05 * self.r)

    def _value(self, p):
        return np.linalg.norm(p - self.c, axis=1) - self.r

    def _gradient(self, p):
        d = p - self.c
        return d / np.linalg.norm(d, axis=1, keepdims=True)


def _sphere_at(radius=1.0, centre=(0.0, 0.0, 0.0)):
    quadrics = pytest.importorskip("reconstruction.fields.quadrics")
    return quadrics.sphere(radius, centre)


def _sphere():
    return _sphere_at(1.0)


# Odd sizes put a pixel centre exactly on the optical axis: pixel (40, 50).
CAM = Camera((5.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 1.0), 30.0, 101, 81)


def _analytic_sphere_depth(camera, radius=1.0):
    """Ray o + t d against |x| = radius: t = -o.d - sqrt((o.d)^2 - |o|^2 + radius^2), inf on a miss."""
    o, d = camera.rays()
    b = np.einsum("ij,ij->i", o, d)
    disc = b * b - np.einsum("ij,ij->i", o, o) + radius ** 2
    with np.errstate(invalid="ignore"):
        t = np.where(disc >= 0, -b - np.sqrt(disc), np.inf)
    return t.reshape(camera.height, camera.width), disc.reshape(camera.height, camera.width)


# ---------------------------------------------------------------- camera

def test_rays_are_unit_and_row_zero_is_the_top():
    o, d = CAM.rays()
    assert o.shape == d.shape == (81 * 101, 3)
    assert_allclose(np.linalg.norm(d, axis=1), 1.0, rtol=0, atol=1e-15)
    assert np.all(o == CAM.eye)
    img = d.reshape(81, 101, 3)
    assert_allclose(img[40, 50], [-1.0, 0.0, 0.0], atol=1e-15)
    assert np.all(img[0, :, 2] > 0) and np.all(img[-1, :, 2] < 0)  # z is up: top row looks up
    assert np.all(img[:, 0, 1] < 0) and np.all(img[:, -1, 1] > 0)  # looking along -x with z up, right is +y
    # The vertical angle of the top-row centre ray is (1 - 1/H) tan(fov/2) in tangent.
    top = img[0, 50]
    assert_allclose(top[2] / -top[0], (1 - 1 / 81) * np.tan(np.radians(15.0)), rtol=1e-13)
    right, up, forward = CAM.basis()
    assert_allclose(np.cross(right, up), -forward, atol=1e-15)


def test_orbit_frames_the_box_and_places_the_eye():
    box = AABB(np.array([-1.0, -0.5, -0.25]), np.array([1.0, 0.5, 0.25]))
    cam = Camera.orbit(box, azimuth=30, elevation=20, width=320, height=240)
    a, e = np.radians(30), np.radians(20)
    direction = np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])
    offset = cam.eye - box.center
    assert_allclose(offset / np.linalg.norm(offset), direction, atol=1e-12)
    # Every box corner projects inside the image.
    right, up, forward = cam.basis()
    rel = box.corners() - cam.eye
    z = rel @ forward
    ty = np.tan(np.radians(cam.fov_y) / 2)
    assert np.all(np.abs(rel @ up / z) <= ty)
    assert np.all(np.abs(rel @ right / z) <= ty * 320 / 240)
    # The bounding sphere touches the vertical view cone: distance = R / sin(fov_y / 2).
    assert_allclose(np.linalg.norm(offset), 0.5 * box.diagonal / np.sin(np.radians(20)), rtol=1e-12)
    cam2 = Camera.orbit(box, distance=7.0)
    assert_allclose(np.linalg.norm(cam2.eye - box.center), 7.0, rtol=1e-12)


def test_camera_is_immutable():
    with pytest.raises(dataclasses.FrozenInstanceError):
        CAM.width = 3
    with pytest.raises(ValueError, match="read-only"):
        CAM.eye[0] = 1.0


@pytest.mark.parametrize("kwargs, exc, match", [
    (dict(fov_y=0.0), ValueError, r"fov_y must be in \(0, 180\)"),
    (dict(fov_y=180.0), ValueError, r"fov_y must be in \(0, 180\)"),
    (dict(fov_y="wide"), TypeError, "fov_y must be a real number"),
    (dict(target=(5.0, 0.0, 0.0)), ValueError, "target must differ from eye"),
    (dict(up=(2.0, 0.0, 0.0)), ValueError, "up must not be parallel"),
    (dict(up=(0.0, 0.0, 0.0)), ValueError, "up must be non-zero"),
    (dict(width=0), ValueError, "width must be >= 1, got 0"),
    (dict(height=-3), ValueError, "height must be >= 1, got -3"),
    (dict(height=np.int64(0)), ValueError, "height must be >= 1, got 0"),
    (dict(width=10.5), TypeError, "width must be an integer, got float"),
    (dict(width=8.0), TypeError, "width must be an integer, got float"),
    (dict(width=True), TypeError, "width must be an integer, got bool"),
    (dict(eye=(1.0, 2.0)), ValueError, r"eye must have shape \(3,\)"),
])
def test_camera_validation(kwargs, exc, match):
    args = dict(eye=(5.0, 0.0, 0.0), target=(0.0, 0.0, 0.0), up=(0.0, 0.0, 1.0), fov_y=30.0, width=8, height=6)
    args.update(kwargs)
    with pytest.raises(exc, match=match):
        Camera(**args)


def test_orbit_validation():
    box = AABB(-np.ones(3), np.ones(3))
    with pytest.raises(ValueError, match=r"elevation must be in \(-90, 90\)"):
        Camera.orbit(box, elevation=90)
    with pytest.raises(ValueError, match="distance must be finite and > 0"):
        Camera.orbit(box, distance=0.0)
    with pytest.raises(ValueError, match="bounds must have hi >= lo"):
        Camera.orbit(AABB(np.ones(3), -np.ones(3)))


# ---------------------------------------------------------------- renders of the unit sphere

@pytest.mark.parametrize("make", [_sphere, Ball], ids=["quadric", "generic"])
def test_sphere_depth_silhouette_and_normals_are_analytic(make):
    r = render(make(), CAM)
    t, disc = _analytic_sphere_depth(CAM)
    assert r.depth.shape == (81, 101) and r.normal.shape == (81, 101, 3) and r.shaded.shape == (81, 101)
    assert r.depth[40, 50] == pytest.approx(4.0, abs=1e-12)
    # Silhouette: the analytic hit mask, away from grazing rays.
    clear = np.abs(disc) > 1e-6
    assert np.array_equal(np.isfinite(r.depth)[clear], np.isfinite(t)[clear])
    hit = np.isfinite(t) & clear
    assert hit.sum() > 1000
    assert_allclose(r.depth[hit], t[hit], rtol=0, atol=1e-8)
    # Silhouette radius: the widest hit row spans the angle asin(1 / 5) either side of the axis.
    o, d = CAM.rays()
    angle = np.degrees(np.arccos(-d[:, 0])).reshape(81, 101)
    assert angle[np.isfinite(r.depth)].max() <= np.degrees(np.arcsin(0.2))
    assert angle[~np.isfinite(r.depth)].min() >= np.degrees(np.arcsin(0.2)) - 1e-9
    # Normals: the normalised hit point; NaN on a miss; shaded = ambient + (1 - ambient) n . (-d).
    p = CAM.eye + r.depth[hit][:, None] * d.reshape(81, 101, 3)[hit]
    assert_allclose(r.normal[hit], p / np.linalg.norm(p, axis=1, keepdims=True), atol=1e-7)
    assert np.isnan(r.normal[~np.isfinite(r.depth)]).all()
    lam = -np.einsum("ij,ij->i", r.normal[hit], d.reshape(81, 101, 3)[hit])
    assert_allclose(r.shaded[hit], 0.15 + 0.85 * lam, atol=1e-12)
    assert r.shaded[40, 50] == pytest.approx(1.0)
    assert np.all(r.shaded[~np.isfinite(r.depth)] == 0.0)
    assert r.shaded.min() >= 0 and r.shaded.max() <= 1


def test_directional_light_and_ambient():
    r = render(_sphere(), CAM, ambient=0.3, light=(0.0, 0.0, 2.0))
    hit = np.isfinite(r.depth)
    nz = r.normal[hit][:, 2]
    assert_allclose(r.shaded[hit], 0.3 + 0.7 * np.maximum(nz, 0.0), atol=1e-12)
    assert np.all(r.shaded[hit][nz < 0] == pytest.approx(0.3))


def test_field_render_and_mesh_render_agree_within_a_voxel():
    polygonize = pytest.importorskip("reconstruction.polygonize")
    mesh = polygonize.marching_cubes(Ball(), resolution=48)
    h = mesh.metadata["grid"]["spacing"]
    a = render(Ball(), CAM)
    b = render(mesh, CAM)
    both = np.isfinite(a.depth) & np.isfinite(b.depth)
    assert both.sum() > 1000
    assert np.max(np.abs(a.depth[both] - b.depth[both])) < h
    # The mesh lies inside the ball (within half a voxel): it is never nearer than the sphere.
    assert np.all(b.depth[both] >= a.depth[both] - 1e-5)
    # Hit masks differ only at grazing pixels (a ring at most a voxel wide).
    t, disc = _analytic_sphere_depth(CAM)
    differ = np.isfinite(a.depth) != np.isfinite(b.depth)
    o, d = CAM.rays()
    miss_distance = np.linalg.norm(np.cross(CAM.eye, d), axis=1).reshape(81, 101)  # ray-to-centre distance
    assert np.all(np.abs(miss_distance[differ] - 1.0) < h)
    assert_allclose(np.einsum("ijk,ijk->ij", a.normal, b.normal)[both], 1.0, atol=0.02)


def test_mesh_render_of_a_cube_has_flat_exact_depth():
    trimesh = pytest.importorskip("trimesh")
    cube = trimesh.creation.box(extents=(2.0, 2.0, 2.0))
    r = render(cube, CAM)
    assert r.depth[40, 50] == pytest.approx(4.0, abs=1e-6)
    assert_allclose(r.normal[40, 50], [1.0, 0.0, 0.0], atol=1e-6)
    empty = trimesh.Trimesh(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64))
    e = render(empty, CAM)
    assert np.isinf(e.depth).all() and np.isnan(e.normal).all() and (e.shaded == 0).all()


def test_instance_of_scaled_sphere_renders_like_the_ellipsoid():
    instance = pytest.importorskip("reconstruction.fields.instance")
    quadrics = pytest.importorskip("reconstruction.fields.quadrics")
    axes = (1.5, 0.8, 0.5)
    inst = instance.Instance(quadrics.sphere(1.0), instance.scale(axes))
    ell = quadrics.ellipsoid(axes)
    cam = Camera((4.0, 3.0, 2.0), (0.0, 0.0, 0.0), (0.0, 0.0, 1.0), 35.0, 64, 48)
    a, b = render(inst, cam), render(ell, cam)
    assert np.array_equal(np.isfinite(a.depth), np.isfinite(b.depth))
    hit = np.isfinite(a.depth)
    assert hit.sum() > 300
    assert_allclose(a.depth[hit], b.depth[hit], rtol=0, atol=1e-9)
    assert_allclose(a.normal[hit], b.normal[hit], atol=1e-9)


def test_render_validation():
    with pytest.raises(TypeError, match="surface must be a Field or a trimesh.Trimesh"):
        render(np.zeros((3, 3)), CAM)
    with pytest.raises(TypeError, match="camera must be a Camera"):
        render(Ball(), (5, 0, 0))
    with pytest.raises(ValueError, match=r"ambient must be in \[0, 1\]"):
        render(Ball(), CAM, ambient=1.5)
    with pytest.raises(ValueError, match="ambient must be finite and >= 0"):
        render(Ball(), CAM, ambient=-0.1)
    with pytest.raises(ValueError, match="light must be a non-zero direction"):
        render(Ball(), CAM, light=(0, 0, 0))
    with pytest.raises(ValueError, match="workers must be >= 1, got 0"):
        render(Ball(), CAM, workers=0)
    with pytest.raises(TypeError, match="workers must be an integer, got bool"):
        render(Ball(), CAM, workers=True)


def test_chunked_threaded_render_equals_serial():
    cam = Camera((0.0, -4.0, 1.0), (0.0, 0.0, 0.0), (0.0, 0.0, 1.0), 40.0, 200, 100)  # 20000 rays: two chunks
    serial = render(_sphere(), cam, workers=1)
    threaded = render(_sphere(), cam, workers=2)
    for a, b in zip(serial, threaded):
        assert np.array_equal(a, b, equal_nan=True)
    t, disc = _analytic_sphere_depth(cam)
    clear = np.abs(disc) > 1e-6
    assert np.array_equal(np.isfinite(serial.depth)[clear], np.isfinite(t)[clear])
    hit = np.isfinite(t) & clear
    assert_allclose(serial.depth[hit], t[hit], rtol=0, atol=1e-9)


# ---------------------------------------------------------------- encoders

@pytest.fixture(scope="module")
def sphere_render():
    return render(Ball(), CAM)


def test_depth_png_round_trip_within_one_step(sphere_render, tmp_path):
    data = encode_png(sphere_render, mode="depth")
    with Image.open(io.BytesIO(data)) as img:
        assert img.mode.startswith("I")
        scale = float(img.text["depth_scale"])
    assert np.asarray(Image.open(io.BytesIO(data))).dtype in (np.uint16, np.int32)
    d = read_depth_png(data)
    hit = np.isfinite(sphere_render.depth)
    assert np.array_equal(np.isfinite(d), hit)
    hits = sphere_render.depth[hit]
    assert scale == pytest.approx((hits.max() - hits.min()) / 65534)
    assert np.max(np.abs(d[hit] - hits)) <= 0.5 * scale * (1 + 1e-9)
    # An explicit millimetre scale, through a file.
    path = tmp_path / "depth.png"
    write_png(sphere_render, path, mode="depth", depth_scale=1e-3, depth_offset=0.0)
    d2 = read_depth_png(path)
    assert np.array_equal(np.isfinite(d2), hit)
    assert np.max(np.abs(d2[hit] - hits)) <= 0.5e-3 * (1 + 1e-9)
    assert_allclose(d2[hit], np.rint(hits * 1000) / 1000, rtol=0, atol=1e-12)


def test_depth_png_errors(sphere_render, tmp_path):
    with pytest.raises(ValueError, match="does not fit 16 bits"):
        encode_png(sphere_render, mode="depth", depth_scale=1e-5, depth_offset=0.0)
    with pytest.raises(ValueError, match="depth_scale must be finite and > 0"):
        encode_png(sphere_render, mode="depth", depth_scale=0.0)
    with pytest.raises(ValueError, match="mode must be one of"):
        encode_png(sphere_render, mode="jpeg")
    with pytest.raises(TypeError, match="render must be a Render"):
        encode_png(np.zeros((3, 3)))
    with pytest.raises(ValueError, match="must be 16-bit grey"):
        read_depth_png(encode_png(sphere_render, mode="shaded"))
    buf = io.BytesIO()
    Image.fromarray(np.zeros((4, 4), dtype=np.uint16)).save(buf, format="PNG")
    with pytest.raises(ValueError, match="no 'depth_scale' text chunk"):
        read_depth_png(buf.getvalue())


def test_shaded_and_normal_png(sphere_render):
    grey = np.asarray(Image.open(io.BytesIO(encode_png(sphere_render))))
    assert grey.dtype == np.uint8 and grey.shape == (81, 101)
    assert np.array_equal(grey, np.rint(sphere_render.shaded * 255).astype(np.uint8))
    rgb = np.asarray(Image.open(io.BytesIO(encode_png(sphere_render, mode="normal"))))
    assert rgb.shape == (81, 101, 3)
    hit = np.isfinite(sphere_render.depth)
    assert np.all(rgb[~hit] == 0)
    assert np.max(np.abs(rgb[hit] / 127.5 - 1.0 - sphere_render.normal[hit])) <= 0.5 / 127.5 + 1e-12
    assert tuple(rgb[40, 50]) == (255, 128, 128)  # +x normal, facing the camera at +x


def test_npy_round_trip_is_exact_float32(sphere_render, tmp_path):
    back = np.load(io.BytesIO(encode_npy(sphere_render)))
    assert back.dtype == np.float32 and back.shape == (81, 101)
    assert np.array_equal(back, sphere_render.depth.astype(np.float32))
    assert np.isposinf(back[0, 0])
    path = tmp_path / "depth.npy"
    write_npy(sphere_render, path)
    assert np.array_equal(np.load(path), back)


def _pinhole_rays(eye, target, up, fov_y, width, height):
    """Unit ray directions (H, W, 3) of the pinhole model written from its definition, not from Camera.rays."""
    eye, target, up = (np.asarray(v, dtype=float) for v in (eye, target, up))
    forward = (target - eye) / np.linalg.norm(target - eye)
    right = np.cross(forward, up)
    right /= np.linalg.norm(right)
    true_up = np.cross(right, forward)
    tan = np.tan(np.radians(fov_y) / 2)
    j, i = np.meshgrid(np.arange(width), np.arange(height))
    x = (2 * (j + 0.5) / width - 1) * tan * width / height  # column j, left to right
    y = (1 - 2 * (i + 0.5) / height) * tan  # row i, top to bottom
    d = forward + x[..., None] * right + y[..., None] * true_up
    return d / np.linalg.norm(d, axis=2, keepdims=True)


@pytest.mark.parametrize("make", [_sphere_at, Ball], ids=["quadric", "generic"])
def test_render_holds_the_closed_form_image_of_an_offset_sphere(make):
    # An off-centre sphere seen obliquely by a wide, non-square camera, lit by a directional light.
    radius, centre = 0.7, np.array([0.3, -0.2, 0.1])
    eye, target, up, fov, w, h = (2.5, 1.5, 1.2), (0.2, -0.1, 0.0), (0.0, 0.0, 1.0), 50.0, 64, 40
    light = np.array([1.0, -2.0, 3.0]) / np.sqrt(14.0)
    r = render(make(radius, centre), Camera(eye, target, up, fov, w, h), ambient=0.25, light=(1.0, -2.0, 3.0))
    assert isinstance(r, Render) and Render._fields == ("depth", "normal", "shaded")
    assert r.depth.shape == (h, w) and r.normal.shape == (h, w, 3) and r.shaded.shape == (h, w)
    assert r.depth.dtype == r.normal.dtype == r.shaded.dtype == np.float64
    # Closed form: |o + t d - c| = radius, the nearer root t = -b - sqrt(b^2 - |o - c|^2 + radius^2), b = (o - c).d.
    d = _pinhole_rays(eye, target, up, fov, w, h)
    oc = np.asarray(eye) - centre
    b = d @ oc
    disc = b * b - oc @ oc + radius ** 2
    hit, miss = disc > 1e-6, disc < -1e-6  # away from grazing rays
    assert 300 < hit.sum() < w * h - 300  # the sphere and the background both fill a good part of the image
    t = -b[hit] - np.sqrt(disc[hit])
    assert_allclose(r.depth[hit], t, rtol=0, atol=1e-8)
    n = (np.asarray(eye) + t[:, None] * d[hit] - centre) / radius
    assert_allclose(r.normal[hit], n, rtol=0, atol=1e-7)
    assert_allclose(r.shaded[hit], 0.25 + 0.75 * np.maximum(n @ light, 0.0), rtol=0, atol=1e-7)
    assert np.any(n @ light < 0)  # part of the visible sphere is turned away from the light: ambient only
    assert np.isposinf(r.depth[miss]).all() and np.isnan(r.normal[miss]).all() and (r.shaded[miss] == 0).all()

