"""``microbrdf estimate SESSION.h5 --out PROFILE.csv``: a cross-section from a session's stored V.

The session's points are put on the one V grid (:class:`app.run.vgrid.VGrid`: status ok and V
finite, NaN where nothing was measured, repeated points averaged), one grid per plane theta, and
estimated with :func:`app.run.estimate_job.estimate_plane` — the call a live estimator makes for
its final estimate. V in a session is per unit width (the BRDF
gives V/W only), so the profile comes out with unit width (docs/conventions.md §5).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np

from app.run.estimate_job import estimate_plane
from app.run.vgrid import VGrid
from app.session import read_session
from app.session.reader import Session
from estimation.csvio import BrdfTable, write_profile
from estimation.errors import InputError
from estimation.estimator import EstimateOptions
from estimation.grid import check_step, grid_angles

SESSION_SUFFIXES = (".h5", ".hdf5", ".nxs")


def is_session_path(path: Path) -> bool:
    return Path(path).suffix.lower() in SESSION_SUFFIXES


def session_grids(s: Session) -> tuple[float, dict[float, np.ndarray]]:
    """(step, {theta: V grid}) from a session's points on the one V grid
    (:class:`app.run.vgrid.VGrid`: status ok and finite V, repeated points averaged); InputError
    if none carry V."""
    step = s.step_deg
    if not (isinstance(step, float) and math.isfinite(step)):
        raise InputError(f"{s.path}: the plan has no grid step (a point list cannot be estimated)")
    check_step(step)
    pts = s.points
    grid = VGrid.from_points(step, pts)
    if grid.points == 0:
        raise InputError(
            f"{s.path}: no calibrated V in the session ({len(pts)} points, none with V: "
            "it was measured without a reference calibration)"
        )
    return float(step), grid.grids()


#: |V| below this everywhere is no light at the detector (V is per unit width, of order 0.1–1
#: where a facet is seen; a dark-subtracted zero reads ~1e-10)
NO_SIGNAL_V = 1e-6


def session_state(s: Session) -> dict:
    """What a session holds against what it planned: exit status, points measured, reachable
    points planned, and whether the estimate is of a partial session."""
    planned = s.planned
    reachable = int(np.sum(planned["reachable"])) if "reachable" in planned else s.planned_count
    measured = int(len(s.completed))
    adaptive = s.decisions is not None
    status = s.exit_status or "running"
    partial = status != "success" or (not adaptive and measured < reachable)
    return {
        "exit_status": status,
        "exit_reason": s.exit_reason,
        "plan": s.plan_name,
        "adaptive": adaptive,
        "points_measured": measured,
        "reachable_planned": reachable,
        "partial": bool(partial),
    }


def partial_note(s: Session) -> str:
    """One line saying the session is partial (empty when it is complete)."""
    st = session_state(s)
    if not st["partial"]:
        return ""
    how = {"running": "still being written, or its writer was killed"}.get(
        st["exit_status"],
        st["exit_status"] + (f": {st['exit_reason']}" if st["exit_reason"] else ""),
    )
    n, m = st["points_measured"], st["reachable_planned"]
    of = (
        f"{n} points measured by an adaptive plan"
        if st["adaptive"]
        else f"{n} of {m} reachable points measured ({100 * n / max(m, 1):.1f} %)"
    )
    return f"partial session ({how}): {of}; the estimate is of those points alone"


def check_signal(path: Path, grid: np.ndarray) -> None:
    """InputError when no measured point saw light (|V| below :data:`NO_SIGNAL_V`): a
    cross-section fitted to that would be one of the noise."""
    v = np.abs(grid[np.isfinite(grid)])
    if v.size and float(v.max()) < NO_SIGNAL_V:
        raise InputError(
            f"{path}: no light reached the detector at any of the {v.size} measured points "
            f"(max |V| {float(v.max()):.2g} < {NO_SIGNAL_V:g}): nothing to estimate"
        )


def session_table(path: Path, step: float, grids: dict[float, np.ndarray]) -> BrdfTable:
    """The session's per-plane V grids as one table (measured samples only)."""
    phi = grid_angles(step)
    pi, pr = np.meshgrid(phi, phi, indexing="ij")
    parts = []
    for theta, g in grids.items():
        keep = np.isfinite(g)
        parts.append((pi[keep], pr[keep], g[keep], np.full(int(keep.sum()), theta)))
    cat = [np.concatenate([p[k] for p in parts]) for k in range(4)]
    return BrdfTable(cat[0], cat[1], cat[2], cat[3], step, str(path))


