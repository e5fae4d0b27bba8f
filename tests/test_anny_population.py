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
    # bit for bit with one thread; with more, the resolver's threaded sums differ with the
    # batch by float noise (4.9e-9 m measured with OMP_NUM_THREADS=2, 0 with 1)
    assert np.abs(w[0] - wraps[0]).max() < 1e-7 and np.abs(w[1] - wraps[0]).max() < 1e-7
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


@pytest.fixture(scope="module")
def small(template, gen):
    """3 subjects made one per block (batch 1), in memory: the reference builds (``gen``: the
    persistent correspondence cache, which the CLI runs below use too)."""
    cfg = AP.PopulationConfig(sex=SEX, n=3, seed=11, batch=1)
    return cfg, AP.build_population(template, cfg)


def test_build_folder_resumes_bit_for_bit(template, small, tmp_path):
    """A build interrupted after its first block resumes to exactly the uninterrupted
    population; the unfinished folder is refused by load_folder."""
    from tailorme.errors import InvalidInputError
    from tailorme.population.subjects import load_folder

    cfg, ref = small

    def stop_after_one(done, total):
        if done == 1:
            raise KeyboardInterrupt

    out = tmp_path / "pop"
    with pytest.raises(KeyboardInterrupt):
        AP.build_folder(template, cfg, out, progress=stop_after_one)
    with pytest.raises(InvalidInputError, match=r"unfinished population build \(1 of 3"):
        load_folder(out, template)
    folder = AP.build_folder(template, cfg, out)
    assert folder.complete
    pop, report = load_folder(out, template)
    assert report.loaded == tuple(s.id for s in ref) and not report.rejected
    for a, b in zip(ref, pop):
        assert np.array_equal(a.layers.skin, b.layers.skin) and a.split == b.split
        assert np.array_equal(a.layers.wrap, b.layers.wrap) and a.params == b.params
    assert pop.meta["recipe"] == cfg.recipe(template) == ref.meta["recipe"]
    assert pop.meta["pairs_intersecting"] == 0


def test_recipe_population_rebuilds_only_the_split(template, small, tmp_path, monkeypatch):
    """recipe_population makes only the split's subjects, into $TAILORME_CACHE, with the bits
    of the full build (the same one-subject blocks); another generator version is refused."""
    from tailorme.errors import InvalidInputError
    from tailorme.population.subjects import recipe_hash

    cfg, ref = small
    monkeypatch.setenv("TAILORME_CACHE", str(tmp_path))
    train = [s.id for s in ref.split("train")]
    got = AP.recipe_population(template, cfg.recipe(template), ("train",))
    assert [s.id for s in got] == train and all(s.split == "train" for s in got)
    for s in got:
        assert np.array_equal(s.layers.skin, ref.by_id(s.id).layers.skin)
        assert np.array_equal(s.layers.wrap, ref.by_id(s.id).layers.wrap)
    folder = tmp_path / f"population-{recipe_hash(cfg.recipe(template))}"
    assert {p.name.split("_")[0] for p in folder.glob("*_skin.ply")} == set(train)
    with pytest.raises(InvalidInputError, match="cannot be rebuilt"):
        AP.recipe_population(template, dict(cfg.recipe(template), recipe="anny-population/0"))


