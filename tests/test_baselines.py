"""Linear baselines (tailorme.learn.baselines) on small shapes whose answer is known."""

import numpy as np
import pytest

from tailorme.errors import InvalidInputError
from tailorme.learn.baselines import (PCA, SurfacePCA, evaluate_surface_pca, mae_mm,
                                      max_vertex_error_mm)


def low_rank(n=30, seed=0):
    """Skins (n, 40, 3) of 3 modes, wraps (n, 25, 3) linear in the same coefficients, and 7
    measurements linear in them: every map of the baseline is exact."""
    rng = np.random.default_rng(seed)
    z = rng.normal(size=(n, 3))
    skins = 0.5 + (z @ rng.normal(size=(3, 120)) * 0.01).reshape(n, 40, 3)
    wraps = 0.3 + (z @ rng.normal(size=(3, 75)) * 0.01).reshape(n, 25, 3)
    meas = 0.8 + z @ rng.normal(size=(3, 7)) * 0.02
    return skins, wraps, meas


def test_pca_reconstructs_its_span_and_orders_by_variance():
    skins, _, _ = low_rank()
    p = PCA.fit(skins, 3)
    assert np.allclose(p.basis @ p.basis.T, np.eye(3), atol=1e-12)
    assert np.all(np.diff(p.sd) <= 0)
    assert np.allclose(p.decode(p.encode(skins), (40, 3)), skins, atol=1e-12)
    with pytest.raises(InvalidInputError, match="components"):
        PCA.fit(skins, 30)


def test_surface_pca_is_exact_on_linear_data_and_held_out_bodies():
    skins, wraps, meas = low_rank(40)
    model = SurfacePCA.fit(skins[:30], wraps[:30], meas[:30], k=3, ridge=0.0)
    res = evaluate_surface_pca(model, skins[30:], wraps[30:], meas[30:])
    assert res["skin_mae_mm"] < 1e-9 and res["fit_wrap_mae_mm"] < 1e-9
    assert res["skin_from_measurements_mae_mm"] < 1e-9 and res["k"] == 3
    # skin PCA (mean, 3 rows, 3 sds) + wrap PCA + measurements -> 3 + 3 (+ intercepts) -> 3
    assert res["n_parameters"] == (120 + 360 + 3) + (75 + 225 + 3) + 8 * 3 + 4 * 3


def test_metrics_against_a_direct_computation():
    a = np.zeros((2, 3, 3))
    b = a.copy()
    b[0, 1] = [0.003, 0.004, 0.0]   # 5 mm at one vertex of one sample
    assert mae_mm(a, b) == pytest.approx(1000 * 0.007 / 18)
    assert max_vertex_error_mm(a, b) == pytest.approx(2.5)  # averaged over the 2 samples


def product(n_subjects=6, seed=1):
    """A Cartesian product whose layers are linear in a skeleton and a tissue factor:
    wrap = f(skeleton), skin = g(skeleton) + h(tissue). The factor model is exact on it."""
    rng = np.random.default_rng(seed)
    a, b = rng.normal(size=(n_subjects, 2)), rng.normal(size=(n_subjects, 2))
    U, G, H = (rng.normal(size=(2, d)) * 0.01 for d in (30, 45, 45))
    pairs = [(i, j) for i in range(n_subjects) for j in range(n_subjects)]
    wraps = np.stack([0.2 + (a[i] @ U).reshape(10, 3) for i, _ in pairs])
    skins = np.stack([0.4 + (a[i] @ G + b[j] @ H).reshape(15, 3) for i, j in pairs])
    return pairs, wraps, skins


def test_factor_model_swaps_exactly_on_a_linear_product():
    from tailorme.learn.baselines import LinearFactorModel, evaluate_factor_model
    from tailorme.learn.data import quadruplet_pairs

    pairs, wraps, skins = product()
    model = LinearFactorModel.fit(wraps, skins, k_skel=2, k_soft=2)
    index = {p: r for r, p in enumerate(pairs)}
    skel, tissue = quadruplet_pairs(np.array([[0, 1, 2, 3], [4, 2, 5, 0]]))
    rows = [index[(int(s), int(t))] for s, t in zip(skel, tissue)]
    res = evaluate_factor_model(model, wraps[rows], skins[rows])
    for k in ("recon_wrap_mae_mm", "recon_skin_mae_mm", "swap_wrap_mae_mm",
              "swap_skin_mae_mm", "fit_wrap_mae_mm"):
        assert res[k] < 1e-8, (k, res[k])
    # a skin-only code mixes the factors when they are not separable: here they are
    zs, zt = model.from_skin(skins[:3])
    assert np.allclose(model.decode(zs, zt)[1], skins[:3], atol=1e-12)
    with pytest.raises(ValueError, match="whole quadruplets"):
        evaluate_factor_model(model, wraps[:3], skins[:3])


def test_slider_edit_of_the_linear_model_and_region_motion():
    skins, wraps, meas = low_rank(40)
    model = SurfacePCA.fit(skins, wraps, meas, k=3, ridge=0.0)
    m2 = meas[:1].copy()
    m2[0, 1] += 0.01
    direct = model.skin_from_measurements(m2) - model.skin_from_measurements(meas[:1])
    assert np.allclose(model.skin_change(1, 0.01), direct[0], atol=1e-12)
    from tailorme.learn.baselines import region_motion_mm

    change = np.zeros((40, 3))
    change[:10, 0] = 0.002  # 2 mm on the first ten vertices
    assert region_motion_mm(change, {"a": np.arange(10), "b": np.arange(10, 40),
                                     "all": np.arange(40)}) == pytest.approx(
        {"a": 2.0, "b": 0.0, "all": 0.5})
    res = evaluate_surface_pca(model, skins, wraps, meas, edit=(1, 0.01, {"a": np.arange(5)}))
    assert set(res["edit_motion_mm"]) == {"a"}
