"""The posable body of scan registration and of the pose step: Anny (PyPI ``anny``) with the
shape parameters (phenotypes and local changes) and the pose (rotations of the bones of
:data:`JOINTS`) that :mod:`.body_fit` fits to a scan and :mod:`.unpose` to a skin.

For speed it does not run Anny's whole forward pass in a fit: the rest shape (vertices and
bone poses) comes from Anny's rest model, restricted to the vertices a fit reads, Anny's own
forward kinematics (:meth:`anny.Anny.get_bone_transforms`) poses the bones, and linear blend
skinning with Anny's weights is done here in torch (:meth:`PosableBody.jacobian` with its
derivatives). Rotations are world-frame rotation vectors about each bone's head, in the frame
of the model's standing pose (the template's, ``Correspondence.pose``), conjugated into
Anny's ``local-ref`` deltas as :mod:`tailorme.population.pose` does; their angles are the pose
difference that :func:`unpose_matrices` removes.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from functools import cached_property
from typing import NamedTuple

import numpy as np
import torch

from ..core.template import Template
from ..mesh.geometry import vertex_normals
from ..population.correspondence import (N_ANNY, anny_model, anny_to_template, correspondence,
                                         rest_model, vertex_subset)
from ..population.anny_import import import_roma
from ..population.pose import pose_rig

#: Joint group -> Anny bones whose rotation the fit adjusts (both sides where named .L/.R).
JOINTS = {
    "spine": ("spine05", "spine04", "spine03", "spine02", "spine01"), "neck": ("neck01",),
    "head": ("head",),
    "shoulder_l": ("clavicle.L",), "arm_l": ("upperarm01.L",), "forearm_twist_l": ("lowerarm02.L",),
    "elbow_l": ("lowerarm01.L",), "wrist_l": ("wrist.L",),
    "shoulder_r": ("clavicle.R",), "arm_r": ("upperarm01.R",), "forearm_twist_r": ("lowerarm02.R",),
    "elbow_r": ("lowerarm01.R",), "wrist_r": ("wrist.R",),
    "hip_l": ("upperleg01.L",), "knee_l": ("lowerleg01.L",), "ankle_l": ("foot.L",),
    "hip_r": ("upperleg01.R",), "knee_r": ("lowerleg01.R",), "ankle_r": ("foot.R",),
}
#: Phenotypes the fit adjusts, and their bounds.
PHENOTYPES = ("gender", "age", "muscle", "weight", "height", "proportions")
BOUNDS = {"age": (0.65, 1.0)}
#: Prior weights: pose (per rad^2, per bone; twist and wrist stiffer), phenotypes (per unit^2).
POSE_PRIOR = 2e-7
STIFF = {"lowerarm02": 4.0, "wrist": 2.0, "spine": 2.0, "neck": 2.0, "head": 1.0, "foot": 2.0}
PHEN_PRIOR = {"gender": 3e-7, "age": 3e-7}
#: Prior weight of a local change, per (value / population sd)^2.
LOCAL_PRIOR = 2e-8
#: Values of weight, muscle and proportions tried (all combinations) before a fit.
SHAPE_GRID = (0.2, 0.5, 0.8)
#: Arm abduction and elbow flexion (degrees from the standing pose) tried before a fit.
ARM_GRID = (-35.0, -25.0, -15.0, -5.0, 5.0, 15.0, 30.0, 45.0)
ELBOW_GRID = (-10.0, 0.0, 12.0, 24.0, 36.0, 50.0)
#: The soles (:attr:`PosableBody.sole`): body points within SOLE_BAND (m) of the rest body's
#: lowest point that face down; on a floor they pair with it too (whole foot flat).
SOLE_BAND = 0.015


class _Param(NamedTuple):
    labels: tuple          # the Anny labels it sets (a left/right pair shares one value)
    sd: float | None       # population spread of a local change (None: a phenotype)
    bounds: tuple


def group_angles_deg(groups, rotvecs: np.ndarray) -> dict[str, float]:
    """The largest rotation angle (degrees, 2 decimals) per joint group of ``rotvecs`` (k, 3),
    ``groups`` (k,) naming each one's group: the pose difference a fit found."""
    angles: dict[str, float] = {}
    for g, a in zip(groups, np.degrees(np.linalg.norm(rotvecs, axis=1))):
        angles[g] = round(max(angles.get(g, 0.0), float(a)), 2)
    return angles


