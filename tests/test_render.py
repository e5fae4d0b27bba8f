"""Tests of tailorme.core.render: PNG size, content, orientation, colour maps, input errors."""

from __future__ import annotations

import numpy as np
import pytest
from matplotlib.image import imread

from tailorme.errors import InvalidInputError, TemplateNotFoundError
from tailorme.core.render import (SKIN_COLOR, WRAP_COLOR, MeshStyle, Panel, render_layers)
from meshes import icosphere


def body_mask(img: np.ndarray) -> np.ndarray:
    """Pixels that differ from the white background."""
    return (img[..., :3] < 0.97).any(axis=-1)


def test_sphere_png_size_and_content(tmp_path):
    v, f = icosphere()
    out = render_layers(tmp_path / "s.png", [Panel("sphere", [MeshStyle(v, f, (0.8, 0.3, 0.3))])],
                        views=("front",), size_px=(333, 257), dpi=100)
    assert out == tmp_path / "s.png" and out.exists()
    assert [p.name for p in tmp_path.iterdir()] == ["s.png"]        # no temp file left
    img = imread(out)
    assert img.shape[:2] == (257, 333)
    assert img[..., :3].var() > 0.01
    frac = body_mask(img).mean()
    # a disc of diameter ~(227 - 2*8) px in a 333x257 image: ~40 %, minus the title text
    assert 0.25 < frac < 0.6
    # shading varies over the sphere (not a flat disc)
    assert img[..., :3][body_mask(img)].std() > 0.03


def test_dict_input_default_size_and_suffix(tmp_path):
    v, f = icosphere(1)
    out = render_layers(tmp_path / "d.anything",
                        [{"title": "a", "meshes": [{"vertices": v, "faces": f}]},
                         {"title": "b", "meshes": [{"vertices": v, "faces": f, "color": "tab:blue"}]}])
    with open(out, "rb") as fh:
        assert fh.read(8) == b"\x89PNG\r\n\x1a\n"          # PNG whatever the suffix
    img = imread(out, format="png")
    assert img.shape[0] == 2 * 560 + 30 and img.shape[1] >= 2 * 160


