"""The pruned Delaunay graph's witness rule (`graphs.WITNESS_FACTOR`): what it drops, what it
costs, and what it changes in a graph="delaunay" reconstruction, against the rule without it.

Run from the repository root::

    .venv/bin/python benchmarks/bench_delaunay_witness.py            # writes results/delaunay_witness.md

Per cloud (the sample clouds, plus a 200k-point union of a sphere and a torus): the Delaunay
edges that pass the length rule, the share the witness rule drops (no empty ball through the
two ends of radius <= 4 s), the graph's connected components, its time (a warm second call,
qhull included) and, over the sample clouds, the one-piece graph="delaunay" mesh against the
exact truth (F-score at 0.5 % of the diagonal, precision, recall, Chamfer, mesh components)
with and without the rule. Without the rule is ``witness=np.inf`` (the graph before the rule).
The tiled-against-one-piece figures are in tests/test_tiles.py
(``test_a_pruned_delaunay_graph_tiles_like_one_piece``).
"""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import machine_summary, markdown_table  # noqa: E402

from reconstruction import graphs  # noqa: E402

SAMPLES = ["sphere_noisy", "torus", "thin_plate", "close_spheres", "cube_minus_sphere", "linked_tori_scan4"]


def graph_row(name: str, p: np.ndarray) -> dict:
    row = {"cloud": name, "points": len(p)}
    graphs.pruned_delaunay_graph(p[:2000])  # warm-up: the CSR kernel's cache load
    out = {}
    for label, w in (("before", np.inf), ("with", graphs.WITNESS_FACTOR)):
        t0 = time.perf_counter()
        g = graphs.pruned_delaunay_graph(p, witness=w)
        out[label] = (g, time.perf_counter() - t0)
    before, after = out["before"][0], out["with"][0]
    row.update(edges=before.nnz // 2, dropped_pct=100.0 * (1 - after.nnz / before.nnz),
               comps_before=graphs.connected_components(before).count,
               comps_with=graphs.connected_components(after).count,
               s_before=out["before"][1], s_with=out["with"][1])
    return row


def mesh_rows(name: str) -> list[dict]:
    from reconstruction.cli.evaluate import shape_from_spec
    from reconstruction.io import read_cloud
    from reconstruction.metrics import evaluate
    from reconstruction.pipeline import reconstruct

    spec = json.loads((ROOT / "sample_clouds" / f"{name}.json").read_text())
    truth = shape_from_spec(spec["shape"], spec["params"])
    cloud = read_cloud(ROOT / "sample_clouds" / f"{name}.ply").replace(normals=None)
    rows = []
    default = graphs.pruned_delaunay_graph.__kwdefaults__["witness"]
    try:
        for label, w in (("before", np.inf), ("with", graphs.WITNESS_FACTOR)):
            graphs.pruned_delaunay_graph.__kwdefaults__["witness"] = w  # the one-piece path runs in this process
            r = reconstruct(cloud, graph="delaunay")
            e = evaluate(r.mesh, truth, n_samples=50_000)
            rows.append({"cloud": name, "rule": label, "f_score": e["f_score"], "precision": e["precision"],
                         "recall": e["recall"], "chamfer": e["chamfer"], "components": len(r.mesh.split(only_watertight=False))})
    finally:
        graphs.pruned_delaunay_graph.__kwdefaults__["witness"] = default
    return rows


def main() -> None:
    from reconstruction.fields.csg import Union
    from reconstruction.fields.quadrics import sphere
    from reconstruction.fields.torus import Torus
    from reconstruction.io import read_cloud
    from reconstruction.scanner import sample_surface

    g_rows, m_rows = [], []
    for name in SAMPLES:
        p = np.unique(read_cloud(ROOT / "sample_clouds" / f"{name}.ply").points, axis=0)
        g_rows.append(graph_row(name, p))
        m_rows.extend(mesh_rows(name))
        print(g_rows[-1], m_rows[-2:], flush=True)
    big = sample_surface(Union(sphere(1.0), Torus(1.3, 0.35)), 200_000, noise=0.002, rng=3).points
    g_rows.append(graph_row("sphere+torus 200k", big))
    print(g_rows[-1], flush=True)
    text = ["# Pruned Delaunay: the witness rule", "",
            "Command: `.venv/bin/python benchmarks/bench_delaunay_witness.py`", "", machine_summary(), "",
            "## The graph", "",
            markdown_table(g_rows, [("cloud", "cloud"), ("points", "points"), ("edges", "edges before"),
                                    ("dropped_pct", "dropped %"), ("comps_before", "components before"),
                                    ("comps_with", "components with"), ("s_before", "s before"),
                                    ("s_with", "s with")]), "",
            "## One-piece graph=\"delaunay\" meshes against the exact truth (no normals given)", "",
            markdown_table(m_rows, [("cloud", "cloud"), ("rule", "rule"), ("f_score", "F"), ("precision", "precision"),
                                    ("recall", "recall"), ("chamfer", "Chamfer"), ("components", "mesh components")]),
            ""]
    out = Path(__file__).resolve().parent / "results" / "delaunay_witness.md"
    out.write_text("\n".join(text))
    print(out)


if __name__ == "__main__":
    main()
