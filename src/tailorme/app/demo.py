"""``tailorme demo``: the main job on built-in defaults (paper Fig. 9), and the transfer demo.

:func:`run_demo`: fit the shipped model to a scan (default: the template's mean skin), infer
its skeleton, shorten the arms by 38 mm and reduce the waist by 50 mm by delta manipulation,
post-process, write skin / skeleton wrap / bones before and after, a PNG with before, after and
the per-vertex displacement, the measurement table and ``demo.json``.

:func:`run_transfer_demo` (``tailorme demo --transfer``): the template's mean soft tissue on two
skeletons, the artist's female template and the mean skeleton scaled.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..core.io import write_mesh, write_text_atomic
from ..core.layers import Layers
from ..core.measure import format_table, measure
from ..core.template import Template
from ..population.transfer import VolumetricTransfer

#: The scaled skeleton of the demo: 6 % taller, 3 % wider, about the point between the heels.
DEMO_SCALE = (1.03, 1.06, 1.03)


@dataclass(frozen=True)
class DemoResult:
    """Paths written and the measurements (metres) of every body."""

    out_dir: Path
    files: list[Path]
    measurements: dict[str, dict[str, float]]
    inverted: dict[str, int]
    seconds: float


def foot_point(skin: np.ndarray) -> np.ndarray:
    """(3,) midpoint of the two heel vertices (5283, 15901 of the template skin) on the floor."""
    return 0.5 * (skin[5283] + skin[15901])


def run_transfer_demo(template: Template, out_dir: Path, fmt: str = "obj", log=print) -> DemoResult:
    t0 = time.perf_counter()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    vt = VolumetricTransfer(template)
    mean = Layers.mean(template)
    female = vt.skeleton_only(template.template_wrap("female"))
    scaled = mean.scaled(DEMO_SCALE, center=foot_point(mean.skin))
    bodies = {
        "mean": mean,
        "mean_tissue_on_female_skeleton": vt(mean, female),
        "mean_tissue_on_scaled_skeleton": vt(mean, scaled),
    }
    log(f"transferred the mean soft tissue onto 2 skeletons in {time.perf_counter() - t0:.1f} s")
    files: list[Path] = []
    for name, ly in bodies.items():
        files.append(write_mesh(out_dir / f"{name}_skin.{fmt}", ly.skin, template.skin_faces))
        files.append(write_mesh(out_dir / f"{name}_wrap.{fmt}", ly.wrap, template.wrap_faces))
    values = {name: measure(ly, template) for name, ly in bodies.items()}
    inverted = {name: int(vt.layer.count_inverted(ly.sample())) for name, ly in bodies.items()}
    for name in list(bodies)[1:]:
        log(f"\n{name} (before = mean):")
        log(format_table(values["mean"], values[name]))
    log("\ninverted soft-tissue tets: " + ", ".join(f"{k} {v}" for k, v in inverted.items()))
    try:
        files.append(_picture(template, bodies, out_dir / "demo.png"))
    except ImportError as exc:  # pragma: no cover - matplotlib is a dependency
        log(f"no picture: {exc}")
    summary = {"measurements_m": values, "inverted_tets": inverted,
               "scale": list(DEMO_SCALE), "frames": vt.frames}
    write_text_atomic(out_dir / "demo.json", json.dumps(summary, indent=2))
    files.append(out_dir / "demo.json")
    seconds = time.perf_counter() - t0
    log(f"\nwrote {len(files)} files to {out_dir} in {seconds:.1f} s")
    return DemoResult(out_dir, files, values, inverted, seconds)


def _picture(template: Template, bodies: dict[str, Layers], path: Path) -> Path:
    from ..core.render import MeshStyle, Panel, render_layers

    panels = []
    for name, ly in bodies.items():
        panels.append(Panel(name.replace("_", " "), [
            MeshStyle(ly.wrap, template.wrap_faces, color=(0.945, 0.859, 0.694)),
            MeshStyle(ly.skin, template.skin_faces, color=(0.698, 0.631, 0.808), alpha=0.35),
        ]))
    render_layers(path, panels, views=("front", "side"))
    return path


#: The main demo's edit (paper Fig. 9): arms 38 mm shorter, waist 50 mm smaller.
DEMO_EDIT = {"arm_length": -0.038, "waist": -0.05}


@dataclass(frozen=True)
class MainDemoResult:
    out_dir: Path
    files: list[Path]
    summary: dict
    seconds: float


def run_demo(template: Template, out_dir: Path, fmt: str = "obj", sex: str = "female",
             scan: np.ndarray | None = None, model=None, method: str = "fast",
             log=print) -> MainDemoResult:
    """Fit, edit (``DEMO_EDIT``), post-process and export; see the module docstring."""
    from ..shape.edit import EditRequest, leg_skin_vertices
    from ..shape.export import export_body
    from ..shape.fit import FitConfig
    from ..shape.pipeline import Pipeline
    from ..shape.model import TailorMe

    t0 = time.perf_counter()
    out_dir = Path(out_dir)
    model = model or TailorMe.load(sex, template)
    scan = template.mean_skin.copy() if scan is None else scan
    pipe = Pipeline(model, FitConfig(method=method)).warm()
    log(f"loaded the {model.sex} model and built the operators in {time.perf_counter() - t0:.1f} s")
    fitted = pipe.fit(scan)
    log(f"fit ({method}): skin MAE {fitted.skin_mae_mm:.2f} mm in {fitted.seconds['fit']:.2f} s,"
        f" post-processing {fitted.seconds['post']:.2f} s")
    edited = pipe.edit(scan, EditRequest(dict(DEMO_EDIT)))
    log(f"edit (arms -38 mm, waist -50 mm): {edited.seconds['edit']:.2f} s, post-processing "
        f"{edited.seconds['post']:.2f} s, {edited.post.intersections} intersections")
    log("")
    log(format_table(fitted.after, edited.after))
    disp = np.linalg.norm(edited.layers.skin - fitted.layers.skin, axis=1) * 1000.0
    legs = leg_skin_vertices(template)
    files = export_body(out_dir, "before", fitted.layers, template, fmt, fitted.post.full_wrap,
                        fitted.post.bones)
    files += export_body(out_dir, "after", edited.layers, template, fmt, edited.post.full_wrap,
                         edited.post.bones)
    files.append(_edit_picture(template, fitted, edited, disp, out_dir / "demo.png"))
    summary = {"sex": model.sex, "method": method, "edit_m": DEMO_EDIT,
               "fit": fitted.summary(), "edit": edited.summary(),
               "leg_skin_displacement_mm": {"mean": float(disp[legs].mean()),
                                            "max": float(disp[legs].max())},
               "skin_displacement_mm": {"mean": float(disp.mean()), "max": float(disp.max())}}
    write_text_atomic(out_dir / "demo.json", json.dumps(summary, indent=1))
    files.append(out_dir / "demo.json")
    seconds = time.perf_counter() - t0
    log(f"\nleg skin moved by {disp[legs].mean():.2f} mm on average; wrote {len(files)} files "
        f"to {out_dir} in {seconds:.1f} s")
    return MainDemoResult(out_dir, files, summary, seconds)


def _edit_picture(template: Template, before, after, disp_mm: np.ndarray, path: Path) -> Path:
    """Before / after (skin translucent over wrap) and the skin displacement map (Fig. 9)."""
    from ..core.render import MeshStyle, Panel, render_layers

    bone, skin = (0.945, 0.859, 0.694), (0.698, 0.631, 0.808)

    def body(ly):
        return [MeshStyle(ly.wrap, template.wrap_faces, color=bone),
                MeshStyle(ly.skin, template.skin_faces, color=skin, alpha=0.35)]

    hi = max(float(np.percentile(disp_mm, 99.5)), 1.0)
    panels = [Panel("before (fit)", body(before.layers)), Panel("after edit", body(after.layers)),
              Panel("skin displacement", [MeshStyle(after.layers.skin, template.skin_faces,
                                                    scalars=disp_mm, clim=(0.0, hi),
                                                    cmap="viridis", label="mm")])]
    return render_layers(path, panels, views=("front", "side"))
