"""ANSUR II, the ANSUR-comparable measurements, the standing-pose rig and recipe real-v2."""

from pathlib import Path

import numpy as np
import pytest

from tailorme.core.anthropometry import ANSUR_MEASUREMENTS, landmarks, measure_ansur, \
    measure_ansur_batch
from tailorme.errors import InvalidInputError
from tailorme.population.ansur import QUANTITIES, ansur_stats, compare, load_ansur, table_stats


# ANSUR II ------------------------------------------------------------------------------------
@pytest.mark.parametrize("sex, n, stature, bmi", [("male", 4082, 1.7562, 27.69),
                                                  ("female", 1986, 1.6285, 25.50)])
def test_ansur_loads_with_published_figures(sex, n, stature, bmi):
    a = load_ansur(sex)
    assert len(a) == n
    assert a.values["stature"].mean() == pytest.approx(stature, abs=5e-4)
    assert a.values["bmi"].mean() == pytest.approx(bmi, abs=0.01)
    # issue 11's figures: chest, waist at the navel (mm)
    chest, waist = {"male": (1059, 941), "female": (947, 861)}[sex]
    assert 1000 * a.values["chest"].mean() == pytest.approx(chest, abs=1)
    assert 1000 * a.values["waist_navel"].mean() == pytest.approx(waist, abs=1)
    assert a.values["age"].min() >= 17 and a.values["age"].max() <= 60


def test_ansur_stats_and_compare():
    s = ansur_stats("male")
    c = np.array(s["corr"])
    assert s["names"] == list(QUANTITIES)
    assert np.allclose(np.diag(c), 1) and np.allclose(c, c.T)
    assert c[QUANTITIES.index("mass"), QUANTITIES.index("bmi")] > 0.8
    assert c[QUANTITIES.index("stature"), QUANTITIES.index("crotch_height")] > 0.8
    assert compare(s, s)["ok"] and compare(s, s)["corr_diff_max"] == 0
    shifted = dict(s, mean=(np.array(s["mean"]) + 0.3 * np.array(s["sd"])).tolist())
    cmp = compare(shifted, s)
    assert not cmp["ok"] and cmp["mean_z_max"] == pytest.approx(0.3)
    x = np.random.default_rng(0).normal(size=(50, 2))
    assert table_stats(x, ["a", "b"])["n"] == 50


def test_ansur_missing_folder_is_a_clear_error(tmp_path):
    from tailorme.errors import TailorMeError

    with pytest.raises(TailorMeError, match="not found"):
        load_ansur("male", tmp_path)
    with pytest.raises(InvalidInputError):
        load_ansur("other")


# measurements ---------------------------------------------------------------------------------
def test_landmarks_on_the_mean_skin(template):
    lm = landmarks(template)
    s = template.mean_skin
    floor, h = s[:, 1].min(), np.ptp(s[:, 1])
    navel = s[lm.navel].mean(0)
    assert abs(navel[0]) < 0.01 and navel[2] > 0.1                 # front midline
    assert 0.57 < (navel[1] - floor) / h < 0.63                      # ANSUR: 0.60 of stature
    assert np.abs(s[lm.crotch, 0]).max() < 0.007
    left, right = (s[lm.acromion[k]].mean(0) for k in (0, 1))
    assert left[0] > 0.15 and right[0] < -0.15 and abs(left[1] - right[1]) < 0.01
    assert 0.78 < (left[1] - floor) / h < 0.86                       # ANSUR acromial height 0.82


def test_measure_ansur_on_the_mean_body(template, mean):
    m = measure_ansur(mean, template)
    assert list(m) == list(ANSUR_MEASUREMENTS)
    assert m["stature"] == pytest.approx(np.ptp(template.mean_skin[:, 1]))
    assert 50 < m["mass"] < 80 and 19 < m["bmi"] < 27
    # the model's chest and hip are ANSUR's chest and buttock circumferences
    from tailorme.core.measure import measure_skin

    seven = measure_skin(template.mean_skin, template)
    assert m["chest"] == seven["chest"] and m["buttock"] == seven["hip"]
    # the navel lies below the natural waist: a larger girth
    assert seven["waist"] < m["waist_navel"] < seven["abdomen"] + 0.02
    assert 0.70 < m["crotch_height"] < 0.78
    assert m["arm_length_skin"] == pytest.approx(m["acromion_radiale"] + m["radiale_stylion"])
    assert 0.28 < m["acromion_radiale"] < 0.34 and 0.2 < m["radiale_stylion"] < 0.26
    assert 0.33 < m["biacromial"] < 0.40
    assert measure_ansur(template.mean_skin, template) == m         # a skin alone will do


