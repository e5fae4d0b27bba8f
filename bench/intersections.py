"""Intersection-free post-processing on the shipped models (issue 11, item 4).

Per sex, bodies of four kinds go through the chain as the CLI runs it (``Pipeline`` with
``PostConfig(collision=POST_COLLISION.replace(mode="paper"))``, bones on):

* ``sample``: ``--n`` codes drawn as ``tailorme sample --seed S`` draws them (blocks of
  :data:`~tailorme.shape.pipeline.SAMPLE_BLOCK`), decoded, post-processed with the wrap side;
* ``far``: ``--far`` codes drawn at latent scale 3 (the CLI's largest ``--scale``);
* ``extreme``: ``--extreme`` codes with every latent at +-5 SD of the model's latent Gaussian
  (random signs), and as many at +-8 SD;
* ``fit``: ``--test-fits`` subjects of the test split of the population each model was
  trained on (rebuilt from the recipe in its card), fitted and post-processed as
  ``Pipeline.fit`` does (``--method``).

For each body: before post-processing (the decoded / fitted layers) and after it, the cut
wrap's crossing triangle pairs (grid + exact test) and the full wrap's vertices outside the
skin by winding number, E included (``Layers.full_wrap`` with the shrink before,
``PostResult.full_wrap`` after, recounted independently of ``PostResult``); for information
the full wrap's crossing pairs (E's own triangles too; the template's mean has 106, all in
E); which stages were needed (second resolve round, the last resort, skin untangling, E
lift); the fraction of bone vertices inside the skin after (and, where the second round was
needed, before, with the bones' largest move); and the times. The cost of the last resort
where it is not needed: ``enforce_inside`` and ``lift_excluded_inside`` timed on already
clean outputs (the chain calls only the E lift there).

Resumable: each body's record is appended to ``--state`` (JSON lines) as it is done; a rerun
skips the bodies already there, and ``--summarise`` reports those done so far (each kind's
``n`` says how many) without making more.

    OMP_NUM_THREADS=1 .venv/bin/python bench/intersections.py --state /tmp/work/int.jsonl \\
        --json bench/results/intersections.json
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

sys.path.insert(0, str(Path(__file__).parent))
from out_of_population import keep_record, read_state  # noqa: E402
from transfer import cpu_snapshot, foreign_cores  # noqa: E402  (one implementation)

warnings.filterwarnings("ignore", message=".*[Ss]parse.*")


def codes_of(model, kind: str, n: int, seed: int) -> np.ndarray:
    """(n, 103) codes of one kind (see the module docstring)."""
    from tailorme.shape.pipeline import SAMPLE_BLOCK

    if kind in ("sample", "far"):
        scale = 1.0 if kind == "sample" else 3.0
        blocks = [model.sample(min(SAMPLE_BLOCK, n - s), seed if s == 0 else
                               [seed, s // SAMPLE_BLOCK], scale)
                  for s in range(0, n, SAMPLE_BLOCK)]
        return np.concatenate(blocks)[:n]
    mean, cov = model.latent_gaussian()
    sd, rng = np.sqrt(np.diag(cov)), np.random.default_rng([seed, 5])
    half = (n + 1) // 2
    sign = rng.choice([-1.0, 1.0], size=(n, len(mean)))
    level = np.where(np.arange(n) < half, 5.0, 8.0)[:, None]
    return mean + level * sd * sign


def test_fit_scans(template, model, n: int):
    """The first ``n`` test subjects of the model's training population: (ids, skins, wraps)."""
    from tailorme.population.anny import PopulationConfig, generate
    from tailorme.population.subjects import assign_splits

    from tailorme.shape.card import shipped_weights

    recipe = json.loads(shipped_weights(model.sex).with_name(f"{model.sex}-eval.json")
                        .read_text())
    config = PopulationConfig.from_recipe(recipe["population"]["recipe"], template)
    splits = assign_splits(config.ids(), config.seed)
    idx = [k for k, i in enumerate(config.ids()) if splits[i] == "test"][:n]
    subs = [s for block in generate(template, config, idx) for s in block[0]]
    return ([s.id for s in subs], [s.layers.skin for s in subs], [s.layers.wrap for s in subs])


