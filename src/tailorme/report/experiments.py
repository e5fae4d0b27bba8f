"""The paper's experiments (section 6.2-6.4) for the network and its baselines, by one metric
code on one population split (issue 13).

Every model gets one row (:func:`network_row`, :func:`surface_pca_row`, :func:`factor_row`)
with the same keys where the metric applies (None where it does not: a surface PCA has no
skeleton / soft-tissue parts to swap):

* ``ae_wrap_mae_mm``, ``ae_skin_mae_mm``, ``ae_mae_mm``: the test subjects autoencoded
  (network: encoded with their true wraps and measurements; PCA: the skin projected; factor
  model: both layers encoded), Eq. 6, mm; ``ae_max_skin_vertex_error_mm``: the largest
  per-vertex Euclidean skin error averaged over the subjects;
* ``fit_skin_mae_mm``, ``fit_wrap_mae_mm``, ``fit_max_skin_vertex_error_mm``: the skeleton
  inferred from the skin alone, on the same ``n_fit`` test subjects for every model
  (network: :class:`~tailorme.shape.fit.Fitter`'s fast fit, the paper's decoder
  back-propagation; linear models: their least-squares code); the per-vertex error of these
  fits is the paper's Fig. 7 (its largest value 13.9 mm female, 11.5 mm male);
* ``swap_wrap_mae_mm``, ``swap_skin_mae_mm`` with ``recon_*`` of the same Cartesian-product
  samples (:func:`tailorme.learn.evaluate.latent_swap`); ``tissue_ratio_median`` /
  ``_worst``: wrap / skin displacement per soft-tissue latent moved alone;
* ``edit_error_mm``: per edit of :data:`EDITS` (delta manipulation of the subject's own skin,
  region weights on), |achieved - requested| with the achieved change measured by
  :func:`measured_change` for every model alike (``edit_direction`` says how the model
  moves: along its injected entries, the population regression of its code, or a linear
  map); ``arm_edit_motion_mm``: mean skin motion of the legs and arms in the arms -38 mm
  edit (paper Fig. 10; the network also without its region weights,
  ``arm_edit_motion_global_mm``);
* ``n_parameters``, ``decode_ms`` (both layers of one body, median);
* networks: ``n_test_seen_in_training``, the test subjects the checkpoint's own record says
  it trained or validated on (0 for a fair row).

Arrays: skins (n, 23752, 3), wraps (n, 13391, 3), samples (n, 37143, 3), metres.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace

import numpy as np
import torch

from ..core.measure import MEASUREMENTS
from ..core.template import N_WRAP
from ..learn.baselines import (LinearFactorModel, SurfacePCA, evaluate_factor_model,
                               evaluate_surface_pca, mae_mm, max_vertex_error_mm,
                               region_motion_mm)

#: The edits measured on every model: (measurement, change in metres). The paper's Fig. 9
#: (waist 5 cm smaller) and Fig. 10 (arms 38 mm shorter).
EDITS = (("waist", -0.05), ("arm_length", -0.038))
ARM_EDIT = ("arm_length", -0.038)

#: The paper's published figures (section 6.2 and 6.4), by the keys of the rows.
PAPER = {
    "female": {"ae_mae_mm": 5.2, "fit_skin_mae_mm": 2.8, "fit_wrap_mae_mm": 6.3,
               "fit_max_skin_vertex_error_mm": 13.9, "n_parameters": 2.1e6},
    "male": {"ae_mae_mm": 5.4, "fit_skin_mae_mm": 2.9, "fit_wrap_mae_mm": 6.9,
             "fit_max_skin_vertex_error_mm": 11.5, "n_parameters": 2.1e6},
}


@dataclass(frozen=True)
class ReportConfig:
    """How much of each experiment to run."""

    n_fits: int | None = None  # test skins fitted from the skin alone (None: all)
    n_edits: int = 5          # test subjects edited per edit
    n_quads: int = 16         # test quadruplets of the latent swap
    pca_k: tuple[int, ...] = (8, 24, 96)
    factor_pairs: int = 240   # cross pairs (beside the subjects) the factor model is fitted on
    latent_pairs: int = 256   # product samples for the latent Gaussian of an unshipped model
    tissue_latents: int | None = None   # soft-tissue latents probed one by one (None: all)
    timing_repeats: int = 20
    seed: int = 0


#: ``tailorme report --quick``: a small version for CI.
QUICK = ReportConfig(n_fits=3, n_edits=2, n_quads=2, pca_k=(4, 8), factor_pairs=24,
                     latent_pairs=32, tissue_latents=6, timing_repeats=3)


@dataclass(frozen=True, eq=False)
class Split:
    """One sex's population arrays: train and test subjects (x (n, 37143, 3), m (n, 7)),
    the test split's Cartesian-product quadruplets (xs (4Q, 37143, 3), ms (4Q, 7)) and the
    population's record (recipe, hashes)."""

    sex: str
    template: object
    x_train: np.ndarray
    m_train: np.ndarray
    x_test: np.ndarray
    m_test: np.ndarray
    test_ids: tuple
    xs: np.ndarray
    ms: np.ndarray
    record: dict
    population: object

    @classmethod
    def from_population(cls, population, template, n_quads: int, seed: int = 0) -> "Split":
        from ..errors import InvalidInputError
        from ..learn.data import (SampleGenerator, epoch_quadruplets, population_hash,
                                  quadruplet_pairs, subject_arrays)

        tr, te = population.split("train"), population.split("test")
        if len(tr) < 3 or len(te) < 2:
            raise InvalidInputError(f"the report needs >= 3 train and >= 2 test subjects, the "
                                    f"population has {len(tr)} and {len(te)}")
        xtr, mtr = subject_arrays(tr, template)
        xte, mte = subject_arrays(te, template)
        gen = SampleGenerator(xte, mte, template, population_hash(te, template))
        xs, ms = gen.generate(*quadruplet_pairs(epoch_quadruplets(len(te), n_quads, seed, 0)))
        record = {"recipe": population.meta.get("recipe"), "n_train": len(tr),
                  "n_test": len(te), "hash_train": population_hash(tr, template),
                  "hash_test": population_hash(te, template)}
        return cls(population.sex, template, xtr, mtr, xte, mte, tuple(s.id for s in te), xs,
                   ms.astype(np.float64), record, population)

    @property
    def skins(self) -> np.ndarray:
        return self.x_test[:, N_WRAP:]

    @property
    def wraps(self) -> np.ndarray:
        return self.x_test[:, :N_WRAP]


