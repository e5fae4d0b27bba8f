"""Fitting, editing, sampling and the post-processing chain with the shipped model."""

import numpy as np
import pytest
import torch

from tailorme.shape.edit import EditConfig, EditRequest, Editor, leg_skin_vertices
from tailorme.errors import InvalidInputError
from tailorme.shape.fit import FitConfig, Fitter, LatentAdam
from tailorme.core.layers import Layers
from tailorme.core.template import N_WRAP


@pytest.fixture(scope="module")
def model(template):
    from tailorme.shape.model import TailorMe

    torch.manual_seed(0)
    return TailorMe.load("female", template)


@pytest.fixture(scope="module")
def person(model):
    """A body the model can represent exactly: a decoded draw from its latent Gaussian."""
    code = model.sample(1, seed=3)[0]
    return code, model.decode_layers(code[None])[0]


@pytest.fixture(scope="module")
def fits(model, person):
    skin = person[1].skin
    return {m: Fitter(model, FitConfig(method=m))(skin) for m in ("paper", "fast")}


def test_shipped_model_loads_with_its_latent_distribution(model):
    assert model.sex == "female" and model.n_code == 103
    mean, cov = model.latent_gaussian()
    assert mean.shape == (103,) and cov.shape == (103, 103)
    assert np.all(np.linalg.eigvalsh(cov) > -1e-6)
    # injected slots: skeleton measurements after z_skel, girths after z_soft
    assert [model.slot(k) for k in model.measurements] == [48, 49, 50, 99, 100, 101, 102]
    v = np.array([0.5, 0.8])
    assert np.allclose(model.value("waist", model.zscore("waist", v)), v)
    with pytest.raises(InvalidInputError, match="unknown measurement 'neck'"):
        model.slot("neck")
    a, b = model.sample(4, seed=1), model.sample(4, seed=1)
    assert np.array_equal(a, b) and not np.allclose(a[0], a[1])


def test_fits_recover_a_body_the_model_can_represent(model, person, fits):
    code, body = person
    for method, res in fits.items():
        wrap_mae = 1000 * np.abs(res.layers[0].wrap - body.wrap).mean()
        assert res.skin_mae_mm[0] < 3.0, (method, res.skin_mae_mm)
        assert wrap_mae < 6.0, (method, wrap_mae)
        assert res.code.shape == (1, 103) and np.isfinite(res.code).all()
    # the viewer's rule stops early, within its 100 steps
    assert 1 <= fits["paper"].steps[0] <= 100
    assert fits["fast"].steps[0] == FitConfig().refine_steps == 8


def test_fast_fit_extends_only_for_skins_far_from_the_model(model, template, person, fits):
    """A skin the model cannot represent (head enlarged by 40 %, belly pushed 15 cm out: the
    fast method's data term leaves E out, so the belly makes it far) takes the extension
    and ends closer outside E than without it; the representable one in the same batch keeps
    its refinement steps and its code."""
    skin = person[1].skin
    far = skin.copy()
    head = np.flatnonzero(template.excluded_mask & (skin[:, 1] > skin[:, 1].max() - 0.25))
    c = far[head].mean(0)
    far[head] = c + 1.4 * (far[head] - c)
    belly = np.exp(-((skin[:, 1] - 1.0) ** 2 + (skin[:, 0]) ** 2) / 0.03) * (skin[:, 2] > 0)
    far[:, 2] += 0.15 * belly
    fitter, n = Fitter(model, FitConfig()), FitConfig().refine_steps
    both = fitter(np.stack([skin, far]))
    plain = Fitter(model, FitConfig(extend_steps=0))(far)
    # the extension added later (the pipeline's unpose) is the same fit, bit for bit
    first = fitter(np.stack([skin, far]), extend=False)
    assert np.array_equal(first.steps, [n, n])
    later = fitter.extend(first, np.stack([skin, far]))
    assert np.array_equal(later.code, both.code) and np.array_equal(later.steps, both.steps)
    assert np.allclose(later.data_mm, both.data_mm) and later.data_mm[1] < first.data_mm[1]
    near = fitter(skin, extend=False)
    assert fitter.extend(near, skin) is near  # nothing far: nothing to do
    assert both.steps[0] == n and both.steps[1] > n
    assert np.allclose(both.code[0], fits["fast"].code[0], atol=5e-4)
    out = ~template.excluded_mask
    err = [1000 * np.abs(r.layers[b].skin - r.target[b])[out].mean()
           for r, b in ((plain, 0), (both, 1))]
    assert err[0] > FitConfig().extend_above_mm
    assert err[1] < err[0] - 0.2, err  # measured 6.38 -> 6.06 mm


