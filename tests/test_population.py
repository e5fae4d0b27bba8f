import json

import numpy as np
import pytest

from tailorme.errors import InvalidInputError
from tailorme.core.io import write_mesh
from tailorme.population.subjects import (MIX_RECIPE, Population, Subject, assign_splits, combine,
                                          load_folder, recipe_text, split_counts)


def test_split_counts_follow_the_paper():
    # paper 6.1: 776 male -> 456 / 160 / 160, 919 female -> 539 / 190 / 190 (8:1:1 of the
    # Cartesian products, rounded their way; sqrt(8):1:1 gives within 2 of each)
    for n, paper in ((776, (456, 160, 160)), (919, (539, 190, 190))):
        got = split_counts(n)
        assert sum(got) == n and max(abs(a - b) for a, b in zip(got, paper)) <= 2
    a, b, c = split_counts(200)
    assert a + b + c == 200 and abs(a * a / (b * b) - 8) < 1.0


def test_assign_splits_deterministic_and_disjoint():
    ids = [f"s{i:03d}" for i in range(50)]
    s1, s2 = assign_splits(ids, 3), assign_splits(ids, 3)
    assert s1 == s2 and set(s1) == set(ids)
    assert assign_splits(ids, 4) != s1
    assert sorted(s1.values()).count("test") == split_counts(50)[2]


def test_folder_roundtrip_and_bad_files(tmp_path, template, mean, bodies):
    subjects = tuple(Subject(f"p{k}", "female", b, {"k": k}, "train")
                     for k, b in enumerate([mean, *bodies]))
    pop = Population("female", subjects, {"p0": {"waist": 0.8}})
    pop.save(tmp_path, template, fmt="ply")
    # spoil two subjects: wrong vertex count, NaN; and one wrap missing; one full wrap (valid)
    write_mesh(tmp_path / "p1_skin.ply", mean.skin[:-5], np.zeros((0, 3), dtype=int))
    bad = bodies[1].wrap.copy()
    bad[3] = np.nan
    write_mesh(tmp_path / "p2_wrap.ply", bad, template.wrap_faces)
    write_mesh(tmp_path / "p4_skin.off", mean.skin, template.skin_faces)
    full = bodies[2].full_wrap(template, shrink=False)
    write_mesh(tmp_path / "p3_wrap.ply", full, template.skin_faces)
    loaded, report = load_folder(tmp_path, template)
    assert report.loaded == ("p0", "p3")
    assert set(report.rejected) == {"p1_skin.ply", "p2_wrap.ply", "p4_skin.off"}
    assert "23747 vertices" in report.rejected["p1_skin.ply"]
    assert "NaN" in report.rejected["p2_wrap.ply"] and "p2_wrap.ply" in report.rejected["p2_wrap.ply"]
    assert "no matching _wrap" in report.rejected["p4_skin.off"]
    assert loaded.sex == "female" and len(loaded) == 2
    p3 = loaded.by_id("p3")
    assert np.abs(p3.layers.wrap - bodies[2].wrap).max() < 1e-8
    assert p3.params == {"k": 3} and loaded.measurements["p0"] == {"waist": 0.8}
    doc = json.loads((tmp_path / "population.json").read_text())
    assert doc["template_hash"] == template.hash


def test_combine_keeps_splits_and_names_every_subject_once(mean, bodies):
    a = Population("female", tuple(Subject(f"f{k}", "female", b, {"k": k}, sp) for k, (b, sp)
                                   in enumerate(zip([mean, *bodies], ["train", "val", "test", "train"]))),
                   {"f1": {"waist": 0.7}}, {"recipe": {"recipe": "r", "sex": "female", "n": 4, "seed": 0}})
    b = Population("female", (Subject("f1", "female", bodies[0], {}, "test"),
                              Subject("g9", "female", bodies[2], {}, "train")),
                   {}, {"recipe": {"recipe": "r", "sex": "female", "n": 2, "seed": 1}})
    u = combine([a, b])
    assert [s.id for s in u] == ["0-f0", "0-f1", "0-f2", "0-f3", "1-f1", "1-g9"]
    assert [len(u.split(k)) for k in ("train", "val", "test")] == [3, 1, 2]
    assert u.measurements == {"0-f1": {"waist": 0.7}}
    assert np.array_equal(u.by_id("1-g9").layers.skin, bodies[2].skin)
    assert u.meta["recipe"] == {"recipe": MIX_RECIPE, "parts": [a.meta["recipe"], b.meta["recipe"]]}
    assert recipe_text(u.meta["recipe"]) == "r female n=4 seed=0 + r female n=2 seed=1"
    # no clash: ids as they were; a part without a recipe: the union has none
    c = combine([a, Population("female", (Subject("g9", "female", mean),), {}, {})])
    assert [s.id for s in c][-2:] == ["f3", "g9"] and "recipe" not in c.meta
    assert combine([a]) is a
    with pytest.raises(InvalidInputError, match="both sexes"):
        combine([a, Population("male", (Subject("m0", "male", mean),))])
    with pytest.raises(InvalidInputError, match="no population"):
        combine([])


