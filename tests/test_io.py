"""Mesh readers (tailorme.core.io.read_mesh): exact round trips, other writers' files, and one
clear MeshFormatError line for every corrupt file."""

import numpy as np
import pytest
import trimesh

from tailorme.core.io import read_mesh, write_mesh
from tailorme.errors import MeshFormatError

TRI = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], dtype=np.float64)
PLY_HEAD = ("ply\nformat {fmt} 1.0\nelement vertex {nv}\nproperty float x\nproperty float y\n"
            "property float z\nelement face {nf}\nproperty list uchar int vertex_indices\n"
            "end_header\n")


def write(tmp_path, name, data):
    p = tmp_path / name
    p.write_bytes(data if isinstance(data, bytes) else data.encode())
    return p


def bad(tmp_path, name, data, *words):
    p = write(tmp_path, name, data) if data is not None else tmp_path / name
    with pytest.raises(MeshFormatError) as info:
        read_mesh(p)
    msg = str(info.value)
    assert "\n" not in msg and msg.startswith(str(p)), msg
    for w in words:
        assert w in msg, msg
    return msg


@pytest.mark.parametrize("suffix", [".obj", ".ply", ".off"])
def test_template_skin_round_trips_exactly(tmp_path, template, suffix):
    p = write_mesh(tmp_path / f"s{suffix}", template.mean_skin, template.skin_faces)
    m = read_mesh(p)
    assert np.array_equal(m.faces, template.skin_faces)
    assert np.abs(m.vertices - template.mean_skin).max() <= (0 if suffix == ".ply" else 1e-8)


@pytest.mark.parametrize("kind", ["ply_ascii", "ply_binary", "obj", "off"])
def test_files_written_by_trimesh_keep_vertex_order(tmp_path, template, kind):
    mesh = trimesh.Trimesh(template.mean_skin, template.skin_faces, process=False)
    suffix, data = {
        "ply_ascii": (".ply", lambda: trimesh.exchange.ply.export_ply(mesh, encoding="ascii")),
        "ply_binary": (".ply", lambda: trimesh.exchange.ply.export_ply(mesh)),
        "obj": (".obj", lambda: trimesh.exchange.obj.export_obj(mesh, include_normals=True)),
        "off": (".off", lambda: trimesh.exchange.off.export_off(mesh)),
    }[kind]
    m = read_mesh(write(tmp_path, f"t{suffix}", data()))
    assert np.array_equal(m.faces, template.skin_faces)
    assert np.abs(m.vertices - template.mean_skin).max() < 1e-6


def test_obj_variants(tmp_path):
    cases = {
        "tabs": "v\t0 0 0\nv\t1\t0 0\nv 0 1 0\nf\t1\t2 3\n",
        "colours": "v 0 0 0 1 0 0\nv 1 0 0 0 1 0\nv 0 1 0 0 0 1\nf 1 2 3\n",
        "refs": "v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nvn 0 0 1\nf 1/1/1 2/1/1 3//1\n",
        "negative": "v 9 9 9\nv 0 0 0\nv 1 0 0\nv 0 1 0\nf -3 -2 -1\n",
        "mixed_endings": "v 0 0 0\r\nv 1 0 0\nv 0 1 0\rf 1 2 3\r\n",
        "unicode": "# ünïcødé ☃\nv 0 0 0\nv 1 0 0\nv 0 1 0\nmtllib bödy.mtl\nf 1 2 3\n",
    }
    for name, text in cases.items():
        m = read_mesh(write(tmp_path, f"{name}.obj", text))
        verts = m.vertices[1:] if name == "negative" else m.vertices
        assert np.array_equal(verts, TRI), name
        assert m.faces.tolist() == ([[1, 2, 3]] if name == "negative" else [[0, 1, 2]]), name
    # a negative index counts back from the vertices read so far, not from the file's end
    m = read_mesh(write(tmp_path, "mid.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf -3 -2 -1\n"
                                             "v 5 5 5\nf -4 -3 -1\n"))
    assert m.faces.tolist() == [[0, 1, 2], [0, 1, 3]]
    quad = read_mesh(write(tmp_path, "q.obj", "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\n"
                                              "o a\nf 1 2 3 4\no b\nf 1 2 3\n"))
    assert quad.faces.tolist() == [[0, 1, 2], [0, 2, 3], [0, 1, 2]]
    assert quad.parts == (("a", 0, 2), ("b", 2, 3))


