"""What one running app holds: settings, job store, data directory, supervisor, metrics, render cache."""
from __future__ import annotations

import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, field

from .files import DataDir
from .metrics import Metrics
from .settings import Settings
from .store import JobStore
from .supervisor import Supervisor

__all__ = ["ServiceState", "LRUCache"]


class LRUCache:
    """A small thread-safe least-recently-used map; `get_or_build` builds outside the lock.

    Two concurrent misses on one key may both build; the second result replaces the first.
    """

    def __init__(self, size: int):
        self.size = int(size)
        self._d: OrderedDict = OrderedDict()
        self._lock = threading.Lock()
        self.hits = self.misses = 0

    def get_or_build(self, key, build):
        with self._lock:
            if key in self._d:
                self._d.move_to_end(key)
                self.hits += 1
                return self._d[key]
            self.misses += 1
        value = build()
        with self._lock:
            self._d[key] = value
            self._d.move_to_end(key)
            while len(self._d) > self.size:
                self._d.popitem(last=False)
        return value

    def drop(self, predicate) -> None:
        with self._lock:
            for k in [k for k in self._d if predicate(k)]:
                del self._d[k]

    def __len__(self) -> int:
        return len(self._d)


@dataclass
class ServiceState:
    settings: Settings
    store: JobStore
    data: DataDir
    supervisor: Supervisor
    metrics: Metrics
    cache: LRUCache
    started: float = field(default_factory=time.time)

    @classmethod
    def from_settings(cls, settings: Settings) -> "ServiceState":
        data = DataDir(settings.data_dir)
        store = JobStore(settings.db_path)
        metrics = Metrics()
        cache = LRUCache(settings.render_cache_size)
        sup = Supervisor(store, data, workers=settings.workers, max_resolution=settings.max_resolution,
                         retention_hours=settings.retention_hours, sweep_interval_s=settings.sweep_interval_s,
                         start_method=settings.start_method, metrics=metrics,
                         on_delete=lambda jid: cache.drop(lambda k: k[0] == jid))
        return cls(settings, store, data, sup, metrics, cache)

    def forget(self, job_id: str) -> None:
        """Drop cached renders of a job (deleted or expired)."""
        self.cache.drop(lambda k: k[0] == job_id)
