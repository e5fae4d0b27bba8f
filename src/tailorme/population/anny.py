"""The open population: skeleton/skin pairs of adults generated from the Anny body model.

CAESAR and InsideHumans are not open, so tailorme draws its default training population from
Anny (PyPI ``anny``: Apache-2.0 code, CC0 MakeHuman assets). Because we generate the bodies we
know which shape factors belong to the skeleton and which to the soft tissue.

Parameters of a subject (:func:`sample_parameters`), split in two groups:

* skeletal: sex, age (years 18-65 through Anny's calibrated age map), height, proportions, and
  the local changes of limb lengths and frame widths (:data:`SKELETAL_CHANGES`);
* soft tissue: weight, muscle, and the girth, fat and volume local changes
  (:data:`SOFT_CHANGES`).

Height, weight, muscle and proportions follow Anny's WHO-calibrated conditional Beta
distributions for the sex and age; local changes are N(0, sd) clipped to +-2 sd, mirrored
left/right. Soft-tissue values are bounded below by the *lean* values (:data:`LEAN`).

That is sampling recipe ``open-v1`` (the default; recipes keep the keys, and so the hashes,
they had before recipes had a ``sampling`` field). Recipe ``real-v2``
(:mod:`tailorme.population.calibrate`, ``tailorme population build --recipe real-v2``) draws
ANSUR II-calibrated adults with tails, every regional local change and a standing pose per
subject (:mod:`tailorme.population.pose`, part of the skeletal parameters: the lean body, and
so the wrap, carries it).

Layers of a subject (:class:`AnnyPopulation`):

* skin: Anny(skeletal, soft) posed to the template's A-pose and mapped into template topology
  by the one-time correspondence (:mod:`tailorme.population.correspondence`);
* skeleton wrap: from the skeletal parameters only. The mean wrap is carried by the
  triharmonic space warp (:mod:`tailorme.mesh.rbf`) that takes the registered reference body to the
  *reference body* of the subject (its skeletal parameters with average soft tissue), then
  pushed inside the subject's *lean body* (its skeletal parameters with the lean soft tissue)
  by the collision resolver of paper section 5.2 (:mod:`tailorme.core.collision`), so that it lies
  at least min(2.5 mm, the mean's gap) beneath every skin the soft tissue can produce. Equal
  skeletal parameters therefore give identical wraps.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..core.sex import Sex
from ..mesh.geometry import vertex_normals
from ..core.layers import Layers
from ..core.template import Template

#: Local changes that move bones (limb lengths, torso length, frame widths).
SKELETAL_CHANGES = {
    "measure-upperarm-length-incr": 0.35, "measure-lowerarm-length-incr": 0.35,
    "measure-upperleg-height-incr": 0.35, "measure-lowerleg-height-incr": 0.35,
    "measure-neck-height-incr": 0.3, "measure-napetowaist-dist-incr": 0.35,
    "measure-waisttohip-dist-incr": 0.3, "measure-shoulder-dist-incr": 0.35,
    "hip-scale-horiz-incr": 0.25,
}
#: Local changes of the soft tissue (girths, fat, volumes); ``l-``/``r-`` pairs share a value.
SOFT_CHANGES = {
    "measure-bust-circ-incr": 0.3, "measure-underbust-circ-incr": 0.3,
    "measure-waist-circ-incr": 0.35, "measure-hips-circ-incr": 0.3,
    "measure-neck-circ-incr": 0.25, "measure-upperarm-circ-incr": 0.3,
    "measure-thigh-circ-incr": 0.3, "measure-calf-circ-incr": 0.25,
    "upperarm-fat-incr": 0.3, "upperleg-fat-incr": 0.3, "lowerleg-fat-incr": 0.25,
    "stomach-pregnant-incr": 0.25, "buttocks-volume-incr": 0.3,
}
_SIDED = ("upperarm-fat-incr", "upperleg-fat-incr", "lowerleg-fat-incr")
#: Average soft tissue (Anny's defaults; the registered reference body has it).
REFERENCE = {"weight": 0.5, "muscle": 0.5}
#: Lean soft tissue: lower bound of every sampled soft-tissue value.
LEAN = {"weight": 0.15, "muscle": 0.1}
#: Shift of Anny's height phenotype per sex, so that stature means match adult populations
#: (measured on the mapped skins: Anny alone gives about 1.81 m male and 1.61 m female), and the factor
#: that narrows its spread about the mean: the limb- and torso-length local changes add their
#: own stature variance on top (target SD 5-9 cm).
HEIGHT_SHIFT = {"male": -0.05, "female": 0.015}
HEIGHT_SPREAD = 0.8


#: Names the generation algorithm in recipes; bump it when a change alters the bodies made.
RECIPE = "anny-population/1"


def anny_version() -> str | None:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("anny")
    except PackageNotFoundError:
        return None


@dataclass(frozen=True)
class PopulationConfig:
    """How to draw a population: ``n`` adults of ``sex``, deterministic for ``seed``.

    Subjects are made in blocks of ``batch`` consecutive indices (the blocks fix which bodies
    share an Anny batch, so a resumed build repeats the uninterrupted one bit for bit)."""

    sex: str = "female"
    n: int = 200
    seed: int = 0
    age_years: tuple[float, float] = (18.0, 65.0)
    local_change_scale: float = 1.0
    batch: int = 32
    #: sampling recipe: "open-v1" (Anny's own distributions, the default), "real-v2"
    #: (calibrated to ANSUR II, tails, shape variety, poses: :mod:`.calibrate`) or
    #: "real-v2-standing" (real-v2's people in the standing pose)
    sampling: str = "open-v1"

    def recipe(self, template: Template) -> dict:
        """What makes this population anywhere: the generator version (:data:`RECIPE`), the
        settings, the Anny version and the template hash (JSON-ready)."""
        return {"recipe": RECIPE, "sex": str(self.sex), "n": int(self.n),
                "seed": int(self.seed), "age_years": [float(a) for a in self.age_years],
                "local_change_scale": float(self.local_change_scale),
                "batch": int(self.batch), "anny_version": anny_version(),
                "template_hash": template.hash,
                # open-v1 recipes keep their keys (and hashes) from before the field
                **({} if self.sampling == "open-v1" else {"sampling": str(self.sampling)})}

    @classmethod
    def from_recipe(cls, recipe: dict, template: Template) -> "PopulationConfig":
        """The config of ``recipe``; refuses a recipe of another generator or template (the
        Anny version may differ: the population is then rebuilt with the installed one)."""
        from ..errors import InvalidInputError

        if not isinstance(recipe, dict) or recipe.get("recipe") != RECIPE:
            got = recipe.get("recipe") if isinstance(recipe, dict) else recipe
            raise InvalidInputError(f"population recipe {got!r} cannot be rebuilt by this "
                                    f"version (it makes {RECIPE!r})")
        if recipe.get("template_hash") != template.hash:
            raise InvalidInputError(f"population recipe made for template "
                                    f"{str(recipe.get('template_hash'))[:12]}, the loaded "
                                    f"template is {template.hash[:12]}")
        try:
            return cls(sex=str(recipe["sex"]), n=int(recipe["n"]), seed=int(recipe["seed"]),
                       age_years=tuple(float(a) for a in recipe["age_years"]),
                       local_change_scale=float(recipe["local_change_scale"]),
                       batch=int(recipe["batch"]),
                       sampling=str(recipe.get("sampling", "open-v1")))
        except (KeyError, TypeError, ValueError) as exc:
            raise InvalidInputError(f"population recipe is incomplete ({exc})") from None

    def ids(self) -> list[str]:
        """Subject ids, ``f0000``, ``f0001``, ... (``m`` for male)."""
        return [f"{self.sex[0]}{k:04d}" for k in range(self.n)]


def anny_local_changes(changes: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Expand the symmetric names of :data:`SOFT_CHANGES` into Anny's ``l-``/``r-`` labels."""
    out = {}
    for k, v in changes.items():
        if k in _SIDED:
            out[f"l-{k}"] = v
            out[f"r-{k}"] = v
        else:
            out[k] = v
    return out


