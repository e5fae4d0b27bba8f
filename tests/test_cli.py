"""The CLI, run as a user runs it: a subprocess of the installed entry point."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from tailorme.core.io import read_mesh, write_mesh


def run(*args, env=None, cwd=None):
    e = dict(os.environ)
    e.update(env or {})
    return subprocess.run([sys.executable, "-m", "tailorme.app.cli", *map(str, args)],
                          capture_output=True, text=True, env=e, cwd=cwd, timeout=300)


def one_line_error(res, *words):
    assert res.returncode == 2, res.stderr
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("tailorme: error:"), res.stderr
    for w in words:
        assert w in lines[0], lines[0]
    assert "Traceback" not in res.stderr


def test_demo_writes_meshes_picture_and_table(tmp_path):
    out = tmp_path / "demo"
    res = run("demo", "--transfer", "-o", out)
    assert res.returncode == 0, res.stderr
    for word in ("torso_length", "waist", "hip", "before mm", "after mm"):
        assert word in res.stdout
    skin = read_mesh(out / "mean_tissue_on_female_skeleton_skin.obj")
    assert skin.vertices.shape == (23752, 3)
    assert read_mesh(out / "mean_tissue_on_scaled_skeleton_wrap.obj").vertices.shape == (13391, 3)
    assert (out / "demo.png").stat().st_size > 50_000
    summary = json.loads((out / "demo.json").read_text())
    female = summary["measurements_m"]["mean_tissue_on_female_skeleton"]
    assert female["leg_length"] > summary["measurements_m"]["mean"]["leg_length"]
    assert summary["inverted_tets"]["mean_tissue_on_female_skeleton"] <= summary["inverted_tets"]["mean"]


def test_main_demo_fits_edits_and_writes_everything(tmp_path):
    """``tailorme demo``: fit the mean skin, arms -38 mm, waist -50 mm (paper Fig. 9)."""
    out = tmp_path / "main"
    res = run("demo", "-o", out)
    assert res.returncode == 0, res.stderr
    assert "before mm" in res.stdout and "leg skin moved" in res.stdout
    names = {p.name for p in out.iterdir()}
    for stem in ("before", "after"):
        assert {f"{stem}_skin.obj", f"{stem}_wrap.obj", f"{stem}_bones.obj"} <= names
    assert (out / "demo.png").stat().st_size > 50_000
    doc = json.loads((out / "demo.json").read_text())
    edit = doc["edit"]
    b, a = edit["measurements_before"], edit["measurements_after"]
    assert abs(a["arm_length"] - b["arm_length"] + 0.038) < 0.002
    assert abs(a["waist"] - b["waist"] + 0.05) < 0.002
    assert edit["intersections"] == 0 and doc["fit"]["intersections"] == 0
    assert doc["leg_skin_displacement_mm"]["mean"] < 2.0


def test_measure_prints_table_and_json(tmp_path, template, mean):
    skin = write_mesh(tmp_path / "skin.ply", mean.skin, template.skin_faces)
    wrap = write_mesh(tmp_path / "wrap.obj", mean.full_wrap(template), template.skin_faces)
    res = run("measure", skin, "--wrap", wrap, "--json", tmp_path / "m.json")
    assert res.returncode == 0, res.stderr
    doc = json.loads((tmp_path / "m.json").read_text())
    assert set(doc["measurements"]) == {"torso_length", "arm_length", "leg_length", "chest",
                                        "waist", "abdomen", "hip"}
    assert 0.6 < doc["measurements"]["waist"] < 1.2
    # girths need only the skin
    res = run("measure", skin)
    assert res.returncode == 0 and "chest" in res.stdout and "arm_length" not in res.stdout


def test_wrong_vertex_count_is_one_line_exit_2(tmp_path, template, mean):
    bad = write_mesh(tmp_path / "bad.off", mean.skin[:-1], np.zeros((0, 3), dtype=int))
    res = run("measure", bad, "--json", tmp_path / "m.json")
    one_line_error(res, "bad.off", "23751", "23752")
    assert not (tmp_path / "m.json").exists()


def test_nan_and_millimetres_are_named(tmp_path, template, mean):
    skin = mean.skin.copy()
    skin[10] = np.nan
    one_line_error(run("measure", write_mesh(tmp_path / "nan.ply", skin, template.skin_faces)),
                   "nan.ply", "NaN")
    mm = write_mesh(tmp_path / "mm.ply", mean.skin * 1000, template.skin_faces)
    one_line_error(run("measure", mm), "mm.ply", "millimetres")
    one_line_error(run("measure", tmp_path / "missing.obj"), "missing.obj")


def test_missing_template_is_one_line_exit_2(tmp_path):
    res = run("measure", tmp_path / "x.obj", env={"TAILORME_TEMPLATE": str(tmp_path / "none")})
    one_line_error(res, "template folder", "mbotsch/TailorMe")


def test_bad_format_option(tmp_path):
    one_line_error(run("demo", "-o", tmp_path / "d", "--format", "stl"), "stl")
    assert not (tmp_path / "d").exists()


def test_population_build_and_stats(tmp_path):
    pytest.importorskip("anny")
    from pathlib import Path

    env = {"TAILORME_CORR_CACHE": str(Path.home() / ".cache" / "tailorme")}
    out = tmp_path / "pop"
    res = run("population", "build", "--sex", "male", "--n", "2", "--seed", "3", "--out", out,
              env=env)
    assert res.returncode == 0, res.stderr
    doc = json.loads((out / "population.json").read_text())
    assert doc["sex"] == "male" and len(doc["subjects"]) == 2
    assert doc["meta"]["pairs_intersecting"] == 0
    assert (out / "m0000_skin.ply").is_file() and (out / "m0001_wrap.ply").is_file()
    assert (out / "population.png").stat().st_size > 20_000
    assert "stature" in res.stdout and "bmi" in res.stdout
    res = run("population", "stats", out, "--json", tmp_path / "s.json", env=env)
    assert res.returncode == 0, res.stderr
    stats = json.loads((tmp_path / "s.json").read_text())
    assert stats["n"] == 2 and 1.4 < stats["all"]["stature"]["mean"] < 2.1
    one_line_error(run("population", "build", "--sex", "other", "--n", "2", "--out", out),
                   "other")


def test_evaluate_bad_checkpoint_is_one_line_exit_2(tmp_path):
    bad = tmp_path / "model.safetensors"
    bad.write_bytes(b"not a checkpoint")
    one_line_error(run("evaluate", bad, "--population", tmp_path), "model.safetensors")


# --------------------------------------------------------------------------------------------
# fit / edit / sample with the shipped model


@pytest.fixture(scope="module")
def scan_file(tmp_path_factory, template):
    from tailorme.shape.model import TailorMe

    m = TailorMe.load("female", template)
    skin = m.decode_layers(m.sample(1, seed=2))[0].skin
    return write_mesh(tmp_path_factory.mktemp("scan") / "scan.ply", skin, template.skin_faces)


SUMMARY_KEYS = {"skin_mae_mm", "latent", "measurements_before", "measurements_after",
                "intersections", "seconds"}


def test_fit_command_writes_layers_bones_and_summary(tmp_path, scan_file):
    res = run("fit", scan_file, "-o", tmp_path / "o", "--json", tmp_path / "f.json",
              "--format", "glb")
    assert res.returncode == 0, res.stderr
    doc = json.loads((tmp_path / "f.json").read_text())
    assert SUMMARY_KEYS <= set(doc) and len(doc["latent"]) == 103
    assert doc["intersections"] == 0 and doc["skin_mae_mm"] < 5.0
    names = sorted(p.name for p in (tmp_path / "o").iterdir())
    assert names == ["fit_bones.glb", "fit_skin.glb", "fit_wrap.glb"]


def test_edit_command_meets_the_request(tmp_path, scan_file):
    res = run("edit", scan_file, "--arm-length", "-0.038", "--target", "waist=0.75",
              "-o", tmp_path / "o", "--json", tmp_path / "e.json", "--method", "paper")
    assert res.returncode == 0, res.stderr
    doc = json.loads((tmp_path / "e.json").read_text())
    assert SUMMARY_KEYS <= set(doc)
    b, a = doc["measurements_before"], doc["measurements_after"]
    assert abs(a["arm_length"] - b["arm_length"] + 0.038) < 0.002
    assert abs(a["waist"] - 0.75) < 0.003  # after post-processing (smoothing, resolve)
    assert doc["intersections"] == 0
    assert "before mm" in res.stdout and (tmp_path / "o" / "edit_bones.obj").is_file()


def test_sample_command(tmp_path):
    res = run("sample", "--n", "2", "--seed", "4", "-o", tmp_path / "s", "--json",
              tmp_path / "s.json", "--no-bones", "--format", "ply")
    assert res.returncode == 0, res.stderr
    doc = json.loads((tmp_path / "s.json").read_text())
    assert doc["n"] == 2 and doc["intersections"] == 0 and len(doc["people"]) == 2
    assert (tmp_path / "s" / "sample0001_skin.ply").is_file()


def test_fit_and_edit_bad_inputs_exit_2_and_write_nothing(tmp_path, template, mean, scan_file):
    out = tmp_path / "o"
    short = write_mesh(tmp_path / "short.off", mean.skin[:-2], np.zeros((0, 3), dtype=int))
    one_line_error(run("fit", short, "-o", out), "23750", "23752")
    nan = mean.skin.copy()
    nan[3] = np.nan
    one_line_error(run("fit", write_mesh(tmp_path / "nan.ply", nan, template.skin_faces),
                       "-o", out), "NaN")
    mm = write_mesh(tmp_path / "mm.ply", mean.skin * 1000, template.skin_faces)
    one_line_error(run("edit", mm, "--waist", "-0.05", "-o", out), "millimetres")
    one_line_error(run("edit", scan_file, "--target", "neck=0.4", "-o", out), "neck")
    one_line_error(run("edit", scan_file, "-o", out), "nothing to edit")
    one_line_error(run("fit", scan_file, "-o", out, "--model", tmp_path / "none.safetensors"),
                   "none.safetensors")
    assert not out.exists()
