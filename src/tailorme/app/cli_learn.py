"""``tailorme population``, ``train`` and ``evaluate``: the data and learning commands."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Optional

import typer

from ..errors import TailorMeError
from .options import check_format

population_app = typer.Typer(no_args_is_help=True, help="Build and inspect populations.")


@population_app.command("build")
def population_build(
        sex: str = typer.Option(..., "--sex", help="male or female"),
        n: int = typer.Option(200, "--n", help="number of subjects"),
        seed: int = typer.Option(0, "--seed", help="random seed (the build is deterministic)"),
        out: Path = typer.Option(..., "--out", help="output folder"),
        fmt: str = typer.Option("ply", "--format", help="mesh format: ply, obj or off")):
    """Generate an open population of skeleton/skin pairs from the Anny body model."""
    from ..population.anny import PopulationConfig, build_population
    from ..population.subjects import describe, population_values, summary_figure
    from ..core.template import load_template

    check_format(fmt)
    if sex not in ("male", "female"):
        raise TailorMeError(f"unknown sex {sex!r} (use male or female)")
    if n < 1:
        raise TailorMeError(f"--n must be at least 1, got {n}")
    template = load_template()
    config = PopulationConfig(sex=sex, n=n, seed=seed)
    with typer.progressbar(length=n, label=f"building {n} {sex} subjects",
                           file=sys.stderr) as bar:
        last = [0]

        def progress(done, total):
            bar.update(done - last[0])
            last[0] = done

        pop = build_population(template, config, progress)
    pop.save(out, template, fmt=fmt)
    values = population_values(pop, template)  # measured once for the figure and the table
    summary_figure(pop, template, out / "population.png", values)
    _print_stats(describe(pop, template, values))
    typer.echo(f"wrote {len(pop)} subjects to {out}")


@population_app.command("stats")
def population_stats(folder: Path = typer.Argument(..., help="population folder"),
                     sex: Optional[str] = typer.Option(None, "--sex", help="if no population.json"),
                     json_path: Optional[Path] = typer.Option(None, "--json")):
    """Print the distributions of stature, BMI and the seven measurements of a population."""
    from ..core.io import write_text_atomic
    from ..population.subjects import describe, load_folder
    from ..core.template import load_template

    template = load_template()
    pop, report = load_folder(folder, template, sex=sex)
    for name, why in report.rejected.items():
        typer.echo(f"rejected {name}: {why}", err=True)
    if not len(pop):
        raise TailorMeError(f"{folder}: no valid subject")
    stats = describe(pop, template)
    _print_stats(stats)
    if json_path is not None:
        write_text_atomic(json_path, json.dumps(stats, indent=2))


_FORWARD = {"allow_extra_args": True, "ignore_unknown_options": True, "help_option_names": []}


def train_cmd(ctx: typer.Context):
    """Train a TailorMe model (options: python -m tailorme.learn.train --help)."""
    from ..learn.train import main as train_main

    raise typer.Exit(train_main(list(ctx.args)))


def evaluate_cmd(ctx: typer.Context):
    """Evaluate a checkpoint: CKPT [--split test] [--json PATH] [--png PATH] [--population DIR]."""
    from ..learn.evaluate import main as evaluate_main

    raise typer.Exit(evaluate_main(list(ctx.args)))


def _print_stats(stats: dict) -> None:
    typer.echo(f"{stats['sex']}: {stats['n']} subjects, splits " +
               ", ".join(f"{k} {v}" for k, v in stats["splits"].items()))
    typer.echo(f"{'quantity':<16}{'mean':>10}{'sd':>10}{'min':>10}{'max':>10}")
    units = {"bmi": ("", 1.0, 1), "mass": ("kg", 1.0, 1), "waist_to_height": ("", 1.0, 3)}
    for name, st in stats["all"].items():
        unit, scale, digits = units.get(name, ("mm", 1000.0, 1))
        cells = "".join(f"{st[k] * scale:>10.{digits}f}" for k in ("mean", "sd", "min", "max"))
        typer.echo(f"{name:<16}{cells}  {unit}")


def register(app: typer.Typer) -> None:
    """Add these commands to the main app."""
    app.add_typer(population_app, name="population")
    app.command("train", context_settings=_FORWARD, add_help_option=False)(train_cmd)
    app.command("evaluate", context_settings=_FORWARD, add_help_option=False)(evaluate_cmd)
