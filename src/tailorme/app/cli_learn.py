"""``tailorme population``, ``train``, ``evaluate`` and ``ship``: the data and learning commands.

Each command checks its arguments, then calls the library function that does the work
(:func:`tailorme.population.anny.build_folder`, :func:`tailorme.learn.train.train`,
:func:`tailorme.learn.evaluate.evaluate`, :func:`tailorme.shape.model.ship`). User errors are
raised as :class:`~tailorme.errors.TailorMeError`; the app's one handler prints them as one line.
"""

from __future__ import annotations

import contextlib
import json
import os
import sys
from pathlib import Path
from typing import Optional

import typer

from ..core.sex import Sex
from ..errors import InvalidInputError, TailorMeError
from .options import DEVICE, JSON, REQUIRED_SEX, check_format

population_app = typer.Typer(no_args_is_help=False, help="Build and inspect populations.")

#: Bounds of ``population build`` (ids have four digits; a batch of 256 bodies needs ~4 GB).
MAX_SUBJECTS, MAX_BATCH = 10_000, 256


@contextlib.contextmanager
def _progress(label: str):
    """``progress(done, total)`` drawing a bar on stderr."""
    state = {"bar": None, "last": 0}

    def update(done: int, total: int) -> None:
        if state["bar"] is None:
            state["bar"] = typer.progressbar(length=total, label=label, file=sys.stderr)
            state["bar"].__enter__()
        state["bar"].update(done - state["last"])
        state["last"] = done

    try:
        yield update
    finally:
        if state["bar"] is not None:
            state["bar"].__exit__(None, None, None)


def _check_output_file(path: Path, flag: str) -> None:
    if path.is_dir():
        raise InvalidInputError(f"{flag} {path}: is a folder, expected a file name")
    parent = path.parent if str(path.parent) else Path(".")
    if parent.exists() and not os.access(parent, os.W_OK):
        raise InvalidInputError(f"{flag} {path}: folder {parent} is not writable")


# --------------------------------------------------------------------------------------------
# population


@population_app.command("build")
def population_build(
        sex: Sex = REQUIRED_SEX,
        n: int = typer.Option(200, "--n", help=f"number of subjects (1-{MAX_SUBJECTS})"),
        seed: int = typer.Option(0, "--seed", help="random seed (the build is deterministic)"),
        out: Path = typer.Option(..., "--out", help="output folder (new, empty, or an "
                                 "unfinished build of the same arguments, which is resumed)"),
        fmt: str = typer.Option("ply", "--format", help="mesh format: ply, obj or off"),
        batch: int = typer.Option(32, "--batch", help="bodies per Anny batch (part of the "
                                  "recipe: it fixes the bits of the result)"),
        recipe: str = typer.Option("open-v1", "--recipe", help="sampling recipe: open-v1 "
                                   "(Anny's own distributions), real-v2 (calibrated to "
                                   "ANSUR II adults, tails, shape variety, standing poses) "
                                   "or real-v2-standing (real-v2's people in the template's "
                                   "pose)")):
    """Generate an open population of skeleton/skin pairs from the Anny body model.

    Subjects are written as they are made; a killed build rerun with the same arguments
    resumes, and an unfinished folder never loads as a population."""
    from ..core.template import load_template
    from ..population.anny import PopulationConfig, build_folder
    from ..population.subjects import PopulationFolder, describe, population_values
    from ..population.subjects import summary_figure

    check_format(fmt)
    if not 1 <= n <= MAX_SUBJECTS:
        raise InvalidInputError(f"--n must be between 1 and {MAX_SUBJECTS}, got {n}")
    if seed < 0:
        raise InvalidInputError(f"--seed must be 0 or more, got {seed}")
    if not 1 <= batch <= MAX_BATCH:
        raise InvalidInputError(f"--batch must be between 1 and {MAX_BATCH}, got {batch}")
    from ..population.calibrate import RECIPES

    if recipe not in RECIPES:
        raise InvalidInputError(f"unknown --recipe {recipe!r} (use {', '.join(RECIPES)})")
    template = load_template()
    config = PopulationConfig(sex=sex.value, n=n, seed=seed, batch=batch, sampling=recipe)
    # refuses a folder of something else, before the (long) set-up of the generator
    folder = PopulationFolder.open(out, config.recipe(template), template, fmt)
    if folder.done:
        typer.echo(f"resuming: {len(folder.done)} of {n} subjects already in {out}", err=True)
    with _progress(f"building {n} {sex.value} subjects") as progress:
        folder = build_folder(template, config, out, fmt, progress=progress)
    pop = folder.load()
    values = population_values(pop, template)  # measured once for the figure and the table
    summary_figure(pop, template, out / "population.png", values)
    _print_stats(describe(pop, template, values))
    typer.echo(f"wrote {len(pop)} subjects to {out}")


