"""/v1/health and /v1/capabilities: liveness (and the job store's health), and what this service accepts."""
from __future__ import annotations

import platform
import time
from importlib import metadata

from fastapi import APIRouter, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.encoders import jsonable_encoder
from fastapi.responses import JSONResponse

from .. import library
from ..deps import OwnerDep, StateDep, require_key
from ..errors import ApiError
from ..schemas import PARAMETERS, Capabilities, Health, ReconstructionParameters, error_responses
from .reconstructions import MAX_WAIT_S

health_router = APIRouter(tags=["system"])
router = APIRouter(tags=["system"])

_PACKAGES = ("recon", "numpy", "scipy", "numba", "scikit-image", "trimesh", "open3d", "fastapi", "uvicorn",
             "pydantic")


def _versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for name in _PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


async def _authenticated(request: Request) -> bool:
    """Whether the caller may see the details: the service is open, or it sent a valid key."""
    try:
        await require_key(request)
    except ApiError:
        return False
    return True


@health_router.get(
    "/health", response_model=Health,
    summary="Liveness and the job store's health (no key needed; versions only with a key when keys are set)",
    responses={200: {"description": "Up, and the job store passed its last check"},
               503: {"model": Health, "description": "The job store is unavailable (damaged or unreadable "
                                                      "database): nothing can be listed or queued"}})
async def health(request: Request, state: StateDep):
    ok, reason = await run_in_threadpool(state.store.health)  # a throttled PRAGMA quick_check
    full = await _authenticated(request)
    body = Health(status="ok") if ok else Health(
        status="unavailable", error="store_unavailable",
        detail="the job store is unavailable" + (f": {reason}" if full and reason else ""))
    if full:
        body = body.model_copy(update=dict(versions=_versions(), uptime_s=time.time() - state.started,
                                           workers=state.settings.workers,
                                           running=len(state.supervisor.running())))
    return JSONResponse(body.model_dump(mode="json", exclude_none=True), status_code=200 if ok else 503,
                        headers=None if ok else {"Retry-After": "30"})


def parameter_ranges(max_resolution: int) -> dict:
    """Allowed values and ranges of each parameter (`reconstruction.params.schema`, capped by the limits)."""
    out = {name: dict(_jsonable(PARAMETERS[name])) for name in ReconstructionParameters.model_fields}
    if "resolution" in out:
        r = out["resolution"]
        r["max"] = min(int(r.get("max", max_resolution)), max_resolution)
        r["limit"] = "RECON_MAX_RESOLUTION"
    return out


def _jsonable(v):
    try:
        return jsonable_encoder(v)
    except Exception:
        return repr(v)


@router.get("/capabilities", response_model=Capabilities, summary="Formats, limits and parameter ranges",
            responses=error_responses(401))
def capabilities(state: StateDep, owner: OwnerDep):
    s = state.settings
    return Capabilities(cloud_formats=list(library.cloud_formats()), mesh_formats=list(library.mesh_formats()),
                        render_formats=["png", "npy"], render_modes=["shaded", "depth", "normal"],
                        render_surfaces=["mesh", "implicit"], limits=s.limits(),
                        parameters=parameter_ranges(s.max_resolution), max_wait_s=MAX_WAIT_S,
                        auth="bearer" if s.api_keys else "none")
