"""Anny <-> template correspondence (tailorme.population.correspondence).

The registration is cached in ~/.cache/tailorme (not the per-session test cache), so that it is
computed once per machine (about a minute on 2 cores, plus Anny's own one-time model build).
"""

import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pytest

anny = pytest.importorskip("anny")
torch = pytest.importorskip("torch")

from tailorme.mesh.nricp import flipped  # noqa: E402
from tailorme.population import correspondence as C  # noqa: E402

CACHE = Path.home() / ".cache" / "tailorme"
SEX = "male"


@pytest.fixture(scope="session")
def corr(template):
    return C.correspondence(template, SEX, cache_dir=CACHE)


def _anny(corr, **phen):
    model = C.anny_model()
    p = dict(corr.phenotype, **phen)
    with torch.no_grad():
        return C.posed(model, p, corr.pose_tensor())[0].numpy().astype(np.float64)


def test_frames_round_trip_and_handedness():
    x = np.random.default_rng(0).normal(size=(5, 3))
    assert np.allclose(C.template_to_anny(C.anny_to_template(x)), x)
    assert np.allclose(C.anny_to_template(np.array([0, -1.0, 0])), [0, 0, 1])  # facing
    assert np.allclose(C.anny_to_template(np.array([0, 0, 1.0])), [0, 1, 0])  # up
    assert np.linalg.det(C._FRAME) == pytest.approx(1.0)
    t = torch.as_tensor(x)
    assert torch.allclose(C.anny_to_template(t), torch.as_tensor(C.anny_to_template(x)))
    # exact, batched, every dtype kept: the (x, z, -y) turn is a signed permutation
    for a in (np.random.default_rng(1).normal(size=(4, 7, 3)), np.arange(12).reshape(4, 3),
              np.float32([[0.0, -0.0, 2.5]])):
        turned = C.anny_to_template(a)
        assert turned.dtype == a.dtype and turned.shape == a.shape
        assert np.array_equal(turned, np.stack([a[..., 0], a[..., 2], -a[..., 1]], axis=-1))
        assert np.array_equal(C.template_to_anny(turned), a)


def test_reference_phenotype_is_adult_and_template_tall(template):
    for sex, g in (("male", 0.0), ("female", 1.0)):
        p = C.reference_phenotype(sex)
        assert p["gender"] == g and p["age"] == pytest.approx(0.8)
        assert 0.0 < p["height"] < 1.0
    with pytest.raises(C.InvalidInputError):
        C.reference_phenotype("other")


def test_correspondence_arrays(corr, template):
    n = template.n_skin
    assert corr.face_ids.shape == (n,) and corr.barycentrics.shape == (n, 3)
    assert corr.offsets.shape == (n,) and corr.pose.shape == (104, 4, 4)
    assert np.allclose(corr.barycentrics.sum(1), 1.0)
    assert corr.face_ids.min() >= 0 and corr.face_ids.max() < len(C._parts(C.anny_model())["faces"])
    assert template.derived(("anny_corr", SEX), lambda: None) is corr


def test_reference_reproduces_registered_shape(corr, template):
    skin = C.to_template(corr, _anny(corr), placement=False)
    d = np.linalg.norm(skin - corr.registered, axis=1)
    assert d.mean() < 1e-3 and np.percentile(d, 99) < 1e-4
    # with placement the reference lands where the (height-scaled) template mean is
    placed = C.to_template(corr, _anny(corr))
    mean = corr.scale * (template.mean_skin - corr.origin) + corr.origin
    d = np.linalg.norm(placed - mean, axis=1) * 1e3
    assert d.mean() == pytest.approx(corr.residuals["registered_vs_mean"]["mean"], rel=1e-3)
    assert abs(placed[:, 1].min() - mean[:, 1].min()) < 0.02


