"""reconstruct(): stages, progress, units, colours, errors; `recon reconstruct` and `recon render` of a cloud."""
import numpy as np
import pytest
import trimesh
from numpy.testing import assert_allclose

from reconstruction.cli import main
from reconstruction.cloud import PointCloud
from reconstruction.errors import TooFewPointsError
from reconstruction.io import read_cloud, read_mesh, write_cloud
from reconstruction.pipeline import STAGES, auto_resolution, build_field, preprocess, reconstruct


def sphere_points(n=4000, radius=1.0, noise=0.003, seed=0):
    rng = np.random.default_rng(seed)
    p = rng.normal(size=(n, 3))
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    return p * (radius + noise * rng.normal(size=(n, 1)))


@pytest.fixture(scope="module")
def sphere_rec():
    calls = []
    rec = reconstruct(PointCloud(sphere_points()), resolution=48, progress=lambda s, f: calls.append((s, f)))
    return rec, calls


def test_progress_reports_every_stage_in_order(sphere_rec):
    rec, calls = sphere_rec
    stages = [s for s, f in calls if f == 0.0]
    assert stages == list(STAGES)
    assert calls[-1] == ("postprocess", 1.0)
    assert all(0.0 <= f <= 1.0 for _, f in calls)
    assert set(STAGES) <= set(rec.timings) and rec.timings["total"] >= max(rec.timings[s] for s in STAGES)


@pytest.mark.slow
def test_progress_moves_inside_the_long_stages(sphere_rec):
    # Not just 0 and 1 per stage: the fraction grows inside neighbourhoods and polygonize
    # (blocks of Dijkstra lists, bricks meshed), never backwards within a stage.
    _, calls = sphere_rec
    for stage in ("normals", "neighbourhoods", "polygonize"):
        fr = [f for s, f in calls if s == stage]
        inner = [f for f in fr if 0.0 < f < 1.0]
        assert len(set(inner)) >= 2, (stage, fr)
        assert fr == sorted(fr), (stage, fr)


def test_sphere_mesh_is_closed_outward_and_accurate(sphere_rec):
    rec, _ = sphere_rec
    m = rec.mesh
    assert rec.stats["points_in"] == 4000 and rec.stats["triangles"] == len(m.faces)
    assert m.is_watertight and m.volume > 0
    r = np.linalg.norm(m.vertices, axis=1)
    assert np.abs(r - 1).max() < 0.02
    # Vertex normals from the field point outward.
    assert np.min(np.einsum("ij,ij->i", m.vertex_normals, m.vertices / r[:, None])) > 0.9
    # No duplicate vertices.
    assert len(np.unique(np.round(m.vertices, 12), axis=0)) == len(m.vertices)


@pytest.mark.slow
def test_result_is_in_input_units_and_position():
    """A scaled and moved copy of the cloud gives the scaled and moved mesh (the pipeline works
    in a canonical unit box internally)."""
    p = sphere_points(3000, seed=1)
    a = reconstruct(PointCloud(p), resolution=40)
    s, t = 250.0, np.array([1000.0, -20.0, 5.0])
    b = reconstruct(PointCloud(p * s + t), resolution=40)
    assert len(a.mesh.faces) == len(b.mesh.faces)
    assert_allclose(b.mesh.vertices, a.mesh.vertices * s + t, rtol=1e-9, atol=1e-9 * s)
    assert_allclose(b.stats["median_bandwidth"], a.stats["median_bandwidth"] * s, rtol=1e-9)


@pytest.mark.slow
def test_colours_come_from_nearest_points():
    p = sphere_points(3000, seed=2)
    colors = np.where(p[:, 2:3] > 0, [[255, 0, 0]], [[0, 0, 255]]).astype(np.uint8)
    rec = reconstruct(PointCloud(p, colors=colors), resolution=40)
    vc = rec.mesh.visual.vertex_colors[:, :3]
    z = rec.mesh.vertices[:, 2]
    assert (vc[z > 0.2] == [255, 0, 0]).all() and (vc[z < -0.2] == [0, 0, 255]).all()


def test_preprocess_merges_duplicates_and_is_deterministic():
    p = sphere_points(500, seed=3)
    dup = np.r_[p, p[:100]]
    c1 = preprocess(PointCloud(dup))
    c2 = preprocess(PointCloud(dup))
    assert len(c1.cloud) == 500
    assert_allclose(c1.cloud.points, c2.cloud.points)
    assert_allclose(c1.cloud.points * c1.scale + c1.center, p[c1.kept])
    assert sorted(c1.kept) == list(range(500))


