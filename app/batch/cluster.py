"""The Dask client of a batch: a local cluster by default, or an existing scheduler.

With no address (no ``--scheduler`` and no ``DASK_SCHEDULER_ADDRESS``) a ``LocalCluster`` with
one single-threaded worker process per core is started and stopped with the command. With an
address (``tcp://host:8786``) the client connects to a cluster started elsewhere with
``dask scheduler`` and ``dask worker``. Either way the :class:`WarmNumba` plugin compiles (or
loads from numba's cache) the estimator's kernels once in each worker process, including
workers that join later, so no task pays for it.
"""

from __future__ import annotations

import contextlib
import gc
import io
import logging
import os
from collections.abc import Iterator

from distributed.diagnostics.plugin import WorkerPlugin

from common.errors import InputError

SCHEDULER_ENV = "DASK_SCHEDULER_ADDRESS"
LOCAL = "local"
LOOPBACK = "127.0.0.1"  # every socket a local cluster opens listens here only
CONNECT_TIMEOUT_S = 10.0  # how long to try an existing scheduler before saying it is not there

#: dask's nannies start workers with MALLOC_TRIM_THRESHOLD_=65536, which makes glibc give memory
#: back to the system after nearly every large free: the estimator's array work then ran 2.2×
#: slower in a worker than in a plain process (3.3 s against 7.4 s of CPU for the same 60
#: sections, docs/benchmarks.md): setting the variable at all switches off glibc's dynamic mmap
#: threshold. Workers of our local clusters keep glibc's default; workers started by hand get
#: the same from config/dask/ (``DASK_CONFIG``, docs/batch.md).
NO_MALLOC_TRIM = {"distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None}

#: a worker's own periodic work, made rarer: its event loop's health tick (every 20 ms by
#: default), its and the nanny's memory checks (100 ms) and its system monitor (500 ms) each take
#: the GIL from the task's thread. A task here is seconds of compute, its memory small: a check
#: a second is enough (docs/benchmarks.md: 3000 sections, A/B against dask's defaults).
QUIET_WORKERS = {
    "distributed.admin.tick.interval": "1s",
    "distributed.worker.memory.monitor-interval": "1s",
    "distributed.admin.system-monitor.interval": "5s",
    # the workers' statistical profiler samples each task's stack 100 times a second
    "distributed.worker.profile.enabled": False,
}

_warmed = False  # per worker process: the kernels are warm
_commands = False  # per worker process: every command module imported
warm_runs = 0  # how many times this process ran the warm-up (1 on a worker, whatever its tasks)


def resolve_address(arg: str | None) -> str | None:
    """The scheduler to use: ``arg``, else ``$DASK_SCHEDULER_ADDRESS``; None (or ``local``)
    means a local cluster. A malformed address is an :class:`InputError` naming where it
    came from."""
    address = arg if arg else os.environ.get(SCHEDULER_ENV, "").strip() or None
    if address is None or address == LOCAL:
        return None
    return check_address(address, "--scheduler" if arg else f"${SCHEDULER_ENV}")


def check_address(address: str, where: str = "--scheduler") -> str:
    """``address`` if it is ``local`` or a scheduler address dask can dial
    (``tcp://host:8786``, ``host:8786``); else one InputError line."""
    if address == LOCAL:
        return address
    from distributed.comm.addressing import parse_address, parse_host_port

    try:
        scheme, loc = parse_address(address, strict=False)
        if scheme in ("tcp", "tls", "ws", "wss"):
            host, port = parse_host_port(loc)
            if not host or not 0 < int(port) < 65536:
                raise ValueError("needs HOST:PORT")
    except (ValueError, TypeError) as exc:
        raise InputError(
            f"{where} {address}: not a scheduler address ({exc}); give tcp://HOST:PORT or local"
        ) from None
    return address


def warm_kernels(commands: bool = True) -> bool:
    """Run :mod:`estimation.warmup` once in this process (quietly); True if it ran now.
    ``commands``: also import every command module (``batch estimate``'s tasks run the command
    line; the experiment's sections need only the estimator: 0.9 s less at a cluster's start)."""
    global _warmed, warm_runs, _commands
    if commands and not _commands:
        import app.cli

        app.cli.build_parser()  # imports every command module, so the first task does not
        _commands = True
    if _warmed:
        return False
    from estimation.warmup import main

    with contextlib.redirect_stdout(io.StringIO()):
        main()
    _warmed = True
    warm_runs += 1
    return True


class WarmNumba(WorkerPlugin):
    """Warm the estimator's numba kernels on every worker, once per worker process."""

    name = "microbrdf-warm-numba"

    def __init__(self, commands: bool = True) -> None:
        self.commands = commands  # import the command modules too (warm_kernels)

    def setup(self, worker) -> None:  # noqa: D102 - WorkerPlugin API
        # a worker process is an entry point too: one BLAS thread, as the CLI has
        # (common/blas.py), so a task's estimate is the CLI's estimate
        from common.blas import pin_blas

        pin_blas()
        warm_kernels(self.commands)
        # the worker's own ~175k objects (dask, tornado, the kernels) out of the cyclic
        # collector's reach: a full collection then walks only what the tasks made
        # (1200 sections on the local cluster: wall 0.90x, 0.88-1.00x in 3 pairs)
        gc.freeze()


def local_workers(n_workers: int | None = None) -> int:
    """Worker processes of a local cluster: ``n_workers``, else one per core."""
    return n_workers or os.cpu_count() or 1


@contextlib.contextmanager
def open_client(
    address: str | None,
    n_workers: int | None = None,
    timeout_s: float | None = None,
    commands: bool = True,
    dashboard: bool = False,
) -> Iterator:
    """A connected ``distributed.Client`` with warm workers (closed, and a local cluster
    stopped, on exit). ``address`` None starts a local cluster of ``n_workers`` processes
    (default: one per core). ``commands``: the workers import the command line too (for
    ``batch estimate``'s tasks). ``dashboard``: a local cluster serves Dask's dashboard pages
    (off by default). Every socket of a local cluster listens on 127.0.0.1 only (issue 27):
    the scheduler, the nannies, the workers and the scheduler's HTTP server (health and
    metrics, and the dashboard when asked for). An unreachable scheduler is an
    :class:`InputError`."""
    import dask
    from distributed import Client, LocalCluster

    if address is None:
        n = local_workers(n_workers)
        with (
            # the nannies pass this on to their workers
            dask.config.set({**QUIET_WORKERS, **NO_MALLOC_TRIM}),
            LocalCluster(
                n_workers=n,
                threads_per_worker=1,
                processes=True,
                host=LOOPBACK,
                # the scheduler serves HTTP (health, metrics) even without a dashboard: on
                # loopback (":0" would be every interface, and showed the cluster's addresses
                # and memory to the network), on a free port, not 8787, which another cluster
                # may hold; the dashboard's pages only when asked for
                dashboard_address=f"{LOOPBACK}:0",
                scheduler_kwargs={"dashboard": bool(dashboard)},
                worker_dashboard_address=None,
                silence_logs=logging.ERROR,
            ) as cluster,
            Client(cluster) as client,
        ):
            client.register_plugin(WarmNumba(commands))
            yield client
        return
    try:
        client = Client(address, timeout=timeout_s or CONNECT_TIMEOUT_S)
    except (OSError, TimeoutError, ValueError, TypeError) as exc:
        raise InputError(f"--scheduler {address}: cannot connect ({exc})") from None
    try:
        client.register_plugin(WarmNumba(commands))
        yield client
    finally:
        client.close()


def worker_count(client) -> int:
    """The number of workers the scheduler knows now."""
    return len(client.scheduler_info(n_workers=-1).get("workers", {}))
