"""``tailorme view``: the session state (in process), the server as a user starts it (the real
command), and the editor in a real headless Chromium driven by Playwright.

The browser test needs the Debian package ``chromium`` (``.ci/run`` installs it) and the
``playwright`` package (dev extra); without them it is skipped with the reason. Run it alone:
``.venv/bin/python -m pytest -q tests/test_view.py -k browser``; with
``TAILORME_ARTEFACTS=DIR`` its screenshot is written to ``DIR/editor.png`` (the README's
``docs/editor.png`` is made so), else under pytest's temporary folder.
"""

from __future__ import annotations

import io
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.request
import zipfile
from pathlib import Path

import numpy as np
import pytest

from cli_run import CLI, one_line_error  # noqa: E402
from cli_run import run as run_cli  # noqa: E402
pytest.importorskip("viser", reason="tailorme view needs viser (pip install 'tailorme[view]')")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run(*args, timeout=120):
    return run_cli(*args, timeout=timeout)


# --------------------------------------------------------------------------------------------
# arguments: one line, exit 2, before any model loads


def test_port_in_use_is_one_line_and_exit_2():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen(1)
        port = s.getsockname()[1]
        t0 = time.perf_counter()
        res = run("view", "--port", port)
        one_line_error(res, f"port {port}", "in use")
        assert time.perf_counter() - t0 < 20  # refused before the model loads


def test_bad_arguments_are_one_line(tmp_path):
    one_line_error(run("view", "--sex", "robot", "--port", free_port()), "robot")
    one_line_error(run("view", "--port", "70000"), "70000")
    one_line_error(run("view", "--host", "no-such-host.invalid", "--port", free_port()),
                   "no-such-host.invalid")
    bad = tmp_path / "bad.obj"
    bad.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    one_line_error(run("view", bad, "--port", free_port()), "bad.obj")


def test_without_viser_says_how_to_install():
    code = ("import sys; sys.modules['viser'] = None; from tailorme.app.cli import main; "
            "sys.exit(main(['view']))")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60)
    one_line_error(res, "pip install 'tailorme[view]'")


# --------------------------------------------------------------------------------------------
# the session (what one tab holds), in process


@pytest.fixture(scope="module")
def models(template):
    from tailorme.app.view_body import Models

    m = Models(template)
    m.pipeline("female")
    return m


def test_session_preview_commit_undo_export(models, template, tmp_path):
    from tailorme.app.view_body import Session
    from tailorme.core.io import read_mesh
    from tailorme.core.layers import Layers
    from tailorme.core.measure import measure

    s = Session(models)
    first = s.sample("female", seed=0)
    waist = first.measured["waist"]
    target = waist - 0.04
    p = s.preview({"waist": target})
    assert p.skin.shape == (23752, 3) and p.wrap.shape == (23752, 3)
    moved = np.linalg.norm(p.skin - first.raw.skin, axis=1)
    assert moved.max() > 0.005                                # the preview changed the body
    assert p.measured["waist"] < waist - 0.025                # most of the way to the target
    assert abs(p.measured["leg_length"] - first.measured["leg_length"]) < 0.003  # local
    body = s.commit(s.request_with({"waist": target}))
    assert abs(body.measured["waist"] - target) < 0.003       # post-processed, measured
    assert body.post.intersections == 0 and body.post.wrap_outside == 0
    assert abs(body.measured["arm_length"] - first.measured["arm_length"]) < 0.002  # held
    # a second slider keeps the first target: the request accumulates, solved from the origin
    assert s.request_with({"hip": 1.0}).targets == {"waist": target, "hip": 1.0}
    assert s.undo() is first and s.undo() is None
    assert s.redo() is body and s.redo() is None and s.index == 1
    data = s.export("obj")
    with zipfile.ZipFile(io.BytesIO(data)) as z:
        assert sorted(z.namelist()) == ["tailorme.json", "tailorme_bones.obj",
                                        "tailorme_skin.obj", "tailorme_wrap.obj"]
        d = Path(z.extract("tailorme_skin.obj", tmp_path))
        summary = json.loads(z.read("tailorme.json"))
    skin = read_mesh(d).vertices
    assert skin.shape == (23752, 3)
    assert np.abs(skin - body.post.layers.skin).max() < 1e-5
    again = measure(Layers(body.post.layers.wrap, skin), template)["waist"]
    assert abs(summary["measurements"]["waist"] - again) < 1e-4
    assert summary["request"]["targets"] == {"waist": pytest.approx(target)}


