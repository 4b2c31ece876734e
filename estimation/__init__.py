"""The science of microbrdf as pure functions on arrays (no Qt, no devices, no files but CSV).

Cross-section geometry, exact visibility, the forward model (visible measure V, its parts of the
paper's eq. 8, the flatland BRDF, Fresnel), and the estimator.
"""

import os as _os

# The estimator's linear algebra is small (least squares on 10–300 parameters, dot products of
# ~30k): OpenBLAS's threads only add wake-up latency, and on a loaded 2-core machine one
# np.linalg.norm of 30k values took 2–8 ms instead of 5 µs (docs/benchmarks.md). One thread,
# for this process and (through the environment) the processes it starts. (Not OMP_NUM_THREADS:
# numba's parallel loops may use OpenMP.)
for _var in ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    _os.environ.setdefault(_var, "1")

from threadpoolctl import threadpool_limits as _threadpool_limits  # noqa: E402

_threadpool_limits(limits=1, user_api="blas")
