"""ANSUR II-comparable measurements of skins, beside the model's seven (:mod:`.measure`).

The ANSUR II survey (Gordon et al. 2014, NATICK/TR-15/007) measures people standing, arms
hanging, with tape and anthropometer on skin landmarks. The definitions below take the same
landmarks as fixed template vertices (found once on the mean skin or carried from the artist
template's bones through the artist wrap, which shares the skin's numbering) and the same
levels, so that a population of skins can be compared with the survey (bench/ansur.py) and
calibrated to it (:mod:`tailorme.population.calibrate`). Values in metres, mass in kg.

``stature``          head top to soles: the vertical extent of the skin (ANSUR stature).
``mass``             enclosed volume x :data:`BODY_DENSITY` (ANSUR weight).
``bmi``              mass / stature^2.
``chest``            ANSUR chest circumference, at the bust points: the model's ``chest``.
``waist_navel``      ANSUR waist circumference (omphalion): the torso girth of the horizontal
                     section at the navel's level. The navel is the omphalion dimple of the
                     mean skin: the deepest point of the front midline profile (|x| < 6 mm)
                     between 55 % and 65 % of stature (ANSUR: waist height omphalion / stature
                     = 0.60 for both sexes); its level on a body is the mean height of the
                     navel vertex and its one-ring.
``buttock``          ANSUR buttock circumference, at the greatest posterior protrusion of the
                     buttocks: the model's ``hip``.
``crotch_height``    ANSUR crotch height: the lowest midline skin point of the crotch (mean
                     skin vertices within 15 mm of the midline and 30 mm of its crotch)
                     above the floor (the lowest skin point). The anthropometer's blade is
                     pressed into the crotch, so a mesh crotch reads a few mm lower.
``acromion_radiale`` ANSUR acromion-radiale length: acromion (the scapula's most lateral
                     bone point) to radiale (the most lateral point of the radius head, where
                     it meets the humerus), straight-line, mean of left and right.
``radiale_stylion``  ANSUR radiale-stylion length: radiale to stylion (the distal tip of the
                     radius along its axis), straight-line, mean of left and right.
``arm_length_skin``  acromion_radiale + radiale_stylion (the ANSUR arm length of issue 11).
``biacromial``       ANSUR biacromial breadth: the horizontal (x, z) distance between the
                     left and right acromion points.

Every skin landmark is the mean of a template vertex and its one-ring, so 1 mm of vertex noise
moves it by ~0.4 mm. The stylion so found lies at the forearm's narrowest section (the wrist)
on the mean skin. On the template's mean skin (1.648 m): mass 67.9 kg (BMI 25.0), chest
968.2, waist_navel 858.6, buttock 1019.9, crotch height 742.2, acromion-radiale 309.9,
radiale-stylion 221.8, biacromial 352.9 mm. Its ratios to stature differ from ANSUR's where
the template's (and Anny's) proportions do: radiale-stylion 0.135 (ANSUR 0.15), biacromial
0.214 (0.22-0.24), crotch height 0.45 (0.48); acromion-radiale 0.188 (0.19) agrees.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from ..errors import InvalidInputError, TemplateNotFoundError
from ..mesh.geometry import adjacency, enclosed_volume
from .layers import Layers, check_points
from .measure import measure_batch, torso_girths_at
from .template import N_SKIN, Template, load_template

ANSUR_MEASUREMENTS = ("stature", "mass", "bmi", "chest", "waist_navel", "buttock",
                      "crotch_height", "acromion_radiale", "radiale_stylion", "arm_length_skin",
                      "biacromial")
#: Whole-body density with the lungs' air, kg/m^3: people float with full lungs and sink with
#: empty ones, so the density of the body a scan encloses is close to water's (tissue alone,
#: without the lungs' gas, is 1010-1070 by hydrostatic weighing; Anny's Anthropometry uses 980).
BODY_DENSITY = 1000.0

_KEY = "ansur_landmarks"
_NAVEL_BAND = (0.55, 0.65)   # navel search band, fraction of stature above the floor
_MIDLINE = 0.006             # |x| of the front midline profile (m)
_CROTCH_X, _CROTCH_Y = 0.006, 0.02


@dataclass(frozen=True, eq=False)
class Landmarks:
    """Template vertex sets of the ANSUR landmarks (skin numbering).

    ``navel`` (k,) the navel vertex and its one-ring; ``crotch`` (m,) the crotch patch;
    ``acromion``, ``radiale``, ``stylion``: a pair (left, right) of (k,) one-ring sets each."""

    navel: np.ndarray
    crotch: np.ndarray
    acromion: tuple
    radiale: tuple
    stylion: tuple


def landmarks(template: Template | None = None) -> Landmarks:
    """The ANSUR landmarks of ``template`` (built once, ~0.5 s, kept in ``template.derived``)."""
    t = template or load_template()
    return t.derived(_KEY, lambda: _build(t))


def _one_ring(adj, v: int) -> np.ndarray:
    return np.unique(np.r_[v, adj.indices[adj.indptr[v]:adj.indptr[v + 1]]])


def _build(t: Template) -> Landmarks:
    s = t.mean_skin
    adj = adjacency(t.skin_faces, N_SKIN)
    floor, height = s[:, 1].min(), np.ptp(s[:, 1])
    frac = (s[:, 1] - floor) / height

    # navel: deepest point of the front midline profile, relative to the chord of the band
    mid = np.flatnonzero((np.abs(s[:, 0]) < _MIDLINE) & (s[:, 2] > 0)
                         & (frac > _NAVEL_BAND[0]) & (frac < _NAVEL_BAND[1]))
    if len(mid) < 5:
        raise TemplateNotFoundError("no front midline vertices in the navel band of the mean skin")
    mid = mid[np.argsort(s[mid, 1])]
    y, z = s[mid, 1], s[mid, 2]
    # depth below the upper hull of the profile: a dimple is a local concavity of z(y)
    hull = np.array([max(np.interp(yy, [y[i], y[j]], [z[i], z[j]])
                         for i in range(len(y)) for j in range(i + 1, len(y))
                         if y[i] <= yy <= y[j]) for yy in y])
    navel = int(mid[np.argmax(hull - z)])

    # crotch: midline vertices near the lowest midline point between the legs
    low = np.flatnonzero((np.abs(s[:, 0]) < _CROTCH_X) & (frac > 0.35) & (frac < 0.6))
    if not len(low):
        raise TemplateNotFoundError("no midline vertices at crotch height on the mean skin")
    y0 = s[low, 1].min()
    crotch = low[s[low, 1] < y0 + _CROTCH_Y]

    # arm landmarks on the artist bones, carried to the skin through the artist wrap
    bones = t.bones
    parts = {n.lower(): bones.vertices[np.unique(bones.faces[f0:f1])] for n, f0, f1 in bones.parts}
    art = cKDTree(t.template_wrap("male"))
    pick = lambda p: _one_ring(adj, int(art.query(p)[1]))  # noqa: E731
    sides = {"acromion": [], "radiale": [], "stylion": []}
    for side in ("left", "right"):
        try:
            scap, rad, hum = (parts[f"{b}_{side}"] for b in ("scapula", "radius", "humerus"))
        except KeyError as exc:
            raise TemplateNotFoundError(f"template bones lack the part {exc}") from None
        sides["acromion"].append(pick(scap[np.argmax(np.abs(scap[:, 0]))]))
        d = cKDTree(hum).query(rad)[0]
        head = rad[d < d.min() + 0.01]                     # the radius head, against the humerus
        sides["radiale"].append(pick(head[np.argmax(np.abs(head[:, 0]))]))
        axis = rad.mean(0) - head.mean(0)
        sides["stylion"].append(pick(rad[np.argmax(rad @ axis)]))
    return Landmarks(_one_ring(adj, navel), crotch,
                     *(tuple(sides[k]) for k in ("acromion", "radiale", "stylion")))


def measure_ansur_batch(skins, template: Template | None = None) -> dict:
    """:data:`ANSUR_MEASUREMENTS` of skins (B, 23752, 3): name -> (B,) (metres, kg)."""
    t = template or load_template()
    skins = np.asarray(skins, dtype=np.float64)
    if skins.ndim != 3 or skins.shape[1:] != (N_SKIN, 3) or not len(skins):
        raise InvalidInputError(f"skins must have shape (B, {N_SKIN}, 3), got {skins.shape}")
    if not np.isfinite(skins).all():
        raise InvalidInputError("skins contain NaN or infinite coordinates")
    lm = landmarks(t)
    y = skins[..., 1]
    floor = y.min(1)
    stature = y.max(1) - floor
    mass = enclosed_volume(skins, t.skin_faces) * BODY_DENSITY
    girths = measure_batch(None, skins, t)
    waist = torso_girths_at(skins, y[:, lm.navel].mean(1)[:, None], t)[:, 0]
    point = lambda sets: [skins[:, v].mean(1) for v in sets]  # noqa: E731  (B, 3) per side
    acr, rad, sty = point(lm.acromion), point(lm.radiale), point(lm.stylion)
    dist = lambda a, b: 0.5 * sum(np.linalg.norm(p - q, axis=1) for p, q in zip(a, b))  # noqa
    upper, lower = dist(acr, rad), dist(rad, sty)
    return {"stature": stature, "mass": mass, "bmi": mass / stature ** 2,
            "chest": girths["chest"], "waist_navel": waist, "buttock": girths["hip"],
            "crotch_height": y[:, lm.crotch].min(1) - floor,
            "acromion_radiale": upper, "radiale_stylion": lower,
            "arm_length_skin": upper + lower,
            "biacromial": np.hypot(*(acr[0] - acr[1])[:, [0, 2]].T)}


def measure_ansur(body, template: Template | None = None) -> dict:
    """:data:`ANSUR_MEASUREMENTS` (metres, kg) of one body: a :class:`Layers` or a skin
    (23752, 3)."""
    skin = body.skin if isinstance(body, Layers) else body
    skin = check_points("skin", skin, N_SKIN)
    return {k: float(v[0]) for k, v in measure_ansur_batch(skin[None], template).items()}
