"""The surface-PCA baseline (BodyVisualizer skin, OSSO-like wrap) against the shipped network,
on the same population split and by the same metric code (issue 13, item 2; first row).

Trains :class:`tailorme.learn.baselines.SurfacePCA` on the population's train split and
evaluates it and the shipped model of ``--sex`` on the test split:

* ``skin_mae_mm`` / ``max_skin_vertex_error_mm``: the skin autoencoded (PCA: projected and
  back; network: encoded with its true wrap and measurements and decoded);
* ``fit_wrap_mae_mm``: the wrap inferred from the skin alone (PCA: regression from the skin's
  coefficients; network: ``Fitter`` fast fit, the inferred skeleton);
* ``skin_from_measurements_mae_mm`` (PCA only: the seven measurements -> skin);
* ``n_parameters`` and the time per body; one PCA row per ``--k``;
* ``edit_motion_mm``: the mean skin displacement of the legs and of the arms when the arms
  are made 38 mm shorter (paper Fig. 10: PCA moves the legs; the network's edit local, with
  its region weights, and global, without);
* the linear factor model (:class:`~tailorme.learn.baselines.LinearFactorModel`, fitted on
  the train subjects and ``--pairs`` random cross pairs of the product) and the network on
  the Cartesian product of the test split (``evaluate``'s quadruplets): reconstruction
  (``recon_*``) and latent swap (``swap_*``) MAE; the factor model's wrap from the skin.

    .venv/bin/python bench/baselines.py --population POP --sex female \\
        --json bench/results/baselines-female.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np
import torch

from tailorme.core.io import write_text_atomic
from tailorme.core.template import N_WRAP, load_template
from tailorme.learn.baselines import (LinearFactorModel, SurfacePCA, evaluate_factor_model,
                                      evaluate_surface_pca, mae_mm, max_vertex_error_mm,
                                      region_motion_mm)
from tailorme.learn.latent import DEFAULT_LAYOUT
from tailorme.shape.edit import body_regions, leg_skin_vertices

#: The paper's Fig. 10 edit: the arms 38 mm shorter.
ARM_EDIT_M = -0.038
from tailorme.learn.data import (SampleGenerator, epoch_quadruplets, population_hash,
                                 quadruplet_pairs, subject_arrays)
from tailorme.learn.evaluate import latent_swap
from tailorme.population.subjects import load_folder
from tailorme.shape.fit import Fitter
from tailorme.shape.model import TailorMe


def network_edit_motion(model, x, m, regions: dict, n: int) -> dict:
    """Mean skin displacement per region of the -38 mm arm edit by delta manipulation on the
    codes of ``n`` test subjects (their true layers encoded), local and global (the region
    weights off): the paper's Fig. 10 comparison."""
    from tailorme.shape.edit import EditRequest, Editor

    ed, req = Editor(model), EditRequest(changes={"arm_length": ARM_EDIT_M})
    codes = model.encode(x[:n], m[:n])
    out = {}
    for name, local in (("local", True), ("global", False)):
        rows = []
        for code, skin in zip(codes, x[:n, N_WRAP:]):
            res = ed(code, req, scan=skin, local=local, stitch_head=False)
            rows.append(region_motion_mm(res.layers.skin - skin, regions))
        out[name] = {k: float(np.mean([r[k] for r in rows])) for k in regions}
    return out


