"""Benchmark of the volumetric deformation transfer (paper section 3.2) on the real template.

Measures, in one run:

* the build of :class:`tailorme.population.transfer.VolumetricTransfer` (G, D, A = G^T D G, Dirichlet
  split, Cholesky factorisation of A_ff), with a cold and a warm soft-tissue split cache;
* the prefactored batched transfer over N distinct random pairs (pairs/s), a quadruplet
  batch (2 tissue x 2 skeleton donors per 4 pairs, donors shared as in the training loader),
  the single-pair latency, and a per-stage breakdown of the fast path;
* a straightforward reference implementation (written below, from scratch for every pair:
  edge matrices, G, D, A, target gradients, Dirichlet split, ``scipy.sparse.linalg.spsolve``),
  its throughput, and the maximum difference between its result and the fast path's.

Run:  .venv/bin/python bench/transfer.py --json bench/results/transfer.json

Exit status 1 if the fast and the reference transfer differ by more than 1e-6 m anywhere.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
import scipy
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from tailorme.core.io import write_text_atomic

warnings.filterwarnings("ignore", message=".*[Ss]parse.*")  # torch's beta-state CSR notices

TARGET_PAIRS_PER_S = 100.0
TARGET_SPEEDUP = 20.0
FAIL_DIFF_M = 1e-6
GOOD_DIFF_M = 1e-8


# ---------------------------------------------------------------------------------------------
# random test bodies
# ---------------------------------------------------------------------------------------------
def pelvis_center(T) -> np.ndarray:
    """Rough pelvis: centre of the skin's bounding box in x, z; 53% of its height in y."""
    lo, hi = T.mean_skin.min(axis=0), T.mean_skin.max(axis=0)
    return np.array([(lo[0] + hi[0]) / 2, lo[1] + 0.53 * (hi[1] - lo[1]), (lo[2] + hi[2]) / 2])


