"""HTTP errors of the service and the one place where library errors become responses."""
from __future__ import annotations

import errno
import logging
import sqlite3
import uuid

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from reconstruction.errors import CloudFormatError, ReconstructionError

from .settings import LIMIT_NAMES

__all__ = ["ApiError", "limit_error", "install_handlers", "RequestIdMiddleware", "disk_full"]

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


#: Longest client string an error message echoes (a name, a value, a format): longer ones are cut.
ECHO_CHARS = 80


def clip(value, limit: int = ECHO_CHARS) -> str:
    """`value` quoted for an error message (``repr``), cut after `limit` characters and marked so:
    a client string of any size never makes an error body large."""
    text = value if isinstance(value, str) else str(value)
    if len(text) <= limit:
        return repr(text)
    return f"{text[:limit]!r}... ({len(text)} characters)"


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

    from .store import StorageFull, StoreUnavailable

    @app.exception_handler(StoreUnavailable)
    async def _store_unavailable(request: Request, exc: StoreUnavailable):
        # A damaged, unreadable or locked job database (the store logged the cause): nothing was stored.
        return JSONResponse({"error": "store_unavailable", "detail": str(exc), "request_id": request_id(request)},
                            status_code=503, headers={"Retry-After": "30"})

    @app.exception_handler(StorageFull)
    @app.exception_handler(OSError)
    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception):
        # StorageFull and OSError are registered apart so that a full disk is answered by the
        # exception middleware (a 507, not a server error re-raised to the log); anything else
        # that is not a full disk is the 500 below.
        rid = request_id(request)
        if disk_full(exc):
            log.error("request %s: %s %s: the disk is full: %s", rid, request.method, request.url.path, exc)
            return JSONResponse({"error": "insufficient_storage", "detail": "the server's disk is full; nothing "
                                 "was stored, try again later", "request_id": rid}, status_code=507,
                                headers={"Retry-After": "60", REQUEST_ID_HEADER: rid})
        # The cause goes to the log, never to the client: the body names the id to quote.
        log.exception("request %s: unhandled error on %s %s", rid, request.method, request.url.path)
        return JSONResponse({"error": "internal_error", "detail": f"an internal error occurred; the server log "
                             f"has it under request id {rid}", "request_id": rid}, status_code=500,
                            headers={REQUEST_ID_HEADER: rid})


#: Response header (and log field) naming each request; a client's own id is kept when it is short and plain.
REQUEST_ID_HEADER = "X-Request-ID"
_ID_OK = set("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789-_.")


class RequestIdMiddleware:
    """Give every request an id (the client's ``X-Request-ID`` when it is at most 64 plain
    characters, else a fresh one), answer it in the same header and keep it in
    ``scope["state"]["request_id"]`` for the error handlers and the log."""

    def __init__(self, app):
        self.app = app

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        given = next((v.decode("latin-1") for k, v in scope.get("headers", ()) if k == b"x-request-id"), "")
        rid = given if 0 < len(given) <= 64 and set(given) <= _ID_OK else uuid.uuid4().hex[:16]
        scope.setdefault("state", {})["request_id"] = rid
        raw = rid.encode()

        async def send_with_id(message):
            if message["type"] == "http.response.start":
                headers = [(k, v) for k, v in message.get("headers", ()) if k.lower() != b"x-request-id"]
                message = {**message, "headers": [*headers, (b"x-request-id", raw)]}
            await send(message)

        await self.app(scope, receive, send_with_id)


def request_id(request: Request) -> str:
    return request.scope.get("state", {}).get("request_id") or uuid.uuid4().hex[:16]


def disk_full(exc: BaseException) -> bool:
    """Whether `exc` (or what caused it) is the disk or a quota running out, for files or SQLite."""
    from .store import StorageFull

    seen = set()
    while exc is not None and id(exc) not in seen:
        seen.add(id(exc))
        if isinstance(exc, StorageFull):
            return True
        if isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EDQUOT):
            return True
        if isinstance(exc, sqlite3.OperationalError) and "full" in str(exc).lower():
            return True  # "database or disk is full" (SQLITE_FULL)
        exc = exc.__cause__ or exc.__context__
    return False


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
    if isinstance(v, str):  # a client's value, echoed: clipped like every echo (see clip)
        return v if len(v) <= 2 * ECHO_CHARS else v[:2 * ECHO_CHARS] + "..."
    if v is None or isinstance(v, (bool, int, float)):
        return v
    return repr(v)[:200]
