# dask configuration for microbrdf's workers: point DASK_CONFIG at this folder before
# `dask worker` (docs/batch.md). dask's nannies start workers with MALLOC_TRIM_THRESHOLD_=65536
# by default; setting it switches off glibc's dynamic mmap threshold, so every large numpy array
# is mapped and unmapped again, and the estimator ran 2.2x slower in a worker than in a plain
# process. null: the variable is not set and glibc keeps its defaults.
distributed:
  nanny:
    pre-spawn-environ:
      MALLOC_TRIM_THRESHOLD_: null
  worker:
    profile:
      enabled: false
