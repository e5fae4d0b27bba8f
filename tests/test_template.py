import numpy as np
import pytest

from tailorme import Layers, TemplateNotFoundError, load_template
from tailorme.errors import InvalidInputError, MeshFormatError
from tailorme.core.io import read_mesh, read_ndar, read_sel, read_vw, write_mesh
from tailorme.core.template import N_SAMPLE, REQUIRED_FILES


def test_counts(template):
    t = template
    assert t.skin_faces.shape == (47500, 3)
    assert t.mean_skin.shape == (23752, 3)
    assert t.mean_wrap.shape == (13391, 3)
    assert t.wrap_faces.shape == (26552, 3)
    assert len(t.excluded) == 10361 and len(t.locked) == 10410
    assert (len(t.head), len(t.hands), len(t.toes)) == (6411, 3626, 324)
    assert len(t.mouth) == 559 and len(t.back_of_head) == 1488 and len(t.body) == 17341
    assert t.mirror_pairs.shape == (3283, 2)
    assert t.wrap_shrink.shape == (23752,)
    assert t.bones.vertices.shape == (36860, 3) and t.bones.faces.shape == (73088, 3)
    assert len(t.bones.parts) == 132


def test_mapping_is_a_bijection(template):
    t = template
    mapped = t.full_to_cut >= 0
    assert mapped.sum() == 13391
    assert np.array_equal(np.sort(t.full_to_cut[mapped]), np.arange(13391))
    assert np.array_equal(t.full_to_cut[t.cut_to_full], np.arange(13391))
    assert np.array_equal(np.flatnonzero(~mapped), t.excluded)
    # the cut wrap's faces are the prism faces of the skin, same orientation
    assert np.array_equal(t.full_to_cut[t.skin_faces[t.prism_faces]], t.wrap_faces)
    # the locked set is E plus the armpit band
    assert np.isin(t.excluded, t.locked).all()


def test_mirror_pairs_are_mirror_images(template):
    i, j = template.mirror_pairs.T
    # pairs were built on the symmetric artist template (the CAESAR mean is not symmetric)
    w = template.template_wrap("male")
    p, q = w[i], w[j]
    assert np.abs(p[:, 0] + q[:, 0]).max() < 1e-4
    assert np.abs(p[:, 1:] - q[:, 1:]).max() < 1e-4
    assert np.array_equal(np.unique(template.mirror_pairs), template.head)


def test_shrink_only_in_E(template):
    assert np.all(template.wrap_shrink[template.cut_to_full] == 0)
    assert template.wrap_shrink[template.back_of_head].max() == pytest.approx(0.0075, abs=1e-6)


def test_missing_folder_error(tmp_path):
    with pytest.raises(TemplateNotFoundError) as e:
        load_template(tmp_path / "nowhere")
    msg = str(e.value)
    assert str(tmp_path / "nowhere") in msg and "mbotsch/TailorMe" in msg and "data/" in msg
    assert "\n" not in msg


def test_incomplete_folder_error(tmp_path, template):
    (tmp_path / "mean_male_skin.off").write_bytes((template.path / "mean_male_skin.off").read_bytes())
    with pytest.raises(TemplateNotFoundError, match="incomplete.*mean_male_skel.off"):
        load_template(tmp_path)


def test_env_variable(monkeypatch, tmp_path, template):
    monkeypatch.setenv("TAILORME_TEMPLATE", str(tmp_path / "x"))
    with pytest.raises(TemplateNotFoundError, match=str(tmp_path / "x")):
        load_template()
    monkeypatch.setenv("TAILORME_TEMPLATE", str(template.path))
    assert load_template().hash == template.hash


def test_readers(tmp_path):
    p = tmp_path / "a.sel"
    p.write_bytes(b"3\r\n1\r\nfoo\r\n\r\n2\r\n")
    assert read_sel(p).tolist() == [3, 1, 2]
    vw = tmp_path / "a.vw"
    vw.write_text("0.5\n1.5\n")
    assert read_vw(vw, 2).tolist() == [0.5, 1.5]
    with pytest.raises(MeshFormatError):
        read_vw(vw, 3)
    # NDAR column-major 2 x 3 matrix
    import struct
    m = np.arange(6, dtype="<f4").reshape(2, 3)
    nd = tmp_path / "m.mat"
    nd.write_bytes(b"NDAR" + bytes([1, 2, 1, 0]) + struct.pack("<2I", 2, 3) + m.T.tobytes())
    assert np.array_equal(read_ndar(nd), m)
    nd.write_bytes(b"NOPE" + bytes(20))
    with pytest.raises(MeshFormatError, match="magic"):
        read_ndar(nd)


