"""The report's pictures: error maps (paper Fig. 7), edit motion (Fig. 10) and decoupling plots.

Per-vertex maps are (23752,) arrays in mm drawn on the template's mean skin, one column per
model on one colour scale, so columns compare; every function writes one PNG atomically and
returns its path.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np


def _skin_panels(template, maps: dict, cmap: str, label: str):
    from ..core.render import MeshStyle, Panel

    vals = np.concatenate([np.asarray(v, float).ravel() for v in maps.values()])
    vals = vals[np.isfinite(vals)]
    # one scale for every column, saturating at the 99th percentile of all of them: one model
    # far off (a short ablation run) must not wash out the others
    hi = float(np.percentile(vals, 99)) if len(vals) else 1.0
    top = float(vals.max()) if len(vals) else 1.0
    if top > hi * 1.01:
        label = f"{label}, saturated at {hi:.0f} (max {top:.0f})"
    return [Panel(name, [MeshStyle(template.mean_skin, template.skin_faces, scalars=v,
                                   cmap=cmap, clim=(0.0, max(hi, 1e-6)), label=label)])
            for name, v in maps.items()], hi


def map_grid(path: str | os.PathLike, template, maps: dict, label: str,
             views=("front", "back"), cmap: str = "viridis") -> Path:
    """PNG of ``maps`` (name -> (23752,) mm), one column each, rows ``views``."""
    from ..core.render import render_layers

    panels, _ = _skin_panels(template, maps, cmap, label)
    return render_layers(path, panels, views=views)


def edit_examples(path: str | os.PathLike, template, examples: dict) -> Path:
    """PNG of one body's layers as fitted and after each edit (``examples``: title -> (wrap
    (13391, 3), skin (23752, 3))), the skin translucent over the skeleton wrap, front and
    side (paper Fig. 9 style)."""
    from ..core.render import SKIN_COLOR, WRAP_COLOR, MeshStyle, Panel, render_layers

    panels = [Panel(title, [MeshStyle(w, template.wrap_faces, WRAP_COLOR),
                            MeshStyle(s, template.skin_faces, SKIN_COLOR, alpha=0.35)])
              for title, (w, s) in examples.items()]
    return render_layers(path, panels, views=("front", "side"))


def decoupling_plot(path: str | os.PathLike, rows: dict, title: str) -> Path:
    """PNG: left, the latent swap against the reconstruction of the same product samples
    (wrap and skin MAE, mm) for every row that has both; right, each soft-tissue latent's
    wrap / skin displacement ratio, sorted (0: the latent leaves the skeleton alone)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from ..core.io import atomic_path

    names = [n for n, r in rows.items() if r.get("swap_wrap_mae_mm") is not None]
    fig = Figure(figsize=(11, 4), dpi=100)
    FigureCanvasAgg(fig)
    ax, bx = fig.subplots(1, 2)
    w = 0.2
    x = np.arange(len(names))
    for i, (key, lab) in enumerate((("recon_wrap_mae_mm", "wrap, reconstruction"),
                                    ("swap_wrap_mae_mm", "wrap, swap"),
                                    ("recon_skin_mae_mm", "skin, reconstruction"),
                                    ("swap_skin_mae_mm", "skin, swap"))):
        ax.bar(x + (i - 1.5) * w, [rows[n][key] for n in names], w, label=lab)
    ax.set_xticks(x, names, rotation=20, ha="right", fontsize=8)
    ax.set_ylabel("MAE [mm]")
    ax.set_title("latent swap vs reconstruction (Cartesian ground truth)", fontsize=9)
    ax.legend(fontsize=7)
    for n in names:
        r = rows[n].get("tissue_ratio_per_latent")
        if r:
            bx.plot(np.sort(r)[::-1], label=n)
    bx.set_xlabel("soft-tissue latent (sorted)")
    bx.set_ylabel("wrap / skin displacement")
    bx.set_title("each soft-tissue latent alone, +-2 SD", fontsize=9)
    bx.legend(fontsize=7)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    return path
