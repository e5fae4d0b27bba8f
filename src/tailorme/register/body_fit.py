"""Fitting the posable body (:mod:`.body`) to a scan in its own standing pose, by shape and
pose: the body fit of scan registration (paper section 3.1).

The fit minimises robust closest-point losses both ways (:mod:`.losses`: Geman-McClure,
point-to-plane with a small point-to-point part), with pairs farther than three robust scales
or with disagreeing normals dropped, so that holes (where the body has no scan surface),
clutter and noise do not pull it. For speed the loop does not run Anny's whole forward pass:
the rest shape (vertices and bone poses) is linearised in the phenotypes by one batched
finite difference per round and posed by :meth:`.body.PosableBody.jacobian`.

Basins: closest-point costs let a limb's surface slide along itself (a leg lengthened by
standing on tiptoe and shortened at the thigh fits the same surface), so the fit is run from
the three best entries of the coarse build grid and the one with the lowest final cost is
kept (the cost ranks them as the vertex error against the truth does in most of the bench's
cases); then the place of the knees and elbows along their limbs (:data:`SPLITS`: thigh
longer and shank shorter, or the reverse) is tried and refitted, the lowest cost kept; and
on a floor the whole soles, not only the lowest points, stand on it.

Frames: the fit works in the canonical scan frame (template orientation: +y up, facing +z).
"""

from __future__ import annotations

import time

import numpy as np
import torch

from ..mesh.geometry import vertex_normals
from ..population.correspondence import anny_to_template, reference_phenotype
from .body import (LOCAL_PRIOR, PHEN_PRIOR, PHENOTYPES, POSE_PRIOR, SHAPE_GRID, BodyFit,
                   PosableBody, group_angles_deg, rotvec_matrix)
from .losses import ScanPoints, chamfer, chamfers, floor_centre, normal_equations, rigid_icp

#: (robust scale m, Gauss-Newton steps, local changes free) of the fit's rounds; the shape
#: is re-linearised at the start of each.
ROUNDS = ((0.10, 3, False), (0.05, 3, False), (0.02, 3, True), (0.01, 2, True),
          (0.006, 2, True))
#: Limb length splits tried after the fit, one pass per SPLIT_STEPS entry (local change pairs:
#: one longer by the step, the other shorter, and the reverse), each refitted by the last
#: SPLIT_ROUNDS rounds; the lowest final cost, the fit's own refitted the same way included,
#: is kept and starts the next pass (a step of 0: the own refit only). A limb's surface
#: slides along itself: where the knee or elbow sits is what Gauss-Newton does not move on
#: its own. Passes 0.6 / 0.3 / 0.15 against 0.6 then two own refits, 7 of the bench's
#: cases: 7.3 against 7.8 mm mean vertex error; two own refits after them: 3.7 -> 3.1 mm over
#: all 23. The fit is still converging there (each own refit is 4 Gauss-Newton iterations at
#: the finest scales): on 6 of the cases above 3 mm, 2, 4 and 6 own refits gave 4.8, 4.2 and
#: 4.0 mm mean, and the cost flattens after about 8 (``bench/README.md``).
SPLITS = (("measure-upperleg-height-incr", "measure-lowerleg-height-incr"),
          ("measure-upperarm-length-incr", "measure-lowerarm-length-incr"))
SPLIT_STEPS, SPLIT_ROUNDS = (0.6, 0.3, 0.15) + (0.0,) * 8, 2
#: Scan points (at most, about) of the grids over facing, build and arm pose.
GRID_POINTS = 4000
#: Ranks (by chamfer) of the build-grid entries the Gauss-Newton rounds start from; the fit
#: with the lowest final cost is kept. On 23 synthetic scans (``bench/register.py``) the final
#: cost ranks the starts as their vertex error against the truth does in most cases; see
#: ``bench/README.md`` for what 1, 3 and 6 starts gave.
START_RANKS = (0, 1, 2)
#: Largest change per Gauss-Newton step: rotation (rad), translation (m), phenotype, local
#: change (each parameter; the whole step is scaled down to the tightest).
MAX_STEP = (0.12, 0.03, 0.08, 0.15)
DEBUG: tuple = ()