def regions(template) -> dict:
    """Skin vertex indices of the legs and arms (Fig. 10's comparison)."""
    from ..shape.edit import body_regions, leg_skin_vertices

    return {"legs": leg_skin_vertices(template), "arms": body_regions(template)["arms"]}


def measured_change(before: tuple, after: tuple, name: str, template) -> np.ndarray:
    """(n,) change of measurement ``name`` (m) from ``before`` to ``after`` = (wraps (n, 13391,
    3), skins (n, 23752, 3)), measured as the editor measures its outputs
    (:func:`tailorme.shape.edit.measure_output`: girths after the post-processing's
    smoothing): one measurement code for every model."""
    from ..shape.edit import measure_output

    return (np.asarray(measure_output(*after, template)[name])
            - np.asarray(measure_output(*before, template)[name]))


def n_fit(cfg: ReportConfig, split: "Split") -> int:
    """Test subjects every model's fit-from-skin columns use."""
    return len(split.skins) if cfg.n_fits is None else min(cfg.n_fits, len(split.skins))


def same_recipe(checkpoint, split: "Split") -> bool:
    """Whether ``split`` was generated by the recipe ``checkpoint`` was trained on (sex, seed,
    sampling and size: the same ids are the same bodies, up to the correspondence)."""
    rec = (checkpoint.provenance.get("population", {}) or {}).get("recipe") or {}
    mine = split.record.get("recipe") or {}
    return bool(mine) and all(mine.get(k) == rec.get(k) for k in ("sex", "seed", "sampling", "n"))


def seen_in_training(checkpoint, split: "Split") -> int:
    """Test subjects of ``split`` that ``checkpoint`` trained or validated on, by its own
    record (``provenance.population``): the same id under the same recipe (sex, seed,
    sampling), or the same seven measurements within 1 mm under any recipe."""
    rec = checkpoint.provenance.get("population", {}) or {}
    meas = rec.get("measurements", {})
    known = {sid: np.asarray(v) for name in ("train", "val") for sid, v in
             meas.get(name, {}).items()}
    if not known:
        return 0
    same = same_recipe(checkpoint, split)
    rows = np.stack(list(known.values()))
    n = 0
    for sid, m in zip(split.test_ids, split.m_test):
        if (same and sid in known) or np.abs(rows - m).max(1).min() < 1e-3:
            n += 1
    return n


def _timed_ms(fn, repeats: int) -> float:
    fn()   # warm
    ts = []
    for _ in range(max(repeats, 1)):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return 1000.0 * float(np.median(ts))


