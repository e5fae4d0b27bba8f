"""``tailorme fit`` on raw files of people unlike the posable body, as a user runs it (issue 12).

The six :data:`register.BEYOND` scans (fat pads and bumps no Anny body has, the heaviest
bodies with the arms down, SPRING's 12,500 and SMPL's 6,890 vertex counts and a point cloud,
z or y up, m / cm / mm: harder than the held-back real scans are expected to be) and four of
:data:`register.CASES` (Anny bodies the population never drew, in their own poses, SMPL's
vertex count or a noisy cloud: people the model can represent) are written as PLY files in
their own frame and units, one folder per sex, and each folder goes through one real
``tailorme fit FOLDER -o OUT --sex S`` process (registration with its pose step, fit,
post-processing, export). Reported per file, from the command's own JSON: its exit status's
verdict (the quality gate: skin error outside E <= 10 mm, no crossing), the fit's skin error
outside E against the registered scan, the registration's residuals both ways (issue 12's
bar for real scans: <= 3 mm mean outside E), the crossing triangle pairs and wrap vertices
outside the skin after post-processing, the pose difference removed and the wall seconds.
(The registration's vertex error against the truth is ``register.py``'s: on these bodies its
vertices slide along the surface, 3-41 mm, which the fit error against the registered scan
includes.)

Run:  .venv/bin/python bench/raw_fit.py --work /tmp/rawfit --json bench/results/raw_fit.json
      [--sex female male] [--cases a,b] [--model SEX=CKPT]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from register import BAR_BEYOND_RESIDUAL_MM, BEYOND, CASES  # noqa: E402  (one set of cases)

#: The representable people run beside BEYOND (two per sex).
PLAIN = ("smpl_count_z_m", "points_noise1_cm", "smpl_count_y_cm", "smpl_count_noise2_mm")


def write_scans(template, sex: str, folder: Path, cases: dict) -> list[str]:
    """Write ``sex``'s ``cases`` as ``folder/<case>.ply``; returns their names."""
    import trimesh

    from tailorme.register.synthetic import synthetic_scan

    folder.mkdir(parents=True, exist_ok=True)
    names = []
    for name, (s, seed, opts) in cases.items():
        if s != sex:
            continue
        scan = synthetic_scan(template, sex, seed, **opts)
        mesh = (trimesh.Trimesh(scan.vertices, scan.faces, process=False) if len(scan.faces)
                else trimesh.PointCloud(scan.vertices))
        mesh.export(folder / f"{name}.ply")
        names.append(name)
    return names


def row(name: str, doc: dict) -> dict:
    """One file's figures from its ``fit.json``."""
    reg = doc["input"]["registration"]
    res = reg["residuals"]
    t2s = res["template_to_scan_outside_e"]["mean_mm"]
    s2t = res["scan_to_template_outside_e"]["mean_mm"]
    out = {"case": name, "beyond": name in BEYOND, "fit_error_outside_e_mm": round(doc["fit_error_mm"]["outside_e"], 2),
           "residual_template_to_scan_mm": t2s, "residual_scan_to_template_mm": s2t,
           "intersections": doc["intersections"],
           "wrap_vertices_outside_skin": doc["wrap_vertices_outside_skin"],
           "quality_passed": doc["quality"]["passed"], "problems": doc["quality"]["problems"],
           "pose_difference_deg": reg.get("pose_difference_deg"),
           "wall_seconds": round(doc.get("wall_seconds", float("nan")), 1)}
    out["passed"] = bool(out["quality_passed"] and out["intersections"] == 0
                         and max(t2s, s2t) <= BAR_BEYOND_RESIDUAL_MM)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, required=True, help="folder for the scans and fits")
    ap.add_argument("--json", type=Path)
    ap.add_argument("--sex", nargs="+", default=["female", "male"], choices=["female", "male"])
    ap.add_argument("--cases", help="comma-separated case names (default: BEYOND + PLAIN)")
    ap.add_argument("--model", action="append", default=[], metavar="SEX=CKPT",
                    help="a checkpoint instead of the shipped model of SEX")
    args = ap.parse_args(argv)
    models = {}
    for m in args.model:
        sex, _, path = m.partition("=")
        if sex not in ("female", "male") or not path:
            ap.error(f"--model {m!r}: use SEX=CKPT with SEX female or male")
        models[sex] = path
    known = {**CASES, **BEYOND}
    names = args.cases.split(",") if args.cases else [*BEYOND, *PLAIN]
    unknown = [n for n in names if n not in known]
    if unknown:
        ap.error(f"--cases: unknown {', '.join(unknown)}")
    cases = {n: known[n] for n in names}
    from tailorme.core.io import write_text_atomic
    from tailorme.core.portable import portable
    from tailorme.core.template import load_template

    template = load_template()
    exe = Path(sys.executable).with_name("tailorme")
    rows, runs = [], {}
    for sex in args.sex:
        names = write_scans(template, sex, args.work / f"scans-{sex}", cases)
        if not names:
            continue
        out = args.work / f"fit-{sex}"
        cmd = [str(exe), "fit", str(args.work / f"scans-{sex}"), "-o", str(out), "--sex", sex]
        cmd += ["--model", models[sex]] if sex in models else []
        t = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=1800)
        runs[sex] = {"command": ["tailorme", *cmd[1:]], "exit_code": proc.returncode,
                     "wall_seconds": round(time.perf_counter() - t, 1),
                     "stdout": proc.stdout.strip().splitlines()}
        print("\n".join(runs[sex]["stdout"]), flush=True)
        for name in names:
            doc = json.loads((out / name / "fit.json").read_text())
            rows.append({"sex": sex, **row(name, doc)})
    head = ("case", "beyond", "fit mm", "t>s mm", "s>t mm", "cross", "outside", "s", "ok")
    print(" | ".join(head))
    for r in rows:
        print(" | ".join(str(v) for v in (
            r["case"], r["beyond"], r["fit_error_outside_e_mm"], r["residual_template_to_scan_mm"],
            r["residual_scan_to_template_mm"], r["intersections"],
            r["wrap_vertices_outside_skin"], r["wall_seconds"], r["passed"])))
    doc = {"runs": runs, "cases": rows, "passed": sum(r["passed"] for r in rows),
           "n": len(rows), "models": models or "shipped"}
    if args.json:
        write_text_atomic(args.json, json.dumps(portable(doc), indent=1))  # no machine paths
    return 0 if rows and all(r["passed"] for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
