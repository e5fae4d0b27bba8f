"""The mesh kernel layer (tailorme.mesh) on small synthetic meshes: property checks."""

import numpy as np
import pytest

from tailorme.mesh import closest as CL
from tailorme.mesh import decimate as D
from tailorme.mesh import geometry as G
from tailorme.mesh import intersect as I
from tailorme.mesh import nricp as N
from tailorme.mesh import rbf as R
from meshes import icosphere


def cube(h=1.0):
    """Outward-oriented cube [-h, h]^3, 8 vertices, 12 triangles."""
    V = h * np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    return V, np.array([t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))])


def grid(n=5):
    """A flat z = 0 grid of n x n vertices over [0, 1]^2 (right triangles)."""
    x, y = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n), indexing="ij")
    V = np.stack([x.ravel(), y.ravel(), np.zeros(n * n)], 1)
    F = [(i * n + j, (i + 1) * n + j, (i + 1) * n + j + 1) for i in range(n - 1) for j in range(n - 1)]
    F += [(i * n + j, (i + 1) * n + j + 1, i * n + j + 1) for i in range(n - 1) for j in range(n - 1)]
    return V, np.array(F)


def _segment_d(p, a, b):
    t = np.clip(np.einsum("ij,ij->i", p - a, b - a) / np.einsum("ij,ij->i", b - a, b - a), 0, 1)
    return np.linalg.norm(p - a - t[:, None] * (b - a), axis=1)


def reference_distance(p, a, b, c):
    """Point-triangle distance the other way: the plane if p projects inside, else the edges."""
    n = np.cross(b - a, c - a)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    s = np.einsum("ij,ij->i", p - a, n)
    q = p - s[:, None] * n
    inside = np.ones(len(p), bool)
    for u, v in ((a, b), (b, c), (c, a)):
        inside &= np.einsum("ij,ij->i", np.cross(v - u, q - u), n) >= 0
    edge = np.minimum(np.minimum(_segment_d(p, a, b), _segment_d(p, b, c)), _segment_d(p, c, a))
    return np.where(inside, np.abs(s), edge)


# --- closest points ------------------------------------------------------------------------

def test_closest_point_matches_a_second_method():
    rng = np.random.default_rng(0)
    p, a, b, c = (rng.normal(size=(5000, 3)) for _ in range(4))
    w = CL.closest_point_on_triangles(p, a, b, c)
    assert w.shape == (5000, 3) and w.min() >= -1e-12 and np.allclose(w.sum(1), 1)
    q = w[:, :1] * a + w[:, 1:2] * b + w[:, 2:] * c
    np.testing.assert_allclose(np.linalg.norm(p - q, axis=1), reference_distance(p, a, b, c),
                               atol=1e-12)
    # no sample of the triangle is closer than the point found
    s = rng.dirichlet(np.ones(3), size=400)  # (400, 3) barycentric samples
    pts = np.einsum("sk,nkc->nsc", s, np.stack([a, b, c], 1)[:200])
    assert (np.linalg.norm(pts - p[:200, None], axis=2).min(1)
            >= np.linalg.norm(p - q, axis=1)[:200] - 1e-12).all()
    # broadcasting: one point against many triangles
    one = CL.closest_point_on_triangles(p[0], a[:10], b[:10], c[:10])
    np.testing.assert_array_equal(one, CL.closest_point_on_triangles(
        np.repeat(p[:1], 10, 0), a[:10], b[:10], c[:10]))


