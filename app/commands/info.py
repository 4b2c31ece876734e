"""``microbrdf info SESSION.h5 [--json]``: what a session file holds.

The JSON keys ``planned``, ``completed`` and ``duplicates`` are a stable contract (scripts and
external validation read them); the others may grow.
"""

from __future__ import annotations

import argparse
import json
import math
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np

from app.plans.check import format_duration
from app.session import read_session

#: the calibrations BRDF and V need: the dark current and the reference standard's constant
NEEDED = ("dark", "reference")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "info",
        help="summarise a session file",
        description="Planned and completed points, duplicates, exit status, planes, step, "
        "sample and times of a session file (HDF5).",
    )
    p.add_argument("session", type=Path, help="session file (.h5)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run)


def _duration(start: str, end: str) -> float | None:
    try:
        return (datetime.fromisoformat(end) - datetime.fromisoformat(start)).total_seconds()
    except (ValueError, TypeError):
        return None


def summary(path: Path) -> dict[str, Any]:
    """The facts ``info`` prints, as a JSON-ready dict (InputError for a bad file)."""
    s = read_session(path)
    reachable = int(s.planned["reachable"].sum()) if "reachable" in s.planned else None
    status = s.exit_status or "unknown"
    return {
        "file": str(path),
        "format_version": s.format_version,
        "program_version": s.program_version,
        "plan": s.plan_name,
        "planned": s.planned_count,
        "reachable": reachable,
        "completed": int(len(s.completed)),
        "duplicates": s.duplicates,
        "points": int(len(s.points)),
        "status": status,
        "reason": s.exit_reason,
        "closed": s.closed,
        "planes_deg": list(s.thetas_deg),
        "step_deg": None if math.isnan(s.step_deg) else s.step_deg,
        "sample": s.sample,
        "start_time": s.start_time,
        "end_time": s.end_time or None,
        "duration_s": _duration(s.start_time, s.end_time) if s.end_time else None,
        "estimates": len(s.estimates),
        "calibration": sorted(s.calibration),
        "calibration_missing": [k for k in NEEDED if k not in s.calibration],
        "calibration_applied": s.calibration_applied,
        "calibrated_points": int(np.isfinite(s.points["V"]).sum()) if len(s.points) else 0,
        "adaptive": _adaptive(s),
    }


def _adaptive(s) -> dict[str, Any] | None:
    """An adaptive session's decisions: batches, points decided, why it stopped, per plane."""
    if s.decisions is None:
        return None

    def txt(v) -> str:
        return v.decode("utf-8", "replace") if isinstance(v, bytes) else str(v)

    reasons = [txt(r) for r in s.decisions["reason"]]
    points = [r for r, i in zip(reasons, s.decisions["index"], strict=True) if int(i) >= 0]
    kinds: dict[str, int] = {}
    for r in points:
        key = r.split(":")[0].split(" h=")[0].split(" (")[0]
        kinds[key] = kinds.get(key, 0) + 1
    return {
        "batches": int(s.decisions["batch"].max()) if len(s.decisions) else 0,
        "points_decided": len(points),
        "by_reason": kinds,
        "stop_reason": next((r for r in reasons if r.startswith("stop")), ""),
        "planes": [r for r in reasons if r.startswith("plane")],
    }


def _calibration_rows(info: dict[str, Any]) -> list[tuple[str, str]]:
    """What a session has and lacks: its records, the last conversion applied, the missing."""
    rows = []
    has = ", ".join(info["calibration"]) or "none"
    applied = info["calibration_applied"]
    if applied:
        last = applied[-1]
        when = (
            "at acquisition"
            if last.get("source") == "acquisition"
            else (f"afterwards ({last.get('source', '')})")
        )
        has += (
            f"; BRDF and V from the reference of {last.get('reference') or '?'}, applied {when} "
            f"on {last.get('date') or '?'} ({info['calibrated_points']} of {info['points']} "
            "points)"
        )
    rows.append(("calibration", has))
    missing = info["calibration_missing"]
    if missing:
        what = ", ".join(missing)
        if "reference" in missing:
            what += (
                f": BRDF and V are NaN; `microbrdf session calibrate {info['file']}` computes "
                "them from a reference record"
            )
        rows.append(("missing", what))
    return rows


def run(args: argparse.Namespace) -> int:
    info = summary(args.session)
    if args.json:
        print(json.dumps(info, indent=2, default=str))
        return 0
    status = info["status"]
    if not info["closed"]:
        status += " (the writer is still writing, or was stopped without closing the file)"
    elif info["reason"]:
        status += f": {info['reason']}"
    sample = info["sample"] or {}
    extra = ", ".join(f"{k}={v}" for k, v in sample.items() if k != "name")
    planes = ", ".join(f"{t:g}" for t in info["planes_deg"]) or "-"
    times = info["start_time"] or "?"
    if info["end_time"]:
        times += f" → {info['end_time']}"
        if info["duration_s"] is not None:
            times += f" ({format_duration(info['duration_s'])})"
    rows = [
        (
            "session",
            f"{info['file']} (format {info['format_version']}, "
            f"microbrdf {info['program_version'] or '?'})",
        ),
        (
            "plan",
            f"{info['plan']}: {info['planned']} planned"
            + (f" ({info['reachable']} reachable)" if info["reachable"] is not None else "")
            + f", {info['completed']} completed, {info['duplicates']} duplicates",
        ),
        ("status", status),
        ("planes", f"theta = {planes} deg"),
        ("step", f"{info['step_deg']:g} deg" if info["step_deg"] is not None else "-"),
        ("sample", (sample.get("name") or "-") + (f" ({extra})" if extra else "")),
        ("times", times),
    ]
    if info["estimates"]:
        rows.append(("estimates", str(info["estimates"])))
    a = info.get("adaptive")
    if a is not None:
        kinds = ", ".join(f"{v} {k}" for k, v in a["by_reason"].items())
        rows.append(
            (
                "adaptive",
                f"{a['batches']} batches, {a['points_decided']} points decided ({kinds}); "
                + (a["stop_reason"] or "not stopped (resume it)"),
            )
        )
        rows += [("", p) for p in a["planes"]]
    rows.extend(_calibration_rows(info))
    for k, v in rows:
        print(f"{k:<11} {v}")
    return 0
