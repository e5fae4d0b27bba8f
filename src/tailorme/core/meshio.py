"""Loading user meshes in template topology, with the checks a user needs to hear about.

Every failure is one line naming the file and the problem: wrong vertex count, a triangulation
that is not the template's, NaNs, or units that look like millimetres.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..errors import InvalidInputError, MeshFormatError
from .io import read_mesh
from .template import N_SKIN, N_WRAP, Template

#: Plausible stature range of an adult body in metres; outside it the units are probably wrong.
HEIGHT_RANGE_M = (0.8, 2.6)


def _same_faces(a: np.ndarray, b: np.ndarray) -> bool:
    if a.shape != b.shape:
        return False
    ra = np.sort(np.sort(a, axis=1).view([("", a.dtype)] * 3).ravel())
    rb = np.sort(np.sort(b, axis=1).view([("", b.dtype)] * 3).ravel())
    return bool(np.array_equal(ra, rb))


def check_units(name: str, vertices: np.ndarray) -> None:
    """Raise if the vertical extent of ``vertices`` is not a plausible stature in metres."""
    height = float(np.ptp(vertices[:, 1]))
    lo, hi = HEIGHT_RANGE_M
    if height > 100 * lo:
        raise InvalidInputError(
            f"{name}: body is {height:.0f} units tall, which looks like millimetres; "
            f"tailorme works in metres (divide the coordinates by 1000)")
    if height > hi * 10:
        raise InvalidInputError(
            f"{name}: body is {height:.1f} units tall, which looks like centimetres; "
            f"tailorme works in metres")
    if not lo <= height <= hi:
        raise InvalidInputError(
            f"{name}: body is {height:.3f} m tall, outside the plausible range {lo}-{hi} m "
            f"(wrong units or not a whole body in the template's +y-up frame?)")


def _load(path: str | os.PathLike, what: str) -> tuple[Path, np.ndarray, np.ndarray]:
    path = Path(path)
    try:
        mesh = read_mesh(path)
    except (OSError, UnicodeDecodeError) as exc:
        raise MeshFormatError(f"{path}: cannot read {what} ({exc})") from None
    v = mesh.vertices
    if not np.isfinite(v).all():
        bad = int((~np.isfinite(v)).any(axis=1).sum())
        raise InvalidInputError(f"{path}: {what} has NaN or infinite coordinates ({bad} vertices)")
    return path, v, mesh.faces


def load_skin(path: str | os.PathLike, template: Template, check_faces: bool = True) -> np.ndarray:
    """(23752, 3) skin from an OFF/OBJ/PLY file in template topology, metres."""
    path, v, f = _load(path, "skin")
    if len(v) != N_SKIN:
        raise InvalidInputError(
            f"{path}: skin has {len(v)} vertices, the template skin has {N_SKIN} "
            f"(register the scan to the template first)")
    if check_faces and len(f) and not _same_faces(f, template.skin_faces):
        raise InvalidInputError(f"{path}: skin has {N_SKIN} vertices but not the template's "
                                f"triangulation")
    check_units(str(path), v)
    return v


def load_wrap(path: str | os.PathLike, template: Template) -> np.ndarray:
    """(13391, 3) cut skeleton wrap from a file holding a cut (13391) or full (23752) wrap."""
    path, v, _ = _load(path, "skeleton wrap")
    if len(v) == N_SKIN:
        v = v[template.cut_to_full]
    elif len(v) != N_WRAP:
        raise InvalidInputError(
            f"{path}: skeleton wrap has {len(v)} vertices, expected {N_WRAP} (cut) or "
            f"{N_SKIN} (full)")
    check_units(str(path), v)
    return v