def test_folder_needs_sex(tmp_path, template, mean):
    write_mesh(tmp_path / "a_skin.obj", mean.skin, template.skin_faces)
    write_mesh(tmp_path / "a_wrap.obj", mean.wrap, template.wrap_faces)
    with pytest.raises(InvalidInputError, match="sex"):
        load_folder(tmp_path, template)
    pop, rep = load_folder(tmp_path, template, sex="male")
    assert rep.loaded == ("a",) and pop.subjects[0].split in ("train", "val", "test")
    with pytest.raises(InvalidInputError, match="unknown split"):
        pop.split("holdout")


# --------------------------------------------------------------------------------------------
# crash-safe folder builds (PopulationFolder)

RECIPE = {"recipe": "test-recipe/1", "sex": "female", "n": 4, "seed": 0}


def _subjects(bodies, ids):
    return [Subject(f"p{i}", "female", bodies[i % len(bodies)], {"i": i}, "train") for i in ids]


def test_population_folder_is_unloadable_until_finished(tmp_path, template, bodies):
    from tailorme.population.subjects import PopulationFolder

    out = tmp_path / "pop"
    f = PopulationFolder.open(out, RECIPE, template)
    assert f.done == set() and not f.complete
    f.add(_subjects(bodies, [0, 1]), {"p0": {"waist": 0.7}})
    with pytest.raises(InvalidInputError, match=r"unfinished population build \(2 of 4"):
        load_folder(out, template)
    with pytest.raises(Exception, match="2 of 4 subjects built"):
        f.finish({})
    # a rerun of the same recipe resumes; leftovers of a killed atomic write are removed
    (out / ".p2_skin.ply.abc123.tmp").write_bytes(b"half a file")
    again = PopulationFolder.open(out, RECIPE, template)
    assert again.done == {"p0", "p1"} and not (out / ".p2_skin.ply.abc123.tmp").exists()
    again.add(_subjects(bodies, [2, 3]), {})
    again.finish({"source": "test"})
    pop, report = load_folder(out, template)
    assert report.loaded == ("p0", "p1", "p2", "p3") and not report.rejected
    assert pop.meta["recipe"] == RECIPE and pop.measurements["p0"] == {"waist": 0.7}
    assert np.array_equal(pop.by_id("p3").layers.skin, bodies[0].skin)
    part = PopulationFolder.open(out, RECIPE, template).load(["p1"])
    assert [s.id for s in part] == ["p1"] and part.subjects[0].params == {"i": 1}


def test_population_folder_refuses_other_contents(tmp_path, template, bodies):
    from tailorme.population.subjects import PopulationFolder

    junk = tmp_path / "junk"
    junk.mkdir()
    (junk / "notes.txt").write_text("mine")
    with pytest.raises(InvalidInputError, match="not empty and not a population"):
        PopulationFolder.open(junk, RECIPE, template)
    assert sorted(p.name for p in junk.iterdir()) == ["notes.txt"]
    PopulationFolder.open(tmp_path / "a", RECIPE, template)
    with pytest.raises(InvalidInputError, match=r"holds test-recipe/1 female n=4 seed=0, "
                                                r"another recipe \(seed 0 -> 1\)"):
        PopulationFolder.open(tmp_path / "a", dict(RECIPE, seed=1), template)
    with pytest.raises(InvalidInputError, match="--format ply, not obj"):
        PopulationFolder.open(tmp_path / "a", RECIPE, template, fmt="obj")
    (tmp_path / "file").write_text("x")
    with pytest.raises(InvalidInputError, match="not a folder"):
        PopulationFolder.open(tmp_path / "file", RECIPE, template)
    # a saved population (no recipe) is not a build of this recipe either
    Population("female", tuple(_subjects(bodies, [0])), {}).save(tmp_path / "saved", template)
    with pytest.raises(InvalidInputError, match="holds a population without a recipe"):
        PopulationFolder.open(tmp_path / "saved", RECIPE, template)


