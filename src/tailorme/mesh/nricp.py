"""Non-rigid ICP: a membrane-regularised registration of one triangle mesh onto another.

Used once per sex by :mod:`tailorme.population.correspondence` to register the template's
mean skin onto an Anny body; generic over triangle meshes ((n, 3) vertices, (m, 3) faces,
metres). Each iteration is one sparse SPD solve of

    alpha |D (X - X0)|^2 + sum_i w_i |x_i - c_i|^2 + sum_j v_j |B_j X - y_j|^2

with D the (weighted) edge differences (a membrane on the displacement from the rest shape),
c_i the closest target point of vertex i (forward pairs), y_j target points that the mesh must
cover and B_j their closest points on the current mesh (backward pairs); pairs farther than a
distance or more than 60 degrees apart in normal are dropped. ``alpha`` follows a softening
:data:`SCHEDULE`.
"""

from __future__ import annotations

from typing import Callable

import numpy as np
import scipy.sparse as sp

from .closest import NearestFaces
from .geometry import adjacency, edges, face_normals, vertex_normals
from .solvers import TRANSIENT, SPDSolver

#: (membrane weight alpha, iterations, max pair distance in m) of the non-rigid ICP stages
SCHEDULE = ((30.0, 8, 0.05), (10.0, 6, 0.04), (3.0, 5, 0.03), (1.0, 5, 0.02), (0.3, 4, 0.015),
            (0.1, 4, 0.01), (0.03, 4, 0.01))


def flipped(X: np.ndarray, X0: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(m,) bool: the face normal of X (n, 3) points away from that of X0 (n, 3)."""
    return np.einsum("ij,ij->i", face_normals(X, faces), face_normals(X0, faces)) < 0


def nricp(X0: np.ndarray, faces: np.ndarray, target: NearestFaces, target_normals: np.ndarray,
          cover: np.ndarray, cover_normals: np.ndarray, w_fwd: np.ndarray,
          w_bwd: np.ndarray | float, schedule=SCHEDULE, edge_weights: np.ndarray | None = None,
          X: np.ndarray | None = None) -> np.ndarray:
    """Non-rigid ICP of the mesh (X0 (n, 3), faces (m, 3)) onto a target surface.

    target : the target's :class:`~tailorme.mesh.closest.NearestFaces`
    target_normals : (m_t, 3) unit face normals of the target, indexed by its face ids
    cover, cover_normals : (k, 3) target points the mesh must reach and their unit normals
    w_fwd : (n,) forward weights per vertex; w_bwd : (k,) or scalar backward weights
    schedule : (alpha, iterations, max distance) stages; edge_weights : (e,) per edge of
        :func:`~tailorme.mesh.geometry.edges` (default 1)
    X : (n, 3) start (default X0; the membrane always measures the displacement from X0)

    Returns the registered vertices (n, 3).
    """
    E, n = edges(faces), len(X0)
    ew = np.ones(len(E)) if edge_weights is None else np.asarray(edge_weights, dtype=np.float64)
    r = np.arange(len(E))
    D = sp.csr_matrix((np.r_[ew, -ew], (np.r_[r, r], np.r_[E[:, 0], E[:, 1]])), shape=(len(E), n))
    Lm = (D.T @ D).tocsr()
    LX0, X = Lm @ X0, (X0 if X is None else X).copy()
    rows = np.repeat(np.arange(len(cover)), 3)
    for alpha, iters, dmax in schedule:
        for _ in range(iters):
            fi, _, c, d = target.closest(X)
            normal_ok = np.einsum("ij,ij->i", vertex_normals(X, faces, weighting="area"),
                                  target_normals[fi]) > 0.5
            wf = w_fwd * ((d < dmax) & normal_ok)
            gi, gb, _, gd = NearestFaces(X, faces).closest(cover)
            wb = w_bwd * ((gd < dmax)
                          & (np.einsum("ij,ij->i", face_normals(X, faces)[gi], cover_normals) > 0.5))
            B = sp.csr_matrix((gb.ravel(), (rows, faces[gi].ravel())), shape=(len(cover), n))
            A = alpha * Lm + sp.diags(wf) + B.T @ sp.diags(wb) @ B
            X = SPDSolver(A, backend=TRANSIENT).solve(alpha * LX0 + wf[:, None] * c + B.T @ (wb[:, None] * cover))
    return X


def fit_surface(X0: np.ndarray, faces: np.ndarray, target: NearestFaces,
                target_normals: np.ndarray, cover: np.ndarray, cover_normals: np.ndarray,
                w_fwd: np.ndarray, w_bwd: np.ndarray | float, rounds: int = 3,
                log: Callable[[str], None] | None = None) -> np.ndarray:
    """The whole registration: :func:`nricp` over :data:`SCHEDULE` with strain-weighted edges
    (1 / rest length, capped at 10x the median: small face and finger triangles as stiff as
    large ones). The stages from alpha = 1 re-run up to ``rounds`` times with 3x stiffer edges
    and half the forward weight within 2 rings of flipped triangles. Arguments as
    :func:`nricp`; returns the registered vertices (n, 3)."""
    E = edges(faces)
    le = np.linalg.norm(X0[E[:, 0]] - X0[E[:, 1]], axis=1)
    ew = np.minimum(np.median(le) / np.maximum(le, 1e-9), 10.0)
    args = (target, target_normals, cover, cover_normals)
    XA = nricp(X0, faces, *args, w_fwd, w_bwd, SCHEDULE[:3], ew)
    adj, wf = adjacency(faces, len(X0)), np.array(w_fwd, dtype=np.float64)
    X = XA
    for r in range(rounds + 1):
        X = nricp(X0, faces, *args, wf, w_bwd, SCHEDULE[3:], ew, XA)
        fl = flipped(X, X0, faces)
        if log is not None:
            log(f"non-rigid ICP round {r}: {int(fl.sum())} flipped triangles")
        if not fl.any():
            break
        bad = np.zeros(len(X0), bool)
        bad[faces[fl].ravel()] = True
        for _ in range(2):
            bad |= (adj @ bad.astype(float)) > 0
        ew = np.where(bad[E].any(1), ew * 3.0, ew)
        wf[bad] *= 0.5
    return X
