"""``tailorme report``: the paper's experiments with baselines as HTML, Markdown and JSON
(:func:`tailorme.report.build.build_report`). Every argument is checked before any work."""

from __future__ import annotations

import re
import sys
from pathlib import Path
from typing import List, Optional

import typer

from ..core.sex import Sex
from ..errors import InvalidInputError
from .options import Progress

ROW_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.+-]{0,39}$")
#: Row names the report's own rows take (the baselines).
RESERVED = re.compile(r"^(surface_pca_k\d+|linear_factor|paper.*)$")


def _check_checkpoint(text: str, path: Path, sex: str) -> None:
    """A model checkpoint of ``sex`` (its header only: format and sex)."""
    from ..learn.checkpoint import MODEL_FORMAT, read_meta

    meta = read_meta(path)          # CheckpointError (one line) when it is not one
    if meta.get("format") != MODEL_FORMAT:
        raise InvalidInputError(f"--model {text!r}: {path.name} is not a model checkpoint "
                                f"(format {meta.get('format')!r}; a training state? use "
                                "best.safetensors)")
    if meta.get("sex") != sex:
        raise InvalidInputError(f"--model {text!r}: {path.name} is a {meta.get('sex')} model")


def _spec(text: str, flag: str, with_name: bool) -> tuple:
    """``SEX:NAME=PATH`` (``with_name``) or ``SEX=PATH`` -> (sex, name, Path)."""
    head, sep, path = text.partition("=")
    sex, _, name = head.partition(":") if with_name else (head, "", "")
    form = "SEX:NAME=PATH" if with_name else "SEX=PATH"
    if not sep or not path or (with_name and not name):
        raise InvalidInputError(f"{flag} {text!r}: expected {form}")
    try:
        sex = Sex.parse(sex).value
    except InvalidInputError:
        raise InvalidInputError(f"{flag} {text!r}: {sex!r} is not female or male") from None
    if with_name and not ROW_NAME.match(name):
        raise InvalidInputError(f"{flag} {text!r}: row names are 1-40 letters, digits, "
                                "'_', '.', '+' or '-'")
    return sex, name, Path(path)


def report_cmd(
        out: Path = typer.Option(..., "--out", help="report folder (report.html, report.md, "
                                 "report.json, images/)"),
        quick: bool = typer.Option(False, "--quick", help="a small version in minutes (CI): "
                                   "a 20-subject population, few fits, edits and swaps"),
        sex: Optional[List[Sex]] = typer.Option(None, "--sex", help="female and/or male "
                                                "(default: both)"),
        model: Optional[List[str]] = typer.Option(
            None, "--model", help="another network row, SEX:NAME=CHECKPOINT (a training "
            "checkpoint or a shipped model; e.g. an ablation); repeatable"),
        population: Optional[List[str]] = typer.Option(
            None, "--population", help="SEX=FOLDER: the population to evaluate on (default: "
            "the shipped model's training population rebuilt from its recipe; --quick: 20 "
            "open-v1 bodies)"),
        no_shipped: bool = typer.Option(False, "--no-shipped", help="leave out the shipped "
                                        "model's row")):
    """The paper's experiments with baselines side by side (issue 13), written as a
    self-contained HTML page with the same tables as Markdown and JSON."""
    from ..core.template import load_template
    from ..population.subjects import load_folder
    from ..report.build import build_report

    sexes = [s.value for s in sex] if sex else ["female", "male"]
    if out.exists() and not out.is_dir():
        raise InvalidInputError(f"--out {out}: exists and is not a folder")
    models = {s: ({} if no_shipped else {"tailorme": s}) for s in sexes}
    for text in model or []:
        s, name, path = _spec(text, "--model", True)
        if s not in models:
            raise InvalidInputError(f"--model {text!r}: {s} is not among --sex {', '.join(sexes)}")
        if not path.is_file():
            raise InvalidInputError(f"--model {text!r}: no such checkpoint file {path}")
        if name in models[s] or RESERVED.match(name):
            raise InvalidInputError(f"--model {text!r}: row name {name!r} is taken")
        _check_checkpoint(text, path, s)
        models[s][name] = path
    folders = {}
    for text in population or []:
        s, _, path = _spec(text, "--population", False)
        if s not in models:
            raise InvalidInputError(f"--population {text!r}: {s} is not among --sex "
                                    f"{', '.join(sexes)}")
        if not (path / "population.json").is_file():
            raise InvalidInputError(f"--population {text!r}: {path} is not a population "
                                    "folder (no population.json)")
        folders[s] = path
    empty = [s for s, m in models.items() if not m]
    if empty:
        raise InvalidInputError(f"no network row for {empty[0]} (--no-shipped needs --model)")
    if any(s not in folders for s, m in models.items() if "tailorme" not in m) and not quick:
        raise InvalidInputError("without the shipped model's row, give --population SEX=FOLDER "
                                "(or --quick)")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InvalidInputError(f"--out {out}: cannot create the folder "
                                f"({exc.strerror or exc})") from None
    template = load_template()
    pops = {}
    for s, path in folders.items():
        pops[s], rep = load_folder(path, template, sex=s)
        for name, why in rep.rejected.items():
            typer.echo(f"skipped {name}: {why}", err=True)
        n_tr, n_te = len(pops[s].split("train")), len(pops[s].split("test"))
        if n_tr < 3 or n_te < 2:
            raise InvalidInputError(f"--population {s}={path}: {n_tr} train and {n_te} test "
                                    "subjects; the report needs at least 3 and 2")
    with Progress() as progress:
        paths = build_report(out, models, pops, quick=quick, template=template,
                             command=["tailorme", *sys.argv[1:]], progress=progress.stage)
    typer.echo(paths["html"])


def register(app: typer.Typer) -> None:
    """Add ``tailorme report`` to the main app."""
    app.command("report")(report_cmd)
