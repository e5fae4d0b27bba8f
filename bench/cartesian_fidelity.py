"""How faithful is the Cartesian product? Volumetric deformation transfer vs Anny ground truth.

For held-out subjects i, j of the open population the generator can produce "the soft tissue
of i on the skeleton of j" directly (skeletal parameters of j, soft-tissue parameters of i).
This bench transfers subject i's tissue onto subject j's skeleton with both frame variants of
:class:`tailorme.population.transfer.VolumetricTransfer` and compares with that ground truth: mean and
p95 vertex error (mm) on the skin outside E, and the error of each circumference.

    .venv/bin/python bench/cartesian_fidelity.py --json bench/results/cartesian_fidelity.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import warnings

import numpy as np

from tailorme.core.io import write_text_atomic

warnings.filterwarnings("ignore")


def fidelity(template, sex: str, n: int, seed: int) -> dict:
    from tailorme.population.anny import (AnnyPopulation, PopulationConfig, sample_parameters,
                                          take)
    from tailorme.core.measure import SKIN_MEASUREMENTS, measure_batch
    from tailorme.population.transfer import VolumetricTransfer

    t0 = time.perf_counter()
    gen = AnnyPopulation(template, sex)
    params = sample_parameters(PopulationConfig(sex=sex, n=n, seed=seed))
    sk, so = params["skeletal"], params["soft"]
    skins = gen.skins(sk, so)
    wraps, _ = gen.wraps(sk)
    samples = np.concatenate([wraps, skins], axis=1)
    # ground truth: row i = tissue donor, column j = skeleton donor
    idx_i, idx_j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    gt = np.empty((n, n) + skins.shape[1:])
    for j in range(n):  # one skeleton at a time: its lean bones are shared by the row
        skel_j = take(sk, np.full(n, j))
        gt[:, j] = gen.skins(skel_j, so)
    build_s = time.perf_counter() - t0
    free = ~template.excluded_mask
    out = {"sex": sex, "n_subjects": n, "n_pairs": n * n, "build_s": build_s}
    gt_meas = measure_batch(None, gt.reshape(n * n, -1, 3), template)
    for frames in ("mean", "source"):
        vt = VolumetricTransfer(template, frames=frames)
        t1 = time.perf_counter()
        res = np.empty_like(gt)
        for j in range(n):
            res[:, j] = vt.transfer_samples(samples, samples, idx_i[:, j], idx_j[:, j])
        dt = time.perf_counter() - t1
        err = np.linalg.norm(res - gt, axis=-1)[..., free]  # (n, n, free) metres
        offdiag = ~np.eye(n, dtype=bool)
        meas = measure_batch(None, res.reshape(n * n, -1, 3), template)
        girth = {name: {"mean_abs_mm": float(np.mean(np.abs(meas[name] - gt_meas[name])) * 1e3),
                        "p95_abs_mm": float(np.percentile(np.abs(meas[name] - gt_meas[name]),
                                                          95) * 1e3)}
                 for name in SKIN_MEASUREMENTS}
        out[frames] = {
            "skin_mean_mm": float(err[offdiag].mean() * 1e3),
            "skin_p95_mm": float(np.percentile(err[offdiag], 95) * 1e3),
            "skin_mean_mm_self": float(err[~offdiag].mean() * 1e3),
            "per_pair_mean_mm_max": float(err[offdiag].mean(axis=-1).max() * 1e3),
            "circumference_error": girth,
            "transfer_s": dt,
        }
    out["better"] = min(("mean", "source"), key=lambda f: out[f]["skin_mean_mm"])
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", help="write results here")
    ap.add_argument("--n", type=int, default=20, help="held-out subjects per sex (n x n pairs)")
    ap.add_argument("--seed", type=int, default=1000, help="seed of the held-out subjects")
    ap.add_argument("--sex", nargs="+", default=["female", "male"])
    args = ap.parse_args(argv)
    from tailorme.core.template import load_template

    template = load_template()
    results = {"goal": "transfer vs ground truth mean skin error < 5 mm", "sexes": {}}
    rows = []
    for sex in args.sex:
        r = fidelity(template, sex, args.n, args.seed)
        results["sexes"][sex] = r
        for frames in ("mean", "source"):
            g = r[frames]["circumference_error"]
            rows.append((sex, frames, r[frames]["skin_mean_mm"], r[frames]["skin_p95_mm"],
                         *(g[k]["mean_abs_mm"] for k in ("chest", "waist", "abdomen", "hip"))))
    print(f"{'sex':<7}{'frames':<8}{'mean mm':>9}{'p95 mm':>9}{'chest':>8}{'waist':>8}"
          f"{'abdomen':>9}{'hip':>8}   (girth errors: mean abs mm)")
    for r in rows:
        print(f"{r[0]:<7}{r[1]:<8}" + "".join(f"{v:>9.2f}" for v in r[2:4])
              + "".join(f"{v:>8.2f}" for v in r[4:]))
    for sex, r in results["sexes"].items():
        print(f"{sex}: better frames = {r['better']}")
    if args.json:
        write_text_atomic(args.json, json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
