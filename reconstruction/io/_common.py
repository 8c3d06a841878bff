"""Helpers shared by the cloud readers: finiteness checks with a location, colour conversion, the
point-count limit (`max_points`)."""
from __future__ import annotations

from typing import Callable

import numpy as np

from ..errors import CloudFormatError, PointLimitError

Where = Callable[[int], str]


def check_max_points(count: int, max_points: int | None, *, fmt: str, what: str = "the header") -> None:
    """Raise PointLimitError if the declared point `count` is over `max_points` (None: no limit).

    Called with the count a header declares, before any point data is decoded."""
    if max_points is not None and count > max_points:
        raise PointLimitError(f"{fmt}: {what} declares {count} points, over the limit {max_points} "
                              f"(max_points)", count, max_points)


def too_many_rows(max_points: int, *, fmt: str) -> PointLimitError:
    """The PointLimitError of a text cloud whose point lines reached `max_points` + 1."""
    return PointLimitError(f"{fmt}: the file holds more than {max_points} points, over the limit {max_points} "
                           f"(max_points); reading stopped at point {max_points + 1}", max_points + 1, max_points,
                           at_least=True)


def finite_rows(values: np.ndarray, *, what: str, where: Where, fmt: str) -> np.ndarray:
    """Return `values` (N, k) as float64 or raise naming the first row holding NaN or inf."""
    values = np.ascontiguousarray(values, dtype=np.float64)
    bad = ~np.isfinite(values)
    if bad.any():
        row = int(np.flatnonzero(bad.any(axis=1))[0])
        raise CloudFormatError(f"{fmt}: {where(row)}: {what} is not finite ({values[row].tolist()})")
    return values


def colours_to_uint8(values: np.ndarray, *, integral: bool, fmt: str, where: Where,
                     sixteen_bit: bool = False) -> np.ndarray:
    """Convert colour columns (N, 3) to uint8.

    Parameters
    ----------
    values : (N, 3) array
        Colour values as stored.
    integral : bool
        True when the file declares an integer type (or, for text, every value is an integer):
        values must lie in 0-255, or 0-65535 with `sixteen_bit` (scaled by 1/257, so 65535 -> 255).
        False for floating types: values must lie in [0, 1] and are scaled by 255 and rounded.
    """
    v = np.asarray(values, dtype=np.float64)
    if not np.isfinite(v).all():
        row = int(np.flatnonzero(~np.isfinite(v).all(axis=1))[0])
        raise CloudFormatError(f"{fmt}: {where(row)}: colour is not finite ({v[row].tolist()})")
    if integral:
        if sixteen_bit and v.size and v.max() > 255:
            top, scale = 65535.0, 1.0 / 257.0
        else:
            top, scale = 255.0, 1.0
        bad = (v < 0) | (v > top) | (v != np.rint(v))
        if bad.any():
            row = int(np.flatnonzero(bad.any(axis=1))[0])
            raise CloudFormatError(f"{fmt}: {where(row)}: integer colour must lie in 0-{int(top)}, "
                                   f"got {v[row].tolist()}")
        return np.rint(v * scale).astype(np.uint8)
    bad = (v < 0) | (v > 1)
    if bad.any():
        row = int(np.flatnonzero(bad.any(axis=1))[0])
        raise CloudFormatError(f"{fmt}: {where(row)}: floating-point colour must lie in [0, 1], "
                               f"got {v[row].tolist()}")
    return np.rint(v * 255.0).astype(np.uint8)
