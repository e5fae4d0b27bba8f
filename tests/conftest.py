"""Shared fixtures: the real template (loaded once) and prefactored transfers.

Under pytest-xdist (the default ``-n`` of pyproject.toml) each worker gets its share of the
cores for torch, numba and OpenMP, set before they are imported, and the subprocesses the CLI
tests start inherit it: two workers on two cores, each with two threads, would halve both."""

import os


def cores() -> int:
    """Cores this process may use: its CPU affinity, capped by a cgroup v2 CPU quota (a
    container's ``os.cpu_count()`` is the host's)."""
    n = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    try:
        with open("/sys/fs/cgroup/cpu.max") as f:
            quota, period = f.read().split()[:2]
        if quota != "max":
            n = min(n, max(1, int(quota) // int(period)))
    except (OSError, ValueError):
        pass
    return max(1, n or 1)


_WORKERS = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
if _WORKERS > 1:
    _share = str(max(1, cores() // _WORKERS))
    for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS",
                 "NUMBA_NUM_THREADS"):
        os.environ.setdefault(_var, _share)

import numpy as np  # noqa: E402 - after the thread settings
import pytest  # noqa: E402

from tailorme.core.layers import Layers
from tailorme.core.template import load_template



def pytest_xdist_auto_num_workers(config):
    """``-n auto``: one worker per core, at most four (each holds models and caches)."""
    return min(4, cores())


#: Test files with the largest share of the suite's time, heaviest first: under xdist's
#: ``--dist loadfile`` (pyproject.toml) they start first, so that no worker is left running a
#: long file alone at the end.
HEAVY_FIRST = ("test_cli_fit.py", "test_view.py", "test_cli.py", "test_anny_population.py",
               "test_inference.py", "test_train.py", "test_register.py", "test_report.py")


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(HEAVY_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: file order kept


@pytest.fixture(scope="session", autouse=True)
def _private_cache(tmp_path_factory):
    """Generated caches of the test session go to a fresh folder (tests their creation),
    one for all xdist workers (entries are keyed by content and written atomically, so two
    workers building one entry at once cost time, never correctness)."""
    old = os.environ.get("TAILORME_CACHE")
    base = tmp_path_factory.getbasetemp()
    shared = base.parent / "cache" if os.environ.get("PYTEST_XDIST_WORKER") else None
    if shared is not None:
        shared.mkdir(exist_ok=True)
    os.environ["TAILORME_CACHE"] = str(shared or tmp_path_factory.mktemp("cache"))
    yield
    if old is None:
        os.environ.pop("TAILORME_CACHE", None)
    else:
        os.environ["TAILORME_CACHE"] = old


@pytest.fixture(scope="session")
def template():
    return load_template()


@pytest.fixture(scope="session")
def mean(template):
    return Layers.mean(template)


@pytest.fixture(scope="session")
def vt(template):
    from tailorme.population.transfer import VolumetricTransfer

    return VolumetricTransfer(template)


@pytest.fixture(scope="session")
def vt_source(template):
    from tailorme.population.transfer import VolumetricTransfer

    return VolumetricTransfer(template, frames="source")


@pytest.fixture(scope="session")
def vt_paper(template):
    from tailorme.population.transfer import VolumetricTransfer

    return VolumetricTransfer(template, frames="mean")


def smooth_warp(points, seed, amplitude=0.02):
    """A smooth, invertible random space warp (low-frequency sinusoids), (n, 3) -> (n, 3)."""
    rng = np.random.default_rng(seed)
    out = points.copy()
    for axis in range(3):
        k = rng.normal(size=3) * 2.0
        phase = rng.uniform(0, 2 * np.pi)
        out[:, axis] += amplitude * np.sin(points @ k + phase)
    return out


@pytest.fixture(scope="session")
def bodies(mean):
    """Three distinct smooth deformations of the mean (same warp on wrap and skin)."""
    return [mean.map(lambda p, s=s: smooth_warp(p, s)).scaled([1 + 0.03 * s, 1 - 0.02 * s, 1])
            for s in (1, 2, 3)]
