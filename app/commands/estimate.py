"""``microbrdf estimate``: a cross-section from a measured in-plane BRDF (or V)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from common.numbers import float_arg
from estimation.csvio import read_brdf, write_profile
from estimation.errors import InputError
from estimation.fresnel import parse_index
from estimation.grid import grid_angles
from estimation.measured import REGIMES, MeasuredOptions, estimate_measured
from estimation.quantities import quantity_factor


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "estimate",
        help="estimate a cross-section of mirror facets from a BRDF",
        description=(
            "Estimate a cross-section whose visible measure reproduces the input (the paper's "
            "method: d(h) from maxima, shadowed parts, occluding vertices, join; then a "
            "least-squares refinement). The profile is translated to start at (0, 0); from a "
            "physical BRDF it has unit width (docs/conventions.md §5). Exit status 0 with a "
            "best estimate also when it does not reproduce the input within the noise: a "
            "'warning:' line and the report's flags say so; 2 on bad input."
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
        choices=("visible", "brdf", "brdf3d"),
        default="visible",
        help="the input's value is V (default), the flatland BRDF f in 1/rad, or the in-plane "
        "slice of an isotropic 3-D BRDF in 1/sr (docs/brdf3d.md)",
    )
    p.add_argument(
        "--ior",
        default=None,
        help="refractive index for Fresnel: 1.5 (dielectric), 1.2+7.3j (metal); default F=1",
    )
    p.add_argument(
        "--regime",
        choices=REGIMES,
        default="auto",
        help="the paper's join (few isolated facets), the rough regime (a continuum of normals), "
        "or chosen from the data (default; the report says which and why)",
    )
    p.add_argument(
        "--max-facets",
        type=int,
        default=2000,
        help="never more facets than this in the output profile (2000)",
    )
    p.add_argument(
        "--diffuse",
        choices=("auto", "none"),
        default="auto",
        help="fit a Lambertian floor and keep it out of d(h) (auto), or assume none",
    )
    p.add_argument(
        "--noise",
        nargs=2,
        type=float_arg(0.0),
        metavar=("REL", "ABS"),
        default=None,
        help="noise of the input: relative, and absolute in the input's units "
        "(default: estimated from the data)",
    )
    p.add_argument(
        "--aperture-deg",
        type=float_arg(0.0, 20.0),
        default=0.0,
        metavar="DEG",
        help="the instrument's detector aperture (full width, deg) the data were measured "
        "through: the model is seen through it before it meets the data (0: none)",
    )
    p.add_argument(
        "--divergence-deg",
        type=float_arg(0.0, 20.0),
        default=0.0,
        metavar="DEG",
        help="the instrument's source divergence (standard deviation, deg), likewise (0)",
    )
    p.add_argument("--no-refine", action="store_true", help="stop at the paper's estimate")
    p.add_argument(
        "--save-to-session",
        action="store_true",
        help="with a session and a .ply/.stl output: also store the 3-D structure in the "
        "session file (/entry/structure3d, NXcollection)",
    )
    p.add_argument(
        "--time-budget",
        type=float_arg(0.0, 3600.0, lo_open=True),
        default=20.0,
        help="seconds of work (counted, so the result is the same on any machine; the wall "
        "clock is only an outer guard that the report names when it fires) (20)",
    )
    p.add_argument(
        "--wall-guard",
        type=float_arg(0.0, 86400.0, lo_open=True),
        default=None,
        metavar="SECONDS",
        help="the wall-clock outer guard (default: the time budget); raise it on a loaded "
        "machine so that the counted work, not the clock, ends the estimate",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Estimate, with numpy's floating-point warnings silenced: on extreme input they come
    before the one-line message that says what is wrong (or are harmless), never instead."""
    import warnings

    from common.atomic import run_with_outputs

    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        # the profile (or structure), the report and the plot: written all or none, each
        # atomically (common/atomic.py); an output that names the input is refused
        return run_with_outputs(args, _OUTPUTS, [args.brdf], _run)


_OUTPUTS = {"out": "--out", "report": "--report", "plot": "--plot"}


