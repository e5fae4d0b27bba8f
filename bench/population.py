"""Open Anny population: build time, distributions, skeleton/rig agreement, collisions.

Builds ``--n`` subjects per sex with :func:`tailorme.population.anny.build_population` (after
the one-time correspondence), then reports what the population issue asks for: build time,
stature / BMI / waist-to-height and the seven measurements per sex, the correlation of the
wrap's arm and leg lengths with Anny's rig joint distances, the skin/wrap intersection count
of every pair by two independent tests, and determinism (a rebuild of the first subjects).

    .venv/bin/python bench/population.py --json bench/results/population.json
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
import warnings

import numpy as np

from tailorme.core.io import write_text_atomic

warnings.filterwarnings("ignore")


def run(template, sex: str, n: int, seed: int, out_dir: str | None) -> dict:
    from tailorme.population.anny import AnnyPopulation, PopulationConfig, build_population
    from tailorme.core.collision import count_intersections, wrap_outside_skin
    from tailorme.population.subjects import describe

    t0 = time.perf_counter()
    AnnyPopulation(template, sex)  # one-time parts: correspondence (cached), Anny, RBF
    setup_s = time.perf_counter() - t0
    config = PopulationConfig(sex=sex, n=n, seed=seed)
    t1 = time.perf_counter()
    pop = build_population(template, config)
    build_s = time.perf_counter() - t1
    stats = describe(pop, template)
    inter = [count_intersections(s.layers.skin, s.layers.wrap, template) for s in pop]
    outside = [len(wrap_outside_skin(s.layers.skin, s.layers.wrap, template)) for s in pop]
    m = pop.measurements
    arm = np.array([m[s.id]["arm_length"] for s in pop])
    leg = np.array([m[s.id]["leg_length"] for s in pop])
    rig_arm = np.array([s.params["rig"]["rig_arm_length"] for s in pop])
    rig_leg = np.array([s.params["rig"]["rig_leg_length"] for s in pop])
    again = build_population(template, PopulationConfig(sex=sex, n=min(n, 4), seed=seed))
    deterministic = all(np.array_equal(a.layers.skin, b.layers.skin)
                        and np.array_equal(a.layers.wrap, b.layers.wrap)
                        for a, b in zip(again, pop))
    if out_dir:
        pop.save(os.path.join(out_dir, sex), template)
    return {
        "sex": sex, "n": n, "seed": seed, "setup_s": setup_s, "build_s": build_s,
        "per_subject_s": build_s / n, "deterministic": deterministic,
        "intersections_total": int(sum(inter)), "wrap_vertices_outside_total": int(sum(outside)),
        "wraps_corrected": pop.meta["wraps_corrected"],
        "skins_corrected": pop.meta["skins_corrected"],
        "r_arm_rig": float(np.corrcoef(arm, rig_arm)[0, 1]),
        "r_leg_rig": float(np.corrcoef(leg, rig_leg)[0, 1]),
        "stats": stats,
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json")
    ap.add_argument("--n", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--sex", nargs="+", default=["female", "male"])
    ap.add_argument("--save", help="also write the populations under this folder")
    args = ap.parse_args(argv)
    from tailorme.core.template import load_template

    template = load_template()
    results = {"targets": {"build_s": "< 600 per sex on 2 cores",
                           "stature_mean_m": {"male": [1.73, 1.79], "female": [1.60, 1.66]},
                           "stature_sd_m": [0.05, 0.09], "bmi_mean": [22, 28], "bmi_sd": [2.5, 5],
                           "waist_to_height_mean": [0.43, 0.58], "r_rig": ">= 0.95",
                           "intersections": 0}, "sexes": {}}
    for sex in args.sex:
        r = run(template, sex, args.n, args.seed, args.save)
        results["sexes"][sex] = r
        a = r["stats"]["all"]
        print(f"{sex}: {r['n']} subjects in {r['build_s']:.0f} s ({r['per_subject_s']:.2f} s each),"
              f" deterministic {r['deterministic']}")
        print(f"  stature {a['stature']['mean']:.3f} +- {a['stature']['sd']:.3f} m, "
              f"BMI {a['bmi']['mean']:.1f} +- {a['bmi']['sd']:.1f}, "
              f"WHtR {a['waist_to_height']['mean']:.3f} +- {a['waist_to_height']['sd']:.3f}")
        print("  " + ", ".join(f"{k} {a[k]['mean'] * 1e3:.0f} +- {a[k]['sd'] * 1e3:.0f} mm"
                               for k in ("chest", "waist", "abdomen", "hip")))
        print(f"  r(arm, rig) {r['r_arm_rig']:.3f}, r(leg, rig) {r['r_leg_rig']:.3f}; "
              f"intersections {r['intersections_total']}, wrap vertices outside "
              f"{r['wrap_vertices_outside_total']}, wraps corrected {len(r['wraps_corrected'])}, skins corrected "
              f"{len(r['skins_corrected'])}")
    if args.json:
        write_text_atomic(args.json, json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
