"""Layer intersection detection and resolution (paper section 5.2, tailorme.core.collision)."""

import time

import numpy as np
import pytest
from scipy.spatial import cKDTree

from tailorme.core import collision as C
from tailorme.errors import InvalidInputError
from tailorme.mesh.geometry import vertex_normals
from tailorme.core.layers import Layers
from tailorme.mesh import intersect as I


# --- the real template --------------------------------------------------------------------

def test_mean_template_is_clean(template):
    S, W = template.mean_skin, template.mean_wrap
    C.find_intersections(S, W, template)  # numba: the first call may compile
    t0 = time.perf_counter()
    pairs = C.find_intersections(S, W, template)
    seconds = time.perf_counter() - t0
    assert pairs.shape == (0, 2)
    assert C.count_intersections(S, W, template) == 0
    assert len(C.wrap_outside_skin(S, W, template)) == 0
    clearance = C.wrap_clearance(S, W, template)
    assert clearance.max() < -0.0015  # every wrap vertex >= 1.6 mm beneath the skin
    assert seconds < 1.0
    # the full wrap meets the skin only inside E (106 pairs, all in the head, where the
    # shrink is small); pairs at coincident vertices (zero shrink) are not reported
    full = Layers(W, S).full_wrap(template, shrink=True)
    fp = C.find_intersections(S, full, template)
    assert len(fp) > 0 and template.excluded_mask[template.skin_faces[fp[:, 1]]].all()


def inflated_wrap(template, amp=0.025):
    """The mean wrap pushed out along its normals by up to ``amp`` around the waist."""
    W = template.mean_wrap
    n = vertex_normals(W, template.wrap_faces)
    w = (np.clip(1 - np.abs(W[:, 1] - 1.075) / 0.075, 0, 1)
         * np.clip((0.2 - np.abs(W[:, 0])) / 0.05, 0, 1))
    return W + amp * (np.sin(w * np.pi / 2) ** 2)[:, None] * n


@pytest.fixture(scope="module")
def colliding(template):
    W = inflated_wrap(template)
    pairs = C.find_intersections(template.mean_skin, W, template)
    outside = C.wrap_outside_skin(template.mean_skin, W, template)
    collided = np.zeros(len(W), bool)
    collided[template.wrap_faces[pairs[:, 1]].ravel()] = True
    collided[outside] = True
    return W, pairs, outside, collided


@pytest.fixture(scope="module")
def resolver(template):
    return C.CollisionResolver(template)


def test_detection_on_colliding_pair(template, colliding):
    W, pairs, outside, collided = colliding
    assert len(pairs) > 100 and len(outside) > 50  # both checks see the problem
    moved = np.linalg.norm(W - template.mean_wrap, axis=1) > 0
    assert moved[outside].all()  # ... and only where the wrap was pushed
    assert moved[template.wrap_faces[pairs[:, 1]]].any(axis=1).all()
    # every outside vertex belongs to a crossing face or is surrounded by outside vertices
    assert collided.sum() >= len(outside)


def _far(points, collided_points, r=0.15):
    return cKDTree(collided_points).query(points)[0] > r


@pytest.fixture(scope="module")
def wrap_resolved(template, resolver, colliding):
    skin = template.mean_skin.copy()
    W = colliding[0].copy()
    new, report = resolver.resolve_wrap(skin, W)
    return skin, W, new, report


def test_resolve_wrap(template, colliding, wrap_resolved):
    W0, _, _, collided = colliding
    skin, W, new, report = wrap_resolved
    assert skin.tobytes() == template.mean_skin.tobytes()  # the skin is never touched
    assert W.tobytes() == W0.tobytes()  # nor the input wrap
    assert report.converged and report.final_intersections == 0 and report.final_outside == 0
    assert report.initial_intersections > 100
    assert C.count_intersections(skin, new, template) == 0
    assert len(C.wrap_outside_skin(skin, new, template)) == 0
    disp = np.linalg.norm(new - W, axis=1)
    assert disp[_far(W, W[collided])].max() < 0.0005
    assert 5.0 < report.max_displacement_mm < 20.0
    clearance = C.wrap_clearance(skin, new, template)
    assert clearance[collided].max() < -0.0018  # ~2.5 mm target, 0.5 mm settle tolerance
    assert clearance.max() < -0.0015  # nothing else was pushed towards the skin


