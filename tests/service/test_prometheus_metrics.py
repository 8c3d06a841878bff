"""Hand-written Prometheus exposition: cumulative buckets, sums and counts against brute force."""
from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np

from service.metrics import Histogram, Metrics


def _samples(text: str) -> dict[str, float]:
    out = {}
    for line in text.splitlines():
        if line and not line.startswith("#"):
            key, value = line.rsplit(" ", 1)
            out[key] = float(value.replace("+Inf", "inf"))
    return out


def test_histogram_buckets_are_cumulative_counts_of_values_at_most_le():
    rng = np.random.default_rng(0)
    values = np.concatenate([rng.exponential(3.0, 200), [0.5, 1.0, 2.0]])  # some exactly on a bound
    buckets = (0.5, 1, 2, 5, 10)
    h = Histogram("x_seconds", "help", buckets, label="kind")
    for v in values:
        h.observe(float(v), "a")
    s = _samples("\n".join(h.lines()))
    for le in buckets:
        assert s[f'x_seconds_bucket{{kind="a",le="{le if le != int(le) else int(le)}"}}'] == np.sum(values <= le)
    assert s['x_seconds_bucket{kind="a",le="+Inf"}'] == len(values) == s['x_seconds_count{kind="a"}']
    assert math.isclose(s['x_seconds_sum{kind="a"}'], values.sum(), rel_tol=1e-12)


def test_metrics_text_has_types_helps_and_escaped_labels():
    m = Metrics()
    m.count_upload(100)
    m.count_upload(50)
    m.count_rejected('bad "quote"')
    row = SimpleNamespace(started_at=10.0, finished_at=13.5, status="succeeded",
                          timings={"graph": 0.2, "total": 3.5, "note": "x"})
    m.observe_job(row)
    text = m.render({"queued": 1, "running": 0, "succeeded": 1, "failed": 0, "cancelled": 0}, 0)
    s = _samples(text)
    assert s["recon_upload_bytes_total"] == 150 and s["recon_uploads_total"] == 2
    assert s['recon_jobs{state="queued"}'] == 1
    assert s['recon_uploads_rejected_total{reason="bad \\"quote\\""}'] == 1
    assert s['recon_job_duration_seconds_sum{status="succeeded"}'] == 3.5
    assert s['recon_job_duration_seconds_bucket{status="succeeded",le="2"}'] == 0
    assert s['recon_job_duration_seconds_bucket{status="succeeded",le="5"}'] == 1
    assert s['recon_stage_duration_seconds_count{stage="graph"}'] == 1
    assert not any('stage="total"' in k or 'stage="note"' in k for k in s)
    for name, kind in (("recon_jobs", "gauge"), ("recon_upload_bytes_total", "counter"),
                       ("recon_job_duration_seconds", "histogram"), ("recon_stage_duration_seconds", "histogram")):
        assert f"# TYPE {name} {kind}" in text and f"# HELP {name} " in text
    assert text.endswith("\n")
