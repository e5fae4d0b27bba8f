"""Prefactored sparse solvers: factorise once, back-substitute many right-hand sides.

:class:`SPDSolver` uses CHOLMOD through ``cholespy`` when it is installed (about twice as fast
per solve on 2 cores) and SuperLU from scipy otherwise. Factorisations made again and again
over a process's life (every resolve iteration, every registration step) take
:data:`TRANSIENT` instead: cholespy keeps about 0.3 MB of every factorisation it has made.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

try:  # optional accelerator
    import torch
    from cholespy import CholeskySolverD, MatrixType
except ImportError:  # pragma: no cover - exercised when cholespy is absent
    CholeskySolverD = None

#: Backend of factorisations made many times per process, each used for a few solves.
#: cholespy 2.2 does not give back about 0.3 MB of each factorisation (100 factorisations of a
#: 13,391-unknown wrap system: RSS +31 MB; SuperLU: flat), which made ``tailorme sample`` grow
#: 0.3 MB per body; SuperLU factors these systems as fast, its slower solves matter only to the
#: long-lived solvers (the transfer's, the stitcher's), which keep ``"auto"``.
TRANSIENT = "superlu"


class SPDSolver:
    """Solve ``A x = b`` for a symmetric positive definite sparse ``A`` (n, n).

    Parameters
    ----------
    A : scipy sparse matrix, symmetric positive definite
    backend : ``"auto"`` (cholespy if available), ``"cholmod"`` or ``"superlu"``
    """

    def __init__(self, A: sp.spmatrix, backend: str = "auto"):
        A = sp.csc_matrix(A)
        A = ((A + A.T) * 0.5).tocsc()  # exact symmetry for the Cholesky backends
        A.sort_indices()
        self.n = A.shape[0]
        if backend == "auto":
            backend = "cholmod" if CholeskySolverD is not None else "superlu"
        if backend == "cholmod":
            if CholeskySolverD is None:
                raise ImportError("backend 'cholmod' needs the cholespy package")
            self._chol = CholeskySolverD(
                self.n, torch.from_numpy(A.indptr.astype(np.int32)),
                torch.from_numpy(A.indices.astype(np.int32)), torch.from_numpy(A.data.copy()),
                MatrixType.CSC)
        elif backend == "superlu":
            self._lu = spla.splu(A, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                                 options={"SymmetricMode": True})
        else:
            raise ValueError(f"unknown backend {backend!r} (use auto, cholmod or superlu)")
        self.backend = backend

    def solve(self, b: np.ndarray) -> np.ndarray:
        """(n,) or (n, k) right-hand sides -> solutions of the same shape (float64)."""
        b = np.asarray(b, dtype=np.float64)
        if self.backend == "superlu":
            return self._lu.solve(b)
        bt = torch.from_numpy(np.ascontiguousarray(b.reshape(self.n, -1)))
        x = torch.empty_like(bt)
        self._chol.solve(bt, x)
        return x.numpy().reshape(b.shape)
