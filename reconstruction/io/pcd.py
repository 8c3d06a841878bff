"""PCD (Point Cloud Library) clouds: ASCII, binary and binary_compressed (LZF) readers."""
from __future__ import annotations

import numpy as np

from ..cloud import PointCloud
from ..errors import CloudFormatError
from ._common import check_max_points, finite_rows
from ._text import parse_rows, scan_text

__all__ = ["read_pcd", "pcd_declared_points"]

_TYPES = {("F", 4): "f4", ("F", 8): "f8", ("I", 1): "i1", ("I", 2): "i2", ("I", 4): "i4", ("I", 8): "i8",
          ("U", 1): "u1", ("U", 2): "u2", ("U", 4): "u4", ("U", 8): "u8"}
_KEYS = ("VERSION", "FIELDS", "SIZE", "TYPE", "COUNT", "WIDTH", "HEIGHT", "VIEWPOINT", "POINTS", "DATA")
_DATA = ("ascii", "binary", "binary_compressed")
_MAX_HEADER_LINES = 1000
_LZF_MAX_RATIO = 100  # an LZF back-reference of at most 264 bytes costs 3 bytes, so ~88x at most


def read_pcd(data: bytes, *, max_points: int | None = None) -> tuple[PointCloud, dict]:
    """Read a PCD file (v0.5-0.7) into a PointCloud.

    Fields x, y, z (count 1) give the points; normal_x, normal_y, normal_z the normals; ``rgb`` or
    ``rgba`` (a packed 0x00RRGGBB value stored as F 4, U 4 or I 4) the colours. Other fields are
    skipped. ``DATA`` may be ascii, binary or binary_compressed (LZF, fields stored one after the
    other). Organised clouds with NaN points (no return) are refused like any non-finite coordinate.
    `max_points` (None: no limit) is checked against the header's POINTS (= WIDTH x HEIGHT) before
    the body is read or decompressed.

    Raises
    ------
    CloudFormatError
        For a malformed header (with its line), a body of the wrong size (with the byte offset),
        a bad ASCII row (with its line), a corrupt compressed block, or a non-finite coordinate.
    PointLimitError
        If the header declares more than `max_points` points.
    """
    header, body_offset, body_line = _parse_header(data)
    fields, kind, n = header["fields"], header["data"], header["points"]
    check_max_points(n, max_points, fmt="PCD")
    if kind == "ascii":
        body = data[body_offset:]
        width = sum(f[3] for f in fields)
        body, table = scan_text(body, line_offset=body_line, what="PCD")
        rows = np.flatnonzero(table.ntokens > 0)
        if rows.size != n:
            raise CloudFormatError(f"PCD: the header declares {n} points but the body has {rows.size} rows")
        bad = np.flatnonzero(table.ntokens[rows] != width)
        if bad.size:
            row = int(rows[bad[0]])
            raise CloudFormatError(f"PCD: line {row + 1 + body_line} has {int(table.ntokens[row])} values, "
                                   f"expected {width}")
        values = parse_rows(body, table, rows, line_offset=body_line, what="PCD").reshape(n, width)
        columns, col = {}, 0
        for name, code, size, count in fields:
            # Text of an F 4 field holds a float32, as binary readers would see it (packed rgb excepted).
            block = values[:, col] if count == 1 else values[:, col:col + count]
            columns[name] = block.astype(np.float32) if code == "f4" and name not in ("rgb", "rgba") else block
            col += count

        def where(i: int) -> str:
            return f"line {int(rows[i]) + 1 + body_line} (point {i})"

        ascii_rgb = True
    else:
        dtype = np.dtype([(name, "<" + code, (count,)) if count > 1 else (name, "<" + code)
                          for name, code, size, count in fields])
        need = n * dtype.itemsize
        have = len(data) - body_offset
        if kind == "binary":
            if need > have:
                row = have // dtype.itemsize
                raise CloudFormatError(f"PCD: binary body is too short: {n} points of {dtype.itemsize} bytes need "
                                       f"{need} bytes but {have} remain; point {row} is incomplete at body byte "
                                       f"offset {row * dtype.itemsize}")
            if need < have:
                raise CloudFormatError(f"PCD: {have - need} unexpected bytes after the last point, at body byte "
                                       f"offset {need}")
            table = np.frombuffer(data, dtype=dtype, count=n, offset=body_offset)
            columns = {name: table[name] for name in dtype.names}
        else:
            columns = _read_compressed(data, body_offset, fields, n, need)

        def where(i: int) -> str:
            return f"point {i} (body byte offset {i * dtype.itemsize})" if kind == "binary" else f"point {i}"

        ascii_rgb = False
    cloud = _fields_cloud(columns, {f[0]: f for f in fields}, where, ascii_rgb)
    return cloud, {"encoding": kind, "width": header["width"], "height": header["height"]}