def test_off_and_ply_variants(tmp_path):
    coff = "COFF\n# colours\n3 1 0\n0 0 0 255 0 0 255\n1 0 0 0 255 0 255\n0 1 0 0 0 9 9\n3 0 1 2 1 1 1\n"
    assert read_mesh(write(tmp_path, "c.off", coff)).faces.tolist() == [[0, 1, 2]]
    crlf = PLY_HEAD.format(fmt="ascii", nv=3, nf=1).replace("\n", "\r\n") + \
        "0 0 0\r\n1 0 0\n0 1 0\r\n3 0 1 2\r\n"
    m = read_mesh(write(tmp_path, "crlf.ply", crlf))
    assert np.array_equal(m.vertices, TRI) and m.faces.tolist() == [[0, 1, 2]]
    big = (PLY_HEAD.format(fmt="binary_big_endian", nv=3, nf=1).encode()
           + TRI.astype(">f4").tobytes() + b"\x03" + np.arange(3, dtype=">i4").tobytes())
    assert read_mesh(write(tmp_path, "big.ply", big)).faces.tolist() == [[0, 1, 2]]
    quad = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], "<f4")
    mixed = (PLY_HEAD.format(fmt="binary_little_endian", nv=4, nf=2).encode() + quad.tobytes()
             + b"\x03" + np.arange(3, dtype="<i4").tobytes()
             + b"\x04" + np.arange(4, dtype="<i4").tobytes())
    assert read_mesh(write(tmp_path, "mixed.ply", mixed)).faces.tolist() == \
        [[0, 1, 2], [0, 1, 2], [0, 2, 3]]


def test_point_clouds_and_stl(tmp_path, template):
    head = "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n" \
           "property float z\nproperty uchar red\nend_header\n"
    pts = read_mesh(write(tmp_path, "p.ply", head + "0 0 0 1\n1 0 0 2\n0 1 0 3\n"))
    assert np.array_equal(pts.vertices, TRI) and pts.faces.shape == (0, 3)
    xyz = read_mesh(write(tmp_path, "p.xyz", "# x y z\n0,0,0\n1\t0 0 7\n0 1 0\n"))
    assert np.array_equal(xyz.vertices, TRI) and xyz.faces.shape == (0, 3)
    mesh = trimesh.Trimesh(template.mean_skin, template.skin_faces, process=False)
    stl = read_mesh(write(tmp_path, "s.stl", trimesh.exchange.stl.export_stl(mesh)))
    # STL stores corners, not vertices: shared by position, the same triangles come back
    assert len(stl.vertices) == len(np.unique(template.mean_skin.astype(np.float32), axis=0))
    assert np.abs(stl.vertices[stl.faces] - template.mean_skin[template.skin_faces]).max() < 1e-6


