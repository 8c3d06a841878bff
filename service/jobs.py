"""Job operations behind the routes: accept an upload, describe, convert, render, delete."""
from __future__ import annotations

import logging
import math
import os
from pathlib import Path

from pydantic import ValidationError

from reconstruction.errors import CloudFormatError, ReconstructionError
from reconstruction.params import SURFACE_PARAMETERS

from . import library
from .errors import ApiError, limit_error, not_found
from .files import atomic_write
from .schemas import Job, JobAccepted, Links, ReconstructionParameters, UploadInfo, iso
from .state import ServiceState
from .store import ACTIVE, JobRow

__all__ = ["parse_parameters", "resolve_format", "accept_upload", "job_view", "accepted_view", "get_job",
           "mesh_file", "render_job", "delete_job", "FIELD_PARAMETERS"]

log = logging.getLogger("service.jobs")

PARAMETER_NAMES = tuple(ReconstructionParameters.model_fields)
#: Parameters that define the MLS field (the rest only change how it is meshed).
FIELD_PARAMETERS = SURFACE_PARAMETERS


def parse_parameters(values: dict, *, max_resolution: int) -> ReconstructionParameters:
    """Validate reconstruction parameters (query and form values merged) against their ranges and limits."""
    unknown = sorted(set(values) - set(PARAMETER_NAMES))
    if unknown:
        raise ApiError(422, "invalid_parameters",
                       f"unknown parameter(s) {unknown}; allowed: {list(PARAMETER_NAMES)}")
    clean = {k: v for k, v in values.items() if v is not None and v != ""}
    try:
        p = ReconstructionParameters(**clean)
    except ValidationError as exc:
        words = "; ".join(f"{'.'.join(str(x) for x in e['loc'][:1])}: {e['msg']} (got {e.get('input')!r})"
                          for e in exc.errors())
        raise ApiError(422, "invalid_parameters", words) from None
    if isinstance(p.resolution, int) and p.resolution > max_resolution:
        raise limit_error(422, "resolution_too_large", "max_resolution", max_resolution, p.resolution,
                          "the requested resolution")
    return p


def resolve_format(*candidates: str | None, filename: str | None = None) -> str | None:
    """The cloud format: the first explicit candidate, else the filename's extension, else None (sniff).

    Raises
    ------
    ApiError
        415 ``unsupported_format`` when the format named (or implied) is not one the reader knows.
    """
    allowed = library.cloud_formats()
    fmt = next((c for c in candidates if c), None)
    source = "the format parameter"
    if fmt is None and filename:
        fmt, source = library.format_of_filename(filename), f"the extension of {filename!r}"
    if fmt is None:
        return None
    fmt = fmt.lower().lstrip(".")
    if fmt not in allowed:
        raise ApiError(415, "unsupported_format",
                       f"unsupported cloud format {fmt!r} (from {source}); supported: {list(allowed)}")
    return fmt


def validate_cloud(path: Path, fmt: str | None, *, max_points: int) -> tuple[int, str | None]:
    """Parse the stored cloud (CPU-bound: call in a thread) and check its point count.

    Returns the point count and the format (as detected when `fmt` is None).
    """
    try:
        cloud = library.read_cloud(path, format=fmt)
    except CloudFormatError as exc:
        raise ApiError(422, "malformed_cloud", str(exc)) from None
    except ReconstructionError as exc:  # TooFewPointsError: well formed, too small to fit
        raise ApiError(422, "too_few_points", str(exc)) from None
    except (ValueError, TypeError) as exc:
        raise ApiError(422, "malformed_cloud", f"{type(exc).__name__}: {exc}") from None
    n = len(cloud)
    if n > max_points:
        raise limit_error(413, "too_many_points", "max_points", max_points, n, "the point count of the cloud")
    if n == 0:
        raise ApiError(422, "empty_cloud", "the cloud holds no points")
    meta = getattr(cloud, "meta", None) or {}
    return n, fmt or meta.get("format")


# -- views -------------------------------------------------------------------------------
def links(job_id: str, status: str | None = None) -> Links:
    base = f"/v1/reconstructions/{job_id}"
    mesh = {f: f"{base}/mesh?format={f}" for f in library.mesh_formats()}
    return Links(self=base, mesh=mesh, render=f"{base}/render", points=f"{base}/points")


def job_view(row: JobRow) -> Job:
    return Job(id=row.id, status=row.status, stage=row.stage, progress=min(1.0, max(0.0, row.progress)),
               parameters=row.parameters,
               upload=UploadInfo(filename=row.filename, format=row.format, bytes=row.upload_bytes,
                                 sha256=row.sha256, points=row.points),
               stats={k: v for k, v in (row.stats or {}).items() if k != "warnings"},
               timings={k: float(v) for k, v in row.timings.items()
                                         if isinstance(v, (int, float))},
               warnings=[str(w) for w in (row.stats or {}).get("warnings", [])],
               error=row.error, created_at=iso(row.created_at), updated_at=iso(row.updated_at),
               started_at=iso(row.started_at), finished_at=iso(row.finished_at), attempts=row.attempts,
               links=links(row.id))


def accepted_view(row: JobRow) -> JobAccepted:
    return JobAccepted(id=row.id, status=row.status, links=links(row.id))


def get_job(state: ServiceState, job_id: str, owner: str) -> JobRow:
    row = state.store.get(job_id, owner)
    if row is None:
        raise not_found(job_id)
    return row