def _run(args: argparse.Namespace) -> int:
    from app.session_estimate import is_session_path, run_session

    if is_session_path(args.brdf):
        return run_session(args, run_structure)
    if args.plot is not None:
        from app.commands.forward import check_plot_path

        check_plot_path(args.plot)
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
    n = _index(args.ior)
    noise = None
    if args.noise is not None:
        noise_rel, noise_abs = args.noise
        if not (noise_rel >= 0 and noise_abs >= 0):
            raise InputError("--noise: REL and ABS must be >= 0")
        noise = (noise_rel, noise_abs)
    if not (0 < args.time_budget <= 3600):
        raise InputError(f"--time-budget: {args.time_budget:g} s is outside (0, 3600]")
    if args.wall_guard is not None and not (0 < args.wall_guard <= 86400):
        raise InputError(f"--wall-guard: {args.wall_guard:g} s is outside (0, 86400]")
    opts = MeasuredOptions(
        quantity=args.quantity,
        ior=n,
        noise=noise,
        regime=args.regime,
        max_facets=args.max_facets,
        time_budget_s=args.time_budget,
        guard_s=args.wall_guard,
        refine=False if args.no_refine else None,
        fit_diffuse=args.diffuse == "auto",
        response=_response(args),
    )
    try:
        est = estimate_measured(grid, step, opts)
    except InputError as exc:
        raise InputError(f"{args.brdf}: {exc}") from None
    prof = est.profile.normalised()
    report = est.report()
    comments = [
        f"estimated by microbrdf from {args.brdf.name} ({args.quantity}, {est.regime} regime)",
        f"quantity: {args.quantity}",
        f"ior: {'none' if n is None else n}",
        f"diffuse_albedo: {est.diffuse_albedo:.17g}",
        f"scale: {est.scale:.17g}",
    ]
    try:
        write_profile(args.out, prof, comments=comments)
    except OSError as exc:
        raise InputError(f"{args.out}: cannot write ({exc.strerror})") from None
    report["input"] = {"file": str(args.brdf), "quantity": args.quantity, "step_deg": step}
    if args.report:
        _write_report(args.report, report)
    if args.plot:
        from app.plots import plot_estimate

        occ = np.zeros((0, 2))
        if est.paper is not None and len(est.paper.occluders_abs):
            src = est.paper.profile
            occ = est.paper.occluders_abs - [src.x[0], src.z[0]]
            if args.quantity != "visible":
                occ = occ / src.width
        from app.plots import plot_estimate_slices

        sparse = np.isfinite(grid).any(axis=1).sum() < 30
        try:
            if sparse:
                plot_estimate_slices(
                    args.plot, prof, phi, grid, est.model, args.quantity, est.flags, report
                )
            else:
                plot_estimate(args.plot, prof, occ, phi, grid, est.model)
        except (OSError, ValueError) as exc:
            from common.atomic import describe

            raise InputError(f"{args.plot}: cannot write the plot ({describe(exc)})") from None
    lobe = report["lobe_relative_l2"]
    print(
        f"{est.regime} regime: {prof.n_facets} facets, residual max {report['residual_max']:.3g} "
        f"rms {report['residual_rms']:.3g} ({report['residual_units']}); worst incidence "
        f"{lobe['worst']:.2%} relative L2 on the lobe"
        + (f"; scale {est.scale:.4g}" if args.quantity != "visible" else "")
        + (f"; diffuse albedo {est.diffuse_albedo:.3g}" if est.diffuse_albedo else "")
        + (
            f"; {est.paper.joins_reproducing} joins reproduce the input"
            if est.paper is not None and est.paper.joins_reproducing > 1
            else ""
        )
    )
    for flag in est.flags:
        print(f"warning: {flag}")
    return 0


def _response(args: argparse.Namespace):
    """The instrument's angular response of --aperture-deg / --divergence-deg (None: none)."""
    from estimation.response import Response

    a, d = getattr(args, "aperture_deg", 0.0), getattr(args, "divergence_deg", 0.0)
    return Response(aperture_deg=a, divergence_deg=d) if (a or d) else None


def _index(text):
    try:
        return parse_index(text)
    except ValueError:
        raise InputError(
            f"--ior: {text!r} is not a refractive index (e.g. 1.5 or 1.2+7.3j)"
        ) from None


def _write_report(path: Path, report: dict) -> None:
    try:
        path.write_text(
            json.dumps(report, indent=2, default=_json_default) + "\n", encoding="utf-8"
        )
    except IsADirectoryError:
        raise InputError(f"{path}: is a directory, not a file (--report)") from None
    except OSError as exc:
        raise InputError(f"{path}: cannot write the report ({exc.strerror})") from None


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, complex):
        return str(o)
    raise TypeError(type(o).__name__)


def _as_visible(table, quantity: str, ior_text):
    """The table with its values as V (per unit width for a physical BRDF; for ``brdf3d`` up to
    the profile's rms slope, one constant per plane: docs/brdf3d.md)."""
    if quantity == "visible":
        return table
    from dataclasses import replace

    n = _index(ior_text)
    K = quantity_factor(quantity, table.phi_i, table.phi_r, table.step_deg, 1.0, n, 1.0)
    return replace(table, value=table.value / K)


