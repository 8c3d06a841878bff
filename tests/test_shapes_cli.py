"""Tests of the shape registry and of `recon sample`, `recon polygonize` and `recon render` (run in-process)."""
import json
import re

import numpy as np
import pytest
from numpy.testing import assert_allclose

from reconstruction.cli import main
from reconstruction.fields.base import Field
from reconstruction.shapes import SHAPES, ShapeSpec, describe_shapes, get_shape, shape_names, shape_params


def _cli(argv, capsys):
    code = main(argv)
    out, err = capsys.readouterr()
    return code, out, err


# ---------------------------------------------------------------- registry

def test_registry_lists_named_specs_with_one_line_descriptions():
    names = shape_names()
    assert len(names) >= 10 and names == list(SHAPES)
    for want in ("sphere", "ellipsoid", "torus", "cylinder_capped", "cube_minus_sphere", "metaball_blob",
                 "superellipsoid", "ratioquadric", "supertoroid", "thin_plate", "close_spheres"):
        assert want in SHAPES
    for name, spec in SHAPES.items():
        assert isinstance(spec, ShapeSpec) and spec.name == name
        assert spec.description and "\n" not in spec.description
        json.dumps(shape_params(name))  # every default is JSON, so a sidecar can hold it
    text = describe_shapes()
    assert all(f"{s.name}" in text and s.description in text for s in SHAPES.values())


@pytest.mark.parametrize("name", list(SHAPES))
def test_every_shape_is_a_closed_field_inside_its_bounds(name):
    from reconstruction.polygonize import marching_cubes

    field = get_shape(name)
    assert isinstance(field, Field)
    lo, hi = field.bounds
    assert np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(hi > lo)
    res = 96 if name == "thin_plate" else 40
    mesh = marching_cubes(field, resolution=res)
    assert mesh.is_watertight and mesh.volume > 0
    slack = 1e-9 + 2 * float(np.max(hi - lo)) / res
    assert np.all(mesh.vertices >= lo - slack) and np.all(mesh.vertices <= hi + slack)
    # Sign convention: a point outside the bounds is outside the solid.
    far = np.asarray(hi) + (np.asarray(hi) - np.asarray(lo))
    assert field.value(far[None])[0] > 0


def _on(field, pts):
    return np.abs(field.value(np.asarray(pts, float)))


def test_sphere_and_ellipsoid_parameters():
    s = get_shape("sphere", radius=2.0, center=[1.0, 0.0, 0.0])
    assert _on(s, [[3.0, 0, 0], [1.0, 2.0, 0], [1, 0, -2.0]]).max() < 1e-12
    assert s.value([[1.0, 0, 0]])[0] < 0 < s.value([[3.5, 0, 0]])[0]
    e = get_shape("ellipsoid")
    assert _on(e, [[1.0, 0, 0], [0, 0.7, 0], [0, 0, 0.5]]).max() < 1e-12


def test_cube_minus_sphere_has_corners_but_no_core():
    f = get_shape("cube_minus_sphere", half=1.0, radius=1.25)
    assert f.value([[0.95, 0.95, 0.95]])[0] < 0          # corner material remains
    assert f.value([[0.0, 0.0, 0.0]])[0] > 0             # the centre is carved
    assert f.value([[0.0, 0.0, 0.99]])[0] > 0            # the sphere pierces each face
    assert f.value([[0.0, 0.9, 0.9]])[0] < 0             # edge midpoints stay (|p| = 1.27 > 1.25)
    # The faces are exact planes and the carved part an exact sphere.
    assert _on(f, [[1.0, 0.9, 0.9], [0.9, 1.0, -0.9]]).max() < 1e-12
    p = 1.25 * np.array([[0.6, 0.6, 0.52915026]])
    assert _on(f, p).max() < 1e-7
    # Sharp crease: the normal jumps between the two faces meeting at an edge.
    n = f.normal([[1 - 1e-6, 1.0, 0.95], [1.0, 1 - 1e-6, 0.95]])
    assert_allclose(n, [[0, 1, 0], [1, 0, 0]], atol=1e-12)


def test_thin_plate_thickness_and_rounded_rim():
    t = 0.04
    f = get_shape("thin_plate", radius=1.0, thickness=t)
    assert _on(f, [[0, 0, t / 2], [0.5, 0.3, -t / 2], [1.0 + t / 2, 0, 0]]).max() < 1e-12
    assert f.value([[0.3, 0.0, 0.0]])[0] < 0 < f.value([[0.3, 0.0, t]])[0]
    # The rim is the half torus: 45 degrees round it, at distance t/2 from the disc's edge circle.
    c = np.cos(np.pi / 4) * t / 2
    assert _on(f, [[1.0 + c, 0.0, c]]).max() < 1e-12
    with pytest.raises(ValueError, match="thickness must be < radius"):
        get_shape("thin_plate", radius=0.1, thickness=0.2)


