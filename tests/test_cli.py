"""The CLI, run as a user runs it: a subprocess of the installed entry point (usage errors,
measure, demo, population, evaluate; fit / edit / sample with the shipped model: test_cli_fit.py)."""

import json
import time

import numpy as np
import pytest

from tailorme.core.io import read_mesh, write_mesh

from cli_run import one_line_error, run


# --------------------------------------------------------------------------------------------
# usage and argument errors: one line, exit 2, nothing written, before the model loads


@pytest.fixture(scope="module")
def mean_file(tmp_path_factory, template, mean):
    d = tmp_path_factory.mktemp("mean")
    (d / "afile").write_text("x")
    return write_mesh(d / "mean.ply", mean.skin, template.skin_faces)


BAD = [  # (arguments; "{scan}", "{out}", "{file}", "{dir}" filled in), words of the line
    ([], ["missing command", "fit", "sample"]),
    (["measure"], ["measure", "Missing argument"]),
    (["measure", "{scan}", "--bogus"], ["No such option: --bogus"]),
    (["fitt"], ["No such command 'fitt'"]),
    (["population"], ["missing command", "build"]),
    (["sample", "-o", "{out}", "--n", "abc"], ["--n", "int"]),
    (["sample", "-o", "{out}", "--n", "0"], ["--n must be between 1 and 100000, got 0"]),
    (["sample", "-o", "{out}", "--n", "-1"], ["--n must be between 1 and 100000"]),
    (["sample", "-o", "{out}", "--scale", "nan"], ["--scale"]),
    (["fit", "{dir}/missing.ply", "-o", "{out}"], ["missing.ply"]),
    (["fit", "{scan}", "-o", "{file}"], ["afile", "not a folder"]),
    (["fit", "{scan}", "-o", "{file}/sub"], ["afile is a file"]),
    (["fit", "{scan}", "-o", "{out}", "--json", "{dir}"], ["--json", "is a folder"]),
    (["fit", "{scan}", "-o", "{out}", "--sex", "other"], ["--sex", "other", "auto"]),
    (["fit", "{scan}", "-o", "{out}", "--sex", "auto", "--model", "{dir}/m.safetensors"],
     ["--sex auto", "--model"]),
    (["measure", "{scan}", "--sex", "auto"], ["--sex", "auto"]),
    (["edit", "{scan}", "-o", "{out}", "--sex", "auto", "--waist", "-2"],
     ["waist change -2 m is outside"]),
    (["fit", "{scan}", "-o", "{out}", "--method", "lbfgs"], ["lbfgs"]),
    (["fit", "{scan}", "-o", "{out}", "--format", "stl"], ["stl"]),
    (["fit", "{scan}", "-o", "{out}", "--model", "{dir}/none.safetensors"],
     ["none.safetensors"]),
    (["edit", "{scan}", "-o", "{out}"], ["nothing to edit"]),
    (["edit", "{scan}", "-o", "{out}", "--waist", "-2"],
     ["waist change -2 m is outside", "SD", "metres"]),
    (["edit", "{scan}", "-o", "{out}", "--arm-length", "5"], ["arm_length change 5 m"]),
    (["edit", "{scan}", "-o", "{out}", "--target", "waist=-1"],
     ["waist target -1 m is outside", "SD"]),
    (["edit", "{scan}", "-o", "{out}", "--target", "neck=0.4"], ["neck"]),
    (["edit", "{scan}", "-o", "{out}", "--latent", "999=1"], ["out of range 0..102"]),
    (["edit", "{scan}", "-o", "{out}", "--latent", "3=1e30"], ["latent 3 = 1e+30 is outside"]),
    (["edit", "{scan}", "-o", "{out}", "--latent", "x=1"], ["INDEX=VALUE"]),
    (["edit", "{scan}", "-o", "{out}", "--waist", "abc"], ["--waist"]),
    (["edit", "{scan}", "-o", "{out}", "--hold", "some"], ["hold policy"]),
    (["fit", "{scan}", "-o", "{out}", "--pose", "sitting"], ["--pose", "standing, keep"]),
    # root may write anywhere by the permission bits; /proc still takes no file
    (["fit", "{scan}", "-o", "/proc/tailorme-out"], ["cannot write in /proc"]),
    (["fit", "{scan}", "-o", "{out}", "--json", "/proc/tailorme.json"], ["cannot write in /proc"]),
    (["edit", "{scan}", "-o", "{out}", "--waist", "-0.01", "--pose", "x"], ["--pose"]),
]