def test_loaded_scans_and_independent_sessions(models, template, mean, tmp_path):
    """A scan loaded in one session (fitted; previews are delta manipulations of it, the
    legs untouched by a waist move) leaves another session as it was; a bad file is one
    line naming it and changes nothing."""
    from tailorme.app.view_body import Session
    from tailorme.core.io import write_mesh
    from tailorme.errors import TailorMeError
    from tailorme.shape.edit import leg_skin_vertices

    a, b = Session(models), Session(models)
    b.begin(a.sample("female", seed=0).origin)   # tabs share the (immutable) first body
    scan = tmp_path / "mean.obj"
    write_mesh(scan, mean.skin, template.skin_faces)
    body = a.load(scan)
    assert body.origin.scan is not None and body.origin.fit_mm < 10.0
    assert body.post.intersections == 0
    p = a.preview({"waist": body.measured["waist"] - 0.03})
    legs, x = leg_skin_vertices(template, fraction=0.3), body.origin.scan  # knees and below
    assert np.abs(p.skin[legs] - x[legs]).max() < 1e-3
    assert np.abs(p.skin - x).max() > 0.004
    assert len(b.history) == 1 and b.current.origin.scan is None
    assert np.array_equal(b.current.post.layers.skin, a.history[0].post.layers.skin)
    bad = tmp_path / "scan.ply"
    bad.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 1\n")
    before = (a.index, len(a.history))
    with pytest.raises(TailorMeError) as err:
        a.load(bad)
    assert "scan.ply" in str(err.value) and "\n" not in str(err.value)
    assert (a.index, len(a.history)) == before


@pytest.mark.slow
def test_latent_edit_reset_and_the_other_sex(models, tmp_path):
    from tailorme.app.view_body import Session

    s = Session(models)
    first = s.sample("female", seed=1)
    i = int(s.pipeline().model.layout.slices["z_soft"].start)
    body = s.commit(s.request_with(latents={i: float(first.code[i]) + 2.0}))
    assert body.post.intersections == 0
    assert np.abs(body.post.layers.skin - first.post.layers.skin).max() > 0.003
    back = s.commit(s.request_with(drop_latents=[i]))
    assert back.request.latents == {} and back.origin is first.origin
    male = s.switch_sex("male", seed=1)
    assert male.sex == "male" and male.post.intersections == 0
    assert s.undo() is back


# --------------------------------------------------------------------------------------------
# the server, as a user starts it


class Server:
    """``tailorme view --port P`` in its own process group (Ctrl-C reaches the group)."""

    def __init__(self, *args, timeout=240):
        self.port = free_port()
        self.proc = subprocess.Popen([*CLI, "view", "--port", str(self.port), *map(str, args)],
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                     start_new_session=True)
        end = time.monotonic() + timeout
        self.line = ""
        while time.monotonic() < end and "open http" not in self.line:
            self.line = self.proc.stdout.readline()
            if not self.line and self.proc.poll() is not None:
                raise AssertionError(f"view exited: {self.proc.stderr.read()}")
        assert "open http" in self.line, self.line
        self.url = re.search(r"http://\S+/", self.line).group(0)

    def alive(self) -> bool:
        if self.proc.poll() is not None:
            return False
        with urllib.request.urlopen(self.url, timeout=10) as r:
            return r.status == 200

    def interrupt(self) -> tuple[int, float, str]:
        """Ctrl-C (SIGINT to the process group): exit code, seconds to exit, stderr."""
        t0 = time.perf_counter()
        os.killpg(self.proc.pid, signal.SIGINT)
        rc = self.proc.wait(timeout=10)
        return rc, time.perf_counter() - t0, self.proc.stderr.read()

    def kill(self):
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait(timeout=10)


