"""One process per device: exclusive serial opens and advisory locks for network endpoints.

Issue 15: a second ``acquire --config`` on the same devices read the first run's servo replies
and switched its lamp off. Every driver therefore *claims* its device before it sends a byte:

- serial ports (goniometer bus, detector) are opened with pyserial's ``exclusive=True``, which
  on POSIX is ``fcntl.flock(LOCK_EX | LOCK_NB)`` on the port's file;
- a Modbus endpoint has no such thing, so :class:`EndpointLock` takes an advisory
  ``flock(LOCK_EX | LOCK_NB)`` on a lock file named after the endpoint (``tcp HOST:PORT``, the
  host resolved; ``rtu PORT``), holding the holder's PID. It is held while connected and
  released on close; a killed holder's lock is free (the kernel drops a flock with its process).

Where endpoint locks live (issue 27 §2: one lock for every user and every environment):

1. the system-wide folder ``/run/lock/microbrdf`` (``/var/lock/microbrdf`` where there is no
   ``/run/lock``), made mode 1777 (anyone may add a lock; the sticky bit keeps others' files),
   its lock files mode 0666 (any user may lock one another user made). A lock file is removed on
   release by the user who made it; one taken over from another user's killed run is only
   emptied (the sticky bit keeps it; ``/run/lock`` is emptied at boot). Files are opened without
   ``O_CREAT`` when present, so the kernel's ``fs.protected_regular`` (no ``O_CREAT`` on another
   user's file in a sticky folder) allows it;
2. only when neither folder can be used (absent, read-only, not a folder, no permission):
   ``$MICROBRDF_LOCK_DIR``, else ``platformdirs.user_cache_dir("microbrdf")/locks``, with a
   warning that the lock then holds for this user (or that folder) only.

So ``MICROBRDF_LOCK_DIR`` cannot split two processes on one endpoint on a machine with
``/run/lock``: it is a fallback, not an override.

A device held by another process is :class:`drivers.errors.DeviceBusy`, one line naming the port
or endpoint and the holder's PID and user when they can be known (the lock file's PID, or
``/proc/locks`` for a serial port; the user from ``/proc/PID/status``).
"""

from __future__ import annotations

import errno
import fcntl
import logging
import os
import re
import stat
from pathlib import Path

from common import pidlock
from drivers.errors import DeviceBusy

log = logging.getLogger(__name__)

ENV_LOCK_DIR = "MICROBRDF_LOCK_DIR"
#: the system-wide folders tried in order; the first usable one holds every endpoint lock
SYSTEM_LOCK_DIRS: tuple[str, ...] = ("/run/lock/microbrdf", "/var/lock/microbrdf")
_BUSY = (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES)
_warned_fallback = False


def _usable_system_dir(path: Path) -> bool:
    """Make ``path`` (mode 1777) if its parent exists; True when it is a folder we may add to."""
    if not path.parent.is_dir():
        return False
    try:
        os.mkdir(path, 0o1777)
    except FileExistsError:
        pass
    except OSError:
        return False
    else:
        try:
            os.chmod(path, 0o1777)  # mkdir's mode is cut by the umask
        except OSError:
            pass
    try:
        st = os.lstat(path)
    except OSError:
        return False
    return stat.S_ISDIR(st.st_mode) and os.access(path, os.W_OK | os.X_OK)


def fallback_lock_dir() -> Path:
    """The per-user (or ``$MICROBRDF_LOCK_DIR``) folder, used only without a system-wide one."""
    env = os.environ.get(ENV_LOCK_DIR)
    if env:
        return Path(env)
    import platformdirs

    return Path(platformdirs.user_cache_dir("microbrdf")) / "locks"


def lock_dir() -> Path:
    """Where endpoint lock files live: the first usable of :data:`SYSTEM_LOCK_DIRS`, else
    :func:`fallback_lock_dir` (with a warning, once)."""
    global _warned_fallback
    for d in SYSTEM_LOCK_DIRS:
        if _usable_system_dir(Path(d)):
            return Path(d)
    path = fallback_lock_dir()
    if not _warned_fallback:
        _warned_fallback = True
        log.warning(
            "no system-wide lock folder (%s): device locks in %s hold for this user only",
            " or ".join(SYSTEM_LOCK_DIRS),
            path,
        )
    return path


def pid_user(pid: int | str | None) -> str | None:
    """The user name (or ``uid N``) a process runs as, from ``/proc/PID/status``; None if gone."""
    if pid in (None, "", "unknown"):
        return None
    try:
        text = Path(f"/proc/{int(pid)}/status").read_text(encoding="ascii", errors="replace")
    except (OSError, ValueError):
        return None
    m = re.search(r"^Uid:\s+(\d+)", text, re.M)
    if not m:
        return None
    uid = int(m[1])
    try:
        import pwd

        return pwd.getpwuid(uid).pw_name
    except (ImportError, KeyError):
        return f"uid {uid}"


