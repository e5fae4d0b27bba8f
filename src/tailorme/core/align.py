"""Input sanity and rigid alignment of a skin in template topology.

The fit (paper section 6.5) starts from "a registered surface scan conforming to our skin layer
topology" in the template's frame (metres, +y up, facing +z); the paper is silent on checking
or placing it, so this module is ours. A user's skin shares the template's topology (vertex
``i`` is mean vertex ``i``), so its edges and a Procrustes fit through that fixed
correspondence tell at once whether the file can be fitted at all, before any model is loaded:

1. **Vertex order.** On the template's edges: a vertex that is not where the template's
   order puts it pulls its edges across the body. An edge counts as broken when it is over
   :data:`ORDER_EDGE_FACTOR` times its length on the mean skin, both scaled to the body's
   size; a file with more than :data:`ORDER_BROKEN_EDGES` of its edges broken is refused.
   Pose and shape barely stretch edges, so this does not depend on the pose: the worst edge
   of 200 population skins, of synthetic bodies with the arms from hanging to overhead and
   of two registered raw scans (one at Anny's heaviest) was 2.8-8.9 times its length, none
   over 10; a random order breaks 98.6 % of the edges, 1 % of the vertices swapped 1.9 %.
   A vertex all of whose edges are broken (:data:`STRAY_REACH`) is kept out of the height
   and the up axis, named in a warning, and refused where it lies far from the body.
   The best similarity transform's residual over the whole skin is no such measure: it grows
   with the arm pose (0.05 at the template's, 0.31-0.36 with the arms hanging, 0.51
   overhead, against 0.45 with 10 % of the vertices swapped).
2. **Units and stature.** The height is the body's extent along the model's vertical after the
   best rotation, so it does not depend on how the file is turned. A height that is plausible
   in centimetres, millimetres or inches is refused with the conversion to apply; any other
   height outside :data:`STATURE_RANGE_M` is refused as implausible.
3. **Orientation.** The best similarity transform of the trunk and legs (the skin outside E
   and off the arms, :data:`ARM_HALF_WIDTH`, so that no arm pose tilts it) gives the body's
   up axis. A reflection fitting better than every rotation means a mirrored body (or
   one with its y axis flipped); a best rotation that tilts the up axis by more than
   :data:`MAX_TILT_DEG` means a body lying down, upside down or in a z-up file. Each is refused
   with the coordinate change that fixes it.
4. **Alignment.** A body that passes is turned about +y and translated by the rigid motion
   that best maps it onto the mean skin: the angle by closed-form 2D Procrustes in the
   horizontal plane (any angle, 180 included), the translation centroid onto centroid; no
   scaling, no tilt correction (a forward lean is shape). Both commute with any rotation about
   +y and any translation of the input, so the aligned skin does not depend on where the scan
   stands.

The decoder has no translation of its own, and the bodies it was trained on are not placed
centroid on centroid (over 120 decoded samples the skin centroid spreads 1 / 22 / 7 mm in
x / y / z; a pelvis-band anchor spreads less vertically but more front to back and fitted
worse), so a body that was already in the model's frame moves by that much; the fitter is
the place to take up that residual offset.
"""

from __future__ import annotations

import math

import numpy as np

from ..errors import InvalidInputError
from .template import N_SKIN, Template

#: An edge over this many times its length on the mean skin (both scaled to the body's size;
#: template edges shorter than their median length count as that long) is broken.
ORDER_EDGE_FACTOR = 10.0
#: Largest accepted share of broken edges (0.5 %: about 60 vertices out of place).
ORDER_BROKEN_EDGES = 0.005
#: A vertex all of whose edges are broken is left out of the height and the up axis (a
#: warning names it); one farther from the body's centre than this many times the body's
#: own reach refuses the file (one vertex 50 m away read as a body 51 m tall, in inches).
STRAY_REACH = 1.5
#: The similarity fit that finds the body's up axis and mirroring runs on the skin outside E
#: and off the arms (:func:`_trunk`): arms are the mean skin's vertices farther than this
#: share of its height from the midline (0.17 m) and above this share of it (0.7 m). On the
#: whole skin the arm pose tilted the up axis: a synthetic body (truth upright) came out
#: 1.8 degrees tilted with the arms hanging, 5.1 overhead, 9.9 with one arm each way; on the
#: trunk and legs 1.5-1.6 degrees every time.
ARM_HALF_WIDTH = 0.103
#: ... and above this share of its height over its floor (0.7 m, the crotch).
CROTCH = 0.39
#: Plausible adult stature in metres (issue-level bound for the model's population).
STATURE_RANGE_M = (1.2, 2.3)
#: Farthest accepted centroid from the origin, in body sizes (there float64 coordinates keep
#: the shape to 2e-8 of the body's size, 0.04 micrometres on a 1.7 m body).
MAX_OFFSET = 1e8
#: Largest accepted tilt of the body's up axis away from +y, in degrees.
MAX_TILT_DEG = 20.0
#: Tilt (degrees) and relative residual above which an accepted body gets a warning.
WARN_TILT_DEG = 5.0
WARN_RESIDUAL = 0.15