def test_resolve_skin(template, resolver, colliding):
    W0, _, _, collided = colliding
    skin, W = template.mean_skin.copy(), W0.copy()
    new, report = resolver.resolve_skin(skin, W)
    assert W.tobytes() == W0.tobytes() and skin.tobytes() == template.mean_skin.tobytes()
    assert report.converged and report.initial_intersections > 100
    assert C.count_intersections(new, W, template) == 0
    assert len(C.wrap_outside_skin(new, W, template)) == 0
    np.testing.assert_array_equal(new[template.excluded], skin[template.excluded])  # E fixed
    disp = new - skin
    outward = np.einsum("ij,ij->i", disp, vertex_normals(skin, template.skin_faces))
    moved = np.linalg.norm(disp, axis=1) > 0.002
    assert moved.sum() > 50 and outward[moved].min() > 0  # the skin moved outwards
    wrap_on_skin = template.cut_to_full[collided]
    far = _far(skin, skin[wrap_on_skin])
    assert np.linalg.norm(disp, axis=1)[far].max() < 0.0005
    assert C.wrap_clearance(new, W, template)[collided].max() < -0.0012


def test_viewer_mode(template, colliding):
    W = colliding[0]
    new, report = C.CollisionResolver(template, mode="viewer").resolve_wrap(
        template.mean_skin, W)
    assert report.converged and report.iterations <= 10
    assert C.count_intersections(template.mean_skin, new, template) == 0
    assert len(C.wrap_outside_skin(template.mean_skin, new, template)) == 0


def test_settle_reaches_the_margin(template, colliding, wrap_resolved):
    """The settle branch: iterating on while C is short of the margin (measured against the
    planes the last solve targeted) takes the collided vertices ~2.5 mm deep; stopping at "no
    crossing" leaves them shallower after fewer iterations."""
    W, _, _, collided = colliding
    new, report = C.CollisionResolver(template, settle=False).resolve_wrap(template.mean_skin, W)
    settled = wrap_resolved[3]
    assert report.converged and report.final_intersections == 0
    assert report.iterations < settled.iterations
    shallow = C.wrap_clearance(template.mean_skin, new, template)[collided].max()
    deep = C.wrap_clearance(template.mean_skin, wrap_resolved[2], template)[collided].max()
    assert deep < -0.0018 < shallow  # settle: within 0.5 mm of the 2.5 mm margin
    # a tighter settle tolerance goes deeper still
    tight, rep = C.CollisionResolver(template, settle=0.0002).resolve_wrap(template.mean_skin, W)
    assert C.wrap_clearance(template.mean_skin, tight, template)[collided].max() < -0.0022
    assert rep.iterations >= settled.iterations


def test_config(template):
    cfg = C.CollisionConfig(mode="viewer", margin=0.002)
    res = C.CollisionResolver(template, cfg, max_outer=7)
    assert res.config == cfg.replace(max_outer=7) and res.margin == 0.002 and res.max_outer == 7
    assert cfg.settle_depth is None and C.CollisionConfig().settle_depth == 0.0005
    assert C.CollisionConfig(settle=False).settle_depth is None
    with pytest.raises(AttributeError):
        cfg.margin = 0.0  # frozen
    for bad in (dict(mode="shapeop"), dict(inner=0), dict(margin=-1.0), dict(patience=0)):
        with pytest.raises(ValueError):
            C.CollisionConfig(**bad)
    import tailorme
    assert tailorme.CollisionConfig is C.CollisionConfig


