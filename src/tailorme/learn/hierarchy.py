"""Mesh hierarchy of the two-layer network sample (paper section 4.1; CoMA / SpiralNet++ pooling).

The sample is the cut skeleton wrap (13391 vertices, 5 boundary loops: neck, wrists, ankles)
followed by the skin (23752 vertices, closed). Each *layer* is decimated on its own, so pooling
never mixes skeleton and skin and every operator is block-diagonal over the layers; at every
level the global numbering is again "layer 0, then layer 1, ...".

Decimation is a half-edge collapse (the surviving vertex keeps its *original* position, as in
CoMA), so level ``l + 1`` is a subset of level ``l`` and down-sampling is a selection. The cost
is the area-normalised Garland-Heckbert quadric error plus ``alpha * r**2`` (``r`` a bound of the
radius of the region a vertex stands for). Guards that keep the thin parts:

* topology is preserved (link condition, no flips), boundary vertices only slide along their
  loop (plus boundary quadrics), so each cut loop keeps >= 3 vertices and no limb is swallowed;
* the last ``fps_levels`` levels are coverage-driven: a greedy k-centre selection (3 per
  boundary loop first) of the current vertices, refined, then only the others collapse; a
  repair loop swaps the worst-projected vertex in while the projection error exceeds
  ``max_error`` and the coverage stays within ``coverage_slack``;
* per-layer budgets: the default gives the wrap 84 of the 154 coarsest vertices (its limbs are
  thin and long; a prototype with 54 lost thin parts, 382 mm projection error).

Operators (index + weight arrays, applied by gathers; :meth:`Hierarchy.down_matrix` /
:meth:`Hierarchy.up_matrix` give the same as scipy sparse matrices):

* ``down[l]`` (n_{l+1},) int64: the level-``l`` index of each level-``l+1`` vertex
  (D has one-hot rows: ``x_{l+1} = x_l[down[l]]``);
* ``up_index[l]``, ``up_weight[l]`` (n_l, 3): each level-``l`` vertex as barycentric weights on
  the closest level-``l+1`` triangle of its own layer (U); kept vertices are exactly one-hot,
  so ``D @ U = I``;
* ``spirals[l]`` (n_l, spiral_length) int64, dilation 1. Ordering rule: the vertex, then its
  1-ring counter-clockwise around the angle-weighted vertex normal starting at the
  smallest-index neighbour, then the 2-ring in discovery order (walk the 1-ring in that order,
  append each one's unseen neighbours in ascending index), further rings alike; truncated.
  A short sequence is padded by repeating its entries after the centre cyclically.

Built once per template hash + :data:`ALGO_VERSION` + config, cached as ``.npz`` (no pickles).
"""

from __future__ import annotations

import json
import zipfile
from dataclasses import asdict, dataclass, field
from typing import Sequence

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from ..cache import cache_path
from ..core.io import atomic_path
from ..mesh.closest import closest_weights
from ..mesh.decimate import collapse, quadrics, select_level
from ..mesh.geometry import vertex_normals

ALGO_VERSION = "hierarchy-1"


