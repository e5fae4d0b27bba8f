"""Quadric half-edge-collapse decimation (Garland-Heckbert), as CoMA's mesh down-sampling.

Garland-Heckbert quadrics with boundary planes; collapses never change the topology or flip a
face, boundary vertices move only along their own loop, and :func:`select_level` keeps chosen
vertices (farthest-point coverage) so thin parts such as a body's limbs survive. A half-edge
collapse keeps the surviving vertex at its original position, so the kept vertices are a
subset of the fine ones (selection down-sampling; :mod:`tailorme.learn.hierarchy` builds the
network's pooling on it). Vertices (n, 3) float, faces (m, 3) int, consistently oriented.

Quadric state carried from level to level: ``Q`` (n, 10) the upper triangle of each vertex's
4x4 plane quadric, ``A`` (n,) the area it stands for, ``R`` (n,) a bound of the radius of the
region it stands for (0 at the input).
"""

from __future__ import annotations

import heapq
import math
from typing import NamedTuple

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from .closest import closest_weights


class Level(NamedTuple):
    """A decimated mesh: ``keep`` (k,) sorted indices of the kept input vertices, ``faces``
    (m', 3) renumbered to ``keep``, the quadric state ``Q`` (k, 10), ``A`` (k,), ``R`` (k,) of
    the kept vertices, and ``ok``: every protected vertex survived (and no other was kept)."""

    keep: np.ndarray
    faces: np.ndarray
    Q: np.ndarray
    A: np.ndarray
    R: np.ndarray
    ok: bool


def quadrics(V: np.ndarray, F: np.ndarray, boundary_weight: float = 10.0):
    """Per-vertex area-weighted plane quadrics Q (n, 10) (+ boundary planes: through each
    boundary edge, perpendicular to its face, weighted by ``boundary_weight`` times the squared
    edge length) and vertex areas A (n,)."""
    n = len(V)
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    nrm = np.cross(b - a, c - a)
    dbl = np.linalg.norm(nrm, axis=1)
    nh = nrm / np.maximum(dbl, 1e-300)[:, None]
    p = np.concatenate([nh, -np.einsum("ij,ij->i", nh, a)[:, None]], axis=1)
    area = 0.5 * dbl
    iu = np.triu_indices(4)
    K = (p[:, :, None] * p[:, None, :])[:, iu[0], iu[1]] * area[:, None]
    Q, A = np.zeros((n, 10)), np.zeros(n)
    for k in range(3):
        np.add.at(Q, F[:, k], K)
        np.add.at(A, F[:, k], area / 3)
    he = F[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)  # boundary edges: planes through the edge,
    _, inv, cnt = np.unique(np.sort(he, axis=1), axis=0, return_inverse=True,
                            return_counts=True)  # perpendicular to its face
    bmask = cnt[inv.ravel()] == 1
    if bmask.any():
        e, fid = he[bmask], np.flatnonzero(bmask) // 3
        d = V[e[:, 1]] - V[e[:, 0]]
        m = np.cross(d, nh[fid])
        m /= np.maximum(np.linalg.norm(m, axis=1), 1e-300)[:, None]
        pb = np.concatenate([m, -np.einsum("ij,ij->i", m, V[e[:, 0]])[:, None]], axis=1)
        w = boundary_weight * np.einsum("ij,ij->i", d, d)
        Kb = (pb[:, :, None] * pb[:, None, :])[:, iu[0], iu[1]] * w[:, None]
        np.add.at(Q, e[:, 0], Kb)
        np.add.at(Q, e[:, 1], Kb)
    return Q, A


