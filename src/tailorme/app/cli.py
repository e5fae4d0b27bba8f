"""The ``tailorme`` command line.

Every command checks all its arguments before any long work (output folders and files, the
scan, the request against the model's ranges, counts), so bad input ends with one line on
stderr, ``tailorme: error: ...``, exit code 2, and nothing written; every file is written
atomically. Exit codes (also in ``tailorme --help``)::

    0    done
    1    internal error (a bug: ``--debug`` or TAILORME_DEBUG=1 shows the traceback)
    2    bad input: usage, arguments, files, file system
    3    written, but the quality gate failed (fit error above 10 mm outside E, or skin/wrap
         crossings left by post-processing); ``--allow-poor-fit`` exits 0 instead
    130  interrupted (Ctrl-C); what was complete is kept, nothing is half-written

:func:`main` runs the command in a forked worker process (:mod:`tailorme.app.runner`), so
that Ctrl-C stops any command within a second. Long steps show a progress display on a
terminal (:class:`~tailorme.app.options.Progress`) and nothing otherwise.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Optional

import typer

from ..core.sex import Sex
from .. import heap
from ..errors import InvalidInputError
from . import cli_learn, cli_register, cli_report, runner
from .view import view_cmd
from .options import (ALLOW_POOR, COLL, DEVICE, FIT_SEX, FORMAT, JSON, METHOD, MODEL,
                      NO_REGISTER, POSE, POSES, SEX, FitSex,
                      Progress, check_choice, check_device, check_disk, check_format,
                      check_output_dir, check_output_file, check_range)

EXIT_CODES = ("exit codes: 0 done; 1 internal error (--debug or TAILORME_DEBUG=1 shows the "
              "traceback); 2 bad input; 3 written, but the quality gate failed (fit error "
              "above 10 mm outside E or crossings left; --allow-poor-fit exits 0); "
              "130 interrupted")
#: Largest ``sample --n`` (each body takes seconds and about 3-6 MB of files).
MAX_SAMPLES = 100_000

app = typer.Typer(add_completion=False, no_args_is_help=False, epilog=EXIT_CODES,
                  help="TailorMe: anatomically constrained volumetric human shape model. "
                       "Add --debug anywhere for tracebacks.")
STAGES = {"fit": "fitting", "edit": "editing", "post": "post-processing",
          "decode": "decoding"}


# --------------------------------------------------------------------------------------------
# shared steps


def _load_scan(path: Path, template, sex: Sex | FitSex | None = None,
               register: bool = False) -> tuple:
    """(skin (23752, 3) m, report dict) of a scan: checked and aligned to the model frame;
    with ``sex`` and ``register``, a scan not in template topology is registered first;
    ``--sex auto``: ``({sex: skin}, {sex: report})``, registered once per sex."""
    if sex is not None:
        which = tuple(s.value for s in sex.sexes()) if sex == FitSex.AUTO else sex.value
        return cli_register.load_input(path, template, which, register)
    from ..core.meshio import load_scan

    scan = load_scan(path, template)
    return scan.skin, scan.report


def _unpose(pose: str, report: dict) -> bool:
    """Whether to fit in the standing pose: ``--pose standing`` on a scan in template
    topology (a registered scan is in the standing pose already)."""
    return pose == "standing" and not report.get("registered", False)


def _card(model: Optional[Path], sex: Sex):
    """The model's card (names, statistics, ranges), read without loading the network."""
    from ..shape.card import ModelCard

    card = ModelCard.read(model if model is not None else sex.value)
    if model is not None and card.sex != sex:
        typer.echo(f"note: {model} is a {card.sex} model", err=True)
    return card


def _cards(model: Optional[Path], sex: FitSex | None) -> tuple[FitSex, dict]:
    """(the ``--sex`` in force, ``{sex: card}`` of the models ``fit`` / ``edit`` use: one, or
    both for ``auto``). No ``--sex``: ``auto``, or with ``--model`` that model's own sex."""
    if sex is None and model is not None:
        from ..shape.card import ModelCard

        card = ModelCard.read(model)
        return FitSex(card.sex), {card.sex: card}
    sex = FitSex.AUTO if sex is None else sex
    if sex == FitSex.AUTO and model is not None:
        raise InvalidInputError("--sex auto picks between the two shipped models: give "
                                "--sex female or male with --model")
    return sex, {s.value: _card(model, s) for s in sex.sexes()}


