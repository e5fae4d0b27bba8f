"""The tetrahedral soft-tissue layer between skeleton wrap and skin (paper section 3.2).

The 26552 skin faces that have a skeleton-wrap counterpart span prisms (wrap triangle below,
skin triangle above). Each prism is split into three tetrahedra, 79656 in all, over the nodes of
the network sample: node ``a`` < 13391 is cut-wrap vertex ``a``, node ``13391 + v`` is skin
vertex ``v``.

Consistent split. A prism's split is fixed by the order of its three corners under one global
rank of the cut-wrap vertices: with corners sorted i < j < k (wrap a, skin b) the tets are
``(a_i,a_j,a_k,b_k), (a_i,a_j,b_k,b_j), (a_i,b_i,b_j,b_k)``; every quad diagonal then runs from
the lower-ranked wrap vertex to the higher-ranked skin vertex, so two prisms sharing a quad
split it alike and no tet face is shared by more than two tets, whatever the rank. Orientation
is fixed combinatorially (parity of the sort), never from the geometry, so inverted elements
stay visible.

The mean template has inverted tets under the naive rank (vertex index): 142. A greedy re-rank
permutes the rank values of the corners of prisms holding inverted tets whenever that lowers
the inversion count of all prisms touching them; the result (cached per template) is reported
by :func:`soft_tissue_layer`. Prisms that no split makes positive remain; the transfer weights
elements by ``|volume|`` and so stays well posed.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from ..cache import cache_path
from ..core.io import atomic_path
from ..core.template import N_WRAP, Template

SPLIT_VERSION = "greedy-rank-v1"

# tets of a prism as (layer, corner-slot) with layer 0 = wrap, 1 = skin; corner slots 0, 1, 2
# are the corners sorted by rank
_TET_PATTERN = np.array([
    [(0, 0), (0, 1), (0, 2), (1, 2)],
    [(0, 0), (0, 1), (1, 2), (1, 1)],
    [(0, 0), (1, 0), (1, 1), (1, 2)],
])
_PERMS = np.array(list(itertools.permutations(range(3))))
_PARITY = np.array([1, -1, -1, 1, 1, -1])  # sign of each permutation in _PERMS order


@dataclass(frozen=True, eq=False)
class SoftTissueLayer:
    """The tet mesh of the soft tissue.

    Attributes
    ----------
    tets : (79656, 4) node indices into the (37143,) sample numbering
    tet_prism : (79656,) prism (= cut-wrap face) of each tet; tets are stored prism-major
    rank : (13391,) global rank of the cut-wrap vertices used for the split
    inverted_naive : inverted tets of the mean with the naive rank (vertex index)
    inverted_mean : inverted tets of the mean with ``rank``
    """

    tets: np.ndarray
    tet_prism: np.ndarray
    rank: np.ndarray
    inverted_naive: int
    inverted_mean: int

    def signed_volumes(self, sample: np.ndarray) -> np.ndarray:
        """(..., 79656) signed tet volumes of a (..., 37143, 3) sample, m^3."""
        return tet_volumes(sample, self.tets)

    def count_inverted(self, sample: np.ndarray) -> np.ndarray | int:
        """Number of tets with negative volume in a (..., 37143, 3) sample."""
        n = (self.signed_volumes(sample) < 0).sum(axis=-1)
        return int(n) if np.ndim(n) == 0 else n


def tet_volumes(x: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """Signed volume det[x1-x4, x2-x4, x3-x4] / 6 of each tet, (..., T)."""
    p = x[..., tets, :]
    e = p[..., :3, :] - p[..., 3:4, :]
    return np.einsum("...i,...i->...", e[..., 0, :], np.cross(e[..., 1, :], e[..., 2, :])) / 6.0


def _prism_corners(template: Template) -> tuple[np.ndarray, np.ndarray]:
    """(P, 3) wrap nodes and (P, 3) skin nodes of each prism, corners aligned."""
    wrap = template.wrap_faces
    skin = N_WRAP + template.skin_faces[template.prism_faces]
    return wrap, skin


def _split(wrap: np.ndarray, skin: np.ndarray, rank: np.ndarray, sign: int) -> np.ndarray:
    """(P, 3, 4) tets of prisms given corner ranks; ``sign`` fixes the global orientation."""
    order = np.argsort(rank[wrap], axis=1, kind="stable")
    layers = np.stack([np.take_along_axis(wrap, order, 1), np.take_along_axis(skin, order, 1)], 1)
    tets = layers[:, _TET_PATTERN[..., 0], _TET_PATTERN[..., 1]]  # (P, 3, 4)
    # parity of the sorting permutation: odd permutations flip orientation
    perm_id = (order[:, :, None] == _PERMS.T[None]).all(axis=1).argmax(axis=1)
    flip = (_PARITY[perm_id] * sign) < 0
    tets[flip] = tets[flip][:, :, [1, 0, 2, 3]]
    return tets


def _orientation_sign(wrap, skin, x) -> int:
    tets = _split(wrap, skin, np.arange(N_WRAP), 1).reshape(-1, 4)
    return 1 if np.median(tet_volumes(x, tets)) > 0 else -1


def _inverted_per_prism(wrap, skin, rank, sign, x) -> np.ndarray:
    return (tet_volumes(x, _split(wrap, skin, rank, sign)) < 0).sum(axis=1)


def _greedy_rank(wrap, skin, sign, x, max_passes: int = 10) -> np.ndarray:
    rank = np.arange(N_WRAP, dtype=np.float64)
    incident = [[] for _ in range(N_WRAP)]
    for p, tri in enumerate(wrap.tolist()):
        for a in tri:
            incident[a].append(p)
    for _ in range(max_passes):
        bad = np.flatnonzero(_inverted_per_prism(wrap, skin, rank, sign, x) > 0)
        changed = False
        for p in bad:
            corners = wrap[p]
            nb = np.unique(np.concatenate([incident[a] for a in corners]))
            values = rank[corners].copy()
            best, best_perm = None, None
            for perm in _PERMS:
                rank[corners] = values[perm]
                cnt = _inverted_per_prism(wrap[nb], skin[nb], rank, sign, x).sum()
                if best is None or cnt < best:
                    best, best_perm = cnt, perm
            rank[corners] = values[best_perm]
            changed |= not np.array_equal(best_perm, [0, 1, 2])
        if not changed:
            break
    return np.argsort(np.argsort(rank, kind="stable"), kind="stable").astype(np.int64)


def soft_tissue_layer(template: Template) -> SoftTissueLayer:
    """Build (or load from the cache) the tet mesh of the mean soft tissue."""
    return template.derived("soft_tissue", lambda: _build_layer(template))


def _build_layer(template: Template) -> SoftTissueLayer:
    wrap, skin = _prism_corners(template)
    x = np.concatenate([template.mean_wrap, template.mean_skin])
    sign = _orientation_sign(wrap, skin, x)
    path = cache_path("soft_tissue", template.hash, SPLIT_VERSION, suffix=".npz")
    rank = None
    if path.is_file():
        try:
            with np.load(path, allow_pickle=False) as z:
                rank = z["rank"]
        except (OSError, ValueError, KeyError):
            rank = None
    if rank is None or rank.shape != (N_WRAP,):
        rank = _greedy_rank(wrap, skin, sign, x)
        with atomic_path(path) as tmp:
            with open(tmp, "wb") as fh:
                np.savez(fh, rank=rank)
    tets = _split(wrap, skin, rank, sign)
    naive = int(_inverted_per_prism(wrap, skin, np.arange(N_WRAP), sign, x).sum())
    layer = SoftTissueLayer(
        tets=tets.reshape(-1, 4),
        tet_prism=np.repeat(np.arange(len(wrap)), 3),
        rank=rank,
        inverted_naive=naive,
        inverted_mean=int((tet_volumes(x, tets) < 0).sum()),
    )
    return layer