def sample_parameters(config: PopulationConfig) -> dict[str, dict[str, np.ndarray]]:
    """Draw ``config.n`` subjects' parameters.

    Subject k's parameters depend only on (``config.seed``, k): each subject has its own
    random stream, and the Beta phenotypes are drawn by inverse CDF from its uniforms, so a
    population of 4 is the first 4 of a population of 200. Returns
    ``{"skeletal": {name: (n,)}, "soft": {name: (n,)}}`` with phenotypes (``gender``, ``age``,
    ``height``, ``proportions`` / ``weight``, ``muscle``), ``age_years``, and local changes by
    their labels.
    """
    import torch
    from scipy.stats import beta as beta_dist

    from .correspondence import anny_model

    Sex.parse(config.sex)
    if config.sampling != "open-v1":
        from .calibrate import RECIPES, STANDING, sample_real_v2

        if config.sampling not in RECIPES:
            raise ValueError(f"unknown sampling recipe {config.sampling!r} (use {RECIPES})")
        return sample_real_v2(config.sex, config.n, config.seed, config.local_change_scale,
                              standing=config.sampling == STANDING)
    model = anny_model(config.sex)  # imports Anny (anny_import)
    from anny.shape_distribution import SimpleShapeDistribution

    dist = SimpleShapeDistribution(model)
    n, s = config.n, config.local_change_scale
    pheno = ("height", "weight", "muscle", "proportions")
    streams = [np.random.default_rng([config.seed, k]) for k in range(n)]
    years = np.array([r.uniform(*config.age_years) for r in streams])
    u = np.array([r.uniform(size=len(pheno)) for r in streams])  # (n, 4)

    def draw(table):
        z = np.array([r.normal(size=len(table)) for r in streams]).reshape(n, len(table))
        return {k: np.clip(z[:, c] * sd * s, -2 * sd * s, 2 * sd * s)
                for c, (k, sd) in enumerate(table.items())}

    skel_changes, soft_changes = draw(SKELETAL_CHANGES), draw(SOFT_CHANGES)
    with torch.no_grad():
        age = dist.morphological_age_mapping.morphological_to_anny_age(
            torch.tensor(years, dtype=model.dtype))
        pre = "boys" if config.sex == "male" else "girls"
        ph = {}
        for c, k in enumerate(pheno):
            cond = getattr(dist, f"{pre}_conditional_{k}_distribution")
            a, b = (t.double().numpy() for t in cond.get_distribution_params(age))
            ph[k] = beta_dist.ppf(u[:, c], a, b)
            if k == "height":  # narrow the spread about the distribution's mean, then shift
                mean = a / (a + b)
                ph[k] = np.clip(mean + HEIGHT_SPREAD * (ph[k] - mean) + HEIGHT_SHIFT[config.sex],
                                0.0, 1.0)
    skeletal = {"gender": np.full(n, 0.0 if config.sex == "male" else 1.0),
                "age": age.double().numpy(), "age_years": years,
                "height": ph["height"], "proportions": ph["proportions"], **skel_changes}
    soft = {"weight": np.maximum(ph["weight"], LEAN["weight"]),
            "muscle": np.maximum(ph["muscle"], LEAN["muscle"]), **soft_changes}
    return {"skeletal": skeletal, "soft": soft}