@population_app.command("stats")
def population_stats(folder: Path = typer.Argument(..., help="population folder"),
                     sex: Optional[Sex] = typer.Option(None, "--sex", case_sensitive=False,
                                                       help="if no population.json"),
                     json_path: Optional[Path] = JSON):
    """Print the distributions of stature, BMI and the seven measurements of a population."""
    from ..core.io import write_text_atomic
    from ..core.template import load_template
    from ..population.subjects import describe, load_folder

    if json_path is not None:
        _check_output_file(json_path, "--json")
    template = load_template()
    pop, report = load_folder(folder, template, sex=sex.value if sex else None)
    for name, why in report.rejected.items():
        typer.echo(f"rejected {name}: {why}", err=True)
    if not len(pop):
        raise TailorMeError(f"{folder}: no valid subject")
    stats = describe(pop, template)
    _print_stats(stats)
    if json_path is not None:
        write_text_atomic(json_path, json.dumps(stats, indent=2))


def _print_stats(stats: dict) -> None:
    typer.echo(f"{stats['sex']}: {stats['n']} subjects, splits " +
               ", ".join(f"{k} {v}" for k, v in stats["splits"].items()))
    typer.echo(f"{'quantity':<16}{'mean':>10}{'sd':>10}{'min':>10}{'max':>10}")
    units = {"bmi": ("", 1.0, 1), "mass": ("kg", 1.0, 1), "waist_to_height": ("", 1.0, 3)}
    for name, st in stats["all"].items():
        unit, scale, digits = units.get(name, ("mm", 1000.0, 1))
        cells = "".join(f"{st[k] * scale:>10.{digits}f}" for k in ("mean", "sd", "min", "max"))
        typer.echo(f"{name:<16}{cells}  {unit}")


# --------------------------------------------------------------------------------------------
# learning


def train_cmd(
        population: list[Path] = typer.Option(
            ..., "--population", metavar="<path>", help="population folder (population.json "
            "+ <id>_skin/_wrap meshes); repeated: trained on their union"),
        sex: Sex = REQUIRED_SEX,
        out: Path = typer.Option(..., "--out", help="run folder (resumed if it holds a state)"),
        epochs: Optional[int] = typer.Option(None, "--epochs", help="default: the paper's"),
        lr: Optional[float] = typer.Option(None, "--lr", help="learning rate (default: paper)"),
        beta: Optional[float] = typer.Option(None, "--beta", help="weight of L_Q (paper)"),
        lam: Optional[float] = typer.Option(None, "--lam", help="off-diagonal weight (paper)"),
        quads: int = typer.Option(8, "--quads", help="quadruplets per batch (Q)"),
        steps_per_epoch: Optional[int] = typer.Option(None, "--steps-per-epoch"),
        max_steps: Optional[int] = typer.Option(None, "--max-steps",
                                                help="stop (resumable) after this many steps"),
        seed: int = typer.Option(0, "--seed"),
        checkpoint_every: int = typer.Option(100, "--checkpoint-every",
                                             help="steps between training states"),
        workers: int = typer.Option(0, "--workers", help="DataLoader worker processes"),
        cache: Optional[Path] = typer.Option(None, "--cache",
                                             help="folder for cached generated samples"),
        device: str = DEVICE,
        normalize_by_batch: bool = typer.Option(False, "--normalize-by-batch",
                                                help="divide the cross-correlation by the "
                                                "number of pairs (paper silent)"),
        quiet: bool = typer.Option(False, "--quiet"),
        init: Optional[Path] = typer.Option(None, "--init", help="start from this model "
                                            "checkpoint's weights and statistics (fine-tune)"),
        smooth: float = typer.Option(0.0, "--smooth", help="weight of the smoothness term "
                                     "(uniform Laplacian of the decoded layers' error; 0: off)"),
        no_inject: bool = typer.Option(False, "--no-inject", help="ablation: the seven "
                                       "measurements are not injected into the code")):
    """Train a TailorMe model (resumable; under torchrun one process per rank, DDP)."""
    from ..core.template import load_template
    from ..learn.train import TrainConfig, train

    cfg = TrainConfig(sex=sex.value, epochs=epochs, lr=lr, beta=beta, lam=lam,
                      quads_per_batch=quads, steps_per_epoch=steps_per_epoch,
                      max_steps=max_steps, seed=seed, checkpoint_every=checkpoint_every,
                      num_workers=workers, cache_dir=str(cache) if cache else None,
                      device=device, quiet=quiet, normalize_by_batch=normalize_by_batch,
                      init=str(init) if init else None, smooth=smooth, inject=not no_inject)
    cfg.resolved()  # every setting checked before the population is read
    if out.exists() and not out.is_dir():
        raise InvalidInputError(f"--out {out}: exists and is not a folder")
    main = int(os.environ.get("RANK", "0")) == 0
    try:
        template = load_template()
        res = train(cfg, _union(population, template, sex.value, report=main), template, out,
                    population_source="+".join(f.resolve().name for f in population),
                    command=["tailorme", *sys.argv[1:]])
    finally:
        _dist_teardown()
    if main and not quiet:
        typer.echo(json.dumps({k: res[k] for k in ("out_dir", "finished", "step",
                                                   "best_val_mae_mm", "ddp_max_param_diff")}))


