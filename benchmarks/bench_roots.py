"""Iterations of bisection, regula falsi, hybrid and Illinois on a fixed set of test functions.

Run from the repository root::

    .venv/bin/python benchmarks/bench_roots.py

The lecture reports #iterations(hybrid) / #iterations(Illinois) of about
1.3 - 2.0 in empirical tests; the last column and the mean below the table
give this implementation's figure. All methods run with tol = 1e-12 (|f(x)|
or the step below it) and max_iter = 200; one hybrid iteration is one
bisection step plus one regula-falsi step (two evaluations of f), counted as
one, as in the lecture. Function evaluations are counted too.
"""
from __future__ import annotations

import math

import numpy as np

from reconstruction.roots import bisection, hybrid, illinois, regula_falsi

# (name, f, a, b, kind): kind says why the function is in the set.
FUNCTIONS = [
    ("x^3 - 2x - 5", lambda x: x**3 - 2 * x - 5, 2.0, 3.0, "polynomial (Wallis)"),
    ("x^10 - 0.5", lambda x: x**10 - 0.5, 0.0, 1.5, "polynomial, flat then steep"),
    ("exp(x) - 2", lambda x: math.exp(x) - 2, 0.0, 3.0, "exp, convex"),
    ("x^2 - 2", lambda x: x * x - 2, 0.0, 4.0, "convex"),
    ("log(x)", math.log, 0.2, 5.0, "concave"),
    ("sqrt(x) - 1.5", lambda x: math.sqrt(x) - 1.5, 0.0, 10.0, "concave"),
    ("cos(x) - x", lambda x: math.cos(x) - x, 0.0, 1.0, "trig"),
    ("sin(x) - 0.5", lambda x: math.sin(x) - 0.5, 0.0, 1.5, "trig, concave"),
    ("1 - 1/x", lambda x: 1 - 1 / x, 0.1, 10.0, "concave, pole-like"),
    ("tanh(20(x - 0.3))", lambda x: math.tanh(20 * (x - 0.3)), 0.0, 1.0, "steep step"),
    ("atan(10x - 3)", lambda x: math.atan(10 * x - 3), -1.0, 2.0, "steep, odd"),
    ("x exp(-x) - 0.1", lambda x: x * math.exp(-x) - 0.1, 0.0, 1.0, "exp, concave"),
]

METHODS = [("bisection", bisection), ("regula falsi", regula_falsi), ("hybrid", hybrid), ("illinois", illinois)]


def _counted(f):
    calls = [0]

    def g(x):
        calls[0] += 1
        return f(x)

    return g, calls


def run() -> list[dict]:
    rows = []
    for name, f, a, b, kind in FUNCTIONS:
        row = {"function": name, "bracket": f"[{a:g}, {b:g}]", "kind": kind}
        for label, method in METHODS:
            g, calls = _counted(f)
            r = method(g, a, b, tol=1e-12, max_iter=200)
            row[label] = r.iterations
            row[label + " evals"] = calls[0]
            row[label + " ok"] = r.converged
            row[label + " root"] = r.root
        row["ratio"] = row["hybrid"] / row["illinois"]
        rows.append(row)
    return rows


def main() -> None:
    rows = run()
    head = (f"| {'function':18s} | {'bracket':10s} | {'kind':27s} "
            "| bisect | reg.falsi | hybrid | illinois | hybrid/illinois |")
    print(head)
    print("|" + "|".join("-" * (len(c)) for c in head.split("|")[1:-1]) + "|")
    for r in rows:
        rf = f"{r['regula falsi']}{'' if r['regula falsi ok'] else '*'}"
        print(f"| {r['function']:18s} | {r['bracket']:10s} | {r['kind']:27s} | {r['bisection']:6d} | {rf:>9s} "
              f"| {r['hybrid']:6d} | {r['illinois']:8d} | {r['ratio']:15.2f} |")
    ratios = np.array([r["ratio"] for r in rows])
    evals = np.array([r["hybrid evals"] / r["illinois evals"] for r in rows])
    print()
    print(f"hybrid/illinois iterations: mean {ratios.mean():.2f}, geometric mean {np.exp(np.log(ratios).mean()):.2f}, "
          f"median {np.median(ratios):.2f}, range {ratios.min():.2f} - {ratios.max():.2f} (lecture: 1.3 - 2.0)")
    print(f"hybrid/illinois function evaluations: mean {evals.mean():.2f}")
    print("* regula falsi hit max_iter = 200 without converging (end-point retention)")
    spread = max(abs(r[m + " root"] - r["illinois root"]) for r in rows for m, _ in METHODS if r[m + " ok"])
    print(f"largest disagreement between converged roots: {spread:.1e}")


if __name__ == "__main__":
    main()
