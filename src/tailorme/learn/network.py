"""The TailorMe autoencoder: SpiralNet++ (Gong et al. 2019) on the two-layer sample (section 4.1).

A pure functional core (:func:`spiral_conv`, :func:`pool_down`, :func:`pool_up`: gathers plus a
linear map / weighted sum, batched, float32, any device) under thin ``nn.Module`` s.

Network (:class:`TailorMeNet`, the reference ``AE`` layout of SpiralNet++):

* input (B, 37143, 3) metres, normalised per coordinate by the training mean / std (buffers
  ``x_mean``, ``x_std``, set with :meth:`TailorMeNet.set_statistics`);
* encoder: for level l = 0..3, SpiralConv (channels [32, 32, 32, 64]) -> ELU -> down-sample
  (evaluated only at the vertices the down-sampling keeps, a selection); flatten;
  Linear(n_4 * 64 -> 96) split into z_skel (48) and z_soft (48);
* code (103) = [z_skel, m_skel (3), z_soft, m_soft (4)] (:mod:`tailorme.learn.latent`), the seven
  measurements (metres, :data:`tailorme.core.measure.MEASUREMENTS` order) z-scored by the buffers
  ``m_mean``, ``m_std``;
* decoder: Linear(103 -> n_4 * 64), for level l = 3..0 up-sample -> SpiralConv -> ELU
  (channels 64, 32, 32, 32), final SpiralConv(32 -> 3) without activation, de-normalised to m;
  :meth:`TailorMeNet.decode_plan` restricts a decode to some output rows (:class:`DecodePlan`).

Weights: Xavier-uniform, zero biases (as the reference).
"""

from __future__ import annotations

import json
import warnings
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from .latent import DEFAULT_LAYOUT, LatentLayout


