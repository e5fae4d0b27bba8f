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

from .errors import TailorMeError

app = typer.Typer(add_completion=False, no_args_is_help=True,
                  help="TailorMe: anatomically constrained volumetric human shape model.")


@app.command()
def demo(out: Path = typer.Option(Path("tailorme-demo"), "-o", "--out", help="output folder"),
         fmt: str = typer.Option("obj", "--format", help="mesh format: obj, ply or off")):
    """Transfer the mean soft tissue onto the female template and a scaled mean skeleton."""
    from .demo import run_demo
    from .template import load_template

    _check_format(fmt)
    run_demo(load_template(), out, fmt=fmt, log=typer.echo)


@app.command("measure")
def measure_cmd(skin: Path = typer.Argument(..., help="skin mesh in template topology"),
                wrap: Optional[Path] = typer.Option(None, "--wrap",
                                                    help="skeleton wrap (cut or full)"),
                json_path: Optional[Path] = typer.Option(None, "--json", help="write JSON here")):
    """Print the seven TailorMe measurements (girths from the skin, lengths from the wrap)."""
    from .io import write_text_atomic
    from .measure import format_table, measure_skin, measure_wrap
    from .meshio import load_skin, load_wrap
    from .template import load_template

    template = load_template()
    values = {}
    if wrap is not None:
        values.update(measure_wrap(load_wrap(wrap, template), template))
    values.update(measure_skin(load_skin(skin, template), template))
    typer.echo(format_table(values))
    if json_path is not None:
        write_text_atomic(json_path, json.dumps({"unit": "m", "measurements": values}, indent=2))


def _check_format(fmt: str) -> None:
    if fmt not in ("obj", "ply", "off"):
        raise TailorMeError(f"unknown mesh format {fmt!r} (use obj, ply or off)")


def main(argv: list[str] | None = None) -> int:
    """Entry point: run the app, turning user errors into one line and exit code 2."""
    try:
        app(args=argv, prog_name="tailorme", standalone_mode=False)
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
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
