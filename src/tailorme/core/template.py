"""The anatomical template (paper section 3.1): skin, skeleton wrap, excluded region E, bones.

The authors publish the template under CC BY-NC-SA 4.0 in their repository ``mbotsch/TailorMe``
(folder ``data/``). tailorme never ships it: :func:`load_template` reads it from
``$TAILORME_TEMPLATE``, or from ``../shared/template`` beside the repository checkout.

Vertex numbering. The skin and the *full* skeleton wrap have 23752 vertices and share one
triangulation (47500 faces). The *cut* wrap (13391 vertices, 26552 faces) drops the excluded
region E (head, hands, toes: 10361 vertices); ``full_to_cut[v]`` is a full vertex's cut index or
-1 in E, ``cut_to_full`` its inverse. All positions are in metres, +y up, facing +z, +x the
subject's left.
"""

from __future__ import annotations

import functools
import hashlib
import os
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Hashable, TypeVar

import numpy as np

from ..errors import TemplateNotFoundError
from .io import Mesh, read_mesh, read_ndar, read_sel, read_vw
from .sex import Sex

N_SKIN = 23752
N_WRAP = 13391
N_SAMPLE = N_WRAP + N_SKIN  # 37143: the network sample, wrap first, then skin
N_SKIN_FACES = 47500
N_WRAP_FACES = 26552

T = TypeVar("T")

UPSTREAM = ("the authors' public repository github.com/mbotsch/TailorMe, folder data/ "
            "(CC BY-NC-SA 4.0)")

REQUIRED_FILES = (
    "mean_male_skin.off", "mean_male_skel.off", "template_male_skel.off",
    "template_female_skel.off", "template_male_bones.obj", "mapping_full_to_cut.sel",
    "bo_head.sel", "bo_hands.sel", "bo_toes.sel", "bo_head_hands_toes.sel", "bo_back_head.sel",
    "head_inverse.sel", "mouth.sel", "head_mirror_weights.mat", "wrap_shrinking.vw",
)


def default_template_dir() -> Path:
    """``$TAILORME_TEMPLATE`` if set, else ``../shared/template`` beside the repository."""
    env = os.environ.get("TAILORME_TEMPLATE")
    if env:
        return Path(env).expanduser()
    here = Path(__file__).resolve()
    # src/tailorme/core/template.py -> repository root is parents[3]; the shared folder is its sibling
    for root in (here.parents[3], Path.cwd()):
        candidate = root.parent / "shared" / "template"
        if candidate.is_dir():
            return candidate
    return here.parents[3].parent / "shared" / "template"


