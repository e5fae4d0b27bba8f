"""``tailorme report`` (issue 13): the quick report run as a user runs it, its numbers against a
direct computation on the same population, its page opened in headless Chromium (the page
loads, every image is present, every table cell equals the JSON), the ablation switches, and
bad arguments as one line."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch

from cli_run import one_line_error, run
from tailorme.core.template import N_WRAP
from tailorme.report.build import QUICK_SEED, QUICK_SUBJECTS
from tailorme.report.experiments import PAPER, QUICK
from tailorme.report.page import PAPER_ROW, TABLES, cell_text, value


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("report")
    # --out=PATH: the absolute path inside a token must not reach the report either
    res = run("report", "--quick", "--sex", "female", f"--out={out}", timeout=900)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip().endswith("report.html")
    return out, json.loads((out / "report.json").read_text())


def test_quick_report_has_every_row_and_file(quick):
    out, doc = quick
    assert doc["quick"] is True and set(doc["sexes"]) == {"female"}
    res = doc["sexes"]["female"]
    rows = res["rows"]
    assert list(rows) == ["tailorme", "surface_pca_k4", "surface_pca_k8", "linear_factor"]
    assert res["paper"] == PAPER["female"]
    for key in ("ae_skin_mae_mm", "fit_wrap_mae_mm", "edit_error_mm", "n_parameters",
                "decode_ms", "arm_edit_motion_mm"):
        assert all(value(r, key) is not None for r in rows.values()), key
    # decoupled models swap; a surface PCA has nothing to swap
    assert rows["tailorme"]["swap_wrap_mae_mm"] > 0
    assert rows["surface_pca_k8"]["swap_wrap_mae_mm"] is None
    # the factor model's wrap never depends on its tissue code
    lf = rows["linear_factor"]
    assert lf["tissue_ratio_worst"] == 0.0
    assert lf["swap_wrap_mae_mm"] == pytest.approx(lf["recon_wrap_mae_mm"], abs=1e-9)
    # the network's region weights keep the legs still in the arm edit; without them not
    t = rows["tailorme"]
    assert t["arm_edit_motion_mm"]["legs"] < 0.05 < t["arm_edit_motion_global_mm"]["legs"]
    assert t["arm_edit_motion_mm"]["arms"] > 10
    assert max(t["edit_error_mm"].values()) < 2.0
    assert t["n_parameters"] == pytest.approx(2.1e6, rel=0.05)
    # the quick population is not the shipped model's (seed 0): none of its test subjects
    # was trained on, and every model's fit columns use the same subjects
    assert t["n_test_seen_in_training"] == 0
    assert {r["n_fit"] for r in rows.values()} == {QUICK.n_fits}
    assert t["edit_direction"] == "injected" and lf["edit_direction"] == "regression"
    for path in res["images"].values():
        assert (out / path).stat().st_size > 10_000
    md = (out / "report.md").read_text()
    assert "| paper (published) |" in md and "/tmp" not in md
    assert "/tmp" not in (out / "report.json").read_text()
    assert doc["commands"][1].startswith("tailorme report --quick")
    assert "--out=" + out.name in doc["commands"][1]


def test_quick_numbers_match_a_direct_computation(quick, template):
    """The report's AE, fit-from-skin and PCA figures recomputed here by hand."""
    from tailorme.learn.data import subject_arrays
    from tailorme.population.anny import PopulationConfig, recipe_population
    from tailorme.shape.model import TailorMe

    _, doc = quick
    rows = doc["sexes"]["female"]["rows"]
    recipe = PopulationConfig(sex="female", n=QUICK_SUBJECTS, seed=QUICK_SEED).recipe(template)
    pop = recipe_population(template, recipe, ("train", "test"))   # the report's, cached
    xtr, mtr = subject_arrays(pop.split("train"), template)
    xte, mte = subject_arrays(pop.split("test"), template)
    model = TailorMe.load("female", template)
    with torch.no_grad():
        rec = model.net(torch.from_numpy(xte.astype(np.float32)),
                        torch.from_numpy(mte.astype(np.float32)))[0].double().numpy()
    err = np.abs(rec - xte) * 1000.0
    assert rows["tailorme"]["ae_skin_mae_mm"] == pytest.approx(err[:, N_WRAP:].mean(), rel=1e-5)
    assert rows["tailorme"]["ae_wrap_mae_mm"] == pytest.approx(err[:, :N_WRAP].mean(), rel=1e-5)
    vert = np.linalg.norm(rec - xte, axis=2).mean(0)[N_WRAP:] * 1000.0
    assert rows["tailorme"]["ae_max_skin_vertex_error_mm"] == pytest.approx(vert.max(), rel=1e-5)

    skins, wraps = xte[:, N_WRAP:], xte[:, :N_WRAP]
    skin_tr, wrap_tr = xtr[:, N_WRAP:], xtr[:, :N_WRAP]
    # PCA by hand: centred SVD, projection, least squares from the skin's coefficients
    mean = skin_tr.reshape(len(skin_tr), -1).mean(0)
    _, _, vt = np.linalg.svd(skin_tr.reshape(len(skin_tr), -1) - mean, full_matrices=False)
    b = vt[:8]
    proj = mean + (skins.reshape(len(skins), -1) - mean) @ b.T @ b
    assert rows["surface_pca_k8"]["ae_skin_mae_mm"] == pytest.approx(
        1000.0 * np.abs(proj - skins.reshape(len(skins), -1)).mean(), rel=1e-6)
    # the wrap from the skin: ridge regression (1e-6 n, intercept free) from the standardised
    # skin coefficients onto a wrap PCA of 8 components, on the first n_fit test subjects
    n = QUICK.n_fits
    z_tr = (skin_tr.reshape(len(skin_tr), -1) - mean) @ b.T
    sd = np.sqrt(np.linalg.svd(skin_tr.reshape(len(skin_tr), -1) - mean,
                               compute_uv=False)[:8] ** 2 / (len(skin_tr) - 1))
    wmean = wrap_tr.reshape(len(wrap_tr), -1).mean(0)
    _, _, wvt = np.linalg.svd(wrap_tr.reshape(len(wrap_tr), -1) - wmean, full_matrices=False)
    wb = wvt[:8]
    a = np.c_[z_tr / sd, np.ones(len(z_tr))]
    reg = 1e-6 * len(z_tr) * np.eye(9)
    reg[-1, -1] = 0.0
    w = np.linalg.solve(a.T @ a + reg, a.T @ ((wrap_tr.reshape(len(wrap_tr), -1) - wmean) @ wb.T))
    z_te = (skins[:n].reshape(n, -1) - mean) @ b.T
    wr = wmean + np.c_[z_te / sd, np.ones(n)] @ w @ wb
    assert rows["surface_pca_k8"]["fit_wrap_mae_mm"] == pytest.approx(
        1000.0 * np.abs(wr - wraps[:n].reshape(n, -1)).mean(), rel=1e-6)

    # the PCA's arm edit: the measurements -> coefficients map times -38 mm, on the legs
    from tailorme.shape.edit import leg_skin_vertices

    fm = np.linalg.lstsq(np.c_[mtr, np.ones(len(mtr))], z_tr, rcond=None)[0]
    change = (-0.038 * fm[1] @ b).reshape(-1, 3)               # arm_length: column 1
    legs = leg_skin_vertices(template)
    assert rows["surface_pca_k8"]["arm_edit_motion_mm"]["legs"] == pytest.approx(
        1000.0 * np.linalg.norm(change[legs], axis=1).mean(), rel=1e-6)
    # ... and its waist edit error, measured by hand on the smoothed edited skins
    from tailorme.core.measure import measure_batch
    from tailorme.shape.post import smooth_skin

    ne = QUICK.n_edits
    dwaist = (-0.05 * fm[4] @ b).reshape(-1, 3)                # waist: column 4

    def waist(s_):
        s_ = np.stack([smooth_skin(x, template) for x in s_])
        return measure_batch(skins=s_, template=template)["waist"]

    got = waist(skins[:ne] + dwaist) - waist(skins[:ne])
    assert rows["surface_pca_k8"]["edit_error_mm"]["waist"] == pytest.approx(
        1000.0 * np.abs(got + 0.05).mean(), rel=1e-4, abs=1e-3)


