"""Reading and writing point clouds (PLY, XYZ/PTS, PCD, LAS/LAZ) and meshes (PLY, OBJ, STL, OFF, GLB).

Every reader takes the whole file as bytes and is vectorised (no Python loop over points); bad
input raises `CloudFormatError` saying what is wrong and where (PLY header line, body byte offset,
text line number), never a silent empty or partial cloud. A point limit (``max_points``) is
checked before any point is decoded: against the count a header declares (PLY, PCD, LAS/LAZ;
`declared_points` reads it alone), or while counting a text cloud's lines, which stops at the
limit (`PointLimitError`).
"""
from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

from .._validate import choice
from ..cloud import PointCloud
from ..errors import CloudFormatError, PointLimitError, TooFewPointsError
from ._common import check_max_points, too_many_rows
from .las import las_declared_points, laz_backends, read_las
from .mesh import as_trimesh, decode_mesh, encode_mesh
from .pcd import pcd_declared_points, read_pcd
from .ply import ply_declared_points, read_ply, write_ply
from .xyz import COUNT_CHUNK, count_point_lines, read_xyz, write_xyz

__all__ = [
    "read_cloud", "declared_points", "write_cloud", "cloud_bytes", "read_mesh", "write_mesh", "mesh_bytes",
    "sniff_format", "as_trimesh", "laz_backends",
    "CLOUD_FORMATS", "CLOUD_WRITE_FORMATS", "MESH_FORMATS", "MEDIA_TYPES", "CLOUD_EXTENSIONS", "MESH_EXTENSIONS",
]

#: Formats `read_cloud` accepts.
CLOUD_FORMATS = ("ply", "xyz", "pts", "pcd", "las", "laz")
#: Formats `write_cloud` and `cloud_bytes` produce.
CLOUD_WRITE_FORMATS = ("ply", "xyz")
#: Formats of `read_mesh`, `write_mesh` and `mesh_bytes`.
MESH_FORMATS = ("ply", "obj", "stl", "off", "glb")
#: File name extensions (lower case) and the cloud format they imply.
CLOUD_EXTENSIONS = {".ply": "ply", ".xyz": "xyz", ".txt": "xyz", ".csv": "xyz", ".asc": "xyz", ".xyzn": "xyz",
                    ".xyzrgb": "xyz", ".pts": "pts", ".pcd": "pcd", ".las": "las", ".laz": "laz"}
MESH_EXTENSIONS = {"." + f: f for f in MESH_FORMATS}
#: Content type of each format, for HTTP responses. IANA-registered where one exists (obj, stl,
#: glb, las, laz); the conventional x- names elsewhere.
MEDIA_TYPES = {
    "ply": "application/x-ply",
    "obj": "model/obj",
    "stl": "model/stl",
    "off": "application/x-off",
    "glb": "model/gltf-binary",
    "xyz": "text/plain",
    "pts": "text/plain",
    "pcd": "application/x-pcd",
    "las": "application/vnd.las",
    "laz": "application/vnd.laszip",
}

_PCD_SIGNATURE = re.compile(rb"\A\s*(?:#[^\n]*\n\s*)*VERSION\b")
#: Bytes read first from a path or file object: enough for every header (a PLY header may take
#: up to 1 MiB) and for sniffing the format.
_HEAD_BYTES = (1 << 20) + 4096


