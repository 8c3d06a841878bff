"""PLY point clouds: a vectorised reader (ASCII, binary little and big endian) and a writer."""
from __future__ import annotations

import re
from typing import NamedTuple

import numpy as np

from ..cloud import PointCloud
from ..errors import CloudFormatError
from ._common import Where, check_max_points, colours_to_uint8, finite_rows
from ._text import format_rows, parse_rows, scan_text

__all__ = ["read_ply", "write_ply", "ply_declared_points", "PLY_TYPES"]

#: PLY scalar type names (both spellings of the 1.0 format) and their numpy codes, without byte order.
PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}
_FORMATS = {"ascii": None, "binary_little_endian": "<", "binary_big_endian": ">"}
_MAX_HEADER = 1 << 20
_END_HEADER = re.compile(rb"^end_header[ \t]*\r?(?:\n|\Z)", re.M)
_NORMALS = (("nx", "ny", "nz"), ("normal_x", "normal_y", "normal_z"))
_COLOURS = (("red", "green", "blue"), ("r", "g", "b"), ("diffuse_red", "diffuse_green", "diffuse_blue"))


class _Property(NamedTuple):
    name: str
    code: str | None        # numpy code of a scalar property, None for a list
    count_code: str | None  # list length type
    item_code: str | None   # list item type
    line: int


class _Element(NamedTuple):
    name: str
    count: int
    properties: list
    line: int

    @property
    def fixed(self) -> bool:
        return all(p.code is not None for p in self.properties)


class _Header(NamedTuple):
    encoding: str
    elements: list
    body_offset: int
    body_line: int  # number of file lines before the body


def read_ply(data: bytes, *, max_points: int | None = None) -> tuple[PointCloud, dict]:
    """Read the vertex element of a PLY file into a PointCloud.

    Parameters
    ----------
    data : bytes
        The whole file.
    max_points : int or None, default None
        Most vertices accepted, checked against the header's ``element vertex N`` before the
        body is read (ASCII or binary); None: no limit.

    Returns
    -------
    cloud : PointCloud
        points from x, y, z (any numeric type, as float64); normals from nx, ny, nz (or
        normal_x, ...) when all three are present; colours from red, green, blue (or r, g, b, or
        diffuse_red, ...): integer types must hold 0-255 (16-bit types 0-65535, scaled by 1/257),
        floating types [0, 1]. Alpha and any other vertex property are ignored, as are the other
        elements (faces, edges, ...), which are still walked so that a vertex element after them
        is found and the byte accounting is exact.
    info : dict
        ``{"encoding": ..., "elements": {name: count}}``.

    Raises
    ------
    CloudFormatError
        For a malformed header (with its line number), a body shorter or longer than the header
        declares (with the byte offset or line), a non-numeric token, or a non-finite coordinate.
        A declared count larger than the body can hold is refused before anything is allocated.
    PointLimitError
        If the header declares more than `max_points` vertices.
    """
    header = _parse_header(data)
    vertex = next(e for e in header.elements if e.name == "vertex")
    check_max_points(vertex.count, max_points, fmt="PLY")
    if header.encoding == "ascii":
        columns, where = _read_ascii(data, header)
    else:
        columns, where = _read_binary(data, header)
    cloud = _vertex_cloud(columns, vertex, where)
    return cloud, {"encoding": header.encoding, "elements": {e.name: e.count for e in header.elements}}


def ply_declared_points(data: bytes) -> int:
    """The vertex count the PLY header declares (``element vertex N``), from the header alone:
    `data` may be any prefix of the file that holds the whole header.

    Raises
    ------
    CloudFormatError
        For a malformed header, or one without an 'end_header' line in `data`.
    """
    return next(e.count for e in _parse_header(data).elements if e.name == "vertex")