def test_residuals_within_bounds(corr):
    r = corr.residuals
    assert r["template_to_anny"]["mean"] < 0.3 and r["template_to_anny"]["p95"] < 1.0
    assert r["anny_to_template"]["mean"] < 1.0 and r["anny_to_template"]["p95"] < 4.0
    assert r["max_abs_offset_unmasked_mm"] < 20.0
    assert r["flipped_vs_mean"] <= 10
    assert r["mapped_vs_registered"]["mean"] < 0.1


def test_other_phenotype_is_clean(corr, template):
    ref = C.anny_skins(template, SEX, cache_dir=CACHE)[0].astype(np.float64)
    big = C.anny_skins(template, SEX, {"height": [0.6], "weight": [0.85]}, cache_dir=CACHE)[0]
    big = big.astype(np.float64)
    F = template.skin_faces
    assert np.isfinite(big).all()
    # watertight: the template topology is closed and no triangle degenerates
    e = np.sort(F[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    assert (np.unique(e, axis=0, return_counts=True)[1] == 2).all()
    a, b, c = big[F[:, 0]], big[F[:, 1]], big[F[:, 2]]
    area = np.linalg.norm(np.cross(b - a, c - a), axis=1)
    assert area.min() > 0
    assert flipped(big, ref, F).mean() < 1e-3
    assert np.ptp(big[:, 1]) > np.ptp(ref[:, 1]) + 0.1  # taller


def test_mapping_report_volume_and_height(corr, template):
    for body in C.mapping_report(template, corr):
        assert body["flipped_vs_reference"] < 0.001 * len(template.skin_faces)
        assert abs(body["volume_ratio"] - 1.0) < 0.01
        assert abs(body["height_skin"] - body["height_anny"]) < 0.01
        assert body["quality_median"] > 0.7


def test_height_tracks_anny(corr, template):
    heights = np.array([0.15, 0.35, 0.7])
    skins = C.anny_skins(template, SEX, {"height": heights}, cache_dir=CACHE)
    model = C.anny_model()
    with torch.no_grad():
        V = C.posed(model, dict(corr.phenotype, height=heights), corr.pose_tensor(3), batch=3)
    body = C._parts(model)["body_v"]
    anny_h = (V[:, body, 2].max(1).values - V[:, body, 2].min(1).values).numpy()
    assert np.abs(np.ptp(skins[..., 1], axis=1) - anny_h).max() < 0.01


def test_mapping_is_fast(corr):
    model = C.anny_model()
    with torch.no_grad():
        V = C.posed(model, corr.phenotype, corr.pose_tensor(32), batch=32)
    C.to_template(corr, V[:1])  # compile / load the kernel
    best = np.inf
    for _ in range(3):
        t = time.perf_counter()
        out = C.to_template(corr, V)
        best = min(best, time.perf_counter() - t)
    assert out.shape == (32, 23752, 3) and isinstance(out, torch.Tensor)
    assert best < 1.0


def test_torch_and_numpy_agree(corr):
    V = _anny(corr)
    out_t = C.to_template(corr, torch.as_tensor(V, dtype=torch.float32)[None])
    out_n = C.to_template(corr, V)
    assert isinstance(out_t, torch.Tensor) and out_t.dtype == torch.float32
    assert out_t.shape == (1, 23752, 3) and out_n.shape == (23752, 3)
    assert np.abs(out_t[0].numpy() - out_n).max() < 1e-5


def test_bad_input_is_a_clear_error(corr, template):
    with pytest.raises(C.InvalidInputError):
        C.to_template(corr, np.zeros((2, 100, 3)))
    with pytest.raises(C.InvalidInputError):
        C.anny_skins(template, SEX, {"heigth": [0.5]}, cache_dir=CACHE)
    with pytest.raises(C.InvalidInputError):
        C.correspondence(template, "robot")


@pytest.mark.parametrize("damage", ["garbage", "truncated", "wrong_shape"])
def test_corrupt_cache_is_recomputed(corr, template, tmp_path, monkeypatch, damage):
    path = C.correspondence_path(template, SEX, tmp_path)
    C._save(corr, path)
    if damage == "garbage":
        path.write_bytes(b"not an npz file")
    elif damage == "truncated":
        path.write_bytes(path.read_bytes()[:1000])
    else:
        z = dict(np.load(path, allow_pickle=False))
        z["offsets"] = z["offsets"][:10]
        with open(path, "wb") as fh:
            np.savez(fh, **z)
    calls = []
    monkeypatch.setattr(C, "_register", lambda t, s, verbose=False: calls.append(s) or corr)
    saved = template.forget(("anny_corr", SEX))
    try:
        with warnings.catch_warnings(record=True) as w:
            warnings.simplefilter("always")
            got = C.correspondence(template, SEX, cache_dir=tmp_path)
        assert calls == [SEX] and got is corr
        assert any("unreadable" in str(x.message) for x in w)
        template.forget(("anny_corr", SEX))
        again = C.correspondence(template, SEX, cache_dir=tmp_path)  # rewritten, loads
        assert np.array_equal(again.face_ids, corr.face_ids) and calls == [SEX]
    finally:
        template.forget(("anny_corr", SEX))
        template.derived(("anny_corr", SEX), lambda: saved)


@pytest.mark.slow
def test_local_changes_map(corr, template):
    skins = C.anny_skins(template, SEX, {"weight": [0.5, 0.5]},
                         local_changes={"measure-waist-circ-incr": [0.0, 1.0]}, cache_dir=CACHE)
    assert skins.shape == (2, 23752, 3)
    assert np.linalg.norm(skins[1] - skins[0], axis=1).max() > 0.005


def test_rest_model_is_the_forward_pass_rest_shape():
    """rest_model skips posing and skinning; its rest vertices and bone poses are the
    forward pass's, bit for bit, with phenotypes and local changes batched."""
    model = C.anny_model(local_changes="default", skinning="lbs")
    phen = {"gender": [0.0, 1.0, 0.3], "weight": [0.2, 0.9, 0.5], "height": 0.6}
    local = {"measure-waist-circ-incr": [0.0, 0.7, -0.4], "hip-waist-up": 0.3}
    with torch.no_grad():
        out = C.posed(model, phen, None, local, batch=3, outputs=True)
        v, bp = C.rest_model(model, phen, local, batch=3)
    assert v.shape == (3, C.N_ANNY, 3) and bp.shape == (3, 104, 4, 4)
    assert torch.equal(v, out["rest_vertices"]) and torch.equal(bp, out["rest_bone_poses"])
    assert (v[1] - v[0]).abs().max() > 0.01     # the rows differ: the batch is not broadcast
    with pytest.raises(C.InvalidInputError, match="unknown Anny phenotype"):
        C.rest_model(model, {"wieght": 0.5})
    # the view of a few vertices: those rest vertices (float rounding of the shorter blend),
    # the same bone poses, and the model itself untouched
    ids = np.array([5, 17, 4000, 13717, 17])
    sv, sbp = C.rest_model(C.vertex_subset(model, ids), phen, local, batch=3)
    assert sv.shape == (3, 5, 3) and torch.allclose(sv, v[:, ids], atol=1e-6, rtol=0)
    assert torch.equal(sbp, bp)
    assert torch.equal(C.rest_model(model, phen, local, batch=3)[0], v)


@pytest.mark.parametrize("local_changes", ["default", "none"])
def test_blend_coefficients_are_annys(local_changes):
    """Our blend coefficients are Anny's own (its per-label loop replaced), for phenotypes at
    their bounds and between, local changes on both sides and at zero, batched."""
    model = C.anny_model(local_changes=local_changes, skinning="lbs")
    rng = np.random.default_rng(3)
    phen = {k: np.r_[0.0, 1.0, rng.random(4)].tolist() for k in ("gender", "age", "weight")}
    phen["height"] = 0.25
    labels = list(model.local_change_labels)
    local = ({k: np.r_[0.0, -1.0, 1.0, rng.uniform(-1, 1, 3)].tolist() for k in labels[::7]}
             if labels else None)
    ph, lc = C._inputs(model, phen, local, 6)
    ours = C.blend_coefficients(model, phen, local, batch=6)
    assert torch.equal(ours, model.get_phenotype_blendshape_coefficients(**ph, local_changes=lc))
    assert ours.shape[0] == 6 and (ours[0] != ours[1]).any()


@pytest.mark.slow
def test_female_correspondence(template):
    c = C.correspondence(template, "female", cache_dir=CACHE)
    assert c.residuals["template_to_anny"]["mean"] < 0.3
    assert c.residuals["anny_to_template"]["p95"] < 4.0
    for body in C.mapping_report(template, c):
        assert body["flipped_vs_reference"] < 0.001 * len(template.skin_faces)
        assert abs(body["volume_ratio"] - 1.0) < 0.01


def _fresh(code: str) -> str:
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0, out.stderr[-1500:]
    return out.stdout.strip()


def test_anny_imports_without_the_torch_compiler():
    """A fresh process imports Anny without torch._dynamo (1.2 s of a cold pose step); roma's
    functions that dynamo would have wrapped still work, and the real torch._dynamo loads
    afterwards. Where the stand-in does not serve, Anny is imported plainly."""
    check = ("import sys, torch; roma = import_roma(); "
             "R = roma.special_procrustes(torch.randn(4, 3, 3)); "
             "assert torch.allclose(R @ R.transpose(1, 2), torch.eye(3).expand(4, 3, 3), "
             "atol=1e-5); loaded = 'torch._dynamo' in sys.modules; import torch._dynamo; "
             "assert callable(torch._dynamo.optimize); print(loaded)")
    head = "from tailorme.population.anny_import import import_anny, import_roma; "
    assert _fresh(head + "import_anny(); " + check) == "False"
    refuse = ("import tailorme.population.anny_import as ai; "
              "ai._disable = lambda *a, **k: (_ for _ in ()).throw(AttributeError('no')); ")
    assert _fresh(head + refuse + "ai.import_anny(); " + check) == "True"


def test_anny_kinematics_leave_sympy_unloaded():
    """Anny's rest model and bone transforms run in a fresh process without loading sympy
    (torch.broadcast_shapes would, 0.4 s); roma's transforms keep torch's batch shapes and
    refuse what roma refuses."""
    code = """
import sys, torch
from tailorme.population.correspondence import anny_model, rest_model
m = anny_model(local_changes="none", skinning="lbs")
v, bp = rest_model(m, {"gender": [0.0, 1.0]}, batch=2)
T, _ = m.get_bone_transforms(torch.eye(4).expand(2, m.bone_count, 4, 4).clone(), bp)
R = T[..., :3, :3]
assert T.shape == (2, m.bone_count, 4, 4) and torch.allclose(
    R @ R.transpose(-1, -2), torch.eye(3).expand_as(R), atol=1e-4)
unloaded = "sympy" not in sys.modules
import roma
for a, b in (((4, 1), (1, 5)), ((2, 3), (2, 3)), ((1,), (7,)), ((), ())):
    r = roma.Rigid(torch.eye(3).expand(*a, 3, 3), torch.zeros(*b, 3))
    assert r.batch_shape == torch.broadcast_shapes(a, b), (a, b, r.batch_shape)
for a, b in (((4, 2), (1, 5)), ((3,), (1, 3))):
    try:
        roma.Rigid(torch.eye(3).expand(*a, 3, 3), torch.zeros(*b, 3))
    except AssertionError:
        continue
    raise SystemExit(f"roma took {a} and {b}")
print(unloaded)
"""
    assert _fresh(code) == "True"
