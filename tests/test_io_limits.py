"""Point-count limits of reconstruction.io (issue 10): `read_cloud(..., max_points=N)` refuses a
cloud of more than N points with PointLimitError before any point data is decoded (from the
count a PLY, PCD or LAS/LAZ header declares; for text, by counting lines and stopping at N + 1),
and `declared_points` reads that count from the header alone."""
import io
import pickle
import tracemalloc

import numpy as np
import pytest

import reconstruction.io as rio
from reconstruction.cloud import PointCloud
from reconstruction.errors import CloudFormatError, PointLimitError, ReconstructionError
from reconstruction.io import las as las_module
from reconstruction.io import pcd as pcd_module
from reconstruction.io import ply as ply_module
from reconstruction.io import xyz as xyz_module

RNG = np.random.default_rng(1010)


class CountingReader(io.RawIOBase):
    """A binary file object that records how many bytes were read from it."""

    def __init__(self, data: bytes, *, seekable: bool = True):
        self._buf = io.BytesIO(data)
        self._seekable = seekable
        self.bytes_read = 0

    def readable(self):
        return True

    def seekable(self):
        return self._seekable

    def tell(self):
        return self._buf.tell()

    def seek(self, pos, whence=0):
        return self._buf.seek(pos, whence)

    def read(self, size=-1):
        out = self._buf.read(size)
        self.bytes_read += len(out)
        return out


def forbid(monkeypatch, module, *names):
    """Make the decoding functions `names` of `module` fail the test if they are called."""
    for name in names:
        def boom(*args, _name=name, **kwargs):
            raise AssertionError(f"{module.__name__}.{_name} was called: point data decoded despite the limit")
        monkeypatch.setattr(module, name, boom)


def text_cloud(n: int, line: bytes = b"1 2 3\n") -> bytes:
    return line * n


# ------------------------------------------------------------------------------------ the error

def test_point_limit_error_attributes_hierarchy_and_pickling():
    exc = PointLimitError("XYZ: the file holds more than 5 points", 6, 5, at_least=True)
    assert isinstance(exc, ReconstructionError) and not isinstance(exc, CloudFormatError)
    back = pickle.loads(pickle.dumps(exc))
    assert (type(back), str(back), back.count, back.limit, back.at_least) == (
        PointLimitError, "XYZ: the file holds more than 5 points", 6, 5, True)


@pytest.mark.parametrize("value, error", [(0, ValueError), (-3, ValueError), (True, TypeError), (2.5, TypeError),
                                          ("10", TypeError)])
def test_max_points_must_be_a_positive_int_or_none(value, error):
    with pytest.raises(error, match="max_points must be"):
        rio.read_cloud(text_cloud(20), format="xyz", max_points=value)
    assert len(rio.read_cloud(text_cloud(20), format="xyz", max_points=None)) == 20


# ------------------------------------------------------------------------------------- LAS/LAZ

def laz_bomb(n=1_000_000, varied=2000) -> bytes:
    """A LAZ of `n` points (point format 0), all zero but the first `varied` X values: ~17 KB
    that the old compression-ratio guard (2000x) lets through to a full decode."""
    laspy = pytest.importorskip("laspy")
    if not rio.laz_backends():
        pytest.skip("no LAZ backend (lazrs or laszip) installed")
    header = laspy.LasHeader(point_format=0, version="1.2")
    header.scales, header.offsets = np.full(3, 0.001), np.zeros(3)
    las = laspy.LasData(header)
    points = laspy.ScaleAwarePointRecord.zeros(n, header=header)
    points.array["X"][:varied] = RNG.integers(0, 1 << 30, varied)
    las.points = points
    buf = io.BytesIO()
    las.write(buf, do_compress=True)
    return buf.getvalue()


