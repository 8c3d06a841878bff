"""Every knob of a reconstruction in one frozen object: its default, its range and its help.

`ReconstructionParams` is the one source of truth. The Python API takes it (or the same
names as keywords), the `recon reconstruct` options are generated from it
(`add_arguments` / `from_args`), and the service validates its form fields and publishes
`/v1/capabilities` from `schema()`. A variant a test or a benchmark wants to compare (the
per-point noise rule off, the global gap cap) is a parameter value here, never a module
global flipped at run time.

This module imports only the standard library and numpy: the CLI builds its help from it
without importing the pipeline.
"""
from __future__ import annotations

import argparse
import dataclasses
import numbers
from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = ["ReconstructionParams", "Spec", "GRAPHS", "KERNELS", "DISTANCES", "DEFAULT_K", "DEFAULT_SUPPORT_POINTS", "schema",
           "add_arguments", "from_args", "SURFACE_PARAMETERS"]

#: Proximity graph kinds (`reconstruction.graphs.proximity_graph`).
GRAPHS = ("ksig", "delaunay", "knn")
#: MLS weight functions (`reconstruction.mls.kernel_weight`).
KERNELS = ("wendland", "gauss", "cubic", "tricube")
#: What the kernel measures: shortest paths through the graph, or straight lines.
DISTANCES = ("geodesic", "euclidean")
#: The graph parameter k when none is given: the k-th nearest sphere of influence for ksig,
#: the neighbours per point for knn, the neighbour whose distance sets each point's pruning
#: spacing for the pruned Delaunay graph.
DEFAULT_K = {"ksig": 4, "knn": 8, "delaunay": 6}
#: Points in a clean scan's automatic kernel support: a plane fit needs >= 3; ~30 averages
#: out noise of a few tenths of the spacing while keeping features of a few spacings.
DEFAULT_SUPPORT_POINTS = 30


@dataclass(frozen=True)
class Spec:
    """What one parameter accepts: ``kind`` is choice, bool, int, float, auto|int, auto|float or
    int|none; ``group`` says which stage reads it (surface: the MLS field; mesh: marching cubes
    and clean-up); ``client`` False keeps it out of the service's form (a server limit)."""

    kind: str
    help: str
    group: str = "surface"
    values: tuple = ()
    min: float | None = None
    max: float | None = None
    min_exclusive: float | None = None
    max_exclusive: float | None = None
    client: bool = True
    flag: str | None = None  # the CLI spelling when it is not --name-with-dashes


def _p(default, spec: Spec):
    return field(default=default, metadata={"spec": spec})


