"""LAS and LAZ (compressed LAS) clouds through laspy, with size checks before laspy allocates."""
from __future__ import annotations

import io

import numpy as np

from ..cloud import PointCloud
from ..errors import CloudFormatError
from ._common import check_max_points, finite_rows

__all__ = ["read_las", "las_declared_points", "laz_backends"]

_HEADER_MIN = 227
# LAZ compresses typical scans 5-15x; refusing counts that would need more than this many
# uncompressed bytes per compressed byte keeps a forged header from allocating terabytes.
_LAZ_MAX_RATIO = 2000


def laz_backends() -> tuple:
    """The LAZ decompression backends laspy can use here (empty when neither lazrs nor laszip is installed)."""
    import laspy

    return tuple(laspy.LazBackend.detect_available())


def las_declared_points(data: bytes) -> int:
    """The point count the LAS/LAZ header declares, from the header bytes alone (the first 255
    bytes suffice; nothing is decompressed): the legacy 32-bit count, or for LAS 1.4 the 64-bit
    one when it is larger.

    Raises
    ------
    CloudFormatError
        If `data` does not start with a LAS header.
    """
    return _header(data)[4]


def _header(data: bytes) -> tuple[int, int, int, int, int]:
    """(minor version, offset to the point data, point format byte, record length, point count)."""
    if len(data) < _HEADER_MIN or data[:4] != b"LASF":
        raise CloudFormatError(f"LAS: not a LAS file: expected the signature 'LASF' and a header of at least "
                               f"{_HEADER_MIN} bytes, got {len(data)} bytes starting {data[:4]!r}")
    minor = data[25]
    offset = int(np.frombuffer(data, "<u4", 1, 96)[0])
    point_format = data[104]
    record = int(np.frombuffer(data, "<u2", 1, 105)[0])
    count = int(np.frombuffer(data, "<u4", 1, 107)[0])
    if minor >= 4 and len(data) >= 255:
        count = max(count, int(np.frombuffer(data, "<u8", 1, 247)[0]))
    return minor, offset, point_format, record, count


def read_las(data: bytes, *, compressed_hint: bool = False, max_points: int | None = None
             ) -> tuple[PointCloud, dict]:
    """Read a LAS 1.0-1.4 or LAZ file: scaled x, y, z as float64 and, when the point format has them,
    colours (16-bit values scaled by 1/257; files whose colours never exceed 255 are taken as 8-bit).

    `max_points` (None: no limit) is checked against the header's point count before anything
    is decompressed or decoded.

    Raises
    ------
    CloudFormatError
        For a bad or truncated header or point block, a declared point count the data cannot hold,
        or LAZ data when no LAZ backend is installed (the message names the package to install).
    PointLimitError
        If the header declares more than `max_points` points.
    """
    minor, offset, point_format, record, count = _header(data)
    compressed = bool(point_format & 0x80) or compressed_hint
    check_max_points(count, max_points, fmt="LAZ" if compressed else "LAS")
    if compressed:
        if not laz_backends():
            raise CloudFormatError("LAZ (compressed LAS) needs a LAZ backend for laspy: install the 'lazrs' "
                                   "package (pip install lazrs) or 'laszip'")
        if count * record > _LAZ_MAX_RATIO * max(len(data) - offset, 1):
            raise CloudFormatError(f"LAZ: the header declares {count} points of {record} bytes, far more than "
                                   f"{len(data) - offset} compressed bytes can hold")
    elif offset + count * record > len(data):
        have = max(len(data) - offset, 0)
        raise CloudFormatError(f"LAS: the header declares {count} points of {record} bytes ({count * record} "
                               f"bytes from byte offset {offset}) but only {have} bytes follow; point "
                               f"{have // max(record, 1)} is incomplete (truncated file or a declared count "
                               f"that is too large)")
    import laspy

    try:
        las = laspy.read(io.BytesIO(data))
    except Exception as exc:  # laspy raises LaspyException, ValueError, struct.error, lazrs errors ...
        raise CloudFormatError(f"LAS: the file could not be read: {exc}") from exc
    if len(las.points) != count:
        raise CloudFormatError(f"LAS: the header declares {count} points but {len(las.points)} were read")
    points = finite_rows(np.column_stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)]).reshape(-1, 3),
                         what="position", where=lambda i: f"point {i}", fmt="LAS")
    colors = None
    if {"red", "green", "blue"} <= set(las.point_format.dimension_names):
        rgb = np.column_stack([np.asarray(las[c], dtype=np.float64) for c in ("red", "green", "blue")]).reshape(-1, 3)
        if rgb.size and rgb.max() > 255:
            rgb = rgb / 257.0
        colors = np.rint(rgb).astype(np.uint8)
    info = {"version": f"{data[24]}.{minor}", "point_format": int(point_format & 0x3F), "compressed": compressed}
    return PointCloud(points, None, colors), info
