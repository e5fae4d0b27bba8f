"""Training throughput (samples/s) of the TailorMe model on this machine, with the real pipeline.

Runs :func:`tailorme.learn.train.train` for a few steps per setting (quadruplets per batch, DataLoader
workers) on a population folder, or by default on a small synthetic population (smooth
deformations of the template mean, no Anny needed), and reports the median samples/s of the
steps after the first. Every sample is generated on the fly by the volumetric transfer, as in
real training; the device is the CPU unless ``--device cuda``.

    .venv/bin/python bench/train_throughput.py --json bench/results/train_throughput.json
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import sys
import tempfile
import time
import warnings

import numpy as np

from tailorme.core.io import write_text_atomic

warnings.filterwarnings("ignore")


def synthetic_population(template, n: int = 12):
    """``n`` bodies: the mean under smooth random warps and scalings (wrap and skin alike)."""
    from tailorme.core.layers import Layers
    from tailorme.population.subjects import Population, Subject, assign_splits

    rng = np.random.default_rng(0)
    mean = Layers.mean(template)
    subjects, ids = [], [f"s{k:02d}" for k in range(n)]
    splits = assign_splits(ids, 0)
    for sid in ids:
        k = rng.normal(size=(3, 3)) * 2.0
        ph = rng.uniform(0, 2 * np.pi, 3)
        s = 1 + 0.04 * rng.normal(size=3)

        def warp(p, k=k, ph=ph, s=s):
            return (p + 0.015 * np.sin(p @ k.T + ph)) * s

        subjects.append(Subject(sid, "female", mean.map(warp), {}, splits[sid]))
    return Population("female", tuple(subjects))


def run(population, template, quads: int, workers: int, steps: int, device: str) -> dict:
    from tailorme.learn.train import TrainConfig, train

    with tempfile.TemporaryDirectory() as out:
        cfg = TrainConfig(sex=population.sex, epochs=1, quads_per_batch=quads,
                          steps_per_epoch=steps, seed=0, checkpoint_every=10_000,
                          num_workers=workers, device=device, quiet=True)
        t = time.perf_counter()
        train(cfg, population, template, out)
        wall = time.perf_counter() - t
        with open(os.path.join(out, "metrics.csv")) as fh:
            rows = [r for r in csv.DictReader(fh) if r["kind"] == "train"]
    rates = [float(r["samples_per_s"]) for r in rows[1:]] or [float(rows[0]["samples_per_s"])]
    return {"quads": quads, "batch": 4 * quads, "workers": workers, "steps": steps,
            "samples_per_s": float(np.median(rates)), "wall_s": wall}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json")
    ap.add_argument("--population", help="population folder (default: synthetic, 12 bodies)")
    ap.add_argument("--steps", type=int, default=4)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--settings", default="1:0,2:0,2:1", help="quads:workers,...")
    args = ap.parse_args(argv)
    import torch

    from tailorme.core.template import load_template

    template = load_template()
    if args.population:
        from tailorme.population.subjects import load_folder

        population, _ = load_folder(args.population, template)
    else:
        population = synthetic_population(template)
    results = {"device": args.device, "torch_threads": torch.get_num_threads(),
               "cpu_count": os.cpu_count(), "population": args.population or "synthetic-12",
               "runs": []}
    print(f"{'batch':>6}{'workers':>8}{'samples/s':>11}{'wall s':>8}")
    for item in args.settings.split(","):
        q, w = (int(x) for x in item.split(":"))
        r = run(population, template, q, w, args.steps, args.device)
        results["runs"].append(r)
        print(f"{r['batch']:>6}{r['workers']:>8}{r['samples_per_s']:>11.2f}{r['wall_s']:>8.1f}")
    if args.json:
        write_text_atomic(args.json, json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
