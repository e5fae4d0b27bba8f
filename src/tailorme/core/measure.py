"""The seven anthropometric measurements of a body, after ISO 8559-1 / ANSUR.

TailorMe injects three skeleton lengths and four skin girths into its latent code (paper
section 4); the paper does not define them, so the definitions below are ours. All values are
in metres. Landmarks are placed once per template on its bones (the artist template, which shares
the vertex numbering of the wrap and skin) and carried to every body as fixed vertex sets, so a
measurement follows the body's anatomy and is invariant to translation and equivariant to scale.

Skeleton wrap (cut, 13391 vertices): sums of joint-centre distances
    Each joint centre is an affine combination (weights sum to 1) of the wrap vertices around
    it (up to 3 cm farther than the nearest one), fitted so that it reproduces the anatomical
    centre on the artist template exactly (a joint regressor, as SMPL's). 100-550 vertices
    enter, so 1 mm of vertex noise moves a centre by ~0.1 mm. Centres on the artist bones:
    shoulder / hip = sphere fitted to the humeral / femoral head's contact zone with the
    scapula / os coxae; elbow, wrist, knee, ankle = mean of the two contact zones of humerus and
    ulna+radius, ulna+radius and carpals, femur and tibia, tibia+fibula and foot; neck base =
    centre of the C7/T1 intervertebral disc. A contact zone is the part of one bone within 8 mm
    of its closest approach to the other.

    ``torso_length``  neck base (C7/T1) to the midpoint of the hip-joint centres: a skeletal
                      torso length from the cervicale level (cf. ISO 8559-1 back waist length,
                      ANSUR cervicale height - trochanterion height).
    ``arm_length``    shoulder -> elbow -> wrist joint centres, mean of left and right (ISO
                      8559-1 5.4.14 + 5.4.15 outer arm length; ANSUR acromion-radiale +
                      radiale-stylion, on joint centres rather than skin points).
    ``leg_length``    hip -> knee -> ankle joint centres, mean of left and right (skeletal
                      analogue of ISO 8559-1 5.1.15 inside-leg length / ANSUR trochanterion
                      height).

Skin (23752 vertices): convex-hull perimeters of horizontal sections of the torso
    Arms and hands are removed by a fixed segmentation: a vertex belongs to an arm when its
    artist-wrap position is nearest to a humerus, ulna, radius or hand bone (the hands set
    included); the torso is the largest connected rest, head faces dropped. A section is the
    set of points where the plane y = level cuts a torso edge; its girth is the perimeter of the
    2-D (x, z) convex hull, as a tape bridges concavities (SHAPY, clad-body). At hip level the
    hull spans both thighs, as the tape does. Each girth is searched for inside a height band
    between two landmark levels; a landmark's level on a body is the mean height of a fixed
    ring of torso vertices (those within 5 mm of the landmark's level on the mean skin), so
    bands scale and move with the body. Bone landmarks are carried to the mean through the
    artist-wrap vertices at their height. The level is searched on a ~1 cm grid, then on a
    ~2.5 mm grid around the best node: the waist takes the 3-point parabola through the best
    fine node; a protrusion level takes the vertex of a tapered least-squares parabola through
    the fine profile within 3 coarse steps (~3 cm), which averages the noise of single sections.
    Protrusion is measured from the torso axis through the two band rings' centroids, so that
    a forward or backward lean of the posture does not move the level.

    ``chest``    ISO 8559-1 5.3.4 bust/chest girth: at the level of greatest anterior protrusion
                 (max z, the bust points) between the xiphoid (sternum bottom) and the armpit
                 (the lowest torso vertex next to the arm segment), i.e. under the armpits.
    ``waist``    ISO 8559-1 5.3.10 natural waist: the minimum girth between the iliac crest
                 and the xiphoid (the lowest rib is not a surface landmark; the xiphoid bounds
                 the costal margin from above).
    ``abdomen``  ANSUR abdominal extension circumference: at the level of greatest anterior
                 protrusion between the pubic symphysis top and the lowest rib (costal margin).
    ``hip``      ISO 8559-1 5.3.13 hip girth / ANSUR buttock circumference: at the level of
                 greatest posterior protrusion of the buttocks (min z) between the ischial
                 tuberosity and the iliac crest.

Template-derived data (joint supports, rings, bands, torso edges) are built once per template
(~1 s) and kept in ``template.derived``. On the mean template: torso 540.4,
arm 494.9, leg 788.6, chest 968.2, waist 797.9, abdomen 969.6, hip 1019.9 mm.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from ..errors import InvalidInputError, TemplateNotFoundError
from .layers import Layers, check_points
from .template import N_SKIN, N_WRAP, Template, load_template

WRAP_MEASUREMENTS = ("torso_length", "arm_length", "leg_length")
SKIN_MEASUREMENTS = ("chest", "waist", "abdomen", "hip")
MEASUREMENTS = WRAP_MEASUREMENTS + SKIN_MEASUREMENTS

_CACHE_KEY = "measure_rings"
_CONTACT = 0.008     # contact zone: within this of the closest approach of two bones (m)
_SUPPORT = 0.03      # joint support: wrap vertices within nearest distance + this (m)
_RING = 0.005        # landmark ring: torso vertices within this of the level (m)
_COARSE = 0.01       # coarse level step on the mean skin (m)
_FINE = 4            # fine steps per coarse step
_K_PROFILE = 32      # support directions of the hull perimeter while searching the waist
_K_GIRTH = 256       # support directions of the reported girths (error < 1e-5 relative)
_CHUNK = 32          # bodies sliced at a time (bounds memory to ~100 MB)
_BLOCK = 32          # edges per block of the section search
_MARGIN = 0.10       # torso edges kept beyond the bands on the mean (m)
_SIDES = ("left", "right")
_JOINTS = ("neck",) + tuple(f"{j}_{s}" for s in _SIDES
                            for j in ("shoulder", "elbow", "wrist", "hip", "knee", "ankle"))
_ARM_BONES = ("humerus", "ulna", "radius", "wrist_bones", "metacarpal", "phalanx_hand")
# band: lower landmark, upper landmark, criterion (front = max z, back = min z, girth = min)
_BANDS = (("chest", "xiphoid", "armpit", "front"), ("waist", "iliac_crest", "xiphoid", "girth"),
          ("abdomen", "pubis", "lowest_rib", "front"), ("hip", "ischium", "iliac_crest", "back"))


@dataclass(frozen=True, eq=False)
class _Rig:
    """Template-derived measurement data (see the module docstring)."""

    joints: tuple          # per joint in _JOINTS: (cut-wrap indices, affine weights)
    rings: tuple           # per band: (lower ring, upper ring) skin indices
    steps: tuple           # per band: number of coarse steps
    edges: np.ndarray      # (E, 2) torso skin edges sorted by their lower end on the mean
    levels: dict           # landmark -> level on the mean skin (m), for reference


#: Bumped when :func:`_build` changes (keys the rig's on-disk cache).
RIG_VERSION = "1"


def _rig(template: Template) -> _Rig:
    """The template's rig: from memory, else the on-disk cache (0.3 s of building per
    process otherwise), else built."""
    from ..cache import cached_arrays

    def build() -> dict:
        r = _build(template)
        arrays = {"steps": np.asarray(r.steps, np.int64), "edges": r.edges,
                  "level_names": np.array(list(r.levels)),
                  "level_values": np.array(list(r.levels.values()), np.float64)}
        for k, (idx, w) in enumerate(r.joints):
            arrays[f"joint{k}_idx"], arrays[f"joint{k}_w"] = idx, w
        for k, (lo, hi) in enumerate(r.rings):
            arrays[f"ring{k}_lo"], arrays[f"ring{k}_hi"] = lo, hi
        return arrays

    def load() -> _Rig:
        a = {k: np.asarray(v) for k, v in
             cached_arrays("measure_rig", (template.hash, RIG_VERSION), build, mmap=False).items()}
        return _Rig(joints=tuple((a[f"joint{k}_idx"], a[f"joint{k}_w"])
                                 for k in range(len(_JOINTS))),
                    rings=tuple((a[f"ring{k}_lo"], a[f"ring{k}_hi"]) for k in range(len(_BANDS))),
                    steps=tuple(int(v) for v in a["steps"]), edges=a["edges"],
                    levels={str(n): float(v) for n, v in zip(a["level_names"],
                                                             a["level_values"])})
    return template.derived(_CACHE_KEY, load)


def _bone_parts(template: Template):
    bones = template.bones
    parts = {name.lower(): bones.vertices[np.unique(bones.faces[f0:f1])]
             for name, f0, f1 in bones.parts}

    def get(*names):
        missing = [n for n in names if n not in parts]
        if missing:
            raise TemplateNotFoundError(f"template bones lack the part(s) {', '.join(missing)}")
        return np.concatenate([parts[n] for n in names])
    return parts, get


def _zones(a: np.ndarray, b: np.ndarray):
    """The parts of bones ``a`` and ``b`` within _CONTACT of their closest approach."""
    da, db = cKDTree(b).query(a)[0], cKDTree(a).query(b)[0]
    return a[da <= da.min() + _CONTACT], b[db <= db.min() + _CONTACT]


def _sphere_centre(p: np.ndarray) -> np.ndarray:
    """Least-squares sphere centre of points (n, 3): |p|^2 = 2 p.c + (r^2 - |c|^2)."""
    sol = np.linalg.lstsq(np.c_[2 * p, np.ones(len(p))], (p ** 2).sum(1), rcond=None)[0]
    return sol[:3]


def _joint_centres(get) -> list:
    """(3,) centres of _JOINTS on the artist template's bones (``get`` concatenates parts)."""
    out = [get("c7_disc").mean(0)]
    for s in _SIDES:
        forearm = get(f"ulna_{s}", f"radius_{s}")
        mid = lambda za, zb: (za.mean(0) + zb.mean(0)) / 2  # noqa: E731 (both zones count equally)
        out += [_sphere_centre(_zones(get(f"humerus_{s}"), get(f"scapula_{s}"))[0]),
                mid(*_zones(get(f"humerus_{s}"), forearm)),
                mid(*_zones(forearm, get(f"wrist_bones_{s}"))),
                _sphere_centre(_zones(get(f"femur_{s}"), get(f"os_coxae_{s}"))[0]),
                mid(*_zones(get(f"femur_{s}"), get(f"tibia_{s}"))),
                mid(*_zones(get(f"tibia_{s}", f"fibula_{s}"), get(f"foot_{s}")))]
    return out


