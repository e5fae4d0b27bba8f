"""Skin / skeleton-wrap intersections: detection and resolution (paper section 5.2, Eq. 7-10).

Detection tests the cut wrap's triangles (13391 vertices, 26552 faces; E has no wrap) against
every skin triangle (47500) with the uniform grid and exact triangle-triangle test of
:mod:`tailorme.mesh.intersect` (closed triangles: touching counts). A second, independent
check (:func:`wrap_outside_skin`) evaluates the winding number of the closed skin at the wrap
vertices by signed ray crossings.

Resolution (:class:`CollisionResolver`, options in :class:`CollisionConfig`) keeps one layer
fixed and moves the other by a projective-dynamics local/global solve of paper Eq. 7,

    E(B) = E_reg(B, B_bar) + E_close(B, B_bar) + w_coll E_coll(B, S),

with a sparse Cholesky factorisation per outer iteration (the matrix changes only when the
collision set or the weights do). ``mode="viewer"`` reproduces the authors' viewer instead.

The last resort for decodes the resolve cannot clear (not in the paper):
:func:`enforce_inside` moves the wrap until both checks pass (projection onto the skin's
inner offset, the offending region replaced by that offset, or shrunk towards a deep inside
point), :func:`untangle_skin` smooths the skin where it passes through itself (no wrap fits
beneath such a pleat) and :func:`lift_excluded_inside` brings E of a full wrap inside.
All positions are metres.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from ..errors import InvalidInputError
from ..mesh.closest import NearestFaces, closest_on_faces
from ..mesh.geometry import adjacency, cotan_laplacian, face_normals, vertex_areas, vertex_normals
from ..mesh.intersect import TriangleGrid, mesh_intersections, winding_number
from ..mesh.solvers import TRANSIENT, SPDSolver
from .layers import Layers, check_points
from .template import N_SKIN, N_WRAP, Template

#: Candidate faces (nearest centroids) of the exact nearest-face search against a layer.
NEAREST_K = 12
#: A resolve has stalled (``CollisionConfig.patience``) when its crossings rose this much
#: above their low, on average over the iterations since.
STALL_RISE = 1.2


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
    (signed +z ray crossings, exact tie-breaking) is ~1 inside and ~0 outside. A full wrap
    (23752, 3) is checked in E too; there a vertex that coincides with its own skin vertex
    (zero shrink, e.g. the template's mouth) lies on the skin and is not outside.
    """
    skin, wrap, _, full = _inputs(skin, wrap, template)
    out = winding_number(skin, template.skin_faces, wrap) < 0.5
    if full:
        out &= ~np.all(wrap == skin, axis=1)
    return np.flatnonzero(out)


def wrap_clearance(skin, wrap, template: Template) -> np.ndarray:
    """(n,) signed distance (metres) of each wrap vertex to the skin, negative inside."""
    skin, wrap, _, _ = _inputs(skin, wrap, template)
    dist = NearestFaces(skin, template.skin_faces, k=NEAREST_K).closest(wrap)[3]
    return np.where(winding_number(skin, template.skin_faces, wrap) > 0.5, -dist, dist)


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
    #: stopped by ``patience``: the crossings no longer fell (a further round would not help)
    stalled: bool = False


def has_stalled(crossings, patience: int | None) -> bool:
    """Whether a resolve whose crossings per outer iteration were ``crossings`` (pairs plus
    outside vertices) has stalled: some are left, the fewest came ``patience`` or more
    iterations ago, and since then there were on average :data:`STALL_RISE` times as many
    (see ``CollisionConfig.patience``; None: never)."""
    if patience is None or not crossings[-1]:
        return False
    low_at = int(np.argmin(crossings))  # the first of the fewest
    return (len(crossings) - 1 - low_at >= patience
            and float(np.mean(crossings[-patience:])) >= STALL_RISE * crossings[low_at])


def _grow(adj: sp.csr_matrix, mask: np.ndarray, rings: int) -> np.ndarray:
    """``mask`` grown by ``rings`` rings of the vertex adjacency."""
    for _ in range(rings):
        mask = mask | ((adj @ mask.astype(np.float64)) > 0)
    return mask


