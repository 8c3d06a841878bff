"""Prometheus metrics, written by hand in the text exposition format (version 0.0.4)."""
from __future__ import annotations

import bisect
import math
import threading

__all__ = ["Metrics", "Histogram", "CONTENT_TYPE"]

CONTENT_TYPE = "text/plain; version=0.0.4; charset=utf-8"

_JOB_BUCKETS = (0.5, 1, 2, 5, 10, 20, 30, 60, 120, 300, 600, 1800)
_STAGE_BUCKETS = (0.01, 0.05, 0.1, 0.25, 0.5, 1, 2, 5, 10, 30, 60, 300)


def _fmt(v: float) -> str:
    if v == math.inf:
        return "+Inf"
    if float(v).is_integer():
        return str(int(v))
    return repr(float(v))


def _labels(d: dict) -> str:
    if not d:
        return ""
    esc = lambda s: str(s).replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n")  # noqa: E731
    return "{" + ",".join(f'{k}="{esc(v)}"' for k, v in d.items()) + "}"


class Histogram:
    """Cumulative-bucket histogram per label set."""

    def __init__(self, name: str, help: str, buckets, label: str | None = None):
        self.name, self.help, self.label = name, help, label
        self.buckets = tuple(sorted(buckets))
        self._series: dict[str, list] = {}

    def observe(self, value: float, label_value: str | None = None) -> None:
        s = self._series.setdefault(label_value, [[0] * (len(self.buckets) + 1), 0.0, 0])
        s[0][bisect.bisect_left(self.buckets, value)] += 1
        s[1] += float(value)
        s[2] += 1

    def lines(self) -> list[str]:
        out = [f"# HELP {self.name} {self.help}", f"# TYPE {self.name} histogram"]
        for lv, (counts, total, n) in sorted(self._series.items(), key=lambda kv: str(kv[0])):
            base = {self.label: lv} if self.label else {}
            acc = 0
            for le, c in zip((*self.buckets, math.inf), counts):
                acc += c
                out.append(f"{self.name}_bucket{_labels({**base, 'le': _fmt(le)})} {acc}")
            out.append(f"{self.name}_sum{_labels(base)} {_fmt(total)}")
            out.append(f"{self.name}_count{_labels(base)} {n}")
        return out


class Metrics:
    """The service's counters and histograms (process-local; they restart at zero with the server)."""

    def __init__(self):
        self._lock = threading.Lock()
        self.upload_bytes = 0
        self.uploads = 0
        self.rejected: dict[str, int] = {}
        self.job_duration = Histogram("recon_job_duration_seconds",
                                      "Wall time of finished reconstructions, from start to finish.",
                                      _JOB_BUCKETS, label="status")
        self.stage_duration = Histogram("recon_stage_duration_seconds",
                                        "Wall time of each pipeline stage of finished reconstructions.",
                                        _STAGE_BUCKETS, label="stage")

    def count_upload(self, nbytes: int) -> None:
        with self._lock:
            self.upload_bytes += int(nbytes)
            self.uploads += 1

    def count_rejected(self, reason: str) -> None:
        with self._lock:
            self.rejected[reason] = self.rejected.get(reason, 0) + 1

    def observe_job(self, row) -> None:
        with self._lock:
            if row.started_at is not None and row.finished_at is not None:
                self.job_duration.observe(max(0.0, row.finished_at - row.started_at), row.status)
            for stage, sec in (row.timings or {}).items():
                if stage != "total" and isinstance(sec, (int, float)):
                    self.stage_duration.observe(float(sec), stage)

    def render(self, counts: dict[str, int], running_workers: int) -> str:
        """The exposition text; `counts` are jobs by state (read from the database at scrape time)."""
        lines = ["# HELP recon_jobs Jobs in the database by state.", "# TYPE recon_jobs gauge"]
        lines += [f"recon_jobs{_labels({'state': s})} {n}" for s, n in counts.items()]
        lines += ["# HELP recon_worker_processes Worker processes running now.",
                  "# TYPE recon_worker_processes gauge", f"recon_worker_processes {running_workers}"]
        with self._lock:
            lines += ["# HELP recon_upload_bytes_total Bytes of accepted cloud uploads.",
                      "# TYPE recon_upload_bytes_total counter", f"recon_upload_bytes_total {self.upload_bytes}",
                      "# HELP recon_uploads_total Accepted cloud uploads.",
                      "# TYPE recon_uploads_total counter", f"recon_uploads_total {self.uploads}",
                      "# HELP recon_uploads_rejected_total Rejected uploads by reason.",
                      "# TYPE recon_uploads_rejected_total counter"]
            lines += [f"recon_uploads_rejected_total{_labels({'reason': r})} {n}"
                      for r, n in sorted(self.rejected.items())]
            lines += self.job_duration.lines() + self.stage_duration.lines()
        return "\n".join(lines) + "\n"
