"""Post-processing of decoded layers (paper section 5): face symmetry, smoothing, bones.

* :func:`symmetrize_face`: y-coordinates of left/right head vertex pairs pulled together,
  y_i' = a y_i + (1 - a) y_j with the paper's a = 3/4 (the viewer uses 5/8: ``a=0.625``).
* :func:`smooth_skin`: one explicit uniform-Laplacian step (paper: "one explicit smoothing
  step"), x_i += 0.5 (mean of neighbours - x_i), with E and the armpit band locked.
* :class:`BoneEmbedding`: the high-resolution bones carried by a triharmonic RBF warp whose
  centres sit on the template's full skeleton wrap (paper 5.3); the system depends on the
  template only and is factorised once, each new wrap costs one back-substitution.

Collision resolution (5.2) lives in :mod:`tailorme.collision`.
"""

from __future__ import annotations

import numpy as np

from .geometry import uniform_laplacian
from .layers import Layers, check_points
from .rbf import TriharmonicWarp, farthest_point_sampling
from .template import N_SKIN, Template

#: Paper's face-symmetry blend (reference viewer: 0.625).
FACE_BLEND = 0.75


def symmetrize_face(skin: np.ndarray, template: Template, blend: float = FACE_BLEND) -> np.ndarray:
    """(23752, 3) skin whose head pairs (i, j) get y_i' = blend y_i + (1 - blend) y_j."""
    skin = check_points("skin", skin, N_SKIN).copy()
    i, j = template.mirror_pairs[template.mirror_pairs[:, 0] != template.mirror_pairs[:, 1]].T
    yi, yj = skin[i, 1].copy(), skin[j, 1].copy()
    skin[i, 1] = blend * yi + (1.0 - blend) * yj
    skin[j, 1] = blend * yj + (1.0 - blend) * yi
    return skin


def smooth_skin(skin: np.ndarray, template: Template, step: float = 0.5) -> np.ndarray:
    """One explicit uniform-Laplacian smoothing step on the skin; ``template.locked`` fixed."""
    skin = check_points("skin", skin, N_SKIN)
    key = "post_uniform_laplacian"
    if key not in template._cache:
        template._cache[key] = uniform_laplacian(template.skin_faces, N_SKIN)
    delta = template._cache[key] @ skin
    delta[template.locked] = 0.0
    return skin + step * delta


class BoneEmbedding:
    """Warp the template's high-resolution bones into a new skeleton wrap (paper 5.3).

    Parameters
    ----------
    template : supplies the bones (male; the female bones were never published, so the
        female pipeline warps the male bones with the female template wrap as centres)
    sex : whose template full wrap holds the centres' rest positions
    n_centres : farthest-point centres on the full wrap, the mouth excluded, the first half
        on the head as the viewer does (viewer: 7726; fewer keep the dense LU cheap)
    """

    def __init__(self, template: Template, sex: str = "male", n_centres: int = 3000):
        self.template = template
        rest = template.template_wrap(sex)
        allowed = np.setdiff1d(np.arange(N_SKIN), template.mouth)
        head = np.setdiff1d(template.head, template.mouth)
        n_head = min(len(head), n_centres // 2)
        first = farthest_point_sampling(rest, n_head, start=int(head[0]), candidates=head)
        rest_pts = np.setdiff1d(allowed, first)
        second = farthest_point_sampling(rest, n_centres - n_head, start=int(rest_pts[0]),
                                         candidates=rest_pts)
        self.centres = np.concatenate([first, second])
        self.rest = rest
        self.warp = TriharmonicWarp(rest[self.centres])

    def __call__(self, layers: Layers, shrink: bool = True) -> np.ndarray:
        """(36860, 3) bone vertices for ``layers`` (its full wrap, E from the skin)."""
        full = layers.full_wrap(self.template, shrink=shrink)
        bones = self.template.bones.vertices
        disp = full[self.centres] - self.rest[self.centres]
        return bones + self.warp.displacement(bones, disp)