def test_laz_bomb_is_refused_from_its_header_without_decoding(monkeypatch, tmp_path):
    data = laz_bomb()
    offset, record = int(np.frombuffer(data, "<u4", 1, 96)[0]), int(np.frombuffer(data, "<u2", 1, 105)[0])
    # The compressed-size guard alone does not stop it: it would be decoded (1M points here, 20M
    # in the issue: 14 s and +1.3 GB before the service refused it).
    assert 1_000_000 * record <= las_module._LAZ_MAX_RATIO * (len(data) - offset)
    import laspy

    forbid(monkeypatch, laspy, "read", "open")
    path = tmp_path / "bomb.laz"
    path.write_bytes(data)
    for source in (data, path, io.BytesIO(data)):
        with pytest.raises(PointLimitError, match=r"^LAZ: the header declares 1000000 points, over the limit "
                                                  r"100000 \(max_points\)$") as info:
            rio.read_cloud(source, max_points=100_000)
        assert (info.value.count, info.value.limit, info.value.at_least) == (1_000_000, 100_000, False)
    assert rio.declared_points(path) == rio.declared_points(data) == 1_000_000


def las_bytes(n: int) -> bytes:
    laspy = pytest.importorskip("laspy")
    header = laspy.LasHeader(point_format=2, version="1.2")
    header.scales, header.offsets = np.full(3, 0.001), np.zeros(3)
    las = laspy.LasData(header)
    las.x, las.y, las.z = np.round(RNG.uniform(-50, 50, (3, n)), 3)
    buf = io.BytesIO()
    las.write(buf)
    return buf.getvalue()


def test_las_header_count_patched_to_20_million_is_refused_at_once(monkeypatch):
    data = las_bytes(20)
    # Within the limit (the exact count included) the file reads as before.
    assert len(rio.read_cloud(data, max_points=20)) == 20
    huge = bytearray(data)
    huge[107:111] = np.array([20_000_000], "<u4").tobytes()
    import laspy

    forbid(monkeypatch, laspy, "read", "open")
    tracemalloc.start()
    try:
        with pytest.raises(PointLimitError, match="LAS: the header declares 20000000 points, over the limit 2000000"):
            rio.read_cloud(bytes(huge), max_points=2_000_000)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 1 << 20
    with pytest.raises(PointLimitError, match="declares 20 points, over the limit 19"):
        rio.read_cloud(data, max_points=19)


def test_las_14_counts_the_64_bit_point_count():
    laspy = pytest.importorskip("laspy")
    header = laspy.LasHeader(point_format=6, version="1.4")
    las = laspy.LasData(header)
    las.x, las.y, las.z = RNG.normal(size=(3, 30))
    buf = io.BytesIO()
    las.write(buf)
    data = bytearray(buf.getvalue())
    assert rio.declared_points(bytes(data)) == 30
    data[247:255] = np.array([5_000_000_000], "<u8").tobytes()
    assert rio.declared_points(bytes(data)) == 5_000_000_000
    with pytest.raises(PointLimitError, match="declares 5000000000 points"):
        rio.read_cloud(bytes(data), max_points=1000)


# ------------------------------------------------------------------------------------------ PLY

@pytest.mark.parametrize("binary", [True, False])
def test_ply_vertex_count_is_checked_before_the_body(monkeypatch, tmp_path, binary):
    data = rio.cloud_bytes(PointCloud(RNG.normal(size=(5000, 3))), "ply", binary=binary)
    assert len(rio.read_cloud(data, max_points=5000)) == 5000
    forbid(monkeypatch, ply_module, "_read_ascii", "_read_binary", "scan_text", "parse_rows")
    path = tmp_path / "c.ply"
    path.write_bytes(data)
    for source in (data, path):
        with pytest.raises(PointLimitError, match=r"^PLY: the header declares 5000 points, over the limit 4999"
                           ) as info:
            rio.read_cloud(source, max_points=4999)
        assert (info.value.count, info.value.limit, info.value.at_least) == (5000, 4999, False)
    # A body far shorter than its declared count: the limit speaks first, nothing is allocated.
    head = data[:data.index(b"end_header\n") + len(b"end_header\n")].replace(b"element vertex 5000",
                                                                             b"element vertex 1000000000000")
    with pytest.raises(PointLimitError, match="declares 1000000000000 points, over the limit 2000000"):
        rio.read_cloud(head + b"0 0 0\n", format="ply", max_points=2_000_000)


# ------------------------------------------------------------------------------------------ PCD

def pcd_header(n, data):
    return (f"# .PCD v0.7\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n"
            f"WIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {data}\n").encode()


