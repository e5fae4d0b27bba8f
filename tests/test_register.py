"""Scan registration (tailorme.register, issue 12) on synthetic scans with known truth.

The Anny <-> template correspondence is read from the persistent cache (~/.cache/tailorme),
computed once per machine. Default tests: the front end on raw-style scans (units, up axis,
facing, floor), the bad inputs of ``tailorme register`` (one line, exit 2), ``--no-register``,
and one registration through the CLI. The bench's accuracy sweep and the end-to-end edit of a
raw scan are slow tests.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("anny")

from tailorme.core.io import read_mesh, write_mesh  # noqa: E402
from tailorme.errors import InvalidInputError  # noqa: E402
from tailorme.register.frontend import prepare  # noqa: E402
from tailorme.register.synthetic import synthetic_scan  # noqa: E402

from cli_run import one_line_error  # noqa: E402
from cli_run import run as run_cli  # noqa: E402

CORR_CACHE = Path.home() / ".cache" / "tailorme"
UNITS = {"m": 1.0, "cm": 100.0, "mm": 1000.0}


def run(*args, timeout=600):
    return run_cli(*args, timeout=timeout)


@pytest.fixture(scope="module", autouse=True)
def _corr_cache():
    mp = pytest.MonkeyPatch()
    mp.setenv("TAILORME_CORR_CACHE", str(CORR_CACHE))
    yield
    mp.undo()


@pytest.fixture(scope="module")
def raw_scan(template):
    """A raw-style scan: decimated to SMPL's 6,890 vertices, z up, millimetres, a floor, holes
    under the soles and in the armpits, turned and moved."""
    return synthetic_scan(template, "female", 101, topology="decimated", up="z", units="mm",
                          floor=True, holes=("soles", "armpits"))


# --------------------------------------------------------------------------------------------
# front end


@pytest.mark.parametrize("opts", [dict(topology="decimated", up="z", units="mm", floor=True),
                                  dict(topology="points", units="cm", noise_mm=2.0),
                                  dict(topology="anny", up="y", units="m", clutter=True,
                                       floor=True, holes=("soles", "crown"))])
def test_front_end_finds_units_up_facing_and_floor(template, opts):
    s = synthetic_scan(template, "male", 102, n_points=30_000, **opts)
    prep = prepare(s.vertices, s.faces)
    assert prep.report["units"] == opts["units"]
    # the canonical frame maps the scan's up to +y (within 5 degrees) and its facing to +-z
    up = prep.rotation @ np.asarray(s.info["scan_up"])
    facing = prep.rotation @ np.asarray(s.info["scan_facing"])
    assert up[1] > np.cos(np.radians(5)), up
    assert abs(facing[2]) > np.cos(np.radians(20)), facing  # its sign: checked by the fit
    assert prep.report["floor_planes_removed"] == int(opts.get("floor", False))
    assert prep.floor == opts.get("floor", False)
    # the body is kept, the floor and the clutter are not: every kept point is near the body
    clean = (s.clean * prep.scale) @ prep.rotation.T + prep.translation
    from scipy.spatial import cKDTree

    d = cKDTree(clean).query(prep.points)[0]
    assert np.percentile(d, 99) < 0.02 + 3 * opts.get("noise_mm", 0) / 1000
    assert 1.4 < prep.report["height_m"] < 2.1
    # to_scan inverts the map
    assert np.allclose(prep.to_scan(prep.points[:5]),
                       s.vertices[np.argmin(np.linalg.norm(
                           s.vertices[:, None] - prep.to_scan(prep.points[:5])[None], axis=2),
                           axis=0)], atol=1e-6 * UNITS[opts["units"]])


def _box(n=20):
    import trimesh

    b = trimesh.creation.box((0.5, 0.6, 0.45))
    v, f = trimesh.remesh.subdivide_to_size(b.vertices, b.faces, max_edge=0.02)
    return v, f


def test_front_end_refuses_non_bodies_with_one_line(template, raw_scan):
    with pytest.raises(InvalidInputError, match="standing human|too few|coincide"):
        prepare(*_box())
    s = synthetic_scan(template, "female", 103, topology="anny")
    v, f = s.vertices, s.faces
    two = np.r_[v, v + [0.8, 0.0, 0.0]], np.r_[f, f + len(v)]
    with pytest.raises(InvalidInputError, match="two bodies"):
        prepare(*two)
    upper = v[:, 1] > np.percentile(v[:, 1], 60)  # y up in metres: the top 40 %: a fragment
    keep = np.flatnonzero(upper)
    remap = np.full(len(v), -1)
    remap[keep] = np.arange(len(keep))
    ff = remap[f]
    with pytest.raises(InvalidInputError, match="fragment|standing"):
        prepare(v[keep], ff[(ff >= 0).all(1)])
    with pytest.raises(InvalidInputError, match="too few"):
        prepare(v[:100], np.zeros((0, 3), int))


# --------------------------------------------------------------------------------------------
# the CLI


def test_register_bad_inputs_one_line_exit_2(tmp_path, template):
    empty = tmp_path / "empty.ply"
    empty.write_bytes(b"")
    one_line_error(run("register", empty, "-o", tmp_path / "o.obj", "--sex", "female"),
                   "empty.ply")
    box = write_mesh(tmp_path / "box.obj", *_box())
    one_line_error(run("register", box, "-o", tmp_path / "o.obj", "--sex", "female"),
                   "box.obj")
    s = synthetic_scan(template, "male", 104, topology="decimated")
    two = write_mesh(tmp_path / "two.ply", np.r_[s.vertices, s.vertices + [0.9, 0, 0]],
                     np.r_[s.faces, s.faces + len(s.vertices)])
    one_line_error(run("register", two, "-o", tmp_path / "o.obj", "--sex", "male"),
                   "two bodies")
    one_line_error(run("register", two, "-o", tmp_path / "o.stl", "--sex", "male"), "-o")
    one_line_error(run("register", two, "-o", tmp_path / "o.obj"), "--sex")
    one = write_mesh(tmp_path / "one.ply", s.vertices, s.faces)
    res = run("fit", one, "-o", tmp_path / "fit", "--no-register")
    one_line_error(res, "6890 vertices", "--no-register")
    assert not (tmp_path / "fit").exists() and not (tmp_path / "o.obj").exists()


def test_register_cli_writes_skin_in_scan_and_json(tmp_path, template, raw_scan):
    """``tailorme register`` on a raw-style scan: two meshes in template topology, the JSON
    of what was done, and against the truth: vertex error and residuals."""
    scan = write_mesh(tmp_path / "raw_scan.ply", raw_scan.vertices, raw_scan.faces)
    out, js = tmp_path / "reg" / "body.obj", tmp_path / "reg.json"
    res = run("register", scan, "-o", out, "--sex", "female", "--json", js)
    assert res.returncode == 0, res.stderr
    doc = json.loads(js.read_text())
    assert doc["units"] == "mm" and doc["up_axis"] == "+z"
    assert np.dot(doc["facing_vector"], raw_scan.info["scan_facing"]) > np.cos(np.radians(20))
    assert doc["floor_planes_removed"] == 1
    for k in ("transform", "pose_difference_deg", "excluded_region", "residuals", "seconds"):
        assert k in doc
    assert set(doc["excluded_region"]) == {"head", "hand_l", "hand_r", "toes"}
    assert np.asarray(doc["transform"]).shape == (4, 4)
    # the body fit ran from the three best build-grid entries and kept the lowest final cost
    starts = doc["body_fit_starts"]
    assert len(starts) == 3 and len({json.dumps(s["build"]) for s in starts}) == 3
    assert [s["kept"] for s in starts].count(True) == 1
    assert next(s for s in starts if s["kept"])["cost"] == min(s["cost"] for s in starts)
    # then the knee's and the elbow's place along the limb, in passes of shrinking steps:
    # per pass its own and four moved splits, the lowest cost kept
    from tailorme.register.body_fit import SPLIT_STEPS

    # (a pass of step 0 is the fit's own refit alone)
    splits = doc["body_fit_limb_splits"]
    assert len(splits) == sum(5 if step else 1 for step in SPLIT_STEPS)
    for n_pass, step in enumerate(SPLIT_STEPS):
        one = [s for s in splits if s["pass"] == n_pass]
        assert len(one) == (5 if step else 1) and [s["kept"] for s in one].count(True) == 1
        assert next(s for s in one if s["kept"])["cost"] == min(s["cost"] for s in one)
        legs = [s["start"]["measure-upperleg-height-incr"]
                - s["start"]["measure-lowerleg-height-incr"] for s in one]
        assert np.ptp(legs) > 1.6 * step if step else len(legs) == 1
    # the arms were abducted 10-55 degrees: the fit removed a pose difference
    assert max(doc["pose_difference_deg"][k] for k in ("arm_l", "arm_r")) > 3.0
    r = doc["residuals"]
    for k in ("template_to_scan_outside_e", "scan_to_template_outside_e",
              "template_to_scan_all", "scan_to_template_all"):
        assert r[k]["mean_mm"] < 2.0 and r[k]["p95_mm"] is not None, (k, r[k])
    skin = read_mesh(out)
    in_scan = read_mesh(tmp_path / "reg" / "body_in_scan.obj")
    assert len(skin.vertices) == len(in_scan.vertices) == template.n_skin
    assert np.array_equal(skin.faces, template.skin_faces)
    # in the scan's own frame and units, against the posed truth (outside E)
    outside = ~template.excluded_mask
    err = np.linalg.norm(in_scan.vertices - raw_scan.truth_posed, axis=1)[outside] / 1000
    assert err.mean() < 0.008, err.mean()
    # the standing skin is in the model frame: +y up, feet near y = 0 like the template's
    assert abs(np.ptp(skin.vertices[:, 1]) - np.ptp(raw_scan.truth[:, 1])) < 0.01


# --------------------------------------------------------------------------------------------
# slow: accuracy over the bench's cases, the end-to-end edit of a raw scan


@pytest.mark.slow
def test_edit_raw_scan_end_to_end(tmp_path, template, raw_scan):
    """``tailorme edit raw_scan.ply --waist -0.05 -o out``: registered first (one note), the
    edit within 2 mm, no intersections."""
    scan = write_mesh(tmp_path / "raw_scan.ply", raw_scan.vertices, raw_scan.faces)
    js = tmp_path / "edit.json"
    res = run("edit", scan, "--waist", "-0.05", "-o", tmp_path / "out", "--json", js,
              timeout=1200)
    assert res.returncode == 0, res.stderr
    notes = [ln for ln in res.stderr.splitlines() if "registering it" in ln]
    assert len(notes) == 1, res.stderr
    doc = json.loads(js.read_text())
    b, a = doc["measurements_before"], doc["measurements_after"]
    assert abs(a["waist"] - b["waist"] + 0.05) < 0.002, (a["waist"], b["waist"])
    assert doc["intersections"] == 0
    assert doc["input"]["registered"] is True
    assert (tmp_path / "out" / "edit_skin.obj").exists() or any(
        p.name.endswith("_skin.obj") for p in (tmp_path / "out").iterdir())


@pytest.mark.slow
@pytest.mark.parametrize("case", ["anny_y_m", "points_noise2_z_mm", "anny_all_holes_z_cm"])
def test_bench_cases_meet_the_residual_bar(template, case):
    sys.path.insert(0, str(Path(__file__).parents[1] / "bench"))
    import register as bench

    sex, seed, opts = bench.CASES[case]
    row = bench.run_case(template, case, sex, seed, opts)
    assert row["units_ok"] and row["up_ok"]
    assert row["clean_template_to_surface_outside_e"]["mean_mm"] <= 2.0
    assert row["clean_surface_to_template_outside_e"]["mean_mm"] <= 2.0
    assert row["error_posed_outside_e"]["mean_mm"] <= 10.0


@pytest.mark.slow
@pytest.mark.parametrize("case", ["beyond60_smpl_z_mm", "obese_arms15_smpl_mm"])
def test_bodies_unlike_the_posable_body_meet_the_real_scan_bar(template, case):
    """Issue 12's bar for the held-back real scans (residuals <= 3 mm mean outside E both
    ways) on the bench's people unlike Anny: fat pads of 60 mm, the heaviest body."""
    sys.path.insert(0, str(Path(__file__).parents[1] / "bench"))
    import register as bench

    sex, seed, opts = bench.BEYOND[case]
    row = bench.run_case(template, case, sex, seed, opts)
    assert row["passed"], row
    assert row["residual_scan_to_template_outside_e"]["mean_mm"] <= 1.5
    assert row["clean_surface_to_template_outside_e"]["mean_mm"] <= 1.5


@pytest.mark.parametrize("seed", range(6))
def test_chamfers_of_an_arm_grid_are_each_bodys_chamfer_bit_for_bit(seed):
    """:func:`~tailorme.register.losses.chamfers` (the fixed points queried once, the moved
    ones searched within the fixed points' distance) gives each body's own chamfer exactly,
    whether the moved points pass near the scan or far from it, and with none or all moved."""
    from tailorme.register.losses import NEAR_FIXED, ScanPoints, chamfer, chamfers

    rng = np.random.default_rng(seed)
    scan = ScanPoints(rng.random((400, 3)), np.tile([0.0, 1.0, 0.0], (400, 1)), True)
    body = rng.random((300, 3)) * [1.0, 1.0, 0.1]
    share = (0.0, 0.1, 0.3, 1.0, 0.2, 0.05)[seed]
    moved = rng.random(300) < share
    Xs = np.repeat(body[None], 9, axis=0)
    reach = 10 * NEAR_FIXED if seed % 2 else NEAR_FIXED   # moves past the bound, or within
    Xs[:, moved] += rng.normal(0.0, reach, (9, int(moved.sum()), 3))
    for sigma in (0.03, 0.1):
        assert chamfers(Xs, scan, sigma) == [chamfer(X, scan, sigma) for X in Xs]


def test_scan_surface_pulls_over_bulges_not_over_holes():
    """A vertex farther than HOLE_NEAR from the scan is over a hole when the closest scan
    point is off its normal (the hole's rim), and pulled when it lies along it (a bulge the
    body lacks); a cloud of the same surface decides alike."""
    from meshes import icosphere

    from tailorme.mesh.geometry import vertex_normals
    from tailorme.register.registration import BULGE_FAR, HOLE_NEAR, ScanSurface

    V, F = icosphere(4, radius=0.2)
    bump = 0.04 * np.exp(-0.5 * np.sum((V - [0.2, 0, 0]) ** 2, axis=1) / 0.08 ** 2)
    S = V * (1 + bump / 0.2)[:, None]
    keep = ~(S[F][:, :, 2] > 0.15).any(1)              # a hole: the cap above z = 0.15
    Fs = F[keep]
    top, side = int(np.argmax(V[:, 2])), int(np.argmax(V[:, 0]))
    for surface in (ScanSurface(S, Fs, vertex_normals(S, Fs)),
                    ScanSurface(S[np.unique(Fs)], np.zeros((0, 3), int),
                                vertex_normals(S, Fs)[np.unique(Fs)])):
        d = surface.distance(V)
        assert d[side] > HOLE_NEAR and d[side] < BULGE_FAR and d[top] > HOLE_NEAR
        w, d2 = surface.covers(V, F)
        assert np.array_equal(d, d2)
        assert w[side] and not w[top]
        assert w[d < HOLE_NEAR].all()
        # over the hole nothing is pulled; over the bump everything is
        assert not w[V[:, 2] > 0.19].any()
        assert w[bump > 0.02].all()


def test_beyond_field_leaves_e_and_carries_into_the_truth(template):
    """Synthetic bodies beyond Anny's space: the truth moves by the field outside E (a belly
    pad of about the amplitude, in front), E stays, and the scan carries the same shape."""
    a = synthetic_scan(template, "female", 106, topology="anny", up="y", yaw_deg=0.0,
                       beyond_mm=40.0)
    b = synthetic_scan(template, "female", 106, topology="anny", up="y", yaw_deg=0.0)
    d = np.linalg.norm(a.truth - b.truth, axis=1)
    out = ~template.excluded_mask
    assert d[template.head].max() < 1e-3 and d[template.hands].max() < 2e-3
    assert 0.03 < d[out].max() < 0.06
    front = a.truth[np.argmax(d)] - a.truth[out].mean(0)
    assert front[2] > 0.05                      # the belly: in front of the body's centre
    assert a.info["beyond_mm"] == 40.0
    # the scan itself (Anny's mesh, the same frame) moved as much as the truth did
    moved = np.linalg.norm(a.vertices - b.vertices, axis=1)
    assert abs(moved.max() - d[out].max()) < 0.01


def test_posable_body_soles_are_both_feet_facing_down(template):
    """The points a floor holds flat (heels and balls of both feet): at the bottom of the rest
    body, facing down, on both sides, and a small share of the fit's points."""
    from tailorme.mesh.geometry import vertex_normals
    from tailorme.population.correspondence import anny_to_template
    from tailorme.register.body import SOLE_BAND, posable_body

    body = posable_body(template, "female")
    rest = anny_to_template(body.rest({**body.corr.phenotype,
                                       **{k: 0.0 for k in body.local}})[0].double().numpy())
    p = rest[body.fit_ids[body.sole]]
    n = vertex_normals(rest, body.faces, weighting="area")[body.fit_ids[body.sole]]
    assert (p[:, 1] < rest[:, 1].min() + SOLE_BAND).all() and (n[:, 1] < -0.5).all()
    left, right = (p[:, 0] > 0).sum(), (p[:, 0] < 0).sum()
    assert min(left, right) >= 15 and abs(left - right) <= 0.25 * max(left, right)
    # heel to ball: the soles span the foot's length, not just its lowest spot
    assert np.ptp(p[:, 2]) > 0.12
    assert len(body.sole) < 0.05 * len(body.fit_ids)


def test_posable_body_fit_ring_gives_the_whole_bodys_rows_and_normals(template):
    """The body fit linearises only at :attr:`PosableBody.fit_ring`: the rows of its fit
    vertices and their rest normals are the whole body's (bit for bit on the machine it was
    written on: a column subset of Anny's blend; within float32 rounding anywhere)."""
    import torch

    from tailorme.mesh.geometry import vertex_normals
    from tailorme.register.body import posable_body

    body = posable_body(template, "female")
    ring, at, faces = body.fit_ring
    assert np.array_equal(ring[at], body.fit_ids) and len(ring) < 0.7 * len(body.weights)
    shape = {**body.corr.phenotype, **{k: 0.0 for k in body.local}, "muscle": 0.3}
    v, dV, bp, dP = body.linearise(shape)
    vr, dVr, bpr, dPr = body.linearise(shape, ids=ring)
    assert torch.allclose(vr[at], v[body.fit_ids], rtol=0, atol=1e-6)
    assert torch.allclose(dVr[:, at], dV[:, body.fit_ids], rtol=0, atol=1e-4)
    assert torch.allclose(bpr, bp, rtol=0, atol=1e-6)
    assert torch.allclose(dPr, dP, rtol=0, atol=1e-4)
    whole = vertex_normals(v.double().numpy(), body.faces, weighting="area")[body.fit_ids]
    ours = vertex_normals(vr.double().numpy(), faces, weighting="area")[at]
    assert np.abs(ours - whole).max() < 1e-5
    # not the whole body's faces: a fit vertex's normal would then miss some of its own
    part = vertex_normals(vr.double().numpy(), faces[: len(faces) // 2], weighting="area")[at]
    assert np.abs(part - whole).max() > 0.1


def test_posable_body_jacobian_is_the_derivative_of_the_posed_vertices(template):
    """The closed-form rotation columns of :meth:`PosableBody.jacobian` and its shape columns
    against central differences of the posed vertices (:meth:`PosableBody.batch`), at the
    standing pose and at a pose 0.3 rad away on every joint; the bone transforms it returns
    are :meth:`PosableBody.skin`'s."""
    import torch

    from tailorme.register.body import posable_body

    body = posable_body(template, "female")
    ids = body.fit_ids[::3]
    shape = {**body.corr.phenotype, **{k: 0.0 for k in body.local}, "muscle": 0.3}
    lin = body.linearise(shape, ids=ids)
    k, m = 3 * len(body.bones), len(lin[1])
    gen = torch.Generator().manual_seed(0)
    for scale in (0.0, 0.3):
        rv = scale * torch.randn(len(body.bones), 3, generator=gen)
        x, J, T = body.jacobian(rv, lin, ids)
        assert J.shape == (k + m, len(ids), 3)
        assert torch.allclose(x, body.batch(rv[None], lin[0], lin[2], ids)[0], atol=1e-6)
        # its bone transforms are those of the pose: they blend into the skinning rotations
        _, A, T1 = body.skin(lin[0], lin[2], body.pose_tensor(rv), ids)
        assert torch.allclose(T, T1, atol=1e-6)
        assert torch.allclose(body.blend(T, ids)[:, :, :3], A, atol=1e-6)
        h = 2e-3
        E = torch.eye(k).reshape(k, -1, 3) * h
        fd = (body.batch(rv + E, lin[0], lin[2], ids) - body.batch(rv - E, lin[0], lin[2], ids)
              ) / (2 * h)
        col = (J[:k] - fd).norm(dim=(1, 2)) / fd.norm(dim=(1, 2))
        assert col.max() < 2e-3, col.max()                 # float32 differences
        for c in range(0, m, 5):                           # shape columns: forward differences
            sv = lin[0] + 1e-3 * lin[1][c]
            sp = lin[2] + 1e-3 * lin[3][c]
            d = (body.batch(rv[None], sv, sp, ids)[0] - x) / 1e-3
            assert torch.allclose(J[k + c], d, atol=1e-3)


# --------------------------------------------------------------------------------------------
# unposing a skin already in template topology (issue 11 item 3)


def test_pose_fit_finds_a_heavy_little_muscled_body(template):
    """Synthetic body 0 (weight 0.83, muscle 0.21, arms raised 45 degrees) is an Anny body the
    posable body can be: from the reference body alone the fit settled at muscle 0.54 and
    weight 1.0, 5.3 mm from the skin, the unposed legs 8.7 mm off; the build grid finds it."""
    from tailorme.register.body import posable_body
    from tailorme.register.unpose import fit_pose_to_skin, standing_map

    s = synthetic_scan(template, "female", 0, yaw_deg=0.0, arm_abduction_deg=45.0)
    fit = fit_pose_to_skin(posable_body(template, "female"), s.truth_posed, template)
    assert fit.report["mean_distance_mm_per_step"][-1] < 0.5, fit.report
    assert abs(fit.shape["muscle"] - 0.21) < 0.05 and abs(fit.shape["weight"] - 0.83) < 0.05
    d = standing_map(posable_body(template, "female"), fit).to_standing(s.truth_posed) - s.truth
    d -= d.mean(0)   # the standing skin is placed as the population's (its frame, not its place)
    assert np.linalg.norm(d, axis=1)[~template.excluded_mask].mean() < 0.0005


def test_unpose_skin_removes_the_arm_pose_and_inverts(template):
    from tailorme.core.align import align_skin
    from tailorme.register.unpose import unpose_skin

    s = synthetic_scan(template, "female", 105, topology="anny", up="y", yaw_deg=0.0)
    posed, _ = align_skin(s.truth_posed, template)
    truth, _ = align_skin(s.truth, template)
    u = unpose_skin(posed, template, "female")
    out = ~template.excluded_mask
    before = np.linalg.norm(posed - truth, axis=1)[out].mean()
    after = np.linalg.norm(u.skin - truth, axis=1)[out].mean()
    assert after < 0.6 * before, (before, after)
    assert max(u.report["pose_difference_deg"][k] for k in ("arm_l", "arm_r")) > 3.0
    # to_posed inverts the map exactly (the fitter's result goes back into the skin's pose)
    assert np.abs(u.to_posed(u.skin) - posed).max() < 1e-9
    moved = u.skin + [0.0, 0.0, 0.01]
    assert np.abs(u.map.to_standing(u.map.to_posed(
        (moved - u.align[:3, 3]) @ u.align[:3, :3])) - (moved - u.align[:3, 3]) @ u.align[:3, :3]
    ).max() < 1e-9


def test_fit_of_a_registered_skin_with_the_arms_hanging_or_overhead(tmp_path, template):
    """A skin in template topology whose arms hang at its sides (45 degrees below the
    template's; the old vertex-order bound on the Procrustes residual, 0.3, refused it as
    "not in the template's vertex order") or are raised overhead is accepted; ``tailorme fit``
    takes the pose step, fits within 7 mm outside E (measured 5.3 mm; 25.5 mm as it stands)
    and leaves no crossings."""
    from tailorme.core.align import align_skin

    up = synthetic_scan(template, "female", 5, yaw_deg=0.0, arm_abduction_deg=150.0)
    s = synthetic_scan(template, "female", 5, yaw_deg=0.0, arm_abduction_deg=0.0)
    # the up axis comes from the trunk and legs: one arm overhead and one hanging tilt nothing
    # (on the whole skin: 9.9 degrees; the body itself leans 1.5)
    left = (template.mean_skin[:, 0] > 0)[:, None]
    for body in (up.truth_posed, s.truth_posed, np.where(left, up.truth_posed, s.truth_posed)):
        _, rep = align_skin(body, template)
        assert rep["tilt_deg"] < 2.0 and rep["warnings"] == [], rep
    scan = write_mesh(tmp_path / "hanging.ply", s.truth_posed, template.skin_faces)
    res = run("fit", scan, "-o", tmp_path / "o", "--json", tmp_path / "f.json")
    assert res.returncode == 0, res.stderr
    doc = json.loads((tmp_path / "f.json").read_text())
    assert doc["pose"]["chosen"] == "standing", doc["pose"]
    assert max(abs(doc["pose"]["pose_difference_deg"][k]) for k in ("arm_l", "arm_r")) > 30
    assert doc["fit_error_mm"]["outside_e"] < 7.0 and doc["quality"]["passed"], doc["quality"]
    assert doc["intersections"] == 0 and doc["wrap_vertices_outside_skin"] == 0


def test_fit_with_sex_auto_takes_the_male_model_for_a_posed_man(tmp_path, template, raw_scan):
    """``--sex`` left out (auto): a man with his arms raised 45 degrees (the pose step is due
    for both models) gets the male model, 4.0 mm outside E: the female posable body's pose
    fit ends its race 16.5 times as far from him (18.5 against 1.1 mm), so her pose step
    stops there and her model keeps its fit as he stands (21.7 mm; 6.5 after her whole
    pose step); a woman's raw scan is registered once per sex and gets the female model
    (the man's registered as a woman came out 12.2 mm from his scan)."""
    s = synthetic_scan(template, "male", 0, yaw_deg=0.0, arm_abduction_deg=45.0)
    scan = write_mesh(tmp_path / "man.ply", s.truth_posed, template.skin_faces)
    res = run("fit", scan, "-o", tmp_path / "o", "--json", tmp_path / "f.json")
    assert res.returncode == 0, res.stderr
    doc = json.loads((tmp_path / "f.json").read_text())
    sex = doc["sex"]
    assert sex["chosen"] == "male" and doc["model"].split("/")[-1] == "male.safetensors", sex
    assert sex["rule"].startswith("the male posable body's pose fit came"), sex
    assert doc["pose"]["chosen"] == "standing"
    err = sex["fit_error_outside_e_mm"]
    assert err["male"] == round(doc["fit_error_mm"]["outside_e"], 3) < 5.0 < err["female"]
    assert "male model (" in res.stderr and doc["intersections"] == 0
    raw = write_mesh(tmp_path / "raw.ply", raw_scan.vertices, raw_scan.faces)
    res = run("fit", raw, "--sex", "auto", "-o", tmp_path / "r", "--json", tmp_path / "r.json")
    assert res.returncode == 0, res.stderr
    assert "once for each sex" in res.stderr and "registered as male in" in res.stderr
    doc = json.loads((tmp_path / "r.json").read_text())
    assert doc["sex"]["chosen"] == "female" and doc["input"]["registered"], doc["sex"]
    err = doc["sex"]["fit_error_outside_e_mm"]
    assert err["female"] + 2.0 < err["male"] and doc["intersections"] == 0
