"""Benchmarks of batch work on Dask (issue 18).

Targets: the 6000-section experiment on the default local cluster no slower than ``--jobs 2``,
and as fast as on an existing cluster of two local workers; a batch of 500 BRDF files with 2
workers in <= 1.1 x (the sum of the single estimates) / 2; the overhead per task, and from it a
projection of sections per second against the number of workers (1, 2, 16, 64).

Run (other work shares the cores: run it niced, once, and read the load it prints):
    nice -n 10 .venv/bin/python benchmarks/batch.py [--sections 6000] [--files 500]
"""

from __future__ import annotations

import argparse
import contextlib
import io
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from app.batch.sections import chunk_size  # noqa: E402
from app.cli import main  # noqa: E402
from tests.batch import cluster  # noqa: E402


def load() -> str:
    return "load {:.2f} {:.2f} {:.2f}".format(*os.getloadavg())


def experiment(
    sections: int, extra: list[str], address: str | None = None
) -> tuple[float, list[str]]:
    """One ``microbrdf experiment`` as its own process: (its wall time, its table). Its CPU
    is its own and its children's (pool processes, a local cluster's), and with ``address``
    that of the existing cluster's workers."""
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    env.pop("DASK_SCHEDULER_ADDRESS", None)
    cmd = [sys.executable, "-m", "app.cli", "experiment", "--sections", str(sections),
           "--seed", "0", *extra]  # fmt: skip
    t, c0 = time.perf_counter(), _children_cpu()
    w0 = cluster_cpu(address)[0] if address else 0.0
    out = subprocess.run(cmd, env=env, cwd=ROOT, capture_output=True, text=True, check=True)
    wall = time.perf_counter() - t
    cpu = _children_cpu() - c0 + (cluster_cpu(address)[0] - w0 if address else 0.0)
    lines = [ln for ln in out.stdout.splitlines() if ln.strip()]
    m = re.match(r"time ([\d.]+) s", lines[-1])
    print(f"  {' '.join(extra) or '--jobs 1':34s} {lines[-1]}  (process {wall:.1f} s, CPU "
          f"{cpu:.1f} s with its workers; {load()})")  # fmt: skip
    return (float(m.group(1)) if m else wall), lines[:-1]


def _children_cpu() -> float:
    import resource

    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def _noop(x):
    return x


def overhead_per_task(address: str, n: int = 2000) -> float:
    """Seconds per no-op task through the scheduler (submit, run, result) on the cluster."""
    from distributed import Client

    with Client(address, timeout=30) as client:
        client.gather(client.map(_noop, range(50), pure=False))  # connections up
        t = time.perf_counter()
        client.gather(client.map(_noop, range(n), pure=False))
        return (time.perf_counter() - t) / n


def brdf_files(folder: Path, n: int, step: float = 2.0) -> list[Path]:
    from estimation.csvio import write_brdf
    from estimation.experiment import GeneratorSettings, random_section
    from estimation.forward import visible_measure
    from estimation.grid import grid_angles

    rng = np.random.default_rng(5)
    paths = []
    for k in range(n):
        p = random_section(rng, step, GeneratorSettings(n_min=3, n_max=6))
        path = folder / f"b{k:04d}.csv"
        write_brdf(path, grid_angles(step), visible_measure(p, step))
        paths.append(path)
    return paths


def single_estimates(paths: list[Path], out: Path) -> tuple[float, float]:
    """The sum of the single estimates' (wall, CPU) times (in this process, kernels warm)."""
    total = cpu = 0.0
    with contextlib.redirect_stdout(io.StringIO()):
        main(["estimate", str(paths[0]), "--out", str(out / "warm.csv")])
        for p in paths:
            t, c = time.perf_counter(), time.process_time()
            assert main(["estimate", str(p), "--out", str(out / "one.csv"),
                         "--report", str(out / "one.json")]) == 0  # fmt: skip
            total += time.perf_counter() - t
            cpu += time.process_time() - c
    return total, cpu


def _warm_process() -> None:
    from app.batch.cluster import warm_kernels
    from common.blas import pin_blas

    pin_blas()
    warm_kernels()


def pool_batch(paths: list[Path], workers: int = 2) -> tuple[float, float]:
    """The yardstick without Dask: the batch's own task (``run_estimate`` on each file's bytes)
    in a plain process pool of ``workers``, warm: (wall, the pool's CPU) seconds."""
    from concurrent.futures import ProcessPoolExecutor

    from app.batch.tasks import EstimateTask, run_estimate

    tasks = [EstimateTask(p.stem, str(p), p.name, p.read_bytes(), ()) for p in paths]
    with ProcessPoolExecutor(workers, initializer=_warm_process) as pool:
        list(pool.map(run_estimate, tasks[:workers]))  # every process up and warm
        c0 = sum(pool.map(_cpu_after, [0.05] * workers))
        t = time.perf_counter()
        results = list(pool.map(run_estimate, tasks))
        wall = time.perf_counter() - t
        c1 = sum(pool.map(_cpu_after, [0.05] * workers))
    assert all(r.status == 0 for r in results)
    return wall, c1 - c0


def _cpu_after(pause: float) -> float:
    time.sleep(pause)  # so each worker of the pool takes one of these
    return _cpu()


def _cpu() -> float:
    import resource

    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def cluster_cpu(address: str) -> tuple[float, float]:
    """CPU seconds so far of the workers (summed) and of the scheduler."""
    from distributed import Client

    with Client(address, timeout=30) as client:
        return sum(client.run(_cpu).values()), client.run_on_scheduler(_cpu)