def test_fast_fit_leaves_e_out_and_the_paper_counts_every_vertex(model, template, person):
    """The data term: Eq. 10 for the paper's procedure (weight 1, every skin row), E weighted
    by FAST_E_WEIGHT (0: the skin rows outside E only) for the fast method; a head the model
    lacks pulls the paper-weighted fit off the body outside E more than the fast one's (same
    steps)."""
    from tailorme.shape.fit import FAST_E_WEIGHT

    assert FitConfig(method="paper").data_e_weight == 1.0
    assert FitConfig().data_e_weight == FAST_E_WEIGHT == 0.0
    assert FitConfig(e_weight=0.3).data_e_weight == 0.3
    for bad in (-0.1, 1.5):
        with pytest.raises(InvalidInputError, match="e_weight"):
            FitConfig(e_weight=bad)
    out = template.full_to_cut >= 0
    r = torch.as_tensor(np.random.default_rng(0).normal(size=(2, len(out), 3)))
    a = r.abs().mean(2).numpy()
    for w in (1.0, 0.3, 0.0):
        fit = Fitter(model, FitConfig(e_weight=w))
        rows = fit._rows
        assert np.array_equal(rows, np.flatnonzero(out) if w == 0.0 else np.arange(len(out)))
        assert fit._fit_plan.n_rows == len(rows)
        got = fit._data_term(r[:, rows]).numpy()
        want = (a[:, out].sum(1) + w * a[:, ~out].sum(1)) / (out.sum() + w * (~out).sum())
        assert np.allclose(got, want, rtol=1e-12)
    skin = person[1].skin.copy()
    head = np.flatnonzero(~out & (skin[:, 1] > skin[:, 1].max() - 0.25))
    c = skin[head].mean(0)
    skin[head] = c + 1.5 * (skin[head] - c)  # a head 50 % larger: E only
    err = {}
    for w in (1.0, FAST_E_WEIGHT):
        res = Fitter(model, FitConfig(e_weight=w, extend_steps=0))(skin)
        err[w] = 1000 * np.abs(res.layers[0].skin - res.target[0])[out].mean()
    assert err[FAST_E_WEIGHT] < 0.98 * err[1.0], err


def test_batched_fit_equals_single_fits(model, person, fits):
    skin = person[1].skin
    other = model.decode_layers(model.sample(1, seed=11))[0].skin
    both = Fitter(model, FitConfig(method="paper", max_steps=15))(np.stack([skin, other]))
    one = Fitter(model, FitConfig(method="paper", max_steps=15))(other)
    # float32 batch reductions can flip which residual is the median (translate): ~1e-4
    assert np.allclose(both.code[1], one.code[0], atol=5e-4)
    assert both.steps[1] == one.steps[0]


def test_latent_adam_steps_as_torch_adam():
    """Our Adam (no torch._dynamo import) must follow torch.optim.Adam bit for bit."""
    g = torch.Generator().manual_seed(0)
    a = torch.randn(7, 103, generator=g)
    z1 = torch.randn(3, 7, generator=g, requires_grad=True)
    z2 = z1.detach().clone().requires_grad_(True)
    ref = torch.optim.Adam([z1], lr=0.075, betas=(0.5, 0.5), weight_decay=7.5e-5)
    ours = LatentAdam(z2, 0.075, (0.5, 0.5), 7.5e-5)
    for _ in range(25):
        for z, opt in ((z1, ref), (z2, ours)):
            z.grad = None
            (z @ a).sin().abs().sum().backward()
            opt.step()
    assert torch.equal(z1, z2)
    assert not torch.equal(z1, torch.zeros_like(z1))


