"""The state of one ``tailorme view`` session: a body, its edits, undo/redo and export.

Nothing here knows about the browser (:mod:`tailorme.app.view` draws it); everything is a
call on the public library (paper 6.5 for the edits, section 5 for the post-processing).

* An :class:`Origin` is where edits start: a person drawn from the model's latent Gaussian
  (:meth:`Session.sample`) or a loaded scan fitted by the model (:meth:`Session.load`).
* A :class:`Body` is one entry of the history: the origin plus the *accumulated*
  :class:`~tailorme.shape.edit.EditRequest` (absolute measurement targets, free latent values),
  always solved from the origin (a single edit as ``tailorme edit`` makes it, so a chain of
  slider moves does not drift), post-processed (intersection-free).
* :meth:`Session.preview` is the fast path while a slider moves: the editor's first step (the
  injected entries moved by the requested change over the population SD, confined to the
  measurement's region as the edit is), one decode, no solve and no post-processing; the
  delta it adds is taken relative to the current body, so the preview starts where the body is.
* :meth:`Session.commit` is the full edit + post-processing run when the slider is released.

``bench/editor.py`` measures both (median and p95 of the previews over a 50-update drag, of
the commits over several releases), in process and end to end in headless Chromium.
"""

from __future__ import annotations

import io
import json
import tempfile
import threading
import time
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..core.layers import Layers
from ..core.measure import measure
from ..core.meshio import load_scan
from ..core.sex import SEXES, Sex
from ..core.template import N_WRAP, load_template
from ..errors import InvalidInputError
from ..shape.edit import EditRequest, region_weights
from ..shape.export import FORMATS, export_body
from ..shape.model import TailorMe
from ..shape.pipeline import Pipeline

#: History entries kept per session (each holds a post-processed body, about 3 MB).
MAX_HISTORY = 50
#: Finite-difference step of :meth:`Models.gains`, and the largest preview step, in units of a
#: measurement's code direction (its z-score).
PROBE_STEP, MAX_U = 0.5, 4.0
#: A gain below this fraction of the measurement's SD per unit is not trusted (unit gain then).
MIN_GAIN = 0.05


def resolve_side(layout, request: EditRequest) -> str:
    """The side post-processing moves: ``"wrap"`` when the request touches the skeleton (a
    skeleton latent or length), else ``"skin"`` (soft tissue over a fixed skeleton), as
    :meth:`tailorme.shape.pipeline.Pipeline.edit` chooses."""
    skel = (any(layout.part_of(int(i)) == "skeleton" for i in request.latents)
            or any(layout.is_skeleton_measurement(k) for k in request.names()))
    return "wrap" if skel else "skin"


class Models:
    """The models and their pipelines, one per sex, loaded on first use and shared by every
    session (read-only apart from the lazily built operators, so the heavy steps of one sex
    run one at a time under :meth:`lock`)."""

    def __init__(self, template=None, paths: dict | None = None, device: str = "cpu"):
        self.template = template or load_template()
        self.paths = dict(paths or {})
        self.device = device
        self._pipes: dict[str, Pipeline] = {}
        self._gains: dict[str, dict] = {}
        self._locks = {s: threading.Lock() for s in SEXES}
        self._loading = threading.Lock()

    def pipeline(self, sex: str) -> Pipeline:
        sex = Sex.parse(sex).value
        with self._loading:
            if sex not in self._pipes:
                model = TailorMe.load(self.paths.get(sex, sex), self.template, self.device)
                pipe = Pipeline(model).warm()
                self._gains[sex] = self._measure_gains(pipe)
                self._pipes[sex] = pipe
            return self._pipes[sex]

    def lock(self, sex: str) -> threading.Lock:
        return self._locks[sex]

    def gains(self, sex: str) -> dict:
        """Metres of each measurement per unit of its code direction (the editor's, confined
        to the measurement's region as edits are), by a finite difference at the latent mean,
        measured once per model. The decoder follows an injected z-score only partly (the
        waist by about a fifth), so the previews step by these instead of the population SD."""
        self.pipeline(sex)
        return self._gains[sex]

    def _measure_gains(self, pipe: Pipeline) -> dict:
        model, editor = pipe.model, pipe.editor
        mean = model.latent_gaussian()[0]
        base = model.decode(mean[None]).double().cpu().numpy()[0]
        m0 = measure(Layers.from_sample(base), self.template)
        out = {}
        for k, d in zip(model.measurements, editor.directions()):
            w = (region_weights(self.template, [k], editor.config.falloff)
                 if editor.config.local else None)
            wraps, skins = editor.outputs(mean + PROBE_STEP * d, None, base, w)
            g = (measure(Layers(wraps[0], skins[0]), self.template)[k] - m0[k]) / PROBE_STEP
            sd = model.measurement_std(k)
            out[k] = g if g > MIN_GAIN * sd else sd  # a dead or reversed response
        return out


