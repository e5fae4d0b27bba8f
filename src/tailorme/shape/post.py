"""Post-processing of decoded layers (paper section 5): face symmetry, smoothing, bones.

* :func:`symmetrize_face`: y-coordinates of left/right head vertex pairs pulled together,
  y_i' = a y_i + (1 - a) y_j with the paper's a = 3/4 (the viewer uses 5/8: ``a=0.625``).
* :func:`smooth_skin`: one explicit uniform-Laplacian step (paper: "one explicit smoothing
  step"), x_i += 0.5 (mean of neighbours - x_i), with E and the armpit band locked.
* :class:`BoneEmbedding`: the high-resolution bones carried by a triharmonic RBF warp whose
  centres sit on the template's full skeleton wrap (paper 5.3); the system depends on the
  template only and is factorised once, each new wrap costs one back-substitution.

Collision resolution (5.2) lives in :mod:`tailorme.core.collision`; :class:`PostProcessor` runs the
whole chain (symmetrise, stitch the scan's head, smooth, resolve, count, embed the bones).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from ..core.collision import CollisionConfig
from ..core.layers import Layers, check_points
from ..core.template import N_SKIN, Template
from ..mesh.geometry import uniform_laplacian
from ..mesh.rbf import fps_warp

#: Paper's face-symmetry blend (reference viewer: 0.625).
FACE_BLEND = 0.75


def symmetrize_face(skin: np.ndarray, template: Template, blend: float = FACE_BLEND) -> np.ndarray:
    """(23752, 3) skin whose head pairs (i, j) get y_i' = blend y_i + (1 - blend) y_j."""
    skin = check_points("skin", skin, N_SKIN).copy()
    i, j = template.mirror_pairs[template.mirror_pairs[:, 0] != template.mirror_pairs[:, 1]].T
    yi, yj = skin[i, 1].copy(), skin[j, 1].copy()
    skin[i, 1] = blend * yi + (1.0 - blend) * yj
    skin[j, 1] = blend * yj + (1.0 - blend) * yi
    return skin


def smooth_skin(skin: np.ndarray, template: Template, step: float = 0.5) -> np.ndarray:
    """One explicit uniform-Laplacian smoothing step on the skin; ``template.locked`` fixed."""
    skin = check_points("skin", skin, N_SKIN)
    lap = template.derived(("post", "uniform_laplacian"),
                           lambda: uniform_laplacian(template.skin_faces, N_SKIN))
    delta = lap @ skin
    delta[template.locked] = 0.0
    return skin + step * delta


