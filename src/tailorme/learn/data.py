"""Training data: quadruplets of the Cartesian product of skeletons x soft tissues (section 4.2).

A quadruplet draws skeleton donors k != l and soft-tissue donors m != n among the *training*
subjects and yields ``(X_km, X_kn, X_lm, X_ln)``, where ``X_ab`` is the skeleton wrap of subject
a with the soft tissue of subject b transferred onto it (:class:`~tailorme.population.transfer.
VolumetricTransfer`, batched, frames of the mean as in the paper); ``X_aa`` is subject a itself.
Each sample carries its seven measurements (lengths on the wrap, girths on the skin,
:func:`~tailorme.core.measure.measure_batch`), the values injected into the latent code.

Order. The quadruplets of epoch e on rank r are a pure function of ``(seed, e, r)``
(:func:`epoch_quadruplets`); batch ``s`` of an epoch is rows ``s*Q .. s*Q + Q - 1``, so a run
resumes at any batch by position alone. :class:`QuadrupletDataset` maps a batch position to the
batch; use it with ``DataLoader(ds, batch_size=None, sampler=range(start, len(ds)))``. Each
DataLoader worker builds its own prefactored transfer lazily (the factorisation cannot be
pickled; the dataset pickles without it and reloads the template by path).

Cache. With ``cache_dir`` each generated sample is stored as ``<cache_dir>/<population
hash>-<SAMPLE_VERSION>/<a>_<b>.npz`` (float32 skin, float64 measurements; no pickles), keyed by the hash of the
training subjects' geometry and the template; a hit gives exactly the batch a miss would.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from ..errors import InvalidInputError
from ..core.measure import measure_batch
from ..core.template import N_WRAP, Template
from .latent import DEFAULT_LAYOUT


def population_hash(subjects, template: Template) -> str:
    """sha256 (hex, 20 characters) of the subjects' ids and geometry and the template hash."""
    h = hashlib.sha256(template.hash.encode())
    for s in subjects:
        h.update(s.id.encode() + b"\0")
        h.update(np.ascontiguousarray(s.layers.wrap, dtype=np.float64).tobytes())
        h.update(np.ascontiguousarray(s.layers.skin, dtype=np.float64).tobytes())
    return h.hexdigest()[:20]


def measure_samples(wraps, skins, template: Template) -> np.ndarray:
    """(B, 7) measurements in metres of (B, 13391, 3) wraps and (B, 23752, 3) skins, columns
    in the code's order (:attr:`~tailorme.learn.latent.LatentLayout.measurements`)."""
    return DEFAULT_LAYOUT.measurement_matrix(measure_batch(wraps, skins, template))


def subject_arrays(subjects, template: Template) -> tuple[np.ndarray, np.ndarray]:
    """(n, 37143, 3) float64 samples and (n, 7) measurements of ``subjects`` themselves."""
    if not subjects:
        raise InvalidInputError("no subjects")
    x = np.stack([s.layers.sample() for s in subjects])
    return x, measure_samples(x[:, :N_WRAP], x[:, N_WRAP:], template)


def statistics(subjects, template: Template) -> dict[str, np.ndarray]:
    """Normalisation from the training subjects: ``x_mean``, ``x_std`` (37143, 3),
    ``m_mean``, ``m_std`` (7,), metres (input of :meth:`TailorMeNet.set_statistics`)."""
    x, m = subject_arrays(subjects, template)
    return {"x_mean": x.mean(0), "x_std": x.std(0), "m_mean": m.mean(0), "m_std": m.std(0)}


def epoch_quadruplets(n: int, count: int, seed: int, epoch: int, rank: int = 0) -> np.ndarray:
    """(count, 4) int64 rows ``(k, l, m, n)``, k != l, m != n, uniform over ``range(n)``."""
    if n < 2:
        raise InvalidInputError(f"quadruplets need at least 2 training subjects, got {n}")
    rng = np.random.default_rng([int(seed), int(epoch), int(rank), 0x7A11])
    k = rng.integers(n, size=count)
    l = (k + rng.integers(1, n, size=count)) % n
    m = rng.integers(n, size=count)
    nn = (m + rng.integers(1, n, size=count)) % n
    return np.stack([k, l, m, nn], axis=1).astype(np.int64)


