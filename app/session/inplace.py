"""Rewriting a closed session in place, atomically (issue 27: nothing lost when a step fails).

``session calibrate`` and ``estimate --save-to-session`` change a session that already exists.
Writing into it directly (``h5py.File(path, "r+")``) leaves a half-written file when the disk
fills, the process is killed or the HDF5 library fails mid-write. Here the new file is made in
memory (HDF5 onto an ``io.BytesIO``: the library never meets a full disk, whose errors it only
prints from its destructors), written to a temporary file beside the session
(``.NAME.<random>.tmp.h5``) with plain writes, fsynced, and renamed over the session (then the
folder is fsynced): at every moment the path holds either the old session or the new one,
whole. A failure removes the temporary file and leaves the session as it was.

The session's one-writer lock (:mod:`app.session.lock`) is held throughout, so a run that
resumes the session meanwhile is refused (and this is refused while a run writes it).
"""

from __future__ import annotations

import io
import os
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO

import h5py

from app.session.lock import SessionLock
from common.atomic import describe, fsync_dir, temporary_name
from common.errors import InputError

#: the largest session rewritten in place (it is held in memory while it is rewritten)
SESSION_MAX_BYTES = 2 << 30


def replace_session(
    path: str | Path,
    make: Callable[[BinaryIO], None],
    what: str = "rewrite the session",
    *,
    lock: SessionLock | None = None,
) -> None:
    """Have ``make(image)`` write the new session file into ``image`` (an ``io.BytesIO``),
    then put it in place of ``path`` atomically (a temporary file beside it, fsynced, renamed),
    under the session's lock (``lock`` when the caller holds it already, else taken here:
    :class:`app.session.lock.SessionBusy` while a run writes it). ``InputError`` naming ``path``
    and the reason ("cannot <what> (No space left on device)") when writing fails; the session
    is then untouched and no temporary file is left."""
    p = Path(path)
    tmp = temporary_name(p)
    own = lock is None or not lock.held
    held = SessionLock.acquire(p) if own else lock
    try:
        try:
            image = io.BytesIO()
            make(image)
            with open(tmp, "xb") as fh:
                fh.write(image.getbuffer())
                fh.flush()
                os.fsync(fh.fileno())
            del image
            try:
                shutil.copymode(p, tmp)  # the session's permissions, not the umask's
            except OSError:
                pass
            os.replace(tmp, p)
        except OSError as exc:
            raise InputError(f"{p}: cannot {what} ({describe(exc)})") from None
        finally:
            tmp.unlink(missing_ok=True)  # gone after the rename; else the failed copy
        fsync_dir(p.parent)
    finally:
        if own:
            held.release()


def edit_session(
    path: str | Path,
    edit: Callable[[h5py.File], None],
    what: str = "rewrite the session",
    *,
    lock: SessionLock | None = None,
) -> None:
    """Apply ``edit`` to a copy of the closed session ``path`` (opened ``r+`` in memory) and put
    the copy in its place atomically (:func:`replace_session`)."""
    p = Path(path)

    def make(image: BinaryIO) -> None:
        from common import files

        image.write(files.read_bytes(p, SESSION_MAX_BYTES, "session file (HDF5)"))
        image.seek(0)
        with h5py.File(image, "r+") as f:
            edit(f)

    replace_session(p, make, what, lock=lock)


__all__ = ["edit_session", "replace_session"]
