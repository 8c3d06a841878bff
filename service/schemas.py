"""Request and response schemas of the HTTP API (pydantic models)."""
from __future__ import annotations

from datetime import datetime, timezone
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, create_model

from reconstruction.params import schema

__all__ = ["ReconstructionParameters", "Job", "JobAccepted", "JobPage", "Links", "UploadInfo",
           "ErrorBody", "Health", "Capabilities", "Sample", "SampleList", "error_responses"]

Status = Literal["queued", "running", "succeeded", "failed", "cancelled"]
MeshFormat = Literal["ply", "obj", "stl", "off", "glb"]


def _annotation(spec: dict):
    """A pydantic type for one entry of ``reconstruction.params.schema()``."""
    kind = spec.get("type")
    bounds = {}
    if "min" in spec:
        bounds["ge"] = spec["min"]
    if "min_exclusive" in spec:
        bounds["gt"] = spec["min_exclusive"]
    if "max" in spec:
        bounds["le"] = spec["max"]
    if "max_exclusive" in spec:
        bounds["lt"] = spec["max_exclusive"]
    if kind == "choice":
        return Literal[tuple(spec["values"])]
    if kind == "bool":
        return bool
    if kind in ("int", "float"):
        base = Annotated[int if kind == "int" else float, Field(**bounds, **({} if kind == "int" else
                                                                              {"allow_inf_nan": False}))]
        return base | None if spec.get("nullable") else base
    if kind in ("auto|int", "auto|float"):
        num = int if kind == "auto|int" else float
        extra = {} if num is int else {"allow_inf_nan": False}
        return Literal["auto"] | Annotated[num, Field(**bounds, **extra)]
    raise ValueError(f"unknown parameter type {kind!r}")


def parameters_model(spec: dict) -> type[BaseModel]:
    """The request model of the reconstruction parameters: one field per entry of `spec`
    (``reconstruction.params.schema(client_only=True)``) with its values or range and default."""
    fields = {name: (_annotation(entry), Field(entry["default"], description=entry.get("help")))
              for name, entry in spec.items()}
    return create_model("ReconstructionParameters", __config__=ConfigDict(extra="forbid"),
                        __doc__="Parameters of one reconstruction (reconstruction.params.ReconstructionParams).",
                        **fields)


#: What a client may set: every field of ReconstructionParams but the server's limits.
PARAMETERS = schema(client_only=True)
ReconstructionParameters = parameters_model(PARAMETERS)


class Links(BaseModel):
    self: str
    mesh: dict[str, str] = Field(default_factory=dict, description="Download URL per mesh format.")
    render: str | None = None
    points: str | None = Field(None, description="The cloud's points as raw float32 x y z (the page's overlay).")


class UploadInfo(BaseModel):
    filename: str | None
    format: str | None
    bytes: int
    sha256: str | None
    points: int | None


class Job(BaseModel):
    """A reconstruction job as the client sees it."""

    id: str
    status: Status
    stage: str | None = Field(None, description="Pipeline stage now running (or 'done').")
    progress: float = Field(ge=0, le=1)
    parameters: dict[str, Any]
    upload: UploadInfo
    stats: dict[str, Any] = Field(default_factory=dict)
    timings: dict[str, float] = Field(default_factory=dict, description="Seconds per stage.")
    warnings: list[str] = Field(default_factory=list,
                                description="What to know about a job that succeeded (e.g. the points do not "
                                            "look like a surface).")
    error: str | None = None
    created_at: datetime
    updated_at: datetime
    started_at: datetime | None = None
    finished_at: datetime | None = None
    attempts: int = Field(0, description="Runs started (a restart re-runs interrupted jobs).")
    links: Links


class JobAccepted(BaseModel):
    id: str
    status: Status
    links: Links


class JobPage(BaseModel):
    items: list[Job]
    total: int = Field(description="Jobs visible to the caller (all pages).")
    limit: int
    offset: int
    next_cursor: str | None = Field(None, description="Pass as ?cursor= for the next page; null on the last.")
    next: str | None = None


class ErrorBody(BaseModel):
    """Every error: a code, words a client can act on and, for limits, which one and the value seen."""

    error: str = Field(examples=["upload_too_large"])
    detail: str
    limit: str | None = Field(None, examples=["RECON_MAX_UPLOAD_BYTES"])
    limit_value: int | None = None
    value: int | None = None


class Health(BaseModel):
    """``status`` (and why not ok) for anyone; versions, uptime and workers only when the service is
    open or the caller sent a valid key."""

    status: Literal["ok", "unavailable"]
    error: str | None = Field(None, examples=["store_unavailable"], description="Set when status is not ok.")
    detail: str | None = Field(None, description="Why not ok (the cause only for an authenticated caller).")
    versions: dict[str, str] | None = None
    uptime_s: float | None = None
    workers: int | None = None
    running: int | None = None


class Capabilities(BaseModel):
    cloud_formats: list[str]
    mesh_formats: list[str]
    render_formats: list[str]
    render_modes: list[str]
    render_surfaces: list[str]
    limits: dict[str, int]
    parameters: dict[str, Any]
    max_wait_s: float
    auth: Literal["none", "bearer"]


class Sample(BaseModel):
    name: str
    format: str
    bytes: int
    description: str | None = None
    meta: dict[str, Any] = Field(default_factory=dict)
    url: str


class SampleList(BaseModel):
    items: list[Sample]


def error_responses(*codes: int) -> dict[int, dict]:
    """`responses=` entries documenting the error bodies a route may answer."""
    words = {400: "Bad request", 401: "Missing or unknown API key", 404: "Unknown reconstruction (or another key's)",
             409: "The reconstruction has not succeeded (yet)", 413: "Over a size limit (upload bytes or points)",
             415: "Unsupported cloud or output format", 422: "Invalid parameters, over a limit, or malformed cloud",
             500: "Internal error (the body gives the request id to quote; the cause is in the server log)",
             503: "Unavailable: a render/check past RECON_RENDER_TIMEOUT_S, or the job store is unhealthy",
             507: "The server's disk is full"}
    return {c: {"model": ErrorBody, "description": words.get(c, "Error")} for c in codes}


def iso(t: float | None) -> datetime | None:
    return None if t is None else datetime.fromtimestamp(t, tz=timezone.utc)
