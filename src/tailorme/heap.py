"""The process heap (glibc's malloc), tuned for the decoder's large short-lived tensors.

By default glibc serves every block above 128 KiB-32 MiB (its adaptive mmap threshold) with
a fresh ``mmap`` and returns freed memory to the system at once, so each decode of the
37,143-vertex network page-faults its 40 MB activations in again: on 2 cores a third of a
decode and of a fit step went to the kernel zeroing pages. :func:`keep_freed` makes the heap
keep and reuse them (decode 60 -> 38 ms, fit step forward + backward 124 -> 84 ms, measured
in one run); :func:`release` hands what is free back explicitly, where a long loop wants
its memory flat (``tailorme sample`` after every body).

Both are no-ops off glibc, and :func:`keep_freed` is skipped with ``TAILORME_KEEP_HEAP=0``.
"""

from __future__ import annotations

import ctypes
import functools
import os

_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3


@functools.lru_cache(maxsize=1)
def _libc():
    try:
        libc = ctypes.CDLL("libc.so.6")
        return libc if hasattr(libc, "mallopt") and hasattr(libc, "malloc_trim") else None
    except OSError:
        return None


def keep_freed(limit_bytes: int = 1 << 30) -> bool:
    """Serve blocks up to ``limit_bytes`` from the heap and keep freed memory for reuse (up
    to 2 GiB free at its top before glibc trims on its own). True when applied."""
    libc = _libc()
    if libc is None or os.environ.get("TAILORME_KEEP_HEAP", "1").strip() == "0":
        return False
    return bool(libc.mallopt(_M_MMAP_THRESHOLD, int(limit_bytes))
                and libc.mallopt(_M_TRIM_THRESHOLD, 2**31 - 1))


def release() -> None:
    """Return the heap's free memory to the system now (``malloc_trim``)."""
    libc = _libc()
    if libc is not None:
        libc.malloc_trim(0)