def pcd_declared_points(data: bytes) -> int:
    """The point count the PCD header declares (POINTS, or WIDTH x HEIGHT), from the header alone:
    `data` may be any prefix of the file that holds the whole header.

    Raises
    ------
    CloudFormatError
        For a malformed header, or one that does not end (DATA line) within `data`.
    """
    return _parse_header(data)[0]["points"]


def _parse_header(data: bytes):
    pos, values, line = 0, {}, 0
    while True:
        line += 1
        if line > _MAX_HEADER_LINES:
            raise CloudFormatError(f"PCD: no DATA line in the first {_MAX_HEADER_LINES} lines")
        end = data.find(b"\n", pos)
        if end < 0:
            raise CloudFormatError(f"PCD: line {line}: the header ends before its DATA line")
        raw = data[pos:end]
        pos = end + 1
        try:
            text = raw.decode("ascii").strip()
        except UnicodeDecodeError:
            raise CloudFormatError(f"PCD: line {line}: the header is not ASCII text") from None
        if not text or text.startswith("#"):
            continue
        key, *rest = text.split()
        if key not in _KEYS:
            raise CloudFormatError(f"PCD: line {line}: unknown header keyword {key!r}; expected one of "
                                   f"{', '.join(_KEYS)}")
        if key in values:
            raise CloudFormatError(f"PCD: line {line}: {key} appears twice")
        values[key] = (rest, line)
        if key == "DATA":
            break
    for key in ("FIELDS", "SIZE", "TYPE", "WIDTH"):
        if key not in values:
            raise CloudFormatError(f"PCD: the header has no {key} line")
    names, fline = values["FIELDS"]
    nf = len(names)
    counts = values.get("COUNT", (["1"] * nf, fline))
    for key, (items, where) in (("SIZE", values["SIZE"]), ("TYPE", values["TYPE"]), ("COUNT", counts)):
        if len(items) != nf:
            raise CloudFormatError(f"PCD: line {where}: {key} has {len(items)} entries but FIELDS has {nf}")
    fields = []
    for j, name in enumerate(names):
        size, kind, count = values["SIZE"][0][j], values["TYPE"][0][j], counts[0][j]
        if not (size.isdigit() and count.isdigit() and int(count) >= 1):
            raise CloudFormatError(f"PCD: line {values['SIZE'][1]}: field {name!r} has SIZE {size!r} and COUNT "
                                   f"{count!r}; both must be positive integers")
        code = _TYPES.get((kind, int(size)))
        if code is None:
            raise CloudFormatError(f"PCD: line {values['TYPE'][1]}: field {name!r} has TYPE {kind!r} with SIZE "
                                   f"{size}; allowed are F 4/8, I 1/2/4/8, U 1/2/4/8")
        unique = name if name != "_" and name not in [f[0] for f in fields] else f"_pad{j}"
        fields.append((unique, code, int(size), int(count)))
    width, height = (_integer(values, key, default) for key, default in (("WIDTH", None), ("HEIGHT", 1)))
    points = _integer(values, "POINTS", width * height)
    if points != width * height:
        raise CloudFormatError(f"PCD: line {values['POINTS'][1]}: POINTS {points} is not WIDTH x HEIGHT = "
                               f"{width} x {height}")
    if "DATA" not in values or len(values["DATA"][0]) != 1 or values["DATA"][0][0] not in _DATA:
        got = " ".join(values["DATA"][0]) if "DATA" in values else "nothing"
        raise CloudFormatError(f"PCD: DATA must be one of {', '.join(_DATA)}, got {got!r}")
    have = {f[0]: f for f in fields}
    for axis in "xyz":
        if axis not in have:
            raise CloudFormatError(f"PCD: line {fline}: FIELDS has no {axis!r}")
        if have[axis][3] != 1:
            raise CloudFormatError(f"PCD: line {fline}: field {axis!r} must have COUNT 1")
    header = {"fields": fields, "width": width, "height": height, "points": points,
              "data": values["DATA"][0][0]}
    return header, pos, line