def _edit_summary(before, after_by_edit, template, arm_change) -> dict:
    """Edit accuracy (|achieved - requested| mean, mm) and the arm edit's motion per region."""
    out = {}
    for name, delta in EDITS:
        got = measured_change(before, after_by_edit[name], name, template)
        out[name] = float(1000.0 * np.mean(np.abs(got - delta)))
    return {"edit_error_mm": out, "arm_edit_motion_mm": arm_change}


# --------------------------------------------------------------------------------------------
# the network


def as_model(model, population, template, cfg: ReportConfig):
    """A :class:`~tailorme.shape.model.TailorMe` from a shipped model or a training
    checkpoint (path); a checkpoint without a latent Gaussian gets the one of its training
    subjects and ``cfg.latent_pairs`` product samples (:func:`~tailorme.shape.model.
    latent_statistics`), in memory."""
    from ..shape.model import TailorMe, latent_statistics

    m = model if isinstance(model, TailorMe) else TailorMe.load(model, template)
    if "latent.mean" not in m.checkpoint.tensors:
        mean, cov, _ = latent_statistics(m.net, population, template, cfg.latent_pairs,
                                         cfg.seed)
        tensors = dict(m.checkpoint.tensors)
        tensors["latent.mean"] = torch.from_numpy(mean)
        tensors["latent.cov"] = torch.from_numpy(cov)
        m = TailorMe(template, replace(m.checkpoint, tensors=tensors))
    return m


def _disp_mm(change: np.ndarray) -> np.ndarray:
    return 1000.0 * np.linalg.norm(change, axis=-1)


def network_row(model, split: Split, cfg: ReportConfig) -> tuple[dict, dict]:
    """The row of a :class:`~tailorme.shape.model.TailorMe` model and its maps ((23752,) mm:
    ``error`` the per-vertex mean skin error of the fits (Fig. 7), ``ae_error`` of the
    autoencoder, ``arm_edit`` / ``arm_edit_global``
    the first test subject's skin motion in the arm edit; ``examples``: that subject's
    (wrap, skin) as encoded and after each edit of :data:`EDITS`)."""
    from ..learn.evaluate import (latent_swap, reconstruction_errors, tissue_latent_response,
                                  training_match)
    from ..shape.edit import EditConfig, EditRequest, Editor
    from ..shape.fit import Fitter

    t = split.template
    x = torch.from_numpy(split.x_test.astype(np.float32))
    m = torch.from_numpy(split.m_test.astype(np.float32))
    err = reconstruction_errors(model.net, x, m)
    vert = err["vertex"].mean(0)
    row = {"ae_wrap_mae_mm": float(err["wrap"].mean()), "ae_skin_mae_mm": float(err["skin"].mean()),
           "ae_mae_mm": float(err["mae"].mean()),
           "ae_max_skin_vertex_error_mm": float(vert[N_WRAP:].max())}

    nf = n_fit(cfg, split)
    fitter = Fitter(model)
    t0 = time.perf_counter()
    fw, fs = [], []
    for s in range(0, nf, 8):        # batches of 8 bound the activations' memory
        fit = fitter(split.skins[s:min(nf, s + 8)])
        # a fit stands where its translation puts it: compare both layers there
        fw += [lay.wrap + tr for lay, tr in zip(fit.layers, fit.translation)]
        fs += [lay.skin + tr for lay, tr in zip(fit.layers, fit.translation)]
    row["fit_s_per_skin"] = (time.perf_counter() - t0) / nf
    fw, fs = np.stack(fw), np.stack(fs)
    fit_map = _disp_mm(fs - split.skins[:nf]).mean(0)
    row.update(fit_skin_mae_mm=mae_mm(fs, split.skins[:nf]),
               fit_wrap_mae_mm=mae_mm(fw, split.wraps[:nf]),
               fit_max_skin_vertex_error_mm=max_vertex_error_mm(fs, split.skins[:nf]),
               n_fit=nf, n_test_seen_in_training=seen_in_training(model.checkpoint, split),
               test_split_as_trained=(training_match(model.checkpoint,
                                                     split.population.split("test"),
                                                     split.m_test, t, "test")
                                      if same_recipe(model.checkpoint, split) else None))

    sw = latent_swap(model.net, torch.from_numpy(split.xs),
                     torch.from_numpy(split.ms.astype(np.float32)))
    soft = model.layout.slices["z_soft"]
    probe = (None if cfg.tissue_latents is None
             else list(range(soft.start, min(soft.stop, soft.start + cfg.tissue_latents))))
    resp = tissue_latent_response(model.net, x, m, t, latents=probe)
    row.update(swap_wrap_mae_mm=sw["wrap"], swap_skin_mae_mm=sw["skin"],
               recon_wrap_mae_mm=sw["recon_wrap"], recon_skin_mae_mm=sw["recon_skin"],
               n_swaps=sw["n"], tissue_ratio_median=resp["ratio"]["median"],
               tissue_ratio_worst=resp["ratio"]["worst"],
               tissue_ratio_per_latent=resp["ratio"]["per_latent"])

    inject = model.net.config.inject_measurements
    direction = "injected" if inject else "conditional"
    ed = Editor(model, EditConfig(direction=direction, stitch_head=False))
    n = min(cfg.n_edits, len(split.skins))
    codes = model.encode(split.x_test[:n], split.m_test[:n])
    skins = split.skins[:n]
    base = model.decode(codes).double().numpy()
    before = (base[:, :N_WRAP], skins)
    after, arm = {}, {}
    for name, delta in EDITS:
        res = [ed(c, EditRequest(changes={name: delta}), scan=s) for c, s in zip(codes, skins)]
        after[name] = (np.stack([r.layers.wrap for r in res]),
                       np.stack([r.layers.skin for r in res]))
        if (name, delta) == ARM_EDIT:
            arm = region_motion_mm(after[name][1] - skins, regions(t))
            glob = np.stack([ed(c, EditRequest(changes={name: delta}), scan=s,
                                local=False).layers.skin for c, s in zip(codes, skins)])
            row["arm_edit_motion_global_mm"] = region_motion_mm(glob - skins, regions(t))
            maps = {"arm_edit": _disp_mm(after[name][1][0] - skins[0]),
                    "arm_edit_global": _disp_mm(glob[0] - skins[0])}
    # the first subject's layers as edited (Fig. 9 style examples; not in the JSON)
    maps["examples"] = {"fitted": (base[0, :N_WRAP], skins[0]),
                        **{nm: (after[nm][0][0], after[nm][1][0]) for nm, _ in EDITS}}
    row.update(_edit_summary(before, after, t, arm))
    row.update(edit_direction=direction, n_edits=n,
               n_parameters=int(sum(p.numel() for p in model.net.parameters())),
               decode_ms=_timed_ms(lambda: model.decode(codes[:1]), cfg.timing_repeats),
               checkpoint={"file": model.checkpoint.path.name if model.checkpoint.path else None,
                           "sha256": model.checkpoint.meta.get("sha256")},
               inject_measurements=bool(inject),
               trained_by=model.checkpoint.provenance.get("command"))
    return row, {"error": fit_map, "ae_error": vert[N_WRAP:], **maps}