@dataclass(frozen=True)
class HierarchyConfig:
    """How the hierarchy is built.

    ``coarsest``: vertices per layer at the last level (None: ``ceil(n / factor**n_levels)``);
    intermediate levels interpolate geometrically per layer. ``alpha`` weighs the squared
    cluster radius against the quadric error (both m^2); ``min_normal_cos`` rejects collapses
    turning a face by more than its acos; ``max_valence`` caps the surviving vertex's valence;
    ``fps_levels``, ``repairs``, ``max_error`` (m), ``coverage_slack``: the coverage-driven
    last levels (module docstring).
    """

    n_levels: int = 4
    coarsest: tuple[int, ...] | None = (84, 70)
    factor: float = 4.0
    spiral_length: int = 9
    alpha: float = 0.02
    boundary_weight: float = 10.0
    min_normal_cos: float = 0.2
    max_valence: int = 14
    fps_levels: int = 2
    repairs: int = 30
    max_error: float = 0.04
    coverage_slack: float = 0.1

    def collapse_options(self) -> dict:
        """The :func:`~tailorme.mesh.decimate.collapse` options of this config."""
        return dict(alpha=self.alpha, min_normal_cos=self.min_normal_cos,
                    max_valence=self.max_valence)

    def to_json(self) -> str:
        return json.dumps(asdict(self), sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> "HierarchyConfig":
        d = json.loads(text)
        if d.get("coarsest") is not None:
            d["coarsest"] = tuple(d["coarsest"])
        return cls(**d)


@dataclass(frozen=True, eq=False)
class Hierarchy:
    """Levels 0..L of a layered mesh (level 0 = input). Indices are global per level.

    sizes : (L+1, K) vertices per level and layer
    layer_names : K names (template: ``("wrap", "skin")``)
    vertices : per level (n_l, 3) float64 reference positions (selected level-0 positions)
    faces : per level, per layer (m, 3) int64 in *layer-local* numbering
    spirals : per level (n_l, S) int64 global indices
    down : per level l < L, (n_{l+1},) int64 selection into level l
    up_index, up_weight : per level l < L, (n_l, 3) int64 / float64 into level l + 1
    """

    sizes: np.ndarray
    layer_names: tuple[str, ...]
    vertices: tuple[np.ndarray, ...]
    faces: tuple[tuple[np.ndarray, ...], ...]
    spirals: tuple[np.ndarray, ...]
    down: tuple[np.ndarray, ...]
    up_index: tuple[np.ndarray, ...]
    up_weight: tuple[np.ndarray, ...]
    config: HierarchyConfig = field(default_factory=HierarchyConfig)
    key: str = ""

    @property
    def n_levels(self) -> int:
        """Number of down-samplings L (levels are 0..L)."""
        return len(self.down)

    def n(self, level: int) -> int:
        """Vertices at ``level`` (all layers)."""
        return int(self.sizes[level].sum())

    def offsets(self, level: int) -> np.ndarray:
        """(K+1,) start of each layer in the level's global numbering."""
        return np.concatenate([[0], np.cumsum(self.sizes[level])])

    def layer_slice(self, level: int, layer: int | str) -> slice:
        k = self.layer_names.index(layer) if isinstance(layer, str) else layer
        o = self.offsets(level)
        return slice(int(o[k]), int(o[k + 1]))

    def global_faces(self, level: int) -> np.ndarray:
        """(m, 3) faces of all layers in the level's global numbering."""
        o = self.offsets(level)
        return np.concatenate([f + o[k] for k, f in enumerate(self.faces[level])])

    def down_matrix(self, level: int) -> sp.csr_matrix:
        """D (n_{l+1}, n_l) 0/1 selection."""
        m, n = self.n(level + 1), self.n(level)
        return sp.csr_matrix((np.ones(m), (np.arange(m), self.down[level])), shape=(m, n))

    def up_matrix(self, level: int) -> sp.csr_matrix:
        """U (n_l, n_{l+1}) barycentric rows."""
        n, m = self.n(level), self.n(level + 1)
        rows = np.repeat(np.arange(n), 3)
        return sp.csr_matrix((self.up_weight[level].ravel(), (rows, self.up_index[level].ravel())),
                             shape=(n, m))

    def down_to(self, x: np.ndarray, level: int) -> np.ndarray:
        """Positions (..., n_0, 3) selected down to ``level``."""
        for l in range(level):
            x = x[..., self.down[l], :]
        return x

    def up_from(self, x: np.ndarray, level: int, to: int = 0) -> np.ndarray:
        """Positions (..., n_level, 3) interpolated up to level ``to``."""
        for l in range(level - 1, to - 1, -1):
            x = np.einsum("...nkc,nk->...nc", x[..., self.up_index[l], :], self.up_weight[l])
        return x


# --------------------------------------------------------------------------------------------
# spirals


def spirals(V: np.ndarray, F: np.ndarray, length: int = 9) -> np.ndarray:
    """(n, length) spiral sequences of one mesh (ordering rule: module docstring)."""
    n = len(V)
    i = F[:, [0, 1, 1, 2, 2, 0]].ravel()
    j = F[:, [1, 0, 2, 1, 0, 2]].ravel()
    adj = sp.csr_matrix((np.ones(i.size), (i, j)), shape=(n, n))
    adj.sum_duplicates()
    adj.sort_indices()
    ptr, ind = adj.indptr, adj.indices.astype(np.int64)
    rows = np.repeat(np.arange(n), np.diff(ptr))
    nrm = vertex_normals(V, F) if len(F) else np.zeros((n, 3))
    d = V[ind] - V[rows]
    d -= np.einsum("ij,ij->i", d, nrm[rows])[:, None] * nrm[rows]
    first = np.minimum(ptr[:-1], max(len(ind) - 1, 0))
    e1 = d[first] / np.maximum(np.linalg.norm(d[first], axis=1), 1e-300)[:, None]
    e2 = np.cross(nrm, e1)
    ang = np.arctan2(np.einsum("ij,ij->i", d, e2[rows]), np.einsum("ij,ij->i", d, e1[rows]))
    ang = np.mod(ang, 2 * np.pi)
    ang[ptr[:-1][np.diff(ptr) > 0]] = -1.0  # the smallest-index neighbour starts the ring
    order = np.lexsort((ang, rows))
    ring1 = ind[order].tolist()
    sorted_nb = ind.tolist()
    ptr = ptr.tolist()
    out = np.empty((n, length), dtype=np.int64)
    for v in range(n):
        seq = [v]
        seen = {v}
        frontier = ring1[ptr[v]:ptr[v + 1]]
        seq.extend(frontier)
        seen.update(frontier)
        while len(seq) < length and frontier:
            nxt = []
            for w in frontier:
                for x in sorted_nb[ptr[w]:ptr[w + 1]]:
                    if x not in seen:
                        seen.add(x)
                        nxt.append(x)
            seq.extend(nxt)
            frontier = nxt
        if len(seq) < length:
            tail = seq[1:] or [v]
            seq = seq + [tail[t % len(tail)] for t in range(length - len(seq))]
        out[v] = seq[:length]
    return out


# --------------------------------------------------------------------------------------------
# building and caching


def level_sizes(n0: Sequence[int], cfg: HierarchyConfig) -> np.ndarray:
    """(L+1, K) target vertex counts."""
    n0 = np.asarray(n0, dtype=np.float64)
    L = cfg.n_levels
    last = (np.ceil(n0 / cfg.factor ** L) if cfg.coarsest is None
            else np.asarray(cfg.coarsest, dtype=np.float64))
    if len(last) != len(n0):
        raise ValueError(f"coarsest has {len(last)} sizes for {len(n0)} layers")
    t = np.arange(L + 1)[:, None] / L
    sizes = np.rint(n0 * (last / n0) ** t).astype(np.int64)
    sizes[-1] = last.astype(np.int64)
    return sizes


def build_layered(layers: Sequence[tuple[np.ndarray, np.ndarray]], names: Sequence[str],
                  cfg: HierarchyConfig | None = None, key: str = "") -> Hierarchy:
    """Build the hierarchy of arbitrary layers ``[(vertices (n,3), faces (m,3)), ...]``."""
    cfg = cfg or HierarchyConfig(coarsest=None)
    layers = [(np.asarray(V, dtype=np.float64), np.asarray(F, dtype=np.int64)) for V, F in layers]
    sizes = level_sizes([len(V) for V, _ in layers], cfg)
    L = cfg.n_levels
    keep = [[np.arange(len(V))] for V, _ in layers]   # level -> level-0 indices, per layer
    faces = [[F] for _, F in layers]
    for k, (V0, F0) in enumerate(layers):
        Q, A = quadrics(V0, F0, cfg.boundary_weight)
        R = np.zeros(len(V0))
        for l in range(1, L + 1):
            cur, fc = keep[k][-1], faces[k][-1]
            args = (V0[cur], fc, Q, A, R, int(sizes[l, k]))
            if l > L - cfg.fps_levels:
                kp, fc, Q, A, R, _ = select_level(V0, *args, **cfg.collapse_options(),
                                                  repairs=cfg.repairs, max_error=cfg.max_error,
                                                  coverage_slack=cfg.coverage_slack)
            else:
                kp, fc, Q, A, R, _ = collapse(*args, **cfg.collapse_options())
            keep[k].append(cur[kp])
            faces[k].append(fc)
    verts, spir, down, up_i, up_w = [], [], [], [], []
    for l in range(L + 1):
        o = np.concatenate([[0], np.cumsum(sizes[l])])
        verts.append(np.concatenate([layers[k][0][keep[k][l]] for k in range(len(layers))]))
        spir.append(np.concatenate([spirals(verts[l][o[k]:o[k + 1]], faces[k][l], cfg.spiral_length)
                                    + o[k] for k in range(len(layers))]))
        if l == 0:
            continue
        op = np.concatenate([[0], np.cumsum(sizes[l - 1])])
        d, ui, uw = [], [], []
        for k in range(len(layers)):
            pos = np.searchsorted(keep[k][l - 1], keep[k][l])
            d.append(pos + op[k])
            i, w = closest_weights(verts[l - 1][op[k]:op[k + 1]], verts[l][o[k]:o[k + 1]],
                                   faces[k][l], vertex_of=pos)
            ui.append(i + o[k])
            uw.append(w)
        down.append(np.concatenate(d))
        up_i.append(np.concatenate(ui))
        up_w.append(np.concatenate(uw))
    return Hierarchy(sizes=sizes, layer_names=tuple(names), vertices=tuple(verts),
                     faces=tuple(tuple(faces[k][l] for k in range(len(layers))) for l in range(L + 1)),
                     spirals=tuple(spir), down=tuple(down), up_index=tuple(up_i),
                     up_weight=tuple(up_w), config=cfg, key=key)


def build_hierarchy(template, cfg: HierarchyConfig | None = None) -> Hierarchy:
    """Build (no cache) the hierarchy of the network sample: wrap, then skin."""
    cfg = cfg or HierarchyConfig()
    return build_layered([(template.mean_wrap, template.wrap_faces),
                          (template.mean_skin, template.skin_faces)], ("wrap", "skin"), cfg,
                         key=_key(template, cfg))


def _key(template, cfg: HierarchyConfig) -> str:
    return f"{template.hash}:{ALGO_VERSION}:{cfg.to_json()}"


def save(h: Hierarchy, path) -> None:
    arrays = {"sizes": h.sizes, "layer_names": np.asarray(h.layer_names),
              "config": np.asarray(h.config.to_json()), "key": np.asarray(h.key)}
    for l in range(len(h.vertices)):
        arrays[f"vertices_{l}"] = h.vertices[l]
        arrays[f"spirals_{l}"] = h.spirals[l]
        for k, f in enumerate(h.faces[l]):
            arrays[f"faces_{l}_{k}"] = f
    for l in range(h.n_levels):
        arrays[f"down_{l}"] = h.down[l]
        arrays[f"up_index_{l}"] = h.up_index[l]
        arrays[f"up_weight_{l}"] = h.up_weight[l]
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, **arrays)


