"""Peak memory of ``tailorme sample`` against ``--n`` (issue 10, item 6: memory flat in n).

Runs ``tailorme sample --n N -o DIR --no-bones --format ply --json DIR.json`` for each N and
polls the resident set of the supervisor and its worker from ``/proc`` every ``--every``
seconds; the peak is the largest ``VmHWM`` seen. Linux only. Prints a table and writes JSON:
per N the peak, the RSS after every tenth of the bodies, seconds and bodies written.

    OMP_NUM_THREADS=1 .venv/bin/python bench/sample_memory.py --n 200 2000 \\
        --json bench/results/sample_memory.json
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def _children(pid: int) -> list[int]:
    out = []
    for p in Path("/proc").iterdir():
        if p.name.isdigit():
            try:
                ppid = int((p / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, ValueError, IndexError):
                continue
            if ppid == pid:
                out.append(int(p.name))
    return out


def _memory_mb(pid: int) -> dict:
    out = {}
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            key, _, value = line.partition(":")
            if key in ("VmRSS", "VmHWM"):
                out[key] = int(value.split()[0]) / 1024
    except OSError:
        pass
    return out


def run(n: int, folder: Path, every: float, timeout: float) -> dict:
    cmd = [sys.executable, "-m", "tailorme", "sample", "--n", str(n), "-o", str(folder),
           "--no-bones", "--format", "ply", "--json", f"{folder}.json"]
    t0 = time.monotonic()
    p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    peak, trace = 0.0, []
    while p.poll() is None and time.monotonic() - t0 < timeout:
        time.sleep(every)
        mem = [_memory_mb(q) for q in [p.pid, *_children(p.pid)]]
        rss = max((m.get("VmRSS", 0.0) for m in mem), default=0.0)
        peak = max([peak, *(m.get("VmHWM", 0.0) for m in mem)])
        if rss > 0:  # not the poll that found the process gone
            trace.append((len(list(folder.glob("*.json"))) if folder.exists() else 0, rss))
    if p.poll() is None:
        p.kill()
    err = p.communicate()[1]
    marks = [round(rss, 1) for k, rss in
             (next((t for t in trace if t[0] >= n * q // 10), trace[-1]) for q in range(1, 11))]
    return {"n": n, "exit_code": p.returncode, "seconds": round(time.monotonic() - t0, 1),
            "peak_rss_mb": round(peak, 1), "rss_mb_at_tenths": marks,
            "bodies_written": trace[-1][0] if trace else 0, "stderr_tail": err[-300:]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, nargs="+", default=[200, 2000])
    ap.add_argument("--every", type=float, default=2.0, help="seconds between polls")
    ap.add_argument("--timeout", type=float, default=7200.0, help="seconds per run at most")
    ap.add_argument("--json", help="write the results here")
    a = ap.parse_args(argv)
    rows = []
    with tempfile.TemporaryDirectory(prefix="tailorme-sample-memory-") as tmp:
        for n in a.n:
            rows.append(run(n, Path(tmp) / f"n{n}", a.every, a.timeout))
            print(f"n={n}: peak {rows[-1]['peak_rss_mb']} MB", file=sys.stderr, flush=True)
    base = rows[0]["peak_rss_mb"]
    print(f"{'n':>6} {'peak MB':>8} {'vs first':>8} {'s':>7}  RSS MB at each tenth of the bodies")
    for r in rows:
        print(f"{r['n']:>6} {r['peak_rss_mb']:>8.1f} {r['peak_rss_mb'] / base:>8.3f} "
              f"{r['seconds']:>7.0f}  {r['rss_mb_at_tenths']}")
    res = {"command": "tailorme sample --n N -o DIR --no-bones --format ply --json DIR.json",
           "threads": os.environ.get("OMP_NUM_THREADS"), "loadavg_1min": os.getloadavg()[0],
           "runs": rows, "peak_ratio_last_to_first": rows[-1]["peak_rss_mb"] / base}
    if a.json:
        from tailorme.core.io import write_text_atomic

        write_text_atomic(a.json, json.dumps(res, indent=1) + "\n")
    ok = all(r["exit_code"] == 0 for r in rows) and abs(res["peak_ratio_last_to_first"] - 1) <= 0.1
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
