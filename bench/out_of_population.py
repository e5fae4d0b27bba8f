"""People the training never saw: fits of Anny bodies outside the training ranges (issue 11, 5).

The shipped models were trained on recipe open-v1 (ages 18-65, Anny's WHO-calibrated
weights, one arm pose, local changes within +-2 SD). Per sex, this bench makes with the
project's own Anny code (:class:`tailorme.population.anny.AnnyPopulation`: the skin posed onto
the lean skeleton and mapped into template topology, the true wrap from the skeletal
parameters, resolved beneath every skin they allow) one body per case:

* ``arms_up_20`` / ``arms_down_20``: arm abduction +-20 degrees about the template's
  (:mod:`tailorme.population.pose`, both arms);
* ``bmi_high`` / ``bmi_low``: the candidate closest to BMI 45 / 17, of a stature people
  have (:data:`STATURE`), in a small grid (the fat-carrying local changes :data:`FAT` from
  0 to 1.5, Anny's weight, muscle and height pushed the same way; BMI measured on the skin,
  :mod:`tailorme.core.anthropometry`, 1000 kg/m^3);
* ``age_70_85``: ages 70-85 (Anny's age mapping), otherwise open-v1 draws;
* ``extreme_local``: every skeletal and soft local change at +-3 SD (random signs,
  within Anny's +-1);
* ``mean_skin``: the template's mean skin (a CAESAR mean), its true wrap the mean wrap.

Each skin gets 1 mm surface noise (N(0, 1 mm) along the vertex normal), then is fitted as the
CLI does (``Pipeline.fit``, ``--method`` fast, paper resolve, ``--pose`` standing: fitted as it
stands and in the model's standing pose, the better kept; ``keep``: as it stands only).
Reported per case: the fit's skin error against the noisy scan (``Outcome.fit_errors_mm``:
all, outside E, torso, arms, legs; target <= 5 mm mean outside E) and of the decoded fit in
the scan's pose against the clean skin, which fit was kept, the wrap error against the true
wrap (mean absolute coordinate error, Eq. 6, and mean vertex distance), and after
post-processing the crossing triangle pairs and the full wrap's vertices outside the skin (E
included), recounted independently, and whether the last resort was needed.

``--models auto`` fits each body with both shipped models and keeps the nearer, as the CLI
does when ``--sex`` is left out (:class:`tailorme.shape.pipeline.EitherSex`); ``sex_pick``
records the pick and both errors, ``sex_right`` whether the pick was the body's sex.

Resumable: each case's record goes to ``--state`` (JSON lines) as it is done.

    OMP_NUM_THREADS=1 .venv/bin/python bench/out_of_population.py \\
        --state /tmp/work/oop.jsonl --json bench/results/out_of_population.json
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
import warnings
from pathlib import Path

import numpy as np

warnings.filterwarnings("ignore", message=".*[Ss]parse.*")

CASES = ("arms_up_20", "arms_down_20", "bmi_high", "bmi_low", "age_70_85", "extreme_local",
         "mean_skin")
#: Soft local changes that carry fat (pushed up for bmi_high, down for bmi_low), in SDs.
FAT = ("measure-waist-circ-incr", "measure-hips-circ-incr", "measure-thigh-circ-incr",
       "measure-upperarm-circ-incr", "upperarm-fat-incr", "upperleg-fat-incr",
       "lowerleg-fat-incr", "stomach-pregnant-incr", "buttocks-volume-incr",
       "measure-bust-circ-incr", "measure-underbust-circ-incr", "measure-neck-circ-incr")
#: Girth sliders recipe real-v2 lets reach 1.5 (:data:`tailorme.population.calibrate.CONTROLS`).
GIRTH_15 = ("measure-waist-circ-incr", "measure-hips-circ-incr", "measure-bust-circ-incr")
#: Statures (m) a bmi case may have: ANSUR II's mean +- ~3 SD per sex.
STATURE = {"male": (1.55, 1.97), "female": (1.45, 1.83)}
TARGET_MM = 5.0


def with_pose(skeletal: dict, n: int, abduction: float = 0.0) -> dict:
    """``skeletal`` with every pose angle of :mod:`tailorme.population.pose` (zero: the
    template's pose) and both arms' abduction at ``abduction`` degrees."""
    from tailorme.population.pose import pose_names

    out = dict(skeletal)
    for k in pose_names():
        out[k] = np.full(n, abduction if k.startswith("pose_arm_abduction") else 0.0)
    return out


def base_parameters(sex: str, n: int, seed: int, ages=(18.0, 65.0)) -> dict:
    from tailorme.population.anny import PopulationConfig, sample_parameters

    return sample_parameters(PopulationConfig(sex=sex, n=n, seed=seed, age_years=ages))


def case_parameters(gen, template, sex: str, case: str, seed: int):
    """(skeletal, soft, note) of one case (one body)."""
    from tailorme.core.anthropometry import measure_ansur_batch
    from tailorme.population.anny import SKELETAL_CHANGES, SOFT_CHANGES, take

    p = base_parameters(sex, 1, seed, (70.0, 85.0) if case == "age_70_85" else (18.0, 65.0))
    sk, so = p["skeletal"], p["soft"]
    if case.startswith("arms_"):
        return with_pose(sk, 1, 20.0 if "up" in case else -20.0), so, {}
    if case == "extreme_local":
        rng = np.random.default_rng([seed, 3])
        sk, so = dict(sk), dict(so)
        for table, d in ((SKELETAL_CHANGES, sk), (SOFT_CHANGES, so)):
            for k, sd in table.items():
                d[k] = np.clip(np.full(1, 3.0 * sd * rng.choice([-1.0, 1.0])), -1.0, 1.0)
        return with_pose(sk, 1), so, {}
    if case.startswith("bmi_"):
        # Anny's weight alone moves BMI by ~4: the fat-carrying local changes go to their
        # limits too (the girth sliders to 1.5 as recipe real-v2 allows), stature the other way
        high = case == "bmi_high"
        grid = [(lv, h, w) for lv in ((0.5, 0.75, 1.0, 1.5) if high else (0.0, 0.1, 0.25, 0.5))
                for h, w in (((0.15, 1.0), (0.5, 1.0)) if high else ((0.5, 0.15), (0.3, 0.3)))]
        n = len(grid)
        skn = with_pose({k: np.repeat(v, n) for k, v in sk.items()}, n)
        son = {k: np.repeat(v, n) for k, v in so.items()}
        skn["height"] = np.array([h for _, h, _ in grid])
        son["weight"] = np.array([w for _, _, w in grid])
        son["muscle"] = np.full(n, 0.8 if high else 0.0)
        for k in FAT:
            top = 1.5 if k in GIRTH_15 else 1.0
            son[k] = np.array([(1.0 if high else -1.0) * min(lv * top, 1.5)
                               for lv, _, _ in grid])
        m = measure_ansur_batch(gen.skins(skn, son), template)
        bmi, goal = m["bmi"], 45.0 if high else 17.0
        # of the statures people have (ANSUR's +-3 SD, roughly), the BMI nearest the goal
        ok = (m["stature"] > STATURE[sex][0]) & (m["stature"] < STATURE[sex][1])
        k = int(np.argmin(np.abs(bmi - goal) + 100.0 * ~ok))
        return take(skn, [k]), take(son, [k]), {
            "bmi_candidates": [float(b) for b in bmi],
            "stature_candidates_m": [float(v) for v in m["stature"]],
            "chosen": dict(zip(("fat_level", "anny_height", "anny_weight"), grid[k]))}
    if case == "age_70_85":
        return with_pose(sk, 1), so, {}
    raise ValueError(case)


def noisy(template, skin: np.ndarray, sd: float, seed: int) -> np.ndarray:
    from tailorme.mesh.geometry import vertex_normals

    n = vertex_normals(skin, template.skin_faces)
    return skin + np.random.default_rng(seed).normal(scale=sd, size=len(skin))[:, None] * n


def run_case(pipe, template, skin, wrap, noise_mm: float, seed: int) -> dict:
    from tailorme.core.anthropometry import measure_ansur_batch
    from tailorme.core.collision import count_intersections, wrap_outside_skin
    from tailorme.shape.pipeline import fit_errors_mm

    t = template
    scan = noisy(t, skin, noise_mm / 1000.0, seed)
    t0 = time.perf_counter()
    oc = pipe.fit(scan)
    wall = time.perf_counter() - t0
    post = oc.post
    out_skin, out_wrap = post.layers.skin, post.layers.wrap
    m = measure_ansur_batch(skin[None], t)
    lr = post.last_resort
    return {
        "truth": {"stature_m": float(m["stature"][0]), "bmi": float(m["bmi"][0])},
        "fit_error_mm": oc.fit_errors_mm, "skin_mae_mm": oc.skin_mae_mm,
        # the decoded fit (in the scan's frame and pose) against the clean (noise-free) skin
        "fit_error_vs_clean_mm": fit_errors_mm(oc.fitted.skin, skin, t)["outside_e"],
        "pose": oc.pose,
        "wrap_mae_mm": float(1000 * np.abs(out_wrap - wrap).mean()),
        "wrap_mean_dist_mm": float(1000 * np.linalg.norm(out_wrap - wrap, axis=1).mean()),
        "intersections": int(post.intersections), "wrap_outside": int(post.wrap_outside),
        "recount_intersections": count_intersections(out_skin, out_wrap, t),
        "recount_outside": len(wrap_outside_skin(out_skin, post.full_wrap, t)),
        "fallback": post.fallback_report is not None, "last_resort": lr is not None,
        "untangled": post.untangled, "lifted": post.lifted,
        "quality_passed": bool(oc.quality["passed"]), "notes": list(oc.notes),
        **({"sex_pick": oc.sex} if oc.sex else {}),
        "seconds": {**{k: float(v) for k, v in oc.seconds.items()}, "wall": wall},
    }


def read_state(path) -> dict:
    """key -> record of the JSON lines in ``path`` (a resumable bench's finished work; None or
    a missing file: none). A line cut by a kill is skipped."""
    done = {}
    if path and os.path.exists(path):
        for line in Path(path).read_text().splitlines():
            try:
                r = json.loads(line)
                done[r["key"]] = r
            except (json.JSONDecodeError, KeyError, TypeError):
                continue
    return done


def keep_record(done: dict, log, r: dict) -> None:
    """Append record ``r`` to the open state file ``log`` (None: no state) at once, so that a
    killed run keeps it, and to ``done`` under its key."""
    if log:
        log.write(json.dumps(r) + "\n")
        log.flush()
    done[r["key"]] = r


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sex", nargs="+", default=["female", "male"])
    ap.add_argument("--cases", nargs="+", default=list(CASES), choices=CASES)
    ap.add_argument("--seed", type=int, default=11)
    ap.add_argument("--noise-mm", type=float, default=1.0)
    ap.add_argument("--method", default="fast")
    ap.add_argument("--pose", default="standing", choices=("standing", "keep"),
                    help="as the CLI's --pose (default standing)")
    ap.add_argument("--models", default="own", choices=("own", "auto"),
                    help="own: each body fitted with its sex's model; auto: with both, the "
                    "nearer kept (the CLI's default, shape.pipeline.EitherSex)")
    ap.add_argument("--state", help="JSON lines of finished cases (resume from it)")
    ap.add_argument("--json")
    a = ap.parse_args(argv)
    import torch

    from tailorme.core.io import write_text_atomic
    from tailorme.core.template import load_template
    from tailorme.population.anny import AnnyPopulation
    from tailorme.shape.fit import FitConfig
    from tailorme.shape.model import TailorMe
    from tailorme.shape.pipeline import EitherSex, Pipeline
    from tailorme.shape.post import POST_COLLISION, PostConfig

    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "1")))
    template = load_template()
    done = read_state(a.state)
    log = open(a.state, "a") if a.state else None
    t_all = time.perf_counter()
    res = {"settings": {k: v for k, v in vars(a).items() if k not in ("state", "json")},
           "target_fit_error_outside_e_mm": TARGET_MM, "cases": {}}
    for sex in a.sex:
        pipe = gen = None
        for case in a.cases:
            key = f"{sex}/{case}/{a.seed}/{a.noise_mm:g}/{a.method}/{a.pose}" + (
                "/auto" if a.models == "auto" else "")
            if key not in done:
                if pipe is None:
                    def one(s):
                        return Pipeline(TailorMe.load(s, template), FitConfig(method=a.method),
                                        PostConfig(collision=POST_COLLISION.replace(
                                            mode="paper")), unpose=a.pose == "standing")
                    pipe = (EitherSex({s: one(s) for s in ("female", "male")})
                            if a.models == "auto" else one(sex))
                    pipe.warm()
                t0 = time.perf_counter()
                if case == "mean_skin":
                    skin, wrap, note = template.mean_skin, template.mean_wrap, {}
                else:
                    gen = gen or AnnyPopulation(template, sex)
                    sk, so, note = case_parameters(gen, template, sex, case, a.seed)
                    lay = gen.layers(sk, so)[0]
                    skin, wrap = lay.skin, lay.wrap
                make_s = time.perf_counter() - t0
                r = {"key": key, "sex": sex, "case": case, **note, "make_s": make_s,
                     **run_case(pipe, template, skin, wrap, a.noise_mm, a.seed)}
                keep_record(done, log, r)
                pick = f", {r['sex_pick']['chosen']} model" if "sex_pick" in r else ""
                print(f"{key}: fit outside E {r['fit_error_mm']['outside_e']:.1f} mm, wrap "
                      f"{r['wrap_mae_mm']:.1f} mm, {r['intersections']} / {r['wrap_outside']}"
                      f"{pick}", file=sys.stderr, flush=True)
            res["cases"].setdefault(sex, {})[case] = done[key]
    rows = [r for s in res["cases"].values() for r in s.values()]
    res["all_clean"] = all(not (r["recount_intersections"] or r["recount_outside"]
                                or r["intersections"] or r["wrap_outside"]) for r in rows)
    if a.models == "auto":
        res["sex_right"] = {f"{r['sex']}/{r['case']}": r["sex_pick"]["chosen"] == r["sex"]
                            for r in rows if r["case"] != "mean_skin"}
    res["fit_target_met"] = {f"{r['sex']}/{r['case']}": r["fit_error_mm"]["outside_e"]
                             <= TARGET_MM for r in rows}
    res["wall_s"] = time.perf_counter() - t_all

    print(f"{'sex':6} {'case':14} {'BMI':>5} {'outE':>5} {'torso':>5} {'arms':>5} {'legs':>5} "
          f"{'clean':>5} {'wrap':>5} {'int':>4} {'out':>4} {'LR':>3} {'kept':>8} {'fit s':>5}")
    for r in rows:
        e = r["fit_error_mm"]
        print(f"{r['sex']:6} {r['case']:14} {r['truth']['bmi']:5.1f} {e['outside_e']:5.1f} "
              f"{e['torso']:5.1f} {e['arms']:5.1f} {e['legs']:5.1f} "
              f"{r['fit_error_vs_clean_mm']:5.1f} {r['wrap_mae_mm']:5.1f} "
              f"{r['recount_intersections']:4d} {r['recount_outside']:4d} "
              f"{'yes' if r['last_resort'] else 'no':>3} "
              f"{(r.get('pose') or {}).get('chosen', 'keep'):>8} {r['seconds']['fit']:5.1f}")
    print(f"all clean: {res['all_clean']}; fit error <= {TARGET_MM:g} mm outside E: "
          f"{sum(res['fit_target_met'].values())} of {len(rows)}")
    if a.json:
        write_text_atomic(a.json, json.dumps(res, indent=1))
    return 0 if res["all_clean"] else 1


if __name__ == "__main__":
    sys.exit(main())