@dataclass(frozen=True, eq=False)
class Template:
    """The template, as arrays. Index arrays are ``int64``, positions ``(n, 3) float64`` metres.

    Attributes
    ----------
    path : folder the template was read from
    hash : sha256 of the required files' bytes (keys every derived cache)
    skin_faces : (47500, 3) faces of the skin and the full wrap
    mean_skin : (23752, 3) mean skin
    mean_wrap : (13391, 3) mean skeleton wrap, E cut away
    wrap_faces : (26552, 3) faces of the cut wrap (cut numbering)
    prism_faces : (26552,) index of each cut-wrap face in ``skin_faces`` (same orientation)
    full_to_cut : (23752,) cut index of each full vertex, -1 in E
    cut_to_full : (13391,) full index of each cut vertex
    excluded : (10361,) E = head | hands | toes, sorted
    locked : (10417,) E plus the 49 armpit-band vertices (smoothing and collision lock set)
    head, hands, toes, back_of_head, mouth, body : vertex sets (``body`` = complement of head)
    mirror_pairs : (3283, 2) left/right head vertex pairs (i == j on the mid-plane)
    mirror_weights : (3283,) the file's weight column (unused by the viewer)
    wrap_shrink : (23752,) inward offset of the full wrap inside E, metres
    """

    path: Path
    hash: str
    skin_faces: np.ndarray
    mean_skin: np.ndarray
    mean_wrap: np.ndarray
    wrap_faces: np.ndarray
    prism_faces: np.ndarray
    full_to_cut: np.ndarray
    cut_to_full: np.ndarray
    excluded: np.ndarray
    locked: np.ndarray
    head: np.ndarray
    hands: np.ndarray
    toes: np.ndarray
    back_of_head: np.ndarray
    mouth: np.ndarray
    body: np.ndarray
    mirror_pairs: np.ndarray
    mirror_weights: np.ndarray
    wrap_shrink: np.ndarray
    _derived: dict = field(default_factory=dict, repr=False)
    _derived_lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def derived(self, key: Hashable, build: Callable[[], T]) -> T:
        """The value derived from this template under ``key``: built once by ``build()`` and
        kept for the template's lifetime. The one place where stages keep what they derive
        from the template (operators, rigs, masks); ``key`` names the stage and its inputs,
        e.g. ``("post", "uniform_laplacian")``. Heavy builds add their own on-disk cache
        (keyed by :attr:`hash`) inside ``build``."""
        try:
            return self._derived[key]
        except KeyError:
            pass
        value = build()
        with self._derived_lock:
            return self._derived.setdefault(key, value)

    def has_derived(self, key: Hashable) -> bool:
        """Whether :meth:`derived` holds a value under ``key``."""
        return key in self._derived

    def forget(self, key: Hashable):
        """Drop the derived value under ``key`` (rebuilt on next use); returns it or None."""
        with self._derived_lock:
            return self._derived.pop(key, None)

    @property
    def n_skin(self) -> int:
        return N_SKIN

    @property
    def n_wrap(self) -> int:
        return N_WRAP

    @property
    def excluded_mask(self) -> np.ndarray:
        """(23752,) bool, True in E."""
        return self.full_to_cut < 0

    def template_wrap(self, sex: str) -> np.ndarray:
        """(23752, 3) full skeleton wrap of the artist template (``"male"`` or ``"female"``).

        These are 1.80 m tall and not aligned with the mean.
        """
        sex = Sex.parse(sex).value
        return self.derived(("template_wrap", sex),
                            lambda: read_mesh(self.path / f"template_{sex}_skel.off").vertices)

    @property
    def bones(self) -> Mesh:
        """The male high-resolution bones: 36860 vertices, 73088 faces, 132 named parts.

        The female bones were never published; the female pipeline reuses these (see
        :mod:`tailorme.shape.post`).
        """
        return self.derived("bones", self._read_bones)

    def _read_bones(self) -> Mesh:
        # parsing the 6 MB OBJ took 0.12 s of every cold fit; the arrays are cached on disk
        # (memory-mapped; keyed by the template's hash)
        from ..cache import cached_arrays

        def build():
            m = read_mesh(self.path / "template_male_bones.obj")
            return {"vertices": m.vertices, "faces": m.faces,
                    "part_names": np.array([p[0] for p in m.parts], dtype=str),
                    "part_ranges": np.array([p[1:] for p in m.parts], np.int64).reshape(-1, 2)}

        a = cached_arrays("bones", (self.hash, "bones-1"), build)
        parts = tuple((str(n), int(b), int(e)) for n, (b, e) in zip(a["part_names"],
                                                                    a["part_ranges"]))
        return Mesh(np.asarray(a["vertices"]), np.asarray(a["faces"]), parts)


def _hash_files(folder: Path) -> str:
    h = hashlib.sha256()
    for name in REQUIRED_FILES:
        h.update(name.encode())
        h.update((folder / name).read_bytes())
    return h.hexdigest()


@functools.lru_cache(maxsize=4)
def _load_cached(folder: Path, mtime_key: tuple) -> Template:
    return _load(folder)


def load_template(path: str | os.PathLike | None = None) -> Template:
    """Load the template from ``path``, ``$TAILORME_TEMPLATE`` or ``../shared/template``.

    Raises
    ------
    TemplateNotFoundError
        if the folder or one of its files is missing, naming the folder and where to get it.
    """
    folder = Path(path).expanduser() if path is not None else default_template_dir()
    if not folder.is_dir():
        raise TemplateNotFoundError(
            f"template folder {folder} not found: set $TAILORME_TEMPLATE to a copy of the data/ "
            f"folder of {UPSTREAM}")
    missing = [n for n in REQUIRED_FILES if not (folder / n).is_file()]
    if missing:
        raise TemplateNotFoundError(
            f"template folder {folder} is incomplete (missing {', '.join(missing)}): copy the "
            f"data/ folder of {UPSTREAM}")
    # Repeated loads in one process are free; a changed file changes the key.
    key = tuple((n, (folder / n).stat().st_mtime_ns, (folder / n).stat().st_size)
                for n in REQUIRED_FILES)
    return _load_cached(folder.resolve(), key)


def _check(cond: bool, folder: Path, what: str) -> None:
    if not cond:
        raise TemplateNotFoundError(f"template folder {folder} is corrupt: {what}; re-copy the "
                                    f"data/ folder of {UPSTREAM}")