def lzf_literals(raw: bytes) -> bytes:
    """A valid LZF stream of literal runs only (32 bytes each at most)."""
    return b"".join(bytes([len(raw[i:i + 32]) - 1]) + raw[i:i + 32] for i in range(0, len(raw), 32))


def pcd_cloud(points, kind):
    n = len(points)
    if kind == "ascii":
        return pcd_header(n, "ascii") + "".join(f"{x} {y} {z}\n" for x, y, z in points).encode()
    if kind == "binary":
        return pcd_header(n, "binary") + points.astype("<f4").tobytes()
    raw = np.ascontiguousarray(points.astype("<f4").T).tobytes()  # one field after the other
    packed = lzf_literals(raw)
    return pcd_header(n, "binary_compressed") + np.array([len(packed), len(raw)], "<u4").tobytes() + packed


@pytest.mark.parametrize("kind", ["ascii", "binary", "binary_compressed"])
def test_pcd_points_are_checked_before_the_body(monkeypatch, kind):
    points = np.round(RNG.normal(size=(3000, 3)), 3)
    data = pcd_cloud(points, kind)
    got = rio.read_cloud(data, max_points=3000)
    np.testing.assert_array_equal(got.points, points.astype(np.float32))
    assert rio.declared_points(data) == 3000
    forbid(monkeypatch, pcd_module, "_read_compressed", "scan_text", "parse_rows")
    with pytest.raises(PointLimitError, match=r"^PCD: the header declares 3000 points, over the limit 2999") as info:
        rio.read_cloud(data, max_points=2999)
    assert (info.value.count, info.value.at_least) == (3000, False)


def test_pcd_width_times_height_is_the_declared_count():
    head = pcd_header(0, "binary").replace(b"WIDTH 0\nHEIGHT 1", b"WIDTH 640\nHEIGHT 480").replace(b"POINTS 0\n", b"")
    assert rio.declared_points(head, "pcd") == 640 * 480
    with pytest.raises(PointLimitError, match="declares 307200 points"):
        rio.read_cloud(head, format="pcd", max_points=300_000)


# ----------------------------------------------------------------------------------------- text

def test_text_bomb_is_refused_after_counting_to_the_limit(monkeypatch):
    data = text_cloud(2_000_000)  # 12 MB, 2M points
    scanned = []
    scan = xyz_module.scan_text

    def spy(block, **kwargs):
        scanned.append(len(block))
        return scan(block, **kwargs)

    monkeypatch.setattr(xyz_module, "scan_text", spy)
    forbid(monkeypatch, xyz_module, "parse_rows")
    with pytest.raises(PointLimitError, match=r"^XYZ: the file holds more than 1000 points, over the limit 1000 "
                                              r"\(max_points\); reading stopped at point 1001$") as info:
        rio.read_cloud(data, format="xyz", max_points=1000)
    assert (info.value.count, info.value.limit, info.value.at_least) == (1001, 1000, True)
    # Counted piece by piece, stopping in the first piece: the 12 MB were never scanned whole.
    assert sum(scanned) <= xyz_module.COUNT_CHUNK


def test_text_bomb_from_a_file_is_not_read_past_the_limit(tmp_path):
    data = text_cloud(2_000_000)  # 12 MB
    reader = CountingReader(data)
    with pytest.raises(PointLimitError, match="more than 1000000 points"):
        rio.read_cloud(reader, format="xyz", max_points=1_000_000)
    assert reader.bytes_read < 0.6 * len(data)  # 1M lines of 6 bytes (6 MB) and at most one piece more
    path = tmp_path / "bomb.xyz"
    path.write_bytes(data)
    tracemalloc.start()
    try:
        with pytest.raises(PointLimitError, match="more than 1000 points"):
            rio.read_cloud(path, max_points=1000)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 8 << 20  # the whole file alone is 12 MB; a full parse of it several hundred


