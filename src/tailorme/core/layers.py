"""The two layers of a body, skin and skeleton wrap, as the unit that flows through tailorme.

A :class:`Layers` holds the *cut* skeleton wrap (13391 vertices, E removed) and the skin (23752
vertices), in metres. The network sample (paper section 4.1) is the (37143, 3) stack of the
wrap followed by the skin, as the reference decoder lays it out.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import InvalidInputError
from ..mesh.geometry import vertex_normals
from .template import N_SAMPLE, N_SKIN, N_WRAP, Template


def check_points(name: str, x: np.ndarray, n: int) -> np.ndarray:
    """Return ``x`` as (n, 3) float64 or raise a one-line :class:`InvalidInputError`."""
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 3:
        raise InvalidInputError(f"{name} must have shape ({n}, 3), got {x.shape}")
    if x.shape[0] != n:
        raise InvalidInputError(f"{name} has {x.shape[0]} vertices, the template needs {n}")
    if not np.isfinite(x).all():
        bad = int((~np.isfinite(x)).any(axis=1).sum())
        raise InvalidInputError(f"{name} contains NaN or infinite coordinates ({bad} vertices)")
    return x


@dataclass(frozen=True, eq=False)
class Layers:
    """Skeleton wrap ``wrap`` (13391, 3) and ``skin`` (23752, 3), metres."""

    wrap: np.ndarray
    skin: np.ndarray

    def __post_init__(self):
        object.__setattr__(self, "wrap", check_points("skeleton wrap", self.wrap, N_WRAP))
        object.__setattr__(self, "skin", check_points("skin", self.skin, N_SKIN))

    # construction ------------------------------------------------------------------------
    @classmethod
    def mean(cls, template: Template) -> "Layers":
        """The template's mean layers."""
        return cls(template.mean_wrap.copy(), template.mean_skin.copy())

    @classmethod
    def from_sample(cls, x: np.ndarray) -> "Layers":
        """Inverse of :meth:`sample`: (37143, 3) -> Layers."""
        x = check_points("network sample", x, N_SAMPLE)
        return cls(x[:N_WRAP], x[N_WRAP:])

    @classmethod
    def from_full_wrap(cls, template: Template, full_wrap: np.ndarray,
                       skin: np.ndarray) -> "Layers":
        """Layers from a 23752-vertex full wrap (its E part is dropped) and a skin."""
        full_wrap = check_points("full skeleton wrap", full_wrap, N_SKIN)
        return cls(full_wrap[template.cut_to_full], skin)

    # views ---------------------------------------------------------------------------------
    def sample(self) -> np.ndarray:
        """(37143, 3) network sample: wrap first, then skin."""
        return np.concatenate([self.wrap, self.skin], axis=0)

    def full_wrap(self, template: Template, shrink: bool = True) -> np.ndarray:
        """(23752, 3) full wrap: E filled from the skin, as the reference viewer does.

        With ``shrink`` the E part moves inwards along the angle-weighted vertex normals of
        the assembled wrap by ``template.wrap_shrink`` (0.5 mm hands, ~1 mm face, 1.5 mm toes,
        7.5 mm back of the head; the authors' viewer, its head stitching).
        """
        full = self.skin.copy()
        full[template.cut_to_full] = self.wrap
        if shrink:
            n = vertex_normals(full, template.skin_faces)
            full -= template.wrap_shrink[:, None] * n
        return full

    def map(self, fn) -> "Layers":
        """Apply a point map ``fn((n, 3)) -> (n, 3)`` to both layers."""
        return Layers(fn(self.wrap), fn(self.skin))

    def scaled(self, s, center=None) -> "Layers":
        """Scale both layers by ``s`` (scalar or (3,)) about ``center`` (default: origin)."""
        c = np.zeros(3) if center is None else np.asarray(center, dtype=np.float64)
        s = np.asarray(s, dtype=np.float64)
        return self.map(lambda p: (p - c) * s + c)
