"""The ``tailorme`` command line.

Bad input ends with one line on stderr (``tailorme: error: ...``) and exit code 2; nothing is
written then (every writer is atomic).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Optional

import typer

from ..errors import TailorMeError
from . import cli_learn
from .options import COLL, DEVICE, FORMAT, JSON, METHOD, MODEL, SEX, check_format

app = typer.Typer(add_completion=False, no_args_is_help=True,
                  help="TailorMe: anatomically constrained volumetric human shape model.")


@app.command()
def demo(out: Path = typer.Option(Path("tailorme-demo"), "-o", "--out", help="output folder"),
         fmt: str = typer.Option("obj", "--format", help="mesh format: obj, ply, off or glb"),
         sex: str = typer.Option("female", "--sex", help="male or female"),
         scan: Optional[Path] = typer.Option(None, "--scan", help="skin to edit (default: the "
                                             "template's mean skin)"),
         method: str = typer.Option("fast", "--method", help="fit method: fast or paper"),
         transfer: bool = typer.Option(False, "--transfer", help="the volumetric transfer "
                                       "demo instead (mean tissue on two skeletons)")):
    """Fit a scan, shorten the arms by 38 mm and the waist by 50 mm, post-process, export."""
    from .demo import run_demo, run_transfer_demo
    from ..core.template import load_template

    template = load_template()
    if transfer:
        check_format(fmt)
        run_transfer_demo(template, out, fmt=fmt, log=typer.echo)
        return
    check_format(fmt, glb=True)
    if sex not in ("male", "female"):
        raise TailorMeError(f"unknown sex {sex!r} (use male or female)")
    if method not in ("fast", "paper"):
        raise TailorMeError(f"unknown fit method {method!r} (use fast or paper)")
    skin = _load_scan(scan) if scan is not None else None
    run_demo(template, out, fmt=fmt, sex=sex, scan=skin, method=method, log=typer.echo)


@app.command("measure")
def measure_cmd(skin: Path = typer.Argument(..., help="skin mesh in template topology"),
                wrap: Optional[Path] = typer.Option(None, "--wrap",
                                                    help="skeleton wrap (cut or full)"),
                json_path: Optional[Path] = typer.Option(None, "--json", help="write JSON here")):
    """Print the seven TailorMe measurements (girths from the skin, lengths from the wrap)."""
    from ..core.io import write_text_atomic
    from ..core.measure import format_table, measure_skin, measure_wrap
    from ..core.meshio import load_skin, load_wrap
    from ..core.template import load_template

    template = load_template()
    values = {}
    if wrap is not None:
        values.update(measure_wrap(load_wrap(wrap, template), template))
    values.update(measure_skin(load_skin(skin, template), template))
    typer.echo(format_table(values))
    if json_path is not None:
        write_text_atomic(json_path, json.dumps({"unit": "m", "measurements": values}, indent=2))


# --------------------------------------------------------------------------------------------
# fit / edit / sample


def _pipeline(sex: str, model: Optional[Path], device: str, method: str, collisions: str,
              bones: bool = True):
    from ..shape.fit import FitConfig
    from ..shape.pipeline import Pipeline
    from ..shape.post import POST_COLLISION, PostConfig
    from ..shape.model import TailorMe
    from ..core.template import load_template

    if sex not in ("male", "female"):
        raise TailorMeError(f"unknown sex {sex!r} (use male or female)")
    if collisions not in ("paper", "viewer"):
        raise TailorMeError(f"unknown collision mode {collisions!r} (use paper or viewer)")
    if device != "cpu" and not device.startswith(("cuda", "mps")):
        raise TailorMeError(f"unknown device {device!r} (use cpu or cuda)")
    template = load_template()
    m = TailorMe.load(str(model) if model is not None else sex, template, device=device)
    if model is not None and m.sex != sex:
        typer.echo(f"note: {model} is a {m.sex} model", err=True)
    return Pipeline(m, FitConfig(method=method),
                    PostConfig(collision=POST_COLLISION.replace(mode=collisions), bones=bones))


def _write_outcome(out: Path, stem: str, oc, template, fmt: str) -> list[Path]:
    from ..shape.export import export_body

    return export_body(out, stem, oc.layers, template, fmt, full_wrap=oc.post.full_wrap,
                       bones=oc.post.bones)


def _finish(summary: dict, files: list[Path], json_path: Optional[Path], t0: float) -> None:
    import time as _time

    from ..core.io import write_text_atomic

    summary["files"] = [str(f) for f in files]
    summary["wall_seconds"] = _time.perf_counter() - t0
    if json_path is not None:
        write_text_atomic(json_path, json.dumps(summary, indent=1))
    typer.echo(f"wrote {len(files)} files in {summary['wall_seconds']:.1f} s")


def _load_scan(skin: Path):
    from ..core.meshio import load_skin
    from ..core.template import load_template

    return load_skin(skin, load_template())


@app.command("fit")
def fit_cmd(skin: Path = typer.Argument(..., help="skin mesh in template topology (metres)"),
            out: Path = typer.Option(..., "-o", "--out", help="output folder"),
            sex: str = SEX, model: Optional[Path] = MODEL, device: str = DEVICE,
            fmt: str = FORMAT, json_path: Optional[Path] = JSON, method: str = METHOD,
            collisions: str = COLL):
    """Fit the model to a skin: its skeleton wrap, bones and measurements."""
    import time as _time

    from ..core.measure import format_table

    t0 = _time.perf_counter()
    check_format(fmt, glb=True)
    scan = _load_scan(skin)
    pipe = _pipeline(sex, model, device, method, collisions)
    typer.echo(f"fitting {skin.name} ({method}) ...", err=True)
    oc = pipe.fit(scan)
    typer.echo(f"fit: skin MAE {oc.skin_mae_mm:.2f} mm in {oc.seconds['fit']:.2f} s; post-"
               f"processing {oc.seconds['post']:.2f} s; {oc.post.intersections} intersections",
               err=True)
    typer.echo(format_table(oc.after))
    files = _write_outcome(out, "fit", oc, pipe.template, fmt)
    _finish(oc.summary(), files, json_path, t0)


_MEAS_HELP = "change in metres"


@app.command("edit")
def edit_cmd(skin: Path = typer.Argument(..., help="skin mesh in template topology (metres)"),
             out: Path = typer.Option(..., "-o", "--out", help="output folder"),
             torso_length: Optional[float] = typer.Option(None, "--torso-length", help=_MEAS_HELP),
             arm_length: Optional[float] = typer.Option(None, "--arm-length", help=_MEAS_HELP),
             leg_length: Optional[float] = typer.Option(None, "--leg-length", help=_MEAS_HELP),
             chest: Optional[float] = typer.Option(None, "--chest", help=_MEAS_HELP),
             waist: Optional[float] = typer.Option(None, "--waist", help=_MEAS_HELP),
             abdomen: Optional[float] = typer.Option(None, "--abdomen", help=_MEAS_HELP),
             hip: Optional[float] = typer.Option(None, "--hip", help=_MEAS_HELP),
             target: list[str] = typer.Option([], "--target", help="NAME=METRES absolute value"),
             latent: list[str] = typer.Option([], "--latent", help="INDEX=VALUE free latent"),
             sex: str = SEX, model: Optional[Path] = MODEL, device: str = DEVICE,
             fmt: str = FORMAT, json_path: Optional[Path] = JSON, method: str = METHOD,
             collisions: str = COLL):
    """Fit a skin, change measurements locally (delta manipulation), post-process, export."""
    import time as _time

    from ..shape.edit import EditRequest
    from ..core.measure import format_table

    t0 = _time.perf_counter()
    check_format(fmt, glb=True)
    changes = {k: v for k, v in (("torso_length", torso_length), ("arm_length", arm_length),
                                 ("leg_length", leg_length), ("chest", chest), ("waist", waist),
                                 ("abdomen", abdomen), ("hip", hip)) if v is not None}
    request = EditRequest(changes, _pairs(target, "--target", float),
                          _pairs(latent, "--latent", float, key=int))
    if not (request.changes or request.targets or request.latents):
        raise TailorMeError("nothing to edit: give a measurement change, --target or --latent")
    from ..core.measure import MEASUREMENTS

    for k in request.targets:
        if k not in MEASUREMENTS:
            raise TailorMeError(f"unknown measurement {k!r} (known: {', '.join(MEASUREMENTS)})")
    scan = _load_scan(skin)
    pipe = _pipeline(sex, model, device, method, collisions)
    typer.echo(f"fitting and editing {skin.name} ...", err=True)
    oc = pipe.edit(scan, request)
    typer.echo(f"fit {oc.seconds['fit']:.2f} s (skin MAE {oc.skin_mae_mm:.2f} mm), edit "
               f"{oc.seconds['edit']:.2f} s, post-processing {oc.seconds['post']:.2f} s, "
               f"{oc.post.intersections} intersections", err=True)
    typer.echo(format_table(oc.before, oc.after))
    files = _write_outcome(out, "edit", oc, pipe.template, fmt)
    _finish(oc.summary(), files, json_path, t0)


def _pairs(items: list[str], flag: str, cast, key=str) -> dict:
    out = {}
    for it in items:
        name, sep, value = it.partition("=")
        try:
            if not sep:
                raise ValueError
            out[key(name.strip())] = cast(value)
        except ValueError:
            raise TailorMeError(f"{flag} {it!r}: expected NAME=VALUE") from None
    return out


@app.command("sample")
def sample_cmd(out: Path = typer.Option(..., "-o", "--out", help="output folder"),
               n: int = typer.Option(1, "--n", help="number of people"),
               seed: int = typer.Option(0, "--seed"),
               scale: float = typer.Option(1.0, "--scale", help="spread (1 = population SD)"),
               sex: str = SEX, model: Optional[Path] = MODEL, device: str = DEVICE,
               fmt: str = FORMAT, json_path: Optional[Path] = JSON, collisions: str = COLL,
               bones: bool = typer.Option(True, "--bones/--no-bones")):
    """Draw new people from the model's latent distribution (post-processed layers)."""
    import time as _time

    t0 = _time.perf_counter()
    check_format(fmt, glb=True)
    if n < 1:
        raise TailorMeError(f"--n must be at least 1, got {n}")
    pipe = _pipeline(sex, model, device, "fast", collisions, bones=bones)
    files, people = [], []
    with typer.progressbar(length=n, label=f"sampling {n} {sex} people", file=sys.stderr) as bar:
        for i, oc in enumerate(pipe.sample(n, seed, scale, progress=lambda d, t: bar.update(1))):
            files += _write_outcome(out, f"sample{i:04d}", oc, pipe.template, fmt)
            s = oc.summary()
            people.append({k: s[k] for k in ("latent", "measurements_after", "intersections",
                                              "wrap_vertices_outside_skin", "seconds")})
    total = sum(p["intersections"] for p in people)
    typer.echo(f"{n} people, {total} intersections in all")
    _finish({"n": n, "seed": seed, "sex": sex, "intersections": total, "people": people},
            files, json_path, t0)


cli_learn.register(app)


def main(argv: list[str] | None = None) -> int:
    """Entry point: run the app, turning user errors into one line and exit code 2."""
    try:
        rc = app(args=argv, prog_name="tailorme", standalone_mode=False)
    except TailorMeError as exc:
        typer.echo(f"tailorme: error: {exc}", err=True)
        return 2
    except typer.Exit as exc:
        return exc.exit_code
    except typer.Abort:
        typer.echo("tailorme: aborted", err=True)
        return 1
    except Exception as exc:  # click usage errors carry their own exit code
        import click

        if isinstance(exc, click.ClickException):
            exc.show()
            return exc.exit_code
        raise
    return rc if isinstance(rc, int) else 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
