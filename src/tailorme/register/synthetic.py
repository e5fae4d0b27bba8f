"""Synthetic body scans with known truth, for the registration's tests and benchmark.

A scan is an Anny body (PyPI ``anny``, CC0 assets) that the open population never drew (its own
seed stream), in its own standing pose (arms abducted 10-55 degrees, elbows bent, the spine,
neck, head and stance varied as :mod:`tailorme.population.pose` does), written the way real
scans come: in another topology (Anny's own mesh, decimated to SMPL's size, subdivided, or
point-sampled), with scanner noise, holes at the soles, armpits and crown, a floor plane and
clutter, turned, moved, z-up or y-up, in metres, centimetres or millimetres. The truth is the
template-topology skin of the same body in the model's standing pose, through the exact
template <-> Anny correspondence (:func:`tailorme.population.correspondence.to_template`),
in the population's frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..core.template import Template

#: Seed offset of the synthetic bodies: populations are built from small seeds.
SEED_BASE = 7_340_000
#: Absolute arm abduction range of the synthetic scans (degrees in the frontal plane).
ARM_ABDUCTION = (10.0, 55.0)
#: Extra elbow flexion range (degrees, on top of the standing pose's ~30).
ELBOW_FLEXION = (0.0, 30.0)
_UNITS = {"m": 1.0, "cm": 100.0, "mm": 1000.0}


@dataclass(frozen=True)
class SyntheticScan:
    """``vertices`` (n, 3) and ``faces`` (m, 3) ((0, 3): a cloud) in the scan's frame and
    units; ``truth`` (23752, 3) the template-topology skin in the standing pose (metres,
    population frame); ``truth_posed`` (23752, 3) the same body in the scan's pose, in the
    scan's frame and units; ``clean`` (k, 3) noise-free surface points of the body in the
    scan's frame and units; ``info`` (JSON-ready): parameters, pose angles, options."""

    vertices: np.ndarray
    faces: np.ndarray
    truth: np.ndarray
    truth_posed: np.ndarray
    clean: np.ndarray
    info: dict = field(default_factory=dict)


def body_parameters(template: Template, sex: str, seed: int, phenotype: dict | None = None,
                    arm_abduction_deg: float | None = None):
    """(phenotypes, local changes (Anny labels), pose angles in degrees) of synthetic body
    ``seed``: the population's distributions, from a stream the population never uses, with
    the arms and elbows moved further (:data:`ARM_ABDUCTION`, :data:`ELBOW_FLEXION`).
    ``phenotype`` overrides Anny phenotypes (e.g. ``{"weight": 1.0}``: the heaviest);
    ``arm_abduction_deg`` sets both arms' abduction (frontal plane, degrees from hanging)."""
    from ..population.anny import PopulationConfig, anny_local_changes, sample_parameters
    from ..population.correspondence import anny_model
    from ..population.pose import draw_pose, pose_rig

    p = sample_parameters(PopulationConfig(sex=sex, n=1, seed=SEED_BASE + int(seed)))
    both = {**p["skeletal"], **p["soft"]}
    model = anny_model(local_changes="default")
    phen = {k: float(both[k][0]) for k in model.phenotype_labels if k in both}
    phen.update({k: float(v) for k, v in (phenotype or {}).items()})
    local = {k: float(v[0]) for k, v in anny_local_changes(
        {k: v for k, v in both.items() if k not in phen and k != "age_years"}).items()}
    rng = np.random.default_rng([SEED_BASE, int(seed)])
    angles = draw_pose(rng)
    rig = pose_rig(template, sex, model)
    target = rng.uniform(*ARM_ABDUCTION)
    target = target if arm_abduction_deg is None else float(arm_abduction_deg)
    for s, side in (("L", "l"), ("R", "r")):
        ua = rig.heads[rig.index[f"lowerarm01.{s}"]] - rig.heads[rig.index[f"upperarm01.{s}"]]
        now = np.degrees(np.arctan2(abs(ua[0]), -ua[2]))
        angles[f"pose_arm_abduction_{side}"] = float(target + rng.normal(0, 3) - now)
        angles[f"pose_elbow_flexion_{side}"] = float(rng.uniform(*ELBOW_FLEXION))
    return phen, local, angles


#: Bones whose vertices the shape beyond Anny's leaves alone (head, neck, hands, feet: E).
_BEYOND_MASK = ("head", "eye", "neck", "wrist", "finger", "metacarpal", "foot", "toe")


