"""Tests of reconstruction.io: cloud and mesh readers and writers, their interop and their errors."""
import io
import struct
import tracemalloc

import numpy as np
import pytest
from hypothesis import given, strategies as st
from hypothesis.extra import numpy as hnp

import reconstruction.io as rio
from reconstruction.cloud import PointCloud
from reconstruction.errors import CloudFormatError, TooFewPointsError
from reconstruction.io import las as las_module
from reconstruction.io._text import parse_rows, scan_text
from reconstruction.io._kernels import walk_rows as _walk_rows
from reconstruction.io.ply import _uniform_list_end

RNG = np.random.default_rng(20240607)


def unit(v):
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def make_cloud(n=25, *, normals=True, colors=True, rng=RNG):
    p = rng.normal(size=(n, 3)) * 10
    nn = unit(rng.normal(size=(n, 3))) if normals else None
    cc = rng.integers(0, 256, (n, 3), dtype=np.uint8) if colors else None
    return PointCloud(p, nn, cc)


def same_bits(a, b):
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    return a.shape == b.shape and np.array_equal(a.view(np.int64), b.view(np.int64))


def assert_same_cloud(got, want):
    assert same_bits(got.points, want.points)
    assert (got.normals is None) == (want.normals is None)
    if want.normals is not None:
        assert same_bits(got.normals, want.normals)
    assert (got.colors is None) == (want.colors is None)
    if want.colors is not None:
        assert got.colors.dtype == np.uint8
        np.testing.assert_array_equal(got.colors, want.colors)


def ply_header(encoding, elements, comments=()):
    lines = ["ply", f"format {encoding} 1.0", *comments]
    for name, count, props in elements:
        lines.append(f"element {name} {count}")
        lines += [f"property {p}" for p in props]
    lines.append("end_header")
    return ("\n".join(lines) + "\n").encode()


XYZ_FLOAT = ["float x", "float y", "float z"]
XYZ_DOUBLE = ["double x", "double y", "double z"]


def ascii_ply(rows, props=XYZ_FLOAT, count=None, before=(), after=()):
    """ASCII PLY with a vertex element of text rows and optional (name, rows, props) elements around it."""
    elements = [(n, len(r), p) for n, r, p in before] + [("vertex", len(rows) if count is None else count, props)]
    elements += [(n, len(r), p) for n, r, p in after]
    body = [r for _, rs, _ in before for r in rs] + list(rows) + [r for _, rs, _ in after for r in rs]
    return ply_header("ascii", elements) + ("\n".join(body) + "\n").encode()


SQUARE = ["0 0 0", "1 0 0", "1 1 0", "0 1 0"]


# ------------------------------------------------------------------------------ round trips (ours)

@pytest.mark.parametrize("normals", [False, True])
@pytest.mark.parametrize("colors", [False, True])
@pytest.mark.parametrize("fmt,binary", [("ply", True), ("ply", False), ("xyz", True)])
def test_writer_then_reader_is_exact(fmt, binary, normals, colors):
    cloud = make_cloud(normals=normals, colors=colors)
    data = rio.cloud_bytes(cloud, fmt, binary=binary)
    got = rio.read_cloud(data, format=fmt)
    assert_same_cloud(got, cloud)
    assert got.meta["format"] == fmt


def test_extreme_doubles_round_trip_exactly():
    p = np.array([[5e-324, -0.0, 1.7976931348623157e308], [0.1, 1 / 3, -2.2250738585072014e-308],
                  [123456789.123456789, -1e-300, 2.0 ** 60]])
    cloud = PointCloud(p)
    for fmt, binary in [("ply", True), ("ply", False), ("xyz", True)]:
        got = rio.read_cloud(rio.cloud_bytes(cloud, fmt, binary=binary), format=fmt, min_points=1)
        assert same_bits(got.points, p)


clouds = st.integers(1, 30).flatmap(lambda n: st.tuples(
    hnp.arrays(np.float64, (n, 3), elements=st.floats(allow_nan=False, allow_infinity=False)),
    st.none() | hnp.arrays(np.float64, (n, 3), elements=st.floats(-1, 1)),
    st.none() | hnp.arrays(np.uint8, (n, 3)),
))


@given(clouds, st.sampled_from([("ply", True), ("ply", False), ("xyz", True)]))
def test_hypothesis_round_trip(arrays, fmt_binary):
    fmt, binary = fmt_binary
    cloud = PointCloud(*arrays)
    got = rio.read_cloud(rio.cloud_bytes(cloud, fmt, binary=binary), format=fmt, min_points=1)
    assert_same_cloud(got, cloud)


@pytest.mark.parametrize("fmt,binary", [("ply", True), ("ply", False), ("xyz", True)])
def test_empty_cloud_writes_but_reading_it_raises(fmt, binary):
    data = rio.cloud_bytes(PointCloud(np.empty((0, 3))), fmt, binary=binary)
    assert data  # a header is written
    with pytest.raises(TooFewPointsError, match="holds 0 points, fewer than min_points=1"):
        rio.read_cloud(data, format=fmt, min_points=1)


def test_min_points():
    data = rio.cloud_bytes(make_cloud(5), "ply")
    with pytest.raises(TooFewPointsError, match="holds 5 points, fewer than min_points=10"):
        rio.read_cloud(data)
    assert len(rio.read_cloud(data, min_points=5)) == 5
    with pytest.raises(ValueError, match="min_points must be >= 1"):
        rio.read_cloud(data, min_points=0)
    with pytest.raises(TypeError, match="min_points must be an int"):
        rio.read_cloud(data, min_points=2.5)


def test_xyz_without_header_still_round_trips_usual_clouds():
    for normals, colors in [(False, False), (True, False), (False, True), (True, True)]:
        cloud = make_cloud(normals=normals, colors=colors)
        data = rio.cloud_bytes(cloud, "xyz", header=False)
        assert not data.startswith(b"#")
        assert_same_cloud(rio.read_cloud(data, format="xyz"), cloud)


def test_xyz_header_resolves_colours_that_look_like_normals():
    colors = np.tile(np.eye(3, dtype=np.uint8), (4, 1))  # every row a unit vector
    cloud = PointCloud(RNG.normal(size=(12, 3)), None, colors)
    assert_same_cloud(rio.read_cloud(rio.cloud_bytes(cloud, "xyz"), format="xyz"), cloud)
    bare = rio.read_cloud(rio.cloud_bytes(cloud, "xyz", header=False), format="xyz")
    assert bare.colors is None and bare.normals is not None  # the documented ambiguity without header


# --------------------------------------------------------------------------- paths and file objects

def test_paths_file_objects_and_extensions(tmp_path):
    cloud = make_cloud()
    for name in ("a.ply", "b.xyz", "c.txt"):
        rio.write_cloud(cloud, tmp_path / name)
        assert_same_cloud(rio.read_cloud(tmp_path / name), cloud)
        assert_same_cloud(rio.read_cloud(str(tmp_path / name)), cloud)
        assert rio.read_cloud(tmp_path / name).meta["source"] == name
    buf = io.BytesIO()
    rio.write_cloud(cloud, buf, format="ply", binary=False)
    buf.seek(0)
    got = rio.read_cloud(buf)
    assert_same_cloud(got, cloud)
    assert got.meta["encoding"] == "ascii"
    with open(tmp_path / "a.ply", "rb") as fh:
        assert_same_cloud(rio.read_cloud(fh), cloud)
    assert_same_cloud(rio.read_cloud(bytearray(rio.cloud_bytes(cloud, "ply"))), cloud)
    assert_same_cloud(rio.read_cloud(memoryview(rio.cloud_bytes(cloud, "ply"))), cloud)