@pytest.fixture(scope="module")
def server():
    s = Server()
    yield s
    s.kill()


@pytest.fixture(scope="module")
def chromium() -> str:
    """The system's Chromium (Playwright cannot fetch its own browser here); checked before
    the server starts, so a machine without it skips at once."""
    path = shutil.which("chromium") or shutil.which("chromium-browser")
    if path is None:
        pytest.skip("headless Chromium not installed (apt-get install chromium; .ci/run does "
                    "it); run: .venv/bin/python -m pytest -q tests/test_view.py -k browser")
    pytest.importorskip("playwright", reason="playwright not installed (dev extra)")
    return path


def _slider(page, label: str):
    uid = page.locator("label", has_text=re.compile(f"^{label}$")).get_attribute("for")
    return page.locator(f'[id="{uid}"] [role=slider]')


def _readout(page, label: str) -> float:
    row = page.locator("tr", has_text=re.compile(f"^{label}")).first
    return float(row.locator("strong").inner_text())


def _close_notifications(page):
    """Close viser's "Software WebGL rendering detected" note (headless Chromium has no GPU)."""
    from playwright.sync_api import TimeoutError as PlaywrightTimeout

    try:
        page.get_by_text("Software WebGL").wait_for(timeout=5_000)
    except PlaywrightTimeout:
        return
    page.locator(".mantine-Notification-closeButton").first.click(force=True)


def _changed_pixels(a: bytes, b: bytes) -> int:
    from PIL import Image

    x = np.asarray(Image.open(io.BytesIO(a)).convert("RGB"), dtype=int)
    y = np.asarray(Image.open(io.BytesIO(b)).convert("RGB"), dtype=int)
    return int((np.abs(x - y).max(axis=2) > 40).sum())


def _picture(page, settle: float):
    """The screenshot's layout: before (left) and after side by side, the status line, the
    display toggles and the measurements down to the waist slider in view (Body folded);
    ``settle`` seconds for the re-aimed camera to be drawn."""
    uid = page.locator("label", has_text=re.compile("^view$")).get_attribute("for")
    page.locator(f'[id="{uid}"]').click()
    page.get_by_role("option", name="side by side").click()
    page.get_by_text("Body", exact=True).click()
    page.get_by_text("sample a new person").wait_for(state="hidden")  # folded, not folding
    page.get_by_text("edit a body, its skeleton wrap").evaluate(
        "e => e.scrollIntoView({block: 'start'})")
    page.mouse.move(300, 300)
    time.sleep(settle)                         # the camera re-aimed, drawn in software