def _regressor(points: np.ndarray, tree: cKDTree, c: np.ndarray):
    """Affine weights on the points near ``c`` reproducing ``c``, closest to uniform."""
    idx = np.array(sorted(tree.query_ball_point(c, tree.query(c)[0] + _SUPPORT)))
    x = points[idx]
    d = x - x.mean(0)
    # min |w - 1/n|^2 s.t. sum w = 1, sum w x = c  =>  w = 1/n + d S^-1 (c - mean)
    w = 1.0 / len(idx) + d @ np.linalg.solve(d.T @ d, c - x.mean(0))
    return idx, w


def _build(template: Template) -> _Rig:
    t = template
    artist = t.template_wrap("male")
    parts, get = _bone_parts(t)
    # joints: regressors on the artist's cut wrap, so the artist's centres are reproduced
    cut = artist[t.cut_to_full]
    tree = cKDTree(cut)
    joints = tuple(_regressor(cut, tree, c) for c in _joint_centres(get))

    # arm segmentation by nearest bone of each artist-wrap vertex (skin shares the numbering)
    names = list(parts)
    arm_part = np.repeat([any(b in n for b in _ARM_BONES) for n in names],
                         [len(parts[n]) for n in names])
    arm = arm_part[cKDTree(np.concatenate([parts[n] for n in names])).query(artist)[1]]
    arm[t.hands] = True
    faces = t.skin_faces
    e = faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    keep = ~arm[e].any(1)
    g = sp.coo_matrix((np.ones(keep.sum()), tuple(e[keep].T)), shape=(N_SKIN, N_SKIN))
    lab = connected_components(g, directed=False)[1]
    lab[arm] = -1
    torso = lab == np.bincount(lab[lab >= 0]).argmax()
    head = np.zeros(N_SKIN, bool)
    head[t.head] = True
    tfaces = faces[torso[faces].all(1) & ~head[faces].any(1)]

    # landmark levels on the mean skin; bone landmarks via the artist-wrap ring at their height
    y_art, y = artist[:, 1], t.mean_skin[:, 1]
    carry = lambda h: y[torso & (np.abs(y_art - h) < _RING)].mean()  # noqa: E731
    coxae = get("os_coxae_left", "os_coxae_right")
    ribs = get("rib_7_to_10_left", "rib_7_to_10_right")
    border = np.unique(e[arm[e[:, 0]] != arm[e[:, 1]]])
    border = border[torso[border]]
    levels = {
        "xiphoid": carry(get("sternum")[:, 1].min()),
        "lowest_rib": carry(ribs[:, 1].min()),
        "iliac_crest": carry(coxae[:, 1].max()),
        "pubis": carry(coxae[np.abs(coxae[:, 0]) < 0.01, 1].max()),
        "ischium": carry(coxae[:, 1].min()),
        # armpit: mean of the two sides' lowest torso vertex bordering the arm
        "armpit": np.mean([y[border[np.sign(t.mean_skin[border, 0]) == side]].min()
                           for side in (-1, 1)]),
    }

    def ring(level):
        for tol in _RING * np.array([1, 2, 4, 8]):
            idx = np.flatnonzero(torso & (np.abs(y - level) < tol))
            if len(idx) >= 20:
                return idx
        raise TemplateNotFoundError(f"no torso vertices at level {level:.3f} m of the mean skin")

    rings = tuple((ring(levels[lo]), ring(levels[hi])) for _, lo, hi, _ in _BANDS)
    steps = tuple(max(4, int(np.ceil((levels[hi] - levels[lo]) / _COARSE)))
                  for _, lo, hi, _ in _BANDS)
    bottom = min(levels[lo] for _, lo, _, _ in _BANDS) - _MARGIN
    top = max(levels[hi] for _, _, hi, _ in _BANDS) + _MARGIN
    te = np.unique(np.sort(tfaces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1), axis=0)
    ylo, yhi = y[te].min(1), y[te].max(1)
    te = te[(yhi >= bottom) & (ylo <= top)]
    edges = te[np.argsort(y[te].min(1), kind="stable")]
    # pad to whole blocks with copies of the last edge (a repeated point changes no hull)
    edges = np.concatenate([edges, np.repeat(edges[-1:], -len(edges) % _BLOCK, axis=0)])
    return _Rig(joints, rings, steps, edges, levels)