def lean_soft(n: int, scale: float = 1.0) -> dict[str, np.ndarray]:
    """Soft-tissue parameters of the lean body (lower bound of every sample)."""
    out = {k: np.full(n, v) for k, v in LEAN.items()}
    out.update({k: np.full(n, -2 * sd * scale) for k, sd in SOFT_CHANGES.items()})
    return out


def reference_soft(n: int) -> dict[str, np.ndarray]:
    """Average soft tissue: Anny defaults, no soft local changes."""
    out = {k: np.full(n, v) for k, v in REFERENCE.items()}
    out.update({k: np.zeros(n) for k in SOFT_CHANGES})
    return out


def take(params: dict[str, np.ndarray], idx) -> dict[str, np.ndarray]:
    """Rows ``idx`` of a parameter table."""
    return {k: np.asarray(v)[idx] for k, v in params.items()}


#: Soft-tissue variants whose per-vertex inner envelope (posed on the lean skeleton) bounds
#: every subject's skin from inside: Anny's weight, muscle and local-change blendshapes are not
#: all monotone outwards, so the lean body alone is not an inner bound.
ENVELOPE = ({}, {"local": 2.0}, {"weight": 1.0}, {"muscle": 1.0})


def _soft_variant(n: int, variant: dict) -> dict[str, np.ndarray]:
    out = lean_soft(n)
    for k in ("weight", "muscle"):
        if k in variant:
            out[k] = np.full(n, variant[k])
    if "local" in variant:
        out.update({k: np.full(n, variant["local"] * sd) for k, sd in SOFT_CHANGES.items()})
    return out