def test_close_spheres_are_two_sheets():
    f = get_shape("close_spheres", radius=1.0, gap=0.1)
    assert _on(f, [[1.0, 0, 0], [0, 0.9, 0]]).max() < 1e-12
    assert f.value([[0.0, 0, 0]])[0] > 0 and f.value([[0.95, 0, 0]])[0] < 0 and f.value([[1.1, 0, 0]])[0] > 0
    # The inner sheet's outward normal points to the centre.
    assert_allclose(f.normal([[0.0, 0.9, 0.0]]), [[0, -1, 0]], atol=1e-12)
    with pytest.raises(ValueError, match="gap must be < radius"):
        get_shape("close_spheres", radius=1.0, gap=1.0)


def test_cylinder_capped_and_linked_tori():
    f = get_shape("cylinder_capped", radius=0.5, height=2.0)
    assert _on(f, [[0.5, 0, 0.3], [0.1, 0.2, 1.0], [0, -0.3, -1.0]]).max() < 1e-12
    assert f.value([[0, 0, 1.01]])[0] > 0 and f.value([[0, 0, 0.99]])[0] < 0
    lt = get_shape("linked_tori", R=1.0, r=0.25)
    # Second ring: in the xz-plane about (1, 0, 0); each core passes through the other's hole.
    assert _on(lt, [[1.0, 0, 1.25], [1.0, 0, 0.75], [1.25, 0, 0]]).max() < 1e-9
    assert lt.value([[1.0, 0.0, 0.0]])[0] < 0   # on the first ring's core
    assert lt.value([[1.0, 0.0, 1.0]])[0] < 0   # on the second ring's core


def test_names_are_case_and_hyphen_tolerant_and_params_merge():
    a = get_shape("Cylinder-Capped")
    b = get_shape("cylinder_capped")
    p = np.array([[0.3, 0.1, 0.2], [0.7, 0, 0]])
    assert_allclose(a.value(p), b.value(p))
    full = shape_params("torus", r=0.2)
    assert full == {"R": 1.0, "r": 0.2, "center": [0.0, 0.0, 0.0]}
    assert shape_params("sphere", center=np.array([1, 2, 3]))["center"] == [1, 2, 3]


def test_registry_errors():
    with pytest.raises(ValueError, match=r"unknown shape 'teapot'; known shapes: sphere, "):
        get_shape("teapot")
    with pytest.raises(TypeError, match=r"shape 'sphere' has no parameter 'raduis'; it takes: radius, center"):
        get_shape("sphere", raduis=1.0)
    with pytest.raises(TypeError, match="name must be a shape name"):
        get_shape(3)
    with pytest.raises(ValueError, match=r"radius must be in \(half, sqrt\(3\) half\)"):
        get_shape("cube_minus_sphere", radius=2.0)


# ---------------------------------------------------------------- CLI: help

