"""/v1/reconstructions: submit a cloud, follow the job, download meshes and renders, delete."""
from __future__ import annotations

import asyncio
import time
from typing import Annotated, Literal

from fastapi import APIRouter, Query, Request, Response
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import FileResponse, JSONResponse

from .. import jobs, library
from ..deps import OwnerDep, StateDep
from ..errors import ApiError
from ..schemas import Job, JobAccepted, JobPage, ReconstructionParameters, Status, error_responses
from ..store import TERMINAL
from ..uploads import receive_upload

router = APIRouter(prefix="/reconstructions", tags=["reconstructions"])

MAX_WAIT_S = 60.0

_PARAM_SCHEMA = ReconstructionParameters.model_json_schema()
_param_props = {name: {k: v for k, v in schema.items() if k in ("type", "enum", "description", "anyOf", "default")}
                for name, schema in _PARAM_SCHEMA["properties"].items()}
_QUERY_PARAMS = [{"name": name, "in": "query", "required": False, "schema": schema,
                  "description": schema.get("description", "Reconstruction parameter (also accepted as a form "
                                                           "field)")}
                 for name, schema in _param_props.items()]
_RESERVED_QUERY = ("format", "wait")
#: Largest list offset (and cursor) a query takes: beyond it SQLite's 64-bit integers overflow.
MAX_OFFSET = 2 ** 62
_UPLOAD_BODY = {
    "required": True,
    "description": "The cloud: a multipart form with the file in field `cloud` (format from its filename or "
                   "a `format` field; parameters may be form fields too), or the raw file as the body "
                   "with ?format=. Streamed to disk; over RECON_MAX_UPLOAD_BYTES it is cut off with 413.",
    "content": {
        "multipart/form-data": {"schema": {
            "type": "object", "required": ["cloud"],
            "properties": {"cloud": {"type": "string", "format": "binary"},
                           "format": {"type": "string", "enum": list(library.cloud_formats()),
                                      "description": "Cloud format (case-insensitive; absent or empty: from the "
                                                     "filename, else sniffed); another value is answered 415 "
                                                     "unsupported_format."},
                           **_param_props}}},
        "application/octet-stream": {"schema": {"type": "string", "format": "binary"}},
    },
}


@router.post(
    "", status_code=202, response_model=JobAccepted, summary="Submit a point cloud for reconstruction",
    responses={202: {"description": "Accepted: stored and queued; follow the Location header",
                     "headers": {"Location": {"description": "URL of the job", "schema": {"type": "string"}}}},
               200: {"model": Job, "description": "Finished within ?wait= seconds"},
               **error_responses(400, 401, 413, 415, 422, 503)},
    openapi_extra={"requestBody": _UPLOAD_BODY, "parameters": _QUERY_PARAMS})
async def create_reconstruction(
    request: Request, state: StateDep, owner: OwnerDep,
    format: Annotated[str | None, Query(
        description="Cloud format when the body is the raw file (case-insensitive; absent or empty: sniffed); "
                    "another value is answered 415 unsupported_format, naming the supported ones",
        json_schema_extra={"enum": list(library.cloud_formats())})] = None,
    wait: Annotated[float, Query(ge=0, le=MAX_WAIT_S, description="Seconds to wait for the result (0-60)")] = 0,
):
    settings = state.settings
    query_params = {k: v for k, v in request.query_params.items() if k not in _RESERVED_QUERY}
    # Everything that can be checked before the body is read, is.
    jobs.parse_parameters(query_params, max_resolution=settings.max_resolution)
    if format:
        jobs.resolve_format(format)
    tmp = state.data.temp_path()
    try:
        upload = await receive_upload(request, tmp, max_bytes=settings.max_upload_bytes)
    except ApiError as exc:
        state.metrics.count_rejected(exc.error)
        raise
    job_id = None
    try:
        form = dict(upload.fields)
        form_format = form.pop("format", None)
        merged = {**query_params, **{k: v for k, v in form.items()}}
        params = jobs.parse_parameters(merged, max_resolution=settings.max_resolution)
        fmt = jobs.resolve_format(form_format, format, filename=upload.filename)
        from ..store import new_id

        job_id = new_id()
        path = state.data.adopt(upload.path, job_id, fmt)
        points, fmt = await jobs.validate_cloud(state, path, fmt, request=request)
        row = await run_in_threadpool(
            state.store.create, owner=owner, parameters=params.model_dump(), format=fmt,
            filename=upload.filename, upload_bytes=upload.nbytes, sha256=upload.sha256, points=points,
            job_id=job_id)
    except BaseException as exc:
        jobs.discard(upload.path)
        if job_id is not None:
            state.data.remove_job(job_id)
        if isinstance(exc, ApiError):
            state.metrics.count_rejected(exc.error)
        raise
    state.metrics.count_upload(upload.nbytes)
    state.supervisor.poke()
    location = f"/v1/reconstructions/{row.id}"
    latest = row
    if wait > 0:
        deadline = time.monotonic() + wait
        while time.monotonic() < deadline:
            await asyncio.sleep(min(0.1, max(0.0, deadline - time.monotonic())))
            now = await run_in_threadpool(state.store.get, row.id)
            if now is None:
                break
            latest = now
            if now.status in TERMINAL:
                body = jobs.job_view(now).model_dump(mode="json")
                return JSONResponse(body, status_code=200, headers={"Location": location})
    # After a wait that ran out: the state the job is in now (running, say), not the row at submission.
    body = jobs.accepted_view(latest).model_dump(mode="json")
    return JSONResponse(body, status_code=202, headers={"Location": location})


