"""The standing pose: a skin in template topology carried from the pose of a fitted posable body
to the model's standing pose by inverse skinning, and back (paper section 3.1: the fitter sees
the pose it was trained for).

:class:`StandingMap` is the map of one fitted body (:class:`~.body.BodyFit`): the displacement
of a skin off the template-on-the-fitted-body is turned by each vertex's blend of Anny's bone
rotations from the fitted pose to the standing pose, and added to the template on the
standing body. :func:`unpose_skin` fits the posable body's pose to a skin already in template
topology (the correspondence is known: a least-squares Gauss-Newton on the template's own
vertices, no closest points) and returns the skin in the standing pose with the inverse map,
which puts a result (a fit, an edit) back into the skin's own pose.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable, NamedTuple

import numpy as np
import torch

from ..core.align import align_skin
from ..core.template import Template
from ..mesh.geometry import vertex_normals
from ..population.correspondence import (anny_to_template, placement_map, template_to_anny,
                                         to_template)
from .body import (LOCAL_PRIOR, PHEN_PRIOR, PHENOTYPES, POSE_PRIOR, SHAPE_GRID, BodyFit,
                   PosableBody, group_angles_deg, posable_body, rotvec_matrix,
                   unpose_matrices)
from .losses import placed_jacobian

#: Gauss-Newton steps of :func:`fit_pose_to_skin`.
POSE_STEPS = 10
#: The pose fit stops after a step that brought the mean distance down by less (m).
POSE_TOL = 5e-5
#: Template vertices the pose fit uses: one per this voxel edge (m). 3 cm against 2 cm on 16
#: synthetic bodies (arms raised 45 degrees): unposed skin 0.086 / 1.266 mm (female / male
#: mean) against 0.085 / 1.271 mm off the truth outside E, 2483 against 5186 targets.
POSE_VOXEL = 0.03
#: The pose fit's runs, each the Gauss-Newton steps with the build grid over weight, muscle
#: and proportions (:data:`~.body.SHAPE_GRID`) tried at the pose reached before the steps
#: named, the nearest body kept; the run ending nearest the skin is kept. From the reference
#: body alone a heavy, little-muscled person settled at muscle 0.54 and weight 1.0 (the
#: bound) instead of 0.21 / 0.83, 5.3 mm from the skin, the legs unposed 8.7 mm off the
#: truth. On 8 synthetic Anny bodies (arms raised 45 degrees) the final mean distance was
#: 3.08 mm without the grid, 1.98 with it at step 3, 0.45 at steps 1 and 3 (one body caught
#: at 2.51 mm, which the grid at step 3 alone fits to 0.12); both runs: 0.15 mm, every body.
#: The price then: 2.4 s instead of 1.4 s on 2 cores (4 of those bodies).
POSE_GRIDS = ((3,), (1, 3))
#: Gauss-Newton steps the runs of :data:`POSE_GRIDS` race before the nearest goes on alone
#: (the same bodies as racing all 10 steps, 2.4 against 2.6 s).
POSE_RACE = 5
#: Values of weight, muscle and proportions in the pose fit's build grid (all combinations).
POSE_SHAPE_GRID = SHAPE_GRID
#: Arm abduction and elbow flexion (degrees from the standing pose, all pairs) tried per side
#: before the Gauss-Newton steps, the nearest kept: arms hanging at the sides are about 60
#: degrees below the standing pose, 9 steps of the largest turn, and the 10 steps left such
#: bodies 4.5-6.7 mm off the truth outside E (3 of 16 synthetic bodies with arms at 20, 60,
#: -15 and 35 degrees from hanging: the three at -15; with the grid 0.05-0.07 mm; one other
#: body 0.07 -> 2.5 mm, ``bench/README.md``).
POSE_ARM_GRID = (-75.0, -60.0, -45.0, -30.0, -15.0, 0.0, 15.0, 30.0, 45.0)
POSE_ELBOW_GRID = (0.0, 20.0, 40.0)
#: The runs of :data:`POSE_GRIDS` race, and the build grid ranks its bodies, on every
#: this-many-th target; the winner goes on on all of them (see ``bench/README.md``).
POSE_COARSE = 4
#: Largest change per step (rotation rad, translation m, phenotype, local change): the
#: registration's :data:`~.body_fit.MAX_STEP` with 2.5x / 2x the shape steps. The known
#: correspondence makes the shape nearly linear here, and from the reference body the
#: registration's steps crept 4-5 mm a step (4 female test skins: 7-9 steps, 1.5-2.1 s);
#: these take 5 (about 1.0 s) to the same mean distance (within 0.01 mm) and standing skin
#: (within 0.14 mm).
POSE_MAX_STEP = (0.12, 0.03, 0.2, 0.3)


@dataclass(frozen=True)
class StandingMap:
    """Inverse skinning of one fitted body, for skins in template topology.

    ``posed_body`` (23752, 3): the template on the fitted body (canonical frame of the fit);
    ``standing_body`` (23752, 3): the template on the same body standing (population frame);
    ``rotations`` (23752, 3, 3) Anny frame, fitted -> standing; ``fit_rotation`` (3, 3) of
    the fit (canonical = anny_to_template(anny) @ R.T + t); ``frame`` (3, 3): Anny -> the
    population frame (row vectors)."""

    posed_body: np.ndarray
    standing_body: np.ndarray
    rotations: np.ndarray
    fit_rotation: np.ndarray
    frame: np.ndarray

    def to_standing(self, skin: np.ndarray) -> np.ndarray:
        """A skin (23752, 3) in the fit's canonical frame and pose -> the standing pose."""
        d = template_to_anny((np.asarray(skin) - self.posed_body) @ self.fit_rotation)
        return self.standing_body + np.einsum("nij,nj->ni", self.rotations, d) @ self.frame

    def to_posed(self, standing: np.ndarray) -> np.ndarray:
        """The inverse of :meth:`to_standing`: a standing skin (23752, 3), population frame ->
        the fitted pose in the fit's canonical frame."""
        d = (np.asarray(standing) - self.standing_body) @ self.frame.T
        d = np.linalg.solve(self.rotations, d[..., None])[..., 0]
        return self.posed_body + anny_to_template(d) @ self.fit_rotation.T