def test_orientation_not_mirrored(tmp_path):
    """+x (subject's left) on the image's right in front view; +z on the left from +x."""
    body_v, body_f = icosphere(2, 1.0)
    left_v, left_f = icosphere(1, 0.25, center=(1.2, 0.5, 0.0))      # marker at +x, up
    nose_v, nose_f = icosphere(1, 0.25, center=(0.0, 0.0, 1.2))      # marker at +z
    red, blue = (1.0, 0.0, 0.0), (0.0, 0.0, 1.0)
    panel = Panel("", [MeshStyle(body_v, body_f, (0.7, 0.7, 0.7)),
                       MeshStyle(left_v, left_f, red), MeshStyle(nose_v, nose_f, blue)])
    out = render_layers(tmp_path / "o.png", [panel], views=("front", "side"), size_px=(300, 600))
    img = imread(out)[..., :3]
    h, w = img.shape[:2]
    front, side = img[: h // 2], img[h // 2:]

    def centroid(part, rgb):
        m = (np.abs(part - np.asarray(rgb) * part.max(axis=-1, keepdims=True)) < 0.15).all(-1)
        m &= part.max(axis=-1) > 0.2
        m &= np.abs(part[..., 0] - part[..., 2]) > 0.3            # saturated, not grey
        assert m.sum() > 20
        ys, xs = np.nonzero(m)
        return xs.mean() / w, ys.mean() / part.shape[0]

    x, y = centroid(front, red)
    assert x > 0.7 and y < 0.5          # right of the image and above the centre
    x, y = centroid(side, blue)
    assert x < 0.3                      # from +x, the subject faces the image's left
    x, _ = centroid(front, blue)
    assert 0.4 < x < 0.6                # the nose is in front of the body's centre


def test_translucent_skin_shows_inner_mesh(tmp_path):
    outer_v, outer_f = icosphere(2, 1.0)
    inner_v, inner_f = icosphere(2, 0.5)
    inner = MeshStyle(inner_v, inner_f, (1.0, 0.0, 0.0))
    imgs = []
    for alpha in (0.3, 1.0):
        panel = Panel("", [inner, MeshStyle(outer_v, outer_f, (1.0, 1.0, 1.0), alpha=alpha)])
        out = render_layers(tmp_path / f"t{alpha}.png", [panel], views=("front",),
                            size_px=(200, 200))
        imgs.append(imread(out)[..., :3])
    c = imgs[0][95:105, 95:105].mean(axis=(0, 1))
    assert c[0] - c[1] > 0.3            # red shines through the translucent outer sphere
    c = imgs[1][95:105, 95:105].mean(axis=(0, 1))
    assert abs(c[0] - c[1]) < 0.05      # an opaque outer sphere hides it


def test_common_scale_across_panels(tmp_path):
    big = icosphere(2, 1.0)
    small = icosphere(2, 0.5)
    out = render_layers(tmp_path / "c.png",
                        [Panel("", [MeshStyle(*big)]), Panel("", [MeshStyle(*small)])],
                        views=("front",), size_px=(400, 220))
    mask = body_mask(imread(out))
    rows_big = np.nonzero(mask[:, :200].any(axis=1))[0]
    rows_small = np.nonzero(mask[:, 200:].any(axis=1))[0]
    ratio = np.ptp(rows_small) / np.ptp(rows_big)
    assert 0.45 < ratio < 0.55
    # one vertical world axis per row: both spheres are centred on y = 0
    assert abs((rows_big.max() + rows_big.min()) - (rows_small.max() + rows_small.min())) <= 3


def test_colour_map_varies(tmp_path):
    v, f = icosphere(3)
    out = render_layers(tmp_path / "m.png",
                        [Panel("map", [MeshStyle(v, f, scalars=v[:, 1] * 10, cmap="viridis",
                                                 label="mm")])],
                        views=("front",), size_px=(300, 200))
    img = imread(out)[..., :3]
    assert img.shape[:2] == (200, 300)
    body = img[:, :210]                 # the colour bar is on the right
    mask = body_mask(body)
    ys = np.nonzero(mask.any(axis=1))[0]
    top = body[ys.min(): ys.min() + 15][mask[ys.min(): ys.min() + 15]].mean(axis=0)
    bottom = body[ys.max() - 15: ys.max()][mask[ys.max() - 15: ys.max()]].mean(axis=0)
    # viridis: yellow at the top (high y), purple at the bottom
    assert top[1] - bottom[1] > 0.3 and bottom[2] - bottom[1] > 0.1
    # the colour bar: saturated pixels right of the body cell
    bar = img[:, 215:240]
    assert (bar.max(axis=-1) - bar.min(axis=-1) > 0.3).sum() > 200


def test_template_skin_and_wrap(tmp_path):
    from tailorme.core.template import load_template

    try:
        T = load_template()
    except TemplateNotFoundError:
        pytest.skip("template not available")
    dist = np.linalg.norm(T.mean_skin - T.mean_skin.mean(axis=0), axis=1) * 1000
    panels = [Panel("mean", [MeshStyle(T.mean_wrap, T.wrap_faces, WRAP_COLOR),
                             MeshStyle(T.mean_skin, T.skin_faces, SKIN_COLOR, alpha=0.35)]),
              Panel("distance", [MeshStyle(T.mean_skin, T.skin_faces, scalars=dist,
                                           label="mm")])]
    out = render_layers(tmp_path / "t.png", panels, views=("front", "side"),
                        size_px=(800, 700))
    img = imread(out)
    assert img.shape[:2] == (700, 800)
    assert img[..., :3].var() > 0.01
    mask = body_mask(img[30:, :355])           # the "mean" column, below the title
    assert 0.1 < mask.mean() < 0.6
    rows = np.nonzero(mask[:335].any(axis=1))[0]
    assert np.ptp(rows) > 0.9 * 335 - 20      # the body fills the front cell's height


@pytest.mark.parametrize("bad", ["face_range", "face_negative", "nan", "inf", "shape",
                                 "scalars", "alpha", "view", "empty", "face_float"])
def test_bad_input_raises(tmp_path, bad):
    v, f = icosphere(1)
    kw: dict = {}
    views = ("front",)
    panels = None
    if bad == "face_range":
        f = f.copy(); f[3, 1] = len(v)
    elif bad == "face_negative":
        f = f.copy(); f[0, 0] = -1
    elif bad == "nan":
        v = v.copy(); v[5, 2] = np.nan
    elif bad == "inf":
        v = v.copy(); v[5, 2] = np.inf
    elif bad == "shape":
        v = v[:, :2]
    elif bad == "scalars":
        kw["scalars"] = np.zeros(len(v) - 1)
    elif bad == "alpha":
        kw["alpha"] = 1.5
    elif bad == "view":
        views = ("top",)
    elif bad == "empty":
        panels = []
    elif bad == "face_float":
        f = f + 0.5
    target = tmp_path / "bad.png"
    with pytest.raises(InvalidInputError):
        if panels is None:
            panels = [{"title": "x", "meshes": [dict(vertices=v, faces=f, **kw)]}]
        render_layers(target, panels, views=views, size_px=(100, 100))
    assert not target.exists() and not list(tmp_path.iterdir())
