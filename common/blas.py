"""The BLAS thread pin, called by the entry points (``app/cli.py``, the GUI, the estimator's
worker process, benchmarks, the test suite) — never as a side effect of an import.

The estimator's linear algebra is small (least squares on 10–300 parameters, dot products of
~30k): OpenBLAS's threads only add wake-up latency, and on a loaded 2-core machine one
``np.linalg.norm`` of 30k values took 2–8 ms instead of 5 µs (docs/benchmarks.md). One thread, for
this process and (through the environment) the processes it starts. (Not OMP_NUM_THREADS: numba's
parallel loops may use OpenMP.)
"""

from __future__ import annotations

import os

_VARS = ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def pin_blas(threads: int = 1) -> None:
    """One BLAS thread (unless the environment already says how many): the variables for BLAS
    libraries not loaded yet and for child processes, threadpoolctl for a loaded one."""
    for var in _VARS:
        os.environ.setdefault(var, str(threads))
    from threadpoolctl import threadpool_limits

    threadpool_limits(limits=int(os.environ[_VARS[0]]), user_api="blas")
