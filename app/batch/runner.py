"""``microbrdf batch estimate``: many inputs estimated on a Dask cluster, one task an input.

Results: ``DIR/<name>.csv`` (one plane) or ``DIR/<name>.ply`` (several planes), its report
``DIR/<name>.report.json``, and ``DIR/<name>.batch.json`` (the content hash of the input and
options, the time and the worker). A rerun skips an input whose ``.batch.json`` holds the same
hash and whose result files are there. ``DIR/summary.csv`` and ``DIR/summary.json`` list every
input: status (ok, skipped, failed), planes, facets, residual, seconds, worker, error.

A failed input (a bad file, a failed estimate) is a line in the summary and one line on stderr;
the other inputs go on, and their results are written as they arrive. Results are written
atomically, the ``.batch.json`` last, so an interrupted batch resumes where it stopped.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import sys
from dataclasses import dataclass, field
from pathlib import Path

from app import __version__
from app.batch.inputs import BatchInput, expand
from app.batch.tasks import SESSION_SUFFIXES, EstimateResult, EstimateTask, run_estimates
from common import files
from common.atomic import write_atomic

SUMMARY_FIELDS = (
    "input",
    "name",
    "status",
    "output",
    "planes",
    "facets",
    "residual_max",
    "residual_rms",
    "seconds",
    "worker",
    "error",
)


@dataclass
class Row:
    """One line of the summary."""

    input: str
    name: str
    status: str = "not run"  # ok, skipped, failed; "not run" if the batch stopped first
    output: str = ""
    planes: int | None = None
    facets: int | None = None
    residual_max: float | None = None
    residual_rms: float | None = None
    seconds: float | None = None
    worker: str = ""
    error: str = ""
    extra: dict = field(default_factory=dict, repr=False)


def content_key(filename: str, data: bytes, options: tuple[str, ...]) -> str:
    """SHA-256 of what decides a result: the package version, the estimate's options, the
    input's suffix and its bytes."""
    h = hashlib.sha256()
    head = {"v": __version__, "options": list(options), "suffix": Path(filename).suffix.lower()}
    h.update(json.dumps(head, sort_keys=True).encode())
    h.update(b"\0")
    h.update(data)
    return h.hexdigest()


#: the most a session input may hold (its bytes go to a worker): ours are a few MiB
SESSION_MAX_BYTES = 2 * files.GiB


def read_input(path: Path) -> bytes:
    """An input's bytes, bounded (issue 27): a regular file within the BRDF CSV's limits
    (estimation/csvio.py) or, for a session, SESSION_MAX_BYTES; InputError naming it."""
    from estimation.csvio import BRDF_MAX_BYTES

    if path.suffix.lower() == ".csv":
        return files.read_bytes(path, BRDF_MAX_BYTES, "BRDF file")
    return files.read_bytes(path, SESSION_MAX_BYTES, "session file")


def _write_atomic(path: Path, data: bytes) -> None:
    """A temporary file beside ``path``, fsynced and renamed (common/atomic.py)."""
    write_atomic(path, data)


def _figures(report: dict) -> dict:
    """Facets and residuals from a profile's or a structure's report."""
    if "facets_found" in report:
        return {
            "facets": report.get("facets_found"),
            "residual_max": report.get("residual_max"),
            "residual_rms": report.get("residual_rms"),
        }
    planes = (report.get("planes") or {}).get("planes") or []
    if not planes:
        return {}
    return {
        "facets": max(int(p.get("facets_found", 0)) for p in planes),
        "residual_max": max(float(p.get("residual_max", 0.0)) for p in planes),
        "residual_rms": max(float(p.get("residual_rms", 0.0)) for p in planes),
    }


def _strip_prog(error: str) -> str:
    return error.removeprefix("microbrdf: ").strip()


