#!/usr/bin/env bash
# Idempotent set-up shared by scripts/serve and scripts/test: system libraries, a
# virtual environment in .venv and the package installed into it (editable).
# Usage: source scripts/bootstrap.sh [--test]
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
WANT_TEST=0
for a in "$@"; do [ "$a" = "--test" ] && WANT_TEST=1; done

as_root() {
    if [ "$(id -u)" = "0" ]; then "$@"; elif command -v sudo >/dev/null 2>&1; then sudo -n "$@"; else return 1; fi
}

apt_install() {
    # Install Debian packages when we can (root or password-less sudo); say what is missing otherwise.
    local missing=()
    for p in "$@"; do dpkg -s "$p" >/dev/null 2>&1 || missing+=("$p"); done
    [ ${#missing[@]} -eq 0 ] && return 0
    if ! command -v apt-get >/dev/null 2>&1; then
        echo "setup: please install the system packages: ${missing[*]} (no apt-get here)" >&2; return 1
    fi
    echo "setup: installing system packages: ${missing[*]}" >&2
    if ! { as_root apt-get update -qq && DEBIAN_FRONTEND=noninteractive as_root apt-get install -y -qq --no-install-recommends "${missing[@]}"; } >/dev/null; then
        echo "setup: could not install ${missing[*]}; run as root: apt-get install ${missing[*]}" >&2; return 1
    fi
}

# The system libraries of the wheels (the same list as the Dockerfile's; tests/test_deploy.py
# checks both against `ldd` of the installed wheels): open3d's libOpen3D.so needs libEGL, libGL,
# libX11, libudev, libusb-1.0 and libidn2; numba's OpenMP threading layer needs libgomp. Debian's
# libegl1/libgl1 bring Mesa's software renderer (llvmpipe), which the error picture (pyvista/VTK
# off-screen, EGL without a display) renders with; no X server or desktop packages.
SYSTEM_LIBS=(libegl1 libgl1 libx11-6 libusb-1.0-0 libudev1 libidn2-0 libgomp1)
if command -v dpkg >/dev/null 2>&1; then
    apt_install "${SYSTEM_LIBS[@]}" || exit 1
    if [ "$WANT_TEST" = "1" ]; then
        # Headless browser test of the web page uses Debian's Chromium (no browser download here).
        apt_install chromium || echo "setup: chromium missing; browser tests will be skipped" >&2
        # The README's HTTP example (run as written by tests/service/test_readme_http.py) uses curl.
        apt_install curl || echo "setup: curl missing; the README's HTTP example test will be skipped" >&2
    fi
fi

PY="${PYTHON:-python3}"
if [ ! -x "$ROOT/.venv/bin/python" ]; then
    if ! "$PY" -m venv "$ROOT/.venv" 2>/dev/null; then
        rm -rf "$ROOT/.venv"
        apt_install python3-venv || { echo "setup: '$PY -m venv' failed; install python3-venv" >&2; exit 1; }
        "$PY" -m venv "$ROOT/.venv"
    fi
fi
VPY="$ROOT/.venv/bin/python"
# One install serves both scripts: the stamp holds the pyproject hash and whether the test
# extras are in; serve accepts either, test needs the extras.
STAMP="$ROOT/.venv/.setup-stamp"
HASH="$(sha256sum "$ROOT/pyproject.toml" | cut -c1-16)"
HAVE="$(cat "$STAMP" 2>/dev/null || true)"
if [ "$WANT_TEST" = "1" ] || [ "$HAVE" = "$HASH test" ]; then WANT="$HASH test"; else WANT="$HASH base"; fi
if [ "$HAVE" != "$WANT" ]; then
    echo "setup: installing the package and its dependencies into .venv (first run takes a few minutes)" >&2
    EXTRA=""
    if [ "${WANT##* }" = "test" ]; then EXTRA="[test]"; fi
    "$VPY" -m pip install -q --upgrade pip >/dev/null
    "$VPY" -m pip install -q -e "$ROOT$EXTRA"
    echo "$WANT" > "$STAMP"
fi
"$VPY" -c "import open3d" 2>/dev/null || {
    echo "setup: 'import open3d' fails; it needs the system libraries of: apt-get install ${SYSTEM_LIBS[*]}" >&2
    "$VPY" -c "import open3d" >&2 || true; exit 1; }
export PATH="$ROOT/.venv/bin:$PATH"
# Byte-compile the checkout's own modules (pip does it for the installed dependencies, not for
# an editable install's sources): where PYTHONDONTWRITEBYTECODE is set, as in many containers
# and CI images, every `recon` process would otherwise compile them again (0.1 s to reject a
# bad file, 0.2-0.3 s of each reconstruction). Only stale files are redone: milliseconds.
"$VPY" -m compileall -q "$ROOT/reconstruction" "$ROOT/service" >/dev/null || true
# Compile every numba kernel into the package's per-user cache (reconstruction/kernel_cache.py)
# before anything runs: about 3 minutes on 2 cores the first time, milliseconds after.
"$VPY" -m reconstruction.warmup --quiet
