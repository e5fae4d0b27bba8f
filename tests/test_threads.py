"""numpy's BLAS beside torch (tailorme.threads): one thread, unless the user chose."""

import json
import os
import subprocess
import sys

PROBE = """
import json, sys
import numpy as np
from threadpoolctl import threadpool_info
from tailorme.threads import one_blas_thread
applied = one_blas_thread() if sys.argv[1] == "call" else None
print(json.dumps([applied, [i["num_threads"] for i in threadpool_info()
                            if i["user_api"] == "blas"]]))
"""

CHOSEN = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "BLIS_NUM_THREADS")


def probe(call: bool = True, **env) -> tuple[bool, list[int]]:
    # a fresh process without the thread counts the test runner sets for its workers
    e = {k: v for k, v in os.environ.items() if k not in CHOSEN + ("TAILORME_BLAS_THREADS",)}
    out = subprocess.run([sys.executable, "-c", PROBE, "call" if call else "no"],
                         capture_output=True, text=True,
                         check=True, env={**e, **env}).stdout
    applied, threads = json.loads(out.strip().splitlines()[-1])
    return applied, threads


def test_one_blas_thread_unless_the_user_chose():
    _, untouched = probe(call=False)
    applied, threads = probe()
    assert applied and threads and set(threads) == {1}
    assert probe(TAILORME_BLAS_THREADS="0") == (False, untouched)
    # the user's count stands (OpenBLAS caps it at the cores)
    assert probe(OPENBLAS_NUM_THREADS=str(max(untouched))) == (False, untouched)