def read_cloud(source, *, format: str | None = None, min_points: int = 10,
               max_points: int | None = None) -> PointCloud:
    """Read a point cloud from a file path, bytes or a binary file object.

    Parameters
    ----------
    source : str, os.PathLike, bytes, bytearray, memoryview or binary file object
        A str is always a path; bytes are always the file's content.
    format : {"ply", "xyz", "pts", "pcd", "las", "laz"} or None, default None
        None: from the file name's extension when it is known (.ply; .xyz, .txt, .csv, .asc,
        .xyzn, .xyzrgb; .pts; .pcd; .las; .laz), otherwise sniffed from the content: the
        ``ply`` magic, a PCD ``VERSION`` header, the LAS ``LASF`` signature, else text read as XYZ.
    min_points : int, default 10
        Fewest points accepted; a well-formed file with fewer raises `TooFewPointsError` (a file
        with no points at all always does). 10 is about the least a local surface fit needs.
    max_points : int or None, default None
        Most points accepted (None: no limit). A cloud with more raises `PointLimitError` before
        any point data is decoded: PLY, PCD and LAS/LAZ are refused by the count their header
        declares (from a path or file object only the header is read), text clouds once counting
        their lines reaches ``max_points + 1`` points (from a path or file object the rest of the
        file is not read).

    Returns
    -------
    PointCloud
        points (N, 3) float64, normals (N, 3) float64 or None, colors (N, 3) uint8 or None; meta
        holds ``format`` and format details (PLY encoding and element counts, the XYZ layout, ...).

    Raises
    ------
    CloudFormatError
        If the content is malformed; the message says what and where. Also for an empty source,
        binary data with no known signature, and LAZ without an installed LAZ backend.
    TooFewPointsError
        If the file is well formed but holds fewer than `min_points` points.
    PointLimitError
        If it holds more than `max_points` points (attributes ``count``: the declared count, or
        ``max_points + 1`` for text, with ``at_least`` True; ``limit``).
    TypeError
        For a source of another kind, or a file object opened in text mode.
    ValueError
        For an unknown `format` (the message lists the allowed ones) or a bad `min_points` or
        `max_points`.
    """
    if format is not None:
        choice(format, name="format", allowed=CLOUD_FORMATS)
    for key, value in (("min_points", min_points), ("max_points", max_points)):
        if value is None and key == "max_points":
            continue
        if isinstance(value, bool) or not isinstance(value, int):
            raise TypeError(f"{key} must be an int{' or None' if key == 'max_points' else ''}, got "
                            f"{type(value).__name__}")
        if value < 1:
            raise ValueError(f"{key} must be >= 1 (an empty cloud is never returned), got {value}")
    data, name = _read_source(source, format=format, max_points=max_points)
    if not data:
        raise CloudFormatError("the source is empty (0 bytes)")
    if format is None:
        format = _format_of(name, data)
    if format == "ply":
        cloud, info = read_ply(data, max_points=max_points)
    elif format in ("xyz", "pts"):
        cloud, info = read_xyz(data, what=format.upper(), max_points=max_points)
    elif format == "pcd":
        cloud, info = read_pcd(data, max_points=max_points)
    else:
        cloud, info = read_las(data, compressed_hint=format == "laz", max_points=max_points)
    if max_points is not None and len(cloud) > max_points:  # the readers refuse first; never returned
        raise PointLimitError(f"{format.upper()}: the file holds {len(cloud)} points, over the limit "
                              f"{max_points} (max_points)", len(cloud), max_points)
    if len(cloud) < min_points:
        raise TooFewPointsError(f"{format.upper()}: the file holds {len(cloud)} points, fewer than "
                                f"min_points={min_points}")
    meta = {"format": format, **info}
    if name:
        meta["source"] = name
    return cloud.replace(meta=meta)


def declared_points(source, format: str | None = None) -> int | None:
    """The point count a cloud file's header declares, reading the header only (no point data).

    Parameters
    ----------
    source : str, os.PathLike, bytes or binary file object
        As for `read_cloud`. From a path only the first MiB is read (a PCD header longer than
        that excepted); a file object is read from its position.
    format : str or None, default None
        As for `read_cloud`: None takes it from the extension, else sniffs the content.

    Returns
    -------
    int or None
        PLY: the ``element vertex`` count; PCD: POINTS (WIDTH x HEIGHT); LAS/LAZ: the header's
        point count. None for text clouds (XYZ, PTS, ...), which declare no count: `read_cloud`
        with ``max_points`` counts their lines instead.

    Raises
    ------
    CloudFormatError
        For an empty source or a malformed header (as `read_cloud` would report it).
    """
    if format is not None:
        choice(format, name="format", allowed=CLOUD_FORMATS)
    if isinstance(source, (str, os.PathLike)):
        with open(source, "rb") as f:
            head, name = f.read(_HEAD_BYTES), Path(source).name
            complete = len(head) < _HEAD_BYTES or not f.read(1)
    elif isinstance(source, (bytes, bytearray, memoryview)):
        head, name, complete = bytes(source), None, True
    elif hasattr(source, "read"):
        head, name = _read_some(source, _HEAD_BYTES)
        complete = len(head) < _HEAD_BYTES
    else:
        raise TypeError(f"source must be a path, bytes or a binary file object, got {type(source).__name__}")
    if not head:
        raise CloudFormatError("the source is empty (0 bytes)")
    format = format or _format_of(name, head)
    if format in ("xyz", "pts"):
        return None
    try:
        return _declared(head, format)[0]
    except CloudFormatError:
        if complete:
            raise
    data = _read_source(source)[0] if isinstance(source, (str, os.PathLike)) else head + _read_some(source)[0]
    return _declared(data, format)[0]


def _declared(data: bytes, format: str) -> tuple[int, str]:
    """(declared point count, format label of the messages) from a prefix holding the header."""
    if format == "ply":
        return ply_declared_points(data), "PLY"
    if format == "pcd":
        return pcd_declared_points(data), "PCD"
    count = las_declared_points(data)
    return count, "LAZ" if format == "laz" or data[104] & 0x80 else "LAS"


