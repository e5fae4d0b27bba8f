"""Stitching a region of one skin onto another by differential coordinates.

Used to put a scan's own head back onto an edited body (paper section 6.4) and to attach the
excluded region E of a skeleton-only subject to its transferred skin. The free region keeps the *shape* of the source (its Laplacian coordinates)
and meets the locked rest of the body continuously:

    L_ff x_f = delta_f - L_fl x_l,

where delta_f are the source's Laplacian coordinates on the free set. Edges that cross the seam
take their edge vector from a ``seam`` reference (default: the source itself, right for a
complete scan; the mean skin for a source that is not continuous with a body, such as the E
part of an artist wrap). L is the cotangent Laplacian of the template's mean skin
(:func:`~tailorme.mesh.geometry.cotan_laplacian`, weights clamped at 0 so the system stays
definite). The matrix depends only on the template and the free set, so it is
factorised once per :class:`DifferentialStitcher`.
"""

from __future__ import annotations

import numpy as np

from ..core.layers import check_points
from ..core.template import N_SKIN, Template
from ..mesh.geometry import cotan_laplacian
from ..mesh.solvers import SPDSolver


class DifferentialStitcher:
    """Replace the vertices ``free`` of a skin by those of a source skin, keeping the source's
    shape and the body's boundary.

    Parameters
    ----------
    template : supplies the triangulation and the rest geometry for the weights
    free : (k,) skin vertex indices to replace (e.g. ``template.head`` or ``template.excluded``)
    """

    def __init__(self, template: Template, free: np.ndarray):
        self.template = template
        self.free = np.unique(np.asarray(free, dtype=np.int64))
        mask = np.zeros(N_SKIN, dtype=bool)
        mask[self.free] = True
        self.locked = np.flatnonzero(~mask)
        self.L = cotan_laplacian(template.mean_skin, template.skin_faces)
        L_free = self.L[self.free]
        self.L_fl = L_free[:, self.locked].tocsr()
        self.W_ff = L_free[:, self.free].tocsr()
        self.W_ff.setdiag(0.0)
        self.W_ff.eliminate_zeros()
        self.W_fl = self.L_fl
        self.d_ff = np.asarray(self.W_ff.sum(axis=1)).ravel()
        self.d_fl = np.asarray(self.W_fl.sum(axis=1)).ravel()
        self.solver = SPDSolver(-L_free[:, self.free])

    def __call__(self, body: np.ndarray, source: np.ndarray,
                 seam: np.ndarray | None = None) -> np.ndarray:
        """(23752, 3) skin: ``body`` outside the free set, ``source``'s shape inside it.

        ``source`` needs valid positions on the free set; ``seam`` (default ``source``) supplies
        the edge vectors of edges between the free set and the rest.
        """
        body = check_points("body skin", body, N_SKIN)
        source = check_points("source skin", source, N_SKIN)
        seam = source if seam is None else check_points("seam reference", seam, N_SKIN)
        f, lk = self.free, self.locked
        # sum_j w_ij (s_j - s_i) over free neighbours, plus seam edge vectors to locked ones
        delta = self.W_ff @ source[f] - self.d_ff[:, None] * source[f]
        delta += self.W_fl @ seam[lk] - self.d_fl[:, None] * seam[f]
        out = body.copy()
        out[f] = self.solver.solve(-(delta - self.L_fl @ body[lk]))
        return out
