"""Populations of (skeleton wrap, skin) pairs: the training data of the model (paper section 3).

A :class:`Population` is a list of :class:`Subject` of one sex with their :class:`Layers`, the
parameters that generated them (if any) and their measurements. Sources share this interface:
the open Anny population (:mod:`tailorme.population.anny`) and folders of user-provided
registered pairs (:func:`load_folder`).

Splits (paper 6.1). The model trains on the Cartesian product of skeletons x soft tissues, so a
split of a subjects has a^2 samples. The paper's 8:1:1 ratio of *samples* means subject counts
a : b : c = sqrt(8) : 1 : 1 (776 male subjects -> 456 / 160 / 160). Splits are by subject, so
no subject's skeleton or tissue crosses splits.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable

import numpy as np

from ..errors import InvalidInputError, TailorMeError
from ..core.io import MESH_SUFFIXES, write_mesh, write_text_atomic
from ..core.layers import Layers
from ..core.meshio import load_skin, load_wrap
from ..core.template import Template

SPLITS = ("train", "val", "test")
SEXES = ("male", "female")


@dataclass(frozen=True, eq=False)
class Subject:
    """One person: ``layers`` in metres, generating ``params`` (may be empty), ``split``."""

    id: str
    sex: str
    layers: Layers
    params: dict = field(default_factory=dict)
    split: str = "train"


def split_counts(n: int, ratios=(8.0, 1.0, 1.0)) -> tuple[int, int, int]:
    """Subject counts per split so that the Cartesian products follow ``ratios``."""
    r = np.sqrt(np.asarray(ratios, dtype=np.float64))
    raw = n * r / r.sum()
    counts = np.floor(raw).astype(int)
    for k in np.argsort(raw - counts)[::-1][: n - counts.sum()]:
        counts[k] += 1
    return tuple(int(c) for c in counts)


def assign_splits(ids: list[str], seed: int, ratios=(8.0, 1.0, 1.0)) -> dict[str, str]:
    """Deterministic split of subject ids (a seeded permutation)."""
    order = np.random.default_rng(seed).permutation(len(ids))
    counts = split_counts(len(ids), ratios)
    names = np.repeat(np.array(SPLITS), counts)
    return {ids[i]: str(names[k]) for k, i in enumerate(order)}


@dataclass(frozen=True, eq=False)
class Population:
    """Subjects of one sex. ``measurements[id]`` holds the seven values in metres."""

    sex: str
    subjects: tuple[Subject, ...]
    measurements: dict = field(default_factory=dict)
    meta: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.subjects)

    def __iter__(self):
        return iter(self.subjects)

    def split(self, name: str) -> list[Subject]:
        """Subjects of split ``name`` ("train", "val" or "test")."""
        if name not in SPLITS:
            raise InvalidInputError(f"unknown split {name!r} (use {', '.join(SPLITS)})")
        return [s for s in self.subjects if s.split == name]

    def by_id(self, sid: str) -> Subject:
        for s in self.subjects:
            if s.id == sid:
                return s
        raise KeyError(sid)

    def samples(self, subjects: Iterable[Subject] | None = None) -> np.ndarray:
        """(n, 37143, 3) network samples of ``subjects`` (default: all)."""
        return np.stack([s.layers.sample() for s in (subjects or self.subjects)])

    # persistence -----------------------------------------------------------------------
    def save(self, out_dir: str | os.PathLike, template: Template, fmt: str = "ply") -> Path:
        """Write ``<id>_skin.<fmt>``, ``<id>_wrap.<fmt>`` per subject and population.json."""
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        for s in self.subjects:
            write_mesh(out / f"{s.id}_skin.{fmt}", s.layers.skin, template.skin_faces)
            write_mesh(out / f"{s.id}_wrap.{fmt}", s.layers.wrap, template.wrap_faces)
        doc = {
            "sex": self.sex,
            "template_hash": template.hash,
            "meta": self.meta,
            "subjects": [{"id": s.id, "split": s.split, "params": s.params,
                          "measurements": self.measurements.get(s.id, {})}
                         for s in self.subjects],
        }
        write_text_atomic(out / "population.json", json.dumps(doc, indent=1))
        return out


@dataclass(frozen=True)
class FolderReport:
    """What :func:`load_folder` found: ``rejected`` maps a file name to the reason."""

    loaded: tuple[str, ...]
    rejected: dict


def _find(folder: Path, sid: str, kind: str) -> Path | None:
    for suf in MESH_SUFFIXES:
        p = folder / f"{sid}_{kind}{suf}"
        if p.is_file():
            return p
    return None


def load_folder(folder: str | os.PathLike, template: Template, sex: str | None = None,
                seed: int = 0) -> tuple[Population, FolderReport]:
    """Load registered pairs ``<id>_skin.{off,obj,ply}`` + ``<id>_wrap.{...}`` (cut or full wrap).

    Every file is validated (vertex count, triangulation, NaNs, units, wrap inside skin); bad
    ones are reported by name in the :class:`FolderReport` and skipped, the others load. A
    ``population.json`` beside them (as written by :meth:`Population.save`) supplies sex,
    splits, parameters; otherwise ``sex`` must be given and splits are drawn with ``seed``.
    """
    from .transfer import check_pair

    folder = Path(folder)
    if not folder.is_dir():
        raise InvalidInputError(f"population folder {folder} not found")
    doc = {}
    if (folder / "population.json").is_file():
        try:
            doc = json.loads((folder / "population.json").read_text())
        except json.JSONDecodeError as exc:
            raise InvalidInputError(f"{folder / 'population.json'}: not valid JSON ({exc})") from None
    sex = sex or doc.get("sex")
    if sex not in SEXES:
        raise InvalidInputError(f"{folder}: sex unknown (pass --sex male|female)")
    ids = sorted({p.name.rsplit("_skin", 1)[0] for p in folder.iterdir()
                  if p.suffix.lower() in MESH_SUFFIXES and p.stem.endswith("_skin")})
    rejected: dict[str, str] = {}
    layers: dict[str, Layers] = {}
    for sid in ids:
        skin_path, wrap_path = _find(folder, sid, "skin"), _find(folder, sid, "wrap")
        if wrap_path is None:
            rejected[skin_path.name] = "no matching _wrap file"
            continue
        try:
            skin = load_skin(skin_path, template)
        except TailorMeError as exc:
            rejected[skin_path.name] = str(exc)
            continue
        try:
            ly = Layers(load_wrap(wrap_path, template), skin)
            check_pair(template, ly, wrap_path.name)
        except TailorMeError as exc:
            rejected[wrap_path.name] = str(exc)
            continue
        layers[sid] = ly
    info = {s["id"]: s for s in doc.get("subjects", [])}
    good = list(layers)
    splits = assign_splits(good, seed)
    subjects = tuple(
        Subject(sid, sex, layers[sid], dict(info.get(sid, {}).get("params", {})),
                info.get(sid, {}).get("split", splits[sid]))
        for sid in good)
    meas = {sid: info[sid]["measurements"] for sid in good
            if sid in info and info[sid].get("measurements")}
    pop = Population(sex, subjects, meas, dict(doc.get("meta", {})))
    return pop, FolderReport(tuple(good), rejected)


# --------------------------------------------------------------------------------------------
# statistics of a population

#: Body density used for mass and BMI, kg/m^3 (Anny's Anthropometry uses 980).
BODY_DENSITY = 980.0


def body_volume(skins: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(B,) enclosed volume of closed (B, n, 3) skins, m^3 (divergence theorem)."""
    from ..mesh.geometry import enclosed_volume

    return enclosed_volume(skins, faces)


