"""Static checks of the deployment files: the Dockerfile and scripts/bootstrap.sh install the
same system libraries, and those libraries (with what a bare Debian has) provide every shared
library that `ldd` reports for the installed wheels' compiled modules.

The end-to-end check (build the image, run it, reconstruct over HTTP) is scripts/docker-smoke:
minutes, so not a test. These take well under a second.
"""
from __future__ import annotations

import importlib.util
import os
import re
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCKERFILE = ROOT / "Dockerfile"
BOOTSTRAP = ROOT / "scripts" / "bootstrap.sh"
SMOKE = ROOT / "scripts" / "docker-smoke"

#: What a bare Debian bookworm with python3 has (debootstrap --variant=minbase, and the
#: python:3.11-slim / debian:bookworm-slim images, which are minbase too) that the wheels'
#: modules link against. Kept explicit: a library from any other package must be in the
#: SYSTEM_LIBS list (found with `ldd` on every .so of the wheels and `dpkg -S` on each path).
BASE_PACKAGES = frozenset({"libc6", "libgcc-s1", "libstdc++6", "zlib1g"})

#: Modules loaded only with PyTorch or TensorFlow installed (open3d.ml.torch / open3d.ml.tf);
#: what they miss are those frameworks' libraries, not system ones.
FRAMEWORK_OPS = ("open3d_torch_ops", "open3d_tf_ops")


# ------------------------------------------------------------------ the two lists

def bootstrap_libs() -> list[str]:
    match = re.search(r"^SYSTEM_LIBS=\(([^)]*)\)", BOOTSTRAP.read_text(), re.M)
    assert match, "scripts/bootstrap.sh has no SYSTEM_LIBS=(...) line"
    return match.group(1).split()


def _instructions(text: str) -> list[str]:
    """The Dockerfile's instructions, continuation lines joined, comments dropped."""
    out, cur = [], ""
    for line in text.splitlines():
        if not cur and line.lstrip().startswith("#"):
            continue
        if line.rstrip().endswith("\\"):
            cur += line.rstrip()[:-1] + " "
            continue
        cur += line
        if cur.strip():
            out.append(cur.strip())
        cur = ""
    return out


def dockerfile_libs() -> list[str]:
    runs = [i for i in _instructions(DOCKERFILE.read_text()) if i.startswith("RUN ") and "apt-get install" in i]
    assert len(runs) == 1, f"expected one RUN with apt-get install in the Dockerfile, found {len(runs)}"
    tail = runs[0].split("apt-get install", 1)[1].split("&&", 1)[0]
    return [tok for tok in tail.split() if not tok.startswith("-")]


def test_dockerfile_and_bootstrap_install_the_same_system_libraries():
    boot, dock = bootstrap_libs(), dockerfile_libs()
    assert boot, "SYSTEM_LIBS is empty"
    assert len(set(boot)) == len(boot), f"duplicates in SYSTEM_LIBS: {boot}"
    assert sorted(boot) == sorted(dock), (
        f"scripts/bootstrap.sh installs {sorted(boot)}, the Dockerfile {sorted(dock)}")


def test_system_libraries_are_runtime_packages_only():
    # Small image: no -dev packages, no X server or desktop stack, no recommends.
    for pkg in bootstrap_libs():
        assert not pkg.endswith("-dev"), pkg
        assert not re.match(r"(xserver|xvfb|x11-|gnome|kde|gtk|qt)", pkg), pkg
    run = next(i for i in _instructions(DOCKERFILE.read_text()) if "apt-get install" in i)
    assert "--no-install-recommends" in run
    assert "rm -rf /var/lib/apt/lists" in run


# ------------------------------------------------------------------ ldd of the wheels

def _site_packages() -> Path:
    spec = importlib.util.find_spec("open3d")  # finds the package without importing it
    if spec is None or not spec.submodule_search_locations:
        pytest.skip("open3d is not installed in this environment")
    return Path(list(spec.submodule_search_locations)[0]).parent


def checked_modules() -> list[Path]:
    """open3d's shared objects (libOpen3D, pybind, the bundled TBB) and numba's OpenMP pool."""
    site = _site_packages()
    mods = [p for p in sorted((site / "open3d").glob("*.so*"))
            if p.is_file() and not p.name.startswith(FRAMEWORK_OPS)]
    mods += sorted((site / "numba" / "np" / "ufunc").glob("omppool*.so"))
    assert any(p.name.startswith("libOpen3D") for p in mods), f"no libOpen3D in {site / 'open3d'}"
    return mods


def _need_tools():
    for tool in ("ldd", "dpkg", "dpkg-query"):
        if shutil.which(tool) is None:
            pytest.skip(f"{tool} is not available (not a Debian system)")


def ldd(path: Path) -> dict[str, str | None]:
    """{soname: resolved path, or None when not found} of `ldd path`."""
    out = subprocess.run(["ldd", str(path)], capture_output=True, text=True, timeout=60).stdout
    libs: dict[str, str | None] = {}
    for line in out.splitlines():
        m = re.match(r"\s*(\S+)\s+=>\s+(not found|\S+)", line)
        if m:
            libs[m.group(1)] = None if m.group(2) == "not found" else m.group(2)
    return libs


def _path_variants(path: str) -> list[str]:
    """The path, its target, and both sides of Debian's merged /usr (dpkg knows one of them)."""
    out = []
    for p in (path, os.path.realpath(path)):
        out.append(p)
        out.append(p[4:] if p.startswith("/usr/") else "/usr" + p)
    return list(dict.fromkeys(out))


