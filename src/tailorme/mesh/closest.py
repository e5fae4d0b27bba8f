"""Closest points on triangle meshes: the exact point-triangle routine (Ericson, *Real-Time
Collision Detection*, 5.1.5) and the one nearest-face search built on it (the ``k`` faces with
the nearest centroids, then exact distances).

One compiled kernel serves every caller: the registration (:mod:`tailorme.mesh.nricp`), the
up-sampling weights of the mesh hierarchy (:func:`closest_weights`), the planes of the collision
resolver and the wrap clearance (:mod:`tailorme.core.collision`). Among equally close faces the
first candidate wins (for :class:`NearestFaces`: the one with the nearest centroid).
"""

from __future__ import annotations

import numba as nb
import numpy as np
from scipy.spatial import cKDTree

from . import kernels  # noqa: F401  (selects numba's threading layer before first use)


@nb.njit(cache=True, inline="always")
def _dot(u0, u1, u2, v0, v1, v2):
    return u0 * v0 + u1 * v1 + u2 * v2


@nb.njit(cache=True)
def _closest_bary(p, a, b, c):  # pragma: no cover - compiled
    """Barycentrics (u, v, w) of the point of triangle abc closest to p (Voronoi regions of
    the corners, then the edges, then the interior; degenerate edges count as corners)."""
    eps = 1e-300
    ab0, ab1, ab2 = b[0] - a[0], b[1] - a[1], b[2] - a[2]
    ac0, ac1, ac2 = c[0] - a[0], c[1] - a[1], c[2] - a[2]
    d1 = _dot(ab0, ab1, ab2, p[0] - a[0], p[1] - a[1], p[2] - a[2])
    d2 = _dot(ac0, ac1, ac2, p[0] - a[0], p[1] - a[1], p[2] - a[2])
    if d1 <= 0 and d2 <= 0:
        return 1.0, 0.0, 0.0
    d3 = _dot(ab0, ab1, ab2, p[0] - b[0], p[1] - b[1], p[2] - b[2])
    d4 = _dot(ac0, ac1, ac2, p[0] - b[0], p[1] - b[1], p[2] - b[2])
    if d3 >= 0 and d4 <= d3:
        return 0.0, 1.0, 0.0
    vc = d1 * d4 - d3 * d2
    if vc <= 0 and d1 >= 0 and d3 <= 0:
        t = d1 / max(d1 - d3, eps)
        return 1.0 - t, t, 0.0
    d5 = _dot(ab0, ab1, ab2, p[0] - c[0], p[1] - c[1], p[2] - c[2])
    d6 = _dot(ac0, ac1, ac2, p[0] - c[0], p[1] - c[1], p[2] - c[2])
    if d6 >= 0 and d5 <= d6:
        return 0.0, 0.0, 1.0
    vb = d5 * d2 - d1 * d6
    if vb <= 0 and d2 >= 0 and d6 <= 0:
        t = d2 / max(d2 - d6, eps)
        return 1.0 - t, 0.0, t
    va = d3 * d6 - d5 * d4
    if va <= 0 and d4 - d3 >= 0 and d5 - d6 >= 0:
        t = (d4 - d3) / max((d4 - d3) + (d5 - d6), eps)
        return 0.0, 1.0 - t, t
    den = va + vb + vc
    if den <= eps:  # a degenerate triangle none of whose regions claimed p
        return 1.0 / 3, 1.0 / 3, 1.0 / 3
    v, w = vb / den, vc / den
    return 1.0 - v - w, v, w


@nb.njit(parallel=True, cache=True)
def _closest_rows(P, A, B, C, out):  # pragma: no cover - compiled
    for r in nb.prange(P.shape[0]):
        out[r, 0], out[r, 1], out[r, 2] = _closest_bary(P[r], A[r], B[r], C[r])


@nb.njit(parallel=True, cache=True)
def _closest_candidates(V, F, P, cand, face, bary, d2):  # pragma: no cover - compiled
    """Per point r the closest of the faces cand[r] (-1: none; the first of equals wins)."""
    for r in nb.prange(P.shape[0]):
        best = np.inf
        for k in range(cand.shape[1]):
            f = cand[r, k]
            if f < 0:
                continue
            a, b, c = V[F[f, 0]], V[F[f, 1]], V[F[f, 2]]
            u, v, w = _closest_bary(P[r], a, b, c)
            q0 = u * a[0] + v * b[0] + w * c[0] - P[r, 0]
            q1 = u * a[1] + v * b[1] + w * c[1] - P[r, 1]
            q2 = u * a[2] + v * b[2] + w * c[2] - P[r, 2]
            d = q0 * q0 + q1 * q1 + q2 * q2
            if d < best:
                best = d
                face[r], bary[r, 0], bary[r, 1], bary[r, 2] = f, u, v, w
        d2[r] = best


def closest_point_on_triangles(p: np.ndarray, a: np.ndarray, b: np.ndarray,
                               c: np.ndarray) -> np.ndarray:
    """(..., 3) barycentrics (u, v, w) of the closest point ``u a + v b + w c`` to ``p`` on
    each triangle (a, b, c); all four are (..., 3) arrays, broadcast against each other."""
    p, a, b, c = np.broadcast_arrays(*(np.asarray(x, dtype=np.float64) for x in (p, a, b, c)))
    shape = p.shape
    flat = [np.ascontiguousarray(x.reshape(-1, 3)) for x in (p, a, b, c)]
    out = np.empty((len(flat[0]), 3))
    _closest_rows(*flat, out)
    return out.reshape(shape)


