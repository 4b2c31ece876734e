"""A session a crash left open (issue 15, part 2): `info` says so in one line and names
`microbrdf recover`; `recover` writes a readable copy beside it and never touches the original;
`acquire --resume` recovers it and completes it. The crash is a real kill -9 of a process that
had the file open for writing outside SWMR mode (the resume window the issue found)."""

from __future__ import annotations

import dataclasses
import hashlib
import subprocess
import sys
import time
from pathlib import Path

import pytest

from app.session import read_session, write_session
from app.session.superblock import read_superblock
from tests.app.test_acquire_cli import QUICK_SAMPLE, ROOT, calibrated_store, cli

__all__ = ["calibrated_store"]

_OPENER = """
import sys, time, h5py
from app.session.layout import LIBVER
f = h5py.File(sys.argv[1], "r+", libver=LIBVER)
print("open", flush=True)
time.sleep(60)
"""


def _crash_open(path: Path) -> None:
    """kill -9 a process holding ``path`` open read-write without SWMR: the flags stay set."""
    proc = subprocess.Popen(
        [sys.executable, "-c", _OPENER, str(path)], cwd=ROOT, stdout=subprocess.PIPE, text=True
    )
    try:
        assert proc.stdout.readline().strip() == "open"
    finally:
        proc.kill()
        proc.wait(10)
    assert read_superblock(path).flags != 0


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def whole(calibrated_store, tmp_path_factory) -> Path:
    """One whole simulated session at 10 deg (the real command line); each test cuts a copy."""
    tmp = tmp_path_factory.mktemp("whole")
    out = tmp / "whole.h5"
    r = cli(tmp, "acquire", "--simulated", "--step-deg", "10", "--sample", str(QUICK_SAMPLE),
            "--out", str(out), "--no-progress")  # fmt: skip
    assert r.returncode == 0, r.stderr
    return out


def _session(tmp_path: Path, whole: Path, keep: int) -> Path:
    """A copy of the simulated session at 10 deg holding its first ``keep`` points, then
    crashed open."""
    out = tmp_path / "s.h5"
    s = read_session(whole)
    cut = dataclasses.replace(s, points=s.points[:keep])
    write_session(cut, out, exit_status="running", exit_reason="")
    _crash_open(out)
    return out


def _one_line(stderr: str) -> str:
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("microbrdf: "), stderr
    assert "Traceback" not in stderr
    return lines[0]


def test_info_names_recover_and_recover_writes_a_copy_beside_it(tmp_path, whole):
    out = _session(tmp_path, whole, 40)
    before = _digest(out)
    r = cli(tmp_path, "info", str(out))
    assert r.returncode == 2
    line = _one_line(r.stderr)
    assert "left open" in line and f"microbrdf recover {out}" in line
    r = cli(tmp_path, "recover", str(out))
    assert r.returncode == 0, r.stderr
    copy = tmp_path / "s.recovered.h5"
    assert r.stdout.strip() == (
        f"recovered 40 points and {len(read_session(copy).log)} log lines into {copy}"
    )
    assert _digest(out) == before  # the original is untouched
    assert len(read_session(copy).points) == 40
    r = cli(tmp_path, "recover", str(out))  # the copy exists: refused, not overwritten
    assert r.returncode == 2 and "--force" in _one_line(r.stderr)
    r = cli(tmp_path, "recover", str(out), "--out", str(tmp_path / "other.h5"))
    assert r.returncode == 0 and len(read_session(tmp_path / "other.h5").points) == 40
    assert _digest(out) == before


def test_resume_recovers_a_crashed_session_and_completes_it(tmp_path, whole):
    out = _session(tmp_path, whole, 40)
    t0 = time.monotonic()
    r = cli(tmp_path, "acquire", "--resume", str(out), "--speed", "fast", "--no-progress")
    assert r.returncode == 0, r.stderr
    assert "recovered 40 points of a session a crash left open" in r.stdout
    assert time.monotonic() - t0 < 60
    s = read_session(out)
    assert s.exit_status == "success" and len(s.points) == 136
    assert len(set(int(i) for i in s.points["plan_index"])) == 136
    assert (tmp_path / "s.h5.damaged").exists()  # the crashed original, kept