MODES = ("paper", "viewer")


@dataclass(frozen=True)
class CollisionConfig:
    """Every option of :class:`CollisionResolver` (paper section 5.2, Eq. 7-10).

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
    patience : stop once the crossings (pairs and outside vertices) have not reached a new
        low in this many outer iterations and were on average :data:`STALL_RISE` times that
        low since (``None``, the default: run to ``max_outer``; ours, not the paper's; the
        post-processing chain uses 6, ``tailorme.shape.post.POST_COLLISION``). Where the fixed
        layer passes through itself (a hanging arm's skin through the torso's) no wrap
        clears it: the count rises again from its low and wanders for all 30 iterations (and
        for 30 more of the second round). A resolve that clears can also sit at a few
        crossings for a while as their weights w_i grow (9-11 for 14 iterations, then 0).
    """

    margin: float = 0.0025
    w_coll: float = 50.0
    max_outer: int = 30
    inner: int = 5
    mode: str = "paper"
    normalize: bool = False
    w_lock: float = 100.0
    rings: int = 2
    check_outside: bool = True
    settle: float | bool = True
    active_rings: int | None = 15
    patience: int | None = None

    def __post_init__(self):
        if self.mode not in MODES:
            raise ValueError(f"unknown mode {self.mode!r} (use 'paper' or 'viewer')")
        if self.margin < 0 or self.max_outer < 0 or self.inner < 1 or self.rings < 0:
            raise ValueError("margin, max_outer and rings must be >= 0 and inner >= 1")
        if self.patience is not None and self.patience < 1:
            raise ValueError("patience must be >= 1 (or None)")

    def replace(self, **changes) -> "CollisionConfig":
        """A copy with the given fields changed."""
        return dataclasses.replace(self, **changes)

    @property
    def settle_depth(self) -> float | None:
        """The settle tolerance in metres, or None when the resolve stops at "no crossing"."""
        if self.settle is True:
            return None if self.mode == "viewer" else 0.0005
        return None if self.settle is False else float(self.settle)


