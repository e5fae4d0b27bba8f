"""Fitting the latent code to a skin and inferring its skeleton wrap (paper section 6.5).

:class:`Fitter` (built once per model, applied to any number of skins, batched) minimises the L1
skin error ``mean |g_skin(z) - X|`` of the decoded sample over the 103-entry code z:

* ``method="paper"``: the paper's procedure (section 6.5: Adam, weight decay 7.5e-5) with the
  settings and stopping rule of the authors' viewer: z0 = 0, Adam lr 0.075, betas (0.5, 0.5),
  coupled weight decay 7.5e-5, at most 100 steps, stop before a step that would follow a relative degradation > 10 %, stop after a step
  whose relative improvement is < 0.15 %; the returned code is one step past the last
  evaluated one (as the viewer returns it). Batched rows stop independently.
* ``method="fast"`` (ours): an amortised start by the trained encoder followed by a few
  refinement steps of the same L1 over the skin outside E (and, for a skin still
  farther than ``extend_above_mm``, up to ``extend_steps`` more; both below). The encoder
  needs both layers: the wrap is first guessed as the skin minus the mean soft-tissue
  offsets (rotated with the local surface normal), the skin girths are measured on the scan
  itself and the lengths on the guessed wrap; the decoded wrap replaces the guess for the
  next encoder pass (6 passes: each also re-centres the scan, see below; on a decoded sample
  moved by the alignment, 3 passes left 5.3 mm outside E, 6 left 4.3 mm at the same fit
  time, since a pass costs no backward); then ``refine_steps`` (8) Adam steps of lr 0.2
  (the viewer's betas and weight decay) and the best evaluated code is kept.

Refinement settings (ours, measured on 8 test subjects of each population, shipped models,
E out of the data term as below; skin outside E / wrap against the truth, mm): the viewer's
lr 0.075 is tuned for the paper's 35 steps from z = 0; from the encoder's start 10 such steps
were still short: 8 steps of lr 0.2 gave female open 3.28 / 3.22 (10 x 0.075 with E at 0.1:
3.47 / 3.86), male open 3.10 / 2.98 (3.23 / 3.13), female real-v2-standing 4.39 / 3.94
(4.44 / 4.04), male real-v2-standing 4.78 / 4.98 (4.81 / 5.07), at about half the fit time
(below); 6 steps lost 0.05-0.08 mm outside E, lr 0.15 / 0.25 were within 0.04 mm.

Extension (ours, fast method): a body far from the population (severe obesity, extreme local
shape) is still improving after the refinement steps (measured when E counted fully:
mostly in E, the head and hands). Rows whose best skin error is above
``extend_above_mm`` (5 mm) take up to ``extend_steps`` (40) more steps from their best code
(fresh Adam moments, the same settings), stopping when no row improved by
``extend_patience_rel`` (0.2 %) in ``extend_patience`` (8) steps; the best code is kept. On
out-of-population bodies with 1 mm noise (``bench/out_of_population.py`` cases, female, shipped
model, fitted as they stand) the skin error over all vertices went 11.04 -> 7.40 mm (every
local change at +-3 SD; outside E 11.23 -> 10.42), 10.94 -> 8.08 mm (BMI 45; 12.98 -> 11.67),
20.39 -> 16.93 mm (arms raised 20 degrees), for 22-38 more steps. Bodies the model spans
(within 5 mm after the refinement) are not affected.

E in the data term (ours, fast method): the paper's L1 counts the vertices of E (head, hands,
toes: about 44 % of the skin) like any other, so a fit trades the body outside E for a better
head and hands, which the outputs never use: the wrap has no E and the scan's own head and
hands are what a fit or an edit returns. The fast method's refinement weights E's vertices by
:data:`FAST_E_WEIGHT` (0: E is left out; ``e_weight`` sets it, 1 is the paper's; the encoder
still reads the whole scan). On 8 test subjects per population (the open-v1 models, on
open-v1 and on real-v2-standing, which they never saw; 10 steps of lr 0.075), weights
1 / 0.1 / 0: skin error outside E female open 3.80 / 3.44 / 3.42 mm, real 5.38 / - / 5.08
(0.25: 5.16); male open 3.58 / 3.23 / 3.24, real 5.33 / 4.81 / 4.77; the inferred wrap
against the truth female open 3.14 / 2.86 / 2.85, real 4.53 / - / 4.26, male open
3.10 / 2.82 / 2.82, real 4.59 / 4.26 / 4.24; the skin error over every vertex (Eq. 10) grows
(female open 3.02 / 3.29 / 3.48, male real 4.11 / 4.24 / 4.52). At weight 0 the decoder
evaluates only the skin rows outside E and the rows of the coarser layers they read
(:meth:`~tailorme.learn.network.TailorMeNet.decode_plan`; the paper's procedure skips the
wrap's rows, an encoder pass E's): a refinement step costs 0.45 of a full decode's forward
and backward on 2 cores. With the settings above the fast fit took 0.5 of the time of
10 x 0.075 with E at 0.1, on 5 female test subjects in one run (2-core CPU).

Translation (ours, ``translate=True``, the default): the decoder places every body where the
population stands, so a scan already aligned to the model frame by Procrustes (turned about
+y and moved centroid onto centroid, :mod:`tailorme.core.align`) can still sit some mm off
where its own decode would stand: a belly or a posture moves the centroid. The L1 loss is
therefore minimised over the code *and* a translation t per scan. For a fixed decode the L1
minimiser over t is the per-axis median of the residual, so t is set to that median (outside
E, whose heads and hands scans often lack) at every step and encoder pass: exact, no extra
parameter, no learning rate. The result is returned in the model's frame: ``target`` is the
scan moved by -t (``translation`` holds t), which is what post-processing and edits use.
On a decoded female sample (seed 2) that the centroid alignment moved by 18 mm, the skin
error was 5.75 mm without it, 3.77 mm with it (3 encoder passes), 3.50 mm for the unmoved body.
An encoder pass takes that median over the 264 skin vertices outside E that hierarchy level 3
keeps (:data:`PASS_LEVEL`; evenly spread), not all 13,391: its decode then evaluates 15,756
level-0 rows instead of 27,066 (7.2 against 10.6 ms on 2 cores; median fast fit of 10
female test subjects 0.224 -> 0.213 s); the refinement still uses every row. Outside E /
wrap against the truth (mm), all rows -> level 3: the 10 female test subjects 3.28 / 2.86 ->
3.21 / 2.75; decoded samples moved by 18 mm (3 per sex) female 3.04 / 3.47 -> 2.82 / 3.16,
male 2.30 / 2.06 -> 2.33 / 2.17; real-v2 skins in their own poses, fitted as they stand
(6 per sex) female 8.36 / 8.34 -> 8.34 / 8.34, male 8.48 / 8.58 -> 8.32 / 8.69.

Both are bounded: ``max_steps`` / ``refine_steps`` optimiser steps and ``max_seconds`` of wall
time (:attr:`FitResult.stopped` says when a bound, not the stopping rule, ended a fit).

The result (:class:`FitResult`) holds the code, the decoded layers g(z) (the inferred skeleton
wrap is ``layers[b].wrap``), the skin MAE (Eq. 10, mm), the step count and the time.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import torch

from ..errors import InvalidInputError
from ..mesh.geometry import vertex_normals
from ..core.layers import Layers, check_points
from ..core.template import N_SKIN, N_WRAP

METHODS = ("fast", "paper")
#: Weight of the vertices of E in the fast method's data term (see the module notes).
FAST_E_WEIGHT = 0.0
#: Hierarchy level whose skin vertices outside E give an encoder pass its translation.
PASS_LEVEL = 3


@dataclass(frozen=True)
class FitConfig:
    """Settings of :class:`Fitter`; the Adam values of the paper's procedure are the authors'
    viewer's (the fast method's refinement takes 8 steps of lr 0.2, see the module notes).
    ``max_seconds`` bounds the optimisation's wall time (the encoder passes included)."""

    method: str = "fast"
    lr: float = 0.075
    betas: tuple[float, float] = (0.5, 0.5)
    weight_decay: float = 7.5e-5
    max_steps: int = 100
    stop_degrade: float = 0.10
    stop_improve: float = 0.0015
    encoder_passes: int = 6
    refine_steps: int = 8
    refine_lr: float = 0.2
    refine_betas: tuple[float, float] = (0.5, 0.5)
    extend_above_mm: float = 5.0
    extend_steps: int = 40
    extend_patience: int = 8
    extend_patience_rel: float = 0.002
    max_seconds: float = 300.0
    translate: bool = True
    e_weight: float | None = None

    def __post_init__(self):
        if self.method not in METHODS:
            raise InvalidInputError(f"unknown fit method {self.method!r} (use "
                                    f"{' or '.join(METHODS)})")
        for name in ("max_steps", "refine_steps", "encoder_passes", "extend_steps",
                     "extend_patience"):
            if not 0 <= getattr(self, name) <= 10_000:
                raise InvalidInputError(f"FitConfig.{name} must be within 0 .. 10000")
        if not self.max_seconds > 0:
            raise InvalidInputError("FitConfig.max_seconds must be positive")
        if self.e_weight is not None and not 0.0 <= self.e_weight <= 1.0:
            raise InvalidInputError("FitConfig.e_weight must be within 0 .. 1")

    @property
    def data_e_weight(self) -> float:
        """Weight of E's vertices in the data term: ``e_weight``, else 1 for the paper's
        procedure and :data:`FAST_E_WEIGHT` for the fast method."""
        if self.e_weight is not None:
            return float(self.e_weight)
        return 1.0 if self.method == "paper" else FAST_E_WEIGHT


