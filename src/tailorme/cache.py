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
