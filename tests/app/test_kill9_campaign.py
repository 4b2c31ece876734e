"""kill -9 at 30 seeded moments across a new run and its resumes, then a resume to the end
(issue 15): after every kill the session opens, holds no duplicate, and every point it stored
before is byte-identical; at the end completed == reachable with 0 duplicates.

The moments are drawn from ``random.Random(SEED)``: half after the k-th stored point (plus a
sub-millisecond delay, so the kill lands inside the next point's write), half at a time after
the process starts (so some land in start-up: the resume's recovery, the file's reopening and
the SWMR switch, the window that issue 15 found unprotected). The child is the engine with the
real SessionWriter (tests/app/session_child.py); its devices are the in-test doubles, so a
kill lands in our session code, not in an emulator. The children are forked from a
multiprocessing forkserver that imported the child's modules once: a kill -9 of a process all
the same, without 31 interpreter start-ups.
"""

from __future__ import annotations

import contextlib
import math
import multiprocessing
import os
import random
import select
import signal
import time
from pathlib import Path

import pytest

from app.plans import Limits, check_plan, paper_plan
from app.session import read_session, recover_session
from app.session.reader import SessionLeftOpen

SEED = 2026_12_19
KILLS = 30
#: no kill waits for more stored points than this, so that, however fast the machine, 30 kills
#: store at most ~30 × 60 of the plan's 3403 reachable points and never reach its end
MAX_STORED = 60
STEP = 2.0


class _Child:
    """A session child forked from the forkserver; :meth:`wait_stored` counts its lines."""

    def __init__(self, ctx, path: Path, mode: str) -> None:
        from tests.app import session_child

        r, w = ctx.Pipe(duplex=False)
        self.proc = ctx.Process(target=session_child.forked, args=(str(path), mode, STEP, 0.0, w))
        self.proc.start()
        w.close()
        self.pid = self.proc.pid
        self.fd = os.dup(r.fileno())
        r.close()
        self.out = b""

    def wait_stored(self, k: int, deadline: float = math.inf) -> int:
        """Read the child's lines until it has stored ``k`` points since it started, the
        monotonic ``deadline`` passes or it ends; returns the points stored."""
        while self.out.count(b"stored") < k:
            left = deadline - time.monotonic()
            if left <= 0 or not select.select([self.fd], [], [], min(left, 1.0))[0]:
                if left <= 0:
                    break
                continue
            chunk = os.read(self.fd, 65536)
            if not chunk:
                break
            self.out += chunk
        return self.out.count(b"stored")

    def kill(self) -> None:
        with contextlib.suppress(ProcessLookupError):  # it ended first: the asserts say so
            os.kill(self.pid, signal.SIGKILL)
        self.proc.join()
        os.close(self.fd)

    def communicate(self, timeout: float) -> str:
        while chunk := os.read(self.fd, 65536):
            self.out += chunk
        self.proc.join(timeout)
        os.close(self.fd)
        return self.out.decode()


@pytest.fixture(scope="module")
def ctx():
    c = multiprocessing.get_context("forkserver")
    c.set_forkserver_preload(["tests.app.session_child"])
    return c


def _start(ctx, path: Path, mode: str) -> _Child:
    return _Child(ctx, path, mode)


def _kill_at(proc: _Child, rng: random.Random) -> str:
    """Kill ``proc`` at a seeded moment; returns what the moment was."""
    if rng.random() < 0.5:
        n = proc.wait_stored(rng.randint(1, MAX_STORED))
        time.sleep(rng.random() * 0.001)
        moment = f"after {n} stored"
    else:
        delay = rng.uniform(0.0, 1.5)
        n = proc.wait_stored(MAX_STORED, time.monotonic() + delay)
        moment = (f"{n} stored, " if n >= MAX_STORED else "") + f"{delay:.3f} s after start"
    proc.kill()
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


def test_thirty_kills_across_acquire_and_resume_lose_and_change_nothing(tmp_path, ctx):
    rng = random.Random(SEED)
    path = tmp_path / "k.h5"
    reachable = {p.index for p in check_plan(paper_plan(STEP), Limits()).reachable}
    kept: dict[int, bytes] = {}
    proc = _start(ctx, path, "new")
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
        proc = _start(ctx, path, "resume" if path.exists() else "new")
    out = proc.communicate(timeout=180)
    assert "stop success" in out, out[-300:]
    assert len(kept) < len(reachable)  # the kills interrupted the plan, not its end
    assert sum(m.endswith("after start") for m in moments) >= 10
    final = read_session(path)
    assert final.duplicates == 0
    assert set(final.completed.tolist()) == reachable
    rows = _rows(final)
    assert all(rows[i] == b for i, b in kept.items()), "a point changed after the last resume"
    assert final.exit_status == "success"