def test_nearest_faces_against_brute_force():
    V, F = icosphere(3)
    rng = np.random.default_rng(1)
    d = rng.normal(size=(3000, 3))
    P = d / np.linalg.norm(d, axis=1, keepdims=True) * rng.uniform(0.9, 1.1, (3000, 1))
    face, bary, pts, dist = CL.NearestFaces(V, F, k=12).closest(P)
    tri = V[F]
    allw = CL.closest_point_on_triangles(P[:, None], tri[None, :, 0], tri[None, :, 1],
                                         tri[None, :, 2])
    alld = np.linalg.norm(np.einsum("nmk,mkc->nmc", allw, tri) - P[:, None], axis=2)
    np.testing.assert_allclose(dist, alld.min(1), atol=1e-12)
    np.testing.assert_allclose(pts, np.einsum("nk,nkc->nc", bary, tri[face]), atol=1e-15)
    np.testing.assert_allclose(np.linalg.norm(pts - P, axis=1), dist, atol=1e-12)
    # a face subset is searched only among its own faces
    sub = np.flatnonzero(V[F].mean(1)[:, 2] > 0)
    assert np.isin(CL.NearestFaces(V, F, sub).closest(P)[0], sub).all()


def test_closest_on_faces_candidates():
    V, F = icosphere(1)
    P = np.array([[0.0, 0.0, 2.0], [0.0, 0.0, -2.0]])
    cand = np.array([[3, -1, 7], [-1, -1, -1]])
    face, bary, dist = CL.closest_on_faces(V, F, P, cand)
    assert face[0] in (3, 7) and face[1] == -1 and np.isinf(dist[1])
    ref = reference_distance(np.repeat(P[:1], 2, 0), V[F[[3, 7], 0]], V[F[[3, 7], 1]],
                             V[F[[3, 7], 2]])
    assert dist[0] == pytest.approx(ref.min(), abs=1e-12)


@pytest.mark.parametrize("coarse", [1, 2])
def test_closest_weights_reproduce_surface_points(coarse):
    V, F = icosphere(coarse)
    rng = np.random.default_rng(2)
    f = rng.integers(0, len(F), 500)
    s = rng.dirichlet(np.ones(3), 500)
    P = np.einsum("nk,nkc->nc", s, V[F[f]])  # points on the coarse surface
    P = np.vstack([P, V])  # ... and the vertices themselves
    big = np.repeat(P, 30, 0)  # > 2e6 point-face pairs: the nearest-candidates branch
    for Q in (P, big):
        idx, w = CL.closest_weights(Q, V, F, k=8)
        np.testing.assert_allclose(np.einsum("nk,nkc->nc", w, V[idx]), Q, atol=1e-12)
        assert np.allclose(w.sum(1), 1.0) and w.min() >= -1e-12
    idx, w = CL.closest_weights(P, V, F, vertex_of=np.arange(500, 500 + len(V)))
    np.testing.assert_array_equal(idx[500:], np.repeat(np.arange(len(V))[:, None], 3, 1))
    np.testing.assert_array_equal(w[500:], np.tile([1.0, 0, 0], (len(V), 1)))


# --- geometry -------------------------------------------------------------------------------

def test_volumes_of_cube_and_sphere():
    V, F = cube(0.5)
    assert G.enclosed_volume(V, F) == pytest.approx(1.0, abs=1e-12)
    assert G.enclosed_volume(V + [3.0, -2.0, 1.0], F) == pytest.approx(1.0, abs=1e-12)
    assert G.enclosed_volume(V, F[:, ::-1]) == pytest.approx(-1.0, abs=1e-12)  # inward
    S, FS = icosphere(4, 2.0)
    vol = G.enclosed_volume(S, FS)
    assert 0.995 * 4 / 3 * np.pi * 8 < vol < 4 / 3 * np.pi * 8  # inscribed polyhedron
    batch = G.enclosed_volume(np.stack([S, 0.5 * S]), FS)
    np.testing.assert_allclose(batch, [vol, vol / 8])
    assert G.vertex_areas(V, F).sum() == pytest.approx(6.0)  # the surface area
    a = G.vertex_areas(S, FS)
    assert a.min() > 0 and a.sum() == pytest.approx(0.5 * np.linalg.norm(
        G.face_normals(S, FS, normalize=False), axis=1).sum())


