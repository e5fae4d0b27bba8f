"""Several scans through one command: ``tailorme fit``, ``edit`` and ``measure`` on files and
folders, with one pipeline for all of them.

:func:`expand` turns the command's arguments into the scan files (a folder gives its mesh and
point-cloud files, sorted by name), checked before any long work: a missing file, a folder
without scans or an unknown format is one ``tailorme: error:`` line and exit code 2. With one
file the commands behave as they always did; with more (or a folder) :func:`run_batch` runs
the command's job on each file in turn:

* the model, its operators and the compiled kernels are loaded once (the start-up a folder of
  scans would otherwise pay per file), so a scan costs its fit, post-processing and export;
* each file gets its own output folder ``OUT/<stem>/`` (``_2``, ``_3`` ... when stems repeat)
  with its meshes and ``<command>.json``, and one line on stdout;
* a file that cannot be read or registered is one ``tailorme: error:`` line and the others go
  on; the summary (``--json``, else ``OUT/summary.json``; rewritten atomically after every
  file, so an interrupted batch keeps a valid summary of what was done) lists every file with
  its result or its error, and the time per scan.

The exit code is 2 when a file was refused, else 3 when a result failed the quality gate
(unless ``--allow-poor-fit``), else 0. The scans run one after the other: on the 2-core
machines this targets, torch and numba already use both cores within one scan, and a second
worker process would double the memory (about 1 GB per pipeline) for no gain.
"""

from __future__ import annotations

import json
import statistics
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import typer

from ..errors import InvalidInputError, MeshFormatError

#: A job: (scan file, its output folder) -> (per-file summary dict, one line for stdout,
#: quality-gate problems).
Job = Callable[[Path, Path], tuple[dict, str, list]]


#: What the summary keeps of each file's own JSON (the rest is in ``OUT/<stem>/<cmd>.json``).
ROW_KEYS = ("skin_mae_mm", "fit_error_mm", "edit_errors_mm", "intersections",
            "wrap_vertices_outside_skin", "measurements_after", "notes", "sex")


@dataclass(frozen=True)
class Inputs:
    """The scan files of a command (``files``) and whether they are a batch (more than one
    file, or a folder) and therefore get one output folder each."""

    files: tuple[Path, ...]
    batch: bool


def expand(args: list[Path]) -> Inputs:
    """The scan files named by ``args`` (files and folders), checked to exist and to have a
    readable format; the contents are read by the job."""
    from ..core.io import READ_SUFFIXES

    if not args:
        raise InvalidInputError("no scan given")
    files, folder_given = [], False
    for a in map(Path, args):
        if a.is_dir():
            folder_given = True
            found = sorted(p for p in a.iterdir() if p.is_file() and not p.name.startswith(".")
                           and p.suffix.lower() in READ_SUFFIXES)
            if not found:
                raise InvalidInputError(f"{a}: a folder without scans (no "
                                        f"{', '.join(READ_SUFFIXES)} files in it)")
            files += found
            continue
        if a.suffix.lower() not in READ_SUFFIXES:
            raise InvalidInputError(f"{a}: unknown mesh format {a.suffix or '(none)'!r} (use "
                                    f"{', '.join(READ_SUFFIXES)})")
        if not a.exists():
            raise InvalidInputError(f"{a}: no such file")
        files.append(a)
    seen, unique = set(), []
    for f in files:  # the same file named twice (or through a folder) runs once
        key = f.resolve()
        if key not in seen:
            seen.add(key)
            unique.append(f)
    return Inputs(tuple(unique), folder_given or len(unique) > 1)


def output_folders(out: Path, files: tuple[Path, ...]) -> list[Path]:
    """``out/<stem>`` per file, ``<stem>_2``, ``<stem>_3`` ... where stems repeat."""
    used, folders = set(), []
    for f in files:
        stem, k = f.stem or "scan", 1
        name = stem
        while name.lower() in used:
            k += 1
            name = f"{stem}_{k}"
        used.add(name.lower())
        folders.append(out / name)
    return folders


def write_json(path: Path, doc: dict) -> None:
    from ..core.io import write_text_atomic

    write_text_atomic(path, json.dumps(doc, indent=1))


@dataclass(frozen=True)
class BatchResult:
    """What a batch left for the exit code: files refused, quality-gate problems (one line
    each, the file named)."""

    refused: int
    problems: tuple[str, ...]


def run_batch(command: str, inputs: Inputs, out: Path, job: Job, json_path: Path | None,
              startup_s: float = 0.0) -> BatchResult:
    """Run ``job`` on every file of ``inputs`` (see the module docstring)."""
    t0 = time.perf_counter()
    summary_path = json_path or out / "summary.json"
    rows, times, refused, poor = [], [], 0, []
    for path, folder in zip(inputs.files, output_folders(out, inputs.files)):
        t = time.perf_counter()
        try:
            doc, line, problems = job(path, folder)
        except (InvalidInputError, MeshFormatError) as exc:
            refused += 1
            typer.echo(f"tailorme: error: {exc}", err=True)
            rows.append({"input": str(path), "error": str(exc)})
        else:
            times.append(time.perf_counter() - t)
            typer.echo(line)
            for p in problems:
                typer.echo(f"tailorme: warning: {path.name}: {p}", err=True)
            poor += [f"{path.name}: {p}" for p in problems]
            rows.append({"input": str(path), "output": str(folder), "seconds": times[-1],
                         "passed": not problems, "problems": list(problems),
                         **{k: doc[k] for k in ROW_KEYS if k in doc}})
        write_json(summary_path, _summary(command, rows, times, refused, startup_s, t0))
    typer.echo(f"{command}: {len(times)} of {len(inputs.files)} scans done in "
               f"{time.perf_counter() - t0:.1f} s"
               + (f" ({statistics.median(times):.2f} s per scan, median)" if times else "")
               + (f"; {refused} refused" if refused else "") + f"; summary {summary_path}")
    return BatchResult(refused, tuple(poor))


def _summary(command: str, rows: list, times: list, refused: int, startup_s: float,
             t0: float) -> dict:
    return {"command": command, "n_files": len(rows), "n_done": len(times), "n_refused": refused,
            "n_failed_quality": sum(1 for r in rows if r.get("passed") is False),
            "startup_seconds": startup_s,
            "seconds_per_scan": {"median": statistics.median(times) if times else None,
                                 "mean": statistics.fmean(times) if times else None},
            "wall_seconds": startup_s + time.perf_counter() - t0, "files": rows}
