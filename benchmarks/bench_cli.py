"""Whole processes, as a user times them: `recon reconstruct` against the peers' command lines.

Every timed run is a fresh process, timed from outside with `common.run_child` (wall seconds
and peak RSS = the child's VmHWM): interpreter start, imports, reading the cloud, normals,
reconstruction, writing the mesh. Ours is ``python -m service.cli reconstruct IN -o OUT -q``,
the module the `recon` console script calls (``recon = "service.cli:run"`` in
pyproject.toml); the peers are `benchmarks/peer_cli.py` (Open3D screened Poisson depth 8 and
ball pivoting; PyMeshLab APSS, RIMLS and screened Poisson), which imports only the one
library each method needs.

The clouds are made here by `recon sample ... --no-normals` (positions only, binary PLY) with a
JSON sidecar, so the exact truth is the named shape's Field (`reconstruction.shapes.get_shape`):

- ``sphere_noisy_20k``: unit sphere, 20k points, noise 0.005 (0.5 % of the radius), closed;
- ``torus_20k``: torus R = 1, r = 0.35, 20k points, noise 0.002, closed;
- ``close_spheres_30k``: concentric spheres 1 and 0.907 (gap about 3.4 spacings), 30k points,
  noise 0.001, closed, two close sheets;
- ``scan4_30k``: two linked tori range-scanned from 4 viewpoints (240 x 240 rays each, elevation
  30 deg, range noise 0.002, 5 % dropout): about 30.7k points, OPEN (occlusion holes, unseen
  undersides). The truth is the whole closed surface, so every method's recall is capped by
  what the scanner saw; a method that closes the holes (Poisson) shows it in its precision;
- ``torus_200k``: the torus, 200k points, noise 0.002.

Per cloud, one uncounted warm-up run of each method (file cache, numba kernel cache loads,
the peers' shared libraries), then `--runs` counted runs interleaved round-robin
(A B C ... A B C ...) so drift on a shared machine hits every method alike. A failed or
timed-out run is recorded with its exit status, never dropped. The mesh of the last
successful run of each method is scored by `reconstruction.metrics.evaluate` against the exact
Field: F-score, precision, recall at tau = 0.5 % of the truth's bounding-box diagonal,
Chamfer (mean of both directions) and Hausdorff distance, in the cloud's units.

Also timed (median of `--runs`, same interleaving): ``python -c pass``, ``import open3d``,
``import pymeshlab``, ``recon --help`` (the console script), ``python -m reconstruction.cli
--help``, and `recon reconstruct` on two bad files (text garbage named .ply, and a PLY cut off
in its body), which must fail fast with exit code 2.

If the numba kernel cache is not warm for this code (`reconstruction.warmup.is_warm`),
`recon warmup` runs first (timed, reported), as the set-up would.

Writes ``--out`` + ``.md`` and ``.json`` (default `benchmarks/results/cli`). The full run
(5 clouds x 6 methods x 4 runs) takes roughly 30-60 min on 2 cores.

Run:  .venv/bin/python benchmarks/bench_cli.py
      .venv/bin/python benchmarks/bench_cli.py --clouds torus_20k,scan4_30k --runs 5
      .venv/bin/python benchmarks/bench_cli.py --clouds torus_20k --runs 1 --out /tmp/bench_cli_smoke
      .venv/bin/python benchmarks/bench_cli.py --methods ours,poisson --workdir /tmp/bench_cli_work
"""
from __future__ import annotations

import argparse
import json
import os
import shlex
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from importlib import metadata
from typing import NamedTuple

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, ROOT)
sys.path.insert(0, HERE)

from common import machine_summary, markdown_table, run_child  # noqa: E402

PY = sys.executable
#: `recon` as the console script runs it (service.cli:run), as a module invocation.
RECON = [PY, "-m", "service.cli"]
PEER_CLI = os.path.join(HERE, "peer_cli.py")
#: The console script itself (for `recon --help`); None when the venv has none.
RECON_SCRIPT = shutil.which("recon", path=os.path.dirname(PY))

