# dask configuration for microbrdf's workers: point DASK_CONFIG at this folder before
# `dask worker` (docs/batch.md). The same settings as the command's own local cluster
# (app/batch/cluster.py: NO_MALLOC_TRIM, QUIET_WORKERS); tests/batch/test_units.py checks it.
distributed:
  nanny:
    pre-spawn-environ:
      # dask's nannies start workers with MALLOC_TRIM_THRESHOLD_=65536 by default; setting it
      # switches off glibc's dynamic mmap threshold, so every large numpy array is mapped and
      # unmapped again, and the estimator ran 2.2x slower in a worker than in a plain process.
      # null: the variable is not set and glibc keeps its defaults.
      MALLOC_TRIM_THRESHOLD_: null
  worker:
    profile:
      enabled: false  # the statistical profiler samples each task's stack 100 times a second
    memory:
      monitor-interval: 1s  # 100 ms by default: each check takes the GIL from the task
  admin:
    tick:
      interval: 1s  # the event loop's health tick, 20 ms by default
    system-monitor:
      interval: 5s  # 500 ms by default
