"""Volumetric deformation transfer: the soft tissue of subject i on the skeleton of subject j.

Paper section 3.2, Eq. (1)-(2). Per tet t of the soft-tissue layer (:mod:`tailorme.population.soft_tissue`)

    F^t = R_j^t (R_ref^t)^T E_i^t (E_mu^t)^-1,          ref = mu (paper) or i (``frames="source"``)

with E the edge matrix (x1-x4, x2-x4, x3-x4) and R an orthonormal frame of the tet's skeleton
triangle (first edge, normal, their cross product). The default is ``frames="source"``: on the
open population's ground truth (bench/cartesian_fidelity.py, 20 x 20 held-out pairs per sex)
it is 2-3x closer than the paper's ``frames="mean"`` (mean skin error 3.2 / 4.5 mm female /
male against 8.7 / 9.5 mm), because E_i E_mu^-1 already contains the rotation of i's own
skeleton, which the paper's R_mu^T does not remove. The skin follows from the least-squares
system  (G^T D G) X_j = G^T D F  with D the tet volumes (|vol|, robust to the mean's few inverted
elements) and Dirichlet values on the skeleton wrap of j and on the excluded region E, taken
from j. ``frames="source"`` makes a body's tissue on its own skeleton reproduce it exactly.

Blend into E. Near E the target gradients are interpolated towards the gradients of mean -> j,
F^t <- (1 - w^t) F^t + w^t E_j^t (E_mu^t)^-1, so the transferred skin meets j's head, hands and
toes smoothly. The weight falls off with the edge-path (geodesic) distance d of the tet's skin
triangle to E on the mean skin: w = 1 - smoothstep(d / blend_width), smoothstep(s) = 3s^2 - 2s^3
on [0, 1], i.e. w = 1 at E, 0 beyond ``blend_width`` (default 5 cm).

Cost. G, D, G^T D G and the factorisation depend only on the mean, so they are built once in
:class:`VolumetricTransfer`; a transfer assembles a right-hand side (two sparse products and a
per-tet 3x3 rotation) and back-substitutes. :meth:`VolumetricTransfer.batch` does many pairs in
one pass.
"""

from __future__ import annotations

import warnings
from typing import Literal, Sequence

import numpy as np
import scipy.sparse as sp
import torch

from ..mesh.kernels import rotated_prisms

from ..errors import InvalidInputError
from ..mesh.geometry import face_normals, geodesic_distance_to
from ..core.layers import Layers, check_points
from .soft_tissue import SoftTissueLayer, soft_tissue_layer
from ..mesh.solvers import SPDSolver
from ..core.template import N_SAMPLE, N_WRAP, Template

Frames = Literal["mean", "source"]

#: A pair whose skin lies inside its wrap (along the wrap normal) at more than this fraction of
#: the wrap vertices is rejected; the mean template has a few such vertices (thick, twisted
#: prisms), a swapped or broken pair has thousands.
MAX_INSIDE_FRACTION = 0.05


