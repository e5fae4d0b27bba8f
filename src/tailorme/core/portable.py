"""Records without the machine they were made on: shipped files (model weights, their
evaluation, reports) name no path of that machine.

A path that says where it lives (absolute, in a home folder, or climbing out of the working
folder) is kept by its last part; anything else is kept as it is.
"""

from __future__ import annotations

import re
from pathlib import Path

#: The pieces of a string that can be paths: runs without whitespace, ``=`` or ``:``
#: (``--out=DIR``, ``--model SEX:NAME=PATH``).
_PIECE = re.compile(r"[^\s=:]+")


def bare_path(part: str) -> str:
    """``part`` by its last component if it is a machine path, else as it is."""
    if part.startswith(("/", "~")) or ".." in Path(part).parts:
        return Path(part).name or part
    return part


def sanitise(argv) -> str:
    """A command line (a string or its tokens) without the machine's paths, as one string."""
    argv = argv.split() if isinstance(argv, str) else argv
    return " ".join(_PIECE.sub(lambda m: bare_path(m.group(0)), str(t)) for t in argv)


def portable(doc):
    """A JSON-like ``doc`` (dicts, lists, strings, numbers) with every string's machine paths
    reduced to their last component (:func:`bare_path`); keys are left alone."""
    if isinstance(doc, dict):
        return {k: portable(v) for k, v in doc.items()}
    if isinstance(doc, (list, tuple)):
        return [portable(v) for v in doc]
    if isinstance(doc, str):
        return _PIECE.sub(lambda m: bare_path(m.group(0)), doc)
    return doc
