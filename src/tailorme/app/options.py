"""What every ``tailorme`` command shares: option declarations and argument checks."""

from __future__ import annotations

import typer

from ..errors import TailorMeError

SEX = typer.Option("female", "--sex", help="male or female (which shipped model)")
MODEL = typer.Option(None, "--model", help="checkpoint instead of the shipped model")
DEVICE = typer.Option("cpu", "--device", help="cpu or cuda")
FORMAT = typer.Option("obj", "--format", help="mesh format: obj, ply, off or glb")
JSON = typer.Option(None, "--json", help="write a machine-readable summary here")
METHOD = typer.Option("fast", "--method", help="fast (encoder start + refinement) or paper")
COLL = typer.Option("paper", "--collisions", help="collision resolve: paper or viewer")



def check_format(fmt: str, glb: bool = False) -> None:
    known = ("obj", "ply", "off", "glb") if glb else ("obj", "ply", "off")
    if fmt not in known:
        raise TailorMeError(f"unknown mesh format {fmt!r} (use {', '.join(known)})")
