"""Recipe real-v2: Anny bodies calibrated to ANSUR II, with tails, shape variety and poses.

Recipe open-v1 (:func:`tailorme.population.anny.sample_parameters`) draws Anny's phenotypes
from Anny's own distributions; its girths sit about one SD below a real adult population's
(issue 11). Real-v2 draws each subject as a real person and makes the Anny body that measures
like them:

1. **Target.** With probability 1 - :data:`TAIL_SHARE` the subject is an ANSUR II person of
   the sex (a row drawn uniformly from :mod:`.ansur`, age from the row, 18 at least); else a
   *tail* subject beyond the survey (a military population): stature uniform within +-3 ANSUR
   SD, BMI log-uniform in 16-50, age uniform in 18-85, and the other quantities drawn from
   their ANSUR regression on log stature and log BMI plus the regression's residual
   covariance (:func:`tail_model`).
2. **Free shape.** Skeletal: Anny's ``proportions`` (its Beta distribution for the age), the
   frame and length local changes of :data:`SKELETAL` and the standing pose
   (:mod:`.pose`); soft tissue: every regional local change of
   :data:`SOFT` (breasts, belly, buttocks, hips, thighs, calves, upper arms, forearms,
   pectorals, back, neck and face fat). Each is N(0, sd) clipped to +-2.5 sd, ``l-``/``r-``
   pairs one value (bodies are near symmetric); sd ~0.2-0.4 of the slider's +-1 (its
   extreme), breasts wider for women, pectorals for men; the regional fat changes' means
   follow the target's BMI (:data:`ADIPOSITY`).
3. **Controls.** Nine parameters, a lever per calibrated quantity (:data:`CONTROLS`):
   ``height`` (stature), ``weight`` and ``muscle`` (mass; they split it between fat and
   muscle, the muscle pulled towards the subject's draw from Anny's Beta distribution for its
   age, so that the girths decide), bust, waist and hips circumference changes
   (chest, waist at the navel, buttock), both leg-length changes (crotch height), both
   arm-length changes (arm length) and the shoulder-distance change (biacromial breadth),
   solved per subject so that the body's :func:`tailorme.core.anthropometry.
   measure_ansur_batch` matches the target, given its free shape, on a fitted
   surrogate of the measurements (:func:`features`: multilinear in Anny's phenotype
   anchors, quadratic in the local-change controls, linear in the free parameters),
   solved by bounded least squares from four starts with a light pull to neutral values
   (:func:`solve_controls`).

The surrogate is fitted by :func:`tailorme.population.calibrate_fit.fit_calibration` on Anny
bodies (a wide proposal, then rounds of bodies drawn by the recipe itself, so that it is
accurate where the recipe samples) and shipped as ``weights/real-v2-calibration.json``;
sampling (:func:`sample_real_v2`) needs no Anny body, only the table and Anny's Beta
distributions, and subject k depends only on (seed, k). The split of skeletal and soft-tissue
parameters is open-v1's: weight, muscle and girth / fat / volume changes are soft tissue;
height, proportions, lengths, frame widths and the pose are the skeleton.

Reached (bench/ansur.py, 600 bodies per sex, ``bench/results/ansur.json``): on the 520
ANSUR-drawn bodies, means within 0.11 ANSUR SD (female) / 0.08 (male), SDs x0.92-1.04 /
x0.94-1.09, correlations within 0.096 / 0.04 of ANSUR's (the 520 drawn rows themselves: 0.075
/ 0.043, the sampling noise); the 80 tail bodies per sex reach BMI 15.9-47.6 / 15.4-48.4,
stature -2.9..+2.9 / -3.2..+3.0 SD and ages 18-83; the whole population's SDs are wider
(x0.98-1.26, the tails' share).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..core.sex import Sex
from ..errors import TailorMeError
from .ansur import load_ansur
from .pose import draw_pose, pose_names

RECIPES = ("open-v1", "real-v2", "real-v2-standing")
#: Recipe real-v2-standing: real-v2's people (the same draws, subject for subject) in the
#: template's standing pose. The fit carries a scan to that pose before fitting
#: (:mod:`tailorme.register.unpose`), so a model trained for it spends none of its code on
#: pose; real-v2's poses stay for models that fit scans as they stand.
STANDING = "real-v2-standing"
#: Calibrated quantities (``tailorme.core.anthropometry`` names), in solve order.
TARGETS = ("stature", "mass", "chest", "waist_navel", "buttock", "crotch_height",
           "arm_length_skin", "biacromial")
#: control -> (Anny labels it sets, lower bound, upper bound, neutral value)
CONTROLS = {
    "height": (("height",), 0.0, 1.0, 0.5),
    "weight": (("weight",), 0.15, 1.0, 0.5),
    "muscle": (("muscle",), 0.1, 1.0, 0.5),
    "bust": (("measure-bust-circ-incr",), -1.0, 1.5, 0.0),
    "waist": (("measure-waist-circ-incr",), -1.0, 1.5, 0.0),
    "hips": (("measure-hips-circ-incr",), -1.0, 1.5, 0.0),
    "legs": (("measure-upperleg-height-incr", "measure-lowerleg-height-incr"), -1.0, 1.2, 0.0),
    "arms": (("measure-upperarm-length-incr", "measure-lowerarm-length-incr"), -1.0, 1.5, 0.0),
    "shoulders": (("measure-shoulder-dist-incr",), -1.0, 1.5, 0.0),
}
#: Skeletal local changes beside the controls: label -> sd. ``*-split`` moves the upper and
#: lower limb segment apart (upper = control + split, lower = control - split).
SKELETAL = {
    "legs-split": 0.2, "arms-split": 0.2,
    "measure-neck-height-incr": 0.3, "measure-napetowaist-dist-incr": 0.3,
    "measure-waisttohip-dist-incr": 0.3, "hip-scale-horiz-incr": 0.25,
    "hip-scale-vert-incr": 0.2, "torso-scale-horiz-incr": 0.2,
    "measure-frontchest-dist-incr": 0.25, "leg-valgus-incr": 0.25,
    "head-scale-vert-incr": 0.2, "head-scale-horiz-incr": 0.2, "head-scale-depth-incr": 0.2,
    "hand-scale-incr": 0.2, "foot-scale-incr": 0.2, "measure-wrist-circ-incr": 0.25,
    "measure-ankle-circ-incr": 0.25,
}
#: Soft-tissue local changes: label -> (sd male, sd female).
SOFT = {
    "measure-underbust-circ-incr": (0.25, 0.25), "measure-neck-circ-incr": (0.3, 0.3),
    "measure-upperarm-circ-incr": (0.3, 0.3), "measure-thigh-circ-incr": (0.3, 0.3),
    "measure-calf-circ-incr": (0.3, 0.3), "measure-knee-circ-incr": (0.25, 0.25),
    "upperarm-fat-incr": (0.35, 0.35), "lowerarm-fat-incr": (0.25, 0.25),
    "upperleg-fat-incr": (0.35, 0.35), "lowerleg-fat-incr": (0.25, 0.25),
    "upperarm-muscle-incr": (0.25, 0.2), "upperarm-shoulder-muscle-incr": (0.25, 0.2),
    "lowerarm-muscle-incr": (0.2, 0.2), "upperleg-muscle-incr": (0.25, 0.25),
    "lowerleg-muscle-incr": (0.25, 0.25),
    "stomach-pregnant-incr": (0.3, 0.25), "stomach-tone-incr": (0.2, 0.2),
    "pelvis-tone-incr": (0.25, 0.25), "buttocks-volume-incr": (0.35, 0.35),
    "hip-scale-depth-incr": (0.2, 0.2),
    "breast-volume-vert-up": (0.2, 0.4), "breast-point-incr": (0.15, 0.3),
    "breast-dist-incr": (0.15, 0.3), "breast-trans-up": (0.15, 0.35),
    "torso-muscle-pectoral-incr": (0.3, 0.15), "torso-muscle-dorsi-incr": (0.25, 0.2),
    "torso-vshape-incr": (0.25, 0.2), "torso-scale-depth-incr": (0.2, 0.2),
    "neck-double-incr": (0.3, 0.3), "head-fat-incr": (0.3, 0.3),
}
#: Regional fat follows overall adiposity: these soft changes' means move by the given amount
#: per SD of the target's log BMI (ANSUR's SD for the sex; z clipped to -3 .. 5), so heavy
#: bodies carry fat on arms, thighs, belly, buttocks, breasts, neck and face, as real ones do,
#: and reach BMI 50 within the sliders' range.
ADIPOSITY = {
    "upperarm-fat-incr": 0.12, "lowerarm-fat-incr": 0.08, "upperleg-fat-incr": 0.12,
    "lowerleg-fat-incr": 0.08, "stomach-pregnant-incr": 0.1, "buttocks-volume-incr": 0.1,
    "breast-volume-vert-up": 0.1, "neck-double-incr": 0.12, "head-fat-incr": 0.1,
    "measure-upperarm-circ-incr": 0.08, "measure-thigh-circ-incr": 0.08,
    "measure-calf-circ-incr": 0.05, "measure-neck-circ-incr": 0.08,
}
ADIPOSITY_Z = (-3.0, 5.0)
#: Anny labels with a left and a right copy (``l-``/``r-`` prefixes), set to one value.
SIDED = ("leg-valgus-incr", "hand-scale-incr", "foot-scale-incr", "upperarm-fat-incr",
         "lowerarm-fat-incr", "upperleg-fat-incr", "lowerleg-fat-incr", "upperarm-muscle-incr",
         "upperarm-shoulder-muscle-incr", "lowerarm-muscle-incr", "upperleg-muscle-incr",
         "lowerleg-muscle-incr")
#: Share of tail subjects, and their ranges.
TAIL_SHARE = 0.12
TAIL_BMI = (16.0, 50.0)
TAIL_STATURE_SD = 3.0
TAIL_AGE = (18.0, 85.0)
CLIP_SD = 2.5
CALIBRATION_FILE = Path(__file__).resolve().parents[1] / "weights" / "real-v2-calibration.json"


def standardise(values: np.ndarray, cal: dict) -> np.ndarray:
    """(n, 8) :data:`TARGETS` values -> the surrogate's units: ANSUR SDs of each quantity,
    mass by its cube root (a length: the surrogate is then near-multilinear in it)."""
    x = np.array(values, dtype=np.float64)
    x[:, TARGETS.index("mass")] = np.cbrt(x[:, TARGETS.index("mass")])
    return (x - cal["mean"]) / cal["sd"]


def free_names(sex: str) -> list[str]:
    """The free parameters of the surrogate, in feature order."""
    del sex  # same names for both sexes (the spreads differ)
    return ["proportions", "age", *SKELETAL, *SOFT, *pose_names()]


# ------------------------------------------------------------------------------------------
# targets


def tail_model(sex: str) -> dict:
    """ANSUR regression of the log of each target on (1, log stature, log BMI), with the
    residual covariance: what a tail subject's other quantities are drawn from."""
    a = load_ansur(sex)
    x = np.c_[np.ones(len(a)), np.log(a.values["stature"]), np.log(a.values["bmi"])]
    others = [k for k in TARGETS if k not in ("stature", "mass")]
    y = np.log(np.stack([a.values[k] for k in others], 1))
    coef, *_ = np.linalg.lstsq(x, y, rcond=None)
    res = y - x @ coef
    return {"others": others, "coef": coef, "cov": np.cov(res.T),
            "stature": (float(a.values["stature"].mean()), float(a.values["stature"].std()))}