def owning_packages(paths: set[str]) -> dict[str, str]:
    """{path: Debian package that ships it} for the paths dpkg knows."""
    variants = {v: p for p in paths for v in _path_variants(p)}
    out = subprocess.run(["dpkg", "-S", *variants], capture_output=True, text=True, timeout=60).stdout
    owner: dict[str, str] = {}
    for line in out.splitlines():
        pkgs, _, file = line.partition(": ")
        if file in variants and variants[file] not in owner:
            owner[variants[file]] = pkgs.split(",")[0].strip().split(":")[0]
    return owner


def depends_closure(roots: set[str]) -> set[str]:
    """`roots` and every installed package they depend on (Depends, Pre-Depends), recursively:
    what `apt-get install --no-install-recommends ROOTS` brings along."""
    out = subprocess.run(["dpkg-query", "-W", "-f", "${Package}\t${Depends}, ${Pre-Depends}\n"],
                         capture_output=True, text=True, timeout=60).stdout
    deps: dict[str, set[str]] = {}
    for line in out.splitlines():
        name, _, rest = line.partition("\t")
        alts = (a for clause in rest.split(",") for a in clause.split("|"))
        deps.setdefault(name, set()).update(
            re.sub(r"\(.*?\)|:\S+", "", a).strip() for a in alts if a.strip())
    seen, todo = set(), list(roots)
    while todo:
        pkg = todo.pop()
        if pkg in seen:
            continue
        seen.add(pkg)
        todo.extend(d for d in deps.get(pkg, ()) if d in deps)  # installed alternatives only
    return seen


def test_ldd_of_open3d_and_numba_is_covered_by_system_libs_and_base():
    _need_tools()
    site = _site_packages()
    needed: dict[str, set[str]] = {}  # system path -> modules that need it
    missing = []
    for mod in checked_modules():
        for soname, path in ldd(mod).items():
            if path is None:
                missing.append(f"{mod.name}: {soname}")
            elif not Path(path).resolve().is_relative_to(site.resolve()):  # bundled in a wheel: fine
                needed.setdefault(path, set()).add(mod.name)
    assert not missing, f"ldd finds no library for: {missing} (install its package and add it to SYSTEM_LIBS)"
    assert needed, "ldd reported no system library at all"
    owner = owning_packages(set(needed))
    unowned = sorted(set(needed) - set(owner))
    assert not unowned, f"not from a Debian package: {unowned}"
    provided = depends_closure(set(bootstrap_libs()) | BASE_PACKAGES)
    uncovered = sorted(f"{owner[p]} ({p}, for {', '.join(sorted(needed[p]))})"
                       for p in needed if owner[p] not in provided)
    assert not uncovered, (f"libraries from packages neither in SYSTEM_LIBS nor in the bare base "
                           f"{sorted(BASE_PACKAGES)} (nor their dependencies): {uncovered}")


def test_every_listed_library_is_needed():
    """Each SYSTEM_LIBS package ships a library that ldd reports (no stale entries)."""
    _need_tools()
    site = _site_packages()
    paths = {p for mod in checked_modules() for p in ldd(mod).values()
             if p and not Path(p).resolve().is_relative_to(site.resolve())}
    used = set(owning_packages(paths).values())
    assert not set(bootstrap_libs()) - used, f"listed but linked by none: {sorted(set(bootstrap_libs()) - used)}"


# ------------------------------------------------------------------ Dockerfile and scripts

def test_dockerfile_base_is_a_build_arg_defaulting_to_python_slim():
    ins = _instructions(DOCKERFILE.read_text())
    assert ins[0].startswith("ARG BASE="), ins[0]
    assert ins[0].split("=", 1)[1] == "python:3.11-slim"
    assert "FROM ${BASE}" in ins


def test_dockerfile_warms_the_numba_cache_as_the_serving_user():
    ins = _instructions(DOCKERFILE.read_text())
    env = " ".join(i for i in ins if i.startswith("ENV "))
    assert re.search(r"NUMBA_CACHE_DIR=/\S+", env), "NUMBA_CACHE_DIR must be set for the build and the run"
    users = [(n, i.split()[1]) for n, i in enumerate(ins) if i.startswith("USER ")]
    assert users and users[-1][1] not in ("root", "0"), "the service must not run as root"
    warm = [n for n, i in enumerate(ins) if i.startswith("RUN ") and "recon warmup" in i]
    install = [n for n, i in enumerate(ins) if i.startswith("RUN ") and "pip install" in i and "/tmp/src" in i]
    assert warm and install and warm[0] > install[-1], "warm up after the package is installed"
    assert all(n < warm[0] for n, _ in users), "warm up as the final (serving) user"
    assert ins[-1].startswith("CMD ") and "recon" in ins[-1] and "serve" in ins[-1]


def test_dockerignore_keeps_local_state_out_of_the_context():
    lines = {ln.strip().rstrip("/") for ln in (ROOT / ".dockerignore").read_text().splitlines()}
    for entry in (".git", ".venv", "data", "test-artifacts"):
        assert entry in lines, f".dockerignore lacks {entry}"


@pytest.mark.parametrize("script", [BOOTSTRAP, SMOKE], ids=lambda p: p.name)
def test_scripts_parse_and_are_executable(script):
    assert os.access(script, os.X_OK), f"{script} is not executable"
    if shutil.which("bash") is None:
        pytest.skip("no bash")
    res = subprocess.run(["bash", "-n", str(script)], capture_output=True, text=True, timeout=30)
    assert res.returncode == 0, res.stderr
