"""Session file speed: append + flush one point (target ≤ 2 ms), open a 100,000-point session for
replay (target ≤ 1 s), and memory flat over a 100,000-point write (RSS at 10k, 50k, 100k).

    .venv/bin/python benchmarks/session.py [--points 100000]
"""

from __future__ import annotations

import argparse
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from app.documents import PointDoc, StartDoc, StopDoc
from app.plans import Limits, paper_plan
from app.session import SessionWriter, read_session


def rss_mb() -> float:
    """Resident set size now (MB), from /proc (ru_maxrss is only the peak)."""
    try:
        with open("/proc/self/statm") as fh:
            pages = int(fh.read().split()[1])
        return pages * resource.getpagesize() / 1e6
    except OSError:
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e3


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--points", type=int, default=100_000)
    args = ap.parse_args()
    n = args.points
    plan = paper_plan(1.0)
    pts = plan.points
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "bench.h5"
        w = SessionWriter.create(path, plan, limits=Limits())
        w(StartDoc("bench", 0, time.time(), plan.name, plan.to_toml(), planned=len(plan), to_do=n))
        times = np.empty(n)
        marks = {10_000, 50_000, 100_000, n}
        rss = []
        for k in range(n):
            p = pts[k % len(pts)]
            doc = PointDoc(
                "bench",
                k + 1,
                time.time(),
                p.index,
                p.theta_deg,
                {"tilt": p.theta_deg, "light": p.phi_i_deg, "detector": p.phi_r_deg},
                {"tilt": p.theta_deg, "light": p.phi_i_deg + 0.01, "detector": p.phi_r_deg - 0.01},
                1e-6,
                1e-9,
                4,
                1e-10,
                0.99,
            )
            t0 = time.perf_counter()
            w(doc)
            times[k] = time.perf_counter() - t0
            if k + 1 in marks:
                rss.append((k + 1, rss_mb()))
        w(StopDoc("bench", n + 1, time.time(), "success"))
        size = path.stat().st_size
        t0 = time.perf_counter()
        s = read_session(path)
        t_open = time.perf_counter() - t0
        assert len(s.points) == n
    ms = times * 1e3
    print(f"session benchmark: {n} points, file {size / 1e6:.1f} MB")
    print(
        f"  append+flush per point: median {np.median(ms):.3f} ms, p99 "
        f"{np.percentile(ms, 99):.3f} ms, max {ms.max():.2f} ms (target <= 2 ms median)"
    )
    print(f"  read_session of {n} points: {t_open:.3f} s (target <= 1 s)")
    print("  RSS: " + ", ".join(f"{k // 1000}k {v:.1f} MB" for k, v in rss) + " (target: flat)")
    ok = np.median(ms) <= 2.0 and t_open <= 1.0
    growth = rss[-1][1] - rss[0][1] if len(rss) > 1 else 0.0
    print(f"  RSS growth from the first mark to the last: {growth:+.1f} MB")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