def draw_targets(sex: str, rng: np.random.Generator, ansur=None, tails=None) -> dict:
    """One subject's target quantities, ``age`` and ``tail`` (0 or 1) from its stream."""
    ansur = ansur or load_ansur(sex)
    tails = tails or tail_model(sex)
    if rng.uniform() >= TAIL_SHARE:
        row = int(rng.integers(len(ansur)))
        out = {k: float(ansur.values[k][row]) for k in TARGETS}
        return {**out, "age": max(18.0, float(ansur.values["age"][row])), "tail": 0.0}
    mu, sd = tails["stature"]
    stature = mu + sd * rng.uniform(-TAIL_STATURE_SD, TAIL_STATURE_SD)
    bmi = float(np.exp(rng.uniform(*np.log(TAIL_BMI))))
    age = float(rng.uniform(*TAIL_AGE))
    z = rng.multivariate_normal(np.zeros(len(tails["others"])), tails["cov"], method="cholesky")
    logs = np.array([1.0, np.log(stature), np.log(bmi)]) @ tails["coef"] + z
    out = {"stature": stature, "mass": bmi * stature ** 2,
           **{k: float(np.exp(v)) for k, v in zip(tails["others"], logs)}}
    return {**out, "age": age, "tail": 1.0}


# ------------------------------------------------------------------------------------------
# surrogate