def test_fit_rejects_bad_skins(model):
    f = Fitter(model)
    with pytest.raises(InvalidInputError, match="23751 vertices"):
        f(np.zeros((23751, 3)))
    bad = model.template.mean_skin.copy()
    bad[5] = np.nan
    with pytest.raises(InvalidInputError, match="NaN"):
        f(bad)
    with pytest.raises(InvalidInputError, match="unknown fit method"):
        FitConfig(method="lbfgs")


def test_measurement_edits_are_met_and_others_held(model, person, fits):
    ed = Editor(model)
    code = fits["paper"].code[0]
    scan = person[1].skin
    for req in ({"arm_length": -0.038, "waist": -0.05}, {"leg_length": 0.03}, {"hip": 0.04}):
        res = ed(code, EditRequest(changes=req), scan=scan)
        for k, v in req.items():
            assert abs(res.after[k] - res.before[k] - v) < 0.002, (req, res.errors_mm)
        # lengths not asked for are held; so are the girths unless a girth is edited (the
        # abdomen's level can jump between two bumps of the profile: 5 mm for girths)
        girth_asked = any(model.measurements.index(k) >= 3 for k in req)
        for i, k in enumerate(model.measurements):
            if k not in req and (i < 3 or not girth_asked):
                bound = 0.002 if i < 3 else 0.005
                assert abs(res.after[k] - res.before[k]) < bound, (req, k)
    # an absolute target
    res = ed(code, EditRequest(targets={"waist": 0.70}), scan=scan)
    assert abs(res.after["waist"] - 0.70) < 0.002


def test_edit_rejects_bad_requests(model, fits):
    ed = Editor(model)
    code = fits["paper"].code[0]
    with pytest.raises(InvalidInputError, match="unknown measurement 'neck'"):
        ed(code, EditRequest(changes={"neck": 0.01}))
    # ranges of the model's population: the message names the range
    lo, hi = model.card.target_range("waist")
    assert 0.0 < lo < 0.75 < hi < 1.5
    with pytest.raises(InvalidInputError, match=rf"waist target 800 m is outside {lo:.3f}"):
        ed(code, EditRequest(targets={"waist": 800.0}))
    with pytest.raises(InvalidInputError, match=r"waist change -50 m .*\+-4 SD"):
        ed(code, EditRequest(changes={"waist": -50.0}))
    with pytest.raises(InvalidInputError, match="not both"):
        ed(code, EditRequest(changes={"waist": 0.01}, targets={"waist": 0.8}))
    with pytest.raises(InvalidInputError, match=r"latent 3 = 1e\+30 is outside"):
        ed(code, EditRequest(latents={3: 1e30}))
    with pytest.raises(InvalidInputError, match="out of range 0..102"):
        ed(code, EditRequest(latents={999: 1.0}))
    with pytest.raises(InvalidInputError, match="finite|outside"):
        ed(code, EditRequest(changes={"hip": float("nan")}))


def test_edit_config_bounds_the_solve(model, person, fits):
    """Every option of the editor is an EditConfig field; the solve stops at its bound."""
    with pytest.raises(InvalidInputError, match="edit direction"):
        EditConfig(direction="sideways")
    with pytest.raises(InvalidInputError, match="hold policy"):
        EditConfig(hold="some")
    ed = Editor(model, EditConfig(max_iter=1, local=False))
    res = ed(fits["paper"].code[0], EditRequest(changes={"hip": 0.06}), scan=person[1].skin)
    assert res.iterations == 1 and res.stopped == "iterations"
    assert abs(res.errors_mm["hip"]) > 0.5  # one iteration does not meet a 6 cm change


def test_arm_edit_is_local(model, person, fits, template):
    """Shortening the arms by 38 mm leaves the legs (paper Fig. 9: PCA moves them)."""
    ed = Editor(model)
    scan = person[1].skin
    res = ed(fits["paper"].code[0], EditRequest(changes={"arm_length": -0.038}), scan=scan)
    d = np.linalg.norm(res.layers.skin - scan, axis=1) * 1000
    assert d[leg_skin_vertices(template)].mean() < 2.0
    # without the region weights the decoder's global response is left in
    res_g = ed(fits["paper"].code[0], EditRequest(changes={"arm_length": -0.038}), scan=scan,
               local=False)
    assert abs(res_g.errors_mm["arm_length"]) < 2.0
    # the scan's head is stitched back: unchanged up to a translation
    head = template.head
    moved = res.layers.skin[head] - scan[head]
    assert np.abs(moved - moved.mean(0)).max() < 0.002


