"""``microbrdf forward3d``: V3 or the 3-D BRDF of a height field of mirror triangles, per plane."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from estimation.errors import InputError
from estimation.forward3d import (
    DEFAULT_SAMPLES,
    brdf3d_factor,
    check_theta,
    compare_cross_section,
    load_heightfield,
    visible_measure3d,
    write_brdf_planes,
)
from estimation.fresnel import parse_index
from estimation.grid import check_step, grid_angles


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "forward3d",
        help="compute V3 or the 3-D BRDF of a height field in planes theta",
        description=(
            "Ray-cast a height field of mirror triangles (z[j, i] at x = i*dx, y = j*dy) and "
            "compute, in each plane theta, the 3-D visible measure V3(phi_i, phi_r) (area of "
            "lit-and-seen triangles in the sample's bin) or the 3-D BRDF f3 (1/sr) on the grid "
            "phi = s, 2s, ... < 180 (docs/forward3d.md). One CSV block per theta."
        ),
    )
    p.add_argument(
        "heightfield",
        type=Path,
        help="height field: .npy (2-D), .npz (z[, x, y]) or a Gwyddion Simple Field .gsf height "
        "map (an AFM's or profilometer's, or estimate's; spacing from its XReal/XRes)",
    )
    p.add_argument(
        "--theta-deg", type=float, nargs="+", required=True, help="plane tilts theta (degrees)"
    )
    p.add_argument("--out", type=Path, required=True, help="output BRDF CSV")
    p.add_argument("--step-deg", type=float, default=1.0, help="grid step s in degrees (1)")
    p.add_argument(
        "--spacing",
        type=float,
        default=None,
        help="grid spacing of the height field (length unit; default 1, or the .npz's x/y, "
        "or the .gsf's XReal/XRes)",
    )
    p.add_argument(
        "--quantity",
        choices=("visible", "brdf"),
        default="visible",
        help="V3 (area unit) or the 3-D BRDF f3 (1/sr)",
    )
    p.add_argument(
        "--tilt-deg",
        type=float,
        default=None,
        help="detector's out-of-plane acceptance T in degrees (default: the step s)",
    )
    p.add_argument(
        "--samples",
        type=int,
        default=DEFAULT_SAMPLES,
        help=f"sample lines per triangle and points per line ({DEFAULT_SAMPLES})",
    )
    p.add_argument(
        "--ior",
        default=None,
        help="refractive index for Fresnel (e.g. 1.5 or 0.18+3.4j); default: ideal mirror F=1",
    )
    p.add_argument(
        "--compare",
        type=Path,
        default=None,
        help="also write a JSON report: 3-D truth against the cross-section model (theta=90)",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """--out and --compare are written atomically, all or none (common/atomic.py)."""
    from common.atomic import run_with_outputs

    outputs = {"out": "--out", "compare": "--compare"}
    return run_with_outputs(args, outputs, [args.heightfield], _run)


def _run(args: argparse.Namespace) -> int:
    try:
        check_step(args.step_deg)
    except InputError as exc:
        raise InputError(f"--step-deg: {exc}") from None
    thetas = []
    for t in args.theta_deg:
        try:
            thetas.append(check_theta(t))
        except InputError as exc:
            raise InputError(f"--theta-deg: {exc}") from None
    if len(set(thetas)) != len(thetas):
        raise InputError("--theta-deg: a plane is given twice")
    if args.spacing is not None and not (np.isfinite(args.spacing) and args.spacing > 0):
        raise InputError(f"--spacing: must be a positive number, got {args.spacing:g}")
    tilt = args.step_deg if args.tilt_deg is None else args.tilt_deg
    if not (np.isfinite(tilt) and 0 < tilt <= 360):
        raise InputError(f"--tilt-deg: must be in (0, 360] degrees, got {tilt:g}")
    if args.samples < 2:
        raise InputError(f"--samples: must be at least 2, got {args.samples}")
    try:
        n = parse_index(args.ior)
    except ValueError:
        raise InputError(f"--ior: {args.ior!r} is not a refractive index") from None
    hf = load_heightfield(args.heightfield, args.spacing)
    phi = grid_angles(args.step_deg)
    pi, pr = np.meshgrid(phi, phi, indexing="ij")
    blocks = []
    report: dict = {
        "heightfield": str(args.heightfield),
        "shape": list(hf.shape),
        "dx": hf.dx,
        "dy": hf.dy,
        "step_deg": args.step_deg,
        "tilt_deg": tilt,
        "samples": args.samples,
        "planes": [],
    }
    for theta in thetas:
        V3 = visible_measure3d(hf, theta, args.step_deg, tilt, args.samples)
        grid = V3
        if args.quantity == "brdf":
            grid = V3 * brdf3d_factor(theta, pi, pr, args.step_deg, tilt, hf.area, n)
        blocks.append((theta, grid))
        entry = {"theta_deg": theta, "v3_total": float(V3.sum())}
        if theta == 90.0:
            c = compare_cross_section(hf, args.step_deg, tilt, args.samples, V3=V3)
            entry["cross_section"] = c.as_dict()
        else:
            entry["cross_section"] = None
        report["planes"].append(entry)
    try:
        write_brdf_planes(args.out, phi, blocks)
    except OSError as exc:
        raise InputError(f"{args.out}: cannot write ({exc.strerror})") from None
    if args.compare is not None:
        try:
            args.compare.write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
        except OSError as exc:
            raise InputError(f"{args.compare}: cannot write ({exc.strerror})") from None
    return 0
