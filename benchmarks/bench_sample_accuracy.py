"""Accuracy on every sample cloud, from positions only (``.xyz``) and with the file's normals
(``.ply``): F, precision, recall (tau = 0.5 % of the diagonal), Chamfer and Hausdorff of the
default reconstruction against the exact surface (`reconstruction.metrics.evaluate`, 50k
samples a side). In-process, one `reconstruct` per row: the quick check that a change to the
fit leaves the clouds it is not about alone.

Run:  .venv/bin/python benchmarks/bench_sample_accuracy.py [NAME ...] [--out FILE]
"""
from __future__ import annotations

import argparse
import glob
import json
import os
import sys
import warnings

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, HERE)
sys.path.insert(0, ROOT)
from common import markdown_table  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("names", nargs="*")
    ap.add_argument("--out", default=os.path.join(HERE, "results", "sample_accuracy.md"))
    args = ap.parse_args(argv)
    from reconstruction.io import read_cloud
    from reconstruction.metrics import evaluate
    from reconstruction.pipeline import reconstruct
    from reconstruction.shapes import get_shape

    folder = os.path.join(ROOT, "sample_clouds")
    names = args.names or sorted(os.path.basename(p)[:-5] for p in glob.glob(os.path.join(folder, "*.json")))
    rows = []
    for name in names:
        with open(os.path.join(folder, f"{name}.json")) as fh:
            side = json.load(fh)
        truth = get_shape(side["shape"], **side["params"])
        for ext, label in (("xyz", "positions"), ("ply", "with normals")):
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                rec = reconstruct(read_cloud(os.path.join(folder, f"{name}.{ext}")))
            m = evaluate(rec.mesh, truth, n_samples=50_000)
            rows.append({"cloud": name, "input": label, **{k: m[k] for k in (
                "f_score", "precision", "recall", "chamfer", "hausdorff")}})
            print(json.dumps(rows[-1]), flush=True)
    text = ("# Sample clouds: accuracy of the default reconstruction\n\n"
            f"Command: `.venv/bin/python benchmarks/bench_sample_accuracy.py{' ' + ' '.join(args.names) if args.names else ''}`\n\n"
            + markdown_table(rows, [("cloud", "cloud"), ("input", "input"), ("f_score", "F"), ("precision", "precision"),
                                    ("recall", "recall"), ("chamfer", "Chamfer"), ("hausdorff", "Hausdorff")]) + "\n")
    with open(args.out, "w") as fh:
        fh.write(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
