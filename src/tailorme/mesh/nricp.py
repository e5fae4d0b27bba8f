"""Non-rigid surface registration helpers: closest points, a membrane-regularised NRICP.

Used once per sex by :mod:`tailorme.population.correspondence` to register the template's mean skin onto
an Anny body; generic over triangle meshes ((n, 3) vertices, (m, 3) faces, metres).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import torch
from scipy.spatial import cKDTree

from .geometry import adjacency, edges
from .solvers import SPDSolver


def _is_torch(x) -> bool:
    return isinstance(x, torch.Tensor)


#: (membrane weight, iterations, max pair distance in m) of the non-rigid ICP
SCHEDULE = ((30.0, 8, 0.05), (10.0, 6, 0.04), (3.0, 5, 0.03), (1.0, 5, 0.02), (0.3, 4, 0.015),
            (0.1, 4, 0.01), (0.03, 4, 0.01))


def _vertex_normals(V, F):
    """Area-weighted unit vertex normals, V (..., n, 3) torch or numpy (same type back)."""
    is_np = not _is_torch(V)
    Vt = torch.as_tensor(V) if is_np else V
    Ft = torch.as_tensor(F, device=Vt.device)
    a = Vt[..., Ft[:, 0], :]
    fn = torch.linalg.cross(Vt[..., Ft[:, 1], :] - a, Vt[..., Ft[:, 2], :] - a)
    N = torch.zeros_like(Vt)
    for k in range(3):
        N = N.index_add(-2, Ft[:, k], fn)
    N = N / N.norm(dim=-1, keepdim=True).clamp_min(1e-20)
    return N.numpy() if is_np else N


def _face_normals(V, F):
    n = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    return n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-20)


def _flipped(X, X0, F):
    """(m,) bool: face normal of X points away from that of X0."""
    return np.einsum("ij,ij->i", _face_normals(X, F), _face_normals(X0, F)) < 0


def _closest_on_triangles(p, a, b, c):
    """Barycentrics (..., 3) of the closest point to p on triangles (a, b, c) (Ericson 5.1.5)."""
    dot = lambda u, v: np.einsum("...i,...i->...", u, v)  # noqa: E731
    ab, ac = b - a, c - a
    d1, d2, d3, d4 = dot(ab, p - a), dot(ac, p - a), dot(ab, p - b), dot(ac, p - b)
    d5, d6 = dot(ab, p - c), dot(ac, p - c)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    eps = 1e-30
    den = np.where(np.abs(va + vb + vc) > eps, va + vb + vc, eps)
    t_ab, t_ac = d1 / np.maximum(d1 - d3, eps), d2 / np.maximum(d2 - d6, eps)
    t_bc = (d4 - d3) / np.maximum((d4 - d3) + (d5 - d6), eps)
    conds = [(d1 <= 0) & (d2 <= 0), (d3 >= 0) & (d4 <= d3), (vc <= 0) & (d1 >= 0) & (d3 <= 0),
             (d6 >= 0) & (d5 <= d6), (vb <= 0) & (d2 >= 0) & (d6 <= 0),
             (va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0)]
    z, o = np.zeros_like(d1), np.ones_like(d1)
    v = np.select(conds, [z, o, t_ab, z, z, 1 - t_bc], vb / den)
    w = np.select(conds, [z, z, z, o, t_ac, t_bc], vc / den)
    return np.stack((1 - v - w, v, w), axis=-1)


class _Surface:
    """Closest points on triangles: the k nearest face centroids, then exact distances."""

    def __init__(self, V, F, face_ids=None, k: int = 10):
        self.V, self.F, self.k = V, F, k
        self.ids = np.arange(len(F)) if face_ids is None else np.asarray(face_ids)
        self.tree = cKDTree(V[F[self.ids]].mean(1))

    def closest(self, P):
        """-> face ids (n,), barycentrics (n, 3), points (n, 3), distances (n,)."""
        fid = self.ids[self.tree.query(P, k=self.k)[1]]  # (n, k)
        tri = self.V[self.F[fid]]  # (n, k, 3, 3)
        bary = _closest_on_triangles(P[:, None], tri[..., 0, :], tri[..., 1, :], tri[..., 2, :])
        pts = np.einsum("nki,nkij->nkj", bary, tri)
        d = np.linalg.norm(pts - P[:, None], axis=-1)
        r, j = np.arange(len(P)), d.argmin(1)
        return fid[r, j], bary[r, j], pts[r, j], d[r, j]


def _stats_mm(d) -> dict:
    d = np.asarray(d) * 1000.0
    return dict(mean=float(d.mean()), p95=float(np.percentile(d, 95)), max=float(d.max()))



def _nricp(X0, F, target, tgt_fn, w_fwd, cover, cover_n, w_bwd, schedule, edge_w, X=None):
    """Non-rigid ICP: per iteration one SPD solve of ``alpha |D (X - X0)|^2 + sum w_fwd |x - c|^2
    + sum w_bwd |B x - y|^2`` (c closest target points, y ``cover`` points, B rows of their
    closest template points, D weighted edge differences); far or >60 degree pairs dropped."""
    E, n = edges(F), len(X0)
    r = np.arange(len(E))
    D = sp.csr_matrix((np.r_[edge_w, -edge_w], (np.r_[r, r], np.r_[E[:, 0], E[:, 1]])),
                      shape=(len(E), n))
    Lm = (D.T @ D).tocsr()
    LX0, X = Lm @ X0, (X0 if X is None else X).copy()
    rows = np.repeat(np.arange(len(cover)), 3)
    for alpha, iters, dmax in schedule:
        for _ in range(iters):
            fi, _, c, d = target.closest(X)
            wf = w_fwd * ((d < dmax) & (np.einsum("ij,ij->i", _vertex_normals(X, F), tgt_fn[fi])
                                        > 0.5))
            gi, gb, _, gd = _Surface(X, F).closest(cover)
            wb = w_bwd * ((gd < dmax)
                          & (np.einsum("ij,ij->i", _face_normals(X, F)[gi], cover_n) > 0.5))
            B = sp.csr_matrix((gb.ravel(), (rows, F[gi].ravel())), shape=(len(cover), n))
            A = alpha * Lm + sp.diags(wf) + B.T @ sp.diags(wb) @ B
            X = SPDSolver(A).solve(alpha * LX0 + wf[:, None] * c + B.T @ (wb[:, None] * cover))
    return X


def _fit_surface(X0, F, target, tgt_fn, w_fwd, cover, cover_n, w_bwd, rounds=3, log=print):
    """:data:`SCHEDULE` with strain-weighted edges (1 / rest length: small face and finger
    triangles as stiff as large ones); the stages from alpha = 1 re-run up to ``rounds`` times
    with 3x stiffer edges and half the data weight within 2 rings of flipped triangles."""
    E = edges(F)
    le = np.linalg.norm(X0[E[:, 0]] - X0[E[:, 1]], axis=1)
    ew = np.minimum(np.median(le) / np.maximum(le, 1e-9), 10.0)
    XA = _nricp(X0, F, target, tgt_fn, w_fwd, cover, cover_n, w_bwd, SCHEDULE[:3], ew)
    adj, wf = adjacency(F, len(X0)), w_fwd.copy()
    for r in range(rounds + 1):
        X = _nricp(X0, F, target, tgt_fn, wf, cover, cover_n, w_bwd, SCHEDULE[3:], ew, XA)
        fl = _flipped(X, X0, F)
        log(f"non-rigid ICP round {r}: {int(fl.sum())} flipped triangles")
        if not fl.any() or r == rounds:
            return X
        bad = np.zeros(len(X0), bool)
        bad[F[fl].ravel()] = True
        for _ in range(2):
            bad |= (adj @ bad.astype(float)) > 0
        ew = np.where(bad[E].any(1), ew * 3.0, ew)
        wf[bad] *= 0.5


