"""Accuracy of fitting, editing and post-processing on the test split (issue must-shows).

In one run, with the shipped model (or ``--model``) of ``--sex``:

* **fit**: skin MAE and skeleton-wrap MAE (Eq. 6, mm, mean +- sd) of both fit methods against
  the ground-truth pairs of the test split (paper: 2.8 +- 0.5 / 6.3 +- 1.4 mm F,
  2.9 +- 0.5 / 6.9 +- 1.7 mm M);
* **intersections** after post-processing, for every test fit and for ``--samples`` random
  draws of the model: triangle pairs by the grid + exact detector, and, independently, the
  largest signed distance of a wrap vertex to the skin (winding number sign; must be < 0);
* **edits**: ``--requests`` random requests per measurement, changes uniform within +-2 SD,
  on the test fits by delta manipulation: |achieved - requested| (mm), the largest change of
  the other layer's measurements (the girths for a length, the lengths for a girth) and, for
  information, of the same layer's others, all measured on the edited layers;
* **locality**: arms -38 mm: mean displacement of the leg skin (mm).

Run:  .venv/bin/python bench/fit_edit.py --population POP --sex female --json F
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import warnings

import numpy as np

from tailorme.core.collision import wrap_clearance
from tailorme.shape.edit import EditRequest, Editor, leg_skin_vertices
from tailorme.shape.fit import FitConfig, Fitter
from tailorme.core.io import write_text_atomic
from tailorme.core.layers import Layers
from tailorme.shape.post import PostProcessor
from tailorme.shape.model import TailorMe
from tailorme.core.template import load_template

warnings.filterwarnings("ignore", message=".*[Ss]parse.*")

PAPER = {"female": {"skin": (2.8, 0.5), "wrap": (6.3, 1.4)},
         "male": {"skin": (2.9, 0.5), "wrap": (6.9, 1.7)}}


def ms(v):
    v = np.asarray(v, dtype=float)
    return {"mean": float(v.mean()), "sd": float(v.std(ddof=1)) if len(v) > 1 else 0.0,
            "max": float(v.max())}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--population", required=True)
    p.add_argument("--sex", default="female")
    p.add_argument("--model")
    p.add_argument("--samples", type=int, default=200)
    p.add_argument("--requests", type=int, default=50)
    p.add_argument("--n-test", type=int, default=None, help="first N test subjects only")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json")
    a = p.parse_args(argv)
    from tailorme.population.subjects import load_folder

    t_all = time.perf_counter()
    template = load_template()
    model = TailorMe.load(a.model or a.sex, template)
    pop, _ = load_folder(a.population, template, sex=model.sex)
    test = pop.split("test")[:a.n_test]
    skins = np.stack([s.layers.skin for s in test])
    wraps = np.stack([s.layers.wrap for s in test])
    post = PostProcessor(template, model.sex).warm()
    res = {"sex": model.sex, "n_test": len(test), "paper": PAPER.get(model.sex)}
    print(f"{len(test)} test subjects", file=sys.stderr, flush=True)

    # fits ---------------------------------------------------------------------------------
    fits = {}
    for m in ("paper", "fast"):
        t = time.perf_counter()
        r = Fitter(model, FitConfig(method=m))(skins)
        fits[m] = r
        wmae = 1000 * np.abs(np.stack([ly.wrap for ly in r.layers]) - wraps).mean(axis=(1, 2))
        res[f"fit_{m}"] = {"skin_mae_mm": ms(r.skin_mae_mm), "wrap_mae_mm": ms(wmae),
                           "seconds_per_scan": (time.perf_counter() - t) / len(test)}
        print(f"fit {m}: skin {res[f'fit_{m}']['skin_mae_mm']}, wrap "
              f"{res[f'fit_{m}']['wrap_mae_mm']}", file=sys.stderr)

    # intersections after post-processing ------------------------------------------------
    def check(bodies, scans):
        n_int, clear, n_out = [], [], []
        for body, scan in zip(bodies, scans):
            out = post(body, scan=scan, resolve="wrap")
            n_int.append(out.intersections)
            n_out.append(out.wrap_outside)
            clear.append(1000 * wrap_clearance(out.layers.skin, out.layers.wrap, template).max())
        return {"n": len(n_int), "with_intersections": int(np.sum(np.array(n_int) > 0)),
                "intersections_total": int(np.sum(n_int)),
                "wrap_vertices_outside_total": int(np.sum(n_out)),
                "max_wrap_signed_distance_mm": float(np.max(clear))}

    fit_bodies = [Layers(ly.wrap, s) for ly, s in zip(fits["fast"].layers, skins)]
    res["post_test_fits"] = check(fit_bodies, skins)
    print(f"post on test fits: {res['post_test_fits']}", file=sys.stderr)
    samples = model.decode_layers(model.sample(a.samples, seed=a.seed))
    res["post_samples"] = check(samples, [None] * len(samples))
    print(f"post on {a.samples} samples: {res['post_samples']}", file=sys.stderr)

    # edits --------------------------------------------------------------------------------
    ed = Editor(model)
    rng = np.random.default_rng(a.seed)
    names = model.measurements
    edits = {}
    for name in names:
        sd = model.measurement_std(name)
        err, held, same, its, secs = [], [], [], [], []
        n_skel = model.net.config.n_skel_meas
        is_skel = names.index(name) < n_skel
        other = [o for i, o in enumerate(names) if (i < n_skel) != is_skel]
        sibling = [o for i, o in enumerate(names) if (i < n_skel) == is_skel and o != name]
        for k in range(a.requests):
            i = k % len(test)
            change = float(rng.uniform(-2, 2) * sd)
            t = time.perf_counter()
            r = ed(fits["fast"].code[i], EditRequest(changes={name: change}), scan=skins[i])
            secs.append(time.perf_counter() - t)
            err.append(abs(r.errors_mm[name]))
            held.append(max(abs(r.after[o] - r.before[o]) * 1000 for o in other))
            same.append(max(abs(r.after[o] - r.before[o]) * 1000 for o in sibling))
            its.append(r.iterations)
        edits[name] = {"abs_error_mm": ms(err), "within_2mm": int(np.sum(np.array(err) < 2)),
                       "other_layer": other, "other_layer_max_change_mm": ms(held),
                       "other_layer_within_2mm": int(np.sum(np.array(held) < 2)),
                       "same_layer_max_change_mm": ms(same),
                       "iterations_mean": float(np.mean(its)), "seconds_mean": float(np.mean(secs))}
        print(f"edit {name}: {edits[name]}", file=sys.stderr)
    res["edits"] = edits
    res["requests_per_measurement"] = a.requests

    legs = leg_skin_vertices(template)
    loc = []
    for i in range(len(test)):
        r = ed(fits["fast"].code[i], EditRequest(changes={"arm_length": -0.038}), scan=skins[i])
        loc.append(np.linalg.norm(r.layers.skin - skins[i], axis=1)[legs].mean() * 1000)
    res["locality_arm_minus_38mm_leg_mean_mm"] = ms(loc)
    res["seconds"] = time.perf_counter() - t_all

    print(f"{'metric':<44}{'value':>16}")
    for m in ("paper", "fast"):
        f = res[f"fit_{m}"]
        print(f"{'fit ' + m + ' skin MAE mm':<44}{f['skin_mae_mm']['mean']:>10.2f} +- "
              f"{f['skin_mae_mm']['sd']:.2f}")
        print(f"{'fit ' + m + ' wrap MAE mm':<44}{f['wrap_mae_mm']['mean']:>10.2f} +- "
              f"{f['wrap_mae_mm']['sd']:.2f}")
    for k in ("post_test_fits", "post_samples"):
        print(f"{k + ' bodies with intersections':<44}{res[k]['with_intersections']:>10d} / "
              f"{res[k]['n']}")
        print(f"{k + ' max wrap signed distance mm':<44}{res[k]['max_wrap_signed_distance_mm']:>10.2f}")
    for name, e in edits.items():
        print(f"{'edit ' + name + ' within 2 mm':<44}{e['within_2mm']:>10d} / {a.requests}"
              f"   other layer within 2 mm {e['other_layer_within_2mm']} / {a.requests}")
    print(f"{'arms -38 mm: leg skin mean displacement mm':<44}"
          f"{res['locality_arm_minus_38mm_leg_mean_mm']['mean']:>10.2f}")
    if a.json:
        write_text_atomic(a.json, json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