def bones_inside(skin, bones, template) -> float:
    from tailorme.mesh.intersect import winding_number

    return float((winding_number(skin, template.skin_faces, bones) > 0.5).mean())


def one_body(pipe, template, body, scan, truth_wrap=None, full_check: bool = True) -> dict:
    """Counts before / after the chain for one body (decoded or fitted layers);
    ``full_check``: also the full wrap's crossing pairs after (for information)."""
    from tailorme.core.collision import count_intersections, wrap_outside_skin

    t = template
    out0 = wrap_outside_skin(body.skin, body.full_wrap(t), t)
    before = {"intersections": count_intersections(body.skin, body.wrap, t),
              "outside": len(out0), "outside_in_e": int(np.isin(out0, t.excluded).sum())}
    t0 = time.perf_counter()
    post = pipe.post(body, scan=scan, resolve="wrap")
    post_s = time.perf_counter() - t0
    skin, wrap = post.layers.skin, post.layers.wrap
    out = wrap_outside_skin(skin, post.full_wrap, t)
    lr = post.last_resort
    rec = {
        "before": before,
        "after": {"intersections": int(post.intersections), "outside": int(post.wrap_outside),
                  "recount_intersections": count_intersections(skin, wrap, t),
                  "recount_outside": len(out),
                  "recount_outside_in_e": int(np.isin(out, t.excluded).sum())},
        "resolve_converged": bool(post.report.converged),
        "fallback": post.fallback_report is not None,
        "last_resort": lr is not None,
        "last_resort_s": None if lr is None else float(post.seconds["last_resort"]),
        "last_resort_final_enforce_s": None if lr is None else lr.seconds,
        "last_resort_converged": None if lr is None else lr.converged,
        "last_resort_rounds": None if lr is None else lr.rounds,
        "untangled": post.untangled, "lifted": post.lifted, "on_skin": post.on_skin,
        "bones_inside_after": bones_inside(skin, post.bones, t),
        "post_s": post_s, "post_steps_s": {k: float(v) for k, v in post.seconds.items()},
    }
    if full_check:
        rec["after"]["full_wrap_intersections"] = count_intersections(skin, post.full_wrap, t)
    if post.fallback_report is not None or lr is not None:  # the bones before a chain that did much
        b0 = pipe.post.bone_embedding(body)
        rec["bones_inside_before"] = bones_inside(body.skin, b0, t)
        rec["bones_max_move_mm"] = float(1000 * np.linalg.norm(post.bones - b0, axis=1).max())
    if truth_wrap is not None:
        rec["wrap_mae_mm"] = float(1000 * np.abs(wrap - truth_wrap).mean())
    return rec


def not_needed_cost(template, post_results) -> dict:
    """Seconds of the last resort's parts called on clean outputs (nothing to do)."""
    from tailorme.core.collision import enforce_inside, lift_excluded_inside

    enf, lift = [], []
    for skin, wrap, full in post_results:
        t0 = time.perf_counter()
        _, rep = enforce_inside(skin, wrap, template)
        enf.append(time.perf_counter() - t0)
        assert rep.converged and rep.rounds == 0
        t0 = time.perf_counter()
        lift_excluded_inside(skin, full, template)
        lift.append(time.perf_counter() - t0)
    return {"n": len(enf), "enforce_inside_s_mean": float(np.mean(enf)),
            "lift_excluded_inside_s_mean": float(np.mean(lift))}


