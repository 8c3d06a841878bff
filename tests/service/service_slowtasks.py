"""Tasks for the helper-pool tests (service.offload.Offload(tasks="service_slowtasks"))."""
from __future__ import annotations

import os
import time


def sleep(cache, seconds: float) -> int:
    time.sleep(seconds)
    return os.getpid()


def pid(cache) -> int:
    return os.getpid()


def crash(cache) -> None:
    os._exit(7)


def cached(cache, key: str) -> int:
    cache.get_or_build(key, lambda: key)
    return cache.misses
