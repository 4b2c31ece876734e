"""``microbrdf batch estimate`` and ``experiment --scheduler`` on a real Dask cluster
(tests/batch/conftest.py: a ``dask scheduler`` and two ``dask worker`` processes)."""

from __future__ import annotations

import csv
import json
import os
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from app.cli import main
from estimation.csvio import write_brdf
from estimation.experiment import GeneratorSettings, random_section
from estimation.forward import visible_measure
from estimation.grid import grid_angles
from tests.batch import cluster
from tests.test_cli_structure import write_planes

OPTIONS = ["--time-budget", "30"]  # generous: every input here is solved well within it


def brdf_inputs(folder: Path, n: int, step: float = 2.0, seed: int = 1) -> list[Path]:
    """``n`` BRDF CSVs (V of random 3-4 facet sections) in ``folder``."""
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        p = random_section(rng, step, GeneratorSettings(n_min=3, n_max=4))
        path = folder / f"s{k:02d}.csv"
        write_brdf(path, grid_angles(step), visible_measure(p, step))
        out.append(path)
    return out


WALL_CLOCK_KEYS = {"timings"}  # a report's wall-clock times (docs/estimator.md §10)


def without_timings(obj):
    """A report without its wall-clock times (the one part two runs never share)."""
    if isinstance(obj, dict):
        return {k: without_timings(v) for k, v in obj.items() if k not in WALL_CLOCK_KEYS}
    if isinstance(obj, list):
        return [without_timings(v) for v in obj]
    return obj


def single(path: Path, out: Path, options=OPTIONS) -> tuple[bytes, dict]:
    """A single ``microbrdf estimate`` of ``path``: (the output's bytes, the report)."""
    rep = out.with_suffix(".json")
    assert main(["estimate", str(path), "--out", str(out), "--report", str(rep), *options]) == 0
    return out.read_bytes(), json.loads(rep.read_text())


def batch_argv(inputs, out: Path, scheduler: str | None = None) -> list[str]:
    """``batch estimate INPUTS --out OUT`` on ``scheduler`` (None: the default local cluster)."""
    where = [] if scheduler is None else ["--scheduler", scheduler]
    return ["batch", "estimate", *map(str, inputs), "--out", str(out), *where, "--no-progress",
            *OPTIONS]  # fmt: skip