def batch(paths_dir: Path, out: Path, scheduler: list[str]) -> float:
    t = time.perf_counter()
    with contextlib.redirect_stdout(io.StringIO()):
        status = main(["batch", "estimate", str(paths_dir), "--out", str(out), "--no-progress",
                       *scheduler])  # fmt: skip
    assert status == 0
    return time.perf_counter() - t


def projection(c: float, o: float, sections: int) -> None:
    """Sections/s against workers W: each task (k sections) costs k·c + o on a worker and o on
    the one scheduler, so rate = min(W·k / (k·c + o), k / o), with k the chunk size used."""
    print(f"  projection (c = {1e3 * c:.1f} ms/section on a worker, o = {1e3 * o:.2f} ms/task):")
    for w in (1, 2, 16, 64):
        k = chunk_size(sections, w)
        rate = min(w * k / (k * c + o), k / o)
        one = min(w / (c + o), 1 / o)
        print(
            f"    {w:3d} workers: chunk {k:2d} -> {rate:7.0f} sections/s "
            f"({sections / rate:6.1f} s for {sections}); one section a task: {one:6.0f}/s"
        )


def run() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--sections", type=int, default=6000)
    ap.add_argument("--files", type=int, default=500)
    ap.add_argument("--skip-experiment", action="store_true")
    ap.add_argument("--skip-batch", action="store_true")
    args = ap.parse_args()
    print(f"{os.cpu_count()} cores, nice {os.nice(0)}, {load()}")
    with tempfile.TemporaryDirectory(prefix="bench-batch-") as d:
        tmp = Path(d)
        address, procs = cluster.up(tmp / "cluster", workers=2)
        try:
            print(f"existing cluster: {address} (dask scheduler + 2 dask worker --nthreads 1)")
            o = overhead_per_task(address)
            print(f"overhead per task (no-op, submit to result, 2 workers): {1e3 * o:.2f} ms")
            c = None
            if not args.skip_experiment:
                print(f"experiment, {args.sections} sections:")
                t_jobs, table = experiment(args.sections, ["--jobs", "2"])
                t_local, t1 = experiment(args.sections, ["--scheduler", "local"])
                t_cl, t2 = experiment(args.sections, ["--scheduler", address], address)
                print(f"  tables identical: {t1 == table and t2 == table}; local cluster / "
                      f"--jobs 2 = {t_local / t_jobs:.3f}; existing cluster / --jobs 2 = "
                      f"{t_cl / t_jobs:.3f}")  # fmt: skip
                c = 2 * t_cl / args.sections
                if t1 != table or t2 != table:
                    for name, other in (("local cluster", t1), ("existing cluster", t2)):
                        diff = [f"{a} | {b}" for a, b in zip(table, other, strict=False) if a != b]
                        print(f"  --jobs 2 | {name}:", *diff, sep="\n    ")
            if args.skip_batch:
                projection(c or 0.02, o, args.sections)
                return 0
            print(f"batch of {args.files} BRDF files (2° grid, 3-6 facets):")
            (tmp / "in").mkdir()
            paths = brdf_files(tmp / "in", args.files)
            (tmp / "single").mkdir()
            total, cpu = single_estimates(paths, tmp / "single")
            print(f"  sum of the single estimates (in-process, warm): {total:.2f} s "
                  f"(CPU {cpu:.2f} s); /2 = {total / 2:.2f} s ({load()})")  # fmt: skip
            t_p, c_p = pool_batch(paths)
            print(f"  the same 500 in a plain process pool of 2 (no Dask, the same task): "
                  f"{t_p:.2f} s = {t_p / (total / 2):.3f} x (sum/2); CPU {c_p:.2f} s = "
                  f"{c_p / cpu:.3f} x the singles' CPU ({load()})")  # fmt: skip
            (tmp / "warm").mkdir()
            for p in paths[:4]:
                (tmp / "warm" / p.name).write_bytes(p.read_bytes())
            batch(tmp / "warm", tmp / "out0", ["--scheduler", address])  # workers warm
            w0, s0 = cluster_cpu(address)
            c0 = time.process_time()
            t_b = batch(tmp / "in", tmp / "out1", ["--scheduler", address])
            c_client = time.process_time() - c0
            w1, s1 = cluster_cpu(address)
            print(f"  batch on the existing 2-worker cluster: {t_b:.2f} s = "
                  f"{t_b / (total / 2):.3f} x (sum/2) ({load()})")  # fmt: skip
            print(f"    CPU: workers {w1 - w0:.2f} s (= {(w1 - w0) / cpu:.3f} x the singles' "
                  f"CPU), scheduler {s1 - s0:.2f} s, client {c_client:.2f} s")  # fmt: skip
            t_r = batch(tmp / "in", tmp / "out1", ["--scheduler", address])
            print(f"  rerun (every input unchanged, skipped): {t_r:.2f} s")
            t_l = batch(tmp / "in", tmp / "out2", ["--workers", "2"])
            ratio = t_l / (total / 2)
            print(
                "  batch on the default local cluster (2 workers, start and stop included): "
                f"{t_l:.2f} s = {ratio:.3f} x (sum/2) ({load()})"
            )
            if c is None:
                c = total / args.files
            projection(c, o, args.sections)
        finally:
            cluster.stop(procs[::-1])
    return 0


if __name__ == "__main__":
    sys.exit(run())
