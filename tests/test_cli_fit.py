"""The CLI's fit / edit / sample with the shipped model, run as a user runs it (a subprocess
of the installed entry point); usage errors and the other commands: test_cli.py."""

import json
from pathlib import Path
import signal
import subprocess
import time

import numpy as np
import pytest

from tailorme.core.io import read_mesh, write_mesh

from cli_run import CLI, one_line_error, run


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
    # --pose standing (the default): a body already standing that fits within 5 mm as it
    # stands skips the pose step (the posed case: test_inference, test_register)
    assert doc["pose"]["chosen"] == "keep" and "within 5 mm" in doc["pose"]["skipped"]
    assert doc["pose"]["fit_error_outside_e_mm"]["keep"] == doc["fit_error_mm"]["outside_e"] <= 5.0
    assert "pose" not in doc["seconds_by_step"]
    err = doc["fit_error_mm"]
    assert set(err) == {"all", "outside_e", "torso", "arms", "legs"} and err["outside_e"] < 5.0
    q = doc["quality"]
    assert q["passed"] and q["thresholds"]["fit_error_outside_e_mm"] == 10.0
    assert doc["input"]["path"] == "scan.ply" and len(doc["input"]["transform"]) == 4
    names = sorted(p.name for p in (tmp_path / "o").iterdir())
    assert names == ["fit_bones.glb", "fit_skin.glb", "fit_wrap.glb"]


def test_edit_command_meets_the_request(tmp_path, scan_file):
    res = run("edit", scan_file, "--arm-length", "-0.038", "--target", "waist=0.75",
              "-o", tmp_path / "o", "--json", tmp_path / "e.json", "--method", "paper",
              "--pose", "keep")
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
    assert doc["quality"] == {"passed": True, "failed": 0}
    assert (tmp_path / "s" / "sample0001_skin.ply").is_file()
    # each body has its own summary beside its meshes, the one the summary holds
    one = json.loads((tmp_path / "s" / "sample0001.json").read_text())
    assert one == doc["people"][1] and one["files"] == ["sample0001_skin.ply",
                                                        "sample0001_wrap.ply"]
    assert len(one["latent"]) == 103 and one["quality"]["passed"]


