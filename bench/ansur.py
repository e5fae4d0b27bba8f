"""The population's and the shipped models' bodies against ANSUR II, per sex (issue 11).

For each sex: ``--n`` bodies of recipe real-v2 (the calibrated one) and ``--n-open`` of
open-v1 (for comparison; parameters sampled, Anny skins made as the population build makes
them, no wraps) and ``--samples`` bodies decoded from the shipped model
(``TailorMe.load(sex).sample``), measured with :func:`tailorme.core.anthropometry.
measure_ansur_batch` and compared with ANSUR II: means (in ANSUR SDs), SDs (ratio),
the correlation matrix (largest difference) of :data:`tailorme.population.ansur.QUANTITIES`,
against issue 11's targets (mean within 0.25 SD, SD within 15 %, correlations within 0.1).
Real-v2 is compared on its bulk (the ANSUR-drawn subjects) and reported whole; its tails
(BMI 16-50, stature +-3 SD, ages 18-85) get their own lines.

    .venv/bin/python bench/ansur.py --json bench/results/ansur.json
    .venv/bin/python bench/ansur.py --recipes --model female=F.safetensors ...  # a model only

Each table also gives the skins' roughness: the mean |uniform Laplacian| outside E (mm),
beside the template's mean skin's.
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
UNITS = {"mass": (1.0, "kg"), "bmi": (1.0, ""), "age": (1.0, "y")}


def roughness(skins: np.ndarray, template) -> np.ndarray:
    """(B,) mean |uniform Laplacian| (m) of (B, 23752, 3) skins over the vertices outside E:
    the distance of a vertex from its neighbours' mean, high where a surface is lumpy."""
    from tailorme.mesh.geometry import uniform_laplacian

    lap = template.derived("uniform_laplacian_skin", lambda: uniform_laplacian(
        template.skin_faces, template.n_skin))
    keep = np.setdiff1d(np.arange(template.n_skin), template.excluded)
    return np.array([np.linalg.norm((lap @ x)[keep], axis=1).mean() for x in skins])


def _measure(skins_of, n: int, batch: int, template) -> dict:
    from tailorme.core.anthropometry import measure_ansur_batch

    out: dict = {}
    for s in range(0, n, batch):
        skins = skins_of(slice(s, min(n, s + batch)))
        for k, v in measure_ansur_batch(skins, template).items():
            out.setdefault(k, []).append(v)
        out.setdefault("roughness", []).append(roughness(skins, template))
    return {k: np.concatenate(v) for k, v in out.items()}


def _roughness_stats(values: dict, template) -> dict:
    r = values["roughness"] * 1000
    ref = float(roughness(template.mean_skin[None], template)[0] * 1000)
    return {"mean_mm": float(r.mean()), "p95_mm": float(np.percentile(r, 95)),
            "max_mm": float(r.max()), "template_mean_skin_mm": ref,
            "ratio_to_template": float(r.mean() / ref)}


def _stats(values: dict, mask=None) -> dict:
    from tailorme.population.ansur import QUANTITIES, table_stats

    x = np.stack([values[k] for k in QUANTITIES], axis=1)
    return table_stats(x if mask is None else x[mask], QUANTITIES)


def _tails(values: dict, ref: dict) -> dict:
    from tailorme.population.ansur import QUANTITIES

    bmi, st = values["bmi"], values["stature"]
    i = QUANTITIES.index("stature")
    z = (st - ref["mean"][i]) / ref["sd"][i]
    return {"bmi_min": float(bmi.min()), "bmi_max": float(bmi.max()),
            "share_bmi_below_18.5": float((bmi < 18.5).mean()),
            "share_bmi_above_35": float((bmi > 35).mean()),
            "share_bmi_above_40": float((bmi > 40).mean()),
            "stature_z_min": float(z.min()), "stature_z_max": float(z.max()),
            "share_stature_beyond_2sd": float((np.abs(z) > 2).mean())}