def _parse_header(data: bytes) -> _Header:
    if not (data.startswith(b"ply") and data[3:4] in (b"\n", b"\r", b" ")):
        raise CloudFormatError("PLY: line 1: expected the magic word 'ply'")
    found = _END_HEADER.search(data, 0, _MAX_HEADER)
    if found is None:
        where = "in the first 1 MiB" if len(data) > _MAX_HEADER else "before the end of the data"
        raise CloudFormatError(f"PLY: the header has no 'end_header' line {where}")
    raw = data[:found.start()]
    try:
        text = raw.decode("ascii")
    except UnicodeDecodeError as exc:
        line = raw[:exc.start].count(b"\n") + 1
        raise CloudFormatError(f"PLY: line {line}: the header is not ASCII text") from None
    encoding = None
    elements: list[_Element] = []
    for number, raw_line in enumerate(text.split("\n"), start=1):
        tokens = raw_line.split()
        if number == 1:
            if tokens != ["ply"]:
                raise CloudFormatError("PLY: line 1: expected the magic word 'ply' alone on the line")
            continue
        if not tokens or tokens[0] in ("comment", "obj_info"):
            continue
        key = tokens[0]
        if key == "format":
            if encoding is not None:
                raise CloudFormatError(f"PLY: line {number}: a second 'format' line")
            if len(tokens) != 3 or tokens[1] not in _FORMATS:
                raise CloudFormatError(f"PLY: line {number}: expected 'format <{'|'.join(_FORMATS)}> 1.0', "
                                       f"got {raw_line.strip()!r}")
            if tokens[2] not in ("1.0", "1"):
                raise CloudFormatError(f"PLY: line {number}: unsupported PLY version {tokens[2]!r} (1.0 is known)")
            encoding = tokens[1]
        elif key == "element":
            if len(tokens) != 3 or not tokens[2].isdigit():
                raise CloudFormatError(f"PLY: line {number}: expected 'element <name> <count>' with a "
                                       f"non-negative integer count, got {raw_line.strip()!r}")
            if any(e.name == tokens[1] for e in elements):
                raise CloudFormatError(f"PLY: line {number}: element {tokens[1]!r} is declared twice")
            elements.append(_Element(tokens[1], int(tokens[2]), [], number))
        elif key == "property":
            if not elements:
                raise CloudFormatError(f"PLY: line {number}: 'property' before any 'element'")
            elements[-1].properties.append(_parse_property(tokens, number, elements[-1]))
        else:
            raise CloudFormatError(f"PLY: line {number}: unknown header keyword {key!r}")
    if encoding is None:
        raise CloudFormatError("PLY: the header has no 'format' line")
    vertex = next((e for e in elements if e.name == "vertex"), None)
    if vertex is None:
        raise CloudFormatError("PLY: the header declares no 'vertex' element")
    names = {p.name: p for p in vertex.properties}
    for axis in "xyz":
        if axis not in names:
            raise CloudFormatError(f"PLY: line {vertex.line}: the vertex element has no {axis!r} property")
        if names[axis].code is None:
            raise CloudFormatError(f"PLY: line {names[axis].line}: vertex property {axis!r} is a list, "
                                   f"expected a scalar")
    return _Header(encoding, elements, found.end(), text.count("\n") + 1)


def _parse_property(tokens: list[str], number: int, element: _Element) -> _Property:
    def code(name: str) -> str:
        if name not in PLY_TYPES:
            raise CloudFormatError(f"PLY: line {number}: unknown property type {name!r}; PLY types are "
                                   f"{', '.join(PLY_TYPES)}")
        return PLY_TYPES[name]

    if len(tokens) >= 2 and tokens[1] == "list":
        if len(tokens) != 5:
            raise CloudFormatError(f"PLY: line {number}: expected 'property list <count type> <item type> "
                                   f"<name>', got {' '.join(tokens)!r}")
        count_code, item_code, name = code(tokens[2]), code(tokens[3]), tokens[4]
        if count_code[0] == "f":
            raise CloudFormatError(f"PLY: line {number}: a list length type must be an integer type, "
                                   f"got {tokens[2]!r}")
        prop = _Property(name, None, count_code, item_code, number)
    else:
        if len(tokens) != 3:
            raise CloudFormatError(f"PLY: line {number}: expected 'property <type> <name>', "
                                   f"got {' '.join(tokens)!r}")
        prop = _Property(tokens[2], code(tokens[1]), None, None, number)
    if any(p.name == prop.name for p in element.properties):
        raise CloudFormatError(f"PLY: line {number}: property {prop.name!r} is declared twice in "
                               f"element {element.name!r}")
    return prop


# --------------------------------------------------------------------------------------------- binary

