"""Recovering a truncated or damaged session: copy every readable point into a new file.

Recovery works on a copy. A truncated file is shorter than the end-of-file address in its
superblock: the copy is padded with zeros up to that address; a killed writer's consistency flags
are cleared (app/session/superblock.py); then each dataset is read chunk by chunk, skipping what
fails. Rows that were never fully written (fill values: plan index −1,
NaN time or signal) or that point outside the plan are dropped.
"""

from __future__ import annotations

import io
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import h5py

from app.session.layout import LIBVER
from app.session.reader import Session, _read, check_session_file, check_version
from app.session.superblock import clear_consistency_flags, read_superblock
from app.session.writer import write_session
from common.atomic import Outputs
from estimation.errors import InputError


@dataclass(frozen=True)
class RecoveryReport:
    """What :func:`recover_session` copied: points kept, log lines, problems met."""

    src: str
    dst: str
    points: int
    log_lines: int
    padded_bytes: int
    notes: tuple[str, ...]


def recover_session(src: str | Path, dst: str | Path) -> RecoveryReport:
    """Copy every readable point (and the plan, metadata, log and estimates that can be read)
    of ``src`` into a new session ``dst``, closed with exit status ``failed`` (or the original
    status if the writer had closed it) and a reason saying it was recovered."""
    src, dst = Path(src), Path(dst)
    if not src.exists():
        raise InputError(f"{src}: session file not found")
    check_session_file(src)  # a regular file: copying /dev/zero would never end
    if dst.exists() and dst.resolve() == src.resolve():
        raise InputError(f"{dst}: recovery must write a new file, not the damaged one")
    padded = 0
    with tempfile.TemporaryDirectory(prefix="microbrdf-recover-") as tmpdir:
        work = Path(tmpdir) / src.name
        shutil.copyfile(src, work)
        sb = read_superblock(work)
        size = work.stat().st_size
        if sb is not None and size < sb.eof < 1 << 40:
            with open(work, "r+b") as fh:
                fh.truncate(sb.eof)  # extends with zeros
            padded = sb.eof - size
        clear_consistency_flags(work)  # so that damage fails fast instead of SWMR retries
        try:
            f = h5py.File(work, "r", libver=LIBVER)
        except OSError as exc:
            raise InputError(
                f"{src}: cannot recover: HDF5 cannot open it even padded to its recorded size "
                f"({str(exc).split('(', 1)[0].strip()})"
            ) from None
        try:
            version = check_version(f, src)
            s: Session = _read(f, str(src), version, lenient=True)
        except InputError:
            raise
        except Exception as exc:
            raise InputError(f"{src}: cannot recover: {type(exc).__name__}: {exc}") from None
        finally:
            f.close()
    status = s.exit_status if s.exit_status in ("success", "aborted", "failed") else "failed"
    why = f"recovered from {src.name}: {len(s.points)} points readable"
    if padded:
        why += f", file was {padded} bytes short"
    reason = f"{s.exit_reason}; {why}" if s.exit_reason else why
    s.log.append((os.path.getmtime(src), "warning", why))
    # atomically (common/atomic.py): a temporary file beside dst, fsynced and renamed; on a
    # read-only or full file system one line and no temporary file left behind. The file is
    # made in memory first: HDF5 writing onto a full disk fails in its destructors (a crash)
    image = io.BytesIO()
    write_session(s, image, exit_status=status, exit_reason=reason)
    with Outputs([src]) as out:
        out.write_bytes(dst, image.getvalue(), "--out")
    return RecoveryReport(str(src), str(dst), len(s.points), len(s.log), padded, tuple(s.notes))
