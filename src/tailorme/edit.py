"""Measurement edits, free-latent edits and delta manipulation of a fitted scan (paper 6.4).

An edit starts from a code z~ (a fit, a sample or any code) and changes

* measurements, as a change in metres (``changes={"waist": -0.05}``) or an absolute value
  (``targets={"waist": 0.80}``). Setting the injected z-score is not enough (the decoder only
  approximately reproduces the injected value), so :class:`Editor` solves for the injected
  entries until the *measured* values of the output layers meet the requests (within
  ``tol``, 0.5 mm by default): Newton steps with a finite-difference Jacobian (one batched
  decode of 1 + k codes) and Broyden updates. By default the measurements not asked for are
  held at their values before the edit (``hold_others``), so an arm edit does not drift the
  waist;
* free latents (``latents={index: value}``), set as given (then the other measurements are
  left to the model unless ``hold_others`` is asked for explicitly).

With a scan X (the fitted skin), the output skin is the delta manipulation
``X' = X + g_skin(z) - g_skin(z~)`` (paper 6.4) with the scan's own head stitched back by
differential coordinates (reference-viewer.md 5.6); the wrap is ``g_skel(z)``. Measurements are
taken on these output layers (skin girths on X', lengths on the wrap).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from .errors import InvalidInputError
from .layers import Layers, check_points
from .measure import measure_batch
from .stitch import DifferentialStitcher
from .template import N_SKIN, N_WRAP


DIRECTIONS = ("injected", "conditional")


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
    """Edits codes of a :class:`~tailorme.shape_model.TailorMe` model (built once per model).

    Parameters
    ----------
    tol : accuracy of the measured edits, metres
    max_iter : Newton/Broyden iterations
    fd_step : finite-difference step of the Jacobian, in z-score units
    max_step : largest change of a coefficient per iteration (z-score units)
    direction : ``"injected"`` (solve for the injected entries only) or ``"conditional"``
        (move along the population regression of the part's code, see :meth:`directions`)
    """

    def __init__(self, model, tol: float = 0.0005, max_iter: int = 10, fd_step: float = 0.25,
                 max_step: float = 3.0, direction: str = "injected"):
        if direction not in DIRECTIONS:
            raise InvalidInputError(f"unknown edit direction {direction!r} (use "
                                    f"{' or '.join(DIRECTIONS)})")
        self.model, self.tol, self.max_iter, self.fd_step = model, tol, max_iter, fd_step
        self.max_step, self.direction = max_step, direction
        self.template = model.template
        self._stitcher = None

    @property
    def stitcher(self) -> DifferentialStitcher:
        """Head stitcher (scan's head onto the edited body), factorised on first use."""
        if self._stitcher is None:
            self._stitcher = DifferentialStitcher(self.template, self.template.head)
        return self._stitcher

    # layers of codes -------------------------------------------------------------------------
    def outputs(self, codes: np.ndarray, scan=None, base_skin=None) -> tuple[np.ndarray, np.ndarray]:
        """Output (wraps (K, 13391, 3), skins (K, 23752, 3)) of K codes: decoded, or the delta
        manipulation of ``scan`` relative to ``base_skin`` = g_skin(z~) (head not stitched)."""
        x = self.model.decode(np.atleast_2d(codes)).double().cpu().numpy()
        wraps, skins = x[:, :N_WRAP], x[:, N_WRAP:]
        if scan is not None:
            skins = scan[None] + skins - base_skin[None]
        return wraps, skins

    def measure(self, wraps, skins) -> np.ndarray:
        """(K, 7) measurements, model order."""
        m = measure_batch(wraps, skins, self.template)
        return np.stack([np.asarray(m[k], dtype=np.float64) for k in self.model.measurements], 1)

    # the edit ------------------------------------------------------------------------------
    def __call__(self, code, request: EditRequest, scan=None, hold_others: bool | None = None,
                 stitch_head: bool = True) -> EditResult:
        """Edit ``code`` (103,); ``scan`` (23752, 3): the fitted scan for delta manipulation."""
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
        base_skin = None
        if scan is not None:
            scan = check_points("scan skin", scan, N_SKIN)
            base_skin = self.outputs(code)[1][0]
        new = code.copy()
        for idx, v in request.latents.items():
            idx = int(idx)
            if not 0 <= idx < model.n_code:
                raise InvalidInputError(f"latent index {idx} out of range 0..{model.n_code - 1}")
            new[idx] = float(v)
        w0, s0 = self.outputs(code, scan, base_skin)
        before = self.measure(w0, s0)[0]
        goal = before.copy()
        requested = {}
        for k, v in request.changes.items():
            goal[names.index(k)] = before[names.index(k)] + _check_value(k, v, False)
            requested[k] = goal[names.index(k)]
        for k, v in request.targets.items():
            goal[names.index(k)] = _check_value(k, v, True)
            requested[k] = goal[names.index(k)]
        hold = (not request.latents) if hold_others is None else hold_others
        solve = list(range(len(names))) if hold else [names.index(k) for k in requested]
        it = 0
        if solve:
            new, it = self._solve(new, goal, solve, scan, base_skin)
        w, s = self.outputs(new, scan, base_skin)
        after = self.measure(w, s)[0]
        skin = s[0]
        if scan is not None and stitch_head:
            skin = self.stitcher(skin, scan)
        return EditResult(new, Layers(w[0], skin), dict(zip(names, before.tolist())),
                          dict(zip(names, after.tolist())),
                          {k: float(v) for k, v in requested.items()}, it,
                          time.perf_counter() - t0)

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

    def _solve(self, code, goal, solve, scan, base_skin):
        """Newton / Broyden on the coefficients of the measurements ``solve`` directions."""
        model, names = self.model, self.model.measurements
        D = self.directions()[solve]                       # (k, 103)
        std = np.array([model.measurement_std(names[i]) for i in solve])
        k = len(solve)

        def evaluate(us):  # (n, k) coefficients -> (n, k) residuals
            w, s = self.outputs(code[None] + us @ D, scan, base_skin)
            return self.measure(w, s)[:, solve] - goal[solve]

        def jacobian(u, r0):
            r = evaluate(u[None] + self.fd_step * np.eye(k))
            return (r - r0).T / self.fd_step          # d measurement / d coefficient

        # first guess: the z-score moves by the requested change over the training SD
        u = -evaluate(np.zeros((1, k)))[0] / std
        r = evaluate(u[None])[0]
        J, fresh, mu, it = jacobian(u, r), True, 1e-3, 1
        while np.max(np.abs(r)) >= self.tol and it < self.max_iter:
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
