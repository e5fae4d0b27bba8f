"""What every ``tailorme`` command shares: option declarations, argument checks, progress.

The checks run before any long work (they need at most the template and a model's header), so
that a bad argument ends with one line and nothing written: output folders and files must be
writable and of the right kind (:func:`check_output_dir`, :func:`check_output_file`), choices
known (:func:`check_choice`, :func:`check_format`), counts within their documented bounds
(:func:`check_range`).

:class:`Progress` draws a rich progress bar on stderr when stderr is a terminal and nothing
otherwise (logs and pipes stay clean).
"""

from __future__ import annotations

import os
import shutil
import sys
import tempfile
from enum import Enum
from pathlib import Path

import typer

from ..core.sex import Sex
from ..errors import InvalidInputError

SEX = typer.Option(Sex.FEMALE, "--sex", case_sensitive=False,
                   help="female or male (which shipped model)")


class FitSex(str, Enum):
    """``--sex`` of ``fit`` and ``edit``: a shipped model, or ``auto``: both, the one that
    fits each scan better (:class:`tailorme.shape.pipeline.EitherSex`)."""

    FEMALE = "female"
    MALE = "male"
    AUTO = "auto"

    def sexes(self) -> tuple[Sex, ...]:
        return (Sex.FEMALE, Sex.MALE) if self is FitSex.AUTO else (Sex(self.value),)


FIT_SEX = typer.Option(None, "--sex", case_sensitive=False, show_default=False,
                       help="female or male: which shipped model; auto: both, the one that "
                       "fits each scan better (a second fit; a raw scan is registered for "
                       "each sex). Default: auto, or with --model that checkpoint's own sex")
REQUIRED_SEX = typer.Option(..., "--sex", case_sensitive=False, help="female or male")
MODEL = typer.Option(None, "--model", help="checkpoint instead of the shipped model")
DEVICE = typer.Option("cpu", "--device", help="cpu or cuda")
FORMAT = typer.Option("obj", "--format", help="mesh format: obj, ply, off or glb")
JSON = typer.Option(None, "--json", help="write a machine-readable summary here")
METHOD = typer.Option("fast", "--method", help="fast (encoder start + refinement) or paper")
COLL = typer.Option("paper", "--collisions", help="collision resolve: paper or viewer")
ALLOW_POOR = typer.Option(False, "--allow-poor-fit",
                          help="exit 0 even when the quality gate fails (the warning stays)")
POSE = typer.Option("standing", "--pose", help="standing: unless the scan fits within 5 mm "
                    "as it stands, also fit it in the model's standing pose (arms, elbows, "
                    "stance, head fitted first), put that back into the scan's pose and keep "
                    "the better fit; keep: fit the scan as it stands")
POSES = ("standing", "keep")
NO_REGISTER = typer.Option(False, "--no-register", help="refuse a scan that is not in the "
                           "template's topology instead of registering it first")



class _Outputs:
    """Folders a command writes into, announced as they are checked on ``fd`` (a pipe to the
    supervisor of :mod:`tailorme.app.cli`, which removes the temporary files of atomic writes
    left there by a worker it had to kill)."""

    fd: int | None = None

    def add(self, folder: Path) -> None:
        if self.fd is not None:
            os.write(self.fd, (str(folder.absolute()) + "\0").encode())


OUTPUTS = _Outputs()


def check_choice(value: str, known: tuple[str, ...], what: str) -> str:
    if value not in known:
        raise InvalidInputError(f"unknown {what} {value!r} (use {', '.join(known)})")
    return value


def check_format(fmt: str, glb: bool = False) -> None:
    check_choice(fmt, ("obj", "ply", "off", "glb") if glb else ("obj", "ply", "off"),
                 "mesh format")


def check_device(device: str) -> None:
    if device != "cpu" and not device.startswith(("cuda", "mps")):
        raise InvalidInputError(f"unknown device {device!r} (use cpu, cuda or cuda:N)")


