"""Populations of (skeleton wrap, skin) pairs: the training data of the model (paper section 3).

A :class:`Population` is a list of :class:`Subject` of one sex with their :class:`Layers`, the
parameters that generated them (if any) and their measurements. Sources share this interface:
the open Anny population (:mod:`tailorme.population.anny`) and folders of user-provided
registered pairs (:func:`load_folder`).

Splits (paper 6.1). The model trains on the Cartesian product of skeletons x soft tissues, so a
split of a subjects has a^2 samples. The paper's 8:1:1 ratio of *samples* means subject counts
a : b : c = sqrt(8) : 1 : 1 (776 male subjects -> 456 / 160 / 160). Splits are by subject, so
no subject's skeleton or tissue crosses splits.

Folders. A population folder holds ``<id>_skin.<fmt>`` and ``<id>_wrap.<fmt>`` per subject and
the manifest ``population.json`` (:data:`FOLDER_FORMAT`). A generated population also records
its *recipe* (what made it: generator version, sex, n, seed, template; see
:mod:`tailorme.population.anny`), so it can be rebuilt anywhere. :class:`PopulationFolder` builds
a folder subject batch by subject batch: every file is written atomically, meshes before the
manifest that lists them, and the manifest says ``"complete": false`` until the last subject is
in, so a build killed at any moment resumes where it stopped and an unfinished folder never
loads as a population (:func:`load_folder` refuses it with one line).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Iterable

import numpy as np

from ..core.sex import Sex
from ..cache import input_key
from ..errors import InvalidInputError, TailorMeError
from ..core.io import MESH_SUFFIXES, write_mesh, write_text_atomic
from ..core.layers import Layers
from ..core.meshio import load_skin, load_wrap
from ..core.template import Template

SPLITS = ("train", "val", "test")
#: The recipe of a combined population (:func:`combine`): its parts' recipes, in order.
MIX_RECIPE = "tailorme-mix/1"
#: The manifest of a population folder and its format name.
MANIFEST = "population.json"
FOLDER_FORMAT = "tailorme-population/1"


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
        """Write ``<id>_skin.<fmt>``, ``<id>_wrap.<fmt>`` per subject, then population.json."""
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        for s in self.subjects:
            _write_pair(out, s, template, fmt)
        doc = {"format": FOLDER_FORMAT, "complete": True, "n": len(self), "sex": self.sex,
               "template_hash": template.hash, "mesh_format": fmt, "meta": self.meta,
               "subjects": [_record(s, self.measurements.get(s.id, {})) for s in self.subjects]}
        if "recipe" in self.meta:
            doc.update(recipe=self.meta["recipe"], recipe_hash=recipe_hash(self.meta["recipe"]))
        write_text_atomic(out / MANIFEST, json.dumps(doc, indent=1))
        return out


def combine(populations: list[Population]) -> Population:
    """One population of several of one sex: training on their union (a shipped model's
    population beside a wider one, so that fine-tuning widens it without forgetting it). Each
    subject keeps its split; when two parts share an id every id is prefixed by its part's
    position (``0-f0000``, ``1-f0000``). When every part has a recipe the union's recipe is
    :data:`MIX_RECIPE` with the parts' recipes, so it can be rebuilt like any generated one."""
    if not populations:
        raise InvalidInputError("no population to combine")
    if len(populations) == 1:
        return populations[0]
    sexes = sorted({p.sex for p in populations})
    if len(sexes) > 1:
        raise InvalidInputError(f"populations of both sexes ({', '.join(sexes)}) cannot train "
                                f"one model")
    ids = [s.id for p in populations for s in p]
    clash = len(set(ids)) < len(ids)
    subjects, meas = [], {}
    for i, p in enumerate(populations):
        for s in p:
            sid = f"{i}-{s.id}" if clash else s.id
            subjects.append(replace(s, id=sid))
            if s.id in p.measurements:
                meas[sid] = p.measurements[s.id]
    recipes = [p.meta.get("recipe") for p in populations]
    meta = {"source": "mix", "parts": [{k: v for k, v in p.meta.items() if k != "recipe"}
                                       for p in populations]}
    if all(recipes):
        meta["recipe"] = {"recipe": MIX_RECIPE, "parts": recipes}
    return Population(sexes[0], tuple(subjects), meas, meta)


def _write_pair(folder: Path, s: Subject, template: Template, fmt: str) -> None:
    write_mesh(folder / f"{s.id}_skin.{fmt}", s.layers.skin, template.skin_faces)
    write_mesh(folder / f"{s.id}_wrap.{fmt}", s.layers.wrap, template.wrap_faces)