def _dist_teardown() -> None:
    if int(os.environ.get("WORLD_SIZE", "1")) > 1:
        import torch.distributed as dist

        if dist.is_initialized():
            dist.destroy_process_group()


def _union(folders: list[Path], template, sex: str, report: bool = True):
    """The population of the folders (repeated ``--population``: their union, in order); the
    files a folder rejected are reported by name on stderr."""
    from ..population.subjects import combine, load_folder

    parts = []
    for folder in folders:
        pop, rep = load_folder(folder, template, sex=sex)
        for name, why in rep.rejected.items():
            if report:
                typer.echo(f"skipped {folder.name}/{name}: {why}", err=True)
        parts.append(pop)
    return combine(parts)


def _population_for(ck, population: list[Path] | None, template, splits, what: str):
    """``--population DIR`` (repeated: their union, in the order a ``train`` run was given
    them), else the checkpoint's training population rebuilt by its recipe."""
    from ..learn.evaluate import training_population

    if population:
        return _union(population, template, ck.sex)
    # what the body model's libraries print on loading goes to stderr: stdout is the JSON
    with _progress(f"rebuilding the {what} subjects from the checkpoint's recipe") as progress, \
            contextlib.redirect_stdout(sys.stderr):
        return training_population(ck, template, splits, progress)


def evaluate_cmd(
        checkpoint: Path = typer.Argument(..., help="model checkpoint (.safetensors)"),
        population: Optional[list[Path]] = typer.Option(
            None, "--population", metavar="<path>", help="population folder, repeated for a "
            "union (default: rebuild the checkpoint's training population from its recipe, "
            "cached in $TAILORME_CACHE)"),
        split: str = typer.Option("test", "--split", help="train, val or test"),
        json_path: Optional[Path] = JSON,
        png: Optional[Path] = typer.Option(None, "--png", help="skin error heatmap PNG")):
    """Metrics of a checkpoint on a population split (paper 6.2), printed as JSON."""
    from ..core.template import load_template
    from ..learn.checkpoint import load_checkpoint
    from ..learn.evaluate import evaluate
    from ..population.subjects import SPLITS

    if split not in SPLITS:
        raise InvalidInputError(f"unknown split {split!r} (use {', '.join(SPLITS)})")
    for path, flag in ((json_path, "--json"), (png, "--png")):
        if path is not None:
            _check_output_file(path, flag)
    template = load_template()
    ck = load_checkpoint(checkpoint, template)
    pop = _population_for(ck, population, template, (split,), split)
    res = evaluate(ck, pop, split, json_path, png, template=template)
    typer.echo(json.dumps(res, indent=1))


def ship_cmd(
        checkpoint: Path = typer.Argument(..., help="trained checkpoint (.safetensors)"),
        out: Path = typer.Option(..., "--out", help="shipped model file"),
        eval_json: Optional[Path] = typer.Option(None, "--eval-json",
                                                 help="evaluation JSON to embed"),
        population: Optional[list[Path]] = typer.Option(
            None, "--population", metavar="<path>", help="training population folder, "
            "repeated for a union (default: rebuilt from the checkpoint's recipe)"),
        pairs: int = typer.Option(512, "--pairs", help="Cartesian-product samples for the "
                                  "latent Gaussian (besides the training subjects)")):
    """Add the latent Gaussian of the training subjects to a checkpoint: a shipped model."""
    from ..core.template import load_template
    from ..learn.checkpoint import load_checkpoint
    from ..shape.model import ship

    _check_output_file(out, "--out")
    if not 1 <= pairs <= 100_000:
        raise InvalidInputError(f"--pairs must be between 1 and 100000, got {pairs}")
    evaluation = None
    if eval_json is not None:
        try:
            evaluation = json.loads(eval_json.read_text())
        except OSError as exc:
            raise InvalidInputError(f"--eval-json {eval_json}: {exc.strerror or exc}") from None
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise InvalidInputError(f"--eval-json {eval_json}: not valid JSON ({exc})") from None
    template = load_template()
    ck = load_checkpoint(checkpoint, template)
    pop = _population_for(ck, population, template, ("train",), "training")
    typer.echo(ship(checkpoint, pop, out, template, evaluation, n_pairs=pairs))


def register(app: typer.Typer) -> None:
    """Add these commands to the main app."""
    app.add_typer(population_app, name="population")
    app.command("train")(train_cmd)
    app.command("evaluate")(evaluate_cmd)
    app.command("ship")(ship_cmd)
