"""Issue 27 §8: Ctrl-C in the first moments of the command line (while its imports run), timed
from the process's start rather than from a sign that the program's code is running.

The command line installs its handler as the first thing its code does (``app/cli.py``, before
any import of its own): from then on a SIGINT is one line, ``microbrdf: interrupted``, and
status 130. Before that moment the interpreter itself is starting (its ``site`` module, the
``.pth`` files of the environment — with an editable install, setuptools' path finder — about
10-35 ms here) and no code of the project has run yet: a SIGINT there is CPython's to report
(status -2 before its own handler is in place; after it a ``KeyboardInterrupt`` from inside
``site``, a "Fatal Python error: init_sys_streams", or, raised inside an import lock's weakref
callback, an interrupt CPython reports as "Exception ignored" and loses: the program then
starts and a second Ctrl-C ends it). The test accepts these only when no frame of the reported
traceback is the project's (the program's own handler, once in place, exits from the signal
handler itself, and the KeyboardInterrupt that ``main`` raises has a watchdog, so neither can be
lost), and requires the clean line and 130 for every interrupt that came later.
"""

from __future__ import annotations

import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.cli_run import cli_env

ROOT = Path(__file__).resolve().parents[1]
PROJECT = tuple(str(ROOT / p) for p in ("app", "common", "drivers", "estimation", "calibration"))
DELAYS = [0.01, 0.015, 0.02, 0.03, 0.04, 0.05, 0.07, 0.1, 0.15, 0.2, 0.3]


def _frames(err: str) -> list[str]:
    return re.findall(r'^\s*File "([^"]+)"', err, re.M)


def _interrupt_after(delay: float) -> tuple[int, str, bool]:
    """(status, stderr, whether the first SIGINT was lost and a second one ended it)."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "app", "experiment", "--sections", "100000", "--step-deg", "5"],
        cwd=ROOT, env=cli_env(), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    lost = False
    try:
        time.sleep(delay)
        proc.send_signal(signal.SIGINT)
        try:
            _out, err = proc.communicate(timeout=10)  # < the 20 s watchdog
        except subprocess.TimeoutExpired:
            lost = True  # CPython's import machinery ate it (see the test below)
            proc.send_signal(signal.SIGINT)
            _out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    return proc.returncode, err, lost


@pytest.mark.parametrize("delay", DELAYS)
def test_ctrl_c_at_any_early_moment_is_the_programs_one_line_or_before_its_code(delay):
    rc, err, lost = _interrupt_after(delay)
    if lost:
        # a KeyboardInterrupt CPython raised in its start-up inside an import lock's weakref
        # callback is "ignored" and lost. The program's own handler cannot be lost (it exits
        # from the signal handler itself), so the second interrupt is its clean line and 130
        first, _, last = err.rpartition("microbrdf: interrupted")
        assert rc == 130 and last.strip() == "", (rc, err)
        assert "Exception ignored" in first and "KeyboardInterrupt" in first, err
        assert [f for f in _frames(first) if f.startswith(PROJECT)] == [], err
        return
    if rc == 130:
        assert err.strip().splitlines() == ["microbrdf: interrupted"], err
        return
    # the interpreter's own start-up: nothing of ours had run
    assert "microbrdf: interrupted" not in err, err
    ours = [f for f in _frames(err) if f.startswith(PROJECT)]
    assert ours == [], f"delay {delay}: the program's code ran, yet: rc {rc}\n{err}"
    assert rc == -signal.SIGINT or "KeyboardInterrupt" in err, (rc, err)


def test_from_the_tenth_of_a_second_on_it_is_always_the_clean_line():
    """Past the interpreter's start-up (the slowest seen here: 35 ms; ten times that for a
    loaded machine), every interrupt is the program's: one line, status 130."""
    for delay in (0.3, 0.5):
        rc, err, lost = _interrupt_after(delay)
        assert rc == 130 and not lost, (delay, rc, err)
        assert err.strip().splitlines() == ["microbrdf: interrupted"], err
