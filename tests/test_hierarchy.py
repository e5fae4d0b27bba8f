"""Mesh hierarchy: generic layered meshes (fast) and the real template (one cached build)."""

import numpy as np
import pytest
import scipy.sparse as sp
import torch
from scipy.spatial import cKDTree

from tailorme.learn import hierarchy as H
from tailorme.mesh import decimate as D
from tailorme.mesh.geometry import adjacency, vertex_normals
from tailorme.learn.network import pool_down, pool_up
from tailorme.core.template import N_SAMPLE, N_SKIN, N_WRAP
from meshes import icosphere


def tube(nr=16, nz=12):
    """An open cylinder (2 boundary loops), radius 0.3, length 1."""
    th = np.linspace(0, 2 * np.pi, nr, endpoint=False)
    z = np.linspace(0, 1, nz)
    V = np.stack([0.3 * np.cos(th)[None].repeat(nz, 0), 0.3 * np.sin(th)[None].repeat(nz, 0),
                  z[:, None].repeat(nr, 1)], -1).reshape(-1, 3)
    F = []
    for i in range(nz - 1):
        for j in range(nr):
            a, b = i * nr + j, i * nr + (j + 1) % nr
            F += [[a, b, b + nr], [a, b + nr, a + nr]]
    return V, np.array(F)


@pytest.fixture(scope="module")
def small():
    (V1, F1), (V2, F2) = tube(), icosphere(3)
    cfg = H.HierarchyConfig(coarsest=None, factor=2)
    return H.build_layered([(V1 + [2.0, 0, 0], F1), (V2, F2)], ("tube", "sphere"), cfg)


def euler(V, F):
    e = np.unique(np.sort(F[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1), axis=0)
    return len(V) - len(e) + len(F)


def test_level_sizes_and_faces(small):
    h = small
    assert h.n_levels == 4
    assert h.sizes.tolist() == H.level_sizes([192, 642], h.config).tolist()
    assert h.sizes[0].tolist() == [192, 642] and h.sizes[-1].tolist() == [12, 41]
    for l in range(5):
        assert h.vertices[l].shape == (h.n(l), 3)
        assert h.global_faces(l).max() < h.n(l)
        for k, (chi, loops) in enumerate([(0, 2), (2, 0)]):  # tube: annulus, sphere: closed
            V, F = h.vertices[l][h.layer_slice(l, k)], h.faces[l][k]
            assert F.min() >= 0 and F.max() < len(V)
            assert euler(V, F) == chi  # topology preserved at every level
            assert len(D.boundary_loops(F)) == loops


def test_down_up_operators(small):
    h = small
    for l in range(h.n_levels):
        D, U = h.down_matrix(l), h.up_matrix(l)
        assert D.shape == (h.n(l + 1), h.n(l)) and U.shape == (h.n(l), h.n(l + 1))
        np.testing.assert_allclose((D @ U).toarray(), np.eye(h.n(l + 1)), atol=1e-12)
        np.testing.assert_allclose(np.asarray(U.sum(axis=1)).ravel(), 1.0, atol=1e-12)
        assert h.up_weight[l].min() >= -1e-12
        # selection keeps the original positions, nested subsets
        np.testing.assert_array_equal(h.vertices[l][h.down[l]], h.vertices[l + 1])
        # block-diagonal: no operator mixes the layers
        for k in range(2):
            fine, coarse = h.layer_slice(l, k), h.layer_slice(l + 1, k)
            assert np.all((h.down[l][coarse] >= fine.start) & (h.down[l][coarse] < fine.stop))
            ui = h.up_index[l][fine]
            assert np.all((ui >= coarse.start) & (ui < coarse.stop))
        # U places each fine vertex on the coarse surface (its closest point)
        up = h.up_from(h.vertices[l + 1], l + 1, l)
        assert np.linalg.norm(up - h.vertices[l], axis=1).max() < 0.5


def test_spirals(small):
    h = small
    for l in range(5):
        s = h.spirals[l]
        assert s.shape == (h.n(l), 9) and s.dtype == np.int64
        np.testing.assert_array_equal(s[:, 0], np.arange(h.n(l)))
        A = adjacency(h.global_faces(l), h.n(l))
        two = ((A + A @ A + sp.identity(h.n(l))) > 0).tocsr()
        assert all(two[v, s[v]].toarray().all() for v in range(h.n(l)))
    # deterministic, and the documented order on level 0 of the sphere
    V, F = h.vertices[0][h.layer_slice(0, 1)], h.faces[0][1]
    s = H.spirals(V, F, 9)
    np.testing.assert_array_equal(s, H.spirals(V.copy(), F.copy(), 9))
    A = adjacency(F, len(V)).tolil()
    nrm = vertex_normals(V, F)
    for v in range(0, len(V), 37):
        ring = sorted(A.rows[v])
        k = len(ring)
        assert s[v, 1] == ring[0]  # starts at the smallest-index neighbour
        assert sorted(s[v, 1:1 + k]) == ring
        d = V[s[v, 1:1 + k]] - V[v]
        e1 = d[0] - d[0] @ nrm[v] * nrm[v]
        e2 = np.cross(nrm[v], e1)
        ang = np.mod(np.arctan2(d @ e2, d @ e1), 2 * np.pi)
        ang[0] = 0.0
        assert np.all(np.diff(ang) > 0)  # counter-clockwise around the normal
        # then the 2-ring in discovery order: each 1-ring vertex's unseen neighbours, ascending
        seen, expect = {v, *ring}, []
        for w in s[v, 1:1 + k]:
            for x in sorted(A.rows[w]):
                if x not in seen:
                    seen.add(x)
                    expect.append(x)
        assert s[v, 1 + k:].tolist() == expect[:9 - 1 - k]


def test_spiral_padding():
    V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], float)
    s = H.spirals(V, np.array([[0, 1, 2]]), 9)
    np.testing.assert_array_equal(s[0], [0, 1, 2, 1, 2, 1, 2, 1, 2])


