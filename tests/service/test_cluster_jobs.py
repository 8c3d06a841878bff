"""Jobs over the local point limit run in tiles on a Dask cluster when one is configured
(RECON_DASK_SCHEDULER; issue 9)."""
from __future__ import annotations

from pathlib import Path

import pytest

from conftest import submit, wait_for

pytestmark = pytest.mark.slow

SAMPLE = Path(__file__).resolve().parents[2] / "sample_clouds" / "sphere_noisy.ply"


@pytest.fixture(scope="module")
def scheduler_address():
    from dask.distributed import Client

    from reconstruction.tiles import local_cluster

    cluster = local_cluster(2)
    with Client(cluster) as c:
        c.wait_for_workers(2, timeout=120)
    yield cluster.scheduler_address
    cluster.close()


def test_a_cloud_over_the_local_limit_runs_in_tiles_on_the_cluster(make_settings, scheduler_address):
    from fastapi.testclient import TestClient

    from service.main import create_app

    settings = make_settings(dask_scheduler=scheduler_address, max_points=5000)
    with TestClient(create_app(settings)) as client:
        r = submit(client, SAMPLE.read_bytes(), filename="sphere.ply")
        assert r.status_code == 202, r.text
        job = wait_for(client, r.json()["id"], timeout=600)
        assert job["status"] == "succeeded", job
        assert job["stats"]["tiles"] >= 2 and job["stats"]["watertight"]
        assert job["stats"]["points_in"] == 20000
        mesh = client.get(job["links"]["mesh"]["ply"])
        assert mesh.status_code == 200 and len(mesh.content) > 100_000
        # The upload is over the local limit: streamed from the file, the mesh streamed into the
        # job's directory (`assemble.stream_ply`) and served as written.
        assert len(mesh.content) == job["stats"]["mesh_bytes"]
        assert mesh.content.startswith(b"ply\n") and f"element face {job['stats']['triangles']}\n".encode() in mesh.content[:400]


def test_with_a_cluster_the_upload_limit_is_the_cluster_limit(make_settings, scheduler_address):
    from fastapi.testclient import TestClient

    from service.main import create_app

    settings = make_settings(dask_scheduler=scheduler_address, max_points=1000, cluster_max_points=10_000)
    with TestClient(create_app(settings)) as client:
        r = submit(client, SAMPLE.read_bytes(), filename="sphere.ply")
        assert r.status_code == 413, r.text
        body = r.json()
        assert body["limit"] == "RECON_CLUSTER_MAX_POINTS" and body["value"] == 20000


def test_without_a_cluster_the_local_limit_holds(make_settings):
    from fastapi.testclient import TestClient

    from service.main import create_app

    with TestClient(create_app(make_settings(max_points=5000))) as client:
        r = submit(client, SAMPLE.read_bytes(), filename="sphere.ply")
        assert r.status_code == 413, r.text
        assert r.json()["limit"] == "RECON_MAX_POINTS"


def _scheduler_tasks(address: str) -> tuple[int, int, int]:
    """(tasks the scheduler holds, tasks the workers are processing, clients connected besides this one)."""
    from dask.distributed import Client

    with Client(address, timeout=30) as c:
        tasks = c.run_on_scheduler(lambda dask_scheduler: len(dask_scheduler.tasks))
        processing = sum(len(v) for v in c.processing().values())
        clients = c.run_on_scheduler(lambda dask_scheduler: len(dask_scheduler.clients))
    return tasks, processing, clients - 2  # this client, and the scheduler's own 'fire-and-forget' one


def test_cancelling_a_tiled_job_drops_its_tasks_on_the_cluster(make_settings, scheduler_address):
    """DELETE of a running tiled job ends its worker process and with it its Dask client: the
    scheduler forgets the client's tasks and the workers stop processing them."""
    import time

    from fastapi.testclient import TestClient

    from service.main import create_app

    idle = _scheduler_tasks(scheduler_address)
    assert idle[0] == 0 and idle[1] == 0, idle
    settings = make_settings(dask_scheduler=scheduler_address, max_points=5000)
    with TestClient(create_app(settings)) as client:
        jid = submit(client, SAMPLE.read_bytes(), filename="sphere.ply").json()["id"]
        deadline = time.monotonic() + 300
        while True:  # running, with its tasks on the cluster
            job = client.get(f"/v1/reconstructions/{jid}").json()
            assert job["status"] in ("queued", "running"), job
            busy = _scheduler_tasks(scheduler_address)
            if job["status"] == "running" and busy[0] > 0:
                break
            assert time.monotonic() < deadline, (job, busy)
            time.sleep(0.2)
        assert client.delete(f"/v1/reconstructions/{jid}").status_code == 204
        assert client.get(f"/v1/reconstructions/{jid}").json()["status"] == "cancelled"
        deadline = time.monotonic() + 60
        while (now := _scheduler_tasks(scheduler_address)) != (0, 0, idle[2]):
            assert time.monotonic() < deadline, f"still on the cluster 60 s after the cancel: {now}"
            time.sleep(0.5)
