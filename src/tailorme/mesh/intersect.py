"""Triangle-mesh intersection kernels (compiled): the exact triangle-triangle test, a uniform
grid over triangle bounding boxes, and the winding number of a closed mesh.

* :func:`triangles_intersect`: closed triangles in double precision from orientation
  predicates (touching counts; only signs are used, so exact zeros mean contact).
* :class:`TriangleGrid`: a uniform grid over the bounding boxes of one mesh's faces (cell =
  mean box extent, ~1-8 cells per triangle); :meth:`TriangleGrid.pairs` lists the faces of a
  second mesh that meet them, each pair tested once; a planar grid (xy columns) evaluates the
  winding number by signed +z ray crossings with exact tie-breaking.
* :func:`mesh_intersections`, :func:`winding_number`: one-call forms.

The skin/wrap checks and the resolver of paper section 5.2 are built on these in
:mod:`tailorme.core.collision`.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from . import kernels  # noqa: F401  (selects numba's threading layer before first use)

# ---------------------------------------------------------------------------------------------
# predicates (numba). _orient(a, b, c, d) > 0 when d lies below the CCW triangle abc, i.e. on
# the side opposite its right-hand normal. Only signs are used, so exact zeros mean contact.


@nb.njit(cache=True, inline="always")
def _orient(a, b, c, d):
    ax, ay, az = a[0] - d[0], a[1] - d[1], a[2] - d[2]
    bx, by, bz = b[0] - d[0], b[1] - d[1], b[2] - d[2]
    cx, cy, cz = c[0] - d[0], c[1] - d[1], c[2] - d[2]
    return ax * (by * cz - bz * cy) + ay * (bz * cx - bx * cz) + az * (bx * cy - by * cx)


@nb.njit(cache=True)
def _coplanar(p0, p1, p2, q0, q1, q2):
    """Closed coplanar triangles P, Q (a segment if p2 = p1) overlap? Separating axes: the six
    edge normals, projected where Q is largest (a degenerate edge never separates)."""
    n = np.abs(np.cross(q1 - q0, q2 - q0))
    k = 0 if n[0] >= n[1] and n[0] >= n[2] else (1 if n[1] >= n[2] else 2)
    i, j = (k + 1) % 3, (k + 2) % 3
    P, Q = (p0, p1, p2), (q0, q1, q2)
    for T in (P, Q):
        for e in range(3):
            a, b = T[e], T[(e + 1) % 3]
            nx, ny = a[j] - b[j], b[i] - a[i]
            lp, hp, lq, hq = np.inf, -np.inf, np.inf, -np.inf
            for m in range(3):
                sp_, sq = P[m][i] * nx + P[m][j] * ny, Q[m][i] * nx + Q[m][j] * ny
                lp, hp, lq, hq = min(lp, sp_), max(hp, sp_), min(lq, sq), max(hq, sq)
            if hp < lq or hq < lp:
                return False
    return True


@nb.njit(cache=True)
def _seg_tri(p, q, a, b, c):
    """Closed segment pq against closed triangle abc."""
    sp_, sq = _orient(a, b, c, p), _orient(a, b, c, q)
    if (sp_ > 0 and sq > 0) or (sp_ < 0 and sq < 0):
        return False
    if sp_ == 0 and sq == 0:  # the segment lies in the triangle's plane
        return _coplanar(p, q, q, a, b, c)
    # the line pq meets the plane inside the segment; Pluecker signs: inside the triangle?
    o1, o2, o3 = _orient(p, q, a, b), _orient(p, q, b, c), _orient(p, q, c, a)
    return (o1 >= 0 and o2 >= 0 and o3 >= 0) or (o1 <= 0 and o2 <= 0 and o3 <= 0)


@nb.njit(cache=True)
def _tri_tri(p0, p1, p2, q0, q1, q2):
    """Do the closed triangles P and Q share a point (touching counts)? Non-coplanar, the
    intersection's endpoints lie on edges: they meet iff an edge of one meets the other."""
    d0, d1, d2 = _orient(q0, q1, q2, p0), _orient(q0, q1, q2, p1), _orient(q0, q1, q2, p2)
    if (d0 > 0 and d1 > 0 and d2 > 0) or (d0 < 0 and d1 < 0 and d2 < 0):
        return False
    e0, e1, e2 = _orient(p0, p1, p2, q0), _orient(p0, p1, p2, q1), _orient(p0, p1, p2, q2)
    if (e0 > 0 and e1 > 0 and e2 > 0) or (e0 < 0 and e1 < 0 and e2 < 0):
        return False
    if d0 == 0 and d1 == 0 and d2 == 0:
        return _coplanar(p0, p1, p2, q0, q1, q2)
    return (_seg_tri(p0, p1, q0, q1, q2) or _seg_tri(p1, p2, q0, q1, q2)
            or _seg_tri(p2, p0, q0, q1, q2) or _seg_tri(q0, q1, p0, p1, p2)
            or _seg_tri(q1, q2, p0, p1, p2) or _seg_tri(q2, q0, p0, p1, p2))


