"""Atomic outputs (issue 27): a command's files appear complete, all together, or not at all.

A command stages each output under a temporary name in the output's own folder (so the final
rename is a rename, never a copy across file systems), writes it there, and on success
:meth:`Outputs.commit` fsyncs every staged file, renames each into place and fsyncs the folders.
If the command fails — bad input found late, a full or read-only file system, an exception, a
Ctrl-C — :meth:`Outputs.abort` removes every temporary file and no final path is touched: no
partial file, no profile left behind by a report that could not be written, no ``.tmp``.

An output that names one of the command's inputs (``convert X --out X``) is refused before any
work (:meth:`Outputs.add`), as is an output that is a folder or lies in a folder that does not
exist. Write errors become one :class:`InputError` line naming the output and the reason
("No space left on device", "Read-only file system").

Use::

    with Outputs(inputs=[args.input]) as out:
        tmp = out.add(args.out, "--out")          # checked now; nothing created yet
        ...                                       # the work
        write_csv(tmp, ...)                       # the writer creates the temporary file
    # leaving the block without an exception commits; with one, aborts
"""

from __future__ import annotations

import argparse
import os
import re
import secrets
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path

from common.errors import InputError

TMP_TAG = ".tmp"


def temporary_name(final: Path) -> Path:
    """A fresh name beside ``final`` that keeps its suffix (writers such as matplotlib choose
    the format from it): ``.NAME.<random>.tmp.SUFFIX``."""
    return final.with_name(f".{final.name}.{secrets.token_hex(6)}{TMP_TAG}{final.suffix}")


def _same(a: Path, b: Path) -> bool:
    try:
        if a.exists() and b.exists():
            return os.path.samefile(a, b)
    except OSError:
        pass
    return a.resolve() == b.resolve()


_H5_MESSAGE = re.compile(r"error message = '([^']+)'")
_H5_ERRNO = re.compile(r"errno = (\d+)")


def describe(exc: BaseException) -> str:
    """Why a write failed, in a few words: the OS's reason ("No space left on device",
    "Read-only file system"), also from inside h5py's long messages."""
    text = str(exc)
    m = _H5_MESSAGE.search(text)
    if m:
        return m.group(1)
    m = _H5_ERRNO.search(text)
    if m:
        return os.strerror(int(m.group(1)))
    if isinstance(exc, OSError) and exc.strerror:
        return exc.strerror
    if isinstance(exc, OSError) and exc.errno:
        return os.strerror(exc.errno)
    return text.split("\n", 1)[0][:200] or type(exc).__name__


_why = describe


def fsync_file(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY | os.O_CLOEXEC)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY | os.O_CLOEXEC)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:  # some file systems cannot fsync a folder; the rename is done
        pass
    finally:
        os.close(fd)


