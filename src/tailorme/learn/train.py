"""Training the TailorMe autoencoder (paper section 4.2-4.3): Adam on L = L_R + beta * L_Q
(+ ``smooth`` * L_S, an optional smoothness term beyond the paper: :func:`smoothness_loss`).

:func:`train` runs (or resumes) one run in ``out_dir``:

* ``state.safetensors``: the resumable training state (:func:`tailorme.learn.checkpoint.save_state`),
  written atomically every ``checkpoint_every`` steps and at every epoch end; a run killed at
  any moment restarts from it and continues the same run (same data order, same result);
* ``model.safetensors``: the model after the latest epoch, ``best.safetensors``: lowest
  validation error (:func:`tailorme.learn.checkpoint.save_checkpoint`, with provenance);
* ``metrics.csv``: one row per step (``kind=train``) and per validation (``kind=val``),
  appended line by line and cut back to the state's row count on resume;
* ``result.json``: summary of the finished (or stopped) run.

Validation: reconstruction MAE (Eq. 6) in mm of the val split's own subjects (X_ii).

DDP: under ``torchrun`` (``WORLD_SIZE`` > 1) the process group is initialised (gloo on CPU,
nccl on CUDA), the model is wrapped in ``DistributedDataParallel`` and each rank draws its own
quadruplets (seeded by rank); rank 0 validates and writes files. ``result.json`` records the
largest parameter difference between ranks (``ddp_max_param_diff``, 0 when in sync).

Provenance. Checkpoints record the training population by its recipe (when it was generated,
:mod:`tailorme.population.anny`) and the hashes of its three splits (:func:`population_record`),
never by a path, so ``tailorme evaluate`` can rebuild it on another machine.

Warm start (``init``, beyond the paper): the run starts from a trained checkpoint's weights
and statistics, e.g. to fine-tune a shipped model on a new population.

CLI: ``tailorme train --population DIR --sex female --epochs E --out DIR``; DDP:
``torchrun --nproc_per_node=2 -m tailorme.app.cli train ...``.
"""

from __future__ import annotations

import csv
import io
import json
import os
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch

from ..core.sex import Sex
from . import checkpoint as ckpt
from ..errors import InvalidInputError, TailorMeError
from .latent import quadruplet_loss

#: The paper's hyperparameters (section 4.3) per sex.
SEX_DEFAULTS = {
    "female": {"lr": 1.71e-4, "beta": 0.52, "lam": 2.3e-2, "epochs": 12},
    "male": {"lr": 1.78e-4, "beta": 0.42, "lam": 4.3e-2, "epochs": 27},
}
#: Settings that define a run; resuming with different values is refused.
RUN_KEYS = ("sex", "lr", "beta", "lam", "seed", "quads_per_batch", "steps_per_epoch",
            "normalize_by_batch", "init", "smooth", "inject")
#: Values of run settings added later, for states written before them.
RUN_DEFAULTS = {"init": None, "smooth": 0.0, "inject": True}
TRAIN_COLUMNS = ["kind", "step", "epoch", "batch", "loss", "recon", "recon_mm", "bt",
                 "bt_skel_k", "bt_skel_l", "bt_soft_m", "bt_soft_n", "samples_per_s",
                 "val_mae_mm", "val_wrap_mae_mm", "val_skin_mae_mm", "time", "smooth"]