def _read_binary(data: bytes, header: _Header):
    order = _FORMATS[header.encoding]
    start = header.body_offset
    body_size = len(data) - start
    _check_declared_size(header, body_size)
    buf = np.frombuffer(data, dtype=np.uint8)
    pos = start
    columns, where = None, None
    for element in header.elements:
        is_vertex = element.name == "vertex"
        if element.fixed:
            dtype = np.dtype([(p.name, order + p.code) for p in element.properties])
            need = element.count * dtype.itemsize
            if pos + need > len(data):
                row = (len(data) - pos) // dtype.itemsize
                raise _truncated(element, row, pos + row * dtype.itemsize - start, need, len(data) - pos)
            if is_vertex:
                table = np.frombuffer(data, dtype=dtype, count=element.count, offset=pos)
                columns = {p.name: table[p.name] for p in element.properties}
                base, size = pos - start, dtype.itemsize
                where = lambda i, base=base, size=size: f"vertex {i} (body byte offset {base + i * size})"  # noqa: E731
            pos += need
        else:
            end, offsets = _walk_binary(buf, pos, element, order, record=is_vertex, body_start=start)
            if is_vertex:
                columns = {}
                for j, p in enumerate(element.properties):
                    if p.code is None:
                        continue
                    size = np.dtype(p.code).itemsize
                    raw = buf[offsets[:, j, None] + np.arange(size)]
                    columns[p.name] = np.ascontiguousarray(raw).view(order + p.code).reshape(-1)
                rel = offsets[:, 0] - start
                where = lambda i, rel=rel: f"vertex {i} (body byte offset {int(rel[i])})"  # noqa: E731
            pos = end
    if pos != len(data):
        raise CloudFormatError(
            f"PLY: {len(data) - pos} unexpected bytes after the last element, at body byte offset "
            f"{pos - start} (the header declares {_declared(header)}; the declared counts are smaller than "
            f"the data)")
    return columns, where


def _walk_binary(buf, pos, element, order, *, record, body_start):
    """Find the end of an element with list properties (and, if `record`, each property's offset)."""
    props = element.properties
    kinds = np.array([0 if p.code else 1 for p in props], dtype=np.int64)
    sizes = np.array([np.dtype(p.code).itemsize if p.code else 0 for p in props], dtype=np.int64)
    csizes = np.array([np.dtype(p.count_code).itemsize if p.count_code else 0 for p in props], dtype=np.int64)
    csigned = np.array([bool(p.count_code) and p.count_code[0] == "i" for p in props], dtype=np.bool_)
    isizes = np.array([np.dtype(p.item_code).itemsize if p.item_code else 0 for p in props], dtype=np.int64)
    n = element.count
    if not record:
        end = _uniform_list_end(buf, pos, element, order)
        if end is not None:
            return end, None
    offsets = np.empty((n if record else 0, len(props)), dtype=np.int64)
    from ._kernels import walk_rows

    status, row, at = walk_rows(buf, pos, n, kinds, sizes, csizes, csigned, isizes, order == ">", offsets)
    if status == 1:
        raise _truncated(element, int(row), int(at) - body_start, None, buf.size - pos)
    if status == 2:
        raise CloudFormatError(f"PLY: element {element.name!r} row {int(row)} (body byte offset "
                               f"{int(at) - body_start}) has a negative list length")
    return int(at), offsets


def _uniform_list_end(buf, pos, element, order):
    """End offset when an element is scalars then one list and every row has the same list length.

    This is the triangle-mesh case ('property list uchar int vertex_indices'); one strided read
    checks every row's length, so no per-row walk is needed.
    """
    props = element.properties
    if sum(p.code is None for p in props) != 1 or props[-1].code is not None or element.count == 0:
        return None
    head = sum(np.dtype(p.code).itemsize for p in props[:-1])
    count_dtype = np.dtype(order + props[-1].count_code)
    if pos + head + count_dtype.itemsize > buf.size:
        return None
    first = int(np.frombuffer(buf, dtype=count_dtype, count=1, offset=pos + head)[0])
    if first < 0:
        return None
    row = head + count_dtype.itemsize + first * np.dtype(props[-1].item_code).itemsize
    if pos + element.count * row > buf.size:
        return None
    counts = np.ndarray((element.count,), dtype=count_dtype, buffer=buf, offset=pos + head, strides=(row,))
    return pos + element.count * row if (counts == first).all() else None