@pytest.mark.parametrize("suffix", [".off", ".obj", ".ply"])
def test_mesh_roundtrip(tmp_path, template, suffix):
    path = write_mesh(tmp_path / f"skin{suffix}", template.mean_skin, template.skin_faces)
    m = read_mesh(path)
    assert np.array_equal(m.faces, template.skin_faces)
    assert np.abs(m.vertices - template.mean_skin).max() < 1e-8
    assert not list(tmp_path.glob(".*tmp"))


def test_obj_parts_roundtrip(tmp_path, template):
    bones = template.bones
    path = write_mesh(tmp_path / "bones.obj", bones.vertices, bones.faces, bones.parts)
    assert read_mesh(path).parts == bones.parts


def test_layers(template, mean):
    x = mean.sample()
    assert x.shape == (N_SAMPLE, 3)
    back = Layers.from_sample(x)
    assert np.array_equal(back.wrap, mean.wrap) and np.array_equal(back.skin, mean.skin)
    full = mean.full_wrap(template, shrink=False)
    assert np.array_equal(full[template.cut_to_full], mean.wrap)
    assert np.array_equal(full[template.excluded], mean.skin[template.excluded])
    shrunk = mean.full_wrap(template)
    d = np.linalg.norm(shrunk - full, axis=1)
    assert np.allclose(d, template.wrap_shrink)
    # shrinking moves E inwards: the shrunk head is smaller
    head = template.head
    assert np.ptp(shrunk[head, 0]) < np.ptp(full[head, 0])
    assert np.array_equal(Layers.from_full_wrap(template, full, mean.skin).wrap, mean.wrap)


def test_layers_validation(mean):
    with pytest.raises(InvalidInputError, match="13391"):
        Layers(mean.wrap[:-1], mean.skin)
    bad = mean.skin.copy()
    bad[5] = np.nan
    with pytest.raises(InvalidInputError, match="NaN"):
        Layers(mean.wrap, bad)


def test_required_files_present(template):
    for name in REQUIRED_FILES:
        assert (template.path / name).is_file()


def test_ascii_ply_is_read(tmp_path):
    p = tmp_path / "tri.ply"
    p.write_text("ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\n"
                 "property float z\nelement face 1\nproperty list uchar int vertex_indices\n"
                 "end_header\n0 0 0\n1 0 0\n1 1 0\n0 1 0\n4 0 1 2 3\n")
    m = read_mesh(p)
    assert m.vertices.shape == (4, 3) and m.faces.tolist() == [[0, 1, 2], [0, 2, 3]]


def test_atomic_writes_have_normal_permissions(tmp_path, template):
    import os
    import stat

    path = write_mesh(tmp_path / "a.ply", template.mean_skin, template.skin_faces)
    umask = os.umask(0)
    os.umask(umask)
    assert stat.S_IMODE(path.stat().st_mode) == 0o666 & ~umask


def test_cached_arrays_are_the_parsed_files(tmp_path, monkeypatch, template):
    """The template's arrays come from the cache (keyed by its files' bytes): the same as
    parsing the files, in a fresh cache and from it; a corrupt copy is refused, not cached."""
    import tailorme.core.template as T

    monkeypatch.setenv("TAILORME_CACHE", str(tmp_path / "cache"))
    parsed = T._parse(template.path)
    for _ in range(2):  # built, then read
        t = T._load(template.path)
        for k in T._FIELDS:
            a = getattr(t, k)
            assert a.dtype == parsed[k].dtype and np.array_equal(a, parsed[k]), k
        for sex in ("male", "female"):
            assert np.array_equal(t.template_wrap(sex), parsed[f"template_wrap_{sex}"])
    bad = tmp_path / "bad"
    bad.mkdir()
    for name in T.REQUIRED_FILES:
        (bad / name).write_bytes((template.path / name).read_bytes())
    (bad / "template_female_skel.off").write_text("OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n")
    with pytest.raises(TemplateNotFoundError, match="female's template wrap"):
        T._load(bad)
    with pytest.raises(TemplateNotFoundError):  # still refused: nothing was cached for it
        T._load(bad)