def summarise(recs: list[dict]) -> dict:
    if not recs:
        return {"n": 0}

    def tot(side, key):
        v = np.array([r[side][key] for r in recs if key in r[side]])
        return {"n": len(v), "bodies": int((v > 0).sum()), "total": int(v.sum()),
                "max": int(v.max()) if len(v) else 0}

    def some(key, fn):
        v = [r[key] for r in recs if key in r]
        return float(fn(v)) if v else None

    post = np.array([r["post_s"] for r in recs])
    lr = np.array([r["last_resort"] for r in recs])
    lrs = np.array([r["last_resort_s"] or 0.0 for r in recs])
    out = {"n": len(recs),
           "before": {k: tot("before", k) for k in ("intersections", "outside", "outside_in_e")},
           "after": {k: tot("after", k) for k in ("intersections", "outside",
                                                  "recount_intersections", "recount_outside",
                                                  "recount_outside_in_e",
                                                  "full_wrap_intersections")},
           "resolve_not_converged": int(sum(not r["resolve_converged"] for r in recs)),
           "fallback_round": int(sum(r["fallback"] for r in recs)),
           "last_resort": int(lr.sum()),
           "last_resort_not_converged": int(sum(r["last_resort_converged"] is False
                                                for r in recs)),
           "untangled_bodies": int(sum(r["untangled"] > 0 for r in recs)),
           "lifted_bodies": int(sum(r["lifted"] > 0 for r in recs)),
           "bones_inside_after_min": some("bones_inside_after", min),
           "bones_inside_before_min_fallback": some("bones_inside_before", min),
           "bones_max_move_mm_median_fallback": some("bones_max_move_mm", np.median),
           "post_s": {"mean": float(post.mean()), "median": float(np.median(post)),
                      "max": float(post.max())},
           "post_s_without_last_resort_mean": float(post[~lr].mean()) if (~lr).any() else None,
           "post_s_with_last_resort_mean": float(post[lr].mean()) if lr.any() else None,
           "last_resort_s": ({"mean": float(lrs[lr].mean()), "max": float(lrs[lr].max())}
                             if lr.any() else None)}
    if "wrap_mae_mm" in recs[0]:
        out["wrap_mae_mm_mean"] = float(np.mean([r["wrap_mae_mm"] for r in recs]))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=500, help="samples per sex (default 500)")
    ap.add_argument("--far", type=int, default=20, help="codes at latent scale 3 per sex")
    ap.add_argument("--extreme", type=int, default=6,
                    help="codes at +-5 and +-8 SD per sex (half each)")
    ap.add_argument("--test-fits", type=int, default=12,
                    help="test-split subjects fitted per sex (0: none)")
    ap.add_argument("--method", default="fast", help="fit method (the CLI's default: fast)")
    ap.add_argument("--sex", nargs="+", default=["female", "male"])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--state", help="JSON lines of finished bodies (resume from it)")
    ap.add_argument("--json", help="write the results here")
    ap.add_argument("--summarise", action="store_true",
                    help="only summarise the bodies already in --state (how many: each n)")
    a = ap.parse_args(argv)
    import torch

    from tailorme.core.io import write_text_atomic
    from tailorme.core.layers import Layers
    from tailorme.core.template import load_template
    from tailorme.shape.fit import FitConfig
    from tailorme.shape.model import TailorMe
    from tailorme.shape.pipeline import Pipeline
    from tailorme.shape.post import POST_COLLISION, PostConfig

    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "1")))
    template = load_template()
    done = read_state(a.state)
    log = open(a.state, "a") if a.state else None
    t_all, snap0 = time.perf_counter(), cpu_snapshot()
    res = {"settings": {k: v for k, v in vars(a).items() if k not in ("state", "json")},
           "sexes": {}}
    for sex in a.sex:
        model = TailorMe.load(sex, template)
        pipe = Pipeline(model, FitConfig(method=a.method),
                        PostConfig(collision=POST_COLLISION.replace(mode="paper"))).warm()
        recs, clean = {}, []
        jobs = [(kind, n) for kind, n in (("sample", a.n), ("far", a.far),
                                          ("extreme", a.extreme)) if n]
        for kind, n in jobs:
            codes = codes_of(model, kind, n, a.seed)
            recs[kind] = []
            for i, code in enumerate(codes):
                # far / extreme codes depend on how many are drawn; samples are those of
                # `tailorme sample --n 500` (block 0 is the same for any n >= 256)
                key = f"{sex}/{kind}/{a.seed}/{i}" if kind == "sample" else \
                    f"{sex}/{kind}{n}/{a.seed}/{i}"
                if key not in done and a.summarise:
                    continue
                if key not in done:
                    t0 = time.perf_counter()
                    body = model.decode_layers(code[None])[0]
                    dec = time.perf_counter() - t0
                    r = {"key": key, "decode_s": dec,
                         **one_body(pipe, template, body, None)}
                    keep_record(done, log, r)
                    print(f"{key}: {r['before']} -> {r['after']}, last resort "
                          f"{r['last_resort']}, {r['post_s']:.1f} s", file=sys.stderr, flush=True)
                if key in done:
                    recs[kind].append(done[key])
        if a.test_fits:
            keys = [f"{sex}/fit/{a.method}/{i}" for i in range(a.test_fits)]
            if not all(k in done for k in keys) and not a.summarise:
                try:
                    ids, skins, wraps = test_fit_scans(template, model, a.test_fits)
                except Exception as exc:  # the population code is being reworked: say so
                    print(f"no test fits for {sex}: {exc!r}", file=sys.stderr)
                    res.setdefault("test_fit_errors", {})[sex] = repr(exc)
                    ids, skins, wraps = [], [], []
                for key, sid, skin, wrap in zip(keys, ids, skins, wraps):
                    if key in done:
                        continue
                    t0 = time.perf_counter()
                    fit = pipe.fitter(skin)
                    fit_s = time.perf_counter() - t0
                    body = Layers(fit.layers[0].wrap, fit.target[0])
                    r = {"key": key, "id": sid, **one_body(pipe, template, body, fit.target[0],
                                                           wrap),
                         "fit_s": fit_s, "skin_mae_mm": float(fit.skin_mae_mm[0])}
                    keep_record(done, log, r)
                    print(f"{key} ({sid}): {r['before']} -> {r['after']}, last resort "
                          f"{r['last_resort']}", file=sys.stderr, flush=True)
            recs["fit"] = [done[k] for k in keys if k in done]
        # the last resort's cost where nothing is wrong: clean outputs of the first samples
        for code in codes_of(model, "sample", min(5, a.n or 5), a.seed):
            p = pipe.post(model.decode_layers(code[None])[0], resolve="wrap")
            if not (p.intersections or p.wrap_outside):
                clean.append((p.layers.skin, p.layers.wrap, p.full_wrap))
        res["sexes"][sex] = {kind: summarise(v) for kind, v in recs.items()}
        res["sexes"][sex]["not_needed"] = not_needed_cost(template, clean)
    res["all_clean"] = all(v["after"][k]["total"] == 0 for s in res["sexes"].values()
                           for kind, v in s.items() if kind != "not_needed" and v["n"]
                           for k in ("intersections", "outside", "recount_intersections",
                                     "recount_outside"))
    res["wall_s"] = time.perf_counter() - t_all
    res["foreign_cores"] = round(foreign_cores(snap0, cpu_snapshot()), 2)
    res["loadavg_1min"] = os.getloadavg()[0]

    print(f"{'sex':6} {'kind':8} {'n':>4} {'int>0 before':>12} {'out>0 before':>12} "
          f"{'int after':>9} {'out after':>9} {'fullint':>7} {'fallback':>8} {'last res':>8} "
          f"{'post s':>6} {'lr s':>5} {'bones in':>8}")
    for sex, s in res["sexes"].items():
        for kind, v in s.items():
            if kind == "not_needed" or not v["n"]:
                continue
            lr = v["last_resort_s"]["mean"] if v["last_resort_s"] else 0.0
            print(f"{sex:6} {kind:8} {v['n']:4d} {v['before']['intersections']['bodies']:12d} "
                  f"{v['before']['outside']['bodies']:12d} "
                  f"{v['after']['recount_intersections']['total']:9d} "
                  f"{v['after']['recount_outside']['total']:9d} "
                  f"{v['after']['full_wrap_intersections']['total']:7d} "
                  f"{v['fallback_round']:8d} {v['last_resort']:8d} {v['post_s']['mean']:6.2f} "
                  f"{lr:5.2f} {v['bones_inside_after_min']:8.3f}")
        nn = s["not_needed"]
        print(f"{sex:6} last resort on clean bodies: enforce_inside "
              f"{nn['enforce_inside_s_mean']:.3f} s, E lift {nn['lift_excluded_inside_s_mean']:.3f} s")
    print(f"all clean: {res['all_clean']}")
    if a.json:
        write_text_atomic(a.json, json.dumps(res, indent=1))
    return 0 if res["all_clean"] else 1


if __name__ == "__main__":
    sys.exit(main())