def network_row(model, skins, wraps, x, m, n_fit: int) -> dict:
    """The shipped network's figures by the same metrics (autoencoder; fit-from-skin wrap)."""
    xt, mt = torch.from_numpy(x.astype(np.float32)), torch.from_numpy(m.astype(np.float32))
    t = time.perf_counter()
    with torch.no_grad():
        rec = torch.cat([model.net(xt[s:s + 8], mt[s:s + 8])[0]
                         for s in range(0, len(xt), 8)]).double().numpy()
    auto_s = (time.perf_counter() - t) / len(x)
    fitter = Fitter(model)
    t = time.perf_counter()
    fits = [fitter(s) for s in skins[:n_fit]]
    fit_s = (time.perf_counter() - t) / n_fit
    # the fit returns the wrap where the model stands (translation t): compare it there
    wr = np.stack([f.layers[0].wrap + f.translation[0] for f in fits])
    return {"skin_mae_mm": mae_mm(rec[:, N_WRAP:], skins),
            "max_skin_vertex_error_mm": max_vertex_error_mm(rec[:, N_WRAP:], skins),
            "fit_wrap_mae_mm": mae_mm(wr, wraps[:n_fit]),
            "max_wrap_vertex_error_mm": max_vertex_error_mm(wr, wraps[:n_fit]),
            "n_fit": n_fit, "n_parameters": int(sum(p.numel() for p in model.net.parameters())),
            "autoencode_s_per_skin": auto_s, "fit_s_per_skin": fit_s}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--population", required=True)
    p.add_argument("--sex", default="female")
    p.add_argument("--k", type=int, nargs="+", default=[8, 24, 48, 96],
                   help="PCA component counts (the network: 96 free latents)")
    p.add_argument("--fits", type=int, default=10, help="test skins the network fits")
    p.add_argument("--pairs", type=int, default=240, help="cross pairs (beside the subjects "
                   "themselves) the linear factor model is fitted on")
    p.add_argument("--quads", type=int, default=16, help="test quadruplets (evaluate's)")
    p.add_argument("--json")
    a = p.parse_args(argv)
    template = load_template()
    pop, _ = load_folder(a.population, template, sex=a.sex)
    tr, te = pop.split("train"), pop.split("test")
    xtr, mtr = subject_arrays(tr, template)
    xte, mte = subject_arrays(te, template)
    skins_tr, wraps_tr = xtr[:, N_WRAP:], xtr[:, :N_WRAP]
    skins, wraps = xte[:, N_WRAP:], xte[:, :N_WRAP]
    regions = {"legs": leg_skin_vertices(template), "arms": body_regions(template)["arms"]}
    edit = (DEFAULT_LAYOUT.measurements.index("arm_length"), ARM_EDIT_M, regions)
    rows = {}
    for k in sorted({min(k, len(tr) - 1) for k in a.k}):
        t = time.perf_counter()
        pca = SurfacePCA.fit(skins_tr, wraps_tr, mtr, k=k)
        rows[f"surface_pca_k{k}"] = {**evaluate_surface_pca(pca, skins, wraps, mte, edit),
                                     "train_s": time.perf_counter() - t}
    model = TailorMe.load(a.sex, template)
    rows["tailorme"] = network_row(model, skins, wraps, xte, mte, min(a.fits, len(te)))
    rows["tailorme"]["edit_motion_mm"] = network_edit_motion(model, xte, mte, regions,
                                                             min(a.fits, len(te)))

    # the Cartesian product: the factor model on train pairs; swaps on evaluate's quadruplets
    gen_tr = SampleGenerator(xtr, mtr, template, population_hash(tr, template))
    rng = np.random.default_rng(0)
    n = len(tr)
    sk = np.r_[np.arange(n), rng.integers(n, size=a.pairs)]
    ti = np.r_[np.arange(n), rng.integers(n, size=a.pairs)]
    t = time.perf_counter()
    xs_tr, _ = gen_tr.generate(sk, ti)
    lf = LinearFactorModel.fit(xs_tr[:, :N_WRAP], xs_tr[:, N_WRAP:])
    train_s = time.perf_counter() - t
    gen_te = SampleGenerator(xte, mte, template, population_hash(te, template))
    xs, ms = gen_te.generate(*quadruplet_pairs(epoch_quadruplets(len(te), a.quads, 0, 0)))
    rows["linear_factor"] = {**evaluate_factor_model(lf, xs[:, :N_WRAP], xs[:, N_WRAP:]),
                             "train_s": train_s, "n_train_samples": len(xs_tr)}
    sw = latent_swap(model.net, torch.from_numpy(xs), torch.from_numpy(ms.astype(np.float32)))
    rows["tailorme"].update({"swap_wrap_mae_mm": sw["wrap"], "swap_skin_mae_mm": sw["skin"],
                             "recon_wrap_mae_mm": sw["recon_wrap"],
                             "recon_skin_mae_mm": sw["recon_skin"], "n_swaps": sw["n"]})
    res = {"sex": a.sex, "n_train": len(tr), "n_test": len(te), "rows": rows,
           "population": pop.meta.get("recipe")}
    keys = ["skin_mae_mm", "max_skin_vertex_error_mm", "fit_wrap_mae_mm",
            "skin_from_measurements_mae_mm", "recon_wrap_mae_mm", "recon_skin_mae_mm",
            "swap_wrap_mae_mm", "swap_skin_mae_mm", "n_parameters"]
    print(f"{'model':<18}" + "".join(f"{k_.replace('_mae_mm', '')[:12]:>13}" for k_ in keys))
    for name, r in rows.items():
        print(f"{name:<18}" + "".join(f"{r[k_]:>13.4g}" if k_ in r else f"{'-':>13}"
                                      for k_ in keys))
    print("arm length -38 mm, mean skin motion (legs / arms):")
    for name, r in rows.items():
        em = r.get("edit_motion_mm", {})
        for label, mo in ([("", em)] if "legs" in em else list(em.items())):
            print(f"  {name + (' ' + label if label else ''):<22} {mo['legs']:7.2f} / "
                  f"{mo['arms']:7.2f} mm")
    if a.json:
        write_text_atomic(a.json, json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