@pytest.mark.parametrize("weighting", ["angle", "area"])
def test_vertex_normals_of_a_sphere_are_radial(weighting):
    V, F = icosphere(3, 0.5, (1.0, 2.0, 3.0))
    n = G.vertex_normals(V, F, weighting)
    radial = (V - [1.0, 2.0, 3.0]) / 0.5
    assert np.allclose(np.linalg.norm(n, axis=1), 1.0)
    assert np.einsum("ij,ij->i", n, radial).min() > 0.999
    batch = G.vertex_normals(np.stack([V, 2.0 * V - 1.0]), F, weighting)  # similar copies
    np.testing.assert_allclose(batch[0], n, atol=1e-15)
    np.testing.assert_allclose(batch[1], n, atol=1e-12)
    np.testing.assert_allclose(G.vertex_normals(V, F[:, ::-1], weighting), -n, atol=1e-12)
    with pytest.raises(ValueError):
        G.vertex_normals(V, F, "mean")


def test_angle_normals_match_a_numpy_reference():
    """The compiled angle-weighted normals: the unit face normals times the corner angles,
    summed per vertex (a plain numpy evaluation), on a noisy sphere."""
    V, F = icosphere(3, 0.5)
    V = V + np.random.default_rng(0).normal(scale=0.01, size=V.shape)
    fn = G.face_normals(V, F)
    ref = np.zeros_like(V)
    for k in range(3):
        e1, e2 = V[F[:, (k + 1) % 3]] - V[F[:, k]], V[F[:, (k + 2) % 3]] - V[F[:, k]]
        cos = np.sum(e1 * e2, 1) / (np.linalg.norm(e1, axis=1) * np.linalg.norm(e2, axis=1))
        np.add.at(ref, F[:, k], fn * np.arccos(cos)[:, None])
    ref /= np.linalg.norm(ref, axis=1, keepdims=True)
    np.testing.assert_allclose(G.vertex_normals(V, F), ref, atol=1e-12)


def test_face_normals_point_outwards():
    V, F = cube()
    n = G.face_normals(V, F)
    np.testing.assert_allclose(np.einsum("ij,ij->i", n, V[F].mean(1)), 1.0, atol=1e-12)


def test_laplacians_symmetric_and_rows_sum_to_zero():
    V, F = icosphere(2)
    V = V + np.random.default_rng(3).normal(scale=0.02, size=V.shape)
    n = len(V)
    for L in (G.uniform_laplacian(F, n), G.cotan_laplacian(V, F)):
        np.testing.assert_allclose(np.asarray(L.sum(axis=1)).ravel(), 0.0, atol=1e-12)
    Lc = G.cotan_laplacian(V, F)
    assert abs(Lc - Lc.T).max() < 1e-14
    assert np.linalg.eigvalsh(Lc.toarray()).max() < 1e-10  # negative semi-definite
    A = G.adjacency(F, n)
    assert (A != A.T).nnz == 0 and A.diagonal().max() == 0
    assert len(G.edges(F)) == A.nnz // 2 == 3 * len(F) // 2


def lattice(n=9, jitter=0.0, seed=0):
    """A flat z = 0 patch of near-equilateral triangles (rows offset by half a spacing);
    returns vertices, faces and the mask of interior vertices."""
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    V = np.stack([(j + 0.5 * (i % 2)).ravel(), (i * np.sqrt(3) / 2).ravel(), np.zeros(n * n)], 1)
    F = []
    for r in range(n - 1):
        for c in range(n - 1):
            a, b, u, v = r * n + c, r * n + c + 1, (r + 1) * n + c, (r + 1) * n + c + 1
            F += [(a, b, u), (b, v, u)] if r % 2 == 0 else [(a, v, u), (a, b, v)]
    F = np.array(F)
    inner = np.ones(n * n, bool)
    inner[np.concatenate(D.boundary_loops(F))] = False
    V[inner, :2] += jitter * np.random.default_rng(seed).uniform(-1, 1, (inner.sum(), 2))
    return V, F, inner