def _pipelines(cards: dict, device: str, method: str, collisions: str, edit=None):
    """The :class:`~tailorme.shape.pipeline.Pipeline` of the one card, or for two (``--sex
    auto``) their :class:`~tailorme.shape.pipeline.EitherSex`."""
    pipes = {k: _pipeline(c, device, method, collisions, edit=edit) for k, c in cards.items()}
    if len(pipes) == 1:
        return next(iter(pipes.values()))
    from ..shape.pipeline import EitherSex

    return EitherSex(pipes)


def _pipeline(card, device: str, method: str, collisions: str, bones: bool = True,
              edit=None):
    from ..core.template import load_template
    from ..shape.fit import FitConfig
    from ..shape.model import TailorMe
    from ..shape.pipeline import Pipeline
    from ..shape.post import POST_COLLISION, PostConfig

    if device.startswith("cuda"):
        import torch

        if not torch.cuda.is_available():
            raise InvalidInputError(f"--device {device}: no CUDA device here (use --device cpu)")
    m = TailorMe.load(card.path, load_template(), device=device)
    return Pipeline(m, FitConfig(method=method),
                    PostConfig(collision=POST_COLLISION.replace(mode=collisions), bones=bones),
                    edit)


def _sex_said(oc) -> str:
    """``"male model (4.2 against 6.5 mm); "`` where ``--sex auto`` picked, else ``""``."""
    if not oc.sex:
        return ""
    e, k = oc.sex["fit_error_outside_e_mm"], oc.sex["chosen"]
    other = next(s for s in e if s != k)
    return f"{k} model ({e[k]:.1f} against {e[other]:.1f} mm outside E); "


def _write_outcome(out: Path, stem: str, oc, template, fmt: str) -> list[Path]:
    from ..shape.export import export_body

    return export_body(out, stem, oc.layers, template, fmt, full_wrap=oc.post.full_wrap,
                       bones=oc.post.bones)


def quality_gate(problems: list[str], allow_poor: bool) -> int:
    """Warning lines for a failed quality gate; exit code 3 unless ``allow_poor``."""
    fail = bool(problems) and not allow_poor
    for k, p in enumerate(problems):
        last = k == len(problems) - 1
        typer.echo(f"tailorme: warning: {p}"
                   f"{' (quality gate: exit code 3; --allow-poor-fit accepts)' if fail and last else ''}",
                   err=True)
    return 3 if fail else 0


def _finish(summary: dict, json_path: Optional[Path], t0: float) -> None:
    """Write ``summary`` (its ``files`` listed, ``wall_seconds`` added) to ``--json``."""
    from ..core.io import write_text_atomic

    summary["wall_seconds"] = time.perf_counter() - t0
    if json_path is not None:
        write_text_atomic(json_path, json.dumps(summary, indent=1))
    typer.echo(f"wrote {len(summary['files'])} files in {summary['wall_seconds']:.1f} s")


def _check_common(out: Path, fmt: str, json_path: Optional[Path], method: str,
                  collisions: str, device: str) -> None:
    check_format(fmt, glb=True)
    check_choice(method, ("fast", "paper"), "fit method")
    check_choice(collisions, ("paper", "viewer"), "collision mode")
    check_device(device)
    check_output_dir(out)
    check_output_file(json_path)


def _run_job(pipe, job, what: str, named: bool = False):
    """Run ``job(progress)`` under a progress display; print the job's notes (``named``:
    each starting with ``what``, the scan's name, as in a batch)."""
    with Progress() as prog:
        prog.stage(what)
        oc = job(lambda step: prog.stage(f"{STAGES.get(step, step)} {what}"))
    for note in oc.notes:
        typer.echo(f"note: {what + ': ' if named else ''}{note}", err=True)
    return oc


# --------------------------------------------------------------------------------------------
# commands


@app.callback()
def _root():
    """TailorMe: anatomically constrained volumetric human shape model."""


