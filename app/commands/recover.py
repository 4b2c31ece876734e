"""``microbrdf recover SESSION.h5 [--out NEW.h5] [--force | --in-place]``: a readable copy of a
session that a crash left open, truncated or damaged.

Every readable point, the plan, metadata, log and estimates are copied into a new, closed
session (app/session/recovery.py). The original is never changed: the copy goes to
``SESSION.recovered.h5`` beside it unless ``--out`` says where; an existing output is refused
unless ``--force``; ``--in-place`` replaces the original with the copy, keeping the original as
``SESSION.h5.damaged``. A session another process is writing is refused (its lock is held).
"""

from __future__ import annotations

import argparse
import os
import shutil
from pathlib import Path

from app.session.lock import SessionLock
from app.session.recovery import RecoveryReport, recover_session
from common.atomic import describe
from estimation.errors import InputError


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "recover",
        help="copy every readable point of a crashed or damaged session into a new file",
        description=(
            "Copy the readable points, plan, metadata, log and estimates of a session that a "
            "crash left open, truncated or damaged into a new closed session. The original is "
            "left as it is; by default the copy is SESSION.recovered.h5 beside it."
        ),
    )
    p.add_argument("session", type=Path, help="session file (.h5)")
    p.add_argument("--out", type=Path, default=None, help="where to write the recovered copy")
    p.add_argument("--force", action="store_true", help="overwrite an existing --out file")
    p.add_argument(
        "--in-place",
        action="store_true",
        help="replace the original with the copy (the original kept as SESSION.h5.damaged)",
    )
    p.set_defaults(func=run)


def default_out(session: Path) -> Path:
    """``SESSION.recovered.h5`` beside ``SESSION.h5``."""
    return session.with_name(f"{session.stem}.recovered{session.suffix or '.h5'}")


def recover_in_place(session: Path) -> tuple[RecoveryReport, Path]:
    """Replace ``session`` with its recovered copy; the original is kept as
    ``SESSION.h5.damaged``. The caller holds the session's lock. Returns the report and where
    the original went."""
    tmp = session.with_name(session.name + ".recover-tmp")
    kept = session.with_name(session.name + ".damaged")
    tmp.unlink(missing_ok=True)  # a copy a killed recovery left (we hold the lock)
    try:
        report = recover_session(session, tmp)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    # the original is kept under a second name first, then the copy takes the session's name
    # in one rename: at every moment SESSION.h5 exists (a kill between the steps leaves the
    # original in place, and the next resume recovers it again)
    try:
        kept.unlink(missing_ok=True)
        try:
            os.link(session, kept)
        except OSError:  # a file system without hard links
            shutil.copyfile(session, kept)
        os.replace(tmp, session)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise InputError(f"{session}: cannot replace it in place ({describe(exc)})") from None
    return report, kept


def run(args: argparse.Namespace) -> int:
    src = Path(args.session)
    if src.is_dir():
        raise InputError(f"{src}: is a directory, not a session file")
    if not src.exists():
        raise InputError(f"{src}: session file not found")
    if args.in_place and args.out is not None:
        raise InputError("--in-place: the copy replaces the original (drop --out)")
    with SessionLock.acquire(src):  # refused while another process writes it
        if args.in_place:
            report, kept = recover_in_place(src)
            dst = src
            where = f"{src} (the original kept as {kept})"
        else:
            dst = Path(args.out) if args.out is not None else default_out(src)
            if dst.resolve() == src.resolve():
                raise InputError(f"{dst}: recovery writes a new file (or give --in-place)")
            if dst.is_dir():
                raise InputError(f"{dst}: is a directory (give the new session's file name)")
            if dst.exists() and not args.force:
                raise InputError(f"{dst}: exists (give --force to overwrite it, or another --out)")
            if not dst.parent.is_dir():
                raise InputError(f"{dst}: folder {dst.parent} does not exist")
            report = recover_session(src, dst)
            where = str(dst)
    extra = f"; the file was {report.padded_bytes} bytes short" if report.padded_bytes else ""
    print(f"recovered {report.points} points and {report.log_lines} log lines into {where}{extra}")
    return 0