@router.get("", response_model=JobPage, summary="List reconstructions, newest first",
            responses=error_responses(401, 422))
def list_reconstructions(
    request: Request, state: StateDep, owner: OwnerDep,
    limit: Annotated[int, Query(ge=1, le=100)] = 20,
    offset: Annotated[int, Query(ge=0, le=MAX_OFFSET)] = 0,
    cursor: Annotated[str | None, Query(
        description="next_cursor of the previous page (instead of offset); empty counts as absent, anything "
                    "but a next_cursor value is answered 422 invalid_cursor",
        json_schema_extra={"pattern": "^[0-9]{0,18}$"})] = None,
    status: Annotated[Status | None, Query()] = None,
):
    before = None
    if cursor:  # an empty cursor= is no cursor
        # ASCII digits (int() takes '²' and '１' too), at most 18: below MAX_OFFSET, so SQLite's 64-bit
        # integers hold it (a 19-digit cursor overflowed them: 500).
        if not (cursor.isascii() and cursor.isdigit()) or len(cursor) > 18:
            raise ApiError(422, "invalid_cursor", f"cursor must be a next_cursor value from a previous page, "
                           f"got {cursor!r}")
        before, offset = int(cursor), 0
    rows, total = state.store.list(owner=owner, limit=limit + 1, offset=offset, before_seq=before, status=status)
    more = len(rows) > limit
    rows = rows[:limit]
    nxt = str(rows[-1].seq) if more and rows else None
    link = None
    if nxt is not None:
        link = f"/v1/reconstructions?limit={limit}&cursor={nxt}" + (f"&status={status}" if status else "")
    return JobPage(items=[jobs.job_view(r) for r in rows], total=total, limit=limit, offset=offset,
                   next_cursor=nxt, next=link)


@router.get("/{job_id}", response_model=Job, summary="State, progress, stats and timings of a reconstruction",
            responses=error_responses(401, 404))
async def get_reconstruction(job_id: str, state: StateDep, owner: OwnerDep):
    # The hot polling path runs on the event loop: one indexed SQLite read, which in WAL mode
    # never waits for the writers (workers); a threadpool hop would cost more than the query.
    return jobs.job_view(jobs.get_job(state, job_id, owner))


@router.get("/{job_id}/mesh", summary="Download the mesh",
            response_class=FileResponse,
            responses={200: {"description": "The mesh file",
                             "content": {library.media_type(f): {} for f in library.mesh_formats()}},
                       **error_responses(401, 404, 409, 415, 503)})
async def get_mesh(request: Request, job_id: str, state: StateDep, owner: OwnerDep,
             format: Annotated[str, Query(
                 description="Mesh format (case-insensitive); another value is answered 415 unsupported_format",
                 json_schema_extra={"enum": list(library.mesh_formats())})] = "ply"):
    fmt = jobs.check_mesh_format(format)
    row = jobs.get_job(state, job_id, owner)
    path = await jobs.mesh_file(state, row, fmt, request=request)
    return FileResponse(path, media_type=library.media_type(fmt), filename=jobs.download_name(row, fmt))


