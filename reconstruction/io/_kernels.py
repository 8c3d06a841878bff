"""The readers' compiled loops (numba), in a module of their own: importing numba costs about
half a second, so `reconstruction.io` imports this module only when a file's body is decoded.
A file refused for its header (the common bad-file case) is answered without numba.
"""
import numpy as np
from numba import njit

__all__ = ["scan_lines", "walk_rows", "lzf_decompress"]


@njit(cache=True, nogil=True)
def scan_lines(src, out, nlines, separators, comments):
    starts = np.empty(nlines, dtype=np.int64)
    ends = np.empty(nlines, dtype=np.int64)
    ntokens = np.zeros(nlines, dtype=np.int64)
    line = 0
    starts[0] = 0
    in_token = False
    in_comment = False
    for i in range(src.shape[0]):
        c = src[i]
        if c == 10:
            out[i] = 10
            ends[line] = i
            line += 1
            starts[line] = i + 1
            in_token = False
            in_comment = False
        elif in_comment:
            out[i] = 32
        elif c == 32 or c == 9 or c == 13 or c == 11 or c == 12 or (separators and (c == 44 or c == 59)):
            out[i] = 32
            in_token = False
        elif comments and c == 35:
            out[i] = 32
            in_token = False
            in_comment = True
        elif c < 32 or c > 126:
            return starts, ends, ntokens, i
        else:
            out[i] = c
            if not in_token:
                ntokens[line] += 1
                in_token = True
    ends[line] = src.shape[0]
    return starts, ends, ntokens, -1


@njit(cache=True, nogil=True)
def walk_rows(buf, start, count, kinds, sizes, csizes, csigned, isizes, big, offsets):
    """Walk `count` rows of variable size from byte `start`.

    Returns (status, row, pos): status 0 -> pos is the end offset; 1 -> row `row`, starting at
    `pos`, runs past the data; 2 -> that row has a negative list length. Fills `offsets[row, j]`
    with the offset of property j when `offsets` has rows.
    """
    n = buf.shape[0]
    record = offsets.shape[0] > 0
    pos = start
    for r in range(count):
        row_start = pos
        for j in range(kinds.shape[0]):
            if record:
                offsets[r, j] = pos
            if kinds[j] == 0:
                pos += sizes[j]
            else:
                cs = csizes[j]
                if pos + cs > n:
                    return 1, r, row_start
                v = np.int64(0)
                if big:
                    for b in range(cs):
                        v = v * 256 + np.int64(buf[pos + b])
                else:
                    for b in range(cs - 1, -1, -1):
                        v = v * 256 + np.int64(buf[pos + b])
                if csigned[j] and v >= (np.int64(1) << (8 * cs - 1)):
                    v -= np.int64(1) << (8 * cs)
                if v < 0:
                    return 2, r, row_start
                pos += cs + v * isizes[j]
            if pos > n:
                return 1, r, row_start
    return 0, count, pos


@njit(cache=True, nogil=True)
def lzf_decompress(src, out):
    """LZF decoder; returns bytes written, or -(i + 1) when the stream breaks at compressed byte i."""
    ip, op, n, m = 0, 0, src.shape[0], out.shape[0]
    while ip < n:
        start = ip
        ctrl = np.int64(src[ip])
        ip += 1
        if ctrl < 32:
            length = ctrl + 1
            if ip + length > n or op + length > m:
                return -(start + 1)
            out[op:op + length] = src[ip:ip + length]
            ip += length
            op += length
        else:
            length = ctrl >> 5
            ref = op - ((ctrl & 0x1F) << 8) - 1
            if length == 7:
                if ip >= n:
                    return -(start + 1)
                length += np.int64(src[ip])
                ip += 1
            if ip >= n:
                return -(start + 1)
            ref -= np.int64(src[ip])
            ip += 1
            length += 2
            if ref < 0 or op + length > m:
                return -(start + 1)
            for k in range(length):  # byte by byte: the source may overlap the output
                out[op + k] = out[ref + k]
            op += length
    return op
