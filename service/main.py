"""Build the FastAPI app: routers under /v1, error handlers, the job supervisor, the web page."""
from __future__ import annotations

import logging
from contextlib import asynccontextmanager
from pathlib import Path

from fastapi import APIRouter, Depends, FastAPI
from fastapi.staticfiles import StaticFiles

import reconstruction

from .deps import require_key, resolve_settings
from .errors import install_handlers
from .routers import metrics, reconstructions, samples, system
from .settings import Settings, get_settings
from .state import ServiceState

__all__ = ["create_app"]

log = logging.getLogger("service")
STATIC = Path(__file__).resolve().parent / "static"


def create_app(settings: Settings | None = None) -> FastAPI:
    """The service as an ASGI app (uvicorn factory: ``service.main:create_app``).

    Parameters
    ----------
    settings : Settings or None
        Used instead of the environment (``get_settings()``); tests pass their own or
        override the `get_settings` dependency.
    """

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        s = resolve_settings(app)
        if not s.api_keys:
            log.warning("RECON_API_KEYS is not set: the service is open; anyone who can reach it can submit, "
                        "read and delete every reconstruction")
        state = ServiceState.from_settings(s)
        app.state.service = state
        state.supervisor.start()
        log.info("recon service: data in %s, %d worker(s)", s.data_dir.resolve(), s.workers)
        try:
            yield
        finally:
            state.supervisor.stop()
            state.store.close()

    app = FastAPI(title="recon", version=reconstruction.__version__, lifespan=lifespan,
                  summary="Point-cloud surface reconstruction: geodesic MLS surfaces, marching cubes, ray casting",
                  description="Submit a cloud (PLY, XYZ, ...), follow the job, download the mesh (PLY, OBJ, STL, "
                              "OFF, GLB) or a ray-cast render (PNG, NPY). When RECON_API_KEYS is set every /v1 "
                              "call except /v1/health needs `Authorization: Bearer <key>`.")
    if settings is not None:
        app.dependency_overrides[get_settings] = lambda: settings
    install_handlers(app)

    v1 = APIRouter(prefix="/v1")
    v1.include_router(system.health_router)
    keyed = APIRouter(dependencies=[Depends(require_key)])
    keyed.include_router(reconstructions.router)
    keyed.include_router(samples.router)
    keyed.include_router(system.router)
    v1.include_router(keyed)
    app.include_router(v1)
    app.include_router(metrics.router)
    app.mount("/", StaticFiles(directory=STATIC, html=True), name="web")
    return app
