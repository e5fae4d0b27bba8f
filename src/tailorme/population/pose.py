"""Standing-pose variation per subject: rotations of Anny's bones about the template's pose.

The population's bodies are posed with the arm/hand pose fitted to the template's mean skin
(:mod:`.correspondence`, ``Correspondence.pose``). Real people stand differently in a scan:
issue 11 measured real scans against that pose and found the arm angles off by up to ~15
degrees at the forearm and ~10 at the shoulder. Recipe real-v2 (:mod:`.calibrate`) therefore
draws per subject the angles of :data:`POSE` (degrees, N(0, sd) clipped to +-limit, left and
right correlated by :data:`SIDE_CORRELATION` as people stand nearly symmetric):

==========================  =====  =====  ========================================================
angle                        sd    limit  bone(s) and axis (in the template's posed frame)
==========================  =====  =====  ========================================================
``pose_arm_abduction``       7.0   15     upperarm01: about upper-arm x up (+ = arm raised)
``pose_shoulder_elevation``  4.0   10     clavicle: about clavicle x up (+ = shoulder raised)
``pose_shoulder_protraction`` 4.0  10     clavicle: about clavicle x front (+ = shoulder forward)
``pose_elbow_flexion``       6.0   12     lowerarm01: in the arm's plane (+ = more flexed; the
                                          template's elbows are flexed ~37 deg, so bodies span
                                          ~25-49 deg: the brief's 20-degree band)
``pose_forearm_rotation``    8.0   20     lowerarm02 (the twist bone): about the forearm
                                          (+ = pronation)
``pose_stance``              2.0   5      upperleg01 (both, mirrored): abduction (+ = wider,
                                          ~1.5 cm of foot spread per degree); the feet are
                                          turned back level
``pose_spine_flexion``       3.0   8      spine04 and spine02, half each: about x (+ = forward)
``pose_spine_lateral``       2.0   6      spine04 and spine02: about the front axis
``pose_spine_twist``         2.0   6      spine04 and spine02: about the vertical
``pose_neck_flexion``        4.0   10     neck01: about x
``pose_head_flexion``        4.0   10     head: about x
``pose_head_tilt``           3.0   8      head: about the front axis
``pose_head_turn``           4.0   10     head: about the vertical
==========================  =====  =====  ========================================================

Sources for the ranges: issue 11's comparison of real scans with the template pose (arms),
its brief (arm abduction +-15 degrees, elbow flexion over 20 degrees, spine/neck/head
+-10 degrees) and the scanning posture of ISO 20685-1 (standing, arms slightly abducted,
feet apart), whose scans vary about it; each limit is ~2-2.5 sd.

How a rotation enters Anny's pose (``pose_parameterization="local-ref"``): the accumulated
world rotation of bone c is G_c = G_parent D_c (the product of the world-aligned deltas down
the chain). A world rotation R_c about bone c's head, given in the template-posed frame, with
the descendants following, is D_c' = G_parent^T R_c G_parent D_c, where G is the template
pose's own chain: then the rotations of parent and child compose as the anatomy does (the
elbow bends about the abducted arm's hinge). Pose belongs to the skeleton factor: the lean
body carries it, every skin of the same skeletal parameters is skinned onto it, and the wrap
follows it.
"""

from __future__ import annotations

import numpy as np

#: angle name -> (sd, limit) in degrees (see the module docstring).
POSE = {
    "pose_arm_abduction": (7.0, 15.0), "pose_shoulder_elevation": (4.0, 10.0),
    "pose_shoulder_protraction": (4.0, 10.0), "pose_elbow_flexion": (6.0, 12.0),
    "pose_forearm_rotation": (8.0, 20.0), "pose_stance": (2.0, 5.0),
    "pose_spine_flexion": (3.0, 8.0), "pose_spine_lateral": (2.0, 6.0),
    "pose_spine_twist": (2.0, 6.0), "pose_neck_flexion": (4.0, 10.0),
    "pose_head_flexion": (4.0, 10.0), "pose_head_tilt": (3.0, 8.0),
    "pose_head_turn": (4.0, 10.0),
}
#: Angles drawn per side (``_l``, ``_r`` suffixes); the rest are one value per body.
SIDED = ("pose_arm_abduction", "pose_shoulder_elevation", "pose_shoulder_protraction",
         "pose_elbow_flexion", "pose_forearm_rotation")
#: Correlation of the left and right angle of a sided pair.
SIDE_CORRELATION = 0.7
_UP, _FRONT, _LEFT = np.array([0.0, 0, 1]), np.array([0.0, -1, 0]), np.array([1.0, 0, 0])


def pose_names() -> list[str]:
    """The skeletal parameter names of the pose, in drawing order."""
    out = []
    for k in POSE:
        out += [f"{k}_l", f"{k}_r"] if k in SIDED else [k]
    return out


def draw_pose(rng: np.random.Generator, scale: float = 1.0) -> dict[str, float]:
    """One subject's angles (degrees) from its own stream, ``scale`` times the spreads."""
    out = {}
    for k, (sd, lim) in POSE.items():
        if k in SIDED:
            shared, own = rng.normal(), rng.normal(size=2)
            z = np.sqrt(SIDE_CORRELATION) * shared + np.sqrt(1 - SIDE_CORRELATION) * own
            vals = {f"{k}_l": z[0], f"{k}_r": z[1]}
        else:
            vals = {k: rng.normal()}
        out.update({n: float(np.clip(v * sd * scale, -lim * scale, lim * scale))
                    for n, v in vals.items()})
    return out


def _unit(v):
    return v / np.linalg.norm(v)


