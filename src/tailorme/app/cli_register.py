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


def _register(path: Path, vertices, faces, template, sex: str, progress=None,
              shown: str | None = None):
    from ..register.registration import register_scan

    def log(msg: str) -> None:
        if progress is not None:
            progress.stage(f"registering {shown or path.name}: {msg}")

    return register_scan((vertices, faces), template, sex, name=str(path), log=log)


def load_input(path: Path, template, sex: str | tuple[str, ...],
               register: bool = True) -> tuple:
    """(skin (23752, 3) m in the model frame, report dict) of the scan file ``path``.

    In template topology: :func:`~tailorme.core.meshio.load_scan`. Otherwise, with
    ``register``, the registration's standing skin (one note line on stderr; the report holds
    the registration's under ``registration``), else one error line. ``sex``: the posable
    body's; a tuple of sexes (``--sex auto``) gives ``({sex: skin}, {sex: report})``, one
    registration per sex where the scan needs one (its correspondence depends on the sex: a
    man registered with the female body came out 22.7 mm off the truth per vertex, 2.8 with
    the male, at the same 0.4 mm residual), the same skin for all where it does not."""
    from ..core.meshio import in_template_topology, load_scan, read_scan_file
    from ..core.template import N_SKIN

    sexes = (sex,) if isinstance(sex, str) else tuple(sex)
    path, v, f = read_scan_file(path)
    if in_template_topology(v, f, template):
        scan = load_scan(path, template)
        if isinstance(sex, str):
            return scan.skin, scan.report
        return {k: scan.skin for k in sexes}, {k: scan.report for k in sexes}
    what = f"{len(v)} points" if len(f) == 0 else f"{len(v)} vertices"
    if not register:
        raise InvalidInputError(
            f"{path}: {what}, not in the template's topology ({N_SKIN} vertices): drop "
            f"--no-register to register it first, or run 'tailorme register'")
    each = f" once for each sex, {' and '.join(sexes)} (--sex names one;" if len(sexes) > 1 \
        else " ("
    typer.echo(f"note: {path.name} has {what}, not the template's topology: registering it "
               f"to the template first{each} --no-register refuses instead)", err=True)
    skins, reports = {}, {}
    for k in sexes:
        with Progress() as prog:
            name = f"{path.name} as {k}" if len(sexes) > 1 else path.name
            prog.stage(f"registering {name}")
            reg = _register(path, v, f, template, k, prog, name)
        res = reg.report["residuals"]
        typer.echo(f"registered{' as ' + k if len(sexes) > 1 else ''} in "
                   f"{reg.report['seconds']['total']:.1f} s: residuals "
                   f"{res['template_to_scan_outside_e']['mean_mm']:.2f} mm template -> scan, "
                   f"{res['scan_to_template_outside_e']['mean_mm']:.2f} mm scan -> template "
                   f"(mean outside E)", err=True)
        skins[k], reports[k] = reg.skin, {"path": path.name, "registered": True,
                                          "transform": reg.report["transform"],
                                          "registration": reg.report}
    if isinstance(sex, str):
        return skins[sex], reports[sex]
    return skins, reports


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