def _record(s: Subject, measurements: dict, **notes) -> dict:
    return {"id": s.id, "split": s.split, "params": s.params, "measurements": measurements,
            **notes}


# --------------------------------------------------------------------------------------------
# recipes and crash-safe folder builds


def recipe_hash(recipe: dict) -> str:
    """20 hex digits naming ``recipe`` (its canonical JSON): the key of its cache folder."""
    return input_key(json.dumps(recipe, sort_keys=True))


def recipe_text(recipe: dict | None) -> str:
    """A recipe in a few words, for messages: ``anny-population/1 female n=200 seed=0``; a
    :data:`MIX_RECIPE` as its parts joined by `` + ``."""
    if not recipe:
        return "a population without a recipe"
    if recipe.get("recipe") == MIX_RECIPE:
        return " + ".join(recipe_text(p) for p in recipe.get("parts", ()))
    sampling = f" {recipe['sampling']}" if recipe.get("sampling") else ""
    return (f"{recipe.get('recipe')}{sampling} {recipe.get('sex')} n={recipe.get('n')} "
            f"seed={recipe.get('seed')}")


def _recipe_change(old: dict | None, new: dict) -> str:
    if not isinstance(old, dict):
        return "holds a population without a recipe"
    diff = [f"{k} {old.get(k)} -> {new.get(k)}" for k in sorted(set(old) | set(new))
            if old.get(k) != new.get(k)]
    return f"holds {recipe_text(old)}, another recipe ({', '.join(diff)})"


def _leftovers(folder: Path) -> list[Path]:
    """Temporary files of atomic writes cut short by a kill (``.<name>.<random>.tmp``)."""
    return [p for p in folder.iterdir() if p.name.startswith(".") and p.name.endswith(".tmp")]


