"""XYZ-family text clouds (.xyz, .txt, .csv, .pts, .asc): a vectorised reader and a writer."""
from __future__ import annotations

from typing import Iterable

import numpy as np

from ..cloud import PointCloud
from ..errors import CloudFormatError
from ._common import colours_to_uint8, finite_rows, too_many_rows
from ._text import format_rows, parse_rows, scan_text

__all__ = ["read_xyz", "write_xyz", "count_point_lines", "COLUMN_NAMES", "COUNT_CHUNK"]

#: Column names understood in a header row or a leading ``#`` comment, mapped to their meaning.
COLUMN_NAMES = {
    "x": "x", "y": "y", "z": "z",
    "nx": "nx", "ny": "ny", "nz": "nz",
    "normal_x": "nx", "normal_y": "ny", "normal_z": "nz",
    "r": "red", "g": "green", "b": "blue", "red": "red", "green": "green", "blue": "blue",
    "i": "intensity", "intensity": "intensity",
}
_LAYOUTS = {3: "x y z", 4: "x y z intensity", 7: "x y z intensity red green blue"}
_MAX_COMMENT_LINES = 100
_BOM = b"\xef\xbb\xbf"
#: With a point limit, text is counted in pieces of this many bytes, so that refusing a file
#: costs the pieces up to the limit, not line tables and values for the whole file.
COUNT_CHUNK = 1 << 18


