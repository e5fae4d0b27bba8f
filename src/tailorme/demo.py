"""``tailorme demo``: the foundation on built-in defaults.

Transfers the template's mean soft tissue onto two skeletons, the artist's female template
(``template_female_skel.off``, its E from the same file) and the mean skeleton scaled, measures
all bodies, writes the meshes and a before/after picture.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .io import write_mesh, write_text_atomic
from .layers import Layers
from .measure import format_table, measure
from .template import Template
from .transfer import VolumetricTransfer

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
    """(3,) midpoint of the two heel vertices on the floor (reference-viewer.md 1)."""
    return 0.5 * (skin[5283] + skin[15901])


def run_demo(template: Template, out_dir: Path, fmt: str = "obj", log=print) -> DemoResult:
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
    from .render import MeshStyle, Panel, render_layers

    panels = []
    for name, ly in bodies.items():
        panels.append(Panel(name.replace("_", " "), [
            MeshStyle(ly.wrap, template.wrap_faces, color=(0.945, 0.859, 0.694)),
            MeshStyle(ly.skin, template.skin_faces, color=(0.698, 0.631, 0.808), alpha=0.35),
        ]))
    render_layers(path, panels, views=("front", "side"))
    return path