def test_delta_manipulation_without_change_returns_the_scan(model, fits, person):
    ed = Editor(model)
    scan = person[1].skin + 0.003  # a scan the model does not reproduce exactly
    res = ed(fits["paper"].code[0], EditRequest(latents={}), scan=scan, hold_others=False)
    assert np.abs(res.layers.skin - scan).max() < 1e-9


def test_post_chain_leaves_no_intersection_by_two_checks(model, template):
    from tailorme.core.collision import count_intersections, wrap_clearance
    from tailorme.shape.post import PostConfig, PostProcessor

    body = model.decode_layers(model.sample(1, seed=5, scale=1.5))[0]
    # push the wrap out through the skin on the belly: a collision to resolve
    wrap = body.wrap.copy()
    belly = np.flatnonzero((np.abs(wrap[:, 1] - 1.0) < 0.05) & (wrap[:, 2] > 0.05))
    wrap[belly, 2] += 0.02
    bad = Layers(wrap, body.skin)
    assert count_intersections(bad.skin, bad.wrap, template) > 0
    pp = PostProcessor(template, "female", PostConfig(bones=True))
    res = pp(bad)
    assert res.intersections == 0 and res.wrap_outside == 0
    assert wrap_clearance(res.layers.skin, res.layers.wrap, template).max() < 0
    assert res.bones.shape == (36860, 3) and np.isfinite(res.bones).all()
    assert res.report.initial_intersections > 0
    # symmetric mode (soft tissue edited over a fixed skeleton): the wrap stays, the skin
    # moves out where a thinner chest dips 3 mm beneath the ribcage's wrap
    clean = pp(model.decode_layers(model.sample(1, seed=5))[0]).layers
    full = clean.full_wrap(template)
    skin = clean.skin.copy()
    front = np.flatnonzero((np.abs(skin[:, 1] - 1.22) < 0.07) & (skin[:, 2] > 0.0)
                           & (np.abs(skin[:, 0]) < 0.12))
    out = skin[front] - full[front]
    skin[front] = full[front] - 0.003 * out / np.linalg.norm(out, axis=1, keepdims=True)
    thin = Layers(clean.wrap, skin)
    assert count_intersections(thin.skin, thin.wrap, template) > 0
    moved, rep = pp.resolver.resolve_skin(thin.skin, thin.wrap)
    assert rep.converged and count_intersections(moved, thin.wrap, template) == 0
    assert np.array_equal(moved[template.excluded], skin[template.excluded])
    # the chain in skin mode ends intersection-free (the skin-side resolve can fail on the
    # smoothed skin; the chain then resolves the wrap instead, see PostResult.fallback_report)
    res2 = pp(thin, resolve="skin")
    assert res2.report.initial_intersections > 0
    assert res2.intersections == 0 and res2.wrap_outside == 0


def test_samples_are_plausible_people(model, template):
    from tailorme.core.measure import measure

    codes = model.sample(3, seed=0)
    for ly in model.decode_layers(codes):
        m = measure(ly, template)
        assert 0.55 < m["waist"] < 1.3 and 0.4 < m["arm_length"] < 0.65
        h = ly.skin[:, 1].max() - ly.skin[:, 1].min()
        assert 1.4 < h < 1.95
    assert np.all(model.decode(codes).shape == torch.Size([3, 37143, 3]))
    assert N_WRAP == 13391


def test_body_regions_partition_the_skin_outside_e(template):
    from tailorme.shape.edit import body_regions

    reg = body_regions(template)
    allv = np.concatenate(list(reg.values()))
    assert len(allv) == len(np.unique(allv)) == int((~template.excluded_mask).sum())
    x, y = np.abs(template.mean_skin[:, 0]), template.mean_skin[:, 1]
    assert x[reg["arms"]].mean() > x[reg["torso"]].mean() + 0.1
    assert y[reg["legs"]].max() < y[reg["torso"]].mean() < y[reg["arms"]].max()
    assert min(len(v) for v in reg.values()) > 1000