def test_sniffing_without_extension(tmp_path):
    cloud = make_cloud(colors=False)
    (tmp_path / "cloud.bin").write_bytes(rio.cloud_bytes(cloud, "ply"))
    assert rio.read_cloud(tmp_path / "cloud.bin").meta["format"] == "ply"
    assert rio.read_cloud(rio.cloud_bytes(cloud, "xyz")).meta["format"] == "xyz"
    assert rio.sniff_format(b"# .PCD v0.7\nVERSION 0.7\n") == "pcd"
    assert rio.sniff_format(b"LASF" + bytes(300)) == "las"
    assert rio.sniff_format(b"1 2 3\n") == "xyz"


def test_writer_argument_errors(tmp_path):
    cloud = make_cloud()
    with pytest.raises(ValueError, match="format must be given when the target has no known extension"):
        rio.write_cloud(cloud, io.BytesIO())
    with pytest.raises(ValueError, match="format must be given"):
        rio.write_cloud(cloud, tmp_path / "a.dat")
    with pytest.raises(ValueError, match=r"format must be one of \['ply', 'xyz'\], got 'pcd'"):
        rio.cloud_bytes(cloud, "pcd")
    with pytest.raises(TypeError, match="cloud must be a PointCloud"):
        rio.cloud_bytes(np.zeros((3, 3)), "ply")
    with pytest.raises(TypeError, match="binary mode"):
        rio.write_cloud(cloud, io.StringIO(), format="xyz")
    with pytest.raises(TypeError, match="target must be a path or a binary file object"):
        rio.write_cloud(cloud, 42, format="ply")


def test_source_errors():
    with pytest.raises(TypeError, match="binary mode"):
        rio.read_cloud(io.StringIO("1 2 3\n"))
    with pytest.raises(TypeError, match="source must be a path, bytes or a binary file object"):
        rio.read_cloud(12)
    with pytest.raises(CloudFormatError, match=r"the source is empty \(0 bytes\)"):
        rio.read_cloud(b"")
    with pytest.raises(ValueError, match=r"format must be one of \['las', 'laz', 'pcd', 'ply', 'pts', 'xyz'\], "
                                         r"got 'obj'"):
        rio.read_cloud(b"1 2 3\n", format="obj")


def test_media_types_cover_every_format():
    assert set(rio.MEDIA_TYPES) == set(rio.CLOUD_FORMATS) | set(rio.MESH_FORMATS)
    assert rio.MEDIA_TYPES["glb"] == "model/gltf-binary"


# ------------------------------------------------------------------------------------ interop

@pytest.mark.parametrize("binary", [True, False])
def test_our_ply_read_by_open3d_and_trimesh(tmp_path, binary):
    o3d = pytest.importorskip("open3d")
    trimesh = pytest.importorskip("trimesh")
    cloud = make_cloud()
    path = tmp_path / "ours.ply"
    rio.write_cloud(cloud, path, binary=binary)
    pc = o3d.io.read_point_cloud(str(path))
    assert same_bits(np.asarray(pc.points), cloud.points)
    assert same_bits(np.asarray(pc.normals), cloud.normals)
    np.testing.assert_allclose(np.asarray(pc.colors) * 255, cloud.colors, atol=1e-9)
    tm = trimesh.load(path)
    assert same_bits(tm.vertices, cloud.points)
    np.testing.assert_array_equal(tm.colors[:, :3], cloud.colors)


def test_our_xyz_read_by_open3d_and_trimesh(tmp_path):
    o3d = pytest.importorskip("open3d")
    trimesh = pytest.importorskip("trimesh")
    cloud = make_cloud(normals=True, colors=False)
    (tmp_path / "n.xyzn").write_bytes(rio.cloud_bytes(cloud, "xyz"))
    pc = o3d.io.read_point_cloud(str(tmp_path / "n.xyzn"), format="xyzn")
    assert same_bits(np.asarray(pc.points), cloud.points)
    assert same_bits(np.asarray(pc.normals), cloud.normals)
    (tmp_path / "p.xyz").write_bytes(rio.cloud_bytes(cloud.replace(normals=None), "xyz"))
    assert same_bits(np.asarray(o3d.io.read_point_cloud(str(tmp_path / "p.xyz")).points), cloud.points)
    coloured = make_cloud(normals=False, colors=True)
    tm = trimesh.load(io.BytesIO(rio.cloud_bytes(coloured, "xyz", header=False)), file_type="xyz")
    assert same_bits(tm.vertices, coloured.points)
    np.testing.assert_array_equal(tm.colors[:, :3], coloured.colors)


@pytest.mark.parametrize("name,kwargs", [("a.ply", dict(write_ascii=True)), ("b.ply", {}),
                                         ("a.pcd", dict(write_ascii=True)), ("b.pcd", {}),
                                         ("c.pcd", dict(compressed=True))])
def test_open3d_files_read_by_us(tmp_path, name, kwargs):
    o3d = pytest.importorskip("open3d")
    cloud = make_cloud(40)
    pc = o3d.geometry.PointCloud()
    pc.points = o3d.utility.Vector3dVector(cloud.points)
    pc.normals = o3d.utility.Vector3dVector(cloud.normals)
    pc.colors = o3d.utility.Vector3dVector(cloud.colors / 255.0)
    path = tmp_path / name
    assert o3d.io.write_point_cloud(str(path), pc, **kwargs)
    got = rio.read_cloud(path)
    back = o3d.io.read_point_cloud(str(path))
    if name.endswith(".ply"):  # Open3D writes double properties
        np.testing.assert_array_equal(got.points, np.asarray(back.points))
        np.testing.assert_array_equal(got.normals, np.asarray(back.normals))
    else:  # Open3D writes F 4 fields; we read them as the float32 they declare, Open3D's ASCII reader as double
        np.testing.assert_array_equal(got.points, np.asarray(back.points).astype(np.float32))
        np.testing.assert_array_equal(got.normals, np.asarray(back.normals).astype(np.float32))
    if name in ("b.ply",):  # binary PLY of doubles: exact
        assert same_bits(got.points, cloud.points) and same_bits(got.normals, cloud.normals)
    elif name in ("b.pcd", "c.pcd"):  # binary PCD of float32: exact float32
        np.testing.assert_array_equal(got.points, cloud.points.astype(np.float32))
    else:  # Open3D's ASCII writers print a limited number of digits
        np.testing.assert_allclose(got.points, cloud.points, rtol=1e-5, atol=0)
    np.testing.assert_array_equal(got.colors, cloud.colors)
    np.testing.assert_allclose(got.colors, np.asarray(back.colors) * 255, atol=1e-9)


# --------------------------------------------------------------------------------- PLY variants