@pytest.mark.parametrize("command", ["sample", "polygonize", "render"])
def test_help_lists_shapes_with_descriptions(command, capsys):
    with pytest.raises(SystemExit) as exc:
        main([command, "--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    for spec in SHAPES.values():
        assert spec.name in out and spec.description in out


# ---------------------------------------------------------------- CLI: sample

def test_sample_writes_a_cloud_open3d_and_trimesh_read(tmp_path, capsys):
    import open3d as o3d
    import trimesh

    out = tmp_path / "s.ply"
    code, stdout, err = _cli(["sample", "sphere", "-o", str(out), "--points", "1500", "--noise", "0.01",
                              "--seed", "3", "--resolution", "32", "--sidecar", str(tmp_path / "s.json")], capsys)
    assert code == 0, err
    pc = o3d.io.read_point_cloud(str(out))
    pts = np.asarray(pc.points)
    assert pts.shape == (1500, 3) and pc.has_normals()
    r = np.linalg.norm(pts, axis=1)
    assert np.abs(r - 1).max() < 4.5 * 0.01 and abs(np.std(r - 1) / 0.01 - 1) < 0.1
    assert np.asarray(trimesh.load(out).vertices).shape == (1500, 3)
    side = json.loads((tmp_path / "s.json").read_text())
    assert side["shape"] == "sphere" and side["params"] == {"radius": 1.0, "center": [0.0, 0.0, 0.0]}
    assert side["sampler"] == "sample_surface" and side["seed"] == 3 and side["n_points"] == 1500
    assert side["sampler_params"]["noise"] == 0.01 and side["sampler_params"]["n"] == 1500
    assert side["spacing"] == pytest.approx(np.sqrt(4 * np.pi / 1500), rel=0.01)
    assert side["command"][:3] == ["recon", "sample", "sphere"]


def test_sample_same_seed_same_bytes_other_seed_other_bytes(tmp_path, capsys):
    args = ["sample", "torus", "--points", "800", "--noise", "0.005", "--resolution", "24", "--outliers", "0.05"]
    for name, seed in (("a", "1"), ("b", "1"), ("c", "2")):
        assert _cli(args + ["-o", str(tmp_path / f"{name}.ply"), "--seed", seed], capsys)[0] == 0
    a, b, c = ((tmp_path / f"{n}.ply").read_bytes() for n in "abc")
    assert a == b and a != c


def test_sample_sidecar_command_remakes_the_file_bit_for_bit(tmp_path, capsys, monkeypatch):
    out = tmp_path / "d.ply"
    argv = ["sample", "ellipsoid", "-o", str(out), "--points", "700", "--seed", "5", "--resolution", "24",
            "--density", "x:0.2", "--outliers", "0.1", "--param", "semi_axes=[1.0, 0.5, 0.4]",
            "--sidecar", str(tmp_path / "d.json")]
    assert _cli(argv, capsys)[0] == 0
    side = json.loads((tmp_path / "d.json").read_text())
    assert side["params"]["semi_axes"] == [1.0, 0.5, 0.4]
    assert side["sampler_params"]["density"] == {"axis": "x", "min_ratio": 0.2}
    assert len(side["outlier_indices"]) == 70
    sub = tmp_path / "again"
    sub.mkdir()
    monkeypatch.chdir(sub)
    assert side["command"][0] == "recon" and side["file"] == "d.ply"
    assert _cli(side["command"][1:], capsys)[0] == 0
    assert (sub / "d.ply").read_bytes() == out.read_bytes()


def test_sample_scan_views_records_viewpoints(tmp_path, capsys):
    from reconstruction.io import read_cloud

    out = tmp_path / "scan.ply"
    code, _, err = _cli(["sample", "torus", "-o", str(out), "--scan-views", "3", "--scan-width", "24",
                         "--scan-height", "20", "--seed", "0", "--sidecar", str(tmp_path / "scan.json")], capsys)
    assert code == 0, err
    side = json.loads((tmp_path / "scan.json").read_text())
    assert side["sampler"] == "scan" and len(side["sampler_params"]["viewpoints"]) == 3
    cloud = read_cloud(str(out))
    assert len(cloud) == side["n_points"] > 100
    eyes = np.array(side["sampler_params"]["viewpoints"])
    assert_allclose(np.linalg.norm(eyes, axis=1), 1.5 * np.linalg.norm([2.7, 2.7, 0.7]))
    # Each point faces at least one of the scanners (no back-side points).
    to_eye = eyes[None, :, :] - cloud.points[:, None, :]
    facing = np.einsum("nkj,nj->nk", to_eye, get_shape("torus").normal(cloud.points)) > 0
    assert facing.any(axis=1).all()


def test_sample_xyz_output_has_points_only(tmp_path, capsys):
    out = tmp_path / "s.xyz"
    assert _cli(["sample", "sphere", "-o", str(out), "--points", "300", "--resolution", "16"], capsys)[0] == 0
    rows = np.loadtxt(out)
    assert rows.shape[0] == 300 and rows.shape[1] in (3, 6)
    assert_allclose(np.linalg.norm(rows[:, :3], axis=1), 1.0, atol=1e-6)


@pytest.mark.parametrize("argv, code, match", [
    (["sample", "teapot", "-o", "{d}/x.ply"], 2, "unknown shape 'teapot'"),
    (["sample", "sphere", "-o", "{d}/x.obj"], 2, r"--output .*the extension must be one of \.ply, \.xyz"),
    (["sample", "sphere", "-o", "{d}/x.ply", "--points", "-5"], 2, "n must be >= 0"),
    (["sample", "sphere", "-o", "{d}/x.ply", "--outliers", "2"], 2, r"outliers must be in \[0, 1\]"),
    (["sample", "sphere", "-o", "{d}/x.ply", "--param", "radius"], 2, "--param must look like KEY=VALUE"),
    (["sample", "sphere", "-o", "{d}/x.ply", "--param", "size=2"], 2, "shape 'sphere' has no parameter 'size'"),
    (["sample", "sphere", "-o", "{d}/x.ply", "--scan-views", "2", "--dropout", "1"], 2, r"dropout must be in"),
    (["polygonize", "sphere", "-o", "{d}/x.jpg"], 2, r"the extension must be one of \.ply, \.obj"),
    (["polygonize", "metaball_blob", "-o", "{d}/x.ply", "--resolution", "16", "--param", "threshold=10"], 2,
     "no zero crossing"),  # an algorithm failure is a library error too: exit 2 like the rest
    (["render", "{d}/missing.ply", "-o", "{d}/x.png"], 2, "no such file"),
    (["render", "sphere", "-o", "{d}/x.jpg"], 2, r"the extension must be one of \.png"),
    (["render", "sphere", "-o", "{d}/x.png", "--depth", "{d}/d.txt"], 2, r"--depth .*\.npy"),
    (["render", "sphere", "-o", "{d}/x.png", "--elevation", "95"], 2, r"elevation must be in \(-90, 90\)"),
])
def test_cli_errors_name_the_problem(argv, code, match, tmp_path, capsys):
    got, _, err = _cli([a.format(d=tmp_path) for a in argv], capsys)
    assert got == code
    assert re.search(match, err), err


def test_sample_density_argument_must_be_axis_colon_ratio(capsys):
    with pytest.raises(SystemExit):
        main(["sample", "sphere", "-o", "x.ply", "--density", "x0.2"])
    assert "--density must look like AXIS:MIN_RATIO" in capsys.readouterr().err


def test_render_of_a_text_file_that_is_no_mesh(tmp_path, capsys):
    bad = tmp_path / "bad.ply"
    bad.write_text("not a ply\n")
    code, _, err = _cli(["render", str(bad), "-o", str(tmp_path / "x.png")], capsys)
    assert code == 2 and "bad.ply" in err


# ---------------------------------------------------------------- CLI: polygonize and render

@pytest.mark.parametrize("ext", ["ply", "obj", "stl", "off"])
def test_polygonize_writes_a_closed_mesh_trimesh_reads(ext, tmp_path, capsys):
    import trimesh

    out = tmp_path / f"m.{ext}"
    code, _, err = _cli(["polygonize", "sphere", "-o", str(out), "--resolution", "24", "--param", "radius=0.5"],
                        capsys)
    assert code == 0, err
    mesh = trimesh.load(out, force="mesh")
    assert mesh.is_watertight
    # An inscribed polyhedron: volume just below the ball's 4/3 pi r^3, within the O(h^2) of a 24-cell grid.
    v = 4 / 3 * np.pi * 0.5 ** 3
    assert 0.95 * v < mesh.volume < 1.0 * v + 1e-9


def test_polygonize_project_puts_vertices_on_the_surface(tmp_path, capsys):
    import open3d as o3d

    out = tmp_path / "t.ply"
    assert _cli(["polygonize", "torus", "-o", str(out), "--resolution", "24", "--project"], capsys)[0] == 0
    mesh = o3d.io.read_triangle_mesh(str(out))
    v = np.asarray(mesh.vertices)
    assert len(mesh.triangles) > 0
    assert np.abs(get_shape("torus").value(v)).max() < 1e-6


def test_render_shape_and_mesh_agree_and_depth_is_the_range(tmp_path, capsys):
    from PIL import Image

    png, npy = tmp_path / "s.png", tmp_path / "s.npy"
    code, _, err = _cli(["render", "sphere", "-o", str(png), "--width", "40", "--height", "30", "--azimuth", "0",
                         "--elevation", "0", "--distance", "4", "--depth", str(npy)], capsys)
    assert code == 0, err
    img = Image.open(png)
    assert img.size == (40, 30)
    depth = np.load(npy)
    assert depth.shape == (30, 40) and depth.dtype == np.float32
    # A pixel near the centre sees the sphere at range 4 - 1 = 3.
    assert depth[15, 20] == pytest.approx(3.0, abs=2e-3)
    hit = np.isfinite(depth)
    assert 0.05 < hit.mean() < 0.9
    # The same sphere as a fine mesh file renders the same silhouette up to edge pixels.
    mesh = tmp_path / "m.ply"
    assert _cli(["polygonize", "sphere", "-o", str(mesh), "--resolution", "64", "--project"], capsys)[0] == 0
    npy2 = tmp_path / "m.npy"
    assert _cli(["render", str(mesh), "-o", str(tmp_path / "m.png"), "--width", "40", "--height", "30",
                 "--azimuth", "0", "--elevation", "0", "--distance", "4", "--depth", str(npy2)], capsys)[0] == 0
    depth2 = np.load(npy2)
    assert np.count_nonzero(np.isfinite(depth2) != hit) <= 0.02 * hit.size
    both = hit & np.isfinite(depth2)
    assert np.abs(depth2[both] - depth[both]).max() < 0.01
