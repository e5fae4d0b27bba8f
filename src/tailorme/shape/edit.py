"""Measurement edits, free-latent edits and delta manipulation of a fitted scan (paper 6.4).

An edit starts from a code z~ (a fit, a sample or any code) and changes

* measurements, as a change in metres (``changes={"waist": -0.05}``) or an absolute value
  (``targets={"waist": 0.80}``). Setting the injected z-score is not enough (the decoder only
  partly follows an injected value), so :class:`Editor` solves for the injected entries until
  the *measured* values of the output layers meet the requests (within ``tol``, 0.5 mm by
  default): Levenberg-Marquardt steps on a finite-difference Jacobian (one batched decode of
  1 + k codes) with Broyden updates. Measurements not asked for are held at their values
  before the edit as :meth:`Editor.__call__` describes (``hold_others``), so an arm edit
  does not drift the legs or the waist;
* free latents (``latents={index: value}``), set as given.

With a scan X (the fitted skin), the output skin is the delta manipulation
``X' = X + g_skin(z) - g_skin(z~)`` (paper 6.4) with the scan's own head stitched back by
differential coordinates (reference-viewer.md 5.6); the wrap is ``g_skel(z)``. Measurements are
taken on these output layers (skin girths on X', lengths on the wrap).

Locality (``local``, on by default, beyond the paper): an arm or girth edit changes the body only
in its region (arms and shoulders; the torso, plus the thighs for the hip), the delta of skin
and wrap fading out over 8 cm outside it, so that the decoder's small global response to an
injected value (the legs move when the arms shorten) does not reach the rest of the scan.
Torso and leg lengths move everything above them and are never confined.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from ..errors import InvalidInputError
from ..core.layers import Layers, check_points
from ..core.measure import measure_batch
from ..population.stitch import DifferentialStitcher
from ..core.template import N_SKIN, N_WRAP


DIRECTIONS = ("injected", "conditional")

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


def region_weights(template, names) -> np.ndarray | None:
    """(23752,) weight in [0, 1] of the region that edits of ``names`` may move (skin and
    full-wrap numbering): 1 on the skin nearest the measurement's bones (:data:`REGION_BONES`,
    segmentation on the artist's male full wrap), 1 - smoothstep over ``REGION_FALLOFF``
    outside. ``None`` when a name has no region (global edit)."""
    names = sorted(set(names))
    if not names or any(n not in REGION_BONES for n in names):
        return None
    return template.derived(("edit_region", tuple(names)),
                            lambda: _region_weights(template, names))


def _region_weights(template, names: list[str]) -> np.ndarray:
    from scipy.spatial import cKDTree

    from ..mesh.geometry import geodesic_distance_to

    bones = template.bones
    pts, owner = [], []
    for k, (pname, f0, f1) in enumerate(bones.parts):
        v = np.unique(bones.faces[f0:f1])
        pts.append(bones.vertices[v])
        owner.append(np.full(len(v), k))
    nearest = np.concatenate(owner)[cKDTree(np.concatenate(pts)).query(
        template.template_wrap("male"))[1]]
    part = [p[0].lower() for p in bones.parts]
    allowed = {k for k, n in enumerate(part)
               if any(n.startswith(b) or f"_{b}" in n or n == b
                      for name in names for b in REGION_BONES[name])}
    src = np.flatnonzero(np.isin(nearest, sorted(allowed)))
    d = geodesic_distance_to(template.mean_skin, template.skin_faces, src,
                             limit=2 * REGION_FALLOFF)
    t = np.clip(d / REGION_FALLOFF, 0.0, 1.0)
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
    """Edited ``code`` (103,), output ``layers``, measurements before/after (name -> metres)."""

    code: np.ndarray
    layers: Layers
    before: dict
    after: dict
    requested: dict       # name -> requested value (metres)
    iterations: int
    seconds: float

    @property
    def errors_mm(self) -> dict:
        """Requested minus achieved, mm, per edited measurement."""
        return {k: 1000.0 * (self.after[k] - v) for k, v in self.requested.items()}


def _check_value(name: str, v, absolute: bool) -> float:
    v = float(v)
    if not np.isfinite(v):
        raise InvalidInputError(f"{name}: value must be finite, got {v}")
    if absolute and not 0.05 < v < 3.0:
        raise InvalidInputError(f"{name}: target {v} is not a body measurement in metres "
                                "(expected 0.05 - 3)")
    if not absolute and abs(v) > 1.0:
        raise InvalidInputError(f"{name}: change {v} m is larger than 1 m (give metres, "
                                "e.g. -0.05 for 5 cm less)")
    return v


class Editor:
    """Edits codes of a :class:`~tailorme.shape.model.TailorMe` model (built once per model).

    Parameters
    ----------
    tol : accuracy of the measured edits, metres
    hold_tol : accuracy of the measurements held, metres
    hold_cap : residual of a held measurement beyond which the solve compresses it, metres
    max_iter : Newton/Broyden iterations
    fd_step : finite-difference step of the Jacobian, in z-score units
    max_step : largest change of a coefficient per iteration (z-score units)
    direction : ``"injected"`` (solve for the injected entries only) or ``"conditional"``
        (move along the population regression of the part's code, see :meth:`directions`)
    local : confine measurement edits to their body region (:func:`region_weights`)
    smooth : measure the girths after the post-processing's smoothing step
    """

    def __init__(self, model, tol: float = 0.0005, max_iter: int = 15, fd_step: float = 0.25,
                 max_step: float = 4.0, direction: str = "injected", local: bool = True,
                 hold_tol: float = 0.001, hold_cap: float = 0.004, smooth: bool = True):
        if direction not in DIRECTIONS:
            raise InvalidInputError(f"unknown edit direction {direction!r} (use "
                                    f"{' or '.join(DIRECTIONS)})")
        self.model, self.tol, self.max_iter, self.fd_step = model, tol, max_iter, fd_step
        self.max_step, self.direction, self.local = max_step, direction, local
        self.hold_tol, self.hold_cap, self.smooth = hold_tol, hold_cap, smooth
        self.template = model.template
        self._stitcher = None

    @property
    def stitcher(self) -> DifferentialStitcher:
        """Head stitcher (scan's head onto the edited body), factorised on first use."""
        if self._stitcher is None:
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
        if self.smooth:
            from .post import smooth_skin

            skins = np.stack([smooth_skin(s, self.template) for s in skins])
        m = measure_batch(wraps, skins, self.template)
        return np.stack([np.asarray(m[k], dtype=np.float64) for k in self.model.measurements], 1)

    # the edit ------------------------------------------------------------------------------
    def __call__(self, code, request: EditRequest, scan=None, hold_others: bool | None = None,
                 stitch_head: bool = True, local: bool | None = None) -> EditResult:
        """Edit ``code`` (103,); ``scan`` (23752, 3): the fitted scan for delta manipulation.

        ``hold_others``: ``True`` keeps every measurement not asked for at its value, ``False``
        none; ``None`` (auto): the lengths not asked for always (bones do not change with
        another bone), the girths not asked for unless a girth is asked for (girths of one
        torso move together: a 5 cm smaller waist with the abdomen held is not a body), and
        nothing when free latents are set.

        ``local`` (default: the editor's): the change is confined to the region of the edited
        measurements (:func:`region_weights`; arms, torso); edits with a global measurement
        (torso or leg length) or free latents are never confined."""
        t0 = time.perf_counter()
        model, names = self.model, self.model.measurements
        code = np.asarray(code, dtype=np.float64).reshape(-1)
        if code.shape != (model.n_code,) or not np.isfinite(code).all():
            raise InvalidInputError(f"code must hold {model.n_code} finite values")
        for name in request.names():
            model.slot(name)  # unknown names fail here, before any work
        both = set(request.changes) & set(request.targets)
        if both:
            raise InvalidInputError(f"{', '.join(sorted(both))}: give a change or a target, "
                                    "not both")
        if scan is not None:
            scan = check_points("scan skin", scan, N_SKIN)
        base = model.decode(code).double().cpu().numpy()[0]
        local = self.local if local is None else local
        weights = (region_weights(self.template, request.names())
                   if local and not request.latents else None)
        new = code.copy()
        for idx, v in request.latents.items():
            idx = int(idx)
            if not 0 <= idx < model.n_code:
                raise InvalidInputError(f"latent index {idx} out of range 0..{model.n_code - 1}")
            new[idx] = float(v)
        # the output at z~ itself is g(z~), or the scan (the delta is 0): no decode needed
        w0 = base[None, :N_WRAP]
        s0 = (base[N_WRAP:] if scan is None else scan)[None]
        before = self.measure(w0, s0)[0]
        goal = before.copy()
        requested = {}
        for k, v in request.changes.items():
            goal[names.index(k)] = before[names.index(k)] + _check_value(k, v, False)
            requested[k] = goal[names.index(k)]
        for k, v in request.targets.items():
            goal[names.index(k)] = _check_value(k, v, True)
            requested[k] = goal[names.index(k)]
        asked = [names.index(k) for k in requested]
        solve = asked + self._held(request, hold_others)
        it = 0
        if solve:
            start = None if request.latents else before  # measured at the solve's start
            new, it = self._solve(new, goal, start, solve, len(asked), scan, base, weights)
        w, s = self.outputs(new, scan, base, weights)
        after = self.measure(w, s)[0]
        skin = s[0]
        if scan is not None and stitch_head:
            skin = self.stitcher(skin, scan)
        return EditResult(new, Layers(w[0], skin), dict(zip(names, before.tolist())),
                          dict(zip(names, after.tolist())),
                          {k: float(v) for k, v in requested.items()}, it,
                          time.perf_counter() - t0)

    def _held(self, request: EditRequest, hold_others) -> list[int]:
        """Indices of the measurements kept at their values (see :meth:`__call__`)."""
        names, n_skel = self.model.measurements, self.model.net.config.n_skel_meas
        asked = set(request.names())
        free = [i for i, k in enumerate(names) if k not in asked]
        if hold_others is None:  # auto
            if request.latents:
                return []
            girth_asked = any(names.index(k) >= n_skel for k in asked)
            return [i for i in free if i < n_skel or not girth_asked]
        return free if hold_others else []

    def directions(self) -> np.ndarray:
        """(7, 103) code direction of each measurement (row k moves its z-score by 1).

        ``"injected"``: the unit vector of the injected entry. ``"conditional"``: the
        regression of the measurement's part (skeleton or soft tissue) of the code on that
        entry under the model's latent Gaussian, E[code_part | entry + 1] - E[code_part |
        entry], so the free latents move with the measurement as they do across the
        population; the other part of the code is never touched.
        """
        model, names = self.model, self.model.measurements
        sl = model.layout.slices
        skel = np.r_[sl["z_skel"], sl["m_skel"]]
        soft = np.r_[sl["z_soft"], sl["m_soft"]]
        _, cov = model.latent_gaussian()
        d = np.zeros((len(names), model.n_code))
        for k, name in enumerate(names):
            j = model.slot(name)
            if self.direction == "conditional":
                part = skel if j in skel else soft
                d[k, part] = cov[part, j] / cov[j, j]
            d[k, j] = 1.0
        return d

    def _solve(self, code, goal, before, solve, n_asked, scan, base, weights):
        """Levenberg-Marquardt / Broyden on the coefficients of the directions of the
        measurements ``solve`` (the first ``n_asked`` requested, the rest held). Held rows
        weigh half, need only ``hold_tol`` and their residuals are compressed beyond
        ``hold_cap`` (``c asinh(r / c)``): the level of a protrusion girth (abdomen) can jump
        between two bumps of a profile, and such a jump must not steer the requested ones."""
        model, names = self.model, self.model.measurements
        D = self.directions()[solve]                       # (k, 103)
        std = np.array([model.measurement_std(names[i]) for i in solve])
        k = len(solve)

        row_w = np.where(np.arange(len(solve)) < n_asked, 1.0, 0.5)
        tols = np.where(np.arange(len(solve)) < n_asked, self.tol, self.hold_tol) * row_w

        held = np.arange(len(solve)) >= n_asked
        c = self.hold_cap

        def evaluate(us):  # (n, k) coefficients -> (n, k) weighted residuals
            w, s = self.outputs(code[None] + us @ D, scan, base, weights)
            r = self.measure(w, s)[:, solve] - goal[solve]
            # held rows: c asinh(r / c), linear near 0 and compressing jumps
            return np.where(held, c * np.arcsinh(r / c), r) * row_w

        def jacobian(u, r0):
            r = evaluate(u[None] + self.fd_step * np.eye(k))
            return (r - r0).T / self.fd_step          # d measurement / d coefficient

        # first guess: the z-score moves by the requested change over the training SD
        if before is None:
            u = -evaluate(np.zeros((1, k)))[0] / row_w / std
        else:  # held rows have goal == before: u = 0 there, as the evaluation would give
            u = (goal[solve] - before[solve]) / std
        r = evaluate(u[None])[0]
        J, fresh, mu, it = jacobian(u, r), True, 1e-3, 1
        while np.any(np.abs(r) >= tols) and it < self.max_iter:
            it += 1
            # Levenberg-Marquardt step: damping mu relative to the mean curvature of J^T J
            jtj = J.T @ J
            lam = mu * max(float(np.trace(jtj)) / k, 1e-12)
            step = np.linalg.solve(jtj + lam * np.eye(k), -J.T @ r)
            n = np.linalg.norm(step)
            if n > self.max_step:
                step *= self.max_step / n
            r_new = evaluate((u + step)[None])[0]
            if np.linalg.norm(r_new) < np.linalg.norm(r):
                # accept; Broyden's rank-one update of J along the step
                J = J + np.outer(r_new - r - J @ step, step) / max(float(step @ step), 1e-12)
                u, r, fresh, mu = u + step, r_new, False, max(mu / 3.0, 1e-6)
            elif not fresh:  # the updated J misled: a finite-difference one here
                J, fresh = jacobian(u, r), True
            else:
                mu *= 10.0
        return code + u @ D, it


def leg_skin_vertices(template, fraction: float = 0.45) -> np.ndarray:
    """Skin vertices of the legs: outside E, below ``fraction`` of the mean skin's height
    above the floor (knees and thighs; the hands, the only other parts that low in the
    A-pose, are in E). Used to measure the locality of edits (paper Fig. 9)."""
    y = template.mean_skin[:, 1]
    low = y - y.min() < fraction * (y.max() - y.min())
    return np.flatnonzero(low & ~template.excluded_mask)


def parse_request(changes: dict | None = None, targets: dict | None = None,
                  latents: dict | None = None) -> EditRequest:
    """An :class:`EditRequest` from plain dicts (values as floats)."""
    return EditRequest(dict(changes or {}), dict(targets or {}), dict(latents or {}))
