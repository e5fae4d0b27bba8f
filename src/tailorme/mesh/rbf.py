"""Triharmonic radial-basis-function space warps (Botsch & Kobbelt 2005), factorised once.

A warp interpolates displacements d_i given at centres c_i:

    f(x) = sum_i a_i |x - c_i|^3 + b_0 + B x,      f(c_i) = d_i,  sum_i a_i = 0, sum_i a_i c_i = 0.

The (n + 4)^2 system [[Phi, P], [P^T, 0]] depends only on the centres (the template), so
:class:`TriharmonicWarp` LU-factorises it once; each new set of displacements costs one
back-substitution, and warping a fixed point set (the mean wrap, the bones) is one matrix
product with a precomputed kernel matrix (paper section 5.3).
"""

from __future__ import annotations

import numba as nb
import numpy as np
import scipy.linalg as sla

from . import kernels  # noqa: F401  (selects numba's threading layer before first use)


def farthest_point_sampling(points: np.ndarray, k: int, start: int = 0,
                            candidates: np.ndarray | None = None) -> np.ndarray:
    """(k,) indices of ``k`` points chosen greedily farthest from those already chosen.

    Parameters
    ----------
    points : (n, 3)
    k : number of samples
    start : first index (deterministic)
    candidates : optional (m,) indices to sample from (default: all)
    """
    pts = np.asarray(points, dtype=np.float64)
    cand = np.arange(len(pts)) if candidates is None else np.asarray(candidates)
    if k > len(cand):
        raise ValueError(f"cannot sample {k} of {len(cand)} points")
    sub = pts[cand]
    first = int(np.flatnonzero(cand == start)[0]) if start in cand else 0
    chosen = np.empty(k, dtype=np.int64)
    chosen[0] = first
    dist = np.linalg.norm(sub - sub[first], axis=1)
    for n in range(1, k):
        i = int(np.argmax(dist))
        chosen[n] = i
        dist = np.minimum(dist, np.linalg.norm(sub - sub[i], axis=1))
    return cand[chosen]


def fps_centres(points: np.ndarray, groups) -> np.ndarray:
    """(k,) indices of warp centres chosen group by group by farthest-point sampling.

    points : (n, 3)
    groups : sequence of ``(candidates (m_i,) indices, count)``; each group samples ``count``
        of its candidates not chosen by an earlier group (in their given order), starting at
        the first of them. k = sum of the counts.
    """
    chosen = np.zeros(0, np.int64)
    for candidates, count in groups:
        cand = np.asarray(candidates, dtype=np.int64)
        cand = cand[~np.isin(cand, chosen)]
        if count > 0:
            pick = farthest_point_sampling(points, int(count), start=int(cand[0]), candidates=cand)
            chosen = np.concatenate([chosen, pick])
    return chosen


def fps_warp(rest: np.ndarray, groups, cache: tuple | None = None
             ) -> tuple[np.ndarray, "TriharmonicWarp"]:
    """Centres by :func:`fps_centres` on ``rest`` (n, 3) and the :class:`TriharmonicWarp`
    prefactored on them: (centres (k,), warp). A new shape ``x`` (n, 3) then moves any point
    set by ``warp.displacement(points, x[centres] - rest[centres])``.

    ``cache``: strings naming ``rest`` and ``groups`` (e.g. the template hash and the sex);
    the centres and the factor are then kept on disk (:func:`tailorme.cache.cached_arrays`,
    memory-mapped): 2.1 s of sampling and factorising 3000 centres become a 10 ms read."""
    rest = np.asarray(rest, dtype=np.float64)

    def build() -> dict:
        centres = fps_centres(rest, groups)
        lu, piv = TriharmonicWarp(rest[centres]).factor
        return {"centres": centres, "lu": lu, "piv": piv}

    if cache is None:
        arrays = build()
    else:
        from ..cache import cached_arrays

        arrays = cached_arrays("fps_warp", (*cache, WARP_VERSION), build)
    centres = np.asarray(arrays["centres"])
    return centres, TriharmonicWarp(rest[centres], (arrays["lu"], np.asarray(arrays["piv"])))


#: Bumped when :func:`fps_centres` or the system changes (keys the cached factor).
WARP_VERSION = "1"


