"""SpiralNet++ autoencoder and the quadruplet cross-correlation loss (paper Eq. 3-5)."""

import json
import math

import numpy as np
import pytest
import torch

from tailorme.learn import hierarchy as H
from tailorme.learn.latent import (LatentLayout, build_code, cross_correlation, quadruplet_loss,
                             reconstruction_loss, redundancy_loss, split_code, split_quadruplets)
from tailorme.learn.network import (ModelConfig, SpiralConv, TailorMeNet, count_parameters,
                            param_count_formula, spiral_conv)
from tailorme.core.template import N_SAMPLE

# two hand-computed examples (rows = batch b, columns = latent i)
A2 = [[1.0, 0.0], [0.0, 1.0]]
B2 = [[1.0, 1.0], [0.0, 1.0]]
# columns a0 = (1,0), a1 = (0,1), b0 = (1,0), b1 = (1,1): dots [[1, 1], [0, 1]],
# norms 1, 1 | 1, sqrt2 -> C = [[1, 1/sqrt2], [0, 1/sqrt2]]
C2 = [[1.0, 1 / math.sqrt(2)], [0.0, 1 / math.sqrt(2)]]
# lam = 0.1: (1-1)^2 + (1-0.70710678)^2 = 0.08578644; off 0.5 * 0.1 = 0.05
L2 = 0.13578644
# divided by B = 2: C = [[0.5, 0.35355339], [0, 0.35355339]]
# diag 0.25 + (1-0.35355339)^2 = 0.25 + 0.41789322; off 0.125 * 0.1 = 0.0125
L2_B = 0.68039322

A3 = [[1.0, 2.0], [0.0, 1.0], [1.0, 0.0]]
B3 = [[1.0, 0.0], [1.0, 1.0], [0.0, 1.0]]
# a0 = (1,0,1), a1 = (2,1,0), b0 = (1,1,0), b1 = (0,1,1); dots a0b0 1, a0b1 1, a1b0 3, a1b1 1;
# norms sqrt2, sqrt5 | sqrt2, sqrt2 -> C = [[1/2, 1/2], [3/sqrt10, 1/sqrt10]]
C3 = [[0.5, 0.5], [3 / math.sqrt(10), 1 / math.sqrt(10)]]
# lam = 0.5: diag 0.25 + (1-0.31622777)^2 = 0.25 + 0.46754447; off (0.25 + 0.9) * 0.5 = 0.575
L3 = 1.29254447
# divided by B = 3: C = [[1/6, 1/6], [0.31622777, 0.10540926]]
# diag (5/6)^2 + (0.89459074)^2 = 0.69444444 + 0.80029259; off (1/36 + 0.1) * 0.5 = 0.06388889
L3_B = 1.55862592


def t(x):
    return torch.tensor(x, dtype=torch.float64)


@pytest.mark.parametrize("za, zb, c, lam, loss, loss_b", [
    (A2, B2, C2, 0.1, L2, L2_B), (A3, B3, C3, 0.5, L3, L3_B)])
def test_cross_correlation_by_hand(za, zb, c, lam, loss, loss_b):
    C = cross_correlation(t(za), t(zb))
    np.testing.assert_allclose(C.numpy(), c, atol=1e-12)
    np.testing.assert_allclose(float(redundancy_loss(C, lam)), loss, atol=1e-7)
    Cb = cross_correlation(t(za), t(zb), normalize_by_batch=True)
    np.testing.assert_allclose(Cb.numpy(), np.asarray(c) / len(za), atol=1e-12)
    np.testing.assert_allclose(float(redundancy_loss(Cb, lam)), loss_b, atol=1e-7)
    # the paper's literal Eq. 4 (no column normalisation)
    raw = cross_correlation(t(za), t(zb), normalize_columns=False)
    np.testing.assert_allclose(raw.numpy(), np.asarray(za).T @ np.asarray(zb), atol=1e-12)


