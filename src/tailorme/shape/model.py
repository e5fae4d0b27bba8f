"""The trained TailorMe shape model: the decoder g(z) of the 103-entry latent code (section 4).

:class:`TailorMe` wraps a model checkpoint (:mod:`tailorme.learn.checkpoint`) with what fitting,
editing and sampling need:

* ``TailorMe.load("female")`` / ``("male")`` finds the shipped weights
  (``tailorme/weights/<sex>.safetensors``); any other argument is a checkpoint path;
* :meth:`TailorMe.decode` (B, 103) -> (B, 37143, 3) metres, batched, on the model's device;
* :meth:`TailorMe.encode` the code of layers with their measurements (the training encoder);
* the injected measurement entries (:meth:`TailorMe.slot`, :meth:`TailorMe.zscore`): entry
  ``slot(name)`` of the code is ``(value - m_mean) / m_std`` of measurement ``name``;
* the latent distribution (:meth:`TailorMe.sample`): a Gaussian per part, skeleton (z_skel,
  m_skel) and soft tissue (z_soft, m_soft) drawn independently (the Cartesian product makes
  them independent by construction), fitted by :func:`latent_statistics` to codes of the
  training split and its Cartesian product and stored in the shipped file
  (``latent.mean`` (103,), ``latent.cov`` (103, 103)).

:func:`ship` turns a training checkpoint into a shipped one (``tailorme ship``).
What a code entry means (parts, measurement slots) is :attr:`TailorMe.layout`
(:class:`~tailorme.learn.latent.LatentLayout`); the ranges a request must stay within are
:attr:`TailorMe.card` (:class:`~tailorme.shape.card.ModelCard`).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
import torch

from ..learn.checkpoint import Checkpoint, load_checkpoint, save_checkpoint
from ..learn.latent import LatentLayout
from ..errors import InvalidInputError
from ..core.layers import Layers
from ..core.sex import Sex
from ..core.template import N_SAMPLE, N_WRAP, Template, load_template
from .card import ModelCard, model_path


def _as_code(code, n: int, device) -> torch.Tensor:
    c = torch.as_tensor(code, dtype=torch.float32, device=device)
    if c.ndim == 1:
        c = c[None]
    if c.ndim != 2 or c.shape[1] != n:
        raise InvalidInputError(f"latent code must have {n} entries per row, got {tuple(c.shape)}")
    if not torch.isfinite(c).all():
        raise InvalidInputError("latent code contains NaN or infinite values")
    return c


@dataclass(frozen=True, eq=False)
class TailorMe:
    """A trained model on its template (load with :meth:`load`)."""

    template: Template
    checkpoint: Checkpoint

    @classmethod
    def load(cls, model: str | Path = "female", template: Template | None = None,
             device: str = "cpu") -> "TailorMe":
        """``"female"`` / ``"male"``: the shipped weights; otherwise a checkpoint path. The
        weights are frozen: a fit's backward then flows to the code only (no weight gradients:
        a fifth less per fit step on 2 cores). Loading also lets the process heap keep freed
        blocks (:func:`tailorme.heap.keep_freed`: decodes reuse their activations instead of
        page-faulting them in again; ``TAILORME_KEEP_HEAP=0`` leaves malloc alone) and numpy's
        BLAS use one thread beside torch's (:func:`tailorme.threads.one_blas_thread`: the pose
        step 1.8x faster on 2 cores; ``TAILORME_BLAS_THREADS=0`` leaves it alone)."""
        from ..heap import keep_freed
        from ..threads import one_blas_thread

        keep_freed()
        one_blas_thread()
        template = template or load_template()
        ck = load_checkpoint(model_path(model), template, device=device)
        ck.model.requires_grad_(False)
        return cls(template, ck)

    # properties ---------------------------------------------------------------------------
    @property
    def net(self):
        return self.checkpoint.model

    @property
    def device(self) -> torch.device:
        return next(self.net.parameters()).device

    @property
    def sex(self) -> Sex:
        return Sex.parse(self.checkpoint.sex or "female")

    @property
    def layout(self) -> LatentLayout:
        """What each code entry means: parts, measurement names and slots."""
        return self.net.layout

    @property
    def n_code(self) -> int:
        return self.layout.size

    @property
    def measurements(self) -> tuple[str, ...]:
        return self.layout.measurements

    @cached_property
    def card(self) -> ModelCard:
        """Names, statistics and the allowed ranges of requests (the loaded values)."""
        mean, cov = self.latent_gaussian()
        return ModelCard(None, self.sex, self.measurements,
                         self.net.m_mean.double().cpu().numpy(),
                         self.net.m_std.double().cpu().numpy(),
                         mean, np.sqrt(np.clip(np.diag(cov), 0.0, None)))

    def to(self, device: str) -> "TailorMe":
        """The same model on ``device``."""
        return TailorMe(self.template, Checkpoint(self.net.to(device), self.checkpoint.meta,
                                                  self.checkpoint.tensors))

    # measurement entries ------------------------------------------------------------------
    def slot(self, name: str) -> int:
        """Index in the code of measurement ``name``'s injected z-score."""
        return self.layout.slot(name)

    def _index(self, name: str) -> int:
        return self.layout.index(name)

    def zscore(self, name: str, value_m) -> np.ndarray:
        """z-score of measurement ``name`` (metres) as the code holds it."""
        k = self._index(name)
        return (np.asarray(value_m) - float(self.net.m_mean[k])) / float(self.net.m_std[k])

    def value(self, name: str, z) -> np.ndarray:
        """Inverse of :meth:`zscore`: metres."""
        k = self._index(name)
        return np.asarray(z) * float(self.net.m_std[k]) + float(self.net.m_mean[k])

    def measurement_std(self, name: str) -> float:
        """Training-population SD of measurement ``name`` (metres)."""
        return float(self.net.m_std[self._index(name)])

    # network ------------------------------------------------------------------------------
    def decode(self, code, grad: bool = False, plan=None) -> torch.Tensor:
        """(B, 103) code -> (B, 37143, 3) float32 metres (wrap rows first), on ``device``;
        with a plan of :meth:`decode_plan` (B, R, 3), its rows only."""
        c = code if (grad and torch.is_tensor(code)) else _as_code(code, self.n_code, self.device)
        with torch.set_grad_enabled(grad):
            return self.net.decode(c, plan)

    def decode_plan(self, rows):
        """A :class:`~tailorme.learn.network.DecodePlan` of sample rows ``rows`` (R,) (wrap
        rows first, then skin rows offset by 13391); build it after :meth:`to`."""
        return self.net.decode_plan(rows)

    def level_rows(self, level: int) -> np.ndarray:
        """(n,) sample rows kept at the network's hierarchy level ``level`` (wrap rows first)."""
        return self.net.level_rows(level)

    def decode_layers(self, code) -> list[Layers]:
        """Decoded :class:`Layers` (float64) of each row of ``code``."""
        x = self.decode(code).double().cpu().numpy()
        return [Layers.from_sample(s) for s in x]

    @torch.no_grad()
    def encode(self, samples, measurements=None, batch: int = 8) -> np.ndarray:
        """(B, 103) codes of (B, 37143, 3) samples (or a list of Layers); measurements (B, 7)
        metres, measured here when not given."""
        from ..learn.data import measure_samples

        if isinstance(samples, Layers):
            samples = [samples]
        if isinstance(samples, (list, tuple)) and samples and isinstance(samples[0], Layers):
            samples = np.stack([s.sample() for s in samples])
        x = np.asarray(samples, dtype=np.float64)
        if x.ndim != 3 or x.shape[1:] != (N_SAMPLE, 3):
            raise InvalidInputError(f"samples must be (B, {N_SAMPLE}, 3), got {x.shape}")
        m = (measure_samples(x[:, :N_WRAP], x[:, N_WRAP:], self.template)
             if measurements is None else np.asarray(measurements, dtype=np.float64))
        out = []
        for s in range(0, len(x), batch):
            xb = torch.as_tensor(x[s:s + batch], dtype=torch.float32, device=self.device)
            mb = torch.as_tensor(m[s:s + batch], dtype=torch.float32, device=self.device)
            out.append(self.net.code(xb, mb).cpu())
        return torch.cat(out).double().numpy()

    # latent distribution ------------------------------------------------------------------
    def latent_gaussian(self) -> tuple[np.ndarray, np.ndarray]:
        """(103,) mean and (103, 103) covariance of the code; a standard normal for the free
        latents and the measurement z-scores when the checkpoint carries none."""
        t = self.checkpoint.tensors
        if "latent.mean" in t and "latent.cov" in t:
            return t["latent.mean"].double().numpy(), t["latent.cov"].double().numpy()
        return np.zeros(self.n_code), np.eye(self.n_code)

    def sample(self, n: int, seed: int = 0, scale: float = 1.0) -> np.ndarray:
        """(n, 103) codes of new people: skeleton and soft-tissue parts drawn independently
        from their Gaussians, deviations from the mean scaled by ``scale``."""
        if n < 1:
            raise InvalidInputError(f"number of samples must be at least 1, got {n}")
        mean, cov = self.latent_gaussian()
        rng = np.random.default_rng(seed)
        out = np.tile(mean, (n, 1))
        for part in (self.layout.part("skeleton"), self.layout.part("soft")):
            c = cov[np.ix_(part, part)]
            w, v = np.linalg.eigh(0.5 * (c + c.T))
            root = v * np.sqrt(np.clip(w, 0.0, None))
            out[:, part] += scale * rng.standard_normal((n, len(part))) @ root.T
        return out