@nb.njit(parallel=True, cache=True, fastmath=True)
def _evaluate(x, cx, cy, cz, w0, w1, w2, lin, out):  # pragma: no cover - compiled
    """out[p] = sum_i w_i |x_p - c_i|^3 + lin_0 + lin_{1:} x_p, one point per thread. The
    centres and weights come as separate contiguous columns so that the inner loop
    vectorises: 4x faster than on (n, 3) rows, the same sums."""
    n = cx.shape[0]
    for p in nb.prange(x.shape[0]):
        px, py, pz = x[p, 0], x[p, 1], x[p, 2]
        a0 = 0.0
        a1 = 0.0
        a2 = 0.0
        for i in range(n):
            dx, dy, dz = px - cx[i], py - cy[i], pz - cz[i]
            r2 = dx * dx + dy * dy + dz * dz
            k = r2 * np.sqrt(r2)
            a0 += k * w0[i]
            a1 += k * w1[i]
            a2 += k * w2[i]
        out[p, 0] = a0 + lin[0, 0] + lin[1, 0] * px + lin[2, 0] * py + lin[3, 0] * pz
        out[p, 1] = a1 + lin[0, 1] + lin[1, 1] * px + lin[2, 1] * py + lin[3, 1] * pz
        out[p, 2] = a2 + lin[0, 2] + lin[1, 2] * px + lin[2, 2] * py + lin[3, 2] * pz


def _kernel(x: np.ndarray, c: np.ndarray) -> np.ndarray:
    d2 = (x * x).sum(1)[:, None] + (c * c).sum(1)[None, :] - 2.0 * x @ c.T
    r = np.sqrt(np.maximum(d2, 0.0))
    return r * r * r


class TriharmonicWarp:
    """phi(r) = r^3 warp with a linear polynomial, prefactored on fixed centres.

    Parameters
    ----------
    centres : (n, 3) rest positions of the centres (metres)
    factor : optional ``(lu (n + 4, n + 4), piv (n + 4,))``: :attr:`factor` of a warp on the
        same centres (e.g. read from a cache), instead of factorising again
    """

    def __init__(self, centres: np.ndarray, factor: tuple | None = None):
        c = np.asarray(centres, dtype=np.float64)
        n = len(c)
        self.centres = c
        if factor is not None:
            lu, piv = factor
            if lu.shape != (n + 4, n + 4) or piv.shape != (n + 4,):
                raise ValueError(f"factor of shape {lu.shape} does not fit {n} centres")
            self._lu = (lu, piv)
            return
        a = np.zeros((n + 4, n + 4))
        a[:n, :n] = _kernel(c, c)
        p = np.concatenate([np.ones((n, 1)), c], axis=1)
        a[:n, n:] = p
        a[n:, :n] = p.T
        self._lu = sla.lu_factor(a, check_finite=False)

    @property
    def factor(self) -> tuple[np.ndarray, np.ndarray]:
        """``(lu, piv)`` of the system (scipy's ``lu_factor``; ``lu`` in Fortran order)."""
        return self._lu

    def coefficients(self, displacements: np.ndarray) -> np.ndarray:
        """(n + 4, 3) or (B, n + 4, 3) weights for (n, 3) or (B, n, 3) centre displacements."""
        d = np.asarray(displacements, dtype=np.float64)
        n = len(self.centres)
        batch = d.ndim == 3
        d = d[None] if not batch else d
        rhs = np.zeros((n + 4, 3 * len(d)))
        rhs[:n] = d.transpose(1, 0, 2).reshape(n, -1)
        w = sla.lu_solve(self._lu, rhs, check_finite=False)
        w = w.reshape(n + 4, len(d), 3).transpose(1, 0, 2)
        return w if batch else w[0]

    def basis(self, points: np.ndarray) -> np.ndarray:
        """(m, n + 4) evaluation matrix at fixed points: ``f(points) = basis @ coefficients``."""
        x = np.asarray(points, dtype=np.float64)
        return np.concatenate([_kernel(x, self.centres), np.ones((len(x), 1)), x], axis=1)

    def displacement(self, points: np.ndarray, displacements: np.ndarray,
                     basis: np.ndarray | None = None, chunk: int = 8192) -> np.ndarray:
        """Warp displacement at ``points`` (m, 3) for centre ``displacements`` (n, 3) or
        (B, n, 3); returns (m, 3) or (B, m, 3). Pass a precomputed ``basis`` to reuse it."""
        w = self.coefficients(displacements)
        if basis is not None:
            return basis @ w
        x = np.ascontiguousarray(points, dtype=np.float64)
        if w.ndim == 2:  # one set: compiled kernel, no (m, n) temporaries
            out = np.empty((len(x), 3))
            n = len(self.centres)
            cols = [np.ascontiguousarray(a) for a in (*self.centres.T, *w[:n].T)]
            _evaluate(x, *cols, np.ascontiguousarray(w[n:]), out)
            return out
        out = np.empty(w.shape[:-2] + (len(x), 3))
        for s in range(0, len(x), chunk):
            out[..., s:s + chunk, :] = self.basis(x[s:s + chunk]) @ w
        return out

    def __call__(self, points: np.ndarray, displacements: np.ndarray,
                 basis: np.ndarray | None = None) -> np.ndarray:
        """Warped points ``points + f(points)``."""
        return np.asarray(points) + self.displacement(points, displacements, basis)