def test_corrupt_files_are_one_line(tmp_path):
    ply = PLY_HEAD.format(fmt="ascii", nv=3, nf=1)
    binary = PLY_HEAD.format(fmt="binary_little_endian", nv=3, nf=1).encode()
    faces = b"\x03" + np.arange(3, dtype="<i4").tobytes()
    bad(tmp_path, "count.ply", ply.replace("vertex 3", "vertex abc") + "0 0 0\n",
        "count 'abc' is not a whole number")
    bad(tmp_path, "more.ply", ply.replace("vertex 3", "vertex 10") + "0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n",
        "promises 10 vertex rows", "4 left")
    bad(tmp_path, "trunc.ply", binary + TRI.astype("<f4").tobytes()[:20], "truncated", "'vertex'")
    bad(tmp_path, "truncf.ply", binary + TRI.astype("<f4").tobytes() + faces[:6], "truncated",
        "'face'")
    bad(tmp_path, "huge.ply", binary.replace(b"vertex 3", b"vertex 4000000000")
        + TRI.astype("<f4").tobytes() + faces, "truncated")
    bad(tmp_path, "noend.ply", "ply\nformat ascii 1.0\nelement vertex 3\n", "end_header")
    bad(tmp_path, "magic.ply", "PLYX\n", "not a PLY file")
    bad(tmp_path, "prop.ply", ply.replace("property float z", "property quaternion z"), "line 6")
    bad(tmp_path, "noxyz.ply", ply.replace("property float z\n", "") + "0 0\n1 0\n0 1\n3 0 1 2\n",
        "x, y, z")
    bad(tmp_path, "v2.obj", "v 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n", "line 1", "2 coordinates")
    bad(tmp_path, "vx.obj", "v 0 0 x\nv 1 0 0\nv 0 1 0\nf 1 2 3\n", "'0 0 x'")
    bad(tmp_path, "f9.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n", "face index 9 out of range",
        "3 vertices")
    bad(tmp_path, "f0.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 0 1 2\n", "start at 1")
    bad(tmp_path, "fbig.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 99999999999999999999\n",
        "not an integer")
    bad(tmp_path, "f2.obj", "v 0 0 0\nv 1 0 0\nf 1 2\n", "2 corners")
    bad(tmp_path, "short.off", "OFF\n4 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n", "promises 4 vertices")
    bad(tmp_path, "counts.off", "OFF\n3 x 0\n", "counts")
    bad(tmp_path, "head.off", "OBJ\n", "not an OFF file")
    bad(tmp_path, "empty.obj", "", "empty file")
    bad(tmp_path, "blank.ply", "  \n\n", "empty file")
    bad(tmp_path, "garbage.obj", bytes(range(256)) * 8, "no vertices")
    bad(tmp_path, "garbage.stl", b"\x00solid" * 40, "STL")
    bad(tmp_path, "x.fbx", "", "unknown mesh format", ".stl")
    bad(tmp_path, "missing.obj", None, "no such file")
    (tmp_path / "folder.obj").mkdir()
    bad(tmp_path, "folder.obj", None, "is a folder")


def test_plain_and_general_obj_paths_read_the_same(tmp_path):
    """A plain OBJ (read by the one-C-call path) and the same mesh with v/vt face references
    (read line by line) give the same vertices, faces and named parts."""
    rng = np.random.default_rng(0)
    v = rng.normal(size=(40, 3))
    f = rng.integers(0, 40, size=(30, 3))
    lines = ["# made by a test"] + [f"v {a!r} {b!r} {c!r}" for a, b, c in v.tolist()]
    lines += ["vn 0 0 1", "s off", "o first"] + [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in f[:12]]
    lines += ["g second"] + [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in f[12:]]
    plain = "\n".join(lines) + "\n"
    general = "\n".join(" ".join([t.split()[0]] + [f"{x}/1" for x in t.split()[1:]])
                        if t.startswith("f ") else t for t in plain.splitlines())
    a, b = read_mesh(write(tmp_path, "a.obj", plain)), read_mesh(write(tmp_path, "b.obj", general))
    assert np.array_equal(a.vertices, v) and np.array_equal(a.faces, f)
    assert np.array_equal(b.vertices, v) and np.array_equal(b.faces, f)
    assert a.parts == b.parts == (("first", 0, 12), ("second", 12, 30))


@pytest.mark.parametrize("head", ["OFF 3 1 0\n", "OFF\n3 1 0\n", "OFF\n\n3 1 0\n"])
def test_plain_off_headers(tmp_path, head):
    m = read_mesh(write(tmp_path, "t.off", head + "0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n"))
    assert np.array_equal(m.vertices, TRI) and m.faces.tolist() == [[0, 1, 2]]
    bad(tmp_path, "short.off", head + "0 0 0\n1 0 0\n3 0 1 2\n", "promises 3 vertices")