@pytest.mark.parametrize("by_batch, per_matrix", [(False, L3), (True, L3_B)])
def test_quadruplet_loss_by_hand(by_batch, per_matrix):
    # Q = 3 quadruplets; rows 4q + (km, kn, lm, ln). Skeleton parts: km = lm = A3, kn = ln = B3;
    # soft parts: km = kn = A3, lm = ln = B3 -> all four matrices are C(A3, B3).
    A, B = t(A3), t(B3)
    z_skel = torch.stack([A, B, A, B], dim=1).reshape(12, 2)
    z_soft = torch.stack([A, A, B, B], dim=1).reshape(12, 2)
    assert torch.equal(split_quadruplets(z_skel)[1], B)
    target = torch.zeros(12, 5, 3, dtype=torch.float64)
    recon = target + 0.01
    std = torch.full((5, 3), 0.02, dtype=torch.float64)
    out = quadruplet_loss(recon, target, z_skel, z_soft, beta=0.25, lam=0.5,
                          normalize_by_batch=by_batch, x_std=std)
    np.testing.assert_allclose(float(out["recon"]), 0.5, atol=1e-12)  # normalised L1
    np.testing.assert_allclose(float(out["recon_m"]), 0.01, atol=1e-12)
    np.testing.assert_allclose(float(out["bt"]), 4 * per_matrix, atol=1e-6)
    np.testing.assert_allclose(float(out["total"]), 0.5 + 0.25 * 4 * per_matrix, atol=1e-6)
    k = 3.0 if by_batch else 1.0
    for name in ("skel_k", "skel_l", "soft_m", "soft_n"):
        np.testing.assert_allclose(float(out[f"bt_{name}"]), per_matrix, atol=1e-7)
        np.testing.assert_allclose(float(out[f"diag_{name}"]), (0.5 + 1 / math.sqrt(10)) / 2 / k,
                                   atol=1e-7)
        np.testing.assert_allclose(float(out[f"offdiag_rms_{name}"]),
                                   math.sqrt((0.25 + 0.9) / 2) / k, atol=1e-7)
    # metres when no std is given
    out_m = quadruplet_loss(recon, target, z_skel, z_soft, beta=0.25, lam=0.5)
    np.testing.assert_allclose(float(out_m["recon"]), 0.01, atol=1e-12)
    with pytest.raises(ValueError):
        quadruplet_loss(recon[:6], target[:6], z_skel[:6], z_soft[:6])


def test_identical_pairs_give_zero_diagonal_loss():
    z = torch.randn(16, 6, dtype=torch.float64)
    c = cross_correlation(z, z)
    np.testing.assert_allclose(torch.diagonal(c).numpy(), 1.0, atol=1e-12)
    assert float(reconstruction_loss(z, z)) == 0.0


def test_latent_layout():
    lay = LatentLayout()
    assert lay.size == 103
    s = lay.slices
    assert (s["z_skel"], s["m_skel"], s["z_soft"], s["m_soft"]) == (
        slice(0, 48), slice(48, 51), slice(51, 99), slice(99, 103))
    parts = [torch.randn(2, n) for n in (48, 3, 48, 4)]
    code = build_code(*parts)
    assert code.shape == (2, 103)
    for a, b in zip(split_code(code), parts):
        assert torch.equal(a, b)
    with pytest.raises(ValueError):
        build_code(parts[0], parts[2][:, :3], parts[2], parts[3][:, :2])
    # the meaning of the entries: slots, parts, matrix columns
    assert lay.measurements == ("torso_length", "arm_length", "leg_length", "chest", "waist",
                                "abdomen", "hip")
    assert [lay.slot(n) for n in lay.measurements] == [48, 49, 50, 99, 100, 101, 102]
    np.testing.assert_array_equal(lay.part("skeleton"), np.r_[0:51])
    np.testing.assert_array_equal(lay.part("soft"), np.r_[51:103])
    assert (lay.part_of(50), lay.part_of(51)) == ("skeleton", "soft")
    with pytest.raises(ValueError, match="neck"):
        lay.slot("neck")
    with pytest.raises(ValueError, match="out of range"):
        lay.part_of(103)
    values = {n: np.arange(2.0) + i for i, n in enumerate(lay.measurements)}
    m = lay.measurement_matrix(values)
    assert m.shape == (2, 7) and m[1, 4] == 5.0
    rows = [{n: float(values[n][b]) for n in lay.measurements} for b in range(2)]
    np.testing.assert_array_equal(lay.measurement_matrix(rows), m)
    np.testing.assert_array_equal(lay.measurement_matrix(values, ["hip", "chest"]), m[:, [6, 3]])