_WRITER = """
import sys, time
import numpy as np
from tailorme.core.layers import Layers
from tailorme.core.template import load_template
from tailorme.population.subjects import PopulationFolder, Subject
T = load_template()
f = PopulationFolder.open(sys.argv[1], {recipe!r}, T)
mean = Layers.mean(T)
print("ready", flush=True)
for i in range(int(sys.argv[2])):
    sid = f"p{{i}}"
    if sid in f.done:
        continue
    time.sleep(0.1)  # the time a real subject takes to make
    ly = mean.scaled([1 + 0.01 * i, 1, 1])
    f.add([Subject(sid, "female", ly, {{"i": i}}, "train")], {{sid: {{"k": float(i)}}}})
f.finish({{}})
print("done")
"""


def test_population_folder_survives_sigkill(tmp_path, template):
    """A writer process killed by SIGKILL at random moments, rerun each time: every state in
    between is refused by load_folder or loads whole; the finished folder equals an
    uninterrupted build file by file."""
    import subprocess
    import sys

    n = 12
    recipe = dict(RECIPE, n=n)
    script = _WRITER.format(recipe=recipe)

    def start(out):
        return subprocess.Popen([sys.executable, "-c", script, str(out), str(n)],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

    ref = tmp_path / "ref"
    out, err = start(ref).communicate(timeout=120)
    assert out.split() == ["ready", "done"], err
    rng = np.random.default_rng(4)
    out = tmp_path / "killed"
    kills = []  # subjects in the folder after each kill
    for attempt in range(20):
        proc = start(out)
        assert proc.stdout.readline().strip() == "ready"
        try:
            proc.wait(timeout=rng.uniform(0.0, 0.06 * n))
        except subprocess.TimeoutExpired:
            proc.kill()  # SIGKILL
            proc.wait()
            kills.append(len(json.loads((out / "population.json").read_text())["subjects"]))
        if (out / "population.json").is_file():
            try:
                pop, rep = load_folder(out, template)
            except InvalidInputError as exc:
                assert "unfinished population build" in str(exc)
            else:
                assert len(pop) == n and not rep.rejected
        if proc.returncode == 0:
            break
    assert proc.returncode == 0 and sum(0 < k < n for k in kills) >= 2, kills
    names = sorted(p.name for p in ref.iterdir())
    assert names == sorted(p.name for p in out.iterdir())
    for name in names:
        assert (ref / name).read_bytes() == (out / name).read_bytes(), name


def test_population_build_cli_refuses_a_foreign_folder(tmp_path):
    """Before any generation: a folder that is not a population, or a build of other
    arguments, is refused with one line and left as it was."""
    import subprocess
    import sys

    def run(*args):
        return subprocess.run([sys.executable, "-m", "tailorme.app.cli", "population", "build",
                               "--sex", "male", "--n", "2", *map(str, args)],
                              capture_output=True, text=True, timeout=300)

    def one_line(res, words):
        lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
        assert res.returncode == 2 and len(lines) == 1, res.stderr
        assert lines[0].startswith("tailorme: error:") and words in lines[0], lines[0]

    junk = tmp_path / "junk"
    junk.mkdir()
    (junk / "holiday.jpg").write_bytes(b"\xff\xd8")
    one_line(run("--out", junk), "not empty and not a population")
    assert [p.name for p in junk.iterdir()] == ["holiday.jpg"]
    from tailorme.core.template import load_template
    from tailorme.population.anny import PopulationConfig
    from tailorme.population.subjects import PopulationFolder

    T = load_template()
    other = tmp_path / "other"
    PopulationFolder.open(other, PopulationConfig(sex="male", n=2, seed=5).recipe(T), T)
    before = (other / "population.json").read_text()
    one_line(run("--out", other, "--seed", "0"), "another recipe (seed 5 -> 0)")
    assert (other / "population.json").read_text() == before
    # the sampling recipe is part of the recipe: a real-v2 build refuses an open-v1 folder
    one_line(run("--out", other, "--seed", "5", "--recipe", "real-v2"),
             "another recipe (sampling None -> real-v2)")
    assert (other / "population.json").read_text() == before
    one_line(run("--out", tmp_path / "new", "--recipe", "real-v9"), "unknown --recipe")
    assert not (tmp_path / "new").exists()
