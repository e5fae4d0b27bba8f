"""numpy's BLAS threads beside PyTorch's: one, so that the two pools do not starve each other.

numpy and scipy bring OpenBLAS with its own pool of worker threads, which busy-wait for the
next call for a long while after each one (OpenBLAS's default: about 2^28 cycles). PyTorch's
OpenMP pool spins between its operations too. Where small numpy products alternate with torch
operations on a machine with as many cores as torch has threads, a spinning BLAS worker takes
the core that torch's next parallel region waits for, and back: the pose step
(:mod:`tailorme.register.unpose`: Anny's forward pass in torch, its Gauss-Newton normal
equations in numpy) took 1.37 s with OpenBLAS's two threads and 0.78 s with one on 2 cores,
post-processing 0.38 -> 0.35 s, the fit the same (medians, alternated in one process). The
numpy products of this package are small (n x 3 points, a few hundred unknowns), so a second
BLAS thread gains nothing; torch keeps its threads.

:func:`one_blas_thread` is applied when a model loads (:meth:`tailorme.TailorMe.load`), with
:func:`tailorme.heap.keep_freed`; it leaves BLAS alone where the user chose its thread count
(``OPENBLAS_NUM_THREADS``, ``OMP_NUM_THREADS``, ``MKL_NUM_THREADS``) or sets
``TAILORME_BLAS_THREADS=0``.
"""

from __future__ import annotations

import os

#: Environment variables that mean the user chose the BLAS thread count.
CHOSEN = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "BLIS_NUM_THREADS")


def one_blas_thread() -> bool:
    """Limit the BLAS libraries loaded in this process (numpy's; scipy's where scipy.linalg
    is imported) to one thread. True when applied."""
    if os.environ.get("TAILORME_BLAS_THREADS", "1").strip() == "0":
        return False
    if any(os.environ.get(k, "").strip() for k in CHOSEN):
        return False
    from threadpoolctl import threadpool_limits

    threadpool_limits(limits=1, user_api="blas")
    return True
