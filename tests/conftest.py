"""Shared fixtures: the real template (loaded once) and prefactored transfers."""

import numpy as np
import pytest

from tailorme.core.layers import Layers
from tailorme.core.template import load_template



@pytest.fixture(scope="session", autouse=True)
def _private_cache(tmp_path_factory):
    """Generated caches of the test session go to a fresh folder (tests their creation)."""
    import os

    old = os.environ.get("TAILORME_CACHE")
    os.environ["TAILORME_CACHE"] = str(tmp_path_factory.mktemp("cache"))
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