def _format_of(name: str | None, data: bytes) -> str:
    suffix = Path(name).suffix.lower() if name else ""
    return CLOUD_EXTENSIONS.get(suffix) or sniff_format(data)


def sniff_format(data: bytes) -> str:
    """The cloud format of `data` from its first bytes: "ply", "pcd", "las" or "xyz" (text).

    Raises
    ------
    CloudFormatError
        If the data is binary (control bytes in its first 4 KiB) but has no known signature.
    """
    if data[:3] == b"ply" and data[3:4] in (b"\n", b"\r"):
        return "ply"
    if data[:4] == b"LASF":
        return "las"
    head = data[:4096]
    if _PCD_SIGNATURE.match(head):
        return "pcd"
    arr = np.frombuffer(head, dtype=np.uint8)
    control = np.flatnonzero((arr < 32) & ~np.isin(arr, (9, 10, 11, 12, 13)))
    bad = int(control[0]) if control.size else None
    if bad is not None:
        raise CloudFormatError(f"not a point cloud: binary data (byte 0x{head[bad]:02x} at byte offset {bad}) "
                               f"without a PLY, PCD or LAS signature; first bytes {data[:16]!r}")
    return "xyz"


def write_cloud(cloud: PointCloud, target, *, format: str | None = None, binary: bool = True,
                header: bool = True) -> None:
    """Write a cloud to a path or a binary file object.

    Parameters
    ----------
    cloud : PointCloud
        Any size, N = 0 included.
    target : str, os.PathLike or binary file object
    format : {"ply", "xyz"} or None, default None
        None: from the path's extension (.ply; .xyz or .txt); required for a file object without a name.
    binary : bool, default True
        PLY only: binary_little_endian, or ascii when False. Both are exact (ascii uses ``%.17g``).
    header : bool, default True
        XYZ only (always text, ``%.17g``, exact): start with a ``# x y z ...`` comment naming the
        columns so the file reads back unambiguously; False for readers that reject comments (trimesh).
    """
    fmt = _target_format(target, format, CLOUD_WRITE_FORMATS, {".ply": "ply", ".xyz": "xyz", ".txt": "xyz"})
    _write_target(target, cloud_bytes(cloud, fmt, binary=binary, header=header))


def cloud_bytes(cloud: PointCloud, format: str, *, binary: bool = True, header: bool = True) -> bytes:
    """The bytes `write_cloud` writes for `cloud` in `format` ("ply" or "xyz")."""
    if not isinstance(cloud, PointCloud):
        raise TypeError(f"cloud must be a PointCloud, got {type(cloud).__name__}")
    choice(format, name="format", allowed=CLOUD_WRITE_FORMATS)
    return write_ply(cloud, binary=binary) if format == "ply" else write_xyz(cloud, header=header)


def read_mesh(source, *, format: str | None = None):
    """Read a triangle mesh (PLY, OBJ, STL, OFF, GLB) into a `trimesh.Trimesh` (vertex order kept).

    Parameters
    ----------
    source : str, os.PathLike, bytes or binary file object
    format : {"ply", "obj", "stl", "off", "glb"} or None, default None
        None: from the file name's extension (required for bytes).

    Raises
    ------
    CloudFormatError
        If the data cannot be parsed or holds no triangles (the class is the library's "bad file" error).
    ValueError
        For an unknown or missing format.
    """
    if format is not None:
        choice(format, name="format", allowed=MESH_FORMATS)
    data, name = _read_source(source)
    if format is None:
        format = MESH_EXTENSIONS.get(Path(name).suffix.lower()) if name else None
        if format is None:
            raise ValueError(f"format must be given for a mesh source without a known extension; one of "
                             f"{sorted(MESH_FORMATS)}")
    if not data:
        raise CloudFormatError("the source is empty (0 bytes)")
    return decode_mesh(data, format)


def write_mesh(mesh, target, *, format: str | None = None, precision: str = "float32") -> None:
    """Write a mesh (trimesh.Trimesh, (vertices, faces) or an object with vertices/faces[/normals/colors]).

    Vertex normals are kept in PLY, OBJ and GLB; vertex colours in PLY, OBJ and GLB; STL and OFF
    hold positions and faces only. An OBJ object is named after the target file (its stem).
    A PLY's positions and normals are `precision` ("float32", the default, or "float64": exact).
    """
    fmt = _target_format(target, format, MESH_FORMATS, MESH_EXTENSIONS)
    path = target if isinstance(target, (str, os.PathLike)) else getattr(target, "name", None)
    name = Path(path).stem if isinstance(path, (str, os.PathLike)) else None
    _write_target(target, mesh_bytes(mesh, fmt, name=name, precision=precision))