@pytest.mark.parametrize("seekable", [True, False])
def test_text_under_the_limit_reads_the_same_through_every_source(tmp_path, seekable):
    cloud = PointCloud(RNG.normal(size=(3000, 3)), None, RNG.integers(0, 256, (3000, 3), dtype=np.uint8))
    data = rio.cloud_bytes(cloud, "xyz")
    (tmp_path / "c.xyz").write_bytes(data)
    want = rio.read_cloud(data, format="xyz")
    for source in (data, tmp_path / "c.xyz", CountingReader(data, seekable=seekable)):
        got = rio.read_cloud(source, format="xyz", max_points=3000)
        np.testing.assert_array_equal(got.points, want.points)
        np.testing.assert_array_equal(got.colors, want.colors)


@pytest.mark.parametrize("what", ["header row", "pts count", "comments and blank lines", "bom"])
def test_text_limit_counts_points_not_lines(what):
    n = 50
    body = text_cloud(n, b"1,2,3\n")
    lead = {"header row": b"x,y,z\n", "pts count": f"{n}\n".encode(), "comments and blank lines": b"",
            "bom": b"\xef\xbb\xbf"}[what]
    if what == "comments and blank lines":
        body = b"".join(b"# a comment\n\n" + line + b"\n" for line in body.splitlines())
    data = lead + body
    assert len(rio.read_cloud(data, format="xyz", min_points=1, max_points=n)) == n
    with pytest.raises(PointLimitError, match=f"more than {n - 1} points"):
        rio.read_cloud(data, format="xyz", min_points=1, max_points=n - 1)
    reader = CountingReader(data)
    assert len(rio.read_cloud(reader, format="xyz", min_points=1, max_points=n)) == n


def test_text_over_the_limit_with_a_bom_or_a_long_line_is_still_counted():
    with pytest.raises(PointLimitError):
        rio.read_cloud(b"\xef\xbb\xbf" + text_cloud(300_000), format="xyz", max_points=1000)
    long_comment = b"# " + b"x" * (3 << 20) + b"\n"  # one line across several pieces
    with pytest.raises(PointLimitError):
        rio.read_cloud(CountingReader(long_comment + text_cloud(2000)), format="xyz", max_points=1000)
    assert len(rio.read_cloud(CountingReader(long_comment + text_cloud(1000)), format="xyz",
                              max_points=1000)) == 1000


def test_binary_data_in_a_text_cloud_is_still_reported_as_malformed():
    with pytest.raises(CloudFormatError, match="XYZ: line 3: unexpected byte 0x00"):
        rio.read_cloud(b"1 2 3\n4 5 6\n\x00\x01" + text_cloud(300), format="xyz", max_points=100)


# ------------------------------------------------------------------------------ declared_points

def test_declared_points_reads_the_header_only(tmp_path):
    data = rio.cloud_bytes(PointCloud(RNG.normal(size=(200_000, 3))), "ply")  # 4.8 MB
    reader = CountingReader(data)
    assert rio.declared_points(reader) == 200_000
    assert reader.bytes_read <= rio._HEAD_BYTES
    (tmp_path / "c.ply").write_bytes(data)
    (tmp_path / "c.xyz").write_bytes(text_cloud(20))
    assert rio.declared_points(tmp_path / "c.ply") == 200_000
    assert rio.declared_points(str(tmp_path / "c.ply"), format="ply") == 200_000
    assert rio.declared_points(tmp_path / "c.xyz") is None  # text declares no count
    assert rio.declared_points(text_cloud(20)) is None
    with pytest.raises(CloudFormatError, match="PLY: line 3: expected 'element <name> <count>'"):
        rio.declared_points(b"ply\nformat ascii 1.0\nelement vertex many\nend_header\n")
    with pytest.raises(CloudFormatError, match="the source is empty"):
        rio.declared_points(b"")
    with pytest.raises(ValueError, match="format"):
        rio.declared_points(data, format="obj")


def test_declared_points_of_a_pcd_header_longer_than_the_first_read():
    comments = b"".join(b"# " + b"c" * 4000 + b"\n" for _ in range(400))  # 1.6 MB of header comments
    data = comments + pcd_header(7, "binary") + np.zeros((7, 3), "<f4").tobytes()
    assert rio.declared_points(CountingReader(data), "pcd") == 7
    assert len(rio.read_cloud(CountingReader(data), format="pcd", min_points=1, max_points=7)) == 7