def test_big_endian_ply_built_by_hand():
    p = RNG.normal(size=(7, 3)).astype(np.float32)
    rgb = RNG.integers(0, 256, (7, 3), dtype=np.uint8)
    dt = np.dtype([("x", ">f4"), ("y", ">f4"), ("z", ">f4"), ("quality", ">i2"),
                   ("red", "u1"), ("green", "u1"), ("blue", "u1"), ("alpha", "u1")])
    table = np.zeros(7, dtype=dt)
    for j, a in enumerate("xyz"):
        table[a] = p[:, j]
    for j, a in enumerate(("red", "green", "blue")):
        table[a] = rgb[:, j]
    table["quality"] = -3
    head = ply_header("binary_big_endian", [("vertex", 7, ["float x", "float y", "float z", "short quality",
                                                          "uchar red", "uchar green", "uchar blue",
                                                          "uchar alpha"])], comments=["comment hand made"])
    data = head + table.tobytes()
    assert struct.unpack(">f", data[len(head):len(head) + 4])[0] == p[0, 0]
    got = rio.read_cloud(data, min_points=1)
    np.testing.assert_array_equal(got.points, p.astype(np.float64))
    np.testing.assert_array_equal(got.colors, rgb)
    assert got.normals is None


def faces_rows(rng, nfaces, nverts, uniform):
    sizes = np.full(nfaces, 3) if uniform else rng.integers(3, 6, nfaces)
    return [rng.integers(0, nverts, s) for s in sizes]


def binary_faces(faces, order="<"):
    return b"".join(np.array([len(f)], "u1").tobytes() + np.asarray(f, order + "i4").tobytes() for f in faces)


@pytest.mark.parametrize("uniform", [True, False])
@pytest.mark.parametrize("where", ["before", "after"])
@pytest.mark.parametrize("encoding", ["binary_little_endian", "binary_big_endian", "ascii"])
def test_face_element_before_or_after_vertices(encoding, where, uniform):
    order = ">" if encoding == "binary_big_endian" else "<"
    rng = np.random.default_rng(5)
    p = rng.normal(size=(12, 3))
    faces = faces_rows(rng, 9, 12, uniform)
    face_el = ("face", 9, ["list uchar int vertex_indices"])
    edge_el = ("edge", 2, ["int vertex1", "int vertex2"])
    vert_el = ("vertex", 12, XYZ_DOUBLE + ["float confidence"])
    elements = [face_el, vert_el, edge_el] if where == "before" else [vert_el, face_el, edge_el]
    head = ply_header(encoding, elements, comments=["obj_info made by a test", "comment faces " + where])
    if encoding == "ascii":
        blocks = {"face": "".join(f"{len(f)} {' '.join(map(str, f))}\n" for f in faces),
                  "vertex": "".join(f"{float(a)!r} {float(b)!r} {float(c)!r} 0.5\n" for a, b, c in p),
                  "edge": "0 1\n2 3\n"}
        body = "".join(blocks[e[0]] for e in elements).encode()
    else:
        vt = np.zeros(12, [("x", order + "f8"), ("y", order + "f8"), ("z", order + "f8"), ("c", order + "f4")])
        vt["x"], vt["y"], vt["z"] = p.T
        blocks = {"face": binary_faces(faces, order), "vertex": vt.tobytes(),
                  "edge": np.array([0, 1, 2, 3], order + "i4").tobytes()}
        body = b"".join(blocks[e[0]] for e in elements)
    got = rio.read_cloud(head + body)
    assert same_bits(got.points, p)
    assert got.meta["elements"] == {"face": 9, "vertex": 12, "edge": 2}


@pytest.mark.parametrize("encoding", ["binary_little_endian", "ascii"])
def test_vertex_element_with_a_list_property(encoding):
    rng = np.random.default_rng(9)
    n = 10
    p = rng.normal(size=(n, 3))
    lists = [rng.integers(0, 100, rng.integers(0, 4)) for _ in range(n)]
    rgb = rng.integers(0, 256, (n, 3))
    props = ["double x", "list uchar ushort tags", "double y", "double z", "uchar red", "uchar green",
             "uchar blue"]
    head = ply_header(encoding, [("vertex", n, props)])
    if encoding == "ascii":
        body = "".join(f"{float(p[i, 0])!r} {len(lists[i])} {' '.join(map(str, lists[i]))} "
                       f"{float(p[i, 1])!r} {float(p[i, 2])!r} {rgb[i, 0]} {rgb[i, 1]} {rgb[i, 2]}\n"
                       for i in range(n)).encode()
    else:  # built row by row here, the brute-force reference for the vectorised gather
        body = b"".join(struct.pack("<dB", p[i, 0], len(lists[i])) + struct.pack(f"<{len(lists[i])}H", *lists[i])
                        + struct.pack("<dd3B", p[i, 1], p[i, 2], *rgb[i]) for i in range(n))
    got = rio.read_cloud(head + body, min_points=1)
    assert same_bits(got.points, p)
    np.testing.assert_array_equal(got.colors, rgb)


def test_uniform_fast_path_matches_the_row_walker():
    rng = np.random.default_rng(3)
    for uniform in (True, False):
        faces = faces_rows(rng, 50, 10, uniform)
        body = b"\x07" * 5 + binary_faces(faces) + b"tail"
        buf = np.frombuffer(body, np.uint8)
        element = rio.ply._Element("face", 50, [rio.ply._Property("vertex_indices", None, "u1", "i4", 3)], 2)
        fast = _uniform_list_end(buf, 5, element, "<")
        status, row, end = _walk_rows(buf, 5, 50, np.array([1]), np.array([0]), np.array([1]),
                                      np.array([False]), np.array([4]), False, np.empty((0, 1), np.int64))
        assert status == 0 and row == 50
        assert end == len(body) - 4  # the brute-force walk above agrees with the byte count
        assert fast == (end if uniform else None)


def test_ply_numeric_types_and_float_colours():
    props = ["int x", "short y", "uchar z", "float nx", "float ny", "float nz", "float red", "float green",
             "float blue"]
    rows = ["-5 300 7 0 0 1 0 0.5 1", "2 -1 0 1 0 0 1 1 1"]
    got = rio.read_cloud(ascii_ply(rows, props), min_points=1)
    np.testing.assert_array_equal(got.points, [[-5, 300, 7], [2, -1, 0]])
    np.testing.assert_array_equal(got.normals, [[0, 0, 1], [1, 0, 0]])
    np.testing.assert_array_equal(got.colors, [[0, 128, 255], [255, 255, 255]])
    sixteen = ascii_ply(["0 0 0 65535 257 0"], XYZ_FLOAT + ["ushort red", "ushort green", "ushort blue"])
    np.testing.assert_array_equal(rio.read_cloud(sixteen, min_points=1).colors, [[255, 1, 0]])
    alias = ascii_ply(["1 2 3 0 0 -1"], ["float x", "float y", "float z", "float normal_x", "float normal_y",
                                         "float normal_z"])
    np.testing.assert_array_equal(rio.read_cloud(alias, min_points=1).normals, [[0, 0, -1]])