class Outputs:
    """The output files of one command run (see the module docstring)."""

    def __init__(self, inputs: Iterable[str | Path | None] = ()) -> None:
        self.inputs = [Path(p) for p in inputs if p is not None]
        self.staged: list[tuple[Path, Path, str]] = []  # (final, temporary, option)

    # ------------------------------------------------------------------ staging
    def check(self, final: str | Path, option: str = "--out") -> Path:
        """Refuse an output that is an input, a folder, a second use of another output, or in
        a folder that does not exist; the path."""
        final = Path(final)
        for inp in self.inputs:
            if _same(final, inp):
                raise InputError(
                    f"{final}: {option} names the input {inp}; write the output to another file"
                )
        for other, _tmp, opt in self.staged:
            if _same(final, other):
                raise InputError(f"{final}: {option} names the same file as {opt}")
        if final.is_dir():
            raise InputError(f"{final}: {option} is a directory, not a file")
        parent = final.parent
        if not parent.is_dir():
            raise InputError(f"{final}: {option}: the folder {parent} does not exist")
        return final

    def add(self, final: str | Path, option: str = "--out") -> Path:
        """Check ``final`` and stage it; the temporary path to write (not created here)."""
        final = self.check(final, option)
        tmp = temporary_name(final)
        self.staged.append((final, tmp, option))
        return tmp

    def temporary(self, final: str | Path) -> Path:
        """The temporary path staged for ``final``."""
        final = Path(final)
        for f, tmp, _opt in self.staged:
            if f == final:
                return tmp
        raise KeyError(final)

    def write_text(self, final: str | Path, text: str, option: str = "--out") -> None:
        self.write_bytes(final, text.encode("utf-8"), option)

    def write_bytes(self, final: str | Path, data: bytes, option: str = "--out") -> None:
        """Stage ``final`` (if it is not yet) and write ``data`` to its temporary file."""
        final = Path(final)
        try:
            tmp = self.temporary(final)
        except KeyError:
            tmp = self.add(final, option)
        try:
            with open(tmp, "wb") as fh:
                fh.write(data)
        except OSError as exc:
            raise InputError(f"{final}: cannot write ({_why(exc)})") from None

    def real_name(self, text: str) -> str:
        """``text`` (an error message) with every temporary name replaced by its final one."""
        for final, tmp, _opt in self.staged:
            text = text.replace(str(tmp), str(final))
        return text

    # ------------------------------------------------------------------ the end
    def commit(self) -> None:
        """fsync every written temporary file, rename each into place, fsync the folders. A
        staged output that was not written is left alone. On an error nothing is renamed."""
        written = [(f, t) for f, t, _o in self.staged if os.path.lexists(t)]
        try:
            for final, tmp in written:
                try:
                    fsync_file(tmp)
                except OSError as exc:
                    raise InputError(f"{final}: cannot write ({_why(exc)})") from None
            for final, tmp in written:
                try:
                    os.replace(tmp, final)
                except OSError as exc:
                    raise InputError(f"{final}: cannot write ({_why(exc)})") from None
        except BaseException:
            self.abort()
            raise
        for folder in {f.parent for f, _t in written}:
            fsync_dir(folder)
        self.staged.clear()

    def abort(self) -> None:
        """Remove every temporary file; no final path is touched."""
        for _final, tmp, _opt in self.staged:
            try:
                os.unlink(tmp)
            except FileNotFoundError:
                pass
            except IsADirectoryError:  # a writer that made a folder of it
                import shutil

                shutil.rmtree(tmp, ignore_errors=True)
            except OSError:
                pass
        self.staged.clear()

    def __enter__(self) -> Outputs:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.commit()
        else:
            self.abort()


def write_atomic(path: str | Path, data: bytes | str, inputs: Iterable[str | Path] = ()) -> None:
    """One file, atomically (see :class:`Outputs`)."""
    with Outputs(inputs) as out:
        if isinstance(data, str):
            out.write_text(path, data)
        else:
            out.write_bytes(path, data)


def _failed_output(out: Outputs, exc: OSError) -> str:
    """The final name of the output a write error is about: the one the error names, else the
    last one whose temporary file was begun (the writer that failed)."""
    for final, tmp, _opt in out.staged:
        if exc.filename is not None and str(tmp) == str(exc.filename):
            return str(final)
    if exc.filename is not None:
        return str(exc.filename)
    begun = [(os.stat(t).st_mtime_ns, str(f)) for f, t, _o in out.staged if os.path.exists(t)]
    if begun:
        return max(begun)[1]
    return ", ".join(str(f) for f, _t, _o in out.staged) or "output"


def run_with_outputs(
    args: argparse.Namespace,
    outputs: Mapping[str, str],
    inputs: Iterable[str | Path | None],
    run: Callable[[argparse.Namespace], int],
) -> int:
    """Run a command's ``run(args)`` with its output paths (``args.<attr>`` for each
    ``attr → option`` of ``outputs`` that is given) staged: ``run`` sees temporary paths (same
    folders, same suffixes) and writes them as it always did; exit status 0 commits them all,
    anything else (a status, InputError, OSError, Ctrl-C) removes them, so nothing is written
    when the command fails. An output that names an input is refused before ``run`` starts.
    Messages name the final paths; a write error (full or read-only file system) is one
    InputError line."""
    staged = argparse.Namespace(**vars(args))
    staged.final_outputs = {}  # attr → the final path, for what the command prints
    out = Outputs(inputs)
    for attr, option in outputs.items():
        final = getattr(args, attr, None)
        if final is not None:
            setattr(staged, attr, out.add(final, option))
            staged.final_outputs[attr] = Path(final)
    try:
        code = run(staged)
    except InputError as exc:
        message = out.real_name(str(exc))
        out.abort()
        raise InputError(message) from None
    except OSError as exc:
        message = out.real_name(f"{_failed_output(out, exc)}: cannot write ({describe(exc)})")
        out.abort()
        raise InputError(message) from None
    except BaseException:
        out.abort()
        raise
    if code == 0:
        out.commit()
    else:
        out.abort()
    return code
