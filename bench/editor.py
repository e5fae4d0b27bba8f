"""Update latency of the browser editor ``tailorme view`` (issue 15), while a slider is dragged
and after it is released, for a girth (waist), a length (leg length) and a latent slider.

Two ways, both with the project's own code:

* **session** (in process): :class:`tailorme.app.view_body.Session` as a tab's worker thread
  calls it (:mod:`tailorme.app.view_gui`). A drag is ``--n`` successive
  :meth:`Session.preview` calls, each with the slider one step further (waist and leg length
  over 1.5 population SD, the latent over 1.5 SD of its Gaussian), timed with the float32
  copies the tab sends; per update the wall time and the process CPU time (on a shared
  machine the CPU time is what an idle core would take, for one torch thread). A release is
  :meth:`Session.commit` of the accumulated request (edit solve + intersection-free
  post-processing), ``--releases`` times at different targets, each after three previews as
  in the tab. The tab starts it :data:`~tailorme.app.view_gui.RELEASE_S` after the last
  slider event (viser sends no release event), so what the user waits is that plus the
  commit: ``perceived``.
* **browser** (``--browser``): the real command ``tailorme view --threads T`` and headless
  Chromium driven by Playwright (needs the Debian package ``chromium`` and the dev extra).
  The page records, with its own clock, each pointer event and the arrival of each mesh
  update from viser's websocket worker (a batch that sets ``/after/skin``'s vertices), and
  the next animation frame after it (the new mesh drawn). The drag moves the slider thumb by
  1 px at a time and waits for the mesh of each move before the next (one update in flight);
  latency = input event -> mesh received / drawn. Release: mouse up (and the last move) ->
  the status line of the committed body drawn. Chromium renders in software (SwiftShader) on
  the same cores, so these figures include its drawing. The protocol holds only while a round
  trip stays under RELEASE_S: longer, and the tab commits between two moves (such moves are
  counted in ``drag_disturbed`` and left out, but a commit's mesh can still be taken for the
  next move's: a negative minimum shows it).

The machine is shared: the JSON records the 1-minute load average and the cores other
processes kept busy (``foreign_cores``) beside each figure.

Run:  .venv/bin/python bench/editor.py --threads 1 --json bench/results/editor.json
      [--sex female,male] [--n 50] [--releases 5] [--browser] [--browser-only]
      [--sliders waist,leg_length,z0]
"""

from __future__ import annotations

import argparse
import json
import os
import re
import socket
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from transfer import cpu_snapshot, foreign_cores  # noqa: E402  (one implementation)

warnings.filterwarnings("ignore", message=".*[Ss]parse.*")

#: Offsets of the release targets from the start, in SD (population SD, or the latent's).
RELEASE_SD = (-1.0, 0.6, -0.5, 1.0, 0.3, -0.8, 0.8, -0.3)
#: Span of the drag, in SD.
DRAG_SD = 1.5


def stats(v, digits: int = 1) -> dict:
    v = np.asarray(v, dtype=float)
    return {"n": int(v.size), "median": round(float(np.median(v)), digits),
            "p95": round(float(np.percentile(v, 95)), digits),
            "min": round(float(v.min()), digits), "max": round(float(v.max()), digits)}


def slider_spec(model, name: str):
    """(kind, key, sd) of a slider: a measurement (m) or a latent ``z<i>`` (code units)."""
    if name in model.measurements:
        return "targets", name, model.measurement_std(name)
    m = re.fullmatch(r"z(\d+)", name)
    if not m or int(m.group(1)) >= len(model.card.code_sd):
        raise SystemExit(f"editor.py: error: unknown slider {name!r} (a measurement or z<i>)")
    i = int(m.group(1))
    return "latents", i, float(model.card.code_sd[i])


# ------------------------------------------------------------------------------------------
# in process: the session as the tab's worker calls it


