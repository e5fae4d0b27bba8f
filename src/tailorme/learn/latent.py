"""The latent code and the training loss of the TailorMe autoencoder (paper section 4, Eq. 3-5).

Latent code layout (103 = 48 + 3 + 48 + 4 by default, :class:`LatentLayout`)::

    code = [ z_skel (48) | m_skel (3) | z_soft (48) | m_soft (4) ]

``z_*`` are encoder outputs; ``m_skel`` are the z-scored skeleton measurements (torso, arm, leg
length) and ``m_soft`` the z-scored skin girths (chest, waist, abdomen, hip), in the order of
:data:`tailorme.core.measure.MEASUREMENTS`, injected by a skip connection.

Training batches hold quadruplets: rows ``4q + 0..3`` are ``(X_km, X_kn, X_lm, X_ln)`` (skeletons
k, l; soft tissues m, n). The loss is ``L = L_R + beta * L_Q`` with

* ``L_R``: L1 reconstruction, the mean absolute error over all coordinates, by default in
  *normalised* units (``|recon - x| / x_std``, the network's own scale; what training uses);
  ``recon_m`` (metres) is always reported too.
* ``L_Q``: the sum of four Barlow-Twins terms ``sum_i (1 - C_ii)^2 + lam * sum_{i!=j} C_ij^2`` on
  the cross-correlation matrices skeleton(km, kn), skeleton(lm, ln), soft(km, lm), soft(kn, ln)
  (measurements excluded). ``C_ij = sum_b zA_bi zB_bj / (||zA_i|| ||zB_j||)``: Barlow Twins'
  cosine normalisation of the columns over the batch, but **no batch normalisation** (no
  centring, no standardising), as the paper states.

``normalize_by_batch`` (the paper does not say): with cosine-normalised columns ``C_ii`` is
already in [-1, 1] and reaches 1 exactly when the two columns are parallel, so the default is
False. Dividing by the number of pairs Q shrinks C by 1/Q: ``C_ii <= 1/Q`` can no longer reach
the target 1, the diagonal term stays near ``(1 - 1/Q)^2`` per latent (a constant pushing every
column pair to be parallel, with a gradient that scales as 1/Q) and the off-diagonal term is
scaled by 1/Q^2 (so ``lam`` means something else per batch size). ``normalize_columns=False``
gives the paper's literal Eq. 4 (raw sums, scale set by the latents' magnitude).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ..core.measure import SKIN_MEASUREMENTS, WRAP_MEASUREMENTS
from ..errors import InvalidInputError

PAIRS = {  # name -> (part, row A in the quadruplet, row B)
    "skel_k": ("skel", 0, 1),   # X_km vs X_kn share skeleton k
    "skel_l": ("skel", 2, 3),   # X_lm vs X_ln share skeleton l
    "soft_m": ("soft", 0, 2),   # X_km vs X_lm share soft tissue m
    "soft_n": ("soft", 1, 3),   # X_kn vs X_ln share soft tissue n
}


PARTS = ("skeleton", "soft")


@dataclass(frozen=True)
class LatentLayout:
    """What each entry of the code means (paper section 4, Fig. 4): the sizes of the four parts,
    in code order, and the measurements injected into the two measurement parts.

    ``skel_measurements`` are measured on the skeleton wrap and sit in ``m_skel``,
    ``soft_measurements`` on the skin and sit in ``m_soft``; :attr:`measurements` is their
    concatenation, the order of every (B, k) measurement matrix and of the model's
    measurement statistics.
    """

    n_skel: int = 48
    n_soft: int = 48
    skel_measurements: tuple[str, ...] = WRAP_MEASUREMENTS
    soft_measurements: tuple[str, ...] = SKIN_MEASUREMENTS

    def __post_init__(self):
        names = self.measurements
        if len(set(names)) != len(names):
            raise ValueError(f"measurement names repeat: {names}")
        if self.n_skel < 1 or self.n_soft < 1:
            raise ValueError("the skeleton and soft-tissue latents need at least one entry each")

    # sizes ----------------------------------------------------------------------------------
    @property
    def n_skel_meas(self) -> int:
        return len(self.skel_measurements)

    @property
    def n_soft_meas(self) -> int:
        return len(self.soft_measurements)

    @property
    def n_latent(self) -> int:
        """Encoder outputs (z_skel and z_soft; 96)."""
        return self.n_skel + self.n_soft

    @property
    def measurements(self) -> tuple[str, ...]:
        """Injected measurement names in matrix order (skeleton first)."""
        return tuple(self.skel_measurements) + tuple(self.soft_measurements)

    @property
    def size(self) -> int:
        return self.n_latent + self.n_skel_meas + self.n_soft_meas

    @property
    def slices(self) -> dict[str, slice]:
        """``{"z_skel", "m_skel", "z_soft", "m_soft"}`` -> slice of the code."""
        out, start = {}, 0
        for name, n in (("z_skel", self.n_skel), ("m_skel", self.n_skel_meas),
                        ("z_soft", self.n_soft), ("m_soft", self.n_soft_meas)):
            out[name] = slice(start, start + n)
            start += n
        return out

    # meaning of an entry ---------------------------------------------------------------------
    def index(self, name: str) -> int:
        """Position of measurement ``name`` in :attr:`measurements` (matrix column)."""
        if name not in self.measurements:
            raise InvalidInputError(f"unknown measurement {name!r} (known: "
                                    f"{', '.join(self.measurements)})")
        return self.measurements.index(name)

    def slot(self, name: str) -> int:
        """Index in the code of measurement ``name``'s injected z-score."""
        k, s = self.index(name), self.slices
        if k < self.n_skel_meas:
            return s["m_skel"].start + k
        return s["m_soft"].start + k - self.n_skel_meas

    def part(self, which: str) -> np.ndarray:
        """Code indices of part ``"skeleton"`` (z_skel, m_skel) or ``"soft"`` (z_soft, m_soft)."""
        s = self.slices
        if which == "skeleton":
            return np.r_[s["z_skel"], s["m_skel"]]
        if which == "soft":
            return np.r_[s["z_soft"], s["m_soft"]]
        raise ValueError(f"unknown latent part {which!r} (use {' or '.join(PARTS)})")

    def part_of(self, index: int) -> str:
        """``"skeleton"`` or ``"soft"``: the part code entry ``index`` belongs to."""
        if not 0 <= int(index) < self.size:
            raise InvalidInputError(f"latent index {index} out of range 0..{self.size - 1}")
        return "skeleton" if int(index) < self.slices["z_soft"].start else "soft"

    def is_skeleton_measurement(self, name: str) -> bool:
        return self.index(name) < self.n_skel_meas

    def measurement_matrix(self, values, names=None) -> np.ndarray:
        """(B, k) float64 matrix of measurement values (metres), columns ``names`` (default:
        :attr:`measurements`). ``values``: a dict name -> scalar or (B,) array (as
        :func:`~tailorme.core.measure.measure_batch` returns), or a list of B such dicts."""
        names = self.measurements if names is None else tuple(names)
        for n in names:
            self.index(n)
        if isinstance(values, dict):
            cols = [np.atleast_1d(np.asarray(values[n], dtype=np.float64)) for n in names]
            return np.stack(cols, axis=1) if cols else np.zeros((0, 0))
        rows = list(values)
        return np.array([[float(r[n]) for n in names] for r in rows],
                        dtype=np.float64).reshape(len(rows), len(names))

    # building and splitting codes --------------------------------------------------------------
    def build(self, z_skel, m_skel, z_soft, m_soft) -> torch.Tensor:
        """(B, size) code from its four parts (each (B, n))."""
        for t, n in ((z_skel, self.n_skel), (m_skel, self.n_skel_meas),
                     (z_soft, self.n_soft), (m_soft, self.n_soft_meas)):
            if t.shape[-1] != n:
                raise ValueError(f"latent part has {t.shape[-1]} entries, layout expects {n}")
        return torch.cat([z_skel, m_skel, z_soft, m_soft], dim=-1)

    def split(self, code: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """``(z_skel, m_skel, z_soft, m_soft)`` views of a (B, size) code."""
        if code.shape[-1] != self.size:
            raise ValueError(f"code has {code.shape[-1]} entries, layout expects {self.size}")
        s = self.slices
        return code[..., s["z_skel"]], code[..., s["m_skel"]], code[..., s["z_soft"]], \
            code[..., s["m_soft"]]


DEFAULT_LAYOUT = LatentLayout()


def build_code(z_skel, m_skel, z_soft, m_soft, layout: LatentLayout = DEFAULT_LAYOUT):
    return layout.build(z_skel, m_skel, z_soft, m_soft)


def split_code(code, layout: LatentLayout = DEFAULT_LAYOUT):
    return layout.split(code)


def cross_correlation(za: torch.Tensor, zb: torch.Tensor, normalize_by_batch: bool = False,
                      normalize_columns: bool = True, eps: float = 1e-8) -> torch.Tensor:
    """(D, D) ``C_ij = sum_b za_bi zb_bj [/ (||za_i|| ||zb_j||)] [/ B]`` of (B, D) batches."""
    c = za.transpose(0, 1) @ zb
    if normalize_columns:
        c = c / (za.norm(dim=0)[:, None] * zb.norm(dim=0)[None, :]).clamp_min(eps)
    if normalize_by_batch:
        c = c / za.shape[0]
    return c


def redundancy_loss(c: torch.Tensor, lam: float) -> torch.Tensor:
    """Barlow Twins (paper Eq. 3): ``sum_i (1 - C_ii)^2 + lam * sum_{i != j} C_ij^2``."""
    d = torch.diagonal(c)
    return ((1 - d) ** 2).sum() + lam * ((c ** 2).sum() - (d ** 2).sum())


def split_quadruplets(z: torch.Tensor) -> torch.Tensor:
    """(4Q, D) batch -> (4, Q, D): rows X_km, X_kn, X_lm, X_ln."""
    if z.shape[0] % 4:
        raise ValueError(f"a quadruplet batch needs a multiple of 4 rows, got {z.shape[0]}")
    return z.reshape(-1, 4, z.shape[-1]).transpose(0, 1)


def reconstruction_loss(recon: torch.Tensor, target: torch.Tensor,
                        x_std: torch.Tensor | None = None) -> torch.Tensor:
    """Mean absolute error over all coordinates: normalised by ``x_std`` (N, 3) if given, else m."""
    diff = (recon - target).abs()
    return (diff / x_std).mean() if x_std is not None else diff.mean()


def quadruplet_loss(recon: torch.Tensor, target: torch.Tensor, z_skel: torch.Tensor,
                    z_soft: torch.Tensor, *, beta: float = 0.42, lam: float = 0.043,
                    normalize_by_batch: bool = False, x_std: torch.Tensor | None = None,
                    normalize_columns: bool = True) -> dict[str, torch.Tensor]:
    """``L = L_R + beta * L_Q`` on a batch of quadruplets (rows ``4q + 0..3`` = km, kn, lm, ln).

    ``recon``, ``target`` (4Q, N, 3) metres; ``z_skel``, ``z_soft`` (4Q, D) encoder latents (no
    measurements); ``x_std`` (N, 3) the model's input std: given, ``recon`` is normalised-space
    L1 (the default training loss), else metres. Defaults beta, lam: the paper's male model.
    Returns ``total``, ``recon``, ``recon_m``, ``bt`` (= L_Q) and per matrix ``bt_<name>``,
    ``diag_<name>`` (mean C_ii) and ``offdiag_rms_<name>``; names as in :data:`PAIRS`.
    """
    out = {"recon": reconstruction_loss(recon, target, x_std)}
    out["recon_m"] = reconstruction_loss(recon, target).detach() if x_std is not None \
        else out["recon"].detach()
    parts = {"skel": split_quadruplets(z_skel), "soft": split_quadruplets(z_soft)}
    bt = recon.new_zeros(())
    for name, (part, a, b) in PAIRS.items():
        c = cross_correlation(parts[part][a], parts[part][b], normalize_by_batch, normalize_columns)
        term = redundancy_loss(c, lam)
        bt = bt + term
        d = torch.diagonal(c)
        n_off = max(c.numel() - d.numel(), 1)
        out[f"bt_{name}"] = term.detach()
        out[f"diag_{name}"] = d.mean().detach()
        off = ((c ** 2).sum() - (d ** 2).sum()).clamp_min(0) / n_off
        out[f"offdiag_rms_{name}"] = off.sqrt().detach()
    out["bt"] = bt
    out["total"] = out["recon"] + beta * bt
    return out
