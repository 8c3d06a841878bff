"""Where a `recon reconstruct` process spends its time: each pipeline stage, and the rest.

Runs ``recon reconstruct CLOUD -o OUT -q --json`` as fresh processes (`common.run_child`), and
with `--before SCRIPT` the same from an older checkout, interleaved (A B A B ...) after one
uncounted run each. Per stage, the median of the seconds the process reports (`--json`
timings); "outside the pipeline" is the process's wall time less the pipeline's total
(interpreter start, imports, reading the cloud, writing the mesh); the peak RSS is the
child's VmHWM.

Run:  .venv/bin/python benchmarks/bench_stages.py CLOUD [CLOUD ...] [--runs 3] [--before SCRIPT]
      [--out benchmarks/results/stages.md]

`SCRIPT` runs recon's ``main()`` from the older checkout, e.g. (the checkout made with
``git worktree add --detach /tmp/before REV``, its kernels warmed with ``python SCRIPT warmup``)::

    import sys
    sys.meta_path[:] = [f for f in sys.meta_path if "editable" not in repr(f)]
    sys.path.insert(0, "/tmp/before")
    from service.cli import main
    sys.exit(main())
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, HERE)

from common import machine_summary, run_child  # noqa: E402

STAGES = ("preprocess", "graph", "normals", "neighbourhoods", "polygonize", "postprocess")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("clouds", nargs="+")
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--before", default=None, metavar="SCRIPT")
    ap.add_argument("--out", default=None, help="also write the table to this markdown file")
    a = ap.parse_args(argv)
    variants = {"after": [sys.executable, "-m", "service.cli"]}
    if a.before:
        variants = {"before": [sys.executable, os.path.abspath(a.before)], **variants}
    lines = ["# Stages of `recon reconstruct`, whole processes\n", f"{machine_summary()}\n",
             f"Command: `.venv/bin/python benchmarks/bench_stages.py {' '.join(sys.argv[1:] if argv is None else argv)}`"
             f"; medians of {a.runs} runs after one uncounted run, variants interleaved.\n"]
    with tempfile.TemporaryDirectory() as tmp:
        for cloud in a.clouds:
            res = {v: [] for v in variants}
            for rnd in range(-1, a.runs):
                for v, base in variants.items():
                    r = run_child(base + ["reconstruct", cloud, "-o", os.path.join(tmp, f"{v}.ply"), "-q", "--json"],
                                  cwd=ROOT, timeout=900)
                    if r.returncode != 0:
                        raise SystemExit(f"{v} failed on {cloud}: {r.stderr.strip()[-300:]}")
                    t = json.loads(r.stdout)["timings"]
                    print(f"{os.path.basename(cloud)} {v} run {rnd + 1}: wall {r.seconds:.2f} s, pipeline "
                          f"{t['total']:.2f} s", flush=True)
                    if rnd >= 0:
                        res[v].append({**t, "wall": r.seconds, "outside": r.seconds - t["total"],
                                       "rss": r.peak_rss_mb or float("nan")})
            cols = list(variants)
            head = "| stage | " + " | ".join(f"{v} s" for v in cols) + (" | after / before |" if a.before else " |")
            lines += [f"\n## {os.path.basename(cloud)}\n", head, "|---" * (len(cols) + 1 + bool(a.before)) + "|"]
            for key, label in [(s, s) for s in STAGES] + [("total", "pipeline total"),
                                                          ("outside", "outside the pipeline"),
                                                          ("wall", "**process wall**"), ("rss", "peak RSS MB")]:
                med = {v: statistics.median(x.get(key, 0.0) for x in res[v]) for v in cols}
                row = f"| {label} | " + " | ".join(f"{med[v]:.2f}" if key != "rss" else f"{med[v]:.0f}"
                                                   for v in cols)
                if a.before:
                    row += f" | {med['after'] / med['before']:.2f}" if med["before"] > 0 else " | –"
                lines.append(row + " |")
    text = "\n".join(lines) + "\n"
    print(text)
    if a.out:
        with open(a.out, "w", encoding="utf-8") as fh:
            fh.write(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