# --------------------------------------------------------------------------------------------
# linear baselines


def surface_pca_row(split: Split, k: int, cfg: ReportConfig) -> tuple[dict, dict]:
    """The row of a surface PCA with ``k`` components (BodyVisualizer skin, OSSO-like wrap)
    and its maps (as :func:`network_row`'s). Its fit from the skin is the projection (the
    least-squares code); autoencoder and fit are the same for it."""
    t = split.template
    t0 = time.perf_counter()
    pca = SurfacePCA.fit(split.x_train[:, N_WRAP:], split.x_train[:, :N_WRAP], split.m_train,
                         k=k)
    train_s = time.perf_counter() - t0
    nf = n_fit(cfg, split)
    skins, wraps = split.skins[:nf], split.wraps[:nf]
    ev = evaluate_surface_pca(pca, skins, wraps, split.m_test[:nf],
                              (MEASUREMENTS.index(ARM_EDIT[0]), ARM_EDIT[1], regions(t)))
    ae = evaluate_surface_pca(pca, split.skins, split.wraps, split.m_test)  # every subject
    n = min(cfg.n_edits, len(split.skins))
    before = (pca.wrap_from_skin(split.skins[:n]), split.skins[:n])
    after = {}
    for name, delta in EDITS:
        s1 = split.skins[:n] + pca.skin_change(MEASUREMENTS.index(name), delta)[None]
        after[name] = (pca.wrap_from_skin(s1), s1)
    z = pca.skin.encode(skins[:1])
    row = {"ae_skin_mae_mm": ae["skin_mae_mm"], "ae_wrap_mae_mm": None, "ae_mae_mm": None,
           "ae_max_skin_vertex_error_mm": ae["max_skin_vertex_error_mm"],
           "fit_skin_mae_mm": ev["skin_mae_mm"], "fit_wrap_mae_mm": ev["fit_wrap_mae_mm"],
           "fit_max_skin_vertex_error_mm": ev["max_skin_vertex_error_mm"], "n_fit": nf,
           "skin_from_measurements_mae_mm": ae["skin_from_measurements_mae_mm"],
           "swap_wrap_mae_mm": None, "swap_skin_mae_mm": None, "tissue_ratio_median": None,
           "tissue_ratio_worst": None,
           **_edit_summary(before, after, t, ev["edit_motion_mm"]),
           "edit_direction": "linear map", "n_edits": n, "n_parameters": pca.n_parameters,
           "k": pca.skin.k, "train_s": train_s,
           "decode_ms": _timed_ms(lambda: pca.decode_layers(z), cfg.timing_repeats)}
    return row, {"error": _disp_mm(pca.reconstruct(skins) - skins).mean(0),
                 "ae_error": _disp_mm(pca.reconstruct(split.skins) - split.skins).mean(0),
                 "arm_edit": _disp_mm(pca.skin_change(MEASUREMENTS.index(ARM_EDIT[0]),
                                                      ARM_EDIT[1]))}


