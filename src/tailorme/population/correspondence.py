"""Dense correspondence Anny body model -> TailorMe skin, computed once per sex.

The template mean skin is registered onto an adult reference Anny body (PyPI ``anny``) and each
template vertex is stored as barycentrics on an Anny triangle plus an offset along the
interpolated normal of the posed Anny body, so that any Anny body posed with the fitted arm/hand
pose becomes a template-topology skin in ~1-2 ms (:func:`to_template`, :func:`anny_skins`).

Registration: similarity (height ratio, floor, torso centre, rigid ICP); Adam fit of Anny's 52
arm/hand bone rotations on a hand + body chamfer (arm angle, thumb and fingers); non-rigid ICP
(:func:`tailorme.mesh.nricp.fit_surface`: strain-weighted membrane, softening schedule, closest
points both ways, one sparse Cholesky solve per iteration, local stiffening where triangles
flip); exact embedding. Anny's eyes, teeth/tongue, mouth cavity and separate toes, absent from
the template, are downweighted and left out of the residuals. Frames: Anny is z-up facing -y,
the template y-up facing +z: ``tm = (x_a, z_a, -y_a)``.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
import warnings
from pathlib import Path

import numba as nb
import numpy as np
import torch
from scipy.spatial import cKDTree

from ..cache import cache_path, cached_arrays, input_key
from ..errors import InvalidInputError, TailorMeError
from ..core.io import atomic_path
from ..core.sex import Sex
from ..mesh.closest import NearestFaces, closest_point_on_triangles
from ..mesh.geometry import adjacency, enclosed_volume, face_normals, vertex_normals
from ..mesh.nricp import fit_surface, flipped
from .anny_import import import_anny, import_roma

#: corr-2: the nearest-face search and surface fit of mesh/closest and mesh/nricp (63c9a0d) and
#: SuperLU in the NRICP solves (65cf8fd) changed the result without a new version; caches made
#: before them are not reused. The result also differs between CPUs (BLAS / ATen kernels move
#: the armpit by up to 6 mm): a population rebuilds bit for bit only with its correspondence.
ALGO_VERSION = "corr-2"
N_ANNY = 13718
#: Anny's gender phenotype of each sex
GENDER = {"male": 0.0, "female": 1.0}
REFERENCE_AGE = 0.8  # ~40 years on Anny's calibrated age curve (adults are 0.77-0.83)
ARM_BONES = ("clavicle", "shoulder01", "upperarm", "lowerarm", "wrist", "finger", "metacarpal")
HAND_BONES = ("wrist", "finger", "metacarpal")
EYE_LABELS = ("eye_cavity.L", "eye_cavity.R", "eye_front.L", "eye_back.L", "eye_front.R",
              "eye_back.R")
#: Three bodies besides the reference for :func:`mapping_report`
OTHER_PHENOTYPES = (dict(height=0.6, weight=0.9, muscle=0.3),
                    dict(height=0.1, weight=0.1, muscle=0.9, proportions=0.2),
                    dict(age=0.7, weight=0.75, height=0.4, gender=0.5))
_FRAME = np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])  # tm = _FRAME @ anny, det +1
_MODELS: dict = {}
_PARTS: dict = {}
_REF: dict = {}


def _is_torch(x) -> bool:
    return isinstance(x, torch.Tensor)


def _stats_mm(d) -> dict:
    """mean / p95 / max of distances ``d`` (metres) in mm."""
    d = np.asarray(d) * 1000.0
    return dict(mean=float(d.mean()), p95=float(np.percentile(d, 95)), max=float(d.max()))


def _swap(x, idx, sign):
    cols = [s * x[..., i] for i, s in zip(idx, sign)]
    return torch.stack(cols, dim=-1) if _is_torch(x) else np.stack(cols, axis=-1)


def anny_to_template(x):
    """Anny frame (z up, facing -y) -> template frame (y up, facing +z): (x, z, -y)."""
    return _swap(x if _is_torch(x) else np.asarray(x), (0, 2, 1), (1, 1, -1))


def template_to_anny(x):
    """Template frame -> Anny frame: (x, -z, y), the inverse of :func:`anny_to_template`."""
    return _swap(x if _is_torch(x) else np.asarray(x), (0, 2, 1), (1, -1, 1))


def _check_sex(sex: str) -> float:
    return GENDER[Sex.parse(sex).value]


def anny_model(sex: str | None = None, local_changes: str = "none",
               skinning: str | None = None):
    """The float32 Anny model, built once per process (``local_changes`` "none"/"default").

    ``sex`` is only checked (it is a phenotype). ``skinning``: Anny's ``skinning_method``
    (None: its default, NVIDIA Warp's LBS kernel, the fastest for batches; ``"lbs"``: a dense
    torch LBS, the same vertices within 3e-7 m, which spares a process that skins one body
    at a time importing and loading Warp: 0.7 s of a cold registration on 2 cores). The
    first construction on a machine builds a ~1 GB cache in ``$ANNY_CACHE_DIR`` (default
    ``~/.cache/anny``, 60-95 s)."""
    if sex is not None:
        _check_sex(sex)
    key = (local_changes, skinning)
    if key not in _MODELS:
        try:
            anny = import_anny()
        except ImportError as exc:  # pragma: no cover - anny is a dependency
            raise TailorMeError(f"the Anny body model is missing ({exc}): pip install anny") \
                from None
        model = anny.Anny(local_changes=local_changes, skinning_method=skinning)
        model = model.to(dtype=torch.float32).eval()
        for p in model.parameters():
            p.requires_grad_(False)
        _MODELS[key] = model
    return _MODELS[key]


def _inputs(model, phen: dict, local: dict | None, batch: int | None):
    """Anny's phenotype and local-change keyword tensors of :func:`posed`'s arguments."""

    def tensors(d, labels, what):
        out = {}
        for k, v in d.items():
            if k not in labels:
                raise InvalidInputError(f"unknown Anny {what} {k!r} (use {list(labels)[:8]}...)")
            t = torch.tensor(np.array(v, dtype=np.float32).reshape(-1))
            out[k] = t.expand(batch) if batch and t.numel() == 1 else t
        return out

    return (tensors(phen, model.phenotype_labels, "phenotype"),
            tensors(local, model.local_change_labels, "local change") if local else None)


def posed(model, phen: dict, pose=None, local: dict | None = None, batch: int | None = None,
          outputs: bool = False):
    """Anny's forward pass: posed vertices (B, 13718, 3), torch, Anny frame (or Anny's whole
    output dict with ``outputs``).

    ``phen`` maps phenotype labels to scalars or (B,) values, ``local`` local-change labels
    likewise (needs the ``local_changes="default"`` model); scalars broadcast to ``batch``;
    ``pose`` (B, 104, 4, 4) or None (Anny's rest pose).
    """
    ph, lc = _inputs(model, phen, local, batch)
    kw = {"local_changes_kwargs": lc} if lc else {}
    out = model(pose_parameters=pose, phenotype_kwargs=ph, **kw)
    return out if outputs else out["vertices"]


def rest_model(model, phen: dict, local: dict | None = None, batch: int | None = None):
    """Anny's rest shape alone: rest vertices (B, 13718, 3) and rest bone poses
    (B, 104, 4, 4), torch, Anny frame; arguments as :func:`posed`. The same values as
    :func:`posed`'s ``rest_vertices`` / ``rest_bone_poses`` (bit for bit) without posing and
    skinning every vertex: 0.6x its time for the 7 bodies of a linearisation."""
    out = model.get_rest_model(blend_coefficients(model, phen, local, batch))
    return out["rest_vertices"], out["rest_bone_poses"]


def blend_coefficients(model, phen: dict, local: dict | None = None,
                       batch: int | None = None) -> torch.Tensor:
    """Anny's blend shape coefficients (B, A) of :func:`posed`'s arguments: the values of
    Anny's ``get_phenotype_blendshape_coefficients`` (test) with the two sides of the local
    changes set by one product, where Anny loops over its 254 labels in Python (13.5 -> 2 ms
    for the 7 bodies of a linearisation, on 2 cores)."""
    from anny.models.phenotype import phenotype_blendshape_weights

    ph, lc = _inputs(model, phen, local, batch)
    B = max([len(v) for v in (*ph.values(), *(lc or {}).values())], default=1)
    labels = list(model.phenotype_labels)
    P = torch.full((B, len(labels)), 0.5, dtype=model.dtype)
    for k, v in ph.items():
        P[:, labels.index(k)] = v
    groups = [phenotype_blendshape_weights(P, labels, model.anchors,
                                           model.stacked_phenotype_blend_shapes_mask,
                                           extrapolate=model.extrapolate_phenotypes)]
    if model.phenotype_blendshape_projection is not None:
        groups[0] = groups[0] @ model.phenotype_blendshape_projection
    if model.facial_action_labels:
        groups.append(torch.zeros(B, len(model.facial_action_labels), dtype=model.dtype))
    if model.local_change_labels:
        L = torch.zeros(B, len(model.local_change_labels), dtype=model.dtype)
        where = {k: i for i, k in enumerate(model.local_change_labels)}
        for k, v in (lc or {}).items():
            L[:, where[k]] = v
        groups.append(torch.stack([L.clamp_min(0.0), (-L).clamp_min(0.0)], 2).reshape(B, -1))
    return torch.cat(groups, 1)


def vertex_subset(model, ids: np.ndarray):
    """A view of the Anny ``model`` whose rest vertices are only ``ids`` (k,), for
    :func:`rest_model` (its rest vertices (B, k, 3), the bone poses unchanged: Anny blends
    them from their own targets). Why: a pose fit reads a few thousand of the 13,718 vertices,
    and blending all of them (644 targets) was half of a rest model's time. The view shares
    every tensor but the two restricted ones; it is for :func:`rest_model` only (posing or
    moving it is undefined)."""
    import copy

    idx = torch.as_tensor(np.asarray(ids, dtype=np.int64))
    view = copy.copy(model)
    # instance attributes shadow the module's buffers of these names, and leave the model's
    # own buffers untouched (setting them through the module would write into the buffer
    # table the copy shares)
    object.__setattr__(view, "template_vertices", model.template_vertices[idx])
    object.__setattr__(view, "blendshapes", model.blendshapes[:, idx].contiguous())
    return view


def reference_phenotype(sex: str, target_height: float | None = None) -> dict[str, float]:
    """Adult reference: gender 0 (male) / 1 (female), age 0.8, muscle, weight, proportions 0.5,
    and the height phenotype making the body ``target_height`` m tall (default: the mean, 1.648)."""
    gender = _check_sex(sex)
    if target_height is None:
        from ..core.template import load_template
        target_height = float(np.ptp(load_template().mean_skin[:, 1]))
    key = (sex, round(float(target_height), 6))
    if key not in _REF:
        # Anny's dense LBS: a process that registers one scan imports and loads no Warp
        # (0.7 s on 2 cores; the same vertices within 3e-7 m)
        model = anny_model(skinning="lbs")
        base = dict(gender=gender, age=REFERENCE_AGE, muscle=0.5, weight=0.5, proportions=0.5)

        def err(h):
            with torch.no_grad():
                z = posed(model, dict(base, height=h))[0, :, 2].numpy()
            return float(np.ptp(z)) - target_height

        h0, h1, f0 = 0.2, 0.5, err(0.2)  # height is linear in the phenotype: secant steps
        for _ in range(4):
            f1 = err(h1)
            if abs(f1) < 1e-5:
                break
            h0, f0, h1 = h1, f1, h1 - f1 * (h1 - h0) / (f1 - f0)
        if not 0.0 <= h1 <= 1.0:
            raise InvalidInputError(f"height {target_height} m is outside Anny's adult range")
        _REF[key] = dict(base, height=float(h1))
    return dict(_REF[key])


def _parts(model=None) -> dict:
    """Vertex/face groups of the Anny mesh: components, hands, toes, eyes, mouth, teeth (the
    same for every variant of the model; on disk, keyed by Anny's version: its face
    segmentation is decoded from an image, 0.1 s of every pose step)."""
    if "parts" not in _PARTS:
        key = (import_anny().__version__, "anny-parts-1")
        _PARTS["parts"] = cached_arrays("anny_parts", key, lambda: _build_parts(model), False)
    return _PARTS["parts"]


def _build_parts(model=None) -> dict[str, np.ndarray]:
    # without ``model``: any one this process has built (a posable body's builds no second)
    model = model if model is not None else next(iter(_MODELS.values()), None) or anny_model()
    from anny.face_segmentation import get_face_segmentation_mask
    from scipy.sparse.csgraph import connected_components

    F = model.faces.cpu().numpy().astype(np.int64)
    _, comp = connected_components(adjacency(F, N_ANNY), directed=False)
    sizes = np.bincount(comp)
    fcomp = comp[F[:, 0]]
    body = int(sizes.argmax())
    dom = model.vertex_bone_indices.cpu().numpy()[
        np.arange(N_ANNY), model.vertex_bone_weights.cpu().numpy().argmax(1)]
    labels = np.array(model.bone_labels)[dom]
    hand = np.array([lb.startswith(HAND_BONES) for lb in labels])
    toe = np.char.startswith(labels, "toe")
    teeth = np.isin(fcomp, np.flatnonzero((sizes > 100) & (sizes < sizes.max())))  # + tongue
    eyes = get_face_segmentation_mask(model, list(EYE_LABELS)).cpu().numpy() | (
        (fcomp != body) & ~teeth)
    mouth = get_face_segmentation_mask(model, ["mouth_cavity"]).cpu().numpy()
    masked = eyes | mouth | teeth | toe[F].any(1)
    masked_v = np.isin(np.arange(N_ANNY), F[masked])
    return dict(
        faces=F, body_faces=np.flatnonzero(fcomp == body), target_faces=np.flatnonzero(~teeth),
        masked_faces=masked, body_v=np.flatnonzero(comp == body),
        cover=np.flatnonzero((comp == body) & ~masked_v),
        hands=np.flatnonzero(hand),
        arm_bones=np.array([i for i, b in enumerate(model.bone_labels)
                            if b.startswith(ARM_BONES)], dtype=np.int64))


def _similarity(X, Y, body):
    """Height-ratio scale, floor, torso centre, trimmed rigid ICP of X onto ``body``.
    -> (s, R, t, p0) with aligned = s (X - p0) R^T + t."""
    s = np.ptp(Y[:, 1]) / np.ptp(X[:, 1])

    def torso(Z):
        h = (Z[:, 1] - Z[:, 1].min()) / np.ptp(Z[:, 1])
        return Z[(h > 0.45) & (h < 0.7) & (np.abs(Z[:, 0]) < 0.15)].mean(0)

    cx, cy = torso(X), torso(Y)
    p0, t, R = np.array([cx[0], X[:, 1].min(), cx[2]]), np.array([cy[0], Y[:, 1].min(), cy[2]]), \
        np.eye(3)
    tree = cKDTree(body)
    for _ in range(15):
        A = s * (X - p0) @ R.T + t
        d, j = tree.query(A)
        keep = d < np.percentile(d, 90)
        a, b = A[keep], body[j[keep]]
        U, _, Wt = np.linalg.svd((a - a.mean(0)).T @ (b - b.mean(0)))
        Q = (U @ np.diag([1, 1, np.sign(np.linalg.det(U @ Wt))]) @ Wt).T
        R, t = Q @ R, Q @ (t - a.mean(0)) + b.mean(0)
    return s, R, t, p0


def _pose_matrix(rv, bones):
    roma = import_roma()
    P = torch.eye(4).repeat(1, 104, 1, 1)
    P[0, bones, :3, :3] = roma.rotvec_to_rotmat(rv)
    return P


def _fit_pose(model, phen, parts, X, hands_t, steps=200, lr=0.02, seed=0):
    """Arm/hand bone rotations (axis-angle, Adam) that make Anny's hands and body match X."""
    bones = torch.as_tensor(parts["arm_bones"])
    rv = torch.zeros(len(bones), 3, requires_grad=True)
    opt = torch.optim.Adam([rv], lr=lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps, eta_min=lr * 0.05)
    trees = (cKDTree(X[hands_t]), cKDTree(X))
    rng = np.random.default_rng(seed)
    for _ in range(steps):
        V = anny_to_template(posed(model, phen, _pose_matrix(rv, bones))[0])
        Vn = V.detach().numpy().astype(np.float64)
        loss = 1e-3 * (rv ** 2).sum()
        body = (rng.choice(parts["body_v"], 3000, replace=False),
                X[rng.choice(len(X), 3000, replace=False)])
        for (ids, tgt), tree, w in (((parts["hands"], X[hands_t]), trees[0], 1e4),
                                    (body, trees[1], 5e3)):
            src = torch.as_tensor(tree.data[tree.query(Vn[ids])[1]], dtype=torch.float32)
            near = ids[cKDTree(Vn[ids]).query(tgt)[1]]
            loss = loss + w * (((V[ids] - src) ** 2).sum(1).mean() + (
                (V[near] - torch.as_tensor(tgt, dtype=torch.float32)) ** 2).sum(1).mean())
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    with torch.no_grad():
        return _pose_matrix(rv, bones)


def _embed(P, Y, Yn, tri, bary, iters=8):
    """b, d with ``P = b . Y[tri] + d n(b)`` (n: normalised interpolated vertex normal), by a
    fixed point from the closest point (b may leave the triangle slightly; where it fails, the
    closest point is kept). -> b, d, error (m)."""
    a, e1, e2 = Y[tri[:, 0]], Y[tri[:, 1]] - Y[tri[:, 0]], Y[tri[:, 2]] - Y[tri[:, 0]]
    dot = lambda u, v: np.einsum("ij,ij->i", u, v)  # noqa: E731
    Gi = np.linalg.inv(np.stack([np.stack([dot(u, v) for v in (e1, e2)], -1) for u in (e1, e2)],
                                -2) + 1e-18 * np.eye(2))

    def offset(b):
        nrm = np.einsum("ni,nij->nj", b, Yn[tri])
        nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
        c = np.einsum("ni,nij->nj", b, Y[tri])
        d = dot(P - c, nrm)
        return nrm, d, np.linalg.norm(c + d[:, None] * nrm - P, axis=1)

    b = bary
    for _ in range(iters):
        nrm, d, _ = offset(b)
        q = P - d[:, None] * nrm - a
        uv = np.einsum("nij,nj->ni", Gi, np.stack([dot(q, e1), dot(q, e2)], -1))
        b = np.c_[1 - uv.sum(1), uv]
    (_, d0, err0), (_, d, err) = offset(bary), offset(b)
    good = (err < err0) & (b.min(1) > -0.5) & (b.max(1) < 1.5)
    return np.where(good[:, None], b, bary), np.where(good, d, d0), np.where(good, err, err0)


def _embed_all(P, Y, Yn, F, target, tol=1e-6):
    """:func:`_embed` on the closest triangle, then on other candidates where it misses."""
    fid, bary, _, _ = target.closest(P)
    bary, off, err = _embed(P, Y, Yn, F[fid], bary)
    bad = np.flatnonzero(err > tol)
    if len(bad):
        cand = target.candidates(P[bad])
        for f in cand.T:
            t = Y[F[f]]
            bj, dj, ej = _embed(P[bad], Y, Yn, F[f], closest_point_on_triangles(
                P[bad], t[:, 0], t[:, 1], t[:, 2]))
            i, ok = bad[ej < err[bad]], ej < err[bad]
            fid[i], bary[i], off[i], err[i] = f[ok], bj[ok], dj[ok], ej[ok]
    return fid, bary, off


def _register(template, sex: str, verbose: bool = False) -> "Correspondence":
    anny = import_anny()
    t0 = time.perf_counter()

    def log(msg):
        if verbose:
            print(f"[{time.perf_counter() - t0:6.1f} s] {msg}", flush=True)

    model = anny_model()
    parts = _parts(model)
    F = parts["faces"]
    phen = reference_phenotype(sex, float(np.ptp(template.mean_skin[:, 1])))
    with torch.no_grad():
        Y = anny_to_template(posed(model, phen)[0]).numpy().astype(np.float64)
    s, R, t, p0 = _similarity(template.mean_skin, Y, Y[parts["body_v"]])
    X = s * (template.mean_skin - p0) @ R.T + t
    log(f"aligned: scale {s:.4f}, height phenotype {phen['height']:.4f}")
    pose = _fit_pose(model, phen, parts, X, template.hands)
    with torch.no_grad():
        Y = anny_to_template(posed(model, phen, pose)[0]).numpy().astype(np.float64)
    log("arm/hand pose fitted")
    Yn, target, cover = vertex_normals(Y, F, weighting="area"), \
        NearestFaces(Y, F, parts["target_faces"]), parts["cover"]
    w_fwd = np.ones(len(X))
    w_fwd[template.toes], w_fwd[template.mouth] = 0.1, 0.3
    Xr = fit_surface(X, template.skin_faces, target, face_normals(Y, F), Y[cover], Yn[cover],
                     w_fwd, np.full(len(cover), 0.5), log=log)
    fid, bary, off = _embed_all(Xr, Y, Yn, F, target)
    corr = Correspondence(
        sex=sex, face_ids=fid.astype(np.int64), barycentrics=bary, offsets=off,
        pose=pose[0].numpy().astype(np.float32), phenotype=phen, scale=float(s), rotation=R,
        translation=t, origin=p0, registered=Xr, template_hash=template.hash,
        anny_version=anny.__version__, residuals={})
    res = _residuals(corr, template, Y, parts)
    res["seconds"] = time.perf_counter() - t0
    res["other_bodies"] = mapping_report(template, corr)
    log(f"residuals {json.dumps(res)}")
    return dataclasses.replace(corr, residuals=res)


def _residuals(corr, template, Y, parts) -> dict:
    """Point-to-surface residuals (mm) both ways, outside Anny's eyes/teeth/mouth/toes."""
    Xr, TF = corr.registered, template.skin_faces
    fid, _, _, d = NearestFaces(Y, parts["faces"], parts["target_faces"]).closest(Xr)
    keep = ~parts["masked_faces"][fid]
    keep[template.mouth] = keep[template.toes] = False
    d2 = NearestFaces(Xr, TF).closest(Y[parts["cover"]])[3]
    Xm = to_template(corr, template_to_anny(Y), placement=False)
    aligned = corr.scale * (template.mean_skin - corr.origin) @ corr.rotation.T + corr.translation
    off = np.abs(corr.offsets)
    return {"template_to_anny": _stats_mm(d[keep]), "template_to_anny_all": _stats_mm(d),
            "anny_to_template": _stats_mm(d2), "max_abs_offset_mm": float(off.max() * 1e3),
            "max_abs_offset_unmasked_mm": float(off[keep].max() * 1e3),
            "mapped_vs_registered": _stats_mm(np.linalg.norm(Xm - Xr, axis=1)),
            "registered_vs_mean": _stats_mm(np.linalg.norm(Xr - aligned, axis=1)),
            "flipped_vs_mean": int(flipped(Xm, template.mean_skin, TF).sum())}


def mapping_report(template, corr: "Correspondence", phenotypes=OTHER_PHENOTYPES) -> list:
    """Per phenotype (rest from the reference): triangles flipped vs the mapped reference and
    the template mean, quality 4 sqrt(3) A / sum l^2 (median, p1, count < 0.1), heights of
    skin and Anny body (m), volume ratio skin / Anny body component."""
    model, TF = anny_model(), template.skin_faces
    parts = _parts(model)
    phens = [dict(corr.phenotype)] + [dict(corr.phenotype, **p) for p in phenotypes]
    with torch.no_grad():
        V = posed(model, {k: [p[k] for p in phens] for k in corr.phenotype},
                   corr.pose_tensor(len(phens))).numpy().astype(np.float64)
    S, Y = to_template(corr, V, placement=False), anny_to_template(V)
    out = []
    for b, p in enumerate(phenotypes, start=1):
        e1, e2 = S[b][TF[:, 1]] - S[b][TF[:, 0]], S[b][TF[:, 2]] - S[b][TF[:, 0]]
        q = 2 * np.sqrt(3) * np.linalg.norm(np.cross(e1, e2), axis=1) / (
            (e1 ** 2).sum(1) + (e2 ** 2).sum(1) + ((e2 - e1) ** 2).sum(1))
        out.append(dict(
            phenotype=dict(p), flipped_vs_reference=int(flipped(S[b], S[0], TF).sum()),
            flipped_vs_mean=int(flipped(S[b], template.mean_skin, TF).sum()),
            quality_median=float(np.median(q)), quality_p1=float(np.percentile(q, 1)),
            quality_below_0_1=int((q < 0.1).sum()), height_skin=float(np.ptp(S[b][:, 1])),
            height_anny=float(np.ptp(Y[b][parts["body_v"], 1])),
            volume_ratio=float(enclosed_volume(S[b], TF)
                               / enclosed_volume(Y[b], parts["faces"][parts["body_faces"]]))))
    return out


@dataclasses.dataclass(frozen=True, eq=False)
class Correspondence:
    """Template skin embedded in Anny's surface (Anny topology, 27420 triangles).

    ``face_ids`` (23752,) Anny triangles, ``barycentrics`` (23752, 3) on them (sum 1, a few
    slightly outside), ``offsets`` (23752,) m along the posed body's interpolated normal,
    ``pose`` (104, 4, 4) float32 fitted "local-ref" pose (arm/hand bones), ``phenotype`` the
    reference; ``aligned = scale (mean_skin - origin) rotation^T + translation`` put the
    template onto Anny; ``registered`` (23752, 3) in that frame; ``residuals`` (mm)."""

    sex: str
    face_ids: np.ndarray
    barycentrics: np.ndarray
    offsets: np.ndarray
    pose: np.ndarray
    phenotype: dict
    scale: float
    rotation: np.ndarray
    translation: np.ndarray
    origin: np.ndarray
    registered: np.ndarray
    template_hash: str
    anny_version: str
    residuals: dict = dataclasses.field(default_factory=dict)

    def pose_tensor(self, batch: int = 1):
        """(batch, 104, 4, 4) float32 torch pose for Anny's forward."""
        return torch.from_numpy(self.pose).expand(batch, -1, -1, -1)


_ARRAYS = dict(face_ids=(-1,), barycentrics=(-1, 3), offsets=(-1,), pose=(104, 4, 4),
               rotation=(3, 3), translation=(3,), origin=(3,), registered=(-1, 3))


def _save(corr: Correspondence, path: Path) -> None:
    meta = dict(sex=corr.sex, phenotype=corr.phenotype, scale=corr.scale, algo=ALGO_VERSION,
                template_hash=corr.template_hash, anny_version=corr.anny_version,
                residuals=corr.residuals)
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        np.savez(fh, meta=np.array(json.dumps(meta)), **{k: getattr(corr, k) for k in _ARRAYS})


def _load(path: Path, template, sex: str) -> Correspondence:
    with np.load(path, allow_pickle=False) as z:
        meta = json.loads(str(z["meta"]))
        arr = {k: np.array(z[k]) for k in _ARRAYS}
    for k, shp in _ARRAYS.items():
        shp = tuple(template.n_skin if s == -1 else s for s in shp)
        if arr[k].shape != shp or not np.isfinite(arr[k]).all():
            raise ValueError(f"array {k} has shape {arr[k].shape}, expected {shp}")
    if (meta["sex"], meta["template_hash"], meta["algo"]) != (sex, template.hash, ALGO_VERSION):
        raise ValueError("it belongs to another sex, template or algorithm version")
    if arr["face_ids"].min() < 0 or arr["face_ids"].max() >= 27420 or not np.allclose(
            arr["barycentrics"].sum(1), 1.0, atol=1e-6):
        raise ValueError("face ids or barycentrics are invalid")
    return Correspondence(sex=sex, phenotype=meta["phenotype"], scale=float(meta["scale"]),
                          template_hash=meta["template_hash"], anny_version=meta["anny_version"],
                          residuals=meta["residuals"], **arr)


def correspondence_path(template, sex: str, cache_dir=None) -> Path:
    """The cache file (in ``cache_dir``, ``$TAILORME_CORR_CACHE`` or ``$TAILORME_CACHE``),
    keyed by template hash, anny version, algorithm version and sex."""
    anny = import_anny()
    parts = (template.hash, anny.__version__, ALGO_VERSION, sex)
    cache_dir = cache_dir or os.environ.get("TAILORME_CORR_CACHE")
    if not cache_dir:
        return cache_path("anny_corr", *parts)
    return Path(cache_dir).expanduser() / f"anny_corr-{input_key(*parts)}.npz"


def correspondence(template, sex: str, cache_dir: str | os.PathLike | None = None,
                   recompute: bool = False, verbose: bool = False) -> Correspondence:
    """The correspondence for ``sex``: computed once (~1 min), kept by ``template.derived`` and
    on disk (:func:`correspondence_path`); an unreadable cache warns and is rebuilt.

    ``residuals``: point-to-surface mm (mean/p95/max) ``template_to_anny`` (outside Anny's
    eyes/teeth/mouth cavity/separate toes and the template's mouth/toes),
    ``template_to_anny_all``, ``anny_to_template`` (Anny body outside those parts);
    ``max_abs_offset[_unmasked]_mm``, ``mapped_vs_registered``, ``registered_vs_mean``,
    ``flipped_vs_mean``, ``seconds``, ``other_bodies`` (:func:`mapping_report`)."""
    _check_sex(sex)
    if recompute:
        return _load_or_register(template, sex, cache_dir, recompute, verbose)
    return template.derived(("anny_corr", sex),
                            lambda: _load_or_register(template, sex, cache_dir, False, verbose))


def _load_or_register(template, sex, cache_dir, recompute, verbose) -> Correspondence:
    path = correspondence_path(template, sex, cache_dir)
    corr = None
    if path.is_file() and not recompute:
        try:
            corr = _load(path, template, sex)
        except Exception as exc:  # noqa: BLE001 - any unreadable cache is rebuilt
            warnings.warn(f"correspondence cache {path} is unreadable ({exc}); recomputing",
                          RuntimeWarning, stacklevel=2)
    if corr is None:
        corr = _register(template, sex, verbose=verbose)
        try:
            _save(corr, path)
        except OSError as exc:
            warnings.warn(f"cannot write the correspondence cache {path}: {exc}",
                          RuntimeWarning, stacklevel=2)
    return corr


@nb.njit(parallel=True, cache=True)
def _map_kernel(V, N, tri, bary, off, out):  # pragma: no cover - compiled
    """out[b] = bary . V[b, tri] + off * normalised(bary . N[b, tri]), Anny's frame; N (B, n,
    3) the unit area-weighted vertex normals of V."""
    for b in nb.prange(V.shape[0]):
        for s in range(tri.shape[0]):
            p0 = p1 = p2 = q0 = q1 = q2 = 0.0
            for k in range(3):
                w, t = bary[s, k], tri[s, k]
                p0, p1, p2 = p0 + w * V[b, t, 0], p1 + w * V[b, t, 1], p2 + w * V[b, t, 2]
                q0, q1, q2 = q0 + w * N[b, t, 0], q1 + w * N[b, t, 1], q2 + w * N[b, t, 2]
            sc = off[s] / max(np.sqrt(q0 * q0 + q1 * q1 + q2 * q2), 1e-20)
            out[b, s, 0], out[b, s, 1], out[b, s, 2] = p0 + sc * q0, p1 + sc * q1, p2 + sc * q2


def placement_map(corr: Correspondence, placement: bool) -> tuple[np.ndarray, np.ndarray]:
    """(R (3, 3), t0 (3,)): the row-vector map ``x @ R + t0`` from Anny's frame into the
    template frame; with ``placement`` it also moves the reference onto the template mean
    (as :func:`to_template` does), otherwise it only turns the frame."""
    if placement:
        return _FRAME.T @ corr.rotation, corr.origin - corr.translation @ corr.rotation
    return _FRAME.T, np.zeros(3)


def to_template(corr: Correspondence, anny_vertices, placement: bool = True):
    """Posed Anny vertices (B, 13718, 3) or (13718, 3), Anny frame -> skins (B, 23752, 3) or
    (23752, 3), template frame; torch/numpy and dtype are kept (compiled kernels, ~1-2 ms per
    body, not differentiable). ``placement`` moves the skins rigidly so that the reference
    lands on the template mean (floor, centre, orientation); otherwise they stay at Anny's
    position, rotated into the template frame."""
    shape = tuple(anny_vertices.shape)
    if shape[-2:] != (N_ANNY, 3) or len(shape) not in (2, 3):
        raise InvalidInputError(f"expected Anny vertices (B, {N_ANNY}, 3), got {shape}")
    F, is_t = _parts()["faces"], _is_torch(anny_vertices)
    R, t0 = placement_map(corr, placement)
    V = anny_vertices.detach().cpu().numpy() if is_t else np.asarray(anny_vertices)
    dt = V.dtype if V.dtype in (np.float32, np.float64) else np.dtype(np.float64)
    V = np.ascontiguousarray(V.reshape(-1, N_ANNY, 3), dtype=dt)
    if not np.isfinite(V).all():
        raise InvalidInputError("Anny vertices contain NaN or inf")
    out = np.empty((len(V), len(corr.face_ids), 3), dtype=dt)
    N = vertex_normals(V, F, weighting="area").astype(dt)
    _map_kernel(V, N, F[corr.face_ids], corr.barycentrics.astype(dt), corr.offsets.astype(dt),
                out)
    out = (out @ R.astype(dt) + t0.astype(dt)).reshape(shape[:-2] + (-1, 3))
    return torch.from_numpy(out).to(anny_vertices.device) if is_t else out


def anny_skins(template, sex: str, phenotypes: dict | None = None,
               local_changes: dict | None = None, placement: bool = True,
               cache_dir=None, return_joints: bool = False):
    """Anny bodies -> (B, 23752, 3) float32 template-topology skins in the template frame.

    ``phenotypes`` maps Anny phenotype labels (gender, age, muscle, weight, height,
    proportions; each in [0, 1]) to (B,) arrays or scalars. Missing labels take the reference
    phenotype of ``sex``. ``local_changes`` maps Anny local-change labels to (B,) arrays in
    [-1, 1]; it uses the ``local_changes="default"`` model. The bodies get the fitted pose.
    With ``return_joints`` also the (B, 104, 3) posed bone heads (rig joints), in the same
    frame as the skins, are returned.
    """
    import torch
    corr = correspondence(template, sex, cache_dir=cache_dir)
    phen = dict(corr.phenotype, **(phenotypes or {}))
    sizes = {np.size(v) for v in [*phen.values(), *(local_changes or {}).values()]}
    batch = max(sizes)
    if not sizes <= {1, batch}:
        raise InvalidInputError(f"phenotype/local-change arrays have different sizes {sizes}")
    model = anny_model(local_changes="default" if local_changes else "none")
    with torch.no_grad():
        out = posed(model, phen, corr.pose_tensor(batch), local_changes, batch=batch,
                     outputs=True)
    skins = to_template(corr, out["vertices"].numpy(), placement=placement)
    if not return_joints:
        return skins
    R, t0 = placement_map(corr, placement)
    heads = out["bone_poses"][..., :3, 3].numpy().astype(np.float64)
    return skins, heads @ R + t0
