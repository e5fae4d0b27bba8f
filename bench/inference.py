"""Latency of inference on this machine (paper 6.4: < 100 ms fit on an RTX 3090, +700 ms post).

Measures, in one run, per scan (median over the scans):

* ``fit_paper_s``: the paper's / viewer's Adam procedure (z0 = 0, lr 0.075, <= 100 steps);
* ``fit_fast_s``: ours (encoder start from a guessed wrap, 6 encoder passes, 8 refinement
  steps, the extension for skins still above 5 mm), with both methods' skin MAE (and wrap
  MAE against the ground truth when the scans come from a population);
* ``tradeoff`` (``--tradeoff 6x8,3x5,...``): the fast fit with other encoder passes x
  refinement steps on the same scans: median seconds, mean skin and wrap MAE (what the
  latency goal costs in accuracy);
* ``decode_s``: one decode of one code; ``post_s`` and each post-processing step
  (symmetrise + head stitch, smooth, resolve, shrink, bones, checks); ``edit_s``: the whole
  demo edit (fit, arms -38 mm and waist -50 mm, delta manipulation, post-processing);
* ``batched_fit_fast_s_per_scan``: the fast fit of all scans in one batch, per scan.

Operators (factorisations) are built before timing; their build time is reported apart.
Scans: the test split of ``--population DIR`` (ground truth known), else draws of the model.

Cold columns (``tailorme fit`` run as a user runs it, a new process each time, wall time):

* ``cold_fit_s``: median of ``--cold-runs`` runs on the first scan with the caches warm
  (on-disk operators, numba's compiled kernels); ``cold_fit_keep_s`` the same with
  ``--pose keep`` (no pose step: what a scan that fits within 5 mm as it stands costs);
* ``cold_fit_posed_s``: the same on a scan that takes the pose step (a synthetic Anny body
  with its arms raised 45 degrees, ``--posed-runs``; ``posed_scan_pose_step`` says whether
  it did and the step's seconds in the process); ``cold_fit_posed_auto_s`` the same with
  ``--sex auto`` (what leaving ``--sex`` out does: both shipped models, each through the
  pose step; every other column names ``--sex``);
* ``python_bytecode``: whether tailorme's modules were compiled (``PYTHONDONTWRITEBYTECODE``
  set and no ``.pyc``: every command compiles them, 0.25 s);
* ``first_ever_fit_s``: one run with an empty ``$TAILORME_CACHE`` and ``$NUMBA_CACHE_DIR``
  (everything built and compiled; ``--no-first-ever`` skips it);
* ``folder_s_per_scan``: ``tailorme fit FOLDER`` on ``--folder`` scans in one call (one
  pipeline), wall time per scan, the start-up included once.

Run:  .venv/bin/python bench/inference.py --population POP --json bench/results/inference.json
"""

from __future__ import annotations

import argparse
import os
import platform
import re
import sys
import time
import warnings

import numpy as np
import torch

from tailorme.shape.edit import EditRequest
from tailorme.shape.fit import FitConfig, Fitter
from tailorme.shape.pipeline import Pipeline
from tailorme.core.io import write_text_atomic
from tailorme.core.layers import Layers
from tailorme.shape.model import TailorMe
from tailorme.core.template import load_template

warnings.filterwarnings("ignore", message=".*[Ss]parse.*")

GOALS = {"fit_paper_s": 2.0, "fit_fast_s": 0.5, "post_s": 0.5, "decode_s": 0.05,
         "cold_fit_s": 5.0, "cold_fit_posed_s": 5.0}