class CollisionResolver:
    """Resolve skin / skeleton-wrap intersections (paper section 5.2, Eq. 7-10).

    Built once per template; :meth:`resolve_wrap` moves the cut wrap beneath the fixed skin,
    :meth:`resolve_skin` the skin above the fixed wrap. Each outer iteration detects, grows C
    by ``rings``, gives each vertex of C a plane of the fixed layer, factorises once, runs
    ``inner`` local/global iterations and sets the rest Laplacian to the solution.

    Parameters
    ----------
    template : the template (triangulations, locked sets, E)
    config : a :class:`CollisionConfig` (default: the paper's settings)
    **options : fields of :class:`CollisionConfig` that override ``config``
    """

    def __init__(self, template: Template, config: CollisionConfig | None = None, **options):
        cfg = dataclasses.replace(config or CollisionConfig(), **options)
        self.template, self.config = template, cfg
        self.margin, self.w_coll = float(cfg.margin), float(cfg.w_coll)
        self.max_outer, self.inner, self.mode = int(cfg.max_outer), int(cfg.inner), cfg.mode
        self.normalize, self.w_lock, self.rings = bool(cfg.normalize), float(cfg.w_lock), \
            int(cfg.rings)
        self.check_outside, self.active_rings = bool(cfg.check_outside), cfg.active_rings
        self.settle, self.patience = cfg.settle_depth, cfg.patience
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
        check = TriangleGrid(lay.skin, t.skin_faces, planar=True, cell=0.5)
        return self._resolve(self._wrap_side, lay.wrap, lay.skin, t.skin_faces, +1.0,
                             lambda x: check.winding(x) < 0.5)

    def resolve_skin(self, skin, wrap) -> tuple[np.ndarray, CollisionReport]:
        """Move the skin (23752, 3) to >= margin above the fixed cut wrap (13391, 3).

        E of the skin is held exactly (it has no wrap). Outside check: skin vertices inside the
        closed full wrap (E filled from this skin and shrunk, ``Layers.full_wrap``). Returns
        the new skin (23752, 3) and a :class:`CollisionReport`; the wrap is not touched.
        """
        lay, t = Layers(wrap, skin), self.template
        check = TriangleGrid(lay.full_wrap(t, shrink=True), t.skin_faces, planar=True, cell=0.5)
        return self._resolve(self._skin_side, lay.skin, lay.wrap, t.wrap_faces, -1.0,
                             lambda x: check.winding(x) > 0.5)

    # -------------------------------------------------------------------------------------
    def _resolve(self, side, x_bar, fixed_v, fixed_f, sign, is_bad):
        t0 = time.perf_counter()
        faces, hard, adj = side["faces"], side["hard"], side["adj"]
        n, viewer = len(x_bar), self.mode == "viewer"
        grid, near = TriangleGrid(fixed_v, fixed_f), NearestFaces(fixed_v, fixed_f, k=NEAREST_K)
        # outward normal of the fixed layer turned towards its "wrong side": the wrap must
        # stay beneath the skin (+n), the skin above the wrap (-n)
        fixed_n = sign * face_normals(fixed_v, fixed_f)
        # E_reg (Eq. 8) = 1/2 sum A_i |L x_i - R_i L x_bar_i|^2, L = M^-1 Lc (cotan weights,
        # barycentric areas A_i): normal matrix Lc M^-1 Lc. The operator stays the decoded
        # layer's (it moves by millimetres); its rest Laplacian is refreshed every iteration.
        Lc = cotan_laplacian(x_bar, faces)
        area = np.maximum(vertex_areas(x_bar, faces), 1e-12)
        Minv = sp.diags(1.0 / area)
        B = (Lc @ Minv @ Lc).tocsr()
        x = x_bar.copy()
        rest = Minv @ (Lc @ x)
        in_c, hits, w_close = np.zeros(n, bool), np.zeros(n), np.ones(n)
        w_close[side["soft"]] = self.w_lock
        lo, hi = (0.9, 1.1) if viewer else (1.0, 1.0)
        act = np.ones(n, bool)  # vertices that may have moved since the last check
        pairs, out, counts0 = np.zeros((0, 2), np.int64), np.zeros(n, bool), None
        c_idx = q_pt = q_n = None  # C of the last solve and the pi_S planes it targeted
        sums, stalled = [], False  # crossings (pairs + outside) per outer iteration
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
            sums.append(sum(counts))
            stalled = has_stalled(sums, self.patience)
            if self.settle is not None and c_idx is not None:
                # C of the last solve still short of the margin beneath the planes it targeted
                d = np.einsum("ij,ij->i", x[c_idx] - q_pt, q_n)
                coll[c_idx[(d > self.settle - self.margin) & q_n.any(axis=1)]] = True
            if not coll.any() or it == self.max_outer or stalled:
                break
            hits[coll] += 1  # w_i: 1, +1 for every further iteration still colliding
            grown = _grow(adj, coll, self.rings) & ~hard
            in_c = grown if viewer else (in_c | grown)
            c_idx = np.flatnonzero(in_c)
            q_pt, q_n = self._planes(x, c_idx, coll, pairs, faces, fixed_v, fixed_f, fixed_n,
                                     near, side["corr"], sign)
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
            solver = SPDSolver(B_a[:, a_idx] + sp.diags(q[a_idx]), backend=TRANSIENT)
            lr = np.linalg.norm(rest, axis=1)  # the rest changes once per outer iteration
            for _ in range(self.inner):
                # local step: R_i L x_bar_i with R_i the best rotation onto the current
                # Laplacian (for one vector: the rest length along the current direction)
                cur = Minv @ (Lc @ x)
                lc = np.linalg.norm(cur, axis=1)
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
            seconds=time.perf_counter() - t0, converged=resolved, stalled=stalled)

    def _planes(self, x, c_idx, coll, pairs, faces, fixed_v, fixed_f, fixed_n, near, corr, sign):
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
        face[c_idx] = near.closest(x[c_idx])[0]
        if len(pairs):
            v, ff = faces[pairs[:, 0]].ravel(), np.repeat(pairs[:, 1], 3)
            dist = closest_on_faces(fixed_v, fixed_f, x[v], ff[:, None])[2]
            order = np.lexsort((dist, v))  # per vertex its nearest crossed face first
            v, ff = v[order], ff[order]
            first = np.r_[True, v[1:] != v[:-1]]
            face[v[first]] = ff[first]
        face = face[c_idx]
        return fixed_v[fixed_f[face, 0]], fixed_n[face]


