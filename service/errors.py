"""HTTP errors of the service and the one place where library errors become responses."""
from __future__ import annotations

import logging

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from reconstruction.errors import CloudFormatError, ReconstructionError

from .settings import LIMIT_NAMES

__all__ = ["ApiError", "limit_error", "install_handlers"]

log = logging.getLogger("service")


class ApiError(Exception):
    """An error answered as ``{"error": code, "detail": text, ...extra}`` with `status`."""

    def __init__(self, status_code: int, error: str, detail: str, *, headers: dict | None = None, **extra):
        super().__init__(detail)
        self.status = status_code
        self.error = error
        self.detail = detail
        self.headers = headers
        self.extra = extra

    def body(self) -> dict:
        return {"error": self.error, "detail": self.detail, **self.extra}

    def response(self) -> JSONResponse:
        return JSONResponse(self.body(), status_code=self.status, headers=self.headers)


def limit_error(status: int, error: str, attr: str, limit_value: int, value: int, what: str) -> ApiError:
    """An error naming the limit (by its RECON_ name), its value and the value seen."""
    env = LIMIT_NAMES[attr]
    return ApiError(status, error, f"{what} is {value}, over the limit {env}={limit_value}",
                    limit=env, limit_value=int(limit_value), value=int(value))


def not_found(job_id: str) -> ApiError:
    return ApiError(404, "not_found", f"no reconstruction with id {job_id!r}")


def install_handlers(app: FastAPI) -> None:
    """Map ApiError, library errors, validation errors and HTTP errors to JSON bodies."""

    @app.exception_handler(ApiError)
    async def _api_error(request: Request, exc: ApiError):
        return exc.response()

    @app.exception_handler(CloudFormatError)
    async def _cloud_format(request: Request, exc: CloudFormatError):
        return JSONResponse({"error": "malformed_cloud", "detail": str(exc)}, status_code=422)

    @app.exception_handler(ReconstructionError)
    async def _reconstruction(request: Request, exc: ReconstructionError):
        return JSONResponse({"error": type(exc).__name__, "detail": str(exc)}, status_code=422)

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError):
        errors = exc.errors()
        return JSONResponse({"error": "invalid_request", "detail": _summarise(errors),
                             "errors": _jsonable(errors)}, status_code=422)

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException):
        code = {404: "not_found", 405: "method_not_allowed"}.get(exc.status_code, "http_error")
        return JSONResponse({"error": code, "detail": str(exc.detail)}, status_code=exc.status_code,
                            headers=getattr(exc, "headers", None))

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception):
        log.exception("unhandled error on %s %s", request.method, request.url.path)
        return JSONResponse({"error": "internal_error", "detail": f"{type(exc).__name__}: {exc}"},
                            status_code=500)


def _summarise(errors) -> str:
    parts = []
    for e in errors:
        loc = ".".join(str(x) for x in e.get("loc", ()) if x not in ("body", "query", "path"))
        parts.append(f"{loc or 'request'}: {e.get('msg', 'invalid')}")
    return "; ".join(parts) or "invalid request"


def _jsonable(errors) -> list[dict]:
    out = []
    for e in errors:
        out.append({"loc": [str(x) for x in e.get("loc", ())], "msg": str(e.get("msg", "")),
                    "type": str(e.get("type", "")), "input": _safe(e.get("input"))})
    return out


def _safe(v):
    if v is None or isinstance(v, (bool, int, float, str)):
        return v
    return repr(v)[:200]
