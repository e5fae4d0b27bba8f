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
from ..mesh.solvers import SPDSolver
from .layers import Layers, check_points
from .template import N_SKIN, N_WRAP, Template

#: Candidate faces (nearest centroids) of the exact nearest-face search against a layer.
NEAREST_K = 12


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

    def __post_init__(self):
        if self.mode not in MODES:
            raise ValueError(f"unknown mode {self.mode!r} (use 'paper' or 'viewer')")
        if self.margin < 0 or self.max_outer < 0 or self.inner < 1 or self.rings < 0:
            raise ValueError("margin, max_outer and rings must be >= 0 and inner >= 1")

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
        self.settle = cfg.settle_depth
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
            if self.settle is not None and c_idx is not None:
                # C of the last solve still short of the margin beneath the planes it targeted
                d = np.einsum("ij,ij->i", x[c_idx] - q_pt, q_n)
                coll[c_idx[(d > self.settle - self.margin) & q_n.any(axis=1)]] = True
            if not coll.any() or it == self.max_outer:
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