def cold_runs(a, skins, template) -> dict:
    """Wall times of ``tailorme fit`` processes (see the module docstring)."""
    import subprocess
    import tempfile
    from pathlib import Path

    from tailorme.core.io import write_mesh

    cli = [sys.executable, "-m", "tailorme"]
    tmp = Path(tempfile.mkdtemp(prefix="tailorme-bench-"))
    scan = write_mesh(tmp / "scan.ply", skins[0], template.skin_faces)

    def fit(args, env=None) -> float:
        t = time.perf_counter()
        res = subprocess.run([*cli, "fit", "--sex", a.sex, "--pose", a.pose, "--device",
                              a.device, *(["--model", a.model] if a.model else []),
                              *map(str, args)],  # last: its --pose wins
                             capture_output=True, text=True, env={**os.environ, **(env or {})},
                             timeout=1800)
        if res.returncode not in (0, 3):
            raise SystemExit(f"tailorme fit failed ({res.returncode}): {res.stderr[-500:]}")
        return time.perf_counter() - t

    out = {}
    if a.first_ever:
        fresh = {"TAILORME_CACHE": str(tmp / "cache"), "NUMBA_CACHE_DIR": str(tmp / "numba")}
        out["first_ever_fit_s"] = fit([scan, "-o", tmp / "o0"], fresh)
    fit([scan, "-o", tmp / "o1"])  # warms the caches of this machine
    out["cold_fit_s"] = float(np.median([fit([scan, "-o", tmp / f"c{k}"])
                                         for k in range(a.cold_runs)]))
    if a.pose == "standing":  # the same scan without the pose step
        out["cold_fit_keep_s"] = float(np.median([
            fit([scan, "-o", tmp / f"k{k}", "--pose", "keep"]) for k in range(a.cold_runs)]))
    if a.pose == "standing" and a.posed_runs:
        # a scan that takes the pose step: an Anny body (never drawn by a population) with
        # its arms raised 45 degrees, in template topology
        import json

        from tailorme.register.synthetic import synthetic_scan

        posed = synthetic_scan(template, a.sex, 0, yaw_deg=0.0, arm_abduction_deg=45.0)
        pscan = write_mesh(tmp / "posed.ply", posed.truth_posed, template.skin_faces)
        fit([pscan, "-o", tmp / "p", "--json", tmp / "p.json"])
        out["cold_fit_posed_s"] = float(np.median([
            fit([pscan, "-o", tmp / f"p{k}"]) for k in range(a.posed_runs)]))
        doc = json.loads((tmp / "p.json").read_text())
        out["posed_scan_pose_step"] = {"taken": "pose" in doc,
                                       "pose_s": doc["seconds_by_step"].get("pose")}
        if not a.model:  # the same with both shipped models (--sex auto: a second fit)
            out["cold_fit_posed_auto_s"] = float(np.median([
                fit([pscan, "-o", tmp / f"a{k}", "--sex", "auto"])
                for k in range(a.posed_runs)]))
    if a.folder:
        folder = tmp / "folder"
        for k in range(a.folder):
            write_mesh(folder / f"scan{k:02d}.ply", skins[k % len(skins)], template.skin_faces)
        out["folder_scans"] = a.folder
        out["folder_s_per_scan"] = fit([folder, "-o", tmp / "of"]) / a.folder
    return out


def _bytecode() -> dict:
    """Whether the cold commands found tailorme's modules compiled: an editable install
    compiles them on first import unless ``PYTHONDONTWRITEBYTECODE`` is set (some containers
    set it; then every command compiles its ~45 modules again, 0.25 s on 2 cores)."""
    import tailorme

    src = os.path.dirname(tailorme.__file__)
    n = sum(f.endswith(".pyc") for _, _, fs in os.walk(src) for f in fs)
    return {"PYTHONDONTWRITEBYTECODE": os.environ.get("PYTHONDONTWRITEBYTECODE", ""),
            "compiled_modules": n}


def scans_of(args, model, template):
    if args.population:
        from tailorme.population.subjects import load_folder

        pop, _ = load_folder(args.population, template, sex=model.sex)
        subs = pop.split(args.split)[:args.n]
        return [s.layers.skin for s in subs], [s.layers.wrap for s in subs]
    codes = model.sample(args.n, seed=args.seed)
    layers = model.decode_layers(codes)
    return [ly.skin for ly in layers], [ly.wrap for ly in layers]