def collapse(V: np.ndarray, F: np.ndarray, Q: np.ndarray, A: np.ndarray, R: np.ndarray,
             target: int, alpha: float = 0.02, min_normal_cos: float = 0.2,
             max_valence: int = 14, protected=None) -> Level:
    """Half-edge collapses on the mesh (V (n, 3), F (m, 3)) until ``target`` vertices remain.

    ``Q``, ``A``, ``R``: the quadric state (module docstring; :func:`quadrics` and zeros at the
    input). The cheapest collapse first: area-normalised quadric error plus ``alpha`` r^2 (r the
    radius bound, both m^2). A collapse is illegal if it changes the topology (link condition),
    turns a face by more than acos(``min_normal_cos``), leaves a vertex of valence above
    ``max_valence``, or moves a boundary vertex off its boundary edge. Vertices in
    ``protected`` (a set of indices) are never removed; if that gets stuck, the normal and
    valence guards are loosened, then the protection is dropped (``ok`` False).
    """
    n = len(V)
    bnd = np.zeros(n, dtype=bool)
    for loop in boundary_loops(F):
        bnd[loop] = True
    bnd = bnd.tolist()
    Q, A, R, P = Q.tolist(), A.tolist(), R.tolist(), V.tolist()
    faces = F.tolist()
    falive = [True] * len(faces)
    vf = [set() for _ in range(n)]
    nbr = [set() for _ in range(n)]
    for fi, (a, b, c) in enumerate(faces):
        vf[a].add(fi), vf[b].add(fi), vf[c].add(fi)
        nbr[a].update((b, c)), nbr[b].update((a, c)), nbr[c].update((a, b))
    alive = [True] * n
    ver = [0] * n
    relax = [min_normal_cos, max_valence]
    protected = set(protected or ())
    ok = True

    def cost(u, v):  # area-normalised quadric error at v + alpha * (cluster radius)^2
        qu, qv = Q[u], Q[v]
        x, y, z = P[v]
        e = ((qu[0] + qv[0]) * x * x + 2 * (qu[1] + qv[1]) * x * y + 2 * (qu[2] + qv[2]) * x * z
             + 2 * (qu[3] + qv[3]) * x + (qu[4] + qv[4]) * y * y + 2 * (qu[5] + qv[5]) * y * z
             + 2 * (qu[6] + qv[6]) * y + (qu[7] + qv[7]) * z * z + 2 * (qu[8] + qv[8]) * z
             + qu[9] + qv[9])
        r = max(R[v], R[u] + math.dist(P[u], P[v]))
        return max(e, 0.0) / (A[u] + A[v]) + alpha * r * r

    heap: list = []
    blocked: dict[int, set] = {}

    def push(u, v):  # a boundary vertex may only slide onto the boundary
        if u not in protected and (not bnd[u] or bnd[v]):
            heapq.heappush(heap, (cost(u, v), u, v, ver[u], ver[v]))

    def fill_heap():
        blocked.clear()
        heap[:] = [(cost(u, v), u, v, ver[u], ver[v]) for u in range(n)
                   if alive[u] and u not in protected for v in nbr[u] if not bnd[u] or bnd[v]]
        heapq.heapify(heap)

    def legal(u, v):
        fuv = vf[u] & vf[v]
        opp = set()
        for fi in fuv:
            opp.update(faces[fi])
        opp -= {u, v}
        if bnd[u] and len(fuv) != 1:  # ... along its boundary edge only
            return False
        if nbr[u] & nbr[v] != opp:  # link condition: the topology is kept
            return False
        if len(nbr[u] | nbr[v]) - 2 > relax[1]:
            return False
        pv = P[v]
        for fi in vf[u] - fuv:  # no face may turn by more than acos(min_normal_cos)
            f = faces[fi]
            pa = [P[x] for x in f]
            old = _normal(*pa)
            pa[f.index(u)] = pv
            new = _normal(*pa)
            lo = math.sqrt(old[0] ** 2 + old[1] ** 2 + old[2] ** 2)
            ln = math.sqrt(new[0] ** 2 + new[1] ** 2 + new[2] ** 2)
            if ln <= 1e-12 * max(lo, 1e-300):
                return False
            if (old[0] * new[0] + old[1] * new[1] + old[2] * new[2]) < relax[0] * lo * ln:
                return False
        return True

    fill_heap()
    count = n
    while count > target:
        if not heap:
            if protected and relax[0] > -1.5:
                relax[:] = [-2.0, 10 ** 9]
            elif protected:
                protected, ok = set(), False
            else:
                raise RuntimeError(f"decimation stuck at {count} vertices (target {target}); "
                                   "relax min_normal_cos / max_valence or raise the target")
            fill_heap()
            continue
        _, u, v, su, sv = heapq.heappop(heap)
        if not (alive[u] and alive[v]) or ver[u] != su or ver[v] != sv or v not in nbr[u]:
            continue
        if u in protected:
            continue
        if not legal(u, v):
            blocked.setdefault(u, set()).add(v)
            blocked.setdefault(v, set()).add(u)
            continue
        for fi in vf[u] & vf[v]:  # collapse u -> v
            falive[fi] = False
            for x in faces[fi]:
                vf[x].discard(fi)
        for fi in vf[u]:
            f = faces[fi]
            f[f.index(u)] = v
            vf[v].add(fi)
        vf[u] = set()
        for w in nbr[u]:
            nbr[w].discard(u)
            if w != v:
                nbr[w].add(v)
                nbr[v].add(w)
        nbr[v].discard(u)
        nbr[u] = set()
        Q[v] = [x + y for x, y in zip(Q[u], Q[v])]
        R[v] = max(R[v], R[u] + math.dist(P[u], P[v]))
        A[v] += A[u]
        alive[u] = False
        ver[v] += 1
        count -= 1
        for w in nbr[v]:
            push(v, w)
            push(w, v)
        for w in nbr[v] | {v}:  # neighbourhoods changed: retry what was illegal
            for x in blocked.pop(w, ()):
                if alive[x] and x in nbr[w] and v not in (w, x):
                    push(w, x)
                    push(x, w)
    keep = np.flatnonzero(np.asarray(alive))
    remap = np.full(n, -1, dtype=np.int64)
    remap[keep] = np.arange(len(keep))
    fl = np.asarray([f for f, a in zip(faces, falive) if a], dtype=np.int64).reshape(-1, 3)
    return Level(keep, remap[fl], np.asarray(Q)[keep], np.asarray(A)[keep], np.asarray(R)[keep],
                 ok)


