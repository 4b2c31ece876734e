"""An exclusive, never-waiting lock file holding its holder's PID (``fcntl.flock``).

The session writer (``app/session/lock.py``) and the network endpoints of devices
(``drivers/device_lock.py``) both keep other processes out this way:

- ``flock(LOCK_EX | LOCK_NB)``: a held lock is refused at once (:class:`LockHeld`, with the PID
  written in the file), never waited for;
- a lock left by a killed process is free (the kernel drops a flock with its process), so it is
  taken over; :func:`take` returns the dead holder's PID for the caller to log;
- the file is removed on release while still locked, and a taker checks that the file it locked
  is still the one at the path (else it retries), so the removal cannot let two in.
"""

from __future__ import annotations

import errno
import fcntl
import os
from pathlib import Path

_BUSY = (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES)
_RETRIES = 20


class LockHeld(Exception):
    """Another process holds the lock; ``pid`` is what its file says ("" when unreadable)."""

    def __init__(self, pid: str) -> None:
        super().__init__(pid)
        self.pid = pid


class LockUnstable(Exception):
    """The lock file was replaced on every try (someone keeps removing it)."""


def read_pid(path: str | os.PathLike[str]) -> str:
    """The PID a lock file names, as text ("" when absent or not a number)."""
    try:
        text = Path(path).read_text(encoding="ascii", errors="replace").strip()
    except OSError:
        return ""
    return text if text.isdigit() else ""


def take(path: str | os.PathLike[str]) -> tuple[int, str]:
    """Lock ``path`` (created if needed) and write this process's PID into it.

    Returns (the open descriptor, the PID a dead holder had left in it, or ""). Raises
    :class:`LockHeld` when another process holds it, :class:`LockUnstable` when the file keeps
    being replaced, and ``OSError`` when it cannot be created or locked at all."""
    path = Path(path)
    for _ in range(_RETRIES):  # a release removing the file between open and flock: retry
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            held = os.pread(fd, 32, 0).decode("ascii", "replace").strip()
            os.close(fd)
            if exc.errno in _BUSY:
                raise LockHeld(held if held.isdigit() else "") from None
            raise
        try:
            same = os.fstat(fd).st_ino == os.stat(path).st_ino
        except FileNotFoundError:
            same = False
        if not same:
            os.close(fd)
            continue
        old = os.pread(fd, 32, 0).decode("ascii", "replace").strip()
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        return fd, old if old.isdigit() else ""
    raise LockUnstable(str(path))


def release(fd: int | None, path: str | os.PathLike[str]) -> None:
    """Remove the lock file (while still holding it) and unlock; nothing when ``fd`` is None."""
    if fd is None:
        return
    try:
        if os.fstat(fd).st_ino == os.stat(path).st_ino:
            os.unlink(path)
    except OSError:
        pass
    finally:
        os.close(fd)
