"""Exceptions of tailorme.

Every error a user can cause with bad input derives from :class:`TailorMeError`; the CLI turns
it into one line on stderr and exit code 2. Programming errors stay ordinary exceptions.
"""

from __future__ import annotations


class TailorMeError(Exception):
    """Base class of all user-facing errors (bad input, missing data, corrupt files)."""


class TemplateNotFoundError(TailorMeError, FileNotFoundError):
    """The anatomical template folder is missing or incomplete."""


class MeshFormatError(TailorMeError, ValueError):
    """A mesh or data file cannot be parsed."""


class InvalidInputError(TailorMeError, ValueError):
    """An array or mesh has the wrong shape, NaNs, wrong units or is otherwise unusable."""