def _tent(x: np.ndarray) -> np.ndarray:
    """(n, 3) blend weights of Anny's three anchors 0, 0.5, 1 (min / average / max)."""
    return np.stack([np.maximum(0.0, 1 - 2 * x), 1 - np.abs(2 * x - 1),
                     np.maximum(0.0, 2 * x - 1)], axis=1)


def _pair(x: np.ndarray) -> np.ndarray:
    return np.stack([1 - x, x], axis=1)


def features(c: np.ndarray, f: np.ndarray) -> np.ndarray:
    """(n, F) surrogate features of controls ``c`` (n, 9, :data:`CONTROLS` order) and free
    parameters ``f`` (n, m, :func:`free_names` order).

    Anny's rest shape is multilinear in the anchor weights of its phenotypes (weight and
    muscle: three anchors each; height, proportions and, for adults, age between "young" 2/3
    and "old" 1: two), so the 72 products of those weights carry the phenotypes (and the
    intercept: they sum to 1). The six local-change controls enter linearly, by their
    positive parts (incr and decr are separate blendshapes), pairwise, and times the weight,
    muscle and height anchor weights; the other free parameters linearly."""
    n = len(c)
    w, m, h = _tent(c[:, 1]), _tent(c[:, 2]), _pair(c[:, 0])
    a = _pair(np.clip((f[:, 1] - 2 / 3) * 3, 0.0, 1.0))
    corners = np.einsum("ni,nj,nk,nl,no->nijklo", w, m, h, _pair(f[:, 0]), a).reshape(n, -1)
    lc = c[:, 3:]
    iu = np.triu_indices(lc.shape[1])
    quad = (lc[:, :, None] * lc[:, None, :])[:, iu[0], iu[1]]
    body = np.concatenate([w, m, h], axis=1)
    inter = (lc[:, :, None] * body[:, None, :]).reshape(n, -1)
    return np.concatenate([corners, lc, np.maximum(lc, 0.0), quad, inter, f[:, 2:]], axis=1)


