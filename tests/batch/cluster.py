"""A real Dask cluster on 127.0.0.1 for the batch tests: ``dask scheduler`` and ``dask worker``
processes, started with bounded waits and stopped by their process ids.

Used by the tests' fixture (tests/batch/conftest.py), and by ``.ci/run``:

    python -m tests.batch.cluster up STATE_DIR     # prints the scheduler's address
    python -m tests.batch.cluster down STATE_DIR   # stops what ``up`` started

The tests then take the address from ``MICROBRDF_TEST_SCHEDULER``.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
ENV_ADDRESS = "MICROBRDF_TEST_SCHEDULER"


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH")) if p)
    env.pop("DASK_SCHEDULER_ADDRESS", None)
    # the worker's statistical profiler samples every task's stack 100 times a second: ~10 %
    # of a core that the estimates need (docs/benchmarks.md)
    env.setdefault("DASK_DISTRIBUTED__WORKER__PROFILE__ENABLED", "False")
    env.setdefault("DASK_CONFIG", str(ROOT / "config" / "dask"))  # glibc's malloc defaults
    return env


def _spawn(args: list[str], log: Path) -> subprocess.Popen:
    with open(log, "ab") as out:
        return subprocess.Popen(
            [sys.executable, "-m", "dask", *args],
            stdout=out,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            env=_env(),
            cwd=ROOT,
            start_new_session=True,
        )


def start_scheduler(state: Path, timeout_s: float = 30.0) -> tuple[subprocess.Popen, str]:
    """A scheduler on 127.0.0.1 (a free port); (process, address)."""
    state.mkdir(parents=True, exist_ok=True)
    info = state / "scheduler.json"
    info.unlink(missing_ok=True)
    proc = _spawn(
        # its HTTP server (health, metrics) too on loopback: ":8787", dask's default, is
        # every interface even with --no-dashboard (issue 27)
        ["scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
         "--dashboard-address", "127.0.0.1:0", "--scheduler-file", str(info)],
        state / "scheduler.log",
    )  # fmt: skip
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"dask scheduler exited: {(state / 'scheduler.log').read_text()}")
        try:
            return proc, json.loads(info.read_text())["address"]
        except (OSError, ValueError, KeyError):
            time.sleep(0.1)
    stop([proc])
    raise RuntimeError(f"dask scheduler did not start within {timeout_s:g} s")


def start_worker(address: str, state: Path, name: str, nanny: bool = True) -> subprocess.Popen:
    """One single-threaded worker process (``nanny=False``: no nanny restarts it if killed)."""
    args = ["worker", address, "--nthreads", "1", "--no-dashboard", "--name", name,
            "--host", "127.0.0.1", "--dashboard-address", "127.0.0.1:0"]  # fmt: skip
    if not nanny:
        args.append("--no-nanny")
    return _spawn(args, state / f"worker-{name}.log")


def wait_for_workers(address: str, n: int, timeout_s: float = 60.0) -> None:
    from distributed import Client

    with Client(address, timeout=timeout_s) as client:
        client.wait_for_workers(n, timeout=timeout_s)


def stop(procs: list[subprocess.Popen], timeout_s: float = 10.0) -> None:
    """Stop the processes (their sessions: a nanny's worker too), politely then by force."""
    for p in procs:
        if p.poll() is None:
            try:
                os.killpg(p.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
    for p in procs:
        try:
            p.wait(timeout_s)
        except subprocess.TimeoutExpired:
            try:
                os.killpg(p.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            p.wait(timeout_s)


def up(state: Path, workers: int = 2) -> tuple[str, list[subprocess.Popen]]:
    """A scheduler and ``workers`` workers, all connected; (address, processes)."""
    sched, address = start_scheduler(state)
    procs = [sched]
    try:
        procs += [start_worker(address, state, f"w{k}") for k in range(workers)]
        wait_for_workers(address, workers)
    except BaseException:
        stop(procs[::-1])
        raise
    return address, procs


def main(argv: list[str]) -> int:
    if len(argv) != 2 or argv[0] not in ("up", "down"):
        print("usage: python -m tests.batch.cluster up|down STATE_DIR", file=sys.stderr)
        return 2
    state = Path(argv[1])
    pids = state / "pids"
    if argv[0] == "up":
        address, procs = up(state)
        pids.write_text(" ".join(str(p.pid) for p in procs))
        print(address)
        return 0
    for pid in reversed(pids.read_text().split() if pids.exists() else []):
        try:
            os.killpg(int(pid), signal.SIGTERM)
        except ProcessLookupError:
            pass
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