#: The arrays of :class:`Template` read from its files (besides ``path`` and ``hash``).
_FIELDS = ("skin_faces", "mean_skin", "mean_wrap", "wrap_faces", "prism_faces", "full_to_cut",
           "cut_to_full", "excluded", "locked", "head", "hands", "toes", "back_of_head",
           "mouth", "body", "mirror_pairs", "mirror_weights", "wrap_shrink")


def _load(folder: Path) -> Template:
    """The template of ``folder``: its files parsed once, then the arrays from the cache
    (keyed by the files' bytes; parsing the text files took 0.13 s of every command)."""
    from ..cache import cached_arrays

    digest = _hash_files(folder)
    a = cached_arrays("template", (digest, "template-1"), lambda: _parse(folder), mmap=False)
    t = Template(path=folder, hash=digest, **{k: a[k] for k in _FIELDS})
    for sex in ("male", "female"):  # (Template.template_wrap: read from the same cache)
        t.derived(("template_wrap", sex), lambda: a[f"template_wrap_{sex}"])
    return t


def _parse(folder: Path) -> dict[str, np.ndarray]:
    """The arrays of :data:`_FIELDS` and the artist's full wraps, read from ``folder`` and
    checked."""
    skin = read_mesh(folder / "mean_male_skin.off")
    wrap = read_mesh(folder / "mean_male_skel.off")
    _check(skin.vertices.shape == (N_SKIN, 3) and skin.faces.shape == (N_SKIN_FACES, 3),
           folder, "mean_male_skin.off must have 23752 vertices / 47500 faces")
    _check(wrap.vertices.shape == (N_WRAP, 3) and wrap.faces.shape == (N_WRAP_FACES, 3),
           folder, "mean_male_skel.off must have 13391 vertices / 26552 faces")
    full_to_cut = read_sel(folder / "mapping_full_to_cut.sel")
    _check(full_to_cut.shape == (N_SKIN,), folder, "mapping_full_to_cut.sel must have 23752 lines")
    mapped = np.flatnonzero(full_to_cut >= 0)
    cut_to_full = np.full(N_WRAP, -1, dtype=np.int64)
    cut_to_full[full_to_cut[mapped]] = mapped
    _check(len(mapped) == N_WRAP and (cut_to_full >= 0).all(), folder,
           "mapping_full_to_cut.sel is not a bijection onto the cut wrap")

    # The cut wrap's faces are exactly the skin faces whose three vertices are mapped.
    inside = (full_to_cut[skin.faces] >= 0).all(axis=1)
    cand = np.flatnonzero(inside)
    key = {tuple(f): k for k, f in zip(cand, full_to_cut[skin.faces[cand]].tolist())}
    prism_faces = np.array([key.get(tuple(f), -1) for f in wrap.faces.tolist()], dtype=np.int64)
    _check(len(cand) == N_WRAP_FACES and (prism_faces >= 0).all(), folder,
           "the cut wrap's faces do not match the skin faces")

    head = read_sel(folder / "bo_head.sel")
    hands = read_sel(folder / "bo_hands.sel")
    toes = read_sel(folder / "bo_toes.sel")
    excluded = np.flatnonzero(full_to_cut < 0)
    union = np.union1d(np.union1d(head, hands), toes)
    _check(np.array_equal(union, excluded), folder, "head | hands | toes differs from E")
    pairs = read_ndar(folder / "head_mirror_weights.mat")
    _check(pairs.shape[0] == 3, folder, "head_mirror_weights.mat must be a 3 x n matrix")
    wraps = {f"template_wrap_{sex}": read_mesh(folder / f"template_{sex}_skel.off").vertices
             for sex in ("male", "female")}
    for name, v in wraps.items():
        _check(v.shape == (N_SKIN, 3), folder, f"{name[len('template_wrap_'):]}'s template "
               "wrap must have 23752 vertices")
    return dict(
        skin_faces=skin.faces,
        mean_skin=skin.vertices,
        mean_wrap=wrap.vertices,
        wrap_faces=wrap.faces,
        prism_faces=prism_faces,
        full_to_cut=full_to_cut,
        cut_to_full=cut_to_full,
        excluded=excluded,
        locked=np.unique(read_sel(folder / "bo_head_hands_toes.sel")),
        head=head,
        hands=hands,
        toes=toes,
        back_of_head=read_sel(folder / "bo_back_head.sel"),
        mouth=read_sel(folder / "mouth.sel"),
        body=read_sel(folder / "head_inverse.sel"),
        mirror_pairs=np.rint(pairs[:2].T).astype(np.int64),
        mirror_weights=pairs[2].astype(np.float64),
        wrap_shrink=read_vw(folder / "wrap_shrinking.vw", N_SKIN),
        **wraps,
    )
