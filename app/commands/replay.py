"""``microbrdf replay SESSION.h5 [--rate X]``: stream a stored session through the live consumers.

The session's points go, as documents, through the same consumers as a live run: the progress
display and the live estimator (which estimates every ``--estimate-every`` points and, at the
end, makes the final estimate of all points: the same as ``estimate SESSION.h5``). ``--rate X``
plays X times faster than recorded (default: as fast as possible).
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

from app.documents import EstimateDoc
from app.progress import ProgressConsumer
from app.run.live_estimate import LiveEstimator
from app.session.replay import SessionReplay
from common.numbers import int_arg
from estimation.errors import InputError


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "replay",
        help="replay a session through the live consumers (progress, live estimate)",
        description="Stream a session's stored points through the same document consumers as a "
        "live run: progress and the live estimator.",
    )
    p.add_argument("session", type=Path, help="session file (.h5)")
    p.add_argument(
        "--rate",
        type=_rate,
        default=0.0,
        help=f"X times faster than recorded, {MIN_RATE:g} to {MAX_RATE:g} (0: at once)",
    )
    p.add_argument(
        "--estimate-every",
        type=int_arg(1, 10**9),
        default=2000,
        help="points between estimates",
    )
    p.add_argument("--no-estimate", action="store_true", help="no live estimator")
    p.add_argument("--json", action="store_true", help="print a JSON summary at the end")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


#: --rate's range (beyond it a point's wait overflows the clock, or is no wait at all)
MIN_RATE = 1e-3
MAX_RATE = 1e6


def _rate(text: str) -> float:
    """--rate: 0 (at once) or a finite number in [MIN_RATE, MAX_RATE]."""
    from common.numbers import NumberError, parse_float

    try:
        value = parse_float(text, 0.0, MAX_RATE)
        if value != 0.0 and value < MIN_RATE:
            raise NumberError(f"must be 0 (at once) or >= {MIN_RATE:g}, not {value:g}")
    except NumberError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return value


def run(args: argparse.Namespace) -> int:
    if args.rate < 0 or not math.isfinite(args.rate):
        raise InputError(f"--rate: must be a number >= 0, not {args.rate}")
    if args.estimate_every < 1:
        raise InputError("--estimate-every: must be >= 1")
    replay = SessionReplay(args.session, rate=args.rate)
    estimates: list[EstimateDoc] = []
    replay.subscribe(lambda d: estimates.append(d) if isinstance(d, EstimateDoc) else None)
    progress = ProgressConsumer(enabled=not args.no_progress)
    replay.subscribe(progress)
    live = None
    if not args.no_estimate and math.isfinite(replay.session.step_deg):
        live = LiveEstimator(replay.publish_estimate, every=args.estimate_every)
        replay.subscribe(live)

    try:
        with progress:
            stop = replay.run(before_stop=live.finish if live is not None else None)
    finally:
        if live is not None:
            live.close()
    s = replay.session
    summary = {
        "file": str(args.session),
        "points": int(len(s.points)),
        "status": stop.exit_status,
        "estimates": len(estimates),
        "last_estimate": None,
    }
    if estimates:
        e = estimates[-1]
        summary["last_estimate"] = {
            "point_count": e.point_count,
            "theta_deg": e.theta_deg,
            "facets": max(len(e.x) - 1, 0),
            "residual_rms": e.residual_rms,
            "x": list(e.x),
            "z": list(e.z),
        }
    if s.decisions is not None:
        rows = [r for r in s.decisions]
        summary["adaptive"] = {
            "batches": int(max((int(r["batch"]) for r in rows), default=0)),
            "points_decided": sum(1 for r in rows if int(r["index"]) >= 0),
            "stopped": next(
                (_txt(r["reason"]) for r in rows if _txt(r["reason"]).startswith("stop")), ""
            ),
            "planes": [_txt(r["reason"]) for r in rows if _txt(r["reason"]).startswith("plane")],
        }
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        line = (
            f"replayed {summary['points']} points ({stop.exit_status}); {len(estimates)} estimates"
        )
        if estimates:
            le = summary["last_estimate"]
            line += f"; last: {le['facets']} facets, residual rms {le['residual_rms']:.3g}"
        print(line)
        if "adaptive" in summary:
            a = summary["adaptive"]
            print(
                f"adaptive: {a['batches']} batches, {a['points_decided']} points decided; "
                f"{a['stopped'] or 'not stopped'}"
            )
            for p in a["planes"]:
                print(f"  {p}")
    return 0


def _txt(v) -> str:
    return v.decode("utf-8", "replace") if isinstance(v, bytes) else str(v)
