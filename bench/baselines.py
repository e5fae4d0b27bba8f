"""The surface-PCA baseline (BodyVisualizer skin, OSSO-like wrap) against the shipped network,
on the same population split and by the same metric code (issue 13, item 2; first row).

Trains :class:`tailorme.learn.baselines.SurfacePCA` on the population's train split and
evaluates it and the shipped model of ``--sex`` on the test split:

* ``skin_mae_mm`` / ``max_skin_vertex_error_mm``: the skin autoencoded (PCA: projected and
  back; network: encoded with its true wrap and measurements and decoded);
* ``fit_wrap_mae_mm``: the wrap inferred from the skin alone (PCA: regression from the skin's
  coefficients; network: ``Fitter`` fast fit, the inferred skeleton);
* ``skin_from_measurements_mae_mm`` (PCA only: the seven measurements -> skin);
* ``n_parameters`` and the time per body; one PCA row per ``--k``.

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
from tailorme.learn.baselines import SurfacePCA, evaluate_surface_pca, mae_mm, max_vertex_error_mm
from tailorme.learn.data import subject_arrays
from tailorme.population.subjects import load_folder
from tailorme.shape.fit import Fitter
from tailorme.shape.model import TailorMe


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
    p.add_argument("--json")
    a = p.parse_args(argv)
    template = load_template()
    pop, _ = load_folder(a.population, template, sex=a.sex)
    tr, te = pop.split("train"), pop.split("test")
    xtr, mtr = subject_arrays(tr, template)
    xte, mte = subject_arrays(te, template)
    skins_tr, wraps_tr = xtr[:, N_WRAP:], xtr[:, :N_WRAP]
    skins, wraps = xte[:, N_WRAP:], xte[:, :N_WRAP]
    rows = {}
    for k in sorted({min(k, len(tr) - 1) for k in a.k}):
        t = time.perf_counter()
        pca = SurfacePCA.fit(skins_tr, wraps_tr, mtr, k=k)
        rows[f"surface_pca_k{k}"] = {**evaluate_surface_pca(pca, skins, wraps, mte),
                                     "train_s": time.perf_counter() - t}
    model = TailorMe.load(a.sex, template)
    rows["tailorme"] = network_row(model, skins, wraps, xte, mte, min(a.fits, len(te)))
    res = {"sex": a.sex, "n_train": len(tr), "n_test": len(te), "rows": rows,
           "population": pop.meta.get("recipe")}
    keys = ["skin_mae_mm", "max_skin_vertex_error_mm", "fit_wrap_mae_mm",
            "max_wrap_vertex_error_mm", "skin_from_measurements_mae_mm", "n_parameters"]
    print(f"{'model':<18}" + "".join(f"{k_[:22]:>24}" for k_ in keys))
    for name, r in rows.items():
        print(f"{name:<18}" + "".join(f"{r[k_]:>24.4g}" if k_ in r else f"{'-':>24}"
                                      for k_ in keys))
    if a.json:
        write_text_atomic(a.json, json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