def stature_stats(skins: np.ndarray, template: Template) -> dict[str, np.ndarray]:
    """Stature (m), mass (kg, density 980) and BMI of (B, 23752, 3) skins."""
    s = np.asarray(skins)
    height = np.ptp(s[:, :, 1], axis=1)
    mass = body_volume(s, template.skin_faces) * BODY_DENSITY
    return {"stature": height, "mass": mass, "bmi": mass / height ** 2}


def population_values(pop: Population, template: Template) -> dict[str, np.ndarray]:
    """(n,) stature, mass, BMI, waist-to-height ratio and the seven measurements per subject."""
    from ..core.measure import measure_batch

    skins = np.stack([s.layers.skin for s in pop])
    wraps = np.stack([s.layers.wrap for s in pop])
    values = dict(stature_stats(skins, template))
    values.update(measure_batch(wraps, skins, template))
    values["waist_to_height"] = values["waist"] / values["stature"]
    return values


def describe(pop: Population, template: Template, values: dict | None = None) -> dict:
    """Mean, sd, min, max of :func:`population_values` (metres, kg) and split sizes; pass
    ``values`` if already computed."""
    values = population_values(pop, template) if values is None else values

    def stats(v):
        v = np.asarray(v, dtype=np.float64)
        return {"mean": float(v.mean()), "sd": float(v.std(ddof=1)) if len(v) > 1 else 0.0,
                "min": float(v.min()), "max": float(v.max())}

    out = {"sex": pop.sex, "n": len(pop),
           "splits": {name: len(pop.split(name)) for name in SPLITS},
           "all": {k: stats(v) for k, v in values.items()}}
    return out


def summary_figure(pop: Population, template: Template, path: str | os.PathLike,
                   values: dict | None = None) -> Path:
    """PNG with histograms of stature, BMI, WHtR and the seven measurements (mm)."""
    from matplotlib.figure import Figure

    from ..core.io import atomic_path

    values = population_values(pop, template) if values is None else values
    names = ["stature", "bmi", "waist_to_height", "torso_length", "arm_length", "leg_length",
             "chest", "waist", "abdomen", "hip"]
    fig = Figure(figsize=(15, 6), dpi=100)
    for k, name in enumerate(names):
        ax = fig.add_subplot(2, 5, k + 1)
        v = np.asarray(values[name])
        scale, unit = (1000.0, "mm") if name not in ("bmi", "waist_to_height") else (1.0, "")
        ax.hist(v * scale, bins=20, color="#8a7fb0")
        digits = 3 if name == "waist_to_height" else 1
        ax.set_title(f"{name}\n{np.mean(v) * scale:.{digits}f} +- {np.std(v) * scale:.{digits}f}"
                     f" {unit}", fontsize=9)
        ax.tick_params(labelsize=7)
    fig.suptitle(f"{pop.sex} population, n = {len(pop)}")
    fig.tight_layout()
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    return path