#: (weight, muscle) starts of the solve beside the subject's neutral values: Anny's mass and
#: girths are piecewise multilinear in the two, so a single start can stall at a kink or bound.
STARTS = ((0.9, 0.3), (0.9, 0.9), (0.3, 0.9))


def solve_controls(y: np.ndarray, f: np.ndarray, coef: np.ndarray, neutral=None,
                   prior: float = 0.02) -> np.ndarray:
    """Controls (n, 9) whose surrogate measurements match standardised targets ``y`` (n, 8):
    per subject, bounded least squares (scipy's trust-region reflective) of the surrogate's
    residuals plus a pull of weight ``prior`` to ``neutral`` (n, 9; default :data:`CONTROLS`'
    neutral values), best of the neutral start and :data:`STARTS` (~0.1 s per subject)."""
    from scipy.optimize import least_squares

    lo, hi, mid = (np.array([v[i] for v in CONTROLS.values()]) for i in (1, 2, 3))
    neutral = np.repeat(mid[None], len(y), axis=0) if neutral is None else neutral
    out = np.empty_like(neutral, dtype=np.float64)
    pull = np.sqrt(prior)
    for i in range(len(y)):
        fi = f[i:i + 1]

        def residual(c, i=i, fi=fi):
            return np.r_[(features(c[None], fi) @ coef)[0] - y[i], pull * (c - neutral[i])]

        best = None
        for w0, m0 in ((neutral[i, 1], neutral[i, 2]), *STARTS):
            x0 = neutral[i].copy()
            x0[1:3] = w0, m0
            r = least_squares(residual, np.clip(x0, lo + 1e-6, hi - 1e-6), bounds=(lo, hi),
                              method="trf")
            if best is None or r.cost < best.cost:
                best = r
        out[i] = best.x
    return out