def triangle_frames(wrap: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(..., m, 3, 3) orthonormal frames [e1 | e2 | n] (columns) of triangles of (..., n, 3)."""
    a, b, c = wrap[..., faces[:, 0], :], wrap[..., faces[:, 1], :], wrap[..., faces[:, 2], :]
    e1 = b - a
    n = np.cross(e1, c - a)
    e1 = e1 / np.linalg.norm(e1, axis=-1, keepdims=True)
    n = n / np.linalg.norm(n, axis=-1, keepdims=True)
    return np.stack([e1, np.cross(n, e1), n], axis=-1)


def smoothstep(s: np.ndarray) -> np.ndarray:
    s = np.clip(s, 0.0, 1.0)
    return s * s * (3.0 - 2.0 * s)


def inside_fraction(template: Template, layers: Layers) -> float:
    """Fraction of cut-wrap vertices whose skin lies on the inner side of the wrap normal."""
    fn = face_normals(layers.wrap, template.wrap_faces, normalize=False)
    n = _vertex_face_incidence(template) @ fn  # area-weighted vertex normals
    d = np.einsum("ij,ij->i", layers.skin[template.cut_to_full] - layers.wrap, n)
    return float((d < 0).mean())


def _vertex_face_incidence(template: Template) -> sp.csr_matrix:
    def build():
        f = template.wrap_faces
        rows = f.ravel()
        cols = np.repeat(np.arange(len(f)), 3)
        return sp.csr_matrix((np.ones(rows.size), (rows, cols)), shape=(N_WRAP, len(f)))

    return template.derived("wrap_vertex_face", build)


def check_pair(template: Template, layers: Layers, name: str) -> None:
    """Reject a pair whose skeleton wrap lies outside its skin."""
    frac = inside_fraction(template, layers)
    if frac > MAX_INSIDE_FRACTION:
        raise InvalidInputError(
            f"{name}: the skeleton wrap lies outside its skin at {100 * frac:.1f}% of its "
            f"vertices (swapped layers or a wrap that does not belong to this skin?)")


class VolumetricTransfer:
    """Prefactored volumetric deformation transfer on one template (build once, apply many).

    Parameters
    ----------
    template : the template whose mean defines the rest state
    frames : ``"source"`` (default, F = R_j R_i^T E_i E_mu^-1) or ``"mean"`` (the paper's
        F = R_j R_mu^T E_i E_mu^-1)
    blend_width : fall-off distance of the blend weights w^t from E, metres (0 disables)
    check : validate that every input wrap lies inside its skin

    Examples
    --------
    >>> vt = VolumetricTransfer(load_template())
    >>> out = vt(tissue_of=subject_i, skeleton_of=subject_j)          # Layers
    >>> outs = vt.batch([subject_i, ...], [subject_j, ...])            # list of Layers
    """

    def __init__(self, template: Template, frames: Frames = "source", blend_width: float = 0.05,
                 check: bool = True, backend: str = "auto"):
        if frames not in ("mean", "source"):
            raise ValueError(f"unknown frames {frames!r} (use 'mean' or 'source')")
        self.template = template
        self.frames = frames
        self.blend_width = float(blend_width)
        self.check = check
        self.layer: SoftTissueLayer = soft_tissue_layer(template)
        tets = self.layer.tets
        n_nodes = N_SAMPLE
        x_mu = np.concatenate([template.mean_wrap, template.mean_skin])
        p = x_mu[tets]
        e_mu = np.stack([p[:, 0] - p[:, 3], p[:, 1] - p[:, 3], p[:, 2] - p[:, 3]], axis=-1)
        vol = np.abs(np.linalg.det(e_mu)) / 6.0
        # gradient operator: F^t[c, k] = sum_a C^t[a, k] x_a[c], C = [I; -1 -1 -1] E_mu^-1
        sel = np.concatenate([np.eye(3), -np.ones((1, 3))])
        coef = np.einsum("ab,tbk->tak", sel, np.linalg.inv(e_mu))  # (T, 4, 3)
        n_t = len(tets)
        rows = np.broadcast_to(3 * np.arange(n_t)[:, None, None] + np.arange(3), (n_t, 4, 3))
        cols = np.broadcast_to(tets[:, :, None], (n_t, 4, 3))
        G = sp.csr_matrix((coef.ravel(), (rows.ravel(), cols.ravel())), shape=(3 * n_t, n_nodes))
        GtD = (G.T @ sp.diags(np.repeat(vol, 3))).tocsr()
        A = (GtD @ G).tocsr()
        fixed = np.zeros(n_nodes, dtype=bool)
        fixed[:N_WRAP] = True
        fixed[N_WRAP + template.excluded] = True
        self.free = np.flatnonzero(~fixed)
        self.fixed = np.flatnonzero(fixed)
        self.free_skin = self.free - N_WRAP
        self.A_fc = A[self.free][:, self.fixed].tocsr()
        self.solver = SPDSolver(A[self.free][:, self.free], backend=backend)
        # Right-hand side operator on per-prism node copies: G^T D F = K Y, where Y holds each
        # prism's 6 nodes after the rotation R_j R_ref^T (E is linear in the nodes, so rotating
        # the nodes rotates every tet's gradient of that prism).
        n_p = len(template.wrap_faces)
        self.prism_nodes = np.concatenate(
            [template.wrap_faces, N_WRAP + template.skin_faces[template.prism_faces]], axis=1)
        tet_prism = self.layer.tet_prism
        slot = (tets[:, :, None] == self.prism_nodes[tet_prism][:, None, :]).argmax(axis=2)
        local = 6 * tet_prism[:, None] + slot  # (T, 4) column of each tet node in Y
        g_local = sp.csr_matrix(
            (coef.ravel(), (rows.ravel(), np.broadcast_to(local[:, :, None], (n_t, 4, 3)).ravel())),
            shape=(3 * n_t, 6 * n_p))
        self.K = _torch_csr((GtD[self.free] @ g_local).tocsr())
        self.frames_mu = triangle_frames(template.mean_wrap, template.wrap_faces)
        # blend weights w (per prism) towards the mean -> j gradients near E
        if self.blend_width > 0:
            d = geodesic_distance_to(template.mean_skin, template.skin_faces, template.excluded)
            skin_tri = template.skin_faces[template.prism_faces]
            self.weights = 1.0 - smoothstep(d[skin_tri].mean(axis=1) / self.blend_width)
        else:
            self.weights = np.zeros(n_p)

    # ------------------------------------------------------------------------------------
    @property
    def n_free(self) -> int:
        """Number of free skin vertices (skin outside E)."""
        return len(self.free)

    def __call__(self, tissue_of: Layers, skeleton_of: Layers) -> Layers:
        """The soft tissue of ``tissue_of`` on the skeleton of ``skeleton_of``."""
        return self.batch([tissue_of], [skeleton_of])[0]

    def batch(self, tissue_of: Sequence[Layers], skeleton_of: Sequence[Layers]) -> list[Layers]:
        """Transfer many pairs at once: tissue of ``tissue_of[b]`` on skeleton of
        ``skeleton_of[b]``. Donors repeated in the lists (the same object) are prepared once.
        Returns a list of Layers (wrap = that of the skeleton donor)."""
        if len(tissue_of) != len(skeleton_of):
            raise InvalidInputError(
                f"{len(tissue_of)} tissue donors but {len(skeleton_of)} skeleton donors")
        ti, tissues = _unique(tissue_of)
        sj, skeletons = _unique(skeleton_of)
        skins = self.transfer_samples(np.stack([ly.sample() for ly in tissues]),
                                      np.stack([ly.sample() for ly in skeletons]), ti, sj)
        return [Layers(ly.wrap, s) for ly, s in zip(skeleton_of, skins)]

    def product(self, tissue_of: Sequence[Layers], skeleton_of: Sequence[Layers]) -> np.ndarray:
        """Cartesian product: (len(tissue_of), len(skeleton_of), 23752, 3) transferred skins."""
        src = np.stack([ly.sample() for ly in tissue_of])
        dst = np.stack([ly.sample() for ly in skeleton_of])
        pi, pj = np.meshgrid(np.arange(len(src)), np.arange(len(dst)), indexing="ij")
        out = self.transfer_samples(src, dst, pi.ravel(), pj.ravel())
        return out.reshape(len(src), len(dst), -1, 3)

    def skeleton_only(self, full_wrap: np.ndarray) -> Layers:
        """Layers for a subject known only by its full skeleton wrap (23752, 3).

        The artist templates (``template_{male,female}_skel.off``) are such subjects: inside E
        their wrap is a skin. The mean soft tissue is transferred onto the cut wrap (without
        the E blend, which would need the subject's skin), then the full wrap's E is stitched
        on by differential coordinates (:mod:`tailorme.population.stitch`), keeping its shape and meeting
        the transferred skin continuously (seam edges as in the mean skin).
        """
        from .stitch import DifferentialStitcher

        t = self.template
        full_wrap = check_points("full skeleton wrap", full_wrap, t.n_skin)
        wrap = full_wrap[t.cut_to_full]
        dst = np.concatenate([wrap, full_wrap])[None]
        src = Layers.mean(t).sample()[None]
        body = self.transfer_samples(src, dst, blend=False, check=False)[0]
        stitch = t.derived("stitch_excluded", lambda: DifferentialStitcher(t, t.excluded))
        return Layers(wrap, stitch(body, full_wrap, seam=t.mean_skin))

    def transfer_samples(self, src: np.ndarray, dst: np.ndarray, pair_i=None,
                         pair_j=None, blend: bool = True, check: bool | None = None) -> np.ndarray:
        """Array core of :meth:`batch`.

        Parameters
        ----------
        src : (I, 37143, 3) samples (wrap, then skin) of the tissue donors
        dst : (J, 37143, 3) samples of the skeleton donors
        pair_i, pair_j : (B,) donor indices of each pair (default: pair b = (src[b], dst[b]))

        Returns
        -------
        (B, 23752, 3) transferred skins; E (and the wrap) are the skeleton donor's.
        """
        src = _check_samples("tissue donors", src)
        dst = _check_samples("skeleton donors", dst)
        if pair_i is None:
            if len(src) != len(dst):
                raise InvalidInputError(f"{len(src)} tissue donors but {len(dst)} skeleton donors")
            pair_i = pair_j = np.arange(len(src))
        pair_i = np.asarray(pair_i, dtype=np.int64)
        pair_j = np.asarray(pair_j, dtype=np.int64)
        if self.check if check is None else check:
            for name, xs in (("tissue donor", src), ("skeleton donor", dst)):
                for b, x in enumerate(xs):
                    check_pair(self.template, Layers.from_sample(x), f"{name} {b}")
        n_b = len(pair_i)
        y = np.empty((6 * len(self.prism_nodes), 3 * n_b))
        rotated_prisms(src, dst, pair_i, pair_j, self.prism_nodes, self.frames_mu,
                       self.weights if blend else np.zeros_like(self.weights),
                       self.frames == "source", y)
        rhs = (self.K @ torch.from_numpy(y)).numpy()
        x_fixed = dst[pair_j][:, self.fixed].transpose(1, 0, 2).reshape(len(self.fixed), -1)
        rhs -= self.A_fc @ x_fixed
        x = self.solver.solve(rhs)  # (n_free, 3B)
        skins = dst[pair_j, N_WRAP:].copy()
        skins[:, self.free_skin] = x.reshape(-1, n_b, 3).transpose(1, 0, 2)
        return skins


def _check_samples(name: str, x: np.ndarray) -> np.ndarray:
    x = np.ascontiguousarray(x, dtype=np.float64)
    if x.ndim != 3 or x.shape[1:] != (N_SAMPLE, 3):
        raise InvalidInputError(f"{name} must be (n, {N_SAMPLE}, 3) samples, got {x.shape}")
    if not np.isfinite(x).all():
        raise InvalidInputError(f"{name} contain NaN or infinite coordinates")
    return x


def _unique(items: Sequence[Layers]) -> tuple[np.ndarray, list[Layers]]:
    """Index of each item into the list of distinct objects (by identity)."""
    seen: dict[int, int] = {}
    uniq: list[Layers] = []
    idx = np.empty(len(items), dtype=np.int64)
    for k, ly in enumerate(items):
        if id(ly) not in seen:
            seen[id(ly)] = len(uniq)
            uniq.append(ly)
        idx[k] = seen[id(ly)]
    return idx, uniq


def _torch_csr(m: sp.csr_matrix) -> "torch.Tensor":
    """scipy CSR -> torch CSR (torch's spmm uses both cores; scipy's one)."""
    m.sort_indices()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # "beta" notice; the invariants hold
        return torch.sparse_csr_tensor(torch.from_numpy(m.indptr.astype(np.int64)),
                                       torch.from_numpy(m.indices.astype(np.int64)),
                                       torch.from_numpy(m.data), size=m.shape)