# ---------------------------------------------------------------------------------------------
# the last resort: every wrap vertex inside, no crossing, whatever the decode


@dataclass(frozen=True)
class InsideReport:
    """What :func:`enforce_inside` did: rounds run, wrap vertices projected onto the inner
    offset surface (stage 1), in the region replaced by the skin's inner offset (stage 2)
    and in the region shrunk (stage 3), the crossings / outside vertices before and after,
    and the time."""

    rounds: int
    projected: int
    replaced: int
    shrunk: int
    initial_intersections: int
    initial_outside: int
    final_intersections: int
    final_outside: int
    seconds: float

    @property
    def converged(self) -> bool:
        return not (self.final_intersections or self.final_outside)


#: Depths of the skin's inner offset surface in :func:`enforce_inside`, in margins, tried in
#: turn where a replaced vertex is still wrong (a fold thinner than twice the depth).
OFFSETS = np.array([1.0, 0.5, 0.25, 0.125, 1 / 32, 1 / 128])
#: Stage 3 of :func:`enforce_inside`: the offending region shrunk to these fractions of its
#: size about its deepest point, then grown by 2 rings and shrunk again.
SHRINK = (0.3, 0.0)
#: Stage 3's candidates for the deepest point: the wrap vertices near the region and the
#: points this far (m) beneath them along the wrap's inward normal (a fold of the skin can
#: reach deeper than the wrap; the region must then shrink beneath it).
DEEPER = np.array([0.0, 0.02, 0.04, 0.08, 0.12])


def _bands(adj: sp.csr_matrix, region: np.ndarray) -> np.ndarray:
    """(n,) weights: 1 on ``region``, 0.75, 0.5, 0.25 on the next three rings, else 0."""
    lam, ring = region.astype(np.float64), region
    for w in (0.75, 0.5, 0.25):
        nxt = _grow(adj, ring, 1)
        lam[nxt & ~ring] = w
        ring = nxt
    return lam