def run_structure(args: argparse.Namespace, table) -> int:
    """Several planes → per-plane cross-sections → the 3-D structure (paper §3.6).

    Every plane goes through the measured-data estimator of `estimate` on one plane
    (estimation.measured.estimate_measured: regime, noise, floor, scale, flags, the work budget
    and --max-facets), each plane with the whole --time-budget, as alone (up to two planes side
    by side in worker processes: the same estimates, sooner). Planes in the paper
    regime are registered on their occluders and lofted; when any plane is rough (a statistical
    realisation) the structure is a height field realising the planes' slope statistics
    (estimation.rough3d), written also as a Gwyddion Simple Field height map beside --out
    (STRUCTURE.gsf). docs/assembly.md."""
    from estimation.assembly import (
        PlaneOptions,
        assemble,
        estimate_planes,
        realise_planes,
        reproduction_measured,
    )

    if table.planes.size < 2:
        raise InputError(
            f"{args.brdf}: one plane (theta = {table.planes[0]:g}) cannot give a 3-D structure; "
            "write a profile CSV instead"
        )
    import os

    mo = _structure_measured_options(args)
    try:
        jobs = min(table.planes.size, os.cpu_count() or 1)
        planes = estimate_planes(table, PlaneOptions(measured=mo, jobs=jobs))
        structure = realise_planes(planes) if planes.rough else assemble(planes)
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
    height_map = None
    report = {
        "planes": planes.report(),
        "structure": structure.report(),
        "input": {"file": str(args.brdf), "quantity": mo.quantity, "step_deg": table.step_deg},
    }
    if getattr(structure, "kind", "") == "height_field":
        final = getattr(args, "final_outputs", {}).get("out", Path(args.out))
        height_map = Path(final).with_suffix(".gsf")
        report["height_map"] = str(height_map)
    else:
        report["reproduction"] = reproduction_measured(structure, planes)
    if args.report:
        _write_report(args.report, report)
    if height_map is not None:
        _write_height_map(args, height_map, structure)
    verdict = planes.theta_test.message if planes.theta_test is not None else ""
    regimes = ", ".join(
        f"{t:g}: {m.regime} ({m.profile.n_facets} facets)"
        for t, m in zip(planes.thetas, planes.measured, strict=True)
    )
    kind = (
        f"a {structure.z.shape[1]}×{structure.z.shape[0]} height field realising their slope "
        f"statistics (height map {height_map})"
        if height_map is not None
        else f"{len(structure.sections)} sections assembled"
    )
    print(f"{table.planes.size} planes ({regimes}), {kind}; {verdict}")
    for t, m in zip(planes.thetas, planes.measured, strict=True):
        for flag in m.flags:
            print(f"warning: plane theta={t:g}: {flag}")
        if planes.shared:
            break
    for note in getattr(structure, "notes", []):
        if "differs by" in note:
            print(f"warning: {note}")
    return 0


def store_structure(path, structure) -> None:
    """Write the structure's arrays into ``/entry/structure3d`` of a closed session file
    (replacing an earlier one), atomically (app.session.inplace); the points are not touched."""
    from app.session_estimate import is_session_path

    if not is_session_path(path):
        raise InputError(f"--save-to-session: {path} is not a session file")
    from app.session.inplace import edit_session

    def edit(f) -> None:
        entry = f["entry"]
        if "structure3d" in entry:
            del entry["structure3d"]
        g = entry.create_group("structure3d")
        g.attrs["NX_class"] = "NXcollection"
        for key, value in structure.to_arrays().items():
            g.create_dataset(key, data=value)

    try:
        # a copy made in memory, fsynced and renamed into place under the session's lock: a
        # failure leaves the session byte for byte as it was
        edit_session(path, edit, "store the structure")
    except OSError as exc:
        raise InputError(f"{path}: cannot store the structure ({exc})") from None


def _structure_measured_options(args: argparse.Namespace) -> MeasuredOptions:
    """The one-plane path's estimator options from the command's arguments (the same checks)."""
    noise = None
    if getattr(args, "noise", None) is not None:
        noise_rel, noise_abs = args.noise
        if not (noise_rel >= 0 and noise_abs >= 0):
            raise InputError("--noise: REL and ABS must be >= 0")
        noise = (noise_rel, noise_abs)
    budget = getattr(args, "time_budget", 20.0)
    guard = getattr(args, "wall_guard", None)
    if not (0 < budget <= 3600):
        raise InputError(f"--time-budget: {budget:g} s is outside (0, 3600]")
    if guard is not None and not (0 < guard <= 86400):
        raise InputError(f"--wall-guard: {guard:g} s is outside (0, 86400]")
    max_facets = getattr(args, "max_facets", 2000)
    if not (1 <= max_facets <= 100_000):
        raise InputError(f"--max-facets: must be between 1 and 100000, got {max_facets}")
    return MeasuredOptions(
        quantity=getattr(args, "quantity", "visible"),
        ior=_index(getattr(args, "ior", None)),
        noise=noise,
        regime=getattr(args, "regime", "auto"),
        max_facets=max_facets,
        time_budget_s=budget,
        guard_s=guard,
        refine=False if getattr(args, "no_refine", False) else None,
        fit_diffuse=getattr(args, "diffuse", "auto") == "auto",
        response=_response(args),
    )


def _write_height_map(args: argparse.Namespace, path: Path, structure) -> None:
    """The height field as a Gwyddion Simple Field beside --out, written atomically (refused
    when it would overwrite the input)."""
    from common.atomic import write_atomic

    if path.resolve() == Path(args.brdf).resolve():
        raise InputError(f"{path}: the height map would overwrite the input; rename --out")
    write_atomic(path, structure.gsf_bytes(), inputs=[args.brdf])