def test_auto_resolution_follows_spacing():
    dense, sparse = sphere_points(20000, seed=4), sphere_points(2000, seed=4)
    assert auto_resolution(dense) > 2.5 * auto_resolution(sparse) / 1.2
    assert auto_resolution(dense, max_resolution=64) == 64


@pytest.mark.parametrize("name,plain", [("sphere_noisy", True), ("thin_plate", False), ("cube_minus_sphere", False)])
def test_the_automatic_grid_is_coarser_only_on_a_plain_surface(name, plain):
    """A smooth closed surface is meshed at PLAIN_VOXEL nearest-point distances; a wall one
    spacing thick and a part with creases keep one (`pipeline.plain_surface`)."""
    from pathlib import Path

    from reconstruction.metrics import evaluate
    from reconstruction.pipeline import PLAIN_VOXEL, plain_surface
    from reconstruction.shapes import get_shape

    root = Path(__file__).resolve().parents[1] / "sample_clouds"
    rec = reconstruct(read_cloud(root / f"{name}.ply"))
    assert plain_surface(rec.field) == plain
    fine = auto_resolution(rec.field.points, tree=rec.field.tree)
    coarse = auto_resolution(rec.field.points, tree=rec.field.tree, voxel=PLAIN_VOXEL)
    assert coarse < fine / 1.4
    assert rec.stats["resolution"] == (coarse if plain else fine)
    if plain:  # the coarser grid costs nothing measurable at the F-score's tolerance
        import json

        side = json.loads((root / f"{name}.json").read_text())
        m = evaluate(rec.mesh, get_shape(side["shape"], **side["params"]), n_samples=50_000)
        assert m["f_score"] >= 0.9999 and rec.stats["watertight"]


@pytest.mark.parametrize("kw,match", [
    (dict(graph="mst"), "graph must be one of"),
    (dict(kernel="box"), "kernel must be one of"),
    (dict(distance="l1"), "distance must be one of"),
    (dict(k=0), "k must be an integer"),
    (dict(bandwidth="wide"), "bandwidth must be"),
    (dict(bandwidth=0.0), "bandwidth must be 'auto' or a positive number"),
    (dict(min_fragment=1.0), r"min_fragment must be a number in \[0, 1\)"),
    (dict(resolution=600), r"resolution must be 'auto' or an integer in \[16, 512\]"),
    (dict(outlier_filter="yes"), "outlier_filter must be True or False"),
    (dict(resolution=8), "resolution must be"),
    (dict(resolution="fine"), "resolution must be"),
])
def test_bad_parameters_are_rejected(kw, match):
    with pytest.raises(ValueError, match=match):
        reconstruct(PointCloud(sphere_points(200)), **kw)


def test_too_few_points():
    with pytest.raises(TooFewPointsError, match="at least 10 distinct points"):
        reconstruct(PointCloud(np.repeat(sphere_points(5), 4, axis=0)))


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["knn", "delaunay"])
def test_other_graphs_reconstruct_the_sphere(kind):
    rec = reconstruct(PointCloud(sphere_points(3000, seed=5)), graph=kind, resolution=40)
    assert np.abs(np.linalg.norm(rec.mesh.vertices, axis=1) - 1).max() < 0.03


@pytest.mark.slow
@pytest.mark.parametrize("kernel", ["gauss", "cubic", "tricube"])
def test_other_kernels_reconstruct_the_sphere(kernel):
    rec = reconstruct(PointCloud(sphere_points(3000, seed=6)), kernel=kernel, resolution=40)
    assert np.abs(np.linalg.norm(rec.mesh.vertices, axis=1) - 1).max() < 0.03


@pytest.mark.slow
def test_cli_reconstruct_every_format(tmp_path, capsys):
    src = tmp_path / "scan.xyz"
    write_cloud(PointCloud(sphere_points(2000, seed=7)), src)
    for fmt in ("ply", "obj", "stl", "off", "glb"):
        out = tmp_path / f"mesh.{fmt}"
        assert main(["reconstruct", str(src), "-o", str(out), "--resolution", "32", "-q"]) == 0
        m = read_mesh(out) if fmt != "glb" else trimesh.load(out, force="mesh")
        assert len(m.faces) > 100
        assert np.abs(np.linalg.norm(m.vertices, axis=1) - 1).max() < 0.05
    assert "triangles" in capsys.readouterr().out
    assert main(["reconstruct", str(src), "-o", str(tmp_path / "x.abc"), "-q"]) == 2