@dataclass(frozen=True, eq=False)
class Origin:
    """Where a body's edits start: ``code`` (n_code,) z~, ``scan`` (23752, 3) the loaded scan
    (delta manipulation and head stitch) or None for a sampled person, ``raw`` the layers edits
    are relative to (g(z~), or the fitted wrap with the scan), ``base`` (37143, 3) g(z~),
    ``post`` its post-processed layers and their measurements (name -> metres)."""

    sex: str
    label: str
    code: np.ndarray
    scan: np.ndarray | None
    raw: Layers
    base: np.ndarray
    post: object            # tailorme.shape.post.PostResult
    measured: dict
    notes: tuple[str, ...] = ()
    fit_mm: float | None = None     # skin error of the fit (Eq. 10), loaded scans only

    def body(self, seconds: float = 0.0) -> "Body":
        """The origin itself as a history entry (nothing requested)."""
        return Body(self, EditRequest(), self.code, self.raw, self.base, self.post,
                    self.measured, seconds, self.notes)


@dataclass(frozen=True, eq=False)
class Body:
    """One history entry: ``origin`` edited by ``request``; ``code``, the layers before
    (``raw``) and after post-processing (``post``), ``base`` = g(code) (37143, 3) and the
    measurements of the post-processed layers (name -> metres)."""

    origin: Origin
    request: EditRequest
    code: np.ndarray
    raw: Layers
    base: np.ndarray
    post: object            # tailorme.shape.post.PostResult
    measured: dict
    seconds: float = 0.0
    notes: tuple[str, ...] = ()

    @property
    def sex(self) -> str:
        return self.origin.sex

    def summary(self) -> dict:
        """JSON of the body: measurements (metres and cm), the request, the code, checks."""
        return {"sex": self.sex, "source": self.origin.label, "fit_mm": self.origin.fit_mm,
                "unit": "m",
                "measurements": dict(self.measured),
                "measurements_cm": {k: round(100.0 * v, 2) for k, v in self.measured.items()},
                "request": {"targets": dict(self.request.targets),
                            "latents": {str(k): v for k, v in self.request.latents.items()}},
                "latent": [float(v) for v in self.code],
                "intersections": int(self.post.intersections),
                "wrap_vertices_outside_skin": int(self.post.wrap_outside),
                "notes": list(self.notes)}


@dataclass(frozen=True, eq=False)
class Preview:
    """A body while a slider moves: ``skin`` (23752, 3), ``wrap`` (23752, 3) the full wrap
    (E from the skin, not shrunk), measured values (name -> metres), seconds taken."""

    skin: np.ndarray
    wrap: np.ndarray
    measured: dict
    seconds: float


