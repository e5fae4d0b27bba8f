"""Benchmark of scan registration (issue 12; paper section 3.1) on synthetic scans with known
truth (:mod:`tailorme.register.synthetic`: Anny bodies the population never drew, in their own
pose, other topologies, noise, holes, floor, clutter, frames and units).

Per case: the vertex error of the registered standing skin against the truth outside E (mean /
p95 mm, in the population frame, no alignment; and with the mean offset removed, a translation
the fitter estimates itself), the same of the registration in the scan's pose against the
posed truth, the residuals both ways against the scan outside E (mean / p95 mm) and
against the noise-free surface, the detected units / up / facing against the truth, the pose
difference removed, and the seconds per step (wall) with the process CPU seconds and the cores
other processes kept busy (the machine is shared). The people unlike the posable body
(:data:`BEYOND`: shapes no Anny body has, the heaviest bodies, SPRING's and SMPL's vertex
counts) are summarised apart, under issue 12's bar for real scans (residuals both ways).

Run:  .venv/bin/python bench/register.py --json bench/results/register.json
      [--cases a,b] [--resume] [--big] (the 300k-vertex scan) [--no-beyond] [--threads 2]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from transfer import cpu_snapshot, foreign_cores  # noqa: E402  (one implementation)

#: name -> (sex, seed, synthetic_scan options). Arms 10-55 degrees abduction, elbows bent
#: (every case: the synthetic bodies' own poses).
CASES = {
    "anny_y_m": ("female", 1, dict(topology="anny")),
    "anny_z_mm_floor_soles": ("female", 2, dict(topology="anny", up="z", units="mm", floor=True,
                                                holes=("soles",))),
    "smpl_count_z_m": ("female", 3, dict(topology="decimated", up="z")),
    "smpl_count_y_cm": ("male", 4, dict(topology="decimated", units="cm")),
    "subdiv_mm_floor": ("male", 5, dict(topology="subdivided", units="mm", floor=True)),
    "subdiv_noise1_holes": ("female", 6, dict(topology="subdivided", noise_mm=1.0,
                                              holes=("soles", "armpits", "crown"))),
    "points_noise1_cm": ("female", 7, dict(topology="points", noise_mm=1.0, units="cm")),
    "points_noise2_z_mm": ("male", 8, dict(topology="points", noise_mm=2.0, up="z",
                                           units="mm")),
    "points_noise3": ("female", 9, dict(topology="points", noise_mm=3.0)),
    "points_noise2_holes_floor": ("male", 10, dict(topology="points", noise_mm=2.0, floor=True,
                                                   holes=("soles", "armpits", "crown"))),
    "anny_all_holes_z_cm": ("male", 11, dict(topology="anny", up="z", units="cm",
                                             holes=("soles", "armpits", "crown"))),
    "anny_clutter_floor": ("female", 12, dict(topology="anny", floor=True, clutter=True)),
    "smpl_count_noise2_mm": ("male", 13, dict(topology="decimated", noise_mm=2.0, units="mm")),
    "subdiv_tilt5_z": ("female", 14, dict(topology="subdivided", up="z", tilt_deg=5.0)),
    "anny_noise3_floor_mm": ("male", 15, dict(topology="anny", noise_mm=3.0, floor=True,
                                              units="mm", holes=("soles",))),
    "points_noise1_z_cm_clutter": ("female", 16, dict(topology="points", noise_mm=1.0, up="z",
                                                      units="cm", clutter=True)),
    "smpl_count_holes_floor_z": ("female", 17, dict(topology="decimated", up="z", floor=True,
                                                    holes=("soles", "armpits"))),
    "anny_turned_180": ("male", 18, dict(topology="anny", yaw_deg=180.0)),
    "subdiv_noise2_cm_holes": ("male", 19, dict(topology="subdivided", noise_mm=2.0,
                                                units="cm", holes=("armpits", "crown"))),
    "points_dense_noise1": ("female", 20, dict(topology="points", n_points=150_000,
                                               noise_mm=1.0, holes=("soles",))),
    "anny_male_z_mm": ("male", 21, dict(topology="anny", up="z", units="mm")),
    "smpl_count_tilt3_cm": ("female", 22, dict(topology="decimated", units="cm",
                                               tilt_deg=3.0)),
}
#: People unlike the posable body: Anny bodies with a shape no Anny body has (fat pads at the
#: belly, buttocks and flanks and random bumps and dents, :func:`~tailorme.register.synthetic.
#: beyond_field`; the truth carries it), the heaviest Anny bodies with pads and arms low, in
#: SPRING's (12,500) and SMPL's (6,890) vertex counts: what the held-back real scans are. Their
#: bar is issue 12's for those: residuals <= 3 mm mean outside E both ways; the vertex error
#: is reported (where a torso's landmarks sit under fat is what the surface does not show).
BEYOND = {
    "beyond40_spring_y": ("female", 24, dict(topology="decimated", n_vertices=12_500,
                                             beyond_mm=40.0)),
    "beyond60_smpl_z_mm": ("male", 25, dict(topology="decimated", beyond_mm=60.0, up="z",
                                            units="mm")),
    "beyond40_points_noise1": ("female", 26, dict(topology="points", noise_mm=1.0,
                                                  beyond_mm=40.0)),
    "beyond25_spring_z_cm": ("male", 27, dict(topology="decimated", n_vertices=12_500,
                                              beyond_mm=25.0, up="z", units="cm")),
    # the heaviest Anny bodies with fat pads on top, arms low (arms and thighs touch)
    "obese_arms12_spring_z": ("male", 28, dict(topology="decimated", n_vertices=12_500,
                                               phenotype={"weight": 1.0}, beyond_mm=30.0,
                                               arm_abduction_deg=12.0, up="z")),
    "obese_arms15_smpl_mm": ("female", 29, dict(topology="decimated", phenotype={"weight": 1.0},
                                                beyond_mm=40.0, arm_abduction_deg=15.0,
                                                units="mm")),
}
#: The speed case: a raw-scanner-sized mesh (about 300k vertices).
BIG = {"raw_300k": ("female", 30, dict(topology="subdivided", max_edge_m=0.0044,
                                       noise_mm=1.0, units="mm", up="z", floor=True,
                                       holes=("soles", "armpits")))}
#: Issue 12's bars: vertex error outside E (mm mean), residual (mm mean), 300k seconds.
BAR_ERROR_MM, BAR_RESIDUAL_MM, BAR_SECONDS = 5.0, 2.0, 30.0
#: ... and for the people unlike the posable body (:data:`BEYOND`): residuals (mm mean).
BAR_BEYOND_RESIDUAL_MM = 3.0


def _stats(d_m) -> dict:
    d = np.asarray(d_m) * 1000.0
    return {"mean_mm": round(float(d.mean()), 3), "p95_mm": round(float(np.percentile(d, 95)), 3)}


def run_case(template, name, sex, seed, opts) -> dict:
    from tailorme.mesh.closest import NearestFaces
    from tailorme.register.registration import register_scan
    from tailorme.register.synthetic import synthetic_scan

    t = time.perf_counter()
    scan = synthetic_scan(template, sex, seed, **opts)
    make_s = time.perf_counter() - t
    a = cpu_snapshot()
    reg = register_scan((scan.vertices, scan.faces), template, sex, name=name, seed=0)
    b = cpu_snapshot()
    out = ~template.excluded_mask
    k = {"m": 1.0, "cm": 100.0, "mm": 1000.0}[scan.info["units"]]
    err = np.linalg.norm(reg.standing - scan.truth, axis=1)
    # the same with the mean offset removed: a translation of the whole skin, which the
    # fitter estimates itself (FitConfig.translate); it comes from where the fitted body
    # stands against Anny's root, so shape errors (a trunk or leg length) are part of it
    offset = (reg.standing - scan.truth)[out].mean(0)
    err_placed = np.linalg.norm(reg.standing - offset - scan.truth, axis=1)
    err_posed = np.linalg.norm(reg.in_scan - scan.truth_posed, axis=1) / k
    # residuals against the noise-free surface (the posed truth in template topology), both
    # ways, outside E, in the scan's pose (metres)
    faces = template.skin_faces
    posed, truth = reg.in_scan / k, scan.truth_posed / k
    d_fwd = NearestFaces(truth, faces).closest(posed[out])[3]
    d_bwd = NearestFaces(posed, faces).closest(truth[out])[3]
    rep = reg.report
    up_ok = np.allclose(rep["up_vector"], scan.info["scan_up"], atol=0.05)
    res = rep["residuals"]
    row = {
        "case": name, "sex": sex, "seed": seed, "options": {k2: (list(v) if isinstance(v, tuple)
                                                                else v) for k2, v in opts.items()},
        "input_points": int(len(scan.vertices)), "input_faces": int(len(scan.faces)),
        "truth_pose_deg": {k2: round(v, 1) for k2, v in scan.info["pose_deg"].items()},
        "error_outside_e": _stats(err[out]), "error_all": _stats(err),
        "error_placed_outside_e": _stats(err_placed[out]),
        "placement_offset_mm": (1000 * offset).round(2).tolist(),
        "error_posed_outside_e": _stats(err_posed[out]),
        "residual_template_to_scan_outside_e": res["template_to_scan_outside_e"],
        "residual_scan_to_template_outside_e": res["scan_to_template_outside_e"],
        "residual_template_to_scan_all": res["template_to_scan_all"],
        "residual_scan_to_template_all": res["scan_to_template_all"],
        "clean_template_to_surface_outside_e": _stats(d_fwd),
        "clean_surface_to_template_outside_e": _stats(d_bwd),
        "units": rep["units"], "units_ok": rep["units"] == scan.info["units"],
        "up_axis": rep["up_axis"], "up_ok": bool(up_ok), "facing_axis": rep["facing_axis"],
        "pose_difference_deg": rep["pose_difference_deg"],
        "excluded_region": {k2: v["source"] for k2, v in rep["excluded_region"].items()},
        "seconds": rep["seconds"], "cpu_seconds": round(b[1] - a[1], 2),
        "foreign_cores": round(foreign_cores(a, b), 2), "synthesis_seconds": round(make_s, 2),
    }
    if name in BEYOND:  # residuals against the scan itself, as on a real scan
        row["passed"] = bool(
            row["residual_template_to_scan_outside_e"]["mean_mm"] <= BAR_BEYOND_RESIDUAL_MM
            and row["residual_scan_to_template_outside_e"]["mean_mm"] <= BAR_BEYOND_RESIDUAL_MM
            and row["units_ok"] and row["up_ok"])
    else:
        row["passed"] = bool(row["error_outside_e"]["mean_mm"] <= BAR_ERROR_MM
                             and row["clean_template_to_surface_outside_e"]["mean_mm"]
                             <= BAR_RESIDUAL_MM
                             and row["clean_surface_to_template_outside_e"]["mean_mm"]
                             <= BAR_RESIDUAL_MM and row["units_ok"] and row["up_ok"])
    return row


def unpose_experiment(template, sex: str, seeds, log=print) -> dict:
    """The model's fit error on posed skins already in template topology (issue 11 item 3),
    with and without :func:`tailorme.register.unpose.unpose_skin` first: each synthetic body
    (arms abducted 10-55 degrees, elbows bent) in its own pose is fitted as it is, and
    unposed, fitted, and put back into its pose; errors (Eq. 10, mm outside E) against the
    posed skin, and (unposed) the standing skin's distance to the true standing body."""
    import time as _t

    from tailorme.core.align import align_skin
    from tailorme.register.synthetic import synthetic_scan
    from tailorme.register.unpose import unpose_skin
    from tailorme.shape.fit import FitConfig, Fitter
    from tailorme.shape.model import TailorMe
    from tailorme.shape.pipeline import fit_errors_mm

    model = TailorMe.load(sex, template)
    fitter = Fitter(model, FitConfig(method="fast"))
    out = ~template.excluded_mask
    rows = []
    for seed in seeds:
        s = synthetic_scan(template, sex, seed, topology="anny", up="y", units="m",
                           yaw_deg=0.0)
        posed, _ = align_skin(s.truth_posed, template)
        truth, _ = align_skin(s.truth, template)
        direct = fitter(posed)
        e_direct = fit_errors_mm(direct.layers[0].skin, direct.target[0], template)
        t0 = _t.process_time()
        u = unpose_skin(posed, template, sex)
        cpu = _t.process_time() - t0
        res = fitter(u.skin)
        shift = res.target[0] - u.skin            # the fitter's translation of the scan
        back = u.to_posed(res.layers[0].skin - shift)
        e_back = fit_errors_mm(back, posed, template)
        e_stand = fit_errors_mm(res.layers[0].skin, res.target[0], template)
        row = {"seed": seed, "pose_deg": {k: round(v, 1) for k, v in s.info["pose_deg"].items()
                                          if "arm" in k or "elbow" in k},
               "fit_error_posed_direct": _r(e_direct), "fit_error_unposed_standing": _r(e_stand),
               "fit_error_unposed_put_back": _r(e_back),
               "unposed_vs_true_standing_mm": round(1000 * float(np.linalg.norm(
                   u.skin - truth, axis=1)[out].mean()), 2),
               "posed_vs_true_standing_mm": round(1000 * float(np.linalg.norm(
                   posed - truth, axis=1)[out].mean()), 2),
               "pose_difference_deg": u.report["pose_difference_deg"],
               "unpose_cpu_seconds": round(cpu, 2)}
        rows.append(row)
        log(f"seed {seed}: fit error outside E {e_direct['outside_e']:.2f} mm as posed, "
            f"{e_back['outside_e']:.2f} mm unposed and put back ({e_stand['outside_e']:.2f} "
            f"standing; arms {e_direct['arms']:.2f} -> {e_back['arms']:.2f}); unpose "
            f"{cpu:.1f} s cpu")
    keys = ("outside_e", "arms", "torso", "legs")
    mean = {f"{name}_{k}": round(float(np.mean([r[name][k] for r in rows])), 3)
            for name in ("fit_error_posed_direct", "fit_error_unposed_put_back",
                         "fit_error_unposed_standing") for k in keys}
    return {"sex": sex, "rows": rows, "mean": mean}