def test_page_in_chromium_matches_the_json(quick):
    path = shutil.which("chromium") or shutil.which("chromium-browser")
    if path is None:
        pytest.skip("headless Chromium not installed (apt-get install chromium)")
    pytest.importorskip("playwright", reason="playwright not installed (dev extra)")
    from playwright.sync_api import sync_playwright

    out, doc = quick
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=path, headless=True)
        try:
            page = browser.new_page()
            page.goto((out / "report.html").as_uri())
            assert page.title() == doc["title"]
            imgs = page.eval_on_selector_all(
                "img", "els => els.map(e => [e.complete, e.naturalWidth, e.alt])")
            cells = page.eval_on_selector_all(
                "td[data-key]", "els => els.map(e => [e.dataset.sex, e.dataset.row, "
                "e.dataset.key, e.textContent])")
        finally:
            browser.close()
    want = sum(len(s["images"]) for s in doc["sexes"].values())
    assert len(imgs) == want and all(c and w > 100 for c, w, _ in imgs), imgs
    digits = {k: d for _, _, cols in TABLES for k, _, d in cols}
    n_rows = sum(len(s["rows"]) + 1 for s in doc["sexes"].values())
    assert len(cells) == n_rows * len(digits)
    for sex, row, key, text in cells:
        res = doc["sexes"][sex]
        r = res["paper"] if row == PAPER_ROW else res["rows"][row]
        assert text == cell_text(value(r, key), digits[key]), (sex, row, key)