@app.command()
def demo(out: Path = typer.Option(Path("tailorme-demo"), "-o", "--out", help="output folder"),
         fmt: str = typer.Option("obj", "--format", help="mesh format: obj, ply, off or glb"),
         sex: Sex = SEX,
         scan: Optional[Path] = typer.Option(None, "--scan", help="skin to edit (default: the "
                                             "template's mean skin)"),
         method: str = typer.Option("fast", "--method", help="fit method: fast or paper"),
         transfer: bool = typer.Option(False, "--transfer", help="the volumetric transfer "
                                       "demo instead (mean tissue on two skeletons)"),
         allow_poor: bool = ALLOW_POOR):
    """Fit a scan, shorten the arms by 38 mm and the waist by 50 mm, post-process, export."""
    from ..core.template import load_template
    from .demo import run_demo, run_transfer_demo

    check_format(fmt, glb=not transfer)
    check_choice(method, ("fast", "paper"), "fit method")
    check_output_dir(out)
    template = load_template()
    if transfer:
        run_transfer_demo(template, out, fmt=fmt, log=typer.echo)
        return 0
    skin = _load_scan(scan, template)[0] if scan is not None else None
    res = run_demo(template, out, fmt=fmt, sex=sex.value, scan=skin, method=method,
                   log=typer.echo)
    return quality_gate(res.summary["fit"]["quality"]["problems"]
                 + res.summary["edit"]["quality"]["problems"], allow_poor)


@app.command("measure")
def measure_cmd(skins: list[Path] = typer.Argument(..., help="skin meshes in template "
                                                   "topology, or any scans (registered "
                                                   "first); files or folders",
                                                   metavar="SCAN"),
                wrap: Optional[Path] = typer.Option(None, "--wrap",
                                                    help="skeleton wrap (cut or full) of a "
                                                    "single skin"),
                json_path: Optional[Path] = JSON, sex: Sex = SEX,
                no_register: bool = NO_REGISTER):
    """Print the seven TailorMe measurements (girths from the skin, lengths from the wrap)."""
    import numpy as np

    from ..core.io import write_text_atomic
    from ..core.measure import format_table, measure_skin, measure_wrap
    from ..core.meshio import load_wrap
    from ..core.template import load_template
    from ..errors import MeshFormatError
    from .batch import expand

    check_output_file(json_path)
    template = load_template()
    inputs = expand(skins)
    if wrap is not None and inputs.batch:
        raise InvalidInputError("--wrap goes with a single skin, not a batch")
    docs, refused = [], 0
    for path in inputs.files:
        try:
            s, report = _load_scan(path, template, sex, not no_register)
        except (InvalidInputError, MeshFormatError) as exc:
            if not inputs.batch:
                raise
            refused += 1
            typer.echo(f"tailorme: error: {exc}", err=True)
            docs.append({"input": str(path), "error": str(exc)})
            continue
        values = {}
        if wrap is not None:  # into the frame the skin was aligned to
            t = np.asarray(report.get("transform", np.eye(4)), dtype=np.float64)
            w = load_wrap(wrap, template)
            values.update(measure_wrap(w @ t[:3, :3].T + t[:3, 3], template))
        values.update(measure_skin(s, template))
        typer.echo(f"{path}\n{format_table(values)}" if inputs.batch else format_table(values))
        docs.append({"input": str(path), "unit": "m", "measurements": values, "report": report})
    if json_path is not None:
        doc = ({"unit": "m", "measurements": docs[0]["measurements"],
                "input": docs[0]["report"]} if not inputs.batch else
               {"unit": "m", "n_files": len(docs), "n_refused": refused, "files": docs})
        write_text_atomic(json_path, json.dumps(doc, indent=2))
    return 2 if refused else 0


SCANS_HELP = ("skin meshes in template topology (metres), or any scans (registered first); "
              "several files or a folder run as a batch (OUT/<stem>/ each, a summary JSON)")


def batch_exit(res, allow_poor: bool) -> int:
    """Exit code of a batch: 2 when a file was refused, else the quality gate's."""
    if res.refused:
        return 2
    last = [f"{len(res.problems)} quality-gate problem(s); the last: {res.problems[-1]}"
            ] if res.problems else []
    return quality_gate(last, allow_poor)


