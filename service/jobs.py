"""Job operations behind the routes: accept an upload, describe, convert, render, delete."""
from __future__ import annotations

import logging
import os
from pathlib import Path

from pydantic import ValidationError

from reconstruction.params import SURFACE_PARAMETERS

from . import library
from .errors import ApiError, limit_error, not_found
from .files import atomic_write
from .schemas import Job, JobAccepted, Links, ReconstructionParameters, UploadInfo, iso
from .state import ServiceState
from .store import ACTIVE, JobRow

__all__ = ["parse_parameters", "resolve_format", "validate_cloud", "job_view", "accepted_view", "get_job",
           "mesh_file", "render_job", "delete_job", "FIELD_PARAMETERS"]

log = logging.getLogger("service.jobs")

PARAMETER_NAMES = tuple(ReconstructionParameters.model_fields)
#: Parameters that define the MLS field (the rest only change how it is meshed).
FIELD_PARAMETERS = SURFACE_PARAMETERS


def parse_parameters(values: dict, *, max_resolution: int) -> ReconstructionParameters:
    """Validate reconstruction parameters (query and form values merged) against their ranges and limits.

    Error messages stay short whatever the client sent: at most 5 unknown names (then "and N
    more"), one clause per invalid parameter (the alternatives of an ``auto|number`` joined by
    "or"), at most 5 of those, and every echoed name or value clipped (`errors.clip`). A float
    parameter refuses nan and inf ("Input should be a finite number").
    """
    from .errors import clip

    shown = 5
    unknown = sorted(set(values) - set(PARAMETER_NAMES))
    if unknown:
        names = ", ".join(clip(n) for n in unknown[:shown])
        more = f" and {len(unknown) - shown} more" if len(unknown) > shown else ""
        raise ApiError(422, "invalid_parameters",
                       f"unknown parameter(s) {names}{more}; allowed: {list(PARAMETER_NAMES)}")
    clean = {k: v for k, v in values.items() if v is not None and v != ""}
    try:
        p = ReconstructionParameters(**clean)
    except ValidationError as exc:
        by_name: dict[str, list] = {}
        for e in exc.errors():
            name = str(e["loc"][0]) if e["loc"] else "parameters"
            by_name.setdefault(name, []).append(e)
        clauses = []
        for name, errs in by_name.items():
            msgs = []
            for e in errs:  # "Input should be 'auto'", "Input should be a finite number": one clause
                m = str(e["msg"])
                if msgs and m.startswith("Input should be "):
                    m = m[len("Input should be "):]
                if m not in msgs:
                    msgs.append(m)
            clauses.append(f"{name}: {' or '.join(msgs)} (got {clip(errs[0].get('input'))})")
        more = f"; and {len(clauses) - shown} more" if len(clauses) > shown else ""
        raise ApiError(422, "invalid_parameters", "; ".join(clauses[:shown]) + more) from None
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
    from .errors import clip

    allowed = library.cloud_formats()
    fmt = next((c for c in candidates if c), None)
    source = "the format parameter"
    if fmt is None and filename:
        fmt, source = library.format_of_filename(filename), f"the extension of {clip(filename)}"
    if fmt is None:
        return None
    # Case-insensitive, otherwise exactly as given: no dots or spaces stripped ('../../x' is
    # refused and named as sent, not as whatever stripping left of it).
    if fmt.lower() not in allowed:
        raise ApiError(415, "unsupported_format",
                       f"unsupported cloud format {clip(fmt)} (from {source}); supported: {list(allowed)}")
    return fmt.lower()


async def validate_cloud(state: ServiceState, path: Path, fmt: str | None, *, request=None) -> tuple[int, str | None]:
    """Parse the stored cloud in a helper process (`service.tasks.check_cloud`: the point limit
    before decoding) and return its point count and format (as detected when `fmt` is None)."""
    st = state.settings
    cluster = bool(st.dask_scheduler)
    return tuple(await state.checks.run("check_cloud", str(path), fmt, max_points=st.point_limit,
                                         limit_name="cluster_max_points" if cluster else "max_points",
                                         parse_points=st.max_points if cluster else None, request=request))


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


def _mesh_path(state: ServiceState, row: JobRow) -> Path:
    path = state.data.mesh_path(row.id, "ply")
    if not path.exists():
        raise ApiError(409, "not_ready", f"the mesh of reconstruction {row.id} is missing", status=row.status)
    return path