def test_cli_reconstruct_to_ply_imports_no_trimesh_and_the_lazy_mesh_has_the_same_arrays(tmp_path):
    import subprocess
    import sys

    src, out = tmp_path / "scan.ply", tmp_path / "mesh.ply"
    write_cloud(PointCloud(sphere_points(2000, seed=9)), src)
    code = ("import sys\nfrom service.cli import main\n"
            f"rc = main(['reconstruct', {str(src)!r}, '-o', {str(out)!r}, '--resolution', '32', '-q'])\n"
            "print(rc, 'trimesh' in sys.modules)\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert r.stdout.split()[-2:] == ["0", "False"], r.stderr[-2000:]  # after the summary line
    rec = reconstruct(read_cloud(src), resolution=32)
    assert "trimesh" not in type(rec.mesh_data).__module__
    mesh = rec.mesh
    assert isinstance(mesh, trimesh.Trimesh) and rec.mesh is mesh  # built once
    assert np.array_equal(mesh.vertices, rec.mesh_data.vertices)
    assert np.array_equal(mesh.faces, rec.mesh_data.faces)
    assert np.array_equal(mesh.vertex_normals, rec.mesh_data.vertex_normals)
    assert mesh.metadata["grid"]["spacing"] == rec.mesh_data.metadata["grid"]["spacing"]
    # The file holds the same mesh (float32 positions).
    written = read_mesh(out)
    assert written.faces.shape == mesh.faces.shape
    assert_allclose(written.vertices, mesh.vertices, atol=1e-6)


@pytest.mark.slow
def test_cli_render_cloud_ray_casts_the_mls_surface(tmp_path):
    src = tmp_path / "scan.xyz"
    write_cloud(PointCloud(sphere_points(3000, seed=8)), src)
    out, depth = tmp_path / "img.png", tmp_path / "d.npy"
    assert main(["render", str(src), "-o", str(out), "--width", "64", "--height", "48", "--depth", str(depth)]) == 0
    d = np.load(depth)
    assert d.shape == (48, 64) and np.isfinite(d).mean() > 0.05
    # The same camera flags frame the cloud's implicit surface like the render of its mesh (the
    # field's bounds are padded by the kernel support; the camera frames its points).
    mesh, mesh_depth = tmp_path / "m.ply", tmp_path / "md.npy"
    assert main(["reconstruct", str(src), "-o", str(mesh), "--resolution", "48", "-q"]) == 0
    assert main(["render", str(mesh), "-o", str(tmp_path / "m.png"), "--width", "64", "--height", "48",
                 "--depth", str(mesh_depth)]) == 0
    hit_implicit, hit_mesh = np.isfinite(d).mean(), np.isfinite(np.load(mesh_depth)).mean()
    assert abs(hit_implicit - hit_mesh) < 0.03 * hit_mesh, (hit_implicit, hit_mesh)


@pytest.mark.slow
def test_build_field_is_in_input_units():
    p = sphere_points(3000, seed=9) * 10 + 3
    f = build_field(PointCloud(p))
    hits = f.intersect(np.array([[3.0, 3.0, -30.0]]), np.array([[0.0, 0.0, 1.0]]))
    # The MLS sphere of radius 10 around (3, 3, 3): first hit at z = -7, t = 23 (within noise and fit bias).
    assert abs(hits.t[0] - 23.0) < 0.1
    assert_allclose(hits.normal[0], [0, 0, -1], atol=0.05)


def test_points_on_a_line_are_refused():
    from reconstruction.errors import DegenerateCloudError

    t = np.linspace(0.0, 1.0, 1000)[:, None] * np.array([[1.0, 2.0, 3.0]])
    with pytest.raises(DegenerateCloudError, match="the points span no surface: they lie on a line"):
        reconstruct(PointCloud(t))
    flat = np.c_[np.random.default_rng(1).uniform(size=(2000, 2)), np.zeros(2000)]  # a plane is a surface
    assert len(reconstruct(PointCloud(flat), resolution=32).mesh.faces) > 0


@pytest.mark.slow
def test_a_point_at_1e300_is_dropped_by_the_filter_and_refused_without_it():
    from reconstruction.errors import DegenerateCloudError

    p = sphere_points(2000, noise=0.0, seed=3)
    q = p.copy()
    q[17] = [1e300, 0.0, 0.0]
    rec = reconstruct(PointCloud(q), resolution=32)
    ref = reconstruct(PointCloud(np.delete(p, 17, axis=0)), resolution=32)
    assert rec.stats["points_after_preprocess"] == 1999
    assert_allclose(rec.mesh.bounds, ref.mesh.bounds, atol=1e-12)
    with pytest.raises(DegenerateCloudError, match=r"point 17 at \[1e\+300, 0.0, 0.0\]"):
        reconstruct(PointCloud(q), outlier_filter=False)


@pytest.mark.slow
@pytest.mark.parametrize("scale", [1e-300, 1e-150, 1e150, 1e300])
def test_any_float64_scale_gives_the_same_mesh(scale):
    p = sphere_points(2000, noise=0.0, seed=4)
    ref = reconstruct(PointCloud(p), resolution=32)
    rec = reconstruct(PointCloud(p * scale), resolution=32)
    np.testing.assert_array_equal(rec.mesh.faces, ref.mesh.faces)
    assert_allclose(rec.mesh.vertices / scale, ref.mesh.vertices, rtol=0, atol=1e-9)


@pytest.mark.slow
def test_points_that_are_no_surface_warn_and_a_surface_does_not(tmp_path, capsys):
    from reconstruction.errors import SurfaceFitWarning

    cube = PointCloud(np.random.default_rng(0).uniform(-1, 1, size=(3000, 3)))
    with pytest.warns(SurfaceFitWarning, match="do not look like a surface"):
        rec = reconstruct(cube, resolution=32)
    assert rec.stats["planarity"] < 0.5 and len(rec.warnings) == 1
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error", SurfaceFitWarning)
        ok = reconstruct(PointCloud(sphere_points(3000)), resolution=32)
    assert ok.stats["planarity"] > 0.9 and ok.warnings == []
    # The command line says it in one line on stderr, and still writes the mesh (exit 0).
    src = tmp_path / "cube.xyz"
    write_cloud(cube, src)
    assert main(["reconstruct", str(src), "-o", str(tmp_path / "cube.ply"), "--resolution", "32", "-q"]) == 0
    err = capsys.readouterr().err
    assert err.count("warning:") == 1 and "do not look like a surface" in err
    assert (tmp_path / "cube.ply").stat().st_size > 0


@pytest.mark.slow
def test_target_faces_decimates_keeping_the_mesh_closed_and_close():
    from reconstruction.metrics import chamfer_distance

    cloud = PointCloud(sphere_points(4000))
    full = reconstruct(cloud, resolution=48)
    small = reconstruct(cloud, resolution=48, target_faces=2000)
    assert full.stats["watertight"] and small.stats["watertight"]
    assert small.stats["triangles_before_simplification"] == len(full.mesh.faces) > 2000
    assert abs(len(small.mesh.faces) - 2000) <= 20 and small.stats["triangles"] == len(small.mesh.faces)
    assert small.mesh.volume > 0  # still outward
    # The decimated sphere stays within a small fraction of the full one's accuracy.
    r = np.linalg.norm(small.mesh.vertices, axis=1)
    assert np.abs(r - 1).max() < 0.02
    assert chamfer_distance(small.mesh, full.mesh, n_samples=20_000).mean < 0.005
    n = small.mesh.vertex_normals
    assert np.all(np.einsum("ij,ij->i", n, small.mesh.vertices / r[:, None]) > 0.9)


def test_ply_is_written_as_float32_unless_asked(tmp_path):
    import trimesh

    from reconstruction.io import mesh_bytes

    m = trimesh.creation.icosphere(subdivisions=3)
    m.vertices[:] *= 1.0 + 1e-12  # not representable in float32
    f32, f64 = mesh_bytes(m, "ply"), mesh_bytes(m, "ply", precision="float64")
    assert b"property float x" in f32 and b"property double x" in f64
    assert len(f64) - len(f32) >= 12 * len(m.vertices)  # 4 bytes saved per coordinate
    back32, back64 = read_mesh(f32, format="ply"), read_mesh(f64, format="ply")
    assert np.array_equal(back64.vertices, m.vertices)
    assert np.abs(back32.vertices - m.vertices).max() < 1e-6 and not np.array_equal(back32.vertices, m.vertices)
    with pytest.raises(ValueError, match="precision must be one of"):
        mesh_bytes(m, "ply", precision="float16")


@pytest.mark.slow
def test_render_of_a_cloud_and_evaluate_show_progress(tmp_path, capsys):
    src = tmp_path / "scan.xyz"
    write_cloud(PointCloud(sphere_points(2000, seed=3)), src)
    assert main(["render", str(src), "-o", str(tmp_path / "a.png"), "--width", "48", "--height", "32"]) == 0
    err = capsys.readouterr().err
    for stage in ("graph", "neighbourhoods", "ray casting"):
        assert stage in err, (stage, err[-500:])
    assert "100%" in err
    assert main(["render", str(src), "-o", str(tmp_path / "b.png"), "--width", "48", "--height", "32", "-q"]) == 0
    assert "%|" not in capsys.readouterr().err
    mesh = tmp_path / "m.ply"
    assert main(["reconstruct", str(src), "-o", str(mesh), "--resolution", "32", "-q"]) == 0
    capsys.readouterr()
    assert main(["evaluate", str(mesh), "--truth", "sphere", "--samples", "5000"]) == 0
    err = capsys.readouterr().err
    assert "metrics" in err and "100%" in err
