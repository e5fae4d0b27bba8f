import numpy as np
import pytest

from tailorme.core.layers import Layers
from tailorme.shape.post import BoneEmbedding, smooth_skin, symmetrize_face


def test_face_symmetry_halves_the_y_asymmetry(template, mean):
    i, j = template.mirror_pairs[template.mirror_pairs[:, 0] != template.mirror_pairs[:, 1]].T
    before = mean.skin[i, 1] - mean.skin[j, 1]
    out = symmetrize_face(mean.skin, template)
    after = out[i, 1] - out[j, 1]
    assert np.allclose(after, 0.5 * before)  # paper: 3/4, 1/4
    assert np.allclose(out[i, 1] + out[j, 1], mean.skin[i, 1] + mean.skin[j, 1])
    viewer = symmetrize_face(mean.skin, template, blend=0.625)
    assert np.allclose(viewer[i, 1] - viewer[j, 1], 0.25 * before)
    others = np.setdiff1d(np.arange(template.n_skin), template.head)
    assert np.array_equal(out[others], mean.skin[others])
    assert np.array_equal(out[:, [0, 2]], mean.skin[:, [0, 2]])


def test_smoothing_keeps_locked_and_reduces_noise(template, mean):
    rng = np.random.default_rng(0)
    noisy = mean.skin + rng.normal(scale=1e-3, size=mean.skin.shape)
    out = smooth_skin(noisy, template)
    assert np.array_equal(out[template.locked], noisy[template.locked])
    free = np.setdiff1d(np.arange(template.n_skin), template.locked)
    err_before = np.linalg.norm(noisy[free] - mean.skin[free], axis=1).mean()
    err_after = np.linalg.norm(out[free] - mean.skin[free], axis=1).mean()
    assert err_after < 0.8 * err_before


@pytest.fixture(scope="module")
def bones(template):
    return BoneEmbedding(template, "male", n_centres=1200)


def test_bones_follow_the_wrap(template, bones):
    # the male artist template's own wrap leaves the bones where they are
    full = template.template_wrap("male")
    own = Layers.from_full_wrap(template, full, full)
    assert np.abs(bones(own, shrink=False) - template.bones.vertices).max() < 1e-6
    # an affine change of the wrap moves the bones by the same affine map
    A = np.diag([1.05, 0.97, 1.02])
    t = np.array([0.01, -0.02, 0.03])
    moved = Layers.from_full_wrap(template, full @ A.T + t, full @ A.T + t)
    expect = template.bones.vertices @ A.T + t
    assert np.abs(bones(moved, shrink=False) - expect).max() < 1e-6


def test_bones_embedded_in_the_mean_stay_inside_its_skin(template, mean, bones):
    from tailorme.mesh.intersect import winding_number

    b = bones(mean)
    inside = np.abs(winding_number(mean.skin, template.skin_faces, b)) > 0.5
    # 99.4 % of the mean's own full wrap is inside its skin (the skin self-intersects at the
    # mouth and head); the bones do as well within half a percent
    assert inside.mean() > 0.99
    # the mean is 1.65 m tall, the artist template 1.80 m: the bones shrink with the wrap
    assert np.ptp(b[:, 1]) < np.ptp(template.bones.vertices[:, 1]) - 0.08


# --- intersection-free whatever the decode ----------------------------------------------------

@pytest.fixture(scope="module")
def no_resolve(template):
    """The chain with a resolver that only detects (max_outer=0): its fallbacks do the work."""
    from tailorme.shape.post import POST_COLLISION, PostConfig, PostProcessor

    return PostProcessor(template, "female",
                         PostConfig(collision=POST_COLLISION.replace(max_outer=0))).warm()


def _both_checks(template, res, bones_inside=0.97):
    """Both checks, and bones that still fit the body: finite, within the skin's bounding
    box (2 cm slack) and at least ``bones_inside`` of their vertices inside the skin (the
    mean's own: 99.4 %)."""
    from tailorme.core.collision import count_intersections, wrap_outside_skin
    from tailorme.mesh.intersect import winding_number

    assert res.intersections == 0 and res.wrap_outside == 0
    # the same two checks again, independently: cut wrap crossings, every full-wrap vertex
    skin = res.layers.skin
    assert count_intersections(skin, res.layers.wrap, template) == 0
    assert len(wrap_outside_skin(skin, res.full_wrap, template)) == 0
    np.testing.assert_array_equal(res.full_wrap[template.cut_to_full], res.layers.wrap)
    if res.bones is not None:
        b = res.bones
        assert np.isfinite(b).all()
        assert (b.min(0) > skin.min(0) - 0.02).all() and (b.max(0) < skin.max(0) + 0.02).all()
        inside = (winding_number(skin, template.skin_faces, b) > 0.5).mean()
        assert inside >= bones_inside, inside


