"""Export of skin, wrap and bones: OBJ parts and GLB round trips."""

import numpy as np

from tailorme.shape.export import export_body, read_glb, write_glb
from tailorme.core.io import read_mesh
from tailorme.core.layers import Layers


def test_glb_round_trip_keeps_named_parts(tmp_path):
    v = np.random.default_rng(0).normal(size=(6, 3))
    f = np.array([[0, 1, 2], [2, 1, 3], [3, 4, 5]])
    path = write_glb(tmp_path / "m.glb", v, f, (("a", 0, 2), ("b", 2, 3)))
    parts = read_glb(path)
    assert list(parts) == ["a", "b"]
    va, fa = parts["a"]
    assert np.allclose(va[fa], v[f[:2]].astype(np.float32))
    vb, fb = parts["b"]
    assert np.allclose(vb[fb], v[f[2:]].astype(np.float32)) and len(vb) == 3
    assert path.stat().st_size % 4 == 0


def test_export_body_writes_skin_wrap_and_132_named_bones(tmp_path, template, mean):
    bones = template.bones.vertices + 0.001
    for fmt in ("obj", "glb", "ply"):
        files = export_body(tmp_path / fmt, "x", mean, template, fmt,
                            full_wrap=mean.full_wrap(template), bones=bones)
        assert [p.name for p in files] == [f"x_skin.{fmt}", f"x_wrap.{fmt}", f"x_bones.{fmt}"]
    obj = read_mesh(tmp_path / "obj" / "x_bones.obj")
    assert len(obj.parts) == 132 and np.allclose(obj.vertices, bones)
    glb = read_glb(tmp_path / "glb" / "x_bones.glb")
    assert len(glb) == 132 and set(glb) == {p[0] for p in template.bones.parts}
    skin = read_glb(tmp_path / "glb" / "x_skin.glb")["skin"]
    assert skin[0].shape == (23752, 3) and skin[1].shape == (47500, 3)
    wrap = read_mesh(tmp_path / "ply" / "x_wrap.ply")
    assert wrap.vertices.shape == (23752, 3)
    cut = export_body(tmp_path / "cut", "y", Layers.mean(template), template, "obj")
    assert read_mesh(cut[1]).vertices.shape == (13391, 3) and len(cut) == 2
