"""Measurement edits, free-latent edits and delta manipulation of a fitted scan (paper 6.5).

An edit starts from a code z~ (a fit, a sample or any code) and changes

* measurements, as a change in metres (``changes={"waist": -0.05}``) or an absolute value
  (``targets={"waist": 0.80}``). Setting the injected z-score is not enough (the decoder only
  partly follows an injected value), so :class:`Editor` solves for the injected entries until
  the *measured* values of the output layers meet the requests (within ``tol``, 0.5 mm by
  default): Levenberg-Marquardt steps on a finite-difference Jacobian (one batched decode of
  1 + k codes) with Broyden updates, at most ``max_iter`` (15) iterations and
  ``max_seconds``. Measurements not asked for are held at their values before the edit as
  :meth:`Editor.__call__` describes (``hold``), so an arm edit does not drift the legs or
  the waist;
* free latents (``latents={index: value}``), set as given.

Requests are checked against the model's population first (:class:`~tailorme.shape.card.
ModelCard`: changes within +-4 SD, targets within the mean +-4 SD, latents within +-5 SD).
Every option of the editor is a field of :class:`EditConfig`.

With a scan X (the fitted skin), the output skin is the delta manipulation
``X' = X + g_skin(z) - g_skin(z~)`` (paper 6.5, Eq. 11) with the scan's own head stitched back
by differential coordinates (paper 6.5); the wrap is ``g_skel(z)``. Measurements are
taken on these output layers (skin girths on X', lengths on the wrap).

Locality (``local``, on by default, beyond the paper): an arm or girth edit changes the body only
in its region (arms and shoulders; the torso, plus the thighs for the hip), the delta of skin
and wrap fading out over ``falloff`` (8 cm) outside it, so that the decoder's small global response to an
injected value (the legs move when the arms shorten) does not reach the rest of the scan.
Torso and leg lengths move everything above them and are never confined.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from ..cache import cached_arrays
from ..errors import InvalidInputError
from ..core.layers import Layers, check_points
from ..core.measure import measure_batch
from ..core.template import N_SKIN, N_WRAP


DIRECTIONS = ("injected", "conditional")
#: ``hold`` policies of :class:`EditConfig` (see :meth:`Editor.__call__`).
HOLDS = ("auto", "all", "none")

#: Bones whose nearest skin belongs to the region an edit of the measurement may move
#: (``local`` edits). Leg and torso lengths move everything above them, so they are global.
REGION_BONES = {
    "arm_length": ("humerus", "ulna", "radius", "wrist_bones", "metacarpal", "phalanx_hand",
                   "clavicle", "scapula"),
    **{g: ("rib", "sternum", "t1", "t2", "t3", "t4", "t5", "t6", "t7", "t8", "t9", "t10",
           "t11", "t12", "l1", "l2", "l3", "l4", "l5", "sacrum", "os_coxae", "clavicle",
           "scapula") for g in ("chest", "waist", "abdomen")},
    "hip": ("l3", "l4", "l5", "sacrum", "os_coxae", "femur", "t12", "rib_11", "rib_12"),
}
#: Width of the smooth fall-off of a region's weight, metres along the mean skin.
REGION_FALLOFF = 0.08
#: Bones of the arms and legs for :func:`body_regions`; the torso is the rest.
LIMB_BONES = {"arms": ("humerus", "ulna", "radius", "wrist_bones", "metacarpal", "phalanx_hand"),
              "legs": ("femur", "patella", "tibia", "fibula", "foot")}


@dataclass(frozen=True)
class EditConfig:
    """Every option of :class:`Editor` (metres unless said otherwise).

    tol : accuracy of the measured edits
    hold_tol : accuracy of the measurements held
    hold_cap : residual of a held measurement beyond which the solve compresses it
    max_iter : Levenberg-Marquardt / Broyden iterations (the solve's bound)
    max_seconds : wall-clock bound of one solve; :attr:`EditResult.stopped` says which ended it
    fd_step : finite-difference step of the Jacobian, z-score units
    max_step : largest change of a coefficient per iteration, z-score units
    direction : ``"injected"`` (solve for the injected entries only) or ``"conditional"``
        (move along the population regression of the part's code, :meth:`Editor.directions`);
        an injected solve that ends at ``max_iter`` is solved again the conditional way and
        the nearer of the two kept (each solve has ``max_iter`` and ``max_seconds``)
    hold : measurements not asked for that are held: ``"auto"``, ``"all"`` or ``"none"``
        (:meth:`Editor.__call__`)
    local : confine measurement edits to their body region (:func:`region_weights`)
    falloff : width of the region weight's smooth fall-off along the mean skin
    smooth : measure the girths after the post-processing's smoothing step
    stitch_head : stitch the scan's head back onto the edited skin (differential coordinates)
    """

    tol: float = 0.0005
    hold_tol: float = 0.001
    hold_cap: float = 0.004
    max_iter: int = 15
    max_seconds: float = 300.0
    fd_step: float = 0.25
    max_step: float = 4.0
    direction: str = "injected"
    hold: str = "auto"
    local: bool = True
    falloff: float = REGION_FALLOFF
    smooth: bool = True
    stitch_head: bool = True

    def __post_init__(self):
        if self.direction not in DIRECTIONS:
            raise InvalidInputError(f"unknown edit direction {self.direction!r} (use "
                                    f"{' or '.join(DIRECTIONS)})")
        if self.hold not in HOLDS:
            raise InvalidInputError(f"unknown hold policy {self.hold!r} (use "
                                    f"{', '.join(HOLDS)})")
        for name in ("tol", "hold_tol", "hold_cap", "max_seconds", "fd_step", "max_step",
                     "falloff"):
            if not getattr(self, name) > 0:
                raise InvalidInputError(f"EditConfig.{name} must be positive")
        if not 1 <= self.max_iter <= 1000:
            raise InvalidInputError("EditConfig.max_iter must be within 1 .. 1000")


def nearest_bone_part(template) -> np.ndarray:
    """(23752,) index into ``template.bones.parts`` of the bone nearest each vertex of the
    artist's male full wrap (skin numbering): the template's segmentation into bones (on
    disk, keyed by the template: building it took 0.08 s of every fit)."""
    def build():
        from scipy.spatial import cKDTree

        bones = template.bones
        pts, owner = [], []
        for k, (_, f0, f1) in enumerate(bones.parts):
            v = np.unique(bones.faces[f0:f1])
            pts.append(bones.vertices[v])
            owner.append(np.full(len(v), k))
        tree = cKDTree(np.concatenate(pts))
        return {"part": np.concatenate(owner)[tree.query(template.template_wrap("male"))[1]]}

    return template.derived(("edit", "nearest_bone_part"), lambda: cached_arrays(
        "bone_parts", (template.hash, "nearest-bone-part-1"), build, mmap=False)["part"])


def _parts_named(template, prefixes) -> list[int]:
    """Indices of the bone parts whose lower-case name starts with, contains ``_`` + or is one
    of ``prefixes``."""
    part = [p[0].lower() for p in template.bones.parts]
    return [k for k, n in enumerate(part)
            if any(n.startswith(b) or f"_{b}" in n or n == b for b in prefixes)]


def body_regions(template) -> dict[str, np.ndarray]:
    """Skin vertex indices outside E of ``"torso"``, ``"arms"`` and ``"legs"`` (disjoint; by
    the nearest bone, :data:`LIMB_BONES`; the torso holds the rest: spine, ribs, pelvis,
    shoulders and neck)."""
    def build():
        nearest = nearest_bone_part(template)
        out = {}
        rest = ~template.excluded_mask
        for name, bones in LIMB_BONES.items():
            m = rest & np.isin(nearest, _parts_named(template, bones))
            out[name] = np.flatnonzero(m)
            rest = rest & ~m
        return {"torso": np.flatnonzero(rest), **out}

    return template.derived(("edit", "body_regions"), build)


def region_weights(template, names, falloff: float = REGION_FALLOFF) -> np.ndarray | None:
    """(23752,) weight in [0, 1] of the region that edits of ``names`` may move (skin and
    full-wrap numbering): 1 on the skin nearest the measurement's bones (:data:`REGION_BONES`,
    segmentation on the artist's male full wrap), 1 - smoothstep over ``falloff`` outside.
    ``None`` when a name has no region (global edit)."""
    names = sorted(set(names))
    if not names or any(n not in REGION_BONES for n in names):
        return None
    return template.derived(("edit_region", tuple(names), float(falloff)),
                            lambda: _region_weights(template, names, falloff))


def _region_weights(template, names: list[str], falloff: float) -> np.ndarray:
    from ..mesh.geometry import geodesic_distance_to

    allowed = _parts_named(template, [b for name in names for b in REGION_BONES[name]])
    src = np.flatnonzero(np.isin(nearest_bone_part(template), allowed))
    d = geodesic_distance_to(template.mean_skin, template.skin_faces, src, limit=2 * falloff)
    t = np.clip(d / falloff, 0.0, 1.0)
    return 1.0 - t * t * (3.0 - 2.0 * t)


@dataclass(frozen=True)
class EditRequest:
    """What to change: measurement deltas / absolute targets (metres), free latent values."""

    changes: dict = field(default_factory=dict)
    targets: dict = field(default_factory=dict)
    latents: dict = field(default_factory=dict)

    def names(self) -> list[str]:
        return list(dict.fromkeys([*self.changes, *self.targets]))


@dataclass(frozen=True, eq=False)
class EditResult:
    """Edited ``code`` (103,), output ``layers``, measurements before/after (name -> metres).

    ``stopped``: what ended the solve: ``"met"`` (every request within its tolerance),
    ``"iterations"`` (``max_iter`` reached), ``"seconds"`` (``max_seconds`` reached) or
    ``"none"`` (nothing to solve). ``direction``: the code directions of the solve kept."""

    code: np.ndarray
    layers: Layers
    before: dict
    after: dict
    requested: dict       # name -> requested value (metres)
    iterations: int
    seconds: float
    stopped: str = "met"
    direction: str = "injected"  # the directions of the solve kept (see Editor.__call__)

    @property
    def errors_mm(self) -> dict:
        """Requested minus achieved, mm, per edited measurement."""
        return {k: 1000.0 * (self.after[k] - v) for k, v in self.requested.items()}


class Editor:
    """Edits codes of a :class:`~tailorme.shape.model.TailorMe` model (built once per model),
    with the options of an :class:`EditConfig`."""

    def __init__(self, model, config: EditConfig | None = None):
        self.model, self.config = model, config or EditConfig()
        self.template = model.template
        self._stitcher = None

    @property
    def stitcher(self):
        """Head stitcher (scan's head onto the edited body), factorised on first use."""
        if self._stitcher is None:
            from ..population.stitch import DifferentialStitcher  # torch: not for the CLI checks

            self._stitcher = DifferentialStitcher(self.template, self.template.head)
        return self._stitcher

    # layers of codes -------------------------------------------------------------------------
    def outputs(self, codes: np.ndarray, scan=None, base=None, weights=None
                ) -> tuple[np.ndarray, np.ndarray]:
        """Output (wraps (K, 13391, 3), skins (K, 23752, 3)) of K codes: decoded, or the delta
        manipulation of ``scan`` relative to ``base`` = g(z~) (37143, 3) (head not stitched).
        ``weights`` (23752,): the delta of skin and wrap fades out where the weight does."""
        x = self.model.decode(np.atleast_2d(codes)).double().cpu().numpy()
        wraps, skins = x[:, :N_WRAP], x[:, N_WRAP:]
        if weights is not None:
            bw, bs = base[None, :N_WRAP], base[None, N_WRAP:]
            wraps = bw + weights[self.template.cut_to_full][None, :, None] * (wraps - bw)
            skins = bs + weights[None, :, None] * (skins - bs)
        if scan is not None:
            skins = scan[None] + skins - base[None, N_WRAP:]
        return wraps, skins

    def measure(self, wraps, skins) -> np.ndarray:
        """(K, 7) measurements, model order; with ``smooth`` the girths are taken after the
        post-processing's smoothing step (what is exported: the decoder's small bumps would
        otherwise widen the convex-hull girths)."""
        m = measure_output(wraps, skins, self.template, self.config.smooth)
        return self.model.layout.measurement_matrix(m)

    # the edit ------------------------------------------------------------------------------
    def __call__(self, code, request: EditRequest, scan=None, hold_others: bool | None = None,
                 stitch_head: bool | None = None, local: bool | None = None) -> EditResult:
        """Edit ``code`` (103,); ``scan`` (23752, 3): the fitted scan for delta manipulation.

        Every value of ``request`` must lie in the model's ranges
        (:meth:`~tailorme.shape.card.ModelCard.check_request`: changes within +-4 population
        SD, targets within the mean +-4 SD, free latents within +-5 SD of their entry).

        ``hold_others`` (default: the config's ``hold``): ``True`` (``"all"``) keeps every
        measurement not asked for at its value, ``False`` (``"none"``) none; ``None``
        (``"auto"``): the lengths not asked for always (bones do not change with another
        bone), the girths not asked for unless a girth is asked for (girths of one torso move
        together: a 5 cm smaller waist with the abdomen held is not a body), and nothing when
        free latents are set.

        ``local`` (default: the config's): the change is confined to the region of the edited
        measurements (:func:`region_weights`; arms, torso); edits with a global measurement
        (torso or leg length) or free latents are never confined. ``stitch_head`` (default:
        the config's) stitches the scan's head back."""
        t0 = time.perf_counter()
        cfg, model, names = self.config, self.model, self.model.measurements
        if (cfg.direction == "injected" and not model.net.config.inject_measurements
                and (request.changes or request.targets)):
            raise InvalidInputError("this model does not inject its measurements (an "
                                    "ablation): edit it with direction 'conditional'")
        code = np.asarray(code, dtype=np.float64).reshape(-1)
        if code.shape != (model.n_code,) or not np.isfinite(code).all():
            raise InvalidInputError(f"code must hold {model.n_code} finite values")
        model.card.check_request(request)  # names and ranges, before any work
        if scan is not None:
            scan = check_points("scan skin", scan, N_SKIN)
        if hold_others is None and cfg.hold != "auto":
            hold_others = cfg.hold == "all"
        stitch_head = cfg.stitch_head if stitch_head is None else stitch_head
        base = model.decode(code).double().cpu().numpy()[0]
        local = cfg.local if local is None else local
        weights = (region_weights(self.template, request.names(), cfg.falloff)
                   if local and not request.latents else None)
        new = code.copy()
        for idx, v in request.latents.items():
            new[int(idx)] = float(v)
        # the output at z~ itself is g(z~), or the scan (the delta is 0): no decode needed
        w0 = base[None, :N_WRAP]
        s0 = (base[N_WRAP:] if scan is None else scan)[None]
        before = self.measure(w0, s0)[0]
        goal = before.copy()
        requested = {}
        for k, v in request.changes.items():
            goal[names.index(k)] = before[names.index(k)] + float(v)
            requested[k] = goal[names.index(k)]
        for k, v in request.targets.items():
            goal[names.index(k)] = float(v)
            requested[k] = goal[names.index(k)]
        asked = [names.index(k) for k in requested]
        solve = asked + self._held(request, hold_others)
        it, stopped, kind = 0, "none", cfg.direction
        if solve:
            start = None if request.latents else before  # measured at the solve's start
            args = (goal, start, solve, len(asked), scan, base, weights)
            first = self._solve(new, *args)
            if first[2] == "iterations" and kind == "injected":
                # the injected entries alone cannot meet every row (a leg edit's held
                # abdomen, on some bodies): the population's directions get one solve too,
                # and the one that ends nearer its tolerances is kept
                second = self._solve(new, *args, kind="conditional")
                if second[3] < first[3]:
                    first, kind = second, "conditional"
            new, it, stopped, _ = first
        w, s = self.outputs(new, scan, base, weights)
        after = self.measure(w, s)[0]
        skin = s[0]
        if scan is not None and stitch_head:
            skin = self.stitcher(skin, scan)
        return EditResult(new, Layers(w[0], skin), dict(zip(names, before.tolist())),
                          dict(zip(names, after.tolist())),
                          {k: float(v) for k, v in requested.items()}, it,
                          time.perf_counter() - t0, stopped, kind)

    def _held(self, request: EditRequest, hold_others) -> list[int]:
        """Indices of the measurements kept at their values (see :meth:`__call__`)."""
        layout = self.model.layout
        names, asked = layout.measurements, set(request.names())
        free = [i for i, k in enumerate(names) if k not in asked]
        if hold_others is None:  # auto
            if request.latents:
                return []
            girth_asked = any(not layout.is_skeleton_measurement(k) for k in asked)
            return [i for i in free
                    if layout.is_skeleton_measurement(names[i]) or not girth_asked]
        return free if hold_others else []

    def directions(self, kind: str | None = None) -> np.ndarray:
        """(7, 103) code direction of each measurement (row k moves its z-score by 1), of
        ``kind`` (default: the config's ``direction``).

        ``"injected"``: the unit vector of the injected entry. ``"conditional"``: the
        regression of the measurement's part (skeleton or soft tissue) of the code on that
        entry under the model's latent Gaussian, E[code_part | entry + 1] - E[code_part |
        entry], so the free latents move with the measurement as they do across the
        population; the other part of the code is never touched.
        """
        model, layout = self.model, self.model.layout
        _, cov = model.latent_gaussian()
        d = np.zeros((len(layout.measurements), model.n_code))
        for k, name in enumerate(layout.measurements):
            j = layout.slot(name)
            if (kind or self.config.direction) == "conditional":
                part = layout.part(layout.part_of(j))
                d[k, part] = cov[part, j] / cov[j, j]
            d[k, j] = 1.0
        return d

    def _solve(self, code, goal, before, solve, n_asked, scan, base, weights, kind=None):
        """Levenberg-Marquardt / Broyden on the coefficients of the directions of the
        measurements ``solve`` (the first ``n_asked`` requested, the rest held). Held rows
        weigh half, need only ``hold_tol`` and their residuals are compressed beyond
        ``hold_cap`` (``c asinh(r / c)``): the level of a protrusion girth (abdomen) can jump
        between two bumps of a profile, and such a jump must not steer the requested ones.
        Returns the code, the iteration count, what stopped the solve and how far it ended
        from its tolerances (the largest residual over its tolerance: <= 1 is met)."""
        cfg, model, names = self.config, self.model, self.model.measurements
        t_end = time.perf_counter() + cfg.max_seconds
        D = self.directions(kind)[solve]                   # (k, 103)
        std = np.array([model.measurement_std(names[i]) for i in solve])
        k = len(solve)

        row_w = np.where(np.arange(len(solve)) < n_asked, 1.0, 0.5)
        tols = np.where(np.arange(len(solve)) < n_asked, cfg.tol, cfg.hold_tol) * row_w

        held = np.arange(len(solve)) >= n_asked
        c = cfg.hold_cap

        def evaluate(us):  # (n, k) coefficients -> (n, k) weighted residuals
            w, s = self.outputs(code[None] + us @ D, scan, base, weights)
            r = self.measure(w, s)[:, solve] - goal[solve]
            # held rows: c asinh(r / c), linear near 0 and compressing jumps
            return np.where(held, c * np.arcsinh(r / c), r) * row_w

        def jacobian(u, r0):
            r = evaluate(u[None] + cfg.fd_step * np.eye(k))
            return (r - r0).T / cfg.fd_step           # d measurement / d coefficient

        # first guess: the z-score moves by the requested change over the training SD
        if before is None:
            u = -evaluate(np.zeros((1, k)))[0] / row_w / std
        else:  # held rows have goal == before: u = 0 there, as the evaluation would give
            u = (goal[solve] - before[solve]) / std
        r = evaluate(u[None])[0]
        J, fresh, mu, it = jacobian(u, r), True, 1e-3, 1
        stopped = "met"
        while np.any(np.abs(r) >= tols):
            if it >= cfg.max_iter or time.perf_counter() > t_end:
                stopped = "iterations" if it >= cfg.max_iter else "seconds"
                break
            it += 1
            # Levenberg-Marquardt step: damping mu relative to the mean curvature of J^T J
            jtj = J.T @ J
            lam = mu * max(float(np.trace(jtj)) / k, 1e-12)
            step = np.linalg.solve(jtj + lam * np.eye(k), -J.T @ r)
            n = np.linalg.norm(step)
            if n > cfg.max_step:
                step *= cfg.max_step / n
            r_new = evaluate((u + step)[None])[0]
            if np.linalg.norm(r_new) < np.linalg.norm(r):
                # accept; Broyden's rank-one update of J along the step
                J = J + np.outer(r_new - r - J @ step, step) / max(float(step @ step), 1e-12)
                u, r, fresh, mu = u + step, r_new, False, max(mu / 3.0, 1e-6)
            elif not fresh:  # the updated J misled: a finite-difference one here
                J, fresh = jacobian(u, r), True
            else:
                mu *= 10.0
        return code + u @ D, it, stopped, float(np.max(np.abs(r) / tols))


def measure_output(wraps, skins, template, smooth: bool = True) -> dict:
    """Measurements (name -> (K,) m) of output layers (wraps (K, 13391, 3), skins (K, 23752,
    3)); with ``smooth`` the girths are taken after the post-processing's smoothing step (what
    is exported: the decoder's small bumps would otherwise widen the convex-hull girths)."""
    if smooth:
        from .post import smooth_skin

        skins = np.stack([smooth_skin(s, template) for s in skins])
    return measure_batch(wraps, skins, template)


def leg_skin_vertices(template, fraction: float = 0.45) -> np.ndarray:
    """Skin vertices of the legs: outside E, below ``fraction`` of the mean skin's height
    above the floor (knees and thighs; the hands, the only other parts that low in the
    A-pose, are in E). Used to measure the locality of edits (paper Fig. 9)."""
    y = template.mean_skin[:, 1]
    low = y - y.min() < fraction * (y.max() - y.min())
    return np.flatnonzero(low & ~template.excluded_mask)