# --------------------------------------------------------------------------------------------
# shipping


def latent_statistics(model, population, template: Template, n_pairs: int = 512,
                      seed: int = 0) -> tuple[np.ndarray, np.ndarray, int]:
    """Mean (103,), covariance (103, 103) of the codes of the training subjects and of
    ``n_pairs`` random Cartesian-product samples of them; returns also the sample count."""
    from ..learn.data import SampleGenerator, population_hash, subject_arrays

    subs = population.split("train")
    x, m = subject_arrays(subs, template)
    gen = SampleGenerator(x, m, template, population_hash(subs, template))
    rng = np.random.default_rng(seed)
    a, b = rng.integers(len(subs), size=n_pairs), rng.integers(len(subs), size=n_pairs)
    codes = []
    net = model.eval()
    for s in range(0, n_pairs, 32):
        xs, ms = gen.generate(a[s:s + 32], b[s:s + 32])
        with torch.no_grad():
            codes.append(net.code(torch.from_numpy(xs), torch.from_numpy(ms.astype(np.float32))))
    with torch.no_grad():
        for s in range(0, len(x), 32):
            codes.append(net.code(torch.from_numpy(x[s:s + 32].astype(np.float32)),
                                  torch.from_numpy(m[s:s + 32].astype(np.float32))))
    c = torch.cat(codes).double().numpy()
    return c.mean(0), np.cov(c, rowvar=False), len(c)


def ship(checkpoint_path, population, out_path, template: Template | None = None,
         evaluation: dict | None = None, n_pairs: int = 512) -> Path:
    """Write ``out_path``: the checkpoint's model plus its latent Gaussian (and ``evaluation``
    in ``extra``), loadable by :meth:`TailorMe.load`. A shipped file names no path of the
    machine that made it: the training command's, the evaluation's paths are kept by their
    last component (:func:`~tailorme.core.portable.portable`)."""
    from ..core.portable import portable

    template = template or load_template()
    ck = load_checkpoint(checkpoint_path, template)
    mean, cov, n = latent_statistics(ck.model, population, template, n_pairs)
    extra = dict(ck.meta.get("extra", {}), latent_statistics_samples=n)
    if evaluation is not None:
        extra["evaluation"] = evaluation
    return save_checkpoint(out_path, ck.model, template, sex=ck.sex,
                           provenance=portable(ck.provenance), extra=portable(extra),
                           tensors={"latent.mean": torch.from_numpy(mean).float(),
                                    "latent.cov": torch.from_numpy(cov).float()})