def _batch_or_one(command: str, skins: list[Path], out: Path, json_path, allow_poor: bool,
                  t0: float, load_pipeline, one) -> int:
    """Run ``one(get_pipeline, path, folder, single)`` -> (summary, line, problems) on one
    scan (its outputs in ``out``, the summary at ``--json``) or on a batch (:mod:`.batch`:
    one pipeline for all, loaded before the first scan)."""
    from . import batch

    inputs = batch.expand(skins)
    if not inputs.batch:
        def load():  # after the scan is read: a bad scan is refused before the model loads
            with Progress() as prog:
                prog.stage("loading the model")
                return load_pipeline()

        doc, line, problems = one(load, inputs.files[0], out, True)
        typer.echo(line)
        _finish(doc, json_path, t0)
        return quality_gate(problems, allow_poor)
    with Progress() as prog:
        prog.stage("loading the model")
        pipe = load_pipeline()
    startup = time.perf_counter() - t0

    def job(path: Path, folder: Path):
        t = time.perf_counter()
        doc, line, problems = one(lambda: pipe, path, folder, False)
        doc["wall_seconds"] = time.perf_counter() - t
        batch.write_json(folder / f"{command}.json", doc)
        return doc, line, problems

    return batch_exit(batch.run_batch(command, inputs, out, job, json_path, startup),
                      allow_poor)


def _scan_job(command: str, template, cards: dict, sex, register: bool, pose: str, fmt: str,
              run, describe):
    """The ``one`` of :func:`_batch_or_one` for ``fit`` / ``edit``: read (and register) the
    scan, ``run(pipe, scan, progress, unpose)`` -> Outcome, write its meshes; ``describe(oc)``
    -> (its line, the table a single scan prints, what a batch line adds)."""
    def one(get_pipe, path: Path, folder: Path, single: bool):
        scan, report = _load_scan(path, template, sex, register)
        pipe = get_pipe()
        both = sex == FitSex.AUTO  # a skin and a report per sex
        unpose = _unpose(pose, report["female"] if both else report)
        oc = _run_job(pipe, lambda p: run(pipe, scan, p, unpose), path.name, not single)
        report = report[oc.sex["chosen"]] if both else report
        line, table, tail = describe(oc)
        if single:
            typer.echo(f"{command}: {line}", err=True)
        files = _write_outcome(folder, command, oc, template, fmt)
        card = cards[oc.sex["chosen"]] if oc.sex else next(iter(cards.values()))
        doc = {**oc.summary(), "input": report, "model": str(card.path),
               "files": [str(f) for f in files]}
        doc.setdefault("sex", {"chosen": str(card.sex), "rule": "named (--sex or --model)"})
        return doc, table if single else f"{path.name}: {line}{tail}", oc.quality["problems"]
    return one


@app.command("fit")
def fit_cmd(skins: list[Path] = typer.Argument(..., help=SCANS_HELP, metavar="SCAN"),
            out: Path = typer.Option(..., "-o", "--out", help="output folder"),
            sex: Optional[FitSex] = FIT_SEX, model: Optional[Path] = MODEL,
            device: str = DEVICE,
            fmt: str = FORMAT, json_path: Optional[Path] = JSON, method: str = METHOD,
            collisions: str = COLL, allow_poor: bool = ALLOW_POOR,
            no_register: bool = NO_REGISTER, pose: str = POSE):
    """Fit the model to skins: their skeleton wraps, bones and measurements."""
    from ..core.measure import format_table
    from ..core.template import load_template

    t0 = time.perf_counter()
    _check_common(out, fmt, json_path, method, collisions, device)
    check_choice(pose, POSES, "--pose")
    (sex, cards), template = _cards(model, sex), load_template()

    def describe(oc):
        return (f"{_sex_said(oc)}skin MAE {oc.skin_mae_mm:.2f} mm "
                f"({oc.fit_errors_mm['outside_e']:.2f} mm outside E) in "
                f"{oc.seconds['fit']:.2f} s; post-processing {oc.seconds['post']:.2f} s; "
                f"{oc.post.intersections} intersections",
                format_table(oc.after), "")

    one = _scan_job("fit", template, cards, sex, not no_register, pose, fmt,
                    lambda pipe, scan, p, unpose: pipe.fit(scan, progress=p, unpose=unpose),
                    describe)
    return _batch_or_one("fit", skins, out, json_path, allow_poor, t0,
                         lambda: _pipelines(cards, device, method, collisions), one)


_MEAS_HELP = "change in metres (within +-4 population SD)"


def _pairs(items: list[str], flag: str, key=str, form: str = "NAME=VALUE") -> dict:
    out = {}
    for it in items:
        name, sep, value = it.partition("=")
        try:
            if not sep:
                raise ValueError
            out[key(name.strip())] = float(value)
        except ValueError:
            raise InvalidInputError(f"{flag} {it!r}: expected {form}") from None
    return out