def _r(d: dict) -> dict:
    return {k: round(v, 3) for k, v in d.items()}


def _table(rows: list[dict]) -> str:
    head = (f"{'case':28s} {'pts':>7s} {'err':>5s} {'p95':>5s} {'t>s':>5s} {'s>t':>5s} "
            f"{'c t>s':>5s} {'c s>t':>5s} {'units':>5s} {'up':>4s} {'total s':>7s} "
            f"{'fit s':>6s} {'nricp':>6s} {'cpu s':>6s} {'busy':>4s} ok")
    lines = [head, "-" * len(head)]
    for r in rows:
        s = r["seconds"]
        lines.append(
            f"{r['case']:28s} {r['input_points']:7d} {r['error_outside_e']['mean_mm']:5.2f} "
            f"{r['error_outside_e']['p95_mm']:5.2f} "
            f"{r['residual_template_to_scan_outside_e']['mean_mm']:5.2f} "
            f"{r['residual_scan_to_template_outside_e']['mean_mm']:5.2f} "
            f"{r['clean_template_to_surface_outside_e']['mean_mm']:5.2f} "
            f"{r['clean_surface_to_template_outside_e']['mean_mm']:5.2f} {r['units']:>5s} "
            f"{r['up_axis']:>4s} {s['total']:7.1f} {s['body_fit']:6.1f} {s['nricp']:6.1f} "
            f"{r['cpu_seconds']:6.1f} {r['foreign_cores']:4.1f} {'yes' if r['passed'] else 'NO'}")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", type=Path, help="write the results here (after every case)")
    ap.add_argument("--cases", help="comma-separated case names (default: all but the big one)")
    ap.add_argument("--no-beyond", action="store_true",
                    help="leave out the people unlike the posable body (BEYOND)")
    ap.add_argument("--big", action="store_true", help="also the 300k-vertex speed case")
    ap.add_argument("--resume", action="store_true", help="keep the cases already in --json")
    ap.add_argument("--threads", type=int, default=2, help="torch / numba threads (default 2)")
    ap.add_argument("--note", help="a line on the machine's state kept in --json (notes)")
    ap.add_argument("--unpose", type=int, default=0, metavar="N",
                    help="only the unposing experiment on N posed skins (kept in --json)")
    args = ap.parse_args(argv)
    import torch

    from tailorme.core.io import write_text_atomic
    from tailorme.core.template import load_template

    torch.set_num_threads(args.threads)
    os.environ.setdefault("NUMBA_NUM_THREADS", str(args.threads))
    cases = {**CASES, **BEYOND, **BIG}
    names = (args.cases.split(",") if args.cases else
             list(CASES) + ([] if args.no_beyond else list(BEYOND))
             + (list(BIG) if args.big else []))
    unknown = [n for n in names if n not in cases]
    if unknown:
        ap.error(f"unknown cases {unknown} (known: {', '.join(cases)})")
    old = {}
    if args.resume and args.json and args.json.exists():
        old = {r["case"]: r for r in json.loads(args.json.read_text())["cases"]}
    template = load_template()
    if args.unpose:
        res = unpose_experiment(template, "female", range(201, 201 + args.unpose))
        print(json.dumps(res["mean"], indent=1))
        if args.json:
            doc = json.loads(args.json.read_text()) if args.json.exists() else {}
            doc["unpose"] = res
            write_text_atomic(args.json, json.dumps(doc, indent=1))
        return 0
    rows = []
    for n in names:
        if n in old:
            rows.append(old[n])
            continue
        sex, seed, opts = cases[n]
        try:
            rows.append(run_case(template, n, sex, seed, opts))
        except Exception as exc:  # a failed case is a result too
            rows.append({"case": n, "failed": f"{type(exc).__name__}: {exc}", "passed": False})
            print(f"{n}: FAILED {rows[-1]['failed']}", flush=True)
        else:
            print(_table(rows[-1:]).splitlines()[-1], flush=True)
        if args.json:
            doc = _summary(rows, args)
            if args.json.exists():
                doc.update({k: v for k, v in json.loads(args.json.read_text()).items()
                            if k == "unpose"})
            write_text_atomic(args.json, json.dumps(doc, indent=1))
    good = [r for r in rows if "failed" not in r]
    print()
    print("err: vertex error vs truth outside E (mean, p95 mm); t>s, s>t: residuals template -> "
          "scan and scan -> template outside E (mean mm); c: the same against the noise-free "
          "surface; busy: cores other processes kept busy")
    print(_table(good))
    for r in rows:
        if "failed" in r:
            print(f"{r['case']}: FAILED {r['failed']}")
    s = _summary(rows, args)
    print(json.dumps(s["summary"], indent=1))
    return 0 if rows and all(r["passed"] for r in rows) else 1


