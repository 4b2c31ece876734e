"""Benchmark of the goniometer driver against the emulated Dynamixel bus (issue 4).

Targets: a position read of 3 axes (one sync read through the pty emulator) at >= 200 reads/s;
a complete move-settle-read cycle adds <= 5 ms of software overhead to the emulated motion time
(real clock: wall time of move() minus the motion model's duration, over 20 moves). Also prints
the wall cost of a move cycle on the fast clock (a 16,000-point plan should take ~1 minute).
Run: .venv/bin/python benchmarks/goniometer.py
"""

from __future__ import annotations

import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from common.blas import pin_blas  # noqa: E402

pin_blas()

from drivers.errors import LimitError  # noqa: E402
from drivers.goniometer import AxisConfig, DynamixelGoniometer, GoniometerConfig  # noqa: E402
from drivers.sim.clock import SimClock  # noqa: E402
from drivers.sim.dynamixel_bus import DynamixelBusEmulator  # noqa: E402

IDS = {"light": 1, "detector": 2, "tilt": 3}


def config(port: str) -> GoniometerConfig:
    return GoniometerConfig(
        port=port,
        axes=(
            AxisConfig(name="light", servo_id=1, zero_offset_deg=90.0, min_deg=5.0,
                       max_deg=175.0, velocity_deg_s=120.0, accel_deg_s2=600.0),
            AxisConfig(name="detector", servo_id=2, direction=-1, zero_offset_deg=90.0,
                       min_deg=5.0, max_deg=175.0, velocity_deg_s=90.0, accel_deg_s2=400.0),
            AxisConfig(name="tilt", servo_id=3, gear_ratio=3.0, min_deg=-60.0, max_deg=60.0,
                       velocity_deg_s=30.0, accel_deg_s2=200.0),
        ),
    )  # fmt: skip


def start_counts() -> dict[str, int]:
    # light 60°, detector 120° (reversed), tilt 0°
    return {"light": 2048 - round(30 * 4096 / 360), "detector": 2048 - round(30 * 4096 / 360)}


def random_targets(rng: np.random.Generator) -> dict[str, float]:
    light = float(rng.uniform(10.0, 80.0))
    return {
        "light": light,
        "detector": float(rng.uniform(light + 10.0, 170.0)),
        "tilt": float(rng.uniform(-40.0, 40.0)),
    }


def allowed_targets(g: DynamixelGoniometer, rng: np.random.Generator) -> dict[str, float]:
    """Random targets whose path keeps the arm separation (check_move sends nothing)."""
    while True:
        t = random_targets(rng)
        try:
            g.check_move(t)
            return t
        except LimitError:
            continue


def bench_reads(n: int = 2000) -> float:
    with DynamixelBusEmulator(IDS, SimClock("fast"), initial_positions=start_counts()) as emu:
        with DynamixelGoniometer(config(emu.port)) as g:
            for _ in range(50):
                g.positions()
            t0 = time.perf_counter()
            for _ in range(n):
                g.positions()
            return n / (time.perf_counter() - t0)


def bench_fast_cycle(n: int = 1000) -> float:
    rng = np.random.default_rng(1)
    with DynamixelBusEmulator(IDS, SimClock("fast"), initial_positions=start_counts()) as emu:
        with DynamixelGoniometer(config(emu.port)) as g:
            t0 = time.perf_counter()
            for _ in range(n):
                g.move(allowed_targets(g, rng))
                g.positions()  # the engine reads back before measuring
            return (time.perf_counter() - t0) / n


def bench_real_overhead(n: int = 20) -> list[float]:
    rng = np.random.default_rng(2)
    overheads = []
    with DynamixelBusEmulator(IDS, SimClock("real"), initial_positions=start_counts()) as emu:
        with DynamixelGoniometer(config(emu.port)) as g:
            for _ in range(n):
                # short moves keep the run short: a few degrees each
                here = g.positions()
                while True:
                    t = random_targets(rng)
                    t = {k: here[k] + float(np.clip(t[k] - here[k], -8.0, 8.0)) for k in t}
                    try:
                        g.check_move(t)
                        break
                    except LimitError:
                        continue
                model = g.predict_move_time(t)
                t0 = time.perf_counter()
                g.move(t)
                g.positions()
                overheads.append(time.perf_counter() - t0 - model)
    return overheads


def main() -> None:
    print("goniometer driver through the pty-emulated Dynamixel bus (3 axes)")
    rate = bench_reads()
    print(f"  position read (one sync read of 3 axes): {rate:,.0f} reads/s")
    print(f"  target >= 200 reads/s: {'PASS' if rate >= 200 else 'FAIL'}")
    per_move = bench_fast_cycle()
    print(
        f"  fast clock: move + arrival + read-back cycle {per_move * 1e3:.2f} ms wall "
        f"-> 16,000 points in {16_000 * per_move:.0f} s"
    )
    oh = bench_real_overhead()
    print(
        f"  real clock, {len(oh)} moves: overhead of move()+read over the motion model: "
        f"mean {statistics.mean(oh) * 1e3:.2f} ms, median {statistics.median(oh) * 1e3:.2f} ms, "
        f"max {max(oh) * 1e3:.2f} ms"
    )
    print(f"  target mean overhead <= 5 ms: {'PASS' if statistics.mean(oh) <= 0.005 else 'FAIL'}")


if __name__ == "__main__":
    main()