class BoneEmbedding:
    """Warp the template's high-resolution bones into a new skeleton wrap (paper 5.3).

    Parameters
    ----------
    template : supplies the bones (male; the female bones were never published, so the
        female pipeline warps the male bones with the female template wrap as centres)
    sex : whose template full wrap holds the centres' rest positions
    n_centres : farthest-point centres on the full wrap, the mouth excluded, the first half
        on the head as the viewer does (viewer: 7726; fewer keep the dense LU cheap)
    """

    def __init__(self, template: Template, sex: str = "male", n_centres: int = 3000):
        self.template = template
        self.rest = template.template_wrap(sex)
        allowed = np.setdiff1d(np.arange(N_SKIN), template.mouth)
        head = np.setdiff1d(template.head, template.mouth)
        n_head = min(len(head), n_centres // 2)
        self.centres, self.warp = fps_warp(self.rest, [(head, n_head),
                                                       (allowed, n_centres - n_head)])

    def __call__(self, layers: Layers, shrink: bool = True) -> np.ndarray:
        """(36860, 3) bone vertices for ``layers`` (its full wrap, E from the skin)."""
        full = layers.full_wrap(self.template, shrink=shrink)
        bones = self.template.bones.vertices
        disp = full[self.centres] - self.rest[self.centres]
        return bones + self.warp.displacement(bones, disp)


SIDES = ("wrap", "skin", "none")
#: The resolver settings of the chain: the paper's, stopping as soon as nothing crosses.
POST_COLLISION = CollisionConfig(settle=False)


def clamp_wrap_inside(skin: np.ndarray, wrap: np.ndarray, template: Template,
                      margin: float = 0.0025, rounds: int = 5) -> tuple[np.ndarray, int]:
    """Last resort after the resolve: every wrap vertex of a crossing triangle or outside
    the skin is projected to ``margin`` beneath the plane of its nearest skin face.

    Returns the cut wrap (13391, 3) and the number of vertices moved (0 when nothing crossed).
    """
    from ..core.collision import NEAREST_K, find_intersections, wrap_outside_skin
    from ..mesh.closest import NearestFaces
    from ..mesh.geometry import face_normals

    wrap, moved, t = np.array(wrap, dtype=np.float64), 0, template
    for _ in range(rounds):
        pairs = find_intersections(skin, wrap, t)
        bad = np.union1d(np.unique(t.wrap_faces[pairs[:, 1]]), wrap_outside_skin(skin, wrap, t))
        if not len(bad):
            break
        f = NearestFaces(skin, t.skin_faces, k=NEAREST_K).closest(wrap[bad])[0]
        n = face_normals(skin, t.skin_faces)[f]
        depth = np.sum((wrap[bad] - skin[t.skin_faces[f, 0]]) * n, axis=1)
        go = depth > -margin
        wrap[bad[go]] -= (depth[go] + margin)[:, None] * n[go]
        moved += int(go.sum())
    return wrap, moved


@dataclass(frozen=True)
class PostConfig:
    """Settings of :class:`PostProcessor`.

    ``resolve``: ``"wrap"`` moves the wrap beneath the fixed skin (paper 5.2, used after a
    fit or a skeleton edit); ``"skin"`` keeps the wrap and moves the skin (the symmetric mode,
    for soft tissue edited over a fixed skeleton; the viewer lacks it); ``"none"``.
    ``collision``: every option of the resolver (:class:`~tailorme.core.collision.CollisionConfig`,
    ``mode`` ``"paper"`` or ``"viewer"``). By default ``settle=False``: the resolve stops as soon
    as nothing crosses, as the paper's does (4-6 outer iterations on fits of the open
    population, 0.5-0.8 s); the population build settles the colliding vertices to the full
    2.5 mm depth instead (13-17 iterations, 1.5-1.9 s).
    ``fallback``: a resolve that leaves crossings gets a second, wrap-side round, then a clamp
    of the wrap vertices still crossing.
    """

    face_blend: float = FACE_BLEND
    smooth: bool = True
    resolve: str = "wrap"
    collision: CollisionConfig = POST_COLLISION
    shrink: bool = True
    bones: bool = True
    bone_centres: int = 3000
    fallback: bool = True

    def __post_init__(self):
        if self.resolve not in SIDES:
            raise ValueError(f"unknown resolve side {self.resolve!r} (use {', '.join(SIDES)})")
        if not isinstance(self.collision, CollisionConfig):
            raise TypeError("collision must be a CollisionConfig")

    @property
    def collision_mode(self) -> str:
        """The resolver's mode, ``"paper"`` or ``"viewer"`` (``collision.mode``)."""
        return self.collision.mode


@dataclass(frozen=True, eq=False)
class PostResult:
    """Post-processed ``layers``, the ``full_wrap`` (23752, 3), ``bones`` (36860, 3) or None,
    the two independent checks after the chain and the time per step (seconds).

    ``seconds`` keys: symmetrize (with the head stitch), smooth, resolve, shrink, bones,
    check."""

    layers: Layers
    full_wrap: np.ndarray
    bones: np.ndarray | None
    intersections: int        # skin/wrap triangle pairs (grid + exact test)
    wrap_outside: int         # wrap vertices outside the skin (winding number)
    report: object | None     # the CollisionReport of the resolve
    fallback_report: object | None = None  # the second round, when the first left crossings
    clamped: int = 0          # wrap vertices moved by the last-resort clamp
    seconds: dict = field(default_factory=dict)


def _crossing(report) -> bool:
    return bool(report.final_intersections or report.final_outside)


class PostProcessor:
    """The post-processing chain of paper section 5, operators built once per template/sex."""

    def __init__(self, template: Template, sex: str = "female", config: PostConfig | None = None):
        self.template, self.sex, self.config = template, sex, config or PostConfig()
        self._resolver = self._bones = self._stitcher = None

    @property
    def resolver(self):
        if self._resolver is None:
            from ..core.collision import CollisionResolver

            self._resolver = CollisionResolver(self.template, self.config.collision)
        return self._resolver

    @property
    def bone_embedding(self) -> BoneEmbedding:
        if self._bones is None:
            self._bones = BoneEmbedding(self.template, self.sex, self.config.bone_centres)
        return self._bones

    @property
    def stitcher(self):
        if self._stitcher is None:
            from ..population.stitch import DifferentialStitcher

            self._stitcher = DifferentialStitcher(self.template, self.template.head)
        return self._stitcher

    def warm(self) -> "PostProcessor":
        """Build every operator now (factorisations), so that calls time only the work."""
        _ = self.resolver, self.stitcher
        if self.config.bones:
            _ = self.bone_embedding
        return self

    def __call__(self, layers: Layers, scan: np.ndarray | None = None,
                 resolve: str | None = None) -> PostResult:
        """Post-process ``layers``; ``scan`` (23752, 3): stitch its head back (delta mode)."""
        from ..core.collision import count_intersections, wrap_outside_skin

        cfg, t = self.config, self.template
        side = resolve or cfg.resolve
        if side not in SIDES:
            raise ValueError(f"unknown resolve side {side!r} (use {', '.join(SIDES)})")
        secs, clock = {}, time.perf_counter()

        def lap(name):
            nonlocal clock
            now = time.perf_counter()
            secs[name] = now - clock
            clock = now

        skin = symmetrize_face(layers.skin, t, cfg.face_blend)
        if scan is not None:
            skin = self.stitcher(skin, scan)
        lap("symmetrize")
        if cfg.smooth:
            skin = smooth_skin(skin, t)
        lap("smooth")
        wrap, report, fb, clamped = layers.wrap, None, None, 0
        if side != "none":
            s1, w1, report = self._resolve(side, skin, wrap)
            if cfg.fallback and _crossing(report):
                # the wrap side is the robust one: a skin-side resolve that failed is
                # dropped and the wrap resolved instead; then a clamp as the last resort
                if side == "wrap":
                    skin, wrap = s1, w1
                skin, wrap, fb = self._resolve("wrap", skin, wrap)
                if _crossing(fb):
                    wrap, clamped = clamp_wrap_inside(skin, wrap, t, self.resolver.margin)
            else:
                skin, wrap = s1, w1
        lap("resolve")
        out = Layers(wrap, skin)
        full = out.full_wrap(t, shrink=cfg.shrink)
        lap("shrink")
        bones = self.bone_embedding(out, shrink=cfg.shrink) if cfg.bones else None
        lap("bones")
        n_int = count_intersections(skin, wrap, t)
        n_out = len(wrap_outside_skin(skin, wrap, t))
        lap("check")
        return PostResult(out, full, bones, n_int, n_out, report, fb, clamped, secs)

    def _resolve(self, side, skin, wrap):
        if side == "wrap":
            wrap, report = self.resolver.resolve_wrap(skin, wrap)
        else:
            skin, report = self.resolver.resolve_skin(skin, wrap)
        return skin, wrap, report