@dataclass(frozen=True)
class TrainConfig:
    """Settings of a run; None picks the paper's per-sex value (:data:`SEX_DEFAULTS`)."""

    sex: str = "female"
    epochs: int | None = None
    lr: float | None = None
    beta: float | None = None
    lam: float | None = None
    quads_per_batch: int = 8          # Q; a batch holds 4Q samples
    steps_per_epoch: int | None = None  # default: a^2 / (4 Q world) (the Cartesian product)
    max_steps: int | None = None      # stop (resumable) after this many steps in total
    seed: int = 0
    checkpoint_every: int = 100
    num_workers: int = 0
    cache_dir: str | None = None
    device: str = "cpu"
    normalize_by_batch: bool = False
    log_every: int = 1
    quiet: bool = False
    #: warm start: a model checkpoint whose weights *and* normalisation statistics start the
    #: run (fine-tuning, e.g. a shipped model on a new population); the run then behaves as
    #: that model at step 0. Runs record its tensor checksum (``run["init"]``), not its path.
    init: str | None = None
    #: weight of the smoothness term L_S (:func:`smoothness_loss`; 0: the paper's loss)
    smooth: float = 0.0
    #: False: the ablation without measurement injection (``ModelConfig.inject_measurements``)
    inject: bool = True

    def resolved(self) -> "TrainConfig":
        """The config with the paper's values filled in; every setting checked (one line)."""
        d = SEX_DEFAULTS[Sex.parse(self.sex).value]
        out = replace(self, **{k: d[k] for k in d if getattr(self, k) is None})
        for name, low in (("epochs", 1), ("quads_per_batch", 1), ("steps_per_epoch", 1),
                          ("max_steps", 1), ("checkpoint_every", 1), ("num_workers", 0),
                          ("seed", 0), ("log_every", 1)):
            v = getattr(out, name)
            if v is not None and v < low:
                raise InvalidInputError(f"{name} must be at least {low}, got {v}")
        for name in ("lr", "lam"):
            v = getattr(out, name)
            if not (np.isfinite(v) and v > 0):
                raise InvalidInputError(f"{name} must be a positive number, got {v}")
        if not (np.isfinite(out.beta) and out.beta >= 0):   # 0: the ablation without L_Q
            raise InvalidInputError(f"beta must be 0 or a positive number, got {out.beta}")
        if not (np.isfinite(out.smooth) and out.smooth >= 0):
            raise InvalidInputError(f"smooth must be 0 or a positive number, got {out.smooth}")
        if out.init is not None and not Path(out.init).is_file():
            raise InvalidInputError(f"--init {out.init}: no such checkpoint file")
        return out


# --------------------------------------------------------------------------------------------
# smoothness


def layers_laplacian(template) -> torch.Tensor:
    """(37143, 37143) sparse COO float32 uniform Laplacian of a sample's two layers (wrap,
    then skin; block diagonal): row v is the mean of v's neighbours minus v."""
    import scipy.sparse as sp

    from ..mesh.geometry import uniform_laplacian

    def build():
        lap = sp.block_diag([uniform_laplacian(template.wrap_faces, template.n_wrap),
                             uniform_laplacian(template.skin_faces, template.n_skin)]).tocoo()
        idx = torch.from_numpy(np.vstack([lap.row, lap.col]).astype(np.int64))
        return torch.sparse_coo_tensor(idx, torch.from_numpy(lap.data.astype(np.float32)),
                                       lap.shape, check_invariants=True).coalesce()

    return template.derived(("train", "layers_laplacian"), build)


def smoothness_loss(recon: torch.Tensor, target: torch.Tensor, lap: torch.Tensor,
                    scale: torch.Tensor) -> torch.Tensor:
    """L_S: mean |L x' - L x| over coordinates of (B, N, 3) decodes ``recon`` and inputs
    ``target`` (m), divided by ``scale`` (the model's mean input std, so L_S is in the units
    of the normalised L_R). The uniform Laplacian L amplifies high spatial frequencies, so
    L_S weighs the lumpy part of the error (the decodes' high-frequency noise) far above
    smooth offsets, without pulling the bodies' own detail (breasts, folds) flat."""
    b, n, _ = recon.shape
    flat = (recon - target).permute(1, 0, 2).reshape(n, b * 3)
    return torch.sparse.mm(lap, flat).abs().mean() / scale


# --------------------------------------------------------------------------------------------
# distributed helpers


