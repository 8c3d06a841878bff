# recon: the reconstruction service and its web page on the embedded default (SQLite + /data).
#   docker build -t recon .
#   docker run -p 8000:8000 -v recon-data:/data recon
# Same install steps as scripts/bootstrap.sh: the system libraries open3d needs, then the
# package installed into a virtual environment with pip (here non-editable).
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    VIRTUAL_ENV=/opt/venv \
    PATH=/opt/venv/bin:$PATH \
    RECON_DATA_DIR=/data \
    NUMBA_CACHE_DIR=/opt/recon-numba

# open3d's extension links against libusb-1.0, libudev, libEGL and libGL; libgomp for its
# OpenMP (the same list as scripts/bootstrap.sh; no Mesa drivers, no GL context is opened).
RUN apt-get update -qq \
    && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends \
        libusb-1.0-0 libudev1 libegl1 libgl1 libgomp1 \
    && rm -rf /var/lib/apt/lists/*

WORKDIR /app
RUN python -m venv "$VIRTUAL_ENV" && pip install -q --upgrade pip
# Dependencies first (cached layer), then the sources.
COPY pyproject.toml README.md ./
COPY reconstruction ./reconstruction
COPY service ./service
COPY sample_clouds ./sample_clouds
RUN pip install -q . \
    && python -c "import open3d, reconstruction, service.main"

RUN useradd --create-home --uid 10001 recon \
    && mkdir -p /data "$NUMBA_CACHE_DIR" \
    && chown recon:recon /data "$NUMBA_CACHE_DIR"
USER recon
# Compile every numba kernel into the image (as scripts/bootstrap.sh does; about 2-3 minutes
# on 2 cores), so the first job of a new container does not compile for minutes. Numba keys
# the cache by CPU: a host with another CPU model compiles again, once per container.
RUN recon warmup

# The installed package's sample_clouds/ default points into site-packages; use the copy here.
ENV RECON_SAMPLES_DIR=/app/sample_clouds
VOLUME ["/data"]
EXPOSE 8000
HEALTHCHECK --interval=30s --timeout=5s --start-period=30s --retries=3 \
    CMD python -c "import urllib.request, sys; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8000/v1/health', timeout=4).status == 200 else 1)"

CMD ["recon", "serve", "--host", "0.0.0.0", "--port", "8000"]