def test_ply_crlf_header_and_body():
    data = ascii_ply(SQUARE).replace(b"\n", b"\r\n")
    np.testing.assert_array_equal(rio.read_cloud(data, min_points=1).points, np.loadtxt(SQUARE))


# ---------------------------------------------------------------------------------- PLY errors

def binary_square(count=4, extra=b"", cut=0):
    body = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], "<f4").tobytes() + extra
    return ply_header("binary_little_endian", [("vertex", count, XYZ_FLOAT)]) + body[:len(body) - cut]


def test_ply_truncated_binary_body():
    with pytest.raises(CloudFormatError, match=r"binary body is too short: element 'vertex' \(4 rows\) needs 48 "
                                               r"bytes but 43 remain; row 3 is incomplete at body byte offset 36"):
        rio.read_cloud(binary_square(cut=5), min_points=1)


def test_ply_binary_declared_count_larger_and_smaller():
    with pytest.raises(CloudFormatError, match=r"needs 60 bytes but 48 remain; row 4 is incomplete at body "
                                               r"byte offset 48 \(truncated file or a declared count"):
        rio.read_cloud(binary_square(count=5), min_points=1)
    with pytest.raises(CloudFormatError, match=r"12 unexpected bytes after the last element, at body byte "
                                               r"offset 36 \(the header declares 3 vertex"):
        rio.read_cloud(binary_square(count=3), min_points=1)
    with pytest.raises(CloudFormatError, match="1 unexpected bytes after the last element, at body byte offset 48"):
        rio.read_cloud(binary_square(extra=b"\n"), min_points=1)


def test_ply_truncated_list_element_before_vertices():
    faces = binary_faces([[0, 1, 2], [0, 2, 3, 1]])
    head = ply_header("binary_little_endian", [("face", 3, ["list uchar int vertex_indices"]),
                                               ("vertex", 0, XYZ_FLOAT)])
    with pytest.raises(CloudFormatError, match=r"element 'face' \(3 rows\) runs past the end .* row 2 is "
                                               r"incomplete at body byte offset 30"):
        rio.read_cloud(head + faces + b"\x05\x00", min_points=1)
    negative = ply_header("binary_little_endian", [("face", 1, ["list char int vertex_indices"]),
                                                   ("vertex", 0, XYZ_FLOAT)])
    with pytest.raises(CloudFormatError, match=r"element 'face' row 0 \(body byte offset 0\) has a negative "
                                               r"list length"):
        rio.read_cloud(negative + b"\xff" + bytes(12), min_points=1)


def test_ply_ascii_declared_count_larger_and_smaller():
    with pytest.raises(CloudFormatError, match=r"element 'vertex' declares 6 rows but only 4 remain: the body "
                                               r"ends at line 11"):
        rio.read_cloud(ascii_ply(SQUARE, count=6), min_points=1)
    with pytest.raises(CloudFormatError, match=r"line 11: data after the last element \(the header declares "
                                               r"3 vertex"):
        rio.read_cloud(ascii_ply(SQUARE, count=3), min_points=1)


def test_ply_ascii_row_errors():
    with pytest.raises(CloudFormatError, match="PLY: line 10: vertex row 2 has 2 values, expected 3"):
        rio.read_cloud(ascii_ply(["0 0 0", "1 0 0", "1 1", "0 1 0"]), min_points=1)
    with pytest.raises(CloudFormatError, match="PLY: line 11: 'abc' is not a number"):
        rio.read_cloud(ascii_ply(["0 0 0", "1 0 0", "1 1 0", "0 abc 0"]), min_points=1)
    before = [("face", ["3 0 1 2", "4 0 1 2"], ["list uchar int vertex_indices"])]
    with pytest.raises(CloudFormatError, match=r"PLY: line 11: face row 1 has 4 values but its properties and "
                                               r"list lengths account for 5"):
        rio.read_cloud(ascii_ply(SQUARE, before=before), min_points=1)
    before = [("face", ["3 0 1 2", "-1"], ["list uchar int vertex_indices"])]
    with pytest.raises(CloudFormatError, match=r"line 11: face row 1: list length -1.0 is not a non-negative"):
        rio.read_cloud(ascii_ply(SQUARE, before=before), min_points=1)


def test_ply_missing_coordinate_and_bad_header():
    with pytest.raises(CloudFormatError, match="PLY: line 3: the vertex element has no 'z' property"):
        rio.read_cloud(ascii_ply(["0 0", "1 1"], ["float x", "float y"]), min_points=1)
    bad_type = ascii_ply(SQUARE, ["float x", "float y", "float16 z"])
    with pytest.raises(CloudFormatError, match="PLY: line 6: unknown property type 'float16'; PLY types are char"):
        rio.read_cloud(bad_type, min_points=1)
    cases = {
        b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\n": "no 'end_header' line",
        b"ply\nformat ascii 2.0\nend_header\n": "line 2: unsupported PLY version '2.0'",
        b"ply\nformat text 1.0\nend_header\n": "line 2: expected 'format <ascii|binary_little_endian",
        b"ply\nproperty float x\nformat ascii 1.0\nend_header\n": "line 2: 'property' before any 'element'",
        b"ply\nformat ascii 1.0\nelement vertex -3\nend_header\n": "line 3: expected 'element <name> <count>'",
        b"ply\nformat ascii 1.0\nvertex 3\nend_header\n": "line 3: unknown header keyword 'vertex'",
        b"ply\nelement vertex 0\nend_header\n": "the header has no 'format' line",
        b"ply\nformat ascii 1.0\nelement face 0\nend_header\n": "declares no 'vertex' element",
        b"ply\nformat ascii 1.0\nelement vertex 0\nproperty list float int x\nend_header\n":
            "line 4: a list length type must be an integer type",
        b"ply\nformat ascii 1.0\nelement vertex 0\nproperty list uchar int x\nproperty float y\n"
        b"property float z\nend_header\n": "line 4: vertex property 'x' is a list",
        b"ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nproperty float x\nend_header\n":
            "line 5: property 'x' is declared twice",
        b"ply\nformat ascii 1.0\ncomment \xe9\nend_header\n": "line 3: the header is not ASCII text",
        b"ply 2\nformat ascii 1.0\nend_header\n": "line 1: expected the magic word 'ply' alone",
    }
    for data, message in cases.items():
        with pytest.raises(CloudFormatError, match=message):
            rio.read_cloud(data, format="ply", min_points=1)
    with pytest.raises(CloudFormatError, match="line 1: expected the magic word 'ply'"):
        rio.read_cloud(b"plx\n", format="ply")
    partial = ascii_ply(["0 0 0 1"], XYZ_FLOAT + ["float nx"])
    with pytest.raises(CloudFormatError, match="the vertex element has nx but not ny, nz"):
        rio.read_cloud(partial, min_points=1)