@nb.njit(cache=True)
def _tri_tri_batch(P, Q):
    out = np.zeros(P.shape[0], np.bool_)
    for r in range(P.shape[0]):
        out[r] = _tri_tri(P[r, 0], P[r, 1], P[r, 2], Q[r, 0], Q[r, 1], Q[r, 2])
    return out


def triangles_intersect(P: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """(m,) bool: does closed triangle ``P[r]`` (m, 3, 3) meet ``Q[r]`` (m, 3, 3)?"""
    P = np.ascontiguousarray(P, dtype=np.float64).reshape(-1, 3, 3)
    Q = np.ascontiguousarray(Q, dtype=np.float64).reshape(-1, 3, 3)
    return _tri_tri_batch(P, Q)


# ---------------------------------------------------------------------------------------------
# uniform grid over triangle bounding boxes (cell = mean box extent: ~1-8 cells per triangle)


@nb.njit(cache=True)
def _grid_build(c0, c1, dims):
    """CSR cell -> faces lists; face t covers the cells c0[t] .. c1[t] (inclusive, (n, 3))."""
    cnt = np.zeros(dims[0] * dims[1] * dims[2] + 1, np.int64)
    start, items, fill = cnt, cnt, cnt
    for pass_ in range(2):
        if pass_ == 1:
            start = np.cumsum(cnt)
            items, fill = np.empty(start[-1], np.int64), start[:-1].copy()
        for t in range(c0.shape[0]):
            for x in range(c0[t, 0], c1[t, 0] + 1):
                for y in range(c0[t, 1], c1[t, 1] + 1):
                    for z in range(c0[t, 2], c1[t, 2] + 1):
                        c = (x * dims[1] + y) * dims[2] + z
                        if pass_ == 0:
                            cnt[c + 1] += 1
                        else:
                            items[fill[c]] = t
                            fill[c] += 1
    return start, items


@nb.njit(parallel=True, cache=True)
def _grid_pairs(V, F, lo, hi, c0, QV, QF, rows, qc0, qc1, dims, start, items, K):
    """For each query face QF[rows[r]]: indexed faces it meets (first K) and how many."""
    counts = np.zeros(rows.shape[0], np.int64)
    out = np.full((rows.shape[0], K), -1, np.int64)
    for r in nb.prange(rows.shape[0]):
        t = rows[r]
        a, b, c = QV[QF[t, 0]], QV[QF[t, 1]], QV[QF[t, 2]]
        tlo, thi = np.minimum(np.minimum(a, b), c), np.maximum(np.maximum(a, b), c)
        for x in range(qc0[r, 0], qc1[r, 0] + 1):
            for y in range(qc0[r, 1], qc1[r, 1] + 1):
                for z in range(qc0[r, 2], qc1[r, 2] + 1):
                    cc = (x * dims[1] + y) * dims[2] + z
                    for m in range(start[cc], start[cc + 1]):
                        s = items[m]
                        # boxes overlap, and each pair is tested once: in the lowest shared cell
                        if (lo[s, 0] > thi[0] or lo[s, 1] > thi[1] or lo[s, 2] > thi[2]
                                or hi[s, 0] < tlo[0] or hi[s, 1] < tlo[1] or hi[s, 2] < tlo[2]
                                or x != max(qc0[r, 0], c0[s, 0]) or y != max(qc0[r, 1], c0[s, 1])
                                or z != max(qc0[r, 2], c0[s, 2])):
                            continue
                        if _tri_tri(a, b, c, V[F[s, 0]], V[F[s, 1]], V[F[s, 2]]):
                            if counts[r] < K:
                                out[r, counts[r]] = s
                            counts[r] += 1
    return counts, out


@nb.njit(parallel=True, cache=True)
def _winding(V, F, P, c, start, items):
    """Winding number of the closed mesh (V, F) at P: signed crossings of the ray +z.

    c (n,) is each point's xy column (-1: outside the grid). Ties (the ray through an edge or
    vertex) are broken by a symbolic shift of the point by (eps, eps^2); each edge function is
    evaluated in the edge's canonical (low index first) direction, so the two faces sharing an
    edge see bit-identical values and a crossing counts once (or cancels, at silhouettes).
    """
    out = np.zeros(P.shape[0])
    for r in nb.prange(P.shape[0]):
        px, py, pz = P[r, 0], P[r, 1], P[r, 2]
        e = np.empty(3)
        for m in range(start[c[r]], start[c[r] + 1]) if c[r] >= 0 else range(0):
            f, s = items[m], 0
            for k in range(3):
                a, b = F[f, k], F[f, (k + 1) % 3]
                u, v = (a, b) if a < b else (b, a)
                dx, dy = V[v, 0] - V[u, 0], V[v, 1] - V[u, 1]
                E = dx * (py - V[u, 1]) - dy * (px - V[u, 0])
                sg = (1 if E > 0 else -1) if E != 0 else ((1 if dy < 0 else -1) if dy != 0
                                                          else (1 if dx > 0 else -1))
                e[k], sg = (E, sg) if u == a else (-E, -sg)
                if k > 0 and sg != s:
                    s = 0
                    break
                s = sg
            tot = e[0] + e[1] + e[2]
            if s == 0 or tot == 0:
                continue
            # edge k's function is the barycentric weight of the opposite corner (k + 2) % 3
            z = (e[0] * V[F[f, 2], 2] + e[1] * V[F[f, 0], 2] + e[2] * V[F[f, 1], 2]) / tot
            if z > pz:
                out[r] += s
    return out


def face_bounds(V: np.ndarray, F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi), each (m, 3): the bounding box of every face (elementwise over the three
    corners: 5x faster than reducing a (m, 3, 3) gather over its corner axis)."""
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    return np.minimum(np.minimum(a, b), c), np.maximum(np.maximum(a, b), c)


class TriangleGrid:
    """Uniform grid over the bounding boxes of the faces of one mesh, built once.

    Parameters
    ----------
    V : (n, 3) vertices of the indexed mesh
    F : (m, 3) its faces
    planar : one cell in z (xy columns), for :meth:`winding`
    cell : cell edge as a multiple of the mean bounding-box extent of a face
    """

    def __init__(self, V: np.ndarray, F: np.ndarray, planar: bool = False, cell: float = 1.0):
        self.V, self.F = np.ascontiguousarray(V, dtype=np.float64), np.asarray(F, np.int64)
        self.lo, self.hi = face_bounds(self.V, self.F)
        self.o, top = self.lo.min(axis=0), self.hi.max(axis=0)
        h = max(float((self.hi - self.lo).max(axis=1).mean()) * cell, 1e-12)
        while np.prod(np.ceil((top - self.o) / h)[: 2 if planar else 3]) > 4e6:
            h *= 1.5  # cap the cell count for meshes with a few huge faces
        self.h = np.array([h, h, 1e300 if planar else h])  # planar: one cell in z
        self.dims = np.maximum(np.ceil((top - self.o) / self.h).astype(np.int64), 1)
        self.c0 = self.cells(self.lo)
        self.start, self.items = _grid_build(self.c0, self.cells(self.hi), self.dims)

    def cells(self, p: np.ndarray) -> np.ndarray:
        """(k, 3) integer cell of each point (k, 3), clipped to the grid."""
        return np.clip(np.floor((p - self.o) / self.h), 0, self.dims - 1).astype(np.int64)

    def pairs(self, QV: np.ndarray, QF: np.ndarray, rows=None) -> np.ndarray:
        """(k, 2) int64 [query face, indexed face] of meeting triangles.

        QV (nq, 3), QF (mq, 3): the query mesh; ``rows`` (r,) the query faces to test
        (default: all). Each pair is reported once.
        """
        QV, QF = np.ascontiguousarray(QV, dtype=np.float64), np.asarray(QF, np.int64)
        rows = np.arange(len(QF)) if rows is None else np.asarray(rows, np.int64)
        lo, hi = face_bounds(QV, QF[rows])
        args = (self.V, self.F, self.lo, self.hi, self.c0, QV, QF)
        grid = (self.dims, self.start, self.items)
        qc = (self.cells(lo), self.cells(hi))
        counts, hits = _grid_pairs(*args, rows, *qc, *grid, 16)
        over = np.flatnonzero(counts > 16)  # rare: a face crossing many others; redo those
        if len(over):
            wide = np.full((len(rows), int(counts.max())), -1, np.int64)
            wide[:, :16] = hits
            wide[over] = _grid_pairs(*args, rows[over], qc[0][over], qc[1][over], *grid,
                                     int(counts.max()))[1]
            hits = wide
        q, k = np.nonzero(hits >= 0)
        return np.stack([rows[q], hits[q, k]], axis=1).astype(np.int64)

    def update_pairs(self, old: np.ndarray, QV: np.ndarray, QF: np.ndarray,
                     moved: np.ndarray) -> np.ndarray:
        """:meth:`pairs` of (QV, QF) given the ``old`` pairs (k, 2) and that only the query
        vertices ``moved`` ((nq,) bool) changed since: only their faces are tested again."""
        dirty = moved[QF].any(axis=1)
        return np.concatenate([old[~dirty[old[:, 0]]], self.pairs(QV, QF, np.flatnonzero(dirty))])

    def winding(self, P: np.ndarray) -> np.ndarray:
        """(k,) winding number of the indexed closed mesh at points P (k, 3) (planar grid)."""
        P = np.ascontiguousarray(P, dtype=np.float64)
        ij = np.floor((P[:, :2] - self.o[:2]) / self.h[:2]).astype(np.int64)
        ok = (ij >= 0).all(axis=1) & (ij < self.dims[:2]).all(axis=1)
        c = np.where(ok, ij[:, 0] * self.dims[1] + ij[:, 1], -1)
        return _winding(self.V, self.F, P, c, self.start, self.items)


def mesh_intersections(V1, F1, V2, F2) -> np.ndarray:
    """(k, 2) int64 pairs [face of mesh 1, face of mesh 2] of meeting triangles, sorted.

    V1 (n1, 3), F1 (m1, 3), V2 (n2, 3), F2 (m2, 3).
    Grid over mesh 1's face boxes, queried with mesh 2's faces; O(F) for meshes with bounded
    triangle sizes. Faces of one mesh are never tested against each other.
    """
    p = TriangleGrid(V1, F1).pairs(V2, F2)[:, ::-1]
    return p[np.lexsort((p[:, 1], p[:, 0]))]


def winding_number(V, F, P) -> np.ndarray:
    """(n,) winding number of the closed, outward-oriented mesh (V, F) at points P (n, 3)."""
    return TriangleGrid(V, F, planar=True, cell=0.5).winding(P)