def _check_declared_size(header: _Header, body_size: int) -> None:
    """Refuse binary counts the body cannot hold before any array of that size exists."""
    minimum = {e.name: sum(np.dtype(p.code or p.count_code).itemsize for p in e.properties)
               for e in header.elements}
    need = sum(e.count * minimum[e.name] for e in header.elements)
    if need <= body_size:
        return
    if all(e.fixed for e in header.elements):
        pos = 0
        for element in header.elements:
            size = minimum[element.name]
            if pos + element.count * size > body_size:
                row = (body_size - pos) // size
                raise _truncated(element, row, pos + row * size, element.count * size, body_size - pos)
            pos += element.count * size
    raise CloudFormatError(f"PLY: binary body is too short: the header declares {_declared(header)}, which needs "
                           f"at least {need} bytes, but the body has {body_size} (truncated file or a declared "
                           f"count that is too large)")


def _truncated(element, row, offset, need, have):
    needs = f"needs {need} bytes" if need is not None else "runs past the end"
    return CloudFormatError(
        f"PLY: binary body is too short: element {element.name!r} ({element.count} rows) {needs} but "
        f"{have} remain; row {row} is incomplete at body byte offset {offset} (truncated file or a "
        f"declared count that is too large)")


def _declared(header: _Header) -> str:
    return ", ".join(f"{e.count} {e.name}" for e in header.elements)


# ---------------------------------------------------------------------------------------------- ascii

def _read_ascii(data: bytes, header: _Header):
    body = data[header.body_offset:]  # nothing below is sized by a declared count, only by the data
    skip = header.body_line
    body, table = scan_text(body, line_offset=skip, what="PLY")
    rows = np.flatnonzero(table.ntokens > 0)
    cursor = 0
    columns, where = None, None
    for element in header.elements:
        if cursor + element.count > rows.size:
            last = f"line {int(rows[-1]) + 1 + skip}" if rows.size else "the header"
            raise CloudFormatError(
                f"PLY: element {element.name!r} declares {element.count} rows but only {rows.size - cursor} "
                f"remain: the body ends at {last} (truncated file or a declared count that is too large)")
        mine = rows[cursor:cursor + element.count]
        cursor += element.count
        is_vertex = element.name == "vertex"
        if element.fixed:
            k = len(element.properties)
            bad = np.flatnonzero(table.ntokens[mine] != k)
            if bad.size:
                i = int(bad[0])
                raise CloudFormatError(f"PLY: line {int(mine[i]) + 1 + skip}: {element.name} row {i} has "
                                       f"{int(table.ntokens[mine[i]])} values, expected {k}")
            if is_vertex:
                values = parse_rows(body, table, mine, line_offset=skip, what="PLY").reshape(-1, k)
                columns = {p.name: _as_declared(values[:, j], p.code) for j, p in enumerate(element.properties)}
        else:
            index, values = _ascii_list_walk(body, table, mine, element, skip)
            if is_vertex:
                columns = {p.name: _as_declared(values[index[j]], p.code) for j, p in enumerate(element.properties)
                           if p.code is not None}
        if is_vertex:
            where = lambda i, mine=mine: f"line {int(mine[i]) + 1 + skip} (vertex {i})"  # noqa: E731
    if cursor < rows.size:
        raise CloudFormatError(
            f"PLY: line {int(rows[cursor]) + 1 + skip}: data after the last element (the header declares "
            f"{_declared(header)}; the declared counts are smaller than the data)")
    return columns, where


def _as_declared(values: np.ndarray, code: str) -> np.ndarray:
    """ASCII values of a 'float' property hold what a float32 holds, as every binary reader sees them."""
    return values.astype(np.float32) if code == "f4" else values


