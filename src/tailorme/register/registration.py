"""Registration of a body scan of any topology, frame, units and standing pose to the
template (paper section 3.1: the model works on skins in the template's topology, metres,
+y up, facing +z, standing in the template's pose).

:func:`register_scan` runs four steps, each timed and reported:

1. **front end** (:mod:`.frontend`): units, floor, clutter, up axis and facing, normals;
2. **posable body** (:mod:`.body`): Anny fitted by shape and pose, robust closest points
   both ways;
3. **non-rigid ICP** (:func:`tailorme.mesh.nricp.nricp`, membrane prior): the template,
   carried onto the fitted body through the exact template <-> Anny correspondence
   (:func:`tailorme.population.correspondence.to_template`), is pulled onto the scan; the
   head, hands and toes (the excluded region E) follow the scan only where it covers them
   well, else they keep the posable body's (E is restored by head stitching downstream);
4. **standing pose**: the displacement off the fitted body is carried by Anny's skinning
   from the fitted pose back to the model's standing pose (inverse skinning of the pose
   difference), and the standing body is placed in the model frame
   (:func:`tailorme.core.align.align_skin`).

The result (:class:`Registration`) holds the standing skin in template topology and frame,
the same registration in the scan's own pose, frame and units, and a JSON report: detected
units, up axis, facing, the rigid transform, the pose difference removed per joint group,
residuals both ways (mean / p95 mm, outside E and overall), what happened to the head and
hands, and the seconds per step.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
from scipy.spatial import cKDTree

from ..core.align import align_skin
from ..core.io import Mesh, read_mesh
from ..core.template import Template
from ..errors import InvalidInputError
from ..mesh.closest import NearestFaces
from ..mesh.geometry import face_normals, vertex_normals
from ..mesh.nricp import nricp
from ..population.correspondence import placement_map, template_to_anny, to_template
from .body import posable_body
from .body_fit import fit_body
from .unpose import fit_pose_to_skin, standing_map
from .frontend import axis_name, orient_normals, prepare

#: Non-rigid ICP stages (membrane weight, iterations, max pair distance m) from the body fit.
SCHEDULE = ((3.0, 2, 0.03), (1.0, 2, 0.02), (0.3, 2, 0.012), (0.1, 2, 0.008))
#: A part of E follows the scan when this share of its vertices has scan surface within
#: :data:`E_NEAR` of the fitted body.
E_COVERAGE = 0.85
E_NEAR = 0.006
#: The scan is a human body when the fitted body covers at least this share of the scan
#: within :data:`HUMAN_NEAR`, and the scan this share of the body.
HUMAN_SHARE = 0.75
HUMAN_NEAR = 0.02
#: Whether the pose removed is refitted to the registered skin (through the known
#: correspondence) instead of the closest-point body fit's.
REFIT_POSE = False
#: Above this confidence of the front end's facing (the feet's asymmetry about the ankles) the
#: body fit does not try the body turned round (its chamfer test can prefer a turned body
#: whose arms are posed wrongly).
FACING_SURE = 0.25
#: Template vertices on the fitted body farther than this from the scan are over a hole: the
#: non-rigid ICP does not pull them (m).
HOLE_NEAR = 0.015
#: ... unless the scan's closest point lies along the scan's normal there (|cos| above
#: BULGE_COS) and roughly along the vertex's (above BODY_COS), within BULGE_FAR (m): then the
#: scan bulges out of (or dents into) the body where the body model has no such shape (fat
#: pads, real people's soft tissue), and the vertex is pulled. Over a hole the closest point
#: is the hole's rim, off both normals. Bench (``bench/register.py``), template vertices
#: outside E farther than HOLE_NEAR: over the fat pads of ``beyond60_smpl_z_mm`` 918 of
#: 1041 pulled (718 with the vertex normal alone at 0.9), over the holes of five cases 7 of
#: 1089 (18).
BULGE_COS, BODY_COS, BULGE_FAR = 0.9, 0.8, 0.08
#: Template vertices farther than this from the scan count as over a hole in the residuals.
HOLE_DISTANCE = 0.02


@dataclass(frozen=True)
class Registration:
    """A registered scan.

    ``skin`` (23752, 3): the scan as a skin in template topology, standing pose, model frame
    (metres); ``standing`` (23752, 3): the same before the final yaw / pelvis alignment (in
    the open population's frame); ``in_scan`` (23752, 3): the registration in the scan's
    pose, frame and units; ``body_in_scan`` (23752, 3): the template carried onto the fitted
    posable body before the non-rigid ICP, likewise; ``report``: JSON-ready (see the module
    docstring)."""

    skin: np.ndarray
    standing: np.ndarray
    in_scan: np.ndarray
    body_in_scan: np.ndarray
    report: dict = field(default_factory=dict)


def _stats(d_m: np.ndarray) -> dict:
    """mean / p95 / max (mm) and count of distances in metres."""
    d = np.asarray(d_m) * 1000.0
    if not len(d):
        return {"mean_mm": None, "p95_mm": None, "max_mm": None, "n": 0}
    return {"mean_mm": round(float(d.mean()), 3), "p95_mm": round(float(np.percentile(d, 95)), 3),
            "max_mm": round(float(d.max()), 3), "n": int(len(d))}


def _read(source, name: str) -> tuple[np.ndarray, np.ndarray, str]:
    if isinstance(source, (str, os.PathLike)):
        mesh = read_mesh(source)
        return mesh.vertices, mesh.faces, str(source)
    if isinstance(source, Mesh):
        return source.vertices, source.faces, name
    if isinstance(source, tuple):
        v, f = source
        return np.asarray(v, dtype=np.float64), np.asarray(f, dtype=np.int64).reshape(-1, 3), name
    return np.asarray(source, dtype=np.float64), np.zeros((0, 3), np.int64), name


class ScanSurface:
    """The scan surface for the non-rigid ICP and the residuals: its triangles, or for a
    point cloud each point as a degenerate triangle (the closest point is then the point, and
    distances are measured along the point's normal)."""

    def __init__(self, points, faces, normals):
        self.points, self.is_cloud = points, len(faces) == 0
        if self.is_cloud:
            self.faces = np.repeat(np.arange(len(points))[:, None], 3, axis=1)
            self.normals = normals
        else:
            self.faces = faces
            fn = face_normals(points, faces)
            # faces of a badly wound file: turned to agree with the oriented vertex normals
            self.normals = orient_normals(fn, normals[faces].sum(1))
        self.near = NearestFaces(points, self.faces)

    def covers(self, x: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """((n,) bool, (n,) distance m) per vertex of the mesh (x (n, 3), faces): whether the
        scan has surface for it, within :data:`HOLE_NEAR`, or along the normals within
        :data:`BULGE_FAR` (a bulge or a dent of the scan where the body model lacks the
        shape); else it is over a hole, whose closest scan point is the hole's rim, off the
        normals. The distance is :meth:`distance`'s."""
        f, c, d = self._closest(x)
        off = c - x
        length = np.maximum(np.linalg.norm(off, axis=1), 1e-12)
        along_scan = np.abs(np.einsum("ij,ij->i", self.normals[f], off)) / length
        along_body = np.abs(np.einsum("ij,ij->i", vertex_normals(x, faces, weighting="area"),
                                      off)) / length
        return (d < HOLE_NEAR) | ((along_scan > BULGE_COS) & (along_body > BODY_COS)
                                  & (d < BULGE_FAR)), d

    def distance(self, x: np.ndarray) -> np.ndarray:
        """(n,) distance of points x (n, 3) to the scan (m)."""
        return self._closest(x)[2]

    def _closest(self, x):
        f, _, c, d = self.near.closest(x)
        if self.is_cloud:
            d = np.abs(np.einsum("ij,ij->i", x - c, self.normals[f]))
        return f, c, d


def _e_parts(template: Template, M: np.ndarray) -> dict[str, np.ndarray]:
    """E split into head, left hand, right hand and toes (vertex ids); +x is the left."""
    hands = template.hands
    left = hands[template.mean_skin[hands, 0] > 0]
    return {"head": template.head, "hand_l": left, "hand_r": np.setdiff1d(hands, left),
            "toes": template.toes}


def register_scan(source, template: Template, sex: str, *, name: str = "scan", seed: int = 0,
                  log: Callable[[str], None] | None = None) -> Registration:
    """Register a scan (a path to any mesh or point cloud file :func:`tailorme.core.io.
    read_mesh` reads, a :class:`~tailorme.core.io.Mesh`, a ``(vertices, faces)`` pair or an
    (n, 3) point array) of a person of ``sex`` to the template.

    Bad input (not a human body, two people, a fragment, an empty or unreadable file) raises
    :class:`~tailorme.errors.InvalidInputError` / :class:`~tailorme.errors.MeshFormatError`
    with one line, the cheap checks before any fitting. -> :class:`Registration`."""
    import torch

    secs, t0 = {}, time.perf_counter()

    def lap(step):
        nonlocal t0
        now = time.perf_counter()
        secs[step] = round(now - t0, 3)
        t0 = now
        if log:
            log(f"{step}: {secs[step]:.2f} s")

    v, f, name = _read(source, name)
    secs["read"] = round(time.perf_counter() - t0, 3)
    t0 = time.perf_counter()
    prep = prepare(v, f, name, seed=seed)
    lap("front_end")
    body = posable_body(template, sex)
    lap("body_model")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the fit's tensors are small: one thread avoids sync overhead
    try:
        fit = fit_body(body, prep.fit_points, prep.fit_normals, prep.oriented,
                       prep.report["height_m"], seed=seed, log=log, floor=prep.floor,
                       try_turned=prep.report["facing_confidence"] < FACING_SURE)
    finally:
        torch.set_num_threads(threads)
    lap("body_fit")

    # the fitted body in the canonical frame; is the scan a human body at all?
    Xb = fit.canonical(fit.vertices)
    Nb = vertex_normals(Xb, body.faces, weighting="area")
    cover = Xb[body.cover]
    d_scan, j_scan = cKDTree(cover).query(prep.points)
    d_body = cKDTree(prep.points).query(cover)[0]
    share_scan = float((d_scan < HUMAN_NEAR).mean())
    share_body = float((d_body < HUMAN_NEAR).mean())
    if min(share_scan, share_body) < HUMAN_SHARE:
        raise InvalidInputError(
            f"{name}: does not look like one whole human body: the fitted body model covers "
            f"{100 * share_scan:.0f}% of the scan and the scan {100 * share_body:.0f}% of the "
            f"body within {HUMAN_NEAR * 1000:.0f} mm (a fragment, clutter or not a person?)")
    normals = prep.normals if prep.oriented else orient_normals(
        prep.normals, Nb[body.cover][j_scan])
    target = ScanSurface(prep.points, prep.faces, normals)

    # the template on the fitted body, and which parts of E follow the scan
    corr = body.corr
    R, t = fit.rotation, fit.translation
    M = to_template(corr, fit.vertices, placement=False) @ R.T + t
    covered, d_m = target.covers(M, template.skin_faces)
    near = d_m < E_NEAR
    parts, e_report = _e_parts(template, M), {}
    # over the scan's holes the template keeps the body's surface: its vertices with no scan
    # near would otherwise be dragged onto the holes' rims (the soles up the feet)
    w_fwd = covered.astype(np.float64)
    for part, ids in parts.items():
        share = float(near[ids].mean())
        follow = share >= E_COVERAGE
        e_report[part] = {"source": "scan" if follow else "posable body",
                          "scan_coverage": round(share, 3)}
        if not follow:
            w_fwd[ids] = 0.0
    sub = np.linspace(0, len(prep.fit_points) - 1, min(len(prep.fit_points), 20000)).astype(int)
    cov_p = prep.fit_points[sub]
    cov_n = normals[cKDTree(prep.points).query(cov_p)[1]]
    # scan points nearest a part of E that keeps the body's shape do not pull the mesh
    owner = cKDTree(M).query(cov_p)[1]
    w_bwd = np.where(w_fwd[owner] > 0, 1.0, 0.0)
    lap("template_on_body")
    S = nricp(M, template.skin_faces, target.near, target.normals, cov_p, cov_n, w_fwd, w_bwd,
              schedule=SCHEDULE)
    lap("nricp")

    # back to the standing pose: the displacement off the body, by the skinning rotations
    # (REFIT_POSE: the pose refitted to the registered skin itself, known correspondence)
    pose_fit = fit_pose_to_skin(body, S, template) if REFIT_POSE else fit
    standing = standing_map(body, pose_fit).to_standing(S)
    skin, align = align_skin(standing, template, name=name)
    lap("standing_pose")

    # residuals both ways, in the scan's pose (canonical frame, metres)
    outside = ~template.excluded_mask
    d_fwd = target.distance(S)
    over = d_fwd < HOLE_DISTANCE
    tmpl = NearestFaces(S, template.skin_faces)
    fid, _, _, d_bwd = tmpl.closest(prep.points)
    face_out = outside[template.skin_faces].all(1)
    residuals = {
        "template_to_scan_outside_e": _stats(d_fwd[outside & over]),
        "template_to_scan_all": _stats(d_fwd[over]),
        "template_over_holes_share": round(float(1 - over[outside].mean()), 4),
        "scan_to_template_outside_e": _stats(d_bwd[face_out[fid]]),
        "scan_to_template_all": _stats(d_bwd),
        "body_fit_scan_to_body": _stats(d_scan), "body_fit_body_to_scan": _stats(d_body),
    }
    lap("residuals")
    in_scan = prep.to_scan(S)
    transform = _rigid_transform(prep, fit, corr, align)
    facing = np.asarray(prep.report["facing_vector"]) * (-1.0 if fit.report["facing_turned"]
                                                         else 1.0)
    report = {
        "input": name, "sex": sex, **{k: prep.report[k] for k in (
            "kind", "input_points", "input_faces", "units", "metres_per_unit", "up_axis",
            "up_vector", "facing_confidence", "floor_planes_removed", "stands_on_floor",
            "points_removed", "components_dropped", "normals_flipped")},
        "facing_axis": axis_name(facing), "facing_vector": facing.round(6).tolist(),
        "height_m": round(float(np.ptp(skin[:, 1])), 4),
        "transform": transform.round(9).tolist(),
        "pose_difference_deg": pose_fit.report["pose_difference_deg"],
        "body_shape": fit.report["shape"],
        "body_fit_starts": fit.report["starts"],
        "body_fit_limb_splits": fit.report["limb_splits"],
        "facing_turned_by_fit": fit.report["facing_turned"],
        "excluded_region": e_report,
        "residuals": residuals,
        "alignment": {k: align[k] for k in ("yaw_deg", "translation_m", "tilt_deg",
                                            "procrustes_residual_mm", "warnings")},
        "seconds": {**secs, "total": round(sum(secs.values()), 3)},
    }
    return Registration(skin=skin, standing=standing, in_scan=in_scan,
                        body_in_scan=prep.to_scan(M), report=report)


def _rigid_transform(prep, fit, corr, align) -> np.ndarray:
    """(4, 4) similarity scan -> model frame (column vectors, the unit scale included) that
    moves the body's root as the registration does (the pose is not rigid)."""
    F = template_to_anny(np.eye(3))                     # rows: Anny images of template axes
    Rp, tp = placement_map(corr, True)
    A = np.asarray(align["transform"], dtype=np.float64)
    Ry, ty = A[:3, :3], A[:3, 3]
    # canonical = s Rs x + ts; anny = F^T-side inverse of the fit; model = Rp^T anny + tp
    lin = Ry @ Rp.T @ F.T @ fit.rotation.T @ (prep.scale * prep.rotation)
    off = Ry @ (Rp.T @ F.T @ fit.rotation.T @ (prep.translation - fit.translation) + tp) + ty
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = lin, off
    return out


def write_registration(reg: Registration, out: Path, template: Template,
                       fmt: str | None = None) -> list[Path]:
    """Write ``out`` (the standing skin) and ``<stem>_in_scan.<ext>`` beside it."""
    from ..core.io import write_mesh

    out = Path(out)
    ext = f".{fmt}" if fmt else (out.suffix or ".obj")
    main = out.with_suffix(ext)
    scan = main.with_name(f"{main.stem}_in_scan{ext}")
    return [write_mesh(main, reg.skin, template.skin_faces),
            write_mesh(scan, reg.in_scan, template.skin_faces)]
