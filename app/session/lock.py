"""One writer per session: an exclusive lock on ``SESSION.h5.lock``, held for the whole run.

Two processes writing one HDF5 file corrupt it (issue 15: a second ``acquire --force`` onto a
running session made the first lose the points it reported kept). Whoever writes a session — a
new run, ``--force``, ``--resume`` — first takes this lock, *before* touching the file, and keeps
it until the writer closes. The lock is ``fcntl.flock(LOCK_EX | LOCK_NB)`` on a file beside the
session holding the holder's PID:

- never waits: a held lock is refused at once with :class:`SessionBusy`, naming the PID;
- a lock left by a killed process is free (the kernel drops a flock with its process), so it is
  taken over silently, with an INFO log line naming the dead PID;
- the lock file is removed on release while still locked; an acquirer checks that the file it
  locked is still the one at the path (else it retries), so removal cannot let two in.
"""

from __future__ import annotations

import fcntl
import logging
import os
from pathlib import Path

from common import pidlock
from estimation.errors import InputError

log = logging.getLogger(__name__)


class SessionBusy(InputError):
    """The session is being written by another process (its PID in the message)."""


def lock_path(session: str | Path) -> Path:
    """The lock file of ``session``: ``SESSION.h5.lock`` beside it."""
    p = Path(session)
    return p.with_name(p.name + ".lock")


def _holder(path: Path) -> str:
    return pidlock.read_pid(path) or "unknown"


def lock_holder(session: str | Path) -> str | None:
    """The PID (as text) of *another* process holding ``session``'s lock, or None when it is
    free or held by this process. Read-only: an absent lock file is not created; a probe lock
    is dropped at once."""
    path = lock_path(session)
    try:
        fd = os.open(path, os.O_RDONLY | os.O_CLOEXEC)
    except OSError:
        return None
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except OSError:
        pid = _holder(path)
        return None if pid == str(os.getpid()) else pid
    else:
        fcntl.flock(fd, fcntl.LOCK_UN)
        return None
    finally:
        os.close(fd)


def clear_stale_lock(session: str | Path) -> bool:
    """Remove ``session``'s lock file if nothing holds it (a writer killed with SIGKILL
    cannot remove its own), so the lock file exists only while held; True if removed. Safe
    against a writer taking it at the same moment: the file is removed while exclusively
    locked, and :func:`common.pidlock.take` retries when the file it locked is gone. Best
    effort (a read-only folder keeps it)."""
    path = lock_path(session)
    try:
        fd = os.open(path, os.O_RDONLY | os.O_CLOEXEC)
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        os.close(fd)
        return False  # held (or being probed): not stale
    try:
        if os.fstat(fd).st_ino != os.stat(path).st_ino:
            return False
        os.unlink(path)
        log.info("%s: removed the lock file a stopped writer left", session)
        return True
    except OSError:
        return False
    finally:
        os.close(fd)  # drops the lock


class SessionLock:
    """An exclusive, non-blocking lock on one session file (see the module docstring). Use
    :meth:`acquire`; :meth:`release` is idempotent; usable as a context manager."""

    def __init__(self, session: Path, fd: int) -> None:
        self.session = session
        self.path = lock_path(session)
        self._fd: int | None = fd

    @classmethod
    def acquire(cls, session: str | Path) -> SessionLock:
        """Take the lock of ``session`` or raise :class:`SessionBusy` (never waits)."""
        session = Path(session)
        path = lock_path(session)
        try:
            fd, dead = pidlock.take(path)
        except pidlock.LockHeld as held:
            raise SessionBusy(
                f"{session}: being written by another process (PID {held.pid or 'unknown'}); "
                "wait for it to end or stop it first"
            ) from None
        except pidlock.LockUnstable:
            msg = f"{session}: cannot take its lock file {path.name} (keeps changing)"
            raise InputError(msg) from None
        except OSError as exc:
            raise InputError(f"{session}: cannot lock {path.name} ({exc.strerror})") from None
        if dead:
            log.info("%s: took over the lock left by PID %s (no longer running)", session, dead)
        return cls(session, fd)

    @property
    def held(self) -> bool:
        return self._fd is not None

    def release(self) -> None:
        """Remove the lock file (while still holding it) and unlock."""
        fd, self._fd = self._fd, None
        pidlock.release(fd, self.path)

    def __enter__(self) -> SessionLock:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()

    def __del__(self) -> None:  # a forgotten lock must not outlive its owner object silently
        if getattr(self, "_fd", None) is not None:
            try:
                os.close(self._fd)  # type: ignore[arg-type]
            except OSError:
                pass