def population_values(template, sex: str, recipe: str, n: int, seed: int, batch: int):
    from tailorme.population.anny import AnnyPopulation, PopulationConfig, sample_parameters

    gen = AnnyPopulation(template, sex)
    t0 = time.perf_counter()
    params = sample_parameters(PopulationConfig(sex=sex, n=n, seed=seed, sampling=recipe))
    sample_s = time.perf_counter() - t0

    def skins(sl):
        return gen.skins({k: v[sl] for k, v in params["skeletal"].items()},
                         {k: v[sl] for k, v in params["soft"].items()})

    t1 = time.perf_counter()
    values = _measure(skins, n, batch, template)
    values["age"] = np.asarray(params["skeletal"]["age_years"], dtype=np.float64)
    timing = {"sample_s": sample_s, "skins_and_measure_s": time.perf_counter() - t1}
    return values, params.get("targets"), timing


def model_values(template, sex: str, n: int, seed: int, batch: int, path=None):
    from tailorme.core.layers import Layers
    from tailorme.shape.model import TailorMe

    model = TailorMe.load(path or sex, template)
    codes = model.sample(n, seed=seed)
    t0 = time.perf_counter()

    def skins(sl):
        return np.stack([Layers.from_sample(x).skin
                         for x in model.decode(codes[sl]).double().cpu().numpy()])

    values = _measure(skins, n, batch, template)
    return values, {"decode_and_measure_s": time.perf_counter() - t0,
                    "model": {"file": os.path.basename(str(model.checkpoint.path)),
                              "sha256": model.checkpoint.meta.get("sha256")}}


def row(name: str, stats: dict, cmp: dict | None) -> list[str]:
    lines = []
    for i, k in enumerate(stats["names"]):
        f, unit = UNITS.get(k, (1000.0, "mm"))
        line = f"  {name:<10}{k:<16}{stats['mean'][i] * f:9.1f} +- {stats['sd'][i] * f:7.1f} {unit:<3}"
        if cmp is not None:
            p = cmp["per_quantity"][k]
            line += (f"  z {p['mean_z']:+5.2f}  sd x{p['sd_ratio']:4.2f}  "
                     f"dcorr {p['corr_max']:4.2f}")
        lines.append(line)
    return lines


