"""Measurements (tailorme.core.measure) on the real template: values, invariances, paths, errors."""

import numpy as np
import pytest

from tailorme.errors import InvalidInputError
from tailorme.core.layers import Layers
from tailorme.core.measure import (MEASUREMENTS, SKIN_MEASUREMENTS, WRAP_MEASUREMENTS, format_table,
                              measure, measure_batch, measure_skin, measure_wrap,
                              wrap_lengths_torch)


@pytest.fixture(scope="module")
def m0(template, mean):
    return measure(mean, template)


def rel(a: dict, b: dict, keys, s=1.0):
    return max(abs(a[k] / (s * b[k]) - 1) for k in keys)


def test_keys_and_order(m0, template, mean):
    assert MEASUREMENTS == WRAP_MEASUREMENTS + SKIN_MEASUREMENTS
    assert WRAP_MEASUREMENTS == ("torso_length", "arm_length", "leg_length")
    assert SKIN_MEASUREMENTS == ("chest", "waist", "abdomen", "hip")
    assert tuple(m0) == MEASUREMENTS
    assert tuple(measure_wrap(mean.wrap, template)) == WRAP_MEASUREMENTS
    assert tuple(measure_skin(mean.skin, template)) == SKIN_MEASUREMENTS
    assert all(isinstance(v, float) for v in m0.values())
    assert template.has_derived("measure_rings")  # template data built once, kept on the template


def test_template_landmarks_are_anatomical(template):
    """Bone landmarks carried to the mean skin come in anatomical order; joints are sane."""
    from tailorme.core.measure import _JOINTS, _rig

    rig = _rig(template)
    assert _rig(template) is rig                      # built once per template
    lv = rig.levels
    order = ["ischium", "pubis", "iliac_crest", "lowest_rib", "xiphoid", "armpit"]
    assert all(lv[a] < lv[b] for a, b in zip(order, order[1:])), lv
    assert 0.75 < lv["ischium"] and lv["armpit"] < 1.35
    j = {n: w @ template.mean_wrap[i] for n, (i, w) in zip(_JOINTS, rig.joints)}
    for i, w in rig.joints:
        assert abs(w.sum() - 1) < 1e-12 and len(i) >= 50
        assert np.linalg.norm(w) < 0.2                # noise is averaged, not amplified
    for side, sign in (("left", 1), ("right", -1)):   # +x is the subject's left
        assert sign * j[f"shoulder_{side}"][0] > 0.1
        ys = [j[f"{n}_{side}"][1] for n in ("shoulder", "elbow", "wrist")]
        assert ys[0] > ys[1] > ys[2]
        ys = [j[f"{n}_{side}"][1] for n in ("hip", "knee", "ankle")]
        assert ys[0] > ys[1] > ys[2] > 0.06
    assert j["neck"][1] > j["shoulder_left"][1]


def test_mean_is_plausible(m0):
    ranges = {"chest": (0.8, 1.3), "waist": (0.6, 1.2), "abdomen": (0.6, 1.3), "hip": (0.8, 1.3),
              "arm_length": (0.45, 0.65), "leg_length": (0.7, 1.0), "torso_length": (0.4, 0.7)}
    for k, (lo, hi) in ranges.items():
        assert lo < m0[k] < hi, (k, m0[k])
    assert m0["chest"] > m0["waist"] and m0["hip"] > m0["waist"]
    assert m0["abdomen"] > m0["waist"]


def test_arm_sanity_against_reference_vertices(template, m0):
    # the reference viewer's unused arm length (right arm, surface vertices) gives 0.530 m
    w = template.mean_wrap
    ref = np.linalg.norm(w[5884] - w[9978]) + np.linalg.norm(w[10626] - w[5884])
    assert abs(ref - 0.530) < 1e-3
    assert abs(m0["arm_length"] - ref) < 0.06


def test_girths_match_exact_hull_perimeter(template, mean):
    """The support-polygon perimeter equals scipy's convex hull of the same section."""
    from scipy.spatial import ConvexHull

    from tailorme.core.measure import _perimeter, _rig, _Sections

    sec = _Sections(mean.skin[None], _rig(template).edges)
    x, z, ok = sec.cut(np.array([[0.9, 1.0, 1.12, 1.23]]))
    ours = _perimeter(x, z, ok, 256, True)[0]
    for i in range(4):
        p = np.c_[x[0, i][ok[0, i]], z[0, i][ok[0, i]]]
        assert abs(ours[i] / ConvexHull(p).area - 1) < 2e-5


