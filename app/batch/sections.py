"""The experiment's sections on a Dask cluster (``microbrdf experiment --scheduler``).

The sections go out in chunks (a task costs a few milliseconds of scheduling and transfer, a
section ~20 ms of compute), each chunk a list of the experiment's jobs — seeds and settings,
no arrays — and come back as their outcomes, in the order of the jobs, so the table is the one
the local run prints.
"""

from __future__ import annotations

from collections.abc import Callable

from app.batch.cluster import open_client, resolve_address, worker_count
from app.batch.tasks import run_sections

MAX_CHUNK = 32  # sections a task at most
CHUNKS_PER_WORKER = 8  # at least, so the last chunks balance across workers


def chunk_size(n_jobs: int, n_workers: int) -> int:
    """Sections a task: at most :data:`MAX_CHUNK`, and enough tasks to balance the workers."""
    return max(1, min(MAX_CHUNK, n_jobs // (CHUNKS_PER_WORKER * max(1, n_workers))))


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
        size = chunk or chunk_size(len(jobs), n)
        chunks = [jobs[i : i + size] for i in range(0, len(jobs), size)]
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