def require_succeeded(row: JobRow) -> None:
    if row.status != "succeeded":
        extra = f": {row.error}" if row.error else ""
        where = f" (stage {row.stage}, {row.progress:.0%})" if row.status == "running" else ""
        raise ApiError(409, "not_ready", f"reconstruction {row.id} is {row.status}{where}{extra}; "
                       "results exist only once it has succeeded", status=row.status)


# -- results -----------------------------------------------------------------------------
def check_mesh_format(fmt: str) -> str:
    f = (fmt or "").lower()
    if f not in library.mesh_formats():
        raise ApiError(415, "unsupported_format",
                       f"unsupported mesh format {fmt!r}; supported: {list(library.mesh_formats())}")
    return f


def _mesh(state: ServiceState, row: JobRow):
    path = state.data.mesh_path(row.id, "ply")
    if not path.exists():
        raise ApiError(409, "not_ready", f"the mesh of reconstruction {row.id} is missing", status=row.status)
    return state.cache.get_or_build((row.id, "mesh"), lambda: library.load_mesh(path))


def mesh_file(state: ServiceState, row: JobRow, fmt: str) -> Path:
    """The stored mesh in `fmt` (PLY as written by the worker; others converted once, then kept)."""
    require_succeeded(row)
    path = state.data.mesh_path(row.id, fmt)
    if path.exists():
        return path
    # An OBJ object is named like the download (ball-1a2b3c4d), not after the stored mesh.ply.
    data = library.mesh_bytes(_mesh(state, row), fmt, name=Path(download_name(row, fmt)).stem)
    if not state.data.job_dir(row.id).exists():  # deleted while converting
        raise not_found(row.id)
    atomic_write(path, data)
    return path


def download_name(row: JobRow, fmt: str) -> str:
    stem = Path(row.filename).stem if row.filename else "reconstruction"
    stem = "".join(c if c.isalnum() or c in "-_." else "_" for c in stem)[:64] or "reconstruction"
    return f"{stem}-{row.id[:8]}.{fmt}"


def _field(state: ServiceState, row: JobRow):
    def build():
        upload = state.data.find_upload(row.id)
        if upload is None:
            raise not_found(row.id)
        cloud = library.read_cloud(upload, format=row.format)
        params = {k: v for k, v in row.parameters.items() if k in FIELD_PARAMETERS}
        return library.build_field(cloud, **params)

    return state.cache.get_or_build((row.id, "field"), build)


def _sample_of(state: ServiceState, row: JobRow) -> dict | None:
    """The sidecar of the sample cloud this job's upload is, byte for byte (by sha256), or None."""
    import hashlib
    import json

    root = Path(state.settings.samples_dir)
    if not row.sha256 or not root.is_dir():
        return None
    for side in sorted(root.glob("*.json")):
        for cloud in sorted(side.parent.glob(side.stem + ".*")):
            if cloud.suffix == ".json" or cloud.stat().st_size != row.upload_bytes:
                continue
            if hashlib.sha256(cloud.read_bytes()).hexdigest() == row.sha256:
                try:
                    return json.loads(side.read_text())
                except (OSError, ValueError):
                    return None
    return None


def error_picture_file(state: ServiceState, row: JobRow) -> Path:
    """The job's error picture (`reconstruction.plots`), made once and kept: only for an upload
    that is one of the sample clouds, whose exact surface is known."""
    require_succeeded(row)
    path = state.data.job_dir(row.id) / "error.png"
    if path.exists():
        return path
    truth = library.sample_truth(_sample_of(state, row) or {})
    if truth is None:
        raise ApiError(404, "no_truth", f"reconstruction {row.id} is not of a sample cloud: its exact surface is "
                       "unknown, so there is no error picture")
    tmp = path.with_suffix(".tmp.png")
    library.error_picture(_mesh(state, row), truth, tmp)
    os.replace(tmp, path)
    return path


#: Camera distances a render accepts, as multiples of the model's bounding-box diagonal.
RENDER_DISTANCE_RANGE = (1e-6, 1e6)


def render_job(state: ServiceState, row: JobRow, *, width: int, height: int, azimuth: float, elevation: float,
               distance: float | None, fov: float, mode: str, fmt: str, surface: str) -> bytes:
    """Ray-cast the job's mesh or its MLS field; PNG or NPY bytes (CPU-bound: call in a thread)."""
    require_succeeded(row)
    limit = state.settings.max_render_pixels
    if width * height > limit:
        raise limit_error(422, "render_too_large", "max_render_pixels", limit, width * height,
                          f"the render size {width}x{height} (pixels)")
    mesh = _mesh(state, row)
    bounds = library.cloud_bounds(mesh.vertices) if len(mesh.vertices) else None
    target = _field(state, row) if surface == "implicit" else mesh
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


def delete_job(state: ServiceState, row: JobRow) -> None:
    """Cancel (stopping its worker) or delete a job and remove its files.

    A queued or running job stays listed as 'cancelled' (its files gone); a finished job
    disappears.
    """
    if row.status in ACTIVE and state.store.cancel(row.id):
        state.supervisor.cancel(row.id)
        state.data.remove_job(row.id)
    else:
        state.supervisor.cancel(row.id)
        state.data.remove_job(row.id)
        state.store.delete(row.id)
    state.forget(row.id)


def discard(path: Path | None) -> None:
    if path is not None:
        try:
            os.unlink(path)
        except FileNotFoundError:
            pass