@pytest.mark.parametrize("s", [0.9, 1.12])
def test_horizontal_scaling_scales_girths(template, mean, m0, s):
    m = measure(mean.scaled([s, 1.0, s]), template)
    assert rel(m, m0, SKIN_MEASUREMENTS, s) < 0.005
    assert rel(m, m0, SKIN_MEASUREMENTS, s) < 1e-6  # levels stay put: exact up to rounding


@pytest.mark.parametrize("s", [0.85, 1.1])
def test_uniform_scaling_scales_everything(template, mean, m0, s):
    m = measure(mean.scaled(s, center=[0.1, -0.2, 0.3]), template)
    assert rel(m, m0, MEASUREMENTS, s) < 0.005
    assert rel(m, m0, MEASUREMENTS, s) < 1e-6  # bands are relative to the body


def test_translation_changes_nothing(template, mean, m0):
    m = measure(mean.map(lambda p: p + [0.3, -1.2, 2.5]), template)
    assert rel(m, m0, MEASUREMENTS) < 1e-9


def test_invariances_on_a_deformed_body(template, bodies):
    b = bodies[1]
    m = measure(b, template)
    assert rel(measure(b.scaled([1.07, 1.0, 1.07]), template), m, SKIN_MEASUREMENTS, 1.07) < 0.005
    assert rel(measure(b.scaled(0.93), template), m, MEASUREMENTS, 0.93) < 0.005
    assert rel(measure(b.map(lambda p: p + [-0.4, 0.7, 0.1]), template), m, MEASUREMENTS) < 1e-9


def test_wrap_noise_robustness(template, mean, m0):
    rng = np.random.default_rng(7)
    for _ in range(3):
        m = measure_wrap(mean.wrap + rng.normal(scale=0.001, size=mean.wrap.shape), template)
        for k in WRAP_MEASUREMENTS:
            assert abs(m[k] - m0[k]) < 0.003, k


def test_skin_noise_and_lean_robustness(template, mean, m0):
    """Levels come from averaged profiles and chords, so noise and posture lean do not jump."""
    rng = np.random.default_rng(3)
    for _ in range(2):
        m = measure_skin(mean.skin + rng.normal(scale=0.001, size=mean.skin.shape), template)
        for k in SKIN_MEASUREMENTS:
            assert abs(m[k] - m0[k]) < 0.01, k     # hulls grow ~2 mm under 1 mm noise
    a = np.deg2rad(5)                            # lean forward 5 degrees (about x)
    rot = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    m = measure(mean.map(lambda p: p @ rot.T), template)
    assert rel(m, m0, WRAP_MEASUREMENTS) < 1e-9   # lengths are rigid-motion invariant
    assert rel(m, m0, SKIN_MEASUREMENTS) < 0.03


def test_local_waist_change(template, mean, m0):
    """Widening the torso by 5 % over the waist band (smooth edges) raises only the waist."""
    skin = mean.skin.copy()
    c = skin[np.abs(skin[:, 1] - 1.12) < 0.01][:, [0, 2]].mean(0)
    # plateau over 1.055-1.185 m (iliac crest to xiphoid on the mean), 15 mm Gaussian edges
    w = 0.05 * np.exp(-(np.maximum(np.abs(skin[:, 1] - 1.12) - 0.065, 0) / 0.015) ** 2)
    skin[:, [0, 2]] = c + (skin[:, [0, 2]] - c) * (1 + w)[:, None]
    m = measure_skin(skin, template)
    assert 1.045 < m["waist"] / m0["waist"] < 1.0501
    assert abs(m["chest"] / m0["chest"] - 1) < 0.002
    assert abs(m["hip"] / m0["hip"] - 1) < 0.002
    # a narrow bump at the waist level: the waist (a minimum) still grows, less
    skin = mean.skin.copy()
    w = 0.05 * np.exp(-((skin[:, 1] - 1.12) / 0.03) ** 2)
    skin[:, [0, 2]] = c + (skin[:, [0, 2]] - c) * (1 + w)[:, None]
    assert 1.0 < measure_skin(skin, template)["waist"] / m0["waist"] < 1.05


def test_arms_and_hands_are_excluded(template, mean, m0):
    """Moving the hands and forearms (which hang at hip level) leaves every girth unchanged."""
    skin = mean.skin.copy()
    arm = np.abs(skin[:, 0]) > 0.3           # forearms and hands of the A-pose
    skin[arm, 0] *= 0.6                      # swing them in towards the hips
    skin[arm, 2] += 0.05
    m = measure_skin(skin, template)
    assert rel(m, m0, SKIN_MEASUREMENTS) < 1e-12


