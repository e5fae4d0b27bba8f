"""Small vectorised mesh operators shared by every stage (normals, adjacency, Laplacians).

Shapes follow trimesh: ``vertices`` (n, 3) float, ``faces`` (m, 3) int. Batched variants take
``(B, n, 3)``.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp


def face_normals(vertices: np.ndarray, faces: np.ndarray, normalize: bool = True) -> np.ndarray:
    """(..., m, 3) face normals (unit, or area-weighted x2 if ``normalize`` is False)."""
    v = np.asarray(vertices)
    a, b, c = v[..., faces[:, 0], :], v[..., faces[:, 1], :], v[..., faces[:, 2], :]
    n = np.cross(b - a, c - a)
    if normalize:
        n = n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-300)
    return n


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(n, 3) angle-weighted unit vertex normals (as pmp's default)."""
    v = np.asarray(vertices, dtype=np.float64)
    fn = face_normals(v, faces)
    out = np.zeros_like(v)
    for k in range(3):
        p = v[faces[:, k]]
        e1 = v[faces[:, (k + 1) % 3]] - p
        e2 = v[faces[:, (k + 2) % 3]] - p
        cos = np.einsum("ij,ij->i", e1, e2) / np.maximum(
            np.linalg.norm(e1, axis=1) * np.linalg.norm(e2, axis=1), 1e-300)
        ang = np.arccos(np.clip(cos, -1.0, 1.0))
        np.add.at(out, faces[:, k], fn * ang[:, None])
    return out / np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-300)


def adjacency(faces: np.ndarray, n: int) -> sp.csr_matrix:
    """(n, n) symmetric 0/1 vertex adjacency of a triangle mesh."""
    i = faces[:, [0, 1, 2, 1, 2, 0]].ravel()
    j = faces[:, [1, 2, 0, 0, 1, 2]].ravel()
    a = sp.coo_matrix((np.ones(i.size), (i, j)), shape=(n, n)).tocsr()
    a.data[:] = 1.0
    return a


def edges(faces: np.ndarray) -> np.ndarray:
    """(k, 2) unique undirected edges, lower index first."""
    e = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    return np.unique(e, axis=0)


def uniform_laplacian(faces: np.ndarray, n: int) -> sp.csr_matrix:
    """(n, n) graph Laplacian L = mean of neighbours - identity (rows sum to 0)."""
    a = adjacency(faces, n)
    deg = np.asarray(a.sum(axis=1)).ravel()
    return (sp.diags(1.0 / np.maximum(deg, 1)) @ a - sp.identity(n)).tocsr()


def geodesic_distance_to(vertices: np.ndarray, faces: np.ndarray, sources: np.ndarray,
                         limit: float = np.inf) -> np.ndarray:
    """(n,) shortest edge-path distance from every vertex to the set ``sources`` (metres)."""
    from scipy.sparse.csgraph import dijkstra

    e = edges(faces)
    w = np.linalg.norm(vertices[e[:, 0]] - vertices[e[:, 1]], axis=1)
    n = len(vertices)
    g = sp.coo_matrix((w, (e[:, 0], e[:, 1])), shape=(n, n)).tocsr()
    return dijkstra(g, directed=False, indices=np.asarray(sources), min_only=True, limit=limit)
