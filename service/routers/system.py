"""/v1/health and /v1/capabilities: liveness with versions, and what this service accepts."""
from __future__ import annotations

import platform
import time
from importlib import metadata

from fastapi import APIRouter
from fastapi.encoders import jsonable_encoder

from .. import library
from ..deps import OwnerDep, StateDep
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


@health_router.get("/health", response_model=Health, summary="Liveness and versions (no key needed)")
def health(state: StateDep):
    return Health(status="ok", versions=_versions(), uptime_s=time.time() - state.started,
                  workers=state.settings.workers, running=len(state.supervisor.running()))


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