def session_bench(sex: str, sliders, n: int, releases: int, seed: int, threads: int
                  ) -> list[dict]:
    from tailorme.app.view_body import Models, Session
    from tailorme.app.view_gui import RELEASE_S

    t0 = time.perf_counter()
    s = Session(Models())
    origin = s.sample(sex, seed=seed).origin
    model = s.pipeline().model
    load_s = time.perf_counter() - t0
    s.preview()                                   # the first decode warms the network
    out = []
    for name in sliders:
        kind, key, sd = slider_spec(model, name)
        s.begin(origin)
        start = (origin.measured[key] if kind == "targets" else float(origin.code[key]))
        snap = cpu_snapshot()

        def update(value):
            w, c = time.perf_counter(), time.process_time()
            p = s.preview(**{kind: {key: float(value)}})
            p.skin.astype(np.float32), p.wrap.astype(np.float32)  # what the tab sends
            return 1000 * (time.perf_counter() - w), 1000 * (time.process_time() - c), p

        wall, cpu = [], []
        for v in start - np.linspace(0.0, DRAG_SD * sd, n + 1)[1:]:
            w, c, p = update(v)
            wall.append(w)
            cpu.append(c)
        drag_fc = foreign_cores(snap, cpu_snapshot())
        rel, rel_cpu, post_s, errs, inter = [], [], [], [], []
        snap = cpu_snapshot()
        for off in RELEASE_SD[:releases]:
            target = start + off * sd
            cur = (s.current.measured[key] if kind == "targets" else float(s.current.code[key]))
            for v in np.linspace(cur, target, 4)[1:]:
                update(v)
            w, c = time.perf_counter(), time.process_time()
            body = s.commit(s.request_with(**{kind: {key: float(target)}}))
            rel.append(time.perf_counter() - w)
            rel_cpu.append(time.process_time() - c)
            post_s.append(float(sum(body.post.seconds.values())))
            inter.append(int(body.post.intersections))
            if kind == "targets":
                errs.append(1000 * abs(body.measured[key] - target))
        rel_fc = foreign_cores(snap, cpu_snapshot())
        r = {"mode": "session", "sex": sex, "slider": name, "threads": threads,
             "model_load_s": round(load_s, 1),
             "drag_span": f"{DRAG_SD:g} SD ({1000 * DRAG_SD * sd:.0f} mm)" if kind == "targets"
             else f"{DRAG_SD:g} SD ({DRAG_SD * sd:.2f})",
             "drag_wall_ms": stats(wall), "drag_cpu_ms": stats(cpu),
             "drag_foreign_cores": round(drag_fc, 2),
             "release_commit_s": stats(rel, 2),
             "release_cpu_s": round(float(np.median(rel_cpu)), 2),
             "release_perceived_median_s": round(RELEASE_S + float(np.median(rel)), 2),
             "release_after_s": RELEASE_S,
             "release_post_s_median": round(float(np.median(post_s)), 2),
             "release_intersections": inter,
             "release_foreign_cores": round(rel_fc, 2),
             "loadavg_1min": round(os.getloadavg()[0], 2),
             "utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
        if errs:
            r["release_error_mm_max"] = round(max(errs), 2)
        out.append(r)
        print_row(r)
    return out


# ------------------------------------------------------------------------------------------
# end to end: the real command and headless Chromium

#: Recorded in the page (performance.now(), ms): pointer events of a drag, mouse up, and
#: each batch from viser's websocket worker that sets a skin's vertices, with the time of the
#: next animation frame after it.
PAGE_JS = """
(() => {
  const rec = window.__tm = {move: [], up: [], skin: [], status: [], last: ''};
  // the status line of a committed body ("... · step k/N"): the release is done
  const seen = node => {
    const s = node && node.textContent;
    if (s && s.length < 600 && s.includes('\u00b7 step ') && s !== rec.last) {
      rec.last = s;
      const t = performance.now();
      requestAnimationFrame(() => rec.status.push([t, performance.now()]));
    }
  };
  new MutationObserver(ms => {
    for (const m of ms) {
      if (m.type === 'characterData') seen(m.target.parentNode);
      else m.addedNodes.forEach(seen);
    }
  }).observe(document, {subtree: true, childList: true, characterData: true});
  addEventListener('pointermove', e => { if (e.buttons) rec.move.push(performance.now()); },
                   true);
  addEventListener('pointerup', () => rec.up.push(performance.now()), true);
  const W = window.Worker;
  function Hooked(...args) {
    const w = new W(...args);
    w.addEventListener('message', ev => {
      const d = ev.data;
      if (!d || d.type !== 'message_batch') return;
      const t = performance.now();
      const skin = d.messages.some(m => m && m.name === '/after/skin' && m.updates
                                           && m.updates.vertices !== undefined);
      if (skin) requestAnimationFrame(() => rec.skin.push([t, performance.now()]));
    });
    return w;
  }
  Hooked.prototype = W.prototype;
  window.Worker = Hooked;
})();
"""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_server(sex: str, threads: int, timeout: float = 600.0):
    port = free_port()
    cmd = [sys.executable, "-m", "tailorme.app.cli", "view", "--port", str(port), "--sex", sex,
           "--threads", str(threads)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    end, line = time.monotonic() + timeout, ""
    while time.monotonic() < end and "open http" not in line:
        line = proc.stdout.readline()
        if not line and proc.poll() is not None:
            raise SystemExit(f"editor.py: error: tailorme view exited: {proc.stderr.read()}")
    if "open http" not in line:
        proc.kill()
        raise SystemExit("editor.py: error: tailorme view did not start in time")
    return proc, re.search(r"http://\S+/", line).group(0)


def _slider(page, label: str):
    uid = page.locator("label", has_text=re.compile(f"^{label}$")).get_attribute("for")
    return page.locator(f'[id="{uid}"] [role=slider]')


def _count(page, key: str) -> int:
    return page.evaluate(f"window.__tm.{key}.length")


def _drag(page, label: str, moves: int, timeout_ms: int = 20_000) -> dict:
    """Drag the slider ``label`` by ``moves`` 1-px steps (left, then back right), one mesh
    update in flight, and release. Returns the per-move latencies (ms: received, drawn; the
    first move dropped: the mouse down itself may send a value; a move during which a body
    was committed dropped too: a pause over RELEASE_S counts as a release), the release
    latency (ms to the committed body's status drawn: from mouse up, from the last move)."""
    thumb = _slider(page, label)
    thumb.evaluate("e => e.scrollIntoView({block: 'center'})")
    time.sleep(0.3)
    box = thumb.bounding_box()
    x, y = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
    page.mouse.move(x, y)
    page.mouse.down()
    time.sleep(0.15)
    lat, missed, disturbed, t_in = [], 0, 0, None
    for i in range(moves + 1):
        k, m, st = _count(page, "skin"), _count(page, "move"), _count(page, "status")
        x += -1 if i < (moves + 1) // 2 else 1
        page.mouse.move(x, y)
        try:
            page.wait_for_function("k => window.__tm.skin.length > k", arg=k,
                                   timeout=timeout_ms, polling=10)
        except Exception:                         # the value did not change: no update
            missed += 1
            continue
        t_in = page.evaluate(f"window.__tm.move[{m}]")
        got, drawn = page.evaluate(f"window.__tm.skin[{k}]")
        if _count(page, "status") != st:
            disturbed += 1
        elif i > 0:
            lat.append((got - t_in, drawn - t_in))
    page.mouse.up()
    page.wait_for_function("t => window.__tm.status.some(s => s[0] > t)", arg=t_in,
                           timeout=300_000, polling=50)
    t_up = page.evaluate("window.__tm.up[window.__tm.up.length - 1]")
    done = page.evaluate(f"window.__tm.status.find(s => s[0] > {t_in})")[1]
    return {"lat": lat, "missed": missed, "disturbed": disturbed,
            "release_from_up": done - t_up, "release_from_last_move": done - t_in}


def browser_bench(sex: str, sliders, n: int, releases: int, threads: int) -> list[dict]:
    import shutil

    from playwright.sync_api import TimeoutError as PlaywrightTimeout
    from playwright.sync_api import sync_playwright

    exe = shutil.which("chromium") or shutil.which("chromium-browser")
    if exe is None:
        raise SystemExit("editor.py: error: --browser needs Chromium (apt-get install chromium)")
    proc, url = start_server(sex, threads)
    out = []
    try:
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=exe, headless=True, args=[
                "--use-gl=angle", "--use-angle=swiftshader", "--enable-unsafe-swiftshader"])
            page = browser.new_page(viewport={"width": 1280, "height": 760})
            page.add_init_script(PAGE_JS)
            page.goto(url)
            page.get_by_text(f"sampled {sex}, seed 0").wait_for(timeout=180_000)
            try:
                page.get_by_text("Software WebGL").wait_for(timeout=5_000)
                page.locator(".mantine-Notification-closeButton").first.click(force=True)
            except PlaywrightTimeout:
                pass
            for name in sliders:
                label = name.replace("_", " ")
                if re.fullmatch(r"z\d+", name):
                    i = int(name[1:])
                    page.get_by_text("Skeleton latents" if i < 48 else "Soft-tissue latents",
                                     exact=True).click()
                    time.sleep(0.5)
                snap = cpu_snapshot()
                first = _drag(page, label, n)
                drag_fc = foreign_cores(snap, cpu_snapshot())
                rels = [first] + [_drag(page, label, 4) for _ in range(releases - 1)]
                lat = first["lat"] or [(float("nan"), float("nan"))]
                r = {"mode": "browser", "sex": sex, "slider": name, "threads": threads,
                     "drag_received_ms": stats([a for a, _ in lat]),
                     "drag_drawn_ms": stats([b for _, b in lat]),
                     "drag_missed": first["missed"], "drag_disturbed": first["disturbed"],
                     "drag_foreign_cores": round(drag_fc, 2),
                     "release_from_up_s": stats([d["release_from_up"] / 1000 for d in rels], 2),
                     "release_from_last_move_s": stats([d["release_from_last_move"] / 1000
                                                        for d in rels], 2),
                     "loadavg_1min": round(os.getloadavg()[0], 2),
                     "utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
                out.append(r)
                print_row(r)
            browser.close()
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, 9)
            proc.wait(timeout=10)
    return out


# ------------------------------------------------------------------------------------------


def print_row(r: dict) -> None:
    if r["mode"] == "session":
        d, c, rel = r["drag_wall_ms"], r["drag_cpu_ms"], r["release_commit_s"]
        print(f"{r['mode']:8s} {r['sex']:6s} {r['slider']:11s} {r['threads']:>3} "
              f"{d['median']:7.0f} {d['p95']:7.0f} {c['median']:7.0f} {d['n']:4d}   "
              f"{rel['median']:6.1f} {rel['p95']:6.1f} {rel['n']:3d} "
              f"{r['release_perceived_median_s']:6.1f}  {r['loadavg_1min']:5.1f}", flush=True)
    else:
        d, g, rel = r["drag_received_ms"], r["drag_drawn_ms"], r["release_from_up_s"]
        print(f"{r['mode']:8s} {r['sex']:6s} {r['slider']:11s} {r['threads']:>3} "
              f"{d['median']:7.0f} {d['p95']:7.0f} {g['median']:7.0f} {d['n']:4d}   "
              f"{rel['median']:6.1f} {rel['p95']:6.1f} {rel['n']:3d} {'':6s}  "
              f"{r['loadavg_1min']:5.1f}", flush=True)


HEADER = ("mode     sex    slider      thr  drag ms: median  p95  cpu|drawn   n   "
          "release s: median p95 n  +0.5 s  load1")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sex", default="female", help="female, male or female,male")
    ap.add_argument("--sliders", default="waist,leg_length,z0",
                    help="measurements and latents z<i> (default waist,leg_length,z0)")
    ap.add_argument("--n", type=int, default=50, help="updates per drag (default 50)")
    ap.add_argument("--releases", type=int, default=5, help="releases per slider (default 5)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--browser", action="store_true", help="also end to end in Chromium")
    ap.add_argument("--browser-only", action="store_true")
    ap.add_argument("--json", type=Path, help="write the results to this JSON file")
    ap.add_argument("--append", action="store_true",
                    help="keep the runs already in --json (another setting, another time)")
    a = ap.parse_args(argv)
    if not (1 <= a.n <= 1000 and 1 <= a.releases <= len(RELEASE_SD) and a.threads >= 1):
        ap.error(f"--n 1..1000, --releases 1..{len(RELEASE_SD)}, --threads >= 1")
    import torch

    torch.set_num_threads(a.threads)
    sexes = [s.strip() for s in a.sex.split(",") if s.strip()]
    sliders = [s.strip() for s in a.sliders.split(",") if s.strip()]
    res = {"nproc": os.cpu_count(),
           "loadavg_start": [round(v, 2) for v in os.getloadavg()], "runs": []}
    if a.append and a.json and a.json.exists():
        res["runs"] = json.loads(a.json.read_text())["runs"]
    print(HEADER)
    for sex in sexes:
        if not a.browser_only:
            res["runs"].extend(session_bench(sex, sliders, a.n, a.releases, a.seed,
                                             a.threads))
        if a.browser or a.browser_only:
            res["runs"].extend(browser_bench(sex, sliders, a.n, a.releases, a.threads))
        if a.json:
            from tailorme.core.io import write_text_atomic

            write_text_atomic(a.json, json.dumps(res, indent=1) + "\n")
    res["loadavg_end"] = [round(v, 2) for v in os.getloadavg()]
    if a.json:
        from tailorme.core.io import write_text_atomic

        write_text_atomic(a.json, json.dumps(res, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