def rotvec_matrix(rv: torch.Tensor) -> torch.Tensor:
    """(..., 3) rotation vectors -> (..., 3, 3) rotation matrices."""
    return import_roma().rotvec_to_rotmat(rv)


def _left_jacobian(rv: torch.Tensor) -> torch.Tensor:
    """(k, 3, 3) left Jacobians of SO(3) at the rotation vectors ``rv`` (k, 3):
    exp(rv + d) = exp(J d) exp(rv) to first order in d."""
    t = torch.linalg.norm(rv, dim=1)[:, None, None]
    K = torch.zeros(len(rv), 3, 3, dtype=rv.dtype)
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -rv[:, 2], rv[:, 1], -rv[:, 0]
    K = K - K.transpose(1, 2)
    small = t < 1e-4
    ts = torch.where(small, torch.ones_like(t), t)
    a = torch.where(small, 0.5 - t ** 2 / 24, (1 - torch.cos(ts)) / ts ** 2)
    b = torch.where(small, 1 / 6 - t ** 2 / 120, (ts - torch.sin(ts)) / ts ** 3)
    return torch.eye(3, dtype=rv.dtype) + a * K + b * (K @ K)


class _OnIds(NamedTuple):
    """:meth:`PosableBody._on`'s tables of the Anny rest vertices ``ids`` (n,): ``view`` (Anny
    with those rest vertices, :func:`~tailorme.population.correspondence.vertex_subset`),
    ``weights`` (n, 104) their skinning weights (CSR); the weights' e nonzeros' ``row`` and
    ``bone`` (e,); ``pairs`` (n * k, e) CSR: entry (i * k + j, l) the weight of nonzero l,
    vertex i, where its bone turns with joint j (:attr:`PosableBody.below`); ``turned``
    (n, k) those weights' sums."""

    view: object
    weights: torch.Tensor
    row: torch.Tensor
    bone: torch.Tensor
    pairs: torch.Tensor
    turned: torch.Tensor


@dataclass(frozen=True)
class BodyFit:
    """A fitted posable body.

    ``shape`` (:attr:`PosableBody.params` name -> value); ``rotvecs`` (k, 3) world rotation
    vectors of :attr:`PosableBody.bones` (rad, Anny frame); ``rotation`` (3, 3),
    ``translation`` (3,): canonical = anny_to_template(anny) @ rotation.T + translation;
    ``vertices`` (13718, 3) the fitted body, ``standing`` (13718, 3) the same body in the
    standing pose, both in Anny's frame at Anny's place; ``pose`` / ``standing_pose``
    (1, 104, 4, 4) Anny deltas and ``transforms`` / ``standing_transforms`` (104, 4, 4) their
    skinning transforms; ``report`` (JSON-ready)."""

    shape: dict
    rotvecs: np.ndarray
    rotation: np.ndarray
    translation: np.ndarray
    vertices: np.ndarray
    standing: np.ndarray
    pose: torch.Tensor
    standing_pose: torch.Tensor
    transforms: torch.Tensor
    standing_transforms: torch.Tensor
    report: dict = field(default_factory=dict)

    def canonical(self, anny_points: np.ndarray) -> np.ndarray:
        """Anny-frame points (..., 3) of the fitted body -> canonical scan frame."""
        return anny_to_template(np.asarray(anny_points)) @ self.rotation.T + self.translation