def _integer(values, key, default):
    if key not in values:
        return default
    items, line = values[key]
    if len(items) != 1 or not items[0].isdigit():
        raise CloudFormatError(f"PCD: line {line}: {key} must be one non-negative integer, got {' '.join(items)!r}")
    return int(items[0])


def _read_compressed(data, offset, fields, n, need):
    if len(data) - offset < 8:
        raise CloudFormatError("PCD: binary_compressed body is shorter than its 8-byte size prefix")
    packed, unpacked = (int(v) for v in np.frombuffer(data, dtype="<u4", count=2, offset=offset))
    if unpacked != need:
        raise CloudFormatError(f"PCD: binary_compressed block unpacks to {unpacked} bytes but {n} points need "
                               f"{need}")
    if offset + 8 + packed != len(data):
        raise CloudFormatError(f"PCD: binary_compressed block declares {packed} bytes but the body holds "
                               f"{len(data) - offset - 8} after the size prefix")
    if need > _LZF_MAX_RATIO * packed + 64:
        raise CloudFormatError(f"PCD: binary_compressed block claims {need} bytes from {packed}; LZF cannot "
                               f"expand that much")
    out = np.empty(need, dtype=np.uint8)
    src = np.frombuffer(data, dtype=np.uint8, count=packed, offset=offset + 8)
    from ._kernels import lzf_decompress

    written = lzf_decompress(src, out)
    if written != need:
        raise CloudFormatError(f"PCD: binary_compressed block is corrupt (LZF stream fails at compressed byte "
                               f"{-written - 1})" if written < 0 else
                               f"PCD: binary_compressed block unpacks to {written} bytes, expected {need}")
    columns, pos = {}, 0
    for name, code, size, count in fields:
        # Compressed PCD stores each field for all points, one field after the other.
        chunk = out[pos:pos + n * size * count].view("<" + code)
        columns[name] = chunk if count == 1 else chunk.reshape(n, count)
        pos += n * size * count
    return columns


def _fields_cloud(columns, fields, where, ascii_rgb) -> PointCloud:
    points = finite_rows(np.column_stack([columns[a] for a in "xyz"]).reshape(-1, 3), what="position",
                         where=where, fmt="PCD")
    normals = colors = None
    normal_names = [a for a in ("normal_x", "normal_y", "normal_z") if a in fields]
    if normal_names and len(normal_names) < 3:
        raise CloudFormatError(f"PCD: FIELDS has {', '.join(normal_names)} but not all of normal_x, normal_y, "
                               f"normal_z")
    if normal_names:
        normals = finite_rows(np.column_stack([columns[a] for a in normal_names]).reshape(-1, 3),
                              what="normal", where=where, fmt="PCD")
    name = "rgb" if "rgb" in fields else "rgba" if "rgba" in fields else None
    if name is not None:
        _, code, size, count = fields[name]
        if size != 4 or count != 1:
            raise CloudFormatError(f"PCD: field {name!r} must be one 4-byte packed value, got SIZE {size} "
                                   f"COUNT {count}")
        raw = np.asarray(columns[name])
        if ascii_rgb:
            # ASCII files print the packed value: an integer for U/I, the float whose bits hold it for F.
            packed = raw.astype(np.float32).view(np.uint32) if code == "f4" else raw.astype(np.int64).astype(np.uint32)
        else:
            packed = np.ascontiguousarray(raw).view(np.uint32)
        colors = np.column_stack([(packed >> s) & 0xFF for s in (16, 8, 0)]).astype(np.uint8).reshape(-1, 3)
    return PointCloud(points, normals, colors)