def test_ablation_switches(template):
    """No measurement injection: the decoder ignores the code's measurement entries (and the
    flag survives the checkpoint's JSON); beta = 0 is a valid run; the editor refuses the
    injected direction for such a model."""
    from tailorme.errors import InvalidInputError
    from tailorme.learn import hierarchy as H
    from tailorme.learn.checkpoint import Checkpoint
    from tailorme.learn.network import ModelConfig, TailorMeNet
    from tailorme.learn.train import TrainConfig
    from tailorme.shape.edit import EditConfig, EditRequest, Editor
    from tailorme.shape.model import TailorMe

    h = H.hierarchy(template)
    torch.manual_seed(0)
    c = torch.randn(2, 103)
    c2 = c.clone()
    c2[:, 48:51] += 3.0
    c2[:, 99:] += 3.0
    nets = {inj: TailorMeNet(h, ModelConfig(inject_measurements=inj)) for inj in (True, False)}
    with torch.no_grad():
        assert (nets[True].decode(c) - nets[True].decode(c2)).abs().max() > 1e-4
        assert torch.equal(nets[False].decode(c), nets[False].decode(c2))
    assert ModelConfig.from_json(nets[False].config.to_json()).inject_measurements is False
    assert "inject" not in nets[True].config.to_json()      # older checkpoints' JSON unchanged
    assert TrainConfig(beta=0.0).resolved().beta == 0.0
    with pytest.raises(InvalidInputError, match="beta"):
        TrainConfig(beta=-1.0).resolved()
    model = TailorMe(template, Checkpoint(nets[False].eval()))
    ed = Editor(model)     # a pipeline builds one: fitting and sampling need no edit
    with pytest.raises(InvalidInputError, match="conditional"):
        ed(np.zeros(103), EditRequest(changes={"waist": -0.01}))
    d = Editor(model, EditConfig(direction="conditional")).directions()
    assert d.shape == (7, 103)


@pytest.mark.parametrize("args,words", [
    ((), ["--out"]),
    (("--out", "{tmp}/r", "--model", "female"), ["SEX:NAME=PATH"]),
    (("--out", "{tmp}/r", "--model", "female:x={tmp}/missing.safetensors"), ["no such"]),
    (("--out", "{tmp}/r", "--model", "robot:x={tmp}/f"), ["female or male"]),
    (("--out", "{tmp}/r", "--sex", "female", "--model", "male:x={tmp}/f"), ["not among"]),
    (("--out", "{tmp}/r", "--population", "female={tmp}"), ["population.json"]),
    (("--out", "{tmp}/file"), ["not a folder"]),
    (("--out", "{tmp}/r", "--no-shipped"), ["--no-shipped needs --model"]),
    (("--out", "{tmp}/r", "--model", "female:x={tmp}/f"), ["checkpoint"]),
    (("--out", "{tmp}/r", "--model", "female:linear_factor={tmp}/f"), ["taken"]),
    (("--out", "{tmp}/r", "--quikc"), ["--quikc"]),
])
def test_bad_arguments_are_one_line(tmp_path, args, words):
    (tmp_path / "file").write_text("x")
    (tmp_path / "f").write_text("x")
    res = run("report", *[a.format(tmp=tmp_path) for a in args], timeout=120)
    one_line_error(res, *words)