@app.command("edit")
def edit_cmd(skins: list[Path] = typer.Argument(..., help=SCANS_HELP, metavar="SCAN"),
             out: Path = typer.Option(..., "-o", "--out", help="output folder"),
             torso_length: Optional[float] = typer.Option(None, "--torso-length", help=_MEAS_HELP),
             arm_length: Optional[float] = typer.Option(None, "--arm-length", help=_MEAS_HELP),
             leg_length: Optional[float] = typer.Option(None, "--leg-length", help=_MEAS_HELP),
             chest: Optional[float] = typer.Option(None, "--chest", help=_MEAS_HELP),
             waist: Optional[float] = typer.Option(None, "--waist", help=_MEAS_HELP),
             abdomen: Optional[float] = typer.Option(None, "--abdomen", help=_MEAS_HELP),
             hip: Optional[float] = typer.Option(None, "--hip", help=_MEAS_HELP),
             target: list[str] = typer.Option([], "--target", help="NAME=METRES absolute value "
                                              "(within the population mean +-4 SD)"),
             latent: list[str] = typer.Option([], "--latent", help="INDEX=VALUE free latent "
                                              "(0..102, within +-5 SD of the entry)"),
             hold: str = typer.Option("auto", "--hold", help="measurements not asked for that "
                                      "are held: auto, all or none"),
             local: bool = typer.Option(True, "--local/--global", help="confine arm and girth "
                                        "edits to their body region"),
             sex: Optional[FitSex] = FIT_SEX, model: Optional[Path] = MODEL,
             device: str = DEVICE,
             fmt: str = FORMAT, json_path: Optional[Path] = JSON, method: str = METHOD,
             collisions: str = COLL, allow_poor: bool = ALLOW_POOR,
             no_register: bool = NO_REGISTER, pose: str = POSE):
    """Fit skins, change measurements locally (delta manipulation), post-process, export."""
    from ..core.measure import format_table
    from ..core.template import load_template
    from ..shape.card import check_request_any
    from ..shape.edit import HOLDS, EditConfig, EditRequest

    t0 = time.perf_counter()
    _check_common(out, fmt, json_path, method, collisions, device)
    check_choice(hold, HOLDS, "hold policy")
    check_choice(pose, POSES, "--pose")
    changes = {k: v for k, v in (("torso_length", torso_length), ("arm_length", arm_length),
                                 ("leg_length", leg_length), ("chest", chest), ("waist", waist),
                                 ("abdomen", abdomen), ("hip", hip)) if v is not None}
    request = EditRequest(changes, _pairs(target, "--target"),
                          _pairs(latent, "--latent", int, "INDEX=VALUE"))
    if not (request.changes or request.targets or request.latents):
        raise InvalidInputError("nothing to edit: give a measurement change, --target or "
                                "--latent")
    (sex, cards), template = _cards(model, sex), load_template()
    check_request_any(cards.values(), request)

    def describe(oc):
        worst = max(oc.edit_errors_mm.values(), key=abs, default=0.0)
        return (f"{_sex_said(oc)}fit {oc.seconds['fit']:.2f} s (skin MAE "
                f"{oc.skin_mae_mm:.2f} mm), edit {oc.seconds['edit']:.2f} s, post-processing "
                f"{oc.seconds['post']:.2f} s, "
                f"{oc.post.intersections} intersections", format_table(oc.before, oc.after),
                f"; edit off by at most {abs(worst):.1f} mm")

    one = _scan_job("edit", template, cards, sex, not no_register, pose, fmt,
                    lambda pipe, scan, p, unpose: pipe.edit(scan, request, progress=p,
                                                            unpose=unpose), describe)
    return _batch_or_one("edit", skins, out, json_path, allow_poor, t0,
                         lambda: _pipelines(cards, device, method, collisions,
                                            edit=EditConfig(hold=hold, local=local)), one)


def _body_bytes(template, fmt: str, bones: bool) -> float:
    """Rough size of one body's files (skin, full wrap, bones) in ``fmt``, bytes."""
    per_v, per_f = {"obj": (32, 24), "off": (32, 24), "ply": (24, 13), "glb": (12, 12)}[fmt]
    v, f = 2 * len(template.mean_skin), 2 * len(template.skin_faces)
    if bones:
        v, f = v + len(template.bones.vertices), f + len(template.bones.faces)
    return 1.2 * (v * per_v + f * per_f)


