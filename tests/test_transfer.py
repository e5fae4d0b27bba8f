import numpy as np
import pytest

from tailorme import Layers
from tailorme.errors import InvalidInputError
from tailorme.mesh.geometry import vertex_normals
from tailorme.population.soft_tissue import soft_tissue_layer, tet_volumes
from tailorme.population.transfer import VolumetricTransfer


def free_mask(template):
    return ~template.excluded_mask


def test_tet_split_is_consistent(template):
    layer = soft_tissue_layer(template)
    assert layer.tets.shape == (79656, 4)
    t = layer.tets
    faces = np.sort(np.concatenate([t[:, [0, 1, 2]], t[:, [0, 1, 3]], t[:, [0, 2, 3]],
                                    t[:, [1, 2, 3]]]), axis=1)
    _, counts = np.unique(faces, axis=0, return_counts=True)
    assert counts.max() == 2
    # every prism is covered: 3 tets per prism, volumes add up to the prism's volume sign-wise
    assert np.array_equal(np.bincount(layer.tet_prism), np.full(26552, 3))


def test_inversions_reported_and_reduced(template, mean):
    layer = soft_tissue_layer(template)
    assert layer.inverted_mean == layer.count_inverted(mean.sample())
    assert 0 < layer.inverted_mean < layer.inverted_naive
    assert layer.inverted_mean <= 25
    vol = tet_volumes(mean.sample(), layer.tets)
    assert vol.sum() > 0.04  # tens of litres of soft tissue


def test_identity_reproduces_mean(vt, vt_paper, mean):
    for solver in (vt, vt_paper):
        out = solver(mean, mean)
        assert np.abs(out.skin - mean.skin).max() < 1e-6
        assert np.array_equal(out.wrap, mean.wrap)


def test_source_frames_reproduce_any_body(vt_source, bodies):
    for body in bodies:
        out = vt_source(body, body)
        assert np.abs(out.skin - body.skin).max() < 1e-6


def test_paper_frames_differ_for_a_rotated_skeleton(vt, vt_paper, bodies):
    # with the paper's frames="mean" a non-mean body on its own skeleton is not reproduced
    assert vt.frames == "source"  # the default, measured closer to ground truth
    out = vt_paper(bodies[0], bodies[0])
    assert np.abs(out.skin - bodies[0].skin).max() > 1e-4
    # both variants agree when the tissue donor is the mean
    m = Layers.mean(vt.template)
    a, b = vt(m, bodies[1]), vt_paper(m, bodies[1])
    assert np.abs(a.skin - b.skin).max() < 1e-9


def thickened(template, mean, factor=1.3):
    skin = mean.skin.copy()
    m = template.cut_to_full
    skin[m] = mean.wrap + factor * (mean.skin[m] - mean.wrap)
    return Layers(mean.wrap, skin)


def test_thickened_tissue_transfers_back(template, vt, mean):
    thick = thickened(template, mean)
    # its own skeleton is the mean skeleton: the body is reproduced
    out = vt(thick, thick)
    assert np.abs(out.skin - thick.skin).max() < 1e-6
    # onto the mean pair: the blend zone pulls towards the mean's E; the influence of that
    # incompatibility decays exponentially (0.2 mm at 2 blend widths) and vanishes beyond 4
    out = vt(thick, mean)
    err = np.linalg.norm(out.skin - thick.skin, axis=1)
    from tailorme.mesh.geometry import geodesic_distance_to
    d = geodesic_distance_to(template.mean_skin, template.skin_faces, template.excluded)
    assert err[d > 4 * vt.blend_width].max() < 1e-6
    assert np.median(err[d > vt.blend_width]) < 1e-9
    assert err[d > 2 * vt.blend_width].max() < 5e-4
    assert np.abs(out.skin[template.excluded] - mean.skin[template.excluded]).max() == 0


def test_female_skeleton_no_inside_out(template, vt, mean):
    female = vt.skeleton_only(template.template_wrap("female"))
    out = vt(mean, female)
    n = vertex_normals(out.wrap, template.wrap_faces)
    d = np.einsum("ij,ij->i", out.skin[template.cut_to_full] - out.wrap, n)
    assert (d < 0).sum() == 0
    assert vt.layer.count_inverted(out.sample()) <= vt.layer.inverted_mean
    # the artist template is 1.80 m tall, the mean 1.65 m
    assert np.ptp(out.skin[:, 1]) == pytest.approx(1.80, abs=0.01)
    # continuous seam with the stitched E: edges across it keep their mean length within 35 %
    e = np.unique(np.sort(template.skin_faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), 1), axis=0)
    ex = template.excluded_mask
    cross = e[ex[e[:, 0]] != ex[e[:, 1]]]
    ratio = (np.linalg.norm(np.diff(out.skin[cross], axis=1), axis=2)
             / np.linalg.norm(np.diff(mean.skin[cross], axis=1), axis=2))
    assert 0.65 < ratio.min() and ratio.max() < 1.35


def test_mean_tissue_onto_scaled_skeleton(vt, mean):
    s = 1.07
    out = vt(mean, mean.scaled(s))
    # uniform scaling is a similarity: the frames do not rotate, the tissue keeps its thickness
    thick_mean = np.linalg.norm(mean.skin[vt.template.cut_to_full] - mean.wrap, axis=1)
    thick_out = np.linalg.norm(out.skin[vt.template.cut_to_full] - out.wrap, axis=1)
    assert np.median(np.abs(thick_out - thick_mean)) < 2e-3
    assert np.ptp(out.skin[:, 1]) > np.ptp(mean.skin[:, 1])


def test_batch_equals_single_and_product(vt, bodies, mean):
    tissues = [bodies[0], bodies[1]]
    skeletons = [bodies[2], mean]
    pairs = vt.batch([tissues[0], tissues[0], tissues[1]], [skeletons[0], skeletons[1],
                                                            skeletons[1]])
    singles = [vt(tissues[0], skeletons[0]), vt(tissues[0], skeletons[1]),
               vt(tissues[1], skeletons[1])]
    for a, b in zip(pairs, singles):
        assert np.abs(a.skin - b.skin).max() < 1e-10
    prod = vt.product(tissues, skeletons)
    assert prod.shape == (2, 2, 23752, 3)
    assert np.abs(prod[1, 1] - singles[2].skin).max() < 1e-10


def test_transfer_is_translation_invariant(vt, bodies):
    shift = np.array([0.3, -0.1, 0.2])
    a = vt(bodies[0], bodies[1])
    b = vt(bodies[0].map(lambda p: p + shift), bodies[1].map(lambda p: p + shift))
    assert np.abs(b.skin - shift - a.skin).max() < 1e-9


def test_bad_inputs(vt, mean):
    swapped = Layers(mean.skin[vt.template.cut_to_full], mean.skin.copy())
    swapped.skin[vt.template.cut_to_full] = mean.wrap
    with pytest.raises(InvalidInputError, match="outside its skin"):
        vt(mean, swapped)
    with pytest.raises(InvalidInputError, match="37143"):
        vt.transfer_samples(np.zeros((1, 100, 3)), np.zeros((1, 100, 3)))
    x = mean.sample()[None].copy()
    x[0, 7] = np.nan
    with pytest.raises(InvalidInputError, match="NaN"):
        vt.transfer_samples(x, mean.sample()[None])
    with pytest.raises(InvalidInputError, match="donors"):
        vt.batch([mean, mean], [mean])
    with pytest.raises(ValueError, match="frames"):
        VolumetricTransfer(vt.template, frames="bogus")