METHODS = ("ours", "poisson", "bpa", "apss", "rimls", "spsr")
PEERS = METHODS[1:]
#: The library each method needs; a method whose library does not import is skipped with a note.
LIBRARY = {"ours": "recon", "ours-before": "recon", "poisson": "open3d", "bpa": "open3d", "apss": "pymeshlab", "rimls": "pymeshlab",
           "spsr": "pymeshlab"}
METHOD_NOTES = {
    "ours": "`recon reconstruct IN -o OUT -q` (defaults)",
    "ours-before": "the same from another checkout (`--before`): a before/after pair in one run",
    "poisson": "Open3D screened Poisson depth 8, kNN-30 normals + tangent-plane orientation, no density trim",
    "bpa": "Open3D ball pivoting, radii 1, 2, 4 x mean NN distance, same normals",
    "apss": "PyMeshLab APSS marching cubes, resolution 200, MeshLab kNN-10 normals",
    "rimls": "PyMeshLab RIMLS marching cubes, resolution 200, same normals",
    "spsr": "PyMeshLab screened Poisson depth 8, same normals, no trim",
}


class Cloud(NamedTuple):
    name: str
    description: str
    argv: list  # `recon sample` arguments after the subcommand, without -o / --sidecar / --no-normals


CLOUDS = [
    Cloud("sphere_noisy_20k", "unit sphere, 20k points, noise 0.005 (0.5 % of the radius), closed",
          ["sphere", "--points", "20000", "--noise", "0.005", "--seed", "1"]),
    Cloud("torus_20k", "torus R = 1, r = 0.35, 20k points, noise 0.002, closed",
          ["torus", "--points", "20000", "--noise", "0.002", "--seed", "1"]),
    Cloud("close_spheres_30k", "concentric spheres r = 1 and 0.907 (gap 0.093), 30k points, noise 0.001, closed",
          ["close_spheres", "--points", "30000", "--noise", "0.001", "--seed", "7", "--resolution", "160",
           "--param", "gap=0.093"]),
    Cloud("scan4_30k", "two linked tori range-scanned from 4 views (240 x 240 rays, elevation 30), range noise "
          "0.002, 5 % dropout: OPEN (occlusion holes); truth = the whole surface",
          ["linked_tori", "--scan-views", "4", "--scan-width", "240", "--scan-height", "240", "--elevation", "30",
           "--noise", "0.002", "--dropout", "0.05", "--seed", "10"]),
    Cloud("torus_200k", "torus R = 1, r = 0.35, 200k points, noise 0.002, closed",
          ["torus", "--points", "200000", "--noise", "0.002", "--seed", "5"]),
]
CLOUD_BY_NAME = {c.name: c for c in CLOUDS}


# ---------------------------------------------------------------- set-up

def _available(method: str) -> str | None:
    """None if `method` can run here, else why not (its library does not import in a child)."""
    lib = LIBRARY[method]
    if lib == "recon":
        return None
    r = subprocess.run([PY, "-c", f"import {lib}"], capture_output=True, text=True)
    if r.returncode != 0:
        last = (r.stderr.strip().splitlines() or [f"exit {r.returncode}"])[-1]
        return f"`import {lib}` fails: {last[:160]}"
    return None


def _version(dist: str) -> str | None:
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return None