def _ascii_list_walk(body, table, rows, element, skip):
    """Token index of every property in every row of an ASCII element with list properties.

    Rows are lines, so all rows advance together: the loop is over properties, not rows.
    """
    values = parse_rows(body, table, rows, line_offset=skip, what="PLY")
    ntok = table.ntokens[rows]
    first = (np.cumsum(ntok) - ntok).astype(np.int64)
    end = first + ntok
    pos = first.copy()
    index = []
    for p in element.properties:
        short = np.flatnonzero(pos >= end)
        if short.size:
            i = int(short[0])
            raise CloudFormatError(f"PLY: line {int(rows[i]) + 1 + skip}: {element.name} row {i} has "
                                   f"{int(ntok[i])} values, too few for its properties")
        index.append(pos.copy())
        if p.code is not None:
            pos += 1
        else:
            length = values[pos]
            bad = np.flatnonzero((length < 0) | (length != np.floor(length)))
            if bad.size:
                i = int(bad[0])
                raise CloudFormatError(f"PLY: line {int(rows[i]) + 1 + skip}: {element.name} row {i}: list "
                                       f"length {float(length[i])!r} is not a non-negative integer")
            pos += 1 + length.astype(np.int64)
    bad = np.flatnonzero(pos != end)
    if bad.size:
        i = int(bad[0])
        raise CloudFormatError(f"PLY: line {int(rows[i]) + 1 + skip}: {element.name} row {i} has {int(ntok[i])} "
                               f"values but its properties and list lengths account for {int(pos[i] - first[i])}")
    return index, values


# --------------------------------------------------------------------------------------------- vertex

def _vertex_cloud(columns: dict, vertex: _Element, where: Where) -> PointCloud:
    codes = {p.name: p.code for p in vertex.properties}
    points = finite_rows(np.column_stack([columns[a] for a in "xyz"]), what="vertex position", where=where,
                         fmt="PLY")
    normals = colors = None
    names = _triple(codes, _NORMALS, "normal")
    if names:
        normals = finite_rows(np.column_stack([columns[a] for a in names]).reshape(-1, 3),
                              what="vertex normal", where=where, fmt="PLY")
    names = _triple(codes, _COLOURS, "colour")
    if names:
        raw = np.column_stack([columns[a] for a in names]).reshape(-1, 3)
        kinds = {codes[a][0] for a in names}
        if len(kinds) != 1 and "f" in kinds:
            raise CloudFormatError(f"PLY: colour properties {names} mix integer and floating types")
        colors = colours_to_uint8(raw, integral="f" not in kinds, fmt="PLY", where=where,
                                  sixteen_bit=any(codes[a][1] == "2" for a in names))
    return PointCloud(points, normals, colors)


def _triple(codes: dict, spellings, what: str):
    for names in spellings:
        present = [n for n in names if n in codes]
        if len(present) == 3:
            if any(codes[n] is None for n in names):
                raise CloudFormatError(f"PLY: vertex {what} properties {names} must be scalars, not lists")
            return names
        if present:
            missing = [n for n in names if n not in codes]
            raise CloudFormatError(f"PLY: the vertex element has {', '.join(present)} but not "
                                   f"{', '.join(missing)}")
    return None


# --------------------------------------------------------------------------------------------- writer

def write_ply(cloud: PointCloud, *, binary: bool = True) -> bytes:
    """Encode a cloud as PLY: x, y, z (and nx, ny, nz) as double, red, green, blue as uchar.

    Parameters
    ----------
    cloud : PointCloud
    binary : bool, default True
        binary_little_endian (exact, compact) or ascii (``%.17g``, also exact).
    """
    fields = [("x", "<f8"), ("y", "<f8"), ("z", "<f8")]
    if cloud.normals is not None:
        fields += [("nx", "<f8"), ("ny", "<f8"), ("nz", "<f8")]
    if cloud.colors is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    lines = ["ply", f"format {'binary_little_endian' if binary else 'ascii'} 1.0",
             "comment written by recon (reconstruction.io)", f"element vertex {len(cloud)}"]
    lines += [f"property {'double' if code == '<f8' else 'uchar'} {name}" for name, code in fields]
    head = ("\n".join(lines) + "\nend_header\n").encode("ascii")
    blocks = [cloud.points] + [a for a in (cloud.normals, cloud.colors) if a is not None]
    if binary:
        table = np.empty(len(cloud), dtype=np.dtype(fields))
        names = iter(table.dtype.names)
        for block in blocks:
            for j in range(3):  # a loop over columns, not points
                table[next(names)] = block[:, j]
        return head + table.tobytes()
    values = np.hstack([b.astype(np.float64) for b in blocks])
    formats = ["%.17g" if code == "<f8" else "%d" for _, code in fields]
    return head + format_rows(values, formats)