@dataclass
class AnnyPopulation:
    """Generator of (skeleton wrap, skin) pairs from Anny parameters for one sex.

    Every body is posed *onto the lean skeleton* of its skeletal parameters: Anny moves its
    joints with weight and muscle (heavier thighs spread the legs), which is posture, not
    skeleton, so each subject's rest mesh is skinned with the transforms that take its own rest
    bones to the posed bones of its lean body. Heavy operators (Anny, correspondence, RBF
    factorisation and its basis at the mean wrap, collision resolver) are built once.
    """

    template: Template
    sex: str
    n_centres: int = 1500
    margin: float = 0.0025
    resolve_mode: str = "viewer"
    _state: dict = field(default_factory=dict, repr=False)

    def __post_init__(self):
        from ..core.collision import CollisionResolver
        from .correspondence import anny_model, correspondence
        from ..mesh.geometry import vertex_normals
        from ..mesh.rbf import fps_warp

        t = self.template
        self.corr = correspondence(t, self.sex)
        self.model = anny_model(local_changes="default")
        self.bone_labels = list(self.model.bone_labels)
        # warp from the template mean (where the mean wrap fits) to each lean body; centres
        # dense on the body (where the wrap is), sparse in E to keep the warp smooth there
        body = np.setdiff1d(np.arange(t.n_skin), t.excluded)
        n_body = int(self.n_centres * 0.85)
        self.centres, self.warp = fps_warp(t.mean_skin, [(body, n_body),
                                                         (t.excluded, self.n_centres - n_body)])
        self.basis = self.warp.basis(t.mean_wrap)
        # clearance per wrap vertex: min(margin, the mean's own gap along the wrap normal)
        n_w = vertex_normals(t.mean_wrap, t.wrap_faces)
        gap = np.einsum("ij,ij->i", t.mean_skin[t.cut_to_full] - t.mean_wrap, n_w)
        self.clearance = np.clip(gap, 0.0, self.margin)
        self.skin_clearance = np.zeros(t.n_skin)
        self.skin_clearance[t.cut_to_full] = self.clearance
        # resolved against skins moved inwards by the clearance, with a small margin of its own
        self.resolver = CollisionResolver(t, margin=0.0005, mode=self.resolve_mode,
                                          max_outer=12)
        # the rare per-subject corrections: the paper's weighting, full iteration budget; the
        # armpit band is not special in generated data (w_lock=1)
        self.final_resolver = CollisionResolver(t, margin=0.0005, w_lock=1.0)
        self.skin_resolver = CollisionResolver(t, w_lock=1.0)

    # Anny ------------------------------------------------------------------------------------
    def _anny(self, skeletal: dict, soft: dict) -> dict:
        import torch

        from .correspondence import posed
        from .pose import subject_pose

        both = {**skeletal, **soft}
        ph = {k: np.asarray(both[k], dtype=np.float64)
              for k in ("gender", "age", "height", "proportions", "weight", "muscle")}
        local = anny_local_changes({k: v for k, v in both.items()
                                    if k in SKELETAL_CHANGES or k in SOFT_CHANGES
                                    or k in self.model.local_change_labels})
        n = len(ph["height"])
        pose = subject_pose(self.template, self.sex, self.model, skeletal, n)  # real-v2 poses
        with torch.no_grad():
            return posed(self.model, ph, pose, local, batch=n, outputs=True)

    def _on_bones(self, out: dict, bones) -> np.ndarray:
        """Linear blend skinning of ``out``'s rest mesh onto posed ``bones`` (B, 104, 4, 4),
        mapped to (B, 23752, 3) template skins."""
        import torch

        from .correspondence import to_template

        m = self.model
        with torch.no_grad():
            tr = bones @ torch.linalg.inv(out["rest_bone_poses"])  # (B, 104, 4, 4)
            tv = (m.vertex_bone_weights[None, :, :, None, None]
                  * tr[:, m.vertex_bone_indices]).sum(2)
            v = out["rest_vertices"]
            posed = (tv[..., :3, :3] @ v[..., None])[..., 0] + tv[..., :3, 3]
        return to_template(self.corr, posed.numpy()).astype(np.float64)

    def _lean(self, skeletal: dict) -> dict:
        """Anny output of the lean body (memoised for the last skeletal table, by content)."""
        import hashlib

        key = hashlib.sha1(b"".join(np.ascontiguousarray(skeletal[k], dtype=np.float64).tobytes()
                                    for k in sorted(skeletal))).hexdigest()
        if self._state.get("lean_key") != key:
            n = len(skeletal["height"])
            self._state.update(lean_key=key, lean=self._anny(skeletal, lean_soft(n)))
        return self._state["lean"]

    def skins(self, skeletal: dict, soft: dict, return_joints: bool = False):
        """(B, 23752, 3) skins (and (B, 104, 3) joints of the lean skeleton, template frame)."""
        from .correspondence import placement_map

        lean = self._lean(skeletal)
        skins = self._on_bones(self._anny(skeletal, soft), lean["bone_poses"])
        if not return_joints:
            return skins
        r, t0 = placement_map(self.corr, True)
        return skins, lean["bone_poses"][..., :3, 3].numpy().astype(np.float64) @ r + t0

    def inner_envelope(self, skeletal: dict) -> np.ndarray:
        """(B, 23752, 3) per-vertex innermost of the :data:`ENVELOPE` bodies, moved inwards by
        the clearance: every skin of these skeletal parameters should lie outside it."""
        from ..mesh.geometry import vertex_normals

        n = len(skeletal["height"])
        bones = self._lean(skeletal)["bone_poses"]
        bodies = [self._on_bones(self._anny(skeletal, _soft_variant(n, v)), bones)
                  for v in ENVELOPE]
        out = np.empty_like(bodies[0])
        for b in range(n):
            nrm = vertex_normals(bodies[0][b], self.template.skin_faces)
            off = np.min([np.einsum("ij,ij->i", x[b] - bodies[0][b], nrm) for x in bodies], 0)
            out[b] = bodies[0][b] + (np.minimum(off, 0.0) - self.skin_clearance)[:, None] * nrm
        return out

    def wraps(self, skeletal: dict) -> tuple[np.ndarray, list]:
        """(B, 13391, 3) skeleton wraps from skeletal parameters only, and resolver reports."""
        inner = self.inner_envelope(skeletal)
        disp = inner[:, self.centres] - self.template.mean_skin[self.centres]
        warped = self.template.mean_wrap + self.warp.displacement(None, disp, basis=self.basis)
        out, reports = [], []
        for w, skin in zip(warped, inner):
            resolved, rep = self.resolver.resolve_wrap(skin, w)
            out.append(resolved)
            reports.append(rep)
        return np.stack(out), reports

    def layers(self, skeletal: dict, soft: dict) -> list[Layers]:
        """Layers of bodies given both parameter groups."""
        skins = self.skins(skeletal, soft)
        wraps, _ = self.wraps(skeletal)
        return [Layers(w, s) for w, s in zip(wraps, skins)]