def beyond_field(model, stand: np.ndarray, amplitude_m: float, seed: int) -> np.ndarray:
    """A normal displacement (13718,) (m) of Anny's vertices that no Anny body has: fat pads
    at the belly (``amplitude_m``), buttocks and flanks, and eight random bumps and dents,
    Gaussian in the standing body's distance (``stand`` (13718, 3), Anny frame), faded out
    where the head, neck, hands and feet drive the skin (E). Real people's bodies leave
    Anny's space this way (fat distribution, muscle definition); the registration must follow
    them with its non-rigid step."""
    rng = np.random.default_rng([SEED_BASE, int(seed), 2])
    W = model.vertex_bone_weights.double().numpy()
    idx = model.vertex_bone_indices.long().numpy()
    masked = np.array([lb.startswith(_BEYOND_MASK) for lb in model.bone_labels])
    keep = 1.0 - (W * masked[idx]).sum(1)
    z = stand[:, 2] - stand[:, 2].min()
    h = z.max()
    torso = np.abs(stand[:, 0] - np.median(stand[:, 0])) < 0.12

    def extreme(frac, score):
        band = torso & (np.abs(z - frac * h) < 0.02)
        return stand[np.flatnonzero(band)[np.argmax(score[band])]]

    pads = [(extreme(0.56, -stand[:, 1]), 1.0, 0.11),          # belly (Anny faces -y)
            (extreme(0.49, stand[:, 1]), 0.6, 0.09),            # buttocks
            (extreme(0.60, stand[:, 0]), 0.5, 0.07),            # flanks
            (extreme(0.60, -stand[:, 0]), 0.5, 0.07)]
    free = np.flatnonzero(keep > 0.99)
    for i in rng.choice(free, 8, replace=False):
        pads.append((stand[i], rng.normal(0.0, 0.3), rng.uniform(0.04, 0.08)))
    amp = np.zeros(len(stand))
    for c, a, sig in pads:
        amp += a * np.exp(-0.5 * np.sum((stand - c) ** 2, axis=1) / sig ** 2)
    return amplitude_m * amp * keep


def _body_mesh(model, phen, local, pose, beyond=None):
    import torch

    from ..population.correspondence import posed
    from scipy.sparse.csgraph import connected_components

    from ..mesh.geometry import adjacency

    with torch.no_grad():
        out = posed(model, phen, pose, local, batch=1, outputs=True)
    V = out["vertices"][0].double().numpy()
    F = model.faces.cpu().numpy().astype(np.int64)
    if beyond is not None:  # along the normals of this pose: the same shape in every pose
        from ..mesh.geometry import vertex_normals

        V = V + beyond[:, None] * vertex_normals(V, F, weighting="area")
    _, comp = connected_components(adjacency(F, len(V)), directed=False)
    body = np.bincount(comp).argmax()  # the skin, without eyes, teeth and tongue
    keep = np.flatnonzero(comp == body)
    remap = np.full(len(V), -1)
    remap[keep] = np.arange(len(keep))
    Fb = remap[F]
    return V, V[keep], Fb[(Fb >= 0).all(1)], out["bone_poses"][0, :, :3, 3].double().numpy()


def _sample_surface(V, F, n, rng):
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    f = rng.choice(len(F), size=n, p=area / area.sum())
    u, w = rng.random(n), rng.random(n)
    flip = u + w > 1
    u[flip], w[flip] = 1 - u[flip], 1 - w[flip]
    return a[f] + u[:, None] * (b[f] - a[f]) + w[:, None] * (c[f] - a[f])


def _drop(V, F, gone):
    keep = np.flatnonzero(~gone)
    remap = np.full(len(V), -1)
    remap[keep] = np.arange(len(keep))
    if F is None or len(F) == 0:
        return V[keep], np.zeros((0, 3), np.int64)
    Fk = remap[F]
    return V[keep], Fk[(Fk >= 0).all(1)]


def _grid(size, step, z, centre):
    n = int(round(size / step)) + 1
    g = np.linspace(-size / 2, size / 2, n)
    X, Y = np.meshgrid(g + centre[0], g + centre[1], indexing="ij")
    V = np.c_[X.ravel(), Y.ravel(), np.full(X.size, z)]
    i = np.arange(n - 1)
    a = (i[:, None] * n + i[None, :]).ravel()
    F = np.r_[np.c_[a, a + n, a + 1], np.c_[a + 1, a + n, a + n + 1]]
    return V, F