class PosableBody:
    """Anny with the standing pose of ``sex``, the bones of :data:`JOINTS` and the shape
    parameters :data:`PHENOTYPES` plus (``local``) the population's local changes
    (:data:`tailorme.population.anny.SKELETAL_CHANGES` and ``SOFT_CHANGES``, left and right
    tied), each with the population's spread as its prior.

    ``cover`` (k,) Anny vertices the template maps onto (the skin; eyes, teeth and the mouth
    cavity, which scans do not see, are left out); ``fit_ids`` (f,) one cover vertex per
    2 cm cell, the vertices the fit's losses use."""

    def __init__(self, template: Template, sex: str, local: bool = True):
        from ..population.anny import SKELETAL_CHANGES, SOFT_CHANGES, anny_local_changes
        from .frontend import voxel_pick

        self.sex = sex
        self._by_ids: dict = {}  # :meth:`_on`'s tables of the last two sets of ids
        # one body at a time: Anny's dense LBS (no Warp to import and load)
        self.model = anny_model(local_changes="default" if local else "none", skinning="lbs")
        self.corr = correspondence(template, sex)
        self.rig = pose_rig(template, sex, self.model)
        m = self.model
        self.faces = m.faces.cpu().numpy().astype(np.int64)
        self.weights = m.vertex_bone_weights.float()
        self.indices = m.vertex_bone_indices.long()
        n = len(self.weights)
        dense = torch.zeros(n, m.bone_count)  # LBS as one dense product: fast both ways
        dense.scatter_add_(1, self.indices, self.weights)
        self.dense_weights = dense
        labels = list(m.bone_labels)
        self.group_of, bones = [], []
        for g, names in JOINTS.items():
            for b in names:
                bones.append(labels.index(b))
                self.group_of.append(g)
        self.bones = np.array(bones)
        self.stiffness = torch.tensor([next((v for k, v in STIFF.items()
                                             if labels[b].startswith(k)), 1.0) for b in bones])
        parents = [self.rig.parents[b] for b in bones]
        if min(parents) < 0:
            raise ValueError("the root is placed by the rigid transform, not a joint of JOINTS")
        gp = np.stack([self.rig.chain[p] for p in parents])
        self.gp = torch.from_numpy(gp).float()                    # (k, 3, 3)
        self.parents = np.array(parents)
        # below[b, j]: bone b is bones[j] or one of its descendants (turns with it)
        below = np.zeros((m.bone_count, len(bones)), bool)
        below[bones, np.arange(len(bones))] = True
        for c, p in enumerate(self.rig.parents):  # parents come before children in Anny
            if p >= 0:
                below[c] |= below[p]
        self.below = below
        self.base = self.corr.pose_tensor(1).clone()              # (1, 104, 4, 4)
        self.cover = np.unique(self.faces[np.unique(self.corr.face_ids)])
        # shape parameters: name -> (Anny labels it drives, prior sd, bounds)
        self.params = {k: _Param((k,), None, BOUNDS.get(k, (0.0, 1.0))) for k in PHENOTYPES}
        if local:
            for k, sd in {**SKELETAL_CHANGES, **SOFT_CHANGES}.items():
                self.params[k] = _Param(tuple(anny_local_changes({k: 0})), sd, (-1.0, 1.0))
        self.local = [k for k, p in self.params.items() if p.sd is not None]
        ref = self.rest({**self.corr.phenotype, **{k: 0.0 for k in self.local}})[0]
        pts = anny_to_template(ref[self.cover].double().numpy())
        self.fit_ids = self.cover[voxel_pick(pts, 0.02)]
        # the soles: rows of fit_ids within SOLE_BAND of the rest body's lowest point, facing
        # down (heels and balls of the feet; a person standing on a floor has both on it)
        allp = anny_to_template(ref.double().numpy())
        ny = vertex_normals(allp, self.faces, weighting="area")[self.fit_ids, 1]
        y = allp[self.fit_ids, 1]
        self.sole = np.flatnonzero((y < allp[:, 1].min() + SOLE_BAND) & (ny < -0.5))

    @cached_property
    def fit_ring(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(ring (r,), at (n,), faces (m, 3)): the Anny vertices of the faces around the n
        :attr:`fit_ids` (55 % of the body), the rows of ``ring`` that are the fit vertices,
        and those faces in the ring's numbering, in Anny's order: a fit vertex's normal from
        them is its normal on the whole body, bit for bit."""
        around = np.isin(self.faces, self.fit_ids).any(axis=1)
        ring, inv = np.unique(self.faces[around], return_inverse=True)
        return ring, np.searchsorted(ring, self.fit_ids), inv.reshape(-1, 3)

    # shape -----------------------------------------------------------------------------------
    def anny_values(self, shape: dict) -> dict:
        """Anny's phenotypes and local changes (label -> value) of ``shape``."""
        out = {k: shape[k] for k in PHENOTYPES}
        for k in self.local:
            out.update({lb: shape[k] for lb in self.params[k].labels})
        return out

    def _inputs(self, rows: list[dict]):
        vals = [self.anny_values(r) for r in rows]
        phen = {k: [v[k] for v in vals] for k in PHENOTYPES}
        return phen, {k: [v[k] for v in vals] for k in vals[0] if k not in PHENOTYPES} or None

    def rest_batch(self, rows: list[dict], ids: np.ndarray | None = None):
        """Rest vertices (B, n, 3) and bone poses (B, 104, 4, 4) (float32) of the shapes
        ``rows`` (B dicts), by Anny's rest model (no posing or skinning); with ``ids`` (k,)
        only those vertices ((B, k, 3),
        :func:`~tailorme.population.correspondence.vertex_subset`)."""
        phen, local = self._inputs(rows)
        with torch.no_grad():
            v, bp = rest_model(self.model if ids is None else self._on(ids).view, phen, local,
                               batch=len(rows))
        return v.float(), bp.float()

    def _on(self, ids: np.ndarray) -> "_OnIds":
        """The tables of the rest vertices ``ids`` (:class:`_OnIds`), kept for the last two
        sets of ``ids`` asked for (a fit asks for one or two)."""
        key = np.asarray(ids, dtype=np.int64).tobytes()
        if key not in self._by_ids:
            idx = torch.from_numpy(np.asarray(ids, dtype=np.int64))
            Wd = self.dense_weights[idx]
            n, k = len(idx), len(self.bones)
            row, bone = (t.numpy() for t in torch.nonzero(Wd, as_tuple=True))
            # (vertex, joint) <- (vertex, bone) pairs where the bone turns with the joint
            e, j = np.nonzero(self.below[bone])
            with warnings.catch_warnings():  # "sparse CSR support is in beta"
                warnings.simplefilter("ignore", UserWarning)
                W = Wd.to_sparse_csr()
                G = torch.sparse_coo_tensor(
                    torch.from_numpy(np.stack([row[e] * k + j, e])),
                    Wd[row[e], bone[e]], (n * k, len(row))).coalesce().to_sparse_csr()
            turned = (Wd @ torch.from_numpy(self.below).float())            # (n, k)
            while len(self._by_ids) >= 2:   # a fit's targets and its build grid's
                self._by_ids.pop(next(iter(self._by_ids)))
            self._by_ids[key] = _OnIds(vertex_subset(self.model, ids), W, torch.from_numpy(row),
                                       torch.from_numpy(bone), G, turned)
        return self._by_ids[key]

    def rest(self, shape: dict, ids: np.ndarray | None = None):
        """Rest vertices (n, 3) (or ``ids``' (k, 3)) and bone poses (104, 4, 4) (float32) of
        ``shape``."""
        v, bp = self.rest_batch([shape], ids)
        return v[0], bp[0]

    def local_tables(self, shape: dict, step: float = 0.05, ids: np.ndarray | None = None):
        """Per local change, the rest vertices' and bone poses' change per unit on its
        increase side and per unit on its decrease side ((2, L, n, 3), (2, L, 104, 4, 4)), at
        the phenotypes of ``shape``. Anny blends one target per side, so a local change is
        linear on each side; for the vertices the targets do not depend on the phenotypes
        (measured: 1e-6 m), and the bones follow the vertices through Anny's regressors.
        ``ids``: the vertices' tables of those only ((2, L, k, 3))."""
        if not self.local:
            n = N_ANNY if ids is None else len(ids)
            return torch.zeros(2, 0, n, 3), torch.zeros(2, 0, 104, 4, 4)
        base = {k: (0.0 if k in self.local else shape[k]) for k in self.params}
        rows = [base] + [dict(base, **{k: sgn * step}) for sgn in (1, -1) for k in self.local]
        v, bp = self.rest_batch(rows, ids)
        L = len(self.local)
        return (((v[1:] - v[:1]) / step).reshape(2, L, -1, 3),
                ((bp[1:] - bp[:1]) / step).reshape(2, L, 104, 4, 4))

    def linearise(self, shape: dict, step: float = 0.01, ids: np.ndarray | None = None):
        """Rest vertices (n, 3) and bone poses (104, 4, 4) at ``shape`` and their one-sided
        finite differences per unit of each phenotype ((6, n, 3), (6, 104, 4, 4)); ``ids``:
        the vertices ``ids`` only (n = k)."""
        base = dict(shape)
        rows, steps = [base], []
        for k in PHENOTYPES:
            h = step if base[k] + step <= self.params[k].bounds[1] else -step
            rows.append(dict(base, **{k: base[k] + h}))
            steps.append(h)
        v, bp = self.rest_batch(rows, ids)
        h = torch.tensor(steps)[:, None, None]
        return v[0], (v[1:] - v[:1]) / h, bp[0], (bp[1:] - bp[:1]) / h[..., None]

    def pose_tensor(self, rotvecs: torch.Tensor) -> torch.Tensor:
        """(B, 104, 4, 4) Anny deltas: the standing pose with world rotations ``rotvecs``
        ((k, 3) or (B, k, 3)) about the heads of :attr:`bones` (descendants follow)."""
        rv = rotvecs.reshape(-1, len(self.bones), 3)
        R = self.gp.transpose(1, 2) @ rotvec_matrix(rv.reshape(-1, 3)).reshape(rv.shape + (3,)) \
            @ self.gp
        P = self.base.repeat(len(rv), 1, 1, 1)
        P[:, self.bones, :3, :3] = R @ self.base[0, self.bones, :3, :3]
        return P

    def batch(self, RV: torch.Tensor, v: torch.Tensor, bp: torch.Tensor, ids: np.ndarray):
        """Posed vertices (B, n, 3) of the vertices ``ids`` for B sets of rotation vectors
        ``RV`` (B, k, 3), rest vertices ``v`` ((B,) n, 3) and rest bone poses ``bp``
        ((B,) 104, 4, 4), by Anny's kinematics and one skinning product."""
        bp = bp.expand(len(RV), -1, -1, -1) if bp.dim() == 3 else bp
        T, _ = self.model.get_bone_transforms(self.pose_tensor(RV), bp)
        return self._skinned(T, v, ids)

    def _skinned(self, T: torch.Tensor, v: torch.Tensor, ids: np.ndarray) -> torch.Tensor:
        """Posed vertices (B, n, 3) of the rest vertices ``v`` ((B,) n, 3) of ``ids`` by the
        bone transforms ``T`` (B, 104, 4, 4)."""
        B, nb, n = len(T), T.shape[1], len(ids)
        # the blended transforms of all B poses as one sparse product (n, 104) @ (104, B * 12)
        # (a vertex blends at most 9 bones, 2.5 on average: 4x faster than the dense weights'
        # product at n = 5757, B = 98), then x = A[..., :3] v + A[..., 3] as three
        # multiply-adds in the product's (n, B) layout
        A = (self._on(ids).weights @ T[:, :, :3, :].permute(1, 0, 2, 3).reshape(nb, B * 12)
             ).view(n, B, 3, 4)
        v = (v.expand(B, -1, -1) if v.dim() == 2 else v).transpose(0, 1)        # (n, B, 3)
        x = A[..., 3].clone()
        for j in range(3):
            x += A[..., j] * v[:, :, j:j + 1]
        return x.transpose(0, 1).contiguous()

    def builds(self, shape: dict, rv: torch.Tensor, ids: np.ndarray, grid=SHAPE_GRID,
               first: bool = False) -> tuple[list[dict], np.ndarray]:
        """The build grid of ``shape`` (weight x muscle x proportions over ``grid``, the rest of
        ``shape`` kept; ``first``: ``shape`` itself before them) and its bodies' vertices
        ``ids`` in the pose ``rv`` (B, k, 3) (Anny frame, float64)."""
        rows = [shape] * first + [dict(shape, weight=w, muscle=u, proportions=q)
                                  for w in grid for u in grid for q in grid]
        v, bp = self.rest_batch(rows, ids)
        with torch.no_grad():
            V = self.batch(rv.repeat(len(rows), 1, 1), v, bp, ids)
        return rows, V.double().numpy()

    def jacobian(self, rv: torch.Tensor, lin, ids: np.ndarray, h: float = 1e-3):
        """Posed vertices ``ids`` (n, 3) (Anny frame), their Jacobian (P, n, 3) with respect
        to the rotation vectors ``rv`` (k, 3, flattened: P's first 3k rows) and the m shape
        offsets of the linearisation ``lin`` (:meth:`linearise` restricted to ``ids``,
        extended by local changes), at offsets 0, and the bone transforms (104, 4, 4) there
        (for :meth:`blend`).

        Rotations in closed form: turning joint j by a small angle about the world axis w
        turns the bones at and below it about its posed head c_j, so a vertex moves by
        w x (S_j - s_j c_j), S_j the part of its skinning blend that those bones carry and s_j
        their weight; a rotation vector's axes in the world are the parent's posed rotation
        (Anny's 'local-ref' deltas) times the left Jacobian of SO(3) at ``rv``. The shape
        offsets by one batched forward difference (step ``h``) through Anny's kinematics and
        the skinning."""
        vb, dV, bpb, dP = lin
        k, m, n = len(self.bones), len(dV), len(ids)
        pose = self.pose_tensor(rv.reshape(k, 3)).expand(m + 1, -1, -1, -1)
        T, W = self.model.get_bone_transforms(pose, torch.cat([bpb[None], bpb + h * dP]))
        V = self._skinned(T, torch.cat([vb[None], vb + h * dV]), ids)
        tab = self._on(ids)
        T0 = T[0]
        Y = torch.einsum("eij,ej->ei", T0[tab.bone, :3, :3], vb[tab.row]) + T0[tab.bone, :3, 3]
        arm = (tab.pairs @ Y).view(n, k, 3) - tab.turned[..., None] * W[0, self.bones, None, :3,
                                                                           3].transpose(0, 1)
        U = self.model.reference_bone_orientations[self.parents]
        axes = (W[0, self.parents, :3, :3] @ U.transpose(1, 2) @ self.gp.transpose(1, 2)
                @ _left_jacobian(rv.reshape(k, 3)))                       # (k, 3, 3): columns
        Jr = torch.linalg.cross(axes.transpose(1, 2)[None], arm[:, :, None, :])  # (n, k, 3, 3)
        return (V[0], torch.cat([Jr.reshape(n, 3 * k, 3).transpose(0, 1), (V[1:] - V[:1]) / h]),
                T0)

    def arm_axes(self, side: str) -> tuple[np.ndarray, np.ndarray]:
        """World axes (Anny frame) of arm abduction (+ raises) and elbow flexion (+ flexes)
        of side ``"l"``/``"r"`` in the standing pose (as :mod:`tailorme.population.pose`)."""
        s = side.upper()
        h, ix = self.rig.heads, self.rig.index
        ua = h[ix[f"lowerarm01.{s}"]] - h[ix[f"upperarm01.{s}"]]
        fa = h[ix[f"wrist.{s}"]] - h[ix[f"lowerarm01.{s}"]]
        ab, el = np.cross(ua, [0.0, 0, 1]), np.cross(ua, fa)
        return ab / np.linalg.norm(ab), el / np.linalg.norm(el)

    def arm_grid(self, rv: torch.Tensor, side: str, abduction=ARM_GRID, flexion=ELBOW_GRID):
        """The poses ``rv`` (k, 3) with the arm abduction and elbow flexion of side
        ``"l"``/``"r"`` set to every pair of ``abduction`` x ``flexion`` (degrees from the
        standing pose, :meth:`arm_axes`): (G, k, 3) rotation vectors and the (G, 2) pairs
        (rad)."""
        ab, el = self.arm_axes(side)
        ia, ie = self.group_of.index(f"arm_{side}"), self.group_of.index(f"elbow_{side}")
        grid = np.radians(np.stack(np.meshgrid(abduction, flexion, indexing="ij"), -1)
                          ).reshape(-1, 2)
        RV = rv.repeat(len(grid), 1, 1)
        RV[:, ia] = torch.from_numpy(grid[:, :1] * ab).float()
        RV[:, ie] = torch.from_numpy(grid[:, 1:] * el).float()
        return RV, grid

    def skin(self, rest_v: torch.Tensor, rest_bp: torch.Tensor, pose: torch.Tensor,
             ids: np.ndarray | None = None):
        """Linear blend skinning with Anny's weights of the rest vertices ``rest_v`` (n, 3)
        (or of the vertices ``ids``, ``rest_v`` then (len(ids), 3)): posed vertices (Anny
        frame), their (n, 3, 3) blended rotations and the (104, 4, 4) bone transforms."""
        T, _ = self.model.get_bone_transforms(pose, rest_bp[None])
        T = T[0]
        A = self.blend(T, ids)
        return torch.einsum("nij,nj->ni", A[:, :, :3], rest_v) + A[:, :, 3], A[:, :, :3], T

    def blend(self, T: torch.Tensor, ids: np.ndarray | None = None) -> torch.Tensor:
        """(n, 3, 4) each vertex's (or each of ``ids``') blend of the bone transforms ``T``
        (104, 4, 4) with Anny's weights: its skinning transform, rotation part first."""
        W = self.dense_weights if ids is None else self.dense_weights[ids]
        return (W @ T[:, :3, :].reshape(len(T), 12)).reshape(-1, 3, 4)

    def exact(self, shape: dict, poses: torch.Tensor):
        """Anny's own forward pass of ``shape`` in the poses ``poses`` (B, 104, 4, 4) (its rest
        model, kinematics and skinning, one rest shape for all): (vertices (B, n, 3)
        float64, bone transforms (B, 104, 4, 4) float64)."""
        v, bp = self.rest(shape)
        with torch.no_grad():
            T, _ = self.model.get_bone_transforms(poses, bp.expand(len(poses), -1, -1, -1))
            V = self.model.get_skinned_vertices(v.expand(len(poses), -1, -1), T)
        return V.double().numpy(), T.double()


def posable_body(template: Template, sex: str) -> PosableBody:
    """The :class:`PosableBody` of ``sex`` (kept in ``template.derived``)."""
    return template.derived(("register_body", sex), lambda: PosableBody(template, sex))


def unpose_matrices(body: PosableBody, fit: BodyFit) -> np.ndarray:
    """(13718, 3, 3) per Anny vertex: the rotation part of its skinning transform from the
    fitted pose to the standing pose (Anny frame), B_stand B_fit^-1 with B the vertex's blend
    of bone transforms; carries a displacement off the fitted body into the standing pose."""
    w = body.weights.double()[:, :, None, None]
    Bf = (w * fit.transforms[body.indices]).sum(1)[:, :3, :3]
    Bs = (w * fit.standing_transforms[body.indices]).sum(1)[:, :3, :3]
    return (Bs @ torch.linalg.inv(Bf)).numpy()
