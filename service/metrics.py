"""Prometheus metrics of one service instance, kept and exposed with `prometheus_client`.

Each `Metrics` has its own `CollectorRegistry` (never the process-global one: tests build
many apps in one process). Counters and histograms count as things happen; the job-state
and worker gauges are read at scrape time (`render` / `exposition` take them as arguments).
"""
from __future__ import annotations

import threading

from prometheus_client import CollectorRegistry, Counter, Histogram
from prometheus_client.core import GaugeMetricFamily
from prometheus_client.exposition import CONTENT_TYPE_PLAIN_0_0_4, choose_encoder, generate_latest

__all__ = ["Metrics", "CONTENT_TYPE"]

#: The text format 0.0.4 every Prometheus understands; answered unless the scraper asks otherwise.
CONTENT_TYPE = CONTENT_TYPE_PLAIN_0_0_4

_JOB_BUCKETS = (0.5, 1, 2, 5, 10, 20, 30, 60, 120, 300, 600, 1800)
_STAGE_BUCKETS = (0.01, 0.05, 0.1, 0.25, 0.5, 1, 2, 5, 10, 30, 60, 300)


class _ScrapeGauges:
    """A collector of the values passed to one scrape: jobs by state, worker processes, store health."""

    def __init__(self):
        self.counts: dict[str, int] | None = None
        self.running_workers = 0
        self.store_healthy: bool | None = None

    def describe(self):
        return []  # nothing to check for clashes; keeps register() from collecting

    def collect(self):
        if self.counts is not None:
            jobs = GaugeMetricFamily("recon_jobs", "Jobs in the database by state.", labels=["state"])
            for state, n in self.counts.items():
                jobs.add_metric([state], n)
            yield jobs
        yield GaugeMetricFamily("recon_worker_processes", "Worker processes running now.",
                                value=self.running_workers)
        if self.store_healthy is not None:
            yield GaugeMetricFamily("recon_store_healthy",
                                    "1 when the job database passed its last check, 0 when it is unavailable.",
                                    value=1 if self.store_healthy else 0)


class Metrics:
    """The service's counters and histograms (process-local; they restart at zero with the server)."""

    def __init__(self):
        self.registry = CollectorRegistry(auto_describe=True)
        r = self.registry
        self.upload_bytes = Counter("recon_upload_bytes", "Bytes of accepted cloud uploads.", registry=r)
        self.uploads = Counter("recon_uploads", "Accepted cloud uploads.", registry=r)
        self.rejected = Counter("recon_uploads_rejected", "Rejected uploads by reason.", ["reason"], registry=r)
        self.job_duration = Histogram("recon_job_duration_seconds",
                                      "Wall time of finished reconstructions, from start to finish.",
                                      ["status"], buckets=_JOB_BUCKETS, registry=r)
        self.stage_duration = Histogram("recon_stage_duration_seconds",
                                        "Wall time of each pipeline stage of finished reconstructions.",
                                        ["stage"], buckets=_STAGE_BUCKETS, registry=r)
        self._scrape = _ScrapeGauges()
        r.register(self._scrape)
        self._scrape_lock = threading.Lock()  # one scrape at a time sets and reads the gauges

    def count_upload(self, nbytes: int) -> None:
        self.upload_bytes.inc(int(nbytes))
        self.uploads.inc()

    def count_rejected(self, reason: str) -> None:
        self.rejected.labels(reason=str(reason)).inc()

    def observe_job(self, row) -> None:
        """Record a finished job's duration (by status) and its stage timings (``total`` excluded)."""
        if row.started_at is not None and row.finished_at is not None:
            self.job_duration.labels(status=row.status).observe(max(0.0, row.finished_at - row.started_at))
        for stage, sec in (row.timings or {}).items():
            if stage != "total" and isinstance(sec, (int, float)) and not isinstance(sec, bool):
                self.stage_duration.labels(stage=stage).observe(float(sec))

    def exposition(self, counts: dict[str, int] | None, running_workers: int, *, accept: str = "",
                   store_healthy: bool | None = None) -> tuple[bytes, str]:
        """(body, content type) of a scrape, in the format the ``Accept`` header asks for.

        `counts` are jobs by state (read from the database at scrape time; None when it
        could not be read), `running_workers` the worker processes alive now.
        """
        encoder, content_type = choose_encoder(accept)
        with self._scrape_lock:
            self._scrape.counts = None if counts is None else dict(counts)
            self._scrape.running_workers = int(running_workers)
            self._scrape.store_healthy = store_healthy
            return encoder(self.registry), content_type

    def render(self, counts: dict[str, int] | None, running_workers: int, *,
               store_healthy: bool | None = None) -> str:
        """The text exposition (format 0.0.4) of a scrape; see `exposition`."""
        with self._scrape_lock:
            self._scrape.counts = None if counts is None else dict(counts)
            self._scrape.running_workers = int(running_workers)
            self._scrape.store_healthy = store_healthy
            return generate_latest(self.registry).decode()