@pytest.mark.parametrize("args, words", BAD, ids=[" ".join(a) or "no-args" for a, _ in BAD])
def test_bad_arguments_are_one_line_before_any_work(tmp_path, mean_file, args, words):
    fill = {"scan": str(mean_file), "out": str(tmp_path / "o"), "file": str(mean_file.parent /
            "afile"), "dir": str(tmp_path)}
    argv = [a.format(**fill) for a in args]
    if args[:1] in (["fit"], ["edit"], ["sample"]) and "--json" not in args:
        argv += ["--json", str(tmp_path / "s.json")]  # a summary must not be written either
    t0 = time.perf_counter()
    res = run(*argv)
    wall = time.perf_counter() - t0
    one_line_error(res, *words)
    assert sorted(p.name for p in tmp_path.iterdir()) == []  # nothing written
    assert wall < 10.0, wall  # refused before the model loads (loading takes 10-30 s)


def test_debug_shows_the_traceback(tmp_path):
    res = run("measure", tmp_path / "missing.obj", env={"TAILORME_DEBUG": "1"})
    assert res.returncode == 2 and "Traceback" in res.stderr
    assert res.stderr.strip().splitlines()[-1].startswith("tailorme: error:")
    res = run("--debug", "measure", tmp_path / "missing.obj")
    assert res.returncode == 2 and "Traceback" in res.stderr


def test_python_dash_m_is_the_same_cli():
    import subprocess
    import sys

    res = subprocess.run([sys.executable, "-m", "tailorme", "fitt"], capture_output=True,
                         text=True, timeout=60)
    lines = res.stderr.strip().splitlines()
    assert res.returncode == 2 and len(lines) == 1, res.stderr
    assert lines[0].startswith("tailorme: error: No such command 'fitt'"), res.stderr


def test_os_error_is_one_line(mean_file):
    """The file system refusing a write (here /proc) is one line, not a traceback."""
    res = run("measure", mean_file, "--json", "/proc/tailorme-test.json")
    one_line_error(res)


def test_interrupt_inside_a_compiled_kernel_is_an_interruption(capsys):
    """Ctrl-C landing in a numba dispatcher surfaces as SystemError caused by the interrupt
    (CI saw 'internal error: SystemError: CPUDispatcher(...)'); it is exit 130, one line."""
    from tailorme.app.runner import report

    def kernel():
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt as exc:
            raise SystemError("returned a result with an exception set") from exc

    for exc, stopped in [(None, False), (RuntimeError("x"), True)]:
        try:
            if exc is None:
                kernel()
            raise exc
        except BaseException as caught:  # noqa: BLE001
            assert report(caught, debug=False, stopped=stopped) == 130
        assert capsys.readouterr().err.strip().splitlines() == ["tailorme: interrupted"]
    assert report(RuntimeError("boom"), debug=False) == 1
    assert "internal error: RuntimeError: boom" in capsys.readouterr().err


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
    res = run("measure", bad, "--json", tmp_path / "m.json", "--no-register")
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
    one_line_error(run("demo", "-o", tmp_path / "d", "--transfer", "--format", "glb"), "glb")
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


def test_an_edit_request_needs_one_model_that_takes_it():
    """``--sex auto`` checks an edit before the fit against both models: a waist target only
    the female population reaches passes (the pick checks it again), one neither does not."""
    from tailorme.shape.card import check_request_any as check_request
    from tailorme.errors import InvalidInputError
    from tailorme.shape.card import ModelCard
    from tailorme.shape.edit import EditRequest

    female, male = ModelCard.read("female"), ModelCard.read("male")
    slim = EditRequest(targets={"waist": 0.35})
    with pytest.raises(InvalidInputError, match="male model's population"):
        male.check_request(slim)
    check_request([female, male], slim)
    check_request([male, female], slim)
    with pytest.raises(InvalidInputError, match="waist target 0.1 m"):
        check_request([female, male], EditRequest(targets={"waist": 0.1}))
