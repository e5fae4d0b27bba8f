"""Readers and writers for the template's file formats and for meshes.

Formats (those of the template data and the authors' viewer, github.com/mbotsch/TailorMe):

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
import warnings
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
# reading meshes
#
# Our own parsers, not trimesh's: on the 23752-vertex template skin they are as fast or faster
# (binary PLY 0.8 ms vs 14 ms, OFF 3.5x faster) and they are strict where trimesh is silent
# (tab-separated OBJ, garbage and PLY point clouds read as empty meshes; a PLY header promising
# more vertices than it holds reads face rows as vertices). trimesh reads STL only.


def _table(path: Path, what: str, rows: list[list[str]], width: int | None = None,
           dtype=np.float64) -> np.ndarray:
    """(len(rows), width) array from token rows, or one line naming the first bad row."""
    width = width if width is not None else (len(rows[0]) if rows else 0)
    try:
        if all(len(r) == width for r in rows):
            return np.array(rows, dtype=dtype).reshape(len(rows), width)
    except (ValueError, OverflowError):
        pass
    for i, r in enumerate(rows):
        try:
            if len(r) != width:
                raise ValueError
            np.array(r, dtype=dtype)
        except (ValueError, OverflowError):
            shown = " ".join(r)[:60]
            raise MeshFormatError(f"{path}: {what} {i + 1} is {shown!r}, expected {width} "
                                  f"{'integers' if dtype is np.int64 else 'numbers'}") from None
    raise MeshFormatError(f"{path}: malformed {what} rows")  # pragma: no cover (unreachable)


def _ints(path: Path, tokens: list[str], what: str = "face index") -> np.ndarray:
    """(len(tokens),) int64 from string tokens, or one line naming the first bad token."""
    try:
        return np.array(tokens, dtype=np.int64).reshape(-1)
    except (ValueError, OverflowError):
        pass
    for t in tokens:
        try:
            np.int64(int(t))
        except (ValueError, OverflowError):
            raise MeshFormatError(f"{path}: {what} {t[:30]!r} is not an integer") from None
    raise MeshFormatError(f"{path}: malformed {what}s")  # pragma: no cover (unreachable)


def _fan(path: Path, lengths: np.ndarray, flat: np.ndarray) -> np.ndarray:
    """(m, 3) fan triangles of polygons given by their ``lengths`` and concatenated indices."""
    lengths = np.asarray(lengths, dtype=np.int64)
    if lengths.size and lengths.min() < 3:
        raise MeshFormatError(f"{path}: face {int(np.argmin(lengths)) + 1} has "
                              f"{int(lengths.min())} corners (at least 3 needed)")
    if lengths.size and (lengths == 3).all():
        return flat.reshape(-1, 3)
    ntri = lengths - 2
    first = np.repeat(np.cumsum(lengths) - lengths, ntri)
    k = np.arange(int(ntri.sum())) - np.repeat(np.cumsum(ntri) - ntri, ntri) + 1
    return np.stack([flat[first], flat[first + k], flat[first + k + 1]], axis=1)


def _rows(text: str) -> list[list[str]]:
    """Non-empty token rows of ``text``, ``#`` comments removed (any line ending)."""
    if "#" in text:
        text = re.sub(r"#[^\r\n]*", "", text)
    return [tok for tok in map(str.split, text.splitlines()) if tok]


def _plain_off(text: str) -> Mesh | None:
    """The common OFF (3 numbers per vertex line, ``3 a b c`` per face line, no comments) read
    with one C call per table, 8x faster than row by row; None for anything else."""
    head = text[:200].split()
    if "#" in text or len(head) < 4 or head[0] != "OFF" or not (head[1].isdigit() and
                                                                 head[2].isdigit()):
        return None
    nv, nf = int(head[1]), int(head[2])
    lines = [ln for ln in text.splitlines() if ln.strip()]
    own_line = lines[0].split() == ["OFF"]  # the counts on the next line, not on this one
    body = lines[2:] if own_line else lines[1:]
    if len(body) != nv + nf:
        return None
    verts = _numbers(" ".join(body[:nv]), 3 * nv, np.float64)
    faces = _numbers(" ".join(body[nv:]), 4 * nf, np.int64)
    if verts is None or faces is None:
        return None  # the row-by-row parser names the bad row
    faces = faces.reshape(nf, 4)
    if not (faces[:, 0] == 3).all():
        return None
    return Mesh(verts.reshape(nv, 3), faces[:, 1:].copy())