def test_ply_non_finite_coordinates():
    with pytest.raises(CloudFormatError, match=r"PLY: line 10 \(vertex 2\): vertex position is not finite"):
        rio.read_cloud(ascii_ply(["0 0 0", "1 0 0", "1 nan 0", "0 1 0"]), min_points=1)
    body = np.array([[0, 0, 0], [1, 0, 0], [1, 1, np.inf], [0, 1, 0]], "<f4").tobytes()
    data = ply_header("binary_little_endian", [("vertex", 4, XYZ_FLOAT)]) + body
    with pytest.raises(CloudFormatError, match=r"vertex 2 \(body byte offset 24\): vertex position is not finite"):
        rio.read_cloud(data, min_points=1)
    with pytest.raises(CloudFormatError, match=r"line 12 \(vertex 1\): vertex normal is not finite"):
        rio.read_cloud(ascii_ply(["0 0 0 0 0 1", "1 0 0 inf 0 0"], XYZ_FLOAT + ["float nx", "float ny",
                                                                                  "float nz"]), min_points=1)


def test_ply_colour_out_of_range():
    props = XYZ_FLOAT + ["float red", "float green", "float blue"]
    with pytest.raises(CloudFormatError, match=r"line 12 \(vertex 1\): floating-point colour must lie in \[0, 1\]"):
        rio.read_cloud(ascii_ply(["0 0 0 0 0 0", "0 0 0 255 0 0"], props), min_points=1)
    props = XYZ_FLOAT + ["int red", "int green", "int blue"]
    with pytest.raises(CloudFormatError, match=r"line 11 \(vertex 0\): integer colour must lie in 0-255"):
        rio.read_cloud(ascii_ply(["0 0 0 256 0 0"], props), min_points=1)


@pytest.mark.parametrize("encoding", ["binary_little_endian", "ascii"])
def test_ply_huge_declared_count_is_refused_before_allocation(encoding):
    head = ply_header(encoding, [("vertex", 10 ** 12, XYZ_DOUBLE)])
    data = head + (bytes(48) if encoding != "ascii" else b"0 0 0\n1 1 1\n")
    tracemalloc.start()
    try:
        with pytest.raises(CloudFormatError, match="declares 1000000000000 vertex|1000000000000 rows"):
            rio.read_cloud(data, min_points=1)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 1 << 20


def test_binary_garbage_is_refused():
    garbage = np.random.default_rng(1).integers(0, 256, 4096, dtype=np.uint8).tobytes()
    garbage = b"\x00\x01" + garbage
    with pytest.raises(CloudFormatError, match=r"not a point cloud: binary data \(byte 0x00 at byte offset 0\)"):
        rio.read_cloud(garbage)
    with pytest.raises(CloudFormatError, match="XYZ: line 1: unexpected byte 0x00 at byte offset 0"):
        rio.read_cloud(garbage, format="xyz")
    with pytest.raises(CloudFormatError, match="line 1: expected the magic word 'ply'"):
        rio.read_cloud(garbage, format="ply")
    with pytest.raises(CloudFormatError, match="no 'end_header' line"):
        rio.read_cloud(b"ply\n" + garbage, format="ply")


# -------------------------------------------------------------------------------------- XYZ

def test_xyz_separators_comments_and_blank_lines():
    want = np.array([[1.5, -2, 3e-3], [4, 5, 6], [7, 8, 9]])
    texts = [
        b"1.5 -2 3e-3\n4 5 6\n7 8 9\n",
        b"1.5,-2,3e-3\n4,5,6\n7,8,9",
        b"1.5;-2;3e-3\r\n4;5;6\r\n7;8;9\r\n",
        b"# scan 1\n\n1.5\t-2\t3e-3   # first\n  4 5 6\n\n# two\n7 8 9\n\n",
        b"x,y,z\n1.5,-2,3e-3\n4,5,6\n7,8,9\n",
        b"3\n1.5 -2 3e-3\n4 5 6\n7 8 9\n",
        b"//X Y Z\n1.5 -2 3e-3\n4 5 6\n7 8 9\n",
        b'\xef\xbb\xbf"X","Y","Z"\n1.5,-2,3e-3\n4,5,6\n7,8,9\n',
    ]
    for text in texts:
        got = rio.read_cloud(text, format="xyz", min_points=3)
        np.testing.assert_array_equal(got.points, want)
        assert got.normals is None and got.colors is None


def test_xyz_column_layouts():
    n = unit(RNG.normal(size=(4, 3)))
    p = RNG.normal(size=(4, 3))
    rgb = RNG.integers(0, 256, (4, 3))
    rgb[0] = [200, 100, 50]  # not every row a unit vector

    def text(*blocks):
        rows = zip(*[[" ".join(repr(v) for v in r) for r in b.tolist()] for b in blocks])
        return "\n".join(" ".join(r) for r in rows).encode()

    got = rio.read_cloud(text(p, n), format="xyz", min_points=1)
    assert same_bits(got.normals, n) and got.colors is None
    got = rio.read_cloud(text(p, rgb), format="xyz", min_points=1)
    np.testing.assert_array_equal(got.colors, rgb)
    assert got.normals is None
    axis = np.array([[0, 0, 1], [0, 1, 0], [1, 0, 0], [0, 0, 1]])
    assert rio.read_cloud(text(p, axis), format="xyz", min_points=1).normals is not None
    intensity = np.arange(4)[:, None]
    got = rio.read_cloud(text(p, intensity, rgb), format="pts", min_points=1)
    assert same_bits(got.points, p)
    np.testing.assert_array_equal(got.colors, rgb)
    got = rio.read_cloud(text(p, intensity), format="xyz", min_points=1)
    assert got.colors is None and got.normals is None and same_bits(got.points, p)
    for blocks in [(p, n, rgb), (p, rgb, n)]:
        got = rio.read_cloud(text(*blocks), format="xyz", min_points=1)
        assert same_bits(got.normals, n)
        np.testing.assert_array_equal(got.colors, rgb)
    got = rio.read_cloud(b"x y z r g b\n" + text(p, rgb / 255.0), format="xyz", min_points=1)
    np.testing.assert_array_equal(got.colors, rgb)
    got = rio.read_cloud(b"Z,Y,X,Scalar_field\n" + text(p, intensity).replace(b" ", b","), format="xyz",
                         min_points=1)
    assert same_bits(got.points, p[:, ::-1])
    assert got.meta["layout"] == "z y x ?scalar_field"


def test_pts_count_line():
    body = b"1 2 3 -100 10 20 30\n4 5 6 200 40 50 60\n"
    got = rio.read_cloud(b"2\n" + body, format="pts", min_points=2)
    np.testing.assert_array_equal(got.colors, [[10, 20, 30], [40, 50, 60]])
    with pytest.raises(CloudFormatError, match="PTS: line 1: the PTS point count says 3 but 2 point lines follow"):
        rio.read_cloud(b"3\n" + body, format="pts", min_points=1)