#: (name, metres per unit, how to convert) of the units recognised from the height.
_UNITS = (("centimetres", 0.01, "divide the coordinates by 100"),
          ("millimetres", 0.001, "divide the coordinates by 1000"),
          ("inches", 0.0254, "multiply the coordinates by 0.0254"))

# Coordinate changes that bring a body whose up axis lies along a scan axis back to +y up,
# keyed by that axis (row-vector convention, as a user would type them).
_UP_FIXES = {(2, 1): "(x, y, z) -> (x, z, -y)", (2, -1): "(x, y, z) -> (x, -z, y)",
             (0, 1): "(x, y, z) -> (-y, x, z)", (0, -1): "(x, y, z) -> (y, -x, z)"}


def units_problem(height: float, lo: float, hi: float) -> str | None:
    """Why a body ``height`` units tall is not a body in metres, or None when it is.

    ``lo``-``hi`` is the plausible range in metres; a height inside it read in centimetres,
    millimetres or inches names that unit and the conversion.
    """
    if lo <= height <= hi:
        return None
    for unit, metres, fix in _UNITS:
        if lo <= height * metres <= hi:
            return (f"body is {height:.4g} units tall, which looks like {unit}; tailorme works "
                    f"in metres ({fix})")
    return (f"body is {height:.4g} m tall, outside the plausible stature {lo}-{hi} m "
            f"(wrong units, or not a whole body?)")


def _centroid(p: np.ndarray) -> np.ndarray:
    """Mean of (n, 3) points about their first one: exact to float rounding of the body's
    size, not of its distance from the origin."""
    return p[0] + (p - p[0]).mean(axis=0)


def _yaw(angle_deg: float) -> np.ndarray:
    a = math.radians(angle_deg)
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _tilt_deg(rotation: np.ndarray) -> float:
    """Angle between +y and the image of +y under ``rotation`` (3, 3)."""
    return math.degrees(math.acos(float(np.clip(rotation[1, 1], -1.0, 1.0))))


def _kabsch(x: np.ndarray, m: np.ndarray):
    """Best rotation and best reflection of centred ``x`` onto centred ``m`` (both (n, 3)).

    Returns ``[(relative residual, R), ...]`` for det R = +1 and det R = -1, each with the
    optimal scale, so the residual is unit-free: sqrt(min_s |s R x - m|^2 / |m|^2).
    """
    h = x.T @ m
    u, sv, vt = np.linalg.svd(h)
    sigma = 1.0 if np.linalg.det(vt.T @ u.T) > 0 else -1.0
    xx, mm = float((x * x).sum()), float((m * m).sum())
    out = []
    for d in (sigma, -sigma):  # proper first, then improper
        r = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
        trace = sv[0] + sv[1] + d * sv[2]
        out.append((math.sqrt(max(mm - trace * trace / xx, 0.0) / mm), r))
    return out


def _edges(template: Template) -> tuple[np.ndarray, np.ndarray, float, np.ndarray]:
    """The skin's unique edges (E, 2), their lengths on the mean skin (E,) m (those shorter
    than the median raised to it, so a sliver's edge is not broken by a millimetre), the mean
    skin's size (:func:`_size`) and each vertex's number of edges (23752,)."""
    def build():
        from ..mesh.geometry import edges  # numba's import only where a skin is checked

        e = edges(template.skin_faces)
        m = template.mean_skin
        length = np.linalg.norm(m[e[:, 0]] - m[e[:, 1]], axis=1)
        return (e, np.maximum(length, np.median(length)), _size(m),
                np.bincount(e.ravel(), minlength=len(m)))

    return template.derived(("align", "edges"), build)


def _size(x: np.ndarray) -> float:
    """A body's size: the median distance of (n, 3) points from their per-axis median, so that
    a few vertices thrown far away do not change it."""
    return float(np.median(np.linalg.norm(x - np.median(x, axis=0), axis=1)))


def _trunk(template: Template) -> np.ndarray:
    """Indices of the skin vertices outside E and off the arms (on the mean skin, farther
    than :data:`ARM_HALF_WIDTH` of its height from the midline above its crotch): the part of
    a standing body that arm poses do not move."""
    def build():
        m = template.mean_skin
        height, floor = float(np.ptp(m[:, 1])), float(m[:, 1].min())
        arms = (np.abs(m[:, 0]) > ARM_HALF_WIDTH * height) & (m[:, 1] > floor + CROTCH * height)
        return np.flatnonzero(~template.excluded_mask & ~arms)

    return template.derived(("align", "trunk"), build)