def quadruplet_pairs(quads: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(skeleton donor, tissue donor) of each of the 4Q rows ``4q + (km, kn, lm, ln)``."""
    q = np.asarray(quads, dtype=np.int64).reshape(-1, 4)
    skel = np.repeat(q[:, :2], 2, axis=1).reshape(-1)          # k k l l
    tissue = np.tile(q[:, 2:], (1, 2)).reshape(-1)             # m n m n
    return skel, tissue


def swap_partners(n_rows: int) -> tuple[np.ndarray, np.ndarray]:
    """For rows ``4q + (km, kn, lm, ln)`` (:func:`quadruplet_pairs`): the row sharing each
    row's skeleton and the row sharing its soft tissue (the latent swap's two donors)."""
    if n_rows % 4 or not n_rows:
        raise ValueError(f"expected whole quadruplets (4Q rows), got {n_rows}")
    q = 4 * np.arange(n_rows // 4)[:, None]
    return (q + np.array([1, 0, 3, 2])).reshape(-1), (q + np.array([2, 3, 0, 1])).reshape(-1)


#: Names the generation recipe (transfer frames "mean", blend 5 cm, float32 skins) in cache keys.
SAMPLE_VERSION = "s1-mean-b0.05"

_TRANSFERS: dict = {}


def shared_transfer(template: Template):
    """The process's prefactored :class:`VolumetricTransfer` of ``template`` (built once)."""
    from ..population.transfer import VolumetricTransfer

    key = (template.hash, os.getpid())
    if key not in _TRANSFERS:
        _TRANSFERS.clear()
        _TRANSFERS[key] = VolumetricTransfer(template, check=False)
    return _TRANSFERS[key]


