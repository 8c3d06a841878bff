"""Prometheus metrics (prometheus_client, one registry per app): buckets against brute force, the
exposition a parser reads back, content negotiation, and who may scrape /metrics."""
from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import prometheus_client
import pytest
from fastapi.testclient import TestClient
from prometheus_client.parser import text_string_to_metric_families

from service.main import create_app
from service.metrics import Metrics

A = {"Authorization": "Bearer key-a"}
TOKEN = {"Authorization": "Bearer scrape-me"}
COUNTS = {"queued": 1, "running": 0, "succeeded": 1, "failed": 0, "cancelled": 0}


def _samples(text: str) -> dict[tuple, float]:
    """{(sample name, sorted label items): value}, read by prometheus_client's own parser."""
    return {(s.name, tuple(sorted(s.labels.items()))): s.value
            for fam in text_string_to_metric_families(text) for s in fam.samples}


def _row(seconds: float, status="succeeded", timings=None):
    return SimpleNamespace(started_at=100.0, finished_at=100.0 + seconds, status=status, timings=timings or {})


def test_histogram_buckets_are_cumulative_counts_of_values_at_most_le():
    rng = np.random.default_rng(0)
    values = np.concatenate([rng.exponential(30.0, 200), [0.5, 1.0, 2.0, 1800.0]])  # some exactly on a bound
    m = Metrics()
    for v in values:
        m.observe_job(_row(float(v)))
    s = _samples(m.render(COUNTS, 0))
    buckets = (0.5, 1, 2, 5, 10, 20, 30, 60, 120, 300, 600, 1800)
    for le in buckets:
        key = ("recon_job_duration_seconds_bucket", (("le", repr(float(le))), ("status", "succeeded")))
        assert s[key] == np.sum(values <= le), le
    inf = ("recon_job_duration_seconds_bucket", (("le", "+Inf"), ("status", "succeeded")))
    assert s[inf] == len(values) == s[("recon_job_duration_seconds_count", (("status", "succeeded"),))]
    assert math.isclose(s[("recon_job_duration_seconds_sum", (("status", "succeeded"),))], values.sum(),
                        rel_tol=1e-9)


def test_metrics_text_has_types_helps_and_escaped_labels():
    m = Metrics()
    m.count_upload(100)
    m.count_upload(50)
    m.count_rejected('bad "quote"')
    m.observe_job(_row(3.5, timings={"graph": 0.2, "total": 3.5, "note": "x", "flag": True}))
    text = m.render(COUNTS, 2, store_healthy=True)
    s = _samples(text)
    assert s[("recon_upload_bytes_total", ())] == 150 and s[("recon_uploads_total", ())] == 2
    assert s[("recon_jobs", (("state", "queued"),))] == 1
    assert s[("recon_worker_processes", ())] == 2 and s[("recon_store_healthy", ())] == 1
    assert s[("recon_uploads_rejected_total", (("reason", 'bad "quote"'),))] == 1
    assert 'recon_uploads_rejected_total{reason="bad \\"quote\\""} 1.0' in text
    assert s[("recon_job_duration_seconds_sum", (("status", "succeeded"),))] == 3.5
    assert s[("recon_job_duration_seconds_bucket", (("le", "2.0"), ("status", "succeeded")))] == 0
    assert s[("recon_job_duration_seconds_bucket", (("le", "5.0"), ("status", "succeeded")))] == 1
    assert s[("recon_stage_duration_seconds_count", (("stage", "graph"),))] == 1
    assert not any(dict(labels).get("stage") in ("total", "note", "flag") for _, labels in s)
    for name, kind in (("recon_jobs", "gauge"), ("recon_upload_bytes_total", "counter"),
                       ("recon_job_duration_seconds", "histogram"), ("recon_stage_duration_seconds", "histogram")):
        assert f"# TYPE {name} {kind}" in text and f"# HELP {name} " in text
    assert text.endswith("\n")


def test_each_metrics_has_its_own_registry():
    a, b = Metrics(), Metrics()  # a second app in the process must not clash or share counts
    a.count_upload(7)
    assert isinstance(a.registry, prometheus_client.CollectorRegistry) and a.registry is not b.registry
    assert _samples(b.render(COUNTS, 0))[("recon_upload_bytes_total", ())] == 0
    assert not any(f.name.startswith("recon_") for f in prometheus_client.REGISTRY.collect())


def test_an_unreadable_store_drops_the_job_gauges_and_says_so():
    s = _samples(Metrics().render(None, 0, store_healthy=False))
    assert s[("recon_store_healthy", ())] == 0 and not any(name == "recon_jobs" for name, _ in s)


# -- /metrics over HTTP ------------------------------------------------------------------------
def test_an_open_service_serves_text_0_0_4_or_openmetrics_on_request(client):
    r = client.get("/metrics")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/plain; version=0.0.4")
    s = _samples(r.text)
    assert s[("recon_jobs", (("state", "queued"),))] == 0 and s[("recon_store_healthy", ())] == 1
    r = client.get("/metrics", headers={"Accept": "application/openmetrics-text; version=1.0.0"})
    assert r.status_code == 200 and r.headers["content-type"].startswith("application/openmetrics-text")
    assert r.text.endswith("# EOF\n")


def test_with_keys_metrics_need_a_key(make_settings):
    with TestClient(create_app(make_settings(api_keys="key-a"))) as c:
        for headers in (None, {"Authorization": "Bearer nope"}):
            r = c.get("/metrics", headers=headers)
            assert r.status_code == 401 and r.json()["error"] == "unauthorized", headers
            assert r.headers["www-authenticate"].startswith('Bearer realm="recon"')
            assert "recon_" not in r.text
        r = c.get("/metrics", headers=A)
        assert r.status_code == 200 and "recon_jobs" in r.text


@pytest.mark.parametrize("keys", ["", "key-a"])
def test_a_metrics_token_is_the_only_way_in_when_set(make_settings, keys):
    with TestClient(create_app(make_settings(api_keys=keys, metrics_token="scrape-me"))) as c:
        for headers in (None, A, {"Authorization": "Bearer scrape-me-not"}):
            r = c.get("/metrics", headers=headers)
            assert r.status_code == 401, headers
            assert r.headers["www-authenticate"].startswith('Bearer realm="recon"')
            assert "RECON_METRICS_TOKEN" in r.json()["detail"]
        r = c.get("/metrics", headers=TOKEN)
        assert r.status_code == 200 and "recon_jobs" in r.text