async def mesh_file(state: ServiceState, row: JobRow, fmt: str, *, request=None) -> Path:
    """The stored mesh in `fmt` (PLY as written by the worker; others converted once in a helper
    process, then kept)."""
    require_succeeded(row)
    path = state.data.mesh_path(row.id, fmt)
    if path.exists():
        return path
    # An OBJ object is named like the download (ball-1a2b3c4d), not after the stored mesh.ply.
    await state.offload.run("convert_mesh", job_id=row.id, mesh_path=str(_mesh_path(state, row)),
                            out_path=str(path), fmt=fmt, name=Path(download_name(row, fmt)).stem, request=request)
    if not state.data.job_dir(row.id).exists():  # deleted while converting
        raise not_found(row.id)
    return path


def download_name(row: JobRow, fmt: str) -> str:
    stem = Path(row.filename).stem if row.filename else "reconstruction"
    stem = "".join(c if c.isalnum() or c in "-_." else "_" for c in stem)[:64] or "reconstruction"
    return f"{stem}-{row.id[:8]}.{fmt}"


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


async def error_picture_file(state: ServiceState, row: JobRow, *, request=None) -> Path:
    """The job's error picture (`reconstruction.plots`), drawn once in a helper process and kept:
    only for an upload that is one of the sample clouds, whose exact surface is known."""
    from anyio import to_thread

    require_succeeded(row)
    path = state.data.job_dir(row.id) / "error.png"
    if path.exists():
        return path
    sidecar = await to_thread.run_sync(_sample_of, state, row)
    drawn = sidecar is not None and await state.offload.run(
        "error_picture", job_id=row.id, mesh_path=str(_mesh_path(state, row)), sidecar=sidecar,
        out_path=str(path), request=request)
    if not drawn:
        raise ApiError(404, "no_truth", f"reconstruction {row.id} is not of a sample cloud: its exact surface is "
                       "unknown, so there is no error picture")
    return path


#: Renders up to this size are kept on disk with the job (a repeated view costs a file read).
RENDER_CACHE_MAX_BYTES = 8 << 20
#: At most this many cached renders per job (an orbiting client makes one per view).
RENDER_CACHE_FILES = 64


async def render_job(state: ServiceState, row: JobRow, *, request=None, width: int, height: int,
                     azimuth: float, elevation: float, distance: float | None, fov: float, mode: str, fmt: str,
                     surface: str) -> bytes:
    """Ray-cast the job's mesh or its MLS field in a helper process (`service.tasks.render`);
    PNG or NPY bytes, kept on disk for the next identical request."""
    import hashlib
    import json

    from anyio import to_thread

    require_succeeded(row)
    limit = state.settings.max_render_pixels
    if width * height > limit:
        raise limit_error(422, "render_too_large", "max_render_pixels", limit, width * height,
                          f"the render size {width}x{height} (pixels)")
    view = dict(width=width, height=height, azimuth=azimuth, elevation=elevation, distance=distance, fov=fov,
                mode=mode, fmt=fmt, surface=surface)
    key = hashlib.sha256(json.dumps(view, sort_keys=True).encode()).hexdigest()[:32]
    cached = state.data.job_dir(row.id) / "renders" / f"{key}.{fmt}"
    try:
        return await to_thread.run_sync(cached.read_bytes)
    except FileNotFoundError:
        pass
    upload = state.data.find_upload(row.id)
    data = await state.offload.run(
        "render", job_id=row.id, mesh_path=str(_mesh_path(state, row)),
        upload_path=None if upload is None else str(upload), upload_format=row.format,
        field_params={k: v for k, v in row.parameters.items() if k in FIELD_PARAMETERS}, request=request, **view)
    if len(data) <= RENDER_CACHE_MAX_BYTES and state.data.job_dir(row.id).exists():
        folder = cached.parent
        try:
            folder.mkdir(exist_ok=True)
            if sum(1 for _ in folder.iterdir()) < RENDER_CACHE_FILES:
                await to_thread.run_sync(atomic_write, cached, data)
        except OSError:  # a full disk costs the cache, not the answer
            pass
    return data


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


def discard(path: Path | None) -> None:
    if path is not None:
        try:
            os.unlink(path)
        except FileNotFoundError:
            pass