# ------------------------------------------------------------------------------------------
# parameters


def _labels(name: str) -> list[str]:
    return [f"l-{name}", f"r-{name}"] if name in SIDED else [name]


def to_parameters(sex: str, c: np.ndarray, f: dict, years: np.ndarray) -> dict:
    """Skeletal / soft-tissue parameter tables (Anny labels) of controls ``c`` (n, 8) and
    free parameters ``f`` (name -> (n,))."""
    n = len(c)
    ctrl = dict(zip(CONTROLS, c.T))
    skeletal = {"gender": np.full(n, 0.0 if sex == "male" else 1.0), "age": f["age"],
                "age_years": years, "height": ctrl["height"], "proportions": f["proportions"],
                "measure-upperleg-height-incr": ctrl["legs"] + f["legs-split"],
                "measure-lowerleg-height-incr": ctrl["legs"] - f["legs-split"],
                "measure-upperarm-length-incr": ctrl["arms"] + f["arms-split"],
                "measure-lowerarm-length-incr": ctrl["arms"] - f["arms-split"],
                "measure-shoulder-dist-incr": ctrl["shoulders"]}
    for k in SKELETAL:
        if not k.endswith("-split"):
            skeletal.update({lab: f[k] for lab in _labels(k)})
    skeletal.update({k: f[k] for k in pose_names()})
    soft = {"weight": ctrl["weight"], "muscle": ctrl["muscle"],
            "measure-bust-circ-incr": ctrl["bust"], "measure-waist-circ-incr": ctrl["waist"],
            "measure-hips-circ-incr": ctrl["hips"]}
    for k in SOFT:
        soft.update({lab: f[k] for lab in _labels(k)})
    return {"skeletal": skeletal, "soft": soft}


def adiposity(sex: str, bmi: np.ndarray, ansur=None) -> np.ndarray:
    """(n,) z-scores of log BMI against ANSUR's, clipped to :data:`ADIPOSITY_Z`."""
    log = np.log((ansur or load_ansur(sex)).values["bmi"])
    return np.clip((np.log(bmi) - log.mean()) / log.std(), *ADIPOSITY_Z)