def rig_lengths(bone_heads: np.ndarray, labels: list[str]) -> dict[str, np.ndarray]:
    """Arm (shoulder-elbow-wrist) and leg (hip-knee-ankle) lengths of Anny's rig, mean of left
    and right, from (B, bones, 3) bone heads."""
    idx = {name: k for k, name in enumerate(labels)}

    def chain(names):
        p = [bone_heads[:, idx[n]] for n in names]
        return sum(np.linalg.norm(b - a, axis=1) for a, b in zip(p, p[1:]))

    arm = [chain([f"upperarm01.{s}", f"lowerarm01.{s}", f"wrist.{s}"]) for s in "LR"]
    leg = [chain([f"upperleg01.{s}", f"lowerleg01.{s}", f"foot.{s}"]) for s in "LR"]
    return {"rig_arm_length": 0.5 * (arm[0] + arm[1]), "rig_leg_length": 0.5 * (leg[0] + leg[1])}


def generate(template: Template, config: PopulationConfig, indices=None, progress=None):
    """Make subjects ``indices`` (default: all ``config.n``) of the population; yields one
    ``(subjects, measurements, notes)`` per block of ``config.batch`` consecutive indices.

    ``progress(done, total)`` is called after each block. Every pair is checked by both
    collision tests (triangle intersections, wrap vertices outside the skin by winding
    number); a pair that fails (rare: the inner envelope is a heuristic bound) has its wrap
    resolved against its own skin (``notes[id]["wrap_corrected"]``), and where that cannot
    reach (a deep skin crease) the skin is moved out over the wrap, a few mm at most
    (``"skin_corrected"``); ``"intersecting"`` marks a pair still crossing after that.
    Subjects carry their parameters and the rig lengths of their skeleton.
    """
    from ..core.collision import count_intersections, wrap_outside_skin
    from ..core.measure import measure_batch
    from .subjects import Subject, assign_splits

    n = config.n
    todo = sorted({int(k) for k in (range(n) if indices is None else indices)})
    if todo and not 0 <= todo[0] <= todo[-1] < n:
        raise ValueError(f"subject indices outside 0..{n - 1}")
    if not todo:
        return
    blocks: dict[int, list[int]] = {}
    for k in todo:
        blocks.setdefault(k // config.batch, []).append(k)
    gen = AnnyPopulation(template, config.sex)
    params = sample_parameters(config)
    ids = config.ids()
    splits = assign_splits(ids, config.seed)
    done = 0
    for block in blocks.values():
        sk, so = take(params["skeletal"], block), take(params["soft"], block)
        skins, joints = gen.skins(sk, so, return_joints=True)
        wraps, _ = gen.wraps(sk)
        notes = {}
        for k in range(len(wraps)):
            note = {"wrap_corrected": False, "skin_corrected": False}
            for attempt in range(4):
                if not (count_intersections(skins[k], wraps[k], template)
                        or len(wrap_outside_skin(skins[k], wraps[k], template))):
                    break
                if attempt == 0:  # paper 5.2: move the wrap beneath the skin
                    inner = skins[k] - gen.skin_clearance[:, None] * vertex_normals(
                        skins[k], template.skin_faces)
                    wraps[k], _ = gen.final_resolver.resolve_wrap(inner, wraps[k])
                    note["wrap_corrected"] = True
                else:  # deep creases (armpits of heavy bodies): move the skin out instead
                    skins[k], _ = gen.skin_resolver.resolve_skin(skins[k], wraps[k])
                    note["skin_corrected"] = True
            note["intersecting"] = bool(count_intersections(skins[k], wraps[k], template))
            notes[ids[block[k]]] = note
        rig = rig_lengths(joints, gen.bone_labels)
        meas = measure_batch(wraps, skins, template)
        subjects, values = [], {}
        for k, i in enumerate(block):
            p = {"skeletal": {name: float(v[k]) for name, v in sk.items()},
                 "soft": {name: float(v[k]) for name, v in so.items()},
                 "rig": {name: float(v[k]) for name, v in rig.items()}}
            subjects.append(Subject(ids[i], config.sex, Layers(wraps[k], skins[k]), p,
                                    splits[ids[i]]))
            values[ids[i]] = {name: float(v[k]) for name, v in meas.items()}
        done += len(block)
        yield subjects, values, notes
        if progress is not None:
            progress(done, len(todo))


def population_meta(config: PopulationConfig, template: Template, notes: dict) -> dict:
    """The ``meta`` of a whole population from the subjects' ``notes`` (see :func:`generate`)."""
    pick = sorted(notes)
    return {"source": "anny", "config": {**config.__dict__}, "recipe": config.recipe(template),
            "wraps_corrected": [i for i in pick if notes[i].get("wrap_corrected")],
            "skins_corrected": [i for i in pick if notes[i].get("skin_corrected")],
            "pairs_intersecting": sum(bool(notes[i].get("intersecting")) for i in pick)}


def build_population(template: Template, config: PopulationConfig, progress=None):
    """Draw and generate a whole population in memory (deterministic for ``config.seed``):
    a :class:`tailorme.population.subjects.Population` (see :func:`generate`)."""
    from .subjects import Population

    subjects, values, notes = [], {}, {}
    for subs, vals, nts in generate(template, config, None, progress):
        subjects += subs
        values.update(vals)
        notes.update(nts)
    return Population(config.sex, tuple(subjects), values,
                      population_meta(config, template, notes))


def build_folder(template: Template, config: PopulationConfig, out, fmt: str = "ply",
                 indices=None, progress=None):
    """Build (or resume) the population in folder ``out``, block by block, crash-safe
    (:class:`~tailorme.population.subjects.PopulationFolder`); only ``indices`` if given
    (the folder stays unfinished until every subject is in). Returns the folder."""
    from .subjects import PopulationFolder

    folder = PopulationFolder.open(out, config.recipe(template), template, fmt)
    ids = config.ids()
    want = range(config.n) if indices is None else indices
    todo = [k for k in want if ids[k] not in folder.done]
    for subs, vals, notes in generate(template, config, todo, progress):
        folder.add(subs, vals, notes)
    if len(folder.done) == config.n and not folder.complete:
        notes = {r["id"]: r for r in folder.doc["subjects"]}
        folder.finish(population_meta(config, template, notes))
    return folder


def recipe_population(template: Template, recipe: dict, splits=("train", "val", "test"),
                      progress=None):
    """The subjects of ``splits`` of the population ``recipe`` describes, rebuilt on first use
    and cached in ``$TAILORME_CACHE/population-<hash of the recipe>/`` (only the subjects asked
    for: a subject depends on (seed, index) alone; a :data:`~.subjects.MIX_RECIPE` part by
    part). Returns a Population of those subjects."""
    from ..cache import cache_dir
    from .subjects import MIX_RECIPE, SPLITS, assign_splits, combine, recipe_hash

    bad = [s for s in splits if s not in SPLITS]
    if bad:
        from ..errors import InvalidInputError

        raise InvalidInputError(f"unknown split {bad[0]!r} (use {', '.join(SPLITS)})")
    if isinstance(recipe, dict) and recipe.get("recipe") == MIX_RECIPE:  # each part's own
        return combine([recipe_population(template, part, splits, progress)
                        for part in recipe.get("parts", ())])
    config = PopulationConfig.from_recipe(recipe, template)
    ids = config.ids()
    split_of = assign_splits(ids, config.seed)
    idx = [k for k, sid in enumerate(ids) if split_of[sid] in splits]
    out = cache_dir() / f"population-{recipe_hash(config.recipe(template))}"
    folder = build_folder(template, config, out, "ply", idx, progress)
    return folder.load([ids[k] for k in idx])