@pytest.mark.slow
def test_evaluate_rebuilds_the_checkpoints_population_from_its_recipe(template, small,
                                                                      tmp_path):
    """``tailorme evaluate CKPT`` without --population: the checkpoint's recipe rebuilds only
    the split's subjects into $TAILORME_CACHE (the same bits: the hash recorded at training
    matches), and the next call reads them from there. (~90 s on 2 busy cores.)"""
    import json
    import os
    import subprocess
    import sys

    import torch

    from tailorme.learn import checkpoint as C
    from tailorme.learn import hierarchy as H
    from tailorme.learn.network import TailorMeNet
    from tailorme.learn.train import population_record
    from tailorme.population.subjects import recipe_hash

    cfg, ref = small
    train = [s.id for s in ref.split("train")]
    torch.manual_seed(0)
    net = TailorMeNet(H.hierarchy(template))
    x = ref.samples()
    net.set_statistics(x.mean(0), x.std(0) + 1e-3, np.full(7, 0.5), np.full(7, 0.1))
    ck = tmp_path / "model.safetensors"
    C.save_checkpoint(ck, net, template, sex=SEX,
                      provenance=C.provenance(population=population_record(ref, template)))
    env = dict(os.environ, TAILORME_CORR_CACHE=str(Path.home() / ".cache" / "tailorme"))
    res = subprocess.run([sys.executable, "-m", "tailorme.app.cli", "evaluate", str(ck),
                          "--split", "train", "--json", str(tmp_path / "e.json")],
                         capture_output=True, text=True, env=env, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    out = json.loads(res.stdout)  # stdout is the JSON alone
    assert out == json.loads((tmp_path / "e.json").read_text())
    assert out["n_samples"] == len(train) and out["split"] == "train"
    assert out["population"]["hash_matches"] is True
    assert out["population"]["recipe_hash"] == recipe_hash(cfg.recipe(template))
    assert out["checkpoint"]["file"] == "model.safetensors" and 0 < out["mae_mm"] < 1000
    cache = Path(os.environ["TAILORME_CACHE"]) / f"population-{recipe_hash(cfg.recipe(template))}"
    assert {p.name.split("_")[0] for p in cache.glob("*_skin.ply")} == set(train)
    again = subprocess.run(res.args, capture_output=True, text=True, env=env, timeout=600)
    assert again.returncode == 0 and json.loads(again.stdout)["mae_mm"] == out["mae_mm"]
    assert "rebuilding" not in again.stderr  # read from the cache


@pytest.mark.slow
def test_population_build_cli_killed_by_sigkill_resumes(template, small, tmp_path):
    """``tailorme population build`` killed by SIGKILL at random moments (after a block was
    written), rerun with the same arguments: every folder in between is refused by
    load_folder or loads whole, and the finished one holds the uninterrupted build's bits."""
    import json
    import os
    import subprocess
    import sys
    import time

    from tailorme.errors import InvalidInputError
    from tailorme.population.subjects import load_folder

    cfg, ref = small
    out = tmp_path / "pop"
    env = dict(os.environ, TAILORME_CORR_CACHE=str(Path.home() / ".cache" / "tailorme"))
    cmd = [sys.executable, "-m", "tailorme.app.cli", "population", "build", "--sex", SEX,
           "--n", str(cfg.n), "--seed", str(cfg.seed), "--batch", str(cfg.batch),
           "--out", str(out)]
    manifest = out / "population.json"

    def count():
        try:
            return len(json.loads(manifest.read_text())["subjects"])
        except (OSError, ValueError):
            return 0

    rng = np.random.default_rng(3)
    kills = []
    for attempt in range(8):
        start = count()
        proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        t0 = time.monotonic()
        while proc.poll() is None and count() == start and time.monotonic() - t0 < 300:
            time.sleep(0.05)
        time.sleep(rng.uniform(0.0, 1.5))
        if proc.poll() is None:
            proc.kill()  # SIGKILL
            proc.wait()
            kills.append(count())
            try:
                load_folder(out, template)
            except InvalidInputError as exc:
                assert "unfinished population build" in str(exc)
            else:
                assert count() == cfg.n
        else:
            assert proc.returncode == 0, proc.stderr.read()[-2000:]
            break
    print("subjects in the folder at each kill:", kills)
    assert proc.returncode == 0 and kills and min(kills) < cfg.n, kills
    pop, report = load_folder(out, template)
    assert not report.rejected and [s.id for s in pop] == [s.id for s in ref]
    for a, b in zip(ref, pop):
        assert np.array_equal(a.layers.skin, b.layers.skin)
        assert np.array_equal(a.layers.wrap, b.layers.wrap)
    assert (out / "population.png").is_file()