def test_config_json():
    cfg = ModelConfig()
    assert ModelConfig.from_json(cfg.to_json()) == cfg
    small = ModelConfig(channels=(8, 16), layout=LatentLayout(4, 5))
    assert ModelConfig.from_json(small.to_json()) == small and small.n_code == 16
    # the flat keys every checkpoint holds
    assert json.loads(cfg.to_json()) == {
        "channels": [32, 32, 32, 64], "spiral_length": 9, "n_skel": 48, "n_soft": 48,
        "n_skel_meas": 3, "n_soft_meas": 4, "measurements": list(cfg.measurements)}
    assert (cfg.n_latent, cfg.n_code) == (96, 103)
    hc = H.HierarchyConfig()
    assert H.HierarchyConfig.from_json(hc.to_json()) == hc


def test_spiral_conv_is_gather_concat_linear():
    torch.manual_seed(0)
    x = torch.randn(2, 5, 3)
    spiral = torch.tensor([[0, 1, 2], [1, 2, 3], [2, 3, 4], [3, 4, 0], [4, 0, 1]])
    conv = SpiralConv(3, 4, spiral)
    y = conv(x)
    for b in range(2):
        for v in range(5):
            cat = torch.cat([x[b, j] for j in spiral[v]])
            torch.testing.assert_close(y[b, v], conv.linear(cat))
    assert spiral_conv(x, spiral, conv.linear.weight, None).shape == (2, 5, 4)
    # fewer outputs than inputs: evaluated as project-then-gather, same map
    narrow = SpiralConv(3, 2, spiral)
    y = narrow(x)
    for v in range(5):
        cat = torch.cat([x[1, j] for j in spiral[v]])
        torch.testing.assert_close(y[1, v], narrow.linear(cat))
    # and its CSR backward gives the gradient of the plain form
    xg = x[:1].clone().requires_grad_(True)
    w = torch.randn(1, 5, 2)
    (narrow(xg) * w).sum().backward()
    plain = torch.stack([torch.cat([xg[0, j] for j in spiral[v]]) for v in range(5)])
    ref = torch.autograd.grad((narrow.linear(plain)[None] * w).sum(), xg)[0]
    torch.testing.assert_close(xg.grad, ref)


# ---------------------------------------------------------------------------------------------
# a small network on a generic two-layer hierarchy


def hull_sphere(n, seed, scale=(1.0, 1.0, 1.0)):
    """A closed triangle mesh: the convex hull of n random points on an ellipsoid, outward."""
    from scipy.spatial import ConvexHull

    p = np.random.default_rng(seed).normal(size=(n, 3))
    p = p / np.linalg.norm(p, axis=1, keepdims=True) * scale
    f = ConvexHull(p).simplices
    nrm = np.cross(p[f[:, 1]] - p[f[:, 0]], p[f[:, 2]] - p[f[:, 0]])
    flip = np.einsum("ij,ij->i", nrm, p[f].mean(1)) < 0
    f[flip] = f[flip][:, ::-1]
    return p, f


@pytest.fixture(scope="module")
def small_net():
    (V1, F1), (V2, F2) = hull_sphere(200, 1, (0.5, 1.0, 0.5)), hull_sphere(320, 2)
    h = H.build_layered([(V1, F1), (V2 + 2.0, F2)], ("a", "b"),
                        H.HierarchyConfig(coarsest=None, factor=2))
    cfg = ModelConfig(channels=(8, 8, 8, 16), layout=LatentLayout(n_skel=4, n_soft=4))
    torch.manual_seed(0)
    return TailorMeNet(h, cfg), h


