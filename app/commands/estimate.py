"""``microbrdf estimate``: a cross-section from a measured in-plane BRDF (or V)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from estimation.brdf import brdf_factor
from estimation.csvio import read_brdf, write_profile
from estimation.errors import InputError
from estimation.estimator import EstimateOptions, estimate_profile
from estimation.fresnel import parse_index
from estimation.grid import grid_angles


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "estimate",
        help="estimate a cross-section of mirror facets from a BRDF",
        description=(
            "Estimate a cross-section whose visible measure reproduces the input (the paper's "
            "method: d(h) from maxima, shadowed parts, occluding vertices, join; then a "
            "least-squares refinement). The profile is translated to start at (0, 0); from a "
            "physical BRDF it has unit width (docs/conventions.md §5)."
        ),
    )
    p.add_argument(
        "brdf", type=Path, help="in-plane BRDF CSV (phi_i_deg,phi_r_deg,value) or a session .h5"
    )
    p.add_argument("--out", type=Path, required=True, help="output profile CSV (x,z)")
    p.add_argument("--report", type=Path, default=None, help="write a JSON report here")
    p.add_argument("--plot", type=Path, default=None, help="write a PNG figure here")
    p.add_argument(
        "--quantity",
        choices=("visible", "brdf"),
        default="visible",
        help="the input's value is V (default) or the flatland BRDF f in 1/rad",
    )
    p.add_argument("--ior", default=None, help="refractive index for --quantity brdf (F=1)")
    p.add_argument(
        "--noise",
        nargs=2,
        type=float,
        metavar=("REL", "ABS"),
        default=None,
        help="noise of the input: relative, and absolute in the input's units "
        "(default: estimated from the data)",
    )
    p.add_argument("--no-refine", action="store_true", help="stop at the paper's estimate")
    p.add_argument(
        "--save-to-session",
        action="store_true",
        help="with a session and a .ply/.stl output: also store the 3-D structure in the "
        "session file (/entry/structure3d, NXcollection)",
    )
    p.add_argument(
        "--time-budget", type=float, default=20.0, help="seconds for join search + refinement"
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from app.session_estimate import is_session_path, run_session

    if is_session_path(args.brdf):
        return run_session(args, run_structure)
    table = read_brdf(args.brdf)
    planes = table.planes
    three_d = args.out.suffix.lower() in (".ply", ".stl")
    if three_d:
        return run_structure(args, table)
    if planes.size > 1:
        raise InputError(
            f"{args.brdf}: {planes.size} planes (theta = "
            f"{', '.join(f'{t:g}' for t in planes)}): a profile CSV holds one cross-section; "
            "write a 3-D structure instead (--out STRUCTURE.ply or .stl)"
        )
    step = table.step_deg
    grid = table.to_grid()
    phi = grid_angles(step)
    pi, pr = np.meshgrid(phi, phi, indexing="ij")
    try:
        n = parse_index(args.ior)
    except ValueError:
        raise InputError(f"--ior: {args.ior!r} is not a refractive index") from None
    K = None
    if args.quantity == "brdf":
        K = brdf_factor(pi, pr, step, 1.0, n)  # f = K·V for unit width
        grid = grid / K
    noise_abs = noise_rel = None
    if args.noise is not None:
        noise_rel, noise_abs = args.noise
        if noise_rel < 0 or noise_abs < 0:
            raise InputError("--noise: REL and ABS must be >= 0")
        if K is not None:
            noise_abs = noise_abs / float(np.nanmedian(K[np.isfinite(grid)]))
    opts = EstimateOptions(
        noise_abs=noise_abs,
        noise_rel=noise_rel,
        refine=False if args.no_refine else None,
        time_budget_s=args.time_budget,
    )
    try:
        est = estimate_profile(grid, step, opts)
    except InputError as exc:
        raise InputError(f"{args.brdf}: {exc}") from None
    prof = est.profile.normalised()
    try:
        write_profile(args.out, prof)
    except OSError as exc:
        raise InputError(f"{args.out}: cannot write ({exc.strerror})") from None
    report = est.report()
    if K is not None:
        mask = np.isfinite(grid)
        r = ((est.V_model - grid) * K)[mask]
        report["residual_max"] = float(np.max(np.abs(r)))
        report["residual_rms"] = float(np.sqrt(np.mean(r**2)))
        report["residual_units"] = "1/rad (flatland BRDF)"
        report["width"] = 1.0
    report["input"] = {"file": str(args.brdf), "quantity": args.quantity, "step_deg": step}
    if args.report:
        args.report.write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
    if args.plot:
        from app.plots import plot_estimate

        plot_estimate(args.plot, prof, est.occluders_abs, phi, grid, est.V_model)
    print(
        f"{len(est.faces)} facets, {len(est.occluders_abs)} occluders, "
        f"residual max {report['residual_max']:.3g} rms {report['residual_rms']:.3g}"
        + (
            f"; {est.joins_reproducing} joins reproduce the input"
            if est.joins_reproducing > 1
            else ""
        )
    )
    return 0


def _as_visible(table, quantity: str, ior_text):
    """The table with its values as V (per unit width for a physical BRDF)."""
    if quantity != "brdf":
        return table
    from dataclasses import replace

    try:
        n = parse_index(ior_text)
    except ValueError:
        raise InputError(f"--ior: {ior_text!r} is not a refractive index") from None
    K = brdf_factor(table.phi_i, table.phi_r, table.step_deg, 1.0, n)
    return replace(table, value=table.value / K)


def run_structure(args: argparse.Namespace, table) -> int:
    """Several planes → per-plane cross-sections → the assembled 3-D structure (paper §3.6)."""
    from estimation.assembly import PlaneOptions, assemble, estimate_planes, reproduction

    if table.planes.size < 2:
        raise InputError(
            f"{args.brdf}: one plane (theta = {table.planes[0]:g}) cannot give a 3-D structure; "
            "write a profile CSV instead"
        )
    table = _as_visible(table, args.quantity, args.ior)
    opts = PlaneOptions(
        estimate=EstimateOptions(
            refine=False if args.no_refine else None, time_budget_s=args.time_budget
        )
    )
    try:
        planes = estimate_planes(table, opts)
        structure = assemble(planes)
    except InputError as exc:
        raise InputError(f"{args.brdf}: {exc}") from None
    try:
        if args.out.suffix.lower() == ".ply":
            structure.to_ply(args.out)
        else:
            structure.to_stl(args.out)
    except OSError as exc:
        raise InputError(f"{args.out}: cannot write ({exc.strerror})") from None
    if getattr(args, "save_to_session", False):
        store_structure(args.brdf, structure)
    checks = reproduction(structure, planes)
    report = {
        "planes": planes.report(),
        "structure": structure.report(),
        "reproduction": checks,
        "input": {"file": str(args.brdf), "quantity": args.quantity, "step_deg": table.step_deg},
    }
    if args.report:
        args.report.write_text(json.dumps(report, indent=2, default=float) + "\n", "utf-8")
    verdict = planes.theta_test.message if planes.theta_test is not None else ""
    print(f"{table.planes.size} planes, {len(structure.sections)} sections assembled; {verdict}")
    return 0


def store_structure(path, structure) -> None:
    """Write the structure's arrays into ``/entry/structure3d`` of a closed session file
    (replacing an earlier one); the points are not touched."""
    from app.session_estimate import is_session_path

    if not is_session_path(path):
        raise InputError(f"--save-to-session: {path} is not a session file")
    import h5py

    try:
        with h5py.File(path, "r+") as f:
            entry = f["entry"]
            if "structure3d" in entry:
                del entry["structure3d"]
            g = entry.create_group("structure3d")
            g.attrs["NX_class"] = "NXcollection"
            for key, value in structure.to_arrays().items():
                g.create_dataset(key, data=value)
    except OSError as exc:
        raise InputError(f"{path}: cannot store the structure ({exc})") from None