def tradeoff_rows(spec: str, model, skins, wraps) -> dict:
    """``"6x8,3x5"`` -> per setting (encoder passes x refinement steps) of the fast fit:
    median seconds, mean skin MAE and mean wrap MAE (mm) over the scans."""
    out = {}
    for item in filter(None, spec.split(",")):
        passes, steps = (int(v) for v in item.lower().split("x"))
        fit = Fitter(model, FitConfig(encoder_passes=passes, refine_steps=steps))
        ts, skin, wrap = [], [], []
        for s, w in zip(skins, wraps):
            t = time.perf_counter()
            r = fit(s)
            ts.append(time.perf_counter() - t)
            skin.append(float(r.skin_mae_mm[0]))
            wrap.append(float(1000 * np.abs(r.layers[0].wrap - w).mean()))
        out[f"{passes}x{steps}"] = {"median_s": float(np.median(ts)),
                                    "skin_mae_mm": float(np.mean(skin)),
                                    "wrap_mae_mm": float(np.mean(wrap))}
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--sex", default="female")
    p.add_argument("--model", help="checkpoint (default: the shipped model of --sex)")
    p.add_argument("--population", help="population folder: fit its --split subjects")
    p.add_argument("--split", default="test")
    p.add_argument("--n", type=int, default=5, help="number of scans")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--json")
    p.add_argument("--cold-runs", type=int, default=3, help="tailorme fit processes timed")
    p.add_argument("--posed-runs", type=int, default=3, help="tailorme fit processes timed on "
                   "a scan that takes the pose step (0: none)")
    p.add_argument("--folder", type=int, default=20, help="scans in the one-call folder run "
                   "(0: none)")
    p.add_argument("--no-first-ever", dest="first_ever", action="store_false",
                   help="skip the run with empty caches")
    p.add_argument("--tradeoff", default="",
                   help="fast-fit settings PASSESxSTEPS,... timed on the same scans")
    p.add_argument("--pose", default="standing", choices=("standing", "keep"),
                   help="--pose of the tailorme fit runs (keep: no Anny needed)")
    a = p.parse_args(argv)
    bad = [x for x in filter(None, a.tradeoff.split(",")) if not re.fullmatch(r"\d+[xX]\d+", x)]
    if bad:  # before the model loads and the scans are fitted
        p.error(f"--tradeoff: {bad} are not PASSESxSTEPS (e.g. 6x8,3x5)")
    load0 = os.getloadavg()[0]  # before this run's own load: how idle the machine was
    if a.threads:
        torch.set_num_threads(a.threads)
    template = load_template()
    model = TailorMe.load(a.model or a.sex, template, device=a.device)
    t0 = time.perf_counter()
    pipe = Pipeline(model).warm()
    build_s = time.perf_counter() - t0
    skins, wraps = scans_of(a, model, template)
    fitters = {m: Fitter(model, FitConfig(method=m)) for m in ("paper", "fast")}
    fitters["fast"](skins[0])  # warm-up (numba, allocator)
    rows = []
    for skin, wrap in zip(skins, wraps):
        row = {}
        for m, f in fitters.items():
            t = time.perf_counter()
            r = f(skin)
            row[f"fit_{m}_s"] = time.perf_counter() - t
            row[f"fit_{m}_skin_mae_mm"] = float(r.skin_mae_mm[0])
            row[f"fit_{m}_wrap_mae_mm"] = float(1000 * np.abs(r.layers[0].wrap - wrap).mean())
            row[f"fit_{m}_steps"] = int(r.steps[0])
        code = r.code
        t = time.perf_counter()
        model.decode(code)
        row["decode_s"] = time.perf_counter() - t
        body = Layers(r.layers[0].wrap, skin)
        t = time.perf_counter()
        post = pipe.post(body, scan=skin, resolve="wrap")
        row["post_s"] = time.perf_counter() - t
        row.update({f"post_{k}_s": v for k, v in post.seconds.items()})
        row["post_intersections"] = post.intersections
        t = time.perf_counter()
        oc = pipe.edit(skin, EditRequest({"arm_length": -0.038, "waist": -0.05}))
        row["edit_s"] = time.perf_counter() - t
        row["edit_only_s"] = oc.seconds["edit"]
        row["edit_max_error_mm"] = max(abs(v) for v in oc.edit_errors_mm.values())
        row["edit_intersections"] = oc.post.intersections
        rows.append(row)
        print(f"scan {len(rows)}: " + ", ".join(f"{k} {v:.3g}" for k, v in row.items()
                                               if k.endswith("_s")), file=sys.stderr)
    t = time.perf_counter()
    fitters["fast"](np.stack(skins))
    batched = (time.perf_counter() - t) / len(skins)
    tradeoff = tradeoff_rows(a.tradeoff, model, skins, wraps)
    cold = cold_runs(a, skins, template) if a.cold_runs > 0 else {}
    res = {k: float(np.median([r[k] for r in rows])) for k in rows[0]}
    res.update(cold)
    res.update({f"{k}_max": float(np.max([r[k] for r in rows])) for k in
                ("post_intersections", "edit_intersections", "edit_max_error_mm")})
    res.update(batched_fit_fast_s_per_scan=batched, operators_build_s=build_s,
               n_scans=len(rows), scans=("population " + a.split) if a.population else "model",
               sex=model.sex, device=a.device, threads=torch.get_num_threads(),
               cpu=platform.processor() or platform.machine(), cores=os.cpu_count(),
               loadavg_1min=load0, loadavg_1min_after_cold=os.getloadavg()[0],
               python_bytecode=_bytecode(),
               goals_s=GOALS, tradeoff=tradeoff, per_scan=rows)
    print(f"{'metric':<32}{'value':>12}{'goal':>10}")
    for k, v in res.items():
        if isinstance(v, float):
            goal = GOALS.get(k)
            print(f"{k:<32}{v:>12.4g}{'' if goal is None else f'<= {goal:g}':>10}")
    if tradeoff:
        print(f"{'passes x steps':<16}{'median s':>10}{'skin mm':>10}{'wrap mm':>10}")
        for k, r in tradeoff.items():
            print(f"{k:<16}{r['median_s']:>10.3f}{r['skin_mae_mm']:>10.2f}"
                  f"{r['wrap_mae_mm']:>10.2f}")
    if a.json:
        import json

        write_text_atomic(a.json, json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