def test_sample_interrupted_keeps_the_bodies_written(tmp_path):
    """Ctrl-C (SIGINT) stops at once: exit 130, one line, every body written so far valid.
    The command starts with SIGINT's default action, as from a terminal (a suite started in
    the background by a shell inherits it ignored, and so would the command)."""
    out = tmp_path / "s"
    p = subprocess.Popen([*CLI, "sample", "--n", "50", "-o", str(out), "--no-bones",
                          "--format", "ply", "--json", str(tmp_path / "s.json")],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        t0 = time.monotonic()
        while not (out / "sample0000.json").exists():
            assert p.poll() is None and time.monotonic() - t0 < 240, p.stderr.read()
            time.sleep(0.05)
        time.sleep(0.5)  # in the middle of the next body
        t = time.monotonic()
        p.send_signal(signal.SIGINT)
        _, err = p.communicate(timeout=10)
        assert time.monotonic() - t < 2.0
    finally:
        p.kill()
    assert p.returncode == 130 and err.strip().splitlines() == ["tailorme: interrupted"], err
    assert not (tmp_path / "s.json").exists()  # the summary is written at the end only
    names = sorted(q.name for q in out.iterdir())
    assert not [n for n in names if n.startswith(".")]  # no temporary file left
    bodies = [n[:-5] for n in names if n.endswith(".json")]
    assert bodies and bodies[0] == "sample0000"
    for b in bodies:
        doc = json.loads((out / f"{b}.json").read_text())
        for f in doc["files"]:
            assert read_mesh(out / f).vertices.shape[0] in (23752, 13391)


def test_quality_gate_exit_3_unless_allowed(tmp_path, template, scan_file):
    """A scan far from the model (25 % wider) is written, warned about and exits 3."""
    wide = read_mesh(scan_file).vertices * [1.25, 1.0, 1.25]
    path = write_mesh(tmp_path / "wide.ply", wide, template.skin_faces)
    res = run("fit", path, "-o", tmp_path / "o", "--json", tmp_path / "f.json",
              "--format", "ply", "--pose", "keep")
    assert res.returncode == 3, res.stderr
    warn = [ln for ln in res.stderr.splitlines() if ln.startswith("tailorme: warning:")]
    assert len(warn) == 1 and "mm exceeds 10 mm" in warn[0] and "exit code 3" in warn[0]
    doc = json.loads((tmp_path / "f.json").read_text())
    assert doc["quality"]["passed"] is False
    assert doc["quality"]["figures"]["fit_error_outside_e_mm"] > 10.0
    assert (tmp_path / "o" / "fit_wrap.ply").is_file()  # written all the same


def test_allow_poor_fit_keeps_the_warning_and_exits_0(capsys):
    """--allow-poor-fit: the gate's decision, the same for fit, edit and sample (one fit of
    the wide scan above is enough to show the CLI reaches it)."""
    from tailorme.app.cli import quality_gate

    problems = ["fit error outside E 14.2 mm exceeds 10 mm", "2 crossings"]
    assert quality_gate(problems, allow_poor=True) == 0
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == 2 and all(ln.startswith("tailorme: warning: ") for ln in lines)
    assert "exit code 3" not in lines[-1]
    assert quality_gate(problems, allow_poor=False) == 3
    assert "exit code 3; --allow-poor-fit accepts" in capsys.readouterr().err.splitlines()[-1]
    assert quality_gate([], allow_poor=False) == 0 and capsys.readouterr().err == ""


def test_fit_and_edit_bad_inputs_exit_2_and_write_nothing(tmp_path, template, mean, scan_file):
    out = tmp_path / "o"
    short = write_mesh(tmp_path / "short.off", mean.skin[:-2], np.zeros((0, 3), dtype=int))
    one_line_error(run("fit", short, "-o", out, "--no-register"), "23750", "23752")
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


def test_fit_a_folder_as_a_batch(tmp_path, scan_file, template):
    """A folder (and a file named beside it) through one call: one pipeline, one line and one
    folder per scan, a refused file named and skipped, exit 2, and a summary of every file."""
    from tailorme.shape.model import TailorMe

    folder = tmp_path / "scans"
    folder.mkdir()
    m = TailorMe.load("female", template)
    write_mesh(folder / "b.ply", m.decode_layers(m.sample(1, seed=5))[0].skin, template.skin_faces)
    (folder / "broken.obj").write_text("v 0 0\n")
    (folder / "notes.txt").write_text("not a scan")  # not a mesh format: not picked up
    other = tmp_path / "elsewhere"
    other.mkdir()
    twin = write_mesh(other / "b.obj", read_mesh(scan_file).vertices, template.skin_faces)
    res = run("fit", folder, twin, "-o", tmp_path / "o", "--format", "ply")
    assert res.returncode == 2, res.stderr
    errors = [ln for ln in res.stderr.splitlines() if ln.startswith("tailorme: error:")]
    assert len(errors) == 1 and "broken.obj" in errors[0] and "Traceback" not in res.stderr
    lines = res.stdout.splitlines()
    assert [ln.split(":")[0] for ln in lines[:2]] == ["b.ply", "b.obj"]
    assert "2 of 3 scans done" in lines[-1] and "1 refused" in lines[-1]
    doc = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert doc["n_files"] == 3 and doc["n_done"] == 2 and doc["n_refused"] == 1
    assert doc["seconds_per_scan"]["median"] > 0 and doc["startup_seconds"] > 0
    rows = {r["input"].split("/")[-1]: r for r in doc["files"]}
    assert "no vertices" in rows["broken.obj"]["error"] or "coordinates" in rows["broken.obj"]["error"]
    for name, sub in (("b.ply", "b"), ("b.obj", "b_2")):  # stems repeat: b, b_2
        r = rows[name]
        assert r["output"].endswith(sub) and r["intersections"] == 0 and r["passed"]
        assert r["fit_error_mm"]["outside_e"] < 10.0
        own = json.loads((tmp_path / "o" / sub / "fit.json").read_text())
        assert own["skin_mae_mm"] == r["skin_mae_mm"] and len(own["latent"]) == 103
        assert sorted(p.name for p in (tmp_path / "o" / sub).iterdir()) == [
            "fit.json", "fit_bones.ply", "fit_skin.ply", "fit_wrap.ply"]


def test_fit_a_folder_of_women_and_men_with_sex_auto(tmp_path, template):
    """``--sex auto`` on a folder: each scan gets its own model (one line each naming it),
    the summary's rows hold the pick."""
    from tailorme.shape.model import TailorMe

    folder = tmp_path / "cohort"
    folder.mkdir()
    for sex in ("female", "male"):
        m = TailorMe.load(sex, template)
        write_mesh(folder / f"{sex}.ply", m.decode_layers(m.sample(1, seed=7))[0].skin,
                   template.skin_faces)
    res = run("fit", folder, "--sex", "auto", "-o", tmp_path / "o", "--pose", "keep")
    assert res.returncode == 0, res.stderr
    lines = dict(ln.split(": ", 1) for ln in res.stdout.splitlines()[:2])
    assert lines["female.ply"].startswith("female model (") and \
        lines["male.ply"].startswith("male model ("), lines
    doc = json.loads((tmp_path / "o" / "summary.json").read_text())
    for row in doc["files"]:
        sex = row["input"].split("/")[-1][:-4]
        assert row["sex"]["chosen"] == sex and row["passed"], row
        own = json.loads((tmp_path / "o" / sex / "fit.json").read_text())
        assert own["model"].split("/")[-1] == f"{sex}.safetensors"
    # edit: the same pick; the other model's fit is its own step of the seconds
    man = folder / "male.ply"
    res = run("edit", man, "--waist", "-0.03", "-o", tmp_path / "e", "--json",
              tmp_path / "e.json", "--pose", "keep")
    assert res.returncode == 0, res.stderr
    doc = json.loads((tmp_path / "e.json").read_text())
    steps = doc["seconds_by_step"]
    assert doc["sex"]["chosen"] == "male" and set(steps) == {"fit", "edit", "post", "other_sex"}
    assert steps["other_sex"] > 0 and abs(sum(steps.values()) - doc["seconds"]) < 1e-9
    assert abs(doc["edit_errors_mm"]["waist"]) < 2.0
    # --model without --sex: that checkpoint's own sex, one model, named in the JSON
    import tailorme

    weights = Path(tailorme.__file__).parent / "weights" / "male.safetensors"
    res = run("fit", man, "--model", weights, "-o", tmp_path / "m", "--json", tmp_path / "m.json",
              "--pose", "keep")
    assert res.returncode == 0, res.stderr
    doc = json.loads((tmp_path / "m.json").read_text())
    assert doc["sex"] == {"chosen": "male", "rule": "named (--sex or --model)"}, doc["sex"]
    assert "other_sex" not in doc["seconds_by_step"] and "model (" not in res.stderr


def test_measure_several_files_and_bad_batch_arguments(tmp_path, scan_file):
    res = run("measure", scan_file, scan_file.parent, "--json", tmp_path / "m.json")
    assert res.returncode == 0, res.stderr  # the same file twice runs once
    doc = json.loads((tmp_path / "m.json").read_text())
    assert doc["n_files"] == 1 and doc["files"][0]["measurements"]["waist"] > 0.5
    empty = tmp_path / "empty"
    empty.mkdir()
    one_line_error(run("fit", empty, "-o", tmp_path / "o"), "without scans")
    one_line_error(run("edit", scan_file, tmp_path / "missing.obj", "--waist", "-0.01",
                       "-o", tmp_path / "o"), "missing.obj", "no such file")
    one_line_error(run("measure", scan_file, empty.parent / "x.docx"), "unknown mesh format")
    assert not (tmp_path / "o").exists()