def factor_row(split: Split, cfg: ReportConfig) -> tuple[dict, dict]:
    """The row of the linear factor model on the Cartesian product (the linear analogue of
    the decoupled latent) and its per-vertex mean skin error (mm). Its measurement edits move
    the code along the least-norm direction of a linear regression of the measurements on
    the codes of the train subjects (what a model without measurement input can do). Maps as
    :func:`network_row`'s."""
    from ..learn.data import SampleGenerator, population_hash

    t = split.template
    tr = split.population.split("train")
    gen = SampleGenerator(split.x_train, split.m_train, t, population_hash(tr, t))
    rng = np.random.default_rng(cfg.seed)
    n_tr = len(split.x_train)
    a = np.r_[np.arange(n_tr), rng.integers(n_tr, size=cfg.factor_pairs)]
    b = np.r_[np.arange(n_tr), rng.integers(n_tr, size=cfg.factor_pairs)]
    t0 = time.perf_counter()
    xs_tr, ms_tr = gen.generate(a, b)
    lf = LinearFactorModel.fit(xs_tr[:, :N_WRAP], xs_tr[:, N_WRAP:])
    train_s = time.perf_counter() - t0
    skins, wraps = split.skins, split.wraps

    zs, zt = lf.encode(wraps, skins)
    rw, rs = lf.decode(zs, zt)
    nf = n_fit(cfg, split)
    fw, fs = lf.decode(*lf.from_skin(skins[:nf]))
    quads = evaluate_factor_model(lf, split.xs[:, :N_WRAP], split.xs[:, N_WRAP:])
    # each tissue coefficient alone +-2 SD: wrap / skin displacement
    sd = lf.tissue_pca.sd
    ratios = []
    outside = np.flatnonzero(~t.excluded_mask)
    for j in range(len(sd)):
        dz = np.zeros_like(zt)
        dz[:, j] = 2.0 * sd[j]
        w1, s1 = lf.decode(zs, zt + dz)
        ratios.append(float(np.linalg.norm(w1 - rw, axis=2).mean()
                            / max(np.linalg.norm(s1 - rs, axis=2)[:, outside].mean(), 1e-12)))
    # edits: least-norm change of the standardised code along a ridge regression of the
    # measurements on the codes of the samples it was fitted on (103 inputs: the 117 subjects
    # alone would over-fit it)
    z_tr = np.concatenate(lf.encode(xs_tr[:, :N_WRAP], xs_tr[:, N_WRAP:]), 1)
    z_sd = np.maximum(z_tr.std(0), 1e-12)
    a1 = np.c_[z_tr / z_sd, np.ones(len(z_tr))]
    reg = 1e-2 * len(z_tr) * np.eye(a1.shape[1])
    reg[-1, -1] = 0.0
    w = np.linalg.solve(a1.T @ a1 + reg, a1.T @ ms_tr)[:-1]      # (k, 7), per code SD
    n = min(cfg.n_edits, len(skins))
    code = np.concatenate([zs[:n], zt[:n]], 1)
    k_s = zs.shape[1]
    before = (wraps[:n], skins[:n])
    after, arm = {}, {}
    for name, delta in EDITS:
        target = np.zeros(len(MEASUREMENTS))
        target[MEASUREMENTS.index(name)] = delta
        dz = np.linalg.lstsq(w.T, target, rcond=None)[0] * z_sd   # least norm: W^T u = target
        w1, s1 = lf.decode(code[:, :k_s] + dz[:k_s], code[:, k_s:] + dz[k_s:])
        dw, ds = w1 - rw[:n], s1 - rs[:n]
        after[name] = (wraps[:n] + dw, skins[:n] + ds)
        if (name, delta) == ARM_EDIT:
            arm = region_motion_mm(ds, regions(t))
            arm_map = _disp_mm(ds[0])
    c1 = code[:1]
    row = {"ae_wrap_mae_mm": mae_mm(rw, wraps), "ae_skin_mae_mm": mae_mm(rs, skins),
           "ae_mae_mm": mae_mm(np.concatenate([rw, rs], 1), split.x_test),
           "ae_max_skin_vertex_error_mm": max_vertex_error_mm(rs, skins),
           "fit_skin_mae_mm": mae_mm(fs, skins[:nf]), "fit_wrap_mae_mm": mae_mm(fw, wraps[:nf]),
           "fit_max_skin_vertex_error_mm": max_vertex_error_mm(fs, skins[:nf]), "n_fit": nf,
           **{k: quads[k] for k in ("swap_wrap_mae_mm", "swap_skin_mae_mm",
                                    "recon_wrap_mae_mm", "recon_skin_mae_mm", "n_swaps")},
           "tissue_ratio_median": float(np.median(ratios)),
           "tissue_ratio_worst": float(np.max(ratios)), "tissue_ratio_per_latent": ratios,
           **_edit_summary(before, after, t, arm), "edit_direction": "regression",
           "n_edits": n, "n_parameters": lf.n_parameters, "train_s": train_s,
           "n_train_samples": len(xs_tr),
           "decode_ms": _timed_ms(lambda: lf.decode(c1[:, :k_s], c1[:, k_s:]),
                                  cfg.timing_repeats)}
    return row, {"error": _disp_mm(fs - skins[:nf]).mean(0),
                 "ae_error": _disp_mm(rs - skins).mean(0), "arm_edit": arm_map}