def _broken(x: np.ndarray, template: Template) -> np.ndarray:
    """(E,) whether each template edge is over :data:`ORDER_EDGE_FACTOR` times its mean-skin
    length on ``x`` (23752, 3), both scaled to the body's size (:func:`_size`)."""
    e, length, mean_size, _ = _edges(template)
    scale = max(_size(x) / mean_size, 1e-300)
    return np.linalg.norm(x[e[:, 0]] - x[e[:, 1]], axis=1) > ORDER_EDGE_FACTOR * scale * length


def broken_edges(x: np.ndarray, template: Template) -> float:
    """Share of the template's edges that ``x`` (23752, 3) stretches over
    :data:`ORDER_EDGE_FACTOR` times their mean-skin length, both scaled to the body's size:
    near 0 for a body in the template's vertex order in any pose and units, near 1 for
    another order."""
    return float(np.mean(_broken(x, template)))


def stray_vertices(x: np.ndarray, template: Template, broken: np.ndarray | None = None
                   ) -> np.ndarray:
    """Indices of the vertices of ``x`` (23752, 3) all of whose edges are broken
    (``broken``: :func:`_broken` of ``x``, when known): points a damaged registration threw
    away from their neighbours."""
    e, _, _, degree = _edges(template)
    broken = _broken(x, template) if broken is None else broken
    return np.flatnonzero(np.bincount(e[broken].ravel(), minlength=len(x)) == degree)


def _strays(k: int) -> str:
    return ("1 vertex lies away from all its neighbours" if k == 1 else
            f"{k} vertices lie away from all their neighbours")


def _orientation_problem(rotation: np.ndarray, mirrored: bool) -> str | None:
    """One sentence on what is wrong with a body whose best fit is ``rotation`` (3, 3)."""
    if mirrored:
        # A reflection composed with a y flip is proper: if that is upright, y was flipped.
        if _tilt_deg(rotation @ np.diag([1.0, -1.0, 1.0])) <= MAX_TILT_DEG:
            return "body is upside down and mirrored (its y axis is flipped): negate the y coordinates"
        return ("body is mirrored (left and right swapped, a reflection of the template's "
                "body): negate the x coordinates")
    tilt = _tilt_deg(rotation)
    if tilt <= MAX_TILT_DEG:
        return None
    if tilt >= 135.0:
        return ("body is upside down (its head points to -y): rotate it 180 degrees about a "
                "horizontal axis, e.g. negate the y and z coordinates")
    up = rotation[1]  # the scan direction that the best rotation maps to +y
    axis = int(np.argmax(np.abs(up)))
    fix = _UP_FIXES.get((axis, int(np.sign(up[axis])))) if abs(up[axis]) > 0.9 else None
    sign = "-" if up[axis] < 0 else "+"
    where = f"along {sign}{'xyz'[axis]}" if fix else f"{tilt:.0f} degrees from +y"
    return (f"body is not standing upright (its up axis is {where}; tailorme expects +y up, "
            f"facing +z)" + (f": use {fix}" if fix else ": rotate it so that the head points to +y"))


