"""Front end of scan registration: any mesh or point cloud -> one clean standing body in the
model's orientation (metres, +y up, facing +z, +x the subject's left; paper section 3.1).

Steps, each decided from the shape alone and reported (:class:`Prepared`):

1. **Units** from the size: a first guess from the bounding box (m / cm / mm), checked against
   the stature once the body is isolated (1.0-2.4 m).
2. **Floor or platform**: planes found by RANSAC on a 2 cm voxel grid (so that the sampling
   density of the file does not matter) count as floor when they are large (at least 0.4 m
   across both ways), have the rest of the scan on one side and lie across the body's long
   axis; everything up to 1 cm above them is dropped (the soles become a hole, which the
   registration tolerates).
3. **One body**: connected components of the occupied voxels (gaps up to two voxels bridged, so
   a hand separated by a scanning hole stays attached); the largest is kept, clutter dropped;
   a second component of body size means two people.
4. **Up axis**: the floor's normal, or the principal axis of the body's voxels; head and feet
   are told apart by the end cross-sections (two spread feet against one crown).
5. **Facing**: the left-right axis is the principal horizontal axis of the two legs at knee
   height; its sign comes from the feet, which reach far ahead of the ankles (the toes) and
   only a little behind them (the heels). The body fit checks it (turned round if the body
   fits better so).
6. **Normals** (mesh: area-weighted vertex normals; cloud: local PCA, oriented later against
   the fitted body) and a 1 cm voxel subsample for the fits.

Every refusal is one :class:`~tailorme.errors.InvalidInputError` line naming the input.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from ..errors import InvalidInputError
from ..mesh.geometry import vertex_normals

#: Plausible stature of a whole standing adult body, metres.
STATURE_M = (1.0, 2.4)
#: (name, metres per unit) tried for the units, in this order.
UNITS = (("m", 1.0), ("cm", 0.01), ("mm", 0.001))
#: Fewest points accepted as a body scan.
MIN_POINTS = 500
#: Voxel edge (m) of the grid on which floors, components and axes are found.
VOXEL = 0.02
#: Voxel edge (m) of the subsample used by the fits.
FIT_VOXEL = 0.01
#: Points up to this height above a floor plane belong to the floor (m).
FLOOR_CLEARANCE = 0.01
#: The body stands on a floor plane when its lowest points are at most this far above it (m;
#: the clearance plus a hole under the soles).
FLOOR_CONTACT = 0.08
#: Smallest elongation (largest / second principal spread of the body's voxels) of a body.
MIN_ELONGATION = 1.6


@dataclass(frozen=True)
class Prepared:
    """A scan cut down to one body, in the canonical frame (metres, +y up, facing +z).

    ``points`` (n, 3), ``normals`` (n, 3) unit (``oriented``: whether they point outwards;
    a cloud's are only consistent after :func:`orient_normals`), ``faces`` (m, 3) into
    ``points`` ((0, 3) for a cloud), ``fit_points`` / ``fit_normals`` (k, 3) the 1 cm voxel
    subsample; ``rotation`` (3, 3), ``scale`` (metres per unit) and ``translation`` (3,) with
    ``canonical = scale * scan @ rotation.T + translation``; ``floor``: the body stands on a
    floor found in the scan, which is then the plane y = 0 (else y = 0 is the lowest point);
    ``report`` (JSON-ready).
    """

    points: np.ndarray
    normals: np.ndarray
    faces: np.ndarray
    fit_points: np.ndarray
    fit_normals: np.ndarray
    oriented: bool
    rotation: np.ndarray
    scale: float
    translation: np.ndarray
    floor: bool = False
    report: dict = field(default_factory=dict)

    @property
    def is_cloud(self) -> bool:
        return len(self.faces) == 0

    def to_scan(self, x: np.ndarray) -> np.ndarray:
        """Canonical-frame points (..., 3) -> the scan's own frame and units."""
        return ((np.asarray(x) - self.translation) @ self.rotation) / self.scale

    def transform(self) -> np.ndarray:
        """(4, 4) homogeneous scan -> canonical map (column vectors, scale included)."""
        out = np.eye(4)
        out[:3, :3], out[:3, 3] = self.scale * self.rotation, self.translation
        return out


# --------------------------------------------------------------------------------------------
# voxels


def _voxels(points: np.ndarray, size: float):
    """(unique integer voxel coordinates (k, 3), voxel of each point (n,))."""
    q = np.floor(points / size).astype(np.int64)
    return np.unique(q, axis=0, return_inverse=True)


def _pack(q: np.ndarray) -> np.ndarray:
    q = q + (1 << 20)
    return (q[:, 0] << 42) | (q[:, 1] << 21) | q[:, 2]


def voxel_components(cells: np.ndarray, reach: int = 2) -> np.ndarray:
    """(k,) component label of each occupied voxel (k, 3); voxels within ``reach`` cells of
    each other (Chebyshev) are connected, so gaps up to ``reach - 1`` cells are bridged."""
    keys = _pack(cells)
    order = np.argsort(keys)
    sk = keys[order]
    r = np.arange(-reach, reach + 1)
    offs = np.stack(np.meshgrid(r, r, r, indexing="ij"), -1).reshape(-1, 3)
    rows, cols = [], []
    for o in offs:
        if not o.any():
            continue
        nk = _pack(cells + o)
        j = np.searchsorted(sk, nk)
        hit = (j < len(sk)) & (sk[np.minimum(j, len(sk) - 1)] == nk)
        rows.append(np.flatnonzero(hit))
        cols.append(order[j[hit]])
    i, j = np.concatenate(rows), np.concatenate(cols)
    g = coo_matrix((np.ones(len(i)), (i, j)), shape=(len(cells), len(cells)))
    return connected_components(g, directed=False)[1]


# --------------------------------------------------------------------------------------------
# floor


def _plane_ransac(c: np.ndarray, rng: np.random.Generator, tol: float, tries: int = 300):
    """Best plane (unit normal, offset) by inlier count among ``tries`` random triples."""
    best, best_n = None, -1
    tri = rng.integers(0, len(c), size=(tries, 3))
    a, b, d = c[tri[:, 0]], c[tri[:, 1]], c[tri[:, 2]]
    nrm = np.cross(b - a, d - a)
    ln = np.linalg.norm(nrm, axis=1)
    ok = ln > 1e-9
    nrm, a = nrm[ok] / ln[ok, None], a[ok]
    off = np.einsum("ij,ij->i", nrm, a)
    for k in range(0, len(nrm), 50):  # (50, n) distances at a time
        cnt = (np.abs(c @ nrm[k:k + 50].T - off[k:k + 50]) < tol).sum(0)
        i = int(cnt.argmax())
        if cnt[i] > best_n:
            best, best_n = (nrm[k + i], off[k + i]), int(cnt[i])
    return best


def _floor(centres: np.ndarray, rng: np.random.Generator):
    """A floor or platform plane among the voxel centres (k, 3): (normal towards the body,
    offset, inlier mask) or None."""
    if len(centres) < 50:
        return None
    nrm, off = _plane_ransac(centres, rng, 0.75 * VOXEL)
    d = centres @ nrm - off
    inl = np.abs(d) < 0.75 * VOXEL
    rest = centres[~inl]
    if inl.sum() < 150 or len(rest) < 100:
        return None
    # refine by least squares on the inliers
    p = centres[inl]
    u, s, vt = np.linalg.svd(p - p.mean(0), full_matrices=False)
    nrm = vt[2] * np.sign(vt[2] @ nrm)
    off = float(p.mean(0) @ nrm)
    if s[1] / np.sqrt(len(p)) < 0.1:  # sd across the narrow direction: < 0.35 m across
        return None
    d = rest @ nrm - off
    above = float((d > 0).mean())
    if 0.05 < above < 0.95:
        return None
    if above < 0.5:
        nrm, off, d = -nrm, -off, -d
    r = rest - rest.mean(0)
    major = np.linalg.svd(r, full_matrices=False)[2][0]
    if abs(major @ nrm) < 0.6:  # the body stands across the plane (clutter may tilt the axis)
        return None
    return nrm, off, centres @ nrm - off < FLOOR_CLEARANCE


# --------------------------------------------------------------------------------------------
# axes


def _perp(v: np.ndarray, up: np.ndarray) -> np.ndarray:
    w = v - (v @ up) * up
    return w / np.linalg.norm(w)


def _slab(h: np.ndarray, lo: float, hi: float) -> np.ndarray:
    return (h >= lo) & (h <= hi)


def _end_score(pts: np.ndarray, up: np.ndarray, h: np.ndarray, lo: float, hi: float) -> float:
    """Occupied voxels times horizontal spread in the slab lo-hi (fraction of the height)."""
    s = pts[_slab(h, lo, hi)]
    if len(s) < 3:
        return 0.0
    flat = s - np.outer(s @ up, up)
    spread = np.sqrt(np.linalg.eigvalsh(np.cov(flat.T)).clip(0)[-2:].sum())
    return len(s) * spread


def body_axes(centres: np.ndarray, up: np.ndarray | None, name: str):
    """(up, forward, left, height, facing confidence) of a body given by its voxel centres
    (k, 3); ``up`` if known (from a floor), else the principal axis with head and feet told
    apart. The confidence (0..1) is the asymmetry of the feet about the ankles."""
    c = centres - centres.mean(0)
    ev, vecs = np.linalg.eigh(np.cov(c.T))
    if ev[-1] < MIN_ELONGATION ** 2 * ev[-2]:
        raise InvalidInputError(
            f"{name}: does not look like a standing human body (its extents are "
            f"{', '.join(f'{2 * np.sqrt(e):.2f}' for e in ev[::-1])} m sd: not elongated)")
    if up is None:
        up = vecs[:, -1]
        h = c @ up
        h = (h - h.min()) / np.ptp(h)
        feet_low = _end_score(c, up, h, 0.0, 0.05)
        feet_high = _end_score(c, up, h, 0.95, 1.0)
        if feet_high > feet_low:  # two spread feet carry more surface than one crown
            up = -up
    h = c @ up
    height = float(np.ptp(h))
    h = (h - h.min()) / height
    knees = c[_slab(h, 0.2, 0.3)]
    if len(knees) < 5:
        raise InvalidInputError(f"{name}: no legs found at knee height (not a standing body?)")
    kf = knees - np.outer(knees @ up, up)
    kv = np.linalg.eigh(np.cov(kf.T))[1]
    left = _perp(kv[:, -1], up)
    forward = np.cross(left, up)
    # the toes reach far ahead of the ankles, the heels only a little behind them
    feet, ankles = c[_slab(h, 0.0, 0.035)], c[_slab(h, 0.045, 0.07)]
    confidence = 0.0
    if len(feet) > 3 and len(ankles):
        lo, hi = np.percentile((feet - ankles.mean(0)) @ forward, [5, 95])
        confidence = float(abs(hi + lo) / max(hi - lo, 1e-9))
        if hi + lo < 0:
            forward, left = -forward, -left
    return up, forward, np.cross(up, forward), height, confidence


# --------------------------------------------------------------------------------------------
# normals and subsampling


def surface_samples(points: np.ndarray, faces: np.ndarray, step: float,
                    rng: np.random.Generator) -> np.ndarray:
    """About one random point per ``step`` x ``step`` of surface on the triangles (m, 3) of
    ``points`` (n, 3), area-weighted: (k, 3)."""
    a, b, c = points[faces[:, 0]], points[faces[:, 1]], points[faces[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    n = int(min(np.ceil(area.sum() / step ** 2), 2_000_000))
    if n == 0 or not area.sum() > 0:
        return np.zeros((0, 3))
    fi = rng.choice(len(faces), size=n, p=area / area.sum())
    u, v = rng.random(n), rng.random(n)
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    return a[fi] + u[:, None] * (b[fi] - a[fi]) + v[:, None] * (c[fi] - a[fi])


def cloud_normals(points: np.ndarray, k: int = 16) -> np.ndarray:
    """(n, 3) unit normals of a point cloud by local PCA (unoriented)."""
    _, nb = cKDTree(points).query(points, k=min(k, len(points)))
    q = points[nb] - points[nb].mean(1, keepdims=True)
    cov = np.einsum("nki,nkj->nij", q, q)
    return np.linalg.eigh(cov)[1][:, :, 0]


def voxel_pick(points: np.ndarray, size: float) -> np.ndarray:
    """Indices of one point per ``size`` voxel (the one nearest the voxel's mean), sorted."""
    _, inv = _voxels(points, size)
    n = inv.max() + 1
    mean = np.zeros((n, 3))
    np.add.at(mean, inv, points)
    mean /= np.bincount(inv, minlength=n)[:, None]
    d = np.linalg.norm(points - mean[inv], axis=1)
    order = np.lexsort((d, inv))
    return np.sort(order[np.r_[True, inv[order][1:] != inv[order][:-1]]])


def _outward(points: np.ndarray, normals: np.ndarray, up: np.ndarray) -> bool:
    """Whether mesh normals point away from the body's vertical axis on the whole."""
    h = points @ up
    bins = np.clip(((h - h.min()) / max(np.ptp(h), 1e-9) * 20).astype(int), 0, 19)
    centre = np.zeros((20, 3))
    np.add.at(centre, bins, points)
    centre /= np.maximum(np.bincount(bins, minlength=20), 1)[:, None]
    radial = points - centre[bins]
    radial -= np.outer(radial @ up, up)
    return float(np.einsum("ij,ij->i", radial, normals).sum()) >= 0


# --------------------------------------------------------------------------------------------
# the front end


def _unit_guess(v: np.ndarray) -> tuple[str, float]:
    lo, hi = np.percentile(v, [0.5, 99.5], axis=0)
    diag = float(np.linalg.norm(hi - lo))
    if diag < 20:
        return UNITS[0]
    return UNITS[1] if diag < 800 else UNITS[2]


def prepare(vertices: np.ndarray, faces: np.ndarray, name: str = "scan",
            seed: int = 0, _unit: tuple[str, float] | None = None) -> Prepared:
    """Cut a raw scan down to one body in the canonical frame (see the module docstring).

    vertices (n, 3) in the file's units, faces (m, 3) int ((0, 3) for a point cloud)."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if v.ndim != 2 or v.shape[1] != 3:
        raise InvalidInputError(f"{name}: expected (n, 3) points, got {v.shape}")
    if not np.isfinite(v).all():
        raise InvalidInputError(f"{name}: {int((~np.isfinite(v)).any(1).sum())} points have "
                                f"NaN or infinite coordinates")
    if len(v) < MIN_POINTS:
        raise InvalidInputError(f"{name}: only {len(v)} points, too few for a body scan "
                                f"(at least {MIN_POINTS})")
    if len(f):  # points that no face uses are scanner debris, not surface
        used = np.zeros(len(v), bool)
        used[f.ravel()] = True
        if used.sum() >= MIN_POINTS:
            keep = np.flatnonzero(used)
            remap = np.full(len(v), -1)
            remap[keep] = np.arange(len(keep))
            v, f = v[keep], remap[f]
    unit = _unit or _unit_guess(v)
    p = v * unit[1]
    if np.ptp(p, axis=0).max() < 1e-3:
        raise InvalidInputError(f"{name}: all points coincide (not a body)")
    rng = np.random.default_rng(seed)
    # the voxels a mesh's surface passes through, not only those holding a vertex: a
    # decimated mesh's triangles span several voxels, and its limbs would fall apart
    q = np.r_[p, surface_samples(p, f, VOXEL / 2, rng)] if len(f) else p
    cells, vox_all = _voxels(q, VOXEL)
    vox_of = vox_all[:len(p)]
    centres = (cells + 0.5) * VOXEL
    alive = np.ones(len(cells), bool)
    up, planes = None, []
    above_all = np.ones(len(q), bool)
    for _ in range(2):  # a floor and a platform on it
        fl = _floor(centres[alive], rng)
        if fl is None:
            break
        nrm, off, _ = fl
        up = nrm if up is None else up
        above_all &= q @ nrm - off >= FLOOR_CLEARANCE
        # a voxel stays while it holds a point above every floor found so far
        alive &= np.bincount(vox_all[above_all], minlength=len(cells)) > 0
        planes.append((nrm, off))
    above = above_all[:len(p)]
    if alive.sum() < 50:
        raise InvalidInputError(f"{name}: nothing is left once the floor is removed")
    idx = np.flatnonzero(alive)
    comp = voxel_components(cells[idx])
    sizes = np.bincount(comp)
    order = np.argsort(sizes)[::-1]
    body_vox = idx[comp == order[0]]
    if len(order) > 1 and sizes[order[1]] >= 0.35 * sizes[order[0]]:
        other = centres[idx[comp == order[1]]]
        if np.ptp(other @ np.linalg.svd(other - other.mean(0), full_matrices=False)[2][0]) > 1.0:
            raise InvalidInputError(f"{name}: holds two bodies ({sizes[order[0]]} and "
                                    f"{sizes[order[1]]} occupied 2 cm cells): crop the scan "
                                    f"to one person")
    up, forward, left, height, facing_conf = body_axes(centres[body_vox], up, name)
    h_m = height  # from voxel centres: within a voxel of the point extent
    if not STATURE_M[0] - VOXEL <= h_m <= STATURE_M[1] + VOXEL:
        if _unit is None:
            for cand in UNITS:
                if cand != unit and STATURE_M[0] <= h_m / unit[1] * cand[1] <= STATURE_M[1]:
                    return prepare(vertices, faces, name, seed, _unit=cand)
        raise InvalidInputError(
            f"{name}: the body is {h_m / unit[1]:.4g} {unit[0]} tall, not a whole standing "
            f"adult ({STATURE_M[0]}-{STATURE_M[1]} m in m, cm or mm): a fragment, or not a "
            f"body scan")
    in_body = np.zeros(len(cells), bool)
    in_body[body_vox] = True
    keep = in_body[vox_of] & above
    R = np.stack([left, up, forward])  # rows: canonical axes in scan coordinates (metres)
    pts = p[keep] @ R.T
    if len(f):
        remap = np.full(len(p), -1)
        remap[np.flatnonzero(keep)] = np.arange(int(keep.sum()))
        fk = remap[f]
        fk = fk[(fk >= 0).all(1)]
        if len(fk) == 0:
            raise InvalidInputError(f"{name}: no faces are left on the body")
    else:
        fk = np.zeros((0, 3), np.int64)
    ymin = pts[:, 1].min()
    even = pts[voxel_pick(pts, VOXEL)]  # a point mean would follow a dense mesh's hands
    hh = (even[:, 1] - ymin) / np.ptp(pts[:, 1])
    mid = even[_slab(hh, 0.4, 0.6)].mean(0)
    # the soles stand on the highest plane found (a platform on the floor); it is the floor
    # only where the body's lowest points are just above it (holes under the feet allowed)
    tops = [o * float(n @ up) for n, o in planes if n @ up > 0.95]
    floor_y = max(tops) if tops else None
    on_floor = floor_y is not None and -0.005 <= ymin - floor_y <= FLOOR_CONTACT
    t = np.array([-mid[0], -(floor_y if on_floor else ymin), -mid[2]])
    pts = pts + t
    if len(fk):
        nrm = vertex_normals(pts, fk, weighting="area")
        lone = np.linalg.norm(nrm, axis=1) < 0.5  # vertices of degenerate faces only
        nrm[lone] = [0.0, 1.0, 0.0]
        flipped = not _outward(pts, nrm, np.array([0.0, 1.0, 0.0]))
        if flipped:
            nrm = -nrm
        oriented = True
    else:
        nrm, oriented, flipped = cloud_normals(pts), False, False
    sub = voxel_pick(pts, FIT_VOXEL)
    fp, fn = pts[sub], nrm[sub]
    report = {
        "input_points": int(len(vertices)), "input_faces": int(len(faces)),
        "kind": "mesh" if len(fk) else "point cloud",
        "units": unit[0], "metres_per_unit": unit[1],
        "up_axis": axis_name(up), "facing_axis": axis_name(forward),
        "up_vector": up.round(6).tolist(), "facing_vector": forward.round(6).tolist(),
        "facing_confidence": round(facing_conf, 3),
        "floor_planes_removed": len(planes), "stands_on_floor": bool(on_floor),
        "points_kept": int(keep.sum()),
        "points_removed": int(len(p) - keep.sum()),
        "components_dropped": int(len(sizes) - 1), "height_m": round(float(np.ptp(pts[:, 1])), 4),
        "normals_flipped": bool(flipped),
    }
    return Prepared(points=pts, normals=nrm, faces=fk, fit_points=fp, fit_normals=fn,
                    oriented=oriented, rotation=R, scale=unit[1], translation=t,
                    floor=on_floor, report=report)


def axis_name(v: np.ndarray) -> str:
    """'+z', '-y', ... for a vector within 10 degrees of a scan axis, else the vector."""
    i = int(np.argmax(np.abs(v)))
    if abs(v[i]) > np.cos(np.radians(10)):
        return ("+" if v[i] > 0 else "-") + "xyz"[i]
    return "(" + ", ".join(f"{x:.3f}" for x in v) + ")"


def orient_normals(normals: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """``normals`` (n, 3) flipped where they point against ``reference`` (n, 3)."""
    s = np.sign(np.einsum("ij,ij->i", normals, reference))
    return normals * np.where(s == 0, 1.0, s)[:, None]
