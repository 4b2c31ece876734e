"""One process per device: exclusive serial opens and advisory locks for network endpoints.

Issue 15: a second ``acquire --config`` on the same devices read the first run's servo replies
and switched its lamp off. Every driver therefore *claims* its device before it sends a byte:

- serial ports (goniometer bus, detector) are opened with pyserial's ``exclusive=True``, which
  on POSIX is ``fcntl.flock(LOCK_EX | LOCK_NB)`` on the port's file;
- a Modbus endpoint has no such thing, so :class:`EndpointLock` takes an advisory
  ``flock(LOCK_EX | LOCK_NB)`` on a lock file named after the endpoint, under
  ``$MICROBRDF_LOCK_DIR`` or ``platformdirs.user_cache_dir("microbrdf")/locks``, holding the
  holder's PID. It is held while connected and released on close; a killed holder's lock is
  free (the kernel drops a flock with its process).

A device held by another process is :class:`drivers.errors.DeviceBusy`, one line naming the port
or endpoint and the holder's PID when it can be known (``/proc/locks`` for a serial port).
"""

from __future__ import annotations

import os
import re
from pathlib import Path

from common import pidlock
from drivers.errors import DeviceBusy

ENV_LOCK_DIR = "MICROBRDF_LOCK_DIR"


def lock_dir() -> Path:
    """Where endpoint lock files live (created on demand)."""
    env = os.environ.get(ENV_LOCK_DIR)
    if env:
        return Path(env)
    import platformdirs

    return Path(platformdirs.user_cache_dir("microbrdf")) / "locks"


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
    """``"<what> is in use by another process (PID n)"`` — the one line a refusal prints."""
    who = f" (PID {pid})" if pid not in (None, "", "unknown") else ""
    return f"{what} is in use by another process{who}; stop it first"


def _safe_name(endpoint: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", endpoint).strip("_") + ".lock"


class EndpointLock:
    """An exclusive, non-blocking advisory lock on one endpoint (``"tcp 127.0.0.1:5020"``)."""

    def __init__(self, device: str, endpoint: str) -> None:
        self.device = device
        self.endpoint = endpoint
        self.path = lock_dir() / _safe_name(endpoint)
        self._fd: int | None = None

    @property
    def held(self) -> bool:
        return self._fd is not None

    def acquire(self) -> None:
        """Take the lock or raise :class:`DeviceBusy` naming the endpoint and holder (no wait)."""
        if self._fd is not None:
            return
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            self._fd, _ = pidlock.take(self.path)
        except pidlock.LockHeld as held:
            raise DeviceBusy(self.device, busy_text(self.endpoint, held.pid)) from None
        except pidlock.LockUnstable:
            raise DeviceBusy(
                self.device, f"{self.endpoint}: its lock file keeps changing"
            ) from None

    def release(self) -> None:
        """Remove the lock file (while still holding it) and unlock; idempotent."""
        fd, self._fd = self._fd, None
        pidlock.release(fd, self.path)

    def __del__(self) -> None:
        if getattr(self, "_fd", None) is not None:
            try:
                os.close(self._fd)  # type: ignore[arg-type]
            except OSError:
                pass