def synthetic_scan(template: Template, sex: str, seed: int, *, topology: str = "anny",
                   n_points: int = 60_000, noise_mm: float = 0.0,
                   holes: tuple[str, ...] = (), floor: bool = False, clutter: bool = False,
                   units: str = "m", up: str = "y", yaw_deg: float | None = None,
                   tilt_deg: float = 0.0, max_edge_m: float = 0.008, n_vertices: int = 6890,
                   beyond_mm: float = 0.0, phenotype: dict | None = None,
                   arm_abduction_deg: float | None = None) -> SyntheticScan:
    """One synthetic scan (see the module docstring).

    topology: ``anny`` (13.7k-vertex skin), ``decimated`` (``n_vertices``: 6,890 is SMPL's
        count, 12,500 SPRING's),
        ``subdivided`` (edges split to ``max_edge_m``), ``points`` (``n_points`` surface samples)
    noise_mm: sd of Gaussian noise per coordinate (mm); holes: any of ``soles``, ``armpits``,
        ``crown``; floor / clutter: a 1.4 m floor square under the feet, a 0.3 m box beside
    units: m / cm / mm; up: ``y`` (facing +z) or ``z`` (facing -y, Anny's frame); yaw_deg
        about the up axis (None: random); tilt_deg about a random horizontal axis.
    beyond_mm: the amplitude of :func:`beyond_field` (a body outside Anny's space; the truth
        carries the same field).
    phenotype, arm_abduction_deg: as :func:`body_parameters`.
    """
    import torch

    from ..population.correspondence import (anny_model, correspondence, template_to_anny,
                                             to_template)
    from ..population.pose import pose_rig
    from ..mesh.decimate import decimate

    rng = np.random.default_rng([SEED_BASE, int(seed), 1])
    phen, local, angles = body_parameters(template, sex, seed, phenotype, arm_abduction_deg)
    model = anny_model(local_changes="default")
    corr = correspondence(template, sex)
    pose = torch.from_numpy(pose_rig(template, sex, model).pose(
        {k: np.array([v]) for k, v in angles.items()}, 1).astype(np.float32))
    stand = _body_mesh(model, phen, local, corr.pose_tensor(1))[0]
    beyond = beyond_field(model, stand, beyond_mm * 1e-3, seed) if beyond_mm else None
    full, V, F, heads = _body_mesh(model, phen, local, pose, beyond)
    if beyond is not None:
        stand = _body_mesh(model, phen, local, corr.pose_tensor(1), beyond)[0]
    truth = to_template(corr, stand, placement=True)
    truth_posed = template_to_anny(to_template(corr, full, placement=False))
    clean = _sample_surface(V, F, 40_000, rng)
    if topology == "decimated":
        lv = decimate(V, F, int(n_vertices))
        V, F = V[lv.keep], lv.faces
    elif topology == "subdivided":
        import trimesh.remesh

        V, F = trimesh.remesh.subdivide_to_size(V, F, max_edge=max_edge_m)
    elif topology == "points":
        V, F = _sample_surface(V, F, n_points, rng), np.zeros((0, 3), np.int64)
    elif topology != "anny":
        raise ValueError(f"unknown topology {topology!r}")
    z = V[:, 2]
    gone = np.zeros(len(V), bool)
    if "soles" in holes:
        gone |= z < z.min() + 0.012
    if "crown" in holes:
        gone |= z > z.max() - 0.02
    if "armpits" in holes:
        for s in "LR":
            sh = heads[model.bone_labels.index(f"upperarm01.{s}")]
            pit = sh + np.array([-np.sign(sh[0]) * 0.02, 0.0, -0.06])
            gone |= np.linalg.norm(V - pit, axis=1) < 0.045
    zmin = z.min()
    V, F = _drop(V, F, gone)
    if noise_mm > 0:
        V = V + rng.normal(0.0, noise_mm * 1e-3, V.shape)
    parts = [(V, F)]
    centre = np.r_[V[:, :2].mean(0), 0.0]
    if floor:
        parts.append(_grid(1.4, 0.01, zmin - 0.002, centre))
    if clutter:
        import trimesh

        box = trimesh.creation.box((0.3, 0.3, 0.3))
        bv, bf = trimesh.remesh.subdivide_to_size(box.vertices, box.faces, max_edge=0.03)
        parts.append((bv + centre + np.array([0.95, 0.3, zmin + 0.15]), bf))
    if len(F) == 0:  # a cloud: the floor and the box as points too
        parts = [parts[0]] + [(_sample_surface(pv, pf, 8000, rng), F) for pv, pf in parts[1:]]
    offs = np.cumsum([0] + [len(p[0]) for p in parts])
    V = np.concatenate([p[0] for p in parts])
    F = np.concatenate([p[1] + o for p, o in zip(parts, offs)]).astype(np.int64)
    # frame: Anny's (z up, facing -y), or the template's (y up, facing +z)
    R = np.eye(3) if up == "z" else np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])
    upv = R @ np.array([0.0, 0, 1])
    yaw = rng.uniform(0, 360) if yaw_deg is None else yaw_deg
    R = _rot(upv, yaw) @ R
    if tilt_deg:
        h = np.cross(upv, rng.normal(size=3))
        R = _rot(h / np.linalg.norm(h), tilt_deg) @ R
    t = rng.uniform(-1.0, 1.0, 3)
    k = _UNITS[units]

    def place(x):
        return (x @ R.T + t) * k

    info = {"seed": int(seed), "sex": sex, "topology": topology, "noise_mm": noise_mm,
            "holes": list(holes), "floor": floor, "beyond_mm": float(beyond_mm),
            "clutter": clutter, "units": units,
            "up": up, "yaw_deg": float(yaw), "tilt_deg": float(tilt_deg),
            "phenotype": phen, "local_changes": local, "pose_deg": angles,
            "points": int(len(V)), "faces": int(len(F)),
            "scan_up": (R @ [0.0, 0, 1]).tolist(), "scan_facing": (R @ [0.0, -1, 0]).tolist()}
    return SyntheticScan(place(V), F, truth, place(truth_posed), place(clean), info)


def _rot(axis, deg):
    a = np.radians(deg)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(a) * k + (1 - np.cos(a)) * (k @ k)
