"""Evaluation of a trained model on a split (paper section 6.2).

CLI: ``tailorme evaluate CHECKPOINT [--population DIR] [--split test] [--json F] [--png F]``
prints the metrics as JSON. Without ``--population`` the split is rebuilt from the recipe the
checkpoint records (:func:`training_population`, cached), so a shipped model evaluates on any
machine.

:func:`evaluate` reports, on the split's own subjects (X_ii, autoencoder reconstruction):

* ``wrap_mae_mm``, ``skin_mae_mm``, ``mae_mm``: mean absolute error (Eq. 6, ``1/(3n) ||X -
  X'||_1``) per sample in mm, mean over samples (``*_sd_mm``: sd over samples);
* ``max_vertex_error_mm``: the largest per-vertex Euclidean error of the reconstruction
  averaged over the samples, with a skin heatmap PNG (``png_path``); the paper's Fig. 7
  (13.9 mm female, 11.5 mm male) is the same statistic of fits from the skin alone, which
  ``tailorme report`` gives as ``fit_max_skin_vertex_error_mm``;
* ``bt_diag_mean``, ``bt_offdiag_rms``: the four quadruplet cross-correlation matrices (Eq. 4,
  as in training) on quadruplets of the split, mean diagonal and RMS off-diagonal entry
  (identity: 1 and 0), averaged over the four matrices (per matrix under ``bt``);
* decoupling: ``decoupling_wrap_mm``, the mean Euclidean displacement of the decoded wrap when
  only the soft-tissue latents z_soft move by +-2 SD (SD per latent over the encoded split),
  and ``decoupling_skin_mm``, the mean displacement of the decoded skin outside E when only
  z_skel moves by +-2 SD (all latents of the part at once, both signs averaged; measurements
  unchanged; kept under its name, without a reference to judge it by);
* latent swap (the headline decoupling measure, ours): on the same quadruplets of
  Cartesian-product samples, each sample decoded from the skeleton part of the code of the
  sample sharing its skeleton and the soft-tissue part of the one sharing its tissue
  (:func:`latent_swap`), against the true sample: ``swap_wrap_mae_mm``,
  ``swap_skin_mae_mm``, ``swap_mae_mm``, with the reconstruction MAE of the same samples
  beside them (``swap_recon_*``; the swap can be no better than that);
* ``tissue_latent_wrap_to_skin``: per soft-tissue latent moved alone by +-2 SD, the ratio of
  the decoded wrap's to the skin's mean displacement (:func:`tissue_latent_response`; median,
  worst, per latent): "the tissue latents leave the skeleton alone" as a number;
* ``population``: the split's recipe and hash, whether the hash equals the one recorded at
  training (``hash_matches``: the same bits; None when the checkpoint records none), and the
  largest difference of a subject's measurement from the one recorded at training
  (``max_measurement_diff_mm``, over the ``subjects_compared``; recorded to 1e-4 mm: a split
  rebuilt in other Anny batches agrees to float noise, below 0.001 mm, though its bits may
  differ); ``checkpoint``: the checkpoint's file name and tensor checksum (no paths).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import torch

from ..errors import InvalidInputError
from ..core.template import N_WRAP


def _subjects(population, split: str):
    subs = population.split(split)
    if not subs:
        raise InvalidInputError(f"the population has no {split!r} subjects")
    return subs


def _quadruplet_samples(subs, x, m, template, n_quads: int, seed: int):
    """(xs (4Q, 37143, 3) float32, ms (4Q, 7) float32) tensors: Cartesian-product samples of
    ``n_quads`` quadruplets of the subjects ``subs`` (their samples ``x`` and measurements
    ``m``; rows as :func:`~.data.quadruplet_pairs`), or None with fewer than two subjects."""
    from .data import SampleGenerator, epoch_quadruplets, population_hash, quadruplet_pairs

    if len(subs) < 2:
        return None
    gen = SampleGenerator(x, m, template, population_hash(subs, template))
    xs, ms = gen.generate(*quadruplet_pairs(epoch_quadruplets(len(subs), n_quads, seed, 0)))
    return torch.from_numpy(xs), torch.from_numpy(ms.astype(np.float32))


@torch.no_grad()
def _bt_stats(model, xs: torch.Tensor) -> dict:
    """The four quadruplet cross-correlation matrices (Eq. 4) of the product samples ``xs``."""
    from .latent import PAIRS, cross_correlation, split_quadruplets

    zs, zt = [], []
    for s in range(0, len(xs), 8):
        a, b = model.encode(xs[s:s + 8])
        zs.append(a)
        zt.append(b)
    parts = {"skel": split_quadruplets(torch.cat(zs)), "soft": split_quadruplets(torch.cat(zt))}
    out = {}
    for name, (part, i, j) in PAIRS.items():
        c = cross_correlation(parts[part][i].double(), parts[part][j].double())
        d = torch.diagonal(c)
        off = ((c ** 2).sum() - (d ** 2).sum()) / max(c.numel() - d.numel(), 1)
        out[name] = {"diag_mean": float(d.mean()), "offdiag_rms": float(off.clamp_min(0).sqrt())}
    return out


@torch.no_grad()
def _decoupling(model, x: torch.Tensor, m: torch.Tensor, template, k: float = 2.0) -> dict:
    code = model.code(x, m)
    s = model.layout.slices
    sd = code.std(0, unbiased=len(code) > 1) if len(code) > 1 else torch.ones(code.shape[1])
    base = model.decode(code)
    outside = torch.from_numpy(np.flatnonzero(~template.excluded_mask))
    res = {}
    for part, region in (("z_soft", "wrap"), ("z_skel", "skin")):
        disp = []
        for sign in (1.0, -1.0):
            c2 = code.clone()
            c2[:, s[part]] += sign * k * sd[s[part]]
            d = (model.decode(c2) - base).double().norm(dim=2) * 1000.0
            disp.append(d[:, :N_WRAP].mean(1) if region == "wrap"
                        else d[:, N_WRAP:][:, outside].mean(1))
        res[region] = float(torch.stack(disp).mean())
    return res


@torch.no_grad()
def latent_swap(model, xs: torch.Tensor, ms: torch.Tensor, batch: int = 8) -> dict:
    """Latent swap against the Cartesian ground truth (ours; issue 13): ``xs`` (4Q, 37143, 3)
    samples of Q quadruplets in :func:`~.data.quadruplet_pairs` order (rows 4q + (km, kn, lm,
    ln): skeleton of subject k or l, soft tissue of m or n), ``ms`` (4Q, 7) their
    measurements. Each sample is decoded from the skeleton part (z_skel, m_skel) of the code
    of the other sample with its skeleton and the soft-tissue part (z_soft, m_soft) of the
    other with its tissue (X_kn from X_km and X_ln, and so for all four), and compared with
    the true sample. -> ``{"wrap", "skin", "all"}`` swap MAE (Eq. 6, mm, mean over the 4Q
    swaps), ``{"recon_wrap", "recon_skin", "recon_all"}`` the reconstruction MAE of the same
    samples, and ``n``."""
    from .data import swap_partners

    net = getattr(model, "module", model)
    skel_of, soft_of = (torch.from_numpy(i) for i in swap_partners(len(xs)))
    codes = torch.cat([net.code(xs[s:s + batch], ms[s:s + batch])
                       for s in range(0, len(xs), batch)])
    soft = torch.from_numpy(net.layout.part("soft"))
    swapped = codes[skel_of].clone()
    swapped[:, soft] = codes[soft_of][:, soft]
    out = {}
    for name, c in (("", swapped), ("recon_", codes)):
        d = torch.cat([(net.decode(c[s:s + batch]) - xs[s:s + batch]).double().abs()
                       for s in range(0, len(c), batch)]) * 1000.0
        out.update({f"{name}wrap": float(d[:, :N_WRAP].mean()),
                    f"{name}skin": float(d[:, N_WRAP:].mean()), f"{name}all": float(d.mean())})
    return {**out, "n": len(xs)}


@torch.no_grad()
def tissue_latent_response(model, x: torch.Tensor, m: torch.Tensor, template, k: float = 2.0,
                           batch: int = 8, latents=None) -> dict:
    """Per soft-tissue latent (each entry of z_soft alone moved by +-``k`` SD over the encoded
    ``x`` (B, 37143, 3), measurements ``m`` (B, 7), at most ``batch`` of them): the mean
    Euclidean displacement of the decoded wrap and of the skin outside E, and their ratio
    (wrap / skin: 0 when the latent leaves the skeleton alone). -> ``{"ratio": {"median",
    "worst", "per_latent"}, "wrap_mm", "skin_mm"}`` (per latent lists; ``latents``: code
    indices instead of all of z_soft)."""
    net = getattr(model, "module", model)
    code = net.code(x[:batch], m[:batch])
    sd = (code.std(0, unbiased=True) if len(code) > 1 else torch.ones(code.shape[1]))
    base = net.decode(code)
    outside = torch.from_numpy(np.flatnonzero(~template.excluded_mask))
    s = net.layout.slices["z_soft"]
    wrap, skin = [], []
    for j in (range(s.start, s.stop) if latents is None else latents):
        dw = ds = 0.0
        for sign in (1.0, -1.0):
            c2 = code.clone()
            c2[:, j] += sign * k * sd[j]
            d = (net.decode(c2) - base).double().norm(dim=2) * 1000.0
            dw += float(d[:, :N_WRAP].mean()) / 2
            ds += float(d[:, N_WRAP:][:, outside].mean()) / 2
        wrap.append(dw)
        skin.append(ds)
    ratio = np.asarray(wrap) / np.maximum(np.asarray(skin), 1e-12)
    return {"ratio": {"median": float(np.median(ratio)), "worst": float(ratio.max()),
                      "per_latent": ratio.tolist()}, "wrap_mm": wrap, "skin_mm": skin}


@torch.no_grad()
def reconstruction_errors(model, x: torch.Tensor, m: torch.Tensor, batch: int = 8) -> dict:
    """Per-sample MAE (Eq. 6) in mm of wrap, skin and both, and per-vertex Euclidean error."""
    from ..core.template import N_WRAP

    net = getattr(model, "module", model)
    was = net.training
    net.eval()
    out = {"mae": [], "wrap": [], "skin": [], "vertex": []}
    dev = next(net.parameters()).device
    for s in range(0, len(x), batch):
        xb, mb = x[s:s + batch].to(dev), m[s:s + batch].to(dev)
        recon, _, _ = net(xb, mb)
        d = (recon - xb).double() * 1000.0
        out["mae"].append(d.abs().mean((1, 2)).cpu())
        out["wrap"].append(d[:, :N_WRAP].abs().mean((1, 2)).cpu())
        out["skin"].append(d[:, N_WRAP:].abs().mean((1, 2)).cpu())
        out["vertex"].append(d.norm(dim=2).cpu())
    net.train(was)
    return {k: torch.cat(v).numpy() for k, v in out.items()}


def training_population(checkpoint, template, splits=("test",), progress=None):
    """The ``splits`` of the population ``checkpoint`` (a Checkpoint) was trained on, rebuilt
    from its recipe and cached (:func:`tailorme.population.anny.recipe_population`)."""
    from ..population.anny import recipe_population

    recipe = checkpoint.provenance.get("population", {}).get("recipe")
    if not recipe:
        raise InvalidInputError("the checkpoint records no population recipe (trained on a "
                                "folder of its own); pass --population DIR")
    return recipe_population(template, recipe, splits, progress)


def training_match(checkpoint, subs, measurements, template, split: str) -> dict:
    """Whether the subjects ``subs`` of ``split`` (with their (n, 7) ``measurements``, m) are
    the ones ``checkpoint`` recorded at training: ``hash`` of theirs, ``hash_matches`` (the
    same bits; None when nothing is recorded), and the largest difference of a subject's
    measurement from the recorded one (``max_measurement_diff_mm`` over the
    ``subjects_compared``). A generated population rebuilds exactly only with the template
    <-> Anny correspondence it was made with (:mod:`tailorme.population.correspondence`)."""
    from .data import population_hash

    trained = checkpoint.provenance.get("population", {}) or {}
    pop_hash = population_hash(subs, template)
    expect = trained.get("hashes", {}).get(split)
    known = trained.get("measurements", {}).get(split, {})
    pairs = [(row, known[s.id]) for s, row in zip(subs, measurements) if s.id in known]
    diff = (1000.0 * max(float(np.abs(np.asarray(a) - np.asarray(b)).max()) for a, b in pairs)
            if pairs else None)
    return {"hash": pop_hash, "hash_matches": None if expect is None else expect == pop_hash,
            "subjects_compared": len(pairs), "max_measurement_diff_mm": diff}


def evaluate(checkpoint, population, split: str = "test", json_path=None, png_path=None,
             template=None, n_quads: int = 16, seed: int = 0) -> dict:
    """Metrics of ``checkpoint`` (a :class:`~tailorme.learn.checkpoint.Checkpoint` or a path) on
    ``split`` of ``population``; optionally written as JSON and a skin-error heatmap PNG."""
    from .checkpoint import Checkpoint, load_checkpoint
    from .data import subject_arrays
    from ..core.template import load_template
    from ..population.subjects import recipe_hash

    template = template or load_template()
    if not isinstance(checkpoint, Checkpoint):
        checkpoint = load_checkpoint(checkpoint, template)
    name = checkpoint.path.name if checkpoint.path is not None else None
    model = checkpoint.model.cpu().eval()
    subs = _subjects(population, split)
    xa, ma = subject_arrays(subs, template)
    x, m = torch.from_numpy(xa.astype(np.float32)), torch.from_numpy(ma.astype(np.float32))
    err = reconstruction_errors(model, x, m)
    vert = err["vertex"].mean(0)  # (37143,) mean Euclidean error per vertex, mm
    quads = _quadruplet_samples(subs, xa, ma, template, n_quads, seed)
    bt = _bt_stats(model, quads[0]) if quads is not None else {}
    swap = latent_swap(model, *quads) if quads is not None else {}
    dec = _decoupling(model, x, m, template)
    resp = tissue_latent_response(model, x, m, template)

    def sd(v):
        return float(np.std(v, ddof=1)) if len(v) > 1 else 0.0

    recipe = population.meta.get("recipe")
    match = training_match(checkpoint, subs, ma, template, split)

    res = {
        "sex": checkpoint.sex or population.sex, "split": split, "n_samples": len(subs),
        "mae_mm": float(err["mae"].mean()), "mae_sd_mm": sd(err["mae"]),
        "wrap_mae_mm": float(err["wrap"].mean()), "wrap_mae_sd_mm": sd(err["wrap"]),
        "skin_mae_mm": float(err["skin"].mean()), "skin_mae_sd_mm": sd(err["skin"]),
        "max_vertex_error_mm": float(vert.max()),
        "max_skin_vertex_error_mm": float(vert[N_WRAP:].max()),
        "max_wrap_vertex_error_mm": float(vert[:N_WRAP].max()),
        "bt_diag_mean": float(np.mean([v["diag_mean"] for v in bt.values()])) if bt else None,
        "bt_offdiag_rms": float(np.mean([v["offdiag_rms"] for v in bt.values()])) if bt else None,
        "bt": bt, "n_quads": n_quads if bt else 0,
        "decoupling_wrap_mm": dec["wrap"], "decoupling_skin_mm": dec["skin"],
        "swap_wrap_mae_mm": swap.get("wrap"), "swap_skin_mae_mm": swap.get("skin"),
        "swap_mae_mm": swap.get("all"), "swap_recon_wrap_mae_mm": swap.get("recon_wrap"),
        "swap_recon_skin_mae_mm": swap.get("recon_skin"), "n_swaps": swap.get("n", 0),
        "tissue_latent_wrap_to_skin": resp["ratio"],
        "checkpoint": {"file": name, "sha256": checkpoint.meta.get("sha256")},
        "population": {"recipe": recipe, "recipe_hash": recipe_hash(recipe) if recipe else None,
                       **match},
    }
    if png_path is not None:
        skin_heatmap(png_path, template, vert[N_WRAP:],
                     f"{res['sex']} {split}: mean skin error (max {vert[N_WRAP:].max():.1f} mm)")
        # beside the JSON: by the name a copy of both keeps (a shipped model's)
        res["png"] = (os.path.relpath(png_path, Path(json_path).parent) if json_path is not None
                      else str(png_path))
    if json_path is not None:
        from ..core.io import write_text_atomic

        write_text_atomic(json_path, json.dumps(res, indent=1))
    return res


def skin_heatmap(path: str | os.PathLike, template, values_mm: np.ndarray, title: str) -> Path:
    """PNG of per-vertex skin values (mm) on the mean skin (paper Fig. 7)."""
    from ..core.render import MeshStyle, Panel, render_layers

    hi = float(np.nanmax(values_mm)) if np.isfinite(values_mm).any() else 1.0
    mesh = MeshStyle(template.mean_skin, template.skin_faces, scalars=values_mm, cmap="viridis",
                     clim=(0.0, max(hi, 1e-6)), label="error [mm]")
    return render_layers(path, [Panel(title, [mesh])], views=("front", "back"))