def test_xyz_errors():
    cases = {
        b"1 2 3\n4 5 6\n7 8\n": "XYZ: line 3 has 2 values, expected 3 like line 1",
        b"1 2 3\n4 5 6\n7 8 9\n1 2 3\n1 abc 3\n": "XYZ: line 5: 'abc' is not a number",
        b"1 2 3\n# c\n\n4 5 1e999\n": r"XYZ: line 4: position is not finite \(\[4.0, 5.0, inf\]\)",
        b"1 2 3\n4 nan 6\n": "XYZ: line 2: position is not finite",
        b"1 2 3 4 5\n": "XYZ: line 1 has 5 columns; without a header row, text clouds need 3, 4, 6, 7 or 9",
        b"1 2 3 0 10 20 300\n": r"XYZ: line 1: integer colour must lie in 0-255, got \[10.0, 20.0, 300.0\]",
        b"1 2 3 0 0.5 0.2 1.5\n": r"XYZ: line 1: floating-point colour must lie in \[0, 1\]",
        b"a b c\n1 2 3\n": "XYZ: line 1: header row names no x/y/z column",
        b"x y z nx\n1 2 3 4\n": "header row names nx but not ny, nz",
        b"x y z\n1 2 3 4\n": "the header row names 3 columns but line 2 has 4 values",
        b"x x y z\n1 2 3 4\n": "header row names x more than once",
        b"1 2 3\n4 5 6\x01\n": "XYZ: line 2: unexpected byte 0x01 at byte offset 11",
        b"1 2 3\n4 5 6\n7 8 9-1\n": "XYZ: line 3: '9-1' is not a number",
        b"1 2 3\n4 5 6\n7 8 9.0.1\n": "XYZ: line 3: '9.0.1' is not a number",
    }
    for data, message in cases.items():
        with pytest.raises(CloudFormatError, match=message):
            rio.read_cloud(data, format="xyz", min_points=1)
    with pytest.raises(TooFewPointsError, match="holds 0 points"):
        rio.read_cloud(b"# only a comment\n\n", format="xyz", min_points=1)


def test_xyz_non_ascii_inside_comments_is_fine():
    data = "# café scan\n1 2 3 # é\n".encode("utf-8")
    np.testing.assert_array_equal(rio.read_cloud(data, format="xyz", min_points=1).points, [[1, 2, 3]])


token = st.sampled_from(["1", "-2.5", "3e4", "nan", ".5", "7"])
gap = st.sampled_from([" ", "  ", "\t", ",", ";", " , ", "\r"])
lines = st.lists(st.tuples(st.lists(token, max_size=5), gap, st.booleans()), max_size=12)


@given(lines)
def test_scan_text_matches_python_split(rows):
    text = "\n".join(g.join(toks) + ("  # c 1 2" if comment else "") for toks, g, comment in rows)
    data = text.encode()
    clean, table = scan_text(data, separators=True, comments=True)
    want = [len(line.split("#")[0].replace(",", " ").replace(";", " ").split()) for line in text.split("\n")]
    assert table.ntokens.tolist() == want
    rows_with_tokens = np.flatnonzero(table.ntokens > 0)
    values = parse_rows(clean, table, rows_with_tokens)
    flat = [float(t) for line in text.split("\n")
            for t in line.split("#")[0].replace(",", " ").replace(";", " ").split()]
    np.testing.assert_array_equal(values, flat)


# -------------------------------------------------------------------------------------- PCD

def pcd_header(fields, sizes, types, counts, n, data):
    return (f"# .PCD v0.7\nVERSION 0.7\nFIELDS {fields}\nSIZE {sizes}\nTYPE {types}\nCOUNT {counts}\n"
            f"WIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {data}\n").encode()


def test_pcd_packed_float_rgb_and_extra_fields():
    rgb = np.array([[255, 0, 0], [1, 2, 3]], np.uint32)
    packed = ((rgb[:, 0] << 16) | (rgb[:, 1] << 8) | rgb[:, 2]).view(np.float32)
    dt = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("rgb", "<f4"), ("hist", "<u2", (2,))])
    t = np.zeros(2, dt)
    t["x"], t["z"], t["rgb"] = [1, 2], [3, 4], packed
    head = pcd_header("x y z rgb hist", "4 4 4 4 2", "F F F F U", "1 1 1 1 2", 2, "binary")
    got = rio.read_cloud(head + t.tobytes(), min_points=1)
    np.testing.assert_array_equal(got.points, [[1, 0, 3], [2, 0, 4]])
    np.testing.assert_array_equal(got.colors, rgb)
    text = "\n".join(f"{r['x']} 0 {r['z']} {np.float32(r['rgb']).item()!r} 0 0" for r in t).encode()
    got = rio.read_cloud(pcd_header("x y z rgb hist", "4 4 4 4 2", "F F F F U", "1 1 1 1 2", 2, "ascii") + text,
                         min_points=1)
    np.testing.assert_array_equal(got.colors, rgb)


def test_pcd_errors():
    head = pcd_header("x y z", "4 4 4", "F F F", "1 1 1", 3, "binary")
    body = np.arange(9, dtype="<f4").tobytes()
    with pytest.raises(CloudFormatError, match=r"PCD: binary body is too short: 3 points of 12 bytes need 36 bytes "
                                               r"but 30 remain; point 2 is incomplete at body byte offset 24"):
        rio.read_cloud(head + body[:30], min_points=1)
    with pytest.raises(CloudFormatError, match="PCD: 2 unexpected bytes after the last point, at body byte offset 36"):
        rio.read_cloud(head + body + b"\n\n", min_points=1)
    with pytest.raises(CloudFormatError, match="PCD: line 3: FIELDS has no 'z'"):
        rio.read_cloud(pcd_header("x y w", "4 4 4", "F F F", "1 1 1", 3, "binary") + body, min_points=1)
    with pytest.raises(CloudFormatError, match="PCD: line 5: field 'z' has TYPE 'F' with SIZE 2"):
        rio.read_cloud(pcd_header("x y z", "4 4 2", "F F F", "1 1 1", 3, "binary") + body, min_points=1)
    with pytest.raises(CloudFormatError, match="PCD: line 5: TYPE has 2 entries but FIELDS has 3"):
        rio.read_cloud(pcd_header("x y z", "4 4 4", "F F", "1 1 1", 3, "binary") + body, min_points=1)
    with pytest.raises(CloudFormatError, match="PCD: DATA must be one of ascii, binary, binary_compressed"):
        rio.read_cloud(pcd_header("x y z", "4 4 4", "F F F", "1 1 1", 3, "zip") + body, min_points=1)
    with pytest.raises(CloudFormatError, match="PCD: line 2: unknown header keyword 'VERSON'"):
        rio.read_cloud(b"# .PCD\nVERSON 0.7\n", format="pcd", min_points=1)
    ascii_head = pcd_header("x y z", "4 4 4", "F F F", "1 1 1", 3, "ascii")
    with pytest.raises(CloudFormatError, match="PCD: the header declares 3 points but the body has 2 rows"):
        rio.read_cloud(ascii_head + b"1 2 3\n4 5 6\n", min_points=1)
    with pytest.raises(CloudFormatError, match="PCD: line 13 has 2 values, expected 3"):
        rio.read_cloud(ascii_head + b"1 2 3\n4 5\n7 8 9\n", min_points=1)
    with pytest.raises(CloudFormatError, match="PCD: line 14: 'x' is not a number"):
        rio.read_cloud(ascii_head + b"1 2 3\n4 5 6\n7 x 9\n", min_points=1)
    with pytest.raises(CloudFormatError, match=r"PCD: line 13 \(point 1\): position is not finite"):
        rio.read_cloud(ascii_head + b"1 2 3\nnan nan nan\n7 8 9\n", min_points=1)
    huge = pcd_header("x y z", "4 4 4", "F F F", "1 1 1", 10 ** 12, "binary")
    with pytest.raises(CloudFormatError, match="need 12000000000000 bytes but 36 remain"):
        rio.read_cloud(huge + body, min_points=1)