def standing_map(body: PosableBody, fit: BodyFit) -> StandingMap:
    """The :class:`StandingMap` of a fitted body."""
    corr = body.corr
    U = unpose_matrices(body, fit)                          # (13718, 3, 3) Anny frame
    F = body.faces[corr.face_ids]                           # (23752, 3) Anny vertices
    Ui = np.einsum("nk,nkij->nij", corr.barycentrics, U[F])
    M = to_template(corr, fit.vertices, placement=False) @ fit.rotation.T + fit.translation
    return StandingMap(posed_body=M, standing_body=to_template(corr, fit.standing, placement=True),
                       rotations=Ui, fit_rotation=fit.rotation,
                       frame=placement_map(corr, True)[0])


@dataclass(frozen=True)
class PoseRace:
    """:func:`fit_pose_to_skin` stopped after its race: ``distance_mm`` the nearest run's
    mean distance to the race's targets, ``seconds`` so far; ``finish()`` goes on to the
    :class:`~.body.BodyFit` the whole fit gives (the same, bit for bit)."""

    distance_mm: float
    seconds: float
    finish: Callable[[], BodyFit]


def fit_pose_to_skin(body: PosableBody, skin: np.ndarray, template: Template,
                     steps: int = POSE_STEPS) -> BodyFit:
    """:func:`race_pose_to_skin`, finished."""
    return race_pose_to_skin(body, skin, template, steps).finish()