def run(template, sex: str, args) -> dict:
    from tailorme.population.ansur import ansur_stats, compare

    ref = ansur_stats(sex)
    out = {"ansur": ref, "populations": {}}
    lines = [f"{sex}: ANSUR II n = {ref['n']}"] + row("ANSUR", ref, None)
    for recipe in args.recipes:
        n = args.n if recipe == "real-v2" else args.n_open
        values, targets, timing = population_values(template, sex, recipe, n, args.seed,
                                                    args.batch)
        entry = {"n": n, **timing, "all": _stats(values), "tails": _tails(values, ref),
                 "roughness": _roughness_stats(values, template)}
        entry["all_vs_ansur"] = compare(entry["all"], ref)
        if targets is not None:
            bulk = np.asarray(targets["tail"]) == 0
            entry["bulk"] = _stats(values, bulk)
            entry["bulk_vs_ansur"] = compare(entry["bulk"], ref)
            # the drawn ANSUR rows themselves: the sampling noise floor of n bodies; and the
            # bodies against their own targets: the calibration's error without that noise
            tv = {**{k: np.asarray(v, dtype=np.float64) for k, v in targets.items()}}
            tv["bmi"] = tv["mass"] / tv["stature"] ** 2
            entry["bulk_targets_vs_ansur"] = compare(_stats(tv, bulk), ref)
            entry["bulk_vs_own_targets"] = compare(entry["bulk"], _stats(tv, bulk))
            entry["n_tail"] = int((~bulk).sum())
            entry["tail_subjects"] = _tails({k: v[~bulk] for k, v in values.items()}, ref)
            entry["tail_subjects"]["age_min"] = float(values["age"][~bulk].min())
            entry["tail_subjects"]["age_max"] = float(values["age"][~bulk].max())
            err = {k: (values[k] - targets[k])[bulk] for k in ("stature", "mass", "chest",
                                                               "waist_navel", "buttock")}
            entry["bulk_target_error"] = {k: {"mean": float(v.mean()), "sd": float(v.std())}
                                          for k, v in err.items()}
            lines += row(f"{recipe}*", entry["bulk"], entry["bulk_vs_ansur"])
            lines += [f"  {recipe}* drawn ANSUR rows vs ANSUR (noise floor): dcorr max "
                      f"{entry['bulk_targets_vs_ansur']['corr_diff_max']:.3f}; bodies vs own "
                      f"rows: z max {entry['bulk_vs_own_targets']['mean_z_max']:.3f}, sd x"
                      f"{entry['bulk_vs_own_targets']['sd_ratio_range'][0]:.2f}-"
                      f"{entry['bulk_vs_own_targets']['sd_ratio_range'][1]:.2f}, dcorr max "
                      f"{entry['bulk_vs_own_targets']['corr_diff_max']:.3f}"]
        lines += row(recipe, entry["all"], entry["all_vs_ansur"])
        tl = entry.get("tail_subjects") or entry["tails"]
        lines.append(f"  {recipe} tails ({entry.get('n_tail', n)} bodies): BMI "
                     f"{tl['bmi_min']:.1f}-{tl['bmi_max']:.1f}, stature z {tl['stature_z_min']:+.1f}"
                     f" .. {tl['stature_z_max']:+.1f}" + (f", ages {tl['age_min']:.0f}-"
                                                           f"{tl['age_max']:.0f}" if "age_min" in tl
                                                           else ""))
        lines.append(_rough_line(recipe, entry["roughness"]))
        out["populations"][recipe] = entry
    if args.samples:
        values, timing = model_values(template, sex, args.samples, args.seed, args.batch,
                                      dict(m.split("=", 1) for m in args.model).get(sex))
        entry = {"n": args.samples, **timing, "all": _stats(values),
                 "tails": _tails(values, ref), "roughness": _roughness_stats(values, template)}
        entry["all_vs_ansur"] = compare(entry["all"], ref)
        out["model_samples"] = entry
        lines += row("model", entry["all"], entry["all_vs_ansur"])
        tl = entry["tails"]
        lines.append(f"  model tails: BMI {tl['bmi_min']:.1f}-{tl['bmi_max']:.1f}, stature z "
                     f"{tl['stature_z_min']:+.1f} .. {tl['stature_z_max']:+.1f}")
        lines.append(_rough_line("model", entry["roughness"]))
    print("\n".join(lines), flush=True)
    return out


def _rough_line(name: str, r: dict) -> str:
    return (f"  {name} skin roughness (mean |uniform Laplacian| outside E): {r['mean_mm']:.3f} "
            f"mm (p95 {r['p95_mm']:.3f}, max {r['max_mm']:.3f}); template mean skin "
            f"{r['template_mean_skin_mm']:.3f} mm (x{r['ratio_to_template']:.2f})")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sex", nargs="+", default=["female", "male"])
    ap.add_argument("--n", type=int, default=600, help="real-v2 bodies per sex")
    ap.add_argument("--n-open", type=int, default=200, help="open-v1 bodies per sex")
    ap.add_argument("--samples", type=int, default=1000, help="model samples per sex (0: none)")
    ap.add_argument("--recipes", nargs="*", default=["real-v2", "open-v1"])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--model", action="append", default=[], metavar="SEX=PATH",
                    help="sample this shipped checkpoint for SEX instead of the shipped model")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    os.environ.setdefault("TAILORME_CORR_CACHE", os.path.expanduser("~/.cache/tailorme"))
    from tailorme.core.template import load_template

    template = load_template()
    t0 = time.perf_counter()
    result = {"config": vars(args), "targets": {"mean_sd": 0.25, "sd_rel": 0.15, "corr": 0.1},
              "sexes": {sex: run(template, sex, args) for sex in args.sex},
              "seconds": time.perf_counter() - t0, "cores": os.cpu_count()}
    if args.json:
        write_text_atomic(args.json, json.dumps(result, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