# ------------------------------------------------------------------------------------------
# skeleton lengths


def _lengths(j, norm):
    """(torso, arm, leg) from joint centres (B, J, 3); ``norm`` reduces the last axis."""
    k = {n: i for i, n in enumerate(_JOINTS)}
    d = lambda a, b: norm(j[:, k[a]] - j[:, k[b]])  # noqa: E731
    arm = sum(d(f"shoulder_{s}", f"elbow_{s}") + d(f"elbow_{s}", f"wrist_{s}") for s in _SIDES)
    leg = sum(d(f"hip_{s}", f"knee_{s}") + d(f"knee_{s}", f"ankle_{s}") for s in _SIDES)
    torso = norm(j[:, k["neck"]] - (j[:, k["hip_left"]] + j[:, k["hip_right"]]) / 2)
    return torso, arm / 2, leg / 2


def _wrap_lengths(wraps: np.ndarray, rig: _Rig) -> np.ndarray:
    """(B, 3) lengths of validated wraps (B, 13391, 3)."""
    j = np.stack([np.einsum("bnc,n->bc", wraps[:, idx], w) for idx, w in rig.joints], axis=1)
    return np.stack(_lengths(j, lambda v: np.linalg.norm(v, axis=-1)), axis=1)


def wrap_lengths_torch(wraps, template: Template | None = None):
    """Differentiable (B, 3) ``(torso_length, arm_length, leg_length)`` of wraps (B, 13391, 3).

    Same definition as :func:`measure_wrap`; runs on the tensor's device and dtype.
    """
    import torch

    shape = tuple(getattr(wraps, "shape", ()))
    if not isinstance(wraps, torch.Tensor) or len(shape) != 3 or shape[1:] != (N_WRAP, 3):
        raise InvalidInputError(f"wraps must be a tensor of shape (B, {N_WRAP}, 3), got {shape}")
    if not torch.isfinite(wraps).all():
        raise InvalidInputError("wraps contain NaN or infinite coordinates")
    rig = _rig(template or load_template())
    j = torch.stack([
        (wraps[:, torch.as_tensor(idx, device=wraps.device)]
         * torch.as_tensor(w, dtype=wraps.dtype, device=wraps.device)[:, None]).sum(1)
        for idx, w in rig.joints], dim=1)
    return torch.stack(_lengths(j, lambda v: torch.linalg.vector_norm(v, dim=-1)), dim=1)