def race_pose_to_skin(body: PosableBody, skin: np.ndarray, template: Template,
                      steps: int = POSE_STEPS) -> PoseRace:
    """Fit the posable body (rigid placement, the pose of :data:`~.body.JOINTS`, the
    phenotypes and local changes, each with its prior) to a skin (23752, 3) in template
    topology, metres, +y up: least squares on one template vertex per :data:`POSE_VOXEL`
    through the known template <-> Anny
    correspondence (each vertex a fixed barycentric point of an Anny triangle, its normal
    offset taken off the target). From a Procrustes placement and the arm grid
    (:data:`POSE_ARM_GRID`), the runs of :data:`POSE_GRIDS` race on every
    :data:`POSE_COARSE`-th target for :data:`POSE_RACE` steps; the nearest goes on on all of
    them. At most ``steps`` Gauss-Newton steps, fewer once a step gains less than
    :data:`POSE_TOL`. -> a :class:`PoseRace` whose ``finish()`` is the
    :class:`~.body.BodyFit` (canonical frame: the skin's)."""
    from .frontend import voxel_pick

    t_start = time.perf_counter()
    corr = body.corr
    skin = np.asarray(skin, dtype=np.float64)
    sub = voxel_pick(skin, POSE_VOXEL)
    nrm = vertex_normals(skin, template.skin_faces, weighting="area")
    y = (skin - corr.offsets[:, None] * nrm)[sub]                    # (s, 3) targets
    shape = {k: 0.0 for k in body.params}
    shape.update({k: float(v) for k, v in corr.phenotype.items() if k in body.params})
    rv = torch.zeros(len(body.bones), 3)
    # the targets: all of them, and every POSE_COARSE-th for the race and the build grid
    fine = _targets(body, sub, y, body.local_tables(shape, ids=_target_ids(body, sub)[0]))
    coarse = _targets(body, sub[::POSE_COARSE], y[::POSE_COARSE], fine)

    # start: Procrustes of the reference body onto the skin
    v0, bp0 = body.rest(shape, coarse.ids)  # every rest shape: the vertices of the targets
    with torch.no_grad():
        V = body.skin(v0, bp0, body.pose_tensor(rv), coarse.ids)[0]
    X0, y0 = anny_to_template(coarse.points(V)), coarse.y
    a, b = X0 - X0.mean(0), y0 - y0.mean(0)
    U_, _, Wt = np.linalg.svd(a.T @ b)
    R = (U_ @ np.diag([1, 1, np.sign(np.linalg.det(U_ @ Wt))]) @ Wt).T
    t = y0.mean(0) - X0.mean(0) @ R.T
    # the arms: the grid of abduction x elbow flexion per side, the nearest kept (a step
    # turns a joint by at most POSE_MAX_STEP[0], 7 degrees)
    for side in ("l", "r"):
        RV, _ = body.arm_grid(rv, side, POSE_ARM_GRID, POSE_ELBOW_GRID)
        with torch.no_grad():
            X = anny_to_template(coarse.points(body.batch(RV, v0, bp0, coarse.ids))) @ R.T + t
        rv = RV[int(np.argmin(np.linalg.norm(X - y0, axis=2).mean(1)))].clone()
    k3, names = 3 * len(body.bones), list(PHENOTYPES) + list(body.local)
    stiff = np.repeat(body.stiffness.numpy(), 3) * POSE_PRIOR
    sh_prior = np.array([PHEN_PRIOR.get(k, 0.0) for k in PHENOTYPES]
                        + [LOCAL_PRIOR / body.params[k].sd ** 2 for k in body.local])
    lo = np.array([body.params[k].bounds[0] for k in names])
    hi = np.array([body.params[k].bounds[1] for k in names])
    ms = POSE_MAX_STEP
    trust = np.r_[np.full(3, ms[0]), np.full(3, ms[1]), np.full(k3, ms[0]),
                  np.full(len(PHENOTYPES), ms[2]), np.full(len(body.local), ms[3])]
    ref = np.array([shape[k] for k in names])

    def evaluate(tg, R, t, rv, shape):
        """The points (s, 3) of the targets ``tg`` on the body at (R, t, rv, shape) and
        their Jacobian (P, s, 3). The shape is linearised every time (exact: Anny's
        phenotypes blend between anchor shapes, a linear model drifts), so a step that made
        it worse can be undone."""
        ids, (lt_v, lt_p) = tg.ids, tg.local
        v_ph, dV_ph, bp_ph, dP_ph = body.linearise(shape, ids=ids)
        c = np.array([shape[k] for k in body.local])
        side = torch.from_numpy((c >= 0).astype(np.float32))
        dV = torch.cat([dV_ph, side[:, None, None] * lt_v[0]
                        - (1 - side)[:, None, None] * lt_v[1]])
        dP = torch.cat([dP_ph, side[:, None, None, None] * lt_p[0]
                        - (1 - side)[:, None, None, None] * lt_p[1]])
        with torch.no_grad():
            V, J, _ = body.jacobian(rv, (v_ph, dV, bp_ph, dP), ids)
        return (anny_to_template(tg.points(V)) @ R.T + t,
                anny_to_template(tg.points(J)) @ R.T)

    def descend(tg, grid_at, R, t, rv, shape, n, first=None):
        """At most ``n`` Gauss-Newton steps on the targets ``tg`` from (R, t, rv, shape),
        the build grid tried before the steps ``grid_at`` (on the coarse targets);
        ``first``: :func:`evaluate` of the start, when known: (the best (distance, R, t, rv,
        shape), mm per step, whether it settled)."""
        history, best, scale, backed, at_best = [], None, 1.0, False, None
        for it in range(n):
            if it in grid_at and not backed:
                shape = _best_build(body, shape, rv, R, t, coarse)
            if backed:  # back at the best after a step that made it worse: known already
                X, Jx = at_best
            else:
                X, Jx = first if it == 0 and first is not None else evaluate(tg, R, t, rv,
                                                                             shape)
            r = X - tg.y
            dist = float(np.linalg.norm(r, axis=1).mean())
            history.append(round(1000 * dist, 3))
            if best is None or dist <= best[0]:  # (equal: the best again, after a step back)
                if best is not None and dist < best[0]:
                    scale = min(1.0, 1.5 * scale)
                # (not right after a step back: that revisits the best, whose half step is
                # still to be tried)
                settled = best is not None and not backed and best[0] - dist < POSE_TOL
                best, backed = (dist, R.copy(), t.copy(), rv.clone(), dict(shape)), False
                at_best = (X, Jx)
                if settled:  # converged: a further step moves it by less than 0.05 mm
                    return best, history, True
            else:  # the step made it worse: back to the best, half the step
                _, R, t, rv, shape = best
                R, t, rv, shape, scale = R.copy(), t.copy(), rv.clone(), dict(shape), 0.5 * scale
                backed = True
                continue
            Jp = placed_jacobian(X - X.mean(0), Jx)
            Jf = Jp.reshape(-1, Jp.shape[2]) / np.sqrt(len(X))
            H, g = Jf.T @ Jf, Jf.T @ (r.reshape(-1) / np.sqrt(len(X)))
            now = np.array([shape[k] for k in names])
            reg = np.r_[np.zeros(6), stiff, sh_prior]
            g = g + reg * np.r_[np.zeros(6), rv.numpy().ravel(), now - ref]
            H = H + np.diag(reg)
            delta = np.linalg.solve(H + 1e-4 * np.diag(np.diag(H)) + 1e-12 * np.eye(len(H)), -g)
            delta = delta / max(1.0, float(np.max(np.abs(delta) / (scale * trust))))
            ctr = X.mean(0)
            Q = rotvec_matrix(torch.from_numpy(delta[:3])).numpy()
            R, t = Q @ R, Q @ (t - ctr) + ctr + delta[3:6]
            rv = rv + torch.from_numpy(delta[6:6 + k3]).float().reshape(rv.shape)
            new = np.clip(now + delta[6 + k3:], lo, hi)
            shape.update({k: float(new[i]) for i, k in enumerate(names)})
        return best, history, False

    # the runs race on the coarse targets for POSE_RACE steps (their common start evaluated
    # once); the one nearest the skin (each run's best: the last step may have overshot)
    # goes on on all targets until it settles
    start = evaluate(coarse, R, t, rv, shape) if any(0 not in g for g in POSE_GRIDS) else None
    runs = [descend(coarse, g, R, t, rv, dict(shape), min(POSE_RACE, steps),
                    first=None if 0 in g else start) for g in POSE_GRIDS]
    lead = min(runs, key=lambda run: run[0][0])
    race_s = time.perf_counter() - t_start

    def finish() -> BodyFit:
        t1 = time.perf_counter()
        (_, R, t, rv, shape), history, _ = lead
        if steps > POSE_RACE:
            (_, R, t, rv, shape), more, _ = descend(fine, (), R, t, rv, dict(shape),
                                                    steps - POSE_RACE)
            history = history + more
        pose = body.pose_tensor(rv.detach())
        (V_fit, V_st), (T_fit, T_st) = body.exact(shape, torch.cat([pose, body.base]))
        rvn = rv.double().numpy()
        angles = group_angles_deg(body.group_of, rvn)
        report = {"pose_difference_deg": angles, "mean_distance_mm_per_step": history,
                  "race_mean_distance_mm": [round(1000 * run[0][0], 3) for run in runs],
                  "shape": {k: round(v, 4) for k, v in body.anny_values(shape).items()},
                  "seconds": round(race_s + time.perf_counter() - t1, 3)}
        return BodyFit(shape=shape, rotvecs=rvn, rotation=R, translation=t, vertices=V_fit,
                       standing=V_st, pose=pose, standing_pose=body.base, transforms=T_fit,
                       standing_transforms=T_st, report=report)

    return PoseRace(1000.0 * lead[0][0], race_s, finish)