def random_warp(rng: np.random.Generator, n_waves: int = 3):
    """Smooth low-frequency space warp d(p) = sum_m a_m u_m sin(2 pi k_m . p + phi_m).

    Wavelengths 0.5-1.5 m, amplitudes 2-12 mm: a displacement of up to a few cm with a
    Jacobian within ~20% of the identity, so thin tissue stays thin and the wrap stays inside.
    """
    dirs = rng.normal(size=(n_waves, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    k = dirs / rng.uniform(0.5, 1.5, size=(n_waves, 1))
    u = rng.normal(size=(n_waves, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    amp = rng.uniform(0.002, 0.012, size=n_waves)
    phase = rng.uniform(0, 2 * np.pi, size=n_waves)

    def d(p):
        return np.sin(2 * np.pi * p @ k.T + phase) @ (amp[:, None] * u)

    return d


def random_body(T, mean, center, rng, tissue: bool):
    """A body derived from the mean: anisotropic scaling about the pelvis and a smooth warp,
    the same map for wrap and skin. Tissue donors also get a smooth, non-negative extra
    tissue thickness (0-8 mm along the skin normal)."""
    from tailorme.mesh.geometry import vertex_normals
    from tailorme.core.layers import Layers

    s = 1.0 + rng.uniform(-0.08, 0.08, size=3)
    warp = random_warp(rng)

    def f(p):
        q = (p - center) * s + center
        return q + warp(q)

    body = mean.map(f)
    if tissue:
        thick = random_warp(rng, 2)
        n = vertex_normals(body.skin, T.skin_faces)
        g = np.linalg.norm(thick(body.skin), axis=1)  # >= 0, smooth, up to ~2 cm
        t = 0.008 * np.clip(g / 0.02, 0.0, 1.0)
        body = Layers(body.wrap, body.skin + t[:, None] * n)
    return body


# ---------------------------------------------------------------------------------------------
# straightforward reference implementation (the baseline)
# ---------------------------------------------------------------------------------------------
def edge_matrices(x: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """(T, 3, 3) edge matrices, columns x1 - x4, x2 - x4, x3 - x4."""
    p = x[tets]
    return np.stack([p[:, 0] - p[:, 3], p[:, 1] - p[:, 3], p[:, 2] - p[:, 3]], axis=2)


def frames(x: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """(T, 3, 3) orthonormal frames, columns [e1, n x e1, n] of the triangles tri (T, 3)."""
    a, b, c = x[tri[:, 0]], x[tri[:, 1]], x[tri[:, 2]]
    e1 = b - a
    e1 = e1 / np.linalg.norm(e1, axis=1, keepdims=True)
    n = np.cross(b - a, c - a)
    n = n / np.linalg.norm(n, axis=1, keepdims=True)
    return np.stack([e1, np.cross(n, e1), n], axis=2)


def naive_transfer(T, tets, tet_prism, weights, src, dst, timings=None, frames_of="source"):
    """Skin (23752, 3) of tissue donor ``src`` on skeleton donor ``dst`` ((37143, 3) samples),
    everything assembled from scratch and solved with spsolve."""
    from tailorme.core.template import N_SAMPLE, N_WRAP

    t0 = time.perf_counter()
    x_mu = np.concatenate([T.mean_wrap, T.mean_skin])
    n_t = len(tets)
    # rest state: edge matrices, volumes, gradient operator G (3 rows per tet)
    e_mu = edge_matrices(x_mu, tets)
    e_mu_inv = np.linalg.inv(e_mu)
    vol = np.abs(np.linalg.det(e_mu)) / 6.0
    # gradient of tet t: F[c, k] = sum_a C[a, k] x_a[c],  C = [I; -1 -1 -1] E_mu^-1  (4 x 3)
    C = np.concatenate([e_mu_inv, -e_mu_inv.sum(axis=1, keepdims=True)], axis=1)
    rows, cols, vals = [], [], []
    for a in range(4):
        for k in range(3):
            rows.append(3 * np.arange(n_t) + k)
            cols.append(tets[:, a])
            vals.append(C[:, a, k])
    G = sp.coo_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                      shape=(3 * n_t, N_SAMPLE)).tocsr()
    D = sp.diags(np.repeat(vol, 3))
    A = (G.T @ D @ G).tocsr()
    # Dirichlet split: wrap nodes and the excluded region E of the skin are fixed
    fixed = np.zeros(N_SAMPLE, dtype=bool)
    fixed[:N_WRAP] = True
    fixed[N_WRAP + T.excluded] = True
    free = np.flatnonzero(~fixed)
    fix = np.flatnonzero(fixed)
    A_ff = A[free][:, free].tocsc()
    A_fc = A[free][:, fix]
    # target gradients F = R_j R_ref^T E_i E_mu^-1 (ref = i for frames "source", the mean for
    # the paper's "mean"), blended towards E_j E_mu^-1 near E
    tri = T.wrap_faces[tet_prism]
    r_ref, r_j = frames(src if frames_of == "source" else x_mu, tri), frames(dst, tri)
    e_i, e_j = edge_matrices(src, tets), edge_matrices(dst, tets)
    F = r_j @ r_ref.transpose(0, 2, 1) @ e_i @ e_mu_inv
    w = weights[tet_prism][:, None, None]
    F = (1.0 - w) * F + w * (e_j @ e_mu_inv)
    # least squares G^T D G x = G^T D F, rows of G X are F^T
    b = G.T @ (D @ F.transpose(0, 2, 1).reshape(-1, 3))
    rhs = b[free] - A_fc @ dst[fix]
    t1 = time.perf_counter()
    x = spla.spsolve(A_ff, rhs)
    t2 = time.perf_counter()
    skin = dst[N_WRAP:].copy()
    skin[free - N_WRAP] = x
    if timings is not None:
        timings["assemble"].append(t1 - t0)
        timings["spsolve"].append(t2 - t1)
    return skin, A_ff


# ---------------------------------------------------------------------------------------------
# fast path, stage by stage (mirrors VolumetricTransfer.transfer_samples with check off)
# ---------------------------------------------------------------------------------------------
def fast_stages(vt, tissues, skeletons):
    """Run the fast path on lists of Layers stage by stage; returns (skins, {stage: s})."""
    import torch

    from tailorme.mesh.kernels import rotated_prisms
    from tailorme.core.template import N_WRAP

    st = {}
    t = time.perf_counter()
    src = np.ascontiguousarray(np.stack([ly.sample() for ly in tissues]))
    dst = np.ascontiguousarray(np.stack([ly.sample() for ly in skeletons]))
    pi = pj = np.arange(len(src))
    st["gather"] = time.perf_counter() - t
    t = time.perf_counter()
    y = np.empty((6 * len(vt.prism_nodes), 3 * len(pi)))
    rotated_prisms(src, dst, pi, pj, vt.prism_nodes, vt.frames_mu, vt.weights,
                   vt.frames == "source", y)
    st["frames_rotate"] = time.perf_counter() - t
    t = time.perf_counter()
    rhs = (vt.K @ torch.from_numpy(y)).numpy()
    st["K_spmm"] = time.perf_counter() - t
    t = time.perf_counter()
    x_fixed = dst[pj][:, vt.fixed].transpose(1, 0, 2).reshape(len(vt.fixed), -1)
    rhs -= vt.A_fc @ x_fixed
    st["dirichlet_rhs"] = time.perf_counter() - t
    t = time.perf_counter()
    x = vt.solver.solve(rhs)
    st["solve"] = time.perf_counter() - t
    t = time.perf_counter()
    skins = dst[pj, N_WRAP:].copy()
    skins[:, vt.free_skin] = x.reshape(-1, len(pi), 3).transpose(1, 0, 2)
    st["scatter"] = time.perf_counter() - t
    return skins, st


# ---------------------------------------------------------------------------------------------
def machine_info() -> dict:
    model = platform.processor()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:
        usable = os.cpu_count()
    return {"cpu_model": model, "processor": platform.processor(), "machine": platform.machine(),
            "nproc": usable, "python": platform.python_version(), "platform": platform.platform()}


def cpu_snapshot():
    """(machine busy CPU seconds from /proc/stat, this process's CPU seconds, wall time)."""
    import resource

    busy = float("nan")
    try:
        f = Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]
        user, nice, system, _idle, _iowait, irq, softirq, steal = (int(v) for v in f[:8])
        busy = (user + nice + system + irq + softirq + steal) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError):
        pass
    ru = resource.getrusage(resource.RUSAGE_SELF)
    return busy, ru.ru_utime + ru.ru_stime, time.perf_counter()


def foreign_cores(a, b) -> float:
    """Average number of cores kept busy by other processes between two snapshots."""
    return max(0.0, ((b[0] - a[0]) - (b[1] - a[1])) / (b[2] - a[2]))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", type=Path, help="write the results to this JSON file")
    ap.add_argument("--pairs", type=int, default=64, help="distinct random pairs (default 64)")
    ap.add_argument("--batch", type=int, default=32, help="pairs per batch (default 32)")
    ap.add_argument("--naive-pairs", type=int, default=3,
                    help="pairs for the reference implementation (default 3)")
    ap.add_argument("--repeats", type=int, default=7,
                    help="timed sweeps over all pairs; the median is reported (default 7)")
    ap.add_argument("--no-batch-sweep", action="store_true",
                    help="skip the throughput-versus-batch-size sweep")
    ap.add_argument("--threads", type=int, help="torch and numba threads (default: theirs)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    if args.pairs < 1 or args.batch < 1 or args.naive_pairs < 1 or args.repeats < 1:
        ap.error("--pairs, --batch, --naive-pairs and --repeats must be positive")

    import numba
    import torch

    if args.threads:
        torch.set_num_threads(args.threads)
        numba.set_num_threads(args.threads)

    from tailorme.mesh.kernels import rotated_prisms
    from tailorme.core.layers import Layers
    from tailorme.population.soft_tissue import soft_tissue_layer
    from tailorme.mesh.solvers import SPDSolver
    from tailorme.core.template import load_template
    from tailorme.population.transfer import VolumetricTransfer, inside_fraction

    res: dict = {}
    load_start = os.getloadavg()
    snap0 = cpu_snapshot()
    t = time.perf_counter()
    T = load_template()
    res["template_load_s"] = time.perf_counter() - t

    # -- build: soft-tissue split with a cold and a warm on-disk cache, then the full build.
    # The split and the build run in a temporary $TAILORME_CACHE so the user's cache is neither
    # read nor written; the in-memory copy on the template is dropped before each timing.
    old_cache = os.environ.get("TAILORME_CACHE")
    tmp_cache = tempfile.mkdtemp(prefix="tailorme-bench-cache-")
    try:
        os.environ["TAILORME_CACHE"] = os.path.join(tmp_cache, "a")
        T.forget("soft_tissue")
        t = time.perf_counter()
        soft_tissue_layer(T)
        res["split_cold_s"] = time.perf_counter() - t
        T.forget("soft_tissue")
        t = time.perf_counter()
        soft_tissue_layer(T)
        res["split_warm_s"] = time.perf_counter() - t
        os.environ["TAILORME_CACHE"] = os.path.join(tmp_cache, "b")
        T.forget("soft_tissue")
        t = time.perf_counter()
        VolumetricTransfer(T)
        res["factor_cold_cache_s"] = time.perf_counter() - t
        builds = []
        for _ in range(2):
            T.forget("soft_tissue")
            t = time.perf_counter()
            vt = VolumetricTransfer(T)
            builds.append(time.perf_counter() - t)
        res["factor_s"] = min(builds)  # warm split cache: G, D, A, split, factorisation, K
    finally:
        if old_cache is None:
            os.environ.pop("TAILORME_CACHE", None)
        else:
            os.environ["TAILORME_CACHE"] = old_cache
        shutil.rmtree(tmp_cache, ignore_errors=True)
    vt.check = False
    tets, tet_prism = vt.layer.tets, vt.layer.tet_prism

    # -- random distinct pairs
    rng = np.random.default_rng(args.seed)
    mean = Layers.mean(T)
    center = pelvis_center(T)
    t = time.perf_counter()
    tissues = [random_body(T, mean, center, rng, tissue=True) for _ in range(args.pairs)]
    skeletons = [random_body(T, mean, center, rng, tissue=False) for _ in range(args.pairs)]
    res["make_pairs_s"] = time.perf_counter() - t
    res["donor_max_inside_fraction"] = max(inside_fraction(T, b) for b in tissues + skeletons)
    disp = [np.abs(b.skin - mean.skin).max() for b in tissues + skeletons]
    res["donor_max_displacement_m"] = float(max(disp))

    def batches(n, b):
        return [(s, min(s + b, n)) for s in range(0, n, b)]

    # -- first call (numba JIT load/compile, torch and CHOLMOD first use)
    hits0 = sum(rotated_prisms.stats.cache_hits.values())
    b0 = batches(args.pairs, args.batch)[0]
    t = time.perf_counter()
    vt.batch(tissues[b0[0]:b0[1]], skeletons[b0[0]:b0[1]])
    res["first_call_s"] = time.perf_counter() - t
    res["first_call_pairs"] = b0[1] - b0[0]
    res["numba_cache_hit"] = sum(rotated_prisms.stats.cache_hits.values()) > hits0
    t = time.perf_counter()
    vt.batch(tissues[b0[0]:b0[1]], skeletons[b0[0]:b0[1]])
    res["second_call_s"] = time.perf_counter() - t

    # -- batched throughput over N distinct pairs
    def sweep(tl, sl, bsize):
        t = time.perf_counter()
        for s, e in batches(len(tl), bsize):
            vt.batch(tl[s:e], sl[s:e])
        return time.perf_counter() - t

    # quadruplets: (i1, j1), (i1, j2), (i2, j1), (i2, j2), donors shared by object identity
    qt, qs = [], []
    for q in range(max(args.pairs // 4, 1)):
        i1, i2 = tissues[(2 * q) % args.pairs], tissues[(2 * q + 1) % args.pairs]
        j1, j2 = skeletons[(2 * q) % args.pairs], skeletons[(2 * q + 1) % args.pairs]
        qt += [i1, i1, i2, i2]
        qs += [j1, j2, j1, j2]
    qbatch = max(4, args.batch - args.batch % 4)

    # The three sweeps are interleaved, repeat by repeat, so that a slow spell of a shared
    # machine hits all of them alike; medians are reported, the spread goes to the JSON.
    times, qtimes, ctimes = [], [], []
    snap_t0 = cpu_snapshot()
    for _ in range(args.repeats):
        times.append(sweep(tissues, skeletons, args.batch))
        qtimes.append(sweep(qt, qs, qbatch))
        vt.check = True  # the public API's per-donor validation switched on
        ctimes.append(sweep(tissues, skeletons, args.batch))
        vt.check = False
    res["foreign_cores"] = {"sweeps": foreign_cores(snap_t0, cpu_snapshot())}
    res["pairs_per_s"] = args.pairs / float(np.median(times))
    res["pairs_per_s_best"] = args.pairs / min(times)
    res["pairs_per_s_worst"] = args.pairs / max(times)
    res["batch_ms"] = 1e3 * float(np.median(times)) / len(batches(args.pairs, args.batch))
    res["quadruplet_pairs_per_s"] = len(qt) / float(np.median(qtimes))
    res["quadruplet_batch"] = qbatch
    res["pairs_per_s_checked"] = args.pairs / float(np.median(ctimes))
    res["sweep_s"] = {"pairs": times, "quadruplet": qtimes, "checked": ctimes}
    snap_p = cpu_snapshot()

    # -- throughput versus batch size (best of 3 sweeps each: the least disturbed one)
    if not args.no_batch_sweep:
        res["pairs_per_s_by_batch"] = {
            str(b): args.pairs / min(sweep(tissues, skeletons, b) for _ in range(3))
            for b in (1, 4, 8, 16, 32, 64, 128) if b <= args.pairs}
    res["foreign_cores"]["batch_sweep"] = foreign_cores(snap_p, cpu_snapshot())
    snap_p = cpu_snapshot()

    # -- single-pair latency
    lat = []
    for k in range(min(args.pairs, 20)):
        t = time.perf_counter()
        vt(tissues[k], skeletons[k])
        lat.append(time.perf_counter() - t)
    res["single_pair_ms"] = 1e3 * float(np.median(lat))
    res["foreign_cores"]["latency"] = foreign_cores(snap_p, cpu_snapshot())
    snap_p = cpu_snapshot()

    # -- fast path per stage (median over batches and repeats, one batch of --batch pairs)
    try:
        stages: dict[str, list[float]] = {}
        ref_diff = 0.0
        for rep in range(args.repeats):
            for s, e in batches(args.pairs, args.batch):
                skins, st = fast_stages(vt, tissues[s:e], skeletons[s:e])
                for k, v in st.items():
                    stages.setdefault(k, []).append(v)
                if rep == 0 and s == 0:
                    api = vt.batch(tissues[s:e], skeletons[s:e])
                    ref_diff = max(float(np.abs(a.skin - b).max()) for a, b in zip(api, skins))
        res["stages_ms"] = {k: 1e3 * float(np.median(v)) for k, v in stages.items()}
        res["stages_ms"]["total"] = float(sum(res["stages_ms"].values()))
        res["stages_batch"] = min(args.batch, args.pairs)
        res["stages_vs_api_max_abs_m"] = ref_diff
    except Exception as exc:  # the library's internals moved: report, don't fail the bench
        res["stages_error"] = f"{type(exc).__name__}: {exc}"
    res["foreign_cores"]["stages"] = foreign_cores(snap_p, cpu_snapshot())
    snap_p = cpu_snapshot()

    # -- straightforward reference implementation
    n_naive = min(args.naive_pairs, args.pairs)
    nt = {"assemble": [], "spsolve": []}
    naive_out, naive_t = [], []
    ratios = []
    for k in range(n_naive):
        fast_sweep = sweep(tissues, skeletons, args.batch)  # same time window as pair k
        t = time.perf_counter()
        skin, A_ff = naive_transfer(T, tets, tet_prism, vt.weights, tissues[k].sample(),
                                    skeletons[k].sample(), nt, frames_of=vt.frames)
        naive_t.append(time.perf_counter() - t)
        ratios.append(naive_t[-1] * args.pairs / fast_sweep)
        naive_out.append(skin)
    res["naive_pairs_per_s"] = 1.0 / float(np.median(naive_t))
    res["naive_pair_ms"] = 1e3 * float(np.median(naive_t))
    res["naive_assemble_ms"] = 1e3 * float(np.median(nt["assemble"]))
    res["naive_spsolve_ms"] = 1e3 * float(np.median(nt["spsolve"]))
    fast_out = vt.batch(tissues[:n_naive], skeletons[:n_naive])
    res["max_abs_diff_m"] = max(float(np.abs(a.skin - b).max())
                                for a, b in zip(fast_out, naive_out))
    res["max_abs_diff_below_1e-8"] = res["max_abs_diff_m"] < GOOD_DIFF_M
    t = time.perf_counter()
    SPDSolver(A_ff, backend=vt.solver.backend)
    res["cholesky_factor_s"] = time.perf_counter() - t  # the factorisation alone, of A_ff
    res["speedup"] = res["pairs_per_s"] / res["naive_pairs_per_s"]
    # each naive pair against a fast sweep timed just before it (less exposed to slow spells)
    res["speedup_interleaved"] = float(np.median(ratios))

    res["foreign_cores"]["naive"] = foreign_cores(snap_p, cpu_snapshot())

    # -- environment
    res.update({
        "pairs": args.pairs, "batch": args.batch, "naive_pairs": n_naive,
        "repeats": args.repeats, "seed": args.seed,
        "n_tets": int(len(tets)), "n_free": int(vt.n_free),
        "solver_backend": vt.solver.backend,
        "threads": {"torch": torch.get_num_threads(), "numba": numba.get_num_threads()},
        "cpu_count": os.cpu_count(),
        "versions": {"numpy": np.__version__, "scipy": scipy.__version__,
                     "torch": torch.__version__, "numba": numba.__version__},
        "machine": machine_info(),
        "loadavg_1min": {"start": load_start[0], "end": os.getloadavg()[0]},
        "foreign_cores_whole_run": foreign_cores(snap0, cpu_snapshot()),
        "foreign_cores_note": "average number of cores busy with other processes (from "
                              "/proc/stat minus this process's CPU time), per phase; timings "
                              "of a phase with foreign load near 1 on 2 cores are unreliable",
        "targets": {"pairs_per_s": TARGET_PAIRS_PER_S, "speedup": TARGET_SPEEDUP},
        "meets_targets": bool(res["pairs_per_s"] >= TARGET_PAIRS_PER_S
                              and res["speedup"] >= TARGET_SPEEDUP),
        "factor_s_note": "factor_s: VolumetricTransfer(T) with a warm on-disk soft-tissue split "
                         "cache (best of 2); factor_cold_cache_s: the same with an empty "
                         "$TAILORME_CACHE (greedy split recomputed)",
    })
    ok = res["max_abs_diff_m"] <= FAIL_DIFF_M
    res["check"] = "pass" if ok else "FAIL"

    print_table(res)
    if args.json:
        write_text_atomic(args.json, json.dumps(res, indent=2) + "\n")
        print(f"\nwrote {args.json}")
    if not ok:
        print(f"FAIL: fast and reference transfer differ by {res['max_abs_diff_m']:.3g} m "
              f"(> {FAIL_DIFF_M:g} m)", file=sys.stderr)
        return 1
    return 0


def print_table(res: dict) -> None:
    def fmt(v):
        if isinstance(v, bool):
            return str(v)
        if isinstance(v, float):
            return f"{v:.3g}" if (abs(v) < 1e-3 and v != 0) else f"{v:.4g}" if abs(v) < 1e4 \
                else f"{v:.0f}"
        return str(v)

    rows = []
    for k, v in res.items():
        if k == "sweep_s":
            continue
        if isinstance(v, dict):
            rows += [(f"{k}.{kk}", fmt(vv)) for kk, vv in v.items()]
        elif not k.endswith("_note") and not isinstance(v, list):
            rows.append((k, fmt(v)))
    w = max(len(k) for k, _ in rows)
    print(f"{'metric':<{w}}  value")
    print(f"{'-' * w}  {'-' * 5}")
    for k, v in rows:
        print(f"{k:<{w}}  {v}")


if __name__ == "__main__":
    sys.exit(main())