def mesh_bytes(mesh, format: str, *, name: str | None = None, precision: str = "float32") -> bytes:
    """The bytes `write_mesh` writes for `mesh` in `format` (one of MESH_FORMATS); `name`
    names the OBJ object (none when None); `precision` the PLY's float type."""
    choice(format, name="format", allowed=MESH_FORMATS)
    return encode_mesh(mesh, format, name=name, precision=precision)


def _read_source(source, *, format: str | None = None, max_points: int | None = None) -> tuple[bytes, str | None]:
    """The bytes and file name of `source`. With `max_points`, a path or file object is read
    through `_read_within`, which refuses a cloud over the limit before reading all of it."""
    if isinstance(source, (str, os.PathLike)):
        path = Path(source)
        if max_points is None:
            return path.read_bytes(), path.name
        with open(path, "rb") as f:
            return _read_within(f, path.name, format, max_points), path.name
    if isinstance(source, (bytes, bytearray, memoryview)):
        return bytes(source), None
    if hasattr(source, "read"):
        name = getattr(source, "name", None)
        name = name if isinstance(name, str) else None
        if max_points is None:
            return _read_some(source)[0], name
        return _read_within(source, name, format, max_points), name
    raise TypeError(f"source must be a path, bytes or a binary file object, got {type(source).__name__}")


def _read_some(f, size: int = -1) -> tuple[bytes, str | None]:
    data = f.read(size)
    if isinstance(data, str):
        raise TypeError("source file object must be opened in binary mode ('rb'), it returned str")
    name = getattr(f, "name", None)
    return bytes(data), name if isinstance(name, str) else None


def _read_within(f, name: str | None, format: str | None, max_points: int) -> bytes:
    """Read a cloud file from `f`, refusing one over `max_points` as early as its format allows.

    The first MiB comes first: a header (PLY, PCD, LAS/LAZ) declaring more points raises
    PointLimitError before the rest is read; a text cloud is read in pieces of COUNT_CHUNK bytes
    while its point lines are counted, and refused at ``max_points + 2`` lines with values (a
    header row or PTS count line may be the first), so the rest of a file over the limit is never
    read. Anything malformed is left to the reader, which reports it on the whole data.
    """
    try:
        start = f.tell() if f.seekable() else None
    except (AttributeError, OSError, ValueError):
        start = None
    head = _read_some(f, _HEAD_BYTES)[0]
    if not head:
        return head
    try:
        fmt = format or _format_of(name, head)
    except CloudFormatError:
        return head + _read_some(f)[0]
    if fmt in ("xyz", "pts"):
        pieces = [head]

        def stream():
            yield from (head[i:i + COUNT_CHUNK] for i in range(0, len(head), COUNT_CHUNK))
            while chunk := _read_some(f, COUNT_CHUNK)[0]:
                pieces.append(chunk)
                yield chunk

        counted = count_point_lines(stream(), stop=max_points + 2)
        if counted is not None and counted >= max_points + 2:
            raise too_many_rows(max_points, fmt=fmt.upper())
        if start is not None:  # read again in one piece rather than hold the pieces and their join
            pieces.clear()
            f.seek(start)
            return _read_some(f)[0]
        return b"".join(pieces) + _read_some(f)[0]
    try:
        count, label = _declared(head, fmt)
    except CloudFormatError:  # a malformed (or, for PCD, very long) header: the reader says which
        count, label = None, None
    if count is not None:
        check_max_points(count, max_points, fmt=label)
    return head + _read_some(f)[0]


def _target_format(target, format, allowed, extensions) -> str:
    if format is not None:
        return choice(format, name="format", allowed=allowed)
    name = str(target) if isinstance(target, (str, os.PathLike)) else getattr(target, "name", None)
    fmt = extensions.get(Path(name).suffix.lower()) if isinstance(name, str) else None
    if fmt is None:
        raise ValueError(f"format must be given when the target has no known extension ({name!r}); one of "
                         f"{sorted(allowed)}")
    return fmt


def _write_target(target, data: bytes) -> None:
    if isinstance(target, (str, os.PathLike)):
        Path(target).write_bytes(data)
    elif hasattr(target, "write"):
        try:
            target.write(data)
        except TypeError as exc:
            raise TypeError("target file object must be opened in binary mode ('wb')") from exc
    else:
        raise TypeError(f"target must be a path or a binary file object, got {type(target).__name__}")
