"""What a trained model accepts, known before its network is built (paper section 4).

A :class:`ModelCard` holds a model's sex, its injected measurement names with the training
population's mean and SD (metres), and the mean and SD of each latent entry (the latent
Gaussian of the shipped file). :meth:`ModelCard.read` takes them from the checkpoint's JSON
header and its two latent tensors through safetensors' numpy reader: no torch, no network,
milliseconds. So the CLI checks every request against the model's own population before any
long work, and the :class:`~tailorme.shape.edit.Editor` checks the same ranges
(:meth:`ModelCard.check_request`, one definition):

* a measurement change must lie within +- :data:`CHANGE_SD` population SD (4);
* an absolute target within the population mean +- :data:`TARGET_SD` SD (4), and above 0;
* a free latent value within its entry's mean +- :data:`LATENT_SD` SD (5).

Beyond these the decoder extrapolates far outside what it was trained on (a latent of 1e30
decodes to coordinates near 1e26).
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..core.sex import SEXES, Sex
from ..errors import InvalidInputError

WEIGHTS_DIR = Path(__file__).resolve().parents[1] / "weights"
#: Largest measurement change, in training-population SD.
CHANGE_SD = 4.0
#: Targets lie within the population mean +- this many SD.
TARGET_SD = 4.0
#: Free latent values lie within their entry's mean +- this many SD.
LATENT_SD = 5.0


def shipped_weights(sex: str | Sex) -> Path:
    """Path of the shipped model of ``sex`` (``tailorme/weights/<sex>.safetensors``)."""
    sex = Sex.parse(sex)
    path = WEIGHTS_DIR / f"{sex}.safetensors"
    if not path.is_file():
        raise InvalidInputError(f"no shipped {sex} model at {path} (reinstall tailorme, or "
                                "pass a checkpoint made by `tailorme train`)")
    return path


def model_path(model: str | os.PathLike) -> Path:
    """``"female"`` / ``"male"``: the shipped weights; anything else: a checkpoint path."""
    return shipped_weights(str(model)) if str(model) in SEXES else Path(model)


@dataclass(frozen=True, eq=False)
class ModelCard:
    """Names and statistics of a model: ``m_mean``, ``m_std`` (k,) metres in ``measurements``
    order, ``code_mean``, ``code_sd`` (n_code,) of the latent Gaussian."""

    path: Path | None
    sex: Sex
    measurements: tuple[str, ...]
    m_mean: np.ndarray
    m_std: np.ndarray
    code_mean: np.ndarray
    code_sd: np.ndarray

    @property
    def n_code(self) -> int:
        return len(self.code_mean)

    @classmethod
    def read(cls, model: str | os.PathLike) -> "ModelCard":
        """The card of a shipped model (``"female"``, ``"male"``) or a checkpoint file."""
        from safetensors import safe_open

        path = model_path(model)
        if not path.is_file():
            raise InvalidInputError(f"{path}: no such model file")
        try:
            with safe_open(str(path), framework="numpy") as fh:
                doc = json.loads((fh.metadata() or {})["tailorme"])
                keys = set(fh.keys())
                latent = ([fh.get_tensor(k) for k in ("latent.mean", "latent.cov")]
                          if {"latent.mean", "latent.cov"} <= keys else None)
            names = tuple(doc["measurements"])
            m_mean = np.asarray(doc["measurement_mean"], dtype=np.float64)
            m_std = np.asarray(doc["measurement_std"], dtype=np.float64)
            cfg = doc["model_config"]
            n_code = (int(cfg["n_skel"]) + int(cfg["n_soft"]) + int(cfg["n_skel_meas"])
                      + int(cfg["n_soft_meas"]))
        except OSError as exc:
            raise InvalidInputError(f"{path}: cannot read model ({exc.strerror or exc})") from None
        except Exception as exc:  # safetensors' own error type, bad JSON, missing keys
            msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            raise InvalidInputError(f"{path}: not a tailorme model checkpoint ({msg})") from None
        if latent is None:
            mean, sd = np.zeros(n_code), np.ones(n_code)
        else:
            mean = latent[0].astype(np.float64)
            sd = np.sqrt(np.clip(np.diag(latent[1]).astype(np.float64), 0.0, None))
        return cls(path, Sex.parse(doc.get("sex") or "female"), names, m_mean, m_std, mean, sd)

    # ranges ------------------------------------------------------------------------------
    def _k(self, name: str) -> int:
        if name not in self.measurements:
            raise InvalidInputError(f"unknown measurement {name!r} (known: "
                                    f"{', '.join(self.measurements)})")
        return self.measurements.index(name)

    def change_range(self, name: str) -> tuple[float, float]:
        """Allowed change of measurement ``name``, metres: +- CHANGE_SD population SD."""
        d = CHANGE_SD * float(self.m_std[self._k(name)])
        return -d, d

    def target_range(self, name: str) -> tuple[float, float]:
        """Allowed absolute value of ``name``, metres: mean +- TARGET_SD SD, above 0."""
        k = self._k(name)
        mu, d = float(self.m_mean[k]), TARGET_SD * float(self.m_std[k])
        return max(mu - d, 0.0), mu + d

    def latent_range(self, index: int) -> tuple[float, float]:
        """Allowed value of code entry ``index``: its mean +- LATENT_SD SD."""
        if not 0 <= int(index) < self.n_code:
            raise InvalidInputError(f"latent index {index} out of range 0..{self.n_code - 1}")
        mu, d = float(self.code_mean[index]), LATENT_SD * float(self.code_sd[index])
        return mu - d, mu + d

    def check_request(self, request) -> None:
        """Raise :class:`InvalidInputError` naming the range for the first value of an
        :class:`~tailorme.shape.edit.EditRequest` outside it (unknown names included)."""
        who = f"the {self.sex} model's population"
        for name, v in request.changes.items():
            lo, hi = self.change_range(name)
            if not (math.isfinite(float(v)) and lo <= float(v) <= hi):
                raise InvalidInputError(
                    f"{name} change {float(v):g} m is outside {lo:+.3f} .. {hi:+.3f} m "
                    f"(+-{CHANGE_SD:g} SD of {who}; changes are in metres, e.g. -0.05)")
        for name, v in request.targets.items():
            lo, hi = self.target_range(name)
            if not (math.isfinite(float(v)) and lo <= float(v) <= hi):
                raise InvalidInputError(
                    f"{name} target {float(v):g} m is outside {lo:.3f} .. {hi:.3f} m "
                    f"(mean +-{TARGET_SD:g} SD of {who})")
        both = set(request.changes) & set(request.targets)
        if both:
            raise InvalidInputError(f"{', '.join(sorted(both))}: give a change or a target, "
                                    "not both")
        for idx, v in request.latents.items():
            lo, hi = self.latent_range(int(idx))
            if not (math.isfinite(float(v)) and lo <= float(v) <= hi):
                raise InvalidInputError(
                    f"latent {int(idx)} = {float(v):g} is outside {lo:.2f} .. {hi:.2f} "
                    f"(mean +-{LATENT_SD:g} SD of that entry over {who})")


def check_request_any(cards, request) -> None:
    """Raise :meth:`ModelCard.check_request`'s error of the first of ``cards`` unless one of
    them takes ``request`` (``--sex auto``: the model picked after the fit checks it again)."""
    errors = []
    for card in cards:
        try:
            return card.check_request(request)
        except InvalidInputError as exc:
            errors.append(exc)
    if errors:
        raise errors[0]
