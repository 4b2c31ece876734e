"""One writer per session (issue 15): a second `acquire --force` or `--resume` onto a session
another process is writing is refused in one line naming its PID, exit 2, and the first run
keeps every point it reports; a lock left by a kill -9 is taken over. Real CLI processes."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from app.session import read_session
from app.session.lock import SessionBusy, SessionLock, lock_path
from tests.app.test_acquire_cli import (
    QUICK_SAMPLE,
    ROOT,
    _env,
    _points_in,
    calibrated_store,
    cli,
    info,
)

__all__ = ["calibrated_store"]  # the module's autouse fixture (a calibration store)


def _start(tmp_path: Path, out: Path) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "app", "acquire", "--simulated", "--speed", "real",
         "--step-deg", "10", "--sample", str(QUICK_SAMPLE), "--out", str(out), "--no-progress"],
        cwd=ROOT, env=_env(tmp_path), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip


def _wait_points(proc: subprocess.Popen, out: Path, n: int) -> None:
    deadline = time.monotonic() + 40
    while _points_in(out) < n:
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline, "the first run stored no points"
        time.sleep(0.2)


def test_second_writer_refused_naming_pid_and_first_run_keeps_its_points(tmp_path):
    out = tmp_path / "A.h5"
    first = _start(tmp_path, out)
    try:
        _wait_points(first, out, 3)
        assert lock_path(out).read_text().strip() == str(first.pid)
        for args in (
            ["acquire", "--simulated", "--step-deg", "10", "--out", str(out), "--force"],
            ["acquire", "--resume", str(out), "--speed", "fast"],
        ):
            r = cli(tmp_path, *args, "--no-progress", timeout=30)
            assert r.returncode == 2, (args, r.stdout, r.stderr)
            lines = r.stderr.strip().splitlines()
            assert len(lines) == 1 and lines[0].startswith("microbrdf: "), r.stderr
            assert f"PID {first.pid}" in lines[0] and str(out) in lines[0]
            assert "Traceback" not in r.stderr and "connecting" not in r.stdout
        first.send_signal(signal.SIGINT)  # a real-speed run is long: end it with Ctrl-C
        _, err = first.communicate(timeout=60)
    finally:
        if first.poll() is None:
            first.kill()
            first.communicate()
    assert first.returncode == 130, err
    i = info(out)  # the first run's session is whole: every point it says it keeps
    kept = int(err.rsplit(" keeps ", 1)[1].split()[0])
    assert i["status"] == "aborted" and i["completed"] == i["points"] == kept >= 3
    assert i["duplicates"] == 0
    assert not lock_path(out).exists()  # released (and removed) when the writer closed


def test_lock_of_a_killed_writer_is_taken_over_by_resume(tmp_path):
    out = tmp_path / "K.h5"
    first = _start(tmp_path, out)
    try:
        _wait_points(first, out, 3)
        first.send_signal(signal.SIGKILL)
        first.wait(10)
    finally:
        if first.poll() is None:
            first.kill()
        first.communicate()
    assert lock_path(out).exists()  # left behind, but its flock died with the process
    r = cli(tmp_path, "acquire", "--resume", str(out), "--speed", "fast", "--no-progress")
    assert r.returncode == 0, r.stderr
    s = read_session(out)
    assert s.exit_status == "success" and len(s.points) == 136


def test_lock_never_waits_and_names_this_pid(tmp_path):
    session = tmp_path / "x.h5"
    with SessionLock.acquire(session):
        child = subprocess.run(
            [sys.executable, "-c",
             "import sys; from app.session.lock import SessionLock\n"
             "try:\n    SessionLock.acquire(sys.argv[1])\nexcept Exception as e:\n"
             "    print(type(e).__name__, e)\n", str(session)],
            cwd=ROOT, capture_output=True, text=True, timeout=20,
        )  # fmt: skip
        assert child.stdout.startswith(SessionBusy.__name__), child
        assert f"PID {os.getpid()}" in child.stdout
    again = SessionLock.acquire(session)  # released: free again
    again.release()
    assert not lock_path(session).exists()