def _parse_off(path: Path, text: str) -> Mesh:
    """OFF, COFF, NOFF, CNOFF, STOFF: one vertex or face per line, extra values (colours,
    normals, texture coordinates) ignored."""
    fast = _plain_off(text)
    if fast is not None:
        return fast
    rows = _rows(text)
    head = rows[0][0] if rows else ""
    if not re.fullmatch(r"(ST)?C?N?OFF", head):
        raise MeshFormatError(f"{path}: not an OFF file (first word {head[:20]!r}, "
                              f"expected OFF)")
    counts = rows[0][1:] or (rows[1] if len(rows) > 1 else [])
    body = rows[1:] if rows[0][1:] else rows[2:]
    if len(counts) < 2 or not all(c.isdigit() for c in counts[:2]):
        raise MeshFormatError(f"{path}: OFF counts {' '.join(counts)[:40]!r} are not "
                              f"'vertices faces edges'")
    nv, nf = int(counts[0]), int(counts[1])
    if len(body) < nv + nf:
        raise MeshFormatError(f"{path}: OFF header promises {nv} vertices and {nf} faces, "
                              f"the file has {len(body)} rows")
    verts = _table(path, "vertex", [r[:3] for r in body[:nv]], 3)
    faces = body[nv:nv + nf]
    if all(len(r) == 4 for r in faces):
        tri = _table(path, "face", faces, 4, np.int64)
        return Mesh(verts, _fan(path, tri[:, 0], tri[:, 1:].ravel()))
    lengths, flat = [], []
    for i, r in enumerate(faces):
        n = int(r[0]) if r[0].isdigit() else -1
        if n < 0 or len(r) < 1 + n:
            raise MeshFormatError(f"{path}: face {i + 1} is {' '.join(r)[:60]!r}, expected "
                                  f"a corner count and that many indices")
        lengths.append(n)
        flat.extend(r[1:1 + n])
    return Mesh(verts, _fan(path, np.array(lengths), _ints(path, flat)))