def test_measure_ansur_is_invariant_and_scales(template):
    s = template.mean_skin
    th = np.radians(25)
    rot = np.array([[np.cos(th), 0, np.sin(th)], [0, 1, 0], [-np.sin(th), 0, np.cos(th)]])
    b = measure_ansur_batch(np.stack([s, s @ rot.T + [0.3, 0.1, -0.2], 1.1 * s,
                                      s + [0.3, 0.1, -0.2]]), template)
    for k in ANSUR_MEASUREMENTS:
        assert b[k][3] == pytest.approx(b[k][0], rel=1e-9), k
        # chest and buttock levels are protrusions to the front / back (+-z): the frame's
        if k not in ("chest", "buttock"):
            assert b[k][1] == pytest.approx(b[k][0], rel=2e-3), k
    for k in ("stature", "chest", "waist_navel", "crotch_height", "biacromial"):
        assert b[k][2] == pytest.approx(1.1 * b[k][0], rel=2e-3), k
    assert b["mass"][2] == pytest.approx(1.331 * b["mass"][0], rel=1e-6)


def test_measure_ansur_bad_input(template):
    with pytest.raises(InvalidInputError):
        measure_ansur(np.zeros((10, 3)), template)
    bad = template.mean_skin.copy()
    bad[5] = np.nan
    with pytest.raises(InvalidInputError):
        measure_ansur_batch(bad[None], template)


# pose and recipe real-v2 (need Anny and the cached correspondences) ----------------------------
anny = pytest.importorskip("anny")


@pytest.fixture(scope="module")
def corr_cache(monkeypatch_module):
    monkeypatch_module.setenv("TAILORME_CORR_CACHE", str(Path.home() / ".cache" / "tailorme"))


@pytest.fixture(scope="module")
def monkeypatch_module():
    mp = pytest.MonkeyPatch()
    yield mp
    mp.undo()


def test_pose_rig_rotates_the_bones_it_names(template, corr_cache):
    import torch

    from tailorme.population.correspondence import anny_model, correspondence, posed
    from tailorme.population.pose import pose_names, pose_rig

    model = anny_model()
    corr = correspondence(template, "male")
    rig = pose_rig(template, "male", model)
    assert np.array_equal(rig.pose(None, 2)[1], corr.pose)
    zero = {k: 0.0 for k in pose_names()}
    # zero angles give the template pose to float32 precision: the chain's rotations are the
    # float32 pose's, orthonormal to ~1e-7 (its transpose is its inverse to that; 1.2e-7 off
    # on one AMD EPYC machine, exact on others)
    assert np.allclose(rig.pose(zero, 1)[0], corr.pose, atol=1e-6)
    i = rig.index

    def heads(angles):
        p = torch.from_numpy(rig.pose(angles, 1).astype(np.float32))
        with torch.no_grad():
            out = posed(model, corr.phenotype, p, None, batch=1, outputs=True)
        return out["bone_poses"][0, :, :3, 3].double().numpy()

    def arm(h, s):
        ua = h[i[f"lowerarm01.{s}"]] - h[i[f"upperarm01.{s}"]]
        fa = h[i[f"wrist.{s}"]] - h[i[f"lowerarm01.{s}"]]
        below = np.degrees(np.arcsin(-ua[2] / np.linalg.norm(ua)))
        flex = np.degrees(np.arccos(ua @ fa / np.linalg.norm(ua) / np.linalg.norm(fa)))
        return below, flex

    h0 = heads(zero)
    h1 = heads(dict(zero, pose_arm_abduction_l=10.0, pose_arm_abduction_r=10.0,
                    pose_elbow_flexion_l=8.0, pose_stance=3.0))
    for s, dflex in (("L", 8.0), ("R", 0.0)):
        assert arm(h1, s)[0] == pytest.approx(arm(h0, s)[0] - 10.0, abs=0.05)
        assert arm(h1, s)[1] == pytest.approx(arm(h0, s)[1] + dflex, abs=0.05)
    # wider stance: the feet move apart and stay level
    assert h1[i["foot.L"], 0] - h0[i["foot.L"], 0] > 0.03
    assert h1[i["foot.R"], 0] - h0[i["foot.R"], 0] < -0.03
    d0, d1 = (h[i["toe1-1.L"]] - h[i["foot.L"]] for h in (h0, h1))
    assert np.allclose(d0 / np.linalg.norm(d0), d1 / np.linalg.norm(d1), atol=1e-5)