@router.get("/{job_id}/points", summary="The cloud's points for an overlay (raw float32 x y z, at most 200,000)",
            response_class=FileResponse,
            responses={200: {"description": "Little-endian float32 triples (x, y, z) in the cloud's units",
                             "content": {"application/octet-stream": {}}},
                       **error_responses(401, 404, 409, 503)})
def get_points(job_id: str, state: StateDep, owner: OwnerDep):
    row = jobs.get_job(state, job_id, owner)
    jobs.require_succeeded(row)
    path = state.data.job_dir(row.id) / "points.f32"
    if not path.exists():  # a job finished before the overlay existed
        raise ApiError(404, "not_found", f"reconstruction {row.id} has no stored points (it ran before "
                       "points were kept)")
    return FileResponse(path, media_type="application/octet-stream")


@router.get("/{job_id}/error.png", summary="The mesh coloured by its distance to the exact surface (sample clouds)",
            response_class=FileResponse,
            responses={200: {"description": "PNG: the mesh coloured by distance, and precision/recall over tau",
                             "content": {"image/png": {}}},
                       **error_responses(401, 404, 409, 503)})
async def get_error_picture(request: Request, job_id: str, state: StateDep, owner: OwnerDep):
    row = jobs.get_job(state, job_id, owner)
    path = await jobs.error_picture_file(state, row, request=request)  # seconds, once per job
    return FileResponse(path, media_type="image/png")


@router.get("/{job_id}/render", summary="Ray-cast render of the mesh or of the implicit MLS surface",
            response_class=Response,
            responses={200: {"description": "PNG image (shaded, normal, or 16-bit depth) or NPY float32 depth",
                             "content": {"image/png": {}, "application/x-npy": {}}},
                       **error_responses(401, 404, 409, 415, 422, 503)})
async def get_render(
    request: Request, job_id: str, state: StateDep, owner: OwnerDep,
    width: Annotated[int, Query(ge=1, le=8192)] = 512,
    height: Annotated[int, Query(ge=1, le=8192)] = 512,
    azimuth: Annotated[float, Query(ge=-3600, le=3600, allow_inf_nan=False,
                                    description="Degrees around the vertical axis")] = 30.0,
    elevation: Annotated[float, Query(ge=-89.9, le=89.9, allow_inf_nan=False,
                                      description="Degrees above the horizon")] = 20.0,
    distance: Annotated[float | None, Query(gt=0, allow_inf_nan=False,
                                            description="Camera distance from the centre (cloud units)")] = None,
    fov: Annotated[float, Query(gt=1, lt=170, allow_inf_nan=False, description="Vertical field of view, degrees")] = 40.0,
    mode: Literal["shaded", "depth", "normal"] = "shaded",
    format: Annotated[str, Query(description="Image format (case-insensitive); another value is answered 415 "
                                             "unsupported_format", json_schema_extra={"enum": ["png", "npy"]})] = "png",
    surface: Literal["mesh", "implicit"] = "mesh",
):
    fmt = (format or "").lower()
    if fmt not in ("png", "npy"):
        raise ApiError(415, "unsupported_format", f"unsupported render format {format!r}; supported: ['npy', 'png']")
    row = jobs.get_job(state, job_id, owner)
    data = await jobs.render_job(state, row, request=request, width=width, height=height, azimuth=azimuth, elevation=elevation,
                           distance=distance, fov=fov, mode=mode, fmt=fmt, surface=surface)
    media = "image/png" if fmt == "png" else "application/x-npy"
    name = f"render-{row.id[:8]}-{surface}-{mode}.{fmt}"
    return Response(data, media_type=media, headers={"Content-Disposition": f'inline; filename="{name}"',
                                                     "Cache-Control": "private, max-age=3600"})


@router.delete("/{job_id}", status_code=204, summary="Cancel (stopping its worker) or delete a reconstruction",
               response_class=Response, responses=error_responses(401, 404))
def delete_reconstruction(job_id: str, state: StateDep, owner: OwnerDep):
    jobs.delete_job(state, jobs.get_job(state, job_id, owner))
    return Response(status_code=204)