def _git_state() -> str:
    try:
        return subprocess.run(["git", "describe", "--always", "--dirty"], cwd=ROOT, capture_output=True,
                              text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def ensure_warm() -> dict:
    """Run `recon warmup` when the numba kernel cache is not complete for this code; what happened."""
    from reconstruction.warmup import is_warm

    if is_warm():
        return {"warm_at_start": True}
    print("kernel cache not warm for this code: running `recon warmup` first", flush=True)
    r = run_child(RECON + ["warmup"], cwd=ROOT)
    return {"warm_at_start": False, "warmup_seconds": r.seconds, "warmup_returncode": r.returncode}


def make_cloud(cloud: Cloud, workdir: str) -> dict:
    """Write NAME.ply (positions only) and NAME.json in `workdir` (reused when the sidecar's
    command is the same); returns the sidecar with ``path`` added."""
    ply, js = os.path.join(workdir, cloud.name + ".ply"), os.path.join(workdir, cloud.name + ".json")
    argv = ["sample", *cloud.argv, "--no-normals", "-o", ply, "--sidecar", js]
    if os.path.isfile(ply) and os.path.isfile(js):
        with open(js, encoding="utf-8") as fh:
            side = json.load(fh)
        if side.get("argv") == argv:
            return {**side, "path": ply}
    r = subprocess.run(RECON + argv, cwd=ROOT, capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(f"recon sample failed for {cloud.name} (exit {r.returncode}): {r.stderr.strip()}")
    with open(js, encoding="utf-8") as fh:
        side = json.load(fh)
    side["argv"] = argv
    with open(js, "w", encoding="utf-8") as fh:
        json.dump(side, fh, indent=1)
    return {**side, "path": ply}


def make_bad_files(workdir: str, good_ply: str) -> dict:
    """A text file of garbage named .ply, and `good_ply` cut off at 60 % of its body."""
    garbage = os.path.join(workdir, "bad_garbage.ply")
    with open(garbage, "w", encoding="utf-8") as fh:
        fh.write("this is not a point cloud\n" + "\n".join(f"{i} lorem ipsum {i * 0.5}" for i in range(2000)) + "\n")
    with open(good_ply, "rb") as fh:
        data = fh.read()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    truncated = os.path.join(workdir, "bad_truncated.ply")
    with open(truncated, "wb") as fh:
        fh.write(data[:end + int(0.6 * (len(data) - end))])
    return {"garbage": garbage, "truncated": truncated}


#: `--before`: a script that runs `recon` from another checkout (see `main`).
BEFORE: list = []


def method_argv(method: str, src: str, out: str) -> list[str]:
    if method == "ours":
        return RECON + ["reconstruct", src, "-o", out, "-q"]
    if method == "ours-before":
        return BEFORE + ["reconstruct", src, "-o", out, "-q"]
    return [PY, PEER_CLI, method, src, out]


# ---------------------------------------------------------------- timing

def _record(r, label: str) -> dict:
    status = "ok" if r.returncode == 0 else ("timeout" if r.timed_out else f"exit {r.returncode}")
    rec = {"label": label, "status": status, "returncode": r.returncode, "seconds": r.seconds,
           "peak_rss_mb": r.peak_rss_mb, "timed_out": r.timed_out}
    if r.returncode != 0:
        tail = (r.stderr.strip().splitlines() or r.stdout.strip().splitlines() or [""])[-1]
        rec["stderr_tail"] = tail[:300]
    return rec


def round_robin(jobs: dict, runs: int, timeout: float, warmup_timeout: float) -> dict:
    """Run each ``jobs[key] = (argv, out_path or None)`` once uncounted, then `runs` times,
    interleaved (A B C ... A B C ...); returns ``{key: {"warmup": rec, "runs": [rec, ...]}}``.

    A job with an output writes to a scratch name (removed before each run) that a successful
    run's file replaces ``out_path`` with, so ``out_path`` holds the last successful run's mesh.
    """
    res = {k: {"warmup": None, "runs": []} for k in jobs}
    for rnd in range(-1, runs):
        for key, (argv, out) in jobs.items():
            tmp_out = None
            if out is not None:
                tmp_out = out + ".run.ply"
                argv = [tmp_out if a == out else a for a in argv]
                if os.path.exists(tmp_out):
                    os.remove(tmp_out)
            r = run_child(argv, timeout=warmup_timeout if rnd < 0 else timeout, cwd=ROOT)
            rec = _record(r, "warmup" if rnd < 0 else f"run {rnd + 1}")
            if out is not None and r.returncode == 0:
                if os.path.isfile(tmp_out):
                    os.replace(tmp_out, out)
                    rec["mesh_run"] = rec["label"]
                else:
                    rec["status"] = "no output"
            if rnd < 0:
                res[key]["warmup"] = rec
            else:
                res[key]["runs"].append(rec)
            peak = "–" if rec["peak_rss_mb"] is None else f"{rec['peak_rss_mb']:.0f} MB"
            print(f"    {rec['label']:>7}  {key:<28} {rec['seconds']:8.2f} s  {peak:>8}  {rec['status']}",
                  flush=True)
    return res


def _summary(runs: list[dict], *, expect: int = 0) -> dict:
    ok = [r for r in runs if r["returncode"] == expect and r["status"] in ("ok", f"exit {expect}")]
    secs = [r["seconds"] for r in ok]
    rss = [r["peak_rss_mb"] for r in ok if r["peak_rss_mb"] is not None]
    bad = sorted({r["status"] for r in runs if r not in ok})
    return {"median_s": statistics.median(secs) if secs else None, "min_s": min(secs) if secs else None,
            "max_s": max(secs) if secs else None, "peak_rss_mb": max(rss) if rss else None,
            "runs_ok": len(ok), "runs": len(runs), "failures": bad}


# ---------------------------------------------------------------- accuracy

def score(mesh_path: str, field, n_samples: int) -> dict:
    from reconstruction.io import read_mesh
    from reconstruction.metrics import evaluate

    try:
        mesh = read_mesh(mesh_path)
        m = evaluate(mesh, field, n_samples=n_samples)
    except Exception as exc:  # an unreadable or degenerate mesh is a row with an error, not a crash
        return {"eval_error": f"{type(exc).__name__}: {exc}"[:200]}
    return {"F": m["f_score"], "precision": m["precision"], "recall": m["recall"], "chamfer": m["chamfer"],
            "hausdorff": m["hausdorff"], "tau": m["tau"], "faces": int(len(mesh.faces)),
            "vertices": int(len(mesh.vertices))}


# ---------------------------------------------------------------- the benchmark

def bench_cloud(cloud: Cloud, side: dict, methods: list[str], workdir: str, a) -> dict:
    from reconstruction.shapes import get_shape

    print(f"\n{cloud.name}: {side['n_points']} points, spacing {side['spacing']:.4g}", flush=True)
    outdir = os.path.join(workdir, "meshes")
    os.makedirs(outdir, exist_ok=True)
    jobs = {}
    for m in methods:
        out = os.path.join(outdir, f"{cloud.name}_{m}.ply")
        if os.path.exists(out):
            os.remove(out)
        jobs[m] = (method_argv(m, side["path"], out), out)
    timing = round_robin(jobs, a.runs, a.timeout, a.warmup_timeout)
    field = get_shape(side["shape"], **side["params"])
    rows = []
    for m in methods:
        t = timing[m]
        row = {"method": m, **_summary(t["runs"]), "warmup_s": t["warmup"]["seconds"],
               "warmup_status": t["warmup"]["status"]}
        out = jobs[m][1]
        if os.path.isfile(out):
            row.update(score(out, field, a.eval_samples))
            row["mesh_from"] = next((r["mesh_run"] for r in reversed([t["warmup"], *t["runs"]]) if "mesh_run" in r),
                                    None)
        errs = [r.get("stderr_tail") for r in [t["warmup"], *t["runs"]] if r.get("stderr_tail")]
        notes = list(row["failures"])
        if t["warmup"]["status"] != "ok":
            notes.append(f"warm-up {t['warmup']['status']}")
        if errs:
            notes.append(errs[-1][:120])
        if row.get("eval_error"):
            notes.append(row["eval_error"])
        if row.get("mesh_from") and row["mesh_from"] != f"run {a.runs}":
            notes.append(f"mesh from {row['mesh_from']}")
        row["note"] = "; ".join(notes) or None
        row["wall_range"] = (f"{row['min_s']:.2f}–{row['max_s']:.2f}" if row["min_s"] is not None else None)
        row["raw"] = t
        rows.append(row)
        print(f"  {m:<8} median {row['median_s']}  F {row.get('F')}  faces {row.get('faces')}", flush=True)
    return {"cloud": cloud.name, "description": cloud.description, "n_points": side["n_points"],
            "spacing": side["spacing"], "shape": side["shape"], "params": side["params"],
            "command": "recon " + shlex.join(os.path.basename(x) if x.startswith(workdir) else x
                                             for x in side["argv"]),
            "rows": rows, "ratios": ratios(rows)}


def ratios(rows: list[dict]) -> dict:
    """ours / fastest peer, and ours / fastest peer whose F-score is at least ours'."""
    by = {r["method"]: r for r in rows}
    ours = by.get("ours")
    if not ours:
        return {"ours": "not run"}
    if ours.get("median_s") is None:
        return {}
    peers = [r for r in rows if not r["method"].startswith("ours") and r.get("median_s") is not None]
    out = {}
    if peers:
        fast = min(peers, key=lambda r: r["median_s"])
        out["fastest_peer"] = fast["method"]
        out["ours_over_fastest"] = ours["median_s"] / fast["median_s"]
    if ours.get("F") is not None:
        good = [r for r in peers if r.get("F") is not None and r["F"] >= ours["F"]]
        if good:
            fast = min(good, key=lambda r: r["median_s"])
            out["fastest_peer_as_accurate"] = fast["method"]
            out["ours_over_fastest_as_accurate"] = ours["median_s"] / fast["median_s"]
        else:
            out["fastest_peer_as_accurate"] = None
    return out


def bench_startup(methods: list[str], bad: dict, workdir: str, a) -> list[dict]:
    jobs = {"python -c pass": ([PY, "-c", "pass"], None)}
    for lib in sorted({LIBRARY[m] for m in methods if LIBRARY[m] != "recon"}):
        jobs[f"python -c 'import {lib}'"] = ([PY, "-c", f"import {lib}"], None)
    if RECON_SCRIPT:
        jobs["recon --help"] = ([RECON_SCRIPT, "--help"], None)
    jobs["python -m service.cli --help"] = (RECON + ["--help"], None)
    jobs["python -m reconstruction.cli --help"] = ([PY, "-m", "reconstruction.cli", "--help"], None)
    out = os.path.join(workdir, "bad_out.ply")
    for kind, path in bad.items():
        jobs[f"recon reconstruct ({kind} file)"] = (RECON + ["reconstruct", path, "-o", out, "-q"], None)
    print("\nstart-up and bad files", flush=True)
    timing = round_robin(jobs, a.runs, a.timeout, a.warmup_timeout)
    rows = []
    for key, t in timing.items():
        expect = 2 if key.startswith("recon reconstruct (") else 0
        s = _summary(t["runs"], expect=expect)
        codes = sorted({r["returncode"] for r in t["runs"]})
        msg = next((r.get("stderr_tail") for r in t["runs"] if r.get("stderr_tail")), None)
        rows.append({"command": key, **s, "exit_codes": ",".join(map(str, codes)),
                     "wall_range": f"{s['min_s']:.3f}–{s['max_s']:.3f}" if s["min_s"] is not None else None,
                     "note": (f"expected exit {expect}; " if expect and codes != [expect] else "")
                     + (msg or "") or None, "raw": t})
    return rows


# ---------------------------------------------------------------- report

CLOUD_COLUMNS = [("method", "method"), ("median_s", "median wall s"), ("wall_range", "min–max s"),
                 ("runs_ok_txt", "runs ok"), ("peak_rss_mb", "peak RSS MB"), ("F", "F"), ("precision", "P"),
                 ("recall", "R"), ("chamfer", "Chamfer"), ("hausdorff", "Hausdorff"), ("faces", "faces"),
                 ("note", "note")]
STARTUP_COLUMNS = [("command", "command"), ("median_s", "median wall s"), ("wall_range", "min–max s"),
                   ("peak_rss_mb", "peak RSS MB"), ("exit_codes", "exit"), ("note", "note")]


def _ratio_line(rat: dict) -> str:
    if rat.get("ours") == "not run":
        return "ours not run: no ratio."
    if not rat:
        return "ours did not finish: no ratio."
    parts = []
    if "ours_over_fastest" in rat:
        parts.append(f"ours / fastest peer ({rat['fastest_peer']}): **{rat['ours_over_fastest']:.2f}**")
    if rat.get("fastest_peer_as_accurate"):
        parts.append(f"ours / fastest peer with F ≥ ours' ({rat['fastest_peer_as_accurate']}): "
                     f"**{rat['ours_over_fastest_as_accurate']:.2f}**")
    elif "fastest_peer_as_accurate" in rat:
        parts.append("no peer reaches ours' F")
    return "; ".join(parts) + "." if parts else "no peer finished."


def report(meta: dict, clouds: list[dict], startup: list[dict]) -> str:
    lines = ["# Whole-process CLI benchmark: `recon reconstruct` against the peers' command lines", "",
             f"Command: `{meta['command']}`", "",
             f"Machine: {meta['machine']}; {meta['date']}; code `{meta['git']}`; open3d {meta['versions']['open3d']}, "
             f"pymeshlab {meta['versions']['pymeshlab']}, numba {meta['versions']['numba']}.", "",
             f"{meta['runs']} counted runs per (cloud, method) after one uncounted warm-up, interleaved round-robin; "
             f"timeout {meta['timeout']:g} s. Wall = whole process from outside (interpreter start, imports, read, "
             "reconstruct, write); peak RSS = the child's VmHWM, max over the counted runs. Accuracy of the last "
             "successful run's mesh against the exact Field (`reconstruction.metrics.evaluate`, "
             f"{meta['eval_samples']} samples a side): F, precision P, recall R at tau = 0.5 % of the truth's "
             "diagonal; Chamfer (mean of both directions) and Hausdorff in the cloud's units.", ""]
    kc = meta["kernel_cache"]
    if not kc.get("warm_at_start"):
        lines += [f"The numba kernel cache was not warm at start: `recon warmup` ran first "
                  f"({kc.get('warmup_seconds', float('nan')):.0f} s, exit {kc.get('warmup_returncode')}).", ""]
    lines += ["Methods:", ""] + [f"- `{m}`: {METHOD_NOTES[m]}" for m in meta["methods"]]
    lines += [f"- `{m}`: skipped, {why}" for m, why in meta["skipped"].items()]
    lines.append("")
    if clouds:
        lines += ["## Summary: median wall s (F)", ""]
        cols = [("cloud", "cloud")] + [(m, m) for m in meta["methods"]] + [("r1", "ours / fastest peer"),
                                                                             ("r2", "ours / fastest as accurate")]
        srows = []
        for c in clouds:
            r = {"cloud": c["cloud"]}
            for row in c["rows"]:
                if row.get("median_s") is None:
                    r[row["method"]] = "failed"
                else:
                    f = row.get("F")
                    r[row["method"]] = f"{row['median_s']:.2f} ({f:.3f})" if f is not None else f"{row['median_s']:.2f}"
            rat = c["ratios"]
            r["r1"] = (f"{rat['ours_over_fastest']:.2f} ({rat['fastest_peer']})"
                       if "ours_over_fastest" in rat else None)
            r["r2"] = (f"{rat['ours_over_fastest_as_accurate']:.2f} ({rat['fastest_peer_as_accurate']})"
                       if rat.get("fastest_peer_as_accurate") else ("no peer as accurate"
                                                                    if "fastest_peer_as_accurate" in rat else None))
            srows.append(r)
        lines += [markdown_table(srows, cols), ""]
    for c in clouds:
        lines += [f"## {c['cloud']}", "", f"{c['description']}. {c['n_points']} points, spacing {c['spacing']:.4g}. "
                  f"Made by `{c['command']}`.", ""]
        rows = [{**r, "runs_ok_txt": f"{r['runs_ok']}/{r['runs']}"} for r in c["rows"]]
        lines += [markdown_table(rows, CLOUD_COLUMNS), "", _ratio_line(c["ratios"]), ""]
    if startup:
        lines += ["## Start-up and bad files", "",
                  "Median of the counted runs; a bad file must fail with exit code 2 and one line on stderr "
                  "(shown as the note). The garbage file is text named .ply; the truncated one is the first "
                  "cloud's PLY cut at 60 % of its body.", "",
                  markdown_table(startup, STARTUP_COLUMNS), ""]
    return "\n".join(lines)


def _strip_raw(rows):
    return [{k: v for k, v in r.items() if k != "raw"} | {"runs_detail": r["raw"]} for r in rows]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--clouds", default=",".join(c.name for c in CLOUDS),
                    help=f"comma-separated subset of: {', '.join(c.name for c in CLOUDS)}")
    ap.add_argument("--methods", default=",".join(METHODS), help=f"comma-separated subset of: {', '.join(METHODS)}")
    ap.add_argument("--runs", type=int, default=3, help="counted runs per (cloud, method), after one warm-up")
    ap.add_argument("--timeout", type=float, default=300.0, help="seconds per counted run before it is killed")
    ap.add_argument("--warmup-timeout", type=float, default=None,
                    help="seconds per warm-up run (default 2 x --timeout)")
    ap.add_argument("--eval-samples", type=int, default=100_000, help="surface samples a side for the metrics")
    ap.add_argument("--no-startup", action="store_true", help="skip the start-up and bad-file timings")
    ap.add_argument("--workdir", default=None, help="keep clouds and meshes here (default: a temporary folder)")
    ap.add_argument("--out", default=os.path.join(HERE, "results", "cli"), help="writes OUT.md and OUT.json")
    ap.add_argument("--before", default=None, metavar="SCRIPT",
                    help="also time `python SCRIPT reconstruct ...` as method ours-before: a script that runs "
                         "recon's main() from an older checkout (its kernels warmed beforehand)")
    a = ap.parse_args(argv)
    if a.before:
        BEFORE[:] = [PY, os.path.abspath(a.before)]
        if "ours-before" not in a.methods:
            a.methods += ",ours-before"
    if a.warmup_timeout is None:
        a.warmup_timeout = 2 * a.timeout
    if a.runs < 1:
        ap.error("--runs must be >= 1")
    names = [n.strip() for n in a.clouds.split(",") if n.strip()]
    unknown = [n for n in names if n not in CLOUD_BY_NAME]
    methods = [m.strip() for m in a.methods.split(",") if m.strip()]
    unknown += [m for m in methods if m not in METHODS and not (m == "ours-before" and a.before)]
    if unknown:
        ap.error(f"unknown cloud(s) or method(s): {', '.join(unknown)}")
    out = os.path.splitext(a.out)[0] if a.out.endswith((".md", ".json")) else a.out

    skipped = {}
    for m in methods:
        why = _available(m)
        if why:
            skipped[m] = why
            print(f"skipping {m}: {why}", flush=True)
    methods = [m for m in methods if m not in skipped]

    meta = {"command": shlex.join([os.path.relpath(PY, ROOT) if PY.startswith(ROOT) else PY,
                                   os.path.relpath(os.path.abspath(__file__), ROOT), *(sys.argv[1:] if argv is None
                                                                                       else argv)]),
            "machine": machine_summary(), "date": time.strftime("%Y-%m-%d %H:%M"), "git": _git_state(),
            "versions": {d: _version(d) for d in ("open3d", "pymeshlab", "numba", "numpy")},
            "runs": a.runs, "timeout": a.timeout, "eval_samples": a.eval_samples, "methods": methods,
            "skipped": skipped, "recon_argv": RECON + ["reconstruct", "IN", "-o", "OUT", "-q"],
            "peer_argv": [PY, PEER_CLI, "METHOD", "IN", "OUT"]}
    meta["kernel_cache"] = ensure_warm() if "ours" in methods or not a.no_startup else {"warm_at_start": True}

    own_tmp = a.workdir is None
    workdir = tempfile.mkdtemp(prefix="bench_cli_") if own_tmp else os.path.abspath(a.workdir)
    os.makedirs(workdir, exist_ok=True)
    try:
        sides = {}
        for n in names:
            t0 = time.perf_counter()
            sides[n] = make_cloud(CLOUD_BY_NAME[n], workdir)
            print(f"cloud {n}: {sides[n]['n_points']} points ({time.perf_counter() - t0:.1f} s)", flush=True)
        clouds = [bench_cloud(CLOUD_BY_NAME[n], sides[n], methods, workdir, a) for n in names]
        startup = []
        if not a.no_startup and names:
            startup = bench_startup(methods, make_bad_files(workdir, sides[names[0]]["path"]), workdir, a)
    finally:
        if own_tmp:
            shutil.rmtree(workdir, ignore_errors=True)

    text = report(meta, clouds, startup)
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    with open(out + ".md", "w", encoding="utf-8") as fh:
        fh.write(text)
    with open(out + ".json", "w", encoding="utf-8") as fh:
        json.dump({"meta": meta, "clouds": [{**c, "rows": _strip_raw(c["rows"])} for c in clouds],
                   "startup": _strip_raw(startup)}, fh, indent=1)
    print("\n" + text)
    print(f"wrote {out}.md and {out}.json")
    return 0


if __name__ == "__main__":
    sys.exit(main())
