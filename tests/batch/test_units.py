"""The batch's parts that need no cluster: inputs, names, options, hashes, addresses."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from app.batch import cluster
from app.batch.inputs import expand
from app.batch.runner import content_key
from app.batch.tasks import count_planes
from app.cli import build_parser, main


def test_folders_expand_to_their_inputs_with_unique_names(tmp_path):
    (tmp_path / "a" / "deep").mkdir(parents=True)
    (tmp_path / "b").mkdir()
    for f in ("a/x.csv", "a/deep/y.h5", "a/notes.txt", "b/x.csv", "summary.csv"):
        (tmp_path / f).write_text("")
    got = expand([tmp_path / "a", tmp_path / "b", tmp_path / "summary.csv", tmp_path / "no.csv"])
    assert [(i.path.relative_to(tmp_path).as_posix(), i.name) for i in got] == [
        ("a/deep/y.h5", "y"),
        ("a/x.csv", "x"),
        ("b/x.csv", "x-2"),
        ("summary.csv", "summary-2"),  # DIR/summary.csv is the batch's own table
        ("no.csv", "no"),
    ]
    assert [bool(i.error) for i in got] == [False] * 4 + [True]
    assert "no such file" in got[-1].error


def test_estimate_options_are_passed_on_as_given_and_defaults_left_out():
    from app.commands.batch import estimate_words

    parser = build_parser()
    args = parser.parse_args(["batch", "estimate", "x.csv", "--out", "d"])
    assert estimate_words(args) == ()
    args = parser.parse_args(
        [
            "batch",
            "estimate",
            "x.csv",
            "--out",
            "d",
            "--noise",
            "0.01",
            "0.002",
            "--no-refine",
            "--time-budget",
            "7",
            "--quantity",
            "brdf",
        ]  # fmt: skip
    )
    words = estimate_words(args)
    assert words == ("--quantity", "brdf", "--noise", "0.01", "0.002", "--no-refine",
                     "--time-budget", "7.0")  # fmt: skip
    # the words are estimate's own options: its parser takes them
    est = parser.parse_args(["estimate", "x.csv", "--out", "p.csv", *words])
    assert est.noise == [0.01, 0.002] and est.no_refine and est.time_budget == 7.0


def test_the_content_key_follows_bytes_options_and_kind():
    k = content_key("a.csv", b"1,2,3", ())
    assert k == content_key("other-name.csv", b"1,2,3", ())  # the name is not the content
    assert k != content_key("a.csv", b"1,2,4", ())
    assert k != content_key("a.csv", b"1,2,3", ("--no-refine",))
    assert k != content_key("a.h5", b"1,2,3", ())


def test_planes_are_counted_from_the_bytes():
    head = "phi_i_deg,phi_r_deg,value,theta_deg\n"
    assert count_planes("a.csv", b"phi_i_deg,phi_r_deg,value\n10,20,1\n") == 1
    assert count_planes("a.csv", (head + "10,20,1,60\n10,20,1,90\n").encode()) == 2
    assert count_planes("a.csv", b"not a table") == 1  # the estimate says what is wrong


def test_the_scheduler_address_comes_from_the_option_then_the_environment(monkeypatch):
    monkeypatch.delenv(cluster.SCHEDULER_ENV, raising=False)
    assert cluster.resolve_address(None) is None
    assert cluster.resolve_address("local") is None
    monkeypatch.setenv(cluster.SCHEDULER_ENV, "tcp://10.0.0.1:8786")
    assert cluster.resolve_address(None) == "tcp://10.0.0.1:8786"
    assert cluster.resolve_address("tcp://h:1") == "tcp://h:1"
    assert cluster.resolve_address("local") is None


def test_a_local_cluster_has_one_worker_a_core_unless_told(monkeypatch):
    monkeypatch.setattr(cluster.os, "cpu_count", lambda: 6)
    assert cluster.local_workers() == 6
    assert cluster.local_workers(3) == 3


def test_an_unreachable_scheduler_is_one_line(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(cluster, "CONNECT_TIMEOUT_S", 1.0)
    src = tmp_path / "x.csv"
    src.write_text("phi_i_deg,phi_r_deg,value\n90,90,1\n")
    argv = ["batch", "estimate", str(src), "--out", str(tmp_path / "o"), "--no-progress",
            "--scheduler", "tcp://127.0.0.1:9"]  # fmt: skip
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "tcp://127.0.0.1:9" in err and "cannot connect" in err


@pytest.mark.parametrize("bad", ["0", "-1"])
def test_workers_must_be_positive(tmp_path, capsys, bad):
    argv = ["batch", "estimate", str(tmp_path), "--out", str(tmp_path / "o"), "--workers", bad]
    assert main(argv) == 2
    assert "--workers" in capsys.readouterr().err


def test_workers_started_by_hand_get_the_local_clusters_settings():
    """config/dask/microbrdf.yaml (DASK_CONFIG for `dask worker`) holds exactly what the local
    cluster sets (app/batch/cluster.py), read through dask's own config loader."""
    import dask.config

    root = Path(__file__).resolve().parents[2]
    loaded = dask.config.collect(paths=[str(root / "config" / "dask")], env={})
    expected = {**cluster.QUIET_WORKERS, **cluster.NO_MALLOC_TRIM}
    flat: dict[str, object] = {}

    def walk(prefix: str, node: object) -> None:
        if isinstance(node, dict):
            for k, v in node.items():
                walk(f"{prefix}.{k}" if prefix else k, v)
        else:
            flat[prefix] = node

    walk("", loaded)
    assert flat == expected