def test_small_forward_backward(small_net):
    net, h = small_net
    assert count_parameters(net) == param_count_formula(h.n(4), net.config)
    x = torch.as_tensor(h.vertices[0], dtype=torch.float32).expand(8, -1, -1).clone()
    x += 0.01 * torch.randn_like(x)
    m = torch.rand(8, 7)
    net.fit_statistics(x.numpy(), m.numpy())
    recon, zs, zt = net(x, m)
    assert recon.shape == x.shape and zs.shape == (8, 4) and zt.shape == (8, 4)
    out = quadruplet_loss(recon, x, zs, zt, x_std=net.x_std)
    out["total"].backward()
    grads = [p.grad for p in net.parameters()]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)
    assert any(float(g.abs().sum()) > 0 for g in grads)
    # the code carries the z-scored measurements at their documented places
    code = net.code(x, m)
    _, m_skel, _, m_soft = net.layout.split(code)
    torch.testing.assert_close(torch.cat([m_skel, m_soft], 1), (m - net.m_mean) / net.m_std)
    torch.testing.assert_close(net.decode(code), recon)


@pytest.mark.parametrize("seed", range(4))
def test_decode_plan_rows_equal_the_full_decode_and_its_gradient(small_net, seed):
    """A decode restricted to some output rows (any order, repeats, both meshes) gives those
    rows of the full decode bit for bit, and the same gradient of a loss on them."""
    net, h = small_net
    g = torch.Generator().manual_seed(seed)
    n = h.n(0)
    rows = torch.randint(0, n, (int(torch.randint(1, n, (1,), generator=g)),), generator=g)
    code = torch.randn(3, net.config.n_code, generator=g)
    plan = net.decode_plan(rows.numpy())
    assert plan.n_rows == len(rows)
    w = torch.randn(3, len(rows), 3, generator=g)
    got, want = [], []
    for dec in (lambda c: net.decode(c, plan), lambda c: net.decode(c)[:, rows]):
        c = code.clone().requires_grad_(True)
        y = dec(c)
        (y * w).sum().backward()
        got.append(y.detach()), want.append(c.grad)
    assert torch.equal(got[0], got[1])
    torch.testing.assert_close(want[0], want[1], rtol=1e-5, atol=1e-6)
    full = net.decode_plan(np.arange(n))
    assert full.top is None and torch.equal(net.decode(code, full), net.decode(code))
    for bad in ([], [n], [-1], [[0, 1]]):
        with pytest.raises(ValueError, match="rows"):
            net.decode_plan(np.array(bad, dtype=np.int64))


def test_state_dict_holds_weights_and_statistics(small_net):
    net, h = small_net
    keys = set(net.state_dict())
    assert {"x_mean", "x_std", "m_mean", "m_std"} <= keys
    assert not any("spiral" in k or k.startswith(("down", "up")) for k in keys)
    with pytest.raises(ValueError):
        net.set_statistics(np.zeros((3, 3)), np.ones((3, 3)), np.zeros(7), np.ones(7))
    with pytest.raises(ValueError):
        net.encode(torch.zeros(1, 10, 3))


# ---------------------------------------------------------------------------------------------
# the real template


def test_template_network(template):
    h = H.hierarchy(template)
    net = TailorMeNet(h)
    n = count_parameters(net)
    assert 2_000_000 <= n <= 2_100_000, n  # paper: 2.1 M
    assert n == param_count_formula(h.n(4))
    x = torch.as_tensor(h.vertices[0], dtype=torch.float32).expand(2, -1, -1)
    with torch.no_grad():
        zs, zt = net.encode(x)
        assert zs.shape == (2, 48) and zt.shape == (2, 48)
        code = net.code(x, torch.ones(2, 7))
        assert code.shape == (2, 103)
        y = net.decode(code)
    assert y.shape == (2, N_SAMPLE, 3) and y.dtype == torch.float32
    assert torch.isfinite(y).all()


def test_gather_csr_backward_matches_index_select():
    """The CSR backward of the spiral / up-sampling gather equals index_select's scatter-add,
    including input rows no index refers to."""
    from tailorme.learn.network import gather, transpose_csr

    g = torch.Generator().manual_seed(0)
    index = torch.randint(0, 7, (40,), generator=g)  # rows 7..9 of x are never gathered
    x = torch.randn(3, 10, 5, generator=g, dtype=torch.float64, requires_grad=True)
    w = torch.randn(3, 40, 5, generator=g, dtype=torch.float64)
    (gather(x, index, transpose_csr(index, 7)) * w).sum().backward()
    fast = x.grad.clone()
    x.grad = None
    (x.index_select(1, index) * w).sum().backward()
    assert torch.allclose(fast, x.grad, atol=1e-12)
    assert torch.all(fast[:, 7:] == 0)