def decimate(V: np.ndarray, F: np.ndarray, target: int, boundary_weight: float = 10.0,
             **options) -> Level:
    """The mesh (V (n, 3), F (m, 3)) collapsed to ``target`` vertices in one go (quadrics from
    the input, ``options`` as :func:`collapse`). A closed genus-0 mesh then has
    2 target - 4 faces (Euler)."""
    V, F = np.asarray(V, dtype=np.float64), np.asarray(F, dtype=np.int64)
    Q, A = quadrics(V, F, boundary_weight)
    return collapse(V, F, Q, A, np.zeros(len(V)), int(target), **options)


def boundary_loops(faces: np.ndarray) -> list[np.ndarray]:
    """Vertex sets (arrays of indices) of the boundary loops of the mesh ``faces`` (m, 3):
    the connected components of the edges that belong to one face only."""
    from scipy.sparse.csgraph import connected_components

    e = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    u, c = np.unique(e, axis=0, return_counts=True)
    b = u[c == 1]
    if not len(b):
        return []
    vs, inv = np.unique(b, return_inverse=True)
    inv = inv.reshape(-1, 2)
    g = sp.coo_matrix((np.ones(len(b)), (inv[:, 0], inv[:, 1])), shape=(len(vs), len(vs)))
    _, lab = connected_components(g, directed=False)
    return [vs[lab == k] for k in range(lab.max() + 1)]