class Batch:
    """The state of one batch: its inputs, the output folder, the options."""

    def __init__(self, inputs: list[BatchInput], out_dir: Path, options: tuple[str, ...]):
        self.inputs = inputs
        self.out = out_dir
        self.options = options
        self.rows = [
            Row(str(i.path), i.name, status="failed" if i.error else "not run", error=i.error)
            for i in inputs
        ]

    def _meta_path(self, name: str) -> Path:
        return self.out / f"{name}.batch.json"

    def cached(self, k: int, key: str) -> bool:
        """Fill row ``k`` from an earlier run's result with this key; False if there is none."""
        item = self.inputs[k]
        try:
            meta = json.loads(self._meta_path(item.name).read_text("utf-8"))
        except (OSError, ValueError):
            return False
        out = self.out / str(meta.get("output", ""))
        report = self.out / f"{item.name}.report.json"
        if meta.get("key") != key or not out.is_file() or not report.is_file():
            return False
        try:
            figures = _figures(json.loads(report.read_text("utf-8")))
        except ValueError:
            return False
        row = self.rows[k]
        row.status, row.output, row.error = "skipped", out.name, ""
        row.planes, row.seconds, row.worker = meta.get("planes"), meta.get("seconds"), ""
        for name, value in figures.items():
            setattr(row, name, value)
        return True

    def store(self, k: int, key: str, res: EstimateResult) -> None:
        """Write a worker's result for input ``k`` and fill its summary row."""
        item, row = self.inputs[k], self.rows[k]
        row.planes, row.seconds, row.worker = res.planes, round(res.seconds, 3), res.worker
        if res.status != 0 or res.output is None:
            row.status, row.error = "failed", _strip_prog(res.error) or f"exit {res.status}"
            return
        out = self.out / f"{item.name}{res.suffix}"
        _write_atomic(out, res.output)
        if res.report is not None:
            _write_atomic(self.out / f"{item.name}.report.json", res.report)
            try:
                for name, value in _figures(json.loads(res.report)).items():
                    setattr(row, name, value)
            except ValueError:
                pass
        meta = {
            "key": key,
            "input": str(item.path),
            "output": out.name,
            "planes": res.planes,
            "seconds": row.seconds,
            "worker": res.worker,
            "message": res.message,
        }
        _write_atomic(self._meta_path(item.name), (json.dumps(meta, indent=2) + "\n").encode())
        row.status, row.output, row.error = "ok", out.name, ""

    def write_summary(self) -> None:
        rows = [{f: getattr(r, f) for f in SUMMARY_FIELDS} for r in self.rows]
        text = io.StringIO()
        w = csv.DictWriter(text, fieldnames=SUMMARY_FIELDS, lineterminator="\n")
        w.writeheader()
        for r in rows:
            w.writerow({k: "" if v is None else v for k, v in r.items()})
        _write_atomic(self.out / "summary.csv", text.getvalue().encode("utf-8"))
        doc = {"inputs": rows, "options": list(self.options), "version": __version__}
        _write_atomic(self.out / "summary.json", (json.dumps(doc, indent=2) + "\n").encode())


def run_batch(
    paths: list[Path],
    out_dir: Path,
    options: tuple[str, ...],
    address: str | None,
    n_workers: int | None = None,
    progress: bool = True,
    dashboard: bool = False,
) -> tuple[int, Batch]:
    """Estimate every input on the cluster; (exit status, the batch). Exit status 0 when every
    input is ok or skipped, 2 when some failed (each named on stderr)."""
    from app.batch.cluster import open_client
    from estimation.errors import InputError

    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"{out_dir}: cannot create the output folder ({exc.strerror})") from None
    batch = Batch(expand(paths), out_dir, options)
    todo: list[int] = []  # the inputs to run (indices)
    for k, item in enumerate(batch.inputs):
        if item.error:
            continue
        try:
            data = read_input(item.path)
        except InputError as exc:
            batch.rows[k].status = "failed"
            batch.rows[k].error = str(exc)
            continue
        except OSError as exc:
            batch.rows[k].status = "failed"
            batch.rows[k].error = f"{item.path}: cannot read ({exc.strerror})"
            continue
        key = content_key(item.path.name, data, options)
        if not batch.cached(k, key):
            todo.append(k)
    done = sum(r.status in ("skipped", "failed") for r in batch.rows)
    bar = _progress(progress, len(batch.rows), done)
    try:
        if todo:
            with open_client(address, n_workers, dashboard=dashboard) as client:
                if dashboard and address is None:
                    print(f"dashboard: {client.dashboard_link}", file=sys.stderr, flush=True)
                _run_tasks(client, batch, todo, bar, address)
    finally:
        bar.close()
        batch.write_summary()
    failed = [r for r in batch.rows if r.status == "failed"]
    for r in failed:
        print(f"microbrdf batch: {r.error}", file=sys.stderr)
    counts = {s: sum(r.status == s for r in batch.rows) for s in ("ok", "skipped", "failed")}
    print(
        f"{len(batch.rows)} inputs: {counts['ok']} estimated, {counts['skipped']} unchanged "
        f"(skipped), {counts['failed']} failed; summary in {out_dir / 'summary.csv'}"
    )
    return (2 if failed else 0), batch


