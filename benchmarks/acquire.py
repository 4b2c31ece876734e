"""Acquisition speed in ``real`` mode against its lower bound (issue 5 target: ≤ 5 % over).

Runs a paper plan on the simulated instrument with the real clock (motion, settle and detector
integration take wall time, as on hardware) and compares the wall time from "lamp ready" to the
last stored point with the lower bound of the same route: the motion model's move times
(drivers/motion.py, the servos' effective profiles) + per point the settle time and the detector
integration (n_average · NPLC / line frequency). Everything else — bus round trips, arrival
polling, the lamp read, the per-point HDF5 write and flush — is overhead.

    .venv/bin/python benchmarks/acquire.py [--step-deg 10] [--settle-s 0.2]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from common.blas import pin_blas  # noqa: E402

pin_blas()

from app.calibration_use import CalibratedRunEngine, PointConverter, calibrate_simulated  # noqa: E402
from app.documents import LogDoc, PointDoc  # noqa: E402
from app.plans import resolve_plan  # noqa: E402
from app.plans.check import coords, move_costs  # noqa: E402
from app.run.sim_backend import SimulatedInstrument  # noqa: E402
from app.session import SessionWriter  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--step-deg", type=float, default=10.0)
    ap.add_argument("--settle-s", type=float, default=None)
    args = ap.parse_args()
    plan = resolve_plan(f"paper@{args.step_deg:g}")
    with tempfile.TemporaryDirectory() as tmp:
        os.environ["MICROBRDF_DATA_DIR"] = tmp
        with SimulatedInstrument(speed="real", acceptance_deg=args.step_deg) as inst:
            recs = calibrate_simulated(inst, say=lambda _m: None)
            over = {"dark_a": recs["dark"].values["dark_A"]}
            if args.settle_s is not None:
                over["settle_s"] = args.settle_s
            settings = inst.run_settings(**over, park_on_success=False)
            start = inst.gonio.positions()
            writer = SessionWriter.create(Path(tmp) / "b.h5", plan, limits=settings.limits)
            eng = CalibratedRunEngine(
                inst.gonio, inst.lamp, inst.detector, plan, settings,
                converter=PointConverter(recs["reference"], args.step_deg),
            )  # fmt: skip
            marks: dict[str, float] = {}

            def watch(doc) -> None:
                if isinstance(doc, LogDoc) and doc.message.startswith("lamp ready"):
                    marks["ready"] = time.perf_counter()
                elif isinstance(doc, PointDoc):
                    marks["last"] = time.perf_counter()

            eng.subscribe(writer, critical=True)
            eng.subscribe(watch)
            stop = eng.run(timeout=3600)
            assert stop is not None and stop.exit_status == "success", stop
            route = eng.route
    m = settings.motion
    c = coords(route)
    first = np.array([[start.get("tilt", 90.0), start["light"], start["detector"]]])
    path = np.vstack([first, c])
    moves = float(move_costs(path[:-1], path[1:], m).sum())
    per_point = settings.settle_s + inst.config.integration_s()
    bound = moves + len(route) * per_point
    wall = marks["last"] - marks["ready"]
    over_pct = 100.0 * (wall / bound - 1.0)
    print(f"plan paper@{args.step_deg:g}: {len(route)} points, real clock")
    print(
        f"  lower bound  {bound:8.2f} s  (moves {moves:.2f} s + {len(route)} x "
        f"(settle {settings.settle_s:g} s + integration {inst.config.integration_s():g} s))"
    )
    print(f"  measured     {wall:8.2f} s  (lamp ready -> last point stored)")
    print(
        f"  overhead     {over_pct:+7.2f} %  ({1e3 * (wall - bound) / len(route):.1f} ms per point)"
    )


if __name__ == "__main__":
    main()