@dataclass(frozen=True, eq=False)
class FitResult:
    """Fit of B skins: ``code`` (B, 103), ``layers`` g(code), ``target`` (B, 23752, 3) m."""

    code: np.ndarray
    layers: list[Layers]
    target: np.ndarray
    skin_mae_mm: np.ndarray   # (B,) Eq. 10 on the skin
    steps: np.ndarray         # (B,) optimiser steps taken
    seconds: float
    method: str
    history: list = field(default_factory=list)  # mean loss (mm) per step
    #: (B, 3) m: the scan was moved by ``-translation`` into ``target`` (see ``translate``)
    translation: np.ndarray | None = None
    #: ``None`` when the fit's own rule ended it; ``"steps"`` (the paper method's
    #: ``max_steps`` reached with rows still improving) or ``"seconds"`` (``max_seconds``)
    stopped: str | None = None
    #: (B,) the fast method's best data term (mm: the L1 outside E at the default weight);
    #: None for the paper's procedure
    data_mm: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.code)


def skin_mae_mm(decoded_skin: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(B,) mean absolute coordinate error (Eq. 10) in mm between (B, 23752, 3) skins."""
    return 1000.0 * np.abs(np.asarray(decoded_skin) - np.asarray(target)).mean(axis=(1, 2))


def _targets(skins) -> np.ndarray:
    arr = np.asarray(skins, dtype=np.float64)
    if arr.ndim == 2:
        arr = arr[None]
    if arr.ndim != 3:
        raise InvalidInputError(f"skins must be (B, {N_SKIN}, 3), got {arr.shape}")
    for b in range(len(arr)):
        check_points("skin" if len(arr) == 1 else f"skin {b}", arr[b], N_SKIN)
    return arr


class LatentAdam:
    """Adam with coupled weight decay on one tensor, step for step ``torch.optim.Adam``'s
    single-tensor update (same operations, same order). Ours because constructing a
    ``torch.optim`` optimiser imports ``torch._dynamo``: 1.6 s of every cold ``tailorme fit``
    on 2 cores, for an update of 103 numbers per row."""

    def __init__(self, param: torch.Tensor, lr: float, betas: tuple[float, float],
                 weight_decay: float = 0.0, eps: float = 1e-8):
        self.param, self.lr, self.betas = param, float(lr), tuple(map(float, betas))
        self.weight_decay, self.eps, self.t = float(weight_decay), float(eps), 0
        self.m = torch.zeros_like(param, memory_format=torch.preserve_format)
        self.v = torch.zeros_like(param, memory_format=torch.preserve_format)

    @torch.no_grad()
    def step(self) -> None:
        p, (b1, b2) = self.param, self.betas
        g = p.grad
        if self.weight_decay:
            g = g.add(p, alpha=self.weight_decay)
        self.t += 1
        self.m.lerp_(g, 1 - b1)
        self.v.mul_(b2).addcmul_(g, g.conj(), value=1 - b2)
        bc1, bc2 = 1 - b1 ** self.t, 1 - b2 ** self.t
        denom = (self.v.sqrt() / bc2 ** 0.5).add_(self.eps)
        p.addcdiv_(self.m, denom, value=-self.lr / bc1)


class Fitter:
    """Fits codes of a :class:`~tailorme.shape.model.TailorMe` model to skins (batched)."""

    def __init__(self, model, config: FitConfig | None = None):
        self.model, self.config = model, config or FitConfig()
        t = model.template
        self.template = t
        # mean soft-tissue offsets skin -> wrap at the wrap's vertices (cut numbering)
        self._cut = t.cut_to_full
        self._offset = t.mean_skin[self._cut] - t.mean_wrap
        self._mean_normals = vertex_normals(t.mean_skin, t.skin_faces)[self._cut]
        outside = t.full_to_cut >= 0
        w = self.config.data_e_weight
        # the skin rows of the data term (all; outside E only at weight 0: the decoder then
        # skips E), which of them are outside E (the translation's rows) and their weights
        # ((R,) summing to 1; None: the plain mean, bit for bit the paper's)
        self._rows = np.flatnonzero(outside) if w == 0.0 else np.arange(N_SKIN)
        dev = model.device
        self._outside = torch.as_tensor(outside[self._rows], device=dev)
        wv = np.where(outside[self._rows], 1.0, w)
        self._weights = None if w in (0.0, 1.0) else torch.as_tensor(wv / wv.sum(), device=dev)
        self._fit_plan = model.decode_plan(N_WRAP + self._rows)
        # an encoder pass reads the decoded wrap and, for its translation, the skin outside E
        # at the vertices of hierarchy level PASS_LEVEL (module notes)
        skin = model.level_rows(min(PASS_LEVEL, len(model.net.down)))
        skin = skin[skin >= N_WRAP] - N_WRAP
        self._pass_skin = skin[outside[skin]]
        self._pass_plan = model.decode_plan(np.r_[np.arange(N_WRAP), N_WRAP + self._pass_skin])

    def _shift(self, decoded_skin, target, outside=None):
        """(B, 1, 3) L1-optimal translation of each decoded skin onto its target ((B, R, 3),
        the same rows): the per-axis median of ``target - decoded`` over the rows
        ``outside`` ((R,) mask of the rows outside E; None: all are; zeros when
        ``translate`` is off)."""
        if not self.config.translate:
            return torch.zeros((len(target), 1, 3), dtype=target.dtype, device=target.device)
        res = target - decoded_skin
        return (res if outside is None else res[:, outside]).median(dim=1, keepdim=True).values

    def _data_term(self, residual: torch.Tensor) -> torch.Tensor:
        """(B,) L1 data term of (B, R, 3) residuals on the data term's rows: the mean absolute
        coordinate (Eq. 10) with E's vertices weighted by :attr:`FitConfig.data_e_weight`
        (1: the paper's; 0: E is not among the rows)."""
        if self._weights is None:
            return residual.abs().mean(dim=(1, 2))
        return residual.abs().mean(dim=2) @ self._weights.to(residual.dtype)

    # wrap guess ----------------------------------------------------------------------------
    def guess_wrap(self, skin: np.ndarray) -> np.ndarray:
        """(13391, 3) wrap guess: skin minus the mean offsets, each rotated by the rotation
        taking the mean skin's normal to this skin's normal (Rodrigues)."""
        n0 = self._mean_normals
        n1 = vertex_normals(skin, self.template.skin_faces)[self._cut]
        axis = np.cross(n0, n1)
        s = np.linalg.norm(axis, axis=1, keepdims=True)
        c = np.sum(n0 * n1, axis=1, keepdims=True)
        k = np.divide(axis, s, out=np.zeros_like(axis), where=s > 1e-12)
        d = self._offset
        rot = (d * c + np.cross(k, d) * s + k * np.sum(k * d, axis=1, keepdims=True) * (1 - c))
        return skin[self._cut] - rot

    # fitting -------------------------------------------------------------------------------
    def __call__(self, skins, progress=None, extend: bool = True) -> FitResult:
        """Fit (B, 23752, 3) (or one (23752, 3)) skins in metres. ``extend=False`` (fast
        method) leaves the extension out; :meth:`extend` adds it later, to the same result."""
        target = _targets(skins)
        cfg, t0 = self.config, time.perf_counter()
        deadline = t0 + cfg.max_seconds
        loss = None
        if cfg.method == "paper":
            z0 = np.zeros((len(target), self.model.n_code))
            code, steps, hist, stopped = self._adam(z0, target, cfg.lr, cfg.betas, cfg.max_steps,
                                                    True, deadline, progress)
        else:
            z0 = self.amortised_start(target)
            code, steps, hist, stopped, loss = self._adam(
                z0, target, cfg.refine_lr, cfg.refine_betas, cfg.refine_steps, False, deadline,
                progress)
            if extend:
                code, steps, hist, stopped, loss = self._extend(code, target, loss, steps, hist,
                                                                stopped, deadline, progress)
        return self._result(code, target, steps, time.perf_counter() - t0, hist, stopped, loss)

    def extend(self, res: FitResult, skins, progress=None) -> FitResult:
        """``res`` (a fast fit of ``skins`` made with ``extend=False``) with the extension's
        steps for its rows farther than ``extend_above_mm``: the result ``self(skins)`` would
        have given (``res`` itself when no row is that far or the method is the paper's)."""
        if res.data_mm is None or not (res.data_mm > self.config.extend_above_mm).any() \
                or not self.config.extend_steps or res.stopped is not None:
            return res
        target, t0 = _targets(skins), time.perf_counter()
        deadline = t0 + max(self.config.max_seconds - res.seconds, 0.0)
        code, steps, hist, stopped, loss = self._extend(
            res.code.copy(), target, res.data_mm / 1000.0, res.steps.copy(), list(res.history),
            None, deadline, progress)
        return self._result(code, target, steps, res.seconds + time.perf_counter() - t0, hist,
                            stopped, loss)

    def _extend(self, code, target, loss, steps, hist, stopped, deadline, progress):
        """The extension (module notes) of the rows whose best loss ``loss`` (B,) m is above
        ``extend_above_mm``; the arguments and the result as :meth:`_adam`'s."""
        cfg = self.config
        far = np.flatnonzero(1000.0 * loss > cfg.extend_above_mm)
        if len(far) and cfg.extend_steps and stopped is None:
            more, n_more, h_more, stopped, loss_more = self._adam(
                code[far], target[far], cfg.refine_lr, cfg.refine_betas, cfg.extend_steps,
                False, deadline, progress, patience=cfg.extend_patience)
            better = loss_more < loss[far]
            code[far[better]] = more[better]
            loss = loss.copy()
            loss[far[better]] = loss_more[better]
            steps[far] += n_more
            hist = hist + h_more
        return code, steps, hist, stopped, loss

    def _result(self, code, target, steps, seconds, hist, stopped, loss) -> FitResult:
        """The :class:`FitResult` of codes (B, 103) fitted to ``target`` (B, 23752, 3)."""
        xt = self.model.decode(code).double()
        tgt = torch.as_tensor(target[:, self._rows], device=xt.device)
        shift = self._shift(xt[:, N_WRAP + self._rows], tgt, self._outside)
        x, shift = xt.cpu().numpy(), shift.cpu().numpy()
        moved = target - shift
        layers = [Layers.from_sample(s) for s in x]
        return FitResult(code, layers, moved, skin_mae_mm(x[:, N_WRAP:], moved), steps,
                         seconds, self.config.method, hist, translation=shift[:, 0],
                         stopped=stopped, data_mm=None if loss is None else 1000.0 * loss)

    def amortised_start(self, target: np.ndarray) -> np.ndarray:
        """(B, 103) encoder codes of the skins (with guessed, then decoded, wraps)."""
        from ..core.measure import measure_batch

        t, layout = self.template, self.model.layout
        girths = measure_batch(skins=target, template=t)  # exact: measured on the scans
        wraps = np.stack([self.guess_wrap(s) for s in target])
        moved = target
        passes = max(1, self.config.encoder_passes)
        tgt = torch.as_tensor(target[:, self._pass_skin], device=self.model.device)
        for k in range(passes):
            meas = layout.measurement_matrix({**measure_batch(wraps=wraps, template=t), **girths})
            code = self.model.encode(np.concatenate([wraps, moved], axis=1), meas)
            if k == passes - 1:  # the refinement decodes the last code itself
                break
            x = self.model.decode(code, plan=self._pass_plan).double()
            moved = target - self._shift(x[:, N_WRAP:], tgt).cpu().numpy()  # next pass's scan
            wraps = x.cpu().numpy()[:, :N_WRAP]
        return code

    def _adam(self, z0, target, lr, betas, max_steps, viewer: bool, deadline: float,
              progress=None, patience: int = 0):
        """Adam on the codes; returns (codes, steps per row, loss history (mm, mean of the
        rows), what stopped it: ``None`` for the stopping rule, ``"steps"`` or ``"seconds"``
        for a bound; and for the refinement (not ``viewer``) the (B,) best loss in metres).
        ``patience`` (refinement only): stop once no row's best loss improved by
        ``extend_patience_rel`` over the last ``patience`` steps."""
        cfg, dev = self.config, self.model.device
        z = torch.tensor(z0, dtype=torch.float32, device=dev, requires_grad=True)
        tgt = torch.as_tensor(target[:, self._rows], dtype=torch.float32, device=dev)
        opt = LatentAdam(z, lr=lr, betas=betas, weight_decay=cfg.weight_decay)
        B = len(z0)
        best = np.full(B, 1e11)
        active = np.ones(B, dtype=bool)
        steps = np.zeros(B, dtype=np.int64)
        final = z.detach().clone()
        best_code, best_loss = z.detach().clone(), np.full(B, np.inf)
        hist = []
        def take(dst, mask):  # rows ``mask`` of dst <- current z
            rows = torch.as_tensor(mask, device=dev)
            dst[rows] = z.detach()[rows]

        stopped, since = None, 0
        for it in range(max_steps + (0 if viewer else 1)):
            if it and time.perf_counter() > deadline:
                stopped = "seconds"
                break
            skin = self.model.decode(z, grad=True, plan=self._fit_plan)
            per = self._data_term(skin + self._shift(skin.detach(), tgt, self._outside) - tgt)
            loss = per.detach().double().cpu().numpy()
            hist.append(float(1000 * loss.mean()))
            if progress is not None:
                progress(it, max_steps, hist[-1])
            gain = loss < best_loss * (1.0 - cfg.extend_patience_rel)
            take(best_code, loss < best_loss)
            best_loss = np.minimum(best_loss, loss)
            if not viewer and it == max_steps:
                break
            since = 0 if gain.any() else since + 1
            if patience and it and since >= patience:
                break
            imp, deg = np.maximum(best - loss, 0.0), np.maximum(loss - best, 0.0)
            best = np.minimum(best, loss)
            if viewer:  # stop before stepping on a relative degradation
                stop_now = active & (deg / best > cfg.stop_degrade)
                take(final, stop_now)
                active &= ~stop_now
                if not active.any():
                    break
            z.grad = None
            per.sum().backward()  # rows are independent: the sum's gradient is per row
            opt.step()
            steps += active
            if viewer:  # stop after a step that improved by too little
                stop_after = active & (np.abs(imp / best) < cfg.stop_improve) & (imp > 0)
                take(final, stop_after)
                active &= ~stop_after
                if not active.any():
                    break
        if viewer:
            if stopped is None and active.any():
                stopped = "steps"
            take(final, active)
            return final.double().cpu().numpy(), steps, hist, stopped
        return best_code.double().cpu().numpy(), steps, hist, stopped, best_loss