def test_draw_pose_within_limits():
    from tailorme.population.pose import POSE, draw_pose

    draws = [draw_pose(np.random.default_rng([3, k])) for k in range(300)]
    for name, (sd, lim) in POSE.items():
        keys = [k for k in draws[0] if k.startswith(name)]
        v = np.array([[d[k] for k in keys] for d in draws])
        assert np.abs(v).max() <= lim + 1e-12
        assert 0.7 * sd < v.std() < 1.2 * sd
        if len(keys) == 2:                                   # left/right correlated
            assert 0.5 < np.corrcoef(v.T)[0, 1] < 0.85
    assert draw_pose(np.random.default_rng([3, 0])) == draws[0]


@pytest.fixture(scope="module")
def real_male(corr_cache):
    from tailorme.population.calibrate import sample_real_v2

    return sample_real_v2("male", 48, seed=4)


def test_real_v2_is_deterministic_per_subject(real_male, corr_cache):
    from tailorme.population.calibrate import sample_real_v2

    few = sample_real_v2("male", 3, seed=4, start=10)
    for g in ("skeletal", "soft", "targets"):
        for k, v in few[g].items():
            assert np.array_equal(v, real_male[g][k][10:13]), (g, k)
    other = sample_real_v2("male", 3, seed=5, start=10)
    assert not np.array_equal(other["soft"]["weight"], few["soft"]["weight"])
    assert set(real_male["skeletal"]).isdisjoint(real_male["soft"])
    assert {"pose_arm_abduction_l", "height", "measure-shoulder-dist-incr"} <= set(
        real_male["skeletal"])
    assert {"weight", "muscle", "breast-volume-vert-up", "l-upperleg-fat-incr"} <= set(
        real_male["soft"])
    t = real_male["targets"]
    assert 0 < t["tail"].sum() < 20 and t["age"].min() >= 18


def test_real_v2_bodies_measure_like_ansur(real_male, template, corr_cache):
    """48 bodies: the bulk's means, SDs and correlations near ANSUR's (looser targets than
    the 200-body bench: 0.5 SD, 35 %, 0.35), and every body near its own target."""
    from tailorme.population.anny import AnnyPopulation
    from tailorme.population.calibrate import TARGETS

    gen = AnnyPopulation(template, "male")
    skins = gen.skins(real_male["skeletal"], real_male["soft"])
    m = measure_ansur_batch(skins, template)
    t = real_male["targets"]
    bulk = t["tail"] == 0
    x = np.stack([m[k] for k in QUANTITIES], 1)[bulk]
    cmp = compare(table_stats(x, QUANTITIES), ansur_stats("male"))
    assert cmp["mean_z_max"] < 0.5, cmp
    assert 0.65 < cmp["sd_ratio_range"][0] and cmp["sd_ratio_range"][1] < 1.35, cmp
    assert cmp["corr_diff_max"] < 0.35, cmp
    sd = np.array(ansur_stats("male", TARGETS)["sd"])
    err = np.stack([(m[k] - t[k])[bulk] for k in TARGETS], 1) / sd
    assert np.median(np.abs(err), axis=0).max() < 0.35


def test_recipes_by_name(real_male, template, corr_cache):
    from tailorme.population.anny import PopulationConfig, sample_parameters

    v2 = PopulationConfig(sex="male", n=2, seed=4, sampling="real-v2")
    p = sample_parameters(v2)
    assert np.array_equal(p["soft"]["weight"], real_male["soft"]["weight"][:2])
    assert PopulationConfig.from_recipe(v2.recipe(template), template) == v2
    # open-v1 stays the default, and its recipe (and hash) keeps its keys
    v1 = PopulationConfig(sex="male", n=2, seed=4)
    assert v1.sampling == "open-v1" and "sampling" not in v1.recipe(template)
    assert PopulationConfig.from_recipe(v1.recipe(template), template) == v1
    assert not any(k.startswith("pose_") for k in sample_parameters(v1)["skeletal"])
    # real-v2-standing: real-v2's people, subject for subject, without their poses
    st = sample_parameters(PopulationConfig(sex="male", n=2, seed=4, sampling="real-v2-standing"))
    posed = {k for k in p["skeletal"] if k.startswith("pose_")}
    assert posed and set(st["skeletal"]) == set(p["skeletal"]) - posed
    for part in ("skeletal", "soft"):
        for k, v in st[part].items():
            assert np.array_equal(v, p[part][k]), k
    with pytest.raises(ValueError, match="unknown sampling"):
        sample_parameters(PopulationConfig(sex="male", n=2, sampling="real-v9"))