#: inputs a task at most: small BRDF files go several to a task (a file's estimate is tens of
#: milliseconds, the scheduler's and client's work a few per task); sessions one to a task
MAX_INPUTS_PER_TASK = 8
TASKS_PER_WORKER = 8  # at least, when there are enough inputs, so the last ones balance


def task_groups(batch: Batch, todo: list[int], workers: int) -> list[list[int]]:
    """The inputs ``todo`` (indices, in order) grouped into tasks: each session alone, the
    files between them in runs of up to :data:`MAX_INPUTS_PER_TASK` (fewer when the batch is
    small, so every worker gets :data:`TASKS_PER_WORKER` tasks)."""
    files = sum(batch.inputs[k].path.suffix.lower() not in SESSION_SUFFIXES for k in todo)
    size = max(1, min(MAX_INPUTS_PER_TASK, files // (TASKS_PER_WORKER * max(1, workers))))
    groups: list[list[int]] = []
    run: list[int] = []
    for k in todo:
        if batch.inputs[k].path.suffix.lower() in SESSION_SUFFIXES:
            groups.extend([run, [k]] if run else [[k]])
            run = []
            continue
        run.append(k)
        if len(run) == size:
            groups.append(run)
            run = []
    if run:
        groups.append(run)
    return groups


def _run_tasks(client, batch: Batch, todo: list[int], bar, address: str | None) -> None:
    """Run the inputs ``todo`` (indices) on the cluster, storing each result as its task
    returns. At most 4 tasks a worker are in flight, so a batch of thousands of files does not
    sit in the scheduler's memory; each input's bytes are read (and hashed) when it is sent."""
    from distributed import as_completed

    from app.batch.cluster import worker_count

    workers = worker_count(client)
    if workers == 0:
        print(f"microbrdf batch: waiting for workers at {address}", file=sys.stderr)
    pending = list(reversed(task_groups(batch, todo, workers)))
    keys: dict[str, list[tuple[int, str]]] = {}  # task key -> [(input index, content key)]
    ac = as_completed()

    def submit_next() -> None:
        while pending:
            tasks, sent = [], []
            for k in pending.pop():
                item, row = batch.inputs[k], batch.rows[k]
                try:
                    data = item.path.read_bytes()
                except OSError as exc:
                    row.status, row.error = "failed", f"{item.path}: cannot read ({exc.strerror})"
                    bar.advance()
                    continue
                tasks.append(
                    EstimateTask(item.name, str(item.path), item.path.name, data, batch.options)
                )
                sent.append((k, content_key(item.path.name, data, batch.options)))
            if not tasks:
                continue
            fut = client.submit(run_estimates, tasks, pure=False, retries=0)
            keys[fut.key] = sent
            ac.add(fut)
            return

    for _ in range(max(4, 4 * workers)):
        submit_next()
    for fut in ac:
        sent = keys.pop(fut.key)
        try:
            results = fut.result()
        except Exception as exc:  # noqa: BLE001 - e.g. KilledWorker: these inputs only
            if len(sent) > 1:
                # a task of several inputs failed as a whole (an input that kills its worker,
                # say): each input again in a task of its own, so only the culprit fails
                pending.extend([k] for k, _key in reversed(sent))
            else:
                row = batch.rows[sent[0][0]]
                row.status = "failed"
                row.error = f"{row.input}: the task failed ({type(exc).__name__}: {exc})"
                bar.advance()
        else:
            for (k, key), res in zip(sent, results, strict=True):
                batch.store(k, key, res)
                bar.advance()
        fut.release()
        submit_next()


class _progress:
    """A rich progress bar on stderr (nothing when off)."""

    def __init__(self, on: bool, total: int, done: int):
        self._p = None
        if not on:
            return
        from rich.console import Console
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )

        self._p = Progress(
            TextColumn("inputs"),
            BarColumn(),
            MofNCompleteColumn(),
            TimeElapsedColumn(),
            TimeRemainingColumn(),
            console=Console(stderr=True),
            transient=True,
        )
        self._p.start()
        self._task = self._p.add_task("inputs", total=total, completed=done)

    def advance(self) -> None:
        if self._p is not None:
            self._p.advance(self._task)

    def close(self) -> None:
        if self._p is not None:
            self._p.stop()
