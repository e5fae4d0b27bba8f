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
