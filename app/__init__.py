"""lidar-reloc: camera relocalization in LiDAR intensity maps.

Importing the package puts the BLAS libraries on one thread per call unless the operator chose a count
(OPENBLAS_NUM_THREADS, MKL_NUM_THREADS, OMP_NUM_THREADS): NumPy's OpenBLAS ran the small products of a
render (3 x 3 by 3 x N) on both cores and spin-waited between them, ~100 ms of CPU per panorama for no
gain (docs/results.md). Parallel work comes from requests, ingest workers and onnxruntime instead.
"""

import os

_BLAS_THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "OMP_NUM_THREADS")

if not any(name in os.environ for name in _BLAS_THREAD_VARIABLES):
    os.environ["OPENBLAS_NUM_THREADS"] = "1"  # libraries loaded from here on, and child processes
    os.environ["MKL_NUM_THREADS"] = "1"
    import numpy  # noqa: F401  (loads its BLAS, so the limit below reaches it)
    from threadpoolctl import threadpool_limits

    threadpool_limits(limits=1, user_api="blas")  # libraries loaded before the package