def closest_on_faces(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray,
                     candidates: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The closest of given candidate faces for each point.

    vertices (nv, 3), faces (m, 3), points (n, 3), candidates (n, k) face ids (-1: none).
    Returns face (n,) int64 (-1 where a row has no candidate), barycentrics (n, 3) on it and
    the distance (n,) (inf where there is no candidate).
    """
    P = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
    cand = np.ascontiguousarray(candidates, dtype=np.int64).reshape(len(P), -1)
    face, bary, d2 = np.full(len(P), -1, np.int64), np.zeros((len(P), 3)), np.empty(len(P))
    _closest_candidates(np.ascontiguousarray(vertices, dtype=np.float64),
                        np.ascontiguousarray(faces, dtype=np.int64), P, cand, face, bary, d2)
    return face, bary, np.sqrt(d2)


class NearestFaces:
    """Closest points on a fixed triangle mesh: the ``k`` faces with the nearest centroids
    (a KD-tree built once), then the exact closest point among them.

    Parameters
    ----------
    vertices : (nv, 3)
    faces : (m, 3)
    face_ids : optional (m',) subset of the faces to search (default: all)
    k : candidate faces per query; exact for points closer to the surface than the faces'
        size, which is how every caller uses it
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray,
                 face_ids: np.ndarray | None = None, k: int = 10):
        self.vertices = np.ascontiguousarray(vertices, dtype=np.float64)
        self.faces = np.ascontiguousarray(faces, dtype=np.int64)
        self.ids = np.arange(len(self.faces)) if face_ids is None else np.asarray(face_ids)
        self.k = int(k)
        self.tree = cKDTree(self.vertices[self.faces[self.ids]].mean(axis=1))

    def candidates(self, points: np.ndarray, k: int | None = None) -> np.ndarray:
        """(n, k) face ids with the nearest centroids, nearest first."""
        k = min(self.k if k is None else int(k), len(self.ids))
        _, j = self.tree.query(np.asarray(points, dtype=np.float64).reshape(-1, 3), k=k)
        return self.ids[np.asarray(j).reshape(-1, k)]

    def closest(self, points: np.ndarray, k: int | None = None):
        """-> face ids (n,), barycentrics (n, 3), closest points (n, 3), distances (n,)."""
        face, bary, dist = closest_on_faces(self.vertices, self.faces, points,
                                            self.candidates(points, k))
        pts = np.einsum("ni,nij->nj", bary, self.vertices[self.faces[face]])
        return face, bary, pts, dist


def closest_weights(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray,
                    vertex_of: np.ndarray | None = None,
                    k: int = 24) -> tuple[np.ndarray, np.ndarray]:
    """Each point as barycentric weights on its closest triangle of the mesh (vertices, faces).

    points (n, 3); vertices (nv, 3); faces (m, 3). Candidates: every face when n m <= 2e6,
    else the ``k`` faces with the nearest centroids plus every face around the 4 nearest
    vertices. ``vertex_of`` (nv,): the point that coincides with each vertex (a mesh made by
    selecting points); those points get exactly one-hot weights. Returns vertex indices
    (n, 3) and weights (n, 3), rows summing to 1: ``points ~ sum_k w[:, k] vertices[idx[:, k]]``.
    """
    P, Vc, Fc = (np.asarray(points, dtype=np.float64), np.asarray(vertices, dtype=np.float64),
                 np.asarray(faces, dtype=np.int64))
    nf, m = len(P), len(Fc)
    if nf * m <= 2_000_000:
        cand = np.broadcast_to(np.arange(m), (nf, m))
    else:
        _, c1 = cKDTree(Vc[Fc].mean(axis=1)).query(P, k=min(k, m))
        # plus every triangle around the 4 nearest vertices (padded vertex -> face table)
        vv, ft = Fc.ravel(), np.repeat(np.arange(m), 3)
        order = np.argsort(vv, kind="stable")
        cnt = np.bincount(vv, minlength=len(Vc))
        start = np.concatenate([[0], np.cumsum(cnt)[:-1]])
        table = np.zeros((len(Vc), max(int(cnt.max()), 1)), dtype=np.int64)
        table[:] = ft[order][np.minimum(start, len(order) - 1)][:, None]
        table[vv[order], np.arange(len(order)) - start[vv[order]]] = ft[order]
        _, nv = cKDTree(Vc).query(P, k=min(4, len(Vc)))
        cand = np.concatenate([c1.reshape(nf, -1), table[nv.reshape(nf, -1)].reshape(nf, -1)],
                              axis=1)
    face, w, _ = closest_on_faces(Vc, Fc, P, cand)
    idx = Fc[face]
    if vertex_of is not None:  # exact selection: D @ U = I in the hierarchy
        idx[vertex_of] = np.arange(len(vertex_of))[:, None]
        w[vertex_of] = [1.0, 0.0, 0.0]
    return idx, w