@pytest.mark.parametrize("case", ["scaled 1.05", "scaled 1.2", "noise", "fold"])
def test_chain_ends_inside_whatever_the_decode(template, mean, no_resolve, case):
    from test_collision import folded_skin, scaled_wrap

    from tailorme.core.collision import count_intersections

    if case.startswith("scaled"):
        bad = Layers(scaled_wrap(mean, float(case.split()[1])), mean.skin)
    elif case == "noise":
        rng = np.random.default_rng(2)
        bad = Layers(mean.wrap + rng.normal(scale=0.004, size=mean.wrap.shape),
                     mean.skin + rng.normal(scale=0.001, size=mean.skin.shape))
    else:  # the strip reaches 5 cm beneath the wrap even after the smoothing step
        bad = Layers(mean.wrap, folded_skin(template, mean, 0.08)[0])
    assert count_intersections(bad.skin, bad.wrap, template) > 50
    res = no_resolve(bad)
    assert res.report.final_intersections > 0
    # a second round unless the first stalled (it would stall again)
    if res.report.stalled:
        assert res.fallback_report is None
    else:
        assert res.fallback_report.final_intersections > 0
    assert res.last_resort is not None and res.last_resort.converged
    assert res.seconds["last_resort"] > 0
    _both_checks(template, res)
    assert res.bones.shape == (36860, 3)
    if case == "fold":  # the fold is smoothed away: no wrap can lie beneath it
        assert res.untangled > 0


def test_chain_lifts_e_inside(template, mean, no_resolve):
    skin = mean.skin.copy()
    skin[template.head] += np.random.default_rng(3).normal(scale=0.002, size=(len(template.head), 3))
    res = no_resolve(Layers(mean.wrap, skin))
    assert res.lifted > 100 and res.last_resort is None
    _both_checks(template, res)


def test_chain_on_the_mean_needs_no_fallback(template, mean):
    from tailorme.shape.post import PostProcessor

    res = PostProcessor(template, "female").warm()(mean)
    assert res.last_resort is None and res.fallback_report is None
    assert res.lifted == res.on_skin == res.untangled == 0 and "last_resort" not in res.seconds
    _both_checks(template, res)
    np.testing.assert_array_equal(res.full_wrap, res.layers.full_wrap(template))  # no lift


@pytest.mark.slow
@pytest.mark.parametrize("sex", ["female", "male"])
def test_chain_on_strange_samples(template, sex):
    """Decodes far from the population (latent scale 1.5) with the wrap blown up by 20 %."""
    from tailorme.shape.model import TailorMe
    from tailorme.shape.post import PostConfig, PostProcessor

    model = TailorMe.load(sex, template)
    body = model.decode_layers(model.sample(1, seed=2, scale=1.5))[0]
    c = body.wrap.mean(0)
    res = PostProcessor(template, sex, PostConfig(bones=False))(
        Layers(c + 1.2 * (body.wrap - c), body.skin))
    _both_checks(template, res)


@pytest.mark.slow
@pytest.mark.parametrize("sex,sd,seed", [("female", 5.0, 0), ("male", 5.0, 0),
                                         ("female", 8.0, 1)])
def test_chain_on_codes_far_outside_the_model(template, sex, sd, seed):
    """Every latent at +-sd SD of the model's latent Gaussian (random signs): the decoded skin
    passes through itself thousands of times and the wrap crosses it everywhere; the chain
    as the CLI runs it still ends clean, with the bones inside the body."""
    from tailorme.core.collision import count_intersections
    from tailorme.shape.model import TailorMe
    from tailorme.shape.post import PostProcessor

    model = TailorMe.load(sex, template)
    m, cov = model.latent_gaussian()
    code = m + sd * np.sqrt(np.diag(cov)) * np.random.default_rng(seed).choice([-1, 1], len(m))
    body = model.decode_layers(code[None])[0]
    assert count_intersections(body.skin, body.wrap, template) > 1000
    res = PostProcessor(template, sex)(body)
    assert res.last_resort is not None and res.last_resort.converged
    _both_checks(template, res, bones_inside=0.8)


@pytest.mark.slow
@pytest.mark.parametrize("odd", ["wide and flat", "belly bulge"])
def test_fits_of_odd_targets_end_clean(template, mean, odd):
    """Pipeline.fit (as `tailorme fit` runs it) on targets no model body resembles."""
    from tailorme.shape.model import TailorMe
    from tailorme.shape.pipeline import Pipeline

    skin = mean.skin.copy()
    c = skin.mean(0)
    if odd == "wide and flat":
        skin = c + (skin - c) * [1.2, 1.0, 0.85]
    else:  # 6 cm forward at the navel, fading over 15 cm
        r = np.linalg.norm((skin - [0.0, 1.0, skin[:, 2].max()])[:, :2], axis=1)
        front = skin[:, 2] > c[2]
        skin[:, 2] += np.where(front, 0.06 * np.exp(-(r / 0.15) ** 2), 0.0)
    oc = Pipeline(TailorMe.load("male", template)).fit(skin)
    _both_checks(template, oc.post)
