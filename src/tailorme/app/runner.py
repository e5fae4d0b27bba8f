"""Running a ``tailorme`` command: the one error handler, the worker process, Ctrl-C.

:func:`main` runs the command in a forked worker process and waits for it, so that Ctrl-C is
acted on at once whatever the worker is computing (a compiled kernel or a factorisation can
hold Python for seconds): the worker gets SIGTERM, a ``KeyboardInterrupt`` at its next Python
step (which removes the temporary file of an atomic write in progress), and SIGKILL if it
has not ended within :data:`GRACE_SECONDS`; the temporary files of a killed worker are removed
from the folders it had announced (:data:`tailorme.app.options.OUTPUTS`). Either way the
command ends with one line, ``tailorme: interrupted``, and exit code 130.

:func:`report` turns every exception into one line on stderr and an exit code (see
:mod:`tailorme.app.cli` for the codes); ``--debug`` anywhere on the command line, or
``TAILORME_DEBUG=1``, prints the traceback first.
"""

from __future__ import annotations

import os
import signal
import sys
import time
from pathlib import Path

import typer

from ..errors import TailorMeError
from .options import OUTPUTS

#: Seconds a worker has to end after Ctrl-C before it is killed.
GRACE_SECONDS = 0.5


def _usage_line(exc) -> str:
    ctx = getattr(exc, "ctx", None)
    path = ctx.command_path if ctx is not None else "tailorme"
    sub = path.partition(" ")[2]
    msg = "" if type(exc).__name__ == "NoArgsIsHelpError" else exc.format_message()
    msg = " ".join(msg.split()).rstrip(".")  # one line, whatever the parser wrapped
    if not msg or msg == "Missing command":
        names = ctx.command.list_commands(ctx) if hasattr(ctx.command, "list_commands") else []
        return (f"missing command{' for ' + repr(path) if sub else ''} (one of: "
                f"{', '.join(names)}; see '{path} --help')")
    return f"{sub + ': ' if sub else ''}{msg} (see '{path} --help')"


def _target_of(filename) -> str:
    """The file a temporary ``.<name>.<random>.tmp`` of an atomic write stands for."""
    p = Path(str(filename))
    parts = p.name.split(".")
    if p.name.startswith(".") and p.name.endswith(".tmp") and len(parts) >= 4:
        return str(p.with_name(".".join(parts[1:-2])))
    return str(filename)


def interrupted(exc: BaseException) -> bool:
    """Whether ``exc`` is, or was raised while handling, a Ctrl-C: a ``KeyboardInterrupt``
    raised inside a compiled kernel's dispatcher comes back as a ``SystemError`` whose cause
    is the interrupt ("returned a result with an exception set")."""
    seen = set()
    while exc is not None and id(exc) not in seen:  # bounded: each link visited once
        if isinstance(exc, (KeyboardInterrupt, typer.Abort)):
            return True
        seen.add(id(exc))
        exc = exc.__cause__ or exc.__context__
    return False


def report(exc: BaseException, debug: bool, stopped: bool = False) -> int:
    """One line for ``exc`` on stderr (a traceback first with ``debug``); the exit code.

    ``stopped``: the process was told to stop (SIGTERM), so whatever it raised is the
    interruption."""
    if isinstance(exc, typer.Exit):
        return exc.exit_code
    if stopped or interrupted(exc):
        typer.echo("tailorme: interrupted", err=True)
        return 130
    if debug:
        import traceback

        traceback.print_exception(exc)
    if isinstance(exc, typer.TyperException):  # usage: missing/unknown argument, bad value
        code = getattr(exc, "exit_code", 2)
        typer.echo(f"tailorme: error: {_usage_line(exc)}", err=True)
        return code if code else 2
    if isinstance(exc, TailorMeError):
        typer.echo(f"tailorme: error: {exc}", err=True)
        return 2
    if isinstance(exc, BrokenPipeError):
        return 0  # the reader went away (``tailorme measure ... | head``)
    if isinstance(exc, OSError):
        where = f"{_target_of(exc.filename)}: " if exc.filename else ""
        typer.echo(f"tailorme: error: {where}{exc.strerror or exc}", err=True)
        return 2
    if isinstance(exc, MemoryError):
        typer.echo("tailorme: error: out of memory", err=True)
        return 1
    first = str(exc).splitlines()[0] if str(exc) else ""
    typer.echo(f"tailorme: internal error: {type(exc).__name__}: {first} (run with --debug "
               "for the traceback)", err=True)
    return 1