def _summary(rows, args) -> dict:
    """The summary of the synthetic cases (:data:`CASES`, :data:`BIG`) and apart from it, of
    the people unlike the posable body (:data:`BEYOND`, under ``"beyond"``)."""
    beyond = [r for r in rows if r["case"] in BEYOND]
    rows = [r for r in rows if r["case"] not in BEYOND]
    good = [r for r in rows if "failed" not in r]
    steps = sorted({k for r in good for k in r["seconds"]})
    big = [r for r in good if r["case"] in BIG]
    summ = {
        "cases": len(rows), "passed": sum(r["passed"] for r in rows),
        "all_passed": bool(rows) and all(r["passed"] for r in rows),
        "error_outside_e_mean_mm": {"mean": _m([r["error_outside_e"]["mean_mm"] for r in good]),
                                    "worst": _x([r["error_outside_e"]["mean_mm"] for r in good])},
        "error_placed_outside_e_mean_mm": {
            "mean": _m([r["error_placed_outside_e"]["mean_mm"] for r in good]),
            "worst": _x([r["error_placed_outside_e"]["mean_mm"] for r in good]),
            "within_bar": sum(r["error_placed_outside_e"]["mean_mm"] <= BAR_ERROR_MM
                              for r in good)},
        # the same in the scan's own pose and frame (no unposing, no frame convention)
        "error_posed_outside_e_mean_mm": {
            "mean": _m([r["error_posed_outside_e"]["mean_mm"] for r in good]),
            "worst": _x([r["error_posed_outside_e"]["mean_mm"] for r in good])},
        "residual_template_to_scan_outside_e_mean_mm": _m(
            [r["residual_template_to_scan_outside_e"]["mean_mm"] for r in good]),
        "residual_scan_to_template_outside_e_mean_mm": _m(
            [r["residual_scan_to_template_outside_e"]["mean_mm"] for r in good]),
        "seconds_per_step_mean": {k: _m([r["seconds"].get(k, 0.0) for r in good])
                                  for k in steps},
        "bars": {"error_mm": BAR_ERROR_MM, "residual_mm": BAR_RESIDUAL_MM,
                 "big_seconds": BAR_SECONDS},
        "threads": args.threads, "loadavg_1min": os.getloadavg()[0],
    }
    if big:
        summ["big"] = {"case": big[0]["case"], "points": big[0]["input_points"],
                       "seconds": big[0]["seconds"], "cpu_seconds": big[0]["cpu_seconds"],
                       "foreign_cores": big[0]["foreign_cores"]}
    if beyond:
        ok = [r for r in beyond if "failed" not in r]
        summ["beyond"] = {
            "cases": len(beyond), "passed": sum(r["passed"] for r in beyond),
            "bar_residual_mm": BAR_BEYOND_RESIDUAL_MM,
            **{f"residual_{k}_outside_e_mean_mm": {
                "mean": _m([r[f"residual_{k}_outside_e"]["mean_mm"] for r in ok]),
                "worst": _x([r[f"residual_{k}_outside_e"]["mean_mm"] for r in ok])}
               for k in ("template_to_scan", "scan_to_template")},
            **{f"{k}_outside_e_mean_mm": {"mean": _m([r[f"{k}_outside_e"]["mean_mm"] for r in ok]),
                                          "worst": _x([r[f"{k}_outside_e"]["mean_mm"] for r in ok])}
               for k in ("error", "error_placed", "error_posed")},
            "seconds_total_mean": _m([r["seconds"]["total"] for r in ok])}
    return {"summary": summ, "cases": rows + beyond,
            **({"notes": args.note} if args.note else {})}


def _m(x):
    return round(float(np.mean(x)), 3) if len(x) else None


def _x(x):
    return round(float(np.max(x)), 3) if len(x) else None


if __name__ == "__main__":
    sys.exit(main())
