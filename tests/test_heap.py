"""The heap setting (tailorme.heap): freed large blocks are reused, not faulted in again."""

import subprocess
import sys

import pytest

PROBE = """
import resource, sys
import numpy as np
from tailorme import heap
applied = heap.keep_freed() if sys.argv[1] == "keep" else False
np.ones(5_000_000)  # 40 MB, as a decoder activation: allocated, touched, freed
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(5):
    np.ones(5_000_000)
faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before
heap.release()
print(applied, faults)
"""


def probe(mode: str, env=None) -> tuple[str, int]:
    import os

    # numpy's huge-page advice off: 4 KiB pages, so the fault count does not depend on THP
    env = {**os.environ, "NUMPY_MADVISE_HUGEPAGE": "0", **(env or {})}
    out = subprocess.run([sys.executable, "-c", PROBE, mode], capture_output=True, text=True,
                         check=True, env=env).stdout.split()
    return out[0], int(out[1])


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc malloc")
def test_keep_freed_reuses_large_blocks():
    applied, kept = probe("keep")
    _, default = probe("default")
    assert applied == "True"
    # glibc's default maps each 40 MB block afresh: 10k faults per allocation; kept, the
    # block is reused and hardly faults at all
    assert default > 20_000 and kept < default / 10, (kept, default)
    assert probe("keep", {"TAILORME_KEEP_HEAP": "0"})[0] == "False"