def load(path) -> Hierarchy:
    with np.load(path, allow_pickle=False) as z:
        sizes = z["sizes"]
        L, K = sizes.shape[0] - 1, sizes.shape[1]
        return Hierarchy(
            sizes=sizes, layer_names=tuple(str(s) for s in z["layer_names"]),
            vertices=tuple(z[f"vertices_{l}"] for l in range(L + 1)),
            faces=tuple(tuple(z[f"faces_{l}_{k}"] for k in range(K)) for l in range(L + 1)),
            spirals=tuple(z[f"spirals_{l}"] for l in range(L + 1)),
            down=tuple(z[f"down_{l}"] for l in range(L)),
            up_index=tuple(z[f"up_index_{l}"] for l in range(L)),
            up_weight=tuple(z[f"up_weight_{l}"] for l in range(L)),
            config=HierarchyConfig.from_json(str(z["config"])), key=str(z["key"]))


def hierarchy(template, cfg: HierarchyConfig | None = None) -> Hierarchy:
    """The template's hierarchy: from memory, else the on-disk cache, else built and cached."""
    cfg = cfg or HierarchyConfig()
    key = _key(template, cfg)
    mem = template.derived("hierarchy", dict)
    if key in mem:
        return mem[key]
    path = cache_path("hierarchy", key)
    h = None
    if path.is_file():
        try:
            h = load(path)
            if h.key != key:
                h = None
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile):
            h = None
    if h is None:
        h = build_hierarchy(template, cfg)
        save(h, path)
    mem[key] = h
    return h


