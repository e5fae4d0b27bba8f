"""Small, dependency-light PNG renderer for body meshes (matplotlib Agg, no display).

Used by ``tailorme demo`` and the figures. It is a software painter's-algorithm renderer, not a
ray tracer: each triangle is projected orthographically, flat-shaded (Lambert, light from the
viewer, slightly above and to the left), sorted back to front and drawn as one
:class:`matplotlib.collections.PolyCollection` per panel and view. All meshes of a panel go into
the same depth-sorted collection, so a semi-transparent skin correctly overlays the skeleton
wrap inside it.

Coordinates follow the template (metres, +y up, the body faces +z, +x is the subject's left).
Views are what a camera at that side of the subject sees, *never mirrored*:

============  =================  ================================================================
view          camera at          image right / image up
============  =================  ================================================================
``"front"``   +z, looking -z     +x (the subject's left is on the image's right) / +y
``"back"``    -z, looking +z     -x / +y
``"side"``    +x, looking -x     -z: the subject faces the image's *left* / +y (alias ``"left"``)
``"right"``   -x, looking +x     +z: the subject faces the image's right / +y
============  =================  ================================================================

Example::

    from tailorme.core.render import MeshStyle, Panel, render_layers, SKIN_COLOR, WRAP_COLOR
    panels = [Panel("mean", [MeshStyle(T.mean_wrap, T.wrap_faces, WRAP_COLOR),
                             MeshStyle(T.mean_skin, T.skin_faces, SKIN_COLOR, alpha=0.35)])]
    render_layers("mean.png", panels, views=("front", "side"))

Caveats: painter's sorting by triangle centroid depth is exact for the non-intersecting, small
triangles of body meshes but can mis-order long intersecting triangles; back-face culling needs
consistently oriented faces (see :class:`MeshStyle`); shading is per face (no smoothing).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from ..errors import InvalidInputError

__all__ = [
    "MeshStyle", "Panel", "render_layers", "VIEWS", "SKIN_COLOR", "WRAP_COLOR", "DEFAULT_COLOR",
]

#: Skin and bone/wrap colours of the authors' viewer (github.com/mbotsch/TailorMe).
SKIN_COLOR = (0.698, 0.631, 0.808)
WRAP_COLOR = (0.945, 0.859, 0.694)
DEFAULT_COLOR = (0.78, 0.78, 0.78)

#: Rows are the image's right, the image's up and the direction towards the camera, in template
#: coordinates: ``(u, v, d) = R @ (x, y, z)``. Proper rotations (det +1), so nothing is mirrored.
VIEWS: dict[str, np.ndarray] = {
    "front": np.array([[1.0, 0, 0], [0, 1, 0], [0, 0, 1]]),
    "back": np.array([[-1.0, 0, 0], [0, 1, 0], [0, 0, -1]]),
    "side": np.array([[0, 0, -1.0], [0, 1, 0], [1, 0, 0]]),
    "left": np.array([[0, 0, -1.0], [0, 1, 0], [1, 0, 0]]),
    "right": np.array([[0, 0, 1.0], [0, 1, 0], [-1, 0, 0]]),
}
_VIEW_LABELS = {"front": "front", "back": "back", "side": "left side",
                "left": "left side", "right": "right side"}

#: Light direction in view coordinates (u right, v up, d towards the camera).
_LIGHT = np.array([-0.25, 0.4, 1.0]) / np.linalg.norm([-0.25, 0.4, 1.0])

_CELL_H = 560        # default cell height in pixels
_TITLE_H = 30        # pixels above the top row for panel titles
_CBAR_W = 90         # pixels to the right of a column with a colour map
_PAD = 8             # pixels between the body and the cell border
_BAD_COLOR = (0.82, 0.82, 0.82, 1.0)   # faces whose scalar is NaN


# --------------------------------------------------------------------------------------------
# inputs


@dataclass(eq=False)
class MeshStyle:
    """One mesh of a panel and how to draw it. Validated (and converted) on construction.

    Face normals are computed on construction too, so treat an instance as immutable (make a
    new one rather than assigning new ``vertices``); one instance may appear in many panels.

    Parameters
    ----------
    vertices : (n, 3) float, template frame (metres, +y up, facing +z)
    faces : (m, 3) int, 0-based indices into ``vertices``
    color : base colour (any matplotlib colour, e.g. ``(r, g, b)`` in [0, 1]); ``None`` gives
        :data:`DEFAULT_COLOR`. Ignored where ``scalars`` is given.
    alpha : opacity in [0, 1]
    scalars : (n,) per-vertex values (e.g. a displacement in mm) or ``None``; each face gets the
        mean of its vertices', mapped through ``cmap``/``clim`` (NaN gives light grey). The
        panel gets a colour bar for its first mesh with scalars.
    cmap : matplotlib colormap name or object
    clim : ``(lo, hi)`` colour limits; ``None``: the finite min and max of ``scalars``
    label : colour bar label (e.g. ``"distance [mm]"``)
    cull : drop faces pointing away from the camera. ``None`` (default): cull iff
        ``alpha == 1``. Culling needs consistent orientation; outward vs inward is taken from
        the sign of the enclosed volume, and a mesh whose enclosed volume is negligible (an
        open sheet) is never culled.
    ambient : shading floor in [0, 1] (intensity = ambient + (1 - ambient) * max(0, n.l));
        ``None``: 0.35 for plain colours, 0.6 for colour maps (keeps the map readable).
    """

    vertices: np.ndarray
    faces: np.ndarray
    color: Any = None
    alpha: float = 1.0
    scalars: np.ndarray | None = None
    cmap: Any = "viridis"
    clim: tuple[float, float] | None = None
    label: str = ""
    cull: bool | None = None
    ambient: float | None = None
    _normals: np.ndarray = field(init=False, repr=False)
    _orientation: float = field(init=False, repr=False)

    def __post_init__(self) -> None:
        from matplotlib import colormaps
        from matplotlib.colors import Colormap, to_rgb

        v = _as_float_array(self.vertices, "vertices")
        if v.ndim != 2 or v.shape[1] != 3:
            raise InvalidInputError(f"vertices must have shape (n, 3), got {v.shape}")
        if not np.isfinite(v).all():
            raise InvalidInputError("vertices contain NaN or infinite values")
        f = np.asarray(self.faces)
        if f.ndim != 2 or f.shape[1] != 3:
            raise InvalidInputError(f"faces must have shape (m, 3), got {f.shape}")
        if f.dtype.kind not in "iu":
            if f.dtype.kind != "f" or not (np.isfinite(f).all() and (f == np.round(f)).all()):
                raise InvalidInputError(f"faces must be integer indices, got dtype {f.dtype}")
        f = f.astype(np.int64, copy=False)
        if f.size and (f.min() < 0 or f.max() >= len(v)):
            raise InvalidInputError(
                f"faces index out of range: indices span [{f.min()}, {f.max()}] "
                f"but there are {len(v)} vertices")
        self.vertices, self.faces = v, f

        try:
            self.alpha = float(self.alpha)
        except (TypeError, ValueError):
            raise InvalidInputError(f"alpha must be a number, got {self.alpha!r}") from None
        if not 0.0 <= self.alpha <= 1.0:
            raise InvalidInputError(f"alpha must lie in [0, 1], got {self.alpha}")
        try:
            self.color = to_rgb(DEFAULT_COLOR if self.color is None else self.color)
        except (TypeError, ValueError):
            raise InvalidInputError(f"not a colour: {self.color!r}") from None
        if self.ambient is not None:
            self.ambient = float(self.ambient)
            if not 0.0 <= self.ambient <= 1.0:
                raise InvalidInputError(f"ambient must lie in [0, 1], got {self.ambient}")

        if self.scalars is not None:
            s = _as_float_array(self.scalars, "scalars")
            if s.shape != (len(v),):
                raise InvalidInputError(
                    f"scalars must have shape ({len(v)},) (one per vertex), got {s.shape}")
            s = np.where(np.isfinite(s), s, np.nan)
            self.scalars = s
            if not isinstance(self.cmap, Colormap):
                try:
                    self.cmap = colormaps[self.cmap]
                except (KeyError, TypeError):
                    raise InvalidInputError(f"unknown colormap {self.cmap!r}") from None
            if self.clim is None:
                finite = s[np.isfinite(s)]
                lo, hi = (float(finite.min()), float(finite.max())) if finite.size else (0, 1)
            else:
                try:
                    lo, hi = (float(c) for c in self.clim)
                except (TypeError, ValueError):
                    raise InvalidInputError(f"clim must be (lo, hi), got {self.clim!r}") from None
                if not (math.isfinite(lo) and math.isfinite(hi)) or lo > hi:
                    raise InvalidInputError(f"clim must be finite with lo <= hi, got {self.clim}")
            if lo == hi:
                lo, hi = lo - 0.5, hi + 0.5
            self.clim = (lo, hi)

        # unit face normals (template frame) and the orientation used for culling
        tri = v[f]
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        self._normals = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
        self._orientation = 0.0
        if len(f):
            c = tri - v.mean(axis=0)
            vol = np.einsum("ij,ij->i", c[:, 0], np.cross(c[:, 1], c[:, 2])).sum() / 6.0
            diag = float(np.linalg.norm(np.ptp(v[np.unique(f)], axis=0)))
            if abs(vol) > 1e-4 * diag ** 3:
                self._orientation = float(np.sign(vol))

    @property
    def culled(self) -> bool:
        """Whether back faces are dropped when drawing."""
        want = self.alpha >= 1.0 if self.cull is None else bool(self.cull)
        return want and self._orientation != 0.0


@dataclass
class Panel:
    """One column of the picture: a title and the meshes drawn together (one per view row)."""

    title: str
    meshes: list[MeshStyle]


def _as_float_array(a: Any, name: str) -> np.ndarray:
    if hasattr(a, "detach"):          # a torch tensor, without importing torch
        a = a.detach().cpu().numpy()
    try:
        out = np.asarray(a, dtype=np.float64)
    except (TypeError, ValueError):
        raise InvalidInputError(f"{name} must be a numeric array") from None
    return out


def _as_mesh(m: Any) -> MeshStyle:
    if isinstance(m, MeshStyle):
        return m
    if isinstance(m, Mapping):
        names = {f.name for f in fields(MeshStyle) if f.init}
        unknown = set(m) - names
        if unknown:
            raise InvalidInputError(f"unknown mesh keys {sorted(unknown)}; allowed {sorted(names)}")
        if "vertices" not in m or "faces" not in m:
            raise InvalidInputError("a mesh needs 'vertices' and 'faces'")
        return MeshStyle(**m)
    raise InvalidInputError(f"a mesh must be a MeshStyle or a dict, got {type(m).__name__}")


def _as_panel(p: Any) -> Panel:
    if isinstance(p, Panel):
        title, meshes = p.title, p.meshes
    elif isinstance(p, Mapping):
        unknown = set(p) - {"title", "meshes"}
        if unknown:
            raise InvalidInputError(f"unknown panel keys {sorted(unknown)}; allowed title, meshes")
        title, meshes = p.get("title", ""), p.get("meshes", [])
    else:
        raise InvalidInputError(f"a panel must be a Panel or a dict, got {type(p).__name__}")
    if isinstance(meshes, (MeshStyle, Mapping)):
        meshes = [meshes]
    meshes = [_as_mesh(m) for m in meshes]
    if not meshes:
        raise InvalidInputError(f"panel {title!r} has no meshes")
    return Panel(str(title), meshes)


# --------------------------------------------------------------------------------------------
# rendering


def _face_colors(m: MeshStyle) -> np.ndarray:
    """(m, 4) unshaded RGBA per face."""
    nf = len(m.faces)
    if m.scalars is None:
        rgba = np.empty((nf, 4))
        rgba[:, :3] = m.color
    else:
        from matplotlib.colors import Normalize

        s = m.scalars[m.faces].mean(axis=1)
        bad = ~np.isfinite(s)
        rgba = np.array(m.cmap(Normalize(*m.clim, clip=True)(np.where(bad, 0.0, s))), float)
        rgba[bad] = _BAD_COLOR
    rgba[:, 3] = m.alpha
    return rgba


def _project(m: MeshStyle, R: np.ndarray, base_rgba: np.ndarray):
    """Polygons (k, 3, 2), shaded RGBA (k, 4) and depth (k,) of ``m`` in the view ``R``."""
    uvd = m.vertices @ R.T
    nrm = (m._normals @ R.T) * (m._orientation or 1.0)
    keep = None
    if m.culled:
        keep = nrm[:, 2] > 0.0
    faces = m.faces if keep is None else m.faces[keep]
    nrm = nrm if keep is None else nrm[keep]
    rgba = base_rgba if keep is None else base_rgba[keep]
    lam = nrm @ _LIGHT
    lam = np.maximum(lam, 0.0) if m.culled else np.abs(lam)   # two-sided when not culled
    amb = m.ambient if m.ambient is not None else (0.6 if m.scalars is not None else 0.35)
    shade = amb + (1.0 - amb) * lam
    rgba = rgba.copy()
    rgba[:, :3] *= shade[:, None]
    tri = uvd[faces]
    return tri[:, :, :2], rgba, tri[:, :, 2].mean(axis=1)


def render_layers(path: str | os.PathLike, panels: Sequence[Panel | Mapping],
                  *, views: Sequence[str] = ("front", "side"),
                  size_px: tuple[int, int] | None = None, dpi: float = 100.0,
                  background: Any = "white") -> Path:
    """Render panels of meshes to a PNG at ``path`` (written atomically) and return the path.

    Parameters
    ----------
    path : output file; always written as PNG whatever its suffix
    panels : list of :class:`Panel` or dicts ``{"title": str, "meshes": [MeshStyle | dict]}``;
        one column each, meshes of a panel are depth-sorted together
    views : names from :data:`VIEWS` (``"front"``, ``"side"``/``"left"``, ``"right"``,
        ``"back"``), one row each
    size_px : ``(width, height)`` of the whole image in pixels; ``None`` chooses 560 px per row
        and a column width that fits the widest body, plus room for titles and colour bars
    dpi : dots per inch (sets the size of the text relative to the pixels)
    background : figure colour

    All cells share one scale (pixels per metre) and each row one vertical axis (world y maps
    to the same image row in every cell of a row), so bodies of different heights standing on
    the same floor compare honestly; each body is centred horizontally in its cell.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.cm import ScalarMappable
    from matplotlib.collections import PolyCollection
    from matplotlib.colors import Normalize
    from matplotlib.figure import Figure

    from .io import atomic_path

    if isinstance(panels, (Panel, Mapping)):
        panels = [panels]
    panels = [_as_panel(p) for p in panels]
    if not panels:
        raise InvalidInputError("nothing to render: no panels")
    if isinstance(views, str):
        views = (views,)
    views = tuple(views)
    if not views or any(v not in VIEWS for v in views):
        raise InvalidInputError(f"views must be a non-empty subset of {sorted(VIEWS)}, got {views}")
    try:
        dpi = float(dpi)
    except (TypeError, ValueError):
        raise InvalidInputError(f"dpi must be a number, got {dpi!r}") from None
    if not (math.isfinite(dpi) and dpi > 0):
        raise InvalidInputError(f"dpi must be positive, got {dpi}")

    nrow, ncol = len(views), len(panels)
    cbar_mesh = [next((m for m in p.meshes if m.scalars is not None), None) for p in panels]
    cbar_w = [_CBAR_W if m is not None else 0 for m in cbar_mesh]
    title_h = _TITLE_H if any(p.title for p in panels) else 0

    # extents in view coordinates: per row the floor-to-top range, per cell the width
    ext = np.zeros((nrow, ncol, 4))       # umin, umax, vmin, vmax
    for r, name in enumerate(views):
        R = VIEWS[name]
        for c, p in enumerate(panels):
            uv = np.concatenate([m.vertices[np.unique(m.faces)] @ R[:2].T for m in p.meshes
                                 if len(m.faces)] or [np.zeros((1, 2))])
            ext[r, c] = uv[:, 0].min(), uv[:, 0].max(), uv[:, 1].min(), uv[:, 1].max()
    du = max(float((ext[..., 1] - ext[..., 0]).max()), 1e-9)
    dv = max(float((ext[..., 3].max(axis=1) - ext[..., 2].min(axis=1)).max()), 1e-9)

    if size_px is None:
        cell_h = _CELL_H
        cell_w = int(math.ceil((cell_h - 2 * _PAD) * du / dv)) + 2 * _PAD
        cell_w = max(cell_w, 160)
        width, height = ncol * cell_w + sum(cbar_w), nrow * cell_h + title_h
    else:
        try:
            width, height = (int(s) for s in size_px)
        except (TypeError, ValueError):
            raise InvalidInputError(f"size_px must be (width, height), got {size_px!r}") from None
        cell_w = (width - sum(cbar_w)) / ncol
        cell_h = (height - title_h) / nrow
        if cell_w < 2 * _PAD + 8 or cell_h < 2 * _PAD + 8:
            raise InvalidInputError(f"size_px {size_px} is too small for {nrow}x{ncol} panels")
    scale = min((cell_w - 2 * _PAD) / du, (cell_h - 2 * _PAD) / dv)     # pixels per metre

    fig = Figure(figsize=(width / dpi, height / dpi), dpi=dpi, facecolor=background)
    FigureCanvasAgg(fig)
    x0 = 0.0
    for c, p in enumerate(panels):
        bases = [_face_colors(m) for m in p.meshes]
        for r, name in enumerate(views):
            R = VIEWS[name]
            y0 = height - title_h - (r + 1) * cell_h
            ax = fig.add_axes((x0 / width, y0 / height, cell_w / width, cell_h / height))
            ax.set_axis_off()
            uc = 0.5 * (ext[r, c, 0] + ext[r, c, 1])
            vc = 0.5 * (ext[r, :, 2].min() + ext[r, :, 3].max())
            ax.set_xlim(uc - 0.5 * cell_w / scale, uc + 0.5 * cell_w / scale)
            ax.set_ylim(vc - 0.5 * cell_h / scale, vc + 0.5 * cell_h / scale)
            parts = [_project(m, R, b) for m, b in zip(p.meshes, bases)]
            polys = np.concatenate([q[0] for q in parts])
            rgba = np.concatenate([q[1] for q in parts])
            order = np.argsort(np.concatenate([q[2] for q in parts]), kind="stable")
            if len(order):
                rgba = rgba[order]
                # Agg without antialiasing tiles opaque triangles without cracks, but covers
                # shared-edge pixels 2-3 times, which darkens translucent surfaces into a mesh
                # pattern; antialiased translucent faces blend almost evenly (faint seams).
                aa = rgba[:, 3] < 1.0
                ax.add_collection(PolyCollection(
                    polys[order], facecolors=rgba, edgecolors="none", linewidths=0,
                    antialiaseds=bool(aa[0]) if aa.all() or not aa.any() else aa,
                    rasterized=True), autolim=False)
            if nrow > 1 or name != "front":
                ax.text(0.02, 0.99, _VIEW_LABELS[name], transform=ax.transAxes, fontsize=8,
                        color="0.45", ha="left", va="top")
            if r == 0 and p.title:
                fig.text((x0 + 0.5 * cell_w) / width, 1.0 - 0.5 * title_h / height, p.title,
                         ha="center", va="center", fontsize=11)
        m = cbar_mesh[c]
        if m is not None:
            top = height - title_h
            cax = fig.add_axes(((x0 + cell_w + 6) / width, (0.15 * top) / height,
                                14 / width, (0.7 * top) / height))
            sm = ScalarMappable(Normalize(*m.clim), m.cmap)
            cb = fig.colorbar(sm, cax=cax)
            cb.ax.tick_params(labelsize=8)
            if m.label:
                cb.set_label(m.label, fontsize=9)
        x0 += cell_w + cbar_w[c]

    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=dpi, facecolor=background)
    return path