def _dist_setup(device: str) -> tuple[int, int]:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return 0, 1
    import torch.distributed as dist

    if not dist.is_initialized():
        backend = "nccl" if device.startswith("cuda") else "gloo"
        dist.init_process_group(backend)
    return dist.get_rank(), dist.get_world_size()


def _barrier(world: int) -> None:
    if world > 1:
        import torch.distributed as dist

        dist.barrier()


def _max_param_diff(model, world: int) -> float:
    """Largest |p_rank - p_rank0| over all parameters (0 on one process)."""
    if world <= 1:
        return 0.0
    import torch.distributed as dist

    worst = torch.zeros(())
    for p in model.parameters():
        ref = p.detach().clone()
        dist.broadcast(ref, 0)
        worst = torch.maximum(worst, (p.detach() - ref).abs().max().cpu())
    dist.all_reduce(worst, op=dist.ReduceOp.MAX)
    return float(worst)


# --------------------------------------------------------------------------------------------
# metrics file


class MetricsLog:
    """``metrics.csv``: rows appended (flushed, fsynced), cut back to ``n_rows`` on resume."""

    def __init__(self, path: Path, n_rows: int, enabled: bool):
        self.path, self.enabled, self.n_rows = path, enabled, 0
        if not enabled:
            return
        rows = []
        if n_rows and path.is_file():
            with open(path, newline="") as fh:
                rows = list(csv.DictReader(fh))[:n_rows]
        buf = io.StringIO()
        w = csv.DictWriter(buf, TRAIN_COLUMNS, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
        from ..core.io import write_text_atomic

        write_text_atomic(path, buf.getvalue())
        self.n_rows = len(rows)

    def append(self, row: dict) -> None:
        if not self.enabled:
            return
        buf = io.StringIO()
        csv.DictWriter(buf, TRAIN_COLUMNS, extrasaction="ignore").writerow(
            {k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()})
        with open(self.path, "a", newline="") as fh:
            fh.write(buf.getvalue())
            fh.flush()
            os.fsync(fh.fileno())
        self.n_rows += 1


# --------------------------------------------------------------------------------------------
# validation


def _val_arrays(population, template):
    from .data import subject_arrays

    val = population.split("val")
    if not val:
        return None
    x, m = subject_arrays(val, template)
    return torch.from_numpy(x.astype(np.float32)), torch.from_numpy(m.astype(np.float32))


# --------------------------------------------------------------------------------------------
# training


def population_record(population, template, source: str | None = None) -> dict:
    """How a checkpoint names its training population: the recipe (if generated; None for a
    folder of one's own), per split the sha256 of its ids and geometry
    (:func:`~tailorme.learn.data.population_hash`: the exact bits), its size and each
    subject's seven measurements (metres, to 0.1 um: a rebuild compares within a tolerance),
    and ``source``, a short label (a folder's name, not its path)."""
    from ..population.subjects import SPLITS, recipe_hash
    from .data import measure_samples, population_hash

    recipe = population.meta.get("recipe")
    meas = {}
    for name in SPLITS:
        subs = population.split(name)
        if subs:
            m = measure_samples(np.stack([s.layers.wrap for s in subs]),
                                np.stack([s.layers.skin for s in subs]), template)
            meas[name] = {s.id: [round(float(v), 7) for v in row] for s, row in zip(subs, m)}
    return {"recipe": recipe, "recipe_hash": recipe_hash(recipe) if recipe else None,
            "source": source,
            "hashes": {s: population_hash(population.split(s), template) for s in SPLITS},
            "counts": {s: len(population.split(s)) for s in SPLITS}, "measurements": meas}


def train(config: TrainConfig, population, template, out_dir, *, command=None,
          population_source: str | None = None, progress=None) -> dict:
    """Train (or resume) a run in ``out_dir``; returns the summary written to result.json.

    ``command``: recorded in the provenance (default ``sys.argv``); ``population_source``: a
    short label of the population (e.g. its folder's name)."""
    from torch.utils.data import DataLoader

    from . import hierarchy as H
    from .data import default_steps, make_dataset
    from .evaluate import reconstruction_errors
    from .network import ModelConfig, TailorMeNet

    cfg = config.resolved()
    if population.sex != cfg.sex:
        raise InvalidInputError(f"population is {population.sex}, config says {cfg.sex}")
    out = Path(out_dir)
    rank, world = _dist_setup(cfg.device)
    main = rank == 0
    say = progress or ((lambda s: None) if cfg.quiet or not main else
                       (lambda s: print(s, file=sys.stderr, flush=True)))
    if main:
        out.mkdir(parents=True, exist_ok=True)
    device = torch.device(cfg.device)
    if device.type == "cuda" and world > 1:
        torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", rank)))
        device = torch.device("cuda", torch.cuda.current_device())

    n_train = len(population.split("train"))
    cfg = replace(cfg, steps_per_epoch=cfg.steps_per_epoch
                  or default_steps(n_train, cfg.quads_per_batch, world))
    run = {k: getattr(cfg, k) for k in RUN_KEYS}
    run["world_size"] = world
    init = ckpt.load_checkpoint(cfg.init, template) if cfg.init else None
    if init is not None:
        if init.sex != cfg.sex:
            raise InvalidInputError(f"--init {cfg.init}: a {init.sex} model, the run is {cfg.sex}")
        run["init"] = init.meta.get("sha256")   # the weights, wherever the file lives
    state_path = out / "state.safetensors"
    _barrier(world)
    if state_path.is_file():  # refuse before any work when the folder holds another run
        old = ckpt.read_meta(state_path).get("train", {}).get("run", {})
        old = {**RUN_DEFAULTS, **old}
        diff = {k: (old.get(k), run[k]) for k in run if old.get(k) != run[k]}
        if diff:
            raise InvalidInputError(f"{out}: holds a run with other settings "
                                    f"({', '.join(f'{k}: {a} -> {b}' for k, (a, b) in diff.items())}); "
                                    "use a new --out folder")
    ds = make_dataset(population, template, cfg.quads_per_batch, cfg.steps_per_epoch,
                      cfg.seed, rank, world, cfg.cache_dir)
    torch.manual_seed(cfg.seed)
    model = TailorMeNet(H.hierarchy(template), ModelConfig(inject_measurements=cfg.inject))
    g = ds.gen
    model.set_statistics(g.samples.mean(0), g.samples.std(0), g.measurements.mean(0),
                         g.measurements.std(0))
    if init is not None:   # before any state: a resumed run overwrites these with its own
        if init.model.hierarchy_key != model.hierarchy_key:
            raise InvalidInputError(f"--init {cfg.init}: another mesh hierarchy")
        model.load_state_dict(init.model.state_dict())
        del init
    model.to(device)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    counters = {"epoch": 0, "batch": 0, "step": 0, "metrics_rows": 0, "best_val": None}
    run["population_hash"] = ds.gen.pop_hash
    if state_path.is_file():
        doc = ckpt.load_state(state_path, model, opt, template)
        if doc.get("train", {}).get("run", {}).get("population_hash") != ds.gen.pop_hash:
            raise InvalidInputError(f"{out}: holds a run on another population; "
                                    "use a new --out folder")
        counters.update(doc["counters"])
        say(f"resuming at epoch {counters['epoch']} batch {counters['batch']} "
            f"(step {counters['step']})")
    _barrier(world)
    log = MetricsLog(out / "metrics.csv", counters["metrics_rows"], main)
    prov = ckpt.provenance(command, seed=cfg.seed, epochs=cfg.epochs, world_size=world,
                           hyperparameters={k: run[k] for k in ("lr", "beta", "lam",
                                                                "quads_per_batch")},
                           population=population_record(population, template,
                                                        population_source),
                           population_hash=ds.gen.pop_hash,
                           n_train=len(population.split("train")),
                           n_val=len(population.split("val")), config=asdict(cfg))
    net = model
    if world > 1:
        from torch.nn.parallel import DistributedDataParallel as DDP

        import inspect

        # buffers are fixed (identical statistics on every rank): no per-forward sync
        sync = ({"forward_sync_buffers": False}
                if "forward_sync_buffers" in inspect.signature(DDP.__init__).parameters
                else {"broadcast_buffers": False})
        net = DDP(model, device_ids=[device.index] if device.type == "cuda" else None, **sync)
    val = _val_arrays(population, template) if main else None
    lap = layers_laplacian(template).to(device) if cfg.smooth > 0 else None

    def save_state():
        if main:
            log_rows = log.n_rows
            ckpt.save_state(state_path, model, opt, template, dict(counters, metrics_rows=log_rows),
                            {"sex": cfg.sex, "run": run})
        _barrier(world)

    stopped = False
    t_start = time.time()
    while counters["epoch"] < cfg.epochs and not stopped:
        epoch = counters["epoch"]
        ds.set_epoch(epoch)
        loader = DataLoader(ds, batch_size=None, sampler=range(counters["batch"], ds.steps),
                            num_workers=cfg.num_workers)
        net.train()
        t0 = time.time()
        for batch in loader:
            x, m = batch["x"].to(device), batch["m"].to(device)
            recon, zs, zt = net(x, m)
            terms = quadruplet_loss(recon, x, zs, zt, beta=cfg.beta, lam=cfg.lam,
                                    normalize_by_batch=cfg.normalize_by_batch,
                                    x_std=model.x_std)
            if lap is not None:
                terms["smooth"] = smoothness_loss(recon, x, lap, model.x_std.mean())
                terms["total"] = terms["total"] + cfg.smooth * terms["smooth"]
            opt.zero_grad(set_to_none=True)
            terms["total"].backward()
            opt.step()
            dt = time.time() - t0
            t0 = time.time()
            counters["batch"] = batch["step"] + 1
            counters["step"] += 1
            row = {"kind": "train", "step": counters["step"], "epoch": epoch,
                   "batch": batch["step"], "loss": float(terms["total"].detach()),
                   "recon": float(terms["recon"].detach()), "recon_mm": 1000 * float(terms["recon_m"]),
                   "bt": float(terms["bt"].detach()), "samples_per_s": len(x) * world / dt,
                   "time": round(time.time() - t_start, 3)}
            row.update({f"bt_{k}": float(terms[f"bt_{k}"])
                        for k in ("skel_k", "skel_l", "soft_m", "soft_n")})
            if "smooth" in terms:
                row["smooth"] = float(terms["smooth"].detach())
            log.append(row)
            if counters["step"] % cfg.log_every == 0:
                say(f"epoch {epoch} batch {batch['step'] + 1}/{ds.steps} step {counters['step']}"
                    f"  loss {row['loss']:.4f}  L_R {row['recon']:.4f} ({row['recon_mm']:.2f} mm)"
                    f"  L_Q {row['bt']:.3f}" + (f"  L_S {row['smooth']:.4f}" if "smooth" in row
                                                 else "") +
                    f"  {row['samples_per_s']:.1f} samples/s")
            if not np.isfinite(row["loss"]):
                raise TailorMeError(f"training diverged at step {counters['step']} "
                                    f"(loss {row['loss']}); lower the learning rate")
            if cfg.max_steps is not None and counters["step"] >= cfg.max_steps:
                stopped = True
            if stopped or counters["step"] % cfg.checkpoint_every == 0:
                save_state()
            if stopped:
                break
        if stopped and counters["batch"] < ds.steps:
            break
        # epoch end: validate, write the model, advance
        extra = {"epoch": epoch, "step": counters["step"]}
        if main and val is not None:
            err = reconstruction_errors(net, *val)
            extra.update(val_mae_mm=float(err["mae"].mean()),
                         val_wrap_mae_mm=float(err["wrap"].mean()),
                         val_skin_mae_mm=float(err["skin"].mean()))
            log.append({"kind": "val", "step": counters["step"], "epoch": epoch,
                        "val_mae_mm": extra["val_mae_mm"],
                        "val_wrap_mae_mm": extra["val_wrap_mae_mm"],
                        "val_skin_mae_mm": extra["val_skin_mae_mm"],
                        "time": round(time.time() - t_start, 3)})
            say(f"epoch {epoch} validation: MAE {extra['val_mae_mm']:.2f} mm (wrap "
                f"{extra['val_wrap_mae_mm']:.2f}, skin {extra['val_skin_mae_mm']:.2f})")
        if main:
            ckpt.save_checkpoint(out / "model.safetensors", model, template, sex=cfg.sex,
                                 provenance=prov, extra=extra)
            v = extra.get("val_mae_mm")
            if v is not None and (counters["best_val"] is None or v < counters["best_val"]):
                counters["best_val"] = v
                ckpt.save_checkpoint(out / "best.safetensors", model, template, sex=cfg.sex,
                                     provenance=prov, extra=extra)
        counters["epoch"], counters["batch"] = epoch + 1, 0
        save_state()
    diff = _max_param_diff(model, world)
    result = {"out_dir": str(out), "finished": counters["epoch"] >= cfg.epochs,
              "epoch": counters["epoch"], "step": counters["step"],
              "best_val_mae_mm": counters["best_val"], "world_size": world,
              "ddp_max_param_diff": diff, "config": asdict(cfg)}
    if main:
        from ..core.io import write_text_atomic

        write_text_atomic(out / "result.json", json.dumps(result, indent=1))
    return result


# --------------------------------------------------------------------------------------------
# hyperparameter search (optional dependency: pip install tailorme[search])


def search(population, template, out_dir, n_trials: int = 20, *, base: TrainConfig | None = None,
           storage: str | None = None, study_name: str | None = None, seed: int = 0,
           lr=(1e-5, 1e-3), beta=(0.05, 2.0), lam=(1e-3, 0.2)) -> dict:
    """Randomised search (paper 4.3) over lr, beta (uniform), lam (log-uniform) on Optuna.

    Each trial is a :func:`train` run in ``out_dir/trial-NNNN`` scored by its best validation
    MAE (mm). ``storage``: an SQLAlchemy URL; default ``sqlite:///<out_dir>/search.db``. Many
    workers (processes or machines) share a study by running this with the same database URL
    and ``study_name``. Returns the best trial's params and value and the trial count.
    """
    try:
        import optuna
    except ImportError:
        raise TailorMeError("hyperparameter search needs optuna (pip install optuna)") from None
    base = (base or TrainConfig(sex=population.sex)).resolved()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    storage = storage or f"sqlite:///{(out / 'search.db').resolve()}"
    study = optuna.create_study(study_name=study_name or f"tailorme-{base.sex}",
                                storage=storage, direction="minimize", load_if_exists=True,
                                sampler=optuna.samplers.RandomSampler(seed=seed))

    def objective(trial):
        cfg = replace(base, lr=trial.suggest_float("lr", *lr, log=True),
                      beta=trial.suggest_float("beta", *beta),
                      lam=trial.suggest_float("lam", *lam, log=True), quiet=True)
        res = train(cfg, population, template, out / f"trial-{trial.number:04d}")
        trial.set_user_attr("out_dir", res["out_dir"])
        if res["best_val_mae_mm"] is None:
            raise TailorMeError("search needs a val split (validation MAE is the score)")
        return res["best_val_mae_mm"]

    study.optimize(objective, n_trials=n_trials, catch=(TailorMeError,))
    done = [t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE]
    if not done:
        raise TailorMeError("no search trial completed")
    best = study.best_trial
    return {"best_params": best.params, "best_val_mae_mm": best.value,
            "best_out_dir": best.user_attrs.get("out_dir"), "n_trials": len(study.trials),
            "storage": storage}