class SampleGenerator:
    """Makes samples X_ab of training subjects (lazy :class:`VolumetricTransfer`, optional cache).

    ``samples`` (n, 37143, 3) float64 of the training subjects, ``measurements`` (n, 7).
    """

    def __init__(self, samples: np.ndarray, measurements: np.ndarray, template: Template,
                 pop_hash: str, cache_dir: str | os.PathLike | None = None):
        self.samples = np.ascontiguousarray(samples, dtype=np.float64)
        self.measurements = np.asarray(measurements, dtype=np.float64)
        self.template_path = str(template.path)
        self.template_hash = template.hash
        self._template = template
        self.pop_hash = pop_hash
        self.cache_dir = Path(cache_dir) / f"{pop_hash}-{SAMPLE_VERSION}" if cache_dir else None
        self._vt = None

    def __getstate__(self):
        d = dict(self.__dict__)
        d["_vt"] = None
        d["_template"] = None
        return d

    @property
    def template(self) -> Template:
        if self._template is None:
            from ..core.template import load_template

            t = load_template(self.template_path)
            if t.hash != self.template_hash:
                raise InvalidInputError(f"template at {self.template_path} changed")
            self._template = t
        return self._template

    @property
    def transfer(self):
        if self._vt is None:
            self._vt = shared_transfer(self.template)
        return self._vt

    def _cache_file(self, a: int, b: int) -> Path:
        return self.cache_dir / f"{a}_{b}.npz"

    def generate(self, skel: np.ndarray, tissue: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(B, 37143, 3) float32 samples X_{skel[b] tissue[b]} and (B, 7) float64 measurements."""
        skel, tissue = np.asarray(skel, dtype=np.int64), np.asarray(tissue, dtype=np.int64)
        B = len(skel)
        x = np.empty((B, self.samples.shape[1], 3), dtype=np.float32)
        meas = np.empty((B, len(DEFAULT_LAYOUT.measurements)))
        todo = []
        for b, (a, t) in enumerate(zip(skel, tissue)):
            if a == t:
                x[b] = self.samples[a]
                meas[b] = self.measurements[a]
                continue
            if self.cache_dir is not None and self._cache_file(a, t).is_file():
                try:
                    with np.load(self._cache_file(a, t), allow_pickle=False) as z:
                        x[b, :N_WRAP] = self.samples[a, :N_WRAP]
                        x[b, N_WRAP:] = z["skin"]
                        meas[b] = z["measurements"]
                    continue
                except (OSError, ValueError, KeyError):
                    pass  # unreadable cache entry: regenerate
            todo.append(b)
        if todo:
            todo = np.asarray(todo)
            uj, pj = np.unique(skel[todo], return_inverse=True)
            ui, pi = np.unique(tissue[todo], return_inverse=True)
            skins = self.transfer.transfer_samples(self.samples[ui], self.samples[uj], pi, pj)
            wraps = self.samples[skel[todo], :N_WRAP]
            skins32 = skins.astype(np.float32)
            # measure what the network sees (float32 rounding) so cache hits are identical
            m = measure_samples(wraps, skins32.astype(np.float64), self.template)
            for r, b in enumerate(todo):
                x[b, :N_WRAP] = self.samples[skel[b], :N_WRAP]
                x[b, N_WRAP:] = skins32[r]
                meas[b] = m[r]
                if self.cache_dir is not None:
                    self._store(skel[b], tissue[b], skins32[r], m[r])
        return x, meas

    def _store(self, a: int, b: int, skin: np.ndarray, m: np.ndarray) -> None:
        from ..core.io import atomic_path

        path = self._cache_file(a, b)
        try:
            with atomic_path(path) as tmp:
                with open(tmp, "wb") as fh:
                    np.savez(fh, skin=skin, measurements=m)
        except OSError:
            pass  # a cache is an optimisation only


class QuadrupletDataset(Dataset):
    """Batch ``s`` of the current epoch: ``{"x": (4Q, 37143, 3) float32 m, "m": (4Q, 7)
    float32 m, "quads": (Q, 4) int64 (k, l, m, n), "epoch", "step"}``. Call :meth:`set_epoch`."""

    def __init__(self, generator: SampleGenerator, quads_per_batch: int, steps_per_epoch: int,
                 seed: int = 0, rank: int = 0):
        if quads_per_batch < 1 or steps_per_epoch < 1:
            raise InvalidInputError("quads_per_batch and steps_per_epoch must be >= 1")
        self.gen = generator
        self.q, self.steps = int(quads_per_batch), int(steps_per_epoch)
        self.seed, self.rank = int(seed), int(rank)
        self.set_epoch(0)

    @property
    def n_subjects(self) -> int:
        return len(self.gen.samples)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)
        self.quads = epoch_quadruplets(self.n_subjects, self.q * self.steps, self.seed,
                                       self.epoch, self.rank)

    def __len__(self) -> int:
        return self.steps

    def __getitem__(self, step: int) -> dict:
        if not 0 <= step < self.steps:
            raise IndexError(step)
        quads = self.quads[step * self.q:(step + 1) * self.q]
        skel, tissue = quadruplet_pairs(quads)
        x, m = self.gen.generate(skel, tissue)
        return {"x": torch.from_numpy(x), "m": torch.from_numpy(m.astype(np.float32)),
                "quads": torch.from_numpy(quads), "epoch": self.epoch, "step": int(step)}


def default_steps(n_train: int, quads_per_batch: int, world_size: int = 1) -> int:
    """Batches per epoch and rank covering the a^2 samples of the Cartesian product once."""
    return max(1, -(-n_train ** 2 // (4 * quads_per_batch * world_size)))


def make_dataset(population, template: Template, quads_per_batch: int,
                 steps_per_epoch: int | None = None, seed: int = 0, rank: int = 0,
                 world_size: int = 1, cache_dir=None) -> QuadrupletDataset:
    """Dataset on the train split of ``population``. Default epoch length: the a^2 samples of
    the Cartesian product of the a training subjects, shared among ``world_size`` ranks."""
    train = population.split("train")
    if len(train) < 2:
        raise InvalidInputError(f"training needs at least 2 train-split subjects, "
                                f"got {len(train)}")
    x, m = subject_arrays(train, template)
    if steps_per_epoch is None:
        steps_per_epoch = default_steps(len(train), quads_per_batch, world_size)
    gen = SampleGenerator(x, m, template, population_hash(train, template), cache_dir)
    return QuadrupletDataset(gen, quads_per_batch, steps_per_epoch, seed, rank)