def _select_fps(V0: np.ndarray, X: np.ndarray, faces: np.ndarray, k: int,
                refine: int = 20) -> tuple[np.ndarray, int]:
    """k rows of X (the current vertices) that cover V0 (the layer's level 0).

    Greedy k-centre: 3 vertices per boundary loop first (the seeds), then repeatedly the current
    vertex nearest to the level-0 point farthest from the chosen set; then ``refine`` rounds that
    move each centre to the vertex of its cell minimising the cell's radius. Returns the chosen
    local indices (seeds first) and the number of seeds.
    """
    seeds: list[int] = []
    for loop in boundary_loops(faces):  # 3 spread vertices: first, farthest, farthest from both
        pick = [0]
        while len(pick) < min(3, len(loop)):
            d = np.linalg.norm(X[loop][:, None] - X[loop[pick]][None], axis=2).min(axis=1)
            pick.append(int(np.argmax(d)))
        seeds.extend(loop[pick].tolist())
    if len(seeds) > k:
        raise ValueError(f"{k} coarse vertices cannot keep 3 per boundary loop")
    tree = cKDTree(X)
    chosen = list(seeds) or [0]
    taken = np.zeros(len(X), dtype=bool)
    taken[chosen] = True
    d0 = np.min(np.linalg.norm(V0[:, None, :] - X[chosen][None], axis=2), axis=1)
    while len(chosen) < k:
        _, cand = tree.query(V0[int(np.argmax(d0))], k=min(16, len(X)))
        free = [int(c) for c in np.atleast_1d(cand) if not taken[c]]
        c = free[0] if free else int(np.flatnonzero(~taken)[0])
        chosen.append(c)
        taken[c] = True
        d0 = np.minimum(d0, np.linalg.norm(V0 - X[c], axis=1))
    chosen = np.asarray(chosen)
    fixed = len(seeds)
    for _ in range(refine):
        cell = cKDTree(X[chosen]).query(V0)[1]
        owner = cKDTree(X[chosen]).query(X)[1]
        moved = False
        for j in range(fixed, k):
            pts = V0[cell == j]
            cands = np.flatnonzero((owner == j) & (~taken | (np.arange(len(X)) == chosen[j])))
            if not len(pts) or len(cands) < 2:
                continue
            r = np.linalg.norm(pts[None] - X[cands][:, None], axis=2).max(axis=1)
            best = int(cands[np.argmin(r)])
            if best != chosen[j] and r.min() < r[cands == chosen[j]].min() - 1e-9:
                taken[chosen[j]], taken[best] = False, True
                chosen[j] = best
                moved = True
        if not moved:
            break
    return chosen, fixed


def select_level(V0: np.ndarray, V: np.ndarray, F: np.ndarray, Q: np.ndarray, A: np.ndarray,
                 R: np.ndarray, target: int, alpha: float = 0.02, min_normal_cos: float = 0.2,
                 max_valence: int = 14, repairs: int = 30, max_error: float = 0.04,
                 coverage_slack: float = 0.1) -> Level:
    """A coverage-driven coarse level of the mesh (V (n, 3), F (m, 3)) whose finest level is
    V0 (n0, 3): a greedy k-centre selection of ``target`` vertices covering V0, then only the
    others collapse (:func:`collapse` with the first three options).

    Repair loop (``repairs`` rounds): while the worst projection error of V onto the coarse
    mesh (its closest-point weights, as up-sampling uses them) exceeds ``max_error`` (m), the
    worst vertex joins the selection and the most crowded selected vertex (closest to
    another) leaves, as long as the coverage radius of V0 grows by at most
    ``coverage_slack``; the result with the lowest worst error is kept.
    """
    sel, n_seeds = _select_fps(V0, V, F, target)
    limit = cKDTree(V[sel]).query(V0)[0].max() * (1 + coverage_slack)
    best, tried = None, set()
    for _ in range(repairs + 1):
        res = collapse(V, F, Q, A, R, target, alpha, min_normal_cos, max_valence,
                       protected=set(sel.tolist()))
        keep, fc = res.keep, res.faces
        idx, w = closest_weights(V, V[keep], fc, vertex_of=keep)
        err = np.linalg.norm(V - np.einsum("nk,nkc->nc", w, V[keep][idx]), axis=1)
        if best is None or err.max() < best[0]:
            best = (err.max(), res)
        if err.max() <= max_error or not res.ok:
            break
        worst = int(np.argmax(err))
        if worst in sel:
            break
        tried.add(worst)
        d, _ = cKDTree(V[sel]).query(V[sel], k=2)
        swapped = None
        for i in np.argsort(d[:, 1], kind="stable")[:16]:  # most crowded first
            if i < n_seeds or int(sel[i]) in tried:
                continue
            trial = sel.copy()
            trial[i] = worst
            if cKDTree(V[trial]).query(V0)[0].max() <= limit:  # keep the coverage
                swapped = trial
                break
        if swapped is None:
            break
        sel = swapped
    return best[1]


def _normal(a, b, c):
    ux, uy, uz = b[0] - a[0], b[1] - a[1], b[2] - a[2]
    vx, vy, vz = c[0] - a[0], c[1] - a[1], c[2] - a[2]
    return (uy * vz - uz * vy, uz * vx - ux * vz, ux * vy - uy * vx)