def test_task_groups_send_files_several_to_a_task_and_sessions_alone(tmp_path):
    """Every input in exactly one task, in order; a session alone; files in runs of at most
    MAX_INPUTS_PER_TASK, fewer when the batch is small (each worker still gets
    TASKS_PER_WORKER tasks)."""
    from app.batch.inputs import BatchInput
    from app.batch.runner import MAX_INPUTS_PER_TASK, TASKS_PER_WORKER, Batch, task_groups

    names = [f"f{k}.csv" for k in range(300)]
    names[40] = names[41] = "s.h5"
    inputs = [BatchInput(tmp_path / n, f"i{k}") for k, n in enumerate(names)]
    batch = Batch(inputs, tmp_path / "out", ())
    todo = list(range(len(inputs)))
    groups = task_groups(batch, todo, workers=2)
    assert [k for g in groups for k in g] == todo
    assert [40] in groups and [41] in groups
    assert max(len(g) for g in groups) == MAX_INPUTS_PER_TASK
    small = task_groups(batch, todo[:60], workers=2)  # 58 files, 2 sessions
    assert max(len(g) for g in small) == 58 // (TASKS_PER_WORKER * 2) == 3
    assert [k for g in small for k in g] == todo[:60]
    assert all(len(g) == 1 for g in task_groups(batch, todo[:10], workers=2))


@pytest.mark.parametrize("commands", [False, True])
def test_the_experiment_warms_only_the_estimator(commands):
    """A worker for the experiment's sections loads the estimator's kernels but not the command
    line (0.5 s less at a local cluster's start); one for ``batch estimate`` imports both."""
    import subprocess
    import sys

    root = Path(__file__).resolve().parents[2]
    code = (
        "import sys; from app.batch.cluster import warm_kernels; "
        f"assert warm_kernels({commands}); "
        "print('app.commands.acquire' in sys.modules, 'estimation.estimator' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=root, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == [str(commands), "True"]


@pytest.mark.parametrize("n_jobs, workers", [(6000, 2), (1200, 2), (6000, 64), (37, 2), (1, 4)])
def test_the_experiments_chunks_shrink_to_single_sections_at_the_end(n_jobs, workers):
    """Guided chunks: every section once (sizes sum to n), never above MAX_CHUNK,
    non-increasing, each a share of what is left, and single sections last, so no
    worker waits at the end for a chunk of many; no more than 2x the tasks of equal chunks."""
    from app.batch.sections import CHUNKS_PER_WORKER, MAX_CHUNK, chunk_size, chunk_sizes

    sizes = chunk_sizes(n_jobs, workers)
    assert sum(sizes) == n_jobs
    assert all(1 <= k <= MAX_CHUNK for k in sizes)
    assert all(a >= b for a, b in zip(sizes, sizes[1:], strict=False))
    # the chunk that leaves r sections is at most r / (CHUNKS_PER_WORKER * workers) + 1
    left = n_jobs - np.cumsum(sizes) + np.asarray(sizes)
    assert (np.asarray(sizes) <= left / (CHUNKS_PER_WORKER * workers) + 1).all()
    assert sizes[-1] == 1
    assert (
        len(sizes)
        <= 2 * -(-n_jobs // chunk_size(n_jobs, workers)) + 2 * CHUNKS_PER_WORKER * workers
    )