@pytest.mark.parametrize("jitter", [0.0, 0.1])  # all angles acute: no weight clamped
def test_cotan_laplacian_reproduces_linear_functions_on_a_flat_patch(jitter):
    V, F, inner = lattice(9, jitter)
    assert inner.sum() == 49
    L = G.cotan_laplacian(V, F)
    f = 0.3 + 2.0 * V[:, 0] - 1.5 * V[:, 1]
    np.testing.assert_allclose((L @ f)[inner], 0.0, atol=1e-12)
    np.testing.assert_allclose((L @ V)[inner], 0.0, atol=1e-12)  # a flat patch: no curvature
    assert np.abs(L @ (V[:, 0] ** 2))[inner].min() > 0.1  # ... but quadratics are not harmonic


def test_geodesic_distance_along_edges():
    V, F = grid(5)
    d = G.geodesic_distance_to(V, F, [0])
    assert d[0] == 0 and d[4] == pytest.approx(1.0) and d[24] == pytest.approx(np.sqrt(2))


# --- intersections and winding --------------------------------------------------------------

T = lambda *p: np.array(p, dtype=float)  # noqa: E731
TRI = T([0, 0, 0], [1, 0, 0], [0, 1, 0])
CASES = {
    "crossing": (T([0.2, 0.2, -1], [0.2, 0.2, 1], [1, 1, 0.5]), True),
    "disjoint, parallel": (T([0, 0, 1], [1, 0, 1], [0, 1, 1]), False),
    "touch at a vertex": (T([0, 0, 0], [-1, 0, 1], [0, -1, 1]), True),
    "vertex on an edge": (T([0.5, 0, 0], [0.5, -1, 1], [0.5, -1, -1]), True),
    "coplanar overlapping": (T([0.2, 0.2, 0], [2, 0.2, 0], [0.2, 2, 0]), True),
    "coplanar disjoint": (T([1, 1, 0], [2, 1, 0], [1, 2, 0]), False),
    "coplanar touching": (T([0.5, 0.5, 0], [2, 0.5, 0], [0.5, 2, 0]), True),
    "coplanar contained": (T([0.1, 0.1, 0], [0.3, 0.1, 0], [0.1, 0.3, 0]), True),
    "edge in plane, outside": (T([2, 0, 0], [3, 0, 0], [2, 0, 1]), False),
    "edge in plane, crossing": (T([-1, 0.3, 0], [2, 0.3, 0], [0, 0.3, 1]), True),
    "near miss above": (T([0.2, 0.2, 1e-9], [1, 0.2, 1], [0.2, 1, 1]), False),
    "pierces the plane outside": (T([2, 2, -1], [2, 2, 1], [3, 3, 0]), False),
}


@pytest.mark.parametrize("name", list(CASES))
def test_triangle_triangle_cases(name):
    B, expected = CASES[name]
    for P, Q in ((TRI, B), (B, TRI), (TRI[[1, 2, 0]], B[[0, 2, 1]])):  # symmetric, order-free
        assert I.triangles_intersect(P[None], Q[None])[0] == expected, name


def brute_force(V1, F1, V2, F2):
    i, j = np.meshgrid(np.arange(len(F1)), np.arange(len(F2)), indexing="ij")
    i, j = i.ravel(), j.ravel()
    hit = I.triangles_intersect(V1[F1[i]], V2[F2[j]])
    return {(int(a), int(b)) for a, b in zip(i[hit], j[hit])}


@pytest.mark.parametrize("sub1, sub2", [(2, 2), (0, 3)])
def test_grid_matches_brute_force(sub1, sub2):
    rng = np.random.default_rng(sub1 + sub2)
    V1, F1 = icosphere(sub1, 1.0)
    V2, F2 = icosphere(sub2, 0.8, (0.5, 0.1, 0.05))
    V1 = V1 + rng.normal(scale=0.01, size=V1.shape)  # break the symmetric coincidences
    pairs = I.mesh_intersections(V1, F1, V2, F2)
    ref = brute_force(V1, F1, V2, F2)
    assert len(ref) > 20
    assert {tuple(p) for p in pairs.tolist()} == ref
    assert len(pairs) == len(ref)  # each pair once
    if sub1 == 0:  # big faces crossing more than 16 small ones exercise the overflow path
        assert np.bincount(pairs[:, 0]).max() > 16
    # moving some query vertices: the incremental update equals a fresh query
    grid_ = I.TriangleGrid(V1, F1)
    old = grid_.pairs(V2, F2)
    moved = np.zeros(len(V2), bool)
    moved[::7] = True
    V3 = V2.copy()
    V3[moved] *= 1.1
    new = grid_.update_pairs(old, V3, F2, moved)
    assert {tuple(p) for p in new.tolist()} == {tuple(p) for p in grid_.pairs(V3, F2).tolist()}


