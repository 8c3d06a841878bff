"""Pictures of a reconstruction's accuracy: the mesh coloured by its distance to the truth, with a
scalar bar, beside the precision/recall curve over tau (`recon evaluate --plot`).

The mesh view is pyvista's off-screen renderer (VTK: per-vertex scalars with a colour map and a
scalar bar are what users of this field expect to look at, and our ray caster shades geometry
only); the curve and the layout are matplotlib. Both are imported here only, so nothing else
pays for them.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .metrics import ErrorProfile, error_profile

__all__ = ["error_figure", "PLOT_SIZE"]

#: Width and height of the mesh view in pixels (the figure adds the curve beside it).
PLOT_SIZE = (800, 640)
#: The colour scale ends at this quantile of the vertex distances (one far vertex would wash
#: the rest into one colour); the bar says so.
COLOUR_QUANTILE = 0.99


def _mesh_view(mesh, distance: np.ndarray, *, vmax: float, azimuth: float, elevation: float) -> np.ndarray:
    import pyvista as pv

    faces = np.asarray(mesh.faces, dtype=np.int64)
    poly = pv.PolyData(np.asarray(mesh.vertices, dtype=np.float64),
                       np.hstack([np.full((len(faces), 1), 3, dtype=np.int64), faces]).ravel())
    poly["distance to truth"] = np.nan_to_num(distance, nan=vmax)
    plotter = pv.Plotter(off_screen=True, window_size=PLOT_SIZE)
    plotter.set_background("white")
    plotter.add_mesh(poly, scalars="distance to truth", cmap="viridis", clim=(0.0, vmax), smooth_shading=True,
                     scalar_bar_args={"title": f"distance to truth (scale to the {100 * COLOUR_QUANTILE:g}th "
                                               f"percentile)", "color": "black", "fmt": "%.2g"})
    plotter.camera_position = "iso"
    plotter.camera.azimuth = azimuth
    plotter.camera.elevation = elevation
    plotter.reset_camera()
    image = plotter.screenshot(return_img=True)
    plotter.close()
    return image


def error_figure(mesh, truth, path, *, tau: float | None = None, n_samples: int = 100_000, rng=0,
                 field_resolution: int = 128, azimuth: float = 30.0, elevation: float = 20.0,
                 profile: ErrorProfile | None = None) -> ErrorProfile:
    """Write a PNG: the mesh coloured by each vertex's exact distance to `truth` (a mesh, cloud or
    Field) and the precision, recall and F-score curves over tau (the chosen `tau` marked;
    default 0.5 % of the truth's diagonal, as `metrics.evaluate`).

    Returns
    -------
    ErrorProfile
        The distances the picture shows.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    prof = profile or error_profile(mesh, truth, n_samples=n_samples, rng=rng, field_resolution=field_resolution)
    finite = prof.vertex[np.isfinite(prof.vertex)]
    vmax = float(np.quantile(finite, COLOUR_QUANTILE)) if finite.size else 1.0
    view = _mesh_view(mesh, prof.vertex, vmax=max(vmax, 1e-12), azimuth=azimuth, elevation=elevation)
    tau = 0.005 * prof.diagonal if tau is None else float(tau)
    both = np.concatenate([prof.mesh_to_truth, prof.truth_to_mesh])
    reach = float(np.quantile(both, 0.99)) if both.size else tau
    taus = np.linspace(0.0, max(1.2 * tau, 3.0 * reach), 300)[1:]  # where the curves move, and tau
    precision = np.searchsorted(np.sort(prof.mesh_to_truth), taus, side="right") / prof.mesh_to_truth.size
    recall = np.searchsorted(np.sort(prof.truth_to_mesh), taus, side="right") / prof.truth_to_mesh.size
    with np.errstate(invalid="ignore", divide="ignore"):
        f = np.where(precision + recall > 0, 2 * precision * recall / (precision + recall), 0.0)
    fig, (ax_img, ax) = plt.subplots(1, 2, figsize=(13, 5.5), gridspec_kw={"width_ratios": [1.25, 1]})
    ax_img.imshow(view)
    ax_img.set_axis_off()
    ax_img.set_title("mesh coloured by its distance to the truth")
    ax.plot(taus, precision, label="precision (mesh within tau of truth)")
    ax.plot(taus, recall, label="recall (truth within tau of mesh)")
    ax.plot(taus, f, label="F-score", color="black")
    ax.axvline(tau, color="grey", linestyle="--", label=f"tau = {tau:.3g}")
    ax.set_xlabel("tau (the files' units)")
    ax.set_ylim(0.0, 1.02)
    ax.set_xlim(0.0, taus[-1])
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right")
    ax.set_title("precision / recall over tau")
    fig.tight_layout()
    fig.savefig(Path(path), dpi=100)
    plt.close(fig)
    return prof