def fit_body(body: PosableBody, points: np.ndarray, normals: np.ndarray, oriented: bool,
             height: float, seed: int = 0, rounds=ROUNDS, log=None,
             floor: bool = False, try_turned: bool = True, start: int | None = None) -> BodyFit:
    """Fit the posable body to scan points (k, 3) with normals (k, 3) in the canonical frame
    (floor or lowest point at y = 0, pelvis over the origin; ``oriented``: whether the
    normals' signs are known; ``floor``: the body stands on the plane y = 0; ``try_turned``:
    whether the scan may face -z, decided by the fit); ``height`` of the scan (m) starts the
    height phenotype; ``start``: fit from this rank of the build grid only (default: each of
    :data:`START_RANKS`, the lowest final cost kept). -> :class:`BodyFit`."""
    t_start = time.perf_counter()
    scan = ScanPoints(points, normals, oriented)
    # the grids before Gauss-Newton compare coarse alternatives: a few thousand points do
    step = max(1, len(points) // GRID_POINTS)
    coarse = ScanPoints(points[::step], normals[::step], oriented)
    shape = {k: 0.0 for k in body.params}
    shape.update(reference_phenotype(body.sex, float(np.clip(height, 1.3, 2.1))))
    rv = torch.zeros(len(body.bones), 3)
    ids = body.fit_ids
    rest_v, rest_bp = body.rest(shape, ids)
    with torch.no_grad():
        V = body.skin(rest_v, rest_bp, body.pose_tensor(rv), ids)[0]
    Vt = anny_to_template(V.double().numpy())
    # facing: the front end's guess or turned around, whichever fits better after rigid ICP
    best, scores = None, {}
    for yaw in (0.0, 180.0) if try_turned else (0.0,):
        c, s = np.cos(np.radians(yaw)), np.sin(np.radians(yaw))
        Ry = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
        X = Vt @ Ry.T
        X = X - floor_centre(X)
        R, t = rigid_icp(X, coarse)
        scores[yaw] = chamfer(X @ R.T + t, coarse)
        if best is None or scores[yaw] < scores[best[0]]:
            best = (yaw, R @ Ry, R @ (-floor_centre(Vt @ Ry.T)) + t)
    yaw0, R0, t0 = best
    if log:
        log("facing: " + ", ".join(f"chamfer {v:.3f} turned by {k:.0f} deg"
                                   for k, v in scores.items()))
    # build: a coarse grid over weight x muscle x proportions (Anny blends these between
    # anchor targets, where Gauss-Newton from the average body can settle on the wrong side);
    # the START_RANKS best of it are each fitted, and the lowest final cost is kept
    starts = [shape]
    if SHAPE_GRID:
        rows, V = body.builds(shape, rv, ids)
        sc = []
        for v in V:
            Xv = anny_to_template(v) @ R0.T
            sc.append(chamfer(Xv - floor_centre(Xv) + floor_centre(Vt @ R0.T + t0), coarse))
        order = np.argsort(sc, kind="stable")
        ranks = START_RANKS if start is None else (start,)
        starts = [rows[order[i]] for i in ranks]
        if log:
            log("build: " + "; ".join(f"weight {r['weight']}, muscle {r['muscle']}, proportions "
                                      f"{r['proportions']} (chamfer {sc[order[i]]:.3f})"
                                      for i, r in zip(ranks, starts)))
    fits = [_gauss_newton(body, scan, coarse, s0, R0, t0, rounds, floor, log) for s0 in starts]
    costs = [f[4][-1] for f in fits]
    shape, rv, R, t, history = fits[int(np.argmin(costs))]
    shape, rv, R, t, more, splits = _limb_splits(body, scan, coarse, shape, rv, R, t, rounds,
                                                 floor, log)
    history = history + more
    pose = body.pose_tensor(rv.detach())
    (V_fit, V_st), (T_fit, T_st) = body.exact(shape, torch.cat([pose, body.base]))
    rvn = rv.double().numpy()
    angles = group_angles_deg(body.group_of, rvn)
    report = {"shape": {k: round(v, 4) for k, v in body.anny_values(shape).items()},
              "facing_turned": yaw0 != 0.0, "facing_chamfer": scores,
              "pose_difference_deg": angles, "loss_per_round": history,
              "starts": [{"build": {k: s0[k] for k in ("weight", "muscle", "proportions")},
                          "cost": c, "kept": i == int(np.argmin(costs))}
                         for i, (s0, c) in enumerate(zip(starts, costs))],
              "limb_splits": splits,
              "seconds": round(time.perf_counter() - t_start, 3)}
    return BodyFit(shape=shape, rotvecs=rvn, rotation=R, translation=t, vertices=V_fit,
                   standing=V_st, pose=pose, standing_pose=body.base, transforms=T_fit,
                   standing_transforms=T_st, report=report)


def _limb_splits(body, scan, coarse, shape, rv, R, t, rounds, floor, log):
    """The passes of :data:`SPLIT_STEPS` over :data:`SPLITS` after a fit (``shape``, pose
    ``rv``, placement R, t): (shape, rv, R, t, cost per refit round, JSON-ready candidates)."""
    history, report = [], []
    for n_pass, step in enumerate(SPLIT_STEPS if SPLITS and SPLIT_ROUNDS and body.local else ()):
        cands = [dict(shape)]
        for a, b in SPLITS if step else ():     # step 0: the fit's own refit only
            if a in shape and b in shape:
                for d in (step, -step):
                    cands.append(dict(shape, **{a: float(np.clip(shape[a] + d, -1.0, 1.0)),
                                                b: float(np.clip(shape[b] - d, -1.0, 1.0))}))
        tables = body.local_tables(shape, ids=body.fit_ids)  # the candidates share them
        refits = [_gauss_newton(body, scan, coarse, c0, R, t, rounds[-SPLIT_ROUNDS:], floor,
                                None, rv0=rv, tables=tables) for c0 in cands]
        k = int(np.argmin([f[4][-1] for f in refits]))
        report += [{"pass": n_pass, "step": step, "cost": f[4][-1], "kept": i == k,
                    "start": {n: round(c0[n], 3) for pair in SPLITS for n in pair if n in c0}}
                   for i, (c0, f) in enumerate(zip(cands, refits))]
        shape, rv, R, t, more = refits[k]
        history += more
        if log:
            log(f"limb splits +-{step}: kept candidate {k} of {len(cands)} (cost {more[-1]:.3e})")
    return shape, rv, R, t, history, report


def _gauss_newton(body, scan, coarse, shape, R0, t0, rounds, floor, log, rv0=None,
                  tables=None):
    """The arm grid and the Gauss-Newton rounds of :func:`fit_body` from the build ``shape``
    (its local changes included) and rigid placement (R0, t0), or from the pose ``rv0``
    (k, 3) without the arm grid: (shape, rotation vectors (k, 3), R, t, cost per round).
    ``tables``: :meth:`PosableBody.local_tables` of ``shape``'s phenotypes at
    :attr:`PosableBody.fit_ids`, when known."""
    ids = body.fit_ids
    rv = torch.zeros(len(body.bones), 3) if rv0 is None else torch.as_tensor(rv0).float()
    # arms: a coarse grid over abduction x elbow flexion per side before Gauss-Newton, which
    # from the standing pose stops at about half of a bent elbow (the hand pairs with the hip)
    if rv0 is None:
        rest_v, rest_bp = body.rest(shape, ids)
    for side in ("l", "r") if rv0 is None else ():
        RV, grid = body.arm_grid(rv, side)
        with torch.no_grad():
            V = body.batch(RV, rest_v, rest_bp, ids).double().numpy()
        sc = chamfers(anny_to_template(V) @ R0.T + t0, coarse)
        rv = RV[int(np.argmin(sc))].clone()
        if log:
            log(f"arm {side}: abduction {np.degrees(grid[int(np.argmin(sc))]).round(0)} "
                f"(chamfer {min(sc):.3f})")
    R, t = R0, t0
    n_ph, L = len(PHENOTYPES), len(body.local)
    sd = np.array([body.params[k].sd for k in body.local])
    ph_prior = np.array([PHEN_PRIOR.get(k, 0.0) for k in PHENOTYPES])
    ph_ref = np.array([shape[k] for k in PHENOTYPES])
    ph_lo = np.array([body.params[k].bounds[0] for k in PHENOTYPES])
    ph_hi = np.array([body.params[k].bounds[1] for k in PHENOTYPES])
    stiff = np.repeat(body.stiffness.numpy(), 3) * POSE_PRIOR
    k3 = len(stiff)
    trust = np.r_[np.full(3, MAX_STEP[0]), np.full(3, MAX_STEP[1]), np.full(k3, MAX_STEP[0]),
                  np.full(n_ph, MAX_STEP[2]), np.full(2 * L, MAX_STEP[3])]
    tv = body.local_tables(shape, ids=ids) if tables is None else tables
    c = np.array([shape.get(k, 0.0) for k in body.local])   # local changes, signed
    history = []
    for sigma, iters, local in rounds:
        # linearised at the corners of the faces around the fit's vertices only (its rows
        # are the whole body's bit for bit), which give their rest normals
        ring, at, ring_faces = body.fit_ring
        v_ph, dV_ph, bp_ph, dP_ph = body.linearise(shape, ids=ring)
        n_rest = vertex_normals(v_ph.double().numpy(), ring_faces, weighting="area")[at]
        v_ph = v_ph[at]
        dV = torch.cat([dV_ph[:, at], tv[0][0], tv[0][1]])    # (6 + 2L, n, 3)
        dP = torch.cat([dP_ph, tv[1][0], tv[1][1]])
        p0 = np.array([shape[k] for k in PHENOTYPES])
        dph = np.zeros(n_ph)
        cp0, cm0 = np.maximum(c, 0.0), np.maximum(-c, 0.0)   # the linearisation's own
        for _ in range(iters):
            cp, cm = np.maximum(c, 0.0), np.maximum(-c, 0.0)
            coef = torch.from_numpy(np.r_[dph, cp - cp0, cm - cm0]).float()
            lin = (v_ph + torch.einsum("k,knj->nj", coef, dV),  dV,
                   bp_ph + torch.einsum("k,kxij->xij", coef, dP), dP)
            with torch.no_grad():
                V, J, T0 = body.jacobian(rv, lin, ids)
                A = body.blend(T0, ids)[:, :, :3]   # the skinning rotations, for the normals
            X = anny_to_template(V.double().numpy()) @ R.T + t
            # (P, n, 3); turned in torch before the float64 copy: exact, 4x faster than after
            Jx = anny_to_template(J).double().numpy() @ R.T
            N = anny_to_template(np.einsum("nij,nj->ni", A.double().numpy(), n_rest)) @ R.T
            N /= np.linalg.norm(N, axis=1, keepdims=True)
            H, g, cost = normal_equations(X, Jx, N, scan, sigma,
                                           body.sole if floor else None)
            # priors: pose (about the standing pose), phenotypes, local changes (per side)
            reg = np.r_[np.zeros(6), stiff, ph_prior, np.tile(LOCAL_PRIOR / sd ** 2, 2)]
            off = np.r_[np.zeros(6), rv.numpy().ravel(), p0 + dph - ph_ref, cp, cm]
            # a local change moves on the side it is on (both sides are open at zero); all
            # stay put in the first rounds, where they would bend the body to a wrong pose
            frozen = np.r_[np.zeros(6 + k3 + n_ph, bool), (c < 0) | (not local),
                           (c > 0) | (not local)]
            H = H + np.diag(reg + 1e3 * frozen * np.diag(H).max())
            g = g + reg * off
            step = np.linalg.solve(H + 1e-3 * np.diag(np.diag(H)) + 1e-9 * np.eye(len(H)), -g)
            # a trust region: no parameter jumps into another basin in one step
            step = step / max(1.0, float(np.max(np.abs(step) / trust)))
            dw, dt = step[:3], step[3:6]
            ctr = X.mean(0)
            Q = rotvec_matrix(torch.from_numpy(dw)).numpy()
            R, t = Q @ R, Q @ (t - ctr) + ctr + dt
            rv = rv + torch.from_numpy(step[6:6 + k3]).float().reshape(rv.shape)
            dph = np.clip(dph + step[6 + k3:6 + k3 + n_ph], ph_lo - p0, ph_hi - p0)
            cp = np.maximum(cp + step[6 + k3 + n_ph:6 + k3 + n_ph + L], 0.0)
            cm = np.maximum(cm + step[6 + k3 + n_ph + L:], 0.0)
            c = np.clip(cp - cm, -1.0, 1.0)
            if log and DEBUG:
                log(f"  cost {cost:.3e} " + " ".join(
                    f"{g} {np.degrees(np.linalg.norm(rv[i].numpy())):.1f}"
                    for i, g in enumerate(body.group_of) if g in DEBUG))
        shape = {**{k: float(p0[i] + dph[i]) for i, k in enumerate(PHENOTYPES)},
                 **{k: float(c[i]) for i, k in enumerate(body.local)}}
        history.append(float(cost))
        if log:
            log(f"body fit, robust scale {sigma * 1000:.0f} mm: cost {cost:.3e}")
    return shape, rv, R, t, history