def read_xyz(data: bytes, *, what: str = "XYZ", max_points: int | None = None) -> tuple[PointCloud, dict]:
    """Read a whitespace-, comma- or semicolon-separated table of points.

    Layout of the columns, first rule that applies:

    1. A header row of names (``x,y,z,nx,ny,nz,red,green,blue``; also ``r g b``, ``normal_x``,
       ``intensity``; case-insensitive, quotes and CloudCompare's leading ``//`` allowed; unknown
       names are ignored columns), or a leading ``#`` comment made only of such names (what `write_xyz`
       writes, so its files read back unambiguously).
    2. By the number of columns (a file without names):
       3 ``x y z``; 4 ``x y z intensity``; 7 ``x y z intensity r g b`` (the usual Leica .pts
       layout); for 6 and 9 columns each triple after ``x y z`` is judged by its values, over
       every row:

       - normals when every row is a unit vector, ``| |n| - 1 | <= UNIT_TOLERANCE`` (1e-3:
         text rounding to four decimals passes, colours essentially never do). Zero vectors
         are not normals: a given normal replaces the estimated one, and a zero one carries no
         orientation (a file that marks "no normal" with 0 0 0 must name its columns);
       - else colours when every value is an integer in 0-255, or every value a float in [0, 1]
         (scaled by 255); all-zero rows are black;
       - else the file is refused (CloudFormatError naming a line that is no unit vector and
         one that is no colour), since guessing would silently turn colours into normals or
         the reverse: a header row or ``# x y z ...`` comment decides instead.

       6 columns: ``x y z nx ny nz`` or ``x y z r g b``. 9 columns: ``x y z nx ny nz r g b``, or
       ``x y z r g b nx ny nz`` when only columns 7-9 are unit vectors. A triple that is both
       (colours all (1, 0, 0), (0, 1, 0) or (0, 0, 1)) reads as normals; header names always win
       over this guess.

    Integer-valued colours are read as 0-255, others must lie in [0, 1]. Intensity is dropped.
    ``#`` starts a comment that runs to the end of the line; blank lines are skipped; a first data
    line holding a single integer is a PTS point count and must match the number of point lines.

    With `max_points` (None: no limit), a text of more lines than that is first counted in pieces
    of COUNT_CHUNK bytes, stopping as soon as the point lines pass the limit: a file over the
    limit is refused after reading ``max_points + 1`` point lines, never parsed whole.

    Raises
    ------
    CloudFormatError
        Naming the line: a non-numeric token, a row whose column count differs from the first,
        an unsupported column count, a non-finite value, a colour out of range, a PTS count that
        does not match, or binary data.
    PointLimitError
        If the text holds more than `max_points` point lines (``count`` is ``max_points + 1``).
    """
    if data.startswith(_BOM):  # a UTF-8 byte order mark; spaces keep offsets and lines
        data = b"   " + data[3:]
    # A header row or PTS count line aside, max_points + 2 lines with values are over the limit.
    if max_points is not None and data.count(b"\n") >= max_points + 1:
        pieces = (data[i:i + COUNT_CHUNK] for i in range(0, len(data), COUNT_CHUNK))
        counted = count_point_lines(pieces, stop=max_points + 2)
        if counted is not None and counted >= max_points + 2:
            raise too_many_rows(max_points, fmt=what)
    comment_layout = _comment_layout(data)
    text, table = scan_text(data, separators=True, comments=True, what=what)
    rows = np.flatnonzero(table.ntokens > 0)

    def line_of(row: int) -> int:
        return int(row) + 1

    names = None
    if rows.size:
        first = text[table.starts[rows[0]]:table.ends[rows[0]]].split()
        if not any(_is_number(t) for t in first):
            names = _header_names(first, line_of(rows[0]), what)
            rows = rows[1:]
        elif len(first) == 1 and first[0].isdigit():
            declared = int(first[0])
            head, rows = rows[0], rows[1:]
            if rows.size != declared:
                raise CloudFormatError(f"{what}: line {line_of(head)}: the PTS point count says {declared} but "
                                       f"{rows.size} point lines follow")
    if max_points is not None and rows.size > max_points:
        raise too_many_rows(max_points, fmt=what)
    if rows.size == 0:
        return PointCloud(np.empty((0, 3))), {"layout": " ".join(names or comment_layout or ["x", "y", "z"])}
    k = int(table.ntokens[rows[0]])
    bad = np.flatnonzero(table.ntokens[rows] != k)
    if bad.size:
        row = rows[bad[0]]
        raise CloudFormatError(f"{what}: line {line_of(row)} has {int(table.ntokens[row])} values, expected {k} "
                               f"like line {line_of(rows[0])}")
    if names is not None and len(names) != k:
        raise CloudFormatError(f"{what}: the header row names {len(names)} columns but line {line_of(rows[0])} "
                               f"has {k} values")
    values = parse_rows(text, table, rows, what=what).reshape(-1, k)

    def where(i: int) -> str:
        return f"line {line_of(rows[i])}"

    if names is None and comment_layout is not None and len(comment_layout) == k:
        names = comment_layout
    if names is None:
        names = _layout_by_count(values, k, what, rows + 1)
    column = {n: j for j, n in enumerate(names) if n in COLUMN_NAMES.values()}
    points = finite_rows(values[:, [column["x"], column["y"], column["z"]]], what="position", where=where,
                         fmt=what)
    normals = colors = None
    if "nx" in column:
        normals = finite_rows(values[:, [column["nx"], column["ny"], column["nz"]]], what="normal",
                              where=where, fmt=what)
    if "red" in column:
        raw = values[:, [column["red"], column["green"], column["blue"]]]
        colors = colours_to_uint8(raw, integral=bool(np.all(raw == np.rint(raw))), fmt=what, where=where)
    return PointCloud(points, normals, colors), {"layout": " ".join(names)}


def count_point_lines(pieces: Iterable[bytes], *, stop: int) -> int | None:
    """Count the lines holding a value (not blank, not only a ``#`` comment) of the text made of
    `pieces` (consecutive byte strings of any size; a UTF-8 byte order mark at the start is
    allowed), stopping once the count reaches `stop`: later pieces are not consumed.

    Only one piece's line tables exist at a time. Returns the count (at least `stop` when it
    stopped), or None when the text holds binary data (the full reader says where).
    """
    rows, tail, first = 0, [], True
    for piece in pieces:
        if first and piece.startswith(_BOM):
            piece = b"   " + piece[3:]
        first = False
        cut = piece.rfind(b"\n")
        if cut < 0:  # no line ends in this piece: keep it for the line it belongs to
            tail.append(piece)
            continue
        n = _lines_with_values(b"".join([*tail, piece[:cut + 1]]))
        tail = [piece[cut + 1:]]
        if n is None:
            return None
        rows += n
        if rows >= stop:
            return rows
    n = _lines_with_values(b"".join(tail))
    return None if n is None else rows + n


