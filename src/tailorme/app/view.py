"""``tailorme view``: the interactive editor in the browser, a local web app on viser.

``tailorme view [SCAN] [--sex S] [--port P] [--host H]`` loads the model, fits SCAN (any
file ``tailorme fit`` accepts) or draws a person from the model, and serves the editor at
``http://127.0.0.1:8080/`` until Ctrl-C: skin, skeleton wrap and bones with toggles, before /
after / side by side, the displacement as a colour map, front and side cameras; sliders for
the seven measurements (absolute targets in cm) and for the skeleton and soft-tissue latents;
sex, load scan, sample a new person, undo / redo, export (:mod:`tailorme.app.view_gui` draws a
tab, :mod:`tailorme.app.view_body` holds its state). Every tab has its own body and history.

It binds the loopback address by default; ``--host`` binds another (with a warning: the
editor has no login). A port in use ends with one line and exit code 2 before any model is
loaded (viser itself would silently take the next free port).

viser is an optional dependency (``pip install 'tailorme[view]'``); heavy imports stay inside
the functions so that ``tailorme --help`` stays fast.
"""

from __future__ import annotations

import contextlib
import io
import ipaddress
import math
import signal
import socket
import sys
import threading
import time
from pathlib import Path
from typing import Optional

import typer

from ..core.sex import Sex
from ..errors import TailorMeError

DEFAULT_PORT = 8080
INSTALL_HINT = "pip install 'tailorme[view]'"


def check_port(host: str, port: int) -> None:
    """Raise :class:`TailorMeError` (one line) unless ``host:port`` can be bound now."""
    if not 1 <= port <= 65535:
        raise TailorMeError(f"--port {port} is not a TCP port (1..65535)")
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except socket.gaierror as exc:
        raise TailorMeError(f"--host {host!r}: cannot resolve it ({exc.strerror})") from None
    family, _, _, _, addr = infos[0]
    with socket.socket(family, socket.SOCK_STREAM) as s:
        # as the web server binds (TIME_WAIT sockets of a stopped editor do not block it)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(addr)
        except OSError as exc:
            why = ("is in use (another tailorme view? pass --port)"
                   if exc.errno == 98 else f"cannot be bound ({exc.strerror})")
            raise TailorMeError(f"port {port} on {host} {why}") from None


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


class ViewServer:
    """The viser server with one :class:`~tailorme.app.view_gui.ClientView` per tab; every
    tab starts from the same first body (fitted or sampled once, before the URL is shown)."""

    def __init__(self, models, host: str = "127.0.0.1", port: int = DEFAULT_PORT,
                 sex: str = "female", scan: Path | None = None, seed: int = 0):
        import viser

        from .view_body import Session
        from .view_gui import CAMERAS, FOV_DEG

        self.models, self.sex, self.seed = models, sex, seed
        first = Session(models)
        self.first = (first.load(scan, sex) if scan is not None
                      else first.sample(sex, seed)).origin
        self.views: dict[int, object] = {}
        self._lock = threading.Lock()
        with contextlib.redirect_stdout(io.StringIO()):  # viser prints its own banner
            self.server = viser.ViserServer(host=host, port=port, label="tailorme view",
                                            verbose=False)
        if self.server.get_port() != port:  # lost a race for the port after check_port
            self.server.stop()
            raise TailorMeError(f"port {port} on {host} is in use (pass --port)")
        # no share button: it would open a tunnel through viser's public relay
        self.server.gui.configure_theme(show_share_button=False, show_logo=False)
        self.server.scene.set_up_direction("+y")
        cam = self.server.initial_camera
        cam.position, cam.look_at = CAMERAS["front"]
        cam.up = (0.0, 1.0, 0.0)
        cam.fov = math.radians(FOV_DEG)
        self.host, self.port = host, port
        self.server.on_client_connect(self._connect)
        self.server.on_client_disconnect(self._disconnect)

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}/"

    def _connect(self, client) -> None:
        from .view_gui import ClientView

        view = ClientView(client, self.models, self.sex, self.first, self.seed)
        with self._lock:
            self.views[client.client_id] = view

    def _disconnect(self, client) -> None:
        with self._lock:
            view = self.views.pop(client.client_id, None)
        if view is not None:
            view.stop()

    def stop(self) -> None:
        with self._lock:
            views, self.views = list(self.views.values()), {}
        for v in views:
            v.stop()
        self.server.stop()


def serve(server: ViewServer, log=print) -> None:
    """Block until Ctrl-C (SIGINT) or SIGTERM, then stop the server. The handlers stay for
    the rest of the process: a second signal during the stop (the supervisor of
    :mod:`tailorme.app.runner` sends SIGTERM after the terminal's SIGINT) must not cut it."""
    stop = threading.Event()
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, lambda *_: stop.set())
    try:
        while not stop.wait(0.2):
            pass
    finally:
        with contextlib.redirect_stdout(io.StringIO()):
            server.stop()
        log("tailorme view: stopped")


def view_cmd(scan: Optional[Path] = typer.Argument(None, help="skin to edit (OBJ/PLY/OFF in "
                                                   "template topology); default: a sampled "
                                                   "person"),
             sex: str = typer.Option("female", "--sex", help="male or female"),
             port: int = typer.Option(DEFAULT_PORT, "--port", help="TCP port"),
             host: str = typer.Option("127.0.0.1", "--host",
                                      help="address to bind (default: this machine only)"),
             seed: int = typer.Option(0, "--seed", help="seed of the first sampled person"),
             threads: int = typer.Option(0, "--threads", help="torch threads (0: torch's "
                                         "default; 1 is steadier when the CPU is shared)")):
    """The interactive editor in the browser: sliders, skin / wrap / bones, export."""
    from ..core.template import load_template

    sex = Sex.parse(sex).value
    try:
        import viser  # noqa: F401
    except ImportError:
        raise TailorMeError(f"tailorme view needs viser: {INSTALL_HINT}") from None
    if threads < 0:
        raise TailorMeError(f"--threads {threads}: give 0 (default) or a positive count")
    check_port(host, port)
    if scan is not None:  # refuse a bad scan before the model loads
        from ..core.meshio import load_scan

        load_scan(scan, load_template())
    if not is_loopback(host):
        typer.echo(f"warning: --host {host} makes the editor reachable from other machines; "
                   "it has no login", err=True)
    from .view_body import Models

    if threads:
        import torch

        torch.set_num_threads(threads)
    typer.echo(f"loading the {sex} model ...", err=True)
    t0 = time.perf_counter()
    server = ViewServer(Models(), host, port, sex, scan, seed)
    typer.echo(f"tailorme view: open {server.url} (ready in {time.perf_counter() - t0:.0f} s; "
               "Ctrl-C stops)")
    sys.stdout.flush()
    serve(server, log=lambda m: typer.echo(m, err=True))
