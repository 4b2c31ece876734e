"""``microbrdf batch estimate INPUTS... --out DIR``: many estimates on a Dask cluster.

The options of ``microbrdf estimate`` (all but its input, ``--out``, ``--report``, ``--plot``
and ``--save-to-session``) are taken from its parser, so they follow it, and each input runs
as that very command on a worker (app/batch/tasks.py). See app/batch/runner.py for the
results, the summary and reruns.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from common.numbers import int_arg

# estimate's options a batch does not pass on: it sets them itself or they write elsewhere
_NOT_PASSED = {"--out", "--report", "--plot", "--save-to-session", "-h", "--help"}


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "batch",
        help="run estimates on many inputs on a Dask cluster (local by default)",
        description=(
            "Batch work on dask.distributed. With no --scheduler (and no "
            "DASK_SCHEDULER_ADDRESS) a local cluster with one worker process per core starts "
            "and stops with the command."
        ),
    )
    bsub = p.add_subparsers(dest="batch_command", metavar="WORK", parser_class=type(p))
    e = bsub.add_parser(
        "estimate",
        help="estimate every input (BRDF CSVs, sessions, folders of them)",
        description=(
            "Estimate each input as `microbrdf estimate` would, one task an input, on a Dask "
            "cluster. Writes DIR/<name>.csv (one plane) or DIR/<name>.ply (several planes), "
            "DIR/<name>.report.json, and DIR/summary.csv and DIR/summary.json listing every "
            "input. A rerun skips inputs whose result is there for the same content and "
            "options. A failed input is reported and the others go on (exit status 2 if any "
            "failed)."
        ),
    )
    e.add_argument("inputs", nargs="+", type=Path, help="BRDF CSVs, session files or folders")
    e.add_argument("--out", type=Path, required=True, metavar="DIR", help="output folder")
    add_scheduler_option(e)
    e.add_argument(
        "--workers",
        type=int_arg(1, 1024),
        default=None,
        help="worker processes of the local cluster (default: one per core)",
    )
    e.add_argument("--no-progress", action="store_true", help="no progress bar")
    e.add_argument(
        "--dashboard",
        action="store_true",
        help="the local cluster serves Dask's dashboard, on 127.0.0.1 only (a free port, "
        "printed); off by default",
    )
    group = e.add_argument_group("estimate's options (passed to every estimate)")
    e.set_defaults(func=run, passed=_copy_estimate_options(group))
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])


def add_scheduler_option(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        default=None,
        help="a Dask scheduler (tcp://host:8786) to use; `local` for a local cluster "
        "(default: $DASK_SCHEDULER_ADDRESS, else a local cluster)",
    )


def _copy_estimate_options(group) -> list[argparse.Action]:
    """Add estimate's optional arguments to ``group``; the copies, to rebuild the words."""
    from app.commands import estimate

    holder = argparse.ArgumentParser(add_help=False)
    estimate.register(holder.add_subparsers())
    est = next(a for a in holder._actions if isinstance(a, argparse._SubParsersAction))
    src = est.choices["estimate"]
    copies = []
    for a in src._actions:
        if not a.option_strings or set(a.option_strings) & _NOT_PASSED:
            continue
        kw = {"dest": f"est_{a.dest}", "default": a.default, "help": a.help}
        if isinstance(a, argparse._StoreTrueAction):
            kw["action"] = "store_true"
        elif isinstance(a, argparse._StoreAction):
            metavar = a.metavar or (None if a.choices else a.dest.upper())
            kw.update(type=a.type, choices=a.choices, nargs=a.nargs, metavar=metavar)
        else:
            continue
        copies.append(group.add_argument(*a.option_strings, **kw))
    return copies


def estimate_words(args: argparse.Namespace) -> tuple[str, ...]:
    """The estimate options the user gave, as command-line words (defaults left out)."""
    words: list[str] = []
    for a in args.passed:
        value = getattr(args, a.dest)
        if value == a.default:
            continue
        flag = a.option_strings[-1]
        if isinstance(a, argparse._StoreTrueAction):
            words.append(flag)
        elif isinstance(value, list | tuple):
            words += [flag, *(str(v) for v in value)]
        else:
            words += [flag, str(value)]
    return tuple(words)


def run(args: argparse.Namespace) -> int:
    from app.batch.cluster import resolve_address
    from app.batch.runner import run_batch
    from estimation.errors import InputError

    if args.workers is not None and args.workers < 1:
        raise InputError("--workers must be at least 1")
    status, _ = run_batch(
        list(args.inputs),
        args.out,
        estimate_words(args),
        resolve_address(args.scheduler),
        n_workers=args.workers,
        progress=not args.no_progress,
        dashboard=args.dashboard,
    )
    return status
