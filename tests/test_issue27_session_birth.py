"""Issue 27 §1: a session file exists only once it is valid.

Seeded kills (SIGKILL) of a real ``acquire --simulated`` in the first 0.5 s after its
``SESSION.h5`` appears: at every such moment the file opens (``info``), and ``acquire --resume``
completes it with every planned point exactly once. No lock file is left once nothing holds it.
"""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.cli_run import cli_env, run_cli

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "tests" / "app" / "data" / "two-facets.csv"


_env = cli_env


def cli(cwd: Path, *argv: str, timeout: float = 180) -> subprocess.CompletedProcess:
    return run_cli(cwd, *argv, timeout=timeout)


def _kill_after_birth(tmp: Path, session: Path, delay_s: float) -> bool:
    """Start a new simulated session; SIGKILL it ``delay_s`` after the file appears. True if
    the file appeared (and the process was killed)."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "app", "acquire", "--simulated", "--step-deg", "10", "--yes",
         "--sample", str(SAMPLE), "--speed", "real", "--out", str(session), "--no-progress"],
        cwd=tmp, env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    try:
        t_end = time.monotonic() + 120
        while not session.exists():
            if proc.poll() is not None or time.monotonic() > t_end:
                return False
            time.sleep(0.0005)
        time.sleep(delay_s)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
        return True
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


@pytest.mark.parametrize("seed", range(6))
def test_a_kill_in_the_first_half_second_leaves_a_session_that_opens_and_resumes(tmp_path, seed):
    delay = random.Random(seed).uniform(0.0, 0.5)
    session = tmp_path / "s.h5"
    assert _kill_after_birth(tmp_path, session, delay), "the session never appeared"
    info = cli(tmp_path, "info", str(session), "--json")
    assert info.returncode == 0, f"delay {delay:.3f} s: {info.stderr}"
    # the kill needed the real clock (a fast run could end first); the resume need not
    r = cli(tmp_path, "acquire", "--resume", str(session), "--yes", "--speed", "fast",
            "--no-progress")  # fmt: skip
    assert r.returncode == 0, f"delay {delay:.3f} s: {r.stderr}"
    done = json.loads(cli(tmp_path, "info", str(session), "--json").stdout)
    assert done["completed"] == done["planned"] and done["duplicates"] == 0, done
    assert done["status"] == "success"
    leftovers = sorted(p.name for p in tmp_path.iterdir() if p.name != "s.h5")
    assert leftovers == [], leftovers  # no lock file, no temporary file


def test_a_kill_before_the_session_is_born_leaves_no_session(tmp_path):
    """Killed while the lock is held but before the file is complete: no SESSION.h5 (nothing
    that the commands would refuse), and the next run on that name takes over and leaves only
    its session."""
    session = tmp_path / "s.h5"
    lock = tmp_path / "s.h5.lock"
    proc = subprocess.Popen(
        [sys.executable, "-m", "app", "acquire", "--simulated", "--step-deg", "10", "--yes",
         "--sample", str(SAMPLE), "--out", str(session), "--no-progress"],
        cwd=tmp_path, env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    try:
        t_end = time.monotonic() + 120
        while not lock.exists() and proc.poll() is None and time.monotonic() < t_end:
            time.sleep(0.0005)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert not session.exists()
    assert [p for p in tmp_path.iterdir() if p.suffix == ".h5"] == []
    r = cli(tmp_path, "acquire", "--simulated", "--step-deg", "10", "--yes", "--sample",
            str(SAMPLE), "--out", str(session), "--no-progress")  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert sorted(os.listdir(tmp_path)) == ["s.h5"]


def test_a_stale_lock_file_left_by_a_kill_is_removed_by_the_next_reader(tmp_path):
    session = tmp_path / "s.h5"
    r = cli(tmp_path, "acquire", "--simulated", "--step-deg", "30", "--yes", "--sample",
            str(SAMPLE), "--out", str(session))  # fmt: skip
    assert r.returncode == 0, r.stderr
    lock = tmp_path / "s.h5.lock"
    lock.write_text("999999999")  # as a SIGKILLed writer leaves it: nobody holds it
    assert cli(tmp_path, "info", str(session)).returncode == 0
    assert not lock.exists()
