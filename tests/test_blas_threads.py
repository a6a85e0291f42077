"""Importing the package puts NumPy's and SciPy's BLAS on one thread, unless the operator chose a count."""

import json
import os
import subprocess
import sys

PROBE = (
    "import app, numpy, scipy.linalg, threadpoolctl, json; "
    "print(json.dumps({i['filepath']: i['num_threads'] for i in threadpoolctl.threadpool_info() "
    "if i['user_api'] == 'blas' and i['threading_layer'] == 'pthreads'}))"
)


def _blas_threads(**variables: str) -> dict[str, int]:
    env = {
        k: v
        for k, v in os.environ.items()
        if k not in ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "OMP_NUM_THREADS")
    }
    env.update(variables)
    out = subprocess.run([sys.executable, "-c", PROBE], env=env, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_numpy_and_scipy_blas_run_one_thread_after_import():
    threads = _blas_threads()
    assert any("numpy" in path for path in threads), threads  # the library the renders' products use
    assert set(threads.values()) == {1}, threads


def test_an_operators_thread_count_is_left_alone():
    threads = _blas_threads(OPENBLAS_NUM_THREADS="2")
    numpy_blas = [n for path, n in threads.items() if "numpy" in path]
    assert numpy_blas == [min(2, os.cpu_count() or 1)], threads