# --------------------------------------------------------------------------------------------
# diagnostics


def _stats(err: np.ndarray) -> dict:
    return {"mean_mm": float(err.mean() * 1e3), "max_mm": float(err.max() * 1e3)}


def roundtrip_errors(h: Hierarchy, x: np.ndarray | None = None) -> dict:
    """Reconstruction errors of the pooling operators on positions ``x`` (n_0, 3) in metres.

    ``"roundtrip"[L][layer]``: x -> down to level L -> up to level 0, against x;
    ``"one_level"[l][layer]``: level l-1 positions -> down one level -> up one level, against
    themselves (the projection error of level l-1 onto the level-l mesh);
    ``"coverage"[l][layer]``: distance of each level-0 vertex to the nearest level-l vertex of
    its layer (``max_mm`` is the coverage radius: every part within it is represented).
    Each entry is ``{"mean_mm", "max_mm"}``. ``x`` defaults to the reference positions.
    """
    x = h.vertices[0] if x is None else np.asarray(x, dtype=np.float64)
    out = {"roundtrip": {}, "one_level": {}, "coverage": {}}
    for lev in range(1, h.n_levels + 1):
        xl = h.down_to(x, lev)
        rt = np.linalg.norm(h.up_from(xl, lev) - x, axis=-1)
        prev = h.down_to(x, lev - 1)
        ol = np.linalg.norm(h.up_from(xl, lev, lev - 1) - prev, axis=-1)
        out["roundtrip"][lev], out["one_level"][lev], out["coverage"][lev] = {}, {}, {}
        for k, name in enumerate(h.layer_names):
            s0, sl, sp_ = h.layer_slice(0, k), h.layer_slice(lev, k), h.layer_slice(lev - 1, k)
            out["roundtrip"][lev][name] = _stats(rt[s0])
            out["one_level"][lev][name] = _stats(ol[sp_])
            dist, _ = cKDTree(xl[sl]).query(x[s0])
            out["coverage"][lev][name] = _stats(dist)
    return out