def test_stall_rule():
    """A resolve stops once its crossings rose from their low and stayed up (the wrap cannot
    clear a skin that passes through itself), not while a few sit still as their weights
    grow, nor once none are left (the settle phase)."""
    # the heavy woman with hanging arms: a low of 455 at iteration 7, then up
    heavy = [3917, 2166, 889, 560, 498, 474, 475, 455, 496, 594, 654, 736, 796, 825, 862]
    first = next(k for k in range(1, len(heavy) + 1) if C.has_stalled(heavy[:k], 6))
    assert first - 1 == 13  # iteration 13, six after the low
    assert not C.has_stalled(heavy, None)
    # the asymmetric body: 9-11 crossings for 14 iterations, then 0
    asym = [1616, 735, 280, 155, 61, 9, 9, 9, 9, 9, 11, 11, 9, 9, 9, 9, 9, 9, 9, 9, 0]
    assert not any(C.has_stalled(asym[:k], 6) for k in range(1, len(asym) + 1))
    assert not C.has_stalled([50, 10, 0, 0, 0, 0, 0, 0, 0, 0], 3)
    assert C.has_stalled([50, 10, 20, 20, 20], 3) and not C.has_stalled([50, 10, 11, 12, 12], 3)


def test_patience_leaves_a_clearing_resolve_alone(template, mean):
    out = [C.CollisionResolver(template, C.CollisionConfig(settle=False), patience=p)
           .resolve_wrap(mean.skin, scaled_wrap(mean, 1.2)) for p in (6, None)]
    assert out[0][1].converged and not out[0][1].stalled
    assert out[0][1].iterations == out[1][1].iterations
    np.testing.assert_array_equal(out[0][0], out[1][0])


def test_literal_normalisation_drifts(template):
    """Eq. 9-10 as printed (means over V minus C and C) shift the whole wrap: documented."""
    W = inflated_wrap(template, 0.015)
    res = C.CollisionResolver(template, normalize=True, active_rings=None, settle=False)
    new, report = res.resolve_wrap(template.mean_skin, W)
    assert report.final_intersections == 0
    far = _far(W, W[C.wrap_outside_skin(template.mean_skin, W, template)], 0.4)
    assert np.linalg.norm(new - W, axis=1)[far].min() > 0.001


def test_report_and_validation(template, resolver, wrap_resolved):
    report = wrap_resolved[3]
    assert isinstance(report, C.CollisionReport) and report.seconds > 0
    with pytest.raises(AttributeError):
        report.iterations = 0  # frozen
    new, clean = resolver.resolve_wrap(template.mean_skin, template.mean_wrap)
    assert clean.iterations == 0 and clean.vertices_moved == 0
    np.testing.assert_array_equal(new, template.mean_wrap)
    with pytest.raises(InvalidInputError):
        C.find_intersections(template.mean_skin, template.mean_wrap[:100], template)
    with pytest.raises(InvalidInputError):
        resolver.resolve_wrap(template.mean_skin[:, :2], template.mean_wrap)
    with pytest.raises(ValueError):
        C.CollisionResolver(template, mode="shapeop")


# --- the last resort ------------------------------------------------------------------------

def scaled_wrap(mean, s=1.2):
    """The mean wrap blown up about its centroid: through the skin nearly everywhere."""
    c = mean.wrap.mean(0)
    return c + s * (mean.wrap - c)


def folded_skin(template, mean, depth=0.03):
    """A thin fold: a 2.4 cm wide strip of belly skin pushed ``depth`` beneath the wrap."""
    S = mean.skin.copy()
    n = vertex_normals(S, template.skin_faces)
    strip = np.flatnonzero((np.abs(S[:, 0] - 0.02) < 0.012) & (S[:, 1] > 0.95) & (S[:, 1] < 1.15)
                           & (S[:, 2] > 0.0) & (template.full_to_cut >= 0))
    gap = np.linalg.norm(S[strip] - mean.wrap[template.full_to_cut[strip]], axis=1)
    S[strip] -= (gap + depth)[:, None] * n[strip]
    return S, strip