def enforce_inside(skin, wrap, template: Template, margin: float = 0.0025,
                   rounds: tuple[int, int, int] = (3, 12, 24)) -> tuple[np.ndarray, InsideReport]:
    """Move the cut wrap (13391, 3) until no wrap triangle meets the fixed skin (23752, 3) and
    every wrap vertex is inside it (the checks of :func:`find_intersections` and
    :func:`wrap_outside_skin`): the last resort for decodes the resolve (paper 5.2) leaves
    crossing. Each stage keeps the best state so far (fewest offending vertices).

    1. Projection (``rounds[0]`` rounds): each vertex of a crossing face, or outside, that is
       less than ``margin`` deep goes to ``margin`` beneath its exact closest skin point along
       the closest-point direction.
    2. Inner offset (``rounds[1]``): what is still wrong (wrap edges through a thin skin fold,
       both vertices inside) is replaced, grown by 2 rings a round, by the skin's own inner
       offset surface ``skin - d n`` (the wrap shares the skin's triangulation outside E),
       blended into the rest over 3 rings; a replaced vertex still wrong takes the next,
       shallower depth of :data:`OFFSETS`.
    3. Shrink (``rounds[2]``): where the skin passes through itself no offset surface is
       free of it; each connected offending region (with a 3-ring blend) is shrunk towards
       the deepest point near it (of the wrap vertices within 3 rings and the points up to
       12 cm beneath them, :data:`DEEPER`: the largest distance inside the skin, a
       known-inside point) by the factors :data:`SHRINK`, then grown by 2 rings. A region
       shrunk to its point has only edges from inside points to one deep inside point left.

    Returns the cut wrap (13391, 3) and an :class:`InsideReport`.
    """
    from scipy.sparse.csgraph import connected_components

    t0 = time.perf_counter()
    t = template
    skin, wrap, _, full = _inputs(skin, wrap, template)
    if full:
        raise InvalidInputError(f"enforce_inside takes the cut wrap ({N_WRAP}, 3)")
    F, SF = t.wrap_faces, t.skin_faces
    grid, wind = TriangleGrid(skin, SF), TriangleGrid(skin, SF, planar=True, cell=0.5)
    near, adj = NearestFaces(skin, SF, k=NEAREST_K), adjacency(F, N_WRAP)
    skin_n = face_normals(skin, SF)

    def check(x):
        pairs = grid.pairs(x, F)
        out = wind.winding(x) < 0.5
        bad = out.copy()
        bad[F[pairs[:, 0]].ravel()] = True
        return bad, out, len(pairs)

    W = wrap.copy()
    bad, out, n_int = check(W)
    best = [int(bad.sum()), W, bad, out, n_int]
    initial, projected, replaced, n_rounds = (n_int, int(out.sum())), 0, 0, 0

    def keep(x, b, o, k):
        if b.sum() < best[0]:
            best[:] = [int(b.sum()), x, b, o, k]

    for _ in range(rounds[0]):  # 1: projection onto the inner offset surface
        if not bad.any():
            break
        n_rounds += 1
        i = np.flatnonzero(bad)
        f, _, c, d = near.closest(W[i])
        # outward unit direction at the closest point (the face normal for a point on it)
        u = np.where((d > 1e-12)[:, None], (W[i] - c) / np.maximum(d, 1e-300)[:, None],
                     skin_n[f])
        u[~out[i] & (d > 1e-12)] *= -1.0
        go = np.where(out[i], True, d < margin)
        W = W.copy()
        W[i[go]] = c[go] - margin * u[go]
        projected += int(go.sum())
        bad, out, n_int = check(W)
        keep(W, bad, out, n_int)

    base, bad = best[1], best[2]
    safe_at, normals = skin[t.cut_to_full], vertex_normals(skin, SF)[t.cut_to_full]
    level, region = np.zeros(N_WRAP, np.int64), np.zeros(N_WRAP, bool)
    for _ in range(rounds[1]):  # 2: the skin's inner offset
        if not bad.any():
            break
        n_rounds += 1
        level[_grow(adj, bad & region, 1)] += 1  # replaced already and still wrong
        region = _grow(adj, region | bad, 2)
        depth = margin * OFFSETS[np.minimum(level, len(OFFSETS) - 1)]
        W = base + _bands(adj, region)[:, None] * (safe_at - depth[:, None] * normals - base)
        bad, out, n_int = check(W)
        replaced = max(replaced, int(region.sum()))
        keep(W, bad, out, n_int)

    base, bad = best[1], best[2]
    region, k = np.zeros(N_WRAP, bool), 0
    inward = -vertex_normals(base, F)
    for _ in range(rounds[2]):  # 3: shrink towards the deepest point nearby
        if not bad.any():
            break
        n_rounds += 1
        if k % len(SHRINK) == 0:
            region = _grow(adj, region | bad, 2)
        factor, k = SHRINK[k % len(SHRINK)], k + 1
        lam = _bands(adj, region)
        moving = np.flatnonzero(lam > 0)
        _, comp = connected_components(adj[moving][:, moving], directed=False)
        W = base.copy()
        for c in range(comp.max() + 1):
            members = moving[comp == c]
            mask = np.zeros(N_WRAP, bool)
            mask[members] = True
            cand = np.flatnonzero(_grow(adj, mask, 3))
            pts = (base[cand][None] - DEEPER[:, None, None] * inward[cand][None]).reshape(-1, 3)
            clearance = np.where(wind.winding(pts) > 0.5, near.closest(pts)[3], -np.inf)
            q = pts[int(np.argmax(clearance))]
            W[members] += (lam[members] * (1.0 - factor))[:, None] * (q - base[members])
        bad, out, n_int = check(W)
        keep(W, bad, out, n_int)

    _, W, bad, out, n_int = best
    return W, InsideReport(
        rounds=n_rounds, projected=projected, replaced=replaced,
        shrunk=int(region.sum()), initial_intersections=initial[0], initial_outside=initial[1],
        final_intersections=n_int, final_outside=int(out.sum()),
        seconds=time.perf_counter() - t0)