def flock_holder(path: str | os.PathLike[str]) -> int | None:
    """The PID holding a ``flock`` on ``path`` according to ``/proc/locks`` (Linux), or None."""
    try:
        st = os.stat(path)
        text = Path("/proc/locks").read_text(encoding="ascii", errors="replace")
    except OSError:
        return None
    want = f"{os.major(st.st_dev):02x}:{os.minor(st.st_dev):02x}:{st.st_ino}"
    for line in text.splitlines():
        m = re.match(r"\d+:\s+FLOCK\s+\S+\s+\S+\s+(\d+)\s+(\S+)\s", line)
        if m and m[2] == want and int(m[1]) != os.getpid():
            return int(m[1])
    return None


def busy_text(what: str, pid: int | str | None) -> str:
    """``"<what> is in use by another process (PID n, user u)"`` — the one line a refusal
    prints (the user looked up from the PID while that process lives)."""
    if pid in (None, "", "unknown"):
        who = ""
    else:
        user = pid_user(pid)
        who = f" (PID {pid}, user {user})" if user else f" (PID {pid})"
    return f"{what} is in use by another process{who}; stop it first"


def _safe_name(endpoint: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", endpoint).strip("_") + ".lock"


def _take_shared(path: Path) -> int:
    """Lock ``path`` in a system-wide folder and write this process's PID in it; the file is
    made 0666 by whoever creates it. Its creator removes it on release while still holding it
    (another user cannot, in a sticky folder, and leaves it, emptied), so a taker checks the file
    it locked is still the one at the path. Raises :class:`pidlock.LockHeld`,
    ``PermissionError`` (a file we may not open) or ``OSError``."""
    import time

    denied: PermissionError | None = None
    for _ in range(40):
        flags = os.O_RDWR | os.O_CLOEXEC | os.O_NOFOLLOW
        try:
            fd = os.open(path, flags)  # no O_CREAT on a present file: fs.protected_regular
        except FileNotFoundError:
            try:
                fd = os.open(path, flags | os.O_CREAT | os.O_EXCL, 0o666)
            except FileExistsError:
                continue
            try:
                os.fchmod(fd, 0o666)  # the umask cut O_CREAT's mode
            except OSError:
                pass
        except PermissionError as exc:  # just made by another user, not yet 0666: wait a little
            denied = exc
            time.sleep(0.005)
            continue
        try:
            if not stat.S_ISREG(os.fstat(fd).st_mode):
                raise OSError(errno.EINVAL, "not a regular file", str(path))
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            held = os.pread(fd, 32, 0).decode("ascii", "replace").strip()
            os.close(fd)
            if exc.errno in _BUSY:
                raise pidlock.LockHeld(held if held.isdigit() else "") from None
            raise
        try:
            same = os.fstat(fd).st_ino == os.stat(path).st_ino
        except FileNotFoundError:
            same = False
        if not same:  # its holder removed it between our open and our flock: again
            os.close(fd)
            continue
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        return fd
    raise denied or pidlock.LockUnstable(str(path))


class EndpointLock:
    """An exclusive, non-blocking advisory lock on one endpoint (``"tcp 127.0.0.1:5020"``),
    for every user and environment of this machine (see the module's text for where)."""

    def __init__(self, device: str, endpoint: str) -> None:
        self.device = device
        self.endpoint = endpoint
        folder = lock_dir()
        self.shared = str(folder) in SYSTEM_LOCK_DIRS
        self.path = folder / _safe_name(endpoint)
        self._fd: int | None = None

    @property
    def held(self) -> bool:
        return self._fd is not None

    def acquire(self) -> None:
        """Take the lock or raise :class:`DeviceBusy` naming the endpoint and the holder's PID
        and user (no wait)."""
        if self._fd is not None:
            return
        try:
            if self.shared:
                self._fd = _take_shared(self.path)
            else:
                self.path.parent.mkdir(parents=True, exist_ok=True)
                self._fd, _ = pidlock.take(self.path)
        except pidlock.LockHeld as held:
            pid: int | str | None = held.pid or flock_holder(self.path)
            raise DeviceBusy(self.device, busy_text(self.endpoint, pid)) from None
        except pidlock.LockUnstable:
            raise DeviceBusy(
                self.device, f"{self.endpoint}: its lock file keeps changing"
            ) from None
        except OSError as exc:
            why = exc.strerror or str(exc)
            raise DeviceBusy(
                self.device, f"{self.endpoint}: cannot take its lock file {self.path}: {why}"
            ) from None

    def release(self) -> None:
        """Unlock (a system-wide lock file is emptied and kept; a per-user one is removed while
        still held); idempotent."""
        fd, self._fd = self._fd, None
        if fd is None:
            return
        if not self.shared:
            pidlock.release(fd, self.path)
            return
        try:
            os.ftruncate(fd, 0)
            st = os.fstat(fd)
            if st.st_uid == os.geteuid() and st.st_ino == os.stat(self.path).st_ino:
                os.unlink(self.path)  # ours to remove (the sticky bit keeps others' files)
        except OSError:
            pass
        finally:
            os.close(fd)

    def __del__(self) -> None:
        if getattr(self, "_fd", None) is not None:
            try:
                os.close(self._fd)  # type: ignore[arg-type]
            except OSError:
                pass
