"""Loading user meshes in template topology, with the checks a user needs to hear about.

Every failure is one line naming the file and the problem: wrong vertex count, a triangulation
that is not the template's, NaNs, units that look like centimetres or millimetres, and (for
:func:`load_scan`) a vertex order, orientation or stature the model cannot fit
(:mod:`tailorme.core.align`).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InvalidInputError, MeshFormatError
from .align import align_skin, units_problem
from .io import read_mesh
from .template import N_SKIN, N_WRAP, Template

#: Plausible stature range of an adult body in metres; outside it the units are probably wrong.
HEIGHT_RANGE_M = (0.8, 2.6)


def _same_faces(a: np.ndarray, b: np.ndarray) -> bool:
    """Same triangles as vertex sets, in any order and orientation."""
    if a.shape != b.shape:
        return False
    if np.array_equal(a, b):
        return True
    n = int(max(a.max(initial=0), b.max(initial=0))) + 1

    def keys(f):  # one int64 per triangle (n**3 < 2**63 for n < 2 million)
        f = np.sort(f.astype(np.int64), axis=1)
        return np.sort((f[:, 0] * n + f[:, 1]) * n + f[:, 2])
    return n < 2_000_000 and bool(np.array_equal(keys(a), keys(b)))


def check_units(name: str, vertices: np.ndarray) -> None:
    """Raise if the vertical extent of ``vertices`` is not a plausible stature in metres."""
    problem = units_problem(float(np.ptp(vertices[:, 1])), *HEIGHT_RANGE_M)
    if problem is not None:
        raise InvalidInputError(f"{name}: {problem}")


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


def in_template_topology(vertices: np.ndarray, faces: np.ndarray, template: Template) -> bool:
    """Whether a mesh (or a face-less cloud) has the template skin's vertex count and, if it has
    faces, the template's triangles: such files are loaded as they are (:func:`load_scan`),
    anything else needs registering first (:mod:`tailorme.register`)."""
    if len(vertices) != N_SKIN:
        return False
    return len(faces) == 0 or _same_faces(np.asarray(faces), template.skin_faces)


def read_scan_file(path: str | os.PathLike) -> tuple[Path, np.ndarray, np.ndarray]:
    """(path, vertices (n, 3), faces (m, 3)) of any mesh or point cloud file, NaNs refused,
    with one line for every problem."""
    return _load(path, "scan")


def _skin_vertices(path, template: Template, check_faces: bool) -> tuple[Path, np.ndarray]:
    path, v, f = _load(path, "skin")
    if len(v) != N_SKIN:
        raise InvalidInputError(
            f"{path}: skin has {len(v)} vertices, the template skin has {N_SKIN} "
            f"(register the scan to the template first)")
    if check_faces and len(f) and not _same_faces(f, template.skin_faces):
        raise InvalidInputError(f"{path}: skin has {N_SKIN} vertices but not the template's "
                                f"triangulation (register the scan to the template first)")
    return path, v


def load_skin(path: str | os.PathLike, template: Template, check_faces: bool = True) -> np.ndarray:
    """(23752, 3) skin from an OFF/OBJ/PLY file in template topology, metres, as stored."""
    path, v = _skin_vertices(path, template, check_faces)
    check_units(str(path), v)
    return v


@dataclass(frozen=True)
class Scan:
    """A user's skin, checked and aligned: ``skin`` (23752, 3) metres in the model frame;
    ``report`` (JSON-ready): ``path``, the alignment report of
    :func:`tailorme.core.align.align_skin` (units, 4x4 ``transform`` scan -> model, ``yaw_deg``,
    ``translation_m``, ``procrustes_residual_mm``, ``warnings``, ...)."""

    skin: np.ndarray
    report: dict


def load_scan(path: str | os.PathLike, template: Template, *, align: bool = True,
              check_faces: bool = True) -> Scan:
    """Read a skin in template topology, check it and align it to the model frame.

    Every problem (unreadable file, vertex count, triangulation, NaNs, vertex order, units,
    stature, mirrored / upside-down / lying body) is one :class:`InvalidInputError` or
    :class:`MeshFormatError` line naming the file; nothing heavier than the template is loaded,
    so a bad file is refused in well under a second. A body turned about +y or moved is aligned
    (``align=False`` keeps it where it is, the checks still run).
    """
    path, v = _skin_vertices(path, template, check_faces)
    aligned, report = align_skin(v, template, name=str(path), align=align)
    return Scan(aligned, {"path": path.name, **report})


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
