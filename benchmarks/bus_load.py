"""A long simulated run on a loaded machine (issue 15: "a bus that survives load").

Starts ``--hogs`` CPU hogs (busy loops, a `stress`-style load), runs ``microbrdf acquire
--simulated --speed fast`` of the plan given (default ``paper@0.9``: 16,909 reachable points),
samples the 1-minute load average every 10 s, and prints: the run's exit status, points stored,
duplicates, the bus retries and timeouts the session log names, and the load seen.

Goal: at load ≥ 5 a 16,000-point fast run completes with 0 aborts caused by timeouts.

    .venv/bin/python benchmarks/bus_load.py [--hogs 5] [--plan paper@0.9]
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _spin(seconds: float) -> None:
    end = time.monotonic() + seconds
    x = 0
    while time.monotonic() < end:
        x += 1


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--hogs", type=int, default=5, help="busy-loop processes (5)")
    ap.add_argument("--plan", default="paper@0.9")
    a = ap.parse_args()
    from app.session import read_session

    hogs = [mp.Process(target=_spin, args=(6 * 3600,), daemon=True) for _ in range(a.hogs)]
    for h in hogs:
        h.start()
    loads: list[float] = []
    done = threading.Event()

    def sample() -> None:
        while not done.wait(10.0):
            loads.append(os.getloadavg()[0])

    threading.Thread(target=sample, daemon=True).start()
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "load.h5"
        env = dict(os.environ, XDG_DATA_HOME=tmp, XDG_CONFIG_HOME=tmp)
        t0 = time.perf_counter()
        r = subprocess.run(
            [sys.executable, "-m", "app", "acquire", "--simulated", "--plan", a.plan,
             "--speed", "fast", "--out", str(out), "--no-progress", "-vv"],
            cwd=ROOT, env=env, capture_output=True, text=True,
        )  # fmt: skip
        wall = time.perf_counter() - t0
        done.set()
        for h in hogs:
            h.terminate()
        s = read_session(out)
        # -vv: every retried bus transaction is a line "…, attempt k of n" on stderr
        retried = [m for m in r.stderr.splitlines() if " attempt " in m]
        timeouts = [m for m in retried if "no status packet" in m.lower() or "timeout" in m]
    print(f"plan {a.plan}, {a.hogs} CPU hogs on {os.cpu_count()} cores")
    print(f"exit code {r.returncode}, status {s.exit_status!r}, reason {s.exit_reason!r}")
    print(f"points stored {len(s.points)}, duplicates {s.duplicates}, wall {wall:.0f} s")
    if loads:
        print(f"load average (1 min) during the run: min {min(loads):.1f}, median "
              f"{sorted(loads)[len(loads) // 2]:.1f}, max {max(loads):.1f}")  # fmt: skip
    print(f"bus retries: {len(retried)}, of which timeouts (no status packet): {len(timeouts)}")
    for m in (retried + timeouts)[:5]:
        print("   ", m[:160])
    if r.returncode:
        print(r.stderr.strip().splitlines()[-1] if r.stderr.strip() else "(no stderr)")


if __name__ == "__main__":
    main()