PERSON_KEYS = ("latent", "measurements_after", "intersections", "wrap_vertices_outside_skin",
               "quality", "seconds")


@app.command("sample")
def sample_cmd(out: Path = typer.Option(..., "-o", "--out", help="output folder"),
               n: int = typer.Option(1, "--n", help=f"number of people (1-{MAX_SAMPLES})"),
               seed: int = typer.Option(0, "--seed", help="random seed (0 or more)"),
               scale: float = typer.Option(1.0, "--scale", help="spread (1 = population SD; "
                                           "0-3)"),
               sex: Sex = SEX, model: Optional[Path] = MODEL, device: str = DEVICE,
               fmt: str = FORMAT, json_path: Optional[Path] = JSON, collisions: str = COLL,
               bones: bool = typer.Option(True, "--bones/--no-bones"),
               allow_poor: bool = ALLOW_POOR):
    """Draw new people from the model's latent distribution (post-processed layers).

    Each body is written as it is made: its meshes, then ``sampleNNNN.json`` (its summary;
    a body without one was interrupted). ``--json`` gets the summary of all at the end."""
    from ..core.io import atomic_path, write_text_atomic
    from ..core.template import load_template

    t0 = time.perf_counter()
    _check_common(out, fmt, json_path, "fast", collisions, device)
    check_range("--n", n, 1, MAX_SAMPLES)
    check_range("--seed", seed, 0, 2 ** 63 - 1)
    check_range("--scale", scale, 0.0, 3.0)
    template = load_template()
    check_disk(out, n * _body_bytes(template, fmt, bones))
    card = _card(model, sex)
    with Progress() as prog:
        prog.stage("loading the model")
        pipe = _pipeline(card, device, "fast", collisions, bones=bones)
    width = max(4, len(str(n - 1)))
    stems, totals, failed = [], {"intersections": 0, "wrap_vertices_outside_skin": 0}, []
    with Progress() as prog:
        prog.bar(n, f"sampling {n} {card.sex} people")
        for i, oc in enumerate(pipe.samples(n, seed, scale)):
            stem = f"sample{i:0{width}d}"
            files = _write_outcome(out, stem, oc, pipe.template, fmt)
            s = oc.summary()
            person = {"id": stem, **{k: s[k] for k in PERSON_KEYS},
                      "files": [f.name for f in files]}
            write_text_atomic(out / f"{stem}.json", json.dumps(person))
            stems.append(stem)
            for k in totals:
                totals[k] += s[k]
            if not s["quality"]["passed"]:
                failed.append(f"{stem}: {s['quality']['problems'][0]}")
            del oc, s, person
            heap.release()  # the factorisations fragment the heap: RSS stays flat
            prog.advance()
    typer.echo(f"{n} people, {totals['intersections']} intersections in all")
    head = {"n": n, "seed": seed, "scale": scale, "sex": str(card.sex), "model": str(card.path),
            "format": fmt, **totals, "quality": {"passed": not failed, "failed": len(failed)},
            "wall_seconds": time.perf_counter() - t0}
    if json_path is not None:  # streamed from the bodies' own files: memory stays flat
        with atomic_path(json_path) as tmp, open(tmp, "w") as fh:
            fh.write(json.dumps(head)[:-1] + ', "people": [')
            for k, stem in enumerate(stems):
                fh.write(("," if k else "") + (out / f"{stem}.json").read_text())
            fh.write("]}")
    typer.echo(f"wrote {n} people to {out} in {head['wall_seconds']:.1f} s")
    problems = ([f"{len(failed)} of {n} bodies fail the quality gate (first {failed[0]})"]
                if failed else [])
    return quality_gate(problems, allow_poor)


cli_learn.register(app)
cli_register.register(app)  # tailorme register (app/cli_register.py)
cli_report.register(app)  # tailorme report (app/cli_report.py)
app.command("view")(view_cmd)  # tailorme view (app/view.py; viser is imported when it runs)


def main(argv: list[str] | None = None) -> int:
    """Entry point: the command in a worker process, errors as one line and an exit code
    (:func:`tailorme.app.runner.main`)."""
    return runner.main(app, sys.argv[1:] if argv is None else argv)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