def run(app, argv: list[str], debug: bool, stopped=lambda: False) -> int:
    """Run ``app`` on ``argv`` in this process; every error becomes its line and exit code.

    ``stopped()``: whether the process has been told to stop (see :func:`report`)."""
    try:
        rc = app(args=argv, prog_name="tailorme", standalone_mode=False)
    except BaseException as exc:  # noqa: BLE001 - the one place errors become exit codes
        if isinstance(exc, SystemExit):
            raise
        return report(exc, debug, stopped())
    if rc == 130:  # typer turns KeyboardInterrupt into a silent Exit(130)
        return report(KeyboardInterrupt(), debug)
    return rc if isinstance(rc, int) else 0


def _interrupt_worker(*_):
    raise KeyboardInterrupt


class _StopSignal:
    """SIGTERM handler of the worker: remembers that it came, then interrupts."""

    def __init__(self):
        self.came = False

    def __call__(self, *_):
        self.came = True
        raise KeyboardInterrupt


def _reap(pid: int, rd: int) -> int:
    """After Ctrl-C: SIGTERM the worker, SIGKILL it after GRACE_SECONDS; exit code 130."""
    os.kill(pid, signal.SIGTERM)
    end = time.monotonic() + GRACE_SECONDS
    try:
        while time.monotonic() < end:
            done, status = os.waitpid(pid, os.WNOHANG)
            if done:
                code = os.waitstatus_to_exitcode(status)
                return code if code in (0, 130) else 130
            time.sleep(0.02)
    except KeyboardInterrupt:  # a second Ctrl-C: no more waiting
        pass
    os.kill(pid, signal.SIGKILL)
    os.waitpid(pid, 0)
    _remove_partial(rd)
    typer.echo("tailorme: interrupted", err=True)
    return 130


def _remove_partial(rd: int) -> None:
    """Remove the temporary files of atomic writes a killed worker left in its outputs."""
    try:
        names = os.read(rd, 1 << 20).decode(errors="replace").split("\0")
    except OSError:
        return
    for d in {Path(p) for p in names if p}:
        for tmp in d.glob(".*.tmp") if d.is_dir() else ():
            try:
                tmp.unlink()
            except OSError:
                pass


def supervise(app, argv: list[str], debug: bool) -> int:
    """Run ``app`` in a forked worker and wait; Ctrl-C (SIGINT) or SIGTERM stops it."""
    rd, wr = os.pipe()
    os.set_blocking(rd, False)
    sys.stdout.flush()
    sys.stderr.flush()
    pid = os.fork()
    if pid == 0:  # the worker: Ctrl-C reaches it as SIGTERM from the supervisor
        os.close(rd)
        OUTPUTS.fd = wr
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        stop = _StopSignal()
        signal.signal(signal.SIGTERM, stop)
        code = 1
        try:
            code = run(app, argv, debug, lambda: stop.came)
        except SystemExit as exc:
            code = exc.code if isinstance(exc.code, int) else 1
        finally:
            try:
                sys.stdout.flush()
                sys.stderr.flush()
            finally:
                os._exit(code)
    os.close(wr)
    signal.signal(signal.SIGTERM, _interrupt_worker)
    try:
        _, status = os.waitpid(pid, 0)
        code = os.waitstatus_to_exitcode(status)
        if code < 0:
            typer.echo(f"tailorme: error: the worker process was killed by signal {-code}"
                       f"{' (out of memory?)' if -code == signal.SIGKILL else ''}", err=True)
            return 128 - code
        return code
    except KeyboardInterrupt:
        return _reap(pid, rd)
    finally:
        os.close(rd)


def main(app, argv: list[str]) -> int:
    """Run ``app`` on ``argv`` (``--debug`` taken out), supervised where ``os.fork`` exists
    (``TAILORME_NO_FORK=1`` runs it in this process)."""
    argv = list(argv)
    head = argv[:argv.index("--")] if "--" in argv else argv
    debug = os.environ.get("TAILORME_DEBUG", "").strip() not in ("", "0")
    if "--debug" in head:
        argv.remove("--debug")
        debug = True
    if not hasattr(os, "fork") or os.environ.get("TAILORME_NO_FORK"):
        return run(app, argv, debug)
    return supervise(app, argv, debug)
