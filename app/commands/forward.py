"""``microbrdf forward``: a profile's visible measure V or flatland BRDF on the grid."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from estimation.brdf import brdf_from_visible
from estimation.csvio import read_profile, write_brdf
from estimation.errors import InputError
from estimation.forward import visible_measure
from estimation.fresnel import parse_index
from estimation.grid import check_step, grid_angles


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "forward",
        help="compute V or the flatland BRDF of a profile",
        description=(
            "Compute the visible measure V(phi_i, phi_r) of a cross-section (the paper's f_r, "
            "eq. 2/8) on the grid phi = s, 2s, ... < 180, or the flatland BRDF (1/rad) from it "
            "(docs/conventions.md §3). Writes every grid pair as a CSV row."
        ),
    )
    p.add_argument("profile", type=Path, help="profile CSV (x,z) or two-column text")
    p.add_argument("--out", type=Path, required=True, help="output BRDF CSV")
    p.add_argument("--step-deg", type=float, default=1.0, help="grid step s in degrees (1)")
    p.add_argument(
        "--quantity",
        choices=("visible", "brdf"),
        default="visible",
        help="V (length unit of the profile) or the flatland BRDF f (1/rad)",
    )
    p.add_argument(
        "--ior",
        default=None,
        help="refractive index for Fresnel (e.g. 1.5 or 0.18+3.4j); default: ideal mirror F=1",
    )
    p.add_argument("--periodic", action="store_true", help="treat the profile as one period")
    p.add_argument("--plot", type=Path, default=None, help="also write a PNG heat map")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    try:
        check_step(args.step_deg)
    except InputError as exc:
        raise InputError(f"--step-deg: {exc}") from None
    try:
        n = parse_index(args.ior)
    except ValueError:
        raise InputError(f"--ior: {args.ior!r} is not a refractive index") from None
    profile = read_profile(args.profile, periodic=True if args.periodic else None)
    phi = grid_angles(args.step_deg)
    grid = visible_measure(profile, args.step_deg)
    if args.quantity == "brdf":
        pi, pr = np.meshgrid(phi, phi, indexing="ij")
        grid = brdf_from_visible(grid, pi, pr, args.step_deg, profile.width, n)
    try:
        write_brdf(args.out, phi, grid)
    except OSError as exc:
        raise InputError(f"{args.out}: cannot write ({exc.strerror})") from None
    if args.plot:
        from app.plots import plot_forward

        plot_forward(args.plot, profile, phi, grid, args.quantity)
    return 0