@dataclass(frozen=True, kw_only=True)
class ReconstructionParams:
    """Parameters of one reconstruction; validated on construction, immutable.

    Build one with keywords (``ReconstructionParams(graph="knn", resolution=64)``), change one
    with `replace`. Lengths (`bandwidth`) are in the cloud's own units.

    Raises
    ------
    ValueError
        On construction, for a value outside its range (the message names the parameter).
    """

    graph: str = _p("ksig", Spec("choice", "proximity graph the geodesic distance runs through", values=GRAPHS))
    k: int | None = _p(None, Spec(
        "int|none", "graph parameter: for ksig the k of the k-th nearest sphere of influence (default 4), for "
                    "knn the neighbours per point (default 8), for delaunay the neighbour whose distance sets "
                    "each point's pruning spacing (default 6)", min=1, max=64))
    kernel: str = _p("wendland", Spec("choice", "MLS weight of the kernel distance", values=KERNELS))
    bandwidth: Any = _p("auto", Spec(
        "auto|float", "kernel bandwidth in the cloud's units, or auto: per point, from the local density "
                      "and noise", min_exclusive=0.0))
    distance: str = _p("geodesic", Spec("choice", "distance the kernel measures: through the graph, or straight",
                                        values=DISTANCES))
    support_points: int = _p(DEFAULT_SUPPORT_POINTS, Spec(
        "int", "automatic bandwidth: points in a clean scan's kernel support (more where the scan is noisy)",
        min=4, max=120))
    outlier_filter: bool = _p(True, Spec("bool", "drop isolated points and tiny graph components",
                                         flag="--no-outlier-filter"))
    noise_decimation: bool = _p(True, Spec(
        "bool", "average a scan denser than its noise before fitting (automatic bandwidth only)",
        flag="--no-decimation"))
    per_point_noise: bool = _p(True, Spec(
        "bool", "automatic bandwidth: the support grows with each point's own noise (off: the cloud's median "
                "noise)", flag="--no-per-point-noise"))
    curvature_support: bool = _p(True, Spec(
        "bool", "automatic bandwidth: fewer points where the surface is curved for its sampling",
        flag="--no-curvature-support"))
    resolution: Any = _p("auto", Spec(
        "auto|int", "marching-cubes cells along the longest side, or auto: a voxel about the median distance "
                    "between nearest points, 1.5x that on a surface without thin walls or creases", group="mesh",
        min=16, max=1024))
    max_resolution: int = _p(512, Spec("int", "cap for resolution auto", group="mesh", min=16, max=1024,
                                       client=False))
    local_gap_cap: bool = _p(True, Spec(
        "bool", "narrow band: the gap cap follows the local spacing (off: the cloud's median)", group="mesh",
        flag="--no-local-gap-cap"))
    target_faces: int | None = _p(None, Spec(
        "int|none", "decimate the mesh to about this many triangles (quadric error metric; watertight meshes "
                    "stay watertight); none keeps every triangle", group="mesh", min=4, max=1_000_000_000))
    min_fragment: float = _p(0.01, Spec(
        "float", "mesh components with fewer than this share of the faces are removed (0 keeps all)",
        group="mesh", min=0.0, max_exclusive=1.0))

    def __post_init__(self):
        for f in dataclasses.fields(self):
            object.__setattr__(self, f.name, _check(f.name, getattr(self, f.name), f.metadata["spec"]))
        if isinstance(self.resolution, int) and self.resolution > self.max_resolution:
            raise ValueError(f"resolution must be 'auto' or an integer in [16, {self.max_resolution}], "
                             f"got {self.resolution!r}")

    # ------------------------------------------------------------------ derived
    @property
    def graph_k(self) -> int:
        """The graph parameter in use: `k`, or the graph's default (`DEFAULT_K`)."""
        return DEFAULT_K[self.graph] if self.k is None else self.k

    @property
    def auto_bandwidth(self) -> bool:
        return self.bandwidth == "auto"

    def replace(self, **changes) -> "ReconstructionParams":
        """A copy with `changes` (validated again)."""
        return dataclasses.replace(self, **changes)

    def as_dict(self, *, group: str | None = None) -> dict:
        """The values by name (those of one `group` if given)."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)
                if group is None or f.metadata["spec"].group == group}

    @classmethod
    def coerce(cls, params=None, /, **overrides) -> "ReconstructionParams":
        """`params` (a ReconstructionParams, a mapping or None) with keyword `overrides` applied.

        Raises
        ------
        TypeError
            For a name that is not a parameter.
        """
        if params is None:
            base = {}
        elif isinstance(params, cls):
            if not overrides:
                return params
            return params.replace(**overrides)
        else:
            base = dict(params)
        base.update(overrides)
        unknown = sorted(set(base) - set(NAMES))
        if unknown:
            raise TypeError(f"unknown reconstruction parameter(s) {unknown}; known: {list(NAMES)}")
        return cls(**base)


def _check(name: str, v, spec: Spec):
    """`v` normalised (numpy scalars to Python ones) or ValueError naming `name`."""
    kind = spec.kind
    if kind == "choice":
        if v not in spec.values:
            raise ValueError(f"{name} must be one of {sorted(spec.values)}, got {v!r}")
        return v
    if kind == "bool":
        if not isinstance(v, (bool, np.bool_)):
            raise ValueError(f"{name} must be True or False, got {v!r}")
        return bool(v)
    if kind.startswith("auto|"):
        if isinstance(v, str):
            if v != "auto":
                raise ValueError(f"{name} must be 'auto' or {_words(kind[5:], spec)}, got {v!r}")
            return v
        return _number(name, v, kind[5:], spec, auto=True)
    if kind == "int|none":
        return None if v is None else _number(name, v, "int", spec)
    return _number(name, v, kind, spec)


def _words(num: str, spec: Spec) -> str:
    if num == "int":
        return f"an integer in [{spec.min:g}, {spec.max:g}]"
    if spec.min_exclusive == 0.0 and spec.max is None:
        return "a positive number"
    lo = f"[{spec.min:g}" if spec.min is not None else f"({spec.min_exclusive:g}"
    hi = f"{spec.max:g}]" if spec.max is not None else (f"{spec.max_exclusive:g})" if spec.max_exclusive
                                                         is not None else "inf)")
    return f"a number in {lo}, {hi}"


def _number(name: str, v, num: str, spec: Spec, *, auto: bool = False):
    prefix = "'auto' or " if auto else ""
    ok_type = (isinstance(v, (int, np.integer)) if num == "int" else isinstance(v, numbers.Real)) \
        and not isinstance(v, (bool, np.bool_))
    if ok_type:
        x = int(v) if num == "int" else float(v)
        ok = np.isfinite(x) and (spec.min is None or x >= spec.min) and (spec.max is None or x <= spec.max) \
            and (spec.min_exclusive is None or x > spec.min_exclusive) \
            and (spec.max_exclusive is None or x < spec.max_exclusive)
        if ok:
            return x
    raise ValueError(f"{name} must be {prefix}{_words(num, spec)}, got {v!r}")


NAMES = tuple(f.name for f in dataclasses.fields(ReconstructionParams))
#: Parameters that define the MLS surface (the rest only change how it is meshed).
SURFACE_PARAMETERS = tuple(f.name for f in dataclasses.fields(ReconstructionParams)
                           if f.metadata["spec"].group == "surface")


def specs() -> dict[str, tuple[Spec, Any]]:
    """name -> (Spec, default), in declaration order."""
    return {f.name: (f.metadata["spec"], f.default) for f in dataclasses.fields(ReconstructionParams)}


def schema(*, client_only: bool = False) -> dict[str, dict]:
    """JSON-ready description of every parameter: type, values or range, default, help, group
    (what the service publishes at /v1/capabilities and validates its forms against)."""
    out = {}
    for name, (spec, default) in specs().items():
        if client_only and not spec.client:
            continue
        entry = {"type": spec.kind.replace("int|none", "int"), "default": default, "help": spec.help,
                 "group": spec.group}
        if spec.values:
            entry["values"] = list(spec.values)
        for key in ("min", "max", "min_exclusive", "max_exclusive"):
            if getattr(spec, key) is not None:
                entry[key] = getattr(spec, key)
        if spec.kind == "int|none":
            entry["nullable"] = True
        out[name] = entry
    return out


def _bounds(spec: Spec) -> list[str]:
    """The range of a numeric parameter in words: [">= 4", "<= 120"] (help text and README)."""
    out = []
    if spec.min is not None or spec.min_exclusive is not None:
        out.append(f">= {spec.min:g}" if spec.min is not None else f"> {spec.min_exclusive:g}")
    if spec.max is not None or spec.max_exclusive is not None:
        out.append(f"<= {spec.max:g}" if spec.max is not None else f"< {spec.max_exclusive:g}")
    return out


def markdown_table() -> str:
    """Every parameter as a markdown table: name, default, values or range, stage, meaning (the
    README's; tests/test_readme.py checks the README holds exactly this)."""
    rows = ["| parameter | default | values or range | stage | meaning |", "|---|---|---|---|---|"]
    for name, (spec, default) in specs().items():
        if spec.values:
            allowed = ", ".join(spec.values)
        else:
            rng = _bounds(spec)
            allowed = ("auto or " if spec.kind.startswith("auto|") else "") + (", ".join(rng) or
                                                                              ("true, false" if spec.kind == "bool" else ""))
            if spec.kind == "int|none":
                allowed = "none or " + allowed
        where = spec.group + ("" if spec.client else " (server limit: RECON_MAX_RESOLUTION in the service)")
        rows.append(f"| `{name}` | {'none' if default is None else default} | {allowed} | {where} | {spec.help} |")
    return "\n".join(rows)


# ---------------------------------------------------------------------- command line

def _cli_type(name: str, spec: Spec):
    num = int if spec.kind.endswith("int") or spec.kind == "int|none" else float

    def parse(text: str):
        if spec.kind.startswith("auto|") and text == "auto":
            return "auto"
        try:
            return num(text)
        except ValueError:
            what = ("'auto' or " if spec.kind.startswith("auto|") else "") + ("an integer" if num is int
                                                                                else "a number")
            raise argparse.ArgumentTypeError(f"--{name.replace('_', '-')} must be {what}, got {text!r}") from None

    parse.__name__ = name
    return parse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """One option per parameter, help text with the default and range (`recon reconstruct`)."""
    groups = {"surface": parser.add_argument_group("surface (the MLS field)"),
              "mesh": parser.add_argument_group("mesh (marching cubes and clean-up)")}
    for name, (spec, default) in specs().items():
        g = groups[spec.group]
        flag = spec.flag or "--" + name.replace("_", "-")
        if spec.kind == "bool":
            # Every boolean defaults to on: its flag turns it off.
            g.add_argument(flag, dest=name, action="store_false", default=default,
                           help=f"turn off (on by default): {spec.help}")
            continue
        if spec.kind == "choice":
            g.add_argument(flag, dest=name, choices=list(spec.values), default=default,
                           help=f"{spec.help} (default {default})")
            continue
        rng = _bounds(spec)
        where = f"; range {', '.join(rng)}" if rng else ""
        shown = f" (default {default}){where}" if default is not None else (f" (range {', '.join(rng)})" if rng else "")
        g.add_argument(flag, dest=name, type=_cli_type(name, spec), default=default,
                       metavar=name.upper(), help=f"{spec.help}{shown}")


def from_args(args: argparse.Namespace) -> ReconstructionParams:
    """The parameters parsed by `add_arguments`."""
    return ReconstructionParams(**{name: getattr(args, name) for name in NAMES})