def test_browser_slider_mesh_label_export_tabs_upload(chromium, server, tmp_path):
    """Open the page, drag the waist slider, see the body and the label change, export and
    check the files, a second tab keeps its own body, a bad upload is one line."""
    from playwright.sync_api import sync_playwright

    from tailorme.core.io import read_mesh

    exe = chromium
    # TAILORME_ARTEFACTS=docs makes docs/editor.png at full size; otherwise a smaller window,
    # which software rendering draws in a third of the time
    artefacts = os.environ.get("TAILORME_ARTEFACTS")
    out = Path(artefacts or tmp_path)
    out.mkdir(parents=True, exist_ok=True)
    size = {"width": 1280, "height": 960} if artefacts else {"width": 800, "height": 600}
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=exe, headless=True, args=[
            "--use-gl=angle", "--use-angle=swiftshader", "--enable-unsafe-swiftshader"])
        try:
            ctx = browser.new_context(viewport=size, accept_downloads=True)
            # a shared 2-core machine drawing in software can take seconds per frame, and a
            # page screenshot waits for one
            ctx.set_default_timeout(180_000)
            page = ctx.new_page()
            page.goto(server.url)
            page.get_by_text("sampled female, seed 0").wait_for()
            _close_notifications(page)
            # the canvas's box, shot by the page: an element's own screenshot waits for two
            # equal animation frames, which a loaded machine drawing in software may not give
            clip = page.locator("canvas").first.bounding_box()
            time.sleep(1.0)
            before_png, waist0 = page.screenshot(clip=clip), _readout(page, "waist")

            thumb = _slider(page, "waist")
            # scrolled by the page itself: Playwright's own scroll waits for the software-
            # rendered page to be still, which can take many seconds on a loaded machine
            thumb.evaluate("e => e.scrollIntoView({block: 'center'})")
            time.sleep(0.3)
            box = thumb.bounding_box()
            x, y = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
            page.mouse.move(x, y)
            page.mouse.down()
            for i in range(1, 8):                   # a drag: 14 px to the left
                page.mouse.move(x - 2 * i, y)
            page.mouse.up()
            target = float(thumb.get_attribute("aria-valuenow"))
            assert target < waist0 - 2.0
            end = time.monotonic() + 300           # released: full edit + post-processing
            while time.monotonic() < end:
                status = page.locator("p", has_text="edited value").count()
                if (status and page.get_by_text("preview: release").count() == 0
                        and abs(_readout(page, "waist") - target) < 0.35):
                    break
                time.sleep(0.25)
            else:
                raise AssertionError(f"no finished body for waist {target} cm")
            assert page.get_by_text("0 intersections").count() == 1
            page.mouse.move(300, 300)              # no slider hint in the picture
            time.sleep(1.0)
            after_png = page.screenshot(clip=clip)
            changed = _changed_pixels(before_png, after_png)
            assert changed > 300   # the body on screen changed
            _picture(page, settle=3.0 if artefacts else 0.0)
            if artefacts:
                page.screenshot(path=str(out / "editor.png"))
                print(f"screenshot: {out / 'editor.png'}")

            with page.expect_download() as dl:
                page.get_by_text("export skin, wrap, bones + JSON").click()
            with zipfile.ZipFile(dl.value.path()) as z:
                names = sorted(z.namelist())
                summary = json.loads(z.read("tailorme.json"))
                z.extract("tailorme_skin.obj", tmp_path)
            assert names == ["tailorme.json", "tailorme_bones.obj", "tailorme_skin.obj",
                             "tailorme_wrap.obj"]
            assert abs(100 * summary["measurements"]["waist"] - target) < 0.35
            assert summary["intersections"] == 0
            assert read_mesh(tmp_path / "tailorme_skin.obj").vertices.shape == (23752, 3)

            tab2 = ctx.new_page()                   # a second tab: its own body
            tab2.goto(server.url)
            tab2.get_by_text("step 1/1").wait_for()
            assert abs(_readout(tab2, "waist") - waist0) < 0.05
            tab2.locator("input[type=file]").set_input_files(files=[{
                "name": "broken.obj", "mimeType": "text/plain",
                "buffer": b"v 0 0 0\nv 1 0 0\nf 1 2 3\n"}])
            tab2.get_by_text(re.compile(r"tailorme: error: .*broken\.obj")).first.wait_for()
            assert abs(_readout(page, "waist") - target) < 0.35   # tab 1 untouched
            assert server.alive()
        finally:
            browser.close()


def test_second_instance_on_the_same_port_is_refused(server):
    res = run("view", "--port", server.port)
    one_line_error(res, f"port {server.port}", "in use")
    assert server.alive()


def test_ctrl_c_stops_within_a_second(server):
    rc, seconds, err = server.interrupt()
    assert rc in (0, 130), err
    assert seconds < 2.0, seconds
    # the worker's own "stopped" line, or the supervisor's after it killed a worker whose web
    # server took longer than the grace period to close (CI under load); never a traceback
    last = err.strip().splitlines()[-1]
    assert last in ("tailorme view: stopped", "tailorme: interrupted"), err
    assert "Traceback" not in err and "error" not in err, err


@pytest.mark.slow
def test_two_instances_on_two_ports():
    a, b = Server(), Server()
    try:
        assert a.port != b.port and a.alive() and b.alive()
    finally:
        a.kill()
        b.kill()
