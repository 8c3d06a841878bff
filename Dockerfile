# recon: the reconstruction service and its web page on the embedded default (SQLite + /data).
#   docker build -t recon .
#   docker run -p 8000:8000 -v recon-data:/data recon
# scripts/docker-smoke builds and runs it end to end (docker, or buildah without a daemon).
# Same install steps as scripts/bootstrap.sh: the system libraries open3d needs, then the
# package installed into a virtual environment with pip (here non-editable), then the numba
# kernels compiled into the image.
#
# BASE: any Debian bookworm with python3 (3.11) and its venv module. The default is the
# official Python image; `debian:bookworm-slim` + `apt-get install python3 python3-venv` (what
# scripts/docker-smoke builds with debootstrap where no image can be pulled) works the same.
ARG BASE=python:3.11-slim
FROM ${BASE}

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    VIRTUAL_ENV=/opt/venv \
    PATH=/opt/venv/bin:$PATH \
    RECON_DATA_DIR=/data \
    NUMBA_CACHE_DIR=/opt/recon-numba

# The system libraries of the wheels (the same list as SYSTEM_LIBS in scripts/bootstrap.sh,
# checked by tests/test_deploy.py against `ldd` of the installed wheels): open3d's libOpen3D.so
# needs libEGL, libGL, libX11, libudev, libusb-1.0 and libidn2; numba's OpenMP threading layer
# needs libgomp. Debian's libegl1/libgl1 bring Mesa's software renderer (llvmpipe) with them,
# which the error picture (pyvista/VTK off-screen, EGL without a display) renders with. No X
# server, no desktop packages (--no-install-recommends).
RUN apt-get update -qq \
    && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends \
        libegl1 libgl1 libx11-6 libusb-1.0-0 libudev1 libidn2-0 libgomp1 \
    && rm -rf /var/lib/apt/lists/* /var/cache/apt/archives/*.deb

RUN python3 -m venv "$VIRTUAL_ENV" && pip install -q --upgrade pip
# Dependencies and package from a copy of the sources that is removed again: the service runs
# the installed package only (the numba cache is keyed by the kernels' file paths, so nothing
# may import a second copy of them from the working directory).
WORKDIR /app
COPY pyproject.toml README.md /tmp/src/
COPY reconstruction /tmp/src/reconstruction
COPY service /tmp/src/service
# (The import check uses a throwaway numba cache: importing the package creates numba's cache
# folders, which must not be root's in the image's cache.)
RUN pip install -q /tmp/src \
    && rm -rf /tmp/src \
    && NUMBA_CACHE_DIR=/tmp/numba-check python -c "import open3d, reconstruction, service.main" \
    && rm -rf /tmp/numba-check
COPY sample_clouds ./sample_clouds

# The user the service runs as; group 0 may write the cache and /data too, so a runtime that
# starts the container under another uid in group root (OpenShift) still finds both usable.
RUN useradd --create-home --uid 10001 --gid 0 recon \
    && mkdir -p /data "$NUMBA_CACHE_DIR" \
    && chown -R recon:0 /data "$NUMBA_CACHE_DIR" \
    && chmod 2775 /data "$NUMBA_CACHE_DIR"
USER 10001
# Compile every numba kernel into the image (as scripts/bootstrap.sh does; minutes on 2 cores),
# as the user that serves, into NUMBA_CACHE_DIR (set above, so the service reads the same
# folder), so the first job of a new container loads them instead of compiling. Numba keys
# the cache by CPU: a host with another CPU model compiles again, once per container.
RUN recon warmup \
    && chmod -R g=u "$NUMBA_CACHE_DIR"

# The installed package's sample_clouds/ default points into site-packages; use the copy here.
ENV RECON_SAMPLES_DIR=/app/sample_clouds
VOLUME ["/data"]
EXPOSE 8000
HEALTHCHECK --interval=30s --timeout=5s --start-period=30s --retries=3 \
    CMD python -c "import urllib.request, sys; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8000/v1/health', timeout=4).status == 200 else 1)"

CMD ["recon", "serve", "--host", "0.0.0.0", "--port", "8000"]
