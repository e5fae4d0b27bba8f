"""One browser tab of ``tailorme view``: its controls, its 3D scene and its worker thread.

Each tab (viser client) gets a :class:`ClientView` with its own
:class:`~tailorme.app.view_body.Session`, so tabs never share a body or a history. The
controls only record what the user asked for; a worker thread per tab does the work, in order:

* while a slider moves (measurement targets in cm, free latents) the worker shows
  :meth:`Session.preview` of the newest value (older ones are skipped, so the picture is never
  more than one update behind);
* :data:`RELEASE_S` after the last slider event the slider counts as released (viser sends
  no release event): the accumulated request is solved and post-processed
  (:meth:`Session.commit`) under a busy notification, and the intersection-free body replaces
  the preview;
* buttons (sample, load, sex, undo/redo, reset, export) queue jobs; a pending drag is committed
  before them. Bad input becomes one line ``tailorme: error: ...`` in the tab; the server
  keeps running.
"""

from __future__ import annotations

import collections
import tempfile
import threading
import time
import traceback
from pathlib import Path

import numpy as np

from ..errors import TailorMeError
from .view_body import Session

#: Seconds without a slider event after which the slider counts as released.
RELEASE_S = 0.5
#: Slider range: the population mean +- this many SD (the model accepts +-4 SD).
RANGE_SD = 3.0
#: Offset of the "before" body in side-by-side view per camera (to the screen's left), metres.
SIDE_BY_SIDE = {"front": (-1.3, 0.0, 0.0), "side": (0.0, 0.0, 0.9)}
#: The screen's right per camera preset, and how far (m) side by side aims to the right of the
#: bodies' middle: the control panel covers the right quarter of a 1280 px window.
SCREEN_RIGHT, PANEL_M = {"front": (1.0, 0.0, 0.0), "side": (0.0, 0.0, -1.0)}, 0.35
COLORS = {"skin": (228, 186, 160), "wrap": (196, 72, 62), "bones": (236, 230, 208)}
#: Camera presets (position, look-at), metres; the body faces +z, +y up, vertical FOV below.
CAMERAS = {"front": ((0.0, 0.95, 2.9), (0.0, 0.88, 0.0)),
           "side": ((2.9, 0.95, 0.0), (0.0, 0.88, 0.0))}
FOV_DEG = 45.0
FORMATS = ("obj", "ply", "glb")


def displacement_colors(before: np.ndarray, after: np.ndarray, faces: np.ndarray
                        ) -> tuple[np.ndarray, float]:
    """(23752, 4) uint8 colours of the signed displacement along the normals of ``before``
    (blue inwards, red outwards) and the colour scale's end in mm (at least 5 mm)."""
    from matplotlib import colormaps

    from ..mesh.geometry import vertex_normals

    d = 1000.0 * np.sum((after - before) * vertex_normals(before, faces), axis=1)
    lim = max(5.0, float(np.percentile(np.abs(d), 99)))
    rgba = colormaps["coolwarm"](np.clip(0.5 + 0.5 * d / lim, 0.0, 1.0))
    return (255 * rgba).astype(np.uint8), lim