def test_winding_number_icosphere():
    V, F = icosphere(3, 1.0)
    rng = np.random.default_rng(0)
    P = rng.uniform(-1.5, 1.5, size=(4000, 3))
    r = np.linalg.norm(P, axis=1)
    P, r = P[np.abs(r - 1) > 0.02], r[np.abs(r - 1) > 0.02]  # away from the facets
    w = I.winding_number(V, F, P)
    np.testing.assert_array_equal(w, (r < 1).astype(float))
    # points exactly on the x = 0 and y = 0 planes hit vertices and edges of the ray grid
    Q = np.array([[0.0, 0.0, 0.0], [0.0, 0.5, 0.0], [0.5, 0.0, 0.0], [0.0, 0.0, 0.5]])
    np.testing.assert_array_equal(I.winding_number(V, F, Q), 1.0)
    np.testing.assert_array_equal(I.winding_number(V, F[:, ::-1], Q), -1.0)  # inside out


def test_winding_number_cube_on_its_grid_lines():
    V, F = cube()
    # rays through the cube's vertices and edges, points on both sides of every face
    s = np.array([-1.5, -1.0, -0.5, 0.0, 0.5, 1.0, 1.5])
    x, y, z = np.meshgrid(s, s, [-1.5, -0.5, 0.0, 0.5, 1.5], indexing="ij")
    P = np.stack([x.ravel(), y.ravel(), z.ravel()], 1)
    strict = (np.abs(P) < 1).all(1)
    off = (np.abs(P) > 1).any(1)
    w = I.winding_number(V, F, P)
    assert (w[strict] == 1).all() and (w[off] == 0).all()


# --- farthest points and warps ----------------------------------------------------------------

def test_fps_spacing_and_groups():
    rng = np.random.default_rng(4)
    pts = rng.uniform(size=(3000, 3))
    idx = R.farthest_point_sampling(pts, 60)
    chosen = pts[idx]
    sep = np.linalg.norm(chosen[:, None] - chosen[None], axis=2)[np.triu_indices(60, 1)].min()
    cover = np.linalg.norm(pts[:, None] - chosen[None], axis=2).min(1).max()
    # greedy farthest points: every point is within the samples' own minimum separation
    assert cover <= sep + 1e-12
    a, b = np.arange(0, 1000), np.arange(500, 3000)
    c = R.fps_centres(pts, [(a, 20), (b, 30)])
    assert len(c) == len(np.unique(c)) == 50 and np.isin(c[:20], a).all() and c[0] == 0
    assert np.isin(c[20:], b).all() and c[20] == b[~np.isin(b, c[:20])][0]
    np.testing.assert_array_equal(c[:20], R.farthest_point_sampling(pts, 20, 0, a))
    centres, warp = R.fps_warp(pts, [(a, 20), (b, 30)])
    np.testing.assert_array_equal(centres, c)
    d = rng.normal(scale=0.01, size=(50, 3))
    np.testing.assert_allclose(warp(pts[c], d), pts[c] + d, atol=1e-10)


# --- decimation ---------------------------------------------------------------------------------

@pytest.mark.parametrize("target", [40, 162])
def test_decimation_keeps_the_count_and_topology(target):
    V, F = icosphere(3)  # 642 vertices, 1280 faces
    lev = D.decimate(V, F, target)
    assert len(lev.keep) == target and len(lev.faces) == 2 * target - 4  # closed, genus 0
    assert lev.faces.min() >= 0 and lev.faces.max() == target - 1
    Vc = V[lev.keep]
    assert G.enclosed_volume(Vc, lev.faces) > 0.8 * G.enclosed_volume(V, F)  # no flips
    assert (np.einsum("ij,ij->i", G.face_normals(Vc, lev.faces), Vc[lev.faces].mean(1)) > 0).all()
    assert lev.Q.shape == (target, 10) and lev.A.sum() == pytest.approx(G.vertex_areas(V, F).sum())
    assert D.boundary_loops(lev.faces) == []