def run_session(
    args: argparse.Namespace, run_structure: Callable[[argparse.Namespace, BrdfTable], int]
) -> int:
    """The ``estimate`` command on a session file (arguments as in app/commands/estimate.py;
    ``run_structure`` writes a 3-D structure from a table, the command's own)."""
    path = Path(args.brdf)
    if getattr(args, "quantity", "visible") != "visible":
        raise InputError(f"{path}: --quantity is for CSV input; a session stores V itself")
    s = read_session(path)
    step, grids = session_grids(s)
    if Path(args.out).suffix.lower() in (".ply", ".stl"):
        return run_structure(args, session_table(path, step, grids))
    if len(grids) > 1:
        planes = ", ".join(f"{t:g}" for t in grids)
        raise InputError(
            f"{path}: {len(grids)} planes (theta = {planes}): a profile CSV holds one "
            "cross-section; write a 3-D structure instead (--out STRUCTURE.ply or .stl)"
        )
    theta, grid = next(iter(grids.items()))
    partial = partial_note(s)
    if partial:
        print(f"warning: {path}: {partial}", file=sys.stderr)
    check_signal(path, grid)
    noise_abs = noise_rel = None
    if getattr(args, "noise", None) is not None:
        noise_rel, noise_abs = args.noise
        if noise_rel < 0 or noise_abs < 0:
            raise InputError("--noise: REL and ABS must be >= 0")
    opts = EstimateOptions(
        noise_abs=noise_abs,
        noise_rel=noise_rel,
        refine=False if getattr(args, "no_refine", False) else None,
        time_budget_s=getattr(args, "time_budget", 20.0),
        guard_s=getattr(args, "wall_guard", None),
    )
    try:
        est = estimate_plane(grid, step, opts)
    except InputError as exc:
        raise InputError(f"{path}: {exc}") from None
    if est.profile is None:
        raise InputError(f"{path}: no facets found in the session's V")
    prof = est.profile.normalised()
    try:
        write_profile(args.out, prof)
    except OSError as exc:
        raise InputError(f"{args.out}: cannot write ({exc.strerror})") from None
    report = est.report()
    report["width"] = 1.0
    report["input"] = {
        "file": str(path),
        "quantity": "visible (session, per unit width)",
        "step_deg": step,
        "theta_deg": theta,
        "points": int(np.isfinite(grid).sum()),
    }
    report["session"] = session_state(s)
    if partial:
        report.setdefault("flags", []).append(partial)
    if getattr(args, "report", None):
        args.report.write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
    if getattr(args, "plot", None):
        from app.plots import plot_estimate

        plot_estimate(
            args.plot, prof, est.occluders_abs, grid_angles(step), grid, est.V_model,
            n_facets=len(est.faces), note=partial,
        )  # fmt: skip
    print(
        f"{len(est.faces)} facets"
        + (
            f" + {prof.n_facets - len(est.faces)} joining"
            if prof.n_facets != len(est.faces)
            else ""
        )
        + f", {len(est.occluders_abs)} occluders, "
        f"residual max {report['residual_max']:.3g} rms {report['residual_rms']:.3g} "
        f"(V per unit width, {int(np.isfinite(grid).sum())} points, theta {theta:g})"
    )
    return 0
