"""Skin / skeleton-wrap intersections: detection and resolution (paper section 5.2, Eq. 7-10).

Detection tests the cut wrap's triangles (13391 vertices, 26552 faces; E has no wrap) against
every skin triangle (47500) with a uniform grid over triangle bounding boxes and an exact-ish
double-precision triangle-triangle test built from orientation predicates (closed triangles:
touching counts). A second, independent check (:func:`wrap_outside_skin`) evaluates the winding
number of the closed skin at the wrap vertices by signed ray crossings.

Resolution (:class:`CollisionResolver`) keeps one layer fixed and moves the other by a
projective-dynamics local/global solve of paper Eq. 7,

    E(B) = E_reg(B, B_bar) + E_close(B, B_bar) + w_coll E_coll(B, S),

with a sparse Cholesky factorisation per outer iteration (the matrix changes only when the
collision set or the weights do). ``mode="viewer"`` reproduces the authors' viewer instead
(reference-viewer.md 5.4). All positions are metres.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numba as nb
import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from ..errors import InvalidInputError
from ..mesh.geometry import adjacency, face_normals, vertex_normals
from .layers import Layers, check_points
from ..mesh.solvers import SPDSolver
from ..population.stitch import cotan_laplacian
from .template import N_SKIN, N_WRAP, Template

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


@nb.njit(cache=True, inline="always")
def _dot(u, v):
    return u[0] * v[0] + u[1] * v[1] + u[2] * v[2]


@nb.njit(cache=True)
def _seg_d2(p, a, b):
    ab, ap = b - a, p - a
    r = ap - min(max(_dot(ap, ab) / max(_dot(ab, ab), 1e-300), 0.0), 1.0) * ab
    return _dot(r, r)


@nb.njit(cache=True)
def _pt_tri(p, a, b, c):
    """Distance from p to triangle abc: to its plane if p projects inside, else to an edge."""
    n = np.cross(b - a, c - a)
    s, nn = _dot(p - a, n), _dot(n, n)
    q = p - s / max(nn, 1e-300) * n
    if nn > 0 and (_dot(np.cross(b - a, q - a), n) >= 0 and _dot(np.cross(c - b, q - b), n) >= 0
                   and _dot(np.cross(a - c, q - c), n) >= 0):
        return abs(s) / np.sqrt(nn)
    return np.sqrt(min(_seg_d2(p, a, b), _seg_d2(p, b, c), _seg_d2(p, c, a)))


@nb.njit(parallel=True, cache=True)
def _nearest(V, F, P, cand):
    """Among candidate faces cand (n, k) (-1 = none), the closest to P (n, 3), and distance."""
    best = np.full(P.shape[0], -1, np.int64)
    dist = np.full(P.shape[0], np.inf)
    for r in nb.prange(P.shape[0]):
        for k in range(cand.shape[1]):
            f = cand[r, k]
            if f >= 0:
                d = _pt_tri(P[r], V[F[f, 0]], V[F[f, 1]], V[F[f, 2]])
                if d < dist[r]:
                    best[r], dist[r] = f, d
    return best, dist


class _Grid:
    """Uniform grid over the bounding boxes of the faces of one mesh (``planar``: xy columns)."""

    def __init__(self, V: np.ndarray, F: np.ndarray, planar: bool = False, cell: float = 1.0):
        self.V, self.F = np.ascontiguousarray(V, dtype=np.float64), np.asarray(F, np.int64)
        tri = self.V[self.F]
        self.lo, self.hi = tri.min(axis=1), tri.max(axis=1)
        self.o, top = self.lo.min(axis=0), self.hi.max(axis=0)
        h = max(float((self.hi - self.lo).max(axis=1).mean()) * cell, 1e-12)
        while np.prod(np.ceil((top - self.o) / h)[: 2 if planar else 3]) > 4e6:
            h *= 1.5  # cap the cell count for meshes with a few huge faces
        self.h = np.array([h, h, 1e300 if planar else h])  # planar: one cell in z
        self.dims = np.maximum(np.ceil((top - self.o) / self.h).astype(np.int64), 1)
        self.c0 = self.cells(self.lo)
        self.start, self.items = _grid_build(self.c0, self.cells(self.hi), self.dims)

    def cells(self, p):
        return np.clip(np.floor((p - self.o) / self.h), 0, self.dims - 1).astype(np.int64)

    def pairs(self, QV: np.ndarray, QF: np.ndarray, rows=None) -> np.ndarray:
        """(k, 2) [query face, indexed face] of meeting triangles (query faces ``rows``)."""
        QV, QF = np.ascontiguousarray(QV, dtype=np.float64), np.asarray(QF, np.int64)
        rows = np.arange(len(QF)) if rows is None else np.asarray(rows, np.int64)
        tri = QV[QF[rows]]
        args = (self.V, self.F, self.lo, self.hi, self.c0, QV, QF)
        grid = (self.dims, self.start, self.items)
        qc = (self.cells(tri.min(axis=1)), self.cells(tri.max(axis=1)))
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

    def update_pairs(self, old, QV, QF, moved):
        """pairs(QV, QF) after only the query vertices ``moved`` (bool) changed."""
        dirty = moved[QF].any(axis=1)
        return np.concatenate([old[~dirty[old[:, 0]]], self.pairs(QV, QF, np.flatnonzero(dirty))])

    def winding(self, P: np.ndarray) -> np.ndarray:
        P = np.ascontiguousarray(P, dtype=np.float64)
        ij = np.floor((P[:, :2] - self.o[:2]) / self.h[:2]).astype(np.int64)
        ok = (ij >= 0).all(axis=1) & (ij < self.dims[:2]).all(axis=1)
        c = np.where(ok, ij[:, 0] * self.dims[1] + ij[:, 1], -1)
        return _winding(self.V, self.F, P, c, self.start, self.items)


# ---------------------------------------------------------------------------------------------
# public detection API


def mesh_intersections(V1, F1, V2, F2) -> np.ndarray:
    """(k, 2) int64 pairs [face of mesh 1, face of mesh 2] of meeting triangles, sorted.

    Grid over mesh 1's face boxes, queried with mesh 2's faces; O(F) for meshes with bounded
    triangle sizes. Faces of one mesh are never tested against each other.
    """
    p = _Grid(V1, F1).pairs(V2, F2)[:, ::-1]
    return p[np.lexsort((p[:, 1], p[:, 0]))]


def winding_number(V, F, P) -> np.ndarray:
    """(n,) winding number of the closed, outward-oriented mesh (V, F) at points P (n, 3)."""
    return _Grid(V, F, planar=True, cell=0.5).winding(P)


def _inputs(skin, wrap, template: Template):
    """Validated (skin, wrap, wrap faces, is the wrap full?)."""
    skin, wrap = check_points("skin", skin, N_SKIN), np.asarray(wrap, dtype=np.float64)
    if wrap.shape not in ((N_WRAP, 3), (N_SKIN, 3)):
        raise InvalidInputError(f"wrap must have shape ({N_WRAP}, 3) (cut) or ({N_SKIN}, 3) "
                                f"(full), got {wrap.shape}")
    full = len(wrap) == N_SKIN
    wrap = np.ascontiguousarray(check_points("skeleton wrap", wrap, len(wrap)))
    return skin, wrap, template.skin_faces if full else template.wrap_faces, full


def find_intersections(skin, wrap, template: Template) -> np.ndarray:
    """(k, 2) int64 pairs [skin face, wrap face] of intersecting (or touching) triangles.

    ``wrap`` is the cut wrap (13391, 3), faces ``template.wrap_faces`` (E has no wrap, so only
    the cut wrap's triangles are tested, against all 47500 skin triangles), or a full wrap
    (23752, 3), faces ``template.skin_faces`` (e.g. ``Layers.full_wrap(shrink=True)``). For a
    full wrap, pairs sharing a vertex index at which both layers coincide are skipped: E with
    zero shrink is the skin itself there, contact by construction. A prism's own skin and wrap
    faces are tested like any other pair.
    """
    skin, wrap, faces, full = _inputs(skin, wrap, template)
    pairs = mesh_intersections(skin, template.skin_faces, wrap, faces)
    if full and len(pairs):
        same = np.all(skin == wrap, axis=1)
        fs, fw = template.skin_faces[pairs[:, 0]], faces[pairs[:, 1]]
        shared = (fs[:, :, None] == fw[:, None, :]) & same[fs][:, :, None]
        pairs = pairs[~shared.any(axis=(1, 2))]
    return pairs


def count_intersections(skin, wrap, template: Template) -> int:
    """Number of intersecting (skin face, wrap face) pairs, see :func:`find_intersections`."""
    return len(find_intersections(skin, wrap, template))


def wrap_outside_skin(skin, wrap, template: Template) -> np.ndarray:
    """(k,) indices of wrap vertices (cut or full numbering) outside the closed skin.

    Independent of :func:`find_intersections`: the skin's winding number at each wrap vertex
    (signed +z ray crossings, exact tie-breaking) is ~1 inside and ~0 outside.
    """
    skin, wrap, _, _ = _inputs(skin, wrap, template)
    return np.flatnonzero(winding_number(skin, template.skin_faces, wrap) < 0.5)


def wrap_clearance(skin, wrap, template: Template) -> np.ndarray:
    """(n,) signed distance (metres) of each wrap vertex to the skin, negative inside."""
    skin, wrap, _, _ = _inputs(skin, wrap, template)
    dist = _nearest_faces(skin, template.skin_faces, wrap)[1]
    return np.where(winding_number(skin, template.skin_faces, wrap) > 0.5, -dist, dist)


def _nearest_faces(V, F, P, tree=None, k=12):
    """Closest face of (V, F) to each point, among the k faces with the nearest centroids."""
    tree = tree if tree is not None else cKDTree(V[F].mean(axis=1))
    _, cand = tree.query(P, k=k)
    return _nearest(V, F, np.ascontiguousarray(P), cand.astype(np.int64))


# ---------------------------------------------------------------------------------------------
# resolution


@dataclass(frozen=True)
class CollisionReport:
    """Summary of one resolve. ``outside``: vertices flagged by the winding-number check."""

    iterations: int
    initial_intersections: int
    final_intersections: int
    initial_outside: int
    final_outside: int
    vertices_moved: int  # displaced by more than 0.01 mm
    max_displacement_mm: float
    seconds: float
    converged: bool


def _grow(adj: sp.csr_matrix, mask: np.ndarray, rings: int) -> np.ndarray:
    """``mask`` grown by ``rings`` rings of the vertex adjacency."""
    for _ in range(rings):
        mask = mask | ((adj @ mask.astype(np.float64)) > 0)
    return mask


class CollisionResolver:
    """Resolve skin / skeleton-wrap intersections (paper section 5.2, Eq. 7-10).

    Built once per template; :meth:`resolve_wrap` moves the cut wrap beneath the fixed skin,
    :meth:`resolve_skin` the skin above the fixed wrap. Each outer iteration detects, grows C
    by ``rings``, gives each vertex of C a plane of the fixed layer, factorises once, runs
    ``inner`` local/global iterations and sets the rest Laplacian to the solution.

    Parameters
    ----------
    margin : clearance the projection pi_S targets, metres (paper: 2.5 mm)
    w_coll : collision weight (paper: 50)
    max_outer, inner : outer and local/global iterations (viewer: 30 and 5)
    mode : ``"paper"``: per-vertex w_i (+1 per iteration still colliding), E_close towards the
        decoded layer, the plane of the crossed (else the nearest) triangle of the fixed layer,
        a cumulative C (a vertex leaving C would be pulled back out by E_close).
        ``"viewer"``: one global ramp 50 (iter + 1), closeness to the start of the iteration,
        the plane through the fixed layer's corresponding vertex with the wrap's vertex normal
        (the viewer's face normal, approximated), grown vertices held in place, bending
        magnitude in [0.9, 1.1], C rebuilt every iteration.
    normalize : the literal 1/|V minus C| and 1/|C| of Eq. 9-10. Off by default: with it a
        rigid shift of the layer costs E_close only its mean square, so the whole layer drifts
        (a 2.4 mm push moved vertices 40 cm away by 2.3 mm, active_rings=None); the viewer
        does not normalise either.
    w_lock : closeness factor of the locked vertices (``template.locked`` outside E, the 49
        armpit-band vertices; viewer: 100). E of the skin is held exactly.
    rings : ring growth of C (paper: 2)
    check_outside : vertices flagged by the winding-number check collide too (the triangle
        test misses a patch that is entirely through)
    settle : iterate while a vertex of C is ``settle`` metres short of the margin (``True``:
        0.5 mm in paper mode, off in viewer mode); "no crossing" alone stops ~0.3 mm inside.
    active_rings : unknowns are C grown by this many rings (~1 cm each; the response decays
        within ~10 cm), the rest stays put; ``None`` solves for the whole layer.
    """

    def __init__(self, template: Template, margin: float = 0.0025, w_coll: float = 50.0,
                 max_outer: int = 30, inner: int = 5, mode: str = "paper",
                 normalize: bool = False, w_lock: float = 100.0, rings: int = 2,
                 check_outside: bool = True, settle: float | bool = True,
                 active_rings: int | None = 15):
        if mode not in ("paper", "viewer"):
            raise ValueError(f"unknown mode {mode!r} (use 'paper' or 'viewer')")
        self.template, self.margin, self.w_coll = template, float(margin), float(w_coll)
        self.max_outer, self.inner, self.mode = int(max_outer), int(inner), mode
        self.normalize, self.w_lock, self.rings = bool(normalize), float(w_lock), int(rings)
        self.check_outside, self.active_rings = bool(check_outside), active_rings
        self.settle = ((None if mode == "viewer" else 0.0005) if settle is True
                       else None if settle is False else float(settle))
        t = template
        soft = t.full_to_cut[t.locked]
        self._wrap_side = dict(faces=t.wrap_faces, hard=np.zeros(N_WRAP, bool),
                               soft=soft[soft >= 0], corr=t.cut_to_full,
                               adj=adjacency(t.wrap_faces, N_WRAP))
        self._skin_side = dict(faces=t.skin_faces, hard=t.excluded_mask.copy(),
                               soft=np.setdiff1d(t.locked, t.excluded), corr=t.full_to_cut,
                               adj=adjacency(t.skin_faces, N_SKIN))

    def resolve_wrap(self, skin, wrap) -> tuple[np.ndarray, CollisionReport]:
        """Move the cut wrap (13391, 3) to >= margin beneath the fixed skin (23752, 3).

        Returns the new cut wrap (13391, 3) and a :class:`CollisionReport`; the skin is not
        touched. Outside check: the skin's winding number at the wrap vertices.
        """
        lay, t = Layers(wrap, skin), self.template
        check = _Grid(lay.skin, t.skin_faces, planar=True, cell=0.5)
        return self._resolve(self._wrap_side, lay.wrap, lay.skin, t.skin_faces, +1.0,
                             lambda x: check.winding(x) < 0.5)

    def resolve_skin(self, skin, wrap) -> tuple[np.ndarray, CollisionReport]:
        """Move the skin (23752, 3) to >= margin above the fixed cut wrap (13391, 3).

        E of the skin is held exactly (it has no wrap). Outside check: skin vertices inside the
        closed full wrap (E filled from this skin and shrunk, ``Layers.full_wrap``). Returns
        the new skin (23752, 3) and a :class:`CollisionReport`; the wrap is not touched.
        """
        lay, t = Layers(wrap, skin), self.template
        check = _Grid(lay.full_wrap(t, shrink=True), t.skin_faces, planar=True, cell=0.5)
        return self._resolve(self._skin_side, lay.skin, lay.wrap, t.wrap_faces, -1.0,
                             lambda x: check.winding(x) > 0.5)

    # -------------------------------------------------------------------------------------
    def _resolve(self, side, x_bar, fixed_v, fixed_f, sign, is_bad):
        t0 = time.perf_counter()
        faces, hard, adj = side["faces"], side["hard"], side["adj"]
        n, viewer = len(x_bar), self.mode == "viewer"
        grid, tree = _Grid(fixed_v, fixed_f), cKDTree(fixed_v[fixed_f].mean(axis=1))
        # outward normal of the fixed layer turned towards its "wrong side": the wrap must
        # stay beneath the skin (+n), the skin above the wrap (-n)
        fixed_n = sign * face_normals(fixed_v, fixed_f)
        # E_reg (Eq. 8) = 1/2 sum A_i |L x_i - R_i L x_bar_i|^2, L = M^-1 Lc (cotan weights,
        # barycentric areas A_i): normal matrix Lc M^-1 Lc. The operator stays the decoded
        # layer's (it moves by millimetres); its rest Laplacian is refreshed every iteration.
        Lc = cotan_laplacian(x_bar, faces)
        fa = 0.5 * np.linalg.norm(face_normals(x_bar, faces, normalize=False), axis=1)
        area = np.maximum(np.bincount(faces.ravel(), np.repeat(fa / 3, 3), minlength=n), 1e-12)
        Minv = sp.diags(1.0 / area)
        B = (Lc @ Minv @ Lc).tocsr()
        x = x_bar.copy()
        rest = Minv @ (Lc @ x)
        in_c, hits, w_close = np.zeros(n, bool), np.zeros(n), np.ones(n)
        w_close[side["soft"]] = self.w_lock
        lo, hi = (0.9, 1.1) if viewer else (1.0, 1.0)
        act = np.ones(n, bool)  # vertices that may have moved since the last check
        pairs, out, c_idx, counts0 = np.zeros((0, 2), np.int64), np.zeros(n, bool), None, None
        for it in range(self.max_outer + 1):
            # detect; only faces / vertices of the last active set can have changed
            pairs = grid.update_pairs(pairs, x, faces, act)  # [moving face, fixed face]
            coll = np.zeros(n, bool)
            coll[faces[pairs[:, 0]].ravel()] = True
            if self.check_outside:
                out[act] = is_bad(x[act]) & ~hard[act]
            coll = (coll | out) & ~hard
            counts = (len(pairs), int(out.sum()))
            counts0, resolved = counts0 or counts, not coll.any()
            if self.settle is not None and c_idx is not None:  # C still short of the margin
                d = np.einsum("ij,ij->i", x[c_idx] - q_pt, q_n)
                coll[c_idx[(d > self.settle - self.margin) & q_n.any(axis=1)]] = True
            if not coll.any() or it == self.max_outer:
                break
            hits[coll] += 1  # w_i: 1, +1 for every further iteration still colliding
            grown = _grow(adj, coll, self.rings) & ~hard
            in_c = grown if viewer else (in_c | grown)
            c_idx = np.flatnonzero(in_c)
            q_pt, q_n = self._planes(x, c_idx, coll, pairs, faces, fixed_v, fixed_f, fixed_n,
                                     tree, side["corr"], sign)
            # q_i: weight of |x_i - y_i|^2 in the normal equations (Eq. 7, 9, 10)
            if viewer:  # ShapeOp: every constraint w/2 |.|^2, like E_reg's 1/2
                q, target = w_close.copy(), x.copy()
                q[c_idx] = self.w_coll * (it + 1)
            else:  # E_close, E_coll carry no 1/2
                norm = (max(n - len(c_idx) - int(hard.sum()), 1), len(c_idx)) if self.normalize \
                    else (1, 1)
                q, target = 2.0 * w_close / norm[0], x_bar
                q[c_idx] = 2.0 * self.w_coll * np.maximum(hits[c_idx], 1.0) / norm[1]
            act = (np.ones(n, bool) if self.active_rings is None
                   else _grow(adj, in_c, self.active_rings)) & ~hard
            a_idx, f_idx = np.flatnonzero(act), np.flatnonzero(~act)
            B_a = B[a_idx]
            solver = SPDSolver(B_a[:, a_idx] + sp.diags(q[a_idx]))
            for _ in range(self.inner):
                # local step: R_i L x_bar_i with R_i the best rotation onto the current
                # Laplacian (for one vector: the rest length along the current direction)
                cur = Minv @ (Lc @ x)
                lc, lr = np.linalg.norm(cur, axis=1), np.linalg.norm(rest, axis=1)
                scale = np.clip(lc, lo * lr, hi * lr) / np.maximum(lc, 1e-300)
                tgt = np.where((lc > 1e-12)[:, None], cur * scale[:, None], rest)
                # pi_S (Eq. 10): onto `margin` beneath the plane if not already deeper
                y = target.copy()
                d = np.einsum("ij,ij->i", x[c_idx] - q_pt, q_n)
                y[c_idx] = x[c_idx] - np.maximum(d + self.margin, 0.0)[:, None] * q_n
                rhs = (Lc @ tgt + q[:, None] * y)[a_idx] - B_a[:, f_idx] @ x[f_idx]
                x[a_idx] = solver.solve(rhs)
            rest = Minv @ (Lc @ x)  # "the Laplacian of the initial state is updated"
        disp = np.linalg.norm(x - x_bar, axis=1)
        return x, CollisionReport(
            iterations=it, initial_intersections=counts0[0], final_intersections=counts[0],
            initial_outside=counts0[1], final_outside=counts[1],
            vertices_moved=int((disp > 1e-5).sum()), max_displacement_mm=float(disp.max() * 1e3),
            seconds=time.perf_counter() - t0, converged=resolved)

    def _planes(self, x, c_idx, coll, pairs, faces, fixed_v, fixed_f, fixed_n, tree, corr, sign):
        """(point, unit wrong-side normal) of the pi_S plane of every vertex of C."""
        if self.mode == "viewer":
            # plane through the fixed layer's corresponding vertex, normal of the wrap; grown
            # vertices get a zero normal, so their constraint holds them at the iterate
            wn = vertex_normals(x, faces) if sign > 0 else \
                -vertex_normals(fixed_v, fixed_f)[np.maximum(corr, 0)]
            return fixed_v[np.maximum(corr[c_idx], 0)], np.where(coll[c_idx, None], wn[c_idx], 0)
        # paper: a vertex of a crossing face takes the nearest fixed face it crosses, any other
        # vertex of C (outside by the winding check, or grown) the nearest fixed face
        face = np.zeros(len(x), np.int64)
        face[c_idx] = _nearest_faces(fixed_v, fixed_f, x[c_idx], tree)[0]
        if len(pairs):
            v, ff = faces[pairs[:, 0]].ravel(), np.repeat(pairs[:, 1], 3)
            dist = _nearest(fixed_v, fixed_f, np.ascontiguousarray(x[v]), ff[:, None])[1]
            order = np.lexsort((dist, v))  # per vertex its nearest crossed face first
            v, ff = v[order], ff[order]
            first = np.r_[True, v[1:] != v[:-1]]
            face[v[first]] = ff[first]
        face = face[c_idx]
        return fixed_v[fixed_f[face, 0]], fixed_n[face]