# ------------------------------------------------------------------------------------------
# skin girths


class _Sections:
    """Horizontal sections of a chunk of skins (b, 23752, 3) through the torso edges.

    Edges are sorted by their lower end on the mean; per body, the prefix maximum of the upper
    ends and the suffix minimum of the lower ends bound the run of edges a plane can cut, so
    each section looks at a short contiguous window, found by binary search, yet is exact.
    """

    def __init__(self, skins: np.ndarray, edges: np.ndarray):
        flat = skins.reshape(len(skins), -1)
        # one gather per end point: (b, 3, E) = x, y, z of each edge's end, kept flat
        a = np.take(flat, 3 * edges[:, 0] + np.arange(3)[:, None], axis=1)
        b = np.take(flat, 3 * edges[:, 1] + np.arange(3)[:, None], axis=1)
        self.n, self.m = len(a), a.shape[2]
        lo, hi = np.minimum(a[:, 1], b[:, 1]), np.maximum(a[:, 1], b[:, 1])
        self.ymin, self.ymax = float(lo.min()), float(hi.max())
        # per block of _BLOCK edges, the prefix max of the upper ends and the suffix min of the
        # lower ends; rows offset so that the flattened monotone rows stay globally sorted
        self.off = (np.arange(self.n) * (self.ymax - self.ymin + 1.0))[:, None]
        blocks = (self.n, self.m // _BLOCK, _BLOCK)
        self.pmax = (np.maximum.accumulate(hi.reshape(blocks).max(-1), axis=1) + self.off).ravel()
        smin = np.minimum.accumulate(lo.reshape(blocks).min(-1)[:, ::-1], axis=1)[:, ::-1]
        self.smin = (smin + self.off).ravel()
        self.a, self.b = a.ravel(), b.ravel()

    def cut(self, lev: np.ndarray, need_x: bool = True):
        """Section points x, z and validity ``ok``, each (b, L, W), at levels ``lev`` (b, L).

        Blocks before the first whose prefix max exceeds the level, and from the first whose
        suffix min exceeds it, cannot be cut; the window in between is tested exactly.
        """
        q = np.clip(lev, self.ymin, self.ymax) + self.off
        nb = self.m // _BLOCK
        row = (np.arange(self.n) * nb)[:, None]
        i0 = np.searchsorted(self.pmax, (q - 1e-9).ravel(), "right").reshape(q.shape) - row
        i1 = np.searchsorted(self.smin, (q + 1e-9).ravel(), "right").reshape(q.shape) - row
        w = max(int((i1 - i0).max()), 1) * _BLOCK
        idx = (np.minimum(i0[..., None] * _BLOCK + np.arange(w), self.m - 1)
               + (np.arange(self.n) * 3 * self.m)[:, None, None])      # x of edge; +m: y, +2m: z
        ya, yb = self.a[idx + self.m], self.b[idx + self.m]
        lv = lev[..., None]
        ok = (ya <= lv) != (yb <= lv)      # half-open: each closed loop is cut once per edge
        t = np.where(ok, (lv - ya) / np.where(ok, yb - ya, 1.0), 0.0)
        za = self.a[idx + 2 * self.m]
        z = za + t * (self.b[idx + 2 * self.m] - za)
        if not need_x:
            return None, z, ok
        xa = self.a[idx]
        return xa + t * (self.b[idx] - xa), z, ok


def _perimeter(x, z, ok, k: int, polygon: bool):
    """Convex-hull perimeter (...,) of the valid points of each section (..., W).

    Support points in ``k`` directions: ``polygon`` sums the polygon through the extreme
    points (the hull minus vertices with an exterior angle < 2 pi / k: a lower bound, within
    ~5e-6 relative for k = 256); otherwise the circumscribed k-gon, 2 tan(pi/k) sum h (an
    upper bound, smooth in the points: for the search). NaN where a section is empty.
    """
    n = ok.sum(-1)
    order = np.argsort(~ok, axis=-1, kind="stable")[..., :max(int(n.max()), 1)]
    px, pz = np.take_along_axis(x, order, -1), np.take_along_axis(z, order, -1)
    first = np.take_along_axis(ok, order, -1)
    px, pz = np.where(first, px, px[..., :1]), np.where(first, pz, pz[..., :1])
    th = 2 * np.pi * (np.arange(k) + 0.5) / k
    proj = np.stack([np.cos(th), np.sin(th)], 1) @ np.stack([px, pz], -2)  # (..., k, N)
    if polygon:
        i = proj.argmax(-1)
        qx, qz = np.take_along_axis(px, i, -1), np.take_along_axis(pz, i, -1)
        per = np.hypot(qx - np.roll(qx, 1, -1), qz - np.roll(qz, 1, -1)).sum(-1)
    else:
        per = 2 * np.tan(np.pi / k) * proj.max(-1).sum(-1)
    return np.where(n > 0, per, np.nan)


def _score(sec: _Sections, lev: np.ndarray, kind: str) -> np.ndarray:
    """(b, L) value to maximise at each level; -inf where the section is empty."""
    x, z, ok = sec.cut(lev, need_x=kind == "girth")
    if kind == "front":
        return np.where(ok, z, -np.inf).max(-1)
    if kind == "back":
        return np.where(ok, -z, -np.inf).max(-1)
    return np.nan_to_num(-_perimeter(x, z, ok, _K_PROFILE, False), nan=-np.inf)


def _best_level(sec: _Sections, lo, hi, axis, steps: int, kind: str, name: str) -> np.ndarray:
    """(b,) level of the band optimum: a coarse grid, then a fine grid around its best node.

    The waist (a minimum of the girth, so insensitive to small level errors) takes the 3-point
    parabola through the best fine node. A protrusion's girth is not stationary at its level,
    and the maximum of one section is noisy, so its level is the vertex of a tapered
    least-squares parabola through the fine samples within 3 coarse steps.
    """
    span = (hi - lo)[:, None]
    tc = np.linspace(0.0, 1.0, steps + 1)
    sc = _score(sec, lo[:, None] + tc * span, kind)
    if not np.isfinite(sc).any(1).all():
        raise InvalidInputError(f"the skin has no torso cross-section in the {name} band")
    if kind != "girth":
        # protrusion from the torso axis (z of the two rings' centroids, (b, 2)): a posture
        # lean z + a y moves the axis alike and leaves the level alone
        sign = 1.0 if kind == "front" else -1.0
        base = lambda tau: sign * (axis[:, :1] + tau * (axis[:, 1:] - axis[:, :1]))  # noqa: E731
        sc = sc - base(tc)
    h, n = 1.0 / (steps * _FINE), _FINE * (1 if kind == "girth" else 3)
    u = np.arange(-n, n + 1.0)                     # fine offsets from the best coarse node
    t0 = tc[sc.argmax(1)]
    tf = t0[:, None] + h * u
    inside = (tf > -1e-9) & (tf < 1 + 1e-9)
    sf = np.where(inside, _score(sec, lo[:, None] + np.clip(tf, 0.0, 1.0) * span, kind), -np.inf)
    if kind != "girth":
        sf = sf - base(tf)
    r, k = np.arange(len(sf)), sf.argmax(1)
    good = np.isfinite(sf)
    if kind == "girth":
        s0, sm, sp_ = sf[r, k], sf[r, np.maximum(k - 1, 0)], sf[r, np.minimum(k + 1, 2 * n)]
        den = sm - 2 * s0 + sp_
        ok = (k > 0) & (k < 2 * n) & np.isfinite(den) & (den < 0)
        with np.errstate(invalid="ignore", divide="ignore"):
            off = np.where(ok, 0.5 * (sm - sp_) / np.where(ok, den, -1.0), 0.0)
        best = u[k] + np.clip(off, -0.5, 0.5)
    else:
        wgt = np.where(good, 1.0 - (u / (n + 1)) ** 2, 0.0)
        val = np.where(good, sf - sf[r, k][:, None], 0.0)    # centred: better conditioned
        basis = np.stack([np.ones_like(u), u, u * u], 1)                  # (J, 3)
        gram = np.einsum("bj,jp,jq->bpq", wgt, basis, basis) + 1e-9 * np.eye(3)
        rhs = np.einsum("bj,jp,bj->bp", wgt, basis, val)[..., None]
        c = np.linalg.solve(gram, rhs)[..., 0]
        concave = c[:, 2] < 0                  # else (flat or noisy) keep the best fine node
        vertex = np.where(concave, -c[:, 1] / (2 * np.where(concave, c[:, 2], -1.0)), u[k])
        umin = np.where(good, u, np.inf).min(1)
        umax = np.where(good, u, -np.inf).max(1)
        best = np.clip(vertex, umin, umax)
    return lo + (t0 + best * h) * (hi - lo)


def _skin_girths(skins: np.ndarray, rig: _Rig) -> np.ndarray:
    """(B, 4) girths of validated skins (B, 23752, 3)."""
    out = np.empty((len(skins), len(_BANDS)))
    for s in range(0, len(skins), _CHUNK):
        sk = skins[s:s + _CHUNK]
        sec = _Sections(sk, rig.edges)
        lev = np.stack([
            _best_level(sec, sk[:, lo, 1].mean(1), sk[:, hi, 1].mean(1),
                        np.stack([sk[:, lo, 2].mean(1), sk[:, hi, 2].mean(1)], 1), n, kind, name)
            for (name, _, _, kind), (lo, hi), n in zip(_BANDS, rig.rings, rig.steps)], axis=1)
        out[s:s + _CHUNK] = _perimeter(*sec.cut(lev), _K_GIRTH, True)
    return out


# ------------------------------------------------------------------------------------------
# public API


def _check_batch(name: str, x, n: int) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 3 or x.shape[1:] != (n, 3) or len(x) == 0:
        raise InvalidInputError(f"{name} must have shape (B, {n}, 3) with B >= 1, got {x.shape}")
    if not np.isfinite(x).all():
        bad = int((~np.isfinite(x)).any(axis=(1, 2)).sum())
        raise InvalidInputError(f"{name} contain NaN or infinite coordinates ({bad} bodies)")
    return x


def measure_batch(wraps=None, skins=None, template: Template | None = None) -> dict:
    """Measurements of B bodies: name -> (B,) array in metres, in :data:`MEASUREMENTS` order.

    ``wraps`` (B, 13391, 3) cut skeleton wraps give the lengths, ``skins`` (B, 23752, 3) the
    girths; either may be None (its keys are then absent), not both.
    """
    if wraps is None and skins is None:
        raise InvalidInputError("measure_batch needs wraps, skins or both")
    rig = _rig(template or load_template())
    out = {}
    if wraps is not None:
        wraps = _check_batch("skeleton wraps", wraps, N_WRAP)
        out.update(zip(WRAP_MEASUREMENTS, _wrap_lengths(wraps, rig).T))
    if skins is not None:
        skins = _check_batch("skins", skins, N_SKIN)
        if wraps is not None and len(wraps) != len(skins):
            raise InvalidInputError(f"{len(wraps)} wraps but {len(skins)} skins")
        out.update(zip(SKIN_MEASUREMENTS, _skin_girths(skins, rig).T))
    return out


def torso_girths_at(skins, levels, template: Template | None = None) -> np.ndarray:
    """(B, L) girths (m) of the torso sections of skins (B, 23752, 3) at heights ``levels``
    (B, L): the convex-hull perimeter of the torso (arms, hands and head removed) cut by the
    plane y = level, as the four girths take it; NaN where the plane misses the torso's edges
    (kept within 10 cm of the chest-to-hip bands on the mean)."""
    rig = _rig(template or load_template())
    skins = _check_batch("skins", skins, N_SKIN)
    levels = np.asarray(levels, dtype=np.float64).reshape(len(skins), -1)
    out = np.empty(levels.shape)
    for s in range(0, len(skins), _CHUNK):
        sec = _Sections(skins[s:s + _CHUNK], rig.edges)
        out[s:s + _CHUNK] = _perimeter(*sec.cut(levels[s:s + _CHUNK]), _K_GIRTH, True)
    return out


def _single(batch: dict) -> dict:
    return {k: float(v[0]) for k, v in batch.items()}


def measure_wrap(wrap, template: Template | None = None) -> dict:
    """``torso_length``, ``arm_length``, ``leg_length`` (m) of a cut wrap (13391, 3)."""
    wrap = check_points("skeleton wrap", wrap, N_WRAP)
    return _single(measure_batch(wrap[None], None, template))


def measure_skin(skin, template: Template | None = None) -> dict:
    """``chest``, ``waist``, ``abdomen``, ``hip`` girths (m) of a skin (23752, 3)."""
    return _single(measure_batch(None, check_points("skin", skin, N_SKIN)[None], template))


def measure(layers: Layers, template: Template | None = None) -> dict:
    """All seven measurements (m) of a body, keys in :data:`MEASUREMENTS` order."""
    if not isinstance(layers, Layers):
        raise InvalidInputError(f"measure() takes a Layers, got {type(layers).__name__} "
                                "(use measure_wrap / measure_skin for single arrays)")
    wrap = check_points("skeleton wrap", layers.wrap, N_WRAP)
    skin = check_points("skin", layers.skin, N_SKIN)
    return _single(measure_batch(wrap[None], skin[None], template))


def format_table(before: dict, after: dict | None = None) -> str:
    """Plain-text table in millimetres: name, before (and after, delta when ``after`` given)."""
    names = [n for n in MEASUREMENTS if n in before] + [n for n in before if n not in MEASUREMENTS]
    if after is not None:
        names += [n for n in after if n not in names]
    head = f"{'measurement':<14}{'before mm':>11}"
    if after is not None:
        head += f"{'after mm':>11}{'delta mm':>11}"
    lines = [head, "-" * len(head)]
    fmt = lambda v, sign="": "-" if v is None else f"{1000 * v:{sign}.1f}"  # noqa: E731
    for n in names:
        b = before.get(n)
        row = f"{n:<14}{fmt(b):>11}"
        if after is not None:
            a = after.get(n)
            row += f"{fmt(a):>11}{fmt(None if a is None or b is None else a - b, '+'):>11}"
        lines.append(row)
    return "\n".join(lines)
