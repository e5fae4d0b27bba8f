"""``tailorme register``, and the registration step of ``fit``, ``edit`` and ``measure``.

:func:`load_input` is how those commands read their scan: a skin already in template topology
is checked and aligned as before (:func:`tailorme.core.meshio.load_scan`); any other mesh or
point cloud is registered to the template first (:func:`tailorme.register.registration.
register_scan`), with one note line saying so, unless ``--no-register`` asks for a refusal.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Optional

import typer

from ..core.sex import Sex
from ..errors import InvalidInputError
from .options import JSON, REQUIRED_SEX, Progress, check_output_file

#: Mesh formats ``tailorme register`` writes (from the suffix of ``-o``).
OUT_SUFFIXES = (".obj", ".ply", ".off")


def _register(path: Path, vertices, faces, template, sex: str, progress=None):
    from ..register.registration import register_scan

    def log(msg: str) -> None:
        if progress is not None:
            progress.stage(f"registering {path.name}: {msg}")

    return register_scan((vertices, faces), template, sex, name=str(path), log=log)


def load_input(path: Path, template, sex: str | None, register: bool = True) -> tuple:
    """(skin (23752, 3) m in the model frame, report dict) of the scan file ``path``.

    In template topology: :func:`~tailorme.core.meshio.load_scan`. Otherwise, with
    ``register`` and a ``sex`` (None: ``--sex auto``), the registration's standing skin (one
    note line on stderr; the report holds the registration's under ``registration``), else
    one error line."""
    from ..core.meshio import in_template_topology, load_scan, read_scan_file
    from ..core.template import N_SKIN

    path, v, f = read_scan_file(path)
    if in_template_topology(v, f, template):
        scan = load_scan(path, template)
        return scan.skin, scan.report
    what = f"{len(v)} points" if len(f) == 0 else f"{len(v)} vertices"
    if register and sex is None:
        raise InvalidInputError(
            f"{path}: {what}, not in the template's topology ({N_SKIN} vertices): registering "
            f"it fits a body of one sex, so give --sex female or male (--sex auto picks the "
            f"model for skins in template topology)")
    if not register:
        raise InvalidInputError(
            f"{path}: {what}, not in the template's topology ({N_SKIN} vertices): drop "
            f"--no-register to register it first, or run 'tailorme register'")
    typer.echo(f"note: {path.name} has {what}, not the template's topology: registering it "
               f"to the template first (--no-register refuses instead)", err=True)
    with Progress() as prog:
        prog.stage(f"registering {path.name}")
        reg = _register(path, v, f, template, sex, prog)
    res = reg.report["residuals"]
    typer.echo(f"registered in {reg.report['seconds']['total']:.1f} s: residuals "
               f"{res['template_to_scan_outside_e']['mean_mm']:.2f} mm template -> scan, "
               f"{res['scan_to_template_outside_e']['mean_mm']:.2f} mm scan -> template "
               f"(mean outside E)", err=True)
    report = {"path": path.name, "registered": True, "transform": reg.report["transform"],
              "registration": reg.report}
    return reg.skin, report


def register_cmd(scan: Path = typer.Argument(..., help="body scan: any OBJ/PLY/STL/OFF mesh "
                                             "or point cloud (PLY/XYZ), any units and frame"),
                 out: Path = typer.Option(..., "-o", "--out", help="output mesh (.obj, .ply "
                                          "or .off); <stem>_in_scan beside it"),
                 sex: Sex = REQUIRED_SEX, json_path: Optional[Path] = JSON):
    """Register a scan of any topology to the template: a skin in template topology, standing
    pose and model frame, and the same in the scan's own pose, frame and units."""
    from ..core.io import write_text_atomic
    from ..core.meshio import read_scan_file
    from ..core.template import load_template
    from ..register.registration import write_registration

    t0 = time.perf_counter()
    suffix = out.suffix.lower()
    if suffix not in OUT_SUFFIXES:
        raise InvalidInputError(f"-o {out}: unknown mesh format {out.suffix or '(none)'!r} "
                                f"(use {', '.join(OUT_SUFFIXES)})")
    check_output_file(out, "-o")
    check_output_file(json_path)
    template = load_template()
    path, v, f = read_scan_file(scan)
    with Progress() as prog:
        prog.stage(f"registering {path.name}")
        reg = _register(path, v, f, template, sex.value, prog)
    out.parent.mkdir(parents=True, exist_ok=True)
    files = write_registration(reg, out, template)
    rep = reg.report
    res = rep["residuals"]
    e = ", ".join(f"{k} from the {v['source']}" for k, v in rep["excluded_region"].items())
    typer.echo(f"units {rep['units']}, up {rep['up_axis']}, facing {rep['facing_axis']}; "
               f"largest pose difference removed {max(rep['pose_difference_deg'].values()):.1f} "
               f"deg; {e}", err=True)
    typer.echo(f"residuals outside E: template -> scan "
               f"{res['template_to_scan_outside_e']['mean_mm']:.2f} mm mean "
               f"({res['template_to_scan_outside_e']['p95_mm']:.2f} p95), scan -> template "
               f"{res['scan_to_template_outside_e']['mean_mm']:.2f} mm mean "
               f"({res['scan_to_template_outside_e']['p95_mm']:.2f} p95)")
    summary = {**rep, "files": [str(p) for p in files],
               "wall_seconds": round(time.perf_counter() - t0, 3)}
    if json_path is not None:
        write_text_atomic(json_path, json.dumps(summary, indent=1))
    typer.echo(f"wrote {len(files)} files in {summary['wall_seconds']:.1f} s")


def register(app: typer.Typer) -> None:
    """Add ``tailorme register`` to the main app."""
    app.command("register")(register_cmd)
