"""kill -9 at 30 seeded moments across a new run and its resumes, then a resume to the end
(issue 15): after every kill the session opens, holds no duplicate, and every point it stored
before is byte-identical; at the end completed == reachable with 0 duplicates.

The moments are drawn from ``random.Random(SEED)``: half after the k-th stored point (plus a
sub-millisecond delay, so the kill lands inside the next point's write), half at a time after
the process starts (so some land in start-up: the resume's recovery, the file's reopening and
the SWMR switch, the window that issue 15 found unprotected). The child is the engine with the
real SessionWriter (tests/app/session_child.py); its devices are the in-test doubles, so a
kill lands in our session code, not in an emulator.
"""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

from app.plans import Limits, check_plan, paper_plan
from app.session import read_session, recover_session
from app.session.reader import SessionLeftOpen

ROOT = Path(__file__).resolve().parents[2]
SEED = 2026_12_19
KILLS = 30
STEP = 1.5  # 5995 reachable points: 30 kills do not finish the plan (about 2500 stored)


def _start(path: Path, mode: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "tests.app.session_child", str(path), mode, str(STEP), "0"],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )


def _kill_at(proc: subprocess.Popen, rng: random.Random) -> str:
    """Kill ``proc`` at a seeded moment; returns what the moment was."""
    if rng.random() < 0.5:
        k = rng.randint(1, 60)
        n = 0
        for line in proc.stdout:
            if line.startswith("stored"):
                n += 1
                if n >= k:
                    break
        time.sleep(rng.random() * 0.001)
        moment = f"after {n} stored"
    else:
        delay = rng.uniform(0.0, 1.5)
        time.sleep(delay)
        moment = f"{delay:.3f} s after start"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    proc.stdout.close()
    return moment


def _read_after_kill(path: Path, copy: Path):
    """The session as a reader finds it after a kill: read directly, or — left open by the
    killed writer — through ``recover`` into a copy (the original is left for the resume)."""
    try:
        return read_session(path)
    except SessionLeftOpen:
        recover_session(path, copy)
        return read_session(copy)


def _rows(session) -> dict[int, bytes]:
    """Each stored point's row as bytes, by plan index."""
    return {int(r["plan_index"]): r.tobytes() for r in session.points}


def test_thirty_kills_across_acquire_and_resume_lose_and_change_nothing(tmp_path):
    rng = random.Random(SEED)
    path = tmp_path / "k.h5"
    reachable = {p.index for p in check_plan(paper_plan(STEP), Limits()).reachable}
    kept: dict[int, bytes] = {}
    proc = _start(path, "new")
    moments = []
    for kill in range(KILLS):
        moment = _kill_at(proc, rng)
        moments.append(moment)
        if path.exists():
            s = _read_after_kill(path, tmp_path / f"copy{kill}.h5")
            assert s.duplicates == 0, f"kill {kill} ({moment}): {s.duplicates} duplicates"
            rows = _rows(s)
            lost = set(kept) - set(rows)
            assert not lost, f"kill {kill} ({moment}): lost {sorted(lost)[:5]}"
            changed = [i for i in kept if rows[i] != kept[i]]
            assert not changed, f"kill {kill} ({moment}): points {changed[:5]} changed"
            kept.update(rows)
            assert s.exit_status != "success", "the plan ended before the 30th kill"
        # killed before the file was created: a new run again
        proc = _start(path, "resume" if path.exists() else "new")
    out = proc.communicate(timeout=180)[0]
    assert "stop success" in out, out[-300:]
    assert len(kept) < len(reachable)  # the kills interrupted the plan, not its end
    assert sum(m.endswith("after start") for m in moments) >= 10
    final = read_session(path)
    assert final.duplicates == 0
    assert set(final.completed.tolist()) == reachable
    rows = _rows(final)
    assert all(rows[i] == b for i, b in kept.items()), "a point changed after the last resume"
    assert final.exit_status == "success"
