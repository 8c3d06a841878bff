"""What one running app holds: settings, job store, data directory, supervisor, metrics, helper processes."""
from __future__ import annotations

import time
from dataclasses import dataclass, field

from .files import DataDir
from .metrics import Metrics
from .offload import Offload
from .settings import Settings
from .store import JobStore
from .supervisor import Supervisor

__all__ = ["ServiceState"]


@dataclass
class ServiceState:
    settings: Settings
    store: JobStore
    data: DataDir
    supervisor: Supervisor
    metrics: Metrics
    offload: Offload  #: renders, mesh conversions, error pictures
    checks: Offload  #: upload checks, in a helper of their own: an upload never waits behind a render
    started: float = field(default_factory=time.time)

    @classmethod
    def from_settings(cls, settings: Settings) -> "ServiceState":
        data = DataDir(settings.data_dir)
        store = JobStore(settings.db_path)
        metrics = Metrics()
        sup = Supervisor(store, data, workers=settings.workers, max_resolution=settings.max_resolution,
                         retention_hours=settings.retention_hours, sweep_interval_s=settings.sweep_interval_s,
                         start_method=settings.start_method, metrics=metrics,
                         job_timeout_s=settings.job_timeout_s, scheduler=settings.dask_scheduler,
                         local_points=settings.max_points)
        offload = Offload(settings.render_workers, start_method=settings.start_method,
                          timeout_s=settings.render_timeout_s, cache_size=settings.render_cache_size)
        checks = Offload(1, start_method=settings.start_method, timeout_s=settings.render_timeout_s, cache_size=1)
        return cls(settings, store, data, sup, metrics, offload, checks)
