"""Readers and writers for the template's file formats and for meshes.

Formats (../shared/docs/reference-viewer.md, section 2.2):

* OFF / OBJ / PLY (ASCII or binary little-endian; written binary) triangle meshes, read to ``(n, 3) float64`` vertices and
  ``(m, 3) int64`` faces. OBJ ``o`` groups are kept as named parts.
* ``.sel``: one 0-based vertex index per line, no header; CRLF tolerated; lines that are not
  integers are skipped.
* ``.vw``: whitespace-separated floats, one per vertex.
* NDAR ``.mat``: little-endian binary, ``b"NDAR"``, version 1, ndim, dtype (1 = float32), pad,
  ndim x uint32 sizes, then a column-major float32 payload.

All writers are atomic: they write a temporary file beside the target and rename it.
"""

from __future__ import annotations

import contextlib
import os
import re
import struct
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from ..errors import MeshFormatError

MESH_SUFFIXES = (".off", ".obj", ".ply")


@dataclass(frozen=True)
class Mesh:
    """A triangle mesh: ``vertices`` (n, 3) float64, ``faces`` (m, 3) int64.

    ``parts`` optionally names consecutive face ranges, as ``(name, first_face, end_face)``
    (OBJ ``o`` groups), which the bone export keeps as named objects.
    """

    vertices: np.ndarray
    faces: np.ndarray
    parts: tuple[tuple[str, int, int], ...] = ()


# --------------------------------------------------------------------------------------------
# atomic writing


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` only on success."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    umask = os.umask(0)  # mkstemp creates 0600; give the result the usual permissions
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        os.replace(tmp_path, path)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def write_text_atomic(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` to ``path`` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(text)


# --------------------------------------------------------------------------------------------
# index, weight and NDAR files


def read_sel(path: str | os.PathLike) -> np.ndarray:
    """Read a ``.sel`` index list as ``(k,) int64`` (CRLF tolerated, non-integers skipped)."""
    out = []
    for line in Path(path).read_bytes().decode("ascii", "replace").splitlines():
        line = line.strip()
        if not line:
            continue
        try:
            out.append(int(line))
        except ValueError:
            continue
    return np.asarray(out, dtype=np.int64)


def read_vw(path: str | os.PathLike, n: int | None = None) -> np.ndarray:
    """Read a ``.vw`` per-vertex weight file as ``(n,) float64``; fail if fewer than ``n``."""
    values = np.asarray(Path(path).read_text().split(), dtype=np.float64)
    if n is not None:
        if values.size < n:
            raise MeshFormatError(f"{path}: {values.size} values, expected {n}")
        values = values[:n]
    return values


def read_ndar(path: str | os.PathLike) -> np.ndarray:
    """Read an NDAR float32 vector or matrix; a matrix comes back as (rows, cols) float32."""
    data = Path(path).read_bytes()
    if len(data) < 8 or data[:4] != b"NDAR":
        raise MeshFormatError(f"{path}: not an NDAR file (bad magic)")
    version, ndim, dtype = data[4], data[5], data[6]
    if version != 1 or dtype != 1 or ndim not in (1, 2, 3):
        raise MeshFormatError(f"{path}: unsupported NDAR version {version}/ndim {ndim}/dtype {dtype}")
    head = 8 + 4 * ndim
    dims = struct.unpack(f"<{ndim}I", data[8:head])
    count = int(np.prod(dims))
    if len(data) != head + 4 * count:
        raise MeshFormatError(f"{path}: NDAR payload has {len(data) - head} bytes, expected {4 * count}")
    flat = np.frombuffer(data, dtype="<f4", offset=head, count=count)
    # column-major (Eigen) payload
    return flat.reshape(dims[::-1]).T.copy()


# --------------------------------------------------------------------------------------------
# meshes