def _rotation(axis, degrees):
    """(..., 3, 3) rotation matrices about unit ``axis`` (3,) by ``degrees`` (...,)."""
    a = np.radians(np.asarray(degrees, dtype=np.float64))[..., None, None]
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(a) * k + (1 - np.cos(a)) * (k @ k)


class PoseRig:
    """Bone chain and axes of the template pose for one sex (from the reference body)."""

    def __init__(self, model, corr):
        import torch

        from .correspondence import posed

        self.labels = list(model.bone_labels)
        self.parents = list(model.bone_parents)
        self.base = np.asarray(corr.pose, dtype=np.float64)          # (104, 4, 4)
        with torch.no_grad():
            out = posed(model, corr.phenotype, corr.pose_tensor(1), None, batch=1, outputs=True)
        self.heads = out["bone_poses"][0, :, :3, 3].double().numpy()
        # accumulated world rotation of each bone's delta chain: G_c = G_parent D_c
        g = np.empty((len(self.labels), 3, 3))
        for c, p in enumerate(self.parents):   # parents come before children in Anny's rigs
            g[c] = (g[p] if p >= 0 else np.eye(3)) @ self.base[c, :3, :3]
        self.chain = g
        self.index = {n: i for i, n in enumerate(self.labels)}

    def _dir(self, a: str, b: str) -> np.ndarray:
        return _unit(self.heads[self.index[b]] - self.heads[self.index[a]])

    def rotations(self, angles: dict) -> dict[str, np.ndarray]:
        """bone -> (B, 3, 3) world rotations (template-posed frame) of ``angles`` (B,) each."""
        rot: dict[str, np.ndarray] = {}

        def add(bone, axis, deg):
            r = _rotation(_unit(axis), deg)
            rot[bone] = rot[bone] @ r if bone in rot else r

        for s, side in (("L", "l"), ("R", "r")):
            get = lambda k: angles[f"{k}_{side}"]  # noqa: E731
            ua, fa = self._dir(f"upperarm01.{s}", f"lowerarm01.{s}"), \
                self._dir(f"lowerarm01.{s}", f"wrist.{s}")
            cl = self._dir(f"clavicle.{s}", f"upperarm01.{s}")
            add(f"upperarm01.{s}", np.cross(ua, _UP), get("pose_arm_abduction"))
            add(f"clavicle.{s}", np.cross(cl, _UP), get("pose_shoulder_elevation"))
            add(f"clavicle.{s}", np.cross(cl, _FRONT), get("pose_shoulder_protraction"))
            add(f"lowerarm01.{s}", np.cross(ua, fa), get("pose_elbow_flexion"))
            # the same sign pronates both sides (a mirrored rotation about a mirrored axis)
            add(f"lowerarm02.{s}", fa if s == "L" else -fa, get("pose_forearm_rotation"))
            leg = self._dir(f"upperleg01.{s}", f"lowerleg01.{s}")
            out = _LEFT if s == "L" else -_LEFT
            stance = np.asarray(angles["pose_stance"])
            add(f"upperleg01.{s}", np.cross(leg, out), stance)
            add(f"foot.{s}", np.cross(leg, out), -stance)       # feet stay level
        for bone in ("spine04", "spine02"):
            add(bone, _LEFT, 0.5 * np.asarray(angles["pose_spine_flexion"]))
            add(bone, -_FRONT, 0.5 * np.asarray(angles["pose_spine_lateral"]))
            add(bone, _UP, 0.5 * np.asarray(angles["pose_spine_twist"]))
        add("neck01", _LEFT, angles["pose_neck_flexion"])
        add("head", _LEFT, angles["pose_head_flexion"])
        add("head", -_FRONT, angles["pose_head_tilt"])
        add("head", _UP, angles["pose_head_turn"])
        return rot

    def pose(self, angles: dict | None, n: int) -> np.ndarray:
        """(n, 104, 4, 4) float64 deltas: the template pose with ``angles`` (name -> (n,)
        degrees, :func:`pose_names`) applied; the template pose itself where ``angles`` is
        None."""
        out = np.repeat(self.base[None], n, axis=0)
        if angles is None:
            return out
        for bone, r in self.rotations({k: np.broadcast_to(np.asarray(v, dtype=np.float64), (n,))
                                       for k, v in angles.items()}).items():
            c = self.index[bone]
            p = self.parents[c]
            gp = self.chain[p] if p >= 0 else np.eye(3)
            out[:, c, :3, :3] = gp.T @ r @ gp @ self.base[c, :3, :3]
        return out


def pose_rig(template, sex: str, model) -> PoseRig:
    """The :class:`PoseRig` of ``sex`` (kept in ``template.derived``)."""
    from .correspondence import correspondence

    return template.derived(("pose_rig", sex), lambda: PoseRig(model, correspondence(template,
                                                                                     sex)))


def subject_pose(template, sex: str, model, skeletal: dict, n: int):
    """(n, 104, 4, 4) float32 torch pose of ``n`` subjects: the template pose, varied by the
    pose angles in ``skeletal`` where it has them (recipe real-v2; open-v1 has none and gets
    the template pose bit for bit)."""
    import torch

    names = pose_names()
    have = [k for k in names if k in skeletal]
    if not have:
        from .correspondence import correspondence

        return correspondence(template, sex).pose_tensor(n)
    if len(have) != len(names):
        missing = sorted(set(names) - set(have))
        raise ValueError(f"skeletal parameters have only part of the pose (missing {missing})")
    rig = pose_rig(template, sex, model)
    return torch.from_numpy(rig.pose({k: skeletal[k] for k in names}, n).astype(np.float32))
