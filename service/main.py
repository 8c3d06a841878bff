"""Build the FastAPI app: routers under /v1, error handlers, the job supervisor, the web page."""
from __future__ import annotations

import asyncio
import logging
from contextlib import asynccontextmanager
from pathlib import Path

from fastapi import APIRouter, Depends, FastAPI, Request, Response
from fastapi.staticfiles import StaticFiles
from starlette.exceptions import HTTPException
from starlette.routing import compile_path

import reconstruction

from .deps import require_key, resolve_settings
from .errors import RequestIdMiddleware, install_handlers
from .routers import metrics, reconstructions, samples, system
from .settings import Settings, get_settings
from .state import ServiceState

__all__ = ["create_app"]

log = logging.getLogger("service")
STATIC = Path(__file__).resolve().parent / "static"
_METHODS = ("GET", "HEAD", "POST", "PUT", "PATCH", "DELETE", "OPTIONS")


def _add_allow(app: FastAPI) -> None:
    """`OPTIONS` on any path answers 204 with `Allow` naming every method of the path; a method the
    path lacks answers 405 `method_not_allowed` with the same `Allow`.

    Without this route the web page's mount at / takes every request that no route takes in full
    (Starlette prefers a full match to a method mismatch), so OPTIONS, PUT, ... on an API path were
    answered by StaticFiles: 405 with `Allow: GET, HEAD`, whatever the path has. The methods are those
    of the OpenAPI document (every API route is in it); any other path is the web page's (GET, HEAD).
    """
    table: dict = {}

    def allowed(path: str) -> str:
        schema = app.openapi()  # cached by FastAPI; the table is rebuilt only if it is regenerated
        if table.get("schema") is not schema:
            table["paths"] = [(compile_path(p)[0], {m.upper() for m in ops} & set(_METHODS))
                              for p, ops in schema.get("paths", {}).items()]
            table["schema"] = schema
        methods = set().union(*(m for regex, m in table["paths"] if regex.match(path))) or {"GET", "HEAD"}
        return ", ".join(m for m in _METHODS if m in methods | {"OPTIONS"})

    async def fallback(request: Request):
        path = "/" + request.path_params["path"]
        allow = allowed(path)
        if request.method == "OPTIONS":
            return Response(status_code=204, headers={"Allow": allow})
        raise HTTPException(405, f"{request.method} is not allowed on this path; allowed: {allow}",
                            headers={"Allow": allow})

    # GET and HEAD are left to the routes and the web page; TRACE too is answered 405.
    app.add_route("/{path:path}", fallback, methods=["POST", "PUT", "PATCH", "DELETE", "OPTIONS", "TRACE"],
                  include_in_schema=False)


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
        warming = [asyncio.create_task(pool.warm()) for pool in (state.checks, state.offload)]
        log.info("recon service: data in %s, %d worker(s)", s.data_dir.resolve(), s.workers)
        try:
            yield
        finally:
            for task in warming:
                task.cancel()
            state.supervisor.stop()
            state.offload.close()
            state.checks.close()
            state.store.close()

    app = FastAPI(title="recon", version=reconstruction.__version__, lifespan=lifespan,
                  summary="Point-cloud surface reconstruction: geodesic MLS surfaces, marching cubes, ray casting",
                  description="Submit a cloud (PLY, XYZ, ...), follow the job, download the mesh (PLY, OBJ, STL, "
                              "OFF, GLB) or a ray-cast render (PNG, NPY). When RECON_API_KEYS is set every /v1 "
                              "call except /v1/health needs `Authorization: Bearer <key>`.")
    if settings is not None:
        app.dependency_overrides[get_settings] = lambda: settings
    install_handlers(app)
    app.add_middleware(RequestIdMiddleware)

    v1 = APIRouter(prefix="/v1")
    v1.include_router(system.health_router)
    keyed = APIRouter(dependencies=[Depends(require_key)])
    keyed.include_router(reconstructions.router)
    keyed.include_router(samples.router)
    keyed.include_router(system.router)
    v1.include_router(keyed)
    app.include_router(v1)
    app.include_router(metrics.router)
    _add_allow(app)  # after every route, before the web page
    app.mount("/", StaticFiles(directory=STATIC, html=True), name="web")
    return app