def _read_manifest(folder: Path) -> dict | None:
    path = folder / MANIFEST
    if not path.is_file():
        return None
    try:
        doc = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InvalidInputError(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(doc, dict):
        raise InvalidInputError(f"{path}: not a population manifest")
    return doc


class PopulationFolder:
    """A population folder built batch by batch (the CLI's ``population build`` and the cache
    of rebuilt training populations); see the module docstring for the crash-safety rules."""

    def __init__(self, folder: Path, doc: dict, template: Template):
        self.folder, self.doc, self.template = folder, doc, template

    @classmethod
    def open(cls, folder: str | os.PathLike, recipe: dict, template: Template,
             fmt: str = "ply") -> "PopulationFolder":
        """Start a build of ``recipe`` in ``folder`` (missing or empty) or resume the one there.

        A folder holding anything else (other files, a population of another recipe, another
        mesh format) is refused with one line before anything is written."""
        folder = Path(folder)
        if folder.exists() and not folder.is_dir():
            raise InvalidInputError(f"{folder}: exists and is not a folder")
        doc = _read_manifest(folder) if folder.is_dir() else None
        key = recipe_hash(recipe)
        if doc is None:
            if folder.is_dir() and set(folder.iterdir()) - set(_leftovers(folder)):
                raise InvalidInputError(f"{folder}: not empty and not a population; use a new "
                                        "or empty folder")
            doc = {"format": FOLDER_FORMAT, "complete": False, "n": int(recipe["n"]),
                   "sex": recipe["sex"], "template_hash": template.hash, "mesh_format": fmt,
                   "recipe": recipe, "recipe_hash": key, "meta": {}, "subjects": []}
        elif doc.get("recipe_hash") != key:
            raise InvalidInputError(f"{folder}: {_recipe_change(doc.get('recipe'), recipe)}; "
                                    "use a new or empty folder")
        elif doc.get("mesh_format") != fmt:
            raise InvalidInputError(f"{folder}: was built with --format "
                                    f"{doc.get('mesh_format')}, not {fmt}")
        try:
            folder.mkdir(parents=True, exist_ok=True)
            for p in _leftovers(folder):
                p.unlink(missing_ok=True)
            out = cls(folder, doc, template)
            out._write()
        except OSError as exc:
            raise InvalidInputError(f"{folder}: cannot write ({exc.strerror or exc})") from None
        return out

    @property
    def done(self) -> set[str]:
        """Ids of the subjects in the folder (their files are written)."""
        return {r["id"] for r in self.doc["subjects"]}

    @property
    def complete(self) -> bool:
        return bool(self.doc.get("complete"))

    def _write(self) -> None:
        write_text_atomic(self.folder / MANIFEST, json.dumps(self.doc, indent=1))

    def add(self, subjects: list[Subject], measurements: dict, notes: dict | None = None) -> None:
        """Write the subjects' meshes, then list them in the manifest (``notes[id]``: extra
        per-subject fields, e.g. which layer was corrected)."""
        fmt = self.doc["mesh_format"]
        for s in subjects:
            _write_pair(self.folder, s, self.template, fmt)
        recs = {r["id"]: r for r in self.doc["subjects"]}
        for s in subjects:
            recs[s.id] = _record(s, measurements.get(s.id, {}), **(notes or {}).get(s.id, {}))
        self.doc["subjects"] = [recs[k] for k in sorted(recs)]
        self._write()

    def finish(self, meta: dict) -> None:
        """Mark the folder complete (every subject of the recipe is in) with ``meta``."""
        if len(self.done) != self.doc["n"]:
            raise TailorMeError(f"{self.folder}: {len(self.done)} of {self.doc['n']} subjects "
                                "built, cannot finish")
        self.doc.update(complete=True, meta=dict(meta, recipe=self.doc["recipe"]))
        self._write()

    def load(self, ids: Iterable[str] | None = None) -> Population:
        """The listed subjects ``ids`` (default: all) read back from their (checked) files."""
        recs = {r["id"]: r for r in self.doc["subjects"]}
        ids = sorted(recs) if ids is None else list(ids)
        missing = [i for i in ids if i not in recs]
        if missing:
            raise TailorMeError(f"{self.folder}: subjects {', '.join(missing[:5])} not built")
        subjects, meas = [], {}
        for sid in ids:
            layers, why = _load_pair(self.folder, sid, self.template)
            if layers is None:
                raise TailorMeError(f"{self.folder}: {why}; delete the folder to rebuild it")
            r = recs[sid]
            subjects.append(Subject(sid, self.doc["sex"], layers, dict(r.get("params", {})),
                                    r["split"]))
            meas[sid] = r.get("measurements", {})
        meta = dict(self.doc.get("meta", {}), recipe=self.doc["recipe"])
        return Population(self.doc["sex"], tuple(subjects), meas, meta)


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


def _load_pair(folder: Path, sid: str, template: Template) -> tuple[Layers | None, dict]:
    """Subject ``sid``'s checked layers, or None and ``{file name: reason}``."""
    from .transfer import check_pair

    skin_path, wrap_path = _find(folder, sid, "skin"), _find(folder, sid, "wrap")
    if skin_path is None:
        return None, {f"{sid}_skin": "file missing"}
    if wrap_path is None:
        return None, {skin_path.name: "no matching _wrap file"}
    try:
        skin = load_skin(skin_path, template)
    except TailorMeError as exc:
        return None, {skin_path.name: str(exc)}
    try:
        ly = Layers(load_wrap(wrap_path, template), skin)
        check_pair(template, ly, wrap_path.name)
    except TailorMeError as exc:
        return None, {wrap_path.name: str(exc)}
    return ly, {}


def load_folder(folder: str | os.PathLike, template: Template, sex: str | None = None,
                seed: int = 0) -> tuple[Population, FolderReport]:
    """Load registered pairs ``<id>_skin.{off,obj,ply}`` + ``<id>_wrap.{...}`` (cut or full wrap).

    Every file is validated (vertex count, triangulation, NaNs, units, wrap inside skin); bad
    ones are reported by name in the :class:`FolderReport` and skipped, the others load. A
    ``population.json`` beside them (as written by :meth:`Population.save` or
    :class:`PopulationFolder`) supplies sex, splits, parameters and the subject list (an
    unfinished build is refused); otherwise ``sex`` must be given and splits are drawn with
    ``seed``.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise InvalidInputError(f"population folder {folder} not found")
    doc = _read_manifest(folder) or {}
    if doc.get("complete") is False:
        raise InvalidInputError(
            f"{folder}: unfinished population build ({len(doc.get('subjects', []))} of "
            f"{doc.get('n')} subjects); rerun the same `tailorme population build` to finish it")
    sex = sex or doc.get("sex")
    if sex is None:
        raise InvalidInputError(f"{folder}: sex unknown (pass --sex male|female)")
    sex = Sex.parse(sex).value
    # the pairs found, and those the manifest lists (reported if their files are missing)
    ids = sorted({p.name.rsplit("_skin", 1)[0] for p in folder.iterdir()
                  if p.suffix.lower() in MESH_SUFFIXES and p.stem.endswith("_skin")}
                 | {r["id"] for r in doc.get("subjects", []) if "id" in r})
    rejected: dict[str, str] = {}
    layers: dict[str, Layers] = {}
    for sid in ids:
        ly, why = _load_pair(folder, sid, template)
        if ly is None:
            rejected.update(why)
        else:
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
    meta = dict(doc.get("meta", {}))
    if "recipe" in doc:
        meta["recipe"] = doc["recipe"]
    pop = Population(sex, subjects, meas, meta)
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
