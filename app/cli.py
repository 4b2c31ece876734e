"""The ``microbrdf`` command line.

Each subcommand lives in its own module under :mod:`app.commands`, which defines
``register(subparsers)`` (adding its parser and setting ``func``) and ``run(args) -> int``.
Modules are discovered, so adding a command needs no edit here.

Exit status: 0 success, 2 bad input (one line on stderr naming the file and the problem),
1 a device or run failure that was stopped safely (also one line).
"""

from __future__ import annotations

import _signal  # builtin (no file to find): the handler below goes in before any other import
import os  # os and sys: imported by the interpreter's start-up already
import sys


def _interrupted(signum=None, frame=None) -> None:  # noqa: ARG001 - a signal handler
    """Ctrl-C outside :func:`main`'s work (the imports at start-up, the way out): one line and
    exit status 130, never a KeyboardInterrupt traceback (issue 27)."""
    try:
        os.write(2, b"microbrdf: interrupted\n")
    finally:
        os._exit(130)


def _is_entry_point() -> bool:
    """This process is the program (``microbrdf``, ``python -m app``), not a test or a worker
    that imports the command line."""
    main = sys.modules.get("__main__")
    spec = getattr(main, "__spec__", None)
    if spec is not None and spec.name in ("app.__main__", "app.cli"):
        return True
    return os.path.basename(getattr(main, "__file__", "") or "") == "microbrdf"


_ENTRY = _is_entry_point()
# first of all, before the imports below (numpy, scipy, numba take a second or more); in place
# of Python's default or of app/__main__.py's own early handler (the same, earlier still)
_held = _signal.getsignal(_signal.SIGINT)
if _ENTRY and (_held is _signal.default_int_handler or getattr(_held, "microbrdf_early", False)):
    _signal.signal(_signal.SIGINT, _interrupted)

import argparse  # noqa: E402
import importlib  # noqa: E402
import pkgutil  # noqa: E402
import signal  # noqa: E402
from collections.abc import Sequence  # noqa: E402

from app import __version__  # noqa: E402
from common.blas import pin_blas  # noqa: E402
from common.numbers import ascii_float, ascii_int  # noqa: E402
from estimation.errors import InputError  # noqa: E402


class UsageError(Exception):
    """Raised by the parser instead of printing usage and exiting."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # noqa: D401 - argparse API
        raise UsageError(f"{self.prog}: {message}")


def build_parser() -> argparse.ArgumentParser:
    """The full parser with every discovered subcommand."""
    parser = _Parser(
        prog="microbrdf",
        description=(
            "Acquire an in-plane BRDF on a servo goniometer and estimate the micro-scale "
            "structure of mirror facets that produces it."
        ),
    )
    parser.add_argument("--version", action="version", version=f"microbrdf {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    import app.commands as commands

    for info in sorted(pkgutil.iter_modules(commands.__path__), key=lambda m: m.name):
        if info.name.startswith("_"):
            continue
        module = importlib.import_module(f"app.commands.{info.name}")
        module.register(sub)
    _ascii_numbers(parser)
    return parser


def _ascii_numbers(parser: argparse.ArgumentParser) -> None:
    """Every ``type=float``/``type=int`` option of every command takes the one number grammar
    (common/numbers.py: ASCII digits only, so "１0" is refused as CSV and TOML readers refuse it;
    each option then checks its own range)."""
    for action in parser._actions:
        if action.type is float:
            action.type = ascii_float
        elif action.type is int:
            action.type = ascii_int
        if isinstance(action, argparse._SubParsersAction):
            for sub in set(action.choices.values()):
                _ascii_numbers(sub)


#: how long the way out of a Ctrl-C may take (a local Dask cluster stops in a few seconds)
#: before the program ends anyway: a KeyboardInterrupt raised inside a library's lock or
#: thread join must not leave a process that never exits
INTERRUPT_GRACE_S = 20.0
_said = False  # "interrupted" was printed


def _keyboard_interrupt(signum=None, frame=None) -> None:  # noqa: ARG001 - a signal handler
    """Ctrl-C while a command runs: a KeyboardInterrupt (the command's clean-up runs on the
    way out), with a watchdog that ends the program after INTERRUPT_GRACE_S if it hangs."""
    import threading

    def force() -> None:
        if not _said:
            os.write(2, b"microbrdf: interrupted\n")
        os._exit(130)

    timer = threading.Timer(INTERRUPT_GRACE_S, force)
    timer.daemon = True
    timer.start()
    raise KeyboardInterrupt


def _exit_interrupted() -> int:
    """Status 130 after a KeyboardInterrupt that the command let through (its own clean-up
    done on the way). The program ends here, its exit handlers run: a KeyboardInterrupt raised
    inside an import that a C extension runs with ``PyRun_String`` (scipy's, at start-up) makes
    CPython re-raise SIGINT at exit, whatever caught it, and the status would be -2 with its
    message already printed. In-process callers (tests) just get 130."""
    if not _ENTRY:
        return 130
    import atexit

    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):
            pass
    atexit._run_exitfuncs()
    os._exit(130)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the console script; returns the exit status."""
    pin_blas()  # before any command loads numpy's BLAS (an entry point, not an import, pins)
    try:
        if signal.getsignal(signal.SIGINT) is _interrupted:
            # from here on Ctrl-C is a KeyboardInterrupt, which the commands turn into a safe
            # stop (lamp off, motion halted, outputs removed) and then status 130
            signal.signal(signal.SIGINT, _keyboard_interrupt)
        parser = build_parser()
        args = parser.parse_args(argv)
        if not getattr(args, "func", None):
            parser.print_help()
            return 2
        return int(args.func(args) or 0)
    except UsageError as exc:
        print(str(exc), file=sys.stderr)
        return 2
    except InputError as exc:
        print(f"microbrdf: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # `microbrdf info S.h5 | head`: the reader left; say nothing
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1
    except KeyboardInterrupt:
        global _said
        _said = True
        print("microbrdf: interrupted", file=sys.stderr)
        return _exit_interrupted()
    except Exception as exc:  # device and run failures carry their own one-line message
        from drivers.errors import DeviceBusy, DeviceError

        if isinstance(exc, DeviceBusy):  # another process holds a device: nothing was sent
            print(f"microbrdf: {exc}", file=sys.stderr)
            return 2
        if isinstance(exc, DeviceError):
            print(f"microbrdf: {exc}", file=sys.stderr)
            return 1
        raise
    finally:
        # the way out (the interpreter's shutdown) is start-up again: one line, 130
        if _ENTRY and signal.getsignal(signal.SIGINT) is _keyboard_interrupt:
            signal.signal(signal.SIGINT, _interrupted)


if __name__ == "__main__":
    sys.exit(main())
