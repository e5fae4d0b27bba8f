"""Small vectorised mesh operators shared by every stage: normals, areas, volumes, adjacency,
Laplacians (uniform, cotangent) and edge-path distances.

Shapes follow trimesh: ``vertices`` (n, 3) float, ``faces`` (m, 3) int, outward-oriented
(counter-clockwise seen from outside). Functions that say so also take batches ``(..., n, 3)``.
"""

from __future__ import annotations

import numba as nb
import numpy as np
import scipy.sparse as sp

from . import kernels  # noqa: F401  (selects numba's threading layer before first use)


def face_normals(vertices: np.ndarray, faces: np.ndarray, normalize: bool = True) -> np.ndarray:
    """(..., m, 3) face normals of (..., n, 3) vertices: unit, or (``normalize=False``) the
    cross product of two edges (twice the face area in length)."""
    v = np.asarray(vertices)
    a, b, c = v[..., faces[:, 0], :], v[..., faces[:, 1], :], v[..., faces[:, 2], :]
    n = np.cross(b - a, c - a)
    if normalize:
        n = n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-300)
    return n


@nb.njit(parallel=True, cache=True)
def _vertex_normals(V, F, angle, out):  # pragma: no cover - compiled
    """out[b, v] = normalised sum over the faces around v of the face's cross product
    (``angle`` False: area weights) or its unit normal times its angle at v, one body per
    thread (corner by corner, k = 0, 1, 2, each summed as a bincount)."""
    for b in nb.prange(V.shape[0]):
        fn = np.empty((F.shape[0], 3))
        for f in range(F.shape[0]):
            i, j, l = F[f, 0], F[f, 1], F[f, 2]
            e0, e1, e2 = V[b, j, 0] - V[b, i, 0], V[b, j, 1] - V[b, i, 1], V[b, j, 2] - V[b, i, 2]
            g0, g1, g2 = V[b, l, 0] - V[b, i, 0], V[b, l, 1] - V[b, i, 1], V[b, l, 2] - V[b, i, 2]
            n0, n1, n2 = e1 * g2 - e2 * g1, e2 * g0 - e0 * g2, e0 * g1 - e1 * g0
            s = 1.0 / max(np.sqrt(n0 * n0 + n1 * n1 + n2 * n2), 1e-300) if angle else 1.0
            fn[f, 0], fn[f, 1], fn[f, 2] = n0 * s, n1 * s, n2 * s
        acc = np.empty((V.shape[1], 3))
        for k in range(3):
            acc[:] = 0.0
            for f in range(F.shape[0]):
                p, w = F[f, k], 1.0
                if angle:
                    q, r = F[f, (k + 1) % 3], F[f, (k + 2) % 3]
                    a0, a1, a2 = (V[b, q, 0] - V[b, p, 0], V[b, q, 1] - V[b, p, 1],
                                  V[b, q, 2] - V[b, p, 2])
                    c0, c1, c2 = (V[b, r, 0] - V[b, p, 0], V[b, r, 1] - V[b, p, 1],
                                  V[b, r, 2] - V[b, p, 2])
                    nn = np.sqrt(a0 * a0 + a1 * a1 + a2 * a2) * np.sqrt(c0 * c0 + c1 * c1 + c2 * c2)
                    w = np.arccos(min(max((a0 * c0 + a1 * c1 + a2 * c2) / max(nn, 1e-300), -1.0),
                                      1.0))
                acc[p, 0] += fn[f, 0] * w
                acc[p, 1] += fn[f, 1] * w
                acc[p, 2] += fn[f, 2] * w
            out[b] += acc
        for v in range(V.shape[1]):
            s = 1.0 / max(np.sqrt(out[b, v, 0] ** 2 + out[b, v, 1] ** 2 + out[b, v, 2] ** 2), 1e-300)
            out[b, v, 0] *= s
            out[b, v, 1] *= s
            out[b, v, 2] *= s


def vertex_normals(vertices: np.ndarray, faces: np.ndarray, weighting: str = "angle") -> np.ndarray:
    """(..., n, 3) unit vertex normals of (..., n, 3) vertices (float64).

    ``weighting``: ``"angle"`` (each face's unit normal times its corner angle, as pmp's
    default) or ``"area"`` (each face's normal times its area); compiled, batched in parallel.
    """
    v = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    if weighting not in ("angle", "area"):
        raise ValueError(f"unknown weighting {weighting!r} (use 'angle' or 'area')")
    flat = np.ascontiguousarray(v.reshape(-1, *v.shape[-2:]))
    out = np.zeros_like(flat)
    _vertex_normals(flat, faces, weighting == "angle", out)
    return out.reshape(v.shape)


def vertex_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(n,) barycentric vertex areas: a third of the area of every face around a vertex (m^2)."""
    fa = 0.5 * np.linalg.norm(face_normals(vertices, faces, normalize=False), axis=1)
    return np.bincount(faces.ravel(), np.repeat(fa / 3, 3), minlength=len(vertices))


def enclosed_volume(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(...,) volume enclosed by closed, outward-oriented (..., n, 3) meshes (divergence
    theorem: the sum of the signed tetrahedra a . (b x c) / 6; m^3 for metres)."""
    v = np.asarray(vertices, dtype=np.float64)
    a, b, c = v[..., faces[:, 0], :], v[..., faces[:, 1], :], v[..., faces[:, 2], :]
    return np.einsum("...ij,...ij->...", a, np.cross(b, c)) / 6.0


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


def cotan_laplacian(vertices: np.ndarray, faces: np.ndarray) -> sp.csr_matrix:
    """(n, n) symmetric cotangent Laplacian of (n, 3) vertices: off-diagonal weights
    (cot a + cot b) / 2 of the angles opposite each edge, clamped at 0 (so that systems built
    on it stay definite), diagonal minus the row sums (rows sum to 0). Not divided by areas:
    ``L = M^-1 Lc`` with :func:`vertex_areas` as M."""
    v = np.asarray(vertices, dtype=np.float64)
    n = len(v)
    rows, cols, vals = [], [], []
    for k in range(3):
        i, j, o = faces[:, (k + 1) % 3], faces[:, (k + 2) % 3], faces[:, k]
        a, b = v[i] - v[o], v[j] - v[o]
        cot = np.einsum("ij,ij->i", a, b) / np.maximum(np.linalg.norm(np.cross(a, b), axis=1),
                                                       1e-300)
        rows += [i, j]
        cols += [j, i]
        vals += [0.5 * cot, 0.5 * cot]
    w = sp.coo_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                      shape=(n, n)).tocsr()
    w.data = np.maximum(w.data, 0.0)
    w.eliminate_zeros()
    return (w - sp.diags(np.asarray(w.sum(axis=1)).ravel())).tocsr()


def geodesic_distance_to(vertices: np.ndarray, faces: np.ndarray, sources: np.ndarray,
                         limit: float = np.inf) -> np.ndarray:
    """(n,) shortest edge-path distance from every vertex to the set ``sources`` (metres)."""
    from scipy.sparse.csgraph import dijkstra

    e = edges(faces)
    w = np.linalg.norm(vertices[e[:, 0]] - vertices[e[:, 1]], axis=1)
    n = len(vertices)
    g = sp.coo_matrix((w, (e[:, 0], e[:, 1])), shape=(n, n)).tocsr()
    return dijkstra(g, directed=False, indices=np.asarray(sources), min_only=True, limit=limit)
