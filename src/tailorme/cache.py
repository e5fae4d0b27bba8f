"""Location of generated caches: ``$TAILORME_CACHE`` or ``~/.cache/tailorme``.

Every cached artefact is keyed by a hash of its inputs (template hash plus an algorithm
version), so a changed template or algorithm never reads a stale file.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path


def cache_dir() -> Path:
    """The cache folder (created on demand)."""
    root = os.environ.get("TAILORME_CACHE")
    path = Path(root).expanduser() if root else Path.home() / ".cache" / "tailorme"
    path.mkdir(parents=True, exist_ok=True)
    return path


def input_key(*parts: str) -> str:
    """Short hex digest of the given strings."""
    h = hashlib.sha256()
    for p in parts:
        h.update(str(p).encode())
        h.update(b"\0")
    return h.hexdigest()[:20]


def cache_path(kind: str, *parts: str, suffix: str = ".npz") -> Path:
    """``<cache>/<kind>-<hash(parts)><suffix>``."""
    return cache_dir() / f"{kind}-{input_key(*parts)}{suffix}"


def cached_arrays(kind: str, parts: tuple, build, mmap: bool = True) -> dict:
    """Arrays derived from ``parts`` (strings naming every input): read from
    ``<cache>/<kind>-<hash(parts)>/`` (one ``.npy`` per array, memory-mapped copy-on-write
    when ``mmap``: pages are read on demand and the file never changes; read-only maps crash
    scipy 1.17's ``lu_solve``), else ``build()`` -> ``{name: ndarray}`` written there and returned.

    The folder is written beside its final name and renamed into place, so a reader sees a
    complete set or none; an unreadable or incomplete folder is built again (never unpickled:
    ``allow_pickle=False``). Arrays keep their memory order (a Fortran LU stays Fortran)."""
    import json
    import shutil
    import tempfile

    import numpy as np

    folder = cache_dir() / f"{kind}-{input_key(*parts)}"
    manifest = folder / "arrays.json"
    if manifest.is_file():
        try:
            names = json.loads(manifest.read_text())
            return {n: np.load(folder / f"{n}.npy", mmap_mode="c" if mmap else None,
                               allow_pickle=False) for n in names}
        except (OSError, ValueError, TypeError):
            pass  # damaged: rebuilt below
    arrays = build()
    tmp = Path(tempfile.mkdtemp(prefix=f".{folder.name}.", dir=folder.parent))
    try:
        for n, a in arrays.items():
            np.save(tmp / f"{n}.npy", np.asanyarray(a), allow_pickle=False)
        (tmp / "arrays.json").write_text(json.dumps(list(arrays)))
        if folder.exists():  # damaged, or another process won the race
            shutil.rmtree(folder, ignore_errors=True)
        try:
            os.replace(tmp, folder)
        except OSError:  # another process put a complete folder there first
            pass
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return arrays