def _lines_with_values(block: bytes) -> int | None:
    if not block:
        return 0
    try:
        _, table = scan_text(block, separators=True, comments=True)
    except CloudFormatError:
        return None
    return int(np.count_nonzero(table.ntokens))


def _is_number(token: bytes) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


def _header_names(tokens: list[bytes], line: int, what: str) -> list[str]:
    names = [t.decode("ascii").strip("\"'").lower().lstrip("/") for t in tokens]
    names = [COLUMN_NAMES.get(n, "?" + n) for n in names]
    _check_names(names, f"{what}: line {line}: header row")
    return names


def _check_names(names: list[str], where: str) -> None:
    groups = (("x", "y", "z"), ("nx", "ny", "nz"), ("red", "green", "blue"))
    for group in groups:
        present = [n for n in group if n in names]
        if group[0] == "x" and len(present) < 3:
            raise CloudFormatError(f"{where} names no {'/'.join(n for n in group if n not in names)} column")
        if present and len(present) < 3:
            raise CloudFormatError(f"{where} names {', '.join(present)} but not "
                                   f"{', '.join(n for n in group if n not in present)}")
    twice = sorted({n for n in names if names.count(n) > 1 and not n.startswith("?")})
    if twice:
        raise CloudFormatError(f"{where} names {', '.join(twice)} more than once")


def _comment_layout(data: bytes) -> list[str] | None:
    """Column names from a leading '# x y z ...' comment made only of known names, else None."""
    layout, pos = None, 0
    for _ in range(_MAX_COMMENT_LINES):
        end = data.find(b"\n", pos)
        line = data[pos:] if end < 0 else data[pos:end]
        stripped = line.strip()
        if stripped and not stripped.startswith(b"#"):
            break
        tokens = stripped[1:].replace(b",", b" ").split()
        try:
            names = [COLUMN_NAMES[t.decode("ascii").lower()] for t in tokens]
        except (KeyError, UnicodeDecodeError):
            names = None
        if names and {"x", "y", "z"} <= set(names):
            try:
                _check_names(names, "comment")
                layout = names
            except CloudFormatError:
                pass
        if end < 0:
            break
        pos = end + 1
    return layout


#: Three columns without a header are normals when every row's length is within this of 1
#: (text files round: six decimals leave |n| - 1 ~ 1e-6; some writers keep four).
UNIT_TOLERANCE = 1e-3


def _looks_like_normals(v: np.ndarray) -> bool:
    with np.errstate(invalid="ignore", over="ignore"):
        return bool(v.shape[0] and np.all(np.abs(np.sqrt(np.einsum("ij,ij->i", v, v)) - 1.0) <= UNIT_TOLERANCE))


def _looks_like_colours(v: np.ndarray) -> bool:
    """0-255 integers, or 0-1 floats, and not unit vectors (those read as normals)."""
    if v.shape[0] == 0 or _looks_like_normals(v):
        return False
    integral = np.all((v == np.rint(v)) & (v >= 0) & (v <= 255))
    unit_range = np.all((v >= 0) & (v <= 1))
    return bool(integral or unit_range)