# --------------------------------------------------------------------------------------------
# one sex


def run_sex(models: dict, population, template, cfg: ReportConfig, progress=None) -> dict:
    """Every row of one sex: ``models`` name -> a TailorMe model or a checkpoint path (the
    networks), then the surface PCAs and the linear factor model. Returns ``{"rows": {name:
    row}, "maps": {name: {map: (23752,) mm}}, "split": record, "paper": figures, "ansur":
    the population against ANSUR II}``."""
    say = progress or (lambda s: None)
    split = Split.from_population(population, template, cfg.n_quads, cfg.seed)
    rows, maps = {}, {}
    for name, model in models.items():
        say(f"{split.sex}: {name}")
        m = as_model(model, population, template, cfg)
        rows[name], maps[name] = network_row(m, split, cfg)
    n_tr = len(split.x_train)
    for k in sorted({min(k, n_tr - 1) for k in cfg.pca_k}):
        say(f"{split.sex}: surface PCA k={k}")
        rows[f"surface_pca_k{k}"], maps[f"surface_pca_k{k}"] = surface_pca_row(split, k, cfg)
    say(f"{split.sex}: linear factor model")
    rows["linear_factor"], maps["linear_factor"] = factor_row(split, cfg)
    say(f"{split.sex}: the population against ANSUR II")
    return {"rows": rows, "maps": maps, "split": split.record, "paper": PAPER.get(split.sex),
            "ansur": ansur_comparison(split)}


def ansur_comparison(split: Split) -> dict:
    """The population's train and test bodies against ANSUR II (:func:`tailorme.population.
    ansur.compare`: means in ANSUR SDs, SD ratios, correlation differences), or why not."""
    from ..core.anthropometry import measure_ansur_batch
    from ..errors import TailorMeError
    from ..population.ansur import QUANTITIES, ansur_stats, compare, table_stats

    try:
        ref = ansur_stats(split.sex)
    except TailorMeError as exc:
        return {"available": False, "why": str(exc).split(" (")[0].split("/")[-1]}
    skins = np.concatenate([split.x_train, split.x_test])[:, N_WRAP:]
    vals = measure_ansur_batch(skins, split.template)
    sample = table_stats(np.stack([vals[k] for k in QUANTITIES], 1), QUANTITIES)
    return {"available": True, "n": len(skins), "population": sample, "ansur": ref,
            **compare(sample, ref)}