def test_pcd_corrupt_compressed_block(tmp_path):
    o3d = pytest.importorskip("open3d")
    pc = o3d.geometry.PointCloud()
    pc.points = o3d.utility.Vector3dVector(RNG.normal(size=(30, 3)))
    assert o3d.io.write_point_cloud(str(tmp_path / "c.pcd"), pc, compressed=True)
    data = (tmp_path / "c.pcd").read_bytes()
    start = data.index(b"DATA binary_compressed\n") + len(b"DATA binary_compressed\n")
    got = rio.read_cloud(data, min_points=1)
    np.testing.assert_array_equal(got.points, np.asarray(pc.points).astype(np.float32))
    packed = int(np.frombuffer(data, "<u4", 1, start)[0])
    broken = bytearray(data)
    broken[start + 8] = 0xFF  # a back-reference before the start of the output
    with pytest.raises(CloudFormatError, match="binary_compressed block is corrupt"):
        rio.read_cloud(bytes(broken), min_points=1)
    with pytest.raises(CloudFormatError, match="binary_compressed block declares"):
        rio.read_cloud(data[:-3], min_points=1)
    lying = bytearray(data)
    lying[start + 4:start + 8] = np.array([7], "<u4").tobytes()
    with pytest.raises(CloudFormatError, match="unpacks to 7 bytes but 30 points need 360"):
        rio.read_cloud(bytes(lying), min_points=1)
    forged = bytearray(data)
    claimed = packed * 1000 // 12
    forged[start + 4:start + 8] = np.array([claimed * 12], "<u4").tobytes()
    forged = bytes(forged).replace(b"WIDTH 30", f"WIDTH {claimed}".encode()).replace(
        b"POINTS 30", f"POINTS {claimed}".encode())
    with pytest.raises(CloudFormatError, match="LZF cannot expand that much"):
        rio.read_cloud(forged, min_points=1)


# -------------------------------------------------------------------------------------- LAS

def las_bytes(n=20, *, compress=False, colors16=True):
    laspy = pytest.importorskip("laspy")
    header = laspy.LasHeader(point_format=2, version="1.2")
    header.scales = np.array([0.001, 0.001, 0.001])
    header.offsets = np.zeros(3)
    las = laspy.LasData(header)
    p = np.round(np.random.default_rng(2).uniform(-50, 50, (n, 3)), 3)
    las.x, las.y, las.z = p.T
    rgb8 = np.random.default_rng(3).integers(0, 256, (n, 3))
    rgb = rgb8 * 257 if colors16 else rgb8
    las.red, las.green, las.blue = rgb.T
    buf = io.BytesIO()
    las.write(buf, do_compress=compress)
    return buf.getvalue(), p, rgb8


def test_las_read():
    data, p, rgb = las_bytes()
    got = rio.read_cloud(data)
    np.testing.assert_allclose(got.points, p, atol=1e-9, rtol=0)
    np.testing.assert_array_equal(got.colors, rgb)
    assert got.meta["format"] == "las" and got.meta["point_format"] == 2
    data8, _, rgb8 = las_bytes(colors16=False)
    np.testing.assert_array_equal(rio.read_cloud(data8).colors, rgb8)


def test_las_errors():
    data, _, _ = las_bytes()
    with pytest.raises(CloudFormatError, match=r"LAS: the header declares 20 points of 26 bytes \(520 bytes from "
                                               r"byte offset 227\) but only 510 bytes follow; point 19"):
        rio.read_cloud(data[:-10])
    huge = bytearray(data)
    huge[107:111] = np.array([4_000_000_000], "<u4").tobytes()
    with pytest.raises(CloudFormatError, match="declares 4000000000 points"):
        rio.read_cloud(bytes(huge))
    with pytest.raises(CloudFormatError, match="LAS: not a LAS file"):
        rio.read_cloud(b"LASF" + bytes(10), format="las")


def test_laz_without_backend_names_the_package(monkeypatch):
    data, _, _ = las_bytes()
    monkeypatch.setattr(las_module, "laz_backends", lambda: ())
    with pytest.raises(CloudFormatError, match=r"LAZ \(compressed LAS\) needs a LAZ backend.*'lazrs'"):
        rio.read_cloud(data, format="laz")


def test_laz_read_when_a_backend_is_installed():
    if not rio.laz_backends():
        pytest.skip("no LAZ backend (lazrs or laszip) installed")
    data, p, rgb = las_bytes(compress=True)
    got = rio.read_cloud(data)
    assert got.meta["compressed"]
    np.testing.assert_allclose(got.points, p, atol=1e-9, rtol=0)
    np.testing.assert_array_equal(got.colors, rgb)


# ------------------------------------------------------------------------------------- meshes

def test_obj_object_is_named_after_the_output_not_the_source(tmp_path):
    trimesh = pytest.importorskip("trimesh")
    src = tmp_path / "mesh.ply"
    rio.write_mesh(trimesh.creation.icosphere(subdivisions=1), src)
    read = rio.read_mesh(src)  # trimesh remembers the file it came from
    rio.write_mesh(read, tmp_path / "torus part.obj")
    names = [ln for ln in (tmp_path / "torus part.obj").read_text().splitlines() if ln.startswith("o ")]
    assert names == ["o torus part"]
    text = rio.mesh_bytes(read, "obj").decode()  # no name given: no object line at all
    assert not [ln for ln in text.splitlines() if ln.startswith("o ")]
    assert read.metadata.get("name") == trimesh.load(src, process=False).metadata.get("name")  # restored


def test_mesh_round_trips(tmp_path):
    trimesh = pytest.importorskip("trimesh")
    base = trimesh.creation.icosphere(subdivisions=1)
    normals = np.tile([0.0, 0.0, 1.0], (len(base.vertices), 1))  # not what trimesh would recompute
    colors = RNG.integers(0, 256, (len(base.vertices), 3), dtype=np.uint8)
    mesh = trimesh.Trimesh(base.vertices, base.faces, vertex_normals=normals, vertex_colors=colors, process=False)
    # PLY float64 is exact; the default float32 PLY, GLB and STL round to float32.
    tolerance = {"ply": 0, "obj": 1e-11, "off": 1e-11, "glb": 1e-7, "stl": 1e-7, "ply32": 1e-7}
    for fmt in (*rio.MESH_FORMATS, "ply32"):
        path = tmp_path / f"m{fmt[3:]}.{fmt[:3]}"
        rio.write_mesh(mesh, path, precision="float32" if fmt == "ply32" else "float64")
        got = rio.read_mesh(path)
        if fmt == "stl":  # one vertex per face corner
            np.testing.assert_allclose(got.triangles, base.triangles, atol=tolerance[fmt], rtol=0)
            continue
        np.testing.assert_allclose(got.vertices, base.vertices, atol=tolerance[fmt], rtol=0)
        np.testing.assert_array_equal(got.faces, base.faces)
        if fmt != "off":
            np.testing.assert_allclose(got.vertex_normals, normals, atol=1e-6)
            np.testing.assert_array_equal(got.visual.vertex_colors[:, :3], colors)
    buf = io.BytesIO()
    rio.write_mesh(mesh, buf, format="ply")
    assert buf.getvalue() == rio.mesh_bytes(mesh, "ply") == rio.mesh_bytes(mesh, "ply", precision="float32")
    assert rio.read_mesh(buf.getvalue(), format="ply").vertices.dtype == np.float64