def test_pooling_matches_sparse_and_adjoint(small):
    h = small
    x = torch.randn(2, h.n(0), 5, dtype=torch.float64)
    D = h.down_matrix(0)
    U = h.up_matrix(0)
    down = pool_down(x, torch.as_tensor(h.down[0]))
    np.testing.assert_allclose(down[0].numpy(), D @ x[0].numpy(), atol=1e-12)
    y = torch.randn(2, h.n(1), 5, dtype=torch.float64)
    up = pool_up(y, torch.as_tensor(h.up_index[0]), torch.as_tensor(h.up_weight[0]))
    assert up.shape == (2, h.n(0), 5)
    np.testing.assert_allclose(up[1].numpy(), U @ y[1].numpy(), atol=1e-12)
    # the gradient of the gather is the adjoint: D^T and U^T
    x.requires_grad_(True)
    g = torch.randn_like(down)
    (pool_down(x, torch.as_tensor(h.down[0])) * g).sum().backward()
    np.testing.assert_allclose(x.grad[0].numpy(), D.T @ g[0].numpy(), atol=1e-12)
    y.requires_grad_(True)
    g = torch.randn_like(up)
    (pool_up(y, torch.as_tensor(h.up_index[0]), torch.as_tensor(h.up_weight[0])) * g).sum().backward()
    np.testing.assert_allclose(y.grad[0].numpy(), U.T @ g[0].numpy(), atol=1e-12)


def test_save_load_roundtrip(small, tmp_path):
    path = tmp_path / "h.npz"
    H.save(small, path)
    h2 = H.load(path)
    assert h2.layer_names == small.layer_names and h2.config == small.config
    for a, b in [(small.sizes, h2.sizes), *zip(small.spirals, h2.spirals),
                 *zip(small.down, h2.down), *zip(small.up_weight, h2.up_weight),
                 *zip(small.faces[3], h2.faces[3])]:
        np.testing.assert_array_equal(a, b)
    errs = H.roundtrip_errors(h2)
    assert set(errs) == {"roundtrip", "one_level", "coverage"}
    assert set(errs["roundtrip"][4]) == {"tube", "sphere"}
    assert errs["roundtrip"][1]["tube"]["max_mm"] <= errs["roundtrip"][4]["tube"]["max_mm"] + 1e-9


# ---------------------------------------------------------------------------------------------
# the real template


@pytest.fixture(scope="module")
def real(template):
    return H.hierarchy(template)


def test_template_hierarchy_shapes(real, template):
    h = real
    assert h.layer_names == ("wrap", "skin")
    assert h.sizes[0].tolist() == [N_WRAP, N_SKIN] and h.n(0) == N_SAMPLE
    totals = [h.n(l) for l in range(5)]
    assert all(3.5 < a / b < 4.5 for a, b in zip(totals, totals[1:]))  # ~4 per level
    assert h.sizes[-1].tolist() == [84, 70]
    np.testing.assert_array_equal(h.vertices[0][:N_WRAP], template.mean_wrap)
    for l in range(5):
        assert h.spirals[l].shape == (h.n(l), 9)
        for k in range(2):
            # topology kept: the wrap stays a disc with 5 holes (chi = -3), the skin a sphere
            V, F = h.vertices[l][h.layer_slice(l, k)], h.faces[l][k]
            assert euler(V, F) == (-3, 2)[k]
    assert [len(x) for x in D.boundary_loops(h.faces[-1][0])] == [3] * 5


def test_template_cache(real, template):
    template.forget("hierarchy")
    again = H.hierarchy(template)  # from the on-disk cache
    assert again is not real and again.key == real.key
    np.testing.assert_array_equal(again.up_index[0], real.up_index[0])
    assert H.hierarchy(template) is again


def test_template_coarsest_keeps_the_limbs(real):
    h = real
    errs = H.roundtrip_errors(h)
    for layer in ("wrap", "skin"):  # the prototype reached 382 mm here
        assert errs["one_level"][4][layer]["max_mm"] < 60
        assert errs["roundtrip"][4][layer]["mean_mm"] < 25
        assert errs["roundtrip"][1][layer]["max_mm"] < 10
    # every wrap vertex has a coarse wrap vertex nearby, on the limbs and overall
    V0, V4 = h.vertices[0][:N_WRAP], h.vertices[4][h.layer_slice(4, "wrap")]
    d = cKDTree(V4).query(V0)[0]
    assert d.max() < 0.09
    x, y = V0[:, 0], V0[:, 1]
    for limb in (x > 0.25, x < -0.25, (y < 0.8) & (x > 0), (y < 0.8) & (x < 0)):
        assert d[limb].max() < 0.085
    x4, y4 = V4[:, 0], V4[:, 1]
    for limb in (x4 > 0.25, x4 < -0.25, (y4 < 0.8) & (x4 > 0), (y4 < 0.8) & (x4 < 0)):
        assert limb.sum() >= 6
