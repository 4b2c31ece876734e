"""The experiment's sections on a Dask cluster (``microbrdf experiment --scheduler``).

The sections go out in chunks (a task costs a few milliseconds of scheduling and transfer, a
section ~20 ms of compute), each chunk a list of the experiment's jobs — seeds and settings,
no arrays — and come back as their outcomes, in the order of the jobs, so the table is the one
the local run prints.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from app.batch.cluster import open_client, resolve_address, worker_count
from app.batch.tasks import run_sections

MAX_CHUNK = 32  # sections a task at most
CHUNKS_PER_WORKER = 8  # at least, so the last chunks balance across workers


def chunk_size(n_jobs: int, n_workers: int) -> int:
    """Sections a task: at most :data:`MAX_CHUNK`, and enough tasks to balance the workers."""
    return max(1, min(MAX_CHUNK, n_jobs // (CHUNKS_PER_WORKER * max(1, n_workers))))


def chunk_sizes(n_jobs: int, n_workers: int) -> list[int]:
    """The sizes of the tasks in the order they go out (they sum to ``n_jobs``): each
    :func:`chunk_size` of the sections still left, so the chunks shrink towards the end
    (guided self-scheduling). The last tasks are single sections, so a worker that runs out
    waits at most for one section of the other's, not for a chunk of 32 (a section takes
    ~20 ms, one in 150 its whole budget of seconds), for ~30 % more tasks than equal chunks."""
    sizes = []
    left = n_jobs
    while left > 0:
        k = chunk_size(left, n_workers)
        sizes.append(k)
        left -= k
    return sizes


def map_sections(
    jobs: list,
    scheduler: str | None,
    advance: Callable[[int], None] | None = None,
    chunk: int | None = None,
    n_workers: int | None = None,
) -> tuple[list, int]:
    """(outcomes in the order of ``jobs``, the number of workers). ``scheduler`` an address,
    or None / ``local`` for a local cluster; ``advance(k)`` is called as k sections finish."""
    from distributed import as_completed

    with open_client(resolve_address(scheduler), n_workers, commands=False) as client:
        n = worker_count(client)
        sizes = [chunk] * -(-len(jobs) // chunk) if chunk else chunk_sizes(len(jobs), n)
        starts = np.cumsum([0, *sizes])
        chunks = [jobs[a:b] for a, b in zip(starts[:-1], starts[1:], strict=True)]
        futures = client.map(run_sections, chunks, pure=False)
        where = {f.key: i for i, f in enumerate(futures)}
        out: list = [None] * len(chunks)
        for fut in as_completed(futures):
            i = where[fut.key]
            out[i] = fut.result()
            fut.release()
            if advance is not None:
                advance(len(out[i]))
        return [r for part in out for r in part], n