def untangle_skin(skin, template: Template, near: np.ndarray, crossed: np.ndarray | None = None,
                  radius: float = 0.05, rounds: int = 8,
                  step: float = 0.5) -> tuple[np.ndarray, int]:
    """Smooth away the skin (23752, 3) where no wrap can lie beneath it: pleats near the
    points ``near`` (k, 3), where skin faces within ``radius`` meet faces they share no vertex
    with (the skin passes through itself), and the skin faces ``crossed`` (j,) (a fold the
    wrap could not be moved out of). Those vertices and 2 rings around them, outside E, take
    3 explicit uniform-Laplacian steps of ``step`` (the crossed faces once, the pleats until
    none is left, at most ``rounds`` times). :class:`~tailorme.shape.post.PostProcessor`
    calls this only when :func:`enforce_inside` did not converge.

    Returns the skin (23752, 3) and the number of skin vertices moved.
    """
    from scipy.spatial import cKDTree

    from ..mesh.geometry import uniform_laplacian

    t, SF = template, template.skin_faces
    S = check_points("skin", skin, N_SKIN).copy()
    near = np.asarray(near, dtype=np.float64).reshape(-1, 3)
    lap, adj = uniform_laplacian(SF, N_SKIN), adjacency(SF, N_SKIN)
    moved = np.zeros(N_SKIN, bool)

    def smooth(vertices):
        mask = np.zeros(N_SKIN, bool)
        mask[vertices] = True
        mask = _grow(adj, mask, 2) & ~t.excluded_mask
        for _ in range(3):
            S[mask] += step * (lap @ S)[mask]
        moved[mask] = True

    if crossed is not None and len(crossed):
        smooth(SF[np.asarray(crossed)].ravel())
    if not len(near):
        return S, int(moved.sum())
    close = cKDTree(near).query(S[SF].mean(axis=1), distance_upper_bound=radius)[0] < np.inf
    rows = np.flatnonzero(close & ~t.excluded_mask[SF].all(axis=1))
    for _ in range(rounds):
        pairs = TriangleGrid(S, SF).pairs(S, SF, rows)
        pairs = pairs[~(SF[pairs[:, 0]][:, :, None] == SF[pairs[:, 1]][:, None, :]).any((1, 2))]
        if not len(pairs):
            break
        smooth(SF[pairs].ravel())
    return S, int(moved.sum())


def lift_excluded_inside(skin, full_wrap, template: Template,
                         halvings: int = 8) -> tuple[np.ndarray, int, int, np.ndarray]:
    """The E part of a full wrap (23752, 3) inside the skin (23752, 3): each E vertex outside
    the skin (winding number, as :func:`wrap_outside_skin`) has its shrink (the offset from
    its skin vertex) halved, up to ``halvings`` times, then is put on its skin vertex. Where
    the decoded skin folds over itself the shrink along the normal can leave the skin; the
    skin vertex itself is on the skin.

    Returns the full wrap (23752, 3), the number of E vertices lifted, of those put on the
    skin, and the (k,) full-wrap vertices still outside (as :func:`wrap_outside_skin` of the
    result: cut-wrap vertices only, since E ends inside or on the skin).
    """
    skin, full, _, is_full = _inputs(skin, full_wrap, template)
    if not is_full:
        raise InvalidInputError(f"lift_excluded_inside takes a full wrap ({N_SKIN}, 3)")
    full = full.copy()
    wind = TriangleGrid(skin, template.skin_faces, planar=True, cell=0.5)
    out = (wind.winding(full) < 0.5) & ~np.all(full == skin, axis=1)
    idx, lifted = np.flatnonzero(out & template.excluded_mask), np.zeros(N_SKIN, bool)
    for _ in range(halvings):
        if not len(idx):
            break
        lifted[idx] = True
        full[idx] = 0.5 * (skin[idx] + full[idx])
        idx = idx[wind.winding(full[idx]) < 0.5]
    full[idx] = skin[idx]
    out[template.excluded] = False
    return full, int(lifted.sum()), len(idx), np.flatnonzero(out)