def draw_free(sex: str, streams, years: np.ndarray, fat: np.ndarray, scale: float = 1.0) -> dict:
    """Free parameters (name -> (n,)) of subjects with their own ``streams``, ages and
    :func:`adiposity` z-scores ``fat``."""
    import torch
    from scipy.stats import beta as beta_dist

    from .correspondence import anny_model

    model = anny_model(sex)  # imports Anny (anny_import)
    from anny.shape_distribution import SimpleShapeDistribution

    dist = SimpleShapeDistribution(model)
    pre = "boys" if sex == "male" else "girls"
    u = np.array([r.uniform(size=2) for r in streams]).reshape(len(streams), 2)
    with torch.no_grad():
        age = dist.morphological_age_mapping.morphological_to_anny_age(
            torch.tensor(years, dtype=model.dtype)).double().numpy()
        out = {"age": age}
        for c, k in enumerate(("proportions", "muscle")):
            cond = getattr(dist, f"{pre}_conditional_{k}_distribution")
            a, b = (t.double().numpy() for t in cond.get_distribution_params(
                torch.tensor(age, dtype=model.dtype)))
            out[k] = beta_dist.ppf(u[:, c], a, b)
    out["muscle"] = np.maximum(out["muscle"], 0.1)   # open-v1's lean bound; the solve's prior
    col = 0 if sex == "male" else 1
    sds = {**SKELETAL, **{k: v[col] for k, v in SOFT.items()}}
    z = np.array([r.normal(size=len(sds)) for r in streams]).reshape(len(streams), len(sds))
    for j, (k, sd) in enumerate(sds.items()):
        out[k] = np.clip(z[:, j], -CLIP_SD, CLIP_SD) * sd * scale + ADIPOSITY.get(k, 0.0) * fat
    poses = [draw_pose(r, scale) for r in streams]
    out.update({k: np.array([p[k] for p in poses]) for k in pose_names()})
    return out


def load_calibration(sex: str, path=None) -> dict:
    """The fitted surrogate of ``sex`` (:func:`fit_calibration`'s table)."""
    path = Path(path or CALIBRATION_FILE)
    try:
        doc = json.loads(path.read_text())
        cal = doc["sexes"][sex]
        for k in ("coef", "mean", "sd"):
            cal[k] = np.asarray(cal[k], dtype=np.float64)
    except (OSError, KeyError, ValueError, TypeError) as exc:
        raise TailorMeError(f"real-v2 calibration {path} is unreadable for {sex} ({exc}); "
                            "refit it with python -m tailorme.population.calibrate") from None
    if cal["free"] != free_names(sex) or cal["targets"] != list(TARGETS):
        raise TailorMeError(f"real-v2 calibration {path} was fitted for other parameters; "
                            "refit it with python -m tailorme.population.calibrate")
    return cal


def sample_real_v2(sex: str, n: int, seed: int, scale: float = 1.0, calibration=None,
                   start: int = 0, standing: bool = False) -> dict:
    """Parameters of subjects ``start .. start + n - 1`` of recipe real-v2.

    Subject k's values depend only on (``seed``, k). Returns ``{"skeletal": ..., "soft": ...,
    "targets": ...}``: the parameter tables (Anny labels, pose angles in degrees) and, per
    subject, its target quantities (metres / kg), ``age`` (years) and ``tail`` (1 for a tail
    subject). ``standing`` (recipe :data:`STANDING`): the same subjects without pose angles
    (the template's pose).
    """
    sex = Sex.parse(sex).value
    cal = calibration or load_calibration(sex)
    ansur, tails = load_ansur(sex), tail_model(sex)
    streams = [np.random.default_rng([seed, k, 2]) for k in range(start, start + n)]
    targets = [draw_targets(sex, r, ansur, tails) for r in streams]
    years = np.array([t["age"] for t in targets])
    bmi = np.array([t["mass"] / t["stature"] ** 2 for t in targets])
    free = draw_free(sex, streams, years, adiposity(sex, bmi, ansur), scale)
    y = standardise([[t[k] for k in TARGETS] for t in targets], cal)
    fmat = np.stack([free[k] for k in cal["free"]], axis=1)
    neutral = np.repeat(np.array([v[3] for v in CONTROLS.values()])[None], n, axis=0)
    neutral[:, list(CONTROLS).index("muscle")] = free["muscle"]
    c = solve_controls(y, fmat, cal["coef"], neutral)
    out = to_parameters(sex, c, free, years)
    if standing:  # drawn all the same, so subject k is real-v2's subject k
        for k in pose_names():
            del out["skeletal"][k]
    out["targets"] = {k: np.array([t[k] for t in targets]) for k in (*TARGETS, "age", "tail")}
    return out