def test_small_smooth_change_small_effect(template, mean, m0):
    k = np.random.default_rng(11).normal(size=(3, 3)) * 2.0
    b = mean.map(lambda p: p + 0.0005 * np.sin(p @ k.T + 0.3))   # 0.5 mm smooth warp
    m = measure(b, template)
    for k in MEASUREMENTS:
        assert abs(m[k] - m0[k]) < 0.003, k


def test_batch_equals_single(template, mean, bodies):
    items = [mean] + list(bodies)
    batch = measure_batch(np.stack([b.wrap for b in items]), np.stack([b.skin for b in items]),
                          template)
    assert tuple(batch) == MEASUREMENTS
    for i, b in enumerate(items):
        single = measure(b, template)
        for k in MEASUREMENTS:
            assert batch[k].shape == (len(items),)
            assert abs(batch[k][i] - single[k]) <= 1e-12 * single[k], k
    only_skin = measure_batch(None, np.stack([b.skin for b in items]), template)
    assert tuple(only_skin) == SKIN_MEASUREMENTS
    assert np.array_equal(only_skin["hip"], batch["hip"])
    only_wrap = measure_batch(np.stack([b.wrap for b in items]), None, template)
    assert tuple(only_wrap) == WRAP_MEASUREMENTS


def test_batch_is_fast(template, mean):
    import time

    skins = np.repeat(mean.skin[None], 64, 0) * np.linspace(0.9, 1.1, 64)[:, None, None]
    wraps = np.repeat(mean.wrap[None], 64, 0) * np.linspace(0.9, 1.1, 64)[:, None, None]
    t = time.perf_counter()
    out = measure_batch(wraps, skins, template)
    per_body = (time.perf_counter() - t) / 64
    assert per_body < 0.02  # ~2 ms on one CPU core; generous for slow CI
    assert np.allclose(out["waist"] / out["waist"][0], np.linspace(0.9, 1.1, 64) / 0.9)


def test_torch_matches_numpy(template, mean, bodies):
    torch = pytest.importorskip("torch")
    wraps = np.stack([mean.wrap] + [b.wrap for b in bodies])
    ref = measure_batch(wraps, None, template)
    x = torch.tensor(wraps, dtype=torch.float64, requires_grad=True)
    out = wrap_lengths_torch(x, template)
    assert out.shape == (len(wraps), 3)
    for i, k in enumerate(WRAP_MEASUREMENTS):
        assert np.allclose(out[:, i].detach().numpy(), ref[k], rtol=1e-12, atol=0)
    out.sum().backward()
    assert torch.isfinite(x.grad).all() and x.grad.abs().sum() > 0
    out32 = wrap_lengths_torch(x.detach().float(), template)
    assert out32.dtype == torch.float32
    assert np.allclose(out32.numpy(), out.detach().numpy(), rtol=1e-5)


def test_bad_input_raises(template, mean):
    torch = pytest.importorskip("torch")
    bad = mean.skin.copy()
    bad[5, 1] = np.nan
    cases = [
        lambda: measure_skin(bad, template),
        lambda: measure_skin(mean.skin[:100], template),
        lambda: measure_skin(mean.wrap, template),
        lambda: measure_wrap(mean.skin, template),
        lambda: measure_wrap(np.full_like(mean.wrap, np.inf), template),
        lambda: measure_wrap(mean.wrap[:, :2], template),
        lambda: measure(mean.wrap, template),
        lambda: measure_batch(None, None, template),
        lambda: measure_batch(mean.wrap[None], np.stack([mean.skin] * 2), template),
        lambda: measure_batch(mean.wrap, None, template),
        lambda: measure_batch(None, bad[None], template),
        lambda: wrap_lengths_torch(torch.zeros(2, 100, 3), template),
        lambda: wrap_lengths_torch(torch.full((1, 13391, 3), float("nan")), template),
        lambda: Layers(mean.wrap, bad),
    ]
    for case in cases:
        with pytest.raises(InvalidInputError) as err:
            case()
        assert "\n" not in str(err.value)


def test_format_table(m0):
    one = format_table(m0)
    assert "before mm" in one and "after" not in one
    assert all(k in one for k in MEASUREMENTS)
    assert f"{1000 * m0['hip']:.1f}" in one
    after = dict(m0, waist=m0["waist"] + 0.0123)
    two = format_table(m0, after)
    lines = {ln.split()[0]: ln.split() for ln in two.splitlines()[2:]}
    assert lines["waist"][-1] == "+12.3" and lines["chest"][-1] == "+0.0"
    assert len(two.splitlines()) == 2 + len(MEASUREMENTS)
    partial = format_table({"waist": 0.8}, {"waist": 0.79, "hip": 1.0})
    assert "-10.0" in partial and "hip" in partial
