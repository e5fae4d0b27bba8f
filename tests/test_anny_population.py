"""The open Anny population (tailorme.population.anny): a handful of male subjects.

The 200-subject builds per sex are benchmarks (bench/results/population_*.json).
"""

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("anny")

from tailorme.population import anny as AP  # noqa: E402
from tailorme.core.collision import count_intersections, wrap_clearance, wrap_outside_skin  # noqa
from tailorme.population.subjects import stature_stats  # noqa: E402

SEX = "male"


@pytest.fixture(scope="module")
def gen(template, monkeypatch_module):
    # the correspondence is computed once per machine (~1 min) into the persistent cache
    monkeypatch_module.setenv("TAILORME_CORR_CACHE", str(Path.home() / ".cache" / "tailorme"))
    return AP.AnnyPopulation(template, SEX)


@pytest.fixture(scope="module")
def monkeypatch_module():
    mp = pytest.MonkeyPatch()
    yield mp
    mp.undo()


@pytest.fixture(scope="module")
def params(gen):
    return AP.sample_parameters(AP.PopulationConfig(sex=SEX, n=200, seed=5))


def test_parameters_are_deterministic_and_split(params):
    again = AP.sample_parameters(AP.PopulationConfig(sex=SEX, n=200, seed=5))
    for group in ("skeletal", "soft"):
        for k, v in params[group].items():
            assert np.array_equal(v, again[group][k]), k
    assert set(params["skeletal"]).isdisjoint(params["soft"])
    assert {"height", "proportions", "age", "gender"} <= set(params["skeletal"])
    assert {"weight", "muscle"} <= set(params["soft"])
    years = params["skeletal"]["age_years"]
    assert years.min() >= 18 and years.max() <= 65
    # subject k depends on (seed, k) only: a smaller population is a prefix of a larger one
    few = AP.sample_parameters(AP.PopulationConfig(sex=SEX, n=3, seed=5))
    assert all(np.array_equal(few[g][k], params[g][k][:3]) for g in few for k in few[g])
    other = AP.sample_parameters(AP.PopulationConfig(sex=SEX, n=200, seed=6))
    assert not np.array_equal(other["skeletal"]["height"], params["skeletal"]["height"])


def test_stature_and_bmi_distributions(gen, params, template):
    skins = gen.skins(params["skeletal"], params["soft"])  # 200 skins, no wraps: fast
    st = stature_stats(skins, template)
    assert 1.73 <= st["stature"].mean() <= 1.79
    assert 0.05 <= st["stature"].std() <= 0.09
    assert 22 <= st["bmi"].mean() <= 28 and 2.5 <= st["bmi"].std() <= 5


@pytest.fixture(scope="module")
def few(gen, params):
    sk, so = AP.take(params["skeletal"], slice(0, 3)), AP.take(params["soft"], slice(0, 3))
    return sk, so, gen.skins(sk, so), gen.wraps(sk)[0]


def test_pairs_are_intersection_free_with_clearance(few, gen, template):
    _, _, skins, wraps = few
    for skin, wrap in zip(skins, wraps):
        assert count_intersections(skin, wrap, template) == 0
        assert len(wrap_outside_skin(skin, wrap, template)) == 0
        # at least min(2.5 mm, the mean's gap) beneath the skin (0.3 mm tolerance)
        assert (-wrap_clearance(skin, wrap, template) >= gen.clearance - 3e-4).all()


def test_equal_skeletal_parameters_give_identical_wraps(few, gen):
    sk, so, skins, wraps = few
    # subject 0's skeleton with subject 1's and 2's soft tissue: same wrap, other skin
    sk0 = AP.take(sk, [0, 0])
    so12 = AP.take(so, [1, 2])
    w, _ = gen.wraps(sk0)
    assert np.array_equal(w[0], wraps[0]) and np.array_equal(w[1], wraps[0])
    s = gen.skins(sk0, so12)
    assert np.abs(s[0] - s[1]).max() > 5e-3  # the soft tissue does change the skin
    # the wrap follows the skeleton: a taller skeleton gives a longer wrap
    taller = dict(sk0)
    taller["height"] = sk0["height"] + 0.1
    assert np.ptp(gen.wraps(taller)[0][0][:, 1]) > np.ptp(wraps[0][:, 1]) + 0.02


def test_wrap_lengths_track_the_rig(gen, params, template):
    from tailorme.core.measure import measure_wrap

    idx = np.argsort(params["skeletal"]["height"])[[0, 50, 100, 150, 199]]
    sk, so = AP.take(params["skeletal"], idx), AP.take(params["soft"], idx)
    _, joints = gen.skins(sk, so, return_joints=True)
    rig = AP.rig_lengths(joints, gen.bone_labels)
    wraps, _ = gen.wraps(sk)
    arm = [measure_wrap(w, template)["arm_length"] for w in wraps]
    leg = [measure_wrap(w, template)["leg_length"] for w in wraps]
    assert np.corrcoef(arm, rig["rig_arm_length"])[0, 1] > 0.95
    assert np.corrcoef(leg, rig["rig_leg_length"])[0, 1] > 0.95


def test_build_population_is_deterministic(template, gen, tmp_path):
    cfg = AP.PopulationConfig(sex=SEX, n=2, seed=11)
    a = AP.build_population(template, cfg)
    b = AP.build_population(template, cfg)
    for sa, sb in zip(a, b):
        assert np.array_equal(sa.layers.skin, sb.layers.skin)
        assert np.array_equal(sa.layers.wrap, sb.layers.wrap)
    assert a.meta["pairs_intersecting"] == 0
    assert set(a.measurements[a.subjects[0].id]) >= {"waist", "leg_length"}
