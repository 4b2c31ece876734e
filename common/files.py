"""Bounded reads of input files (issue 27): a regular file, at most so many bytes and lines.

Every reader of a user-given file (the CSV readers, calibration records, TOML configs, height
fields, the session files) goes through here *before* it parses, so a symlink to ``/dev/zero``,
a FIFO or a multi-gigabyte file is refused in one line instead of growing memory until the
kernel kills the process (or, for a FIFO, waiting forever):

- the file is opened with ``O_NONBLOCK`` (opening a FIFO does not wait for a writer) and
  ``fstat``-ed: anything but a regular file is an :class:`InputError` naming it;
- a regular file larger than the reader's limit is refused from its size, before a byte is read;
  the read itself stops at the limit too (a file that grows while it is read);
- ``max_lines``: the lines are counted in the bytes before any parsing.

Missing files, directories and permission problems stay :class:`OSError`
(``FileNotFoundError``, ``IsADirectoryError``, ``PermissionError``) so each reader keeps its own
wording for them ("config file not found", ...).
"""

from __future__ import annotations

import errno
import os
import stat
from pathlib import Path

from common.errors import InputError

KiB = 1 << 10
MiB = 1 << 20
GiB = 1 << 30


def size_text(n: int) -> str:
    """``n`` bytes as people say it: 64 MiB, 512 KiB, 100 bytes."""
    for unit, name in ((GiB, "GiB"), (MiB, "MiB"), (KiB, "KiB")):
        if n >= unit and n % unit == 0:
            return f"{n // unit} {name}"
    return f"{n:,} bytes"


def _kind(mode: int) -> str:
    if stat.S_ISCHR(mode):
        return "a character device"
    if stat.S_ISBLK(mode):
        return "a block device"
    if stat.S_ISFIFO(mode):
        return "a FIFO (named pipe)"
    if stat.S_ISSOCK(mode):
        return "a socket"
    return "not a regular file"


def _refuse_special(path: Path, st: os.stat_result, what: str) -> None:
    if stat.S_ISDIR(st.st_mode):
        raise IsADirectoryError(errno.EISDIR, os.strerror(errno.EISDIR), str(path))
    if not stat.S_ISREG(st.st_mode):
        raise InputError(f"{path}: is {_kind(st.st_mode)}, not a regular file (give a {what})")


def _refuse_size(path: Path, size: int, max_bytes: int, what: str) -> None:
    if size > max_bytes:
        raise InputError(
            f"{path}: too large: {size:,} bytes, more than a {what} may have "
            f"({size_text(max_bytes)})"
        )


def open_regular(path: str | Path, what: str = "file", max_bytes: int | None = None) -> int:
    """An O_RDONLY file descriptor of ``path`` once it is known to be a regular file (of at most
    ``max_bytes``); the caller closes it. OSError for a missing file or a directory."""
    p = Path(path)
    fd = os.open(p, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)
    try:
        st = os.fstat(fd)
        _refuse_special(p, st, what)
        if max_bytes is not None:
            _refuse_size(p, st.st_size, max_bytes, what)
        os.set_blocking(fd, True)
    except BaseException:
        os.close(fd)
        raise
    return fd


def check_regular(path: str | Path, what: str = "file", max_bytes: int | None = None) -> int:
    """The size of ``path`` once it is known to be a regular file (of at most ``max_bytes``)."""
    fd = open_regular(path, what, max_bytes)
    try:
        return os.fstat(fd).st_size
    finally:
        os.close(fd)


def read_bytes(path: str | Path, max_bytes: int, what: str = "file") -> bytes:
    """The bytes of a regular file of at most ``max_bytes`` (see the module docstring)."""
    p = Path(path)
    fd = open_regular(p, what, max_bytes)
    try:
        chunks: list[bytes] = []
        total = 0
        while True:
            chunk = os.read(fd, min(max_bytes + 1 - total, 4 * MiB))
            if not chunk:
                break
            chunks.append(chunk)
            total += len(chunk)
            if total > max_bytes:  # it grew while we read
                _refuse_size(p, total, max_bytes, what)
        return b"".join(chunks)
    finally:
        os.close(fd)


#: every line boundary of :meth:`str.splitlines` but ``\r\n`` (counted once, below)
_BREAKS = ("\n", "\r", "\x0b", "\x0c", "\x1c", "\x1d", "\x1e", "\x85", "\u2028", "\u2029")


def count_lines(text: str) -> int:
    """``len(text.splitlines())`` without making the list (C-speed counts of each boundary)."""
    n = sum(text.count(c) for c in _BREAKS) - text.count("\r\n")
    return n + (1 if text and not text.endswith(_BREAKS) else 0)


def check_lines(path: str | Path, text: str, max_lines: int, what: str = "file") -> None:
    """Refuse ``text`` (of ``path``) if it holds more than ``max_lines`` lines (as
    :meth:`str.splitlines` counts them: a file of form feeds is as many lines)."""
    n = count_lines(text)
    if n > max_lines:
        raise InputError(
            f"{path}: too large: {n:,} lines, more than a {what} may have ({max_lines:,})"
        )


def read_text(
    path: str | Path,
    max_bytes: int,
    what: str = "file",
    *,
    max_lines: int | None = None,
    encoding: str = "utf-8",
) -> str:
    """The text of a regular file of at most ``max_bytes`` (and ``max_lines``), decoded
    (``UnicodeDecodeError`` as from :meth:`pathlib.Path.read_text`)."""
    text = read_bytes(path, max_bytes, what).decode(encoding)
    if max_lines is not None:
        check_lines(path, text, max_lines, what)
    return text
