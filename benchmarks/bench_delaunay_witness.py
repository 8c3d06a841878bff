"""The pruned Delaunay graph's witness rule (`graphs.WITNESS_FACTOR`) and its hashed jitter
(`graphs.JITTER`): what they drop, what they cost, what they change in a graph="delaunay"
reconstruction, against the graph before them.

Run from the repository root::

    .venv/bin/python benchmarks/bench_delaunay_witness.py            # writes results/delaunay_witness.md

Three variants of `graphs.pruned_delaunay_graph`: "before" (exact qhull, the length rule
alone: ``JITTER = 0``, ``witness=np.inf``), "jitter" (qhull on the jittered points, the length
rule alone) and "now" (jitter and the witness rule, the default). Per cloud (the sample clouds,
plus a 200k-point union of a sphere and a torus): the edges, the share "now" drops against
"before", the graph's connected components, its time (a warm call, qhull included) and, over
the sample clouds, the one-piece graph="delaunay" mesh against the exact truth (F-score at
0.5 % of the diagonal, precision, recall, Chamfer, mesh components). The tiled-against-one-
piece figures are in tests/test_tiles.py (``test_a_pruned_delaunay_graph_tiles_like_one_piece``).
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


VARIANTS = (("before", 0.0, np.inf), ("jitter", graphs.JITTER, np.inf), ("now", graphs.JITTER, graphs.WITNESS_FACTOR))


def _variant(jitter: float, witness: float):
    graphs.JITTER = jitter  # read at call time; the one-piece path runs in this process
    graphs.pruned_delaunay_graph.__kwdefaults__["witness"] = witness


def graph_row(name: str, p: np.ndarray) -> dict:
    row = {"cloud": name, "points": len(p)}
    graphs.pruned_delaunay_graph(p[:2000])  # warm-up: the CSR kernel's cache load
    for label, jitter, witness in VARIANTS:
        _variant(jitter, witness)
        t0 = time.perf_counter()
        g = graphs.pruned_delaunay_graph(p)
        row[f"s_{label}"] = time.perf_counter() - t0
        row[f"edges_{label}"] = g.nnz // 2
        row[f"comps_{label}"] = graphs.connected_components(g).count
    _variant(*VARIANTS[-1][1:])
    row["dropped_pct"] = 100.0 * (1 - row["edges_now"] / row["edges_before"])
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
    try:
        for label, jitter, witness in VARIANTS:
            _variant(jitter, witness)
            t0 = time.perf_counter()
            r = reconstruct(cloud, graph="delaunay")
            t = time.perf_counter() - t0
            e = evaluate(r.mesh, truth, n_samples=50_000)
            rows.append({"cloud": name, "rule": label, "f_score": e["f_score"], "precision": e["precision"],
                         "recall": e["recall"], "chamfer": e["chamfer"], "hausdorff": e["hausdorff"],
                         "components": len(r.mesh.split(only_watertight=False)), "s": t})
    finally:
        _variant(*VARIANTS[-1][1:])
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
        print(g_rows[-1], m_rows[-3:], flush=True)
    big = sample_surface(Union(sphere(1.0), Torus(1.3, 0.35)), 200_000, noise=0.002, rng=3).points
    g_rows.append(graph_row("sphere+torus 200k", big))
    print(g_rows[-1], flush=True)
    text = ["# Pruned Delaunay: the witness rule", "",
            "Command: `.venv/bin/python benchmarks/bench_delaunay_witness.py`", "", machine_summary(), "",
            "## The graph", "",
            markdown_table(g_rows, [("cloud", "cloud"), ("points", "points"), ("edges_before", "edges before"),
                                    ("edges_jitter", "jitter"), ("edges_now", "now"), ("dropped_pct", "now drops %"),
                                    ("comps_before", "components before"), ("comps_now", "now"),
                                    ("s_before", "s before"), ("s_jitter", "s jitter"), ("s_now", "s now")]), "",
            "## One-piece graph=\"delaunay\" meshes against the exact truth (no normals given)", "",
            markdown_table(m_rows, [("cloud", "cloud"), ("rule", "rule"), ("f_score", "F"), ("precision", "precision"),
                                    ("recall", "recall"), ("chamfer", "Chamfer"), ("hausdorff", "Hausdorff"),
                                    ("components", "mesh components"), ("s", "reconstruct s")]),
            ""]
    out = Path(__file__).resolve().parent / "results" / "delaunay_witness.md"
    out.write_text("\n".join(text))
    print(out)


if __name__ == "__main__":
    main()
