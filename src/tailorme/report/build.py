"""``tailorme report``: run the experiments per sex, draw, write (the front door of the stage).

    build_report("report/", {"female": {"tailorme": "female"}}, quick=True)
"""

from __future__ import annotations

import platform
import time
from dataclasses import asdict
from pathlib import Path

from ..core.portable import sanitise
from ..learn.checkpoint import git_commit
from .experiments import EDITS, QUICK, ReportConfig, run_sex
from .figures import decoupling_plot, edit_examples, map_grid
from .page import FORMAT, write_report

#: Subjects of the population ``--quick`` draws per sex (recipe open-v1) and its seed: not the
#: shipped models' seed 0, whose subjects they trained on.
QUICK_SUBJECTS, QUICK_SEED = 20, 1


def versions() -> dict:
    """Versions of what made the numbers (no paths)."""
    from importlib.metadata import PackageNotFoundError, version

    out = {"python": platform.python_version()}
    for pkg in ("tailorme", "torch", "numpy", "scipy", "anny"):
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:
            out[pkg] = None
    out["commit"] = git_commit()
    return out


def default_population(sex: str, template, quick: bool, model):
    """``--quick``: :data:`QUICK_SUBJECTS` open-v1 bodies (:data:`QUICK_SEED`); otherwise the train and test
    splits of the population the model was trained on, rebuilt from its recipe (cached)."""
    from ..learn.evaluate import training_population
    from ..population.anny import PopulationConfig, recipe_population
    from ..shape.model import TailorMe

    if quick:
        cfg = PopulationConfig(sex=sex, n=QUICK_SUBJECTS, seed=QUICK_SEED)
        return recipe_population(template, cfg.recipe(template), ("train", "test"))
    m = model if isinstance(model, TailorMe) else TailorMe.load(model, template)
    return training_population(m.checkpoint, template, ("train", "test"))


def build_report(out, models: dict, populations: dict | None = None, quick: bool = False,
                 config: ReportConfig | None = None, command=None, template=None,
                 progress=None) -> dict:
    """Write the report into ``out``. ``models``: sex -> {row name: shipped model name,
    checkpoint path or TailorMe}; ``populations``: sex -> Population (default:
    :func:`default_population`). Returns the written paths."""
    from ..core.template import load_template

    say = progress or (lambda s: None)
    template = template or load_template()
    cfg = config or (QUICK if quick else ReportConfig())
    out = Path(out)
    img_dir = out / "images"
    doc = {"format": FORMAT, "title": "TailorMe: the paper's experiments with baselines",
           "quick": bool(quick), "config": asdict(cfg), "versions": versions(),
           "commands": [], "sexes": {}}
    images = {}
    for sex, named in models.items():
        t0 = time.perf_counter()
        pop = (populations or {}).get(sex)
        if pop is None:
            say(f"{sex}: population")
            pop = default_population(sex, template, quick, next(iter(named.values())))
        res = run_sex(named, pop, template, cfg, say)
        maps = res.pop("maps")
        say(f"{sex}: figures")
        first = next(iter(named))
        examples = {("fitted" if k == "fitted" else f"{k} {1000 * dict(EDITS)[k]:+.0f} mm"): v
                    for k, v in maps[first].pop("examples").items()}
        for m in maps.values():
            m.pop("examples", None)
        imgs = {
            "Skin error per vertex of the fit from the skin alone, mean over the fit subjects "
            "(the paper's Fig. 7)":
                map_grid(img_dir / f"{sex}-error.png", template,
                         {n: m["error"] for n, m in maps.items()}, "error [mm]"),
            "Skin error per vertex of the autoencoder (true layers encoded), mean over the test "
            "subjects":
                map_grid(img_dir / f"{sex}-ae-error.png", template,
                         {n: m["ae_error"] for n, m in maps.items()}, "error [mm]",
                         views=("front",)),
            "Skin motion of the arms -38 mm edit, first test subject (Fig. 10 style)":
                map_grid(img_dir / f"{sex}-arm-edit.png", template, {
                    **{n: m["arm_edit"] for n, m in maps.items()},
                    **{f"{n} (global)": m["arm_edit_global"] for n, m in maps.items()
                       if "arm_edit_global" in m}}, "motion [mm]", views=("front",),
                         cmap="magma"),
            f"Edits of the first test subject by the {first} row: waist -50 mm, arms -38 mm "
            "(delta manipulation; skin over the skeleton wrap, Fig. 9 style)":
                edit_examples(img_dir / f"{sex}-edits.png", template, examples),
            "Decoupling: latent swap and per-latent response":
                decoupling_plot(img_dir / f"{sex}-decoupling.png", res["rows"], sex),
        }
        images[sex] = imgs
        res["images"] = {k: Path(v).relative_to(out).as_posix() for k, v in imgs.items()}
        res["seconds"] = time.perf_counter() - t0
        doc["sexes"][sex] = res
        for name, row in res["rows"].items():
            cmd = row.pop("trained_by", None)
            if cmd:
                row["trained_by"] = sanitise(cmd)
                ck = row["checkpoint"]
                doc["commands"] += [f"# {sex} {name} ({ck['file']}, sha256 "
                                    f"{str(ck['sha256'])[:12]}) was trained by",
                                    row["trained_by"]]
    if command:
        doc["commands"].insert(0, "# this report")
        doc["commands"].insert(1, sanitise(command))
    n_rows = sum(len(s["rows"]) for s in doc["sexes"].values())
    doc["summary"] = (f"{'Quick version (CI): a small population and few samples. ' if quick else ''}"
                      f"{n_rows} rows over {', '.join(doc['sexes'])}; every number computed "
                      f"by tailorme.report.experiments on the population named under each "
                      f"sex, the published figures in their own column.")
    return write_report(out, doc, images)