def check_range(flag: str, value, lo, hi) -> None:
    """``lo <= value <= hi``, else one line that names the bounds."""
    if not lo <= value <= hi:
        raise InvalidInputError(f"{flag} must be between {lo} and {hi}, got {value}")


def _existing_ancestor(path: Path, flag: str) -> Path:
    """The nearest existing folder at or above ``path`` (an existing file there is an error)."""
    p = path.absolute()
    while not p.exists():
        p = p.parent
    if not p.is_dir():
        raise InvalidInputError(f"{flag} {path}: {p} is a file, not a folder")
    return p


def _check_writable(base: Path, path: Path, flag: str) -> None:
    """One line unless a file can be made in ``base``: by a probe file, made and removed at
    once, because permission bits say nothing for root or for /proc-like file systems."""
    if not os.access(base, os.W_OK | os.X_OK):
        raise InvalidInputError(f"{flag} {path}: {base} is not writable")
    try:
        fd, probe = tempfile.mkstemp(prefix=".tailorme-probe-", dir=base)
    except OSError as exc:
        raise InvalidInputError(f"{flag} {path}: cannot write in {base} "
                                f"({exc.strerror or exc})") from None
    os.close(fd)
    os.unlink(probe)


def check_output_dir(path: Path, flag: str = "-o") -> Path:
    """``path`` is a writable folder or can be made one; nothing is created here."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise InvalidInputError(f"{flag} {path}: exists and is not a folder")
    _check_writable(_existing_ancestor(path, flag), path, flag)
    OUTPUTS.add(path)
    return path


def check_output_file(path: Path | None, flag: str = "--json") -> Path | None:
    """``path`` names a file that can be written (not a folder; its folder writable)."""
    if path is None:
        return None
    path = Path(path)
    if path.is_dir() or str(path).endswith(os.sep):
        raise InvalidInputError(f"{flag} {path}: is a folder, expected a file name")
    if path.exists() and not os.access(path, os.W_OK):
        raise InvalidInputError(f"{flag} {path}: the file is not writable")
    _check_writable(_existing_ancestor(path.parent, flag), path, flag)
    OUTPUTS.add(path.parent)
    return path


def check_disk(path: Path, need_bytes: float, flag: str = "-o") -> None:
    """Enough free space under ``path`` for ``need_bytes`` (an estimate), else one line."""
    free = shutil.disk_usage(_existing_ancestor(Path(path), flag)).free
    if need_bytes > free:
        raise InvalidInputError(f"{flag} {path}: needs about {need_bytes / 1e9:.1f} GB, "
                                f"{free / 1e9:.1f} GB free")


class Progress:
    """A rich progress display on stderr, drawn only when stderr is a terminal.

    ``with Progress() as p: p.stage("fitting")`` shows a spinner with the elapsed time;
    ``p.bar(total, "sampling")`` then ``p.advance()`` a bar with the count."""

    def __init__(self, enabled: bool | None = None):
        self.enabled = sys.stderr.isatty() if enabled is None else enabled
        self._p = self._task = None

    def __enter__(self) -> "Progress":
        if self.enabled:
            from rich.console import Console
            from rich.progress import (BarColumn, MofNCompleteColumn, SpinnerColumn,
                                       TextColumn, TimeElapsedColumn)
            from rich.progress import Progress as RichProgress

            self._p = RichProgress(SpinnerColumn(), TextColumn("{task.description}"),
                                   BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                                   console=Console(stderr=True), transient=True)
            self._p.__enter__()
        return self

    def __exit__(self, *exc) -> None:
        if self._p is not None:
            self._p.__exit__(*exc)
            self._p = None

    def stage(self, label: str) -> None:
        if self._p is not None:
            if self._task is None:
                self._task = self._p.add_task(label, total=None)
            self._p.update(self._task, description=label)

    def bar(self, total: int, label: str) -> None:
        if self._p is not None:
            self._task = self._p.add_task(label, total=total)

    def advance(self, n: int = 1) -> None:
        if self._p is not None and self._task is not None:
            self._p.advance(self._task, n)
