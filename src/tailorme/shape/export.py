"""Export of the layers: skin, skeleton wrap and anatomical bones as OBJ, PLY, OFF or GLB.

:func:`export_body` writes ``<stem>_skin.<fmt>``, ``<stem>_wrap.<fmt>`` (the full wrap when
given, else the cut wrap) and ``<stem>_bones.<fmt>`` atomically. OBJ and GLB keep the 132 bones
as named objects (OBJ ``o`` groups; one glTF mesh and node per bone); PLY and OFF have no parts.

:func:`write_glb` writes binary glTF 2.0 (float32 positions, uint32 indices, one mesh per named
part), readable by Blender, three.js and trimesh.
"""

from __future__ import annotations

import json
import os
import struct
from pathlib import Path

import numpy as np

from ..errors import InvalidInputError
from ..core.io import atomic_path, write_mesh
from ..core.layers import Layers

FORMATS = ("obj", "ply", "off", "glb")


def _pad(b: bytes, fill: bytes) -> bytes:
    return b + fill * (-len(b) % 4)


def write_glb(path: str | os.PathLike, vertices: np.ndarray, faces: np.ndarray,
              parts: tuple[tuple[str, int, int], ...] = (), name: str = "mesh") -> Path:
    """Write (n, 3) ``vertices``, (m, 3) ``faces`` as binary glTF; each ``(name, first_face,
    end_face)`` part becomes its own mesh and node (its vertices re-indexed)."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    ranges = parts or ((name, 0, len(f)),)
    blob, views, accessors, meshes, nodes = b"", [], [], [], []
    for pname, a, b in ranges:
        pf = f[a:b]
        used, inv = np.unique(pf, return_inverse=True)
        pos = v[used].astype("<f4")
        idx = inv.reshape(-1).astype("<u4")
        for data, target, acc in (
                (pos, 34962, {"componentType": 5126, "count": len(pos), "type": "VEC3",
                              "min": pos.min(0).tolist(), "max": pos.max(0).tolist()}),
                (idx, 34963, {"componentType": 5125, "count": len(idx), "type": "SCALAR"})):
            raw = data.tobytes()
            views.append({"buffer": 0, "byteOffset": len(blob), "byteLength": len(raw),
                          "target": target})
            blob = _pad(blob + raw, b"\0")
            accessors.append(dict(acc, bufferView=len(views) - 1))
        meshes.append({"name": pname, "primitives": [{
            "attributes": {"POSITION": len(accessors) - 2}, "indices": len(accessors) - 1,
            "mode": 4}]})
        nodes.append({"name": pname, "mesh": len(meshes) - 1})
    doc = {"asset": {"version": "2.0", "generator": "tailorme"}, "scene": 0,
           "scenes": [{"name": name, "nodes": list(range(len(nodes)))}], "nodes": nodes,
           "meshes": meshes, "accessors": accessors, "bufferViews": views,
           "buffers": [{"byteLength": len(blob)}]}
    js = _pad(json.dumps(doc, separators=(",", ":")).encode(), b" ")
    body = (struct.pack("<I4s", len(js), b"JSON") + js + struct.pack("<I4s", len(blob), b"BIN\0")
            + blob)
    path = Path(path)
    with atomic_path(path) as tmp:
        tmp.write_bytes(struct.pack("<4sII", b"glTF", 2, 12 + len(body)) + body)
    return path


def read_glb(path: str | os.PathLike) -> dict:
    """``{node name: (vertices (n, 3) float32, faces (m, 3) int64)}`` of a GLB written by
    :func:`write_glb` (for tests and round trips)."""
    data = Path(path).read_bytes()
    magic, version, total = struct.unpack("<4sII", data[:12])
    if magic != b"glTF" or version != 2 or total != len(data):
        raise InvalidInputError(f"{path}: not a glTF 2.0 binary file")
    n_js = struct.unpack("<I", data[12:16])[0]
    doc = json.loads(data[20:20 + n_js])
    blob = data[20 + n_js + 8:]

    def arr(i, dtype, width):
        acc = doc["accessors"][i]
        view = doc["bufferViews"][acc["bufferView"]]
        raw = blob[view["byteOffset"]:view["byteOffset"] + view["byteLength"]]
        return np.frombuffer(raw, dtype=dtype).reshape(-1, width)

    out = {}
    for node in doc["nodes"]:
        prim = doc["meshes"][node["mesh"]]["primitives"][0]
        out[node["name"]] = (arr(prim["attributes"]["POSITION"], "<f4", 3),
                             arr(prim["indices"], "<u4", 3).astype(np.int64))
    return out


def write_any(path: Path, vertices, faces, parts=(), name: str = "mesh") -> Path:
    """Write by suffix: .glb here, .obj / .ply / .off by :func:`tailorme.core.io.write_mesh`."""
    if path.suffix.lower() == ".glb":
        return write_glb(path, vertices, faces, parts, name)
    return write_mesh(path, vertices, faces, parts)


def export_body(out_dir: str | os.PathLike, stem: str, layers: Layers, template, fmt: str = "obj",
                full_wrap: np.ndarray | None = None, bones: np.ndarray | None = None) -> list[Path]:
    """Write skin, wrap (full if given) and bones of one body; returns the paths."""
    if fmt not in FORMATS:
        raise InvalidInputError(f"unknown mesh format {fmt!r} (use {', '.join(FORMATS)})")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files = [write_any(out / f"{stem}_skin.{fmt}", layers.skin, template.skin_faces, name="skin")]
    if full_wrap is not None:
        files.append(write_any(out / f"{stem}_wrap.{fmt}", full_wrap, template.skin_faces,
                               name="skeleton_wrap"))
    else:
        files.append(write_any(out / f"{stem}_wrap.{fmt}", layers.wrap, template.wrap_faces,
                               name="skeleton_wrap"))
    if bones is not None:
        b = template.bones
        files.append(write_any(out / f"{stem}_bones.{fmt}", bones, b.faces, b.parts, "bones"))
    return files
