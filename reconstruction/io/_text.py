"""Vectorised line tables, number parsing and row formatting for text bodies (XYZ, ASCII PLY and PCD)."""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ..errors import CloudFormatError

_CHUNK_ROWS = 65536


class LineTable(NamedTuple):
    """Where each line of a text body starts and ends and how many tokens it holds.

    Attributes
    ----------
    starts, ends : (L,) int64
        Byte offset of the first character of each line and of its newline (or the end of the data).
    ntokens : (L,) int64
        Number of tokens on each line; 0 for a blank line.
    """

    starts: np.ndarray
    ends: np.ndarray
    ntokens: np.ndarray


def scan_text(data: bytes, *, separators: bool = False, comments: bool = False, line_offset: int = 0,
              what: str = "text") -> tuple[bytes, LineTable]:
    """Normalise a text body and count the tokens of each line, in one compiled pass.

    Parameters
    ----------
    data : bytes
        The text.
    separators : bool, default False
        Also treat ``,`` and ``;`` as separators (XYZ/CSV); tabs, CR, VT and FF always are.
    comments : bool, default False
        ``#`` starts a comment that runs to the end of its line (any bytes allowed inside).
    line_offset : int, default 0
        Number of file lines before `data`, so messages give file line numbers.
    what : str
        Name of the format, used in error messages.

    Returns
    -------
    text : bytes
        `data` with every separator and comment byte replaced by a space (newlines kept, so
        byte offsets and line numbers are those of `data`).
    table : LineTable

    Raises
    ------
    CloudFormatError
        If a control character or a non-ASCII byte occurs outside a comment (binary data where
        text was expected); the message gives the line and the byte offset.
    """
    src = np.frombuffer(data, dtype=np.uint8)
    out = np.empty_like(src)
    nlines = int(np.count_nonzero(src == 10)) + 1
    from ._kernels import scan_lines

    starts, ends, ntokens, bad = scan_lines(src, out, nlines, separators, comments)
    if bad >= 0:
        line = data.count(b"\n", 0, bad) + 1 + line_offset
        raise CloudFormatError(f"{what}: line {line}: unexpected byte 0x{src[bad]:02x} at byte offset {bad} "
                               f"of the text (binary data where text was expected)")
    return out.tobytes(), LineTable(starts, ends, ntokens)


def parse_rows(data: bytes, table: LineTable, rows: np.ndarray, *, line_offset: int = 0,
               what: str = "text") -> np.ndarray:
    """Parse every token of the lines `rows` (consecutive non-blank lines) as float64, in order.

    Returns
    -------
    values : (T,) float64
        T = table.ntokens[rows].sum(). NaN and inf are parsed as such; callers check finiteness.

    Raises
    ------
    CloudFormatError
        Naming the file line and the token that is not a number.
    """
    rows = np.asarray(rows, dtype=np.int64)
    expected = int(table.ntokens[rows].sum()) if rows.size else 0
    if expected == 0:
        return np.empty(0, dtype=np.float64)
    values = _parse(data, int(table.starts[rows[0]]), int(table.ends[rows[-1]]), expected)
    if values is not None:
        return values
    # Bisection over rows: a failing segment holds the bad token, so the total work is about one more parse.
    lo, hi = 0, rows.size
    while hi - lo > 1:
        mid = (lo + hi) // 2
        seg = rows[lo:mid]
        ok = _parse(data, int(table.starts[seg[0]]), int(table.ends[seg[-1]]), int(table.ntokens[seg].sum()))
        if ok is None:
            hi = mid
        else:
            lo = mid
    row = int(rows[lo])
    line = data[table.starts[row]:table.ends[row]]
    token = next((t for t in line.split() if _parse(t, 0, len(t), 1) is None), line.strip())
    shown = token.decode("ascii", "replace")
    if len(shown) > 40:
        shown = shown[:40] + "..."
    raise CloudFormatError(f"{what}: line {row + 1 + line_offset}: {shown!r} is not a number")


def _parse(data: bytes, start: int, end: int, expected: int) -> np.ndarray | None:
    # np.fromstring returns [-1.] for blank input; comparing the count with the tokens counted by
    # _scan keeps that and any other quirk of it from passing silently.
    try:
        v = np.fromstring(data[start:end], dtype=np.float64, sep=" ")
    except ValueError:
        return None
    return v if v.size == expected else None


def format_rows(values: np.ndarray, formats: list[str]) -> bytes:
    """Format the rows of `values` (N, k) float64 with one printf format per column, space-separated.

    The work is one C-level ``%`` per chunk of rows, not a Python loop over points. ``%.17g`` of a
    float64 parses back to the same bits; ``%d`` of an integral float prints the integer.
    """
    values = np.asarray(values, dtype=np.float64)
    row = " ".join(formats) + "\n"
    parts = [(row * chunk.shape[0]) % tuple(chunk.ravel().tolist())
             for chunk in (values[i:i + _CHUNK_ROWS] for i in range(0, values.shape[0], _CHUNK_ROWS))]
    return "".join(parts).encode("ascii")
