"""The tasks `service.offload` runs in its helper processes (never in the web process).

Each takes the helper's LRU cache first and only plain values after it (paths, numbers,
the job's stored parameters), so a task can be sent through a pipe; its result is bytes
or a small tuple, and its refusals are `ApiError`s that the web process re-raises as they are.
"""
from __future__ import annotations

import math
import os
from pathlib import Path

from . import library
from .errors import ApiError, limit_error

__all__ = ["check_cloud", "render", "convert_mesh", "error_picture", "RENDER_DISTANCE_RANGE"]

#: Camera distances a render accepts, as multiples of the model's bounding-box diagonal.
RENDER_DISTANCE_RANGE = (1e-6, 1e6)


def check_cloud(cache, path: str, fmt: str | None, *, max_points: int, limit_name: str = "max_points",
                parse_points: int | None = None) -> tuple[int, str | None]:
    """Parse an uploaded cloud and check its point count; returns (points, format as detected).

    The point limit is checked before any point is decoded (the header's declared count;
    text formats stop counting at the limit + 1), so a cloud that declares 20M points costs
    no memory. `parse_points`: a cloud that declares more points than this (and no more than
    `max_points`) is checked by its header only; its job streams it into tiles on the cluster
    (`RECON_DASK_SCHEDULER`), and a helper never decodes 100M points.
    """
    from reconstruction.errors import CloudFormatError, PointLimitError, ReconstructionError

    try:
        if parse_points is not None:
            declared = library.declared_points(path, fmt)
            if declared is not None and parse_points < declared <= max_points:
                return int(declared), fmt or library.format_of_path(path)
        cloud = library.read_cloud(path, format=fmt, max_points=max_points)
    except PointLimitError as exc:
        raise limit_error(413, "too_many_points", limit_name, max_points, exc.count,
                          "the point count the cloud declares" if not getattr(exc, "at_least", False) else
                          "the point count of the cloud (counted up to the limit + 1)") from None
    except CloudFormatError as exc:
        raise ApiError(422, "malformed_cloud", str(exc)) from None
    except ReconstructionError as exc:  # too few points, degenerate: well formed, cannot be fitted
        code = {"TooFewPointsError": "too_few_points", "DegenerateCloudError": "degenerate_cloud"}
        raise ApiError(422, code.get(type(exc).__name__, "unusable_cloud"), str(exc)) from None
    except (ValueError, TypeError) as exc:
        raise ApiError(422, "malformed_cloud", f"{type(exc).__name__}: {exc}") from None
    n = len(cloud)
    if n > max_points:  # a reader that could not count first
        raise limit_error(413, "too_many_points", limit_name, max_points, n, "the point count of the cloud")
    if n == 0:
        raise ApiError(422, "empty_cloud", "the cloud holds no points")
    meta = getattr(cloud, "meta", None) or {}
    return n, fmt or meta.get("format")


def _mesh(cache, job_id: str, mesh_path: str):
    return cache.get_or_build((job_id, "mesh"), lambda: library.load_mesh(mesh_path))


def _field(cache, job_id: str, upload_path: str, upload_format: str | None, field_params: dict):
    def build():
        cloud = library.read_cloud(upload_path, format=upload_format)
        return library.build_field(cloud, **field_params)

    return cache.get_or_build((job_id, "field"), build)


def render(cache, *, job_id: str, mesh_path: str, upload_path: str | None, upload_format: str | None,
           field_params: dict, width: int, height: int, azimuth: float, elevation: float,
           distance: float | None, fov: float, mode: str, fmt: str, surface: str) -> bytes:
    """Ray-cast the job's mesh or its MLS field; PNG or NPY bytes."""
    mesh = _mesh(cache, job_id, mesh_path)
    bounds = library.cloud_bounds(mesh.vertices) if len(mesh.vertices) else None
    if surface == "implicit":
        if upload_path is None:
            raise ApiError(404, "not_found", f"the cloud of reconstruction {job_id} is gone")
        target = _field(cache, job_id, upload_path, upload_format, field_params)
    else:
        target = mesh
    if bounds is None:
        bounds = target.bounds
    if distance is not None:
        # An eye at 1e-300 or 1e300 of the centre is not a camera: the maths fails (eye equal to
        # the target, or every direction parallel to 'up'). Six decades either side of the size.
        diag = math.dist(bounds.lo, bounds.hi) or 1.0
        lo, hi = RENDER_DISTANCE_RANGE
        if not lo * diag <= distance <= hi * diag:
            raise ApiError(422, "invalid_request", f"distance must lie between {lo:g} and {hi:g} times the "
                           f"model's diagonal ({lo * diag:.6g} to {hi * diag:.6g}), got {distance:g}")
    return library.render(target, bounds, width=width, height=height, azimuth=azimuth, elevation=elevation,
                          distance=distance, fov=fov, mode=mode, fmt=fmt)


def convert_mesh(cache, *, job_id: str, mesh_path: str, out_path: str, fmt: str, name: str) -> None:
    """Write the job's mesh in `fmt` to `out_path` (atomically)."""
    from .files import atomic_write

    atomic_write(Path(out_path), library.mesh_bytes(_mesh(cache, job_id, mesh_path), fmt, name=name))


def error_picture(cache, *, job_id: str, mesh_path: str, sidecar: dict, out_path: str) -> bool:
    """Draw the job's error picture to `out_path`; False when the sidecar names no known surface."""
    truth = library.sample_truth(sidecar or {})
    if truth is None:
        return False
    tmp = Path(out_path).with_suffix(".tmp.png")
    library.error_picture(_mesh(cache, job_id, mesh_path), truth, tmp)
    os.replace(tmp, out_path)
    return True
