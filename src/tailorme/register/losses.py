"""Robust closest-point losses between a posable body's points and a scan (scan
registration, :mod:`tailorme.register.body_fit`): the Gauss-Newton normal equations of both-way
point-to-plane pairs with Geman-McClure weights and the floor, a robust chamfer for coarse
grids, and trimmed rigid ICP. Plain (n, 3) arrays in the canonical scan frame (metres)."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

#: Floor contact: body points within FLOOR_BAND (m) of its lowest pair with the floor, each at
#: FLOOR_WEIGHT times the weight of a scan pair.
FLOOR_BAND, FLOOR_WEIGHT = 0.004, 5.0
#: Weight of the point-to-point part of a closest-point residual (the rest is point-to-plane).
POINT_WEIGHT = 0.2
#: :func:`chamfers`: scan points with a fixed body point this near (m) search the moved points
#: this far only (the 27 poses of an arm grid: 2 cm 88 ms, unbounded 149 ms, each pose on
#: its own 198 ms).
NEAR_FIXED = 0.02


def normal_equations(X: np.ndarray, Jx: np.ndarray, N: np.ndarray, scan: "ScanPoints",
                     sigma: float, floor: np.ndarray | None = None):
    """Gauss-Newton normal equations (H (P+6, P+6), g (P+6,), robust cost) of the closest-point
    pairs both ways between body points X (n, 3) with unit normals N (n, 3) and the scan, for
    the unknowns (rigid rotation (3) about the centroid, translation (3), then the P columns of
    ``Jx`` (P, n, 3)). Residuals: point-to-plane along the target normal plus
    :data:`POINT_WEIGHT` point-to-point; iteratively reweighted Geman-McClure at scale
    ``sigma``; pairs beyond 3 sigma or with normals more than 60 degrees apart dropped (sign
    ignored where the scan's normals are not oriented). With ``floor`` (rows of X: the
    body's soles) those and the body's lowest points (within :data:`FLOOR_BAND` of its
    lowest) also pair with the floor plane y = 0, at :data:`FLOOR_WEIGHT` times a scan pair's
    weight: where the soles are cut off with the floor, the floor still fixes the length of
    the legs, and heels and balls both on it keep the fit from lengthening the legs by
    turning the ankles (on tiptoe) and shortening the thighs to match."""
    d1, j1 = scan.tree.query(X)
    d2, j2 = cKDTree(X).query(scan.p)
    # pairs: (body vertex, scan point, normal of the target side, normal of the source side)
    bi = np.r_[np.arange(len(X)), j2]
    sj = np.r_[j1, np.arange(len(scan.p))]
    nt = np.r_[scan.n[j1], N[j2]]
    ns = np.r_[N, scan.n]
    c = np.einsum("ij,ij->i", nt, ns)
    ok = (np.r_[d1, d2] < 3 * sigma) & ((np.abs(c) if not scan.oriented else c) > 0.5)
    bi, sj, nt = bi[ok], sj[ok], nt[ok]
    d = X[bi] - scan.p[sj]
    mult = np.ones(len(bi))
    if floor is not None:
        low = np.union1d(np.flatnonzero(X[:, 1] < X[:, 1].min() + FLOOR_BAND), floor)
        bi = np.r_[bi, low]
        d = np.r_[d, np.c_[np.zeros(len(low)), X[low, 1], np.zeros(len(low))]]
        nt = np.r_[nt, np.tile([0.0, 1.0, 0.0], (len(low), 1))]
        mult = np.r_[mult, np.full(len(low), FLOOR_WEIGHT)]
    plane = np.einsum("ij,ij->i", d, nt)
    r2 = plane ** 2 + POINT_WEIGHT * (d ** 2).sum(1)
    w = sigma ** 4 / (r2 + sigma ** 2) ** 2                       # IRLS weight of GM
    cost = float((sigma ** 2 * r2 / (r2 + sigma ** 2)).mean()) if len(r2) else 0.0
    w = mult * w / max(len(w), 1)
    # per body vertex: M_i = sum_pairs w (n n^T + beta I), b_i = M-weighted residual sum
    n = len(X)
    outer = w[:, None, None] * (nt[:, :, None] * nt[:, None, :] + POINT_WEIGHT * np.eye(3))
    M = np.zeros((n, 3, 3))
    np.add.at(M, bi, outer)
    b = np.zeros((n, 3))
    np.add.at(b, bi, np.einsum("pij,pj->pi", outer, d))
    used = np.flatnonzero(M[:, 0, 0] + M[:, 1, 1] + M[:, 2, 2] > 0)
    Jp = placed_jacobian(X[used] - X.mean(0), Jx[:, used])
    K = M[used] @ Jp
    P = Jp.shape[2]
    H = Jp.reshape(-1, P).T @ K.reshape(-1, P)
    g = Jp.reshape(-1, P).T @ b[used].reshape(-1)
    return H, g, cost


def placed_jacobian(q: np.ndarray, Jx: np.ndarray) -> np.ndarray:
    """(n, 3, 6 + P) Jacobian of points at ``q`` (n, 3) from the centroid, with respect to a
    small rotation about the centroid (d x / d w = -[q]x), a translation, then the P
    columns of ``Jx`` (P, n, 3): the unknowns of both Gauss-Newton fits of the posable body
    (this module's :func:`normal_equations` and :mod:`.unpose`'s pose fit)."""
    Jp = np.empty((len(q), 3, 6 + len(Jx)))
    Jp[:, :, :3] = -skew(q)
    Jp[:, :, 3:6] = np.eye(3)
    Jp[:, :, 6:] = Jx.transpose(1, 2, 0)
    return Jp


def skew(q: np.ndarray) -> np.ndarray:
    """(n, 3) -> (n, 3, 3) cross-product matrices [q]x."""
    z = np.zeros(len(q))
    return np.stack([np.stack([z, -q[:, 2], q[:, 1]], -1), np.stack([q[:, 2], z, -q[:, 0]], -1),
                     np.stack([-q[:, 1], q[:, 0], z], -1)], 1)


class ScanPoints:
    """Scan points (k, 3), their unit normals (k, 3) (``oriented``: whether their signs are
    known) and a KD-tree of the points."""

    def __init__(self, points, normals, oriented):
        self.p, self.n, self.oriented = points, normals, oriented
        self.tree = cKDTree(points)


def _gm(d: np.ndarray, sigma: float) -> float:
    """Mean Geman-McClure cost (0..1) of distances ``d``."""
    return (d ** 2 / (d ** 2 + sigma ** 2)).mean()


def chamfer(X: np.ndarray, scan: ScanPoints, sigma: float = 0.03) -> float:
    """Symmetric robust chamfer (Geman-McClure, 0..2) of body points X (n, 3) and the scan."""
    d1 = scan.tree.query(X)[0]
    d2 = cKDTree(X).query(scan.p)[0]
    return float(_gm(d1, sigma) + _gm(d2, sigma))


def chamfers(Xs: np.ndarray, scan: ScanPoints, sigma: float = 0.03) -> list[float]:
    """:func:`chamfer` of each of G bodies Xs (G, n, 3) that differ in some points only (the
    arm grid turns one arm), the same values bit for bit at about 0.4x the time: the points
    equal in all G are queried once, and a scan point's nearest body point is the nearer of
    its nearest fixed and its nearest moved one, the latter searched no farther than the
    former (:data:`NEAR_FIXED` for the scan points that near a fixed point, which are most)."""
    Xs = np.asarray(Xs)
    fixed = (Xs == Xs[:1]).all(axis=(0, 2))
    moved = ~fixed
    if not fixed.any() or not moved.any():
        return [chamfer(X, scan, sigma) for X in Xs]
    d1 = np.empty(Xs.shape[1])
    d1[fixed] = scan.tree.query(Xs[0, fixed])[0]
    d2_fixed = cKDTree(Xs[0, fixed]).query(scan.p)[0]
    near = d2_fixed <= NEAR_FIXED
    far_bound = float(d2_fixed[~near].max()) if (~near).any() else 0.0
    d2, out = d2_fixed.copy(), []
    for X in Xs:
        d1[moved] = scan.tree.query(X[moved])[0]
        tree = cKDTree(X[moved])
        # any bound >= a point's fixed distance leaves min(fixed, moved) exact
        for rows, bound in ((near, NEAR_FIXED), (~near, far_bound)):
            if rows.any():
                d2[rows] = np.minimum(d2_fixed[rows],
                                      tree.query(scan.p[rows], distance_upper_bound=bound)[0])
        out.append(float(_gm(d1, sigma) + _gm(d2, sigma)))
    return out


def rigid_icp(X: np.ndarray, scan: ScanPoints, iters: int = 15):
    """Trimmed rigid ICP (both ways, 80 % nearest pairs) of X (n, 3) onto the scan:
    (R (3, 3), t (3,)) with aligned = X @ R.T + t."""
    R, t = np.eye(3), np.zeros(3)
    for _ in range(iters):
        A = X @ R.T + t
        d1, j1 = scan.tree.query(A)
        d2, j2 = cKDTree(A).query(scan.p)
        a = np.r_[A[d1 <= np.percentile(d1, 80)], A[j2[d2 <= np.percentile(d2, 80)]]]
        b = np.r_[scan.p[j1[d1 <= np.percentile(d1, 80)]], scan.p[d2 <= np.percentile(d2, 80)]]
        U, _, Wt = np.linalg.svd((a - a.mean(0)).T @ (b - b.mean(0)))
        Q = (U @ np.diag([1, 1, np.sign(np.linalg.det(U @ Wt))]) @ Wt).T
        R, t = Q @ R, Q @ (t - a.mean(0)) + b.mean(0)
    return R, t


def floor_centre(X: np.ndarray) -> np.ndarray:
    """(3,) the point on the level of the lowest of X (n, 3) under the centre of its middle
    height band (40-60 %): where a body stands, to place one body over another."""
    y = X[:, 1]
    h = (y - y.min()) / np.ptp(y)
    mid = X[(h > 0.4) & (h < 0.6)].mean(0)
    return np.array([mid[0], y.min(), mid[2]])
