"""Service settings: pydantic-settings read from RECON_* environment variables."""
from __future__ import annotations

from functools import lru_cache
from pathlib import Path
from typing import Annotated, Literal

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

__all__ = ["Settings", "get_settings", "LIMIT_NAMES"]

_REPO = Path(__file__).resolve().parent.parent

#: Environment name of each limit, as named in error bodies and /v1/capabilities.
LIMIT_NAMES = {
    "max_upload_bytes": "RECON_MAX_UPLOAD_BYTES",
    "max_points": "RECON_MAX_POINTS",
    "cluster_max_points": "RECON_CLUSTER_MAX_POINTS",
    "max_resolution": "RECON_MAX_RESOLUTION",
    "max_render_pixels": "RECON_MAX_RENDER_PIXELS",
}


class Settings(BaseSettings):
    """Everything the service reads from its environment (prefix ``RECON_``).

    Parameters
    ----------
    data_dir : path
        Uploads, results and the SQLite job database (``jobs.sqlite3``). Default ``./data``.
    workers : int
        Reconstructions run at once, one worker process each (default 1, range 1-64);
        the others wait in creation order.
    max_upload_bytes : int
        Largest request body accepted, in bytes (default 64 MiB): the whole upload, multipart
        framing and form fields included; counted while streaming.
    max_points : int
        Largest point count accepted (default 2 000 000).
    max_resolution : int
        Largest marching-cubes grid resolution a job may ask for (default 512).
    max_render_pixels : int
        Largest width * height of a render (default 4 194 304 = 2048^2).
    api_keys : comma-separated list
        When set, every /v1 call needs ``Authorization: Bearer <key>`` and a key sees only
        its own jobs. Empty (default): the service is open.
    retention_hours : float
        Finished jobs and their files are deleted this long after they finish (default 72).
    sweep_interval_s : float
        How often the retention sweep runs, in seconds (default 60).
    samples_dir : path
        Sample clouds offered by /v1/samples (default: the repository's ``sample_clouds/``).
    start_method : {"forkserver", "spawn", "fork"}
        multiprocessing start method of the worker processes (default "forkserver": a clean,
        pre-imported parent to fork from).
    render_cache_size : int
        Jobs whose loaded mesh / rebuilt MLS field are kept in memory for renders, per render
        process (default 4).
    render_workers : int
        Processes that ray-cast renders, convert meshes and draw error pictures, so the web process
        never builds a field (default 1); uploads are checked (parsed) by one more process of their
        own, so an upload never waits behind a render.
    render_timeout_s : float
        A render (or the check of an upload) still running after this many seconds is stopped and
        answered 503 `render_timeout` (default 60); a client that disconnects stops its render too.
    job_timeout_s : float
        A reconstruction still running this many seconds after it started is killed and marked
        failed, naming this limit (default 3600).
    header_timeout_s : float
        A connection that has not sent its complete request headers this many seconds after it
        opened (or after its previous response) is closed (default 10).
    body_timeout_s : float
        An upload that sends no byte for this many seconds is dropped with 408 (default 30).
    metrics_token : str
        When set, `/metrics` needs `Authorization: Bearer <token>`; when unset and RECON_API_KEYS is
        set, any API key opens it. Empty with no keys: `/metrics` is open.
    dask_scheduler : str
        Address of a Dask scheduler (`tcp://host:8786`, started with `dask scheduler`, its workers
        with `dask worker`). When set, a cloud of more than `RECON_MAX_POINTS` points is
        reconstructed in tiles on that cluster (streamed from the upload), and uploads of up to
        `RECON_CLUSTER_MAX_POINTS` points are taken. Unset (default): every job runs in one local
        process and `RECON_MAX_POINTS` is the limit.
    cluster_max_points : int
        The point limit of an upload when `RECON_DASK_SCHEDULER` is set (default 100000000).
    """

    model_config = SettingsConfigDict(env_prefix="RECON_", extra="ignore")

    data_dir: Path = Path("data")
    workers: int = Field(1, ge=1, le=64)
    max_upload_bytes: int = Field(64 * 1024 * 1024, ge=1)
    max_points: int = Field(2_000_000, ge=1)
    max_resolution: int = Field(512, ge=16)
    max_render_pixels: int = Field(2048 * 2048, ge=1)
    api_keys: Annotated[list[str], NoDecode] = Field(default_factory=list)
    retention_hours: float = Field(72.0, gt=0)
    sweep_interval_s: float = Field(60.0, gt=0)
    samples_dir: Path = _REPO / "sample_clouds"
    start_method: Literal["forkserver", "spawn", "fork"] = "forkserver"
    render_cache_size: int = Field(4, ge=1, le=256)
    render_workers: int = Field(1, ge=1, le=16)
    render_timeout_s: float = Field(60.0, gt=0)
    job_timeout_s: float = Field(3600.0, gt=0)
    header_timeout_s: float = Field(10.0, gt=0)
    body_timeout_s: float = Field(30.0, gt=0)
    metrics_token: str = ""
    dask_scheduler: str = ""
    cluster_max_points: int = Field(100_000_000, ge=1)

    @field_validator("api_keys", mode="before")
    @classmethod
    def _split_keys(cls, v):
        if v is None:
            return []
        if isinstance(v, str):
            return [k.strip() for k in v.split(",") if k.strip()]
        return list(v)

    @property
    def db_path(self) -> Path:
        return self.data_dir / "jobs.sqlite3"

    @property
    def point_limit(self) -> int:
        """The most points an upload may have: RECON_CLUSTER_MAX_POINTS with a cluster, else
        RECON_MAX_POINTS."""
        return self.cluster_max_points if self.dask_scheduler else self.max_points

    def limits(self) -> dict[str, int]:
        """The limits by their environment names."""
        return {env: int(getattr(self, attr)) for attr, env in LIMIT_NAMES.items()}


def settings_table() -> str:
    """The README's table of every RECON_* variable: name, default, allowed values, meaning
    (from the fields and the `Settings` docstring; tests/test_readme.py checks the README
    holds exactly this)."""
    import inspect
    import re

    doc = inspect.cleandoc(Settings.__doc__ or "")
    words = {}
    for m in re.finditer(r"^(\w+) : [^\n]*\n((?:    [^\n]*\n?)+)", doc, flags=re.M):
        words[m.group(1)] = " ".join(m.group(2).split())
    rows = ["| variable | default | allowed | meaning |", "|---|---|---|---|"]
    for name, f in Settings.model_fields.items():
        default = f.default_factory() if f.default_factory is not None else f.default
        if isinstance(default, Path):
            default = "the repository's sample_clouds/" if name == "samples_dir" else str(default)
        elif isinstance(default, list):
            default = "(empty)"
        bounds = [f"{op} {getattr(c, attr)}" for c in f.metadata for op, attr in
                  ((">=", "ge"), (">", "gt"), ("<=", "le"), ("<", "lt")) if getattr(c, attr, None) is not None]
        kind = f.annotation
        allowed = ", ".join(bounds) or (" / ".join(getattr(kind, "__args__", ())) if "Literal" in str(kind) else "")
        meaning = words.get(name, "").replace("``", "`")
        rows.append(f"| `RECON_{name.upper()}` | {default} | {allowed} | {meaning} |")
    return "\n".join(rows)


@lru_cache(maxsize=1)
def get_settings() -> Settings:
    """The process-wide settings (a FastAPI dependency; tests override it)."""
    return Settings()
