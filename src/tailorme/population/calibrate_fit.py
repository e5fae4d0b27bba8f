"""Fitting recipe real-v2's surrogate on Anny bodies (:mod:`.calibrate`).

``python -m tailorme.population.calibrate_fit [--sex male female] [--rounds 384 256 256]``
rewrites ``weights/real-v2-calibration.json`` (~1 min per 300 bodies on 2 cores). Round 0
is a wide proposal: controls uniform within their bounds, the free shape as the recipe draws
it, targets' ages from ANSUR; every later round draws bodies with the recipe itself under the
previous round's surrogate, so the fit concentrates where the recipe samples. Each round
makes the Anny skins exactly as the population does (:class:`.anny.AnnyPopulation`, posed
onto the lean skeleton), measures them (:func:`tailorme.core.anthropometry.
measure_ansur_batch`) and refits all rounds' bodies by ridge least squares in ANSUR SD
units. The table stores, per sex, the features' coefficients, ANSUR's means and SDs of the
targets, the held-out residual SD per target of the last round, and the Anny version.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from ..core.anthropometry import measure_ansur_batch
from ..core.io import write_text_atomic
from .anny import AnnyPopulation, anny_version
from .ansur import load_ansur
from .calibrate import (CALIBRATION_FILE, CONTROLS, TARGETS, adiposity, draw_free,
                        draw_targets,
                        features, free_names, sample_real_v2, standardise, tail_model,
                        to_parameters)

RIDGE = 1e-5


def measure_parameters(gen: AnnyPopulation, params: dict, batch: int = 32) -> dict:
    """ANSUR measurements (name -> (n,)) of the skins of ``params`` (skeletal / soft)."""
    n = len(params["skeletal"]["height"])
    out: dict = {}
    for s in range(0, n, batch):
        sk = {k: v[s:s + batch] for k, v in params["skeletal"].items()}
        so = {k: v[s:s + batch] for k, v in params["soft"].items()}
        m = measure_ansur_batch(gen.skins(sk, so), gen.template)
        for k, v in m.items():
            out.setdefault(k, []).append(v)
    return {k: np.concatenate(v) for k, v in out.items()}


def _proposal(sex: str, n: int, seed: int) -> tuple[dict, np.ndarray, np.ndarray]:
    streams = [np.random.default_rng([seed, k, 7]) for k in range(n)]
    ansur, tails = load_ansur(sex), tail_model(sex)
    targets = [draw_targets(sex, r, ansur, tails) for r in streams]
    years = np.array([t["age"] for t in targets])
    bmi = np.array([t["mass"] / t["stature"] ** 2 for t in targets])
    free = draw_free(sex, streams, years, adiposity(sex, bmi, ansur))
    # phenotypes uniform over their range, local-change controls N(0.2, 0.5) in their bounds
    lo, hi, mid = (np.array([v[i] for v in CONTROLS.values()]) for i in (1, 2, 3))
    c = np.array([np.where(np.arange(len(lo)) < 3, r.uniform(lo, hi),
                           np.clip(mid + 0.2 + 0.5 * r.normal(size=len(lo)), lo, hi))
                  for r in streams])
    return free, c, years


def fit_calibration(template, sex: str, rounds=(384, 256, 256), seed: int = 1000,
                    log=print) -> dict:
    """The surrogate table of ``sex`` (see the module docstring)."""
    a = load_ansur(sex)
    x = np.stack([a.values[k] for k in TARGETS], axis=1)
    x[:, TARGETS.index("mass")] = np.cbrt(x[:, TARGETS.index("mass")])
    unit = {"mean": x.mean(0), "sd": x.std(0, ddof=1)}
    mean, sd = unit["mean"], unit["sd"]
    names = free_names(sex)
    gen = AnnyPopulation(template, sex)
    xs, ys, cal, held = [], [], None, None
    for r, n in enumerate(rounds):
        t0 = time.time()
        if r == 0:
            free, c, years = _proposal(sex, n, seed)
            params = to_parameters(sex, c, free, years)
        else:
            params = sample_real_v2(sex, n, seed + r, calibration=cal)
            c = np.stack([_control_values(params, k) for k in CONTROLS], axis=1)
            free = _free_values(params, names)
        f = np.stack([free[k] for k in names], axis=1)
        m = measure_parameters(gen, params)
        y = standardise(np.stack([m[k] for k in TARGETS], axis=1), unit)
        x = features(c, f)
        if cal is not None:   # held-out error of the previous surrogate on this round
            held = (x @ cal["coef"] - y).std(0)
            log(f"{sex} round {r}: surrogate residual SD (ANSUR SD units) "
                + " ".join(f"{k}={v:.3f}" for k, v in zip(TARGETS, held)))
        xs.append(x)
        ys.append(y)
        xa, ya = np.concatenate(xs), np.concatenate(ys)
        scale = np.where(xa.std(0) > 0, xa.std(0), 1.0)      # ridge on standardised features
        reg = RIDGE * len(xa) * np.eye(xa.shape[1])
        xs_ = xa / scale
        coef = np.linalg.solve(xs_.T @ xs_ + reg, xs_.T @ ya) / scale[:, None]
        cal = {"coef": coef, "mean": mean, "sd": sd, "free": names, "targets": list(TARGETS)}
        log(f"{sex} round {r}: {n} bodies in {time.time() - t0:.0f} s, fit residual SD "
            + " ".join(f"{v:.3f}" for v in (xa @ coef - ya).std(0)))
    return {"coef": cal["coef"].tolist(), "mean": mean.tolist(), "sd": sd.tolist(),
            "free": names, "targets": list(TARGETS), "rounds": list(rounds), "seed": seed,
            "held_out_residual_sd": None if held is None else held.tolist(),
            "n_bodies": int(sum(rounds))}


def _control_values(params: dict, name: str) -> np.ndarray:
    """The control value a parameter table holds (inverse of ``to_parameters``)."""
    sk, so = params["skeletal"], params["soft"]
    if name == "legs":
        return 0.5 * (sk["measure-upperleg-height-incr"] + sk["measure-lowerleg-height-incr"])
    if name == "arms":
        return 0.5 * (sk["measure-upperarm-length-incr"] + sk["measure-lowerarm-length-incr"])
    label = CONTROLS[name][0][0]
    return sk[label] if label in sk else so[label]


def _free_values(params: dict, names) -> dict:
    sk, so = params["skeletal"], params["soft"]
    both = {**sk, **so}
    out = {}
    for k in names:
        if k == "legs-split":
            out[k] = 0.5 * (sk["measure-upperleg-height-incr"] - sk["measure-lowerleg-height-incr"])
        elif k == "arms-split":
            out[k] = 0.5 * (sk["measure-upperarm-length-incr"] - sk["measure-lowerarm-length-incr"])
        else:
            out[k] = both[k] if k in both else both[f"l-{k}"]
    return out


def main(argv=None) -> int:
    from ..core.template import load_template

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sex", nargs="+", default=["male", "female"], choices=["male", "female"])
    ap.add_argument("--rounds", nargs="+", type=int, default=[384, 256, 256])
    ap.add_argument("--out", default=str(CALIBRATION_FILE))
    args = ap.parse_args(argv)
    template = load_template()
    try:
        doc = json.loads(open(args.out).read())
    except (OSError, ValueError):
        doc = {}
    doc.setdefault("sexes", {})
    for sex in args.sex:
        doc["sexes"][sex] = fit_calibration(template, sex, tuple(args.rounds))
    doc.update(recipe="real-v2", anny_version=anny_version(), template_hash=template.hash)
    write_text_atomic(args.out, json.dumps(doc, indent=1) + "\n")
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
