"""Fuzz: corrupted files through the mesh readers and the scan loader (in-process), and through
the real CLI (subprocesses) with random argument combinations.

Every case must end in a result or in one ``TailorMeError`` line (the CLI: one
``tailorme: error:`` line, exit 2); the suite counts cases, tracebacks, hangs (a per-case time
limit) and partial outputs (anything left where a refused command was told to write) and
fails unless the last three are 0. The short version runs by default (seeded, well under a
minute on 2 cores); ``pytest -m slow tests/test_fuzz.py -s`` runs the long one. Each test
prints its counts (``-s`` shows them).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import signal
import subprocess
import sys
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
import trimesh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tailorme.core.io import Mesh, read_mesh, write_mesh
from tailorme.core.meshio import load_scan, load_skin
from tailorme.errors import TailorMeError

SUFFIXES = (".obj", ".off", ".ply", ".stl", ".xyz")
TOKENS = ("0", "-1", "3", "1e308", "-1e309", "nan", "inf", "1" * 40, "abc", "ü☃", "", "//",
          "0x1F", "1/2/3", "-0", "\t", "element", "vertex", "face", "end_header", "OFF", "v",
          "f", "\x00", "4294967295", "2147483648")
PER_CASE_S = 5.0  # in-process: a case slower than this counts as a hang


class Hang(BaseException):
    """Raised by the alarm; a BaseException so that no ``except Exception`` swallows it."""


@contextlib.contextmanager
def time_limit(seconds: float):
    def alarm(*_):
        raise Hang

    old = signal.signal(signal.SIGALRM, alarm)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


@dataclass
class Tally:
    """Outcome counts of one fuzz run; ``problems`` holds one line per failed case."""

    name: str
    cases: int = 0
    accepted: int = 0
    refused: int = 0
    tracebacks: int = 0
    hangs: int = 0
    partial_outputs: int = 0
    bad_messages: int = 0
    problems: list[str] = field(default_factory=list)

    def problem(self, kind: str, what: str) -> None:
        setattr(self, kind, getattr(self, kind) + 1)
        if len(self.problems) < 20:
            self.problems.append(f"{kind}: {what}")

    def report(self) -> str:
        line = (f"fuzz {self.name}: {self.cases} cases, {self.accepted} accepted, "
                f"{self.refused} refused, {self.tracebacks} tracebacks, {self.hangs} hangs, "
                f"{self.partial_outputs} partial outputs, {self.bad_messages} bad messages")
        print(line)
        out = os.environ.get("TAILORME_FUZZ_REPORT")
        if out:  # the counts, one JSON object per line, for the record
            with open(out, "a") as f:
                f.write(json.dumps({k: v for k, v in vars(self).items()
                                    if k != "problems"}) + "\n")
        return line

    def check(self) -> None:
        line = self.report()
        assert self.cases > 0
        assert not (self.tracebacks or self.hangs or self.partial_outputs or self.bad_messages), \
            line + "\n" + "\n".join(self.problems)


# --------------------------------------------------------------------------------------------
# corrupted files


def small_seeds(tmp: Path) -> dict[str, bytes]:
    """A tetrahedron in every readable format (plus ASCII PLY and a quad OBJ), as bytes."""
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=np.float64)
    f = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    out = {}
    for suf in (".obj", ".off", ".ply"):
        out[f"tet{suf}"] = write_mesh(tmp / f"tet{suf}", v, f).read_bytes()
    mesh = trimesh.Trimesh(v, f, process=False)
    out["tet_ascii.ply"] = trimesh.exchange.ply.export_ply(mesh, encoding="ascii")
    out["tet.stl"] = trimesh.exchange.stl.export_stl(mesh)
    out["tet_ascii.stl"] = trimesh.exchange.stl.export_stl_ascii(mesh).encode()
    out["tet.xyz"] = b"".join(b"%g %g %g\n" % tuple(p) for p in v)
    out["quad.obj"] = (b"# quad\nv 0 0 0 1 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvt 0 0\n"
                       b"o a\nf 1/1 2/1 3/1 4/1\ng b\nf -4 -3 -2\n")
    return out


def mutate(rng: np.random.Generator, data: bytes) -> bytes:
    """One to three random corruptions: truncation, byte flips, insertions, deletions, token
    swaps, header counts, line endings, duplicated or shuffled lines, garbage, NULs."""
    for _ in range(int(rng.integers(1, 4))):
        n = len(data)
        op = int(rng.integers(0, 11))
        if op == 0 and n:
            data = data[:int(rng.integers(0, n))]
        elif op == 1 and n:
            b = bytearray(data)
            for i in rng.integers(0, n, size=int(rng.integers(1, 9))):
                b[i] = int(rng.integers(0, 256))
            data = bytes(b)
        elif op == 2:
            i = int(rng.integers(0, n + 1))
            data = data[:i] + rng.bytes(int(rng.integers(1, 64))) + data[i:]
        elif op == 3 and n:
            i = int(rng.integers(0, n))
            data = data[:i] + data[i + int(rng.integers(1, 200)):]
        elif op in (4, 5):  # replace a token (op 5: a number, as in a header count)
            toks = data.split(b" ")
            i = int(rng.integers(0, len(toks)))
            new = (str(int(rng.integers(-5, 10 ** int(rng.integers(1, 12))))) if op == 5
                   else TOKENS[int(rng.integers(0, len(TOKENS)))])
            toks[i] = new.encode("utf-8")
            data = b" ".join(toks)
        elif op == 6:
            lines = data.split(b"\n")
            ends = (b"\n", b"\r\n", b"\r", b"\n\n", b"\t")
            data = b"".join(ln + ends[int(rng.integers(0, len(ends)))] for ln in lines)
        elif op == 7:
            lines = data.split(b"\n")
            i = int(rng.integers(0, len(lines)))
            lines[i:i] = [lines[i]] * int(rng.integers(1, 4))
            data = b"\n".join(lines)
        elif op == 8:
            lines = data.split(b"\n")
            k = int(rng.integers(0, len(lines)))
            idx = rng.permutation(len(lines))[:k]
            arr = np.array(lines, dtype=object)
            arr[np.sort(idx)] = arr[idx]
            data = b"\n".join(arr.tolist())
        elif op == 9:
            data = rng.bytes(int(rng.integers(0, 300))) if rng.random() < 0.5 else b""
        else:
            i = int(rng.integers(0, n + 1))
            data = data[:i] + b"\x00" * int(rng.integers(1, 16)) + data[i:]
    return data


def run_case(tally: Tally, call, path: Path, validate) -> None:
    """Run ``call(path)``; count its outcome (result, refusal, traceback or hang)."""
    tally.cases += 1
    try:
        with time_limit(PER_CASE_S):
            result = call(path)
    except Hang:
        tally.problem("hangs", f"{path.name} over {PER_CASE_S} s")
        return
    except TailorMeError as exc:
        msg = str(exc)
        tally.refused += 1
        if "\n" in msg or not msg.startswith(str(path)):
            tally.problem("bad_messages", f"{path.name}: {msg[:200]!r}")
        return
    except Exception:
        tally.problem("tracebacks", f"{path.name}: {traceback.format_exc(limit=3)[-400:]}")
        return
    tally.accepted += 1
    why = validate(result)
    if why:
        tally.problem("bad_messages", f"{path.name}: accepted but {why}")


def valid_mesh(m) -> str | None:
    if not isinstance(m, Mesh):
        return f"returned {type(m).__name__}"
    v, f = m.vertices, m.faces
    if v.dtype != np.float64 or v.ndim != 2 or v.shape[1] != 3 or not len(v):
        return f"vertices {v.dtype} {v.shape}"
    if f.dtype != np.int64 or f.ndim != 2 or f.shape[1] != 3:
        return f"faces {f.dtype} {f.shape}"
    if f.size and (f.min() < 0 or f.max() >= len(v)):
        return "face index out of range"
    return None


def valid_scan(scan) -> str | None:
    if scan.skin.shape != (23752, 3) or not np.isfinite(scan.skin).all():
        return f"skin {scan.skin.shape}, finite={np.isfinite(scan.skin).all()}"
    json.dumps(scan.report)
    return None


def fuzz_readers(tmp: Path, n: int, seed: int) -> Tally:
    rng = np.random.default_rng(seed)
    seeds = list(small_seeds(tmp).items())
    tally = Tally(f"read_mesh x{n}")
    for k in range(n):
        name, data = seeds[k % len(seeds)]
        suffix = Path(name).suffix if rng.random() < 0.85 else SUFFIXES[int(rng.integers(0, 5))]
        path = tmp / f"r{k}{suffix}"
        path.write_bytes(mutate(rng, data))
        run_case(tally, read_mesh, path, valid_mesh)
        path.unlink()
    for special in ("missing.obj", "folder.ply", "noext", "x.fbx"):
        path = tmp / special
        if special.startswith("folder"):
            path.mkdir()
        run_case(tally, read_mesh, path, valid_mesh)
    return tally


def skin_variants(rng: np.random.Generator, template, k: int) -> np.ndarray:
    """A geometric corruption of the mean skin (order, orientation, units, NaNs, noise)."""
    m = template.mean_skin.copy()
    op = k % 9
    if op == 0:
        idx = rng.choice(len(m), int(rng.integers(1, len(m))), replace=False)
        m[idx] = m[rng.permutation(idx)]
    elif op == 1:
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        m = m @ q.T
    elif op == 2:
        m = m * float(10 ** rng.uniform(-3, 4))
    elif op == 3:
        m[rng.integers(0, len(m), size=int(rng.integers(1, 50)))] = rng.choice(
            [np.nan, np.inf, -np.inf, 1e308])
    elif op == 4:
        m = m + rng.normal(scale=float(10 ** rng.uniform(-4, 0)), size=m.shape)
    elif op == 5:
        m = m * rng.choice([-1.0, 1.0], size=3) + rng.uniform(-1e3, 1e3, size=3)
    elif op == 6:
        m = np.full_like(m, float(rng.normal())) + rng.normal(scale=1e-12, size=m.shape)
    elif op == 7:
        a = math.radians(float(rng.uniform(-180, 180)))
        r = np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])
        m = m @ r.T + rng.uniform(-200, 200, size=3)
    else:
        m = m * rng.uniform(0.5, 1.5, size=3)
    return m


def fuzz_scans(tmp: Path, template, n: int, seed: int) -> Tally:
    rng = np.random.default_rng(seed)
    base = write_mesh(tmp / "skin.ply", template.mean_skin, template.skin_faces).read_bytes()
    tally = Tally(f"load_scan x{n}")
    load = lambda p: load_scan(p, template)  # noqa: E731
    for k in range(n):
        path = tmp / f"s{k}.ply"
        if k % 2:
            path.write_bytes(mutate(rng, base))
        else:
            write_mesh(path, skin_variants(rng, template, k // 2), template.skin_faces)
        run_case(tally, load, path, valid_scan)
        path.unlink()
    return tally


def test_fuzz_readers(tmp_path):
    fuzz_readers(tmp_path, 600, seed=1).check()


def test_fuzz_load_scan(tmp_path, template):
    fuzz_scans(tmp_path, template, 120, seed=2).check()


@settings(max_examples=150, deadline=None, database=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.binary(max_size=400), suffix=st.sampled_from(SUFFIXES))
def test_fuzz_readers_hypothesis(tmp_path, data, suffix):
    """Arbitrary bytes under every suffix: a mesh or one MeshFormatError line, never more."""
    path = tmp_path / f"h{suffix}"
    path.write_bytes(data)
    tally = Tally("hypothesis")
    run_case(tally, read_mesh, path, valid_mesh)
    assert not (tally.tracebacks or tally.hangs or tally.bad_messages), tally.problems


@pytest.mark.slow
def test_fuzz_readers_long(tmp_path, template):
    fuzz_readers(tmp_path, 20000, seed=11).check()
    fuzz_scans(tmp_path, template, 2000, seed=12).check()


# --------------------------------------------------------------------------------------------
# the CLI


def cli_pool(tmp: Path, template) -> dict[str, list[Path]]:
    """Scan files the CLI must refuse (each refused in-process by load_skin and load_scan)
    and one good scan."""
    rng = np.random.default_rng(5)
    base = write_mesh(tmp / "good.ply", template.mean_skin, template.skin_faces)
    bad = [tmp / "missing.ply", tmp / "folder.obj"]
    (tmp / "folder.obj").mkdir()
    k = 0
    while len(bad) < 16 and k < 1000:
        k += 1
        path = tmp / f"bad{k}.ply"
        if k % 3 == 0:
            path.write_bytes(mutate(rng, base.read_bytes()))
        else:
            write_mesh(path, skin_variants(rng, template, k), template.skin_faces)
        refused = 0
        for load in (load_skin, load_scan):
            try:
                load(path, template)
            except TailorMeError:
                refused += 1
        if refused == 2:
            bad.append(path)
        else:
            path.unlink()
    return {"bad": bad, "good": [base]}


def cli_case(rng: np.random.Generator, pool, tmp: Path, k: int):
    """(argv, paths that must not exist afterwards, files that must stay unchanged).

    Random valid options plus one or two poisons the CLI must refuse before any long work: a
    corrupt or missing scan, an unknown option, a value of the wrong type, an unknown choice,
    a change, latent or count outside its range, an output folder that is a file, a JSON path
    that is a folder, a missing required argument, nothing to edit.
    """
    def pick(xs):
        return xs[int(rng.integers(0, len(xs)))]

    cmd = pick(["measure", "fit", "edit", "sample"])
    out, js = tmp / f"out{k}", tmp / f"j{k}.json"
    state = {"scan": None if cmd == "sample" else str(pool["good"][0]), "opts": {}}
    opts = state["opts"]
    if rng.random() < 0.5:
        opts["--json"] = str(js)
    if cmd != "measure":
        opts["-o"] = str(out)
        for flag, values in (("--sex", ["female", "male", "FEMALE"]),
                             ("--format", ["obj", "ply", "off", "glb"])):
            if rng.random() < 0.4:
                opts[flag] = pick(values)
    if cmd == "edit":
        opts[pick(["--waist", "--hip", "--arm-length", "--chest"])] = pick(["-0.02", "0.01"])
    if cmd == "sample":
        opts["--n"] = "1"

    def put(flag, values):
        return lambda: opts.__setitem__(flag, pick(values))

    common = [put(pick(["--bogus", "--n-people", "-x"]), ["1"]),
              put("--json", [str(tmp / "a_dir")])]
    scans = [lambda: state.__setitem__("scan", str(pick(pool["bad"]))),
             lambda: state.__setitem__("scan", None)]
    outputs = [lambda: opts.pop("-o", None), put("-o", [str(tmp / "a_file")])]
    choices = [put(pick(["--sex", "--format", "--device", "--collisions"]),
                   ["alien", "stl", "xyz", "tpu", "0"])]
    poisons = {
        "measure": common + scans + [put("--wrap", [str(p) for p in pool["bad"][:5]])],
        "fit": common + scans + outputs + choices + [put("--method", ["slow", "1"])],
        "edit": common + scans + outputs + choices + [
            put(pick(["--waist", "--hip"]), ["abc", "", "1,5", "nan", "inf", "-2", "5"]),
            put("--latent", ["3=1e30", "999=1", "x=1", "3"]),
            put("--target", ["waist=-1", "neck=0.4", "waist"]),
            lambda: [opts.pop(f, None) for f in ("--waist", "--hip", "--arm-length", "--chest")]],
        "sample": common + outputs + choices + [put("--n", ["0", "-3", "abc", "1.5"]),
                                                put("--seed", ["x", "1e3"]),
                                                put("--scale", ["abc", "nan"])],
    }[cmd]
    for _ in range(int(rng.integers(1, 3))):
        pick(poisons)()
    argv = [cmd] + ([state["scan"]] if state["scan"] else [])
    for key, value in opts.items():
        argv += [key, value]
    keep = [tmp / "a_file"] if opts.get("-o") == str(tmp / "a_file") else []
    return argv, [out, js], keep


def fuzz_cli(tmp: Path, template, n: int, seed: int, timeout: float = 60.0) -> Tally:
    rng = np.random.default_rng(seed)
    pool = cli_pool(tmp, template)
    (tmp / "a_file").write_text("keep me\n")
    (tmp / "a_dir").mkdir()
    cases = [cli_case(rng, pool, tmp, k) for k in range(n)]
    tally = Tally(f"cli x{n}")
    env = dict(os.environ, TAILORME_DEBUG="")
    env.pop("TAILORME_DEBUG")
    running: list = []
    times = []

    def finish(proc, argv, outs, keep, t0):
        try:
            _, err = proc.communicate(timeout=max(timeout - (time.perf_counter() - t0), 0.1))
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.communicate()
            tally.problem("hangs", f"{' '.join(argv)} over {timeout} s")
            return
        times.append((time.perf_counter() - t0, " ".join(argv)))
        lines = [ln for ln in err.splitlines() if ln.strip()]
        if "Traceback" in err:
            tally.problem("tracebacks", f"{' '.join(argv)}: {err[-300:]}")
        elif proc.returncode != 2 or len(lines) != 1 or not lines[0].startswith(
                "tailorme: error:"):
            tally.problem("bad_messages", f"{' '.join(argv)}: rc {proc.returncode}, "
                                          f"{err[-200:]!r}")
        else:
            tally.refused += 1
        for p in outs:
            if p.exists():
                tally.problem("partial_outputs", f"{' '.join(argv)} left {p.name}")
        for p in keep:
            if p.read_text() != "keep me\n":
                tally.problem("partial_outputs", f"{' '.join(argv)} changed {p.name}")

    for argv, outs, keep in cases:  # two at a time: the machine has 2 cores
        tally.cases += 1
        t0 = time.perf_counter()
        proc = subprocess.Popen([sys.executable, "-m", "tailorme.app.cli", *argv], env=env,
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        running.append((proc, argv, outs, keep, t0))
        if len(running) == 2:
            finish(*running.pop(0))
    for r in running:
        finish(*r)
    if times:
        slowest = max(times)
        print(f"cli wall per case: median {np.median([t for t, _ in times]):.2f} s, max "
              f"{slowest[0]:.2f} s ({slowest[1]})")
    return tally


def test_fuzz_cli(tmp_path, template):
    fuzz_cli(tmp_path, template, 20, seed=3).check()


@pytest.mark.slow
def test_fuzz_cli_long(tmp_path, template):
    fuzz_cli(tmp_path, template, 300, seed=13).check()