class _Targets(NamedTuple):
    """Target points of the pose fit: ``y`` (s, 3) on the skin, ``ids`` (n,) the Anny vertices
    under them, ``points`` the map of Anny vertices ``ids`` ((P,) n, 3, float32) to the target
    points ((P,) s, 3, float64, each a fixed barycentric blend of an Anny triangle's corners),
    ``local``: :meth:`~.body.PosableBody.local_tables` at ``ids``."""

    y: np.ndarray
    ids: np.ndarray
    points: object
    local: tuple


def _target_ids(body: PosableBody, sub: np.ndarray):
    """The Anny vertices ``ids`` (n,) under the template vertices ``sub`` (s,) and each one's
    triangle corners as rows of ``ids`` (s, 3)."""
    tri = body.faces[body.corr.face_ids[sub]]                          # (s, 3) Anny vertices
    ids, loc = np.unique(tri, return_inverse=True)
    return ids, loc.reshape(tri.shape)


def _targets(body: PosableBody, sub: np.ndarray, y: np.ndarray, local) -> _Targets:
    """The :class:`_Targets` of the template vertices ``sub`` (s,) at ``y`` (s, 3); ``local``:
    the local changes' tables (:meth:`~.body.PosableBody.local_tables`: Anny blends one target
    per side, so each change is linear on either side) at these targets' Anny vertices, or
    the :class:`_Targets` of a superset of ``sub`` whose tables hold them."""
    ids, loc = _target_ids(body, sub)
    if isinstance(local, _Targets):  # the rows of ids in the superset's tables
        rows = np.minimum(np.searchsorted(local.ids, ids), len(local.ids) - 1)
        if not np.array_equal(local.ids[rows], ids):
            raise ValueError("the targets' Anny vertices are not all in the superset's")
        rows = torch.from_numpy(rows)
        local = (local.local[0][:, :, rows], local.local[1])
    loc = torch.from_numpy(loc)
    bary = torch.from_numpy(body.corr.barycentrics[sub]).float()

    def points(V):
        V = torch.as_tensor(V, dtype=torch.float32)
        return sum(V[..., loc[:, c], :] * bary[:, c, None] for c in range(3)).double().numpy()

    return _Targets(y, ids, points, local)