class ClientView:
    """The controls, scene and worker of one viser client (browser tab)."""

    def __init__(self, client, models, sex: str = "female", first=None, seed: int = 0):
        """``first``: the :class:`~tailorme.app.view_body.Origin` the tab starts from (None:
        a person of ``sex`` drawn with ``seed``)."""
        self.client, self.models = client, models
        self.session = Session(models)
        self.seed = seed
        self._cond = threading.Condition()
        self._jobs: collections.deque = collections.deque()
        self._drag: dict | None = None       # {"targets": {}, "latents": {}} not yet committed
        self._drag_seq = self._shown_seq = 0
        self._last_event = 0.0
        self._stop = False
        self._scene_lock = threading.RLock()   # toggles (viser's pool) vs the worker
        self._view = "front"                   # the last camera preset
        self.template = models.template
        self._build_gui(sex)
        self._build_scene()
        self._submit(lambda: self._start(sex, first))
        self._thread = threading.Thread(target=self._loop, name=f"view-{client.client_id}",
                                        daemon=True)
        self._thread.start()

    # worker ----------------------------------------------------------------------------------
    def stop(self) -> None:
        with self._cond:
            self._stop = True
            self._cond.notify_all()

    def _submit(self, job) -> None:
        with self._cond:
            self._jobs.append(job)
            self._cond.notify_all()

    def _slider_event(self, kind: str, key, value: float) -> None:
        with self._cond:
            if self._drag is None:
                self._drag = {"targets": {}, "latents": {}}
            self._drag[kind][key] = float(value)
            self._drag_seq += 1
            self._last_event = time.monotonic()
            self._cond.notify_all()

    def _next_action(self):
        """Wait for the next thing to do: ("preview", drag), ("commit", drag), ("job", fn) or
        None to stop."""
        with self._cond:
            while not self._stop:
                if self._drag is not None and self._drag_seq != self._shown_seq:
                    self._shown_seq = self._drag_seq
                    return "preview", {k: dict(v) for k, v in self._drag.items()}
                wait = 1.0
                if self._drag is not None:
                    wait = self._last_event + RELEASE_S - time.monotonic()
                    if wait <= 0 or self._jobs:
                        drag, self._drag = self._drag, None
                        return "commit", drag
                elif self._jobs:
                    return "job", self._jobs.popleft()
                self._cond.wait(min(wait, 1.0))
            return None

    def _loop(self) -> None:
        while (action := self._next_action()) is not None:
            kind, what = action
            try:
                if kind == "preview":
                    self._show_preview(what)
                elif kind == "commit":
                    self._busy("post-processing", lambda: self._commit(what))
                else:
                    what()
            except TailorMeError as exc:
                self.error(str(exc))
                self._sync_controls()
            except Exception as exc:  # keep the tab (and the server) alive, say what broke
                traceback.print_exc()
                self.error(f"{type(exc).__name__}: {exc}")

    def _busy(self, title: str, fn):
        note = self.client.add_notification(title, "tailorme is working ...", loading=True,
                                            with_close_button=False)
        self.status.content = f"*{title} ...*"
        try:
            return fn()
        finally:
            note.remove()

    def error(self, line: str) -> None:
        """One line in the tab (notification and status); the session is unchanged."""
        msg = f"tailorme: error: {line.splitlines()[0] if line else 'unknown error'}"
        self.status.content = f"**{msg}**"
        self.client.add_notification("error", msg, color="red", auto_close_seconds=15.0)

    # jobs ------------------------------------------------------------------------------------
    def _start(self, sex: str, first) -> None:
        if first is not None:
            self._show(self.session.begin(first))
        else:
            self._show(self._busy("sampling", lambda: self.session.sample(sex, self.seed)))

    def _commit(self, drag: dict) -> None:
        req = self.session.request_with(drag["targets"], drag["latents"])
        self._show(self.session.commit(req))

    def sample_new(self) -> None:
        self.seed += 1
        sex, seed = self.sex.value, self.seed
        self._submit(lambda: self._show(self._busy("sampling",
                                                   lambda: self.session.sample(sex, seed))))

    def switch_sex(self, sex: str) -> None:
        seed = self.seed
        self._submit(lambda: self._show(self._busy("switching model",
                                                   lambda: self.session.switch_sex(sex, seed))))

    def load_bytes(self, name: str, content: bytes) -> None:
        """A scan uploaded from the tab, read from a temporary file of its own name (so
        the reader sees its suffix and a bad file's one line names it)."""
        base = Path(name).name or "upload"

        def job():
            with tempfile.TemporaryDirectory() as tmp:
                path = Path(tmp) / base
                path.write_bytes(content)
                try:
                    body = self._busy("fitting the scan", lambda: self.session.load(
                        path, self.sex.value, name=base))
                except TailorMeError as exc:
                    raise type(exc)(str(exc).replace(str(path), base)) from None
            self._show(body)
        self._submit(job)

    def _history(self, step) -> None:
        body = step()
        if body is not None:
            self._show(body)

    def _reset(self, part: str) -> None:
        idx = self._latent_indices_of(self.session.pipeline().model, part)
        req = self.session.request_with(drop_latents=idx)
        self._show(self._busy("post-processing", lambda: self.session.commit(req)))

    def export(self) -> None:
        fmt = self.format.value

        def job():
            data = self._busy("exporting", lambda: self.session.export(fmt))
            self.client.send_file_download(f"tailorme-{self.session.sex}-{fmt}.zip", data,
                                           save_immediately=True)
            self.status.content = f"exported {fmt.upper()} + JSON ({len(data) / 1e6:.1f} MB)"
        self._submit(job)

    # controls --------------------------------------------------------------------------------
    def _build_gui(self, sex: str) -> None:
        gui = self.client.gui
        model = self.models.pipeline(sex).model
        gui.add_markdown("**tailorme view**: edit a body, its skeleton wrap and bones")
        self.status = gui.add_markdown("*starting ...*")
        with gui.add_folder("Body"):
            self.sex = gui.add_dropdown("sex", ("female", "male"), initial_value=sex)
            self.sex.on_update(self._user(lambda e: self.switch_sex(e.target.value)))
            b = gui.add_button("sample a new person")
            b.on_click(self._user(lambda e: self.sample_new()))
            up = gui.add_upload_button("load scan", mime_type="*/*",
                                       hint="a skin in the template's topology, any mesh "
                                            "file tailorme fit reads")
            up.on_upload(self._user(lambda e: self.load_bytes(e.target.value.name,
                                                              e.target.value.content)))
            undo, redo = gui.add_button("undo"), gui.add_button("redo")
            undo.on_click(self._user(lambda e: self._submit(
                lambda: self._history(self.session.undo))))
            redo.on_click(self._user(lambda e: self._submit(
                lambda: self._history(self.session.redo))))
        with gui.add_folder("Show"):
            self.show = {k: gui.add_checkbox(k, initial_value=k != "bones")
                         for k in ("skin", "wrap", "bones")}
            self.opacity = gui.add_slider("skin opacity", 0.1, 1.0, 0.05, 0.5)
            self.mode = gui.add_dropdown("view", ("after", "before", "side by side"),
                                         initial_value="after")
            self.colormap = gui.add_checkbox("displacement colour map", initial_value=False)
            self.legend = gui.add_markdown("")
            for h in (*self.show.values(), self.opacity, self.colormap):
                h.on_update(lambda e: self._apply_visibility())
            self.mode.on_update(lambda e: self.camera(self._view))  # aimed at both bodies
            for name in CAMERAS:
                gui.add_button(f"{name} camera").on_click(
                    lambda e, name=name: self.camera(name))
        with gui.add_folder("Measurements (cm)"):
            self.readout = gui.add_markdown("")
            self.meas = {}
            for k in model.measurements:
                lo, hi = self._meas_range(model, k)
                s = gui.add_slider(k.replace("_", " "), lo, hi, 0.1, round(0.5 * (lo + hi), 1),
                                   hint=f"absolute target, cm; range: population mean "
                                        f"+-{RANGE_SD:g} SD")
                s.on_update(self._user(lambda e, k=k: self._slider_event(
                    "targets", k, e.target.value / 100.0)))
                self.meas[k] = s
        self.latents, self._ranges_of = {}, sex
        for part, title in (("skeleton", "Skeleton latents"), ("soft", "Soft-tissue latents")):
            with gui.add_folder(title, expand_by_default=False):
                gui.add_button(f"reset {part} latents").on_click(
                    self._user(lambda e, part=part: self._submit(lambda: self._reset(part))))
                for i in self._latent_indices_of(model, part):
                    lo, hi = self._latent_range(model, i)
                    s = gui.add_slider(f"z{i}", lo, hi, 0.01, round(0.5 * (lo + hi), 2))
                    s.on_update(self._user(lambda e, i=i: self._slider_event(
                        "latents", i, e.target.value)))
                    self.latents[i] = s
        with gui.add_folder("Export"):
            self.format = gui.add_dropdown("format", FORMATS, initial_value="obj")
            gui.add_button("export skin, wrap, bones + JSON").on_click(
                self._user(lambda e: self.export()))

    @staticmethod
    def _latent_indices_of(model, part: str) -> list[int]:
        s = model.layout.slices["z_skel" if part == "skeleton" else "z_soft"]
        return list(range(s.start, s.stop))

    @staticmethod
    def _latent_range(model, i: int) -> tuple[float, float]:
        """Slider range of code entry ``i``: its mean +- RANGE_SD SD (the latent Gaussian)."""
        mu, sd = float(model.card.code_mean[i]), float(model.card.code_sd[i])
        return round(mu - RANGE_SD * sd, 2), round(mu + RANGE_SD * sd, 2)

    @staticmethod
    def _meas_range(model, k: str, value: float | None = None) -> tuple[float, float]:
        """Slider range in cm: the population mean +- RANGE_SD SD, widened to hold ``value``
        (m) within the model's own limits."""
        i = model.measurements.index(k)
        mu, sd = float(model.card.m_mean[i]), float(model.card.m_std[i])
        lo, hi = mu - RANGE_SD * sd, mu + RANGE_SD * sd
        if value is not None:
            tlo, thi = model.card.target_range(k)
            lo, hi = max(min(lo, value), tlo), min(max(hi, value), thi)
        return round(100 * lo, 1), round(100 * hi, 1)

    @staticmethod
    def _user(fn):
        """A callback that runs only for the user's own changes (not the server's syncs)."""
        async def cb(event):
            if event.client is not None:
                fn(event)
        return cb

    def _sync_controls(self) -> None:
        """Sliders and readout to the current body (the server's own sets are ignored)."""
        if self.session.index < 0:
            return
        body = self.session.current
        model = self.session.pipeline().model
        with self.client.atomic():
            if self.sex.value != body.sex:
                self.sex.value = body.sex
            for k, s in self.meas.items():
                v = body.request.targets.get(k, body.measured[k])
                s.min, s.max = self._meas_range(model, k, v)
                s.value = float(np.clip(round(100 * v, 1), s.min, s.max))
            for i, s in self.latents.items():
                if self._ranges_of != body.sex:  # the other model's latent Gaussian
                    s.min, s.max = self._latent_range(model, i)
                s.value = float(np.clip(round(float(body.code[i]), 2), s.min, s.max))
            self._ranges_of = body.sex
        self._readout(body.measured)

    def _readout(self, measured: dict, note: str = "") -> None:
        model = self.session.pipeline().model
        rows = ["| | now | population |", "|---|---:|---:|"]
        for k in model.measurements:
            i = model.measurements.index(k)
            mu, sd = 100 * model.card.m_mean[i], 100 * model.card.m_std[i]
            rows.append(f"| {k.replace('_', ' ')} | **{100 * measured[k]:.1f}** | "
                        f"{mu - RANGE_SD * sd:.0f}-{mu + RANGE_SD * sd:.0f} |")
        self.readout.content = "\n".join(rows) + (f"\n\n{note}" if note else "")

    # scene -----------------------------------------------------------------------------------
    def _build_scene(self) -> None:
        sc, t = self.client.scene, self.template
        # no shadows: a shadow pass doubles the drawing of 150k triangles per frame
        sc.add_grid("/floor", width=4.0, height=4.0, plane="xz", cell_size=0.25,
                    shadow_opacity=0.0)
        faces = {"skin": t.skin_faces, "wrap": t.skin_faces, "bones": t.bones.faces}
        empty = {"skin": t.mean_skin, "wrap": t.mean_skin, "bones": t.bones.vertices}
        self.nodes = {}
        for group in ("after", "before"):
            self.nodes[group] = sc.add_frame(f"/{group}", show_axes=False)
            for k in ("skin", "wrap", "bones"):
                self.nodes[group, k] = sc.add_mesh_simple(
                    f"/{group}/{k}", empty[k], faces[k], color=COLORS[k],
                    opacity=0.5 if k == "skin" else None, side="double" if k == "skin"
                    else "front", visible=False, cast_shadow=False, receive_shadow=False)
        self.nodes["displacement"] = None

    def camera(self, name: str) -> None:
        self._view = name
        self._apply_visibility()
        pos, look = (np.array(v) for v in CAMERAS[name])
        if self.mode.value == "side by side":
            shift = 0.5 * np.array(SIDE_BY_SIDE[name]) + PANEL_M * np.array(SCREEN_RIGHT[name])
            pos, look = pos * 1.3 + shift, look + shift
        cam = self.client.camera
        cam.up_direction = (0.0, 1.0, 0.0)
        cam.fov = np.radians(FOV_DEG)
        cam.position, cam.look_at = pos, look

    def _apply_visibility(self) -> None:
        with self._scene_lock:
            self._visibility()

    def _visibility(self) -> None:
        mode, cmap = self.mode.value, self.colormap.value
        opacity = float(self.opacity.value)
        with self.client.atomic():
            self.nodes["after"].visible = mode != "before"
            self.nodes["before"].visible = mode != "after"
            self.nodes["before"].position = (SIDE_BY_SIDE[self._view]
                                             if mode == "side by side" else (0.0, 0.0, 0.0))
            for g in ("after", "before"):
                for k in ("skin", "wrap", "bones"):
                    node = self.nodes[g, k]
                    node.visible = self.show[k].value and not (k == "skin" and cmap
                                                               and g == "after")
                    if k == "skin":
                        node.opacity = None if opacity >= 0.999 else opacity
            if self.nodes["displacement"] is not None:
                self.nodes["displacement"].visible = cmap and mode != "before"
        if cmap and self.nodes["displacement"] is None and self.session.index >= 0:
            self._colormap(self.session.current.post.layers.skin)

    def _colormap(self, skin: np.ndarray) -> None:
        """The displacement from the origin's body as vertex colours of the skin (GLB)."""
        if not self.colormap.value or self.session.index < 0:
            return
        import trimesh

        before = self.session.current.origin.post.layers.skin
        rgba, lim = displacement_colors(before, skin, self.template.skin_faces)
        mesh = trimesh.Trimesh(skin, self.template.skin_faces, vertex_colors=rgba,
                               process=False)
        with self._scene_lock:
            self.nodes["displacement"] = self.client.scene.add_mesh_trimesh(
                "/after/displacement", mesh, visible=self.mode.value != "before",
                cast_shadow=False, receive_shadow=False)
        self.legend.content = (f"displacement from the original body along its normals: "
                               f"blue {-lim:.0f} mm (inwards) .. red +{lim:.0f} mm (outwards)")

    def _show(self, body) -> None:
        """Put a committed (post-processed) body on screen and the controls to it."""
        post, origin = body.post, body.origin.post
        with self.client.atomic():
            for g, p in (("after", post), ("before", origin)):
                self.nodes[g, "skin"].vertices = p.layers.skin.astype(np.float32)
                self.nodes[g, "wrap"].vertices = p.full_wrap.astype(np.float32)
                if p.bones is not None:
                    self.nodes[g, "bones"].vertices = p.bones.astype(np.float32)
        self._apply_visibility()
        self._colormap(post.layers.skin)
        self._sync_controls()
        if self.session.index == 0 and len(self.session.history) == 1:
            self.camera("front")
        s = self.session
        edits = len(body.request.targets) + len(body.request.latents)
        self.status.content = (
            f"**{body.origin.label}** ({body.sex}; {edits} edited value(s); "
            f"{post.intersections} intersections; {body.seconds:.1f} s) "
            f"· step {s.index + 1}/{len(s.history)}"
            + "".join(f"\n\nnote: {n}" for n in body.notes))

    def _show_preview(self, drag: dict) -> None:
        p = self.session.preview(drag["targets"], drag["latents"])
        with self.client.atomic():
            self.nodes["after", "skin"].vertices = p.skin.astype(np.float32)
            self.nodes["after", "wrap"].vertices = p.wrap.astype(np.float32)
        self._colormap(p.skin)
        self._readout(p.measured, note="*preview: release the slider for the finished body*")
        self.status.content = f"*editing (preview {1000 * p.seconds:.0f} ms)*"
