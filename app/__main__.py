"""``python -m app``: the command line (app/cli.py).

Ctrl-C is one line and status 130 from the first line of the program's own code: the handler is
installed here, with the builtin ``_signal`` (no file to find), before ``app.cli`` and its
imports; app/cli.py then puts its own in place of it (issue 27 §8)."""

import _signal
import os
import sys


def _interrupted(signum, frame) -> None:  # noqa: ARG001 - a signal handler
    try:
        os.write(2, b"microbrdf: interrupted\n")
    finally:
        os._exit(130)


_interrupted.microbrdf_early = True  # type: ignore[attr-defined] - app/cli.py replaces it
if _signal.getsignal(_signal.SIGINT) is _signal.default_int_handler:
    _signal.signal(_signal.SIGINT, _interrupted)

from app.cli import main  # noqa: E402

sys.exit(main())
