"""From a scan to edited, intersection-free layers (paper sections 5 and 6.4).

:class:`Pipeline` holds one model with its fitter, editor and post-processor, all built once,
and runs the three jobs users come for:

* :meth:`Pipeline.fit`: fit a skin, infer its skeleton wrap, post-process (wrap resolved
  beneath the scan, which stays as it is apart from face symmetry and smoothing);
* :meth:`Pipeline.edit`: fit, then change measurements / latents by delta manipulation
  X' = X + g(z) - g(z~) with the scan's head stitched back, then post-process. A soft-tissue-
  only edit keeps the skeleton and resolves the *skin* (symmetric mode); any skeleton change
  resolves the wrap;
* :meth:`Pipeline.sample`: new people drawn from the latent distribution, post-processed.

Each returns :class:`Outcome` objects whose :meth:`Outcome.summary` is the JSON the CLI
writes (``skin_mae_mm``, ``latent``, ``measurements_before``, ``measurements_after``,
``intersections``, ``seconds``, ...).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from .edit import Editor, EditRequest
from .fit import FitConfig, Fitter
from ..core.layers import Layers
from ..core.measure import measure
from .post import PostConfig, PostProcessor, PostResult


@dataclass(frozen=True, eq=False)
class Outcome:
    """One body through the pipeline: the output ``post`` result and what led to it."""

    post: PostResult
    code: np.ndarray
    before: dict                      # measurements (m) of the input / fit
    after: dict                       # measurements (m) of the output layers
    skin_mae_mm: float | None = None  # fit error (Eq. 6) against the scan
    edit_errors_mm: dict = field(default_factory=dict)
    seconds: dict = field(default_factory=dict)

    @property
    def layers(self) -> Layers:
        return self.post.layers

    def summary(self) -> dict:
        """JSON-ready summary (metres for measurements, mm for errors)."""
        return {
            "skin_mae_mm": self.skin_mae_mm, "latent": [float(v) for v in self.code],
            "measurements_before": self.before, "measurements_after": self.after,
            "edit_errors_mm": self.edit_errors_mm, "intersections": int(self.post.intersections),
            "wrap_vertices_outside_skin": int(self.post.wrap_outside),
            "seconds": float(sum(self.seconds.values())),
            "seconds_by_step": {k: float(v) for k, v in self.seconds.items()},
            "post_seconds_by_step": {k: float(v) for k, v in self.post.seconds.items()},
        }


class Pipeline:
    """Fit / edit / sample with one :class:`~tailorme.shape.model.TailorMe` model."""

    def __init__(self, model, fit_config: FitConfig | None = None,
                 post_config: PostConfig | None = None):
        self.model = model
        self.fitter = Fitter(model, fit_config)
        self.editor = Editor(model)
        self.post = PostProcessor(model.template, model.sex, post_config)

    @property
    def template(self):
        return self.model.template

    def warm(self) -> "Pipeline":
        self.post.warm()
        _ = self.editor.stitcher
        return self

    def fit(self, skin: np.ndarray) -> Outcome:
        """Fit one scan (23752, 3) m; the output skin is the scan, post-processed."""
        t0 = time.perf_counter()
        res = self.fitter(skin)
        t1 = time.perf_counter()
        body = Layers(res.layers[0].wrap, res.target[0])
        post = self.post(body, scan=res.target[0], resolve="wrap")
        t2 = time.perf_counter()
        before = measure(body, self.template)
        return Outcome(post, res.code[0], before, measure(post.layers, self.template),
                       float(res.skin_mae_mm[0]), seconds={"fit": t1 - t0, "post": t2 - t1})

    def edit(self, skin: np.ndarray, request: EditRequest) -> Outcome:
        """Fit ``skin``, apply ``request`` by delta manipulation, post-process."""
        t0 = time.perf_counter()
        res = self.fitter(skin)
        t1 = time.perf_counter()
        ed = self.editor(res.code[0], request, scan=res.target[0], stitch_head=False)
        t2 = time.perf_counter()
        post = self.post(ed.layers, scan=res.target[0], resolve=self._side(request))
        t3 = time.perf_counter()
        return Outcome(post, ed.code, ed.before, measure(post.layers, self.template),
                       float(res.skin_mae_mm[0]), ed.errors_mm,
                       {"fit": t1 - t0, "edit": t2 - t1, "post": t3 - t2})

    def _side(self, request: EditRequest) -> str:
        """Soft tissue only -> keep the wrap, move the skin; else move the wrap."""
        skel_names = self.model.measurements[:self.model.net.config.n_skel_meas]
        s = self.model.layout.slices
        skel_latent = any(s["z_skel"].start <= int(i) < s["m_skel"].stop for i in request.latents)
        skel = skel_latent or any(k in skel_names for k in request.names())
        return "wrap" if skel else "skin"

    def sample(self, n: int, seed: int = 0, scale: float = 1.0, progress=None) -> list[Outcome]:
        """``n`` new people from the latent distribution, decoded and post-processed."""
        codes = self.model.sample(n, seed, scale)
        out = []
        for i, code in enumerate(codes):
            t0 = time.perf_counter()
            body = self.model.decode_layers(code[None])[0]
            t1 = time.perf_counter()
            post = self.post(body, resolve="wrap")
            t2 = time.perf_counter()
            m = measure(post.layers, self.template)
            out.append(Outcome(post, code, measure(body, self.template), m,
                               seconds={"decode": t1 - t0, "post": t2 - t1}))
            if progress is not None:
                progress(i + 1, n)
        return out