def summary(out_dir: Path) -> dict[str, dict]:
    with open(out_dir / "summary.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    doc = json.loads((out_dir / "summary.json").read_text())
    assert [r["input"] for r in doc["inputs"]] == [r["input"] for r in rows]
    return {r["name"]: r for r in rows}


def assert_same_as_single(path: Path, result: Path, tmp: Path) -> None:
    data, report = single(path, tmp / f"single-{result.stem}{result.suffix}")
    assert result.read_bytes() == data, f"{result.name} differs from a single estimate"
    batch_report = json.loads(result.with_suffix(".report.json").read_text())
    assert without_timings(batch_report) == without_timings(report)


@pytest.fixture(scope="module")
def session_file(tmp_path_factory):
    """A one-plane session at 10° acquired on the simulated instrument."""
    tmp = tmp_path_factory.mktemp("session")
    old = os.environ.get("MICROBRDF_DATA_DIR")
    os.environ["MICROBRDF_DATA_DIR"] = str(tmp / "data")
    try:
        path = tmp / "sample.h5"
        from tests.app.test_acquire_cli import QUICK_SAMPLE_3  # a quick estimate at 10 deg

        args = ["acquire", "--simulated", "--step-deg", "10", "--sample", str(QUICK_SAMPLE_3),
                "--out", str(path), "--no-progress"]  # fmt: skip
        assert main(args) == 0
    finally:
        if old is None:
            os.environ.pop("MICROBRDF_DATA_DIR", None)
        else:
            os.environ["MICROBRDF_DATA_DIR"] = old
    return path


def test_batch_on_a_cluster_gives_the_bytes_of_single_estimates(
    dask_scheduler, tmp_path, session_file
):
    inputs = brdf_inputs(tmp_path / "in", 4)
    (tmp_path / "planes").mkdir()
    planes = write_planes(tmp_path / "planes" / "planes.csv", [60.0, 120.0])
    out = tmp_path / "out"
    argv = batch_argv([tmp_path / "in", planes, session_file], out, dask_scheduler)
    assert main(argv) == 0
    rows = summary(out)
    assert set(rows) == {"s00", "s01", "s02", "s03", "planes", "sample"}
    assert all(r["status"] == "ok" and r["error"] == "" for r in rows.values())
    assert rows["planes"]["output"] == "planes.ply" and rows["planes"]["planes"] == "2"
    assert {r["worker"] for r in rows.values()} <= set(_workers(dask_scheduler))
    assert set(_warm_runs(dask_scheduler).values()) == {1}, "each worker warmed once"
    for path in [*inputs, session_file]:
        assert_same_as_single(path, out / f"{path.stem}.csv", tmp_path)
        assert int(rows[path.stem]["facets"]) >= 3
    assert_same_as_single(planes, out / "planes.ply", tmp_path)


def _workers(address: str) -> list[str]:
    from distributed import Client

    with Client(address, timeout=30) as c:
        return list(c.scheduler_info(n_workers=-1)["workers"])


def _warm_runs(address: str) -> dict[str, int]:
    """How many times each worker process ran the kernels' warm-up."""
    from distributed import Client

    def warmed() -> int:
        from app.batch import cluster as c

        return c.warm_runs

    with Client(address, timeout=30) as c:
        return c.run(warmed)


def test_a_rerun_skips_what_is_done_for_the_same_content_and_options(
    dask_scheduler, tmp_path, capsys
):
    inputs = brdf_inputs(tmp_path / "in", 3)
    out = tmp_path / "out"
    argv = batch_argv(inputs, out, dask_scheduler)
    assert main(argv) == 0
    first = {p.name: p.read_bytes() for p in out.glob("s*.csv")}
    assert main(argv) == 0
    assert {r["status"] for r in summary(out).values()} == {"skipped"}
    assert "0 estimated, 3 unchanged" in capsys.readouterr().out
    # new content for one input: only that one runs again
    brdf_inputs(tmp_path / "other", 1, seed=7)[0].replace(inputs[1])
    assert main(argv) == 0
    rows = summary(out)
    assert [rows[p.stem]["status"] for p in inputs] == ["skipped", "ok", "skipped"]
    assert (out / "s00.csv").read_bytes() == first["s00.csv"]
    assert_same_as_single(inputs[1], out / "s01.csv", tmp_path)
    # other options: everything runs again
    assert main([*argv, "--no-refine"]) == 0
    assert {r["status"] for r in summary(out).values()} == {"ok"}
    assert set(_warm_runs(dask_scheduler).values()) == {1}  # once a worker, not per task/batch


@pytest.mark.parametrize("chunked", [False, True], ids=["one-a-task", "several-a-task"])
def test_bad_inputs_give_one_line_each_and_lose_no_result(
    dask_scheduler, tmp_path, capsys, monkeypatch, chunked
):
    """Also with several inputs a task (app.batch.runner.task_groups; forced here, as a
    larger batch has them): a bad input fails alone, its task's good inputs are the bytes of
    their single estimates."""
    from app.batch import runner

    groups: list[list[int]] = []
    real = runner.task_groups

    def recorded(*a, **k):
        groups.extend(real(*a, **k))
        return groups

    monkeypatch.setattr(runner, "task_groups", recorded)
    if chunked:
        monkeypatch.setattr(runner, "TASKS_PER_WORKER", 1)
    good = brdf_inputs(tmp_path / "in", 2)
    empty = tmp_path / "bad" / "empty.csv"
    empty.parent.mkdir()
    empty.write_text("")
    text = tmp_path / "bad" / "text.csv"
    text.write_text("phi_i_deg,phi_r_deg,value\n10,20,abc\n")
    (tmp_path / "nothing").mkdir()
    missing = tmp_path / "missing.csv"
    out = tmp_path / "out"
    bad = [empty, text, missing, tmp_path / "nothing"]
    argv = batch_argv([good[0], *bad, good[1]], out, dask_scheduler)
    capsys.readouterr()
    assert main(argv) == 2
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    rows = summary(out)
    failed = {k: r for k, r in rows.items() if r["status"] == "failed"}
    assert set(failed) == {"empty", "text", "missing", "nothing"}
    assert len(err) == 4  # one line a bad input
    for name, r in failed.items():
        assert r["input"] in r["error"], r["error"]  # names the file
        assert sum(r["input"] in ln for ln in err) >= 1
        assert not list(out.glob(f"{name}.*")), "a failed input leaves no result file"
    assert "empty" in failed["empty"]["error"]
    assert "line 2" in failed["text"]["error"]
    for path in good:
        assert rows[path.stem]["status"] == "ok"
        assert_same_as_single(path, out / f"{path.stem}.csv", tmp_path)
    assert max(len(g) for g in groups) == (2 if chunked else 1), groups


def _poisoned(tasks):
    """The batch's task, failing as a whole when it carries the input named ``poison`` (as a
    task whose input kills its worker fails): runs on the cluster's workers."""
    from app.batch.tasks import run_estimates

    if any(t.name == "poison" for t in tasks):
        raise RuntimeError("poison")
    return run_estimates(tasks)


def test_a_shared_task_that_fails_is_split_so_only_its_culprit_fails(
    dask_scheduler, tmp_path, monkeypatch
):
    from app.batch import runner

    monkeypatch.setattr(runner, "run_estimates", _poisoned)
    monkeypatch.setattr(runner, "TASKS_PER_WORKER", 1)  # 6 files, 2 workers: 3 a task
    good = brdf_inputs(tmp_path / "in", 5)
    (tmp_path / "in" / "poison.csv").write_bytes(good[1].read_bytes())
    out = tmp_path / "out"
    assert main(batch_argv([tmp_path / "in"], out, dask_scheduler)) == 2
    rows = summary(out)
    assert rows["poison"]["status"] == "failed"
    assert "the task failed (RuntimeError: poison)" in rows["poison"]["error"]
    assert {k for k, r in rows.items() if r["status"] == "ok"} == {p.stem for p in good}
    for path in good[:2]:  # the poison's task-mates among them
        assert_same_as_single(path, out / f"{path.stem}.csv", tmp_path)


def test_killing_a_worker_mid_batch_loses_no_result(dask_scheduler, tmp_path):
    """A third worker (no nanny) joins; once it holds tasks it is killed: they run elsewhere."""
    from distributed import Client

    inputs = brdf_inputs(tmp_path / "in", 8, step=1.0)
    state = tmp_path / "victim"
    state.mkdir()
    victim = cluster.start_worker(dask_scheduler, state, "victim", nanny=False)
    try:
        with Client(dask_scheduler, timeout=30) as client:
            before = len(client.scheduler_info(n_workers=-1)["workers"])
            client.wait_for_workers(before + 1, timeout=30)
            addr = next(
                a
                for a, w in client.scheduler_info(n_workers=-1)["workers"].items()
                if w.get("name") == "victim"
            )
            out = tmp_path / "out"
            argv = batch_argv(inputs, out, dask_scheduler)
            status = []
            run = threading.Thread(target=lambda: status.append(main(argv)))
            run.start()
            deadline = time.monotonic() + 30
            while time.monotonic() < deadline and not client.processing(workers=[addr]).get(addr):
                time.sleep(0.01)
            held = len(client.processing(workers=[addr]).get(addr, ()))
            victim.kill()
            victim.wait(10)
            run.join(60)
        assert not run.is_alive() and status == [0]
        assert held >= 1, "the victim never got a task"
    finally:
        cluster.stop([victim])
    rows = summary(out)
    assert all(r["status"] == "ok" for r in rows.values())
    for path in inputs:
        assert_same_as_single(path, out / f"{path.stem}.csv", tmp_path)


def test_the_experiment_on_a_cluster_prints_the_local_table(dask_scheduler, capsys):
    base = ["experiment", "--sections", "20", "--seed", "0", "--time-budget", "30"]

    def table(extra):
        assert main([*base, *extra]) == 0
        lines = [ln for ln in capsys.readouterr().out.splitlines() if ln.strip()]
        assert lines[-1].startswith("time ")
        return lines[:-1]

    local = table([])
    assert len(local) >= 5 and "20 sections" in local[0]
    assert table(["--scheduler", dask_scheduler]) == local
    assert table(["--jobs", "2"]) == local


def _lives(proc) -> bool:
    """A running child other than multiprocessing's resource tracker (which stays for the life
    of this process)."""
    import psutil

    try:
        return proc.is_running() and "resource_tracker" not in " ".join(proc.cmdline())
    except psutil.Error:
        return False


def test_the_default_is_a_local_cluster_started_and_stopped_with_the_command(tmp_path):
    import psutil

    inputs = brdf_inputs(tmp_path / "in", 2)
    out = tmp_path / "out"
    before = {p.pid for p in psutil.Process().children(recursive=True)}
    assert main(batch_argv([tmp_path / "in"], out)) == 0
    after = {p.pid for p in psutil.Process().children(recursive=True) if _lives(p)}
    assert after <= before, "the local cluster's processes stop with the command"
    rows = summary(out)
    assert all(r["status"] == "ok" for r in rows.values())
    assert all(r["worker"].startswith("tcp://127.0.0.1:") for r in rows.values())
    for path in inputs:
        assert_same_as_single(path, out / f"{path.stem}.csv", tmp_path)
