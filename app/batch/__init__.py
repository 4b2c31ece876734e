"""Batch work on a Dask cluster (``microbrdf batch estimate``, ``experiment --scheduler``).

- :mod:`app.batch.cluster`: the client — a ``LocalCluster`` started and stopped with the
  command, or an existing scheduler — and the worker plugin that warms the numba kernels once
  per worker process.
- :mod:`app.batch.inputs`: the inputs of a batch (files and folders), read into bytes.
- :mod:`app.batch.tasks`: what runs on a worker: ``microbrdf estimate`` in-process on the
  input's bytes, and chunks of the experiment's sections.
- :mod:`app.batch.runner`: the batch itself (content hashes, results, summary, progress).

Tasks carry file contents and arrays, never paths, so a worker needs only the package.
"""