def test_row_mix_is_the_gather_and_weighted_sum_and_its_gradient():
    """The CSR form of the up-sampling and of the projected output layer (:class:`RowMix`, the
    fits' CPU path) gives the gather form's values and input gradient."""
    from tailorme.learn.network import pool_up, row_mix, spiral_conv, projected_index

    g = torch.Generator().manual_seed(3)
    index = torch.randint(0, 9, (30, 3), generator=g)  # rows 9..11 of x are never read
    weight = torch.rand(30, 3, generator=g)
    x = torch.randn(2, 12, 5, generator=g)
    outs, grads = [], []
    for mix in (None, row_mix(index, weight, 12)):
        xg = x.clone().requires_grad_(True)
        y = pool_up(xg, index, weight, mix=mix)
        (y * torch.arange(y.numel()).reshape(y.shape).sin()).sum().backward()
        outs.append(y.detach()), grads.append(xg.grad)
    assert outs[0].shape == (2, 30, 5) and torch.equal(outs[0], outs[1])
    torch.testing.assert_close(grads[0], grads[1])
    assert torch.all(grads[1][:, 9:] == 0)
    spiral = torch.randint(0, 12, (7, 4), generator=g)
    w, b = torch.randn(2, 4 * 5, generator=g), torch.randn(2, generator=g)
    mix = row_mix(projected_index(spiral).reshape(7, 4), None, 12 * 4)
    outs, grads = [], []
    for m in (None, mix):
        xg = x.clone().requires_grad_(True)
        y = spiral_conv(xg, spiral, w, b, mix=m)
        y.square().sum().backward()
        outs.append(y.detach()), grads.append(xg.grad)
    torch.testing.assert_close(outs[0], outs[1])
    torch.testing.assert_close(grads[0], grads[1])
    # not used where it does not pay: float64, or batches above CSR_MAX_BATCH
    from tailorme.learn.network import CSR_MAX_BATCH, _mixes
    assert _mixes(x, mix) and not _mixes(x.double(), mix) and not _mixes(x, None)
    assert not _mixes(torch.zeros(CSR_MAX_BATCH + 1, 12, 5), mix)


def test_encoder_at_the_kept_rows_is_conv_elu_down(small_net):
    """The encoder evaluates each conv only at the vertices its down-sampling keeps: the same
    codes and gradients as conv -> ELU -> select at every vertex."""
    import torch.nn.functional as F

    import copy

    net, h = small_net
    net = copy.deepcopy(net).double()  # float64: equal up to the order of the sums
    g = torch.Generator().manual_seed(5)
    x = torch.as_tensor(h.vertices[0]) + 0.05 * torch.randn(2, h.n(0), 3, generator=g,
                                                             dtype=torch.float64)
    outs, grads = [], []
    for full in (False, True):
        xg = x.clone().requires_grad_(True)
        if full:
            hh = net.normalize(xg)
            for conv, down in zip(net.enc, net.down):
                hh = down(F.elu(conv(hh)))
            z = net.enc_lin(hh.reshape(2, -1))
        else:
            z = torch.cat(net.encode(xg), 1)
        z.square().sum().backward()
        outs.append(z.detach()), grads.append(xg.grad)
    torch.testing.assert_close(outs[0], outs[1], rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(grads[0], grads[1], rtol=1e-10, atol=1e-10)
    assert float(grads[0].abs().sum()) > 0
    # level 0 is every output row; deeper levels are subsets of the one above
    rows = [net.level_rows(l) for l in range(len(net.down) + 1)]
    assert np.array_equal(rows[0], np.arange(h.n(0)))
    assert all(np.isin(b, a).all() and len(b) == h.n(l + 1)
               for l, (a, b) in enumerate(zip(rows, rows[1:])))
    with pytest.raises(ValueError, match="level"):
        net.level_rows(len(net.down) + 1)
