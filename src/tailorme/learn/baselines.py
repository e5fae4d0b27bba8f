"""Linear baselines trained on the same population split as the network (issue 13, item 2).

:class:`SurfacePCA` is the approach of BodyVisualizer (Piryankova et al.) with an OSSO-like
skeleton: a PCA of the skins; the skin from the seven measurements by linear regression onto
the PCA coefficients; the skeleton wrap from the skin's PCA coefficients by a ridge regression
onto the coefficients of a PCA of the wraps. Its figures are computed by the same metric code
as the network's (:func:`mae_mm`, :func:`max_vertex_error_mm`): the skin autoencoded
(projected onto k components and back), the wrap inferred from a skin (the fit-from-skin
error), the skin made from the measurements.

Arrays: skins (n, 23752, 3), wraps (n, 13391, 3), metres; measurements (n, 7), metres.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ..errors import InvalidInputError


@dataclass(frozen=True, eq=False)
class PCA:
    """Principal components of flattened shapes: ``mean`` (D,), ``basis`` (k, D) orthonormal
    rows, ``sd`` (k,) the training coefficients' standard deviations."""

    mean: np.ndarray
    basis: np.ndarray
    sd: np.ndarray

    @classmethod
    def fit(cls, x: np.ndarray, k: int) -> "PCA":
        """PCA of ``x`` (n, ...) keeping ``k`` <= n - 1 components (economy SVD)."""
        x = np.asarray(x, dtype=np.float64).reshape(len(x), -1)
        if not 1 <= k <= len(x) - 1:
            raise InvalidInputError(f"PCA of {len(x)} shapes keeps 1 .. {len(x) - 1} "
                                    f"components, not {k}")
        mean = x.mean(0)
        _, s, vt = np.linalg.svd(x - mean, full_matrices=False)
        return cls(mean, vt[:k], s[:k] / np.sqrt(max(len(x) - 1, 1)))

    @property
    def k(self) -> int:
        return len(self.basis)

    def encode(self, x: np.ndarray) -> np.ndarray:
        """(n, ...) shapes -> (n, k) coefficients."""
        x = np.asarray(x, dtype=np.float64).reshape(len(x), -1)
        return (x - self.mean) @ self.basis.T

    def decode(self, z: np.ndarray, shape: tuple) -> np.ndarray:
        """(n, k) coefficients -> (n, *shape) shapes."""
        return (self.mean + np.asarray(z) @ self.basis).reshape(len(z), *shape)


def _lstsq(a: np.ndarray, b: np.ndarray, ridge: float = 0.0) -> np.ndarray:
    """(p + 1, q) affine least-squares map from rows of ``a`` (n, p) to ``b`` (n, q)."""
    a1 = np.c_[a, np.ones(len(a))]
    if ridge > 0:
        reg = ridge * np.eye(a1.shape[1])
        reg[-1, -1] = 0.0  # the intercept is not shrunk
        return np.linalg.solve(a1.T @ a1 + reg, a1.T @ b)
    return np.linalg.lstsq(a1, b, rcond=None)[0]


def _apply(w: np.ndarray, a: np.ndarray) -> np.ndarray:
    return np.c_[a, np.ones(len(a))] @ w


@dataclass(frozen=True, eq=False)
class SurfacePCA:
    """Skin PCA, measurements -> skin, skin -> wrap (see the module docstring)."""

    skin: PCA
    wrap: PCA
    from_measurements: np.ndarray   # (8, k_skin) affine map, measurements -> skin coefficients
    to_wrap: np.ndarray             # (k_skin + 1, k_wrap) affine map, skin -> wrap coefficients

    @classmethod
    def fit(cls, skins, wraps, measurements, k: int = 96, ridge: float = 1e-6) -> "SurfacePCA":
        """Fit on a training split; ``k`` skin and wrap components (the network's 96 free
        latents by default), ``ridge`` on the standardised skin coefficients."""
        skin = PCA.fit(skins, k)
        wrap = PCA.fit(wraps, k)
        zs = skin.encode(skins)
        return cls(skin, wrap, _lstsq(np.asarray(measurements, np.float64), zs),
                   _lstsq(zs / skin.sd, wrap.encode(wraps), ridge * len(zs)))

    @property
    def n_parameters(self) -> int:
        """Numbers stored: both PCAs (mean, basis, sd) and both maps."""
        return int(sum(a.size for a in (self.skin.mean, self.skin.basis, self.skin.sd,
                                        self.wrap.mean, self.wrap.basis, self.wrap.sd,
                                        self.from_measurements, self.to_wrap)))

    def reconstruct(self, skins) -> np.ndarray:
        """(n, 23752, 3) skins projected onto the skin PCA and back (the autoencoder)."""
        return self.skin.decode(self.skin.encode(skins), np.shape(skins)[1:])

    def wrap_from_skin(self, skins) -> np.ndarray:
        """(n, 13391, 3) wraps inferred from skins (through the skin's coefficients)."""
        z = self.skin.encode(skins) / self.skin.sd
        return self.wrap.decode(_apply(self.to_wrap, z), (-1, 3))

    def skin_from_measurements(self, measurements) -> np.ndarray:
        """(n, 23752, 3) skins made from (n, 7) measurements."""
        z = _apply(self.from_measurements, np.asarray(measurements, np.float64))
        return self.skin.decode(z, (-1, 3))


def mae_mm(pred: np.ndarray, truth: np.ndarray) -> float:
    """Mean absolute coordinate error (Eq. 6), mm, over all samples and vertices."""
    return float(1000.0 * np.abs(np.asarray(pred) - np.asarray(truth)).mean())


def max_vertex_error_mm(pred: np.ndarray, truth: np.ndarray) -> float:
    """Largest per-vertex Euclidean error averaged over the samples (paper Fig. 7), mm."""
    return float(1000.0 * np.linalg.norm(np.asarray(pred) - np.asarray(truth), axis=2)
                 .mean(0).max())


def evaluate_surface_pca(model: SurfacePCA, skins, wraps, measurements) -> dict:
    """The baseline's figures on a held-out split (the network's metric definitions)."""
    t = time.perf_counter()
    rec = model.reconstruct(skins)
    autoencode_s = (time.perf_counter() - t) / len(skins)
    wr = model.wrap_from_skin(skins)
    fm = model.skin_from_measurements(measurements)
    return {"skin_mae_mm": mae_mm(rec, skins), "max_skin_vertex_error_mm":
            max_vertex_error_mm(rec, skins), "fit_wrap_mae_mm": mae_mm(wr, wraps),
            "max_wrap_vertex_error_mm": max_vertex_error_mm(wr, wraps),
            "skin_from_measurements_mae_mm": mae_mm(fm, skins),
            "n_parameters": model.n_parameters, "k": model.skin.k,
            "autoencode_s_per_skin": autoencode_s}