@pytest.mark.parametrize("case", ["scaled", "noise"])
def test_enforce_inside_on_bad_decodes(template, mean, case):
    skin = mean.skin
    wrap = scaled_wrap(mean) if case == "scaled" else \
        mean.wrap + np.random.default_rng(0).normal(scale=0.004, size=mean.wrap.shape)
    assert C.count_intersections(skin, wrap, template) > 500
    assert len(C.wrap_outside_skin(skin, wrap, template)) > 100
    new, rep = C.enforce_inside(skin, wrap, template)
    assert rep.converged and rep.final_intersections == 0 and rep.final_outside == 0
    assert rep.initial_intersections > 500 and rep.projected > 100
    assert C.count_intersections(skin, new, template) == 0  # both checks, again
    assert len(C.wrap_outside_skin(skin, new, template)) == 0
    assert C.wrap_clearance(skin, new, template).max() < 0  # ... and a third: all inside
    if case == "noise":  # local: only the offending vertices move
        assert (np.linalg.norm(new - wrap, axis=1) > 0).sum() < 0.05 * len(wrap)
    with pytest.raises(InvalidInputError):
        C.enforce_inside(skin, mean.full_wrap(template), template)


def test_enforce_inside_shrink_stage(template, mean):
    """Stages 1 and 3 alone (no inner offset): the shrink towards a deep point converges."""
    new, rep = C.enforce_inside(mean.skin, scaled_wrap(mean), template, rounds=(3, 0, 24))
    assert rep.converged and rep.replaced == 0 and rep.shrunk > 0
    assert C.count_intersections(mean.skin, new, template) == 0
    assert len(C.wrap_outside_skin(mean.skin, new, template)) == 0


def test_untangle_skin_smooths_a_pleat(template, mean):
    S, strip = folded_skin(template, mean, 0.05)
    F = template.skin_faces

    def pleats(x):
        p = I.mesh_intersections(x, F, x, F)
        p = p[~(F[p[:, 0]][:, :, None] == F[p[:, 1]][:, None, :]).any((1, 2))]
        return int(np.isin(F[p], strip).any(axis=(1, 2)).sum())

    assert pleats(S) > 0  # the pushed strip folds over its neighbours
    out, n = C.untangle_skin(S, template, S[strip])
    assert n > 0 and pleats(out) == 0
    np.testing.assert_array_equal(out[template.excluded], S[template.excluded])
    far = cKDTree(mean.skin[strip]).query(mean.skin)[0] > 0.1  # (where the strip was)
    np.testing.assert_array_equal(out[far], S[far])  # nothing changes far from the pleat


def test_lift_excluded_inside(template, mean):
    skin = mean.skin.copy()
    skin[template.head] += np.random.default_rng(1).normal(scale=0.002, size=(len(template.head), 3))
    full = Layers(mean.wrap, skin).full_wrap(template)
    before = C.wrap_outside_skin(skin, full, template)
    assert len(before) > 100 and template.excluded_mask[before].all()
    lifted, n, on_skin, outside = C.lift_excluded_inside(skin, full, template)
    assert len(C.wrap_outside_skin(skin, lifted, template)) == 0 and len(outside) == 0
    assert n >= len(before) and 0 < on_skin <= n
    cut = template.cut_to_full
    np.testing.assert_array_equal(lifted[cut], full[cut])  # only E moves ...
    shrink_before = np.linalg.norm(full - skin, axis=1)
    assert (np.linalg.norm(lifted - skin, axis=1) <= shrink_before + 1e-12).all()  # ... inwards


def test_outside_check_covers_e(template, mean):
    full = mean.full_wrap(template)
    # the mean's mouth has zero shrink: those E vertices coincide with the skin, not outside
    assert (np.all(full == mean.skin, axis=1) & template.excluded_mask).sum() > 100
    assert len(C.wrap_outside_skin(mean.skin, full, template)) == 0
    nose = template.head[np.argmax(mean.skin[template.head, 2])]
    full[nose] += [0.0, 0.0, 0.003]  # 3 mm in front of the nose tip
    np.testing.assert_array_equal(C.wrap_outside_skin(mean.skin, full, template), [nose])