def test_mesh_like_inputs_and_our_ply_reader():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float)
    f = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])

    class Mesh:  # the shape of a polygonizer result
        vertices, faces, normals, colors = v, f, unit(v - 0.25), np.full((4, 3), 0.5)

    for mesh in [(v, f), Mesh()]:
        data = rio.mesh_bytes(mesh, "ply", precision="float64")
        got = rio.read_cloud(data, min_points=4)  # faces after vertices are walked past
        assert same_bits(got.points, v)
        assert got.meta["elements"] == {"vertex": 4, "face": 4}
    got = rio.read_cloud(rio.mesh_bytes(Mesh(), "ply", precision="float64"), min_points=4)
    assert same_bits(got.normals, unit(v - 0.25))
    np.testing.assert_array_equal(got.colors, np.full((4, 3), 128))


def test_mesh_errors():
    v = np.zeros((3, 3))
    with pytest.raises(ValueError, match=r"mesh.faces must index the 3 vertices, got indices in \[0, 3\]"):
        rio.mesh_bytes((v, np.array([[0, 1, 3]])), "obj")
    with pytest.raises(ValueError, match=r"mesh.faces must have shape \(F, 3\) and an integer dtype"):
        rio.mesh_bytes((v, np.array([[0.0, 1, 2]])), "obj")
    with pytest.raises(TypeError, match="mesh must be a trimesh.Trimesh"):
        rio.mesh_bytes(object(), "obj")
    with pytest.raises(ValueError, match=r"format must be one of \['glb', 'obj', 'off', 'ply', 'stl'\]"):
        rio.mesh_bytes((v, np.array([[0, 1, 2]])), "dae")
    with pytest.raises(ValueError, match="format must be given for a mesh source without a known extension"):
        rio.read_mesh(b"solid x\nendsolid x\n")
    with pytest.raises(CloudFormatError, match="OFF: the mesh could not be read|OFF: the data holds no triangles"):
        rio.read_mesh(b"\x00garbage", format="off")
    with pytest.raises(CloudFormatError, match="PLY: the data holds no triangles"):
        rio.read_mesh(rio.cloud_bytes(make_cloud(), "ply"), format="ply")
    with pytest.raises(CloudFormatError, match="the source is empty"):
        rio.read_mesh(b"", format="stl")


def test_xyz_three_more_columns_are_normals_only_when_they_are_unit_vectors():
    """A headerless 6-column cloud: unit vectors (to text rounding) are normals, 0-255 integers
    or 0-1 floats colours, anything else is refused (300s were read as normals)."""
    p = RNG.normal(size=(5, 3))
    n = unit(RNG.normal(size=(5, 3)))

    def text(*blocks):
        return "\n".join(" ".join(" ".join(f"{v:.6g}" for v in b[i]) for b in blocks) for i in range(5)).encode()

    got = rio.read_cloud(text(p, np.round(n, 4)), format="xyz", min_points=1)
    assert got.normals is not None and got.colors is None
    got = rio.read_cloud(text(p, np.full((5, 3), 0.25)), format="xyz", min_points=1)
    assert got.normals is None and got.colors is not None and np.all(got.colors == 64)
    for bad in (np.full((5, 3), 300.0), 2 * n, np.full((5, 3), -0.5)):
        with pytest.raises(CloudFormatError, match="columns 4-6 are neither unit normals .* add a header row"):
            rio.read_cloud(text(p, bad), format="xyz", min_points=1)
    rgb = RNG.integers(0, 256, (5, 3)).astype(float)
    rgb[0] = [200, 100, 50]
    got = rio.read_cloud(text(p, rgb, n), format="xyz", min_points=1)  # nine columns, colours first
    assert got.normals is not None and np.array_equal(got.colors, rgb.astype(np.uint8))
    with pytest.raises(CloudFormatError, match="columns 4-9 are not one triple of unit normals"):
        rio.read_cloud(text(p, rgb, 3 * n), format="xyz", min_points=1)


def test_xyz_six_columns_refused_naming_the_lines_and_header_names_win():
    """Issue 10: a refused guess says which line is no unit vector and which no colour; zero
    vectors are not normals (a given normal replaces the estimate); a header always decides."""
    p = [[0.0, 0, 0], [1, 0, 0], [0, 1, 0]]

    def text(triples, head=b""):
        return head + "\n".join(" ".join(f"{v:g}" for v in [*a, *b]) for a, b in zip(p, triples)).encode()

    with pytest.raises(CloudFormatError, match=r"XYZ: columns 4-6 are neither unit normals \(\|n\| = 1\) nor colours "
                                               r"\(0-255 integers or 0-1 floats\): line 3 \(300, 300, 300\) has length "
                                               r"519.615, not 1, and line 3 \(300, 300, 300\) is outside 0-255; add a "
                                               r"header row"):
        rio.read_cloud(text([[1, 0, 0], [0, 0, 1], [300, 300, 300]]), format="xyz", min_points=1)
    with pytest.raises(CloudFormatError, match=r"line 2 \(0, 0, 0\) has length 0, not 1, and line 1 \(0.6, -0.8, 0\) "
                                               r"is not integers and outside \[0, 1\]"):
        rio.read_cloud(text([[0.6, -0.8, 0], [0, 0, 0], [0, 0, 1]]), format="xyz", min_points=1)
    with pytest.raises(CloudFormatError, match=r"columns 4-9 are not one triple .*: columns 7-9: line 1 \(-5, 0, 0\) "
                                               r"has length 5, not 1"):
        rio.read_cloud(b"0 0 0 1 0 0 -5 0 0\n1 0 0 0 1 0 1 2 3\n", format="xyz", min_points=1)
    # Header names win over the guess, whatever the values look like.
    got = rio.read_cloud(text([[300, 300, 300]] * 3, b"x y z nx ny nz\n"), format="xyz", min_points=1)
    assert got.colors is None and np.all(got.normals == 300)
    got = rio.read_cloud(text([[1, 0, 0], [0, 1, 0], [0, 0, 1]], b"# x y z r g b\n"), format="xyz", min_points=1)
    assert got.normals is None and np.array_equal(got.colors, [[1, 0, 0], [0, 1, 0], [0, 0, 1]])
    got = rio.read_cloud(text([[0, 0, 0], [0.5, 0.5, 1]], b"x,y,z,red,green,blue\n"), format="xyz", min_points=1)
    assert np.array_equal(got.colors, [[0, 0, 0], [128, 128, 255]])
    # Without one, zero vectors and 0-1 floats are colours; unit vectors (four decimals) normals.
    assert rio.read_cloud(text([[0, 0, 0]] * 3), format="xyz", min_points=1).colors is not None
    assert rio.read_cloud(text([[0.6, 0.8, 0], [0, 0.7071, 0.7071], [1, 0, 0]]), format="xyz",
                          min_points=1).normals is not None
