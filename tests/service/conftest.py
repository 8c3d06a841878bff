"""Fixtures of the service tests: settings on a temporary data directory, a TestClient, tiny clouds."""
from __future__ import annotations

import time

import pytest
from fastapi.testclient import TestClient

from service.main import create_app
from service.settings import Settings

from service_clouds import ply_ascii, sphere_cloud


@pytest.fixture
def make_settings(tmp_path):
    """make(**overrides) -> Settings on a temporary data directory; the workers run the real library."""

    def make(**kw):
        base = dict(data_dir=tmp_path / "data", samples_dir=tmp_path / "samples", workers=1,
                    sweep_interval_s=3600.0, start_method="forkserver")
        base.update(kw)
        return Settings(**base)

    return make


@pytest.fixture
def settings(make_settings):
    return make_settings()


@pytest.fixture
def client(settings):
    with TestClient(create_app(settings)) as c:
        yield c


@pytest.fixture(scope="session")
def sphere_ply() -> bytes:
    p, n = sphere_cloud(1500, rng=1)
    return ply_ascii(p, n)


def wait_for(client, job_id, *, statuses=("succeeded", "failed", "cancelled"), timeout=60.0, headers=None):
    """Poll GET /v1/reconstructions/{id} until its status is one of `statuses`; return the job.

    The kernels are compiled before the first test (tests/conftest.py runs the warm-up if
    the set-up did not), so a job of the real library here takes seconds: `timeout` allows
    for a loaded machine, never for compiling.
    """
    deadline = time.monotonic() + timeout
    while True:
        r = client.get(f"/v1/reconstructions/{job_id}", headers=headers)
        assert r.status_code == 200, r.text
        job = r.json()
        if job["status"] in statuses:
            return job
        if time.monotonic() > deadline:
            raise AssertionError(f"job {job_id} still {job['status']} after {timeout} s: {job}")
        time.sleep(0.05)


def submit(client, data: bytes, *, filename="cloud.ply", params=None, headers=None, **form):
    files = {"cloud": (filename, data, "application/octet-stream")}
    return client.post("/v1/reconstructions", files=files, data=form or None, params=params, headers=headers)