def _parse_off(path: Path, text: str) -> Mesh:
    text = re.sub(r"#[^\n]*", "", text)
    tokens = text.split()
    if not tokens or not tokens[0].startswith("OFF"):
        raise MeshFormatError(f"{path}: not an OFF file (no OFF header)")
    head = tokens[0][3:]
    tokens = ([head] if head else []) + tokens[1:]
    try:
        nv, nf = int(tokens[0]), int(tokens[1])
        verts = np.asarray(tokens[3 : 3 + 3 * nv], dtype=np.float64)
        rest = np.asarray(tokens[3 + 3 * nv :], dtype=np.int64)
    except (ValueError, IndexError) as exc:
        raise MeshFormatError(f"{path}: malformed OFF ({exc})") from None
    if verts.size != 3 * nv:
        raise MeshFormatError(f"{path}: OFF header promises {nv} vertices, file is short")
    if rest.size >= 4 * nf and np.all(rest[: 4 * nf : 4] == 3):
        faces = rest[: 4 * nf].reshape(nf, 4)[:, 1:]
    else:  # general polygons
        polys, k = [], 0
        for _ in range(nf):
            if k >= rest.size:
                raise MeshFormatError(f"{path}: OFF header promises {nf} faces, file is short")
            n = int(rest[k])
            polys.append(rest[k + 1 : k + 1 + n].tolist())
            k += 1 + n
        faces = _triangulate(path, polys)
    return Mesh(verts.reshape(nv, 3), faces)


def _triangulate(path: Path, polys: list[list[int]]) -> np.ndarray:
    tris = []
    for p in polys:
        if len(p) < 3:
            raise MeshFormatError(f"{path}: face with {len(p)} vertices")
        tris.extend([p[0], p[k], p[k + 1]] for k in range(1, len(p) - 1))
    return np.asarray(tris, dtype=np.int64).reshape(-1, 3)


def _parse_obj(path: Path, text: str) -> Mesh:
    verts, polys, parts = [], [], []
    name, start = None, 0
    try:
        for line in text.splitlines():
            if line.startswith("v "):
                verts.append(line.split()[1:4])
            elif line.startswith("f "):
                polys.append([int(t.split("/")[0]) for t in line.split()[1:]])
            elif line.startswith("o ") or line.startswith("g "):
                ntri = sum(len(p) - 2 for p in polys)
                if name is not None and ntri > start:
                    parts.append((name, start, ntri))
                name, start = line[2:].strip(), ntri
        v = np.asarray(verts, dtype=np.float64).reshape(-1, 3)
    except ValueError as exc:
        raise MeshFormatError(f"{path}: malformed OBJ ({exc})") from None
    nv = len(v)
    polys = [[i - 1 if i > 0 else nv + i for i in p] for p in polys]
    faces = _triangulate(path, polys)
    if name is not None and len(faces) > start:
        parts.append((name, start, len(faces)))
    return Mesh(v, faces, tuple(parts))


_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2",
              "int16": "i2", "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4",
              "uint": "u4", "uint32": "u4", "float": "f4", "float32": "f4", "double": "f8",
              "float64": "f8"}


def _parse_ply(path: Path, data: bytes) -> Mesh:
    end = data.find(b"end_header")
    if not data.startswith(b"ply") or end < 0:
        raise MeshFormatError(f"{path}: not a PLY file")
    body = data[data.index(b"\n", end) + 1:]
    header = data[:end].decode("ascii", "replace").splitlines()
    fmt = next((h.split()[1] for h in header if h.startswith("format")), "")
    elements, current = [], None  # (name, count, [(prop, dtype) or (prop, count_t, item_t)])
    for h in header:
        parts = h.split()
        if parts[:1] == ["element"]:
            current = (parts[1], int(parts[2]), [])
            elements.append(current)
        elif parts[:1] == ["property"] and current is not None:
            current[2].append(tuple(parts[1:]))
    try:
        if fmt == "ascii":
            return _ply_ascii(path, body.decode("ascii", "replace"), elements)
        if fmt == "binary_little_endian":
            return _ply_binary(path, body, elements)
    except (ValueError, IndexError, KeyError) as exc:
        raise MeshFormatError(f"{path}: malformed PLY ({exc})") from None
    raise MeshFormatError(f"{path}: unsupported PLY format {fmt!r}")


def _ply_ascii(path: Path, text: str, elements) -> Mesh:
    lines = [ln for ln in text.split("\n") if ln.strip()]
    verts, faces, k = np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64), 0
    for name, count, props in elements:
        rows = lines[k:k + count]
        k += count
        if name == "vertex":
            names = [p[-1] for p in props]
            arr = np.array([r.split() for r in rows], dtype=np.float64).reshape(count, -1)
            verts = arr[:, [names.index(c) for c in "xyz"]]
        elif name == "face":
            faces = _triangulate(path, [[int(x) for x in r.split()[1:]] for r in rows])
    return Mesh(verts, faces)


