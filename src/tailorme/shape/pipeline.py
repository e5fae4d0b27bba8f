"""From a scan to edited, intersection-free layers (paper sections 5 and 6.5).

:class:`Pipeline` holds one model with its fitter, editor and post-processor, all built once,
and runs the three jobs users come for:

* :meth:`Pipeline.fit`: fit a skin, infer its skeleton wrap, post-process (wrap resolved
  beneath the scan, which stays as it is apart from face symmetry and smoothing);
* :meth:`Pipeline.edit`: fit, then change measurements / latents by delta manipulation
  X' = X + g(z) - g(z~) (Eq. 11) with the scan's head stitched back, then post-process. A
  soft-tissue-only edit keeps the skeleton and resolves the *skin* (symmetric mode); any
  skeleton change resolves the wrap;
* :meth:`Pipeline.samples`: new people drawn from the latent distribution, post-processed,
  one at a time (memory does not grow with their number).

Each gives :class:`Outcome` objects whose :meth:`Outcome.summary` is the JSON the CLI writes
(``skin_mae_mm``, ``fit_error_mm`` per region, ``latent``, ``measurements_before``,
``measurements_after``, ``intersections``, ``quality``, ``seconds``, ...).

Quality gate (:func:`quality`): a fit whose mean skin error outside E exceeds
:data:`MAX_FIT_ERROR_MM` (10 mm), or a body that post-processing leaves with a skin/wrap
crossing or a wrap vertex outside the skin, does not pass.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from typing import Iterator

import numpy as np

from .card import check_request_any
from .edit import EditConfig, Editor, EditRequest, body_regions
from .fit import FitConfig, Fitter
from ..core.layers import Layers
from ..core.measure import measure, measure_wrap
from .post import PostConfig, PostProcessor, PostResult

#: Mean skin error outside E (mm, Eq. 10 over those vertices) above which a fit is poor.
MAX_FIT_ERROR_MM = 10.0
#: ``unpose``: a scan whose fit as it stands is within this mean skin error outside E (mm) is
#: not put through the pose step (fitting the posable body costs 2.5-5 s). Measured with
#: the pose step on every scan: out-of-population cases within 5 mm as they stood gained at
#: most 0.25 mm standing (female BMI 16-18: 3.55 -> 3.30 mm) and the rest lost 0.9-2.3 mm
#: (ages 70-85, male BMI 16-18); six decoded female samples: 1.4-4.3 mm as they stood, 5.5
#: -> 5.3 mm for the one above; where the pose differs it matters (arms +-20 degrees:
#: 9.9-11.5 mm as they stand, 3.9-4.5 mm standing).
UNPOSE_ABOVE_MM = 5.0
#: ``unpose``: the fit as it stands takes :class:`~tailorme.shape.fit.Fitter`'s extension (up
#: to 40 steps, 0.2-1.0 s) only where the standing fit's error is not below this fraction of
#: its error before the extension. Measured on 24 bodies (both sexes: arms raised 45 degrees,
#: arms +-20 degrees, BMI 45, every local change at +-3 SD, the mean skin, ages 70-85) the
#: extension cut that error by 0-49 % (worst: 21.3 -> 10.8 mm), so below 0.45 it cannot turn
#: the pick; the picks were those of extending first in all 24 (22 took the pose step, 15
#: of them skipped the extension).
KEEP_EXTENSION_BELOW = 0.45
#: :class:`EitherSex`: the other sex's pose step stops after its race when its pose fit is
#: this many times, and this many mm, farther from the scan than the nearer one's.
RACE_DROP_RATIO, RACE_DROP_MM = 2.0, 3.0
#: Codes drawn at a time by :meth:`Pipeline.samples`; the first block is exactly
#: ``model.sample(min(n, block), seed)``.
SAMPLE_BLOCK = 256


def fit_errors_mm(decoded_skin: np.ndarray, scan: np.ndarray, template) -> dict[str, float]:
    """Mean absolute coordinate error (Eq. 10), mm, between the decoded (23752, 3) skin and
    the scan: over all vertices (``"all"``), outside E (``"outside_e"``) and per body region
    outside E (``"torso"``, ``"arms"``, ``"legs"``, :func:`~tailorme.shape.edit.body_regions`)."""
    err = 1000.0 * np.abs(np.asarray(decoded_skin) - np.asarray(scan)).mean(axis=1)
    out = {"all": float(err.mean()), "outside_e": float(err[~template.excluded_mask].mean())}
    out.update({k: float(err[v].mean()) for k, v in body_regions(template).items()})
    return out


def outside_e_mm(res, template) -> float:
    """Mean skin error outside E (mm) of a fit of a scan as it stands (a
    :class:`~tailorme.shape.fit.FitResult` of one scan: its decode against its target)."""
    return fit_errors_mm(res.layers[0].skin, res.target[0], template)["outside_e"]


def quality(post: PostResult, fit_errors: dict | None = None,
            max_fit_error_mm: float = MAX_FIT_ERROR_MM) -> dict:
    """``{"thresholds", "figures", "passed", "problems"}`` of one body: no skin/wrap crossing,
    no wrap vertex outside the skin, and (for fits) the mean skin error outside E at most
    ``max_fit_error_mm``. ``problems`` are one-line sentences with the figures."""
    figures = {"intersections": int(post.intersections),
               "wrap_vertices_outside_skin": int(post.wrap_outside)}
    thresholds = {"intersections": 0, "wrap_vertices_outside_skin": 0}
    problems = []
    if fit_errors is not None:
        figures["fit_error_outside_e_mm"] = float(fit_errors["outside_e"])
        thresholds["fit_error_outside_e_mm"] = float(max_fit_error_mm)
        if not fit_errors["outside_e"] <= max_fit_error_mm:
            problems.append(f"mean skin error outside E {fit_errors['outside_e']:.1f} mm exceeds "
                            f"{max_fit_error_mm:g} mm: the scan is far from what the model can "
                            "represent")
    if post.intersections:
        problems.append(f"{post.intersections} skin/wrap triangle pairs still cross after "
                        "post-processing")
    if post.wrap_outside:
        problems.append(f"{post.wrap_outside} wrap vertices lie outside the skin after "
                        "post-processing")
    return {"thresholds": thresholds, "figures": figures, "passed": not problems,
            "problems": problems}


@dataclass(frozen=True, eq=False)
class Outcome:
    """One body through the pipeline: the output ``post`` result and what led to it."""

    post: PostResult
    code: np.ndarray
    before: dict                      # measurements (m) of the input (edit: the fit as
                                      # ``fit`` exports it, its wrap resolved)
    after: dict                       # measurements (m) of the output layers
    skin_mae_mm: float | None = None  # fit error (Eq. 10) against the scan
    edit_errors_mm: dict = field(default_factory=dict)
    seconds: dict = field(default_factory=dict)
    fit_errors_mm: dict | None = None  # fit_errors_mm(): all, outside_e, torso, arms, legs
    notes: tuple[str, ...] = ()        # bounds that ended a step (fit / edit), one line each
    pose: dict | None = None           # the pose difference removed (``unpose``), per joint
    fitted: Layers | None = None       # the decoded fit, in the scan's frame and pose
    sex: dict | None = None            # :class:`EitherSex`: which model, and why

    @property
    def layers(self) -> Layers:
        return self.post.layers

    @property
    def quality(self) -> dict:
        return quality(self.post, self.fit_errors_mm)

    def summary(self) -> dict:
        """JSON-ready summary (metres for measurements, mm for errors)."""
        return {
            "skin_mae_mm": self.skin_mae_mm, "fit_error_mm": self.fit_errors_mm,
            "latent": [float(v) for v in self.code],
            "measurements_before": self.before, "measurements_after": self.after,
            "edit_errors_mm": self.edit_errors_mm, "intersections": int(self.post.intersections),
            "wrap_vertices_outside_skin": int(self.post.wrap_outside),
            "quality": self.quality, "notes": list(self.notes),
            "seconds": float(sum(self.seconds.values())),
            "seconds_by_step": {k: float(v) for k, v in self.seconds.items()},
            "post_seconds_by_step": {k: float(v) for k, v in self.post.seconds.items()},
            **({"pose": self.pose} if self.pose is not None else {}),
            **({"sex": self.sex} if self.sex is not None else {}),
        }


@dataclass(frozen=True, eq=False)
class ScanFit:
    """One scan's fit before the edit and post-processing (:meth:`Pipeline.fit_scan`):
    ``result`` (:class:`~tailorme.shape.fit.FitResult`, in the standing pose where
    ``unposed`` is set), ``unposed`` (:class:`~tailorme.register.unpose.Unposed` or None),
    the pose step's ``pose_seconds`` and ``pose`` report (None: no pose step considered),
    ``error_mm``: the kept fit's mean skin error outside E against the scan in its own pose,
    and ``seconds``: the whole fit, the pose step included."""

    result: object
    unposed: object = None
    pose_seconds: float = 0.0
    pose: dict | None = None
    error_mm: float = float("nan")
    seconds: float = 0.0


def _fit_notes(res, config: FitConfig, unposed=None) -> list[str]:
    notes = []
    if unposed is not None:
        deg = unposed.report.get("pose_difference_deg", {})
        if deg:
            worst = max(deg.items(), key=lambda kv: abs(kv[1]))
            notes.append(f"fitted in the standing pose: the pose difference removed and put back "
                         f"is up to {abs(worst[1]):.0f} degrees ({worst[0]})")
    if res.stopped == "steps":
        notes.append(f"the fit stopped at its bound of {config.max_steps} steps")
    if res.stopped == "seconds":
        notes.append(f"the fit stopped at its bound of {config.max_seconds:g} s")
    if res.translation is not None and np.abs(res.translation[0]).max() > 5e-4:
        mm = ", ".join(f"{1000 * v:+.1f}" for v in -res.translation[0])
        notes.append(f"the fit moved the scan by ({mm}) mm to where the model stands")
    return notes


class Pipeline:
    """Fit / edit / sample with one :class:`~tailorme.shape.model.TailorMe` model.

    ``progress`` (optional, every job): called with the name of each step as it starts
    (``"fit"``, ``"edit"``, ``"post"``; ``"pose"`` with ``unpose``).

    ``unpose`` (ours; paper section 3.1 trains on one standing pose): fit and edit a scan in
    the model's standing pose and put the result back into the scan's own, where that fits
    better than the scan as it stands (both are fitted, see :meth:`fit_scan`). The posable body's
    pose is fitted to the skin through the template-to-Anny correspondence
    (:func:`tailorme.register.unpose.unpose_skin`), the skin carried to the standing pose by
    inverse skinning, fitted (and edited) there, and the decoded skin, the wrap and the edit
    carried back by the same per-vertex rotations; post-processing and the fit errors are
    in the scan's pose, against the scan as it was given. A scan that fits within
    ``unpose_above_mm`` outside E as it stands skips the pose step (:data:`UNPOSE_ABOVE_MM`;
    0 always takes it)."""

    def __init__(self, model, fit_config: FitConfig | None = None,
                 post_config: PostConfig | None = None, edit_config: EditConfig | None = None,
                 unpose: bool = False, unpose_above_mm: float = UNPOSE_ABOVE_MM):
        self.model = model
        self.unpose = bool(unpose)
        self.unpose_above_mm = float(unpose_above_mm)
        self.fitter = Fitter(model, fit_config)
        self.editor = Editor(model, edit_config)
        self.post = PostProcessor(model.template, model.sex, post_config)

    @property
    def template(self):
        return self.model.template

    @property
    def fit_config(self) -> FitConfig:
        return self.fitter.config

    @property
    def edit_config(self) -> EditConfig:
        return self.editor.config

    @property
    def post_config(self) -> PostConfig:
        return self.post.config

    def warm(self) -> "Pipeline":
        self.post.warm()
        _ = self.editor.stitcher
        return self

    def fit_scan(self, skin: np.ndarray, progress=None, unpose: bool | None = None,
                 keep=None, race=None) -> ScanFit:
        """The fit of one scan (23752, 3) m, before any edit or post-processing.

        With ``unpose`` (default: the pipeline's) the scan is fitted both as it stands and in
        the standing pose, and the fit with the lower mean skin error outside E (in the
        scan's pose, the fit's own L1 objective) is kept: the pose fit can mistake shape the
        model lacks (a severely obese body, extreme local shape) for pose, and then the plain
        fit is the better one. The fit as it stands is first made without the fast method's
        extension, which it takes where it skips the pose step or where the standing fit is
        not far the better (:data:`KEEP_EXTENSION_BELOW`; ``keep_extended`` in the report).
        ``keep``: that first fit, when made already (``self.fitter(skin, extend=False)``);
        ``race``: the pose step's start, when made already (an
        :class:`~tailorme.register.unpose.UnposeRace` of this skin and sex; its seconds count
        in the pose step's and the fit's)."""
        say = progress or (lambda step: None)
        t0 = time.perf_counter() - (race.seconds if race is not None else 0.0)
        skin = np.asarray(skin)

        def done(res, err, u=None, pose_s=0.0, report=None):
            return ScanFit(res, u, pose_s, report, err, time.perf_counter() - t0)

        say("fit")
        if not (self.unpose if unpose is None else unpose):
            res = self.fitter(skin)
            return done(res, outside_e_mm(res, self.template))
        # the extension (Fitter) of the fit as it stands waits for the pose step's outcome
        keep = self.fitter(skin, extend=False) if keep is None else keep
        kept = outside_e_mm(keep, self.template)
        if kept <= self.unpose_above_mm:
            extended = self.fitter.extend(keep, skin)  # (``keep`` itself where none is due)
            if extended is not keep:
                keep, kept = extended, outside_e_mm(extended, self.template)
            return done(keep, kept, report={
                "chosen": "keep", "fit_error_outside_e_mm": {"keep": kept},
                "skipped": f"the fit as it stands is within {self.unpose_above_mm:g} mm "
                           f"outside E"})
        from ..register.unpose import unpose_skin

        say("pose")
        t1 = time.perf_counter()
        u = race.finish() if race is not None else \
            unpose_skin(np.asarray(skin, dtype=np.float64), self.template, self.model.sex)
        pose_s = time.perf_counter() - t1 + (race.seconds if race is not None else 0.0)
        say("fit")
        standing = self.fitter(u.skin)
        err = {"keep": kept,
               "standing": fit_errors_mm(self._in_scan_pose(standing.layers[0], standing,
                                                            u).skin,
                                         skin, self.template)["outside_e"]}
        extended = err["standing"] >= KEEP_EXTENSION_BELOW * err["keep"]
        if extended:  # the extension might make the fit as it stands the better one
            keep = self.fitter.extend(keep, skin)
            err["keep"] = outside_e_mm(keep, self.template)
        pick = "standing" if err["standing"] < err["keep"] else "keep"
        report = {**u.report, "chosen": pick, "fit_error_outside_e_mm": err,
                  "keep_extended": bool(extended)}
        if pick == "standing":
            return done(standing, err[pick], u, pose_s, report)
        return done(keep, err[pick], None, pose_s, report)

    def _in_scan_pose(self, layers: Layers, res, u) -> Layers:
        """Layers in the fitter's frame (``res.target``) -> the frame (and, with ``u``, the
        pose) of the scan as given."""
        if u is None:
            return layers
        shift = res.translation[0] if res.translation is not None else np.zeros(3)
        full = layers.full_wrap(self.template, shrink=False) + shift
        wrap = u.to_posed(full)[self.template.cut_to_full]
        return Layers(wrap, u.to_posed(layers.skin + shift))

    def fit(self, skin: np.ndarray, progress=None, unpose: bool | None = None,
            fitted: ScanFit | None = None) -> Outcome:
        """Fit one scan (23752, 3) m; the output skin is the scan, post-processed.
        ``unpose`` (default: the pipeline's) for this scan only; ``fitted``: its
        :meth:`fit_scan`, when made already."""
        say = progress or (lambda step: None)
        f = fitted if fitted is not None else self.fit_scan(skin, say, unpose)
        res, u, pose_s, pose = f.result, f.unposed, f.pose_seconds, f.pose
        t1 = time.perf_counter()
        decoded = self._in_scan_pose(res.layers[0], res, u)
        scan = res.target[0] if u is None else np.asarray(skin, dtype=np.float64)
        body = Layers(decoded.wrap, scan)
        say("post")
        post = self.post(body, scan=scan, resolve="wrap")
        t2 = time.perf_counter()
        before = measure(body, self.template)
        errors = fit_errors_mm(decoded.skin, scan, self.template)
        mae = float(1000.0 * np.abs(decoded.skin - scan).mean())
        return Outcome(post, res.code[0], before, measure(post.layers, self.template), mae,
                       seconds={**({"pose": pose_s} if pose_s else {}),
                                "fit": f.seconds - pose_s, "post": t2 - t1},
                       fit_errors_mm=errors, notes=tuple(_fit_notes(res, self.fit_config, u)),
                       pose=pose, fitted=decoded)

    def edit(self, skin: np.ndarray, request: EditRequest, progress=None,
             unpose: bool | None = None, fitted: ScanFit | None = None) -> Outcome:
        """Fit ``skin``, apply ``request`` by delta manipulation, post-process (``unpose``,
        ``fitted``: as in :meth:`fit`)."""
        say = progress or (lambda step: None)
        self.model.card.check_request(request)  # before the fit, not after it
        f = fitted if fitted is not None else self.fit_scan(skin, say, unpose)
        res, u, pose_s, pose = f.result, f.unposed, f.pose_seconds, f.pose
        t1 = time.perf_counter()
        say("edit")
        ed = self.editor(res.code[0], request, scan=res.target[0], stitch_head=False)
        t2 = time.perf_counter()
        say("post")
        side = self._side(request)
        # the fit's own crossings (its decoded wrap through the scan) resolved first, on the
        # wrap side as after a fit, and the edit's wrap change added: post-processing then
        # meets only what the edit made, and ``before`` is measured on the wrap that ``fit``
        # exports. Resolving moves the joint rings at the wrists and ankles: measured on the
        # unresolved wrap, the demo's arms -38 mm came out -35.8 mm (-36.8 against this).
        # On the skin side, waist -5 cm on five scans, resolving the fit's crossings there
        # took 1.5-2.2 s and left crossings on four (fixed by the fallback).
        base = res.layers[0].wrap
        fixed = self.post.resolver.resolve_wrap(res.target[0], base)[0]
        layers = Layers(ed.layers.wrap + (fixed - base), ed.layers.skin)
        scan = res.target[0] if u is None else np.asarray(skin, dtype=np.float64)
        edited = self._in_scan_pose(layers, res, u)
        decoded = self._in_scan_pose(res.layers[0], res, u)
        if u is None:
            before = {**ed.before, **measure_wrap(fixed, self.template)}
        else:
            resolved = self._in_scan_pose(Layers(fixed, res.layers[0].skin), res, u)
            before = measure(Layers(resolved.wrap, scan), self.template)
        post = self.post(edited, scan=scan, resolve=side)
        t3 = time.perf_counter()
        notes = _fit_notes(res, self.fit_config, u)
        if ed.direction != self.edit_config.direction:
            notes.append(f"the edit moved along the population's ({ed.direction}) directions: "
                         f"the injected entries alone did not meet it in "
                         f"{self.edit_config.max_iter} iterations")
        if ed.stopped in ("iterations", "seconds"):
            bound = (f"{self.edit_config.max_iter} iterations" if ed.stopped == "iterations"
                     else f"{self.edit_config.max_seconds:g} s")
            worst = max(ed.errors_mm.items(), key=lambda kv: abs(kv[1]), default=None)
            off = f" ({worst[0]} off by {worst[1]:+.1f} mm)" if worst else ""
            notes.append(f"the edit stopped at its bound of {bound}{off}")
        errors = fit_errors_mm(decoded.skin, scan, self.template)
        mae = float(1000.0 * np.abs(decoded.skin - scan).mean())
        return Outcome(post, ed.code, before, measure(post.layers, self.template), mae,
                       ed.errors_mm, {**({"pose": pose_s} if pose_s else {}),
                                      "fit": f.seconds - pose_s, "edit": t2 - t1,
                                      "post": t3 - t2},
                       errors, tuple(notes), pose, decoded)

    def _side(self, request: EditRequest) -> str:
        """Soft tissue only -> keep the wrap, move the skin; else move the wrap."""
        layout = self.model.layout
        skel = (any(layout.part_of(int(i)) == "skeleton" for i in request.latents)
                or any(layout.is_skeleton_measurement(k) for k in request.names()))
        return "wrap" if skel else "skin"

    def samples(self, n: int, seed: int = 0, scale: float = 1.0,
                progress=None) -> Iterator[Outcome]:
        """``n`` new people from the latent distribution, decoded and post-processed, one at
        a time. Codes are drawn in blocks of :data:`SAMPLE_BLOCK` (block b > 0 from the seed
        ``(seed, b)``), so memory does not grow with ``n``."""
        say = progress or (lambda step: None)
        for start in range(0, n, SAMPLE_BLOCK):
            b = start // SAMPLE_BLOCK
            codes = self.model.sample(min(SAMPLE_BLOCK, n - start),
                                      seed if b == 0 else [seed, b], scale)
            for code in codes:
                say("decode")
                t0 = time.perf_counter()
                body = self.model.decode_layers(code[None])[0]
                t1 = time.perf_counter()
                say("post")
                post = self.post(body, resolve="wrap")
                t2 = time.perf_counter()
                yield Outcome(post, code, measure(body, self.template),
                              measure(post.layers, self.template),
                              seconds={"decode": t1 - t0, "post": t2 - t1})

    def sample(self, n: int, seed: int = 0, scale: float = 1.0) -> list[Outcome]:
        """:meth:`samples` as a list (holds every body: use :meth:`samples` for many)."""
        return list(self.samples(n, seed, scale))


class EitherSex:
    """Fit / edit a scan with whichever of two :class:`Pipeline` objects, one per shipped model
    (``{"female": ..., "male": ...}``), fits it better (``--sex auto``, the CLI's default;
    ours: the paper trains and fits one model per sex and never says how the sex is known).

    Both fit the scan as it stands (:meth:`Pipeline.fit_scan`'s first, unextended fit). If
    the better of those is within its pipeline's ``unpose_above_mm`` outside E, that sex is
    kept and only its fit goes on (as one pipeline would: no pose step); otherwise both
    fits go on to the end, the pose step included, and the lower mean skin error outside E
    wins. The two pose steps first race (:func:`~tailorme.register.unpose.race_unpose`):
    where one posable body's pose fit ends :data:`RACE_DROP_RATIO` times and
    :data:`RACE_DROP_MM` farther from the scan than the other's, its pose step stops there
    and that sex keeps only its fit as the scan stands (extended where it could still win).
    On 44 bodies in template topology (Anny bodies with the arms from hanging to raised 150
    degrees, elbows bent, Anny's heaviest, an asymmetric pose; two registered raw scans, 15
    population skins, 12 of them real-v2) that stopped the other pose step on 31 (the right sex's race distance was
    0.1-15 mm, the other's 2.4-121 times as far; once, on arms raised 150
    degrees, the right one was the farther, 54.5 against 52.6 mm, and both went on) and
    left every pick and fit bit for bit as before, the pick 2.53 -> 1.84 s (median, warm).

    Measured on 34 bodies, 16 men and 18 women: 15 synthetic Anny bodies in template
    topology (arms from hanging to overhead, one up and one down, elbows bent 60-90
    degrees, Anny's heaviest), two registered raw scans, 3 open-v1 and 12 real-v2
    population skins, and two raw scans registered once per sex: the right model every
    time, 1.1-8.9 mm nearer than the other outside E, and on the 12 bodies of
    ``bench/out_of_population.py --models auto`` 1.4-9.4 mm (the wrong model's pose fit ended
    6.8-15.6 mm from the skin, the right one's 0.1-3.1 mm). The price: a second fit as the
    scan stands and, where the pose step is due, a second pose fit's race, or where the
    races are close a second pose step and standing fit (``seconds["other_sex"]`` of the
    :class:`Outcome`; a posed man's cold ``tailorme fit``: the other sex 1.5-1.8 s before
    the race, 0.6-0.7 s with it, 4.0-4.5 s in all against 4.9-5.6 s, 2 cores, 3 alternated
    runs). :attr:`Outcome.sex` holds the pick, both errors and the rule; where the better
    model fitted within 5 mm as the scan stands, or the other's pose step stopped after its
    race, the other's error is that of its fit as the scan stands (first, unextended; extended
    where it could still have won after a race)."""

    def __init__(self, pipelines: dict):
        if sorted(pipelines) != ["female", "male"]:
            raise ValueError("EitherSex takes one pipeline per sex: female and male")
        self.pipelines = dict(pipelines)

    @property
    def template(self):
        return self.pipelines["female"].template

    def warm(self) -> "EitherSex":
        for p in self.pipelines.values():
            p.warm()
        return self

    def _skins(self, skin) -> dict:
        """``{sex: (23752, 3)}``: a registration per sex (a dict), or one skin for both."""
        if isinstance(skin, dict):
            if sorted(skin) != sorted(self.pipelines):
                raise ValueError("EitherSex takes one skin, or one per sex: female and male")
            return {k: np.asarray(v) for k, v in skin.items()}
        return {k: np.asarray(skin) for k in self.pipelines}

    def pick(self, skin, progress=None, unpose: bool | None = None):
        """(sex, its :class:`ScanFit`, the report ``{"chosen", "fit_error_outside_e_mm":
        {sex: mm}, "rule"}``) of one scan: a skin (23752, 3) m, or ``{sex: skin}`` (a raw
        scan registered once per sex, each fitted with its own model)."""
        say = progress or (lambda step: None)
        skins = self._skins(skin)
        pipes = self.pipelines
        first = {k: p.unpose if unpose is None else unpose for k, p in pipes.items()}
        keeps, keep_s = {}, {}
        for k, p in pipes.items():
            if first[k]:
                say("fit")
                t0 = time.perf_counter()
                keeps[k] = p.fitter(skins[k], extend=False)
                keep_s[k] = time.perf_counter() - t0
        kept = {k: outside_e_mm(r, self.template) for k, r in keeps.items()}
        near = [k for k, e in kept.items() if e <= pipes[k].unpose_above_mm]
        if near and len(kept) == len(pipes):
            best = min(near, key=kept.get)
            fits = {best: pipes[best].fit_scan(skins[best], say, first[best],
                                               keep=keeps[best])}
            rule = (f"the {best} model fits the scan as it stands within "
                    f"{pipes[best].unpose_above_mm:g} mm outside E, better than the other")
            errors = {**{k: round(e, 3) for k, e in kept.items()},
                      best: round(fits[best].error_mm, 3)}
        else:
            races = self._races(skins, say) if len(kept) == len(pipes) else {}
            d = {k: r.distance_mm for k, r in races.items()}
            lead = min(d, key=d.get) if d else None
            other = next(k for k in pipes if k != lead) if lead else None
            if lead and d[other] >= RACE_DROP_RATIO * d[lead] \
                    and d[other] - d[lead] >= RACE_DROP_MM:
                fits = self._lead_only(lead, other, skins, keeps, kept, races[lead], say)
                rule = (f"the {lead} posable body's pose fit came "
                        f"{d[other] / max(d[lead], 1e-9):.1f} times nearer the scan "
                        f"({d[lead]:.1f} against {d[other]:.1f} mm after its race): only its "
                        f"pose step went on; the lower error outside E")
                errors = {other: round(kept[other], 3),
                          **{k: round(f.error_mm, 3) for k, f in fits.items()}}
            else:
                fits = {k: p.fit_scan(skins[k], say, first[k], keep=keeps.get(k),
                                      race=races.get(k)) for k, p in pipes.items()}
                rule = "both models fitted to the end; the lower error outside E"
                errors = {k: round(f.error_mm, 3) for k, f in fits.items()}
        chosen = min(fits, key=lambda k: fits[k].error_mm)
        fitted = replace(fits[chosen], seconds=fits[chosen].seconds + keep_s.get(chosen, 0.0))
        return chosen, fitted, {"chosen": chosen, "fit_error_outside_e_mm": errors,
                                "rule": rule}

    def _races(self, skins: dict, say) -> dict:
        """``{sex: UnposeRace}``: each posable body's pose fit to its skin, up to its race."""
        from ..register.unpose import race_unpose

        say("pose")
        return {k: race_unpose(np.asarray(skins[k], dtype=np.float64), self.template,
                               p.model.sex) for k, p in self.pipelines.items()}

    def _lead_only(self, lead, other, skins, keeps, kept, race, say) -> dict:
        """``{sex: ScanFit}`` where only ``lead``'s pose step goes on (from its ``race``):
        its whole fit, and ``other``'s fit as the scan stands, extended where it could still
        win (as :meth:`Pipeline.fit_scan` extends its own: :data:`KEEP_EXTENSION_BELOW`)."""
        pipes = self.pipelines
        fits = {lead: pipes[lead].fit_scan(skins[lead], say, True, keep=keeps[lead],
                                           race=race)}
        if fits[lead].error_mm >= KEEP_EXTENSION_BELOW * kept[other]:
            t1 = time.perf_counter()
            ext = pipes[other].fitter.extend(keeps[other], skins[other])
            fits[other] = ScanFit(ext, error_mm=outside_e_mm(ext, self.template),
                                  seconds=time.perf_counter() - t1)
        return fits

    def _picked(self, oc: Outcome, report: dict, fitted: ScanFit, t0: float) -> Outcome:
        """``oc`` with the pick's report and ``seconds["other_sex"]``: the other model's
        fits (and pose step), so that the seconds still add up to the whole."""
        other = max(time.perf_counter() - t0 - fitted.seconds - sum(
            v for k, v in oc.seconds.items() if k not in ("fit", "pose")), 0.0)
        return replace(oc, sex=report, seconds={**oc.seconds, "other_sex": other})

    def fit(self, skin, progress=None, unpose: bool | None = None) -> Outcome:
        """:meth:`Pipeline.fit` with the model :meth:`pick` chose (its report in ``sex``;
        ``seconds``: the chosen model's steps, ``other_sex`` the other's fits); ``skin`` as
        :meth:`pick` takes it."""
        t0 = time.perf_counter()
        sex, fitted, report = self.pick(skin, progress, unpose)
        oc = self.pipelines[sex].fit(self._skins(skin)[sex], progress, fitted=fitted)
        return self._picked(oc, report, fitted, t0)

    def edit(self, skin, request: EditRequest, progress=None,
             unpose: bool | None = None) -> Outcome:
        """:meth:`Pipeline.edit` with the model :meth:`pick` chose (``seconds`` as in
        :meth:`fit`). ``request`` must be within one model's ranges before any fit; the model
        picked checks it again (an error naming its population where only the other takes
        it)."""
        check_request_any([p.model.card for p in self.pipelines.values()], request)
        t0 = time.perf_counter()
        sex, fitted, report = self.pick(skin, progress, unpose)
        oc = self.pipelines[sex].edit(self._skins(skin)[sex], request, progress,
                                      fitted=fitted)
        return self._picked(oc, report, fitted, t0)
