import json

import numpy as np
import pytest

from tailorme.errors import InvalidInputError
from tailorme.core.io import write_mesh
from tailorme.population.subjects import Population, Subject, assign_splits, load_folder, split_counts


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


def test_folder_needs_sex(tmp_path, template, mean):
    write_mesh(tmp_path / "a_skin.obj", mean.skin, template.skin_faces)
    write_mesh(tmp_path / "a_wrap.obj", mean.wrap, template.wrap_faces)
    with pytest.raises(InvalidInputError, match="sex"):
        load_folder(tmp_path, template)
    pop, rep = load_folder(tmp_path, template, sex="male")
    assert rep.loaded == ("a",) and pop.subjects[0].split in ("train", "val", "test")
    with pytest.raises(InvalidInputError, match="unknown split"):
        pop.split("holdout")
