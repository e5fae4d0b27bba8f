"""Linear baselines trained on the same population split as the network (issue 13, item 2).

:class:`SurfacePCA` is the approach of BodyVisualizer (Piryankova et al.) with an OSSO-like
skeleton: a PCA of the skins; the skin from the seven measurements by linear regression onto
the PCA coefficients; the skeleton wrap from the skin's PCA coefficients by a ridge regression
onto the coefficients of a PCA of the wraps. Its figures are computed by the same metric code
as the network's (:func:`mae_mm`, :func:`max_vertex_error_mm`): the skin autoencoded
(projected onto k components and back), the wrap inferred from a skin (the fit-from-skin
error), the skin made from the measurements.

:class:`LinearFactorModel` is the linear analogue of the paper's decoupled latent, fitted on
the Cartesian product: a skeleton code from a PCA of the wraps and a tissue code from a PCA of
the skin left over, so that latent swaps can be compared with the network's.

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

    def decode_layers(self, z) -> tuple[np.ndarray, np.ndarray]:
        """(wraps (n, 13391, 3), skins (n, 23752, 3)) of (n, k) skin coefficients: the skin and
        the wrap the regression gives it (the model's whole output)."""
        z = np.asarray(z, np.float64)
        return (self.wrap.decode(_apply(self.to_wrap, z / self.skin.sd), (-1, 3)),
                self.skin.decode(z, (-1, 3)))

    def skin_change(self, index: int, delta: float) -> np.ndarray:
        """(23752, 3) change of every skin made from measurements when measurement ``index``
        changes by ``delta`` metres and the others are held (the map is linear: the same for
        every body; BodyVisualizer's slider edit)."""
        return (delta * self.from_measurements[int(index)] @ self.skin.basis).reshape(-1, 3)

    def skin_from_measurements(self, measurements) -> np.ndarray:
        """(n, 23752, 3) skins made from (n, 7) measurements."""
        z = _apply(self.from_measurements, np.asarray(measurements, np.float64))
        return self.skin.decode(z, (-1, 3))


@dataclass(frozen=True, eq=False)
class LinearFactorModel:
    """The linear analogue of the decoupled latent, fitted on Cartesian-product samples X_ab
    (skeleton of subject a, soft tissue of subject b): a skeleton code z_s (PCA of the wraps)
    and a tissue code z_t (PCA of what of the skin z_s does not explain):

        wrap = W + U z_s,        skin = S + A z_s + B z_t.

    Encoding a sample reads z_s off its wrap and z_t off the rest of its skin; from a skin
    alone both come out of one least-squares solve (the fit-from-skin). A latent swap decodes
    (z_s of one sample, z_t of another)."""

    wrap_pca: PCA        # W, U (k_s rows)
    skin_mean: np.ndarray  # S (D_skin,)
    A: np.ndarray        # (k_s, D_skin)
    tissue_pca: PCA      # B (k_t rows) on the skin residuals (mean ~0)

    @classmethod
    def fit(cls, wraps, skins, k_skel: int = 51, k_soft: int = 52) -> "LinearFactorModel":
        """Fit on product samples: ``wraps`` (n, 13391, 3), ``skins`` (n, 23752, 3) of the
        same rows; the default sizes are the network's skeleton (48 + 3) and soft-tissue
        (48 + 4) code parts."""
        wp = PCA.fit(wraps, min(k_skel, len(wraps) - 1))
        zs = wp.encode(wraps)
        s = np.asarray(skins, np.float64).reshape(len(skins), -1)
        w = _lstsq(zs, s)                        # (k_s + 1, D): A and the mean S
        resid = s - _apply(w, zs)
        return cls(wp, w[-1], w[:-1], PCA.fit(resid, min(k_soft, len(s) - 1)))

    @property
    def n_parameters(self) -> int:
        return int(sum(a.size for a in (self.wrap_pca.mean, self.wrap_pca.basis,
                                        self.skin_mean, self.A, self.tissue_pca.mean,
                                        self.tissue_pca.basis)))

    def encode(self, wraps, skins) -> tuple[np.ndarray, np.ndarray]:
        """(z_s (n, k_s), z_t (n, k_t)) of samples."""
        zs = self.wrap_pca.encode(wraps)
        s = np.asarray(skins, np.float64).reshape(len(skins), -1)
        return zs, self.tissue_pca.encode(s - self.skin_mean - zs @ self.A)

    def decode(self, zs, zt) -> tuple[np.ndarray, np.ndarray]:
        """(wraps (n, 13391, 3), skins (n, 23752, 3)) of codes."""
        wraps = self.wrap_pca.decode(zs, (-1, 3))
        skins = (self.skin_mean + zs @ self.A
                 + self.tissue_pca.decode(zt, (-1,)).reshape(len(zt), -1))
        return wraps, skins.reshape(len(zt), -1, 3)

    def from_skin(self, skins) -> tuple[np.ndarray, np.ndarray]:
        """Codes of skins alone: least squares on [A; B] (the fit-from-skin)."""
        s = np.asarray(skins, np.float64).reshape(len(skins), -1)
        M = np.concatenate([self.A, self.tissue_pca.basis])       # (k_s + k_t, D)
        rhs = s - self.skin_mean - self.tissue_pca.mean
        z = np.linalg.lstsq(M.T, rhs.T, rcond=None)[0].T
        k = len(self.A)
        return z[:, :k], z[:, k:]


def evaluate_factor_model(model: LinearFactorModel, wraps, skins) -> dict:
    """On quadruplet rows (4Q, ...) in :func:`~.data.quadruplet_pairs` order: reconstruction,
    latent swap (as :func:`~.evaluate.latent_swap` does it for the network) and the wrap from
    the skin alone, mm."""
    from .data import swap_partners

    wraps, skins = np.asarray(wraps, np.float64), np.asarray(skins, np.float64)
    skel_of, soft_of = swap_partners(len(wraps))
    zs, zt = model.encode(wraps, skins)
    rw, rs = model.decode(zs, zt)
    sw, ss = model.decode(zs[skel_of], zt[soft_of])
    fw, _ = model.decode(*model.from_skin(skins))
    return {"recon_wrap_mae_mm": mae_mm(rw, wraps), "recon_skin_mae_mm": mae_mm(rs, skins),
            "swap_wrap_mae_mm": mae_mm(sw, wraps), "swap_skin_mae_mm": mae_mm(ss, skins),
            "fit_wrap_mae_mm": mae_mm(fw, wraps), "n_parameters": model.n_parameters,
            "n_swaps": len(wraps)}


def mae_mm(pred: np.ndarray, truth: np.ndarray) -> float:
    """Mean absolute coordinate error (Eq. 6), mm, over all samples and vertices."""
    return float(1000.0 * np.abs(np.asarray(pred) - np.asarray(truth)).mean())


def max_vertex_error_mm(pred: np.ndarray, truth: np.ndarray) -> float:
    """Largest per-vertex Euclidean error averaged over the samples (paper Fig. 7), mm."""
    return float(1000.0 * np.linalg.norm(np.asarray(pred) - np.asarray(truth), axis=2)
                 .mean(0).max())


def evaluate_surface_pca(model: SurfacePCA, skins, wraps, measurements,
                         edit: tuple | None = None) -> dict:
    """The baseline's figures on a held-out split (the network's metric definitions).
    ``edit`` = (measurement index, change m, {region: skin vertex indices}): the mean skin
    displacement per region of that slider edit (``edit_motion_mm``; the paper's Fig. 10
    shortens the arms by 38 mm and looks at the legs)."""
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
            "autoencode_s_per_skin": autoencode_s,
            **({} if edit is None else {"edit_motion_mm": region_motion_mm(
                model.skin_change(edit[0], edit[1]), edit[2])})}


def region_motion_mm(change: np.ndarray, regions: dict) -> dict:
    """Mean Euclidean displacement (mm) of a (23752, 3) skin change over each region's
    vertices."""
    d = 1000.0 * np.linalg.norm(np.asarray(change), axis=-1)
    return {k: float(d[..., np.asarray(v)].mean()) for k, v in regions.items()}