@dataclass(frozen=True)
class ModelConfig:
    """Architecture of :class:`TailorMeNet`; the code's sizes and measurement names come from
    its :class:`~tailorme.learn.latent.LatentLayout` (JSON-serialisable, flat keys)."""

    channels: tuple[int, ...] = (32, 32, 32, 64)
    spiral_length: int = 9
    layout: LatentLayout = DEFAULT_LAYOUT
    #: False: the ablation without measurement injection (issue 13): the code still carries
    #: the measurements (so the latent Gaussian relates them to the latents) but the decoder
    #: reads them as zero, i.e. sees the encoder's latents only; same architecture and
    #: parameter count. Such a model edits only along the population regression
    #: (``EditConfig(direction="conditional")``).
    inject_measurements: bool = True

    @property
    def n_skel(self) -> int:
        return self.layout.n_skel

    @property
    def n_soft(self) -> int:
        return self.layout.n_soft

    @property
    def n_skel_meas(self) -> int:
        return self.layout.n_skel_meas

    @property
    def n_soft_meas(self) -> int:
        return self.layout.n_soft_meas

    @property
    def measurements(self) -> tuple[str, ...]:
        return self.layout.measurements

    @property
    def n_latent(self) -> int:
        """Encoder output size (96)."""
        return self.layout.n_latent

    @property
    def n_code(self) -> int:
        """Decoder input size (103)."""
        return self.layout.size

    def to_json(self) -> str:
        """Flat keys (channels, spiral_length, n_skel, n_soft, n_skel_meas, n_soft_meas,
        measurements), the format every checkpoint holds."""
        lay = self.layout
        d = {"channels": list(self.channels), "spiral_length": self.spiral_length,
             "n_skel": lay.n_skel, "n_soft": lay.n_soft,
             "n_skel_meas": lay.n_skel_meas, "n_soft_meas": lay.n_soft_meas,
             "measurements": list(lay.measurements)}
        if not self.inject_measurements:   # absent in the checkpoints written before it
            d["inject_measurements"] = False
        return json.dumps(d, sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> "ModelConfig":
        d = json.loads(text)
        names, k = tuple(d["measurements"]), int(d["n_skel_meas"])
        if len(names) != k + int(d["n_soft_meas"]):
            raise ValueError("measurements must name n_skel_meas + n_soft_meas entries")
        layout = LatentLayout(int(d["n_skel"]), int(d["n_soft"]), names[:k], names[k:])
        return cls(tuple(d["channels"]), int(d["spiral_length"]), layout,
                   bool(d.get("inject_measurements", True)))


# --------------------------------------------------------------------------------------------
# functional core


def transpose_csr(index: torch.Tensor, n_in: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``(crow, col)`` of the CSR matrix G^T (n_in, M) of the gather ``x[index]`` (M,)."""
    index = index.reshape(-1)
    crow = torch.zeros(n_in + 1, dtype=torch.long, device=index.device)
    crow[1:] = torch.bincount(index, minlength=n_in).cumsum(0)
    return crow, torch.argsort(index, stable=True)


#: Largest batch whose gather backward uses the CSR product (measured: 4x faster at B = 1,
#: slower at B = 16 on 2 cores).
CSR_MAX_BATCH = 4


class _Gather(torch.autograd.Function):
    """``x.index_select(1, index)`` whose backward is a CSR product with G^T per batch row
    (on CPU 4x faster than the scatter-add ``index_select`` backs up with)."""

    @staticmethod
    def forward(ctx, x, index, crow, col):
        ctx.n_in, ctx.crow, ctx.col = x.shape[1], crow, col
        return x.index_select(1, index)

    @staticmethod
    def backward(ctx, grad):
        crow = ctx.crow
        if len(crow) - 1 < ctx.n_in:  # trailing rows no index refers to
            crow = torch.cat([crow, crow[-1:].expand(ctx.n_in + 1 - len(crow))])
        gt = _csr(crow, ctx.col, torch.ones(len(ctx.col), dtype=grad.dtype, device=grad.device),
                  (ctx.n_in, grad.shape[1]))
        return torch.stack([gt @ g.contiguous() for g in grad]), None, None, None


def gather(x: torch.Tensor, index: torch.Tensor, transpose=None) -> torch.Tensor:
    """(B, n_in, C) -> (B, M, C) rows ``index`` (M,); ``transpose`` = :func:`transpose_csr`
    of ``index`` selects the CSR backward, used on CPU for batches of at most
    :data:`CSR_MAX_BATCH` (fitting; at training batch sizes the scatter-add is as fast)."""
    if (transpose is None or not x.requires_grad or x.device.type != "cpu"
            or x.shape[0] > CSR_MAX_BATCH):
        return x.index_select(1, index)
    return _Gather.apply(x, index, *transpose)


def _csr(crow, col, values, size) -> torch.Tensor:
    with warnings.catch_warnings():  # "sparse CSR support is in beta"
        warnings.simplefilter("ignore", UserWarning)
        return torch.sparse_csr_tensor(crow, col, values, size=size, check_invariants=False)


@dataclass(frozen=True, eq=False)
class RowMix:
    """A fixed sparse mix of rows, y = M x (M (n_out, n_in) CSR, k entries per row, in the
    order given), and its transpose for the backward. Why: the up-sampling's and the
    projected output layer's gather + weighted sum as one CSR product each way are 8x faster
    than the gather, product and sum with their backward (level 0 of a fit decode on 2 cores:
    0.84 -> 0.10 ms forward); every row sums its entries in the same order as before, so
    the up-sampling is bit for bit the gather form's."""

    m: torch.Tensor
    mt: torch.Tensor

    def __deepcopy__(self, memo):  # constant tables (and sparse storage cannot be copied)
        return self


def row_mix(index: torch.Tensor, weight: torch.Tensor | None, n_in: int,
            transpose: tuple | None = None) -> RowMix:
    """The :class:`RowMix` of ``y_v = sum_k weight[v, k] x[index[v, k]]`` (``index`` (n, k)
    int64, ``weight`` (n, k), None for ones) over ``n_in`` input rows; ``transpose``: the
    :func:`transpose_csr` of ``index`` when built already (its rows are M^T's)."""
    n, k = index.shape
    crow = torch.arange(0, n * k + 1, k, dtype=torch.long, device=index.device)
    values = (torch.ones(n * k, dtype=torch.float32, device=index.device) if weight is None
              else weight.reshape(-1).to(torch.float32))
    t_crow, t_col = transpose_csr(index, n_in) if transpose is None else transpose
    # entry p = v * k + j of the flat index sits in row index[v, j] of M^T, column v
    return RowMix(_csr(crow, index.reshape(-1), values, (n, n_in)),
                  _csr(t_crow, t_col // k, values[t_col], (n_in, n)))


class _Mix(torch.autograd.Function):
    """``M x[b]`` per batch row with the backward ``M^T g[b]`` (:class:`RowMix`)."""

    @staticmethod
    def forward(ctx, x, m, mt):
        ctx.mt = mt
        return torch.stack([m @ xb for xb in x])

    @staticmethod
    def backward(ctx, grad):
        return torch.stack([ctx.mt @ g.contiguous() for g in grad]), None, None


def mix_rows(x: torch.Tensor, mix: RowMix) -> torch.Tensor:
    """(B, n_in, C) float32 -> (B, n_out, C): :class:`RowMix` ``mix`` applied per batch row."""
    return _Mix.apply(x.contiguous(), mix.m, mix.mt)


def _mixes(x: torch.Tensor, mix: RowMix | None) -> bool:
    """Whether to evaluate a gather + sum as ``mix``: on CPU, in float32, for batches of at
    most :data:`CSR_MAX_BATCH` (the fits; training keeps the gather form)."""
    return (mix is not None and x.device.type == "cpu" and x.dtype == torch.float32
            and 0 < x.shape[0] <= CSR_MAX_BATCH)


def projected_index(spiral: torch.Tensor) -> torch.Tensor:
    """(N * S,) rows of the projected table read by the "project, then gather" form of
    :func:`spiral_conv`: entry (v, k) reads row ``spiral[v, k] * S + k``."""
    s = spiral.shape[1]
    return (spiral * s + torch.arange(s, device=spiral.device)).reshape(-1)


def spiral_conv(x: torch.Tensor, spiral: torch.Tensor, weight: torch.Tensor,
                bias: torch.Tensor | None, transpose=None, projected=None,
                mix: RowMix | None = None) -> torch.Tensor:
    """(B, N, C) -> (B, N, C_out): gather the S spiral neighbours, concatenate, linear map.

    ``spiral`` (N, S) int64; ``weight`` (C_out, S * C); neighbour-major order (entry s of the
    spiral gives columns ``s*C .. s*C + C - 1``). When C_out < C the same map is evaluated as
    "project, then gather and sum" (``y_v = sum_s W_s x_spiral[v,s]``), which moves C_out / C of
    the memory (the final 32 -> 3 layer). ``transpose``: see :func:`gather`; ``projected``:
    ``(index, crow, col)``, :func:`projected_index` and its :func:`transpose_csr`, the same
    for the projected form (its scatter-add backward was a fifth of a fit step on 2 cores);
    ``mix``: the projected form's gather and sum as a :class:`RowMix` (see :func:`_mixes`).
    """
    b, n_in, c = x.shape
    n, s = spiral.shape
    o = weight.shape[0]
    if o < c:
        w = weight.reshape(o, s, c).permute(2, 1, 0).reshape(c, s * o)
        p = (x @ w).reshape(b, n_in * s, o)  # row u * s + k: W_k x_u
        if _mixes(p, mix):
            y = mix_rows(p, mix)
            return y if bias is None else y + bias
        index, tr = ((projected_index(spiral), None) if projected is None
                     else (projected[0], projected[1:]))
        y = gather(p, index, tr).reshape(b, n, s, o).sum(2)
        return y if bias is None else y + bias
    g = gather(x, spiral.reshape(-1), transpose).reshape(b, n, s * c)
    return F.linear(g, weight, bias)


def pool_down(x: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """(B, n_fine, C) -> (B, n_coarse, C): D x with D the one-hot selection ``index``."""
    return x.index_select(1, index)


def pool_up(x: torch.Tensor, index: torch.Tensor, weight: torch.Tensor,
            transpose=None, mix: RowMix | None = None) -> torch.Tensor:
    """(B, n_coarse, C) -> (B, n_fine, C): U x with rows ``index`` (n_fine, 3), ``weight``;
    ``mix``: U as a :class:`RowMix` (see :func:`_mixes`)."""
    if _mixes(x, mix):
        return mix_rows(x, mix)
    b, _, c = x.shape
    n, k = index.shape
    g = gather(x, index.reshape(-1), transpose).reshape(b, n, k, c)
    return (g * weight[None, :, :, None]).sum(2)


@dataclass(frozen=True, eq=False)
class ConvTables:
    """Index tables of one :func:`spiral_conv`: ``spiral`` (N, S) rows of its input, the
    :func:`transpose_csr` of its gather and, for the projected form, its projected rows and
    their transpose (``(index, crow, col)``)."""

    spiral: torch.Tensor
    transpose: tuple | None = None
    projected: tuple | None = None
    mix: RowMix | None = None  # the projected form as a RowMix


@dataclass(frozen=True, eq=False)
class UpTables:
    """Index tables of one :func:`pool_up`: ``index`` (n_fine, 3) rows of its input, ``weight``
    (n_fine, 3) and the :func:`transpose_csr` of its gather."""

    index: torch.Tensor
    weight: torch.Tensor
    transpose: tuple | None = None
    mix: RowMix | None = None


def _renumber(index: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(kept, local)``: the sorted distinct entries of ``index`` and ``index`` renumbered
    into them (``kept[local] == index``)."""
    return torch.unique(index, return_inverse=True)


def _plan_tables(spiral: torch.Tensor, n_read: int, projected: bool, cpu: bool) -> ConvTables:
    """The :class:`ConvTables` of a layer evaluated on the rows of ``spiral`` (N, S), renumbered
    into the ``n_read`` rows it reads; ``projected``: the layer's "project, then gather" form
    (the same tables as the full layer's, so the rows are bit for bit the full layer's)."""
    if not projected:
        return ConvTables(spiral, transpose_csr(spiral, n_read))
    index, n_in = projected_index(spiral), n_read * spiral.shape[1]
    tr = transpose_csr(index, n_in)
    return ConvTables(spiral, None, (index, *tr),
                      row_mix(index.reshape(spiral.shape), None, n_in, tr) if cpu else None)


@dataclass(frozen=True, eq=False)
class DecodePlan:
    """A decode restricted to output rows ``rows`` (R,): each layer is evaluated only at the
    rows the next finer layer reads (``up`` / ``conv`` per level, coarse to fine as the decoder
    runs; ``top`` the rows of the linear layer's output kept, None for all). The output of
    those rows is bit for bit the full decode's. Why: a fit reads only the skin (the paper's
    L1) or the skin outside E (the fast fit), and the 37,143-row level-0 layers dominate a
    decode: the skin outside E costs 0.4 of a full forward and backward on 2 cores."""

    rows: torch.Tensor
    top: torch.Tensor | None
    up: tuple
    conv: tuple
    out: ConvTables

    @property
    def n_rows(self) -> int:
        return len(self.rows)


# --------------------------------------------------------------------------------------------
# modules


class SpiralConv(nn.Module):
    """SpiralNet++ convolution on a fixed spiral table (N, S)."""

    def __init__(self, in_channels: int, out_channels: int, spiral):
        super().__init__()
        self.register_buffer("spiral", torch.as_tensor(np.asarray(spiral), dtype=torch.long),
                             persistent=False)
        self.in_channels, self.out_channels = in_channels, out_channels
        self.linear = nn.Linear(in_channels * self.spiral.shape[1], out_channels)
        nn.init.xavier_uniform_(self.linear.weight)
        nn.init.zeros_(self.linear.bias)
        n_in = int(self.spiral.max()) + 1
        crow, col = transpose_csr(self.spiral, n_in)
        self.register_buffer("t_crow", crow, persistent=False)
        self.register_buffer("t_col", col, persistent=False)
        if out_channels < in_channels:  # the "project, then gather" form
            index = projected_index(self.spiral)
            crow, col = transpose_csr(index, n_in * self.spiral.shape[1])
            self.register_buffer("p_index", index, persistent=False)
            self.register_buffer("p_crow", crow, persistent=False)
            self.register_buffer("p_col", col, persistent=False)
        self._mix = None  # the projected form's RowMix, built on first use on the CPU

    def tables(self) -> "ConvTables":
        """The full-resolution tables of this layer."""
        if self.out_channels >= self.in_channels:
            return ConvTables(self.spiral, (self.t_crow, self.t_col))
        if self._mix is None and self.spiral.device.type == "cpu":
            self._mix = row_mix(self.p_index.reshape(self.spiral.shape), None,
                                len(self.p_crow) - 1, (self.p_crow, self.p_col))
        return ConvTables(self.spiral, (self.t_crow, self.t_col),
                          (self.p_index, self.p_crow, self.p_col), self._mix)

    def forward(self, x: torch.Tensor, tables: "ConvTables | None" = None) -> torch.Tensor:
        """``tables``: the layer on other rows (a :class:`DecodePlan` level), else all."""
        tb = tables or self.tables()
        return spiral_conv(x, tb.spiral, self.linear.weight, self.linear.bias, tb.transpose,
                           tb.projected, tb.mix)


class Down(nn.Module):
    def __init__(self, index):
        super().__init__()
        self.register_buffer("index", torch.as_tensor(np.asarray(index), dtype=torch.long),
                             persistent=False)

    def forward(self, x):
        return pool_down(x, self.index)


class Up(nn.Module):
    def __init__(self, index, weight):
        super().__init__()
        self.register_buffer("index", torch.as_tensor(np.asarray(index), dtype=torch.long),
                             persistent=False)
        self.register_buffer("weight", torch.as_tensor(np.asarray(weight), dtype=torch.float32),
                             persistent=False)
        crow, col = transpose_csr(self.index, int(self.index.max()) + 1)
        self.register_buffer("t_crow", crow, persistent=False)
        self.register_buffer("t_col", col, persistent=False)
        self._mix = None  # the RowMix of U, built on first use on the CPU

    def tables(self) -> "UpTables":
        if self._mix is None and self.index.device.type == "cpu":
            self._mix = row_mix(self.index, self.weight, len(self.t_crow) - 1,
                                (self.t_crow, self.t_col))
        return UpTables(self.index, self.weight, (self.t_crow, self.t_col), self._mix)

    def forward(self, x, tables: "UpTables | None" = None):
        tb = tables or self.tables()
        return pool_up(x, tb.index, tb.weight, tb.transpose, tb.mix)


class TailorMeNet(nn.Module):
    """The autoencoder on a :class:`tailorme.learn.hierarchy.Hierarchy` (levels = len(channels)).

    Until :meth:`set_statistics` / :meth:`fit_statistics` is called the normalisation is the
    hierarchy's reference positions with a 1 cm std, and measurements are not rescaled.
    Spirals and pooling tables are non-persistent buffers (rebuilt from the hierarchy; the
    state dict holds the weights and the four statistics buffers; ``hierarchy_key`` names the
    hierarchy a checkpoint belongs to).
    """

    def __init__(self, hierarchy, config: ModelConfig | None = None):
        super().__init__()
        cfg = config or ModelConfig()
        L = len(cfg.channels)
        if hierarchy.n_levels != L:
            raise ValueError(f"{len(cfg.channels)} channels need a hierarchy of that many levels, "
                             f"got {hierarchy.n_levels}")
        if hierarchy.spirals[0].shape[1] < cfg.spiral_length:
            raise ValueError(f"hierarchy spirals are shorter than {cfg.spiral_length}")
        self.config, self.layout = cfg, cfg.layout
        self.hierarchy_key = hierarchy.key
        self.n_vertices = hierarchy.n(0)
        self.n_coarse = hierarchy.n(L)
        spir = [s[:, :cfg.spiral_length] for s in hierarchy.spirals]
        ch = cfg.channels
        self.enc = nn.ModuleList(SpiralConv(3 if l == 0 else ch[l - 1], ch[l], spir[l])
                                 for l in range(L))
        self.down = nn.ModuleList(Down(d) for d in hierarchy.down)
        # each encoder conv is evaluated only at the vertices its down-sampling keeps (a
        # selection, so the same features; the rest were computed and dropped: 2.7 of the
        # 5.4 ms of an encoder pass on 2 cores)
        for l, (conv, down) in enumerate(zip(self.enc, self.down)):
            self.register_buffer(f"enc_spiral{l}", conv.spiral[down.index], persistent=False)
        self.enc_lin = nn.Linear(self.n_coarse * ch[-1], cfg.n_latent)
        self.dec_lin = nn.Linear(cfg.n_code, self.n_coarse * ch[-1])
        self.up = nn.ModuleList(Up(i, w) for i, w in zip(hierarchy.up_index, hierarchy.up_weight))
        # decoder block at level l: channels[l + 1] (channels[-1] at the coarsest) -> channels[l]
        self.dec = nn.ModuleList(SpiralConv(ch[l + 1] if l < L - 1 else ch[-1], ch[l], spir[l])
                                 for l in range(L))
        self.out = SpiralConv(ch[0], 3, spir[0])
        for lin in (self.enc_lin, self.dec_lin):
            nn.init.xavier_uniform_(lin.weight)
            nn.init.zeros_(lin.bias)
        n, m = self.n_vertices, len(cfg.measurements)
        ref = torch.as_tensor(hierarchy.vertices[0], dtype=torch.float32)
        self.register_buffer("x_mean", ref.clone())
        self.register_buffer("x_std", torch.full((n, 3), 0.01))
        self.register_buffer("m_mean", torch.zeros(m))
        self.register_buffer("m_std", torch.ones(m))
        mask = torch.ones(cfg.n_code)
        for part in ("m_skel", "m_soft"):
            mask[self.layout.slices[part]] = 0.0
        self.register_buffer("_latent_mask", mask, persistent=False)

    # statistics ------------------------------------------------------------------------------

    @torch.no_grad()
    def set_statistics(self, x_mean, x_std, m_mean, m_std, min_std: float = 1e-4) -> None:
        """Set the normalisation: (N, 3) coordinate mean / std (m), (7,) measurement mean / std.

        Stds are floored at ``min_std`` (a coordinate that never varies stays finite).
        """
        for name, v, shape in (("x_mean", x_mean, (self.n_vertices, 3)),
                               ("x_std", x_std, (self.n_vertices, 3)),
                               ("m_mean", m_mean, self.m_mean.shape),
                               ("m_std", m_std, self.m_std.shape)):
            t = torch.as_tensor(np.asarray(v), dtype=torch.float32)
            if tuple(t.shape) != tuple(shape):
                raise ValueError(f"{name} must have shape {tuple(shape)}, got {tuple(t.shape)}")
            if name.endswith("std"):
                t = t.clamp_min(min_std)
            getattr(self, name).copy_(t)

    def fit_statistics(self, samples, measurements) -> None:
        """Statistics from training data: samples (S, N, 3) m, measurements (S, 7) m."""
        x = np.asarray(samples, dtype=np.float64)
        m = np.asarray(measurements, dtype=np.float64)
        self.set_statistics(x.mean(0), x.std(0), m.mean(0), m.std(0))

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.x_mean) / self.x_std

    def denormalize(self, y: torch.Tensor) -> torch.Tensor:
        return y * self.x_std + self.x_mean

    def normalize_measurements(self, m: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, 7) metres -> (m_skel (B, 3), m_soft (B, 4)) z-scores."""
        z = (m - self.m_mean) / self.m_std
        k = self.layout.n_skel_meas
        return z[:, :k], z[:, k:]

    # network ---------------------------------------------------------------------------------

    def _check(self, x: torch.Tensor) -> None:
        if x.ndim != 3 or x.shape[1:] != (self.n_vertices, 3):
            raise ValueError(f"input must be (B, {self.n_vertices}, 3), got {tuple(x.shape)}")

    def encode(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, N, 3) metres -> (z_skel (B, 48), z_soft (B, 48))."""
        self._check(x)
        h = self.normalize(x)
        for l, conv in enumerate(self.enc):  # conv -> ELU -> down-sample, at the kept rows
            h = F.elu(conv(h, ConvTables(getattr(self, f"enc_spiral{l}"))))
        z = self.enc_lin(h.reshape(h.shape[0], -1))
        return z[:, :self.layout.n_skel], z[:, self.layout.n_skel:]

    def code(self, x: torch.Tensor, measurements: torch.Tensor) -> torch.Tensor:
        """(B, 103) latent code of inputs ``x`` with their measurements (B, 7) in metres."""
        z_skel, z_soft = self.encode(x)
        m_skel, m_soft = self.normalize_measurements(measurements)
        return self.layout.build(z_skel, m_skel, z_soft, m_soft)

    def decode(self, code: torch.Tensor, plan: DecodePlan | None = None) -> torch.Tensor:
        """(B, 103) -> (B, N, 3) metres; with a :class:`DecodePlan` (B, R, 3): its rows only."""
        if code.ndim != 2 or code.shape[1] != self.config.n_code:
            raise ValueError(f"code must be (B, {self.config.n_code}), got {tuple(code.shape)}")
        if not self.config.inject_measurements:
            code = code * self._latent_mask
        h = self.dec_lin(code).reshape(code.shape[0], self.n_coarse, -1)
        if plan is not None and plan.top is not None:
            h = h[:, plan.top]
        for l in range(len(self.dec) - 1, -1, -1):
            up, conv = (None, None) if plan is None else (plan.up[l], plan.conv[l])
            h = F.elu(self.dec[l](self.up[l](h, up), conv))
        if plan is None:
            return self.denormalize(self.out(h))
        return self.out(h, plan.out) * self.x_std[plan.rows] + self.x_mean[plan.rows]

    def level_rows(self, level: int) -> np.ndarray:
        """(n_level,) int64 rows of the output (level 0) kept at hierarchy level ``level``
        (down-sampling is a selection, so they are evenly spread over both meshes)."""
        if not 0 <= level <= len(self.down):
            raise ValueError(f"level must be within 0 .. {len(self.down)}")
        rows = torch.arange(self.n_vertices, device=self.x_mean.device)
        for down in self.down[:level]:
            rows = rows[down.index]
        return rows.cpu().numpy()

    def decode_plan(self, rows) -> DecodePlan:
        """The :class:`DecodePlan` of output rows ``rows`` (R,) (on this module's device;
        build it after moving the module)."""
        rows = torch.as_tensor(np.asarray(rows), dtype=torch.long, device=self.x_mean.device)
        if rows.ndim != 1 or not len(rows) or rows.min() < 0 or rows.max() >= self.n_vertices:
            raise ValueError(f"rows must be a non-empty 1-d array of rows < {self.n_vertices}")
        cpu = rows.device.type == "cpu"
        need, local = _renumber(self.out.spiral[rows])  # level-0 features the output reads
        out = _plan_tables(local, len(need), True, cpu)
        up, conv = [None] * len(self.dec), [None] * len(self.dec)
        for l in range(len(self.dec)):  # fine to coarse: what each layer reads of the coarser
            read, local = _renumber(self.dec[l].spiral[need])
            dec = self.dec[l]
            conv[l] = _plan_tables(local, len(read), dec.out_channels < dec.in_channels, cpu)
            need, local = _renumber(self.up[l].index[read])
            w, tr = self.up[l].weight[read], transpose_csr(local, len(need))
            up[l] = UpTables(local, w, tr, row_mix(local, w, len(need), tr) if cpu else None)
        top = None if len(need) == self.n_coarse else need
        return DecodePlan(rows, top, tuple(up), tuple(conv), out)

    def forward(self, x: torch.Tensor, measurements: torch.Tensor):
        """``(recon (B, N, 3) m, z_skel, z_soft)``; measurements (B, 7) metres."""
        z_skel, z_soft = self.encode(x)
        m_skel, m_soft = self.normalize_measurements(measurements)
        recon = self.decode(self.layout.build(z_skel, m_skel, z_soft, m_soft))
        return recon, z_skel, z_soft


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


def param_count_formula(n_coarse: int, cfg: ModelConfig | None = None) -> int:
    """Trainable parameters of :class:`TailorMeNet` for a coarsest level of ``n_coarse``."""
    cfg = cfg or ModelConfig()
    ch, s, L = cfg.channels, cfg.spiral_length, len(cfg.channels)
    conv = lambda i, o: s * i * o + o  # noqa: E731
    enc = sum(conv(3 if l == 0 else ch[l - 1], ch[l]) for l in range(L))
    dec = sum(conv(ch[l + 1] if l < L - 1 else ch[-1], ch[l]) for l in range(L)) + conv(ch[0], 3)
    dense = n_coarse * ch[-1] * cfg.n_latent + cfg.n_latent \
        + cfg.n_code * n_coarse * ch[-1] + n_coarse * ch[-1]
    return enc + dec + dense