def test_decimation_keeps_protected_vertices():
    V, F = icosphere(2)
    Q, A = D.quadrics(V, F)
    keep = {0, 5, 77, 100}
    lev = D.collapse(V, F, Q, A, np.zeros(len(V)), 50, protected=keep)
    assert lev.ok and keep <= set(lev.keep.tolist())


# --- non-rigid ICP ------------------------------------------------------------------------------

def bumpy_ellipsoid(subdivisions):
    """A closed, featured 24 x 16 x 10 cm blob (no symmetry for the registration to slide
    along); finer subdivisions contain the coarser vertices."""
    V, F = icosphere(subdivisions)
    r = 1 + 0.25 * np.sin(3 * V[:, 0]) * np.cos(2 * V[:, 1]) + 0.15 * V[:, 2] ** 3
    return V * r[:, None] * [0.12, 0.08, 0.05], F


def test_nricp_recovers_a_smooth_deformation():
    X0, F = bumpy_ellipsoid(3)  # 642 vertices
    k = np.random.default_rng(5).normal(size=(3, 3)) * 8.0

    def warp(x):  # 4 mm waves on a (4, -3, 2) mm shift
        return x + 0.004 * np.sin(x @ k + [0.3, 1.1, 2.0]) + [0.004, -0.003, 0.002]

    Y, FY = bumpy_ellipsoid(4)  # the target: a finer tessellation of the warped blob
    Y = warp(Y)
    target = CL.NearestFaces(Y, FY)
    X = N.fit_surface(X0, F, target, G.face_normals(Y, FY), Y, G.vertex_normals(Y, FY, "area"),
                      np.ones(len(X0)), 0.5, rounds=1)
    truth = warp(X0)
    assert target.closest(X0)[3].mean() > 0.003
    surface = target.closest(X)[3]
    assert surface.mean() < 3e-4 and surface.max() < 6e-4  # on the target surface ...
    before, err = np.linalg.norm(X0 - truth, axis=1), np.linalg.norm(X - truth, axis=1)
    assert err.mean() < 0.2 * before.mean() and err.max() < 0.4 * before.max()  # ... near truth
    assert not N.flipped(X, X0, F).any()


# --- solvers ------------------------------------------------------------------------------

def _rss_mb() -> float:
    with open("/proc/self/status") as f:
        return next(int(ln.split()[1]) / 1024 for ln in f if ln.startswith("VmRSS"))


@pytest.mark.skipif(not __import__("os").path.exists("/proc/self/status"), reason="Linux RSS")
def test_transient_factorisations_keep_memory_flat():
    """200 factorisations as the resolver makes them (one per iteration, per body) leave RSS
    flat (cholespy kept ~38 KB of each on this system: +7.6 MB), and solve as "auto" does."""
    import ctypes

    import scipy.sparse as sp

    from tailorme.mesh.solvers import TRANSIENT, SPDSolver

    n = 70
    L1 = sp.diags([-1.0, 2.0, -1.0], [-1, 0, 1], shape=(n, n))
    A = (sp.kronsum(L1, L1) + 0.1 * sp.eye(n * n)).tocsc()
    b = np.random.default_rng(0).normal(size=(n * n, 3))
    x = SPDSolver(A, backend=TRANSIENT).solve(b)
    np.testing.assert_allclose(A @ x, b, atol=1e-9)
    np.testing.assert_allclose(x, SPDSolver(A).solve(b), atol=1e-9)
    trim = ctypes.CDLL("libc.so.6").malloc_trim
    trim(0)
    before = _rss_mb()
    for _ in range(200):
        SPDSolver(A, backend=TRANSIENT).solve(b)
    trim(0)
    assert _rss_mb() - before < 2.0