def test_pipeline_fit_reports_region_errors_and_quality(model, person):
    from tailorme.shape.pipeline import MAX_FIT_ERROR_MM, Pipeline
    from tailorme.shape.post import PostConfig

    pipe = Pipeline(model, FitConfig(method="fast"), PostConfig(bones=False),
                    EditConfig(max_iter=3))
    assert pipe.edit_config.max_iter == 3 and pipe.post_config.bones is False
    steps = []
    oc = pipe.fit(person[1].skin, progress=steps.append)
    assert steps == ["fit", "post"]
    err = oc.fit_errors_mm
    assert set(err) == {"all", "outside_e", "torso", "arms", "legs"}
    assert 0 < err["outside_e"] < 4.0 and all(v < 6.0 for v in err.values()), err
    q = oc.summary()["quality"]
    assert q["passed"] and q["thresholds"]["fit_error_outside_e_mm"] == MAX_FIT_ERROR_MM
    assert q["figures"]["fit_error_outside_e_mm"] == pytest.approx(err["outside_e"])
    # samples stream: the first block is model.sample's own draw
    first = next(pipe.samples(300, seed=1))
    assert np.allclose(first.code, model.sample(256, seed=1)[0])
    assert first.quality["passed"] and first.fit_errors_mm is None


def test_soft_tissue_edit_resolves_the_fit_first(model, template):
    """A soft-tissue edit moves the skin over a wrap already resolved under the scan: the
    skin-side resolve meets only the edit's crossings, fewer than the fit's own."""
    from tailorme.core.collision import count_intersections
    from tailorme.shape.pipeline import Pipeline
    from tailorme.shape.post import PostConfig

    scan = Layers.mean(template).skin  # the CAESAR mean: its fit's wrap crosses the scan
    pipe = Pipeline(model, post_config=PostConfig(bones=False))
    fit = pipe.fitter(scan)
    raw = count_intersections(fit.target[0], fit.layers[0].wrap, template)
    oc = pipe.edit(scan, EditRequest({"waist": -0.05}))
    assert raw > 20 and oc.post.report.initial_intersections < raw / 4, raw
    assert oc.post.intersections == 0 and oc.post.wrap_outside == 0
    assert abs(oc.edit_errors_mm["waist"]) < 2.0


@pytest.mark.slow
def test_unposing_removes_an_arm_pose_difference(model, monkeypatch):
    """Arms 20 degrees wider than the population's: fitted as they stand the arms are cm off;
    fitted in the standing pose and put back (``unpose``) the error outside E halves."""
    from tailorme.population.anny import AnnyPopulation, PopulationConfig, sample_parameters
    from tailorme.population.pose import pose_names
    from tailorme.shape import pipeline
    from tailorme.shape.pipeline import Pipeline

    t = model.template
    p = sample_parameters(PopulationConfig(sex=model.sex, n=1, seed=11))
    sk = {**p["skeletal"], **{k: np.full(1, 20.0 if k.startswith("pose_arm_abduction") else 0.0)
                              for k in pose_names()}}
    skin = AnnyPopulation(t, model.sex).layers(sk, p["soft"])[0].skin
    keep = Pipeline(model).fit(skin)
    standing = Pipeline(model, unpose=True).fit(skin)
    assert keep.fit_errors_mm["arms"] > 20.0
    assert standing.fit_errors_mm["outside_e"] < 0.6 * keep.fit_errors_mm["outside_e"]
    assert standing.fit_errors_mm["arms"] < 10.0
    assert standing.post.intersections == 0 and standing.post.wrap_outside == 0
    assert max(standing.pose["pose_difference_deg"].values()) > 10.0
    assert standing.pose["chosen"] == "standing" and standing.seconds["pose"] > 0
    # a scan that fits within unpose_above_mm as it stands skips the pose step
    near = Pipeline(model, unpose=True, unpose_above_mm=1e3).fit(skin)
    assert near.pose["chosen"] == "keep" and "pose" not in near.seconds
    assert near.fit_errors_mm == keep.fit_errors_mm
    # the fit as it stands extended before the pick, as it was before KEEP_EXTENSION_BELOW:
    # the same pick, its error that of the plain pipeline's fit
    monkeypatch.setattr(pipeline, "KEEP_EXTENSION_BELOW", 0.0)
    first = Pipeline(model, unpose=True).fit(skin)
    err = first.pose["fit_error_outside_e_mm"]
    assert first.pose["keep_extended"] and first.pose["chosen"] == standing.pose["chosen"]
    assert err["keep"] == keep.fit_errors_mm["outside_e"]
    assert err["keep"] <= standing.pose["fit_error_outside_e_mm"]["keep"]
    assert err["standing"] == standing.pose["fit_error_outside_e_mm"]["standing"]


