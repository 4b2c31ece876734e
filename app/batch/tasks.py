"""What runs on a worker: one ``microbrdf estimate`` on an input's bytes, or a chunk of the
experiment's sections.

An estimate task is the public command line run in-process on the worker: the input's bytes
are written to a temporary file named like the input, ``app.cli.main(["estimate", FILE,
"--out", ..., "--report", ..., *options])`` runs, and the output files' bytes come back. A
batch result is therefore the same bytes as a single ``microbrdf estimate`` of the same input
(the report's ``input.file`` is set back to the path the batch was given), whatever the
estimator does inside.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

SESSION_SUFFIXES = (".h5", ".hdf5", ".nxs")


@dataclass(frozen=True)
class EstimateTask:
    """One input of a batch, carried by value (no path is opened on the worker)."""

    name: str  # the result's name: DIR/<name>.csv or .ply
    source: str  # the input as the batch was given it (the report's input.file)
    filename: str  # the input's file name (its suffix tells a CSV from a session)
    data: bytes
    options: tuple[str, ...]  # estimate's options, as command-line words


@dataclass
class EstimateResult:
    """What a worker sends back for one :class:`EstimateTask`."""

    status: int  # the exit status of ``microbrdf estimate``
    suffix: str  # ".csv" (one plane) or ".ply" (several planes)
    planes: int
    output: bytes | None
    report: bytes | None
    message: str  # the command's one-line summary (stdout)
    error: str  # the command's one-line error (stderr), "" on success
    seconds: float
    worker: str


def count_planes(filename: str, data: bytes) -> int:
    """How many planes theta the input has (1 when it cannot tell: the estimate then says
    what is wrong with the file)."""
    with tempfile.TemporaryDirectory(prefix="microbrdf-planes-") as d:
        path = Path(d) / filename
        path.write_bytes(data)
        try:
            if path.suffix.lower() in SESSION_SUFFIXES:
                from app.session import read_session
                from app.session_estimate import session_grids

                return max(1, len(session_grids(read_session(path))[1]))
            return _csv_planes(data.decode("utf-8-sig"))
        except Exception:  # noqa: BLE001 - a bad file: the estimate reports it
            return 1


def _csv_planes(text: str) -> int:
    rows = (r for r in text.splitlines() if r.strip() and not r.lstrip().startswith("#"))
    header = next(rows, "")
    cols = [c.strip().lower() for c in next(csv.reader(io.StringIO(header)), [])]
    if "theta_deg" not in cols:
        return 1
    k = cols.index("theta_deg")
    seen = set()
    for cells in csv.reader(rows):
        if len(cells) > k:
            seen.add(float(cells[k]))
    return max(1, len(seen))


def _worker_address() -> str:
    try:
        from distributed import get_worker

        return get_worker().address
    except (ImportError, ValueError):
        return "local"


def _last_line(text: str) -> str:
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    return lines[-1] if lines else ""


def run_estimate(task: EstimateTask) -> EstimateResult:
    """Run ``microbrdf estimate`` on the task's bytes in this process; never raises."""
    from app.cli import main

    t0 = time.perf_counter()
    planes = count_planes(task.filename, task.data)
    suffix = ".ply" if planes > 1 else ".csv"
    out_err = io.StringIO()
    out_std = io.StringIO()
    with tempfile.TemporaryDirectory(prefix="microbrdf-batch-") as d:
        src = Path(d) / task.filename
        src.write_bytes(task.data)
        out = Path(d) / f"result{suffix}"
        rep = Path(d) / "report.json"
        argv = ["estimate", str(src), "--out", str(out), "--report", str(rep), *task.options]
        try:
            with contextlib.redirect_stdout(out_std), contextlib.redirect_stderr(out_err):
                status = main(argv)
        except Exception as exc:  # noqa: BLE001 - one input's failure is reported, not fatal
            status = 1
            # named like every other failure: the input first (issue 27)
            out_err.write(f"\nmicrobrdf: {src}: {type(exc).__name__}: {exc}\n")
        error = _last_line(out_err.getvalue()).replace(str(src), task.source)
        error = error.replace(str(out), f"{task.name}{suffix}")
        output = out.read_bytes() if status == 0 and out.exists() else None
        report = rep.read_bytes() if status == 0 and rep.exists() else None
    if report is not None:
        old, new = json.dumps(str(src))[1:-1], json.dumps(task.source)[1:-1]
        report = report.decode("utf-8").replace(old, new).encode("utf-8")
    if status == 0 and output is None:
        status, error = 1, "microbrdf: the estimate wrote no output"
    return EstimateResult(
        status=status,
        suffix=suffix,
        planes=planes,
        output=output,
        report=report,
        message=_last_line(out_std.getvalue()),
        error=error,
        seconds=time.perf_counter() - t0,
        worker=_worker_address(),
    )


def run_estimates(tasks: list[EstimateTask]) -> list[EstimateResult]:
    """Several inputs in one task (:func:`run_estimate` each, in order): the scheduler's and the
    client's few milliseconds a task are then paid once for the lot."""
    return [run_estimate(t) for t in tasks]


def run_sections(jobs: list) -> list:
    """A chunk of the experiment's sections (jobs of ``estimation.experiment.section_job``)."""
    from estimation.experiment import section_job

    return [section_job(j) for j in jobs]
