"""Saving and loading trained models and training states (safetensors, never pickles).

Both kinds of file are one safetensors file each: the tensors, plus a JSON document stored in
the safetensors header metadata under the key ``"tailorme"``. One file means one atomic
``os.replace`` (written to a temporary file beside the target, fsynced, renamed), so a kill at
any moment leaves either the old or the new file.

Model checkpoint (:func:`save_checkpoint`, :func:`load_checkpoint`): ``model.*`` tensors are
the :class:`~tailorme.learn.network.TailorMeNet` state dict (weights and the normalisation buffers
``x_mean``, ``x_std``, ``m_mean``, ``m_std``); the JSON holds ``format``, ``sex``, the model
config, the measurement names and their statistics, the hierarchy key and config, the template
hash, the provenance (command, git commit, seed, epochs, hyperparameters, date, and the
training population by its recipe and split hashes, never a path) and free-form ``extra``
(e.g. validation metrics).

Integrity: ``sha256`` is the digest of the tensor bytes and ``meta_sha256`` the digest of the
document itself (its canonical JSON without that field), so a changed tensor or a changed
metadata value (sex, measurement statistics, recipe, ...) is caught on loading. The checksums
guard against accidents and careless edits, not against someone who recomputes them.

Training state (:func:`save_state`, :func:`load_state`): model tensors as above, the optimizer
state flattened to ``optim.<param index>.<name>`` tensors (``param_groups`` in the JSON), RNG
states (``rng.torch``, ``rng.numpy``; Python's ``random`` in the JSON) and the counters.

Every failure to read (missing, truncated, corrupt, other format, other template) raises a
one-line :class:`~tailorme.errors.TailorMeError`.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import os
import random
import struct
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from ..errors import TailorMeError
from ..core.io import atomic_path

MODEL_FORMAT = "tailorme-model/1"
STATE_FORMAT = "tailorme-train-state/1"
META_KEY = "tailorme"


class CheckpointError(TailorMeError):
    """A checkpoint file cannot be used (missing, corrupt, other template or format)."""


# --------------------------------------------------------------------------------------------
# low level: one safetensors file with a JSON document


def _digest(tensors: dict[str, torch.Tensor]) -> str:
    h = hashlib.sha256()
    for name in sorted(tensors):
        t = tensors[name].detach().cpu().contiguous()
        h.update(name.encode())
        h.update(str(t.dtype).encode() + str(tuple(t.shape)).encode())
        h.update(t.view(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


def meta_digest(doc: dict) -> str:
    """sha256 of ``doc``'s canonical JSON (sorted keys, no spaces) without ``meta_sha256``."""
    body = json.loads(json.dumps({k: v for k, v in doc.items() if k != "meta_sha256"}))
    text = json.dumps(body, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


def write_tensors(path: str | os.PathLike, tensors: dict[str, torch.Tensor], doc: dict) -> Path:
    """Write ``tensors`` and the JSON ``doc`` atomically; ``doc`` gets ``sha256`` (of the
    tensors) and ``meta_sha256`` (of itself)."""
    from safetensors.torch import save

    tensors = {k: v.detach().cpu().contiguous().clone() for k, v in tensors.items()}
    doc = dict(doc, sha256=_digest(tensors))
    doc["meta_sha256"] = meta_digest(doc)
    data = save(tensors, metadata={META_KEY: json.dumps(doc, sort_keys=True)})
    path = Path(path)
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
    return path


def _header(path: Path, data: bytes) -> dict:
    if len(data) < 8:
        raise CheckpointError(f"{path}: not a tailorme checkpoint (file is truncated or empty)")
    (n,) = struct.unpack("<Q", data[:8])
    if n > len(data) - 8:
        raise CheckpointError(f"{path}: not a tailorme checkpoint (truncated header)")
    try:
        header = json.loads(data[8:8 + n])
        doc = json.loads(header["__metadata__"][META_KEY])
    except (ValueError, KeyError, TypeError):
        raise CheckpointError(f"{path}: not a tailorme checkpoint (corrupt header)") from None
    if not isinstance(doc, dict):
        raise CheckpointError(f"{path}: not a tailorme checkpoint (corrupt header)")
    if doc.get("meta_sha256") != meta_digest(doc):
        raise CheckpointError(f"checkpoint {path} has been modified (its metadata does not "
                              "match its checksum)")
    return doc


def read_tensors(path: str | os.PathLike, expect_format: str | None = None
                 ) -> tuple[dict[str, torch.Tensor], dict]:
    """Read and verify a file written by :func:`write_tensors`: ``(tensors, doc)``."""
    from safetensors.torch import load

    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise CheckpointError(f"{path}: cannot read checkpoint ({exc.strerror or exc})") from None
    doc = _header(path, data)
    if expect_format is not None and doc.get("format") != expect_format:
        raise CheckpointError(f"{path}: is a {doc.get('format')!r} file, expected {expect_format!r}")
    try:
        tensors = load(data)
    except Exception as exc:  # safetensors raises its own error type for every defect
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise CheckpointError(f"{path}: corrupt or truncated checkpoint ({msg})") from None
    if doc.get("sha256") != _digest(tensors):
        raise CheckpointError(f"{path}: corrupt checkpoint (tensor data does not match its "
                              "checksum)")
    return tensors, doc


def read_meta(path: str | os.PathLike) -> dict:
    """The JSON document of a checkpoint or state file, without reading its tensors."""
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            head = fh.read(8)
            n = struct.unpack("<Q", head)[0] if len(head) == 8 else 0
            data = head + fh.read(min(n, 1 << 26))
    except OSError as exc:
        raise CheckpointError(f"{path}: cannot read checkpoint ({exc.strerror or exc})") from None
    return _header(path, data)


# --------------------------------------------------------------------------------------------
# provenance


def git_commit(cwd: str | os.PathLike | None = None) -> str | None:
    """The commit of the source checkout (with ``-dirty`` if modified), None if unknown."""
    cwd = Path(cwd) if cwd else Path(__file__).resolve().parent
    try:
        rev = subprocess.run(["git", "rev-parse", "HEAD"], cwd=cwd, capture_output=True,
                             text=True, timeout=5)
        if rev.returncode != 0:
            return None
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"],
                               cwd=cwd, capture_output=True, text=True, timeout=5)
        return rev.stdout.strip() + ("-dirty" if dirty.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        return None


def provenance(command: list[str] | str | None = None, **fields) -> dict:
    """Provenance record: command (default ``sys.argv`` with the program's name, not its path),
    git commit, date (UTC), versions."""
    cmd = command if command is not None else [Path(sys.argv[0]).name, *sys.argv[1:]]
    import tailorme

    return {"command": cmd if isinstance(cmd, str) else list(map(str, cmd)),
            "git_commit": git_commit(),
            "date": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
            "tailorme_version": getattr(tailorme, "__version__", None),
            "torch_version": torch.__version__, **fields}


# --------------------------------------------------------------------------------------------
# model checkpoints


@dataclass(frozen=True, eq=False)
class Checkpoint:
    """A trained model (``eval`` mode) and its metadata document (see module docstring)."""

    model: "torch.nn.Module"
    meta: dict = field(default_factory=dict)
    #: tensors stored beside the model's (e.g. ``latent.mean``, ``latent.cov`` of shipped models)
    tensors: dict = field(default_factory=dict)
    #: the file it was loaded from
    path: Path | None = None

    @property
    def sex(self) -> str | None:
        return self.meta.get("sex")

    @property
    def provenance(self) -> dict:
        return self.meta.get("provenance", {})

    @property
    def measurements(self) -> tuple[str, ...]:
        return tuple(self.meta.get("measurements", ()))


def _hierarchy_config_json(key: str) -> str | None:
    parts = key.split(":", 2)
    return parts[2] if len(parts) == 3 else None


def model_meta(model, template, sex: str | None, prov: dict | None, extra: dict | None) -> dict:
    cfg = model.config
    return {
        "format": MODEL_FORMAT, "sex": sex, "model_config": json.loads(cfg.to_json()),
        "measurements": list(cfg.measurements),
        "measurement_mean": model.m_mean.tolist(), "measurement_std": model.m_std.tolist(),
        "hierarchy_key": model.hierarchy_key,
        "hierarchy_config": _hierarchy_config_json(model.hierarchy_key),
        "template_hash": template.hash, "n_vertices": model.n_vertices,
        "provenance": prov or {}, "extra": extra or {},
    }


def save_checkpoint(path: str | os.PathLike, model, template, *, sex: str | None = None,
                    provenance: dict | None = None, extra: dict | None = None,
                    tensors: dict | None = None) -> Path:
    """Write a trained model (a TailorMeNet, or a DDP wrapper of one) atomically to ``path``.

    ``tensors``: further named tensors (names must not start with ``model.``)."""
    model = getattr(model, "module", model)
    extra_t = dict(tensors or {})
    if any(k.startswith("model.") for k in extra_t):
        raise ValueError("extra tensor names must not start with 'model.'")
    tensors = {f"model.{k}": v for k, v in model.state_dict().items()}
    tensors.update(extra_t)
    return write_tensors(path, tensors, model_meta(model, template, sex, provenance, extra))


def _check_template(path: Path, doc: dict, template) -> None:
    if doc.get("template_hash") != template.hash:
        raise CheckpointError(
            f"{path}: made for template {str(doc.get('template_hash'))[:12]}, the loaded "
            f"template is {template.hash[:12]} (use the template the model was trained on)")


def build_model(doc: dict, template):
    """An untrained TailorMeNet with the architecture and hierarchy named by ``doc``."""
    from . import hierarchy as H
    from .network import ModelConfig, TailorMeNet

    cfg_json = doc.get("hierarchy_config")
    hcfg = H.HierarchyConfig.from_json(cfg_json) if cfg_json else None
    h = H.hierarchy(template, hcfg)
    if h.key != doc.get("hierarchy_key"):
        raise CheckpointError("checkpoint's mesh hierarchy differs from this version's "
                              "(hierarchy algorithm or config changed); retrain the model")
    return TailorMeNet(h, ModelConfig.from_json(json.dumps(doc["model_config"])))


def _load_model_state(path: Path, model, tensors: dict, prefix: str = "model.") -> None:
    state = {k[len(prefix):]: v for k, v in tensors.items() if k.startswith(prefix)}
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        first = str(exc).splitlines()[1].strip() if "\n" in str(exc) else str(exc)
        raise CheckpointError(f"{path}: tensors do not fit the model ({first})") from None


def load_checkpoint(path: str | os.PathLike, template=None, device="cpu") -> Checkpoint:
    """Load a model checkpoint for ``template`` (default: :func:`load_template`)."""
    from ..core.template import load_template

    path = Path(path)
    template = template or load_template()
    tensors, doc = read_tensors(path, MODEL_FORMAT)
    _check_template(path, doc, template)
    try:
        model = build_model(doc, template)
    except (KeyError, TypeError, ValueError) as exc:
        raise CheckpointError(f"{path}: invalid model description ({exc})") from None
    _load_model_state(path, model, tensors)
    rest = {k: v for k, v in tensors.items() if not k.startswith("model.")}
    return Checkpoint(model.to(device).eval(), doc, rest, path)


# --------------------------------------------------------------------------------------------
# training state


def flatten_optimizer(state_dict: dict) -> tuple[dict[str, torch.Tensor], dict]:
    """``optimizer.state_dict()`` -> (``optim.<pid>.<name>`` tensors, JSON part)."""
    tensors, scalars = {}, {}
    for pid, st in state_dict["state"].items():
        for name, v in st.items():
            if torch.is_tensor(v):
                tensors[f"optim.{pid}.{name}"] = v
            else:
                scalars[f"{pid}.{name}"] = v
    return tensors, {"param_groups": state_dict["param_groups"], "scalars": scalars}


def unflatten_optimizer(tensors: dict[str, torch.Tensor], doc: dict) -> dict:
    state: dict[int, dict] = {}
    for k, v in tensors.items():
        if k.startswith("optim."):
            _, pid, name = k.split(".", 2)
            state.setdefault(int(pid), {})[name] = v
    for k, v in doc.get("scalars", {}).items():
        pid, name = k.split(".", 1)
        state.setdefault(int(pid), {})[name] = v
    return {"state": state, "param_groups": doc["param_groups"]}


def rng_state() -> tuple[dict[str, torch.Tensor], dict]:
    """The process's RNG states (torch CPU, numpy global, Python random)."""
    kind, keys, pos, has_gauss, gauss = np.random.get_state()
    version, pystate, pygauss = random.getstate()
    return ({"rng.torch": torch.get_rng_state(),
             "rng.numpy": torch.from_numpy(np.asarray(keys, dtype=np.int64))},
            {"numpy": [kind, int(pos), int(has_gauss), float(gauss)],
             "python": [version, list(pystate), pygauss]})


def set_rng_state(tensors: dict, doc: dict) -> None:
    if "rng.torch" in tensors:
        torch.set_rng_state(tensors["rng.torch"].to(torch.uint8))
    if "rng.numpy" in tensors and "numpy" in doc:
        kind, pos, has_gauss, gauss = doc["numpy"]
        np.random.set_state((kind, tensors["rng.numpy"].numpy().astype(np.uint32), pos,
                             has_gauss, gauss))
    if "python" in doc:
        version, pystate, pygauss = doc["python"]
        random.setstate((version, tuple(pystate), pygauss))


def save_state(path: str | os.PathLike, model, optimizer, template, counters: dict,
               meta: dict | None = None) -> Path:
    """Write a resumable training state atomically (model, optimizer, RNG, counters)."""
    model = getattr(model, "module", model)
    tensors = {f"model.{k}": v for k, v in model.state_dict().items()}
    opt_t, opt_doc = flatten_optimizer(optimizer.state_dict())
    rng_t, rng_doc = rng_state()
    tensors.update(opt_t)
    tensors.update(rng_t)
    doc = model_meta(model, template, (meta or {}).get("sex"), None, None)
    doc.update(format=STATE_FORMAT, optimizer=opt_doc, rng=rng_doc, counters=dict(counters),
               train=meta or {})
    return write_tensors(path, tensors, doc)


def load_state(path: str | os.PathLike, model, optimizer, template) -> dict:
    """Restore model, optimizer and RNG states from :func:`save_state`; return the document."""
    path = Path(path)
    tensors, doc = read_tensors(path, STATE_FORMAT)
    _check_template(path, doc, template)
    net = getattr(model, "module", model)
    if doc.get("hierarchy_key") != net.hierarchy_key:
        raise CheckpointError(f"{path}: training state of another mesh hierarchy")
    _load_model_state(path, net, tensors)
    try:
        optimizer.load_state_dict(unflatten_optimizer(tensors, doc["optimizer"]))
    except (KeyError, ValueError) as exc:
        raise CheckpointError(f"{path}: optimizer state does not fit ({exc})") from None
    set_rng_state(tensors, doc.get("rng", {}))
    return doc