def test_either_sex_fits_each_scan_with_its_own_model(model, template):
    """``--sex auto`` (EitherSex): a female and a male body, each decoded by its own model,
    get their own model. As they stand each fits its model within 5 mm, so the other
    model's fit stops at its first, unextended fit; with --pose keep both fit to the end."""
    from tailorme.shape.model import TailorMe
    from tailorme.shape.pipeline import EitherSex, Pipeline

    male = TailorMe.load("male", template)
    either = EitherSex({"female": Pipeline(model, unpose=True),
                        "male": Pipeline(male, unpose=True)})
    for sex, m in (("female", model), ("male", male)):
        skin = m.decode_layers(m.sample(1, seed=5))[0].skin
        chosen, fitted, report = either.pick(skin)
        errors = report["fit_error_outside_e_mm"]
        assert chosen == sex == report["chosen"] and "within 5 mm" in report["rule"], report
        other = "male" if sex == "female" else "female"
        assert errors[sex] == round(fitted.error_mm, 3) < 5.0 < errors[other], report
        assert fitted.pose["chosen"] == "keep"
        chosen, fitted, report = either.pick(skin, unpose=False)
        assert chosen == sex and report["rule"].startswith("both models"), report
        assert fitted.pose is None and report["fit_error_outside_e_mm"][other] > \
            report["fit_error_outside_e_mm"][sex]
    oc = either.fit(skin, unpose=False)
    assert oc.sex["chosen"] == "male" and oc.summary()["sex"] == oc.sex
    assert oc.post.intersections == 0 and oc.fit_errors_mm["outside_e"] < 5.0
    with pytest.raises(ValueError):
        EitherSex({"female": either.pipelines["female"]})


def test_either_sex_races_the_pose_fits(model, template, monkeypatch):
    """A posed woman (arms raised 45 degrees) that neither model fits as she stands: both
    posable bodies' pose fits race, the male one ends far the farther, so only the female
    pose step goes on; the pick and its fit are those of fitting both to the end, bit for
    bit, in less time."""
    import tailorme.shape.pipeline as P
    from tailorme.core.align import align_skin
    from tailorme.register.synthetic import synthetic_scan
    from tailorme.register.unpose import race_unpose, unpose_skin
    from tailorme.shape.model import TailorMe

    s = synthetic_scan(template, "female", 0, yaw_deg=0.0, arm_abduction_deg=45.0)
    skin, _ = align_skin(s.truth_posed, template)
    either = P.EitherSex({"female": P.Pipeline(model, unpose=True),
                          "male": P.Pipeline(TailorMe.load("male", template), unpose=True)})
    picks = {}
    for ratio in (P.RACE_DROP_RATIO, float("inf")):
        monkeypatch.setattr(P, "RACE_DROP_RATIO", ratio)
        picks[ratio] = either.pick(skin)
    (sex, fit, rep), (sex0, fit0, rep0) = picks.values()
    assert sex == sex0 == "female", (rep, rep0)
    assert "pose fit came" in rep["rule"] and rep0["rule"].startswith("both models"), rep
    assert fit.error_mm == fit0.error_mm > 0 and fit.unposed is not None
    np.testing.assert_array_equal(fit.result.code, fit0.result.code)
    assert rep["fit_error_outside_e_mm"]["male"] > 5.0  # its fit as she stands
    assert 0 < fit.pose_seconds <= fit.seconds
    # the race and its finish are the whole pose step, bit for bit
    race = race_unpose(skin, template, "female")
    u, whole = race.finish(), unpose_skin(skin, template, "female")
    np.testing.assert_array_equal(u.skin, whole.skin)
    assert round(race.distance_mm, 3) == min(whole.report["race_mean_distance_mm"])
