"""The ``microbrdf`` command line.

Each subcommand lives in its own module under :mod:`app.commands`, which defines
``register(subparsers)`` (adding its parser and setting ``func``) and ``run(args) -> int``.
Modules are discovered, so adding a command needs no edit here.

Exit status: 0 success, 2 bad input (one line on stderr naming the file and the problem),
1 a device or run failure that was stopped safely (also one line).
"""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys
from collections.abc import Sequence

from app import __version__
from common.blas import pin_blas
from estimation.errors import InputError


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
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the console script; returns the exit status."""
    pin_blas()  # before any command loads numpy's BLAS (an entry point, not an import, pins)
    try:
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
        print("microbrdf: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # device and run failures carry their own one-line message
        from drivers.errors import DeviceBusy, DeviceError

        if isinstance(exc, DeviceBusy):  # another process holds a device: nothing was sent
            print(f"microbrdf: {exc}", file=sys.stderr)
            return 2
        if isinstance(exc, DeviceError):
            print(f"microbrdf: {exc}", file=sys.stderr)
            return 1
        raise


if __name__ == "__main__":
    sys.exit(main())