def _numbers(text: str, count: int, dtype) -> np.ndarray | None:
    """The ``count`` numbers of whitespace-separated ``text`` parsed in C, or None when the
    text holds anything else (the row-by-row parsers then name what is wrong)."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        try:
            arr = np.fromstring(text, dtype=dtype, sep=" ")
        except (ValueError, DeprecationWarning, OverflowError):
            return None
    return arr if arr.size == count else None


def _plain_obj(text: str) -> Mesh | None:
    """The common OBJ (``v x y z`` lines, ``f a b c`` triangles with positive plain indices,
    ``o``/``g`` groups, comments, ``s``/``vn``/``vt`` lines ignored) parsed with one C call per
    table, 3x faster than line by line; None for anything else."""
    verts, faces, parts = [], [], []
    name, start = None, 0
    for line in text.splitlines():
        head = line[:2]
        if head == "v ":
            verts.append(line[2:])
        elif head == "f ":
            faces.append(line[2:])
        elif head[:1] in ("o", "g") and head[1:2] in (" ", "\t", ""):
            if name is not None and len(faces) > start:
                parts.append((name, start, len(faces)))
            name, start = " ".join(line.split()[1:]), len(faces)
        elif head[:1] not in ("", "#", "s") and head not in ("vn", "vt"):
            return None
    if not verts or any("/" in f for f in faces):
        return None
    v = _numbers(" ".join(verts), 3 * len(verts), np.float64)
    f = _numbers(" ".join(faces), 3 * len(faces), np.int64) if faces else np.zeros(0, np.int64)
    if v is None or f is None or (f.size and (f.min() < 1 or f.max() > len(verts))):
        return None
    if name is not None and len(faces) > start:
        parts.append((name, start, len(faces)))
    return Mesh(v.reshape(-1, 3), f.reshape(-1, 3) - 1, tuple(parts))


def _parse_obj(path: Path, text: str) -> Mesh:
    """OBJ ``v``/``f``/``o``/``g`` lines (any whitespace, any line ending); extra vertex
    values (w, colours) and ``v/vt/vn`` face references are ignored; negative indices count
    back from the vertices read so far, as the format says."""
    fast = _plain_obj(text)
    if fast is not None:
        return fast
    verts, faces, base, parts = [], [], [], []
    name, start, ntri = None, 0, 0
    for no, line in enumerate(text.splitlines(), 1):
        tok = line.split()
        if not tok:
            continue
        if tok[0] == "v":
            if len(tok) < 4:
                raise MeshFormatError(f"{path}: line {no}: vertex with {len(tok) - 1} "
                                      f"coordinates, expected 3")
            verts.append(tok[1:4])
        elif tok[0] == "f":
            faces.append([t.split("/", 1)[0] for t in tok[1:]] if "/" in line else tok[1:])
            base.append(len(verts))
            ntri += len(tok) - 3
        elif tok[0] in ("o", "g"):
            if name is not None and ntri > start:
                parts.append((name, start, ntri))
            name, start = " ".join(tok[1:]), ntri
    v = _table(path, "vertex", verts, 3)
    lengths = np.fromiter(map(len, faces), dtype=np.int64, count=len(faces))
    flat = _ints(path, [t for f in faces for t in f])
    if (flat == 0).any():
        raise MeshFormatError(f"{path}: face index 0 (OBJ indices start at 1)")
    flat = np.where(flat > 0, flat - 1, np.repeat(np.asarray(base, np.int64), lengths) + flat)
    tris = _fan(path, lengths, flat)
    if name is not None and len(tris) > start:
        parts.append((name, start, len(tris)))
    return Mesh(v, tris, tuple(parts))


def _parse_xyz(path: Path, text: str) -> Mesh:
    """A point cloud: one ``x y z [more]`` row per point (spaces, tabs or commas)."""
    rows = _rows(text.replace(",", " "))
    short = next((i for i, r in enumerate(rows) if len(r) < 3), None)
    if short is not None:
        raise MeshFormatError(f"{path}: point {short + 1} has {len(rows[short])} values, "
                              f"expected x y z")
    return Mesh(_table(path, "point", [r[:3] for r in rows], 3), np.zeros((0, 3), np.int64))


def _parse_stl(path: Path, data: bytes) -> Mesh:
    """ASCII or binary STL through trimesh; corners shared by position, first seen first."""
    import io as _io

    import trimesh

    try:
        with np.errstate(all="ignore"):  # trimesh's normals of a corrupt file overflow
            m = trimesh.load(_io.BytesIO(data), file_type="stl", process=False)
    except Exception as exc:  # trimesh raises whatever its parser hits on a corrupt file
        raise MeshFormatError(f"{path}: not a readable STL ({type(exc).__name__}: "
                              f"{str(exc)[:80]})") from None
    if not isinstance(m, trimesh.Trimesh) or not len(m.faces):
        raise MeshFormatError(f"{path}: not a readable STL (no triangles found)")
    tri = np.asarray(m.vertices, dtype=np.float64)[np.asarray(m.faces, dtype=np.int64)]
    corners = tri.reshape(-1, 3)
    uniq, first, inverse = np.unique(corners, axis=0, return_index=True, return_inverse=True)
    order = np.argsort(first)
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    return Mesh(uniq[order], rank[inverse.ravel()].reshape(-1, 3).astype(np.int64))


_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2",
              "int16": "i2", "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4",
              "uint": "u4", "uint32": "u4", "float": "f4", "float32": "f4", "double": "f8",
              "float64": "f8"}
_STRUCT = {"char": "b", "int8": "b", "uchar": "B", "uint8": "B", "short": "h", "int16": "h",
           "ushort": "H", "uint16": "H", "int": "i", "int32": "i", "uint": "I", "uint32": "I",
           "float": "f", "float32": "f", "double": "d", "float64": "d"}
_PLY_FORMATS = {"ascii": None, "binary_little_endian": "<", "binary_big_endian": ">"}


def _ply_header(path: Path, data: bytes):
    """(format, body bytes, [(element, count, [(name, type) | (name, count_t, item_t)])])."""
    if not data.startswith(b"ply"):
        raise MeshFormatError(f"{path}: not a PLY file (no 'ply' magic)")
    end = re.search(rb"(?:^|[\r\n])end_header[ \t]*(\r\n|\n|\r|$)", data[:1 << 16])
    if end is None:
        raise MeshFormatError(f"{path}: PLY header has no end_header line")
    fmt, elements = None, []
    for no, line in enumerate(data[:end.start()].decode("ascii", "replace").splitlines()[1:], 2):
        t = line.split()
        if not t or t[0] in ("comment", "obj_info"):
            continue
        if t[0] == "format" and len(t) >= 2 and t[1] in _PLY_FORMATS:
            fmt = t[1]
        elif t[0] == "element" and len(t) == 3:
            if not t[2].isdigit():
                raise MeshFormatError(f"{path}: PLY header line {no}: element {t[1][:20]!r} "
                                      f"count {t[2][:20]!r} is not a whole number")
            elements.append((t[1], int(t[2]), []))
        elif (t[0] == "property" and elements and len(t) == 3 and t[1] in _PLY_TYPES) or (
                t[0] == "property" and elements and len(t) == 5 and t[1] == "list"
                and t[2] in _PLY_TYPES and t[3] in _PLY_TYPES and _PLY_TYPES[t[2]][0] in "iu"):
            if any(q[0] == t[-1] for q in elements[-1][2]):
                raise MeshFormatError(f"{path}: PLY header line {no}: property {t[-1][:20]!r} "
                                      f"appears twice in element {elements[-1][0][:20]!r}")
            elements[-1][2].append((t[-1], t[1]) if len(t) == 3 else (t[-1], t[2], t[3]))
        else:
            raise MeshFormatError(f"{path}: PLY header line {no} {line.strip()[:60]!r} is not "
                                  f"a valid format, element or property line")
    if fmt is None:
        raise MeshFormatError(f"{path}: PLY header has no valid format line")
    return fmt, data[end.end():], elements


def _ply_rows_ascii(path, name, count, props, rows):
    """Values of one ASCII element: {prop: (count,) array} and, for list props, the lengths."""
    if all(len(p) == 2 for p in props):
        arr = _table(path, f"{name} row", rows, len(props))
        return {p[0]: arr[:, k] for k, p in enumerate(props)}
    if len(props) == 1 and all(len(r) == 4 and r[0] == "3" for r in rows):
        return {props[0][0]: (np.full(count, 3), _table(path, f"{name} row", rows, 4,
                                                          np.int64)[:, 1:].ravel())}
    out = {p[0]: [] for p in props}
    for i, r in enumerate(rows):
        k = 0
        for p in props:
            n = 1 if len(p) == 2 else (int(r[k]) + 1 if k < len(r) and r[k].isdigit() else -1)
            if n < 1 or k + n > len(r):
                raise MeshFormatError(f"{path}: {name} row {i + 1} is {' '.join(r)[:60]!r}, "
                                      f"too short for its properties")
            out[p[0]].append(r[k] if len(p) == 2 else r[k + 1:k + n])
            k += n
    return {p[0]: _table(path, f"{name} row", [out[p[0]]], count).ravel() if len(p) == 2 else
            (np.fromiter(map(len, out[p[0]]), np.int64, count),
             _ints(path, [x for q in out[p[0]] for x in q])) for p in props}


def _ply_rows_binary(path, name, count, props, body, off, e):
    """Values of one binary element and the offset after it (fixed-size rows are vectorised,
    a variable-length list falls back to a bounded row-by-row walk)."""
    def scalar(p):
        return (p[0], e + _PLY_TYPES[p[1]])

    def short(need):
        return MeshFormatError(f"{path}: truncated PLY: element {name!r} needs {need} bytes "
                               f"at offset {off}, {len(body) - off} left")
    fields, list_len = [], 3
    if any(len(p) == 3 for p in props):  # guess the list length from the first row
        head = np.dtype([scalar(p) if len(p) == 2 else (p[0], e + _PLY_TYPES[p[1]])
                         for p in props[:[len(p) for p in props].index(3) + 1]])
        if count and off + head.itemsize <= len(body):
            list_len = int(np.frombuffer(body, head, 1, off)[props[len(head.names) - 1][0]][0])
        item = max(np.dtype(e + _PLY_TYPES[p[2]]).itemsize for p in props if len(p) == 3)
        if not 0 <= list_len * item * count <= len(body) - off:
            list_len = 0  # an impossible guess: the row-by-row walk reports the problem
    for p in props:
        fields += [scalar(p)] if len(p) == 2 else [
            (p[0] + "#n", e + _PLY_TYPES[p[1]]), (p[0], e + _PLY_TYPES[p[2]], (max(list_len, 0),))]
    dt = np.dtype(fields)
    if off + dt.itemsize * count <= len(body):
        arr = np.frombuffer(body, dt, count, off)
        lists = [p for p in props if len(p) == 3]
        if all((arr[p[0] + "#n"] == list_len).all() for p in lists):
            return {p[0]: arr[p[0]].astype(np.float64) if len(p) == 2 else
                    (np.full(count, list_len), arr[p[0]].reshape(-1).astype(np.int64))
                    for p in props}, off + dt.itemsize * count
    if not any(len(p) == 3 for p in props):
        raise short(dt.itemsize * count)
    # Row by row (bounded by the header's count; every row consumes >= 1 byte), reading only
    # the counts and scalars here and gathering every list's items in one vectorised step.
    out = {p[0]: ([], []) if len(p) == 3 else [] for p in props}
    codes = {p[0]: (struct.Struct(e + _STRUCT[p[1]]), np.dtype(e + _PLY_TYPES[p[-1]]).itemsize)
             for p in props}
    for _ in range(count):
        for p in props:
            st, isz = codes[p[0]]
            if off + st.size > len(body):
                raise short(st.size)
            n = st.unpack_from(body, off)[0]
            off += st.size
            if len(p) == 2:
                out[p[0]].append(n)
                continue
            if n < 0 or off + isz * n > len(body):
                raise short(isz * max(n, 0))
            out[p[0]][0].append(off)
            out[p[0]][1].append(n)
            off += isz * n
    got = {}
    for p in props:
        if len(p) == 2:
            got[p[0]] = np.asarray(out[p[0]], dtype=np.float64)
            continue
        starts, lengths = (np.asarray(x, dtype=np.int64) for x in out[p[0]])
        dt = np.dtype(e + _PLY_TYPES[p[2]])
        first = np.repeat(starts, lengths) + dt.itemsize * (
            np.arange(int(lengths.sum())) - np.repeat(np.cumsum(lengths) - lengths, lengths))
        raw = np.frombuffer(body, np.uint8)[first[:, None] + np.arange(dt.itemsize)]
        got[p[0]] = (lengths, raw.copy().view(dt).ravel().astype(np.int64))
    return got, off


def _parse_ply(path: Path, data: bytes) -> Mesh:
    """ASCII or binary (either byte order) PLY; elements other than vertex and face are
    skipped; a PLY without faces is a point cloud (vertices only)."""
    fmt, body, elements = _ply_header(path, data)
    values, e = {}, _PLY_FORMATS[fmt]
    rows, k, off = (_rows(body.decode("ascii", "replace")) if e is None else None), 0, 0
    for name, count, props in elements:
        if e is None:
            if k + count > len(rows):
                raise MeshFormatError(f"{path}: PLY header promises {count} {name} rows, the "
                                      f"file has {len(rows) - k} left")
            got = _ply_rows_ascii(path, name, count, props, rows[k:k + count])
            k += count
        else:
            got, off = _ply_rows_binary(path, name, count, props, body, off, e)
        values.setdefault(name, got)
    vertex = values.get("vertex", {})
    if not {"x", "y", "z"} <= set(vertex):
        raise MeshFormatError(f"{path}: PLY has no vertex element with x, y, z")
    verts = np.stack([np.asarray(vertex[c], dtype=np.float64) for c in "xyz"], axis=1)
    face = values.get("face", {})
    lists = [face[n] for n in ("vertex_indices", "vertex_index") if n in face] + [
        v for v in face.values() if isinstance(v, tuple)]
    faces = _fan(path, *lists[0]) if lists else np.zeros((0, 3), np.int64)
    return Mesh(verts, faces)


_READERS = {".off": (_parse_off, True), ".obj": (_parse_obj, True), ".xyz": (_parse_xyz, True),
            ".ply": (_parse_ply, False), ".stl": (_parse_stl, False)}
READ_SUFFIXES = tuple(_READERS)


def read_mesh(path: str | os.PathLike) -> Mesh:
    """Read an OFF, OBJ, PLY (ASCII or binary), STL triangle mesh or an XYZ point cloud.

    Polygons are fan-triangulated; vertex order is kept exactly as in the file (STL, which
    has no shared vertices, numbers its corners by first appearance). A point cloud (XYZ, or
    PLY without faces) has ``faces`` of shape (0, 3). Every problem is one
    :class:`MeshFormatError` line naming the file.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in _READERS:
        raise MeshFormatError(f"{path}: unknown mesh format {suffix!r} (use "
                              f"{', '.join(READ_SUFFIXES)})")
    if path.is_dir():
        raise MeshFormatError(f"{path}: is a folder, not a mesh file")
    if not path.is_file():
        raise MeshFormatError(f"{path}: no such file" if not path.exists() else
                              f"{path}: not a regular file")
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise MeshFormatError(f"{path}: cannot read ({exc.strerror or exc})") from None
    if not data.strip():
        raise MeshFormatError(f"{path}: empty file")
    parse, text = _READERS[suffix]
    mesh = parse(path, data.decode("utf-8", "replace") if text else data)
    if not len(mesh.vertices):
        raise MeshFormatError(f"{path}: no vertices")
    f = mesh.faces
    if f.size and (f.min() < 0 or f.max() >= len(mesh.vertices)):
        bad = int(f.min() if f.min() < 0 else f.max())
        raise MeshFormatError(f"{path}: face index {bad + (suffix == '.obj')} out of range for "
                              f"{len(mesh.vertices)} vertices")
    return Mesh(np.ascontiguousarray(mesh.vertices, np.float64), f.astype(np.int64, copy=False),
                mesh.parts)


def write_mesh(path: str | os.PathLike, vertices: np.ndarray, faces: np.ndarray,
               parts: tuple[tuple[str, int, int], ...] = ()) -> Path:
    """Write an OFF, OBJ or binary PLY mesh atomically; OBJ keeps ``parts`` as ``o`` groups."""
    path = Path(path)
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    suffix = path.suffix.lower()
    if suffix not in MESH_SUFFIXES:
        raise MeshFormatError(f"{path}: unknown mesh format {suffix!r} (use .off, .obj or .ply)")
    # one %-format over the whole table: 8x faster than formatting row by row
    rows = lambda fmt, a: (fmt * len(a)) % tuple(a.ravel().tolist())  # noqa: E731
    if suffix == ".off":
        text = (f"OFF\n{len(v)} {len(f)} 0\n" + rows("%.9g %.9g %.9g\n", v)
                + rows("3 %d %d %d\n", f))
    elif suffix == ".obj":
        chunks = [rows("v %.9g %.9g %.9g\n", v)]
        for name, a, b in parts or (("mesh", 0, len(f)),):
            chunks.append(f"o {name}\n" + rows("f %d %d %d\n", f[a:b] + 1))
        text = "".join(chunks)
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