@dataclass
class Session:
    """One browser tab's body and history (not shared: each tab gets its own)."""

    models: Models
    history: list = field(default_factory=list)
    index: int = -1
    _gains: dict = field(default_factory=dict, repr=False)  # of the current body, _gain()

    @property
    def template(self):
        return self.models.template

    @property
    def current(self) -> Body:
        if self.index < 0:
            raise InvalidInputError("no body yet: sample a person or load a scan")
        return self.history[self.index]

    @property
    def sex(self) -> str:
        return self.current.sex

    def pipeline(self, sex: str | None = None) -> Pipeline:
        return self.models.pipeline(sex or self.sex)

    def _push(self, body: Body) -> Body:
        del self.history[self.index + 1:]           # a new step drops the redo branch
        self.history.append(body)
        del self.history[:max(0, len(self.history) - MAX_HISTORY)]
        self.index = len(self.history) - 1
        return body

    # origins ---------------------------------------------------------------------------------
    def begin(self, origin: Origin) -> Body:
        """Start from an existing origin (shared by tabs: it is immutable)."""
        return self._push(origin.body())

    def sample(self, sex: str = "female", seed: int = 0) -> Body:
        """A new person of ``sex`` drawn from the model (``seed``), post-processed."""
        pipe = self.pipeline(sex)
        t0 = time.perf_counter()
        code = pipe.model.sample(1, seed=int(seed))[0]
        base = pipe.model.decode(code[None]).double().cpu().numpy()[0]
        raw = Layers.from_sample(base)
        with self.models.lock(sex):
            post = pipe.post(raw, resolve="wrap")
        origin = Origin(sex, f"sampled {sex}, seed {int(seed)}", code, None, raw, base, post,
                        measure(post.layers, self.template))
        return self._push(origin.body(time.perf_counter() - t0))

    def load(self, path: str | Path, sex: str | None = None, name: str | None = None) -> Body:
        """Load a scan (OFF/OBJ/PLY in template topology, checked and aligned as ``tailorme
        fit`` does), fit it with the ``sex`` model and post-process. Bad files raise one-line
        :class:`~tailorme.errors.TailorMeError`; the session is unchanged then."""
        scan = load_scan(path, self.template).skin
        return self._fit(scan, sex or (self.sex if self.index >= 0 else "female"),
                         name or Path(path).name)

    def _fit(self, scan: np.ndarray, sex: str, label: str) -> Body:
        pipe = self.pipeline(sex)
        t0 = time.perf_counter()
        with self.models.lock(sex):
            out = pipe.fit(scan)
        base = pipe.model.decode(out.code[None]).double().cpu().numpy()[0]
        raw = Layers(base[:N_WRAP], scan)
        origin = Origin(sex, label, out.code, scan, raw, base, out.post, dict(out.after),
                        out.notes, float(out.skin_mae_mm))
        return self._push(origin.body(time.perf_counter() - t0))

    def switch_sex(self, sex: str, seed: int = 0) -> Body:
        """The same scan fitted by the other model, or a person of ``sex`` (``seed``)."""
        o = self.current.origin
        if o.scan is not None:
            return self._fit(o.scan, sex, o.label)
        return self.sample(sex, seed)

    # edits -----------------------------------------------------------------------------------
    def request_with(self, targets: dict | None = None, latents: dict | None = None,
                     drop_latents=()) -> EditRequest:
        """The current request with ``targets`` (name -> m) and ``latents`` (index -> value)
        added and the latent indices ``drop_latents`` removed (back to the origin's)."""
        r = self.current.request
        lat = {int(k): float(v) for k, v in {**r.latents, **(latents or {})}.items()
               if int(k) not in set(map(int, drop_latents))}
        return EditRequest(targets={**r.targets, **{k: float(v) for k, v in
                                                    (targets or {}).items()}}, latents=lat)

    def _layers(self, b: Body, code: np.ndarray, weights) -> Layers:
        """Output layers of ``code`` relative to the body ``b``: its raw layers plus the
        (region-weighted) change of the decode from g(b.code), as the editor's outputs."""
        wraps, skins = self.pipeline().editor.outputs(code, b.raw.skin, b.base, weights)
        return Layers(b.raw.wrap + wraps[0] - b.base[:N_WRAP], skins[0])

    def _gain(self, b: Body, k: str) -> float:
        """Metres of measurement ``k`` per unit of its code direction near body ``b``: the
        model's (:meth:`Models.gains`), then secant updates from this body's previews."""
        if self._gains.get("body") is not b:
            self._gains = {"body": b, "raw": measure(b.raw, self.template)}
        return self._gains.get(k) or self.models.gains(b.sex)[k]

    def preview(self, targets: dict | None = None, latents: dict | None = None) -> Preview:
        """The fast path: the current body with measurement ``targets`` (m) and ``latents``
        moved along the editor's directions by one step (:meth:`_gain`) and decoded once (no
        solve, no post-processing)."""
        t0 = time.perf_counter()
        b, pipe = self.current, self.pipeline()
        model, editor = pipe.model, pipe.editor
        targets, latents = dict(targets or {}), dict(latents or {})
        model.card.check_request(EditRequest(targets=targets, latents=latents))
        weights = (region_weights(self.template, list(targets), editor.config.falloff)
                   if editor.config.local and targets and not latents else None)
        code, steps = b.code.copy(), {}
        for k, t in targets.items():
            change = float(t) - b.measured[k]
            u = float(np.clip(change / self._gain(b, k), -MAX_U, MAX_U))
            code += u * editor.directions()[model.measurements.index(k)]
            steps[k] = u
        for i, v in latents.items():
            code[int(i)] = float(v)
        layers = self._layers(b, code, weights)
        measured = measure(layers, self.template)
        if len(steps) == 1 and not latents:    # secant update of the one slider's gain
            (k, u), = steps.items()
            g = (measured[k] - self._gains["raw"][k]) / u if abs(u) > 0.05 else 0.0
            if g > MIN_GAIN * model.measurement_std(k):
                self._gains[k] = g
        return Preview(layers.skin, layers.full_wrap(self.template, shrink=False), measured,
                       time.perf_counter() - t0)

    def commit(self, request: EditRequest) -> Body:
        """Solve ``request`` (accumulated: targets and latents) from the origin and
        post-process; the result is the new current body (undo returns to the one before)."""
        o, pipe = self.current.origin, self.pipeline()
        pipe.model.card.check_request(request)
        t0 = time.perf_counter()
        if not (request.targets or request.latents):
            return self._push(o.body())
        with self.models.lock(o.sex):
            ed = pipe.editor(o.code, request, scan=o.scan, stitch_head=False)
            post = pipe.post(ed.layers, scan=o.scan,
                             resolve=resolve_side(pipe.model.layout, request))
        raw = Layers(o.raw.wrap + ed.layers.wrap - o.base[:N_WRAP], ed.layers.skin)
        base = pipe.model.decode(ed.code[None]).double().cpu().numpy()[0]
        notes = ((f"the edit stopped at its bound ({ed.stopped})",)
                 if ed.stopped in ("iterations", "seconds") else ())
        return self._push(Body(o, request, ed.code, raw, base, post,
                               measure(post.layers, self.template),
                               time.perf_counter() - t0, notes))

    def undo(self) -> Body | None:
        if self.index <= 0:
            return None
        self.index -= 1
        return self.current

    def redo(self) -> Body | None:
        if self.index >= len(self.history) - 1:
            return None
        self.index += 1
        return self.current

    # export ----------------------------------------------------------------------------------
    def export(self, fmt: str = "obj", stem: str = "tailorme") -> bytes:
        """A zip of ``<stem>_skin``, ``<stem>_wrap`` (full), ``<stem>_bones`` in ``fmt`` and
        ``<stem>.json`` (:meth:`Body.summary`) of the current body."""
        if fmt not in FORMATS:
            raise InvalidInputError(f"unknown mesh format {fmt!r} (use {', '.join(FORMATS)})")
        b = self.current
        buf = io.BytesIO()
        with tempfile.TemporaryDirectory() as tmp:
            files = export_body(tmp, stem, b.post.layers, self.template, fmt,
                                full_wrap=b.post.full_wrap, bones=b.post.bones)
            with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
                for f in files:
                    zf.write(f, f.name)
                zf.writestr(f"{stem}.json", json.dumps(b.summary(), indent=1))
        return buf.getvalue()