def _layout_by_count(values: np.ndarray, k: int, what: str, rows: np.ndarray) -> list[str]:
    """Column names of a headerless text cloud of `k` columns (the rule of `read_xyz`, point 2).
    `rows` gives the file line of each row of `values` (for the messages)."""
    if k in _LAYOUTS:
        return _LAYOUTS[k].split()
    hint = "; add a header row (e.g. 'x y z nx ny nz') to name the columns"
    if k == 6:
        if _looks_like_normals(values[:, 3:6]):
            return "x y z nx ny nz".split()
        if _looks_like_colours(values[:, 3:6]):
            return "x y z red green blue".split()
        raise CloudFormatError(f"{what}: columns 4-6 are neither unit normals (|n| = 1) nor colours (0-255 "
                               f"integers or 0-1 floats): {_why_neither(values[:, 3:6], rows)}{hint}")
    if k == 9:
        first, second = values[:, 3:6], values[:, 6:9]
        # Normals first also when both triples are unit vectors (colours such as (1, 0, 0)).
        if _looks_like_normals(first) and (_looks_like_normals(second) or _looks_like_colours(second)):
            return "x y z nx ny nz red green blue".split()
        if _looks_like_colours(first) and _looks_like_normals(second):
            return "x y z red green blue nx ny nz".split()
        why = "; ".join(f"columns {c}: {_why_neither(v, rows)}" for c, v in (("4-6", first), ("7-9", second))
                        if not (_looks_like_normals(v) or _looks_like_colours(v)))
        raise CloudFormatError(f"{what}: columns 4-9 are not one triple of unit normals and one of colours "
                               f"(0-255 integers or 0-1 floats){': ' + why if why else ''}{hint}")
    raise CloudFormatError(f"{what}: line {int(rows[0])} has {k} columns; without a header row, text clouds need "
                           f"3, 4, 6, 7 or 9 (x y z [intensity] [nx ny nz] [r g b])")


def _why_neither(v: np.ndarray, rows: np.ndarray) -> str:
    """Why a triple is neither normals nor colours: a row that is no unit vector, and one that is
    no colour (a value outside 0-255 when all are integers, else outside [0, 1])."""
    with np.errstate(invalid="ignore", over="ignore"):
        length = np.sqrt(np.einsum("ij,ij->i", v, v))
    i = int(np.flatnonzero(~(np.abs(length - 1.0) <= UNIT_TOLERANCE))[0])
    integral = bool(np.all(v == np.rint(v)))
    off = ~((v >= 0) & (v <= (255 if integral else 1))).all(axis=1)
    j = int(np.flatnonzero(off)[0])
    rule = "outside 0-255" if integral else "not integers and outside [0, 1]"
    return (f"line {int(rows[i])} {_shown(v[i])} has length {length[i]:.6g}, not 1, and line {int(rows[j])} "
            f"{_shown(v[j])} is {rule}")


def _shown(row: np.ndarray) -> str:
    return "(" + ", ".join(f"{x:.6g}" for x in row.tolist()) + ")"


def write_xyz(cloud: PointCloud, *, header: bool = True) -> bytes:
    """Encode a cloud as text: ``x y z [nx ny nz] [red green blue]`` per line, ``%.17g`` floats.

    Parameters
    ----------
    cloud : PointCloud
    header : bool, default True
        Start with a ``# x y z ...`` comment naming the columns, so `read_xyz` reads every cloud
        back exactly (without it, a colours-only cloud whose colours are all (1, 0, 0), (0, 1, 0)
        or (0, 0, 1) would read as normals). Open3D and numpy.loadtxt skip the comment; trimesh's
        XYZ loader does not, so pass False for it.
    """
    names = ["x", "y", "z"]
    parts = [cloud.points]
    if cloud.normals is not None:
        names += ["nx", "ny", "nz"]
        parts.append(cloud.normals)
    if cloud.colors is not None:
        names += ["red", "green", "blue"]
        parts.append(cloud.colors.astype(np.float64))
    formats = ["%.17g"] * (len(names) - (3 if cloud.colors is not None else 0))
    formats += ["%d"] * (3 if cloud.colors is not None else 0)
    head = ("# " + " ".join(names) + "\n").encode("ascii") if header else b""
    return head + format_rows(np.hstack(parts), formats)
