"""Compiled per-prism kernels of the volumetric deformation transfer (numba, parallel).

Kept apart so that :mod:`tailorme.population.transfer` reads as the math; these loops fuse what numpy
would do in a dozen passes over (B, 26552, 6, 3) temporaries.
"""

from __future__ import annotations

import os

import numba as nb
import numpy as np

# torch brings its own OpenMP runtime; a second busy-waiting OpenMP pool for numba on the same
# two cores starves both (measured: 230 -> 15 pairs/s next to one busy process). numba's own
# work-queue pool does not spin.
if "NUMBA_THREADING_LAYER" not in os.environ:
    nb.config.THREADING_LAYER = "workqueue"

#: Pairs processed together per pass over the prisms: keeps the donors' nodes in cache.
PAIR_CHUNK = 8


@nb.njit(cache=True, inline="always")
def _frame(x, i0, i1, i2, r):
    """Orthonormal frame [e1 | n x e1 | n] of triangle (x[i0], x[i1], x[i2]) into r (3, 3)."""
    e = np.empty(3)
    u = np.empty(3)
    for c in range(3):
        e[c] = x[i1, c] - x[i0, c]
        u[c] = x[i2, c] - x[i0, c]
    n0 = e[1] * u[2] - e[2] * u[1]
    n1 = e[2] * u[0] - e[0] * u[2]
    n2 = e[0] * u[1] - e[1] * u[0]
    ln = np.sqrt(n0 * n0 + n1 * n1 + n2 * n2)
    le = np.sqrt(e[0] * e[0] + e[1] * e[1] + e[2] * e[2])
    n0, n1, n2 = n0 / ln, n1 / ln, n2 / ln
    e0, e1, e2 = e[0] / le, e[1] / le, e[2] / le
    r[0, 0], r[1, 0], r[2, 0] = e0, e1, e2
    r[0, 1], r[1, 1], r[2, 1] = n1 * e2 - n2 * e1, n2 * e0 - n0 * e2, n0 * e1 - n1 * e0
    r[0, 2], r[1, 2], r[2, 2] = n0, n1, n2


@nb.njit(cache=True)
def rotated_prisms(src, dst, pair_i, pair_j, prism_nodes, frames_mu, weights, source_frames,
                   out):
    """Per prism p and pair b: Y = (1 - w_p) R_j R_ref^T x_i + w_p x_j on the prism's 6 nodes.

    src (I, N, 3), dst (J, N, 3) samples; pair_i, pair_j (B,) donor indices; prism_nodes
    (P, 6) sample indices (wrap corners, then skin corners); frames_mu (P, 3, 3); weights (P,);
    out (6P, 3B) receives Y with rows (p, slot) and columns (b, coordinate).
    """
    n_b = pair_i.shape[0]
    for c0 in range(0, n_b, PAIR_CHUNK):
        _rotate_chunk(src, dst, pair_i, pair_j, prism_nodes, frames_mu, weights, source_frames,
                      out, c0, min(n_b, c0 + PAIR_CHUNK))


@nb.njit(parallel=True, cache=True)
def _rotate_chunk(src, dst, pair_i, pair_j, prism_nodes, frames_mu, weights, source_frames,
                  out, b0, b1):
    for p in nb.prange(prism_nodes.shape[0]):
        rj = np.empty((3, 3))
        rr = np.empty((3, 3))
        q = np.empty((3, 3))
        w = weights[p]
        a0, a1, a2 = prism_nodes[p, 0], prism_nodes[p, 1], prism_nodes[p, 2]
        for b in range(b0, b1):
            xi = src[pair_i[b]]
            xj = dst[pair_j[b]]
            _frame(xj, a0, a1, a2, rj)
            if source_frames:
                _frame(xi, a0, a1, a2, rr)
            else:
                rr[:, :] = frames_mu[p]
            for r in range(3):
                for c in range(3):
                    q[r, c] = rj[r, 0] * rr[c, 0] + rj[r, 1] * rr[c, 1] + rj[r, 2] * rr[c, 2]
            for s in range(6):
                v = prism_nodes[p, s]
                for r in range(3):
                    y = q[r, 0] * xi[v, 0] + q[r, 1] * xi[v, 1] + q[r, 2] * xi[v, 2]
                    if w > 0.0:
                        y = (1.0 - w) * y + w * xj[v, r]
                    out[6 * p + s, 3 * b + r] = y