def align_skin(skin: np.ndarray, template: Template, *, name: str = "skin",
               align: bool = True) -> tuple[np.ndarray, dict]:
    """Check a (23752, 3) skin in template topology and align it to the model frame.

    Returns the aligned skin (23752, 3) float64 metres and a JSON-ready report: ``units``,
    ``transform`` (4x4, scan -> model, column vectors), ``yaw_deg``, ``translation_m``,
    ``tilt_deg``, ``height_m``, ``size_ratio`` (to the mean skin), ``procrustes_residual_mm``
    (RMS distance of the aligned skin to the mean skin) and ``warnings``. With ``align=False``
    the checks run but the skin is returned unchanged (identity transform).

    Raises :class:`InvalidInputError` with one line naming ``name`` and the fix.
    """
    x = np.asarray(skin, dtype=np.float64)
    if x.shape != (N_SKIN, 3):
        raise InvalidInputError(f"{name}: expected a ({N_SKIN}, 3) skin, got {x.shape}")
    if not np.isfinite(x).all():
        bad = int((~np.isfinite(x)).any(axis=1).sum())
        raise InvalidInputError(f"{name}: skin has NaN or infinite coordinates ({bad} vertices)")
    mean = template.mean_skin
    # Work on coordinates divided by their largest magnitude: huge finite values cannot
    # overflow the sums, and every quantity below is invariant to that positive scale.
    scale = float(np.abs(x).max())
    centre = (x / scale).mean(axis=0) * scale if scale > 0 else np.zeros(3)
    xc = x - centre
    extent = float(np.abs(xc).max())
    if not extent > 1e-12 * scale:
        raise InvalidInputError(f"{name}: all vertices coincide (not a body)")
    if np.abs(centre).max() > MAX_OFFSET * extent:
        raise InvalidInputError(
            f"{name}: the body's centre is {np.abs(centre).max():.3g} units from the origin, "
            f"too far to keep its shape in floating point: move it near the origin")
    xc = xc / extent  # centred, largest magnitude 1
    edge_broken = _broken(xc, template)
    broken = float(np.mean(edge_broken))
    if broken > ORDER_BROKEN_EDGES:
        raise InvalidInputError(
            f"{name}: the vertices are not in the template's vertex order ({100 * broken:.1f} % "
            f"of the template's edges are stretched over {ORDER_EDGE_FACTOR:g} times their "
            f"length, a registered body in any pose has none): the skin must be registered to "
            f"the template first ({N_SKIN} vertices in the template's order)")
    stray = stray_vertices(xc, template, edge_broken)
    body = np.setdiff1d(np.arange(N_SKIN), stray)
    if len(stray):  # out of the height, the up axis and the checks; refused when far away
        middle = _centroid(xc[body])
        reach = float(np.linalg.norm(xc[body] - middle, axis=1).max())
        away = float(np.linalg.norm(xc[stray] - middle, axis=1).max())
        if not reach > 1e-12:
            raise InvalidInputError(f"{name}: all vertices but {len(stray)} coincide (not a "
                                    f"body)")
        if away > STRAY_REACH * reach:
            raise InvalidInputError(
                f"{name}: {_strays(len(stray))}, one "
                f"{away / reach:.3g} times as far from the body's centre as the body reaches: "
                f"a damaged file (mend or drop those vertices)")
    mc = mean - mean.mean(axis=0)
    trunk = np.setdiff1d(_trunk(template), stray)
    xt, mt = xc[trunk], mean[trunk]
    (res_p, rot_p), (res_m, rot_m) = _kabsch(xt - xt.mean(axis=0), mt - mt.mean(axis=0))
    mirrored = res_m < res_p
    residual, rotation = (res_m, rot_m) if mirrored else (res_p, rot_p)
    height = float(np.ptp(xc[body] @ rotation[1])) * extent
    problem = units_problem(height, *STATURE_RANGE_M)
    if problem is None:
        problem = _orientation_problem(rotation, mirrored)
    if problem is not None:
        raise InvalidInputError(f"{name}: {problem}")

    # Yaw: closed-form 2D Procrustes in the horizontal plane (any angle, including 180).
    a = float((xc[:, 0] * mc[:, 0] + xc[:, 2] * mc[:, 2]).sum())
    b = float((xc[:, 2] * mc[:, 0] - xc[:, 0] * mc[:, 2]).sum())
    # rounded to 1e-9 degrees (2e-11 m at 1 m) so that a body already in the frame stays bit-exact
    yaw = round(math.degrees(math.atan2(b, a)), 9) + 0.0 if align else 0.0
    r = _yaw(yaw)
    t = _centroid(mean) - r @ _centroid(x) if align else np.zeros(3)
    aligned = x @ r.T + t
    rms = float(np.sqrt(((aligned - mean) ** 2).sum(axis=1).mean()))
    tilt = _tilt_deg(rotation)
    warnings = []
    if tilt > WARN_TILT_DEG:
        warnings.append(f"body is tilted {tilt:.1f} degrees from +y; only the rotation about "
                        f"+y is corrected")
    if residual > WARN_RESIDUAL:
        warnings.append(f"body is far from the template's shape (relative Procrustes residual "
                        f"{residual:.2f} on the trunk and legs); check its registration")
    if len(stray):
        warnings.append(f"{_strays(len(stray))} (edges over "
                        f"{ORDER_EDGE_FACTOR:g} times their length, e.g. vertex {stray[0]}); "
                        f"check the registration there")
    transform = np.eye(4)
    transform[:3, :3], transform[:3, 3] = r, t
    report = {
        "units": "m",
        "transform": transform.round(12).tolist(),
        "yaw_deg": round(yaw, 6),
        "translation_m": t.round(9).tolist(),
        "tilt_deg": round(tilt, 3),
        "height_m": round(float(np.ptp(aligned[:, 1])), 6),
        "size_ratio": round(extent * float(np.sqrt((xc ** 2).sum() / (mc ** 2).sum())), 6),
        "procrustes_residual_mm": round(1000.0 * rms, 3),
        "warnings": warnings,
    }
    return aligned, report


def to_scan_frame(points: np.ndarray, report: dict) -> np.ndarray:
    """Map model-frame points (..., 3) back to the scan's frame (inverse of the transform)."""
    tr = np.asarray(report["transform"], dtype=np.float64)
    return (np.asarray(points, dtype=np.float64) - tr[:3, 3]) @ tr[:3, :3]