def _best_build(body: PosableBody, shape: dict, rv, R, t, tg: _Targets) -> dict:
    """``shape`` or the entry of the build grid (:data:`~.body.SHAPE_GRID` over weight,
    muscle and proportions, the rest of ``shape`` kept) whose body in the pose ``rv`` and
    placement (R, t) lies nearest the targets ``tg``, by mean distance."""
    rows, V = body.builds(shape, rv, tg.ids, POSE_SHAPE_GRID, first=True)
    X = anny_to_template(tg.points(V)) @ R.T + t                         # (B, s, 3)
    return rows[int(np.argmin(np.linalg.norm(X - tg.y, axis=2).mean(1)))]


@dataclass(frozen=True)
class Unposed:
    """A skin in template topology brought to the model's standing pose.

    ``skin`` (23752, 3): standing, in the model frame (aligned as
    :func:`~tailorme.core.align.align_skin` aligns); ``map``: the :class:`StandingMap`;
    ``align`` (4, 4): population frame -> model frame; ``report``: pose difference removed
    per joint group (degrees), the pose fit's mean distance (mm), seconds."""

    skin: np.ndarray
    map: StandingMap
    align: np.ndarray
    report: dict = field(default_factory=dict)

    def to_posed(self, standing: np.ndarray) -> np.ndarray:
        """A standing skin (23752, 3) in the model frame (e.g. the fitter's or the editor's
        result for :attr:`skin`) -> the input skin's pose and frame."""
        A = self.align
        x = (np.asarray(standing, dtype=np.float64) - A[:3, 3]) @ A[:3, :3]
        return self.map.to_posed(x)


