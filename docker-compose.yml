# The service scaled out: the API, a Dask scheduler and two Dask workers, all from the one
# image (see the README, "Scaling out"). The workers and the API share the data volume: the
# tile store of a job (its scratch directory, RECON_SCRATCH) must be readable by every worker.
#
#   docker compose up --build          # API on http://localhost:8000, dashboard-free cluster
#   docker compose up --scale worker=4 # more workers
#
# Jobs of more than RECON_MAX_POINTS points (default 2M) run in tiles on the cluster; uploads
# of up to RECON_CLUSTER_MAX_POINTS (default 100M) are taken.
services:
  api:
    build: .
    image: recon:latest
    ports: ["8000:8000"]
    environment:
      RECON_DASK_SCHEDULER: tcp://scheduler:8786
      RECON_SCRATCH: /data/scratch
      RECON_MAX_UPLOAD_BYTES: "4294967296"
    volumes: ["recon-data:/data"]
    depends_on: [scheduler, worker]

  scheduler:
    image: recon:latest
    command: ["dask", "scheduler", "--host", "0.0.0.0", "--port", "8786", "--no-dashboard"]
    expose: ["8786"]
    healthcheck:
      disable: true

  worker:
    image: recon:latest
    # One single-threaded worker process per container (numba's threads too), so a tile's peak
    # memory (~1.5 GB for 1M points) is what each container needs.
    command: ["dask", "worker", "tcp://scheduler:8786", "--nworkers", "1", "--nthreads", "1", "--no-dashboard",
              "--memory-limit", "4GiB"]
    environment:
      NUMBA_NUM_THREADS: "1"
    volumes: ["recon-data:/data"]
    depends_on: [scheduler]
    deploy:
      replicas: 2
    healthcheck:
      disable: true

volumes:
  recon-data:
