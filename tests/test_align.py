"""Input sanity and rigid alignment of skins in template topology (tailorme.core.align)."""

import json
import math

import numpy as np
import pytest

from tailorme.core.align import align_skin, to_scan_frame
from tailorme.core.io import write_mesh
from tailorme.core.meshio import load_scan, load_skin
from tailorme.errors import InvalidInputError


def yaw(deg):
    a = math.radians(deg)
    return np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])


def about_x(deg):
    a = math.radians(deg)
    return np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])


def about_z(deg):
    a = math.radians(deg)
    return np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])


def refused(skin, template, *words):
    with pytest.raises(InvalidInputError) as info:
        align_skin(skin, template, name="scan.ply")
    msg = str(info.value)
    assert "\n" not in msg and msg.startswith("scan.ply: ")
    for w in words:
        assert w in msg, msg
    return msg


def test_mean_skin_is_left_exactly_where_it_is(template):
    aligned, rep = align_skin(template.mean_skin, template)
    assert np.array_equal(aligned, template.mean_skin)
    assert rep["yaw_deg"] == 0 and rep["translation_m"] == [0, 0, 0]
    assert rep["procrustes_residual_mm"] == 0 and rep["warnings"] == []
    assert abs(rep["height_m"] - 1.6476) < 1e-3
    json.dumps(rep)


@pytest.mark.parametrize("angle", [37.0, -90.0, 180.0, 123.4])
def test_turned_and_moved_body_aligns_to_the_same_skin(template, bodies, angle):
    body = bodies[1].skin
    ref, rep0 = align_skin(body, template)
    moved = body @ yaw(angle).T + np.array([100.0, -3.0, 57.0])
    aligned, rep = align_skin(moved, template)
    assert np.abs(aligned - ref).max() < 1e-6
    assert abs(((rep["yaw_deg"] - rep0["yaw_deg"] + angle + 180) % 360) - 180) < 1e-6
    assert rep["procrustes_residual_mm"] == pytest.approx(rep0["procrustes_residual_mm"], abs=1e-6)
    # the reported transform maps the input onto the aligned skin, and back
    tr = np.asarray(rep["transform"])
    assert np.abs(moved @ tr[:3, :3].T + tr[:3, 3] - aligned).max() < 1e-6
    assert np.abs(to_scan_frame(aligned, rep) - moved).max() < 1e-6
    assert abs(np.linalg.det(tr[:3, :3]) - 1) < 1e-12 and abs(tr[1, 1] - 1) < 1e-12


def test_translation_maps_centroid_onto_centroid(template, bodies):
    for body in bodies:
        aligned, rep = align_skin(body.skin + [0.0, 0.3, 0.0], template)
        assert np.abs(aligned.mean(0) - template.mean_skin.mean(0)).max() < 1e-12
        assert rep["procrustes_residual_mm"] < 60 and rep["tilt_deg"] < 5


def test_shuffled_vertices_are_refused(template):
    rng = np.random.default_rng(1)
    m = template.mean_skin
    refused(m[rng.permutation(len(m))] + 100, template, "vertex order", "registered")
    part = m.copy()
    idx = rng.choice(len(m), len(m) // 10, replace=False)
    part[idx] = m[np.roll(idx, 1)]
    refused(part, template, "vertex order")


def test_order_check_counts_broken_edges_whatever_the_pose_and_units(template):
    """An edge is broken at 10 times its mean-skin length scaled to the body: none on the mean
    skin however it is scaled, turned or moved, next to none with an arm swung 90 degrees
    about the shoulder (a pose the old bound on the whole skin's Procrustes residual, 0.3,
    refused: 0.39), which tilts nothing; a swap of 1 % of the vertices breaks about 2 % of the
    edges and is refused."""
    from tailorme.core.align import ORDER_BROKEN_EDGES, broken_edges

    m = template.mean_skin
    assert broken_edges(m, template) == 0.0
    assert broken_edges(m @ yaw(33).T * 1000 + 5, template) == 0.0
    # the left arm (x > 0.19 m above the legs) swung down about the shoulder, blended over 8 cm
    pivot = np.array([0.19, 1.36, 0.0])
    w = (np.clip((m[:, 0] - 0.19) / 0.08, 0.0, 1.0) * (m[:, 1] > 0.7))[:, None]
    posed = (1 - w) * m + w * (pivot + (m - pivot) @ about_z(-90).T)
    assert broken_edges(posed, template) < 1e-4
    _, rep = align_skin(posed, template)  # the up axis from the trunk and legs: no tilt
    assert rep["warnings"] == [] and rep["tilt_deg"] < 1e-6, rep
    rng = np.random.default_rng(3)
    part = m.copy()
    idx = rng.choice(len(m), len(m) // 100, replace=False)
    part[idx] = m[np.roll(idx, 1)]
    assert 0.015 < broken_edges(part, template) < 0.025 and ORDER_BROKEN_EDGES < 0.015
    msg = refused(part, template, "vertex order", "% of the template's edges", "registered")
    assert "1.9 %" in msg or "2.0 %" in msg, msg


def test_a_stray_vertex_is_named_and_one_thrown_far_away_refused(template):
    """A vertex all of whose edges are broken stays out of the height and the up axis: 15 cm
    off, a warning names it; 50 m off (read as a 51 m tall body, in inches, before), the file
    is refused as damaged."""
    from tailorme.core.align import stray_vertices

    m = template.mean_skin
    near, far = m.copy(), m.copy()
    near[1000] += [0.15, 0.0, 0.0]
    far[1000] += [50.0, 0.0, 0.0]
    assert stray_vertices(m, template).size == 0
    assert stray_vertices(near, template).tolist() == [1000]
    _, rep = align_skin(near, template)
    assert rep["warnings"] == ["1 vertex lies away from all its neighbours (edges over 10 "
                               "times their length, e.g. vertex 1000); check the registration "
                               "there"], rep["warnings"]
    assert abs(rep["height_m"] - 1.6476) < 1e-3
    refused(far, template, "1 vertex lies away", "damaged file")
    refused(far * 1000, template, "damaged file")  # before the units


@pytest.mark.parametrize("flip, words", [
    ([-1, 1, 1], ("mirrored", "negate the x")),
    ([1, 1, -1], ("mirrored", "negate the x")),
    ([1, -1, 1], ("upside down", "negate the y")),
    ([1, -1, -1], ("upside down", "rotate it 180")),
    ([-1, -1, 1], ("upside down", "rotate it 180")),
])
def test_mirrored_and_upside_down_bodies_name_the_fix(template, flip, words):
    refused(template.mean_skin * flip + 5, template, *words)


def test_lying_and_tilted_bodies(template):
    m = template.mean_skin
    msg = refused(m @ about_x(90).T, template, "not standing upright", "(x, y, z) -> (x, z, -y)")
    assert "+z" in msg
    refused(m @ about_x(-90).T, template, "(x, y, z) -> (x, -z, y)")
    refused(m @ about_x(35).T, template, "35 degrees from +y")
    aligned, rep = align_skin(m @ about_x(10).T, template)
    assert abs(rep["tilt_deg"] - 10) < 0.01 and "tilted" in rep["warnings"][0]
    assert abs(np.ptp(aligned[:, 1]) - np.ptp((m @ about_x(10).T)[:, 1])) < 1e-9  # no tilt fix


@pytest.mark.parametrize("scale, words", [
    (100, ("centimetres", "divide the coordinates by 100")),
    (1000, ("millimetres", "divide the coordinates by 1000")),
    (1 / 0.0254, ("inches", "0.0254")),
    (0.5, ("0.8238 m tall", "1.2-2.3 m")),
    (1.5, ("2.471 m tall",)),
])
def test_units_and_stature_from_the_height(template, scale, words):
    refused(template.mean_skin @ yaw(70).T * scale, template, *words)


def test_huge_finite_and_degenerate_coordinates(template):
    m = template.mean_skin
    refused((m - m.mean(0)) * 1e300, template, "m tall")
    refused(m * 1e300, template, "m tall")
    refused(m + [0, 0, 1e9], template, "from the origin")
    far, _ = align_skin(m + [0, 0, 1e7], template)
    assert np.abs(far - m).max() < 1e-8
    refused(np.tile([[1e308, -1e308, 0]], (len(m), 1)), template, "coincide")
    refused(np.ones_like(template.mean_skin), template, "coincide")
    bad = template.mean_skin.copy()
    bad[7] = np.inf
    refused(bad, template, "NaN or infinite", "1 vertices")


def test_load_scan_reads_checks_and_aligns_a_file(tmp_path, template):
    moved = template.mean_skin @ yaw(-37).T + 100
    path = write_mesh(tmp_path / "s.ply", moved, template.skin_faces)
    scan = load_scan(path, template)
    assert np.abs(scan.skin - template.mean_skin).max() < 1e-6
    assert scan.report["path"] == "s.ply" and abs(scan.report["yaw_deg"] - 37) < 1e-6
    assert np.allclose(scan.report["translation_m"], -(np.full(3, 100.0) @ yaw(37).T), atol=1e-6)
    kept = load_scan(path, template, align=False)
    assert np.array_equal(kept.skin, moved) and kept.report["yaw_deg"] == 0
    with pytest.raises(InvalidInputError, match="upside down"):
        load_scan(write_mesh(tmp_path / "u.ply", template.mean_skin * [1, -1, -1],
                             template.skin_faces), template)
    with pytest.raises(InvalidInputError, match="triangulation"):
        load_scan(write_mesh(tmp_path / "f.ply", moved, template.skin_faces[::-1][:, ::-1][1:]),
                  template)


def test_load_skin_names_centimetres(tmp_path, template):
    cm = write_mesh(tmp_path / "cm.ply", template.mean_skin * 100, template.skin_faces)
    with pytest.raises(InvalidInputError, match="centimetres.*divide the coordinates by 100"):
        load_skin(cm, template)