@dataclass(frozen=True)
class UnposeRace:
    """:func:`unpose_skin` stopped after the pose fit's race (:class:`PoseRace`: its
    ``distance_mm`` and ``seconds``); ``finish()`` -> the :class:`Unposed` that
    :func:`unpose_skin` gives (the same, bit for bit)."""

    distance_mm: float
    seconds: float
    finish: Callable[[], Unposed]


def unpose_skin(skin: np.ndarray, template: Template, sex: str, *,
                name: str = "skin") -> Unposed:
    """Bring a skin (23752, 3) in template topology (metres, +y up, e.g. a checked
    :func:`~tailorme.core.meshio.load_scan` skin) from its own pose (arms raised or lowered,
    elbows bent, head turned) to the model's standing pose; :meth:`Unposed.to_posed` puts a
    result back. ``sex`` picks the posable body."""
    return race_unpose(skin, template, sex, name=name).finish()


def race_unpose(skin: np.ndarray, template: Template, sex: str, *,
                name: str = "skin") -> UnposeRace:
    """:func:`unpose_skin` as far as its pose fit's race (:func:`race_pose_to_skin`): where
    two posable bodies compete for a scan, the nearer can go on alone."""
    t0 = time.perf_counter()
    body = posable_body(template, sex)
    race = race_pose_to_skin(body, skin, template)
    race_s = time.perf_counter() - t0

    def finish() -> Unposed:
        t1 = time.perf_counter()
        fit = race.finish()
        smap = standing_map(body, fit)
        standing = smap.to_standing(skin)
        aligned, rep = align_skin(standing, template, name=name)
        report = {**fit.report, "alignment": {k: rep[k] for k in ("yaw_deg", "translation_m")},
                  "seconds": round(race_s + time.perf_counter() - t1, 3)}
        return Unposed(skin=aligned, map=smap, align=np.asarray(rep["transform"]),
                       report=report)

    return UnposeRace(race.distance_mm, race_s, finish)
