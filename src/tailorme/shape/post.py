"""Post-processing of decoded layers (paper section 5): face symmetry, smoothing, bones.

* :func:`symmetrize_face`: y-coordinates of left/right head vertex pairs pulled together,
  y_i' = a y_i + (1 - a) y_j with the paper's a = 3/4 (the viewer uses 5/8: ``a=0.625``).
* :func:`smooth_skin`: one explicit uniform-Laplacian step (paper: "one explicit smoothing
  step"), x_i += 0.5 (mean of neighbours - x_i), with E and the armpit band locked.
* :class:`BoneEmbedding`: the high-resolution bones carried by a triharmonic RBF warp whose
  centres sit on the template's full skeleton wrap (paper 5.3); the system depends on the
  template only and is factorised once, each new wrap costs one back-substitution.

Collision resolution (5.2) lives in :mod:`tailorme.core.collision`; :class:`PostProcessor` runs the
whole chain (symmetrise, stitch the scan's head, smooth, resolve, its last resort, lift E
inside, count, embed the bones). The chain ends with no skin/wrap crossing and every vertex
of the full wrap, E included, inside the skin (or on it, where E's shrink is zero), whatever
the decode.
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
                                                       (allowed, n_centres - n_head)],
                                           cache=(template.hash, sex, str(n_centres)))

    def __call__(self, layers: Layers, shrink: bool = True) -> np.ndarray:
        """(36860, 3) bone vertices for ``layers`` (its full wrap, E from the skin)."""
        return self.from_full_wrap(layers.full_wrap(self.template, shrink=shrink))

    def from_full_wrap(self, full: np.ndarray) -> np.ndarray:
        """(36860, 3) bone vertices for a full wrap (23752, 3)."""
        full = check_points("full skeleton wrap", full, N_SKIN)
        bones = self.template.bones.vertices
        disp = full[self.centres] - self.rest[self.centres]
        return bones + self.warp.displacement(bones, disp)


SIDES = ("wrap", "skin", "none")
#: Cycles of the last resort (:meth:`PostProcessor._last_resort`) and how many of them
#: resolve the wrap again after smoothing the skin (the resolve is its costly part).
LAST_RESORT_CYCLES, RESOLVED_CYCLES = 8, 2
#: The resolver settings of the chain (and of an edit's wrap fix): the paper's, stopping as
#: soon as nothing crosses, or once the crossings stall (``CollisionConfig.patience``).
POST_COLLISION = CollisionConfig(settle=False, patience=6)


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
    ``fallback``: a resolve that leaves crossings gets a second, wrap-side round (unless it
    was a wrap-side one that stalled: ``patience`` of the resolver), then the last resort
    (:meth:`PostProcessor._last_resort`: closest-point projection onto the skin's inner offset, the offending region replaced by that offset or shrunk towards a deep
    point, :func:`~tailorme.core.collision.enforce_inside`, and where the skin passes
    through itself the skin smoothed there first), which ends with no crossing and every
    wrap vertex inside; E vertices of the full wrap outside the skin get their shrink
    halved until inside, or are put on the skin
    (:func:`~tailorme.core.collision.lift_excluded_inside`). Both run only where needed.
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

    ``intersections``: crossing (skin face, cut wrap face) pairs; ``wrap_outside``: vertices
    of the full wrap outside the skin, E included (:func:`~tailorme.core.collision.wrap_outside_skin`).
    ``last_resort``: the :class:`~tailorme.core.collision.InsideReport` when the resolve left
    crossings; ``untangled``: skin vertices smoothed by the last resort where the skin passed
    through itself; ``lifted`` / ``on_skin``: E vertices whose shrink was reduced / removed.
    ``seconds`` keys: symmetrize (with the head stitch), smooth, resolve (both rounds),
    last_resort (only where it ran), shrink (with the E lift and its winding numbers), bones,
    check."""

    layers: Layers
    full_wrap: np.ndarray
    bones: np.ndarray | None
    intersections: int        # skin/wrap triangle pairs (grid + exact test)
    wrap_outside: int         # full-wrap vertices outside the skin (winding number)
    report: object | None     # the CollisionReport of the resolve
    #: the second round, when the first left crossings (not after a wrap-side one that stalled)
    fallback_report: object | None = None
    last_resort: object | None = None      # InsideReport, when the second round left some
    untangled: int = 0        # skin vertices smoothed where the skin passed through itself
    lifted: int = 0
    on_skin: int = 0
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
        from ..core.collision import count_intersections, lift_excluded_inside, wrap_outside_skin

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
        wrap, report, fb, last, untangled = layers.wrap, None, None, None, 0
        if side != "none":
            s1, w1, report = self._resolve(side, skin, wrap)
            if cfg.fallback and _crossing(report):
                # the wrap side is the robust one: a skin-side resolve that failed is
                # dropped and the wrap resolved instead (a wrap-side one that stalled would
                # stall again); then the last resort
                if side == "wrap":
                    skin, wrap = s1, w1
                if side != "wrap" or not report.stalled:
                    skin, wrap, fb = self._resolve("wrap", skin, wrap)
                if _crossing(fb or report):
                    lap("resolve")
                    skin, wrap, last, untangled = self._last_resort(skin, wrap)
                    lap("last_resort")
            else:
                skin, wrap = s1, w1
        if "resolve" not in secs:
            lap("resolve")
        out = Layers(wrap, skin)
        full, lifted, on_skin, outside = out.full_wrap(t, shrink=cfg.shrink), 0, 0, None
        if side != "none" and cfg.fallback:  # (its winding numbers are the outside check)
            full, lifted, on_skin, outside = lift_excluded_inside(skin, full, t)
        lap("shrink")
        bones = self.bone_embedding.from_full_wrap(full) if cfg.bones else None
        lap("bones")
        n_int = count_intersections(skin, wrap, t)
        n_out = len(wrap_outside_skin(skin, full, t) if outside is None else outside)
        lap("check")
        return PostResult(out, full, bones, n_int, n_out, report, fb, last, untangled, lifted,
                          on_skin, secs)

    def _last_resort(self, skin, wrap, cycles: int = LAST_RESORT_CYCLES):
        """The wrap moved inside the skin whatever the decode (the fallback of paper 5.2's
        resolve): the local stages of :func:`~tailorme.core.collision.enforce_inside`
        (projection, inner offset). Where they cannot converge (the skin passes through
        itself there, or folds deeper than the wrap can follow) a cycle smooths the skin
        there (:func:`~tailorme.core.collision.untangle_skin`: the pleats near what is still
        wrong, from the second cycle on also the skin faces still crossed), resolves the wrap
        against the mended skin (the first :data:`RESOLVED_CYCLES` cycles: a smooth wrap
        rather than a projected one) and enforces again, the second half of the cycles with
        the shrink stage; at most ``cycles`` cycles.

        Returns (skin, cut wrap, the last :class:`~tailorme.core.collision.InsideReport`,
        skin vertices smoothed)."""
        from ..core.collision import (enforce_inside, find_intersections, untangle_skin,
                                      wrap_outside_skin)

        t, margin, untangled = self.template, self.resolver.margin, 0
        local, full = (3, 12, 0), (3, 12, 24)
        wrap, last = enforce_inside(skin, wrap, t, margin, rounds=local)
        was_full = False
        for k in range(cycles):
            if last.converged:
                break
            pairs = find_intersections(skin, wrap, t)
            near = np.concatenate([skin[t.skin_faces[pairs[:, 0]]].reshape(-1, 3),
                                   wrap[wrap_outside_skin(skin, wrap, t)]])
            skin2, n = untangle_skin(skin, t, near, pairs[:, 0] if k else None)
            if n:
                skin, untangled = skin2, untangled + n
                if k < RESOLVED_CYCLES:
                    wrap = self.resolver.resolve_wrap(skin, wrap)[0]
            elif was_full:  # nothing changed since a full enforce: it would repeat itself
                break
            # the shrink stage where the skin is left as it is, and in the second half
            was_full = not n or 2 * k >= cycles
            wrap, last = enforce_inside(skin, wrap, t, margin, rounds=full if was_full else local)
        return skin, wrap, last, untangled

    def _resolve(self, side, skin, wrap):
        if side == "wrap":
            wrap, report = self.resolver.resolve_wrap(skin, wrap)
        else:
            skin, report = self.resolver.resolve_skin(skin, wrap)
        return skin, wrap, report