def _ply_binary(path: Path, body: bytes, elements) -> Mesh:
    verts, faces, off = np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64), 0
    for name, count, props in elements:
        if all(p[0] != "list" for p in props):
            dt = np.dtype([(p[-1], "<" + _PLY_TYPES[p[0]]) for p in props])
            arr = np.frombuffer(body, dtype=dt, count=count, offset=off)
            off += dt.itemsize * count
            if name == "vertex":
                verts = np.stack([arr[c].astype(np.float64) for c in "xyz"], axis=1)
        elif name == "face" and len(props) == 1:
            ct, it = _PLY_TYPES[props[0][1]], _PLY_TYPES[props[0][2]]
            dt = np.dtype([("n", "<" + ct), ("v", "<" + it, (3,))])
            arr = np.frombuffer(body, dtype=dt, count=count, offset=off)
            if count and not (arr["n"] == 3).all():
                raise MeshFormatError(f"{path}: binary PLY faces must be triangles")
            faces = arr["v"].astype(np.int64)
            off += dt.itemsize * count
        else:
            raise MeshFormatError(f"{path}: unsupported PLY element {name!r}")
    return Mesh(verts, faces)


def read_mesh(path: str | os.PathLike) -> Mesh:
    """Read an OFF, OBJ or PLY (ASCII or binary) triangle mesh; polygons are fan-triangulated."""
    path = Path(path)
    if not path.is_file():
        raise MeshFormatError(f"{path}: no such file")
    suffix = path.suffix.lower()
    if suffix == ".off":
        mesh = _parse_off(path, path.read_text(errors="replace"))
    elif suffix == ".obj":
        mesh = _parse_obj(path, path.read_text(errors="replace"))
    elif suffix == ".ply":
        mesh = _parse_ply(path, path.read_bytes())
    else:
        raise MeshFormatError(f"{path}: unknown mesh format {suffix!r} (use .off, .obj or .ply)")
    if mesh.faces.size and (mesh.faces.min() < 0 or mesh.faces.max() >= len(mesh.vertices)):
        raise MeshFormatError(f"{path}: face index out of range")
    return mesh


def write_mesh(path: str | os.PathLike, vertices: np.ndarray, faces: np.ndarray,
               parts: tuple[tuple[str, int, int], ...] = ()) -> Path:
    """Write an OFF, OBJ or binary PLY mesh atomically; OBJ keeps ``parts`` as ``o`` groups."""
    path = Path(path)
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    suffix = path.suffix.lower()
    if suffix not in MESH_SUFFIXES:
        raise MeshFormatError(f"{path}: unknown mesh format {suffix!r} (use .off, .obj or .ply)")
    vtxt = "" if suffix == ".ply" else "\n".join(f"{a:.9g} {b:.9g} {c:.9g}" for a, b, c in v)
    if suffix == ".off":
        ftxt = "\n".join(f"3 {a} {b} {c}" for a, b, c in f)
        text = f"OFF\n{len(v)} {len(f)} 0\n{vtxt}\n{ftxt}\n"
    elif suffix == ".obj":
        vlines = "\n".join("v " + line for line in vtxt.split("\n")) if len(v) else ""
        chunks = [vlines]
        ranges = parts or (("mesh", 0, len(f)),)
        for name, a, b in ranges:
            chunks.append(f"o {name}")
            chunks.append("\n".join(f"f {x + 1} {y + 1} {z + 1}" for x, y, z in f[a:b]))
        text = "\n".join(chunks) + "\n"
    elif suffix == ".ply":  # binary little-endian, double precision: exact and fast
        head = ("ply\nformat binary_little_endian 1.0\n"
                f"element vertex {len(v)}\nproperty double x\nproperty double y\n"
                f"property double z\nelement face {len(f)}\n"
                "property list uchar int vertex_indices\nend_header\n").encode()
        fr = np.zeros(len(f), dtype=[("n", "u1"), ("v", "<i4", (3,))])
        fr["n"], fr["v"] = 3, f
        with atomic_path(path) as tmp:
            tmp.write_bytes(head + v.astype("<f8").tobytes() + fr.tobytes())
        return path
    else:
        raise MeshFormatError(f"{path}: unknown mesh format {suffix!r} (use .off, .obj or .ply)")
    write_text_atomic(path, text)
    return path
